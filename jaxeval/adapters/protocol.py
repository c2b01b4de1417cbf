"""The reconstruction adapter protocol: how any single-view model plugs into jaxeval.

An *adapter* is a Python callable, importable by dotted path ``"pkg.module:Callable"`` (a function,
or a class that is instantiated once with the config's ``model.kwargs`` and then called). It takes
one ``View`` and returns the reconstruction of the view's objects::

    def my_model(view: View) -> dict[str, trimesh.Trimesh] | Reconstruction | trimesh.Trimesh | ...

Accepted return values (``validate_output`` turns each into a checked ``Reconstruction``):
- ``{object_id: mesh}``: one mesh per object, each in its own frame and scale (object-level models);
- ``{object_id: (mesh, pose_cam)}``: with the model's own 4x4 object-to-camera pose of that frame;
- one ``trimesh.Trimesh`` (or a ``trimesh.Scene``): a whole-scene mesh in the camera frame (metres);
  its connected components are assigned to objects by the instance mask their projected vertices
  fall in most often (components that land on no object are dropped and counted);
- a ``Reconstruction`` built directly.
A mesh may be a ``trimesh.Trimesh``, a ``(vertices [V, 3], faces [F, 3])`` pair or a dict with
``vertices``/``faces`` (numpy, JAX or torch arrays). Objects the model skipped are simply absent
(they become ``missing_recon`` rows); unknown object ids, non-finite vertices, out-of-range faces or
non-rigid poses raise ``AdapterOutputError`` with the reason.

Frames follow ``jaxeval.datasets.base``: OpenCV camera, metres, ``x_cam = pose_cam @ x_obj``.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh

from ..datasets.base import Scene


class AdapterOutputError(ValueError):
    """An adapter returned something that is not a reconstruction of the view (reason in the message)."""


class AdapterLoadError(ImportError):
    """``model.target`` does not name an importable callable."""


@dataclasses.dataclass
class View:
    """What a single-view model gets: one camera image of a scene.

    rgb [H, W, 3] uint8 (None when the dataset has no colour image, e.g. the embedded synthetic
    scenes); depth [H, W] float32 metres (0 = no reading; None for RGB-only inputs); labels [H, W]
    int32 instance masks (0 = background, i + 1 = ``object_ids[i]``); K [3, 3] pixels;
    image_size (width, height). ``dataset``/``scene_id`` identify the frame (for logs, never for
    looking up answers)."""

    rgb: np.ndarray | None
    depth: np.ndarray | None
    labels: np.ndarray | None
    K: np.ndarray
    image_size: tuple[int, int]
    object_ids: list[str]
    dataset: str = ""
    scene_id: str | None = None

    def mask(self, i: int) -> np.ndarray:
        """Visible mask [H, W] bool of ``object_ids[i]`` (all False without labels)."""
        if self.labels is None:
            w, h = self.image_size
            return np.zeros((h, w), bool)
        return self.labels == (i + 1)

    def only(self, i: int) -> "View":
        """The same image with a single object (``object_ids[i]``, label 1): for per-object models."""
        labels = None if self.labels is None else (self.labels == i + 1).astype(np.int32)
        return dataclasses.replace(self, labels=labels, object_ids=[self.object_ids[i]])


def view_from_scene(scene: Scene, load_rgb: bool = True) -> View:
    """The ``View`` of a dataset ``Scene``: its depth, labels, K and image size, and the colour image
    from ``scene.meta["color_path"]`` when the loader recorded one (YCB-Video). Raises ValueError on
    scenes without a camera (object-only datasets cannot be reconstructed from a view)."""
    if scene.K is None or scene.image_size is None:
        raise ValueError(f"scene {scene.scene_id!r} of {scene.dataset!r} has no camera (K, image_size): "
                         "an adapter needs a view")
    rgb = None
    path = scene.meta.get("color_path") if load_rgb else None
    if path and Path(path).is_file():
        from PIL import Image

        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"), np.uint8)
    w, h = (int(v) for v in scene.image_size)
    for name, arr in (("depth", scene.depth), ("labels", scene.labels), ("rgb", rgb)):
        if arr is not None and tuple(arr.shape[:2]) != (h, w):
            raise ValueError(f"scene {scene.scene_id!r}: {name} is {arr.shape[:2]} (H, W), image_size is {(w, h)}")
    return View(rgb=rgb, depth=None if scene.depth is None else np.asarray(scene.depth, np.float32),
                labels=None if scene.labels is None else np.asarray(scene.labels, np.int32),
                K=np.asarray(scene.K, np.float64), image_size=(w, h),
                object_ids=[o.object_id for o in scene.objects], dataset=scene.dataset, scene_id=scene.scene_id)


@dataclasses.dataclass
class Reconstruction:
    """A validated adapter output. ``meshes``: object id -> mesh (own frame, metres unless the source
    says otherwise); ``poses``: object id -> [4, 4] object-to-camera (only the objects the model gave
    a pose for); ``dropped_components``: scene-mesh parts assigned to no object."""

    meshes: dict[str, trimesh.Trimesh]
    poses: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    dropped_components: int = 0

    def mesh(self, object_id: str) -> trimesh.Trimesh | None:
        """The mesh of ``object_id`` with its pose (if any) in ``metadata["pose_cam"]``, or None."""
        m = self.meshes.get(object_id)
        if m is None:
            return None
        out = trimesh.Trimesh(np.array(m.vertices, np.float64), np.array(m.faces, np.int64), process=False)
        if object_id in self.poses:
            out.metadata["pose_cam"] = np.array(self.poses[object_id], np.float64)
        return out


def _array(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def as_mesh(obj: Any, what: str) -> trimesh.Trimesh:
    """A ``Trimesh`` from a Trimesh / trimesh.Scene / (vertices, faces) / {"vertices", "faces"};
    AdapterOutputError when it is none of these or is not a usable triangle mesh."""
    if isinstance(obj, trimesh.Scene):
        obj = obj.to_geometry() if hasattr(obj, "to_geometry") else obj.dump(concatenate=True)
    if isinstance(obj, trimesh.Trimesh):
        v, f = np.asarray(obj.vertices), np.asarray(obj.faces)
    elif isinstance(obj, dict) and "vertices" in obj and "faces" in obj:
        v, f = _array(obj["vertices"]), _array(obj["faces"])
    elif isinstance(obj, (tuple, list)) and len(obj) == 2:
        v, f = _array(obj[0]), _array(obj[1])
    else:
        raise AdapterOutputError(f"{what}: expected a mesh (trimesh.Trimesh, (vertices, faces) or "
                                 f"{{'vertices', 'faces'}}), got {type(obj).__name__}")
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise AdapterOutputError(f"{what}: vertices must be [V, 3] and faces [F, 3], got {v.shape} and {f.shape}")
    if len(v) == 0 or len(f) == 0:
        raise AdapterOutputError(f"{what}: empty mesh ({len(v)} vertices, {len(f)} faces)")
    if not np.issubdtype(f.dtype, np.integer):
        raise AdapterOutputError(f"{what}: faces must be integers, got {f.dtype}")
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise AdapterOutputError(f"{what}: {int((~np.isfinite(v).all(1)).sum())} vertices are NaN or infinite")
    if f.min() < 0 or f.max() >= len(v):
        raise AdapterOutputError(f"{what}: face indices outside 0..{len(v) - 1}")
    return trimesh.Trimesh(v, f.astype(np.int64), process=False)


def as_pose(obj: Any, what: str, tol: float = 1e-3) -> np.ndarray:
    """A finite rigid 4x4 object-to-camera pose (rotation orthonormal within ``tol``, det +1)."""
    T = _array(obj).astype(np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise AdapterOutputError(f"{what}: a pose must be a finite 4x4 (or 3x4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise AdapterOutputError(f"{what}: the pose is not rigid (rotation not orthonormal with det +1, or "
                                 "last row not [0 0 0 1]); put scale into the mesh, not the pose")
    return T


def split_scene_mesh(mesh: trimesh.Trimesh, view: View) -> tuple[dict[str, trimesh.Trimesh], int]:
    """Assign the connected components of a camera-frame scene mesh to the view's objects: each
    component goes to the instance label most of its in-image, in-front vertices project onto
    (nearest pixel); components over background only, or off the image, are dropped. Returns
    (object id -> mesh, number of dropped components)."""
    if view.labels is None:
        raise AdapterOutputError("a whole-scene mesh needs instance masks in the view to be split into objects")
    w, h = view.image_size
    comps = mesh.split(only_watertight=False) if len(mesh.faces) else []
    parts: dict[str, list[trimesh.Trimesh]] = {}
    dropped = 0
    for c in comps:
        v = np.asarray(c.vertices)
        front = v[:, 2] > 1e-6
        u = np.rint(view.K[0, 0] * v[front, 0] / v[front, 2] + view.K[0, 1] * v[front, 1] / v[front, 2] + view.K[0, 2])
        r = np.rint(view.K[1, 1] * v[front, 1] / v[front, 2] + view.K[1, 2])
        ok = (u >= 0) & (u < w) & (r >= 0) & (r < h)
        lab = view.labels[r[ok].astype(int), u[ok].astype(int)]
        lab = lab[lab > 0]
        if len(lab) == 0:
            dropped += 1
            continue
        best = int(np.bincount(lab).argmax())
        if best > len(view.object_ids):
            dropped += 1
            continue
        parts.setdefault(view.object_ids[best - 1], []).append(c)
    return {k: trimesh.util.concatenate(v) if len(v) > 1 else v[0] for k, v in parts.items()}, dropped


def validate_output(out: Any, view: View) -> Reconstruction:
    """Check and normalise an adapter's return value (see the module docstring)."""
    if isinstance(out, Reconstruction):
        items = {k: (m, out.poses.get(k)) for k, m in out.meshes.items()}
        dropped = out.dropped_components
    elif isinstance(out, (trimesh.Trimesh, trimesh.Scene)):
        meshes, dropped = split_scene_mesh(as_mesh(out, "scene mesh"), view)
        ident = np.eye(4)  # camera-frame geometry: the pose of its frame is the identity
        return Reconstruction(meshes, {k: ident.copy() for k in meshes}, dropped)
    elif isinstance(out, dict):
        items, dropped = {}, 0
        for k, v in out.items():
            items[k] = (v[0], v[1]) if _is_mesh_and_pose(v) else (v, None)
    elif out is None:
        raise AdapterOutputError("the adapter returned None (expected meshes per object or one scene mesh)")
    else:
        raise AdapterOutputError(f"unsupported adapter output {type(out).__name__}: return "
                                 "{object_id: mesh}, {object_id: (mesh, pose_cam)}, a scene mesh or a Reconstruction")
    unknown = sorted(str(k) for k in items if k not in view.object_ids)
    if unknown:
        raise AdapterOutputError(f"meshes for object ids not in the view: {unknown} (view has {view.object_ids})")
    meshes, poses = {}, {}
    for k, (m, pose) in items.items():
        meshes[k] = as_mesh(m, f"object {k!r}")
        if pose is not None:
            poses[k] = as_pose(pose, f"object {k!r}")
    return Reconstruction(meshes, poses, int(dropped))


