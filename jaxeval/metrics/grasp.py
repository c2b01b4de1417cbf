"""Grasp transfer (PROTOCOL.md 7): host orchestration.

1. ``sample_grasps``: antipodal candidates on a mesh (``geometry.raycast.antipodal_candidates``,
   seeded), the first ``max_candidates`` valid ones in sample order tried at ``n_rolls`` rolls about
   the grasp axis (``roll0 + 2 pi k / n_rolls``); a candidate is kept at its first roll where the
   open Panda hand (80 mm) is collision-free against the mesh (``physics.panda.hand_collides``);
   the first ``max_grasps`` kept candidates are the grasps.
2. ``transfer``: grasps planned on the reconstruction (already in the ground-truth object frame, i.e.
   the reconstruction moved by its D1 similarity) checked on the ground truth: (a) the open hand does
   not collide with the ground truth; (b) rays from each open finger pad's centre along the closing
   axis hit the ground truth, both hit normals are within ``friction_deg`` of the axis, and the
   width between the hits is within ``width_tol`` of the planned width (libfranka ``grasp()``
   semantics: the fingers stop at the ground truth, a width off by more than epsilon fails);
   (c) the close-lift-shake test in MJX (``physics.shake``) on a convex decomposition of the ground
   truth, all grasps of all objects and models in one compiled kernel.
3. rows of ``grasps.parquet``, per-object and per-model statistics (``stats_grasp``), and the Plugin.

The grasp test is invariant to a rigid motion of object and hand together, and the hand approaches
along gravity in the shake test, so every check runs in the ground-truth object frame (the scene
pose does not change a verdict).
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
from typing import Any

import numpy as np
from ..types import COARSE_BUCKETS, bucket_size, pow2_at_least, to_device

log = logging.getLogger("jaxeval")

REASONS = ("ok", "no_grasp", "collision", "no_contact", "normals", "width", "shake_width", "shake_dropped",
           "shake_nonfinite", "gt_model_failed")


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Every constant of the grasp group (conf/grasp/default.yaml). Lengths metres, angles degrees."""

    enabled: bool = True
    models: tuple[str, ...] = ()  # models whose reconstructions get grasps (empty: every model); others: grasp_status not_selected
    n_samples: int = 5000  # surface samples per mesh
    cone_deg: float = 11.25  # approach jitter about the inward normal (pi / 16)
    depth_jitter: float = 0.005  # m, TCP offset along the approach, uniform in [-, +]
    max_width: float = 0.08  # m (Panda maximum opening)
    friction_deg: float = 22.5  # friction cone half-angle (mu ~ 0.414)
    n_rolls: int = 50
    max_grasps: int = 10
    max_candidates: int = 64  # valid candidates tried (in sample order) before giving up
    k_max: int = 512  # broad-phase triangles per hand box and pose (overflow reruns the exact dense test)
    decomposition: str = "coacd"  # coacd | hull: convex pieces of the ground truth for MJX
    coacd_threshold: float = 0.05
    coacd_resolution: int = 500  # CoACD sampling resolution (its default 2000 took > 5 min on the 16k-face mug)
    coacd_mcts_iterations: int = 20
    gt_control: bool = True
    chunk: int = 64  # grasps per MJX launch
    models_per_chunk: int = 16
    tile: int = 256  # faces per ray-kernel tile
    # shake (physics.panda.ShakeConfig)
    timestep: float = 0.002
    close_time: float = 0.5
    lift_time: float = 0.4
    lift_speed: float = 0.1
    shake_time: float = 2.0
    shake_half_period: float = 0.5
    shake_speed: float = 0.2
    shake_ang_speed: float = 1.5
    grip_force: float = 20.0  # N per finger: at 70 N (Panda continuous) the 50 g fingers chatter and shake objects out (5/40 held; README "Grasp transfer")
    friction: float = 1.0
    mass_source: str = "ycb"  # ycb: the published YCB mass (Calli et al. 2015, jaxeval.datasets.ycb_masses) for a YCB object id, else `density`; density: always `density`
    density: float = 1000.0  # kg/m^3, uniform over the ground truth's volume (fallback for objects without a published mass; MuJoCo's default)
    hand_geom: str = "spheres"  # shake hand: spheres (finger pads and palm as sphere grids: one contact per sphere in MJX and MuJoCo C) | capsule (the engines' contact sets differ: 34/40 agreement)
    pad_rows: int = 8  # spheres per finger-pad column (2 columns, radius 6 mm, spacing 6 mm: the envelope dips 0.8 mm)
    palm_spheres: int = 11  # spheres along the palm (radius 29.2 mm, spacing 14.7 mm: the envelope dips 0.9 mm)
    maxhullvert: int = 32
    max_pieces: int = 4
    width_tol: float | None = 0.005  # m, check (b): |ground-truth contact width - planned width| (libfranka grasp() epsilon); None: off
    shake_width_tol: float | None = None  # the same test on the simulated closed width (off: soft contacts penetrate 5-13 mm at 70 N)
    min_gap: float = 0.001

    def shake(self):
        from ..physics.panda import ShakeConfig

        return ShakeConfig(timestep=self.timestep, close_time=self.close_time, lift_time=self.lift_time,
                           lift_speed=self.lift_speed, shake_time=self.shake_time,
                           shake_half_period=self.shake_half_period, shake_speed=self.shake_speed,
                           shake_ang_speed=self.shake_ang_speed, grip_force=self.grip_force,
                           friction=(float(self.friction), 0.005, 0.0001), density=self.density,
                           maxhullvert=self.maxhullvert, max_pieces=self.max_pieces, width_tol=self.shake_width_tol,
                           min_gap=self.min_gap, hand_geom=self.hand_geom, pad_rows=self.pad_rows,
                           palm_spheres=self.palm_spheres)


