"""Per-scene pictures: rendered depth, instance masks and every model's reconstructions overlaid.

``OverlayMetric`` runs with the scene metrics: it renders each (model, scene)'s reconstructions at
their placed poses (the same placement D2 and D3 use) and keeps the small label image under
``figures/parts/``; ``write_scene_figures`` composes one PNG per scene from those parts after the
run, so resumed runs draw the same pictures.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

log = logging.getLogger("jaxeval")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name))


class OverlayMetric:
    """Not a metric: renders reconstructions for the pictures (no columns, no tables)."""

    name = "figures"
    tables: dict = {}

    def __init__(self, out_dir: str | Path, max_scenes: int = 4, scale: float = 0.5, placement: str = "aligned"):
        self.dir = Path(out_dir) / "parts"
        self.max_scenes, self.scale, self.placement = int(max_scenes), float(scale), placement
        self._scenes: list[tuple] = []

    def _wanted(self, scene) -> bool:
        key = (scene.dataset, scene.scene_id)
        if key in self._scenes:
            return True
        if len(self._scenes) >= self.max_scenes:
            return False
        self._scenes.append(key)
        return True

    def evaluate(self, scenes) -> dict:
        from ..geometry.render import render_scenes, scale_intrinsics

        todo = [sr for sr in scenes if sr.scene.scene_id is not None and sr.scene.K is not None and self._wanted(sr.scene)]
        if not todo:
            return {}
        self.dir.mkdir(parents=True, exist_ok=True)
        # every (model, scene) of the chunk in one render_scenes call per image size: one window choice
        # and one padding bucket, so one compile instead of one per group (the labels depend on
        # neither: render_scenes splits triangles to the window, and padded faces are masked)
        batches: dict[tuple[int, int], list] = {}
        for sr in todo:
            sc = sr.scene
            w, h = (int(round(x * self.scale)) for x in sc.image_size)
            meshes, poses, mask = [], [], []
            for o in sr.objects:
                pose = o.rec_pose_cam(self.placement) if o.rec is not None else None
                meshes.append(o.rec if pose is not None else o.gt)
                poses.append(pose if pose is not None else np.eye(4))
                mask.append(pose is not None and meshes[-1] is not None)
            keep = [i for i, m in enumerate(meshes) if m is not None]
            if not keep:
                continue
            batches.setdefault((w, h), []).append((sr, keep, [meshes[i] for i in keep], [poses[i] for i in keep],
                                                   [mask[i] for i in keep]))
        for (w, h), batch in batches.items():
            _, labels, _ = render_scenes([b[2] for b in batch], [b[3] for b in batch],
                                         np.stack([scale_intrinsics(b[0].scene.K, self.scale) for b in batch]), (w, h),
                                         object_mask=[b[4] for b in batch])
            for (sr, keep, *_), lab in zip(batch, labels):
                sc = sr.scene
                remap = np.zeros(len(keep) + 1, np.int32)
                remap[1:] = np.asarray(keep) + 1
                np.savez_compressed(self.dir / f"{_safe(sc.dataset)}__{_safe(sc.scene_id)}__{_safe(sr.source.name)}.npz",
                                    labels=remap[lab].astype(np.uint16))
        return {}


def write_scene_figures(run_dir: str | Path, scenes, models: list[str], scale: float = 0.5) -> list[Path]:
    """One PNG per scene with parts: depth, ground-truth instance masks, then one panel per model with
    its reconstructions' silhouettes (filled, coloured by object) over the ground-truth outlines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    run_dir = Path(run_dir)
    parts = run_dir / "figures" / "parts"
    out = []
    colours = plt.get_cmap("tab10")(np.arange(10))
    cmap = ListedColormap(np.vstack([[1, 1, 1, 1], colours]))
    for sc in scenes:
        files = {m: parts / f"{_safe(sc.dataset)}__{_safe(sc.scene_id)}__{_safe(m)}.npz" for m in models}
        files = {m: f for m, f in files.items() if f.exists()}
        if not files or sc.depth is None:
            continue
        step = max(1, int(round(1 / scale)))
        gt = sc.labels[::step, ::step]
        n = 2 + len(files)
        cols = min(n, 4)
        rows = -(-n // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
        for ax in axes.ravel():
            ax.axis("off")
        # crop every panel to the objects (with a margin) and colour depth over the objects' range
        ys, xs = np.nonzero(sc.labels > 0)
        if len(ys):
            pad = 30
            y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad, sc.labels.shape[0])
            x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad, sc.labels.shape[1])
        else:
            y0, y1, x0, x1 = 0, sc.labels.shape[0], 0, sc.labels.shape[1]
        crop = (slice(y0, y1), slice(x0, x1))
        crop_s = (slice(y0 // step, -(-y1 // step)), slice(x0 // step, -(-x1 // step)))
        d = np.where(sc.depth > 0, sc.depth, np.nan)[crop]
        obj_d = sc.depth[sc.labels > 0]
        lo, hi = (np.quantile(obj_d, [0.01, 0.99]) if obj_d.size else (None, None))
        im = axes[0, 0].imshow(d, cmap="viridis", vmin=lo, vmax=None if hi is None else hi + 0.1)
        axes[0, 0].set_title(f"{sc.scene_id}: depth (m)")
        fig.colorbar(im, ax=axes[0, 0], fraction=0.035)
        axes[0, 1].imshow(np.where(sc.labels > 0, (sc.labels - 1) % 10 + 1, 0)[crop], cmap=cmap, vmin=0, vmax=10,
                          interpolation="nearest")
        names = ", ".join(f"{i + 1}:{o.object_id}" for i, o in enumerate(sc.objects))
        axes[0, 1].set_title("instance masks", fontsize=9)
        axes[0, 1].set_xlabel(names, fontsize=6)
        axes[0, 1].axis("on")
        axes[0, 1].set_xticks([])
        axes[0, 1].set_yticks([])
        for k, (model, f) in enumerate(files.items(), start=2):
            ax = axes[k // cols, k % cols]
            lab = np.load(f)["labels"].astype(np.int32)
            hh, ww = min(lab.shape[0], gt.shape[0]), min(lab.shape[1], gt.shape[1])
            lab = lab[:hh, :ww][crop_s]
            ax.imshow(np.where(lab > 0, (lab - 1) % 10 + 1, 0), cmap=cmap, vmin=0, vmax=10, interpolation="nearest")
            edge = np.zeros_like(gt, bool)
            edge[1:] |= gt[1:] != gt[:-1]
            edge[:, 1:] |= gt[:, 1:] != gt[:, :-1]
            ax.contour(edge[:hh, :ww][crop_s].astype(float), levels=[0.5], colors="k", linewidths=0.5)
            ax.set_title(f"{model}: placed reconstructions", fontsize=9)
        fig.tight_layout()
        path = run_dir / "figures" / f"{_safe(sc.dataset)}_{_safe(sc.scene_id)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out
