"""Device check of the fused grid block search (``geometry/grid_pallas.py``) against the bounded tile
kernel (``geometry/nn_bounded.py``, the exhaustive engine's search) on real YCB clouds: is a grid
cheap enough per launch to be the engine's first pass, the bounded kernel answering only what the
grid cannot certify? Usage: ``python3 jaxeval/bench/device_runs/grid_check.py OUT.json`` (models from
$JAXEVAL_YCB_MODELS; on a CPU a small dry run through the Pallas interpreter).

Per object: 10,000 target samples; one engine launch block of 64 x 10,000 queries in the source's
Morton order: ``near`` (other samples + 1 mm noise: late ICP iterations), ``mid`` (+ 5 mm: the
wrong-basin starts, whose RMSE is ~9 mm on the mug), ``start`` (the reconstruction under 64 start
rotations). The bounded kernel is bounded by the neighbour of a 0.2 mm perturbed copy (``seed`` for
``start``), as in ``bounded_check.py``. Per grid (cell edge ``factor`` x the sample spacing, ``cap``
slots per cell): the certified share, whether every certified index is the unbounded kernel's, the
median ms of the grid kernel, of the bounded kernel on all queries and on the uncertified ones only
(gathered on the host, their own launch), and the sum of the last and the grid's (a two-pass search)."""
from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np

from bounded_check import clouds, timed  # a sibling script: the same clouds and timing
from jaxeval.bench import protocol as P
from jaxeval.geometry import grid_nn
from jaxeval.geometry import grid_pallas as GP
from jaxeval.geometry import nn_bounded as NB


def main(out_path):
    cpu = jax.default_backend() == "cpu"
    n, s_ = (2_000, 2) if cpu else (10_000, 64)
    models = P.load_models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    rows = []
    for name in ("024_bowl", "025_mug", "035_power_drill")[: 1 if cpu else None]:
        g, m, plain, sets = clouds(models[name], n, s_, cpu, noise=(("near", 1e-3, 2), ("mid", 5e-3, 4)))
        tiles = NB.prepare(g, m)
        bounded = jax.jit(lambda q, p: NB.search(tiles, q, p, interpret=cpu)[0])
        for label in ("near", "mid", "start"):
            q = sets[label]
            p = NB.seed(tiles, q) if label == "start" else plain(q + 2e-4 * jax.random.normal(jax.random.key(3), q.shape))
            ref = np.asarray(plain(q))
            ms_b = timed(lambda: bounded(q, p))
            for factor, cap in ((2.0, 12), (3.0, 24), (4.0, 32)):
                spec = grid_nn.GridSpec(cell_cap=cap, cell_factor=factor)
                grid = jax.jit(lambda r: grid_nn.build(r, m, spec))(g)
                f = jax.jit(lambda q, grid=grid: GP.block_search(grid, q, interpret=cpu))
                try:
                    idx, ok = (np.asarray(x) for x in f(q))
                    miss = np.flatnonzero(~ok)
                    qm, pm = q[miss], p[miss]
                    row = {"object": name, "set": label, "factor": factor, "cap": cap,
                           "cell_mm": 1e3 * float(grid.h), "certified_share": float(ok.mean()),
                           "certified_equal_unbounded": float(np.mean(idx[ok] == ref[ok])) if ok.any() else None,
                           "candidates_per_query_grid": 8 * cap, "ms_grid": timed(lambda: f(q)),
                           "ms_bounded_all": ms_b,
                           "ms_bounded_uncertified": timed(lambda: bounded(qm, pm)) if len(miss) else 0.0}
                    row["ms_two_pass"] = row["ms_grid"] + row["ms_bounded_uncertified"]
                except Exception as e:  # a Triton refusal is recorded; the sweep goes on
                    row = {"object": name, "set": label, "factor": factor, "cap": cap, "error": repr(e)[:400]}
                print(row, flush=True)
                rows.append(row)
    json.dump({"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "rows": rows},
              open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
