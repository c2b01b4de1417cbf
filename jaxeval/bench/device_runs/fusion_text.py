"""The HLO of named GPU fusions from an XLA dump (``XLA_FLAGS=--xla_dump_to=DIR``): for each name as the
profiler prints it (``loop_select_fusion_3``), the instruction that launches it (``%loop_select_fusion.3 =``)
in the largest after-optimizations module, its operand shapes, and the fused computation it calls, so a
profile's busiest XLA ops can be traced back to the JAX code that made them.

    python3 jaxeval/bench/device_runs/fusion_text.py DUMP_DIR NAME [NAME ...] > fusions.txt
"""
from __future__ import annotations

import pathlib
import re
import sys


def main(dump: str, names: list[str]) -> None:
    files = sorted(pathlib.Path(dump).glob("*after_optimizations.txt"), key=lambda p: p.stat().st_size)
    if not files:
        print("no after_optimizations modules in", dump)
        return
    text = files[-1].read_text()
    print("module", files[-1].name, len(text), "chars")
    for name in names:
        hlo = re.sub(r"_(\d+)$", r".\1", name)  # the profiler's loop_select_fusion_3 is HLO's loop_select_fusion.3
        m = re.search(r"^\s*(?:ROOT )?%?" + re.escape(hlo) + r" = .*$", text, re.M)
        print("\n=====", name, "->", hlo)
        if not m:
            print("(not found)")
            continue
        line = m.group(0).strip()
        print(line[:1500])
        called = re.search(r"calls=%?([\w.\-]+)", line)
        if called:
            body = re.search(r"^%?" + re.escape(called.group(1)) + r" .*?\{\n(.*?)^\}", text, re.M | re.S)
            print(body.group(1)[:4000] if body else "(body not found)")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
