"""The evaluation runner end to end: Hydra configs, folder datasets with bad inputs, checkpoint/resume,
config validation, the console script (single run, exit codes, multirun) and the summary statistics.

Everything runs at a small protocol size (1000 points, 32 starts, two short ICP stages) so the whole
module takes well under a minute or two on a CPU; the semantics checked do not depend on the size.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy.spatial import cKDTree
from scipy.stats import norm

from jaxeval.app import evaluate
from jaxeval.datasets.probes import random_similarity
from jaxeval.errors import ConfigError, DatasetError
from jaxeval.metrics.accuracy import summarise
from jaxeval.runner import Evaluator
from jaxeval.settings import load_settings
from jaxeval.stats import wilson_interval
from jaxeval.store import KEY_COLUMNS

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
YCB = DATA / "ycb_models"
JAXEVAL = Path(sys.executable).with_name("jaxeval")

STAGES = ("align.stages=[{n_source:64,n_target:256,max_iters:10,keep:4,restart:true},"
          "{n_source:0,n_target:0,max_iters:20,keep:1,restart:true}]")
# grasp transfer has its own tests (tests/test_grasp.py) and one end-to-end run (test_scene_runner.py):
# the runner's planning, resume and CLI tests leave it off
SMALL = ["n_points=1000", "align.n_starts=32", STAGES, "progress=false", "summary_print=false", "grasp=off"]
# the console-script variant: the exhaustive (single full-resolution stage) group keeps the Hydra
# job directory names short
SMALL_CLI = ["n_points=1000", "align=exhaustive", "align.n_starts=16", "align.stages.0.max_iters=20",
             "progress=false", "summary_print=false", "grasp=off"]
KEYS = list(KEY_COLUMNS)


# ---------------------------------------------------------------------------------------------
# helpers


def _cfg(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=list(overrides))


def _run(overrides: list[str], run_dir: Path) -> pd.DataFrame:
    evaluate(_cfg(overrides), run_dir, list(overrides))
    return pd.read_parquet(run_dir / "results.parquet")


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    return df.sort_values(KEYS, na_position="first").reset_index(drop=True)


def _shards(run_dir: Path) -> list[Path]:
    """The object shards (one per finished chunk)."""
    return sorted((run_dir / "shards").glob("objects-*.parquet"))


# console-script runs share the test run's persistent compilation cache (tests/conftest.py)
JIT_CACHE = os.environ.get("JAXEVAL_TEST_JIT_CACHE", str(REPO / ".cache" / "jax-tests"))


def _cli(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    exe = [str(JAXEVAL)] if JAXEVAL.exists() else [sys.executable, "-m", "jaxeval.app"]
    return subprocess.run(exe + args + [f"compile_cache={JIT_CACHE}"], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "JAX_PLATFORMS": "cpu"})


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> list[str]:
    """Small overrides on the embedded synthetic dataset, cached in a temporary folder."""
    cache = tmp_path_factory.mktemp("synthetic_cache")
    return SMALL + ["dataset=objects", f"dataset.cache_dir={cache}"]


# ---------------------------------------------------------------------------------------------
# 1. folder dataset end to end, good and bad reconstructions

YCB_NAMES = ["005_tomato_soup_can", "061_foam_brick", "010_potted_meat_can", "009_gelatin_box",
             "007_tuna_fish_can"]
BAD_EXPECTED = {  # object -> (status, words the reason must contain)
    "005_tomato_soup_can": ("missing_recon", ["005_tomato_soup_can"]),
    "061_foam_brick": ("unreadable", ["061_foam_brick.ply", "cannot read"]),
    "010_potted_meat_can": ("empty_mesh", ["010_potted_meat_can.ply", "no faces", "point cloud"]),
    "009_gelatin_box": ("nan_vertices", ["NaN"]),
    "007_tuna_fish_can": ("zero_area", ["area"]),
}


@pytest.fixture(scope="module")
def folder_root(tmp_path_factory) -> tuple[Path, dict[str, float]]:
    """ROOT/gt from real YCB meshes; ROOT/recon/good = GT under random similarities (.ply and .obj);
    ROOT/recon/bad = one bad input of each kind. Returns (root, scale applied per object)."""
    if not all((YCB / n / "nontextured.ply").is_file() for n in YCB_NAMES):
        pytest.skip(f"YCB models not found under {YCB}")
    root = tmp_path_factory.mktemp("folder")
    gt_dir, good, bad = root / "gt", root / "recon" / "good", root / "recon" / "bad"
    for d in (gt_dir, good, bad):
        d.mkdir(parents=True)
    rng = np.random.default_rng(1234)
    scales = {}
    for i, name in enumerate(YCB_NAMES):
        src = YCB / name / "nontextured.ply"
        shutil.copy(src, gt_dir / f"{name}.ply")
        mesh = trimesh.load(src, force="mesh", process=False)
        s, R, t = random_similarity(rng)
        scales[name] = s
        moved = trimesh.Trimesh(s * np.asarray(mesh.vertices) @ R.T + t, mesh.faces, process=False)
        moved.export(good / f"{name}{'.obj' if i % 2 else '.ply'}")
    # bad model: 005 missing entirely
    (bad / "061_foam_brick.ply").write_bytes(np.random.default_rng(0).bytes(4096))  # garbage bytes
    (bad / "010_potted_meat_can.ply").write_text(  # a valid PLY with vertices and no faces
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n0.05 0 0\n0 0.05 0\n")
    (bad / "009_gelatin_box.obj").write_text(  # a tetrahedron with one NaN vertex
        "v nan 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    (bad / "007_tuna_fish_can.obj").write_text(  # collinear vertices: every triangle degenerate
        "v 0 0 0\nv 0.02 0 0\nv 0.04 0 0\nv 0.06 0 0\nf 1 2 3\nf 2 3 4\nf 1 2 4\n")
    return root, scales


def _sampling_floor(mesh: trimesh.Trimesh, n: int, seeds=(11, 12, 13)) -> float:
    """cd between two independent n-point area samples of the same surface (the perfect-alignment
    value of a perfect reconstruction), averaged over a few seed pairs; metres."""
    got = []
    for s in seeds:
        a = trimesh.sample.sample_surface(mesh, n, seed=s)[0]
        b = trimesh.sample.sample_surface(mesh, n, seed=s + 100)[0]
        got.append((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)
    return float(np.mean(got))


def test_folder_dataset_end_to_end(folder_root, tmp_path):
    root, scales = folder_root
    # no model=...: dataset=folder scores every model under ROOT/recon
    overrides = SMALL + ["dataset=folder", f"dataset.root={root}"]
    run_dir = tmp_path / "run"
    card = evaluate(_cfg(overrides), run_dir, overrides)
    df = pd.read_parquet(run_dir / "results.parquet")

    # exactly one row per (model, object)
    assert len(df) == 2 * len(YCB_NAMES)
    assert not df.duplicated(KEYS).any()
    assert set(zip(df["model"], df["object_id"])) == {(m, o) for m in ("good", "bad") for o in YCB_NAMES}
    assert (df["dataset"] == "folder").all() and df["scene_id"].isna().all()  # conf/dataset/folder.yaml name

    bad = df[df["model"] == "bad"].set_index("object_id")
    for oid, (status, words) in BAD_EXPECTED.items():
        assert bad.loc[oid, "status"] == status, (oid, bad.loc[oid, "reason"])
        reason = bad.loc[oid, "reason"]
        assert isinstance(reason, str) and reason.strip(), oid
        for w in words:
            assert w in reason, (oid, reason)
        assert math.isnan(bad.loc[oid, "cd"]), oid  # no metric values on failed rows

    good = df[df["model"] == "good"].set_index("object_id")
    assert (good["status"] == "ok").all(), good[["status", "reason"]]
    assert (good["reason"] == "").all()
    assert good["d1_pass"].all()
    for oid in YCB_NAMES:
        gt = trimesh.load(root / "gt" / f"{oid}.ply", force="mesh", process=False)
        floor = _sampling_floor(gt, 1000)
        cd = good.loc[oid, "cd"]
        # 1000 samples put a floor of ~2-3 mm under cd for these objects; a good alignment of the
        # exact surface lands on that floor, any misalignment far above it
        assert 0.5 * floor < cd < 1.25 * floor + 2e-4, (oid, cd, floor)
        assert cd < 0.004, (oid, cd)
        assert good.loc[oid, "align_scale"] == pytest.approx(1 / scales[oid], rel=0.03), oid
        assert good.loc[oid, "n_gt_faces"] == len(gt.faces) == good.loc[oid, "n_rec_faces"]
        assert good.loc[oid, "cd_max"] >= cd

    # outputs and the protocol card
    for name in ("summary.csv", "summary.md", "protocol.json"):
        assert (run_dir / name).is_file(), name
    summary = pd.read_csv(run_dir / "summary.csv").set_index("model")
    assert summary.loc["good", ["n", "n_ok", "n_failed"]].tolist() == [5, 5, 0]
    assert summary.loc["bad", ["n", "n_ok", "n_failed"]].tolist() == [5, 0, 5]
    assert summary.loc["good", "d1_share"] == 1.0 and summary.loc["bad", "d1_share"] == 0.0
    assert summary.loc["good", "cd_median"] == pytest.approx(good["cd"].median())
    md = (run_dir / "summary.md").read_text()
    assert "| good | 5 | 5 |" in md and "| bad | 5 | 0 |" in md

    proto = json.loads((run_dir / "protocol.json").read_text())
    assert proto == json.loads(json.dumps(card, default=str))
    plain = OmegaConf.to_container(_cfg(overrides), resolve=True)
    assert proto["config_hash"] == load_settings(plain).hash()
    assert (df["config_hash"] == proto["config_hash"]).all()
    assert sorted(proto["models"]) == ["bad", "good"]
    for pkg in ("jax", "jaxlib", "numpy", "trimesh", "pandas", "jaxeval", "python"):
        assert proto["versions"][pkg] and proto["versions"][pkg] != "not installed", pkg
    assert proto["protocol"]["n_points"] == 1000 and proto["protocol"]["n_starts"] == 32
    assert proto["protocol"]["d1_threshold_m"] == pytest.approx(0.005)


# ---------------------------------------------------------------------------------------------
# 2. kill and resume


class _Killed(Exception):
    pass


def _killing_run(orig_run, after: int = 1):
    """Evaluator.run that dies right after its ``after``-th finished chunk (as a kill would)."""
    def run(self, store, on_chunk=None):
        done = []

        def hook(c):
            done.append(c)
            if len(done) >= after:
                raise _Killed(c)
        return orig_run(self, store, on_chunk=hook)
    return run


@pytest.fixture(scope="module")
def resume_setup(synth, tmp_path_factory):
    """Overrides of a 6-sample run in 3 chunks, and its uninterrupted reference table."""
    overrides = synth + ["model=probes", "model.names=[oracle,noisy]", "dataset.n=3", "chunk_size=2"]
    ref_dir = tmp_path_factory.mktemp("reference")
    ref = _run(overrides, ref_dir)
    assert len(ref) == 6 and not ref.duplicated(KEYS).any()
    assert (ref["status"] == "ok").all(), ref[["status", "reason"]]
    assert len(_shards(ref_dir)) == 3
    return overrides, ref


def test_kill_and_resume_is_identical(resume_setup, tmp_path, monkeypatch):
    overrides, ref = resume_setup
    run_dir = tmp_path / "run"
    calls: list[list[tuple]] = []
    orig_chunk, orig_run = Evaluator.run_chunk, Evaluator.run

    def counting(self, chunk, on_stage=None):
        calls.append([tuple(it.key[k] for k in KEYS) for _, items in chunk for it in items])
        return orig_chunk(self, chunk, on_stage)

    monkeypatch.setattr(Evaluator, "run_chunk", counting)
    monkeypatch.setattr(Evaluator, "run", _killing_run(orig_run))
    with pytest.raises(_Killed):
        evaluate(_cfg(overrides), run_dir)
    assert len(calls) == 1 and len(calls[0]) == 2
    shards = _shards(run_dir)
    assert len(shards) == 1
    assert not (run_dir / "results.parquet").exists()
    first = shards[0]
    stamp = (first.stat().st_mtime_ns, first.read_bytes())
    first_keys = calls[0]

    calls.clear()
    monkeypatch.setattr(Evaluator, "run", orig_run)
    got = _run(overrides, run_dir)
    # the finished chunk was not recomputed, the other two were, once each
    assert len(calls) == 2 and all(len(c) == 2 for c in calls)
    done_keys = [k for c in calls for k in c]
    assert not set(done_keys) & set(first_keys)
    assert len(set(done_keys)) == 4
    assert (first.stat().st_mtime_ns, first.read_bytes()) == stamp
    assert len(_shards(run_dir)) == 3

    assert not got.duplicated(KEYS).any()
    pd.testing.assert_frame_equal(got, ref)  # same order too (chunks merge in work order)
    pd.testing.assert_frame_equal(_sorted(got), _sorted(ref))

    # a third run finds everything done and computes nothing
    calls.clear()
    again = _run(overrides, run_dir)
    assert calls == []
    pd.testing.assert_frame_equal(again, ref)


def test_resume_with_other_chunk_size_is_safe(resume_setup, tmp_path, monkeypatch):
    """Rows are keyed by content per model x scene, not by chunk number, so a resume that chunks the
    remaining work differently produces the same complete table; it never skips or duplicates."""
    overrides, ref = resume_setup
    run_dir = tmp_path / "run"
    monkeypatch.setattr(Evaluator, "run", _killing_run(Evaluator.run))
    with pytest.raises(_Killed):
        evaluate(_cfg(overrides), run_dir)  # chunk 0 = samples 0, 1 done
    monkeypatch.undo()
    other = [o for o in overrides if not o.startswith("chunk_size=")] + ["chunk_size=3"]
    got = _run(other, run_dir)
    assert len(got) == len(ref) and not got.duplicated(KEYS).any()
    pd.testing.assert_frame_equal(_sorted(got), _sorted(ref))


def test_console_script_killed_and_resumed(resume_setup, tmp_path):
    """The console script end to end: SIGKILL after its first shard, rerun, same table as the
    in-process reference (chunk_size is not semantic: 1 here, 2 there)."""
    overrides, ref = resume_setup
    cli = [o for o in overrides if not o.startswith("chunk_size=")] + ["chunk_size=1"]
    run_dir = tmp_path / "run"
    args = cli + [f"hydra.run.dir={run_dir}"]
    exe = [str(JAXEVAL)] if JAXEVAL.exists() else [sys.executable, "-m", "jaxeval.app"]
    proc = subprocess.Popen(exe + args + [f"compile_cache={JIT_CACHE}"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})
    deadline = time.monotonic() + 180
    try:
        while not _shards(run_dir):
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, "no shard appeared"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    n_before = len(_shards(run_dir))
    assert 1 <= n_before < 6, n_before  # killed part way
    assert not (run_dir / "results.parquet").exists()

    done = _cli(args, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    got = pd.read_parquet(run_dir / "results.parquet")
    assert len(_shards(run_dir)) == 6
    assert not list((run_dir / "shards").glob("*.tmp"))
    pd.testing.assert_frame_equal(_sorted(got), _sorted(ref))
    for name in ("summary.csv", "summary.md", "protocol.json"):
        assert (run_dir / name).is_file()
    proto = json.loads((run_dir / "protocol.json").read_text())
    assert proto["config_hash"] == ref["config_hash"].iloc[0]
    assert (run_dir / ".hydra" / "config.yaml").is_file()


# ---------------------------------------------------------------------------------------------
# 3. a different config in the same run directory


def test_other_config_in_same_dir_recomputes_and_resume_false_discards(synth, tmp_path, monkeypatch):
    """A semantic change (the seed) recomputes every group and the tables hold only the new rows; the
    old config's shards stay as a cache (going back computes nothing); resume=false discards all."""
    overrides = synth + ["model=oracle", "dataset.n=3", "chunk_size=1"]
    run_dir = tmp_path / "run"
    calls = []
    orig_chunk = Evaluator.run_chunk

    def counting(self, chunk, on_stage=None):
        calls.append(sum(len(items) for _, items in chunk))
        return orig_chunk(self, chunk, on_stage)

    monkeypatch.setattr(Evaluator, "run_chunk", counting)
    old = _run(overrides, run_dir)
    old_hash = old["config_hash"].iloc[0]
    assert calls == [1, 1, 1] and len(_shards(run_dir)) == 3

    calls.clear()
    changed = overrides + ["seed=1", "chunk_size=2"]
    new = _run(changed, run_dir)
    assert calls == [2, 1]
    new_hash = new["config_hash"].iloc[0]
    assert new_hash != old_hash and (new["config_hash"] == new_hash).all()
    assert len(new) == 3 and not new.duplicated(KEYS).any()
    assert json.loads((run_dir / "protocol.json").read_text())["config_hash"] == new_hash
    report = json.loads((run_dir / "protocol.json").read_text())["resume"]
    assert report == {"groups": 3, "reused": 0, "computed": 3, "dropped": 3}
    # the seed is semantic: the surface samples, hence the distances, changed
    assert not np.allclose(_sorted(new)["cd"], _sorted(old)["cd"])

    calls.clear()  # back to the old config: its groups are all still there
    pd.testing.assert_frame_equal(_run(overrides, run_dir), old)
    assert calls == []

    calls.clear()  # resume=false: every shard is discarded and everything recomputed
    again = _run(changed + ["resume=false"], run_dir)
    assert calls == [2, 1] and len(_shards(run_dir)) == 2
    pd.testing.assert_frame_equal(again, new)


