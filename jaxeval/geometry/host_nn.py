"""Exact nearest neighbours for the host (CPU) ICP loop: a k-d tree, then walks on the Delaunay graph (numba).

Built once per target cloud (``WarmKNN``); every ICP iteration asks for the nearest target point of
every moved source point of the live starts (``WarmKNN.step``). Each (start, point) keeps, from its
last search, the query position ``qref``, its ``k`` nearest target points (the *list*) and the
radius ``R``: every target point not listed is at least ``R`` from ``qref`` (the bound the
search proved: the nearest pruned box, rejected or evicted point, or the gap to the region where its
climb stopped; at least the k-th nearest distance). Exact by construction:

- **Certified re-use.** After the point moves to ``q`` (by ``delta = |q - qref|``), the best listed
  point b is the nearest neighbour of q when ``|q - b| + delta < R``: every unlisted point x has
  ``|q - x| >= R - delta > |q - b|`` (triangle inequality; a relative 1e-12 pad covers float64
  rounding). No search.
- **Seeded search.** Otherwise a k-nearest search in the k-d tree, seeded with the listed points
  at their distances from q (they bound the k-th distance from above, so the descent prunes every
  node farther than that), refreshes the list, ``R`` and ``qref``.
- **Float64, one tie rule.** Distances are evaluated in float64 (float64 queries, the float32 target
  coordinates widened) by one formula in both paths, nodes are pruned only when their box is strictly farther than the current
  k-th distance (monotone rounding: a box is never farther than a point inside it), and exact ties
  go to the lowest target index; so the answer is the same function of (q, target) whichever path
  gave it and whatever the seed: the exact nearest valid target point.

- **Delaunay walk** (the default since session 18; ``walk=False`` or ``JAXEVAL_HOST_WALK=0`` keeps the
  two paths above for every step). The target's Delaunay graph (qhull through scipy, built once per
  target in about 0.4 s for 10,000 points; ~15 neighbours per point on YCB samples) replaces both
  paths after a start's first search: from the point's last nearest target point, step to the
  neighbour that is nearest to q in (d2, index) order while one is nearer. The Voronoi cell of a
  point is the intersection of the half-spaces bounded by the bisectors with its Delaunay
  neighbours, so a vertex none of whose neighbours is nearer has q in its cell: it is q's nearest
  point, wherever the walk started (tested from random starts). Same float64 formula and tie rule
  as the tree, so the same answers (the CPU engine's RMSEs bit for bit, tested). Clouds qhull cannot
  triangulate with every point a vertex (fewer than 5, coplanar, duplicated points) keep the tree.
  Limit: qhull's predicates are floating point; where points are cospherical within rounding a
  Delaunay edge can be missing, and the walk can then stop at a point whose distance exceeds the
  true nearest one's by rounding only (a tie in effect). On the bowl and the mug at 512 x 10,000 a
  walk scans 1.15-1.20 neighbourhoods (~20 distances) on average, where a tree search visits ~20
  nodes and a quarter of the queries (those far from the surface) needed one.

The first iteration (no list yet) runs the same search unseeded. Each start's points are searched
in a spatially coherent order (``query_order``: the source cloud's own k-d leaf order, kept under
any rigid motion; the per-point state is stored in that order), so consecutive searches walk the
same nodes and leaves (cache hits); a leaf none of whose points beats the current k-th distance is
left after its one distance loop. Neither changes any answer. The kernels are compiled by numba
(``parallel=True`` over chunks of points handed out dynamically, ``cache=True``) on first use;
without numba installed ``AVAILABLE`` is False and ``align.icp_exhaustive_host`` falls back to
pykdtree.

Shapes: target [M, 3] metres (float32) with mask [M]; moved [L, N, 3] float64 for the live starts
``rows`` [L] (indices into the state's S starts); state arrays [S, N, k] int32, [S, N, 3] float64,
[S, N] float64 (per slot: slot e holds source point ``order[e]``); results [L, N] int32 indices
into the padded target, in source order.
"""
from __future__ import annotations

import math
import os

import numpy as np

try:  # host-side compiled kernels; optional (the pykdtree path needs none)
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    AVAILABLE = False

