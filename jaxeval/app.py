"""The Hydra application: ``jaxeval [overrides]`` (``-m`` for multirun sweeps).

With no arguments it evaluates every probe model on the embedded default object set and prints a
per-model summary. Outputs per run directory: results.parquet, summary.csv, summary.md, protocol.json.
"""
from __future__ import annotations

import hashlib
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
from .errors import ConfigError, DatasetError, StoreError
from .plugin import PLUGINS, RunContext, Tables, plugin_class
from .report.figures import OverlayMetric, write_scene_figures
from .report.summary import write_summary
from .runner import Evaluator
from .settings import load_settings
from .sources import build_sources
from .store import ResultStore, write_json
from .xla_flags import cpu_fast_compile


CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def _split_overrides(name: str) -> list[str]:
    """``a=1,b=[x,y],c=2`` -> ["a=1", "b=[x,y]", "c=2"] (commas inside brackets or quotes stay)."""
    out, depth, cur, quote = [], 0, "", None
    for ch in name:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    return out + [cur] if cur else out


def _swept_keys() -> set[str]:
    """Keys the command line sweeps (``key=a,b``), readable first in run-directory names."""
    out = set()
    for a in sys.argv[1:]:
        if "=" in a and not a.startswith("-"):
            k, v = a.split("=", 1)
            if len(_split_overrides(v)) > 1:
                out.add(k.lstrip("+~"))
    return out


def short_dirname(name: str, limit: int = 150) -> str:
    """Run-directory name from Hydra's override string: kept as is when short; else the overrides that
    fit are kept readable (shortest first, so swept values like ``model=oracle`` survive a long
    ``align.stages=[...]``), the rest replaced by a count, and a hash of the whole string makes the
    name unique (file systems cap a name at 255 bytes)."""
    name = name or "default"
    if len(name) <= limit and "/" not in name:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:10]
    items = [i.replace("/", "_") for i in _split_overrides(name)]
    keep, used = set(), 0
    swept = _swept_keys()
    for k in sorted(range(len(items)), key=lambda k: (items[k].split("=", 1)[0] not in swept, len(items[k]))):
        if used + len(items[k]) + 1 > limit - 24:
            break
        keep.add(k)
        used += len(items[k]) + 1
    parts = [items[k] for k in range(len(items)) if k in keep]
    dropped = len(items) - len(parts)
    return ",".join(parts) + (f",+{dropped}" if dropped else "") + f"-{digest}"


SWEEP_NAME_EXCLUDE = ("hydra.", "hydra/", "resume=", "progress=", "summary_print=", "dataset=")


def sweep_dirname(*_args) -> str:
    """The folder of one multirun sweep, from the command line's overrides (swept lists included), so
    the same sweep command resumes in the same folder and another sweep never overwrites its files."""
    over = [a for a in sys.argv[1:] if not a.startswith("-") and "=" in a and not a.startswith(SWEEP_NAME_EXCLUDE)]
    return short_dirname(",".join(over), limit=80)


OmegaConf.register_new_resolver("jaxeval_dirname", short_dirname, replace=True)
OmegaConf.register_new_resolver("jaxeval_sweepname", sweep_dirname, replace=True)
log = logging.getLogger("jaxeval")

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


def _skipped(settings, tables: Tables, plugins) -> dict[str, str]:
    """Desiderata this run did not evaluate, and why (listed in summary.md; never counted as passes)."""
    out = {}
    for name in PLUGINS:
        if name in settings.groups and not getattr(settings.groups[name], "enabled", True):
            out[name] = f"switched off ({name}=off or {name}.enabled=false)"
    for p in plugins:
        cells = type(p).verdict(tables, settings.groups[p.name])
        if cells and all(not c.get("n") for m in cells.values() for c in m.values()):
            col = getattr(p, "status_column", None)  # the plugin's own per-object status, if it writes one
            na = sorted({str(v) for v in tables.objects[col].dropna().unique() if str(v) != "ok"}) \
                if col in tables.objects.columns else []
            out[p.name] = "nothing evaluable" + (f" ({', '.join(na)})" if na else "")
        elif not cells and p.name != "accuracy" and not type(p).summary(tables, settings.groups[p.name]):
            out[p.name] = "nothing evaluable in this dataset (no scenes, camera or pairs)"
    return out


