"""Exact nearest neighbours: tiled brute force (any backend) or a k-d tree on the host (CPU).

``method="pallas"`` is a fused distance+argmin kernel (``nn_pallas``, Triton on GPUs) that never writes the distance
matrix; ``auto`` picks it on GPUs. ``method="brute"`` is the tiled XLA fallback: it never materialises more than
[tile, M] distances (any backend).
``method="grid"`` is the uniform-grid search of ``grid_nn`` (sorted cell lists, exact fallback; cheap for
queries near the reference surface, built once per reference when used through ``align``).
``method="kdtree"`` uses a k-d tree (pykdtree, else scipy's cKDTree; exact, O(N log M)): directly when called eagerly, through
``jax.pure_callback`` under tracing; on a CPU it is 20-50x faster than brute force at 10k x 10k. ``method="auto"`` picks kdtree when the
default backend is the CPU, pallas otherwise. All return the same neighbours (ties aside).

In the brute-force path the argmin is found with the |q|^2 - 2 q.r + |r|^2 expansion (a matrix product, fast on every
backend) after centring both sets on the reference centroid; the returned squared distances are then
recomputed by direct differences, so they are exact for the neighbour found and differentiable in
both point sets (the index itself carries no gradient).
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp

import numpy as np
from ..types import to_device

DEFAULT_TILE = 1024

# float32 matmuls at full precision: GPUs default to TF32, which picks wrong nearest neighbours
HI = jax.lax.Precision.HIGHEST


METHODS = ("auto", "brute", "kdtree", "pallas", "grid", "walk")


# What "auto" picks on an accelerator: the fused Pallas kernel on a GPU (its Triton build gave the brute
# force's indices exactly on an H200 in session 6, and the reference's alignment winners on an H100 in
# session 9, where it was 28x faster than the grid search: PERFORMANCE.md), the tiled brute force on
# other accelerators. JAXEVAL_AUTO_NN=brute|grid|pallas overrides.
_AUTO_NN_ENV = os.environ.get("JAXEVAL_AUTO_NN")


def accelerator_default() -> str:
    """The neighbour search "auto" means on the current (non-CPU) backend."""
    if _AUTO_NN_ENV:
        return _AUTO_NN_ENV
    return "pallas" if jax.default_backend() == "gpu" else "brute"


def resolve_method(method: str) -> str:
    """"auto" -> "kdtree" on a CPU, ``accelerator_default()`` on an accelerator; others as given."""
    if method == "auto":
        return "kdtree" if jax.default_backend() == "cpu" else accelerator_default()
    if method not in METHODS:
        raise ValueError(f"unknown nearest-neighbour method {method!r} (auto | brute | kdtree | pallas | grid | walk)")
    return method


def single_method(method: str) -> str:
    """The method for a search without a previous neighbour or a target graph: "walk" (the exhaustive
    device engine's Delaunay walk, ``nn_walk``) means the fused Pallas kernel on a GPU and the tiled
    brute force elsewhere; others as ``resolve_method``."""
    method = resolve_method(method)
    if method == "walk":
        return "pallas" if jax.default_backend() == "gpu" else "brute"
    return method


def traced_method(method: str) -> str:
    """The method used under a caller's tracing: "auto" means no host callback (``accelerator_default()``
    on an accelerator, the tiled brute force on a CPU)."""
    if method == "auto":
        return "brute" if jax.default_backend() == "cpu" else accelerator_default()
    return resolve_method(method)


class HostKDTree:
    """A k-d tree over the valid points of ``ref`` [M, 3] on the host (pykdtree, OpenMP, when
    installed; else scipy's cKDTree), built once and queried many times. ``query`` returns int32
    indices into the padded ``ref``. ``parallel=False``: scipy's single-threaded cKDTree (for many
    small trees, where pykdtree's thread start-up per query dominates)."""

    def __init__(self, ref, ref_mask, parallel: bool = True):
        ref, ref_mask = np.asarray(ref), np.asarray(ref_mask, bool)
        self.valid = np.flatnonzero(ref_mask)
        pts = np.ascontiguousarray(ref[self.valid])
        self._dtype = pts.dtype  # pykdtree needs queries of the tree's dtype
        self._tree = None
        if len(self.valid) == 0:
            return
        if not parallel:  # many small trees (search_each): no OpenMP start-up per query (14 vs 2 ms, contended)
            from scipy.spatial import cKDTree

            self._tree = cKDTree(pts)
            return
        try:
            from pykdtree.kdtree import KDTree

            self._tree = KDTree(pts)
        except ImportError:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(pts)

    def query(self, query) -> np.ndarray:
        query = np.ascontiguousarray(query, dtype=self._dtype)
        if self._tree is None:
            return np.zeros(query.shape[0], np.int32)
        _, i = self._tree.query(query)
        return self.valid[np.asarray(i, np.int64)].astype(np.int32)

    def query_k(self, query, k: int):
        """(idx [Q, k'] int32 of the k' = min(k, valid) nearest valid points, nearest first; radius [Q]
        metres: the k'-th distance shrunk by a float32 safety term, inf when every valid point is
        listed). Every valid point not listed is at least ``radius`` from the query, so a query moved
        by delta whose best listed point is closer than ``radius - delta`` has that point as its
        nearest neighbour (``align.icp_exhaustive_host``)."""
        query = np.ascontiguousarray(query, dtype=self._dtype)
        q = query.shape[0]
        if self._tree is None:
            return np.zeros((q, 1), np.int32), np.full(q, np.inf, np.float32)
        kk = min(k, len(self.valid))
        d, i = self._tree.query(query, k=kk)
        d, i = np.asarray(d, np.float64).reshape(q, kk), np.asarray(i, np.int64).reshape(q, kk)
        radius = d[:, -1] * (1.0 - 1e-5) - 1e-7 if kk < len(self.valid) else np.full(q, np.inf)
        return self.valid[i].astype(np.int32), radius.astype(np.float32)

    def query_margin(self, query):
        """(idx [Q] int32, margin [Q] metres): the nearest valid point and half the gap between the
        nearest and second-nearest distances, shrunk by a float32 safety term. A query that then
        moves by less than its margin keeps the same nearest neighbour (triangle inequality: the old
        neighbour is within d1 + delta, every other point beyond d2 - delta), so it need not be
        searched again (``align.icp_exhaustive_host``). One valid point: margin inf; none: idx 0."""
        query = np.ascontiguousarray(query, dtype=self._dtype)
        q = query.shape[0]
        if self._tree is None:
            return np.zeros(q, np.int32), np.full(q, np.inf, np.float32)
        if len(self.valid) < 2:
            return np.zeros(q, np.int32) + self.valid[0], np.full(q, np.inf, np.float32)
        d, i = self._tree.query(query, k=2)
        d = np.asarray(d, np.float64)
        margin = 0.5 * (d[:, 1] - d[:, 0]) * (1.0 - 1e-4) - 1e-7
        return self.valid[np.asarray(i[:, 0], np.int64)].astype(np.int32), margin.astype(np.float32)


def _kdtree_host(query, ref, ref_mask):
    """Host side of the k-d tree path (numpy in, int32 indices out)."""
    return HostKDTree(ref, ref_mask).query(query)


def nn_index(query, ref, ref_mask, tile: int = DEFAULT_TILE, method: str = "auto", active=None):
    """query: [N, 3]; ref: [M, 3]; ref_mask: [M] bool -> idx: [N] int32 of the nearest valid ref point.

    Brute force: memory O(tile x M). With no valid reference point, returns index 0 (callers mask
    such rows). No gradient flows through the index. ``active`` [N] bool (optional, pallas only, a
    hint): blocks of inactive queries may be skipped and then return index 0."""
    query = jax.lax.stop_gradient(query)
    ref = jax.lax.stop_gradient(ref)
    method = single_method(method)
    if method == "pallas":
        from .nn_pallas import nn_index_pallas

        return nn_index_pallas(query, ref, ref_mask, active, interpret=jax.default_backend() == "cpu")
    if method == "grid":
        from .grid_nn import nn_index_grid

        return nn_index_grid(query, ref, ref_mask)
    if method == "kdtree":
        if not any(isinstance(a, jax.core.Tracer) for a in (query, ref, ref_mask)):
            return to_device(_kdtree_host(query, ref, ref_mask))  # eager: no XLA callback at all
        out = jax.ShapeDtypeStruct(query.shape[:-1], jnp.int32)
        return jax.pure_callback(_kdtree_host, out, query, ref, ref_mask, vmap_method="sequential")
    w = ref_mask.astype(query.dtype)
    centre = jnp.sum(ref * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    q = query - centre
    r = ref - centre
    r2 = jnp.where(ref_mask, jnp.sum(r * r, -1), jnp.inf)
    n = q.shape[0]
    tile = min(tile, n)
    pad = (-n) % tile
    qt = jnp.pad(q, ((0, pad), (0, 0))).reshape(-1, tile, 3)

    def one_tile(qq):
        d = r2[None, :] - 2.0 * jnp.matmul(qq, r.T, precision=HI)  # |q|^2 is constant per row: irrelevant for argmin
        return jnp.argmin(d, axis=1).astype(jnp.int32)

    idx = jax.lax.map(one_tile, qt).reshape(-1)[:n]
    return idx


def searcher(ref, ref_mask, method: str = "auto", tile: int = DEFAULT_TILE, parallel: bool = True):
    """The one neighbour interface of every ICP loop (``align``, ``masked_align``): build the reference
    structure once, query it many times. ref [M, 3] metres, ref_mask [M] bool -> ``query(flat [Q, 3])
    -> idx [Q] int32`` exact nearest valid reference indices (ties aside; index 0 with no valid point).

    ``kdtree``: one ``HostKDTree`` (eager callers, ``parallel`` as there; under tracing the
    ``pure_callback`` of ``nn_index``);
    ``grid``: one ``grid_nn.build``; ``pallas``: the fused kernel's prepared arrays; ``brute``: the
    tiled brute force (nothing to build). ``auto`` as ``resolve_method``."""
    method = single_method(method)
    traced = any(isinstance(a, jax.core.Tracer) for a in (ref, ref_mask))
    if method == "kdtree" and not traced:
        tree = HostKDTree(ref, ref_mask, parallel)

        def query(flat):
            if isinstance(flat, jax.core.Tracer):  # queried inside a traced loop: the callback path
                return nn_index(flat, ref, ref_mask, tile, method)
            return to_device(tree.query(np.asarray(flat).reshape(-1, 3)))

        return query
    if method == "grid":
        from . import grid_nn

        grid = grid_nn.build(ref, ref_mask)
        return lambda flat: grid_nn.query(grid, flat)
    if method == "pallas":
        from . import nn_pallas

        centre, cols = nn_pallas.prepare_ref(ref, ref_mask)
        return lambda flat: nn_pallas.argmin_prepared(flat, centre, cols, None,
                                                      interpret=jax.default_backend() == "cpu")
    return lambda flat: nn_index(flat, ref, ref_mask, tile, method)


def search_each(query, query_mask, refs, ref_masks, method: str = "auto", tile: int = DEFAULT_TILE):
    """One query set against S references (e.g. a target against every ICP start's moved source):
    query [Q, 3], query_mask [Q] (rows that matter), refs [S, R, 3], ref_masks [S, R] ->
    idx [S, Q] int32 through ``searcher`` (one structure per reference). Eagerly with ``kdtree`` only
    the masked query rows are searched (the others are 0) in single-threaded trees, and a reference
    with no valid point gives all 0; the device methods search every row (static shapes, vmapped over S)."""
    method = single_method(method)
    traced = any(isinstance(a, jax.core.Tracer) for a in (query, query_mask, refs, ref_masks))
    if method == "kdtree" and not traced:
        q, qm = np.asarray(query), np.asarray(query_mask, bool)
        rv, mv = np.asarray(refs), np.asarray(ref_masks, bool)
        out = np.zeros((rv.shape[0], q.shape[0]), np.int32)
        if qm.any():
            for k in range(rv.shape[0]):
                if mv[k].any():
                    out[k, qm] = np.asarray(searcher(rv[k], mv[k], method, tile, parallel=False)(q[qm]))
        return to_device(out)
    return jax.vmap(lambda r, m: searcher(r, m, method, tile)(query))(refs, ref_masks)


def sq_dist_to(query, ref, idx):
    """[N] squared distances |query_i - ref_idx_i|^2 (differentiable in query and ref)."""
    diff = query - ref[idx]
    return jnp.sum(diff * diff, axis=-1)


def nearest(query, ref, ref_mask, tile: int = DEFAULT_TILE, method: str = "auto"):
    """(sq_dist [N], idx [N]) of each query point's nearest valid reference point."""
    idx = nn_index(query, ref, ref_mask, tile, method)
    return sq_dist_to(query, ref, idx), idx


def safe_sqrt(x):
    """sqrt with a finite (zero) gradient at 0, so coincident points give no NaN."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)
