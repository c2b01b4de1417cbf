"""Dataset loaders on the real YCB-Video frames and models in ../shared/data (read-only).

YCB-Video: every field is checked against an independent scipy/PIL read of the same files, and the
ground-truth meshes against the YCB-Video ``points.xyz`` (object frame) and the label masks (camera).
BOP and folder fixtures are built from the same real data in tmp_path."""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FRAMES = DATA / "ycbv_frames"
MODELS = DATA / "ycb_models"
if not (FRAMES.is_dir() and MODELS.is_dir()):
    pytest.skip(f"shared data not found at {DATA}", allow_module_level=True)

from jaxeval.datasets.base import (  # noqa: E402
    DatasetError, ObjectRecord, ReconMissing, ReconUnreadable, Scene, load_mesh,
)
from jaxeval.datasets.bop import BOP, ycbv_to_bop  # noqa: E402
from jaxeval.datasets.folder import FolderDataset, FolderRecon, list_models  # noqa: E402
from jaxeval.datasets.ycbv import YCBV_CLASSES, YCBVideo, silhouette_pixel_count  # noqa: E402
from jaxeval.validate import mesh_columns, mesh_flags  # noqa: E402

FRAME_IDS = ["000001", "000002"]


@pytest.fixture(scope="module")
def ycbv() -> YCBVideo:
    return YCBVideo(FRAMES, MODELS)


@pytest.fixture(scope="module")
def ycbv_scenes(ycbv: YCBVideo) -> dict[str, Scene]:
    return {s.scene_id: s for s in ycbv.scenes()}


def _raw(frame: str) -> tuple[dict, np.ndarray, np.ndarray]:
    meta = scipy.io.loadmat(FRAMES / f"{frame}-meta.mat")
    depth = np.array(Image.open(FRAMES / f"{frame}-depth.png"))
    label = np.array(Image.open(FRAMES / f"{frame}-label.png"))
    return meta, depth, label


def _samples(mesh: trimesh.Trimesh, n: int = 50_000) -> np.ndarray:
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=0)[0])


def _project(pts: np.ndarray, pose: np.ndarray, K: np.ndarray) -> np.ndarray:
    pc = pts @ pose[:3, :3].T + pose[:3, 3]
    return np.round(pc[:, :2] / pc[:, 2:3] * np.diag(K)[:2] + K[:2, 2]).astype(np.int64)


def _share_in(mask: np.ndarray, uv: np.ndarray) -> float:
    h, w = mask.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    hit = np.zeros(len(uv), bool)
    hit[ok] = mask[uv[ok, 1], uv[ok, 0]]
    return float(hit.mean())


# ---------------------------------------------------------------------------------------- YCB-Video
def test_class_names_are_the_sorted_model_folders() -> None:
    assert list(YCBV_CLASSES) == sorted(p.name for p in MODELS.iterdir() if p.is_dir())


def test_ycbv_matches_independent_read(ycbv: YCBVideo, ycbv_scenes: dict[str, Scene]) -> None:
    assert ycbv.scene_ids == FRAME_IDS and ycbv.model_layout == "google16k"
    for frame in FRAME_IDS:
        sc = ycbv_scenes[frame]
        meta, raw_depth, raw_label = _raw(frame)
        cls = meta["cls_indexes"].ravel().astype(int)
        assert sc.dataset == "ycbv" and sc.image_size == (640, 480)
        # YCB-Video has no gravity: up comes from the RANSAC table plane outside the object masks
        assert sc.up_cam is not None and abs(np.linalg.norm(sc.up_cam) - 1) < 1e-6
        assert sc.meta["table_plane"]["status"] == "ok" and sc.up_cam[1] < -0.5  # up is image-up-ish
        assert [o.object_id for o in sc.objects] == [YCBV_CLASSES[c - 1] for c in cls]
        np.testing.assert_array_equal(sc.K, meta["intrinsic_matrix"])
        assert sc.meta["factor_depth"] == float(meta["factor_depth"].ravel()[0]) == 10000.0
        expected_depth = (raw_depth / float(meta["factor_depth"].ravel()[0])).astype(np.float32)
        assert sc.depth.dtype == np.float32 and raw_depth.dtype == np.uint16
        np.testing.assert_array_equal(sc.depth, expected_depth)
        assert sc.labels.dtype == np.int32
        np.testing.assert_array_equal(sc.labels == 0, raw_label == 0)
        for i, (obj, c) in enumerate(zip(sc.objects, cls)):
            assert obj.pose_cam.shape == (4, 4) and obj.pose_cam.dtype == np.float64
            np.testing.assert_array_equal(obj.pose_cam[:3], meta["poses"][:, :, i])
            np.testing.assert_array_equal(obj.pose_cam[3], [0, 0, 0, 1])
            np.testing.assert_array_equal(sc.mask(i), raw_label == c)
            n_all = obj.meta["px_count_all"]
            assert obj.visib_fract == pytest.approx(min(1.0, (raw_label == c).sum() / n_all))
            assert 0.5 < obj.visib_fract <= 1.0


