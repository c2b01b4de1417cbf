"""Statistics of grasp transfer (paper Section 4, Fig. grasp_vs_chamfer): shares with Wilson intervals,
Pearson r of per-object Chamfer distance against grasp success (with and without objects lacking a
valid grasp) and a LOESS fit with a 95% bootstrap band (statsmodels). Host side (numpy/scipy)."""
from __future__ import annotations

import math

import numpy as np


def share(k: int, n: int, confidence: float = 0.95) -> dict:
    """{k, n, share, ci_low, ci_high}: k / n with its Wilson score interval (scipy binomtest); NaN at n = 0."""
    from scipy.stats import binomtest

    k, n = int(k), int(n)
    if n <= 0:
        return {"k": k, "n": n, "share": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return {"k": k, "n": n, "share": k / n, "ci_low": float(ci.low), "ci_high": float(ci.high)}


def pearson_chamfer_success(chamfer: np.ndarray, success: np.ndarray, has_grasp: np.ndarray) -> dict:
    """Per-object Chamfer distance [O], success rate [O] (0 for objects without a valid grasp, as the
    paper counts them) and has_grasp [O] bool -> {r_all, p_all, n_all, r_valid, p_valid, n_valid}
    (scipy.stats.pearsonr; NaN where fewer than 3 objects or a constant input)."""
    from scipy.stats import pearsonr

    x = np.asarray(chamfer, np.float64)
    y = np.asarray(success, np.float64)
    g = np.asarray(has_grasp, bool)
    fin = np.isfinite(x) & np.isfinite(y)
    out = {}
    for tag, sel in (("all", fin), ("valid", fin & g)):
        n = int(sel.sum())
        if n >= 3 and np.ptp(x[sel]) > 0 and np.ptp(y[sel]) > 0:
            r = pearsonr(x[sel], y[sel])
            out[f"r_{tag}"], out[f"p_{tag}"] = float(r.statistic), float(r.pvalue)
        else:
            out[f"r_{tag}"], out[f"p_{tag}"] = math.nan, math.nan
        out[f"n_{tag}"] = n
    return out


def loess_band(x: np.ndarray, y: np.ndarray, grid: np.ndarray | None = None, frac: float = 2 / 3,
               n_boot: int = 500, confidence: float = 0.95, seed: int = 0) -> dict:
    """LOESS (statsmodels ``lowess``, ``frac``, 3 robustifying iterations) of y on x evaluated at
    ``grid`` (default 50 points over the range of x), and a pointwise ``confidence`` band from
    ``n_boot`` bootstrap resamples of the (x, y) pairs (percentile intervals; resamples whose x
    range does not cover a grid point give NaN there and are ignored). Returns {grid, fit, low, high, n}."""
    from statsmodels.nonparametric.smoothers_lowess import lowess

    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if grid is None:
        grid = np.linspace(x.min(), x.max(), 50) if len(x) else np.zeros(0)
    grid = np.asarray(grid, np.float64)
    nan = np.full(len(grid), np.nan)
    if len(x) < 4 or np.ptp(x) <= 0:
        return {"grid": grid, "fit": nan, "low": nan, "high": nan, "n": int(len(x))}
    fit = lowess(y, x, frac=frac, it=3, xvals=grid)
    rng = np.random.default_rng(seed)
    boots = np.full((n_boot, len(grid)), np.nan)
    for b in range(n_boot):
        i = rng.integers(0, len(x), len(x))
        xb, yb = x[i], y[i]
        if np.ptp(xb) <= 0:
            continue
        with np.errstate(all="ignore"):
            fb = lowess(yb, xb, frac=frac, it=3, xvals=grid)
        fb[(grid < xb.min()) | (grid > xb.max())] = np.nan
        boots[b] = fb
    a = (1 - confidence) / 2
    with np.errstate(all="ignore"):
        low = np.nanquantile(boots, a, axis=0)
        high = np.nanquantile(boots, 1 - a, axis=0)
    return {"grid": grid, "fit": fit, "low": low, "high": high, "n": int(len(x))}
