"""Brute-force Monte Carlo in bounded memory: the vmapped strategies through a stream of chunks,
each chunk folded into a running summary (`Summary`) and dropped.

A `Summary` holds counts (samples, collisions, escapes, saturated flights), sums and moments
(fuel, terminal error), extremes, and fixed-bin histograms of the min path clearance (linear
bins), the fuel and the terminal error (logarithmic bins); `update` folds in a chunk, `merge`
adds two summaries (any split of the samples gives the same counts), `finalise` gives the
fields of `stats.summary_row`. No per-sample array outlives its chunk, so memory does not grow
with the sample count.

Quantiles come from the histograms: the reported value is the middle of the bin that holds the
order statistic np.quantile starts from, so it lies within one bin width (`Bins.error`:
absolute for linear bins, relative for logarithmic ones) of an order statistic next to the
quantile. A quantile that falls in an end bin (values outside the bins' range) is NaN.

Collision verdicts are exact as in `rollout.evaluate` ("verdicts"): each chunk flies with the
certified dip bound, and the flights whose verdict that bound leaves open are re-examined at
once (`rollout.exact_path_clearance`); the clearance histogram holds the sampled clearance
(those flights exact), an upper bound a few mm at most above the continuous one. The strategy's
min clearance is exact (the flights whose lower bound lies below the running minimum are
re-examined). Sample i is drawn from fold_in(class key, i), so the counts do not depend on the
chunk size.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.montecarlo import rollout, stats

log = logging.getLogger("jaxscp")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Bins:
    """Fixed histogram bins: `count` equal bins over [low, high] (of log10 of the value when
    `log`), plus one end bin below and one above."""

    low: float  # m, or log10 of the value's unit
    high: float
    count: int
    log: bool = False

    @property
    def width(self) -> float:
        return (self.high - self.low) / self.count

    @property
    def error(self) -> float:
        """Largest distance of a bin's middle from a value in it: absolute (linear bins, the
        value's unit) or relative (logarithmic bins)."""
        return self.width / 2 if not self.log else 10 ** (self.width / 2) - 1

    def index(self, x: jax.Array) -> jax.Array:
        """Bin of each value: 0 below low, count + 1 above high, 1..count inside."""
        t = jnp.log10(jnp.maximum(x, 1e-300)) if self.log else x
        i = jnp.floor((t - self.low) / self.width).astype(jnp.int64) + 1
        return jnp.clip(i, 0, self.count + 1)

    def middle(self, i: int) -> float:
        """The middle of inner bin i (1..count), in the value's unit."""
        t = self.low + (i - 0.5) * self.width
        return 10**t if self.log else t


@dataclasses.dataclass(frozen=True, kw_only=True)
class Binning:
    """The histograms a summary keeps (hashable: a jit static argument)."""

    clearance: Bins = Bins(low=-20.0, high=20.0, count=200_000)  # m: 0.2 mm bins
    fuel: Bins = Bins(low=-2.0, high=6.0, count=400_000, log=True)  # N: 0.0046 % bins
    terminal_error: Bins = Bins(low=-9.0, high=3.0, count=240_000, log=True)  # m: 0.012 %


BINNING = Binning()


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "n",
        "collisions",
        "escapes",
        "saturated",
        "fuel_sum",
        "fuel_sq_sum",
        "terminal_error_sum",
        "fuel_max",
        "terminal_error_max",
        "clearance_min",
        "ratio_max",
        "clearance_hist",
        "fuel_hist",
        "terminal_error_hist",
    ],
    meta_fields=["binning"],
)
@dataclasses.dataclass(frozen=True)
class Summary:
    """Running summary of one strategy's flights through one wind class."""

    n: jax.Array  # int64 (), flights
    collisions: jax.Array  # int64 (), exact verdicts
    escapes: jax.Array  # int64 (), ratio_max_after_start > 1 + stats.ESCAPE_TOL
    saturated: jax.Array  # int64 ()
    fuel_sum: jax.Array  # N
    fuel_sq_sum: jax.Array  # N^2
    terminal_error_sum: jax.Array
    fuel_max: jax.Array  # N
    terminal_error_max: jax.Array
    clearance_min: jax.Array  # m, min over the flights' histogrammed clearance
    ratio_max: jax.Array  # max containment ratio after the start
    clearance_hist: jax.Array  # int64 (count + 2,)
    fuel_hist: jax.Array  # int64 (count + 2,)
    terminal_error_hist: jax.Array  # int64 (count + 2,)
    binning: Binning = BINNING


