"""Synthetic object set and probe reconstruction models (all lengths in metres)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from jaxeval.datasets.base import ObjectRecord, Scene, load_mesh
from jaxeval.datasets.probes import PROBES, make_probe, random_similarity, undo_similarity
from jaxeval.datasets.synthetic import KINDS, SyntheticObjects, generate_objects, make_object

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
YCB_NAMES = ("006_mustard_bottle", "025_mug")


@pytest.fixture(scope="module")
def objects() -> dict[str, trimesh.Trimesh]:
    return generate_objects(len(KINDS), seed=0)


def _scene(object_id: str, dataset: str = "synthetic") -> tuple[Scene, ObjectRecord]:
    obj = ObjectRecord(object_id)
    return Scene(dataset=dataset, scene_id=None, objects=[obj]), obj


def _in_gt_frame(out: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(undo_similarity(out), out.faces, process=False)


def _surface_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Exact unsigned distance [n] from points to the mesh surface, and the side sign [n] (+1 outside)."""
    closest, dist, tri = trimesh.proximity.closest_point(mesh, points)
    side = np.sign(np.einsum("ij,ij->i", points - closest, mesh.face_normals[tri]))
    return dist, side


# ---------------------------------------------------------------------------------------------
# synthetic objects


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_kind_is_a_valid_solid(seed):
    objs = generate_objects(2 * len(KINDS), seed)
    assert {oid.split("_", 1)[1] for oid in objs} == set(KINDS)
    for oid, mesh in objs.items():
        assert mesh.is_watertight and mesh.is_winding_consistent, oid
        assert mesh.body_count == 1, oid
        assert mesh.volume > 0, oid
        assert len(mesh.faces) <= 6000, (oid, len(mesh.faces))
        ext = mesh.extents
        assert 0.02 <= ext.max() <= 0.26 and ext.min() >= 0.01, (oid, ext)
        lo, hi = mesh.bounds
        assert lo[2] == pytest.approx(0.0, abs=1e-12), oid  # rests on z = 0
        np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-12)


def test_ids_cycle_kinds_and_extend():
    small, large = generate_objects(3, 7), generate_objects(len(KINDS) + 2, 7)
    assert list(large)[: len(KINDS)] == [f"{i:03d}_{k}" for i, k in enumerate(KINDS)]
    assert list(large)[-1] == f"{len(KINDS) + 1:03d}_{KINDS[1]}"
    for oid, mesh in small.items():  # object i depends only on (seed, i)
        np.testing.assert_array_equal(mesh.vertices, large[oid].vertices)
    with pytest.raises(ValueError):
        make_object("spaceship", np.random.default_rng(0))


def test_generation_is_deterministic(objects):
    again = generate_objects(len(KINDS), seed=0)
    other = generate_objects(len(KINDS), seed=1)
    for oid, mesh in objects.items():
        assert mesh.vertices.tobytes() == again[oid].vertices.tobytes()
        np.testing.assert_array_equal(mesh.faces, again[oid].faces)
        assert mesh.vertices.shape != other[oid].vertices.shape or not np.allclose(mesh.vertices, other[oid].vertices)


def test_dataset_cache_is_exact(tmp_path):
    n, seed = len(KINDS), 3
    ds = SyntheticObjects(n=n, seed=seed, cache_dir=tmp_path)
    scenes = list(ds.scenes())
    assert [s.objects[0].object_id for s in scenes] == list(generate_objects(n, seed))
    assert all(s.dataset == "synthetic" and s.scene_id is None and len(s.objects) == 1 for s in scenes)
    fresh = generate_objects(n, seed)
    for oid in fresh:
        ds.gt_mesh(oid)
    folder = tmp_path / f"seed{seed}_n{n}"
    assert sorted(p.stem for p in folder.glob("*.ply")) == sorted(fresh)
    (folder / f"001_{KINDS[1]}.ply").unlink()  # a missing file is regenerated
    cached = SyntheticObjects(n=n, seed=seed, cache_dir=tmp_path)
    for oid, mesh in fresh.items():
        got = cached.gt_mesh(oid)
        assert got.vertices.dtype == np.float64
        assert got.vertices.tobytes() == mesh.vertices.tobytes(), oid
        np.testing.assert_array_equal(got.faces, mesh.faces)
    for oid, mesh in fresh.items():  # and the regenerated file reads back exactly too
        assert load_mesh(folder / f"{oid}.ply").vertices.tobytes() == mesh.vertices.tobytes()
    with pytest.raises(KeyError):
        cached.gt_mesh("999_box")


