"""Probe "reconstruction models": the ground truth degraded in known ways, as ``ReconSource``s.

Each probe degrades the ground truth in its object frame (metres), then puts the result in a random
similarity frame ``x -> s R x + t`` (scale log-uniform in [``scale_min``, ``scale_max``], rotation
uniform, translation uniform in a ball of ``max_translation`` metres) that alignment must undo. The
rng is seeded from (seed, probe name, dataset, scene id, object id), so every output is reproducible. The
applied similarity is recorded in ``mesh.metadata["probe_similarity"]`` as ``{"scale": float,
"R": [3, 3], "t": [3], "matrix": [4, 4]}``.
"""
from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import trimesh

from .base import ObjectRecord, Scene


def random_similarity(
    rng: np.random.Generator, scale_min: float = 0.5, scale_max: float = 2.0, max_translation: float = 0.5
) -> tuple[float, np.ndarray, np.ndarray]:
    """Random ``(s, R [3, 3], t [3])``: s log-uniform, R uniform on SO(3), t uniform in a ball (metres)."""
    s = float(np.exp(rng.uniform(np.log(scale_min), np.log(scale_max))))
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    d = rng.normal(size=3)
    t = d / np.linalg.norm(d) * max_translation * rng.uniform() ** (1 / 3)
    return s, R, t


def similarity_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of ``x -> s R x + t``."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * np.asarray(R), t
    return T


def _fresh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.array(mesh.vertices, np.float64), np.array(mesh.faces, np.int64), process=False)


def _subdivide(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """Split faces until edges are at most ``max_edge`` metres (0 = unchanged); surface unchanged."""
    if max_edge <= 0:
        return mesh
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=12)
    return trimesh.Trimesh(v, f, process=False)


@dataclasses.dataclass
class Probe:
    """Base probe: identity degradation under a random similarity. Subclasses override ``degrade``."""

    seed: int = 0
    scale_min: float = 0.5
    scale_max: float = 2.0
    max_translation: float = 0.5  # metres
    name: str = ""
    units: str = dataclasses.field(default="m", init=False)
    kind = "identity"
    needs_scene = False  # True: needs a camera and masks (raises ValueError on object-only datasets)

    def __post_init__(self) -> None:
        self.name = self.name or self.kind

    def rng(self, scene: Scene, obj: ObjectRecord) -> np.random.Generator:
        """Generator seeded from (seed, name, dataset, scene id, object id)."""
        key = f"{self.name}\x1f{scene.dataset}\x1f{scene.scene_id}\x1f{obj.object_id}".encode()
        return np.random.default_rng([int(self.seed), zlib.crc32(key)])

    def degrade(self, gt: trimesh.Trimesh, rng: np.random.Generator) -> trimesh.Trimesh:
        """The degraded mesh in the ground truth's frame, metres."""
        return gt

    def degrade_in_scene(self, gt: trimesh.Trimesh, rng: np.random.Generator, scene: Scene,
                         obj: ObjectRecord) -> trimesh.Trimesh:
        """Scene-aware degradation (camera, masks); by default the scene-free ``degrade``."""
        return self.degrade(gt, rng)

    def reconstruct(self, scene: Scene, obj: ObjectRecord, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        rng = self.rng(scene, obj)
        out = _fresh(self.degrade_in_scene(_fresh(gt), rng, scene, obj))
        s, R, t = random_similarity(rng, self.scale_min, self.scale_max, self.max_translation)
        out.vertices = s * out.vertices @ R.T + t
        out.metadata["probe_similarity"] = {"scale": s, "R": R, "t": t, "matrix": similarity_matrix(s, R, t)}
        out.metadata["probe"] = self.name
        return out


def undo_similarity(mesh: trimesh.Trimesh) -> np.ndarray:
    """Vertices [n, 3] of a probe output mapped back into the ground-truth frame, metres."""
    sim = mesh.metadata["probe_similarity"]
    return (np.asarray(mesh.vertices) - sim["t"]) @ sim["R"] / sim["scale"]


@dataclasses.dataclass
class Oracle(Probe):
    """The exact ground-truth surface, re-tessellated (one midpoint subdivision, vertices and faces shuffled)."""

    kind = "oracle"

    def degrade(self, gt, rng):
        v, f = trimesh.remesh.subdivide(gt.vertices, gt.faces)
        perm = rng.permutation(len(v))
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(v))
        return trimesh.Trimesh(v[perm], inv[f][rng.permutation(len(f))], process=False)


