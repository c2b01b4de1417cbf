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


def _prefixed(row: dict, prefix: str, keep: tuple[str, ...] = ()) -> dict:
    """Result fields under ``prefix`` (unless they carry it or are in ``keep``); lists of flags joined."""
    out = {}
    for k, v in row.items():
        if k == "object_id":
            continue
        if k.endswith("flags") and isinstance(v, (list, tuple)):
            v = ",".join(map(str, v))
        out[k if k.startswith(prefix) or k in keep else prefix + k] = v
    return out


class OcclusionMetric:
    """D4: visibility under the true camera, masked ICP, occluded vs visible Chamfer. Adds ``d4_*``
    columns (and ``occlusion_fraction``) to every object row of scenes with a camera and masks."""

    name = "d4"
    tables: dict = {}

    def __init__(self, cfg, symmetries, use_d1: bool = True):
        self.cfg, self.symmetries, self.use_d1 = cfg, symmetries, use_d1
        self._alone: dict[tuple, np.ndarray] = {}

    def _gt_depths(self, sr) -> np.ndarray:
        """Each ground-truth object rendered alone [O, H, W] (shared by every model of the scene)."""
        from ..geometry.visibility import render_alone

        key = (sr.scene.dataset, sr.scene.scene_id)
        if key not in self._alone:
            sc = sr.scene
            present = [i for i, o in enumerate(sr.objects) if o.gt is not None]
            w, h = sc.image_size
            depth = np.zeros((len(sr.objects), h, w), np.float32)
            if present:
                got = render_alone([sr.objects[i].gt for i in present],
                                   [np.asarray(sr.objects[i].item.obj.pose_cam) for i in present], sc.K, sc.image_size)
                depth[present] = got
            self._alone = {key: depth}  # one scene at a time: models of a scene are consecutive
        return self._alone[key]

    def evaluate(self, scenes) -> dict[str, list[dict]]:
        from . import occlusion
        from ..geometry.visibility import mask_code_from_labels

        todo, inputs = [], []
        for sr in scenes:
            sc = sr.scene
            if sc.K is None or sc.labels is None or any(o.item.obj.pose_cam is None for o in sr.objects):
                for o in sr.objects:
                    o.row["d4_status"] = "no_camera"
                continue
            depths = self._gt_depths(sr)
            for i, o in enumerate(sr.objects):
                if not o.ok or o.rec_samples is None or o.gt_samples is None:
                    o.row["d4_status"] = "no_reconstruction"
                    continue
                rp, rn, rv, _ = o.rec_samples
                gp, gn, _, _ = o.gt_samples
                inputs.append(occlusion.OcclusionInput(
                    object_id=o.item.obj.object_id, rec_points=rp, rec_normals=rn, gt_points=gp, gt_normals=gn,
                    pose_cam=np.asarray(o.item.obj.pose_cam, np.float64), K=np.asarray(sc.K, np.float64),
                    gt_area=float(o.gt.area), mask_code=mask_code_from_labels(sc.labels, i, depths[i] > 0),
                    rec_valid=bool(rv), scale=float(o.row["align_scale"]), gt_depth=depths[i],
                    init_R=np.asarray(o.row["align_R"], np.float64).reshape(3, 3) if self.use_d1 else None,
                    init_t=np.asarray(o.row["align_t"], np.float64) if self.use_d1 else None))
                todo.append(o)
        if inputs:
            for o, got in zip(todo, occlusion.evaluate_objects(inputs, self.cfg, self.symmetries)):
                o.row.update(_prefixed(got, "d4_", keep=("occlusion_fraction",)))
        return {}


def table_offset(scene) -> float | None:
    """The table plane as ``up_cam . x = offset`` (camera frame, metres), from whichever the dataset
    has: the synthetic scenes' exact plane, or the loaders' RANSAC fit; None if unknown."""
    plane = scene.meta.get("table_plane_cam")
    if plane is not None and scene.up_cam is not None:
        n = np.asarray(plane[:3], np.float64)
        return float(-plane[3] / np.linalg.norm(n))
    fit = scene.meta.get("table_plane") or {}
    if fit.get("status", "ok") == "ok" and fit.get("offset") is not None:
        return float(fit["offset"])
    return None


