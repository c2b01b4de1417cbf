"""Visibility classes (geometry/visibility.py) against an independent shadow-ray reference (trimesh +
embree, float64) on the real YCB-Video frames' ground-truth objects, and against the frames' own labels."""
from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxeval.geometry import visibility as V
from jaxeval.geometry.render import render_scenes

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
N = 5000


def shadow_ray_classes(meshes, poses, pts_cam, i, K, size, eps=1e-4):
    """Reference classes of object i's points: a ray from the point (moved eps towards the camera)
    back to the camera is blocked by its own mesh (self-occluded) or only by another (occluded)."""
    w, h = size
    cams = [trimesh.Trimesh(m.vertices @ p[:3, :3].T + p[:3, 3], m.faces, process=False) for m, p in zip(meshes, poses)]
    dist = np.linalg.norm(pts_cam, axis=1)
    d = pts_cam / dist[:, None]
    start = pts_cam - d * eps

    def blocked(mesh):
        loc, ray, _ = mesh.ray.intersects_location(start, -d, multiple_hits=False)
        hit = np.zeros(len(d), bool)
        t = np.linalg.norm(loc - start[ray], axis=1)
        hit[ray[t < dist[ray] - eps]] = True
        return hit

    own = blocked(cams[i])
    other = blocked(trimesh.util.concatenate([c for j, c in enumerate(cams) if j != i])) if len(cams) > 1 else own & False
    u = K[0, 0] * pts_cam[:, 0] / pts_cam[:, 2] + K[0, 2]
    v = K[1, 1] * pts_cam[:, 1] / pts_cam[:, 2] + K[1, 2]
    inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    cls = np.where(other, V.OCCLUDED, V.VISIBLE)
    cls = np.where(own, V.SELF_OCCLUDED, cls)
    return np.where(inside, cls, V.OUTSIDE)


@pytest.fixture(scope="module")
def scenes(shared_data):
    from jaxeval.datasets.ycbv import YCBVideo

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", visib_fract=False)
    out = []
    for sc in ds.scenes():
        meshes = [ds.gt_mesh(o.object_id) for o in sc.objects]
        poses = [o.pose_cam for o in sc.objects]
        _, labels, _ = render_scenes([meshes], [poses], sc.K, sc.image_size)
        alone = V.render_alone(meshes, poses, sc.K, sc.image_size)
        objs = []
        for i, (m, p) in enumerate(zip(meshes, poses)):
            s, fi = trimesh.sample.sample_surface(m, N, seed=i)
            objs.append((s @ p[:3, :3].T + p[:3, 3], m.face_normals[fi] @ p[:3, :3].T, m.area))
        out.append((sc, meshes, poses, labels[0], alone, objs))
    return out


def _classes(sc, code, pc, nc, area, depth=None, cfg=V.VisibilityConfig()):
    args = (jnp.asarray(pc, jnp.float32), jnp.asarray(nc, jnp.float32), jnp.ones(len(pc), bool), jnp.asarray(code),
            jnp.asarray(sc.K, jnp.float32), jnp.float32(np.sqrt(area / len(pc))))
    d = None if depth is None else jnp.asarray(depth)
    return np.asarray(V.classify_batch(*[a[None] for a in args], depth=None if d is None else d[None], cfg=cfg))[0]


def test_classes_match_shadow_rays_on_rendered_scenes(scenes) -> None:
    """Renderer labels as the visible masks (a synthetic scene of the real objects at their real poses):
    the rendered-depth rule agrees with the ray reference on >= 99% of all points (>= 98.5% per
    object); the point z-buffer rule (no mesh) on >= 95%."""
    agree_d, agree_s, n_occ = [], [], 0
    for sc, meshes, poses, labels, alone, objs in scenes:
        for i, (pc, nc, area) in enumerate(objs):
            ref = shadow_ray_classes(meshes, poses, pc, i, sc.K, sc.image_size)
            code = V.mask_code_from_labels(labels, i, alone[i] > 0)
            cd = _classes(sc, code, pc, nc, area, alone[i])
            cs = _classes(sc, code, pc, nc, area)
            agree_d.append(cd == ref)
            agree_s.append(cs == ref)
            n_occ += int(np.sum(ref == V.OCCLUDED))
            assert np.mean(cd == ref) >= 0.985, (sc.objects[i].object_id, np.mean(cd == ref))
    assert n_occ > 1000  # the frames do contain occlusion by other objects
    pooled_d, pooled_s = np.mean(np.concatenate(agree_d)), np.mean(np.concatenate(agree_s))
    print(f"agreement with shadow rays: rendered depth {pooled_d:.4f}, point z-buffer {pooled_s:.4f}")
    assert pooled_d >= 0.99, pooled_d
    assert pooled_s >= 0.95, pooled_s


