"""D2's host work (PROTOCOL.md 4): trimesh, python-fcl and manifold3d over the placed meshes of a scene.
No JAX here: the kernels' launches are packed in ``collision_kernels``, the verdict logic is the
plugin's (``jaxeval.metrics.collision``).

- ``place``: a mesh carried into the scene frame by the D1 similarity and the object's pose;
- ``MeshGeometry``: everything D2 needs of one mesh in its own frame, built once (FCL BVH, closedness,
  one vertex per connected component, surface samples, padded faces, the manifold3d solid);
- ``PlacedMesh``: a geometry at its rigid scene pose (vertices, samples, box; float32 padding centred
  on the scene centre for the kernels);
- ``D2Cache``: per-mesh geometries and per-scene ground-truth selections, LRU;
- ``fcl_pairs``: FCL collide / distance of placed pairs, in this process or in the ``fcl_pool``
  workers; ``box_gap``: the bounding-box prefilter; ``intersection_volumes``: manifold3d volumes over
  a thread pool.
"""
from __future__ import annotations

import collections
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import numpy as np
import trimesh

from ..types import bucket_size, vertex_bucket
from . import fcl_pool as FP

# ----------------------------------------------------------------------------- placement


def place(mesh: trimesh.Trimesh, pose: np.ndarray, scale: float = 1.0, rotation: np.ndarray | None = None,
          translation: np.ndarray | None = None) -> trimesh.Trimesh:
    """A copy of ``mesh`` carried by ``pose [4, 4] @ [s R | t]``: the D1 similarity (``x_gt = s R x + t``)
    followed by the ground truth's object-to-scene pose. Faces unchanged."""
    v = np.asarray(mesh.vertices, np.float64)
    if rotation is not None:
        v = v @ np.asarray(rotation, np.float64).reshape(3, 3).T
    v = v * float(scale)
    if translation is not None:
        v = v + np.asarray(translation, np.float64).reshape(3)
    pose = np.asarray(pose, np.float64)
    v = v @ pose[:3, :3].T + pose[:3, 3]
    return trimesh.Trimesh(vertices=v, faces=np.asarray(mesh.faces), process=False)


# ----------------------------------------------------------------------------- per-mesh geometry


def fcl_object(vertices: np.ndarray, faces: np.ndarray):
    """An FCL collision object of a triangle mesh (identity transform)."""
    import fcl

    return fcl.CollisionObject(FP.bvh_model(vertices, faces), fcl.Transform())


class MeshGeometry:
    """Everything D2 needs of one mesh in its own frame, built once: FCL BVH, closedness, one vertex
    per connected component, surface samples, padding sizes (``cfg``: the collision group,
    ``D2Config``). With ``cfg.processes > 1`` the BVH is built in the FCL worker that needs it
    (``fcl_pool``), not here."""

    def __init__(self, mesh: trimesh.Trimesh, seed: int, cfg):
        self.vertices = np.asarray(mesh.vertices, np.float64)
        self.faces = np.asarray(mesh.faces, np.int64)
        self.bvh = FP.bvh_model(self.vertices, self.faces) if cfg.processes <= 1 else None
        self.key = FP.mesh_key(self.vertices, self.faces) if cfg.processes > 1 else None  # pool routing only
        tm = trimesh.Trimesh(self.vertices, self.faces, process=False)
        closed = bool(tm.is_watertight and tm.is_winding_consistent)
        self.merged = tm
        if not closed:  # split seams (duplicate vertices) are no hole: test the merged copy
            merged = tm.copy()
            merged.merge_vertices()
            closed = bool(merged.is_watertight and merged.is_winding_consistent)
            self.merged = merged
        self.closed = closed
        labels = trimesh.graph.connected_component_labels(self.merged.face_adjacency,
                                                          node_count=len(self.merged.faces))
        counts = np.bincount(labels)
        self.n_components = len(counts)
        order = np.argsort(-counts, kind="stable")[: cfg.max_components]
        first = np.full(len(counts), -1)
        first[labels[::-1]] = np.arange(len(labels))[::-1]  # first face of each component
        self.reps = self.merged.vertices[self.merged.faces[first[order], 0]] if len(order) else np.zeros((0, 3))
        self.components_capped = self.n_components > cfg.max_components
        if cfg.n_samples > 0:
            self.samples = np.asarray(trimesh.sample.sample_surface(tm, cfg.n_samples, seed=seed)[0], np.float64)
        else:
            self.samples = np.zeros((0, 3))
        self.v_size = vertex_bucket(len(self.vertices))
        self.f_size = bucket_size(len(self.faces))
        self.faces32 = np.zeros((self.f_size, 3), np.int32)
        self.faces32[: len(self.faces)] = self.faces
        self.face_mask = np.zeros(self.f_size, bool)
        self.face_mask[: len(self.faces)] = True
        self._manifold = None

    def manifold(self):
        """manifold3d.Manifold of the (merged) mesh, or False when manifold3d rejects it."""
        if self._manifold is None:
            import manifold3d

            mesh = manifold3d.Mesh64(vert_properties=np.ascontiguousarray(self.merged.vertices, np.float64),
                                     tri_verts=np.ascontiguousarray(self.merged.faces, np.uint64)) \
                if hasattr(manifold3d, "Mesh64") else \
                manifold3d.Mesh(vert_properties=np.ascontiguousarray(self.merged.vertices, np.float32),
                                tri_verts=np.ascontiguousarray(self.merged.faces, np.uint32))
            man = manifold3d.Manifold(mesh)
            self._manifold = man if man.status() == manifold3d.Error.NoError else False
        return self._manifold


