"""The uniform grid's block search (``grid_nn``) as one fused Pallas kernel: cell lookups, candidate
gathers, distances, argmin and certificate in registers, with no [queries, candidates] array.

``grid_nn._block_search`` is the XLA form: it gathers a [Q, 8 x cell_cap] candidate table and its
[Q, 8 x cell_cap, 3] coordinates, so on a GPU it is bound by those arrays' memory traffic (the grid
search was 28x slower than the fused brute force on an H100, PERFORMANCE.md session 9). Here each
program takes ``block_q`` queries, and for each of the 8 cells of a query's 2 x 2 x 2 block and each
of its ``cell_cap`` slots gathers the point index and its coordinates straight from the grid's tables
(Triton gather loads), keeping a running minimum. Candidates are scanned in the XLA form's order
(cell-major, slot-minor) and a later candidate wins only when strictly nearer, so the index is the
XLA form's first minimum; the certificate is the same expression (``grid_nn`` module docstring): the
answer is the exact nearest neighbour where ``ok`` holds, and ``query`` answers the rest by the
brute-force fallback of ``grid_nn.query``.

A building block measured against the bounded tile kernel on a GPU (``device_runs/grid_check.py``);
the exhaustive engine does not use it. Shapes as ``grid_nn``: queries [Q, 3] metres -> idx [Q] int32,
ok [Q] bool. Float32; on a CPU the kernel runs through the Pallas interpreter (tests only).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from . import grid_nn
from .nn_pallas import _compiler_params

BLOCK_Q = 128  # queries per program
WARPS = 4


def _kernel(qx_ref, qy_ref, qz_ref, par_ref, dim_ref, table_ref, count_ref, rx_ref, ry_ref, rz_ref,
            idx_ref, ok_ref, *, cap: int, n_ref: int):
    """One program: par [4] (origin x, y, z, cell edge h), dim [4] int32 (cells per axis, pad);
    table [C * cap] int32 point indices (n_ref: padding), count [C] int32; r* [n_ref + 1] coordinates
    with the padding point last -> idx [block_q] int32, ok [block_q] int32 (1: certified)."""
    par = par_ref[...]
    dim = dim_ref[...]
    lane = jax.lax.broadcasted_iota(jnp.int32, (4,), 0)
    pick = lambda v, i: jnp.sum(jnp.where(lane == i, v, jnp.zeros_like(v)))  # noqa: E731
    origin = (pick(par, 0), pick(par, 1), pick(par, 2))
    h = pick(par, 3)
    dims = (pick(dim, 0), pick(dim, 1), pick(dim, 2))
    q = (qx_ref[...], qy_ref[...], qz_ref[...])
    u = tuple((q[a] - origin[a]) / h for a in range(3))
    base = tuple(jnp.clip(jnp.floor(u[a] - 0.5).astype(jnp.int32), 0, dims[a] - 2) for a in range(3))
    best = jnp.full(q[0].shape, jnp.inf, jnp.float32)
    bidx = jnp.full(q[0].shape, n_ref, jnp.int32)
    full = jnp.ones(q[0].shape, jnp.bool_)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                lin = ((base[0] + i) * dims[1] + (base[1] + j)) * dims[2] + (base[2] + k)
                full = full & (count_ref[lin] <= cap)

                def slot(s, carry, lin=lin):
                    best, bidx = carry
                    c = table_ref[lin * cap + s]
                    dx = q[0] - rx_ref[c]
                    dy = q[1] - ry_ref[c]
                    dz = q[2] - rz_ref[c]
                    d2 = dx * dx + dy * dy + dz * dz
                    nearer = d2 < best
                    return jnp.where(nearer, d2, best), jnp.where(nearer, c, bidx)

                best, bidx = jax.lax.fori_loop(0, cap, slot, (best, bidx))
    bound = jnp.full(q[0].shape, jnp.inf, jnp.float32)
    for a in range(3):
        lower = jnp.where(base[a] > 0, jnp.maximum(u[a] - base[a].astype(jnp.float32), 0.0), jnp.inf)
        upper = jnp.where(base[a] + 2 < dims[a], jnp.maximum((base[a] + 2).astype(jnp.float32) - u[a], 0.0), jnp.inf)
        bound = jnp.minimum(bound, jnp.minimum(lower, upper))
    bound = bound * h
    ok = full & (best <= bound * bound) & (bidx < n_ref)
    idx_ref[...] = bidx
    ok_ref[...] = ok.astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("block_q", "num_warps", "interpret"))
def block_search(grid: grid_nn.Grid, queries, *, block_q: int = BLOCK_Q, num_warps: int = WARPS,
                 interpret: bool = False):
    """queries [Q, 3] -> (idx [Q] int32, ok [Q] bool): ``grid_nn._block_search``'s index and certificate."""
    q = jax.lax.stop_gradient(queries).astype(jnp.float32)
    n = q.shape[0]
    pad = (-n) % block_q
    q = jnp.pad(q, ((0, pad), (0, 0)))
    c, cap = grid.table.shape
    n_ref = grid.ref_mask.shape[0]
    par = jnp.concatenate([grid.origin.astype(jnp.float32), grid.h.astype(jnp.float32)[None]])
    dim = jnp.concatenate([grid.dims.astype(jnp.int32), jnp.zeros(1, jnp.int32)])
    qspec = pl.BlockSpec((block_q,), lambda i: (i,))
    full = lambda size: pl.BlockSpec((size,), lambda i: (0,))  # noqa: E731
    ref = grid.ref.astype(jnp.float32)
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, 1)}
    idx, ok = pl.pallas_call(
        functools.partial(_kernel, cap=cap, n_ref=n_ref),
        grid=((n + pad) // block_q,),
        in_specs=[qspec] * 3 + [full(4), full(4), full(c * cap), full(c)] + [full(n_ref + 1)] * 3,
        out_specs=(qspec, qspec),
        out_shape=(jax.ShapeDtypeStruct((n + pad,), jnp.int32), jax.ShapeDtypeStruct((n + pad,), jnp.int32)),
        interpret=interpret,
        name="grid_block_search",
        **extra,
    )(q[:, 0], q[:, 1], q[:, 2], par, dim, grid.table.reshape(-1), grid.count, ref[:, 0], ref[:, 1], ref[:, 2])
    return idx[:n], ok[:n] > 0
