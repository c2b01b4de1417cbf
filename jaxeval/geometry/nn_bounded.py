"""Fused exact nearest-neighbour argmin that skips reference tiles a per-query bound rules out (Pallas).

The brute-force kernel of ``nn_pallas`` evaluates every (query, reference) pair. Inside an ICP loop
each query already knows a valid reference point from the last iteration (its previous neighbour),
so its nearest neighbour lies within ``ub = |q - r_prev|``. This kernel uses that:

- **Tiles.** ``prepare`` sorts the valid reference points along a Morton (Z-order) curve and cuts
  them into tiles of ``block_r`` consecutive points, each with its tight bounding box. Queries are
  expected in a spatially coherent order too (``spatial_order`` of the source cloud: a rigid move
  keeps it coherent), so the ``block_q`` queries of one program span a small box.
- **Culling.** Each program (``block_q`` consecutive queries) takes its queries' box and their
  largest bound ``B`` and tests every tile's box against it; every point of a tile beyond ``B`` is
  farther than every query's bound, hence farther than its nearest neighbour. Three plans give the
  same tiles (``PLAN``): ``"fused"`` (the default) does the test inside the kernel, packs the tiles
  kept into bit sets (one bit per tile in int32 words) and walks each word's set bits, lowest first;
  ``"bits"`` has XLA do the test for all programs before the kernel (a [programs, tiles] array) and
  hand the kernel the same bit sets; ``"lists"`` has XLA compact them into index lists (cumsum and
  scatter; ``tile_lists``, also the XLA-only count of ``tiles_evaluated``). Either way the kernel
  evaluates the same tiles in increasing order (the test is one float32 expression, ``_near``), so
  the answer is the same to the bit; on an H100 the fused plan was fastest (PERFORMANCE.md
  "Session 14").
- **Same answer as the brute force, by construction.** The bound is inflated by a float32 rounding
  term (``8 * 2^-23 * (|q| + max|r|)^2``, twice: the evaluated ``d' = |r|^2 - 2 q.r`` of any skipped
  point then exceeds that of the true nearest neighbour) and the box test is shrunk by a relative
  1e-6, so the minimum of the listed tiles is the minimum over all tiles: the index equals
  ``nn_pallas``'s up to exact ties (which resolve to the lowest index in Morton order here, in
  input order there). A query with no previous neighbour (``prev < 0``) has bound +inf and makes its
  program list every tile; a masked-out query (``query_mask`` False) takes no part in the box
  or the bound, and its index is meaningless.

``search`` also reports per query how many reference tiles its program evaluated (``tiles``), so
``tiles * block_r`` is the candidates per query that the benchmarks report.

**Certified re-use** (``search(second=True)``, ``certified``). The kernel can also keep a running
second minimum per [query, column] cell, giving each query's second-smallest listed d'. Made a
distance, lowered by the rounding terms and capped by its program's bound (every point of an
unlisted tile lies beyond it), it bounds from below the distance to every point but the chosen one
(``others``). After a move of ``delta`` every other point is at least ``sqrt(others) - delta`` away
(triangle inequality), so where that exceeds the distance to the old neighbour by more than twice the
rounding of d', the old neighbour is still the nearest and the brute force also returns it (ties
aside): the query needs no search. ``align._bounded_rows`` uses this between ICP iterations.

Shapes: ref [M, 3] metres, ref_mask [M]; query [Q, 3], prev [Q] int32 (indices into ref, < 0: none),
query_mask [Q] -> idx [Q] int32 into ref, tiles [Q] int32. Float32 throughout; no gradient flows
through the index. On a CPU the kernel runs through the Pallas interpreter (tests only).
"""
from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from .nn_pallas import _compiler_params

U32 = 2.0 ** -23  # float32 unit of least precision at 1
SHRINK = 1.0 - 1e-6  # the box test's relative slack (the gap's own float32 rounding is ~4 ulp)


