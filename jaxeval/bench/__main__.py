"""Benchmarks of the D1 kernels against references run in the same process.

    python -m jaxeval.bench chamfer --pairs 8 --points 10000 --out bench_chamfer.json
    python -m jaxeval.bench align --points 10000 --starts 512 --out bench_align.json

Each prints a table (time per pair/object, throughput, ratio to the reference) and writes JSON with
the device, versions and every timing. References: naive JAX broadcast-and-min (chamfer), the scipy
cKDTree float64 pipeline on all CPU cores (chamfer), and the exhaustive alignment (align).
Meshes: real YCB models from --models (default ../shared/data/ycb_models), else procedural objects.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxeval
from jaxeval.geometry import align as A


def _timeit(fn, repeat: int) -> list[float]:
    jax.block_until_ready(fn())  # compile + warm up
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def _meshes(models: Path, n: int):
    import trimesh

    paths = sorted(models.glob("*/nontextured.ply"))[:n] if models.is_dir() else []
    if paths:
        return [trimesh.load(p, process=False) for p in paths], [p.parent.name for p in paths]
    from jaxeval.datasets.synthetic import generate_objects

    objs = generate_objects(n, 0)
    return list(objs.values()), list(objs)


def _samples(meshes, n_points: int, seed: int = 0) -> np.ndarray:
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch(meshes), jax.random.key(seed), n=n_points)
    return np.asarray(pts.points)


def bench_chamfer(args) -> dict:
    from scipy.spatial import cKDTree

    meshes, names = _meshes(Path(args.models), args.pairs)
    g = _samples(meshes, args.points, 0)
    p = _samples(meshes, args.points, 1) + np.float32(0.002)
    pb, gb = jaxeval.point_batch(list(p)), jaxeval.point_batch(list(g))
    rows = {}
    for method in ("brute", "kdtree") if jax.default_backend() == "cpu" else ("brute",):
        f = jax.jit(lambda a, b, m=method: jaxeval.chamfer(a, b, nn_method=m)["cd"])
        rows[f"jaxeval ({method})"] = _timeit(lambda: f(pb, gb), args.repeat)

    @jax.jit
    def naive(a, b):
        d = jnp.sqrt(jnp.sum((a[:, :, None] - b[:, None]) ** 2, -1))
        return 0.5 * (d.min(2).mean(1) + d.min(1).mean(1))

    if args.points <= 10_000:
        rows["naive JAX broadcast-min"] = _timeit(lambda: naive(pb.points, gb.points), args.repeat)

    def scipy_ref():
        return [0.5 * (cKDTree(b.astype(np.float64)).query(a.astype(np.float64), workers=-1)[0].mean()
                       + cKDTree(a.astype(np.float64)).query(b.astype(np.float64), workers=-1)[0].mean())
                for a, b in zip(p, g)]
    rows["scipy cKDTree float64 (all cores)"] = _timeit(scipy_ref, args.repeat)
    try:
        import torch

        tp, tg = torch.as_tensor(p), torch.as_tensor(g)
        if torch.cuda.is_available():
            tp, tg = tp.cuda(), tg.cuda()

        def torch_ref():
            d = torch.cdist(tp, tg)
            out = 0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1))
            if out.is_cuda:
                torch.cuda.synchronize()
            return out.cpu().numpy()
        rows["torch.cdist"] = _timeit(torch_ref, args.repeat)
    except ImportError:
        pass
    return {"workload": "chamfer", "pairs": args.pairs, "points": args.points, "objects": names,
            "unit": "seconds per pair", "times": {k: [t / args.pairs for t in v] for k, v in rows.items()},
            "reference": "scipy cKDTree float64 (all cores)"}


def bench_align(args) -> dict:
    meshes, names = _meshes(Path(args.models), args.objects)
    rows, rmse = {}, {}
    schedules = {"coarse_to_fine": A.AlignConfig(n_starts=args.starts)}
    if args.exhaustive:
        schedules["exhaustive"] = A.AlignConfig.exhaustive(n_starts=args.starts, max_iters=100)
    for name, mesh in zip(names, meshes):
        rot = jnp.asarray(jaxeval.geometry.rotations.quat_to_matrix(np.array([0.3, 0.5, -0.2, 0.8])), jnp.float32)
        g = _samples([mesh], args.points, 0)[0]
        r = (_samples([mesh], args.points, 1)[0] @ np.asarray(rot).T) * 1.3 + 0.1
        for sched, cfg in schedules.items():
            ones = jnp.ones(args.points, bool)
            fn = lambda c=cfg: A.align_single(jnp.asarray(r), ones, jnp.asarray(g), ones, config=c)  # noqa: E731
            rows.setdefault(sched, []).extend(_timeit(fn, args.repeat))
            rmse.setdefault(sched, []).append(float(fn().rmse))
    return {"workload": "align", "objects": names, "points": args.points, "starts": args.starts,
            "unit": "seconds per object", "times": rows, "rmse": rmse,
            "reference": "exhaustive" if args.exhaustive else "coarse_to_fine"}


def _report(result: dict) -> str:
    ref = statistics.median(result["times"][result["reference"]])
    lines = [f"workload {result['workload']} on {result['device']} ({result['unit']})",
             f"{'method':42s} {'median':>12s} {'min':>12s} {'x vs ref':>10s}"]
    for k, v in result["times"].items():
        med = statistics.median(v)
        lines.append(f"{k:42s} {med:12.6f} {min(v):12.6f} {ref / med:10.2f}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workload", choices=["chamfer", "align"])
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--objects", type=int, default=2)
    ap.add_argument("--starts", type=int, default=512)
    ap.add_argument("--exhaustive", action="store_true", help="also time the exhaustive alignment")
    ap.add_argument("--repeat", type=int, default=3)
    default_models = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ycb_models"
    ap.add_argument("--models", default=os.environ.get("JAXEVAL_YCB_MODELS", str(default_models)))
    ap.add_argument("--out", default=None, help="JSON output path (default bench_<workload>.json)")
    args = ap.parse_args(argv)
    result = {"chamfer": bench_chamfer, "align": bench_align}[args.workload](args)
    dev = jax.devices()[0]
    result.update(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
                  python=platform.python_version(), host_cpus=os.cpu_count())
    print(_report(result))
    out = Path(args.out or f"bench_{args.workload}.json")
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
