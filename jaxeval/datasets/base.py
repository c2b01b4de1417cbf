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
from typing import Iterator, Protocol

import numpy as np
import trimesh

from jaxeval.errors import DatasetError
from jaxeval.validate import UNIT_SCALE, pick_units

__all__ = ["DatasetError", "UNIT_SCALE"]  # re-exported: loaders and tests import them from here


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




MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")  # matched case-insensitively


def weld_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Weld a triangle soup for geometry: seam duplicates merged, unreferenced vertices removed.

    ``vertices [V, 3]``, ``faces [F, 3]`` int. Texture and normal seams split one surface point into
    several vertices at the same position; each seam then shows up as two *boundary* edges with the
    same end positions and opposite directions. Exactly those pairs are stitched: two vertices are
    merged only when an edge through them is a seam, i.e. exactly two open (one-face) edges of opposite
    direction lie on one position edge (by exact coordinates), or a seam runs through a zero-area
    sliver (``_stitch_slivers``). Vertices that merely coincide
    (the pinch points of the YCB google_16k meshes, where a plain merge by position makes edges of
    four faces) stay apart, so a watertight mesh comes back unchanged. A stitch that would still give
    an edge of more than two faces is undone. Faces whose corners collapse onto one vertex (possible
    only for faces that already had two corners at one position) are dropped; zero-area faces with
    three distinct corners are kept (they carry no area, mass or samples). Vertices no face uses are
    removed. Order is kept: surviving vertices and faces keep their relative order, so a mesh with
    nothing to weld is returned bit-identical.

    Returns (vertices [V', 3], faces [F', 3] int64, info) with info ``merged`` (vertices merged into
    another), ``unreferenced`` (removed), ``degenerate_dropped`` (faces), ``welded`` (bool: anything
    changed). Non-finite vertices or out-of-range faces are returned untouched (``welded`` False,
    ``skipped`` says why) so that validation can report them."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    info = {"merged": 0, "unreferenced": 0, "degenerate_dropped": 0, "welded": False}
    if len(f) == 0 or len(v) == 0:
        return v, f, info
    if f.min() < 0 or f.max() >= len(v):
        return v, f, {**info, "skipped": "face indices out of range"}
    if not np.all(np.isfinite(v)):
        return v, f, {**info, "skipped": "non-finite vertices"}
    _, pos = np.unique(v, axis=0, return_inverse=True)
    pos = pos.reshape(-1)
    parent = np.arange(len(v))
    if len(np.unique(pos)) < len(v):
        parent = _stitch_seams(v, f, pos)
    # degenerate faces (repeated corners after the merge) are dropped
    fw = parent[f]
    keep = (fw[:, 0] != fw[:, 1]) & (fw[:, 1] != fw[:, 2]) & (fw[:, 0] != fw[:, 2])
    dropped = keep.sum() < len(f)
    fw = fw[keep]
    used = np.zeros(len(v), bool)
    used[fw.reshape(-1)] = True
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(int(used.sum()))
    info["merged"] = int((parent != np.arange(len(v))).sum())
    info["degenerate_dropped"] = int((~keep).sum())
    info["unreferenced"] = int(len(v) - used.sum() - info["merged"])
    if info["merged"] == 0 and not dropped and used.all():
        return v, f, info
    info["welded"] = True
    return v[used], remap[fw], info


