"""Exact nearest neighbours by walking the target's Delaunay graph, for the exhaustive device engine.

Between two ICP iterations a source point moves little, so its new nearest target point is its old
one or a few steps away. The Delaunay graph of the target cloud answers that search exactly: from
any start vertex, step to the nearest of the current vertex's Delaunay neighbours while one is
strictly nearer; a vertex none of whose neighbours is nearer has the query in its Voronoi cell, i.e.
it is the nearest point (the greedy walk on a Delaunay graph cannot stop at a local minimum). The
second nearest point is a Delaunay neighbour of the nearest, so the walk's last scan also sees it.

Two halves, as MJX splits ``put_model`` from ``step``:

- **Host** (``build``, numpy and qhull through scipy; no JAX): the graph of one target cloud as padded
  chunk lists, ``Graph(first [M] int32, table [C, K] int32, nxt [C] int32)``: vertex v's neighbours are
  the entries of chunk ``first[v]``, then of ``nxt[first[v]]``, ... (``-1`` ends a list; ``M`` pads a
  chunk). ``C`` is a static capacity (``capacity``) so a batch of graphs stacks into one array.
  Degenerate clouds still get a graph on which the walk is exact: duplicated points share their
  twin's list, an exactly coplanar (collinear) cloud gets the Delaunay graph of its 2-D (1-D)
  coordinates in its own plane (line) (a query's nearest point is that of its projection), a nearly
  degenerate one the graph of its joggled points (``_delaunay_edges``), and fewer than 5 distinct
  points the complete graph. Masked-out points are in no list. The vertices are renumbered along a Morton
  curve of the target ("slots", ``SORT``) so one program's lanes read nearby memory; the walks take and
  return input indices. The other layout, ``Lists`` (``LISTS``): each slot's whole list nearest first with
  a bound per entry that ends a scan early, its bounds put on the walked coordinates by ``put``.
- **Device** (``walk``, ``walk_xla``; jittable, static shapes): queries [Q, 3] metres, a start vertex
  per query [Q] int32 and optionally lanes to skip [Q] bool -> (idx [Q] int32, rounds [Q] int32: chunks
  scanned, so ``rounds * K`` candidates, d1 and d2 [Q] float32: squared distances to the nearest and
  second nearest). ``walk`` is a Pallas (Triton) kernel, one program per ``block_q`` queries, each lane
  walking on its own (a program runs until its slowest lane stops); ``walk_xla`` is the same state
  machine as XLA array ops over all queries (CPUs, tests). Both give the same values.
- **Certificates** (``margin``, ``certified``): a query moved by less than half the gap between its
  nearest and second nearest distances keeps its nearest point (triangle inequality), so the engine
  can skip walking it (``align._walk_rows``, ``JAXEVAL_WALK_CERTIFY``).

Exactness, in float32: distances are direct differences ``(qx - px)^2 + ...``; the walk moves only on a
strict decrease, so it terminates, and it stops at a vertex whose float32 distance no Delaunay
neighbour beats. That vertex is the brute force's answer except where float32 cannot order the
candidates (ties and near ties within rounding), as for every float32 search here (README "What is
exact"); the tests check every answer's distance against cKDTree's in float64.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from .nn_pallas import _compiler_params

# neighbours per chunk (mean Delaunay degree of a surface sample: ~14-16), queries per Pallas program and
# its warps; JAXEVAL_WALK="K,BLOCK_Q,WARPS" overrides (device A/B runs). 16, 32, 1: the fastest of session
# 19's sweep on an H100 (PERFORMANCE.md)
K_DEFAULT, BLOCK_Q, WARPS = (int(x) for x in os.environ.get("JAXEVAL_WALK", "16,32,1").split(",")[:3])
FAR = 1e18  # the padding point's coordinates (its squared distance stays finite in float32)


# the graph's vertices renumbered along a Morton curve of the target (``slot_order``), so one program's lanes,
# whose queries are neighbours in space, read neighbouring table rows and coordinates (the sampler's points come
# in random order). Pure layout: the walk visits the same vertices in the same order, its answers are the same
# bit for bit, input indices in and out. JAXEVAL_WALK_SORT=0: input order (sessions 19-24's layout, A/B runs)
SORT = os.environ.get("JAXEVAL_WALK_SORT", "1") != "0"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Graph:
    """A target cloud's Delaunay graph as chunk lists over renumbered vertices ("slots"): first [..., M]
    int32 (the first chunk of each slot), table [..., C, K] int32 (neighbour slots; M pads), nxt [..., C]
    int32 (the next chunk of the same slot, -1: none), order [..., M] int32 (the input index of each slot)
    and rank [..., M] int32 (the slot of each input index; ``order[rank] == arange(M)``). Chunk 0 is empty
    (all padding, no next): masked-out vertices point to it. The walks take and return input indices."""

    first: jax.Array
    table: jax.Array
    nxt: jax.Array
    order: jax.Array
    rank: jax.Array


# the other layout (JAXEVAL_WALK_LISTS=1): each slot's whole neighbour list, nearest neighbour first, with a bound
# per entry that ends a scan early (``Lists``); the walk's answers are the chunk walk's (ties aside).
LISTS = os.environ.get("JAXEVAL_WALK_LISTS", "0") == "1"
LIM_SLACK = 1e-5  # an entry's bound |u - v|^2 / 4 shrunk by this (relative) for float32 rounding (``Lists``)
# the Lists kernel loads each lane's next entry beside the current one's coordinates (``_runner``);
# JAXEVAL_WALK_PREFETCH=0: one entry after the other (the same values, for A/B runs)
PREFETCH = os.environ.get("JAXEVAL_WALK_PREFETCH", "1") != "0"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Lists:
    """A target cloud's Delaunay graph as sorted lists over slots (as ``Graph``'s): slot v's neighbours are
    nbr[off[v]:off[v + 1]] (off [..., M + 1] int32, nbr [..., E] int32, E a static capacity, M pads), nearest
    first, and lim [..., E] float32 holds each entry's |u - v|^2 / 4, rounded down by ``LIM_SLACK`` (+inf pads),
    from the coordinates ``build`` was given as float32; a walk on other coordinates (the same cloud moved,
    e.g. centred) needs its bounds from those: ``put``.

    Why a scan may stop: a query q at squared distance dcur from v cannot be nearer to a neighbour u with
    |u - v| >= 2 |q - v| (triangle inequality: |q - u| >= |u - v| - |q - v| >= |q - v|), so a walk scans
    v's list only while lim < dcur and takes the nearest of those entries; with the slack, every entry it
    leaves out is farther from q than v in float32 too (the float32 differences round relative to the
    difference), so it never leaves out an entry the full scan would have taken. Near the surface, where
    ICP spends its iterations, that is a few entries instead of ~16 (PERFORMANCE.md "Session 25").
    order, rank: as ``Graph``'s."""

    off: jax.Array
    nbr: jax.Array
    lim: jax.Array
    order: jax.Array
    rank: jax.Array