def config_from_dict(d: dict | None) -> GraspConfig:
    d = dict(d or {})
    names = {f.name for f in dataclasses.fields(GraspConfig)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown grasp config keys: {sorted(unknown)}")
    return GraspConfig(**d)


def _key(seed: int, *ids: Any):
    import jax

    h = hashlib.sha256(("|".join(map(str, (seed,) + ids))).encode()).digest()
    return jax.random.PRNGKey(int.from_bytes(h[:4], "little"))


def _tris(mesh) -> tuple[np.ndarray, np.ndarray]:
    tris = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces, np.int64)]
    return tris.astype(np.float32), np.ones(len(tris), bool)


def _pad_tris(tris: np.ndarray, mask: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad to a bucket of ``size`` faces (masked copies of face 0) so shapes repeat across meshes."""
    n = len(tris)
    if n >= size:
        return tris, mask
    return (np.concatenate([tris, np.repeat(tris[:1], size - n, 0)]), np.concatenate([mask, np.zeros(size - n, bool)]))


def _bucket(n: int) -> int:
    """The hand collision kernel's face padding (its cost grows with it): the smallest 1024 * 2**k >= n."""
    return pow2_at_least(n, 1024)


def _ray_bucket(n: int) -> int:
    """The ray kernels' face padding: ``types.COARSE_BUCKETS`` (``raycast.first_hit`` stops after the
    last real face, so coarse padding costs nothing and saves compiles)."""
    return bucket_size(n, COARSE_BUCKETS)


def hand_boxes():
    from ..physics import panda

    return panda.HandGeometry(panda.MAX_OPENING).boxes()


def collide_open_hand(R: np.ndarray, t: np.ndarray, tris: np.ndarray, mask: np.ndarray, cfg: GraspConfig,
                      chunk: int = 256) -> np.ndarray:
    """Open hand at poses R [P, 3, 3], t [P, 3] against a padded mesh -> collides [P, 3] (palm,
    finger 1, finger 2). Broad phase + exact SAT; overflowing poses rerun densely (exact)."""
    import jax.numpy as jnp

    from ..physics import panda

    c, h = hand_boxes()
    n = len(R)
    out = np.zeros((n, 3), bool)
    if n == 0:
        return out
    jt, jm = to_device(tris), to_device(mask)
    jc, jh = to_device(c, jnp.float32), to_device(h, jnp.float32)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        m = sl.stop - sl.start
        size = max(16, int(2 ** np.ceil(np.log2(m))))  # few fixed shapes, little padding
        Rp = np.repeat(R[sl][:1], size, 0)
        tp = np.repeat(t[sl][:1], size, 0)
        Rp[:m], tp[:m] = R[sl], t[sl]
        col, ov = panda.hand_collides(to_device(Rp, jnp.float32), to_device(tp, jnp.float32), jc, jh, jt, jm,
                                      k_max=cfg.k_max)
        col, ov = np.asarray(col)[:m], np.asarray(ov)[:m]
        if ov.any():
            rows = np.where(ov.any(1))[0]
            dense = np.asarray(panda.boxes_collide(to_device(R[sl][rows], jnp.float32),
                                                   to_device(t[sl][rows], jnp.float32), jc, jh, jt, jm))
            col[rows] = dense
        out[sl] = col
    return out


def _frames(c: dict, sel: np.ndarray, roll: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``raycast.grasp_frames`` of candidates ``sel`` at ``roll`` [len(sel)], called at a multiple of
    ``size`` rows (padding repeats the first row; every row is computed on its own, so the result is
    the unpadded call's): its eager ops compile for one shape instead of one per block of survivors
    -> R [len(sel), 3, 3], t [len(sel), 3] numpy."""
    import jax.numpy as jnp

    from ..geometry import raycast

    m = len(sel)
    pad = np.concatenate([np.arange(m), np.zeros(-m % size, np.int64)])
    rows = np.asarray(sel)[pad]
    R, t = raycast.grasp_frames(to_device(c["p1"][rows]), to_device(c["p2"][rows]), to_device(c["axis"][rows]),
                                to_device(np.asarray(roll)[pad]), to_device(c["depth"][rows]))
    return np.asarray(R)[:m], np.asarray(t)[:m]


def sample_grasps(mesh, cfg: GraspConfig, key) -> dict[str, np.ndarray]:
    """Antipodal grasps on ``mesh`` (metres, its own frame). Returns arrays over the kept grasps
    (at most ``max_grasps``): R [G, 3, 3] and t [G, 3] (hand -> mesh frame), p1, p2, axis [G, 3],
    width [G], roll [G]; plus counts n_candidates (valid antipodal pairs of n_samples), n_tried."""
    import jax.numpy as jnp

    from ..geometry import raycast

    tris, mask = _tris(mesh)
    hand = _pad_tris(tris, mask, _bucket(len(tris)))  # the collision kernel's padding
    tris, mask = _pad_tris(tris, mask, _ray_bucket(len(tris)))
    c = raycast.antipodal_candidates(key, to_device(tris), to_device(mask), n=cfg.n_samples,
                                     cone_rad=float(np.deg2rad(cfg.cone_deg)), depth_jitter=cfg.depth_jitter,
                                     max_width=cfg.max_width, friction_deg=cfg.friction_deg, tile=cfg.tile)
    c = {k: np.asarray(v) for k, v in c.items()}
    valid = np.where(c["valid"])[0]
    tried = valid[:cfg.max_candidates]
    empty = {"R": np.zeros((0, 3, 3)), "t": np.zeros((0, 3)), "p1": np.zeros((0, 3)), "p2": np.zeros((0, 3)),
             "axis": np.zeros((0, 3)), "width": np.zeros(0), "roll": np.zeros(0),
             "n_candidates": len(valid), "n_tried": len(tried)}
    if len(tried) == 0:
        return empty
    kept, kept_roll = [], []
    # candidates in blocks (sample order); rolls in rounds, each round testing only the candidates of
    # the block still without a free roll, stopping once the first ``needed`` candidates in sample
    # order are decided (same grasps as testing every roll of every candidate)
    block = max(8, 2 * cfg.max_grasps)
    for s in range(0, len(tried), block):
        ids = tried[s:s + block]
        needed = cfg.max_grasps - len(kept)
        first = np.full(len(ids), -1)
        open_ = np.arange(len(ids))
        early = False
        for r in range(cfg.n_rolls):
            if len(open_) == 0:
                break
            sel = ids[open_]
            roll = c["roll0"][sel] + 2 * np.pi * r / cfg.n_rolls
            R, t = _frames(c, sel, roll, block)
            free = ~collide_open_hand(R, t, *hand, cfg).any(1)
            first[open_[free]] = r
            open_ = open_[~free]
            # decided prefix: accepted candidates before the first undecided one
            lead = open_[0] if len(open_) else len(ids)
            if len(open_) and np.sum(first[:lead] >= 0) >= needed:
                early = True
                break
        # without an early stop every candidate is decided (rolls exhausted: no free roll)
        lead = open_[0] if (early and len(open_)) else len(ids)
        for j in range(lead):
            if first[j] >= 0:
                kept.append(ids[j])
                kept_roll.append(c["roll0"][ids[j]] + 2 * np.pi * first[j] / cfg.n_rolls)
        if len(kept) >= cfg.max_grasps:
            break
    kept, kept_roll = np.asarray(kept[:cfg.max_grasps], np.int64), np.asarray(kept_roll[:cfg.max_grasps])
    if len(kept) == 0:
        return empty
    R, t = _frames(c, kept, kept_roll.astype(np.float32), block)
    return {"R": np.asarray(R, np.float64), "t": np.asarray(t, np.float64), "p1": c["p1"][kept].astype(np.float64),
            "p2": c["p2"][kept].astype(np.float64), "axis": c["axis"][kept].astype(np.float64),
            "width": c["width"][kept].astype(np.float64), "roll": kept_roll.astype(np.float64),
            "n_candidates": len(valid), "n_tried": len(tried)}


def contacts_on(R: np.ndarray, t: np.ndarray, mesh, cfg: GraspConfig) -> dict[str, np.ndarray]:
    """Check (b) on ``mesh``: ``t`` [G, 3] the planned contacts' midpoint; from each open finger pad
    (midpoint -/+ 40 mm along the axis = R[:, :, 0]) a ray along the closing direction; contacts c1, c2 [G, 3], their distance ``gt_width`` [G], hit [G] and
    normals_ok [G] (both outward normals within friction_deg of the pushing direction)."""
    import jax.numpy as jnp

    from ..geometry import raycast
    from ..physics import panda

    g = len(R)
    if g == 0:
        z = np.zeros((0, 3))
        return {"c1": z, "c2": z, "gt_width": np.zeros(0), "hit": np.zeros(0, bool), "normals_ok": np.zeros(0, bool)}
    ax = R[:, :, 0]
    o1 = t - ax * panda.MAX_OPENING / 2
    o2 = t + ax * panda.MAX_OPENING / 2
    tris, mask = _tris(mesh)
    nf = len(tris)
    tris, mask = _pad_tris(tris, mask, _ray_bucket(nf))
    rays = 2 * pow2_at_least(g, 8)  # fixed launch sizes: padding rows repeat the first ray
    o = np.concatenate([o1, o2]).astype(np.float32)
    d = np.concatenate([ax, -ax]).astype(np.float32)
    o, d = (np.concatenate([a, np.repeat(a[:1], rays - 2 * g, 0)]) for a in (o, d))
    tt, ff = raycast.first_hit(to_device(o), to_device(d), to_device(tris), to_device(mask), 0.0,
                               float(panda.MAX_OPENING), tile=cfg.tile)
    tt, ff = np.asarray(tt, np.float64)[:2 * g], np.asarray(ff)[:2 * g]
    nrm = raycast.face_normals(tris[:nf])[np.clip(ff, 0, None)]  # numpy in, numpy out: no compile
    hit = np.isfinite(tt[:g]) & np.isfinite(tt[g:])
    c1 = o1 + np.where(np.isfinite(tt[:g]), tt[:g], np.nan)[:, None] * ax
    c2 = o2 - np.where(np.isfinite(tt[g:]), tt[g:], np.nan)[:, None] * ax
    cos = np.cos(np.deg2rad(cfg.friction_deg))
    ok = hit & (np.sum(-nrm[:g] * ax, 1) >= cos) & (np.sum(nrm[g:] * ax, 1) >= cos)
    return {"c1": c1, "c2": c2, "gt_width": np.linalg.norm(c2 - c1, axis=1), "hit": hit, "normals_ok": ok}


def mass_properties(mesh, density: float, mass: float | None = None) -> tuple[float, np.ndarray, np.ndarray, str]:
    """(mass kg, com [3], inertia about com [3, 3], how): uniform density over the mesh's own volume if
    watertight, else its hull's; with ``mass`` (kg, e.g. a published object mass) the density is
    ``mass / volume`` (same centre of mass, inertia scaled)."""
    m = mesh
    how = "mesh"
    if not (m.is_watertight and m.is_winding_consistent):
        m, how = mesh.convex_hull, "hull"
    mp = m.mass_properties
    vol = abs(float(mp.volume))
    if vol <= 0:
        raise ValueError("zero volume")
    if mass is not None:
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"mass {mass!r} must be positive")
        density = float(mass) / vol
    inertia = np.asarray(mp.inertia, np.float64) * density * np.sign(mp.volume)
    return vol * density, np.asarray(mp.center_mass, np.float64), inertia, how


def convex_pieces(mesh, cfg: GraspConfig) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Convex pieces of ``mesh`` for MJX: CoACD (``decomposition=coacd``, at most ``max_pieces``,
    seeded) or the convex hull."""
    if cfg.decomposition == "hull" or cfg.max_pieces == 1:
        h = mesh.convex_hull
        return [(np.asarray(h.vertices), np.asarray(h.faces))], "hull"
    if cfg.decomposition != "coacd":
        raise ValueError(f"unknown decomposition {cfg.decomposition!r}")
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)),
                            threshold=cfg.coacd_threshold, max_convex_hull=cfg.max_pieces, seed=0,
                            preprocess_mode="off" if mesh.is_watertight else "auto", resolution=cfg.coacd_resolution,
                            mcts_iterations=cfg.coacd_mcts_iterations, mcts_max_depth=2, mcts_nodes=10)
    return [(np.asarray(v), np.asarray(f)) for v, f in parts], f"coacd_{len(parts)}"


