"""ADT loader on a fixture in ADT's own on-disk layout, written from an embedded synthetic scene.

What is exercised: projectaria-tools 2.3.0 (its FISHEYE624 ``CameraCalibration``, its device
calibration JSON writer and reader, ``get_linear_camera_calibration``, ``distort_depth_by_calibration``
and ``distort_label_by_calibration``) and the loader's CSV/JSON path (``source: files``): ADT's
``instances.json``, ``scene_objects.csv``, ``aria_trajectory.csv``, and depth (uint16 mm) and uint64
instance segmentation images in the fisheye camera. The fisheye images are made by rendering the
synthetic scene with the project's pinhole renderer at a finer resolution and distorting them into
the fisheye model with the tools. NOT exercised: the VRS files and ``AriaDigitalTwinDataProvider``
(projectaria-tools cannot write VRS)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

pytest.importorskip("projectaria_tools")

from projectaria_tools.core import calibration, sophus

from jaxeval.datasets.adt import ADTDataset
from jaxeval.datasets.scenes import SyntheticScenes
from jaxeval.geometry.render import render_scenes

T_NS = 1_234_567_000
FE_PARAMS = np.array([610.0, 703.2, 704.1, 0.39, -0.41, 0.08, 1.2, -1.9, 0.8, 3e-4, -2e-4, 4e-4, 1e-4, -3e-4, 2e-4])


def _quat_wxyz(R):
    q = trimesh.transformations.quaternion_from_matrix(np.vstack([np.hstack([R, [[0], [0], [0]]]), [0, 0, 0, 1]]))
    return q  # trimesh: w first


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("adt")
    seq, models = root / "Apartment_release_synthetic_seq", root / "object_library"
    seq.mkdir()
    models.mkdir()
    ds = SyntheticScenes(n_scenes=1, objects_per_scene=(3, 3), seed=4, cache_dir=None)
    sc = next(ds.scenes())
    # device rig: the camera sits on the device with a known rigid offset
    T_dc = trimesh.transformations.rotation_matrix(0.3, [0.2, 1.0, 0.1])
    T_dc[:3, 3] = [0.03, -0.01, 0.005]
    T_wd = sc.world_from_cam @ np.linalg.inv(T_dc)
    fe = calibration.CameraCalibration("camera-rgb", calibration.CameraModelType.FISHEYE624, FE_PARAMS,
                                       sophus.SE3.from_matrix(T_dc), 1408, 1408, 700.0, 1.8, "fixture")
    slam = calibration.CameraCalibration("camera-slam-left", calibration.CameraModelType.FISHEYE624, FE_PARAMS,
                                         sophus.SE3.from_matrix(np.eye(4)), 640, 480, 300.0, 1.8, "fixture")
    dc = calibration.DeviceCalibration(camera_calibs={"camera-rgb": fe, "camera-slam-left": slam},
                                       origin_label="camera-slam-left", device_subtype="DVT-S")
    (seq / "calibration.json").write_text(calibration.device_calibration_to_json_string(dc))
    instances, rows = {}, []
    uids = []
    for k, o in enumerate(sc.objects):
        uid = 4_300_000_000_000 + 17 * k  # ADT uids are large 64-bit ids
        uids.append(uid)
        proto = f"proto_{o.object_id}"
        ds.gt_mesh(o.object_id).export(models / f"{proto}.ply")
        instances[str(uid)] = {"instance_id": uid, "instance_name": f"{o.object_id}_inst", "prototype_name": proto,
                               "category": "synthetic", "motion_type": "static" if k else "dynamic",
                               "instance_type": "object", "rigidity": "rigid"}
        T_wo = sc.world_from_cam @ o.pose_cam
        q = _quat_wxyz(T_wo[:3, :3])
        times = [T_NS - 40_000_000, T_NS, T_NS + 40_000_000] if k == 0 else [-1]
        for t in times:
            t_wo = T_wo[:3, 3] + (0 if t == T_NS or t == -1 else 0.05)  # the dynamic object moves away off-frame
            rows.append([uid, t, *t_wo, *q])
    instances["999"] = {"instance_id": 999, "instance_name": "person", "prototype_name": "none",
                        "instance_type": "human", "motion_type": "dynamic"}
    (seq / "instances.json").write_text(json.dumps(instances))
    with open(seq / "scene_objects.csv", "w") as fh:
        fh.write("object_uid,timestamp[ns],t_wo_x[m],t_wo_y[m],t_wo_z[m],q_wo_w,q_wo_x,q_wo_y,q_wo_z\n")
        fh.writelines(",".join(str(v) for v in r) + "\n" for r in rows)
    qd = _quat_wxyz(T_wd[:3, :3])
    with open(seq / "aria_trajectory.csv", "w") as fh:
        fh.write("graph_uid,tracking_timestamp_us,utc_timestamp_ns,tx_world_device,ty_world_device,tz_world_device,"
                 "qx_world_device,qy_world_device,qz_world_device,qw_world_device,gravity_x_world,gravity_y_world,"
                 "gravity_z_world,quality_score\n")
        for dt in (-1_000_000, 0, 1_000_000):  # the frame's own pose and two far ones (nearest wins)
            t = T_wd if dt == 0 else T_wd @ trimesh.transformations.translation_matrix([0.2, 0, 0])
            fh.write(f"g,{(T_NS + dt) // 1000},0,{t[0, 3]},{t[1, 3]},{t[2, 3]},{qd[1]},{qd[2]},{qd[3]},{qd[0]},"
                     f"0,0,-9.81,1\n")
    # fisheye depth and segmentation: pinhole render at 2x, distorted into FISHEYE624 by the tools
    K_hi = np.array([[700.0, 0, 1199.5], [0, 700.0, 1199.5], [0, 0, 1]])
    lin_hi = calibration.get_linear_camera_calibration(2400, 2400, 700.0, "camera-rgb", sophus.SE3.from_matrix(T_dc))
    depth, labels, _ = render_scenes([[ds.gt_mesh(o.object_id) for o in sc.objects]], [[o.pose_cam for o in sc.objects]],
                                     K_hi, (2400, 2400), plane=sc.meta["table_plane_cam"])
    seg_hi = np.zeros(labels[0].shape, np.uint64)
    for k, uid in enumerate(uids):
        seg_hi[labels[0] == k + 1] = uid
    d_mm = np.round(np.asarray(depth[0], np.float64) * 1000).astype(np.float32)
    fe_depth = np.asarray(calibration.distort_depth_by_calibration(d_mm, fe, lin_hi))
    fe_seg = np.asarray(calibration.distort_label_by_calibration(seg_hi, fe, lin_hi))
    (seq / "depth").mkdir()
    (seq / "segmentation").mkdir()
    from PIL import Image

    Image.fromarray(np.clip(np.round(fe_depth), 0, 65535).astype(np.uint16)).save(seq / "depth" / f"{T_NS}.png")
    np.save(seq / "segmentation" / f"{T_NS}.npy", fe_seg.astype(np.uint64))
    return dict(seq=seq, models=models, sc=sc, ds=ds, uids=uids, fe=fe, fe_seg=fe_seg)


def test_adt_loader_fixture(fixture):
    f = fixture
    adt = ADTDataset(f["seq"], f["models"], pinhole_size=(640, 480), pinhole_focal=420.0, min_pixels=20)
    assert adt.source == "files" and adt.timestamps == [T_NS]
    (scene,) = list(adt.scenes())
    sc = f["sc"]
    assert scene.scene_id == f"{f['seq'].name}/{T_NS}" and scene.image_size == (640, 480)
    assert np.allclose(scene.K, [[420, 0, 319.5], [0, 420, 239.5], [0, 0, 1]])
    by_name = {o.object_id: o for o in scene.objects}
    assert sorted(by_name) == sorted(f"{o.object_id}_inst" for o in sc.objects)  # the human instance is skipped
    for o in sc.objects:
        got = by_name[f"{o.object_id}_inst"]
        assert np.allclose(got.pose_cam, o.pose_cam, atol=1e-6), o.object_id  # nearest row of the dynamic object
        gt = adt.gt_mesh(got.object_id)
        assert np.allclose(gt.vertices, f["ds"].gt_mesh(o.object_id).vertices)
    assert np.allclose(scene.up_cam, sc.up_cam, atol=1e-6)
    assert np.allclose(scene.world_from_cam, sc.world_from_cam, atol=1e-6)
    # depth and masks against the project's renderer run directly at the undistorted pinhole camera
    depth, labels, _ = render_scenes([[f["ds"].gt_mesh(o.object_id) for o in sc.objects]],
                                     [[o.pose_cam for o in sc.objects]], scene.K, (640, 480),
                                     plane=sc.meta["table_plane_cam"])
    depth, labels = depth[0], labels[0]
    for k, o in enumerate(sc.objects):
        i = [x.object_id for x in scene.objects].index(f"{o.object_id}_inst")
        a, b = scene.labels == i + 1, labels == k + 1
        iou = (a & b).sum() / max((a | b).sum(), 1)
        assert iou > 0.85, (o.object_id, iou)
    both = (scene.depth > 0) & (depth > 0)
    assert both.mean() > 0.5
    err = np.abs(scene.depth[both] - depth[both])
    assert np.median(err) < 0.002 and np.mean(err < 0.01) > 0.95
    # the fisheye itself (the tools' FISHEYE624 projection): object centroids land on their own uid in
    # the raw fisheye segmentation (at least 2 of 3: a centroid may be hidden behind a neighbour)
    hits = 0
    for k, o in enumerate(sc.objects):
        m = f["ds"].gt_mesh(o.object_id)
        p_cam = o.pose_cam[:3, :3] @ m.centroid + o.pose_cam[:3, 3]
        u, v = np.round(np.asarray(f["fe"].project(p_cam)).ravel()).astype(int)
        hits += int((f["fe_seg"][v - 2:v + 3, u - 2:u + 3] == f["uids"][k]).any())
    assert hits >= 2


def test_adt_errors(fixture, tmp_path):
    from jaxeval.datasets.base import DatasetError

    with pytest.raises(DatasetError, match="not a directory"):
        ADTDataset(tmp_path / "nope", fixture["models"])
    bad = tmp_path / "seq"
    bad.mkdir()
    for name in ("instances.json", "scene_objects.csv", "aria_trajectory.csv"):
        (bad / name).write_bytes((fixture["seq"] / name).read_bytes())
    with pytest.raises(DatasetError, match="calibration.json"):
        ADTDataset(bad, fixture["models"])
    adt = ADTDataset(fixture["seq"], fixture["models"], timestamps=[T_NS + 5_000_000_000])
    with pytest.raises(DatasetError, match="trajectory"):
        adt.load_scene(T_NS + 5_000_000_000)
