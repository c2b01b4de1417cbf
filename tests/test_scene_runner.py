"""The scene-aware run on the embedded scenes: scene metrics add columns and tables, the probes behave
as their degradations predict, figures are drawn, and kill/resume keeps every table identical."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

from jaxeval.app import evaluate
from jaxeval.runner import Evaluator

CONF = Path(__file__).resolve().parents[1] / "conf"
SMALL = ["model=probes", "n_points=2000", "align.n_starts=64", "progress=false", "summary_print=false",
         "align.stages=[{n_source:128,n_target:512,max_iters:20,keep:4,restart:true},"
         "{n_source:0,n_target:0,max_iters:30,keep:1,restart:true}]"]
NO_GRASP = ["grasp=off"]  # grasp transfer runs end to end in scene_run only (tests/test_grasp.py: the rest)
# grasp transfer in scene_run: the oracle's grasps and the GT control, at a light setting
LIGHT_GRASP = ["grasp.models=[oracle]", "grasp.n_samples=300", "grasp.max_grasps=2", "grasp.max_candidates=8",
               "grasp.n_rolls=4"]


def _cfg(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def scene_overrides(tmp_path_factory):
    cache = tmp_path_factory.mktemp("scene_cache")
    return SMALL + [f"dataset.cache_dir={cache}", "dataset.n_scenes=2", "dataset.objects_per_scene=[3,4]"]


# a light masked-ICP schedule: the oracle keeps D1's alignment (d1_candidate), visible_only fails anyway
LIGHT_D4 = ["occlusion.rank_source=128", "occlusion.rank_target=256", "occlusion.rank_iters=8", "occlusion.keep=2",
            "occlusion.keep_ranked=1", "occlusion.refine_iters=15"]


@pytest.fixture(scope="module")
def scene_run(scene_overrides, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("scene_run")
    # scale estimation (PCA) undoes most of a uniform offset, so the inflation is made large enough
    # to survive it on the thin parts
    evaluate(_cfg(scene_overrides + ["model.names=[oracle,inflated,visible_only]", "chunk_size=4",
                                     "model.params.inflated.offset=0.012", "stability=off"] + LIGHT_D4 + LIGHT_GRASP), run_dir)
    return run_dir


def test_scene_run_writes_every_table(scene_run) -> None:
    res = pd.read_parquet(scene_run / "results.parquet")
    pairs = pd.read_parquet(scene_run / "pairs.parquet")
    scenes = pd.read_parquet(scene_run / "scenes.parquet")
    assert set(res["model"]) == {"oracle", "inflated", "visible_only"}
    assert res["visib_fract"].between(0.1, 1.0).all()
    assert len(scenes) == 2 * 3 and not scenes.duplicated(["model", "scene_id"]).any()
    assert len(pairs) >= 3 and (pairs["gt_distance_m"] < 0.01).all()
    assert not pairs["gt_collision"].any(), "generated scenes are collision-free"
    md = (scene_run / "summary.md").read_text()
    assert "Verdicts (D1-D5)" in md and "D2 GT control" in md
    # grasp transfer end to end: the oracle's grasps and the GT control beside it, every object a row
    grasps = pd.read_parquet(scene_run / "grasps.parquet")
    assert set(grasps["model"]) == {"oracle", "gt_control"}, grasps["model"].unique()
    st = res.loc[res.model == "oracle", "grasp_status"]
    assert (st == "ok").mean() >= 0.5 and not st.str.startswith("failed").any(), st
    assert set(res.loc[res.model != "oracle", "grasp_status"]) == {"not_selected"}
    assert "Grasp transfer" in md and "GT control" in md
    figs = sorted((scene_run / "figures").glob("*.png"))
    assert len(figs) == 2 and all(f.stat().st_size > 10_000 for f in figs)


def test_inflated_collides_where_oracle_does_not(scene_run) -> None:
    pairs = pd.read_parquet(scene_run / "pairs.parquet").set_index(["model", "scene_id", "index_a", "index_b"])
    oracle, inflated = pairs.loc["oracle"], pairs.loc["inflated"]
    assert not oracle["collision"].any(), oracle[["collision", "penetration_depth_m"]]
    assert inflated["collision"].any(), inflated[["gt_distance_m", "collision"]]
    # open partial reconstructions get verdicts; containment is reported as undefined, not guessed
    vis = pairs.loc["visible_only"]
    assert vis["collision"].notna().all() and vis["flags"].str.contains("containment_undefined").any()


def test_scene_kill_and_resume_keeps_all_tables(scene_overrides, tmp_path, monkeypatch) -> None:
    overrides = scene_overrides + ["model.names=[oracle]", "dataset.n_scenes=2", "chunk_size=4", "figures.enabled=false",
                                   "stability=off", "occlusion=off"] + NO_GRASP
    ref_dir = tmp_path / "ref"
    evaluate(_cfg(overrides), ref_dir)
    orig_run = Evaluator.run

    class Killed(Exception):
        pass

    def dying(self, store, on_chunk=None):
        def hook(c):  # dies right after the first chunk (one whole scene) is stored
            raise Killed
        return orig_run(self, store, on_chunk=hook)

    run_dir = tmp_path / "run"
    monkeypatch.setattr(Evaluator, "run", dying)
    with pytest.raises(Killed):
        evaluate(_cfg(overrides), run_dir)
    assert len(list((run_dir / "shards").glob("objects-*.parquet"))) == 1
    assert len(list((run_dir / "shards").glob("scenes-*.parquet"))) == 1
    monkeypatch.setattr(Evaluator, "run", orig_run)
    evaluate(_cfg(overrides), run_dir)
    for name, keys in (("results", ["model", "scene_id", "object_id"]), ("pairs", ["model", "scene_id", "index_a", "index_b"]),
                       ("scenes", ["model", "scene_id"])):
        a = pd.read_parquet(ref_dir / f"{name}.parquet").sort_values(keys).reset_index(drop=True)
        b = pd.read_parquet(run_dir / f"{name}.parquet").sort_values(keys).reset_index(drop=True)
        pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-6)


def test_scene_metrics_d3_columns(scene_overrides, tmp_path) -> None:
    """D3 through the runner on one scene: columns for model and control, the ground truth stable,
    the rounded base less so (D4's columns and flagged rows: test_d4_rows_flagged_not_dropped)."""
    over = scene_overrides + ["dataset.n_scenes=1", "model.names=[oracle,rounded_base]", "collision=off",
                              "figures.enabled=false", "occlusion=off"] + NO_GRASP
    evaluate(_cfg(over), tmp_path / "run")
    res = pd.read_parquet(tmp_path / "run" / "results.parquet")
    assert (res["d3_status"] == "ok").all() and (res["gt_d3_status"] == "ok").all()
    assert res["gt_d3_pass_5"].all() and not res["d3_excluded"].any()
    assert res.loc[res.model == "oracle", "d3_pass_5"].all()
    # the known answer of the rounded base (an 8 mm dome along gravity): some object rocks off its pose
    assert not res.loc[res.model == "rounded_base", "d3_pass_5"].all(), res[["model", "object_id", "d3_pass_5"]]
    md = (tmp_path / "run" / "summary.md").read_text()
    assert "D3 stability" in md and "D3 @5 deg GT control" in md


def test_d4_rows_flagged_not_dropped(scene_run) -> None:
    """Every object has a D4 status; rows D4 cannot judge are flagged with no verdict, never dropped."""
    res = pd.read_parquet(scene_run / "results.parquet")
    assert set(res.groupby("model").size()) == {len(res) // 3} and res["d4_status"].notna().all() and "occlusion_fraction" in res
    flagged = res["d4_evaluable"].fillna(False) == False  # noqa: E712
    assert res.loc[flagged, "d4_pass"].isna().all()
    assert res.loc[~flagged, "d4_pass"].notna().all()


def test_d4_oracle_meets_and_visible_only_fails_on_default_scenes(scene_run) -> None:
    """Issue 7's acceptance on the embedded default, as the paper reports D4 (median increase of the
    occluded over the visible Chamfer across objects, PROTOCOL.md 6): the oracle probe meets it,
    visible_only (the hidden surface left out) fails it by far. Object by object the oracle's ratio
    is 1 up to sampling noise (2,000 samples: a few hundred per class, about +-5%), so single oracle
    objects may land just above 1.10; visible_only's rows fail where its alignment is right."""
    res = pd.read_parquet(scene_run / "results.parquet")
    ev = res[res["d4_evaluable"].fillna(False).astype(bool)]
    by = {m: g.set_index(["scene_id", "object_id"]) for m, g in ev.groupby("model")}
    both = by["oracle"].index.intersection(by["visible_only"].index)
    assert len(both) >= 4, res[["model", "scene_id", "object_id", "d4_status", "occlusion_fraction", "d4_flags"]]
    o, v = by["oracle"].loc[both], by["visible_only"].loc[both]
    show = ["d4_ratio", "d4_cd_visible", "d4_cd_occluded", "d4_align_start"]
    assert abs(o["d4_increase"].median()) <= 0.10 and (o["d4_ratio"] < 1.25).all(), o[show]
    assert (o["d4_align_start"] == -1).all(), o[show]  # the complete reconstruction keeps D1's alignment
    assert v["d4_increase"].median() > 0.5, v[show]
    assert v["d4_pass"].astype(bool).mean() <= 0.25 < o["d4_pass"].astype(bool).mean(), (o[show], v[show])
    assert "D4 occlusion" in (scene_run / "summary.md").read_text()


def test_real_ycbv_frames_through_every_scene_metric(tmp_path, shared_data) -> None:
    """The two real YCB-Video frames end to end (D1, D2, D3; light settings): the annotated sugar box
    and potted meat can interpenetrate (GT control collides in frame 000002), the SPAM can stacked on
    the sugar box is excluded from D3, every other ground-truth object is stable at 5 degrees."""
    over = ["n_points=1000", "align=exhaustive", "align.n_starts=16", "align.stages.0.max_iters=20",
            "progress=false", "summary_print=false", "dataset=ycbv", f"dataset.root={shared_data / 'ycbv_frames'}",
            f"dataset.models_root={shared_data / 'ycb_models'}", "model=oracle", "occlusion=off",
            "figures.enabled=false"] + NO_GRASP
    evaluate(_cfg(over), tmp_path / "run")
    scenes = pd.read_parquet(tmp_path / "run" / "scenes.parquet").set_index("scene_id")
    assert not scenes.loc["000001", "gt_collision"] and scenes.loc["000002", "gt_collision"]
    res = pd.read_parquet(tmp_path / "run" / "results.parquet")
    excluded = res[res["d3_excluded"]]
    assert list(excluded["object_id"]) == ["010_potted_meat_can"], res[["object_id", "d3_table_reason"]]
    assert excluded["d3_table_reason"].iloc[0] == "above_table"
    assert res.loc[~res["d3_excluded"], "gt_d3_pass_5"].all()