def test_gt_mesh_is_in_ycbvideo_object_frame(ycbv: YCBVideo, ycbv_scenes: dict[str, Scene]) -> None:
    """points.xyz (YCB-Video frame) lies on the loaded mesh; the raw google_16k mesh does not."""
    for sc in ycbv_scenes.values():
        for obj in sc.objects:
            mesh = ycbv.gt_mesh(obj.object_id)
            assert ycbv.gt_mesh(obj.object_id) is mesh  # cached
            xyz = np.loadtxt(MODELS / obj.object_id / "points.xyz")
            d, _ = cKDTree(_samples(mesh)).query(xyz)
            assert np.median(d) < 1.5e-3 and np.percentile(d, 99) < 3e-3, obj.object_id
            raw = load_mesh(MODELS / obj.object_id / "nontextured.ply")
            d_raw, _ = cKDTree(_samples(raw)).query(xyz)
            assert np.median(d_raw) > 5e-3, obj.object_id  # the transform matters


def test_posed_gt_mesh_projects_into_its_label_mask(ycbv: YCBVideo, ycbv_scenes: dict[str, Scene]) -> None:
    for sc in ycbv_scenes.values():
        for i, obj in enumerate(sc.objects):
            uv = _project(_samples(ycbv.gt_mesh(obj.object_id), 20_000), obj.pose_cam, sc.K)
            own = _share_in(sc.mask(i), uv)
            assert _share_in(sc.labels > 0, uv) > 0.95, obj.object_id  # mask or an occluder's mask
            assert own > 0.7 and abs(own - obj.visib_fract) < 0.06, (obj.object_id, own, obj.visib_fract)
            raw = load_mesh(MODELS / obj.object_id / "nontextured.ply")
            assert _share_in(sc.mask(i), _project(_samples(raw, 20_000), obj.pose_cam, sc.K)) < own - 0.1


def test_silhouette_count_of_a_cube() -> None:
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0
    n = silhouette_pixel_count(trimesh.creation.box((0.2, 0.2, 1e-6)), T, K)  # a 100 x 100 px square
    assert n == 101 * 101  # pixel centres 270..370 inclusive, both ways
    T[2, 3] = -1.0
    assert silhouette_pixel_count(trimesh.creation.box((0.2, 0.2, 0.2)), T, K) is None


def _link_frames(dst: Path, frames: list[str]) -> None:
    dst.mkdir(parents=True)
    for f in frames:
        for kind in ("color.png", "depth.png", "label.png", "meta.mat"):
            os.symlink(FRAMES / f"{f}-{kind}", dst / f"{f}-{kind}")


def test_ycbv_nested_videos_and_frame_filter(tmp_path: Path, ycbv_scenes: dict[str, Scene]) -> None:
    _link_frames(tmp_path / "data" / "0048", ["000001"])
    _link_frames(tmp_path / "data" / "0051", ["000002"])
    ds = YCBVideo(tmp_path, MODELS, visib_fract=False)  # descends into data/
    assert ds.scene_ids == ["0048/000001", "0051/000002"]
    (tmp_path / "keyframes.txt").write_text("0051/000002\n")
    for frames in (["0051/000002"], tmp_path / "keyframes.txt"):
        (sc,) = list(YCBVideo(tmp_path / "data", MODELS, frames=frames).scenes())
        ref = ycbv_scenes["000002"]
        assert sc.scene_id == "0051/000002" and len(sc.objects) == 4
        np.testing.assert_array_equal(sc.labels, ref.labels)
        assert [o.visib_fract for o in sc.objects] == [o.visib_fract for o in ref.objects]
    assert all(o.visib_fract is None for o in next(ds.scenes()).objects)
    with pytest.raises(DatasetError, match="requested frames"):
        YCBVideo(tmp_path, MODELS, frames=["0048/000009"])


