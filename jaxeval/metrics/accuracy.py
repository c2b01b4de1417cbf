"""D1 accuracy: sample both surfaces, estimate scale, align from every start, score the Chamfer family.

``d1_kernel`` is the jitted device part (padded MeshBatch in, dict of [B] columns out);
``D1Config`` carries the protocol constants; ``columns`` turns kernel output into result-row fields.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.align import OBJECTS, AlignConfig, align_single, pca_sigmas, scale_from_sigmas
from ..geometry.chamfer import chamfer_single
from ..geometry.sampling import farthest_point_sampling, sample_surface_single
from ..config import field
from ..types import COARSE_BUCKETS, MeshBatch, bucket_indices, mesh_batch, to_device


@dataclasses.dataclass(frozen=True)
class D1Config:
    """Static D1 settings (hashable: a jit static argument)."""

    n_points: int = 10_000
    sampling: str = "area"  # "area" | "fps"
    fps_oversample: int = 4
    taus: tuple[float, ...] = (0.005, 0.01)  # metres
    normal_consistency: bool = True
    threshold: float = 0.005  # metres; D1 met if cd <= threshold
    align: AlignConfig = AlignConfig()


def sample_points(key, mesh_v, mesh_f, mesh_fm, cfg: D1Config):
    """One mesh -> (points [n, 3], normals [n, 3], valid) by the configured sampling method."""
    if cfg.sampling == "area":
        return sample_surface_single(key, mesh_v, mesh_f, mesh_fm, cfg.n_points)
    if cfg.sampling == "fps":
        dense, normals, valid = sample_surface_single(key, mesh_v, mesh_f, mesh_fm, cfg.n_points * cfg.fps_oversample)
        idx = farthest_point_sampling(dense, jnp.ones(dense.shape[0], bool), cfg.n_points)
        return dense[idx], normals[idx], valid
    raise ValueError(f"unknown sampling method {cfg.sampling!r} (area | fps)")


@functools.partial(jax.jit, static_argnames=("cfg",))
def sample_kernel(keys, mesh: MeshBatch, cfg: D1Config):
    """Per mesh (one compile per padding bucket): keys [B]; mesh with a [B] axis ->
    (points [B, n, 3], normals [B, n, 3], valid [B], sigmas [B, 3] principal standard deviations of
    the vertices (or of the samples, per ``cfg.align.scale_from``), metres)."""

    def one(k, v, vm, f, fm):
        pts, nrm, ok = sample_points(k, v, f, fm, cfg)
        if cfg.align.scale_from == "vertices":
            sig = pca_sigmas(v, vm)
        else:
            sig = pca_sigmas(pts, jnp.ones(pts.shape[0], bool))
        return pts, nrm, ok, sig

    return jax.vmap(one)(keys, mesh.vertices, mesh.vertex_mask, mesh.faces, mesh.face_mask)


# Sampling pads faces on the coarse ladder (16,384 then x4; YCB models have 16,384 faces): its cost is
# linear in the padded faces (a cumsum) plus n log F (a binary search), so coarse padding is nearly
# free and saves compiles (one per bucket pair that occurs).
SAMPLE_BUCKETS: tuple[int, ...] = COARSE_BUCKETS


def sampling_config(cfg: D1Config) -> D1Config:
    """``cfg`` with only the fields ``sample_kernel`` reads (its static argument): configs that sample
    alike share one compile (e.g. D1's and the scene level's, whose alignment settings differ)."""
    return D1Config(n_points=cfg.n_points, sampling=cfg.sampling, fps_oversample=cfg.fps_oversample,
                    align=AlignConfig(scale_from=cfg.align.scale_from))


def sample_meshes(meshes, seeds, cfg: D1Config, batch_size: int = 1, buckets=None) -> list[tuple]:
    """Host launcher of ``sample_kernel``: trimesh-like meshes and int seeds -> per mesh (points [n, 3],
    normals [n, 3], valid, sigmas [3]) numpy. Meshes are grouped by padding bucket (``buckets``, default
    ``SAMPLE_BUCKETS``) and launched ``batch_size`` at a time (the last launch padded with copies:
    fixed shapes); a mesh's samples follow from its seed, not from the grouping."""
    out: list = [None] * len(meshes)
    groups = bucket_indices(meshes, SAMPLE_BUCKETS if buckets is None else tuple(buckets))
    b = max(1, int(batch_size))
    scfg = sampling_config(cfg)
    for (nv, nf), idx in sorted(groups.items()):
        for b0 in range(0, len(idx), b):
            part = idx[b0:b0 + b]
            padded = part + [part[0]] * (b - len(part))
            keys = jax.vmap(jax.random.key)(np.asarray([seeds[i] for i in padded], np.uint32))
            res = jax.device_get(sample_kernel(keys, mesh_batch([meshes[i] for i in padded], nv, nf), scfg))
            for j, i in enumerate(part):
                out[i] = tuple(np.asarray(a[j]) for a in res)
    return out


