"""Exact nearest neighbours on a uniform grid (sorted cell lists), jittable with static shapes.

Built once per reference cloud (``build``), queried many times (``query``): every ICP start and
iteration of an alignment reuses the same grid. Cheap near the surface, exact everywhere:

- **Cells.** A dense grid of cubic cells of edge ``h`` over the bounding box of the valid reference
  points, at most ``max_cells`` cells (static), ``h`` = ``cell_factor`` x the cloud's sample
  spacing (median nearest-neighbour distance of up to 256 of its points, measured in the build),
  enlarged until the grid fits ``max_cells``. Each cell keeps up to ``cell_cap`` (static) point
  indices in a padded table ``[max_cells, cell_cap]``; a cell with more points is *overflowed*.
- **Search.** A query looks at the 2 x 2 x 2 block of cells around it (the cells nearest its
  position, an ``8 x cell_cap`` candidate list) and takes the closest candidate by direct
  differences (float32, no matmul expansion).
- **Certificate.** Every reference point outside the block lies beyond one of the block's faces,
  so it is at least ``b`` = the distance from the query to the nearest face that is not on the grid's
  boundary (no point lies beyond the boundary) away. The block's answer is therefore the exact
  nearest neighbour when its distance is ``<= b`` and no cell of the block overflowed. For a query
  inside the grid ``b >= h / 2``.
- **Fallback.** Queries without a certificate (far from the surface, outside the grid, next to an
  overflowed cell, or with an empty block) are compacted ``fallback_chunk`` at a time and answered
  by the tiled brute force of ``nn.nn_index`` inside a ``lax.while_loop`` until none is left.

So every returned index is the brute-force answer up to exact ties (the block's candidates are
scanned in cell order, the brute force prefers the lowest index). Reference points with a false
mask are never returned; with no valid reference point every query returns index 0 (as ``nn``).
``query(..., with_stats=True)`` also returns the number of candidates evaluated per query and the
number of queries that fell back, for the benchmarks.

Shapes: ref [M, 3] metres, ref_mask [M] bool, queries [Q, 3] -> idx [Q] int32. No gradient flows
through the index (callers recompute distances, ``nn.sq_dist_to``).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .nn import DEFAULT_TILE

FAR = 1.0e6  # coordinate of the padding point (metres): never the nearest of a real query


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Static grid sizes (hashable). ``max_cells``: capacity of the dense cell table;
    ``cell_cap``: point slots per cell; ``cell_factor``: cell edge / sample spacing;
    ``fallback_chunk``: queries per brute-force fallback pass."""

    max_cells: int = 1 << 17
    cell_cap: int = 12
    cell_factor: float = 2.0
    fallback_chunk: int = 2048
    tile: int = DEFAULT_TILE


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Grid:
    """origin [3] metres (lower corner); h [] cell edge metres; dims [3] int32 cells per axis;
    table [C, K] int32 point indices per cell (M = padding); count [C] int32 points per cell;
    ref [M + 1, 3] the reference points plus the padding point; ref_mask [M] bool."""

    origin: jax.Array
    h: jax.Array
    dims: jax.Array
    table: jax.Array
    count: jax.Array
    ref: jax.Array
    ref_mask: jax.Array


def _spacing(ref, ref_mask, n_probe: int = 256):
    """Median nearest-neighbour distance of up to ``n_probe`` valid points (brute force, [n_probe, M])."""
    m = ref.shape[0]
    order = jnp.argsort(~ref_mask, stable=True)  # valid points first
    n_valid = jnp.sum(ref_mask)
    k = min(n_probe, m)
    pick = order[(jnp.arange(k) * jnp.maximum(n_valid, 1)) // k]  # spread over the valid points
    p = ref[pick]
    d2 = jnp.sum((p[:, None, :] - ref[None, :, :]) ** 2, -1)
    d2 = jnp.where(ref_mask[None, :] & (pick[:, None] != jnp.arange(m)[None, :]), d2, jnp.inf)
    d = jnp.sqrt(jnp.min(d2, 1))
    d = jnp.where(jnp.isfinite(d), d, jnp.nan)
    return jnp.nanmedian(d)


def build(ref, ref_mask, spec: GridSpec = GridSpec(), cell: float | None = None) -> Grid:
    """The grid of the valid points of ``ref`` [M, 3] (``ref_mask`` [M]); ``cell`` (metres, optional)
    overrides the cell edge derived from the spacing. Jittable (``spec`` static)."""
    ref = jax.lax.stop_gradient(ref)
    dtype = ref.dtype
    m = ref.shape[0]
    c_max = spec.max_cells
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    lo = jnp.min(jnp.where(ref_mask[:, None], ref, big), 0)
    hi = jnp.max(jnp.where(ref_mask[:, None], ref, -big), 0)
    any_valid = jnp.any(ref_mask)
    lo = jnp.where(any_valid, lo, 0.0)
    hi = jnp.where(any_valid, hi, 0.0)
    ext = hi - lo
    if cell is None:
        sp = _spacing(ref, ref_mask)
        h0 = spec.cell_factor * jnp.where(jnp.isfinite(sp) & (sp > 0), sp, 0.0)
    else:
        h0 = jnp.asarray(cell, dtype)
    # the smallest edge that fits max_cells (with 2 cells per axis at least), then no smaller than h0
    floor_h = jnp.maximum(jnp.max(ext), 1e-6) * 1e-6 + 1e-9
    h = jnp.maximum(h0, floor_h)

    def dims_of(h):
        return jnp.maximum(jnp.floor(ext / h).astype(jnp.int32) + 1, 2)

    def too_big(h):
        d = dims_of(h).astype(jnp.float32)
        return d[0] * d[1] * d[2] > c_max

    h = jax.lax.while_loop(too_big, lambda h: h * 1.25, h)
    dims = dims_of(h)
    inv = 1.0 / h
    ijk = jnp.clip(jnp.floor((ref - lo) * inv).astype(jnp.int32), 0, dims - 1)
    lin = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    lin = jnp.where(ref_mask, lin, c_max)  # invalid points go to a dropped row
    order = jnp.argsort(lin, stable=True).astype(jnp.int32)
    sl = lin[order]
    first = jnp.searchsorted(sl, sl, side="left")
    slot = jnp.arange(m) - first
    keep = (sl < c_max) & (slot < spec.cell_cap)
    rows = jnp.where(keep, sl, c_max)  # out of range: dropped by the scatter
    table = jnp.full((c_max, spec.cell_cap), m, jnp.int32).at[rows, jnp.where(keep, slot, 0)].set(order, mode="drop")
    count = jnp.zeros(c_max + 1, jnp.int32).at[sl].add(1)[:c_max]
    refp = jnp.concatenate([jnp.where(ref_mask[:, None], ref, FAR), jnp.full((1, 3), FAR, dtype)])
    return Grid(origin=lo, h=h, dims=dims, table=table, count=count, ref=refp, ref_mask=ref_mask)


_OCT = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int32)  # [8, 3] (numpy: importing starts no backend)


