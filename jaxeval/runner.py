"""The evaluation loop: dataset -> work chunks -> host prep -> bucketed device batches -> store.

Host-side only: loading, validation, bucketing, padding, checkpoints and progress. Every sample is a
(model, dataset, scene_id, object_id) row; bad input becomes a row with a ``status`` and a
``reason``, never an exception that stops the sweep.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol, Sequence

import jax
import numpy as np
import pandas as pd
import trimesh
from tqdm.auto import tqdm

from .datasets.base import Dataset, ObjectRecord, ReconMissing, ReconSource, ReconUnreadable, Scene
from .geometry.align import AlignConfig, Stage
from .metrics import accuracy
from .store import ResultStore
from .types import DEFAULT_BUCKETS, bucket_size, mesh_batch

log = logging.getLogger("jaxeval")

# Failure kinds of the ``status`` column (``ok`` otherwise).
STATUSES = ("ok", "missing_recon", "unreadable", "empty_mesh", "nan_vertices", "zero_area",
            "bad_gt", "recon_error", "numerical_error")


class ConfigError(ValueError):
    """A configuration that cannot work; raised before any work starts."""


@dataclasses.dataclass
class WorkItem:
    source: ReconSource
    scene: Scene
    obj: ObjectRecord

    @property
    def key(self) -> dict:
        return {"model": self.source.name, "dataset": self.scene.dataset,
                "scene_id": self.scene.scene_id, "object_id": self.obj.object_id}


# ----------------------------------------------------------------------------- validation

def mesh_problem(mesh: trimesh.Trimesh) -> tuple[str, str] | None:
    """(status, reason) if the mesh cannot be scored, else None."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) == 0 or len(f) == 0:
        return "empty_mesh", f"mesh has {len(v)} vertices and {len(f)} faces"
    if not np.all(np.isfinite(v)):
        return "nan_vertices", f"{int((~np.isfinite(v).all(1)).sum())} of {len(v)} vertices are NaN or infinite"
    if f.min() < 0 or f.max() >= len(v):
        return "unreadable", "face indices out of range"
    area = float(np.asarray(mesh.area_faces).sum())
    if not area > 0:
        return "zero_area", "total surface area is zero (degenerate faces only)"
    return None


def mesh_flags(mesh: trimesh.Trimesh, role: str) -> list[str]:
    """Non-fatal observations recorded with the row (e.g. ``rec_not_watertight``)."""
    flags = []
    if not mesh.is_watertight:
        flags.append(f"{role}_not_watertight")
    n_comp = int(mesh.body_count)
    if n_comp != 1:
        flags.append(f"{role}_components_{n_comp}")
    return flags


# ----------------------------------------------------------------------------- keys and hashes

def item_seed(seed: int, *parts: Any) -> int:
    """A 32-bit seed from the base seed and ids (stable across processes and batchings)."""
    return zlib.crc32("|".join([str(seed), *map(str, parts)]).encode())


