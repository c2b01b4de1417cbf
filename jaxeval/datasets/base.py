"""Host-side records every dataset loader produces (no linear algebra here).

Conventions (stated once, used everywhere):
- lengths in metres; poses are 4x4 homogeneous matrices mapping column vectors, ``x_cam = T @ x_obj``;
- ``pose_cam [4, 4]``: object-to-camera, OpenCV camera (x right, y down, z forward);
- ``world_from_cam [4, 4]`` (optional): camera-to-world; ``up_cam [3]``: gravity-up in camera frame;
- ``K [3, 3]`` pinhole intrinsics in pixels, ``image_size = (width, height)``;
- ``depth [H, W]`` float32 metres (0 = no reading), ``labels [H, W]`` int32 instance index
  (0 = background, i + 1 = ``objects[i]``), so masks of all loaders share one convention.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Iterator, Protocol

import numpy as np
import trimesh

UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}


from ..errors import DatasetError  # noqa: E402,F401  (re-exported: loaders raise it)


@dataclasses.dataclass
class ObjectRecord:
    """One ground-truth object instance in a scene (or a lone object when the dataset has no scenes)."""

    object_id: str
    pose_cam: np.ndarray | None = None  # [4, 4] object-to-camera, metres
    visib_fract: float | None = None  # share of the object's projected area that is visible
    meta: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Scene:
    """One frame (or one lone object for datasets without scenes)."""

    dataset: str
    scene_id: str | None  # None for object-only datasets
    objects: list[ObjectRecord]
    K: np.ndarray | None = None  # [3, 3]
    image_size: tuple[int, int] | None = None  # (width, height)
    depth: np.ndarray | None = None  # [H, W] float32 metres
    labels: np.ndarray | None = None  # [H, W] int32, 0 background, i + 1 = objects[i]
    up_cam: np.ndarray | None = None  # [3] unit, camera frame
    world_from_cam: np.ndarray | None = None  # [4, 4]
    meta: dict = dataclasses.field(default_factory=dict)

    def mask(self, i: int) -> np.ndarray | None:
        """Visible mask [H, W] bool of ``objects[i]``."""
        return None if self.labels is None else self.labels == (i + 1)


class Dataset(Protocol):
    """What the runner needs from a dataset: scenes, and ground-truth meshes by object id."""

    name: str

    def scenes(self) -> Iterator[Scene]: ...

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """Ground-truth mesh in the frame its poses refer to, metres."""
        ...


class ReconSource(Protocol):
    """Where reconstructions come from: a folder of meshes, a probe model or an adapter."""

    name: str
    units: str

    def reconstruct(self, scene: Scene, obj: ObjectRecord, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        """The reconstruction of ``obj`` (own frame and scale unless ``units`` says otherwise).

        Raises ``ReconMissing`` when there is none, ``ReconUnreadable`` when it cannot be read."""
        ...


class ReconMissing(FileNotFoundError):
    pass


class ReconUnreadable(ValueError):
    pass


MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")


def load_mesh(path: str | Path, units: str = "m") -> trimesh.Trimesh:
    """Read any trimesh-readable mesh file (scenes are concatenated in their scene-graph frames) and
    convert it to metres. Raises ``ReconUnreadable`` on unreadable or empty files."""
    path = Path(path)
    if units not in UNIT_SCALE:
        raise DatasetError(f"unknown units {units!r}; expected one of {sorted(UNIT_SCALE)}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many exception types for bad files
        raise ReconUnreadable(f"cannot read {path.name}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise ReconUnreadable(f"{path.name} holds no triangle mesh ({type(loaded).__name__})")
    mesh = trimesh.Trimesh(
        vertices=np.asarray(loaded.vertices, np.float64) * UNIT_SCALE[units],
        faces=np.asarray(loaded.faces, np.int64),
        process=False,
    )
    return mesh


def find_mesh(folder: Path, stem: str) -> Path | None:
    """``folder/stem.<ext>`` for the first known mesh extension that exists."""
    for ext in MESH_EXTENSIONS:
        p = folder / f"{stem}{ext}"
        if p.exists():
            return p
    return None


def warn_implausible_size(mesh: trimesh.Trimesh, units: str, what: str, warn: Callable[[str], None]) -> None:
    """Household objects are 1 cm - 1 m across; outside [2 mm, 3 m] the units are probably wrong."""
    if len(mesh.vertices) == 0:
        return
    extent = float(np.max(np.ptp(np.asarray(mesh.vertices), axis=0)))
    if not np.isfinite(extent):
        return
    if extent < 0.002 or extent > 3.0:
        warn(f"{what}: largest extent {extent:.4g} m is implausible for a household object with units={units!r}")
