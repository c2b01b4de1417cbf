"""Masked ICP (PROTOCOL.md 6): the alignment of PROTOCOL.md 3 restricted to what the true camera sees.

Same ingredients as ``align.align_single`` (scale given, centroid translation start, ``n_starts``
super-Fibonacci rotations, point-to-point ICP from every start at once), except that points that are
not visible are ignored:

- ground truth: a fixed visible set under the true camera; use ``gt_visible_disc`` (the same disc
  z-buffer rule as the reconstruction's, spacing from the cloud), so that at the true transform the
  two visible sets end at the same boundaries (the exact rendered-depth classes drop different
  silhouette points and bias the fit; they stay the classes of the final D4 score);
- reconstruction: its visibility depends on the transform and is recomputed **inside the loop, for
  every start and at every iteration**: the current similarity moves the (scaled, centred) samples
  into the ground-truth object frame, ``pose_cam`` into the camera, and ``visibility.visible_under``
  decides (back-face culling with the rotated normals, tangent-plane disc z-buffer with a hole test,
  and: only *occluder* pixels hide, a self-visible point over background must match).

Per start and iteration: ``vis(T)``, ``nn(T)`` -> Kabsch fit on the visible points -> ``T'``; the
step is kept while the RMSE over the old visible set does not grow (``_accept``). A start with fewer
visible points than ``max(min_visible, min_visible_ratio x expected)`` scores ``inf``.

Schedule (``masked_align_single``): rank all starts on ``rank_source`` points, refine the ``keep``
best distinct basins plus the next ``keep_ranked`` starts as ranked (no basin dedupe: a nearly
symmetric visible part puts the true basin within ``dedupe_deg`` of a better-ranked wrong one) by
symmetric masked ICP at full resolution, and break near-ties (``tie_tol``) by the full-surface
forward RMSE: a visible part can have a symmetry the object lacks (025_mug in YCB-Video frame 000001
with its handle hidden: rotations about the mug axis all fit the visible part within 1-4%).
The refinement's forward term (``forward_target="full"``) takes each visible reconstruction point to
the nearest point of the WHOLE ground truth: a visible point must lie on the surface, not on the
part the disc rule calls visible, so the two visible sets' boundaries bias the fit less (on the
default scenes the oracle's refined D1 candidate no longer drifts off: full-surface Chamfer 3.2 vs
9.0 mm on one mug); the reverse (coverage) term stays visible ground truth -> visible reconstruction.
Together with ``keep_ranked`` the default recovers the visible-only mug to 1.9-2.5 deg (10.5 before);
``forward_target`` alone does not (its pick stays 11 deg off: the true basin is never refined).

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

from .align import AlignConfig, Alignment, host_nn_update, kabsch, select_candidates
from .nn import HostKDTree, nn_index, safe_sqrt
from .rotations import quat_to_matrix, super_fibonacci
from .sampling import farthest_point_sampling
from .visibility import VisibilityConfig, cloud_spacing, rotate, to_camera, visible_under

HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class MaskedAlignConfig:
    """Static masked-ICP settings (hashable). ``align`` supplies starts, stages, tolerances and the
    neighbour backend exactly as for D1; ``visibility`` the z-buffer rule."""

    align: AlignConfig = AlignConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    min_visible: int = 8
    min_visible_ratio: float = 0.25
    rank_source: int = 1024  # ranking stage: FPS reconstruction points per start (0 = all)
    rank_target: int = 2048  # ranking stage: FPS visible ground-truth points (0 = all)
    rank_iters: int = 20  # ranking stage: masked-ICP iterations from every start
    rank_tol: float | None = 1e-3  # ranking stage convergence tolerance (None: AlignConfig.rel_tol)
    keep: int = 8  # candidates refined by symmetric masked ICP at full resolution (distinct basins) ...
    keep_ranked: int = 4  # ... plus this many more of the best-ranked starts, without the basin dedupe
    refine_iters: int = 50
    tie_tol: float = 0.05  # refined candidates within (1 + tie_tol) x the best score are tied ...
    # ... and the tie goes to the lowest full-surface forward RMSE (module docstring)
    forward_target: str = "full"  # refinement's forward term: visible source -> "full" | "visible" ground truth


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


def occluders(points, normals, mask):
    """The z-buffer occluder cloud (points [m, 3], normals [m, 3], mask [m], spacing [] metres), the
    spacing estimated from the cloud itself (``visibility.cloud_spacing``)."""
    return points, normals, mask, cloud_spacing(points, mask)


def gt_visible_disc(gt, gt_normals, gt_mask, view: View, vcfg: VisibilityConfig = VisibilityConfig()):
    """[M] bool: the ground truth's visible set *for masked ICP*: the same disc z-buffer + mask rule
    as the reconstruction's (``visible_under``, spacing from the cloud), at the true pose, so that the
    two visible sets have the same boundaries at the true transform (the rendered-depth classes of
    the final D4 score are exact but drop different silhouette points than the disc rule, which
    biases the fit). gt, gt_normals [M, 3] ground-truth object frame; gt_mask [M]."""
    cam = to_camera(gt, view.pose_cam)
    ncam = rotate(gt_normals, view.pose_cam[:3, :3])
    spacing = cloud_spacing(gt, gt_mask)
    return visible_under(cam, ncam, gt_mask, view.mask_code, view.K, spacing, view.crop, vcfg)


def _move(src, r, t):
    return jnp.einsum("sij,nj->sni", r, src, precision=HI) + t[:, None, :]


def _visibility(src, nrm, mask, occ, r, t, view: View, vcfg: VisibilityConfig):
    """[S, n] bool: source points visible under each start's transform (see module docstring).
    ``occ`` = (points [m, 3], normals [m, 3], mask [m], spacing []): the occluder cloud of the
    z-buffer in the source's frame and its sample spacing (``occluders``)."""
    op, on, om, spacing = occ
    cam = to_camera(_move(src, r, t) + view.c_gt, view.pose_cam)
    ncam = rotate(jnp.einsum("sij,nj->sni", r, nrm, precision=HI), view.pose_cam[:3, :3])
    ocam = to_camera(_move(op, r, t) + view.c_gt, view.pose_cam)
    oncam = rotate(jnp.einsum("sij,nj->sni", r, on, precision=HI), view.pose_cam[:3, :3])
    fn = lambda p, q, o, on_: visible_under(p, q, mask, view.mask_code, view.K, spacing, view.crop, vcfg,  # noqa: E731
                                            occluders=(o, on_, om))
    return jax.vmap(fn)(cam, ncam, ocam, oncam)


