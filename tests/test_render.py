"""The JAX z-buffer renderer against an independent ray caster (trimesh + embree, float64) on the real
YCB-Video frames' ground-truth objects at their annotated poses, and against the frames' own depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxeval.geometry.render import backproject, render_scenes

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FRAMES = DATA / "ycbv_frames"
MODELS = DATA / "ycb_models"


def raycast(meshes, poses, K, image_size):
    """Reference: one ray through every pixel centre (OpenCV convention), nearest hit over all meshes
    -> depth [H, W] (camera z, metres), labels [H, W] (0 = none, i + 1 = meshes[i]), faces [H, W]."""
    w, h = image_size
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    dirs = np.linalg.solve(K, np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)]))
    dirs = dirs.T  # z component 1: depth = ray parameter for unnormalised directions
    best = np.full(uu.size, np.inf)
    labels = np.zeros(uu.size, np.int32)
    faces = np.full(uu.size, -1, np.int32)
    for i, (m, p) in enumerate(zip(meshes, poses)):
        cam = trimesh.Trimesh(m.vertices @ p[:3, :3].T + p[:3, 3], m.faces, process=False)
        loc, ray, tri = cam.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
        z = loc[:, 2]
        closer = z < best[ray]
        best[ray[closer]] = z[closer]
        labels[ray[closer]] = i + 1
        faces[ray[closer]] = tri[closer]
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.reshape(h, w), labels.reshape(h, w), faces.reshape(h, w)


@pytest.fixture(scope="module")
def frames():
    if not (FRAMES.is_dir() and MODELS.is_dir()):
        pytest.skip("shared data not present")
    from jaxeval.datasets.ycbv import YCBVideo

    ds = YCBVideo(FRAMES, MODELS, visib_fract=False)
    out = []
    for sc in ds.scenes():
        meshes = [ds.gt_mesh(o.object_id) for o in sc.objects]
        out.append((sc, meshes, [o.pose_cam for o in sc.objects]))
    return out


@pytest.fixture(scope="module")
def rendered(frames):
    sc0 = frames[0][0]
    return render_scenes([f[1] for f in frames], [f[2] for f in frames], np.stack([f[0].K for f in frames]),
                         sc0.image_size)


def test_render_matches_raycast_on_real_frames(frames, rendered) -> None:
    depth, labels, faces = rendered
    for s, (sc, meshes, poses) in enumerate(frames):
        ref_d, ref_l, ref_f = raycast(meshes, poses, sc.K, sc.image_size)
        fg = (ref_l > 0) | (labels[s] > 0)
        assert fg.sum() > 10_000
        same_id = np.mean(labels[s][fg] == ref_l[fg])
        assert same_id >= 0.995, same_id
        both = (ref_l > 0) & (labels[s] == ref_l)
        err = np.abs(depth[s][both] - ref_d[both])
        assert np.quantile(err, 0.999) < 5e-4 and np.median(err) < 2e-5, (np.median(err), err.max())
        # face ids: where both agree on the object, the winning face is the ray's face or shares its depth
        face_same = np.mean(faces[s][both] == ref_f[both])
        assert face_same > 0.97, face_same


def test_rendered_depth_agrees_with_the_sensor(frames, rendered) -> None:
    """Real YCB-Video depth inside each object's label mask vs the rendered GT depth: sensor noise and
    annotation error are a few millimetres."""
    depth, labels, _ = rendered
    medians = []
    for s, (sc, meshes, poses) in enumerate(frames):
        for i, _ in enumerate(sc.objects):
            sel = (sc.labels == i + 1) & (labels[s] == i + 1) & (sc.depth > 0)
            if sel.sum() < 200:
                continue
            medians.append(float(np.median(np.abs(depth[s][sel] - sc.depth[sel]))))
    assert len(medians) >= 5
    print("median |rendered - sensor| per object (m):", np.round(medians, 4))
    assert np.median(medians) < 0.006, medians
    assert max(medians) < 0.02, medians


def test_large_triangles_are_split_exactly() -> None:
    """A 12-triangle box close to the camera covers hundreds of pixels per triangle; with a table plane."""
    box = trimesh.creation.box((0.3, 0.2, 0.1))
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(0.4, [1, 1, 0])[:3, :3]
    pose[:3, 3] = [0.02, -0.01, 0.6]
    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    plane = np.array([0.0, -0.6, -0.8, 0.9])  # a tilted floor behind the box
    plane[:3] /= np.linalg.norm(plane[:3])
    depth, labels, faces = render_scenes([[box]], [[pose]], K, (320, 240), plane=plane)
    ref_d, ref_l, ref_f = raycast([box], [pose], K, (320, 240))
    assert (ref_l > 0).sum() > 5000
    assert np.mean(labels[0] == ref_l) > 0.998
    both = (ref_l > 0) & (labels[0] == 1)
    assert np.abs(depth[0][both] - ref_d[both]).max() < 5e-4
    assert faces[0][both].max() < 12 and faces[0][both].min() >= 0
    # the table: analytic ray-plane depth where no object is hit
    vv, uu = np.mgrid[0:240, 0:320]
    r = np.linalg.solve(K, np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])).T
    z = -plane[3] / (r @ plane[:3])
    z = np.where(z > 0, z, 0).reshape(240, 320)
    bg = labels[0] == 0
    assert np.abs(depth[0][bg] - z[bg]).max() < 1e-4


def test_object_mask_and_empty_scene() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    pose = np.eye(4)
    pose[2, 3] = 0.5
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 47.5], [0, 0, 1]])
    depth, labels, _ = render_scenes([[box, box]], [[pose, pose]], K, (128, 96), object_mask=[[False, True]])
    assert set(np.unique(labels[0])) == {0, 2}
    np.testing.assert_allclose(depth[0][labels[0] == 2], 0.45, atol=1e-5)
    depth, labels, _ = render_scenes([[box]], [[pose]], K, (128, 96), object_mask=[[False]])
    assert depth.max() == 0 and labels.max() == 0


def test_backproject_inverts_projection(frames, rendered) -> None:
    depth, labels, _ = rendered
    sc = frames[0][0]
    pts, mask = backproject(depth[0], sc.K)
    pts, mask = np.asarray(pts), np.asarray(mask)
    assert mask.sum() == (depth[0] > 0).sum()
    uvw = pts[mask] @ sc.K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    vv, uu = np.nonzero(depth[0] > 0)
    np.testing.assert_allclose(uv, np.stack([uu, vv], 1), atol=2e-3)
    # back-projected object pixels lie on the posed ground-truth surface
    m, p = frames[0][1][0], frames[0][2][0]
    on = labels[0].ravel()[mask] == 1
    cam = trimesh.Trimesh(m.vertices @ p[:3, :3].T + p[:3, 3], m.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(cam, pts[mask][on][::20])
    assert np.quantile(dist, 0.99) < 5e-4
