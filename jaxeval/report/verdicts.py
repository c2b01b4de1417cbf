"""The per-model D1-D5 verdict table (PROTOCOL.md 10): share of objects/scenes meeting each
desideratum with a 95% Wilson interval, and the ground-truth control beside it where there is one.

Inputs are the run's tables: ``results`` (one row per object), ``scenes`` (D2, one row per scene and
model). A desideratum whose columns are absent (switched off, or no scenes) reads "n/a".
"""
from __future__ import annotations

import re

import numpy as np
import pandas as pd

from .summary import wilson_interval


def _share(k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {"k": int(k), "n": int(n), "share": k / n if n else np.nan, "ci_low": lo, "ci_high": hi}


def _fmt(cell: dict | None) -> str:
    if not cell or not cell["n"]:
        return "n/a"
    return f"{cell['share'] * 100:.0f}% [{cell['ci_low'] * 100:.0f}, {cell['ci_high'] * 100:.0f}] (n={cell['n']})"


def d3_thresholds(df: pd.DataFrame) -> list[str]:
    """Threshold suffixes of the ``d3_pass_<deg>`` columns, in numeric order."""
    got = [m.group(1) for c in df.columns if (m := re.fullmatch(r"d3_pass_(\d+(?:\.\d+)?)", c))]
    return sorted(got, key=float)


def verdict_table(results: pd.DataFrame, scenes: pd.DataFrame | None, d1_threshold: float) -> list[dict]:
    """One dict per model: {"model", "D1": cell, "D2": cell, "D2 control": cell, "D3@<deg>": cell, ...}
    where a cell is {k, n, share, ci_low, ci_high} or None."""
    out = []
    for model, g in results.groupby("model", sort=True):
        row: dict = {"model": model}
        ok = g["status"] == "ok"
        row["D1"] = _share(int((ok & (g.get("cd", pd.Series(np.nan, g.index)) <= d1_threshold)).sum()), len(g))
        if scenes is not None and len(scenes) and "d2_pass" in scenes.columns:
            s = scenes[scenes["model"] == model]
            row["D2"] = _share(int(s["d2_pass"].fillna(False).astype(bool).sum()), len(s))
            row["D2 GT control"] = _share(int((~s["gt_collision"].fillna(False).astype(bool)).sum()), len(s))
        for t in d3_thresholds(g):
            col = g[f"d3_pass_{t}"]
            eligible = col.notna()
            row[f"D3 @{t} deg"] = _share(int(col[eligible].astype(bool).sum()), int(eligible.sum()))
            gcol = f"gt_d3_pass_{t}"
            if gcol in g.columns:
                ge = g[gcol].notna()
                row[f"D3 @{t} deg GT control"] = _share(int(g.loc[ge, gcol].astype(bool).sum()), int(ge.sum()))
        if "d4_pass" in g.columns:
            col = g["d4_pass"]
            eligible = col.notna()
            row["D4"] = _share(int(col[eligible].astype(bool).sum()), int(eligible.sum()))
        if "d5_pass" in g.columns:
            col = g["d5_pass"]
            row["D5"] = _share(int(col.fillna(False).astype(bool).sum()), len(col))
        out.append(row)
    return out


def verdict_markdown(table: list[dict]) -> str:
    cols = []
    for r in table:
        for c in r:
            if c != "model" and c not in cols:
                cols.append(c)
    order = ["D1", "D2", "D2 GT control"] + sorted([c for c in cols if c.startswith("D3")],
                                                   key=lambda c: (float(c.split("@")[1].split()[0]), "GT" in c)) \
        + ["D4", "D5"]
    cols = [c for c in order if c in cols] + [c for c in cols if c not in order]
    lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for r in table:
        lines.append(f"| {r['model']} | " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
    notes = ("\nShares meeting each desideratum with 95% Wilson intervals. D1: objects with cd <= threshold "
             "(failed rows count as not met). D2: scenes where no reconstructed neighbour pair collides "
             "(GT control: the ground truth's own pairs, annotation noise). D3: objects resting on the table "
             "with a stable candidate within the tilt threshold. D4: objects whose occluded-part Chamfer is at "
             "most the threshold above the visible-part Chamfer. n/a: not measured in this run.\n")
    return "\n".join(lines) + "\n" + notes


def verdict_frame(table: list[dict]) -> pd.DataFrame:
    """Flat frame (one row per model, columns <desideratum>_{share,ci_low,ci_high,k,n}) for CSV."""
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
