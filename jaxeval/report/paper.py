"""The paper's subsets, verdicts across a sweep, and its figures (matplotlib; PNG + PDF + the CSV behind each).

Subsets (each recorded in the report's protocol card, ``subsets``):

- **D1, paper**: objects "entirely visible except for self-occlusion": ``visib_fract >=
  visible_fraction`` (default 0.95; ``visib_fract`` is the visible share of the object's unoccluded
  silhouette, so self-occlusion does not lower it). Rows without a visible fraction are left out and
  counted (``n_excluded``). **D1, all objects** (jaxeval's view) stays beside it.
- **D4, paper**: partially occluded objects (``d4_evaluable`` and ``occlusion_fraction > 0``); per
  model the median Chamfer of the occluded parts against the median of the visible parts, increase =
  median_occ / median_vis - 1 with a percentile-bootstrap 95% interval over objects; met if the
  increase is at most the D4 ratio - 1. **D4, share** (jaxeval's per-object view) beside it.
- **D2, paper**: scenes that have at least one neighbour pair; a scene without pairs is reported
  (``n_no_pairs``), not passed. **D2, all scenes** (jaxeval's view: no pair = pass) beside it.

Figure names follow the paper (``ycb_chamfer``, ``collision_pie``, ``ycb_stability``, ...): the
dataset tag is ``ycb`` for ``ycbv``/``bop``, ``aria`` for ``adt``, else the dataset's name. Grasp and
D5 figures are drawn only when their tables (``grasps.parquet``, ``timing.parquet``) exist.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..stats import share, wilson_interval
from .sweep import Sweep, d3_pass_at, d4_pass_at, d5_pass_at, scene_times

GROUP = ["point", "dataset", "model"]


@dataclass(frozen=True)
class ReportConfig:
    """Thresholds re-applied from stored columns (None: each run's own config) and the subsets.

    d1_mm: D1 threshold (mm); d3_deg: D3 tilt thresholds (degrees); d4_ratio: D4 occluded/visible
    ratio; d5_s: D5 seconds per scene; visible_fraction: the D1 paper subset; bootstrap: resamples of
    the D4 paper statistic's interval; seed: its generator; worst: objects listed per model."""

    d1_mm: float | None = None
    d3_deg: tuple[float, ...] = (5.0, 20.0)
    d4_ratio: float | None = None
    d5_s: float = 2.0
    visible_fraction: float = 0.95
    bootstrap: int = 1000
    seed: int = 0
    worst: int = 5


def dataset_tag(name: str) -> str:
    n = str(name).lower()
    if n in ("ycbv", "bop", "ycb", "ycb_video"):
        return "ycb"
    if n in ("adt", "aria"):
        return "aria"
    return re.sub(r"[^a-z0-9_]+", "_", n)


def _run_value(sweep: Sweep, run: str, key: str, default):
    v = sweep.config(run, key, default)
    return default if v is None else v


def annotate(sweep: Sweep, cfg: ReportConfig) -> pd.DataFrame:
    """The object table with re-applied verdict columns: ``r_d1_pass``, ``r_d3_pass_<t>``,
    ``r_gt_d3_pass_<t>``, ``r_d4_pass``, the subsets ``in_d1_paper``, ``in_d4_paper``, and the
    thresholds used (``r_d1_mm``, ``r_d4_ratio``)."""
    o = sweep.objects.copy()
    mm = o["run"].map(lambda r: float(cfg.d1_mm if cfg.d1_mm is not None
                                      else _run_value(sweep, r, "metric.d1_threshold_mm", 5.0)))
    o["r_d1_mm"] = mm
    o["r_d1_pass"] = (o["status"] == "ok") & (pd.to_numeric(o.get("cd"), errors="coerce") <= mm / 1000.0)
    if "visib_fract" in o:
        vf = pd.to_numeric(o["visib_fract"], errors="coerce")
        o["in_d1_paper"] = vf >= cfg.visible_fraction
    else:
        o["in_d1_paper"] = True
    if "d3_candidate_tilt_deg" in o:
        for t in cfg.d3_deg:
            o[f"r_d3_pass_{t:g}"] = d3_pass_at(o, t, cards=sweep)
            if "gt_d3_candidate_tilt_deg" in o:
                o[f"r_gt_d3_pass_{t:g}"] = d3_pass_at(o, t, prefix="gt_d3_", cards=sweep)
    ratio = o["run"].map(lambda r: float(cfg.d4_ratio if cfg.d4_ratio is not None
                                         else _run_value(sweep, r, "occlusion.threshold", 1.1)))
    o["r_d4_ratio"] = ratio
    if "d4_cd_occluded" in o:
        passes = pd.Series(None, index=o.index, dtype=object)
        for r_val in ratio.unique():
            sel = ratio == r_val
            passes[sel] = d4_pass_at(o[sel], float(r_val))
        o["r_d4_pass"] = passes
        of = pd.to_numeric(o.get("occlusion_fraction", pd.Series(np.nan, o.index)), errors="coerce")
        o["in_d4_paper"] = passes.notna() & (of > 0)
    return o


def _median_ratio_ci(occ: np.ndarray, vis: np.ndarray, n_boot: int, seed: int) -> tuple[float, float]:
    if len(occ) < 2 or n_boot <= 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(occ), size=(n_boot, len(occ)))
    inc = np.median(occ[idx], axis=1) / np.median(vis[idx], axis=1) - 1.0
    lo, hi = np.quantile(inc, [0.025, 0.975])
    return float(lo), float(hi)


