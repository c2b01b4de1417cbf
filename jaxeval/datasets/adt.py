"""Aria Digital Twin (ADT) frames as ``Scene`` records, through ``projectaria-tools``.

What is read (ADT v2 sequence layout, one folder per sequence)::

    <sequence>/instances.json        uid -> {instance_name, prototype_name, instance_type, motion_type, ...}
    <sequence>/scene_objects.csv     object_uid, timestamp[ns], t_wo_x[m], t_wo_y[m], t_wo_z[m],
                                     q_wo_w, q_wo_x, q_wo_y, q_wo_z   (object-to-scene poses)
    <sequence>/aria_trajectory.csv   MPS closed-loop trajectory: tracking_timestamp_us,
                                     tx/ty/tz_world_device, qx/qy/qz/qw_world_device,
                                     gravity_x/y/z_world (device-to-scene poses, gravity)
    <models_root>/<prototype_name>.<glb|ply|obj>   object meshes in metres (ADT's object library)

Camera, depth and instance segmentation come from ADT's VRS files (``video.vrs``, ``depth_images.vrs``,
``segmentations.vrs``) through ``AriaDigitalTwinDataProvider`` (``source: provider``). projectaria-tools
has no VRS writer, so that path could not be exercised here (no ADT data can be downloaded either):
it is UNTESTED. The tested path (``source: files``) reads the same data exported beside the sequence:

    <sequence>/calibration.json      the device calibration JSON of projectaria-tools
                                     (``calibration.device_calibration_to_json_string``), holding the
                                     ``camera`` (default ``camera-rgb``, FISHEYE624) calibration
    <sequence>/depth/<t_ns>.png      uint16 depth in millimetres in the fisheye image (0 = none)
    <sequence>/segmentation/<t_ns>.npy   uint64 instance ids (ADT uids, 0 = none) in the fisheye image

(``export_frames`` writes exactly these from a real sequence through the provider; the test fixture
writes them from a synthetic scene, see tests/test_adt.py). ``source: auto`` uses the provider when the
VRS files are present, else the exported files.

The fisheye camera is UNDISTORTED to a pinhole with the tools' own utilities
(``calibration.get_linear_camera_calibration`` at ``pinhole_size`` and ``pinhole_focal``, same
camera frame; depth through ``distort_depth_by_calibration`` (bilinear), segmentation through
``distort_label_by_calibration`` (nearest)), so every downstream metric (renderer, visibility, D4)
sees a plain ``K``. Depth values are z-depth along the optical axis (``depth_kind: z``; ``ray``
converts distances along the pixel ray first); z-depth does not change under the change of
projection model. The camera frame is Aria's (x right, y down, z forward: OpenCV's).

Poses: ``pose_cam = inv(T_scene_device(t) @ T_device_camera) @ T_scene_object(t)`` (object rows and
trajectory at the nearest timestamps); ``up_cam`` from the trajectory's gravity (ADT gives gravity,
PROTOCOL.md 0); ``world_from_cam`` = the scene frame. Objects of a frame: instances of type object whose
undistorted mask has at least ``min_pixels`` pixels; ``labels`` i + 1 = ``objects[i]``; the
object id is the instance name (``object_id: name``) or the uid (``uid``).
"""
from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import trimesh

from .base import DatasetError, ObjectRecord, ReconUnreadable, Scene, load_mesh
from .ycbv import read_png

MESH_EXTS = (".glb", ".ply", ".obj", ".gltf", ".stl", ".off")


