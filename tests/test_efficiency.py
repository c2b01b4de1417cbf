"""D5: per-scene reconstruction times from inline adapters, from ``jaxeval reconstruct``'s
timing.parquet and from users' logs; the verdict's Wilson intervals against statsmodels; summary and
compute figure; bad logs and untimed models flagged, never raised."""
from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest
import trimesh
from statsmodels.stats.proportion import proportion_confint

from jaxeval.adapters.source import AdapterSource
from jaxeval.adapters.timing import write_timing_log
from jaxeval.datasets.base import ObjectRecord, Scene
from jaxeval.metrics.efficiency import EfficiencyConfig, EfficiencyPlugin, compute_figure
from jaxeval.plugin import ObjectResult, SceneResult, Tables, WorkItem


def _scene(sid: str, n_obj: int = 2) -> Scene:
    w, h = 48, 32
    labels = np.zeros((h, w), np.int32)
    for i in range(n_obj):
        labels[5:15, 3 + 12 * i:12 + 12 * i] = i + 1
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    return Scene("t", sid, [ObjectRecord(f"o{i}", np.eye(4)) for i in range(n_obj)], K=K, image_size=(w, h),
                 depth=np.full((h, w), 0.5, np.float32), labels=labels)


class Sleepy:
    def __init__(self, seconds, fail_on=()):
        self.seconds, self.fail_on = seconds, set(fail_on)

    def __call__(self, view):
        if view.scene_id in self.fail_on:
            raise MemoryError("out of device memory")
        time.sleep(self.seconds)
        return {o: trimesh.creation.box((0.05, 0.05, 0.05)) for o in view.object_ids}


def _results(source, scenes) -> list[SceneResult]:
    """What the runner hands to plugins: one SceneResult per scene, the reconstruction asked for."""
    out = []
    for sc in scenes:
        objs = []
        for o in sc.objects:
            item = WorkItem(source, sc, o)
            row = dict(item.key, status="ok")
            try:
                rec = source.reconstruct(sc, o, None)
            except Exception as exc:  # noqa: BLE001 - as the runner: a row with a status
                rec, row["status"], row["reason"] = None, "recon_error", str(exc)
            objs.append(ObjectResult(item, row, rec=rec))
        out.append(SceneResult(source, sc, objs))
    return out


def _run(plugin, results) -> Tables:
    tables = plugin.evaluate(results)
    objects = pd.DataFrame([o.row for sr in results for o in sr.objects])
    return Tables(objects, {k: pd.DataFrame(v) for k, v in tables.items()})


def test_d5_inline_models_verdict_and_wilson_against_statsmodels(tmp_path):
    cfg = EfficiencyConfig(scene_seconds=0.15)
    plugin = EfficiencyPlugin(cfg)
    scenes = [_scene(f"s{i}") for i in range(4)]
    fast = AdapterSource(Sleepy(0.02), "fast", warmup=1)
    slow = AdapterSource(Sleepy(0.25, fail_on={"s3"}), "slow", warmup=0)
    results = _results(fast, scenes) + _results(slow, scenes)
    t = _run(plugin, results)
    df = t.objects
    f, s = df[df["model"] == "fast"], df[df["model"] == "slow"]
    assert (f["d5_status"] == "ok").all() and f["d5_pass"].all()
    assert (f["d5_scene_s"].between(0.02, 0.15)).all()
    assert np.allclose(f["d5_object_s"], f["d5_scene_s"] / 2) and (f["d5_n_objects"] == 2).all()
    ok_slow = s[s["scene_id"] != "s3"]
    assert (ok_slow["d5_scene_s"] >= 0.25).all() and not ok_slow["d5_pass"].any()
    bad = s[s["scene_id"] == "s3"]
    assert (bad["d5_status"] == "failed").all() and not bad["d5_pass"].any()
    assert bad["d5_reason"].str.contains("MemoryError: out of device memory").all()
    # host memory is measured for every call
    assert (df["d5_host_rss_peak_bytes"] > 0).all()
    # the timing table: one row per call, the warm-up kept but flagged
    calls = t.get("timing")
    assert len(calls[calls["model"] == "fast"]) == 5 and calls["warmup"].sum() == 1
    assert not calls.duplicated(list(EfficiencyPlugin.tables["timing"])).any()
    v = EfficiencyPlugin.verdict(t, cfg)
    assert (v["fast"]["D5"]["k"], v["fast"]["D5"]["n"]) == (4, 4)
    assert (v["slow"]["D5"]["k"], v["slow"]["D5"]["n"]) == (0, 4)  # the failed scene counts, as not met
    for cell in (v["fast"]["D5"], v["slow"]["D5"]):
        lo, hi = proportion_confint(cell["k"], cell["n"], alpha=0.05, method="wilson")
        assert cell["ci_low"] == pytest.approx(lo, abs=1e-9) and cell["ci_high"] == pytest.approx(hi, abs=1e-9)
    md = EfficiencyPlugin.summary(t, cfg)
    assert "## D5 efficiency" in md and "| fast | 100%" in md and "| slow | 0%" in md
    png = compute_figure(t, tmp_path / "compute.png", cfg)
    assert png is not None and png.stat().st_size > 1000


