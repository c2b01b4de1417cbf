"""Statistics shared by every desideratum's summary (host side, scipy).

A *cell* is the one shape every verdict and share takes: ``{k, n, share, ci_low, ci_high}`` with a
95% Wilson score interval, ``share`` NaN when ``n == 0`` (nothing evaluable: reported as n/a, never
as a pass)."""
from __future__ import annotations

import math

from scipy.stats import binomtest


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (scipy); (nan, nan) when n == 0."""
    if n == 0:
        return float("nan"), float("nan")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def share(k: int, n: int, **extra) -> dict:
    """A verdict cell: k of n with its 95% Wilson interval (extra keys, e.g. ``n_na``, are kept)."""
    lo, hi = wilson_interval(k, n)
    return {"k": int(k), "n": int(n), "share": k / n if n else float("nan"), "ci_low": lo, "ci_high": hi,
            **extra}


def format_cell(cell: dict | None) -> str:
    """``"83% [44, 97] (n=6)"``; ``n/a`` for a missing or empty cell (with the count not evaluable)."""
    if not cell or not cell.get("n"):
        na = (cell or {}).get("n_na")
        return f"n/a ({na} not evaluable)" if na else "n/a"
    out = f"{cell['share'] * 100:.0f}% [{cell['ci_low'] * 100:.0f}, {cell['ci_high'] * 100:.0f}] (n={cell['n']})"
    if cell.get("n_na"):
        out += f", {cell['n_na']} n/a"
    return out


def is_finite(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False