K_LIST = 6  # target points listed per (start, point)
LEAF = 32  # points per k-d tree leaf (16: 35% more nodes visited, ~8% slower on the bowl)
CHUNK = 512  # queries per parallel work item
STACK = 128  # k-d tree traversal stack (depth of a median tree of 2^31 points: 31)
PAD = 1e-12  # relative float64 safety margin of the certificate


def _box_d2_py(box, node, qx, qy, qz):
    """Squared distance from q to node's bounding box [6] (0 inside)."""
    gx = max(box[node, 0] - qx, qx - box[node, 3], 0.0)
    gy = max(box[node, 1] - qy, qy - box[node, 4], 0.0)
    gz = max(box[node, 2] - qz, qz - box[node, 5], 0.0)
    return gx * gx + gy * gy + gz * gz


def _pt_d2_py(pxs, p, qx, qy, qz):
    """Squared distance from q to the point in column p of the SoA rows pxs [3, V] (the kernel's one
    float64 formula)."""
    ex = qx - pxs[0, p]
    ey = qy - pxs[1, p]
    ez = qz - pxs[2, p]
    return ex * ex + ey * ey + ez * ez


def _heap_insert_py(hd, hi, b, d, j):
    """Insert (d2, id) into the pair list hd/hi sorted lexicographically on (d2, id), shifting the
    entries before slot ``b`` up by one until the order holds (slot b is free or is evicted)."""
    while b > 0 and (hd[b - 1] > d or (hd[b - 1] == d and hi[b - 1] > j)):
        hd[b] = hd[b - 1]
        hi[b] = hi[b - 1]
        b -= 1
    hd[b] = d
    hi[b] = j


if AVAILABLE:  # inlined into the kernel, which numba compiles on first use
    _box_d2 = numba.njit(inline="always", cache=True)(_box_d2_py)
    _heap_insert = numba.njit(inline="always", cache=True)(_heap_insert_py)
    _pt_d2 = numba.njit(inline="always", cache=True)(_pt_d2_py)
else:  # pragma: no cover
    _box_d2, _heap_insert, _pt_d2 = _box_d2_py, _heap_insert_py, _pt_d2_py


def build_tree(pts: np.ndarray, leaf: int = LEAF):
    """Median-split k-d tree of pts [V, 3] float64 (split on the widest axis of the node's tight
    box, at the first coordinate of the upper half). Returns (box [T, 6] f64 tight lo/hi, region
    [T, 6] f64 the node's cell lo/hi from the splits (+-inf at the root), left [T] i32 (-1: leaf),
    right [T] i32, parent [T] i32, axis [T] i32, split [T] f64, start [T] i32, end [T] i32,
    perm [V] i64: the points in leaf order are pts[perm]). Every point of a node's subtree lies in
    its region; a node's left points have coordinate <= split on its axis, its right points >=."""
    v = len(pts)
    perm = np.arange(v)
    box, region, left, right, parent, axis, split, st, en = [], [], [], [], [], [], [], [], []

    def rec(a, b, reg, par):
        k = len(st)
        sub = pts[perm[a:b]]
        lo, hi = sub.min(0), sub.max(0)
        box.append(np.concatenate([lo, hi]))
        region.append(reg.copy())
        left.append(-1)
        right.append(-1)
        parent.append(par)
        axis.append(0)
        split.append(0.0)
        st.append(a)
        en.append(b)
        if b - a > leaf:
            ax = int(np.argmax(hi - lo))
            perm[a:b] = perm[a:b][np.argsort(sub[:, ax], kind="stable")]
            mid = (a + b) // 2
            sp = float(pts[perm[mid], ax])
            axis[k], split[k] = ax, sp
            rl, rr = reg.copy(), reg.copy()
            rl[3 + ax], rr[ax] = sp, sp
            left[k] = rec(a, mid, rl, k)
            right[k] = rec(mid, b, rr, k)
        return k

    rec(0, v, np.array([-np.inf] * 3 + [np.inf] * 3), -1)
    f64 = lambda x: np.asarray(x, np.float64).reshape(-1, 6)
    i32 = lambda x: np.asarray(x, np.int32)
    return (f64(box), f64(region), i32(left), i32(right), i32(parent), i32(axis), np.asarray(split, np.float64),
            i32(st), i32(en), perm)


