"""Do the samples of the winner check depend on the backend or the batch? ``bench d1`` draws every item's
samples on its device in batches of 32; ``ref_winners.py`` draws one item at a time (on the CPU beside a
GPU call). This draws both ways on the default backend for a few positions of the 177-object set and
saves them, so the CPU's draws can be compared here:

    python3 jaxeval/bench/device_runs/sample_drift.py OUT.npz [POSITIONS]   # default 0,48,132,156

OUT.npz holds, per position k, ``rec_b1_k`` / ``gt_b1_k`` (one at a time) and ``rec_b32_k`` / ``gt_b32_k``
(the whole set in batches of 32), float32 [points, 3], and ``backend``. Returns {position: [rec, gt] equal
across the two batchings}."""
from __future__ import annotations

import os
import sys

import jax
import numpy as np

from jaxeval.bench import protocol as P
from jaxeval.geometry import align as A
from jaxeval.metrics import accuracy


def main(out_path: str, positions: str = "0,48,132,156", points: int = 10_000, objects: int = 177):
    pos = [int(p) for p in positions.split(",")]
    models = P.load_models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    items = P.protocol_set(models, objects)
    cfg = accuracy.D1Config(n_points=points, align=A.AlignConfig(n_starts=512, stages=(A.Stage(0, 0, 100, 1),)))
    gt_ids = sorted({it.object_id for it in items})
    rank = {g: i for i, g in enumerate(gt_ids)}
    out = {"backend": np.array(jax.default_backend())}
    equal = {}
    rs = P.sample_set([it.rec for it in items], [1000 + k for k in range(len(items))], cfg, 32)[0]
    gs = P.sample_set([next(it.gt for it in items if it.object_id == g) for g in gt_ids], list(range(len(gt_ids))),
                      cfg, 32)[0]
    for k in pos:
        it = items[k]
        out[f"rec_b1_{k}"] = P.sample_set([it.rec], [1000 + k], cfg, 1)[0][0]
        out[f"gt_b1_{k}"] = P.sample_set([it.gt], [rank[it.object_id]], cfg, 1)[0][0]
        out[f"rec_b32_{k}"] = rs[k]
        out[f"gt_b32_{k}"] = gs[rank[it.object_id]]
        same = [np.array_equal(out[f"{s}_b1_{k}"], out[f"{s}_b32_{k}"]) for s in ("rec", "gt")]
        print(k, it.object_id, "batch 1 == batch 32 (rec, gt):", same, flush=True)
        equal[k] = same
    np.savez_compressed(out_path, **out)
    return equal


if __name__ == "__main__":
    main(*sys.argv[1:])