def test_non_semantic_nested_key_resumes_without_recomputing(synth, tmp_path, monkeypatch):
    overrides = synth + ["model=oracle", "dataset.n=2"]
    run_dir = tmp_path / "run"
    ref = _run(overrides, run_dir)
    calls = []
    monkeypatch.setattr(Evaluator, "run_chunk", lambda self, chunk, on_stage=None: calls.append(chunk))
    got = _run(overrides + ["collision.threads=1", "stability.chunk=64", "batch_size=2", "progress=true"], run_dir)
    assert calls == []
    pd.testing.assert_frame_equal(got, ref)


# ---------------------------------------------------------------------------------------------
# 4. bad configs fail fast


@pytest.mark.parametrize("override, message", [
    ("sampling=bogus", "sampling='bogus' must be one of ['area', 'fps']"),
    ("align.stages=[]", "align.stages is empty"),
    ("align.stages=[{n_source:2000,n_target:0,max_iters:5,keep:1}]", "subset sizes exceed n_points=1000"),
    ("align.n_starts=0", "align.n_starts must be >= 1"),
    ("accuracy.threshold_mm=0", "accuracy.threshold_mm=0.0 must be > 0"),
    ("chunk_size=0", "chunk_size=0 must be >= 1"),
    ("align.stages=[{n_source:64}]", "invalid align.stages[0]"),
    ("n_points=many", "n_points='many' is not an integer"),
    ("accuracy.threshold_mm=abc", "accuracy.threshold_mm='abc' is not a number"),
    ("fps_oversample=0", "fps_oversample=0 must be >= 1"),
    ("+collision.threadz=2", "unknown config key collision.threadz; allowed in collision:"),
    ("placement=bogus", "placement='bogus' must be one of ['aligned', 'model']"),
    ("stability.solver=euler", "solver='euler' must be one of"),
    ("occlusion.targets=some", "occlusion.targets='some' must be one of ['full', 'class']"),
    ("stability.thresholds_deg=[5,120]", "stability.thresholds_deg=(5.0, 120.0) must be <= 90"),
    ("+bogus_group=1", "unknown config key bogus_group"),
])
def test_bad_config_fails_before_any_work(tmp_path, override, message):
    # the folder dataset's root does not exist: the config must be rejected before it is opened
    overrides = SMALL + ["dataset=folder", "dataset.root=/nonexistent/dir", override]
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError) as info:
        evaluate(_cfg(overrides), run_dir)
    assert message in str(info.value)
    assert not run_dir.exists()


