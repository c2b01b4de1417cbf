"""D4: masked ICP on a partially occluded real YCB-Video object, symmetry declarations, config."""
from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation as Rot

from jaxeval.datasets import symmetry as S
from jaxeval.geometry import masked_align as MA
from jaxeval.geometry import visibility as V
from jaxeval.geometry.align import AlignConfig, align_single
from jaxeval.geometry.render import render_scenes
from jaxeval.metrics import occlusion as O


def _ycbv_mesh(shared_data, name):
    tf = json.loads((shared_data / "ycb_models" / "google16k_to_ycbvideo.json").read_text())
    m = trimesh.load(shared_data / "ycb_models" / name / "nontextured.ply", process=False)
    T = np.asarray(tf[name]["T_google16k_to_ycbvideo"])
    return trimesh.Trimesh(m.vertices @ T[:3, :3].T + T[:3, 3], m.faces, process=False)


@pytest.mark.parametrize("name", sorted(S.YCBV_SYMMETRIES))
def test_ycbv_symmetries_map_the_mesh_onto_itself(shared_data, name) -> None:
    m = _ycbv_mesh(shared_data, name)
    p = m.sample(5000, seed=0) if "seed" in trimesh.Trimesh.sample.__code__.co_varnames else m.sample(5000)
    tree = cKDTree(p)
    T = S.transforms(S.YCBV_SYMMETRIES[name])
    assert np.allclose(T[0], np.eye(4)) and len(T) >= 2
    res = [tree.query(p @ t[:3, :3].T + t[:3, 3])[0].mean() for t in T[1:]]
    wrong = tree.query(p @ Rot.from_euler("xyz", [40, 70, 20], degrees=True).as_matrix().T)[0].mean()
    assert max(res) < 0.009 and max(res) < 0.5 * wrong, (name, np.round(np.array(res) * 1000, 2), wrong)