def d4_paper_stat(g: pd.DataFrame, ratio: float, n_boot: int = 1000, seed: int = 0) -> dict:
    """The paper's D4 statistic over one model's partially occluded objects: medians of the occluded
    and visible Chamfer (metres), increase of the medians with a bootstrap 95% interval, ``pass``
    (increase <= ratio - 1; None when no object qualifies)."""
    sub = g[g["in_d4_paper"].fillna(False).astype(bool)] if "in_d4_paper" in g else g.iloc[:0]
    occ = pd.to_numeric(sub["d4_cd_occluded"], errors="coerce").to_numpy(float) if len(sub) else np.array([])
    vis = pd.to_numeric(sub["d4_cd_visible"], errors="coerce").to_numpy(float) if len(sub) else np.array([])
    if len(occ) == 0:
        return {"n": 0, "median_occluded": math.nan, "median_visible": math.nan, "increase": math.nan,
                "ci_low": math.nan, "ci_high": math.nan, "pass": None}
    mo, mv = float(np.median(occ)), float(np.median(vis))
    inc = mo / mv - 1.0
    lo, hi = _median_ratio_ci(occ, vis, n_boot, seed)
    return {"n": len(occ), "median_occluded": mo, "median_visible": mv, "increase": inc,
            "ci_low": lo, "ci_high": hi, "pass": bool(inc <= ratio - 1.0 + 1e-12)}


def _d3_cell(g: pd.DataFrame, col: str) -> dict:
    on_table = ~g["d3_excluded"].fillna(False).astype(bool) if "d3_excluded" in g else pd.Series(True, g.index)
    if "d3_status" in g:
        on_table &= g["d3_status"].fillna("") != "disabled"
    v = g.loc[on_table, col]
    failed = g.loc[on_table, "d3_status"].fillna("") != "ok" if "d3_status" in g else pd.Series(False, v.index)
    # failed objects count as not stable (as verdicts.py); a threshold beyond what was simulated is n/a
    na = v.isna() & ~failed
    k = int((v[~na] == True).sum())
    return share(k, int((~na).sum()), n_na=int(na.sum()))


