"""The D3 benchmark's MuJoCo C verdict comparison (jaxeval.bench.stability.mujoco_c_agreement) on a
hand-built plan: final states whose verdicts are known, against MJX rows that agree or disagree."""
import math

import numpy as np

from jaxeval.bench.stability import mujoco_c_agreement
from jaxeval.metrics import stability as S


def _case():
    cfg = S.D3Config()
    cands = [{"facet": [0, 1], "tilt_deg": np.array([0.0, 10.0])}]
    # object 0: candidate 0 twice (one returns, one tips 30 deg), candidate 1 once (still moving), one pad
    plan = {"slots": [(0, 0), (0, 0), (0, 1), None], "up": np.tile([0.0, 0.0, 1.0], (4, 1))}
    h = math.radians(15.0)
    st = np.zeros((3, 13))
    st[:, 3] = 1.0                                   # identity quaternion (w, x, y, z)
    st[1, 3:7] = [math.cos(h), math.sin(h), 0, 0]    # 30 deg about x
    st[2, 7] = 10 * cfg.rest_lin_vel                 # not at rest
    row = {"d3_rollout_tilt_deg": [0.1, 30.0, 0.2], "d3_rollout_at_rest": [True, True, False]}
    for t in cfg.thresholds_deg:
        row[f"d3_pass_{S.threshold_tag(t)}"] = True  # candidate 0 (tilt 0) is stable: passes everywhere
    return cfg, cands, plan, st, row


def test_agreeing_rows():
    cfg, cands, plan, st, row = _case()
    r = mujoco_c_agreement(st, [0, 1, 2], plan, cands, [0], [row], cfg)
    assert r["agreement"] == 1.0 and r["rollout_agreement"] == 1.0
    assert r["rollouts_returned_c"] == 1 == r["rollouts_returned_mjx"]
    assert r["verdict_cells"] == len(cfg.thresholds_deg) and r["disagreeing_objects"] == []
    assert abs(r["max_tilt_diff_deg_both_returned"] - 0.1) < 1e-9


def test_disagreeing_rows():
    cfg, cands, plan, st, row = _case()
    st[0, 3:7] = st[1, 3:7]                          # C: the only returning rollout now tips
    r = mujoco_c_agreement(st, [0, 1, 2], plan, cands, [0], [row], cfg)
    assert r["agreement"] == 0.0 and abs(r["rollout_agreement"] - 2 / 3) < 1e-12
    assert r["rollouts_returned_c"] == 0 and r["max_tilt_diff_deg_both_returned"] is None
    assert len(r["disagreeing_objects"]) == 1
