"""Exact nearest neighbours by tiled brute force, never materialising more than [tile, M] distances.

The argmin is found with the |q|^2 - 2 q.r + |r|^2 expansion (a matrix product, fast on every
backend) after centring both sets on the reference centroid; the returned squared distances are then
recomputed by direct differences, so they are exact for the neighbour found and differentiable in
both point sets (the index itself carries no gradient).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

DEFAULT_TILE = 1024


def nn_index(query, ref, ref_mask, tile: int = DEFAULT_TILE):
    """query: [N, 3]; ref: [M, 3]; ref_mask: [M] bool -> idx: [N] int32 of the nearest valid ref point.

    Memory O(tile x M). With no valid reference point, returns index 0 (callers mask such rows)."""
    query = jax.lax.stop_gradient(query)
    ref = jax.lax.stop_gradient(ref)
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
        d = r2[None, :] - 2.0 * (qq @ r.T)  # |q|^2 is constant per row: irrelevant for argmin
        return jnp.argmin(d, axis=1).astype(jnp.int32)

    idx = jax.lax.map(one_tile, qt).reshape(-1)[:n]
    return idx


def sq_dist_to(query, ref, idx):
    """[N] squared distances |query_i - ref_idx_i|^2 (differentiable in query and ref)."""
    diff = query - ref[idx]
    return jnp.sum(diff * diff, axis=-1)


def nearest(query, ref, ref_mask, tile: int = DEFAULT_TILE):
    """(sq_dist [N], idx [N]) of each query point's nearest valid reference point."""
    idx = nn_index(query, ref, ref_mask, tile)
    return sq_dist_to(query, ref, idx), idx


def safe_sqrt(x):
    """sqrt with a finite (zero) gradient at 0, so coincident points give no NaN."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)
