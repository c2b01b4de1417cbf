"""Scene-level model outputs in the folder layout: the model's own object poses, or one whole-scene
mesh split into objects. Read by ``FolderRecon`` (any dataset: folder, YCB-Video, BOP through
``model.recon_root``) whenever ``<recon_root>/<model>/<scene_id>/model_poses.json`` exists; without
that file a scene folder is the object-level layout (meshes in their own frames, no poses).

Per-object form (one mesh per object, in the model's own frame and scale, plus its pose)::

    <model>/<scene_id>/<object_id>.<ply|obj|...>       # one mesh per object
    <model>/<scene_id>/model_poses.json
    {
      "units": "m",                  # units of the pose translations (default: the model's units)
      "objects": {                   # object id -> 4x4 object-to-camera pose (OpenCV camera of the
        "mug": {"pose_cam": [[r, r, r, tx], [r, r, r, ty], [r, r, r, tz], [0, 0, 0, 1]]},
        ...                          # frame), row lists mapping column vectors: x_cam = T x_mesh
      }
    }

Whole-scene form (one mesh for the whole scene)::

    <model>/<scene_id>/model_poses.json
    {
      "units": "m",                  # units of the scene mesh and of scene_pose_cam's translation
      "scene_mesh": "scene.ply",     # relative to the scene folder
      "scene_pose_cam": [[...] x4],  # optional scene-mesh-frame -> camera (default identity)
      "split": "components",         # or "face_labels"
      "face_labels": "labels.npy",   # face_labels only: [F] ints (.npy, or an inline list)
      "label_names": {"1": "mug"},   # face_labels only: label -> object id (other labels ignored)
      "depth_tol": 0.02              # components only: metres, see below
    }

``components``: the mesh is split into connected components (shared vertices, after merging
duplicate positions); each component goes to one object by a vote of its area-uniform surface
samples, moved into the camera frame: a sample votes for the instance label of the pixel it projects
to when it is visible there (|z - depth| < ``depth_tol``); a component with no visible sample votes
with every in-image sample; one with none goes to the object whose pose origin is nearest. The
matching therefore needs the scene's camera (K, instance labels, depth) and a scene mesh roughly in
place. Every object's part gets ``pose_cam = scene_pose_cam``; an object without a part is
``ReconMissing``.

Poses are validated (``validate_pose``): a finite 4x4 (a 3x4 gets the row [0, 0, 0, 1]), bottom row
[0, 0, 0, 1], rotation orthonormal within ``ORTHO_TOL`` (max |R^T R - I|) with det +1 (no scale, no
reflection: the mesh carries the scale), translation under ``MAX_TRANSLATION_M`` after units. Any
violation raises ``PoseError`` (a ``ReconUnreadable``: the row gets status ``unreadable``) naming the
model, scene and object.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .base import (
    UNIT_SCALE,
    ObjectRecord,
    ReconMissing,
    ReconUnreadable,
    Scene,
    find_mesh,
    load_mesh,
)

POSES_FILE = "model_poses.json"
ORTHO_TOL = 1e-4  # max |R^T R - I| of an accepted rotation (float32 round-trips are ~1e-7)
MAX_TRANSLATION_M = 100.0  # a pose further than this from the camera means wrong units


class PoseError(ReconUnreadable):
    """A model pose or scene layout that cannot be used (names model, scene and object)."""


def validate_pose(value: Any, what: str, scale: float = 1.0, tol: float = ORTHO_TOL) -> np.ndarray:
    """``value`` as a validated rigid 4x4 (float64, translation x ``scale`` = metres); PoseError otherwise."""
    try:
        T = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:
        raise PoseError(f"{what}: pose is not a numeric matrix ({exc})") from exc
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise PoseError(f"{what}: pose must be 4x4 (or 3x4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise PoseError(f"{what}: pose has NaN or infinite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise PoseError(f"{what}: pose bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        raise PoseError(f"{what}: rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g}; "
                        "poses must be rigid, the mesh carries any scale)")
    det = float(np.linalg.det(R))
    if det < 0:
        raise PoseError(f"{what}: rotation has det {det:.4f} (a reflection); det must be +1")
    T = T.copy()
    T[:3, 3] *= scale
    dist = float(np.linalg.norm(T[:3, 3]))
    if dist > MAX_TRANSLATION_M:
        raise PoseError(f"{what}: translation {dist:.4g} m from the camera is implausible (wrong units?)")
    return T


def _read_spec(path: Path, what: str) -> dict:
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PoseError(f"{what}: malformed {path.name}: {exc}") from exc
    if not isinstance(spec, dict):
        raise PoseError(f"{what}: {path.name} must hold a JSON object")
    units = spec.get("units")
    if units is not None and units not in UNIT_SCALE:
        raise PoseError(f"{what}: units {units!r} must be one of {sorted(UNIT_SCALE)}")
    has_objects, has_scene = "objects" in spec, "scene_mesh" in spec
    if has_objects == has_scene:
        raise PoseError(f"{what}: {path.name} needs exactly one of 'objects' (per-object poses) or "
                        "'scene_mesh' (whole-scene mesh)")
    if has_objects and not isinstance(spec["objects"], dict):
        raise PoseError(f"{what}: 'objects' must map object ids to {{\"pose_cam\": 4x4}}")
    if has_scene and spec.get("split", "components") not in ("components", "face_labels"):
        raise PoseError(f"{what}: split {spec.get('split')!r} must be 'components' or 'face_labels'")
    return spec


# ----------------------------------------------------------------------------- whole-scene split

def mesh_components(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Face index arrays of the connected components (vertices at equal positions count as shared)."""
    v = np.asarray(mesh.vertices)
    _, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    merged = inv.reshape(-1)[np.asarray(mesh.faces)]
    return [np.asarray(c, np.int64) for c in trimesh.graph.connected_components(
        trimesh.graph.face_adjacency(merged), nodes=np.arange(len(merged)), min_len=1)]


