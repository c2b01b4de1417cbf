"""Surface sampling: area-weighted uniform samples and farthest-point subsampling (PROTOCOL.md 1)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

DEFAULT_N_POINTS = 10_000


def face_areas(vertices, faces, face_mask):
    """vertices: [V, 3]; faces: [F, 3]; face_mask: [F] -> (areas [F] m^2 (0 for padding), normals [F, 3])."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    cr = jnp.cross(b - a, c - a)
    n2 = jnp.sum(cr * cr, -1)
    norm = jnp.where(n2 > 0, jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 0.0)
    areas = jnp.where(face_mask & jnp.isfinite(norm), 0.5 * norm, 0.0)
    normals = cr / jnp.where(norm > 0, norm, 1.0)[:, None]
    return areas, normals


def sample_surface_single(key, vertices, faces, face_mask, n: int = DEFAULT_N_POINTS):
    """Uniform-by-area samples of one padded mesh.

    Faces are drawn with probability proportional to area, then uniform barycentric coordinates with
    the u + v > 1 fold. Returns (points [n, 3] metres, normals [n, 3], valid: scalar bool = the mesh
    has positive finite area; with no area the points are all the first vertex and must be masked)."""
    areas, normals = face_areas(vertices, faces, face_mask)
    cdf = jnp.cumsum(areas)
    total = cdf[-1]
    k_face, k_bary = jax.random.split(key)
    u = jax.random.uniform(k_face, (n,), dtype=cdf.dtype) * total
    fidx = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, faces.shape[0] - 1)
    r = jax.random.uniform(k_bary, (n, 2), dtype=vertices.dtype)
    fold = jnp.sum(r, -1) > 1.0
    r = jnp.where(fold[:, None], 1.0 - r, r)
    tri = faces[fidx]
    a, b, c = vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]]
    pts = a + r[:, :1] * (b - a) + r[:, 1:] * (c - a)
    return pts, normals[fidx], total > 0


def sample_surface(keys, vertices, faces, face_mask, n: int = DEFAULT_N_POINTS):
    """Batched: keys [B] PRNG keys, vertices [B, V, 3], faces [B, F, 3], face_mask [B, F] ->
    (points [B, n, 3], normals [B, n, 3], valid [B]). Seeded and reproducible; ``n`` static."""
    return jax.vmap(lambda k, v, f, m: sample_surface_single(k, v, f, m, n))(keys, vertices, faces, face_mask)


@functools.partial(jax.jit, static_argnames=("n",))
def farthest_point_sampling(points, mask, n: int, start=0):
    """Greedy farthest-point subsampling of one padded cloud. points: [N, 3], mask: [N] -> idx [n] int32.

    Starts at ``start`` (an index of a valid point); padded points are never chosen unless fewer than
    n points are valid (then the choice repeats). Jitted (``n`` static): called eagerly, as the host
    ICP loops do, it compiles once per shape (an eager ``fori_loop`` recompiled on every call)."""
    big = jnp.asarray(jnp.inf, points.dtype)
    d0 = jnp.where(mask, big, -1.0)

    def body(i, state):
        idx, dmin, last = state
        d = jnp.sum((points - points[last]) ** 2, -1)
        dmin = jnp.where(mask, jnp.minimum(dmin, d), -1.0)
        nxt = jnp.argmax(dmin).astype(jnp.int32)
        return idx.at[i].set(nxt), dmin, nxt

    idx0 = jnp.zeros((n,), jnp.int32).at[0].set(start)
    idx, _, _ = jax.lax.fori_loop(1, n, body, (idx0, d0, jnp.int32(start)))
    return idx
