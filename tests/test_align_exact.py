"""The exhaustive alignment engine (every start at full resolution to convergence) against the float64
scipy exhaustive reference of the same procedure (tests/reference.py), on real YCB objects."""
from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxeval
from jaxeval.geometry import align as A
from reference import align_exhaustive_batched_ref, pca_scale_ref

OBJECTS = ["024_bowl", "025_mug", "003_cracker_box", "011_banana", "006_mustard_bottle"]
MAX_ITERS, REL_TOL = 100, 1e-5  # conf/align/exhaustive.yaml


def _case(ycb, name, probe, n_points, seed=3):
    from jaxeval.datasets.base import ObjectRecord, Scene
    from jaxeval.datasets.probes import make_probe

    gt = ycb(name)
    rec = make_probe(probe, seed=0).reconstruct(Scene("ycb", None, []), ObjectRecord(name), gt)
    pts, _ = jaxeval.sample_surface(jaxeval.mesh_batch([gt, rec]), jax.random.key(seed), n=n_points)
    return np.asarray(pts.points[0]), np.asarray(pts.points[1]), pca_scale_ref(gt.vertices, rec.vertices)


def _check_winner(ycb, name, probe, n_points, n_starts, config=None):
    g, r, s = _case(ycb, name, probe, n_points)
    cfg = config or A.AlignConfig.exhaustive(n_starts, MAX_ITERS, REL_TOL)
    assert cfg.engine_resolved() == "exhaustive"
    ones = jnp.ones(n_points, bool)
    stats = {}
    ours = A.align_single(jnp.asarray(r), ones, jnp.asarray(g), ones, config=cfg, scale=s, stats=stats)
    ref_rmse, _, _, ref_start, all_rmse, _ = align_exhaustive_batched_ref(r, g, s, n_starts, MAX_ITERS, REL_TOL)
    rel = (float(ours.rmse) - ref_rmse) / ref_rmse
    msg = (name, probe, float(ours.rmse), ref_rmse, int(ours.start), ref_start)
    assert abs(rel) < 1e-3, msg
    # our winning start is the reference's winner, or a second minimum within 0.1% of it
    assert abs(all_rmse[int(ours.start)] - ref_rmse) / ref_rmse < 1e-3, msg
    return ours, stats


@pytest.mark.parametrize("name", OBJECTS)
def test_exhaustive_winner_matches_float64_reference(ycb, name):
    """CI size: 24 starts x 1,200 points, both procedures 100 iterations, rel_tol 1e-5."""
    _, stats = _check_winner(ycb, name, "noisy" if name in ("025_mug", "011_banana", "024_bowl") else "oracle",
                             1200, 24)
    if stats:  # the host engine: the first step searches the k-d tree, later ones re-use or walk
        assert stats["searched"] > 0 and stats["skipped"] + stats["walked"] > 0


def test_cpu_engine_follows_the_float64_reference_start_by_start(ycb):
    """``align_single`` on a CPU hands its float64 engine float64 clouds and starts (``_centred64``), as the
    reference prepares them, and picks the winner by the float64 RMSE: every start of 025_mug ends at the
    reference's RMSE within float32 rounding of the output, after as many iterations, and the winning
    start is the reference's. From the float32 clouds (the engine called on ``_centred``'s output) the
    trajectories part further (a known difference, larger than the output rounding)."""
    g, r, s = _case(ycb, "025_mug", "noisy", 1200)
    cfg = A.AlignConfig.exhaustive(24, MAX_ITERS, REL_TOL)
    ones = jnp.ones(1200, bool)
    stats = {}
    ours = A.align_single(jnp.asarray(r), ones, jnp.asarray(g), ones, config=cfg, scale=s, stats=stats)
    _, _, _, ref_start, all_rmse, ref_iters = align_exhaustive_batched_ref(r, g, s, 24, MAX_ITERS, REL_TOL)
    rel = np.abs(stats["rmse_all"] - all_rmse) / all_rmse
    assert rel.max() < 2e-7, rel.max()
    assert int(ours.start) == ref_start
    _, _, src32, tgt32 = A._centred(jnp.asarray(r), ones, jnp.asarray(g), ones, jnp.float32(s))
    r0 = A._start_rotations(jnp.asarray(A.super_fibonacci(24), jnp.float32))
    f32 = A.icp_exhaustive_host(src32, ones, tgt32, ones, r0, jnp.zeros((24, 3)), MAX_ITERS, REL_TOL)
    assert np.abs(np.asarray(f32[2]) - all_rmse).max() / all_rmse.min() > 2 * rel.max()
    # as many iterations: the winner's, and all starts' steps (accepted steps, plus one rejected step for a
    # start that ended on a rise)
    assert int(ours.iters) == int(ref_iters[ref_start])
    assert int(np.sum(ref_iters)) <= stats["steps"] <= int(np.sum(ref_iters)) + 24


