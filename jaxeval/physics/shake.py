"""The close-lift-shake test of grasps in MJX, batched over every grasp of every object in one
compiled kernel, and the same protocol in MuJoCo C (the reference).

Model (``panda.build_shake_mjmodel``): a mocap Panda hand (palm and two position-controlled prismatic
fingers as sphere grids, ``ShakeConfig.hand_geom``) and one free object made of exactly ``cfg.max_pieces`` convex meshes (a
convex decomposition of the ground truth, padded with 0.5 mm tetrahedra inside piece 0, which the
hand cannot reach without penetrating piece 0 first). World = the hand's TCP frame at t = 0, with
gravity along +z (the approach points down); the object is placed in it through its free joint.

Protocol per grasp (``panda.hand_trajectory``, shared by all grasps): close with gravity off
(``close_time``), lift against gravity (``lift_time``), then shake: translate along the approach and
rotate about the hand's y axis, reversing every ``shake_half_period``. Outputs per grasp: the finger
gap after the close and at the end (m), and whether the state stayed finite.

Batching (as D3, ``jaxeval.physics.mjx_model``): MJX ``Model`` fields typed as numpy arrays are static
metadata hashed by content, so each object's model is rebuilt on the static metadata of ONE template
(``template``), its hull arrays padded to fixed sizes (repeating vertex 0 / the last face or edge,
exact for the support-function tests); a leading model axis [M, ...] is vmapped with a model index
per grasp. Only fields in ``mjx_model.STATIC_FIELDS_ALLOWED_TO_DIFFER`` may differ between objects
(checked in tests/test_grasp.py).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import panda
from .mjx_model import SimConfig, _MJX_LOCK, _check_convex, pad_convex, read_leaves
from .rollout_host import mat_to_quat
from ..types import to_device

DUMMY_SIZE = 0.0005  # m


def _pad_cfg(cfg: panda.ShakeConfig) -> SimConfig:
    return SimConfig(maxhullvert=cfg.maxhullvert)


def dummy_piece(center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 0.5 mm tetrahedron (vertices [4, 3], faces [4, 3]) at ``center`` (a padding piece)."""
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64) * DUMMY_SIZE + center
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    return v, f


def _template_pieces(cfg: panda.ShakeConfig):
    """Template object: a generic-rotated box (not a "simple" body) and dummies; inertia generic."""
    from scipy.spatial.transform import Rotation

    Rm = Rotation.from_rotvec([0.3, -0.5, 0.7]).as_matrix()
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * [0.025, 0.02, 0.015]
    v = corners @ Rm.T + [0.011, -0.007, 0.013]
    from scipy.spatial import ConvexHull

    f = ConvexHull(v).simplices
    pieces = [(v, f)] + [dummy_piece(v.mean(0)) for _ in range(cfg.max_pieces - 1)]
    I = Rm @ np.diag([2e-4, 3e-4, 4e-4]) @ Rm.T  # noqa: E741
    return pieces, 0.3, np.array([0.011, -0.007, 0.013]), I


@dataclasses.dataclass
class ShakeObject:
    """One object ready for the shake test. ``status != "ok"``: nothing else is meaningful."""

    status: str
    reason: str = ""
    leaves: list | None = None
    mj: object = None  # the MjModel (MuJoCo C reference uses it as is)
    mass: float = float("nan")
    n_pieces: int = 0


