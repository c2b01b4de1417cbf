"""Object-level alignment (PROTOCOL.md section 3): PCA scale, super-Fibonacci starts, ICP from every
start at once, winner by lowest RMSE.

The similarity maps reconstruction coordinates x to ground-truth coordinates: ``y = s R x + t``.

ICP per start (the procedure the exhaustive reference reproduces exactly):
    T <- T0; nn, rmse <- correspond(T)
    repeat up to ``max_iters`` times:
        T' <- kabsch(source, target[nn]);  nn', rmse' <- correspond(T')
        if rmse' > rmse: stop (keep T)            # numerical increase
        T, nn, rmse <- T', nn', rmse'
        if (rmse_old - rmse) <= rel_tol * rmse_old: stop
RMSE = sqrt(mean |T(p) - nn(T(p))|^2) over all (valid) source points.

Coarse-to-fine schedule (pruning of hopeless starts): stage 1 runs every start on small
farthest-point subsets of both clouds; the ``keep`` lowest-RMSE starts (greedy suppression of
near-duplicate end rotations) survive into the next, larger stage, where by default they rerun from
their own start rotation (``Stage.restart``), so the last, full-resolution stage computes exactly the
exhaustive procedure's result for every start it keeps. The winner is the lowest full-resolution
RMSE; it equals the exhaustive winner whenever that start survives the pruning, which the tests
check against the exhaustive float64 procedure (every start, full clouds, exact neighbours).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from .nn import (DEFAULT_TILE, HostKDTree, accelerator_default, nn_index, resolve_method, safe_sqrt, searcher,
                 single_method, traced_method)
from .rotations import best_rotation, quat_to_matrix, rotation_angle, super_fibonacci
from .sampling import farthest_point_sampling
from ..types import to_device

# float32 matmuls at full precision: GPUs default to TF32, which picks wrong nearest neighbours
HI = jax.lax.Precision.HIGHEST

# the exhaustive engine's neighbour search on an accelerator for nn_method="auto": None means the Delaunay
# walk on a GPU (nn_walk: 2.1x the bounded Pallas kernel over the D1 pass on an H100, the same winners
# against the float64 reference; PERFORMANCE.md session 19) and nn.accelerator_default() elsewhere;
# JAXEVAL_AUTO_EXHAUSTIVE_NN=brute|grid|pallas|walk overrides
AUTO_EXHAUSTIVE_ACCELERATOR = os.environ.get("JAXEVAL_AUTO_EXHAUSTIVE_NN") or None

# The name of the vmap axis over objects (``align``, ``accuracy.score_kernel``). Under a vmap with a batched
# predicate, a while loop runs every object until the last one is done and selects, on every trip, the
# whole carry between each object's new and old state (JAX's batching rule): in the exhaustive engine that
# is the [B, 512, n] neighbour indices once per block of starts (an H100 profile of the D1 pass, session
# 22: ~12% of device time in that select). ``uniform_trips`` gives the loops one trip count for the named
# axis instead; an object's trips past its own count change nothing (its blocks are inactive, its done
# starts keep their state), so the results are the same, bit for bit. JAXEVAL_UNIFORM_TRIPS=0: the select.
OBJECTS = "objects"
UNIFORM_TRIPS = os.environ.get("JAXEVAL_UNIFORM_TRIPS", "1") != "0"


def uniform_trips(n):
    """``n`` (an int32 trip count, or a bool "go on") as its maximum over the vmap axis ``OBJECTS`` when
    traced under it, else ``n`` unchanged (no such axis: nothing to make uniform)."""
    if not UNIFORM_TRIPS:
        return n
    try:
        if n.dtype == jnp.bool_:
            return jax.lax.pmax(n.astype(jnp.int32), OBJECTS) > 0
        return jax.lax.pmax(n, OBJECTS)
    except NameError:  # not under a vmap named OBJECTS
        return n


@dataclasses.dataclass(frozen=True)
class Stage:
    """One ICP stage: source/target subset sizes (0 = all points), iteration budget, and how many
    candidates survive into the next stage."""

    n_source: int
    n_target: int
    max_iters: int
    keep: int
    restart: bool = True  # survivors restart from their original start (True) or continue (False)
    rel_tol: float | None = None  # convergence tolerance of this stage (None: AlignConfig.rel_tol)


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """Static alignment settings (hashable, so usable as a jit static argument). The defaults are the
    paper's exact procedure, as the CLI's (conf/align/exhaustive.yaml): 512 starts, each iterated at full
    resolution to convergence; the pruned schedule only by name (``AlignConfig.coarse_to_fine()``)."""

    n_starts: int = 512
    stages: tuple[Stage, ...] = (Stage(n_source=0, n_target=0, max_iters=100, keep=1),)  # the exhaustive procedure
    rel_tol: float = 1e-5
    dedupe_deg: float = 0.0  # candidates closer than this in rotation count as one basin (coarse_to_fine: 10)
    scale_from: str = "vertices"  # "vertices" (the paper) or "samples"
    estimate_scale: bool = True
    tile: int = DEFAULT_TILE
    nn_method: str = "auto"  # exact nearest neighbours: auto | brute | kdtree | pallas | grid (see geometry.nn)
    loop: str = "auto"  # ICP loop: device (jittable) | host (needed by kdtree) | auto (follows nn_method)
    engine: str = "auto"  # exhaustive | coarse_to_fine | auto (exhaustive iff stages is one full-resolution stage)
    block: int = 64  # exhaustive engine, device loop: live starts per block of the compacted launch

    def engine_resolved(self) -> str:
        """"exhaustive" or "coarse_to_fine" (``engine="auto"``: exhaustive exactly when the schedule is
        one full-resolution stage, i.e. the exhaustive procedure itself)."""
        if self.engine not in ("auto", "exhaustive", "coarse_to_fine"):
            raise ValueError(f"unknown alignment engine {self.engine!r} (auto | exhaustive | coarse_to_fine)")
        if self.engine != "auto":
            return self.engine
        one_full = len(self.stages) == 1 and self.stages[0].n_source == 0 and self.stages[0].n_target == 0
        return "exhaustive" if one_full else "coarse_to_fine"

    def resolved(self, traced: bool = False) -> "AlignConfig":
        """nn_method and loop made concrete for the default backend; under tracing (jit/vmap of the
        caller) "auto" means a device loop with the fused Pallas kernel on an accelerator and the
        tiled brute force on a CPU (no host callback)."""
        nn = traced_method(self.nn_method) if traced else resolve_method(self.nn_method)
        if self.nn_method == "auto" and jax.default_backend() != "cpu" and self.engine_resolved() == "exhaustive":
            nn = AUTO_EXHAUSTIVE_ACCELERATOR or ("walk" if jax.default_backend() == "gpu" else accelerator_default())
        loop = self.loop if self.loop != "auto" else ("host" if nn == "kdtree" else "device")
        if nn == "kdtree" and loop == "device":
            raise ValueError("nn_method='kdtree' needs loop='host' (see icp)")
        return dataclasses.replace(self, nn_method=nn, loop=loop)

    @staticmethod
    def coarse_to_fine(**kw) -> "AlignConfig":
        """The pruned schedule (conf/align/coarse_to_fine.yaml): a named approximation, never a default."""
        stages = (Stage(n_source=64, n_target=512, max_iters=30, keep=32),
                  Stage(n_source=512, n_target=2048, max_iters=50, keep=8),
                  Stage(n_source=0, n_target=0, max_iters=100, keep=1))
        return AlignConfig(**{"stages": stages, "dedupe_deg": 10.0, "engine": "coarse_to_fine", **kw})

    @staticmethod
    def exhaustive(n_starts: int = 512, max_iters: int = 50, rel_tol: float = 1e-5, **kw) -> "AlignConfig":
        """Every start at full resolution until convergence (slow; the reference procedure)."""
        return AlignConfig(n_starts=n_starts, stages=(Stage(0, 0, max_iters, 1),), rel_tol=rel_tol,
                           dedupe_deg=0.0, engine="exhaustive", **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Alignment:
    """scale: [...]; rotation: [..., 3, 3]; translation: [..., 3] metres (y = s R x + t);
    rmse: [...] metres at full resolution; start: [...] int32 index of the winning start;
    iters: [...] int32 ICP iterations of the winner's last stage."""

    scale: jax.Array
    rotation: jax.Array
    translation: jax.Array
    rmse: jax.Array
    start: jax.Array
    iters: jax.Array

    def apply(self, points):
        """points [..., N, 3] in the reconstruction frame -> ground-truth frame."""
        return self.scale[..., None, None] * jnp.einsum("...ij,...nj->...ni", self.rotation, points, precision=HI) \
            + self.translation[..., None, :]


def _masked_mean_point(x, mask):
    w = mask.astype(x.dtype)
    return jnp.sum(x * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)