def _score_single(rec, rec_n, rec_ok, rec_sig, gt, gt_n, gt_ok, gt_sig, cfg: D1Config, gt_graph=None):
    pm = jnp.broadcast_to(rec_ok, rec.shape[:1])
    gm = jnp.broadcast_to(gt_ok, gt.shape[:1])
    scale = scale_from_sigmas(gt_sig, rec_sig) if cfg.align.estimate_scale else to_device(1.0, rec.dtype)
    al = align_single(rec, pm, gt, gm, config=cfg.align, scale=scale, graph=gt_graph)
    moved = al.apply(rec)
    nc = cfg.normal_consistency
    ch = chamfer_single(moved, pm, gt, gm, cfg.taus, jnp.matmul(rec_n, al.rotation.T, precision=jax.lax.Precision.HIGHEST) if nc else None,
                        gt_n if nc else None, cfg.align.tile, cfg.align.nn_method)
    out = dict(ch)
    out.update(align_scale=al.scale, align_R=al.rotation.reshape(9), align_t=al.translation,
               align_rmse=al.rmse, align_start=al.start, align_iters=al.iters, sample_ok=gt_ok & rec_ok)
    return out


@functools.partial(jax.jit, static_argnames=("cfg",))
def score_kernel(rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid, gt_sigmas, cfg: D1Config,
                 gt_graph=None):
    """Scale, align and score (one compile for a given n_points): rec, gt: [B, n, 3] samples with
    normals [B, n, 3], valid [B], sigmas [B, 3] from ``sample_kernel`` -> dict of [B, ...] columns
    (Chamfer family, alignment, ``sample_ok``). ``gt_graph``: the ground truths' ``nn_walk.Graph``
    ([B, ...] leaves) for the walk engine (``nn_method="walk"``), else None."""
    fn = lambda *a: _score_single(*a[:8], cfg=cfg, gt_graph=a[8])  # noqa: E731
    return jax.vmap(fn, axis_name=OBJECTS)(rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid,
                                           gt_sigmas, gt_graph)


def _shard_map(fn, mesh, spec):
    try:
        return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    except (AttributeError, TypeError):  # older jax
        from jax.experimental.shard_map import shard_map

        return shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)


@functools.partial(jax.jit, static_argnames=("cfg", "mesh"))
def score_kernel_sharded(rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid, gt_sigmas,
                         cfg: D1Config, mesh, gt_graph=None):
    """``score_kernel`` with the batch axis split over the devices of ``mesh`` (a 1-D mesh named
    "batch", ``jaxeval.batching.batch_mesh()``): each device scores its own items (``shard_map``, so
    the fused Pallas kernels and the ICP while loop run unpartitioned per device). B must be a
    multiple of the device count. Items are independent, so the results equal the one-device run."""
    from jax.sharding import PartitionSpec as P

    one = lambda *b: _score_single(*b[:8], cfg=cfg, gt_graph=b[8])  # noqa: E731
    fn = lambda *a: jax.vmap(one, axis_name=OBJECTS)(*a)  # noqa: E731
    return _shard_map(fn, mesh, P("batch"))(rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid,
                                            gt_sigmas, gt_graph)


def score(rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid, gt_sigmas, cfg: D1Config,
          mesh="auto"):
    """``score_kernel`` where the alignment runs on the device (GPU: one jitted launch per batch,
    sharded over all local devices when there are several and B divides evenly; ``mesh``: "auto",
    None for one device, or a ``batching.batch_mesh``); with the CPU k-d tree backend (host ICP
    loop) item by item. Returns host numpy columns [B, ...]. With the walk engine
    (``nn_method="walk"``) the ground truths' Delaunay graphs are built here, on the host."""
    cfg = dataclasses.replace(cfg, align=cfg.align.resolved())
    args = (rec, rec_normals, rec_valid, rec_sigmas, gt, gt_normals, gt_valid, gt_sigmas)
    if cfg.align.loop == "device":
        graph = None
        if cfg.align.nn_method == "walk" and cfg.align.engine_resolved() == "exhaustive":
            from ..geometry import nn_walk

            g = np.asarray(gt)
            masks = np.broadcast_to(np.asarray(gt_valid, bool).reshape(-1, 1), g.shape[:2])
            graph = nn_walk.build_many(g, masks)
        if isinstance(mesh, str):
            from ..batching import batch_mesh

            mesh = batch_mesh()
        if mesh is not None and rec.shape[0] % mesh.size == 0:
            return jax.device_get(score_kernel_sharded(*args, cfg=cfg, mesh=mesh, gt_graph=graph))
        return jax.device_get(score_kernel(*args, cfg=cfg, gt_graph=graph))
    items = [jax.device_get(_score_single(*[a[b] for a in args], cfg=cfg)) for b in range(rec.shape[0])]
    return {k: np.stack([it[k] for it in items]) for k in items[0]}


