"""Table-plane fit by RANSAC on a depth image outside the object masks (PROTOCOL.md 0), jitted JAX.

YCB-Video and BOP give no gravity direction: the table plane is the plane with the most depth
pixels within ``inlier_tol`` metres among the background pixels (``labels == 0``, depth > 0);
up = its normal oriented towards the camera (the camera looks down at the table). Points are
back-projected with ``K``, subsampled to a fixed count (``n_points``, uniform over valid pixels, seeded)
so the kernel has one shape per image size, scored against ``n_hypotheses`` planes from random
point triples, and the winner is refined by total least squares on its inliers (``refine`` rounds).

The plane is ``{x : n . x = offset}`` in the camera frame with ``n = up_cam`` and ``offset < 0``
(the camera centre is on the up side).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .render import backproject
from ..types import to_device

HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class PlaneConfig:
    """RANSAC settings (hashable)."""

    n_points: int = 8192  # background points kept (uniform subsample of valid pixels)
    n_hypotheses: int = 512
    inlier_tol: float = 0.01  # metres
    refine: int = 2  # least-squares refinement rounds on the inliers
    min_inliers: int = 200  # below this the fit is reported as failed
    max_depth: float = 5.0  # metres; farther pixels are ignored


def _plane_from(p0, p1, p2):
    n = jnp.cross(p1 - p0, p2 - p0)
    nn = jnp.linalg.norm(n, axis=-1, keepdims=True)
    n = n / jnp.maximum(nn, 1e-12)
    return n, jnp.sum(n * p0, -1), nn[..., 0] > 1e-9


def _refit(points, w):
    """Weighted total least squares plane: points [N, 3], weights [N] -> (n [3], offset)."""
    ws = jnp.maximum(jnp.sum(w), 1e-12)
    c = jnp.sum(points * w[:, None], 0) / ws
    d = points - c
    cov = jnp.einsum("n,ni,nj->ij", w, d, d, precision=HI) / ws
    _, vecs = jnp.linalg.eigh(cov)
    n = vecs[:, 0]
    return n, jnp.dot(n, c, precision=HI)


@functools.partial(jax.jit, static_argnames=("cfg",))
def fit_plane_kernel(depth: jax.Array, valid: jax.Array, K: jax.Array, key: jax.Array, cfg: PlaneConfig):
    """depth [H, W] metres, valid [H, W] bool (background with a reading), K [3, 3], PRNG key ->
    dict(normal [3] pointing to the camera side, offset (metres, n . x = offset on the plane),
    n_inliers (among the subsample), n_valid (valid pixels), rms (metres, inlier residual))."""
    pts = backproject(depth, K)[0]
    ok = valid.reshape(-1) & (depth.reshape(-1) > 0) & (depth.reshape(-1) < cfg.max_depth)
    n_valid = jnp.sum(ok)
    k1, k2 = jax.random.split(key)
    # uniform subsample of valid pixels: top-n of random keys restricted to valid
    r = jnp.where(ok, jax.random.uniform(k1, ok.shape), -1.0)
    _, idx = jax.lax.top_k(r, cfg.n_points)
    sub = pts[idx]
    sub_ok = ok[idx]
    m = jnp.maximum(jnp.sum(sub_ok), 1)
    # hypotheses: triples among the valid subsample (valid ones sort first in top_k)
    tri = jax.random.randint(k2, (cfg.n_hypotheses, 3), 0, m)
    n, off, nondeg = _plane_from(sub[tri[:, 0]], sub[tri[:, 1]], sub[tri[:, 2]])
    res = jnp.abs(jnp.einsum("hk,nk->hn", n, sub, precision=HI) - off[:, None])
    inl = (res < cfg.inlier_tol) & sub_ok[None, :]
    score = jnp.where(nondeg, jnp.sum(inl, 1), -1)
    best = jnp.argmax(score)
    bn, bo = n[best], off[best]
    for _ in range(cfg.refine):
        w = ((jnp.abs(sub @ bn - bo) < cfg.inlier_tol) & sub_ok).astype(sub.dtype)
        bn, bo = _refit(sub, w)
    resid = jnp.abs(jnp.einsum("nk,k->n", sub, bn, precision=HI) - bo)
    w = (resid < cfg.inlier_tol) & sub_ok
    rms = jnp.sqrt(jnp.sum(jnp.where(w, resid ** 2, 0.0)) / jnp.maximum(jnp.sum(w), 1))
    flip = jnp.where(bo > 0, -1.0, 1.0)  # camera (origin) on the up side: offset < 0
    return {"normal": bn * flip, "offset": bo * flip, "n_inliers": jnp.sum(w), "n_valid": n_valid, "rms": rms}


def fit_table_plane(depth: np.ndarray, labels: np.ndarray | None, K: np.ndarray, seed: int = 0,
                    cfg: PlaneConfig = PlaneConfig()) -> dict:
    """Host wrapper: RANSAC table plane from ``depth [H, W]`` metres, ``labels [H, W]`` (0 =
    background; None = every pixel) and ``K [3, 3]``. Returns ``{"status": "ok" | "too_few_points" |
    "too_few_inliers", "up_cam": [3] float64 or None, "offset": float (n . x = offset), "n_inliers",
    "inlier_share" (of the subsample), "rms_m"}``; never raises on bad images."""
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        return {"status": "bad_depth", "up_cam": None, "offset": float("nan"), "n_inliers": 0,
                "inlier_share": 0.0, "rms_m": float("nan")}
    valid = np.isfinite(depth) & (depth > 0)
    if labels is not None:
        valid &= np.asarray(labels) == 0
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    n_pts = int(min(cfg.n_points, depth.size))
    cfg = dataclasses.replace(cfg, n_points=n_pts)
    if valid.sum() < max(3, cfg.min_inliers):
        return {"status": "too_few_points", "up_cam": None, "offset": float("nan"), "n_inliers": 0,
                "inlier_share": 0.0, "rms_m": float("nan")}
    out = jax.device_get(fit_plane_kernel(to_device(depth), to_device(valid), to_device(K, jnp.float32),
                                          jax.random.key(seed), cfg))
    n = np.asarray(out["normal"], np.float64)
    n /= np.linalg.norm(n)
    n_in = int(out["n_inliers"])
    n_sub = min(int(out["n_valid"]), n_pts)
    status = "ok" if n_in >= cfg.min_inliers and np.all(np.isfinite(n)) else "too_few_inliers"
    return {"status": status, "up_cam": n if status == "ok" else None, "offset": float(out["offset"]),
            "n_inliers": n_in, "inlier_share": n_in / max(n_sub, 1), "rms_m": float(out["rms"])}


def table_up(depth: np.ndarray | None, labels: np.ndarray | None, K: np.ndarray | None, seed: int = 0,
             cfg: PlaneConfig = PlaneConfig()) -> tuple[np.ndarray | None, dict]:
    """For dataset loaders: ``(up_cam [3] or None, table_plane meta)`` from one frame; never raises.
    The meta (stored as ``Scene.meta["table_plane"]``) holds ``status``, ``offset`` (the plane is
    ``up_cam . x = offset``, metres, camera frame), ``n_inliers``, ``inlier_share`` and ``rms_m``."""
    if depth is None or K is None:
        return None, {"status": "no_depth"}
    try:
        r = fit_table_plane(depth, labels, K, seed=seed, cfg=cfg)
    except Exception as exc:  # noqa: BLE001 - a loader must not fail on a bad frame
        return None, {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
    up = r.pop("up_cam")
    return up, r
