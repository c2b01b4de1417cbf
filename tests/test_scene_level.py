"""Scene level (PROTOCOL.md 8): whole-scene Chamfer, relative object position errors, model poses in
the folder layout and the scene-level probes, on the real YCB-Video frames and real YCB meshes.

Known answers: exact meshes at exact poses (probe, per-object folder layout, whole-scene mesh split
by face labels and by connected components) give the whole-scene cd at the sampling floor and
relative errors below 0.5 mm; one object shifted by 2 cm gives 2 cm +- 1 mm on its pairs and
unchanged errors elsewhere; a non-orthonormal pose is a clear error naming scene and object. The
whole-scene Chamfer is checked against an independent float64 scipy cKDTree computation."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from jaxeval.datasets.base import ObjectRecord, ReconUnreadable, Scene
from jaxeval.datasets.folder import FolderRecon
from jaxeval.datasets.probes import make_probe
from jaxeval.datasets.scene_recon import PoseError, validate_pose
from jaxeval.geometry.align import AlignConfig, Stage
from jaxeval.metrics import accuracy
from jaxeval.metrics.scene import (
    SceneConfig,
    SceneObject,
    ScenePlugin,
    pair_errors,
    qmc_surface_samples,
    surface_centroid,
    union,
    whole_scene_chamfer,
)
from jaxeval.plugin import RunContext, Tables
from jaxeval.runner import Evaluator

MM = 1e-3
ALIGN = AlignConfig(n_starts=16, stages=(Stage(64, 256, 15, 4), Stage(0, 0, 30, 1)))  # light: known answers
D1 = accuracy.D1Config(n_points=1000, align=ALIGN, normal_consistency=False)
SCENE_CFG = SceneConfig(pair_points=2000)  # scene unions at the D1 n_points: shared compiles
SHIFT = 0.02


def ref_chamfer(p: np.ndarray, g: np.ndarray) -> float:
    """cd = (acc + comp) / 2 in float64 with scipy's cKDTree (independent of jaxeval.geometry)."""
    p, g = np.asarray(p, np.float64), np.asarray(g, np.float64)
    return 0.5 * (cKDTree(g).query(p)[0].mean() + cKDTree(p).query(g)[0].mean())


def _rigid(rng) -> np.ndarray:
    q = rng.normal(size=4)
    T = trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


@pytest.fixture(scope="module")
def frame(shared_data):
    from jaxeval.datasets.ycbv import YCBVideo

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", frames=["000001"], visib_fract=False)
    return ds, next(ds.scenes())


def _write_layouts(root, ds, scene):
    """Three models in the folder layout of scene-level models, from the real ground truth:
    per-object meshes in random own frames + model_poses.json (exact), one whole-scene PLY with
    per-face labels in a random scene frame (exact), and a per-object layout whose pose for the mug
    is scaled by 1.05 (non-orthonormal)."""
    rng = np.random.default_rng(5)
    sid = scene.scene_id
    for model in ("per_object", "bad_pose"):
        d = root / model / sid
        d.mkdir(parents=True)
        poses = {}
        for o in scene.objects:
            F = _rigid(rng)  # the model's own frame: mesh = F^-1 applied to the GT, pose = GT pose @ F
            gt = ds.gt_mesh(o.object_id)
            m = trimesh.Trimesh(np.asarray(gt.vertices) @ np.linalg.inv(F)[:3, :3].T + np.linalg.inv(F)[:3, 3],
                                gt.faces, process=False)
            m.export(d / f"{o.object_id}.ply")
            P = np.asarray(o.pose_cam) @ F
            if model == "bad_pose" and o.object_id == "025_mug":
                P[:3, :3] *= 1.05
            P[:3, 3] *= 1000.0  # translations in millimetres: exercises the units key
            poses[o.object_id] = {"pose_cam": P.tolist()}
        (d / "model_poses.json").write_text(json.dumps({"units": "mm", "objects": poses}))
    d = root / "whole_labels" / sid
    d.mkdir(parents=True)
    S = _rigid(rng)  # scene frame -> camera
    parts = [trimesh.Trimesh(np.asarray(ds.gt_mesh(o.object_id).vertices), ds.gt_mesh(o.object_id).faces,
                             process=False).apply_transform(np.linalg.inv(S) @ np.asarray(o.pose_cam))
             for o in scene.objects]
    whole = union(parts, [np.eye(4)] * len(parts))
    whole.export(d / "scene.ply")
    np.save(d / "labels.npy", np.concatenate([np.full(len(p.faces), k + 1) for k, p in enumerate(parts)]))
    (d / "model_poses.json").write_text(json.dumps({
        "units": "m", "scene_mesh": "scene.ply", "scene_pose_cam": S.tolist(), "split": "face_labels",
        "face_labels": "labels.npy", "label_names": {str(k + 1): o.object_id for k, o in enumerate(scene.objects)}}))


