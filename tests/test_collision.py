"""D2 collisions (jaxeval.metrics.collision) on real YCB meshes against an independent reference:
trimesh's CollisionManager (python-fcl) for surface intersection plus trimesh ``contains`` (ray test,
float64) of every vertex for containment, and trimesh closest points for the depth."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxeval.metrics import collision as C

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def moved(mesh, t=(0.0, 0.0, 0.0), scale=1.0):
    """Copy of ``mesh`` scaled about its box centre and translated by ``t`` (metres)."""
    c = mesh.bounds.mean(0)
    v = (np.asarray(mesh.vertices) - c) * scale + c + np.asarray(t, float)
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def contact_offset(a, b, u, lo, hi):
    """Translation s along unit ``u`` at which b (moved by s u) first touches a, by bisection with
    FCL (b collides at ``lo``, is free at ``hi``), to 1e-7 m."""
    import fcl

    from jaxeval.metrics.collision_host import fcl_object

    oa, ob = fcl_object(a.vertices, a.faces), fcl_object(b.vertices, b.faces)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ob.setTranslation(mid * np.asarray(u, float))
        if fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
            lo = mid
        else:
            hi = mid
    return hi


def reference(a, b):
    """(intersects, a contains b, b contains a) by trimesh: CollisionManager + contains of all vertices."""
    mgr = trimesh.collision.CollisionManager()
    mgr.add_object("a", a)
    mgr.add_object("b", b)
    hit = bool(mgr.in_collision_internal())
    b_in_a = bool(a.contains(b.vertices).any()) and not hit
    a_in_b = bool(b.contains(a.vertices).any()) and not hit
    return hit, b_in_a, a_in_b


def reference_depth(a, b, n=20_000):
    """Deepest of a's surface samples and vertices inside b (float64 trimesh), metres."""
    pts = np.concatenate([trimesh.sample.sample_surface(a, n, seed=7)[0], a.vertices])
    inside = pts[b.contains(pts)]
    if len(inside) == 0:
        return 0.0
    return float(trimesh.proximity.closest_point(b, inside)[1].max())


@pytest.fixture(scope="module")
def cases(ycb):
    """Named pairs (a, b, expected collision, known depth or None). Boxes pushed face-first into each
    other: the flat face of one lies the push distance d below the flat face of the other, so every
    sample of it is at distance d from the other's surface (its side walls are farther), depth = d."""
    cracker, sugar = ycb("003_cracker_box"), ycb("004_sugar_box")
    x, z = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    sx = contact_offset(cracker, sugar, x, 0.0, 0.1)
    top = moved(sugar, (0.0, 0.0, 0.0))
    sz = contact_offset(cracker, top, z, 0.0, 0.3)
    mustard = ycb("006_mustard_bottle")
    return {
        "separated_2cm": (cracker, moved(sugar, (sx + 0.02) * x), False, None),
        "touching_0.1mm": (cracker, moved(sugar, (sx + 1e-4) * x), False, None),
        "overlap_x_3mm": (cracker, moved(sugar, (sx - 0.003) * x), True, 0.003),
        "overlap_x_5mm": (cracker, moved(sugar, (sx - 0.005) * x), True, 0.005),
        "overlap_z_4mm": (cracker, moved(sugar, (sz - 0.004) * z), True, 0.004),
        # a real, different object inside: the sugar box fits in the cracker box (74 um clearance)
        "sugar_inside_cracker": (cracker, sugar, True, None),
        # a 0.7 scaled copy of the (non-convex) mustard bottle inside the bottle
        "mustard_in_mustard": (moved(mustard, scale=0.7), mustard, True, None),
    }


@pytest.fixture(scope="module")
def evaluated(cases):
    cfg = C.D2Config(pair_distance_mm=50.0)  # 5 cm: the separated pair is tested too
    scenes = [C.SceneMeshes({"model": "copy", "scene_id": k}, [a, b], [a, b], ["a", "b"]) for k, (a, b, _, _) in
              cases.items()]
    pairs, srows = C.evaluate_scenes(scenes, cfg)
    return {r["scene_id"]: r for r in pairs}, {r["scene_id"]: r for r in srows}


