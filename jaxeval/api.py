"""The small public API for library users and training loops: batched, jittable, differentiable-ish.

>>> import jax, jaxeval
>>> pts, normals = jaxeval.sample_surface(mesh_batch, jax.random.key(0), n=10_000)
>>> metrics = jaxeval.chamfer(pred_points, gt_points)       # dict of [B] arrays, PROTOCOL.md names
>>> al = jaxeval.align(rec_points, gt_points)                # Alignment with [B] leaves

Every entry point takes the padded pytrees (``PointBatch``, ``MeshBatch``) or plain arrays: points
``[N, 3]`` or ``[B, N, 3]`` with optional ``lengths [B]`` (valid prefix) or ``mask [B, N]``, as
PyTorch3D's ``chamfer_distance`` does; meshes as a ``(vertices, faces)`` pair or a trimesh. Unbatched
inputs give unbatched outputs.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp

from .geometry import align as _align
from .geometry import chamfer as _chamfer
from .geometry import sampling as _sampling
from .types import MeshBatch, PointBatch
from .types import to_device


def as_points(x, lengths=None, mask=None) -> tuple[PointBatch, bool]:
    """(PointBatch [B, N, 3], whether the input was unbatched) from a PointBatch or a plain array
    ``[N, 3]`` / ``[B, N, 3]`` with optional ``lengths [B]`` or ``mask [B, N]``."""
    if isinstance(x, PointBatch):
        return x, False
    pts = to_device(x)
    if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
        raise ValueError(f"points must be [N, 3] or [B, N, 3], got shape {tuple(pts.shape)}")
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    if mask is not None:
        m = to_device(mask, bool)
        m = m[None] if m.ndim == 1 else m
    elif lengths is not None:
        m = jnp.arange(pts.shape[1])[None, :] < jnp.reshape(to_device(lengths), (-1, 1))
    else:
        m = jnp.ones(pts.shape[:2], bool)
    return PointBatch(pts, jnp.broadcast_to(m, pts.shape[:2])), single


def as_meshes(mesh, buckets=None) -> tuple[MeshBatch, bool]:
    """(MeshBatch, unbatched) from a MeshBatch, a ``(vertices, faces)`` pair ([V, 3]/[F, 3] or batched)
    or a trimesh (host; padded to ``buckets``, default ``types.DEFAULT_BUCKETS``)."""
    if isinstance(mesh, MeshBatch):
        return mesh, False
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        from .types import DEFAULT_BUCKETS, mesh_batch

        return mesh_batch([mesh], buckets=buckets or DEFAULT_BUCKETS), True
    v, f = mesh
    v, f = to_device(v), to_device(f, jnp.int32)
    single = v.ndim == 2
    if single:
        v, f = v[None], f[None]
    return MeshBatch(v, jnp.ones(v.shape[:2], bool), f, jnp.ones(f.shape[:2], bool)), single


def _unbatch(tree, single: bool):
    return jax.tree_util.tree_map(lambda a: a[0], tree) if single else tree


def sample_surface(mesh, key, n: int = _sampling.DEFAULT_N_POINTS, method: str = "area",
                   fps_oversample: int = 4):
    """Uniform-by-area surface samples of meshes (a padded ``MeshBatch`` [B, ...], a ``(vertices,
    faces)`` pair or a trimesh). Returns (PointBatch points [B, n, 3] metres with mask [B, n] False for
    meshes without area, normals [B, n, 3]); unbatched for an unbatched mesh."""
    from .metrics.accuracy import SAMPLE_BUCKETS

    mb, single = as_meshes(mesh, SAMPLE_BUCKETS)  # coarse padding: sampling's cost barely depends on it
    return _unbatch(_sample_surface(mb, key, n, method, fps_oversample), single)


@functools.partial(jax.jit, static_argnames=("n", "method", "fps_oversample"))
def _sample_surface(mesh: MeshBatch, key, n: int = _sampling.DEFAULT_N_POINTS, method: str = "area",
                   fps_oversample: int = 4) -> tuple[PointBatch, jax.Array]:
    """Uniform-by-area surface samples of a padded mesh batch [B, ...] (seeded by ``key``, split per item).

    method "area": faces by area, uniform barycentric coordinates; "fps": farthest-point subsampling of
    ``fps_oversample * n`` area samples. Returns (PointBatch points [B, n, 3] metres with mask [B, n]
    False for meshes without area, normals [B, n, 3])."""
    keys = jax.random.split(key, mesh.vertices.shape[0])
    m = n * fps_oversample if method == "fps" else n
    pts, nrm, ok = _sampling.sample_surface(keys, mesh.vertices, mesh.faces, mesh.face_mask, m)
    if method == "fps":
        idx = jax.vmap(lambda p: _sampling.farthest_point_sampling(p, jnp.ones(p.shape[0], bool), n))(pts)
        pts = jnp.take_along_axis(pts, idx[..., None], axis=1)
        nrm = jnp.take_along_axis(nrm, idx[..., None], axis=1)
    elif method != "area":
        raise ValueError(f"unknown sampling method {method!r} (area | fps)")
    return PointBatch(pts, jnp.broadcast_to(ok[:, None], pts.shape[:2])), nrm


def chamfer(pred, gt, taus: Sequence[float] = _chamfer.DEFAULT_TAUS, pred_normals=None, gt_normals=None,
            tile: int = 1024, nn_method: str = "auto", *, pred_lengths=None, gt_lengths=None, pred_mask=None,
            gt_mask=None) -> dict[str, jax.Array]:
    """Every Chamfer variant of PROTOCOL.md 2: pred [B, N, 3] (or [N, 3]), gt [B, M, 3] (metres;
    PointBatch or plain arrays with optional lengths/masks) -> dict of [B] arrays (scalars for unbatched
    inputs): acc, comp, cd, cd_sq, cd_max, precision/recall/fscore_<t>mm, and normal_consistency when
    both normal sets are given. Finite gradients w.r.t. both point sets.
    ``nn_method``: auto | brute | kdtree (see ``jaxeval.geometry.nn``)."""
    p, sp = as_points(pred, pred_lengths, pred_mask)
    g, sg = as_points(gt, gt_lengths, gt_mask)
    if pred_normals is not None and jnp.ndim(pred_normals) == 2:
        pred_normals = to_device(pred_normals)[None]
    if gt_normals is not None and jnp.ndim(gt_normals) == 2:
        gt_normals = to_device(gt_normals)[None]
    return _unbatch(_chamfer_jit(p, g, tuple(float(t) for t in taus), pred_normals, gt_normals, tile, nn_method),
                    sp and sg)


@functools.partial(jax.jit, static_argnames=("taus", "tile", "nn_method"))
def _chamfer_jit(pred: PointBatch, gt: PointBatch, taus, pred_normals, gt_normals, tile: int, nn_method: str):
    return _chamfer.chamfer(pred.points, pred.mask, gt.points, gt.mask, tuple(taus), pred_normals, gt_normals,
                            tile, nn_method)


def align(rec, gt, rec_vertices=None, gt_vertices=None,
          config: _align.AlignConfig = _align.AlignConfig()) -> _align.Alignment:
    """Similarity alignment y = s R x + t of reconstruction samples to ground-truth samples, batched [B]:
    PCA scale (from vertices when given, else from the samples), super-Fibonacci starts, ICP from all
    starts (by default every start at full resolution to convergence, the paper's procedure;
    ``AlignConfig.coarse_to_fine()`` for the pruned schedule), winner by lowest RMSE. Returns Alignment(scale [B],
    rotation [B, 3, 3], translation [B, 3], rmse [B], start [B], iters [B]).

    Traceable inside the caller's jit/vmap/grad (nearest neighbours then by brute force, the GPU
    path); called eagerly on a CPU it uses the exact k-d tree backend with a host-side ICP loop.
    Plain arrays ([N, 3] or [B, N, 3]) work as for ``chamfer``; unbatched inputs give an unbatched result."""
    rec, single = as_points(rec)
    gt, _ = as_points(gt)
    if rec_vertices is not None:
        rec_vertices = as_points(rec_vertices)[0]
    if gt_vertices is not None:
        gt_vertices = as_points(gt_vertices)[0]
    return _unbatch(_align_batch(rec, gt, rec_vertices, gt_vertices, config), single)


def _align_batch(rec: PointBatch, gt: PointBatch, rec_vertices, gt_vertices, config) -> _align.Alignment:
    if rec_vertices is None or gt_vertices is None:
        config = dataclasses.replace(config, scale_from="samples")
        rv = rvm = gv = gvm = None
    else:
        rv, rvm, gv, gvm = rec_vertices.points, rec_vertices.mask, gt_vertices.points, gt_vertices.mask
    return _align.align(rec.points, rec.mask, gt.points, gt.mask, rv, rvm, gv, gvm, config=config)