def _stitch_seams(v: np.ndarray, f: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """``parent [V]``: each vertex's representative (the smallest vertex id of its stitched group)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nv = len(v)
    he = np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2)  # directed half-edges (a -> b)
    und = np.sort(he, axis=1)
    _, e_inv, e_cnt = np.unique(und, axis=0, return_inverse=True, return_counts=True)
    boundary = e_cnt[e_inv.reshape(-1)] == 1  # the vertex edge has one face: an open edge or a seam
    phe = pos[he]  # half-edges in position ids
    pund = np.sort(phe, axis=1)
    _, p_inv = np.unique(pund, axis=0, return_inverse=True)
    p_inv = p_inv.reshape(-1)
    n_open = np.bincount(p_inv, weights=boundary.astype(np.float64))  # open half-edges per position edge
    # seam candidates: open half-edges of non-zero length, exactly two on their position edge (other,
    # closed sheets through the same positions, as at pinch points, are left alone)
    cand = np.flatnonzero(boundary & (n_open[p_inv] == 2) & (phe[:, 0] != phe[:, 1]))
    extra = _stitch_slivers(he, phe, p_inv, boundary, np.flatnonzero(n_open == 4))
    if len(cand) == 0 and not extra:
        return np.arange(nv)
    order = cand[np.argsort(p_inv[cand], kind="stable")]
    grp = p_inv[order]
    first = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])
    sizes = np.diff(np.r_[first, len(order)])
    pairs = first[sizes == 2]
    h1, h2 = order[pairs], order[pairs + 1]
    opposite = (phe[h1, 0] == phe[h2, 1]) & (phe[h1, 1] == phe[h2, 0])  # consistent winding only
    h1, h2 = h1[opposite], h2[opposite]
    if extra:
        x1, x2 = np.asarray(extra, np.int64).T
        h1, h2 = np.r_[h1, x1], np.r_[h2, x2]
    a = np.r_[he[h1, 0], he[h1, 1]]
    b = np.r_[he[h2, 1], he[h2, 0]]
    banned = np.zeros(nv, bool)
    parent = np.arange(nv)
    for _ in range(8):  # undo stitches that still leave an edge of > 2 faces (rare), then retry
        ok = ~(banned[a] | banned[b])
        g = coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(nv, nv))
        _, label = connected_components(g, directed=False)
        rep = np.full(label.max() + 1, nv, np.int64)
        np.minimum.at(rep, label, np.arange(nv))
        parent = rep[label]
        wund = np.sort(parent[he], axis=1)
        wund = wund[wund[:, 0] != wund[:, 1]]
        _, w_inv, w_cnt = np.unique(wund, axis=0, return_inverse=True, return_counts=True)
        over = np.unique(wund[(w_cnt > 2)[w_inv.reshape(-1)]])
        grouped = np.bincount(parent, minlength=nv)[parent] > 1
        new = grouped & np.isin(parent, over) & ~banned
        if not new.any():
            return parent
        banned |= new
    return parent


def _stitch_slivers(he: np.ndarray, phe: np.ndarray, p_inv: np.ndarray, boundary: np.ndarray,
                    groups: np.ndarray) -> list[tuple[int, int]]:
    """Seam pairs where a seam runs through a sliver: four open half-edges on one position edge, two
    of them the two directions of one zero-area face (two corners at one position), the other two of
    regular faces in opposite directions. The sliver is kept between them (as in the shipped mesh):
    each regular half-edge is stitched to the sliver's half-edge of the opposite direction. Any other
    configuration of three or more open half-edges stays open."""
    out: list[tuple[int, int]] = []
    if len(groups) == 0:
        return out
    fp = phe.reshape(-1, 3, 2)[:, :, 0]  # position id of each face corner
    sliver = (fp[:, 0] == fp[:, 1]) | (fp[:, 1] == fp[:, 2]) | (fp[:, 0] == fp[:, 2])
    order = np.argsort(p_inv, kind="stable")
    starts = np.searchsorted(p_inv[order], groups)
    ends = np.searchsorted(p_inv[order], groups, side="right")
    for s0, s1 in zip(starts, ends):
        hs = [int(h) for h in order[s0:s1] if boundary[h]]
        reg = [h for h in hs if not sliver[h // 3]]
        sl = [h for h in hs if sliver[h // 3]]
        if len(reg) != 2 or len(sl) != 2 or sl[0] // 3 != sl[1] // 3:
            continue
        if phe[reg[0], 0] != phe[reg[1], 1] or phe[sl[0], 0] != phe[sl[1], 1]:
            continue
        for r in reg:
            s = next(x for x in sl if phe[x, 0] == phe[r, 1])
            out.append((r, s))
    return out


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def load_mesh(path: str | Path, units: str = "m", *, weld: bool = True,
              units_source: str = "argument") -> trimesh.Trimesh:
    """Read a mesh file (``MESH_EXTENSIONS``, any letter case; scenes are concatenated in their
    scene-graph frames), convert it to metres and weld it for geometry (``weld_geometry``).

    ``units``: "m", "cm", "mm", or "auto" (picked from the object's extent, ``validate.pick_units``).
    The returned mesh carries ``metadata``: ``source`` (file name), ``units`` (the unit applied),
    ``units_source`` (``units_source``, or "auto"), ``raw_vertices``/``raw_faces`` (as stored in the
    file), ``weld`` (``weld_geometry``'s info) and, for files without faces, ``empty_reason``.

    An empty (0-byte) file or a file holding vertices only (a point cloud) gives a mesh without faces
    (``validate.mesh_problem`` reports ``empty_mesh``). Raises ``ReconUnreadable`` for an unsupported
    extension (named as such), a file that does not parse, or bytes that parse to nothing."""
    path = Path(path)
    if units != "auto" and units not in UNIT_SCALE:
        raise DatasetError(f"unknown units {units!r}; expected one of {sorted(UNIT_SCALE)} or 'auto'")
    ext = _suffix(path)
    if ext not in MESH_EXTENSIONS:
        raise ReconUnreadable(f"unsupported mesh extension {path.suffix or '(none)'}; supported: "
                              f"{', '.join(MESH_EXTENSIONS)} (any letter case): {path.name}")
    meta: dict = {"source": path.name}
    size = path.stat().st_size if path.is_file() else -1
    if size < 0:
        raise ReconUnreadable(f"{path} is not a file")
    if size == 0:
        v, f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        meta["empty_reason"] = f"{path.name} is an empty file (0 bytes)"
    else:
        try:
            loaded = trimesh.load(path, file_type=ext[1:], force="mesh", process=False)
        except Exception as exc:  # trimesh raises many exception types for bad files
            raise ReconUnreadable(f"cannot read {path.name}: {type(exc).__name__}: {exc}") from exc
        if not isinstance(loaded, trimesh.Trimesh):
            raise ReconUnreadable(f"{path.name} holds no triangle mesh ({type(loaded).__name__})")
        v, f = np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
        if len(f) == 0:
            if len(v) == 0:
                v = _point_cloud(path, ext)
            if len(v) == 0:
                raise ReconUnreadable(f"cannot read {path.name}: no vertices or faces in its {size} bytes")
            meta["empty_reason"] = f"{path.name} holds {len(v)} points and no faces (a point cloud)"
    meta["raw_vertices"], meta["raw_faces"] = int(len(v)), int(len(f))
    meta["raw_counts"] = (meta["raw_vertices"], meta["raw_faces"])  # the form jaxeval.prepare reads
    if units == "auto":
        units, units_source = pick_units(_extent(v, f)) or "m", "auto"
    v = v * UNIT_SCALE[units]
    if weld:
        v, f, meta["weld"] = weld_geometry(v, f)
    meta.update(units=units, units_source=units_source)
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    mesh.metadata.update(meta)
    return mesh


def _extent(v: np.ndarray, f: np.ndarray) -> float:
    """Largest bounding-box side of the referenced finite vertices (file units); nan if none."""
    if len(f) and f.min() >= 0 and f.max() < len(v):
        v = v[np.unique(f)]
    v = v[np.all(np.isfinite(v), axis=1)] if len(v) else v
    return float(np.max(np.ptp(v, axis=0))) if len(v) else float("nan")


def _point_cloud(path: Path, ext: str) -> np.ndarray:
    """The points [n, 3] of a file trimesh reads as a point cloud (none when it is not one)."""
    try:
        loaded = trimesh.load(path, file_type=ext[1:], process=False)
    except Exception:
        return np.zeros((0, 3))
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, np.float64)
    return np.zeros((0, 3))


def find_mesh(folder: Path, stem: str) -> Path | None:
    """``folder/stem.<ext>`` for the first extension of ``MESH_EXTENSIONS`` present (any letter case)."""
    got = {_suffix(p): p for p in _with_stem(folder, stem)}
    return next((got[e] for e in MESH_EXTENSIONS if e in got), None)


# files that sit beside meshes without being meant as one (materials, textures, metadata)
_SIDECAR_EXTENSIONS = (".json", ".yaml", ".yml", ".txt", ".md", ".mtl", ".png", ".jpg", ".jpeg")


def unsupported_files(folder: Path, stem: str) -> list[Path]:
    """Files ``folder/stem.<ext>`` whose extension is not a supported mesh format (for messages;
    materials, textures and metadata files are not counted)."""
    return [p for p in _with_stem(folder, stem)
            if _suffix(p) not in MESH_EXTENSIONS and _suffix(p) not in _SIDECAR_EXTENSIONS]


def _with_stem(folder: Path, stem: str) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        return []
    name = Path(stem).name
    base = folder / Path(stem).parent
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_file() and p.stem == name and p.suffix)
