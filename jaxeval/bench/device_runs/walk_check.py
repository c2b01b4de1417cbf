"""Device check of the Delaunay walk (``geometry/nn_walk.py``) against the bounded tile kernel
(``geometry/nn_bounded.py``) on one engine launch block of real YCB clouds: the index against the
unbounded fused brute force, chunk scans per query and median ms per launch, for a few chunk sizes
and program widths. Usage: ``python3 jaxeval/bench/device_runs/walk_check.py OUT.json`` (models from
$JAXEVAL_YCB_MODELS; on a CPU a small dry run through the Pallas interpreter).

Sets as ``bounded_check.clouds`` (64 x 10,000 queries in the source's Morton order): ``near`` (+1 mm
noise) and ``mid`` (+5 mm) walk from the neighbour of a 0.2 mm perturbed copy (a previous
iteration's), ``start`` (64 start rotations) from the nearest of ``align.WALK_SEEDS`` farthest-point
samples, as the engine's first search. The bounded kernel gets the same previous neighbours (``seed``
for ``start``). Also: the host's graph build (qhull) seconds per cloud."""
from __future__ import annotations

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bounded_check import clouds, timed  # a sibling script: the same clouds and timing
from jaxeval.bench import protocol as P
from jaxeval.geometry import align as A
from jaxeval.geometry import nn_bounded as NB
from jaxeval.geometry import nn_walk as NW
from jaxeval.geometry.sampling import farthest_point_sampling


def main(out_path):
    cpu = jax.default_backend() == "cpu"
    n, s_ = (2_000, 2) if cpu else (10_000, 64)
    models = P.load_models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    rows = []
    for name in ("024_bowl", "025_mug", "035_power_drill")[: 1 if cpu else None]:
        g, m, plain, sets = clouds(models[name], n, s_, cpu, noise=(("near", 1e-3, 2), ("mid", 5e-3, 4)))
        gh = np.asarray(g)
        t0 = time.perf_counter()
        csr = NW.neighbours(gh, np.ones(n, bool))
        build_s = time.perf_counter() - t0
        deg = np.diff(csr[0])
        tiles = NB.prepare(g, m)
        bounded = jax.jit(lambda q, p: NB.search(tiles, q, p, interpret=cpu)[0])
        seeds = farthest_point_sampling(g, m, A.WALK_SEEDS, 0)
        rep = g[seeds]
        seed = jax.jit(lambda q: seeds[jnp.argmin(jnp.sum((q[:, None] - rep[None]) ** 2, -1), 1)])
        for label in ("near", "mid", "start"):
            q = sets[label]
            if label == "start":
                p_walk, p_bound = seed(q), NB.seed(tiles, q)
            else:
                p_walk = p_bound = plain(q + 2e-4 * jax.random.normal(jax.random.key(3), q.shape))
            ref = np.asarray(plain(q))
            base = {"object": name, "set": label, "build_s": build_s, "degree_mean": float(deg.mean()),
                    "degree_max": int(deg.max())}
            rows.append({**base, "arm": "bounded", "ms": timed(lambda: bounded(q, p_bound)),
                         "equal_unbounded": float(np.mean(np.asarray(bounded(q, p_bound)) == ref))})
            print(rows[-1], flush=True)
            for k, bq, w in ((16, 128, 4), (16, 64, 2), (16, 256, 8), (8, 128, 4), (32, 128, 4), (16, 32, 1)):
                graph = jax.tree_util.tree_map(jnp.asarray, NW._from_csr(*csr, n, k, NW.capacity(n, NW.chunks_needed(csr[0], k), k)))
                f = jax.jit(lambda q, p, graph=graph, bq=bq, w=w: NW.walk(graph, g, q, p, block_q=bq, num_warps=w,
                                                                         interpret=cpu))
                try:
                    idx, rounds = (np.asarray(x) for x in f(q, p_walk)[:2])
                    row = {**base, "arm": f"walk k{k} q{bq} w{w}", "ms": timed(lambda: f(q, p_walk)),
                           "equal_unbounded": float(np.mean(idx == ref)), "rounds_mean": float(rounds.mean()),
                           "rounds_max": int(rounds.max()), "candidates_per_query": float(rounds.mean()) * k}
                except Exception as e:  # a Triton refusal is recorded; the sweep goes on
                    row = {**base, "arm": f"walk k{k} q{bq} w{w}", "error": repr(e)[:600]}
                print(row, flush=True)
                rows.append(row)
                if cpu:
                    break
            graph = jax.tree_util.tree_map(jnp.asarray, NW._from_csr(*csr, n, 16, NW.capacity(n, NW.chunks_needed(csr[0]))))
            fx = jax.jit(lambda q, p: NW.walk_xla(graph, g, q, p))
            idx = np.asarray(fx(q, p_walk)[0])
            rows.append({**base, "arm": "walk_xla k16", "ms": timed(lambda: fx(q, p_walk)),
                         "equal_unbounded": float(np.mean(idx == ref))})
            print(rows[-1], flush=True)
    json.dump({"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "rows": rows},
              open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
