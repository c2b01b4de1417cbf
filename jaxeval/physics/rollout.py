"""Jitted batched MJX rollouts of many different meshes in one compiled kernel (device side of D3).

``rollout_kernel`` takes a chunk of canonical models stacked on a leading axis [M, ...]
(``leaves.stack_leaves``), a model index per rollout [R] and initial free-joint states
``qpos0 [R, 7]`` (position metres, quaternion wxyz; zero velocity), runs ``n_steps`` of ``mjx.step``
in a ``lax.scan`` and returns final ``qpos [R, 7]`` and ``qvel [R, 6]``. Shapes are fixed per
(M, R): the host pads every chunk to them (``rollout_host.simulate``), so a whole dataset compiles once.
"""
from __future__ import annotations

import functools

import jax


@functools.partial(jax.jit, static_argnames=("treedef", "n_steps"))
def rollout_kernel(leaves, idx, qpos0, data0, treedef, n_steps: int):
    """leaves: canonical model leaves [M, ...]; idx [R] int32 in [0, M); qpos0 [R, 7] ->
    (qpos [R, 7], qvel [R, 6]) after ``n_steps`` steps from rest."""
    from mujoco import mjx

    models = jax.tree_util.tree_unflatten(treedef, leaves)

    def one(i, q):
        m = jax.tree_util.tree_map(lambda x: x[i], models)
        d = data0.replace(qpos=q.astype(data0.qpos.dtype))

        def body(d, _):
            return mjx.step(m, d), None

        d, _ = jax.lax.scan(body, d, None, length=n_steps)
        return d.qpos, d.qvel

    return jax.vmap(one)(idx, qpos0)
