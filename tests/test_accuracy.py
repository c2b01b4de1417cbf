"""D1 end to end on real meshes: known answers of the probe models and a real InstantMesh output."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import jaxeval
from jaxeval.datasets.base import ObjectRecord, Scene, load_mesh
from jaxeval.datasets.probes import make_probe
from jaxeval.geometry.align import AlignConfig
from jaxeval.metrics import accuracy
from jaxeval.validate import mesh_flags, mesh_problem
from reference import chamfer_ref

SCENE = Scene("ycb", None, [])


def d1_of(gt, rec, cfg: accuracy.D1Config, seed: int = 0) -> dict:
    keys = lambda s: jax.vmap(jax.random.key)(np.asarray([s], np.uint32))  # noqa: E731
    out = accuracy.d1(keys(seed), keys(seed + 1), jaxeval.mesh_batch([gt]), jaxeval.mesh_batch([rec]), cfg)
    return accuracy.columns(out, 0, cfg)


# the pruned schedule, named (the metric's scoring at the protocol's sampling is what these tests check; the
# exhaustive procedure's winners: test_align_exact.py)
CFG = accuracy.D1Config(n_points=10_000, align=AlignConfig.coarse_to_fine(n_starts=64))


@pytest.mark.parametrize("name", ["006_mustard_bottle", pytest.param("025_mug", marks=pytest.mark.slow)])
def test_oracle_passes_at_sampling_floor_and_inflated_fails_at_metric_scale(ycb, name):
    gt = ycb(name)
    # the sampling floor: two independent 10k samplings of the same surface
    a, _ = jaxeval.sample_surface(jaxeval.mesh_batch([gt]), jax.random.key(10), n=10_000)
    b, _ = jaxeval.sample_surface(jaxeval.mesh_batch([gt]), jax.random.key(11), n=10_000)
    floor = chamfer_ref(np.asarray(a.points[0]), np.asarray(b.points[0]))["cd"]
    oracle = d1_of(gt, make_probe("oracle", seed=0).reconstruct(SCENE, ObjectRecord(name), gt), CFG)
    assert oracle["d1_pass"] and oracle["cd"] < 1.15 * floor, (oracle["cd"], floor)
    # metric-scale protocol (scale known, as for RGB-D models): a 6 mm offset surface fails D1
    metric = dataclasses.replace(CFG, align=dataclasses.replace(CFG.align, estimate_scale=False))
    probe = make_probe("inflated", seed=0, offset=0.006, scale_min=1.0, scale_max=1.0)
    inflated = d1_of(gt, probe.reconstruct(SCENE, ObjectRecord(name), gt), metric)
    assert not inflated["d1_pass"] and 0.005 < inflated["cd"] < 0.0075, inflated["cd"]


def test_scale_estimation_absorbs_part_of_an_inflation(ycb):
    """Documented behaviour of the paper's protocol: PCA scale shrinks an inflated mesh back towards
    the ground truth, so a uniform offset costs less Chamfer than its size."""
    gt = ycb("005_tomato_soup_can")
    rec = make_probe("inflated", seed=0, offset=0.006).reconstruct(SCENE, ObjectRecord("005"), gt)
    row = d1_of(gt, rec, CFG)
    assert row["align_scale"] < 1.0 / rec.metadata["probe_similarity"]["scale"]
    assert row["cd"] < 0.006


def test_instantmesh_mustard_scores_plausibly(ycb, shared_data):
    gt = ycb("006_mustard_bottle")
    rec = load_mesh(shared_data / "recon_samples" / "instantmesh_mustard" / "mustard.obj")
    assert mesh_problem(rec) is None
    assert any(f.startswith("rec_components_") for f in mesh_flags(rec, "rec"))  # 22 floating bits
    row = d1_of(gt, rec, accuracy.D1Config(align=AlignConfig.coarse_to_fine(n_starts=128)))
    # a real single-view reconstruction of a mustard bottle: a few millimetres, not centimetres
    assert 0.001 < row["cd"] < 0.012, row["cd"]
    assert 0.5 < row["align_scale"] * np.ptp(rec.vertices, 0).max() / np.ptp(gt.vertices, 0).max() < 2.0
    assert row["fscore_10mm"] > 0.5


def test_fps_sampling_agrees_with_area_sampling(ycb):
    """The paper's appendix: area-weighted and farthest-point sampling give similar Chamfer."""
    gt = ycb("025_mug")
    rec = make_probe("noisy", seed=0, sigma=0.002).reconstruct(SCENE, ObjectRecord("025"), gt)
    small = accuracy.D1Config(n_points=3000, align=AlignConfig.coarse_to_fine(n_starts=64))
    area = d1_of(gt, rec, small)["cd"]
    fps = d1_of(gt, rec, dataclasses.replace(small, sampling="fps"))["cd"]
    assert abs(area - fps) / area < 0.25


def test_score_batches_fills_with_invalid_copies(ycb):
    """``accuracy.score_batches`` scores n items in launches of ``batch``; the last launch's filler are copies
    marked invalid, which the exhaustive walk engine does not walk. Known answer: an item's columns are
    bitwise those of the same item in a full launch of real items (the filler changes no other object's
    arithmetic), and a filler slot scored on its own reports sample_ok False and a winner that stopped at
    its first step."""
    cfg = accuracy.D1Config(n_points=300, align=AlignConfig.exhaustive(n_starts=8, max_iters=30, nn_method="walk"))
    names = ["011_banana", "025_mug", "006_mustard_bottle"]
    smp = accuracy.sample_meshes([ycb(n) for n in names] * 2, list(range(6)), cfg)
    stack = lambda rows: [np.stack([s[f] for s in rows]) for f in range(4)]  # noqa: E731
    rec, gt = stack(smp[:3]), stack(smp[3:])
    out = accuracy.score_batches(rec, gt, cfg, 2)  # launches [0, 1] and [2, filler]
    full = accuracy.score_batches([a[[2, 0]] for a in rec], [a[[2, 0]] for a in gt], cfg, 2)  # item 2 among real ones
    assert all(len(v) == 3 for v in out.values())
    for k in out:
        np.testing.assert_array_equal(out[k][2], full[k][0], err_msg=k)
    r = [a[[2, 2]] for a in rec]
    r[2] = np.array([True, False])
    one = accuracy.score(*r, *[a[[2, 2]] for a in gt], cfg=cfg)
    assert bool(one["sample_ok"][0]) and not bool(one["sample_ok"][1])
    assert int(one["align_iters"][1]) <= 1
    for k in ("align_R", "align_t", "align_rmse", "align_start"):
        np.testing.assert_array_equal(np.asarray(one[k])[0], full[k][0], err_msg=k)