def _step_py(moved, rows, src_valid, order, cache, qref, radius, seeded, tgt, box, region, left, right, parent,
             axis, split, tstart, tend, px, pid, pxs, maxleaf, out):
    """The kernel (compiled by numba; module docstring). moved [L, N, 3] f64; rows [L] i64; src_valid
    [N] bool; cache [S, N, k] i32, qref [S, N, 3] f64, radius [S, N] f64 (read and refreshed in
    place); seeded: use the lists (False: first search); tgt [M, 3] f64 padded target; the tree
    (``build_tree`` over the valid points, px = their coordinates in leaf order, pid = their target
    indices) -> out [L, N] i32. Returns (searched, nodes visited).

    A search starts at the leaf whose region holds q and climbs; it stops below the root once the
    ball of the current k-th distance lies strictly inside the node's region (every point outside
    the region is on or beyond its boundary, so farther than the k-th distance), after searching
    each sibling subtree on the way top-down."""
    n_l, n = moved.shape[0], moved.shape[1]
    k = cache.shape[2]
    nq = n_l * n
    n_chunks = (nq + CHUNK - 1) // CHUNK
    cnt_s = np.zeros(n_chunks, np.int64)
    cnt_v = np.zeros(n_chunks, np.int64)
    for c in numba.prange(n_chunks):
        hd = np.empty(k, np.float64)  # the k best (d2, id), sorted
        hi = np.empty(k, np.int32)
        dlist = np.empty(k, np.float64)  # the listed points' d2 at q
        dbuf = np.empty(maxleaf, np.float64)  # one leaf's d2
        stack = np.empty(STACK, np.int32)
        sdist = np.empty(STACK, np.float64)
        n_s = 0
        n_v = 0
        for f in range(c * CHUNK, min(nq, (c + 1) * CHUNK)):
            ll = f // n
            e = f - ll * n  # the state's slot; the source point is order[e]
            i = order[e]
            s = rows[ll]
            if not src_valid[i]:
                out[ll, i] = 0
                continue
            qx = np.float64(moved[ll, i, 0])
            qy = np.float64(moved[ll, i, 1])
            qz = np.float64(moved[ll, i, 2])
            # 1. the list of the last search: its best point (lowest (d2, id)) is certified when
            # best + delta < radius (module docstring); the heap is sorted only if a search follows
            has = seeded and radius[s, e] >= 0.0  # radius < 0: no list yet
            if has:
                bd = np.inf
                bj = 2147483647
                for a in range(k):
                    j = cache[s, e, a]
                    ex = qx - tgt[j, 0]
                    ey = qy - tgt[j, 1]
                    ez = qz - tgt[j, 2]
                    d = ex * ex + ey * ey + ez * ez
                    dlist[a] = d
                    if d < bd or (d == bd and j < bj):
                        bd = d
                        bj = j
                ex = qx - qref[s, e, 0]
                ey = qy - qref[s, e, 1]
                ez = qz - qref[s, e, 2]
                delta = math.sqrt(ex * ex + ey * ey + ez * ez)
                if (math.sqrt(bd) + delta) * (1.0 + PAD) + 1e-300 < radius[s, e]:
                    out[ll, i] = bj
                    continue
            # 2. the k (d2, id) heap for the search, from the list or empty
            m = 0
            if has:
                for a in range(k):
                    _heap_insert(hd, hi, m, dlist[a], cache[s, e, a])
                    m += 1
            else:
                for a in range(k):
                    hd[a] = np.inf
                    hi[a] = 2147483647
                m = k
            # seeded k-nearest search, bottom-up: from the leaf whose region holds q, climb while the
            # ball of the current k-th distance is not strictly inside the node's region, searching
            # each sibling subtree top-down (nodes whose box is farther than the k-th distance pruned)
            n_s += 1
            node = 0
            while left[node] >= 0:
                ax = axis[node]
                qa = qx if ax == 0 else (qy if ax == 1 else qz)
                node = left[node] if qa <= split[node] else right[node]
            cur = node
            top = 1
            stack[0] = node
            sdist[0] = 0.0
            beyond = np.inf  # a lower bound on the d2 of every unlisted point (pruned, rejected, evicted)
            while True:
                while top > 0:
                    top -= 1
                    node = stack[top]
                    if sdist[top] > hd[k - 1]:
                        beyond = min(beyond, sdist[top])
                        continue
                    n_v += 1
                    lc = left[node]
                    if lc < 0:
                        p0 = tstart[node]
                        p1 = tend[node]
                        # the leaf's d2 first, four points a step (four independent exact min chains)
                        m0 = np.inf
                        m1 = np.inf
                        m2 = np.inf
                        m3 = np.inf
                        p = p0
                        while p + 3 < p1:
                            d = _pt_d2(pxs, p, qx, qy, qz)
                            dbuf[p - p0] = d
                            m0 = min(m0, d)
                            d = _pt_d2(pxs, p + 1, qx, qy, qz)
                            dbuf[p + 1 - p0] = d
                            m1 = min(m1, d)
                            d = _pt_d2(pxs, p + 2, qx, qy, qz)
                            dbuf[p + 2 - p0] = d
                            m2 = min(m2, d)
                            d = _pt_d2(pxs, p + 3, qx, qy, qz)
                            dbuf[p + 3 - p0] = d
                            m3 = min(m3, d)
                            p += 4
                        while p < p1:
                            d = _pt_d2(pxs, p, qx, qy, qz)
                            dbuf[p - p0] = d
                            m0 = min(m0, d)
                            p += 1
                        dmin = min(min(m0, m1), min(m2, m3))
                        if dmin > hd[k - 1]:  # every point of the leaf rejected (the usual case)
                            beyond = min(beyond, dmin)
                            continue
                        for p in range(p0, p1):
                            d = dbuf[p - p0]
                            j = pid[p]
                            if d > hd[k - 1] or (d == hd[k - 1] and j >= hi[k - 1]):
                                beyond = min(beyond, d)
                                continue
                            dup = False
                            for a in range(k):
                                if hi[a] == j:
                                    dup = True
                                    break
                            if dup:
                                continue
                            beyond = min(beyond, hd[k - 1])  # the evicted k-th (inf: an empty slot)
                            _heap_insert(hd, hi, k - 1, d, j)
                    else:
                        rc = right[node]
                        dl = _box_d2(box, lc, qx, qy, qz)
                        dr = _box_d2(box, rc, qx, qy, qz)
                        lim = hd[k - 1]
                        # push the farther child first so that the nearer one is popped first
                        if dl <= dr:
                            far, dfar, near, dnear = rc, dr, lc, dl
                        else:
                            far, dfar, near, dnear = lc, dl, rc, dr
                        if dfar <= lim:
                            stack[top] = far
                            sdist[top] = dfar
                            top += 1
                        else:
                            beyond = min(beyond, dfar)
                        if dnear <= lim:
                            stack[top] = near
                            sdist[top] = dnear
                            top += 1
                        else:
                            beyond = min(beyond, dnear)
                if cur == 0:
                    break
                lim = hd[k - 1]
                gap = min(qx - region[cur, 0], region[cur, 3] - qx, qy - region[cur, 1], region[cur, 4] - qy,
                          qz - region[cur, 2], region[cur, 5] - qz)
                if gap > 0.0 and gap * gap > lim:  # every point outside the region is farther
                    beyond = min(beyond, gap * gap)
                    break
                par = parent[cur]
                sib = right[par] if left[par] == cur else left[par]
                dsib = _box_d2(box, sib, qx, qy, qz)
                if dsib <= lim:
                    stack[0] = sib
                    sdist[0] = dsib
                    top = 1
                else:
                    beyond = min(beyond, dsib)
                cur = par
            for a in range(k):
                cache[s, e, a] = hi[a]
            qref[s, e, 0] = qx
            qref[s, e, 1] = qy
            qref[s, e, 2] = qz
            # every unlisted point is at least sqrt(beyond) >= the k-th distance from q (inf: none)
            radius[s, e] = math.sqrt(beyond)
            out[ll, i] = hi[0]
        cnt_s[c] = n_s
        cnt_v[c] = n_v
    return cnt_s.sum(), cnt_v.sum()


