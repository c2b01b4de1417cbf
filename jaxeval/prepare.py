"""Shared inputs of every plugin, for one chunk of work items (host orchestration).

For each (model, scene, object): load and validate the ground truth (cached per object id) and the
reconstruction, sample both surfaces (padding buckets, fixed launch shapes; ground-truth samples are
shared by every model), and run the D1 procedure (scale, ICP from every start, Chamfer family) whose
similarity places the reconstruction for every other desideratum. The kernel output stays on the
``ObjectResult`` (``d1``); the accuracy plugin turns it into D1 columns.

A failure becomes the row's ``status``/``reason`` (``jaxeval.validate.STATUSES``), never an exception.
"""
from __future__ import annotations

import zlib
from typing import Any, Iterable, Sequence

import numpy as np
import trimesh

from .datasets.base import ReconMissing, ReconUnreadable
from .metrics import accuracy
from .plugin import ObjectResult, WorkItem
from .validate import mesh_columns, mesh_flags, mesh_problem


def item_seed(seed: int, *parts: Any) -> int:
    """A 32-bit seed from the base seed and ids (stable across processes and batchings)."""
    return zlib.crc32("|".join([str(seed), *map(str, parts)]).encode())


def gt_key(it: WorkItem) -> tuple:
    """The ground-truth instance of a work item: its samples are shared by every model."""
    return it.scene.dataset, it.scene.scene_id, it.obj.object_id