@pytest.fixture(scope="module")
def run(frame, tmp_path_factory):
    ds, scene = frame
    root = tmp_path_factory.mktemp("recon")
    _write_layouts(root, ds, scene)
    shift_id = scene.objects[0].object_id
    c = [surface_centroid(ds.gt_mesh(o.object_id), o.pose_cam) for o in scene.objects]
    u = (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])  # away from object 1: the centroid distance grows by 2 cm
    shift = dataclasses.replace(make_probe("scene_offsets", offsets={shift_id: (SHIFT * u).tolist()}), name="shift")
    sources = [make_probe("scene_offsets"), shift, make_probe("whole_scene").bind(ds),
               FolderRecon(None, "whole_labels", recon_root=root), FolderRecon(None, "bad_pose", recon_root=root)]

    class One:  # the loaded frame, so every source sees the same Scene record
        name = ds.name

        def scenes(self):
            yield scene

        def gt_mesh(self, oid):
            return ds.gt_mesh(oid)

    plugin = ScenePlugin(SCENE_CFG, RunContext(seed=0, d1=D1))
    ev = Evaluator(One(), sources, D1, plugins=[plugin], progress=False, batch_size=1)
    rows, tables = ev.run_chunk(ev.groups())
    import pandas as pd

    return dict(rows=pd.DataFrame(rows), level=pd.DataFrame(tables["scene_level"]),
                pairs=pd.DataFrame(tables["scene_pairs"]), scene=scene, ds=ds, shift_id=shift_id, plugin=plugin)


def _pairs(run, model):
    return run["pairs"][run["pairs"]["model"] == model]


@pytest.mark.parametrize("model", ["scene_offsets", "whole_scene", "whole_labels"])
def test_exact_poses_known_answers(run, model):
    lv = run["level"].set_index("model").loc[model]
    assert lv["scene_status"] == "ok" and lv["scene_n_posed"] == 3
    # the sampling floor: two independent samplings of the same ground-truth union, no alignment
    sc, ds = run["scene"], run["ds"]
    gt_u = union([ds.gt_mesh(o.object_id) for o in sc.objects], [o.pose_cam for o in sc.objects])
    floor = np.mean([ref_chamfer(qs(gt_u, 1000, s), qs(gt_u, 1000, s + 50)) for s in range(3)])
    assert 0.8 * floor < lv["scene_cd"] < 1.2 * floor, (lv["scene_cd"], floor)
    assert abs(lv["scene_align_scale"] - 1.0) < 0.01
    p = _pairs(run, model)
    assert len(p) == 3 and (p["pair_status"] == "ok").all()
    for col in ("rel_cd_err", "rel_centroid_err", "rel_disp_err"):
        assert p[col].max() < 0.5 * MM, (col, p[col].tolist())


def qs(mesh, n, seed):
    return trimesh.sample.sample_surface(mesh, n, seed=np.random.default_rng(seed))[0]


