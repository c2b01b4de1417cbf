"""jaxeval report: the sweep loader, re-thresholding from stored columns (known answers and the
runner's own rules), the paper's subsets, figures with their CSVs, report.html and the CLI."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from report_fixtures import D3_CASES, base_config, write_run, write_sweep

from jaxeval.report import cli, paper
from jaxeval.report import sweep as SW


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    return write_sweep(tmp_path_factory.mktemp("multirun") / "scenes")


@pytest.fixture(scope="module")
def loaded(sweep_dir):
    return SW.load(sweep_dir)


def test_load_multirun_long_table_with_swept_columns(loaded, sweep_dir):
    assert len(loaded.runs) == 4
    assert loaded.swept == ["metric.d1_threshold_mm", "sampling"]
    o = loaded.objects
    assert len(o) == 4 * 2 * 5  # points x models x objects
    assert set(o["point"]) == {f"metric.d1_threshold_mm={a},sampling={b}" for a in (1, 5) for b in ("area", "fps")}
    assert sorted(o["metric.d1_threshold_mm"].unique()) == [1.0, 5.0]
    assert set(o["sampling"]) == {"area", "fps"}
    # each row keeps its run's swept value
    for _, r in o.drop_duplicates("run").iterrows():
        assert f"sampling={r['sampling']}" in r["point"]
    for t in ("scenes", "pairs"):
        assert {"run", "point", "sampling"} <= set(loaded.get(t).columns)
    assert loaded.get("grasps") is None and loaded.get("timing") is None
    # a single run and several paths read the same rows
    one = SW.load(min(p for p in sweep_dir.iterdir() if p.is_dir()))
    assert len(one.runs) == 1 and len(one.objects) == 10
    both = SW.load([p for p in sorted(sweep_dir.iterdir()) if p.is_dir()][:2])
    assert len(both.runs) == 2


def test_swept_keys_from_cards_when_directory_names_cut_values(tmp_path):
    # no overrides recorded at all: the differing config values still become columns
    a = write_run(tmp_path / "a", [], base_config(1.0), picture=False)
    b = write_run(tmp_path / "b", [], base_config(10.0), picture=False)
    s = SW.load([a, b])
    assert s.swept == ["metric.d1_threshold_mm"]
    assert set(s.objects["metric.d1_threshold_mm"]) == {1.0, 10.0}


def test_missing_or_empty_paths_are_clear_errors(tmp_path):
    with pytest.raises(SW.SweepError, match="no such directory"):
        SW.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SW.SweepError, match="no results.parquet"):
        SW.load(tmp_path / "empty")
    assert cli.main([str(tmp_path / "empty")]) == 2


def test_d3_rethreshold_known_answers_and_runner_rule(loaded):
    from jaxeval.metrics.stability import rethreshold

    o = loaded.objects[loaded.objects["run"] == loaded.runs["run"].iloc[0]]
    o = o[o["model"] == "oracle"].iloc[:4]
    for t in (5, 20, 30, 100):
        got = SW.d3_pass_at(o, t, return_tol_deg=2.0).tolist()
        assert got == [c[6][t] for c in D3_CASES], t
        # the same rule as the stability module's own rethreshold, where the object was simulated
        for (_, r), g in zip(o.iterrows(), got):
            if r["d3_status"] == "ok":
                assert rethreshold(r.to_dict(), t, 2.0) == g
    # the run's config supplies the return tolerance when none is given
    assert SW.d3_pass_at(o, 20, cards=loaded).tolist() == [c[6][20] for c in D3_CASES]
    # a looser return tolerance lets the 3-degree candidate's rollouts (5, 6 deg) count
    assert SW.d3_pass_at(o.iloc[[1]], 5, return_tol_deg=7.0).tolist() == [True]


def test_d1_d4_rethreshold_match_stored_verdicts(loaded):
    o = loaded.objects
    five = o[o["metric.d1_threshold_mm"] == 5.0]
    ok = five["status"] == "ok"
    assert (SW.d1_pass_at(five, 5.0) == (ok & (five["cd"] <= 0.005))).all()
    assert not SW.d1_pass_at(five, 1000.0)[~ok].any()  # failed rows never pass
    d4 = SW.d4_pass_at(o, 1.1)
    stored = o["d4_pass"]
    ev = stored.notna()
    assert (d4[ev].astype(bool) == stored[ev].astype(bool)).all()
    assert d4[~ev].isna().all()
    # +60% increase passes at ratio 1.7, not at 1.5
    assert d4.notna().sum() > 0
    ratio = (o["d4_cd_occluded"] / o["d4_cd_visible"])[ev]
    assert (SW.d4_pass_at(o, 1.7)[ev].astype(bool) == (ratio <= 1.7)).all()


def test_existing_views_agree_with_the_run_verdict_table(loaded):
    """At each run's own thresholds, the report's views equal the plugins' own verdict cells (the run's
    verdict table): D1 over all objects, D2 over scenes with pairs (the paper's view: the run reports
    scenes without pairs as n/a), D3 at 5/20 degrees, D4's per-object share."""
    from jaxeval.metrics.accuracy import AccuracyConfig, AccuracyPlugin
    from jaxeval.metrics.collision import CollisionPlugin, D2Config
    from jaxeval.metrics.occlusion import OcclusionConfig, OcclusionPlugin
    from jaxeval.metrics.stability import D3Config, StabilityPlugin
    from jaxeval.plugin import Tables
    from jaxeval.report.verdicts import merge

    v = paper.verdicts(loaded, paper.ReportConfig())
    for _, run in loaded.runs.iterrows():
        o = loaded.objects[loaded.objects["run"] == run["run"]]
        sc = loaded.get("scenes")
        t = Tables(o, {"scenes": sc[sc["run"] == run["run"]]})
        cells = [AccuracyPlugin.verdict(t, AccuracyConfig(threshold_mm=float(run["metric.d1_threshold_mm"]))),
                 CollisionPlugin.verdict(t, D2Config()), StabilityPlugin.verdict(t, D3Config()),
                 OcclusionPlugin.verdict(t, OcclusionConfig())]
        ref = {r["model"]: r for r in merge(cells, sorted(o["model"].unique()))}
        for _, r in v[v["point"] == run["point"]].iterrows():
            want = ref[r["model"]]
            assert (r["D1_all_k"], r["D1_all_n"]) == (want["D1"]["k"], want["D1"]["n"])
            assert (r["D2_paper_k"], r["D2_paper_n"]) == (want["D2"]["k"], want["D2"]["n"])
            for t in ("5", "20"):
                assert (r[f"D3_{t}deg_k"], r[f"D3_{t}deg_n"]) == (want[f"D3 @{t} deg"]["k"], want[f"D3 @{t} deg"]["n"])
            assert (r["D4_share_k"], r["D4_share_n"]) == (want["D4"]["k"], want["D4"]["n"])


