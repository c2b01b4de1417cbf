"""Benchmarks of the D1 kernels against references run in the same process.

    python -m jaxeval.bench chamfer --pairs 64            # (a) batched Chamfer, 10k x 10k pairs
    python -m jaxeval.bench align --object 024_bowl,025_mug   # (b) exhaustive vs pruned vs float64 scipy, per object
    python -m jaxeval.bench d1 --objects 177 --check-exhaustive   # (c) the whole D1 protocol, YCB-sized set
    python -m jaxeval.bench WORKLOAD ...                  # any module jaxeval/bench/WORKLOAD.py with main(argv)

Each prints a table (time per pair/object, throughput, peak device memory, ratio to the reference)
and writes JSON (``--out``, default bench_<workload>.json) with the device, versions and every
timing. References, run in the same process: naive JAX brute force (broadcast-and-min), torch.cdist
when torch is installed, and the float64 scipy cKDTree pipeline on all CPU cores (``workers=-1``).
Meshes: the 21 YCB models (--models: a ycb_models folder or an .npz of them), probe models as in
``jaxeval.bench.protocol``. PERFORMANCE.md records the numbers and what changed.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ..types import to_device
from .timing import timeit as _timeit

WORKLOADS = ("chamfer", "align", "d1")
# bench align's arms for the bounded search's plans (nn_bounded.PLAN): the default plan is the main arm
REF_NAMES = {"scipy": "scipy cKDTree float64 pipeline (all cores)",  # d1 --ref-engine: the reference row's name
             "brute64": "float64 brute force pipeline (brute64, {backend})"}
PLAN_LABELS = {"fused": "fused plan", "bits": "bit-set plan", "lists": "index-list plan"}


@contextlib.contextmanager
def _switched(module, **flags):
    """Set module-level engine switches (e.g. ``align.PALLAS_BOUNDED``) for the calls traced inside, then
    restore their values (the A/B arms of ``bench align``)."""
    was = {k: getattr(module, k) for k in flags}
    for k, v in flags.items():
        setattr(module, k, v)
    try:
        yield
    finally:
        for k, v in was.items():
            setattr(module, k, v)


_JAX_S: dict = {}


def _jax_seconds() -> dict:
    """Seconds JAX has spent so far per monitoring event (tracing, lowering, backend compile, ...): a copy
    of running totals kept by a listener registered on the first call."""
    if not _JAX_S:
        from jax import monitoring

        _JAX_S["_"] = 0.0
        monitoring.register_event_duration_secs_listener(
            lambda event, duration, **kw: _JAX_S.__setitem__(event, _JAX_S.get(event, 0.0) + duration))
    return {k: v for k, v in _JAX_S.items() if k != "_"}


def _peak_bytes() -> int | None:
    st = jax.devices()[0].memory_stats()
    return int(st["peak_bytes_in_use"]) if st and "peak_bytes_in_use" in st else None


def _temp_bytes(jitted, *args) -> int | None:
    """XLA's planned temporary buffer bytes of a jitted function (per launch)."""
    try:
        ma = jitted.lower(*args).compile().memory_analysis()
        return int(ma.temp_size_in_bytes + ma.output_size_in_bytes)
    except Exception:
        return None


def _torch():
    try:
        import torch

        return torch, ("cuda" if torch.cuda.is_available() else "cpu")
    except ImportError:
        return None, None


# ----------------------------------------------------------------------------- (a) chamfer

