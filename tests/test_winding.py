"""Winding-number containment and exact surface distance (jaxeval.geometry.winding) against float64
trimesh references (embree/rtree ``contains``, ``proximity.closest_point`` and a brute-force
point-triangle distance) on real YCB meshes."""
from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jaxeval.geometry import winding as W


def _query(mesh, n, seed, pad=0.01):
    """Points in the mesh's box grown by ``pad`` plus points just off the surface (+-0.5 mm)."""
    import trimesh

    rng = np.random.default_rng(seed)
    lo, hi = mesh.bounds
    box = rng.uniform(lo - pad, hi + pad, (n // 2, 3))
    pts, fi = trimesh.sample.sample_surface(mesh, n - n // 2, seed=seed)
    off = np.where(rng.random(len(pts)) < 0.5, -5e-4, 5e-4)[:, None] * mesh.face_normals[fi]
    return np.concatenate([box, pts + off])


def _arrays(mesh, centre, pad_faces=0):
    v = jnp.asarray(np.asarray(mesh.vertices) - centre, jnp.float32)
    f = np.asarray(mesh.faces, np.int32)
    m = np.ones(len(f), bool)
    if pad_faces:
        f = np.concatenate([f, np.zeros((pad_faces, 3), np.int32)])
        m = np.concatenate([m, np.zeros(pad_faces, bool)])
    return v, jnp.asarray(f), jnp.asarray(m)


def _brute_distance(mesh, pts):
    """Exact float64 point-to-surface distance: trimesh's closest point on every triangle."""
    from trimesh.triangles import closest_point

    tri = mesh.triangles
    out = np.empty(len(pts))
    for i, p in enumerate(pts):
        cp = closest_point(tri, np.repeat(p[None], len(tri), 0))
        out[i] = np.sqrt(((cp - p) ** 2).sum(1).min())
    return out


@pytest.mark.parametrize("name", ["024_bowl", "006_mustard_bottle"])
def test_winding_matches_trimesh_contains(ycb, name):
    mesh = ycb(name)
    q = _query(mesh, 768, 0)
    ref = mesh.contains(q)  # ray test (embree when installed), float64
    c = mesh.bounds.mean(0)
    w = np.asarray(jax.jit(W.winding_number)(jnp.asarray(q - c, jnp.float32), *_arrays(mesh, c)))
    inside = np.abs(w) > 0.5
    assert 50 < ref.sum() < len(q) - 50  # both classes well represented
    np.testing.assert_array_equal(inside, ref)
    # closed mesh: the winding number is an integer away from the surface
    assert np.all(np.minimum(np.abs(w), np.abs(w - 1)) < 1e-3)


def test_surface_distance_is_exact(ycb):
    import trimesh

    mesh = ycb("024_bowl")
    q = _query(mesh, 512, 1)
    c = mesh.bounds.mean(0)
    d = np.sqrt(np.asarray(jax.jit(W.surface_sq_distance)(jnp.asarray(q - c, jnp.float32), *_arrays(mesh, c))))
    _, d_tm, _ = trimesh.proximity.closest_point(mesh, q)
    # trimesh's closest point is a real surface point, so its distance bounds the true one from above;
    # it is occasionally not the nearest one (seen: 26 um too far on the bowl), hence the brute check
    assert np.all(d <= d_tm + 2e-6)
    np.testing.assert_allclose(d, d_tm, atol=5e-5)
    worst = np.argsort(np.abs(d - d_tm))[-8:]
    sub = np.concatenate([worst, np.arange(24)])
    np.testing.assert_allclose(d[sub], _brute_distance(mesh, q[sub]), atol=2e-6)


def test_batched_padded_matches_single(ycb):
    a, b = ycb("004_sugar_box"), ycb("061_foam_brick")
    ca, cb = a.bounds.mean(0), b.bounds.mean(0)
    qa = _query(a, 256, 2)
    qb = _query(b, 256, 3)
    va, fa, ma = _arrays(a, ca)
    vb, fb, mb = _arrays(b, cb, pad_faces=len(a.faces) - len(b.faces))  # pad b to a's face count
    vb = jnp.concatenate([vb, jnp.zeros((len(va) - len(vb), 3), jnp.float32)]) if len(vb) < len(va) else vb
    va = jnp.concatenate([va, jnp.zeros((len(vb) - len(va), 3), jnp.float32)]) if len(va) < len(vb) else va
    q = jnp.asarray(np.stack([qa - ca, qb - cb]), jnp.float32)
    wb = np.asarray(W.winding_number_batch(q, jnp.stack([va, vb]), jnp.stack([fa, fb]), jnp.stack([ma, mb])))
    db = np.asarray(W.surface_distance_batch(q, jnp.stack([va, vb]), jnp.stack([fa, fb]), jnp.stack([ma, mb])))
    assert np.array_equal(np.abs(wb[0]) > 0.5, a.contains(qa))
    assert np.array_equal(np.abs(wb[1]) > 0.5, b.contains(qb))
    d1 = np.sqrt(np.asarray(W.surface_sq_distance(q[1], *_arrays(b, cb))))
    np.testing.assert_allclose(db[1], d1, atol=1e-7)
    depth, inside = W.penetration_depth_batch(q, jnp.ones(q.shape[:2], bool), jnp.stack([va, vb]),
                                              jnp.stack([fa, fb]), jnp.stack([ma, mb]))
    assert np.array_equal(np.asarray(inside[1]), b.contains(qb))
    assert float(depth[1]) == pytest.approx(float(db[1][np.asarray(inside[1])].max()), abs=1e-7)
    assert np.all(np.isfinite(np.asarray(wb))) and np.all(np.isfinite(np.asarray(db)))


def test_inverted_and_open_meshes(ycb):
    mesh = ycb("061_foam_brick")
    c = mesh.bounds.mean(0)
    q = jnp.asarray(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), jnp.float32)
    v, f, m = _arrays(mesh, c)
    w = np.asarray(W.winding_number(q, v, f, m))
    w_inv = np.asarray(W.winding_number(q, v, f[:, ::-1], m))
    np.testing.assert_allclose(w, [1.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(w_inv, [-1.0, 0.0], atol=1e-4)
    half = m & (np.asarray(v)[np.asarray(f)][:, :, 2].mean(1) > 0)  # drop the lower half: open
    w_open = float(W.winding_number(q, v, f, jnp.asarray(half))[0])
    assert 0.2 < abs(w_open) < 0.8  # fractional: containment is undefined, callers must not decide it
