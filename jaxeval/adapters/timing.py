"""Honest timing of reconstruction calls, and the timing-log schema (PROTOCOL.md 9, D5).

What one timed call measures (``Timer.call``):
- the device is synchronised *before* the clock starts (pending work of earlier calls is not billed)
  and *after* the call returns, before the clock stops: ``jax.block_until_ready`` on every JAX array
  in the returned value, and ``torch.cuda.synchronize()`` when the adapter has imported torch and
  CUDA is present (a model that never imported torch has no torch work in flight);
- wall time with ``time.perf_counter`` around the adapter call only (our own validation and file
  writing are outside);
- peak host RSS of this process, sampled every ``interval`` seconds on a background thread
  (psutil, else ``/proc/self/statm``), plus one read at start and end;
- peak device memory: NVML (``nvidia-ml-py``: this process's used memory on every GPU, sampled)
  where NVML lists this process, and the framework's own counters (torch ``max_memory_allocated``
  after ``reset_peak_memory_stats`` when the model uses torch on CUDA, else JAX ``memory_stats()``
  of the first device: sampled ``bytes_in_use`` and a new ``peak_bytes_in_use``); the row's value
  is the largest reading, ``device_mem_source`` says which answered (``n/a``: none, e.g. CPU only).
- the first ``warmup`` calls of a ``Timer`` (compilation, cache fills, lazy loading) run on the
  first view and are recorded with ``warmup=True``; they never count towards D5.

Timing log (``timing.parquet`` written by ``jaxeval reconstruct``; CSV/JSON for users who timed their
model elsewhere), one row per call; ``TIMING_COLUMNS`` with their meaning:

======================== ========= ==============================================================
column                   required  meaning
======================== ========= ==============================================================
model                    yes       model name (as in the evaluation's ``model`` column)
scene_id                 yes       the frame's scene id (string, e.g. ``"000001"`` or ``"0048/000001"``)
wall_s                   yes       wall-clock seconds of the call (>= 0), device synchronised
dataset                  no        dataset name ("" = any)
object_id                no        empty/null: the call reconstructed the whole view; else one object
warmup                   no        true: a warm-up call, excluded from D5 (default false)
status                   no        ``ok`` (default) or ``failed``
reason                   no        why it failed
n_objects                no        objects the call reconstructed
host_rss_peak_bytes      no        peak resident set size of the process during the call
device_mem_peak_bytes    no        peak device memory during the call
======================== ========= ==============================================================

JSON: a list of such records, or ``{"calls": [...]}``. Repeated rows of the same (model, dataset,
scene_id, object_id) are repeats: their mean counts. A scene's time is the sum over its calls (one
whole-view call, or one per object); a scene with a failed call is failed (D5 not met).
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

TIMING_COLUMNS = ("model", "dataset", "scene_id", "object_id", "call_index", "warmup", "status", "reason",
                  "wall_s", "n_objects", "host_rss_start_bytes", "host_rss_peak_bytes", "device_mem_start_bytes",
                  "device_mem_peak_bytes", "device_mem_source", "device", "started_utc")
REQUIRED = ("model", "scene_id", "wall_s")
SCENE_KEY = ("model", "dataset", "scene_id")


class TimingLogError(ValueError):
    """A timing log that does not follow the schema (the message names the file, row and column)."""


# ----------------------------------------------------------------------------- synchronisation

def _jax_leaves(out: Any, depth: int = 0) -> list:
    """JAX arrays anywhere in ``out`` (dicts, lists, tuples, dataclasses, mesh metadata), bounded depth."""
    if depth > 6 or out is None:
        return []
    if "jax" in sys.modules:
        import jax

        if isinstance(out, jax.Array):
            return [out]
    if isinstance(out, dict):
        return [a for v in out.values() for a in _jax_leaves(v, depth + 1)]
    if isinstance(out, (list, tuple)):
        return [a for v in out for a in _jax_leaves(v, depth + 1)]
    if dataclasses.is_dataclass(out) and not isinstance(out, type):
        return [a for f in dataclasses.fields(out) for a in _jax_leaves(getattr(out, f.name), depth + 1)]
    meta = getattr(out, "metadata", None)
    return _jax_leaves(meta, depth + 1) if isinstance(meta, dict) else []


def torch_cuda():
    """The torch module when the process has imported it and CUDA is available, else None."""
    torch = sys.modules.get("torch")
    try:
        return torch if torch is not None and torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001 - a broken CUDA setup means nothing to synchronise
        return None


def synchronize(out: Any = None) -> None:
    """Wait for all device work behind ``out`` (JAX arrays) and for torch's CUDA stream."""
    leaves = _jax_leaves(out)
    if leaves:
        import jax

        jax.block_until_ready(leaves)
    torch = torch_cuda()
    if torch is not None:
        torch.cuda.synchronize()


