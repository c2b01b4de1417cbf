"""A second float64 exhaustive reference, for an accelerator: ``protocol.icp64``'s ICP with brute-force
correspondences in JAX's float64 (x64), so a GPU can check all 177 protocol objects in minutes where
scipy's cKDTree takes 84-3,600 s per object on CPU cores (16 or 2).

It shares nothing with the engines under test but the protocol: no k-d tree, no grid, no bounds, no
certified re-use, no float32 anywhere after the inputs. Every query is compared with every target
point (``d2 = sum((q - p)^2)`` in float64, the first minimum), every start runs ``icp64``'s loop
(Kabsch on the matches, accept if the RMSE does not rise, stop when it rises or falls by at most
``rel_tol``, at most ``max_iters`` times) and the inputs are ``protocol.scipy_pipeline``'s float64
ones. Tests check it against ``icp64`` start by start on real YCB meshes (``tests/test_bench_d1.py``);
on the GPU it is checked again against ``scipy_pipeline``'s rows of the same draws (digests).

Host side: the starts still running are gathered into launches of a multiple of ``bucket`` starts (or
all S; padded by repeating one), so the cost follows the live starts; one compile per launch size.
Kernels run under ``jax.enable_x64(True)`` only (``_x64``), so importing this module changes nothing else.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import align as A


def _x64():
    """JAX's float64 mode for the enclosed block (``jax.enable_x64``; older JAX: ``jax.experimental``'s)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64

    return enable_x64()


def _nn64(queries, tgt, chunk: int):
    """Brute-force nearest target of each query, float64. queries [Q, 3], tgt [M, 3] -> (idx [Q] int32,
    d2 [Q]: squared distance); Q a multiple of ``chunk``."""
    tx, ty, tz = tgt[:, 0], tgt[:, 1], tgt[:, 2]

    def one(q):  # [chunk, 3]
        # three elementwise squares, no reduction over the coordinates, so that XLA fuses the [chunk, M]
        # distances into the argmin's reduction instead of writing them out
        d2 = (q[:, 0:1] - tx) ** 2 + (q[:, 1:2] - ty) ** 2 + (q[:, 2:3] - tz) ** 2
        i = jnp.argmin(d2, axis=1).astype(jnp.int32)
        return i, jnp.sum((q - tgt[i]) ** 2, axis=-1)

    i, d2 = jax.lax.map(one, queries.reshape(-1, chunk, 3))
    return i.reshape(-1), d2.reshape(-1)


def _corr(src, tgt, r, t, chunk: int):
    """Matches and RMSE of S posed copies of src. src [N, 3], tgt [M, 3], r [S, 3, 3], t [S, 3] ->
    (idx [S, N], rmse [S])."""
    s, n = r.shape[0], src.shape[0]
    moved = (jnp.einsum("sij,nj->sni", r, src) + t[:, None, :]).reshape(-1, 3)
    pad = (-moved.shape[0]) % chunk
    idx, d2 = _nn64(jnp.concatenate([moved, jnp.zeros((pad, 3), moved.dtype)]), tgt, chunk)
    return idx[: s * n].reshape(s, n), jnp.sqrt(jnp.mean(d2[: s * n].reshape(s, n), axis=1))


def _kabsch(src, matched):
    """``protocol._kabsch64`` in JAX: src [N, 3], matched [S, N, 3] -> (r [S, 3, 3], t [S, 3])."""
    cs, ct = jnp.mean(src, 0), jnp.mean(matched, 1)
    h = jnp.einsum("ni,snj->sij", src - cs, matched - ct[:, None, :])
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(jnp.einsum("sji,skj->sik", vt, u)))
    d = jnp.where(d == 0, 1.0, d)
    vt = vt.at[:, 2, :].multiply(d[:, None])
    r = jnp.einsum("sji,skj->sik", vt, u)
    return r, ct - jnp.einsum("sij,j->si", r, cs)


@functools.partial(jax.jit, static_argnames="chunk")
def _first(src, tgt, r, t, chunk: int):
    return _corr(src, tgt, r, t, chunk)