def _block_search(grid: Grid, q):
    """Block search of queries q [Q, 3] -> (idx [Q] int32, d2 [Q], certified [Q] bool)."""
    dims = grid.dims
    u = (q - grid.origin) / grid.h  # continuous cell coordinates
    base = jnp.clip(jnp.floor(u - 0.5).astype(jnp.int32), 0, dims - 2)  # [Q, 3]
    cells = base[:, None, :] + _OCT[None]  # [Q, 8, 3]
    lin = (cells[..., 0] * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]  # [Q, 8]
    cand = grid.table[lin].reshape(q.shape[0], -1)  # [Q, 8K]
    diff = q[:, None, :] - grid.ref[cand]
    d2 = jnp.sum(diff * diff, -1)
    j = jnp.argmin(d2, 1)
    best = jnp.take_along_axis(d2, j[:, None], 1)[:, 0]
    idx = jnp.take_along_axis(cand, j[:, None], 1)[:, 0]
    # distance to the block's faces that are inside the grid (no reference point beyond the boundary)
    lower = jnp.where(base > 0, jnp.maximum(u - base, 0.0), jnp.inf)
    upper = jnp.where(base + 2 < dims, jnp.maximum(base + 2 - u, 0.0), jnp.inf)
    bound = jnp.min(jnp.minimum(lower, upper), 1) * grid.h
    full = jnp.all(grid.count[lin] <= grid.table.shape[1], 1)
    ok = full & (best <= bound * bound) & (idx < grid.ref_mask.shape[0])
    return idx, best, ok


def _brute(q, grid: Grid, tile: int):
    from .nn import nn_index

    return nn_index(q, grid.ref[:-1], grid.ref_mask, tile, "brute")


def query(grid: Grid, q, spec: GridSpec = GridSpec(), with_stats: bool = False):
    """Exact nearest valid reference index of every query q [Q, 3] -> idx [Q] int32 (module
    docstring). ``with_stats``: also (candidates [] evaluated in total, fallbacks [] queries)."""
    q = jax.lax.stop_gradient(q)
    n = q.shape[0]
    idx, _, ok = _block_search(grid, q)
    chunk = min(spec.fallback_chunk, n)

    def cond(st):
        return jnp.any(~st[1])

    def body(st):
        idx, ok = st
        sel = jnp.nonzero(~ok, size=chunk, fill_value=n)[0]  # the next chunk of uncertified queries
        got = _brute(q[jnp.minimum(sel, n - 1)], grid, spec.tile)
        idx = idx.at[sel].set(got, mode="drop")
        ok = ok.at[sel].set(True, mode="drop")
        return idx, ok

    n_fall = jnp.sum(~ok)
    idx, _ = jax.lax.while_loop(cond, body, (idx, ok))
    idx = jnp.where(jnp.any(grid.ref_mask), idx, 0).astype(jnp.int32)
    if not with_stats:
        return idx
    m_valid = jnp.sum(grid.ref_mask)
    cands = n * 8 * grid.table.shape[1] + n_fall * m_valid
    return idx, (cands, n_fall)


def nn_index_grid(query_pts, ref, ref_mask, spec: GridSpec = GridSpec()):
    """One-shot ``build`` + ``query``: query_pts [N, 3], ref [M, 3], ref_mask [M] -> idx [N] int32."""
    return query(build(ref, ref_mask, spec), query_pts, spec)
