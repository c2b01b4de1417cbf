"""Padded pytrees for point sets and meshes, and host-side builders with size bucketing.

Every array carries its validity mask so that batches of different sizes jit, vmap and shard as one
shape. Conventions: metres, float32 on device, faces index into the same item's vertices, padded
faces point at vertex 0 and are masked out.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def to_device(x, dtype=None) -> jax.Array:
    """Host value -> device array, like ``jnp.asarray(x, dtype)`` but without a compile: since jax
    0.10, ``jnp.asarray`` of a numpy array (and of a dtype change) runs an eager XLA program that is
    compiled once per shape and dtype (``lax.stage``, ~20-40 ms each on the 2-core box; the default
    run compiled 313 of them). ``jax.device_put`` of the host array compiles nothing. Jax arrays and
    tracers, Python scalars (weakly typed) and sequences go through ``jnp.asarray``."""
    if not isinstance(x, (np.ndarray, np.generic)):  # jax arrays, tracers, Python scalars (weak types), lists
        return jnp.asarray(x, dtype)
    return jax.device_put(np.asarray(x, dtype))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PointBatch:
    """points: [..., N, 3] metres; mask: [..., N] bool (True = real point)."""

    points: jax.Array
    mask: jax.Array

    @property
    def count(self) -> jax.Array:
        """[...] number of valid points."""
        return jnp.sum(self.mask, axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MeshBatch:
    """vertices: [..., V, 3] metres; vertex_mask: [..., V]; faces: [..., F, 3] int32; face_mask: [..., F]."""

    vertices: jax.Array
    vertex_mask: jax.Array
    faces: jax.Array
    face_mask: jax.Array


# Face bucket sizes: every mesh's faces are padded up to the next size in this list (vertices: the
# coarser ``COARSE_BUCKETS``), so a dataset compiles once per (vertex bucket, face bucket) pair that
# occurs, a handful of times in all.
DEFAULT_BUCKETS: tuple[int, ...] = tuple(int(1024 * 2 ** (k / 2)) // 256 * 256 for k in range(0, 17))


def pow2_at_least(n: int, lo: int = 1) -> int:
    """The smallest power of two >= max(n, lo) (fixed launch sizes)."""
    return max(int(lo), 1 << max(0, int(n - 1).bit_length()))


# The coarse ladder (16,384, then x4) for padding whose cost is next to nothing, so that few distinct
# shapes (i.e. compiles) occur: vertices (kernels read them through the faces, a gather, or in O(V)
# passes: PCA, a camera transform), and the faces of kernels whose work does not grow with the padding
# (sampling's cumsum, the ray loops that stop after the last real face). Face padding that kernels pay
# for keeps DEFAULT_BUCKETS' finer steps.
COARSE_BUCKETS: tuple[int, ...] = tuple(16384 * 4 ** k for k in range(6))


def vertex_bucket(n: int) -> int:
    """The vertex padding of a mesh with ``n`` vertices (``COARSE_BUCKETS``)."""
    return bucket_size(n, COARSE_BUCKETS)


def bucket_size(n: int, buckets: Sequence[int] = DEFAULT_BUCKETS) -> int:
    """The smallest bucket >= n (n itself rounded up to a multiple of 1024 beyond the largest)."""
    for b in buckets:
        if n <= b:
            return int(b)
    return int(-(-n // 1024) * 1024)


def pad_mesh(vertices: np.ndarray, faces: np.ndarray, v_size: int, f_size: int) -> dict[str, np.ndarray]:
    """Host: one mesh padded to (v_size, f_size); numpy arrays ready to stack."""
    nv, nf = len(vertices), len(faces)
    if nv > v_size or nf > f_size:
        raise ValueError(f"mesh ({nv} vertices, {nf} faces) does not fit bucket ({v_size}, {f_size})")
    v = np.zeros((v_size, 3), np.float32)
    v[:nv] = vertices
    f = np.zeros((f_size, 3), np.int32)
    f[:nf] = faces
    vm = np.zeros(v_size, bool)
    vm[:nv] = True
    fm = np.zeros(f_size, bool)
    fm[:nf] = True
    return {"vertices": v, "vertex_mask": vm, "faces": f, "face_mask": fm}


def mesh_batch(meshes: Sequence, v_size: int | None = None, f_size: int | None = None,
               buckets: Sequence[int] = DEFAULT_BUCKETS) -> MeshBatch:
    """Host: stack trimesh-like meshes (``.vertices``, ``.faces``) into one padded MeshBatch [B, ...].

    Without explicit sizes, pads faces to the ``buckets`` size of the largest mesh and vertices to its
    ``vertex_bucket``."""
    v_size = v_size or vertex_bucket(max(len(m.vertices) for m in meshes))
    f_size = f_size or bucket_size(max(len(m.faces) for m in meshes), buckets)
    items = [pad_mesh(np.asarray(m.vertices), np.asarray(m.faces), v_size, f_size) for m in meshes]
    return MeshBatch(**{k: to_device(np.stack([it[k] for it in items])) for k in items[0]})


def point_batch(clouds: Sequence[np.ndarray], n_size: int | None = None,
                buckets: Sequence[int] = DEFAULT_BUCKETS) -> PointBatch:
    """Host: stack [N_i, 3] point arrays into one padded PointBatch [B, N, 3]."""
    n_size = n_size or bucket_size(max(len(c) for c in clouds), buckets)
    pts = np.zeros((len(clouds), n_size, 3), np.float32)
    mask = np.zeros((len(clouds), n_size), bool)
    for i, c in enumerate(clouds):
        pts[i, : len(c)] = c
        mask[i, : len(c)] = True
    return PointBatch(to_device(pts), to_device(mask))


def bucket_indices(meshes: Sequence, buckets: Sequence[int] = DEFAULT_BUCKETS) -> dict[tuple[int, int], list[int]]:
    """Host: group mesh indices by their (vertex bucket, face bucket): ``vertex_bucket`` and ``buckets``."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i, m in enumerate(meshes):
        key = (vertex_bucket(len(m.vertices)), bucket_size(len(m.faces), buckets))
        groups.setdefault(key, []).append(i)
    return groups
