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
        # D3: objects resting on the table at their GT pose; a reconstruction that could not be
        # simulated (missing, failed) counts as not stable, like summarise_d3
        on_table = ~g["d3_excluded"].fillna(False).astype(bool) if "d3_excluded" in g else pd.Series(True, g.index)
        if "d3_status" in g:
            on_table &= g["d3_status"].fillna("") != "disabled"
        for t in d3_thresholds(g):
            passed = g[f"d3_pass_{t}"].fillna(False).astype(bool) & on_table
            row[f"D3 @{t} deg"] = _share(int(passed.sum()), int(on_table.sum()))
            gcol = f"gt_d3_pass_{t}"
            if gcol in g.columns:
                gpass = g[gcol].fillna(False).astype(bool) & on_table
                row[f"D3 @{t} deg GT control"] = _share(int(gpass.sum()), int(on_table.sum()))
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


def _ci(low, high) -> list[str]:
    """"[lo, hi]" percent strings of two columns of interval bounds (0-1)."""
    return [f"[{a * 100:.0f}, {b * 100:.0f}]" for a, b in zip(low, high)]


def _md_table(df: pd.DataFrame, cols: list[tuple[str, str, str]]) -> str:
    """Markdown of ``df`` with (column, header, format) triples; fmt "pct" (0-1 -> %), "mm", or a format spec."""
    lines = ["| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c, _, fmt in cols:
            v = r.get(c)
            if v is None or (isinstance(v, float) and not np.isfinite(v)):
                cells.append("n/a")
            elif fmt == "pct":
                cells.append(f"{v * 100:.0f}%")
            elif fmt == "mm":
                cells.append(f"{v * 1000:.2f}")
            else:
                cells.append(format(v, fmt))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def metric_sections(results: pd.DataFrame, scenes: pd.DataFrame | None) -> str:
    """Markdown sections of the per-desideratum summaries that this run measured (D2, D3, D4)."""
    out = []
    if scenes is not None and len(scenes) and "d2_pass" in scenes.columns:
        from ..metrics.collision import summarise as d2_summary

        s = pd.DataFrame(d2_summary(scenes.to_dict("records")))
        s["d2_ci"], s["gt_ci"] = _ci(s["d2_ci_low"], s["d2_ci_high"]), _ci(s["gt_ci_low"], s["gt_ci_high"])
        out.append("## D2 collisions (scenes with a colliding reconstructed pair)\n\n" + _md_table(s, [
            ("model", "model", ""), ("n_scenes", "scenes", "d"), ("n_scenes_with_pairs", "with pairs", "d"),
            ("n_incomplete", "incomplete", "d"), ("d2_collide_share", "colliding", "pct"), ("d2_ci", "95% CI", ""),
            ("gt_collide_share", "GT control colliding", "pct"), ("gt_ci", "95% CI", "")]))
    thresholds = d3_thresholds(results)
    if thresholds:
        from ..metrics.stability import summarise_d3

        s = summarise_d3(results, [float(t) for t in thresholds])
        cols = [("model", "model", ""), ("d3_n", "objects on the table", "d"), ("d3_n_ok", "simulated", "d")]
        for t in thresholds:
            s[f"ci_{t}"] = _ci(s[f"d3_ci_low_{t}"], s[f"d3_ci_high_{t}"])
            cols += [(f"d3_share_{t}", f"stable @{t} deg", "pct"), (f"ci_{t}", "95% CI", "")]
        out.append("## D3 stability (share of objects with a stable resting pose near the scene pose)\n\n"
                   + _md_table(s, cols))
    if "d4_pass" in results.columns:
        from ..metrics.occlusion import summarise as d4_summary

        d = results[[c for c in ("model", "d4_status", "d4_evaluable", "d4_increase", "d4_pass") if c in results]]
        d = d.rename(columns={"d4_status": "status"})
        d = d.assign(d4_evaluable=d["d4_evaluable"].fillna(False).astype(bool))
        s = d4_summary(d)
        s["ci"] = _ci(s["d4_ci_low"], s["d4_ci_high"])
        out.append("## D4 occlusion (occluded-part Chamfer relative to the visible part)\n\n" + _md_table(s, [
            ("model", "model", ""), ("n", "objects", "d"), ("n_evaluable", "evaluable", "d"),
            ("d4_increase_q25", "increase q25", "+.0%"), ("d4_increase_median", "median", "+.0%"),
            ("d4_increase_q75", "q75", "+.0%"), ("d4_share", "meeting D4", "pct"), ("ci", "95% CI", "")]))
    return "\n".join(out)