def _env_blocks():
    """(block_q, block_r, num_warps, num_stages); JAXEVAL_CULL_BLOCKS="32,32,4,1" overrides."""
    try:
        bq, br, w, ns = (int(x) for x in os.environ.get("JAXEVAL_CULL_BLOCKS", "").split(","))
        return bq, br, w, ns
    except ValueError:
        return 32, 32, 4, 1


BLOCK_Q, BLOCK_R, WARPS, STAGES = _env_blocks()
# How each program learns its tiles: "fused" (it tests the tile boxes itself), "bits" (XLA tests them,
# one bit per tile in int32 words) or "lists" (XLA tests them and compacts index lists: cumsum +
# scatter). The same tiles, hence the same answer; the exhaustive D1 pipeline over the 177 objects on
# one H100 took 0.44 / 0.51 / 0.57 s per object (PERFORMANCE.md "Session 14"). JAXEVAL_CULL_PLAN overrides.
PLAN = os.environ.get("JAXEVAL_CULL_PLAN", "fused")
if PLAN not in ("bits", "lists", "fused"):
    raise ValueError(f"JAXEVAL_CULL_PLAN must be 'bits', 'lists' or 'fused', not {PLAN!r}")


def _spread10(v):
    """uint32 [..] < 1024 -> its 10 bits spread to every third bit (Morton interleave)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


def spatial_order(points, mask):
    """points [N, 3], mask [N] -> order [N] int32: the valid points along a Morton curve of their
    bounding box (10 bits per axis), then the masked ones. Invariant in meaning under rigid moves of
    the cloud (consecutive entries stay close in space)."""
    points = jax.lax.stop_gradient(points).astype(jnp.float32)
    lo = jnp.min(jnp.where(mask[:, None], points, jnp.inf), 0)
    hi = jnp.max(jnp.where(mask[:, None], points, -jnp.inf), 0)
    ext = jnp.maximum(jnp.max(hi - lo), 1e-12)
    cell = jnp.clip((points - lo) / ext * 1023.0, 0.0, 1023.0)
    cell = jnp.where(mask[:, None], cell, 0.0).astype(jnp.uint32)
    code = _spread10(cell[:, 0]) | (_spread10(cell[:, 1]) << 1) | (_spread10(cell[:, 2]) << 2)
    code = jnp.where(mask, code, jnp.uint32(0xFFFFFFFF))
    return jnp.argsort(code, stable=True).astype(jnp.int32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tiles:
    """The reference side, built once per target cloud (``prepare``). centre [3]; ref_c [M, 3] the
    reference centred, in input order (for the bounds); cols: (-2x, -2y, -2z, |r|^2) each [Mp] in
    Morton order (masked and padding entries |r|^2 = +inf); lo, hi [T, 3] tile boxes (empty tiles:
    lo = +inf, hi = -inf); orig [Mp] int32 input index of each sorted slot; rmax: max |r| (centred)."""

    centre: jax.Array
    ref_c: jax.Array
    cols: tuple
    lo: jax.Array
    hi: jax.Array
    orig: jax.Array
    rmax: jax.Array

    @property
    def block_r(self) -> int:
        """Points per tile (static: from the shapes)."""
        return self.cols[0].shape[0] // self.lo.shape[0]


def prepare(ref, ref_mask, block_r: int = BLOCK_R) -> Tiles:
    """ref [M, 3] metres, ref_mask [M] -> ``Tiles`` with tiles of ``block_r`` Morton-consecutive points."""
    ref = jax.lax.stop_gradient(ref).astype(jnp.float32)
    w = ref_mask.astype(jnp.float32)
    centre = jnp.sum(ref * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    rc = jnp.where(ref_mask[:, None], ref - centre, 0.0)
    order = spatial_order(rc, ref_mask)
    m = ref.shape[0]
    pad = (-m) % block_r
    orig = jnp.pad(order, (0, pad))
    valid = jnp.pad(ref_mask[order], (0, pad))
    r = jnp.pad(rc[order], ((0, pad), (0, 0)))
    r2 = jnp.where(valid, jnp.sum(r * r, -1), jnp.inf)
    t = (m + pad) // block_r
    rt, vt = r.reshape(t, block_r, 3), valid.reshape(t, block_r, 1)
    lo = jnp.min(jnp.where(vt, rt, jnp.inf), 1)
    hi = jnp.max(jnp.where(vt, rt, -jnp.inf), 1)
    rmax = jnp.sqrt(jnp.max(jnp.where(ref_mask, jnp.sum(rc * rc, -1), 0.0)))
    cols = (-2.0 * r[:, 0], -2.0 * r[:, 1], -2.0 * r[:, 2], r2)
    return Tiles(centre, rc, cols, lo, hi, orig.astype(jnp.int32), rmax)


def _evaluate(j, carry, r_refs, block_r: int, second: bool, q):
    """Fold tile ``j``'s ``block_r`` points into the running [block_q, block_r] minima ``carry`` =
    (best d', its tile, second minimum | None) of the program's queries ``q`` = (qx, qy, qz) [block_q, 1]."""
    best, bj, sec = carry
    rx_ref, ry_ref, rz_ref, r2_ref = r_refs
    qx, qy, qz = q
    sl = pl.ds(pl.multiple_of(j * block_r, block_r), block_r)
    d = r2_ref[sl][None, :] + qx * rx_ref[sl][None, :] + qy * ry_ref[sl][None, :] + qz * rz_ref[sl][None, :]
    if second:
        sec = jnp.minimum(sec, jnp.maximum(best, d))
    return jnp.minimum(d, best), jnp.where(d < best, j, bj), sec


def _finish(best, bj, sec, o_ref, s_ref, block_r: int):
    """Write each query's argmin (sorted slot; lowest slot among exact ties) and, with ``s_ref``, its
    second-smallest evaluated d' (the chosen point's cell keeps its second minimum, every other cell its
    minimum)."""
    block_q = o_ref.shape[0]
    col = jax.lax.broadcasted_iota(jnp.int32, (block_q, block_r), 1)
    m = jnp.min(best, axis=1)
    o = jnp.min(jnp.where(best == m[:, None], bj * block_r + col, jnp.int32(2 ** 30)), axis=1)
    o_ref[...] = o
    if s_ref:
        at = col == (o % block_r)[:, None]
        s_ref[0][...] = jnp.minimum(jnp.min(jnp.where(at, jnp.inf, best), axis=1),
                                    jnp.min(jnp.where(at, sec, jnp.inf), axis=1))


def _start(qx_ref, qy_ref, qz_ref, o_ref, block_r: int, second: bool):
    """(queries as [block_q, 1] columns, the empty running minima)."""
    block_q = o_ref.shape[0]
    q = (qx_ref[...][:, None], qy_ref[...][:, None], qz_ref[...][:, None])
    best0 = jnp.full((block_q, block_r), jnp.inf, jnp.float32)
    return q, (best0, jnp.zeros((block_q, block_r), jnp.int32), best0 if second else None)


def _kernel(qx_ref, qy_ref, qz_ref, n_ref, lst_ref, rx_ref, ry_ref, rz_ref, r2_ref, o_ref, *s_ref, block_r: int):
    """One program (``plan="lists"``): its ``block_q`` queries against the ``n`` tiles listed for it
    (increasing order). With a second output (``s_ref``) also each query's second-smallest evaluated d'
    (the smallest over every listed point but the chosen one), from a running second minimum per
    [query, column] cell."""
    second = bool(s_ref)
    q, carry = _start(qx_ref, qy_ref, qz_ref, o_ref, block_r, second)
    r_refs = (rx_ref, ry_ref, rz_ref, r2_ref)
    carry = jax.lax.fori_loop(
        0, n_ref[0], lambda k, c: _evaluate(lst_ref[k], c, r_refs, block_r, second, q), carry)
    _finish(*carry, o_ref, s_ref, block_r)


def _walk(w, bits, carry, r_refs, block_r: int, second: bool, q):
    """Evaluate the tiles of word ``w`` of a bit set (``bits`` int32: bit b is tile 32 w + b), lowest set
    bit first (so in increasing tile order, as the lists)."""
    def body(state):
        bits, c = state
        low = bits & (-bits)  # the lowest set bit (int32 wraps: bit 31 stays itself)
        j = w * 32 + (31 - jax.lax.clz(low))
        return bits & (bits - 1), _evaluate(j, c, r_refs, block_r, second, q)

    return jax.lax.while_loop(lambda state: state[0] != 0, body, (bits, carry))[1]


def _kernel_bits(qx_ref, qy_ref, qz_ref, w_ref, rx_ref, ry_ref, rz_ref, r2_ref, o_ref, *s_ref, block_r: int):
    """One program (``plan="bits"``): the same as ``_kernel``, its tiles given as a bit set (``words``:
    bit b of word w is tile 32 w + b), walked word by word (``_walk``)."""
    second = bool(s_ref)
    q, carry = _start(qx_ref, qy_ref, qz_ref, o_ref, block_r, second)
    r_refs = (rx_ref, ry_ref, rz_ref, r2_ref)

    carry = jax.lax.fori_loop(
        0, w_ref.shape[0], lambda w, c: _walk(w, w_ref[w], c, r_refs, block_r, second, q), carry)
    _finish(*carry, o_ref, s_ref, block_r)


def _near(lo, hi, tlo, thi, bound):
    """The box test (XLA and the fused kernel alike, so the same bits): (x, y, z) of the query box lo, hi
    and of the tile boxes tlo, thi; bound: squared metres -> the tiles whose box lies within ``bound``."""
    g = [jnp.maximum(jnp.maximum(tlo[k] - hi[k], lo[k] - thi[k]), 0.0) for k in range(3)]
    return (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]) * SHRINK <= bound


def _kernel_fused(qx_ref, qy_ref, qz_ref, qb_ref, lx_ref, ly_ref, lz_ref, hx_ref, hy_ref, hz_ref,
                  rx_ref, ry_ref, rz_ref, r2_ref, o_ref, c_ref, *s_ref, block_r: int, n_tiles: int):
    """One program (``plan="fused"``): the box test of ``tile_lists`` done here, for this program's
    queries only (their box and largest bound from qb [block_q], < 0: not in use, against every tile box,
    padded to a power of two), packed into bit sets word by word and walked as ``_kernel_bits`` walks
    them; c_ref [block_q]: the tiles evaluated (the same for the program's queries)."""
    second = bool(s_ref)
    q, carry = _start(qx_ref, qy_ref, qz_ref, o_ref, block_r, second)
    r_refs = (rx_ref, ry_ref, rz_ref, r2_ref)
    qb = qb_ref[...]
    use = qb >= 0.0
    cols = (qx_ref[...], qy_ref[...], qz_ref[...])
    lo = tuple(jnp.min(jnp.where(use, c, jnp.inf)) for c in cols)
    hi = tuple(jnp.max(jnp.where(use, c, -jnp.inf)) for c in cols)
    bound = jnp.max(jnp.where(use, qb, -jnp.inf))
    tid = jax.lax.broadcasted_iota(jnp.int32, lx_ref.shape, 0)
    near = _near(lo, hi, (lx_ref[...], ly_ref[...], lz_ref[...]), (hx_ref[...], hy_ref[...], hz_ref[...]), bound)
    near = near & (tid < n_tiles)
    bit = jnp.where(near, jnp.left_shift(jnp.int32(1), tid & 31), 0)
    wid = jnp.right_shift(tid, 5)
    c_ref[...] = jnp.full(c_ref.shape, jnp.sum(near.astype(jnp.int32)), jnp.int32)

    def word(w, c):  # word w of the bit set (distinct bits: their sum is their OR)
        return _walk(w, jnp.sum(jnp.where(wid == w, bit, 0)), c, r_refs, block_r, second, q)

    carry = jax.lax.fori_loop(0, lx_ref.shape[0] // 32, word, carry)
    _finish(*carry, o_ref, s_ref, block_r)


def tile_lists(tiles: Tiles, qc, qb, block_q: int):
    """Which tiles each program evaluates (XLA, before the kernel): qc [Q, 3] centred queries and qb [Q]
    bounds, Q a multiple of ``block_q`` -> (count [P] int32, lists [P, T] int32: the first ``count``
    entries are the tiles, in increasing order, whose box lies within the program's largest bound of
    its queries' box; bound [P] that largest bound, squared metres; near [P, T] bool the listed tiles;
    P = Q / block_q programs). Masked queries (bound < 0) take no part."""
    p = qc.shape[0] // block_q
    t = tiles.lo.shape[0]
    q = qc.reshape(p, block_q, 3)
    b = qb.reshape(p, block_q)
    use = (b >= 0.0)[..., None]
    lo = jnp.min(jnp.where(use, q, jnp.inf), 1)
    hi = jnp.max(jnp.where(use, q, -jnp.inf), 1)
    bound = jnp.max(jnp.where(use[..., 0], b, -jnp.inf), 1)  # no query in use: -inf, no tile
    near = _near(tuple(lo[:, None, k] for k in range(3)), tuple(hi[:, None, k] for k in range(3)),
                 tuple(tiles.lo[None, :, k] for k in range(3)), tuple(tiles.hi[None, :, k] for k in range(3)),
                 bound[:, None])  # [P, T]
    slot = jnp.where(near, jnp.cumsum(near, 1, dtype=jnp.int32) - 1, t)  # t: out of range, dropped
    lists = jnp.zeros((p, t), jnp.int32).at[jnp.arange(p)[:, None], slot].set(
        jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32), (p, t)), mode="drop")
    return jnp.sum(near, 1, dtype=jnp.int32), lists, bound, near