def bench_chamfer(args) -> dict:
    import jaxeval
    from scipy.spatial import cKDTree

    from . import protocol as P

    models = P.load_models(args.models)
    names = sorted(models)
    meshes = [models[names[k % len(names)]] for k in range(args.pairs)]
    mb = lambda s: jaxeval.sample_surface(jaxeval.mesh_batch(meshes), jax.random.key(s), n=args.points)[0]  # noqa: E731
    g = np.asarray(mb(0).points)
    p = np.asarray(mb(1).points) + np.float32(0.002)
    pb, gb = jaxeval.point_batch(list(p)), jaxeval.point_batch(list(g))
    ref_cd = [0.5 * (cKDTree(b.astype(np.float64)).query(a.astype(np.float64), workers=-1)[0].mean()
                     + cKDTree(a.astype(np.float64)).query(b.astype(np.float64), workers=-1)[0].mean())
              for a, b in zip(p, g)]
    rows, err, mem = {}, {}, {}
    methods = ("kdtree", "brute") if jax.default_backend() == "cpu" else ("pallas", "brute")
    for method in methods:
        f = jax.jit(lambda a, b, m=method: jaxeval.chamfer(a, b, nn_method=m)["cd"])
        key = f"jaxeval ({method})"
        rows[key] = _timeit(lambda: f(pb, gb), args.repeat)
        err[key] = float(np.max(np.abs(np.asarray(f(pb, gb)) - ref_cd) / np.asarray(ref_cd)))
        mem[key] = _temp_bytes(f, pb, gb)

    @jax.jit
    def naive(a, b):
        d = jnp.sqrt(jnp.sum((a[:, :, None] - b[:, None]) ** 2, -1))
        return 0.5 * (d.min(2).mean(1) + d.min(1).mean(1))

    if args.points <= 10_000 and (jax.default_backend() != "cpu" or args.pairs * args.points ** 2 <= 4e8):
        pj, gj = to_device(p), to_device(g)  # unpadded: the naive kernel knows no masks
        rows["naive JAX broadcast-min"] = _timeit(lambda: naive(pj, gj), args.repeat)
        err["naive JAX broadcast-min"] = float(np.max(np.abs(np.asarray(naive(pj, gj)) - ref_cd) / np.asarray(ref_cd)))
        mem["naive JAX broadcast-min"] = _temp_bytes(naive, pj, gj)

    def scipy_ref():
        return [0.5 * (cKDTree(b.astype(np.float64)).query(a.astype(np.float64), workers=-1)[0].mean()
                       + cKDTree(a.astype(np.float64)).query(b.astype(np.float64), workers=-1)[0].mean())
                for a, b in zip(p, g)]
    rows["scipy cKDTree float64 (all cores)"] = _timeit(scipy_ref, max(1, args.repeat // 2))
    torch, dev = _torch()
    if torch is not None:
        tp, tg = torch.as_tensor(p).to(dev), torch.as_tensor(g).to(dev)

        def torch_ref():
            d = torch.cdist(tp, tg)
            out = 0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1))
            if out.is_cuda:
                torch.cuda.synchronize()
            return out
        rows["torch.cdist"] = _timeit(torch_ref, args.repeat)
        err["torch.cdist"] = float(np.max(np.abs(torch_ref().cpu().numpy() - ref_cd) / np.asarray(ref_cd)))
        if dev == "cuda":
            mem["torch.cdist"] = int(torch.cuda.max_memory_allocated())
    return {"workload": "chamfer", "pairs": args.pairs, "points": args.points, "unit": "seconds per pair",
            "times": {k: [t / args.pairs for t in v] for k, v in rows.items()}, "max_rel_err_cd_vs_float64": err,
            "device_bytes": mem, "reference": "scipy cKDTree float64 (all cores)",
            "floor_note": "2 x N x M distance evaluations per pair"}


# ----------------------------------------------------------------------------- (b) align