def test_paper_subsets(loaded):
    cfg = paper.ReportConfig(bootstrap=200)
    o = paper.annotate(loaded, cfg)
    v = paper.verdicts(loaded, cfg, o)
    r = v[(v["model"] == "oracle") & (v["point"] == "metric.d1_threshold_mm=5,sampling=area")].iloc[0]
    g = o[(o["model"] == "oracle") & (o["point"] == r["point"])]
    # D1 paper: only objects with visib_fract >= 0.95 (box 1.0, mug 0.97, bottle 1.0 but failed)
    sub = g[g["visib_fract"] >= 0.95]
    assert r["D1_paper_n"] == len(sub) == 3 and r["D1_paper_n_excluded"] == 2
    assert r["D1_paper_k"] == int(((sub["status"] == "ok") & (sub["cd"] <= 0.005)).sum())
    # D2 paper: scenes with pairs only (scene_001 has none: reported, not passed)
    assert r["D2_paper_n"] == 2 and r["D2_paper_n_no_pairs"] == 1 and r["D2_paper_k"] == 2
    assert r["D2_all_n"] == 3 and r["D2_all_k"] == 3
    ri = v[(v["model"] == "inflated") & (v["point"] == r["point"])].iloc[0]
    assert ri["D2_paper_k"] == 1 and ri["D2_pairs_k"] == 2 and ri["D2_pairs_n"] == 3
    assert r["D2_paper_gt_control_k"] == 1  # scene_002's GT pair touches
    # D4 paper: medians of occluded / visible over the partially occluded objects (numpy reference)
    part = g[g["d4_evaluable"].fillna(False).astype(bool) & (g["occlusion_fraction"] > 0)]
    mo, mv = np.median(part["d4_cd_occluded"]), np.median(part["d4_cd_visible"])
    assert r["D4_paper_n"] == len(part) == 2
    assert r["D4_paper_median_occluded"] == pytest.approx(mo) and r["D4_paper_median_visible"] == pytest.approx(mv)
    assert r["D4_paper_increase"] == pytest.approx(mo / mv - 1)
    assert r["D4_paper_ci_low"] <= r["D4_paper_increase"] <= r["D4_paper_ci_high"]
    assert r["D4_paper_pass"] == bool(mo / mv - 1 <= 0.1)
    # threshold overrides are applied from the stored columns
    v1 = paper.verdicts(loaded, paper.ReportConfig(d1_mm=100.0, bootstrap=0))
    assert (v1["D1_all_k"] == v1["n_objects"] - 1).all()  # all but the failed row


