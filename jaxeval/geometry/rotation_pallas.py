"""Horn's rotation solve (``rotations.best_rotation``) as one Pallas kernel, for GPUs.

As XLA ops the Jacobi sweeps are ~150 elementwise ops per sweep on [B] arrays, which XLA may compile into
many small kernels (unrolled: 182 fusions on a CPU; in a loop over sweeps, ``best_rotation``: 70 and six
trips, ``python -m jaxeval.bench rotation``). Here one program takes a block of
``block`` fits, lane by lane, runs ``rotations.rotation_entries`` on the lanes' 9 cross-covariance entries
in registers and stores the 9 rotation entries: one launch per solve, whatever the batch. The same
values as ``best_rotation`` up to float32 rounding (the compiler may contract multiply-adds differently).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from .nn_pallas import _compiler_params
from .rotations import JACOBI_SWEEPS, rotation_entries

BLOCK = 128  # fits per program (lanes); 4 warps


def _kernel(*refs, sweeps: int):
    ins, outs = refs[:9], refs[9:]
    r = rotation_entries([[ins[3 * i + j][...] for j in range(3)] for i in range(3)], sweeps)
    for i in range(3):
        for j in range(3):
            outs[3 * i + j][...] = r[i][j]


@functools.partial(jax.jit, static_argnames=("sweeps", "block", "interpret"))
def best_rotation_pallas(h, sweeps: int = JACOBI_SWEEPS, block: int = BLOCK, interpret: bool = False):
    """``rotations.best_rotation`` of h [..., 3, 3] float32 -> [..., 3, 3], one kernel launch (padding
    fits are h = 0, whose rotation is the identity)."""
    lead = h.shape[:-2]
    flat = h.reshape(-1, 9).astype(jnp.float32)
    n = flat.shape[0]
    pad = (-n) % block
    cols = [jnp.pad(flat[:, k], (0, pad)) for k in range(9)]
    spec = pl.BlockSpec((block,), lambda i: (i,))
    extra = {} if interpret else {"compiler_params": _compiler_params(4, 1)}
    out = pl.pallas_call(
        functools.partial(_kernel, sweeps=sweeps),
        grid=((n + pad) // block,),
        in_specs=[spec] * 9,
        out_specs=(spec,) * 9,
        out_shape=(jax.ShapeDtypeStruct((n + pad,), jnp.float32),) * 9,
        interpret=interpret,
        name="horn_rotation",
        **extra,
    )(*cols)
    return jnp.stack([o[:n] for o in out], -1).reshape(lead + (3, 3))
