"""Embedded default object set: procedurally generated household-like objects.

Every mesh is in metres, watertight, one connected component, outward-wound (positive volume), with
at most a few thousand faces, in an object frame whose origin is the centre of its bounding box's
bottom face with z up (so it rests on a table at z = 0). Each object is a pure function of a numpy
``Generator``, so a scene generator can reuse ``make_object`` directly.
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import trimesh

from .base import DatasetError, ObjectRecord, Scene, load_mesh

SECTIONS = 48  # angular resolution of revolved objects
MAX_EDGE = 0.04  # metres; every generated object is tessellated finer than this (longest seen: 2.3 cm)


# ---------------------------------------------------------------------------------------------
# helpers


def _arc(cx: float, cy: float, radius: float, a0: float, a1: float, n: int) -> np.ndarray:
    """``n`` points [n, 2] on a circle arc from angle ``a0`` to ``a1`` (radians), both ends included."""
    a = np.linspace(a0, a1, n)
    return np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a)], axis=1)


def _resample(profile: np.ndarray, max_seg: float) -> np.ndarray:
    """Insert points so no segment of the polyline [k, 2] is longer than ``max_seg`` metres."""
    out = [profile[:1]]
    for a, b in zip(profile[:-1], profile[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / max_seg)))
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.concatenate(out)


def _revolve(profile: np.ndarray, sections: int = SECTIONS, max_seg: float = 0.008) -> trimesh.Trimesh:
    """Revolve a closed (r, z) profile [k, 2] (metres) that starts and ends on the axis (r = 0) about z,
    resampled to segments of at most ``max_seg`` metres so the tessellation is roughly even."""
    profile = np.asarray(profile, np.float64)
    profile[[0, -1], 0] = 0.0
    keep = np.r_[True, np.any(np.abs(np.diff(profile, axis=0)) > 1e-9, axis=1)]
    return trimesh.creation.revolve(_resample(profile[keep], max_seg), sections=sections)


def _subdivide(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """Split faces until every edge is at most ``max_edge`` metres (same surface)."""
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=12)
    return trimesh.Trimesh(v, f, process=True)


def _finalise(mesh: trimesh.Trimesh, kind: str) -> trimesh.Trimesh:
    """Merge vertices, orient outward, move the origin to the bottom centre and check validity."""
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), process=True)
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_winding(mesh)
    if mesh.volume < 0:
        mesh.invert()
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    mesh = trimesh.Trimesh(np.ascontiguousarray(mesh.vertices, np.float64), np.ascontiguousarray(mesh.faces, np.int64), process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0 and mesh.body_count == 1):
        raise RuntimeError(f"synthetic {kind}: generated mesh is not a single watertight solid")
    longest = float(mesh.edges_unique_length.max())
    if longest > MAX_EDGE:
        # seen with manifold3d 4.0, whose booleans merge coplanar faces into slivers as long as the
        # object (the mug's walls): renders, smoothing probes and contacts all change with it
        raise RuntimeError(f"synthetic {kind}: longest edge {longest * 100:.1f} cm exceeds {MAX_EDGE * 100:.0f} cm "
                           "(an uneven tessellation; with the mug, check that manifold3d < 4 is installed)")
    return mesh


# ---------------------------------------------------------------------------------------------
# object kinds (all sizes in metres)


def _grid_box(ext: np.ndarray, radius: float, spacing: float, band: int = 3) -> trimesh.Trimesh:
    """Box of extents ``ext`` [3] (metres) tessellated as a grid of about ``spacing`` metres, with
    edges and corners rounded to ``radius`` (0 = sharp) by projecting the grid onto the rounded box."""
    half = np.asarray(ext, np.float64) / 2
    inner = half - radius
    axes = []
    for k in range(3):
        core = np.linspace(-inner[k], inner[k], int(np.ceil(2 * inner[k] / spacing)) + 1)
        if radius > 0:  # tan spacing gives equal angles on the rounded edge
            t = inner[k] + radius * np.tan(np.linspace(0.0, np.pi / 4, band + 1)[1:])
            core = np.concatenate([-t[::-1], core, t])
        axes.append(core)
    verts, faces = [], []
    for k in range(3):  # faces normal to axis k, at -half and +half
        i, j = [a for a in range(3) if a != k]
        u, v = np.meshgrid(axes[i], axes[j], indexing="ij")
        nu, nv = u.shape
        idx = np.arange(nu * nv).reshape(nu, nv)
        quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
        tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        for sign in (-1.0, 1.0):
            p = np.zeros((nu * nv, 3))
            p[:, i], p[:, j], p[:, k] = u.ravel(), v.ravel(), sign * half[k]
            # (i, j, k) is a cyclic permutation of (0, 1, 2) for k = 0, 2 only
            flip = (sign < 0) != (k == 1)
            faces.append((tris[:, ::-1] if flip else tris) + sum(len(q) for q in verts))
            verts.append(p)
    v = np.concatenate(verts)
    if radius > 0:
        c = np.clip(v, -inner, inner)
        d = v - c
        v = c + radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    return trimesh.Trimesh(v, np.concatenate(faces), process=True)


def _box(rng: np.random.Generator) -> trimesh.Trimesh:
    """Cardboard-box-like cuboid, 3-25 cm per side, edges rounded (radius 4-15% of the shortest side) 60% of the time."""
    ext = np.array([rng.uniform(0.04, 0.20), rng.uniform(0.03, 0.12), rng.uniform(0.03, 0.25)])
    radius = rng.uniform(0.04, 0.15) * ext.min() if rng.random() < 0.6 else 0.0
    return _grid_box(ext, radius, spacing=max(0.01, ext.max() / 12))


def _can(rng: np.random.Generator) -> trimesh.Trimesh:
    """Cylinder can (radius 2.5-5.5 cm, height 4-16 cm) with rounded bottom edge and a recessed lid."""
    r, h = rng.uniform(0.025, 0.055), rng.uniform(0.04, 0.16)
    c, rim, depth = 0.004, 0.003, rng.uniform(0.002, 0.004)
    profile = np.concatenate([
        [[0.0, 0.0]],
        _arc(r - c, c, c, -np.pi / 2, 0.0, 5),  # bottom edge
        _arc(r - c, h - c, c, 0.0, np.pi / 2, 5),  # top edge
        [[r - c - rim, h - depth], [0.0, h - depth]],  # lid recess
    ])
    return _revolve(profile)


def _bottle(rng: np.random.Generator) -> trimesh.Trimesh:
    """Bottle (radius 2.5-4.5 cm, height 15-25 cm): body, smooth shoulder, neck and lip."""
    R, H = rng.uniform(0.025, 0.045), rng.uniform(0.15, 0.25)
    rn = rng.uniform(0.35, 0.5) * R  # neck radius
    zb = rng.uniform(0.5, 0.65) * H  # end of body
    zs = zb + rng.uniform(0.15, 0.22) * H  # end of shoulder
    lip, c = 0.0025, 0.005
    t = np.linspace(0.0, 1.0, 10)[1:-1]
    shoulder = np.stack([rn + (R - rn) * (1 + np.cos(np.pi * t)) / 2, zb + (zs - zb) * t], axis=1)
    profile = np.concatenate([
        [[0.0, 0.0]],
        _arc(R - c, c, c, -np.pi / 2, 0.0, 5),
        [[R, zb]],
        shoulder,
        [[rn, zs], [rn, H - 0.012], [rn + lip, H - 0.011], [rn + lip, H - 0.006], [rn, H - 0.005], [rn, H], [0.0, H]],
    ])
    return _revolve(profile)


def _mug(rng: np.random.Generator) -> trimesh.Trimesh:
    """Mug (radius 3.5-5 cm, height 8-11 cm, wall 3-5 mm) with a torus-segment handle, one solid."""
    R, H = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.11)
    wall, base, c = rng.uniform(0.003, 0.005), rng.uniform(0.005, 0.008), 0.004
    outer = _revolve(np.concatenate([[[0.0, 0.0]], _arc(R - c, c, c, -np.pi / 2, 0.0, 5), [[R, H], [0.0, H]]]), max_seg=0.01)
    a = rng.uniform(0.26, 0.34) * H  # handle ring radius (centre line)
    m = rng.uniform(0.004, 0.006)  # handle tube radius
    handle = trimesh.creation.torus(major_radius=a, minor_radius=m, major_sections=40, minor_sections=12)
    handle.apply_scale([1.0, 1.0, 1.4])  # elliptical cross-section, wider across the handle
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # ring in the xz plane
    handle.apply_translation([R - wall / 2 + rng.uniform(0.35, 0.55) * a, 0.0, H * rng.uniform(0.5, 0.56)])
    cavity = _revolve(np.array([[0.0, base], [R - wall, base], [R - wall, H + 0.01], [0.0, H + 0.01]]), max_seg=0.01)
    solid = trimesh.boolean.union([outer, handle], engine="manifold")
    return trimesh.boolean.difference([solid, cavity], engine="manifold")


def _bowl(rng: np.random.Generator) -> trimesh.Trimesh:
    """Bowl (radius 6-11 cm, height 4-8 cm, wall 3-6 mm) on a foot ring, elliptic walls."""
    R, H = rng.uniform(0.06, 0.11), rng.uniform(0.04, 0.08)
    wall, base, foot = rng.uniform(0.003, 0.006), rng.uniform(0.004, 0.007), rng.uniform(0.003, 0.006)
    rf = rng.uniform(0.3, 0.45) * R
    Ri = R - wall
    phi_o = np.linspace(np.arcsin(rf / R), np.pi / 2, 14)
    outer = np.stack([R * np.sin(phi_o), foot + (H - foot) * (1 - np.cos(phi_o))], axis=1)
    phi_i = np.linspace(np.pi / 2, 0.0, 14)
    inner = np.stack([Ri * np.sin(phi_i), foot + base + (H - foot - base) * (1 - np.cos(phi_i))], axis=1)
    profile = np.concatenate([[[0.0, 0.0], [rf, 0.0]], outer, inner])
    return _revolve(profile)


def _plate(rng: np.random.Generator) -> trimesh.Trimesh:
    """Plate (radius 9-13 cm, height 1.5-2.5 cm, 3-4 mm thick) with a flat well and a sloped rim."""
    R, H = rng.uniform(0.09, 0.13), rng.uniform(0.015, 0.025)
    t, foot = rng.uniform(0.003, 0.004), 0.003
    rf, rw = rng.uniform(0.35, 0.45) * R, rng.uniform(0.6, 0.7) * R
    profile = np.array([
        [0.0, 0.0], [rf, 0.0], [rf, foot], [rw, foot], [R, H - t], [R, H],
        [R - t, H], [rw - 0.002, foot + t], [0.0, foot + t],
    ])
    return _revolve(profile, sections=64, max_seg=0.01)


def _banana(rng: np.random.Generator) -> trimesh.Trimesh:
    """Banana-like fruit: an elongated, tapered ellipsoid (12-22 cm long, 2.8-3.8 cm thick) bent in an arc."""
    L, r = rng.uniform(0.12, 0.22), rng.uniform(0.014, 0.019)
    bend = rng.uniform(0.6, 1.4)  # total arc angle, radians
    sphere = trimesh.creation.icosphere(subdivisions=3)
    p = sphere.vertices
    u = np.clip(p[:, 0], -1.0, 1.0)
    side = p[:, 1:]
    norm = np.linalg.norm(side, axis=1, keepdims=True)
    direction = np.divide(side, norm, out=np.zeros_like(side), where=norm > 1e-12)
    rho = r * (1.0 - u**2) ** 0.35 * (1.0 + 0.15 * u)  # fuller than an ellipsoid, slightly asymmetric
    x, yz = u * L / 2, direction * rho[:, None]
    Rb = L / bend  # bend radius of the centre line, concave side up
    theta = x / Rb
    z = yz[:, 1]
    v = np.stack([np.sin(theta) * (Rb - z), yz[:, 0], Rb - np.cos(theta) * (Rb - z)], axis=1)
    return trimesh.Trimesh(v, sphere.faces, process=False)


def _wedge(rng: np.random.Generator) -> trimesh.Trimesh:
    """Door-stop wedge: a right-triangle prism 8-15 cm long, 3-6 cm wide, 1.5-4 cm high."""
    L, W, h = rng.uniform(0.08, 0.15), rng.uniform(0.03, 0.06), rng.uniform(0.015, 0.04)
    pts = np.array([[x, y, z] for y in (-W / 2, W / 2) for x, z in ((-L / 2, 0), (L / 2, 0), (L / 2, h))])
    return _subdivide(trimesh.convex.convex_hull(pts), max_edge=0.012)


_MAKERS: dict[str, Callable[[np.random.Generator], trimesh.Trimesh]] = {
    "box": _box, "can": _can, "bottle": _bottle, "mug": _mug,
    "bowl": _bowl, "banana": _banana, "plate": _plate, "wedge": _wedge,
}
KINDS: tuple[str, ...] = tuple(_MAKERS)


def make_object(kind: str, rng: np.random.Generator) -> trimesh.Trimesh:
    """One random object of ``kind`` (metres, origin at the bottom centre, z up), drawn from ``rng``."""
    if kind not in _MAKERS:
        raise ValueError(f"unknown synthetic object kind {kind!r}; expected one of {list(KINDS)}")
    return _finalise(_MAKERS[kind](rng), kind)


def object_ids(n: int) -> list[str]:
    """Ids ``"000_box"``, ``"001_can"``, ... cycling through ``KINDS``."""
    return [f"{i:03d}_{KINDS[i % len(KINDS)]}" for i in range(n)]


def _object_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(index)])


def _make_by_id(object_id: str, seed: int) -> trimesh.Trimesh:
    match = re.fullmatch(r"(\d+)_(\w+)", object_id)
    if match is None or match.group(2) not in KINDS:
        raise KeyError(f"not a synthetic object id: {object_id!r}")
    return make_object(match.group(2), _object_rng(seed, int(match.group(1))))


def generate_objects(n: int, seed: int) -> dict[str, trimesh.Trimesh]:
    """``n`` objects keyed by id; object i depends only on (seed, i), so a larger n extends a smaller one."""
    return {oid: _make_by_id(oid, seed) for oid in object_ids(n)}


# ---------------------------------------------------------------------------------------------
# exact PLY cache


def write_ply_f64(path: str | Path, mesh: trimesh.Trimesh) -> None:
    """Binary little-endian PLY with float64 vertices and int32 faces, written atomically."""
    path = Path(path)
    v = np.ascontiguousarray(mesh.vertices, "<f8")
    f = np.ascontiguousarray(mesh.faces, "<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    faces = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"], faces["idx"] = 3, f
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".ply.tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(header + v.tobytes() + faces.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class SyntheticObjects:
    """Dataset of ``n`` lone synthetic objects (one scene without images per object), metres.

    Meshes are cached as float64 PLY under ``cache_dir/seed<seed>_n<n>/<object_id>.ply`` (``None``
    disables the disk cache); a missing file is regenerated, and reading it back is bit-exact."""

    def __init__(self, n: int = 12, seed: int = 0, cache_dir: str | Path | None = "data/cache/synthetic", name: str = "synthetic"):
        if n < 1:
            raise DatasetError(f"synthetic: n must be >= 1, got {n}")
        self.n, self.seed, self.name = int(n), int(seed), name
        self.ids = object_ids(self.n)
        self.cache_dir = None if cache_dir is None else Path(cache_dir) / f"seed{self.seed}_n{self.n}"
        self._meshes: dict[str, trimesh.Trimesh] = {}

    def scenes(self) -> Iterator[Scene]:
        for oid in self.ids:
            yield Scene(dataset=self.name, scene_id=None, objects=[ObjectRecord(oid)])

    def gt_mesh(self, object_id: str) -> trimesh.Trimesh:
        """Ground-truth mesh of ``object_id`` in its object frame, metres (a fresh copy each call)."""
        if object_id not in self._meshes:
            if object_id not in self.ids:
                raise KeyError(f"{self.name}: unknown object id {object_id!r} (have {self.ids[0]}..{self.ids[-1]})")
            path = None if self.cache_dir is None else self.cache_dir / f"{object_id}.ply"
            if path is not None and path.exists():
                mesh = load_mesh(path)
            else:
                mesh = _make_by_id(object_id, self.seed)
                if path is not None:  # read back, so a cached and a fresh mesh are the same object
                    write_ply_f64(path, mesh)
                    mesh = load_mesh(path)
            self._meshes[object_id] = mesh
        return self._meshes[object_id].copy()