# ----------------------------------------------------------------------------- memory

def host_rss_bytes() -> int | None:
    """Resident set size of this process in bytes (psutil, else /proc/self/statm), or None."""
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except Exception:  # noqa: BLE001 - psutil missing or unsupported
        pass
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


class _DeviceMemory:
    """This process's device memory: NVML's per-process figure where NVML lists this process (in a
    container NVML may report host PIDs: then it cannot), else the framework's own counter (torch
    when the model uses it on CUDA, else JAX's ``memory_stats``). ``source`` names what answered."""

    def __init__(self) -> None:
        self._nvml, self._handles, self._fw, self._jax_peak0 = None, [], None, 0
        self.used: set[str] = set()
        try:
            import pynvml  # nvidia-ml-py

            pynvml.nvmlInit()
            self._handles = [pynvml.nvmlDeviceGetHandleByIndex(i) for i in range(pynvml.nvmlDeviceGetCount())]
            self._nvml = pynvml
        except Exception:  # noqa: BLE001 - no NVML (no NVIDIA driver or package)
            pass

    @property
    def source(self) -> str:
        return "+".join(sorted(self.used)) if self.used else "n/a"

    def _framework(self) -> str | None:
        if torch_cuda() is not None:
            return "torch"
        try:
            import jax

            st = jax.devices()[0].memory_stats()
            return "jax" if st and "bytes_in_use" in st else None
        except Exception:  # noqa: BLE001
            return None

    def _nvml_own(self) -> int | None:
        if self._nvml is None:
            return None
        pid, total, found = os.getpid(), 0, False
        for h in self._handles:
            try:
                procs = self._nvml.nvmlDeviceGetComputeRunningProcesses(h)
            except Exception:  # noqa: BLE001
                continue
            for p in procs:
                if p.pid == pid:
                    found = True
                    total += int(p.usedGpuMemory or 0)
        return total if found else None

    def now(self) -> int | None:
        v = self._nvml_own()
        if v is not None:
            self.used.add("nvml")
            return v
        if self._fw == "torch":
            self.used.add("torch")
            return int(torch_cuda().cuda.memory_allocated())
        if self._fw == "jax":
            import jax

            self.used.add("jax")
            return int(jax.devices()[0].memory_stats().get("bytes_in_use", 0))
        return None

    def start(self) -> int | None:
        self.used = set()
        self._fw = self._framework()
        if self._fw == "torch":
            torch_cuda().cuda.reset_peak_memory_stats()
        if self._fw == "jax":
            import jax

            self._jax_peak0 = int(jax.devices()[0].memory_stats().get("peak_bytes_in_use", 0))
        return self.now()

    def exact_peak(self) -> int | None:
        """A peak the framework tracked itself (between samples), if it has one."""
        if self._fw == "torch":
            self.used.add("torch")
            return int(torch_cuda().cuda.max_memory_allocated())
        if self._fw == "jax":
            import jax

            peak = int(jax.devices()[0].memory_stats().get("peak_bytes_in_use", 0))
            if peak > self._jax_peak0:  # a process-lifetime peak: only a new one is this call's
                self.used.add("jax")
                return peak
        return None