def _descend_py(nb_ptr, nb_idx, pxs, pid, v, qx, qy, qz):
    """From vertex v, steepest descent in (d2, target index) over the Delaunay neighbours until none is
    closer: then q lies in the vertex's Voronoi cell, so it is q's nearest point. -> (its target
    index, neighbourhood scans, distances evaluated)."""
    bd = _pt_d2(pxs, v, qx, qy, qz)
    bj = pid[v]
    scans = 0
    evals = 0
    while True:
        a0 = nb_ptr[v]
        a1 = nb_ptr[v + 1]
        scans += 1
        evals += a1 - a0
        best = -1
        for a in range(a0, a1):
            w = nb_idx[a]
            d = _pt_d2(pxs, w, qx, qy, qz)
            if d < bd or (d == bd and pid[w] < bj):
                bd = d
                bj = pid[w]
                best = w
        if best < 0:
            return bj, scans, evals
        v = best


_descend = numba.njit(cache=True, nogil=True)(_descend_py) if AVAILABLE else _descend_py


def _walk_py(moved, rows, src_valid, order, cache, nb_ptr, nb_idx, leaf_of, pxs, pid, out):
    """The seeded steps with the Delaunay graph (compiled by numba; module docstring, "Delaunay walk").
    moved [L, N, 3] f64, rows [L] i64, src_valid [N], order [N]; cache [S, N, k] i32 (slot 0: the
    last nearest target index, refreshed in place); nb_ptr [V + 1] / nb_idx: each vertex's Delaunay
    neighbours, vertices numbered in the tree's leaf order (pxs [3, V] their coordinates, pid [V] their
    target indices, leaf_of [M] the inverse) -> out [L, N] i32. Returns (neighbourhood scans, distances
    evaluated)."""
    n_l, n = moved.shape[0], moved.shape[1]
    nq = n_l * n
    n_chunks = (nq + CHUNK - 1) // CHUNK
    cnt_s = np.zeros(n_chunks, np.int64)
    cnt_e = np.zeros(n_chunks, np.int64)
    for c in numba.prange(n_chunks):
        n_s = 0
        n_e = 0
        for f in range(c * CHUNK, min(nq, (c + 1) * CHUNK)):
            ll = f // n
            e = f - ll * n
            i = order[e]
            s = rows[ll]
            if not src_valid[i]:
                out[ll, i] = 0
                continue
            qx = np.float64(moved[ll, i, 0])
            qy = np.float64(moved[ll, i, 1])
            qz = np.float64(moved[ll, i, 2])
            bj, scans, evals = _descend(nb_ptr, nb_idx, pxs, pid, leaf_of[cache[s, e, 0]], qx, qy, qz)
            n_s += scans
            n_e += evals
            cache[s, e, 0] = bj
            out[ll, i] = bj
        cnt_s[c] = n_s
        cnt_e[c] = n_e
    return cnt_s.sum(), cnt_e.sum()


