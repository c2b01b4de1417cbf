"""The CPU exhaustive engine's neighbour search (jaxeval.geometry.host_nn: numba k-d tree with certified
re-use of each point's k-nearest list and list-seeded bottom-up searches) against the float64 brute
force: the exact nearest neighbour with the lowest index on exact ties, on a real YCB cloud moving
as under ICP, a lattice with duplicated points (ties), masked references and degenerate inputs."""
from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxeval
from jaxeval.geometry import host_nn

pytestmark = pytest.mark.skipif(not host_nn.AVAILABLE, reason="numba not installed")


def _brute(ref, mask, q):
    """Float64 nearest valid index per query, lowest index on exact ties (argmin's first)."""
    r = np.where(np.asarray(mask)[:, None], np.asarray(ref, np.float64), np.inf)
    q = np.asarray(q, np.float64).reshape(-1, 3)
    d2 = np.sum((q[:, None, :] - r[None]) ** 2, -1)
    d2[~np.isfinite(d2)] = np.inf
    return np.argmin(d2, 1)


def _rot(angle, axis):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.mark.parametrize("walk", [False, True])
def test_moving_queries_on_ycb_match_brute_force(ycb, walk):
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("024_bowl")]), jax.random.key(0), n=1500)
    g = np.asarray(pts.points[0])
    g = g - g.mean(0)
    rng = np.random.default_rng(0)
    src = (g[rng.permutation(len(g))[:600]] + rng.normal(scale=0.001, size=(600, 3))).astype(np.float32)
    mask = np.arange(len(g)) < 1400  # masked reference points never come back
    knn = host_nn.WarmKNN(g, mask, 3, len(src), k=6, leaf=8, walk=walk)
    assert (knn.walk is not None) == walk
    valid = np.ones(len(src), bool)
    valid[::50] = False  # invalid source points are not searched
    far = src[None] * np.float32(1.0)
    for it in range(12):  # three starts rotating and drifting, from far away onto the cloud
        ang = 0.6 * 0.7 ** it
        moved = np.stack([src @ _rot(ang * (s + 1), [1, s, 0.5]).T.astype(np.float32)
                          + np.float32([0.05 * 0.6 ** it, 0, 0.01 * s]) for s in range(3)]).astype(np.float32)
        if it == 11:
            moved = np.concatenate([moved[:2], far + np.float32(0.5)])  # far outside the cloud
        out = knn.step(moved, np.arange(3), valid, seeded=it > 0)
        ref = _brute(g, mask, moved).reshape(3, -1)
        np.testing.assert_array_equal(out[:, valid], ref[:, valid], err_msg=f"iteration {it}")
    st = knn.stats
    assert st["nodes"] / st["searched"] < 0.25 * len(g)  # a search visits a few nodes, not the tree
    if walk:  # the first step searched the tree, every later one walked the Delaunay graph
        assert st["searched"] == 3 * valid.sum() and st["walked"] == 11 * 3 * valid.sum() and st["skipped"] == 0
        assert st["evals"] / st["walked"] < 0.05 * len(g)  # a walk evaluates a few neighbourhoods
    else:
        assert st["skipped"] > 0 and st["searched"] > 0 and st["walked"] == 0  # both tree paths exercised


def test_ties_duplicates_and_degenerate_references():
    lat = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), -1).reshape(-1, 3).astype(np.float32) * 0.01
    lat = np.concatenate([lat, lat[:40]])  # duplicated points: exact ties, the lowest index wins
    rng = np.random.default_rng(1)
    q = (rng.integers(-2, 13, (2, 200, 3)) * 0.005).astype(np.float32)  # on lattice midpoints: ties
    ones = np.ones(200, bool)
    for leaf in (1, 4):
        knn = host_nn.WarmKNN(lat, np.ones(len(lat), bool), 2, 200, k=6, leaf=leaf)
        for it, dq in enumerate((0.0, 0.001, 0.0013, 0.02)):
            out = knn.step(q + np.float32(dq), np.arange(2), ones, seeded=it > 0)
            np.testing.assert_array_equal(out.reshape(-1), _brute(lat, np.ones(len(lat), bool), q + np.float32(dq)))
    same = np.tile(np.float32([[0.1, -0.2, 0.3]]), (20, 1))  # zero extent
    knn = host_nn.WarmKNN(same, np.ones(20, bool), 2, 200, k=6)
    np.testing.assert_array_equal(knn.step(q, np.arange(2), ones, seeded=False), 0)
    few = np.float32([[0.0, 0, 0], [0.1, 0, 0], [9, 9, 9]])  # fewer valid points than the list
    knn = host_nn.WarmKNN(few, np.array([True, True, False]), 2, 200, k=6)
    for it in range(2):
        out = knn.step(q, np.arange(2), ones, seeded=it > 0)
        np.testing.assert_array_equal(out.reshape(-1), _brute(few, np.array([True, True, False]), q))
    none = host_nn.WarmKNN(few, np.zeros(3, bool), 2, 200)
    np.testing.assert_array_equal(none.step(q, np.arange(2), ones, seeded=False), 0)


