"""Masked ICP (PROTOCOL.md 6): the alignment of PROTOCOL.md 3 restricted to what the true camera sees.

Same procedure as ``align.align_single`` (scale from vertex PCA or given, centroid translation start,
``n_starts`` super-Fibonacci rotations, point-to-point ICP from every start at once, coarse-to-fine
stages with survivors, lowest RMSE wins), except that points that are not visible are ignored:

- ground truth: its VISIBLE class under the true camera (``visibility.classify``) is fixed, so the
  target set is just the visible ground-truth points (one k-d tree per stage on the CPU);
- reconstruction: its visibility depends on the transform and is recomputed **inside the loop, for
  every start and at every iteration**: the current similarity moves the (scaled, centred) samples
  into the ground-truth object frame, ``pose_cam`` moves them into the camera, and the point z-buffer
  rule of ``visibility.visible_under`` (back-face culling with the rotated normals, density-sized
  z-buffer over the visible mask's box, mask test against the object's visible mask) decides.

Per start and iteration: ``vis(T)``, ``nn(T)`` -> Kabsch fit on the visible points -> ``T'``;
``vis(T')``, ``nn(T')``, ``rmse(T')`` = RMSE over the points visible under ``T'``. The update is
kept unless the RMSE grows (then the start stops), and a start stops when the relative RMSE change
is below the tolerance, as in ``align``. A start with fewer visible points than
``max(min_visible, min_visible_ratio x expected)`` (expected = reconstruction samples x visible
share of the ground truth) scores ``inf``: an RMSE over a handful of points would otherwise win by
hiding the reconstruction outside the mask.

After the winner is found, ``symmetric_best`` tries the declared symmetric equivalents ``S o T`` of
the ground truth (``datasets.symmetry``) and keeps the lowest full-surface RMSE (all reconstruction
samples to all ground-truth samples), recording which one was chosen (0 = identity).

``loop="host"`` (CPU default: k-d tree neighbours, jitted arithmetic per iteration) or
``loop="device"`` (one ``lax.while_loop`` per stage with brute-force neighbours; jittable, vmappable).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .align import AlignConfig, Alignment, kabsch, select_candidates
from .nn import HostKDTree, nn_index, safe_sqrt
from .rotations import quat_to_matrix, super_fibonacci
from .sampling import farthest_point_sampling
from .visibility import VisibilityConfig, rotate, to_camera, visible_under

HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class MaskedAlignConfig:
    """Static masked-ICP settings (hashable). ``align`` supplies starts, stages, tolerances and the
    neighbour backend exactly as for D1; ``visibility`` the z-buffer rule."""

    align: AlignConfig = AlignConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    min_visible: int = 8
    min_visible_ratio: float = 0.25


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class View:
    """What the visibility test needs, for one object: pose_cam [4, 4] object-to-camera; K [3, 3];
    mask_code [H, W] int8 (visibility.py); crop [4] pixels (the visible mask's box); area [] m^2 of
    the ground-truth surface (sets the z-buffer cell size); c_gt [3] ground-truth centroid."""

    pose_cam: jax.Array
    K: jax.Array
    mask_code: jax.Array
    crop: jax.Array
    area: jax.Array
    c_gt: jax.Array


def _move(src, r, t):
    return jnp.einsum("sij,nj->sni", r, src, precision=HI) + t[:, None, :]


def _visibility(src, nrm, mask, r, t, view: View, vcfg: VisibilityConfig):
    """[S, n] bool: source points visible under each start's transform (see module docstring)."""
    n_valid = jnp.maximum(jnp.sum(mask), 1)
    spacing = jnp.sqrt(view.area / n_valid)
    cam = to_camera(_move(src, r, t) + view.c_gt, view.pose_cam)
    ncam = rotate(jnp.einsum("sij,nj->sni", r, nrm, precision=HI), view.pose_cam[:3, :3])
    fn = lambda p, q: visible_under(p, q, mask, view.mask_code, view.K, spacing, view.crop, vcfg)  # noqa: E731
    return jax.vmap(fn)(cam, ncam)


def _score(moved, tgt, idx, vis, need):
    """Masked RMSE [S] over the visible points; inf where fewer than ``need`` are visible."""
    w = vis.astype(moved.dtype)
    d2 = jnp.sum((moved - tgt[idx]) ** 2, -1)
    cnt = jnp.sum(w, -1)
    rmse = safe_sqrt(jnp.sum(d2 * w, -1) / jnp.maximum(cnt, 1.0))
    return jnp.where(cnt >= need, rmse, jnp.inf)


def _fit(src, tgt, idx, vis):
    r, t = jax.vmap(lambda i, w: kabsch(src, tgt[i], w))(idx, vis.astype(src.dtype))
    return r, t


def _accept(state, r_new, t_new, idx_new, vis_new, rmse_new, rel_tol):
    k, r, t, idx, vis, rmse, done, iters = state
    accept = ~done & (rmse_new <= rmse)
    converged = jnp.isfinite(rmse) & ((rmse - rmse_new) <= rel_tol * rmse)
    r = jnp.where(accept[:, None, None], r_new, r)
    t = jnp.where(accept[:, None], t_new, t)
    idx = jnp.where(accept[:, None], idx_new, idx)
    vis = jnp.where(accept[:, None], vis_new, vis)
    iters = iters + accept.astype(jnp.int32)
    done = done | ~accept | converged
    rmse = jnp.where(accept, rmse_new, rmse)
    return k + 1, r, t, idx, vis, rmse, done, iters


@functools.partial(jax.jit, static_argnames=("vcfg",))
def _fit_and_see(src, nrm, mask, tgt, idx, vis, view, vcfg):
    r, t = _fit(src, tgt, idx, vis)
    return r, t, _move(src, r, t), _visibility(src, nrm, mask, r, t, view, vcfg)


@functools.partial(jax.jit, static_argnames=("vcfg",))
def _see(src, nrm, mask, r, t, view, vcfg):
    return _move(src, r, t), _visibility(src, nrm, mask, r, t, view, vcfg)


_score_jit = jax.jit(_score)
_accept_jit = jax.jit(_accept, static_argnames=("rel_tol",))


def masked_icp(src, nrm, mask, tgt, tgt_mask, r0, t0, view: View, need, max_iters: int, rel_tol: float,
               cfg: MaskedAlignConfig):
    """Masked point-to-point ICP from S starts at once. src, nrm [n, 3] (scaled, centred
    reconstruction samples and their normals); mask [n]; tgt [m, 3] centred ground truth with
    tgt_mask [m] (its visible points); r0 [S, 3, 3]; t0 [S, 3]; need [] minimum visible count.
    Returns (R [S, 3, 3], t [S, 3], rmse [S] masked, iters [S], visible [S, n] bool)."""
    a = cfg.align
    vcfg = cfg.visibility
    s_ = r0.shape[0]
    n = src.shape[0]
    if a.loop == "host":
        tree = HostKDTree(tgt, tgt_mask)

        def nn_host(moved, idx, active):
            idx = np.array(idx)
            act = np.flatnonzero(active)
            if len(act):
                idx[act] = tree.query(np.asarray(moved)[act].reshape(-1, 3)).reshape(len(act), n)
            return jnp.asarray(idx)

        moved, vis = _see(src, nrm, mask, r0, t0, view, vcfg)
        idx = nn_host(moved, np.zeros((s_, n), np.int32), np.ones(s_, bool))
        state = (jnp.int32(0), r0, t0, idx, vis, _score_jit(moved, tgt, idx, vis, need),
                 jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
        for _ in range(max_iters):
            running = ~np.asarray(state[6])
            if not running.any():
                break
            r_new, t_new, moved, vis_new = _fit_and_see(src, nrm, mask, tgt, state[3], state[4], view, vcfg)
            idx_new = nn_host(moved, state[3], running)
            state = _accept_jit(state, r_new, t_new, idx_new, vis_new,
                                _score_jit(moved, tgt, idx_new, vis_new, need), rel_tol=rel_tol)
    else:
        method = a.nn_method if a.nn_method != "auto" else "brute"

        def nn_all(moved):
            return nn_index(moved.reshape(s_ * n, 3), tgt, tgt_mask, a.tile, method).reshape(s_, n)

        def body(st):
            r_new, t_new = _fit(src, tgt, st[3], st[4])
            moved = _move(src, r_new, t_new)
            vis_new = _visibility(src, nrm, mask, r_new, t_new, view, vcfg)
            idx_new = nn_all(moved)
            return _accept(st, r_new, t_new, idx_new, vis_new, _score(moved, tgt, idx_new, vis_new, need), rel_tol)

        moved = _move(src, r0, t0)
        vis = _visibility(src, nrm, mask, r0, t0, view, vcfg)
        idx = nn_all(moved)
        state = (jnp.int32(0), r0, t0, idx, vis, _score(moved, tgt, idx, vis, need),
                 jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
        state = jax.lax.while_loop(lambda st: (st[0] < max_iters) & ~jnp.all(st[6]), body, state)
    _, r, t, _, vis, rmse, _, iters = state
    return r, t, rmse, iters, vis


def reverse_rmse(src, r, t, vis, tgt, tgt_mask, cfg: MaskedAlignConfig):
    """[S] RMSE from the visible ground-truth points to the nearest *visible* moved source point of
    each start (inf where a start sees no point): the coverage term that stops a start from winning
    by hiding most of the reconstruction outside the mask."""
    moved = _move(src, r, t)
    if cfg.align.loop == "host":
        mv, vv = np.asarray(moved), np.asarray(vis)
        q = np.asarray(tgt)[np.asarray(tgt_mask)]
        out = np.full(mv.shape[0], np.inf, np.float32)
        for k in range(mv.shape[0]):
            if vv[k].any() and len(q):
                i = HostKDTree(mv[k], vv[k]).query(q)
                out[k] = np.sqrt(np.mean(np.sum((q - mv[k][i]) ** 2, -1)))
        return jnp.asarray(out)
    method = cfg.align.nn_method if cfg.align.nn_method != "auto" else "brute"

    def one(m, v):
        i = nn_index(tgt, m, v, cfg.align.tile, method)
        d2 = jnp.sum((tgt - m[i]) ** 2, -1)
        w = tgt_mask.astype(tgt.dtype)
        val = safe_sqrt(jnp.sum(d2 * w) / jnp.maximum(jnp.sum(w), 1.0))
        return jnp.where(jnp.any(v), val, jnp.inf)

    return jax.vmap(one)(moved, vis)


def selection_score(fwd, rev):
    """Symmetric masked RMSE sqrt((fwd^2 + rev^2) / 2) used to rank starts (inf stays inf)."""
    return jnp.sqrt(0.5 * (fwd * fwd + rev * rev))


def _fps(points, mask, n: int):
    """Indices of an FPS subset of n points over ``mask`` (all indices when n == 0 or n >= N)."""
    if n == 0 or n >= points.shape[0]:
        return jnp.arange(points.shape[0])
    return farthest_point_sampling(points, mask, n, jnp.argmax(mask).astype(jnp.int32))


def masked_align_single(rec, rec_normals, rec_mask, gt, gt_mask, gt_visible, scale, view: View,
                        cfg: MaskedAlignConfig = MaskedAlignConfig()):
    """Masked alignment of one object.

    rec, rec_normals [N, 3] reconstruction samples (own frame) with mask [N]; gt [M, 3] ground-truth
    samples (object frame) with mask [M] and gt_visible [M] (VISIBLE class); scale [] (D1's vertex-PCA
    scale or given); view: ``View`` (its ``c_gt`` is overwritten with the ground-truth centroid).
    Returns (Alignment with ``y = s R x + t`` into the ground-truth frame and the masked forward
    RMSE, dict with ``visible_count`` [] reconstruction points visible under the winner and ``score``
    [] its selection score). Starts are ranked by ``selection_score`` (forward masked RMSE and the
    coverage term ``reverse_rmse``), a documented deviation from plain lowest-RMSE: with masks, the
    forward RMSE alone rewards transforms that hide most of the reconstruction."""
    a = cfg.align.resolved(traced=isinstance(rec, jax.core.Tracer))
    cfg = dataclasses.replace(cfg, align=a)
    dtype = rec.dtype
    s = jnp.asarray(scale, dtype)
    w_r = rec_mask.astype(dtype)
    c_rec = jnp.sum(rec * w_r[:, None], 0) / jnp.maximum(jnp.sum(w_r), 1.0)
    w_g = gt_mask.astype(dtype)
    c_gt = jnp.sum(gt * w_g[:, None], 0) / jnp.maximum(jnp.sum(w_g), 1.0)
    view = dataclasses.replace(view, c_gt=c_gt)
    src = s * (rec - c_rec)
    tgt = gt - c_gt
    tvis = gt_visible & gt_mask
    share = jnp.sum(tvis) / jnp.maximum(jnp.sum(gt_mask), 1)

    q = jnp.asarray(super_fibonacci(a.n_starts), dtype)
    r_starts = quat_to_matrix(q)
    r, t = r_starts, jnp.zeros((a.n_starts, 3), dtype)
    start_ids = jnp.arange(a.n_starts, dtype=jnp.int32)
    iters = jnp.zeros((a.n_starts,), jnp.int32)
    dedupe = math.radians(a.dedupe_deg)
    for stage in a.stages:
        if stage.restart:
            r, t = r_starts[start_ids], jnp.zeros_like(t)
        si = _fps(src, rec_mask, stage.n_source)
        ti = _fps(tgt, tvis, stage.n_target)
        ps, pn, pm = src[si], rec_normals[si], rec_mask[si]
        need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(pm))
        tol = a.rel_tol if stage.rel_tol is None else stage.rel_tol
        r, t, rmse, iters, vis = masked_icp(ps, pn, pm, tgt[ti], tvis[ti], r, t, view, need, stage.max_iters,
                                            tol, cfg)
        score = selection_score(rmse, reverse_rmse(ps, r, t, vis, tgt[ti], tvis[ti], cfg))
        sel = select_candidates(score, r, stage.keep, dedupe)
        r, t, rmse, iters, start_ids, vis, score = r[sel], t[sel], rmse[sel], iters[sel], start_ids[sel], vis[sel], score[sel]
    last = a.stages[-1]
    if last.n_source != 0 or last.n_target != 0:  # re-score survivors at full resolution
        need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(rec_mask))
        r, t, rmse, _, vis = masked_icp(src, rec_normals, rec_mask, tgt, tvis, r, t, view, need, 0, a.rel_tol, cfg)
        score = selection_score(rmse, reverse_rmse(src, r, t, vis, tgt, tvis, cfg))
    best = jnp.argmin(score)
    rb, tb = r[best], t[best]
    trans = tb + c_gt - s * jnp.matmul(rb, c_rec, precision=HI)
    al = Alignment(scale=s, rotation=rb, translation=trans, rmse=rmse[best], start=start_ids[best], iters=iters[best])
    return al, {"visible_count": jnp.sum(vis[best]), "score": score[best]}


def symmetric_best(rec, rec_mask, gt, gt_mask, al: Alignment, sym_r, sym_t, sym_mask, tile: int = 1024,
                   nn_method: str = "auto"):
    """Try every declared symmetric equivalent of the ground truth. sym_r [K, 3, 3], sym_t [K, 3]
    (metres, ground-truth object frame, ``x -> R x + t`` maps the shape onto itself; entry 0 must be
    the identity); sym_mask [K]. Returns (Alignment with the chosen rotation/translation and its
    full-surface RMSE, chosen index [] int32, full-surface RMSE of every candidate [K], inf where
    masked)."""
    r_c = jnp.einsum("kij,jl->kil", sym_r, al.rotation, precision=HI)  # S_R R
    t_c = jnp.einsum("kij,j->ki", sym_r, al.translation, precision=HI) + sym_t  # S_R t + S_t
    moved = al.scale * jnp.einsum("kij,nj->kni", r_c, rec, precision=HI) + t_c[:, None, :]
    k, n = moved.shape[:2]
    idx = nn_index(moved.reshape(k * n, 3), gt, gt_mask, tile, nn_method).reshape(k, n)
    w = rec_mask.astype(rec.dtype)
    d2 = jnp.sum((moved - gt[idx]) ** 2, -1)
    rmse = safe_sqrt(jnp.sum(d2 * w, -1) / jnp.maximum(jnp.sum(w), 1.0))
    rmse = jnp.where(sym_mask, rmse, jnp.inf)
    best = jnp.argmin(rmse).astype(jnp.int32)
    out = Alignment(scale=al.scale, rotation=r_c[best], translation=t_c[best], rmse=rmse[best], start=al.start,
                    iters=al.iters)
    return out, best, rmse
