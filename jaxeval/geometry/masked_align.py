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

This module is the orchestration: the arithmetic of one step lives in ``masked_kernels`` (pure,
jitted), every neighbour query goes through the neighbour interface shared with ``align``
(``nn.searcher``: the target's structure built once per stage; ``nn.search_each``: the reverse
direction, one structure per start), and one generic driver (``_drive``) runs a step either in a
host loop (k-d tree, eager) or in a ``lax.while_loop`` (device backends; jittable, vmappable),
optionally *compacted*: converged starts leave, the step runs on the live starts only (padded to a
power of four on the host, ``align.block`` starts per block on a device), as in the exhaustive D1
engine. Each algorithm below is written once for both loops.

Two steps (``masked_kernels``):

- *forward* masked ICP (``masked_icp``): ``vis(T)``, ``nn(T)`` -> Kabsch fit on the visible points
  -> ``T'``; the step is kept while the RMSE over the old visible set does not grow.
- *symmetric* masked ICP (``refine_symmetric``): both correspondence sets (visible source -> target,
  visible target -> visible moved source) refitted together, objective ``(fwd^2 + rev^2) / 2`` (the
  selection score), same acceptance rule.

A start with fewer visible points than ``max(min_visible, min_visible_ratio x expected)`` scores
``inf``.

Engines (``MaskedAlignConfig.engine``, ``occlusion.engine``):

- ``exhaustive`` (profile=paper): every start (and the optional D1 candidates) iterated by symmetric
  masked ICP at full resolution to the convergence test (``refine_iters``, ``align.rel_tol``),
  compacted (converged starts leave), exact neighbours in both directions; the lowest score wins
  (near-ties below). Nothing is pruned or ranked on subsets.
- ``ranked`` (the CPU default, an approximation): rank all starts on ``rank_source`` points by
  forward masked ICP (``rank_iters``, ``rank_tol``) against ``rank_target`` FPS visible
  ground-truth points, by ``selection_score`` (forward masked RMSE and the coverage term
  ``reverse_rmse``), refine the ``keep`` best distinct basins plus the next ``keep_ranked`` starts as
  ranked (no basin dedupe: a nearly symmetric visible part puts the true basin within
  ``dedupe_deg`` of a better-ranked wrong one) by symmetric masked ICP at full resolution.

Both break near-ties (``tie_tol``) by the full-surface forward RMSE: a visible part can have a
symmetry the object lacks (025_mug in YCB-Video frame 000001 with its handle hidden: rotations about
the mug axis all fit the visible part within 1-4%). The symmetric step's forward term
(``forward_target="full"``) takes each visible reconstruction point to the nearest point of the
WHOLE ground truth: a visible point must lie on the surface, not on the part the disc rule calls
visible, so the two visible sets' boundaries bias the fit less; the reverse (coverage) term stays
visible ground truth -> visible reconstruction.

After the winner is found, ``symmetric_best`` tries the declared symmetric equivalents ``S o T`` of
the ground truth (``datasets.symmetry``) and keeps the lowest full-surface RMSE (all reconstruction
samples to all ground-truth samples), recording which one was chosen (0 = identity).

``align.loop="host"`` (CPU default: k-d tree neighbours, jitted arithmetic per iteration) or
``"device"`` (one ``lax.while_loop`` per stage; brute force / grid / pallas neighbours).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import masked_kernels as K
from .align import AlignConfig, Alignment, _bucket, _host_threads, select_candidates
from .masked_kernels import View, gt_visible_disc, occluders, selection_score  # noqa: F401  (public here)
from .nn import safe_sqrt, search_each, searcher
from .rotations import quat_to_matrix, super_fibonacci
from .visibility import VisibilityConfig
from ..types import to_device

HI = jax.lax.Precision.HIGHEST
ENGINES = ("ranked", "exhaustive")
MIN_LAUNCH = 16  # host compaction: launches of at least this many starts (fewer shapes, fewer compiles)


