"""The float64 scipy exhaustive reference (``bench.protocol.scipy_pipeline``: every start to the
convergence test, cKDTree on all cores) on a slice of the 177-object protocol set, one JSON line per
object as it finishes (so a timeout keeps what ran). Samples as ``bench d1 --items`` draws them
(seeds by position in the whole set); compare with a ``bench d1`` JSON's ``winners`` afterwards
(``compare_winners.py``). ``JAXEVAL_REF_SAMPLES=DRIFT.npz`` (``sample_drift.py``'s output, e.g. a GPU's
draws) runs the reference on those points instead: the GPU's draws of the same seeds differ from a
CPU's (PERFORMANCE.md "Session 15"), so a GPU run's winners are checked on its own samples.
``JAXEVAL_REF_SAMPLES=host``: ``protocol.host_draws`` (what ``bench d1 --samples host`` aligns: the same
numbers on every machine), so rows computed anywhere check any engine's winners. Each row carries the
digest of its inputs (``protocol.item_digests``); ``compare_winners.py`` counts the objects whose digests
match (``same_inputs``).
``JAXEVAL_REF_INPUTS=float32``: the reference starts from the float32 clouds and start rotations our
engines receive (``protocol.scipy_pipeline(inputs="float32")``), so only the arithmetic differs.
``JAXEVAL_REF_ENGINE=brute64``: the same reference with brute-force float64 correspondences on JAX's
default device (``bench.brute64``: a GPU checks the 177 objects in minutes); rows say ``"engine"``.

    python3 jaxeval/bench/device_runs/ref_winners.py 0:177:16 OUT.jsonl [POINTS STARTS [MAX_ITERS]]  # 10,000 x 512, 100
    python3 jaxeval/bench/device_runs/ref_winners.py 3,15,27 OUT.jsonl   # a list of positions
"""
from __future__ import annotations

import functools
import json
import os
import sys
import time

import jax
import numpy as np

from jaxeval.bench import protocol as P
from jaxeval.geometry import align as A
from jaxeval.metrics import accuracy


@functools.lru_cache(maxsize=2)
def _models(path: str) -> dict:
    """``protocol.load_models``, read once per process (several calls of ``main`` in tests)."""
    return P.load_models(path)


def read_rows(paths) -> list[dict]:
    """The JSON lines of one or more files (this script's rows), in order."""
    return [json.loads(line) for path in paths for line in open(path) if line.strip()]


def setting(points: int, starts: int, max_iters: int, objects: int = 177):
    """(items, gt_rank, cfg, drawn): the protocol set, each ground truth's sampling seed (its rank), the
    exhaustive D1 config, and ``JAXEVAL_REF_SAMPLES``'s draws ("host": ``protocol.host_draws``; a file:
    ``sample_drift.py``'s draws; None when unset: this backend's)."""
    models = _models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    items = P.protocol_set(models, objects)
    gt_rank = {g: i for i, g in enumerate(items.object_ids())}
    cfg = accuracy.D1Config(n_points=points, align=A.AlignConfig(n_starts=starts, stages=(A.Stage(0, 0, max_iters, 1),)))
    src = os.environ.get("JAXEVAL_REF_SAMPLES", "")
    drawn = "host" if src == "host" else (np.load(src) if src else None)
    return items, gt_rank, cfg, drawn


def draw(items, gt_rank, cfg, k: int, drawn):
    """Item k's (rec points, gt points, scale, digest) as ``bench d1 --items`` draws them here (or with
    ``--samples host`` when ``drawn == "host"``), or from ``drawn`` (another backend's draws of the same
    seeds; the scale stays this one's). digest: ``protocol.item_digests`` of what the winner depends on."""
    it = items[k]
    r, g = P.draw_set([it], cfg, 1, [k], {it.object_id: gt_rank[it.object_id]}, "host" if drawn == "host" else "device")
    scale = float(A.scale_from_sigmas(jax.numpy.asarray(g[3][0]), jax.numpy.asarray(r[3][0])))
    if drawn is not None and drawn != "host":
        rec, gt = drawn[f"rec_b1_{k}"], drawn[f"gt_b1_{k}"]
        return rec, gt, scale, P.draws_digest(rec, r[3][0], gt, g[3][0])
    return r[0][0], g[0][0], scale, P.item_digests(r, g)[0]


def main(items_slice: str, out_path: str, points: int = 10_000, starts: int = 512, max_iters: int = 100):
    items, gt_rank, cfg, drawn = setting(points, starts, max_iters)
    positions = P.parse_positions(items_slice, len(items))
    inputs = os.environ.get("JAXEVAL_REF_INPUTS", "float64")
    engine = os.environ.get("JAXEVAL_REF_ENGINE", "scipy")
    if engine not in ("scipy", "brute64") or (engine == "brute64" and inputs != "float64"):
        raise ValueError(f"JAXEVAL_REF_ENGINE={engine!r} (scipy, or brute64 with float64 inputs)")
    with open(out_path, "a") as f:
        for k in positions:
            it = items[k]
            rec_pts, gt_pts, scale, digest = draw(items, gt_rank, cfg, k, drawn)
            t0 = time.perf_counter()
            if engine == "brute64":
                from jaxeval.bench.brute64 import brute64_pipeline

                ref = brute64_pipeline(rec_pts, gt_pts, scale, cfg.align)
            else:
                ref = P.scipy_pipeline(rec_pts, gt_pts, scale, cfg.align, inputs=inputs)
            row = {"object": f"{it.object_id}/{it.probe}/{it.seed}", "position": k, "start": ref["start"],
                   "rmse": ref["rmse"], "rotation": ref["rotation"], "seconds": time.perf_counter() - t0,
                   "backend": jax.default_backend(),
                   "samples": ("host" if drawn == "host" else str(drawn["backend"])) if drawn is not None
                   else jax.default_backend(), "inputs": inputs, "digest": digest, "engine": engine}
            if "iterations" in ref:
                row["iterations"] = ref["iterations"]
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(row, flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *[int(x) for x in sys.argv[3:6]])