def verdicts(sweep: Sweep, cfg: ReportConfig, objects: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per (point, dataset, model): every desideratum's cell under both views, flattened
    to ``<name>_{k,n,share,ci_low,ci_high}`` columns (plus the D4 paper statistic's columns)."""
    o = annotate(sweep, cfg) if objects is None else objects
    scenes = sweep.get("scenes")
    pairs = sweep.get("pairs")
    d5 = d5_pass_at(sweep.get("timing"), cfg.d5_s)
    rows = []
    for (point, ds, model), g in o.groupby(GROUP, sort=True, dropna=False):
        row: dict = {"point": point, "dataset": ds, "model": model, "n_objects": len(g)}
        for c in sweep.swept:
            row[c] = g[c].iloc[0]
        cells: dict[str, dict] = {}
        cells["D1_all"] = share(int(g["r_d1_pass"].sum()), len(g))
        sub = g[g["in_d1_paper"].fillna(False).astype(bool)]
        cells["D1_paper"] = share(int(sub["r_d1_pass"].sum()), len(sub), n_excluded=len(g) - len(sub))
        row["d1_mm"] = float(g["r_d1_mm"].iloc[0])
        if scenes is not None and "d2_pass" in scenes:
            s = scenes[(scenes["point"] == point) & (scenes["model"] == model) & (scenes["dataset"] == ds)]
            if len(s):
                cells["D2_all"] = share(int(s["d2_pass"].fillna(False).astype(bool).sum()), len(s))
                wp = s[s["n_pairs"].fillna(0) > 0]
                ok = (wp["status"] == "ok") & ~wp["collision"].fillna(True).astype(bool)
                cells["D2_paper"] = share(int(ok.sum()), len(wp), n_no_pairs=len(s) - len(wp))
                gt_ok = ~wp["gt_collision"].fillna(False).astype(bool)
                cells["D2_paper_gt_control"] = share(int(gt_ok.sum()), len(wp))
            if pairs is not None and "collision" in pairs:
                p = pairs[(pairs["point"] == point) & (pairs["model"] == model) & (pairs["dataset"] == ds)]
                if len(p):
                    pok = (p["status"] == "ok") & ~p["collision"].fillna(True).astype(bool)
                    cells["D2_pairs"] = share(int(pok.sum()), len(p))
        for t in cfg.d3_deg:
            col = f"r_d3_pass_{t:g}"
            if col in g:
                cells[f"D3_{t:g}deg"] = _d3_cell(g, col)
                if f"r_gt_d3_pass_{t:g}" in g:
                    cells[f"D3_{t:g}deg_gt_control"] = _d3_cell(g, f"r_gt_d3_pass_{t:g}")
        if "r_d4_pass" in g:
            ev = g["r_d4_pass"].notna()
            cells["D4_share"] = share(int((g.loc[ev, "r_d4_pass"] == True).sum()), int(ev.sum()))
            ratio = float(g["r_d4_ratio"].iloc[0])
            st = d4_paper_stat(g, ratio, cfg.bootstrap, cfg.seed)
            row["d4_ratio"] = ratio
            row.update({f"D4_paper_{k}": v for k, v in st.items()})
        if d5 is not None:
            s5 = d5[(d5["point"] == point) & (d5["model"] == model)]
            if "dataset" in s5 and s5["dataset"].notna().any():
                s5 = s5[s5["dataset"] == ds]
            if len(s5):
                cells["D5"] = share(int(s5["d5_pass"].sum()), len(s5))
                row["D5_median_scene_s"] = float(s5["scene_s"].median())
        for name, cell in cells.items():
            for k, v in cell.items():
                row[f"{name}_{k}"] = v
        rows.append(row)
    return pd.DataFrame(rows)


VERDICT_VIEWS = [  # (column prefix, header) in display order
    ("D1_paper", "D1 paper (visible objects)"), ("D1_all", "D1 all objects"),
    ("D2_paper", "D2 paper (scenes with pairs)"), ("D2_all", "D2 all scenes"), ("D2_pairs", "D2 pairs"),
    ("D2_paper_gt_control", "D2 GT control"),
    ("D3_5deg", "D3 @5 deg"), ("D3_5deg_gt_control", "D3 @5 deg GT"), ("D3_20deg", "D3 @20 deg"),
    ("D3_20deg_gt_control", "D3 @20 deg GT"), ("D4_share", "D4 share (per object)"), ("D5", "D5 (scene <= s)"),
]


def format_share(row: pd.Series, prefix: str) -> str:
    n = row.get(f"{prefix}_n")
    if n is None or (isinstance(n, float) and not np.isfinite(n)) or int(n) == 0:
        na = row.get(f"{prefix}_n_na")
        return f"n/a ({int(na)} not evaluable)" if na is not None and np.isfinite(na) and na else "n/a"
    s = f"{row[f'{prefix}_share'] * 100:.0f}% [{row[f'{prefix}_ci_low'] * 100:.0f}, {row[f'{prefix}_ci_high'] * 100:.0f}] (n={int(n)})"
    for extra, label in (("n_excluded", "excluded"), ("n_no_pairs", "without pairs"), ("n_na", "n/a")):
        v = row.get(f"{prefix}_{extra}")
        if v is not None and isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v) and v:
            s += f", {int(v)} {label}"
    return s


def format_d4_paper(row: pd.Series) -> str:
    n = row.get("D4_paper_n")
    if n is None or not np.isfinite(n) or int(n) == 0:
        return "n/a"
    inc, lo, hi = row["D4_paper_increase"], row["D4_paper_ci_low"], row["D4_paper_ci_high"]
    ci = f" [{lo * 100:+.0f}, {hi * 100:+.0f}]" if np.isfinite(lo) else ""
    verdict = "met" if row["D4_paper_pass"] else "not met"
    return (f"{row['D4_paper_median_occluded'] * 1000:.2f} vs {row['D4_paper_median_visible'] * 1000:.2f} mm: "
            f"{inc * 100:+.0f}%{ci} {verdict} (n={int(n)})")


def verdict_display(v: pd.DataFrame, swept: list[str]) -> pd.DataFrame:
    """Human cells (strings) of ``verdicts``: one column per view present."""
    out = v[["point", "dataset", "model"] + [c for c in swept if c in v]].copy()
    for prefix, head in VERDICT_VIEWS:
        if f"{prefix}_n" in v:
            out[head] = [format_share(r, prefix) for _, r in v.iterrows()]
    if "D4_paper_n" in v:
        out["D4 paper (median occluded vs visible)"] = [format_d4_paper(r) for _, r in v.iterrows()]
    return out


# -- figures -----------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _label(point: str, model: str, multi: bool) -> str:
    return f"{model}\n{point}" if multi else str(model)


def _save(fig, out: Path, name: str, data: pd.DataFrame, written: dict) -> None:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    png, pdf, csv = out / f"{name}.png", out / f"{name}.pdf", out / f"{name}.csv"
    fig.savefig(png, dpi=110)
    fig.savefig(pdf)
    plt.close(fig)
    data.to_csv(csv, index=False)
    written[name] = {"png": png, "pdf": pdf, "csv": csv}


def _box(ax, groups: list[np.ndarray], labels: list[str], ylabel: str, hline: float | None = None):
    """Box plots with whiskers at min and max (the paper's min / max / median indicators) and the points."""
    data = [g if len(g) else np.array([np.nan]) for g in groups]
    ax.boxplot(data, whis=(0, 100), showfliers=False, medianprops={"color": "C3", "lw": 2})
    rng = np.random.default_rng(0)
    for i, g in enumerate(groups, start=1):
        if len(g):
            ax.scatter(i + rng.uniform(-0.12, 0.12, len(g)), g, s=8, alpha=0.5, color="C0", zorder=3)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    if hline is not None:
        ax.axhline(hline, color="k", ls="--", lw=1)


def _five(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {k: math.nan for k in ("min", "q25", "median", "q75", "max")}
    q = np.quantile(x, [0, 0.25, 0.5, 0.75, 1])
    return dict(zip(("min", "q25", "median", "q75", "max"), map(float, q)))


def fig_chamfer(o: pd.DataFrame, out: Path, tag: str, written: dict, column: str = "cd", multi: bool = False) -> None:
    """``<tag>_chamfer`` (cd) / ``<tag>_chamfer_max`` (cd_max): per model on the D1 paper subset, mm."""
    plt = _plt()
    sub = o[o["in_d1_paper"].fillna(False).astype(bool) & (o["status"] == "ok")]
    groups, labels, rows = [], [], []
    for (point, model), g in sub.groupby(["point", "model"], sort=True):
        x = pd.to_numeric(g[column], errors="coerce").dropna().to_numpy(float) * 1000
        groups.append(x)
        labels.append(_label(point, model, multi))
        rows.append({"point": point, "model": model, "n": len(x), **{f"{column}_mm_{k}": v for k, v in _five(x).items()}})
    if not groups:
        return
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(groups) + 2), 4))
    thr = float(o["r_d1_mm"].iloc[0]) if column == "cd" and o["r_d1_mm"].nunique() == 1 else None
    _box(ax, groups, labels, f"{'Chamfer distance' if column == 'cd' else 'max distance'} (mm)", thr)
    ax.set_title(f"{tag}: {column} on objects visible except for self-occlusion", fontsize=9)
    _save(fig, out, f"{tag}_chamfer" if column == "cd" else f"{tag}_chamfer_max", pd.DataFrame(rows), written)