@dataclasses.dataclass(frozen=True)
class MaskedAlignConfig:
    """Static masked-ICP settings (hashable). ``align`` supplies starts, tolerances and the
    neighbour backend exactly as for D1; ``visibility`` the z-buffer rule; ``engine`` the schedule
    (module docstring)."""

    align: AlignConfig = AlignConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    engine: str = "ranked"  # "exhaustive": every start refined at full resolution | "ranked": subsets, then the best
    min_visible: int = 8
    min_visible_ratio: float = 0.25
    rank_source: int = 1024  # ranked: FPS reconstruction points per start (0 = all)
    rank_target: int = 2048  # ranked: FPS visible ground-truth points (0 = all)
    rank_iters: int = 20  # ranked: masked-ICP iterations from every start
    rank_tol: float | None = 1e-3  # ranked: convergence tolerance (None: AlignConfig.rel_tol)
    keep: int = 8  # ranked: candidates refined by symmetric masked ICP at full resolution (distinct basins) ...
    keep_ranked: int = 4  # ... plus this many more of the best-ranked starts, without the basin dedupe
    refine_iters: int = 50  # symmetric masked ICP iterations (both engines)
    tie_tol: float = 0.3  # refined candidates within (1 + tie_tol) x the best score are tied (conf/occlusion's default) ...
    # ... and the tie goes to the lowest full-surface forward RMSE (module docstring)
    forward_target: str = "full"  # refinement's forward term: visible source -> "full" | "visible" ground truth


def _backend(a: AlignConfig):
    """(host loop?, neighbour method) of an alignment config (resolved if still "auto")."""
    if a.loop == "auto" or a.nn_method == "auto":
        a = a.resolved()
    return a.loop == "host", a.nn_method


def _rows(search, moved, live, host: bool):
    """Nearest target index of every moved source point [S, n, 3] -> [S, n] through ``search``
    (an ``nn.searcher``). Host loop: only the ``live`` [S] starts are searched (the others come back
    0; their step is not accepted); device loop: every start (static shapes)."""
    s_, n = moved.shape[:2]
    if not host:
        return search(moved.reshape(s_ * n, 3)).reshape(s_, n)
    live = np.asarray(live, bool)
    idx = np.zeros((s_, n), np.int32)
    if live.any():
        idx[live] = np.asarray(search(np.asarray(moved)[live].reshape(-1, 3))).reshape(-1, n)
    return to_device(idx)


def _forward_rows(tgt, tgt_mask, src, src_mask, n_starts: int, host: bool, method: str, tile: int,
                  warm: bool = True):
    """The forward correspondences of ``n_starts`` starts: ``rows(moved [S, n, 3], live [S]) -> idx
    [S, n]`` (``_rows``' contract; row s is start s, so the state must not be compacted). On the host
    with the k-d tree and numba (``warm``): one ``host_nn.WarmKNN`` for all starts and iterations, the
    D1 host engine's search (per start and point a list of its nearest target points, re-used while
    the move since the last search certifies it: exact, float64 distances, lowest index on ties),
    since ICP moves most points little from one iteration to the next; else a plain ``searcher``."""
    from . import host_nn

    if host and warm and method == "kdtree" and host_nn.AVAILABLE:
        n = src.shape[0]
        knn = host_nn.WarmKNN(tgt, tgt_mask, n_starts, n, order=host_nn.query_order(np.asarray(src)))
        valid = np.asarray(src_mask, bool)

        def rows(moved, live):
            live = np.flatnonzero(np.asarray(live, bool))
            idx = np.zeros((n_starts, n), np.int32)
            if len(live):
                with _host_threads(len(live) * n):  # one numba thread for small launches (align's rule)
                    idx[live] = knn.step(np.asarray(moved)[live], live, valid)
            return to_device(idx)

        return rows
    fwd = searcher(tgt, tgt_mask, method, tile)
    return lambda moved, live: _rows(fwd, moved, live, host)


