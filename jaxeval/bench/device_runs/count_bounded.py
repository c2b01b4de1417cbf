"""Candidates per query of the bounded GPU search (``geometry/nn_bounded.py``) along a real exhaustive
trajectory, on any backend: the exhaustive device engine with the tiled XLA brute force for its
neighbours and ``count_bounded=True`` (the tiles the bounded kernel would evaluate on the same
queries, counted in XLA). On this 2-core CPU ~13 min per object at 64 starts x 10,000 points.
``certify``: with certified re-use (``align._bounded_rows``): also the share of point-iterations searched
(the certificates' second minima come from an XLA brute force over the listed tiles: about twice as long).

    python jaxeval/bench/device_runs/count_bounded.py 024_bowl 64 [certify]   # object (noisy probe), starts
"""
from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp

from jaxeval.bench import protocol as P
from jaxeval.geometry import align as A
from jaxeval.metrics import accuracy
from jaxeval.types import to_device


def main(name: str, starts: int, certify: bool = False, points: int = 10_000):
    models = P.load_models(P.default_models())
    it = [x for x in P.protocol_set(models, 126) if x.object_id == name and x.probe == "noisy"][0]
    cfg = accuracy.D1Config(n_points=points, align=A.AlignConfig.exhaustive(starts, 100, 1e-5))
    g, r = P.sample_set([it.gt], [0], cfg, 1), P.sample_set([it.rec], [1000], cfg, 1)  # as bench align
    scale = A.scale_from_sigmas(to_device(g[3][0]), to_device(r[3][0]))
    rec, gt = to_device(r[0][0]), to_device(g[0][0])
    m = jnp.ones(rec.shape[0], bool)
    _, _, src, tgt = A._centred(rec, m, gt, m, scale)
    r0 = A.quat_to_matrix(to_device(A.super_fibonacci(starts), jnp.float32))
    t0 = jnp.zeros((starts, 3))
    tic = time.perf_counter()
    out = jax.jit(lambda a, b: A.icp_exhaustive_device(a, m, b, m, r0, t0, 100, 1e-5, "brute", with_stats=True,
                                                       count_bounded=True, certify=certify))(src, tgt)
    jax.block_until_ready(out)
    best = int(jnp.argmin(out[2]))
    row = {"object": f"{name}/noisy", "starts": starts, "points": points, "certify": certify, "backend": jax.default_backend(),
           "winner": best, "rmse": float(out[2][best]), "wall_s": time.perf_counter() - tic,
           "searches_per_start": float(out[4]) / points / starts,  # incl. converged starts of live blocks
           "candidates_per_query": float(out[5]) / float(out[4]),
           "searched_share": float(out[6]) / float(out[4]),
           "unbounded_candidates_per_query": int(-(-tgt.shape[0] // 64) * 64)}
    print(json.dumps(row), flush=True)
    return row


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3:4] == ["certify"])
