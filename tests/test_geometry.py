"""D1 kernels against independent float64 references (scipy cKDTree, numpy) on real YCB meshes."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy import stats
from scipy.spatial.transform import Rotation

import jaxeval
from jaxeval.geometry import align as A
from jaxeval.geometry import chamfer as C
from jaxeval.geometry import nn as NN
from jaxeval.geometry import rotations as ROT
from jaxeval.geometry import sampling as S
from reference import (align_exhaustive_batched_ref, chamfer_ref, kabsch_ref, pca_scale_ref, quat_wxyz_to_matrix,
                       super_fibonacci_ref)

OBJECTS = ["003_cracker_box", "006_mustard_bottle", "025_mug", "011_banana", "024_bowl"]


def samples(mesh, n, seed):
    pts, nrm = jaxeval.sample_surface(jaxeval.mesh_batch([mesh]), jax.random.key(seed), n=n)
    return np.asarray(pts.points[0]), np.asarray(nrm[0])


@pytest.mark.parametrize("method", ["brute", "kdtree"])
@pytest.mark.parametrize("name", ["025_mug", "035_power_drill"])
def test_chamfer_matches_ckdtree_float64(ycb, name, method):
    gt = ycb(name)
    g, _ = samples(gt, 10_000, 0)
    rng = np.random.default_rng(1)
    p, _ = samples(gt, 8_000, 1)
    p = (p + rng.normal(scale=0.002, size=p.shape) + [0.003, 0, 0]).astype(np.float32)  # a few mm off
    ours = jaxeval.chamfer(jaxeval.point_batch([p], 8192), jaxeval.point_batch([g], 10240), nn_method=method)
    ref = chamfer_ref(p, g)
    for k in ("acc", "comp", "cd", "cd_sq", "cd_max"):
        np.testing.assert_allclose(float(ours[k][0]), ref[k], rtol=1e-5, err_msg=k)
    for k in ("precision_5mm", "recall_5mm", "fscore_5mm", "precision_10mm", "recall_10mm", "fscore_10mm"):
        # a share of points within tau: float32 may flip a point lying within 1e-7 m of tau
        np.testing.assert_allclose(float(ours[k][0]), ref[k], atol=2e-4, err_msg=k)


def test_chamfer_masks_ignore_padding(ycb):
    g, _ = samples(ycb("025_mug"), 3000, 0)
    p, _ = samples(ycb("025_mug"), 2000, 1)
    clean = jaxeval.chamfer(jaxeval.point_batch([p]), jaxeval.point_batch([g]))
    garbage = lambda x, n: np.concatenate([x, np.full((n, 3), 5.0, np.float32)])  # noqa: E731
    padded = jaxeval.chamfer(jaxeval.PointBatch(jnp.asarray(garbage(p, 48))[None], jnp.arange(2048)[None] < 2000),
                             jaxeval.PointBatch(jnp.asarray(garbage(g, 72))[None], jnp.arange(3072)[None] < 3000))
    for k in clean:
        np.testing.assert_allclose(float(padded[k][0]), float(clean[k][0]), rtol=1e-6, err_msg=k)


@pytest.mark.parametrize("method", ["brute", "kdtree"])
def test_chamfer_gradients_finite_at_coincident_points(ycb, method):
    g, _ = samples(ycb("006_mustard_bottle"), 2000, 0)
    pb = jaxeval.point_batch([g])

    def loss(x):
        out = jaxeval.chamfer(jaxeval.PointBatch(x, pb.mask), pb, nn_method=method)
        return out["cd"].sum() + out["cd_sq"].sum() + out["cd_max"].sum()

    grad = jax.grad(loss)(pb.points)  # every point coincides with its neighbour: sqrt at 0
    assert np.all(np.isfinite(np.asarray(grad)))
    shifted = pb.points + 1e-3
    grad2 = np.asarray(jax.grad(loss)(shifted))
    assert np.all(np.isfinite(grad2)) and np.abs(grad2).sum() > 0


def test_nn_methods_agree(ycb):
    g, _ = samples(ycb("037_scissors"), 5000, 0)
    q, _ = samples(ycb("037_scissors"), 3000, 1)
    q = q + np.random.default_rng(0).normal(scale=0.003, size=q.shape).astype(np.float32)
    mask = jnp.ones(len(g), bool)
    ib = np.asarray(NN.nn_index(jnp.asarray(q), jnp.asarray(g), mask, method="brute"))
    ik = np.asarray(NN.nn_index(jnp.asarray(q), jnp.asarray(g), mask, method="kdtree"))
    d = lambda i: np.linalg.norm(q - g[i], axis=1)  # noqa: E731
    np.testing.assert_allclose(d(ib), d(ik), atol=1e-7)  # same neighbours up to exact ties
    traced = jax.jit(lambda a, b, m: NN.nn_index(a, b, m, method="kdtree"))(q, g, mask)  # pure_callback path
    np.testing.assert_array_equal(np.asarray(traced), ik)


def test_sampling_is_area_uniform(ycb):
    mesh = ycb("035_power_drill")
    pts, _ = samples(mesh, 20_000, 3)
    _, _, tri = trimesh.proximity.closest_point(mesh, pts)
    # group faces into 16 bins of (about) equal total area and compare counts: chi-square
    areas = mesh.area_faces
    order = np.argsort(mesh.triangles_center[:, 2])  # bins follow height, so bias by region shows
    bin_of = np.empty(len(areas), int)
    bin_of[order] = np.minimum((np.cumsum(areas[order]) / areas.sum() * 16).astype(int), 15)
    observed = np.bincount(bin_of[tri], minlength=16)
    expected = np.array([areas[bin_of == b].sum() for b in range(16)]) / areas.sum() * len(pts)
    assert stats.chisquare(observed, expected).pvalue > 1e-3
    # within a triangle: for the unit right triangle, s = u + v has CDF s^2
    tri_mesh = jaxeval.mesh_batch([trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)])
    p, _ = jaxeval.sample_surface(tri_mesh, jax.random.key(0), n=20_000)
    s_ = np.asarray(p.points[0, :, 0] + p.points[0, :, 1])
    assert np.all(s_ <= 1 + 1e-6)
    assert stats.kstest(s_, lambda x: np.clip(x, 0, 1) ** 2).pvalue > 1e-3


def test_sampling_seeded_and_zero_area_flagged(ycb):
    mesh = ycb("061_foam_brick")
    a, _ = samples(mesh, 1000, 5)
    b, _ = samples(mesh, 1000, 5)
    c, _ = samples(mesh, 1000, 6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    p, _ = jaxeval.sample_surface(jaxeval.mesh_batch([flat]), jax.random.key(0), n=100)
    assert not bool(p.mask.any())


def test_farthest_point_sampling_matches_numpy(ycb):
    pts, _ = samples(ycb("025_mug"), 4000, 0)
    idx = np.asarray(S.farthest_point_sampling(jnp.asarray(pts), jnp.ones(len(pts), bool), 256))
    ref = [0]
    d = np.full(len(pts), np.inf)
    for _ in range(255):
        d = np.minimum(d, ((pts - pts[ref[-1]]) ** 2).sum(1))
        ref.append(int(np.argmax(d)))
    np.testing.assert_array_equal(idx, ref)


def test_super_fibonacci_matches_formula():
    q = ROT.super_fibonacci(512)
    np.testing.assert_allclose(q, super_fibonacci_ref(512), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    r = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(np.asarray(ROT.quat_to_matrix(jnp.asarray(q))), r, atol=1e-6)
    rel = np.einsum("aji,bjk->abik", r, r)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)))
    np.fill_diagonal(ang, np.inf)
    nn = ang.min(1)
    assert 15 < nn.min() and nn.max() < 32  # PROTOCOL.md: about 21-30 degrees for N = 512


@pytest.mark.parametrize("name", ["025_mug", "011_banana", "003_cracker_box"])
def test_pca_scale_matches_numpy(ycb, name):
    gt = ycb(name)
    s_true = 1.7
    rot = Rotation.random(random_state=3).as_matrix()
    rec_v = (gt.vertices @ rot.T) * s_true + [0.2, -0.1, 0.4]
    ours = float(A.pca_scale(jnp.asarray(gt.vertices, jnp.float32), jnp.ones(len(gt.vertices), bool),
                             jnp.asarray(rec_v, jnp.float32), jnp.ones(len(rec_v), bool)))
    ref = pca_scale_ref(gt.vertices, rec_v)
    np.testing.assert_allclose(ours, ref, rtol=1e-5)
    np.testing.assert_allclose(ours, 1 / s_true, rtol=1e-5)


@pytest.mark.parametrize("solver", ["svd", "horn"])
def test_kabsch_no_reflection(solver):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(100, 3)) * [0.1, 0.05, 0.01]
    tgt = src * [1, 1, -1]  # a reflection: the best proper rotation must be returned
    r, _ = A.kabsch(jnp.asarray(src), jnp.asarray(tgt), jnp.ones(100), solver=solver)
    assert np.linalg.det(np.asarray(r)) > 0.999
    np.testing.assert_allclose(np.asarray(r), _kabsch64(src, tgt)[0], atol=1e-5)


def _kabsch64(a, b):
    """The float64 reference rotation (``reference.kabsch_ref``) and the cross-covariance h = a_c^T b_c it
    maximises tr(R h) for."""
    return kabsch_ref(a, b)[0], (a - a.mean(0)).T @ (b - b.mean(0))


def test_horn_rotation_matches_float64_svd_on_ycb_clouds(ycb):
    """``rotations.best_rotation`` (Horn's quaternion by Jacobi sweeps, the walk engine's solve) against a
    float64 SVD Kabsch on real YCB clouds matched to another sample of the same mesh moved by a known
    transform (ICP-like correspondences), to a mirrored copy (the reflection case) and to a noisy copy:
    the same rotation within float32 rounding, never a reflection, and as good an objective as the float32
    SVD's. Known answers: an exact copy gives the transform back; h = 0 gives the identity; a planar
    cloud (rank-2 h) still has its unique rotation; a collinear one reaches the optimal objective."""
    rng = np.random.default_rng(4)
    rot = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    hs, refs = [], []
    for name in OBJECTS:
        a, _ = samples(ycb(name), 2000, 0)
        b, _ = samples(ycb(name), 2000, 1)
        for tgt in (a @ rot.T, b @ rot.T, (a * [1, 1, -1]) @ rot.T, a @ rot.T + rng.normal(scale=0.01, size=a.shape)):
            r64, h = _kabsch64(a.astype(np.float64), tgt.astype(np.float64))
            hs.append(h), refs.append(r64)
    hs, refs = np.stack(hs), np.stack(refs)
    horn = np.asarray(jax.jit(ROT.best_rotation)(jnp.asarray(hs, jnp.float32)), np.float64)
    svd32 = np.asarray(jax.jit(lambda h: A.rotation_from_covariance(h, "svd"))(jnp.asarray(hs, jnp.float32)), np.float64)
    np.testing.assert_allclose(horn, refs, atol=2e-5)
    np.testing.assert_allclose(horn[0::4], np.broadcast_to(rot, (len(OBJECTS), 3, 3)), atol=2e-6)  # exact copies
    np.testing.assert_allclose(np.linalg.det(horn), 1.0, atol=1e-5)
    obj = lambda r: np.einsum("sij,sji->s", r, hs)  # noqa: E731  tr(R h), the fit's objective
    best = obj(refs)
    assert np.all(best - obj(horn) <= 1e-6 * np.abs(best) + 1e-12)
    assert np.max(np.abs(horn - refs)) <= 3 * np.max(np.abs(svd32 - refs)) + 1e-6
    # degenerate inputs
    np.testing.assert_array_equal(np.asarray(ROT.best_rotation(jnp.zeros((3, 3)))), np.eye(3))
    plane = rng.normal(size=(200, 3)) * [0.05, 0.02, 0.0]
    r64, h = _kabsch64(plane, plane @ rot.T)
    np.testing.assert_allclose(np.asarray(ROT.best_rotation(jnp.asarray(h, jnp.float32))), rot, atol=1e-5)
    line = np.outer(rng.normal(size=200), [0.3, -0.2, 0.5])
    r64, h = _kabsch64(line, line @ rot.T)
    r_line = np.asarray(ROT.best_rotation(jnp.asarray(h, jnp.float32)), np.float64)
    np.testing.assert_allclose(np.trace(r_line @ h), np.trace(r64 @ h), rtol=1e-5)
    np.testing.assert_allclose((line @ r_line.T), line @ rot.T, atol=1e-6)  # the line lands on its image


def _case(ycb, name, probe, n_points):
    from jaxeval.datasets.base import ObjectRecord, Scene
    from jaxeval.datasets.probes import make_probe

    gt = ycb(name)
    rec = make_probe(probe, seed=0).reconstruct(Scene("ycb", None, []), ObjectRecord(name), gt)
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([gt, rec]), jax.random.key(3), n=n_points)
    g, r = np.asarray(pts.points[0]), np.asarray(pts.points[1])
    return gt, rec, g, r, pca_scale_ref(gt.vertices, rec.vertices)


def _winner_vs_exhaustive(ycb, name, probe, n_points, n_starts):
    gt, rec, g, r, s = _case(ycb, name, probe, n_points)
    cfg = jaxeval.AlignConfig(n_starts=n_starts)
    ones = jnp.ones(n_points, bool)
    ours = A.align_single(jnp.asarray(r), ones, jnp.asarray(g), ones, config=cfg, scale=s)
    ref_rmse, _, _, ref_start, all_rmse, _ = align_exhaustive_batched_ref(r, g, s, n_starts, max_iters=200, rel_tol=1e-6)
    rel = (float(ours.rmse) - ref_rmse) / ref_rmse
    # the RMSE the exhaustive procedure reaches from our winning start equals ours too
    assert abs(rel) < 1e-3, (name, probe, float(ours.rmse), ref_rmse, int(ours.start), ref_start)
    assert abs(all_rmse[int(ours.start)] - ref_rmse) / ref_rmse < 1e-3


@pytest.mark.parametrize("name", ["025_mug", "024_bowl"])
def test_align_winner_matches_exhaustive_reference(ycb, name):
    """The coarse-to-fine schedule (an approximation) at CI size: 32 starts, 1,500 points, on the two
    near-symmetric objects where pruning is hardest (every object of OBJECTS + 3: the slow tier, 64
    starts); every start of the reference runs to convergence in float64 (the exhaustive engine:
    tests/test_align_exact.py, five objects in the default tier)."""
    _winner_vs_exhaustive(ycb, name, "noisy" if name in ("025_mug", "011_banana") else "oracle", 1500, 32)


@pytest.mark.slow
@pytest.mark.parametrize("name", OBJECTS + ["035_power_drill", "051_large_clamp", "019_pitcher_base"])
def test_align_winner_matches_exhaustive_reference_64_starts(ycb, name):
    """The coarse-to-fine schedule at the former CI size: 64 starts, 3,000 points."""
    _winner_vs_exhaustive(ycb, name, "noisy" if name in ("025_mug", "011_banana") else "oracle", 3000, 64)


def test_align_recovers_known_similarity(ycb):
    gt, rec, g, r, s = _case(ycb, "035_power_drill", "oracle", 3000)
    sim = rec.metadata["probe_similarity"]
    al = jaxeval.align(jaxeval.point_batch([r]), jaxeval.point_batch([g]),
                       jaxeval.point_batch([np.asarray(rec.vertices, np.float32)]),
                       jaxeval.point_batch([np.asarray(gt.vertices, np.float32)]),
                       config=jaxeval.AlignConfig(n_starts=64))
    np.testing.assert_allclose(float(al.scale[0]), 1 / sim["scale"], rtol=0.01)
    # rec = s R gt + t  =>  the alignment's rotation is R^T
    rel = np.asarray(al.rotation[0]) @ np.asarray(sim["R"])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
    assert ang < 2.0
    moved = np.asarray(al.apply(jnp.asarray(r)[None])[0])
    assert chamfer_ref(moved, g)["cd"] < 0.0025


def test_align_traceable_under_jit(ycb):
    _, _, g, r, s = _case(ycb, "061_foam_brick", "oracle", 1000)
    cfg = jaxeval.AlignConfig(n_starts=16, stages=(jaxeval.Stage(64, 256, 10, 4), jaxeval.Stage(0, 0, 30, 1)))
    eager = jaxeval.align(jaxeval.point_batch([r]), jaxeval.point_batch([g]), config=cfg)  # k-d tree, host loop
    jitted = jax.jit(lambda a, b: jaxeval.align(a, b, config=cfg))(jaxeval.point_batch([r]), jaxeval.point_batch([g]))
    np.testing.assert_allclose(float(jitted.rmse[0]), float(eager.rmse[0]), rtol=1e-4)
    assert int(jitted.start[0]) == int(eager.start[0])


def test_matmuls_request_full_float32_precision():
    """GPUs default float32 matmuls to TF32 (10-bit mantissa), which picks wrong nearest neighbours:
    on an H100 the default run's oracle median cd rose from 0.99 to 1.10 mm. Every dot in the
    neighbour search and the alignment must ask for HIGHEST precision."""
    q = jnp.zeros((64, 3))
    m = jnp.ones(64, bool)
    jaxprs = [
        jax.make_jaxpr(lambda a, b: NN.nn_index(a, b, m, method="brute"))(q, q),
        jax.make_jaxpr(lambda a, b: A.kabsch(a, b, jnp.ones(64)))(q, q),
        jax.make_jaxpr(lambda a: A.pca_sigmas(a, m))(q),
        jax.make_jaxpr(lambda a, r: A._move(a, r, jnp.zeros((2, 3))))(q, jnp.zeros((2, 3, 3))),
    ]
    for jp in jaxprs:
        text = str(jp)
        n_dots = text.count("dot_general")
        assert n_dots > 0 and text.count("Precision.HIGHEST") >= n_dots, text


# ---------------------------------------------------------------------------------------------
# the fused Pallas argmin kernel (run here through the Pallas interpreter; Triton on GPUs)

def test_pallas_argmin_matches_exact_neighbours(ycb):
    from jaxeval.geometry import nn_pallas as NP

    g, _ = samples(ycb("025_mug"), 700, 0)
    q, _ = samples(ycb("025_mug"), 300, 1)
    q = q + np.random.default_rng(0).normal(scale=0.003, size=q.shape).astype(np.float32)
    mask = np.arange(700) < 650  # masked references are never chosen
    idx = np.asarray(NP.nn_index_pallas(jnp.asarray(q), jnp.asarray(g), jnp.asarray(mask), interpret=True))
    from scipy.spatial import cKDTree

    d_ref, i_ref = cKDTree(g[:650].astype(np.float64)).query(q.astype(np.float64))
    assert idx.max() < 650
    np.testing.assert_allclose(np.linalg.norm(q - g[idx], axis=1), d_ref, rtol=0, atol=2e-7)
    assert (idx == i_ref).mean() > 0.99  # identical up to float32 near-ties
    # ties go to the lowest index (as jnp.argmin); no valid reference gives index 0
    dup = np.concatenate([g[:100], g[:100]])
    i_dup = np.asarray(NP.nn_index_pallas(jnp.asarray(g[:50]), jnp.asarray(dup), jnp.ones(200, bool), interpret=True))
    np.testing.assert_array_equal(i_dup, np.arange(50))
    none = NP.nn_index_pallas(jnp.asarray(q[:5]), jnp.asarray(g), jnp.zeros(700, bool), interpret=True)
    np.testing.assert_array_equal(np.asarray(none), 0)
    # inactive query blocks are skipped (index 0); active ones are exact; vmap adds a grid axis
    act = np.arange(300) < 64
    i_act = np.asarray(NP.nn_index_pallas(jnp.asarray(q), jnp.asarray(g), jnp.asarray(mask), jnp.asarray(act),
                                          interpret=True))
    np.testing.assert_array_equal(i_act[:64], idx[:64])
    np.testing.assert_array_equal(i_act[64:], 0)
    iv = jax.vmap(lambda a, b: NP.nn_index_pallas(a, b, jnp.asarray(mask), interpret=True))(
        jnp.stack([q, q[::-1]]), jnp.stack([g, g]))
    np.testing.assert_array_equal(np.asarray(iv), np.stack([idx, idx[::-1]]))


def test_bounded_argmin_is_the_brute_force_answer(ycb):
    """The tile-culling kernel (nn_bounded, Pallas interpreter) returns the plain fused kernel's and
    cKDTree's neighbours for bounds from previous neighbours near and far, no bound, unordered and far
    queries, masked references and queries; its tile counts show the culling works (a known answer:
    exact previous neighbours cull more than perturbed ones, no bound evaluates every tile)."""
    from scipy.spatial import cKDTree

    from jaxeval.geometry import nn_bounded as NB
    from jaxeval.geometry import nn_pallas as NP

    near_t = np.zeros((2, 40), bool)  # the bit sets of plan="bits", a known answer: tiles 0, 31, 32, 39
    near_t[0, [0, 31, 32, 39]] = True
    np.testing.assert_array_equal(np.asarray(NB.words(jnp.asarray(near_t))).view(np.uint32),
                                  [[0x80000001, 0x81], [0, 0]])
    g, _ = samples(ycb("025_mug"), 2000, 0)
    q, _ = samples(ycb("025_mug"), 1000, 1)
    rng = np.random.default_rng(0)
    q = (q + rng.normal(scale=0.002, size=q.shape)).astype(np.float32)
    mask = np.arange(2000) < 1900  # masked references are never chosen
    tiles = NB.prepare(jnp.asarray(g), jnp.asarray(mask))
    n_tiles = tiles.lo.shape[0]
    tree = cKDTree(g[:1900].astype(np.float64))
    order = np.asarray(NB.spatial_order(jnp.asarray(q), jnp.ones(1000, bool)))
    qs = q[order]
    full = np.asarray(NP.nn_index_pallas(jnp.asarray(qs), jnp.asarray(g), jnp.asarray(mask), interpret=True))
    d_ref, i_ref = tree.query(qs.astype(np.float64))
    near = tree.query(qs + rng.normal(scale=0.001, size=qs.shape))[1].astype(np.int32)  # previous neighbours
    counts = {}
    for name, prev in (("exact", i_ref.astype(np.int32)), ("near", near), ("none", None),
                       ("seed", np.asarray(NB.seed(tiles, jnp.asarray(qs)))),
                       ("far", rng.integers(0, 1900, 1000).astype(np.int32))):
        idx, cnt = NB.search(tiles, jnp.asarray(qs), None if prev is None else jnp.asarray(prev), interpret=True,
                             plan="lists")
        for plan in ("bits", "fused"):  # tiles as bit sets, the box test in the kernel: the same tiles
            for got, want in zip(NB.search(tiles, jnp.asarray(qs), None if prev is None else jnp.asarray(prev),
                                           interpret=True, plan=plan), (idx, cnt)):
                np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=f"{name} {plan}")
        idx = np.asarray(idx)
        np.testing.assert_array_equal(idx, full, err_msg=name)
        np.testing.assert_allclose(np.linalg.norm(qs - g[idx], axis=1), d_ref, rtol=0, atol=2e-7, err_msg=name)
        counts[name] = float(np.asarray(cnt).mean())
    assert counts["none"] == n_tiles and counts["exact"] < counts["near"] < counts["far"] <= n_tiles
    assert counts["near"] < counts["seed"] < counts["none"]  # a first search bounded by tile representatives
    assert counts["exact"] < 0.5 * n_tiles, counts  # 2,000 points: 63 tiles of 32; 10k points cull far more
    # unordered queries, queries 30 cm away, masked queries (ignored), and no valid reference
    inv = np.argsort(order)
    i_un, _ = NB.search(tiles, jnp.asarray(q), jnp.asarray(near[inv]), interpret=True)
    np.testing.assert_array_equal(np.asarray(i_un), full[inv])
    far = qs + np.float32([0.3, 0.0, 0.0])
    i_far, _ = NB.search(tiles, jnp.asarray(far), jnp.asarray(near), interpret=True)
    np.testing.assert_array_equal(np.asarray(i_far), tree.query(far)[1])
    qm = np.arange(1000) % 3 > 0
    i_m, c_m = NB.search(tiles, jnp.asarray(qs), jnp.asarray(near), jnp.asarray(qm), interpret=True)
    np.testing.assert_array_equal(np.asarray(i_m)[qm], full[qm])
    assert float(np.asarray(c_m).mean()) <= counts["near"]
    none = NB.search(NB.prepare(jnp.asarray(g), jnp.zeros(2000, bool)), jnp.asarray(qs[:40]), interpret=True)[0]
    np.testing.assert_array_equal(np.asarray(none), 0)


def test_bounded_seed_is_the_nearest_representative_in_bounded_memory(ycb):
    """``nn_bounded.seed`` (a first search's bound) returns each query's nearest tile representative (a
    float64 NumPy brute force over the tiles' first points, masked tiles never chosen), and runs its
    [Q, T] brute force in chunks: compiled for 200,000 queries against 313 tiles (a 250 MB matrix whole;
    the exhaustive engine's launch block is 640,000) its temporaries stay under 40 MB."""
    from jaxeval.geometry import nn_bounded as NB

    g, _ = samples(ycb("025_mug"), 10_000, 0)
    mask = np.arange(10_000) >= 32  # 32 masked points go last in Morton order: the last tile holds no valid one
    tiles = NB.prepare(jnp.asarray(g), jnp.asarray(mask))
    q = (g[::7] + np.random.default_rng(1).normal(scale=0.01, size=g[::7].shape)).astype(np.float32)
    got = np.asarray(NB.seed(tiles, jnp.asarray(q)))
    first = np.arange(tiles.lo.shape[0]) * tiles.block_r
    reps = np.asarray(tiles.orig)[first][np.isfinite(np.asarray(tiles.cols[3])[first])]
    assert mask[got].all() and np.isin(got, reps).all()
    d = np.linalg.norm(q[:, None].astype(np.float64) - g[reps][None].astype(np.float64), axis=2)
    np.testing.assert_allclose(np.linalg.norm(q - g[got], axis=1), d.min(1), rtol=0, atol=1e-6)
    big = jax.ShapeDtypeStruct((200_000, 3), jnp.float32)
    temp = jax.jit(lambda x: NB.seed(tiles, x)).lower(big).compile().memory_analysis().temp_size_in_bytes
    assert temp < 40e6, temp


def test_bounded_second_minimum_and_certificate(ycb):
    """The bounded kernel's second minimum (``search(second=True)``, Pallas interpreter) is a lower bound
    on every other reference point's squared distance, tight to float32 rounding where the program's
    bound does not cap it (known answer: cKDTree's second neighbour); the XLA count path returns the same
    bits; and a certified query keeps cKDTree's nearest neighbour after any move (none wrongly certified
    over moves from 10 um to 1 cm, nearly all certified at 10 um, none after a 1 cm move)."""
    from scipy.spatial import cKDTree

    from jaxeval.geometry import nn_bounded as NB

    g, _ = samples(ycb("025_mug"), 2000, 0)
    q, _ = samples(ycb("025_mug"), 1000, 1)
    rng = np.random.default_rng(0)
    q = (q + rng.normal(scale=0.002, size=q.shape)).astype(np.float32)
    mask = np.arange(2000) < 1900
    tiles = NB.prepare(jnp.asarray(g), jnp.asarray(mask))
    qs = q[np.asarray(NB.spatial_order(jnp.asarray(q), jnp.ones(1000, bool)))]
    tree = cKDTree(g[:1900].astype(np.float64))
    d, i = tree.query(qs.astype(np.float64), k=2)
    near = tree.query(qs + rng.normal(scale=0.001, size=qs.shape))[1].astype(np.int32)
    plain = NB.search(tiles, jnp.asarray(qs), jnp.asarray(near), interpret=True)
    idx, cnt, others = NB.search(tiles, jnp.asarray(qs), jnp.asarray(near), interpret=True, second=True, plan="lists")
    for plan in ("bits", "fused"):  # the other plans: the same bits
        for got, want in zip(NB.search(tiles, jnp.asarray(qs), jnp.asarray(near), interpret=True, second=True,
                                       plan=plan), (idx, cnt, others)):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=plan)
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(plain[0]))
    np.testing.assert_array_equal(np.asarray(cnt), np.asarray(plain[1]))
    np.testing.assert_array_equal(np.asarray(idx), i[:, 0])
    ratio = np.asarray(others, np.float64) / d[:, 1] ** 2
    assert np.all(ratio <= 1.0) and np.median(ratio) > 0.99 and np.min(ratio) > 0.1, np.percentile(ratio, [0, 50])
    cnt_x, others_x = NB.tiles_evaluated(tiles, jnp.asarray(qs), jnp.asarray(near), None, idx, second=True)
    np.testing.assert_array_equal(np.asarray(cnt_x), np.asarray(cnt))
    np.testing.assert_array_equal(np.asarray(others_x), np.asarray(others))
    shares = []
    for scale in (1e-5, 1e-4, 5e-4, 2e-3, 1e-2):
        moved = (qs + rng.normal(scale=scale, size=qs.shape)).astype(np.float32)
        ok = np.asarray(NB.certified(tiles, jnp.asarray(moved), idx, jnp.asarray(qs), others))
        truth = tree.query(moved.astype(np.float64))[1]
        assert not np.any(ok & (truth != np.asarray(idx))), scale
        shares.append(ok.mean())
    assert shares[0] > 0.9 and all(a >= b for a, b in zip(shares, shares[1:])) and shares[-1] < 0.01, shares
    # the same scene 30 cm away (positions in any frame; the kernel works in the target's centred one)
    off = np.float32([0.3, -0.2, 0.1])
    far = NB.prepare(jnp.asarray(g + off), jnp.asarray(mask))
    i_o, _, o_o = NB.search(far, jnp.asarray(qs + off), jnp.asarray(near), interpret=True, second=True)
    np.testing.assert_array_equal(np.asarray(i_o), np.asarray(idx))
    moved = (qs + rng.normal(scale=1e-4, size=qs.shape)).astype(np.float32)
    ok_o = np.asarray(NB.certified(far, jnp.asarray(moved + off), i_o, jnp.asarray(qs + off), o_o))
    ok = np.asarray(NB.certified(tiles, jnp.asarray(moved), idx, jnp.asarray(qs), others))
    assert abs(ok_o.mean() - ok.mean()) < 0.01 and ok.mean() > 0.5, (ok_o.mean(), ok.mean())
    # a query moved onto another reference point is not certified; with one valid reference, every one is
    onto = g[np.asarray(idx)[::-1]]
    assert not np.any(np.asarray(NB.certified(tiles, jnp.asarray(onto), idx, jnp.asarray(qs), others))
                      & (np.asarray(idx)[::-1] != np.asarray(idx)))
    one = NB.prepare(jnp.asarray(g), jnp.arange(2000) == 7)
    i1, _, o1 = NB.search(one, jnp.asarray(qs[:64]), None, interpret=True, second=True)
    assert np.all(np.asarray(i1) == 7) and np.all(np.isinf(np.asarray(o1)))
    assert np.all(np.asarray(NB.certified(one, jnp.asarray(qs[:64] + 0.05), i1, jnp.asarray(qs[:64]), o1)))


def test_pallas_kernels_lower_to_triton_without_a_gpu():
    """The fused kernels (unbounded; bounded with each of its three plans, with and without a second
    minimum; the grid block search) lower to a Triton custom call for CUDA on this CPU machine (cross-platform lowering),
    vmapped as the batched D1 pipeline runs them: a Triton lowering regression (an unsupported op in a
    kernel) fails here, not on the first GPU call."""
    import re

    from jaxeval.geometry import nn_bounded as NB
    from jaxeval.geometry import nn_pallas as NP

    ref, q = jax.ShapeDtypeStruct((2, 4000, 3), jnp.float32), jax.ShapeDtypeStruct((2, 9000, 3), jnp.float32)
    prev = jax.ShapeDtypeStruct((2, 9000), jnp.int32)
    m = jnp.ones(4000, bool)

    def bounded(r, q, p):
        return NB.search(NB.prepare(r, m), q, p)

    def bounded_second(r, q, p):  # the variant that keeps a second minimum (certified re-use)
        return NB.search(NB.prepare(r, m), q, p, second=True)

    def bounded_lists(r, q, p):  # the tiles as compacted lists (plan="lists"), both outputs
        return NB.search(NB.prepare(r, m), q, p, second=True, plan="lists") + NB.search(NB.prepare(r, m), q, p, plan="lists")

    def bounded_bits(r, q, p):  # the tiles as bit sets (plan="bits"), both outputs
        return NB.search(NB.prepare(r, m), q, p, second=True, plan="bits") + NB.search(NB.prepare(r, m), q, p, plan="bits")

    def plain(r, q, p):
        c, cols = NP.prepare_ref(r, m)
        return NP.argmin_prepared(q, c, cols)

    def grid(r, q, p):  # the fused grid block search (its candidate gathers)
        from jaxeval.geometry import grid_nn, grid_pallas

        return grid_pallas.block_search(grid_nn.build(r, m), q)

    for f in (bounded, bounded_second, bounded_lists, bounded_bits, plain, grid):
        text = jax.jit(jax.vmap(f)).trace(ref, q, prev).lower(lowering_platforms=("cuda",)).as_text()
        assert "__gpu$xla.gpu.triton" in set(re.findall(r"custom_call @([\w$.]+)", text)), f.__name__


def test_chamfer_pallas_matches_ckdtree_float64_with_gradients(ycb):
    g, _ = samples(ycb("006_mustard_bottle"), 1500, 0)
    p, _ = samples(ycb("006_mustard_bottle"), 1200, 1)
    p = (p + [0.002, 0, 0]).astype(np.float32)
    pb, gb = jaxeval.point_batch([p]), jaxeval.point_batch([g])
    ours = jaxeval.chamfer(pb, gb, nn_method="pallas")
    ref = chamfer_ref(p, g)
    for k in ("acc", "comp", "cd", "cd_sq", "cd_max"):
        np.testing.assert_allclose(float(ours[k][0]), ref[k], rtol=1e-5, err_msg=k)
    grad = jax.grad(lambda x: jaxeval.chamfer(jaxeval.PointBatch(x, gb.mask), gb, nn_method="pallas")["cd"].sum())(
        gb.points)  # coincident points: safe sqrt
    assert np.all(np.isfinite(np.asarray(grad)))


def test_icp_pallas_equals_brute_force(ycb):
    _, _, g, r, s = _case(ycb, "011_banana", "noisy", 400)
    ones = jnp.ones(400, bool)
    cfg = jaxeval.AlignConfig(n_starts=8, stages=(jaxeval.Stage(0, 0, 15, 1),), dedupe_deg=0.0)
    out = {m: A.align_single(jnp.asarray(r), ones, jnp.asarray(g), ones, scale=s,
                             config=dataclasses.replace(cfg, nn_method=m, loop="device"))
           for m in ("brute", "pallas")}
    assert int(out["pallas"].start) == int(out["brute"].start)
    np.testing.assert_allclose(float(out["pallas"].rmse), float(out["brute"].rmse), rtol=1e-5)


def test_auto_neighbour_search_per_backend(monkeypatch) -> None:
    """``nn_method: auto``: the k-d tree on a CPU (the brute force under tracing); on a GPU the fused
    Pallas kernel (PERFORMANCE.md session 9), and for the exhaustive engine the Delaunay walk (session
    19); the brute force on other accelerators; the environment overrides."""
    import jax

    from jaxeval.geometry import align as A
    from jaxeval.geometry import nn as NN

    monkeypatch.setattr(NN, "_AUTO_NN_ENV", None)
    monkeypatch.setattr(A, "AUTO_EXHAUSTIVE_ACCELERATOR", None)
    ex = A.AlignConfig.exhaustive(n_starts=8)
    assert NN.resolve_method("auto") == "kdtree" and NN.traced_method("auto") == "brute"
    for backend, want, exhaustive in (("gpu", "pallas", "walk"), ("tpu", "brute", "brute")):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert NN.resolve_method("auto") == NN.traced_method("auto") == want
        assert ex.resolved().nn_method == exhaustive and ex.resolved().loop == "device"
        assert NN.single_method("walk") == want  # a search without a graph or previous neighbour
    monkeypatch.setattr(A, "AUTO_EXHAUSTIVE_ACCELERATOR", "grid")
    assert ex.resolved().nn_method == "grid" and NN.resolve_method("auto") == "brute"
    monkeypatch.setattr(NN, "_AUTO_NN_ENV", "grid")
    assert NN.resolve_method("auto") == "grid"
    with pytest.raises(ValueError):
        NN.resolve_method("nope")


def test_horn_kernel_matches_float64_and_lowers_to_triton():
    """``rotation_pallas.best_rotation_pallas`` (the GPU's "horn" solve, one kernel) through the Pallas
    interpreter: the float64 SVD Kabsch's rotations within float32 rounding on fits of every kind (the
    bench's mirrored and noisy ones included; the XLA solve's errors there reach 5e-5), leading batch
    dimensions kept and padding lanes harmless; and it passes Pallas's Triton lowering for CUDA here."""
    from jaxeval.bench.rotation import covariances
    from jaxeval.geometry import rotation_pallas as RP

    hs, ref = covariances(200, seed=3)
    h = jnp.asarray(hs, jnp.float32).reshape(2, 100, 3, 3)  # 200 fits: two programs, 56 padding lanes
    kern = np.asarray(RP.best_rotation_pallas(h, interpret=True), np.float64)
    assert kern.shape == (2, 100, 3, 3)
    np.testing.assert_allclose(kern.reshape(200, 3, 3), ref, atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(kern), 1.0, atol=1e-5)
    text = jax.jit(RP.best_rotation_pallas).trace(h).lower(lowering_platforms=("cuda",)).as_text()
    assert "triton" in text and "horn_rotation" in text


def test_rotation_bench_table_and_json(tmp_path, capsys):
    """``python -m jaxeval.bench rotation`` times both solves against each other and checks each against the
    float64 SVD Kabsch in the same run: Horn's error is the float32 SVD's order, two sweeps are not enough
    (known answer: the sweep study sees the unconverged solve), and both kernels' counts are recorded."""
    import json

    from jaxeval.bench import rotation

    out = tmp_path / "rot.json"
    rotation.main(["--batch", "500", "--accuracy", "500", "--repeat", "2", "--sweeps", "2", "--out", str(out)])
    res = json.loads(out.read_text())
    svd, horn = res["solvers"]["svd"], res["solvers"]["horn"]
    assert horn["max_abs"] < 1e-4 and svd["max_abs"] < 1e-4 and horn["max_det_error"] < 1e-5
    assert horn["custom_calls"] == 0 and svd["custom_calls"] >= 1 and horn["s_per_call"] > 0
    assert res["horn_sweeps"]["2"]["max_abs"] > 1e-2 > horn["max_abs"] * 100
    assert "x vs svd" in capsys.readouterr().out