def _drive(step, state, max_iters: int, host: bool, compact: bool, block: int, done_at: int):
    """Iterate ``step`` (a tuple of per-start arrays [S, ...] -> the same) until every start is done
    (``state[done_at]``) or ``max_iters``. Host: a Python loop; device: ``lax.while_loop``.
    ``compact``: the step sees the live starts only (host: gathered and padded to a power of four;
    device: sorted to the front, ``ceil(live / block)`` blocks of ``block``; at least ``MIN_LAUNCH`` on the host); a done start's state
    never changes, so compaction changes the cost, not the result."""
    s_ = state[done_at].shape[0]
    if host:
        for _ in range(max_iters):
            done = np.asarray(state[done_at])
            if done.all():
                break
            if not compact:
                state = step(state)
                continue
            live = np.flatnonzero(~done)
            cap = min(s_, max(MIN_LAUNCH, _bucket(len(live), s_)))
            sel = to_device(np.concatenate([live, np.full(cap - len(live), live[0])]))
            state = _put(state, sel, step(_take(state, sel)))  # pads repeat live[0]: same input, same row
        return state
    if not compact:
        def body(c):
            return c[0] + 1, step(c[1])
    else:
        b = min(block, s_)
        pad = -(-s_ // b) * b - s_
        if pad:
            state = tuple(jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)]) for x in state)
            state = state[:done_at] + (state[done_at] | (jnp.arange(s_ + pad) >= s_),) + state[done_at + 1:]

        def one_block(j, c):
            st, order = c
            ids = jax.lax.dynamic_slice(order, (j * b,), (b,))
            sub = step(tuple(x[ids] for x in st))
            return tuple(x.at[ids].set(y) for x, y in zip(st, sub)), order

        def body(c):
            done = c[1][done_at]
            order = jnp.argsort(done, stable=True).astype(jnp.int32)  # live starts first
            st, _ = jax.lax.fori_loop(0, (jnp.sum(~done) + b - 1) // b, one_block, (c[1], order))
            return c[0] + 1, st

    _, state = jax.lax.while_loop(lambda c: (c[0] < max_iters) & ~jnp.all(c[1][done_at]), body,
                                  (jnp.int32(0), state))
    return tuple(x[:s_] for x in state)


_take = jax.jit(lambda st, sel: tuple(x[sel] for x in st))
_put = jax.jit(lambda st, sel, sub: tuple(x.at[sel].set(y) for x, y in zip(st, sub)))


def masked_icp(src, nrm, mask, tgt, tgt_mask, r0, t0, view: View, need, max_iters: int, rel_tol: float,
               cfg: MaskedAlignConfig, occ=None):
    """Forward masked point-to-point ICP from S starts at once. src, nrm [n, 3] (scaled, centred
    reconstruction samples and their normals); mask [n]; tgt [m, 3] centred ground truth with
    tgt_mask [m] (its visible points); r0 [S, 3, 3]; t0 [S, 3]; need [] minimum visible count;
    occ: (points, normals, mask, spacing) of the z-buffer's occluder cloud in the source frame
    (default the source itself, ``occluders``). The visible set of every start is recomputed after
    every update. Returns (R [S, 3, 3], t [S, 3], rmse [S] masked, iters [S], visible [S, n] bool)."""
    host, method = _backend(cfg.align)
    vcfg = cfg.visibility
    occ = occluders(src, nrm, mask) if occ is None else occ
    s_ = r0.shape[0]
    fwd = _forward_rows(tgt, tgt_mask, src, mask, s_, host, method, cfg.align.tile)
    moved, vis = K.see(src, nrm, mask, occ, r0, t0, view, vcfg)
    idx = fwd(moved, np.ones(s_, bool))
    state = (r0, t0, idx, vis, K.masked_rmse_jit(moved, tgt, idx, vis), jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))

    def step(st):
        r_new, t_new, moved, vis_new = K.fit_and_see(src, nrm, mask, occ, tgt, st[2], st[3], view, vcfg)
        idx_new = fwd(moved, ~st[5])
        rmse_new, fixed_new = K.forward_scores(moved, tgt, idx_new, vis_new, st[3])
        return K.forward_accept(st, r_new, t_new, idx_new, vis_new, rmse_new, fixed_new, rel_tol=rel_tol)

    r, t, _, vis, rmse, _, iters = _drive(step, state, max_iters, host, False, cfg.align.block, 5)
    rmse = jnp.where(jnp.sum(vis, -1) >= need, rmse, jnp.inf)  # too few visible: hidden, not fitted
    return r, t, rmse, iters, vis


