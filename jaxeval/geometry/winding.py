"""Point-in-mesh by generalised winding numbers, and exact point-to-surface distances (D2, PROTOCOL.md 4).

The generalised winding number of a point p with respect to a triangle mesh is the sum of the signed
solid angles its faces subtend at p, over 4 pi (Van Oosterom & Strackee's formula per face). For a
closed, consistently oriented mesh it is 1 inside and 0 outside (-1 inside an inward-oriented one);
for open meshes it varies smoothly in between, which is why callers decide containment only for
watertight meshes and use ``|w| > threshold``.

Both kernels are tiled over faces (a ``lax.scan`` over tiles of ``tile`` faces), so memory is
O(P x tile) whatever the face count, and are vmapped over a leading batch axis by the ``*_batch``
functions. Padded faces (``face_mask`` False) contribute nothing. Coordinates are kept as separate
x/y/z planes inside the tile loop (structure of arrays): on the CPU this is ~5x faster than [..., 3]
arrays. Float32 on the device: callers should centre coordinates near the origin first (the host
pipeline in ``jaxeval.metrics.collision`` centres every pair). No matrix products, so the TF32
precision trap does not arise.

Shapes: points [P, 3] metres; vertices [V, 3] metres; faces [F, 3] int32; face_mask [F] bool.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from .nn import safe_sqrt

DEFAULT_TILE = 256


def _tiles(vertices, faces, face_mask, tile: int):
    """Faces [F, 3] -> corners [n_tiles, 3 (corner), 3 (xyz), tile] and mask [n_tiles, tile]."""
    f = faces.shape[0]
    tile = max(1, min(tile, f))
    pad = (-f) % tile
    faces = jnp.pad(faces, ((0, pad), (0, 0)))
    mask = jnp.pad(face_mask, (0, pad))
    tri = vertices[faces]  # [F', 3, 3]
    tri = tri.reshape(-1, tile, 3, 3).transpose(0, 2, 3, 1)
    return tri, mask.reshape(-1, tile)


def _xyz(points):
    return points[:, 0:1], points[:, 1:2], points[:, 2:3]  # [P, 1] each


def _solid_angle_sum(points, t, m):
    """points [P, 3]; t [3, 3, T] corners; m [T] -> sum of signed solid angles over the tile [P] (sr)."""
    px, py, pz = _xyz(points)
    ax, ay, az = t[0, 0][None] - px, t[0, 1][None] - py, t[0, 2][None] - pz  # [P, T]
    bx, by, bz = t[1, 0][None] - px, t[1, 1][None] - py, t[1, 2][None] - pz
    cx, cy, cz = t[2, 0][None] - px, t[2, 1][None] - py, t[2, 2][None] - pz
    la = safe_sqrt(ax * ax + ay * ay + az * az)
    lb = safe_sqrt(bx * bx + by * by + bz * bz)
    lc = safe_sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (bx * cx + by * cy + bz * cz) * la
           + (cx * ax + cy * ay + cz * az) * lb)
    omega = 2.0 * jnp.arctan2(det, den)
    return jnp.sum(jnp.where(m[None], omega, 0.0), axis=1)


def winding_number(points, vertices, faces, face_mask, tile: int = DEFAULT_TILE):
    """Generalised winding number of each point: points [P, 3] -> [P] (1 inside, 0 outside a closed,
    outward-oriented mesh). Finite everywhere (a face with a corner at the point contributes 0)."""
    tri, mask = _tiles(vertices, faces, face_mask, tile)

    def step(acc, xs):
        return acc + _solid_angle_sum(points, *xs), None

    acc, _ = jax.lax.scan(step, jnp.zeros(points.shape[0], points.dtype), (tri, mask))
    return acc / (4.0 * math.pi)


def _face_terms(t):
    """Per-face constants of a tile t [3, 3, T]: corners, edge vectors, normal and edge normals."""
    a, b, c = t[0], t[1], t[2]  # [3, T]
    ab, bc, ca = b - a, c - b, a - c
    n = jnp.cross(ab, -ca, axis=0)  # (b - a) x (c - a)
    nn = jnp.sum(n * n, 0)
    return a, b, c, ab, bc, ca, n, nn, jnp.cross(ab, n, axis=0), jnp.cross(bc, n, axis=0), jnp.cross(ca, n, axis=0)


def _sq_dist_tile(points, t, m):
    """Exact squared distance of each point to the nearest triangle of one tile: [P] m^2.

    The projection onto a triangle's plane when it falls inside the triangle (three edge-plane tests
    with outward edge normals ``edge x n``), else the nearest of the three edges (clamped segment
    projection). Degenerate (zero-area) triangles use their edges only."""
    px, py, pz = _xyz(points)
    a, b, c, ab, bc, ca, n, nn, en0, en1, en2 = _face_terms(t)

    def rel(v):  # point minus corner, per coordinate [P, T]
        return px - v[0][None], py - v[1][None], pz - v[2][None]

    def dot(u, w):  # u: tuple of [P, T]; w: [3, T]
        return u[0] * w[0][None] + u[1] * w[1][None] + u[2] * w[2][None]

    def seg(sp, d):
        dd = jnp.sum(d * d, 0)
        s = jnp.clip(dot(sp, d) / jnp.where(dd > 0, dd, 1.0)[None], 0.0, 1.0)
        rx, ry, rz = sp[0] - s * d[0][None], sp[1] - s * d[1][None], sp[2] - s * d[2][None]
        return rx * rx + ry * ry + rz * rz

    ap, bp, cp = rel(a), rel(b), rel(c)
    inside = (dot(ap, en0) <= 0) & (dot(bp, en1) <= 0) & (dot(cp, en2) <= 0) & (nn > 0)[None]
    plane = dot(ap, n) ** 2 / jnp.where(nn > 0, nn, 1.0)[None]
    edges = jnp.minimum(jnp.minimum(seg(ap, ab), seg(bp, bc)), seg(cp, ca))
    d2 = jnp.where(inside, plane, edges)
    return jnp.min(jnp.where(m[None], d2, jnp.inf), axis=1)


def surface_sq_distance(points, vertices, faces, face_mask, tile: int = DEFAULT_TILE):
    """Exact squared distance of each point to the mesh surface (nearest valid triangle): [P] m^2
    (inf when the mesh has no valid face)."""
    tri, mask = _tiles(vertices, faces, face_mask, tile)

    def step(acc, xs):
        return jnp.minimum(acc, _sq_dist_tile(points, *xs)), None

    acc, _ = jax.lax.scan(step, jnp.full(points.shape[0], jnp.inf, points.dtype), (tri, mask))
    return acc


@functools.partial(jax.jit, static_argnames=("tile",))
def winding_number_batch(points, vertices, faces, face_mask, tile: int = DEFAULT_TILE):
    """Batched: points [B, P, 3], vertices [B, V, 3], faces [B, F, 3], face_mask [B, F] -> [B, P]."""
    return jax.vmap(lambda q, v, f, m: winding_number(q, v, f, m, tile))(points, vertices, faces, face_mask)


@functools.partial(jax.jit, static_argnames=("tile",))
def surface_distance_batch(points, vertices, faces, face_mask, tile: int = DEFAULT_TILE):
    """Batched: points [B, P, 3] ... -> unsigned distance to the surface [B, P] metres."""
    d2 = jax.vmap(lambda q, v, f, m: surface_sq_distance(q, v, f, m, tile))(points, vertices, faces, face_mask)
    return safe_sqrt(d2)


def penetration_depth(points, point_mask, vertices, faces, face_mask, threshold: float = 0.5,
                      tile: int = DEFAULT_TILE):
    """Depth of the deepest of ``points`` [P, 3] (mask [P]) inside the mesh: the largest distance to
    the surface among points with ``|winding| > threshold`` (0 when none is inside).
    Returns (depth scalar metres, inside [P] bool). Meaningful for watertight meshes only."""
    w = winding_number(points, vertices, faces, face_mask, tile)
    inside = (jnp.abs(w) > threshold) & point_mask
    d = safe_sqrt(surface_sq_distance(points, vertices, faces, face_mask, tile))
    return jnp.max(jnp.where(inside, d, 0.0), initial=0.0), inside


@functools.partial(jax.jit, static_argnames=("threshold", "tile"))
def penetration_depth_batch(points, point_mask, vertices, faces, face_mask, threshold: float = 0.5,
                            tile: int = DEFAULT_TILE):
    """Batched ``penetration_depth``: [B, P, 3], [B, P], [B, V, 3], [B, F, 3], [B, F] -> ([B], [B, P])."""
    fn = lambda q, qm, v, f, m: penetration_depth(q, qm, v, f, m, threshold, tile)  # noqa: E731
    return jax.vmap(fn)(points, point_mask, vertices, faces, face_mask)
