"""Differentiable pieces of jaxeval's metrics for training loops (pure JAX, jittable, any float dtype).

- ``chamfer_loss(pred, gt, pred_mask, gt_mask, variant)``: the Chamfer family of PROTOCOL.md 2 as a
  scalar loss (``cd`` = (acc + comp) / 2 unsquared, the D1 metric; ``cd_sq``; ``acc``; ``comp``),
  masked, batched over leading axes by ``jax.vmap``. Exact nearest neighbours (tiled brute force,
  no host callback), so it runs under ``jit``/``grad`` on any backend.
- ``centred_chamfer_loss``: the same after moving each set's masked centroid to the origin and, with
  ``scale=True``, dividing each set by its RMS radius: exactly invariant to translation (and scale)
  of ``pred``. It is *not* rotation invariant: a soft rotation-invariant Chamfer would need the
  alignment's optimum inside the loss (512-start ICP), which jaxeval does not differentiate; align
  first (``jaxeval.align``) and use ``chamfer_loss`` on the aligned points instead.
- ``penetration_loss(points, point_mask, vertices, faces, face_mask)``: D2's containment test made
  smooth: mean over ``points`` of ``clip(|w|, 0, 1) x d`` with ``w`` the generalised winding number
  of the other (closed) mesh and ``d`` the exact distance to its surface; zero for points outside,
  growing with depth inside, continuous across the surface (``d = 0`` there).
- ``tilt_loss`` / ``make_tilt_problem``: D3's short-horizon MJX tilt loss (``jaxeval.physics.loss``).
  Its first reverse-mode compile takes minutes on a CPU (measured ~90 s for 10 steps on 2 cores).

Degenerate inputs (tested):
- coincident points (``pred == gt``): loss 0 and gradient exactly 0 (safe square root), never NaN;
- an empty mask on either side: ``chamfer_loss`` is 0 with a zero gradient (nothing to match: callers
  that need to know use ``valid_pair(pred_mask, gt_mask)``); a direction whose *query* set is empty
  contributes 0 (``acc`` with no pred points is 0);
- ``penetration_loss`` with no valid point or no valid face: 0; a point exactly on a vertex: finite.
Shapes: pred [N, 3], gt [M, 3] metres; masks [N], [M] bool (None: all valid).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .geometry.nn import nearest, safe_sqrt
from .geometry.winding import surface_sq_distance, winding_number
from .types import to_device

VARIANTS = ("cd", "cd_sq", "acc", "comp")


def _mask(x, m):
    return jnp.ones(x.shape[0], bool) if m is None else to_device(m, bool)


def _directed(query, q_mask, ref, r_mask, tile: int):
    """Squared distance of each query point to its nearest valid reference point, 0 where the
    reference set is empty or the query is masked: [N]."""
    d2, _ = nearest(query, ref, r_mask, tile, "brute")
    has_ref = jnp.any(r_mask)
    return jnp.where(q_mask & has_ref, d2, 0.0)


def _mean(x, m):
    w = m.astype(x.dtype)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def valid_pair(pred_mask, gt_mask) -> jax.Array:
    """True when both sets hold at least one valid point (the loss means something)."""
    return jnp.any(pred_mask) & jnp.any(gt_mask)


def chamfer_loss(pred, gt, pred_mask=None, gt_mask=None, variant: str = "cd", tile: int = 1024) -> jax.Array:
    """Scalar Chamfer loss between pred [N, 3] and gt [M, 3] (metres; masks [N], [M]).

    ``variant``: ``cd`` (the D1 metric), ``cd_sq`` (mean squared distances, halved sum), ``acc``
    (pred -> gt), ``comp`` (gt -> pred). Equal to ``jaxeval.chamfer``'s column of the same name on
    non-degenerate inputs; see the module docstring for empty masks and coincident points."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown Chamfer variant {variant!r} (one of {VARIANTS})")
    pm, gm = _mask(pred, pred_mask), _mask(gt, gt_mask)
    both = valid_pair(pm, gm)
    d2_pg = _directed(pred, pm, gt, gm, tile)
    d2_gp = _directed(gt, gm, pred, pm, tile)
    if variant == "cd_sq":
        val = 0.5 * (_mean(d2_pg, pm) + _mean(d2_gp, gm))
    else:
        acc, comp = _mean(safe_sqrt(d2_pg), pm), _mean(safe_sqrt(d2_gp), gm)
        val = {"cd": 0.5 * (acc + comp), "acc": acc, "comp": comp}[variant]
    return jnp.where(both, val, 0.0)


