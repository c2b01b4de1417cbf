"""A Hydra sweep through the local joblib launcher (conf/hydra/launcher/local.yaml): two jobs in
parallel worker processes, each with its own complete run directory."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

JAXEVAL = Path(sys.executable).with_name("jaxeval")
CONF = Path(__file__).resolve().parents[1] / "conf"


def _objects_dataset() -> str:
    """The dataset group option of the procedural object set (SyntheticObjects)."""
    for p in sorted((CONF / "dataset").glob("*.yaml")):
        if "SyntheticObjects" in p.read_text():
            return p.stem
    pytest.skip("no SyntheticObjects dataset config")


TINY = ["dataset.n=2", "model=oracle", "n_points=256", "align=exhaustive", "align.n_starts=8",
        "align.stages.0.max_iters=10", "progress=false", "summary_print=false"]


def test_joblib_launcher_runs_a_sweep_in_parallel_workers(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    exe = [str(JAXEVAL)] if JAXEVAL.exists() else [sys.executable, "-m", "jaxeval.app"]
    sweep = tmp_path / "sweep"
    res = subprocess.run(exe + ["-m", "hydra/launcher=local", "hydra.launcher.n_jobs=2",
                                "accuracy.threshold_mm=1,5", f"dataset={_objects_dataset()}", *TINY, f"hydra.sweep.dir={sweep}"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=400,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Joblib" in res.stdout + res.stderr  # the joblib launcher ran the jobs
    jobs = sorted(p.parent for p in sweep.rglob("results.parquet"))
    assert len(jobs) == 2, [str(j) for j in jobs]
    tables = [pd.read_parquet(j / "results.parquet") for j in jobs]
    for t in tables:
        assert len(t) == 2 and (t["status"] == "ok").all()
    # the threshold only changes the verdict, not the distances
    a, b = (t.sort_values("object_id")["cd"].to_numpy() for t in tables)
    assert (a == b).all()


def test_bench_dispatches_other_workload_modules(monkeypatch):
    """`python -m jaxeval.bench WORKLOAD` runs jaxeval/bench/WORKLOAD.py's main(argv) for workloads
    it does not know itself (how the collision and stability benchmarks register)."""
    import types

    from jaxeval.bench import __main__ as bench

    seen = []
    mod = types.ModuleType("jaxeval.bench.fake_workload")
    mod.main = lambda argv=None: seen.append(argv)
    monkeypatch.setitem(sys.modules, "jaxeval.bench.fake_workload", mod)
    bench.main(["fake_workload", "--pairs", "3"])
    assert seen == [["--pairs", "3"]]
    with pytest.raises(SystemExit, match="unknown workload"):
        bench.main(["no_such_workload"])
