"""Read finished runs into one long table, and re-apply thresholds from stored columns.

``load(paths)`` accepts run directories (holding ``results.parquet``), Hydra multirun sweep
directories (any directory below which run directories lie, e.g. ``multirun/scenes``), or several of
either, and returns a :class:`Sweep`: one long object table (model x dataset x config point x
object) with the run's identity (``run``: the run directory relative to the common root, ``point``:
its swept overrides) and **one column per swept config key** (dotted names, e.g.
``metric.d1_threshold_mm``). Swept keys are the config keys whose values differ between the runs'
``protocol.json`` cards (so a directory name that cut a value off does not matter), plus the keys of
the runs' ``.hydra/overrides.yaml`` whose values differ between runs. Lists are stored as JSON text.

Re-thresholding never recomputes a metric:

- D1 at ``mm``: ``status == ok and cd <= mm / 1000`` (``d1_pass_at``);
- D3 at ``deg``: from each row's stored candidate tilts and per-rollout final tilts (the same rule as
  ``jaxeval.metrics.stability.rethreshold``); null where a candidate within ``deg`` was never
  simulated (the run's ``stability.thresholds_deg`` did not reach it) or the object was not simulated;
- D4 at ``ratio``: ``d4_cd_occluded <= ratio x d4_cd_visible`` on evaluable rows, null elsewhere;
- D5 at ``seconds``: a scene's summed reconstruction wall time (``timing.parquet``, warm-up and failed
  calls left out) ``<= seconds``.

Host-side only (pandas); nothing here imports JAX.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

TABLES = ("pairs", "scenes", "grasps", "timing")
RUN_COLUMNS = ("run", "point")


class SweepError(ValueError):
    """A path that holds no run, or runs that cannot be combined."""


@dataclass
class Sweep:
    """A set of finished runs as long tables.

    objects: one row per (run, model, dataset, scene, object); pairs/scenes/grasps/timing: the runs'
    extra tables concatenated (None when no run has one), each with the ``run``, ``point`` and swept
    columns; runs: one row per run (directory, point, config hash, profile, swept values);
    cards: run -> protocol card (dict); swept: the swept config keys."""

    objects: pd.DataFrame
    runs: pd.DataFrame
    cards: dict[str, dict]
    swept: list[str]
    tables: dict[str, pd.DataFrame | None] = field(default_factory=dict)
    root: Path | None = None

    def get(self, name: str) -> pd.DataFrame | None:
        return self.tables.get(name)

    def config(self, run: str, key: str, default=None):
        """A run's resolved config value by dotted key (``stability.return_tol_deg``)."""
        return flatten(self.cards.get(run, {}).get("config", {})).get(key, default)


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dict -> {dotted key: value}; lists kept as values."""
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _cell(v):
    """A config value as a table cell: scalars as is, anything else as JSON text."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v, sort_keys=True, default=str)