def folder_default_model(plain: dict, task_overrides: list[str] | None) -> dict:
    """``dataset=folder`` without an explicit ``model=...`` scores every model under ROOT/recon when that
    folder exists (the probes otherwise): what a user of the folder layout means."""
    chose_model = any(o.lstrip("+~").split("=", 1)[0] == "model" for o in (task_overrides or []))
    ds = plain.get("dataset") or {}
    if chose_model or ds.get("name") != "folder" or not ds.get("root"):
        return plain
    recon = Path(ds["root"]) / "recon"
    if recon.is_dir():
        plain = dict(plain)
        plain["model"] = {"kind": "folder", "recon_root": None, "models": None,
                          "units": (plain.get("model") or {}).get("units", "m")}
        log.info("dataset=folder: scoring every model under %s (model=probes for the built-in probes)", recon)
    return plain


def use_compile_cache(folder: str) -> str:
    """Point JAX's persistent compilation cache at ``folder`` (created; entries for compiles of
    >= 0.5 s, or of the seconds in ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` when that is set)
    unless the process already has one, and return the folder in use. JAX opens the folder once, at
    its first compile, so a cache already configured (by the embedding process: a test session, a
    notebook, a training loop; or by an earlier run in this process) is kept with its own threshold:
    switching would only raise the threshold and drop smaller entries (the tests keep every entry)."""
    import os

    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        if current != str(Path(folder).resolve()):
            log.info("keeping this process's compilation cache %s (compile_cache=%s not used)", current, folder)
        return current
    path = str(Path(folder).resolve())
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # else jax read it already
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def evaluate(cfg: DictConfig, run_dir: Path, task_overrides: list[str] | None = None) -> dict:
    """Run one configured evaluation into run_dir; returns the protocol card. ``task_overrides``: the
    command line's overrides (they decide defaults that depend on what the user chose)."""
    import jax

    plain = folder_default_model(OmegaConf.to_container(cfg, resolve=True), task_overrides)
    settings = load_settings(plain)
    run = settings.run
    cpu_fast_compile(run.xla_cpu_fast_compile)  # before the first computation starts a backend
    if run.compile_cache:
        use_compile_cache(run.compile_cache)
    d1 = settings.d1
    batch = resolve_batch_size(run.batch_size, d1, n_items=run.chunk_size)
    chash = settings.hash()
    try:
        dataset = instantiate(cfg.dataset, _convert_="all")
    except Exception as exc:  # Hydra wraps constructor errors
        cause = exc.__cause__ or exc
        raise DatasetError(f"cannot open dataset {cfg.dataset.get('name')!r}: {cause}") from exc
    sources = build_sources(settings.model, settings.dataset)
    for src in sources:  # sources that need the dataset (e.g. the whole_scene probe joins its meshes)
        if hasattr(src, "bind"):
            src.bind(dataset)
    run_dir.mkdir(parents=True, exist_ok=True)
    ctx = RunContext(seed=run.seed, d1=d1, placement=run.placement, run_dir=run_dir)
    plugins = [plugin_class(n)(settings.groups[n], ctx) for n in PLUGINS if n in settings.enabled()]
    card = {
        "config": settings.as_dict(), "config_hash": chash, "protocol": {
            "n_points": d1.n_points, "sampling": d1.sampling, "n_starts": d1.align.n_starts,
            "icp_stages": [vars(s) for s in d1.align.stages], "icp_rel_tol": d1.align.rel_tol,
            "scale_from": d1.align.scale_from, "fscore_taus_m": list(d1.taus),
            "d1_threshold_m": d1.threshold, "cd_definition": "(acc + comp) / 2, unsquared Euclidean",
            "placement": run.placement},
        "plugins": [p.name for p in plugins], "profile": run.profile_name, "batch_size": batch,
        "models": [s.name for s in sources], "versions": versions(), "git_revision": git_revision(),
        "devices": [str(d) for d in jax.devices()], "argv": sys.argv[1:],
    }
    store = ResultStore(run_dir, resume=run.resume)
    write_json(run_dir / "protocol.json", card)
    hooks = []
    if run.figures.enabled:
        hooks.append(OverlayMetric(run_dir / "figures", max_scenes=run.figures.max_scenes, scale=run.figures.scale,
                                   placement=run.placement))
    buckets = tuple(run.buckets) if run.buckets else None  # None: sampling's own ladder
    ev = Evaluator(dataset, sources, d1, plugins=plugins + hooks, seed=run.seed, batch_size=batch,
                   chunk_size=run.chunk_size, buckets=buckets, progress=run.progress, config_hash=chash)
    ev.run(store)
    card["resume"] = ev.report
    card["stage_seconds"] = {k: round(v, 3) for k, v in ev.timings.items()}  # this process's wall time per stage
    write_json(run_dir / "protocol.json", card)
    if run.figures.enabled:
        for path in write_scene_figures(run_dir, dataset.scenes(), [s.name for s in sources], scale=run.figures.scale):
            log.info("figure %s", path)
    tables = Tables.read(run_dir)
    md = write_summary(tables, run_dir, [(type(p), settings.groups[p.name]) for p in plugins],
                       skipped=_skipped(settings, tables, plugins))
    if "efficiency" in settings.enabled():
        from .metrics.efficiency import compute_figure

        fig = compute_figure(tables, run_dir / "figures" / "compute.png", settings.groups["efficiency"])
        if fig is not None:
            log.info("figure %s", fig)
    if run.summary_print:
        r = ev.report
        print(f"\njaxeval: {len(tables.objects)} rows -> {run_dir / 'results.parquet'} "
              f"({r['computed']} scene groups computed, {r['reused']} reused, {r['dropped']} dropped (not in this run))")
        print(f"profile {run.profile_name}: {d1.n_points} points, {d1.align.n_starts} ICP starts"
              + (" (a CPU demo, not the paper's protocol: profile=paper)" if run.profile_name == "quick" else "") + "\n")
        print(md)
    return card