class MemorySampler:
    """Context manager: peak host RSS and device memory while the block runs, sampled every
    ``interval`` seconds on a daemon thread (plus reads at entry and exit)."""

    def __init__(self, interval: float = 0.005, device: _DeviceMemory | None = None) -> None:
        self.interval = float(interval)
        self.device = device or _DeviceMemory()
        self.host_start = self.host_peak = self.dev_start = self.dev_peak = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def _max(a: int | None, b: int | None) -> int | None:
        return b if a is None else a if b is None else max(a, b)

    def _sample(self) -> None:
        self.host_peak = self._max(self.host_peak, host_rss_bytes())
        try:
            self.dev_peak = self._max(self.dev_peak, self.device.now())
        except Exception:  # noqa: BLE001 - a failing read must not kill the sampler
            pass

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    def __enter__(self) -> "MemorySampler":
        self.host_start = self.host_peak = host_rss_bytes()
        try:
            self.dev_start = self.dev_peak = self.device.start()
        except Exception:  # noqa: BLE001
            self.dev_start = self.dev_peak = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="jaxeval-memory-sampler", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sample()
        try:
            self.dev_peak = self._max(self.dev_peak, self.device.exact_peak())
        except Exception:  # noqa: BLE001
            pass


# ----------------------------------------------------------------------------- timed calls

def _device_name() -> str:
    try:
        import jax

        d = jax.devices()[0]
        return f"{d.platform}:{getattr(d, 'device_kind', '')}"
    except Exception:  # noqa: BLE001
        return "unknown"


class Timer:
    """Times adapter calls of one model, one row per call (``rows``).

    ``warmup``: calls made on the first view before its timed call, recorded with ``warmup=True``
    and excluded from D5. ``interval``: memory sampling period in seconds."""

    def __init__(self, model: str, warmup: int = 1, interval: float = 0.005) -> None:
        if int(warmup) < 0:
            raise ValueError("warmup must be >= 0")
        self.model, self.warmup, self.interval = model, int(warmup), float(interval)
        self.rows: list[dict] = []
        self._warm = self.warmup == 0
        self._device = _DeviceMemory()
        self._device_name = _device_name()

    def _one(self, fn: Callable, view, object_id: str | None, warmup: bool) -> tuple[Any, BaseException | None, dict]:
        synchronize()
        out, err = None, None
        started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
        with MemorySampler(self.interval, self._device) as mem:
            t0 = time.perf_counter()
            try:
                out = fn(view)
                synchronize(out)
            except Exception as exc:  # noqa: BLE001 - a crashing call becomes a failed row
                err = exc
            wall = time.perf_counter() - t0
        row = {"model": self.model, "dataset": view.dataset, "scene_id": view.scene_id, "object_id": object_id,
               "call_index": len(self.rows), "warmup": warmup, "status": "ok" if err is None else "failed",
               "reason": "" if err is None else f"{type(err).__name__}: {err}", "wall_s": wall,
               "n_objects": len(view.object_ids), "host_rss_start_bytes": mem.host_start,
               "host_rss_peak_bytes": mem.host_peak, "device_mem_start_bytes": mem.dev_start,
               "device_mem_peak_bytes": mem.dev_peak, "device_mem_source": self._device.source,
               "device": self._device_name, "started_utc": started}
        self.rows.append(row)
        return out, err, row

    def call(self, fn: Callable, view, object_id: str | None = None) -> tuple[Any, BaseException | None, dict]:
        """Run ``fn(view)`` timed (after the warm-up calls if this is the first). Returns (output or
        None, the exception or None, the timed row). Never raises for the adapter's exceptions."""
        if not self._warm:
            self._warm = True
            for _ in range(self.warmup):
                self._one(fn, view, object_id, True)
        return self._one(fn, view, object_id, False)


# ----------------------------------------------------------------------------- logs

def timing_frame(rows: list[dict]) -> pd.DataFrame:
    """Rows -> a DataFrame with every ``TIMING_COLUMNS`` column (missing ones null), stable dtypes."""
    df = pd.DataFrame(list(rows))
    for c in TIMING_COLUMNS:
        if c not in df.columns:
            df[c] = None
    df = df[list(TIMING_COLUMNS) + [c for c in df.columns if c not in TIMING_COLUMNS]]
    for c in ("model", "dataset", "scene_id", "object_id", "status", "reason", "device_mem_source", "device", "started_utc"):
        df[c] = df[c].astype(object).where(df[c].notna(), None)
    df["warmup"] = df["warmup"].fillna(False).astype(bool)
    for c in ("wall_s",):
        df[c] = pd.to_numeric(df[c]).astype(float)
    for c in ("call_index", "n_objects", "host_rss_start_bytes", "host_rss_peak_bytes", "device_mem_start_bytes",
              "device_mem_peak_bytes"):
        df[c] = pd.to_numeric(df[c]).astype("Int64")
    return df