def test_shift_2cm_known_answer(run):
    p = _pairs(run, "shift")
    sid = run["shift_id"]
    mine = p[(p["object_a"] == sid) | (p["object_b"] == sid)]
    other = p[(p["object_a"] != sid) & (p["object_b"] != sid)]
    assert len(mine) == 2 and len(other) == 1
    assert np.allclose(mine["rel_disp_err"], SHIFT, atol=1 * MM)
    # along the line to object 1: that pair's centroid distance grows by exactly the shift
    along = mine[(mine["index_a"] == 0) & (mine["index_b"] == 1)]
    assert abs(float(along["rel_centroid_err"].iloc[0]) - SHIFT) < 1 * MM
    # Chamfer between objects changes by at most the shift (each nearest distance does)
    assert (mine["rel_cd_err"] <= SHIFT + 0.5 * MM).all() and (mine["rel_cd_err"] > 2 * MM).all()
    for col in ("rel_cd_err", "rel_centroid_err", "rel_disp_err"):
        assert float(other[col].iloc[0]) < 0.5 * MM
    exact = _pairs(run, "scene_offsets").set_index(["index_a", "index_b"])
    assert np.allclose(p.set_index(["index_a", "index_b"])["cd_gt"], exact["cd_gt"])  # the GT side is shared
    assert run["level"].set_index("model").loc["shift", "scene_cd"] > run["level"].set_index("model").loc[
        "scene_offsets", "scene_cd"]


def test_cd_variant_2cm_on_a_line(ycb):
    """cd(i, j) itself moves by the shift when the objects are far apart on a line (nearest-point
    directions nearly parallel to the shift): the paper's variant, host entry point, real meshes."""
    names = ["025_mug", "006_mustard_bottle", "003_cracker_box"]
    meshes = [ycb(n) for n in names]
    poses = []
    for k in range(3):
        T = np.eye(4)
        T[:3, 3] = np.array([0.4 * k, 0.0, 0.8]) - surface_centroid(meshes[k])  # centroids on one line
        poses.append(T)
    d = np.array([SHIFT, 0.0, 0.0])

    def objs(shift_last):
        out = []
        for k, (m, T) in enumerate(zip(meshes, poses)):
            P = T.copy()
            if shift_last and k == 2:
                P[:3, 3] += d
            g = qmc_surface_samples(m, 4000, k) @ T[:3, :3].T + T[:3, 3]
            r = qmc_surface_samples(m, 4000, 10 + k) @ P[:3, :3].T + P[:3, 3]
            out.append(SceneObject(names[k], g, surface_centroid(m, T), T[:3, :3], r, surface_centroid(m, P),
                                   P[:3, :3]))
        return out

    exact = {(r["index_a"], r["index_b"]): r for r in pair_errors(objs(False), nn_method="kdtree")}
    shifted = {(r["index_a"], r["index_b"]): r for r in pair_errors(objs(True), nn_method="kdtree")}
    for key in exact:
        assert exact[key]["rel_cd_err"] < 0.5 * MM
    for key in ((0, 2), (1, 2)):
        assert abs(shifted[key]["rel_cd_err"] - SHIFT) < 1 * MM, shifted[key]["rel_cd_err"]
        assert abs(shifted[key]["rel_centroid_err"] - SHIFT) < 1e-9
    assert shifted[(0, 1)]["rel_cd_err"] == pytest.approx(exact[(0, 1)]["rel_cd_err"], abs=1e-9)
    assert max(r["rel_rot_err_deg"] for r in exact.values()) < 1e-6
    # relative rotation variant: object 2 turned by 10 degrees about its own vertical axis
    o = objs(False)
    o[2].rec_rot = o[2].rec_rot @ trimesh.transformations.rotation_matrix(np.radians(10.0), [0, 0, 1])[:3, :3]
    rot = {(r["index_a"], r["index_b"]): r["rel_rot_err_deg"] for r in pair_errors(o, nn_method="kdtree")}
    assert rot[(0, 2)] == pytest.approx(10.0, abs=1e-6) and rot[(1, 2)] == pytest.approx(10.0, abs=1e-6)
    assert rot[(0, 1)] < 1e-6
    # cd_gt against the independent float64 reference
    o = objs(False)
    assert exact[(0, 1)]["cd_gt"] == pytest.approx(ref_chamfer(o[0].gt_points, o[1].gt_points), rel=1e-4)