def test_verdicts_agree_with_fcl_contains_reference(cases, evaluated):
    pairs, scenes = evaluated
    for name, (a, b, expected, _) in cases.items():
        r = pairs[name]
        hit, b_in_a, a_in_b = reference(a, b)
        assert (r["intersects"], r["contains_ab"], r["contains_ba"]) == (hit, b_in_a, a_in_b), name
        assert r["collision"] == (hit or b_in_a or a_in_b) == expected, name
        assert r["status"] == "ok" and r["flags"] == "", name
        # rec = gt copies: the control gives the same verdict
        assert (r["gt_collision"], r["gt_intersects"]) == (r["collision"], r["intersects"]), name
        assert scenes[name]["collision"] == scenes[name]["gt_collision"] == expected
        assert scenes[name]["d2_pass"] == (not expected)
    assert pairs["sugar_inside_cracker"]["contains_ab"] and not pairs["sugar_inside_cracker"]["intersects"]
    assert pairs["mustard_in_mustard"]["contains_ba"]


def test_depth_matches_known_offset(cases, evaluated):
    pairs, _ = evaluated
    for name, (a, b, _, d) in cases.items():
        r = pairs[name]
        if d is not None:
            assert abs(r["penetration_depth_m"] - d) < 5e-4, (name, r["penetration_depth_m"])
            assert abs(reference_depth(b, a) - d) < 5e-4, name  # the reference sees the same depth
            assert abs(r["depth_b_in_a_m"] - reference_depth(b, a)) < 3e-4, name
            assert r["intersection_volume_m3"] > 0
        elif not r["collision"]:
            assert r["penetration_depth_m"] == 0.0 and r["intersection_volume_m3"] == 0.0, name
    # containment: the depth of the inner object is its deepest point, the volume the inner volume
    r = pairs["sugar_inside_cracker"]
    sugar = cases["sugar_inside_cracker"][1]
    assert r["depth_b_in_a_m"] == pytest.approx(reference_depth(sugar, cases["sugar_inside_cracker"][0]), abs=1e-3)
    assert r["intersection_volume_m3"] == pytest.approx(sugar.volume, rel=1e-3)


def test_pair_selection_and_model_vs_control(cases, ycb):
    """Pairs are chosen on the GT (1 cm); the model verdict and the control sit side by side;
    a missing reconstruction gives a failed row and an incomplete scene, not a crash."""
    cracker, touching = cases["touching_0.1mm"][:2]
    far = cases["separated_2cm"][1]
    pushed = cases["overlap_x_5mm"][1]
    cfg = C.D2Config()
    cache = C.D2Cache()
    scenes = [
        C.SceneMeshes({"model": "good", "scene_id": "s"}, [cracker, touching], [cracker, touching], ["c", "s"]),
        C.SceneMeshes({"model": "bad", "scene_id": "s"}, [cracker, touching], [cracker, pushed], ["c", "s"]),
        C.SceneMeshes({"model": "lost", "scene_id": "s"}, [cracker, touching], [cracker, None], ["c", "s"]),
        C.SceneMeshes({"model": "good", "scene_id": "far"}, [cracker, far], [cracker, pushed], ["c", "s"]),
    ]
    pairs, srows = C.evaluate_scenes(scenes, cfg, cache)
    assert len(cache) == 2 and cache.geom_builds == 3  # GT built once per mesh object, shared by models
    assert [(r["model"], r["scene_id"]) for r in pairs] == [("good", "s"), ("bad", "s"), ("lost", "s")]
    good, bad, lost = pairs
    assert good["gt_distance_m"] == pytest.approx(1e-4, abs=2e-6)
    assert not good["collision"] and not good["gt_collision"]
    assert bad["collision"] and bad["intersects"] and not bad["gt_collision"]
    assert abs(bad["penetration_depth_m"] - 0.005 - 1e-4) < 5e-4
    assert lost["status"] == "missing_recon" and lost["collision"] is None and not lost["gt_collision"]
    s = {(r["model"], r["scene_id"]): r for r in srows}
    # 2 cm apart: no pair, so no D2 verdict (n/a with its reason), never a pass
    assert s[("good", "far")]["n_pairs"] == 0 and s[("good", "far")]["d2_pass"] is None
    assert s[("good", "far")]["d2_na_reason"] == "no_pairs"
    assert s[("lost", "s")]["status"] == "incomplete" and not s[("lost", "s")]["d2_pass"]
    assert s[("bad", "s")]["collision"] and not s[("bad", "s")]["gt_collision"]
    summary = {r["model"]: r for r in C.summarise(srows)}
    assert summary["bad"]["d2_collide_share"] == 1.0 and summary["good"]["d2_collide_share"] == 0.0
    assert summary["lost"]["n_incomplete"] == 1 and summary["lost"]["d2_collide_share"] == 1.0
    lo, hi = summary["good"]["d2_ci_low"], summary["good"]["d2_ci_high"]
    from jaxeval.stats import wilson_interval

    # "good" has two scenes, one without a pair: that one has no verdict and is counted apart
    assert summary["good"]["n_scenes"] == 2 and summary["good"]["n_scenes_no_pairs"] == 1
    assert (lo, hi) == wilson_interval(0, 1) and lo == 0.0 < hi
    assert summary["good"]["gt_collide_share"] == 0.0
    # a second call for another model reuses the cached GT: no new GT geometry, same control
    pairs2, _ = C.evaluate_scenes([C.SceneMeshes({"model": "bad2", "scene_id": "s"}, [cracker, touching],
                                                 [cracker, pushed], ["c", "s"])], cfg, cache)
    assert cache.geom_builds == 3 and pairs2[0]["gt_collision"] is False and pairs2[0]["collision"]


