"""Paired comparisons of strategies flown through the same sampled winds.

Within a wind class, sample i of every strategy is the same wind, so two strategies' outcomes
are paired: the comparison is made on the samples both flew (the first min(n_a, n_b); the solver
strategies fly only the first samples of the same batch), and every column of a row is over
those paired samples only.

Collisions are paired binary outcomes, so the test is the exact McNemar test: only the
discordant samples carry information about which strategy collides more (a wind both survive,
or both collide in, says nothing about the difference). Under the null hypothesis that neither
strategy collides more, each of the b + c discordant samples is equally likely to be "A only"
or "B only", so min(b, c) is Binomial(b + c, 1/2) and the two-sided p-value is
min(1, 2 P[X <= min(b, c)]). Tests for two independent proportions (chi-square, Fisher) would
ignore the pairing and lose the power it gives; the chi-square form of McNemar is an
approximation that fails on the few discordant samples a rare-collision comparison has.

Fuel is compared by the mean of the paired differences a - b with a two-sided Student t
interval on those differences.

The p-values are per row and not corrected for multiple comparisons: a table of many classes
and pairs will show some small p-values by chance. `mcnemar_holm_p` is the Holm step-down
adjustment over all rows of the table, for claims that must hold jointly; the `verdict` column
reads the per-row p-value at level 0.05.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
import scipy.stats

LEVEL = 0.05  # significance level of the verdict column (per row)
SKIPPED = ("funnel_check",)  # flies other initial states: not paired with the strategies

COMPARISON_COLUMNS = (
    "wind_class",
    "strategy_a",
    "strategy_b",
    "n",
    "collisions_a",
    "collisions_b",
    "a_only",
    "b_only",
    "mcnemar_exact_p",
    "mcnemar_holm_p",
    "collision_rate_diff",
    "fuel_diff_mean",
    "fuel_diff_ci95_low",
    "fuel_diff_ci95_high",
    "verdict",
)


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts b (A only) and c (B only):
    min(1, 2 BinomCDF(min(b, c); b + c, 1/2)); 1 when b + c = 0."""
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: counts must be non-negative, got b={b}, c={c}")
    if b + c == 0:
        return 1.0
    return float(min(1.0, 2.0 * scipy.stats.binom.cdf(min(b, c), b + c, 0.5)))


def paired_difference(
    a: np.ndarray, b: np.ndarray, confidence: float = 0.95
) -> tuple[float, float, float]:
    """Mean of a - b and its two-sided Student t interval (mean, low, high) at `confidence`.

    Degenerate cases give low = high = mean: a single pair (n = 1, no variance estimate) and
    differences with zero variance, where a spread no larger than floating-point rounding of
    the inputs (8 eps max(|a|, |b|)) counts as zero, so a constant shift has zero width."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(
            f"paired_difference: need two 1-d arrays of one length, got {a.shape}, {b.shape}"
        )
    if a.size == 0:
        raise ValueError("paired_difference: no paired samples")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"paired_difference: confidence must be in (0, 1), got {confidence}")
    d = a - b
    n = d.size
    mean = float(np.mean(d))
    if n == 1:
        return mean, mean, mean
    sd = float(np.std(d, ddof=1))
    rounding = 8.0 * np.finfo(float).eps * float(max(np.max(np.abs(a)), np.max(np.abs(b))))
    if sd <= rounding:
        return mean, mean, mean
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / np.sqrt(n)
    return mean, mean - half, mean + half


def holm(p: Sequence[float]) -> np.ndarray:
    """Holm step-down adjusted p-values of `p` (family-wise error over all of them)."""
    p = np.asarray(p, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    stepped = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(stepped)
    return adjusted


def _verdict(a_only: int, b_only: int, n: int, p: float) -> str:
    """Short text reading of one row at level LEVEL (per-row p-value)."""
    if n == 0:
        return "no paired samples"
    shown = "p < 1e-300" if p < 1e-300 else f"p = {p:.2g}"
    if p >= LEVEL:
        return f"no significant difference ({shown})"
    return f"{'a' if a_only > b_only else 'b'} collides more ({shown})"


def _row(wind_class: str, name_a: str, name_b: str, ma, mb) -> dict[str, object]:
    """One comparison row of strategies a and b on their paired samples."""
    hit_a = np.asarray(ma["collided"], dtype=bool)
    hit_b = np.asarray(mb["collided"], dtype=bool)
    n = min(hit_a.size, hit_b.size)
    hit_a, hit_b = hit_a[:n], hit_b[:n]
    a_only = int(np.sum(hit_a & ~hit_b))
    b_only = int(np.sum(hit_b & ~hit_a))
    p = mcnemar_exact(a_only, b_only)
    if n:
        fuel = paired_difference(np.asarray(ma["fuel"])[:n], np.asarray(mb["fuel"])[:n], 0.95)
    else:
        fuel = (np.nan, np.nan, np.nan)
    return dict(
        wind_class=wind_class,
        strategy_a=name_a,
        strategy_b=name_b,
        n=n,
        collisions_a=int(np.sum(hit_a)),
        collisions_b=int(np.sum(hit_b)),
        a_only=a_only,
        b_only=b_only,
        mcnemar_exact_p=p,
        collision_rate_diff=(a_only - b_only) / n if n else np.nan,
        fuel_diff_mean=fuel[0],
        fuel_diff_ci95_low=fuel[1],
        fuel_diff_ci95_high=fuel[2],
        verdict=_verdict(a_only, b_only, n, p),
    )


def compare(
    per_class: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    pairs: Sequence[tuple[str, str]] | None = None,
) -> pd.DataFrame:
    """The comparison table (COMPARISON_COLUMNS): one row per wind class and strategy pair.

    `per_class[wind_class][strategy]` holds per-sample arrays with at least `collided` and
    `fuel`. Without `pairs`, all unordered pairs in the order the strategies appear in each
    class; "funnel_check" is never compared. Differences are a - b."""
    if pairs is not None:
        for name_a, name_b in pairs:
            if name_a == name_b:
                raise ValueError(f"compare: a pair of {name_a!r} with itself")
            for name in (name_a, name_b):
                if name in SKIPPED:
                    raise ValueError(f"compare: {name!r} flies other initial states, not paired")
    rows = []
    for wind_class, strategies in per_class.items():
        names = [s for s in strategies if s not in SKIPPED]
        chosen = itertools.combinations(names, 2) if pairs is None else pairs
        for name_a, name_b in chosen:
            for name in (name_a, name_b):
                if name not in strategies:
                    raise ValueError(f"compare: no strategy {name!r} in wind class {wind_class!r}")
            rows.append(_row(wind_class, name_a, name_b, strategies[name_a], strategies[name_b]))
    table = pd.DataFrame(rows, columns=list(COMPARISON_COLUMNS))
    table["mcnemar_holm_p"] = holm(table["mcnemar_exact_p"].to_numpy(dtype=float))
    return table
