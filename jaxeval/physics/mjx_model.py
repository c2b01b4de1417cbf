"""Host side of the D3 simulation: mass model, one MuJoCo model per mesh, canonicalised padded MJX models.

Every object becomes a one-body MuJoCo model (free joint, one mesh geom, a ground plane at z = 0,
gravity -z). The body frame IS the object frame (body at the origin, identity orientation), so
``body_ipos`` is the centre of mass in object coordinates and the collision hull MJX builds
(``mesh_convex``, capped at ``maxhullvert`` by qhull) maps into the object frame through the geom pose.

Mass model (uniform density ``density`` kg/m^3; PROTOCOL.md 5.1):
- watertight, consistently wound meshes: MuJoCo's exact volume integrals (``inertia="exact"``); an
  inverted winding is flipped first (flag ``d3_mass_winding_flipped``);
- otherwise (open, inconsistently wound or several components): ``mass_fill="voxel"`` fills a voxel
  grid of ``voxel_resolution`` cells along the largest extent (surface voxels plus enclosed cavities
  filled, ``trimesh`` ``VoxelGrid.fill``) and uses the filled voxels' mass, centre and inertia as an
  explicit inertial (flag ``d3_mass_voxel_fill``); an open mesh whose hole leaks into the interior
  therefore counts as a shell of voxel thickness (documented, flagged). ``mass_fill="hull"`` uses
  the solid convex hull instead (flag ``d3_mass_convex_hull``).
The collision shape is always the (capped) convex hull of the mesh vertices, as MJX collides meshes.

Batching many meshes in one compiled kernel (MJX_NOTES.md): MJX ``Model`` fields typed as numpy
arrays or ints are static pytree metadata hashed by content, so every distinct mesh would recompile.
``canonical_leaves`` therefore flattens each object's MJX model, pads its hull arrays
(``mesh_convex``: vertices to ``maxhullvert`` by repeating vertex 0, which leaves every support
query and the plane-contact manifold unchanged; faces, polygons and edges by repeating the last
entry) and rebuilds it on the static metadata of ONE fixed template model (``template``). The only
metadata that differs between objects are mesh arrays used by ``put_model`` alone (``mesh_vert``,
``mesh_face``, ``mesh_graph``, ...); ``STATIC_FIELDS_ALLOWED_TO_DIFFER`` names them and a test checks
that no other field differs when the pins move.
"""
from __future__ import annotations

import dataclasses
import functools
import threading
from typing import Sequence

import numpy as np
import trimesh

from ..geometry.rotations import quat_to_matrix

_MJX_LOCK = threading.Lock()

SOLVERS = ("newton", "cg")
MASS_FILLS = ("voxel", "hull")
MAX_POLY_VERTS = 20  # mujoco.mjx._src.mesh._MAX_HULL_FACE_VERTICES