@functools.lru_cache(maxsize=4)
def template(cfg: panda.ShakeConfig):
    """(treedef, leaf sources, device template model, qpos addresses) shared by every object of ``cfg``."""
    from mujoco import mjx

    mj = panda.build_shake_mjmodel(*_template_pieces(cfg), cfg)
    obj = mj.nbody - 1
    nv = mj.nv
    if int(mj.body_simple[obj]) != 0:
        raise RuntimeError("shake template object body is simple: canonical models would drop inertia couplings")
    with _MJX_LOCK:
        mx = mjx.put_model(mj)
    sc = _pad_cfg(cfg)
    mx = mx.replace(_impl=mx._impl.replace(mesh_convex=tuple(pad_convex(c, sc) for c in mx._impl.mesh_convex)))
    leaves, treedef = jax.tree_util.tree_flatten(mx)
    sources = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(mx)[0]:
        keys = tuple(getattr(k, "name", getattr(k, "idx", None)) for k in path)
        sources.append((keys, np.dtype(leaf.dtype), tuple(np.shape(leaf))))
    adr = {"finger": [int(mj.jnt_qposadr[mj.joint(f"slide{k}").id]) for k in (1, 2)],
           "obj": int(mj.jnt_qposadr[mj.njnt - 1]), "nq": int(mj.nq), "nv": nv,
           "qpos0": np.array(mj.qpos0, np.float64)}
    tmpl = jax.tree_util.tree_unflatten(treedef, [to_device(x) for x in leaves])
    return treedef, tuple(sources), tmpl, adr


def model_leaves(mj, cfg: panda.ShakeConfig) -> list[np.ndarray]:
    """Canonical leaves of ``mj`` in the template's order, read straight from the MjModel plus MJX's
    own hull processing per piece (``mujoco.mjx._src.mesh.convex``), hulls padded."""
    from mujoco.mjx._src import mesh as mjx_mesh
    from mujoco.mjx._src.types import ConvexMesh

    sc = _pad_cfg(cfg)
    padded = []
    for k in range(mj.nmesh):
        c = mjx_mesh.convex(mj, k)
        c = ConvexMesh(*[np.asarray(getattr(c, f)) for f in ("vert", "face", "face_normal", "edge", "edge_face_normal")])
        _check_convex(c)
        padded.append(pad_convex(c, sc))
    return read_leaves(mj, template(cfg)[1], lambda keys: padded[keys[2]])


def build_object(pieces: Sequence[tuple[np.ndarray, np.ndarray]], mass: float, com: np.ndarray,
                 inertia: np.ndarray, cfg: panda.ShakeConfig) -> ShakeObject:
    """Convex pieces (object frame, metres; at most ``cfg.max_pieces``) and mass properties ->
    ``ShakeObject``; never raises (status says why)."""
    pieces = [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in pieces]
    if not pieces:
        return ShakeObject("degenerate", "no convex pieces")
    if len(pieces) > cfg.max_pieces:
        return ShakeObject("too_many_pieces", f"{len(pieces)} > max_pieces {cfg.max_pieces}")
    n = len(pieces)
    c0 = pieces[0][0].mean(0)
    pieces = pieces + [dummy_piece(c0) for _ in range(cfg.max_pieces - n)]
    try:
        mj = panda.build_shake_mjmodel(pieces, mass, com, inertia, cfg)
    except Exception as exc:  # noqa: BLE001 - MuJoCo compile errors (flat piece, ...)
        return ShakeObject("mujoco_failed", str(exc).replace("\n", " ")[:300])
    try:
        leaves = model_leaves(mj, cfg)
    except Exception as exc:  # noqa: BLE001
        return ShakeObject("mjx_failed", f"{type(exc).__name__}: {exc}"[:300])
    return ShakeObject("ok", "", leaves, mj, float(mass), n)


def initial_qpos(R_grasp: np.ndarray, t_grasp: np.ndarray, cfg: panda.ShakeConfig) -> np.ndarray:
    """Grasp frames (hand -> object: x_obj = R x_hand + t) [G, 3, 3], [G, 3] -> qpos0 [G, nq]:
    fingers open, the object placed in the hand frame (x_hand = R^T (x_obj - t))."""
    adr = template(cfg)[3]
    R = np.asarray(R_grasp, np.float64)
    Rt = np.swapaxes(R, -1, -2)
    pos = -np.einsum("gij,gj->gi", Rt, np.asarray(t_grasp, np.float64))
    q = np.repeat(adr["qpos0"][None], len(R), 0)
    o = adr["obj"]
    q[:, o:o + 3] = pos
    q[:, o + 3:o + 7] = mat_to_quat(Rt)
    return q


