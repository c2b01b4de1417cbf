"""A differentiable-ish stability loss for training loops: short-horizon tilt of a mesh on a plane.

``tilt_loss(vertices, problem)``: the object's collision hull vertices (object frame, metres) are put
into its MJX model, the object starts tilted by ``perturb_deg`` from a resting candidate (lowest point
on the plane, zero velocity) and is simulated for ``n_steps``; the loss is the mean over the horizon
of ``1 - cos(tilt)`` between world up in the body frame and the candidate's up axis (0 when it stays
put). Gradients w.r.t. the vertices flow through contact positions and depths; mass properties are
fixed when the problem is built (MJX_NOTES: "mass properties are fixed at compile time"). After an
object has settled the gradient vanishes, hence a short horizon rather than the binary verdict.

Reverse mode through MJX needs fixed-length loops: MJX's constraint solver runs a ``lax.while_loop``
(not reverse-differentiable) when ``iterations > 1``. While tracing ``tilt_loss`` that loop is
replaced by MJX's own scan-based ``_while_loop_scan`` with ``iterations`` steps (it stops updating
once converged, so values are unchanged). This touches private MJX internals: mujoco/mujoco-mjx are
pinned and ``tests/test_physics.py`` checks the gradient against finite differences.
"""
from __future__ import annotations

import contextlib
import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from . import mjx_model as MM
from . import rollout_host as RO
from ..types import to_device

_PATCH_LOCK = threading.RLock()


class _FixedLengthLax:
    def __init__(self, iterations: int):
        self._iterations = int(iterations)

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    def while_loop(self, cond_fun, body_fun, init_val):
        from mujoco.mjx._src import solver

        return solver._while_loop_scan(cond_fun, body_fun, init_val, self._iterations)


class _JaxProxy:
    def __init__(self, iterations: int):
        self.lax = _FixedLengthLax(iterations)

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def fixed_length_solver(iterations: int):
    """While active (tracing only), MJX's solver loop is a fixed-length, reverse-differentiable scan."""
    from mujoco.mjx._src import solver

    with _PATCH_LOCK:
        saved = solver.jax
        solver.jax = _JaxProxy(iterations)
        try:
            yield
        finally:
            solver.jax = saved


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TiltProblem:
    """Everything but the vertices (a pytree; build it with ``make_tilt_problem``).

    leaves: canonical MJX model leaves of the object; vert_leaf: index of the hull-vertex leaf;
    geom_pos [3], geom_mat [3, 3]: mesh frame -> object frame; com [3] object frame; R0 [3, 3] the
    initial object-to-world rotation and q0 [4] its quaternion (wxyz); up [3] the candidate's up axis
    (object frame)."""

    leaves: tuple
    geom_pos: jax.Array
    geom_mat: jax.Array
    com: jax.Array
    R0: jax.Array
    q0: jax.Array
    up: jax.Array
    vert_leaf: int = dataclasses.field(metadata=dict(static=True))
    n_steps: int = dataclasses.field(metadata=dict(static=True))
    cfg: MM.SimConfig = dataclasses.field(metadata=dict(static=True))