def words(near):
    """near [P, T] bool -> [P, ceil(T / 32)] int32: bit b of word w set iff tile 32 w + b is listed."""
    p, t = near.shape
    nr = jnp.pad(near, ((0, 0), (0, (-t) % 32))).reshape(p, -1, 32)
    packed = jnp.sum(jnp.where(nr, jnp.uint32(1) << jnp.arange(32, dtype=jnp.uint32), jnp.uint32(0)), -1,
                     dtype=jnp.uint32)  # distinct bits: the sum is their OR
    return jax.lax.bitcast_convert_type(packed, jnp.int32)


SEED_CHUNK = 8192  # queries per step of seed's brute force ([chunk, T] distances at a time)


def seed(tiles: Tiles, query):
    """A previous neighbour for queries that have none: query [Q, 3] -> prev [Q] int32, the input index of
    the nearest *tile representative* (each tile's first point; a [Q, T] brute force, T = M / block_r,
    run ``SEED_CHUNK`` queries at a time: one launch block of the exhaustive engine is 64 x 10k queries,
    whose whole [Q, T] matrix would take 0.8 GB per object), so a first search is bounded too (by about
    a tile's size). Any valid point gives a valid bound, so the product's precision (TF32 on GPUs) only
    changes how tight it is."""
    qc = jax.lax.stop_gradient(query).astype(jnp.float32) - tiles.centre
    first = jnp.arange(tiles.lo.shape[0]) * tiles.block_r
    rep = tiles.ref_c[tiles.orig[first]]
    ok = jnp.isfinite(tiles.cols[3][first])  # a tile's first slot is valid iff the tile has a valid point
    r2 = jnp.where(ok, jnp.sum(rep * rep, -1), jnp.inf)

    def nearest(q):  # [3] -> index of the nearest representative
        return jnp.argmin(r2 - 2.0 * (rep @ q))

    at = jax.lax.map(nearest, qc, batch_size=max(1, min(SEED_CHUNK, qc.shape[0])))
    return jnp.where(jnp.any(ok), tiles.orig[first][at], -1).astype(jnp.int32)


