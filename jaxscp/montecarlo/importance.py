"""Importance sampling of rare failures over a wind class's standard variates.

Every wind class is a transform of a vector u uniform on the unit cube [0, 1)^D
(`wind.wind_from_uniforms`: a normal variate is ndtri(u_i)), mixtures and on-the-bound
amplitudes included, so the density of a sample is 1 on the cube whatever the class. A failure
is a score below 0 (`collision`: the min path clearance; `escape`: 1 + ESCAPE_TOL minus the
funnel's containment ratio after the start).

The proposal q has independent coordinates, each with a piecewise-constant density on fixed
bins of [0, 1) (`EDGES`: geometric towards both ends, with 0.5 an edge), probabilities pi_db:
it can put the mass of a sign, an on-the-bound indicator or a large amplitude where the
failures are, which a Gaussian shift of the variates' normal scores does poorly (the failure
set of a bounded wind is a corner of the cube). Every bin keeps at least `floor` times its
nominal probability, so the likelihood ratio w(u) = prod_d width_d,b / pi_d,b (b the bin of
u_d) is bounded by floor^-D. A cross-entropy search picks pi: each stage draws `population`
samples, takes the elite at or below the `elite_fraction` quantile of the score (clipped at
0), and sets pi to the elite's bin frequencies weighted by the likelihood ratio (the
cross-entropy optimum in this family), smoothed, floored, and with a share `spread` spread
evenly over the bins (so that the next tail bin is ever sampled); it stops once the level reaches
0 (or after `stages`). The estimate then uses `samples` fresh samples (another key) from the
final q: p_hat = mean(1_F(u_i) w(u_i)), with exact collision verdicts.

Interval: the final samples are independent of the search, so the terms Y_i = 1_F(u_i) w(u_i)
are i.i.d. with mean P(F) exactly (q > 0 on the whole cube) and bounded (w <= floor^-D), so
every moment is finite and the central limit theorem gives the asymptotic 95 % interval
p_hat +- 1.96 s / sqrt(n), s the sample standard deviation of the Y_i. It is asymptotic: its
coverage needs enough failures among the final samples; the effective sample size of the
failures (sum Y)^2 / sum Y^2 is reported with it, and a row with few effective failures
should be read as an order of magnitude. With no failure among the final samples the
estimate is 0 and no interval follows from it; `level_bound` then bounds P(F) by the upper
end of the same interval for the lowest level L the search reached: {score <= L} contains F
when L >= 0 (the final score is a certified lower bound of the clearance), so its
probability bounds P(F) from above (asymptotically, as the interval itself, and only when
that event's effective sample size `level_effective_samples` is large: a proposal fitted to
the search's worst winds can weight the event's samples so unevenly that the bound means
nothing).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from jaxscp.montecarlo import rollout, stats, stream
from jaxscp.wind import WindSpec, n_variates, wind_from_uniforms

log = logging.getLogger("jaxscp")
EVENTS = ("collision", "escape")
Z95 = float(scipy.stats.norm.ppf(0.975))


@dataclasses.dataclass(frozen=True, kw_only=True)
class Estimate:
    """An importance-sampling estimate of a failure probability."""

    probability: float  # p_hat
    std_error: float  # s / sqrt(n)
    ci95_low: float  # CLT interval, clipped at 0
    ci95_high: float
    samples: int  # final-stage samples
    failures: int  # final-stage samples in the failure set
    effective_failures: float  # (sum Y)^2 / sum Y^2 over the final samples
    search_samples: int  # samples spent by the cross-entropy stages
    stages: int
    levels: tuple[float, ...]  # the score level of each stage
    level_bound: float  # CLT upper end for P(score <= the last level), an event containing F
    level_effective_samples: float  # (sum Y)^2 / sum Y^2 of that event's terms

    @property
    def relative_error(self) -> float:
        return self.std_error / self.probability if self.probability > 0 else math.inf


def _effective(y: np.ndarray) -> float:
    """(sum y)^2 / sum y^2 (0 when every term is 0)."""
    total = float(np.sum(y**2))
    return float(np.sum(y)) ** 2 / total if total > 0 else 0.0


def clt_interval(y: np.ndarray) -> tuple[float, float, float, float]:
    """(mean, standard error, low, high) of the asymptotic 95 % CLT interval of the mean of
    i.i.d. terms y, the low end clipped at 0."""
    n = len(y)
    mean = float(np.mean(y))
    se = float(np.std(y, ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    return mean, se, max(0.0, mean - Z95 * se), mean + Z95 * se


@dataclasses.dataclass(frozen=True)
class Failure:
    """A strategy's failure score on the winds of variates on the unit cube (eta0 = 0)."""

    plant: rollout.Plant
    ref: rollout.Reference
    policy: rollout.Policy
    wind_class: str
    spec: WindSpec
    event: str = "collision"

    def __post_init__(self) -> None:
        if self.event not in EVENTS:
            raise ValueError(f"event must be one of {EVENTS}, got {self.event!r}")

    @property
    def dimension(self) -> int:
        return n_variates(self.wind_class, self.spec)

    def _fly(self, u: np.ndarray, exact: bool) -> np.ndarray:
        wind = wind_from_uniforms(jnp.asarray(u), self.wind_class, self.spec)
        eta0 = jnp.zeros((len(u), 6), wind.dtype)
        with_ratio = self.event == "escape"
        if exact:
            valid = np.ones(len(u), bool)
            m, _, _ = stream.exact_verdicts(
                self.plant, self.ref, self.policy, wind, eta0, with_ratio, valid
            )
        else:
            m = rollout.fly_batch(self.plant, self.ref, self.policy, wind, eta0, with_ratio)
            m = m.to_numpy()
        if self.event == "escape":
            return 1.0 + stats.ESCAPE_TOL - np.asarray(m["ratio_max_after_start"], float)
        if not exact:
            return np.asarray(m["min_clearance_path"], float)
        # the certified lower bound of the clearance, with the exact collision verdict's sign
        lower = np.asarray(m["min_clearance_lower"], float)
        return np.where(m["collided"], np.minimum(lower, -1e-300), np.maximum(lower, 0.0))

    def score(self, u: np.ndarray, exact: bool = False, chunk: int = 10_000) -> np.ndarray:
        """Scores (n,) of variates u (n, dimension) on the unit cube, below 0 exactly on
        failure. Collision: with `exact`, a certified lower bound of the path clearance whose
        sign is the exact verdict; otherwise the sampled clearance (for the search)."""
        u = np.asarray(u)
        parts = [self._fly(u[s : s + chunk], exact) for s in range(0, len(u), chunk)]
        return np.concatenate(parts)