def make_tilt_problem(mesh: trimesh.Trimesh, up_obj: np.ndarray | None = None, cfg: MM.SimConfig = MM.SimConfig(),
                      n_steps: int = 40, perturb_deg: float = 5.0, azimuth_deg: float = 0.0
                      ) -> tuple[TiltProblem, jax.Array]:
    """Build the problem for ``mesh`` (object frame, metres) resting on the hull facet whose up axis
    is closest to ``up_obj`` (default: the facet with the largest COM-over-facet margin), and the
    starting vertices ``[maxhullvert, 3]`` (the MJX hull in the object frame, padded by repeating
    vertex 0). Raises ValueError if the mesh cannot be simulated."""
    from .hull import candidates, hull_batch

    obj = MM.build_object(mesh, cfg)
    if obj.status != "ok":
        raise ValueError(f"mesh cannot be simulated: {obj.status}: {obj.reason}")
    hb = hull_batch([obj.facet_normals], [obj.facet_offsets], [obj.com], cfg.pad_sizes["face"])
    u = np.array([0.0, 0.0, 1.0]) if up_obj is None else np.asarray(up_obj, np.float64)
    c = {k: np.asarray(v)[0, : len(obj.facet_normals)] for k, v in candidates(hb, to_device(u[None], jnp.float32)).items()}
    idx = np.flatnonzero(c["candidate"])
    if len(idx) == 0:
        raise ValueError("mesh has no resting candidate")
    j = idx[np.argmin(c["tilt_deg"][idx])] if up_obj is not None else idx[np.argmax(c["margin"][idx] / c["height"][idx])]
    up = -obj.facet_normals[j]
    R0 = RO.perturbed_rotations(up[None], np.radians([azimuth_deg]), np.radians(perturb_deg))[0]
    treedef, shapes, _ = MM.template(cfg)
    vert_leaf = _vert_leaf_index(cfg)
    v = np.asarray(obj.leaves[vert_leaf], np.float64) @ obj.geom_mat.T + obj.geom_pos
    prob = TiltProblem(tuple(to_device(x) for x in obj.leaves), to_device(obj.geom_pos, jnp.float32),
                       to_device(obj.geom_mat, jnp.float32), to_device(obj.com, jnp.float32),
                       to_device(R0, jnp.float32), to_device(RO.mat_to_quat(R0[None])[0], jnp.float32),
                       to_device(up, jnp.float32), vert_leaf, int(n_steps), cfg)
    return prob, to_device(v, jnp.float32)


def _vert_leaf_index(cfg: MM.SimConfig) -> int:
    treedef, shapes, tmpl = MM.template(cfg)
    target = tmpl._impl.mesh_convex[0].vert
    leaves = jax.tree_util.tree_leaves(tmpl)
    hits = [i for i, x in enumerate(leaves) if x is target]
    if len(hits) != 1:
        raise RuntimeError("cannot locate the hull-vertex leaf in the MJX model (mujoco-mjx changed?)")
    return hits[0]


def _mat_from_quat(q):
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _loss_impl(vertices, prob: TiltProblem):
    from mujoco import mjx

    cfg = prob.cfg
    treedef, _, tmpl = MM.template(cfg)
    v_mesh = jnp.matmul(vertices - prob.geom_pos, prob.geom_mat, precision=jax.lax.Precision.HIGHEST)
    leaves = list(prob.leaves)
    leaves[prob.vert_leaf] = v_mesh.astype(leaves[prob.vert_leaf].dtype)
    m = jax.tree_util.tree_unflatten(treedef, leaves)
    R0 = prob.R0
    vw = jnp.matmul(vertices, R0.T, precision=jax.lax.Precision.HIGHEST)
    cw = R0 @ prob.com
    pos = jnp.stack([-cw[0], -cw[1], -jnp.min(vw[:, 2])])
    d = mjx.make_data(tmpl).replace(qpos=jnp.concatenate([pos, prob.q0]))

    def body(d, _):
        d = mjx.step(m, d)
        Rt = _mat_from_quat(d.qpos[3:7])
        return d, 1.0 - jnp.dot(Rt[2], prob.up)

    _, per_step = jax.lax.scan(body, d, None, length=prob.n_steps)
    return jnp.mean(per_step)


@jax.jit
def _tilt_loss_jit(vertices, prob):
    with fixed_length_solver(prob.cfg.iterations):
        return _loss_impl(vertices, prob)


def tilt_loss(vertices: jax.Array, prob: TiltProblem) -> jax.Array:
    """Short-horizon tilt loss (scalar, >= 0) of hull ``vertices [maxhullvert, 3]`` (object frame,
    metres) for ``prob`` (``make_tilt_problem``). Jitted; ``jax.grad(tilt_loss)`` works (reverse mode
    through fixed-length solver loops) and so does ``jax.jacfwd``."""
    return _tilt_loss_jit(vertices, prob)