# ----------------------------------------------------------------------------------------------- host


def _delaunay_edges(p: np.ndarray):
    """(ptr, idx) CSR neighbours of distinct points p [U, d] (d = 1, 2, 3) by qhull, or None where qhull
    gives no triangulation with every point as a vertex. Where the default options leave points out
    (nearly degenerate sets: qhull merges them as coplanar), the input is joggled ("QJ", a relative
    ~1e-11 perturbation): the graph of the perturbed points, on which the walk can only err at ties
    within that perturbation, far below float32's resolution."""
    from scipy.spatial import Delaunay, QhullError

    u, d = p.shape
    if u <= d + 1:  # a single simplex or less: every pair is an edge
        return None
    if d == 1:
        order = np.argsort(p[:, 0], kind="stable")
        src = np.concatenate([order[:-1], order[1:]])
        dst = np.concatenate([order[1:], order[:-1]])
        return _csr(u, src, dst)
    for options in (None, "QJ"):  # qhull's defaults, then joggled input (every point a vertex)
        try:
            tri = Delaunay(p, qhull_options=options)
        except (QhullError, ValueError):
            continue
        if not len(tri.coplanar) and len(np.unique(tri.simplices)) == u:
            break
    else:
        return None
    ptr, idx = tri.vertex_neighbor_vertices
    return np.asarray(ptr, np.int64), np.asarray(idx, np.int64)


def _csr(u: int, src: np.ndarray, dst: np.ndarray):
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    ptr = np.zeros(u + 1, np.int64)
    np.add.at(ptr, src + 1, 1)
    return np.cumsum(ptr), dst.astype(np.int64)


