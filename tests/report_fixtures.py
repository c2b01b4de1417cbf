"""Small finished runs on disk for the report tests: results/pairs/scenes tables with README's columns,
protocol.json cards and Hydra's .hydra/overrides.yaml, values chosen so every verdict is known."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

# D3 rows: (candidate tilts, candidate stable, rollout candidate, rollout tilt, at rest, status)
#   -> known verdicts at 5 / 20 / 30 / 100 degrees with return tolerance 2 degrees
D3_CASES = [
    # stable candidate at 3 deg (rollouts return): pass @5, @20
    ([3.0, 40.0], [True, None], [0, 0], [0.5, 0.7], [True, True], "ok", {5: True, 20: True, 30: True, 100: None}),
    # the only candidate within 20 is at 12 deg and stable; the 3-deg one falls over: fail @5, pass @20
    ([3.0, 12.0, 90.0], [False, True, None], [0, 0, 1, 1], [5.0, 6.0, 0.4, 3.0], [True, True, True, True], "ok",
     {5: False, 20: True, 30: True, 100: None}),
    # returns in tilt but never at rest: fail everywhere simulated
    ([1.0], [False], [0, 0], [0.2, 0.3], [False, False], "ok", {5: False, 20: False, 30: False, 100: False}),
    # simulation failed: None everywhere (counted as not stable in the verdict)
    (None, None, None, None, None, "failed", {5: None, 20: None, 30: None, 100: None}),
]


def object_rows(model: str, dataset: str, cd_scale: float, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    objs = [("scene_000", "000_box", 1.0), ("scene_000", "001_can", 0.6), ("scene_001", "003_mug", 0.97),
            ("scene_001", "004_bowl", 0.3)]
    for i, (sid, oid, vf) in enumerate(objs):
        tilts, stab, rc, rt, rest, st, _ = D3_CASES[i]
        cd = cd_scale * (0.002 + 0.002 * i) + rng.uniform(0, 1e-4)
        occluded = vf < 0.95
        row = {"model": model, "dataset": dataset, "scene_id": sid, "object_id": oid,
               "status": "ok", "reason": "", "flags": "", "cd": cd, "cd_max": 4 * cd, "visib_fract": vf,
               "occlusion_fraction": 1 - vf,
               "d3_status": st, "d3_excluded": False,
               "d3_candidate_tilt_deg": None if tilts is None else np.array(tilts),
               "d3_candidate_stable": None if stab is None else np.array(stab, dtype=object),
               "d3_rollout_candidate": None if rc is None else np.array(rc),
               "d3_rollout_tilt_deg": None if rt is None else np.array(rt),
               "d3_rollout_at_rest": None if rest is None else np.array(rest)}
        for t in (5, 20):
            v = D3_CASES[i][6][t]
            row[f"d3_pass_{t}"] = bool(v) if v is not None else False
        # the GT control: always the first case (stable)
        g = D3_CASES[0]
        row.update({"gt_d3_status": "ok", "gt_d3_candidate_tilt_deg": np.array(g[0]),
                    "gt_d3_candidate_stable": np.array(g[1], dtype=object), "gt_d3_rollout_candidate": np.array(g[2]),
                    "gt_d3_rollout_tilt_deg": np.array(g[3]), "gt_d3_rollout_at_rest": np.array(g[4]),
                    "gt_d3_pass_5": True, "gt_d3_pass_20": True})
        if occluded:
            vis = cd * 0.8
            occ = vis * (1.05 if i % 2 else 1.6) * (1 + 0.5 * (cd_scale - 1))
            row.update({"d4_status": "ok", "d4_evaluable": True, "d4_cd_visible": vis, "d4_cd_occluded": occ,
                        "d4_ratio": occ / vis, "d4_increase": occ / vis - 1, "d4_pass": bool(occ <= 1.1 * vis)})
        else:
            row.update({"d4_status": "ok", "d4_evaluable": False, "d4_cd_visible": np.nan,
                        "d4_cd_occluded": np.nan, "d4_ratio": np.nan, "d4_increase": np.nan, "d4_pass": None})
        rows.append(row)
    # one failed reconstruction
    rows.append({"model": model, "dataset": dataset, "scene_id": "scene_002", "object_id": "002_bottle",
                 "status": "missing_recon", "reason": "no file", "flags": "", "cd": np.nan, "cd_max": np.nan,
                 "visib_fract": 1.0, "occlusion_fraction": 0.0, "d3_status": "failed", "d3_excluded": False,
                 "d3_pass_5": False, "d3_pass_20": False, "gt_d3_status": "ok",
                 "gt_d3_candidate_tilt_deg": np.array(D3_CASES[0][0]),
                 "gt_d3_candidate_stable": np.array(D3_CASES[0][1], dtype=object),
                 "gt_d3_rollout_candidate": np.array(D3_CASES[0][2]), "gt_d3_rollout_tilt_deg": np.array(D3_CASES[0][3]),
                 "gt_d3_rollout_at_rest": np.array(D3_CASES[0][4]), "gt_d3_pass_5": True, "gt_d3_pass_20": True,
                 "d4_status": "skipped", "d4_evaluable": False, "d4_cd_visible": np.nan, "d4_cd_occluded": np.nan,
                 "d4_pass": None})
    return rows


def scene_rows(model: str, dataset: str, colliding: bool) -> list[dict]:
    return [
        {"model": model, "dataset": dataset, "scene_id": "scene_000", "status": "ok", "flags": "", "collision": colliding,
         "d2_pass": not colliding, "gt_collision": False, "n_pairs": 1, "n_colliding_pairs": int(colliding),
         "n_objects": 2, "n_pairs_failed": 0, "max_penetration_depth_m": 0.001 if colliding else 0.0,
         "gt_max_penetration_depth_m": 0.0, "gt_n_colliding_pairs": 0},
        {"model": model, "dataset": dataset, "scene_id": "scene_001", "status": "ok", "flags": "", "collision": False,
         "d2_pass": True, "gt_collision": False, "n_pairs": 0, "n_colliding_pairs": 0, "n_objects": 2,
         "n_pairs_failed": 0, "max_penetration_depth_m": 0.0, "gt_max_penetration_depth_m": 0.0,
         "gt_n_colliding_pairs": 0},
        {"model": model, "dataset": dataset, "scene_id": "scene_002", "status": "ok", "flags": "", "collision": False,
         "d2_pass": True, "gt_collision": True, "n_pairs": 2, "n_colliding_pairs": 0, "n_objects": 3,
         "n_pairs_failed": 0, "max_penetration_depth_m": 0.0, "gt_max_penetration_depth_m": 0.002,
         "gt_n_colliding_pairs": 1},
    ]


def pair_rows(model: str, dataset: str, colliding: bool) -> list[dict]:
    base = {"model": model, "dataset": dataset, "status": "ok", "reason": "", "flags": ""}
    return [{**base, "scene_id": "scene_000", "index_a": 0, "index_b": 1, "object_a": "000_box", "object_b": "001_can",
             "collision": colliding, "gt_collision": False},
            {**base, "scene_id": "scene_002", "index_a": 0, "index_b": 1, "object_a": "a", "object_b": "b",
             "collision": False, "gt_collision": True},
            {**base, "scene_id": "scene_002", "index_a": 1, "index_b": 2, "object_a": "b", "object_b": "c",
             "collision": False, "gt_collision": False}]


MODELS = {"oracle": (1.0, False), "inflated": (2.0, True)}


def write_run(run_dir: Path, overrides: list[str], config: dict, dataset: str = "scenes",
              grasps: bool = False, timing: bool = False, picture: bool = True) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    objs, scenes, pairs = [], [], []
    for k, (model, (scale, coll)) in enumerate(MODELS.items()):
        objs += object_rows(model, dataset, scale, k)
        scenes += scene_rows(model, dataset, coll)
        pairs += pair_rows(model, dataset, coll)
    pd.DataFrame(objs).to_parquet(run_dir / "results.parquet", index=False)
    pd.DataFrame(scenes).to_parquet(run_dir / "scenes.parquet", index=False)
    pd.DataFrame(pairs).to_parquet(run_dir / "pairs.parquet", index=False)
    card = {"config": config, "config_hash": str(abs(hash(json.dumps(config, sort_keys=True))))[:12],
            "profile": "quick", "argv": overrides}
    (run_dir / "protocol.json").write_text(json.dumps(card))
    (run_dir / ".hydra").mkdir(exist_ok=True)
    (run_dir / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if grasps:
        rows = []
        for model, (scale, _) in MODELS.items():
            for r in object_rows(model, dataset, scale, 0)[:4]:
                p = max(0.0, 1.0 - r["cd"] * 150)
                for j in range(10):
                    rows.append({"model": model, "dataset": dataset, "scene_id": r["scene_id"],
                                 "object_id": r["object_id"], "grasp_index": j, "success": j < round(10 * p)})
        pd.DataFrame(rows).to_parquet(run_dir / "grasps.parquet", index=False)
    if timing:
        rows = []
        for model, (scale, _) in MODELS.items():
            for sid in ("scene_000", "scene_001", "scene_002"):
                rows.append({"model": model, "dataset": dataset, "scene_id": sid, "object_id": None, "call_index": 0,
                             "warmup": True, "status": "ok", "wall_s": 30.0, "n_objects": 2,
                             "device_mem_peak_bytes": 4e9, "host_rss_peak_bytes": 1e9})
                rows.append({"model": model, "dataset": dataset, "scene_id": sid, "object_id": None, "call_index": 1,
                             "warmup": False, "status": "ok", "wall_s": 1.5 * scale, "n_objects": 2,
                             "device_mem_peak_bytes": 3e9 * scale, "host_rss_peak_bytes": 1e9})
        pd.DataFrame(rows).to_parquet(run_dir / "timing.parquet", index=False)
    if picture:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        (run_dir / "figures").mkdir(exist_ok=True)
        for sid in ("scene_000", "scene_001"):
            fig, ax = plt.subplots(figsize=(2, 1.5))
            ax.plot([0, 1], [0, 1])
            fig.savefig(run_dir / "figures" / f"{dataset}_{sid}.png", dpi=50)
            plt.close(fig)
    return run_dir


def base_config(d1_mm: float = 5.0, sampling: str = "area") -> dict:
    return {"metric": {"d1_threshold_mm": d1_mm}, "sampling": sampling, "seed": 0,
            "stability": {"thresholds_deg": [5.0, 20.0], "return_tol_deg": 2.0},
            "occlusion": {"threshold": 1.1}, "model": {"names": list(MODELS)}}


def write_sweep(root: Path, **kw) -> Path:
    """A 4-point Hydra multirun: metric.d1_threshold_mm=1,5 x sampling=area,fps."""
    for mm in (1, 5):
        for s in ("area", "fps"):
            ov = [f"metric.d1_threshold_mm={mm}", f"sampling={s}"]
            write_run(root / ",".join(ov), ov, base_config(mm, s), **kw)
    (root / "multirun.yaml").write_text("hydra: {}\n")
    return root