def submesh(mesh: trimesh.Trimesh, faces: np.ndarray) -> trimesh.Trimesh:
    """The faces ``faces`` of ``mesh`` with only the vertices they use."""
    f = np.asarray(mesh.faces)[faces]
    used, inv = np.unique(f, return_inverse=True)
    return trimesh.Trimesh(np.asarray(mesh.vertices)[used], inv.reshape(f.shape), process=False)


def match_components(parts: list[trimesh.Trimesh], scene: Scene, depth_tol: float = 0.02, n_votes: int = 512,
                     seed: int = 0) -> list[int | None]:
    """Object index (into ``scene.objects``) of each part (camera frame, metres): the majority instance
    label of its visible samples (see module docstring); None when nothing can decide."""
    out: list[int | None] = []
    rng = np.random.default_rng(seed)
    origins = np.array([np.asarray(o.pose_cam)[:3, 3] if o.pose_cam is not None else [np.nan] * 3
                        for o in scene.objects])
    for part in parts:
        if part.area <= 0:
            out.append(None)
            continue
        pts = trimesh.sample.sample_surface(part, n_votes, seed=rng)[0]
        choice = None
        if scene.K is not None and scene.labels is not None:
            h, w = scene.labels.shape
            z = pts[:, 2]
            front = z > 1e-6
            uv = (pts[front] @ np.asarray(scene.K).T)
            u = np.round(uv[:, 0] / uv[:, 2]).astype(np.int64)
            v = np.round(uv[:, 1] / uv[:, 2]).astype(np.int64)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            u, v, zz = u[inside], v[inside], z[front][inside]
            lab = scene.labels[v, u]
            fg = lab > 0
            vis = fg.copy()
            if scene.depth is not None:
                d = scene.depth[v, u]
                vis &= (d > 0) & (np.abs(zz - d) < depth_tol)
            for sel in (vis, fg):
                if sel.any():
                    counts = np.bincount(lab[sel], minlength=len(scene.objects) + 1)
                    choice = int(np.argmax(counts[1:]))
                    break
        if choice is None and np.isfinite(origins).all() and len(origins):
            choice = int(np.argmin(np.linalg.norm(origins - part.centroid, axis=1)))
        out.append(choice)
    return out


def split_scene_mesh(mesh: trimesh.Trimesh, scene: Scene, scene_pose_cam: np.ndarray | None = None,
                     split: str = "components", face_labels: np.ndarray | None = None,
                     label_names: dict | None = None, depth_tol: float = 0.02, what: str = "scene mesh"
                     ) -> dict[str, trimesh.Trimesh]:
    """object_id -> its part of a whole-scene ``mesh`` (in the mesh's frame, metres). ``split``:
    ``components`` (matched with ``match_components`` after ``scene_pose_cam``) or ``face_labels``
    ([F] ints with ``label_names`` {label: object id})."""
    T = np.eye(4) if scene_pose_cam is None else np.asarray(scene_pose_cam, np.float64)
    ids = [o.object_id for o in scene.objects]
    groups: dict[str, list[np.ndarray]] = {}
    if split == "face_labels":
        if face_labels is None or label_names is None:
            raise PoseError(f"{what}: split 'face_labels' needs face_labels and label_names")
        lab = np.asarray(face_labels).reshape(-1)
        if len(lab) != len(mesh.faces) or lab.dtype.kind not in "iu":
            raise PoseError(f"{what}: face_labels must be {len(mesh.faces)} integers (one per face), got "
                            f"{len(lab)} of dtype {lab.dtype}")
        for key, oid in label_names.items():
            if oid not in ids:
                raise PoseError(f"{what}: label_names maps {key} to {oid!r}, which is not an object of the scene "
                                f"({ids})")
            groups.setdefault(oid, []).append(np.flatnonzero(lab == int(key)))
    elif split == "components":
        comps = mesh_components(mesh)
        parts_cam = [submesh(mesh, c) for c in comps]
        for p in parts_cam:
            p.vertices = np.asarray(p.vertices) @ T[:3, :3].T + T[:3, 3]
        for c, k in zip(comps, match_components(parts_cam, scene, depth_tol)):
            if k is not None:
                groups.setdefault(ids[k], []).append(c)
    else:
        raise PoseError(f"{what}: unknown split {split!r}")
    return {oid: submesh(mesh, np.concatenate(fs)) for oid, fs in groups.items() if sum(map(len, fs))}