def object_mass(object_id, cfg: GraspConfig) -> tuple[float | None, str]:
    """(mass kg or None, source): the published YCB mass for a YCB object id when ``mass_source`` is
    ``ycb`` (``jaxeval.datasets.ycb_masses``), else None (uniform ``density``)."""
    if cfg.mass_source == "density":
        return None, "density"
    if cfg.mass_source != "ycb":
        raise ValueError(f"unknown mass_source {cfg.mass_source!r}")
    from ..datasets.ycb_masses import published_mass

    m = published_mass(object_id)
    return (m, "ycb") if m is not None else (None, "density")


def shake_object(mesh, cfg: GraspConfig, object_id=None):
    """Ground-truth mesh -> (physics.shake.ShakeObject, how): convex pieces + mass properties (the
    published mass of ``object_id`` where known, ``object_mass``)."""
    from ..physics import shake

    try:
        pm, how_src = object_mass(object_id, cfg)
        mass, com, inertia, how_m = mass_properties(mesh, cfg.density, pm)
        how_m = f"{how_m}_{how_src}"
        pieces, how_p = convex_pieces(mesh, cfg)
    except Exception as exc:  # noqa: BLE001
        return shake.ShakeObject("mass_failed", f"{type(exc).__name__}: {exc}"[:300]), ""
    return shake.build_object(pieces, mass, com, inertia, cfg.shake()), f"{how_p},mass_{how_m}"