def test_open_and_multicomponent_reconstructions_get_a_verdict_and_flags(ycb):
    """Real model outputs (recon_samples): open meshes and many components, scaled to the YCB
    objects they stand in for and placed overlapping / touching them."""
    from jaxeval.datasets.base import load_mesh

    root = DATA / "recon_samples"
    recs = {k: load_mesh(root / p) for k, p in (("instantmesh", "instantmesh_mustard/mustard.obj"),
                                                ("sf3d", "sf3d_chair/mesh.glb"),
                                                ("triposr", "triposr_chair/mesh.obj"),
                                                ("trellis", "trellis_bicycle/sample.glb"))}
    mustard, cracker = ycb("006_mustard_bottle"), ycb("003_cracker_box")
    sx = contact_offset(cracker, mustard, np.array([1.0, 0, 0]), 0.0, 0.15)
    gt_m = moved(mustard, (sx + 5e-4, 0, 0))  # GT 0.5 mm apart

    def fit(rec, target):
        """rec scaled to target's largest extent and centred on it (frames differ: a crude placement)."""
        v = np.asarray(rec.vertices)
        s = target.extents.max() / np.ptp(v, 0).max()
        v = (v - v.min(0) - np.ptp(v, 0) / 2) * s + target.bounds.mean(0)
        return trimesh.Trimesh(v, rec.faces, process=False)

    scenes = []
    for name, rec in recs.items():
        scenes.append(C.SceneMeshes({"model": name, "scene_id": "0"}, [cracker, gt_m],
                                    [fit(rec, cracker), fit(rec, gt_m)], ["003", "006"]))
    pairs, srows = C.evaluate_scenes(scenes, C.D2Config(n_samples=512))
    assert len(pairs) == 4
    for r in pairs:
        assert r["status"] == "ok" and isinstance(r["collision"], bool), r
        assert r["gt_collision"] is False and r["gt_flags"] == ""
        closed = r["model"] in ("instantmesh", "sf3d")  # sf3d: watertight once seam vertices merge
        if closed:
            assert "containment_undefined" not in r["flags"] and r["contains_ab"] is not None
            assert math.isfinite(r["penetration_depth_m"])
        else:
            assert "containment_undefined_a_open" in r["flags"] and "containment_undefined_b_open" in r["flags"]
            assert r["contains_ab"] is None and r["contains_ba"] is None
            assert math.isnan(r["penetration_depth_m"]) and "volume_undefined_open" in r["flags"] or \
                not r["collision"]
        if r["model"] == "instantmesh":
            assert "components_capped" not in r["flags"]  # 23 components < max_components
        # the FCL verdict is there for every mesh, open or not; reference on the same meshes
        sc = next(s for s in scenes if s.scene_key["model"] == r["model"])
        mgr = trimesh.collision.CollisionManager()
        mgr.add_object("a", sc.rec[0])
        mgr.add_object("b", sc.rec[1])
        assert r["intersects"] == bool(mgr.in_collision_internal()), r["model"]
    assert all(s["status"] == "ok" for s in srows)


