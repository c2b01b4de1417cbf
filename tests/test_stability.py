"""D3 stability: verdicts vs an independent PyBullet implementation of the same protocol on real YCB
meshes in several poses, re-thresholding, bad input, config, one compile for many meshes, summaries.

The reference (jaxeval/references/pybullet_stability.py) shares only the inputs with jaxeval: the collision hull
vertices MJX uses (the protocol says the simulator's hull), trimesh's float64 centre of mass and
inertia (jaxeval uses MuJoCo's; test_physics checks they agree), and up_obj. Candidates come from
scipy's ConvexHull with transitively merged coplanar triangles and a 2D point-in-polygon test;
rollouts from Bullet at 240 Hz.

Poses per mesh (world up in the object frame), built from the reference's candidates:
``upright`` (the candidate with the largest margin / COM height), ``side`` (the best candidate more
than 45 degrees away), ``edge`` (balanced half-way between upright and side, e.g. on a box's edge), ``tilt12`` (upright tilted by 12 degrees: beyond 5, within 20) and ``tilt3``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from jaxeval.metrics import stability as S

import pybullet  # noqa: F401,E402  (test extra: the reference must run in CI, never skip silently)
from jaxeval.references.pybullet_stability import Bullet, axis_angle, ref_candidates, ref_d3  # noqa: E402

DEFAULT_MESHES = ("003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle", "011_banana", "024_bowl",
                  "025_mug", "035_power_drill", "052_extra_large_clamp")
ALL_MESHES = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
              "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
              "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
              "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
              "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")
CFG = S.D3Config()


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def poses(hull_v: np.ndarray, cands: list[dict]) -> dict[str, np.ndarray]:
    from scipy.spatial import ConvexHull

    best = sorted(cands, key=lambda c: -c["margin"] / c["height"])
    up = best[0]["up"]
    out = {"upright": up}
    side = [c for c in best if _angle(c["up"], up) > 45]
    if side:
        out["side"] = side[0]["up"]
    if side:  # balanced on the edge between the two resting faces (45 degrees for a box)
        e = up + side[0]["up"]
    else:  # between the upright facet and its most inclined hull neighbour
        ch = ConvexHull(hull_v)
        n = ch.equations[:, :3]
        group = np.flatnonzero(-n @ up > np.cos(np.radians(1.0)))
        nb = [(_angle(-n[g], up), g) for f in group for g in ch.neighbors[f] if g not in group]
        e = up - n[max(nb)[1]]
    out["edge"] = e / np.linalg.norm(e)
    perp = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    perp /= np.linalg.norm(perp)
    out["tilt12"] = axis_angle(perp, np.radians(12)) @ up
    out["tilt3"] = axis_angle(perp, np.radians(3)) @ up
    return out


def run_cases(ycb, names):
    meshes = {n: ycb(n) for n in names}
    objs = dict(zip(names, S.prepare_objects([meshes[n] for n in names], CFG)))
    sim = Bullet(friction=CFG.sim.friction[0])
    cases = []
    try:
        for n in names:
            o = objs[n]
            assert o.status == "ok", (n, o.reason)
            mp = meshes[n].mass_properties
            com, mass = np.asarray(mp.center_mass), mp.mass * CFG.sim.density
            inertia = np.asarray(mp.inertia) * CFG.sim.density
            for pose, up in poses(o.hull_vertices, ref_candidates(o.hull_vertices, com, CFG.merge_deg)).items():
                ref = ref_d3(sim, o.hull_vertices, mass, com, inertia, up, CFG.thresholds_deg, CFG.perturb_deg,
                             CFG.n_perturb, CFG.sim.duration, CFG.return_tol_deg, CFG.rest_lin_vel,
                             CFG.rest_ang_vel, CFG.merge_deg)
                cases.append({"mesh": n, "pose": pose, "up": up, "ref": ref})
    finally:
        sim.close()
    rows = S.evaluate_objects([meshes[c["mesh"]] for c in cases], [c["up"] for c in cases], CFG)
    for c, r in zip(cases, rows):
        c["row"] = r
    return cases


def marginal(c: dict, threshold: float) -> list[str]:
    """Why a disagreement at ``threshold`` is expected, or [] if it is not explained. A candidate is
    marginal when a perturbation towards its nearest edge moves the COM projection past that edge
    (margin < height * tan(perturb) + 1 mm): whether it rocks back then depends on each engine's
    contact model (Bullet's 1 mm collision margin rounds hull edges; MuJoCo's soft contacts).
    A candidate whose tilt to the scene pose lies within 0.5 degrees of the threshold is marginal too
    (the two hull analyses differ in the last digits)."""
    why = []
    for rc in c["ref"]["candidates"]:
        if abs(rc["tilt_deg"] - threshold) < 0.5:
            why.append(f"candidate at {rc['tilt_deg']:.2f} deg from the scene pose, at the threshold")
        elif rc["tilt_deg"] <= threshold and rc["margin"] < rc["height"] * math.tan(math.radians(CFG.perturb_deg)) + 1e-3:
            why.append(f"candidate margin {rc['margin'] * 1e3:.1f} mm < COM shift "
                       f"{rc['height'] * math.tan(math.radians(CFG.perturb_deg)) * 1e3:.1f} mm + 1 mm")
    return why


def check_agreement(cases) -> tuple[int, int, list[str]]:
    agree, total, unexplained = 0, 0, []
    for c in cases:
        for t in CFG.thresholds_deg:
            mine = c["row"][f"d3_pass_{S.threshold_tag(t)}"]
            ref = c["ref"]["pass"][t]
            total += 1
            if mine == ref:
                agree += 1
                continue
            why = marginal(c, t)
            if not why:
                unexplained.append(f"{c['mesh']} {c['pose']} @{t:g}: jaxeval {mine}, pybullet {ref}")
    return agree, total, unexplained


@pytest.fixture(scope="module")
def cases(ycb):
    return run_cases(ycb, DEFAULT_MESHES)


def test_verdicts_agree_with_pybullet(cases):
    agree, total, unexplained = check_agreement(cases)
    assert total == len(cases) * len(CFG.thresholds_deg) and total >= 70
    assert agree / total >= 0.95, f"{agree}/{total}"
    assert not unexplained, unexplained
    rows = [c["row"] for c in cases]
    assert all(r["d3_status"] == "ok" for r in rows)
    by_pose = {p: [c["row"] for c in cases if c["pose"] == p] for p in ("upright", "edge", "tilt12", "tilt3")}
    # the protocol's expected structure: upright and 3-degree tilts meet D3, edges fail at 5 degrees,
    # a 12-degree tilt fails at 5 and passes at 20 unless another candidate happens to lie within 5
    assert all(r["d3_pass_5"] and r["d3_pass_20"] for r in by_pose["upright"] + by_pose["tilt3"])
    assert sum(r["d3_pass_5"] for r in by_pose["edge"]) <= len(by_pose["edge"]) // 4
    assert all(r["d3_pass_20"] for r in by_pose["tilt12"])


def test_candidates_agree_with_reference(cases):
    """Kept candidates match one to one (same up axis within 1 degree), and their stable verdicts
    agree except on marginal candidates."""
    n_match, n_diff = 0, []
    for c in cases:
        row, ref = c["row"], c["ref"]
        mine_kept = [t for t in row["d3_candidate_tilt_deg"] if t <= CFG.max_threshold]
        ref_kept = [rc for rc in ref["candidates"] if rc["tilt_deg"] <= CFG.max_threshold]
        assert len(mine_kept) == len(ref_kept), (c["mesh"], c["pose"], mine_kept, [r["tilt_deg"] for r in ref_kept])
        for rc in ref_kept:
            j = int(np.argmin([abs(t - rc["tilt_deg"]) for t in mine_kept]))
            assert abs(mine_kept[j] - rc["tilt_deg"]) < 1.0
            n_match += 1
            if bool(row["d3_candidate_stable"][j]) != bool(rc["returns"]):
                shift = rc["height"] * math.tan(math.radians(CFG.perturb_deg))
                n_diff.append((c["mesh"], c["pose"], rc["margin"], shift))
                assert rc["margin"] < shift + 1e-3, f"non-marginal candidate disagrees: {n_diff[-1]}"
    assert len(n_diff) <= 0.1 * n_match, n_diff


def test_rethreshold_reproduces_columns(cases):
    for c in cases:
        row = c["row"]
        for t in CFG.thresholds_deg:
            assert S.rethreshold(row, t, CFG.return_tol_deg) == row[f"d3_pass_{S.threshold_tag(t)}"]
        # beyond the simulated threshold: n/a exactly when a candidate there was never rolled out
        far = CFG.max_threshold + 30
        unsimulated = any(t <= far and st is None for t, st in zip(row["d3_candidate_tilt_deg"],
                                                                   row["d3_candidate_stable"]))
        got = S.rethreshold(row, far, CFG.return_tol_deg)
        assert (got is None) == unsimulated, (c["mesh"], c["pose"], got)
        # a tighter return tolerance can only remove passes, never add one
        for t in CFG.thresholds_deg:
            assert not (S.rethreshold(row, t, 0.1) and not row[f"d3_pass_{S.threshold_tag(t)}"])
        assert len(row["d3_rollout_tilt_deg"]) == CFG.n_perturb * sum(
            1 for t in row["d3_candidate_tilt_deg"] if t <= CFG.max_threshold)


def test_one_compile_for_many_meshes(cases, ycb):
    from jaxeval.physics import rollout as RO

    n0 = RO.rollout_kernel._cache_size()
    others = [ycb(n) for n in ("061_foam_brick", "037_scissors", "010_potted_meat_can")]
    rows = S.evaluate_objects(others, [np.array([0.0, 0.0, 1.0])] * 3, CFG)
    assert all(r["d3_status"] == "ok" for r in rows)
    assert RO.rollout_kernel._cache_size() == n0  # new meshes reuse the compiled kernel


def test_bad_input_never_crashes(ycb):
    import trimesh

    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]],
                           [[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]], process=False)
    tiny = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    nan = trimesh.creation.box((0.1, 0.1, 0.1))
    nan.vertices[0] = np.nan
    box = trimesh.creation.box((0.1, 0.08, 0.06))
    rows = S.evaluate_objects([flat, tiny, nan, None, box, box], [np.array([0, 0, 1.0]), [0, 0, 1], [0, 0, 1],
                                                                 [0, 0, 1], [np.nan, 0, 0], [0, 0, 1]], CFG)
    assert [r["d3_status"] for r in rows] == ["degenerate", "degenerate", "degenerate", "no_mesh", "no_up", "ok"]
    for r in rows[:5]:
        assert r["d3_pass_5"] is False and r["d3_pass_20"] is False and r["d3_reason"]
    # an 8-vertex hull (padded to maxhullvert) in the same batch: a box on its face is stable
    assert rows[5]["d3_hull_vertices"] == 8 and rows[5]["d3_pass_5"] and rows[5]["d3_n_candidates"] == 6
    off = S.evaluate_objects([box], [[0, 0, 1.0]], S.D3Config(enabled=False))
    assert off[0]["d3_status"] == "disabled"
    with pytest.raises(ValueError):
        S.evaluate_objects([box], [], CFG)


def test_open_mesh_is_flagged_and_filled(ycb):
    """A mug with its base removed (the flat_base_removed probe): flagged and voxel-filled. The hole
    leaks into the interior, so the fill is a shell of voxel thickness (documented): its centre of
    mass sits about a centimetre above the solid's, laterally within a few millimetres."""
    gt = ycb("025_mug")
    z = gt.vertices[gt.faces][:, :, 2].mean(1)
    drop = (z <= gt.vertices[:, 2].min() + 0.005) & (gt.face_normals[:, 2] < -0.5)
    import trimesh

    open_mesh = trimesh.Trimesh(gt.vertices, gt.faces[~drop], process=False)
    open_mesh.remove_unreferenced_vertices()
    rows = S.evaluate_objects([open_mesh, gt], [[0, 0, 1.0], [0, 0, 1.0]], CFG)
    assert "d3_mass_not_watertight" in rows[0]["d3_flags"] and "d3_mass_voxel_fill" in rows[0]["d3_flags"]
    assert rows[1]["d3_flags"] == []
    assert rows[0]["d3_status"] == "ok" and rows[0]["d3_n_candidates"] > 0
    dc = np.subtract(rows[0]["d3_com"], rows[1]["d3_com"])
    assert np.linalg.norm(dc[:2]) < 0.005 and 0.003 < dc[2] < 0.02  # shell: higher COM
    assert rows[1]["d3_pass_5"] and rows[0]["d3_pass_5"]


