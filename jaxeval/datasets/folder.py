"""A plain folder format for users' own data, and folders of reconstructions.

Layout::

    ROOT/gt/<object_id>.<ply|obj|stl|glb|gltf|off>     ground-truth meshes (``units``)
    ROOT/scenes.json                                    optional, see below
    ROOT/recon/<model>/<scene_id>/<object_id>.<ext>     reconstructions, per scene ...
    ROOT/recon/<model>/<object_id>.<ext>                ... or per object (any scale/frame)

Without ``scenes.json`` every ground-truth mesh is one ``Scene`` (scene_id None, pose None).
``scenes.json`` (lengths in ``units``, poses 4x4 row lists mapping column vectors)::

    {"scenes": [{
        "scene_id": "kitchen_01",                  # str; may contain "/" (nested recon folders)
        "objects": [{"object_id": "mug", "pose": [[...], [...], [...], [0, 0, 0, 1]]}],
                                                   # pose: object-to-world
        "up": [0, 0, 1],                           # optional, gravity-up in world
        "world_from_cam": [[...] x4],              # optional camera-to-world (OpenCV camera);
                                                   #   absent: camera = world (identity)
        "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],  # optional, pixels
        "image_size": [w, h],                      # optional (else taken from depth / labels)
        "depth": "depth/kitchen_01.png",           # optional, relative to ROOT: uint16 png
        "depth_scale": 0.001,                      #   metres per png unit (default 0.001), or .npy
                                                   #   float metres
        "labels": "labels/kitchen_01.png"          # optional png / npy of instance indices:
    }]}                                            #   0 background, i + 1 = objects[i]

Poses become ``pose_cam = inv(world_from_cam) @ pose`` (metres) and ``up_cam = R_wc^T up``.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh

from jaxeval.datasets.base import (
    MESH_EXTENSIONS, UNIT_SCALE, DatasetError, ObjectRecord, ReconMissing, ReconUnreadable, Scene,
    find_mesh, load_mesh, warn_implausible_size,
)
from jaxeval.datasets.ycbv import read_png


def _matrix(value: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what}: not a numeric array: {exc}") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise DatasetError(f"{what}: expected a finite array of shape {shape}, got {arr.shape}")
    return arr


def _check_units(units: str) -> float:
    if units not in UNIT_SCALE:
        raise DatasetError(f"unknown units {units!r}; expected one of {sorted(UNIT_SCALE)}")
    return UNIT_SCALE[units]


class FolderDataset:
    """``ROOT/gt`` meshes and optional ``ROOT/scenes.json`` (see module docstring) as ``Scene``s.

    ``units`` ("m", "cm", "mm") applies to gt meshes and to every length in scenes.json."""

    def __init__(self, root: str | Path, units: str = "m", name: str | None = None) -> None:
        self.root = Path(root)
        self.units = units
        self.scale = _check_units(units)
        if not self.root.is_dir():
            raise DatasetError(f"dataset root {self.root} is not a directory")
        self.gt_dir = self.root / "gt"
        if not self.gt_dir.is_dir():
            raise DatasetError(f"{self.root} has no gt/ folder of ground-truth meshes")
        self.name = name or self.root.resolve().name
        by_stem: dict[str, list[Path]] = {}
        for p in sorted(self.gt_dir.iterdir()):
            if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS:
                by_stem.setdefault(p.stem, []).append(p)
        # one file per object id; with several extensions, MESH_EXTENSIONS order wins (as find_mesh)
        self._gt_paths = {k: find_mesh(self.gt_dir, k) or v[0] for k, v in sorted(by_stem.items())}
        if not self._gt_paths:
            raise DatasetError(f"no meshes ({', '.join(MESH_EXTENSIONS)}) in {self.gt_dir}")
        self._scenes_spec: list[dict] | None = None
        spec_path = self.root / "scenes.json"
        if spec_path.is_file():
            try:
                spec = json.loads(spec_path.read_text())
            except ValueError as exc:
                raise DatasetError(f"malformed {spec_path}: {exc}") from exc
            if not isinstance(spec, dict) or not isinstance(spec.get("scenes"), list):
                raise DatasetError(f'{spec_path} must be {{"scenes": [...]}}')
            ids = [s.get("scene_id") for s in spec["scenes"]]
            if any(not isinstance(i, str) for i in ids) or len(set(ids)) != len(ids):
                raise DatasetError(f"{spec_path}: every scene needs a unique string scene_id")
            for s in spec["scenes"]:
                for o in s.get("objects", []):
                    if o.get("object_id") not in self._gt_paths:
                        raise DatasetError(f"{spec_path}: scene {s['scene_id']!r} names object "
                                           f"{o.get('object_id')!r} with no mesh in {self.gt_dir}")
            self._scenes_spec = spec["scenes"]
        self._mesh_cache: dict[str, trimesh.Trimesh] = {}

    @property
    def object_ids(self) -> list[str]:
        return list(self._gt_paths)

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """``ROOT/gt/<object_id>.*`` in metres (cached); warns when its size looks like wrong units."""
        if object_id not in self._mesh_cache:
            path = self._gt_paths.get(object_id)
            if path is None:
                raise DatasetError(f"no ground-truth mesh for {object_id!r} in {self.gt_dir}")
            try:
                mesh = load_mesh(path, self.units)
            except ReconUnreadable as exc:
                raise DatasetError(f"ground-truth mesh {path}: {exc}") from exc
            warn_implausible_size(mesh, self.units, f"gt {path.name}", warnings.warn)
            self._mesh_cache[object_id] = mesh
        return self._mesh_cache[object_id]

    def scenes(self) -> Iterator[Scene]:
        if self._scenes_spec is None:
            for oid in self._gt_paths:
                yield Scene(self.name, None, [ObjectRecord(oid)])
            return
        for spec in self._scenes_spec:
            yield self._scene(spec)

    def _scene(self, s: dict) -> Scene:
        sid = s["scene_id"]
        what = f"scenes.json scene {sid!r}"
        world_from_cam = np.eye(4)
        if s.get("world_from_cam") is not None:
            world_from_cam = _matrix(s["world_from_cam"], (4, 4), f"{what} world_from_cam")
            world_from_cam[:3, 3] *= self.scale
        cam_from_world = np.linalg.inv(world_from_cam)
        objects = []
        for i, o in enumerate(s.get("objects", [])):
            pose = _matrix(o.get("pose"), (4, 4), f"{what} objects[{i}].pose")
            pose[:3, 3] *= self.scale
            objects.append(ObjectRecord(o["object_id"], cam_from_world @ pose))
        up_cam = None
        if s.get("up") is not None:
            up = world_from_cam[:3, :3].T @ _matrix(s["up"], (3,), f"{what} up")
            if np.linalg.norm(up) == 0:
                raise DatasetError(f"{what}: up is the zero vector")
            up_cam = up / np.linalg.norm(up)
        K = _matrix(s["K"], (3, 3), f"{what} K") if s.get("K") is not None else None
        depth = self._image(s.get("depth"), what, "depth")
        if depth is not None:
            if depth.dtype.kind in "ui":
                depth = depth.astype(np.float64) * float(s.get("depth_scale", 0.001))
            depth = depth.astype(np.float32)
        labels = self._image(s.get("labels"), what, "labels")
        if labels is not None:
            if labels.dtype.kind not in "ui" or labels.min() < 0 or labels.max() > len(objects):
                raise DatasetError(f"{what}: labels must be integers in 0..{len(objects)}")
            labels = labels.astype(np.int32)
        image_size = tuple(int(v) for v in s["image_size"]) if s.get("image_size") is not None else None
        for arr, key in ((depth, "depth"), (labels, "labels")):
            if arr is None:
                continue
            if image_size is None:
                image_size = (arr.shape[1], arr.shape[0])
            elif arr.shape != (image_size[1], image_size[0]):
                raise DatasetError(f"{what}: {key} is {arr.shape} (H, W) but image_size is {image_size}")
        return Scene(self.name, sid, objects, K=K, image_size=image_size, depth=depth, labels=labels,
                     up_cam=up_cam, world_from_cam=world_from_cam,
                     meta={k: str(self.root / s[k]) for k in ("depth", "labels") if s.get(k)})

    def _image(self, rel: str | None, what: str, key: str) -> np.ndarray | None:
        if not rel:
            return None
        path = self.root / rel
        if not path.is_file():
            raise DatasetError(f"{what}: {key} file {path} does not exist")
        arr = np.load(path) if path.suffix.lower() == ".npy" else read_png(path)
        if arr.ndim != 2:
            raise DatasetError(f"{what}: {key} must be a single-channel [H, W] image, got {arr.shape}")
        return arr


def _recon_base(root: str | Path | None, recon_root: str | Path | None) -> Path:
    if recon_root is not None:
        return Path(recon_root)
    if root is None:
        raise DatasetError("give root (with a recon/ folder) or recon_root")
    return Path(root) / "recon"


def list_models(root: str | Path | None = None, *, recon_root: str | Path | None = None) -> list[str]:
    """Sorted model names: subfolders of ``ROOT/recon`` (or of ``recon_root``)."""
    base = _recon_base(root, recon_root)
    if not base.is_dir():
        raise DatasetError(f"no reconstruction folder {base}")
    return sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))


class FolderRecon:
    """Reconstructions of one model read from disk (``ReconSource``).

    Looks in ``ROOT/recon/<model>`` or, with ``recon_root``, in ``recon_root/<model>`` (any folder of
    model subfolders, e.g. next to a YCB-Video or BOP download): first ``<scene_id>/<object_id>.<ext>``,
    then ``<object_id>.<ext>``. Meshes are read in ``units`` and returned in metres."""

    def __init__(self, root: str | Path | None, model: str, units: str = "m",
                 recon_root: str | Path | None = None) -> None:
        self.name = model
        self.units = units
        _check_units(units)
        self.base = _recon_base(root, recon_root)
        self.model_dir = self.base / model
        if not self.model_dir.is_dir():
            have = list_models(recon_root=self.base) if self.base.is_dir() else []
            raise DatasetError(f"no reconstructions of model {model!r}: {self.model_dir} is not a directory "
                               f"(models found: {have})")

    def path(self, scene: Scene, obj: ObjectRecord) -> Path | None:
        """The reconstruction file for ``obj`` in ``scene``, or None."""
        if scene.scene_id is not None:
            p = find_mesh(self.model_dir / scene.scene_id, obj.object_id)
            if p is not None:
                return p
        return find_mesh(self.model_dir, obj.object_id)

    def reconstruct(self, scene: Scene, obj: ObjectRecord, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        """The stored mesh (metres, own frame). Raises ``ReconMissing`` / ``ReconUnreadable``.

        A scene folder with ``model_poses.json`` is a scene-level model's output (per-object meshes
        with poses, or one whole-scene mesh): ``jaxeval.datasets.scene_recon`` reads it and sets
        ``rec.metadata["pose_cam"]``."""
        from .scene_recon import layout_reconstruct

        scene_level = layout_reconstruct(self.model_dir, self.name, self.units, scene, obj,
                                         self.__dict__.setdefault("_scene_layouts", {}))
        if scene_level is not None:
            return scene_level
        path = self.path(scene, obj)
        if path is None:
            tried = [f"{self.model_dir / scene.scene_id}/{obj.object_id}.*"] if scene.scene_id is not None else []
            tried.append(f"{self.model_dir}/{obj.object_id}.*")
            raise ReconMissing(f"model {self.name!r} has no reconstruction of {obj.object_id!r} in scene "
                               f"{scene.scene_id!r} (looked for {' and '.join(tried)})")
        mesh = load_mesh(path, self.units)
        if len(mesh.faces) == 0:
            raise ReconUnreadable(f"{path.name} has no faces")
        warn_implausible_size(mesh, self.units, f"recon {self.name}/{path.name}", warnings.warn)
        return mesh
