"""Inputs that are wrong: a table-driven corpus of malformed reconstructions, ground truths and
scenes.json files, each with its expected status or error; geometry welding on real textured scans
and a seam-split fixture (exact inertia against trimesh and MuJoCo); units; the status vocabulary of
the README; third-party log noise."""
from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import trimesh

from jaxeval.datasets.base import (
    DatasetError, ObjectRecord, ReconMissing, ReconUnreadable, Scene, load_mesh, weld_geometry,
)
from jaxeval.datasets.folder import FolderDataset, FolderRecon
from jaxeval.validate import (
    STATUSES, check_intrinsics, check_pose, check_up, components, mesh_columns, mesh_flags, mesh_problem,
    pick_units, size_flag,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
MODELS = DATA / "ycb_models"
needs_data = pytest.mark.skipif(not MODELS.is_dir(), reason="needs ../shared/data")


# ----------------------------------------------------------------------------- fixtures

def ramekin() -> trimesh.Trimesh:
    """A closed, consistently wound ramekin (revolved profile, metres): 10 cm across, 5 cm tall."""
    prof = np.array([[0, 0], [0.045, 0], [0.05, 0.005], [0.05, 0.05], [0.044, 0.05], [0.044, 0.008], [0, 0.008]])
    m = trimesh.creation.revolve(prof, sections=48)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    return m


def seam_split(mesh: trimesh.Trimesh, n_sectors: int = 4, n_unused: int = 0) -> trimesh.Trimesh:
    """``mesh`` as a textured scan stores it: every face in a UV chart (angular sector x height band),
    each vertex duplicated once per chart that uses it (seams), plus ``n_unused`` stray vertices.
    Geometrically closed; topologically many open pieces."""
    c = mesh.triangles_center
    sector = np.floor((np.arctan2(c[:, 1], c[:, 0]) + np.pi) / (2 * np.pi) * n_sectors).astype(int) % n_sectors
    band = (c[:, 2] > 0.02).astype(int) + 2 * (np.linalg.norm(c[:, :2], axis=1) < 0.044)
    chart = sector * 4 + band
    corner_chart = np.repeat(chart, 3)
    pairs = np.stack([mesh.faces.reshape(-1), corner_chart], axis=1)
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    v = mesh.vertices[uniq[:, 0]]
    rng = np.random.default_rng(0)
    v = np.concatenate([v, rng.uniform(-0.05, 0.05, (n_unused, 3))])
    return trimesh.Trimesh(v, inv.reshape(-1, 3), process=False)


def write_ply(path: Path, v, f) -> Path:
    """ASCII PLY written by hand (so broken content, NaN or bad indices, reaches the file as is)."""
    v, f = np.asarray(v, float).reshape(-1, 3), np.asarray(f, int).reshape(-1, 3)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
             "property float z", f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(repr(float(x)) for x in row) for row in v] + ["3 " + " ".join(map(str, row)) for row in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_obj(path: Path, v, f) -> Path:
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    path.write_text(text)
    return path


def _box(size=0.08) -> trimesh.Trimesh:
    return trimesh.creation.box((size, size * 0.75, size * 0.5))


def _half_sphere(n_unused: int) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(3, radius=0.05)
    keep = s.triangles_center[:, 2] > 0
    v = np.concatenate([s.vertices, np.random.default_rng(1).uniform(-0.05, 0.05, (n_unused, 3))])
    return trimesh.Trimesh(v, s.faces[keep], process=False)  # the other half's vertices stay unused


def _multi_glb(path: Path) -> Path:
    scene = trimesh.Scene()
    scene.add_geometry(_box(), geom_name="body")
    scene.add_geometry(trimesh.creation.icosphere(2, radius=0.02), geom_name="knob",
                       transform=trimesh.transformations.translation_matrix([0.1, 0, 0]))
    scene.export(path)
    return path


# Reconstruction corpus: (id, make(dir, stem) -> None, units, expected status, reason/flag regex or None)
# The status is what the runner writes: ReconMissing -> missing_recon, ReconUnreadable -> unreadable,
# else validate.mesh_problem, else ok (then the regex is matched against the row flags).
def _w(name, maker):
    return lambda d, stem: maker(d / f"{stem}{name}")


RECON_CORPUS = [
    ("empty_ply", _w(".ply", lambda p: p.write_bytes(b"")), "m", "empty_mesh", "empty file"),
    ("empty_obj", _w(".obj", lambda p: p.write_bytes(b"")), "m", "empty_mesh", "empty file"),
    ("garbage_ply", _w(".ply", lambda p: p.write_bytes(np.random.default_rng(2).bytes(600))), "m", "unreadable",
     "cannot read"),
    ("garbage_obj", _w(".obj", lambda p: p.write_bytes(b"\x00\x17garbage\xff" * 40)), "m", "unreadable",
     "no vertices or faces"),
    ("garbage_glb", _w(".glb", lambda p: p.write_bytes(b"glTF" + bytes(40))), "m", "unreadable", "cannot read"),
    ("nan_vertices", _w(".ply", lambda p: write_ply(p, [[0, 0, np.nan], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
                                                    [[0, 1, 2], [0, 1, 3]])), "m", "nan_vertices", "1 of 4"),
    ("inf_vertices", _w(".obj", lambda p: p.write_text("v 0 0 inf\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")), "m",
     "nan_vertices", "NaN or infinite"),
    ("zero_area_collinear", _w(".obj", lambda p: write_obj(p, [[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]], [[0, 1, 2]])),
     "m", "zero_area", "area is zero"),
    ("zero_area_collapsed", _w(".ply", lambda p: write_ply(p, [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]],
                                                           [[0, 0, 1], [1, 2, 2]])), "m", "zero_area",
     "repeated corners"),
    ("index_out_of_range_ply", _w(".ply", lambda p: write_ply(p, [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]],
                                                              [[0, 1, 2], [0, 1, 7]])), "m", "unreadable",
     "out of range"),
    ("index_out_of_range_obj", _w(".obj", lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")), "m",
     "unreadable", "cannot read"),
    ("point_cloud_ply", _w(".ply", lambda p: trimesh.PointCloud(np.random.default_rng(3).random((50, 3)) * 0.1)
                           .export(p)), "m", "empty_mesh", "50 points and no faces"),
    ("vertices_only_obj", _w(".obj", lambda p: p.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\n")), "m",
     "empty_mesh", "4 points and no faces"),
    ("stl_without_facets", _w(".stl", lambda p: p.write_text("solid x\nendsolid x\n")), "m", "unreadable",
     "no vertices or faces"),
    ("unsupported_xyz", _w(".xyz", lambda p: p.write_text("0 0 0\n0.1 0 0\n0 0.1 0\n")), "m", "unreadable",
     r"unsupported mesh extension \.xyz; supported: \.ply, \.obj"),
    ("unsupported_npz", _w(".npz", lambda p: p.write_bytes(b"PK")), "m", "unreadable",
     r"unsupported mesh extension \.npz"),
    ("sidecar_only", _w(".json", lambda p: p.write_text("{}")), "m", "missing_recon", "looked for"),
    ("no_file", lambda d, stem: None, "m", "missing_recon", "has no reconstruction"),
    ("upper_case_PLY", _w(".PLY", lambda p: _box().export(p, file_type="ply")), "m", "ok", r"^$"),
    ("mixed_case_Obj", _w(".Obj", lambda p: _box().export(p, file_type="obj")), "m", "ok", r"^$"),
    ("glb_several_geometries", _w(".glb", _multi_glb), "m", "ok", r"^rec_components_2$"),
    ("huge_mm_as_m", _w(".ply", lambda p: _box(80.0).export(p)), "m", "ok", r"rec_size_implausible_suggest_mm"),
    ("tiny_m_as_mm", _w(".ply", lambda p: _box(0.08).export(p)), "mm", "ok", r"rec_size_implausible_suggest_m\b"),
    ("cm_as_m", _w(".stl", lambda p: _box(8.0).export(p)), "m", "ok", r"rec_size_implausible_suggest_cm"),
    ("units_auto_cm", _w(".ply", lambda p: _box(8.0).export(p)), "auto", "ok", r"^$"),
    ("unreferenced_vertices", _w(".ply", lambda p: _half_sphere(1250).export(p)), "m", "ok", r"^rec_not_watertight$"),
    ("seam_split_scan", _w(".obj", lambda p: write_obj(p, *(lambda m: (m.vertices, m.faces))(seam_split(ramekin())))),
     "m", "ok", r"^$"),
    ("open_surface", _w(".off", lambda p: trimesh.Trimesh(_box().vertices, _box().faces[:-2]).export(p)), "m",
     "ok", r"^rec_not_watertight$"),
]


def status_of(source, scene: Scene, obj: ObjectRecord, gt) -> tuple[str, str, str]:
    """(status, reason, flags) as the runner derives them from a source and validate.py."""
    try:
        rec = source.reconstruct(scene, obj, gt)
    except ReconMissing as exc:
        return "missing_recon", str(exc), ""
    except ReconUnreadable as exc:
        return "unreadable", str(exc), ""
    bad = mesh_problem(rec)
    if bad:
        return bad[0], bad[1], ""
    return "ok", "", ",".join(mesh_flags(rec, "rec"))


@pytest.fixture(scope="module")
def recon_rows(tmp_path_factory) -> dict[str, tuple[str, str, str, trimesh.Trimesh | None]]:
    """Every corpus entry written into one model folder per unit and read back through FolderRecon."""
    root = tmp_path_factory.mktemp("corpus")
    gt = _box()
    out = {}
    for units in ("m", "mm", "auto"):
        d = root / "recon" / f"model_{units}"
        d.mkdir(parents=True)
        for cid, make, u, _, _ in RECON_CORPUS:
            if u == units:
                make(d, cid)
        src = FolderRecon(root, f"model_{units}", units=units)
        for cid, _, u, _, _ in RECON_CORPUS:
            if u == units:
                scene = Scene("corpus", None, [ObjectRecord(cid)])
                st = status_of(src, scene, scene.objects[0], gt)
                mesh = src.reconstruct(scene, scene.objects[0], gt) if st[0] == "ok" else None
                out[cid] = (*st, mesh)
    return out


@pytest.mark.parametrize("cid,expected,pattern", [(c[0], c[3], c[4]) for c in RECON_CORPUS],
                         ids=[c[0] for c in RECON_CORPUS])
def test_recon_corpus(recon_rows, cid: str, expected: str, pattern: str) -> None:
    status, reason, flags, _ = recon_rows[cid]
    assert status == expected, (cid, status, reason)
    assert status in STATUSES
    text = flags if status == "ok" else reason
    assert re.search(pattern, text), (cid, text)
    if status != "ok":
        assert reason.count("\n") == 0 and len(reason) < 400  # one readable line, said once


def test_recon_corpus_details(recon_rows) -> None:
    assert len(RECON_CORPUS) >= 25
    auto = recon_rows["units_auto_cm"][3]
    assert mesh_columns(auto, "rec")["rec_units"] == "cm" and mesh_columns(auto, "rec")["rec_units_source"] == "auto"
    np.testing.assert_allclose(np.ptp(auto.vertices, axis=0).max(), 0.08, rtol=1e-6)
    half = recon_rows["unreferenced_vertices"][3]  # the unused vertices are gone, not 1250 components
    cols = mesh_columns(half, "rec")
    assert cols["n_rec_vertices_raw"] == len(trimesh.creation.icosphere(3).vertices) + 1250
    assert len(half.vertices) < cols["n_rec_vertices_raw"] and components(half) == 1
    seam = recon_rows["seam_split_scan"][3]
    assert seam.is_watertight and components(seam) == 1 and len(seam.vertices) == len(ramekin().vertices)
    upper = recon_rows["upper_case_PLY"][3]
    assert len(upper.faces) == 12


# ----------------------------------------------------------------------------- ground truths

def _folder(tmp: Path, gt_files: dict[str, object], scenes: dict | None = None) -> Path:
    (tmp / "gt").mkdir(parents=True, exist_ok=True)
    for name, content in gt_files.items():
        p = tmp / "gt" / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            content.export(p)
    if scenes is not None:
        (tmp / "scenes.json").write_text(json.dumps(scenes))
    return tmp


def _gt_status(ds: FolderDataset, oid: str) -> tuple[str, str]:
    """The runner's bad_gt rule: gt_mesh raises or mesh_problem objects."""
    try:
        gt = ds.gt_mesh(oid)
    except Exception as exc:
        return "bad_gt", f"{type(exc).__name__}: {exc}"
    bad = mesh_problem(gt)
    return ("bad_gt", bad[1]) if bad else ("ok", ",".join(mesh_flags(gt, "gt")))


def test_ground_truth_corpus(tmp_path: Path) -> None:
    ds = FolderDataset(_folder(tmp_path, {"good.ply": _box(), "garbage.ply": b"\x01\x02not a ply at all",
                                          "empty.obj": b"", "big.stl": _box(80.0), "nan.obj": b"v 0 0 nan\nv 1 0 0\n"
                                          b"v 0 1 0\nf 1 2 3\n", "gone.xyz": b"0 0 0\n"}))
    assert sorted(ds.object_ids) == ["big", "empty", "garbage", "good", "nan"]  # .xyz is not a gt mesh
    assert _gt_status(ds, "good") == ("ok", "")
    st, why = _gt_status(ds, "garbage")
    assert st == "bad_gt" and "DatasetError" in why and "garbage.ply" in why
    assert _gt_status(ds, "empty") == ("bad_gt", "empty.obj is an empty file (0 bytes)")
    assert _gt_status(ds, "nan")[0] == "bad_gt" and "NaN" in _gt_status(ds, "nan")[1]
    assert _gt_status(ds, "big") == ("ok", "gt_size_implausible_suggest_mm")
    st, why = _gt_status(ds, "missing")
    assert st == "bad_gt" and "no ground-truth mesh for 'missing'" in why
    pose = np.eye(4).tolist()
    with pytest.raises(DatasetError, match=r"names object 'gone' .*unsupported mesh extension \.xyz"):
        FolderDataset(_folder(tmp_path, {}, {"scenes": [{"scene_id": "a", "objects": [
            {"object_id": "gone", "pose": pose}]}]}))
    with pytest.raises(DatasetError, match="no meshes .*unsupported extensions there: .xyz"):
        FolderDataset(_folder(tmp_path / "only_xyz", {"a.xyz": b"0 0 0\n"}))


# ----------------------------------------------------------------------------- scenes.json

def _shear() -> list:
    T = np.eye(4)
    T[:3, :3] = np.array([[1.5, 0.3, 0], [0, 1.5, 0], [0, 0, 1.5]])  # scale x shear, det 3.375
    T[:3, 3] = [0.1, 0, 0.5]
    return T.tolist()


def _pose(t=(0.0, 0.0, 0.5)) -> list:
    T = np.eye(4)
    T[:3, 3] = t
    return T.tolist()


_GOOD_SCENE = {"scene_id": "s0", "objects": [{"object_id": "mug", "pose": _pose()}],
               "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "image_size": [640, 480], "up": [0, -1, 0]}


def _with(**changes) -> dict:
    s = json.loads(json.dumps(_GOOD_SCENE))
    for k, v in changes.items():
        if v is None:
            s.pop(k, None)
        else:
            s[k] = v
    return {"scenes": [s]}


def _obj(**changes) -> list:
    o = {"object_id": "mug", "pose": _pose()}
    o.update(changes)
    return [{k: v for k, v in o.items() if v is not None}]


_NAN_POSE = _pose()
_NAN_POSE[0][3] = float("nan")
_REFLECT = np.diag([1.0, 1.0, -1.0, 1.0]).tolist()
_BAD_ROW = _pose()
_BAD_ROW[3] = [0, 0, 0.1, 1]

# (id, scenes.json content, error regex at construction (or at scenes() when "load:" prefixed))
SCENES_CORPUS = [
    ("sheared_pose_det_3.375", _with(objects=_obj(pose=_shear())),
     r"scene 's0' object 'mug' \(objects\[0\]\) pose: rotation is not orthonormal \(det\(R\) = 3\.375"),
    ("non_finite_pose", _with(objects=_obj(pose=json.loads(json.dumps(_NAN_POSE)))),
     r"object 'mug' .*pose: 1 entries are NaN or infinite"),
    ("reflection_pose", _with(objects=_obj(pose=_REFLECT)), r"object 'mug' .*reflection \(det\(R\) = -1"),
    ("pose_last_row", _with(objects=_obj(pose=_BAD_ROW)), r"last row must be \[0, 0, 0, 1\]"),
    ("pose_3x4", _with(objects=_obj(pose=_pose()[:3])), r"expected shape \(4, 4\), got \(3, 4\)"),
    ("pose_not_numbers", _with(objects=_obj(pose="identity")), r"pose: (not a numeric array|expected shape)"),
    ("missing_pose", _with(objects=_obj(pose=None)), r"object 'mug' \(objects\[0\]\): missing key 'pose'"),
    ("missing_object_id", _with(objects=[{"pose": _pose()}]), r"objects\[0\]: missing key 'object_id'"),
    ("missing_scene_id", {"scenes": [{"objects": []}]}, r"unique string scene_id"),
    ("duplicate_scene_id", {"scenes": [_GOOD_SCENE, _GOOD_SCENE]}, r"unique string scene_id"),
    ("no_scenes_list", {"frames": []}, r'must be \{"scenes": \[...\]\}'),
    ("unknown_object", _with(objects=_obj(object_id="bowl")), r"names object 'bowl' with no mesh"),
    ("bad_units", {**_with(), "units": "furlong"}, r"units: unknown units 'furlong'; expected one of m, cm, mm, auto"),
    ("bad_object_units", {**_with(), "objects": {"mug": {"units": "inch"}}}, r"objects\['mug'\]\.units"),
    ("K_negative_focal", _with(K=[[-500, 0, 320], [0, 500, 240], [0, 0, 1]]), r"K: focal lengths must be positive"),
    ("K_principal_point_outside", _with(K=[[500, 0, 900], [0, 500, 240], [0, 0, 1]]),
     r"principal point \(900, 240\) lies outside the 640x480 image"),
    ("K_not_pinhole", _with(K=[[500, 0, 320], [0, 500, 240], [0, 1, 1]]), r"not a pinhole matrix"),
    ("K_nan", _with(K=[[500, 0, 320], [0, float("nan"), 240], [0, 0, 1]]), r"K: 1 entries are NaN"),
    ("image_size_fractional", _with(image_size=[640.5, 480]), r"two positive integers"),
    ("image_size_zero", _with(image_size=[0, 480]), r"two positive integers"),
    ("image_size_mismatch_depth", _with(image_size=[320, 240], K=None, depth="depth.npy"),
     r"load:depth is \(480, 640\) \(H, W\) but image_size is \(320, 240\)"),
    ("up_zero", _with(up=[0, 0, 0]), r"up: up vector \[0.0, 0.0, 0.0\] has no direction"),
    ("up_nan", _with(up=[0, float("nan"), 1]), r"up: 1 entries are NaN"),
    ("up_wrong_length", _with(up=[0, 1]), r"up: expected shape \(3,\)"),
    ("world_from_cam_sheared", _with(world_from_cam=_shear()), r"world_from_cam: rotation is not orthonormal"),
]


@pytest.mark.parametrize("cid,spec,pattern", SCENES_CORPUS, ids=[c[0] for c in SCENES_CORPUS])
def test_scenes_corpus(tmp_path: Path, cid: str, spec: dict, pattern: str) -> None:
    root = _folder(tmp_path, {"mug.ply": _box()})
    np.save(root / "depth.npy", np.full((480, 640), 0.5, np.float32))
    (root / "scenes.json").write_text(json.dumps(spec).replace("NaN", "NaN"))
    if pattern.startswith("load:"):
        ds = FolderDataset(root)
        with pytest.raises(DatasetError, match=pattern[5:]):
            list(ds.scenes())
    else:
        with pytest.raises(DatasetError, match=pattern):
            FolderDataset(root)


def test_good_scene_and_corpus_size(tmp_path: Path) -> None:
    assert len(RECON_CORPUS) + len(SCENES_CORPUS) >= 50
    root = _folder(tmp_path, {"mug.ply": _box()}, _with(up=[0, -2, 0]))
    sc = next(FolderDataset(root).scenes())
    np.testing.assert_allclose(sc.up_cam, [0, -1, 0])
    assert sc.image_size == (640, 480) and sc.objects[0].pose_cam[2, 3] == 0.5


def test_sheared_pose_is_what_the_issue_saw() -> None:
    """The corpus pose is the issue's: det 3.375, the placed gt would be a scaled, sheared copy."""
    assert np.isclose(np.linalg.det(np.asarray(_shear())[:3, :3]), 3.375)
    assert check_pose(_pose(), "p") is not None
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(4).random(3))
    R[:3, :3] += 1e-5  # float noise as stored poses have it
    check_pose(R, "noisy but rigid")
    np.testing.assert_allclose(check_up([0, 0, 5], "u"), [0, 0, 1])
    check_intrinsics(np.array([[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]]), (640, 480), "ycbv")


# ----------------------------------------------------------------------------- ycbv and bop loaders

@needs_data
def test_ycbv_meta_pose_validated(tmp_path: Path) -> None:
    from jaxeval.datasets.ycbv import YCBVideo

    src = DATA / "ycbv_frames"
    frame = sorted(src.glob("*-meta.mat"))[0].name[: -len("-meta.mat")]
    for suffix in ("color.png", "depth.png", "label.png"):
        (tmp_path / f"{frame}-{suffix}").symlink_to(src / f"{frame}-{suffix}")
    meta = {k: v for k, v in scipy.io.loadmat(src / f"{frame}-meta.mat").items() if not k.startswith("__")}
    meta["poses"] = np.array(meta["poses"], np.float64)
    meta["poses"][:3, :3, 1] *= 1.5  # the second object scaled: det 3.375
    scipy.io.savemat(tmp_path / f"{frame}-meta.mat", meta)
    ds = YCBVideo(tmp_path, MODELS, visib_fract=False)
    name = YCBV_name(int(np.asarray(meta["cls_indexes"]).ravel()[1]))
    with pytest.raises(DatasetError, match=rf"frame {frame} object {name} \(poses\[:, :, 1\]\).*det\(R\) = 3\.375"):
        ds.load_scene(frame)
    meta["poses"][:3, :3, 1] /= 1.5
    meta["intrinsic_matrix"] = np.array(meta["intrinsic_matrix"], np.float64)
    meta["intrinsic_matrix"][0, 2] = 2000.0
    scipy.io.savemat(tmp_path / f"{frame}-meta.mat", meta)
    with pytest.raises(DatasetError, match=r"intrinsic_matrix: principal point \(2000"):
        ds.load_scene(frame)


def YCBV_name(c: int) -> str:
    from jaxeval.datasets.ycbv import YCBV_CLASSES

    return YCBV_CLASSES[c - 1]


def _bop_root(tmp: Path, R: list, K: list) -> Path:
    sdir = tmp / "test" / "000001"
    (sdir / "depth").mkdir(parents=True)
    (tmp / "models").mkdir()
    (_box() .apply_scale(1000.0)).export(tmp / "models" / "obj_000002.ply")
    (sdir / "scene_gt.json").write_text(json.dumps({"3": [{"obj_id": 2, "cam_R_m2c": R,
                                                            "cam_t_m2c": [0, 0, 500]}]}))
    (sdir / "scene_camera.json").write_text(json.dumps({"3": {"cam_K": K, "depth_scale": 1.0}}))
    return tmp


def test_bop_pose_and_camera_validated(tmp_path: Path) -> None:
    from jaxeval.datasets.bop import BOP

    good_K = [500, 0, 320, 0, 500, 240, 0, 0, 1]
    sheared = (np.array(_shear())[:3, :3]).reshape(-1).tolist()
    with pytest.raises(DatasetError, match=r"BOP scene 000001/000003 object obj_000002 \(scene_gt\.json image 3 gt 0\)"
                                           r": rotation is not orthonormal \(det\(R\) = 3\.375"):
        list(BOP(_bop_root(tmp_path / "a", sheared, good_K)).scenes())
    with pytest.raises(DatasetError, match=r"cam_K: focal lengths must be positive"):
        list(BOP(_bop_root(tmp_path / "b", np.eye(3).reshape(-1).tolist(), [0, 0, 320, 0, 500, 240, 0, 0, 1])).scenes())
    sc = next(BOP(_bop_root(tmp_path / "c", np.eye(3).reshape(-1).tolist(), good_K)).scenes())
    assert sc.objects[0].pose_cam[2, 3] == pytest.approx(0.5)


# ----------------------------------------------------------------------------- welding

def test_weld_ramekin_fixture_exact_inertia() -> None:
    """A textured scan with UV seams welds into one watertight component whose mass and inertia are
    those of the closed original, by trimesh (divergence theorem) and by MuJoCo's exact mesh inertia."""
    import mujoco

    from jaxeval.physics.mjx_model import SimConfig, build_mjmodel, mass_model

    closed = ramekin()
    scan = seam_split(closed, n_sectors=6, n_unused=40)
    assert not scan.is_watertight and components(scan) > 10  # as loaded before: many open pieces
    v, f, info = weld_geometry(scan.vertices, scan.faces)
    welded = trimesh.Trimesh(v, f, process=False)
    assert info["welded"] and info["unreferenced"] == 40 and info["degenerate_dropped"] == 0
    assert welded.is_watertight and welded.is_winding_consistent and components(welded) == 1
    assert len(welded.vertices) == len(closed.vertices) and len(welded.faces) == len(closed.faces)
    ref, got = closed.mass_properties, welded.mass_properties
    assert got.volume == pytest.approx(ref.volume, rel=1e-12)
    np.testing.assert_allclose(got.inertia, ref.inertia, rtol=0, atol=1e-12 * np.abs(ref.inertia).max())
    cfg = SimConfig()
    mm = mass_model(welded, cfg)
    assert not mm.explicit and mm.flags == []  # the exact path, not the voxel fill
    assert mass_model(scan, cfg).flags[0] == "d3_mass_not_watertight"  # what the unwelded scan got
    model = build_mjmodel(mm, cfg)
    assert isinstance(model, mujoco.MjModel)
    assert model.body_mass[1] == pytest.approx(ref.volume * cfg.density, rel=1e-6)
    principal = np.sort(np.linalg.eigvalsh(ref.inertia * cfg.density))
    np.testing.assert_allclose(np.sort(model.body_inertia[1]), principal, rtol=1e-5)
    np.testing.assert_allclose(model.body_ipos[1], ref.center_mass, atol=1e-9)


def test_weld_leaves_closed_and_coincident_vertices_alone() -> None:
    """Nothing to weld: bit-identical. Two closed boxes touching along an edge (coincident vertices,
    the pinch of the known trap) stay two manifold pieces: a plain position merge would make edges
    of four faces."""
    box = _box()
    v, f, info = weld_geometry(box.vertices, box.faces)
    assert not info["welded"] and v.tobytes() == np.asarray(box.vertices, float).tobytes()
    a = trimesh.creation.box((1.0, 1.0, 1.0))
    b = a.copy().apply_translation([1.0, 1.0, 0.0])  # shares the edge x = y = 0.5
    both = trimesh.util.concatenate([a, b])
    v, f, info = weld_geometry(both.vertices, both.faces)
    assert info["merged"] == 0
    u, inv = np.unique(both.vertices, axis=0, return_inverse=True)
    plain = trimesh.Trimesh(u, inv.reshape(-1)[both.faces], process=False)
    assert not plain.is_watertight and trimesh.Trimesh(v, f, process=False).is_watertight


@needs_data
@pytest.mark.parametrize("name", ["006_mustard_bottle", "035_power_drill", "025_mug"])
def test_weld_real_textured_obj(name: str) -> None:
    """The YCB textured OBJs (split along UV seams) weld towards the shipped watertight PLY; the PLY
    itself (with coincident pinch vertices) loads as shipped."""
    ply = load_mesh(MODELS / name / "nontextured.ply")
    raw = trimesh.load(MODELS / name / "nontextured.ply", force="mesh", process=False)
    assert ply.metadata["weld"]["welded"] is False and ply.is_watertight
    assert np.asarray(ply.faces).tobytes() == np.asarray(raw.faces, np.int64).tobytes()
    obj = load_mesh(MODELS / name / "textured.obj")
    raw_obj = trimesh.load(MODELS / name / "textured.obj", force="mesh", process=False)
    assert not raw_obj.is_watertight
    cols = mesh_columns(obj, "gt")
    assert cols["n_gt_vertices_raw"] == len(raw_obj.vertices) > len(obj.vertices)
    assert cols["n_gt_faces_raw"] == len(obj.faces) == len(raw_obj.faces)
    _, counts = np.unique(np.sort(obj.edges, axis=1), axis=0, return_counts=True)
    assert counts.max() <= 2  # never the trap's non-manifold edges
    # the mug's seams run through zero-area slivers at its pinch points (_stitch_slivers)
    assert obj.is_watertight and obj.is_winding_consistent and components(obj) == 1
    assert len(obj.vertices) == len(ply.vertices) and obj.metadata["weld"]["degenerate_dropped"] == 0
    assert obj.volume == pytest.approx(ply.volume, rel=1e-7)  # the OBJ prints 6 decimals
    np.testing.assert_allclose(obj.mass_properties.inertia, ply.mass_properties.inertia,
                               rtol=0, atol=1e-7 * np.abs(ply.mass_properties.inertia).max())


# ----------------------------------------------------------------------------- units

def test_pick_units_and_size_flag_known_answers() -> None:
    assert [pick_units(e) for e in (0.005, 0.2, 0.99, 1.5, 17.5, 30.0, 40.0, 175.0, 2500.0, 1e6, 0.0)] == [
        "m", "m", "m", "cm", "cm", "cm", "mm", "mm", "mm", None, None]
    box = _box(0.175)
    assert size_flag(box, "m", "gt") is None
    assert size_flag(box.copy().apply_scale(100), "m", "gt") == "gt_size_implausible_suggest_cm"
    assert size_flag(box.copy().apply_scale(1000), "m", "rec") == "rec_size_implausible_suggest_mm"
    assert size_flag(box.copy().apply_scale(1e-3), "mm", "gt") == "gt_size_implausible_suggest_m"
    assert size_flag(box.copy().apply_scale(1e7), "m", "gt") == "gt_size_implausible"


def test_units_per_dataset_object_and_file(tmp_path: Path) -> None:
    """A cm dataset read without units: flagged rows naming cm; with units in scenes.json, per object,
    per model and per file, or auto, correct metres and the choice recorded."""
    cm_box = _box(8.0)  # an 8 cm box written in cm
    mm_box = _box(80.0)
    scenes = {"scenes": [{"scene_id": "s", "objects": [{"object_id": "a", "pose": _pose((0, 0, 50))},
                                                        {"object_id": "b", "pose": _pose((10, 0, 50))}]}]}
    root = _folder(tmp_path, {"a.ply": cm_box, "b.ply": mm_box}, scenes)
    ds = FolderDataset(root)  # forgotten units: flags, not silence
    assert _gt_status(ds, "a") == ("ok", "gt_size_implausible_suggest_cm")
    assert _gt_status(ds, "b") == ("ok", "gt_size_implausible_suggest_mm")
    (root / "scenes.json").write_text(json.dumps({**scenes, "units": "cm", "objects": {"b": {"units": "mm"}}}))
    ds = FolderDataset(root, units="m")
    for oid in "ab":
        assert _gt_status(ds, oid) == ("ok", "")
        assert np.ptp(ds.gt_mesh(oid).vertices, axis=0).max() == pytest.approx(0.08)
    assert mesh_columns(ds.gt_mesh("a"), "gt")["gt_units_source"] == "scenes.json"
    assert mesh_columns(ds.gt_mesh("b"), "gt") == {"n_gt_vertices_raw": 8, "n_gt_faces_raw": 12, "gt_units": "mm",
                                                   "gt_units_source": "scenes.json objects"}
    sc = next(ds.scenes())
    assert sc.objects[1].pose_cam[0, 3] == pytest.approx(0.1) and sc.objects[1].pose_cam[2, 3] == pytest.approx(0.5)
    (root / "scenes.json").write_text(json.dumps(scenes))
    auto = FolderDataset(root, units="auto")
    assert [auto.gt_mesh(o).metadata["units"] for o in "ab"] == ["cm", "mm"]
    assert next(auto.scenes()).objects[0].pose_cam[2, 3] == pytest.approx(0.5) and auto.units_chosen == "cm"
    # reconstructions: model.json (model level and per file)
    d = root / "recon" / "net" / "s"
    d.mkdir(parents=True)
    mm_box.export(d / "a.ply")
    cm_box.export(d / "b.ply")
    (root / "recon" / "net" / "model.json").write_text(json.dumps({"units": "mm", "files": {"s/b.ply": {"units": "cm"}}}))
    rec = FolderRecon(root, "net", units="m")
    for obj in sc.objects:
        m = rec.reconstruct(sc, obj, None)
        assert np.ptp(m.vertices, axis=0).max() == pytest.approx(0.08) and size_flag(m, m.metadata["units"], "rec") is None
    assert rec.reconstruct(sc, sc.objects[1], None).metadata["units_source"] == "model.json files"
    (root / "recon" / "net" / "model.json").write_text(json.dumps({"units": "yard"}))
    with pytest.raises(DatasetError, match=r"model\.json units: unknown units 'yard'"):
        FolderRecon(root, "net")


# ----------------------------------------------------------------------------- status vocabulary

def _readme_statuses() -> list[str]:
    text = (ROOT / "README.md").read_text()
    table = text[text.index("| `status` | meaning |"):]
    rows = []
    for line in table.splitlines()[2:]:
        if not line.startswith("|"):
            break
        rows.append(line.split("|")[1])
    return [s for cell in rows for s in re.findall(r"`([a-z_]+)`", cell)]


def _emitted_statuses() -> set[str]:
    """String literals the code writes as a row status: the status argument of the row builders'
    ``row(...)``/``_row(...)`` calls (a ``getattr`` default included) and of ``validate.status(...)``
    (which ``mesh_problem`` returns through)."""
    found: set[str] = set()

    def strings(node) -> list[str]:
        return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)]

    for path in sorted((ROOT / "jaxeval").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                fn = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
                if fn in ("_row", "row") and len(node.args) >= 2:
                    arg = node.args[1]
                    if isinstance(arg, ast.Call) and getattr(arg.func, "id", "") == "getattr":
                        arg = arg.args[2] if len(arg.args) > 2 else ast.Constant(None)  # the default only
                    found.update(strings(arg))
                if fn == "status" and node.args and path.name == "validate.py":
                    found.update(strings(node.args[0]))
                if fn in ("_row", "row"):
                    for kw in node.keywords:
                        if kw.arg == "status":
                            found.update(strings(kw.value))
    return found


def test_readme_status_table_is_the_vocabulary() -> None:
    assert _readme_statuses() == list(STATUSES)
    emitted = _emitted_statuses()
    assert {"ok", "missing_recon", "unreadable", "zero_area", "empty_mesh"} <= emitted
    assert emitted <= set(STATUSES), emitted - set(STATUSES)
    from jaxeval.validate import status

    with pytest.raises(ValueError, match="unknown status"):
        status("missing")


# ----------------------------------------------------------------------------- third-party noise

_NOISE_SCRIPT = r"""
import logging, sys, io
buf = io.StringIO()
logging.basicConfig(level=logging.INFO, stream=buf, format="%(name)s %(message)s")
if sys.argv[1] == "quiet":
    from jaxeval.logs import quiet_third_party
    quiet_third_party()
import jax
jax.devices()
import mujoco
from mujoco import mjx
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
mjx.put_model(m)
logging.getLogger("jax._src.xla_bridge").info("control jax info")
logging.info("control root info")
print("control print")
sys.stdout.write(buf.getvalue())
"""


@pytest.mark.parametrize("mode", ["quiet", "loud"])
def test_quiet_third_party(mode: str) -> None:
    env = {**os.environ, "JAX_PLATFORMS": "", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", _NOISE_SCRIPT, mode], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=120)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text
    for control in ("control jax info", "control root info", "control print"):
        assert control in text  # nothing else is muted
    noise = ["Unable to initialize backend 'tpu'", "Failed to import warp", "Using JAX default device"]
    if mode == "quiet":
        assert not [n for n in noise if n in text], text
    else:  # the messages exist without the filters (so the quiet run shows the filters work)
        assert [n for n in noise if n in text] == noise, text


# ----------------------------------------------------------------------------- runner integration

def test_runner_rows_from_the_loaders(tmp_path: Path) -> None:
    """The runner's load step (``jaxeval.prepare.Preparer.load``) on the loaders: statuses and flags
    as the corpus says (a cm dataset without units is a flagged row naming cm)."""
    from jaxeval import prepare
    from jaxeval.plugin import WorkItem

    if getattr(prepare, "mesh_flags", None) is not mesh_flags:
        pytest.skip("the runner does not use jaxeval.validate yet")
    scenes = {"scenes": [{"scene_id": "s", "objects": [{"object_id": o, "pose": _pose((0.1 * i, 0, 50))}
                                                        for i, o in enumerate(("a", "b", "c"))]}]}
    root = _folder(tmp_path, {"a.ply": _box(8.0), "b.ply": _box(8.0), "c.ply": _box(8.0)}, scenes)  # cm, unsaid
    d = root / "recon" / "net" / "s"
    d.mkdir(parents=True)
    _box(0.08).export(d / "a.PLY")
    (d / "b.xyz").write_text("0 0 0\n")
    (d / "c.obj").write_bytes(b"")
    ds, src = FolderDataset(root), FolderRecon(root, "net")
    prep = prepare.Preparer(ds, None)
    got = [prep.load(WorkItem(src, sc, o)) for sc in ds.scenes() for o in sc.objects]
    gt, rec, flags = got[0]
    assert "gt_size_implausible_suggest_cm" in flags and mesh_columns(rec, "rec")["n_rec_faces_raw"] == 12
    assert got[1]["status"] == "unreadable" and got[1]["reason"].startswith("unsupported mesh extension .xyz")
    assert got[2]["status"] == "empty_mesh" and "empty file" in got[2]["reason"]


def test_units_summary_lines() -> None:
    import pandas as pd

    from jaxeval.validate import units_summary

    df = pd.DataFrame([
        {"model": "net", "object_id": "a", "flags": "gt_size_implausible_suggest_cm,rec_not_watertight", "gt_units": "m"},
        {"model": "net2", "object_id": "a", "flags": "gt_size_implausible_suggest_cm", "gt_units": "m"},
        {"model": "net", "object_id": "b", "flags": "rec_size_implausible_suggest_mm", "rec_units": "m"},
        {"model": "net", "object_id": "c", "flags": "", "gt_units": "m"}])
    text = units_summary(df)
    assert text.count("ground truth `a`") == 1 and "probably cm" in text
    assert "model `net` reconstruction of `b`: implausible size under units=m; probably mm" in text
    assert units_summary(df.iloc[3:]) == ""