def reverse_rmse(src, r, t, vis, tgt, tgt_mask, cfg: MaskedAlignConfig):
    """[S] RMSE from the visible ground-truth points to the nearest *visible* moved source point of
    each start (inf where a start sees no point): the coverage term that stops a start from winning
    by hiding most of the reconstruction outside the mask."""
    _, method = _backend(cfg.align)
    moved = K.move(src, r, t)
    ridx = search_each(tgt, tgt_mask, moved, vis, method, cfg.align.tile)
    return K.coverage_rmse_jit(moved, vis, tgt, tgt_mask, ridx)


def refine_symmetric(src, nrm, mask, tgt, tvis, r0, t0, view: View, need, max_iters: int, rel_tol: float,
                     cfg: MaskedAlignConfig, occ=None, tau=jnp.inf, fwd_mask=None, compact: bool = False):
    """Symmetric masked ICP of S starts at full resolution. Every iteration recomputes each start's
    visible set, finds both correspondence sets (visible source -> nearest point of ``fwd_mask``'s
    target (default ``tvis``), visible target -> nearest visible moved source) and refits with
    ``masked_kernels.sym_fit``; the objective is ``selection_score``'s (fwd^2 + rev^2) / 2, so
    refinement and ranking agree, and its fixed point does not drift where the two visible sets'
    boundaries differ (the forward-only fit is pulled inwards there). Steps are kept while the
    objective over the *old* visible set does not grow (monotone for a fixed set); the state then
    takes the new set. ``tau`` [] metres: truncated squares, pairs farther than tau cost tau^2 and
    drop out of the fit. ``compact``: converged starts leave the launch (``_drive``).
    Returns (R [S, 3, 3], t [S, 3], score [S] (inf below ``need`` visible), fwd [S] masked RMSE,
    iters [S], visible [S, n])."""
    host, method = _backend(cfg.align)
    tile = cfg.align.tile
    vcfg = cfg.visibility
    occ = occluders(src, nrm, mask) if occ is None else occ
    s_ = r0.shape[0]
    tau = to_device(tau, src.dtype)
    fwd = _forward_rows(tgt, tvis if fwd_mask is None else fwd_mask, src, mask, s_, host, method, tile, warm=not compact)

    def rev(moved, vis, live):
        return search_each(tgt, tvis, moved, vis & to_device(live)[:, None], method, tile)

    def step(st):
        r, t, vis, fidx, ridx, _, done, _ = st
        live = ~done
        r_new, t_new = K.sym_fit(src, tgt, tvis, vis, fidx, ridx, r, t, tau)
        moved, vis_new = K.see(src, nrm, mask, occ, r_new, t_new, view, vcfg)
        fidx_new = fwd(moved, live)
        f_old, r_old = K.sym_terms(moved, tgt, tvis, vis, fidx_new, rev(moved, vis, live), tau)
        ridx_new = rev(moved, vis_new, live)
        f_new, r_new_ = K.sym_terms(moved, tgt, tvis, vis_new, fidx_new, ridx_new, tau)
        return K.sym_accept(st, r_new, t_new, vis_new, fidx_new, ridx_new, 0.5 * (f_new + r_new_),
                            0.5 * (f_old + r_old), rel_tol=rel_tol)

    moved, vis = K.see(src, nrm, mask, occ, r0, t0, view, vcfg)
    live = np.ones(s_, bool)
    fidx, ridx = fwd(moved, live), rev(moved, vis, live)
    f0, rv0 = K.sym_terms(moved, tgt, tvis, vis, fidx, ridx, tau)
    st = (r0, t0, vis, fidx, ridx, 0.5 * (f0 + rv0), jnp.zeros(s_, bool), jnp.zeros(s_, jnp.int32))
    r, t, vis, fidx, _, obj, _, iters = _drive(step, st, max_iters, host, compact, cfg.align.block, 6)
    fwd_rmse = K.masked_rmse_jit(K.move(src, r, t), tgt, fidx, vis)
    ok = jnp.sum(vis, -1) >= need
    return r, t, jnp.where(ok, safe_sqrt(obj), jnp.inf), jnp.where(ok, fwd_rmse, jnp.inf), iters, vis