@functools.partial(jax.jit, static_argnames="chunk", donate_argnums=(2, 3, 4, 5))
def _step(src, tgt, r, t, idx, rmse, sel, rel_tol, chunk: int):
    """One ICP iteration of the starts ``sel`` [b] (repeats allowed: they compute the same values):
    returns the updated (r, t, idx, rmse) of all starts and ``stop`` [b]."""
    r_new, t_new = _kabsch(src, tgt[idx[sel]])
    i_new, rm_new = _corr(src, tgt, r_new, t_new, chunk)
    old = rmse[sel]
    acc = rm_new <= old
    stop = ~acc | ((old - rm_new) <= rel_tol * old)
    r = r.at[sel].set(jnp.where(acc[:, None, None], r_new, r[sel]))
    t = t.at[sel].set(jnp.where(acc[:, None], t_new, t[sel]))
    idx = idx.at[sel].set(jnp.where(acc[:, None], i_new, idx[sel]))
    rmse = rmse.at[sel].set(jnp.where(acc, rm_new, old))
    return r, t, idx, rmse, stop


def icp_brute64(src, tgt, r, t, max_iters: int, rel_tol: float, chunk: int = 16384, bucket: int = 64):
    """``protocol.icp64`` with brute-force float64 correspondences on JAX's default device.
    src [N, 3], tgt [M, 3], r [S, 3, 3], t [S, 3] (numpy, any float) -> (r, t, rmse [S], iters [S]) numpy
    float64; iters: the Kabsch steps each start took (accepted or not)."""
    s = r.shape[0]
    with _x64():
        f64 = lambda x: jnp.asarray(np.asarray(x, np.float64))  # noqa: E731
        src_d, tgt_d, r_d, t_d = f64(src), f64(tgt), f64(r), f64(t)
        chunk = int(min(chunk, -(-src.shape[0] * s // 8) * 8))
        idx, rmse = _first(src_d, tgt_d, r_d, t_d, chunk=chunk)
        done = np.zeros(s, bool)
        iters = np.zeros(s, np.int64)
        for _ in range(max_iters):
            run = np.flatnonzero(~done)
            if len(run) == 0:
                break
            b = min(-(-len(run) // bucket) * bucket, s)
            sel = np.concatenate([run, np.full(b - len(run), run[0])]).astype(np.int32)
            r_d, t_d, idx, rmse, stop = _step(src_d, tgt_d, r_d, t_d, idx, rmse, jnp.asarray(sel),
                                              jnp.float64(rel_tol), chunk=chunk)
            iters[run] += 1
            done[run[np.asarray(stop)[: len(run)]]] = True
        return np.asarray(r_d), np.asarray(t_d), np.asarray(rmse), iters


def brute64_pipeline(rec_pts, gt_pts, scale: float, cfg: A.AlignConfig, taus=(0.005, 0.01), start_ids=None,
                     **kw) -> dict:
    """``protocol.scipy_pipeline``'s exhaustive alignment (one stage over all points, keep 1) with
    ``icp_brute64``: the same float64 inputs and starts, the winner picked as there (the lowest RMSE
    rounded to float32, the first start among equals), the same Chamfer family of the winner. ->
    {"rmse", "start", "rotation", "rmse_all", "cd", "cd_max", "fscore_<tau>mm", "iterations": Kabsch
    steps over all starts}."""
    from .protocol import chamfer_family64, reference_inputs

    if len(cfg.stages) != 1 or cfg.stages[0].n_source or cfg.stages[0].n_target:
        raise ValueError("brute64_pipeline runs the exhaustive schedule only: one stage over all points")
    st = cfg.stages[0]
    c_gt, src, tgt, r_starts = reference_inputs(rec_pts, gt_pts, scale, cfg.n_starts)
    ids = np.arange(cfg.n_starts) if start_ids is None else np.asarray(start_ids)
    r, t, rmse, iters = icp_brute64(src, tgt, r_starts[ids], np.zeros((len(ids), 3)), st.max_iters,
                                    cfg.rel_tol if st.rel_tol is None else st.rel_tol, **kw)
    b = int(np.argsort(rmse.astype(np.float32), kind="stable")[0])
    return {"rmse": float(rmse[b]), "start": int(ids[b]), "rotation": r[b].ravel().tolist(),
            "rmse_all": rmse, "iterations": int(iters.sum()),
            **chamfer_family64(src @ r[b].T + t[b] + c_gt, gt_pts, taus)}
