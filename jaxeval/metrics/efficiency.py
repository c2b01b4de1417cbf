"""D5 computational efficiency (PROTOCOL.md 9): is a whole scene reconstructed within ``scene_seconds``?

Host side only (tables). Where a model's timings come from, per scene:
1. a model run inline through the adapter harness (``model=adapter`` / ``model=baseline``): the
   ``AdapterSource``'s own timed calls of that scene;
2. a timing log named for the model in ``efficiency.timing_logs`` (``{model: path}``);
3. ``timing.parquet`` (or ``timing.csv`` / ``timing.json``) beside a folder model's meshes, as
   ``jaxeval reconstruct`` writes it;
otherwise the model has no timings (probe models): ``d5_status = no_timing``, and its D5 cell reads
n/a, never a pass or a failure. Log schema and aggregation: ``jaxeval.adapters.timing``.

Per object row: ``d5_status`` (ok | failed | no_timing | bad_timing_log), ``d5_reason``,
``d5_scene_s`` (the whole scene's reconstruction time, warm-ups excluded), ``d5_object_s`` (scene
time / objects reconstructed), ``d5_n_objects``, ``d5_pass`` (scene_s < scene_seconds; False for a
failed scene; null without timings), ``d5_host_rss_peak_bytes``, ``d5_device_mem_peak_bytes``,
``d5_device_mem_source``. Extra table ``timing`` (timing.parquet of the run): one row per call.
Verdict ``D5``: share of timed scenes under the threshold, 95% Wilson interval.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from ..config import field
from ..stats import format_cell, share

log = logging.getLogger("jaxeval")

LOG_NAMES = ("timing.parquet", "timing.csv", "timing.json")


@dataclasses.dataclass(frozen=True)
class EfficiencyConfig:
    enabled: bool = field(True, doc="measure D5 (time and memory of models that report them)")
    scene_seconds: float = field(2.0, gt=0, unit="s", doc="D5 met when a whole scene takes under this")
    timing_logs: dict = field(default_factory=dict, doc="{model: timing log path} for models timed elsewhere")


def _scenes_of(df: pd.DataFrame) -> pd.DataFrame:
    """One row per (model, dataset, scene_id) of the object table's D5 columns (timed scenes only)."""
    if df is None or "d5_status" not in df.columns:
        return pd.DataFrame()
    timed = df[df["d5_status"].isin(["ok", "failed"])]
    if not len(timed):
        return pd.DataFrame()
    return timed.drop_duplicates(subset=["model", "dataset", "scene_id"]).reset_index(drop=True)


