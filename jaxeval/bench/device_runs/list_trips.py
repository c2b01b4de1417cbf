"""CPU model of the walk kernel's program trips, chunk lists (``nn_walk.Graph``) against sorted lists with scan
bounds (``nn_walk.Lists``), on warm queries as between ICP iterations: YCB clouds of 10,000 host draws (seed 0
the target, seed 1 the queries plus Gaussian noise), each query started from the nearest target point of where it
was one step earlier (a Gaussian move), queries in Morton order in programs of 32 lanes. A chunk program runs
``max over lanes of chunk scans x 16`` slot trips; a lists program ``max over lanes of (entries scanned + vertices
visited)`` trips (one trip ends each vertex's scan). Both walks' answers are compared too.

    python jaxeval/bench/device_runs/list_trips.py OUT.json
"""
from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from jaxeval.bench import protocol as P
from jaxeval.geometry import nn_walk as NW

OBJECTS = ("025_mug", "024_bowl", "003_cracker_box")
CASES = ((0.0, 1e-5), (1e-3, 1e-4), (1e-3, 5e-4), (3e-3, 1e-3))  # (noise, step) metres


def main(out: str) -> None:
    models = P.load_models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    rows = []
    for name in OBJECTS:
        mesh = models[name]
        g = P.host_draws(mesh, 10000, 0)[0]
        q0 = P.host_draws(mesh, 10000, 1)[0]
        lists = jax.tree_util.tree_map(jnp.asarray, NW.build(g, lists=True))
        chunks = jax.tree_util.tree_map(jnp.asarray, NW.build(g))
        tree = cKDTree(g.astype(np.float64))
        rng = np.random.default_rng(0)
        for noise, step in CASES:
            q = (q0 + rng.normal(0, noise, q0.shape)).astype(np.float32)
            near = tree.query(q.astype(np.float64))[1]
            q2 = (q + rng.normal(0, step, q.shape)).astype(np.float32)
            o = NW.slot_order(q2)
            q2, st = jnp.asarray(q2[o]), jnp.asarray(near[o].astype(np.int32))
            a = NW.walk_xla(lists, jnp.asarray(g), q2, st)
            b = NW.walk_xla(chunks, jnp.asarray(g), q2, st)
            moved = (np.asarray(a[0]) != np.asarray(st)).astype(int)
            trips_l = np.asarray(a[1]) + 1 + moved  # entries + one ending trip per vertex (one move at most, mostly)
            trips_c = np.asarray(b[1]) * NW.per_round(chunks)
            n = len(trips_l) // 32 * 32
            prog_l = trips_l[:n].reshape(-1, 32).max(1).mean()
            prog_c = trips_c[:n].reshape(-1, 32).max(1).mean()
            rows.append(dict(object=name, noise_m=noise, step_m=step, candidates_lists=float(np.mean(a[1])),
                             candidates_chunks=float(trips_c.mean()), program_trips_lists=float(prog_l),
                             program_trips_chunks=float(prog_c), ratio=float(prog_c / prog_l),
                             same_answers=float(np.mean(np.asarray(a[0]) == np.asarray(b[0]))),
                             moved=float(moved.mean())))
            r = rows[-1]
            print(f"{name:16s} noise {noise * 1e3:.0f} mm step {step * 1e3:.2f} mm: candidates {r['candidates_lists']:.1f} "
                  f"vs {r['candidates_chunks']:.1f}; program trips {prog_l:.1f} vs {prog_c:.1f} ({r['ratio']:.2f}x); "
                  f"same answers {r['same_answers']:.4f}")
    with open(out, "w") as f:
        json.dump(dict(rows=rows, jax=jax.__version__), f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
