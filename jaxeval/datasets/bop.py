"""BOP-format datasets (``ycbv`` and friends) and a YCB-Video -> BOP converter.

Layout: ``root/<split>/<scene 6 digits>/{scene_gt.json, scene_camera.json, scene_gt_info.json,
depth/IIIIII.png, mask_visib/IIIIII_GGGGGG.png, rgb/IIIIII.png|jpg}``, models
``models_dir/obj_OOOOOO.ply`` + ``models_info.json`` (default ``models_dir = root/models``).
BOP stores lengths in millimetres: ``cam_t_m2c`` [3] mm, ``cam_R_m2c`` [9] row-major, depth png times
``depth_scale`` = mm, models mm. ``units`` names that length unit; everything is converted to metres.
scene_id = ``"<scene 6 digits>/<im_id 6 digits>"``; object_id = ``"obj_OOOOOO"`` or ``names[obj_id]``.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from jaxeval.datasets.base import UNIT_SCALE, DatasetError, ObjectRecord, ReconUnreadable, Scene, load_mesh
from jaxeval.datasets.ycbv import YCBV_CLASSES, YCBVideo, read_png
from jaxeval.geometry.plane import table_up
from jaxeval.validate import check_intrinsics, check_pose, check_units, check_up


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"missing BOP file {path}")
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        raise DatasetError(f"malformed JSON {path}: {exc}") from exc


def _pose(R: Iterable[float], t: Iterable[float], scale: float, what: str = "pose") -> np.ndarray:
    """4x4 from BOP's row-major ``R [9]`` and ``t [3]`` (dataset units), translation in metres;
    validated (``validate.check_pose``: a ``DatasetError`` naming ``what``)."""
    try:
        R = np.asarray(R, np.float64).reshape(3, 3)
        t = np.asarray(t, np.float64).reshape(3)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what}: expected R [9] and t [3] numbers: {exc}") from exc
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * scale
    return check_pose(T, what)


class BOP:
    """A BOP split as ``Scene``s (one per image), ground-truth meshes in metres.

    ``scenes_filter``: optional scene ids (int or ``"000048"``) and/or image ids (``"000048/000001"``).
    ``names``: optional ``{obj_id (int) or "obj_OOOOOO": object_id}`` renaming, e.g. to YCB names."""

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        name: str = "ycbv",
        models_dir: str | Path | None = None,
        units: str = "mm",
        scenes_filter: Iterable[int | str] | None = None,
        names: Mapping[int | str, str] | None = None,
    ) -> None:
        self.name = name
        self.root = Path(root)
        self.split = split
        self.units = check_units(units, "dataset.units", allow_auto=False)
        self.scale = UNIT_SCALE[units]
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise DatasetError(f"BOP split folder {self.split_dir} does not exist")
        self.models_dir = Path(models_dir) if models_dir is not None else self.root / "models"
        if not self.models_dir.is_dir():
            raise DatasetError(f"BOP models folder {self.models_dir} does not exist")
        self._names: dict[int, str] = {}
        for k, v in (names or {}).items():
            self._names[int(str(k).removeprefix("obj_"))] = v
        info_path = self.models_dir / "models_info.json"
        info = _read_json(info_path) if info_path.is_file() else {}
        self.models_info: dict[str, dict] = {self.object_id(int(k)): v for k, v in info.items()}
        scene_dirs = sorted(p for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not scene_dirs:
            raise DatasetError(f"no scene folders (6-digit names) in {self.split_dir}")
        self._filter: tuple[set[str], set[str]] | None = None  # (whole scenes, single images)
        if scenes_filter is not None:
            whole, images = set(), set()
            for f in scenes_filter:
                a, _, b = str(f).partition("/")
                if not a.isdigit() or not (b == "" or b.isdigit()):
                    raise DatasetError(f"scenes_filter entry {f!r} is not a scene id or '<scene>/<im_id>'")
                if b:
                    images.add(f"{int(a):06d}/{int(b):06d}")
                else:
                    whole.add(f"{int(a):06d}")
            self._filter = (whole, images)
            scene_dirs = [d for d in scene_dirs if d.name in whole or any(i[:6] == d.name for i in images)]
            if not scene_dirs:
                raise DatasetError(f"scenes_filter matches no scene in {self.split_dir}")
        self._scene_dirs = scene_dirs
        self._mesh_cache: dict[str, trimesh.Trimesh] = {}

    def object_id(self, obj_id: int) -> str:
        """The object_id string of BOP ``obj_id``: ``names`` entry or ``"obj_OOOOOO"``."""
        return self._names.get(obj_id, f"obj_{obj_id:06d}")

    def bop_obj_id(self, object_id: str) -> int:
        """Inverse of ``object_id``."""
        inverse = {v: k for k, v in self._names.items()}
        if object_id in inverse:
            return inverse[object_id]
        if object_id.startswith("obj_") and object_id[4:].isdigit():
            return int(object_id[4:])
        raise DatasetError(f"unknown BOP object {object_id!r}")

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """``models_dir/obj_OOOOOO.ply`` converted to metres (cached)."""
        if object_id not in self._mesh_cache:
            path = self.models_dir / f"obj_{self.bop_obj_id(object_id):06d}.ply"
            if not path.is_file():
                raise DatasetError(f"missing BOP model {path}")
            try:
                self._mesh_cache[object_id] = load_mesh(path, self.units, units_source="argument")
            except ReconUnreadable as exc:
                raise DatasetError(f"ground-truth mesh {path}: {exc}") from exc
        return self._mesh_cache[object_id]

    def _keep(self, sid: str) -> bool:
        return self._filter is None or sid[:6] in self._filter[0] or sid in self._filter[1]

    def scenes(self) -> Iterator[Scene]:
        for sdir in self._scene_dirs:
            gt_all = _read_json(sdir / "scene_gt.json")
            cam_all = _read_json(sdir / "scene_camera.json")
            info_path = sdir / "scene_gt_info.json"
            info_all = _read_json(info_path) if info_path.is_file() else {}
            for im_key in sorted(gt_all, key=int):
                sid = f"{sdir.name}/{int(im_key):06d}"
                if self._keep(sid):
                    yield self._scene(sdir, int(im_key), gt_all[im_key], cam_all.get(im_key),
                                      info_all.get(im_key), sid)

    def _scene(self, sdir: Path, im_id: int, gts: list, cam: dict | None, infos: list | None, sid: str) -> Scene:
        if cam is None:
            raise DatasetError(f"{sdir}/scene_camera.json has no entry for image {im_id}")
        where = f"{sdir}/scene_camera.json image {im_id}"
        if "cam_K" not in cam:
            raise DatasetError(f"{where}: missing key 'cam_K'")
        try:
            K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{where}: cam_K must be 9 numbers: {exc}") from exc
        stem = f"{im_id:06d}"
        depth_path = sdir / "depth" / f"{stem}.png"
        depth = None
        if depth_path.is_file():
            depth = (read_png(depth_path).astype(np.float64)
                     * (float(cam.get("depth_scale", 1.0)) * self.scale)).astype(np.float32)
        rgb_candidates = (sdir / d / f"{stem}{e}" for d in ("rgb", "gray") for e in (".png", ".jpg", ".tif"))
        rgb_path = next((p for p in rgb_candidates if p.is_file()), None)
        if depth is not None:
            image_size = (depth.shape[1], depth.shape[0])
        elif rgb_path is not None:
            with Image.open(rgb_path) as im:
                image_size = im.size
        else:
            image_size = None
        K = check_intrinsics(K, image_size, f"{where} cam_K")
        labels = np.zeros((image_size[1], image_size[0]), np.int32) if image_size is not None else None
        objects, missing_masks = [], 0
        for gi, g in enumerate(gts):
            info = infos[gi] if infos is not None and gi < len(infos) else {}
            missing = [k for k in ("obj_id", "cam_R_m2c", "cam_t_m2c") if k not in g]
            if missing:
                raise DatasetError(f"{sdir}/scene_gt.json image {im_id} gt {gi}: missing key(s) {missing}")
            oid = self.object_id(int(g["obj_id"]))
            objects.append(ObjectRecord(
                oid,
                _pose(g["cam_R_m2c"], g["cam_t_m2c"], self.scale,
                      f"BOP scene {sid} object {oid} (scene_gt.json image {im_id} gt {gi})"),
                visib_fract=float(info["visib_fract"]) if "visib_fract" in info else None,
                meta={"obj_id": int(g["obj_id"]), "gt_index": gi,
                      **{k: v for k, v in info.items() if k != "visib_fract"}},
            ))
            mpath = sdir / "mask_visib" / f"{stem}_{gi:06d}.png"
            if not mpath.is_file() or labels is None:
                missing_masks += 1
                continue
            m = read_png(mpath)
            m = m[..., 0] if m.ndim == 3 else m
            if m.shape != labels.shape:
                raise DatasetError(f"{mpath}: mask shape {m.shape} differs from image {labels.shape}")
            labels[m > 0] = gi + 1
        if objects and missing_masks == len(objects):
            labels = None
        elif missing_masks:
            warnings.warn(f"BOP {sid}: {missing_masks} mask_visib files missing; those objects get empty masks")
        world_from_cam = None
        if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
            world_from_cam = np.linalg.inv(_pose(cam["cam_R_w2c"], cam["cam_t_w2c"], self.scale,
                                                 f"{where} cam_R_w2c/cam_t_w2c"))
        meta = {"split": self.split, "im_id": im_id, "depth_scale": cam.get("depth_scale")}
        if depth_path.is_file():
            meta["depth_path"] = str(depth_path)
        if rgb_path is not None:
            meta["color_path"] = str(rgb_path)
        up_cam, meta["table_plane"] = table_up(depth, labels, K)  # BOP has no gravity: RANSAC table plane
        if up_cam is not None:
            up_cam = check_up(up_cam, f"BOP scene {sid} table-plane up")
        return Scene(self.name, sid, objects, K=K, image_size=image_size, depth=depth, labels=labels,
                     up_cam=up_cam, world_from_cam=world_from_cam, meta=meta)


def _model_info(mesh_mm: trimesh.Trimesh) -> dict:
    """BOP ``models_info.json`` entry (mm): diameter = max distance between vertices, bounding box."""
    v = np.asarray(mesh_mm.vertices, np.float64)
    try:
        hv = v[ConvexHull(v).vertices]
    except Exception:  # fewer than 4 points or flat: every vertex is a candidate
        hv = v
    diam = float(pdist(hv).max()) if len(hv) > 1 else 0.0
    lo, hi = v.min(0), v.max(0)
    return {"diameter": diam, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
            "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}


def ycbv_to_bop(
    ycbv: YCBVideo,
    out_root: str | Path,
    models: Mapping[str, trimesh.Trimesh] | None = None,
    split: str = "test",
    depth_scale: float = 0.1,
) -> Path:
    """Write ``ycbv``'s frames as a BOP dataset under ``out_root`` and return it.

    ``models``: ``{YCB class name: mesh in metres, YCB-Video frame}`` written as
    ``models/obj_OOOOOO.ply`` in mm (OOOOOO = YCB-Video class index); None uses ``ycbv.gt_mesh`` for
    every class that appears. Videos become scenes (numeric video names keep their number, a flat
    folder is scene 0); depth is stored as uint16 with ``depth_scale`` mm per unit."""
    out = Path(out_root)
    videos = sorted({sid.rpartition("/")[0] for sid in ycbv.scene_ids})
    numeric = all(v.isdigit() for v in videos)  # "0048" -> scene 48; else (e.g. a flat folder) 0, 1, ...
    video_ids = {v: (int(v) if numeric else i) for i, v in enumerate(videos)}
    scenes: dict[int, dict[str, dict]] = {}
    used: set[str] = set()
    for sc in ycbv.scenes():
        video, _, frame = sc.scene_id.rpartition("/")
        sid, im_id = video_ids[video], int(frame)
        sdir = out / split / f"{sid:06d}"
        (sdir / "depth").mkdir(parents=True, exist_ok=True)
        (sdir / "mask_visib").mkdir(exist_ok=True)
        d = scenes.setdefault(sid, {"gt": {}, "cam": {}, "info": {}})
        raw = np.round(sc.depth.astype(np.float64) * 1000.0 / depth_scale)
        if raw.max() > np.iinfo(np.uint16).max:
            raise DatasetError(f"{sc.scene_id}: depth exceeds uint16 at depth_scale={depth_scale} mm")
        Image.fromarray(raw.astype(np.uint16)).save(sdir / "depth" / f"{im_id:06d}.png")
        d["cam"][str(im_id)] = {"cam_K": sc.K.reshape(-1).tolist(), "depth_scale": depth_scale}
        gts, infos = [], []
        for gi, obj in enumerate(sc.objects):
            used.add(obj.object_id)
            T = obj.pose_cam
            gts.append({"cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (T[:3, 3] * 1000.0).tolist(),
                        "obj_id": YCBV_CLASSES.index(obj.object_id) + 1})
            m = sc.mask(gi)
            Image.fromarray((m * 255).astype(np.uint8)).save(sdir / "mask_visib" / f"{im_id:06d}_{gi:06d}.png")
            ys, xs = np.nonzero(m)
            bbox = [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)] if len(xs) else [-1] * 4
            info = {"bbox_visib": bbox, "px_count_visib": int(m.sum()),
                    "px_count_valid": int((m & (sc.depth > 0)).sum())}
            if obj.visib_fract is not None:  # only when YCBVideo projected the silhouette
                info.update(px_count_all=obj.meta["px_count_all"], visib_fract=obj.visib_fract)
            infos.append(info)
        d["gt"][str(im_id)] = gts
        d["info"][str(im_id)] = infos
    for sid, d in scenes.items():
        sdir = out / split / f"{sid:06d}"
        for key, fname in (("gt", "scene_gt.json"), ("cam", "scene_camera.json"), ("info", "scene_gt_info.json")):
            (sdir / fname).write_text(json.dumps(d[key], indent=1))
    mdir = out / "models"
    mdir.mkdir(parents=True, exist_ok=True)
    meshes = dict(models) if models is not None else {n: ycbv.gt_mesh(n) for n in sorted(used)}
    models_info = {}
    for name_, mesh in meshes.items():
        if name_ not in YCBV_CLASSES:
            raise DatasetError(f"models key {name_!r} is not a YCB-Video class name")
        oid = YCBV_CLASSES.index(name_) + 1
        mm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64) * 1000.0, np.asarray(mesh.faces), process=False)
        mm.export(mdir / f"obj_{oid:06d}.ply")
        models_info[str(oid)] = _model_info(mm)
    (mdir / "models_info.json").write_text(json.dumps(models_info, indent=1))
    return out
