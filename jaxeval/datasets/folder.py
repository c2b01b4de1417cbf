"""A plain folder format for users' own data, and folders of reconstructions.

Layout::

    ROOT/gt/<object_id>.<ply|obj|stl|glb|gltf|off>     ground-truth meshes (any letter case)
    ROOT/scenes.json                                    optional, see below
    ROOT/recon/<model>/<scene_id>/<object_id>.<ext>     reconstructions, per scene ...
    ROOT/recon/<model>/<object_id>.<ext>                ... or per object (any scale/frame)
    ROOT/recon/<model>/model.json                       optional: {"units": "mm",
                                                        #  "files": {"kitchen_01/mug.ply": {"units": "cm"}}}

Without ``scenes.json`` every ground-truth mesh is one ``Scene`` (scene_id None, pose None).
``scenes.json`` (lengths in ``units``, poses 4x4 row lists mapping column vectors)::

    {"units": "cm",                                # optional: lengths here and gt meshes (m|cm|mm|auto)
     "objects": {"mug": {"units": "mm"}},          # optional: per gt mesh, overrides "units" for it
     "scenes": [{
        "scene_id": "kitchen_01",                  # str; may contain "/" (nested recon folders)
        "objects": [{"object_id": "mug", "pose": [[...], [...], [...], [0, 0, 0, 1]]}],
                                                   # pose: object-to-world, a rigid transform
        "up": [0, 0, 1],                           # optional, gravity-up in world (normalised)
        "world_from_cam": [[...] x4],              # optional camera-to-world (OpenCV camera);
                                                   #   absent: camera = world (identity)
        "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],  # optional, pixels
        "image_size": [w, h],                      # optional (else taken from depth / labels)
        "depth": "depth/kitchen_01.png",           # optional, relative to ROOT: uint16 png
        "depth_scale": 0.001,                      #   metres per png unit (default 0.001), or .npy
                                                   #   float metres
        "labels": "labels/kitchen_01.png"          # optional png / npy of instance indices:
    }]}                                            #   0 background, i + 1 = objects[i]

Units: the most specific statement wins: ``objects.<id>.units`` (gt mesh) or ``model.json``
``files`` (reconstruction file) > ``scenes.json``/``model.json`` ``units`` > the ``units`` argument
(``dataset.units`` / ``model.units`` in the config). ``auto`` picks m, cm or mm per mesh from its
extent (``validate.pick_units``); the lengths of ``scenes.json`` then take the unit most of the gt
meshes got. Every mesh records its unit and where it came from (``mesh.metadata["units"]``,
``["units_source"]``; ``validate.mesh_columns``).

Validation at load (``DatasetError`` naming the scene and object): every pose and ``world_from_cam``
is a rigid transform (finite, orthonormal rotation with det +1 within ``validate.POSE_TOL``, last row
0 0 0 1), ``K`` a pinhole matrix with positive focal lengths and its principal point inside the
image, ``image_size`` two positive integers matching depth and labels, ``up`` finite and non-zero.
Poses become ``pose_cam = inv(world_from_cam) @ pose`` (metres) and ``up_cam = R_wc^T up``.
"""
from __future__ import annotations

import collections
import json
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh

from jaxeval.datasets.base import (
    MESH_EXTENSIONS, UNIT_SCALE, DatasetError, ObjectRecord, ReconMissing, ReconUnreadable, Scene,
    find_mesh, load_mesh, unsupported_files,
)
from jaxeval.datasets.ycbv import read_png
from jaxeval.validate import check_image_size, check_intrinsics, check_pose, check_units, check_up


def _check_units(units: str, what: str = "units") -> str:
    return check_units(units, what)