def config_hash(cfg: dict) -> str:
    """Short hash of the semantic config (sorted JSON)."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:12]


def d1_config(cfg: dict) -> accuracy.D1Config:
    """Validated static D1 config from the plain config dict; ConfigError on anything unworkable."""
    a, m = cfg["align"], cfg["metric"]
    numeric = {"n_points": (cfg, int), "fps_oversample": (cfg, int),
               "chunk_size": (cfg, int), "seed": (cfg, int), "align.n_starts": (a, int),
               "align.rel_tol": (a, float), "align.dedupe_deg": (a, float), "align.tile": (a, int),
               "metric.d1_threshold_mm": (m, float)}
    not_numbers = []
    for name, (section, kind) in numeric.items():
        value = section.get(name.rsplit(".", 1)[-1])
        try:
            kind(value)
        except (TypeError, ValueError):
            not_numbers.append(f"{name}={value!r} is not {'an integer' if kind is int else 'a number'}")
    try:
        [float(t) for t in m["fscore_taus_mm"]]
    except (TypeError, ValueError):
        not_numbers.append(f"metric.fscore_taus_mm={m['fscore_taus_mm']!r} is not a list of numbers")
    if not_numbers:
        raise ConfigError("invalid config: " + "; ".join(not_numbers))
    try:
        stages = tuple(Stage(int(s["n_source"]), int(s["n_target"]), int(s["max_iters"]), int(s["keep"]),
                             bool(s.get("restart", True)),
                             None if s.get("rel_tol") is None else float(s["rel_tol"])) for s in a["stages"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"align.stages must be a list of {{n_source, n_target, max_iters, keep}}: {exc}") from exc
    n_points = int(cfg["n_points"])
    problems = []
    if n_points < 16:
        problems.append(f"n_points={n_points} must be >= 16")
    if cfg["sampling"] not in ("area", "fps"):
        problems.append(f"sampling={cfg['sampling']!r} must be 'area' or 'fps'")
    if int(cfg["fps_oversample"]) < 1:
        problems.append("fps_oversample must be >= 1")
    if int(a["n_starts"]) < 1:
        problems.append("align.n_starts must be >= 1")
    if not stages:
        problems.append("align.stages is empty")
    for i, s in enumerate(stages):
        if s.keep < 1 or s.max_iters < 0 or s.n_source < 0 or s.n_target < 0:
            problems.append(f"align.stages[{i}] = {s} has a negative size or keep < 1")
        if s.n_source > n_points or s.n_target > n_points:
            problems.append(f"align.stages[{i}] subset sizes exceed n_points={n_points}")
    if a.get("nn_method", "auto") not in ("auto", "brute", "kdtree", "pallas"):
        problems.append("align.nn_method must be auto, brute, kdtree or pallas")
    if a["scale_from"] not in ("vertices", "samples"):
        problems.append("align.scale_from must be 'vertices' or 'samples'")
    if float(m["d1_threshold_mm"]) <= 0:
        problems.append("metric.d1_threshold_mm must be > 0")
    bs = cfg["batch_size"]
    if not (str(bs).strip().lower() == "auto" or (str(bs).lstrip("-").isdigit() and int(bs) >= 1)):
        problems.append(f"batch_size={bs!r} must be an integer >= 1 or 'auto'")
    if int(cfg["chunk_size"]) < 1:
        problems.append("chunk_size must be >= 1")
    if problems:
        raise ConfigError("invalid config: " + "; ".join(problems))
    align_cfg = AlignConfig(n_starts=int(a["n_starts"]), stages=stages, rel_tol=float(a["rel_tol"]),
                            dedupe_deg=float(a["dedupe_deg"]), scale_from=str(a["scale_from"]),
                            estimate_scale=bool(a["estimate_scale"]), tile=int(a["tile"]),
                            nn_method=str(a.get("nn_method", "auto")))
    return accuracy.D1Config(n_points=n_points, sampling=str(cfg["sampling"]), fps_oversample=int(cfg["fps_oversample"]),
                             taus=tuple(float(t) / 1000.0 for t in m["fscore_taus_mm"]),
                             normal_consistency=bool(m["normal_consistency"]),
                             threshold=float(m["d1_threshold_mm"]) / 1000.0, align=align_cfg)


# ----------------------------------------------------------------------------- the loop

@dataclasses.dataclass
class Prepared:
    index: int
    gt: trimesh.Trimesh
    rec: trimesh.Trimesh
    flags: list[str]


@dataclasses.dataclass
class ObjectResult:
    """One object after D1, handed to the scene-level metrics (host side).

    ``row`` is the result row (metrics add columns to it in place); ``gt``/``rec`` are None when the
    sample failed before scoring. ``similarity`` [4, 4] maps the reconstruction's frame into the
    ground truth's object frame (D1 alignment, scale included): ``x_gt = similarity @ x_rec``.
    ``rec_samples``/``gt_samples``: (points [n, 3], normals [n, 3], valid, pca sigmas [3]) in their own
    frames. ``model_pose_cam`` [4, 4]: the model's own object-to-camera pose of ``rec`` when it
    supplies one (``rec.metadata["pose_cam"]``)."""

    item: WorkItem
    row: dict
    gt: trimesh.Trimesh | None = None
    rec: trimesh.Trimesh | None = None
    similarity: np.ndarray | None = None
    rec_samples: tuple | None = None
    gt_samples: tuple | None = None
    model_pose_cam: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.row.get("status") == "ok" and self.similarity is not None

    def rec_pose_cam(self, placement: str = "aligned") -> np.ndarray | None:
        """Object-to-camera pose [4, 4] of the reconstruction's own frame: the D1 alignment carried by
        the ground-truth pose (``aligned``), or the model's own pose where it supplies one (``model``)."""
        if placement == "model" and self.model_pose_cam is not None:
            return self.model_pose_cam
        if self.similarity is None or self.item.obj.pose_cam is None:
            return None
        return np.asarray(self.item.obj.pose_cam) @ self.similarity