@pytest.mark.slow
@pytest.mark.parametrize("name", OBJECTS + ["035_power_drill", "051_large_clamp", "019_pitcher_base"])
def test_exhaustive_winner_matches_float64_reference_paper_size(ycb, name):
    """The paper's size: 512 starts x 10,000 points (about a minute or two per object on 2 cores)."""
    _check_winner(ycb, name, "noisy" if name in ("025_mug", "011_banana", "024_bowl") else "oracle", 10_000, 512)


def test_device_engines_equal_host_engine(ycb):
    """The jittable compacted loop (tiled brute force, uniform grid, the bounded Pallas kernel) gives every start the result of
    the host engine's pykdtree path (the same float32 jitted step, the same exact neighbours); the
    default host engine (numba k-d tree with certified re-use, float64 Kabsch sums and RMSE) gives
    every start the float64 scipy reference's RMSE and iteration count, and the float32 engines'
    RMSEs within float32 rounding (their iteration counts may differ by one where a start's decrease
    sits within rounding of the convergence test)."""
    g, r, s = _case(ycb, "011_banana", "noisy", 400)
    src = jnp.asarray(s * (r - r.mean(0)))
    tgt = jnp.asarray(g - g.mean(0))
    m = jnp.ones(400, bool)
    r0 = A.quat_to_matrix(jnp.asarray(A.super_fibonacci(12), jnp.float32))
    t0 = jnp.zeros((12, 3))
    stats = {}
    host = A.icp_exhaustive_host(src, m, tgt, m, r0, t0, 60, REL_TOL, stats=stats)
    assert stats["searched"] > 0 and stats["skipped"] + stats["walked"] > 0 and stats["nodes"] > stats["searched"]
    *_, ref_rmse, ref_iters = align_exhaustive_batched_ref(r, g, s, 12, 60, REL_TOL)
    np.testing.assert_allclose(np.asarray(host[2]), ref_rmse, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(host[3]), ref_iters)
    tree = A.icp_exhaustive_host(src, m, tgt, m, r0, t0, 60, REL_TOL, search="tree")
    np.testing.assert_allclose(np.asarray(tree[2]), np.asarray(host[2]), rtol=1e-5)
    assert np.max(np.abs(np.asarray(tree[3]) - np.asarray(host[3]))) <= 1
    dev = {}
    for nn in ("brute", "grid", "pallas"):  # pallas: the tile-culling kernel bounded by previous neighbours
        dev[nn] = jax.jit(lambda a, b, nn=nn: A.icp_exhaustive_device(a, m, b, m, r0, t0, 60, REL_TOL, nn, block=5,
                                                                      with_stats=True))(src, tgt)
        np.testing.assert_allclose(np.asarray(dev[nn][2]), np.asarray(tree[2]), rtol=1e-5, err_msg=nn)
        np.testing.assert_array_equal(np.asarray(dev[nn][3]), np.asarray(tree[3]), err_msg=nn)
    # the bounded search returns the brute force's neighbours (test_geometry.py, query by query); along a
    # trajectory the two XLA programs may still round a float32 near tie apart: on an AVX-512 CPU (AMD
    # EPYC, session 18) start 2 of 12 ends 1.5e-6 apart in RMSE and 4e-5 in rotation, the same iterations
    np.testing.assert_allclose(np.asarray(dev["pallas"][2]), np.asarray(dev["brute"][2]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(dev["pallas"][0]), np.asarray(dev["brute"][0]), atol=2e-4)
    assert np.max(np.abs(np.asarray(dev["pallas"][3]) - np.asarray(dev["brute"][3]))) <= 1
    queries, candidates = float(dev["pallas"][4]), float(dev["pallas"][5])
    assert queries == float(dev["brute"][4]) > 0 and float(dev["brute"][5]) == -1.0
    assert 0 < candidates < queries * 400  # fewer candidates than the brute force's 400 per query
    counted = jax.jit(lambda a, b: A.icp_exhaustive_device(a, m, b, m, r0, t0, 60, REL_TOL, "brute", block=5,
                                                           with_stats=True, count_bounded=True))(src, tgt)
    assert float(counted[5]) == candidates  # the XLA-only count is what the kernel evaluated
    # certified re-use: the same starts bitwise, fewer points searched and candidates evaluated; the XLA
    # count path again counts exactly what the kernel did
    cert = jax.jit(lambda a, b: A.icp_exhaustive_device(a, m, b, m, r0, t0, 60, REL_TOL, "pallas", block=5,
                                                        with_stats=True, certify=True))(src, tgt)
    for k in range(4):  # certificates change no answer: the same kernel's starts bitwise
        np.testing.assert_array_equal(np.asarray(cert[k]), np.asarray(dev["pallas"][k]))
    assert float(cert[4]) == queries and float(dev["pallas"][6]) == queries
    assert 0 < float(cert[6]) < 0.7 * queries and 0 < float(cert[5]) < candidates, [float(x) for x in cert[4:]]
    counted = jax.jit(lambda a, b: A.icp_exhaustive_device(a, m, b, m, r0, t0, 60, REL_TOL, "brute", block=5,
                                                           with_stats=True, count_bounded=True, certify=True))(src, tgt)
    got, want = [float(x) for x in counted[4:]], [float(x) for x in cert[4:]]
    if all(np.array_equal(np.asarray(dev["brute"][k]), np.asarray(dev["pallas"][k])) for k in range(4)):
        assert got == want
    else:  # the count path follows the brute force's trajectory, which parted at a near tie (above)
        np.testing.assert_allclose(got, want, rtol=1e-3)
    # clouds off the origin (the kernel works in the target's centred frame, the memo in the caller's):
    # the same starts as without certificates (here the tiled brute force, on uncentred coordinates,
    # parts from both kernels at a near tie: 8e-8 m, iteration 41 of start 4), and as many certified
    off = jnp.float32([0.05, -0.03, 0.02])
    kern_o, cert_o = (jax.jit(lambda a, b, c=c: A.icp_exhaustive_device(a, m, b, m, r0, t0, 60, REL_TOL, "pallas",
                                                                         block=5, with_stats=True, certify=c))(
        src + off, tgt + off) for c in (False, True))
    for k in range(4):
        np.testing.assert_array_equal(np.asarray(cert_o[k]), np.asarray(kern_o[k]))
    assert float(cert_o[6]) < 0.7 * float(cert_o[4]), [float(x) for x in cert_o[4:]]
    assert len(set(np.asarray(host[3]).tolist())) > 1  # starts converge at different iterations


def test_engine_choice_and_coarse_to_fine_is_named():
    """The library's default is the exhaustive procedure, as the CLI's (conf/align/exhaustive.yaml builds
    exactly ``AlignConfig()``); the pruned schedule only by name (``AlignConfig.coarse_to_fine()``, exactly
    conf/align/coarse_to_fine.yaml)."""
    from jaxeval.config import load

    assert A.AlignConfig().engine_resolved() == "exhaustive"
    assert A.AlignConfig.coarse_to_fine().engine_resolved() == "coarse_to_fine"
    full = A.AlignConfig(stages=(A.Stage(0, 0, 100, 1),))
    assert full.engine_resolved() == "exhaustive"  # one full-resolution stage is the exhaustive procedure
    assert dataclasses.replace(full, stages=A.AlignConfig.coarse_to_fine().stages).engine_resolved() == "coarse_to_fine"
    assert dataclasses.replace(full, engine="coarse_to_fine").engine_resolved() == "coarse_to_fine"
    with pytest.raises(ValueError, match="engine"):
        dataclasses.replace(full, engine="fast").engine_resolved()
    import yaml
    from pathlib import Path

    conf = Path(__file__).resolve().parents[1] / "conf"
    ex = yaml.safe_load((conf / "align" / "exhaustive.yaml").read_text())
    assert ex["engine"] == "exhaustive" and len(ex["stages"]) == 1 and ex["n_starts"] == 512
    assert load(A.AlignConfig, ex, "align") == dataclasses.replace(A.AlignConfig(), engine="exhaustive")  # (auto: the same)
    c2f = yaml.safe_load((conf / "align" / "coarse_to_fine.yaml").read_text())
    assert load(A.AlignConfig, c2f, "align") == A.AlignConfig.coarse_to_fine()
    # a schedule of several stages is the pruned one (engine auto), with coarse_to_fine's basin dedupe
    assert A.AlignConfig(stages=A.AlignConfig.coarse_to_fine().stages).engine_resolved() == "coarse_to_fine"
    paper = (conf / "profile" / "paper.yaml").read_text()
    assert "override /align: exhaustive" in paper


def test_walk_engine_winners_through_d1_score_match_float64_reference(ycb):
    """The Delaunay walk engine (``nn_method="walk"``, the GPU default) at CI size, through the jitted D1
    scoring launch that builds the ground truths' graphs on the host (``accuracy.score``): the bowl, the mug
    and the cracker box in one batch, each winner within 0.1% of the float64 scipy exhaustive reference (or
    a second minimum of it within 0.1%), the reconstruction pre-scaled by the reference's scale. (Three
    objects at 1,000 points: the XLA walk on a CPU runs every round over the whole batch, ~12 s for five.)"""
    from jaxeval.metrics import accuracy

    n, s_ = 1000, 24
    names = OBJECTS[:3]
    cases = [_case(ycb, name, "noisy" if name in ("025_mug", "011_banana", "024_bowl") else "oracle", n)
             for name in names]
    rec = np.stack([s * (r - r.mean(0)) + r.mean(0) for _, r, s in cases]).astype(np.float32)
    gt = np.stack([g for g, _, _ in cases])
    b = len(cases)
    align = A.AlignConfig.exhaustive(s_, MAX_ITERS, REL_TOL, nn_method="walk", loop="device", estimate_scale=False)
    cfg = accuracy.D1Config(n_points=n, align=align, normal_consistency=False)
    ones, zeros = np.ones(b, bool), np.zeros((b, n, 3), np.float32)
    sig = np.ones((b, 3), np.float32)
    out = accuracy.score(rec, zeros, ones, sig, gt, zeros, ones, sig, cfg=cfg, mesh=None)
    for k, (name, (g, _, _)) in enumerate(zip(names, cases)):
        ref_rmse, _, _, ref_start, all_rmse, _ = align_exhaustive_batched_ref(rec[k], g, 1.0, s_, MAX_ITERS, REL_TOL)
        ours, start = float(out["align_rmse"][k]), int(out["align_start"][k])
        msg = (name, ours, ref_rmse, start, ref_start)
        assert abs(ours - ref_rmse) / ref_rmse < 1e-3, msg
        assert abs(all_rmse[start] - ref_rmse) / ref_rmse < 1e-3, msg


def test_walk_engine_equals_the_brute_force_engine(ycb, monkeypatch):
    """Start by start the walk engine gives the tiled brute-force engine's results within float32 rounding
    (the same neighbours, ties aside), evaluating far fewer candidates; its certified re-use skips most
    points and changes no result bit; traced without a graph it falls back to the brute force. The staged
    step (``JAXEVAL_WALK_MOMENTS=1``, ``JAXEVAL_WALK_SOLVER=horn``) and the sums in the walk
    (``JAXEVAL_WALK_SUMS=1``) give the same results within rounding, and the graph as sorted lists with scan
    bounds (``nn_walk.Lists``) every result bit with fewer candidates. Masked source points (weight 0) are
    not walked, in the default and the sums step: known answers, a source all masked (an invalid item, or
    a launch's filler: ``accuracy.score_batches``) evaluates no candidate and searches no point, and every
    start stops at its first step; with every seventh point masked the winner is the brute force's on the
    same mask, its RMSE within float32 rounding (a slowly creeping start may stop a few iterations apart:
    the convergence test sees the two engines' rounding)."""
    g, r, s = _case(ycb, "011_banana", "noisy", 400)
    src, tgt = jnp.asarray(s * (r - r.mean(0))), jnp.asarray(g - g.mean(0))
    m = jnp.ones(400, bool)
    r0 = A.quat_to_matrix(jnp.asarray(A.super_fibonacci(12), jnp.float32))
    t0 = jnp.zeros((12, 3))
    from jaxeval.geometry import nn_walk as NW

    graph = jax.tree_util.tree_map(jnp.asarray, NW.build(np.asarray(tgt), np.ones(400, bool)))

    def program(nn, certify=None, with_graph=True, layout=None):  # one compile, any source mask
        fn = lambda a, am, b_, gr: A.icp_exhaustive_device(a, am, b_, m, r0, t0, 60, REL_TOL, nn,  # noqa: E731
                                                           block=5, with_stats=True, certify=certify,
                                                           graph=gr if with_graph else None)
        jf = jax.jit(fn)
        return lambda am=m: jf(src, am, tgt, graph if layout is None else layout)  # noqa: E731

    def run(nn, certify=None, with_graph=True, layout=None):
        return program(nn, certify, with_graph, layout)()

    def weightless(walk_program, brute_program):  # the masked-source known answers (docstring)
        none = walk_program(jnp.zeros(400, bool))
        assert float(none[5]) == 0.0 and float(none[6]) == 0.0 and np.all(np.asarray(none[3]) <= 1)
        some = jnp.asarray(np.arange(400) % 7 != 0)
        w, b_ = walk_program(some), brute_program(some)
        win = int(np.argmin(np.asarray(b_[2])))
        assert int(np.argmin(np.asarray(w[2]))) == win
        np.testing.assert_allclose(float(w[2][win]), float(b_[2][win]), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(w[0][win]), np.asarray(b_[0][win]), atol=2e-4)
        np.testing.assert_allclose(np.asarray(w[2]), np.asarray(b_[2]), rtol=5e-4)
        assert float(w[6]) <= float(w[4]) == float(b_[4])

    brute_p, walk_p = program("brute"), program("walk", False)
    brute, walk, cert = brute_p(), walk_p(), run("walk", True)
    weightless(walk_p, brute_p)
    np.testing.assert_allclose(np.asarray(walk[2]), np.asarray(brute[2]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(walk[0]), np.asarray(brute[0]), atol=2e-4)
    assert np.max(np.abs(np.asarray(walk[3]) - np.asarray(brute[3]))) <= 1
    queries, candidates = float(walk[4]), float(walk[5])
    assert queries == float(brute[4]) > 0 and 0 < candidates < 0.2 * queries * 400
    for k in range(4):
        np.testing.assert_array_equal(np.asarray(cert[k]), np.asarray(walk[k]))
    assert float(cert[6]) < 0.7 * queries and float(cert[5]) < candidates
    # the sorted lists with scan bounds (nn_walk.Lists): the same neighbours, so every result bit, and fewer
    # candidates; no certificates on them (their d2 is not the second nearest distance)
    lists = jax.tree_util.tree_map(jnp.asarray, NW.build(np.asarray(tgt), np.ones(400, bool), lists=True))
    on_lists = run("walk", False, layout=lists)
    for k in range(4):
        np.testing.assert_array_equal(np.asarray(on_lists[k]), np.asarray(walk[k]))
    assert float(on_lists[4]) == queries and float(on_lists[5]) < 0.4 * candidates  # measured 0.25
    with pytest.raises(ValueError, match="second nearest"):
        run("walk", True, layout=lists)
    fallback = run("walk", with_graph=False)
    for k in range(4):
        np.testing.assert_array_equal(np.asarray(fallback[k]), np.asarray(brute[k]))
    monkeypatch.setattr(A, "WALK_MOMENTS", True)
    monkeypatch.setattr(A, "WALK_SOLVER", "horn")
    staged = run("walk")
    np.testing.assert_allclose(np.asarray(staged[2]), np.asarray(brute[2]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(staged[0]), np.asarray(brute[0]), atol=2e-4)
    assert np.max(np.abs(np.asarray(staged[3]) - np.asarray(brute[3]))) <= 1
    assert float(staged[4]) == queries
    monkeypatch.setattr(A, "WALK_SUMS", True)  # the sums inside the search (nn_walk.walk_sums; XLA's form here)
    sums_p = program("walk")
    sums = sums_p()
    weightless(sums_p, brute_p)
    np.testing.assert_allclose(np.asarray(sums[2]), np.asarray(staged[2]), rtol=2e-6)
    np.testing.assert_allclose(np.asarray(sums[0]), np.asarray(staged[0]), atol=2e-5)
    np.testing.assert_array_equal(np.asarray(sums[3]), np.asarray(staged[3]))
    assert float(sums[4]) == queries and float(sums[6]) == float(staged[6]) and float(sums[5]) <= float(staged[5])


def test_fused_fit_equals_the_dot_fit(ycb):
    """The walk engine's fit without dots (``kabsch``/``_move`` with ``fused``, A.FUSED_FIT) recovers a known
    rigid transform of a real YCB cloud as the dot version does, and both agree within float32 rounding
    on a weighted fit to another sample set (the correspondences of an ICP step)."""
    g, r, _ = _case(ycb, "025_mug", "noisy", 400)
    src = jnp.asarray(r - r.mean(0), jnp.float32)
    rot = A.quat_to_matrix(jnp.asarray([0.3, -0.5, 0.6, 0.55], jnp.float32) / np.linalg.norm([0.3, -0.5, 0.6, 0.55]))
    t = jnp.asarray([0.01, -0.02, 0.005], jnp.float32)
    w = jnp.asarray((np.arange(400) % 7 != 0).astype(np.float32))  # some points masked out
    for fused in (False, True):
        r_, t_ = A.kabsch(src, src @ rot.T + t, w, fused)
        np.testing.assert_allclose(np.asarray(r_), np.asarray(rot), atol=2e-6)
        np.testing.assert_allclose(np.asarray(t_), np.asarray(t), atol=2e-7)
    tgt = jnp.asarray(g - g.mean(0), jnp.float32)
    dot, fus = A.kabsch(src, tgt, w), A.kabsch(src, tgt, w, True)
    np.testing.assert_allclose(np.asarray(fus[0]), np.asarray(dot[0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(fus[1]), np.asarray(dot[1]), atol=1e-7)
    rs, ts = jnp.stack([rot, dot[0]]), jnp.stack([t, dot[1]])
    np.testing.assert_allclose(np.asarray(A._move(src, rs, ts, True)), np.asarray(A._move(src, rs, ts)), atol=1e-7)


def test_fit_from_moments_equals_the_fit_from_neighbours(ycb):
    """The walk engine's step from kept sums (``A.moments`` -> ``A.fit_moments``, A.WALK_MOMENTS) equals the
    fit from the gathered neighbours (``A._fit``) and ``A._rmse`` within float32 rounding, on a real YCB
    source against its ground truth with some points masked out and a target far from the origin (the sums
    are taken about the target's centroid), with either rotation solve; known answer: correspondences of
    a rigidly moved copy give that transform back."""
    g, r, _ = _case(ycb, "025_mug", "noisy", 400)
    src = jnp.asarray(r - r.mean(0), jnp.float32)
    mask = jnp.asarray(np.arange(400) % 7 != 0)
    tgt = jnp.asarray(g + [0.4, -0.3, 1.2], jnp.float32)  # a camera-frame offset
    # jitted as the engine runs them (eager, each primitive would compile on its own: ~4x the compile time)
    fit_moments, fit = jax.jit(A.fit_moments, static_argnums=2), jax.jit(A._fit, static_argnums=(4, 5))
    moments, moment_basis = jax.jit(A.moments), jax.jit(A.moment_basis)
    rng = np.random.default_rng(0)
    idx = jnp.asarray(rng.integers(0, 400, size=(6, 400)), jnp.int32)
    basis = moment_basis(src, mask, tgt, jnp.ones(400, bool))
    rs = A.quat_to_matrix(jnp.asarray(A.super_fibonacci(6), jnp.float32))
    ts = jnp.asarray(rng.normal(scale=0.01, size=(6, 3)), jnp.float32)
    moved = A._move(src, rs, ts, True)
    rmse, mom = moments(basis, tgt, idx, moved)
    np.testing.assert_allclose(np.asarray(rmse), np.asarray(A._rmse(moved, tgt, idx, mask)), rtol=1e-6)
    for solver in ("svd", "horn"):
        r_m, t_m = fit_moments(basis, mom, solver)
        r_i, t_i, _ = fit(src, mask, tgt, idx, True, solver)
        np.testing.assert_allclose(np.asarray(r_m), np.asarray(r_i), atol=2e-5)
        np.testing.assert_allclose(np.asarray(t_m), np.asarray(t_i), atol=2e-6)
    rot = A.quat_to_matrix(jnp.asarray([0.3, -0.5, 0.6, 0.55], jnp.float32) / np.linalg.norm([0.3, -0.5, 0.6, 0.55]))
    copy = src @ rot.T + jnp.asarray([0.4, -0.3, 1.2], jnp.float32)
    basis = moment_basis(src, mask, copy, jnp.ones(400, bool))
    ident = jnp.arange(400, dtype=jnp.int32)[None]
    rmse, mom = moments(basis, copy, ident, copy[None])
    assert float(rmse[0]) == 0.0
    r_m, t_m = fit_moments(basis, mom, "horn")
    np.testing.assert_allclose(np.asarray(r_m[0]), np.asarray(rot), atol=2e-6)
    np.testing.assert_allclose(np.asarray(t_m[0]), [0.4, -0.3, 1.2], atol=2e-6)


def test_walk_fit_resolves_per_backend(monkeypatch):
    """``A.walk_fit`` (the walk engine's step): "auto" gives the staged step (kept sums, Horn) on a GPU and the
    batch-stable fit (neighbours, SVD) elsewhere; the environment's switches override either way, and the
    sums in the kernel imply kept sums."""
    monkeypatch.setattr(A, "WALK_MOMENTS", None)
    monkeypatch.setattr(A, "WALK_SOLVER", "auto")
    monkeypatch.setattr(A, "WALK_SUMS", False)
    assert jax.default_backend() == "cpu"
    assert A.walk_fit() == {"moments": False, "sums": False, "solver": "svd"}
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert A.walk_fit() == {"moments": True, "sums": False, "solver": "horn"}
    monkeypatch.setattr(A, "WALK_MOMENTS", False)
    monkeypatch.setattr(A, "WALK_SOLVER", "horn_xla")
    assert A.walk_fit() == {"moments": False, "sums": False, "solver": "horn_xla"}
    monkeypatch.setattr(A, "WALK_SUMS", True)
    assert A.walk_fit()["moments"] is True

@pytest.mark.parametrize("arithmetic", ["batch_stable", "moments_horn",
                                        pytest.param("sums_horn", marks=pytest.mark.slow)])  # sums: off, staged
def test_walk_engine_under_vmap_equals_one_object_at_a_time(ycb, monkeypatch, arithmetic):
    """vmapped over objects (as ``accuracy.score_kernel`` batches them) the walk engine gives each object's
    own results and search counts, though its loops then run to the longest object's count: the walk
    skips the points of converged starts and of blocks past an object's own count (``inactive``); known
    answer: such skips are counted, so fewer points are searched than point-iterations run. Under the
    named axis (``A.OBJECTS``) the loops' trip counts are uniform (``A.uniform_trips``), so the compiled
    program selects no [B, starts, n] neighbour indices between trips (an unnamed vmap does).
    "batch_stable" (the default: the fit from the neighbours with the SVD), whose float32 arithmetic does
    not depend on the batch's shape on a CPU, so everything is bitwise equal. "moments_horn"
    (``JAXEVAL_WALK_MOMENTS=1``, ``JAXEVAL_WALK_SOLVER=horn``): XLA fuses their elementwise chains and sums
    differently for another batch shape, so R, t and the RMSE may move by float32 rounding; iterations and
    search counts stay exact here. "sums_horn": the same with the sums taken in the search
    (``JAXEVAL_WALK_SUMS=1``; ``nn_walk.walk_sums_xla`` here)."""
    from jaxeval.geometry import nn_walk as NW

    staged = arithmetic != "batch_stable"
    monkeypatch.setattr(A, "WALK_MOMENTS", staged)
    monkeypatch.setattr(A, "WALK_SUMS", arithmetic == "sums_horn")
    monkeypatch.setattr(A, "WALK_SOLVER", "horn" if staged else "svd")

    cases = [_case(ycb, name, "noisy", 400) for name in ("011_banana", "025_mug")]
    src = jnp.asarray(np.stack([s * (r - r.mean(0)) for g, r, s in cases]))
    tgt = jnp.asarray(np.stack([g - g.mean(0) for g, r, s in cases]))
    m = jnp.ones(400, bool)
    r0 = A.quat_to_matrix(jnp.asarray(A.super_fibonacci(12), jnp.float32))
    t0 = jnp.zeros((12, 3))
    graphs = jax.tree_util.tree_map(jnp.asarray, NW.build_many([np.asarray(x) for x in tgt], [np.ones(400, bool)] * 2))
    fn = lambda a, b_, gr: A.icp_exhaustive_device(a, m, b_, m, r0, t0, 60, REL_TOL, "walk", block=5,  # noqa: E731
                                                   with_stats=True, graph=gr)
    compiled = jax.jit(jax.vmap(fn, axis_name=A.OBJECTS)).lower(src, tgt, graphs).compile()
    if A.UNIFORM_TRIPS:
        assert not re.findall(r"= s32\[2,15,400\]\S* select\(", compiled.as_text())  # 12 starts in blocks of 5
    both = compiled(src, tgt, graphs)
    iters = []
    for i in range(2):
        one = jax.jit(fn)(src[i], tgt[i], jax.tree_util.tree_map(lambda x: x[i], graphs))
        for k in range(7):
            if staged and k < 3:  # R, t (metres), RMSE: float32 rounding, carried over up to 60 iterations
                tol = dict(rtol=1e-5, atol=1e-9) if k == 2 else dict(rtol=1e-6, atol=2e-6)
                np.testing.assert_allclose(np.asarray(both[k][i]), np.asarray(one[k]), **tol)
            else:
                np.testing.assert_array_equal(np.asarray(both[k][i]), np.asarray(one[k]))
        assert float(one[6]) < float(one[4])  # converged starts inside live blocks were not walked
        iters.append(np.asarray(one[3]))
    assert not np.array_equal(np.sort(iters[0]), np.sort(iters[1]))  # the two loops differ in length
