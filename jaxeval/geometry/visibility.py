"""Visibility classes of surface points under the true camera (PROTOCOL.md 6), jitted, padded.

A surface sample ``p`` (camera frame, metres; OpenCV camera, pixel centres at integer coordinates as
in ``render.py``) with outward normal ``n`` gets one class:

- ``OUTSIDE``: it projects outside the image (or lies behind the near plane);
- ``SELF_OCCLUDED``: another part of its own surface is nearer along its ray (back side, or a
  concave part such as a mug body behind its handle);
- ``OCCLUDED``: it passes the self-visibility test but the dataset's visible mask does not contain its
  pixel: another object (or the table) hides it;
- ``VISIBLE``: self-visible and inside the visible mask;
- ``INVALID``: a padded or invalid sample.

Self-visibility, two rules (``self_visible_depth`` / ``self_visible_splat``):

1. *Rendered depth* (exact, used whenever the mesh is known, e.g. the ground truth): render the object
   alone (``render.py``) and call ``p`` self-visible iff ``z_p <= D(pixel(p)) + tol``. The point lies up
   to half a pixel diagonal (0.71 px) from the centre of its nearest pixel, so on a surface inclined by
   ``theta`` to the viewing ray the rendered depth may differ by ``0.71 px * z / f * tan(theta)``;
   ``tol = tol_abs + 0.71 * (z / f) * min(tan(theta), max_slope)``. A pixel whose centre misses the
   mesh (the point sits on the silhouette) falls back to the normal test below.
2. *Point z-buffer* (for a point cloud under a moving transform, e.g. the reconstruction inside
   masked ICP, where rendering a mesh per start and iteration is too costly). A per-pixel z-buffer of
   the samples has holes: 10k samples on an object covering 5-20k pixels leave most pixels of the
   front surface without a sample, so back points in those pixels would look visible. Two measures:
   (a) *back-face culling*: with outward normals, ``n . p >= 0`` (facing away) is self-occluded; on a
   closed surface every such point is behind a front-facing one, so holes no longer matter for the
   back side; (b) *splatting by density*: the z-buffer is built over cells of
   ``splat x`` the mean sample spacing in pixels (``spacing = sqrt(area / n)`` metres, times
   ``f / z``), so a front part (the handle) leaves a sample in every cell it covers and hides what is
   behind it. A front-facing point is self-visible iff its depth is within ``tol`` of its cell's
   nearest front-facing sample, ``tol = tol_abs + sqrt(2) * cell_m * min(tan(theta), max_slope)``
   (the depth spread of one smooth patch across the cell diagonal at its own slope). Without normals
   the z-buffer holds every sample and is min-filtered over 3x3 cells (filling holes), with the slope
   taken as 45 degrees. The grid (``grid x grid`` cells) covers a crop box (the projection of the
   points, or the visible mask's box when only mask pixels matter); when the crop is larger than
   ``grid`` density cells the cells grow to ``extent / grid`` pixels.

Mask test: the visible mask is given as a code image (``mask_code``: 1 = this object's visible
pixel, 2 = another object's pixel / occluder, 0 = background that hides nothing). A point is in its
mask when its nearest pixel is 1, or when its nearest pixel is background (0) and one of the 2x2
pixels around it is 1: at the object's own silhouette the nearest pixel centre may miss the object,
but background cannot occlude, so the point is not counted as hidden there. A plain boolean mask
(everything outside is an occluder) is ``mask_code = where(mask, 1, 2)``.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .render import NEAR, project  # noqa: F401  (project: the pinhole projection shared with the renderer)

HI = jax.lax.Precision.HIGHEST

VISIBLE, OCCLUDED, SELF_OCCLUDED, OUTSIDE, INVALID = 0, 1, 2, 3, 4
CLASS_NAMES = ("visible", "occluded_by_others", "self_occluded", "outside_image", "invalid")
OWN, OTHER, BACKGROUND = 1, 2, 0  # mask codes


@dataclasses.dataclass(frozen=True)
class VisibilityConfig:
    """Static visibility settings (hashable)."""

    grid: int = 64  # z-buffer cells per side of the crop (point z-buffer)
    splat: float = 1.5  # z-buffer cell size in units of the mean sample spacing (pixels)
    tol_abs: float = 0.002  # metres: point z-buffer depth tolerance on top of the slope term
    depth_tol_abs: float = 0.0005  # metres: rendered-depth rule tolerance on top of the slope term
    max_slope: float = 8.0  # cap on tan(angle between normal and viewing ray) in the tolerance
    use_normals: bool = True  # back-face culling with outward normals (point z-buffer and fallback)
    disc_cell: float = 0.75  # disc z-buffer (visible_under): cell size in units of the sample spacing (pixels)
    disc_radius: float = 1.0  # disc z-buffer: splat radius in units of the sample spacing (pixels)
    disc_slope: float = 3.0  # disc z-buffer: cap on tan(normal, ray) when moving a depth along a tangent plane
    disc_grid: int = 96  # disc z-buffer cells per side of the crop
    disc_fill: float = 4.0  # disc z-buffer hole test: hidden if deeper than the nearest depth within
    # disc_window cells by more than tol_abs + disc_fill x the spacing (0 = off)
    disc_window: int = 3
    icp_background_counts: bool = True  # visible_under: a self-visible point over background (code 0)
    # counts as visible (nothing can hide it there, so it must match), only occluder pixels hide


def to_camera(points, pose):
    """points [..., N, 3] object frame, pose [..., 4, 4] object-to-camera -> [..., N, 3] camera frame."""
    return jnp.einsum("...ij,...nj->...ni", pose[..., :3, :3], points, precision=HI) + pose[..., None, :3, 3]


def rotate(vectors, rotation):
    """vectors [..., N, 3], rotation [..., 3, 3] -> [..., N, 3]."""
    return jnp.einsum("...ij,...nj->...ni", rotation, vectors, precision=HI)



def in_image(u, v, z, width: int, height: int):
    """[N] bool: nearest pixel inside the image and in front of the near plane."""
    return (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5) & (z > NEAR)


def _nearest_pixel(u, v, width, height):
    iu = jnp.clip(jnp.round(u), 0, width - 1).astype(jnp.int32)
    iv = jnp.clip(jnp.round(v), 0, height - 1).astype(jnp.int32)
    return iu, iv


def _slope_tan(points_cam, normals_cam, max_slope):
    """[N] tan of the angle between the surface normal and the viewing ray, capped at max_slope."""
    ray = points_cam / jnp.maximum(jnp.linalg.norm(points_cam, axis=-1, keepdims=True), 1e-12)
    c = jnp.abs(jnp.sum(ray * normals_cam, -1))
    c = jnp.clip(c, 1.0 / math.sqrt(1.0 + max_slope ** 2), 1.0)
    return jnp.sqrt(jnp.maximum(1.0 - c * c, 0.0)) / c


def front_facing(points_cam, normals_cam):
    """[N] bool: the outward normal points towards the camera (n . p < 0); zero normals count as front."""
    return jnp.sum(points_cam * normals_cam, -1) <= 0.0


def in_mask(u, v, inside, mask_code):
    """[N] bool mask test (module docstring): nearest pixel own, or background next to an own pixel."""
    h, w = mask_code.shape
    iu, iv = _nearest_pixel(u, v, w, h)
    code = mask_code[iv, iu]
    fu = jnp.clip(jnp.floor(u), 0, w - 1).astype(jnp.int32)
    fv = jnp.clip(jnp.floor(v), 0, h - 1).astype(jnp.int32)
    cu = jnp.minimum(fu + 1, w - 1)
    cv = jnp.minimum(fv + 1, h - 1)
    any_own = ((mask_code[fv, fu] == OWN) | (mask_code[fv, cu] == OWN) | (mask_code[cv, fu] == OWN)
               | (mask_code[cv, cu] == OWN))
    return inside & ((code == OWN) | ((code == BACKGROUND) & any_own))


def self_visible_depth(points_cam, normals_cam, valid, depth, K, cfg: VisibilityConfig = VisibilityConfig()):
    """Rendered-depth rule. points_cam, normals_cam [N, 3]; valid [N]; depth [H, W] metres of the
    object rendered alone (0 = no hit) -> [N] bool self-visible (image bounds not checked here)."""
    h, w = depth.shape
    u, v, z = project(points_cam, K)
    iu, iv = _nearest_pixel(u, v, w, h)
    d = depth[iv, iu]
    f = 0.5 * (K[0, 0] + K[1, 1])
    tan = _slope_tan(points_cam, normals_cam, cfg.max_slope) if cfg.use_normals else jnp.ones_like(z)
    tol = cfg.depth_tol_abs + 0.71 * (z / f) * tan
    front = front_facing(points_cam, normals_cam) if cfg.use_normals else jnp.ones_like(valid)
    return valid & front & jnp.where(d > 0, z <= d + tol, True)


def points_crop(u, v, ok):
    """Crop box [4] (u0, v0, u1, v1) of the projections of the ``ok`` points (zeros if none)."""
    big = jnp.asarray(1e9, u.dtype)
    u0, v0 = jnp.min(jnp.where(ok, u, big)), jnp.min(jnp.where(ok, v, big))
    u1, v1 = jnp.max(jnp.where(ok, u, -big)), jnp.max(jnp.where(ok, v, -big))
    box = jnp.stack([u0, v0, u1, v1])
    return jnp.where(jnp.any(ok), box, jnp.zeros(4, u.dtype))


def mask_crop(mask: np.ndarray, margin: int = 2) -> np.ndarray:
    """Host: crop box [4] float32 (u0, v0, u1, v1) of a boolean mask [H, W], widened by ``margin``
    pixels (zeros for an empty mask)."""
    ys, xs = np.nonzero(np.asarray(mask))
    if len(xs) == 0:
        return np.zeros(4, np.float32)
    return np.array([xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin], np.float32)


def self_visible_splat(points_cam, normals_cam, valid, K, spacing, crop=None,
                       cfg: VisibilityConfig = VisibilityConfig()):
    """Point z-buffer rule (module docstring). points_cam, normals_cam [N, 3]; valid [N]; spacing []
    metres, the mean sample spacing of this cloud (``sqrt(area / n_valid)``); crop [4] pixels or None
    (the projections' box). Returns [N] bool self-visible; points outside the crop are False."""
    g = cfg.grid
    u, v, z = project(points_cam, K)
    ok = valid & (z > NEAR)
    if crop is None:
        crop = points_crop(u, v, ok)
    f = 0.5 * (K[0, 0] + K[1, 1])
    zc = jnp.sum(jnp.where(ok, z, 0.0)) / jnp.maximum(jnp.sum(ok), 1)
    zc = jnp.maximum(zc, NEAR)
    extent = jnp.maximum(crop[2] - crop[0], crop[3] - crop[1]) + 1.0
    cell = jnp.maximum(jnp.maximum(cfg.splat * spacing * f / zc, extent / g), 1.0)
    cu = jnp.floor((u - crop[0] + 0.5) / cell).astype(jnp.int32)
    cv = jnp.floor((v - crop[1] + 0.5) / cell).astype(jnp.int32)
    in_grid = ok & (cu >= 0) & (cu < g) & (cv >= 0) & (cv < g)
    flat = jnp.where(in_grid, cv * g + cu, g * g)
    cell_m = cell * z / f
    if cfg.use_normals:
        front = front_facing(points_cam, normals_cam)
        occ = in_grid & front
        zbuf = jnp.full(g * g + 1, jnp.inf, z.dtype).at[jnp.where(occ, flat, g * g)].min(jnp.where(occ, z, jnp.inf))
        tan = _slope_tan(points_cam, normals_cam, cfg.max_slope)
        tol = cfg.tol_abs + math.sqrt(2.0) * cell_m * tan
        return in_grid & front & (z <= zbuf[flat] + tol)
    zbuf = jnp.full(g * g + 1, jnp.inf, z.dtype).at[flat].min(jnp.where(in_grid, z, jnp.inf))
    img = zbuf[: g * g].reshape(g, g)
    img = -jax.lax.reduce_window(-img, -jnp.inf, jax.lax.max, (3, 3), (1, 1), "SAME")
    zbuf = jnp.concatenate([img.reshape(-1), jnp.array([jnp.inf], z.dtype)])
    tol = cfg.tol_abs + 2.0 * math.sqrt(2.0) * cell_m
    return in_grid & (z <= zbuf[flat] + tol)


def classify(points_cam, normals_cam, valid, mask_code, K, spacing, depth=None, crop=None,
             cfg: VisibilityConfig = VisibilityConfig()):
    """Visibility class of every point of one object. points_cam, normals_cam [N, 3] camera frame;
    valid [N]; mask_code [H, W] int (1 own visible pixel, 2 occluder, 0 background); K [3, 3];
    spacing [] metres (sample spacing, used by the z-buffer rule); depth [H, W] of the object
    rendered alone or None (then the point z-buffer rule); crop: z-buffer crop box or None.
    Returns int32 [N] classes (VISIBLE, OCCLUDED, SELF_OCCLUDED, OUTSIDE, INVALID)."""
    h, w = mask_code.shape
    u, v, z = project(points_cam, K)
    inside = in_image(u, v, z, w, h)
    if depth is not None:
        selfv = self_visible_depth(points_cam, normals_cam, valid, depth, K, cfg)
    else:
        selfv = self_visible_splat(points_cam, normals_cam, valid & inside, K, spacing, crop, cfg)
    own = in_mask(u, v, inside, mask_code)
    cls = jnp.where(own, VISIBLE, OCCLUDED)
    cls = jnp.where(selfv, cls, SELF_OCCLUDED)
    cls = jnp.where(inside, cls, OUTSIDE)
    return jnp.where(valid, cls, INVALID).astype(jnp.int32)


def cloud_spacing(points, mask, k: int = 8, n_query: int = 256):
    """[] metres: mean sample spacing ``sqrt(area per point)`` of a cloud, estimated from the cloud
    itself: ``sqrt(pi * mean(d_k^2) / k)`` with d_k the distance of a query to its k-th nearest other
    sample (k samples in a disc of radius d_k), over ``n_query`` evenly strided valid queries.
    points [N, 3], mask [N]. Used by the disc z-buffer instead of ``sqrt(object area / n)``, which
    overstates the spacing of a partial cloud (a ``visible_only`` reconstruction covers a fifth of
    the object) and so its discs; with k = 8 the estimate is within ~10% for random and FPS samples."""
    n = points.shape[0]
    nv = jnp.maximum(jnp.sum(mask), 1)
    order = jnp.argsort(~mask)  # valid first (stable)
    qi = order[jnp.minimum((jnp.arange(n_query) * nv) // n_query, nv - 1)]
    q = points[qi]
    d2 = jnp.sum((q[:, None, :] - points[None, :, :]) ** 2, -1)
    d2 = jnp.where(mask[None, :] & (jnp.arange(n)[None, :] != qi[:, None]), d2, jnp.inf)
    kk = min(k, max(n - 1, 1))
    dk2 = -jax.lax.top_k(-d2, kk)[0][:, -1]
    dk2 = jnp.where(jnp.isfinite(dk2), dk2, 0.0)
    return jnp.sqrt(math.pi * jnp.mean(dk2) / kk)


def _ray_through(u, v, K):
    """Ray directions [..., 3] (z = 1) through pixel coordinates u, v (inverse of ``project``)."""
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y, jnp.ones_like(x)], -1)


def _plane_depth_at(points_cam, normals_cam, u_pt, v_pt, u, v, K, max_slope):
    """Depth [N] of each point's tangent plane on the ray through pixel (u, v), the move along the
    plane capped at ``max_slope`` x the lateral offset (grazing planes, silhouettes)."""
    d = _ray_through(u, v, K)
    nd = jnp.sum(normals_cam * d, -1)
    lam = jnp.sum(normals_cam * points_cam, -1) / jnp.where(jnp.abs(nd) > 1e-9, nd, -1e-9)
    z = points_cam[..., 2]
    f = 0.5 * (K[0, 0] + K[1, 1])
    lateral = jnp.sqrt((u - u_pt) ** 2 + (v - v_pt) ** 2) * z / f
    lim = lateral * max_slope
    return z + jnp.clip(lam - z, -lim, lim), lateral * f / jnp.maximum(z, NEAR)


def self_visible_disc(points_cam, normals_cam, valid, occ_cam, occ_normals, occ_valid, K, spacing, crop,
                      cfg: VisibilityConfig = VisibilityConfig()):
    """Disc z-buffer rule (the test inside masked ICP). Queries points_cam, normals_cam [N, 3] with
    valid [N]; occluders occ_cam, occ_normals [M, 3] with occ_valid [M] (the same cloud, or a denser
    sample of it); spacing [] metres, the occluders' mean sample spacing; crop [4] pixels.

    The grid has cells of ``disc_cell`` x the spacing in pixels (at least ``extent / disc_grid``).
    Every front-facing occluder is a small disc: it writes the depth of its *tangent plane* at the
    centres of the (up to 3 x 3) cells within ``disc_radius`` x the spacing of its projection (its own
    cell always), and each cell keeps the nearest. A front-facing query is self-visible iff its own
    tangent plane's depth at its cell's centre is within ``tol_abs`` of that cell's value. Comparing
    depths moved along tangent planes to a common pixel removes the slope term of the plain point
    z-buffer (whose slope-scaled tolerance let points a few cm behind a front surface pass), and the
    disc footprint fills the holes between samples. Errors are confined to about one sample spacing
    around silhouettes and lean to *hidden* (the part of a visible surface next to an occluding rim):
    an ICP that drops a few visible points is unbiased, one that keeps hidden ones is not."""
    g = cfg.disc_grid
    f = 0.5 * (K[0, 0] + K[1, 1])
    uq, vq, zq = project(points_cam, K)
    uo, vo, zo = project(occ_cam, K)
    okq, oko = valid & (zq > NEAR), occ_valid & (zo > NEAR)
    zc = jnp.maximum(jnp.sum(jnp.where(oko, zo, 0.0)) / jnp.maximum(jnp.sum(oko), 1), NEAR)
    extent = jnp.maximum(crop[2] - crop[0], crop[3] - crop[1]) + 1.0
    sp_px = spacing * f / zc
    cell = jnp.maximum(jnp.maximum(cfg.disc_cell * sp_px, extent / g), 1.0)

    def cell_of(u, v):
        return (jnp.floor((u - crop[0] + 0.5) / cell).astype(jnp.int32),
                jnp.floor((v - crop[1] + 0.5) / cell).astype(jnp.int32))

    def centre(cu, cv):
        return crop[0] - 0.5 + (cu + 0.5) * cell, crop[1] - 0.5 + (cv + 0.5) * cell

    cuo, cvo = cell_of(uo, vo)
    fo = oko & front_facing(occ_cam, occ_normals) if cfg.use_normals else oko
    zbuf = jnp.full(g * g + 1, jnp.inf, zo.dtype)
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            cu, cv = cuo + a, cvo + b
            uc, vc = centre(cu, cv)
            z_at, dist_px = _plane_depth_at(occ_cam, occ_normals, uo, vo, uc, vc, K, cfg.disc_slope)
            ok = fo & (cu >= 0) & (cu < g) & (cv >= 0) & (cv < g)
            if a or b:
                ok = ok & (dist_px <= cfg.disc_radius * sp_px)
            zbuf = zbuf.at[jnp.where(ok, cv * g + cu, g * g)].min(jnp.where(ok, z_at, jnp.inf))
    cuq, cvq = cell_of(uq, vq)
    inq = okq & (cuq >= 0) & (cuq < g) & (cvq >= 0) & (cvq < g)
    uc, vc = centre(cuq, cvq)
    zq_at, _ = _plane_depth_at(points_cam, normals_cam, uq, vq, uc, vc, K, cfg.disc_slope)
    front = front_facing(points_cam, normals_cam) if cfg.use_normals else jnp.ones_like(inq)
    flat = jnp.where(inq, cvq * g + cuq, g * g)
    ok = inq & front & (zq_at <= zbuf[flat] + cfg.tol_abs)
    if cfg.disc_fill > 0:  # holes: a back sample alone in its cell between front samples' discs
        img = zbuf[: g * g].reshape(g, g)
        wnd = (cfg.disc_window, cfg.disc_window)
        near = -jax.lax.reduce_window(-img, -jnp.inf, jax.lax.max, wnd, (1, 1), "SAME")
        near = jnp.concatenate([near.reshape(-1), jnp.array([jnp.inf], zo.dtype)])
        ok = ok & (zq <= near[flat] + cfg.tol_abs + cfg.disc_fill * spacing)
    return ok


def visible_under(points_cam, normals_cam, valid, mask_code, K, spacing, crop,
                  cfg: VisibilityConfig = VisibilityConfig(), occluders=None):
    """[N] bool: VISIBLE by the disc z-buffer rule (``self_visible_disc``) and the mask test: the test
    inside masked ICP. ``occluders``: (occ_cam [M, 3], occ_normals [M, 3], occ_valid [M]) building the
    z-buffer (default: the query points themselves); ``spacing`` is the occluders' sample spacing."""
    h, w = mask_code.shape
    u, v, z = project(points_cam, K)
    inside = in_image(u, v, z, w, h)
    if occluders is None:
        occluders = (points_cam, normals_cam, valid & inside)
    selfv = self_visible_disc(points_cam, normals_cam, valid & inside, *occluders, K, spacing, crop, cfg)
    if cfg.icp_background_counts:
        iu, iv = _nearest_pixel(u, v, w, h)
        return selfv & inside & (mask_code[iv, iu] != OTHER)
    return selfv & in_mask(u, v, inside, mask_code)


def classify_batch(points_cam, normals_cam, valid, mask_code, K, spacing, depth=None,
                   cfg: VisibilityConfig = VisibilityConfig()):
    """Batched ``classify`` over B objects (jitted, one compile per shape): points_cam,
    normals_cam [B, N, 3]; valid [B, N]; mask_code [B, H, W]; K [B, 3, 3]; spacing [B];
    depth [B, H, W] or None -> int32 [B, N]."""
    return _classify_jit(points_cam, normals_cam, valid, mask_code, K, spacing, depth, cfg=cfg)


def _classify_impl(points_cam, normals_cam, valid, mask_code, K, spacing, depth, cfg):
    if depth is None:
        return jax.vmap(lambda p, n, m, c, k, s: classify(p, n, m, c, k, s, None, None, cfg))(
            points_cam, normals_cam, valid, mask_code, K, spacing)
    return jax.vmap(lambda p, n, m, c, k, s, d: classify(p, n, m, c, k, s, d, None, cfg))(
        points_cam, normals_cam, valid, mask_code, K, spacing, depth)


_classify_jit = jax.jit(_classify_impl, static_argnames=("cfg",))


def mask_code_from_labels(labels: np.ndarray, index: int, silhouette: np.ndarray | None = None) -> np.ndarray:
    """Host: int8 [H, W] mask code of ``objects[index]`` from a Scene's labels (0 background, i + 1 =
    objects[i]): 1 where labels == index + 1, 2 on other objects, 0 on background.

    ``silhouette`` [H, W] bool (e.g. ``render_alone(...) > 0``, the object's full projection): other
    objects' pixels outside it cannot hide any of its points, so they become background; this keeps
    points at the object's own silhouette over an object behind it from counting as occluded."""
    labels = np.asarray(labels)
    code = np.where(labels == index + 1, OWN, np.where(labels > 0, OTHER, BACKGROUND)).astype(np.int8)
    if silhouette is not None:
        code[(code == OTHER) & ~np.asarray(silhouette, bool)] = BACKGROUND
    return code


def mask_code_from_bool(mask: np.ndarray, background: np.ndarray | None = None) -> np.ndarray:
    """Host: int8 mask code from a boolean visible mask [H, W]; ``background`` [H, W] bool marks pixels
    that hide nothing (default: none, i.e. everything outside the mask is an occluder)."""
    mask = np.asarray(mask, bool)
    code = np.where(mask, OWN, OTHER).astype(np.int8)
    if background is not None:
        code[np.asarray(background, bool) & ~mask] = BACKGROUND
    return code


def render_alone(meshes, poses_cam, K, image_size) -> np.ndarray:
    """Host: depth [O, H, W] metres of each mesh rendered alone at its pose (``render_scenes`` with
    one-hot object masks, one call); the input of the rendered-depth rule."""
    from .render import render_scenes

    n = len(meshes)
    if n == 0:
        w, h = image_size
        return np.zeros((0, h, w), np.float32)
    masks = [[j == i for j in range(n)] for i in range(n)]
    depth, _, _ = render_scenes([list(meshes)] * n, [list(poses_cam)] * n, K, image_size, object_mask=masks)
    return depth