def full_forward_rmse(src, mask, r, t, tgt, tgt_mask, cfg: MaskedAlignConfig):
    """[S] RMSE of every (valid) moved source point to the nearest ground-truth point of the whole
    surface: the tie-break between candidates whose masked scores are equal within noise (a visible
    part with a symmetry the whole object lacks, e.g. a mug whose handle is hidden)."""
    _, method = _backend(cfg.align)
    moved = K.move(src, r, t)
    s_, n = moved.shape[:2]
    idx = searcher(tgt, tgt_mask, method, cfg.align.tile)(moved.reshape(s_ * n, 3)).reshape(s_, n)
    return K.full_rmse(moved, tgt, idx, mask)


def masked_align_single(rec, rec_normals, rec_mask, gt, gt_mask, gt_visible, scale, view: View,
                        cfg: MaskedAlignConfig = MaskedAlignConfig(), init_rotation=None, init_translation=None):
    """Masked alignment of one object.

    rec, rec_normals [N, 3] reconstruction samples (own frame) with mask [N]; gt [M, 3] ground-truth
    samples (object frame) with mask [M] and gt_visible [M] (its visible set for ICP, preferably
    ``gt_visible_disc``: the same rule as the reconstruction's, so that both sets end at the same
    boundaries under the true transform); scale [] (D1's vertex-PCA scale or given); view: ``View``
    (its ``c_gt`` is overwritten with the ground-truth centroid).

    ``cfg.engine == "exhaustive"``: every one of the ``n_starts`` starts (and the init candidates)
    refined by symmetric masked ICP (``refine_symmetric``, compacted) at full resolution to the
    convergence test. ``"ranked"`` (a documented deviation from D1's coarse-to-fine stages, whose
    64-point first stage leaves ~10 visible points per start and ranks on noise): (1) *rank*: forward
    masked ICP from all starts at once on ``rank_source`` FPS reconstruction points (they are also
    the z-buffer's occluders) against ``rank_target`` FPS visible ground-truth points, ``rank_iters``
    iterations, ranked by ``selection_score`` (forward masked RMSE and the coverage term
    ``reverse_rmse``: with masks the forward RMSE alone rewards transforms that hide most of the
    reconstruction); (2) *refine*: the ``keep`` best (rotations closer than ``dedupe_deg`` count as
    one) plus ``keep_ranked`` by symmetric masked ICP at full resolution. Both: the lowest refined
    score wins, near-ties (``tie_tol``) to the lowest full-surface forward RMSE.
    ``init_rotation [E, 3, 3]`` / ``init_translation [E, 3]`` (optional, ``y = scale R x + t`` into
    the ground-truth frame, e.g. D1's unmasked winner) join the refined candidates as they are
    (start index -1): where the unmasked alignment is already right (complete reconstructions) the
    masked refinement keeps it, where it is wrong (partial ones) the masked candidates win.
    Returns (Alignment with ``y = s R x + t`` into the ground-truth frame and the masked forward
    RMSE, dict with ``visible_count`` [] reconstruction points visible under the winner and ``score``
    [] its selection score)."""
    if cfg.engine not in ENGINES:
        raise ValueError(f"unknown masked-ICP engine {cfg.engine!r} ({' | '.join(ENGINES)})")
    a = cfg.align.resolved(traced=isinstance(rec, jax.core.Tracer))
    cfg = dataclasses.replace(cfg, align=a)
    dtype = rec.dtype
    s = to_device(scale, dtype)
    w_r = rec_mask.astype(dtype)
    c_rec = jnp.sum(rec * w_r[:, None], 0) / jnp.maximum(jnp.sum(w_r), 1.0)
    w_g = gt_mask.astype(dtype)
    c_gt = jnp.sum(gt * w_g[:, None], 0) / jnp.maximum(jnp.sum(w_g), 1.0)
    view = dataclasses.replace(view, c_gt=c_gt)
    src = s * (rec - c_rec)
    tgt = gt - c_gt
    tvis = gt_visible & gt_mask
    share = jnp.sum(tvis) / jnp.maximum(jnp.sum(gt_mask), 1)

    r = quat_to_matrix(to_device(super_fibonacci(a.n_starts), dtype))
    t = jnp.zeros((a.n_starts, 3), dtype)
    start_ids = jnp.arange(a.n_starts, dtype=jnp.int32)
    iters = jnp.zeros(a.n_starts, jnp.int32)
    if cfg.engine == "ranked":
        r, t, start_ids, iters = _rank(src, rec_normals, rec_mask, tgt, tvis, share, r, t, view, cfg)
    if init_rotation is not None:
        ri = to_device(init_rotation, dtype).reshape(-1, 3, 3)
        ti = to_device(init_translation, dtype).reshape(-1, 3)
        ti = ti + s * jnp.einsum("eij,j->ei", ri, c_rec, precision=HI) - c_gt  # into the centred frames
        r, t = jnp.concatenate([r, ri]), jnp.concatenate([t, ti])
        start_ids = jnp.concatenate([start_ids, jnp.full(ri.shape[0], -1, jnp.int32)])
        iters = jnp.concatenate([iters, jnp.zeros(ri.shape[0], iters.dtype)])
    need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(rec_mask))
    r, t, score, rmse, it_ref, vis = refine_symmetric(src, rec_normals, rec_mask, tgt, tvis, r, t, view, need,
                                                      cfg.refine_iters, a.rel_tol, cfg,
                                                      fwd_mask=gt_mask if cfg.forward_target == "full" else None,
                                                      compact=cfg.engine == "exhaustive")
    iters = iters + it_ref
    best = pick(score, full_forward_rmse(src, rec_mask, r, t, tgt, gt_mask, cfg), cfg.tie_tol)
    rb, tb = r[best], t[best]
    trans = tb + c_gt - s * jnp.matmul(rb, c_rec, precision=HI)
    al = Alignment(scale=s, rotation=rb, translation=trans, rmse=rmse[best], start=start_ids[best], iters=iters[best])
    return al, {"visible_count": jnp.sum(vis[best]), "score": score[best]}


