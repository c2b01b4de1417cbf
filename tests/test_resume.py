"""Content-keyed resume (issue 17.1): a rerun recomputes exactly the model x scene groups whose inputs
changed (a moved pose in scenes.json, a swapped reconstruction file, a new scene), drops the rows of
inputs that no longer exist, says what it did, and ends with the table a fresh run gives."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from hydra import compose, initialize_config_dir

from jaxeval.app import evaluate
from jaxeval.runner import Evaluator

CONF = Path(__file__).resolve().parents[1] / "conf"
YCB = Path(__file__).resolve().parents[2] / "shared" / "data" / "ycb_models"
NAMES = ["061_foam_brick", "009_gelatin_box"]
SMALL = ["n_points=300", "align=exhaustive", "align.n_starts=8", "align.stages.0.max_iters=15",
         "stability=off", "occlusion=off", "figures.enabled=false", "progress=false", "summary_print=false",
         "compile_cache=null"]
KEYS = ["model", "dataset", "scene_id", "object_id"]


def _pose(x: float) -> list[list[float]]:
    return [[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0.6], [0, 0, 0, 1]]


def _spec(scenes: dict[str, float]) -> dict:
    return {"scenes": [{"scene_id": sid, "objects": [{"object_id": NAMES[0], "pose": _pose(x)},
                                                     {"object_id": NAMES[1], "pose": _pose(x + 0.2)}]}
                       for sid, x in scenes.items()]}


@pytest.fixture()
def root(tmp_path) -> Path:
    if not all((YCB / n / "nontextured.ply").is_file() for n in NAMES):
        pytest.skip("YCB models not found")
    root = tmp_path / "data"
    (root / "gt").mkdir(parents=True)
    for n in NAMES:
        shutil.copy(YCB / n / "nontextured.ply", root / "gt" / f"{n}.ply")
    for sid in ("a", "b", "c"):
        d = root / "recon" / "m" / sid
        d.mkdir(parents=True)
        for n in NAMES:
            shutil.copy(YCB / n / "nontextured.ply", d / f"{n}.ply")
    (root / "scenes.json").write_text(json.dumps(_spec({"a": 0.0, "b": 0.5})))
    return root


def _run(root: Path, run_dir: Path) -> tuple[pd.DataFrame, dict]:
    over = SMALL + ["dataset=folder", f"dataset.root={root}"]
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose(config_name="config", overrides=over)
    card = evaluate(cfg, run_dir, over)
    return pd.read_parquet(run_dir / "results.parquet"), card["resume"]


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in df.columns if c not in ("group_key",)]
    return df[cols].sort_values(KEYS).reset_index(drop=True)


def test_changed_inputs_recompute_exactly_their_groups(root, tmp_path, monkeypatch):
    computed: list[list[str]] = []
    orig = Evaluator.run_chunk

    def spy(self, chunk, on_stage=None):
        computed.append([items[0].scene.scene_id for _, items in chunk])
        return orig(self, chunk, on_stage)

    monkeypatch.setattr(Evaluator, "run_chunk", spy)
    run = tmp_path / "run"
    first, rep = _run(root, run)
    assert rep == {"groups": 2, "reused": 0, "computed": 2, "dropped": 0} and len(first) == 4

    # 1. move a pose of scene b in scenes.json: only b is recomputed
    computed.clear()
    (root / "scenes.json").write_text(json.dumps(_spec({"a": 0.0, "b": 0.45})))
    second, rep = _run(root, run)
    assert sorted(s for c in computed for s in c) == ["b"], computed
    assert rep["reused"] == 1 and rep["computed"] == 1
    fresh, _ = _run(root, tmp_path / "fresh1")
    pd.testing.assert_frame_equal(_sorted(second), _sorted(fresh))

    # 2. swap one reconstruction file of scene a (a 2 cm larger brick): only a is recomputed, and the
    #    row holds the new file's numbers
    computed.clear()
    big = trimesh.load(YCB / NAMES[0] / "nontextured.ply", process=False)
    big.vertices = np.asarray(big.vertices) * 1.5
    big.export(root / "recon" / "m" / "a" / f"{NAMES[0]}.ply")
    third, rep = _run(root, run)
    assert sorted(s for c in computed for s in c) == ["a"], computed
    row = third.set_index(["scene_id", "object_id"]).loc[("a", NAMES[0])]
    assert row["n_rec_faces"] == len(big.faces)
    assert row["align_scale"] == pytest.approx(1 / 1.5, rel=0.03)

    # 3. add scene c and remove scene a: c computed, a's rows dropped, b reused
    computed.clear()
    (root / "scenes.json").write_text(json.dumps(_spec({"b": 0.45, "c": 1.0})))
    fourth, rep = _run(root, run)
    assert sorted(s for c in computed for s in c) == ["c"], computed
    assert set(fourth["scene_id"]) == {"b", "c"} and len(fourth) == 4
    assert rep["reused"] == 1 and rep["computed"] == 1 and rep["dropped"] >= 1
    fresh, _ = _run(root, tmp_path / "fresh2")
    pd.testing.assert_frame_equal(_sorted(fourth), _sorted(fresh))
    # the D2 tables follow the same plan; these scenes' objects are 20 cm apart: no GT pair, so D2 has
    # no verdict (n/a with its reason), never a pass, and the summary says so
    scenes = pd.read_parquet(run / "scenes.parquet")
    assert set(scenes["scene_id"]) == {"b", "c"}
    assert (scenes["n_pairs"] == 0).all() and scenes["d2_pass"].isna().all()
    assert (scenes["d2_na_reason"] == "no_pairs").all()
    md = (run / "summary.md").read_text()
    verdicts = md[md.index("## Verdicts"):]
    verdict_row = next(line for line in verdicts.splitlines() if line.startswith("| m |"))
    assert "n/a (2 not evaluable)" in verdict_row, verdict_row