@functools.partial(jax.jit, static_argnames=("treedef", "n_close", "hold"))
def shake_kernel(leaves, idx, qpos0, data0, mocap_pos, mocap_quat, grav_on, treedef, n_close: int,
                 hold: tuple[float, float] = (0.0, 0.0)):
    """leaves: canonical model leaves [M, ...]; idx [G] int32 in [0, M); qpos0 [G, nq];
    mocap_pos [T, 3], mocap_quat [T, 4], grav_on [T] float (0/1; 0 = close phase: no gravity, the
    object's free joint damped by ``hold``) -> (qpos_close [G, nq] after the
    close phase, qpos_end [G, nq], finite [G] bool)."""
    from mujoco import mjx

    models = jax.tree_util.tree_unflatten(treedef, leaves)
    ctrl = jnp.full(data0.ctrl.shape, panda.MAX_OPENING / 2, data0.ctrl.dtype)

    def one(i, q):
        m = jax.tree_util.tree_map(lambda x: x[i], models)
        g0 = m.opt.gravity
        damp0 = m.dof_damping
        damp_hold = damp0.at[-6:-3].set(hold[0]).at[-3:].set(hold[1])
        d = data0.replace(qpos=q.astype(data0.qpos.dtype), ctrl=ctrl)

        def step(carry, x):
            d, qc, k = carry
            mp, mq, go = x
            mk = m.replace(opt=m.opt.replace(gravity=g0 * go), dof_damping=jnp.where(go > 0, damp0, damp_hold))
            d = d.replace(mocap_pos=mp[None].astype(d.mocap_pos.dtype), mocap_quat=mq[None].astype(d.mocap_quat.dtype))
            d = mjx.step(mk, d)
            qc = jnp.where(k == n_close - 1, d.qpos, qc)
            return (d, qc, k + 1), None

        (d, qc, _), _ = jax.lax.scan(step, (d, d.qpos, jnp.int32(0)), (mocap_pos, mocap_quat, grav_on))
        fin = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return qc, d.qpos, fin

    return jax.vmap(one)(idx, qpos0)


def _traj(cfg: panda.ShakeConfig):
    pos, quat, grav = panda.hand_trajectory(cfg)
    return pos.astype(np.float32), quat.astype(np.float32), grav.astype(np.float32)


def simulate(objs: Sequence[ShakeObject], obj_index: np.ndarray, qpos0: np.ndarray, cfg: panda.ShakeConfig,
             chunk: int = 64, models_per_chunk: int = 16) -> dict[str, np.ndarray]:
    """Run grasp ``g`` on ``objs[obj_index[g]]`` from ``qpos0[g]`` (host numpy in and out) in fixed-shape
    chunks (padded by repeating the chunk's first grasp; a chunk with more than ``models_per_chunk``
    distinct objects is split). Returns gap_close [G], gap_end [G] (m, between the finger pads) and
    finite [G]."""
    from mujoco import mjx

    from .mjx_model import model_chunks, stack_leaves

    obj_index = np.asarray(obj_index, np.int64)
    n = len(obj_index)
    out = {"gap_close": np.full(n, np.nan), "gap_end": np.full(n, np.nan), "finite": np.zeros(n, bool),
           "qpos_end": np.full((n, template(cfg)[3]["nq"]), np.nan)}
    if n == 0:
        return out
    treedef, _, tmpl, adr = template(cfg)
    data0 = mjx.make_data(tmpl)
    mp, mq, go = (to_device(x) for x in _traj(cfg))
    pending = []
    for sl, uniq, idx, q in model_chunks(obj_index, qpos0, chunk, models_per_chunk):
        leaves = stack_leaves([objs[u] for u in uniq], models_per_chunk)
        res = shake_kernel(leaves, to_device(idx), to_device(q, jnp.float32), data0, mp, mq, go,
                           treedef=treedef, n_close=cfg.n_close, hold=tuple(cfg.hold_damping))
        pending.append((sl, res))
    f1, f2 = adr["finger"]
    for sl, res in pending:
        qc, qe, fin = (np.asarray(x) for x in jax.device_get(res))
        m = len(sl)
        out["gap_close"][sl] = panda.MAX_OPENING - qc[:m, f1] - qc[:m, f2]
        out["gap_end"][sl] = panda.MAX_OPENING - qe[:m, f1] - qe[:m, f2]
        out["finite"][sl] = fin[:m]
        out["qpos_end"][sl] = qe[:m]
    return out