def delaunay_neighbours(pts: np.ndarray):
    """(nb_ptr [V + 1] i64, nb_idx i32): the Delaunay neighbours of each of pts [V, 3] (qhull through
    scipy), or None where qhull gives no triangulation with every point as a vertex (fewer than 5
    points, all coplanar, or duplicates: the walk needs every point reachable; the k-d tree serves
    those clouds alone)."""
    from scipy.spatial import Delaunay, QhullError

    if len(pts) < 5:
        return None
    try:
        tri = Delaunay(pts)
    except (QhullError, ValueError):
        return None
    if len(tri.coplanar) or len(np.unique(tri.simplices)) != len(pts):
        return None
    ptr, idx = tri.vertex_neighbor_vertices
    return np.ascontiguousarray(ptr, np.int64), np.ascontiguousarray(idx, np.int32)


def _cross_py(sc, w, wsum, tgt, idx, rows, h, ct):
    """Kabsch sums of the live starts (compiled by numba, parallel over starts; float64): sc [N, 3]
    f64 weighted-centred source (w (src - cs)), w [N] f64 weights, wsum their sum (>= 1e-12), tgt
    [M, 3] f64, idx [S, N] i32 correspondences, rows [L] i64 -> ct [L, 3] the weighted target
    centroid and h [L, 3, 3] = sum_i sc_i (tgt[idx_i] - ct)^T (``align.kabsch``'s h)."""
    n = sc.shape[0]
    for ll in numba.prange(rows.shape[0]):
        s = rows[ll]
        c0 = 0.0
        c1 = 0.0
        c2 = 0.0
        for i in range(n):
            j = idx[s, i]
            c0 += w[i] * tgt[j, 0]
            c1 += w[i] * tgt[j, 1]
            c2 += w[i] * tgt[j, 2]
        c0 /= wsum
        c1 /= wsum
        c2 /= wsum
        ct[ll, 0] = c0
        ct[ll, 1] = c1
        ct[ll, 2] = c2
        a00 = a01 = a02 = a10 = a11 = a12 = a20 = a21 = a22 = 0.0
        for i in range(n):
            j = idx[s, i]
            y0 = tgt[j, 0] - c0
            y1 = tgt[j, 1] - c1
            y2 = tgt[j, 2] - c2
            x0 = sc[i, 0]
            x1 = sc[i, 1]
            x2 = sc[i, 2]
            a00 += x0 * y0
            a01 += x0 * y1
            a02 += x0 * y2
            a10 += x1 * y0
            a11 += x1 * y1
            a12 += x1 * y2
            a20 += x2 * y0
            a21 += x2 * y1
            a22 += x2 * y2
        h[ll, 0, 0] = a00
        h[ll, 0, 1] = a01
        h[ll, 0, 2] = a02
        h[ll, 1, 0] = a10
        h[ll, 1, 1] = a11
        h[ll, 1, 2] = a12
        h[ll, 2, 0] = a20
        h[ll, 2, 1] = a21
        h[ll, 2, 2] = a22