# Static (metadata) Model fields that legitimately differ between our per-object models; every one is
# read only by put_model (mesh processing) or by height-field collisions, never by mjx.step here.
STATIC_FIELDS_ALLOWED_TO_DIFFER = frozenset({
    "nmeshvert", "nmeshface", "nmeshgraph", "nmeshnormal", "nmeshpoly", "nmeshpolyvert", "nmeshpolymap",
    "mesh_vert", "mesh_normal", "mesh_face", "mesh_graph", "mesh_pos", "mesh_quat", "mesh_vertnum",
    "mesh_facenum", "mesh_graphadr", "mesh_normalnum", "mesh_polynum", "mesh_polyadr", "mesh_polyvertadr",
    "mesh_polyvertnum", "mesh_polyvert", "mesh_polymapadr", "mesh_polymapnum", "mesh_polymap",
    "mesh_bvhadr", "mesh_bvhnum", "mesh_octadr", "mesh_octnum", "mesh_faceadr", "mesh_normaladr",
    "body_simple", "body_sameframe", "geom_sameframe", "dof_simplenum", "signature",
    "_impl.geom_rbound_hfield",
})


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulation and mass-model constants (hashable: part of jit static arguments)."""

    timestep: float = 0.005  # s
    duration: float = 2.0  # s simulated per rollout
    solver: str = "newton"  # newton | cg
    iterations: int = 4  # never 1 (MJX_NOTES: unstable with warmstart)
    ls_iterations: int = 8
    friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)  # sliding, torsional, rolling
    condim: int = 3
    density: float = 1000.0  # kg/m^3, uniform
    maxhullvert: int = 64  # qhull cap on the collision hull (MJX cost grows with hull vertices)
    mass_fill: str = "voxel"  # voxel | hull, for meshes that are not watertight
    voxel_resolution: int = 64  # voxels along the largest extent for mass_fill=voxel

    def __post_init__(self):
        problems = []
        if not 0 < self.timestep <= 0.05:
            problems.append(f"timestep={self.timestep} must be in (0, 0.05] s")
        if not 0 < self.duration <= 60:
            problems.append(f"duration={self.duration} must be in (0, 60] s")
        if self.solver not in SOLVERS:
            problems.append(f"solver={self.solver!r} must be one of {SOLVERS}")
        if self.iterations < 2:
            problems.append(f"iterations={self.iterations} must be >= 2 (1 is unstable with warmstart)")
        if self.ls_iterations < 1:
            problems.append("ls_iterations must be >= 1")
        if len(self.friction) != 3 or self.friction[0] <= 0 or min(self.friction) < 0:
            problems.append(f"friction={list(self.friction)} must be [sliding > 0, torsional >= 0, rolling >= 0]")
        if self.condim not in (1, 3, 4, 6):
            problems.append(f"condim={self.condim} must be 1, 3, 4 or 6")
        if not self.density > 0:
            problems.append("density must be > 0")
        if not 8 <= self.maxhullvert <= 512:
            problems.append("maxhullvert must be in [8, 512]")
        if self.mass_fill not in MASS_FILLS:
            problems.append(f"mass_fill={self.mass_fill!r} must be one of {MASS_FILLS}")
        if not 8 <= self.voxel_resolution <= 512:
            problems.append("voxel_resolution must be in [8, 512]")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.timestep))

    @property
    def pad_sizes(self) -> dict[str, int]:
        """Fixed hull array sizes: vertices, faces (<= 2V - 4), polygon vertices, edges (<= 3V - 6)."""
        v = int(self.maxhullvert)
        return {"vert": v, "face": 2 * v - 4, "poly": MAX_POLY_VERTS, "edge": 3 * v - 6}


@dataclasses.dataclass
class MassModel:
    """Mass properties in the object frame (kg, m, kg m^2) and how they were obtained."""

    mesh: trimesh.Trimesh  # the mesh handed to MuJoCo (winding possibly flipped)
    explicit: bool  # True: mass/com/inertia below are given to MuJoCo explicitly
    mass: float | None = None
    com: np.ndarray | None = None
    inertia: np.ndarray | None = None  # [3, 3] about the COM, object axes
    flags: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ObjectModel:
    """One object ready for simulation (host numpy). ``status != "ok"``: nothing else is meaningful."""

    status: str
    reason: str = ""
    flags: list[str] = dataclasses.field(default_factory=list)
    leaves: list[np.ndarray] | None = None  # flattened canonical MJX model leaves (padded)
    hull_vertices: np.ndarray | None = None  # [nv, 3] object frame, the vertices MJX collides
    facet_normals: np.ndarray | None = None  # [nf, 3] outward, object frame (MJX merged faces)
    facet_offsets: np.ndarray | None = None  # [nf] n . x <= offset inside
    com: np.ndarray | None = None  # [3] object frame (MuJoCo body_ipos)
    mass: float = float("nan")
    geom_pos: np.ndarray | None = None  # [3] mesh frame -> object frame
    geom_mat: np.ndarray | None = None  # [3, 3]


def _solid_ok(mesh: trimesh.Trimesh) -> bool:
    return bool(mesh.is_watertight and mesh.is_winding_consistent)


def voxel_mass(mesh: trimesh.Trimesh, density: float, resolution: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre [3] and inertia [3, 3] (about the centre) of the filled voxelisation of ``mesh``."""
    extent = float(np.max(np.ptp(np.asarray(mesh.vertices), axis=0)))
    pitch = extent / float(resolution)
    vg = mesh.voxelized(pitch).fill()
    pts = np.asarray(vg.points, np.float64)
    if len(pts) == 0:
        raise ValueError("voxel fill is empty")
    m_vox = density * pitch ** 3
    mass = m_vox * len(pts)
    com = pts.mean(0)
    r = pts - com
    inertia = m_vox * (np.sum(r * r) * np.eye(3) - r.T @ r) + mass * pitch ** 2 / 6.0 * np.eye(3)
    return float(mass), com, inertia