# ----------------------------------------------------------------------------------------------
# transfer, rows and the plugin

GT_CONTROL = "gt_control"
GRASP_KEYS = ("model", "dataset", "scene_id", "object_id", "grasp")


@dataclasses.dataclass
class GraspItem:
    """One (model, object) to evaluate: ``plan`` is the mesh grasps are planned on, already in the
    ground-truth object frame (a reconstruction moved by its D1 similarity, or the ground truth itself
    for the control); ``gt`` the ground truth (object frame). ``plan is None``: flagged, no grasps."""

    model: str
    dataset: str
    scene_id: Any
    object_id: str
    gt: Any
    plan: Any
    status: str = "ok"


def _gt_key(mesh) -> str:
    h = hashlib.sha256(np.ascontiguousarray(np.asarray(mesh.vertices, np.float32)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(mesh.faces, np.int32)).tobytes())
    return h.hexdigest()[:16]


def evaluate_items(items: list[GraspItem], cfg: GraspConfig, seed: int = 0, shake_on: bool = True,
                   shake_cache: dict | None = None) -> list[dict]:
    """Every check for every item; one row per grasp, plus one row with ``grasp = -1`` and reason
    ``no_grasp`` (or the item's status) for an item without any grasp (flagged, never dropped).
    The shake runs once over all grasps that passed (a) and (b), all objects in one kernel."""
    from ..physics import shake

    cache = shake_cache if shake_cache is not None else {}
    rows: list[dict] = []
    pending = []  # (row index, gt key, R, t, planned width)
    for it in items:
        base = {"model": it.model, "dataset": it.dataset, "scene_id": it.scene_id, "object_id": it.object_id}
        if it.plan is None or it.gt is None:
            rows.append({**base, "grasp": -1, "status": it.status or "unaligned", "reason": it.status or "unaligned",
                         "success": False})
            continue
        try:
            g = sample_grasps(it.plan, cfg, _key(seed, it.model, it.dataset, it.scene_id, it.object_id))
        except Exception as exc:  # noqa: BLE001 - flagged row, never a crash
            rows.append({**base, "grasp": -1, "status": "sampling_failed", "reason": f"{type(exc).__name__}: {exc}"[:200],
                         "success": False})
            continue
        if len(g["width"]) == 0:
            rows.append({**base, "grasp": -1, "status": "ok", "reason": "no_grasp", "success": False,
                         "n_candidates": g["n_candidates"], "n_tried": g["n_tried"]})
            continue
        tris, mask = _tris(it.gt)
        col = collide_open_hand(g["R"], g["t"], *_pad_tris(tris, mask, _bucket(len(tris))), cfg)
        con = contacts_on(g["R"], 0.5 * (g["p1"] + g["p2"]), it.gt, cfg)
        key = _gt_key(it.gt) + "|" + str(it.object_id)  # the mass may come from the object id
        for j in range(len(g["width"])):
            r = {**base, "grasp": j, "status": "ok", "n_candidates": g["n_candidates"], "n_tried": g["n_tried"],
                 "width": float(g["width"][j]), "roll": float(g["roll"][j]),
                 "tcp": g["t"][j].tolist(), "rot": g["R"][j].reshape(-1).tolist(),
                 "p1": g["p1"][j].tolist(), "p2": g["p2"][j].tolist(),
                 "gt_c1": con["c1"][j].tolist(), "gt_c2": con["c2"][j].tolist(), "gt_width": float(con["gt_width"][j]),
                 "collision_free": bool(~col[j].any()), "collision_palm": bool(col[j, 0]),
                 "collision_fingers": bool(col[j, 1] | col[j, 2]),
                 "contact": bool(con["hit"][j]), "normals_ok": bool(con["normals_ok"][j])}
            if col[j].any():
                r["reason"] = "collision"
            elif not con["hit"][j]:
                r["reason"] = "no_contact"
            elif not con["normals_ok"][j]:
                r["reason"] = "normals"
            elif cfg.width_tol is not None and abs(con["gt_width"][j] - g["width"][j]) > cfg.width_tol:
                r["reason"] = "width"
            else:
                r["reason"] = ""
            r["success"] = r["reason"] == ""
            rows.append(r)
            if r["success"] and shake_on:
                pending.append((len(rows) - 1, key, it.gt, g["R"][j], g["t"][j], float(g["width"][j])))
    if pending:
        sc = cfg.shake()
        keys = []
        for _, key, gt, *_ in pending:
            if key not in cache:
                cache[key] = shake_object(gt, cfg, key.split("|", 1)[1])
            if key not in keys:
                keys.append(key)
        objs = [cache[k][0] for k in keys]
        ok_objs = [o.status == "ok" for o in objs]
        run = [p for p in pending if ok_objs[keys.index(p[1])]]
        for p in pending:
            if not ok_objs[keys.index(p[1])]:
                rows[p[0]].update(reason="gt_model_failed", success=False, shake_status=cache[p[1]][0].reason)
        if run:
            idx = np.array([keys.index(p[1]) for p in run])
            R = np.stack([p[3] for p in run])
            t = np.stack([p[4] for p in run])
            w = np.array([p[5] for p in run])
            q0 = shake.initial_qpos(R, t, sc)
            res = shake.simulate(objs, idx, q0, sc, chunk=cfg.chunk, models_per_chunk=cfg.models_per_chunk)
            held, why = shake.verdict(res, w, sc)
            for n, p in enumerate(run):
                rows[p[0]].update(shake_gap_close=float(res["gap_close"][n]), shake_gap_end=float(res["gap_end"][n]),
                                  shake_held=bool(held[n]), gt_pieces=cache[p[1]][1],
                                  gt_mass_kg=float(cache[p[1]][0].mass),
                                  reason=str(why[n]), success=bool(held[n]))
    for r in rows:
        r["shake"] = bool(shake_on)
    return rows