def fig_collision_pie(v: pd.DataFrame, out: Path, tag: str, written: dict, multi: bool = False) -> None:
    """``collision_pie`` (``<tag>_collision_pie`` off YCB): colliding vs collision-free scenes among
    scenes with pairs, per model; scenes without pairs in the title."""
    plt = _plt()
    if "D2_paper_n" not in v:
        return
    v = v[v["D2_paper_n"].fillna(0) > 0]
    if not len(v):
        return
    n = len(v)
    cols = min(n, 4)
    fig, axes = plt.subplots(-(-n // cols), cols, figsize=(3 * cols, 3 * -(-n // cols)), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    rows = []
    for ax, (_, r) in zip(axes.ravel(), v.iterrows()):
        free, total = int(r["D2_paper_k"]), int(r["D2_paper_n"])
        ax.pie([total - free, free], labels=["collision", "no collision"], colors=["C3", "C2"],
               autopct=lambda p: f"{p:.0f}%", startangle=90, textprops={"fontsize": 8})
        ax.set_title(f"{_label(r['point'], r['model'], multi)}\n{total} scenes with pairs, "
                     f"{int(r['D2_paper_n_no_pairs'])} without", fontsize=8)
        rows.append({"point": r["point"], "model": r["model"], "scenes_with_pairs": total,
                     "colliding": total - free, "collision_free": free,
                     "scenes_without_pairs": int(r["D2_paper_n_no_pairs"]),
                     "collision_free_ci_low": r["D2_paper_ci_low"], "collision_free_ci_high": r["D2_paper_ci_high"]})
    _save(fig, out, "collision_pie" if tag == "ycb" else f"{tag}_collision_pie", pd.DataFrame(rows), written)


def fig_stability(v: pd.DataFrame, out: Path, tag: str, deg: float, written: dict, multi: bool = False) -> None:
    """``<tag>_stability`` (5 deg; other thresholds ``<tag>_stability_<t>deg``): stacked bars of objects
    with / without a stable pose within the threshold, per model and the GT control."""
    plt = _plt()
    p = f"D3_{deg:g}deg"
    if f"{p}_n" not in v or not (v[f"{p}_n"].fillna(0) > 0).any():
        return
    rows = []
    for _, r in v.iterrows():
        for who, pref in (("model", p), ("GT control", f"{p}_gt_control")):
            if f"{pref}_n" in r and np.isfinite(r[f"{pref}_n"]):
                rows.append({"point": r["point"], "model": r["model"], "who": who, "stable": int(r[f"{pref}_k"]),
                             "not_stable": int(r[f"{pref}_n"] - r[f"{pref}_k"]), "n_na": int(r.get(f"{pref}_n_na", 0) or 0),
                             "ci_low": r[f"{pref}_ci_low"], "ci_high": r[f"{pref}_ci_high"]})
    d = pd.DataFrame(rows)
    m = d[d["who"] == "model"]
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(m) + 2), 4))
    x = np.arange(len(m))
    ax.bar(x, m["stable"], color="C2", label=f"stable within {deg:g} deg")
    ax.bar(x, m["not_stable"], bottom=m["stable"], color="C3", label="no stable pose")
    g = d[d["who"] == "GT control"]
    if len(g) == len(m):
        ax.scatter(x, g["stable"].to_numpy(), marker="_", s=400, color="k", label="GT control (stable)", zorder=3)
    ax.set_xticks(x, [_label(a, b, multi) for a, b in zip(m["point"], m["model"])], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("objects")
    ax.legend(fontsize=7)
    name = f"{tag}_stability" if float(deg) == 5.0 else f"{tag}_stability_{deg:g}deg"
    _save(fig, out, name, d, written)


def fig_occlusion(o: pd.DataFrame, v: pd.DataFrame, out: Path, tag: str, written: dict, multi: bool = False) -> None:
    """``<tag>_occlusion_chamfer``: visible vs occluded-part Chamfer (mm) per model over partially
    occluded objects, with the paper's median increase."""
    plt = _plt()
    if "in_d4_paper" not in o:
        return
    sub = o[o["in_d4_paper"].fillna(False).astype(bool)]
    if not len(sub):
        return
    groups, labels, rows = [], [], []
    for (point, model), g in sub.groupby(["point", "model"], sort=True):
        vis = pd.to_numeric(g["d4_cd_visible"], errors="coerce").to_numpy(float) * 1000
        occ = pd.to_numeric(g["d4_cd_occluded"], errors="coerce").to_numpy(float) * 1000
        groups += [vis, occ]
        labels += [_label(point, model, multi) + "\nvisible", "occluded"]
        vr = v[(v["point"] == point) & (v["model"] == model)]
        inc = float(vr["D4_paper_increase"].iloc[0]) if len(vr) and "D4_paper_increase" in vr else math.nan
        rows.append({"point": point, "model": model, "n": len(g), "median_visible_mm": float(np.median(vis)),
                     "median_occluded_mm": float(np.median(occ)), "median_increase": inc,
                     "ci_low": float(vr["D4_paper_ci_low"].iloc[0]) if len(vr) else math.nan,
                     "ci_high": float(vr["D4_paper_ci_high"].iloc[0]) if len(vr) else math.nan})
    fig, ax = plt.subplots(figsize=(max(5, 0.7 * len(groups) + 2), 4))
    _box(ax, groups, labels, "Chamfer distance (mm)")
    for i, r in enumerate(rows):
        if np.isfinite(r["median_increase"]):
            ax.annotate(f"{r['median_increase'] * 100:+.0f}%", (2 * i + 1.5, 1.0), xycoords=("data", "axes fraction"),
                        ha="center", va="top", fontsize=8)
    ax.set_title(f"{tag}: occluded vs visible parts (partially occluded objects)", fontsize=9)
    _save(fig, out, f"{tag}_occlusion_chamfer", pd.DataFrame(rows), written)


def _success_column(grasps: pd.DataFrame) -> str | None:
    for c in ("success", "grasp_success", "transfer_success"):
        if c in grasps:
            return c
    return None


def fig_grasps(grasps: pd.DataFrame | None, o: pd.DataFrame, out: Path, tag: str, written: dict,
               multi: bool = False) -> None:
    """``<tag>_grasps_sim`` (success rate per model with Wilson intervals and grasp counts) and
    ``<tag>_grasp_vs_chamfer`` (per-object success vs cd, LOESS with a bootstrap 95% band, Pearson r)."""
    plt = _plt()
    if grasps is None or not len(grasps) or _success_column(grasps) is None:
        return
    col = _success_column(grasps)
    gr = grasps.assign(_s=grasps[col].fillna(False).astype(bool))
    rows = []
    for (point, model), g in gr.groupby(["point", "model"], sort=True):
        k, n = int(g["_s"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        rows.append({"point": point, "model": model, "n_grasps": n, "successes": k, "share": k / n if n else math.nan,
                     "ci_low": lo, "ci_high": hi})
    d = pd.DataFrame(rows)
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(d) + 2), 4))
    x = np.arange(len(d))
    ax.bar(x, d["share"] * 100, color="C0")
    ax.errorbar(x, d["share"] * 100, yerr=[(d["share"] - d["ci_low"]) * 100, (d["ci_high"] - d["share"]) * 100],
                fmt="none", color="k", capsize=3)
    for i, n in enumerate(d["n_grasps"]):
        ax.text(i, 2, f"n={n}", ha="center", fontsize=7, color="w")
    ax.set_xticks(x, [_label(a, b, multi) for a, b in zip(d["point"], d["model"])], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("grasp transfer success (%)")
    _save(fig, out, f"{tag}_grasps_sim", d, written)
    # per object: success rate vs Chamfer
    keys = [c for c in ("point", "model", "dataset", "scene_id", "object_id") if c in gr and c in o]
    per = gr.groupby(keys, dropna=False)["_s"].mean().rename("success_rate").reset_index()
    per = per.merge(o[keys + ["cd"]], on=keys, how="inner").dropna(subset=["cd"])
    if len(per) < 3:
        return
    from scipy.stats import pearsonr
    from statsmodels.nonparametric.smoothers_lowess import lowess

    xs, ys = per["success_rate"].to_numpy(float), per["cd"].to_numpy(float) * 1000
    r = float(pearsonr(xs, ys).statistic) if np.ptp(xs) > 0 and np.ptp(ys) > 0 else math.nan
    grid = np.linspace(xs.min(), xs.max(), 50)
    fit = lowess(ys, xs, frac=0.6, xvals=grid) if np.ptp(xs) > 0 else np.full_like(grid, np.nan)
    rng = np.random.default_rng(0)
    boots = []
    for _ in range(200):
        i = rng.integers(0, len(xs), len(xs))
        if np.ptp(xs[i]) > 0:
            boots.append(lowess(ys[i], xs[i], frac=0.6, xvals=grid))
    band = np.nanquantile(np.array(boots), [0.025, 0.975], axis=0) if boots else np.full((2, len(grid)), np.nan)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(xs * 100, ys, s=10, alpha=0.6)
    ax.plot(grid * 100, fit, color="C3", label=f"LOESS (Pearson r = {r:.2f})")
    ax.fill_between(grid * 100, band[0], band[1], color="C3", alpha=0.2, label="95% CI (bootstrap)")
    ax.set_xlabel("grasp success per object (%)")
    ax.set_ylabel("Chamfer distance (mm)")
    ax.legend(fontsize=7)
    data = per.assign(pearson_r=r)
    curve = pd.DataFrame({"grid_success": grid, "loess_cd_mm": fit, "ci_low_mm": band[0], "ci_high_mm": band[1]})
    _save(fig, out, f"{tag}_grasp_vs_chamfer", pd.concat([data, curve], axis=0, ignore_index=True), written)


def fig_computation(timing: pd.DataFrame | None, out: Path, tag: str, written: dict, d5_s: float,
                    multi: bool = False) -> None:
    """``<tag>_computation``: mean reconstruction time per object and per scene (s) and peak device
    memory (GB) per model, from ``timing.parquet``."""
    plt = _plt()
    st = scene_times(timing)
    if st is None or not len(st):
        return
    rows = []
    for (point, model), g in st.groupby(["point", "model"], sort=True):
        n_obj = g["n_objects"].sum() if "n_objects" in g and g["n_objects"].notna().any() else math.nan
        mem = g["device_mem_peak_bytes"].max() if "device_mem_peak_bytes" in g else math.nan
        rows.append({"point": point, "model": model, "n_scenes": len(g), "mean_scene_s": float(g["scene_s"].mean()),
                     "mean_object_s": float(g["scene_s"].sum() / n_obj) if n_obj and np.isfinite(n_obj) else math.nan,
                     "peak_device_gb": float(mem) / 1e9 if mem is not None and np.isfinite(mem) else math.nan})
    d = pd.DataFrame(rows)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(max(7, 1.2 * len(d) + 4), 4))
    x = np.arange(len(d))
    labels = [_label(a, b, multi) for a, b in zip(d["point"], d["model"])]
    a1.bar(x - 0.2, d["mean_object_s"], 0.4, label="per object")
    a1.bar(x + 0.2, d["mean_scene_s"], 0.4, label="per scene")
    a1.axhline(d5_s, color="k", ls="--", lw=1, label=f"D5: {d5_s:g} s per scene")
    a1.set_ylabel("reconstruction time (s)")
    a1.legend(fontsize=7)
    a2.bar(x, d["peak_device_gb"].fillna(0), color="C4")
    a2.set_ylabel("peak device memory (GB)")
    for a in (a1, a2):
        a.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    _save(fig, out, f"{tag}_computation", d, written)