def pca_sigmas(x, mask):
    """x: [N, 3], mask: [N] -> standard deviations [3] along the principal axes, descending."""
    w = mask.astype(x.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    c = x - _masked_mean_point(x, mask)
    cov = jnp.einsum("ni,nj->ij", c * w[:, None], c, precision=HI) / n
    ev = jnp.linalg.eigvalsh(cov)[::-1]
    return jnp.sqrt(jnp.maximum(ev, 0.0))


def pca_scale(gt, gt_mask, rec, rec_mask):
    """s = median_k(sigma_k^gt / sigma_k^rec) over the three principal axes (PROTOCOL.md 3.1)."""
    return scale_from_sigmas(pca_sigmas(gt, gt_mask), pca_sigmas(rec, rec_mask))


def scale_from_sigmas(sg, sr):
    """Median ratio of principal standard deviations sg / sr ([3] each, descending)."""
    ratio = jnp.where(sr > 0, sg / jnp.where(sr > 0, sr, 1.0), 0.0)
    return jnp.sort(ratio)[1]


def kabsch(src, tgt, w, fused: bool = False, solver: str = "svd"):
    """Weighted rigid fit without scale or reflection: argmin sum w |R src + t - tgt|^2.
    src, tgt: [N, 3]; w: [N] -> (R [3, 3], t [3]). ``fused``: the cross-covariance as products and one
    sum over N instead of a dot (XLA then fuses ``tgt``'s gather into the sum instead of writing the
    gathered points out for a matrix multiply; the same value up to float32 rounding). ``solver``
    (``rotation_from_covariance``): "svd" or "horn"."""
    wsum = jnp.maximum(jnp.sum(w), 1e-12)
    cs = jnp.sum(src * w[:, None], 0) / wsum
    ct = jnp.sum(tgt * w[:, None], 0) / wsum
    if fused:
        h = jnp.sum(((src - cs) * w[:, None])[:, :, None] * (tgt - ct)[:, None, :], 0)
    else:
        h = jnp.einsum("ni,nj->ij", (src - cs) * w[:, None], tgt - ct, precision=HI)
    r = rotation_from_covariance(h, solver)
    return r, ct - jnp.matmul(r, cs, precision=HI)


def rotation_from_covariance(h, solver: str = "svd"):
    """The proper rotation maximising tr(R h) for h [..., 3, 3] = sum_n a_n b_n^T: "svd" (Kabsch: h's SVD
    with the determinant's sign fixed; differentiable, a batched linear-algebra call on a GPU), "horn"
    (Horn's quaternion by Jacobi sweeps: on a GPU one Pallas kernel, ``rotation_pallas``; elsewhere
    ``rotations.best_rotation``'s elementwise XLA ops) or "horn_xla" (those XLA ops on every backend); the
    same rotation up to float32 rounding."""
    if solver == "horn" and jax.default_backend() == "gpu":
        from .rotation_pallas import best_rotation_pallas

        return best_rotation_pallas(h)
    if solver in ("horn", "horn_xla"):
        return best_rotation(h)
    if h.ndim > 2:
        return jax.vmap(rotation_from_covariance)(h)
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(jnp.matmul(vt.T, u.T, precision=HI)))
    d = jnp.where(d == 0, 1.0, d)
    return jnp.matmul(vt.T * jnp.array([1.0, 1.0, 1.0], h.dtype).at[2].set(d)[None, :], u.T, precision=HI)


def _correspond(src, src_mask, tgt, tgt_mask, r, t, tile, nn_method: str = "auto"):
    """Exact nearest neighbours and RMSE of S transforms at once (the queries of all starts go
    into one search). r: [S, 3, 3], t: [S, 3] -> (idx [S, N], rmse [S])."""
    moved = _move(src, r, t)
    idx = _nn_all(moved, tgt, tgt_mask, tile, nn_method)
    return idx, _rmse(moved, tgt, idx, src_mask)


def _move(src, r, t, fused: bool = False):
    """[S, N, 3] source points under each start's transform. ``fused``: as products and sums over the
    three coordinates instead of a dot (XLA computes them inside their consumers, in the consumers'
    layout, instead of a matrix multiply's [N, S * 3] output; the same value up to float32 rounding)."""
    if fused:
        return jnp.sum(r[:, None, :, :] * src[None, :, None, :], -1) + t[:, None, :]
    return jnp.einsum("sij,nj->sni", r, src, precision=HI) + t[:, None, :]


def _rmse(moved, tgt, idx, src_mask):
    d2 = jnp.sum((moved - tgt[idx]) ** 2, -1)
    w = src_mask.astype(moved.dtype)
    return safe_sqrt(jnp.sum(d2 * w, -1) / jnp.maximum(jnp.sum(w), 1.0))


def _fit(src, src_mask, tgt, idx, fused: bool = False, solver: str = "svd"):
    """Kabsch update of every start from its correspondences idx [S, N] (``fused``, ``solver``: ``kabsch``'s)."""
    w = src_mask.astype(src.dtype)
    r, t = jax.vmap(lambda i: kabsch(src, tgt[i], w, fused, solver))(idx)
    return r, t, _move(src, r, t, fused)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MomentBasis:
    """What a fit from moments (``fit_moments``) needs of one source cloud and target, fixed for a whole
    alignment: the source's weighted centroid ``cs`` [3], its weighted centred points ``sc`` [N, 3]
    (w (src - cs)) and their sum ``sc_sum`` [3] (zero up to rounding), the weight ``wsum`` and a fixed
    target point ``c0`` [3] (the target's masked centroid) that the moments are taken about, all metres,
    and the source weights ``w`` [N] (its mask as float32)."""

    cs: jax.Array
    sc: jax.Array
    sc_sum: jax.Array
    wsum: jax.Array
    c0: jax.Array
    w: jax.Array


def moment_basis(src, src_mask, tgt, tgt_mask) -> MomentBasis:
    """``MomentBasis`` of src [N, 3] (mask [N]) and tgt [M, 3] (mask [M])."""
    w = src_mask.astype(jnp.float32)
    wsum = jnp.maximum(jnp.sum(w), 1e-12)
    cs = jnp.sum(src * w[:, None], 0) / wsum
    sc = (src - cs) * w[:, None]
    return MomentBasis(cs, sc, jnp.sum(sc, 0), wsum, _masked_mean_point(tgt, tgt_mask), w)


def moments(basis: MomentBasis, tgt, idx, moved):
    """An ICP step's correspondence sums, from its moved source points moved [S, N, 3] and their nearest
    target points idx [S, N]: -> (rmse [S] metres, as ``_rmse``; mom [S, 12]: the 9 entries of
    sum_n sc_n (tgt[idx_n] - c0)^T, then sum_n w_n (tgt[idx_n] - c0)). The next step's fit
    (``fit_moments``) needs nothing else, so the engine keeps these [S, 12] instead of gathering the
    [S, N] neighbours' coordinates again. All 13 sums are one reduction over N, so the neighbours'
    gather has a single consumer (on session 24's H200 XLA still wrote the gather out before that
    reduction: ``nn_walk.walk_sums`` takes the sums inside the search instead)."""
    p = tgt[idx]  # [S, N, 3]
    nn = [p[..., j] - basis.c0[j] for j in range(3)]  # [S, N] each
    w = basis.w[None, :]
    d2 = jnp.sum((moved - p) ** 2, -1)
    # the 13 terms stacked with the points minor, [S, 13, N]: a row reduction (a GPU's fast kind), not a
    # column reduction over [S, N, 13]
    per = jnp.stack([basis.sc[None, :, i] * nn[j] for i in range(3) for j in range(3)] + [w * x for x in nn]
                    + [w * d2], 1)
    tot = jnp.sum(per, -1)  # [S, 13]
    rmse = safe_sqrt(tot[:, 12] / jnp.maximum(jnp.sum(basis.w), 1.0))
    return rmse, tot[:, :12]


def fit_moments(basis: MomentBasis, mom, solver: str = "svd"):
    """``kabsch`` of every start from its ``moments`` mom [S, 12] -> (r [S, 3, 3], t [S, 3]): with
    ct = c0 + m / wsum, kabsch's h = sum_n sc_n (tgt_n - ct)^T = h0 - sc_sum (ct - c0)^T exactly."""
    rel = mom[:, 9:] / basis.wsum
    h = mom[:, :9].reshape(-1, 3, 3) - basis.sc_sum[None, :, None] * rel[:, None, :]
    r = rotation_from_covariance(h, solver)
    return r, basis.c0 + rel - jnp.sum(r * basis.cs[None, None, :], -1)


def _accept(state, r_new, t_new, idx_new, rmse_new, rel_tol):
    """Keep each running start's update unless it got worse; mark converged starts done."""
    k, r, t, idx, rmse, done, iters = state
    accept = ~done & (rmse_new <= rmse)
    converged = (rmse - rmse_new) <= rel_tol * rmse
    r = jnp.where(accept[:, None, None], r_new, r)
    t = jnp.where(accept[:, None], t_new, t)
    idx = jnp.where(accept[:, None], idx_new, idx)
    iters = iters + accept.astype(jnp.int32)
    done = done | ~accept | converged
    rmse = jnp.where(accept, rmse_new, rmse)
    return k + 1, r, t, idx, rmse, done, iters


