"""The evaluation loop: plan the work, prepare shared inputs, run every plugin, checkpoint.

Host-side only. The unit of work is one model on one scene (a *group*: all its objects, so scene-level
plugins see whole scenes); groups are keyed by content (``jaxeval.keys``) and packed into chunks of
about ``chunk_size`` objects. For each chunk the :class:`~jaxeval.prepare.Preparer` loads, validates,
samples and aligns every object, then each plugin adds its columns and tables, then the store writes
the chunk atomically. The runner knows no plugin by name.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Sequence

import pandas as pd
from tqdm.auto import tqdm

from .keys import group_key, mesh_digest
from .plugin import SceneResult, WorkItem
from .prepare import Preparer
from .store import GROUP, ResultStore


log = logging.getLogger("jaxeval")


class Evaluator:
    """Runs ``plugins`` (instantiated, in order; the accuracy plugin first) over every (model, scene)
    of ``dataset`` x ``sources`` into a :class:`ResultStore`."""

    def __init__(self, dataset, sources: Sequence, d1, *, plugins: Sequence = (), seed: int = 0,
                 batch_size: int = 1, chunk_size: int = 16, buckets: Sequence[int] | None = None,
                 progress: bool = True, config_hash: str = ""):
        from .metrics.accuracy import AccuracyPlugin
        from .plugin import RunContext

        self.dataset, self.sources, self.d1 = dataset, list(sources), d1
        plugins = list(plugins)
        if not any(isinstance(p, AccuracyPlugin) for p in plugins):
            plugins.insert(0, AccuracyPlugin(AccuracyPlugin.Config(threshold_mm=d1.threshold * 1000.0),
                                             RunContext(seed=seed, d1=d1)))
        self.plugins = plugins
        self.chunk_size, self.progress, self.config_hash = int(chunk_size), progress, config_hash
        self.prep = Preparer(dataset, d1, seed=seed, batch_size=batch_size, buckets=buckets, config_hash=config_hash)
        self.timings: dict[str, float] = {}  # seconds per stage, this process
        self.report: dict = {}

    # ------------------------------------------------------------------ planning

    def groups(self) -> list[tuple[str, list[WorkItem]]]:
        """Every (model, scene) group with its content key, scenes outermost: the models of one scene are
        consecutive, so per-scene ground-truth work (D4's objects rendered alone, D3/D2 GT controls,
        the scene-level GT union) is done once per scene and shared by every model."""
        scenes = list(self.dataset.scenes())
        gt_digest: dict[str, str] = {}

        def digest(object_id: str) -> str:
            if object_id not in gt_digest:
                try:
                    gt_digest[object_id] = mesh_digest(self.prep.gt(object_id))
                except Exception as exc:  # the rows will say bad_gt; the key follows the error
                    gt_digest[object_id] = f"error:{type(exc).__name__}:{exc}"
            return gt_digest[object_id]

        out = []
        for sc in scenes:
            for src in self.sources:
                items = [WorkItem(src, sc, ob) for ob in sc.objects]
                key = group_key(self.config_hash, src, sc, [digest(o.object_id) for o in sc.objects])
                out.append((key, items))
        return out

    def chunks(self, groups: list[tuple[str, list[WorkItem]]]) -> list[list[tuple[str, list[WorkItem]]]]:
        """Consecutive whole groups packed up to ``chunk_size`` objects (a scene is never split)."""
        out: list[list] = []
        size = 0
        for g in groups:
            if out and size + len(g[1]) <= self.chunk_size:
                out[-1].append(g)
                size += len(g[1])
            else:
                out.append([g])
                size = len(g[1])
        return out

    # ------------------------------------------------------------------ one chunk

    def run_chunk(self, chunk: list[tuple[str, list[WorkItem]]],
                  on_stage: Callable[[str, int], None] | None = None) -> tuple[list[dict], dict[str, list[dict]]]:
        """Object rows of one chunk in item order, and the extra tables of the plugins."""
        items = [it for _, its in chunk for it in its]
        t0 = time.perf_counter()
        results = self.prep.chunk(items)
        self.timings["prepare"] = self.timings.get("prepare", 0.0) + time.perf_counter() - t0
        if on_stage:
            on_stage("prepare", len(items))
        scenes: list[SceneResult] = []
        pos = 0
        for _, its in chunk:
            scenes.append(SceneResult(its[0].source, its[0].scene, results[pos:pos + len(its)]))
            pos += len(its)
        tables: dict[str, list[dict]] = {}
        for plugin in self.plugins:
            t0 = time.perf_counter()
            try:
                got = plugin.evaluate(scenes) or {}
            except Exception as exc:  # a plugin bug must not lose the chunk's other columns
                log.exception("plugin %s failed on a chunk", plugin.name)
                for r in results:
                    r.row[f"{plugin.name}_status"] = f"plugin_error: {type(exc).__name__}: {exc}"
                got = {}
            finally:
                self.timings[plugin.name] = self.timings.get(plugin.name, 0.0) + time.perf_counter() - t0
            for name, extra in got.items():
                tables.setdefault(name, []).extend(extra)
            if on_stage:
                on_stage(plugin.name, len(items))
        # every row carries its group's key (the store resumes and merges by it)
        by_scene = {}
        pos = 0
        for key, its in chunk:
            for r in results[pos:pos + len(its)]:
                r.row[GROUP] = key
            by_scene[(its[0].source.name, its[0].scene.dataset, its[0].scene.scene_id)] = key
            pos += len(its)
        for rows in tables.values():
            for r in rows:
                r[GROUP] = by_scene.get((r.get("model"), r.get("dataset"), r.get("scene_id")), chunk[0][0])
        return [r.row for r in results], tables

    # ------------------------------------------------------------------ the run

    def run(self, store: ResultStore, on_chunk: Callable[[int], None] | None = None) -> pd.DataFrame:
        """Evaluate every group whose key has no rows in the store yet, then merge the plan's groups.
        Returns the full object table; ``self.report`` says what was reused, computed and dropped."""
        groups = self.groups()
        done = store.done_keys()
        todo = [g for g in groups if g[0] not in done]
        chunks = self.chunks(todo)
        n_obj = sum(len(g[1]) for g in todo)
        stages = ["prepare"] + [p.name for p in self.plugins]
        log.info("%d groups (model x scene), %d objects: %d groups reused, %d to compute in %d chunks",
                 len(groups), sum(len(g[1]) for g in groups), len(groups) - len(todo), len(todo), len(chunks))
        bar = tqdm(total=n_obj * len(stages), unit="step", disable=not self.progress, dynamic_ncols=True,
                   desc="jaxeval")

        def on_stage(name: str, n: int) -> None:
            nxt = stages[(stages.index(name) + 1) % len(stages)] if name in stages else name
            bar.set_description(f"jaxeval [{nxt}]")
            bar.update(n)

        for c, chunk in enumerate(chunks):
            t0 = time.perf_counter()
            rows, tables = self.run_chunk(chunk, on_stage)
            store.write([k for k, _ in chunk], rows, tables)
            log.debug("chunk %d: %d objects in %.2f s", c, len(rows), time.perf_counter() - t0)
            if on_chunk is not None:
                on_chunk(c)
        bar.close()
        if self.timings:
            log.info("time per stage (s): %s", ", ".join(f"{k} {v:.1f}" for k, v in self.timings.items()))
        keys = {name: k for p in self.plugins for name, k in getattr(p, "tables", {}).items()}
        df, info = store.merge([k for k, _ in groups], keys)
        self.report = {"groups": len(groups), "reused": len(groups) - len(todo), "computed": len(todo),
                       "dropped": info["stale_groups"]}
        log.info("groups reused %d, computed %d, dropped (not in this run) %d", self.report["reused"], self.report["computed"],
                 self.report["dropped"])
        return df
