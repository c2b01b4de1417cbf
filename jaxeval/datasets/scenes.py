"""Embedded tabletop scenes: procedural (or the user's) objects resting on a table, seen by a camera.

Each scene is built on the host, deterministically from (seed, scene index):
1. objects are drawn from the pool without replacement;
2. each rests on one of its *statically stable* convex-hull facets (the centre of mass projects inside
   the facet with a tipping angle of at least ``min_tip_deg``, so the ground truth itself passes D3),
   with a random yaw; objects without such a facet (e.g. the rounded procedural banana) are left out
   of the pool (``SyntheticScenes.unusable``);
3. objects are placed one by one next to an already placed one at a chosen gap between their
   footprints (the convex hulls of their projections on the table). A footprint gap is a lower
   bound of the 3D gap, so scenes are collision-free by construction; a share ``close_share`` of the
   gaps is below 1 cm, so D2 has pairs to check;
4. the camera looks at the scene from an elevation in ``elevation_deg``; with probability
   ``occluding_share`` its azimuth looks along the line between two objects, so one hides the other
   (a viewpoint that hides an object beyond ``min_visib`` visible is redrawn);
5. depth, instance labels and per-object visible fractions come from the JAX renderer
   (``geometry.render``), with the table as an infinite plane.

World frame: table top is z = 0, gravity-up is +z. Scenes are the same ``Scene`` records the
YCB-Video/BOP loaders produce (``K``, ``depth``, ``labels``, ``pose_cam``, ``up_cam``,
``world_from_cam``, ``visib_fract``); ``Scene.meta["table_plane_cam"]`` holds the table plane
``n . x + d = 0`` in the camera frame. Scenes are cached as ``.npz`` under ``cache_dir``.
"""
from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from .base import DatasetError, ObjectRecord, Scene, load_mesh
from .synthetic import SyntheticObjects

SCENE_VERSION = 1  # bump when generation changes, so stale caches are not reused


# ----------------------------------------------------------------------------- resting poses

def resting_facets(mesh: trimesh.Trimesh) -> list[dict]:
    """Statically stable resting facets of a mesh on a horizontal plane, most stable first.

    For every facet of the convex hull (coplanar triangles merged), the centre of mass (of the solid
    if watertight, else of the surface) is projected onto the facet plane; the facet is a resting
    facet if the projection lies inside it. ``tip_deg`` is the smallest rotation about a facet edge
    that brings the centre of mass over that edge: a perturbation below it returns the object.
    Returns dicts with ``normal`` [3] (outward, object frame), ``tip_deg``, ``height`` (centre of
    mass above the plane, metres), ``area`` (m^2)."""
    hull = mesh.convex_hull
    com = np.asarray(mesh.center_mass if mesh.is_watertight else mesh.centroid, np.float64)
    groups = [list(f) for f in hull.facets]
    in_facet = np.zeros(len(hull.faces), bool)
    for g in groups:
        in_facet[g] = True
    groups += [[i] for i in np.nonzero(~in_facet)[0]]
    out = []
    for g in groups:
        n = hull.face_normals[g].mean(axis=0)
        n /= np.linalg.norm(n)
        pts = hull.vertices[np.unique(hull.faces[g])]
        offset = float(np.max(pts @ n))
        height = offset - float(com @ n)
        if height <= 0:
            continue
        # 2D frame on the facet plane
        a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        p2 = np.stack([pts @ a, pts @ b], 1)
        c2 = np.array([com @ a, com @ b])
        try:
            ch = ConvexHull(p2)
        except Exception:  # degenerate (collinear) facet
            continue
        # ConvexHull.equations: (nx, ny, off) with nx*x + ny*y + off <= 0 inside, unit normals
        margin = float(-np.max(ch.equations[:, :2] @ c2 + ch.equations[:, 2]))
        if margin <= 0:
            continue
        out.append({"normal": n, "tip_deg": math.degrees(math.atan2(margin, height)), "height": height,
                    "area": float(ch.volume)})
    return sorted(out, key=lambda f: -f["tip_deg"])