class Preparer:
    """Loads, validates, samples and aligns the items of a chunk. Caches live for the run: ground-truth
    meshes per object id, ground-truth samples per instance."""

    def __init__(self, dataset, d1: accuracy.D1Config, *, seed: int = 0, batch_size: int = 1,
                 buckets: Sequence[int] | None = None, config_hash: str = ""):
        self.dataset, self.d1, self.seed = dataset, d1, seed
        self.batch_size, self.config_hash = max(1, int(batch_size)), config_hash
        self.buckets = None if buckets is None else tuple(buckets)  # sampling's padding (None: accuracy.SAMPLE_BUCKETS)
        self._gt_cache: dict[str, trimesh.Trimesh | Exception] = {}
        self._gt_samples: dict[tuple, tuple] = {}

    # ------------------------------------------------------------------ loading

    def gt(self, object_id: str) -> trimesh.Trimesh:
        if object_id not in self._gt_cache:
            try:
                self._gt_cache[object_id] = self.dataset.gt_mesh(object_id)
            except Exception as exc:  # recorded per row
                self._gt_cache[object_id] = exc
        got = self._gt_cache[object_id]
        if isinstance(got, Exception):
            raise got
        return got

    def row(self, item: WorkItem, status: str, reason: str = "", flags: Iterable[str] = ()) -> dict:
        row = dict(item.key)
        row.update(status=status, reason=reason, flags=",".join(flags), config_hash=self.config_hash)
        return row

    def load(self, item: WorkItem) -> tuple[trimesh.Trimesh, trimesh.Trimesh, list[str]] | dict:
        """(gt, rec, flags) of one item, or its finished failure row."""
        try:
            gt = self.gt(item.obj.object_id)
        except Exception as exc:
            return self.row(item, "bad_gt", f"ground truth unavailable: {type(exc).__name__}: {exc}")
        bad = mesh_problem(gt)
        if bad:
            return self.row(item, "bad_gt", f"ground truth: {bad[1]}")
        try:
            rec = item.source.reconstruct(item.scene, item.obj, gt)
        except ReconMissing as exc:
            return self.row(item, "missing_recon", str(exc))
        except ReconUnreadable as exc:
            return self.row(item, getattr(exc, "status", "unreadable"), str(exc))
        except Exception as exc:
            return self.row(item, "recon_error", f"{type(exc).__name__}: {exc}")
        bad = mesh_problem(rec)
        if bad:
            return self.row(item, *bad)
        return gt, rec, mesh_flags(rec, "rec") + mesh_flags(gt, "gt")

    # ------------------------------------------------------------------ sampling

    def sample(self, meshes: list[trimesh.Trimesh], seeds: list[int]) -> list[tuple]:
        """Surface samples of each mesh (``accuracy.sample_meshes``: fixed launch shapes per padding
        bucket). Per mesh (points [n, 3], normals [n, 3], valid, sigmas [3]) numpy."""
        return accuracy.sample_meshes(meshes, seeds, self.d1, self.batch_size, self.buckets)

    def _gt_seed(self, it: WorkItem) -> int:
        return item_seed(self.seed, "gt", *gt_key(it))

    def _rec_seed(self, it: WorkItem) -> int:
        return item_seed(self.seed, "rec", it.source.name, it.scene.dataset, it.scene.scene_id, it.obj.object_id)

    # ------------------------------------------------------------------ the chunk

    def chunk(self, items: list[WorkItem]) -> list[ObjectResult]:
        """ObjectResults of ``items`` in order: rows with keys, status, flags and mesh sizes; samples and
        the D1 kernel output (``d1``) and similarity where the item could be aligned."""
        results = [ObjectResult(it, {}) for it in items]
        loaded = []
        for i, it in enumerate(items):
            got = self.load(it)
            if isinstance(got, dict):
                results[i].row = got
                try:  # scene metrics still need the ground truth of a failed reconstruction
                    results[i].gt = self.gt(it.obj.object_id)
                except Exception:
                    pass
                continue
            gt, rec, flags = got
            results[i].gt, results[i].rec = gt, rec
            results[i].row = self.row(it, "ok", "", flags)
            results[i].row.update(n_gt_vertices=len(gt.vertices), n_gt_faces=len(gt.faces),
                                  n_rec_vertices=len(rec.vertices), n_rec_faces=len(rec.faces))
            results[i].row.update(mesh_columns(gt, "gt"))
            results[i].row.update(mesh_columns(rec, "rec"))
            if it.obj.visib_fract is not None:
                results[i].row["visib_fract"] = float(it.obj.visib_fract)
            pose = rec.metadata.get("pose_cam")
            results[i].model_pose_cam = None if pose is None else np.asarray(pose, np.float64)
            loaded.append(i)
        if not loaded:
            return results
        need: dict[tuple, int] = {}
        for i in loaded:
            k = gt_key(items[i])
            if k not in self._gt_samples and k not in need:
                need[k] = i
        for k, smp in zip(need, self.sample([results[i].gt for i in need.values()],
                                            [self._gt_seed(items[i]) for i in need.values()])):
            self._gt_samples[k] = smp
        rec_samples = self.sample([results[i].rec for i in loaded], [self._rec_seed(items[i]) for i in loaded])
        for i, smp in zip(loaded, rec_samples):
            results[i].rec_samples = smp
            results[i].gt_samples = self._gt_samples[gt_key(items[i])]
        stack = lambda smp: [np.stack([s[f] for s in smp]) for f in range(4)]  # noqa: E731
        out = accuracy.score_batches(stack([results[i].rec_samples for i in loaded]),
                                     stack([results[i].gt_samples for i in loaded]), self.d1, self.batch_size)
        for j, i in enumerate(loaded):
            o = results[i]
            if not bool(out["sample_ok"][j]):
                o.row.update(status="zero_area", reason="surface sampling found no area")
                continue
            o.d1 = {k: np.asarray(v[j]) for k, v in out.items()}
            R = np.asarray(o.d1["align_R"], np.float64).reshape(3, 3)
            s, t = float(o.d1["align_scale"]), np.asarray(o.d1["align_t"], np.float64)
            if np.isfinite(R).all() and np.isfinite(t).all() and np.isfinite(s):
                o.similarity = np.eye(4)
                o.similarity[:3, :3] = s * R
                o.similarity[:3, 3] = t
        return results
