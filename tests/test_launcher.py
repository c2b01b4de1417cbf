"""The benchmark front end dispatches workload modules. (The joblib launcher's sweep is checked by
tests/test_runner.py::test_multirun_sweep, which runs its four points in two worker processes.)"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

JAXEVAL = Path(sys.executable).with_name("jaxeval")
CONF = Path(__file__).resolve().parents[1] / "conf"


def _objects_dataset() -> str:
    """The dataset group option of the procedural object set (SyntheticObjects)."""
    for p in sorted((CONF / "dataset").glob("*.yaml")):
        if "SyntheticObjects" in p.read_text():
            return p.stem
    pytest.skip("no SyntheticObjects dataset config")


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
