"""Issue 13's winner criteria: a ``bench d1`` JSON's winners against float64 reference rows
(``ref_winners.py`` JSON lines; several files may be given), or one reference's rows (a ``.jsonl``)
against another's. Prints one line per object found in both and the summary of
``bench.protocol.compare_winners`` (rotation angles where both sides kept them).

    python3 jaxeval/bench/device_runs/compare_winners.py D1.json REF.jsonl [REF.jsonl ...]
    python3 jaxeval/bench/device_runs/compare_winners.py BRUTE64.jsonl SCIPY.jsonl   # one reference against another
"""
from __future__ import annotations

import json
import sys

from jaxeval.bench import protocol as P
from ref_winners import read_rows  # a sibling script


def main(d1_path: str, *ref_paths: str) -> dict:
    mine = read_rows([d1_path]) if d1_path.endswith(".jsonl") else json.load(open(d1_path))["winners"]
    theirs = {row["object"]: row for row in read_rows(ref_paths)}
    for w in mine:
        r = theirs.get(w["object"])
        if r is None:
            continue
        deg = P.rotation_deg(w["rotation"], r["rotation"]) if "rotation" in w and "rotation" in r else float("nan")
        print(f"{w['object']:45s} ref start {r['start']:4d} rmse {r['rmse']:.7e}  ours {w['start']:4d} "
              f"gap {(w['rmse'] - r['rmse']) / r['rmse']:+.2e}  rotation {deg:.3f} deg")
    summary = P.compare_winners(mine, theirs)
    both = [(w, theirs[w["object"]]) for w in mine if w["object"] in theirs and "digest" in w and "digest" in theirs[w["object"]]]
    if both:  # the same inputs on both sides (protocol.item_digests)
        summary["same_inputs"] = f"{sum(a['digest'] == b['digest'] for a, b in both)}/{len(both)}"
    print(summary)
    return summary


if __name__ == "__main__":
    main(*sys.argv[1:])