class EfficiencyPlugin:
    """D5: per scene, the reconstruction time and peak memories of models that report timings."""

    name = "efficiency"
    status_column = "d5_status"  # why an object has no verdict (n/a reasons in the summary)
    Config = EfficiencyConfig
    tables = {"timing": ("model", "dataset", "scene_id", "call_index")}

    def __init__(self, cfg: EfficiencyConfig, ctx=None) -> None:
        self.cfg, self.ctx = cfg, ctx
        self._logs: dict[str, pd.DataFrame | Exception | None] = {}

    # ------------------------------------------------------------------ sources of timings
    def _log_for(self, source) -> pd.DataFrame | Exception | None:
        from ..adapters.timing import read_timing_log

        if source.name in self._logs:
            return self._logs[source.name]
        path = self.cfg.timing_logs.get(source.name)
        if path is None:
            model_dir = getattr(source, "model_dir", None)
            if model_dir is not None:
                path = next((Path(model_dir) / n for n in LOG_NAMES if (Path(model_dir) / n).is_file()), None)
        got: pd.DataFrame | Exception | None = None
        if path is not None:
            try:
                got = read_timing_log(path)
                got = got[got["model"] == source.name] if (got["model"] == source.name).any() else got
            except Exception as exc:  # noqa: BLE001 - a bad log flags the model's rows, never the run
                got = exc
        self._logs[source.name] = got
        return got

    def _rows_for(self, sr) -> tuple[list[dict] | None, str]:
        """(timing rows of this (model, scene) or None, status when there are none)."""
        if hasattr(sr.source, "timing_rows"):
            rows = sr.source.timing_rows(sr.scene)
            return (rows or None), "no_timing"
        got = self._log_for(sr.source)
        if isinstance(got, Exception):
            return None, f"bad_timing_log: {got}"
        if got is None:
            return None, "no_timing"
        sel = got[(got["scene_id"] == str(sr.scene.scene_id))
                  & got["dataset"].isin(["", sr.scene.dataset])]
        if not len(sel):
            return None, "no_timing"
        rows = sel.to_dict("records")
        for i, r in enumerate(rows):
            r["model"], r["dataset"] = sr.source.name, sr.scene.dataset
            if r.get("call_index") is None or pd.isna(r.get("call_index")):
                r["call_index"] = i
        return rows, "no_timing"

    # ------------------------------------------------------------------ evaluate
    def evaluate(self, scenes) -> dict[str, list[dict]]:
        from ..adapters.timing import scene_times, timing_frame

        calls: list[dict] = []
        for sr in scenes:
            try:
                rows, why = self._rows_for(sr)
                if rows is None:
                    cols = {"d5_status": why.split(":")[0], "d5_reason": why if ":" in why else ""}
                else:
                    frame = timing_frame(rows)
                    st = scene_times(frame).iloc[0].to_dict()
                    n_obj = st["n_objects"] if st["n_objects"] else len(sr.objects)
                    scene_s = float(st["scene_s"])
                    ok = st["status"] == "ok"
                    cols = {"d5_status": st["status"], "d5_reason": st["reason"], "d5_scene_s": scene_s,
                            "d5_n_objects": int(n_obj), "d5_object_s": scene_s / n_obj if n_obj else np.nan,
                            "d5_pass": bool(ok and scene_s < self.cfg.scene_seconds),
                            "d5_host_rss_peak_bytes": st["host_rss_peak_bytes"],
                            "d5_device_mem_peak_bytes": st["device_mem_peak_bytes"],
                            "d5_device_mem_source": st["device_mem_source"]}
                    for r in frame.to_dict("records"):
                        r["model"], r["dataset"], r["scene_id"] = sr.source.name, sr.scene.dataset, sr.scene.scene_id
                        calls.append({k: (None if v is pd.NA else v) for k, v in r.items()})
            except Exception as exc:  # noqa: BLE001 - never lose the chunk's rows
                log.exception("D5 failed on scene %s", sr.scene.scene_id)
                cols = {"d5_status": "error", "d5_reason": f"{type(exc).__name__}: {exc}"}
            for o in sr.objects:
                o.row.update(cols)
        return {"timing": calls} if calls else {}

    # ------------------------------------------------------------------ reporting
    @staticmethod
    def scene_table(t) -> pd.DataFrame:
        """One row per timed (model, dataset, scene) from the object table."""
        return _scenes_of(t.objects)

    @staticmethod
    def verdict(t, cfg: EfficiencyConfig) -> dict[str, dict]:
        """model -> {"D5": share of timed scenes under ``scene_seconds``}; n/a for untimed models."""
        df = t.objects
        if df is None or "d5_status" not in df.columns:
            return {}
        sc = _scenes_of(df)
        out = {}
        for model in sorted(df["model"].unique()):
            g = sc[sc["model"] == model] if len(sc) else sc
            n_na = int(df[df["model"] == model].drop_duplicates(["dataset", "scene_id"])["d5_status"]
                       .isin(["no_timing", "bad_timing_log", "error"]).sum())
            if not len(g):
                out[model] = {"D5": share(0, 0, n_na=n_na)}
                continue
            k = int(((g["d5_status"] == "ok") & (g["d5_scene_s"] < cfg.scene_seconds)).sum())
            out[model] = {"D5": share(k, len(g), n_na=n_na)}
        return out

    @staticmethod
    def summary(t, cfg: EfficiencyConfig) -> str:
        """The D5 section of summary.md ('' when no model reported timings)."""
        sc = _scenes_of(t.objects)
        if not len(sc):
            return ""
        calls = t.get("timing")
        verdicts = EfficiencyPlugin.verdict(t, cfg)
        lines = [f"## D5 efficiency (a whole scene under {cfg.scene_seconds:g} s)", "",
                 "| model | D5 | s / scene mean | median | max | s / object mean | peak device memory | peak host RSS | failed scenes | warm-up calls (mean s) |",
                 "|---|---|---|---|---|---|---|---|---|---|"]
        for model, g in sc.groupby("model", sort=True):
            s = g["d5_scene_s"].astype(float)
            obj_s = (g["d5_scene_s"].astype(float).sum() / g["d5_n_objects"].astype(float).sum())
            dev = pd.to_numeric(g["d5_device_mem_peak_bytes"], errors="coerce").max()
            host = pd.to_numeric(g["d5_host_rss_peak_bytes"], errors="coerce").max()
            src = g["d5_device_mem_source"].dropna()
            warm = "0"
            if calls is not None:
                w = calls[(calls["model"] == model) & calls["warmup"].astype(bool)]
                warm = f"{len(w)} ({w['wall_s'].mean():.3f})" if len(w) else "0"
            dev_txt = "n/a" if pd.isna(dev) else f"{dev / 2**30:.2f} GiB ({src.iloc[0] if len(src) else '?'})"
            host_txt = "n/a" if pd.isna(host) else f"{host / 2**30:.2f} GiB"
            lines.append(f"| {model} | {format_cell(verdicts.get(model, {}).get('D5'))} | {s.mean():.3f} | "
                         f"{s.median():.3f} | {s.max():.3f} | {obj_s:.3f} | {dev_txt} | {host_txt} | "
                         f"{int((g['d5_status'] == 'failed').sum())} | {warm} |")
        lines += ["", "Times are wall-clock with the device synchronised before each clock read; warm-up calls "
                  "are excluded (and listed). A failed scene counts as not met. Models without timings "
                  "(probes) read n/a.", ""]
        return "\n".join(lines)


