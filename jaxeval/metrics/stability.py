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
import math
from collections import OrderedDict
from typing import Sequence

import numpy as np
import trimesh

from ..config import field
from ..keys import mesh_digest
from ..types import pow2_at_least
from ..physics import hull as H
from ..physics import mjx_model as MM
from ..physics import rollout_host as RO


@dataclasses.dataclass(frozen=True)
class D3Config:
    """The ``stability`` group (D3, PROTOCOL.md 5; hashable). Angles in degrees, lengths in metres.
    ``thresholds_deg`` may be one number (so ``-m stability.thresholds_deg=5,20`` sweeps) or a list;
    it is kept sorted and unique. The simulation keys (``sim``) sit flat in the yaml."""

    enabled: bool = field(True, doc="run D3")
    thresholds_deg: tuple[float, ...] = field((5.0, 20.0), doc="keep candidates within each tilt of the scene "
                                              "pose (5: D3, 20: sensitivity)", gt=0, le=90, unit="deg")
    perturb_deg: float = field(5.0, doc="each kept candidate is tilted by this", gt=0, le=45, unit="deg")
    n_perturb: int = field(8, doc="... about horizontal axes at 360 / n_perturb degree steps", ge=1, le=64)
    return_tol_deg: float = field(2.0, doc="a rollout returns if its final yaw-invariant tilt is below this",
                                  gt=0, le=90, unit="deg")
    rest_lin_vel: float = field(0.02, doc="nearly at rest: linear speed below (m/s)", gt=0)
    rest_ang_vel: float = field(0.3, doc="nearly at rest: angular speed below (rad/s)", gt=0)
    merge_deg: float = field(1.0, doc="hull facets with normals closer than this are one facet", ge=0, le=10)
    chunk: int = field(256, doc="rollouts per kernel launch (fixed shape, multiple of 8)", ge=8, semantic=False)
    sim: MM.SimConfig = field(default_factory=MM.SimConfig, flatten=True)
    table_contact_tol: float = field(0.01, doc="rests on the table: lowest point at most this far above it (m)",
                                     gt=0)
    table_support_band: float = field(0.005, doc="points this close to the lowest form the footprint (m)", gt=0)
    table_max_penetration: float = field(0.03, doc="deeper below the plane: the plane or the pose is wrong (m)",
                                         ge=0)
    cache_size: int = field(256, doc="prepared objects kept in memory", ge=0, semantic=False)

    def __post_init__(self):
        if not self.thresholds_deg:
            raise ValueError("thresholds_deg must not be empty")
        object.__setattr__(self, "thresholds_deg", tuple(sorted(set(float(t) for t in self.thresholds_deg))))
        if self.chunk % 8:
            raise ValueError(f"chunk={self.chunk} must be a multiple of 8")

    @property
    def max_threshold(self) -> float:
        return max(self.thresholds_deg)


def threshold_tag(t: float) -> str:
    """Column suffix of a threshold: 5.0 -> '5', 2.5 -> '2p5' (``tag_value`` inverts it)."""
    return f"{t:g}".replace(".", "p").replace("-", "m")


def tag_value(tag: str) -> float:
    """The threshold of a column suffix: '2p5' -> 2.5."""
    return float(tag.replace("p", ".").replace("m", "-"))


TAG_PATTERN = r"(\d+(?:p\d+)?)"  # a threshold_tag in column names (d3_pass_<tag>)


# -- prepared-object cache (ground-truth meshes recur across scenes) --------------------------------
_CACHE: "OrderedDict[tuple, MM.ObjectModel]" = OrderedDict()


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
        key = (mesh_digest(mesh), cfg.sim)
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


