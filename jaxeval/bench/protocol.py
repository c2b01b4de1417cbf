"""The D1 protocol benchmark set and pipelines shared by the benchmarks.

``protocol_set`` builds the YCB-sized set: object k of n (default 177) is YCB mesh ``k % 21`` under
probe ``PROBE_ORDER[(k // 21) % 6]`` with probe seed ``k // 126`` (so the first 126 are every mesh
under every probe once). ``sample_set`` samples them like the runner (one compile per padding
bucket; ``host_draws``: the same procedure in numpy, the same numbers on every machine);
``score_set`` runs the jitted scale + align + Chamfer kernel in fixed-size batches;
``scipy_pipeline`` is the float64 scipy cKDTree reference of the same procedure (all CPU cores).
"""
from __future__ import annotations

import collections.abc
import dataclasses
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import align as A
from ..metrics import accuracy

PROBE_ORDER = ("oracle", "noisy", "smoothed", "inflated", "convex_hull", "flat_base_removed")


def default_models() -> Path:
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ycb_models"


_LOADED: dict = {}  # load_models' parsed meshes by (folder or file, mtime), copied out on every call


def load_models(path) -> dict:
    """{name: trimesh} from a ycb_models folder (``*/nontextured.ply``) or an .npz of
    ``<name>/v`` float32 vertices and ``<name>/f`` int32 faces (the same meshes, smaller to carry).
    Parsed once per process (the 21 ASCII PLYs take ~1.5 s); each call gets its own copies."""
    import trimesh

    path = Path(path)
    key = (str(path.resolve()), path.stat().st_mtime_ns if path.exists() else None)
    if key not in _LOADED:
        if path.suffix == ".npz":
            z = np.load(path)
            names = sorted({k.split("/")[0] for k in z.files})
            _LOADED[key] = {n: trimesh.Trimesh(z[f"{n}/v"].astype(np.float64), z[f"{n}/f"].astype(np.int64),
                                               process=False) for n in names}
        else:
            _LOADED[key] = {p.parent.name: trimesh.load(p, process=False)
                            for p in sorted(path.glob("*/nontextured.ply"))}
    return {n: m.copy() for n, m in _LOADED[key].items()}


@dataclasses.dataclass
class Item:
    object_id: str
    probe: str
    seed: int
    gt: object
    rec: object