def mass_model(mesh: trimesh.Trimesh, cfg: SimConfig) -> MassModel:
    """Decide how MuJoCo gets this mesh's mass properties (see the module docstring)."""
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), process=False)
    n_comp = int(mesh.body_count)
    if _solid_ok(mesh) and n_comp == 1:
        flags = []
        if mesh.volume < 0:
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)
            flags.append("d3_mass_winding_flipped")
        return MassModel(mesh, explicit=False, flags=flags)
    flags = ["d3_mass_not_watertight" if not _solid_ok(mesh) else f"d3_mass_components_{n_comp}"]
    if cfg.mass_fill == "voxel":
        try:
            mass, com, inertia = voxel_mass(mesh, cfg.density, cfg.voxel_resolution)
            return MassModel(mesh, True, mass, com, inertia, flags + ["d3_mass_voxel_fill"])
        except Exception:  # voxelisation can fail on degenerate input: fall back to the hull
            flags.append("d3_mass_voxel_failed")
    hull = mesh.convex_hull
    mp = hull.mass_properties
    mass = float(mp.volume) * cfg.density
    inertia = np.asarray(mp.inertia, np.float64) * cfg.density
    return MassModel(mesh, True, mass, np.asarray(mp.center_mass, np.float64), inertia, flags + ["d3_mass_convex_hull"])


def _set_options(spec, cfg: SimConfig) -> None:
    import mujoco

    spec.option.timestep = cfg.timestep
    spec.option.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[cfg.solver]
    spec.option.iterations = cfg.iterations
    spec.option.ls_iterations = cfg.ls_iterations
    spec.option.gravity = [0.0, 0.0, -9.81]


def build_mjmodel(mm: MassModel, cfg: SimConfig):
    """MuJoCo model: ground plane (z = 0) + one free body whose frame is the object frame."""
    import mujoco

    spec = mujoco.MjSpec()
    _set_options(spec, cfg)
    me = spec.add_mesh()
    me.name = "obj"
    me.uservert = np.asarray(mm.mesh.vertices, np.float64).ravel()
    me.userface = np.asarray(mm.mesh.faces, np.int32).ravel()
    me.maxhullvert = int(cfg.maxhullvert)
    me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX if mm.explicit else mujoco.mjtMeshInertia.mjMESH_INERTIA_EXACT
    floor = spec.worldbody.add_geom()
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [0.0, 0.0, 1.0]
    floor.friction = list(cfg.friction)
    floor.condim = cfg.condim
    body = spec.worldbody.add_body()
    body.name = "obj"
    body.add_freejoint()
    if mm.explicit:
        body.explicitinertial = True
        body.mass = float(mm.mass)
        body.ipos = [float(x) for x in mm.com]
        I = mm.inertia  # noqa: E741
        body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    geom = body.add_geom()
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = "obj"
    geom.density = cfg.density
    geom.friction = list(cfg.friction)
    geom.condim = cfg.condim
    return spec.compile()


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    return quat_to_matrix(np.asarray(q, np.float64))


def _pad_rows(a: np.ndarray, n: int, what: str) -> np.ndarray:
    if len(a) > n:
        raise ValueError(f"hull {what}: {len(a)} entries exceed the fixed size {n}")
    if len(a) == n:
        return a
    return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)], axis=0)


def pad_convex(c, cfg: SimConfig):
    """Pad one ``mjx ConvexMesh`` to the fixed sizes of ``cfg.pad_sizes`` (numpy leaves)."""
    from mujoco.mjx._src.types import ConvexMesh

    ps = cfg.pad_sizes
    vert = np.asarray(c.vert, np.float32)
    vert = np.concatenate([vert, np.repeat(vert[:1], ps["vert"] - len(vert), axis=0)]) if len(vert) < ps["vert"] else vert
    if len(vert) > ps["vert"]:
        raise ValueError(f"hull has {len(vert)} vertices > maxhullvert {ps['vert']}")
    face = np.asarray(c.face, np.float32)  # [nf, npoly, 3]
    if face.shape[1] < ps["poly"]:
        face = np.concatenate([face, np.repeat(face[:, -1:], ps["poly"] - face.shape[1], axis=1)], axis=1)
    face = _pad_rows(face, ps["face"], "faces")
    normal = _pad_rows(np.asarray(c.face_normal, np.float32), ps["face"], "face normals")
    edge = _pad_rows(np.asarray(c.edge).astype(np.asarray(c.edge).dtype), ps["edge"], "edges")
    efn = _pad_rows(np.asarray(c.edge_face_normal, np.float32), ps["edge"], "edge normals")
    return ConvexMesh(vert, face, normal, edge, efn)