def _error_once(message: str) -> None:
    """The error on stderr once, and in app.log (file handlers only: the console shows it once)."""
    print(message, file=sys.stderr)
    record = log.makeRecord(log.name, logging.ERROR, __file__, 0, message, None, None)
    for h in logging.getLogger().handlers + log.handlers:
        if isinstance(h, logging.FileHandler):
            h.handle(record)


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base=None)
def _hydra_main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        evaluate(cfg, run_dir, list(HydraConfig.get().overrides.task))
    except (ConfigError, DatasetError, StoreError) as exc:
        _error_once(f"jaxeval: error: {exc}")
        raise SystemExit(2) from None


SUBCOMMANDS = {"report": "jaxeval.report.cli:main", "reconstruct": "jaxeval.reconstruct:main"}


def main() -> None:
    """Console script entry point: ``jaxeval [overrides]`` (Hydra), or ``jaxeval report|reconstruct ...``."""
    from .logs import quiet_third_party

    quiet_third_party()  # before logging is configured and before mujoco.mjx is imported
    if len(sys.argv) > 1 and sys.argv[1] in SUBCOMMANDS:
        import importlib

        module, _, fn = SUBCOMMANDS[sys.argv[1]].partition(":")
        try:
            entry = getattr(importlib.import_module(module), fn)
        except ImportError as exc:
            print(f"jaxeval: error: {sys.argv[1]} is not available: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        raise SystemExit(entry(sys.argv[2:]) or 0)
    _hydra_main()


if __name__ == "__main__":
    main()