def _masked_rmse(moved, tgt, idx, vis):
    w = vis.astype(moved.dtype)
    d2 = jnp.sum((moved - tgt[idx]) ** 2, -1)
    return safe_sqrt(jnp.sum(d2 * w, -1) / jnp.maximum(jnp.sum(w, -1), 1.0))


def _score(moved, tgt, idx, vis, need):
    """Masked RMSE [S] over the visible points; inf where fewer than ``need`` are visible."""
    cnt = jnp.sum(vis, -1)
    return jnp.where(cnt >= need, _masked_rmse(moved, tgt, idx, vis), jnp.inf)


def _fit(src, tgt, idx, vis):
    r, t = jax.vmap(lambda i, w: kabsch(src, tgt[i], w))(idx, vis.astype(src.dtype))
    return r, t


def _accept(state, r_new, t_new, idx_new, vis_new, rmse_new, fixed_new, rel_tol):
    """One masked-ICP step of every running start. ``rmse_new`` [S]: the new transform's masked RMSE
    over its own visible set; ``fixed_new`` [S]: over the *old* visible set (the set its Kabsch fit
    used). ICP is monotone only for a fixed point set: ``fixed_new`` cannot exceed the old RMSE but
    for round-off, while ``rmse_new`` may (points became visible). So the step is kept unless
    ``fixed_new`` grew, and a start converges when the relative decrease of ``fixed_new`` is below
    ``rel_tol``; the state then takes the new visible set and ``rmse_new``."""
    k, r, t, idx, vis, rmse, done, iters = state
    accept = ~done & (fixed_new <= rmse * (1.0 + 1e-6) + 1e-9)
    converged = (rmse - fixed_new) <= rel_tol * rmse
    r = jnp.where(accept[:, None, None], r_new, r)
    t = jnp.where(accept[:, None], t_new, t)
    idx = jnp.where(accept[:, None], idx_new, idx)
    vis = jnp.where(accept[:, None], vis_new, vis)
    iters = iters + accept.astype(jnp.int32)
    done = done | ~accept | converged
    rmse = jnp.where(accept, rmse_new, rmse)
    return k + 1, r, t, idx, vis, rmse, done, iters