@dataclasses.dataclass
class Noisy(Probe):
    """Vertices displaced along their normals by N(0, ``sigma``) metres (after optionally subdividing to ``max_edge`` metres, 0 = as is)."""

    sigma: float = 0.001
    max_edge: float = 0.0
    kind = "noisy"

    def degrade(self, gt, rng):
        mesh = _subdivide(gt, self.max_edge)
        n = mesh.vertex_normals
        return trimesh.Trimesh(mesh.vertices + n * rng.normal(0.0, self.sigma, (len(n), 1)), mesh.faces, process=False)


@dataclasses.dataclass
class Smoothed(Probe):
    """Taubin-smoothed (``iterations`` passes, ``lamb``/``nu``; optional subdivision to ``max_edge`` metres first): rounds edges, thins details."""

    iterations: int = 30
    lamb: float = 0.5
    nu: float = 0.53
    max_edge: float = 0.0
    kind = "smoothed"

    def degrade(self, gt, rng):
        mesh = _subdivide(gt, self.max_edge)
        trimesh.smoothing.filter_taubin(mesh, lamb=self.lamb, nu=self.nu, iterations=int(self.iterations))
        return mesh


def offset_directions(mesh: trimesh.Trimesh, miter_limit: float = 2.0, rcond: float = 0.02) -> np.ndarray:
    """Per-vertex displacement [n, 3] for a unit mitred offset: the least-squares ``d`` with
    ``d . n_f = 1`` for every incident face normal ``n_f`` (angle-weighted), so each face plane moves by
    exactly one unit; directions with eigenvalue below ``rcond`` x the largest (dihedral angles under
    ~16 degrees, i.e. smooth or noisy regions) are dropped, and ``|d|`` is capped at ``miter_limit``."""
    n, w, faces = mesh.face_normals, mesh.face_angles, mesh.faces
    M = np.zeros((len(mesh.vertices), 3, 3))
    b = np.zeros((len(mesh.vertices), 3))
    nn = n[:, :, None] * n[:, None, :]
    for k in range(3):
        np.add.at(M, faces[:, k], w[:, k, None, None] * nn)
        np.add.at(b, faces[:, k], w[:, k, None] * n)
    lam, Q = np.linalg.eigh(M)
    keep = lam > rcond * lam[:, -1:]
    inv = np.divide(1.0, lam, out=np.zeros_like(lam), where=keep)
    d = np.einsum("vij,vj,vkj,vk->vi", Q, inv, Q, b)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d * np.minimum(1.0, miter_limit / np.maximum(norm, 1e-12))


@dataclasses.dataclass
class Inflated(Probe):
    """Offset surface: every face plane pushed ``offset`` metres outward (mitred vertex offset, see
    ``offset_directions``), after optionally subdividing to ``max_edge`` metres (0 = as is). Vertices
    keep their order. In concavities narrower than the offset the offset sheets cross each other (not
    trimmed), so a few per cent of such a surface can lie inside the ground truth."""

    offset: float = 0.006
    miter_limit: float = 2.0
    max_edge: float = 0.0
    kind = "inflated"

    def degrade(self, gt, rng):
        mesh = _subdivide(gt, self.max_edge)
        d = offset_directions(mesh, self.miter_limit)
        return trimesh.Trimesh(mesh.vertices + self.offset * d, mesh.faces, process=False)


@dataclasses.dataclass
class ConvexHull(Probe):
    """The convex hull of the ground truth (fills cavities such as mug and bowl interiors)."""

    kind = "convex_hull"

    def degrade(self, gt, rng):
        return gt.convex_hull


