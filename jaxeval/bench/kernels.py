"""Micro-benchmarks of the D1 building blocks (the exploration behind PERFORMANCE.md).

    python -m jaxeval.bench kernels --out bench_kernels.json

Times: the fused argmin kernel over a grid of block sizes (10k queries x 10k references, and the
ICP step 512 x 10k queries x 10k references) against XLA's tiled brute force and a naive
broadcast-argmin; one batched 3x3 SVD / Kabsch fit of 512 starts; agreement of the kernel's
neighbours with the exact ones.
"""
from __future__ import annotations

import argparse
import json
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import align as A
from ..geometry import nn as NN
from ..geometry import nn_pallas as NP
from ..types import to_device
from .timing import timeit


def _t(fn, repeat=5):
    return statistics.median(timeit(fn, repeat))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench kernels")
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--starts", type=int, default=512)
    ap.add_argument("--out", default="bench_kernels.json")
    ap.add_argument("--best-out", default=None, help="write the fastest exact block config (JAXEVAL_PALLAS_BLOCKS)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    n = args.points
    ref = to_device(rng.normal(size=(n, 3)).astype(np.float32) * 0.05)
    q = to_device(rng.normal(size=(n, 3)).astype(np.float32) * 0.05)
    qs = to_device(rng.normal(size=(args.starts * n, 3)).astype(np.float32) * 0.05)
    mask = jnp.ones(n, bool)
    res = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "blocks": {}}
    exact = np.asarray(NN.nn_index(q, ref, mask, method="brute"))
    d_exact = np.linalg.norm(np.asarray(q) - np.asarray(ref)[exact], axis=1)
    for bq, br, w, ns in [(64, 64, 4, 1), (128, 32, 4, 1), (128, 64, 8, 1), (64, 128, 4, 1), (128, 128, 8, 1)]:
        try:
            c, cols = NP.prepare_ref(ref, mask, br)
            f1 = jax.jit(lambda a: NP.argmin_prepared(a, c, cols, block_q=bq, block_r=br, num_warps=w, num_stages=ns))
            idx = np.asarray(f1(q))
            d = np.linalg.norm(np.asarray(q) - np.asarray(ref)[idx], axis=1)
            t1 = _t(lambda: f1(q))
            ts = _t(lambda: f1(qs), 3)
            res["blocks"][f"{bq},{br},{w},{ns}"] = {"t_10k": t1, "t_icp_step": ts, "max_abs_dd": float(np.abs(d - d_exact).max()),
                                               "same_idx": float((idx == exact).mean()),
                                               "gdist_per_s": args.starts * n * n / ts / 1e9}
            print(f"block {bq}x{br} warps {w} stages {ns}: 10k x 10k {t1 * 1e3:.3f} ms; ICP step {ts * 1e3:.2f} ms "
                  f"({args.starts * n * n / ts / 1e9:.0f} Gdist/s); same idx {(idx == exact).mean():.6f}, "
                  f"max |dd| {np.abs(d - d_exact).max():.2e}", flush=True)
        except Exception as exc:  # a block shape the backend rejects
            print(f"block {bq}x{br} warps {w} stages {ns}: failed {type(exc).__name__}: {str(exc)[:300]}", flush=True)
    fb = jax.jit(lambda a: NN.nn_index(a, ref, mask, method="brute"))
    res["xla_tiled_10k"] = _t(lambda: fb(q))
    res["xla_tiled_icp_step"] = _t(lambda: fb(qs), 1)

    @jax.jit
    def naive(a):
        return jnp.argmin(jnp.sum((a[:, None] - ref[None]) ** 2, -1), 1)
    res["naive_10k"] = _t(lambda: naive(q))
    print({k: v for k, v in res.items() if k != "blocks"}, flush=True)
    # Kabsch fit of 512 starts at 10k points, and the SVD alone
    idx = to_device(rng.integers(0, n, size=(args.starts, n)).astype(np.int32))
    fit = jax.jit(lambda i: A._fit(q, mask, ref, i))
    res["fit_512"] = _t(lambda: fit(idx))
    h = to_device(rng.normal(size=(args.starts, 3, 3)).astype(np.float32))
    svd = jax.jit(jax.vmap(jnp.linalg.svd))
    res["svd_512"] = _t(lambda: svd(h))
    print(f"fit 512 x {n}: {res['fit_512'] * 1e3:.3f} ms; svd 512 3x3: {res['svd_512'] * 1e3:.3f} ms", flush=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    good = {k: v for k, v in res["blocks"].items() if v["max_abs_dd"] < 1e-6}
    if args.best_out and good:
        best = min(good, key=lambda k: good[k]["t_icp_step"] + 512 * good[k]["t_10k"])
        print("fastest block config:", best, flush=True)
        with open(args.best_out, "w") as f:
            f.write(best)


if __name__ == "__main__":
    main()