class ProtocolSet(collections.abc.Sequence):
    """The n protocol items, each built on first access: item k depends on k alone (its mesh, probe and
    probe seed), so a slice of the 177 (``--items``, a reference row) builds only its own probes."""

    def __init__(self, models: dict, n: int):
        self.models, self.names, self.n, self._built = models, sorted(models), n, {}

    def __len__(self) -> int:
        return self.n

    def spec(self, k: int) -> tuple[str, str, int]:
        """Item k's (object_id, probe, probe seed)."""
        m = len(self.names)
        return self.names[k % m], PROBE_ORDER[(k // m) % len(PROBE_ORDER)], k // (m * len(PROBE_ORDER))

    def object_ids(self) -> list[str]:
        """The distinct ground truths of the set, sorted (no probe is built)."""
        return sorted({self.spec(k)[0] for k in range(self.n)})

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(self.n)[k]]
        k = range(self.n)[k]  # negative positions; IndexError past the end
        if k not in self._built:
            from ..datasets.base import ObjectRecord, Scene
            from ..datasets.probes import make_probe

            name, probe, seed = self.spec(k)
            rec = make_probe(probe, seed=seed).reconstruct(Scene("ycb", None, []), ObjectRecord(name),
                                                            self.models[name])
            self._built[k] = Item(name, probe, seed, self.models[name], rec)
        return self._built[k]


def protocol_set(models: dict, n: int = 177) -> ProtocolSet:
    """Object k of n: YCB mesh ``k % 21`` under probe ``PROBE_ORDER[(k // 21) % 6]``, probe seed ``k // 126``
    (module docstring), as a sequence of ``Item`` built on access."""
    return ProtocolSet(models, n)


def parse_positions(spec: str, n: int) -> list[int]:
    """Positions in a protocol set of n: a slice ``a:b:c`` or a comma list ``3,15,27``."""
    if ":" in spec:
        return list(range(n))[slice(*[int(x) if x else None for x in spec.split(":")])]
    out = [int(x) for x in spec.split(",") if x.strip()]
    if any(not 0 <= k < n for k in out):
        raise ValueError(f"positions {spec!r} outside 0..{n - 1}")
    return out


def sample_set(meshes: list, seeds: list[int], cfg: accuracy.D1Config, batch: int = 16) -> list[np.ndarray]:
    """(points [n, N, 3], normals, valid [n], sigmas [n, 3]) numpy, sampled as the runner does."""
    out = accuracy.sample_meshes(meshes, seeds, cfg, batch)
    return [np.stack([o[f] for o in out]) for f in range(4)]


def host_draws(mesh, n: int, seed: int, scale_from: str = "vertices") -> tuple:
    """Backend-independent samples of one mesh for winner checks across machines: the device sampler's
    procedure (``geometry.sampling.sample_surface_single``: faces by area, uniform barycentric
    coordinates with the u + v > 1 fold) in numpy float64 from ``numpy.random.default_rng(seed)``, rounded
    to float32 at the end; only correctly rounded elementwise operations, a sequential cumsum and exact
    sums (``math.fsum``), so the same numbers on any machine (``draws_digest`` shows it; only the 3 x 3
    eigenvalues come from LAPACK, whose last float64 bits could, rarely, change a float32 sigma). A
    device's draws of the same seed differ from a CPU's in the last bits (PERFORMANCE.md "Session 15"),
    so a GPU's winners could be checked only against a reference run on its own draws; with these, a
    reference run anywhere checks every engine. Returns (points [n, 3] f32 metres, normals [n, 3] f32, valid bool, sigmas [3] f32: the
    principal standard deviations of the vertices, or of the samples with ``scale_from="samples"``)."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    norm = np.sqrt(cr[:, 0] * cr[:, 0] + cr[:, 1] * cr[:, 1] + cr[:, 2] * cr[:, 2])
    areas = np.where(np.isfinite(norm), 0.5 * norm, 0.0)
    cdf = np.cumsum(areas)
    total = float(cdf[-1]) if len(cdf) else 0.0
    rng = np.random.default_rng(seed)
    fidx = np.clip(np.searchsorted(cdf, rng.random(n) * total, side="right"), 0, max(len(f) - 1, 0))
    r = rng.random((n, 2))
    r = np.where((r.sum(1) > 1.0)[:, None], 1.0 - r, r)
    if len(f) == 0 or not total > 0:  # no area: the first vertex, flagged invalid (as the device sampler)
        pts = np.repeat(v[:1] if len(v) else np.zeros((1, 3)), n, 0)
        nrm = np.zeros((n, 3))
    else:
        pts = a[fidx] + r[:, :1] * (b[fidx] - a[fidx]) + r[:, 1:] * (c[fidx] - a[fidx])
        nrm = cr[fidx] / np.where(norm[fidx] > 0, norm[fidx], 1.0)[:, None]
    x = v if scale_from == "vertices" else pts
    m = max(len(x), 1)
    cen = x - np.array([math.fsum(x[:, i]) / m for i in range(3)])
    # correctly rounded sums (math.fsum): no dependence on a BLAS or on SIMD summation order
    cov = np.array([[math.fsum(cen[:, i] * cen[:, j]) / m for j in range(3)] for i in range(3)])
    sig = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[::-1], 0.0))
    return pts.astype(np.float32), nrm.astype(np.float32), bool(total > 0), sig.astype(np.float32)


def sample_set_host(meshes: list, seeds: list[int], cfg: accuracy.D1Config) -> list[np.ndarray]:
    """``sample_set``'s arrays from ``host_draws`` (area sampling only)."""
    if cfg.sampling != "area":
        raise ValueError(f"host draws support sampling='area' only, not {cfg.sampling!r}")
    out = [host_draws(m, cfg.n_points, s, cfg.align.scale_from) for m, s in zip(meshes, seeds)]
    return [np.stack([np.asarray(o[f]) for o in out]) for f in range(4)]


def draws_digest(*arrays) -> str:
    """First 16 hex digits of the sha256 of the arrays' float32 bytes (in order): equal digests, equal inputs."""
    import hashlib

    h = hashlib.sha256()
    for x in arrays:
        h.update(np.ascontiguousarray(x, np.float32).tobytes())
    return h.hexdigest()[:16]


def draw_set(items: list[Item], cfg: accuracy.D1Config, batch: int, positions=None, gt_seeds=None,
             samples: str = "device") -> tuple[list, list]:
    """(rec, gt): ``sample_set``'s four arrays for every item, the ground truth's repeated per item. Seeds:
    1000 + the item's position in the protocol set (``positions``, default 0..n-1) and, for the ground
    truth, ``gt_seeds[object_id]`` (default: its rank among the items' object ids), so a slice of the set
    gets the samples the whole set gets. ``samples``: "device" (the runner's sampler, ground truth once
    per object id) or "host" (``host_draws``)."""
    if samples not in ("device", "host"):
        raise ValueError(f"samples must be 'device' or 'host', not {samples!r}")
    gt_ids = sorted({it.object_id for it in items})
    seeds = list(range(len(gt_ids))) if gt_seeds is None else [gt_seeds[g] for g in gt_ids]
    gts = [next(it.gt for it in items if it.object_id == g) for g in gt_ids]
    positions = range(len(items)) if positions is None else positions
    recs, rseeds = [it.rec for it in items], [1000 + k for k in positions]
    if samples == "host":
        gsm, rsm = sample_set_host(gts, seeds, cfg), sample_set_host(recs, rseeds, cfg)
    else:
        gsm, rsm = sample_set(gts, seeds, cfg, batch), sample_set(recs, rseeds, cfg, batch)
    where = {g: i for i, g in enumerate(gt_ids)}
    gi = np.array([where[it.object_id] for it in items])
    return rsm, [a[gi] for a in gsm]


def item_digests(rec: list, gt: list) -> list[str]:
    """Per item: ``draws_digest`` of its (rec points, rec sigmas, gt points, gt sigmas), what its winner
    depends on."""
    return [draws_digest(rec[0][k], rec[3][k], gt[0][k], gt[3][k]) for k in range(rec[0].shape[0])]


def score_set(rec: list[np.ndarray], gt: list[np.ndarray], cfg: accuracy.D1Config, batch: int) -> dict:
    """Score every item (rec/gt from ``sample_set``) in launches of ``batch`` (``accuracy.score_batches``);
    -> dict of [n] columns."""
    return accuracy.score_batches(rec, gt, cfg, batch)


def d1_pipeline(items: list[Item], cfg: accuracy.D1Config, batch: int, positions=None, gt_seeds=None,
                samples: str = "device", digests: list | None = None, draws: list | None = None) -> dict:
    """Sampling (``draw_set``) + scoring of every item, on the device. ``digests`` (a list, optional)
    receives ``item_digests`` of the draws, ``draws`` (a list, optional) the draws themselves (rec, gt)."""
    rsm, gsm = draw_set(items, cfg, batch, positions, gt_seeds, samples)
    if digests is not None:
        digests[:] = item_digests(rsm, gsm)
    if draws is not None:
        draws[:] = [rsm, gsm]
    return score_set(rsm, gsm, cfg, batch)


def rotation_deg(a, b) -> float:
    """Angle in degrees of the rotation between two 3 x 3 rotations (row-major, 9 values or [3, 3]), from
    ``|a - b|_F = 2 sqrt(2) sin(angle / 2)`` (well conditioned near 0, unlike the trace's arccos)."""
    a, b = np.asarray(a, np.float64).reshape(3, 3), np.asarray(b, np.float64).reshape(3, 3)
    return math.degrees(2.0 * math.asin(min(1.0, float(np.linalg.norm(a - b)) / (2.0 * math.sqrt(2.0)))))


def compare_winners(mine: list[dict], theirs: dict) -> dict:
    """Issue 13's winner criteria for the objects of ``mine`` (``bench d1`` winners: object, start, rmse and
    optionally rotation) found in ``theirs`` ({object: the same fields}, e.g. the float64 reference):
    same starts, the largest relative RMSE gap, how many exceed 0.1%, and where both sides give
    rotations the largest angle between winning rotations and ``misses``: objects whose winners differ
    by more than 1 degree while their RMSEs differ by more than 0.01% (two minima closer than that
    may trade places)."""
    both = [w for w in mine if w["object"] in theirs]
    rel = np.array([(w["rmse"] - theirs[w["object"]]["rmse"]) / theirs[w["object"]]["rmse"] for w in both])
    out = {"objects": len(both), "same_start": int(sum(w["start"] == theirs[w["object"]]["start"] for w in both)),
           "max_abs_rel_gap": float(np.max(np.abs(rel))) if len(both) else None,
           "over_0p1pct": int(np.sum(np.abs(rel) > 1e-3))}
    turned = [(w["object"], rotation_deg(w["rotation"], theirs[w["object"]]["rotation"]), g)
              for w, g in zip(both, rel) if "rotation" in w and "rotation" in theirs[w["object"]]]
    if turned:
        out["rotations"] = len(turned)
        out["max_rotation_deg"] = max(d for _, d, _ in turned)
        out["misses"] = [{"object": o, "deg": d, "rel_gap": float(g)} for o, d, g in turned if d > 1.0 and abs(g) > 1e-4]
    return out


# ----------------------------------------------------------------------------- float64 reference

def _kabsch64(src, tgt):
    cs, ct = src.mean(-2, keepdims=True), tgt.mean(-2, keepdims=True)
    h = np.einsum("sni,snj->sij", src - cs, tgt - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("sji,skj->sik", vt, u)))
    d[d == 0] = 1.0
    vt = vt.copy()
    vt[:, 2, :] *= d[:, None]
    r = np.einsum("sji,skj->sik", vt, u)
    return r, ct[:, 0] - np.einsum("sij,sj->si", r, cs[:, 0])


