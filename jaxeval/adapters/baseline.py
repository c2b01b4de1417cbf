"""A real, weight-free RGB-D reconstructor: each object's masked depth lifted to a closed solid.

``DepthExtrusion`` is an adapter like any user model (``jaxeval.adapters.protocol``): it gets one
``View`` (depth, instance masks, K; the RGB is not used) and returns one mesh per object with its
object-to-camera pose. Per object (host numpy + scipy; the back-projection and the table RANSAC are
jitted JAX kernels):

1. **Visible surface.** The object's mask (eroded by ``erode_px`` to drop mixed boundary pixels)
   with a depth reading is subsampled on a regular pixel grid (stride ``s``, the smallest with at
   most ``max_pixels`` pixels); pixels are lifted to camera-frame points (``geometry.render.backproject``).
   Each grid cell becomes two triangles (one if a corner is missing), wound so normals face the
   camera; a triangle is dropped at a depth discontinuity (an edge whose depth jump exceeds
   ``jump_m`` x ``s``). Connected pieces with under ``min_component`` of the largest piece's faces
   (mask bleed onto the background) are dropped; vertices where pieces touch at a corner only are
   split, so the surface is an edge-manifold sheet.
2. **Completion rule.** The table plane is fitted by RANSAC on the depth outside all masks
   (``geometry.plane.fit_table_plane``: "up" is its normal). The object is assumed mirror-symmetric
   about the vertical plane that faces the camera, half the object's visible horizontal width
   behind its nearest visible point (exact for upright solids of revolution; boxes come out as deep
   as they are wide), and to stand on the table. Let ``H`` be the convex hull of the visible points,
   their mirror images and the vertical projections of both onto the table. Every grid pixel's view
   ray is extruded from the observed surface to where it leaves ``H`` (at least ``min_thickness_m``
   behind the surface). The solid is the visible sheet, the back sheet at the exit depths and the
   side walls along the sheet's boundary, swept along the view rays.
3. **Output.** A closed, consistently wound, edge-manifold solid (every edge in exactly two faces)
   with positive volume: a ray-swept sheet cannot intersect itself, since every point lies on a
   distinct (ray, depth). It is expressed in its own frame (camera axes, origin at the visible
   points' centroid) with ``pose_cam`` the translation to the camera frame.

Limits: concavities facing away from the camera are filled (the back follows a convex hull, like the
``convex_hull`` probe); objects whose depth is missing (black, shiny, transparent) or whose mask is
smaller than ``min_pixels`` pixels are not reconstructed (absent, so rows read ``missing_recon``); a
heavily occluded object is completed from its visible part only; without a table plane (no
background depth) no table projection is used and "up" is the image's up direction.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError

from .protocol import Reconstruction, View


@dataclasses.dataclass
class DepthExtrusion:
    """The built-in baseline (see the module docstring). Lengths in metres."""

    max_pixels: int = 3000          # grid pixels per object (sets the stride)
    erode_px: int = 1               # mask erosion before lifting
    jump_m: float = 0.01            # depth-discontinuity threshold per pixel of stride
    min_component: float = 0.1      # pieces smaller than this share of the largest are dropped
    min_pixels: int = 30            # smaller masks are not reconstructed
    min_thickness_m: float = 0.002  # the back is at least this far behind the visible surface
    mirror: bool = True             # mirror completion about the vertical plane facing the camera
    table: bool = True              # extrude to the table plane (RANSAC on the background depth)
    seed: int = 0                   # RANSAC seed

    name = "baseline"

    def __call__(self, view: View) -> Reconstruction:
        if view.depth is None or view.labels is None:
            raise ValueError("the depth-extrusion baseline needs a depth image and instance masks")
        from ..geometry.render import backproject

        depth = np.where(np.isfinite(view.depth), view.depth, 0).astype(np.float32)
        h, w = depth.shape
        points = np.asarray(backproject(depth, np.asarray(view.K, np.float32))[0]).reshape(h, w, 3).astype(np.float64)
        up, table = self.table_plane(view, depth)
        meshes, poses = {}, {}
        for i, oid in enumerate(view.object_ids):
            got = self.object_solid(view, depth, points, i, up, table)
            if got is None:
                continue
            v, f = got
            c = v.mean(axis=0)
            meshes[oid] = trimesh.Trimesh(v - c, f, process=False)
            T = np.eye(4)
            T[:3, 3] = c
            poses[oid] = T
        return Reconstruction(meshes, poses)

    # ------------------------------------------------------------------ scene level
    def table_plane(self, view: View, depth: np.ndarray) -> tuple[np.ndarray, float | None]:
        """(up [3] unit camera frame, offset with ``up . x = offset`` on the table, or None)."""
        if self.table:
            from ..geometry.plane import fit_table_plane

            r = fit_table_plane(depth, view.labels, view.K, seed=self.seed)
            if r["status"] == "ok":
                return np.asarray(r["up_cam"], np.float64), float(r["offset"])
        return np.array([0.0, -1.0, 0.0]), None

    # ------------------------------------------------------------------ object level
    def object_solid(self, view: View, depth: np.ndarray, points: np.ndarray, i: int, up: np.ndarray,
                     table: float | None) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices [V, 3] camera frame, faces [F, 3]) of object ``i``'s solid, or None."""
        mask = (view.labels == i + 1) & (depth > 0)
        if self.erode_px > 0:
            eroded = ndimage.binary_erosion(mask, iterations=int(self.erode_px))
            mask = eroded if eroded.sum() >= self.min_pixels else mask
        n_px = int(mask.sum())
        if n_px < self.min_pixels:
            return None
        s = max(1, math.ceil(math.sqrt(n_px / self.max_pixels)))
        rows, cols = np.nonzero(mask)
        r0, c0 = rows.min(), cols.min()
        sub = mask[r0::s, c0::s]
        z = depth[r0::s, c0::s]
        pts = points[r0::s, c0::s]
        front = grid_sheet(sub, z, self.jump_m * s, self.min_component)
        if front is None:
            return None
        idx, faces = front  # idx: [V] flat indices into the sub-grid; faces [F, 3] into idx
        v_front = pts.reshape(-1, 3)[idx]
        hull_pts = self.completion_points(v_front, up, table)
        z_back = ray_exit_depth(v_front, hull_pts)
        z_f = v_front[:, 2]
        z_back = np.maximum(np.where(np.isfinite(z_back), z_back, z_f), z_f + self.min_thickness_m)
        v_back = v_front * (z_back / z_f)[:, None]
        return sweep_solid(v_front, v_back, faces)

    def completion_points(self, v: np.ndarray, up: np.ndarray, table: float | None) -> np.ndarray:
        """The visible points, their mirror images about the vertical plane facing the camera, and
        the vertical projections of both onto the table plane (when there is one): [M, 3]."""
        out = [v]
        centre = v.mean(axis=0)
        fwd = centre - np.dot(centre, up) * up  # horizontal component of the view direction
        if self.mirror and np.linalg.norm(fwd) > 0.2 * np.linalg.norm(centre):
            n = fwd / np.linalg.norm(fwd)
            lateral = np.cross(up, n)
            width = np.ptp(v @ lateral)
            plane = (v @ n).min() + 0.5 * width
            out.append(v + 2.0 * (plane - v @ n)[:, None] * n)
        allp = np.concatenate(out)
        if table is not None:
            height = allp @ up - table
            above = height > 0
            out.append(allp[above] - height[above, None] * up)
        return np.concatenate(out)