def _start_state(r0, t0, idx, rmse):
    """ICP loop state (iteration, R, t, idx, rmse, done, iters) before the first update."""
    s = r0.shape[0]
    return jnp.int32(0), r0, t0, idx, rmse, jnp.zeros(s, bool), jnp.zeros(s, jnp.int32)


def _nn_all(moved, tgt, tgt_mask, tile, nn_method, active=None, prepared=None):
    """Nearest target index of every moved source point [S, N, 3] -> [S, N]. ``active`` [S] (pallas):
    converged starts are skipped (their indices come back as 0); ``prepared``: the target arrays
    of ``nn_pallas.prepare_ref``, built once per ICP stage."""
    s, n = moved.shape[:2]
    flat = moved.reshape(s * n, 3)
    if nn_method == "pallas":
        from . import nn_pallas

        act = None if active is None else jnp.broadcast_to(active[:, None], (s, n)).reshape(s * n)
        centre, cols = prepared if prepared is not None else nn_pallas.prepare_ref(tgt, tgt_mask)
        idx = nn_pallas.argmin_prepared(flat, centre, cols, act, interpret=jax.default_backend() == "cpu")
        return idx.reshape(s, n)
    return nn_index(flat, tgt, tgt_mask, tile, nn_method).reshape(s, n)


_move_jit = jax.jit(_move)
_rmse_jit = jax.jit(_rmse)
_fit_jit = jax.jit(_fit)
_accept_jit = jax.jit(_accept, static_argnames=("rel_tol",))


def icp(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float, tile: int = DEFAULT_TILE,
        nn_method: str = "auto", loop: str = "device"):
    """Point-to-point ICP from S starts at once (see module docstring for the exact procedure).

    src: [N, 3]; tgt: [M, 3]; masks [N], [M]; r0: [S, 3, 3]; t0: [S, 3] ->
    (R [S, 3, 3], t [S, 3], rmse [S], iters [S] int32).

    ``loop="device"``: one ``lax.while_loop`` (jittable, vmappable). ``loop="host"``: eager, for the
    k-d tree backend (a host callback inside an XLA CPU while loop crashed the process with a stack
    overflow after a few hundred iterations): the same procedure by the host engine
    (``icp_exhaustive_host``: numba float64 step, exact neighbours; the pykdtree path without numba)."""
    if loop == "host":
        return icp_exhaustive_host(src, src_mask, tgt, tgt_mask, r0, t0, max_iters, rel_tol)
    if nn_method == "walk":  # the exhaustive engine's search; a schedule's stages take the fused kernel
        nn_method = single_method(nn_method)
    prepared = None
    if nn_method == "pallas":  # target arrays built once per stage; converged starts skipped
        from .nn_pallas import prepare_ref

        prepared = prepare_ref(tgt, tgt_mask)

    def body(st):
        r_new, t_new, moved = _fit(src, src_mask, tgt, st[3])
        idx_new = _nn_all(moved, tgt, tgt_mask, tile, nn_method, ~st[5], prepared)
        return _accept(st, r_new, t_new, idx_new, _rmse(moved, tgt, idx_new, src_mask), rel_tol)

    moved = _move(src, r0, t0)
    idx = _nn_all(moved, tgt, tgt_mask, tile, nn_method, None, prepared)
    state = _start_state(r0, t0, idx, _rmse(moved, tgt, idx, src_mask))
    state = jax.lax.while_loop(lambda st: (st[0] < max_iters) & uniform_trips(~jnp.all(st[5])), body, state)
    _, r, t, _, rmse, _, iters = state
    return r, t, rmse, iters


# ----------------------------------------------------------------------------- the exhaustive engine
# Every start iterated at full resolution to the convergence test of ``icp`` (the same step:
# ``_fit`` -> nearest neighbours -> ``_rmse`` -> ``_accept``), with the cost following the live starts.

def _bucket(n: int, cap: int) -> int:
    """Launch size for n live starts: the next power of four (few shapes, few compiles), at most cap."""
    b = 1
    while b < n:
        b *= 4
    return min(cap, b)


CACHE_K = 6  # host engine: nearest target points listed per source point at its last search


def _coincident(idx_live: np.ndarray, rmse_live: np.ndarray, w: np.ndarray) -> int:
    """Live starts whose state (correspondences idx [L, N] and RMSE) is bitwise that of another live
    start at the same iteration (identical state: identical future; a diagnostic of how often exact
    merging could apply). Row hashes, then exact comparison within equal hashes."""
    h = (idx_live.astype(np.int64) * w[None, :]).sum(1) ^ rmse_live.astype(np.float32).view(np.int32)
    _, inv, cnt = np.unique(h, return_inverse=True, return_counts=True)
    dup = 0
    for g in np.flatnonzero(cnt > 1):
        rows = np.flatnonzero(inv == g)
        for a in rows[1:]:
            if any(np.array_equal(idx_live[a], idx_live[b]) and rmse_live[a] == rmse_live[b] for b in rows):
                dup += 1
    return dup


PARALLEL_MIN = 1 << 20  # host engine: (start, point) queries per launch below which its kernels use one thread


@contextlib.contextmanager
def _host_threads(work: int):
    """One numba thread for launches of fewer than ``PARALLEL_MIN`` queries (the coarse stages, CI
    sizes): there the thread team's wake-up costs more than it saves, and on a loaded box (JAX's own
    threads, other processes) OpenMP's spinning workers made the quick profile's ICP 9x slower
    (3 YCB objects, 64 starts x 2,000 points: 9.5 s on 2 threads, 1.1 s on one, load 1.7)."""
    from . import host_nn

    if not host_nn.AVAILABLE or work >= PARALLEL_MIN:
        yield
        return
    before = host_nn.numba.get_num_threads()
    host_nn.numba.set_num_threads(1)
    try:
        yield
    finally:
        host_nn.numba.set_num_threads(before)


def icp_exhaustive_host(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float, stats=None,
                        search: str = "auto", chunk: int = 512, k: int = CACHE_K, rmse64: list | None = None):
    """See ``_icp_exhaustive_host``; the numba kernels run on one thread below ``PARALLEL_MIN``
    queries per launch (``_host_threads``). ``rmse64`` (a list, optional) receives every start's RMSE
    [S] in float64 (the winner's choice without float32 ties)."""
    with _host_threads(min(chunk, r0.shape[0]) * src.shape[0]):
        out = _icp_exhaustive_host(src, src_mask, tgt, tgt_mask, r0, t0, max_iters, rel_tol, stats, search, chunk, k,
                                   rmse64)
    return out


def _icp_exhaustive_host(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float, stats=None,
                         search: str = "auto", chunk: int = 512, k: int = CACHE_K, rmse64: list | None = None):
    """The exhaustive engine on the host (CPU). Every iteration runs the ICP step (Kabsch, the moved
    points, the RMSE, the accept / convergence test of ``_accept``) on the live starts only, ``chunk``
    starts per launch, in float64 numba kernels (``host_nn.HostICP``: the float64 reference's
    arithmetic, on float64 clouds when given them, as ``align_single`` does (``_centred64``), else on
    the float32 ones widened; returns are float32 like the other engines').
    The nearest neighbours come from ``host_nn.WarmKNN`` (``search="knn"``, numba; the default when
    numba is installed): a k-d tree built once per target, and per (start, point) a list of its
    ``k`` nearest target points at its last search, re-used without a search while the move since
    then certifies the best listed point (triangle inequality), else a k-nearest search seeded by
    the list; exact (float64 distances, lowest index on exact ties) in every case. After a start's
    first search, by default, walks on the target's Delaunay graph replace both (``host_nn``'s
    "Delaunay walk": the same answers, 1.5-2.4x less time on the bowl and the mug). Each start's
    points are searched in the source's own k-d leaf order (``host_nn.query_order``: cache
    locality; no answer depends on it).
    ``search="tree"``: the pykdtree path (``_icp_exhaustive_host_tree``). Same arguments and returns
    as ``icp``; ``stats`` (a dict, optional) receives the counts of tree searches (``searched``),
    certified re-uses (``skipped``), tree nodes visited (``nodes``), start-iterations (``steps``),
    starts whose state coincided bitwise with another's (``coincident``), (live starts, searches)
    per iteration (``per_iteration``) and the seconds in the neighbour search (``search_s``) and in
    the rest (``step_s``)."""
    import time

    from . import host_nn

    if search == "auto":
        search = "knn" if host_nn.AVAILABLE else "tree"
    if search == "tree":
        out = _icp_exhaustive_host_tree(src, src_mask, tgt, tgt_mask, r0, t0, max_iters, rel_tol, stats, k)
        if rmse64 is not None:
            rmse64.append(np.asarray(out[2], np.float64))
        return out
    if search != "knn":
        raise ValueError(f"unknown host search {search!r} (auto | knn | tree)")
    s_, n = r0.shape[0], src.shape[0]
    valid = np.asarray(src_mask, bool)
    t_all = time.perf_counter()
    knn = host_nn.WarmKNN(tgt, tgt_mask, s_, n, k, order=host_nn.query_order(np.asarray(src)))
    step = host_nn.HostICP(np.asarray(src), valid, knn.tgt)
    r, t = np.array(r0, np.float64), np.array(t0, np.float64)
    moved = step.move(r, t, reuse=True)
    t1 = time.perf_counter()
    idx = knn.step(moved, np.arange(s_), valid, seeded=False)
    t_search = time.perf_counter() - t1
    rmse = step.rmse(moved, idx)
    done = np.zeros(s_, bool)
    iters = np.zeros(s_, np.int32)
    steps = coincident = 0
    w = np.random.default_rng(0).integers(1, 2 ** 62, n) if stats is not None else None
    trace, searched_before = [], knn.stats["searched"]
    for _ in range(max_iters):
        live = np.flatnonzero(~done)
        if len(live) == 0:
            break
        if w is not None and len(live) > 1:
            coincident += _coincident(idx[live], rmse[live], w)
        for c0 in range(0, len(live), chunk):
            rows = live[c0:c0 + chunk]
            r_new, t_new = step.fit(idx, rows)
            moved = step.move(r_new, t_new, reuse=True)  # used only within this chunk
            t1 = time.perf_counter()
            cur = knn.step(moved, rows, valid)
            t_search += time.perf_counter() - t1
            rmse_new = step.rmse(moved, cur)
            # _accept (float64 RMSE)
            old = rmse[rows]
            accept = rmse_new <= old
            converged = (old - rmse_new) <= rel_tol * old
            ok = rows[accept]
            r[ok], t[ok] = r_new[accept], t_new[accept]
            idx[ok], rmse[ok] = cur[accept], rmse_new[accept]
            iters[ok] += 1
            done[rows[~accept | converged]] = True
        steps += len(live)
        trace.append((len(live), knn.stats["searched"] - searched_before))
        searched_before = knn.stats["searched"]
    if stats is not None:
        stats.update(knn.stats, per_iteration=trace, steps=steps, coincident=coincident, search_s=t_search,
                     step_s=time.perf_counter() - t_all - t_search)
    if rmse64 is not None:
        rmse64.append(rmse.copy())
    f32 = lambda x: to_device(x.astype(np.float32))
    return f32(r), f32(t), f32(rmse), to_device(iters)