def simulate_c(obj: ShakeObject, qpos0: np.ndarray, cfg: panda.ShakeConfig) -> dict[str, np.ndarray]:
    """The same protocol in MuJoCo C (float64), one grasp after another: the reference."""
    import mujoco

    mj = obj.mj
    adr = template(cfg)[3]
    pos, quat, grav = panda.hand_trajectory(cfg)
    g0 = np.array(mj.opt.gravity)
    damp0 = np.array(mj.dof_damping)
    damp_hold = panda.hold_damping(mj, cfg)
    f1, f2 = adr["finger"]
    n = len(qpos0)
    out = {"gap_close": np.full(n, np.nan), "gap_end": np.full(n, np.nan), "finite": np.zeros(n, bool),
           "qpos_end": np.full((n, mj.nq), np.nan)}
    d = mujoco.MjData(mj)
    for gi in range(n):
        mujoco.mj_resetData(mj, d)
        d.qpos[:] = qpos0[gi]
        d.ctrl[:] = panda.MAX_OPENING / 2
        qc = None
        for k in range(len(pos)):
            mj.opt.gravity[:] = g0 * float(grav[k])
            mj.dof_damping[:] = damp0 if grav[k] else damp_hold
            d.mocap_pos[0] = pos[k]
            d.mocap_quat[0] = quat[k]
            mujoco.mj_step(mj, d)
            if k == cfg.n_close - 1:
                qc = d.qpos.copy()
        mj.opt.gravity[:] = g0
        mj.dof_damping[:] = damp0
        out["gap_close"][gi] = panda.MAX_OPENING - qc[f1] - qc[f2]
        out["gap_end"][gi] = panda.MAX_OPENING - d.qpos[f1] - d.qpos[f2]
        # MuJoCo C resets the state on a NaN / huge acceleration (a warning, not an error): an unstable
        # run must read as not finite, as MJX's NaN state does
        unstable = any(int(d.warning[w].number) > 0 for w in (mujoco.mjtWarning.mjWARN_BADQPOS,
                                                               mujoco.mjtWarning.mjWARN_BADQVEL,
                                                               mujoco.mjtWarning.mjWARN_BADQACC))
        out["finite"][gi] = bool(np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))) and not unstable
        out["qpos_end"][gi] = d.qpos
    return out


def verdict(res: dict[str, np.ndarray], planned_width: np.ndarray, cfg: panda.ShakeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per grasp (held [G] bool, reason [G] str): the closed width within ``width_tol`` of the planned
    width (libfranka ``grasp()`` semantics), something still between the fingers at the end
    (gap > ``min_gap``), and a finite state."""
    n = len(planned_width)
    reason = np.full(n, "", object)
    fin = res["finite"]
    reason[~fin] = "shake_nonfinite"
    if cfg.width_tol is not None:
        bad_w = fin & (np.abs(res["gap_close"] - planned_width) > cfg.width_tol)
        reason[bad_w & (reason == "")] = "shake_width"
    dropped = fin & ~(res["gap_end"] > cfg.min_gap)
    reason[dropped & (reason == "")] = "shake_dropped"
    return reason == "", reason