def empty(binning: Binning = BINNING) -> Summary:
    """The summary of no flights."""
    zero, inf = jnp.zeros((), jnp.int64), jnp.asarray(np.inf)
    return Summary(
        n=zero,
        collisions=zero,
        escapes=zero,
        saturated=zero,
        fuel_sum=jnp.zeros(()),
        fuel_sq_sum=jnp.zeros(()),
        terminal_error_sum=jnp.zeros(()),
        fuel_max=-inf,
        terminal_error_max=-inf,
        clearance_min=inf,
        ratio_max=-inf,
        clearance_hist=jnp.zeros(binning.clearance.count + 2, jnp.int64),
        fuel_hist=jnp.zeros(binning.fuel.count + 2, jnp.int64),
        terminal_error_hist=jnp.zeros(binning.terminal_error.count + 2, jnp.int64),
        binning=binning,
    )


@jax.jit
def merge(a: Summary, b: Summary) -> Summary:
    """The summary of the flights of both."""
    if a.binning != b.binning:
        raise ValueError("merge: the summaries have different bins")
    add = ("n", "collisions", "escapes", "saturated", "fuel_sum", "fuel_sq_sum")
    add += ("terminal_error_sum", "clearance_hist", "fuel_hist", "terminal_error_hist")
    out = {k: getattr(a, k) + getattr(b, k) for k in add}
    out |= {k: jnp.maximum(getattr(a, k), getattr(b, k)) for k in ("fuel_max", "ratio_max")}
    out["terminal_error_max"] = jnp.maximum(a.terminal_error_max, b.terminal_error_max)
    out["clearance_min"] = jnp.minimum(a.clearance_min, b.clearance_min)
    return Summary(**out, binning=a.binning)


def _hist(bins: Bins, x: jax.Array, valid: jax.Array) -> jax.Array:
    return jnp.zeros(bins.count + 2, jnp.int64).at[bins.index(x)].add(valid.astype(jnp.int64))


@jax.jit
def update(summary: Summary, m: Mapping[str, jax.Array], valid: jax.Array) -> Summary:
    """`summary` with the flights of a chunk folded in: per-sample metrics `m` (c,) (the
    `rollout.SampleMetrics` fields), `valid` (c,) false for padding."""
    b = summary.binning
    count = valid.astype(jnp.int64)
    big, inf = jnp.asarray(np.inf), jnp.asarray(np.inf)

    def total(x):
        return jnp.sum(jnp.where(valid, x, 0))

    chunk = Summary(
        n=jnp.sum(count),
        collisions=jnp.sum(count * m["collided"]),
        escapes=jnp.sum(count * (m["ratio_max_after_start"] > 1.0 + stats.ESCAPE_TOL)),
        saturated=jnp.sum(count * m["saturated"]),
        fuel_sum=total(m["fuel"]),
        fuel_sq_sum=total(m["fuel"] ** 2),
        terminal_error_sum=total(m["terminal_error"]),
        fuel_max=jnp.max(jnp.where(valid, m["fuel"], -big)),
        terminal_error_max=jnp.max(jnp.where(valid, m["terminal_error"], -big)),
        clearance_min=jnp.min(jnp.where(valid, m["min_clearance_path"], inf)),
        ratio_max=jnp.max(jnp.where(valid, m["ratio_max_after_start"], -big)),
        clearance_hist=_hist(b.clearance, m["min_clearance_path"], valid),
        fuel_hist=_hist(b.fuel, m["fuel"], valid),
        terminal_error_hist=_hist(b.terminal_error, m["terminal_error"], valid),
        binning=b,
    )
    return merge(summary, chunk)


def quantile(hist: np.ndarray, bins: Bins, q: float) -> float:
    """The q-quantile from a histogram: the middle of the bin holding order statistic
    floor(q (n - 1)) (0-based, np.quantile's lower neighbour); NaN in an end bin."""
    hist = np.asarray(hist)
    rank = math.floor(q * (int(hist.sum()) - 1))
    i = int(np.searchsorted(np.cumsum(hist), rank + 1))
    if i == 0 or i == bins.count + 1:
        log.warning(
            "stream: the %g-quantile lies outside the bins [%g, %g]", q, bins.low, bins.high
        )
        return math.nan
    return bins.middle(i)


