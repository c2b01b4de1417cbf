"""Per-model summaries of a results table (PROTOCOL.md 10)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import binomtest


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (scipy); (nan, nan) when n == 0."""
    if n == 0:
        return float("nan"), float("nan")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _five(x: pd.Series, prefix: str) -> dict:
    x = x.dropna().to_numpy(float)
    if len(x) == 0:
        return {f"{prefix}_{k}": np.nan for k in ("min", "q25", "median", "q75", "max")}
    q = np.quantile(x, [0.0, 0.25, 0.5, 0.75, 1.0])
    return dict(zip([f"{prefix}_{k}" for k in ("min", "q25", "median", "q75", "max")], q))


def summarise(df: pd.DataFrame, d1_threshold: float) -> pd.DataFrame:
    """One row per model: counts, five-number summaries of cd and cd_max (metres), and the share
    meeting D1 (cd <= threshold) with its 95% Wilson interval. Rows whose status is not ``ok``
    (missing or broken reconstructions) count as not meeting D1: such a mesh cannot be simulated."""
    rows = []
    for model, g in df.groupby("model", sort=True):
        ok = g[g["status"] == "ok"]
        n = len(g)
        k = int((ok["cd"] <= d1_threshold).sum()) if len(ok) else 0
        lo, hi = wilson_interval(k, n)
        row = {"model": model, "n": n, "n_ok": len(ok), "n_failed": n - len(ok)}
        row.update(_five(ok["cd"] if len(ok) else pd.Series(dtype=float), "cd"))
        row.update(_five(ok["cd_max"] if len(ok) else pd.Series(dtype=float), "cd_max"))
        row.update({"d1_share": k / n if n else np.nan, "d1_ci_low": lo, "d1_ci_high": hi})
        rows.append(row)
    return pd.DataFrame(rows)


def to_markdown(summary: pd.DataFrame, d1_threshold: float) -> str:
    """Human table: lengths in millimetres, shares in percent."""
    head = ("| model | n | ok | cd min | cd q25 | cd median | cd q75 | cd max | cd_max median | "
            f"D1 (cd <= {d1_threshold * 1000:g} mm) [95% CI] |")
    lines = [head, "|" + "---|" * 10]
    for r in summary.itertuples():
        mm = lambda v: "nan" if not np.isfinite(v) else f"{v * 1000:.2f}"  # noqa: E731
        share = "nan" if not np.isfinite(r.d1_share) else \
            f"{r.d1_share * 100:.0f}% [{r.d1_ci_low * 100:.0f}, {r.d1_ci_high * 100:.0f}]"
        lines.append(f"| {r.model} | {r.n} | {r.n_ok} | {mm(r.cd_min)} | {mm(r.cd_q25)} | {mm(r.cd_median)} | "
                     f"{mm(r.cd_q75)} | {mm(r.cd_max)} | {mm(r.cd_max_median)} | {share} |")
    return "\n".join(lines) + "\n\nLengths in millimetres. Failed rows (status != ok) count as not meeting D1.\n"


def write_summary(df: pd.DataFrame, run_dir: str | Path, d1_threshold: float) -> tuple[pd.DataFrame, str]:
    """Write summary.csv, summary.md (D1 five-number summaries, then the D1-D5 verdict table) and
    verdicts.csv into run_dir; reads the run's ``scenes.parquet`` (D2) when present.
    Returns (summary, markdown)."""
    from .verdicts import metric_sections, verdict_frame, verdict_markdown, verdict_table

    run_dir = Path(run_dir)
    summary = summarise(df, d1_threshold)
    summary.to_csv(run_dir / "summary.csv", index=False)
    scenes_path = run_dir / "scenes.parquet"
    scenes = pd.read_parquet(scenes_path) if scenes_path.exists() else None
    table = verdict_table(df, scenes, d1_threshold) if len(df) else []
    verdict_frame(table).to_csv(run_dir / "verdicts.csv", index=False)
    md = "## D1 accuracy\n\n" + to_markdown(summary, d1_threshold) + "\n" + metric_sections(df, scenes) \
        + "\n## Verdicts (D1-D5)\n\n" + verdict_markdown(table)
    (run_dir / "summary.md").write_text(md)
    return summary, md