def bench_align(args) -> dict:
    """Per object (``--object``, comma-separated): the exhaustive engine (every start at full
    resolution), the old pruned coarse-to-fine schedule and the float64 scipy exhaustive reference
    (cKDTree, all cores), in one run; winners, RMSE gaps to the reference, search statistics, wall
    and process CPU seconds and the load average (``os.getloadavg``) around each timing.
    ``--ref-starts K`` runs the reference on K evenly spaced of the starts and extrapolates its time
    linearly (its cost is per start; reported as extrapolated), comparing every one of those K
    starts' RMSE with ours. ``--steps`` runs the former single-object kernel comparison instead."""
    if args.steps:
        return bench_align_steps(args)
    from ..geometry import align as A
    from ..geometry import nn_bounded as NB
    from ..metrics import accuracy
    from . import protocol as P

    models = P.load_models(args.models)
    names = args.object.split(",")
    probes = args.probe.split(",")
    exh = A.AlignConfig.exhaustive(args.starts, args.max_iters, 1e-5)
    c2f = A.AlignConfig.coarse_to_fine(n_starts=args.starts)
    on_cpu = jax.default_backend() == "cpu"
    ref_key = "scipy float64 exhaustive (all cores)" + (" [extrapolated]" if 0 < args.ref_starts < args.starts else "")
    rows = {k: [] for k in ("jaxeval exhaustive", "jaxeval coarse-to-fine (pruned)", ref_key)
            if not (args.no_reference and k.startswith("scipy"))}
    per_object = []

    def timed_call(fn):
        """(result, wall s, process CPU s, (load before, load after) 1-min averages)."""
        l0, c0, t0 = os.getloadavg()[0], time.process_time(), time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t0, time.process_time() - c0, (l0, os.getloadavg()[0])

    for name in names:
        for probe in probes:
            it = [x for x in P.protocol_set(models, 126) if x.object_id == name and x.probe == probe][0]
            cfg = accuracy.D1Config(n_points=args.points, align=exh)
            g = P.sample_set([it.gt], [0], cfg, 1)
            r = P.sample_set([it.rec], [1000], cfg, 1)
            scale = A.scale_from_sigmas(to_device(g[3][0]), to_device(r[3][0]))
            rec, gt = to_device(r[0][0]), to_device(g[0][0])
            ones = jnp.ones(rec.shape[0], bool)
            rec_o = {"object": f"{name}/{probe}"}
            stats = {}

            def run_one(cfg, stats=None):
                """(alignment, wall s, cpu s, loads): eager on a CPU (the host engine, timed once after a
                small warm-up that compiles its kernels), jitted and median-timed on an accelerator."""
                if on_cpu:
                    extra = {} if stats is None else {"stats": stats}
                    A.align_single(rec, ones, gt, ones, config=dataclasses.replace(cfg, n_starts=4), scale=scale)
                    out, t, c, ld = timed_call(lambda: A.align_single(rec, ones, gt, ones, config=cfg, scale=scale,
                                                                      **extra))
                    float(out.rmse)
                    return out, t, c, ld
                rcfg = cfg.resolved(traced=True)
                graph = None
                if rcfg.nn_method == "walk" and rcfg.engine_resolved() == "exhaustive":  # built on the host, timed
                    from ..geometry import nn_walk as NW

                    graph = NW.build_many(np.asarray(gt)[None], np.ones((1, gt.shape[0]), bool))
                    graph = jax.tree_util.tree_map(lambda x: to_device(x[0]), graph)
                f = jax.jit(lambda a, b, s, gr: A.align_single(a, ones, b, ones, config=rcfg, scale=s, graph=gr))
                l0 = os.getloadavg()[0]
                t = statistics.median(_timeit(lambda: f(rec, gt, scale, graph), args.repeat))
                return f(rec, gt, scale, graph), t, float("nan"), (l0, os.getloadavg()[0])

            if not on_cpu:  # the device engine's search counts, from one eager call
                A.align_single(rec, ones, gt, ones, config=exh.resolved(), scale=scale, stats=stats)
            al, t_exh, c_exh, ld = run_one(exh, stats if on_cpu else None)
            rows["jaxeval exhaustive"].append(t_exh)
            if not on_cpu and exh.resolved(traced=True).nn_method == "walk":  # A/B: the bounded Pallas kernel
                with _switched(A, AUTO_EXHAUSTIVE_ACCELERATOR="pallas"):
                    al_p, t_p, _, _ = run_one(exh)
                rows.setdefault("jaxeval exhaustive, bounded Pallas kernel", []).append(t_p)
                rec_o["exhaustive_bounded"] = {"rmse": float(al_p.rmse), "start": int(al_p.start), "wall_s": t_p}
                print(f"{name}/{probe} exhaustive, bounded Pallas kernel: {t_p:.2f} s, rmse {float(al_p.rmse):.6e}, "
                      f"start {int(al_p.start)}", flush=True)
            if not on_cpu and exh.resolved(traced=True).nn_method == "pallas":  # A/B: the unbounded fused kernel
                with _switched(A, PALLAS_BOUNDED=False):
                    al_p, t_p, _, _ = run_one(exh)
                rows.setdefault("jaxeval exhaustive, unbounded fused kernel", []).append(t_p)
                rec_o["exhaustive_unbounded"] = {"rmse": float(al_p.rmse), "start": int(al_p.start), "wall_s": t_p}
                print(f"{name}/{probe} exhaustive, unbounded kernel: {t_p:.2f} s, rmse {float(al_p.rmse):.6e}, "
                      f"start {int(al_p.start)}", flush=True)
                # and C: the bounded kernel with certified re-use (A.PALLAS_CERTIFY), its counts from one eager call
                st_c = {}
                with _switched(A, PALLAS_CERTIFY=True):
                    A.align_single(rec, ones, gt, ones, config=exh.resolved(), scale=scale, stats=st_c)
                    al_c, t_c, _, _ = run_one(exh)
                rows.setdefault("jaxeval exhaustive, bounded + certified re-use", []).append(t_c)
                rec_o["exhaustive_certified"] = {"rmse": float(al_c.rmse), "start": int(al_c.start), "wall_s": t_c,
                                                 "searched_share": st_c["searched"] / st_c["queries"],
                                                 "candidates_per_query": st_c["candidates"] / st_c["queries"]}
                print(f"{name}/{probe} exhaustive, certified re-use: {rec_o['exhaustive_certified']}", flush=True)
                # and D: the bounded kernel under each other plan of how its blocks learn their tiles
                # (nn_bounded.PLAN; the default arm above runs NB.PLAN): the same tiles, so the same bits
                for plan in [p for p in PLAN_LABELS if p != NB.PLAN]:
                    with _switched(NB, PLAN=plan):
                        al_b, t_b, _, _ = run_one(exh)
                    rows.setdefault(f"jaxeval exhaustive, bounded, {PLAN_LABELS[plan]}", []).append(t_b)
                    rec_o[f"exhaustive_{plan}"] = {"rmse": float(al_b.rmse), "start": int(al_b.start), "wall_s": t_b}
                    print(f"{name}/{probe} exhaustive, {PLAN_LABELS[plan]}: {rec_o[f'exhaustive_{plan}']}", flush=True)
            rec_o["exhaustive"] = {"rmse": float(al.rmse), "start": int(al.start), "wall_s": t_exh, "cpu_s": c_exh,
                                   "load1": ld}
            rmse_all = stats.pop("rmse_all", None)
            stats.pop("per_iteration", None)
            print(f"{name}/{probe} exhaustive: {t_exh:.1f} s (cpu {c_exh:.1f} s, load {ld[0]:.1f}/{ld[1]:.1f}), "
                  f"rmse {float(al.rmse):.6e}, start {int(al.start)}, {stats}", flush=True)
            if "candidates" in stats:  # device engine
                rec_o["start_iterations"] = stats["queries"] / int(ones.sum())
                if stats["candidates"] >= 0:
                    rec_o["candidates_per_query"] = stats["candidates"] / stats["queries"]
                    rec_o["searched_share"] = stats["searched"] / stats["queries"]
            elif stats:
                nv = int(ones.sum())
                pts = stats["steps"] * nv + args.starts * nv
                rec_o["searched_share"] = stats["searched"] / pts  # point-iterations that ran a tree search
                rec_o["search_time_share"] = stats["search_s"] / t_exh
                rec_o["start_iterations"] = stats["steps"]
                if "nodes" in stats:
                    rec_o["tree_nodes_per_search"] = stats["nodes"] / max(stats["searched"], 1)
                    rec_o["tree_nodes_per_query"] = stats["nodes"] / pts
                    rec_o["coincident_start_iterations"] = stats["coincident"]
                if stats.get("walked"):  # the Delaunay walk (host_nn): every seeded query walks
                    rec_o["walked_share"] = stats["walked"] / pts
                    rec_o["walk_scans_per_walk"] = stats["scans"] / stats["walked"]
                    rec_o["walk_distances_per_walk"] = stats["evals"] / stats["walked"]
            al2, t_c2f, c_c2f, ld = run_one(c2f)
            rows["jaxeval coarse-to-fine (pruned)"].append(t_c2f)
            rec_o["coarse_to_fine"] = {"rmse": float(al2.rmse), "start": int(al2.start), "wall_s": t_c2f,
                                       "cpu_s": c_c2f, "load1": ld}
            print(f"{name}/{probe} coarse-to-fine: {t_c2f:.1f} s (cpu {c_c2f:.1f} s, load {ld[0]:.1f}/{ld[1]:.1f}), "
                  f"rmse {float(al2.rmse):.6e}, start {int(al2.start)}", flush=True)
            if args.no_reference:  # on a GPU host: the float64 reference is CPU work (minutes); skip it
                per_object.append(rec_o)
                print(rec_o, flush=True)
                continue
            k = args.ref_starts if 0 < args.ref_starts < args.starts else args.starts
            ids = np.arange(0, args.starts, args.starts / k).astype(int)[:k]
            ref, t_ref, c_ref, ld = timed_call(lambda: P.scipy_pipeline(np.asarray(rec), np.asarray(gt), float(scale), exh,
                                                                        start_ids=None if k == args.starts else ids))
            f = args.starts / k
            rows[ref_key].append(t_ref * f)
            rec_o["reference"] = {"rmse": ref["rmse"], "start": ref["start"], "wall_s": t_ref * f, "cpu_s": c_ref * f,
                                  "load1": ld, "starts_run": k, "extrapolated": k < args.starts}
            if rmse_all is not None:
                mine = rmse_all[ids]
                rel = (mine - ref["rmse_all"]) / ref["rmse_all"]
                rec_o["per_start_rel_gap_max"] = float(np.max(np.abs(rel)))
                rec_o["per_start_within_0.1pct"] = f"{int(np.sum(np.abs(rel) < 1e-3))}/{k}"
            # gaps to the reference's best (of all starts; of the K run when extrapolated: ours is over all)
            rec_o["gap_exhaustive"] = (float(al.rmse) - ref["rmse"]) / ref["rmse"]
            rec_o["gap_coarse_to_fine"] = (float(al2.rmse) - ref["rmse"]) / ref["rmse"]
            rec_o["speedup_vs_reference_wall"] = t_ref * f / t_exh
            rec_o["speedup_vs_reference_cpu"] = c_ref / c_exh * f
            per_object.append(rec_o)
            print(rec_o, flush=True)
    return {"workload": "align", "points": args.points, "starts": args.starts, "max_iters": args.max_iters,
            "unit": "seconds per object (wall)", "times": rows, "objects": per_object, "reference": ref_key}