def object_stats(rows: list[dict]) -> list[dict]:
    """Per (model, dataset, scene, object): grasps sampled, successes, success rate (0 with no grasp),
    has_grasp flag and the share's Wilson interval."""
    from ..stats_grasp import share

    groups: dict = {}
    for r in rows:
        groups.setdefault((r["model"], r["dataset"], r["scene_id"], r["object_id"]), []).append(r)
    out = []
    for (m, d, s, o), rs in groups.items():
        gs = [r for r in rs if r.get("grasp", -1) >= 0]
        k = sum(bool(r["success"]) for r in gs)
        sh = share(k, len(gs))
        out.append({"model": m, "dataset": d, "scene_id": s, "object_id": o, "n_grasps": len(gs), "n_success": k,
                    "success_rate": (k / len(gs)) if gs else 0.0, "has_grasp": bool(gs),
                    "ci_low": sh["ci_low"], "ci_high": sh["ci_high"],
                    "flag": "" if gs else (rs[0].get("reason") or "no_grasp")})
    return out


def model_shares(rows: list[dict]) -> dict[str, dict]:
    """model -> share of successful grasps over all sampled grasps {k, n, share, ci_low, ci_high},
    plus n_objects and n_objects_without_grasp."""
    from ..stats_grasp import share

    out = {}
    for m in sorted({r["model"] for r in rows}):
        rs = [r for r in rows if r["model"] == m]
        gs = [r for r in rs if r.get("grasp", -1) >= 0]
        objs = {(r["dataset"], r["scene_id"], r["object_id"]) for r in rs}
        with_g = {(r["dataset"], r["scene_id"], r["object_id"]) for r in gs}
        out[m] = {**share(sum(bool(r["success"]) for r in gs), len(gs)), "n_objects": len(objs),
                  "n_objects_without_grasp": len(objs - with_g)}
    return out