# Static fields that describe the sparsity of the joint-space inertia matrix. ``mjx.step`` reads them
# (``support.make_m`` masks M to this pattern even for dense M), so the template must carry the FULL
# pattern of a free body; an object whose own pattern is sparser (a "simple" body, e.g. an
# axis-aligned box with its centre of mass at the frame origin) is then still exact, because its
# missing entries are zeros. ``template`` checks that the template pattern is the full one.
SPARSITY_FIELDS = frozenset({"nC", "M_rowadr", "M_rownnz", "M_colind"})


def _template_mesh() -> trimesh.Trimesh:
    """The fixed template shape: a box under a generic rotation and offset, so its body is not
    "simple" (MJX_NOTES: a simple body changes the sparsity fields and breaks batching)."""
    from scipy.spatial.transform import Rotation

    box = trimesh.creation.box((0.05, 0.04, 0.03))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.7]).as_matrix()
    T[:3, 3] = [0.011, -0.007, 0.013]
    return box.apply_transform(T)


@functools.lru_cache(maxsize=8)
def template(cfg: SimConfig):
    """(treedef, leaf shapes, a device MJX template model) shared by every canonical model of ``cfg``."""
    import jax
    from mujoco import mjx

    mj = build_mjmodel(mass_model(_template_mesh(), cfg), cfg)
    nv = mj.nv
    if int(mj.body_simple[1]) != 0 or int(mj.nC) != nv * (nv + 1) // 2:
        raise RuntimeError(f"D3 template body is simple or sparse (body_simple={mj.body_simple[1]}, nC={mj.nC}): "
                           "canonical models would drop inertia couplings")
    with _MJX_LOCK:
        mx = mjx.put_model(mj)
    mx = mx.replace(_impl=mx._impl.replace(mesh_convex=(pad_convex(mx._impl.mesh_convex[0], cfg),)))
    leaves, treedef = jax.tree_util.tree_flatten(mx)
    shapes = [np.shape(x) for x in leaves]
    return treedef, shapes, jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])


@functools.lru_cache(maxsize=8)
def _leaf_sources(cfg: SimConfig) -> tuple:
    """Per template leaf: (source path, dtype, shape); the path names the MjModel attribute it comes from."""
    import jax

    _, _, tmpl = template(cfg)
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tmpl)[0]:
        keys = tuple(getattr(k, "name", getattr(k, "idx", None)) for k in path)
        out.append((keys, np.dtype(leaf.dtype), tuple(leaf.shape)))
    return tuple(out)


def _check_convex(convex) -> None:
    """MJX normalises zero-area hull faces to NaN normals (a silent NaN in every contact): refuse them."""
    if not (np.all(np.isfinite(np.asarray(convex.face_normal))) and np.all(np.isfinite(np.asarray(convex.edge_face_normal)))):
        raise ValueError("MJX hull has zero-area faces (non-finite face normals)")


def read_leaves(mj, sources, hull_of) -> list[np.ndarray]:
    """Model leaves in a template's order, read straight from the MjModel ``mj``: ``sources`` are the
    template's (keys, dtype, shape); a ``_impl.mesh_convex`` leaf comes from ``hull_of(keys)``, the
    padded hull (``pad_convex``) of that mesh."""
    leaves = []
    for keys, dtype, shape in sources:
        if keys[0] == "_impl" and keys[1] == "mesh_convex":
            v = getattr(hull_of(keys), keys[3])
        elif keys[0] in ("opt", "stat"):
            v = getattr(getattr(mj, keys[0]), keys[-1])
        elif len(keys) == 1:
            v = getattr(mj, keys[0])
        else:
            raise KeyError(keys)
        v = np.asarray(v)
        if v.size != int(np.prod(shape)):
            raise ValueError(f"leaf {keys}: {v.shape} does not fit the template's {shape}")
        leaves.append(v.reshape(shape).astype(dtype, copy=False))
    return leaves