class FolderDataset:
    """``ROOT/gt`` meshes and optional ``ROOT/scenes.json`` (see module docstring) as ``Scene``s.

    ``units`` ("m", "cm", "mm", "auto") is the fallback for gt meshes and scenes.json lengths that
    state no unit of their own (module docstring). Every pose, camera and up vector is validated here,
    at construction."""

    def __init__(self, root: str | Path, units: str = "m", name: str | None = None) -> None:
        self.root = Path(root)
        self.units = _check_units(units, "dataset.units")
        if not self.root.is_dir():
            raise DatasetError(f"dataset root {self.root} is not a directory")
        self.gt_dir = self.root / "gt"
        if not self.gt_dir.is_dir():
            raise DatasetError(f"{self.root} has no gt/ folder of ground-truth meshes")
        self.name = name or self.root.resolve().name
        stems = sorted({p.stem for p in self.gt_dir.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS})
        # one file per object id; with several extensions, MESH_EXTENSIONS order wins (find_mesh)
        self._gt_paths = {k: find_mesh(self.gt_dir, k) for k in stems}
        if not self._gt_paths:
            bad = sorted({p.suffix for p in self.gt_dir.iterdir() if p.is_file()})
            raise DatasetError(f"no meshes ({', '.join(MESH_EXTENSIONS)}, any letter case) in {self.gt_dir}"
                               + (f"; unsupported extensions there: {', '.join(bad)}" if bad else ""))
        self._scenes_spec: list[dict] | None = None
        self._units_source = "argument"
        self._object_units: dict[str, str] = {}
        spec_path = self.root / "scenes.json"
        if spec_path.is_file():
            try:
                spec = json.loads(spec_path.read_text())
            except ValueError as exc:
                raise DatasetError(f"malformed {spec_path}: {exc}") from exc
            if not isinstance(spec, dict) or not isinstance(spec.get("scenes"), list):
                raise DatasetError(f'{spec_path} must be {{"scenes": [...]}}')
            if "units" in spec:
                self.units = _check_units(spec["units"], f"{spec_path} units")
                self._units_source = "scenes.json"
            objs = spec.get("objects", {})
            if not isinstance(objs, dict):
                raise DatasetError(f'{spec_path}: "objects" must map object ids to {{"units": ...}}')
            for oid, o in objs.items():
                if oid not in self._gt_paths:
                    raise DatasetError(f"{spec_path}: objects names {oid!r} with no mesh in {self.gt_dir}")
                if not isinstance(o, dict) or "units" not in o:
                    raise DatasetError(f'{spec_path}: objects[{oid!r}] must be {{"units": ...}}')
                self._object_units[oid] = _check_units(o["units"], f"{spec_path} objects[{oid!r}].units")
            ids = [s.get("scene_id") if isinstance(s, dict) else None for s in spec["scenes"]]
            if any(not isinstance(i, str) for i in ids) or len(set(ids)) != len(ids):
                raise DatasetError(f"{spec_path}: every scene needs a unique string scene_id")
            for s in spec["scenes"]:
                self._validate_scene(s, spec_path)
            self._scenes_spec = spec["scenes"]
        self._mesh_cache: dict[str, trimesh.Trimesh] = {}
        self._scale: float | None = None if self.units == "auto" else UNIT_SCALE[self.units]

    def _validate_scene(self, s: dict, spec_path: Path) -> None:
        """Structure and numbers of one scenes.json scene (everything but its image files)."""
        sid = s["scene_id"]
        what = f"scenes.json scene {sid!r}"
        if not isinstance(s.get("objects", []), list):
            raise DatasetError(f"{what}: objects must be a list")
        for i, o in enumerate(s.get("objects", [])):
            if not isinstance(o, dict) or "object_id" not in o:
                raise DatasetError(f"{what} objects[{i}]: missing key 'object_id'")
            oid = o["object_id"]
            if oid not in self._gt_paths:
                bad = unsupported_files(self.gt_dir, str(oid))
                raise DatasetError(f"{spec_path}: scene {sid!r} names object {oid!r} with no mesh in {self.gt_dir}"
                                   + (f" ({bad[0].name}: unsupported mesh extension {bad[0].suffix}; supported: "
                                      f"{', '.join(MESH_EXTENSIONS)})" if bad else ""))
            if "pose" not in o:
                raise DatasetError(f"{what} object {oid!r} (objects[{i}]): missing key 'pose'")
            check_pose(o["pose"], f"{what} object {oid!r} (objects[{i}]) pose")
        if s.get("world_from_cam") is not None:
            check_pose(s["world_from_cam"], f"{what} world_from_cam")
        if s.get("up") is not None:
            check_up(s["up"], f"{what} up")
        size = check_image_size(s["image_size"], f"{what} image_size") if s.get("image_size") is not None else None
        if s.get("K") is not None:
            check_intrinsics(s["K"], size, f"{what} K")

    @property
    def scale(self) -> float:
        """Metres per scenes.json length unit (under ``auto``: the unit most gt meshes got)."""
        if self._scale is None:
            picks = collections.Counter(self.gt_mesh(o).metadata["units"] for o in self._gt_paths)
            self.units_chosen = max(sorted(picks), key=lambda u: picks[u])
            self._scale = UNIT_SCALE[self.units_chosen]
        return self._scale

    @property
    def object_ids(self) -> list[str]:
        return list(self._gt_paths)

    def mesh_units(self, object_id: str) -> tuple[str, str]:
        """(units, where they come from) of the gt mesh of ``object_id``."""
        if object_id in self._object_units:
            return self._object_units[object_id], "scenes.json objects"
        return self.units, self._units_source

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """``ROOT/gt/<object_id>.*`` in metres, welded (cached). Its unit, where that came from and its
        raw counts are in ``metadata`` (``validate.mesh_columns``; a wrong unit is a row flag,
        ``validate.mesh_flags``)."""
        if object_id not in self._mesh_cache:
            path = self._gt_paths.get(object_id)
            if path is None:
                raise DatasetError(f"no ground-truth mesh for {object_id!r} in {self.gt_dir}")
            units, source = self.mesh_units(object_id)
            try:
                mesh = load_mesh(path, units, units_source=source)
            except ReconUnreadable as exc:
                raise DatasetError(f"ground-truth mesh {path}: {exc}") from exc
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
        scale = self.scale
        world_from_cam = np.eye(4)
        if s.get("world_from_cam") is not None:
            world_from_cam = check_pose(s["world_from_cam"], f"{what} world_from_cam")
            world_from_cam[:3, 3] *= scale
        cam_from_world = np.linalg.inv(world_from_cam)
        objects = []
        for i, o in enumerate(s.get("objects", [])):
            pose = check_pose(o["pose"], f"{what} object {o['object_id']!r} (objects[{i}]) pose")
            pose[:3, 3] *= scale
            objects.append(ObjectRecord(o["object_id"], cam_from_world @ pose))
        up_cam = None
        if s.get("up") is not None:
            up_cam = check_up(world_from_cam[:3, :3].T @ check_up(s["up"], f"{what} up"), f"{what} up")
        image_size = check_image_size(s["image_size"], f"{what} image_size") if s.get("image_size") is not None else None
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
        for arr, key in ((depth, "depth"), (labels, "labels")):
            if arr is None:
                continue
            if image_size is None:
                image_size = (arr.shape[1], arr.shape[0])
            elif arr.shape != (image_size[1], image_size[0]):
                raise DatasetError(f"{what}: {key} is {arr.shape} (H, W) but image_size is {image_size} (W, H)")
        K = check_intrinsics(s["K"], image_size, f"{what} K") if s.get("K") is not None else None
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
    then ``<object_id>.<ext>`` (extensions in any letter case). Meshes are returned in metres, welded;
    their unit comes from ``<model>/model.json`` (``{"units": ..., "files": {"<relative path>":
    {"units": ...}}}``, the file's entry first) or else from ``units`` (``model.units``: m, cm, mm or
    auto); ``mesh.metadata`` records it (``validate.mesh_columns``)."""

    def __init__(self, root: str | Path | None, model: str, units: str = "m",
                 recon_root: str | Path | None = None) -> None:
        self.name = model
        self.units = _check_units(units, "model.units")
        self.base = _recon_base(root, recon_root)
        self.model_dir = self.base / model
        if not self.model_dir.is_dir():
            have = list_models(recon_root=self.base) if self.base.is_dir() else []
            raise DatasetError(f"no reconstructions of model {model!r}: {self.model_dir} is not a directory "
                               f"(models found: {have})")
        self._units_source = "argument"
        self._file_units: dict[str, str] = {}
        meta_path = self.model_dir / "model.json"
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except ValueError as exc:
                raise DatasetError(f"malformed {meta_path}: {exc}") from exc
            if not isinstance(meta, dict):
                raise DatasetError(f'{meta_path} must be {{"units": ..., "files": {{...}}}}')
            if "units" in meta:
                self.units = _check_units(meta["units"], f"{meta_path} units")
                self._units_source = "model.json"
            files = meta.get("files", {})
            if not isinstance(files, dict) or not all(isinstance(v, dict) and "units" in v for v in files.values()):
                raise DatasetError(f'{meta_path}: "files" must map relative paths to {{"units": ...}}')
            self._file_units = {Path(k).as_posix(): _check_units(v["units"], f"{meta_path} files[{k!r}].units")
                                for k, v in files.items()}

    def path(self, scene: Scene, obj: ObjectRecord) -> Path | None:
        """The reconstruction file for ``obj`` in ``scene``, or None."""
        if scene.scene_id is not None:
            p = find_mesh(self.model_dir / scene.scene_id, obj.object_id)
            if p is not None:
                return p
        return find_mesh(self.model_dir, obj.object_id)

    def file_units(self, path: Path) -> tuple[str, str]:
        """(units, where they come from) of one reconstruction file."""
        rel = path.relative_to(self.model_dir).as_posix()
        if rel in self._file_units:
            return self._file_units[rel], "model.json files"
        return self.units, self._units_source

    def _not_found(self, scene: Scene, obj: ObjectRecord) -> Exception:
        """``ReconUnreadable`` naming an unsupported file that is there, else ``ReconMissing``."""
        dirs = ([self.model_dir / scene.scene_id] if scene.scene_id is not None else []) + [self.model_dir]
        for d in dirs:
            bad = unsupported_files(d, obj.object_id)
            if bad:
                return ReconUnreadable(
                    f"unsupported mesh extension {bad[0].suffix}; supported: {', '.join(MESH_EXTENSIONS)} "
                    f"(any letter case): {self.name}/{bad[0].relative_to(self.model_dir).as_posix()}")
        tried = " and ".join(f"{d}/{obj.object_id}.*" for d in dirs)
        return ReconMissing(f"model {self.name!r} has no reconstruction of {obj.object_id!r} in scene "
                            f"{scene.scene_id!r} (looked for {tried})")

    def _load(self, path: Path) -> trimesh.Trimesh:
        units, source = self.file_units(path)
        return load_mesh(path, units, units_source=source)

    def reconstruct(self, scene: Scene, obj: ObjectRecord, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        """The stored mesh (metres, own frame, welded). Raises ``ReconMissing`` (no file) or
        ``ReconUnreadable`` (unsupported extension, unparseable file); an empty file or a point cloud
        comes back without faces (``validate.mesh_problem``: ``empty_mesh``).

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
            raise self._not_found(scene, obj)
        return self._load(path)