def _affine_frame(p: np.ndarray):
    """(rank, coordinates of p [U, 3] in its affine hull [U, rank]): exact coplanar / collinear sets
    (singular values below 1e-12 of the largest) drop to the plane's (line's) principal axes."""
    c = p - p.mean(0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    if s[0] == 0.0:
        return 0, c[:, :0]
    rank = int(np.sum(s > 1e-12 * s[0]))
    return rank, c @ vt[:rank].T


def neighbours(points: np.ndarray, mask: np.ndarray | None = None):
    """Delaunay neighbours of every valid point of ``points`` [M, 3] -> (ptr [M + 1] int64, idx int64)
    CSR over the input indices (masked-out points: empty lists), for any cloud (module docstring)."""
    p = np.asarray(points, np.float64)
    m = p.shape[0]
    valid = np.ones(m, bool) if mask is None else np.asarray(mask, bool).reshape(m)
    vid = np.flatnonzero(valid & np.all(np.isfinite(p), axis=1))
    lists = [np.zeros(0, np.int64)] * m
    if len(vid):
        uniq, first_of, inv = np.unique(p[vid], axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        rep = vid[first_of]  # the input index standing for each distinct point
        rank, coords = _affine_frame(uniq)
        edges = _delaunay_edges(coords) if rank >= 1 else None
        u = len(uniq)
        if edges is None:  # complete graph (few points, or qhull refused)
            if u > 64:
                raise ValueError(f"no Delaunay graph for a cloud of {u} distinct points (qhull refused it)")
            full = np.arange(u)
            per_u = [rep[full[full != a]] for a in range(u)]
        else:
            ptr, idx = edges
            per_u = [rep[idx[ptr[a]:ptr[a + 1]]] for a in range(u)]
        for k, i in enumerate(vid):
            lists[i] = per_u[inv[k]]
    sizes = np.array([len(x) for x in lists], np.int64)
    ptr = np.concatenate([[0], np.cumsum(sizes)])
    idx = np.concatenate(lists) if sizes.sum() else np.zeros(0, np.int64)
    return ptr, idx


def slot_order(points: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """points [M, 3], mask [M] -> order [M] int64: the valid points along a Morton curve of their bounding
    box (10 bits per axis; ties and non-finite points in input order), then the others (host numpy)."""
    p = np.asarray(points, np.float64)
    m = p.shape[0]
    ok = np.ones(m, bool) if mask is None else np.asarray(mask, bool).reshape(m)
    ok = ok & np.all(np.isfinite(p), axis=1)
    if not ok.any():
        return np.arange(m)
    lo, hi = p[ok].min(0), p[ok].max(0)
    ext = max(float(np.max(hi - lo)), 1e-300)
    cell = np.where(ok[:, None], np.clip((np.where(ok[:, None], p, lo) - lo) / ext * 1023.0, 0, 1023), 0)
    cell = cell.astype(np.uint64)
    code = np.zeros(m, np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cell[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    code = np.where(ok, code, np.uint64(1) << np.uint64(40))
    return np.argsort(code, kind="stable")


def chunks_needed(ptr: np.ndarray, k: int = K_DEFAULT) -> int:
    """Chunks a CSR graph takes (``build``'s C before padding), the empty chunk included."""
    return 1 + int(np.sum(-(-np.diff(ptr) // k)))


def capacity(m: int, need: int = 0, k: int = K_DEFAULT) -> int:
    """A static chunk capacity for clouds of ``m`` points: 2 m / (k / 16) rounded up to 1,024 (a mean
    degree of ~32 at k = 16; surface samples have ~16), or the next power-of-two multiple of that
    holding ``need`` chunks."""
    cap = max(1024, -(-(2 * m * 16 // k) // 1024) * 1024)
    while cap < need:
        cap *= 2
    return cap


def build(points: np.ndarray, mask: np.ndarray | None = None, k: int = K_DEFAULT, cap: int | None = None,
          sort: bool | None = None, lists: bool | None = None):
    """The host half: ``points`` [M, 3], ``mask`` [M] -> a numpy ``Graph`` with C = ``cap`` chunks
    (default ``capacity(M, need)``; a ``cap`` too small raises ValueError), its slots along ``slot_order``
    (``sort``; None: ``SORT``) or in input order; with ``lists`` (None: ``LISTS``) a numpy ``Lists``
    instead (``cap``: its entries E, default ``list_capacity``)."""
    ptr, idx = neighbours(points, mask)
    m = len(ptr) - 1
    if LISTS if lists is None else lists:
        need = int(ptr[-1]) + 1
        cap = list_capacity(m, need) if cap is None else int(cap)
        if need > cap:
            raise ValueError(f"the Delaunay lists need {need} entries, capacity {cap}")
        return _lists_from_csr(ptr, idx, points, cap, _order(points, mask, sort))
    need = chunks_needed(ptr, k)
    cap = capacity(m, need, k) if cap is None else int(cap)
    if need > cap:
        raise ValueError(f"the Delaunay graph needs {need} chunks of {k}, capacity {cap}")
    return _from_csr(ptr, idx, m, k, cap, _order(points, mask, sort))


def _order(points, mask, sort):
    return slot_order(points, mask) if (SORT if sort is None else sort) else None


_CACHE: "collections.OrderedDict[bytes, tuple]" = collections.OrderedDict()
CACHE_SIZE = 256  # graphs kept by content (a sweep scores many reconstructions against one ground truth)


def _cached_neighbours(points, mask):
    key = hashlib.sha1(np.ascontiguousarray(points).tobytes() + np.ascontiguousarray(mask).tobytes()
                       + str(points.dtype).encode()).digest()
    hit = _CACHE.get(key)
    if hit is None:
        hit = neighbours(points, mask)
        _CACHE[key] = hit
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return hit


def build_many(clouds, masks, k: int = K_DEFAULT, workers: int | None = None, sort: bool | None = None,
               lists: bool | None = None):
    """``build`` for B clouds [B, M, 3] with one common capacity, stacked into [B, ...] numpy leaves.
    Each distinct cloud is triangulated once (the last ``CACHE_SIZE`` distinct clouds are remembered
    by content), on ``workers`` threads (default: all cores; qhull releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    clouds = np.asarray(clouds)
    masks = np.asarray(masks, bool)
    b, m = clouds.shape[:2]
    keys = [clouds[i].tobytes() + masks[i].tobytes() for i in range(b)]
    first = {}
    for i, key in enumerate(keys):
        first.setdefault(key, i)
    todo = sorted(first.values())
    with ThreadPoolExecutor(max(1, min(len(todo), workers or os.cpu_count() or 1))) as ex:
        done = dict(zip(todo, ex.map(lambda i: _cached_neighbours(clouds[i], masks[i]), todo)))
    csr = [done[first[key]] for key in keys]
    if LISTS if lists is None else lists:
        cap = list_capacity(m, max(int(p[-1]) + 1 for p, _ in csr))
        graphs = [_lists_from_csr(p, i, clouds[j], cap, _order(clouds[j], masks[j], sort)) for j, (p, i) in enumerate(csr)]
        return Lists(*(np.stack([getattr(g, f.name) for g in graphs]) for f in dataclasses.fields(Lists)))
    cap = capacity(m, max(chunks_needed(p, k) for p, _ in csr), k)
    graphs = [_from_csr(p, i, m, k, cap, _order(clouds[j], masks[j], sort)) for j, (p, i) in enumerate(csr)]
    return Graph(*(np.stack([getattr(g, f.name) for g in graphs]) for f in dataclasses.fields(Graph)))


def _renumber(ptr, idx, m, order):
    """CSR neighbours over input indices -> (ptr, idx) over slots (slot s: input vertex ``order[s]``; None:
    the identity), each list in its input vertex's order, and (order, rank) int64."""
    order = np.arange(m) if order is None else np.asarray(order, np.int64)
    rank = np.empty(m, np.int64)
    rank[order] = np.arange(m)
    deg = np.diff(ptr)[order]
    seg = np.repeat(ptr[:-1][order] - np.concatenate([[0], np.cumsum(deg)[:-1]]), deg)  # slot list -> input list
    idx = rank[np.asarray(idx, np.int64)[np.arange(int(deg.sum())) + seg]] if deg.sum() else np.zeros(0, np.int64)
    return np.concatenate([[0], np.cumsum(deg)]), idx, order, rank


def list_capacity(m: int, need: int = 0) -> int:
    """A static entry capacity for ``Lists`` of ``m`` points: 24 m rounded up to 1,024 (a mean degree of 24;
    surface samples have ~16), or the next power-of-two multiple of that holding ``need`` entries."""
    cap = max(1024, -(-(24 * m) // 1024) * 1024)
    while cap < need:
        cap *= 2
    return cap


def _lists_from_csr(ptr, idx, points, cap, order=None) -> Lists:
    """CSR neighbours over input indices -> ``Lists`` over slots: each list sorted by distance to its vertex
    (ties by slot), the bounds from the float32 coordinates the device will see."""
    m = len(ptr) - 1
    ptr, idx, order, rank = _renumber(ptr, idx, m, order)
    p = np.asarray(points, np.float32).astype(np.float64)[order]
    owner = np.repeat(np.arange(m), np.diff(ptr))
    e2 = np.sum((p[idx] - p[owner]) ** 2, axis=1) if len(idx) else np.zeros(0)
    by = np.lexsort((idx, e2, owner))
    idx, e2 = idx[by], e2[by]
    want = e2 / 4.0 * (1.0 - LIM_SLACK)
    lim = want.astype(np.float32)
    lim = np.where(lim.astype(np.float64) > want, np.nextafter(lim, np.float32(0)), lim)  # rounded down
    nbr = np.full(cap, m, np.int32)
    lims = np.full(cap, np.inf, np.float32)
    nbr[:len(idx)], lims[:len(idx)] = idx, lim
    return Lists(off=ptr.astype(np.int32), nbr=nbr, lim=lims, order=order.astype(np.int32), rank=rank.astype(np.int32))


def per_round(graph) -> int:
    """Candidates per counted round of the walk's ``rounds``: the chunk size (``Graph``), 1 (``Lists``: entries)."""
    return 1 if isinstance(graph, Lists) else graph.table.shape[-1]


def _from_csr(ptr, idx, m, k, cap, order=None) -> Graph:
    """CSR neighbours over input indices -> chunk lists over slots (``order`` [M]: the input index of each
    slot; None: the identity). Chunk 0 is the empty chunk, then each slot's chunks in slot order; a slot's
    list keeps its input vertex's neighbour order, so the walk scans the same candidates in the same order."""
    ptr, idx, order, rank = _renumber(ptr, idx, m, order)
    deg = np.diff(ptr)
    nch = -(-deg // k)
    start = 1 + np.concatenate([[0], np.cumsum(nch)[:-1]])
    first = np.where(nch > 0, start, 0).astype(np.int32)
    table = np.full((cap, k), m, np.int32)
    nxt = np.full(cap, -1, np.int32)
    owner = np.repeat(np.arange(m), deg)
    pos = np.arange(len(idx)) - ptr[owner]
    table[start[owner] + pos // k, pos % k] = idx
    for v in np.flatnonzero(nch > 1):  # few vertices have more than one chunk
        c = np.arange(start[v], start[v] + nch[v] - 1)
        nxt[c] = c + 1
    return Graph(first=first, table=table, nxt=nxt, order=order.astype(np.int32), rank=rank.astype(np.int32))


# --------------------------------------------------------------------------------------------- device


def _padded(ref):
    """ref [M, 3] -> [M + 1, 3] float32 with the padding point (index M) far away."""
    r = jax.lax.stop_gradient(ref).astype(jnp.float32)
    return jnp.concatenate([r, jnp.full((1, 3), FAR, jnp.float32)])


def _slots(graph, ref):
    """ref [M, 3] in input order -> [M + 1, 3] float32 in the graph's slot order, the padding point last."""
    return _padded(jnp.take(ref, graph.order, axis=0))


def _xla_dist(r, q):
    """dist(i): i [Q, ...] slots -> squared distances [Q, ...] from each query of q [Q, 3] to r[i] (r [M + 1, 3]
    in slot order), direct differences as in the kernels."""

    def dist(i):
        p = r[i]
        d = q.reshape(q.shape[:1] + (1,) * (p.ndim - 2) + (3,)) - p
        return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]

    return dist


def _kernel_dist(rx_ref, ry_ref, rz_ref):
    """dist(q, i): q three [L] coordinate vectors, i [L] slots -> [L] squared distances to the kernel's slot
    coordinates (refs), direct differences."""

    def dist(q, i):
        dx = q[0] - rx_ref[i]
        dy = q[1] - ry_ref[i]
        dz = q[2] - rz_ref[i]
        return dx * dx + dy * dy + dz * dz

    return dist


@jax.jit
def walk_xla(graph, ref, query, start, skip=None):
    """The walk as XLA array ops (``Lists``: ``_walk_lists_xla``): ref [M, 3], query [Q, 3] metres, start [Q] int32 (any valid vertex),
    skip [Q] bool (optional: lanes that keep ``start`` unwalked) -> (idx [Q] int32, rounds [Q] int32,
    d1 [Q], d2 [Q] float32: the squared distances to ``idx`` and to the nearest of its Delaunay
    neighbours, i.e. the second nearest point; +inf where skipped). Each round scans one chunk of every
    active query; a chunk's nearest entry wins, ties to the first (on slots: ``Graph``)."""
    if isinstance(graph, Lists):
        return _walk_lists_xla(graph, ref, query, start, skip)
    r = _slots(graph, ref)
    q = jax.lax.stop_gradient(query).astype(jnp.float32)
    inf = jnp.float32(jnp.inf)
    dist = _xla_dist(r, q)
    cur = graph.rank[start.astype(jnp.int32)]
    act = jnp.ones(q.shape[0], bool) if skip is None else ~skip
    state = (cur, dist(cur[:, None])[:, 0], graph.first[cur], act, jnp.zeros(q.shape[0], jnp.int32),
             jnp.full(q.shape[0], inf))

    def body(st):
        cur, dcur, c, act, rounds, sec = st
        ids = graph.table[jnp.maximum(c, 0)]  # [Q, K]
        d = dist(ids)
        j = jnp.argmin(d, axis=1)  # ties: the first in the chunk, as the kernel's strict "<"
        dbest = jnp.take_along_axis(d, j[:, None], 1)[:, 0]
        nid = jnp.take_along_axis(ids, j[:, None], 1)[:, 0]
        better = act & (dbest < dcur)
        cur2 = jnp.where(better, nid, cur)
        c2 = jnp.where(better, graph.first[cur2], jnp.where(act, graph.nxt[jnp.maximum(c, 0)], c))
        act2 = act & (better | (c2 >= 0))
        sec2 = jnp.where(better, inf, jnp.where(act, jnp.minimum(sec, dbest), sec))
        return cur2, jnp.where(better, dbest, dcur), c2, act2, rounds + act.astype(jnp.int32), sec2

    cur, dcur, _, _, rounds, sec = jax.lax.while_loop(lambda st: jnp.any(st[3]), body, state)
    return graph.order[cur], rounds, dcur, sec


def put(graph, ref):
    """``graph``'s scan bounds re-derived on the device from ``ref`` [M, 3] metres, the coordinates the walks
    will take (the engine walks the ground truth centred in float32, not ``build``'s points): each entry's
    |u - v|^2 / 4 in float32 from those coordinates, shrunk by ``LIM_SLACK``, every list re-sorted by it
    (ties in ``build``'s order), so the bounds rise along each list and the exactness argument (``Lists``)
    holds for exactly these coordinates. Once per alignment, as MJX's ``put_model``; a ``Graph`` passes through."""
    return _put_lists(graph, ref) if isinstance(graph, Lists) else graph


@jax.jit
def _put_lists(graph: Lists, ref) -> Lists:
    r = _slots(graph, ref)
    m, e = graph.off.shape[-1] - 1, graph.nbr.shape[-1]
    ent = jnp.arange(e, dtype=jnp.int32)
    used = ent < graph.off[m]
    owner = jnp.clip(jnp.searchsorted(graph.off, ent, side="right").astype(jnp.int32) - 1, 0, m)
    d = r[graph.nbr] - r[owner]
    e2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    lim = jnp.where(used, e2 * jnp.float32(0.25 * (1.0 - LIM_SLACK)), jnp.inf)
    _, lim, nbr = jax.lax.sort((jnp.where(used, owner, m + 1), lim, graph.nbr), num_keys=2, is_stable=True)
    return dataclasses.replace(graph, nbr=nbr, lim=lim)


def _walk_lists_xla(graph: Lists, ref, query, start, skip=None):
    """``walk_xla`` on ``Lists``: each round takes every active query's list in pieces of ``K_DEFAULT`` entries
    while some query still has entries with lim < dcur (a prefix: the list is sorted), and moves each query to
    the nearest of those candidates (ties to the first) when strictly nearer. rounds: the candidates scanned
    (entries, not chunks); d2: the nearest candidate of the last vertex (+inf: none), the second nearest point
    or farther (no certificate)."""
    r = _slots(graph, ref)
    q = jax.lax.stop_gradient(query).astype(jnp.float32)
    inf = jnp.float32(jnp.inf)
    dist = _xla_dist(r, q)
    e = graph.nbr.shape[-1]
    cols = jnp.arange(K_DEFAULT, dtype=jnp.int32)

    def candidates(lo, hi, dcur, act, j):  # [Q, K] entry positions of piece j and whether each is a candidate
        pos = lo[:, None] + j + cols
        pc = jnp.minimum(pos, e - 1)
        return pc, act[:, None] & (pos < hi[:, None]) & (graph.lim[pc] < dcur[:, None])

    cur = graph.rank[start.astype(jnp.int32)]
    act = jnp.ones(q.shape[0], bool) if skip is None else ~skip
    state = (cur, dist(cur[:, None])[:, 0], act, jnp.zeros(q.shape[0], jnp.int32), jnp.full(q.shape[0], inf))

    def body(st):
        cur, dcur, act, rounds, sec = st
        lo, hi = graph.off[cur], graph.off[cur + 1]

        def piece(ps):
            j, best, bid, cnt = ps
            pc, scan = candidates(lo, hi, dcur, act, j)
            ids = graph.nbr[pc]
            d = jnp.where(scan, dist(ids), inf)
            k = jnp.argmin(d, axis=1)
            dk = jnp.take_along_axis(d, k[:, None], 1)[:, 0]
            nearer = dk < best  # strictly: ties to the earlier piece
            return (j + K_DEFAULT, jnp.where(nearer, dk, best),
                    jnp.where(nearer, jnp.take_along_axis(ids, k[:, None], 1)[:, 0], bid),
                    cnt + jnp.sum(scan, 1, dtype=jnp.int32))

        def more(ps):
            return jnp.any(candidates(lo, hi, dcur, act, ps[0])[1][:, 0])

        _, best, bid, cnt = jax.lax.while_loop(more, piece, (jnp.int32(0), jnp.full(q.shape[0], inf), cur,
                                                            jnp.zeros(q.shape[0], jnp.int32)))
        better = act & (best < dcur)
        return (jnp.where(better, bid, cur), jnp.where(better, best, dcur), better, rounds + cnt,
                jnp.where(act & ~better, best, sec))

    cur, dcur, _, rounds, sec = jax.lax.while_loop(lambda st: jnp.any(st[2]), body, state)
    return graph.order[cur], rounds, dcur, sec


def _runner(lists: bool, g_refs, rx_ref, ry_ref, rz_ref, k: int, prefetch: bool = True):
    """(dist, run) over a kernel's refs: ``dist(q, i)`` (``_walker``'s) and ``run(q, cur, act)`` -> (cur, dcur,
    rounds, sec) [L] each, every lane walked from slot ``cur`` while ``act`` (1) until it stops (the program
    runs until its slowest lane stops). g_refs: (first, table, nxt) of a ``Graph`` or (off, nbr, lim) of
    ``Lists``."""
    if not lists:
        dist, step = _walker(*g_refs, rx_ref, ry_ref, rz_ref, k=k)

        def run(q, cur, act):
            inf = jnp.full(cur.shape, jnp.inf, jnp.float32)
            state = (cur, dist(q, cur), g_refs[0][cur], act, jnp.zeros(cur.shape, jnp.int32), inf)
            cur, dcur, _, _, rounds, sec = jax.lax.while_loop(lambda st: jnp.max(st[3]) > 0, lambda st: step(q, st),
                                                              state)
            return cur, dcur, rounds, sec

        return dist, run
    off_ref, nbr_ref, lim_ref = g_refs
    dist = _kernel_dist(rx_ref, ry_ref, rz_ref)

    def run(q, cur, act):
        """One entry of every lane per trip (lanes do not wait for each other between vertices): a live lane
        takes its next entry while it is in v's list and lim < dcur, keeping the nearest; at the first entry
        that is not, it moves to that nearest when strictly nearer than v (and scans the new list), else stops."""
        inf = jnp.full(cur.shape, jnp.inf, jnp.float32)
        state = (cur, dist(q, cur), off_ref[cur], off_ref[cur + 1], inf, cur, act, jnp.zeros(cur.shape, jnp.int32), inf)

        def trip(st):
            cur, dcur, pos, end, best, bid, act, rounds, sec = st
            live = act > 0
            u = nbr_ref[pos]
            scan = live & (pos < end) & (lim_ref[pos] < dcur)
            best, bid, move, stop = _took(live, scan, dist(q, u), u, best, bid, dcur)
            return (jnp.where(move, bid, cur), jnp.where(move, best, dcur),
                    jnp.where(move, off_ref[bid], jnp.where(scan, pos + 1, pos)), jnp.where(move, off_ref[bid + 1], end),
                    jnp.where(move, inf, best), bid, jnp.where(stop, 0, act), rounds + jnp.where(scan, 1, 0),
                    jnp.where(stop, best, sec))

        cur, dcur, _, _, _, _, _, rounds, sec = jax.lax.while_loop(lambda st: jnp.max(st[6]) > 0, trip, state)
        return cur, dcur, rounds, sec

    def run_prefetched(q, cur, act):
        """``run``'s walk, each lane's next entry and bound loaded beside the current entry's coordinates (its
        chain one load deep per trip, not two), and the next list's offsets and first entry only on trips where
        some lane moves (a branch for the whole program). The same states trip by trip, so the same values."""
        inf = jnp.full(cur.shape, jnp.inf, jnp.float32)
        pos = off_ref[cur]
        state = (cur, dist(q, cur), pos, off_ref[cur + 1], inf, cur, act, jnp.zeros(cur.shape, jnp.int32), inf,
                 nbr_ref[pos], lim_ref[pos])

        def trip(st):
            cur, dcur, pos, end, best, bid, act, rounds, sec, u, lim = st
            live = act > 0
            scan = live & (pos < end) & (lim < dcur)
            d = dist(q, u)
            nxt = jnp.where(scan, pos + 1, pos)
            u_n, lim_n = nbr_ref[nxt], lim_ref[nxt]
            best, bid, move, stop = _took(live, scan, d, u, best, bid, dcur)

            def moved(_):
                p = jnp.where(move, off_ref[bid], nxt)
                return p, jnp.where(move, off_ref[bid + 1], end), jnp.where(move, nbr_ref[p], u_n), \
                    jnp.where(move, lim_ref[p], lim_n)

            pos2, end2, u2, lim2 = jax.lax.cond(jnp.max(jnp.where(move, 1, 0)) > 0, moved,
                                                lambda _: (nxt, end, u_n, lim_n), None)
            return (jnp.where(move, bid, cur), jnp.where(move, best, dcur), pos2, end2, jnp.where(move, inf, best), bid,
                    jnp.where(stop, 0, act), rounds + jnp.where(scan, 1, 0), jnp.where(stop, best, sec), u2, lim2)

        cur, dcur, _, _, _, _, _, rounds, sec, _, _ = jax.lax.while_loop(lambda st: jnp.max(st[6]) > 0, trip, state)
        return cur, dcur, rounds, sec

    return dist, (run_prefetched if prefetch else run)


def _took(live, scan, d, u, best, bid, dcur):
    """One trip's bookkeeping of a ``Lists`` walk, all [L]: the entry u at distance d kept when scanned and
    strictly nearer than the best so far; a live lane not scanning has ended v's list: it moves to its best
    when strictly nearer than v (dcur), else stops. -> (best, bid, move, stop)."""
    nearer = scan & (d < best)
    best = jnp.where(nearer, d, best)
    bid = jnp.where(nearer, u, bid)
    fin = live & ~scan
    move = fin & (best < dcur)
    return best, bid, move, fin & ~move


def _graph_args(graph):
    """(lists?, the three layout arrays flattened) for a kernel's refs (``_runner``'s g_refs)."""
    if isinstance(graph, Lists):
        return True, (graph.off, graph.nbr, graph.lim)
    return False, (graph.first, graph.table.reshape(-1), graph.nxt)


def _walker(first_ref, tab_ref, nxt_ref, rx_ref, ry_ref, rz_ref, *, k: int):
    """The kernel's walk as two closures over the graph's refs: ``dist(q, i)`` (q: three [L] coordinate
    vectors, i [L] vertices -> [L] squared distances, direct differences) and ``step(q, st)``, one round
    of every lane: a live lane scans its current chunk, its entries loaded one at a time (session 19
    measured [block_q, k] tile loads slower on an H100: PERFORMANCE.md); the chunk's nearest entry wins,
    ties to the first, and moves the lane when strictly nearer, as in ``walk_xla``. st: (cur, dcur,
    chunk, act, rounds, sec) [L] each. (Session 22 timed an unrolled scan, a chunk's coordinates stored
    beside its indices and lanes refilled with further queries on an H100: none faster, all removed.)"""
    dist = _kernel_dist(rx_ref, ry_ref, rz_ref)

    def step(q, st):
        cur, dcur, c, act, rounds, sec = st
        live = act > 0
        cc = jnp.maximum(c, 0)
        inf = jnp.full(cur.shape, jnp.inf, jnp.float32)

        def slot(s, carry):  # one entry of every lane's chunk; a later entry wins only when strictly nearer
            best, bid = carry
            u = tab_ref[cc * k + s]
            d = dist(q, u)
            nearer = d < best
            return jnp.where(nearer, d, best), jnp.where(nearer, u, bid)

        best, bid = jax.lax.fori_loop(0, k, slot, (inf, cur))
        better = live & (best < dcur)
        cur2 = jnp.where(better, bid, cur)
        c2 = jnp.where(better, first_ref[cur2], jnp.where(live, nxt_ref[cc], c))
        act2 = jnp.where(live & (better | (c2 >= 0)), 1, 0)
        sec2 = jnp.where(better, inf, jnp.where(live, jnp.minimum(sec, best), sec))
        return cur2, jnp.where(better, best, dcur), c2, act2, rounds + act, sec2

    return dist, step


def _kernel(qx_ref, qy_ref, qz_ref, s_ref, k_ref, g0_ref, g1_ref, g2_ref, ord_ref, rank_ref, rx_ref, ry_ref,
            rz_ref, idx_ref, rnd_ref, d1_ref, d2_ref, *, k: int, lists: bool, prefetch: bool):
    """One program: block_q queries, each lane walking from s_ref's vertex (an input index, taken to its slot)
    until it stops (k_ref: 1 keeps the start unwalked); the program runs until its slowest lane stops
    (``_walker``); the answers go back to input indices."""
    _, run = _runner(lists, (g0_ref, g1_ref, g2_ref), rx_ref, ry_ref, rz_ref, k, prefetch)
    q = (qx_ref[...], qy_ref[...], qz_ref[...])
    cur, dcur, rounds, sec = run(q, rank_ref[s_ref[...]], 1 - k_ref[...])
    idx_ref[...] = ord_ref[cur]
    rnd_ref[...] = rounds
    d1_ref[...] = dcur
    d2_ref[...] = sec


@functools.partial(jax.jit, static_argnames=("block_q", "num_warps", "interpret", "prefetch"))
def walk(graph, ref, query, start, skip=None, *, block_q: int = BLOCK_Q, num_warps: int = WARPS,
         interpret: bool = False, prefetch: bool | None = None):
    """The walk as one Pallas kernel (``walk_xla``'s arguments and returns, the same values); ``prefetch``
    (``Lists`` only; None: ``PREFETCH``): the next entry loaded beside the current one's coordinates."""
    q = jax.lax.stop_gradient(query).astype(jnp.float32)
    n = q.shape[0]
    pad = (-n) % block_q
    q = jnp.pad(q, ((0, pad), (0, 0)))
    s = jnp.pad(start.astype(jnp.int32), (0, pad))
    kp = jnp.pad(jnp.zeros(n, jnp.int32) if skip is None else skip.astype(jnp.int32), (0, pad))
    r = _slots(graph, ref)
    m1 = r.shape[0]
    lists, g = _graph_args(graph)
    full = lambda size: pl.BlockSpec((size,), lambda i: (0,))  # noqa: E731
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, 1)}
    qspec = pl.BlockSpec((block_q,), lambda i: (i,))
    i32, f32 = (jax.ShapeDtypeStruct((n + pad,), t) for t in (jnp.int32, jnp.float32))
    out = pl.pallas_call(
        functools.partial(_kernel, k=per_round(graph), lists=lists, prefetch=PREFETCH if prefetch is None else prefetch),
        grid=((n + pad) // block_q,),
        in_specs=[qspec] * 5 + [full(x.shape[0]) for x in g] + [full(m1 - 1)] * 2 + [full(m1)] * 3,
        out_specs=(qspec,) * 4,
        out_shape=(i32, i32, f32, f32),
        interpret=interpret,
        name="delaunay_walk",
        **extra,
    )(q[:, 0], q[:, 1], q[:, 2], s, kp, *g, graph.order, graph.rank, r[:, 0], r[:, 1], r[:, 2])
    return tuple(x[:n] for x in out)


# ------------------------------------------------------------------------------- the walk with its sums
# One ICP step's search and correspondence sums in one kernel (the walk engine's JAXEVAL_WALK_SUMS=1): a program
# moves block_q source points of one start by that start's transform, walks each to its nearest target point,
# and sums the step's 14 correspondence terms over its lanes. XLA then sums the programs' rows per start
# ([S, n / block_q, 14] -> [S, 14]): no neighbour coordinates are gathered again outside, and no moved points
# or per-query skip flags are written out (session 24's H200 profile of the XLA sums: 19% of device time in
# one reduction re-reading the gathered [S, n, 3] neighbours per term).
SUMS = 14  # per start: sum sc_i (p_j - c0_j) (9, i-major), sum w (p_j - c0_j) (3), sum w d^2, sum w rounds
XFORM = 16  # a start's row: R (9, row-major), t (3), c0 (3), skip (1: the start is not walked)


def sums_terms(sc, w, p, d2, rounds):
    """The 14 per-point terms (``SUMS``' order): sc [..., 3] (weighted centred source points), w [...],
    p [..., 3] (nearest target points minus c0), d2 [...] (their squared distances), rounds [...] -> a list
    of 14 arrays [...]. Shared by the kernel and ``walk_sums_xla``."""
    return ([sc[i] * p[j] for i in range(3) for j in range(3)] + [w * p[j] for j in range(3)]
            + [w * d2, w * rounds])


def _moved(x, s):
    """R s + t from a start's ``XFORM`` entries x (16 arrays that broadcast against s) and the source
    coordinates s (3 arrays) -> 3 arrays. Shared by the kernel and ``walk_sums_xla``."""
    return tuple(x[3 * i] * s[0] + x[3 * i + 1] * s[1] + x[3 * i + 2] * s[2] + x[9 + i] for i in range(3))


def _sums_kernel(s_ref, xf_ref, sx_ref, sy_ref, sz_ref, cx_ref, cy_ref, cz_ref, w_ref, g0_ref, g1_ref, g2_ref,
                 ord_ref, rank_ref, rx_ref, ry_ref, rz_ref, idx_ref, out_ref, *, k: int, lists: bool, prefetch: bool):
    """One program: block_q points of one start (its ``XFORM`` row in xf_ref), moved, walked from s_ref's
    vertices, their sums' partial row in the first 14 lanes of out_ref. Lanes with weight 0 (masked or
    padding points) and every lane of a skipped start keep their start vertex unwalked."""
    _, run = _runner(lists, (g0_ref, g1_ref, g2_ref), rx_ref, ry_ref, rz_ref, k, prefetch)
    x = [xf_ref[pl.ds(j, 1)] for j in range(XFORM)]  # [1] each, broadcast against the [block_q] lanes
    q = _moved(x, (sx_ref[...], sy_ref[...], sz_ref[...]))
    w = w_ref[...]
    act = jnp.where((x[15] < 0.5) & (w > 0.0), 1, 0).astype(jnp.int32)
    cur, dcur, rounds, _ = run(q, rank_ref[s_ref[...]], act)  # slots (``Graph``) inside, input indices in and out
    idx_ref[...] = ord_ref[cur]
    p = (rx_ref[cur] - x[12], ry_ref[cur] - x[13], rz_ref[cur] - x[14])
    terms = sums_terms((cx_ref[...], cy_ref[...], cz_ref[...]), w, p, dcur, rounds.astype(jnp.float32))
    lane = jax.lax.broadcasted_iota(jnp.int32, cur.shape, 0)
    row = jnp.zeros(cur.shape, jnp.float32)
    for j, term in enumerate(terms):
        row = jnp.where(lane == j, jnp.sum(term), row)
    out_ref[...] = row


def _sums_rows(out, s: int, block_q: int):
    """The programs' rows [S, n] (block_q lanes each, 14 used) -> [S, 14] per-start sums."""
    return jnp.sum(out.reshape(s, -1, block_q)[:, :, :SUMS], 1)


@functools.partial(jax.jit, static_argnames=("block_q", "num_warps", "interpret", "prefetch"))
def walk_sums(graph, ref, src, sc, w, xform, start, *, block_q: int = BLOCK_Q, num_warps: int = WARPS,
              interpret: bool = False, prefetch: bool | None = None):
    """The walk with its sums, one Pallas kernel: ref [M, 3] target metres; src [n, 3] source metres, sc
    [n, 3] its weighted centred points w (src - cs), w [n] its weights (0: masked or padding), n a multiple
    of block_q; xform [S, 16] each start's ``XFORM`` row; start [S, n] int32 each point's start vertex ->
    (idx [S, n] int32 nearest target points of R src + t, sums [S, 14] float32 in ``SUMS``' order)."""
    s_, n = start.shape
    if n % block_q or block_q < SUMS:
        raise ValueError(f"walk_sums: n = {n} must be a multiple of block_q = {block_q} (>= {SUMS})")
    nblk = n // block_q
    r = _slots(graph, ref)
    m1 = r.shape[0]
    lists, g = _graph_args(graph)
    full = lambda size: pl.BlockSpec((size,), lambda i: (0,))  # noqa: E731
    per_start = pl.BlockSpec((None, block_q), lambda i: (i // nblk, i % nblk))
    per_point = pl.BlockSpec((block_q,), lambda i: (i % nblk,))
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, 1)}
    src = jax.lax.stop_gradient(src).astype(jnp.float32)
    sc = jax.lax.stop_gradient(sc).astype(jnp.float32)
    idx, out = pl.pallas_call(
        functools.partial(_sums_kernel, k=per_round(graph), lists=lists,
                          prefetch=PREFETCH if prefetch is None else prefetch),
        grid=(s_ * nblk,),
        in_specs=[per_start, pl.BlockSpec((None, XFORM), lambda i: (i // nblk, 0))] + [per_point] * 7
        + [full(x.shape[0]) for x in g] + [full(m1 - 1)] * 2 + [full(m1)] * 3,
        out_specs=(per_start, per_start),
        out_shape=(jax.ShapeDtypeStruct((s_, n), jnp.int32), jax.ShapeDtypeStruct((s_, n), jnp.float32)),
        interpret=interpret,
        name="delaunay_walk_sums",
        **extra,
    )(start.astype(jnp.int32), jax.lax.stop_gradient(xform).astype(jnp.float32), src[:, 0], src[:, 1], src[:, 2],
      sc[:, 0], sc[:, 1], sc[:, 2], w.astype(jnp.float32), *g, graph.order, graph.rank, r[:, 0], r[:, 1], r[:, 2])
    return idx, _sums_rows(out, s_, block_q)


@functools.partial(jax.jit, static_argnames=("block_q",))
def walk_sums_xla(graph, ref, src, sc, w, xform, start, *, block_q: int = BLOCK_Q):
    """``walk_sums`` as XLA array ops (``walk_xla`` on every start's moved points; CPUs, tests): the same
    arguments and values (its sums are taken in the same blocks of block_q points, then per start)."""
    s_, n = start.shape
    x = [xform[:, j][:, None] for j in range(XFORM)]  # [S, 1] each
    s = [src[None, :, j].astype(jnp.float32) for j in range(3)]
    q = jnp.stack(_moved(x, s), -1)
    skip = (x[15] >= 0.5) | (w[None, :] <= 0.0)
    idx, rounds, d1, _ = walk_xla(graph, ref, q.reshape(-1, 3), start.reshape(-1), skip.reshape(-1))
    idx, rounds, d1 = idx.reshape(s_, n), rounds.reshape(s_, n), d1.reshape(s_, n)  # skipped: the start's d1
    r = _padded(ref)[idx]
    p = tuple(r[..., j] - x[12 + j] for j in range(3))
    cw = tuple(sc[None, :, j].astype(jnp.float32) for j in range(3))
    terms = sums_terms(cw, w[None, :].astype(jnp.float32), p, d1, rounds.astype(jnp.float32))
    rows = jnp.stack([t.reshape(s_, -1, block_q).sum(-1) for t in terms], -1)  # [S, n / block_q, 14]
    return idx, jnp.sum(rows, 1)


def _dispatch(kernel, xla, method: str, *args):
    """``kernel`` on a GPU ("auto"; through Pallas's interpreter on a CPU when asked for by "pallas"),
    ``xla`` elsewhere or for "xla"."""
    if method == "auto":
        method = "pallas" if jax.default_backend() == "gpu" else "xla"
    if method == "pallas":
        return kernel(*args, interpret=jax.default_backend() == "cpu")
    return xla(*args)


def search(graph, ref, query, start, skip=None, method: str = "auto"):
    """``walk`` on a GPU ("auto"), ``walk_xla`` elsewhere (or as ``method`` says: "pallas" | "xla"); ``graph``: a
    ``Graph`` or ``Lists``."""
    return _dispatch(walk, walk_xla, method, graph, ref, query, start, skip)


def search_sums(graph, ref, src, sc, w, xform, start, method: str = "auto"):
    """``walk_sums`` on a GPU ("auto"), ``walk_sums_xla`` elsewhere (or as ``method`` says: "pallas" | "xla")."""
    return _dispatch(walk_sums, walk_sums_xla, method, graph, ref, src, sc, w, xform, start)


# A certificate (``certified``): a query whose nearest point is v at squared distance d1, the second
# nearest at d2, keeps v after any move shorter than (sqrt(d2) - sqrt(d1)) / 2 (triangle inequality);
# the margin is shrunk by CERT_SLACK of sqrt(d2) for the float32 rounding of both distances.
CERT_SLACK = 1e-5


def margin(d1, d2):
    """[Q] squared distances to the nearest and second nearest -> [Q] metres: the move under which the
    nearest point provably stays (<= 0: none)."""
    a, b = jnp.sqrt(jnp.maximum(d1, 0.0)), jnp.sqrt(jnp.maximum(d2, 0.0))
    return jnp.where(jnp.isfinite(b), 0.5 * (b - a) - CERT_SLACK * b, 0.0)


def certified(query, at, keep):
    """query [Q, 3] now, at [Q, 3] where it was last walked, keep [Q] its ``margin`` -> [Q] bool: its
    nearest point is still the one found there."""
    d = jax.lax.stop_gradient(query).astype(jnp.float32) - at
    return jnp.sqrt(jnp.sum(d * d, -1)) < keep