def write_timing_log(rows: list[dict] | pd.DataFrame, path: str | Path) -> Path:
    """Write rows as ``.parquet``, ``.csv`` or ``.json`` (by suffix), atomically."""
    path = Path(path)
    df = rows if isinstance(rows, pd.DataFrame) else timing_frame(rows)
    tmp = path.with_name(path.name + ".tmp")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        df.to_parquet(tmp, index=False)
    elif suffix == ".csv":
        df.to_csv(tmp, index=False)
    elif suffix == ".json":
        tmp.write_text(json.dumps({"calls": json.loads(df.to_json(orient="records"))}, indent=1))
    else:
        raise TimingLogError(f"{path}: unknown timing-log format {suffix!r} (.parquet, .csv or .json)")
    os.replace(tmp, path)
    return path


def _as_bool(v: Any, where: str) -> bool:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return False
    s = str(v).strip().lower()
    if s in ("true", "1", "yes", "y", "t"):
        return True
    if s in ("false", "0", "no", "n", "f", ""):
        return False
    raise TimingLogError(f"{where}: warmup={v!r} is not a boolean")


def read_timing_log(path: str | Path) -> pd.DataFrame:
    """Read and validate a timing log (schema in the module docstring): ``.parquet``, ``.csv`` or
    ``.json``. Returns a frame with every ``TIMING_COLUMNS`` column. Raises ``TimingLogError``
    naming the file, the row and the column on anything that does not follow the schema."""
    path = Path(path)
    if not path.is_file():
        raise TimingLogError(f"timing log {path} does not exist")
    suffix = path.suffix.lower()
    text_cols = {c: str for c in ("model", "dataset", "scene_id", "object_id", "status", "reason")}
    try:
        if suffix == ".parquet":
            df = pd.read_parquet(path)
        elif suffix == ".csv":
            df = pd.read_csv(path, dtype=text_cols, keep_default_na=False, na_values={"wall_s": [""]})
        elif suffix == ".json":
            raw = json.loads(path.read_text())
            if isinstance(raw, dict):
                raw = raw.get("calls")
            if not isinstance(raw, list) or not all(isinstance(r, dict) for r in raw):
                raise TimingLogError(f'{path}: a JSON timing log is a list of records or {{"calls": [records]}}')
            df = pd.DataFrame(raw)
        else:
            raise TimingLogError(f"{path}: unknown timing-log format {suffix!r} (.parquet, .csv or .json)")
    except TimingLogError:
        raise
    except Exception as exc:  # parser errors of pandas / json
        raise TimingLogError(f"{path}: unreadable timing log: {type(exc).__name__}: {exc}") from exc
    if len(df) == 0:
        raise TimingLogError(f"{path}: the timing log has no rows")
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise TimingLogError(f"{path}: missing required column(s) {missing} (required: {list(REQUIRED)}; "
                             f"found: {list(df.columns)})")
    for i, r in enumerate(df.to_dict("records")):
        where = f"{path} row {i + 1}"
        for c in ("model", "scene_id"):
            v = r.get(c)
            if v is None or (isinstance(v, float) and np.isnan(v)) or str(v).strip() == "":
                raise TimingLogError(f"{where}: {c} is empty")
        try:
            w = float(r["wall_s"])
        except (TypeError, ValueError):
            raise TimingLogError(f"{where}: wall_s={r['wall_s']!r} is not a number of seconds") from None
        if not np.isfinite(w) or w < 0:
            raise TimingLogError(f"{where}: wall_s={r['wall_s']!r} must be a finite number >= 0")
        st = r.get("status")
        if st not in (None, "", "ok", "failed") and not (isinstance(st, float) and np.isnan(st)):
            raise TimingLogError(f"{where}: status={st!r} must be 'ok' or 'failed'")
        if "warmup" in r:
            _as_bool(r["warmup"], where)
        for c in ("n_objects", "host_rss_peak_bytes", "device_mem_peak_bytes"):
            v = r.get(c)
            if v is None or v == "" or (isinstance(v, float) and np.isnan(v)) or v is pd.NA:
                continue
            try:
                if float(v) < 0:
                    raise ValueError
            except (TypeError, ValueError):
                raise TimingLogError(f"{where}: {c}={v!r} must be a number >= 0") from None
    df = df.copy()
    df["scene_id"] = df["scene_id"].astype(str)
    df["model"] = df["model"].astype(str)
    if "dataset" not in df.columns:
        df["dataset"] = ""
    df["dataset"] = df["dataset"].fillna("").astype(str)
    if "object_id" in df.columns:
        df["object_id"] = df["object_id"].map(lambda v: None if v is None or v is pd.NA or (isinstance(v, float) and np.isnan(v))
                                              or str(v) == "" else str(v))
    if "status" in df.columns:
        df["status"] = df["status"].map(lambda v: "ok" if v in (None, "") or (isinstance(v, float) and np.isnan(v)) else v)
    else:
        df["status"] = "ok"
    if "warmup" in df.columns:
        df["warmup"] = [_as_bool(v, str(path)) for v in df["warmup"]]
    for c in ("n_objects", "host_rss_peak_bytes", "device_mem_peak_bytes"):
        if c in df.columns:
            df[c] = pd.to_numeric(df[c].replace("", None), errors="coerce")
    if "reason" in df.columns:
        df["reason"] = df["reason"].fillna("").astype(str)
    return timing_frame(df.to_dict("records"))