def test_stability_group_loads_and_validates():
    from pathlib import Path

    import yaml  # omegaconf dependency

    from jaxeval.config import load
    from jaxeval.errors import ConfigError

    root = Path(__file__).resolve().parents[1] / "conf" / "stability"
    d = yaml.safe_load((root / "default.yaml").read_text())
    assert load(S.D3Config, d) == S.D3Config()
    assert load(S.D3Config, yaml.safe_load((root / "off.yaml").read_text())).enabled is False
    assert load(S.D3Config, {"thresholds_deg": 20}).thresholds_deg == (20.0,)
    assert load(S.D3Config, {"thresholds_deg": [20, 5]}).thresholds_deg == (5.0, 20.0)
    assert load(S.D3Config, {"duration": 1.5}).sim.duration == 1.5  # flat yaml key, nested field
    for bad in ({"thresholds_deg": []}, {"thresholds_deg": [0]}, {"iterations": 1}, {"solver": "pgs"},
                {"timestep": -1}, {"friction": [0]}, {"chunk": 12}, {"mass_fill": "magic"}, {"bogus": 1},
                {"enabled": "yes"}, {"condim": 2}):
        with pytest.raises(ConfigError):
            load(S.D3Config, bad, "stability")


def test_threshold_tag_and_summary():
    import pandas as pd

    from jaxeval.stats import wilson_interval

    assert S.threshold_tag(5.0) == "5" and S.threshold_tag(2.5) == "2p5"
    df = pd.DataFrame({"model": ["a"] * 4 + ["b"] * 2,
                       "d3_status": ["ok", "ok", "ok", "degenerate", "ok", "ok"],
                       "d3_pass_5": [True, False, True, False, True, True],
                       "d3_excluded": [False, False, True, False, False, False]})
    s = S.summarise_d3(df, [5.0]).set_index("model")
    assert s.loc["a", "d3_n"] == 3 and s.loc["a", "d3_share_5"] == pytest.approx(1 / 3)
    assert (s.loc["a", "d3_ci_low_5"], s.loc["a", "d3_ci_high_5"]) == pytest.approx(wilson_interval(1, 3))
    assert s.loc["b", "d3_share_5"] == 1.0


