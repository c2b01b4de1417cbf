"""D3 stability (PROTOCOL.md 5): resting-pose candidates, tilt filter, perturbed MJX rollouts.

Host entry point ``evaluate_objects(meshes, up_obj, cfg)``: every mesh in its own object frame
(metres) and ``up_obj[i]``, world up expressed in that object frame at the scene pose
(``R_obj_to_cam.T @ up_cam``). Per object:

1. mass model and collision hull as MuJoCo/MJX use them (``jaxeval.physics.mjx_model``);
2. candidate resting facets (COM projection inside, coplanar facets merged), and each candidate's tilt
   to the scene pose (``jaxeval.physics.hull``, batched JAX);
3. candidates within the largest threshold are simulated: ``n_perturb`` rollouts each, tilted by
   ``perturb_deg`` about horizontal axes at ``360 / n_perturb`` degree steps, lowest point on the
   plane, zero velocity, ``duration`` seconds (``jaxeval.physics.rollout``, one compiled kernel for
   all meshes, fixed-shape chunks);
4. a rollout *returns* if its final yaw-invariant tilt to the candidate is below ``return_tol_deg``
   and it is nearly at rest (``rest_lin_vel`` m/s, ``rest_ang_vel`` rad/s); a candidate is stable if
   at least one rollout returns; the object meets D3 at threshold t if a candidate within t is stable.

Columns (``d3_`` prefix; ``{t}`` = threshold formatted by ``threshold_tag``): ``d3_status``,
``d3_reason``, ``d3_flags`` (list), ``d3_mass_kg``, ``d3_com`` ([3], object frame), ``d3_hull_vertices``,
``d3_n_candidates``, ``d3_candidate_tilt_deg`` (tilt of every candidate to the scene pose, ascending),
``d3_candidate_stable`` (per candidate: True/False, None if beyond the largest threshold, not
simulated), ``d3_rollout_candidate`` / ``d3_rollout_tilt_deg`` / ``d3_rollout_at_rest`` (per rollout:
index into the candidate lists, final tilt to the candidate in degrees, at-rest flag), and per threshold
``d3_n_kept_{t}``, ``d3_n_stable_{t}``, ``d3_pass_{t}``. Re-thresholding (tilt threshold up to the
largest simulated one, return tolerance) needs only these lists, no new simulation.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from collections import OrderedDict
from typing import Sequence

import numpy as np
import trimesh

from ..physics import hull as H
from ..physics import mjx_model as MM
from ..physics import rollout as RO


@dataclasses.dataclass(frozen=True)
class D3Config:
    """Static D3 settings (hashable). Angles in degrees, lengths in metres."""

    enabled: bool = True
    thresholds_deg: tuple[float, ...] = (5.0, 20.0)  # candidate tilt thresholds (5: D3, 20: sensitivity)
    perturb_deg: float = 5.0
    n_perturb: int = 8  # azimuths 0, 45, ..., 315 degrees
    return_tol_deg: float = 2.0  # final tilt below this counts as a return to the candidate
    rest_lin_vel: float = 0.02  # m/s: nearly at rest
    rest_ang_vel: float = 0.3  # rad/s
    merge_deg: float = 1.0  # facets with normals closer than this are one facet
    chunk: int = 256  # rollouts per kernel launch (fixed shape; raise on GPUs)
    sim: MM.SimConfig = MM.SimConfig()
    table_contact_tol: float = 0.01  # rests_on_table: lowest point within this of the table plane
    table_support_band: float = 0.005  # rests_on_table: points this close to the lowest form the support
    table_max_penetration: float = 0.03  # rests_on_table: deeper below the plane = plane or pose is wrong
    cache_size: int = 256  # prepared objects kept in memory (keyed by mesh content and sim config)

    @property
    def max_threshold(self) -> float:
        return max(self.thresholds_deg)


def threshold_tag(t: float) -> str:
    """Column suffix of a threshold: 5.0 -> '5', 2.5 -> '2p5'."""
    return f"{t:g}".replace(".", "p").replace("-", "m")


def config_from_dict(d: dict) -> D3Config:
    """D3Config from the plain ``stability`` config group dict (see conf/stability/default.yaml).
    Raises ``jaxeval.runner.ConfigError`` on unworkable values. ``thresholds_deg`` may be one number
    (so ``jaxeval -m stability.thresholds_deg=5,20`` sweeps) or a list."""
    from ..runner import ConfigError

    d = dict(d or {})
    sim_keys = {f.name for f in dataclasses.fields(MM.SimConfig)}
    top_keys = {f.name for f in dataclasses.fields(D3Config)} - {"sim"}
    unknown = sorted(set(d) - sim_keys - top_keys - {"name", "defaults"})
    if unknown:
        raise ConfigError(f"stability: unknown key(s) {unknown}")
    errors = []

    def num(key, typ, lo=None, hi=None, strict_lo=False, src=d, default=None):
        v = src.get(key, default)
        try:
            if typ is bool:
                if not isinstance(v, (bool, np.bool_)):
                    raise TypeError
                return bool(v)
            x = typ(v)
        except (TypeError, ValueError):
            errors.append(f"{key}={v!r} is not a {typ.__name__}")
            return default
        if isinstance(x, float) and not math.isfinite(x):
            errors.append(f"{key}={v!r} is not finite")
            return default
        if lo is not None and (x <= lo if strict_lo else x < lo):
            errors.append(f"{key}={v!r} must be {'>' if strict_lo else '>='} {lo}")
        if hi is not None and x > hi:
            errors.append(f"{key}={v!r} must be <= {hi}")
        return x

    dd, ds = D3Config(), MM.SimConfig()
    th = d.get("thresholds_deg", dd.thresholds_deg)
    if isinstance(th, (int, float)) and not isinstance(th, bool):
        th = [th]
    try:
        th = tuple(float(t) for t in th)
        if not th or any(not (0 < t <= 90) for t in th):
            raise ValueError
        th = tuple(sorted(set(th)))
    except (TypeError, ValueError):
        errors.append(f"thresholds_deg={d.get('thresholds_deg')!r} must be numbers in (0, 90]")
        th = dd.thresholds_deg
    fr = d.get("friction", ds.friction)
    try:
        fr = tuple(float(x) for x in (fr if isinstance(fr, (list, tuple)) else [fr]))
        fr = (fr + ds.friction[len(fr):])[:3]
        if fr[0] <= 0 or min(fr) < 0:
            raise ValueError
    except (TypeError, ValueError):
        errors.append(f"friction={d.get('friction')!r} must be [sliding > 0, torsional >= 0, rolling >= 0]")
        fr = ds.friction
    solver = str(d.get("solver", ds.solver)).lower()
    if solver not in MM.SOLVERS:
        errors.append(f"solver={solver!r} must be one of {MM.SOLVERS}")
    fill = str(d.get("mass_fill", ds.mass_fill)).lower()
    if fill not in MM.MASS_FILLS:
        errors.append(f"mass_fill={fill!r} must be one of {MM.MASS_FILLS}")
    iters = num("iterations", int, 2, default=ds.iterations)  # 1 is unstable with warmstart (MJX_NOTES)
    sim = MM.SimConfig(
        timestep=num("timestep", float, 0, 0.05, True, default=ds.timestep),
        duration=num("duration", float, 0, 60, True, default=ds.duration),
        solver=solver, iterations=iters, ls_iterations=num("ls_iterations", int, 1, default=ds.ls_iterations),
        friction=fr, condim=num("condim", int, 1, 6, default=ds.condim),
        density=num("density", float, 0, None, True, default=ds.density),
        maxhullvert=num("maxhullvert", int, 8, 512, default=ds.maxhullvert), mass_fill=fill,
        voxel_resolution=num("voxel_resolution", int, 8, 512, default=ds.voxel_resolution))
    if sim.condim not in (1, 3, 4, 6):
        errors.append(f"condim={sim.condim} must be 1, 3, 4 or 6")
    cfg = D3Config(
        enabled=num("enabled", bool, default=dd.enabled), thresholds_deg=th,
        perturb_deg=num("perturb_deg", float, 0, 45, True, default=dd.perturb_deg),
        n_perturb=num("n_perturb", int, 1, 64, default=dd.n_perturb),
        return_tol_deg=num("return_tol_deg", float, 0, 90, True, default=dd.return_tol_deg),
        rest_lin_vel=num("rest_lin_vel", float, 0, None, True, default=dd.rest_lin_vel),
        rest_ang_vel=num("rest_ang_vel", float, 0, None, True, default=dd.rest_ang_vel),
        merge_deg=num("merge_deg", float, 0, 10, default=dd.merge_deg),
        chunk=num("chunk", int, 8, default=dd.chunk), sim=sim,
        table_contact_tol=num("table_contact_tol", float, 0, None, True, default=dd.table_contact_tol),
        table_support_band=num("table_support_band", float, 0, None, True, default=dd.table_support_band),
        table_max_penetration=num("table_max_penetration", float, 0, None, default=dd.table_max_penetration),
        cache_size=num("cache_size", int, 0, default=dd.cache_size))
    if cfg.chunk % 8:
        errors.append(f"chunk={cfg.chunk} must be a multiple of 8")
    if errors:
        raise ConfigError("stability: " + "; ".join(errors))
    return cfg


# -- prepared-object cache (ground-truth meshes recur across scenes) --------------------------------
_CACHE: "OrderedDict[tuple, MM.ObjectModel]" = OrderedDict()


def _mesh_key(mesh: trimesh.Trimesh) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(np.asarray(mesh.vertices, np.float64)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(mesh.faces, np.int64)).tobytes())
    return h.hexdigest()


def prepare_objects(meshes: Sequence[trimesh.Trimesh], cfg: D3Config, workers: int | None = None
                    ) -> list[MM.ObjectModel]:
    """Host: ``ObjectModel`` per mesh (cached by mesh content and ``cfg.sim``; identical meshes in one
    call are built once); never raises. New meshes are built on ``workers`` threads (default: up to 8
    cores; the mass model and MuJoCo's compiler spend most of their time outside the GIL)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    keys: list = []
    todo: dict = {}
    for mesh in meshes:
        if mesh is None or not hasattr(mesh, "vertices"):
            keys.append(None)
            continue
        key = (_mesh_key(mesh), cfg.sim)
        keys.append(key)
        if key not in _CACHE and key not in todo:
            todo[key] = mesh
    n_workers = workers if workers is not None else min(8, os.cpu_count() or 1)
    built: dict = {}
    if todo:
        items = list(todo.items())
        if n_workers > 1 and len(items) > 1:
            with ThreadPoolExecutor(n_workers) as ex:
                objs = list(ex.map(lambda kv: MM.build_object(kv[1], cfg.sim), items))
        else:
            objs = [MM.build_object(m, cfg.sim) for _, m in items]
        built = {k: o for (k, _), o in zip(items, objs)}
    out = []
    for key in keys:
        if key is None:
            out.append(MM.ObjectModel("no_mesh", "no mesh"))
            continue
        obj = _CACHE.get(key) or built[key]
        if cfg.cache_size > 0:
            _CACHE[key] = obj
            _CACHE.move_to_end(key)
            while len(_CACHE) > cfg.cache_size:
                _CACHE.popitem(last=False)
        out.append(obj)
    return out


def _bucket(n: int, lo: int = 16) -> int:
    b = lo
    while b < n:
        b *= 2
    return b


def find_candidates(objs: Sequence[MM.ObjectModel], up_obj: np.ndarray, cfg: D3Config) -> list[dict]:
    """Per ok object: candidate facet indices, their up axes (object frame), tilts to the scene pose
    (degrees, ascending), support margins (m) and COM heights (m). Padded to fixed shapes (facets to
    ``2 * maxhullvert - 4``, objects to a power of two) so the kernel compiles a handful of times."""
    f_size = cfg.sim.pad_sizes["face"]
    b = len(objs)
    hb = H.hull_batch([o.facet_normals for o in objs], [o.facet_offsets for o in objs], [o.com for o in objs],
                      f_size, _bucket(b))
    up = np.zeros((hb.com.shape[0], 3), np.float32)
    up[:, 2] = 1.0
    up[:b] = up_obj
    res = H.candidates(hb, up, merge_deg=float(cfg.merge_deg))
    res = {k: np.asarray(v)[:b] for k, v in res.items()}
    out = []
    for i, o in enumerate(objs):
        idx = np.flatnonzero(res["candidate"][i])
        order = np.argsort(res["tilt_deg"][i, idx], kind="stable")
        idx = idx[order]
        out.append({"facet": idx, "up": -o.facet_normals[idx], "tilt_deg": res["tilt_deg"][i, idx].astype(float),
                    "margin": res["margin"][i, idx].astype(float), "height": res["height"][i, idx].astype(float)})
    return out


def _fail_row(status: str, reason: str, flags: list[str], cfg: D3Config) -> dict:
    row = {"d3_status": status, "d3_reason": reason, "d3_flags": list(flags), "d3_mass_kg": float("nan"),
           "d3_com": [], "d3_hull_vertices": 0, "d3_n_candidates": 0, "d3_candidate_tilt_deg": [],
           "d3_candidate_stable": [], "d3_rollout_candidate": [], "d3_rollout_tilt_deg": [],
           "d3_rollout_at_rest": []}
    for t in cfg.thresholds_deg:
        tag = threshold_tag(t)
        row.update({f"d3_n_kept_{tag}": 0, f"d3_n_stable_{tag}": 0, f"d3_pass_{tag}": False})
    return row


def plan_rollouts(objs_ok: Sequence[MM.ObjectModel], cands: Sequence[dict], cfg: D3Config) -> dict:
    """Rollouts for the candidates within the largest threshold: object-major, then candidate, then
    azimuth (each object's block padded to a multiple of 8, see ``rollout.simulate``). Returns
    ``obj [R]`` (index into objs_ok), ``up [R, 3]`` (candidate up, object frame), ``qpos0 [R, 7]`` and
    ``slots`` (per rollout ``(object, candidate position)`` or None for padding)."""
    tmax = cfg.max_threshold
    r_obj, r_up, r_az, slots = [], [], [], []
    az = np.arange(cfg.n_perturb) * (2 * np.pi / cfg.n_perturb)
    for k, c in enumerate(cands):
        sel = np.flatnonzero(c["tilt_deg"] <= tmax)
        n_obj_rollouts = 0
        for j in sel:
            for a in az:
                r_obj.append(k)
                r_up.append(c["up"][j])
                r_az.append(a)
                slots.append((k, int(j)))
                n_obj_rollouts += 1
        while n_obj_rollouts % 8:
            r_obj.append(k)
            r_up.append(c["up"][sel[0]])
            r_az.append(0.0)
            slots.append(None)
            n_obj_rollouts += 1
    if not r_obj:
        return {"obj": np.zeros(0, np.int64), "up": np.zeros((0, 3)), "qpos0": np.zeros((0, 7)), "slots": []}
    r_obj = np.asarray(r_obj)
    r_up = np.asarray(r_up)
    R0 = RO.perturbed_rotations(r_up, np.asarray(r_az), np.radians(cfg.perturb_deg))
    nv = max(len(o.hull_vertices) for o in objs_ok)
    hv = [np.concatenate([o.hull_vertices, np.repeat(o.hull_vertices[:1], nv - len(o.hull_vertices), 0)])
          for o in objs_ok]  # repeating a vertex leaves the lowest point unchanged
    q0 = RO.initial_qpos(np.stack([hv[k] for k in r_obj]), np.stack([objs_ok[k].com for k in r_obj]), R0)
    return {"obj": r_obj, "up": r_up, "qpos0": q0, "slots": slots}


def evaluate_objects(meshes: Sequence[trimesh.Trimesh], up_obj: Sequence[np.ndarray], cfg: D3Config,
                     timings: dict | None = None) -> list[dict]:
    """D3 for a batch of objects (any mix of meshes: one compiled rollout kernel). ``meshes[i]`` in its
    object frame (metres), ``up_obj[i] [3]`` world up in that frame at the scene pose. Returns one dict
    of ``d3_*`` columns per object (see the module docstring); bad input gives a row with
    ``d3_status != "ok"`` and every ``d3_pass_*`` False, never an exception. ``timings``, if given,
    receives seconds per phase (``prepare``, ``candidates``, ``rollouts``) and ``n_rollouts``."""
    import time

    if len(meshes) != len(up_obj):
        raise ValueError(f"{len(meshes)} meshes but {len(up_obj)} up vectors")
    tm = timings if timings is not None else {}
    rows: list[dict | None] = [None] * len(meshes)
    if not cfg.enabled:
        return [_fail_row("disabled", "stability disabled in config", [], cfg) for _ in meshes]
    t0 = time.perf_counter()
    objs = prepare_objects(meshes, cfg)
    tm["prepare"] = time.perf_counter() - t0
    ok, ups = [], []
    for i, (o, u) in enumerate(zip(objs, up_obj)):
        u = np.asarray(u, np.float64).reshape(-1) if u is not None else np.full(3, np.nan)
        if o.status != "ok":
            rows[i] = _fail_row(o.status, o.reason, o.flags, cfg)
        elif u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
            rows[i] = _fail_row("no_up", "up direction missing or invalid", o.flags, cfg)
        else:
            ok.append(i)
            ups.append(u / np.linalg.norm(u))
    tm.update(candidates=0.0, rollouts=0.0, n_rollouts=0)
    if not ok:
        return rows  # type: ignore[return-value]
    t0 = time.perf_counter()
    objs_ok = [objs[i] for i in ok]
    cands = find_candidates(objs_ok, np.asarray(ups), cfg)
    plan = plan_rollouts(objs_ok, cands, cfg)
    slots = plan["slots"]
    tm["candidates"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if slots:
        qpos, qvel = RO.simulate(objs_ok, plan["obj"], plan["qpos0"], cfg.sim, chunk=cfg.chunk,
                                 models_per_chunk=cfg.chunk // 8)
        tilt = RO.final_tilt_deg(qpos.astype(np.float64), plan["up"])
        lin = np.linalg.norm(qvel[:, :3], axis=1)
        ang = np.linalg.norm(qvel[:, 3:], axis=1)
        finite = np.all(np.isfinite(qpos), axis=1) & np.all(np.isfinite(qvel), axis=1)
        at_rest = finite & (lin < cfg.rest_lin_vel) & (ang < cfg.rest_ang_vel)
    tm["rollouts"] = time.perf_counter() - t0
    tm["n_rollouts"] = len(slots)
    per_obj: dict[int, list] = {k: [] for k in range(len(ok))}
    for r, s in enumerate(slots):
        if s is not None:
            per_obj[s[0]].append((s[1], float(tilt[r]), bool(at_rest[r]), bool(finite[r])))

    for k, (i, c) in enumerate(zip(ok, cands)):
        o = objs[i]
        flags = list(o.flags)
        n_c = len(c["facet"])
        stable = [None] * n_c
        rc, rt, rr = [], [], []
        any_nan = False
        for j, t, rest, fin in per_obj[k]:
            rc.append(j)
            rt.append(t if math.isfinite(t) else float("nan"))
            rr.append(rest)
            any_nan |= not fin
            ret = fin and rest and t < cfg.return_tol_deg
            stable[j] = bool(stable[j]) or ret if stable[j] is not None else ret
        if any_nan:
            flags.append("d3_sim_nonfinite")
        if n_c == 0:
            flags.append("d3_no_candidates")
        row = {"d3_status": "ok", "d3_reason": "", "d3_flags": flags, "d3_mass_kg": o.mass,
               "d3_com": [float(x) for x in o.com], "d3_hull_vertices": int(len(o.hull_vertices)),
               "d3_n_candidates": n_c, "d3_candidate_tilt_deg": [float(x) for x in c["tilt_deg"]],
               "d3_candidate_stable": stable, "d3_rollout_candidate": rc, "d3_rollout_tilt_deg": rt,
               "d3_rollout_at_rest": rr}
        for thr in cfg.thresholds_deg:
            tag = threshold_tag(thr)
            kept = [j for j in range(n_c) if c["tilt_deg"][j] <= thr]
            n_st = sum(1 for j in kept if stable[j])
            row.update({f"d3_n_kept_{tag}": len(kept), f"d3_n_stable_{tag}": n_st, f"d3_pass_{tag}": n_st > 0})
        rows[i] = row
    return rows  # type: ignore[return-value]


def rethreshold(row: dict, threshold_deg: float, return_tol_deg: float, rest_required: bool = True) -> bool | None:
    """D3 verdict of one result row at another tilt threshold / return tolerance, from its lists alone.
    None if ``threshold_deg`` exceeds what was simulated (a candidate within it was not rolled out)."""
    tilts = row.get("d3_candidate_tilt_deg", [])
    stable_sim = row.get("d3_candidate_stable", [])
    kept = [j for j, t in enumerate(tilts) if t <= threshold_deg]
    if any(stable_sim[j] is None for j in kept):
        return None
    ok = set()
    for j, t, rest in zip(row["d3_rollout_candidate"], row["d3_rollout_tilt_deg"], row["d3_rollout_at_rest"]):
        if t < return_tol_deg and (rest or not rest_required):
            ok.add(j)
    return any(j in ok for j in kept)


# -- does an object rest on the table? ---------------------------------------------------------------
def rests_on_table(vertices_obj: np.ndarray, pose: np.ndarray, up: np.ndarray, table_offset: float | None,
                   com_obj: np.ndarray | None = None, contact_tol: float = 0.01, support_band: float = 0.005,
                   max_penetration: float = 0.03) -> dict:
    """Whether an object at its scene pose rests on the table alone (PROTOCOL.md 5: objects that lean or
    are stacked are excluded from D3).

    ``vertices_obj [N, 3]`` (object frame, metres, e.g. the ground-truth mesh vertices), ``pose [4, 4]``
    object-to-frame (e.g. ``pose_cam``), ``up [3]`` world up in that frame (e.g. ``up_cam``),
    ``table_offset``: the table plane is ``{x : up . x = table_offset}`` in that frame (from
    ``jaxeval.geometry.plane.fit_table_plane``; None: take the object's own lowest point, i.e. only
    the support test below). ``com_obj [3]``: centre of mass (default: the vertex centroid).

    Returns ``{"on_table": bool, "reason": "ok" | "above_table" | "below_table" | "unsupported",
    "gap_m": lowest point above the plane (m), "support_margin_m": in-plane distance of the COM
    projection inside (> 0) or outside (< 0) the convex hull of the points within ``support_band`` of
    the lowest point}``. ``above_table`` (gap > ``contact_tol``) means stacked (or floating);
    ``unsupported`` means the object's own footprint does not carry it (leaning on a neighbour, or
    balanced on an edge). A lowest point below the plane is pose or depth noise (real YCB-Video frames
    show up to ~1.5 cm): still on the table down to ``max_penetration``, ``below_table`` beyond it."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices_obj, np.float64)
    T = np.asarray(pose, np.float64)
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    x = v @ T[:3, :3].T + T[:3, 3]
    c_obj = np.mean(v, axis=0) if com_obj is None else np.asarray(com_obj, np.float64)
    c = T[:3, :3] @ c_obj + T[:3, 3]
    h = x @ u
    low = float(h.min())
    gap = 0.0 if table_offset is None else low - float(table_offset)
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    foot = x[h <= low + support_band]
    p2 = np.stack([foot @ a, foot @ b], -1)
    c2 = np.array([c @ a, c @ b])
    margin = -np.inf
    try:
        hull = ConvexHull(p2)
        eq = hull.equations  # [k, 3]: n . p + d <= 0 inside, n unit
        margin = float(-np.max(eq[:, :2] @ c2 + eq[:, 2]))
    except (QhullError, ValueError):  # fewer than 3 points or collinear: a point or edge contact
        margin = -float(np.min(np.linalg.norm(p2 - c2, axis=1))) if len(p2) else -np.inf
    if gap > contact_tol:
        reason = "above_table"
    elif gap < -max_penetration:
        reason = "below_table"
    elif margin <= 0:
        reason = "unsupported"
    else:
        reason = "ok"
    return {"on_table": reason == "ok", "reason": reason, "gap_m": gap, "support_margin_m": margin}


# -- per-model summary -------------------------------------------------------------------------------
def summarise_d3(df, thresholds_deg: Sequence[float], model_col: str = "model", exclude_col: str | None = "d3_excluded"):
    """Per model: eligible rows (those not excluded by ``exclude_col`` True, e.g. objects not resting
    on the table), and at each threshold the share meeting D3 with its 95% Wilson interval
    (``jaxeval.report.summary.wilson_interval``). Rows whose ``d3_status`` is not ``ok`` count as not
    meeting D3 (a mesh that cannot be simulated is not stable). Returns a pandas DataFrame with
    ``d3_n``, ``d3_n_ok`` and per threshold ``d3_share_{t}``, ``d3_ci_low_{t}``, ``d3_ci_high_{t}``."""
    import pandas as pd

    from ..report.summary import wilson_interval

    rows = []
    for model, g in df.groupby(model_col, sort=True):
        if exclude_col is not None and exclude_col in g:
            g = g[~g[exclude_col].fillna(False).astype(bool)]
        if "d3_status" in g:
            g = g[g["d3_status"] != "disabled"]
        n = len(g)
        ok = g["d3_status"] == "ok" if "d3_status" in g else pd.Series(True, index=g.index)
        row = {model_col: model, "d3_n": n, "d3_n_ok": int(ok.sum())}
        for t in thresholds_deg:
            tag = threshold_tag(t)
            col = f"d3_pass_{tag}"
            k = int((g[col].fillna(False).astype(bool) & ok).sum()) if col in g else 0
            lo, hi = wilson_interval(k, n)
            row.update({f"d3_share_{tag}": k / n if n else float("nan"), f"d3_ci_low_{tag}": lo,
                        f"d3_ci_high_{tag}": hi})
        rows.append(row)
    return pd.DataFrame(rows)