@dataclasses.dataclass
class FlatBaseRemoved(Probe):
    """Open mesh: faces within ``height`` metres of the lowest z (object frame) whose normal points
    down (normal z < -``min_down``) are removed, as a single view from above would miss the base."""

    height: float = 0.005
    min_down: float = 0.5
    kind = "flat_base_removed"

    def degrade(self, gt, rng):
        tri = gt.vertices[gt.faces]
        z = tri[:, :, 2].mean(axis=1)
        drop = (z <= gt.vertices[:, 2].min() + self.height) & (gt.face_normals[:, 2] < -self.min_down)
        mesh = trimesh.Trimesh(gt.vertices, gt.faces[~drop], process=False)
        mesh.remove_unreferenced_vertices()
        return mesh


def visible_faces(gt: trimesh.Trimesh, scene: Scene, obj: ObjectRecord, supersample: int = 2) -> np.ndarray:
    """Face indices [k] of ``gt`` seen by the scene's camera: the object is rendered alone at
    ``supersample`` x the image resolution (self-occlusion), and a face counts where it wins a pixel
    that lies in the object's visible mask (occlusion by the other objects)."""
    from ..geometry.render import render_scenes, scale_intrinsics

    if scene.K is None or scene.labels is None or obj.pose_cam is None:
        raise ValueError("needs a scene with a camera (K), instance labels and the object's pose")
    index = next(i for i, o in enumerate(scene.objects) if o is obj)
    k = int(supersample)
    w, h = scene.image_size
    _, labels, faces = render_scenes([[gt]], [[obj.pose_cam]], scale_intrinsics(scene.K, k), (w * k, h * k))
    mask = np.repeat(np.repeat(scene.labels == index + 1, k, axis=0), k, axis=1)
    return np.unique(faces[0][(labels[0] == 1) & mask])


@dataclasses.dataclass
class VisibleOnly(Probe):
    """Only the surface the camera sees (self-occlusion and occlusion by other objects removed), the
    partial output of a single-view model that does not complete hidden parts. An open mesh; an object
    with no visible face yields an empty mesh (a flagged row)."""

    supersample: int = 2
    kind = "visible_only"
    needs_scene = True

    def degrade_in_scene(self, gt, rng, scene, obj):
        keep = visible_faces(gt, scene, obj, self.supersample)
        mesh = trimesh.Trimesh(gt.vertices, gt.faces[keep], process=False)
        mesh.remove_unreferenced_vertices()
        return mesh


@dataclasses.dataclass
class RoundedBase(Probe):
    """The flat base the object rests on bulged outward into a dome ``bulge`` metres high, as
    reconstructions that never saw the underside round it off: the object rocks instead of resting.
    The base is the part within ``band`` (share of the object's height) of its lowest point along
    gravity at the scene pose (the object frame's -z without a scene); the mesh is first split to
    ``max_edge`` metres so the dome is smooth."""

    bulge: float = 0.008
    band: float = 0.25
    max_edge: float = 0.006
    kind = "rounded_base"

    def degrade_in_scene(self, gt, rng, scene, obj):
        down = np.array([0.0, 0.0, -1.0])
        if scene.up_cam is not None and obj.pose_cam is not None:
            down = -np.asarray(obj.pose_cam)[:3, :3].T @ np.asarray(scene.up_cam, np.float64)
            down /= np.linalg.norm(down)
        mesh = _subdivide(gt, self.max_edge)
        v = np.array(mesh.vertices)
        h = v @ down  # larger = lower
        low, extent = h.max(), np.ptp(h)
        w = np.clip((h - (low - self.band * extent)) / max(self.band * extent, 1e-9), 0.0, 1.0)
        perp = v - np.outer(h, down)
        base = w > 0
        centre = perp[base].mean(axis=0)
        r = np.linalg.norm(perp - centre, axis=1)
        R = max(float(r[base].max()), 1e-9)
        dome = np.clip(1.0 - (r / R) ** 2, 0.0, 1.0)
        v += np.outer(self.bulge * dome * w ** 2, down)
        return trimesh.Trimesh(v, mesh.faces, process=False)