def test_ycbv_layout_textured_obj(tmp_path: Path, ycbv: YCBVideo) -> None:
    """A YCB-Video ``models/<name>/textured.obj`` folder (here YCB-Video's own meshes of 003/004/009)."""
    names = ["003_cracker_box", "004_sugar_box", "009_gelatin_box"]
    for n in names:
        (tmp_path / "models" / n).mkdir(parents=True)
        os.symlink(MODELS / n / "textured_simple.obj", tmp_path / "models" / n / "textured.obj")
    ds = YCBVideo(FRAMES, tmp_path, frames=["000001"])  # models_root = parent of models/
    assert ds.model_layout == "ycbv"
    for n in names:
        m = ds.gt_mesh(n)
        d, _ = cKDTree(_samples(ycbv.gt_mesh(n))).query(_samples(m, 20_000))
        assert np.median(d) < 1.5e-3 and np.percentile(d, 95) < 3e-3, n
    with pytest.raises(DatasetError, match="textured.obj"):  # 000001 also shows the mug: no mesh here
        list(ds.scenes())
    (sc,) = list(YCBVideo(FRAMES, tmp_path / "models", frames=["000001"], visib_fract=False).scenes())
    assert sc.objects[0].object_id == "009_gelatin_box" and sc.objects[0].visib_fract is None


def test_ycbv_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a directory"):
        YCBVideo(tmp_path / "nope", MODELS)
    with pytest.raises(DatasetError, match="no YCB-Video frames"):
        YCBVideo(tmp_path, MODELS)
    with pytest.raises(DatasetError, match="no YCB-Video meshes"):
        YCBVideo(FRAMES, tmp_path)
    with pytest.raises(DatasetError, match="transforms file"):
        YCBVideo(FRAMES, MODELS, model_layout="google16k", transforms_json=tmp_path / "x.json")
    with pytest.raises(DatasetError, match="model_layout"):
        YCBVideo(FRAMES, MODELS, model_layout="bop")
    with pytest.raises(DatasetError, match="not a YCB-Video class"):
        YCBVideo(FRAMES, MODELS).gt_mesh("obj_000001")
    _link_frames(tmp_path / "v", ["000001"])
    (tmp_path / "v" / "000001-label.png").unlink()
    with pytest.raises(DatasetError, match="missing"):
        list(YCBVideo(tmp_path / "v", MODELS).scenes())


# ---------------------------------------------------------------------------------------------- BOP
@pytest.fixture(scope="module")
def bop_root(ycbv: YCBVideo, ycbv_scenes: dict[str, Scene], tmp_path_factory: pytest.TempPathFactory) -> Path:
    used = sorted({o.object_id for s in ycbv_scenes.values() for o in s.objects})
    return ycbv_to_bop(ycbv, tmp_path_factory.mktemp("bop"), {n: ycbv.gt_mesh(n) for n in used})


def test_bop_fixture_layout(bop_root: Path) -> None:
    sdir = bop_root / "test" / "000000"
    cam = json.loads((sdir / "scene_camera.json").read_text())
    assert cam["1"]["depth_scale"] == 0.1 and len(json.loads((sdir / "scene_gt.json").read_text())["2"]) == 4
    assert sorted(p.name for p in (bop_root / "models").glob("*.ply")) == [
        f"obj_{i:06d}.ply" for i in (1, 3, 8, 9, 11, 14, 21)]
    raw = np.array(Image.open(sdir / "depth" / "000001.png"))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, np.array(Image.open(FRAMES / "000001-depth.png")))  # both 0.1 mm units
    mm = trimesh.load(bop_root / "models" / "obj_000014.ply", process=False)
    assert 0.1 < np.ptp(mm.vertices, axis=0).max() / 1000 < 0.2  # stored in millimetres
    info = json.loads((bop_root / "models" / "models_info.json").read_text())
    v = np.asarray(mm.vertices)
    brute = max(np.linalg.norm(v - p, axis=1).max() for p in v[:: 7])
    assert brute <= info["14"]["diameter"] + 1e-6 and info["14"]["diameter"] == pytest.approx(125.0, abs=1.0)


