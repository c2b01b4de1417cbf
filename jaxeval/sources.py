"""Reconstruction sources from the ``model`` config group: probe models or folders of meshes."""
from __future__ import annotations

from pathlib import Path

from .datasets.base import ReconSource
from .errors import DatasetError
from .datasets.folder import FolderRecon, list_models
from .datasets.probes import make_probe


def build_sources(model_cfg: dict, dataset_cfg: dict) -> list[ReconSource]:
    """``kind: probes`` -> one probe per name; ``kind: folder`` -> one FolderRecon per model folder
    (every subfolder of recon_root when ``models`` is null; recon_root defaults to the folder
    dataset's ROOT/recon)."""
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
    raise DatasetError(f"unknown model kind {kind!r} (probes | folder)")