class PlacedMesh:
    """A ``MeshGeometry`` placed in the scene frame by a rigid pose [4, 4] (None = identity); ``centre``
    [3]: the scene centre subtracted before the float32 kernels."""

    def __init__(self, geom: MeshGeometry, pose: np.ndarray | None, centre: np.ndarray):
        self.geom = geom
        T = np.eye(4) if pose is None else np.asarray(pose, np.float64)
        R, t = T[:3, :3], T[:3, 3]
        self.R, self.t, self.pose = R, t, T
        self.vertices = geom.vertices @ R.T + t
        self.lo, self.hi = self.vertices.min(0), self.vertices.max(0)
        self.samples = geom.samples @ R.T + t
        self.reps = geom.reps @ R.T + t
        self.closed, self.components_capped = geom.closed, geom.components_capped
        self.v_size, self.f_size = geom.v_size, geom.f_size
        self.centre = centre
        self._padded = None

    def padded(self):
        """float32 vertices [V, 3] (centred), faces [F, 3] int32, face mask [F]."""
        if self._padded is None:
            v = np.zeros((self.v_size, 3), np.float32)
            v[: len(self.vertices)] = self.vertices - self.centre
            self._padded = (v, self.geom.faces32, self.geom.face_mask)
        return self._padded

    def query_points(self, other: PlacedMesh, margin: float) -> np.ndarray:
        """Component vertices, then the surface samples inside ``other``'s box grown by ``margin``."""
        s = self.samples
        keep = np.all((s >= other.lo - margin) & (s <= other.hi + margin), axis=1)
        return np.concatenate([self.reps, s[keep]], 0)

    def manifold(self):
        """The manifold placed and centred, or False."""
        man = self.geom.manifold()
        if man is False:
            return False
        m = np.concatenate([self.R, (self.t - self.centre)[:, None]], 1)
        return man.transform(m)


class D2Cache:
    """Per-mesh geometries (BVHs, samples; keyed by mesh identity) and per-scene ground-truth pair
    selections and control verdicts (keyed by the GT key), each kept LRU. Hold one per run and pass
    it to every call; pass ground truth in the object frame with ``gt_poses`` so that each object's
    BVH is built once for all scenes."""

    def __init__(self, max_scenes: int = 256, max_geoms: int = 128):
        self.max_scenes, self.max_geoms = max_scenes, max_geoms
        self._scenes: collections.OrderedDict[tuple, dict] = collections.OrderedDict()
        self._geoms: collections.OrderedDict[int, tuple] = collections.OrderedDict()
        self.geom_builds = 0

    @staticmethod
    def _lru_get(d, key):
        got = d.get(key)
        if got is not None:
            d.move_to_end(key)
        return got

    def get(self, key: tuple) -> dict | None:
        return self._lru_get(self._scenes, key)

    def put(self, key: tuple, value: dict) -> None:
        self._scenes[key] = value
        self._scenes.move_to_end(key)
        while len(self._scenes) > self.max_scenes:
            self._scenes.popitem(last=False)

    def geom(self, mesh: trimesh.Trimesh, seed: int, cfg) -> MeshGeometry:
        got = self._lru_get(self._geoms, id(mesh))
        if got is not None and got[0] is mesh and got[1] == cfg:
            return got[2]
        g = MeshGeometry(mesh, seed, cfg)
        self.geom_builds += 1
        self._geoms[id(mesh)] = (mesh, cfg, g)  # the mesh reference keeps its id unique
        while len(self._geoms) > self.max_geoms:
            self._geoms.popitem(last=False)
        return g

    def __len__(self) -> int:
        return len(self._scenes)


# ----------------------------------------------------------------------------- FCL and volumes


def box_gap(a: PlacedMesh, b: PlacedMesh) -> float:
    """Lower bound on the distance of two meshes: the gap between their bounding boxes."""
    gap = np.maximum(0.0, np.maximum(a.lo - b.hi, b.lo - a.hi))
    return float(np.linalg.norm(gap))


def fcl_pairs(op: str, pairs: Sequence[tuple[PlacedMesh, PlacedMesh]], cfg) -> list:
    """FCL ``op`` ("collide" -> bool, "distance" -> metres) of each placed pair, in this process or
    in ``cfg.processes`` workers (python-fcl holds the GIL: threads would not help). A pair FCL
    cannot run gives an ``FclError`` in its place."""
    if cfg.processes > 1 and len(pairs) > 1:
        ref = lambda g: FP.MeshRef(g.key, g.vertices, g.faces)  # noqa: E731
        return FP.get_pool(cfg.processes).run([FP.FclTask(op, ref(a.geom), a.pose, ref(b.geom), b.pose)
                                               for a, b in pairs])
    out = []
    for a, b in pairs:
        try:
            for g in (a.geom, b.geom):
                if g.bvh is None:
                    g.bvh = FP.bvh_model(g.vertices, g.faces)
            out.append(FP.query(op, a.geom.bvh, a.pose, b.geom.bvh, b.pose))
        except Exception as exc:  # a row, not a crash
            out.append(FP.FclError(f"{type(exc).__name__}: {exc}"))
    return out


def _map(fn, items: Sequence, threads: int) -> list:
    if threads <= 1 or len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(threads) as ex:
        return list(ex.map(fn, items))


def _volume(a: PlacedMesh, b: PlacedMesh) -> float:
    try:
        ma, mb = a.manifold(), b.manifold()
        if ma is False or mb is False:
            return math.nan
        return float((ma ^ mb).volume())
    except Exception:  # manifold3d rejects some inputs; recorded as a flag
        return math.nan


def intersection_volumes(pairs: Sequence[tuple[PlacedMesh, PlacedMesh]], threads: int) -> list[float]:
    """manifold3d volume (m^3) of the intersection of each placed pair, over ``threads`` threads; NaN
    where manifold3d rejects a mesh."""
    return _map(lambda ab: _volume(*ab), pairs, threads)
