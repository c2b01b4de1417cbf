"""A Hydra callback that indexes a multirun sweep: ``<sweep dir>/sweep.json`` lists every job (its run
directory, the overrides that made it, its config hash, whether it finished), so ``jaxeval report``
and notebooks read the sweep as one table. The sweep folder is named by the sweep's own overrides
(``conf/config.yaml``: ``jaxeval_sweepname``), so one sweep never overwrites another's index and
rerunning a sweep command resumes it in place."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback


def index_sweep(sweep_dir: str | Path, argv: list[str] | None = None) -> dict:
    """Scan ``sweep_dir`` for job run directories and write ``sweep.json`` (atomic). Returns it."""
    import yaml

    from .store import write_json

    sweep_dir = Path(sweep_dir)
    jobs = []
    for hydra_dir in sorted(sweep_dir.glob("*/.hydra")):
        run = hydra_dir.parent
        over_file = hydra_dir / "overrides.yaml"
        overrides = yaml.safe_load(over_file.read_text()) if over_file.is_file() else []
        card = {}
        if (run / "protocol.json").is_file():
            try:
                card = json.loads((run / "protocol.json").read_text())
            except ValueError:
                card = {}
        jobs.append({"dir": run.name, "overrides": overrides, "config_hash": card.get("config_hash"),
                     "models": card.get("models"), "finished": (run / "summary.md").is_file(),
                     "resume": card.get("resume")})
    index = {"sweep_dir": str(sweep_dir), "argv": list(sys.argv[1:] if argv is None else argv), "jobs": jobs,
             "n_jobs": len(jobs), "n_finished": sum(j["finished"] for j in jobs)}
    write_json(sweep_dir / "sweep.json", index)
    return index


class SweepIndex(Callback):
    """``hydra.callbacks.sweep_index`` (conf/config.yaml): writes sweep.json when a multirun ends."""

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        index_sweep(config.hydra.sweep.dir)