def test_host_icp_step_matches_float64_numpy(ycb):
    """HostICP (numba: float64 Kabsch sums + batched SVD, the moved points, the RMSE) against the
    float64 numpy Kabsch of tests/reference.py on a real YCB cloud: random correspondences, live
    rows in any order, a reflection case, masked source points (weight 0, excluded from the RMSE)."""
    from reference import kabsch_batch_ref

    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(1), n=800)
    g = np.asarray(pts.points[0], np.float32)
    g = g - g.mean(0)
    rng = np.random.default_rng(2)
    src = (g[rng.permutation(800)[:300]] @ _rot(0.4, [1, 2, 3]).T.astype(np.float32) + 0.01).astype(np.float32)
    mask = np.ones(300, bool)
    mask[::7] = False
    idx = rng.integers(0, 800, (5, 300)).astype(np.int32)
    idx[3] = np.arange(300)  # the correspondence of a mirrored copy: Kabsch must not reflect
    g[:300] = src * np.float32([1, 1, -1])
    step = host_nn.HostICP(src, mask, g.astype(np.float64))
    rows = np.array([4, 0, 3])
    r, t = step.fit(idx, rows)
    rr, tr = kabsch_batch_ref(src[mask].astype(np.float64), g.astype(np.float64)[idx[rows]][:, mask])
    np.testing.assert_allclose(r, rr, atol=2e-6)
    np.testing.assert_allclose(t, tr, atol=2e-7)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    moved = step.move(r, t)
    np.testing.assert_allclose(moved, np.einsum("sij,nj->sni", r.astype(np.float64), src) + t[:, None], atol=1e-7)
    rm = step.rmse(moved, idx[rows])
    d2 = np.sum((moved.astype(np.float64) - g.astype(np.float64)[idx[rows]]) ** 2, -1)
    np.testing.assert_allclose(rm, np.sqrt(d2[:, mask].mean(1)), rtol=1e-12)


@pytest.mark.parametrize("walk", [False, True])
def test_certificates_at_the_margin_near_and_far(ycb, walk):
    """Queries from on the surface to 8 cm away, moving by steps near their certificate margins
    (the listed radius is the bound that the search proved for every unlisted point, so moves just
    below it are certified and just above it searched): every answer is the brute-force answer; the
    same queries by the Delaunay walk (``walk=True``) too."""
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(3), n=2000)
    g = np.asarray(pts.points[0], np.float32)
    g = g - g.mean(0)
    rng = np.random.default_rng(4)
    base = g[rng.integers(0, 2000, 800)]
    off = rng.normal(size=(800, 3))
    q0 = (base + off / np.linalg.norm(off, axis=1, keepdims=True) * rng.uniform(0, 0.08, (800, 1))).astype(np.float32)
    knn = host_nn.WarmKNN(g, np.ones(2000, bool), 2, 800, walk=walk)
    ones = np.ones(800, bool)
    q = np.stack([q0, q0[::-1]])
    for it in range(10):
        out = knn.step(q, np.arange(2), ones, seeded=it > 0)
        np.testing.assert_array_equal(out.reshape(-1), _brute(g, np.ones(2000, bool), q))
        step = rng.normal(size=q.shape) * (10.0 ** rng.uniform(-5.5, -3, (2, 800, 1)))
        q = (q + step).astype(np.float32)
    st = knn.stats  # both paths after the first iteration (1,600 unseeded searches)
    if walk:
        assert st["searched"] == 1600 and st["walked"] == 9 * 1600
    else:
        assert st["skipped"] > 0.5 * st["queries"] and st["searched"] > 1600 + 0.03 * st["queries"]


