"""Grasp transfer (PROTOCOL.md 7): host orchestration.

1. ``sample_grasps``: antipodal candidates on a mesh (``geometry.raycast.antipodal_candidates``,
   seeded), the first ``max_candidates`` valid ones in sample order tried at ``n_rolls`` rolls about
   the grasp axis (``roll0 + 2 pi k / n_rolls``); a candidate is kept at its first roll where the
   open Panda hand (80 mm) is collision-free against the mesh (``physics.panda.hand_collides``);
   the first ``max_grasps`` kept candidates are the grasps.
2. ``transfer``: grasps planned on the reconstruction (already in the ground-truth object frame, i.e.
   the reconstruction moved by its D1 similarity) checked on the ground truth: (a) the open hand does
   not collide with the ground truth; (b) rays from each open finger pad's centre along the closing
   axis hit the ground truth, and both hit normals are within ``friction_deg`` of the axis;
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

log = logging.getLogger("jaxeval")

REASONS = ("ok", "no_grasp", "collision", "no_contact", "normals", "shake_width", "shake_dropped",
           "shake_nonfinite", "gt_model_failed")


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Every constant of the grasp group (conf/grasp/default.yaml). Lengths metres, angles degrees."""

    enabled: bool = True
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
    grip_force: float = 70.0
    friction: float = 1.0
    density: float = 1000.0
    maxhullvert: int = 32
    max_pieces: int = 4
    width_tol: float | None = None  # off: soft contacts penetrate 5-13 mm at 70 N (see docs/grasp.md)
    min_gap: float = 0.001

    def shake(self):
        from ..physics.panda import ShakeConfig

        return ShakeConfig(timestep=self.timestep, close_time=self.close_time, lift_time=self.lift_time,
                           lift_speed=self.lift_speed, shake_time=self.shake_time,
                           shake_half_period=self.shake_half_period, shake_speed=self.shake_speed,
                           shake_ang_speed=self.shake_ang_speed, grip_force=self.grip_force,
                           friction=(float(self.friction), 0.005, 0.0001), density=self.density,
                           maxhullvert=self.maxhullvert, max_pieces=self.max_pieces, width_tol=self.width_tol,
                           min_gap=self.min_gap)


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
    b = 1024
    while b < n:
        b *= 2
    return b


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
    jt, jm = jnp.asarray(tris), jnp.asarray(mask)
    jc, jh = jnp.asarray(c, jnp.float32), jnp.asarray(h, jnp.float32)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        m = sl.stop - sl.start
        Rp = np.repeat(R[sl][:1], chunk, 0)
        tp = np.repeat(t[sl][:1], chunk, 0)
        Rp[:m], tp[:m] = R[sl], t[sl]
        col, ov = panda.hand_collides(jnp.asarray(Rp, jnp.float32), jnp.asarray(tp, jnp.float32), jc, jh, jt, jm,
                                      k_max=cfg.k_max)
        col, ov = np.asarray(col)[:m], np.asarray(ov)[:m]
        if ov.any():
            rows = np.where(ov.any(1))[0]
            dense = np.asarray(panda.boxes_collide(jnp.asarray(R[sl][rows], jnp.float32),
                                                   jnp.asarray(t[sl][rows], jnp.float32), jc, jh, jt, jm))
            col[rows] = dense
        out[sl] = col
    return out


