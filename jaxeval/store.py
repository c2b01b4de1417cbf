"""Checkpointed results: one atomic parquet shard per finished chunk of samples, merged at the end.

A shard is written to a temporary name and renamed into place (atomic on POSIX), so a run killed at
any point leaves only whole shards; a restart with the same config skips every chunk whose shard
exists and recomputes nothing else. The run directory records the config hash it belongs to; a
different config in the same directory fails fast instead of mixing results.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import pandas as pd

KEY_COLUMNS = ("model", "dataset", "scene_id", "object_id")


class StoreError(RuntimeError):
    pass


class ResultStore:
    """Results of one run directory. ``shard(i)`` is the parquet file of work chunk i."""

    def __init__(self, run_dir: str | Path, config_hash: str, resume: bool = True, chunk_size: int | None = None):
        self.dir = Path(run_dir)
        self.shard_dir = self.dir / "shards"
        self.config_hash = config_hash
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        stamp = self.dir / "store.json"
        if stamp.exists():
            prev = json.loads(stamp.read_text())
            old, old_chunk = prev.get("config_hash"), prev.get("chunk_size")
            if not resume:
                for p in self.shard_dir.glob("*.parquet"):
                    p.unlink()
            elif old != config_hash:
                raise StoreError(
                    f"{self.dir} holds results of another config (hash {old}, this run {config_hash}); "
                    "use another run directory or resume=false to discard them")
            elif (chunk_size is not None and old_chunk is not None and old_chunk != chunk_size
                  and any(self.shard_dir.glob("*.parquet"))):
                # shards are numbered by chunk: another chunking would skip or repeat samples
                raise StoreError(
                    f"{self.dir} holds shards of chunk_size={old_chunk} (this run chunk_size={chunk_size}); "
                    f"resume with chunk_size={old_chunk}, or use resume=false to discard them")
        _atomic_write_text(stamp, json.dumps({"config_hash": config_hash, "chunk_size": chunk_size}))

    def shard(self, chunk: int) -> Path:
        return self.shard_dir / f"chunk-{chunk:06d}.parquet"

    def done(self, chunk: int) -> bool:
        return self.shard(chunk).exists()

    def table_shard(self, table: str, chunk: int) -> Path:
        return self.shard_dir / f"{table}-chunk-{chunk:06d}.parquet"

    def write(self, chunk: int, rows: list[dict], tables: dict[str, list[dict]] | None = None) -> None:
        """Chunk ``chunk``'s object rows, plus rows of extra tables (e.g. ``pairs``, ``scenes``).
        Extra tables are written first and the object shard last: it marks the chunk done."""
        for name, extra in (tables or {}).items():
            if extra:
                _atomic_parquet(pd.DataFrame(extra), self.table_shard(name, chunk))
        _atomic_parquet(pd.DataFrame(rows), self.shard(chunk))

    def read(self, chunk: int) -> pd.DataFrame:
        return pd.read_parquet(self.shard(chunk))

    def merge(self, n_chunks: int, table_keys: dict[str, tuple[str, ...]] | None = None) -> pd.DataFrame:
        """All shards 0..n_chunks-1 in order -> results.parquet (atomically), and each extra table
        -> ``<table>.parquet``. Checks that no key repeats. Returns the object table."""
        frames = [self.read(i) for i in range(n_chunks) if self.done(i)]
        df = _merge(frames, KEY_COLUMNS, self.dir / "results.parquet")
        for name, keys in (table_keys or {}).items():
            parts = [pd.read_parquet(self.table_shard(name, i)) for i in range(n_chunks)
                     if self.done(i) and self.table_shard(name, i).exists()]
            _merge(parts, keys, self.dir / f"{name}.parquet")
        return df


def _merge(frames: list[pd.DataFrame], keys: tuple[str, ...], out: Path) -> pd.DataFrame:
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(keys))
    # a canonical column order, whatever mix of failed and scored rows each shard holds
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


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