def rotation_to_rest(normal: np.ndarray, yaw: float) -> np.ndarray:
    """World-from-object rotation [3, 3] putting the facet's outward ``normal`` to -z, then yawed."""
    R = trimesh.geometry.align_vectors(np.asarray(normal, float), np.array([0.0, 0.0, -1.0]))[:3, :3]
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R


# ----------------------------------------------------------------------------- footprints

def _footprint(points_xy: np.ndarray) -> np.ndarray:
    """Convex polygon [K, 2] (counter-clockwise) of 2D points."""
    ch = ConvexHull(points_xy)
    return points_xy[ch.vertices]


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances [P, E] of points p [P, 2] to segments a->b [E, 2]."""
    ab = b - a
    t = np.clip(np.einsum("pek,ek->pe", p[:, None] - a[None], ab) / np.maximum(np.einsum("ek,ek->e", ab, ab), 1e-18), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=-1)


def _overlap(P: np.ndarray, Q: np.ndarray) -> bool:
    """Separating-axis test of two convex polygons."""
    for poly in (P, Q):
        e = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([e[:, 1], -e[:, 0]], 1)
        pp, qq = P @ axes.T, Q @ axes.T
        if np.any((pp.max(0) < qq.min(0)) | (qq.max(0) < pp.min(0))):
            return False
    return True


def polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Euclidean distance between two convex polygons (0 if they overlap), metres."""
    if _overlap(P, Q):
        return 0.0
    d1 = _seg_dist(P, Q, np.roll(Q, -1, axis=0)).min()
    d2 = _seg_dist(Q, P, np.roll(P, -1, axis=0)).min()
    return float(min(d1, d2))


# ----------------------------------------------------------------------------- camera