def _rounding(tiles: Tiles, qc):
    """[Q] a bound on the float32 error of one evaluated d' = |r|^2 - 2 q.r for centred queries qc [Q, 3]."""
    return 8.0 * U32 * (jnp.sqrt(jnp.sum(qc * qc, -1)) + tiles.rmax) ** 2


def bounds(tiles: Tiles, qc, prev, query_mask):
    """Squared search bound [Q] for centred queries qc [Q, 3]: |qc - r_prev|^2 inflated by the float32
    rounding terms (module docstring); +inf without a previous neighbour, -1 for masked queries."""
    diff = qc - tiles.ref_c[jnp.maximum(prev, 0)]
    ub2 = jnp.sum(diff * diff, -1)
    b = ub2 * (1.0 + 1e-5) + 2.0 * _rounding(tiles, qc) + 1e-30
    b = jnp.where(prev >= 0, b, jnp.inf)
    return jnp.where(query_mask, b, -1.0)


def _queries(tiles: Tiles, query, prev, query_mask, block_q: int):
    """(centred queries padded to whole programs [Qp, 3], their squared bounds [Qp], -1: not in use)."""
    query = jax.lax.stop_gradient(query).astype(jnp.float32)
    n = query.shape[0]
    prev = jnp.full((n,), -1, jnp.int32) if prev is None else prev.astype(jnp.int32)
    query_mask = jnp.ones((n,), bool) if query_mask is None else query_mask
    qc = query - tiles.centre
    qb = bounds(tiles, qc, prev, query_mask)
    pad = (-n) % block_q
    return jnp.pad(qc, ((0, pad), (0, 0))), jnp.pad(qb, (0, pad), constant_values=-1.0)


