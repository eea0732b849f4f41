"""The statistics of the comparison: a mean with its confidence interval, a paired difference,
and the spread across seeds.

Views are the unit of a confidence interval: every model of a pipeline is rendered on the
same test (and validation) views, so "is model A better than model B" is a question about
the per-view differences A_v - B_v, not about two separate means (the views' difficulty,
which varies far more than the models do, cancels in the difference).  The interval is
Student's t over the views: mean +- t_{0.975, n-1} * s / sqrt(n) with the sample standard
deviation s (ddof 1).  The views of one scene are not independent draws from all possible
scenes; the interval says how much the figure would move with other views of the same
scene, not with another scene -- the seeds and the three built-in scenes say that.

Pure Python (no torch, no scipy): the report and the API both read it.
"""

from __future__ import annotations

import math
import statistics
from typing import Any, Sequence

LEVEL = 0.95


def t_quantile(df: int, level: float = LEVEL) -> float:
    """The two-sided Student-t critical value: P(|T_df| <= t) = level.

    Closed forms for df 1 and 2; otherwise Newton's method on the t CDF, which is integrated
    from the density by Simpson's rule (the density is smooth and the root lies below 13 for
    df >= 3 at any level up to 0.999, so 2000 panels give far more digits than a report
    prints).  No scipy: importing scipy.stats costs seconds, this costs milliseconds."""
    if df < 1:
        raise ValueError(f"t quantile needs df >= 1, got {df}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    p = 0.5 + level / 2.0
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    if df == 2:
        return (2 * p - 1) * math.sqrt(2.0 / (4 * p * (1 - p)))
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def pdf(x: float) -> float:
        return math.exp(log_norm - (df + 1) / 2 * math.log1p(x * x / df))

    def cdf_above_half(x: float, panels: int = 2000) -> float:  # P(0 <= T <= x), Simpson's rule
        h = x / panels
        total = pdf(0.0) + pdf(x) + sum((4 if i % 2 else 2) * pdf(i * h) for i in range(1, panels))
        return total * h / 3

    z = statistics.NormalDist().inv_cdf(p)
    x = z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)  # Cornish-Fisher start
    for _ in range(30):
        step = (cdf_above_half(x) - (p - 0.5)) / pdf(x)
        x -= step
        if abs(step) < 1e-12 * max(1.0, x):
            break
    return x


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean_ci(values: Sequence[float | None], level: float = LEVEL) -> dict[str, Any]:
    """``{"mean", "std", "n", "ci_low", "ci_high", "half_width", "level"}`` over the finite
    values.  ``std`` is the sample standard deviation; one value has no interval (None)."""
    vals = _finite(values)
    n = len(vals)
    if n == 0:
        return {"mean": None, "std": None, "n": 0, "ci_low": None, "ci_high": None, "half_width": None, "level": level}
    mean = statistics.fmean(vals)
    if n == 1:
        return {"mean": mean, "std": None, "n": 1, "ci_low": None, "ci_high": None, "half_width": None, "level": level}
    std = statistics.stdev(vals)
    half = t_quantile(n - 1, level) * std / math.sqrt(n)
    return {"mean": mean, "std": std, "n": n, "ci_low": mean - half, "ci_high": mean + half, "half_width": half, "level": level}


def paired_difference(a: Sequence[float | None], b: Sequence[float | None], level: float = LEVEL) -> dict[str, Any]:
    """Per-view differences ``a_v - b_v`` of two models on the same views: their mean and CI,
    the views ``a`` won (``a_v > b_v``) out of ``n``, and whether the CI excludes 0.
    Views where either value is missing are left out of both."""
    if len(a) != len(b):
        raise ValueError(f"paired difference of {len(a)} and {len(b)} views: both models must be evaluated on the same views")
    diffs = [float(x) - float(y) for x, y in zip(a, b)
             if x is not None and y is not None and math.isfinite(float(x)) and math.isfinite(float(y))]
    out = mean_ci(diffs, level)
    out["wins"] = sum(1 for d in diffs if d > 0)
    out["ties"] = sum(1 for d in diffs if d == 0)
    out["significant"] = significant(out)
    return out


def significant(ci: dict[str, Any]) -> bool:
    """True when the interval lies entirely on one side of 0 (a gain -- or a loss -- that the
    views support); False when it includes 0 or there is no interval."""
    lo, hi = ci.get("ci_low"), ci.get("ci_high")
    return lo is not None and hi is not None and (lo > 0 or hi < 0)


def across_seeds(values: Sequence[float | None], level: float = LEVEL) -> dict[str, Any]:
    """The spread of one figure over repeated pipelines (seeds): mean, sample std, min, max and
    the t interval of the mean (wide for three seeds -- t_{0.975,2} = 4.30 -- as it should be)."""
    out = mean_ci(values, level)
    vals = _finite(values)
    out["min"] = min(vals) if vals else None
    out["max"] = max(vals) if vals else None
    out["values"] = vals
    return out


def verdict(diff: dict[str, Any]) -> str:
    """The words for a paired difference: "significant gain", "significant loss" or
    "not significant" (the CI includes 0)."""
    if not significant(diff):
        return "not significant"
    return "significant gain" if diff["mean"] > 0 else "significant loss"


def format_diff(diff: dict[str, Any]) -> str:
    """``+0.42 dB [95% CI +0.10, +0.74], 38/50 views, significant gain``."""
    if diff.get("mean") is None:
        return "n/a"
    level = int(round(100 * diff.get("level", LEVEL)))
    ci = (f" [{level}% CI {diff['ci_low']:+.2f}, {diff['ci_high']:+.2f}]" if diff.get("ci_low") is not None else " [no CI: one view]")
    return f"{diff['mean']:+.2f} dB{ci}, won {diff['wins']}/{diff['n']} views, {verdict(diff)}"