def icp64(src, tgt, r, t, max_iters: int, rel_tol: float, workers: int = -1):
    """The documented ICP (align.py) in float64 for S starts at once with one scipy cKDTree, all cores.
    src [N, 3], tgt [M, 3], r [S, 3, 3], t [S, 3] -> (r, t, rmse [S])."""
    from scipy.spatial import cKDTree

    tree = cKDTree(tgt)
    s, n = r.shape[0], src.shape[0]

    def corr(r, t, sel):
        moved = np.einsum("sij,nj->sni", r[sel], src) + t[sel][:, None]
        d, i = tree.query(moved.reshape(-1, 3), workers=workers)
        return i.reshape(len(sel), n), np.sqrt((d.reshape(len(sel), n) ** 2).mean(1))

    idx, rmse = corr(r, t, np.arange(s))
    done = np.zeros(s, bool)
    for _ in range(max_iters):
        run = np.flatnonzero(~done)
        if len(run) == 0:
            break
        r_new, t_new = _kabsch64(np.broadcast_to(src, (len(run), n, 3)), tgt[idx[run]])
        rr, tt = r.copy(), t.copy()
        rr[run], tt[run] = r_new, t_new
        i_new, rm_new = corr(rr, tt, run)
        acc = rm_new <= rmse[run]
        conv = (rmse[run] - rm_new) <= rel_tol * rmse[run]
        ok = run[acc]
        r[ok], t[ok], idx[ok], rmse[ok] = r_new[acc], t_new[acc], i_new[acc], rm_new[acc]
        done[run[~acc | conv]] = True
    return r, t, rmse