def test_d5_and_grasp_figures_only_with_their_tables(tmp_path):
    plain = write_run(tmp_path / "plain", [], base_config(), picture=False)
    full = write_run(tmp_path / "full", [], base_config(), grasps=True, timing=True, picture=False)
    rp = cli.report([plain], tmp_path / "rp", paper.ReportConfig(bootstrap=50), html=False)
    rf = cli.report([full], tmp_path / "rf", paper.ReportConfig(bootstrap=50), html=False)
    assert not any(k.endswith(("grasps_sim", "grasp_vs_chamfer", "computation")) for k in rp["figures"])
    for name in ("scenes_grasps_sim", "scenes_grasp_vs_chamfer", "scenes_computation"):
        assert name in rf["figures"], name
    g = pd.read_csv(rf["figures"]["scenes_grasps_sim"]["csv"])
    raw = pd.read_parquet(full / "grasps.parquet")
    for _, r in g.iterrows():
        sel = raw[raw["model"] == r["model"]]
        assert r["n_grasps"] == len(sel) and r["successes"] == int(sel["success"].sum())
    c = pd.read_csv(rf["figures"]["scenes_computation"]["csv"])
    # warm-up calls are left out: 1.5 s x scale per scene
    assert c.set_index("model")["mean_scene_s"].to_dict() == pytest.approx({"oracle": 1.5, "inflated": 3.0})
    v = pd.read_csv(tmp_path / "rf" / "verdicts.csv").set_index("model")
    assert v.loc["oracle", "D5_k"] == 3 and v.loc["inflated", "D5_k"] == 0  # 2 s per scene


def test_cli_on_a_four_point_sweep(sweep_dir, tmp_path):
    out = tmp_path / "report"
    assert cli.main([str(sweep_dir), "--out", str(out), "--bootstrap", "100"]) == 0
    for name in ("scenes_chamfer", "scenes_chamfer_max", "scenes_collision_pie", "scenes_stability",
                 "scenes_stability_20deg", "scenes_occlusion_chamfer", "scenes_chamfer_sampling"):
        for ext in ("png", "pdf", "csv"):
            assert (out / "figures" / f"{name}.{ext}").stat().st_size > 0, (name, ext)
    o = pd.read_parquet(out / "objects.parquet")
    assert len(o) == 40 and {"metric.d1_threshold_mm", "sampling", "r_d1_pass", "in_d1_paper"} <= set(o.columns)
    # the numbers behind the Chamfer figure are the D1 paper subset's five numbers
    ch = pd.read_csv(out / "figures" / "scenes_chamfer.csv")
    sub = o[o["in_d1_paper"] & (o["status"] == "ok")]
    for _, r in ch.iterrows():
        x = sub[(sub["point"] == r["point"]) & (sub["model"] == r["model"])]["cd"] * 1000
        assert r["n"] == len(x) and r["cd_mm_median"] == pytest.approx(np.median(x))
    card = json.loads((out / "protocol.json").read_text())
    assert card["swept"] == ["metric.d1_threshold_mm", "sampling"] and "D1_paper" in card["subsets"]
    assert len(card["runs"]) == 4
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 7 + 2 and "<script>" in page
    assert "http://" not in page and "https://" not in page  # self-contained
    assert (out / "figures" / "scenes").is_dir() and len(list((out / "figures" / "scenes").glob("*.png"))) == 8
    md = (out / "verdicts.md").read_text()
    assert "D1 paper (visible objects)" in md and "D4 paper (median occluded vs visible)" in md