def random_rotation_small(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation [3, 3] about a uniform random axis by an angle uniform in [0, max_deg] degrees."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return trimesh.transformations.rotation_matrix(np.radians(rng.uniform(0, max_deg)), axis)[:3, :3]


@dataclasses.dataclass
class PoseJitter(Probe):
    """A scene-level model: the exact shape (like ``oracle``) but its own object-to-camera pose, the
    ground-truth pose perturbed by up to ``rotation_deg`` degrees about the object centre and
    ``translation`` metres. The pose maps the reconstruction's own frame to the camera and is in
    ``mesh.metadata["pose_cam"]`` (placements that use model poses read it)."""

    rotation_deg: float = 5.0
    translation: float = 0.01  # metres
    kind = "pose_jitter"

    def reconstruct(self, scene, obj, gt):
        out = super().reconstruct(scene, obj, gt)
        if obj.pose_cam is not None:
            rng = np.random.default_rng([int(self.seed), 1, zlib.crc32(f"{scene.scene_id}|{obj.object_id}".encode())])
            dR = random_rotation_small(rng, self.rotation_deg)
            d = rng.normal(size=3)
            dt = d / np.linalg.norm(d) * rng.uniform(0, self.translation)
            c = np.asarray(gt.vertices).mean(axis=0)
            jitter = np.eye(4)  # about the object centre, in the object frame
            jitter[:3, :3], jitter[:3, 3] = dR, c - dR @ c + obj.pose_cam[:3, :3].T @ dt
            sim = out.metadata["probe_similarity"]["matrix"]
            out.metadata["pose_cam"] = np.asarray(obj.pose_cam) @ jitter @ np.linalg.inv(sim)
        return out


def scene_offset(probe: SceneOffsets, scene: Scene, obj: ObjectRecord) -> np.ndarray:
    """The camera-frame translation [3] (metres) a scene-level probe adds to ``obj``'s ground-truth
    pose: ``offsets[object_id]`` when listed, else a seeded random direction of norm ``random_offset``."""
    if obj.object_id in probe.offsets:
        d = np.asarray(probe.offsets[obj.object_id], np.float64).reshape(3)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"offset of {obj.object_id!r} is not finite")
        return d
    if probe.random_offset <= 0:
        return np.zeros(3)
    rng = np.random.default_rng([int(probe.seed), 2, zlib.crc32(f"{scene.dataset}|{scene.scene_id}|{obj.object_id}".encode())])
    d = rng.normal(size=3)
    return d / np.linalg.norm(d) * float(probe.random_offset)


def _offset_pose(pose_cam: np.ndarray, d: np.ndarray) -> np.ndarray:
    T = np.array(pose_cam, np.float64)
    T[:3, 3] += d
    return T


@dataclasses.dataclass
class SceneOffsets(Probe):
    """A scene-level model with known relative-pose errors: the exact shape (like ``oracle``) in a
    random similarity frame, and its own object-to-camera pose = the ground-truth pose translated in
    the camera frame by ``offsets[object_id]`` ([3] metres) or, for unlisted objects, by a seeded
    random vector of norm ``random_offset`` metres. The relative displacement error of a pair is then
    exactly |d_i - d_j| and a zero offset everywhere is the exact-pose control. Pose in
    ``mesh.metadata["pose_cam"]``, the offset in ``mesh.metadata["scene_offset"]``."""

    offsets: dict = dataclasses.field(default_factory=dict)
    random_offset: float = 0.0  # metres
    kind = "scene_offsets"

    def reconstruct(self, scene, obj, gt):
        out = super().reconstruct(scene, obj, gt)
        if obj.pose_cam is not None:
            d = scene_offset(self, scene, obj)
            sim = out.metadata["probe_similarity"]["matrix"]
            out.metadata["pose_cam"] = _offset_pose(obj.pose_cam, d) @ np.linalg.inv(sim)
            out.metadata["scene_offset"] = d
        return out