# ----------------------------------------------------------------------------- FolderRecon hook

class SceneLayout:
    """The parsed ``model_poses.json`` of one scene folder (cached by ``layout_reconstruct``)."""

    def __init__(self, folder: Path, model: str, scene: Scene, units: str):
        self.folder, self.model, self.scene_id = folder, model, scene.scene_id
        self.what = f"model {model!r} scene {scene.scene_id!r}"
        self.spec = _read_spec(folder / POSES_FILE, self.what)
        self.mesh_units = units
        self.scale = UNIT_SCALE[self.spec.get("units") or units]
        self._parts: dict[str, trimesh.Trimesh] | None = None
        self._scene_pose: np.ndarray | None = None

    @property
    def whole_scene(self) -> bool:
        return "scene_mesh" in self.spec

    def pose(self, object_id: str) -> np.ndarray:
        entry = self.spec["objects"].get(object_id)
        what = f"{self.what} object {object_id!r}"
        if entry is None:
            raise PoseError(f"{what}: no pose in {POSES_FILE} (it lists {sorted(self.spec['objects'])})")
        if not isinstance(entry, dict) or "pose_cam" not in entry:
            raise PoseError(f'{what}: entry must be {{"pose_cam": 4x4}}')
        return validate_pose(entry["pose_cam"], what, self.scale)

    def parts(self, scene: Scene) -> dict[str, trimesh.Trimesh]:
        if self._parts is None:
            s = self.spec
            path = self.folder / str(s["scene_mesh"])
            if not path.is_file():
                raise ReconMissing(f"{self.what}: scene mesh {path} does not exist")
            units = s.get("units") or self.mesh_units
            mesh = load_mesh(path, units)
            self._scene_pose = validate_pose(s["scene_pose_cam"], f"{self.what} scene_pose_cam",
                                             UNIT_SCALE[units]) if s.get("scene_pose_cam") is not None else np.eye(4)
            labels = s.get("face_labels")
            if isinstance(labels, str):
                lp = self.folder / labels
                if not lp.is_file():
                    raise PoseError(f"{self.what}: face_labels file {lp} does not exist")
                labels = np.load(lp)
            self._parts = split_scene_mesh(mesh, scene, self._scene_pose, s.get("split", "components"),
                                           None if labels is None else np.asarray(labels),
                                           s.get("label_names"), float(s.get("depth_tol", 0.02)), self.what)
        return self._parts

    def reconstruct(self, scene: Scene, obj: ObjectRecord) -> trimesh.Trimesh:
        if self.whole_scene:
            parts = self.parts(scene)
            if obj.object_id not in parts:
                raise ReconMissing(f"{self.what}: no part of the scene mesh belongs to {obj.object_id!r} "
                                   f"(parts found for {sorted(parts)})")
            p = parts[obj.object_id]
            mesh = trimesh.Trimesh(np.array(p.vertices), np.array(p.faces), process=False)
            mesh.metadata["pose_cam"] = self._scene_pose.copy()
            mesh.metadata["scene_layout"] = "whole_scene"
            return mesh
        path = find_mesh(self.folder, obj.object_id)
        if path is None:
            raise ReconMissing(f"{self.what}: no mesh {self.folder}/{obj.object_id}.* beside {POSES_FILE}")
        pose = self.pose(obj.object_id)  # validated before the mesh is read: a bad pose is the error
        mesh = load_mesh(path, self.mesh_units)
        if len(mesh.faces) == 0:
            raise ReconUnreadable(f"{path.name} has no faces")
        mesh.metadata["pose_cam"] = pose
        mesh.metadata["scene_layout"] = "per_object"
        return mesh


def layout_reconstruct(model_dir: Path, model: str, units: str, scene: Scene, obj: ObjectRecord,
                       cache: dict) -> trimesh.Trimesh | None:
    """The scene-level reconstruction of ``obj`` when ``model_dir/<scene_id>/model_poses.json`` exists
    (``rec.metadata["pose_cam"]`` set), else None (object-level layout). ``cache``: the caller's dict
    (one parsed layout per scene folder)."""
    if scene.scene_id is None:
        return None
    folder = Path(model_dir) / scene.scene_id
    spec = folder / POSES_FILE
    if not spec.is_file():
        return None
    key = (str(folder), id(scene))
    if key not in cache:
        cache.clear()  # scenes come one at a time; keep only the current one
        cache[key] = SceneLayout(folder, model, scene, units)
    return cache[key].reconstruct(scene, obj)
