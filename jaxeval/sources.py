"""Reconstruction sources from the ``model`` config group: probe models, folders of meshes, or a
model run inline through an adapter (``kind: adapter`` / ``kind: baseline``, jaxeval.adapters)."""
from __future__ import annotations

from pathlib import Path

from .datasets.base import ReconSource
from .errors import DatasetError
from .datasets.folder import FolderRecon, list_models
from .datasets.probes import make_probe


def build_sources(model_cfg: dict, dataset_cfg: dict) -> list[ReconSource]:
    """``kind: probes`` -> one probe per name; ``kind: folder`` -> one FolderRecon per model folder
    (every subfolder of recon_root when ``models`` is null; recon_root defaults to the folder
    dataset's ROOT/recon); ``kind: adapter`` / ``kind: baseline`` -> one AdapterSource. ``also``: a
    list of further model configs whose sources are appended (e.g. ``also: [{kind: baseline}]``)."""
    if model_cfg.get("also"):
        rest = {k: v for k, v in model_cfg.items() if k != "also"}
        return build_sources(rest, dataset_cfg) + [s for e in model_cfg["also"] for s in build_sources(dict(e), dataset_cfg)]
    kind = model_cfg.get("kind")
    if kind == "probes":
        params = model_cfg.get("params") or {}
        try:
            return [make_probe(n, seed=int(model_cfg.get("seed", 0)), **(params.get(n) or {}))
                    for n in model_cfg["names"]]
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"bad probe model config: {exc}") from exc
    if kind == "folder":
        recon_root = model_cfg.get("recon_root")
        if recon_root is None:
            if dataset_cfg.get("root") is None:
                raise DatasetError("model=folder needs model.recon_root or a dataset with a root")
            recon_root = Path(dataset_cfg["root"]) / "recon"
        models = model_cfg.get("models") or list_models(recon_root=recon_root)
        if not models:
            raise DatasetError(f"no model folders under {recon_root}")
        return [FolderRecon(None, m, units=model_cfg.get("units", "m"), recon_root=recon_root) for m in models]
    if kind in ("adapter", "baseline"):  # a model run inline through the adapter harness (timed, D5)
        from .adapters.source import sources_from_config

        return sources_from_config(model_cfg)
    raise DatasetError(f"unknown model kind {kind!r} (probes | folder | adapter | baseline)")