def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0, 1])) -> np.ndarray:
    """world_from_cam [4, 4] of an OpenCV camera at ``eye`` looking at ``target`` (image y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def default_K(width: int, height: int, fov_x_deg: float = 58.0) -> np.ndarray:
    f = width / 2 / math.tan(math.radians(fov_x_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


# ----------------------------------------------------------------------------- the dataset

class SyntheticScenes:
    """Tabletop scenes of resting objects with depth, instance masks and visible fractions.

    objects: ``"synthetic"`` (the procedural set, ``pool`` objects from ``objects_seed``) or a glob
    of mesh files (e.g. ``../shared/data/ycb_models/*/nontextured.ply``; object id = parent folder
    name, ``units`` of the files). The ground-truth mesh of an object id is the same in every scene."""

    def __init__(self, n_scenes: int = 3, objects_per_scene: tuple[int, int] | list[int] = (3, 4), seed: int = 0,
                 objects: str = "synthetic", pool: int = 8, objects_seed: int = 0, units: str = "m",
                 image_size: tuple[int, int] | list[int] = (640, 480), fov_x_deg: float = 58.0,
                 distance_m: tuple[float, float] | list[float] = (0.55, 0.8),
                 elevation_deg: tuple[float, float] | list[float] = (12.0, 40.0),
                 close_gap_m: tuple[float, float] | list[float] = (0.002, 0.008),
                 far_gap_m: tuple[float, float] | list[float] = (0.015, 0.05), close_share: float = 0.5,
                 occluding_share: float = 0.7, min_tip_deg: float = 12.0, min_visib: float = 0.1,
                 cache_dir: str | Path | None = "data/cache/scenes", name: str = "scenes"):
        lo, hi = (int(objects_per_scene), int(objects_per_scene)) if np.isscalar(objects_per_scene) else map(int, objects_per_scene)
        if n_scenes < 1 or lo < 1 or hi < lo:
            raise DatasetError(f"scenes: need n_scenes >= 1 and 1 <= objects_per_scene[0] <= [1], got {n_scenes}, {objects_per_scene}")
        self.name, self.n_scenes, self.seed = name, int(n_scenes), int(seed)
        self.k_range = (lo, hi)
        self.units = units
        self.objects_spec = str(objects)
        self._meshes: dict[str, trimesh.Trimesh] = {}
        self._rest: dict[str, list[dict]] = {}
        if self.objects_spec == "synthetic":
            self._pool = SyntheticObjects(n=pool, seed=objects_seed, cache_dir=None if cache_dir is None else Path(cache_dir).parent / "synthetic")
            self.ids = list(self._pool.ids)
            self._paths: dict[str, Path] = {}
        else:
            paths = sorted(Path(p) for p in glob.glob(os.path.expanduser(self.objects_spec)))
            if not paths:
                raise DatasetError(f"scenes: no mesh files match objects={self.objects_spec!r}")
            self._paths = {p.parent.name if p.stem in ("nontextured", "textured", "mesh", "model") else p.stem: p for p in paths}
            self.ids = sorted(self._paths)
        # only objects with a robust resting facet go into scenes (the ground truth must pass D3)
        self.unusable = [o for o in self.ids if not any(f["tip_deg"] >= min_tip_deg for f in self.resting(o))]
        self.ids = [o for o in self.ids if o not in self.unusable]
        if hi > len(self.ids):
            raise DatasetError(f"scenes: objects_per_scene up to {hi} but the pool has {len(self.ids)} objects")
        self.params = dict(n_scenes=self.n_scenes, k=self.k_range, seed=self.seed, objects=self.objects_spec,
                           pool=pool, objects_seed=objects_seed, units=units, image_size=list(map(int, image_size)),
                           fov_x_deg=fov_x_deg, distance_m=list(distance_m), elevation_deg=list(elevation_deg),
                           close_gap_m=list(close_gap_m), far_gap_m=list(far_gap_m), close_share=close_share,
                           occluding_share=occluding_share, min_tip_deg=min_tip_deg, min_visib=min_visib, version=SCENE_VERSION)
        digest = hashlib.sha1(json.dumps(self.params, sort_keys=True).encode()).hexdigest()[:10]
        self.cache_dir = None if cache_dir is None else Path(cache_dir) / f"{name}-{digest}"
        self._scenes: list[Scene] | None = None

    # ---------------------------------------------------------------- meshes
    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """Ground-truth mesh in its object frame, metres (a fresh copy each call)."""
        if object_id not in self._meshes:
            if self._paths:
                if object_id not in self._paths:
                    raise KeyError(f"unknown object id {object_id!r}")
                self._meshes[object_id] = load_mesh(self._paths[object_id], self.units)
            else:
                self._meshes[object_id] = self._pool.gt_mesh(object_id)
        m = self._meshes[object_id]
        return trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False)

    def resting(self, object_id: str) -> list[dict]:
        if object_id not in self._rest:
            self._rest[object_id] = resting_facets(self.gt_mesh(object_id))
        return self._rest[object_id]

    # ---------------------------------------------------------------- scenes
    def scenes(self) -> Iterator[Scene]:
        if self._scenes is None:
            self._scenes = self._load_or_build()
        yield from self._scenes

    def _load_or_build(self) -> list[Scene]:
        if self.cache_dir is not None and (self.cache_dir / "scenes.json").exists():
            try:
                return self._read_cache()
            except Exception:  # a damaged cache is rebuilt, never trusted
                pass
        layouts = [self._layout(i) for i in range(self.n_scenes)]
        scenes = self._render(layouts)
        for attempt in range(1, 12):  # a new viewpoint where an object is (almost) hidden
            bad = [i for i, sc in enumerate(scenes) if min(o.visib_fract for o in sc.objects) < self.params["min_visib"]]
            if not bad:
                break
            for i in bad:
                # turn the camera step by step (alternating sides, 8 degrees more each time) and raise it
                step = math.radians(8.0) * ((attempt + 1) // 2) * (1 if attempt % 2 else -1)
                layouts[i].update(az=layouts[i]["az0"] + step,
                                  el=min(layouts[i]["el"] + math.radians(3.0), math.radians(self.params["elevation_deg"][1])))
            for i, sc in zip(bad, self._render([layouts[i] for i in bad])):
                scenes[i] = dataclasses.replace(sc, scene_id=f"scene_{i:03d}")
        if self.cache_dir is not None:
            self._write_cache(scenes)
        return scenes

    def _layout(self, index: int, tries: int = 50) -> dict:
        """Object ids, world poses, gaps and camera of scene ``index`` (host geometry only)."""
        rng = np.random.default_rng([self.seed, index, 7])
        p = self.params
        k = int(rng.integers(self.k_range[0], self.k_range[1] + 1))
        ids = [self.ids[i] for i in rng.choice(len(self.ids), size=k, replace=False)]
        world, prints, gaps = [], [], []
        for n, oid in enumerate(ids):
            facets = [f for f in self.resting(oid) if f["tip_deg"] >= p["min_tip_deg"]]
            f = facets[int(rng.integers(len(facets)))]
            R = rotation_to_rest(f["normal"], float(rng.uniform(0, 2 * math.pi)))
            v = self.gt_mesh(oid).vertices @ R.T
            lift = -v[:, 2].min()
            for _ in range(tries):
                if n == 0:
                    t = np.array([0.0, 0.0])
                    gap = float("nan")
                    break
                anchor = int(rng.integers(n))
                close = rng.uniform() < p["close_share"]
                gap = float(rng.uniform(*(p["close_gap_m"] if close else p["far_gap_m"])))
                ang = rng.uniform(0, 2 * math.pi)
                direction = np.array([math.cos(ang), math.sin(ang)])
                fp0 = _footprint(v[:, :2])
                c0 = world[anchor][:2, 3]
                lo_t, hi_t = 0.0, 1.0
                for _ in range(40):  # smallest distance along the ray with the wanted gap to the anchor
                    mid = 0.5 * (lo_t + hi_t)
                    if polygon_distance(fp0 + c0 + mid * direction, prints[anchor]) < gap:
                        lo_t = mid
                    else:
                        hi_t = mid
                t = c0 + hi_t * direction
                fp = fp0 + t
                if all(polygon_distance(fp, q) >= min(gap, p["close_gap_m"][0]) * 0.999 for q in prints):
                    break
            else:
                raise DatasetError(f"scenes: could not place object {n} of scene {index}")
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, [t[0], t[1], lift]
            world.append(T)
            prints.append(_footprint(v[:, :2]) + t)
            gaps.append(gap)
        # camera
        centre = np.mean([T[:3, 3] for T in world], axis=0)
        top = max(float((self.gt_mesh(o).vertices @ T[:3, :3].T + T[:3, 3])[:, 2].max()) for o, T in zip(ids, world))
        target = np.array([centre[0], centre[1], 0.3 * top])
        if k >= 2 and rng.uniform() < p["occluding_share"]:
            i, j = rng.choice(k, size=2, replace=False)
            d = world[j][:2, 3] - world[i][:2, 3]
            az = math.atan2(d[1], d[0]) + math.pi + rng.normal(0, 0.15)  # camera behind i, looking at j
        else:
            az = rng.uniform(0, 2 * math.pi)
        el = math.radians(rng.uniform(*p["elevation_deg"]))
        dist = float(rng.uniform(*p["distance_m"]))
        return {"ids": ids, "world": world, "gaps": gaps, "az": az, "az0": az, "el": el, "dist": dist, "target": target}

    def _camera(self, lay: dict, dist: float) -> np.ndarray:
        d = np.array([math.cos(lay["az"]) * math.cos(lay["el"]), math.sin(lay["az"]) * math.cos(lay["el"]), math.sin(lay["el"])])
        return look_at(lay["target"] + dist * d, lay["target"])

    def _render(self, layouts: list[dict]) -> list[Scene]:
        from ..geometry.render import render_scenes

        w, h = self.params["image_size"]
        K = default_K(w, h, self.params["fov_x_deg"])
        cams, poses, meshes = [], [], []
        for lay in layouts:
            ms = [self.gt_mesh(o) for o in lay["ids"]]
            dist = lay["dist"]
            for _ in range(20):  # back off until every object projects inside the image with a margin
                wfc = self._camera(lay, dist)
                cfw = np.linalg.inv(wfc)
                ps = [cfw @ T for T in lay["world"]]
                uv = [(K @ (m.vertices @ P[:3, :3].T + P[:3, 3]).T) for m, P in zip(ms, ps)]
                ok = all(np.all(x[2] > 0.05) and np.all((x[0] / x[2] > 8) & (x[0] / x[2] < w - 8)
                                                        & (x[1] / x[2] > 8) & (x[1] / x[2] < h - 8)) for x in uv)
                if ok:
                    break
                dist *= 1.1
            cams.append(wfc)
            poses.append(ps)
            meshes.append(ms)
        planes = []
        for wfc in cams:
            cfw = np.linalg.inv(wfc)
            n = cfw[:3, :3] @ np.array([0.0, 0, 1])
            planes.append(np.concatenate([n, [-n @ cfw[:3, 3]]]))
        depth, labels, _ = render_scenes(meshes, poses, K, (w, h), plane=np.stack(planes))
        # each object alone (no table) for its full silhouette
        solo = [([m], [P]) for ms, ps in zip(meshes, poses) for m, P in zip(ms, ps)]
        _, solo_labels, _ = render_scenes([s[0] for s in solo], [s[1] for s in solo], K, (w, h))
        scenes, c = [], 0
        for s, lay in enumerate(layouts):
            objs = []
            for i, oid in enumerate(lay["ids"]):
                full = int((solo_labels[c] == 1).sum())
                c += 1
                vis = int((labels[s] == i + 1).sum())
                objs.append(ObjectRecord(oid, pose_cam=poses[s][i], visib_fract=vis / full if full else 0.0,
                                         meta={"world_pose": lay["world"][i], "gap_m": lay["gaps"][i],
                                               "px_visible": vis, "px_silhouette": full}))
            wfc = cams[s]
            scenes.append(Scene(dataset=self.name, scene_id=f"scene_{s:03d}", objects=objs, K=K, image_size=(w, h),
                                depth=depth[s].astype(np.float32), labels=labels[s].astype(np.int32),
                                up_cam=np.linalg.inv(wfc)[:3, :3] @ np.array([0.0, 0, 1]), world_from_cam=wfc,
                                meta={"table_plane_cam": planes[s]}))
        return scenes

    # ---------------------------------------------------------------- cache
    def _write_cache(self, scenes: list[Scene]) -> None:
        d = self.cache_dir
        d.mkdir(parents=True, exist_ok=True)
        for sc in scenes:
            arrays = {"K": sc.K, "depth": sc.depth, "labels": sc.labels.astype(np.uint16), "up_cam": sc.up_cam,
                      "world_from_cam": sc.world_from_cam, "plane": sc.meta["table_plane_cam"],
                      "pose_cam": np.stack([o.pose_cam for o in sc.objects]),
                      "world_pose": np.stack([o.meta["world_pose"] for o in sc.objects])}
            fd, tmp = tempfile.mkstemp(dir=d, suffix=".npz.tmp")
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **arrays)
            os.replace(tmp, d / f"{sc.scene_id}.npz")
        index = {"params": self.params, "scenes": [
            {"scene_id": sc.scene_id, "image_size": list(sc.image_size), "objects": [
                {"object_id": o.object_id, "visib_fract": o.visib_fract,
                 "gap_m": None if not np.isfinite(o.meta["gap_m"]) else o.meta["gap_m"],
                 "px_visible": o.meta["px_visible"], "px_silhouette": o.meta["px_silhouette"]} for o in sc.objects]}
            for sc in scenes]}
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".json.tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(index, fh, indent=1)
        os.replace(tmp, d / "scenes.json")

    def _read_cache(self) -> list[Scene]:
        index = json.loads((self.cache_dir / "scenes.json").read_text())
        if index["params"] != json.loads(json.dumps(self.params)):
            raise ValueError("cache parameters differ")
        out = []
        for entry in index["scenes"]:
            z = np.load(self.cache_dir / f"{entry['scene_id']}.npz")
            objs = [ObjectRecord(o["object_id"], pose_cam=z["pose_cam"][i], visib_fract=o["visib_fract"],
                                 meta={"world_pose": z["world_pose"][i],
                                       "gap_m": float("nan") if o["gap_m"] is None else o["gap_m"],
                                       "px_visible": o["px_visible"], "px_silhouette": o["px_silhouette"]})
                    for i, o in enumerate(entry["objects"])]
            out.append(Scene(dataset=self.name, scene_id=entry["scene_id"], objects=objs, K=z["K"],
                             image_size=tuple(entry["image_size"]), depth=z["depth"], labels=z["labels"].astype(np.int32),
                             up_cam=z["up_cam"], world_from_cam=z["world_from_cam"],
                             meta={"table_plane_cam": z["plane"]}))
        return out