@dataclasses.dataclass
class WholeScene(Probe):
    """A scene-level model that outputs ONE mesh for the whole scene: every object's exact surface
    (re-tessellated like ``oracle``) at its ground-truth pose plus the ``SceneOffsets`` offsets, joined
    and put in one random similarity frame for the whole scene. Each object's reconstruction is its
    part of that mesh found by ``scene_recon.split_scene_mesh`` (connected components matched by the
    image's instance labels), with ``pose_cam`` = the scene frame's pose in the camera (rigid part;
    the scene's scale stays in the mesh). Needs the dataset's ground-truth meshes: ``bind(dataset)``
    before use (``sources.build_sources`` does)."""

    offsets: dict = dataclasses.field(default_factory=dict)
    random_offset: float = 0.0
    scene_scale: float = 1.0  # the whole scene's mesh scale (1 = metric, like a depth-based model)
    kind = "whole_scene"
    needs_scene = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self.dataset = None
        self._cache: dict = {}

    def bind(self, dataset) -> WholeScene:
        self.dataset = dataset
        return self

    def scene_mesh(self, scene: Scene) -> tuple[trimesh.Trimesh, np.ndarray]:
        """(the whole-scene mesh in its own frame, its 4x4 rigid scene-to-camera pose)."""
        if self.dataset is None:
            raise ValueError("probe whole_scene needs the dataset's meshes: call bind(dataset)")
        parts = []
        for o in scene.objects:
            if o.pose_cam is None:
                raise ValueError("needs object poses")
            m = Oracle(seed=self.seed).degrade(_fresh(self.dataset.gt_mesh(o.object_id)), self.rng(scene, o))
            T = _offset_pose(o.pose_cam, scene_offset(self, scene, o))
            parts.append(trimesh.Trimesh(np.asarray(m.vertices) @ T[:3, :3].T + T[:3, 3], m.faces, process=False))
        v = np.concatenate([p.vertices for p in parts])
        offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        f = np.concatenate([p.faces + k for p, k in zip(parts, offs)])
        key = f"{self.name}\x1f{scene.dataset}\x1f{scene.scene_id}".encode()
        rng = np.random.default_rng([int(self.seed), 3, zlib.crc32(key)])
        _, R, t = random_similarity(rng, 1.0, 1.0, self.max_translation)
        cam_from_scene = similarity_matrix(1.0, R, t)  # rigid
        scene_from_cam = np.linalg.inv(cam_from_scene)
        v = self.scene_scale * (v @ scene_from_cam[:3, :3].T + scene_from_cam[:3, 3])
        pose = cam_from_scene.copy()
        return trimesh.Trimesh(v, f, process=False), pose

    def reconstruct(self, scene, obj, gt):
        from .scene_recon import split_scene_mesh

        key = (scene.dataset, scene.scene_id, id(scene))
        if key not in self._cache:
            mesh, pose = self.scene_mesh(scene)
            # the split sees the scene as the model's output is read: scaled back by the scene scale
            unscaled = pose.copy()
            unscaled[:3, :3] /= self.scene_scale
            parts = split_scene_mesh(mesh, scene, unscaled, "components", what=f"probe {self.name} scene {scene.scene_id!r}")
            self._cache = {key: (parts, pose)}
        parts, pose = self._cache[key]
        if obj.object_id not in parts:
            raise ValueError(f"no component of the whole-scene mesh matched {obj.object_id!r}")
        p = parts[obj.object_id]
        out = trimesh.Trimesh(np.array(p.vertices), np.array(p.faces), process=False)
        out.metadata["pose_cam"] = pose.copy()  # scene frame -> camera (the scale stays in the mesh)
        out.metadata["scene_offset"] = scene_offset(self, scene, obj)
        out.metadata["probe"] = self.name
        return out


PROBES: dict[str, type[Probe]] = {
    cls.kind: cls for cls in (Oracle, Noisy, Smoothed, Inflated, ConvexHull, FlatBaseRemoved, RoundedBase, VisibleOnly,
                              PoseJitter, SceneOffsets, WholeScene)
}


def make_probe(name: str, seed: int = 0, **params) -> Probe:
    """Probe ``name`` (a key of ``PROBES``) with plain numeric ``params`` (e.g. ``sigma=0.002``, metres)."""
    if name not in PROBES:
        raise ValueError(f"unknown probe {name!r}; expected one of {sorted(PROBES)}")
    cls = PROBES[name]
    allowed = {f.name for f in dataclasses.fields(cls) if f.init and f.name != "seed"}
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise ValueError(f"probe {name!r} got unknown parameter(s) {unknown}; allowed: {sorted(allowed)}")
    return cls(seed=int(seed), **params)
