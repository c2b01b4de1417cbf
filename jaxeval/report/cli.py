"""``jaxeval report RUN_OR_SWEEP_DIR... [--out DIR] [thresholds]``: the paper's outputs from finished runs.

Writes into ``--out`` (default ``<the single run or sweep dir>/report``, or ``./report`` for several):

- ``objects.parquet`` / ``objects.csv``: the long table (model x dataset x config point x object; the
  swept config values as columns; the re-applied verdicts ``r_*`` and subset flags ``in_*``);
- ``verdicts.csv`` (flat cells: ``<view>_{k,n,share,ci_low,ci_high}``) and ``verdicts.md`` (human);
- ``runs.csv``: one row per run (directory, point, config hash, swept values);
- ``figures/<name>.{png,pdf,csv}``: the paper's figures and the numbers behind each;
  ``figures/scenes/``: the runs' per-scene pictures;
- ``report.html``: everything above on one self-contained page;
- ``protocol.json``: the report's own card (thresholds, subsets, runs and their cards).

Thresholds are re-applied from stored columns (nothing is recomputed); omitted ones keep each run's.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from .html import scene_key, write_html
from .paper import (
    ReportConfig,
    annotate,
    subsets_card,
    verdict_display,
    verdicts,
    write_figures,
)
from .sweep import SweepError, load


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxeval report", description=__doc__.split("\n")[0])
    p.add_argument("paths", nargs="+", help="run directories and/or multirun sweep directories")
    p.add_argument("--out", type=Path, default=None, help="output directory")
    p.add_argument("--d1-mm", type=float, default=None, help="D1 threshold on cd, mm (default: each run's)")
    p.add_argument("--d3-deg", type=float, nargs="+", default=[5.0, 20.0], help="D3 tilt thresholds, degrees")
    p.add_argument("--d4-ratio", type=float, default=None, help="D4 occluded/visible ratio (default: each run's)")
    p.add_argument("--d5-s", type=float, default=2.0, help="D5 seconds per scene")
    p.add_argument("--visible-fraction", type=float, default=0.95,
                   help="D1 paper subset: visib_fract at least this (visible except for self-occlusion)")
    p.add_argument("--bootstrap", type=int, default=1000, help="resamples for the D4 paper statistic's interval")
    p.add_argument("--worst", type=int, default=5, help="worst objects listed per model")
    p.add_argument("--no-html", action="store_true", help="skip report.html")
    return p


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name))


def _csv_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Array-valued columns as JSON text (CSV cannot hold them)."""
    out = df.copy()
    for c in out.columns:
        if out[c].dtype == object and out[c].map(lambda x: isinstance(x, (list, tuple, np.ndarray))).any():
            out[c] = out[c].map(lambda x: json.dumps(np.asarray(x).tolist()) if isinstance(x, (list, tuple, np.ndarray)) else x)
    return out


def _scene_pictures(sweep, out: Path) -> dict[tuple, Path]:
    """Copy each run's ``figures/<dataset>_<scene>.png`` to ``out/figures/scenes/``."""
    pics = {}
    dest = out / "figures" / "scenes"
    o = sweep.objects
    if "scene_id" not in o:
        return pics
    for _, r in sweep.runs.iterrows():
        src_dir = Path(r["dir"]) / "figures"
        if not src_dir.is_dir():
            continue
        sub = o[o["run"] == r["run"]][["dataset", "scene_id"]].drop_duplicates()
        for ds, sid in sub.itertuples(index=False):
            f = src_dir / f"{_safe(ds)}_{_safe(sid)}.png"
            if f.exists():
                dest.mkdir(parents=True, exist_ok=True)
                target = dest / f"{_safe(r['run'])}__{f.name}"
                shutil.copyfile(f, target)
                pics[(r["run"], ds, sid)] = target
    return pics


