"""Markdown table helpers shared by every plugin's summary section (host side)."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd


def ci_strings(low, high) -> list[str]:
    """"[lo, hi]" percent strings of two columns of interval bounds (0-1); n/a where undefined."""
    return [f"[{a * 100:.0f}, {b * 100:.0f}]" if isinstance(a, (int, float)) and math.isfinite(a) else "n/a"
            for a, b in zip(low, high)]


def md_table(df: pd.DataFrame, cols: list[tuple[str, str, str]]) -> str:
    """Markdown of ``df`` with (column, header, format) triples; fmt "pct" (0-1 -> %), "mm", or a format spec."""
    lines = ["| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c, _, fmt in cols:
            v = r.get(c)
            if v is None or (isinstance(v, float) and not np.isfinite(v)):
                cells.append("n/a")
            elif fmt == "pct":
                cells.append(f"{v * 100:.0f}%")
            elif fmt == "mm":
                cells.append(f"{v * 1000:.2f}")
            else:
                cells.append(format(v, fmt))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