def _normalise(x, m, scale: bool):
    w = m.astype(x.dtype)[:, None]
    c = jnp.sum(x * w, 0) / jnp.maximum(jnp.sum(w), 1.0)
    y = (x - c) * w
    if scale:
        r2 = jnp.sum(y * y) / jnp.maximum(jnp.sum(w), 1.0)
        y = y / safe_sqrt(jnp.where(r2 > 0, r2, 1.0))
    return y


def centred_chamfer_loss(pred, gt, pred_mask=None, gt_mask=None, variant: str = "cd", scale: bool = False,
                         tile: int = 1024) -> jax.Array:
    """``chamfer_loss`` after centring each set on its masked centroid; with ``scale`` each set is also
    divided by its RMS radius about the centroid and the loss multiplied back by gt's radius (so it
    stays in metres, m^2 for ``cd_sq``). Invariant to translating (and scaling) ``pred``; not to
    rotating it."""
    pm, gm = _mask(pred, pred_mask), _mask(gt, gt_mask)
    p, g = _normalise(pred, pm, scale), _normalise(gt, gm, scale)
    val = chamfer_loss(p, g, pm, gm, variant, tile)
    if scale:  # back to metres at gt's size
        w = gm.astype(gt.dtype)[:, None]
        c = jnp.sum(gt * w, 0) / jnp.maximum(jnp.sum(w), 1.0)
        r = safe_sqrt(jnp.sum(((gt - c) * w) ** 2) / jnp.maximum(jnp.sum(w), 1.0))
        val = val * (r * r if variant == "cd_sq" else r)
    return val


def penetration_loss(points, point_mask, vertices, faces, face_mask, tile: int = 256) -> jax.Array:
    """Mean over valid ``points`` [P, 3] of ``clip(|w|, 0, 1) x d``: ``w`` the winding number of the
    mesh (``vertices`` [V, 3], ``faces`` [F, 3] int32, ``face_mask`` [F]; closed and consistently
    oriented for the value to mean "inside"), ``d`` the exact distance to its surface (metres).
    Differentiable in the points and in the mesh vertices through ``d`` (``w`` carries no gradient:
    for a closed mesh it is constant off the surface); 0 when nothing is inside."""
    pm = _mask(points, point_mask)
    fm = to_device(face_mask, bool)
    # for a closed mesh w is piecewise constant (zero derivative off the surface); carrying no
    # gradient through it loses nothing and avoids atan2(0, 0) at a point on a vertex
    w = jax.lax.stop_gradient(winding_number(points, vertices, faces, fm, tile))
    d2 = surface_sq_distance(points, vertices, faces, fm, tile)
    d = safe_sqrt(jnp.where(jnp.isfinite(d2), d2, 0.0))
    inside = jnp.clip(jnp.abs(w), 0.0, 1.0)
    val = _mean(inside * d, pm)
    return jnp.where(jnp.any(pm) & jnp.any(fm), val, 0.0)


def tilt_loss(vertices, problem):
    """D3's short-horizon tilt loss (``jaxeval.physics.loss.tilt_loss``): hull ``vertices``
    [maxhullvert, 3] (object frame, metres) for a ``make_tilt_problem`` problem -> scalar >= 0."""
    from .physics.loss import tilt_loss as _tilt

    return _tilt(vertices, problem)


def make_tilt_problem(*args, **kwargs):
    """``jaxeval.physics.loss.make_tilt_problem`` (the problem is fixed; the vertices are the variable)."""
    from .physics.loss import make_tilt_problem as _make

    return _make(*args, **kwargs)


__all__ = [
    "VARIANTS",
    "centred_chamfer_loss",
    "chamfer_loss",
    "make_tilt_problem",
    "penetration_loss",
    "tilt_loss",
    "valid_pair",
]
