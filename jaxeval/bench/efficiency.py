"""D5 benchmark: the built-in depth-extrusion baseline timed per scene on the real YCB-Video frames.

    python -m jaxeval.bench efficiency [--data ../shared/data] [--repeat 5] [--out bench_efficiency.json]

Each frame goes through the adapter harness exactly as in an evaluation (``jaxeval.adapters.timing.Timer``:
one warm-up call excluded, device synchronised, peak host RSS / device memory sampled), ``--repeat``
timed calls per frame. Beside it, in the same run, the baseline's stages are timed one by one, and
its one numerical kernel, the per-ray exit depth from the completion hull (vectorised half-space
clipping), is checked against a reference: trimesh ray casting (embree when installed) on the same
hull, reporting the time ratio and the largest depth disagreement. A known allocation (``--probe-mib``
on the host and on the JAX device, through the same harness) checks the memory columns. Prints a
table, writes JSON.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def _stages(b, view) -> dict:
    """Seconds per stage of one baseline call (same code path as ``DepthExtrusion.__call__``)."""
    from ..geometry.render import backproject

    t = {}
    t0 = time.perf_counter()
    depth = np.where(np.isfinite(view.depth), view.depth, 0).astype(np.float32)
    h, w = depth.shape
    pts = np.asarray(backproject(depth, np.asarray(view.K, np.float32))[0]).reshape(h, w, 3).astype(np.float64)
    t["backproject"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    up, table = b.table_plane(view, depth)
    t["table_ransac"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(len(view.object_ids)):
        b.object_solid(view, depth, pts, i, up, table)
    t["objects"] = time.perf_counter() - t0
    return t


def _ray_reference(b, view) -> list[dict]:
    """Per object: our hull exit depths vs trimesh ray casting on the same hull."""
    import trimesh
    from scipy.spatial import ConvexHull

    from ..adapters.baseline import grid_sheet, ray_exit_depth
    from ..geometry.render import backproject

    depth = np.where(np.isfinite(view.depth), view.depth, 0).astype(np.float32)
    h, w = depth.shape
    pts = np.asarray(backproject(depth, np.asarray(view.K, np.float32))[0]).reshape(h, w, 3).astype(np.float64)
    up, table = b.table_plane(view, depth)
    out = []
    import math

    from scipy import ndimage
    for i, oid in enumerate(view.object_ids):
        mask = (view.labels == i + 1) & (depth > 0)
        mask = ndimage.binary_erosion(mask, iterations=b.erode_px)
        n_px = int(mask.sum())
        if n_px < b.min_pixels:
            continue
        s = max(1, math.ceil(math.sqrt(n_px / b.max_pixels)))
        rows, cols = np.nonzero(mask)
        r0, c0 = rows.min(), cols.min()
        sheet = grid_sheet(mask[r0::s, c0::s], depth[r0::s, c0::s], b.jump_m * s, b.min_component)
        if sheet is None:
            continue
        v = pts[r0::s, c0::s].reshape(-1, 3)[sheet[0]]
        hull_pts = b.completion_points(v, up, table)
        t0 = time.perf_counter()
        ours = ray_exit_depth(v, hull_pts)
        t_ours = time.perf_counter() - t0
        hull = ConvexHull(hull_pts)
        mesh = trimesh.Trimesh(hull.points, hull.simplices, process=True)
        trimesh.repair.fix_normals(mesh)
        dirs = v / np.linalg.norm(v, axis=1, keepdims=True)
        t0 = time.perf_counter()
        locs, ray_idx, _ = mesh.ray.intersects_location(np.zeros_like(v), dirs, multiple_hits=True)
        t_ref = time.perf_counter() - t0
        ref = np.full(len(v), np.nan)
        np.fmax.at(ref, ray_idx, locs[:, 2])  # the farthest hit along each ray is its exit
        ok = np.isfinite(ours) & np.isfinite(ref)
        out.append({"object_id": oid, "n_rays": len(v), "hull_facets": len(hull.simplices), "ours_s": t_ours,
                    "trimesh_s": t_ref, "ratio": t_ref / max(t_ours, 1e-9),
                    "max_abs_dz_m": float(np.max(np.abs(ours[ok] - ref[ok]))) if ok.any() else float("nan"),
                    "agree_share": float(ok.mean()), "ray_engine": type(mesh.ray).__module__})
    return out


def _memory_probe(mib: int) -> dict:
    """A known allocation through the harness: host (numpy) and device (JAX, default device) arrays
    of ``mib`` MiB held for 0.2 s; the measured peaks above the start should cover them."""
    import jax
    import jax.numpy as jnp

    from ..adapters.protocol import View
    from ..adapters.timing import Timer

    n = mib * 2**20 // 4

    def adapter(view):
        host = np.ones(n, np.float32)
        dev = jnp.ones(n, jnp.float32) + 1.0
        dev.block_until_ready()
        time.sleep(0.2)
        out = float(host[-1] + dev[-1])
        del host, dev
        return out

    view = View(None, None, None, np.eye(3), (1, 1), [], "probe", "probe")
    timer = Timer("probe", warmup=1, interval=0.002)
    timer.call(adapter, view)
    r = timer.rows[-1]
    dev = None if r["device_mem_peak_bytes"] is None else (r["device_mem_peak_bytes"] - (r["device_mem_start_bytes"] or 0)) / 2**20
    return {"alloc_mib": mib, "host_peak_above_start_mib": (r["host_rss_peak_bytes"] - r["host_rss_start_bytes"]) / 2**20,
            "device_peak_above_start_mib": dev, "device_mem_source": r["device_mem_source"],
            "backend": jax.default_backend()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2].parent / "shared" / "data"))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--max-pixels", type=int, default=3000)
    ap.add_argument("--probe-mib", type=int, default=512, help="known allocation for the memory check")
    ap.add_argument("--models", default=None, help="models_root (default DATA/ycb_models)")
    ap.add_argument("--frames", default=None, help="YCB-Video frames (default DATA/ycbv_frames)")
    ap.add_argument("--out", default="bench_efficiency.json")
    args = ap.parse_args(argv)

    import jax

    from ..adapters.baseline import DepthExtrusion
    from ..adapters.protocol import validate_output, view_from_scene
    from ..adapters.timing import Timer, scene_times, timing_frame
    from ..datasets.ycbv import YCBVideo

    data = Path(args.data)
    ds = YCBVideo(args.frames or data / "ycbv_frames", args.models or data / "ycb_models", visib_fract=False)
    b = DepthExtrusion(max_pixels=args.max_pixels)
    timer = Timer("baseline", warmup=1)
    scenes, stages, refs = [], [], []
    for sc in ds.scenes():
        view = view_from_scene(sc)
        for _ in range(args.repeat):
            out, err, row = timer.call(b, view)
            if err is None:
                validate_output(out, view)
        rows = [r for r in timer.rows if r["scene_id"] == sc.scene_id and not r["warmup"]]
        walls = [r["wall_s"] for r in rows]
        st = scene_times(timing_frame([r for r in timer.rows if r["scene_id"] == sc.scene_id])).iloc[0]
        scenes.append({"scene_id": sc.scene_id, "n_objects": len(sc.objects), "median_s": statistics.median(walls),
                       "min_s": min(walls), "max_s": max(walls), "s_per_object": statistics.median(walls) / len(sc.objects),
                       "host_rss_peak_gib": st["host_rss_peak_bytes"] / 2**30 if st["host_rss_peak_bytes"] else None,
                       "device_mem_peak_bytes": st["device_mem_peak_bytes"], "device_mem_source": st["device_mem_source"],
                       "d5_met_2s": statistics.median(walls) < 2.0})
        stages.append({"scene_id": sc.scene_id, **_stages(b, view)})
        refs += [{"scene_id": sc.scene_id, **r} for r in _ray_reference(b, view)]
    probe = _memory_probe(args.probe_mib)
    warm = [r["wall_s"] for r in timer.rows if r["warmup"]]
    meta = {"machine": platform.node(), "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "jax": jax.__version__, "repeat": args.repeat, "max_pixels": args.max_pixels, "warmup_s": warm}
    print(f"D5 baseline on {len(scenes)} real YCB-Video frames ({meta['backend']}, {meta['devices'][0]}); "
          f"warm-up {warm[0]:.2f} s excluded")
    print(f"{'scene':>8} {'objs':>4} {'median s':>9} {'min s':>7} {'max s':>7} {'s/obj':>7} {'RSS GiB':>8} D5<2s")
    for r in scenes:
        print(f"{r['scene_id']:>8} {r['n_objects']:>4} {r['median_s']:>9.3f} {r['min_s']:>7.3f} {r['max_s']:>7.3f} "
              f"{r['s_per_object']:>7.3f} {r['host_rss_peak_gib'] or float('nan'):>8.2f} {r['d5_met_2s']}")
    print("stages (s): " + "; ".join(f"{s['scene_id']}: " + ", ".join(f"{k} {v:.3f}" for k, v in s.items() if k != "scene_id")
                                    for s in stages))
    print(f"{'object':>22} {'rays':>5} {'facets':>6} {'ours s':>8} {'trimesh s':>9} {'ratio':>6} {'max|dz| m':>10} engine")
    for r in refs:
        print(f"{r['object_id']:>22} {r['n_rays']:>5} {r['hull_facets']:>6} {r['ours_s']:>8.4f} {r['trimesh_s']:>9.4f} "
              f"{r['ratio']:>6.1f} {r['max_abs_dz_m']:>10.2e} {r['ray_engine']}")
    print(f"memory check ({probe['backend']}): {probe['alloc_mib']} MiB allocated on host and device; measured peak "
          f"above start: host {probe['host_peak_above_start_mib']:.0f} MiB, device "
          f"{'n/a' if probe['device_peak_above_start_mib'] is None else format(probe['device_peak_above_start_mib'], '.0f')} MiB "
          f"({probe['device_mem_source']})")
    result = {"meta": meta, "scenes": scenes, "stages": stages, "ray_exit_reference": refs, "memory_probe": probe}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    return result


def efficiency(argv=None) -> dict:
    """The ``efficiency`` workload (``python -m jaxeval.bench efficiency ...``): same as ``main``."""
    return main(argv)


if __name__ == "__main__":
    main()
