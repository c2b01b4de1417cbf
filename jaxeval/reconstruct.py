"""``jaxeval reconstruct``: run a reconstruction model over a dataset's frames, write what evaluation reads.

    jaxeval reconstruct --out DIR [--name NAME] [--overwrite] [hydra overrides...]
    jaxeval reconstruct --out /data/recons model=baseline dataset=ycbv dataset.root=/data/ycbv/data
    jaxeval reconstruct --out /data/recons model=adapter model.target=my_pkg.triposr:Reconstructor

The overrides select the ``dataset`` and ``model`` groups exactly as in an evaluation (``model``
must be ``adapter`` or ``baseline``). Output, the layout ``model=folder model.recon_root=DIR/recon``
evaluates::

    DIR/recon/<model>/<scene_id>/<object_id>.ply   one mesh per reconstructed object, own frame, metres
    DIR/recon/<model>/<scene_id>/poses.json        {object_id: 4x4 object-to-camera} where the model gave poses
    DIR/recon/<model>/<scene_id>/.done             written last: the scene is finished
    DIR/recon/<model>/timing.parquet               one row per adapter call (jaxeval.adapters.timing schema)

Resumable: scenes with ``.done`` are skipped (their timing rows are kept); a scene whose call failed
gets a failed timing row with the reason, no ``.done``, and is tried again by the next run (its old
rows replaced). A crashing call never stops the run. Exit code 0 when every scene was reconstructed,
1 when some failed, 2 on a configuration error.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .adapters.protocol import view_from_scene
from .adapters.timing import read_timing_log, timing_frame, write_timing_log

log = logging.getLogger("jaxeval")
CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def _compose(overrides: list[str]) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=False)


def _dataset(cfg_ds: dict):
    from hydra.utils import instantiate

    from .datasets.base import DatasetError

    try:
        return instantiate(cfg_ds, _convert_="all")
    except Exception as exc:  # Hydra wraps constructor errors
        raise DatasetError(f"cannot open dataset {cfg_ds.get('name')!r}: {exc.__cause__ or exc}") from exc


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def reconstruct_dataset(dataset, source, out_dir: str | Path, overwrite: bool = False,
                        progress: bool = False) -> dict:
    """Run ``source`` (an ``AdapterSource``) over every scene of ``dataset`` into
    ``out_dir/recon/<model>/`` (layout in the module docstring). Returns counts
    ``{"done", "skipped", "failed", "objects", "model_dir", "timing"}``."""
    model_dir = Path(out_dir) / "recon" / source.name
    model_dir.mkdir(parents=True, exist_ok=True)
    timing_path = model_dir / "timing.parquet"
    old = read_timing_log(timing_path) if timing_path.is_file() and not overwrite else None
    kept: list[dict] = [] if old is None else old.to_dict("records")
    new_rows: list[dict] = []
    counts = {"done": 0, "skipped": 0, "failed": 0, "objects": 0}
    for scene in dataset.scenes():
        sid = scene.scene_id if scene.scene_id is not None else "_objects"
        scene_dir = model_dir / sid
        if (scene_dir / ".done").is_file() and not overwrite:
            counts["skipped"] += 1
            continue
        kept = [r for r in kept if not (r["scene_id"] == str(scene.scene_id) and r.get("dataset", "") in ("", scene.dataset))]
        t0 = time.perf_counter()
        try:
            view = view_from_scene(scene, load_rgb=source.load_rgb)
        except Exception as exc:  # noqa: BLE001 - no camera: a failed row, the run goes on
            new_rows.append({"model": source.name, "dataset": scene.dataset, "scene_id": scene.scene_id,
                             "warmup": False, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                             "wall_s": 0.0, "n_objects": len(scene.objects)})
            counts["failed"] += 1
            continue
        rec, rows = source.run_view(view)
        new_rows.extend(rows)
        failed = [r for r in rows if not r["warmup"] and r["status"] != "ok"]
        if rec is not None:
            scene_dir.mkdir(parents=True, exist_ok=True)
            poses = {}
            for oid in view.object_ids:
                mesh = rec.mesh(oid)
                if mesh is None:
                    continue
                tmp = scene_dir / f".{oid}.ply.tmp"
                mesh.export(tmp, file_type="ply")
                os.replace(tmp, scene_dir / f"{oid}.ply")
                counts["objects"] += 1
                if "pose_cam" in mesh.metadata:
                    poses[oid] = np.asarray(mesh.metadata["pose_cam"]).tolist()
            if poses:
                _atomic_text(scene_dir / "poses.json", json.dumps(poses, indent=1))
        if failed:
            counts["failed"] += 1
            log.warning("scene %s: %s", scene.scene_id, failed[0]["reason"])
        else:
            (scene_dir / ".done").write_text(f"{time.time():.3f}\n")
            counts["done"] += 1
        write_timing_log(timing_frame(kept + new_rows), timing_path)  # after every scene: a crash keeps them
        if progress:
            print(f"{scene.scene_id}: {'failed' if failed else 'ok'} in {time.perf_counter() - t0:.2f} s", flush=True)
    if kept or new_rows:
        write_timing_log(timing_frame(kept + new_rows), timing_path)
    return {**counts, "model_dir": str(model_dir), "timing": str(timing_path)}


def main(argv: list[str] | None = None) -> int:
    """CLI entry (``jaxeval reconstruct ...``); returns the exit code."""
    ap = argparse.ArgumentParser(prog="jaxeval reconstruct", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output root: meshes go to OUT/recon/<model>/<scene_id>/")
    ap.add_argument("--name", default=None, help="model name (default: model.name or the callable's name)")
    ap.add_argument("--overwrite", action="store_true", help="redo finished scenes and start a new timing log")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides: dataset=..., model=adapter model.target=...")
    args = ap.parse_args(argv)
    from .adapters.source import sources_from_config
    from .datasets.base import DatasetError
    from .errors import ConfigError

    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    try:
        cfg = _compose(args.overrides)
        model_cfg = dict(cfg["model"])
        if model_cfg.get("kind") not in ("adapter", "baseline"):
            raise ConfigError(f"jaxeval reconstruct runs an adapter: pass model=adapter model.target=pkg.module:Callable "
                              f"or model=baseline (got model kind {model_cfg.get('kind')!r})")
        if args.name:
            model_cfg["name"] = args.name
        (source,) = sources_from_config(model_cfg)
        dataset = _dataset(cfg["dataset"])
    except (ConfigError, DatasetError, ImportError) as exc:
        print(f"jaxeval reconstruct: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # Hydra's own override errors
        if type(exc).__module__.startswith(("hydra", "omegaconf")):
            print(f"jaxeval reconstruct: error: {exc}", file=sys.stderr)
            return 2
        raise
    got = reconstruct_dataset(dataset, source, args.out, overwrite=args.overwrite, progress=not args.quiet)
    df = read_timing_log(got["timing"]) if Path(got["timing"]).is_file() else pd.DataFrame()
    if len(df):
        from .adapters.timing import scene_times

        st = scene_times(df)
        print(f"{source.name}: {got['done']} scenes done, {got['skipped']} skipped, {got['failed']} failed, "
              f"{got['objects']} meshes -> {got['model_dir']}; s/scene mean {st['scene_s'].mean():.3f} "
              f"(max {st['scene_s'].max():.3f}); timing log {got['timing']}")
    return 1 if got["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
