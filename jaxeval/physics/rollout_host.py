"""Host side of D3's rollouts: initial states, fixed-shape launch chunks and read-back (numpy in, numpy out).

Initial states (PROTOCOL.md 5.4, ``initial_qpos``): rotate the candidate's up axis onto world +z,
tilt by ``perturb_deg`` about the horizontal axis at azimuth ``a`` (``(cos a, sin a, 0)``), put the
lowest hull vertex on the plane z = 0 and the centre of mass above the origin. ``simulate`` packs the
rollouts into chunks of padded models (``leaves``) and launches ``rollout.rollout_kernel`` on each.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.rotations import quat_to_matrix
from .leaves import ObjectModel, model_chunks, stack_leaves
from .rollout import rollout_kernel
from .sim_config import SimConfig
from ..types import to_device


def rotation_to_z(u: np.ndarray) -> np.ndarray:
    """[..., 3] unit vectors -> [..., 3, 3] minimal rotations R with R @ u = +z (float64)."""
    u = np.asarray(u, np.float64)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    z = np.broadcast_to(np.array([0.0, 0.0, 1.0]), u.shape)
    v = np.cross(u, z)
    c = np.sum(u * z, axis=-1)
    s = np.linalg.norm(v, axis=-1)
    # antiparallel: rotate pi about x
    axis = np.where(s[..., None] > 1e-12, v / np.maximum(s, 1e-300)[..., None], np.array([1.0, 0.0, 0.0]))
    ang = np.arctan2(s, c)
    return axis_angle(axis, ang)


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: axis [..., 3] unit, angle [...] radians -> [..., 3, 3]."""
    axis = np.asarray(axis, np.float64)
    angle = np.asarray(angle, np.float64)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations -> [..., 4] unit quaternions wxyz (w >= 0)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    q = np.stack([1 + tr, 1 + R[..., 0, 0] - R[..., 1, 1] - R[..., 2, 2],
                  1 - R[..., 0, 0] + R[..., 1, 1] - R[..., 2, 2], 1 - R[..., 0, 0] - R[..., 1, 1] + R[..., 2, 2]], -1)
    k = np.argmax(q, axis=-1)
    out = np.empty(R.shape[:-2] + (4,))
    r = R
    cand = [
        np.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2],
                  r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                  1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2], r[..., 1, 2] + r[..., 2, 1]], -1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1],
                  1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2]], -1),
    ]
    for i in range(4):
        out = np.where((k == i)[..., None], cand[i], out)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return out * np.where(out[..., :1] < 0, -1.0, 1.0)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz -> [..., 3, 3] (float64, normalised; ``geometry.rotations.quat_to_matrix``)."""
    return quat_to_matrix(np.asarray(q, np.float64))


def perturbed_rotations(up: np.ndarray, azimuth_rad: np.ndarray, perturb_rad: float) -> np.ndarray:
    """[R, 3] candidate up axes (object frame), [R] azimuths -> [R, 3, 3] object-to-world rotations."""
    Rc = rotation_to_z(up)
    axis = np.stack([np.cos(azimuth_rad), np.sin(azimuth_rad), np.zeros_like(azimuth_rad)], -1)
    return axis_angle(axis, np.full(len(axis), perturb_rad)) @ Rc


def initial_qpos(hull_vertices: np.ndarray, com: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """hull_vertices [R, V, 3] and com [R, 3] (object frame), R0 [R, 3, 3] -> qpos0 [R, 7]: lowest
    hull vertex on z = 0, centre of mass above the origin."""
    v = np.einsum("rij,rvj->rvi", R0, hull_vertices)
    c = np.einsum("rij,rj->ri", R0, com)
    pos = np.stack([-c[:, 0], -c[:, 1], -v[..., 2].min(1)], -1)
    return np.concatenate([pos, mat_to_quat(R0)], -1)


def _data0(cfg: SimConfig):
    from mujoco import mjx

    from .mjx_model import template  # host-built template (MuJoCo model building)

    return mjx.make_data(template(cfg)[2])


def simulate(objs: Sequence[ObjectModel], obj_index: np.ndarray, qpos0: np.ndarray, cfg: SimConfig,
             chunk: int = 512, models_per_chunk: int | None = None, n_steps: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Run rollouts ``r`` of model ``objs[obj_index[r]]`` from ``qpos0[r]`` (host numpy in and out).

    Rollouts go in fixed-shape chunks of ``chunk`` (the last one padded by repeating its first
    rollout); each chunk carries at most ``models_per_chunk`` distinct models (default chunk // 8,
    enough when every object contributes a multiple of 8 consecutive rollouts starting at a multiple
    of 8, as ``evaluate_objects`` does; otherwise a chunk is split). All chunks are dispatched before
    the first result is read, so host stacking overlaps device work."""
    from .mjx_model import template  # host-built template (MuJoCo model building)

    obj_index = np.asarray(obj_index, np.int64)
    qpos0 = np.asarray(qpos0, np.float32)
    n = len(obj_index)
    if n == 0:
        return np.zeros((0, 7), np.float32), np.zeros((0, 6), np.float32)
    m_size = models_per_chunk or max(1, chunk // 8)
    treedef = template(cfg)[0]
    data0 = _data0(cfg)
    steps = int(n_steps if n_steps is not None else cfg.n_steps)
    pending = []
    for sl, uniq, idx, q in model_chunks(obj_index, qpos0, chunk, m_size):
        leaves = stack_leaves([objs[u] for u in uniq], m_size)
        out = rollout_kernel(leaves, to_device(idx), to_device(q), data0, treedef=treedef, n_steps=steps)
        pending.append((sl, out))
    qpos = np.zeros((n, 7), np.float32)
    qvel = np.zeros((n, 6), np.float32)
    for sl, (qp, qv) in pending:
        qp, qv = jax.device_get((qp, qv))
        qpos[sl] = qp[: len(sl)]
        qvel[sl] = qv[: len(sl)]
    return qpos, qvel


def final_tilt_deg(qpos: np.ndarray, up_obj: np.ndarray) -> np.ndarray:
    """Yaw-invariant tilt [R] (degrees) between world up expressed in the body frame at ``qpos [R, 7]``
    and the candidate's up axis ``up_obj [R, 3]`` (object frame). NaN states give NaN."""
    R = quat_to_mat(qpos[:, 3:7].astype(np.float64))
    u = R[:, 2, :]  # R^T e_z = third row of R
    up = up_obj / np.linalg.norm(up_obj, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(u * up, -1), -1.0, 1.0)))
