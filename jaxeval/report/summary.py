"""summary.md, summary.csv and verdicts.csv of a finished run: every plugin's section, then the
per-model verdict table (a step after the run: it reads only the tables)."""
from __future__ import annotations

from pathlib import Path

from ..plugin import Tables
from ..stats import wilson_interval  # noqa: F401  (re-exported for notebooks)
from ..validate import units_summary
from .verdicts import merge, verdict_frame, verdict_markdown


def write_summary(tables: Tables, run_dir: str | Path, plugins: list[tuple[type, object]],
                  skipped: dict[str, str] | None = None) -> str:
    """Write summary.md / summary.csv (D1) / verdicts.csv into ``run_dir`` from ``tables`` and the run's
    (plugin class, config) pairs; ``skipped``: desideratum -> why it was not evaluated (listed in the
    summary). Returns the markdown."""
    from ..metrics.accuracy import summarise

    run_dir = Path(run_dir)
    acc = next((c for p, c in plugins if p.name == "accuracy"), None)
    if acc is not None and len(tables.objects):
        summarise(tables.objects, acc.threshold_mm / 1000.0).to_csv(run_dir / "summary.csv", index=False)
    sections = [p.summary(tables, c) for p, c in plugins]
    models = sorted(tables.objects["model"].unique()) if len(tables.objects) else []
    table = merge([p.verdict(tables, c) for p, c in plugins], models) if models else []
    verdict_frame(table).to_csv(run_dir / "verdicts.csv", index=False)
    md = "\n".join(s for s in sections if s)
    units = units_summary(tables.objects)
    if units:
        md += "\n## Units\n\n" + units + "\n"
    if skipped:
        md += "\n## Not evaluated in this run\n\n" + "".join(f"- {k}: {v}\n" for k, v in skipped.items())
    md += "\n## Verdicts (D1-D5)\n\n" + verdict_markdown(table)
    (run_dir / "summary.md").write_text(md)
    return md