def test_missing_dataset_root_is_a_dataset_error(tmp_path):
    with pytest.raises(DatasetError, match="/nonexistent/dir"):
        evaluate(_cfg(SMALL + ["dataset=folder", "dataset.root=/nonexistent/dir"]), tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args, message, via", [
    # the console script in a new process (~13 s of imports): the slow tier. The fast tier runs the console
    # script in test_console_script_killed_and_resumed and test_multirun_sweep (exit 0, a kill); its exit 2
    # comes from app.main, tested here in this process
    pytest.param(["sampling=bogus"], "sampling='bogus' must be one of ['area', 'fps']", "console",
                 marks=pytest.mark.slow),
    (["sampling=bogus"], "sampling='bogus' must be one of ['area', 'fps']", "main"),
    (["+collision.threadz=2"], "unknown config key collision.threadz", "main"),
    (["dataset=folder", "dataset.root=/nonexistent/dir"], "dataset root /nonexistent/dir is not a directory", "main"),
    (["n_points=many"], "n_points='many' is not an integer", "main"),
])
def test_console_script_exits_2_with_message(tmp_path, monkeypatch, capsys, args, message, via):
    """A bad value ends the run with exit status 2 and one ``jaxeval: error:`` line, no traceback and
    no outputs. One case runs the installed console script in a new process; the others call its entry
    point (``jaxeval.app.main``, the same Hydra application) in this process, which skips the new
    process's ~15 s of imports."""
    run_dir = tmp_path / "run"
    argv = SMALL_CLI + args + [f"hydra.run.dir={run_dir}"]
    if via == "console":
        res = _cli(argv, tmp_path, timeout=120)
        code, stderr = res.returncode, res.stderr
    else:
        from jaxeval import app

        monkeypatch.chdir(tmp_path)
        monkeypatch.setattr(sys, "argv", ["jaxeval"] + argv + [f"compile_cache={JIT_CACHE}",
                                                               "hydra/job_logging=none", "hydra/hydra_logging=none"])
        with pytest.raises(SystemExit) as exc:
            app.main()
        code, stderr = exc.value.code, capsys.readouterr().err
    assert code == 2, (code, stderr[-3000:])
    assert "jaxeval: error: " in stderr and message in stderr, stderr[-3000:]
    assert "Traceback" not in stderr
    assert not (run_dir / "protocol.json").exists() and not (run_dir / "shards").exists()