def test_query_order_changes_no_answer():
    """The searches in a spatially coherent slot order (``query_order``: the source's own k-d leaf
    order, the lists stored per slot) with some source points invalid give the brute-force answers,
    in source order, on a procedural noisy torus moving under a rigid motion; a non-permutation is
    refused."""
    rng = np.random.default_rng(5)
    u, v = rng.uniform(0, 2 * np.pi, (2, 1200))
    tor = np.stack([(0.06 + 0.02 * np.cos(v)) * np.cos(u), (0.06 + 0.02 * np.cos(v)) * np.sin(u), 0.02 * np.sin(v)], 1)
    tgt = (tor + rng.normal(scale=3e-4, size=tor.shape)).astype(np.float32)
    src = tgt[rng.permutation(1200)[:400]] + np.float32(0.001)
    order = host_nn.query_order(src)
    assert sorted(order.tolist()) == list(range(400)) and not np.array_equal(order, np.arange(400))
    valid = np.ones(400, bool)
    valid[::9] = False
    knn = host_nn.WarmKNN(tgt, np.ones(1200, bool), 2, 400, order=order)
    for it in range(6):
        moved = np.stack([src @ _rot(0.3 * 0.6 ** it * (s + 1), [0, 1, s]).T + 0.004 * 0.5 ** it for s in range(2)])
        out = knn.step(moved, np.arange(2), valid, seeded=it > 0)
        ref = _brute(tgt, np.ones(1200, bool), moved).reshape(2, -1)
        np.testing.assert_array_equal(out[:, valid], ref[:, valid], err_msg=f"iteration {it}")
    assert knn.stats["searched"] > 0 and knn.stats["skipped"] + knn.stats["walked"] > 0
    with pytest.raises(ValueError):
        host_nn.WarmKNN(tgt, np.ones(1200, bool), 2, 400, order=np.zeros(400, int))


def test_masked_icp_forward_rows_are_exact_for_live_starts(ycb):
    """``masked_align._forward_rows``, the masked ICP's forward search on the host (one WarmKNN for all
    starts): per live start the float64 nearest visible target point, over moves as ICP makes them;
    rows of done starts come back 0, and padded source points 0."""
    from jaxeval.geometry import masked_align as MA

    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([ycb("025_mug")]), jax.random.key(1), n=1200)
    g = np.asarray(pts.points[0])
    g = g - g.mean(0)
    rng = np.random.default_rng(1)
    tmask = rng.random(len(g)) < 0.6  # a "visible" subset of the target
    src = (g[rng.permutation(len(g))[:400]] + rng.normal(scale=0.002, size=(400, 3))).astype(np.float32)
    smask = np.arange(len(src)) < 380
    s_ = 4
    rows = MA._forward_rows(g, tmask, src, smask, s_, True, "kdtree", 256)
    axes = rng.normal(size=(s_, 3))
    for it in range(6):
        moved = np.stack([src @ _rot(0.3 * (k + 1) / (it + 1), axes[k]).T + 0.001 * it for k in range(s_)])
        live = np.array([True, it < 3, True, it % 2 == 0])
        idx = np.asarray(rows(moved.astype(np.float32), live))
        for k in range(s_):
            if not live[k]:
                assert (idx[k] == 0).all()
                continue
            want = _brute(g, tmask, moved[k].astype(np.float32))
            np.testing.assert_array_equal(idx[k][smask], want[smask])
            assert (idx[k][~smask] == 0).all()


