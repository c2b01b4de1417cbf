"""``bench d1``'s winners file: a slice of the protocol set (``--items``) gets the whole set's samples,
so its winners equal the whole run's bit for bit (a known answer for ``--winners-from``), and a
different set is reported as different."""
import json

from jaxeval.bench.__main__ import main

SMALL = ["--points", "300", "--starts", "4", "--stages", "0:0:10:1", "--repeat", "0", "--ref-objects", "0"]


def test_item_slice_keeps_the_samples_and_winners(tmp_path, shared_data):
    models = ["--models", str(shared_data / "ycb_models")]
    whole, part = tmp_path / "whole.json", tmp_path / "part.json"
    main(["d1", "--objects", "4", *SMALL, *models, "--out", str(whole)])
    main(["d1", "--objects", "4", "--items", "1:4:2", *SMALL, *models, "--winners-from", str(whole), "--out", str(part)])
    w, p = json.loads(whole.read_text()), json.loads(part.read_text())
    assert [x["object"] for x in p["winners"]] == [w["winners"][k]["object"] for k in (1, 3)]
    assert p["winners_vs"] == {"file": str(whole), "objects": 2, "same_start": 2, "max_abs_rel_gap": 0.0,
                               "over_0p1pct": 0}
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