# ---------------------------------------------------------------------------------------------
# probes


def test_random_similarity_ranges():
    rng = np.random.default_rng(0)
    for _ in range(200):
        s, R, t = random_similarity(rng)
        assert 0.5 <= s <= 2.0 and np.linalg.norm(t) <= 0.5
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_make_probe_validation():
    assert set(PROBES) >= {"oracle", "noisy", "smoothed", "inflated", "convex_hull", "flat_base_removed"}
    p = make_probe("noisy", seed=4, sigma=0.002)
    assert (p.name, p.units, p.seed, p.sigma) == ("noisy", "m", 4, 0.002)
    with pytest.raises(ValueError, match="unknown probe"):
        make_probe("perfect")
    with pytest.raises(ValueError, match="unknown parameter"):
        make_probe("oracle", sigma=0.1)


SCENE_FREE = sorted(n for n, cls in PROBES.items() if not cls.needs_scene)  # scene probes: tests/test_scenes.py


@pytest.mark.parametrize("name", SCENE_FREE)
def test_probe_deterministic_and_framed(objects, name):
    for oid, gt in list(objects.items())[:4]:
        scene, obj = _scene(oid)
        a = make_probe(name, seed=1).reconstruct(scene, obj, gt)
        b = make_probe(name, seed=1).reconstruct(scene, obj, gt.copy())
        c = make_probe(name, seed=2).reconstruct(scene, obj, gt)
        assert a.vertices.tobytes() == b.vertices.tobytes()
        np.testing.assert_array_equal(a.faces, b.faces)
        sim_a, sim_c = a.metadata["probe_similarity"], c.metadata["probe_similarity"]
        assert sim_a["scale"] != sim_c["scale"]
        np.testing.assert_allclose(sim_a["matrix"][:3, :3], sim_a["scale"] * sim_a["R"])
        assert not np.allclose(a.bounds, gt.bounds, atol=1e-3)  # moved into its own frame
    np.testing.assert_array_equal(gt.vertices, generate_objects(len(KINDS), 0)[oid].vertices)  # gt untouched
    other_scene, other_obj = _scene(list(objects)[1])
    d = make_probe(name, seed=1).reconstruct(other_scene, other_obj, gt)
    assert d.metadata["probe_similarity"]["scale"] != a.metadata["probe_similarity"]["scale"]


def _check_oracle(gt: trimesh.Trimesh, out: trimesh.Trimesh, n: int = 3000) -> None:
    rec = _in_gt_frame(out)
    assert len(rec.vertices) > len(gt.vertices)
    assert rec.area == pytest.approx(gt.area, rel=1e-9)
    # every gt vertex is a reconstruction vertex, and both surfaces lie on each other (exact distances)
    dv, _ = cKDTree(rec.vertices).query(gt.vertices)
    assert dv.max() < 1e-9
    d_rec, _ = _surface_distance(rec.sample(n, seed=0), gt)
    d_gt, _ = _surface_distance(gt.sample(n, seed=1), rec)
    assert max(d_rec.max(), d_gt.max()) < 1e-6


def test_oracle_surface_equals_gt(objects):
    for oid, gt in objects.items():
        scene, obj = _scene(oid)
        out = make_probe("oracle").reconstruct(scene, obj, gt)
        assert out.is_watertight
        _check_oracle(gt, out)


def _check_inflated(gt: trimesh.Trimesh, out: trimesh.Trimesh, offset: float, outside: float = 0.97) -> None:
    dist, side = _surface_distance(_in_gt_frame(out).sample(3000, seed=0), gt)
    assert abs(np.median(dist) - offset) < 0.1 * offset
    assert np.mean(side > 0) > outside


