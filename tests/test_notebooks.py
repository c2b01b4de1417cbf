"""The notebooks run end to end (nbclient, a real kernel) on small inputs, and their results are checked."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from report_fixtures import base_config, write_run

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks"


def _run(name: str, env: dict, tmp_path: Path, timeout: int = 240):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NB / name, as_version=4)
    old = {k: os.environ.get(k) for k in (*env, "PYTHONPATH")}
    os.environ.update(env)
    # the kernel imports this checkout's jaxeval
    os.environ["PYTHONPATH"] = str(ROOT) + (os.pathsep + old["PYTHONPATH"] if old["PYTHONPATH"] else "")
    try:
        client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        client.execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return nb


def _outputs(nb) -> str:
    text = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            text.append(o.get("text", "") or json.dumps(o.get("data", {}).get("text/plain", "")))
    return "\n".join(text)


def test_threshold_sensitivity_reads_a_finished_run(tmp_path):
    run = write_run(tmp_path / "run", [], base_config(), picture=False)
    nb = _run("threshold_sensitivity.ipynb", {"JAXEVAL_RUN": str(run)}, tmp_path)
    out = _outputs(nb)
    assert "10 object rows, 1 run(s)" in out
    # the D1 table at 1/5/10 mm: oracle's cd are ~2, 4, 6, 8 mm plus a failed row -> 0, 2/5, 4/5;
    # inflated's ~4, 8, 12, 16 mm -> 0, 1/5, 2/5
    d1 = nb.cells[3]["outputs"][0]["data"]["text/plain"].splitlines()
    oracle = next(l for l in d1 if l.startswith("oracle")).split()
    inflated = next(l for l in d1 if l.startswith("inflated")).split()
    assert [float(x) for x in oracle[1:]] == [0.0, 0.4, 0.8]
    assert [float(x) for x in inflated[1:]] == [0.0, 0.2, 0.4]
    # D3 (known cases in report_fixtures.D3_CASES): @5 1 of 5, @20 2 of 5 for both models
    d3 = nb.cells[6]["outputs"][0]["data"]["text/plain"].splitlines()
    assert [float(x) for x in next(l for l in d3 if l.startswith("oracle")).split()[1:]] == [0.2, 0.4]
    d4 = nb.cells[8]["outputs"][0]["data"]["text/plain"]
    assert "ratio" in d4


def test_training_loop_fits_and_checkpoints(tmp_path):
    nb = _run("training_loop.ipynb", {"JAXEVAL_NB_PHYSICS": "0", "JAXEVAL_NB_STEPS": "150"}, tmp_path)
    out = _outputs(nb)
    assert "before:" in out and "after:" in out and "restored step 150" in out
    assert "skipped (JAXEVAL_NB_PHYSICS=0)" in out


@pytest.mark.slow
def test_training_loop_with_the_tilt_loss_and_d3(tmp_path):
    nb = _run("training_loop.ipynb", {"JAXEVAL_NB_PHYSICS": "1", "JAXEVAL_NB_STEPS": "60"}, tmp_path, timeout=1200)
    out = _outputs(nb)
    assert "'D3': True" in out or "'D3': False" in out