def _move_py(src, r, t, out):
    """out [L, N, 3] f64 = r [L, 3, 3] f64 @ src [N, 3] (f32 or f64, widened) + t [L, 3] f64
    (compiled by numba, parallel over starts)."""
    n = src.shape[0]
    for ll in numba.prange(r.shape[0]):
        r00, r01, r02 = np.float64(r[ll, 0, 0]), np.float64(r[ll, 0, 1]), np.float64(r[ll, 0, 2])
        r10, r11, r12 = np.float64(r[ll, 1, 0]), np.float64(r[ll, 1, 1]), np.float64(r[ll, 1, 2])
        r20, r21, r22 = np.float64(r[ll, 2, 0]), np.float64(r[ll, 2, 1]), np.float64(r[ll, 2, 2])
        t0, t1, t2 = np.float64(t[ll, 0]), np.float64(t[ll, 1]), np.float64(t[ll, 2])
        for i in range(n):
            x0 = np.float64(src[i, 0])
            x1 = np.float64(src[i, 1])
            x2 = np.float64(src[i, 2])
            out[ll, i, 0] = r00 * x0 + r01 * x1 + r02 * x2 + t0
            out[ll, i, 1] = r10 * x0 + r11 * x1 + r12 * x2 + t1
            out[ll, i, 2] = r20 * x0 + r21 * x1 + r22 * x2 + t2


def _rmse_py(moved, tgt, idx, w, wsum, out):
    """out [L] f64 = sqrt(sum_i w_i |moved[l, i] - tgt[idx[l, i]]|^2 / wsum) (``align._rmse``, float64;
    compiled by numba, parallel over starts); moved [L, N, 3] f64, idx [L, N] i32."""
    n = moved.shape[1]
    for ll in numba.prange(moved.shape[0]):
        acc = 0.0
        for i in range(n):
            j = idx[ll, i]
            ex = np.float64(moved[ll, i, 0]) - tgt[j, 0]
            ey = np.float64(moved[ll, i, 1]) - tgt[j, 1]
            ez = np.float64(moved[ll, i, 2]) - tgt[j, 2]
            acc += w[i] * (ex * ex + ey * ey + ez * ez)
        out[ll] = math.sqrt(acc / wsum)


_ICP = None


def _icp_kernels():
    global _ICP
    if _ICP is None:
        jit = numba.njit(parallel=True, cache=True, nogil=True)
        _ICP = (jit(_cross_py), jit(_move_py), jit(_rmse_py))
    return _ICP