def fig_chamfer_sampling(o: pd.DataFrame, swept: list[str], out: Path, tag: str, written: dict) -> None:
    """``<tag>_chamfer_sampling``: cd under area vs farthest-point sampling, when the sweep has both."""
    plt = _plt()
    if "sampling" not in swept or "sampling" not in o:
        return
    a = o[(o["sampling"] == "area") & (o["status"] == "ok")]
    f = o[(o["sampling"] == "fps") & (o["status"] == "ok")]
    keys = ["model", "dataset", "scene_id", "object_id"]
    m = a[keys + ["cd"]].merge(f[keys + ["cd"]], on=keys, suffixes=("_area", "_fps"))
    if len(m) < 2:
        return
    slope = float(np.polyfit(m["cd_area"], m["cd_fps"], 1)[0])
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.scatter(m["cd_area"] * 1000, m["cd_fps"] * 1000, s=10)
    lim = [0, float(max(m["cd_area"].max(), m["cd_fps"].max()) * 1000 * 1.05)]
    ax.plot(lim, lim, "k--", lw=1)
    ax.set_xlabel("cd, area-weighted sampling (mm)")
    ax.set_ylabel("cd, farthest-point sampling (mm)")
    ax.set_title(f"slope {slope:.3f}", fontsize=9)
    _save(fig, out, f"{tag}_chamfer_sampling", m.assign(slope=slope), written)