# Bin edges of every coordinate's density: geometric towards both ends of [0, 1), so that a
# coordinate's proposal can magnify a tail of nominal mass down to 1e-5.
EDGES = (0.0, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999, 0.9999, 0.99999, 1.0)


@partial(jax.tree_util.register_dataclass, data_fields=["probs"], meta_fields=["edges"])
@dataclasses.dataclass(frozen=True)
class Proposal:
    """Independent coordinates on [0, 1), each piecewise constant on the bins between `edges`:
    probs[d, b] on bin b of coordinate d (density probs / bin width)."""

    probs: jax.Array  # (D, B), each row sums to 1
    edges: tuple[float, ...] = EDGES  # (B + 1,), 0 to 1

    @staticmethod
    def nominal(dimension: int, edges: tuple[float, ...] = EDGES) -> Proposal:
        """The uniform density on the cube."""
        width = np.diff(edges)
        return Proposal(probs=jnp.asarray(np.tile(width, (dimension, 1))), edges=edges)


@partial(jax.jit, static_argnames=("n",))
def draw(proposal: Proposal, key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """n samples u (n, D) of the proposal and their log likelihood ratio log w (n,) (nominal
    density 1 over the proposal's)."""
    D = proposal.probs.shape[0]
    edges = jnp.asarray(proposal.edges)
    low, width = edges[:-1], jnp.diff(edges)
    kb, ku = jax.random.split(key)
    logp = jnp.log(proposal.probs)
    bins = jax.random.categorical(kb, logp, shape=(n, D))
    u = low[bins] + jax.random.uniform(ku, (n, D)) * width[bins]
    u = jnp.minimum(u, 1.0 - 2.0**-53)  # below 1 after rounding
    logq = jnp.take_along_axis(logp[None], bins[..., None], axis=2)[..., 0] - jnp.log(width[bins])
    return u, -jnp.sum(logq, axis=1)


def refit(
    proposal: Proposal,
    u: np.ndarray,
    weight: np.ndarray,
    smoothing: float,
    floor: float,
    spread: float = 0.0,
) -> Proposal:
    """The weighted bin frequencies of samples u (m, D) (weights (m,)), smoothed towards the
    previous proposal and mixed with the nominal (weight `floor`) and with equal bin
    probabilities (weight `spread`): every bin keeps at least `floor` times its nominal
    probability (so w <= floor^-D) and `spread` / B (so a search can step into a tail bin)."""
    edges = np.asarray(proposal.edges)
    B = len(edges) - 1
    bins = np.clip(np.searchsorted(edges, np.asarray(u), side="right") - 1, 0, B - 1)
    freq = np.stack([weight @ (bins == b) for b in range(B)], axis=1) / np.sum(weight)
    p = smoothing * freq + (1 - smoothing) * np.asarray(proposal.probs)
    p = (1 - floor - spread) * p + floor * np.diff(edges) + spread / B
    return Proposal(probs=jnp.asarray(p), edges=proposal.edges)


def cross_entropy(
    score: Callable[[np.ndarray], np.ndarray],
    dimension: int,
    key: jax.Array,
    population: int,
    elite_fraction: float = 0.1,
    stages: int = 20,
    smoothing: float = 0.7,
    floor: float = 0.05,
    spread: float = 0.005,
) -> tuple[Proposal, tuple[float, ...], int]:
    """The proposal for P(score < 0), the level of each stage and the samples spent. Stage t
    draws from fold_in(key, t)."""
    if not 0 < elite_fraction < 1:
        raise ValueError(f"elite_fraction must lie in (0, 1), got {elite_fraction}")
    proposal = Proposal.nominal(dimension)
    levels: list[float] = []
    for t in range(stages):
        u, logw = draw(proposal, jax.random.fold_in(key, t), population)
        u, logw = np.asarray(u), np.asarray(logw)
        s = score(u)
        level = max(float(np.quantile(s, elite_fraction)), 0.0)
        levels.append(level)
        elite = s <= level
        w = np.exp(logw[elite] - logw[elite].max())
        proposal = refit(proposal, u[elite], w, smoothing, floor, spread)
        log.debug("cross-entropy stage %d: level %.4g, %d elite", t, level, int(elite.sum()))
        if level <= 0.0:
            break
    return proposal, tuple(levels), population * len(levels)


def estimate(
    score: Callable[[np.ndarray, bool], np.ndarray],
    dimension: int,
    key: jax.Array,
    samples: int,
    population: int,
    elite_fraction: float = 0.1,
    stages: int = 20,
    chunk: int = 10_000,
    smoothing: float = 0.7,
    floor: float = 0.05,
    spread: float = 0.005,
) -> Estimate:
    """P(score(u) < 0), u uniform on [0, 1)^dimension, by cross-entropy importance sampling:
    the search on keys folded from fold_in(key, 0) with score(u, False), the estimate on
    `samples` draws from fold_in(key, 1) with score(u, True) (`Failure.score`). When the
    search stops above level 0, `level_bound` is the CLT upper end for P(score <= level),
    which contains the failure set when score(u, True) lies below the true score."""
    proposal, levels, spent = cross_entropy(
        lambda u: score(u, False),
        dimension,
        jax.random.fold_in(key, 0),
        population,
        elite_fraction,
        stages,
        smoothing,
        floor,
        spread,
    )
    level = levels[-1]
    if level > 0:
        log.info(
            "importance: the cross-entropy search stopped at level %.4g > 0 after %d stages",
            level,
            len(levels),
        )
    final = jax.random.fold_in(key, 1)
    y, below = np.empty(samples), np.empty(samples)
    hits = 0
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        u, logw = draw(proposal, jax.random.fold_in(final, start), n)
        s = score(np.asarray(u), True)
        w = np.exp(np.asarray(logw))
        y[start : start + n] = np.where(s < 0, w, 0.0)
        below[start : start + n] = np.where(s <= level, w, 0.0)
        hits += int(np.sum(s < 0))
    mean, se, low, high = clt_interval(y)
    ess = _effective(y)
    return Estimate(
        probability=mean,
        std_error=se,
        ci95_low=low,
        ci95_high=high,
        samples=samples,
        failures=hits,
        effective_failures=ess,
        search_samples=spent,
        stages=len(levels),
        levels=levels,
        level_bound=clt_interval(below)[3] if level > 0 else high,
        level_effective_samples=_effective(below) if level > 0 else ess,
    )


def variance_reduction(est: Estimate, probability: float | None = None) -> tuple[float, float]:
    """Brute-force samples for the IS estimate's relative error, divided by the IS final
    samples and by all IS samples (search included): (1 - p) / (p r^2) / n, p the given
    probability (else the estimate), r the estimate's relative error."""
    p = est.probability if probability is None else probability
    r = est.relative_error
    if not (p > 0 and math.isfinite(r)):
        return math.nan, math.nan
    brute = (1 - p) / (p * r**2)
    return brute / est.samples, brute / (est.samples + est.search_samples)