def worst_objects(o: pd.DataFrame, n: int, pictures: dict[tuple, Path]) -> pd.DataFrame:
    """Per model the ``n`` scored objects with the highest cd (any point), with their scene picture key."""
    ok = o[o["status"] == "ok"].copy()
    if not len(ok):
        return ok
    ok["cd_mm"] = pd.to_numeric(ok["cd"], errors="coerce") * 1000
    if "cd_max" in ok:
        ok["cd_max_mm"] = pd.to_numeric(ok["cd_max"], errors="coerce") * 1000
    ok = ok.sort_values("cd_mm", ascending=False).groupby("model", sort=True).head(n)
    cols = [c for c in ("model", "point", "dataset", "scene_id", "object_id", "cd_mm", "cd_max_mm", "visib_fract",
                        "r_d1_pass", "flags") if c in ok]
    w = ok[cols + ["run"]].copy()
    if "scene_id" in w:
        w["scene_picture"] = [scene_key(r, d, s) if (r, d, s) in pictures else None
                              for r, d, s in zip(w["run"], w["dataset"], w["scene_id"])]
    return w.drop(columns=["run"]).sort_values(["model", "cd_mm"], ascending=[True, False])


def report(paths, out: Path | None = None, cfg: ReportConfig | None = None, html: bool = True) -> dict:
    """Build every output; returns {"out", "figures", "html", "n_objects", "n_runs", "swept"}."""
    cfg = ReportConfig() if cfg is None else cfg
    paths = [Path(p) for p in paths]
    sweep = load(paths)
    if out is None:
        out = paths[0] / "report" if len(paths) == 1 else Path("report")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    o = annotate(sweep, cfg)
    v = verdicts(sweep, cfg, o)
    o.to_parquet(out / "objects.parquet", index=False)
    _csv_frame(o).to_csv(out / "objects.csv", index=False)
    v.to_csv(out / "verdicts.csv", index=False)
    disp = verdict_display(v, sweep.swept)
    (out / "verdicts.md").write_text(_markdown(disp))
    sweep.runs.to_csv(out / "runs.csv", index=False)
    figs = write_figures(sweep, cfg, out / "figures", o, v)
    card = {"report": "jaxeval report", "inputs": [str(p) for p in paths], "swept": sweep.swept,
            "points": sorted(o["point"].unique().tolist()), **subsets_card(cfg),
            "runs": sweep.runs.to_dict("records")}
    (out / "protocol.json").write_text(json.dumps(card, indent=2, default=str))
    page = None
    if html:
        pics = _scene_pictures(sweep, out)
        page = write_html(out, "jaxeval report", disp, figs, card, sweep.cards, worst_objects(o, cfg.worst, pics),
                          pics, o)
    return {"out": out, "figures": figs, "html": page, "n_objects": len(o), "n_runs": len(sweep.runs),
            "swept": sweep.swept}


def _markdown(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(r[c]).replace("\n", " ") for c in cols) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Console entry: ``jaxeval report ...``; returns the exit code (2 on unusable input)."""
    a = _parser().parse_args(argv)
    cfg = ReportConfig(d1_mm=a.d1_mm, d3_deg=tuple(a.d3_deg), d4_ratio=a.d4_ratio, d5_s=a.d5_s,
                       visible_fraction=a.visible_fraction, bootstrap=a.bootstrap, worst=a.worst)
    try:
        res = report(a.paths, a.out, cfg, html=not a.no_html)
    except SweepError as exc:
        print(f"jaxeval report: error: {exc}", file=sys.stderr)
        return 2
    print(f"jaxeval report: {res['n_objects']} object rows from {res['n_runs']} run(s)"
          + (f", swept: {', '.join(res['swept'])}" if res["swept"] else "") + f" -> {res['out']}")
    for name in res["figures"]:
        print(f"  figures/{name}.png (.pdf, .csv)")
    if res["html"]:
        print(f"  {res['html']}")
    print((Path(res["out"]) / "verdicts.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
