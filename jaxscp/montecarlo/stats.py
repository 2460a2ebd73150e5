"""Aggregates of per-sample metrics: Clopper-Pearson intervals, quantiles, the summary table.

Interval columns say what they are: `*_cp95_two_sided_low/high` is the two-sided 95 %
Clopper-Pearson interval, `*_cp95_one_sided_high` the one-sided 95 % upper bound (what a row
with no failures cites)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
import scipy.special

SUMMARY_COLUMNS = (
    "strategy",
    "wind_class",
    "channel",
    "w_max",
    "n",
    "collisions",
    "collision_rate",
    "collision_cp95_two_sided_low",
    "collision_cp95_two_sided_high",
    "collision_cp95_one_sided_high",
    "fuel_mean",
    "fuel_p50",
    "fuel_p95",
    "fuel_max",
    "terminal_error_mean",
    "terminal_error_p95",
    "terminal_error_max",
    "min_clearance_p01",
    "min_clearance_p05",
    "min_clearance_min",
    "saturation_rate",
    "certificate_covers",
    "escapes",
    "escape_cp95_two_sided_high",
    "escape_cp95_one_sided_high",
    "ratio_max",
    "adversarial_min_clearance",
    "adversarial_ratio_max",
)


ESCAPE_TOL = 1e-9  # a flight escapes when its containment ratio exceeds 1 + ESCAPE_TOL


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Clopper-Pearson interval for k successes in n trials."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    a = (1.0 - confidence) / 2.0
    low = 0.0 if k == 0 else float(scipy.special.betaincinv(k, n - k + 1, a))
    high = 1.0 if k == n else float(scipy.special.betaincinv(k + 1, n - k, 1.0 - a))
    return low, high


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound for k successes in n trials: P(rate <= bound) >=
    confidence (for k = 0, 1 - (1 - confidence)^(1/n), about 3.0/n at 95 %)."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    return 1.0 if k == n else float(scipy.special.betaincinv(k + 1, n - k, confidence))


def summary_row(
    strategy: str,
    wind_class: str,
    channel: str,
    w_max: float,
    m: Mapping[str, np.ndarray],
    funnel: bool,
) -> dict[str, object]:
    """One row of the summary table from the per-sample metrics `m` of one strategy and class.
    Funnel columns are filled when `funnel`; adversarial columns are left for the caller."""
    n = len(m["fuel"])
    hits = int(np.sum(m["collided"]))
    low, high = clopper_pearson(hits, n)
    clear = m["min_clearance_path"]
    row: dict[str, object] = dict(
        strategy=strategy,
        wind_class=wind_class,
        channel=channel,
        w_max=w_max,
        n=n,
        collisions=hits,
        collision_rate=hits / n,
        collision_cp95_two_sided_low=low,
        collision_cp95_two_sided_high=high,
        collision_cp95_one_sided_high=clopper_pearson_upper(hits, n),
        fuel_mean=float(np.mean(m["fuel"])),
        fuel_p50=float(np.quantile(m["fuel"], 0.5)),
        fuel_p95=float(np.quantile(m["fuel"], 0.95)),
        fuel_max=float(np.max(m["fuel"])),
        terminal_error_mean=float(np.mean(m["terminal_error"])),
        terminal_error_p95=float(np.quantile(m["terminal_error"], 0.95)),
        terminal_error_max=float(np.max(m["terminal_error"])),
        min_clearance_p01=float(np.quantile(clear, 0.01)),
        min_clearance_p05=float(np.quantile(clear, 0.05)),
        min_clearance_min=float(np.min(clear)),
        saturation_rate=float(np.mean(m["saturated"])),
        certificate_covers=None,
        escapes=np.nan,
        escape_cp95_two_sided_high=np.nan,
        escape_cp95_one_sided_high=np.nan,
        ratio_max=np.nan,
        adversarial_min_clearance=np.nan,
        adversarial_ratio_max=np.nan,
    )
    if funnel:
        ratio = m["ratio_max_after_start"]  # node 0 is the start, inside E_0 by construction
        escapes = int(np.sum(ratio > 1.0 + ESCAPE_TOL))
        row.update(
            escapes=escapes,
            escape_cp95_two_sided_high=clopper_pearson(escapes, n)[1],
            escape_cp95_one_sided_high=clopper_pearson_upper(escapes, n),
            ratio_max=float(np.max(ratio)),
        )
    return row


def summary_table(rows: list[dict[str, object]]) -> pd.DataFrame:
    """The summary table with the columns in their fixed order."""
    frame = pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))
    types = {"n": int, "collisions": int, "escapes": "Int64", "certificate_covers": "boolean"}
    return frame.astype(types)
