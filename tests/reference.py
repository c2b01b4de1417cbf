"""Independent float64 reference implementations (numpy / scipy), used only by the tests."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

PSI = 1.533751168755204288118041


def chamfer_ref(pred: np.ndarray, gt: np.ndarray, taus=(0.005, 0.01)) -> dict:
    """PROTOCOL.md 2 in float64 with scipy cKDTree."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    d_pg, _ = cKDTree(gt).query(pred)
    d_gp, _ = cKDTree(pred).query(gt)
    out = {"acc": d_pg.mean(), "comp": d_gp.mean()}
    out["cd"] = 0.5 * (out["acc"] + out["comp"])
    out["cd_sq"] = 0.5 * ((d_pg ** 2).mean() + (d_gp ** 2).mean())
    out["cd_max"] = max(d_pg.max(), d_gp.max())
    for t in taus:
        p, r = (d_pg < t).mean(), (d_gp < t).mean()
        name = f"{t * 1000:g}mm"
        out[f"precision_{name}"], out[f"recall_{name}"] = p, r
        out[f"fscore_{name}"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return out


def pca_scale_ref(gt_vertices: np.ndarray, rec_vertices: np.ndarray) -> float:
    """Median ratio of principal standard deviations (numpy SVD of the centred vertices)."""
    def sig(v):
        v = np.asarray(v, np.float64)
        c = v - v.mean(0)
        return np.linalg.svd(c, compute_uv=False) / np.sqrt(len(v))
    return float(np.median(sig(gt_vertices) / sig(rec_vertices)))


def super_fibonacci_ref(n: int) -> np.ndarray:
    out = []
    for i in range(n):
        s = i + 0.5
        r, R = np.sqrt(s / n), np.sqrt(1 - s / n)
        a, b = 2 * np.pi * s / np.sqrt(2), 2 * np.pi * s / PSI
        out.append((r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)))
    return np.array(out)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    q = np.asarray(q, np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], -1)).as_matrix()


def kabsch_ref(src: np.ndarray, tgt: np.ndarray):
    cs, ct = src.mean(0), tgt.mean(0)
    h = (src - cs).T @ (tgt - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, ct - r @ cs


def icp_ref(src: np.ndarray, tree: cKDTree, tgt: np.ndarray, r: np.ndarray, t: np.ndarray,
            max_iters: int, rel_tol: float):
    """One start of the documented procedure (jaxeval.geometry.align module docstring), float64."""
    def corr(r, t):
        d, idx = tree.query(src @ r.T + t)
        return idx, float(np.sqrt(np.mean(d ** 2)))

    idx, rmse = corr(r, t)
    for _ in range(max_iters):
        r_new, t_new = kabsch_ref(src, tgt[idx])
        idx_new, rmse_new = corr(r_new, t_new)
        if rmse_new > rmse:
            break
        improvement = rmse - rmse_new
        r, t, idx, rmse = r_new, t_new, idx_new, rmse_new
        if improvement <= rel_tol * (rmse + improvement):
            break
    return r, t, rmse


def align_exhaustive_ref(rec: np.ndarray, gt: np.ndarray, scale: float, n_starts: int,
                         max_iters: int = 100, rel_tol: float = 1e-5):
    """Every start at full resolution with exact neighbours. Returns (rmse, R, t_centred, start, all_rmse)
    in the centred frames (source = scale * (rec - mean), target = gt - mean)."""
    src = scale * (np.asarray(rec, np.float64) - rec.mean(0))
    tgt = np.asarray(gt, np.float64) - gt.mean(0)
    tree = cKDTree(tgt)
    rots = quat_wxyz_to_matrix(super_fibonacci_ref(n_starts))
    results = [icp_ref(src, tree, tgt, r0, np.zeros(3), max_iters, rel_tol) for r0 in rots]
    rmses = np.array([res[2] for res in results])
    best = int(np.argmin(rmses))
    return rmses[best], results[best][0], results[best][1], best, rmses


def kabsch_batch_ref(src: np.ndarray, tgt: np.ndarray):
    """kabsch_ref of S problems at once: src [N, 3], tgt [S, N, 3] -> (R [S, 3, 3], t [S, 3])."""
    cs, ct = src.mean(0), tgt.mean(1)
    h = np.einsum("ni,snj->sij", src - cs, tgt - ct[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("sji,skj->sik", vt, u)))
    d[d == 0] = 1.0
    v = np.transpose(vt, (0, 2, 1)).copy()
    v[:, :, 2] *= d[:, None]
    r = np.einsum("sij,skj->sik", v, u)
    return r, ct - np.einsum("sij,j->si", r, cs)


def align_exhaustive_batched_ref(rec: np.ndarray, gt: np.ndarray, scale: float, n_starts: int,
                                 max_iters: int = 100, rel_tol: float = 1e-5, workers: int = -1):
    """``align_exhaustive_ref`` with every running start's queries in one cKDTree call (float64,
    ``workers`` threads): the same procedure (``icp_ref``) step for step. Returns (rmse, R, t, start,
    all_rmse, iters [S])."""
    src = scale * (np.asarray(rec, np.float64) - np.asarray(rec, np.float64).mean(0))
    tgt = np.asarray(gt, np.float64) - np.asarray(gt, np.float64).mean(0)
    tree = cKDTree(tgt)
    rot = quat_wxyz_to_matrix(super_fibonacci_ref(n_starts))
    s = len(rot)
    r, t = rot.copy(), np.zeros((s, 3))

    def corr(rr, tt):
        d, idx = tree.query((np.einsum("sij,nj->sni", rr, src) + tt[:, None]).reshape(-1, 3), workers=workers)
        return idx.reshape(len(rr), -1), np.sqrt(np.mean(d.reshape(len(rr), -1) ** 2, 1))

    idx, rmse = corr(r, t)
    done = np.zeros(s, bool)
    iters = np.zeros(s, int)
    for _ in range(max_iters):
        live = np.flatnonzero(~done)
        if len(live) == 0:
            break
        r_new, t_new = kabsch_batch_ref(src, tgt[idx[live]])
        idx_new, rmse_new = corr(r_new, t_new)
        worse = rmse_new > rmse[live]
        acc = live[~worse]
        imp = rmse[acc] - rmse_new[~worse]
        r[acc], t[acc], idx[acc], rmse[acc] = r_new[~worse], t_new[~worse], idx_new[~worse], rmse_new[~worse]
        iters[acc] += 1
        done[live[worse]] = True
        done[acc[imp <= rel_tol * (rmse[acc] + imp)]] = True
    best = int(np.argmin(rmse))
    return rmse[best], r[best], t[best], best, rmse, iters