def _plan(tiles: Tiles, query, prev, query_mask, block_q: int):
    """(centred queries padded to whole programs [Qp, 3], count [P], lists [P, T], bound [P], near [P, T])
    for ``search`` (``tile_lists``)."""
    qc, qb = _queries(tiles, query, prev, query_mask, block_q)
    return (qc,) + tile_lists(tiles, qc, qb, block_q)


def _others(tiles: Tiles, qc, second, bound, block_q: int):
    """Lower bound [Q] on the squared distance (m^2) from each centred query qc [Q, 3] to every valid
    reference point but its chosen neighbour: its second-smallest listed d' (``second``) made a distance
    and lowered by the rounding terms, capped by its program's bound [P] (every point of an unlisted tile
    lies beyond it). +inf where no other point exists."""
    n = qc.shape[0]
    listed = second + jnp.sum(qc * qc, -1) - 2.0 * _rounding(tiles, qc)
    return jnp.minimum(listed, jnp.repeat(bound, block_q)[:n] * SHRINK)


@functools.partial(jax.jit, static_argnames=("block_q", "second"))
def tiles_evaluated(tiles: Tiles, query, prev=None, query_mask=None, idx=None, *, block_q: int = BLOCK_Q,
                    second: bool = False):
    """[Q] int32: the tiles ``search`` would evaluate for each query's program, without searching (XLA
    only; the benchmarks' candidates per query where the kernel cannot run, e.g. on a CPU). With
    ``second`` (and ``idx`` [Q], the neighbours found by another exact search) also what
    ``search(second=True)`` returns as ``others``, computed by an XLA brute force over the listed tiles."""
    qc, count, _, bound, near = _plan(tiles, query, prev, query_mask, block_q)
    n = query.shape[0]
    per_query = jnp.repeat(count, block_q)[:n]
    if not second:
        return per_query
    m = tiles.ref_c.shape[0]  # sorted slot of each input index (the slots past m are padding)
    slot = jnp.zeros(m, jnp.int32).at[tiles.orig[:m]].set(jnp.arange(m, dtype=jnp.int32))
    cols = jnp.stack(tiles.cols)  # [4, Mp]
    br = tiles.block_r

    def one(args):  # one program's queries against its listed tiles' points
        q, nr, own = args  # [block_q, 3], [T], [block_q] sorted slot of the chosen neighbour
        d = cols[3][None] + q[:, 0:1] * cols[0][None] + q[:, 1:2] * cols[1][None] + q[:, 2:3] * cols[2][None]
        keep = jnp.repeat(nr, br)[None] & (jnp.arange(cols.shape[1])[None] != own[:, None])
        return jnp.min(jnp.where(keep, d, jnp.inf), axis=1)

    own = jnp.pad(slot[jnp.maximum(idx, 0)], (0, qc.shape[0] - n)).reshape(-1, block_q)
    sec = jax.lax.map(one, (qc.reshape(-1, block_q, 3), near, own)).reshape(-1)[:n]
    return per_query, _others(tiles, qc[:n], sec, bound, block_q)