def find_candidates(objs: Sequence[MM.ObjectModel], up_obj: np.ndarray, cfg: D3Config) -> list[dict]:
    """Per ok object: candidate facet indices, their up axes (object frame), tilts to the scene pose
    (degrees, ascending), support margins (m) and COM heights (m). Padded to fixed shapes (facets to
    ``2 * maxhullvert - 4``, objects to a power of two) so the kernel compiles a handful of times."""
    f_size = cfg.sim.pad_sizes["face"]
    b = len(objs)
    hb = H.hull_batch([o.facet_normals for o in objs], [o.facet_offsets for o in objs], [o.com for o in objs],
                      f_size, pow2_at_least(b, 16))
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
    azimuth (each object's block padded to a multiple of 8, see ``rollout_host.simulate``). Returns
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
    (``jaxeval.stats.wilson_interval``). Rows whose ``d3_status`` is not ``ok`` count as not
    meeting D3 (a mesh that cannot be simulated is not stable). Returns a pandas DataFrame with
    ``d3_n``, ``d3_n_ok`` and per threshold ``d3_share_{t}``, ``d3_ci_low_{t}``, ``d3_ci_high_{t}``."""
    import pandas as pd

    from ..stats import wilson_interval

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


# ----------------------------------------------------------------------------- the plugin


def table_offset(scene) -> float | None:
    """The table plane as ``up_cam . x = offset`` (camera frame, metres), from whichever the dataset
    has: the synthetic scenes' exact plane, or the loaders' RANSAC fit; None if unknown."""
    plane = scene.meta.get("table_plane_cam")
    if plane is not None and scene.up_cam is not None:
        n = np.asarray(plane[:3], np.float64)
        return float(-plane[3] / np.linalg.norm(n))
    fit = scene.meta.get("table_plane") or {}
    if fit.get("status", "ok") == "ok" and fit.get("offset") is not None:
        return float(fit["offset"])
    return None


def d3_tags(columns) -> list[str]:
    """Threshold tags of the ``d3_pass_<tag>`` columns, in numeric order."""
    import re

    got = [m.group(1) for c in columns if (m := re.fullmatch(r"d3_pass_" + TAG_PATTERN, c))]
    return sorted(got, key=tag_value)


class StabilityPlugin:
    """D3: resting-pose candidates within the tilt thresholds, perturbed MJX rollouts. Adds ``d3_*``
    columns for the reconstruction (placed by the D1 alignment in the ground truth's object frame,
    or by the model's own pose) and ``gt_d3_*`` for the ground truth at its pose (the control, computed
    once per ground-truth instance). Objects that do not rest on the table at their ground-truth
    pose (stacked, leaning) are simulated but flagged ``d3_excluded`` (PROTOCOL.md 5)."""

    name = "stability"
    status_column = "d3_status"  # why an object has no verdict (n/a reasons in the summary)
    Config = D3Config
    tables: dict = {}

    def __init__(self, cfg: D3Config, ctx):
        self.cfg, self.placement = cfg, ctx.placement
        self._control: dict[tuple, dict] = {}  # gt_d3_* columns per ground-truth instance
        self._table: dict[tuple, dict] = {}  # rests-on-table columns per ground-truth instance

    @staticmethod
    def _gt_key(o) -> tuple:
        return o.item.scene.dataset, o.item.scene.scene_id, o.item.obj.object_id, id(o.item.scene)

    def evaluate(self, scenes) -> dict:
        from ..plugin import prefixed

        meshes, ups = [], []
        new_gt: dict[tuple, int] = {}
        todo = []
        for sr in scenes:
            sc = sr.scene
            if sc.up_cam is None or any(o.item.obj.pose_cam is None for o in sr.objects):
                for o in sr.objects:
                    o.row["d3_status"] = "no_up"
                continue
            up_cam = np.asarray(sc.up_cam, np.float64)
            offset = table_offset(sc)
            for o in sr.objects:
                pose = np.asarray(o.item.obj.pose_cam, np.float64)
                up_obj = pose[:3, :3].T @ up_cam
                o.row["d3_placement"] = o.placement_used(self.placement)
                if o.gt is not None:
                    key = self._gt_key(o)
                    if key not in self._table:  # a property of the GT instance: once for every model
                        rest = rests_on_table(
                            np.asarray(o.gt.vertices), pose, up_cam, offset,
                            com_obj=o.gt.center_mass if o.gt.is_watertight else None,
                            contact_tol=self.cfg.table_contact_tol, support_band=self.cfg.table_support_band,
                            max_penetration=self.cfg.table_max_penetration)
                        self._table[key] = dict(d3_excluded=not rest["on_table"], d3_table_reason=rest["reason"],
                                                d3_table_gap_m=float(rest["gap_m"]))
                    o.row.update(self._table[key])
                    if key not in self._control and key not in new_gt:
                        new_gt[key] = len(meshes)
                        meshes.append(o.gt)
                        ups.append(up_obj)
                rec_pose = o.rec_pose_cam(self.placement) if (o.ok and o.rec is not None) else None
                if rec_pose is None:
                    o.row["d3_status"] = "no_reconstruction"
                    todo.append((o, None))
                    continue
                M = np.linalg.solve(pose, rec_pose)  # reconstruction frame -> ground-truth object frame
                v = np.asarray(o.rec.vertices, np.float64) @ M[:3, :3].T + M[:3, 3]
                meshes.append(trimesh.Trimesh(v, np.asarray(o.rec.faces), process=False))
                ups.append(up_obj)
                todo.append((o, len(meshes) - 1))
        if not meshes:
            return {}
        rows = evaluate_objects(meshes, ups, self.cfg)
        for key, i in new_gt.items():
            self._control[key] = {"gt_" + k: v for k, v in prefixed(rows[i], "d3_").items()}
        for o, i in todo:
            if i is not None:
                o.row.update(prefixed(rows[i], "d3_"))
            ctl = self._control.get(self._gt_key(o))
            if ctl is not None:
                o.row.update(ctl)
        return {}

    @staticmethod
    def summary(t, cfg: D3Config) -> str:
        from ..report.tables import ci_strings, md_table

        tags = d3_tags(t.objects.columns)
        if not tags:
            return ""
        s = summarise_d3(t.objects, [tag_value(g) for g in tags])
        cols = [("model", "model", ""), ("d3_n", "objects on the table", "d"), ("d3_n_ok", "simulated", "d")]
        for g in tags:
            s[f"ci_{g}"] = ci_strings(s[f"d3_ci_low_{g}"], s[f"d3_ci_high_{g}"])
            cols += [(f"d3_share_{g}", f"stable @{tag_value(g):g} deg", "pct"), (f"ci_{g}", "95% CI", "")]
        return "## D3 stability (share of objects with a stable resting pose near the scene pose)\n\n" + md_table(s, cols)

    @staticmethod
    def verdict(t, cfg: D3Config) -> dict:
        import pandas as pd

        from ..stats import share

        g_all = t.objects
        tags = d3_tags(g_all.columns)
        out: dict = {}
        for model, g in g_all.groupby("model", sort=True):
            # objects resting on the table at their GT pose; a reconstruction that could not be
            # simulated (missing, failed) counts as not stable
            on_table = ~g["d3_excluded"].fillna(False).astype(bool) if "d3_excluded" in g else pd.Series(True, g.index)
            if "d3_status" in g:
                on_table &= ~g["d3_status"].fillna("").isin(["disabled", "no_up"])
            n_na = int((~on_table).sum())
            cells = {}
            for tag in tags:
                deg = f"{tag_value(tag):g}"
                passed = g[f"d3_pass_{tag}"].fillna(False).astype(bool) & on_table
                cells[f"D3 @{deg} deg"] = share(int(passed.sum()), int(on_table.sum()), n_na=n_na)
                gcol = f"gt_d3_pass_{tag}"
                if gcol in g.columns:
                    gpass = g[gcol].fillna(False).astype(bool) & on_table
                    cells[f"D3 @{deg} deg GT control"] = share(int(gpass.sum()), int(on_table.sum()), n_na=n_na)
            out[model] = cells
        return out