def fast_leaves(mj, cfg: SimConfig) -> tuple[list[np.ndarray], object]:
    """``canonical_leaves`` without ``put_model``'s per-shape device transfers: every leaf read
    straight from the MjModel (what put_model copies) plus MJX's own hull processing
    (``mujoco.mjx._src.mesh.convex``). ``tests/test_physics.py`` checks it equals put_model leaf by leaf."""
    from mujoco.mjx._src import mesh as mjx_mesh
    from mujoco.mjx._src.types import ConvexMesh

    convex = mjx_mesh.convex(mj, 0)
    convex = ConvexMesh(*[np.asarray(getattr(convex, f)) for f in ("vert", "face", "face_normal", "edge", "edge_face_normal")])
    _check_convex(convex)
    padded = pad_convex(convex, cfg)
    leaves = read_leaves(mj, _leaf_sources(cfg), lambda keys: padded)
    return leaves, convex


def canonical_leaves(mj, cfg: SimConfig) -> tuple[list[np.ndarray], object]:
    """Flattened MJX model leaves of ``mj`` with padded hull arrays, in the template's leaf order;
    also the unpadded ``ConvexMesh`` MJX built (vertices in the mesh frame)."""
    import jax
    from mujoco import mjx

    with _MJX_LOCK:  # put_model runs trimesh/numpy on the host; one at a time keeps memory flat
        mx = mjx.put_model(mj)
    convex = mx._impl.mesh_convex[0]
    _check_convex(convex)
    mx = mx.replace(_impl=mx._impl.replace(mesh_convex=(pad_convex(convex, cfg),)))
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(mx)]
    _, shapes, _ = template(cfg)
    if len(leaves) != len(shapes) or any(np.shape(a) != s for a, s in zip(leaves, shapes)):
        bad = [(i, np.shape(a), s) for i, (a, s) in enumerate(zip(leaves, shapes)) if np.shape(a) != s]
        raise RuntimeError(f"canonical MJX model leaves do not match the template: {bad[:4]}")
    return leaves, convex