def _icp_exhaustive_host_tree(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float, stats=None,
                              cache_k: int = CACHE_K, chunk: int = 32):
    """The host engine without numba (``search="tree"``): a pykdtree k-d tree over the target built once; every iteration
    runs the jitted ``_fit`` / ``_rmse`` / ``_accept`` on the live starts only (compacted, padded to a
    power of four), and searches the tree again only for points whose neighbour it cannot certify:
    each point keeps the position of its last search, its ``cache_k`` nearest target points there and
    the radius beyond which every other target point lies (``HostKDTree.query_k``); after a move by
    delta, the best listed point is the exact nearest neighbour if it is closer than radius - delta
    (triangle inequality), else the point is searched again. Same arguments and returns as ``icp``;
    ``stats`` (a dict, optional) receives the counts of tree searches (``searched``), certified
    skips (``skipped``), start-iterations (``steps``) and the seconds in the tree (``search_s``)."""
    import time

    s_, n = r0.shape[0], src.shape[0]
    tree = HostKDTree(tgt, tgt_mask)
    tgt_np = np.asarray(tgt)
    valid = np.asarray(src_mask, bool)
    nv = int(valid.sum())
    t_search = 0.0
    moved0 = np.asarray(_move_jit(src, r0, t0))
    t1 = time.perf_counter()
    i0, rad0 = tree.query_k(moved0[:, valid].reshape(-1, 3), cache_k)
    kk = i0.shape[1]
    cache = np.zeros((s_, n, kk), np.int32)
    radius = np.full((s_, n), np.inf, np.float32)
    cache[:, valid], radius[:, valid] = i0.reshape(s_, nv, kk), rad0.reshape(s_, nv)
    t_search += time.perf_counter() - t1
    cur = cache[:, :, 0].copy()
    qref = np.array(moved0)
    searched, skipped, steps = nv * s_, 0, 0
    r, t = np.array(r0), np.array(t0)
    rmse = np.array(_rmse_jit(moved0, tgt, to_device(cur), src_mask))
    idx = cur.copy()
    done = np.zeros(s_, bool)
    iters = np.zeros(s_, np.int32)
    for _ in range(max_iters):
        live = np.flatnonzero(~done)
        if len(live) == 0:
            break
        nl = len(live)
        cap = _bucket(nl, s_)
        sel = np.concatenate([live, np.full(cap - nl, live[0])])
        r_new, t_new, moved = _fit_jit(src, src_mask, tgt, to_device(idx[sel]))
        mv_all = np.asarray(moved)
        for c0 in range(0, nl, chunk):
            rows = live[c0:c0 + chunk]
            mv = mv_all[c0:c0 + len(rows)]
            cand = cache[rows]  # [c, n, k]
            cd2 = np.sum((mv[:, :, None, :] - tgt_np[cand]) ** 2, -1)
            j = np.argmin(cd2, -1)
            best = np.sqrt(np.take_along_axis(cd2, j[..., None], -1)[..., 0])
            delta = np.sqrt(np.sum((mv - qref[rows]) ** 2, -1))
            ci = np.take_along_axis(cand, j[..., None], -1)[..., 0]
            need = valid[None, :] & ~(best + delta < radius[rows])
            k = int(need.sum())
            if k:
                t1 = time.perf_counter()
                ii, rr = tree.query_k(mv[need], cache_k)
                t_search += time.perf_counter() - t1
                ci[need] = ii[:, 0]
                cand[need], qr, rd = ii, qref[rows], radius[rows]
                qr[need], rd[need] = mv[need], rr
                cache[rows], qref[rows], radius[rows] = cand, qr, rd
            cur[rows] = ci
            searched += k
            skipped += nv * len(rows) - k
        steps += nl
        idx_new = to_device(cur[sel])
        rmse_new = _rmse_jit(moved, tgt, idx_new, src_mask)
        pad_done = np.concatenate([np.zeros(nl, bool), np.ones(cap - nl, bool)])
        st = (jnp.int32(0), to_device(r[sel]), to_device(t[sel]), to_device(idx[sel]), to_device(rmse[sel]),
              to_device(pad_done), to_device(iters[sel]))
        _, r_s, t_s, idx_s, rmse_s, done_s, it_s = _accept_jit(st, r_new, t_new, idx_new, rmse_new, rel_tol=rel_tol)
        r[live], t[live] = np.asarray(r_s)[:nl], np.asarray(t_s)[:nl]
        idx[live], rmse[live] = np.asarray(idx_s)[:nl], np.asarray(rmse_s)[:nl]
        done[live], iters[live] = np.asarray(done_s)[:nl], np.asarray(it_s)[:nl]
    if stats is not None:
        stats.update(searched=searched, skipped=skipped, steps=steps, search_s=t_search)
    return to_device(r), to_device(t), to_device(rmse), to_device(iters)


def device_searcher(tgt, tgt_mask, nn_method: str, tile: int = DEFAULT_TILE):
    """``flat [Q, 3] -> idx [Q]`` exact nearest target indices for a device loop, with its target
    structure built once (the uniform grid, the fused kernel's prepared arrays, or the tiled brute
    force): ``nn.searcher``, the neighbour interface shared with ``masked_align``."""
    return searcher(tgt, tgt_mask, nn_method, tile)