def test_whole_scene_chamfer_matches_ckdtree(frame):
    """The whole-scene D1 result (float32 kernels) against float64 cKDTree on the same samples and
    alignment; and a scene moved by a known similarity is recovered."""
    ds, sc = frame
    gt_u = union([ds.gt_mesh(o.object_id) for o in sc.objects], [o.pose_cam for o in sc.objects])
    # a similarity inside the basin of the light test schedule's 16 starts (the protocol runs 512)
    M = trimesh.transformations.rotation_matrix(np.radians(25.0), [0.3, -0.5, 0.8])
    M[:3, :3] *= 0.7
    M[:3, 3] = [0.2, -0.1, 0.3]
    rec_u = trimesh.Trimesh(np.asarray(gt_u.vertices) @ M[:3, :3].T + M[:3, 3], gt_u.faces, process=False)
    d1 = D1  # the module run compiled these shapes already
    got = whole_scene_chamfer(gt_u, rec_u, d1, seed=3, return_samples=True)
    S = got["_similarity"]
    moved = got["_rec_points"].astype(np.float64) @ S[:3, :3].T + S[:3, 3]
    ref = ref_chamfer(moved, got["_gt_points"])
    assert got["scene_cd"] == pytest.approx(ref, rel=1e-4, abs=1e-6)
    assert got["scene_align_scale"] == pytest.approx(1 / 0.7, rel=0.01)
    E = S @ M  # the alignment undoes the similarity: identity up to ICP on 1,000 samples (~0.5 deg, 4 mm)
    s_res = np.cbrt(np.linalg.det(E[:3, :3]))
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3] / s_res) - 1) / 2, -1, 1)))
    assert abs(s_res - 1) < 5e-3 and ang < 1.0 and np.abs(E[:3, 3]).max() < 0.006, E
    assert got["scene_cd"] < 0.006


def test_non_orthonormal_pose_is_a_clear_error(run):
    rows = run["rows"]
    bad = rows[(rows["model"] == "bad_pose") & (rows["object_id"] == "025_mug")].iloc[0]
    assert bad["status"] == "unreadable"
    assert "orthonormal" in bad["reason"] and "000001" in bad["reason"] and "025_mug" in bad["reason"]
    others = rows[(rows["model"] == "bad_pose") & (rows["object_id"] != "025_mug")]
    assert (others["status"] == "ok").all()
    lv = run["level"].set_index("model").loc["bad_pose"]
    assert lv["scene_status"] == "partial" and lv["scene_missing"] == "025_mug"
    p = _pairs(run, "bad_pose")
    assert (p["pair_status"] != "ok").sum() == 2 and np.isnan(p.loc[p["pair_status"] != "ok", "rel_cd_err"]).all()
    good = p[p["pair_status"] == "ok"]  # the per-object layout's exact poses (mm translations, own frames)
    assert len(good) == 1 and good["rel_cd_err"].iloc[0] < 0.5 * MM and good["rel_disp_err"].iloc[0] < 1e-6
    for value, needle in ((np.diag([1.0, 1.0, -1.0, 1.0]), "det"), (np.full((4, 4), np.nan), "NaN"),
                          (np.eye(3), "4x4"), (np.eye(4) + np.diag([0, 0, 0, 1.0]), "bottom row")):
        with pytest.raises(PoseError, match=needle):
            validate_pose(value, "model 'm' scene 's' object 'o'")
    T = np.eye(4)
    T[2, 3] = 600.0  # millimetres given as metres
    with pytest.raises(PoseError, match="wrong units"):
        validate_pose(T, "x")
    assert issubclass(PoseError, ReconUnreadable)