def write_figures(sweep: Sweep, cfg: ReportConfig, out: str | Path, objects: pd.DataFrame | None = None,
                  v: pd.DataFrame | None = None) -> dict[str, dict]:
    """Every figure the sweep's columns support, into ``out``: name -> {png, pdf, csv} paths."""
    out = Path(out)
    o = annotate(sweep, cfg) if objects is None else objects
    v = verdicts(sweep, cfg, o) if v is None else v
    written: dict[str, dict] = {}
    multi = o["point"].nunique() > 1
    for ds, g in o.groupby("dataset", sort=True):
        tag = dataset_tag(ds)
        vd = v[v["dataset"] == ds]
        fig_chamfer(g, out, tag, written, "cd", multi)
        if "cd_max" in g:
            fig_chamfer(g, out, tag, written, "cd_max", multi)
        fig_collision_pie(vd, out, tag, written, multi)
        for t in cfg.d3_deg:
            fig_stability(vd, out, tag, t, written, multi)
        fig_occlusion(g, vd, out, tag, written, multi)
        grasps = sweep.get("grasps")
        if grasps is not None and "dataset" in grasps:
            grasps = grasps[grasps["dataset"] == ds]
        fig_grasps(grasps, g, out, tag, written, multi)
        timing = sweep.get("timing")
        if timing is not None and "dataset" in timing and timing["dataset"].notna().any():
            timing = timing[timing["dataset"] == ds]
        fig_computation(timing, out, tag, written, cfg.d5_s, multi)
        fig_chamfer_sampling(g, sweep.swept, out, tag, written)
    return written