def quat_wxyz_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation [3, 3] of a (normalised) quaternion given w first."""
    q = np.array([w, x, y, z], np.float64)
    n = np.linalg.norm(q)
    if not n > 0 or not np.isfinite(n):
        raise DatasetError(f"invalid quaternion {q.tolist()}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t, np.float64)
    return T


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"ADT: missing {path}")
    with open(path, newline="") as fh:
        return [{k.strip(): v.strip() for k, v in row.items() if k is not None} for row in csv.DictReader(fh)]


def read_object_poses(path: Path) -> dict[int, list[tuple[int, np.ndarray]]]:
    """scene_objects.csv -> uid -> [(timestamp_ns, T_scene_object [4, 4])], time-sorted."""
    out: dict[int, list] = {}
    for i, r in enumerate(_read_csv(path)):
        try:
            uid, ts = int(r["object_uid"]), int(float(r["timestamp[ns]"]))
            t = [float(r["t_wo_x[m]"]), float(r["t_wo_y[m]"]), float(r["t_wo_z[m]"])]
            R = quat_wxyz_to_matrix(float(r["q_wo_w"]), float(r["q_wo_x"]), float(r["q_wo_y"]), float(r["q_wo_z"]))
        except (KeyError, ValueError) as exc:
            raise DatasetError(f"ADT: {path.name} row {i + 2}: {exc}") from exc
        out.setdefault(uid, []).append((ts, _pose(R, t)))
    for v in out.values():
        v.sort(key=lambda e: e[0])
    return out


def read_trajectory(path: Path) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray | None]]:
    """aria_trajectory.csv -> (timestamps_ns [n], T_scene_device [n] of [4, 4], gravity_scene [n] or None)."""
    ts, poses, grav = [], [], []
    for i, r in enumerate(_read_csv(path)):
        try:
            ts.append(int(float(r["tracking_timestamp_us"])) * 1000)
            R = quat_wxyz_to_matrix(float(r["qw_world_device"]), float(r["qx_world_device"]),
                                    float(r["qy_world_device"]), float(r["qz_world_device"]))
            poses.append(_pose(R, [float(r["tx_world_device"]), float(r["ty_world_device"]), float(r["tz_world_device"])]))
        except (KeyError, ValueError) as exc:
            raise DatasetError(f"ADT: {path.name} row {i + 2}: {exc}") from exc
        g = [r.get(f"gravity_{a}_world") for a in "xyz"]
        grav.append(np.array([float(x) for x in g]) if all(x not in (None, "") for x in g) else None)
    if not ts:
        raise DatasetError(f"ADT: {path} has no poses")
    return np.asarray(ts, np.int64), poses, grav


def _nearest(times: np.ndarray, t: int) -> int:
    return int(np.argmin(np.abs(times - t)))


class ADTDataset:
    """ADT frames of one sequence as ``Scene``s (module docstring); ground-truth meshes by object id."""

    def __init__(self, sequence: str | Path, models_root: str | Path, timestamps: list[int] | None = None,
                 camera: str = "camera-rgb", source: str = "auto", pinhole_size: tuple[int, int] | list[int] = (512, 512),
                 pinhole_focal: float | None = None, depth_kind: str = "z", min_pixels: int = 50,
                 object_id: str = "name", max_time_gap_ms: float = 50.0, name: str = "adt") -> None:
        self.name, self.camera = name, camera
        self.seq = Path(sequence)
        self.models_root = Path(models_root)
        if not self.seq.is_dir():
            raise DatasetError(f"ADT sequence {self.seq} is not a directory")
        if not self.models_root.is_dir():
            raise DatasetError(f"ADT models_root {self.models_root} is not a directory")
        if depth_kind not in ("z", "ray") or object_id not in ("name", "uid") or source not in ("auto", "provider", "files"):
            raise DatasetError("ADT: depth_kind must be z|ray, object_id name|uid, source auto|provider|files")
        self.depth_kind, self.min_pixels, self.object_key = depth_kind, int(min_pixels), object_id
        self.pinhole_size = (int(pinhole_size[0]), int(pinhole_size[1]))
        self.max_gap_ns = int(max_time_gap_ms * 1e6)
        vrs = [self.seq / f for f in ("video.vrs", "depth_images.vrs", "segmentations.vrs")]
        self.source = ("provider" if all(p.is_file() for p in vrs) else "files") if source == "auto" else source
        try:
            self.instances = {int(k): v for k, v in json.loads((self.seq / "instances.json").read_text()).items()}
        except (OSError, ValueError) as exc:
            raise DatasetError(f"ADT: cannot read {self.seq / 'instances.json'}: {exc}") from exc
        self.object_poses = read_object_poses(self.seq / "scene_objects.csv")
        self.traj_t, self.traj_T, self.traj_g = read_trajectory(self.seq / "aria_trajectory.csv")
        self._provider = None
        self.fisheye = self._calibration()
        from projectaria_tools.core import calibration

        f = float(pinhole_focal) if pinhole_focal is not None else float(self.fisheye.get_focal_lengths()[0])
        self.pinhole = calibration.get_linear_camera_calibration(self.pinhole_size[0], self.pinhole_size[1], f,
                                                                 camera, self.fisheye.get_transform_device_camera())
        fx, fy = (float(v) for v in self.pinhole.get_focal_lengths())
        cx, cy = (float(v) for v in self.pinhole.get_principal_point())
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        self.T_device_camera = np.asarray(self.fisheye.get_transform_device_camera().to_matrix(), np.float64)
        self.timestamps = list(timestamps) if timestamps is not None else self._all_timestamps()
        if not self.timestamps:
            raise DatasetError(f"ADT: no frames in {self.seq}")
        self._by_id = {self._oid(uid, info): uid for uid, info in self.instances.items()}
        self._mesh_cache: dict[str, trimesh.Trimesh] = {}

    # ---------------------------------------------------------------- sources
    def _provider_obj(self):
        if self._provider is None:
            from projectaria_tools.projects import adt

            paths = adt.AriaDigitalTwinDataPathsProvider(str(self.seq)).get_datapaths()
            if paths is None:
                raise DatasetError(f"ADT: projectaria-tools found no data paths in {self.seq}")
            self._provider = adt.AriaDigitalTwinDataProvider(paths)
        return self._provider

    def _stream(self):
        from projectaria_tools.core.stream_id import StreamId

        return StreamId({"camera-rgb": "214-1", "camera-slam-left": "1201-1", "camera-slam-right": "1201-2"}[self.camera])

    def _calibration(self):
        from projectaria_tools.core import calibration

        if self.source == "provider":  # UNTESTED (no VRS can be written here)
            calib = self._provider_obj().get_aria_camera_calibration(self._stream())
        else:
            path = self.seq / "calibration.json"
            if not path.is_file():
                raise DatasetError(f"ADT: no VRS files and no exported {path} (see jaxeval.datasets.adt)")
            dc = calibration.device_calibration_from_json_string(path.read_text())
            if dc is None:
                raise DatasetError(f"ADT: projectaria-tools cannot parse {path}")
            calib = dc.get_camera_calib(self.camera)
        if calib is None:
            raise DatasetError(f"ADT: no calibration of camera {self.camera!r}")
        return calib

    def _all_timestamps(self) -> list[int]:
        if self.source == "provider":
            return [int(t) for t in self._provider_obj().get_aria_device_capture_timestamps_ns(self._stream())]
        d = self.seq / "depth"
        return sorted(int(p.stem) for p in d.glob("*.png")) if d.is_dir() else []

    def _raw_images(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(depth uint16 mm, segmentation uint64 uids) in the fisheye image."""
        if self.source == "provider":  # UNTESTED
            p = self._provider_obj()
            depth = p.get_depth_image_by_timestamp_ns(t, self._stream()).data().to_numpy_array()
            seg = p.get_segmentation_image_by_timestamp_ns(t, self._stream()).data().to_numpy_array()
            return np.asarray(depth), np.asarray(seg).astype(np.uint64)
        dp, sp = self.seq / "depth" / f"{t}.png", self.seq / "segmentation" / f"{t}.npy"
        for p in (dp, sp):
            if not p.is_file():
                raise DatasetError(f"ADT frame {t}: missing {p}")
        return read_png(dp), np.load(sp).astype(np.uint64)

    # ---------------------------------------------------------------- records
    def _oid(self, uid: int, info: dict) -> str:
        return str(uid) if self.object_key == "uid" else str(info.get("instance_name") or uid)

    @property
    def scene_ids(self) -> list[str]:
        return [f"{self.seq.name}/{t}" for t in self.timestamps]

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """``models_root/<prototype_name>.<ext>`` (or ``<prototype_name>/*.<ext>``) in metres."""
        if object_id in self._mesh_cache:
            return self._mesh_cache[object_id]
        uid = self._by_id.get(object_id)
        if uid is None:
            raise DatasetError(f"ADT: unknown object {object_id!r}")
        proto = str(self.instances[uid].get("prototype_name") or object_id)
        cands = [self.models_root / f"{proto}{e}" for e in MESH_EXTS]
        cands += sorted(p for e in MESH_EXTS for p in (self.models_root / proto).glob(f"*{e}")) \
            if (self.models_root / proto).is_dir() else []
        path = next((p for p in cands if p.is_file()), None)
        if path is None:
            raise DatasetError(f"ADT: no mesh for prototype {proto!r} under {self.models_root}")
        try:
            mesh = load_mesh(path, "m")
        except ReconUnreadable as exc:
            raise DatasetError(f"ADT mesh {path}: {exc}") from exc
        self._mesh_cache[object_id] = mesh
        return mesh

    def undistort(self, depth: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fisheye depth (uint16 mm) and uids -> pinhole depth [H, W] float32 metres and uids [H, W]."""
        from projectaria_tools.core import calibration

        d = calibration.distort_depth_by_calibration(np.ascontiguousarray(depth.astype(np.float32)), self.pinhole,
                                                     self.fisheye)
        d = np.asarray(d, np.float64) / 1000.0
        if self.depth_kind == "ray":  # distance along the ray -> z: divide by the ray's length at z = 1
            h, w = d.shape
            v, u = np.mgrid[0:h, 0:w]
            x = (u - self.K[0, 2]) / self.K[0, 0]
            y = (v - self.K[1, 2]) / self.K[1, 1]
            d = d / np.sqrt(1 + x * x + y * y)
        s = calibration.distort_label_by_calibration(np.ascontiguousarray(seg.astype(np.uint64)), self.pinhole,
                                                     self.fisheye)
        return d.astype(np.float32), np.asarray(s, np.uint64)

    def load_scene(self, t: int) -> Scene:
        sid = f"{self.seq.name}/{t}"
        k = _nearest(self.traj_t, t)
        if abs(int(self.traj_t[k]) - t) > self.max_gap_ns:
            raise DatasetError(f"ADT frame {t}: no trajectory pose within {self.max_gap_ns / 1e6:g} ms")
        T_scene_cam = self.traj_T[k] @ self.T_device_camera
        cam_from_scene = np.linalg.inv(T_scene_cam)
        depth_raw, seg_raw = self._raw_images(t)
        depth, seg = self.undistort(depth_raw, seg_raw)
        uids, counts = np.unique(seg[seg > 0], return_counts=True)
        labels = np.zeros(seg.shape, np.int32)
        objects = []
        for uid, n in zip(uids.tolist(), counts.tolist()):
            info = self.instances.get(int(uid))
            if info is None or str(info.get("instance_type", "object")).lower() != "object" or n < self.min_pixels:
                continue
            rows = self.object_poses.get(int(uid))
            if not rows:
                continue
            times = np.array([r[0] for r in rows], np.int64)
            T_so = rows[_nearest(times, t)][1]
            objects.append(ObjectRecord(self._oid(int(uid), info), cam_from_scene @ T_so,
                                        meta={"adt_uid": int(uid), "prototype_name": info.get("prototype_name"),
                                              "px_count_visib": int(n), "motion_type": info.get("motion_type")}))
            labels[seg == uid] = len(objects)
        up_cam = None
        g = self.traj_g[k]
        if g is not None and np.linalg.norm(g) > 0:
            up_cam = -(cam_from_scene[:3, :3] @ g) / np.linalg.norm(g)
        return Scene(self.name, sid, objects, K=self.K.copy(), image_size=self.pinhole_size, depth=depth,
                     labels=labels, up_cam=up_cam, world_from_cam=T_scene_cam,
                     meta={"adt_timestamp_ns": int(t), "adt_source": self.source, "camera_model": "FISHEYE624->pinhole",
                           "T_device_camera": self.T_device_camera.tolist()})

    def scenes(self) -> Iterator[Scene]:
        for t in self.timestamps:
            yield self.load_scene(int(t))


def export_frames(provider, out: str | Path, timestamps: list[int], camera_stream: str = "214-1",
                  camera_label: str = "camera-rgb") -> None:
    """Write ``calibration.json``, ``depth/<t>.png`` and ``segmentation/<t>.npy`` of ``timestamps``
    from an ``AriaDigitalTwinDataProvider`` (a real sequence with its VRS files) into ``out`` (the
    sequence folder), for ``source: files``. UNTESTED here (needs real VRS files)."""
    from PIL import Image
    from projectaria_tools.core import calibration
    from projectaria_tools.core.stream_id import StreamId

    out = Path(out)
    sid = StreamId(camera_stream)
    dc = calibration.DeviceCalibration(camera_calibs={camera_label: provider.get_aria_camera_calibration(sid)})
    (out / "calibration.json").write_text(calibration.device_calibration_to_json_string(dc))
    (out / "depth").mkdir(exist_ok=True)
    (out / "segmentation").mkdir(exist_ok=True)
    for t in timestamps:
        d = provider.get_depth_image_by_timestamp_ns(int(t), sid).data().to_numpy_array()
        Image.fromarray(np.asarray(d, np.uint16)).save(out / "depth" / f"{t}.png")
        s = provider.get_segmentation_image_by_timestamp_ns(int(t), sid).data().to_numpy_array()
        np.save(out / "segmentation" / f"{t}.npy", np.asarray(s, np.uint64))

