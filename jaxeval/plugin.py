"""The one shape every measurement has, and the records the runner hands to it.

A plugin is a class in its desideratum's module (``jaxeval/metrics/<module>.py``) with

- ``name``: its config group (``conf/<name>/default.yaml`` and ``off.yaml``) and registry key;
- ``Config``: the frozen dataclass of that group (``jaxeval.config.field`` fields, with ``enabled``);
- ``tables``: the extra tables it writes, each with its key columns (``{"pairs": ("model", ...)}``);
- ``__init__(cfg, ctx)``: built once per run with its config and the :class:`RunContext`;
- ``evaluate(scenes) -> {table: rows}``: adds columns to each ``ObjectResult.row`` in place and returns
  rows of its extra tables; it never raises on bad input (it writes ``<tag>_status`` instead);
- ``summary(tables, cfg) -> str`` (static): its markdown section for ``summary.md`` ('' if not measured);
- ``verdict(tables, cfg) -> {model: {column: cell}}`` (static): its cells of the verdict table
  (cells from :func:`jaxeval.stats.share`; ``n == 0`` reads n/a, never a pass).

The runner knows nothing of any plugin: it plans work, prepares the shared inputs (ground-truth
cache, surface samples, the D1 alignment) and calls every enabled plugin of :data:`PLUGINS` in order.
Adding a measurement is a module with its plugin class, a config group and one registry line.
"""
from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import pandas as pd

# name (= config group) -> "module:Class", in evaluation order (later plugins may read earlier columns)
PLUGINS: dict[str, str] = {
    "accuracy": "jaxeval.metrics.accuracy:AccuracyPlugin",
    "collision": "jaxeval.metrics.collision:CollisionPlugin",
    "stability": "jaxeval.metrics.stability:StabilityPlugin",
    "occlusion": "jaxeval.metrics.occlusion:OcclusionPlugin",
    "grasp": "jaxeval.metrics.grasp:GraspMetric",
    "scene": "jaxeval.metrics.scene:ScenePlugin",
    "efficiency": "jaxeval.metrics.efficiency:EfficiencyPlugin",
}


def plugin_class(name: str) -> type:
    """The plugin class registered under ``name`` (imported on first use)."""
    module, _, cls = PLUGINS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


# ----------------------------------------------------------------------------- records


@dataclasses.dataclass
class WorkItem:
    """One (model, scene, object) sample."""

    source: Any  # datasets.base.ReconSource
    scene: Any  # datasets.base.Scene
    obj: Any  # datasets.base.ObjectRecord

    @property
    def key(self) -> dict:
        return {"model": self.source.name, "dataset": self.scene.dataset,
                "scene_id": self.scene.scene_id, "object_id": self.obj.object_id}


@dataclasses.dataclass
class ObjectResult:
    """One object after the shared preparation, handed to every plugin (host side).

    ``row`` is the result row (plugins add columns to it in place); ``gt``/``rec`` are None when the
    sample failed before scoring. ``similarity`` [4, 4] maps the reconstruction's frame into the
    ground truth's object frame (D1 alignment, scale included): ``x_gt = similarity @ x_rec``.
    ``rec_samples``/``gt_samples``: (points [n, 3], normals [n, 3], valid, pca sigmas [3]) in their own
    frames, metres. ``model_pose_cam`` [4, 4]: the model's own object-to-camera pose of ``rec`` when it
    supplies one (``rec.metadata["pose_cam"]``)."""

    item: WorkItem
    row: dict
    gt: Any = None  # trimesh.Trimesh
    rec: Any = None  # trimesh.Trimesh
    similarity: np.ndarray | None = None
    rec_samples: tuple | None = None
    gt_samples: tuple | None = None
    model_pose_cam: np.ndarray | None = None
    d1: dict | None = None  # the D1 kernel's outputs for this item (numpy), set by jaxeval.prepare

    @property
    def ok(self) -> bool:
        return self.row.get("status") == "ok" and self.similarity is not None

    def placement_used(self, placement: str = "aligned") -> str:
        """The placement ``rec_pose_cam`` actually uses: ``model`` only where the model gave a pose
        (``aligned`` otherwise, also under ``placement=model``: recorded in the rows, never silent)."""
        return "model" if placement == "model" and self.model_pose_cam is not None else "aligned"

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

    source: Any
    scene: Any
    objects: list[ObjectResult]

    @property
    def key(self) -> dict:
        return {"model": self.source.name, "dataset": self.scene.dataset, "scene_id": self.scene.scene_id}


@dataclasses.dataclass(frozen=True)
class RunContext:
    """What every plugin may know of the run: the base seed, the D1 configuration (sampling and
    alignment, shared inputs), how reconstructions are placed in their scenes, and the run directory
    (None in library use)."""

    seed: int = 0
    d1: Any = None  # metrics.accuracy.D1Config
    placement: str = "aligned"
    run_dir: Path | None = None


@dataclasses.dataclass
class Tables:
    """A finished run's tables: ``objects`` (results.parquet) and the plugins' extra tables by name."""

    objects: pd.DataFrame
    extra: dict[str, pd.DataFrame] = dataclasses.field(default_factory=dict)

    def get(self, name: str) -> pd.DataFrame | None:
        t = self.extra.get(name)
        return t if t is not None and len(t) else None

    @classmethod
    def read(cls, run_dir: str | Path) -> "Tables":
        run_dir = Path(run_dir)
        objects = pd.read_parquet(run_dir / "results.parquet")
        extra = {p.stem: pd.read_parquet(p) for p in sorted(run_dir.glob("*.parquet")) if p.stem != "results"}
        return cls(objects, extra)


class Plugin(Protocol):
    """The shape of every measurement (see the module docstring)."""

    name: ClassVar[str]
    Config: ClassVar[type]
    tables: ClassVar[dict[str, tuple[str, ...]]]

    def __init__(self, cfg: Any, ctx: RunContext) -> None: ...

    def evaluate(self, scenes: list[SceneResult]) -> dict[str, list[dict]]: ...

    @staticmethod
    def summary(t: Tables, cfg: Any) -> str: ...

    @staticmethod
    def verdict(t: Tables, cfg: Any) -> dict[str, dict[str, dict]]: ...


def prefixed(row: dict, prefix: str, keep: tuple[str, ...] = ()) -> dict:
    """Result fields under ``prefix`` (unless they carry it or are in ``keep``); lists of flags joined."""
    out = {}
    for k, v in row.items():
        if k == "object_id":
            continue
        if k.endswith("flags") and isinstance(v, (list, tuple)):
            v = ",".join(map(str, v))
        out[k if k.startswith(prefix) or k in keep else prefix + k] = v
    return out