def test_object_level_models_are_marked_and_summary(run):
    """A model without poses gets no_model_poses (no numbers); the summary lists both kinds."""
    from jaxeval.plugin import ObjectResult, SceneResult, WorkItem

    sc, ds = run["scene"], run["ds"]
    src = make_probe("oracle")
    objs = [ObjectResult(WorkItem(src, sc, o), {"status": "ok"}, gt=ds.gt_mesh(o.object_id),
                         rec=ds.gt_mesh(o.object_id), similarity=np.eye(4)) for o in sc.objects]
    got = run["plugin"].evaluate([SceneResult(src, sc, objs)])
    assert got["scene_level"][0]["scene_status"] == "no_model_poses" and "scene_pairs" not in got
    assert all(o.row["scene_status"] == "no_model_poses" for o in objs)
    import pandas as pd

    level = pd.concat([run["level"], pd.DataFrame(got["scene_level"])], ignore_index=True)
    rows = run["rows"]
    md = ScenePlugin.summary(Tables(rows, {"scene_level": level, "scene_pairs": run["pairs"]}), SCENE_CFG)
    assert "## Scene level" in md and "| whole_scene |" in md and "oracle" in md
    assert ScenePlugin.verdict(Tables(rows, {}), SCENE_CFG) == {}


def test_folder_pose_reaches_metadata(frame, tmp_path):
    """Model poses reach rec.metadata["pose_cam"] (what ObjectResult.model_pose_cam reads)."""
    ds, sc = frame
    _write_layouts(tmp_path, ds, sc)
    fr = FolderRecon(None, "per_object", recon_root=tmp_path)
    o = sc.objects[1]
    rec = fr.reconstruct(sc, o, ds.gt_mesh(o.object_id))
    P = rec.metadata["pose_cam"]
    placed = np.asarray(rec.vertices) @ P[:3, :3].T + P[:3, 3]
    gt = np.asarray(ds.gt_mesh(o.object_id).vertices) @ o.pose_cam[:3, :3].T + o.pose_cam[:3, 3]
    assert np.abs(placed - gt).max() < 1e-6
    # a scene without model_poses.json stays the object-level layout (no pose)
    other = Scene(sc.dataset, "elsewhere", [ObjectRecord(o.object_id, o.pose_cam)])
    (tmp_path / "per_object" / f"{o.object_id}.ply").write_bytes(
        (tmp_path / "per_object" / sc.scene_id / f"{o.object_id}.ply").read_bytes())
    assert "pose_cam" not in fr.reconstruct(other, other.objects[0], None).metadata


def test_bad_input_is_flagged_not_raised(run, monkeypatch):
    """A ground truth that failed to load keeps its pairs as bad_gt rows; a failure inside the metric
    becomes a scene_error status on every object and the scene row (never an exception)."""
    from jaxeval.metrics import scene as scene_mod
    from jaxeval.plugin import ObjectResult, SceneResult, WorkItem

    sc, ds = run["scene"], run["ds"]
    src = make_probe("scene_offsets")

    def results(drop_gt):
        out = []
        for k, o in enumerate(sc.objects):
            m = ds.gt_mesh(o.object_id)
            out.append(ObjectResult(WorkItem(src, sc, o), {"status": "ok"}, gt=None if k == drop_gt else m, rec=m,
                                    similarity=np.eye(4), model_pose_cam=np.asarray(o.pose_cam)))
        return out

    objs = results(drop_gt=2)
    got = run["plugin"].evaluate([SceneResult(src, sc, objs)])
    lv = got["scene_level"][0]
    assert lv["scene_status"] == "ok" and np.isfinite(lv["scene_cd"])
    pairs = {(p["index_a"], p["index_b"]): p for p in got["scene_pairs"]}
    assert pairs[(0, 2)]["pair_status"] == "bad_gt" and np.isnan(pairs[(1, 2)]["rel_cd_err"])
    assert pairs[(0, 1)]["pair_status"] == "ok" and pairs[(0, 1)]["rel_cd_err"] < 0.5 * MM

    def boom(*a, **k):
        raise FloatingPointError("synthetic failure")

    monkeypatch.setattr(scene_mod, "whole_scene_chamfer", boom)
    objs = results(drop_gt=-1)
    got = run["plugin"].evaluate([SceneResult(src, sc, objs)])
    assert got["scene_level"][0]["scene_status"].startswith("scene_error: FloatingPointError")
    assert all(o.row["scene_status"].startswith("scene_error") for o in objs)
