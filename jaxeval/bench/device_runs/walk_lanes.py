"""A CPU model of the Pallas walk's cost inside the exhaustive engine, for choosing the next device
arms: one protocol object's exhaustive alignment (host draws, ``align.icp_exhaustive_device`` with
``nn_method="walk"``, the XLA walk here) with every launch's per-query chunk scans recorded. A Pallas
program of ``BLOCK_Q`` lanes runs until its slowest lane stops, so the GPU's cost follows the sum over
programs of their largest lane's scans ("program rounds"), not the candidates; the lane use is the
candidates' share of that. Starts go in blocks of ``starts // 8`` (the engine's 64 of 512 at the
paper's size: the same share of a block's converged starts still searched). Printed and written for the plain walk and for certified re-use (its
uncertified points compacted to the front of the launch: ``align._walk_rows``). No timing here.
``vmap``: the positions' objects in one vmapped call, as ``accuracy.score_kernel`` batches them, with a
third arm that walks every lane the engine hands the search (``old``: before session 20, converged
starts and, under vmap, the blocks of an object whose own loop had ended were walked and discarded).

    python3 jaxeval/bench/device_runs/walk_lanes.py OUT.json [POSITIONS [POINTS STARTS [vmap|lists]]]   # 13,34 10000 64

``lists``: the chunk walk against ``nn_walk.Lists`` (sorted lists with scan bounds) in each object's launches:
program trips (``lane_trips``), candidates, and every result bit compared.
"""
from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("JAXEVAL_REF_SAMPLES", "host")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxeval.bench import protocol as P  # noqa: E402
from jaxeval.geometry import align as A  # noqa: E402
from jaxeval.geometry import nn_walk as NW  # noqa: E402
from ref_winners import draw, setting  # noqa: E402  (a sibling script)


def chunk_scans(graph, out, start, skip):
    """A launch's per-query chunk scans [Q] (``record``'s default ``value``)."""
    return out[1]


def record(launches: list, walk_all: bool = False, value=chunk_scans):
    """Wrap ``nn_walk.search`` so that every launch's ``value(graph, out, start, skip)`` [Q] (default: its chunk
    scans) reaches ``launches`` (host side; one launch per object under vmap). ``walk_all``: the skip mask
    dropped (only for the plain walk, whose skips are then the inactive starts alone)."""
    inner = NW.search

    def search(graph, ref, query, start, skip=None, method="auto"):
        skip = None if walk_all else skip
        out = inner(graph, ref, query, start, skip, method)

        def keep(r):
            r = np.asarray(r)
            launches.extend(r.reshape(-1, r.shape[-1]))

        jax.debug.callback(keep, value(graph, out, start, skip))
        return out

    return inner, search


REFILL = (1, 2, 4, 8)  # queries per lane in the refill model


def lane_trips(graph, out, start, skip):
    """A launch's per-lane trips [Q] (``record``'s ``value`` for ``main_lists``): for a ``Graph`` its chunk
    scans x K (the kernel's slot trips), for ``Lists`` its entries scanned + 1 + (1 if it moved): a trip per
    entry and one ending each vertex's scan (walks of two moves or more counted short)."""
    if not isinstance(graph, NW.Lists):
        return out[1] * NW.per_round(graph)
    act = jnp.ones(start.shape, bool) if skip is None else ~skip
    return jnp.where(act, out[1] + 1 + (out[0] != start).astype(jnp.int32), 0)


def program_trips(launches: list, block_q: int) -> dict:
    """Totals over launches of per-lane trips [Q]: the sum over ``block_q``-lane programs of their busiest lane."""
    total = lanes = 0
    for r in launches:
        total += int(np.pad(r, (0, (-len(r)) % block_q)).reshape(-1, block_q).max(1).sum())
        lanes += int(r.sum())
    return {"launches": len(launches), "program_trips": total, "lane_trips": lanes, "lane_use": lanes / max(total * block_q, 1)}