def bench_align_steps(args) -> dict:
    from ..geometry import align as A
    from ..geometry import nn as NN
    from ..metrics import accuracy
    from . import protocol as P
    from .schedule import exhaustive_trace

    models = P.load_models(args.models)
    items = [it for it in P.protocol_set(models, 126) if it.object_id == args.object and it.probe == args.probe]
    it = items[0]
    cfg = accuracy.D1Config(n_points=args.points, align=_align_config(args))
    g = P.sample_set([it.gt], [0], cfg, 1)
    r = P.sample_set([it.rec], [1000], cfg, 1)
    scale = A.scale_from_sigmas(to_device(g[3][0]), to_device(r[3][0]))
    rec, gt = to_device(r[0][0]), to_device(g[0][0])
    ones = jnp.ones(rec.shape[0], bool)
    rows, rmse, mem = {}, {}, {}
    acfg = cfg.align.resolved(traced=True)
    f = jax.jit(lambda a, b, s: A.align_single(a, ones, b, ones, config=acfg, scale=s))
    rows["jaxeval coarse-to-fine"] = _timeit(lambda: f(rec, gt, scale), args.repeat)
    al = f(rec, gt, scale)
    rmse["jaxeval coarse-to-fine"] = (float(al.rmse), int(al.start))
    mem["jaxeval coarse-to-fine"] = _temp_bytes(f, rec, gt, scale)
    if args.exhaustive:
        nn = NN.traced_method("auto")

        @jax.jit
        def exh(a, b, s):
            src, tgt = s * (a - a.mean(0)), b - b.mean(0)
            last, ref, its = exhaustive_trace(src, tgt, ones, args.starts, 100, 1e-5, 200, 1e-6, nn)
            return ref.min(), jnp.argmin(ref), last
        rows["exhaustive JAX (all starts, full resolution, 200 it, tol 1e-6)"] = _timeit(lambda: exh(rec, gt, scale), 1)
        m, i, _ = exh(rec, gt, scale)
        rmse["exhaustive JAX (all starts, full resolution, 200 it, tol 1e-6)"] = (float(m), int(i))
    # one exhaustive nearest-neighbour step: every start's 10k moved points against the 10k target
    src = scale * (rec - rec.mean(0))
    rs = A.quat_to_matrix(to_device(A.super_fibonacci(args.starts), jnp.float32))
    moved = A._move(src, rs, jnp.zeros((args.starts, 3)))
    step = {}
    for m in (["pallas"] if jax.default_backend() != "cpu" else []) + ["brute"]:
        fn = jax.jit(lambda x, m=m: A._nn_all(x, gt, ones, 1024, m))
        step[f"jaxeval ({m})"] = statistics.median(_timeit(lambda: fn(moved), args.repeat))

    @jax.jit
    def naive_step(x):  # per start: [N, M] distances materialised, then argmin
        return jax.lax.map(lambda y: jnp.argmin(jnp.sum((y[:, None] - gt[None]) ** 2, -1), 1), x)
    step["naive JAX broadcast-argmin"] = statistics.median(_timeit(lambda: naive_step(moved), 1))
    torch, dev = _torch()
    if torch is not None:
        tm, tg = torch.as_tensor(np.asarray(moved)).to(dev), torch.as_tensor(np.asarray(gt)).to(dev)

        def torch_step():
            out = [torch.cdist(tm[i:i + 16], tg[None]).argmin(-1) for i in range(0, tm.shape[0], 16)]
            if dev == "cuda":
                torch.cuda.synchronize()
            return out
        step["torch.cdist argmin"] = statistics.median(_timeit(torch_step, 1))
    # the float64 scipy pipeline of the same schedule, all cores
    t0 = time.perf_counter()
    ref = P.scipy_pipeline(np.asarray(rec), np.asarray(gt), float(scale), cfg.align)
    rows["scipy cKDTree float64 coarse-to-fine (all cores)"] = [time.perf_counter() - t0]
    rmse["scipy cKDTree float64 coarse-to-fine (all cores)"] = (ref["rmse"], ref["start"])
    return {"workload": "align", "object": f"{it.object_id}/{it.probe}", "points": args.points,
            "starts": args.starts, "unit": "seconds per object", "times": rows, "rmse_start": rmse,
            "device_bytes": mem, "nn_step_seconds": step,
            "reference": "scipy cKDTree float64 coarse-to-fine (all cores)"}


