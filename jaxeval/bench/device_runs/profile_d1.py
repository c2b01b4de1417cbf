"""Where a warm D1 pass spends its device time: the exhaustive D1 pipeline (host draws, ``bench d1``'s
scoring in batches) on a slice of the 177 protocol objects, once to compile and build the graphs, then
once under ``jax.profiler``; the trace's device events summed by name (``jax.profiler.ProfileData``),
per timeline line, with the Delaunay walk kernel's share (events whose name holds ``walk``). Prints the
top events of the busiest line and writes every line's totals as JSON.

    python3 jaxeval/bench/device_runs/profile_d1.py OUT.json [SLICE [POINTS STARTS BATCH]]   # 0:177:4 10000 512 32

On a CPU (a dry run) there is no device plane and the host's lines are summed instead.
"""
from __future__ import annotations

import collections
import glob
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("JAXEVAL_REF_SAMPLES", "host")

import jax  # noqa: E402

from jaxeval.bench import protocol as P  # noqa: E402
from ref_winners import setting  # noqa: E402  (a sibling script)


def device_totals(xplane: str, top: int = 25) -> dict:
    """{line name: {"total_ms", "walk_ms", "events": [[name, count, ms], ...] (the ``top`` largest)}} over
    the GPU planes of one trace (every plane if none is a device's)."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xplane)
    planes = [p for p in data.planes if p.name.startswith("/device:")] or list(data.planes)
    out = {}
    for plane in planes:
        for line in plane.lines:
            acc = collections.defaultdict(lambda: [0, 0.0])
            for e in line.events:
                a = acc[e.name]
                a[0] += 1
                a[1] += e.duration_ns / 1e6
            if not acc:
                continue
            rows = sorted(([k, c, ms] for k, (c, ms) in acc.items()), key=lambda r: -r[2])
            out[f"{plane.name} | {line.name}"] = {
                "total_ms": sum(r[2] for r in rows), "walk_ms": sum(r[2] for r in rows if "walk" in r[0].lower()),
                "events": rows[:top]}
    return out


def main(out_path: str, spec: str = "0:177:4", points: int = 10_000, starts: int = 512, batch: int = 32):
    items, gt_rank, cfg, _ = setting(points, starts, 100)
    positions = P.parse_positions(spec, len(items))
    sub = [items[k] for k in positions]
    gt_seeds = {it.object_id: gt_rank[it.object_id] for it in sub}
    rec, gt = P.draw_set(sub, cfg, batch, positions, gt_seeds, "host")
    t0 = time.perf_counter()
    P.score_set(rec, gt, cfg, batch)  # compile, graphs built and cached
    first = time.perf_counter() - t0
    logdir = tempfile.mkdtemp(prefix="jaxeval_prof_")
    jax.profiler.start_trace(logdir)
    t0 = time.perf_counter()
    P.score_set(rec, gt, cfg, batch)
    warm = time.perf_counter() - t0
    jax.profiler.stop_trace()
    lines = device_totals(sorted(glob.glob(f"{logdir}/**/*.xplane.pb", recursive=True))[-1])
    busiest = max(lines, key=lambda k: lines[k]["total_ms"])
    res = {"objects": len(sub), "points": points, "starts": starts, "batch": batch, "first_pass_s": first,
           "traced_pass_s": warm, "s_per_object": warm / len(sub), "device": str(jax.devices()[0].device_kind),
           "jax": jax.__version__, "env": {k: v for k, v in os.environ.items() if k.startswith("JAXEVAL_")},
           "busiest_line": busiest, "lines": lines}
    b = lines[busiest]
    print(f"{len(sub)} objects: first pass {first:.1f} s, traced pass {warm:.2f} s ({warm / len(sub):.3f} s per object)")
    print(f"busiest line {busiest}: {b['total_ms']:.1f} ms of events, walk kernel {b['walk_ms']:.1f} ms "
          f"({b['walk_ms'] / max(b['total_ms'], 1e-9):.1%})")
    for name, count, ms in b["events"]:
        print(f"  {ms:10.2f} ms  {count:8d} x  {name[:110]}")
    with open(out_path, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], *sys.argv[2:3], *[int(x) for x in sys.argv[3:6]])