def test_bop_matches_ycbv(bop_root: Path, ycbv: YCBVideo, ycbv_scenes: dict[str, Scene]) -> None:
    ds = BOP(bop_root, names={i + 1: n for i, n in enumerate(YCBV_CLASSES)})
    scenes = list(ds.scenes())
    assert [s.scene_id for s in scenes] == ["000000/000001", "000000/000002"]
    for sc in scenes:
        ref = ycbv_scenes[sc.scene_id.split("/")[1]]
        assert sc.dataset == "ycbv" and sc.image_size == ref.image_size
        assert [o.object_id for o in sc.objects] == [o.object_id for o in ref.objects]
        np.testing.assert_allclose(sc.K, ref.K, rtol=0, atol=0)
        assert sc.depth.dtype == np.float32
        np.testing.assert_allclose(sc.depth, ref.depth, rtol=0, atol=1e-4 + 1e-6)
        np.testing.assert_array_equal(sc.labels, ref.labels)
        for o, r in zip(sc.objects, ref.objects):
            np.testing.assert_allclose(o.pose_cam, r.pose_cam, rtol=0, atol=1e-12)
            assert o.visib_fract == pytest.approx(r.visib_fract)
            m, mr = ds.gt_mesh(o.object_id), ycbv.gt_mesh(o.object_id)
            np.testing.assert_allclose(m.vertices, mr.vertices, rtol=0, atol=1e-6)  # metres
            np.testing.assert_array_equal(m.faces, mr.faces)


def test_bop_ids_filter_and_errors(bop_root: Path, tmp_path: Path) -> None:
    ds = BOP(bop_root, scenes_filter=["0/2"])
    (sc,) = list(ds.scenes())
    assert sc.scene_id == "000000/000002"
    assert [o.object_id for o in sc.objects] == ["obj_000001", "obj_000003", "obj_000009", "obj_000011"]
    assert ds.models_info["obj_000011"]["diameter"] == pytest.approx(259.5, abs=1.0)  # mm, as in BOP
    assert 0.2 < np.ptp(ds.gt_mesh("obj_000011").vertices, axis=0).max() < 0.3
    assert len(list(BOP(bop_root, scenes_filter=[0]).scenes())) == 2
    with pytest.raises(DatasetError, match="matches no scene"):
        BOP(bop_root, scenes_filter=[7])
    with pytest.raises(DatasetError, match="split folder"):
        BOP(bop_root, split="train_real")
    with pytest.raises(DatasetError, match="missing BOP model"):
        ds.gt_mesh("obj_000005")
    with pytest.raises(DatasetError, match="models folder"):
        BOP(bop_root, models_dir=tmp_path / "none")
    with pytest.raises(DatasetError, match="scenes_filter entry"):
        BOP(bop_root, scenes_filter=["kitchen"])


def test_bop_from_nested_videos(tmp_path: Path) -> None:
    _link_frames(tmp_path / "ycbv" / "0048", ["000001"])
    _link_frames(tmp_path / "ycbv" / "0051", ["000002"])
    out = ycbv_to_bop(YCBVideo(tmp_path / "ycbv", MODELS, visib_fract=False), tmp_path / "bop", split="test_real")
    scenes = list(BOP(out, split="test_real").scenes())
    assert [s.scene_id for s in scenes] == ["000048/000001", "000051/000002"]
    assert all(o.visib_fract is None for s in scenes for o in s.objects)
    assert scenes[1].objects[0].meta["px_count_visib"] == int((scenes[1].labels == 1).sum())


# ------------------------------------------------------------------------------------------- Folder
FOLDER_OBJECTS = ["002_master_chef_can", "004_sugar_box", "010_potted_meat_can", "019_pitcher_base"]


def _rigid(rng: np.random.Generator, t_scale: float) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(size=3) * t_scale
    return T


def _export_mm(mesh: trimesh.Trimesh, path: Path) -> None:
    trimesh.Trimesh(np.asarray(mesh.vertices) * 1000.0, mesh.faces, process=False).export(path)