def hull_planes(vert: np.ndarray, pos: np.ndarray, mat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hull vertices [V, 3], outward unit facet normals [F, 3] and offsets [F] in the object frame,
    from the vertices MJX collides (mesh frame) and the geom pose (``x_obj = pos + mat @ x_mesh``).

    The planes are the exact triangles of the convex hull of those vertices (qhull): MJX's merged
    polygons carry a normal from their first three vertices, up to ~2 degrees off on a slightly
    curved scanned face, while the plane contact only sees the vertices' support function.
    Coplanar triangles are merged later (``hull.candidates``)."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vert, np.float64) @ mat.T + pos
    eq = ConvexHull(v).equations  # n . x + c <= 0 inside, n unit
    n = eq[:, :3] / np.linalg.norm(eq[:, :3], axis=1, keepdims=True)
    d = np.max(v @ n.T, axis=0)
    return v, n, d


def corner_points(points: np.ndarray, rel_tol: float = 1e-7) -> np.ndarray:
    """The hull vertices of ``points [n, 3]`` that are corners: vertices lying on a hull edge or face
    (removing one leaves the hull volume within ``rel_tol``) are dropped one at a time. Meant for
    MuJoCo's capped hull (<= maxhullvert points; O(n^2) qhull calls)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(np.unique(np.asarray(points, np.float64), axis=0))
    p, vol = hull.points[hull.vertices], hull.volume
    i = 0
    while i < len(p) and len(p) > 4:
        q = np.delete(p, i, axis=0)
        if ConvexHull(q).volume >= vol * (1.0 - rel_tol):
            p = q  # not a corner: drop it and test the same index again
        else:
            i += 1
    return p


def _clean_hull_model(mm: MassModel, mj, cfg: SimConfig):
    """Fallback model with the same collision hull and mass: the mesh handed to MuJoCo is the hull
    of MuJoCo's own hull vertices without the non-corner ones (``corner_points``, object frame), the
    mass properties are explicit (those MuJoCo computed for the original mesh). Flag
    ``d3_hull_cleaned``."""
    pos, mat = np.asarray(mj.geom_pos[1], np.float64), _quat_to_mat(mj.geom_quat[1])
    graph = mj.mesh_graph[mj.mesh_graphadr[0]:]
    nv = int(graph[0])
    hull_ids = graph[2 + nv:2 + 2 * nv]
    pts = corner_points(np.asarray(mj.mesh_vert[mj.mesh_vertadr[0] + hull_ids], np.float64) @ mat.T + pos)
    hull = trimesh.convex.convex_hull(pts)
    R = _quat_to_mat(mj.body_iquat[1])  # principal axes of the body inertia, in the body (= object) frame
    inertia = R @ np.diag(np.asarray(mj.body_inertia[1], np.float64)) @ R.T
    mm2 = MassModel(hull, True, float(mj.body_mass[1]), np.asarray(mj.body_ipos[1], np.float64).copy(), inertia,
                    mm.flags + ["d3_hull_cleaned"])
    return mm2, build_mjmodel(mm2, cfg)


def build_object(mesh: trimesh.Trimesh, cfg: SimConfig, fast: bool = True) -> ObjectModel:
    """Mesh in its object frame (metres) -> ``ObjectModel``; never raises (status says why).
    ``fast=False`` goes through ``mjx.put_model`` (slower: device transfers per new hull shape)."""
    v = np.asarray(mesh.vertices, np.float64)
    if len(v) < 4 or len(mesh.faces) < 4:
        return ObjectModel("degenerate", "fewer than 4 vertices or faces")
    if not np.all(np.isfinite(v)):
        return ObjectModel("degenerate", "non-finite vertices")
    try:
        mm = mass_model(mesh, cfg)
    except Exception as exc:  # noqa: BLE001 - report, never crash
        return ObjectModel("mass_failed", f"{type(exc).__name__}: {exc}")
    try:
        mj = build_mjmodel(mm, cfg)
    except Exception as exc:  # noqa: BLE001 - MuJoCo compile errors (coplanar, negative volume, ...)
        msg = str(exc).replace("\n", " ")
        status = "degenerate" if "convex hull" in msg or "coplanar" in msg else "mujoco_failed"
        return ObjectModel(status, msg[:300], mm.flags)
    def leaves_of(model):
        return fast_leaves(model, cfg) if fast else canonical_leaves(model, cfg)

    try:
        leaves, convex = leaves_of(mj)
    except Exception as exc:  # noqa: BLE001
        # MJX's hull processing (qhull on each merged face) fails on zero-area hull facets, e.g. a
        # straight sharp edge whose many vertices MuJoCo's hull keeps: retry on the hull without them
        try:
            mm, mj = _clean_hull_model(mm, mj, cfg)
            leaves, convex = leaves_of(mj)
        except Exception:  # noqa: BLE001
            return ObjectModel("mjx_failed", f"{type(exc).__name__}: {exc}"[:300], mm.flags)
    pos = np.asarray(mj.geom_pos[1], np.float64)
    mat = _quat_to_mat(mj.geom_quat[1])
    try:
        hv, hn, hd = hull_planes(np.asarray(convex.vert), pos, mat)
    except Exception as exc:  # noqa: BLE001 - flat hull
        return ObjectModel("degenerate", f"hull: {type(exc).__name__}: {exc}"[:300], mm.flags)
    return ObjectModel("ok", "", mm.flags, leaves, hv, hn, hd, np.asarray(mj.body_ipos[1], np.float64).copy(),
                       float(mj.body_mass[1]), pos, mat)


def model_chunks(obj_index: np.ndarray, qpos0: np.ndarray, chunk: int, models_per_chunk: int):
    """Fixed-size launches over items that each use one of several canonical models: consecutive
    slices of ``chunk`` items, split in halves until a slice uses at most ``models_per_chunk``
    distinct models. Yields (items [k], distinct models [u], local model index [chunk] int32, qpos
    [chunk, nq] padded by repeating the first item)."""
    n = len(obj_index)
    work = [np.arange(s, min(s + chunk, n)) for s in range(0, n, chunk)]
    while work:
        sl = work.pop(0)
        uniq, local = np.unique(obj_index[sl], return_inverse=True)
        if len(uniq) > models_per_chunk:
            half = len(sl) // 2
            work[:0] = [sl[:half], sl[half:]]
            continue
        idx = np.zeros(chunk, np.int32)
        idx[:len(sl)] = local
        q = np.repeat(qpos0[sl[:1]], chunk, axis=0)
        q[:len(sl)] = qpos0[sl]
        yield sl, uniq, idx, q


def stack_leaves(objs: Sequence[ObjectModel], n: int) -> list[np.ndarray]:
    """Host: stack the leaves of ``objs`` into [n, ...] arrays (slots beyond len(objs) repeat objs[0])."""
    items = list(objs) + [objs[0]] * (n - len(objs))
    return [np.stack([o.leaves[i] for o in items]) for i in range(len(items[0].leaves))]