def test_rests_on_table_synthetic():
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.2))
    v = np.asarray(box.vertices)
    up = np.array([0, 0, 1.0])
    T = np.eye(4)
    T[2, 3] = 0.1  # resting on z = 0
    assert S.rests_on_table(v, T, up, 0.0)["on_table"]
    T2 = T.copy()
    T2[2, 3] = 0.2  # 10 cm above: stacked
    assert S.rests_on_table(v, T2, up, 0.0)["reason"] == "above_table"
    R = axis_angle([1.0, 0, 0], np.radians(30))  # leaning 30 degrees: only an edge touches
    T3 = np.eye(4)
    T3[:3, :3] = R
    T3[2, 3] = -(v @ R.T)[:, 2].min()
    r = S.rests_on_table(v, T3, up, 0.0)
    assert r["reason"] == "unsupported" and not r["on_table"]
    T4 = T.copy()
    T4[2, 3] = 0.09  # 1 cm into the table: annotation noise, still on it
    assert S.rests_on_table(v, T4, up, 0.0)["on_table"]


@pytest.mark.slow
def test_verdicts_agree_with_pybullet_all_meshes(ycb):
    cases = run_cases(ycb, ALL_MESHES)
    agree, total, unexplained = check_agreement(cases)
    assert total >= 200
    assert agree / total >= 0.95, f"{agree}/{total}"
    assert not unexplained, unexplained
