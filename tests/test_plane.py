"""RANSAC table plane (jaxeval.geometry.plane) vs float64 numpy references: a synthetic depth image with
a known plane and clutter, and the two real YCB-Video frames (where the objects' lowest points must
sit on the fitted table and the stacked SPAM can must be detected)."""
from __future__ import annotations

import numpy as np
import pytest

from jaxeval.geometry.plane import PlaneConfig, fit_table_plane, table_up

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def synthetic(n_true, offset, h=480, w=640, seed=0):
    """Depth of the plane n . x = offset seen by camera K, with a box-shaped object (labelled 1), a
    background wall beyond 2.5 m and 2 mm depth noise."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    t = offset / (rays @ n_true)  # depth along z for the plane
    depth = np.where((t > 0) & (t < 2.5), t, 2.5)  # wall at 2.5 m where the plane is far or behind
    depth = depth + rng.normal(0, 0.002, depth.shape)
    labels = np.zeros((h, w), np.int32)
    labels[200:320, 250:400] = 1
    depth[200:320, 250:400] -= 0.1  # the object in front of the table
    depth[::17, ::13] = 0  # missing readings
    return depth.astype(np.float32), labels


def lstsq_plane(pts):
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[-1]
    return n, n @ c


def test_synthetic_plane_recovered():
    n_true = np.array([0.05, -0.8, -0.6])
    n_true /= np.linalg.norm(n_true)
    offset = -0.5  # camera 0.5 m above the table, looking down
    depth, labels = synthetic(n_true, offset)
    r = fit_table_plane(depth, labels, K)
    assert r["status"] == "ok"
    assert np.degrees(np.arccos(np.clip(r["up_cam"] @ n_true, -1, 1))) < 0.3
    assert abs(r["offset"] - offset) < 0.003
    assert r["rms_m"] < 0.004
    # float64 reference: total least squares on the exact table pixels of the same image
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    z = depth.astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    keep = ((labels.reshape(-1) == 0) & (z.reshape(-1) > 0) & (z.reshape(-1) < 2.4))
    n_ref, _ = lstsq_plane(pts[keep])
    assert np.degrees(np.arccos(abs(n_ref @ r["up_cam"]))) < 0.2
    # deterministic for a seed, stable across seeds
    assert np.array_equal(fit_table_plane(depth, labels, K)["up_cam"], r["up_cam"])
    r2 = fit_table_plane(depth, labels, K, seed=3)
    assert np.degrees(np.arccos(np.clip(r2["up_cam"] @ r["up_cam"], -1, 1))) < 0.2


def test_bad_input_reports_status():
    assert fit_table_plane(np.zeros((48, 64), np.float32), None, K)["status"] == "too_few_points"
    assert fit_table_plane(np.zeros(5), None, K)["status"] == "bad_depth"
    up, meta = table_up(None, None, K)
    assert up is None and meta["status"] == "no_depth"
    d = np.full((48, 64), np.nan, np.float32)
    assert fit_table_plane(d, None, K, cfg=PlaneConfig(min_inliers=10))["status"] == "too_few_points"


def test_real_ycbv_frames(shared_data):
    """YCB-Video frames: the fitted up points away from the table towards the camera, the ground
    truth objects' lowest points lie within 1.5 cm of the plane (pose and depth noise), and the SPAM
    can stacked on the sugar box in frame 000002 is found 3 cm above it."""
    from jaxeval.datasets.ycbv import YCBVideo
    from jaxeval.metrics.stability import rests_on_table

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", model_layout="google16k",
                  visib_fract=False)
    seen = {}
    for sc in ds.scenes():
        assert sc.up_cam is not None and sc.meta["table_plane"]["status"] == "ok"
        up, off = sc.up_cam, sc.meta["table_plane"]["offset"]
        assert abs(np.linalg.norm(up) - 1) < 1e-6 and off < 0
        assert up[1] < -0.5  # image "up" (-y) is world up for a camera looking down at a table
        # float64 reference: least squares on background pixels within 1 cm of the fitted plane
        z = sc.depth.astype(np.float64)
        v, u = np.mgrid[0:z.shape[0], 0:z.shape[1]]
        pts = np.stack([(u - sc.K[0, 2]) / sc.K[0, 0] * z, (v - sc.K[1, 2]) / sc.K[1, 1] * z, z], -1).reshape(-1, 3)
        bg = (sc.labels.reshape(-1) == 0) & (z.reshape(-1) > 0)
        near = bg & (np.abs(pts @ up - off) < 0.01)
        n_ref, _ = lstsq_plane(pts[near])
        assert np.degrees(np.arccos(abs(n_ref @ up))) < 1.0
        for i, o in enumerate(sc.objects):
            m = ds.gt_mesh(o.object_id)
            r = rests_on_table(np.asarray(m.vertices), o.pose_cam, up, off, com_obj=m.center_mass)
            seen[(sc.scene_id, o.object_id)] = r
    spam = seen[("000002", "010_potted_meat_can")]
    assert spam["reason"] == "above_table" and 0.02 < spam["gap_m"] < 0.05
    others = [r for k, r in seen.items() if k[1] != "010_potted_meat_can"]
    assert len(others) == 6 and all(r["on_table"] for r in others)
    assert all(abs(r["gap_m"]) < 0.015 for r in others)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_plane_at_other_viewing_angles(tilt_deg):
    """Grazing (25 degrees) and steep views of the table are recovered too."""
    a = np.radians(tilt_deg)
    n_true = np.array([0.0, -np.cos(a), -np.sin(a)]) if tilt_deg else np.array([0.0, -0.6, -0.8])
    n_true /= np.linalg.norm(n_true)
    depth, labels = synthetic(n_true, -0.6, seed=1)
    r = fit_table_plane(depth, labels, K)
    assert r["status"] == "ok"
    assert np.degrees(np.arccos(np.clip(r["up_cam"] @ n_true, -1, 1))) < 0.3
