"""Adapters from the runner's chunk results (``runner.SceneResult``) to each scene-level metric's
host entry point. Host-side glue only: placement of reconstructions, caches that live for a run.

``build_metrics(cfg)`` turns the ``collision`` / ``stability`` / ``occlusion`` config groups into
the list the ``Evaluator`` runs after D1 on every chunk."""
from __future__ import annotations

import logging
from typing import Any

import numpy as np

log = logging.getLogger("jaxeval")

PLACEMENTS = ("aligned", "model")


class CollisionMetric:
    """D2: pairs of ground-truth neighbours, model verdicts and the ground-truth control.
    Tables ``pairs`` (one row per pair and model) and ``scenes`` (one row per scene and model)."""

    name = "d2"
    tables = {"pairs": ("model", "dataset", "scene_id", "index_a", "index_b"),
              "scenes": ("model", "dataset", "scene_id")}

    def __init__(self, cfg, placement: str = "aligned"):
        from . import collision

        self.cfg, self.placement = cfg, placement
        self.cache = collision.D2Cache()

    def evaluate(self, scenes) -> dict[str, list[dict]]:
        from . import collision

        inputs = []
        for sr in scenes:
            if sr.scene.scene_id is None or any(o.item.obj.pose_cam is None for o in sr.objects):
                continue  # object-only datasets have no neighbours
            recs, status = [], []
            for o in sr.objects:
                pose = o.rec_pose_cam(self.placement) if o.rec is not None else None
                recs.append(None if pose is None else collision.place(o.rec, pose))
                status.append(None if pose is not None else (o.row.get("status") or "unaligned"))
            inputs.append(collision.SceneMeshes(
                scene_key=sr.key, gt=[o.gt for o in sr.objects], rec=recs,
                object_ids=[o.item.obj.object_id for o in sr.objects],
                gt_poses=[np.asarray(o.item.obj.pose_cam, np.float64) for o in sr.objects],
                rec_status=status))
        if not inputs:
            return {}
        pairs, scene_rows = collision.evaluate_scenes(inputs, self.cfg, self.cache)
        return {"pairs": pairs, "scenes": scene_rows}


def _section(cfg: dict, name: str) -> dict | None:
    sec = cfg.get(name)
    if not sec or not sec.get("enabled", True):
        return None
    return {k: v for k, v in sec.items() if k not in ("enabled", "placement")}


def build_metrics(cfg: dict, seed: int = 0) -> list[Any]:
    """Metric adapters for every enabled scene-level group of the plain config dict."""
    from ..runner import ConfigError

    out: list[Any] = []
    sec = _section(cfg, "collision")
    if sec is not None:
        from . import collision

        placement = cfg["collision"].get("placement", "aligned")
        if placement not in PLACEMENTS:
            raise ConfigError(f"collision.placement={placement!r} must be one of {PLACEMENTS}")
        out.append(CollisionMetric(collision.config_from_dict({**sec, "seed": seed}), placement))
    return out
