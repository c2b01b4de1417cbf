"""YCB-Video in its original layout (``NNNNNN-{color,depth,label}.png`` + ``NNNNNN-meta.mat``).

Frames may sit flat in ``root`` (scene_id ``"000001"``) or nested one level as ``root/<video>/``
(scene_id ``"<video>/<frame>"``, e.g. ``"0048/000001"``, the form of YCB-Video's ``image_sets`` lists);
a ``root`` holding only a ``data/`` folder is descended into. ``-meta.mat`` holds ``poses [3, 4, N]``
(object-to-camera, metres), ``intrinsic_matrix [3, 3]``, ``factor_depth`` and ``cls_indexes [N]``
(1-based indices into ``YCBV_CLASSES``).

Model layouts (``model_layout``):
- ``"ycbv"``: YCB-Video's ``models/<name>/textured.obj`` (or ``textured_simple.obj``), already in the
  YCB-Video object frame, metres; ``models_root`` may be the ``models`` folder or its parent;
- ``"google16k"``: ``<name>/nontextured.ply`` in the raw YCB google_16k frame; the 4x4
  ``T_google16k_to_ycbvideo`` of ``transforms_json`` (default ``models_root/google16k_to_ycbvideo.json``,
  ``{name: {"T_google16k_to_ycbvideo": [[...] x4]}}``) maps it into the frame the poses refer to;
- ``"auto"``: ``"google16k"`` when a transforms file is given or found, else ``"ycbv"``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import scipy.io
import trimesh
from PIL import Image

from jaxeval.datasets.base import DatasetError, ObjectRecord, ReconUnreadable, Scene, load_mesh
from jaxeval.geometry.plane import table_up
from jaxeval.validate import check_intrinsics, check_pose, check_up

YCBV_CLASSES: tuple[str, ...] = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
    "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
    "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
)  # class index c (1..21) in labels / cls_indexes is YCBV_CLASSES[c - 1]

TRANSFORMS_NAME = "google16k_to_ycbvideo.json"
_YCBV_MESH_NAMES = ("textured.obj", "textured_simple.obj")


def read_png(path: Path) -> np.ndarray:
    """A PNG as a numpy array with its stored dtype (uint16 depth stays uint16)."""
    try:
        with Image.open(path) as im:
            return np.array(im)
    except Exception as exc:
        raise DatasetError(f"cannot read image {path}: {type(exc).__name__}: {exc}") from exc


def silhouette_pixel_count(mesh: trimesh.Trimesh, pose_cam: np.ndarray, K: np.ndarray) -> int | None:
    """Pixels (centres at integer coordinates) covered by the projection of ``mesh`` at
    ``pose_cam [4, 4]`` under ``K [3, 3]``, counted on an unbounded image plane (truncation by the
    image border is not removed, as in BOP's ``px_count_all``). None if part of the mesh is behind the
    camera."""
    v = np.asarray(mesh.vertices, np.float64) @ pose_cam[:3, :3].T + pose_cam[:3, 3]
    if len(v) == 0 or np.any(v[:, 2] <= 1e-6):
        return None
    uv = v[:, :2] / v[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    lo = np.floor(uv.min(0)).astype(np.int64) - 1
    hi = np.ceil(uv.max(0)).astype(np.int64) + 1
    size = hi - lo + 1
    if np.prod(size) > 16e6:  # absurd projection (object nearly at the camera)
        return None
    canvas = np.zeros((size[1], size[0]), bool)
    tri = uv[np.asarray(mesh.faces)] - lo  # [F, 3, 2] canvas coordinates
    _rasterize_union(tri, canvas)
    return int(canvas.sum())


def _rasterize_union(tri: np.ndarray, canvas: np.ndarray, max_side: int = 32) -> None:
    """Set ``canvas [H, W]`` True at every pixel centre inside (or on) any triangle of ``tri [F, 3, 2]``
    (canvas pixel (x, y) has its centre at (x, y)). Edge-function test, vectorised over triangles
    bucketed by bounding-box size; triangles larger than ``max_side`` px go one by one in row bands."""
    area = _edge(tri[:, 0], tri[:, 1], tri[:, 2, 0], tri[:, 2, 1])
    x0 = np.ceil(tri[..., 0].min(1)).astype(np.int64)
    y0 = np.ceil(tri[..., 1].min(1)).astype(np.int64)
    w = np.floor(tri[..., 0].max(1)).astype(np.int64) - x0 + 1
    h = np.floor(tri[..., 1].max(1)).astype(np.int64) - y0 + 1
    keep = (np.abs(area) > 1e-12) & (w > 0) & (h > 0)
    side = np.maximum(w, h)
    for f in np.flatnonzero(keep & (side > max_side)):
        band = max(1, 1_000_000 // int(w[f]))
        for r in range(0, int(h[f]), band):
            gy, gx = np.mgrid[r:min(r + band, int(h[f])), 0:int(w[f])]
            _fill(canvas, tri[f:f + 1], np.sign(area[f:f + 1]), x0[f:f + 1], y0[f:f + 1], gx[None], gy[None])
    small = keep & (side <= max_side)
    bucket = np.ceil(np.log2(np.maximum(side, 1))).astype(np.int64)
    for k in np.unique(bucket[small]):
        s = 1 << int(k)  # a square grid of side s covers every triangle of this bucket
        gy, gx = np.mgrid[0:s, 0:s]
        idx = np.flatnonzero(small & (bucket == k))
        for chunk in np.array_split(idx, max(1, len(idx) * s * s // 1_000_000)):
            inside = (gx[None] < w[chunk, None, None]) & (gy[None] < h[chunk, None, None])
            _fill(canvas, tri[chunk], np.sign(area[chunk]), x0[chunk], y0[chunk], gx[None], gy[None], inside)


def _edge(p: np.ndarray, q: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Edge function of ``(x, y)`` against the directed edge p -> q (p, q [..., 2]); > 0 on the left."""
    return (q[..., 0] - p[..., 0]) * (y - p[..., 1]) - (q[..., 1] - p[..., 1]) * (x - p[..., 0])


def _fill(canvas: np.ndarray, tri: np.ndarray, sgn: np.ndarray, x0: np.ndarray, y0: np.ndarray,
          gx: np.ndarray, gy: np.ndarray, inside: np.ndarray | None = None) -> None:
    """Mark pixels ``(x0 + gx, y0 + gy)`` ([n, a, b] grids) that lie in triangles ``tri [n, 3, 2]``."""
    px = x0[:, None, None] + gx
    py = y0[:, None, None] + gy
    ok = np.ones(px.shape, bool) if inside is None else inside
    t = tri[:, :, None, None, :]  # [n, 3, 1, 1, 2]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        ok &= _edge(t[:, i], t[:, j], px, py) * sgn[:, None, None] >= -1e-9
    canvas[py[ok], px[ok]] = True


class YCBVideo:
    """YCB-Video frames as ``Scene``s; ground-truth meshes in the YCB-Video object frame (metres).

    ``frames``: optional scene ids to restrict to (``"000001"`` flat, ``"0048/000001"`` nested), or a
    path to a text file with one id per line. ``visib_fract=False`` skips the silhouette projection."""

    def __init__(
        self,
        root: str | Path,
        models_root: str | Path,
        frames: Iterable[str] | str | Path | None = None,
        model_layout: str = "auto",
        transforms_json: str | Path | None = None,
        name: str = "ycbv",
        visib_fract: bool = True,
    ) -> None:
        self.name = name
        self.root = Path(root)
        self.models_root = Path(models_root)
        self.compute_visib = visib_fract
        if not self.root.is_dir():
            raise DatasetError(f"YCB-Video root {self.root} is not a directory")
        if not self.models_root.is_dir():
            raise DatasetError(f"YCB-Video models_root {self.models_root} is not a directory")
        self._frames = self._discover()
        if frames is not None:
            if isinstance(frames, (str, Path)):
                p = Path(frames)
                if not p.is_file():
                    raise DatasetError(f"frames list {p} does not exist (pass a list of scene ids or a file)")
                frames = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
            wanted = [str(f).strip("/") for f in frames]
            missing = [f for f in wanted if f not in self._frames]
            if missing:
                raise DatasetError(f"{len(missing)} requested frames not under {self.root}, e.g. {missing[:3]}")
            self._frames = {f: self._frames[f] for f in wanted}
        self.model_layout, self._transforms = self._resolve_layout(model_layout, transforms_json)
        self._mesh_cache: dict[str, trimesh.Trimesh] = {}

    # -- discovery -------------------------------------------------------------------------------
    def _discover(self) -> dict[str, Path]:
        """scene_id -> frame prefix path (``.../000001``, to which ``-meta.mat`` etc. are appended)."""
        base = self.root
        if not any(base.glob("*-meta.mat")) and not any(base.glob("*/*-meta.mat")) and (base / "data").is_dir():
            base = base / "data"
        found: dict[str, Path] = {}
        for meta in sorted(base.glob("*-meta.mat")):
            found[meta.name[: -len("-meta.mat")]] = meta.with_name(meta.name[: -len("-meta.mat")])
        for meta in sorted(base.glob("*/*-meta.mat")):
            frame = meta.name[: -len("-meta.mat")]
            found[f"{meta.parent.name}/{frame}"] = meta.with_name(frame)
        if not found:
            raise DatasetError(f"no YCB-Video frames (*-meta.mat) in {self.root} or its video subfolders")
        return found

    def _ycbv_models_dir(self) -> Path:
        sub = self.models_root / "models"
        return sub if sub.is_dir() and not (self.models_root / YCBV_CLASSES[0]).is_dir() else self.models_root

    def _resolve_layout(self, layout: str, transforms_json: str | Path | None) -> tuple[str, dict]:
        default_tf = self.models_root / TRANSFORMS_NAME
        if layout == "auto":
            layout = "google16k" if transforms_json is not None or default_tf.is_file() else "ycbv"
        if layout == "ycbv":
            d = self._ycbv_models_dir()
            if not any((d / n / f).is_file() for n in YCBV_CLASSES for f in _YCBV_MESH_NAMES):
                raise DatasetError(
                    f"no YCB-Video meshes (<name>/textured.obj) under {d}; for google_16k meshes pass "
                    f"model_layout='google16k' and transforms_json")
            return layout, {}
        if layout == "google16k":
            tf_path = Path(transforms_json) if transforms_json is not None else default_tf
            if not tf_path.is_file():
                raise DatasetError(f"google16k layout needs the transforms file {tf_path} "
                                   "(google16k -> YCB-Video)")
            try:
                raw = json.loads(tf_path.read_text())
                tfs = {k: np.asarray(v["T_google16k_to_ycbvideo"], np.float64) for k, v in raw.items()}
            except (ValueError, KeyError, TypeError) as exc:
                raise DatasetError(f"malformed transforms file {tf_path}: {exc}") from exc
            bad = [k for k, T in tfs.items() if T.shape != (4, 4)]
            if bad:
                raise DatasetError(f"transforms in {tf_path} are not 4x4 for {bad}")
            return layout, tfs
        raise DatasetError(f"unknown model_layout {layout!r}; expected 'auto', 'ycbv' or 'google16k'")

    @property
    def scene_ids(self) -> list[str]:
        return list(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    # -- meshes ----------------------------------------------------------------------------------
    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """Ground-truth mesh of a YCB-Video class name, metres, YCB-Video object frame (cached)."""
        if object_id in self._mesh_cache:
            return self._mesh_cache[object_id]
        if object_id not in YCBV_CLASSES:
            raise DatasetError(f"{object_id!r} is not a YCB-Video class name")
        if self.model_layout == "ycbv":
            d = self._ycbv_models_dir() / object_id
            path = next((d / f for f in _YCBV_MESH_NAMES if (d / f).is_file()), None)
            if path is None:
                raise DatasetError(f"no textured.obj / textured_simple.obj in {d}")
            mesh = self._load(path)
        else:
            path = self.models_root / object_id / "nontextured.ply"
            if not path.is_file():
                raise DatasetError(f"missing google16k mesh {path}")
            if object_id not in self._transforms:
                raise DatasetError(f"no T_google16k_to_ycbvideo for {object_id} in the transforms file")
            mesh = self._load(path)
            T = self._transforms[object_id]
            mesh.vertices = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
        self._mesh_cache[object_id] = mesh
        return mesh

    @staticmethod
    def _load(path: Path) -> trimesh.Trimesh:
        try:
            return load_mesh(path, "m")
        except ReconUnreadable as exc:
            raise DatasetError(f"ground-truth mesh {path}: {exc}") from exc

    # -- frames ----------------------------------------------------------------------------------
    def load_scene(self, scene_id: str) -> Scene:
        """One frame as a ``Scene`` (depth [H, W] float32 metres, labels [H, W] int32 instances)."""
        if scene_id not in self._frames:
            raise DatasetError(f"unknown YCB-Video frame {scene_id!r}")
        prefix = self._frames[scene_id]
        paths = {k: prefix.with_name(f"{prefix.name}-{k}.{ext}") for k, ext in
                 (("meta", "mat"), ("depth", "png"), ("label", "png"), ("color", "png"))}
        for k in ("meta", "depth", "label"):
            if not paths[k].is_file():
                raise DatasetError(f"frame {scene_id}: missing {paths[k]}")
        try:
            meta = scipy.io.loadmat(paths["meta"])
            poses = np.asarray(meta["poses"], np.float64)
            K = np.asarray(meta["intrinsic_matrix"], np.float64).reshape(3, 3)
            factor = float(np.asarray(meta["factor_depth"]).ravel()[0])
            cls = np.asarray(meta["cls_indexes"]).astype(np.int64).ravel()
        except (KeyError, ValueError, OSError, IndexError) as exc:
            raise DatasetError(f"frame {scene_id}: unreadable meta {paths['meta']}: {exc}") from exc
        if poses.ndim == 2:  # scipy squeezes a single object's [3, 4, 1] to [3, 4]
            poses = poses[:, :, None]
        if poses.shape[:2] != (3, 4) or poses.shape[2] != len(cls):
            raise DatasetError(f"frame {scene_id}: poses {poses.shape} do not match {len(cls)} cls_indexes")
        if np.any(cls < 1) or np.any(cls > len(YCBV_CLASSES)):
            raise DatasetError(f"frame {scene_id}: cls_indexes {cls.tolist()} outside 1..{len(YCBV_CLASSES)}")

        if not (np.isfinite(factor) and factor > 0):
            raise DatasetError(f"frame {scene_id}: factor_depth {factor!r} must be a positive number")
        depth = read_png(paths["depth"]).astype(np.float32) / np.float32(factor)
        h, w = depth.shape
        K = check_intrinsics(K, (w, h), f"frame {scene_id} intrinsic_matrix")
        raw_label = read_png(paths["label"])
        if raw_label.shape != depth.shape:
            raise DatasetError(f"frame {scene_id}: label {raw_label.shape} and depth {depth.shape} differ")
        labels = np.zeros(raw_label.shape, np.int32)
        objects = []
        for i, c in enumerate(cls):
            m = raw_label == c
            labels[m] = i + 1
            pose = np.eye(4)
            pose[:3] = poses[:, :, i]
            pose = check_pose(pose, f"frame {scene_id} object {YCBV_CLASSES[c - 1]} (poses[:, :, {i}])")
            obj = ObjectRecord(YCBV_CLASSES[c - 1], pose,
                               meta={"cls_index": int(c), "px_count_visib": int(m.sum())})
            if self.compute_visib:
                n_all = silhouette_pixel_count(self.gt_mesh(obj.object_id), pose, K)
                obj.meta["px_count_all"] = n_all
                obj.visib_fract = None if not n_all else min(1.0, obj.meta["px_count_visib"] / n_all)
            objects.append(obj)
        up_cam, table_plane = table_up(depth, labels, K)  # YCB-Video has no gravity: RANSAC table plane
        if up_cam is not None:
            up_cam = check_up(up_cam, f"frame {scene_id} table-plane up")
        return Scene(
            dataset=self.name, scene_id=scene_id, objects=objects, K=K, image_size=(w, h),
            depth=depth, labels=labels, up_cam=up_cam, world_from_cam=None,
            meta={"factor_depth": factor, "table_plane": table_plane,
                  **{f"{k}_path": str(p) for k, p in paths.items() if p.is_file()}},
        )

    def scenes(self) -> Iterator[Scene]:
        for sid in self._frames:
            yield self.load_scene(sid)
