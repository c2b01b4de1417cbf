"""The small public API for library users and training loops: batched, jittable, differentiable-ish.

>>> import jax, jaxeval
>>> pts, normals = jaxeval.sample_surface(mesh_batch, jax.random.key(0), n=10_000)
>>> metrics = jaxeval.chamfer(pred_points, gt_points)       # dict of [B] arrays, PROTOCOL.md names
>>> al = jaxeval.align(rec_points, gt_points)                # Alignment with [B] leaves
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


@functools.partial(jax.jit, static_argnames=("n", "method", "fps_oversample"))
def sample_surface(mesh: MeshBatch, key, n: int = _sampling.DEFAULT_N_POINTS, method: str = "area",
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


@functools.partial(jax.jit, static_argnames=("taus", "tile", "nn_method"))
def chamfer(pred: PointBatch, gt: PointBatch, taus: Sequence[float] = _chamfer.DEFAULT_TAUS,
            pred_normals=None, gt_normals=None, tile: int = 1024, nn_method: str = "auto") -> dict[str, jax.Array]:
    """Every Chamfer variant of PROTOCOL.md 2 for a batch: pred [B, N, 3], gt [B, M, 3] (metres, masked)
    -> dict of [B] arrays: acc, comp, cd, cd_sq, cd_max, precision/recall/fscore_<t>mm, and
    normal_consistency when both normal sets are given. Finite gradients w.r.t. both point sets.
    ``nn_method``: auto | brute | kdtree (see ``jaxeval.geometry.nn``)."""
    return _chamfer.chamfer(pred.points, pred.mask, gt.points, gt.mask, tuple(taus), pred_normals, gt_normals,
                            tile, nn_method)


def align(rec: PointBatch, gt: PointBatch, rec_vertices: PointBatch | None = None,
          gt_vertices: PointBatch | None = None,
          config: _align.AlignConfig = _align.AlignConfig()) -> _align.Alignment:
    """Similarity alignment y = s R x + t of reconstruction samples to ground-truth samples, batched [B]:
    PCA scale (from vertices when given, else from the samples), super-Fibonacci starts, ICP from all
    starts (coarse-to-fine per ``config``), winner by lowest RMSE. Returns Alignment(scale [B],
    rotation [B, 3, 3], translation [B, 3], rmse [B], start [B], iters [B]).

    Traceable inside the caller's jit/vmap/grad (nearest neighbours then by brute force, the GPU
    path); called eagerly on a CPU it uses the exact k-d tree backend with a host-side ICP loop."""
    if rec_vertices is None or gt_vertices is None:
        config = dataclasses.replace(config, scale_from="samples")
        rv = rvm = gv = gvm = None
    else:
        rv, rvm, gv, gvm = rec_vertices.points, rec_vertices.mask, gt_vertices.points, gt_vertices.mask
    return _align.align(rec.points, rec.mask, gt.points, gt.mask, rv, rvm, gv, gvm, config=config)