def scene_times(df: pd.DataFrame) -> pd.DataFrame:
    """Per (model, dataset, scene_id): ``scene_s`` (sum over the scene's calls of each call key's
    mean over repeats, warm-ups excluded), ``n_objects``, ``object_s`` (= scene_s / n_objects),
    ``status`` (failed if any timed call failed), ``reason``, peak memories (max over calls),
    ``n_calls``, ``n_warmup``."""
    cols = list(SCENE_KEY) + ["scene_s", "n_objects", "object_s", "status", "reason", "host_rss_peak_bytes",
                              "device_mem_peak_bytes", "device_mem_source", "n_calls", "n_warmup"]
    if df is None or len(df) == 0:
        return pd.DataFrame(columns=cols)
    df = df.copy()
    df["dataset"] = df["dataset"].fillna("")
    df["_obj"] = df["object_id"].fillna("\x00scene")
    out = []
    for key, g in df.groupby(list(SCENE_KEY), sort=False, dropna=False):
        timed = g[~g["warmup"].astype(bool)]
        per_key = timed.groupby("_obj", sort=False)["wall_s"].mean()
        failed = timed[timed["status"] != "ok"]
        if (timed["_obj"] == "\x00scene").any():
            n_obj = timed["n_objects"].max()
            n_obj = None if pd.isna(n_obj) else int(n_obj)
        else:
            n_obj = int(timed["_obj"].nunique()) if len(timed) else None
        scene_s = float(per_key.sum()) if len(timed) else float("nan")
        hp, dp = timed["host_rss_peak_bytes"].max(), timed["device_mem_peak_bytes"].max()
        src = timed["device_mem_source"].dropna()
        out.append(dict(zip(SCENE_KEY, key), scene_s=scene_s, n_objects=n_obj,
                        object_s=scene_s / n_obj if n_obj else float("nan"),
                        status="failed" if len(failed) or not len(timed) else "ok",
                        reason="; ".join(dict.fromkeys(failed["reason"].fillna("").astype(str))) if len(failed)
                        else ("" if len(timed) else "only warm-up calls"),
                        host_rss_peak_bytes=None if pd.isna(hp) else int(hp),
                        device_mem_peak_bytes=None if pd.isna(dp) else int(dp),
                        device_mem_source=src.iloc[0] if len(src) else None,
                        n_calls=int(len(timed)), n_warmup=int(g["warmup"].astype(bool).sum())))
    return pd.DataFrame(out, columns=cols)
