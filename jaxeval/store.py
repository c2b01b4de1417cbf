"""Checkpointed results keyed by content: one atomic parquet shard per finished chunk, merged at the end.

Every row carries its ``group_key`` (``jaxeval.keys.group_key``: the semantic config, the package
version, the scene record and the content of its input files). A shard is written to a temporary name
and renamed into place (atomic on POSIX), extra tables first and the object shard last, so a run
killed at any point leaves only whole chunks. A rerun computes exactly the groups whose key is not in
a shard yet, and the merged tables hold exactly the groups of the current plan: rows of inputs that
changed or no longer exist are left out (and counted), never reported as current.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import pandas as pd

from .errors import StoreError

KEY_COLUMNS = ("model", "dataset", "scene_id", "object_id")
GROUP = "group_key"
log = logging.getLogger("jaxeval")

__all__ = ["ResultStore", "StoreError", "KEY_COLUMNS", "GROUP"]


class ResultStore:
    """Results of one run directory (``shards/``). ``resume=False`` discards every shard first."""

    def __init__(self, run_dir: str | Path, resume: bool = True):
        self.dir = Path(run_dir)
        self.shard_dir = self.dir / "shards"
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            for p in self.shard_dir.glob("*.parquet"):
                p.unlink()
        self._done: set[str] | None = None

    def _object_shards(self) -> list[Path]:
        return sorted(self.shard_dir.glob("objects-*.parquet"))

    def done_keys(self) -> set[str]:
        """Group keys with finished rows in some shard."""
        if self._done is None:
            done: set[str] = set()
            for p in self._object_shards():
                try:
                    done.update(pd.read_parquet(p, columns=[GROUP])[GROUP].astype(str))
                except Exception as exc:  # a foreign or damaged file: its groups are recomputed
                    log.warning("ignoring unreadable shard %s: %s", p.name, exc)
            self._done = done
        return self._done

    @staticmethod
    def chunk_id(group_keys: list[str]) -> str:
        return hashlib.sha1("|".join(group_keys).encode()).hexdigest()[:16]

    def write(self, group_keys: list[str], rows: list[dict], tables: dict[str, list[dict]] | None = None) -> None:
        """One finished chunk: its object rows and the rows of extra tables (each row has ``group_key``)."""
        cid = self.chunk_id(group_keys)
        for name, extra in (tables or {}).items():
            if extra:
                _atomic_parquet(pd.DataFrame(extra), self.shard_dir / f"{name}-{cid}.parquet")
        _atomic_parquet(pd.DataFrame(rows), self.shard_dir / f"objects-{cid}.parquet")
        if self._done is not None:
            self._done.update(group_keys)

    def merge(self, plan: list[str], table_keys: dict[str, tuple[str, ...]] | None = None) -> tuple[pd.DataFrame, dict]:
        """The groups of ``plan`` (in plan order) -> results.parquet and ``<table>.parquet`` (atomic).
        Returns (object table, {"stale_groups": n}): groups in the shards but not in the plan are left out."""
        order = {k: i for i, k in enumerate(plan)}
        frames, cids = [], []
        for p in self._object_shards():
            df = pd.read_parquet(p)
            if GROUP not in df:
                continue
            frames.append(df)
            cids.append(p.stem.split("-", 1)[1])
        seen_groups = set()
        for df in frames:
            seen_groups.update(df[GROUP].astype(str))
        stale = len(seen_groups - set(order))
        objects = _select(frames, order, KEY_COLUMNS, self.dir / "results.parquet")
        for name, keys in (table_keys or {}).items():
            parts = [pd.read_parquet(self.shard_dir / f"{name}-{c}.parquet") for c in cids
                     if (self.shard_dir / f"{name}-{c}.parquet").exists()]
            _select(parts, order, keys, self.dir / f"{name}.parquet")
        return objects, {"stale_groups": stale}


def _select(frames: list[pd.DataFrame], order: dict[str, int], keys: tuple[str, ...], out: Path) -> pd.DataFrame:
    frames = [f[f[GROUP].astype(str).isin(order)] for f in frames if GROUP in f]
    frames = [f for f in frames if len(f)]
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=[*keys, GROUP])
    if len(df):
        # one copy per group (a group is computed once; a copy can only come from an older shard)
        df = df.assign(_o=df[GROUP].astype(str).map(order))
        df = df.drop_duplicates(subset=[k for k in keys if k in df.columns], keep="first")
        df = df.sort_values(["_o"], kind="stable").drop(columns=["_o"]).reset_index(drop=True)
    first = [c for c in (*keys, "status", "reason", "flags") if c in df.columns]
    df = df[first + sorted(c for c in df.columns if c not in first)]
    dup = df.duplicated(subset=[k for k in keys if k in df.columns], keep=False) if len(df) else None
    if dup is not None and dup.any():
        raise StoreError(f"duplicate rows in {out.name} for {df.loc[dup, list(keys)].head().to_dict('records')}")
    _atomic_parquet(df, out)
    return df


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_suffix(".parquet.tmp")
    df.to_parquet(tmp, index=False)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=str))