def test_inflated_is_an_outward_offset(objects):
    for offset in (0.006, 0.003):
        for oid, gt in objects.items():
            scene, obj = _scene(oid)
            _check_inflated(gt, make_probe("inflated", offset=offset).reconstruct(scene, obj, gt), offset)


def _check_noisy(gt: trimesh.Trimesh, out: trimesh.Trimesh, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    rec = _in_gt_frame(out)
    disp = np.linalg.norm(rec.vertices - gt.vertices, axis=1)  # same tessellation: per-vertex displacement
    dist, _ = _surface_distance(rec.vertices, gt)
    return disp, dist


def test_noisy_matches_sigma(objects):
    sigma = 0.001
    disp, dist = [], []
    for oid, gt in objects.items():
        scene, obj = _scene(oid)
        a, b = _check_noisy(gt, make_probe("noisy", sigma=sigma).reconstruct(scene, obj, gt), sigma)
        disp.append(a)
        dist.append(b)
    disp, dist = np.concatenate(disp), np.concatenate(dist)
    assert np.sqrt(np.mean(disp**2)) == pytest.approx(sigma, rel=0.05)
    assert 0.6 * sigma < np.sqrt(np.mean(dist**2)) <= 1.05 * sigma  # at edges the normal is oblique


def test_smoothed_convex_hull_and_open_base(objects):
    for oid, gt in objects.items():
        scene, obj = _scene(oid)
        sm = _in_gt_frame(make_probe("smoothed").reconstruct(scene, obj, gt))
        assert sm.is_watertight and len(sm.faces) == len(gt.faces)
        d, _ = _surface_distance(sm.sample(1000, seed=0), gt)
        assert 1e-6 < np.mean(d) < 0.002

        hull = _in_gt_frame(make_probe("convex_hull").reconstruct(scene, obj, gt))
        assert hull.is_watertight and hull.is_convex
        assert hull.volume >= gt.volume * (1 - 1e-9)

        out = make_probe("flat_base_removed").reconstruct(scene, obj, gt)
        assert not out.is_watertight, oid
        assert 0.5 * len(gt.faces) < len(out.faces) < len(gt.faces)
        base = _in_gt_frame(out)
        assert base.bounds[0][2] >= -1e-9  # nothing added below the object


# ---------------------------------------------------------------------------------------------
# real YCB meshes


@pytest.fixture(scope="module")
def ycb_meshes() -> dict[str, trimesh.Trimesh]:
    paths = {n: SHARED_DATA / "ycb_models" / n / "nontextured.ply" for n in YCB_NAMES}
    paths = {n: p for n, p in paths.items() if p.exists()}
    if not paths:
        pytest.skip(f"no YCB models under {SHARED_DATA}")
    return {n: load_mesh(p) for n, p in paths.items()}


def test_probes_on_ycb(ycb_meshes):
    for name, gt in ycb_meshes.items():
        scene, obj = _scene(name, dataset="ycbv")
        outs = {}
        for probe in SCENE_FREE:
            outs[probe] = make_probe(probe, seed=5).reconstruct(scene, obj, gt)
            again = make_probe(probe, seed=5).reconstruct(scene, obj, gt)
            assert outs[probe].vertices.tobytes() == again.vertices.tobytes(), (name, probe)
        _check_oracle(gt, outs["oracle"], n=1500)
        # the YCB mug's foot groove is narrower than the offset, so some offset sheet crosses into it
        _check_inflated(gt, outs["inflated"], 0.006, outside=0.9)
        disp, _ = _check_noisy(gt, outs["noisy"], 0.001)
        assert np.sqrt(np.mean(disp**2)) == pytest.approx(0.001, rel=0.05)
        assert not outs["flat_base_removed"].is_watertight
        assert len(outs["flat_base_removed"].faces) < len(gt.faces)


def test_scene_probes_need_a_scene(objects):
    """On object-only datasets a scene probe raises a clear error (the runner records recon_error)."""
    oid, gt = next(iter(objects.items()))
    scene, obj = _scene(oid)
    with pytest.raises(ValueError, match="needs a scene"):
        make_probe("visible_only").reconstruct(scene, obj, gt)
