"""The Hydra application: ``jaxeval [overrides]`` (``-m`` for multirun sweeps).

With no arguments it evaluates every probe model on the embedded default object set and prints a
per-model summary. Outputs per run directory: results.parquet, summary.csv, summary.md, protocol.json.
"""
from __future__ import annotations

import hashlib
import json
import logging
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from .batching import resolve_batch_size
from .datasets.base import DatasetError
from .metrics.plugins import build_metrics, placement
from .report.figures import OverlayMetric, write_scene_figures
from .report.summary import write_summary
from .runner import ConfigError, Evaluator, config_hash, d1_config
from .sources import build_sources
from .store import ResultStore, StoreError
from .types import DEFAULT_BUCKETS

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def short_dirname(name: str, limit: int = 100) -> str:
    """Run-directory name from Hydra's override string: kept as is when short, else a readable
    prefix plus a hash (file systems cap a name at 255 bytes; stage lists get long)."""
    name = name or "default"
    if len(name) <= limit and "/" not in name:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:10]
    return f"{name[:limit - 12].replace('/', '_')}-{digest}"


OmegaConf.register_new_resolver("jaxeval_dirname", short_dirname, replace=True)
log = logging.getLogger("jaxeval")

# Keys that do not change results (excluded from the config hash).
NON_SEMANTIC = ("resume", "progress", "summary_print", "batch_size", "chunk_size", "figures")
VERSIONED = ("jax", "jaxlib", "numpy", "scipy", "trimesh", "pandas", "pyarrow", "hydra-core",
             "mujoco", "mujoco-mjx", "optax", "orbax-checkpoint", "jaxeval")


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=Path(__file__).resolve().parent,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict[str, str]:
    got = {}
    for name in VERSIONED:
        try:
            got[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            got[name] = "not installed"
    got["python"] = platform.python_version()
    return got


def semantic_config(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in NON_SEMANTIC and k != "hydra"}


def evaluate(cfg: DictConfig, run_dir: Path) -> dict:
    """Run one configured evaluation into run_dir; returns the protocol card."""
    import jax

    plain = OmegaConf.to_container(cfg, resolve=True)
    d1 = d1_config(plain)
    metrics = build_metrics(plain, seed=int(cfg.seed))
    batch = resolve_batch_size(cfg.batch_size, d1, n_items=int(cfg.chunk_size))
    chash = config_hash(semantic_config(plain))
    try:
        dataset = instantiate(cfg.dataset, _convert_="all")
    except Exception as exc:  # Hydra wraps constructor errors
        cause = exc.__cause__ or exc
        raise DatasetError(f"cannot open dataset {cfg.dataset.get('name')!r}: {cause}") from exc
    sources = build_sources(plain["model"], plain["dataset"])
    run_dir.mkdir(parents=True, exist_ok=True)
    card = {
        "config": semantic_config(plain), "config_hash": chash, "protocol": {
            "n_points": d1.n_points, "sampling": d1.sampling, "n_starts": d1.align.n_starts,
            "icp_stages": [vars(s) for s in d1.align.stages], "icp_rel_tol": d1.align.rel_tol,
            "scale_from": d1.align.scale_from, "fscore_taus_m": list(d1.taus),
            "d1_threshold_m": d1.threshold, "cd_definition": "(acc + comp) / 2, unsquared Euclidean"},
        "profile": plain.get("profile_name", "custom"), "batch_size": batch, "models": [s.name for s in sources], "versions": versions(), "git_revision": git_revision(),
        "devices": [str(d) for d in jax.devices()], "argv": sys.argv[1:],
    }
    # the store first: a clash with the directory's earlier results must leave its protocol card alone
    store = ResultStore(run_dir, chash, resume=bool(cfg.resume), chunk_size=int(cfg.chunk_size))
    (run_dir / "protocol.json").write_text(json.dumps(card, indent=2, default=str))
    fig_cfg = plain.get("figures") or {}
    if fig_cfg.get("enabled", False):
        metrics.append(OverlayMetric(run_dir / "figures", max_scenes=int(fig_cfg.get("max_scenes", 4)),
                                     scale=float(fig_cfg.get("scale", 0.5)),
                                     placement=placement(plain)))
    buckets = tuple(cfg.buckets) if cfg.buckets else DEFAULT_BUCKETS
    ev = Evaluator(dataset, sources, d1, seed=int(cfg.seed), batch_size=batch,
                   chunk_size=int(cfg.chunk_size), buckets=buckets, progress=bool(cfg.progress), cfg_hash=chash,
                   metrics=metrics)
    df = ev.run(store)
    if fig_cfg.get("enabled", False):
        for path in write_scene_figures(run_dir, dataset.scenes(), [s.name for s in sources],
                                        scale=float(fig_cfg.get("scale", 0.5))):
            log.info("figure %s", path)
    _, md = write_summary(df, run_dir, d1.threshold)
    if cfg.summary_print:
        print(f"\njaxeval: {len(df)} rows -> {run_dir / 'results.parquet'}")
        print(f"profile {card['profile']}: {d1.n_points} points, {d1.align.n_starts} ICP starts"
              + (" (a CPU demo, not the paper's protocol: profile=paper)" if card["profile"] == "quick" else "") + "\n")
        print(md)
    return card


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base=None)
def _hydra_main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        evaluate(cfg, run_dir)
    except (ConfigError, DatasetError, StoreError) as exc:
        log.error("%s", exc)
        print(f"jaxeval: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def main() -> None:
    """Console script entry point."""
    _hydra_main()


if __name__ == "__main__":
    main()