def pick(score, full, tie_tol: float):
    """[] index of the winner: among the candidates whose score [S] is within (1 + tie_tol) of the
    lowest, the lowest full-surface forward RMSE full [S]."""
    tied = score <= jnp.min(score) * (1.0 + tie_tol)
    return jnp.argmin(jnp.where(tied, full, jnp.inf))


def _rank(src, nrm, mask, tgt, tvis, share, r0, t0, view: View, cfg: MaskedAlignConfig):
    """The ranked engine's first stage (``masked_align_single``): forward masked ICP of every start
    on FPS subsets, ranked by ``selection_score`` -> the candidates to refine (R [k, 3, 3],
    t [k, 3], start ids [k], iterations [k])."""
    a = cfg.align
    si = K.fps_indices(src, mask, cfg.rank_source)
    ti = K.fps_indices(tgt, tvis, cfg.rank_target)
    ps, pn, pm = src[si], nrm[si], mask[si]
    need = jnp.maximum(cfg.min_visible, cfg.min_visible_ratio * share * jnp.sum(pm))
    r, t, rmse, iters, vis = masked_icp(ps, pn, pm, tgt[ti], tvis[ti], r0, t0, view, need, cfg.rank_iters,
                                        a.rel_tol if cfg.rank_tol is None else cfg.rank_tol, cfg)
    score = selection_score(rmse, reverse_rmse(ps, r, t, vis, tgt[ti], tvis[ti], cfg))
    sel = select_candidates(score, r, cfg.keep, math.radians(a.dedupe_deg))
    if cfg.keep_ranked > 0:  # plus the best starts as they rank, however close to a kept one
        taken = jnp.zeros(score.shape[0], bool).at[sel].set(True)
        extra = jnp.argsort(jnp.where(taken, jnp.inf, score))[:min(cfg.keep_ranked, score.shape[0] - sel.shape[0])]
        sel = jnp.concatenate([sel, extra])
    return r[sel], t[sel], sel.astype(jnp.int32), iters[sel]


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
    idx = searcher(gt, gt_mask, nn_method, tile)(moved.reshape(k * n, 3)).reshape(k, n)
    rmse = jnp.where(sym_mask, K.full_rmse(moved, gt, idx, rec_mask), jnp.inf)
    best = jnp.argmin(rmse).astype(jnp.int32)
    out = Alignment(scale=al.scale, rotation=r_c[best], translation=t_c[best], rmse=rmse[best], start=al.start,
                    iters=al.iters)
    return out, best, rmse
