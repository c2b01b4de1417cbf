"""The run's typed configuration: the top-level keys, D1's ``accuracy`` group, and every registered
plugin's group, loaded from the Hydra tree in one pass (:func:`load_settings`).

``Settings.semantic()`` is what the resume key hashes: exactly the fields marked semantic, at any depth
(``collision.threads``, ``stability.chunk``, ``batch_size``, ``progress`` ... are not)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Literal, Mapping, Union

from .config import field, load, semantic_dict, to_dict
from .errors import ConfigError

PLACEMENTS = ("aligned", "model")


@dataclasses.dataclass(frozen=True)
class FiguresConfig:
    """Per-scene PNGs (depth, masks, placed reconstructions) under ``<run dir>/figures``."""

    enabled: bool = field(True, doc="write per-scene figures", semantic=False)
    max_scenes: int = field(4, doc="figures for the first N scenes", ge=0, semantic=False)
    scale: float = field(0.5, doc="overlay resolution relative to the camera image", gt=0, le=4, semantic=False)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Top-level keys of ``conf/config.yaml`` (shared by every desideratum)."""

    seed: int = field(0, doc="base seed: every sample's PRNG key derives from it and the sample's ids")
    n_points: int = field(10000, doc="surface samples per mesh (PROTOCOL.md 1)", ge=16)
    sampling: str = field("area", doc="area | fps (farthest-point from fps_oversample x n_points area samples)",
                          choices=("area", "fps"))
    fps_oversample: int = field(4, doc="area samples per FPS sample", ge=1)
    placement: str = field("aligned", doc="how reconstructions are placed in their scenes for D2-D4, grasps and "
                           "figures: aligned (D1 alignment carried by the GT pose) | model (the model's own poses)",
                           choices=PLACEMENTS)
    batch_size: Union[int, Literal["auto"]] = field(
        1, doc="samples per kernel launch (padded); auto: from the device's free memory", semantic=False)
    chunk_size: int = field(16, doc="objects per checkpoint shard (whole scenes; the unit of work)", ge=1,
                            semantic=False)
    buckets: Union[tuple[int, ...], None] = field(None, doc="surface sampling's mesh padding sizes (null: jaxeval.metrics.accuracy.SAMPLE_BUCKETS)",
                                                  semantic=False)
    resume: bool = field(True, doc="reuse finished samples whose inputs are unchanged (false: start afresh)",
                         semantic=False)
    progress: bool = field(True, doc="progress display", semantic=False)
    summary_print: bool = field(True, doc="print summary.md at the end", semantic=False)
    profile_name: str = field("custom", doc="set by conf/profile/*.yaml", semantic=False)
    compile_cache: Union[str, None] = field("data/cache/jax", doc="persistent XLA compilation cache folder "
                                            "(relative to the working directory; null: off; a cache the embedding process "
                                            "configured itself is kept: app.use_compile_cache)", semantic=False)
    xla_cpu_fast_compile: bool = field(True, doc="XLA's older CPU fusion code generator (jaxeval.xla_flags): ~30% "
                                       "faster compiles, some compute-bound CPU kernels up to 2x slower; set before "
                                       "the process's first computation", semantic=False)
    figures: FiguresConfig = field(default_factory=FiguresConfig, semantic=False)

    def __post_init__(self):
        if isinstance(self.batch_size, int) and self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size} must be >= 1 or 'auto'")


# groups that are not plugins: loaded by their owners (dataset/model: instantiated loaders; align: D1)
FREE_GROUPS = ("dataset", "model")


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything a run is configured with. ``groups``: plugin name -> its typed config (enabled or not)."""

    run: RunConfig
    align: Any  # geometry.align.AlignConfig
    dataset: dict
    model: dict
    groups: dict

    @property
    def d1(self):
        """The D1 configuration every plugin shares (sampling, alignment, the accuracy group)."""
        from .metrics.accuracy import D1Config

        acc = self.groups["accuracy"]
        return D1Config(n_points=self.run.n_points, sampling=self.run.sampling, fps_oversample=self.run.fps_oversample,
                        taus=tuple(t / 1000.0 for t in acc.fscore_taus_mm), normal_consistency=acc.normal_consistency,
                        threshold=acc.threshold_mm / 1000.0, align=self.align)

    def enabled(self) -> list[str]:
        return [n for n, c in self.groups.items() if getattr(c, "enabled", True)]

    def semantic(self) -> dict:
        """The semantic config (resume key input): dataset and model groups in full."""
        out = {"run": semantic_dict(self.run), "align": semantic_dict(self.align),
               "dataset": self.dataset, "model": self.model}
        out.update({n: semantic_dict(c) for n, c in self.groups.items() if getattr(c, "enabled", True)})
        return out

    def hash(self) -> str:
        """Hash of the semantic config of the measurement: every semantic field except the dataset and
        model groups, whose effect is keyed by content per scene and object (``jaxeval.keys``), so
        adding a model or a scene to a sweep reuses the groups already computed."""
        sem = {k: v for k, v in self.semantic().items() if k not in FREE_GROUPS}
        return hashlib.sha256(json.dumps(sem, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def as_dict(self) -> dict:
        """Every resolved value in the yaml's shape (for protocol.json)."""
        out = to_dict(self.run)
        out.update(align=to_dict(self.align), dataset=self.dataset, model=self.model)
        out.update({n: to_dict(c) for n, c in self.groups.items()})
        return out


def load_settings(plain: Mapping) -> Settings:
    """Typed settings from the resolved Hydra config (``OmegaConf.to_container(cfg, resolve=True)``).
    ConfigError names the first unknown or invalid key and what is allowed."""
    from .geometry.align import AlignConfig
    from .plugin import PLUGINS, plugin_class

    plain = {k: v for k, v in dict(plain).items() if k != "hydra"}
    known = set(RunConfig.__dataclass_fields__) | set(PLUGINS) | set(FREE_GROUPS) | {"align"}
    unknown = sorted(set(plain) - known)
    if unknown:
        raise ConfigError(f"unknown config key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
                          f"allowed at the top level: {', '.join(sorted(known))}")
    run = load(RunConfig, {k: v for k, v in plain.items() if k in RunConfig.__dataclass_fields__})
    align = load(AlignConfig, plain.get("align") or {}, "align")
    groups = {}
    for name in PLUGINS:
        if name in plain:
            groups[name] = load(plugin_class(name).Config, plain[name] or {}, name)
    if "accuracy" not in groups:
        groups["accuracy"] = plugin_class("accuracy").Config()
    for name in FREE_GROUPS:
        if not isinstance(plain.get(name, {}), Mapping):
            raise ConfigError(f"{name} must be a config group (mapping)")
    s = Settings(run=run, align=align, dataset=dict(plain.get("dataset") or {}), model=dict(plain.get("model") or {}),
                 groups=groups)
    for n in s.enabled():
        check = getattr(plugin_class(n), "check", None)
        if check is not None:
            check(s.groups[n], s)
    return s