def score_batches(rec, gt, cfg: D1Config, batch: int) -> dict:
    """Host launcher of ``score`` over many items: rec, gt: the four stacked ``sample_kernel`` fields
    (points [n, N, 3], normals [n, N, 3], valid [n], sigmas [n, 3]) of n items, scored ``batch`` at a
    time (one compile). The last launch is filled up with copies of its first item marked invalid
    (``rec`` valid False): their source points weigh nothing, so the exhaustive walk engine walks none of
    them and every start stops at its first step. -> dict of [n] numpy columns."""
    n = rec[0].shape[0]
    outs = []
    for b0 in range(0, n, batch):
        part = np.arange(b0, min(b0 + batch, n))
        fill = batch - len(part)
        idx = np.concatenate([part, np.full(fill, part[0])])
        r = [np.asarray(a)[idx] for a in rec]
        if fill:
            r[2] = r[2].copy()
            r[2][len(part):] = False
        o = score(*r, *[np.asarray(a)[idx] for a in gt], cfg=cfg)
        outs.append({k: np.asarray(v)[: len(part)] for k, v in o.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}

def d1(gt_keys, rec_keys, gt: MeshBatch, rec: MeshBatch, cfg: D1Config):
    """The whole D1 pipeline on one batch of mesh pairs (sampling, scale, ICP, Chamfer)."""
    g = sample_kernel(gt_keys, gt, cfg)
    r = sample_kernel(rec_keys, rec, cfg)
    return score(*r, *g, cfg=cfg)


def columns(out: dict[str, np.ndarray], i: int | None, cfg: D1Config) -> dict:
    """Row fields of batch item i (host numpy; ``i=None``: ``out`` holds one item)."""
    row = {}
    for k, v in out.items():
        if k == "sample_ok":
            continue
        x = v if i is None else v[i]
        if np.ndim(x) == 0:
            row[k] = int(x) if k in ("align_start", "align_iters") else float(x)
        else:
            row[k] = [float(e) for e in np.ravel(x)]
    row["d1_pass"] = bool(row["cd"] <= cfg.threshold) if math.isfinite(row["cd"]) else False
    return row


# ----------------------------------------------------------------------------- the plugin


@dataclasses.dataclass(frozen=True)
class AccuracyConfig:
    """The ``accuracy`` group (D1, PROTOCOL.md 2-3); sampling and alignment are shared inputs (the
    top-level ``n_points``/``sampling`` keys and the ``align`` group)."""

    threshold_mm: float = field(5.0, doc="D1 met if cd <= this (mm)", gt=0, unit="mm")
    fscore_taus_mm: tuple[float, ...] = field((5.0, 10.0), doc="F-score thresholds (mm)", gt=0, unit="mm")
    normal_consistency: bool = field(True, doc="report normal consistency")


def _five(x, prefix: str) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {f"{prefix}_{k}": np.nan for k in ("min", "q25", "median", "q75", "max")}
    q = np.quantile(x, [0.0, 0.25, 0.5, 0.75, 1.0])
    return dict(zip([f"{prefix}_{k}" for k in ("min", "q25", "median", "q75", "max")], q))


def summarise(df, threshold_m: float):
    """One row per model: counts, five-number summaries of cd and cd_max (metres), and the share meeting
    D1 (cd <= threshold) with its 95% Wilson interval. Rows whose status is not ``ok`` (missing or broken
    reconstructions) count as not meeting D1: such a mesh cannot be dropped into a simulator."""
    import pandas as pd

    from ..stats import share

    rows = []
    for model, g in df.groupby("model", sort=True):
        ok = g[g["status"] == "ok"]
        k = int((ok["cd"] <= threshold_m).sum()) if len(ok) and "cd" in ok else 0
        cell = share(k, len(g))
        row = {"model": model, "n": len(g), "n_ok": len(ok), "n_failed": len(g) - len(ok)}
        row.update(_five(ok["cd"] if "cd" in ok else [], "cd"))
        row.update(_five(ok["cd_max"] if "cd_max" in ok else [], "cd_max"))
        row.update({"d1_share": cell["share"], "d1_ci_low": cell["ci_low"], "d1_ci_high": cell["ci_high"]})
        rows.append(row)
    return pd.DataFrame(rows)


def to_markdown(summary, threshold_m: float) -> str:
    """Human table: lengths in millimetres, shares in percent."""
    head = ("| model | n | ok | cd min | cd q25 | cd median | cd q75 | cd max | cd_max median | "
            f"D1 (cd <= {threshold_m * 1000:g} mm) [95% CI] |")
    lines = [head, "|" + "---|" * 10]
    mm = lambda v: "n/a" if not np.isfinite(v) else f"{v * 1000:.2f}"  # noqa: E731
    for r in summary.itertuples():
        share_s = "n/a" if not np.isfinite(r.d1_share) else \
            f"{r.d1_share * 100:.0f}% [{r.d1_ci_low * 100:.0f}, {r.d1_ci_high * 100:.0f}]"
        lines.append(f"| {r.model} | {r.n} | {r.n_ok} | {mm(r.cd_min)} | {mm(r.cd_q25)} | {mm(r.cd_median)} | "
                     f"{mm(r.cd_q75)} | {mm(r.cd_max)} | {mm(r.cd_max_median)} | {share_s} |")
    return "\n".join(lines) + "\n\nLengths in millimetres. Failed rows (status != ok) count as not meeting D1.\n"


class AccuracyPlugin:
    """D1: the Chamfer family after scale estimation and ICP from every start (computed by the shared
    preparation, ``jaxeval.prepare``, because every other desideratum stands on its alignment)."""

    name = "accuracy"
    Config = AccuracyConfig
    tables: dict = {}

    def __init__(self, cfg: AccuracyConfig, ctx):
        self.cfg, self.ctx = cfg, ctx
        self.d1 = dataclasses.replace(ctx.d1, threshold=cfg.threshold_mm / 1000.0) if ctx.d1 is not None \
            else D1Config(threshold=cfg.threshold_mm / 1000.0)

    @staticmethod
    def check(cfg: AccuracyConfig, settings) -> None:
        """Cross-group checks: alignment stages within ``n_points``, known backends."""
        from ..errors import ConfigError

        a, n = settings.align, settings.run.n_points
        problems = []
        if a.n_starts < 1:
            problems.append("align.n_starts must be >= 1")
        if not a.stages:
            problems.append("align.stages is empty")
        for i, s in enumerate(a.stages):
            if s.keep < 1 or s.max_iters < 0 or s.n_source < 0 or s.n_target < 0:
                problems.append(f"align.stages[{i}] has a negative size or keep < 1")
            if s.n_source > n or s.n_target > n:
                problems.append(f"align.stages[{i}] subset sizes exceed n_points={n}")
        if a.nn_method not in ("auto", "brute", "kdtree", "pallas", "grid", "walk"):
            problems.append(f"align.nn_method={a.nn_method!r} must be one of auto, brute, kdtree, pallas, grid, walk")
        if getattr(a, "engine", "auto") not in ("auto", "exhaustive", "coarse_to_fine"):
            problems.append(f"align.engine={a.engine!r} must be one of auto, exhaustive, coarse_to_fine")
        if a.scale_from not in ("vertices", "samples"):
            problems.append(f"align.scale_from={a.scale_from!r} must be 'vertices' or 'samples'")
        if problems:
            raise ConfigError("invalid config: " + "; ".join(problems))

    def evaluate(self, scenes) -> dict:
        for sr in scenes:
            for o in sr.objects:
                if o.d1 is None or o.row.get("status") != "ok":
                    continue
                metrics = columns(o.d1, None, self.d1)
                finite = all(np.isfinite(v).all() for v in metrics.values() if not isinstance(v, bool))
                o.row.update(metrics)
                if not finite:
                    o.row.update(status="numerical_error", reason="non-finite metric values")
                    o.similarity = None
        return {}

    @staticmethod
    def summary(t, cfg: AccuracyConfig) -> str:
        if not len(t.objects):
            return ""
        return "## D1 accuracy\n\n" + to_markdown(summarise(t.objects, cfg.threshold_mm / 1000.0), cfg.threshold_mm / 1000.0)

    @staticmethod
    def verdict(t, cfg: AccuracyConfig) -> dict:
        from ..stats import share

        out = {}
        thr = cfg.threshold_mm / 1000.0
        for model, g in t.objects.groupby("model", sort=True):
            cd = g["cd"] if "cd" in g else pd_nan(g)
            out[model] = {"D1": share(int(((g["status"] == "ok") & (cd <= thr)).sum()), len(g))}
        return out


def pd_nan(g):
    import pandas as pd

    return pd.Series(np.nan, g.index)
