"""Batched ray-mesh intersection over padded triangle meshes and antipodal grasp candidates (pure JAX).

Kernels (no I/O; host code pads the meshes, see ``jaxeval.metrics.grasp``):

- ``first_hit(origins, dirs, tris, face_mask, t_min, t_max, tile)``: the nearest intersection of each
  ray with one padded mesh (Moller-Trumbore, two-sided), a loop over tiles of ``tile`` faces (memory
  stays [R, tile]) that stops after the last valid face, so padding costs nothing.
  ``first_hit_batched`` vmaps it over a leading mesh axis.
- ``antipodal_candidates(key, tris, face_mask, n, ...)``: PROTOCOL.md 7 sampling on one mesh:
  ``n`` area-uniform surface points, the approach into the surface along the inward normal jittered
  inside a cone of ``cone_rad`` (uniform solid angle), the second contact the first hit of that ray
  (its exit through the mesh), width and both friction-cone tests, a random roll offset and a depth
  jitter per candidate. Seeded: the same key gives the same candidates.

Units: metres; triangles ``tris [F, 3, 3]`` (face, corner, xyz), outward normals from the winding
(counter-clockwise seen from outside). Float32 on device; ``tests/test_raycast.py`` checks against
Embree (trimesh ``ray_pyembree``) on real YCB meshes.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .sampling import sample_surface_single

DEFAULT_TILE = 256


def pad_tiles(tris, face_mask, tile: int):
    """tris [F, 3, 3], face_mask [F] -> ([T, tile, 3, 3], [T, tile], T): padded with masked copies of
    the first triangle to a whole number of tiles (fixed shapes for a scan over tiles)."""
    f = tris.shape[0]
    n_t = -(-f // tile)
    pad = n_t * tile - f
    if pad:
        tris = jnp.concatenate([tris, jnp.broadcast_to(tris[:1], (pad, 3, 3))], 0)
        face_mask = jnp.concatenate([face_mask, jnp.zeros((pad,), bool)], 0)
    return tris.reshape(n_t, tile, 3, 3), face_mask.reshape(n_t, tile), n_t


def _cross(a, b):
    """Cross product over the last axis written out (jnp.cross on broadcast [R, 1, 3] x [1, T, 3]
    operands was miscompiled by XLA:CPU in jax 0.10.2: wrong t for ~10% of rays at T >= 256)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _mt(o, d, tri, eps):
    """Ray-triangle intersection for rays o, d [R, 3] against triangles tri [T, 3, 3] -> t [R, T]
    (inf = miss): plane hit t = ((v0 - o) . N) / (d . N) with N = e1 x e2 per triangle, then the hit
    point inside all three edges (signed areas against N, boundary included). Same verdicts as
    Moller-Trumbore; written in this form because XLA:CPU (jax 0.10.2) miscompiled the fused
    Moller-Trumbore expression (wrong t for ~10% of rays at tiles >= 256 faces)."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    n = _cross(v1 - v0, v2 - v0)  # [T, 3]
    denom = jnp.sum(d[:, None, :] * n[None], -1)  # [R, T] (no matmul: TF32 on GPUs)
    ok = jnp.abs(denom) > eps
    num = jnp.sum((v0[None] - o[:, None, :]) * n[None], -1)
    t = num / jnp.where(ok, denom, 1.0)
    p = o[:, None, :] + t[..., None] * d[:, None, :]  # [R, T, 3]
    inside = jnp.ones(t.shape, bool)
    for a, b in ((v0, v1), (v1, v2), (v2, v0)):
        c = _cross(jnp.broadcast_to(b - a, p.shape), p - a[None])
        inside &= jnp.sum(c * n[None], -1) >= 0.0
    return jnp.where(ok & inside, t, jnp.inf)


@functools.partial(jax.jit, static_argnames=("tile",))
def first_hit(origins, dirs, tris, face_mask, t_min=0.0, t_max=jnp.inf, tile: int = DEFAULT_TILE):
    """origins, dirs: [R, 3] (dirs need not be unit: t is in units of |dir|); tris: [F, 3, 3];
    face_mask: [F] bool -> (t [R] (inf where nothing is hit in (t_min, t_max)), face [R] int32, -1 on a miss).

    Two-sided: a triangle is hit from either side. Determinant threshold 1e-12 (m^2 scale edges).

    The loop runs over the tiles up to the last valid face only (a dynamic trip count), so a mesh
    padded to a coarse capacity costs what its own faces cost: callers pad to few sizes (one compile
    each) without paying for the padding. Skipped tiles hold no valid face, so the answer is the
    full loop's, bit for bit."""
    tt, mm, _ = pad_tiles(tris, face_mask, tile)
    r = origins.shape[0]
    last = jnp.max(jnp.where(face_mask, jnp.arange(face_mask.shape[0], dtype=jnp.int32), -1))
    n_live = (last + tile) // tile  # tiles up to and including the last valid face (0 if none)

    def body(k, carry):
        best_t, best_f = carry
        tri = jax.lax.dynamic_index_in_dim(tt, k, keepdims=False)
        m = jax.lax.dynamic_index_in_dim(mm, k, keepdims=False)
        t = _mt(origins, dirs, tri, 1e-18)
        t = jnp.where(m[None] & (t > t_min) & (t < t_max), t, jnp.inf)
        tj = jnp.min(t, axis=1)
        j = jnp.argmin(t, axis=1)
        better = tj < best_t
        return jnp.where(better, tj, best_t), jnp.where(better, k * tile + j.astype(jnp.int32), best_f)

    init = (jnp.full((r,), jnp.inf, origins.dtype), jnp.full((r,), -1, jnp.int32))
    return jax.lax.fori_loop(0, n_live, body, init)