class StabilityMetric:
    """D3: resting-pose candidates within the tilt thresholds, perturbed MJX rollouts. Adds ``d3_*``
    columns for the reconstruction (placed by the D1 alignment in the ground truth's object frame,
    or by the model's own pose) and ``gt_d3_*`` for the ground truth at its pose (the control, computed
    once per ground-truth instance). Objects that do not rest on the table at their ground-truth
    pose (stacked, leaning) are simulated but flagged ``d3_excluded`` (PROTOCOL.md 5)."""

    name = "d3"
    tables: dict = {}

    def __init__(self, cfg, placement: str = "aligned"):
        self.cfg, self.placement = cfg, placement
        self._control: dict[tuple, dict] = {}  # gt_d3_* columns per ground-truth instance
        self._table: dict[tuple, dict] = {}  # rests-on-table columns per ground-truth instance

    @staticmethod
    def _gt_key(o) -> tuple:
        return o.item.scene.dataset, o.item.scene.scene_id, o.item.obj.object_id, id(o.item.scene)

    def evaluate(self, scenes) -> dict[str, list[dict]]:
        import trimesh

        from . import stability

        meshes, ups = [], []
        new_gt: dict[tuple, int] = {}
        todo = []
        for sr in scenes:
            sc = sr.scene
            if sc.up_cam is None or any(o.item.obj.pose_cam is None for o in sr.objects):
                for o in sr.objects:
                    o.row["d3_status"] = "no_up"
                continue
            up_cam = np.asarray(sc.up_cam, np.float64)
            offset = table_offset(sc)
            for o in sr.objects:
                pose = np.asarray(o.item.obj.pose_cam, np.float64)
                up_obj = pose[:3, :3].T @ up_cam
                if o.gt is not None:
                    key = self._gt_key(o)
                    if key not in self._table:  # a property of the GT instance: once for every model
                        rest = stability.rests_on_table(
                            np.asarray(o.gt.vertices), pose, up_cam, offset,
                            com_obj=o.gt.center_mass if o.gt.is_watertight else None,
                            contact_tol=self.cfg.table_contact_tol, support_band=self.cfg.table_support_band,
                            max_penetration=self.cfg.table_max_penetration)
                        self._table[key] = dict(d3_excluded=not rest["on_table"], d3_table_reason=rest["reason"],
                                                d3_table_gap_m=float(rest["gap_m"]))
                    o.row.update(self._table[key])
                    if key not in self._control and key not in new_gt:
                        new_gt[key] = len(meshes)
                        meshes.append(o.gt)
                        ups.append(up_obj)
                rec_pose = o.rec_pose_cam(self.placement) if (o.ok and o.rec is not None) else None
                if rec_pose is None:
                    o.row["d3_status"] = "no_reconstruction"
                    todo.append((o, None))
                    continue
                M = np.linalg.solve(pose, rec_pose)  # reconstruction frame -> ground-truth object frame
                v = np.asarray(o.rec.vertices, np.float64) @ M[:3, :3].T + M[:3, 3]
                meshes.append(trimesh.Trimesh(v, np.asarray(o.rec.faces), process=False))
                ups.append(up_obj)
                todo.append((o, len(meshes) - 1))
        if not meshes:
            return {}
        rows = stability.evaluate_objects(meshes, ups, self.cfg)
        for key, i in new_gt.items():
            self._control[key] = {"gt_" + k: v for k, v in _prefixed(rows[i], "d3_").items()}
        for o, i in todo:
            if i is not None:
                o.row.update(_prefixed(rows[i], "d3_"))
            ctl = self._control.get(self._gt_key(o))
            if ctl is not None:
                o.row.update(ctl)
        return {}


def _section(cfg: dict, name: str) -> dict | None:
    sec = cfg.get(name)
    if not sec or not sec.get("enabled", True):
        return None
    return {k: v for k, v in sec.items() if k not in ("enabled", "placement")}


def placement(cfg: dict) -> str:
    """How reconstructions are placed in their scenes for D2, D3 and the figures
    (``collision.placement``: ``aligned`` or ``model``); ConfigError otherwise."""
    from ..runner import ConfigError

    value = (cfg.get("collision") or {}).get("placement", "aligned")
    if value not in PLACEMENTS:
        raise ConfigError(f"collision.placement={value!r} must be one of {PLACEMENTS}")
    return str(value)


def build_metrics(cfg: dict, seed: int = 0) -> list[Any]:
    """Metric adapters for every enabled scene-level group of the plain config dict."""
    out: list[Any] = []
    sec = _section(cfg, "collision")
    if sec is not None:
        from . import collision

        out.append(CollisionMetric(collision.config_from_dict({**sec, "seed": seed}), placement(cfg)))
    sec = cfg.get("stability") or {}
    if sec.get("enabled", False):
        from . import stability

        out.append(StabilityMetric(stability.config_from_dict(dict(sec)), placement(cfg)))
    if (cfg.get("occlusion") or {}).get("enabled", False):
        from ..runner import d1_config
        from . import occlusion

        d4, syms = occlusion.config_from_dict(cfg["occlusion"], d1_config(cfg).align)
        if d4 is not None:
            out.append(OcclusionMetric(d4, syms, use_d1=bool(cfg["occlusion"].get("d1_candidate", True))))
    return out