# ----------------------------------------------------------------------------- (c) d1

def bench_d1(args) -> dict:
    from ..batching import auto_batch_size
    from ..geometry import align as A
    from ..geometry import nn as NN
    from ..geometry import nn_bounded as NB
    from ..geometry import nn_walk as NW
    from ..metrics import accuracy
    from . import protocol as P
    from .schedule import exhaustive_trace

    models = P.load_models(args.models)
    t0 = time.perf_counter()
    items = P.protocol_set(models, args.objects)
    positions, gt_seeds = None, None
    if args.items:  # a slice of the set, e.g. 0:177:4, with the whole set's samples (winners comparable)
        if args.ref_objects or args.check_exhaustive or args.exhaustive_from or args.naive:
            raise SystemExit("--items compares winners only (no --ref-objects, --check-exhaustive, --exhaustive-from, --naive)")
        gt_seeds = {g: i for i, g in enumerate(items.object_ids())}
        positions = P.parse_positions(args.items, len(items))
        items = [items[k] for k in positions]
    t_prep = time.perf_counter() - t0
    cfg = accuracy.D1Config(n_points=args.points, align=_align_config(args))
    batch = args.batch or auto_batch_size(cfg, len(items))
    rows, mem = {}, {}
    jax_s = _jax_seconds()
    digests: list = []
    drawn: list = []
    t0 = time.perf_counter()
    out = P.d1_pipeline(items, cfg, batch, positions, gt_seeds, args.samples, digests, drawn)
    t_first = time.perf_counter() - t0
    jax_s = {k.rsplit("/", 1)[-1]: round(v - jax_s.get(k, 0.0), 3) for k, v in _jax_seconds().items()}
    warm = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out = P.d1_pipeline(items, cfg, batch, positions, gt_seeds, args.samples)
        warm.append(time.perf_counter() - t0)
    n = len(items)
    # --repeat 0: only the first call, compile included (a device call too short for two passes)
    rows["jaxeval (sample + scale + align + Chamfer)"] = [w / n for w in warm] or [t_first / n]
    mem["jaxeval (sample + scale + align + Chamfer)"] = _peak_bytes()
    result = {"workload": "d1", "objects": n, "stages": [dataclasses.astuple(s_) for s_ in cfg.align.stages],
              "nn_blocks": os.environ.get("JAXEVAL_PALLAS_BLOCKS", "default"),
              "cull_blocks": [NB.BLOCK_Q, NB.BLOCK_R, NB.WARPS, NB.STAGES], "cull_plan": NB.PLAN,
              "nn_method": cfg.align.resolved().nn_method, "walk_blocks": [NW.K_DEFAULT, NW.BLOCK_Q, NW.WARPS],
              "points": args.points, "starts": args.starts, "batch": batch, "start_block": cfg.align.block,
              "walk_fit": {**A.walk_fit(), "fused": A.FUSED_FIT},
              "walk_layout": {"sort": NW.SORT, "lists": NW.LISTS, "prefetch": NW.PREFETCH},
              "unit": "seconds per object", "first_run_s_incl_compile": t_first, "probe_build_s": t_prep,
              "first_run_jax_seconds": jax_s,  # tracing, lowering, compiling (jax.monitoring) within it
              "cd_median": float(np.median(out["cd"])), "samples": args.samples,
              "winners": [{"object": f"{it.object_id}/{it.probe}/{it.seed}", "start": int(out["align_start"][k]),
                           "rmse": float(out["align_rmse"][k]),
                           "rotation": [round(float(x), 8) for x in out["align_R"][k]], "digest": digests[k]}
                          for k, it in enumerate(items)]}
    if args.winners_from:  # the same protocol set run elsewhere (another engine, card or commit)
        theirs = {w["object"]: w for w in json.load(open(args.winners_from))["winners"]}
        result["winners_vs"] = {"file": args.winners_from, **P.compare_winners(result["winners"], theirs)}
    sub = items[: args.ref_objects]
    if args.naive and sub:  # the same pipeline with XLA's tiled brute force
        ncfg = dataclasses.replace(cfg, align=dataclasses.replace(cfg.align, nn_method="brute"))
        P.d1_pipeline(sub, ncfg, len(sub))
        t0 = time.perf_counter()
        P.d1_pipeline(sub, ncfg, len(sub))
        rows["JAX tiled brute force (same pipeline)"] = [(time.perf_counter() - t0) / len(sub)]
    # the float64 reference pipeline (scipy on all cores, or brute64 on this device): the same samples
    # (the first pass's), the same schedule
    rsm, gsm = drawn
    scale = np.asarray(jax.vmap(A.scale_from_sigmas)(to_device(gsm[3]), to_device(rsm[3])))
    ref_name = REF_NAMES[args.ref_engine].format(backend=jax.default_backend())
    if sub:
        if args.ref_engine == "brute64":
            from .brute64 import brute64_pipeline as ref_pipeline
        else:
            ref_pipeline = P.scipy_pipeline
        t0 = time.perf_counter()
        sp = [ref_pipeline(rsm[0][k], gsm[0][k], float(scale[k]), cfg.align) for k in range(len(sub))]
        rows[ref_name] = [(time.perf_counter() - t0) / len(sub)]
        e = args.ref_engine
        result[f"{e}_vs_jaxeval_cd_rel"] = [float(abs(s["cd"] - out["cd"][k]) / s["cd"]) for k, s in enumerate(sp)]
        result[f"{e}_same_start"] = [int(s["start"]) == int(out["align_start"][k]) for k, s in enumerate(sp)]
        result[f"{e}_winners"] = P.compare_winners(result["winners"][: len(sub)], {
            w["object"]: {"start": s["start"], "rmse": s["rmse"], "rotation": s["rotation"]}
            for w, s in zip(result["winners"], sp)})
    if args.exhaustive_from:
        z = np.load(args.exhaustive_from)
        meta = json.loads(str(z["meta"]))
        m = min(len(meta), n)
        assert all(meta[k]["object_id"] == items[k].object_id and meta[k]["probe"] == items[k].probe for k in range(m))
        ref_all = z["exh_ref"][:m]
        ref_min, ref_arg = ref_all.min(1), ref_all.argmin(1)
        gap = (out["align_rmse"][:m] - ref_min) / ref_min
        from_ours = ref_all[np.arange(m), out["align_start"][:m].astype(int)]
        result.update(exhaustive_objects=m, exhaustive_max_gap=float(gap.max()),
                      exhaustive_n_over_0p1pct=int((gap > 1e-3).sum()),
                      exhaustive_same_start=int((out["align_start"][:m] == ref_arg).sum()),
                      exhaustive_winner_gap_max=float(((from_ours - ref_min) / ref_min).max()),
                      exhaustive_worst=[f"{items[k].object_id}/{items[k].probe}/{items[k].seed}: {100 * gap[k]:+.4f}%"
                                        for k in np.argsort(-gap)[:5]])
    if args.check_exhaustive:
        nn = NN.traced_method("auto")

        @jax.jit
        def exh(a, b, s):
            def one(a, b, s):
                m = jnp.ones(a.shape[0], bool)
                src, tgt = s * (a - a.mean(0)), b - b.mean(0)
                _, ref, _ = exhaustive_trace(src, tgt, m, args.starts, 100, 1e-5, 200, 1e-6, nn)
                return ref.min(), jnp.argmin(ref), ref
            return jax.vmap(one)(a, b, s)
        eb = args.exhaustive_batch
        ref_min, ref_arg, ref_all = [], [], []
        t0 = time.perf_counter()
        for b0 in range(0, n, eb):
            sl = np.arange(b0, min(b0 + eb, n))
            pad = np.concatenate([sl, np.full(eb - len(sl), sl[0])])
            m, i, a = jax.device_get(exh(to_device(rsm[0][pad]), to_device(gsm[0][pad]), to_device(scale[pad])))
            ref_min += list(m[: len(sl)]); ref_arg += list(i[: len(sl)]); ref_all += list(a[: len(sl)])
        result["exhaustive_s_per_object"] = (time.perf_counter() - t0) / n
        ref_min = np.asarray(ref_min)
        gap = (out["align_rmse"] - ref_min) / ref_min
        # the exhaustive RMSE reached from our winning start (equal winner up to near-ties)
        from_ours = np.asarray([ref_all[k][int(out["align_start"][k])] for k in range(n)])
        result.update(exhaustive_max_gap=float(gap.max()), exhaustive_n_over_0p1pct=int((gap > 1e-3).sum()),
                      exhaustive_same_start=int((out["align_start"] == np.asarray(ref_arg)).sum()),
                      exhaustive_winner_gap_max=float(((from_ours - ref_min) / ref_min).max()),
                      exhaustive_worst=[f"{items[k].object_id}/{items[k].probe}/{items[k].seed}: {100 * gap[k]:+.4f}%"
                                        for k in np.argsort(-gap)[:5]])
    result.update(times=rows, device_bytes=mem, reference=ref_name)
    return result


