"""The Chamfer family of PROTOCOL.md section 2 (Occupancy Networks definitions), masked and tiled.

With P the reconstruction samples, G the ground-truth samples and d(x, S) = min_s |x - s|_2:
``acc`` = mean_P d(p, G), ``comp`` = mean_G d(g, P), ``cd`` = (acc + comp) / 2 (the D1 metric),
``cd_sq`` = (mean_P d^2 + mean_G d^2) / 2, ``cd_max`` = max of both directed maxima,
``precision_<t>mm`` / ``recall_<t>mm`` / ``fscore_<t>mm`` at each threshold t, and optionally
``normal_consistency`` = mean of |n . n_nn| both ways. All lengths metres.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from .nn import DEFAULT_TILE, nearest, safe_sqrt

DEFAULT_TAUS: tuple[float, ...] = (0.005, 0.01)


def tau_name(tau: float) -> str:
    """0.005 -> '5mm' (column suffix for F-score thresholds)."""
    mm = tau * 1000.0
    return f"{mm:g}mm"


def _masked_mean(x, mask):
    w = mask.astype(x.dtype)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def chamfer_single(pred, pred_mask, gt, gt_mask, taus: Sequence[float] = DEFAULT_TAUS,
                   pred_normals=None, gt_normals=None, tile: int = DEFAULT_TILE,
                   nn_method: str = "auto") -> dict[str, jax.Array]:
    """pred: [N, 3], pred_mask: [N]; gt: [M, 3], gt_mask: [M] (metres) -> dict of scalars.

    Gradients are finite everywhere (safe sqrt at coincident points)."""
    d2_pg, i_pg = nearest(pred, gt, gt_mask, tile, nn_method)  # [N]
    d2_gp, i_gp = nearest(gt, pred, pred_mask, tile, nn_method)  # [M]
    d_pg, d_gp = safe_sqrt(d2_pg), safe_sqrt(d2_gp)
    acc = _masked_mean(d_pg, pred_mask)
    comp = _masked_mean(d_gp, gt_mask)
    out = {
        "acc": acc,
        "comp": comp,
        "cd": 0.5 * (acc + comp),
        "cd_sq": 0.5 * (_masked_mean(d2_pg, pred_mask) + _masked_mean(d2_gp, gt_mask)),
        "cd_max": jnp.maximum(jnp.max(jnp.where(pred_mask, d_pg, 0.0)), jnp.max(jnp.where(gt_mask, d_gp, 0.0))),
    }
    for tau in taus:
        p = _masked_mean((d_pg < tau).astype(pred.dtype), pred_mask)
        r = _masked_mean((d_gp < tau).astype(pred.dtype), gt_mask)
        name = tau_name(tau)
        out[f"precision_{name}"] = p
        out[f"recall_{name}"] = r
        out[f"fscore_{name}"] = jnp.where(p + r > 0, 2.0 * p * r / jnp.where(p + r > 0, p + r, 1.0), 0.0)
    if pred_normals is not None and gt_normals is not None:
        nc_pg = jnp.abs(jnp.sum(pred_normals * gt_normals[i_pg], -1))
        nc_gp = jnp.abs(jnp.sum(gt_normals * pred_normals[i_gp], -1))
        out["normal_consistency"] = 0.5 * (_masked_mean(nc_pg, pred_mask) + _masked_mean(nc_gp, gt_mask))
    return out


def chamfer(pred, pred_mask, gt, gt_mask, taus: Sequence[float] = DEFAULT_TAUS,
            pred_normals=None, gt_normals=None, tile: int = DEFAULT_TILE,
            nn_method: str = "auto") -> dict[str, jax.Array]:
    """Batched Chamfer family. pred: [B, N, 3], pred_mask: [B, N]; gt: [B, M, 3], gt_mask: [B, M]
    (metres) -> dict of [B] arrays. Jittable (``taus``, ``tile``, ``nn_method`` static); see module
    docstring."""
    fn = lambda p, pm, g, gm, pn, gn: chamfer_single(p, pm, g, gm, taus, pn, gn, tile, nn_method)  # noqa: E731
    return jax.vmap(fn)(pred, pred_mask, gt, gt_mask, pred_normals, gt_normals)