class HostICP:
    """The arithmetic of one ICP step on the host for the live starts (numba, float64 sums):
    ``fit(idx, rows) -> (r [L, 3, 3], t [L, 3])`` (``align.kabsch`` of every live start from its
    correspondences: float64 centroids and cross-covariance, batched float64 SVD, reflection fixed),
    ``move(r, t) -> [L, N, 3]`` and ``rmse(moved, idx) -> [L]`` (``align._rmse``), all float64 (the
    float64 scipy reference's arithmetic).
    src [N, 3] f32 or f64 metres with mask [N]; tgt [M, 3] (its float64 copy from ``WarmKNN.tgt``)."""

    def __init__(self, src, src_mask, tgt64):
        src = np.asarray(src)  # float64 clouds kept (``align._centred64``), anything else as float32
        self.src = np.ascontiguousarray(src, np.float64 if src.dtype == np.float64 else np.float32)
        self.w = np.asarray(src_mask, bool).astype(np.float64)
        self.wsum = max(float(self.w.sum()), 1e-12)
        s64 = self.src.astype(np.float64)
        self.cs = (s64 * self.w[:, None]).sum(0) / self.wsum
        self.sc = np.ascontiguousarray((s64 - self.cs) * self.w[:, None])
        self.tgt = tgt64
        self.rmse_wsum = max(float(self.w.sum()), 1.0)
        self._buf = None  # move(reuse=True)'s buffer

    def fit(self, idx, rows):
        """-> (r [L, 3, 3], t [L, 3]) float64."""
        cross, _, _ = _icp_kernels()
        n_l = len(rows)
        h = np.empty((n_l, 3, 3))
        ct = np.empty((n_l, 3))
        cross(self.sc, self.w, self.wsum, self.tgt, idx, np.asarray(rows, np.int64), h, ct)
        u, _, vt = np.linalg.svd(h)
        v = np.swapaxes(vt, 1, 2)
        d = np.sign(np.linalg.det(v @ np.swapaxes(u, 1, 2)))
        d[d == 0] = 1.0
        r = (v * np.stack([np.ones_like(d), np.ones_like(d), d], 1)[:, None, :]) @ np.swapaxes(u, 1, 2)
        t = ct - r @ self.cs
        return r, t

    def move(self, r, t, reuse: bool = False):
        """r [L, 3, 3], t [L, 3] -> [L, N, 3] float64. ``reuse``: write into one buffer kept between
        calls (no fresh pages per iteration; the result is valid until the next reusing call)."""
        _, move, _ = _icp_kernels()
        n_l, n = len(r), self.src.shape[0]
        if reuse:
            if self._buf is None or len(self._buf) < n_l:
                self._buf = np.empty((n_l, n, 3), np.float64)
            out = self._buf[:n_l]
        else:
            out = np.empty((n_l, n, 3), np.float64)
        move(self.src, np.ascontiguousarray(r, np.float64), np.ascontiguousarray(t, np.float64), out)
        return out

    def rmse(self, moved, idx):
        _, _, rmse = _icp_kernels()
        out = np.empty(len(moved))
        rmse(moved, self.tgt, np.ascontiguousarray(idx, np.int32), self.w, self.rmse_wsum, out)
        return out


_STEP = None
_WALK = None


def _kernel():
    global _STEP
    if _STEP is None:
        _STEP = numba.njit(parallel=True, cache=True, nogil=True)(_step_py)
    return _STEP


def _walk_kernel():
    global _WALK
    if _WALK is None:
        _WALK = numba.njit(parallel=True, cache=True, nogil=True)(_walk_py)
    return _WALK


def _readonly(x, dtype):
    """A C-contiguous read-only view (no copy when possible): one compiled kernel signature whether
    the input is a numpy array or a (read-only) JAX CPU buffer."""
    v = np.ascontiguousarray(x, dtype).view()
    v.flags.writeable = False
    return v