def _align_config(args):
    from ..geometry import align as A

    nn = {"nn_method": args.nn_method} if getattr(args, "nn_method", "auto") != "auto" else {}
    if getattr(args, "block", 0):
        nn["block"] = args.block
    if not args.stages:
        return A.AlignConfig(n_starts=args.starts, **nn)  # the exhaustive procedure
    st = []
    for part in args.stages.split(","):
        ns, nt, it, keep = (int(x) for x in part.split(":"))
        st.append(A.Stage(ns, nt, it, keep))
    cfg = A.AlignConfig(n_starts=args.starts, stages=tuple(st), **nn)
    if cfg.engine_resolved() == "coarse_to_fine":  # a pruned schedule: coarse_to_fine's basin dedupe
        cfg = A.AlignConfig.coarse_to_fine(n_starts=args.starts, stages=tuple(st), **nn)
    return cfg


def _report(result: dict) -> str:
    ref = statistics.median(result["times"][result["reference"]]) if result["reference"] in result["times"] else None
    lines = [f"workload {result['workload']} on {result['device']} ({result['unit']})",
             f"{'method':58s} {'median':>12s} {'min':>12s} {'per s':>10s} {'x vs ref':>9s} {'dev MB':>8s}"]
    mem = result.get("device_bytes", {})
    for k, v in result["times"].items():
        med = statistics.median(v)
        mb = mem.get(k)
        lines.append(f"{k:58s} {med:12.6f} {min(v):12.6f} {1 / med:10.1f} "
                     f"{(ref / med if ref else float('nan')):9.1f} {(mb / 2**20 if mb else float('nan')):8.1f}")
    for k, v in result.items():
        if k not in ("times", "device_bytes", "workload", "unit", "reference", "device"):
            lines.append(f"  {k}: {v}")
    return "\n".join(lines)


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-") and argv[0] not in WORKLOADS:
        import importlib

        try:  # another benchmark module registers itself by its name: jaxeval/bench/<workload>.py
            mod = importlib.import_module(f"jaxeval.bench.{argv[0]}")
        except ModuleNotFoundError as exc:
            if exc.name != f"jaxeval.bench.{argv[0]}":
                raise
            raise SystemExit(f"unknown workload {argv[0]!r}: built in {WORKLOADS}, or a module "
                             f"jaxeval/bench/<workload>.py with main(argv)")
        return mod.main(argv[1:])
    from . import protocol as P

    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workload", choices=WORKLOADS)
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--pairs", type=int, default=64, help="chamfer: pairs per batch")
    ap.add_argument("--objects", type=int, default=177, help="d1: objects in the protocol set")
    ap.add_argument("--object", default="024_bowl", help="align: the YCB object")
    ap.add_argument("--probe", default="noisy", help="align: its probe model")
    ap.add_argument("--starts", type=int, default=512)
    ap.add_argument("--batch", type=int, default=0, help="d1: items per launch (0: jaxeval.batching auto)")
    ap.add_argument("--exhaustive", action="store_true", help="align --steps: also time the exhaustive procedure")
    ap.add_argument("--steps", action="store_true", help="align: the former one-object kernel comparison")
    ap.add_argument("--no-reference", action="store_true", help="align: skip the float64 scipy reference")
    ap.add_argument("--max-iters", type=int, default=100, help="align: the exhaustive procedure's iterations")
    ap.add_argument("--ref-starts", type=int, default=0, help="align: run the float64 reference on this many evenly "
                    "spaced starts and extrapolate its time linearly (0: all)")
    ap.add_argument("--check-exhaustive", action="store_true", help="d1: every winner vs the exhaustive procedure")
    ap.add_argument("--exhaustive-batch", type=int, default=8)
    ap.add_argument("--ref-objects", type=int, default=2, help="d1: objects timed with the float64 reference")
    ap.add_argument("--ref-engine", choices=tuple(REF_NAMES), default="scipy",
                    help="d1: the float64 reference: scipy cKDTree on all cores, or brute64 (brute force in JAX "
                         "x64 on this device: a GPU checks the 177 objects in minutes)")
    ap.add_argument("--naive", action="store_true", help="d1: also time the tiled XLA brute-force pipeline")
    ap.add_argument("--stages", default="", help="alignment schedule n_source:n_target:max_iters:keep,... "
                    "(default: AlignConfig's, the exhaustive procedure; several stages: the pruned schedule)")
    ap.add_argument("--exhaustive-from", default="", help="d1: reference per-start RMSEs from a schedule study "
                    "(same objects, samples and scales) instead of --check-exhaustive")
    ap.add_argument("--items", default="", help="d1: only these of the protocol set (a slice start:stop:step or a list 3,15,27)")
    ap.add_argument("--samples", choices=("device", "host"), default="device",
                    help="d1: draw the samples on the device (the runner's sampler) or on the host "
                         "(protocol.host_draws: the same numbers on every machine, for winner checks)")
    ap.add_argument("--winners-from", default="", help="d1: compare every winner with a bench_d1 JSON of the same set")
    ap.add_argument("--nn-method", default="auto", choices=("auto", "brute", "kdtree", "pallas", "grid", "walk"),
                    help="d1: the alignment's nearest-neighbour search (auto: AlignConfig's; walk: the Delaunay walk "
                         "engine, geometry.nn_walk)")
    ap.add_argument("--block", type=int, default=0, help="d1, align: starts per launch of the exhaustive device engine "
                    "(0: AlignConfig's 64)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--models", default=os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    ap.add_argument("--out", default=None, help="JSON output path (default bench_<workload>.json)")
    args = ap.parse_args(argv)
    result = {"chamfer": bench_chamfer, "align": bench_align, "d1": bench_d1}[args.workload](args)
    dev = jax.devices()[0]
    result.update(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
                  python=platform.python_version(), host_cpus=os.cpu_count(), n_devices=jax.device_count())
    print(_report(result), flush=True)
    out = Path(args.out or f"bench_{args.workload}.json")
    out.write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