def test_delaunay_walk_equals_the_tree_engine_bit_for_bit(shared_data, monkeypatch):
    """The CPU exhaustive engine with the Delaunay walk (the default) and without it (the k-d tree's
    certified re-use and seeded searches, ``JAXEVAL_HOST_WALK=0``) on host draws of three real YCB
    meshes (a mug, a bowl, a box: curved, thin-walled, flat faces): every start's float64 RMSE, pose and
    iteration count bit for bit equal, since both give the exact nearest neighbour of every query;
    the walk ran every seeded query."""
    import trimesh

    from jaxeval.bench import protocol as P
    from jaxeval.geometry import align as A
    from jaxeval.geometry.rotations import quat_to_matrix, super_fibonacci

    r0 = np.asarray(quat_to_matrix(np.asarray(super_fibonacci(24))), np.float64)
    for name in ("025_mug", "024_bowl", "003_cracker_box"):
        mesh = trimesh.load(shared_data / "ycb_models" / name / "nontextured.ply", process=False)
        tgt = P.host_draws(mesh, 1500, 1)[0]
        src = (P.host_draws(mesh, 1200, 2)[0] * np.float32(0.97)).astype(np.float32)
        src, tgt = src - src.mean(0), tgt - tgt.mean(0)
        runs = {}
        for walk in ("0", "1"):
            monkeypatch.setenv("JAXEVAL_HOST_WALK", walk)
            st, r64 = {}, []
            out = A.icp_exhaustive_host(src, np.ones(1200, bool), tgt, np.ones(1500, bool), r0, np.zeros((24, 3)),
                                        60, 1e-5, stats=st, rmse64=r64)
            runs[walk] = (np.asarray(out[0]), np.asarray(out[3]), r64[0], st)
        (ra, ia, ea, sa), (rb, ib, eb, sb) = runs["0"], runs["1"]
        np.testing.assert_array_equal(ea, eb, err_msg=name)
        np.testing.assert_array_equal(ra, rb, err_msg=name)
        np.testing.assert_array_equal(ia, ib, err_msg=name)
        assert sa["walked"] == 0 and sb["walked"] == sb["queries"] - 24 * 1200 and sb["searched"] == 24 * 1200, name


def test_delaunay_walk_from_any_vertex_and_its_fallbacks():
    """The walk's answer does not depend on where it starts (every slot-0 start set to a random target
    point: long walks, the brute-force answers); clouds qhull cannot triangulate with every point a
    vertex (fewer than 5 points, coplanar, duplicated) get no walk and the k-d tree answers them."""
    rng = np.random.default_rng(7)
    tgt = rng.normal(size=(800, 3)).astype(np.float32) * np.float32([0.05, 0.03, 0.02])
    ptr, idx = host_nn.delaunay_neighbours(tgt.astype(np.float64))
    assert len(ptr) == 801 and np.diff(ptr).min() >= 4  # every vertex of a 3-D triangulation has >= 4
    pairs = {(a, b) for a in range(800) for b in idx[ptr[a]:ptr[a + 1]]}
    assert all((b, a) in pairs for a, b in pairs)  # the neighbour relation is symmetric
    knn = host_nn.WarmKNN(tgt, np.ones(800, bool), 2, 300)
    q = rng.normal(size=(2, 300, 3)) * 0.05
    knn.step(q, np.arange(2), np.ones(300, bool), seeded=False)
    knn.cache[:, :, 0] = rng.integers(0, 800, (2, 300))
    q2 = q + rng.normal(size=q.shape) * 0.2  # far and anywhere
    out = knn.step(q2, np.arange(2), np.ones(300, bool))
    np.testing.assert_array_equal(out.reshape(-1), _brute(tgt, np.ones(800, bool), q2))
    assert knn.stats["scans"] > 2 * knn.stats["walked"]  # the walks were long
    flat = np.c_[rng.normal(size=(200, 2)), np.zeros(200)].astype(np.float32)
    dup = np.concatenate([tgt[:100], tgt[:10]])
    for cloud in (tgt[:4], flat, dup):
        assert host_nn.delaunay_neighbours(cloud.astype(np.float64)) is None
        knn = host_nn.WarmKNN(cloud, np.ones(len(cloud), bool), 1, 50)
        assert knn.walk is None
        qs = rng.normal(size=(3, 1, 50, 3)) * 0.5
        for it, qq in enumerate(qs):
            out = knn.step(qq, np.arange(1), np.ones(50, bool), seeded=it > 0)
            np.testing.assert_array_equal(out.reshape(-1), _brute(cloud, np.ones(len(cloud), bool), qq))