@functools.partial(jax.jit, static_argnames=("vcfg",))
def _fit_and_see(src, nrm, mask, occ, tgt, idx, vis, view, vcfg):
    r, t = _fit(src, tgt, idx, vis)
    return r, t, _move(src, r, t), _visibility(src, nrm, mask, occ, r, t, view, vcfg)


def _see_raw(src, nrm, mask, occ, r, t, view, vcfg):
    return _move(src, r, t), _visibility(src, nrm, mask, occ, r, t, view, vcfg)


_see = jax.jit(_see_raw, static_argnames=("vcfg",))


@jax.jit
def _scores(moved, tgt, idx_new, vis_new, vis_old):
    return _masked_rmse(moved, tgt, idx_new, vis_new), _masked_rmse(moved, tgt, idx_new, vis_old)


_score_jit = jax.jit(_score)
_masked_rmse_jit = jax.jit(_masked_rmse)
_accept_jit = jax.jit(_accept, static_argnames=("rel_tol",))


def masked_icp(src, nrm, mask, tgt, tgt_mask, r0, t0, view: View, need, max_iters: int, rel_tol: float,
               cfg: MaskedAlignConfig, occ=None):
    """Masked point-to-point ICP from S starts at once. src, nrm [n, 3] (scaled, centred
    reconstruction samples and their normals); mask [n]; tgt [m, 3] centred ground truth with
    tgt_mask [m] (its visible points); r0 [S, 3, 3]; t0 [S, 3]; need [] minimum visible count;
    occ: (points, normals, mask) of the z-buffer's occluder cloud in the source frame (default the
    source itself). The visible set of every start is recomputed after every update (inside the
    ``lax.while_loop`` with ``loop="device"``).
    Returns (R [S, 3, 3], t [S, 3], rmse [S] masked, iters [S], visible [S, n] bool)."""
    a = cfg.align
    vcfg = cfg.visibility
    occ = occluders(src, nrm, mask) if occ is None else occ
    s_ = r0.shape[0]
    n = src.shape[0]
    if a.loop == "host":
        nn_host = host_nn_update(tgt, tgt_mask, n)
        moved, vis = _see(src, nrm, mask, occ, r0, t0, view, vcfg)
        idx = nn_host(moved, np.zeros((s_, n), np.int32), np.ones(s_, bool))
        state = (jnp.int32(0), r0, t0, idx, vis, _masked_rmse_jit(moved, tgt, idx, vis),
                 jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
        for _ in range(max_iters):
            running = ~np.asarray(state[6])
            if not running.any():
                break
            r_new, t_new, moved, vis_new = _fit_and_see(src, nrm, mask, occ, tgt, state[3], state[4], view, vcfg)
            idx_new = nn_host(moved, state[3], running)
            sc_new, fixed_new = _scores(moved, tgt, idx_new, vis_new, state[4])
            state = _accept_jit(state, r_new, t_new, idx_new, vis_new, sc_new, fixed_new, rel_tol=rel_tol)
    else:
        method = a.nn_method if a.nn_method != "auto" else "brute"

        def nn_all(moved):
            return nn_index(moved.reshape(s_ * n, 3), tgt, tgt_mask, a.tile, method).reshape(s_, n)

        def body(st):
            r_new, t_new = _fit(src, tgt, st[3], st[4])
            moved = _move(src, r_new, t_new)
            vis_new = _visibility(src, nrm, mask, occ, r_new, t_new, view, vcfg)
            idx_new = nn_all(moved)
            return _accept(st, r_new, t_new, idx_new, vis_new, _masked_rmse(moved, tgt, idx_new, vis_new),
                           _masked_rmse(moved, tgt, idx_new, st[4]), rel_tol)

        moved = _move(src, r0, t0)
        vis = _visibility(src, nrm, mask, occ, r0, t0, view, vcfg)
        idx = nn_all(moved)
        state = (jnp.int32(0), r0, t0, idx, vis, _masked_rmse(moved, tgt, idx, vis),
                 jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
        state = jax.lax.while_loop(lambda st: (st[0] < max_iters) & ~jnp.all(st[6]), body, state)
    _, r, t, _, vis, rmse, _, iters = state
    rmse = jnp.where(jnp.sum(vis, -1) >= need, rmse, jnp.inf)  # too few visible: hidden, not fitted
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


def _sym_fit(src, tgt, tvis, vis, fidx, ridx, r_cur, t_cur, tau):
    """Kabsch of every start on both correspondence sets: visible source -> nearest visible target
    (fidx [S, n]) and visible target -> nearest visible moved source (ridx [S, m]), each direction
    weighted by 1 / its count so that the fit minimises fwd^2 + rev^2 (the selection score)."""
    n_t = jnp.maximum(jnp.sum(tvis), 1)

    def one(fi, ri, v, r0, t0):
        wf = v.astype(src.dtype) / jnp.maximum(jnp.sum(v), 1)
        wr = tvis.astype(src.dtype) / n_t
        mf = jnp.matmul(src, r0.T, precision=HI) + t0
        wf = wf * (jnp.sum((mf - tgt[fi]) ** 2, -1) <= tau * tau)
        wr = wr * (jnp.sum((mf[ri] - tgt) ** 2, -1) <= tau * tau)
        return kabsch(jnp.concatenate([src, src[ri]]), jnp.concatenate([tgt[fi], tgt]), jnp.concatenate([wf, wr]))

    return jax.vmap(one)(fidx, ridx, vis, r_cur, t_cur)


def _sym_terms(moved, tgt, tvis, vis, fidx, ridx, tau):
    """(fwd [S], rev [S]) mean squared distances of both directions (inf where no visible source)."""
    wf = vis.astype(moved.dtype)
    fwd = jnp.sum(wf * jnp.minimum(jnp.sum((moved - tgt[fidx]) ** 2, -1), tau * tau), -1) / jnp.maximum(jnp.sum(wf, -1), 1.0)
    wr = tvis.astype(moved.dtype)
    mr = jnp.take_along_axis(moved, ridx[..., None], axis=1)
    rev = jnp.sum(wr * jnp.minimum(jnp.sum((mr - tgt[None]) ** 2, -1), tau * tau), -1) / jnp.maximum(jnp.sum(wr), 1.0)
    rev = jnp.where(jnp.any(vis, -1), rev, jnp.inf)
    return fwd, rev


_sym_fit_jit = jax.jit(_sym_fit)
_sym_terms_jit = jax.jit(_sym_terms)


def refine_symmetric(src, nrm, mask, tgt, tvis, r0, t0, view: View, need, max_iters: int, rel_tol: float,
                     cfg: MaskedAlignConfig, occ=None, tau=jnp.inf, fwd_mask=None):
    """Symmetric masked ICP of S candidates at full resolution (the final refinement of the winners).
    Every iteration recomputes each candidate's visible set, finds both correspondence sets
    (visible source -> visible target, visible target -> visible moved source) and refits with
    ``_sym_fit``; the objective is ``selection_score``'s (fwd^2 + rev^2) / 2, so refinement and
    ranking agree, and its fixed point does not drift where the two visible sets' boundaries differ
    (the forward-only fit is pulled inwards there). Steps are kept while the objective over the
    *old* visible set does not grow (monotone for a fixed set); the state then takes the new set.
    ``tau`` [] metres: truncated squares, pairs farther than tau cost tau^2 and drop out of the fit
    (visibility-boundary artefacts: a point judged visible on one side whose partner is hidden).
    Returns (R [S, 3, 3], t [S, 3], score [S] (inf below ``need`` visible), fwd [S] masked RMSE,
    iters [S], visible [S, n])."""
    a = cfg.align
    vcfg = cfg.visibility
    occ = occluders(src, nrm, mask) if occ is None else occ
    s_, n = r0.shape[0], src.shape[0]
    host = a.loop == "host"
    method = a.nn_method if a.nn_method != "auto" else "brute"
    fmask = tvis if fwd_mask is None else fwd_mask
    if host:
        tree = HostKDTree(tgt, fmask)
        tv_np = np.asarray(tvis)

        def fwd_nn(moved):
            return jnp.asarray(tree.query(np.asarray(moved).reshape(-1, 3)).reshape(s_, n))

        def rev_nn(moved, vis):
            mv, vv, tq = np.asarray(moved), np.asarray(vis), np.asarray(tgt)
            out = np.zeros((s_, tq.shape[0]), np.int32)
            for k in range(s_):
                if vv[k].any():
                    out[k, tv_np] = HostKDTree(mv[k], vv[k]).query(tq[tv_np])
            return jnp.asarray(out)
    else:
        def fwd_nn(moved):
            return nn_index(moved.reshape(s_ * n, 3), tgt, fmask, a.tile, method).reshape(s_, n)

        def rev_nn(moved, vis):
            return jax.vmap(lambda m, v: nn_index(tgt, m, v, a.tile, method))(moved, vis)

    def step(st):
        k, r, t, vis, fidx, ridx, obj, done, iters = st
        r_new, t_new = (_sym_fit_jit if host else _sym_fit)(src, tgt, tvis, vis, fidx, ridx, r, t, tau)
        moved, vis_new = (_see if host else _see_raw)(src, nrm, mask, occ, r_new, t_new, view, vcfg)
        fidx_new = fwd_nn(moved)
        ridx_old = rev_nn(moved, vis)
        terms = _sym_terms_jit if host else _sym_terms
        f_old, r_old = terms(moved, tgt, tvis, vis, fidx_new, ridx_old, tau)
        fixed = 0.5 * (f_old + r_old)
        ridx_new = rev_nn(moved, vis_new)
        f_new, rv_new = terms(moved, tgt, tvis, vis_new, fidx_new, ridx_new, tau)
        accept = ~done & (fixed <= obj * (1.0 + 1e-6) + 1e-12)
        converged = (obj - fixed) <= rel_tol * obj
        sel = lambda x, y: jnp.where(accept.reshape((-1,) + (1,) * (x.ndim - 1)), x, y)  # noqa: E731
        return (k + 1, sel(r_new, r), sel(t_new, t), sel(vis_new, vis), sel(fidx_new, fidx), sel(ridx_new, ridx),
                sel(0.5 * (f_new + rv_new), obj), done | ~accept | converged, iters + accept.astype(jnp.int32))

    moved, vis = (_see if host else _see_raw)(src, nrm, mask, occ, r0, t0, view, vcfg)
    fidx, ridx = fwd_nn(moved), rev_nn(moved, vis)
    f0, rv0 = (_sym_terms_jit if host else _sym_terms)(moved, tgt, tvis, vis, fidx, ridx, tau)
    st = (jnp.int32(0), r0, t0, vis, fidx, ridx, 0.5 * (f0 + rv0), jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
    if host:
        for _ in range(max_iters):
            if bool(np.all(np.asarray(st[7]))):
                break
            st = step(st)
    else:
        st = jax.lax.while_loop(lambda q: (q[0] < max_iters) & ~jnp.all(q[7]), step, st)
    _, r, t, vis, fidx, _, obj, _, iters = st
    moved = _move(src, r, t)
    fwd = _masked_rmse(moved, tgt, fidx, vis)
    ok = jnp.sum(vis, -1) >= need
    return r, t, jnp.where(ok, safe_sqrt(obj), jnp.inf), jnp.where(ok, fwd, jnp.inf), iters, vis


def full_forward_rmse(src, mask, r, t, tgt, tgt_mask, cfg: MaskedAlignConfig):
    """[S] RMSE of every (valid) moved source point to the nearest ground-truth point of the whole
    surface: the tie-break between candidates whose masked scores are equal within noise (a visible
    part with a symmetry the whole object lacks, e.g. a mug whose handle is hidden)."""
    moved = _move(src, r, t)
    s_, n = moved.shape[:2]
    a = cfg.align
    idx = nn_index(moved.reshape(s_ * n, 3), tgt, tgt_mask, a.tile, a.nn_method).reshape(s_, n)
    w = mask.astype(src.dtype)
    d2 = jnp.sum((moved - tgt[idx]) ** 2, -1)
    return safe_sqrt(jnp.sum(d2 * w[None], -1) / jnp.maximum(jnp.sum(w), 1.0))


def selection_score(fwd, rev):
    """Symmetric masked RMSE sqrt((fwd^2 + rev^2) / 2) used to rank starts (inf stays inf)."""
    return jnp.sqrt(0.5 * (fwd * fwd + rev * rev))


def _fps(points, mask, n: int):
    """Indices of an FPS subset of n points over ``mask`` (all indices when n == 0 or n >= N)."""
    if n == 0 or n >= points.shape[0]:
        return jnp.arange(points.shape[0])
    return farthest_point_sampling(points, mask, n, jnp.argmax(mask).astype(jnp.int32))


def masked_align_single(rec, rec_normals, rec_mask, gt, gt_mask, gt_visible, scale, view: View,
                        cfg: MaskedAlignConfig = MaskedAlignConfig(), init_rotation=None, init_translation=None):
    """Masked alignment of one object.

    rec, rec_normals [N, 3] reconstruction samples (own frame) with mask [N]; gt [M, 3] ground-truth
    samples (object frame) with mask [M] and gt_visible [M] (its visible set for ICP, preferably
    ``gt_visible_disc``: the same rule as the reconstruction's, so that both sets end at the same
    boundaries under the true transform); scale [] (D1's vertex-PCA scale or given); view: ``View``
    (its ``c_gt`` is overwritten with the ground-truth centroid).

    Schedule (a documented deviation from D1's coarse-to-fine stages, whose 64-point first stage
    leaves ~10 visible points per start and ranks on noise): (1) *rank*: masked ICP from all
    ``n_starts`` starts at once on ``rank_source`` FPS reconstruction points (they are also the
    z-buffer's occluders) against ``rank_target`` FPS visible ground-truth points, ``rank_iters``
    iterations, ranked by ``selection_score`` (forward masked RMSE and the coverage term
    ``reverse_rmse``: with masks the forward RMSE alone rewards transforms that hide most of the
    reconstruction); (2) *refine*: the ``keep`` best (rotations closer than ``dedupe_deg`` count as
    one) by symmetric masked ICP (``refine_symmetric``) at full resolution; the lowest refined score
    wins. ``init_rotation [E, 3, 3]`` / ``init_translation [E, 3]`` (optional, ``y = scale R x + t``
    into the ground-truth frame, e.g. D1's unmasked winner) join the refined candidates as they are
    (start index -1): where the unmasked alignment is already right (complete reconstructions) the
    masked refinement keeps it, where it is wrong (partial ones) the masked candidates win.
    Returns (Alignment with ``y = s R x + t`` into the ground-truth frame and the masked forward
    RMSE, dict with ``visible_count`` [] reconstruction points visible under the winner and ``score``
    [] its selection score)."""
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

    r_starts = quat_to_matrix(jnp.asarray(super_fibonacci(a.n_starts), dtype))
    t0 = jnp.zeros((a.n_starts, 3), dtype)
    si = _fps(src, rec_mask, cfg.rank_source)
    ti = _fps(tgt, tvis, cfg.rank_target)
    ps, pn, pm = src[si], rec_normals[si], rec_mask[si]
    need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(pm))
    r, t, rmse, iters, vis = masked_icp(ps, pn, pm, tgt[ti], tvis[ti], r_starts, t0, view, need, cfg.rank_iters,
                                        a.rel_tol if cfg.rank_tol is None else cfg.rank_tol, cfg)
    score = selection_score(rmse, reverse_rmse(ps, r, t, vis, tgt[ti], tvis[ti], cfg))
    sel = select_candidates(score, r, cfg.keep, math.radians(a.dedupe_deg))
    if cfg.keep_ranked > 0:  # plus the best starts as they rank, however close to a kept one
        taken = jnp.zeros(score.shape[0], bool).at[sel].set(True)
        extra = jnp.argsort(jnp.where(taken, jnp.inf, score))[:min(cfg.keep_ranked, score.shape[0] - sel.shape[0])]
        sel = jnp.concatenate([sel, extra])
    r, t, start_ids, iters = r[sel], t[sel], sel.astype(jnp.int32), iters[sel]
    if init_rotation is not None:
        ri = jnp.asarray(init_rotation, dtype).reshape(-1, 3, 3)
        ti = jnp.asarray(init_translation, dtype).reshape(-1, 3)
        ti = ti + s * jnp.einsum("eij,j->ei", ri, c_rec, precision=HI) - c_gt  # into the centred frames
        r, t = jnp.concatenate([r, ri]), jnp.concatenate([t, ti])
        start_ids = jnp.concatenate([start_ids, jnp.full(ri.shape[0], -1, jnp.int32)])
        iters = jnp.concatenate([iters, jnp.zeros(ri.shape[0], iters.dtype)])
    need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(rec_mask))
    r, t, score, rmse, it_ref, vis = refine_symmetric(src, rec_normals, rec_mask, tgt, tvis, r, t, view, need,
                                                      cfg.refine_iters, a.rel_tol, cfg,
                                                      fwd_mask=gt_mask if cfg.forward_target == "full" else None)
    iters = iters + it_ref
    full = full_forward_rmse(src, rec_mask, r, t, tgt, gt_mask, cfg)
    tied = score <= jnp.min(score) * (1.0 + cfg.tie_tol)
    best = jnp.argmin(jnp.where(tied, full, jnp.inf))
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