def test_bad_meshes_do_not_crash(ycb):
    cracker, sugar = ycb("003_cracker_box"), ycb("004_sugar_box")
    nan = trimesh.Trimesh(np.full((3, 3), np.nan), [[0, 1, 2]], process=False)
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int), process=False)
    sc = C.SceneMeshes({"model": "m", "scene_id": "0"}, [cracker, sugar, empty], [nan, sugar, sugar],
                       ["a", "b", "c"])
    pairs, srows = C.evaluate_scenes([sc], C.D2Config())
    assert len(pairs) == 1 and pairs[0]["status"] == "bad_recon" and "NaN" in pairs[0]["reason"]
    assert pairs[0]["gt_collision"] is True and pairs[0]["gt_contains_ab"]  # sugar sits inside cracker
    assert srows[0]["flags"] == "bad_gt_c" and srows[0]["status"] == "incomplete"


def test_ycbv_frames_ground_truth_control():
    """The ground-truth control on the two real YCB-Video frames (google_16k meshes moved into the
    YCB-Video frame by the fitted transforms), GT meshes at their annotated poses."""
    from jaxeval.datasets.ycbv import YCBVideo

    frames, models = DATA / "ycbv_frames", DATA / "ycb_models"
    if not frames.is_dir():
        pytest.skip("no YCB-Video frames")
    ds = YCBVideo(frames, models, visib_fract=False)
    scenes = []
    for sc in ds.scenes():
        gt = [ds.gt_mesh(o.object_id) for o in sc.objects]
        poses = [o.pose_cam for o in sc.objects]
        placed = [C.place(m, p) for m, p in zip(gt, poses)]
        scenes.append(C.SceneMeshes({"model": "gt_copy", "dataset": sc.dataset, "scene_id": sc.scene_id},
                                    gt, placed, [o.object_id for o in sc.objects], gt_poses=poses))
    pairs, srows = C.evaluate_scenes(scenes, C.D2Config())
    got = {(r["scene_id"], r["object_a"], r["object_b"]): r for r in pairs}
    for r in pairs:  # model = GT placed by ``place``: identical verdicts
        assert r["collision"] == r["gt_collision"] and r["intersects"] == r["gt_intersects"]
        hit, b_in_a, a_in_b = reference(*[C.place(ds.gt_mesh(r[k]), next(
            o.pose_cam for o in ds.load_scene(r["scene_id"]).objects if o.object_id == r[k]))
            for k in ("object_a", "object_b")])
        assert (r["gt_intersects"], r["gt_contains_ab"], r["gt_contains_ba"]) == (hit, b_in_a, a_in_b)
    summary = {(k[0], k[1], k[2]): (r["gt_collision"], round(r["gt_distance_m"] * 1000, 2),
                                    round(r["gt_penetration_depth_m"] * 1000, 2)) for k, r in got.items()}
    print("YCB-V GT control:", summary, [(s["scene_id"], s["gt_collision"]) for s in srows])
    # Observed (recorded): see OBSERVED below; the control is part of the result, not an error.
    assert summary.keys() == OBSERVED.keys()
    for k, (hit, dist_mm, depth_mm) in OBSERVED.items():
        assert summary[k][0] == hit and summary[k][1:] == pytest.approx((dist_mm, depth_mm), abs=0.05), k
    assert [s["gt_collision"] for s in srows] == OBSERVED_SCENES


# (scene, a, b) -> (gt_collision, GT distance mm, GT penetration depth mm), observed on the two frames
# (CPU, float32 kernels, 2048 samples): frame 000001 has no pair within 1 cm; in frame 000002 the
# annotated sugar box and potted meat can interpenetrate by ~6.3 mm (annotation noise and/or the
# fitted, unofficial google16k->YCB-Video transforms): the control collides there.
OBSERVED: dict = {("000002", "004_sugar_box", "010_potted_meat_can"): (True, 0.0, 6.26)}
OBSERVED_SCENES: list = [False, True]


def test_collision_group_loads_and_validates():
    from omegaconf import OmegaConf

    from jaxeval.config import load
    from jaxeval.errors import ConfigError

    root = Path(__file__).resolve().parents[1] / "conf" / "collision"
    cfg = load(C.D2Config, OmegaConf.to_container(OmegaConf.load(root / "default.yaml")), "collision")
    assert cfg == C.D2Config() and hash(cfg)
    assert load(C.D2Config, OmegaConf.to_container(OmegaConf.load(root / "off.yaml"))).enabled is False
    assert load(C.D2Config, {"pair_distance_mm": 20}).pair_distance_m == pytest.approx(0.02)
    assert load(C.D2Config, {"processes": 4}).processes == 4
    for bad in ({"pair_distance_mm": "x"}, {"winding_threshold": 1.5}, {"threads": -1}, {"processes": -2},
                {"volume": "yes"}, {"n_sample": 10}, {"max_components": 0}, {"seed": 3}):
        with pytest.raises(ConfigError, match="collision"):
            load(C.D2Config, bad, "collision")


