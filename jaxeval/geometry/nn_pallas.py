"""Fused exact nearest-neighbour argmin as a Pallas kernel (Triton backend on GPUs).

The kernel never writes the [N, M] distance matrix: each program owns ``block_q`` queries, walks the
reference set in ``block_r`` columns, and keeps a running [block_q, block_r] minimum and its column
block in registers; one final reduction per program gives the argmin. Per query-reference pair it
costs 3 FMAs, one compare, one min and one select (the |q|^2 term is constant per row and dropped):

    d'(q, r) = |r|^2 - 2 q . r      (both sets centred on the reference centroid, as in nn.py)

Ties resolve to the lowest reference index (as ``jnp.argmin``). Invalid (masked) references get
d' = +inf; with no valid reference the index is 0. Float32 throughout (no TF32: the products are
plain FMAs, not tensor-core dots). The index carries no gradient: callers recompute the exact
distance of the chosen neighbour by direct differences (``nn.sq_dist_to``).

``active`` [N] (optional) skips whole query blocks whose queries are all inactive (ICP starts that
have converged); their output index is 0 and must be ignored by the caller.

On a CPU the kernel runs through the Pallas interpreter (``interpret=True``), which is slow and
meant for tests; ``nn.nn_index`` uses the tiled XLA brute force or the k-d tree there instead.
"""
from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl


def _env_blocks():
    """Block sizes (block_q, block_r, num_warps, num_stages), overridable for tuning runs with
    JAXEVAL_PALLAS_BLOCKS="64,64,4,1" (see PERFORMANCE.md for the measured choice)."""
    got = os.environ.get("JAXEVAL_PALLAS_BLOCKS", "")
    try:
        bq, br, w, ns = (int(x) for x in got.split(","))
        return bq, br, w, ns
    except ValueError:
        return 64, 64, 4, 1


DEFAULT_BLOCK_Q, DEFAULT_BLOCK_R, DEFAULT_WARPS, DEFAULT_STAGES = _env_blocks()


def _compiler_params(num_warps: int, num_stages: int):
    try:  # jax >= 0.4.3x: jax.experimental.pallas.triton.CompilerParams
        from jax.experimental.pallas import triton as plgpu

        return plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    except (ImportError, AttributeError, TypeError):  # pragma: no cover - older spelling
        from jax.experimental.pallas import gpu as plgpu  # type: ignore

        return plgpu.TritonCompilerParams(num_warps=num_warps, num_stages=num_stages)


def _kernel(qx_ref, qy_ref, qz_ref, act_ref, rx_ref, ry_ref, rz_ref, r2_ref, o_ref, *, block_r: int,
            n_blocks: int):
    block_q = o_ref.shape[0]

    def compute():
        qx = qx_ref[...][:, None]
        qy = qy_ref[...][:, None]
        qz = qz_ref[...][:, None]

        def body(j, carry):
            best, bj = carry
            sl = pl.ds(pl.multiple_of(j * block_r, block_r), block_r)
            d = r2_ref[sl][None, :] + qx * rx_ref[sl][None, :] + qy * ry_ref[sl][None, :] \
                + qz * rz_ref[sl][None, :]
            lt = d < best
            return jnp.minimum(d, best), jnp.where(lt, j, bj)

        best0 = jnp.full((block_q, block_r), jnp.inf, jnp.float32)
        bj0 = jnp.zeros((block_q, block_r), jnp.int32)
        best, bj = jax.lax.fori_loop(0, n_blocks, body, (best0, bj0))
        col = jax.lax.broadcasted_iota(jnp.int32, (block_q, block_r), 1)
        gidx = bj * block_r + col
        m = jnp.min(best, axis=1)
        big = jnp.int32(2 ** 30)
        o_ref[...] = jnp.min(jnp.where(best == m[:, None], gidx, big), axis=1)

    if act_ref is None:
        compute()
    else:
        on = jnp.max(act_ref[...]) > 0
        pl.when(on)(compute)

        @pl.when(jnp.logical_not(on))
        def _():
            o_ref[...] = jnp.zeros((block_q,), jnp.int32)


def prepare_ref(ref, ref_mask, block_r: int = DEFAULT_BLOCK_R):
    """Reference arrays for the kernel: centre [3] (masked centroid) and (-2x, -2y, -2z, |r|^2) each
    [Mp] with Mp a multiple of ``block_r``; masked and padded entries have |r|^2 = +inf."""
    ref = jax.lax.stop_gradient(ref).astype(jnp.float32)
    w = ref_mask.astype(jnp.float32)
    centre = jnp.sum(ref * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    r = jnp.where(ref_mask[:, None], ref - centre, 0.0)
    m = r.shape[0]
    pad = (-m) % block_r
    r = jnp.pad(r, ((0, pad), (0, 0)))
    valid = jnp.pad(ref_mask, (0, pad))
    r2 = jnp.where(valid, jnp.sum(r * r, -1), jnp.inf)
    return centre, (-2.0 * r[:, 0], -2.0 * r[:, 1], -2.0 * r[:, 2], r2)


@functools.partial(jax.jit, static_argnames=("block_q", "block_r", "num_warps", "num_stages", "interpret"))
def argmin_prepared(query, centre, rcols, active=None, *, block_q: int = DEFAULT_BLOCK_Q,
                    block_r: int = DEFAULT_BLOCK_R, num_warps: int = DEFAULT_WARPS, num_stages: int = DEFAULT_STAGES,
                    interpret: bool = False):
    """query [N, 3]; (centre, rcols) from ``prepare_ref``; active [N] bool or None -> idx [N] int32."""
    query = jax.lax.stop_gradient(query).astype(jnp.float32)
    n = query.shape[0]
    mp = rcols[0].shape[0]
    if mp % block_r:
        raise ValueError(f"reference length {mp} is not a multiple of block_r={block_r}")
    pad = (-n) % block_q
    q = jnp.pad(query - centre, ((0, pad), (0, 0)))
    npad = n + pad
    qspec = pl.BlockSpec((block_q,), lambda i: (i,))
    rspec = pl.BlockSpec((mp,), lambda i: (0,))
    args = [q[:, 0], q[:, 1], q[:, 2]]
    specs = [qspec, qspec, qspec]
    if active is not None:
        args.append(jnp.pad(active.astype(jnp.int32), (0, pad)))
        specs.append(qspec)
    kern = functools.partial(_kernel, block_r=block_r, n_blocks=mp // block_r)
    if active is None:
        kern_ = lambda qx, qy, qz, rx, ry, rz, r2, o: kern(qx, qy, qz, None, rx, ry, rz, r2, o)  # noqa: E731
    else:
        kern_ = kern
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, num_stages)}
    idx = pl.pallas_call(
        kern_,
        grid=(npad // block_q,),
        in_specs=specs + [rspec] * 4,
        out_specs=qspec,
        out_shape=jax.ShapeDtypeStruct((npad,), jnp.int32),
        interpret=interpret,
        name="nn_argmin",
        **extra,
    )(*args, *rcols)
    return idx[:n]


def nn_index_pallas(query, ref, ref_mask, active=None, *, block_q: int = DEFAULT_BLOCK_Q,
                    block_r: int = DEFAULT_BLOCK_R, num_warps: int = DEFAULT_WARPS, interpret: bool = False):
    """query [N, 3]; ref [M, 3]; ref_mask [M] -> idx [N] int32 of the nearest valid reference point."""
    centre, rcols = prepare_ref(ref, ref_mask, block_r)
    return argmin_prepared(query, centre, rcols, active, block_q=block_q, block_r=block_r,
                           num_warps=num_warps, interpret=interpret)
