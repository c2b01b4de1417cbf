"""Where our winning start differs from the float64 reference's: both starts in the reference's own
arithmetic. For each such object (a ``bench d1`` JSON's winners against ``ref_winners.py`` rows) this
reruns ``bench.protocol.icp64`` (float64, cKDTree) on exactly those two starts, from the samples
``ref_winners.py`` draws, and reports their final RMSEs, the relative gap between them and the angle
between their final rotations: one pose reached from two starts (a fraction of a degree), or two minima
(issue 13 exempts those within 0.01%). Starts are independent, so each start's float64 trajectory is
the one the full 512-start reference ran. Runs in seconds per object on a CPU. ``JAXEVAL_REF_SAMPLES``
as for ``ref_winners.py`` (another backend's draws).

    python3 jaxeval/bench/device_runs/start_pairs.py D1.json OUT.jsonl REF.jsonl [REF.jsonl ...]
"""
from __future__ import annotations

import json
import sys

import jax
import numpy as np

import ref_winners as RW  # a sibling script: its draws and rows
from jaxeval.bench import protocol as P
from jaxeval.geometry.rotations import quat_to_matrix, super_fibonacci


def main(d1_path: str, out_path: str, *ref_paths: str, points: int = 10_000, starts: int = 512,
         max_iters: int = 100, objects: int = 177) -> list[dict]:
    ours = {w["object"]: w for w in json.load(open(d1_path))["winners"]}
    refs = {row["position"]: row for row in RW.read_rows(ref_paths)}
    items, gt_rank, cfg, drawn = RW.setting(points, starts, max_iters, objects)
    r_starts = np.asarray(quat_to_matrix(np.asarray(super_fibonacci(starts)))).astype(np.float64)
    rows = []
    with open(out_path, "a") as f:
        for k, ref in sorted(refs.items()):
            me = ours.get(ref["object"])
            if me is None or me["start"] == ref["start"]:
                continue
            rec, gt, scale, _ = RW.draw(items, gt_rank, cfg, k, drawn)  # as ref_winners.py draws them
            rec, gt = np.asarray(rec, np.float64), np.asarray(gt, np.float64)
            src, tgt = scale * (rec - rec.mean(0)), gt - gt.mean(0)
            ids = np.array([ref["start"], me["start"]])
            rr, _, rm = P.icp64(src, tgt, r_starts[ids].copy(), np.zeros((2, 3)), max_iters, cfg.align.rel_tol)
            row = {"object": ref["object"], "position": k, "ref_start": int(ids[0]), "our_start": int(ids[1]),
                   "ref_row_rmse": ref["rmse"], "rmse_ref_start": float(rm[0]), "rmse_our_start": float(rm[1]),
                   "our_rmse": me["rmse"], "rel_gap": float((rm[1] - rm[0]) / rm[0]),
                   "deg": P.rotation_deg(rr[0], rr[1]), "backend": jax.default_backend(),
                   "samples": str(drawn["backend"]) if drawn is not None else jax.default_backend()}
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(row, flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *sys.argv[3:])