def find_runs(paths) -> list[Path]:
    """Run directories (holding ``results.parquet``) at or below each path, sorted, deduplicated."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    runs: list[Path] = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise SweepError(f"{p}: no such directory")
        if (p / "results.parquet").exists():
            found = [p]
        else:
            found = sorted(q.parent for q in p.rglob("results.parquet") if "shards" not in q.parts)
        if not found:
            raise SweepError(f"{p}: no results.parquet at or below it (not a finished jaxeval run or sweep)")
        runs += found
    seen, out = set(), []
    for r in runs:
        key = r.resolve()
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def _overrides(run_dir: Path) -> list[str]:
    """The run's Hydra overrides (``.hydra/overrides.yaml``), else the card's argv, else []."""
    f = run_dir / ".hydra" / "overrides.yaml"
    if f.exists():
        import yaml

        got = yaml.safe_load(f.read_text()) or []
        return [str(x) for x in got]
    card = run_dir / "protocol.json"
    if card.exists():
        argv = json.loads(card.read_text()).get("argv") or []
        return [a for a in argv if "=" in a and not a.startswith(("hydra.", "-"))]
    return []


def _override_keys(overrides: list[str]) -> dict[str, str]:
    out = {}
    for o in overrides:
        k, _, v = o.partition("=")
        k = k.lstrip("+~")
        if k.startswith("hydra") or k in ("resume", "progress", "summary_print"):
            continue
        out[k] = v
    return out


def _common_root(dirs: list[Path]) -> Path:
    parts = [d.resolve().parts for d in dirs]
    common = []
    for xs in zip(*parts):
        if len(set(xs)) != 1:
            break
        common.append(xs[0])
    root = Path(*common) if common else Path("/")
    if len(dirs) == 1:
        root = dirs[0].resolve().parent
    return root


def load(paths) -> Sweep:
    """Read run directories / sweep directories into a :class:`Sweep` (see the module docstring)."""
    dirs = find_runs(paths)
    root = _common_root(dirs)
    cards, flat, ovr = {}, {}, {}
    names = []
    for d in dirs:
        name = str(d.resolve().relative_to(root)) if d.resolve() != root else d.name
        names.append(name)
        card_path = d / "protocol.json"
        cards[name] = json.loads(card_path.read_text()) if card_path.exists() else {}
        flat[name] = flatten(cards[name].get("config", {}))
        ovr[name] = _override_keys(_overrides(d))
    # swept: keys named by an override or differing between cards; model membership is the
    # ``model`` column already, so ``model.names`` is kept only when it is what differs
    keys = set().union(*[set(f) for f in flat.values()]) if flat else set()
    # an override key is swept only where the runs disagree on it (a constant of the whole sweep,
    # e.g. ``n_points=600`` on every point, is not)
    okeys = set().union(*[set(o) for o in ovr.values()]) if ovr else set()
    swept = {k for k in okeys if len({o.get(k) for o in ovr.values()}) > 1}
    for k in keys:
        vals = {json.dumps(_cell(f.get(k)), default=str) for f in flat.values()}
        if len(vals) > 1:
            swept.add(k)
    swept = sorted(k for k in swept if k not in ("model.names",) and not k.startswith("hydra"))
    run_rows = []
    for name, d in zip(names, dirs):
        point = ",".join(f"{k}={v}" for k, v in sorted(ovr[name].items()) if k in swept) or "default"
        row = {"run": name, "point": point, "dir": str(d), "config_hash": cards[name].get("config_hash"),
               "profile": cards[name].get("profile")}
        for k in swept:
            row[k] = _cell(flat[name].get(k, ovr[name].get(k)))
        run_rows.append(row)
    runs = pd.DataFrame(run_rows)
    # two runs with one override string (e.g. two sweeps' default points): the run name tells them apart
    dup = runs["point"].duplicated(keep=False)
    runs.loc[dup, "point"] = runs.loc[dup, "point"] + " [" + runs.loc[dup, "run"] + "]"

    def read(table: str) -> pd.DataFrame | None:
        frames = []
        for r, d in zip(run_rows, dirs):
            f = d / f"{table}.parquet"
            if not f.exists():
                continue
            df = pd.read_parquet(f)
            ident = runs.loc[runs["run"] == r["run"]].iloc[0]
            for c in ("run", "point", *swept):
                df[c] = ident[c]
            frames.append(df)
        if not frames:
            return None
        return pd.concat(frames, ignore_index=True)

    objects = read("results")
    tables = {t: read(t) for t in TABLES}
    return Sweep(objects=objects, runs=runs, cards=cards, swept=swept, tables=tables, root=root)


# -- re-thresholding from stored columns --------------------------------------------------------------
def d1_pass_at(objects: pd.DataFrame, mm: float) -> pd.Series:
    """D1 at ``mm`` millimetres: ok rows with ``cd <= mm / 1000`` (failed rows: False)."""
    cd = pd.to_numeric(objects.get("cd", pd.Series(np.nan, objects.index)), errors="coerce")
    return (objects["status"] == "ok") & (cd <= mm / 1000.0)


def _as_list(x) -> list:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return []
    return list(x)


def d3_rethreshold_row(row, deg: float, return_tol_deg: float, prefix: str = "d3_",
                       rest_required: bool = True) -> bool | None:
    """One row's D3 verdict at tilt threshold ``deg`` from its stored lists (``<prefix>candidate_tilt_deg``,
    ``candidate_stable``, ``rollout_candidate``, ``rollout_tilt_deg``, ``rollout_at_rest``); None when
    a candidate within ``deg`` was never simulated or the object was not simulated."""
    status = row.get(f"{prefix}status")
    if status is not None and status != "ok":
        return None
    tilts = _as_list(row.get(f"{prefix}candidate_tilt_deg"))
    if f"{prefix}candidate_tilt_deg" not in row or row.get(f"{prefix}candidate_tilt_deg") is None:
        return None
    sim = _as_list(row.get(f"{prefix}candidate_stable"))
    kept = [j for j, t in enumerate(tilts) if t <= deg]
    if any(j >= len(sim) or sim[j] is None for j in kept):
        return None
    back = {int(j) for j, t, rest in zip(_as_list(row.get(f"{prefix}rollout_candidate")),
                                          _as_list(row.get(f"{prefix}rollout_tilt_deg")),
                                          _as_list(row.get(f"{prefix}rollout_at_rest")))
            if t < return_tol_deg and (bool(rest) or not rest_required)}
    return any(j in back for j in kept)


def d3_pass_at(objects: pd.DataFrame, deg: float, return_tol_deg: float | None = None, prefix: str = "d3_",
               cards: Sweep | None = None) -> pd.Series:
    """D3 at ``deg`` for every row (object dtype: True/False/None). ``return_tol_deg``: the return
    tolerance (default: each run's ``stability.return_tol_deg`` from ``cards``, else 2 degrees)."""
    out = []
    for _, r in objects.iterrows():
        tol = return_tol_deg
        if tol is None:
            tol = float(cards.config(r["run"], "stability.return_tol_deg", 2.0)) if cards is not None and "run" in r \
                else 2.0
        out.append(d3_rethreshold_row(r, deg, tol, prefix))
    return pd.Series(out, index=objects.index, dtype=object)


def d4_pass_at(objects: pd.DataFrame, ratio: float) -> pd.Series:
    """D4 at ``ratio`` (1.10 = +10%): ``d4_cd_occluded <= ratio x d4_cd_visible`` on evaluable rows
    (``d4_evaluable``, status ok, both finite); None elsewhere."""
    if "d4_cd_occluded" not in objects:
        return pd.Series(None, index=objects.index, dtype=object)
    occ = pd.to_numeric(objects["d4_cd_occluded"], errors="coerce")
    vis = pd.to_numeric(objects["d4_cd_visible"], errors="coerce")
    ev = objects.get("d4_evaluable", pd.Series(True, objects.index)).fillna(False).astype(bool)
    if "d4_status" in objects:
        ev &= objects["d4_status"].fillna("") == "ok"
    ev &= np.isfinite(occ) & np.isfinite(vis)
    out = pd.Series(None, index=objects.index, dtype=object)
    out[ev] = (occ[ev] <= ratio * vis[ev]).astype(bool)
    return out


def scene_times(timing: pd.DataFrame | None) -> pd.DataFrame | None:
    """Per (run, model, dataset, scene): summed reconstruction wall time of the scene's calls
    (``wall_s``; warm-up and failed calls left out), peak device / host memory, number of calls."""
    if timing is None or not len(timing) or "wall_s" not in timing:
        return None
    t = timing.copy()
    if "warmup" in t:
        t = t[~t["warmup"].fillna(False).astype(bool)]
    if "status" in t:
        t = t[t["status"].fillna("ok") == "ok"]
    keys = [c for c in ("run", "point", "model", "dataset", "scene_id") if c in t]
    agg = {"scene_s": ("wall_s", "sum"), "n_calls": ("wall_s", "size")}
    for c in ("device_mem_peak_bytes", "host_rss_peak_bytes"):
        if c in t:
            agg[c] = (c, "max")
    if "n_objects" in t:
        agg["n_objects"] = ("n_objects", "sum")
    return t.groupby(keys, dropna=False).agg(**agg).reset_index()


def d5_pass_at(timing: pd.DataFrame | None, seconds: float) -> pd.DataFrame | None:
    """Per scene: ``scene_s <= seconds`` as ``d5_pass`` (None when no timing was recorded)."""
    s = scene_times(timing)
    if s is None:
        return None
    return s.assign(d5_pass=s["scene_s"] <= seconds)