def test_classes_match_shadow_rays_on_embedded_scenes(tmp_path) -> None:
    """The embedded synthetic scenes (their own rendered labels are the visible masks): the classes of
    every object's samples agree with the shadow-ray reference on >= 99% of points."""
    from jaxeval.datasets.scenes import SyntheticScenes

    ds = SyntheticScenes(n_scenes=2, cache_dir=tmp_path)
    agree, n_occ = [], 0
    for sc in ds.scenes():
        meshes = [ds.gt_mesh(o.object_id) for o in sc.objects]
        poses = [o.pose_cam for o in sc.objects]
        alone = V.render_alone(meshes, poses, sc.K, sc.image_size)
        for i, (m, p) in enumerate(zip(meshes, poses)):
            pts, fi = trimesh.sample.sample_surface(m, N, seed=i)
            pc, nc = pts @ p[:3, :3].T + p[:3, 3], m.face_normals[fi] @ p[:3, :3].T
            ref = shadow_ray_classes(meshes, poses, pc, i, sc.K, sc.image_size)
            got = _classes(sc, V.mask_code_from_labels(sc.labels, i, alone[i] > 0), pc, nc, m.area, alone[i])
            agree.append(got == ref)
            n_occ += int(np.sum(ref == V.OCCLUDED))
    pooled = np.mean(np.concatenate(agree))
    print(f"embedded scenes: agreement with shadow rays {pooled:.4f}, {n_occ} points occluded by others")
    assert n_occ > 500 and pooled >= 0.99, (n_occ, pooled)


def test_visible_class_agrees_with_ycbv_label_masks(scenes) -> None:
    """With the frames' own label images as masks, the visible class of each ground-truth object agrees
    with the one from the rendered labels (real masks vs renderer), and its points cover its label mask."""
    for sc, meshes, poses, labels, alone, objs in scenes:
        for i, (pc, nc, area) in enumerate(objs):
            code_real = V.mask_code_from_labels(sc.labels, i, alone[i] > 0)
            code_rend = V.mask_code_from_labels(labels, i, alone[i] > 0)
            real = _classes(sc, code_real, pc, nc, area, alone[i]) == V.VISIBLE
            rend = _classes(sc, code_rend, pc, nc, area, alone[i]) == V.VISIBLE
            name = sc.objects[i].object_id
            assert np.mean(real == rend) >= 0.95, (name, np.mean(real == rend))
            # visible points lie on their object's label pixels (up to the silhouette's half pixel)
            u = np.round(sc.K[0, 0] * pc[real, 0] / pc[real, 2] + sc.K[0, 2]).astype(int)
            v = np.round(sc.K[1, 1] * pc[real, 1] / pc[real, 2] + sc.K[1, 2]).astype(int)
            lab = sc.labels[v, u]
            assert np.mean((lab == i + 1) | (lab == 0)) >= 0.99
            assert np.mean(lab == i + 1) > 0.95, (name, np.mean(lab == i + 1))


def test_mask_codes_and_crop() -> None:
    labels = np.zeros((6, 8), np.int32)
    labels[1:3, 1:4] = 1
    labels[3:5, 2:6] = 2
    code = V.mask_code_from_labels(labels, 0)
    assert code[1, 1] == V.OWN and code[3, 3] == V.OTHER and code[0, 0] == V.BACKGROUND
    sil = np.zeros_like(labels, bool)
    sil[1:4, 1:4] = True
    code2 = V.mask_code_from_labels(labels, 0, sil)
    assert code2[3, 3] == V.OTHER and code2[3, 5] == V.BACKGROUND
    assert V.mask_code_from_bool(labels == 1)[0, 0] == V.OTHER
    np.testing.assert_array_equal(V.mask_crop(labels == 1, margin=0), [1, 1, 3, 2])
