"""Study of coarse-to-fine pruning schedules against the exhaustive procedure (a GPU job).

    python -m jaxeval.bench schedule --objects 177 --out schedule_study.npz
    python -m jaxeval.bench schedule --simulate schedule_study.npz

Because survivors restart from their own start rotation (``Stage.restart``), every stage's result
for a start does not depend on which other starts survived. So one run of every candidate stage on
*all* 512 starts, plus the exhaustive full-resolution ICP of every start, is enough to evaluate any
schedule offline (``simulate``): the pruned winner is the best exhaustive RMSE among the starts that
reach the last stage. The exhaustive run goes to the converged reference (``--ref-iters`` 200,
``--ref-tol`` 1e-6) and records on the way the state each start has under the last stage's own
settings (100 iterations, rel_tol 1e-5), which is what a pruned schedule returns for that start.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import align as A
from ..geometry.rotations import quat_to_matrix, super_fibonacci
from ..metrics import accuracy
from . import protocol as P
from ..types import to_device

CANDIDATES = {  # name: (n_source, n_target, max_iters)
    "s64x512": (64, 512, 30),
    "s128x1024": (128, 1024, 30),
    "s256x1024": (256, 1024, 30),
    "s256x2048": (256, 2048, 40),
    "s512x2048": (512, 2048, 50),
    "s1024x4096": (1024, 4096, 50),
}


def _centred(rec, gt, scale):
    m = jnp.ones(rec.shape[0], bool)
    c_rec, c_gt = A._masked_mean_point(rec, m), A._masked_mean_point(gt, m)
    return scale * (rec - c_rec), gt - c_gt, m


def exhaustive_trace(src, tgt, mask, n_starts: int, last_iters: int, last_tol: float, ref_iters: int,
                     ref_tol: float, nn_method: str = "pallas"):
    """Every start at full resolution to the converged reference. Returns (rmse_last [S]: the state
    under (last_iters, last_tol), rmse_ref [S], iters_ref [S])."""
    r0 = quat_to_matrix(to_device(super_fibonacci(n_starts), src.dtype))
    t0 = jnp.zeros((n_starts, 3), src.dtype)
    prepared = None
    if nn_method == "pallas":
        from ..geometry.nn_pallas import prepare_ref

        prepared = prepare_ref(tgt, mask)
    moved = A._move(src, r0, t0)
    idx = A._nn_all(moved, tgt, mask, 1024, nn_method, None, prepared)
    st = A._start_state(r0, t0, idx, A._rmse(moved, tgt, idx, mask))
    state = (st, st[4], jnp.zeros(n_starts, bool))

    def body(c):
        st, snap, snap_done = c
        k, _, _, idx, rmse, done, _ = st
        r_new, t_new, moved = A._fit(src, mask, tgt, idx)
        idx_new = A._nn_all(moved, tgt, mask, 1024, nn_method, ~done, prepared)
        rmse_new = A._rmse(moved, tgt, idx_new, mask)
        acc = ~snap_done & (rmse_new <= rmse)
        conv = (rmse - rmse_new) <= last_tol * rmse
        snap = jnp.where(acc, rmse_new, snap)
        snap_done = snap_done | ~acc | conv | (k + 1 >= last_iters)
        return A._accept(st, r_new, t_new, idx_new, rmse_new, ref_tol), snap, snap_done

    st, snap, _ = jax.lax.while_loop(lambda c: (c[0][0] < ref_iters) & ~jnp.all(c[0][5]), body, state)
    return snap, st[4], st[6]


def study_host(rec, gt, scale, n_starts: int, cands: tuple, ref_iters: int, ref_tol: float, last_iters: int,
               last_tol: float, rel_tol: float) -> dict:
    """``study_batch`` for one object on a CPU: k-d tree neighbours in a host loop (only running
    starts queried), the same procedure and outputs (the candidates through ``align.icp``'s host
    loop, i.e. the float64 host engine; the traced reference below keeps the float32 jitted step)."""
    from ..geometry.nn import HostKDTree

    src, tgt, m = _centred(to_device(rec), to_device(gt), to_device(scale))
    r0 = quat_to_matrix(to_device(super_fibonacci(n_starts), src.dtype))
    t0 = jnp.zeros((n_starts, 3), src.dtype)
    tree = HostKDTree(tgt, m)
    n = src.shape[0]
    moved = np.asarray(A._move_jit(src, r0, t0))
    idx = to_device(tree.query(moved.reshape(-1, 3)).reshape(n_starts, n))
    st = A._start_state(r0, t0, idx, A._rmse_jit(to_device(moved), tgt, idx, m))
    snap, snap_done = np.asarray(st[4]).copy(), np.zeros(n_starts, bool)
    for k in range(ref_iters):
        done = np.asarray(st[5])
        if done.all():
            break
        r_new, t_new, mv = A._fit_jit(src, m, tgt, st[3])
        idx_new = np.array(st[3])
        run = np.flatnonzero(~done)
        idx_new[run] = tree.query(np.asarray(mv)[run].reshape(-1, 3)).reshape(len(run), n)
        idx_new = to_device(idx_new)
        rmse_new = A._rmse_jit(mv, tgt, idx_new, m)
        rm, rn = np.asarray(st[4]), np.asarray(rmse_new)
        acc = ~snap_done & (rn <= rm)
        conv = (rm - rn) <= last_tol * rm
        snap = np.where(acc, rn, snap)
        snap_done = snap_done | ~acc | conv | (k + 1 >= last_iters)
        st = A._accept_jit(st, r_new, t_new, idx_new, rmse_new, rel_tol=ref_tol)
    out = dict(exh_last=snap, exh_ref=np.asarray(st[4]), exh_iters=np.asarray(st[6]))
    for name, (ns, nt, it) in cands:
        ps, pm = A._subset(src, m, ns)
        pt, tm = A._subset(tgt, m, nt)
        r, _, rmse, _ = A.icp(ps, pm, pt, tm, r0, t0, it, rel_tol, nn_method="kdtree", loop="host")
        out[f"{name}_rmse"], out[f"{name}_R"] = np.asarray(rmse), np.asarray(r)
    return {k: np.asarray(v)[None] for k, v in out.items()}


@functools.partial(jax.jit, static_argnames=("n_starts", "cands", "ref_iters", "ref_tol", "last_iters",
                                             "last_tol", "rel_tol", "nn_method"))
def study_batch(rec, gt, scale, n_starts: int, cands: tuple, ref_iters: int, ref_tol: float, last_iters: int,
                last_tol: float, rel_tol: float, nn_method: str = "pallas"):
    def one(rec, gt, scale):
        src, tgt, m = _centred(rec, gt, scale)
        out = {}
        snap, ref, its = exhaustive_trace(src, tgt, m, n_starts, last_iters, last_tol, ref_iters, ref_tol, nn_method)
        out.update(exh_last=snap, exh_ref=ref, exh_iters=its)
        r0 = quat_to_matrix(to_device(super_fibonacci(n_starts), src.dtype))
        for name, (ns, nt, it) in cands:
            ps, pm = A._subset(src, m, ns)
            pt, tm = A._subset(tgt, m, nt)
            r, _, rmse, _ = A.icp(ps, pm, pt, tm, r0, jnp.zeros((n_starts, 3), src.dtype), it, rel_tol,
                                  nn_method=nn_method, loop="device")
            out[f"{name}_rmse"], out[f"{name}_R"] = rmse, r
        return out

    return jax.vmap(one)(rec, gt, scale)


def simulate(data: dict, stages: list[tuple[str, int]], dedupe_deg: float = 10.0, tol: float = 1e-3) -> dict:
    """Pruned outcome of a schedule [(candidate name, keep), ...] (the full-resolution last stage
    implied) for every object of a study. Returns per-object relative RMSE gap to the reference and
    the count within ``tol``."""
    n = data["exh_ref"].shape[0]
    gaps = np.zeros(n)
    rad = math.radians(dedupe_deg)
    for o in range(n):
        ids = np.arange(data["exh_ref"].shape[1])
        for name, keep in stages:
            rm, r = data[f"{name}_rmse"][o][ids], data[f"{name}_R"][o][ids].astype(np.float32)
            sel = np.asarray(A.select_candidates(to_device(rm), to_device(r), keep, rad))
            ids = ids[sel]
        best = data["exh_last"][o][ids].min()
        ref = data["exh_ref"][o].min()
        gaps[o] = (best - ref) / ref
    return {"stages": stages, "max_gap": float(gaps.max()), "n_bad": int((gaps > tol).sum()),
            "worst": [int(i) for i in np.argsort(-gaps)[:5]], "gaps": gaps}


def schedule_cost(stages: list[tuple[str, int]], n_starts: int = 512, n_points: int = 10_000,
                  last_iters: int = 100) -> float:
    """Worst-case distance evaluations of a schedule (starts in x source x target x iterations)."""
    cost, s_in = 0.0, n_starts
    for name, keep in stages:
        ns, nt, it = CANDIDATES[name]
        cost += s_in * ns * nt * it
        s_in = min(keep, s_in)
    return cost + s_in * n_points * n_points * last_iters


def best_schedule(data: dict, tol: float = 1e-3):
    """The cheapest of DEFAULT_SCHEDULES (``schedule_cost``) whose pruned winner is within ``tol``
    of the exhaustive reference on every studied object -> (stages, simulate result) or None."""
    ok = []
    for sch in DEFAULT_SCHEDULES:
        if all(f"{n}_rmse" in data for n, _ in sch):
            res = simulate(data, sch, tol=tol)
            if res["n_bad"] == 0:
                ok.append((schedule_cost(sch), sch, res))
    if not ok:
        return None
    _, sch, res = min(ok, key=lambda x: x[0])
    return sch, res


def stages_arg(stages: list[tuple[str, int]], last_iters: int = 100) -> str:
    """The ``--stages`` string of the benchmarks for a schedule (last stage full resolution)."""
    parts = [f"{CANDIDATES[n][0]}:{CANDIDATES[n][1]}:{CANDIDATES[n][2]}:{k}" for n, k in stages]
    return ",".join(parts + [f"0:0:{last_iters}:1"])


DEFAULT_SCHEDULES = [
    [("s64x512", 32), ("s512x2048", 8)],          # the issue-2 schedule
    [("s64x512", 64), ("s512x2048", 8)],
    [("s128x1024", 32), ("s512x2048", 8)],
    [("s128x1024", 64), ("s1024x4096", 8)],
    [("s256x1024", 32), ("s1024x4096", 8)],
    [("s256x1024", 64), ("s1024x4096", 8)],
    [("s256x2048", 32), ("s1024x4096", 8)],
    [("s256x2048", 64), ("s1024x4096", 8)],
    [("s256x2048", 64), ("s1024x4096", 4)],
    [("s256x2048", 64), ("s1024x4096", 16)],
    [("s256x2048", 128), ("s1024x4096", 8)],
    [("s512x2048", 32)],
    [("s512x2048", 16)],
    [("s1024x4096", 16)],
    [("s1024x4096", 8)],
]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench schedule", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=177)
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--starts", type=int, default=512)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--ref-iters", type=int, default=200)
    ap.add_argument("--ref-tol", type=float, default=1e-6)
    ap.add_argument("--models", default=str(P.default_models()))
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--nn-method", default="pallas")
    ap.add_argument("--budget-s", type=float, default=1e9, help="stop after this many seconds")
    ap.add_argument("--only", default="", help="comma-separated object indices of the set to study")
    ap.add_argument("--out", default="schedule_study.npz")
    ap.add_argument("--simulate", default=None, help="only simulate schedules on a saved study")
    ap.add_argument("--best-out", default=None, help="write the cheapest exact schedule's --stages string here")
    args = ap.parse_args(argv)
    if args.simulate:
        data = dict(np.load(args.simulate))
        for sch in DEFAULT_SCHEDULES:
            if all(f"{n}_rmse" in data for n, _ in sch):
                res = simulate(data, sch)
                print(f"{str(sch):60s} max gap {100 * res['max_gap']:+.4f}%  objects > 0.1%: {res['n_bad']}"
                      f"  worst {res['worst'][:3]}")
        return
    cfg = accuracy.D1Config(n_points=args.points)
    items = P.protocol_set(P.load_models(args.models), args.objects)
    all_gt = sorted({it.object_id for it in items})  # seeds as in the whole set (bench d1)
    orig = [int(i) for i in args.only.split(",")] if args.only else list(range(len(items)))
    items = [items[i] for i in orig]
    t0 = time.perf_counter()
    gt_ids = sorted({it.object_id for it in items})
    gsm = P.sample_set([next(it.gt for it in items if it.object_id == g) for g in gt_ids],
                       [all_gt.index(g) for g in gt_ids], cfg)
    where = {g: i for i, g in enumerate(gt_ids)}
    gi = np.array([where[it.object_id] for it in items])
    rsm = P.sample_set([it.rec for it in items], [1000 + k for k in orig], cfg)
    gpts, gsig = gsm[0][gi], gsm[3][gi]
    scale = np.asarray(jax.vmap(A.scale_from_sigmas)(to_device(gsig), to_device(rsm[3])))
    print(f"sampled {len(items)} objects in {time.perf_counter() - t0:.1f} s", flush=True)
    cands = tuple((c, CANDIDATES[c]) for c in args.candidates.split(","))
    last = AlignConfig_last()
    parts, t_start = [], time.perf_counter()
    for b0 in range(0, len(items), args.batch):
        sl = np.arange(b0, min(b0 + args.batch, len(items)))
        pad = np.concatenate([sl, np.full(args.batch - len(sl), sl[0])])
        t1 = time.perf_counter()
        if args.nn_method == "kdtree":  # CPU: one object at a time, host loop
            outs = [study_host(rsm[0][i], gpts[i], scale[i], args.starts, cands, args.ref_iters, args.ref_tol,
                               last[0], last[1], 1e-5) for i in pad]
            out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
        else:
            out = jax.device_get(study_batch(to_device(rsm[0][pad]), to_device(gpts[pad]), to_device(scale[pad]),
                                             args.starts, cands, args.ref_iters, args.ref_tol, last[0], last[1],
                                             1e-5, args.nn_method))
        parts.append({k: np.asarray(v)[: len(sl)] for k, v in out.items()})
        print(f"objects {b0}-{sl[-1]}: {time.perf_counter() - t1:.2f} s; mean ref iters "
              f"{np.asarray(out['exh_iters']).mean():.1f}", flush=True)
        data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        meta = [dict(object_id=items[i].object_id, probe=items[i].probe, seed=items[i].seed) for i in range(len(data["exh_ref"]))]
        np.savez_compressed(args.out, meta=json.dumps(meta),  # rotations only feed the 10-degree dedupe
                            **{k: (v.astype(np.float16) if k.endswith("_R") else v) for k, v in data.items()})
        if time.perf_counter() - t_start > args.budget_s:
            print("budget reached", flush=True)
            break
    for sch in DEFAULT_SCHEDULES:
        if all(f"{n}_rmse" in data for n, _ in sch):
            res = simulate(data, sch)
            print(f"{str(sch):60s} max gap {100 * res['max_gap']:+.4f}%  objects > 0.1%: {res['n_bad']}"
                  f"  cost {schedule_cost(sch):.2e}"
                  f"  worst {[meta[i]['object_id'] + '/' + meta[i]['probe'] for i in res['worst'][:3]]}")
    best = best_schedule(data)
    print("cheapest exact schedule:", None if best is None else (best[0], stages_arg(best[0])))
    if args.best_out and best is not None:
        with open(args.best_out, "w") as f:
            f.write(stages_arg(best[0]))


def AlignConfig_last() -> tuple[int, float]:
    """(max_iters, rel_tol) of the default schedule's last stage."""
    cfg = A.AlignConfig()
    st = cfg.stages[-1]
    return st.max_iters, cfg.rel_tol if st.rel_tol is None else st.rel_tol


if __name__ == "__main__":
    main()