def main_lists(out_path: str, positions: str, points: int, starts: int):
    """Chunk lists against sorted lists with scan bounds (``nn_walk.Lists``) in the real engine's launches: the
    program trips a GPU's time would follow if it is bound by trips, and every result bit compared."""
    items, gt_rank, cfg, drawn = setting(points, starts, 100)
    rows = []
    for pos in P.parse_positions(positions, len(items)):
        src, tgt, r0 = inputs(items, gt_rank, cfg, drawn, pos, starts)
        m_s, m_t = jnp.ones(len(src), bool), jnp.ones(len(tgt), bool)
        it = items[pos]
        outs = {}
        for layout in ("chunks", "lists"):
            graph = jax.tree_util.tree_map(jnp.asarray, NW.build(tgt, np.ones(len(tgt), bool), lists=layout == "lists"))
            launches: list = []
            inner, NW.search = record(launches, value=lane_trips)
            try:
                out = jax.jit(lambda a, b, g: A.icp_exhaustive_device(
                    a, m_s, b, m_t, jnp.asarray(r0), jnp.zeros((starts, 3)), 100, cfg.align.rel_tol, "walk",
                    block=max(1, starts // 8), with_stats=True, graph=g))(jnp.asarray(src), jnp.asarray(tgt), graph)
                jax.block_until_ready(out)
            finally:
                NW.search = inner
            outs[layout] = out
            row = {"object": f"{it.object_id}/{it.probe}/{it.seed}", "position": pos, "points": points,
                   "starts": starts, "layout": layout, "queries": float(out[6]), "candidates": float(out[5]),
                   "start_iterations": int(np.sum(np.asarray(out[3]))), **program_trips(launches, NW.BLOCK_Q)}
            rows.append(row)
            print(json.dumps(row), flush=True)
        rows[-1]["bitwise_equal_to_chunks"] = all(np.array_equal(np.asarray(a), np.asarray(b))
                                                  for a, b in zip(outs["chunks"][:4], outs["lists"][:4]))
        rows[-1]["trips_ratio"] = rows[-2]["program_trips"] / max(rows[-1]["program_trips"], 1)
        print(f"{rows[-1]['object']}: {rows[-1]['trips_ratio']:.2f}x fewer program trips, bitwise equal: "
              f"{rows[-1]['bitwise_equal_to_chunks']}", flush=True)
    with open(out_path, "w") as f:
        json.dump(rows, f, indent=1)


def model(launches: list, block_q: int) -> dict:
    """Totals over launches: queries walked, candidates (scans x K) and program rounds (the sum over
    ``block_q``-lane programs of their largest lane's scans, x ``block_q`` x K). ``refill_R``: the lane use
    if each lane walked R queries one after another (lane l of a program of ``block_q * R`` consecutive
    queries takes l, l + block_q, ...; a program runs until its busiest lane's sum), for R in ``REFILL``."""
    k = NW.K_DEFAULT
    walked = cand = busy = 0
    prog = dict.fromkeys(REFILL, 0)
    for r in launches:
        walked += int(np.count_nonzero(r))
        cand += int(r.sum()) * k
        for rep in REFILL:
            w = block_q * rep
            lanes = np.pad(r, (0, (-len(r)) % w)).reshape(-1, rep, block_q).sum(1)  # [programs, lanes]
            top = lanes.max(1)
            prog[rep] += int(top.sum()) * block_q * k
            if rep == 1:
                busy += int(np.count_nonzero(top))
    return {"launches": len(launches), "queries_walked": walked, "candidates": cand,
            "program_candidates": prog[1], "lane_use": cand / max(prog[1], 1), "programs_with_work": busy,
            **{f"refill_{rep}_lane_use": cand / max(prog[rep], 1) for rep in REFILL}}


def inputs(items, gt_rank, cfg, drawn, pos: int, starts: int):
    """Item ``pos``'s float32 (src, tgt, r0) as the float64 references centre and scale them."""
    rec, gt, scale, _ = draw(items, gt_rank, cfg, pos, drawn)
    _, src, tgt, r0 = P.reference_inputs(rec, gt, scale, starts)
    return np.float32(src), np.float32(tgt), np.float32(r0)


def main_vmap(out_path: str, positions: str, points: int, starts: int):
    items, gt_rank, cfg, drawn = setting(points, starts, 100)
    pos = P.parse_positions(positions, len(items))
    src, tgt, r0 = (np.stack(x) for x in zip(*(inputs(items, gt_rank, cfg, drawn, k, starts) for k in pos)))
    m_s, m_t = jnp.ones(src.shape[1], bool), jnp.ones(tgt.shape[1], bool)
    graph = jax.tree_util.tree_map(jnp.asarray, NW.build_many(list(tgt), [np.ones(tgt.shape[1], bool)] * len(pos)))
    rows, outs = [], {}
    for arm, certify, walk_all in (("old", False, True), ("plain", False, False), ("certify", True, False)):
        launches: list = []
        inner, NW.search = record(launches, walk_all)
        try:
            fn = lambda a, b, g, r: A.icp_exhaustive_device(  # noqa: E731
                a, m_s, b, m_t, r, jnp.zeros((starts, 3)), 100, cfg.align.rel_tol, "walk",
                block=max(1, starts // 8), with_stats=True, certify=certify, graph=g)
            out = jax.jit(jax.vmap(fn))(jnp.asarray(src), jnp.asarray(tgt), graph, jnp.asarray(r0))
            jax.block_until_ready(out)
        finally:
            NW.search = inner
        outs[arm] = out
        row = {"objects": [f"{items[k].object_id}/{items[k].probe}/{items[k].seed}" for k in pos], "positions": pos,
               "points": points, "starts": starts, "arm": arm, "start_iterations": int(np.sum(np.asarray(out[3]))),
               **model(launches, NW.BLOCK_Q)}
        row["bitwise_equal_to_old"] = all(np.array_equal(np.asarray(a), np.asarray(b))
                                          for a, b in zip(outs["old"][:4], out[:4]))
        rows.append(row)
        print(json.dumps(row), flush=True)
    with open(out_path, "w") as f:
        json.dump(rows, f, indent=1)


def main(out_path: str, positions: str = "13,34", points: int = 10_000, starts: int = 64):
    items, gt_rank, cfg, drawn = setting(points, starts, 100)
    rows = []
    for pos in P.parse_positions(positions, len(items)):
        rec, gt, scale, _ = draw(items, gt_rank, cfg, pos, drawn)
        _, src, tgt, r0 = P.reference_inputs(rec, gt, scale, starts)
        src, tgt = jnp.asarray(src, jnp.float32), jnp.asarray(tgt, jnp.float32)
        m_s, m_t = jnp.ones(len(src), bool), jnp.ones(len(tgt), bool)
        graph = jax.tree_util.tree_map(jnp.asarray, NW.build(np.asarray(tgt), np.ones(len(tgt), bool)))
        it = items[pos]
        per = {}
        for certify in (False, True):
            launches: list = []
            inner, NW.search = record(launches)
            try:
                out = jax.jit(lambda a, b, g: A.icp_exhaustive_device(
                    a, m_s, b, m_t, jnp.asarray(r0, jnp.float32), jnp.zeros((starts, 3)), 100, cfg.align.rel_tol,
                    "walk", block=max(1, starts // 8), with_stats=True, certify=certify, graph=g))(src, tgt, graph)
                jax.block_until_ready(out)
            finally:
                NW.search = inner
            per[certify] = out
            row = {"object": f"{it.object_id}/{it.probe}/{it.seed}", "position": pos, "points": points,
                   "starts": starts, "certify": certify, "point_iterations": float(out[4]),
                   "start_iterations": int(np.sum(np.asarray(out[3]))), **model(launches, NW.BLOCK_Q)}
            rows.append(row)
            print(json.dumps(row), flush=True)
        same = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(per[False][:4], per[True][:4]))
        rows[-1]["bitwise_equal_to_plain"] = same
        print(f"{rows[-1]['object']}: certified re-use bitwise equal to the plain walk: {same}", flush=True)
    with open(out_path, "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    if sys.argv[5:6] == ["lists"]:
        main_lists(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif sys.argv[5:6] == ["vmap"]:
        main_vmap(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    else:
        main(sys.argv[1], *sys.argv[2:3], *[int(x) for x in sys.argv[3:5]])