def finalise(
    summary: Summary,
    strategy: str,
    wind_class: str,
    channel: str,
    w_max: float,
    funnel: bool,
    clearance_min: float | None = None,
) -> dict[str, object]:
    """The row `stats.summary_row` gives for the same flights (quantiles from the histograms,
    within their bins' error), plus fuel_std. `clearance_min`: the exact minimum if known."""
    s = jax.tree.map(np.asarray, summary)
    b = summary.binning
    n, hits = int(s.n), int(s.collisions)
    if n == 0:
        raise ValueError("finalise: no flights")
    low, high = stats.clopper_pearson(hits, n)
    mean = float(s.fuel_sum) / n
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
        collision_cp95_one_sided_high=stats.clopper_pearson_upper(hits, n),
        fuel_mean=mean,
        fuel_p50=quantile(s.fuel_hist, b.fuel, 0.5),
        fuel_p95=quantile(s.fuel_hist, b.fuel, 0.95),
        fuel_max=float(s.fuel_max),
        terminal_error_mean=float(s.terminal_error_sum) / n,
        terminal_error_p95=quantile(s.terminal_error_hist, b.terminal_error, 0.95),
        terminal_error_max=float(s.terminal_error_max),
        min_clearance_p01=quantile(s.clearance_hist, b.clearance, 0.01),
        min_clearance_p05=quantile(s.clearance_hist, b.clearance, 0.05),
        min_clearance_min=float(s.clearance_min) if clearance_min is None else clearance_min,
        saturation_rate=int(s.saturated) / n,
        certificate_covers=None,
        escapes=np.nan,
        escape_cp95_two_sided_high=np.nan,
        escape_cp95_one_sided_high=np.nan,
        ratio_max=np.nan,
        adversarial_min_clearance=np.nan,
        adversarial_ratio_max=np.nan,
    )
    if funnel:
        escapes = int(s.escapes)
        row.update(
            escapes=escapes,
            escape_cp95_two_sided_high=stats.clopper_pearson(escapes, n)[1],
            escape_cp95_one_sided_high=stats.clopper_pearson_upper(escapes, n),
            ratio_max=float(s.ratio_max),
        )
    row["fuel_std"] = math.sqrt(max(float(s.fuel_sq_sum) / n - mean**2, 0.0) * n / max(n - 1, 1))
    return row


@dataclasses.dataclass
class Streamed:
    """What `stream` returns per strategy: the summary, the exact min path clearance and how
    many flights were re-examined exactly."""

    summary: Summary
    clearance_min: float  # m, exact
    reexamined: int


def exact_verdicts(
    plant: rollout.Plant,
    ref: rollout.Reference,
    policy: rollout.Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool,
    valid: np.ndarray,
    below: float = -math.inf,
) -> tuple[dict[str, np.ndarray], float, int]:
    """Metrics (c,) of a chunk's flights with exact collision verdicts, plus
    `min_clearance_lower`, a certified lower bound of each flight's path clearance (exact where
    re-examined); the exact min path clearance of its valid flights whose certified lower bound
    lies below `below` (inf when none); and how many flights were re-examined."""
    metrics, lower = rollout.fly_batch_bounded(plant, ref, policy, wind, eta0, with_ratio)
    m, lower = metrics.to_numpy(), np.array(lower)
    clear = m["min_clearance_path"] = m["min_clearance_path"].copy()
    open_verdict = valid & (lower < 0) & (clear >= 0)
    candidate = valid & (lower < min(below, float(np.min(clear[valid]))))
    rows = np.nonzero(open_verdict | candidate)[0]
    exact_min = math.inf
    if len(rows):
        w, e = (np.asarray(a) for a in (wind, eta0))
        exact = rollout.exact_path_clearance(plant, ref, policy, w[rows], e[rows], with_ratio)
        exact = np.minimum(clear[rows], exact.astype(clear.dtype))
        exact_min = float(np.min(exact[candidate[rows]], initial=math.inf))
        verdict = open_verdict[rows]
        clear[rows[verdict]] = exact[verdict]
        m["collided"] = m["collided"].copy()
        m["collided"][rows[verdict]] = exact[verdict] < 0
        lower[rows] = exact
    m["min_clearance_lower"] = lower
    return m, exact_min, len(rows)


def stream(
    plant: rollout.Plant,
    flights: Mapping[str, tuple[rollout.Reference, rollout.Policy, bool]],
    batch: Callable[[np.ndarray], tuple[jax.Array, jax.Array]],
    n: int,
    chunk_size: int,
    binning: Binning = BINNING,
    progress: bool = False,
    label: str = "",
) -> dict[str, Streamed]:
    """Fly every strategy (name -> (reference, policy, with_ratio)) through the same n samples,
    `chunk_size` at a time (`batch(indices)` -> (wind (c, N, P, 3), eta0 (c, 6)), as for
    `rollout.evaluate`), keeping only the running summaries."""
    from tqdm import tqdm

    out = {name: Streamed(empty(binning), math.inf, 0) for name in flights}
    with tqdm(total=n, disable=not progress, desc=label, unit="sample", leave=False) as bar:
        for idx in rollout.chunks(n, chunk_size):
            wind, eta0 = batch(idx)
            valid = np.asarray(idx) < n
            for name, (ref, policy, with_ratio) in flights.items():
                s = out[name]
                below = min(s.clearance_min, float(s.summary.clearance_min))
                m, exact_min, count = exact_verdicts(
                    plant, ref, policy, wind, eta0, with_ratio, valid, below
                )
                s.summary = update(s.summary, m, jnp.asarray(valid))
                s.clearance_min = min(s.clearance_min, exact_min)
                s.reexamined += count
            bar.update(int(np.sum(valid)))
    for s in out.values():
        s.clearance_min = min(s.clearance_min, float(s.summary.clearance_min))
    return out