def _bounded_rows(src, src_mask, tgt, tgt_mask, search=None, certify: bool = False):
    """The exhaustive engine's neighbour search with the fused Pallas kernel: ``rows(moved [B, n, 3],
    prev [B, n] | None, memo) -> (idx [B, n], candidates evaluated, queries searched, memo)``. Each
    start's points go to the kernel in the source cloud's Morton order (padded per start to whole query
    blocks, so no program straddles two starts) and are bounded by their previous neighbours (a first
    search: by ``nn_bounded.seed``); the answer is the brute force's (``nn_bounded``).
    ``certify``: ``memo`` (per start and padded slot: the position of the point's last search
    [B, np, 3] metres and that search's bound on every other point [B, np]; None without) lets a point whose
    move since its last search cannot have changed its neighbour keep it unsearched
    (``nn_bounded.certified``); the points left are compacted, in order, to the front of the launch,
    so its query blocks hold only points to search and the blocks past them evaluate no tile. Without
    ``certify`` the memo is None.
    ``search`` (a ``device_searcher``): its answers instead, with the tiles the bounded kernel *would*
    evaluate on the same queries counted (XLA only: candidates per query on a CPU, where the kernel
    runs only through the slow Pallas interpreter)."""
    from . import nn_bounded as NB

    n = src.shape[0]
    tiles = NB.prepare(tgt, tgt_mask)
    order = NB.spatial_order(src, src_mask)
    inv = jnp.argsort(order)
    pad = (-n) % NB.BLOCK_Q
    valid = jnp.pad(src_mask[order], (0, pad))
    interpret = jax.default_backend() == "cpu"

    def find(q, p, use):  # (idx, tiles evaluated per query, others | None) for the queries in use
        if search is None:
            return NB.search(tiles, q, p, use, interpret=interpret, second=certify) + ((None,) if not certify else ())
        idx = search(q)
        if certify:
            return (idx,) + NB.tiles_evaluated(tiles, q, p, use, idx, second=True)
        return idx, NB.tiles_evaluated(tiles, q, p, use), None

    def rows(moved, prev=None, memo=None, inactive=None):  # inactive: unused (the walk's)
        b = moved.shape[0]
        q = jnp.pad(moved[:, order], ((0, 0), (0, pad), (0, 0))).reshape(-1, 3)
        qm = jnp.broadcast_to(valid, (b, n + pad)).reshape(-1)
        if prev is None:  # a first search: bounded by the nearest tile representative
            p = NB.seed(tiles, q)
        else:
            p = jnp.pad(prev[:, order], ((0, 0), (0, pad)), constant_values=-1).reshape(-1)
        if not (certify and memo is not None):
            use = qm
            idx, cnt, others = find(q, p, use)
            evaluated = jnp.sum(jnp.where(qm, cnt, 0).astype(jnp.float32)) * tiles.block_r
        else:  # the uncertified points, compacted in order to the front: blocks of only points to search
            use = qm & ~NB.certified(tiles, q, p, memo[0].reshape(-1, 3), memo[1].reshape(-1))
            total = q.shape[0]
            dest = jnp.where(use, jnp.cumsum(use, dtype=jnp.int32) - 1, total)  # total: out of range, dropped
            live = jnp.arange(total) < jnp.sum(use, dtype=jnp.int32)
            idx_c, cnt, oth_c = find(jnp.zeros_like(q).at[dest].set(q, mode="drop"),
                                     jnp.full((total,), -1, jnp.int32).at[dest].set(p, mode="drop"), live)
            back = jnp.minimum(dest, total - 1)
            idx = jnp.where(use, idx_c[back], p)
            others = jnp.where(use, oth_c[back], memo[1].reshape(-1))
            evaluated = jnp.sum(jnp.where(live, cnt, 0).astype(jnp.float32)) * tiles.block_r
        searched = jnp.sum(use.astype(jnp.float32))
        new_memo = None
        if certify:
            at = q.reshape(b, n + pad, 3)
            others = others.reshape(b, n + pad)
            if memo is not None:
                at = jnp.where(use.reshape(b, n + pad)[..., None], at, memo[0])
            new_memo = (at, others)
        return idx.reshape(b, n + pad)[:, :n][:, inv], evaluated, searched, new_memo

    return rows


# the first search of a start in the walk engine: the nearest of this many target points (farthest-point
# samples) seeds each query's walk
WALK_SEEDS = 128


def _walk_seeder(tgt, tgt_mask):
    """A first search's start vertices: -> seed(q [3]) -> the target index of the nearest of ``WALK_SEEDS``
    farthest-point samples of tgt [M, 3] (mask [M])."""
    seeds = farthest_point_sampling(jax.lax.stop_gradient(tgt), tgt_mask, min(WALK_SEEDS, tgt.shape[0]),
                                    jnp.argmax(tgt_mask).astype(jnp.int32))
    rep = jax.lax.stop_gradient(tgt)[seeds].astype(jnp.float32)
    r2 = jnp.where(tgt_mask[seeds], jnp.sum(rep * rep, -1), jnp.inf)

    def seed(q):
        return seeds[jnp.argmin(r2 - 2.0 * jnp.dot(rep, q, precision=HI))]

    return seed


def _seed_all(seed, points):
    """Moved points [..., 3] -> [...] int32 start vertices of a first search (``_walk_seeder``)."""
    q = jax.lax.stop_gradient(points).reshape(-1, 3).astype(jnp.float32)
    return jax.lax.map(seed, q, batch_size=min(8192, q.shape[0])).astype(jnp.int32).reshape(points.shape[:-1])


def _walk_sums_step(src, tgt, tgt_mask, graph, basis: "MomentBasis", method: str = "auto"):
    """The walk engine's step with its sums in the search kernel (``nn_walk.walk_sums``, ``WALK_SUMS``):
    src [n, 3] in the walk's (Morton) order, ``basis`` its ``moment_basis``. -> step(r [B, 3, 3], t [B, 3],
    prev [B, n_pad] int32 or None (a first search: seeded), inactive [B] bool or None) -> (idx [B, n_pad]
    int32, rmse [B], mom [B, 12] as ``moments``, evaluated, searched), n_pad: n rounded up to the kernel's
    block (padding points weigh 0)."""
    from . import nn_walk as NW

    n = src.shape[0]
    pad = (-n) % NW.BLOCK_Q
    src_p = jnp.pad(src.astype(jnp.float32), ((0, pad), (0, 0)))
    sc_p = jnp.pad(basis.sc, ((0, pad), (0, 0)))
    w_p = jnp.pad(basis.w, (0, pad))
    k = NW.per_round(graph)
    seed = _walk_seeder(tgt, tgt_mask)

    def step(r, t, prev=None, inactive=None):
        b = r.shape[0]
        off = jnp.zeros(b, jnp.float32) if inactive is None else inactive.astype(jnp.float32)
        xform = jnp.concatenate([r.reshape(b, 9), t, jnp.broadcast_to(basis.c0, (b, 3)), off[:, None]], 1)
        if prev is None:
            prev = jnp.pad(_seed_all(seed, _move(src, r, t, True)), ((0, 0), (0, pad)))
        idx, sums = NW.search_sums(graph, tgt, src_p, sc_p, w_p, xform, prev, method)
        rmse = safe_sqrt(sums[:, 12] / jnp.maximum(jnp.sum(basis.w), 1.0))
        searched = jnp.sum(basis.w) * jnp.sum(1.0 - off)
        return idx, rmse, sums[:, :12], jnp.sum(sums[:, 13]) * k, searched

    return step


def _walk_rows(src, src_mask, tgt, tgt_mask, graph, certify: bool = False, method: str = "auto",
               ordered: bool = False):
    """The exhaustive engine's neighbour search by the target's Delaunay walk (``nn_walk``): ``rows``
    as ``_bounded_rows``. Each query walks from its previous neighbour; a first search walks from the
    nearest of ``WALK_SEEDS`` farthest-point samples of the target (found by a chunked brute force).
    Queries go in the source cloud's Morton order (``nn_bounded.spatial_order``), so a Pallas program's
    lanes walk nearby. ``evaluated`` counts the candidates scanned (``nn_walk.per_round``). ``certify``: ``memo``
    (per start, in that order: where each point was last walked [B, n, 3] and its ``nn_walk.margin``
    [B, n]) lets a point that moved less than its margin keep its neighbour unwalked (the same
    neighbour: ``nn_walk.certified``); the points left are compacted, in order, to the front of the
    launch, so a Pallas program holds only points to walk or none. ``ordered``: ``src`` is in that order
    already (the engine sorted it once, ``WALK_PREORDER``), so the launches permute nothing."""
    from . import nn_bounded as NB
    from . import nn_walk as NW

    n = src.shape[0]
    order = None if ordered else NB.spatial_order(src, src_mask)
    inv = None if ordered else jnp.argsort(order)
    perm = (lambda x: x) if ordered else (lambda x: x[:, order])  # noqa: E731  [B, n, ...] into the walk's order
    k = NW.per_round(graph)
    if certify and isinstance(graph, NW.Lists):
        raise ValueError("certified re-use needs the second nearest distances: a chunk Graph, not nn_walk.Lists")
    seed = _walk_seeder(tgt, tgt_mask)
    w = (src_mask if ordered else src_mask[order]).astype(jnp.float32)

    def rows(moved, prev=None, memo=None, inactive=None):
        b = moved.shape[0]
        q = jax.lax.stop_gradient(perm(moved)).reshape(-1, 3).astype(jnp.float32)
        if prev is None:
            p = _seed_all(seed, q)
        else:
            p = perm(prev).reshape(-1)
        # weight-0 points (masked, or every point of an invalid item or a batch's filler) are not walked: their
        # neighbours enter no fit, RMSE or count, so results are unchanged
        skip = jnp.tile(w == 0.0, b)
        if inactive is not None:  # whole starts: whole programs
            skip = skip | jnp.repeat(inactive, n)
        if certify and memo is not None:
            cert = NW.certified(q, memo[0].reshape(-1, 3), memo[1].reshape(-1))
            skip = skip | cert
        if not certify:
            idx, rounds, d1, d2 = NW.search(graph, tgt, q, p, skip, method)
        else:  # the points to walk, compacted in order to the front: a program past them has no lane to walk
            use, total = ~skip, q.shape[0]
            dest = jnp.where(use, jnp.cumsum(use, dtype=jnp.int32) - 1, total)  # total: out of range, dropped
            tail = jnp.arange(total) >= jnp.sum(use, dtype=jnp.int32)
            out = NW.search(graph, tgt, jnp.zeros_like(q).at[dest].set(q, mode="drop"),
                            jnp.zeros_like(p).at[dest].set(p, mode="drop"), tail, method)
            back = jnp.minimum(dest, total - 1)
            idx, rounds, d1, d2 = (jnp.where(use, x[back], other) for x, other in zip(out, (p, 0, jnp.inf, jnp.inf)))
        evaluated = jnp.sum(rounds.reshape(b, n).astype(jnp.float32) * w) * k
        searched = jnp.sum(jnp.where(skip.reshape(b, n), 0.0, w))
        new_memo = None
        if certify:
            at, keep = q.reshape(b, n, 3), NW.margin(d1, d2).reshape(b, n)
            if memo is not None:  # skipped points keep where they were last walked (a first search has no memo)
                sk = skip.reshape(b, n)
                at, keep = jnp.where(sk[..., None], memo[0], at), jnp.where(sk, memo[1], keep)
            new_memo = (at, keep)
        idx = idx.reshape(b, n)
        return idx if ordered else idx[:, inv], evaluated, searched, new_memo

    return rows


