"""Benchmark of the whole D3 pass: ``python -m jaxeval.bench stability [options]`` (table + JSON).

Workload (about 146 objects, YCB-sized): the 21 shared YCB meshes, each in five poses (resting upright,
on its side, balanced on the edge between the two, tilted 12 and 3 degrees), plus two probe-like
variants of each (``noisy`` 1 mm, ``flat_base_removed``) resting upright; ``--n-objects`` trims it.

Timed (seconds): a cold pass (fresh process state: mass models and MJX models built, kernels compiled),
a warm pass (kernels compiled, objects rebuilt) and a device-only pass (objects cached). Reported: phase
times, compile time (cold minus warm rollout phase), rollouts per second, and references on CPU cores:
- ``pybullet``: the same protocol in PyBullet (jaxeval/references/pybullet_stability.py, its own candidates) on
  every CPU core of this machine (one process per core), when pybullet is installed;
- ``mujoco_c``: jaxeval's own rollouts (same initial states) stepped by MuJoCo's C simulator on every
  core (the same physics on the CPU), when ``--mujoco-c`` is given.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def _ref_module():
    from ..references import pybullet_stability

    return pybullet_stability


def build_workload(models: Path, n_objects: int, seed: int = 0):
    """(names, meshes, up_obj) for the benchmark set (host only, untimed)."""
    import trimesh

    from jaxeval.datasets.probes import FlatBaseRemoved, Noisy
    from jaxeval.metrics import stability as S
    from jaxeval.physics import rollout_host as RO

    from jaxeval.bench.protocol import load_models

    by_name = load_models(models)  # a ycb_models folder or its .npz (smaller to carry to a device)
    if not by_name:
        raise SystemExit(f"no YCB meshes under {models}")
    gts = list(by_name.values())
    names, meshes, ups = [], [], []
    cfg = S.D3Config()
    objs = S.prepare_objects(gts, cfg)
    cands = S.find_candidates(objs, np.tile([0.0, 0.0, 1.0], (len(objs), 1)), cfg)
    rng = np.random.default_rng(seed)
    for obj_name, m, c in zip(by_name, gts, cands):
        score = c["margin"] / np.maximum(c["height"], 1e-9)
        order = np.argsort(-score)
        up = c["up"][order[0]]
        side = [c["up"][j] for j in order if np.degrees(np.arccos(np.clip(c["up"][j] @ up, -1, 1))) > 45]
        perp = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        perp /= np.linalg.norm(perp)
        poses = {"upright": up, "tilt12": RO.axis_angle(perp, np.radians(12.0)) @ up,
                 "tilt3": RO.axis_angle(perp, np.radians(3.0)) @ up}
        if side:
            poses["side"] = side[0]
            e = up + side[0]
            poses["edge"] = e / np.linalg.norm(e)
        for k, u in poses.items():
            names.append(f"{obj_name}:{k}")
            meshes.append(m)
            ups.append(u)
        for probe in (Noisy(sigma=0.001), FlatBaseRemoved()):
            # the probe's degradation in the object frame; the flat base is the one facing -up here
            R = RO.rotation_to_z(up[None])[0]
            mm = trimesh.Trimesh(np.asarray(m.vertices) @ R.T, m.faces, process=False)
            d = probe.degrade(mm, rng)
            d = trimesh.Trimesh(np.asarray(d.vertices) @ R, d.faces, process=False)
            names.append(f"{obj_name}:{probe.kind}")
            meshes.append(d)
            ups.append(up)
    return names[:n_objects], meshes[:n_objects], ups[:n_objects]


def _pb_worker(args):
    items, cfg_d = args
    ref = _ref_module()
    sim = ref.Bullet(friction=cfg_d["friction"])
    out = []
    try:
        for hull_v, mass, com, inertia, up in items:
            r = ref.ref_d3(sim, hull_v, mass, com, inertia, up, cfg_d["thresholds"], cfg_d["perturb_deg"],
                           cfg_d["n_perturb"], cfg_d["duration"], cfg_d["return_tol"], cfg_d["rest_lin"],
                           cfg_d["rest_ang"], cfg_d["merge_deg"])
            out.append(({t: bool(v) for t, v in r["pass"].items()},
                        sum(1 for c in r["candidates"] if c["returns"] is not None) * cfg_d["n_perturb"]))
    finally:
        sim.close()
    return out


def _mjc_worker(args):
    verts, faces, items, sim_d = args
    import trimesh

    from jaxeval.physics import mjx_model as MM

    import mujoco

    cfg = MM.SimConfig(**sim_d)
    models = {}
    out = []
    t_build = t_step = 0.0
    for k, q0 in items:
        t0 = time.perf_counter()
        if k not in models:
            models[k] = MM.build_mjmodel(MM.mass_model(trimesh.Trimesh(verts[k], faces[k], process=False), cfg), cfg)
        m = models[k]
        d = mujoco.MjData(m)
        d.qpos[:] = q0
        t1 = time.perf_counter()
        for _ in range(cfg.n_steps):
            mujoco.mj_step(m, d)
        t_step += time.perf_counter() - t1
        t_build += t1 - t0
        out.append(np.concatenate([d.qpos, d.qvel]))
    return out, t_build, t_step


def mujoco_c_agreement(states: np.ndarray, real: list[int], plan: dict, cands: list[dict], ok: list[int],
                       rows: list[dict], cfg) -> dict:
    """Verdicts of the MuJoCo C rollouts against jaxeval's (MJX) rows, by the same rules as
    ``stability.evaluate_objects``. ``states [len(real), 13]``: final qpos (7) + qvel (6) of the real
    (non-padding) plan rollouts ``real``, in that order; ``ok``: indices of ``rows`` that ``plan`` covers.
    Returns per-rollout return agreement, per-object verdict agreement over all thresholds, the
    disagreeing objects and the largest final-tilt difference of rollouts both engines call returned."""
    from jaxeval.metrics import stability as S
    from jaxeval.physics import rollout_host as RO

    if len(real) == 0:
        return {"agreement": float("nan"), "rollout_agreement": float("nan")}
    qpos, qvel = states[:, :7].astype(np.float64), states[:, 7:13].astype(np.float64)
    up = np.asarray(plan["up"])[real]
    tilt = RO.final_tilt_deg(qpos, up)
    finite = np.all(np.isfinite(states), axis=1)
    rest = finite & (np.linalg.norm(qvel[:, :3], axis=1) < cfg.rest_lin_vel) & (np.linalg.norm(qvel[:, 3:], axis=1) < cfg.rest_ang_vel)
    ret_c = finite & rest & (tilt < cfg.return_tol_deg)
    # MJX per-rollout results, in slot order per object (the row lists follow the plan's non-padding slots)
    seen = {k: 0 for k in range(len(ok))}
    ret_j, tilt_j = np.zeros(len(real), bool), np.full(len(real), np.nan)
    stable_c = {}
    for q, r in enumerate(real):
        k, j = plan["slots"][r]
        row = rows[ok[k]]
        p = seen[k]
        seen[k] += 1
        t_j = row["d3_rollout_tilt_deg"][p]
        tilt_j[q] = t_j
        ret_j[q] = bool(row["d3_rollout_at_rest"][p]) and np.isfinite(t_j) and t_j < cfg.return_tol_deg
        stable_c[(k, j)] = stable_c.get((k, j), False) or bool(ret_c[q])
    n_agree, n_cells, worst = 0, 0, []
    for k, c in enumerate(cands):
        row = rows[ok[k]]
        bad = []
        for thr in cfg.thresholds_deg:
            tag = S.threshold_tag(thr)
            kept = [j for j in range(len(c["facet"])) if c["tilt_deg"][j] <= thr]
            v_c = any(stable_c.get((k, j), False) for j in kept)
            n_cells += 1
            if v_c == bool(row[f"d3_pass_{tag}"]):
                n_agree += 1
            else:
                bad.append(f"@{tag}: mjx {bool(row[f'd3_pass_{tag}'])} c {v_c}")
        if bad:
            worst.append(f"object {ok[k]}: " + ", ".join(bad))
    both = ret_c & ret_j
    return {"agreement": n_agree / max(n_cells, 1), "verdict_cells": n_cells,
            "rollout_agreement": float((ret_c == ret_j).mean()),
            "rollouts_returned_c": int(ret_c.sum()), "rollouts_returned_mjx": int(ret_j.sum()),
            "max_tilt_diff_deg_both_returned": float(np.max(np.abs(tilt[both] - tilt_j[both]))) if both.any() else None,
            "disagreeing_objects": worst[:20]}


def _pool(n):
    return mp.get_context("spawn").Pool(n)


def bench(args) -> dict:
    import jax

    from jaxeval.metrics import stability as S

    names, meshes, ups = build_workload(Path(args.models), args.n_objects, args.seed)
    cfg = S.D3Config()
    # size the chunk to the workload (one fixed shape): the smallest power of two holding all rollouts
    S._CACHE.clear()
    t_plan = time.perf_counter()
    objs = S.prepare_objects(meshes, cfg)
    ok = [i for i, o in enumerate(objs) if o.status == "ok"]
    cands = S.find_candidates([objs[i] for i in ok], np.asarray([ups[i] for i in ok]), cfg)
    plan = S.plan_rollouts([objs[i] for i in ok], cands, cfg)
    n_roll = len(plan["slots"])
    chunk = args.chunk or max(64, 1 << (n_roll - 1).bit_length())
    cfg = S.D3Config(chunk=min(chunk, args.max_chunk))
    t_plan = time.perf_counter() - t_plan  # includes the (small) candidate-kernel compile
    S._CACHE.clear()

    passes = {}
    for name, clear in (("cold", True), ("warm", True), ("device_only", False)):
        if clear:
            S._CACHE.clear()
        tm = {}
        t0 = time.perf_counter()
        rows = S.evaluate_objects(meshes, ups, cfg, timings=tm)
        tm["total"] = time.perf_counter() - t0
        passes[name] = tm
    n_r = passes["warm"]["n_rollouts"]
    result = {
        "workload": "d3", "n_objects": len(meshes), "n_unique_meshes": len({id(m) for m in meshes}),
        "n_rollouts": n_r, "n_steps": cfg.sim.n_steps, "chunk": cfg.chunk, "passes": passes, "plan_s": t_plan,
        "compile_s": passes["cold"]["rollouts"] - passes["warm"]["rollouts"],
        "rollouts_per_s_warm": n_r / passes["warm"]["rollouts"],
        "steps_per_s_warm": n_r * cfg.sim.n_steps / passes["warm"]["rollouts"],
        "d3_pass_5": int(sum(r["d3_pass_5"] for r in rows)), "d3_pass_20": int(sum(r["d3_pass_20"] for r in rows)),
        "statuses": {s: sum(r["d3_status"] == s for r in rows) for s in {r["d3_status"] for r in rows}},
    }
    cores = args.workers or os.cpu_count()
    result["cpu_cores"] = cores
    if args.pybullet != "off":
        try:
            _ref_module()
            import pybullet  # noqa: F401
            have_pb = True
        except ImportError as exc:
            have_pb = False
            result["pybullet"] = {"skipped": f"{exc}"}
        if have_pb:
            sim = cfg.sim
            items = []
            for i, m in enumerate(meshes):
                o = objs[i]
                if o.status != "ok":
                    continue
                if m.is_watertight:
                    mp_ = m.mass_properties
                    com, mass, inertia = np.asarray(mp_.center_mass), mp_.mass * sim.density, np.asarray(mp_.inertia) * sim.density
                else:  # the reference takes jaxeval's repaired mass model for open meshes
                    mm = __import__("jaxeval.physics.mjx_model", fromlist=["mass_model"]).mass_model(m, sim)
                    com, mass, inertia = mm.com, mm.mass, mm.inertia
                items.append((o.hull_vertices, mass, com, inertia, ups[i], i))
            cfg_d = {"friction": sim.friction[0], "thresholds": cfg.thresholds_deg, "perturb_deg": cfg.perturb_deg,
                     "n_perturb": cfg.n_perturb, "duration": sim.duration, "return_tol": cfg.return_tol_deg,
                     "rest_lin": cfg.rest_lin_vel, "rest_ang": cfg.rest_ang_vel, "merge_deg": cfg.merge_deg}
            shards = [[it[:5] for it in items[w::cores]] for w in range(cores)]
            t0 = time.perf_counter()
            with _pool(cores) as pool:
                res = pool.map(_pb_worker, [(s, cfg_d) for s in shards])
            t_pb = time.perf_counter() - t0
            flat = [None] * len(items)
            for w, out in enumerate(res):
                for k, r in enumerate(out):
                    flat[w + k * cores] = r
            n_pb = sum(r[1] for r in flat)
            agree = sum(rows[it[5]][f"d3_pass_{S.threshold_tag(t)}"] == r[0][t]
                        for it, r in zip(items, flat) for t in cfg.thresholds_deg)
            result["pybullet"] = {"seconds": t_pb, "n_rollouts": n_pb, "rollouts_per_s": n_pb / t_pb,
                                  "agreement": agree / (len(items) * len(cfg.thresholds_deg)),
                                  "ratio_cold": t_pb / passes["cold"]["total"],
                                  "ratio_warm": t_pb / passes["warm"]["total"]}
    if args.mujoco_c:
        ok_objs = [objs[i] for i in ok]
        verts = [np.asarray(meshes[i].vertices) for i in ok]
        faces = [np.asarray(meshes[i].faces) for i in ok]
        real = [r for r, s in enumerate(plan["slots"]) if s is not None]
        work = [(int(plan["obj"][r]), plan["qpos0"][r]) for r in real]
        shards = [work[w::cores] for w in range(cores)]
        import dataclasses

        sim_d = dataclasses.asdict(cfg.sim)
        sim_d["friction"] = tuple(sim_d["friction"])
        t0 = time.perf_counter()
        with _pool(cores) as pool:
            res = pool.map(_mjc_worker, [(verts, faces, s, sim_d) for s in shards])
        t_c = time.perf_counter() - t0
        del ok_objs
        flat = [None] * len(work)
        for w, (out, _, _) in enumerate(res):
            for k, st in enumerate(out):
                flat[w + k * cores] = st
        # wall time includes process start, imports and model builds; the slowest worker's stepping
        # alone is the C simulator's own share (the fair figure against MJX's rollout phase)
        t_step = max(r[2] for r in res)
        result["mujoco_c"] = {"seconds": t_c, "n_rollouts": len(work), "rollouts_per_s": len(work) / t_c,
                              "ratio_cold": t_c / passes["cold"]["total"], "ratio_warm": t_c / passes["warm"]["total"],
                              "step_seconds_slowest_worker": t_step,
                              "build_seconds_all_workers": float(sum(r[1] for r in res)),
                              "ratio_step_vs_warm_rollouts": t_step / passes["warm"]["rollouts"],
                              "ratio_step_vs_cold_total": t_step / passes["cold"]["total"],
                              **mujoco_c_agreement(np.asarray(flat), real, plan, cands, ok, rows, cfg)}
    dev = jax.devices()[0]
    result.update(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
                  python=platform.python_version(), host_cpus=os.cpu_count())
    try:
        import mujoco

        result["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return result


def report(r: dict) -> str:
    p = r["passes"]
    lines = [f"D3 pass on {r['device']}: {r['n_objects']} objects, {r['n_rollouts']} rollouts x {r['n_steps']} steps, "
             f"chunk {r['chunk']}",
             f"{'pass':12s} {'prepare':>9s} {'candid.':>9s} {'rollouts':>9s} {'total':>9s}"]
    for k, v in p.items():
        lines.append(f"{k:12s} {v['prepare']:9.2f} {v['candidates']:9.2f} {v['rollouts']:9.2f} {v['total']:9.2f}")
    lines.append(f"compile {r['compile_s']:.2f} s; warm {r['rollouts_per_s_warm']:.0f} rollouts/s "
                 f"({r['steps_per_s_warm'] / 1e6:.2f} M steps/s); D3 pass@5 {r['d3_pass_5']}, @20 {r['d3_pass_20']}")
    for ref in ("pybullet", "mujoco_c"):
        if ref in r and "seconds" in r[ref]:
            x = r[ref]
            extra = f", verdict agreement {x['agreement'] * 100:.1f}%" if "agreement" in x else ""
            lines.append(f"{ref} on {r['cpu_cores']} CPU cores: {x['seconds']:.2f} s, {x['rollouts_per_s']:.0f} rollouts/s; "
                         f"speed-up cold {x['ratio_cold']:.1f}x, warm {x['ratio_warm']:.1f}x{extra}")
            if "step_seconds_slowest_worker" in x:
                lines.append(f"  {ref} stepping only (slowest worker): {x['step_seconds_slowest_worker']:.3f} s; "
                             f"vs MJX cold total {x['ratio_step_vs_cold_total']:.2f}x, vs MJX warm rollouts "
                             f"{x['ratio_step_vs_warm_rollouts']:.2f}x; rollout agreement {x.get('rollout_agreement', float('nan')) * 100:.1f}%")
        elif ref in r:
            lines.append(f"{ref}: {r[ref]}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m jaxeval.bench stability", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    default_models = REPO.parent / "shared" / "data" / "ycb_models"
    ap.add_argument("--models", default=os.environ.get("JAXEVAL_YCB_MODELS", str(default_models)))
    ap.add_argument("--n-objects", type=int, default=146)
    ap.add_argument("--chunk", type=int, default=0, help="rollouts per launch (0: all rollouts in one launch)")
    ap.add_argument("--max-chunk", type=int, default=8192)
    ap.add_argument("--pybullet", choices=["auto", "off"], default="auto")
    ap.add_argument("--mujoco-c", action="store_true", help="also time MuJoCo C on the same rollouts")
    ap.add_argument("--workers", type=int, default=0, help="CPU processes for the references (0: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_stability.json")
    args = ap.parse_args(argv)
    result = bench(args)
    print(report(result))
    Path(args.out).write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