def _is_mesh_and_pose(v: Any) -> bool:
    """``(mesh, pose)`` rather than ``(vertices, faces)``: a pair whose first item is itself a mesh
    (Trimesh, Scene, dict or pair); a pair of two arrays is ``(vertices, faces)``."""
    return isinstance(v, tuple) and len(v) == 2 and isinstance(v[0], (trimesh.Trimesh, trimesh.Scene, dict, tuple, list))


def load_adapter(target: str, kwargs: dict | None = None) -> Callable[[View], Any]:
    """Import ``"pkg.module:Callable"`` (``"pkg.module.Callable"`` also accepted). A class is
    instantiated with ``kwargs`` (model loading happens here, outside any timing); a function gets
    ``kwargs`` bound as keyword arguments. AdapterLoadError on a bad target."""
    if not isinstance(target, str) or not target.strip():
        raise AdapterLoadError("model.target must be 'pkg.module:Callable'")
    mod_name, sep, attr = target.partition(":")
    if not sep:
        mod_name, _, attr = target.rpartition(".")
    if not mod_name or not attr:
        raise AdapterLoadError(f"model.target={target!r} must be 'pkg.module:Callable'")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:
        raise AdapterLoadError(f"cannot import {mod_name!r} for model.target={target!r}: {type(exc).__name__}: {exc}") from exc
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise AdapterLoadError(f"{mod_name!r} has no attribute {attr!r} (model.target={target!r})")
        obj = getattr(obj, part)
    kwargs = dict(kwargs or {})
    if inspect.isclass(obj):
        try:
            obj = obj(**kwargs)
        except TypeError as exc:
            raise AdapterLoadError(f"cannot construct {target} with {sorted(kwargs)}: {exc}") from exc
    elif kwargs:
        obj = functools.partial(obj, **kwargs)
    if not callable(obj):
        raise AdapterLoadError(f"model.target={target!r} is not callable")
    return obj