# the walk engine's certified re-use (nn_walk.certified): off until a GPU measures it
WALK_CERTIFY = os.environ.get("JAXEVAL_WALK_CERTIFY", "0") == "1"
# the walk engine sorts the source points into the walk's Morton order once per alignment (True), so no
# launch permutes its queries and neighbours (three gathers of a block's [64, n] points each); the results
# equal the per-launch order's up to the float32 rounding of the fit's sums over points (another order).
# JAXEVAL_WALK_PREORDER=0: the per-launch permutation (session 21's engine, for A/B benchmarks)
WALK_PREORDER = os.environ.get("JAXEVAL_WALK_PREORDER", "1") != "0"
# the exhaustive device engine's fit and moves without dots (``kabsch``/``_move`` ``fused``): on an H100 the
# dots' [B, n, 64 * 3] outputs were written out and transposed for the walk and the RMSE (session 22's
# profile); JAXEVAL_FUSED_FIT=0: the dots (for A/B benchmarks). Only the walk engine (nn_method="walk")
# fuses: the other searches keep the float32 step of the host engine's pykdtree path, bit for bit.
FUSED_FIT = os.environ.get("JAXEVAL_FUSED_FIT", "1") != "0"
# The walk engine's step (``walk_fit``: resolved when an engine is traced). "auto" (the default): on a GPU the
# staged step, kept sums with Horn's rotation solve, 1.20x the fit from the gathered neighbours with the SVD on
# session 24's H200 (45 objects, the same call; winners alike against brute64: PERFORMANCE.md "Session 24");
# elsewhere the fit from the neighbours with the SVD (its float32 arithmetic does not depend on the batch's shape
# on a CPU: tested bitwise under vmap; the staged step is not, by float32 rounding).
# - JAXEVAL_WALK_MOMENTS=1|0: each start keeps its correspondence sums (``moments``, [S, 12]) and fits from them,
#   the RMSE and the sums as one reduction over the points, instead of gathering the [B, n] neighbours'
#   coordinates for the next fit again; the same values up to the float32 rounding of the sums (tested).
WALK_MOMENTS = {"1": True, "0": False}.get(os.environ.get("JAXEVAL_WALK_MOMENTS", "auto"))  # None: "auto"
# - JAXEVAL_WALK_SOLVER=svd|horn|horn_xla: the rotation solve (``rotation_from_covariance``): cuSOLVER's batched
#   3 x 3 SVD on a GPU (10% of session 22's H100 profile), Horn's quaternion by Jacobi sweeps (on a GPU one Pallas
#   kernel, 0.43 ms per 2,048 fits against the SVD's 0.91 ms on an H200), or the sweeps as XLA ops (1.06 ms
#   there: `python -m jaxeval.bench rotation`); the same rotation up to float32 rounding, tested.
WALK_SOLVER = os.environ.get("JAXEVAL_WALK_SOLVER", "auto")
# - JAXEVAL_WALK_SUMS=1: the kept sums taken inside the walk kernel (``nn_walk.walk_sums``: each program moves its
#   points by its start's transform, walks them and sums their 14 terms), so neither the moved points nor the
#   neighbours' coordinates pass through device memory. Session 24's H200 profile of the staged step: XLA wrote
#   the gathered [B, n, 3] neighbours out and its one reduction of the 13 sums over them took 0.55 ms a launch,
#   19% of device time. Implies the kept sums; not with certified re-use. The same values up to the float32
#   rounding of the sums (tested). Off until a GPU measures it (run_s24b.sh)
WALK_SUMS = os.environ.get("JAXEVAL_WALK_SUMS", "0") == "1"


def walk_fit() -> dict:
    """The walk engine's step as the switches above resolve on this backend: {"moments": bool, "sums": bool,
    "solver": "svd" | "horn" | "horn_xla"}."""
    gpu = jax.default_backend() == "gpu"
    moments = gpu if WALK_MOMENTS is None else WALK_MOMENTS
    solver = ("horn" if gpu else "svd") if WALK_SOLVER == "auto" else WALK_SOLVER
    return {"moments": bool(moments or WALK_SUMS), "sums": WALK_SUMS, "solver": solver}


# the device engine's search with nn_method="pallas": the bounded kernel (True) or the plain fused brute
# force (JAXEVAL_PALLAS_BOUNDED=0, for A/B benchmarks; the same neighbours up to exact ties)
PALLAS_BOUNDED = os.environ.get("JAXEVAL_PALLAS_BOUNDED", "1") != "0"
# ... and whether it skips points whose neighbour a certificate proves unchanged (JAXEVAL_PALLAS_CERTIFY=1;
# the same neighbours; off until a GPU measures it: the kernel then also keeps a second minimum)
PALLAS_CERTIFY = os.environ.get("JAXEVAL_PALLAS_CERTIFY", "0") == "1"


def _walk_graph(tgt, tgt_mask, graph):
    """``graph`` as device arrays, or ``nn_walk.build`` of concrete ``tgt`` (the host builds it for
    traced callers: ``accuracy.score``), put on ``tgt`` (``nn_walk.put``: the bounds of ``Lists``)."""
    from . import nn_walk as NW

    if graph is None:
        graph = NW.build(np.asarray(tgt), np.asarray(tgt_mask))
    # Lists' scan bounds from the coordinates walked here (the centred target), once per alignment
    return NW.put(jax.tree_util.tree_map(jnp.asarray, graph), tgt)