def compute_figure(t, path: str | Path, cfg: EfficiencyConfig = EfficiencyConfig()) -> Path | None:
    """The paper's compute bars: mean time per scene per model (min-max whiskers, the D5 threshold as
    a line) beside peak device memory per model. PNG at ``path``; None when no model has timings."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    sc = _scenes_of(t.objects if hasattr(t, "objects") else t)
    if not len(sc):
        return None
    models = sorted(sc["model"].unique())
    stats = [sc.loc[sc["model"] == m, "d5_scene_s"].astype(float) for m in models]
    mean = np.array([s.mean() for s in stats])
    lo = mean - np.array([s.min() for s in stats])
    hi = np.array([s.max() for s in stats]) - mean
    mem = [pd.to_numeric(sc.loc[sc["model"] == m, "d5_device_mem_peak_bytes"], errors="coerce").max() for m in models]
    host = [pd.to_numeric(sc.loc[sc["model"] == m, "d5_host_rss_peak_bytes"], errors="coerce").max() for m in models]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(4 + 1.2 * len(models), 3.4))
    x = np.arange(len(models))
    ax.bar(x, mean, yerr=[lo, hi], capsize=4, color="#4C72B0")
    ax.axhline(cfg.scene_seconds, color="#C44E52", ls="--", lw=1, label=f"D5: {cfg.scene_seconds:g} s / scene")
    ax.set_xticks(x, models, rotation=30, ha="right")
    ax.set_ylabel("reconstruction time per scene (s)")
    ax.legend(fontsize=8)
    w = 0.38
    dev_gib = np.array([np.nan if pd.isna(v) else v / 2**30 for v in mem])
    host_gib = np.array([np.nan if pd.isna(v) else v / 2**30 for v in host])
    ax2.bar(x - w / 2, np.nan_to_num(dev_gib), w, label="peak device memory", color="#55A868")
    ax2.bar(x + w / 2, np.nan_to_num(host_gib), w, label="peak host RSS", color="#8172B2")
    for xi, d in zip(x, dev_gib):
        if np.isnan(d):
            ax2.text(xi - w / 2, 0, "n/a", ha="center", va="bottom", fontsize=7)
    ax2.set_xticks(x, models, rotation=30, ha="right")
    ax2.set_ylabel("GiB")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
