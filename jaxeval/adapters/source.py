"""A ``ReconSource`` that runs an adapter inside the evaluation, timing every call.

The runner asks for reconstructions one object at a time (``reconstruct(scene, obj, gt)``); an
adapter sees a whole view. ``AdapterSource`` calls the adapter once per scene (or once per object
with ``per_object=True``, for object-level models that take one masked object at a time) when the
scene's first object is asked for, keeps that scene's validated output, and hands out its meshes
(``mesh.metadata["pose_cam"]`` carries the model's own pose when it gave one). The ground-truth
mesh the runner passes is never shown to the adapter.

A call that raises, or returns something ``validate_output`` rejects, becomes a failed timing row
with its reason and ``recon_error`` rows for the scene's objects; the run goes on. ``timing_rows``
holds one row per call (``jaxeval.adapters.timing``), warm-ups included and flagged.
"""
from __future__ import annotations

from typing import Any, Callable

import trimesh

from ..datasets.base import ObjectRecord, ReconMissing, Scene
from .protocol import AdapterOutputError, Reconstruction, View, validate_output, view_from_scene
from .timing import Timer, scene_times, timing_frame


class AdapterCallFailed(RuntimeError):
    """The adapter's call for this scene (or object) failed; the message holds its reason."""


class AdapterSource:
    """``ReconSource`` over an adapter callable (``View -> meshes``); see the module docstring.

    name: the model name in the results; units: the units of the adapter's meshes; warmup: calls
    before the first timed one (excluded from D5); interval: memory sampling period (s)."""

    def __init__(self, adapter: Callable[[View], Any], name: str, *, per_object: bool | None = None,
                 warmup: int = 1, interval: float = 0.005, units: str = "m", load_rgb: bool = True) -> None:
        from ..datasets.base import UNIT_SCALE, DatasetError

        if units not in UNIT_SCALE:
            raise DatasetError(f"unknown units {units!r}; expected one of {sorted(UNIT_SCALE)}")
        self.adapter, self.name, self.units = adapter, name, units
        self.per_object = bool(getattr(adapter, "per_object", False) if per_object is None else per_object)
        self.load_rgb = load_rgb
        self.timer = Timer(name, warmup=warmup, interval=interval)
        self._key: tuple | None = None
        self._result: dict[str | None, Reconstruction | Exception] = {}
        self._rows: dict[tuple, list[dict]] = {}  # (dataset, scene_id) -> rows of its latest calls

    def content_key(self, scene: Scene, obj: ObjectRecord) -> str:
        """What determines this source's output (the resume key, ``jaxeval.keys``): the adapter's
        class or function and, for dataclass adapters (the baseline), its parameters; units and mode."""
        import dataclasses
        import functools
        import json

        fn = self.adapter.func if isinstance(self.adapter, functools.partial) else self.adapter
        kind = fn if callable(fn) and hasattr(fn, "__qualname__") else type(fn)
        params = dataclasses.asdict(fn) if dataclasses.is_dataclass(fn) and not isinstance(fn, type) else {}
        if isinstance(self.adapter, functools.partial):
            params = {**params, **self.adapter.keywords}
        return json.dumps({"adapter": f"{kind.__module__}.{kind.__qualname__}", "params": params,
                           "units": self.units, "per_object": self.per_object}, sort_keys=True, default=str)

    # ------------------------------------------------------------------ calls
    def run_view(self, view: View) -> tuple[Reconstruction | None, list[dict]]:
        """Run the adapter on one view (per object or whole), timed. Returns (merged reconstruction
        or None when every call failed, the timing rows of this view incl. warm-ups)."""
        start = len(self.timer.rows)
        merged = Reconstruction({}, {})
        failures = []
        views = [(oid, view.only(i)) for i, oid in enumerate(view.object_ids)] if self.per_object else [(None, view)]
        for oid, v in views:
            out, err, row = self.timer.call(self.adapter, v, object_id=oid)
            if err is None:
                try:
                    rec = validate_output(out, v)
                except AdapterOutputError as exc:
                    err = exc
                    row.update(status="failed", reason=f"invalid output: {exc}")
            if err is not None:
                failures.append(row["reason"])
                continue
            merged.meshes.update(rec.meshes)
            merged.poses.update(rec.poses)
            merged.dropped_components += rec.dropped_components
        rows = self.timer.rows[start:]
        if failures and not self.per_object:
            return None, rows
        return merged, rows

    def _ensure(self, scene: Scene) -> None:
        key = (scene.dataset, scene.scene_id, id(scene))
        if self._key == key:
            return
        self._key, self._result = key, {}
        try:
            view = view_from_scene(scene, load_rgb=self.load_rgb)
        except Exception as exc:  # no camera: every object of the scene fails with this reason
            self._result = {None: exc}
            return
        rec, rows = self.run_view(view)
        self._rows[(scene.dataset, scene.scene_id)] = rows
        if rec is None:
            timed = [r for r in rows if not r["warmup"]]
            self._result = {None: AdapterCallFailed(timed[-1]["reason"] if timed else "adapter call failed")}
        else:
            self._result = {None: rec}
            for r in rows:  # per-object failures keep their own reasons
                if not r["warmup"] and r["status"] != "ok" and r["object_id"] is not None:
                    self._result[r["object_id"]] = AdapterCallFailed(r["reason"])

    def reconstruct(self, scene: Scene, obj: ObjectRecord, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        """The adapter's mesh of ``obj`` (own frame; ``metadata["pose_cam"]`` when posed)."""
        self._ensure(scene)
        failed = self._result.get(obj.object_id) or self._result.get(None)
        if isinstance(failed, Exception):
            raise failed
        mesh = failed.mesh(obj.object_id)
        if mesh is None:
            raise ReconMissing(f"model {self.name!r} returned no mesh for {obj.object_id!r} in scene {scene.scene_id!r}")
        if self.units != "m":
            from ..datasets.base import UNIT_SCALE

            pose = mesh.metadata.get("pose_cam")
            mesh = trimesh.Trimesh(mesh.vertices * UNIT_SCALE[self.units], mesh.faces, process=False)
            if pose is not None:
                mesh.metadata["pose_cam"] = pose
        return mesh

    # ------------------------------------------------------------------ timings
    def timing_rows(self, scene: Scene | None = None) -> list[dict]:
        """Rows of every call so far, or of ``scene``'s latest calls only."""
        if scene is None:
            return [r for rows in self._rows.values() for r in rows]
        return list(self._rows.get((scene.dataset, scene.scene_id), []))

    def scene_timing(self, scene: Scene) -> dict | None:
        """``scene_times`` of ``scene`` (scene_s, n_objects, object_s, status, peaks...), or None
        when the adapter never ran on it (e.g. no camera)."""
        rows = self.timing_rows(scene)
        if not rows:
            return None
        got = scene_times(timing_frame(rows))
        return got.iloc[0].to_dict() if len(got) else None


def sources_from_config(model_cfg: dict) -> list[AdapterSource]:
    """``kind: baseline`` (the built-in ``DepthExtrusion``, its fields under ``params``) or
    ``kind: adapter`` (``target: pkg.module:Callable``, constructor/keyword ``kwargs``) -> one
    ``AdapterSource`` named ``name`` (default: "baseline" / the callable's name)."""
    from ..datasets.base import DatasetError
    from .baseline import DepthExtrusion
    from .protocol import AdapterLoadError, load_adapter

    kind = model_cfg.get("kind")
    common = dict(per_object=model_cfg.get("per_object"), warmup=int(model_cfg.get("warmup", 1)),
                  interval=float(model_cfg.get("sample_interval_s", 0.005)), units=model_cfg.get("units", "m"))
    if kind == "baseline":
        try:
            adapter = DepthExtrusion(**(model_cfg.get("params") or {}))
        except TypeError as exc:
            raise DatasetError(f"bad baseline params: {exc}") from exc
        return [AdapterSource(adapter, str(model_cfg.get("name") or "baseline"), **common)]
    if kind == "adapter":
        target = model_cfg.get("target")
        try:
            adapter = load_adapter(target, model_cfg.get("kwargs") or {})
        except AdapterLoadError as exc:
            raise DatasetError(str(exc)) from exc
        name = model_cfg.get("name") or str(target).replace(":", ".").rsplit(".", 1)[-1]
        return [AdapterSource(adapter, str(name), **common)]
    raise DatasetError(f"not an adapter model kind: {kind!r} (adapter | baseline)")