@dataclasses.dataclass
class SceneResult:
    """All objects of one (model, scene), in the scene's object order."""

    source: ReconSource
    scene: Scene
    objects: list[ObjectResult]

    @property
    def key(self) -> dict:
        return {"model": self.source.name, "dataset": self.scene.dataset, "scene_id": self.scene.scene_id}


class Metric(Protocol):
    """A metric evaluated after D1 on whole chunks (scene-level metrics D2, D3, D4).

    ``evaluate`` adds columns to ``ObjectResult.row`` in place and returns rows of extra tables by
    name (e.g. ``{"pairs": [...], "scenes": [...]}``); ``tables`` names those tables' key columns.
    It must not raise on bad input: a failing object gets a status column of its own."""

    name: str
    tables: dict[str, tuple[str, ...]]

    def evaluate(self, scenes: list[SceneResult]) -> dict[str, list[dict]]: ...


class Evaluator:
    """Runs the D1 evaluation of ``sources`` on ``dataset`` into ``store``."""

    def __init__(self, dataset: Dataset, sources: Sequence[ReconSource], d1: accuracy.D1Config, *,
                 seed: int = 0, batch_size: int = 4, chunk_size: int = 16,
                 buckets: Sequence[int] = DEFAULT_BUCKETS, progress: bool = True, cfg_hash: str = "",
                 metrics: Sequence[Metric] = ()):
        self.dataset, self.sources, self.d1 = dataset, list(sources), d1
        self.metrics = list(metrics)
        self.timings: dict[str, float] = {}  # seconds per stage (d1 and each metric), this process
        self.seed, self.batch_size, self.chunk_size = seed, batch_size, chunk_size
        self.buckets, self.progress, self.cfg_hash = tuple(buckets), progress, cfg_hash
        self._gt_cache: dict[str, trimesh.Trimesh | Exception] = {}
        self._gt_samples: dict[tuple, tuple] = {}

    def work(self) -> list[WorkItem]:
        """Every (model, scene, object) in a fixed order: models outermost."""
        scenes = list(self.dataset.scenes())
        return [WorkItem(src, sc, ob) for src in self.sources for sc in scenes for ob in sc.objects]

    def chunks(self, work: list[WorkItem]) -> list[list[WorkItem]]:
        """Consecutive whole (model, scene) groups packed up to ``chunk_size`` objects (a scene is
        never split, so scene-level metrics see all its objects). Deterministic: the unit of resume."""
        out: list[list[WorkItem]] = []
        for _, group in itertools.groupby(work, key=lambda it: (it.source.name, it.scene.dataset, it.scene.scene_id,
                                                                 id(it.scene))):
            group = list(group)
            if out and len(out[-1]) + len(group) <= self.chunk_size:
                out[-1].extend(group)
            else:
                out.append(group)
        return out

    def _gt(self, object_id: str) -> trimesh.Trimesh:
        if object_id not in self._gt_cache:
            try:
                self._gt_cache[object_id] = self.dataset.gt_mesh(object_id)
            except Exception as exc:  # recorded per row
                self._gt_cache[object_id] = exc
        got = self._gt_cache[object_id]
        if isinstance(got, Exception):
            raise got
        return got

    def _row(self, item: WorkItem, status: str, reason: str = "", flags: Iterable[str] = ()) -> dict:
        row = dict(item.key)
        row.update(status=status, reason=reason, flags=",".join(flags), config_hash=self.cfg_hash)
        return row

    def prepare(self, index: int, item: WorkItem) -> Prepared | dict:
        """Load and validate one sample; a failure returns its finished row instead."""
        try:
            gt = self._gt(item.obj.object_id)
        except Exception as exc:
            return self._row(item, "bad_gt", f"ground truth unavailable: {type(exc).__name__}: {exc}")
        bad = mesh_problem(gt)
        if bad:
            return self._row(item, "bad_gt", f"ground truth: {bad[1]}")
        try:
            rec = item.source.reconstruct(item.scene, item.obj, gt)
        except ReconMissing as exc:
            return self._row(item, "missing_recon", str(exc))
        except ReconUnreadable as exc:
            return self._row(item, "unreadable", str(exc))
        except Exception as exc:
            return self._row(item, "recon_error", f"{type(exc).__name__}: {exc}")
        bad = mesh_problem(rec)
        if bad:
            return self._row(item, *bad)
        return Prepared(index, gt, rec, mesh_flags(rec, "rec") + mesh_flags(gt, "gt"))

    def _sample(self, meshes: list[trimesh.Trimesh], seeds: list[int]) -> list[tuple]:
        """Surface samples of each mesh: per padding bucket, fixed-size batches through
        ``sample_kernel``. Returns per mesh (points, normals, valid, sigmas) as numpy."""
        out: list[tuple | None] = [None] * len(meshes)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, m in enumerate(meshes):
            key = (bucket_size(len(m.vertices), self.buckets), bucket_size(len(m.faces), self.buckets))
            groups.setdefault(key, []).append(i)
        for (nv, nf), idx in sorted(groups.items()):
            for b0 in range(0, len(idx), self.batch_size):
                part = idx[b0:b0 + self.batch_size]
                padded = part + [part[0]] * (self.batch_size - len(part))  # fixed launch shape
                keys = jax.vmap(jax.random.key)(np.asarray([seeds[i] for i in padded], np.uint32))
                res = jax.device_get(accuracy.sample_kernel(keys, mesh_batch([meshes[i] for i in padded], nv, nf),
                                                            self.d1))
                for j, i in enumerate(part):
                    out[i] = tuple(np.asarray(a[j]) for a in res)
        return out  # type: ignore[return-value]

    @staticmethod
    def _gt_key(it: WorkItem) -> tuple:
        """The ground-truth instance of a work item: its samples are shared by every model."""
        return it.scene.dataset, it.scene.scene_id, it.obj.object_id

    def _gt_seed(self, it: WorkItem) -> int:
        return item_seed(self.seed, "gt", *self._gt_key(it))

    def _rec_seed(self, it: WorkItem) -> int:
        return item_seed(self.seed, "rec", it.source.name, it.scene.dataset, it.scene.scene_id, it.obj.object_id)

    def run_chunk(self, items: list[WorkItem]) -> list[dict]:
        """Rows for one chunk, in item order (D1 only; ``run_chunk_all`` adds the scene metrics)."""
        return self.run_chunk_all(items)[0]

    def run_chunk_all(self, items: list[WorkItem]) -> tuple[list[dict], dict[str, list[dict]]]:
        """Object rows for one chunk in item order, and the extra tables of the scene metrics."""
        t0 = time.perf_counter()
        results = self._d1_chunk(items)
        self.timings["d1"] = self.timings.get("d1", 0.0) + time.perf_counter() - t0
        tables: dict[str, list[dict]] = {}
        if self.metrics:
            scenes: list[SceneResult] = []
            for _, group in itertools.groupby(results, key=lambda r: (r.item.source.name, id(r.item.scene))):
                group = list(group)
                scenes.append(SceneResult(group[0].item.source, group[0].item.scene, group))
            for metric in self.metrics:
                t0 = time.perf_counter()
                try:
                    got = metric.evaluate(scenes)
                except Exception as exc:  # a metric bug must not lose the chunk's D1 rows
                    log.exception("metric %s failed on a chunk", metric.name)
                    for r in results:
                        r.row[f"{metric.name}_status"] = f"metric_error: {type(exc).__name__}: {exc}"
                    continue
                finally:
                    self.timings[metric.name] = self.timings.get(metric.name, 0.0) + time.perf_counter() - t0
                for name, extra in got.items():
                    tables.setdefault(name, []).extend(extra)
        return [r.row for r in results], tables

    def _d1_chunk(self, items: list[WorkItem]) -> list[ObjectResult]:
        rows: list[dict | None] = [None] * len(items)
        extra: dict[int, dict] = {}
        prepared: list[Prepared] = []
        for i, it in enumerate(items):
            got = self.prepare(i, it)
            if isinstance(got, dict):
                rows[i] = got
            else:
                prepared.append(got)
        # ground-truth samples depend only on the object instance: sampled once, reused by every model
        need = {}
        for p in prepared:
            gkey = self._gt_key(items[p.index])
            if gkey not in self._gt_samples and gkey not in need:
                need[gkey] = p
        for gkey, smp in zip(need, self._sample([p.gt for p in need.values()],
                                                [self._gt_seed(items[p.index]) for p in need.values()])):
            self._gt_samples[gkey] = smp
        rec_samples = self._sample([p.rec for p in prepared], [self._rec_seed(items[p.index]) for p in prepared])
        for b0 in range(0, len(prepared), self.batch_size):
            part = list(range(b0, min(b0 + self.batch_size, len(prepared))))
            padded = part + [part[0]] * (self.batch_size - len(part))
            gts = [self._gt_samples[self._gt_key(items[prepared[k].index])] for k in padded]
            recs = [rec_samples[k] for k in padded]
            stack = lambda smp: [np.stack([s[f] for s in smp]) for f in range(4)]  # noqa: E731
            out = accuracy.score(*stack(recs), *stack(gts), cfg=self.d1)
            for j, k in enumerate(part):
                p = prepared[k]
                item = items[p.index]
                if not bool(out["sample_ok"][j]):
                    rows[p.index] = self._row(item, "zero_area", "surface sampling found no area", p.flags)
                    continue
                metrics = accuracy.columns(out, j, self.d1)
                finite = all(np.isfinite(v).all() for v in metrics.values() if not isinstance(v, bool))
                row = self._row(item, "ok" if finite else "numerical_error",
                                "" if finite else "non-finite metric values", p.flags)
                row.update(metrics)
                row.update(n_gt_vertices=len(p.gt.vertices), n_gt_faces=len(p.gt.faces),
                           n_rec_vertices=len(p.rec.vertices), n_rec_faces=len(p.rec.faces))
                if item.obj.visib_fract is not None:
                    row["visib_fract"] = float(item.obj.visib_fract)
                rows[p.index] = row
                sim = np.eye(4)
                sim[:3, :3] = metrics["align_scale"] * np.asarray(metrics["align_R"]).reshape(3, 3)
                sim[:3, 3] = metrics["align_t"]
                pose = p.rec.metadata.get("pose_cam")
                extra[p.index] = dict(gt=p.gt, rec=p.rec, similarity=sim if finite else None,
                                      rec_samples=recs[j], gt_samples=gts[j],
                                      model_pose_cam=None if pose is None else np.asarray(pose, np.float64))
        prepared_by_index = {p.index: p for p in prepared}
        out = []
        for i, it in enumerate(items):
            kw = extra.get(i)
            if kw is None and i in prepared_by_index:  # prepared but not scored (e.g. zero area samples)
                kw = dict(gt=prepared_by_index[i].gt, rec=prepared_by_index[i].rec)
            elif kw is None:  # the reconstruction failed: scene metrics still need the ground truth
                try:
                    kw = dict(gt=self._gt(it.obj.object_id))
                except Exception:
                    kw = {}
            out.append(ObjectResult(it, rows[i], **(kw or {})))
        return out

    def run(self, store: ResultStore, on_chunk: Callable[[int], None] | None = None) -> pd.DataFrame:
        """Evaluate every chunk not yet in the store, then merge. Returns the full results table."""
        work = self.work()
        chunks = self.chunks(work)
        todo = [c for c in range(len(chunks)) if not store.done(c)]
        log.info("%d samples in %d chunks, %d chunks to do", len(work), len(chunks), len(todo))
        bar = tqdm(total=sum(len(chunks[c]) for c in todo), unit="sample", disable=not self.progress,
                   desc="D1", dynamic_ncols=True)
        for c in todo:
            t0 = time.perf_counter()
            rows, tables = self.run_chunk_all(chunks[c])
            store.write(c, rows, tables)
            bar.update(len(chunks[c]))
            log.debug("chunk %d: %d samples in %.2f s", c, len(rows), time.perf_counter() - t0)
            if on_chunk is not None:
                on_chunk(c)
        bar.close()
        if self.timings:
            log.info("time per stage (s): %s", ", ".join(f"{k} {v:.1f}" for k, v in self.timings.items()))
        keys = {name: k for m in self.metrics for name, k in m.tables.items()}
        return store.merge(len(chunks), keys)