def subsets_card(cfg: ReportConfig) -> dict:
    """The report's choices, for its protocol card."""
    return {
        "thresholds": {k: v for k, v in asdict(cfg).items() if k in ("d1_mm", "d3_deg", "d4_ratio", "d5_s")},
        "subsets": {
            "D1_paper": f"objects with visib_fract >= {cfg.visible_fraction:g} (visible except for self-occlusion); "
                        "rows without a visible fraction excluded and counted",
            "D1_all": "every object; failed rows count as not met (jaxeval's view)",
            "D2_paper": "scenes with at least one neighbour pair; scenes without pairs reported, not passed",
            "D2_all": "every scene; a scene without pairs passes (jaxeval's view)",
            "D2_pairs": "every pair: share of pairs that do not collide",
            "D3": "objects resting on the table at their GT pose, re-thresholded from the stored per-rollout tilts; "
                  "failed simulations count as not stable; a threshold beyond what was simulated is n/a",
            "D4_paper": "partially occluded objects (d4 evaluable, occlusion_fraction > 0): median occluded-part vs "
                        f"median visible-part Chamfer per model, bootstrap 95% CI ({cfg.bootstrap} resamples, seed "
                        f"{cfg.seed}); met if the increase <= ratio - 1",
            "D4_share": "per object: occluded Chamfer <= ratio x visible Chamfer, over evaluable objects (jaxeval's view)",
            "D5": "a scene's summed reconstruction wall time (timing.parquet, warm-up and failed calls left out) <= d5_s",
        },
        "intervals": "95% Wilson score intervals for shares",
    }
