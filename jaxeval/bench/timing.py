"""The benchmarks' one timer: seconds per call of a JAX function, after one warm-up call."""
from __future__ import annotations

import time

import jax


def timeit(fn, repeat: int) -> list[float]:
    """Call ``fn`` once (compile + warm up), then ``repeat`` times -> wall seconds of each timed call,
    every result waited for (``jax.block_until_ready``)."""
    jax.block_until_ready(fn())
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out