def first_hit_batched(origins, dirs, tris, face_mask, t_min=0.0, t_max=jnp.inf, tile: int = DEFAULT_TILE):
    """Batched over meshes: origins, dirs [B, R, 3]; tris [B, F, 3, 3]; face_mask [B, F] -> t, face [B, R]."""
    return jax.vmap(lambda o, d, tr, m: first_hit(o, d, tr, m, t_min, t_max, tile))(origins, dirs, tris, face_mask)


def face_normals(tris):
    """tris [..., F, 3, 3] -> unit normals [..., F, 3] from the winding (zero for degenerate faces); works
    on numpy (host callers: nothing to compile) or jax arrays."""
    xp = np if isinstance(tris, np.ndarray) else jnp
    c = xp.cross(tris[..., 1, :] - tris[..., 0, :], tris[..., 2, :] - tris[..., 0, :])
    n = xp.linalg.norm(c, axis=-1, keepdims=True)
    return c / xp.where(n > 0, n, 1.0)


def _perp_basis(a):
    """a [..., 3] unit -> (u, v) [..., 3] unit, with (a, u, v) right-handed orthonormal."""
    h = jnp.where(jnp.abs(a[..., :1]) < 0.9, jnp.array([1.0, 0.0, 0.0], a.dtype), jnp.array([0.0, 1.0, 0.0], a.dtype))
    u = jnp.cross(a, h)
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    return u, jnp.cross(a, u)


@functools.partial(jax.jit, static_argnames=("n", "tile"))
def antipodal_candidates(key, tris, face_mask, n: int, cone_rad: float, depth_jitter: float, max_width: float,
                         friction_deg: float, t_min: float = 1e-4, tile: int = DEFAULT_TILE):
    """Antipodal grasp candidates on one padded mesh (PROTOCOL.md 7).

    key: PRNG key; tris [F, 3, 3] metres; face_mask [F]. Returns a dict of [n] / [n, 3] arrays:
    ``p1``/``p2`` contacts (p2 = exit of the ray from p1 along ``axis``), ``axis`` unit (p1 -> p2,
    the closing direction of the finger at p1), ``n1``/``n2`` outward face normals at the contacts,
    ``width`` = |p2 - p1|, ``roll0`` [n] radians (first roll of the approach about the axis),
    ``depth`` [n] metres (offset of the fingertip contact along the approach, uniform in
    [-depth_jitter, depth_jitter]), and ``valid`` [n] bool = hit, 0 < width < max_width and both
    normals within ``friction_deg`` of the axis. Invalid rows are kept (masked), never dropped."""
    k_s, k_c, k_a, k_r, k_d = jax.random.split(key, 5)
    areas_ok = face_mask
    pts, nrm, ok_mesh = sample_surface_single(k_s, tris.reshape(-1, 3), jnp.arange(tris.shape[0] * 3).reshape(-1, 3),
                                              areas_ok, n)
    inward = -nrm
    # uniform direction in the cone of half-angle cone_rad about the inward normal
    cos_t = 1.0 - jax.random.uniform(k_c, (n,), tris.dtype) * (1.0 - jnp.cos(cone_rad))
    sin_t = jnp.sqrt(jnp.clip(1.0 - cos_t ** 2, 0.0, 1.0))
    phi = jax.random.uniform(k_a, (n,), tris.dtype) * 2 * jnp.pi
    u, v = _perp_basis(inward)
    axis = cos_t[:, None] * inward + sin_t[:, None] * (jnp.cos(phi)[:, None] * u + jnp.sin(phi)[:, None] * v)
    t, f = first_hit(pts, axis, tris, face_mask, t_min, jnp.inf, tile)
    hit = jnp.isfinite(t) & (f >= 0)
    p2 = pts + jnp.where(hit, t, 0.0)[:, None] * axis
    n2 = face_normals(tris)[jnp.clip(f, 0)]
    cos_f = jnp.cos(jnp.deg2rad(friction_deg))
    c1 = jnp.sum(-nrm * axis, -1)  # finger 1 pushes along +axis against the outward normal n1
    c2 = jnp.sum(n2 * axis, -1)  # finger 2 pushes along -axis against n2
    width = jnp.where(hit, t, jnp.inf)
    valid = ok_mesh & hit & (width < max_width) & (c1 >= cos_f) & (c2 >= cos_f)
    roll0 = jax.random.uniform(k_r, (n,), tris.dtype) * 2 * jnp.pi
    depth = (jax.random.uniform(k_d, (n,), tris.dtype) * 2.0 - 1.0) * depth_jitter
    return {"p1": pts, "p2": p2, "axis": axis, "n1": nrm, "n2": n2, "width": width, "roll0": roll0,
            "depth": depth, "valid": valid}


def grasp_frames(p1, p2, axis, roll, depth):
    """Grasp frames: contacts p1, p2 [..., 3], axis [..., 3] unit, roll [...] radians, depth [...] metres
    -> (R [..., 3, 3] columns (x = axis, y, z = approach), t [..., 3]): the hand's TCP (midway between
    the fingertip pads) sits at the contacts' midpoint moved by ``depth`` along the approach."""
    u, v = _perp_basis(axis)
    c, s = jnp.cos(roll)[..., None], jnp.sin(roll)[..., None]
    z = c * u + s * v
    y = jnp.cross(z, axis)
    R = jnp.stack([axis, y, z], -1)
    t = 0.5 * (p1 + p2) + depth[..., None] * z
    return R, t