def test_d5_from_reconstruct_output_and_user_logs(tmp_path):
    from jaxeval.datasets.folder import FolderRecon
    from jaxeval.datasets.probes import make_probe
    from jaxeval.reconstruct import reconstruct_dataset

    class Frames:
        name = "t"

        def scenes(self):
            yield from (_scene("a"), _scene("b"))

    got = reconstruct_dataset(Frames(), AdapterSource(Sleepy(0.05), "offline", warmup=1), tmp_path)
    assert got["done"] == 2
    folder = FolderRecon(None, "offline", recon_root=tmp_path / "recon")
    # a user's log for a model timed elsewhere (CSV, only the required columns + n_objects)
    (tmp_path / "recon" / "theirs").mkdir()
    for sid in ("a", "b"):
        (tmp_path / "recon" / "theirs" / sid).mkdir()
        for o in ("o0", "o1"):
            trimesh.creation.box((0.05, 0.05, 0.05)).export(tmp_path / "recon" / "theirs" / sid / f"{o}.ply")
    log = tmp_path / "theirs.csv"
    log.write_text("model,scene_id,object_id,wall_s\ntheirs,a,o0,0.8\ntheirs,a,o1,0.9\ntheirs,b,o0,3.0\ntheirs,b,o1,0.1\n")
    theirs = FolderRecon(None, "theirs", recon_root=tmp_path / "recon")
    (tmp_path / "broken.csv").write_text("model,scene_id\nx,a\n")
    (tmp_path / "recon" / "broken").mkdir()
    broken = FolderRecon(None, "broken", recon_root=tmp_path / "recon")
    probe = make_probe("oracle")
    cfg = EfficiencyConfig(scene_seconds=2.0, timing_logs={"theirs": str(log), "broken": str(tmp_path / "broken.csv")})
    plugin = EfficiencyPlugin(cfg)
    scenes = [_scene("a"), _scene("b")]
    results = []
    for src in (folder, theirs, broken):
        results += _results(src, scenes)
    for sc in scenes:  # probes need the ground truth: hand them rows without a reconstruction
        results.append(SceneResult(probe, sc, [ObjectResult(WorkItem(probe, sc, o), dict(WorkItem(probe, sc, o).key, status="ok"))
                                               for o in sc.objects]))
    t = _run(plugin, results)
    df = t.objects.set_index(["model", "scene_id", "object_id"])
    off = df.loc["offline"]
    assert (off["d5_status"] == "ok").all() and (off["d5_scene_s"] >= 0.05).all()
    th = df.loc["theirs"]
    assert th.loc[("a", "o0"), "d5_scene_s"] == pytest.approx(1.7) and th.loc[("a", "o0"), "d5_pass"]
    assert th.loc[("b", "o1"), "d5_scene_s"] == pytest.approx(3.1) and not th.loc[("b", "o1"), "d5_pass"]
    assert th.loc[("a", "o0"), "d5_object_s"] == pytest.approx(0.85)
    assert (df.loc["broken"]["d5_status"] == "bad_timing_log").all()
    assert df.loc["broken"]["d5_reason"].str.contains("wall_s").all()
    assert (df.loc["oracle"]["d5_status"] == "no_timing").all()
    v = EfficiencyPlugin.verdict(t, cfg)
    assert (v["offline"]["D5"]["k"], v["offline"]["D5"]["n"]) == (2, 2)
    assert (v["theirs"]["D5"]["k"], v["theirs"]["D5"]["n"]) == (1, 2)
    assert v["oracle"]["D5"]["n"] == 0 and v["oracle"]["D5"]["n_na"] == 2  # n/a, never a pass
    assert v["broken"]["D5"]["n"] == 0
    md = EfficiencyPlugin.summary(t, cfg)
    assert "| theirs | 50%" in md and "oracle" not in md


def test_d5_summary_empty_without_timings():
    t = Tables(pd.DataFrame({"model": ["oracle"], "dataset": ["t"], "scene_id": ["a"], "d5_status": ["no_timing"]}))
    cfg = EfficiencyConfig()
    assert EfficiencyPlugin.summary(t, cfg) == ""
    assert compute_figure(t, "/nonexistent/never.png", cfg) is None
    assert EfficiencyPlugin.verdict(Tables(pd.DataFrame({"model": ["m"]})), cfg) == {}


@pytest.mark.slow
def test_baseline_through_the_evaluation_loop(shared_data, tmp_path):
    """The real loop on the real frames: image in, mesh out, scored (D1) and timed (D5)."""
    from jaxeval.adapters.baseline import DepthExtrusion
    from jaxeval.datasets.ycbv import YCBVideo
    from jaxeval.geometry.align import AlignConfig, Stage
    from jaxeval.metrics.accuracy import D1Config
    from jaxeval.runner import Evaluator
    from jaxeval.store import ResultStore

    ds = YCBVideo(shared_data / "ycbv_frames", shared_data / "ycb_models", visib_fract=False)
    src = AdapterSource(DepthExtrusion(), "baseline", warmup=1)
    d1 = D1Config(n_points=2000, sampling="area", fps_oversample=1, taus=(0.005, 0.01), normal_consistency=True,
                  threshold=0.01, align=AlignConfig(n_starts=32, stages=(Stage(500, 1000, 20, 4), Stage(2000, 2000, 20, 1))))
    plugin = EfficiencyPlugin(EfficiencyConfig())
    ev = Evaluator(ds, [src], d1, batch_size=4, chunk_size=8, progress=False, plugins=[plugin])
    df = ev.run(ResultStore(tmp_path))
    assert (df["status"] == "ok").all() and len(df) == 7
    assert (df["cd"] < 0.02).all()
    assert (df["d5_status"] == "ok").all() and (df["d5_scene_s"] > 0).all()
    assert (tmp_path / "timing.parquet").is_file()
