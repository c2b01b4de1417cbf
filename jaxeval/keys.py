"""Content keys of the unit of work (one model on one scene): what determines its rows.

A group's key hashes the semantic config, the package version, the scene record (poses, camera,
images, object list), each ground truth's mesh content and each reconstruction's source content
(file bytes for folders, the probe's parameters for probes). Resume reuses a group's rows only when
its key is unchanged, so editing ``scenes.json`` or replacing a reconstruction file recomputes exactly
the groups it touches. Host side.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

_FILE_CACHE: dict[tuple, str] = {}


def _h(*parts: Any) -> str:
    h = hashlib.sha1()
    for p in parts:
        if isinstance(p, (bytes, bytearray, memoryview)):
            h.update(bytes(p))
        else:
            h.update(str(p).encode())
        h.update(b"\x00")
    return h.hexdigest()


def file_digest(path: str | Path) -> str:
    """sha1 of a file's bytes, cached by (path, size, mtime); ``missing`` if absent."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return "missing"
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_CACHE:
        h = hashlib.sha1()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _FILE_CACHE[key] = h.hexdigest()
    return _FILE_CACHE[key]


def array_digest(a: Any) -> str:
    if a is None:
        return "none"
    a = np.ascontiguousarray(np.asarray(a))
    return _h(a.dtype.str, a.shape, a.tobytes())


def arrays_digest(vertices, faces) -> str:
    """Geometry content: vertices (float64) and faces (int64), whatever dtypes they came in."""
    return _h(array_digest(np.asarray(vertices, np.float64)), array_digest(np.asarray(faces, np.int64)))


def mesh_digest(mesh) -> str:
    """Geometry content of a loaded mesh (vertices and faces)."""
    return arrays_digest(mesh.vertices, mesh.faces)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return array_digest(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x if isinstance(x, (str, int, float, bool, type(None))) else str(x)


def scene_digest(scene) -> str:
    """The scene record: ids, poses, visibility, camera, images, up, meta."""
    objs = [(o.object_id, array_digest(o.pose_cam), o.visib_fract, _jsonable(o.meta)) for o in scene.objects]
    return _h(scene.dataset, scene.scene_id, json.dumps(objs, default=str), array_digest(scene.K), scene.image_size,
              array_digest(scene.depth), array_digest(scene.labels), array_digest(scene.up_cam),
              array_digest(scene.world_from_cam), json.dumps(_jsonable(scene.meta), sort_keys=True, default=str))


def recon_digest(source, scene, obj) -> str:
    """What determines a source's reconstruction of one object: its own ``content_key`` if it has one,
    the file's bytes for sources with a ``path`` (folders), else its parameters (probes are
    deterministic functions of the ground truth, the scene and their seed)."""
    fn = getattr(source, "content_key", None)
    if fn is not None:
        return str(fn(scene, obj))
    path_fn = getattr(source, "path", None)
    if path_fn is not None:
        try:
            p = path_fn(scene, obj)
        except Exception as exc:  # a bad path is the reconstruction's failure, keyed by its message
            return _h("path-error", type(exc).__name__, exc)
        return _h(getattr(source, "units", ""), p, file_digest(p) if p is not None else "missing")
    if dataclasses.is_dataclass(source):
        return _h(type(source).__name__, json.dumps(_jsonable(dataclasses.asdict(source)), sort_keys=True, default=str))
    return _h(type(source).__module__, type(source).__qualname__, getattr(source, "name", ""))


def code_version() -> str:
    try:
        return metadata.version("jaxeval")
    except metadata.PackageNotFoundError:
        return os.environ.get("JAXEVAL_VERSION", "dev")


def group_key(config_hash: str, source, scene, gt_digests: list[str]) -> str:
    """The key of one (model, scene) group."""
    recs = [recon_digest(source, scene, o) for o in scene.objects]
    return _h(config_hash, code_version(), source.name, scene_digest(scene), *gt_digests, *recs)[:20]