def fps64(points, n: int):
    if n == 0 or n >= len(points):
        return points
    idx = [0]
    d = np.full(len(points), np.inf)
    for _ in range(n - 1):
        d = np.minimum(d, ((points - points[idx[-1]]) ** 2).sum(1))
        idx.append(int(np.argmax(d)))
    return points[idx]


def reference_inputs(rec_pts, gt_pts, scale: float, n_starts: int):
    """The float64 references' inputs (``scipy_pipeline``, ``brute64``): the clouds centred in float64
    and the reconstruction scaled, and the start rotations. -> (c_gt [3], src [N, 3], tgt [M, 3],
    r_starts [n_starts, 3, 3]) float64 numpy."""
    from ..geometry.rotations import quat_to_matrix, super_fibonacci

    rec, gt = np.asarray(rec_pts, np.float64), np.asarray(gt_pts, np.float64)
    c_rec, c_gt = rec.mean(0), gt.mean(0)
    r_starts = np.asarray(quat_to_matrix(np.asarray(super_fibonacci(n_starts)))).astype(np.float64)
    return c_gt, scale * (rec - c_rec), gt - c_gt, r_starts


def scipy_pipeline(rec_pts, gt_pts, scale: float, cfg: A.AlignConfig, taus=(0.005, 0.01), start_ids=None,
                   inputs: str = "float64") -> dict:
    """The alignment schedule of ``cfg`` and the Chamfer family in float64 with scipy (all cores),
    from the same samples and scale. ``start_ids`` (optional): run only these of the
    ``cfg.n_starts`` starts. ``inputs="float32"``: start from what our engines receive instead, the
    centred and scaled clouds and the start rotations rounded to float32 (``align._centred`` and
    ``_start_rotations`` in JAX), so that only the arithmetic differs (on a near-symmetric object that
    rounding alone can move a start to another minimum, PERFORMANCE.md "Session 15"). Returns {"rmse",
    "start", "cd", ..., "rmse_all" (the first stage's per-start RMSE, in ``start_ids`` order)}."""
    from ..geometry.rotations import super_fibonacci

    if inputs not in ("float64", "float32"):
        raise ValueError(f"inputs must be 'float64' or 'float32', not {inputs!r}")
    c_gt, src, tgt, r_starts = reference_inputs(rec_pts, gt_pts, scale, cfg.n_starts)
    if inputs == "float32":
        ones = jnp.ones(len(rec_pts), bool)
        _, g32, s32, t32 = A._centred(jnp.asarray(rec_pts, jnp.float32), ones, jnp.asarray(gt_pts, jnp.float32),
                                        jnp.ones(len(gt_pts), bool), jnp.float32(scale))
        c_gt, src, tgt = (np.asarray(x, np.float64) for x in (g32, s32, t32))
        r_starts = np.asarray(A._start_rotations(jnp.asarray(super_fibonacci(cfg.n_starts), jnp.float32)), np.float64)
    ids = np.arange(cfg.n_starts) if start_ids is None else np.asarray(start_ids)
    r, t = r_starts[ids].copy(), np.zeros((len(ids), 3))
    first = None
    dedupe = math.radians(cfg.dedupe_deg)
    for st in cfg.stages:
        if st.restart:
            r, t = r_starts[ids].copy(), np.zeros((len(ids), 3))
        r, t, rmse = icp64(fps64(src, st.n_source), fps64(tgt, st.n_target), r, t, st.max_iters,
                           cfg.rel_tol if st.rel_tol is None else st.rel_tol)
        first = rmse.copy() if first is None else first
        sel = np.asarray(A.select_candidates(rmse, r.astype(np.float32), st.keep, dedupe))
        r, t, rmse, ids = r[sel], t[sel], rmse[sel], ids[sel]
    b = int(np.argmin(rmse))
    moved = (src @ r[b].T + t[b]) + c_gt
    return {"rmse": float(rmse[b]), "start": int(ids[b]), "rotation": r[b].ravel().tolist(), "rmse_all": first,
            **chamfer_family64(moved, gt_pts, taus)}


def chamfer_family64(moved, gt_pts, taus=(0.005, 0.01)) -> dict:
    """The float64 references' Chamfer family (scipy cKDTree, all cores) of the aligned reconstruction
    ``moved`` [N, 3] (ground-truth frame, metres) against ``gt_pts`` [M, 3]: {"cd", "cd_max",
    "fscore_<tau>mm"}."""
    from scipy.spatial import cKDTree

    gt = np.asarray(gt_pts, np.float64)
    d_pg, _ = cKDTree(gt).query(moved, workers=-1)
    d_gp, _ = cKDTree(moved).query(gt, workers=-1)
    out = {"cd": 0.5 * (d_pg.mean() + d_gp.mean()), "cd_max": max(d_pg.max(), d_gp.max())}
    for tau in taus:
        p, q = (d_pg < tau).mean(), (d_gp < tau).mean()
        out[f"fscore_{tau * 1000:g}mm"] = 2 * p * q / (p + q) if p + q > 0 else 0.0
    return out


def timed(fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    jax.block_until_ready(out)
    return out, time.perf_counter() - t0