def certified(tiles: Tiles, query, prev, at, others):
    """Which queries keep their neighbour without a search: query [Q, 3] metres now, prev [Q] int32 the
    neighbour found at the last search, from position ``at`` [Q, 3] metres, ``others`` [Q] that search's
    lower bound on the squared distance to every other point (``search(second=True)``). By the triangle
    inequality every other point lies at least ``sqrt(others) - |query - at|`` away; True where that
    exceeds ``|query - r_prev|`` by more than twice the float32 rounding of d' (so the brute force, too,
    returns ``prev``, ties aside) -> [Q] bool."""
    qc = jax.lax.stop_gradient(query).astype(jnp.float32) - tiles.centre  # the kernel's (centred) frame
    a2 = jnp.sum(jnp.square(qc - tiles.ref_c[jnp.maximum(prev, 0)]), -1)
    delta = jnp.sqrt(jnp.sum(jnp.square(qc - (at.astype(jnp.float32) - tiles.centre)), -1))
    lo = jnp.sqrt(jnp.maximum(others, 0.0)) * (1.0 - 1e-6) - delta * (1.0 + 1e-6) - 1e-9
    return (prev >= 0) & (lo > 0.0) & (lo * lo * (1.0 - 1e-5) > a2 * (1.0 + 1e-5) + 2.0 * _rounding(tiles, qc) + 1e-30)