def icp_exhaustive_device(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float,
                          nn_method: str = "grid", block: int = 64, tile: int = DEFAULT_TILE,
                          with_stats: bool = False, count_bounded: bool = False, certify: bool | None = None,
                          graph=None):
    """The exhaustive engine as one jittable loop: every iteration sorts the live starts to the front
    and runs the ICP step (``_fit`` -> search -> ``_rmse`` -> ``_accept``) on ``ceil(live / block)``
    blocks of ``block`` starts only, so converged starts leave the launch. The target's search
    structure (``device_searcher``) is built once; with ``nn_method="pallas"`` each search is bounded by
    the start's previous neighbours (``nn_bounded``), and with ``certify`` (None: ``PALLAS_CERTIFY``)
    points whose neighbour provably did not change are not searched (``_bounded_rows``). Same arguments
    and returns as ``icp``; with ``with_stats`` also (point-iterations, reference candidates evaluated,
    queries searched) as float32 totals (the candidates only for the bounded search, else -1;
    ``count_bounded``: also for another ``nn_method``, counting what the bounded kernel would evaluate
    on the same queries). With ``nn_method="walk"`` every search walks the target's Delaunay graph
    (``graph``: an ``nn_walk.Graph`` or ``nn_walk.Lists`` of ``tgt``, built on the host; None: built here from
    concrete arrays, and under tracing the search falls back to ``nn.single_method("walk")``), candidates
    counted as the walk's scanned entries (``nn_walk.per_round``); ``certify`` (None: ``WALK_CERTIFY``) skips points whose
    neighbour provably did not change (``_walk_rows``). ``walk_fit()`` says whether the walk engine keeps
    each start's ``moments`` and fits from them (``fit_moments``) instead of from its neighbours' coordinates
    (on a GPU by default), whether the walk kernel takes those sums itself (``_walk_sums_step``), and which
    rotation solve it uses."""
    s_, n = r0.shape[0], src.shape[0]
    b = min(block, s_)
    nb_max = -(-s_ // b)
    w = src_mask.astype(jnp.float32)
    if nn_method == "walk" and graph is None and any(isinstance(a, jax.core.Tracer) for a in (tgt, tgt_mask)):
        nn_method = single_method(nn_method)  # traced without the host's graph: the bounded kernel / brute force
    bounded = (nn_method == "pallas" and PALLAS_BOUNDED) or count_bounded
    fused = FUSED_FIT and nn_method == "walk"  # the other searches keep the host tree path's float32 step
    fit = walk_fit()
    solver = fit["solver"] if nn_method == "walk" else "svd"
    sums_in_kernel = False
    if nn_method == "walk":
        bounded = True  # its candidates are counted
        certify = WALK_CERTIFY if certify is None else certify
        sums_in_kernel = fit["sums"] and not certify
        if WALK_PREORDER or sums_in_kernel:  # the points' order is the engine's own: nothing outside it sees them
            from . import nn_bounded as NB

            morton = NB.spatial_order(src, src_mask)
            src, src_mask = src[morton], src_mask[morton]
            w = src_mask.astype(jnp.float32)
        graph = _walk_graph(tgt, tgt_mask, graph)
        # with the sums in the kernel every search is ``_walk_sums_step``'s
        nn_rows = None if sums_in_kernel else _walk_rows(src, src_mask, tgt, tgt_mask, graph, certify,
                                                         ordered=WALK_PREORDER)
    elif bounded:
        certify = PALLAS_CERTIFY if certify is None else certify
        other = None if nn_method == "pallas" and PALLAS_BOUNDED else device_searcher(tgt, tgt_mask, nn_method, tile)
        nn_rows = _bounded_rows(src, src_mask, tgt, tgt_mask, other, certify)
    else:
        search = device_searcher(tgt, tgt_mask, nn_method, tile)

        def nn_rows(moved, prev=None, memo=None, inactive=None):  # [B, n, 3] -> [B, n]
            idx = search(moved.reshape(-1, 3)).reshape(moved.shape[:2])
            return idx, jnp.float32(-1.0), jnp.sum(w) * moved.shape[0], None

    use_moments = nn_method == "walk" and fit["moments"]
    basis = moment_basis(src, src_mask, tgt, tgt_mask) if use_moments else None
    if sums_in_kernel:
        sums_step = _walk_sums_step(src, tgt, tgt_mask, graph, basis)

    def scored(moved, rows):  # a search's rows -> (idx, rmse, evaluated, searched, memo, moments or None)
        idx, ev, sr, memo = rows
        if use_moments:
            rmse, mom = moments(basis, tgt, idx, moved)
            return idx, rmse, ev, sr, memo, mom
        return idx, _rmse(moved, tgt, idx, src_mask), ev, sr, memo, None

    def first(blk):  # initial correspondences of one block of starts
        rr, tt = blk
        if sums_in_kernel:
            idx, rmse, mom, ev, sr = sums_step(rr, tt)
            return idx, rmse, ev, sr, None, mom
        moved = _move(src, rr, tt, fused)
        return scored(moved, nn_rows(moved))

    pad = nb_max * b - s_
    r_p = jnp.concatenate([r0, jnp.broadcast_to(jnp.eye(3, dtype=r0.dtype), (pad, 3, 3))]) if pad else r0
    t_p = jnp.concatenate([t0, jnp.zeros((pad, 3), t0.dtype)]) if pad else t0
    idx0, rmse0, ev0, sr0, memo, mom = jax.lax.map(first, (r_p.reshape(nb_max, b, 3, 3), t_p.reshape(nb_max, b, 3)))
    flat = lambda x: x.reshape((nb_max * b,) + x.shape[2:])  # noqa: E731  [nb_max, b, ...] -> [starts, ...]
    memo = jax.tree_util.tree_map(flat, memo)
    mom = None if mom is None else flat(mom)
    counts = jnp.stack([jnp.sum(w) * nb_max * b, jnp.sum(ev0), jnp.sum(sr0)])
    state = (jnp.int32(0), r_p, t_p, idx0.reshape(nb_max * b, -1), rmse0.reshape(-1),  # idx: [starts, n (n_pad)]
             jnp.arange(nb_max * b) >= s_, jnp.zeros(nb_max * b, jnp.int32))

    def one_block(j, carry):
        st, order, cnt, memo, mom, n_blocks = carry
        k, r, t, idx, rmse, done, iters = st
        ids = jax.lax.dynamic_slice(order, (j * b,), (b,))
        # starts whose step _accept discards: converged ones, and under vmap (another object's longer loop)
        # every start of a block past this object's own count; the walk skips their points (the same results)
        inactive = done[ids] | (j >= n_blocks)
        sub_memo = None if memo is None else jax.tree_util.tree_map(lambda x: x[ids], memo)
        if sums_in_kernel:
            r_new, t_new = fit_moments(basis, mom[ids], solver)
            idx_new, rmse_new, mom_new, ev, sr = sums_step(r_new, t_new, idx[ids], inactive)
        else:
            if use_moments:
                r_new, t_new = fit_moments(basis, mom[ids], solver)
                moved = _move(src, r_new, t_new, fused)
            else:
                r_new, t_new, moved = _fit(src, src_mask, tgt, idx[ids], fused, solver)
            idx_new, rmse_new, ev, sr, sub_memo, mom_new = scored(moved, nn_rows(moved, idx[ids], sub_memo, inactive))
        if memo is not None:  # a rejected step ends its start, so its memo is never read again
            memo = jax.tree_util.tree_map(lambda x, y: x.at[ids].set(y), memo, sub_memo)
        sub = (k, r[ids], t[ids], idx[ids], rmse[ids], done[ids], iters[ids])
        _, r_s, t_s, idx_s, rmse_s, done_s, it_s = _accept(sub, r_new, t_new, idx_new, rmse_new, rel_tol)
        if use_moments:
            # a rejected step ends its start, and a done start's neighbours and sums are never read again (it is
            # not walked, and the fit of its block is discarded): both go in as they are, no select between
            # old and new
            mom = mom.at[ids].set(mom_new)
            idx_s = idx_new
        st = (k, r.at[ids].set(r_s), t.at[ids].set(t_s), idx.at[ids].set(idx_s), rmse.at[ids].set(rmse_s),
              done.at[ids].set(done_s), iters.at[ids].set(it_s))
        own = (j < n_blocks).astype(jnp.float32)  # 0: a trip past this object's own blocks (uniform_trips)
        return st, order, cnt + own * jnp.stack([jnp.sum(w) * b, ev, sr]), memo, mom, n_blocks

    def step(carry):
        st, cnt, memo, mom = carry
        done = st[5]
        order = jnp.argsort(done, stable=True).astype(jnp.int32)  # live starts first
        n_blocks = (jnp.sum(~done) + b - 1) // b
        st, _, cnt, memo, mom, _ = jax.lax.fori_loop(0, uniform_trips(n_blocks), one_block,
                                                     (st, order, cnt, memo, mom, n_blocks))
        return (st[0] + 1,) + st[1:], cnt, memo, mom

    state, counts, _, _ = jax.lax.while_loop(lambda c: (c[0][0] < max_iters) & uniform_trips(~jnp.all(c[0][5])),
                                             step, (state, counts, memo, mom))
    _, r, t, _, rmse, _, iters = state
    out = r[:s_], t[:s_], rmse[:s_], iters[:s_]
    if with_stats:
        return out + (counts[0], counts[1] if bounded else jnp.float32(-1.0), counts[2])
    return out


def icp_exhaustive(src, src_mask, tgt, tgt_mask, r0, t0, max_iters: int, rel_tol: float, config: "AlignConfig",
                   stats=None, graph=None):
    """The exhaustive engine with ``config``'s (resolved) backend: the host engine for the k-d tree
    (eager only), else the jittable device engine (``nn_method="auto"`` on a GPU: the bounded Pallas
    kernel). ``stats`` (dict): the host engine's search counts, or the device engine's queries and
    candidates evaluated (eager calls). ``graph``: the target's ``nn_walk.Graph`` for ``nn_method="walk"``."""
    if config.loop == "host":
        return icp_exhaustive_host(src, src_mask, tgt, tgt_mask, r0, t0, max_iters, rel_tol, stats)
    out = icp_exhaustive_device(src, src_mask, tgt, tgt_mask, r0, t0, max_iters, rel_tol, config.nn_method,
                                config.block, config.tile, with_stats=stats is not None, graph=graph)
    if stats is None:
        return out
    if not isinstance(out[4], jax.core.Tracer):  # eager callers (benchmarks): the search counts
        stats.update(queries=float(out[4]), candidates=float(out[5]), searched=float(out[6]))
    return out[:4]


def select_candidates(rmse, r, k: int, dedupe_rad: float):
    """Indices [k] of the k lowest-RMSE candidates, skipping any within ``dedupe_rad`` of a better one
    (fast suppression); if fewer than k survive, the best suppressed ones fill the rest."""
    s = rmse.shape[0]
    k = min(k, s)
    order = jnp.argsort(rmse)
    if dedupe_rad > 0 and k < s:
        rs = r[order]
        ang = rotation_angle(rs[:, None], rs[None, :])  # [S, S]
        better = jnp.arange(s)[None, :] < jnp.arange(s)[:, None]  # j ranks before i
        suppressed = jnp.any(better & (ang < dedupe_rad), axis=1)
        rank_key = jnp.where(suppressed, s, 0) + jnp.arange(s)
        return order[jnp.argsort(rank_key)[:k]]
    return order[:k]


def _subset(points, mask, n: int):
    """FPS subset of n points (all points when n == 0 or n >= N)."""
    if n == 0 or n >= points.shape[0]:
        return points, mask
    start = jnp.argmax(mask).astype(jnp.int32)
    idx = farthest_point_sampling(points, mask, n, start)
    return points[idx], mask[idx]


@jax.jit
def _centred(rec, rec_mask, gt, gt_mask, s):
    """Both clouds about their masked means, the reconstruction scaled: (c_rec, c_gt, src, tgt)."""
    c_rec = _masked_mean_point(rec, rec_mask)
    c_gt = _masked_mean_point(gt, gt_mask)
    return c_rec, c_gt, s * (rec - c_rec), gt - c_gt


def _centred64(rec, rec_mask, gt, gt_mask, s):
    """``_centred`` in float64 on the host, as the float64 reference prepares its clouds (mean of the
    valid points, then ``s * (rec - c_rec)``), for the CPU engine, whose step is float64: rounding the
    centred, scaled clouds to float32 alone can send a start of a near-symmetric object to another
    minimum (025_mug, start 422: 1.3895504e-3 from float32 clouds, 1.3895943e-3 from float64 ones;
    PERFORMANCE.md "Session 17"). -> (c_rec [3] float32, c_gt [3] float32, src [N, 3] float64,
    tgt [M, 3] float64)."""
    r64, g64 = np.asarray(rec, np.float64), np.asarray(gt, np.float64)
    rm, gm = np.asarray(rec_mask, bool), np.asarray(gt_mask, bool)
    c_rec = r64[rm].mean(0) if rm.any() else np.zeros(3)
    c_gt = g64[gm].mean(0) if gm.any() else np.zeros(3)
    src, tgt = float(s) * (r64 - c_rec), g64 - c_gt
    return to_device(c_rec.astype(np.float32)), to_device(c_gt.astype(np.float32)), src, tgt


@jax.jit
def _winner(r, t, rmse, iters, start_ids, s, c_rec, c_gt):
    """The lowest-RMSE start as an Alignment of the uncentred clouds:
    y = R (s (x - c_rec)) + t_c + c_gt  =>  y = s R x + (t_c + c_gt - s R c_rec)."""
    best = jnp.argmin(rmse)
    rb, tb = r[best], t[best]
    trans = tb + c_gt - s * jnp.matmul(rb, c_rec, precision=HI)
    return Alignment(scale=s, rotation=rb, translation=trans, rmse=rmse[best], start=start_ids[best],
                     iters=iters[best])


_pca_scale = jax.jit(pca_scale)
_start_rotations = jax.jit(quat_to_matrix)


def _align_exhaustive_cpu(rec, rec_mask, gt, gt_mask, s, config: AlignConfig, stats=None) -> Alignment:
    """``align_single``'s exhaustive procedure on the CPU engine, whose arithmetic is float64: so are its
    clouds and starts, prepared as the float64 reference prepares them (``_centred64``, the super-Fibonacci
    starts in float64), and the winner is the lowest float64 RMSE (no float32 ties)."""
    last = config.stages[-1]
    tol = config.rel_tol if last.rel_tol is None else last.rel_tol
    c_rec, c_gt, src, tgt = _centred64(rec, rec_mask, gt, gt_mask, s)
    r0, t0 = quat_to_matrix(super_fibonacci(config.n_starts)), np.zeros((config.n_starts, 3))
    out64: list = []
    r, t, rmse, iters = icp_exhaustive_host(src, rec_mask, tgt, gt_mask, r0, t0, last.max_iters, tol, stats,
                                            rmse64=out64)
    if stats is not None:
        stats["rmse_all"] = np.asarray(rmse)  # every start's final RMSE (benchmarks)
    b = int(np.argmin(out64[0]))
    return _winner(r[b:b + 1], t[b:b + 1], rmse[b:b + 1], iters[b:b + 1], to_device(np.array([b], np.int32)), s,
                   c_rec, c_gt)


def align_single(rec, rec_mask, gt, gt_mask, rec_vertices=None, rec_vertex_mask=None,
                 gt_vertices=None, gt_vertex_mask=None, config: AlignConfig = AlignConfig(),
                 scale=None, stats=None, graph=None) -> Alignment:
    """Align one reconstruction sample set to one ground-truth sample set.

    rec: [N, 3], gt: [M, 3] surface samples (metres) with masks; optional mesh vertices ([V, 3] +
    masks) for the paper's vertex-PCA scale, or a precomputed ``scale`` (scalar). Returns an
    unbatched Alignment. ``stats`` (dict, optional): the exhaustive host engine's search counts.
    ``graph``: the ground truth's ``nn_walk.Graph`` (``nn_method="walk"``; built here when omitted and
    the arrays are concrete).
    With ``config.loop == "host"`` (the CPU k-d tree default) it runs eagerly
    and cannot be traced by jit/vmap; use ``loop="device"`` for that. The eager glue around the ICP
    (centring, starts, the winner) is jitted in a few programs: eager jnp ops compile one program each."""
    config = config.resolved(traced=isinstance(rec, jax.core.Tracer))
    dtype = rec.dtype
    if scale is not None:
        s = to_device(scale, dtype)
    elif config.estimate_scale:
        if config.scale_from == "vertices" and rec_vertices is not None and gt_vertices is not None:
            s = _pca_scale(gt_vertices, gt_vertex_mask, rec_vertices, rec_vertex_mask)
        else:
            s = _pca_scale(gt, gt_mask, rec, rec_mask)
    else:
        s = to_device(1.0, dtype)
    if config.engine_resolved() == "exhaustive" and config.loop == "host":
        return _align_exhaustive_cpu(rec, rec_mask, gt, gt_mask, s, config, stats)
    c_rec, c_gt, src, tgt = _centred(rec, rec_mask, gt, gt_mask, s)

    r_starts = _start_rotations(to_device(super_fibonacci(config.n_starts), dtype))
    r = r_starts
    t = to_device(np.zeros((config.n_starts, 3), dtype))
    start_ids = to_device(np.arange(config.n_starts, dtype=np.int32))
    rmse = None
    dedupe = math.radians(config.dedupe_deg)
    if config.engine_resolved() == "exhaustive":  # every start at full resolution, to convergence
        last = config.stages[-1]
        tol = config.rel_tol if last.rel_tol is None else last.rel_tol
        r, t, rmse, iters = icp_exhaustive(src, rec_mask, tgt, gt_mask, r, t, last.max_iters, tol, config, stats,
                                           graph)
        if stats is not None and not isinstance(rmse, jax.core.Tracer):
            stats["rmse_all"] = np.asarray(rmse)  # every start's final RMSE (benchmarks)
        return _winner(r, t, rmse, iters, start_ids, s, c_rec, c_gt)
    for stage in config.stages:
        if stage.restart:  # rank starts, do not move them: survivors rerun from their own start
            r, t = r_starts[start_ids], jnp.zeros_like(t)
        ps, pm = _subset(src, rec_mask, stage.n_source)
        pt, tm = _subset(tgt, gt_mask, stage.n_target)
        tol = config.rel_tol if stage.rel_tol is None else stage.rel_tol
        r, t, rmse, iters = icp(ps, pm, pt, tm, r, t, stage.max_iters, tol, config.tile,
                                config.nn_method, config.loop)
        sel = select_candidates(rmse, r, stage.keep, dedupe)
        r, t, rmse, iters, start_ids = r[sel], t[sel], rmse[sel], iters[sel], start_ids[sel]
    last = config.stages[-1]
    if last.n_source != 0 or last.n_target != 0:  # re-score survivors at full resolution
        _, rmse = _correspond(src, rec_mask, tgt, gt_mask, r, t, config.tile, config.nn_method)
    return _winner(r, t, rmse, iters, start_ids, s, c_rec, c_gt)


def align(rec, rec_mask, gt, gt_mask, rec_vertices=None, rec_vertex_mask=None, gt_vertices=None,
          gt_vertex_mask=None, config: AlignConfig = AlignConfig()) -> Alignment:
    """Batched alignment: rec [B, N, 3], gt [B, M, 3] with masks; optional vertices [B, V, 3] + masks.
    Returns an Alignment of [B] leaves. Jittable with ``config`` static (then "auto" uses brute
    force); called eagerly on a CPU, "auto" uses the k-d tree with a host loop over the batch."""
    args = (rec, rec_mask, gt, gt_mask, rec_vertices, rec_vertex_mask, gt_vertices, gt_vertex_mask)
    cfg = config.resolved(traced=isinstance(rec, jax.core.Tracer))
    if cfg.loop == "device":
        return jax.vmap(lambda *a: align_single(*a, config=cfg), axis_name=OBJECTS)(*args)
    items = [align_single(*[None if a is None else a[b] for a in args], config=cfg) for b in range(rec.shape[0])]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *items)