def test_fcl_process_pool_gives_the_in_process_verdicts(cases, evaluated):
    """``processes=2``: BVH builds and FCL queries run in two spawned workers (python-fcl holds the
    GIL); the pair rows equal the in-process ones, each mesh's BVH is built once (affinity routing),
    a second call reuses the workers' BVHs, and a mesh FCL cannot take gives a failed row, no crash."""
    from jaxeval.metrics import fcl_pool as FP

    cfg = C.D2Config(pair_distance_mm=50.0, processes=2)
    scenes = [C.SceneMeshes({"model": "copy", "scene_id": k}, [a, b], [a, b], ["a", "b"]) for k, (a, b, _, _) in
              cases.items()]
    pool = FP.get_pool(2)
    pool.clear()
    b0 = pool.builds
    pairs, srows = C.evaluate_scenes(scenes, cfg)
    keys = ("collision", "intersects", "contains_ab", "contains_ba", "status", "gt_collision", "flags")
    ref_pairs, ref_scenes = evaluated
    for r in pairs:
        want = ref_pairs[r["scene_id"]]
        assert [r[k] for k in keys] == [want[k] for k in keys], r["scene_id"]
        assert r["gt_distance_m"] == pytest.approx(want["gt_distance_m"], abs=1e-9)
        assert r["penetration_depth_m"] == pytest.approx(want["penetration_depth_m"], abs=1e-9, nan_ok=True)
    assert [s["d2_pass"] for s in srows] == [ref_scenes[s["scene_id"]]["d2_pass"] for s in srows]
    distinct = {FP.mesh_key(np.asarray(m.vertices), np.asarray(m.faces)) for a, b, _, _ in cases.values() for m in (a, b)}
    assert pool.builds - b0 == len(distinct)  # GT and copies share content keys: one build per mesh
    b1 = pool.builds
    C.evaluate_scenes(scenes[:2], cfg)
    assert pool.builds == b1  # held by the workers

    # a task FCL cannot run: an FclError per task, then a failed pair row (not a verdict, not a crash)
    a = cases["separated_2cm"][0]
    good = FP.MeshRef(FP.mesh_key(a.vertices, a.faces), np.asarray(a.vertices, float), np.asarray(a.faces))
    bad = FP.MeshRef("bad", np.zeros((3, 3)), np.array([[0, 1, 7]]))  # face indexes a missing vertex
    eye = np.eye(4)
    out = pool.run([FP.FclTask("collide", good, eye, bad, eye), FP.FclTask("distance", good, eye, good, eye),
                    FP.FclTask("nonsense", good, eye, good, eye)])
    assert isinstance(out[0], FP.FclError) and out[1] == 0.0 and isinstance(out[2], FP.FclError)
    FP.close_pools()
    assert not FP._POOLS


def test_fcl_failure_gives_a_failed_pair_row(cases, monkeypatch):
    """An FCL error on one model pair: that row is ``fcl_failed`` with the reason, the scene is
    incomplete (counted as colliding by default), the other scene is untouched."""
    from jaxeval.metrics import fcl_pool as FP

    real = FP.query
    calls = []

    def flaky(op, ma, pa, mb, pb):  # collide calls: GT scene 0, GT scene 1, model scene 0, model scene 1
        calls.append(op)
        if calls.count("collide") == 3 and op == "collide":
            raise RuntimeError("planted")
        return real(op, ma, pa, mb, pb)
    monkeypatch.setattr(FP, "query", flaky)
    a, b, _, _ = cases["overlap_x_3mm"]
    scenes = [C.SceneMeshes({"model": "m", "scene_id": s}, [a, b], [a, b], ["a", "b"]) for s in ("0", "1")]
    pairs, srows = C.evaluate_scenes(scenes, C.D2Config())
    assert calls.count("collide") == 4
    assert [r["status"] for r in pairs] == ["fcl_failed", "ok"]
    assert "planted" in pairs[0]["reason"] and pairs[0]["collision"] is None
    assert pairs[0]["gt_collision"] is True and pairs[1]["collision"] is True
    assert [s["status"] for s in srows] == ["incomplete", "ok"]
    summ = C.summarise(srows, incomplete_as_collision=False)[0]
    assert summ["n_incomplete"] == 1 and summ["n_scenes"] == 2
