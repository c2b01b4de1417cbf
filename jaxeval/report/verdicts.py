"""The per-model verdict table (PROTOCOL.md 10), assembled from every plugin's ``verdict`` cells.

A cell is ``jaxeval.stats.share``'s {k, n, share, ci_low, ci_high[, n_na]}. A desideratum a plugin did
not measure, or could evaluate on nothing (``n == 0``), reads ``n/a`` with the count not evaluable:
never a pass."""
from __future__ import annotations

import pandas as pd

from ..stats import format_cell

NOTES = ("\nShares meeting each desideratum with 95% Wilson intervals; `n/a`: not measured or nothing "
         "evaluable (the count not evaluable is given and never counted as a pass). D1: objects with "
         "cd <= threshold (failed rows count as not met). D2: scenes with at least one GT pair where no "
         "reconstructed pair collides (GT control: the ground truth's own pairs). D3: objects resting on the "
         "table with a stable candidate within the tilt threshold. D4: objects whose occluded-part Chamfer is "
         "at most the threshold above the visible part. D5: scenes reconstructed within the time budget.\n")
ORDER = ("D1", "D2", "D2 GT control", "D3", "D4", "D5")


def merge(cells_by_plugin: list[dict[str, dict]], models: list[str]) -> list[dict]:
    """One dict per model: {"model", <column>: cell, ...} in plugin order."""
    out = []
    for m in models:
        row: dict = {"model": m}
        for cells in cells_by_plugin:
            row.update(cells.get(m, {}))
        out.append(row)
    return out


def columns(table: list[dict]) -> list[str]:
    cols: list[str] = []
    for r in table:
        for c in r:
            if c != "model" and c not in cols:
                cols.append(c)
    return sorted(cols, key=lambda c: next((i for i, p in enumerate(ORDER) if c.startswith(p)), len(ORDER)))


def verdict_markdown(table: list[dict], expected: tuple[str, ...] = ("D1", "D2", "D3", "D4", "D5")) -> str:
    cols = columns(table)
    for e in expected:  # a desideratum this run did not measure still gets its column: n/a
        if not any(c.startswith(e) for c in cols):
            cols.append(e)
    cols = sorted(cols, key=lambda c: next((i for i, p in enumerate(ORDER) if c.startswith(p)), len(ORDER)))
    lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for r in table:
        lines.append(f"| {r['model']} | " + " | ".join(format_cell(r.get(c)) for c in cols) + " |")
    return "\n".join(lines) + "\n" + NOTES


def verdict_frame(table: list[dict]) -> pd.DataFrame:
    """Flat frame (one row per model, columns <desideratum>_{share,ci_low,ci_high,k,n,n_na}) for CSV."""
    rows = []
    for r in table:
        flat = {"model": r["model"]}
        for c, cell in r.items():
            if c == "model" or cell is None:
                continue
            key = c.replace(" ", "_").replace("@", "at")
            flat.update({f"{key}_{k}": v for k, v in cell.items()})
        rows.append(flat)
    return pd.DataFrame(rows)