# ----------------------------------------------------------------------------- mesh kernels (host)

def _edge_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edges of ``faces [F, 3]``: (face [3F], corner [3F], twin [3F] half-edge index or -1).
    Requires every undirected edge to be in at most two faces (true for grid sheets)."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b).astype(np.int64) * (int(faces.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    twin = np.full(len(a), -1, np.int64)
    twin[order[same]] = order[same + 1]
    twin[order[same + 1]] = order[same]
    he = np.arange(len(a))
    return he // 3, he % 3, twin


def grid_sheet(valid: np.ndarray, z: np.ndarray, jump: float, min_component: float
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangulate a grid of depth pixels: ``valid [h, w]`` bool, ``z [h, w]`` metres, ``jump``
    metres. Returns (grid indices [V] (flat, into [h, w]), faces [F, 3] into them) of an
    edge-manifold sheet whose normals face the camera (corner-only contacts split), or None."""
    h, w = valid.shape
    if h < 2 or w < 2:
        return None
    gid = np.arange(h * w).reshape(h, w)
    a, b, c, d = gid[:-1, :-1], gid[:-1, 1:], gid[1:, :-1], gid[1:, 1:]  # a b / c d
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    full = va & vb & vc & vd
    cands = [  # (corners, present) with camera-facing winding (u right, v down, z forward)
        (np.stack([a, c, b], -1), full | (va & vb & vc & ~vd)),
        (np.stack([b, c, d], -1), full | (vb & vc & vd & ~va)),
        (np.stack([a, c, d], -1), va & vc & vd & ~vb),
        (np.stack([a, d, b], -1), va & vb & vd & ~vc),
    ]
    faces = np.concatenate([t[m] for t, m in cands]).reshape(-1, 3)
    if len(faces) == 0:
        return None
    zf = z.reshape(-1)[faces]
    dz = np.abs(zf - zf[:, [1, 2, 0]]).max(axis=1)
    faces = faces[dz <= jump]
    if len(faces) == 0:
        return None
    # connected pieces (through shared edges); drop the small ones
    fi, _, twin = _edge_pairs(faces)
    has = twin >= 0
    n = len(faces)
    graph = coo_matrix((np.ones(int(has.sum())), (fi[has], twin[has] // 3)), shape=(n, n))
    n_comp, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp, minlength=n_comp)
    faces = faces[sizes[comp] >= max(2, min_component * sizes.max())]
    if len(faces) == 0:
        return None
    # split vertices shared by pieces that touch only at a corner: corners are the same vertex
    # exactly when linked through a chain of shared edges around it
    fi, ci, twin = _edge_pairs(faces)
    n_corner = 3 * len(faces)
    he = np.flatnonzero(twin >= 0)
    tw = twin[he]
    # half-edge he = (v0 -> v1) at corners (f, c) and (f, c+1); its twin runs v1 -> v0
    f0, c0 = fi[he], ci[he]
    g0, k0 = fi[tw], ci[tw]
    src = np.concatenate([f0 * 3 + c0, f0 * 3 + (c0 + 1) % 3])
    dst = np.concatenate([g0 * 3 + (k0 + 1) % 3, g0 * 3 + k0])
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n_corner, n_corner))
    _, corner_vertex = connected_components(graph, directed=False)
    original = np.zeros(corner_vertex.max() + 1, np.int64)
    original[corner_vertex] = faces.reshape(-1)
    return original, corner_vertex.reshape(-1, 3).astype(np.int64)


def ray_exit_depth(v: np.ndarray, hull_points: np.ndarray) -> np.ndarray:
    """Depth z [V] at which the camera ray through each point of ``v [V, 3]`` (camera frame) leaves
    the convex hull of ``hull_points [M, 3]``; NaN where the ray does not leave it ahead of the point
    or the hull is degenerate."""
    try:
        hull = ConvexHull(hull_points)
    except (QhullError, ValueError):
        return np.full(len(v), np.nan)
    n, off = hull.equations[:, :3], hull.equations[:, 3]  # n . x + off <= 0 inside
    rays = v / v[:, 2:3]  # [V, 3] with z = 1: x = t * ray, t = depth
    nr = rays @ n.T  # [V, P]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(nr > 1e-12, -off[None, :] / nr, np.inf)
    exit_t = t.min(axis=1)
    return np.where(np.isfinite(exit_t) & (exit_t >= v[:, 2] - 1e-9), exit_t, np.nan)


def sweep_solid(front: np.ndarray, back: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Close a camera-facing sheet: ``front [V, 3]``, ``back [V, 3]`` (each front vertex pushed along
    its view ray), ``faces [F, 3]`` -> (vertices [2V, 3], faces) of the swept solid: front faces,
    reversed back faces, and two wall triangles per boundary edge. Outward normals."""
    nv = len(front)
    fi, ci, twin = _edge_pairs(faces)
    bnd = twin < 0
    a = faces[fi[bnd], ci[bnd]]
    b = faces[fi[bnd], (ci[bnd] + 1) % 3]
    walls = np.concatenate([np.stack([b, a, a + nv], -1), np.stack([b, a + nv, b + nv], -1)])
    back_faces = faces[:, ::-1] + nv
    return np.concatenate([front, back]), np.concatenate([faces, back_faces, walls]).astype(np.int64)


def baseline(view: View) -> Reconstruction:
    """The baseline with its default settings, as a plain function (``model.target`` form)."""
    return DepthExtrusion()(view)