# ---------------------------------------------------------------------------------------------
# 5. multirun


def test_multirun_sweep(tmp_path):
    """A 4-point Hydra sweep, run by the local joblib launcher (conf/hydra/launcher/local.yaml) in two
    parallel worker processes when it is installed: one complete run directory per point."""
    sweep = tmp_path / "sweep"
    try:
        import hydra_plugins.hydra_joblib_launcher  # noqa: F401

        launcher = ["hydra/launcher=local", "hydra.launcher.n_jobs=2"]
    except ImportError:
        launcher = []
    res = _cli(["-m", "model=oracle,inflated", "accuracy.threshold_mm=1,5", "dataset=objects", "dataset.n=2",
                *launcher, *SMALL_CLI, f"hydra.sweep.dir={sweep}"], tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    if launcher:
        assert "Joblib" in res.stdout + res.stderr  # the joblib launcher ran the jobs
    jobs = sorted(p.parent for p in sweep.rglob("results.parquet"))
    assert len(jobs) == 4, [str(j) for j in jobs]
    index = json.loads((sweep / "sweep.json").read_text())  # the Hydra callback's index of the sweep
    assert index["n_jobs"] == index["n_finished"] == 4
    assert sorted(j["dir"] for j in index["jobs"]) == sorted(j.name for j in jobs)
    for j in jobs:  # readable names: the swept values survive the long constant overrides
        assert "model=" in j.name and "accuracy.threshold_mm=" in j.name, j.name
    got = {}
    for job in jobs:
        proto = json.loads((job / "protocol.json").read_text())
        (model,) = proto["models"]
        thr = proto["protocol"]["d1_threshold_m"]
        df = pd.read_parquet(job / "results.parquet")
        summary = pd.read_csv(job / "summary.csv")
        assert len(df) == 2 and (df["model"] == model).all() and (df["status"] == "ok").all()
        assert summary["model"].tolist() == [model]
        share = float(summary["d1_share"].iloc[0])
        assert share == pytest.approx(float((df["cd"] <= thr).mean()))
        assert (df["d1_pass"] == (df["cd"] <= thr)).all()
        got[(model, round(thr * 1000))] = (share, _sorted(df))
    assert set(got) == {(m, t) for m in ("oracle", "inflated") for t in (1, 5)}
    for model in ("oracle", "inflated"):
        (s1, d1), (s5, d5) = got[(model, 1)], got[(model, 5)]
        # the threshold only moves the verdict: the distances are the same in both jobs
        np.testing.assert_array_equal(d1["cd"].to_numpy(), d5["cd"].to_numpy())
        assert s1 <= s5
    # at 1000 points even the exact surface sits 2-4 mm off (sampling): none meets 1 mm, all meet 5 mm
    assert got[("oracle", 1)][0] == 0.0 and got[("oracle", 5)][0] == 1.0


# ---------------------------------------------------------------------------------------------
# 6. summary statistics


def _wilson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    z = norm.ppf(1 - (1 - conf) / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (0, 10), (3, 10), (10, 10), (7, 20), (50, 100), (1, 1000)])
def test_wilson_interval_matches_formula(k, n):
    lo, hi = wilson_interval(k, n)
    elo, ehi = _wilson(k, n)
    assert lo == pytest.approx(elo, abs=1e-12) and hi == pytest.approx(ehi, abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    lo90, hi90 = wilson_interval(k, n, confidence=0.90)
    assert (lo90, hi90) == pytest.approx(_wilson(k, n, 0.90), abs=1e-12)
    assert lo90 >= lo - 1e-15 and hi90 <= hi + 1e-15


def test_wilson_interval_known_value_and_empty():
    # 3 of 10 at 95%: the textbook Wilson interval [0.1078, 0.6032]
    lo, hi = wilson_interval(3, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.1078, 0.6032)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_summarise_counts_failed_rows_as_not_meeting_d1():
    mm = 1e-3
    rows = [
        ("a", "ok", 1 * mm, 3 * mm), ("a", "ok", 4 * mm, 9 * mm), ("a", "ok", 6 * mm, 12 * mm),
        ("a", "missing_recon", np.nan, np.nan), ("a", "unreadable", np.nan, np.nan),
        # a failed row that carries a small distance anyway must still not count
        ("a", "numerical_error", 0.5 * mm, np.nan),
        ("b", "zero_area", np.nan, np.nan), ("b", "missing_recon", np.nan, np.nan),
    ]
    df = pd.DataFrame([{"model": m, "dataset": "d", "scene_id": None, "object_id": f"o{i}", "status": s,
                        "reason": "" if s == "ok" else "x", "cd": cd, "cd_max": cdm}
                       for i, (m, s, cd, cdm) in enumerate(rows)])
    summary = summarise(df, 5 * mm).set_index("model")
    a, b = summary.loc["a"], summary.loc["b"]
    assert (a["n"], a["n_ok"], a["n_failed"]) == (6, 3, 3)
    assert a["d1_share"] == pytest.approx(2 / 6)
    assert (a["d1_ci_low"], a["d1_ci_high"]) == pytest.approx(_wilson(2, 6), abs=1e-12)
    # five-number summaries from ok rows only
    assert (a["cd_min"], a["cd_median"], a["cd_max"]) == pytest.approx((1 * mm, 4 * mm, 6 * mm))
    assert a["cd_max_median"] == pytest.approx(9 * mm)
    assert (b["n"], b["n_ok"], b["n_failed"]) == (2, 0, 2)
    assert b["d1_share"] == 0.0 and math.isnan(b["cd_median"])
    assert (b["d1_ci_low"], b["d1_ci_high"]) == pytest.approx(_wilson(0, 2), abs=1e-12)
    # threshold inclusive: cd == threshold meets D1
    assert summarise(df, 4 * mm).set_index("model").loc["a", "d1_share"] == pytest.approx(2 / 6)
    assert summarise(df, 3.9 * mm).set_index("model").loc["a", "d1_share"] == pytest.approx(1 / 6)


def test_run_directory_names_stay_short():
    from jaxeval.app import short_dirname

    assert short_dirname("") == "default"
    assert short_dirname("model=oracle,seed=1") == "model=oracle,seed=1"
    long = "align.stages=[" + ",".join("{n_source:64,n_target:256,max_iters:10,keep:4}" for _ in range(8)) + "]"
    a, b = short_dirname(long), short_dirname(long + "x")
    assert len(a) <= 150 and a != b and "/" not in short_dirname("dataset.root=/a/b")
    # a long constant override never hides the short (swept) values
    name = short_dirname(long + ",model=oracle,seed=1")
    assert name.startswith("model=oracle,seed=1,+1-") and len(name) <= 150


def test_compile_cache_keeps_a_cache_the_process_configured(tmp_path, monkeypatch):
    """``compile_cache`` applies when the process has no cache of its own (the CLI); a cache the
    embedding process configured (this test session's, tests/conftest.py) is kept with its threshold;
    the threshold is 0.5 s unless JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise."""
    import jax

    from jaxeval import app

    before = jax.config.jax_compilation_cache_dir
    threshold = jax.config.jax_persistent_cache_min_compile_time_secs
    assert before, "tests/conftest.py configures a cache"
    assert app.use_compile_cache(str(tmp_path / "c")) == before
    assert jax.config.jax_compilation_cache_dir == before and not (tmp_path / "c").exists()
    assert jax.config.jax_persistent_cache_min_compile_time_secs == threshold
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        got = app.use_compile_cache(str(tmp_path / "c"))
        assert got == str((tmp_path / "c").resolve()) and (tmp_path / "c").is_dir()
        assert jax.config.jax_compilation_cache_dir == got
        assert jax.config.jax_persistent_cache_min_compile_time_secs == threshold  # the variable is set here
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.delenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
        assert app.use_compile_cache(str(tmp_path / "c")) == got
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.5
        # a later run in the same process keeps that folder (JAX opens it once)
        assert app.use_compile_cache(str(tmp_path / "d")) == got and not (tmp_path / "d").exists()
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", threshold)
