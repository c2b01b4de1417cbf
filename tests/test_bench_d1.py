"""``bench d1``'s winners file: a slice of the protocol set (``--items``) gets the whole set's samples,
so its winners equal the whole run's bit for bit (a known answer for ``--winners-from``), and a
different set is reported as different, and the float64 reference's rows (``ref_winners.py``) compare
against the winners file; planted rotations are caught by issue 13's 1-degree criterion."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxeval.bench import protocol as P
from jaxeval.bench.__main__ import main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "jaxeval" / "bench" / "device_runs"))


def _rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

SMALL = ["--points", "300", "--starts", "4", "--stages", "0:0:10:1", "--repeat", "0", "--ref-objects", "0"]


def test_item_slice_keeps_the_samples_and_winners(tmp_path, shared_data, monkeypatch):
    models = ["--models", str(shared_data / "ycb_models")]
    whole, part = tmp_path / "whole.json", tmp_path / "part.json"
    main(["d1", "--objects", "4", *SMALL, *models, "--out", str(whole)])
    main(["d1", "--objects", "4", "--items", "1:4:2", *SMALL, *models, "--winners-from", str(whole), "--out", str(part)])
    w, p = json.loads(whole.read_text()), json.loads(part.read_text())
    from jaxeval.geometry import nn_walk as NW

    assert w["walk_layout"] == {"sort": NW.SORT, "lists": NW.LISTS, "prefetch": NW.PREFETCH}  # what the arm ran
    assert [x["object"] for x in p["winners"]] == [w["winners"][k]["object"] for k in (1, 3)]
    assert p["winners_vs"] == {"file": str(whole), "objects": 2, "same_start": 2, "max_abs_rel_gap": 0.0,
                               "over_0p1pct": 0, "rotations": 2, "max_rotation_deg": 0.0, "misses": []}
    moved = dict(w)  # known differences: one RMSE 1% higher, another winner's start changed
    moved["winners"] = [dict(x) for x in w["winners"]]
    moved["winners"][1]["rmse"] *= 1.01
    moved["winners"][3]["start"] += 1
    other = tmp_path / "other.json"
    other.write_text(json.dumps(moved))
    main(["d1", "--objects", "4", "--items", "1:4:2", *SMALL, *models, "--winners-from", str(other),
          "--out", str(part)])
    vs = json.loads(part.read_text())["winners_vs"]
    assert vs["same_start"] == 1 and vs["over_0p1pct"] == 1 and abs(vs["max_abs_rel_gap"] - 0.01 / 1.01) < 1e-9
    # the float64 scipy reference's rows (ref_winners.py, the same procedure: 300 points, 4 starts, 10
    # iterations) on the same items: the CPU engine gives its starts and rotations (compare_winners.py)
    import compare_winners
    import ref_winners

    ref = tmp_path / "ref.jsonl"
    monkeypatch.setenv("JAXEVAL_YCB_MODELS", models[1])
    ref_winners.main("1:4:2", str(ref), 300, 4, 10)
    rows = [json.loads(x) for x in ref.read_text().splitlines()]
    assert [r["position"] for r in rows] == [1, 3] and all(len(r["rotation"]) == 9 for r in rows)
    out = compare_winners.main(str(part), str(ref))
    assert out["objects"] == 2 and out["same_start"] == 2 and out["over_0p1pct"] == 0, out
    assert out["max_abs_rel_gap"] < 1e-5 and out["max_rotation_deg"] < 0.01 and out["misses"] == [], out
    # start_pairs.py reruns both starts where they differ (planted: winner 3's start + 1) in the reference's
    # arithmetic: the reference's start ends exactly where the reference's row says
    import start_pairs

    row3 = next(r for r in rows if r["position"] == 3)
    turned = dict(w, winners=[dict(x) for x in w["winners"]])
    turned["winners"][3]["start"] = (row3["start"] + 1) % 4
    (tmp_path / "turned.json").write_text(json.dumps(turned))
    pairs = start_pairs.main(str(tmp_path / "turned.json"), str(tmp_path / "pairs.jsonl"), str(ref), points=300,
                             starts=4, max_iters=10)
    assert [(p["position"], p["ref_start"], p["our_start"]) for p in pairs] == [(3, row3["start"], (row3["start"] + 1) % 4)]
    assert abs(pairs[0]["rmse_ref_start"] - row3["rmse"]) <= 1e-12 * row3["rmse"]
    assert pairs[0]["deg"] >= 0 and math.isfinite(pairs[0]["rel_gap"])
    # sample_drift.py's draws (one at a time and in batches of 32 agree on a CPU) fed back to ref_winners.py
    # (JAXEVAL_REF_SAMPLES) reproduce its rows from its own draws
    import sample_drift

    drift = tmp_path / "drift.npz"
    assert sample_drift.main(str(drift), "1,3", points=300, objects=4) == {1: [True, True], 3: [True, True]}
    again = tmp_path / "again.jsonl"
    monkeypatch.setenv("JAXEVAL_REF_SAMPLES", str(drift))
    ref_winners.main("1:4:2", str(again), 300, 4, 10)
    rows2 = [json.loads(x) for x in again.read_text().splitlines()]
    assert [(r["start"], r["rmse"], r["rotation"]) for r in rows2] == [(r["start"], r["rmse"], r["rotation"]) for r in rows]
    assert {r["samples"] for r in rows2} == {"cpu"}
    d = dict(np.load(drift))  # and other draws are really used: the ground truth 2% larger
    d.update({f"gt_b1_{k}": d[f"gt_b1_{k}"] * np.float32(1.02) for k in (1, 3)}, backend=np.array("planted"))
    np.savez(tmp_path / "moved.npz", **d)
    monkeypatch.setenv("JAXEVAL_REF_SAMPLES", str(tmp_path / "moved.npz"))
    ref_winners.main("1:4:2", str(tmp_path / "moved.jsonl"), 300, 4, 10)
    rows3 = [json.loads(x) for x in (tmp_path / "moved.jsonl").read_text().splitlines()]
    assert {r["samples"] for r in rows3} == {"planted"} and all(abs(a["rmse"] - b["rmse"]) > 1e-3 * b["rmse"] for a, b in zip(rows3, rows))
    # from the float32 inputs our engines receive (JAXEVAL_REF_INPUTS=float32): the same winners
    monkeypatch.delenv("JAXEVAL_REF_SAMPLES")
    monkeypatch.setenv("JAXEVAL_REF_INPUTS", "float32")
    ref32 = tmp_path / "ref32.jsonl"
    ref_winners.main("1:4:2", str(ref32), 300, 4, 10)
    assert {json.loads(x)["inputs"] for x in ref32.read_text().splitlines()} == {"float32"}
    out32 = compare_winners.main(str(part), str(ref32))
    assert out32["same_start"] == 2 and out32["max_abs_rel_gap"] < 1e-5 and out32["misses"] == [], out32


def test_reference_from_float32_inputs_is_icp64_on_the_engines_inputs():
    """``scipy_pipeline(inputs="float32")`` is the float64 ICP on exactly the float32 centred, scaled clouds
    and start rotations that ``align_single`` hands our engines (a known answer, bit for bit), and differs
    from the float64-input reference only by that rounding."""
    import jax.numpy as jnp

    from jaxeval.geometry import align as A

    rng = np.random.default_rng(0)
    gt = rng.normal(size=(200, 3)).astype(np.float32) * np.float32([0.05, 0.03, 0.02])
    rec = (gt[rng.permutation(200)] * 1.1 + 0.01).astype(np.float32)
    cfg = A.AlignConfig(n_starts=4, stages=(A.Stage(0, 0, 10, 1),))
    got = P.scipy_pipeline(rec, gt, 1 / 1.1, cfg, inputs="float32")
    ones = jnp.ones(200, bool)
    _, _, src, tgt = A._centred(jnp.asarray(rec), ones, jnp.asarray(gt), ones, jnp.float32(1 / 1.1))
    r0 = np.asarray(A._start_rotations(jnp.asarray(A.super_fibonacci(4), jnp.float32)), np.float64)
    _, _, rmse = P.icp64(np.asarray(src, np.float64), np.asarray(tgt, np.float64), r0, np.zeros((4, 3)), 10, cfg.rel_tol)
    np.testing.assert_array_equal(got["rmse_all"], rmse)
    f64 = P.scipy_pipeline(rec, gt, 1 / 1.1, cfg)
    assert not np.array_equal(f64["rmse_all"], rmse) and np.allclose(f64["rmse_all"], rmse, rtol=1e-5)
    with pytest.raises(ValueError, match="inputs"):
        P.scipy_pipeline(rec, gt, 1.0, cfg, inputs="float16")


def test_winner_rotation_criterion_known_answers():
    """``compare_winners``: an angle between winning rotations counts as a miss only beyond 1 degree with
    RMSEs more than 0.01% apart (planted: 30 deg and 0.1% -> miss; 30 deg and 0.005% -> two minima that
    may trade places; 0.5 deg and 1% -> the same pose)."""
    assert abs(P.rotation_deg(np.eye(3), _rz(90.0)) - 90.0) < 1e-9 and P.rotation_deg(_rz(7.0), _rz(7.0)) < 1e-5
    ref = {f"o{k}": {"start": k, "rmse": 1e-3, "rotation": np.eye(3).ravel().tolist()} for k in range(3)}
    mine = [{"object": "o0", "start": 5, "rmse": 1.001e-3, "rotation": _rz(30.0).ravel().tolist()},
            {"object": "o1", "start": 6, "rmse": 1.00005e-3, "rotation": _rz(30.0).ravel().tolist()},
            {"object": "o2", "start": 2, "rmse": 1.01e-3, "rotation": _rz(0.5).ravel().tolist()}]
    out = P.compare_winners(mine, ref)
    assert out["objects"] == 3 and out["same_start"] == 1 and out["over_0p1pct"] == 1
    assert [m["object"] for m in out["misses"]] == ["o0"] and abs(out["max_rotation_deg"] - 30.0) < 1e-6


def test_host_draws_are_the_device_procedure_in_portable_numpy(shared_data):
    """``protocol.host_draws`` (the winner checks' backend-independent samples) on a real YCB mesh: every
    point on the surface with its face's normal, faces drawn by area (a chi-square test on 8 bands of
    faces), the device sampler's vertex sigmas, the seed deciding the draw; a pinned digest guards the
    stream that reference rows computed on other machines rely on; a mesh without area is flagged."""
    import trimesh
    from scipy import stats

    import jax.numpy as jnp

    from jaxeval.geometry import align as A

    mesh = P.load_models(shared_data / "ycb_models")["003_cracker_box"]
    pts, nrm, ok, sig = P.host_draws(mesh, 4000, 1000)
    assert pts.dtype == nrm.dtype == sig.dtype == np.float32 and pts.shape == nrm.shape == (4000, 3) and ok
    _, dist, tri = trimesh.proximity.closest_point(mesh, pts[:600].astype(np.float64))
    assert dist.max() < 1e-6
    assert np.abs(np.einsum("ni,ni->n", nrm[:600], mesh.face_normals[tri])).min() > 0.999
    # faces by area: the samples' closest faces in 8 bands of face indices against the bands' area shares
    _, _, tri_all = trimesh.proximity.closest_point(mesh, pts.astype(np.float64))
    bands = np.array_split(np.arange(len(mesh.faces)), 8)
    share = np.array([mesh.area_faces[b].sum() for b in bands]) / mesh.area
    seen = np.array([np.isin(tri_all, b).sum() for b in bands])
    assert stats.chisquare(seen, share * len(pts)).pvalue > 1e-3
    ref = np.asarray(A.pca_sigmas(jnp.asarray(mesh.vertices, jnp.float32), jnp.ones(len(mesh.vertices), bool)))
    np.testing.assert_allclose(sig, ref, rtol=1e-5)
    again = P.host_draws(mesh, 4000, 1000)
    assert P.draws_digest(again[0], again[3]) == P.draws_digest(pts, sig)
    other = P.host_draws(mesh, 4000, 1001)
    assert P.draws_digest(other[0], other[3]) != P.draws_digest(pts, sig)
    # numpy's PCG64 stream and this procedure, pinned: a change here orphans every stored reference row
    assert P.draws_digest(*P.host_draws(mesh, 1000, 7)[::3]) == "77dd2668f75bd94c"
    flat = trimesh.Trimesh(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]), process=False)
    p0, _, ok0, _ = P.host_draws(flat, 10, 0)
    assert not ok0 and np.array_equal(p0, np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="area"):
        from jaxeval.metrics import accuracy
        P.sample_set_host([mesh], [0], accuracy.D1Config(sampling="fps"))


def test_host_samples_make_winners_checkable_anywhere(tmp_path, shared_data, monkeypatch):
    """``bench d1 --samples host`` and ``ref_winners.py`` with ``JAXEVAL_REF_SAMPLES=host`` align the same
    inputs (every digest equal, ``compare_winners``' ``same_inputs``) and agree on every winner; the
    device-sampled run's digests differ (other draws), and a comma list of positions works on both."""
    import compare_winners
    import ref_winners

    models = ["--models", str(shared_data / "ycb_models")]
    host, dev = tmp_path / "host.json", tmp_path / "dev.json"
    main(["d1", "--objects", "30", "--items", "2,24", "--samples", "host", *SMALL, *models, "--out", str(host)])
    main(["d1", "--objects", "30", "--items", "2,24", *SMALL, *models, "--out", str(dev)])
    h, d = json.loads(host.read_text()), json.loads(dev.read_text())
    assert h["samples"] == "host" and [w["object"] for w in h["winners"]] == ["004_sugar_box/oracle/0", "005_tomato_soup_can/noisy/0"]
    assert all(a["digest"] != b["digest"] for a, b in zip(h["winners"], d["winners"]))
    monkeypatch.setenv("JAXEVAL_YCB_MODELS", models[1])
    monkeypatch.setenv("JAXEVAL_REF_SAMPLES", "host")
    ref = tmp_path / "ref.jsonl"
    ref_winners.main("2,24", str(ref), 300, 4, 10)
    rows = [json.loads(x) for x in ref.read_text().splitlines()]
    assert [r["position"] for r in rows] == [2, 24] and {r["samples"] for r in rows} == {"host"}
    out = compare_winners.main(str(host), str(ref))
    assert out["same_inputs"] == "2/2" and out["same_start"] == 2 and out["max_abs_rel_gap"] < 1e-5, out
    assert compare_winners.main(str(dev), str(ref))["same_inputs"] == "0/2"
    with pytest.raises(ValueError, match="outside"):
        P.parse_positions("3,400", 177)


def test_brute64_reference_is_icp64_start_by_start(tmp_path, shared_data, monkeypatch):
    """``bench.brute64`` (the GPU's float64 reference: brute-force correspondences in JAX x64) against
    ``protocol.icp64`` (scipy cKDTree, float64) on host draws of a real YCB mesh: every start ends in the
    same pose and RMSE (the same stopping rule, no tree), the pipelines pick the same winner, and
    ``ref_winners.py`` gives the same rows through either engine. Known answer: a cloud and its copy
    turned by a planted rotation, started 6 degrees off, align to that rotation with RMSE ~0; JAX's
    float32 default is untouched afterwards; a pruned schedule is refused."""
    import jax.numpy as jnp

    import ref_winners
    from jaxeval.bench import brute64 as B
    from jaxeval.geometry import align as A

    import trimesh

    mesh = trimesh.load(shared_data / "ycb_models" / "025_mug" / "nontextured.ply", process=False)
    gt = P.host_draws(mesh, 400, 3)[0]
    rec = (P.host_draws(mesh, 400, 1013)[0] * np.float32(1.02)).astype(np.float32)
    cfg = A.AlignConfig(n_starts=16, stages=(A.Stage(0, 0, 30, 1),))
    src, tgt, r0 = P.reference_inputs(rec, gt, 1 / 1.02, 16)[1:]
    r_ref, t_ref, rmse_ref = P.icp64(src, tgt, r0.copy(), np.zeros((16, 3)), 30, cfg.rel_tol)
    r_b, t_b, rmse_b, iters = B.icp_brute64(src, tgt, r0, np.zeros((16, 3)), 30, cfg.rel_tol, bucket=8)
    np.testing.assert_allclose(rmse_b, rmse_ref, rtol=1e-12)
    np.testing.assert_allclose(r_b, r_ref, atol=1e-10)
    np.testing.assert_allclose(t_b, t_ref, atol=1e-12)
    assert iters.min() >= 1 and iters.max() <= 30 and len(set(iters.tolist())) > 1  # starts stop apart
    got, ref = B.brute64_pipeline(rec, gt, 1 / 1.02, cfg), P.scipy_pipeline(rec, gt, 1 / 1.02, cfg)
    assert got["start"] == ref["start"] and abs(got["rmse"] - ref["rmse"]) < 1e-12 * ref["rmse"]
    assert P.rotation_deg(got["rotation"], ref["rotation"]) < 1e-6 and got["iterations"] > 16
    # known answer: the target is the source turned by 40 degrees about z (points shuffled)
    planted = src[np.random.default_rng(0).permutation(len(src))] @ _rz(40.0).T
    r_k, t_k, rmse_k, _ = B.icp_brute64(src, planted, _rz(34.0)[None], np.zeros((1, 3)), 50, 1e-9)
    assert P.rotation_deg(r_k[0], _rz(40.0)) < 1e-6 and rmse_k[0] < 1e-12 and np.abs(t_k).max() < 1e-12
    assert jnp.zeros(1).dtype == jnp.float32
    with pytest.raises(ValueError, match="exhaustive"):
        B.brute64_pipeline(rec, gt, 1.0, A.AlignConfig(n_starts=4, stages=(A.Stage(100, 100, 5, 2), A.Stage(0, 0, 5, 1))))
    # ref_winners.py through either engine: the same starts and RMSEs on the same digests
    monkeypatch.setenv("JAXEVAL_YCB_MODELS", str(shared_data / "ycb_models"))
    monkeypatch.setenv("JAXEVAL_REF_SAMPLES", "host")
    rows = {}
    for engine in ("scipy", "brute64"):
        monkeypatch.setenv("JAXEVAL_REF_ENGINE", engine)
        ref_winners.main("13", str(tmp_path / f"{engine}.jsonl"), 300, 4, 10)
        rows[engine] = [json.loads(x) for x in (tmp_path / f"{engine}.jsonl").read_text().splitlines()]
    for a, b in zip(rows["scipy"], rows["brute64"]):
        assert (a["engine"], b["engine"]) == ("scipy", "brute64") and a["digest"] == b["digest"]
        assert a["start"] == b["start"] and abs(a["rmse"] - b["rmse"]) < 1e-12 * a["rmse"], (a, b)
    monkeypatch.setenv("JAXEVAL_REF_ENGINE", "kdtree")
    with pytest.raises(ValueError, match="JAXEVAL_REF_ENGINE"):
        ref_winners.main("2", str(tmp_path / "x.jsonl"), 300, 4, 10)


def test_reference_part_scores_the_pipelines_own_draws(tmp_path, shared_data):
    """``bench d1 --ref-objects``: the float64 scipy pipeline scores the draws the jaxeval pass aligned
    (handed over by ``d1_pipeline(draws=...)``, not drawn again): the same starts, Chamfer within 1e-6;
    ``--ref-engine brute64`` gives the same reference (its starts, and Chamfer gaps equal to scipy's) and
    names its row; both report issue 13's winner criteria in the same run."""
    runs = {}
    for engine in ("scipy", "brute64"):
        out = tmp_path / f"{engine}.json"
        main(["d1", "--objects", "2", *SMALL[:-1], "2", "--samples", "host", "--models", str(shared_data / "ycb_models"),
              "--ref-engine", engine, "--out", str(out)])
        r = runs[engine] = json.loads(out.read_text())
        assert r[f"{engine}_same_start"] == [True, True] and max(r[f"{engine}_vs_jaxeval_cd_rel"]) < 1e-6, r
        assert r[f"{engine}_winners"]["objects"] == 2 and r[f"{engine}_winners"]["misses"] == [], r
        assert r["reference"] in r["times"] and engine in r["reference"]
    np.testing.assert_allclose(runs["brute64"]["brute64_vs_jaxeval_cd_rel"], runs["scipy"]["scipy_vs_jaxeval_cd_rel"],
                               rtol=1e-4, atol=1e-12)


def test_protocol_set_builds_only_the_items_read(shared_data):
    """Item k of the protocol set is mesh k % 21 under probe (k // 21) % 6 with probe seed k // 126, built on
    first access and only then (a slice of the 177 builds its own probes); it equals the probe built on its
    own, and the meshes come back as copies (a caller's edit cannot reach the next load)."""
    from jaxeval.datasets.base import ObjectRecord, Scene
    from jaxeval.datasets.probes import make_probe

    models = P.load_models(shared_data / "ycb_models")
    names = sorted(models)
    items = P.protocol_set(models, 177)
    assert len(items) == 177 and items.object_ids() == names and not items._built
    it = items[152]  # mesh 5 under probe 1 (noisy: seeded noise), seed 1
    assert (it.object_id, it.probe, it.seed) == (names[152 % 21], P.PROBE_ORDER[(152 // 21) % 6], 1) == (names[5], "noisy", 1)
    assert items[-25] is it and list(items._built) == [152]
    alone = make_probe("noisy", seed=1).reconstruct(Scene("ycb", None, []), ObjectRecord(names[5]), models[names[5]])
    np.testing.assert_array_equal(np.asarray(it.rec.vertices), np.asarray(alone.vertices))
    models[names[0]].vertices[0] += 1.0
    again = P.load_models(shared_data / "ycb_models")[names[0]]
    assert not np.array_equal(again.vertices[0], models[names[0]].vertices[0])