def search(tiles: Tiles, query, prev=None, query_mask=None, *, block_q: int = BLOCK_Q, num_warps: int = WARPS,
           num_stages: int = STAGES, interpret: bool = False, second: bool = False, plan: str | None = None):
    """query [Q, 3] metres (spatially ordered for speed, see ``spatial_order``); prev [Q] int32 a valid
    reference index per query or < 0 (None: all < 0, the plain brute force); query_mask [Q] bool
    (None: all) -> (idx [Q] int32 into the input reference, tiles [Q] int32 evaluated by its program);
    with ``second`` also ``others`` [Q]: a lower bound on the squared distance (m^2) from each query to
    every valid reference point but ``idx`` (for ``certified``; the kernel then keeps a second minimum).
    ``plan``: how the programs get their tiles, "fused", "bits" or "lists" (None: ``PLAN``, by default
    "fused"); the same tiles in the same order either way, so the same answer (resolved here, outside
    the jitted search, so a change of ``PLAN`` takes effect in later traces)."""
    return _search(tiles, query, prev, query_mask, block_q=block_q, num_warps=num_warps, num_stages=num_stages,
                   interpret=interpret, second=second, plan=PLAN if plan is None else plan)


@functools.partial(jax.jit, static_argnames=("block_q", "num_warps", "num_stages", "interpret", "second", "plan"))
def _search(tiles: Tiles, query, prev, query_mask, *, block_q: int, num_warps: int, num_stages: int,
            interpret: bool, second: bool, plan: str):
    n = query.shape[0]
    if plan == "fused":
        qc, qb = _queries(tiles, query, prev, query_mask, block_q)
        return _search_fused(tiles, qc, qb, n, block_q, num_warps, num_stages, interpret, second)
    n_tiles = tiles.lo.shape[0]
    qc, count, lists, bound, near = _plan(tiles, query, prev, query_mask, block_q)
    npad = qc.shape[0]
    per_query = jnp.repeat(count, block_q)
    qspec = pl.BlockSpec((block_q,), lambda i: (i,))
    rspec = pl.BlockSpec((tiles.cols[0].shape[0],), lambda i: (0,))
    if plan == "bits":
        kernel, w = _kernel_bits, words(near)
        lists_in = [w.reshape(-1)]
        lspecs = [pl.BlockSpec((w.shape[1],), lambda i: (i,))]
    elif plan == "lists":
        kernel, lists_in = _kernel, [per_query, lists.reshape(-1)]
        lspecs = [qspec, pl.BlockSpec((n_tiles,), lambda i: (i,))]
    else:
        raise ValueError(f"plan must be 'bits', 'lists' or 'fused', not {plan!r}")
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, num_stages)}
    shape = jax.ShapeDtypeStruct((npad,), jnp.int32)
    out = pl.pallas_call(
        functools.partial(kernel, block_r=tiles.block_r),
        grid=(npad // block_q,),
        in_specs=[qspec] * 3 + lspecs + [rspec] * 4,
        out_specs=[qspec, qspec] if second else qspec,
        out_shape=[shape, jax.ShapeDtypeStruct((npad,), jnp.float32)] if second else shape,
        interpret=interpret,
        name=f"nn_argmin_{plan}{2 if second else ''}",
        **extra,
    )(qc[:, 0], qc[:, 1], qc[:, 2], *lists_in, *tiles.cols)
    sidx = out[0] if second else out
    idx = tiles.orig[sidx[:n]]
    if not second:
        return idx, per_query[:n]
    return idx, per_query[:n], _others(tiles, qc[:n], out[1][:n], bound, block_q)


def _search_fused(tiles: Tiles, qc, qb, n: int, block_q: int, num_warps: int, num_stages: int, interpret: bool,
                  second: bool):
    """``search`` with ``plan="fused"``: each program tests the tile boxes itself (no [programs, tiles]
    array in XLA). qc [Qp, 3] centred padded queries, qb [Qp] their bounds (< 0: not in use); n real
    queries."""
    npad = qc.shape[0]
    t = tiles.lo.shape[0]
    tp = max(32, 1 << (t - 1).bit_length())  # a power of two (Triton blocks), whole 32-tile words
    lo = jnp.pad(tiles.lo, ((0, tp - t), (0, 0)), constant_values=jnp.inf)
    hi = jnp.pad(tiles.hi, ((0, tp - t), (0, 0)), constant_values=-jnp.inf)
    qspec = pl.BlockSpec((block_q,), lambda i: (i,))
    tspec = pl.BlockSpec((tp,), lambda i: (0,))
    rspec = pl.BlockSpec((tiles.cols[0].shape[0],), lambda i: (0,))
    extra = {} if interpret else {"compiler_params": _compiler_params(num_warps, num_stages)}
    ishape = jax.ShapeDtypeStruct((npad,), jnp.int32)
    out = pl.pallas_call(
        functools.partial(_kernel_fused, block_r=tiles.block_r, n_tiles=t),
        grid=(npad // block_q,),
        in_specs=[qspec] * 4 + [tspec] * 6 + [rspec] * 4,
        out_specs=[qspec] * (3 if second else 2),
        out_shape=[ishape, ishape] + ([jax.ShapeDtypeStruct((npad,), jnp.float32)] if second else []),
        interpret=interpret,
        name=f"nn_argmin_fused{2 if second else ''}",
        **extra,
    )(qc[:, 0], qc[:, 1], qc[:, 2], qb, *[lo[:, k] for k in range(3)],
      *[hi[:, k] for k in range(3)], *tiles.cols)
    idx = tiles.orig[out[0][:n]]
    if not second:
        return idx, out[1][:n]
    bound = jnp.max(jnp.where(qb >= 0.0, qb, -jnp.inf).reshape(-1, block_q), 1)  # as tile_lists
    return idx, out[1][:n], _others(tiles, qc[:n], out[2][:n], bound, block_q)