@pytest.fixture(scope="module")
def folder_root(ycbv: YCBVideo, ycbv_scenes: dict[str, Scene], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Frame 000002 re-expressed in a world frame, all lengths in millimetres."""
    root = tmp_path_factory.mktemp("folder")
    (root / "gt").mkdir()
    for n in FOLDER_OBJECTS:
        _export_mm(ycbv.gt_mesh(n), root / "gt" / f"{n}.ply")
    ref = ycbv_scenes["000002"]
    wfc = _rigid(np.random.default_rng(0), 0.5)
    wfc_mm = wfc.copy()
    wfc_mm[:3, 3] *= 1000
    objs = []
    for o in ref.objects:
        pose = wfc @ o.pose_cam
        pose[:3, 3] *= 1000
        objs.append({"object_id": o.object_id, "pose": pose.tolist()})
    (root / "frames").mkdir()
    Image.fromarray(np.array(Image.open(FRAMES / "000002-depth.png"))).save(root / "frames" / "d.png")
    np.save(root / "frames" / "labels.npy", ref.labels.astype(np.uint8))
    np.save(root / "frames" / "d.npy", ref.depth)
    scenes = [
        {"scene_id": "vid/000002", "objects": objs, "up": (wfc[:3, :3] @ [0.0, -1.0, 0.0]).tolist(),
         "world_from_cam": wfc_mm.tolist(), "K": ref.K.tolist(), "depth": "frames/d.png",
         "depth_scale": 1e-4, "labels": "frames/labels.npy"},
        {"scene_id": "same_frame_cam_is_world", "objects": [{"object_id": o.object_id, "pose": p["pose"]}
                                                             for o, p in zip(ref.objects[:1], objs)],
         "up": [0, 0, 2], "depth": "frames/d.npy", "image_size": [640, 480]},
    ]
    (root / "scenes.json").write_text(json.dumps({"scenes": scenes}))
    (root / "recon" / "probe" / "vid" / "000002").mkdir(parents=True)
    (root / "recon" / "other").mkdir()
    gt = ycbv.gt_mesh("004_sugar_box")
    doubled = trimesh.Trimesh(gt.vertices * 2.0, gt.faces, process=False)
    _export_mm(doubled, root / "recon" / "probe" / "vid" / "000002" / "004_sugar_box.ply")
    _export_mm(gt, root / "recon" / "probe" / "004_sugar_box.obj")
    _export_mm(ycbv.gt_mesh("002_master_chef_can"), root / "recon" / "probe" / "002_master_chef_can.stl")
    (root / "recon" / "probe" / "010_potted_meat_can.ply").write_bytes(b"ply\nformat garbage\n\x00\x01")
    return root


def test_folder_scenes_and_units(folder_root: Path, ycbv: YCBVideo, ycbv_scenes: dict[str, Scene]) -> None:
    ds = FolderDataset(folder_root, units="mm")
    assert ds.name == folder_root.name and ds.object_ids == FOLDER_OBJECTS
    ref = ycbv_scenes["000002"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # plausible sizes: no warning
        for n in FOLDER_OBJECTS:
            np.testing.assert_allclose(ds.gt_mesh(n).vertices, ycbv.gt_mesh(n).vertices, rtol=0, atol=1e-6)
    sc, sc2 = list(ds.scenes())
    assert sc.scene_id == "vid/000002" and sc.image_size == (640, 480)
    for o, r in zip(sc.objects, ref.objects):
        assert o.object_id == r.object_id
        np.testing.assert_allclose(o.pose_cam, r.pose_cam, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sc.up_cam, [0, -1, 0], atol=1e-12)
    spec = json.loads((folder_root / "scenes.json").read_text())["scenes"][0]
    wfc_mm = np.asarray(spec["world_from_cam"])
    np.testing.assert_allclose(sc.world_from_cam[:3, :3], wfc_mm[:3, :3], rtol=0, atol=0)
    np.testing.assert_allclose(sc.world_from_cam[:3, 3] * 1000, wfc_mm[:3, 3], rtol=1e-12)
    np.testing.assert_allclose(sc.depth, ref.depth, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(sc.labels, ref.labels)
    np.testing.assert_array_equal(sc2.world_from_cam, np.eye(4))
    # camera = world: the object-to-world pose itself, in metres
    np.testing.assert_allclose(sc2.objects[0].pose_cam, sc.world_from_cam @ ref.objects[0].pose_cam, atol=1e-9)
    np.testing.assert_allclose(sc2.up_cam, [0, 0, 1])
    np.testing.assert_array_equal(sc2.depth, ref.depth)
    assert sc2.labels is None and sc2.K is None


def test_folder_without_scenes_and_unit_flag(tmp_path: Path) -> None:
    (tmp_path / "gt").mkdir()
    mesh = load_mesh(MODELS / "061_foam_brick" / "nontextured.ply")  # metres
    mesh.export(tmp_path / "gt" / "brick.ply")
    trimesh.creation.box((0.05, 0.05, 0.05)).export(tmp_path / "gt" / "cube.stl")
    ds = FolderDataset(tmp_path, units="m", name="mine")
    assert [(s.dataset, s.scene_id, s.objects[0].object_id, s.objects[0].pose_cam) for s in ds.scenes()] == [
        ("mine", None, "brick", None), ("mine", None, "cube", None)]
    wrong = FolderDataset(tmp_path, units="mm")  # metres declared as mm: 0.08 mm across
    m = wrong.gt_mesh("brick")  # no warning: a row flag naming the likely unit
    assert "gt_size_implausible_suggest_m" in mesh_flags(m, "gt")
    assert mesh_columns(m, "gt")["gt_units"] == "mm"
    np.testing.assert_allclose(m.vertices, mesh.vertices * 1e-3, rtol=1e-6, atol=1e-12)
    with pytest.raises(DatasetError, match="no ground-truth mesh"):
        ds.gt_mesh("mug")
    with pytest.raises(DatasetError, match="no gt/"):
        FolderDataset(tmp_path / "gt")
    bad = {"scenes": [{"scene_id": "a", "objects": [{"object_id": "mug"}]}]}
    (tmp_path / "scenes.json").write_text(json.dumps(bad))
    with pytest.raises(DatasetError, match="'mug'"):
        FolderDataset(tmp_path)
    with pytest.raises(DatasetError, match="units"):
        FolderDataset(tmp_path, units="inch")


def test_folder_recon(folder_root: Path, ycbv: YCBVideo) -> None:
    ds = FolderDataset(folder_root, units="mm")
    sc = next(ds.scenes())
    assert list_models(folder_root) == ["other", "probe"]
    assert list_models(recon_root=folder_root / "recon") == ["other", "probe"]
    rec = FolderRecon(folder_root, "probe", units="mm")
    assert rec.name == "probe" and rec.units == "mm"
    by_id = {o.object_id: o for o in sc.objects}
    gt = ycbv.gt_mesh("004_sugar_box")
    per_scene = rec.reconstruct(sc, by_id["004_sugar_box"], gt)  # scene folder wins over the object file
    np.testing.assert_allclose(per_scene.vertices, gt.vertices * 2.0, rtol=0, atol=2e-6)
    lone = Scene("x", None, [ObjectRecord("004_sugar_box")])
    np.testing.assert_allclose(rec.reconstruct(lone, lone.objects[0], gt).vertices, gt.vertices, rtol=0, atol=1e-6)
    can = rec.reconstruct(sc, by_id["002_master_chef_can"], gt)  # .stl, per-object fallback
    assert 0.1 < np.ptp(can.vertices, axis=0).max() < 0.2
    with pytest.raises(ReconMissing, match="019_pitcher_base"):
        rec.reconstruct(sc, by_id["019_pitcher_base"], gt)
    with pytest.raises(ReconUnreadable):
        rec.reconstruct(sc, by_id["010_potted_meat_can"], gt)
    (folder_root / "recon" / "other" / "empty.obj").write_text("not a mesh\n")  # parses to zero faces
    empty = Scene("x", None, [ObjectRecord("empty")])
    with pytest.raises(ReconUnreadable, match="no vertices or faces"):
        FolderRecon(folder_root, "other").reconstruct(empty, empty.objects[0], gt)
    alias = FolderRecon(None, "probe", units="m", recon_root=folder_root / "recon")  # metres declared: 1000x
    big = alias.reconstruct(sc, by_id["002_master_chef_can"], gt)
    assert "rec_size_implausible_suggest_mm" in mesh_flags(big, "rec")  # a row flag, not a warning
    np.testing.assert_allclose(big.vertices, can.vertices * 1000, rtol=1e-9)
    with pytest.raises(DatasetError, match=r"models found: \['other', 'probe'\]"):
        FolderRecon(folder_root, "missing_model")