class GraspMetric:
    """Plugin ``grasp``: grasps planned on each aligned reconstruction (its D1 similarity moves it into
    the ground-truth frame) and checked on the ground truth; the ground-truth control (grasps planned
    on the ground truth) once per distinct ground-truth mesh, reported as model ``gt_control``.
    Columns ``grasp_*`` on object rows; table ``grasps`` (one row per grasp, or one flagged row per
    object without a grasp)."""

    name = "grasp"
    status_column = "grasp_status"  # why an object has no verdict (n/a reasons in the summary)
    Config = GraspConfig
    tables = {"grasps": GRASP_KEYS}

    def __init__(self, cfg: GraspConfig, ctx=None):
        self.cfg = cfg if isinstance(cfg, GraspConfig) else config_from_dict(dict(cfg))
        self.seed = int(getattr(ctx, "seed", 0) or 0)
        self.shake_on = bool(getattr(self.cfg, "enabled", True)) and self.cfg.shake_time > 0
        self._controls_done: set = set()
        self._shake_cache: dict = {}

    def evaluate(self, scenes) -> dict[str, list[dict]]:
        if not self.cfg.enabled:
            return {}
        items, owners = [], []
        for sr in scenes:
            model = getattr(sr.source, "name", str(sr.source))
            if self.cfg.models and model not in self.cfg.models:
                for o in sr.objects:
                    o.row["grasp_status"] = "not_selected"
                continue
            for o in sr.objects:
                obj = o.item.obj
                ds = getattr(o.item.scene, "dataset", "") if hasattr(o.item, "scene") else ""
                sid = getattr(o.item.scene, "scene_id", None) if hasattr(o.item, "scene") else None
                oid = str(getattr(obj, "object_id", ""))
                plan = None
                status = o.row.get("status") or "failed"
                if o.ok and o.rec is not None and o.gt is not None:
                    try:
                        plan = o.rec.copy().apply_transform(np.asarray(o.similarity, np.float64))
                        status = "ok"
                    except Exception as exc:  # noqa: BLE001
                        status = f"transform_failed: {exc}"[:100]
                items.append(GraspItem(model, str(ds), sid, oid, o.gt, plan, status))
                owners.append(o)
                gk = None if o.gt is None else _gt_key(o.gt)
                if self.cfg.gt_control and gk is not None and gk not in self._controls_done:
                    self._controls_done.add(gk)
                    items.append(GraspItem(GT_CONTROL, str(ds), sid, oid, o.gt, o.gt, "ok"))
                    owners.append(None)
        try:
            rows = evaluate_items(items, self.cfg, self.seed, self.shake_on, self._shake_cache)
        except Exception as exc:  # noqa: BLE001 - never raise: status column on every object
            log.exception("grasp evaluation failed")
            for o in owners:
                if o is not None:
                    o.row["grasp_status"] = f"failed: {type(exc).__name__}"
            return {}
        stats = {(s["model"], s["dataset"], s["scene_id"], s["object_id"]): s for s in object_stats(rows)}
        for it, o in zip(items, owners):
            if o is None:
                continue
            s = stats.get((it.model, it.dataset, it.scene_id, it.object_id))
            if s is None:
                continue
            o.row.update(grasp_status=s["flag"] or "ok", grasp_n=s["n_grasps"], grasp_success=s["n_success"],
                         grasp_rate=s["success_rate"], grasp_has_grasp=s["has_grasp"], grasp_shake=self.shake_on)
        return {"grasps": rows}

    @staticmethod
    def summary(t, cfg) -> str:
        from ..stats_grasp import loess_band, pearson_chamfer_success

        g = t.get("grasps") if hasattr(t, "get") else None
        if g is None or len(g) == 0:
            return ""
        rows = g.to_dict("records")
        sh = model_shares(rows)
        ctrl = sh.get(GT_CONTROL)
        lines = ["## Grasp transfer (PROTOCOL.md 7)", "",
                 "| model | success | 95% CI | grasps | objects | objects without grasp |", "|---|---|---|---|---|---|"]
        for m, s in sh.items():
            lines.append(f"| {m} | {s['share']:.1%} | [{s['ci_low']:.1%}, {s['ci_high']:.1%}] | {s['n']} | "
                         f"{s['n_objects']} | {s['n_objects_without_grasp']} |")
        if ctrl is not None:
            lines += ["", f"GT control (grasps planned on the ground truth): {ctrl['share']:.1%} "
                          f"[{ctrl['ci_low']:.1%}, {ctrl['ci_high']:.1%}] of {ctrl['n']}."]
        if not bool(g["shake"].all()):
            lines += ["", "Shake test OFF at this setting: success = checks (a) collision-free and (b) contact normals only."]
        obj = t.objects if hasattr(t, "objects") else None
        if obj is not None and "cd" in getattr(obj, "columns", []):
            os_ = [s for s in object_stats(rows) if s["model"] != GT_CONTROL]
            cd = {(str(r.get("model")), str(r.get("object_id"))): r.get("cd") for r in obj.to_dict("records")}
            x = np.array([cd.get((s["model"], s["object_id"]), np.nan) for s in os_], np.float64)
            y = np.array([s["success_rate"] for s in os_])
            hg = np.array([s["has_grasp"] for s in os_])
            pr = pearson_chamfer_success(x, y, hg)
            lines += ["", f"Chamfer vs grasp success per object: Pearson r = {pr['r_all']:.2f} (n = {pr['n_all']}), "
                          f"r = {pr['r_valid']:.2f} without objects lacking a valid grasp (n = {pr['n_valid']})."]
            lb = loess_band(x, y, n_boot=200)
            if np.isfinite(lb["fit"]).any():
                lines.append(f"LOESS (frac 2/3, 95% bootstrap band) over {lb['n']} objects: success "
                             f"{np.nanmax(lb['fit']):.2f} at the lowest Chamfer, {lb['fit'][-1]:.2f} at the highest.")
        return "\n".join(lines) + "\n"

    @staticmethod
    def verdict(t, cfg) -> dict[str, dict]:
        g = t.get("grasps") if hasattr(t, "get") else None
        if g is None or len(g) == 0:
            return {}
        sh = model_shares(g.to_dict("records"))
        return {m: {"grasp": {k: s[k] for k in ("k", "n", "share", "ci_low", "ci_high")}} for m, s in sh.items()}
