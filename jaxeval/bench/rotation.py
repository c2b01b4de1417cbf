"""The ICP fit's rotation solve: Horn's quaternion by Jacobi sweeps against the batched 3 x 3 SVD.

    python -m jaxeval.bench rotation --batch 2048 --out bench_rotation.json

One launch of the walk engine fits a block of 64 starts for each of 32 objects: 2,048 cross-covariances
h [3, 3]. This times ``align.rotation_from_covariance`` on such a batch with each solver ("svd": the
SVD with the determinant fix, a cuSOLVER call on a GPU; "horn": Horn's quaternion by Jacobi sweeps, on a
GPU one Pallas kernel (``rotation_pallas``), elsewhere ``rotations.best_rotation``'s elementwise ops;
"horn_xla", on a GPU: those ops there too), counts the kernels XLA compiled for each (fusions and custom
calls in the optimised HLO: whether the elementwise sweeps become one kernel or many), and measures each
solver's error against a float64 numpy SVD Kabsch on the same h, over five kinds of fit (exact copies,
1e-3 / 5% / 50% noise, mirrored copies: the reflection case) of anisotropic random clouds, plus Horn's
error after 2-6 sweeps (``--sweeps``). Prints a table and writes JSON; the reference (float64 numpy,
host) is in the same run.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import align as A
from ..geometry import rotations as R
from .protocol import _kabsch64
from .timing import timeit

KINDS = ("exact", "noise 1e-3", "noise 5%", "noise 50%", "mirrored + 1%")


def covariances(n: int, seed: int = 0, points: int = 50):
    """[n, 3, 3] float64 cross-covariances of rigid fits (kinds cycling through ``KINDS``) and their
    float64 SVD-Kabsch rotations [n, 3, 3]."""
    rng = np.random.default_rng(seed)
    noise = (0.0, 1e-3, 0.05, 0.5, 0.01)
    src, tgt = np.empty((n, points, 3)), np.empty((n, points, 3))
    for k in range(n):
        kind = k % len(KINDS)
        a = rng.normal(size=(points, 3)) * rng.uniform(0.001, 0.1, size=3)
        q = rng.normal(size=4)
        rot = np.asarray(R.quat_to_matrix(q / np.linalg.norm(q)))
        if kind == 4:
            rot = rot @ np.diag([1.0, 1.0, -1.0])
        src[k], tgt[k] = a, a @ rot.T + rng.normal(size=a.shape) * noise[kind] * a.std()
    hs = np.einsum("sni,snj->sij", src - src.mean(1, keepdims=True), tgt - tgt.mean(1, keepdims=True))
    return hs, _kabsch64(src, tgt)[0]  # the float64 reference of bench d1's references


def _kernels(compiled) -> dict:
    text = compiled.as_text()
    return {"fusions": len(re.findall(r"\bfusion\(", text)), "custom_calls": len(re.findall(r"\bcustom-call\(", text))}


def _errors(r, ref, hs) -> dict:
    e = np.abs(np.asarray(r, np.float64) - ref).max((1, 2))
    obj = lambda x: np.einsum("sij,sji->s", x, hs)  # noqa: E731  tr(R h)
    gap = (obj(ref) - obj(np.asarray(r, np.float64))) / np.abs(obj(ref))
    kinds = {name: float(e[i::len(KINDS)].max()) for i, name in enumerate(KINDS)}
    return {"max_abs": float(e.max()), "p99_abs": float(np.percentile(e, 99)), "max_objective_gap": float(gap.max()),
            "max_det_error": float(np.abs(np.linalg.det(np.asarray(r, np.float64)) - 1).max()), "by_kind": kinds}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench rotation")
    ap.add_argument("--batch", type=int, default=2048, help="cross-covariances per call (32 objects x 64 starts; "
                    "= --accuracy: the timed calls are the accuracy set's)")
    ap.add_argument("--accuracy", type=int, default=4000, help="fits in the accuracy study")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--sweeps", default="2,3,4,5,6", help="Horn's sweep counts in the accuracy study")
    ap.add_argument("--out", default="bench_rotation.json")
    args = ap.parse_args(argv)
    hs, ref = covariances(args.accuracy)
    h32 = jnp.asarray(hs, jnp.float32)
    hb = h32 if args.batch == args.accuracy else jnp.asarray(covariances(args.batch, seed=1)[0], jnp.float32)
    res = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
           "batch": args.batch, "accuracy_fits": args.accuracy, "sweeps": R.JACOBI_SWEEPS, "solvers": {}}
    lines = [f"rotation solve on {res['device']} ({res['backend']}), {args.batch} fits per call; errors vs float64 "
             f"SVD Kabsch over {args.accuracy} fits",
             f"{'solver':10s} {'ms/call':>9s} {'x vs svd':>9s} {'fusions':>8s} {'custom':>7s} {'max err':>9s} "
             f"{'p99 err':>9s} {'obj gap':>9s}"]
    for solver in ("svd", "horn", "horn_xla") if jax.default_backend() == "gpu" else ("svd", "horn"):
        fn = jax.jit(lambda h, s=solver: A.rotation_from_covariance(h, s))
        compiled = fn.lower(hb).compile()
        t = statistics.median(timeit(lambda: compiled(hb), args.repeat))
        row = {"s_per_call": t, **_kernels(compiled), **_errors(compiled(h32) if hb is h32 else fn(h32), ref, hs)}
        res["solvers"][solver] = row
    base = res["solvers"]["svd"]["s_per_call"]
    for solver, row in res["solvers"].items():
        lines.append(f"{solver:10s} {row['s_per_call'] * 1e3:9.3f} {base / row['s_per_call']:9.2f} {row['fusions']:8d} "
                     f"{row['custom_calls']:7d} {row['max_abs']:9.2e} {row['p99_abs']:9.2e} "
                     f"{row['max_objective_gap']:9.2e}")
    res["horn_sweeps"] = {}
    for sweeps in (int(x) for x in args.sweeps.split(",")):
        err = _errors(jax.jit(lambda h, s=sweeps: R.best_rotation(h, s))(h32), ref, hs)
        res["horn_sweeps"][sweeps] = err
        lines.append(f"  horn, {sweeps} sweeps: max err {err['max_abs']:.2e}, p99 {err['p99_abs']:.2e}")
    for solver, row in res["solvers"].items():
        lines.append(f"  {solver} by kind: " + ", ".join(f"{k} {v:.1e}" for k, v in row["by_kind"].items()))
    print("\n".join(lines))
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", args.out)
