"""The adapter harness: protocol validation, honest timing, the resumable reconstruct step and the
depth-extrusion baseline on real YCB-Video frames, on the embedded synthetic scenes and on an
analytic cylinder (a known answer). References: scipy cKDTree Chamfer, trimesh volumes, numpy
ray casting, all independent of the code under test."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from scipy.spatial import cKDTree

from jaxeval.adapters.baseline import DepthExtrusion, grid_sheet, sweep_solid
from jaxeval.adapters.protocol import (AdapterLoadError, AdapterOutputError, Reconstruction, View, load_adapter,
                                       validate_output, view_from_scene)
from jaxeval.adapters.source import AdapterCallFailed, AdapterSource, sources_from_config
from jaxeval.adapters.timing import (Timer, TimingLogError, read_timing_log, scene_times, timing_frame,
                                     write_timing_log)
from jaxeval.datasets.base import ObjectRecord, ReconMissing, Scene

MiB = 1 << 20


def _view(n_obj: int = 2, scene_id: str = "s0", size=(64, 48)) -> View:
    w, h = size
    labels = np.zeros((h, w), np.int32)
    for i in range(n_obj):
        labels[10:20, 5 + 15 * i:15 + 15 * i] = i + 1
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    return View(rgb=np.zeros((h, w, 3), np.uint8), depth=np.full((h, w), 0.5, np.float32), labels=labels, K=K,
                image_size=(w, h), object_ids=[f"o{i}" for i in range(n_obj)], dataset="t", scene_id=scene_id)


def _scene(view: View) -> Scene:
    return Scene(view.dataset, view.scene_id, [ObjectRecord(o, np.eye(4)) for o in view.object_ids], K=view.K,
                 image_size=view.image_size, depth=view.depth, labels=view.labels)


class SlowAdapter:
    """Sleeps ``sleep`` s holding a touched ``alloc``-byte numpy array; the first call also sleeps
    ``first_extra`` s (like a compilation); ``fail_on`` scene ids raise."""

    def __init__(self, sleep=0.3, alloc=256 * MiB, first_extra=0.6, fail_on=()):
        self.sleep, self.alloc, self.first_extra, self.fail_on = sleep, alloc, first_extra, set(fail_on)
        self.calls = 0
        self.inner: list[float] = []

    def __call__(self, view: View):
        t0 = time.perf_counter()
        self.calls += 1
        if view.scene_id in self.fail_on:
            raise RuntimeError(f"boom in {view.scene_id}")
        block = np.ones(self.alloc // 8)  # allocated and touched: resident
        time.sleep(self.sleep + (self.first_extra if self.calls == 1 else 0.0))
        block[-1] = 2.0
        del block
        self.inner.append(time.perf_counter() - t0)  # what the call itself took (sleep + allocation)
        return {oid: trimesh.creation.box((0.05, 0.05, 0.05)) for oid in view.object_ids}


# ----------------------------------------------------------------------------- timing

def test_slow_adapter_times_memory_and_warmup():
    ad = SlowAdapter(sleep=0.3, alloc=256 * MiB, first_extra=0.6)
    timer = Timer("slow", warmup=1, interval=0.002)
    out, err, row = timer.call(ad, _view())
    assert err is None and set(out) == {"o0", "o1"}
    warm, timed = timer.rows
    assert warm["warmup"] and not timed["warmup"] and ad.calls == 2
    assert warm["wall_s"] >= 0.9 - 0.02  # the compile-like first call ...
    assert timed["wall_s"] >= 0.3  # ... is not in the timed one, which took the sleep plus the allocation
    assert timed["wall_s"] < 0.3 + 0.6  # (paging in 256 MiB on a busy 2-core box: up to ~0.4 s)
    assert 0 <= timed["wall_s"] - ad.inner[1] < 0.05  # the harness adds almost nothing
    assert timed["host_rss_peak_bytes"] - timed["host_rss_start_bytes"] >= 0.9 * 256 * MiB
    assert timed["host_rss_peak_bytes"] > 256 * MiB
    st = scene_times(timing_frame(timer.rows)).iloc[0]
    assert st["n_warmup"] == 1 and st["n_calls"] == 1 and st["scene_s"] == pytest.approx(timed["wall_s"])
    assert st["object_s"] == pytest.approx(timed["wall_s"] / 2)
    # a second timed call has no warm-up
    timer.call(ad, _view(scene_id="s1"))
    assert [r["warmup"] for r in timer.rows] == [True, False, False]


def test_jax_outputs_are_synchronised_before_the_clock_stops():
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: jnp.linalg.matrix_power(x, 64))
    x = jnp.eye(256) * 1.0001
    f(x).block_until_ready()

    def adapter(view):
        v = f(x)  # asynchronous dispatch: returns before the work is done
        return {"o0": (np.asarray([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]])), "_arr": v}

    timer = Timer("jax", warmup=0)
    out, err, row = timer.call(adapter, _view(1))
    assert err is None and row["status"] == "ok"
    assert out["_arr"].is_ready()


def test_failing_call_becomes_a_failed_row_and_the_run_goes_on():
    ad = SlowAdapter(sleep=0.0, alloc=8, first_extra=0.0, fail_on={"bad"})
    src = AdapterSource(ad, "flaky", warmup=0)
    views = [_view(scene_id=s) for s in ("a", "bad", "c")]
    got = {}
    for v in views:
        sc = _scene(v)
        try:
            got[v.scene_id] = [src.reconstruct(sc, o, None) for o in sc.objects]
        except AdapterCallFailed as exc:
            got[v.scene_id] = str(exc)
    assert len(got["a"]) == 2 and len(got["c"]) == 2
    assert "RuntimeError: boom in bad" in got["bad"]
    rows = src.timing_rows()
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert rows[1]["reason"] == "RuntimeError: boom in bad"
    assert src.scene_timing(_scene(views[1]))["status"] == "failed"


def test_invalid_output_is_a_failed_row_and_missing_objects_are_missing():
    def bad(view):
        return {"o0": (np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))}

    src = AdapterSource(bad, "nan", warmup=0)
    sc = _scene(_view())
    with pytest.raises(AdapterCallFailed, match="NaN"):
        src.reconstruct(sc, sc.objects[0], None)
    assert src.timing_rows()[0]["status"] == "failed" and "invalid output" in src.timing_rows()[0]["reason"]

    def partial(view):
        return {"o1": trimesh.creation.box((0.1, 0.1, 0.1))}

    src = AdapterSource(partial, "partial", warmup=0)
    with pytest.raises(ReconMissing):
        src.reconstruct(sc, sc.objects[0], None)
    assert len(src.reconstruct(sc, sc.objects[1], None).faces) == 12


def test_per_object_mode_times_each_object():
    seen = []

    def one(view):
        seen.append((view.object_ids, int(view.labels.max())))
        time.sleep(0.05)
        return {view.object_ids[0]: trimesh.creation.icosphere(1, 0.02)}

    src = AdapterSource(one, "per_obj", per_object=True, warmup=0)
    sc = _scene(_view(3))
    meshes = [src.reconstruct(sc, o, None) for o in sc.objects]
    assert len(meshes) == 3 and seen == [(["o0"], 1), (["o1"], 1), (["o2"], 1)]
    st = src.scene_timing(sc)
    assert st["n_objects"] == 3 and st["n_calls"] == 3 and st["scene_s"] >= 0.15


# ----------------------------------------------------------------------------- protocol

def test_validate_output_forms_and_errors():
    v = _view()
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    T = np.eye(4)
    T[:3, 3] = [0, 0, 0.5]
    rec = validate_output({"o0": (box, T), "o1": {"vertices": box.vertices, "faces": box.faces}}, v)
    assert set(rec.meshes) == {"o0", "o1"} and set(rec.poses) == {"o0"}
    assert np.allclose(rec.mesh("o0").metadata["pose_cam"], T) and "pose_cam" not in rec.mesh("o1").metadata
    with pytest.raises(AdapterOutputError, match="not in the view"):
        validate_output({"zz": box}, v)
    S = T.copy()
    S[:3, :3] *= 2
    with pytest.raises(AdapterOutputError, match="not rigid"):
        validate_output({"o0": (box, S)}, v)
    with pytest.raises(AdapterOutputError, match="face indices"):
        validate_output({"o0": (box.vertices, box.faces + 100)}, v)
    with pytest.raises(AdapterOutputError, match="None"):
        validate_output(None, v)
    with pytest.raises(AdapterOutputError, match="unsupported"):
        validate_output(3.0, v)


def test_scene_mesh_is_split_by_the_masks():
    v = _view()
    parts = []
    for i in range(2):  # a small sphere in front of each object's mask centre, plus one stray
        u, r = 10 + 15 * i, 15
        c = np.array([(u - v.K[0, 2]) / v.K[0, 0] * 0.5, (r - v.K[1, 2]) / v.K[1, 1] * 0.5, 0.5])
        parts.append(trimesh.creation.icosphere(1, 0.003).apply_translation(c))
    parts.append(trimesh.creation.icosphere(1, 0.003).apply_translation([0.2, 0.15, 0.5]))  # over background
    rec = validate_output(trimesh.util.concatenate(parts), v)
    assert set(rec.meshes) == {"o0", "o1"} and rec.dropped_components == 1
    assert np.allclose(rec.poses["o0"], np.eye(4))


def test_load_adapter():
    ad = load_adapter("jaxeval.adapters.baseline:DepthExtrusion", {"max_pixels": 500})
    assert isinstance(ad, DepthExtrusion) and ad.max_pixels == 500
    assert callable(load_adapter("jaxeval.adapters.baseline.baseline"))
    with pytest.raises(AdapterLoadError, match="cannot import"):
        load_adapter("no_such_pkg.mod:Thing")
    with pytest.raises(AdapterLoadError, match="no attribute"):
        load_adapter("jaxeval.adapters.baseline:Nope")
    (src,) = sources_from_config({"kind": "adapter", "target": "jaxeval.adapters.baseline:baseline"})
    assert src.name == "baseline"
    from jaxeval.errors import DatasetError
    from jaxeval.sources import build_sources

    (src,) = build_sources({"kind": "baseline", "name": "b2", "params": {"max_pixels": 800}}, {})
    assert src.name == "b2" and src.adapter.max_pixels == 800
    assert "800" in src.content_key(None, None)
    both = build_sources({"kind": "probes", "names": ["oracle"], "also": [{"kind": "baseline"}]}, {})
    assert [s.name for s in both] == ["oracle", "baseline"]
    with pytest.raises(DatasetError, match="bad baseline params"):
        build_sources({"kind": "baseline", "params": {"nope": 1}}, {})
    with pytest.raises(DatasetError, match="cannot import"):
        build_sources({"kind": "adapter", "target": "nope.nope:X"}, {})


# ----------------------------------------------------------------------------- timing logs

def test_timing_log_round_trip(tmp_path):
    rows = [{"model": "m", "dataset": "ycbv", "scene_id": "000001", "object_id": None, "warmup": True,
             "status": "ok", "reason": "", "wall_s": 3.5, "n_objects": 3, "host_rss_peak_bytes": 10 ** 9,
             "device_mem_peak_bytes": 5 * 10 ** 9},
            {"model": "m", "dataset": "ycbv", "scene_id": "000001", "object_id": None, "warmup": False,
             "status": "ok", "reason": "", "wall_s": 1.25, "n_objects": 3, "host_rss_peak_bytes": 10 ** 9,
             "device_mem_peak_bytes": 6 * 10 ** 9},
            {"model": "m", "dataset": "ycbv", "scene_id": "0048/000002", "object_id": "025_mug", "warmup": False,
             "status": "failed", "reason": "CUDA OOM, really", "wall_s": 0.5, "n_objects": 1}]
    ref = timing_frame(rows)
    cols = ["model", "dataset", "scene_id", "object_id", "warmup", "status", "reason", "wall_s", "n_objects",
            "host_rss_peak_bytes", "device_mem_peak_bytes"]
    for ext in ("csv", "json", "parquet"):
        back = read_timing_log(write_timing_log(rows, tmp_path / f"t.{ext}"))
        pd.testing.assert_frame_equal(back[cols], ref[cols], check_dtype=False)
    st = scene_times(ref).set_index("scene_id")
    assert st.loc["000001", "scene_s"] == 1.25 and st.loc["000001", "n_warmup"] == 1
    assert st.loc["0048/000002", "status"] == "failed" and "OOM" in st.loc["0048/000002", "reason"]
    # a minimal hand-written CSV (only the required columns): scene ids stay strings
    (tmp_path / "min.csv").write_text("model,scene_id,wall_s\ntriposr,000001,0.8\ntriposr,000002,1.1\n")
    got = read_timing_log(tmp_path / "min.csv")
    assert list(got["scene_id"]) == ["000001", "000002"] and list(got["status"]) == ["ok", "ok"]
    assert not got["warmup"].any()


@pytest.mark.parametrize("text, match", [
    ("model,scene_id\nm,1\n", r"missing required column\(s\) \['wall_s'\]"),
    ("model,scene_id,wall_s\nm,1,0.5\nm,2,-1\n", "row 2: wall_s=.* finite number >= 0"),
    ("model,scene_id,wall_s\nm,1,fast\n", "row 1: wall_s='fast' is not a number"),
    ("model,scene_id,wall_s,status\nm,1,0.5,crashed\n", "status='crashed' must be 'ok' or 'failed'"),
    ("model,scene_id,wall_s,warmup\nm,1,0.5,maybe\n", "warmup='maybe' is not a boolean"),
    ("model,scene_id,wall_s\n,1,0.5\n", "row 1: model is empty"),
])
def test_malformed_timing_logs_give_clear_errors(tmp_path, text, match):
    p = tmp_path / "log.csv"
    p.write_text(text)
    with pytest.raises(TimingLogError, match=match):
        read_timing_log(p)


def test_malformed_json_log(tmp_path):
    p = tmp_path / "log.json"
    p.write_text(json.dumps({"runs": []}))
    with pytest.raises(TimingLogError, match="list of records"):
        read_timing_log(p)
    p.write_text("{not json")
    with pytest.raises(TimingLogError, match="unreadable"):
        read_timing_log(p)
    with pytest.raises(TimingLogError, match="does not exist"):
        read_timing_log(tmp_path / "nope.csv")


# ----------------------------------------------------------------------------- reconstruct step

class _Frames:
    """A tiny dataset of synthetic views (for the reconstruct step)."""

    name = "t"

    def __init__(self, ids):
        self.ids = ids

    def scenes(self):
        for s in self.ids:
            yield _scene(_view(scene_id=s))


def test_reconstruct_step_is_resumable_and_survives_crashes(tmp_path):
    from jaxeval.datasets.folder import FolderRecon
    from jaxeval.reconstruct import reconstruct_dataset

    ds = _Frames(["a", "bad", "c"])
    src = AdapterSource(SlowAdapter(sleep=0.01, alloc=8, first_extra=0.0, fail_on={"bad"}), "m", warmup=1)
    got = reconstruct_dataset(ds, src, tmp_path)
    assert (got["done"], got["failed"], got["objects"]) == (2, 1, 4)
    base = tmp_path / "recon" / "m"
    assert (base / "a" / ".done").is_file() and not (base / "bad" / ".done").exists()
    log = read_timing_log(base / "timing.parquet")
    timed = log[~log["warmup"]]
    assert list(timed["status"]) == ["ok", "failed", "ok"]
    assert timed.iloc[1]["reason"] == "RuntimeError: boom in bad" and log["warmup"].sum() == 1
    # the folder layout evaluation reads
    fr = FolderRecon(None, "m", recon_root=tmp_path / "recon")
    sc = _scene(_view(scene_id="a"))
    assert len(fr.reconstruct(sc, sc.objects[0], None).faces) == 12
    # resume with a fixed model: finished scenes skipped, the failed one retried, old rows replaced
    fixed = SlowAdapter(sleep=0.01, alloc=8, first_extra=0.0)
    got = reconstruct_dataset(ds, AdapterSource(fixed, "m", warmup=0), tmp_path)
    assert (got["done"], got["skipped"], got["failed"]) == (1, 2, 0) and fixed.calls == 1
    log = read_timing_log(base / "timing.parquet")
    st = scene_times(log).set_index("scene_id")
    assert (st["status"] == "ok").all() and set(st.index) == {"a", "bad", "c"}


def test_reconstruct_cli_errors():
    from jaxeval.reconstruct import main

    assert main(["--out", "/tmp/unused_jaxeval", "--quiet", "model=probes"]) == 2
    assert main(["--out", "/tmp/unused_jaxeval", "--quiet", "model=adapter", "model.target=nope.mod:X"]) == 2


# ----------------------------------------------------------------------------- the baseline: known answers

def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _placed(m: trimesh.Trimesh) -> trimesh.Trimesh:
    out = m.copy()
    out.apply_transform(m.metadata["pose_cam"])
    return out


def _check_solid(m: trimesh.Trimesh) -> None:
    assert m.is_watertight and m.is_winding_consistent, "not a closed consistently wound solid"
    assert m.volume > 0
    edges = np.sort(m.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # every edge in exactly two faces


def test_grid_sheet_splits_corner_contacts_and_sweeps_closed():
    valid = np.ones((3, 3), bool)
    z = np.ones((3, 3))
    z[0, 2] = z[2, 0] = 5.0  # far pixels: the off-diagonal cells drop at the discontinuity
    idx, faces = grid_sheet(valid, z, 0.1, 0.0)
    assert len(faces) == 4 and len(idx) == 8  # cells (0,0) and (1,1) touch at (1,1): split in two
    pts = np.stack(np.meshgrid(np.arange(3.0), np.arange(3.0), indexing="xy"), -1).reshape(-1, 2)
    front = np.column_stack([pts[idx] * 0.01, np.ones(len(idx))])
    v, f = sweep_solid(front, front * 1.5, faces)
    _check_solid(trimesh.Trimesh(v, f, process=False))


def _cylinder_view(r=0.04, height=0.12, dist=0.6, cam_h=0.06, size=(320, 240), f=300.0):
    """An upright cylinder on a table seen by a horizontal camera, ray cast in numpy: camera y is
    down, the table is the plane y = cam_h, the cylinder axis the vertical line x = 0, z = dist."""
    w, h = size
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones_like(uu)], -1)  # z = 1 rays
    # side: (t dx)^2 + (t - dist)^2 = r^2
    a = d[..., 0] ** 2 + 1
    b = -2 * dist
    c = dist ** 2 - r ** 2
    disc = b * b - 4 * a * c
    t_side = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    y = t_side * d[..., 1]
    t_side = np.where((y <= cam_h) & (y >= cam_h - height), t_side, np.inf)
    t_table = np.where(d[..., 1] > 1e-9, cam_h / np.maximum(d[..., 1], 1e-9), np.inf)
    t_table = np.where(t_table < 10, t_table, np.inf)
    depth = np.minimum(t_side, t_table)
    labels = ((t_side < t_table) & np.isfinite(t_side)).astype(np.int32)
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    cyl = trimesh.creation.cylinder(radius=r, height=height, sections=128)
    T = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    T[:3, 3] = [0, cam_h - height / 2, dist]
    return View(None, depth, labels, K, (w, h), ["cyl"], "analytic", "cyl"), cyl.apply_transform(T)


def test_baseline_recovers_an_upright_cylinder():
    view, gt = _cylinder_view()
    # a ray-cast image has no mixed boundary pixels, so no erosion; what remains missing is the
    # silhouette band past the last pixel centre with a depth reading (about 7% of the volume here)
    rec = DepthExtrusion(erode_px=0)(view)
    m = rec.mesh("cyl")
    _check_solid(m)
    placed = _placed(m)
    assert 0.88 * gt.volume < placed.volume < 1.02 * gt.volume, placed.volume / gt.volume
    cd = _chamfer(trimesh.sample.sample_surface(placed, 20000, seed=0)[0],
                  trimesh.sample.sample_surface(gt, 20000, seed=1)[0])
    assert cd < 0.002, cd
    # without the mirror rule the hidden half is missing: the volume roughly halves
    half = _placed(DepthExtrusion(erode_px=0, mirror=False)(view).mesh("cyl"))
    assert half.volume < 0.7 * gt.volume


@pytest.fixture(scope="module")
def ycbv(shared_data):
    from jaxeval.datasets.ycbv import YCBVideo

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", visib_fract=False)
    return ds, list(ds.scenes())


def test_baseline_on_real_ycbv_frames(ycbv):
    ds, scenes = ycbv
    b = DepthExtrusion()
    n = 0
    for sc in scenes:
        view = view_from_scene(sc)
        assert view.rgb is not None and view.rgb.shape == (480, 640, 3) and view.rgb.dtype == np.uint8
        rec = validate_output(b(view), view)
        assert set(rec.meshes) == {o.object_id for o in sc.objects}  # every object reconstructed
        for i, o in enumerate(sc.objects):
            m = rec.mesh(o.object_id)
            _check_solid(m)
            placed = _placed(m)
            gt = ds.gt_mesh(o.object_id).copy().apply_transform(o.pose_cam)
            rs = trimesh.sample.sample_surface(placed, 10000, seed=0)[0]
            gs = trimesh.sample.sample_surface(gt, 10000, seed=1)[0]
            cd = _chamfer(rs, gs)
            assert cd < 0.015, (o.object_id, cd)  # at the model's own pose, no alignment
            assert 0.4 < placed.volume / gt.volume < 2.5, (o.object_id, placed.volume, gt.volume)
            # the visible part: observed depth pixels (numpy back-projection) lie on the solid
            mask = (sc.labels == i + 1) & (sc.depth > 0)
            vv, uu = np.nonzero(mask)
            z = sc.depth[mask].astype(float)
            obs = np.column_stack([(uu - sc.K[0, 2]) / sc.K[0, 0] * z, (vv - sc.K[1, 2]) / sc.K[1, 1] * z, z])
            dense = trimesh.sample.sample_surface(placed, 60000, seed=2)[0]
            assert np.median(cKDTree(dense).query(obs)[0]) < 0.002, o.object_id
            # and on the ground truth's surface at its pose (the frame's own depth/pose consistency)
            assert np.median(cKDTree(gs).query(obs)[0]) < 0.01
            n += 1
    assert n == 7


def test_baseline_on_embedded_synthetic_scenes(tmp_path_factory):
    from jaxeval.datasets.scenes import SyntheticScenes

    ds = SyntheticScenes(n_scenes=1, objects_per_scene=(3, 3), pool=4, image_size=(320, 240),
                         cache_dir=tmp_path_factory.mktemp("scenes"))
    (sc,) = list(ds.scenes())
    src = AdapterSource(DepthExtrusion(), "baseline", warmup=1)
    cds = []
    for o in sc.objects:
        m = src.reconstruct(sc, o, ds.gt_mesh(o.object_id))
        _check_solid(m)
        gt = ds.gt_mesh(o.object_id).apply_transform(o.pose_cam)
        cds.append(_chamfer(trimesh.sample.sample_surface(_placed(m), 8000, seed=0)[0],
                            trimesh.sample.sample_surface(gt, 8000, seed=1)[0]))
    # box ~3 mm; the partly hidden can and the mug (cavity and handle filled by the hull) ~1-2.5 cm
    assert max(cds) < 0.03 and np.mean(cds) < 0.016, cds
    st = src.scene_timing(sc)
    assert st["status"] == "ok" and st["n_warmup"] == 1 and st["n_objects"] == 3 and st["scene_s"] > 0


def test_scene_without_camera_fails_each_object_with_the_reason():
    src = AdapterSource(SlowAdapter(sleep=0.0, alloc=8, first_extra=0.0), "m", warmup=0)
    sc = Scene("objects", None, [ObjectRecord("a"), ObjectRecord("b")])
    for o in sc.objects:
        with pytest.raises(ValueError, match="no camera"):
            src.reconstruct(sc, o, None)
    assert src.timing_rows() == [] and src.scene_timing(sc) is None