def sample_grasps(mesh, cfg: GraspConfig, key) -> dict[str, np.ndarray]:
    """Antipodal grasps on ``mesh`` (metres, its own frame). Returns arrays over the kept grasps
    (at most ``max_grasps``): R [G, 3, 3] and t [G, 3] (hand -> mesh frame), p1, p2, axis [G, 3],
    width [G], roll [G]; plus counts n_candidates (valid antipodal pairs of n_samples), n_tried."""
    import jax.numpy as jnp

    from ..geometry import raycast

    tris, mask = _tris(mesh)
    tris, mask = _pad_tris(tris, mask, _bucket(len(tris)))
    c = raycast.antipodal_candidates(key, jnp.asarray(tris), jnp.asarray(mask), n=cfg.n_samples,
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
    # candidates in blocks (sample order); all rolls of a block in one batch
    block = max(1, 256 // cfg.n_rolls)
    for s in range(0, len(tried), block):
        ids = tried[s:s + block]
        rolls = c["roll0"][ids][:, None] + 2 * np.pi * np.arange(cfg.n_rolls)[None] / cfg.n_rolls
        rep = lambda a: np.repeat(a[ids], cfg.n_rolls, 0)  # noqa: E731
        R, t = raycast.grasp_frames(jnp.asarray(rep(c["p1"])), jnp.asarray(rep(c["p2"])), jnp.asarray(rep(c["axis"])),
                                    jnp.asarray(rolls.reshape(-1)), jnp.asarray(rep(c["depth"])))
        col = collide_open_hand(np.asarray(R), np.asarray(t), tris, mask, cfg).any(1).reshape(len(ids), cfg.n_rolls)
        for j, i in enumerate(ids):
            free = np.where(~col[j])[0]
            if len(free):
                kept.append(i)
                kept_roll.append(rolls[j, free[0]])
        if len(kept) >= cfg.max_grasps:
            break
    kept, kept_roll = np.asarray(kept[:cfg.max_grasps], np.int64), np.asarray(kept_roll[:cfg.max_grasps])
    if len(kept) == 0:
        return empty
    R, t = raycast.grasp_frames(jnp.asarray(c["p1"][kept]), jnp.asarray(c["p2"][kept]), jnp.asarray(c["axis"][kept]),
                                jnp.asarray(kept_roll, jnp.float32), jnp.asarray(c["depth"][kept]))
    return {"R": np.asarray(R, np.float64), "t": np.asarray(t, np.float64), "p1": c["p1"][kept].astype(np.float64),
            "p2": c["p2"][kept].astype(np.float64), "axis": c["axis"][kept].astype(np.float64),
            "width": c["width"][kept].astype(np.float64), "roll": kept_roll.astype(np.float64),
            "n_candidates": len(valid), "n_tried": len(tried)}


def contacts_on(R: np.ndarray, t: np.ndarray, mesh, cfg: GraspConfig) -> dict[str, np.ndarray]:
    """Check (b) on ``mesh``: from each open finger pad's centre (TCP -/+ 40 mm along the axis) a ray
    along the closing direction; contacts c1, c2 [G, 3], their distance ``gt_width`` [G], hit [G] and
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
    tris, mask = _pad_tris(tris, mask, _bucket(len(tris)))
    o = np.concatenate([o1, o2]).astype(np.float32)
    d = np.concatenate([ax, -ax]).astype(np.float32)
    tt, ff = raycast.first_hit(jnp.asarray(o), jnp.asarray(d), jnp.asarray(tris), jnp.asarray(mask), 0.0,
                               float(panda.MAX_OPENING), tile=cfg.tile)
    tt, ff = np.asarray(tt, np.float64), np.asarray(ff)
    nrm = np.asarray(raycast.face_normals(jnp.asarray(tris)))[np.clip(ff, 0, None)]
    hit = np.isfinite(tt[:g]) & np.isfinite(tt[g:])
    c1 = o1 + np.where(np.isfinite(tt[:g]), tt[:g], np.nan)[:, None] * ax
    c2 = o2 - np.where(np.isfinite(tt[g:]), tt[g:], np.nan)[:, None] * ax
    cos = np.cos(np.deg2rad(cfg.friction_deg))
    ok = hit & (np.sum(-nrm[:g] * ax, 1) >= cos) & (np.sum(nrm[g:] * ax, 1) >= cos)
    return {"c1": c1, "c2": c2, "gt_width": np.linalg.norm(c2 - c1, axis=1), "hit": hit, "normals_ok": ok}


def mass_properties(mesh, density: float) -> tuple[float, np.ndarray, np.ndarray, str]:
    """(mass kg, com [3], inertia about com [3, 3], how): the mesh's own if watertight, else its hull's."""
    m = mesh
    how = "mesh"
    if not (m.is_watertight and m.is_winding_consistent):
        m, how = mesh.convex_hull, "hull"
    mp = m.mass_properties
    vol = abs(float(mp.volume))
    if vol <= 0:
        raise ValueError("zero volume")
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
                            threshold=cfg.coacd_threshold, max_convex_hull=cfg.max_pieces, seed=0)
    return [(np.asarray(v), np.asarray(f)) for v, f in parts], f"coacd_{len(parts)}"


def shake_object(mesh, cfg: GraspConfig):
    """Ground-truth mesh -> (physics.shake.ShakeObject, how): convex pieces + mass properties."""
    from ..physics import shake

    try:
        mass, com, inertia, how_m = mass_properties(mesh, cfg.density)
        pieces, how_p = convex_pieces(mesh, cfg)
    except Exception as exc:  # noqa: BLE001
        return shake.ShakeObject("mass_failed", f"{type(exc).__name__}: {exc}"[:300]), ""
    return shake.build_object(pieces, mass, com, inertia, cfg.shake()), f"{how_p},mass_{how_m}"
