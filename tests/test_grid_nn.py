"""The uniform-grid exact nearest-neighbour search (jaxeval.geometry.grid_nn) against scipy's
float64 cKDTree: real YCB clouds (near-surface and far-away queries) and degenerate references."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jaxeval
from jaxeval.geometry import grid_nn as G
from jaxeval.geometry import nn as NN

SPEC = G.GridSpec(fallback_chunk=512)


def _query(ref, mask, q, spec=SPEC):
    f = jax.jit(lambda r, m, x: G.query(G.build(r, m, spec), x, spec, with_stats=True))
    idx, (cands, fell) = f(jnp.asarray(ref), jnp.asarray(mask), jnp.asarray(q))
    return np.asarray(idx), float(cands), int(fell)


def _check_exact(ref, mask, q, idx):
    """Same distances as the float64 k-d tree over the valid points (same index up to exact ties)."""
    valid = np.flatnonzero(mask)
    d_ref, i_ref = cKDTree(np.asarray(ref, np.float64)[valid]).query(np.asarray(q, np.float64))
    assert np.all(mask[idx])
    d = np.linalg.norm(np.asarray(q, np.float64) - np.asarray(ref, np.float64)[idx], axis=1)
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-6 * max(1.0, float(np.abs(q).max())))
    return (idx == valid[i_ref]).mean()


@pytest.mark.parametrize("name", ["024_bowl", "037_scissors"])
def test_grid_matches_ckdtree_on_ycb(ycb, name):
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb(name)]), jax.random.key(0), n=3000)
    g = np.asarray(pts.points[0])
    rng = np.random.default_rng(1)
    near = g[rng.integers(0, len(g), 2000)] + rng.normal(scale=0.0004, size=(2000, 3)).astype(np.float32)
    far = rng.normal(scale=0.3, size=(300, 3)).astype(np.float32) + [0.5, 0, 0]  # outside the grid
    mask = np.arange(len(g)) < 2900  # masked points never come back
    q = np.concatenate([near, far]).astype(np.float32)
    idx, cands, fell = _query(g, mask, q)
    assert _check_exact(g, mask, q, idx) > 0.999
    assert fell >= 300  # every far query falls back (no certificate outside the grid) ...
    assert fell < 300 + 0.25 * len(near)  # ... most near-surface ones do not
    _, cands_near, _ = _query(g, mask, near)
    assert cands_near / len(near) < 0.25 * 2900  # near the surface: far fewer candidates than brute force


def test_grid_degenerate_references():
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.normal(scale=0.01, size=(200, 3)), rng.normal(scale=5.0, size=(50, 3))]).astype(np.float32)
    same = np.tile(np.float32([[0.1, -0.2, 0.3]]), (64, 1))  # all identical: zero extent, zero spacing
    idx, _, _ = _query(same, np.ones(64, bool), q)
    assert np.all(idx < 64)
    _check_exact(same, np.ones(64, bool), q, idx)
    one = np.float32([[0.01, 0.02, 0.03]] + [[9.0, 9.0, 9.0]] * 7)  # one valid point among padding
    idx, _, _ = _query(one, np.arange(8) < 1, q)
    np.testing.assert_array_equal(idx, 0)
    xy = np.stack(np.meshgrid(np.linspace(0, 0.1, 40), np.linspace(0, 0.1, 40)), -1).reshape(-1, 2)
    plane = np.concatenate([xy, np.zeros((len(xy), 1))], 1).astype(np.float32)  # coplanar, regular
    jitter = plane[rng.integers(0, len(plane), 500)] + rng.normal(scale=0.002, size=(500, 3)).astype(np.float32)
    qp = np.concatenate([jitter, q]).astype(np.float32)
    idx, _, _ = _query(plane, np.ones(len(plane), bool), qp)
    _check_exact(plane, np.ones(len(plane), bool), qp, idx)  # exact ties on the lattice: distances only
    none, _, _ = _query(plane, np.zeros(len(plane), bool), qp[:10])
    np.testing.assert_array_equal(none, 0)


def test_grid_overflowed_cells_stay_exact(ycb):
    """A cell holding more points than its slots is never trusted: its queries fall back."""
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("006_mustard_bottle")]), jax.random.key(4), n=2000)
    g = np.asarray(pts.points[0])
    spec = G.GridSpec(cell_cap=2, cell_factor=4.0, fallback_chunk=256)  # many overflowing cells
    q = g + np.random.default_rng(5).normal(scale=0.001, size=g.shape).astype(np.float32)
    grid = G.build(jnp.asarray(g), jnp.ones(len(g), bool), spec)
    assert int(jnp.sum(grid.count > 2)) > 10
    idx, _, fell = _query(g, np.ones(len(g), bool), q, spec)
    assert fell > 0
    assert _check_exact(g, np.ones(len(g), bool), q, idx) > 0.999


def test_grid_backend_in_chamfer(ycb):
    from reference import chamfer_ref

    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(0), n=1500)
    p2, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(1), n=1200)
    a = jaxeval.chamfer(p2, pts, nn_method="grid")
    ref = chamfer_ref(np.asarray(p2.points[0]), np.asarray(pts.points[0]))
    for k in ("acc", "comp", "cd", "cd_sq", "cd_max"):
        np.testing.assert_allclose(float(a[k][0]), ref[k], rtol=1e-5, err_msg=k)


def test_fused_grid_block_search_equals_the_xla_block_search(ycb):
    """The Pallas block search (``grid_pallas``, through the interpreter) gives the XLA block search's
    index and certificate bit for bit on a real mug cloud (masked points, an overflowed cell, queries
    near, 5 mm off and outside the grid), and every certified answer is the float64 k-d tree's."""
    from jaxeval.geometry import grid_pallas as GP

    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(0), n=2000)
    g = np.array(pts.points[0])
    g[:30] = g[40]  # 31 copies of one point: its cell overflows
    mask = np.arange(len(g)) < 1950
    rng = np.random.default_rng(2)
    q = np.concatenate([g[rng.integers(0, len(g), 600)] + rng.normal(scale=s, size=(600, 3)) for s in (5e-4, 5e-3)]
                       + [rng.normal(scale=0.2, size=(100, 3)) + [0.4, 0, 0], g[40:41] + 1e-4]).astype(np.float32)
    spec = G.GridSpec(cell_cap=8)
    grid = jax.jit(lambda r, m: G.build(r, m, spec))(jnp.asarray(g), jnp.asarray(mask))
    i_x, _, ok_x = jax.jit(G._block_search)(grid, jnp.asarray(q))
    i_p, ok_p = GP.block_search(grid, jnp.asarray(q), block_q=64, interpret=True)
    i_x, ok_x, i_p, ok_p = map(np.asarray, (i_x, ok_x, i_p, ok_p))
    np.testing.assert_array_equal(ok_p, ok_x)
    np.testing.assert_array_equal(i_p[ok_p], i_x[ok_x])
    assert 0.2 < ok_p.mean() < 0.9 and not ok_p[-101:].any()  # some certified; none outside or at the overflow
    _check_exact(g, mask, q[ok_p], i_p[ok_p])
