"""A z-buffer rasteriser over padded mesh batches: depth, instance-id and face-id images.

Pinhole camera, OpenCV convention (x right, y down, z forward), pixel (u, v) has its centre at integer
coordinates ``(u, v)`` so ``u = fx x / z + cx``; depth is the camera z in metres (0 = nothing hit).

How it works (no per-pixel loop over triangles): every triangle is projected, and the pixels of a
fixed ``window x window`` block at the top-left of its bounding box are tested against its edge
functions; a hit's depth (perspective-correct, from screen-space barycentrics of 1/z) and instance
id are packed into one int32 key ``quantised_depth << ID_BITS | id`` and scatter-min'ed into the
image, so the nearest surface wins in one pass. A second pass scatters the face index of the hits
that equal the winner. Triangles whose bounding box exceeds the window are counted in ``overflow``;
the host wrapper ``render_scenes`` re-renders with a larger window when that count is not zero, so
the result never depends on the window. An optional infinite plane (the table) is intersected
analytically per pixel and gets instance id 0 (background) with a valid depth.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..types import bucket_size, pad_mesh, vertex_bucket

HI = jax.lax.Precision.HIGHEST
ID_BITS = 10  # up to 1023 objects per scene
MAX_OBJECTS = (1 << ID_BITS) - 1
DEPTH_RESOLUTION = 2.0 ** -17  # metres per depth step (7.6 um); max depth 2**(31-ID_BITS) steps = 16 m
EMPTY = np.int32(np.iinfo(np.int32).max)
MAX_DEPTH = 10.0  # metres: the table plane beyond this is "no reading", like a depth sensor's range
NEAR = 1e-3  # metres: triangles with a vertex closer than this to the camera plane are culled
WINDOWS = (4, 8, 16, 32, 64)  # render_scenes picks the cheapest; beyond the largest, big triangles are split on the host


def project(points, K):
    """points: [..., 3] camera frame -> (u [...], v [...], z [...]) pixels / metres."""
    z = points[..., 2]
    zs = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
    u = (K[0, 0] * points[..., 0] + K[0, 1] * points[..., 1]) / zs + K[0, 2]
    v = K[1, 1] * points[..., 1] / zs + K[1, 2]
    return u, v, z


def scale_intrinsics(K, factor: float) -> np.ndarray:
    """K [3, 3] of the same camera at ``factor`` x the resolution (pixel centres at integers kept)."""
    K = np.array(K, np.float64)
    K[:2, :2] *= factor
    K[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
    return K


def _to_camera(vertices, pose):
    """vertices [V, 3] object frame, pose [4, 4] object-to-camera -> [V, 3] camera frame."""
    return jnp.einsum("ij,vj->vi", pose[:3, :3], vertices, precision=HI) + pose[:3, 3]


def _fragments(vertices, faces, face_mask, pose, object_id, K, width, height, window):
    """Candidate fragments of one object: (pixel index [F*w*w], key [F*w*w], face [F*w*w],
    overflow [] number of visible triangles larger than the window)."""
    cam = _to_camera(vertices, pose)
    tri = cam[faces]  # [F, 3, 3]
    u, v, z = project(tri, K)  # [F, 3]
    front = jnp.all(z > NEAR, axis=1) & face_mask
    u0 = jnp.ceil(jnp.min(u, axis=1)).astype(jnp.int32)
    v0 = jnp.ceil(jnp.min(v, axis=1)).astype(jnp.int32)
    u1 = jnp.floor(jnp.max(u, axis=1)).astype(jnp.int32)
    v1 = jnp.floor(jnp.max(v, axis=1)).astype(jnp.int32)
    on_image = (u1 >= 0) & (v1 >= 0) & (u0 < width) & (v0 < height)
    # clip the box to the image so that a triangle straddling the border is covered from inside
    u0c, v0c = jnp.maximum(u0, 0), jnp.maximum(v0, 0)
    u1c, v1c = jnp.minimum(u1, width - 1), jnp.minimum(v1, height - 1)
    overflow = jnp.sum(front & on_image & ((u1c - u0c >= window) | (v1c - v0c >= window)))
    off = jnp.arange(window, dtype=jnp.int32)
    pu = u0c[:, None, None] + off[None, None, :]  # [F, w(v), w(u)]
    pv = v0c[:, None, None] + off[None, :, None]
    fu, fv = pu.astype(u.dtype), pv.astype(v.dtype)
    # edge functions e_i = cross(b - a, p - a) for the edge opposite vertex i
    ax, ay = u[:, 0, None, None], v[:, 0, None, None]
    bx, by = u[:, 1, None, None], v[:, 1, None, None]
    cx, cy = u[:, 2, None, None], v[:, 2, None, None]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)  # [F, 1, 1] twice the signed area
    w0 = (cx - bx) * (fv - by) - (cy - by) * (fu - bx)
    w1 = (ax - cx) * (fv - cy) - (ay - cy) * (fu - cx)
    w2 = (bx - ax) * (fv - ay) - (by - ay) * (fu - ax)
    safe_area = jnp.where(jnp.abs(area) > 1e-12, area, 1.0)
    l0, l1, l2 = w0 / safe_area, w1 / safe_area, w2 / safe_area
    eps = -1e-6
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (jnp.abs(area) > 1e-12)
    inv_z = l0 / z[:, 0, None, None] + l1 / z[:, 1, None, None] + l2 / z[:, 2, None, None]
    depth = 1.0 / jnp.where(inv_z > 0, inv_z, 1.0)
    ok = (inside & (inv_z > 0) & (pu <= u1c[:, None, None]) & (pv <= v1c[:, None, None])
          & (front & on_image)[:, None, None])
    q = jnp.clip(jnp.round(depth / DEPTH_RESOLUTION), 1, (1 << (31 - ID_BITS)) - 1).astype(jnp.int32)
    key = (q << ID_BITS) | object_id
    pix = jnp.where(ok, pv * width + pu, height * width)  # the dump slot collects misses
    face = jnp.broadcast_to(jnp.arange(faces.shape[0], dtype=jnp.int32)[:, None, None], pix.shape)
    return pix.reshape(-1), jnp.where(ok, key, EMPTY).reshape(-1), face.reshape(-1), overflow


def _plane_depth(plane, K, width, height):
    """plane [4] (n, d) with n . x + d = 0 in the camera frame -> depth [H, W] (0 where missed)."""
    vv, uu = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij")
    ry = (vv - K[1, 2]) / K[1, 1]
    rx = (uu - K[0, 2] - K[0, 1] * ry) / K[0, 0]
    denom = plane[0] * rx + plane[1] * ry + plane[2]
    z = -plane[3] / jnp.where(jnp.abs(denom) > 1e-12, denom, 1e-12)
    return jnp.where((z > NEAR) & (z < MAX_DEPTH) & (jnp.linalg.norm(plane[:3]) > 0), z, 0.0)


def render_single(vertices, faces, face_mask, pose_cam, object_mask, K, plane, *, width: int, height: int,
                  window: int = 16):
    """One scene.

    vertices [O, V, 3] object frames, metres; faces [O, F, 3] int32; face_mask [O, F];
    pose_cam [O, 4, 4] object-to-camera; object_mask [O] (False = padding / not rendered);
    K [3, 3]; plane [4] table plane in the camera frame (zeros = none).
    Returns depth [H, W] metres (0 = empty), labels [H, W] int32 (0 = background/table, i + 1 =
    object i), face_ids [H, W] int32 (face index within its object, -1 = none), overflow [] int32."""
    n_obj = vertices.shape[0]
    ids = jnp.arange(1, n_obj + 1, dtype=jnp.int32)
    fm = face_mask & object_mask[:, None]
    frag = jax.vmap(_fragments, in_axes=(0, 0, 0, 0, 0, None, None, None, None))
    pix, key, face, overflow = frag(vertices, faces, fm, pose_cam, ids, K, width, height, window)
    pix, key, face = pix.reshape(-1), key.reshape(-1), face.reshape(-1)
    n_pix = width * height
    pz = _plane_depth(plane, K, width, height).reshape(-1)
    pkey = jnp.where(pz > 0, jnp.clip(jnp.round(pz / DEPTH_RESOLUTION), 1, (1 << (31 - ID_BITS)) - 1)
                     .astype(jnp.int32) << ID_BITS, EMPTY)
    zbuf = jnp.concatenate([pkey, jnp.array([EMPTY], jnp.int32)]).at[pix].min(key)
    win = (key == zbuf[pix]) & (key != EMPTY)
    fbuf = jnp.full(n_pix + 1, -1, jnp.int32).at[jnp.where(win, pix, n_pix)].max(jnp.where(win, face, -1))
    zbuf, fbuf = zbuf[:n_pix], fbuf[:n_pix]
    hit = zbuf != EMPTY
    depth = jnp.where(hit, (zbuf >> ID_BITS).astype(jnp.float32) * DEPTH_RESOLUTION, 0.0)
    labels = jnp.where(hit, zbuf & MAX_OBJECTS, 0)
    shape = (height, width)
    return depth.reshape(shape), labels.reshape(shape), fbuf.reshape(shape), jnp.sum(overflow).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("width", "height", "window"))
def render(vertices, faces, face_mask, pose_cam, object_mask, K, plane, *, width: int, height: int, window: int = 16):
    """Batched over scenes: every argument of ``render_single`` with a leading [S] axis ->
    depth [S, H, W], labels [S, H, W], face_ids [S, H, W], overflow [S]."""
    fn = functools.partial(render_single, width=width, height=height, window=window)
    return jax.vmap(fn)(vertices, faces, face_mask, pose_cam, object_mask, K, plane)


@jax.jit
def backproject(depth, K):
    """depth [..., H, W] metres, K [..., 3, 3] -> points [..., H*W, 3] camera frame, mask [..., H*W]."""

    def one(d, k):
        h, w = d.shape
        vv, uu = jnp.meshgrid(jnp.arange(h, dtype=d.dtype), jnp.arange(w, dtype=d.dtype), indexing="ij")
        y = (vv - k[1, 2]) / k[1, 1] * d
        x = (uu - k[0, 2] - k[0, 1] * (vv - k[1, 2]) / k[1, 1]) / k[0, 0] * d
        pts = jnp.stack([x, y, d], axis=-1).reshape(-1, 3)
        return pts, (d > 0).reshape(-1)

    batch = depth.shape[:-2]
    flat = jax.vmap(one)(depth.reshape((-1,) + depth.shape[-2:]), jnp.broadcast_to(K, batch + (3, 3)).reshape(-1, 3, 3))
    return flat[0].reshape(batch + flat[0].shape[1:]), flat[1].reshape(batch + flat[1].shape[1:])


def render_scenes(meshes, poses_cam, K, image_size, plane=None, object_mask=None, group: int = 4):
    """Host wrapper: lists per scene of trimesh meshes and [4, 4] poses -> numpy (depth, labels, face_ids).

    meshes: [S][O_s] trimesh meshes in their object frames; poses_cam: [S][O_s] object-to-camera;
    K: [3, 3] or [S, 3, 3]; image_size (width, height); plane: None, [4] or [S, 4] camera-frame table
    planes; object_mask: optional [S][O_s] bools (False = not rendered, e.g. to render one object alone).
    Returns depth [S, H, W] metres, labels [S, H, W] int32, face_ids [S, H, W] int32 (indices into
    each object's own faces). Scenes go through the kernel ``group`` at a time (fixed shapes).

    The kernel's cost is faces x window^2, so the window is picked on the host from the projected
    triangle sizes (``_pick_window``) and the few visible triangles larger than it are split into four
    (midpoints: the same plane, so the same pixels and depths; face ids mapped back). Should the
    kernel still count an overflow (float32 vs the host's float64 projection), the next window is
    tried, and beyond the largest every long face is split, so the image never depends on triangle
    size."""
    import trimesh

    verts = [[np.asarray(m.vertices, np.float64) for m in ms] for ms in meshes]
    faces = [[np.asarray(m.faces, np.int64) for m in ms] for ms in meshes]
    origin = [[np.arange(len(f)) for f in fs] for fs in faces]
    width, height = int(image_size[0]), int(image_size[1])
    Ks = np.broadcast_to(np.asarray(K, np.float64), (len(meshes), 3, 3))
    spans = [[_screen_span(verts[s][o], faces[s][o], poses_cam[s][o], Ks[s], width, height)
              for o in range(len(meshes[s]))] for s in range(len(meshes))]
    first = _pick_window([x for ss in spans for x in ss])
    for s in range(len(meshes)):
        for o in range(len(meshes[s])):
            if object_mask is not None and not object_mask[s][o]:
                continue
            verts[s][o], faces[s][o], origin[s][o] = _split_to_window(
                verts[s][o], faces[s][o], origin[s][o], poses_cam[s][o], Ks[s], width, height, first, spans[s][o])
    for attempt in range(8):
        for window in WINDOWS[WINDOWS.index(first):] if attempt == 0 else WINDOWS:
            depth, labels, face_img, overflow = _render_padded(verts, faces, poses_cam, K, image_size, plane,
                                                               object_mask, window, group)
            if int(np.max(overflow)) == 0:
                mapped = np.full(face_img.shape, -1, np.int32)
                for s in range(len(meshes)):
                    for o in range(len(meshes[s])):
                        sel = labels[s] == o + 1
                        mapped[s][sel] = origin[s][o][face_img[s][sel]]
                return depth, labels, mapped
        for s in range(len(meshes)):  # split every face longer than half the longest edge
            for o in range(len(meshes[s])):
                v, f = verts[s][o], faces[s][o]
                edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1).max()
                v2, f2, idx = trimesh.remesh.subdivide_to_size(v, f, max_edge=edges / 2, max_iter=4, return_index=True)
                verts[s][o], faces[s][o], origin[s][o] = v2, f2, origin[s][o][idx]
    raise RuntimeError("render_scenes: triangles still overflow the largest window after splitting")


def _screen_span(v, f, pose, K, width, height) -> np.ndarray:
    """[F] pixel span (the larger side of the image-clipped bounding box, as the kernel measures it)
    of every front, on-image triangle; 0 for the others (culled or off the image: never split)."""
    pose = np.asarray(pose, np.float64)
    cam = v @ pose[:3, :3].T + pose[:3, 3]
    tri = cam[f]
    z = tri[..., 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    u = (K[0, 0] * tri[..., 0] + K[0, 1] * tri[..., 1]) / zs + K[0, 2]
    w = K[1, 1] * tri[..., 1] / zs + K[1, 2]
    u0, u1 = np.ceil(u.min(1)), np.floor(u.max(1))
    v0, v1 = np.ceil(w.min(1)), np.floor(w.max(1))
    on = np.all(z > NEAR, axis=1) & (u1 >= 0) & (v1 >= 0) & (u0 < width) & (v0 < height)
    du = np.minimum(u1, width - 1) - np.maximum(u0, 0)
    dv = np.minimum(v1, height - 1) - np.maximum(v0, 0)
    return np.where(on, np.maximum(du, dv), 0.0)


def _pick_window(spans) -> int:
    """The window of least kernel work (fragments = faces after splitting x window^2) for these
    per-object triangle spans; each split halves a triangle's span and makes four of it."""
    best, cost_best = WINDOWS[0], np.inf
    for window in WINDOWS:
        n = 0.0
        for sp in spans:
            big = sp >= window - 1  # the host's float64 span may round one pixel off the kernel's
            halvings = np.ceil(np.log2(np.maximum(sp[big], 1.0) / (window - 1)))
            n += (len(sp) - big.sum()) + np.sum(4.0 ** np.maximum(halvings, 1))
        cost = float(bucket_size(int(max(n, 1)))) * window ** 2
        if cost < cost_best:
            best, cost_best = window, cost
    return best


def _split_to_window(v, f, origin, pose, K, width, height, window, span=None, max_rounds: int = 12):
    """Split (1 -> 4 at the edge midpoints) the visible triangles whose span reaches ``window - 1``
    until none does; returns (vertices, faces, origin) with origin [F'] the original face of each.
    span: the faces' ``_screen_span`` when the caller already has it."""
    for _ in range(max_rounds):
        if span is None:
            span = _screen_span(v, f, pose, K, width, height)
        sel, span = span >= window - 1, None
        if not sel.any():
            break
        a, b, c = f[sel].T
        k, n = int(sel.sum()), len(v)
        ab, bc, ca = n + np.arange(k), n + k + np.arange(k), n + 2 * k + np.arange(k)
        v = np.concatenate([v, (v[a] + v[b]) / 2, (v[b] + v[c]) / 2, (v[c] + v[a]) / 2])
        f = np.concatenate([f[~sel], np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                            np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
        origin = np.concatenate([origin[~sel], np.tile(origin[sel], 4)])
    return v, f, origin


def _render_padded(verts, faces, poses_cam, K, image_size, plane, object_mask, window, group):
    width, height = int(image_size[0]), int(image_size[1])
    n_scenes = len(verts)
    n_obj = max(1, max(len(m) for m in verts))
    if n_obj > MAX_OBJECTS:
        raise ValueError(f"at most {MAX_OBJECTS} objects per scene, got {n_obj}")
    v_size = vertex_bucket(max((len(v) for vs in verts for v in vs), default=3))
    f_size = bucket_size(max((len(f) for fs in faces for f in fs), default=1))
    V = np.zeros((n_scenes, n_obj, v_size, 3), np.float32)
    F = np.zeros((n_scenes, n_obj, f_size, 3), np.int32)
    FM = np.zeros((n_scenes, n_obj, f_size), bool)
    P = np.tile(np.eye(4, dtype=np.float32), (n_scenes, n_obj, 1, 1))
    OM = np.zeros((n_scenes, n_obj), bool)
    for s in range(n_scenes):
        for o in range(len(verts[s])):
            pm = pad_mesh(verts[s][o], faces[s][o], v_size, f_size)
            V[s, o], F[s, o], FM[s, o] = pm["vertices"], pm["faces"], pm["face_mask"]
            P[s, o] = poses_cam[s][o]
            OM[s, o] = True if object_mask is None else bool(object_mask[s][o])
    Ks = np.broadcast_to(np.asarray(K, np.float32), (n_scenes, 3, 3))
    planes = (np.zeros((n_scenes, 4), np.float32) if plane is None
              else np.broadcast_to(np.asarray(plane, np.float32), (n_scenes, 4)))
    Ks = np.ascontiguousarray(Ks)
    planes = np.ascontiguousarray(planes)
    # fixed groups of scenes (the last one padded with empty scenes): one compile per mesh bucket.
    # The kernel's memory grows as scenes x faces x window^2, so wider windows take fewer scenes per
    # launch (the image does not depend on the grouping).
    g = min(max(1, group * WINDOWS[0] ** 2 // window ** 2), n_scenes)
    pad = -n_scenes % g
    if pad:
        V, F, FM, P, Ks, planes = (np.concatenate([a, np.repeat(a[:1], pad, axis=0)]) for a in (V, F, FM, P, Ks, planes))
        OM = np.concatenate([OM, np.zeros((pad, n_obj), bool)])
    outs = [jax.device_get(render(V[i:i + g], F[i:i + g], FM[i:i + g], P[i:i + g], OM[i:i + g], Ks[i:i + g],
                                  planes[i:i + g], width=width, height=height, window=window))
            for i in range(0, len(V), g)]
    return tuple(np.concatenate([np.asarray(o[k]) for o in outs])[:n_scenes] for k in range(4))