class WarmKNN:
    """The exact nearest-neighbour state of S starts x N source points against one target (module
    docstring). ``ref`` [M, 3] float32 or float64 metres, ``ref_mask`` [M]; ``k`` points listed per query;
    ``walk``: the Delaunay walk for seeded steps (None: on unless ``JAXEVAL_HOST_WALK=0``; off where qhull
    gives no triangulation of every valid point, ``self.walk is None``).
    ``stats``: ``searched`` (tree searches), ``skipped`` (certified re-uses), ``nodes`` (tree nodes
    visited), ``walked`` (queries answered by a walk), ``scans`` (neighbourhoods scanned), ``evals``
    (distances evaluated by walks), ``queries``."""

    def __init__(self, ref, ref_mask, n_starts: int, n_points: int, k: int = K_LIST, leaf: int = LEAF,
                 order=None, walk: bool | None = None):
        mask = np.asarray(ref_mask, bool)
        self.tgt = np.ascontiguousarray(ref, np.float64)  # float32 targets widened exactly
        valid = np.flatnonzero(mask)
        self.empty = len(valid) == 0
        pts = self.tgt[valid] if len(valid) else np.zeros((1, 3))
        self.k = max(1, min(k, len(valid)))
        *tree, perm = build_tree(pts, leaf)
        self.tree = (*tree, np.ascontiguousarray(pts[perm]),
                     (valid[perm] if len(valid) else np.zeros(1, np.int64)).astype(np.int32),
                     np.ascontiguousarray(pts[perm].T), int(np.max((tree[-1] - tree[-2])[tree[2] < 0])))
        # the order in which a start's source points are searched (a permutation of [N]; the state
        # arrays are stored in it): spatially coherent (``query_order``) so that consecutive searches
        # walk the same tree nodes and leaves (cache hits); the answers do not depend on it
        self.order = (np.arange(n_points) if order is None else np.asarray(order)).astype(np.int64)
        if not np.array_equal(np.sort(self.order), np.arange(n_points)):
            raise ValueError("order must be a permutation of the source points")
        self.cache = np.zeros((n_starts, n_points, self.k), np.int32)
        self.qref = np.zeros((n_starts, n_points, 3), np.float64)
        self.radius = np.full((n_starts, n_points), -1.0, np.float64)  # < 0: no list yet
        self.stats = {"searched": 0, "skipped": 0, "nodes": 0, "queries": 0, "walked": 0, "scans": 0, "evals": 0}
        # the Delaunay walk for seeded steps (module docstring), vertices in the tree's leaf order
        if walk is None:
            walk = os.environ.get("JAXEVAL_HOST_WALK", "1") != "0"
        self.walk = delaunay_neighbours(self.tree[-4]) if walk and not self.empty else None
        if self.walk is not None:
            leaf_of = np.full(len(self.tgt), -1, np.int32)
            leaf_of[self.tree[-3]] = np.arange(len(self.tree[-3]), dtype=np.int32)
            self.walk = (*self.walk, leaf_of)
        self.seen = np.zeros(n_starts, bool)  # starts searched in the tree once (slot 0 of their lists set)

    def step(self, moved, rows, src_valid, seeded: bool = True) -> np.ndarray:
        """moved [L, N, 3] float64 or float32 (the live starts ``rows`` [L], in that order; searched as
        float64) -> idx [L, N] int32."""
        moved, rows, valid = (_readonly(moved, np.float64), _readonly(rows, np.int64), _readonly(src_valid, np.bool_))
        n_l, n = moved.shape[:2]
        if self.empty:
            return np.zeros((n_l, n), np.int32)
        out = np.empty((n_l, n), np.int32)
        nv = int(valid.sum()) * n_l
        if seeded and self.walk is not None and self.seen[rows].all():
            with numba.parallel_chunksize(1):
                scans, evals = _walk_kernel()(moved, rows, valid, self.order, self.cache, *self.walk,
                                              self.tree[-2], self.tree[-3], out)
            self.stats["walked"] += nv
            self.stats["scans"] += int(scans)
            self.stats["evals"] += int(evals)
            self.stats["queries"] += nv
            return out
        with numba.parallel_chunksize(1):  # chunks handed out dynamically: no thread idles on a costly half
            searched, nodes = _kernel()(moved, rows, valid, self.order, self.cache, self.qref, self.radius, bool(seeded),
                                        self.tgt, *self.tree, out)
        self.seen[rows] = True
        self.stats["searched"] += int(searched)
        self.stats["skipped"] += nv - int(searched)
        self.stats["nodes"] += int(nodes)
        self.stats["queries"] += nv
        return out

    def load_state(self, cache, qref, radius):
        """Set the lists from arrays in source-point order ([S, N, k], [S, N, 3], [S, N]; benchmarks)."""
        self.cache[:], self.qref[:], self.radius[:] = cache[:, self.order], qref[:, self.order], radius[:, self.order]
        self.seen[:] = (self.radius >= 0.0).any(1)


def query_order(points, leaf: int = LEAF) -> np.ndarray:
    """A spatially coherent order [N] int64 of points [N, 3]: the leaf order of their own median k-d
    tree (``build_tree``), so that neighbours in the order are neighbours in space (also after any
    rigid motion of the cloud)."""
    pts = np.asarray(points, np.float64)
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    return np.asarray(build_tree(pts, leaf)[-1], np.int64)
