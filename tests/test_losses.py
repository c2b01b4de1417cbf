"""jaxeval.losses: values against scipy / trimesh references on real YCB meshes, float64 finite-difference
gradients, and the documented behaviour at degenerate inputs (coincident points, empty masks)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxeval import losses


def _samples(mesh, n, seed):
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64)


def _ref_chamfer(p, g):
    d_pg = cKDTree(g).query(p)[0]
    d_gp = cKDTree(p).query(g)[0]
    return {"acc": d_pg.mean(), "comp": d_gp.mean(), "cd": 0.5 * (d_pg.mean() + d_gp.mean()),
            "cd_sq": 0.5 * ((d_pg ** 2).mean() + (d_gp ** 2).mean())}


@pytest.fixture(scope="module")
def mug_clouds(ycb):
    m = ycb("025_mug")
    g = _samples(m, 400, 0)
    rng = np.random.default_rng(1)
    p = _samples(m, 300, 2) + rng.normal(0, 0.002, (300, 3))
    return p, g


@pytest.mark.parametrize("variant", losses.VARIANTS)
def test_chamfer_loss_matches_scipy_with_padding(mug_clouds, variant):
    p, g = mug_clouds
    ref = _ref_chamfer(p, g)[variant]
    # padded with junk far away, masked out
    pp = np.concatenate([p, np.full((37, 3), 5.0)])
    gg = np.concatenate([g, np.full((11, 3), -7.0)])
    pm = np.arange(len(pp)) < len(p)
    gm = np.arange(len(gg)) < len(g)
    got = float(jax.jit(losses.chamfer_loss, static_argnames=("variant", "tile"))(
        jnp.asarray(pp, jnp.float32), jnp.asarray(gg, jnp.float32), pm, gm, variant=variant, tile=128))
    np.testing.assert_allclose(got, ref, rtol=2e-4)


def _fd_check(f, x0, n_dirs=3, eps=1e-8, seed=0, rtol=1e-5, atol=1e-10):
    f = jax.jit(f)
    g = np.asarray(jax.grad(f)(x0))
    assert np.all(np.isfinite(g))
    rng = np.random.default_rng(seed)
    for _ in range(n_dirs):
        v = rng.normal(size=x0.shape)
        v /= np.linalg.norm(v)
        fd = (float(f(x0 + eps * v)) - float(f(x0 - eps * v))) / (2 * eps)
        np.testing.assert_allclose(float(np.sum(g * v)), fd, rtol=rtol, atol=atol)
    return g


@pytest.mark.parametrize("variant", ["cd", "cd_sq", "acc", "comp"])
def test_chamfer_loss_gradient_float64_finite_differences(mug_clouds, variant):
    p, g = mug_clouds
    p, g = p[:60], g[:80]
    with jax.enable_x64(True):
        gg = jnp.asarray(g, jnp.float64)
        mask = jnp.asarray(np.arange(len(p)) % 7 != 0)  # some pred points masked out
        f = lambda x: losses.chamfer_loss(x, gg, mask, None, variant=variant)
        grad = _fd_check(f, jnp.asarray(p, jnp.float64))
        # masked points get no gradient
        assert np.all(grad[~np.asarray(mask)] == 0)


def test_centred_chamfer_invariance_and_gradient(mug_clouds):
    p, g = mug_clouds
    p, g = p[:100], g[:120]
    with jax.enable_x64(True):
        P, G = jnp.asarray(p), jnp.asarray(g)
        cc = jax.jit(losses.centred_chamfer_loss, static_argnames=("variant", "scale", "tile"))
        base = float(cc(P, G))
        moved = float(cc(P + jnp.array([0.3, -0.2, 1.0]), G))
        np.testing.assert_allclose(moved, base, rtol=1e-10)
        # equals the plain loss of the centred clouds (scipy reference)
        ref = _ref_chamfer(p - p.mean(0), g - g.mean(0))["cd"]
        np.testing.assert_allclose(base, ref, rtol=1e-9)
        # scale invariance with scale=True; at equal sizes it is the centred loss
        s1 = float(cc(P * 1.7 + 0.1, G, scale=True))
        s0 = float(cc(P, G, scale=True))
        np.testing.assert_allclose(s1, s0, rtol=1e-9)
        assert float(cc(P * 1.7, G)) > 2 * base
        _fd_check(lambda x: losses.centred_chamfer_loss(x, G, scale=True), P)
        # not rotation invariant (documented): a 90-degree turn about x (across the mug's axis)
        Rx = jnp.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        assert float(cc(P @ Rx.T, G)) > 1.3 * base


def test_chamfer_loss_coincident_points_zero_loss_zero_gradient(mug_clouds):
    _, g = mug_clouds
    with jax.enable_x64(True):
        G = jnp.asarray(g[:60])
        # every variant in one compiled function: values and gradients at pred == gt
        vg = jax.jit(lambda x: [jax.value_and_grad(lambda y, v=v: losses.chamfer_loss(y, G, variant=v))(x)
                                for v in losses.VARIANTS])
        for val, grad in vg(G):
            assert float(val) == 0.0
            assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad) == 0.0)
        # duplicated points inside one set: still finite
        dup = jnp.concatenate([G[:10], G[:10]])
        grad = jax.grad(lambda x: losses.chamfer_loss(x, G))(dup)
        assert np.all(np.isfinite(grad))


def test_chamfer_loss_empty_masks(mug_clouds):
    p, g = mug_clouds
    P, G = jnp.asarray(p[:50], jnp.float32), jnp.asarray(g[:60], jnp.float32)
    none_p, none_g = jnp.zeros(50, bool), jnp.zeros(60, bool)
    all_p, all_g = jnp.ones(50, bool), jnp.ones(60, bool)
    vg = jax.jit(lambda x, pm, gm: [jax.value_and_grad(lambda y, v=v: losses.chamfer_loss(y, G, pm, gm, variant=v))(x)
                                    for v in losses.VARIANTS])
    for pm, gm in ((none_p, all_g), (all_p, none_g), (none_p, none_g)):
        for val, grad in vg(P, pm, gm):
            assert float(val) == 0.0
            assert np.all(np.asarray(grad) == 0.0)
    assert not bool(losses.valid_pair(none_p, jnp.ones(60, bool)))
    assert bool(losses.valid_pair(jnp.ones(50, bool), jnp.ones(60, bool)))
    with pytest.raises(ValueError, match="variant"):
        losses.chamfer_loss(P, G, variant="l2")


@pytest.fixture(scope="module")
def can(ycb):
    import trimesh

    # the real can's convex hull: closed, outward-oriented and small (a few hundred faces), so the
    # float64 gradient checks stay fast
    m = ycb("005_tomato_soup_can").convex_hull
    m = trimesh.Trimesh(m.vertices - m.bounds.mean(0), m.faces, process=False)
    assert m.is_watertight and len(m.faces) < 2000
    return m


def test_penetration_loss_matches_trimesh_reference(can):
    import trimesh

    rng = np.random.default_rng(3)
    lo, hi = can.bounds
    pts = rng.uniform(lo - 0.01, hi + 0.01, (64, 3))
    inside = can.contains(pts)
    assert 5 < inside.sum() < 60
    _, dist, _ = trimesh.proximity.closest_point(can, pts)
    ref = float(np.mean(np.where(inside, dist, 0.0)))
    got = float(losses.penetration_loss(jnp.asarray(pts, jnp.float32), None, jnp.asarray(can.vertices, jnp.float32),
                                        jnp.asarray(can.faces, jnp.int32), jnp.ones(len(can.faces), bool)))
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=1e-6)
    # nothing inside: exactly zero
    far = jnp.asarray(pts + 1.0, jnp.float32)
    assert float(losses.penetration_loss(far, None, jnp.asarray(can.vertices, jnp.float32),
                                         jnp.asarray(can.faces, jnp.int32), jnp.ones(len(can.faces), bool))) < 1e-7


def test_penetration_loss_gradient_float64_and_degenerate(can):
    rng = np.random.default_rng(4)
    lo, hi = can.bounds
    # points well inside (away from the surface, where |w| = 1 is flat and d is smooth)
    c = (lo + hi) / 2
    pts = c + rng.uniform(-0.3, 0.3, (6, 3)) * (hi - lo)
    assert can.contains(pts).all()
    with jax.enable_x64(True):
        V, F = jnp.asarray(can.vertices), jnp.asarray(can.faces, jnp.int32)
        fm_all = jnp.ones(len(can.faces), bool)
        pm_all = jnp.ones(6, bool)
        # one compiled loss (and one gradient) serves every case below
        loss = jax.jit(lambda x, pm, v, fm: losses.penetration_loss(x, pm, v, F, fm))
        grad = jax.jit(jax.grad(lambda x, pm, v, fm: losses.penetration_loss(x, pm, v, F, fm), argnums=(0, 2)))
        X = jnp.asarray(pts)
        gx, gv = grad(X, pm_all, V, fm_all)
        assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gv)) and np.any(np.asarray(gv) != 0)
        vdir = rng.normal(size=X.shape)
        vdir /= np.linalg.norm(vdir)
        eps = 1e-7
        fd = (float(loss(X + eps * vdir, pm_all, V, fm_all)) - float(loss(X - eps * vdir, pm_all, V, fm_all))) / (2 * eps)
        np.testing.assert_allclose(float(np.sum(np.asarray(gx) * vdir)), fd, rtol=1e-4, atol=1e-9)
        # w.r.t. the mesh vertices as well (moving the surface outward lowers the depth of inside points)
        wdir = rng.normal(size=V.shape)
        wdir /= np.linalg.norm(wdir)
        fdv = (float(loss(X, pm_all, V + eps * wdir, fm_all)) - float(loss(X, pm_all, V - eps * wdir, fm_all))) / (2 * eps)
        np.testing.assert_allclose(float(np.sum(np.asarray(gv) * wdir)), fdv, rtol=1e-4, atol=1e-9)
        # the gradient pushes points out: moving against it lowers the loss
        assert float(loss(X - 1e-3 * gx / np.linalg.norm(gx), pm_all, V, fm_all)) < float(loss(X, pm_all, V, fm_all))
        # degenerate: points exactly on vertices, empty point mask, no valid face
        on_vertex = X.at[:3].set(V[:3])
        val = loss(on_vertex, pm_all, V, fm_all)
        gx2, gv2 = grad(on_vertex, pm_all, V, fm_all)
        assert np.isfinite(float(val)) and np.all(np.isfinite(gx2)) and np.all(np.isfinite(gv2))
        assert float(loss(X, jnp.zeros(6, bool), V, fm_all)) == 0.0
        assert float(loss(X, pm_all, V, jnp.zeros(len(can.faces), bool))) == 0.0


@pytest.mark.slow
def test_tilt_loss_gradient_finite_differences(ycb):
    """Through the wrapper, the check tests/test_physics.py makes on the physics module (float32 MJX,
    a real YCB mesh; the first reverse-mode compile takes ~2 minutes on 2 cores)."""
    prob, v0 = losses.make_tilt_problem(ycb("006_mustard_bottle"), n_steps=30, perturb_deg=5.0)
    vg = jax.jit(jax.value_and_grad(losses.tilt_loss))
    val, g = vg(v0, prob)
    assert np.isfinite(float(val)) and float(val) > 0 and np.all(np.isfinite(g))
    rng = np.random.default_rng(0)
    eps = 1e-4
    d = jnp.asarray(rng.normal(size=v0.shape), jnp.float32)
    d = d / jnp.linalg.norm(d)
    fd = (float(vg(v0 + eps * d, prob)[0]) - float(vg(v0 - eps * d, prob)[0])) / (2 * eps)
    assert float(jnp.sum(g * d)) == pytest.approx(fd, rel=0.05, abs=1e-4)