def test_symmetry_config_and_d4_config() -> None:
    sym = S.from_dict({"discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
                       "continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 10]}], "units": "mm"}, n_continuous=4)
    assert sym.axis == (0.0, 0.0, 1.0) and sym.offset == (0.0, 0.0, 0.01) and len(S.transforms(sym)) == 8
    with pytest.raises(ValueError):
        S.from_dict({"discrete": [[1, 2, 3]]})
    cfg, syms = O.config_from_dict({"threshold": 1.2, "symmetries": {"024_bowl": {}}})
    assert cfg.threshold == 1.2 and syms["024_bowl"].is_trivial and "061_foam_brick" in syms
    assert O.config_from_dict({"enabled": False})[0] is None
    from jaxeval.errors import ConfigError

    for bad in ({"threshold": 0.5}, {"targets": "nope"}, {"threshold": "x"}, {"symmetries": {"a": {"units": "km"}}}):
        with pytest.raises(ConfigError):
            O.config_from_dict(bad)


@pytest.fixture(scope="module")
def mug_case(shared_data):
    """025_mug in YCB-Video frame 000001 (23% of its camera-facing surface hidden by other objects)."""
    from jaxeval.datasets.ycbv import YCBVideo

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", frames=["000001"], visib_fract=False)
    sc = ds.load_scene("000001")
    meshes = [ds.gt_mesh(o.object_id) for o in sc.objects]
    poses = [o.pose_cam for o in sc.objects]
    i = [o.object_id for o in sc.objects].index("025_mug")
    _, labels, _ = render_scenes([meshes], [poses], sc.K, sc.image_size)
    alone = V.render_alone(meshes, poses, sc.K, sc.image_size)
    code = V.mask_code_from_labels(labels[0], i, alone[i] > 0)
    m, P = meshes[i], poses[i]
    g, gfi = trimesh.sample.sample_surface(m, 10000, seed=0)
    r, rfi = trimesh.sample.sample_surface(m, 10000, seed=1)
    return sc, m, P, code, alone[i], (g, m.face_normals[gfi]), (r, m.face_normals[rfi])


def _classes(sc, m, P, code, depth, pts, nrm):
    return np.asarray(O._classify_host(pts, nrm, P, code, sc.K, np.sqrt(m.area / len(pts)), depth, V.VisibilityConfig()))


def _view(sc, m, P, code):
    return MA.View(pose_cam=jnp.asarray(P, jnp.float32), K=jnp.asarray(sc.K, jnp.float32), mask_code=jnp.asarray(code),
                   crop=jnp.asarray(V.mask_crop(code == 1)), area=jnp.float32(m.area), c_gt=jnp.zeros(3, jnp.float32))


def _similarity(seed=3):
    rng = np.random.default_rng(seed)
    return 1.7, Rot.random(random_state=rng).as_matrix(), np.array([0.1, -0.2, 0.3])  # x_gt = s R x_rec + t


def _errors(rot, trans, scale, rec, truth, R):
    rot = np.asarray(rot, np.float64).reshape(3, 3)
    ang = np.degrees(Rot.from_matrix(rot.T @ R).magnitude())
    y = float(scale) * rec @ rot.T + np.asarray(trans, np.float64).reshape(3)
    return ang, np.linalg.norm(y - truth, axis=1).mean()


def test_oracle_recovers_known_transform_and_meets_d4(mug_case) -> None:
    """Probe oracle: the ground-truth mesh itself (other samples) under a known similarity, scale
    given, with D1's unmasked winner among the candidates as the runner passes it (``d1_candidate``).
    Its handle is hidden, so the visible part is nearly symmetric about the mug axis: masked ranking
    alone can miss the true basin of a complete reconstruction (similarity seeds 4 and 5: 3 and 8-25
    deg off); the refined D1 candidate wins on the full-surface tie-break. D1 is the exhaustive procedure
    from 64 starts (the library's default procedure, fewer starts for time; 0.23 deg here): the pruned
    schedule (``AlignConfig.coarse_to_fine()``, 512 starts) ends 38.5 deg off on this input. D4 ranks
    and refines with test_scene_runner's light schedule (19 s -> a few s warm; the default schedule
    keeps the same pose here, 0.37 deg, and is what the visible-only tests below run)."""
    sc, m, P, code, depth, (g, gn), (r, rn) = mug_case
    s, R, t = _similarity()
    rec, recn = (r - t) @ R / s, rn @ R
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    d1 = align_single(f32(rec), jnp.ones(len(rec), bool), f32(g), jnp.ones(len(g), bool), scale=s,
                      config=AlignConfig(n_starts=64))
    d1_ang, _ = _errors(d1.rotation, d1.translation, d1.scale, rec, r, R)
    assert d1_ang < 1.0, d1_ang  # D1's own winner is right: the candidate D4 should keep
    inp = O.OcclusionInput(object_id="025_mug", rec_points=rec, rec_normals=recn, gt_points=g, gt_normals=gn,
                           pose_cam=P, K=sc.K, gt_area=float(m.area), mask_code=code, scale=s, gt_depth=depth,
                           init_R=np.asarray(d1.rotation), init_t=np.asarray(d1.translation))
    light = dataclasses.replace(MA.MaskedAlignConfig(), rank_source=128, rank_target=256, rank_iters=8, keep=2,
                                keep_ranked=1, refine_iters=15)
    row = O.evaluate_objects([inp], O.D4Config(masked=light))[0]
    assert row["status"] == "ok", row
    ang, err = _errors(row["align_R"], row["align_t"], row["align_scale"], rec, r, R)
    print(f"oracle: {ang:.2f} deg {err * 1000:.2f} mm; d4_ratio {row['d4_ratio']:.3f}")
    assert ang < 1.5 and err < 0.001, (ang, err)
    assert row["d4_evaluable"] and row["d4_pass"] is True, row
    assert 0.15 < row["occlusion_fraction"] < 0.4


def _visible_only(mug_case, cfg, seed=3):
    sc, m, P, code, depth, (g, gn), (r, rn) = mug_case
    gcls = _classes(sc, m, P, code, depth, g, gn)
    keep = _classes(sc, m, P, code, depth, r, rn) == V.VISIBLE
    assert 0.15 < np.sum(gcls == V.OCCLUDED) / np.sum(gcls <= V.OCCLUDED) < 0.4
    s, R, t = _similarity(seed)
    rec, recn = (r[keep] - t) @ R / s, rn[keep] @ R
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    ones_r, ones_g = jnp.ones(len(rec), bool), jnp.ones(len(g), bool)
    view = _view(sc, m, P, code)
    gvis = MA.gt_visible_disc(f32(g), f32(gn), ones_g, view)
    al, info = MA.masked_align_single(f32(rec), f32(recn), ones_r, f32(g), ones_g, gvis, s, view, cfg)
    assert int(info["visible_count"]) > 0.6 * len(rec)
    return _errors(al.rotation, al.translation, al.scale, rec, r[keep], R), (rec, r[keep], R, s, g)


# The visible part of this mug (handle hidden) is nearly symmetric about its axis: started AT the
# true transform, the masked objective's own optimum lies 1.6-1.9 deg away about the axis, and
# rotations within about 3 deg score within 1% of each other. 3 deg is that resolution.
MAX_DEG, MAX_ERR = 3.0, 0.002


def test_masked_icp_recovers_visible_only_reconstruction(mug_case) -> None:
    """The reconstruction is only the visible part of the mug (probe visible_only), in a random
    similarity frame, scale given, default MaskedAlignConfig: masked ICP recovers the pose."""
    (ang, err), _ = _visible_only(mug_case, MA.MaskedAlignConfig())
    print(f"masked: {ang:.2f} deg {err * 1000:.2f} mm")
    assert ang < MAX_DEG and err < MAX_ERR, (ang, err)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4, 5, 6])
def test_masked_icp_visible_only_other_frames_and_unmasked_fails(mug_case, seed) -> None:
    """Other similarity frames; unmasked ICP (D1's alignment) on the same input ends far off (~2 min each on 2 cores)."""
    (ang, err), (rec, truth, R, s, g) = _visible_only(mug_case, MA.MaskedAlignConfig(), seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    al_u = align_single(f32(rec), jnp.ones(len(rec), bool), f32(g), jnp.ones(len(g), bool), scale=s)
    ang_u, err_u = _errors(al_u.rotation, al_u.translation, al_u.scale, rec, truth, R)
    print(f"seed {seed}: masked {ang:.2f} deg {err * 1000:.2f} mm; unmasked {ang_u:.2f} deg {err_u * 1000:.2f} mm")
    assert ang < MAX_DEG and err < MAX_ERR, (ang, err)
    assert ang_u > 10.0 and err_u > 0.01, (ang_u, err_u)
