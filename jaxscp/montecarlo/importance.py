"""Importance sampling of rare failures over a wind class's standard variates.

Every wind class is a transform of a vector u uniform on the unit cube [0, 1)^D
(`wind.wind_from_uniforms`: a normal variate is ndtri(u_i)), mixtures and on-the-bound
amplitudes included, so the density of a sample is 1 on the cube whatever the class. A failure
is a score below 0 (`collision`: the min path clearance; `escape`: 1 + ESCAPE_TOL minus the
funnel's containment ratio max_k c_k eta_k' Q_k^-1 eta_k after the start, the certificate's
margin). `Failure` scores the vmappable linear-feedback strategies, `TrackingFailure` the
batched tracking closed loop.

The proposal q has independent coordinates, each with a piecewise-constant density on fixed
bins of [0, 1) (`EDGES`: geometric towards both ends, with 0.5 an edge), probabilities pi_db:
it can put the mass of a sign, an on-the-bound indicator or a large amplitude where the
failures are, which a Gaussian shift of the variates' normal scores does poorly (the failure
set of a bounded wind is a corner of the cube). Every bin keeps at least `floor` times its
nominal probability. A cross-entropy search picks pi: each stage draws `population` samples,
takes the elite at or below the `elite_fraction` quantile of the score (clipped at 0), and sets
pi to the elite's bin frequencies weighted by the likelihood ratio (the cross-entropy optimum
in this family), smoothed, floored, and with a share `spread` spread evenly over the bins (so
that the next tail bin is ever sampled). It stops once the level reaches 0, after `stages`, or
when the level has stopped falling for `patience` stages (a worst case the strategy holds, or
an atom of the class); the lowest score it met is its worst case found. The estimate then uses
`samples` fresh samples (another key) from the defensive mixture a + (1 - a) q (a =
`defensive`, the nominal density 1): w(u) = 1 / (a + (1 - a) q(u)) <= 1 / a, and p_hat =
mean(1_F(u_i) w(u_i)), with exact collision verdicts for `Failure`.

Interval: the final samples are independent of the search, so the terms Y_i = 1_F(u_i) w(u_i)
are i.i.d. with mean P(F) exactly (the mixture is > 0 on the whole cube) and bounded (w <=
floor^-D, and <= 1 / a with a defensive share), so every moment is finite and the central
limit theorem gives the asymptotic 95 % interval p_hat +- 1.96 s / sqrt(n), s the sample
standard deviation of the Y_i. It is asymptotic: its coverage needs enough failures among the
final samples; the effective sample size of the failures (sum Y)^2 / sum Y^2 is reported with
it, and a row with few effective failures should be read as an order of magnitude.

Upper bounds, for rows with few or no failures:
- `mixture_bound`, exact: with k failures among the n final samples, P_mix(F) <= CP(k, n) (the
  one-sided 95 % Clopper-Pearson bound of the i.i.d. mixture draws), and P(F) = E_mix[1_F w]
  <= P_mix(F) / a since w <= 1 / a everywhere; it holds whatever the search did, and with k =
  0 it is (1 - 0.05^(1/n)) / a, never below brute force's bound from n samples (the failures
  could lie where q is thin, so only the largest ratio 1 / a can multiply P_mix(F)).
- `level_bound`, asymptotic: the CLT upper end for P(score <= L), L >= 0 the search's last
  level, an event that contains F (the final score is a certified lower bound of the
  clearance); meaningful only when that event's effective sample size
  `level_effective_samples` is large (a proposal fitted to the search's worst winds can weight
  the event's samples so unevenly that the bound means nothing).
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

from jaxscp.config import Scenario
from jaxscp.montecarlo import rollout, stats, stream
from jaxscp.montecarlo.tracking import TrackingPlan, sample_metrics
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
    defensive: float = 0.0  # share of the nominal density in the final samples' mixture
    mixture_bound: float = math.inf  # exact one-sided 95 % bound (`mixture_bound`)
    stalled: bool = False  # the search stopped because its level stopped falling
    worst_score: float = math.nan  # lowest score(u, False) among the search's samples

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


@dataclasses.dataclass(frozen=True)
class TrackingFailure:
    """A batched tracking strategy's collision score on the winds of variates on the unit cube:
    the min path clearance at the sub-step ends (`montecarlo.tracking.sample_metrics`), the
    verdict the Monte Carlo table's tracking rows use (search and final alike). Flown in
    batches of `batch` samples, the last padded, so one closed loop is compiled."""

    scenario: Scenario
    plan: TrackingPlan
    wind_class: str
    spec: WindSpec
    batch: int = 1000
    event: str = "collision"

    def __post_init__(self) -> None:
        if self.event != "collision":
            raise ValueError(
                f"a tracking strategy has only the collision event, not {self.event!r}"
            )

    @property
    def dimension(self) -> int:
        return n_variates(self.wind_class, self.spec)

    def _fly(self, u: np.ndarray) -> np.ndarray:
        n = len(u)
        padded = np.concatenate([u, np.broadcast_to(u[-1:], (self.batch - n, u.shape[1]))])
        wind = wind_from_uniforms(jnp.asarray(padded), self.wind_class, self.spec)
        m = sample_metrics(self.scenario, self.plan.fly(wind))
        return np.asarray(m["min_clearance_path"], float)[:n]

    def score(self, u: np.ndarray, exact: bool = False) -> np.ndarray:
        """Scores (n,) of variates u (n, dimension): the sampled min path clearance, below 0
        on collision (`exact` is accepted for `estimate` and changes nothing)."""
        u = np.asarray(u)
        step = self.batch
        return np.concatenate([self._fly(u[s : s + step]) for s in range(0, len(u), step)])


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


def log_density(proposal: Proposal, u: jax.Array) -> jax.Array:
    """log q(u) (n,) of points u (n, D) of the cube under the proposal (q = 1 nominal)."""
    edges = jnp.asarray(proposal.edges)
    B = len(proposal.edges) - 1
    bins = jnp.clip(jnp.searchsorted(edges, u, side="right") - 1, 0, B - 1)
    logp = jnp.log(proposal.probs)  # (D, B)
    logq = jnp.take_along_axis(logp[None], bins[..., None], axis=2)[..., 0]
    return jnp.sum(logq - jnp.log(jnp.diff(edges))[bins], axis=1)


@partial(jax.jit, static_argnames=("n",))
def draw(
    proposal: Proposal, key: jax.Array, n: int, defensive: float | jax.Array = 0.0
) -> tuple[jax.Array, jax.Array]:
    """n samples u (n, D) of the defensive mixture a + (1 - a) q (a = `defensive`, the nominal
    density 1 on the cube, q the proposal) and their log likelihood ratio log w (n,): w = 1 /
    (a + (1 - a) q(u)) <= 1 / a. With a = 0, samples of q alone and w = 1 / q(u)."""
    D = proposal.probs.shape[0]
    edges = jnp.asarray(proposal.edges)
    low, width = edges[:-1], jnp.diff(edges)
    kb, ku = jax.random.split(key)
    logp = jnp.log(proposal.probs)
    bins = jax.random.categorical(kb, logp, shape=(n, D))
    u = low[bins] + jax.random.uniform(ku, (n, D)) * width[bins]
    u = jnp.minimum(u, 1.0 - 2.0**-53)  # below 1 after rounding
    logq = jnp.take_along_axis(logp[None], bins[..., None], axis=2)[..., 0] - jnp.log(width[bins])
    logq = jnp.sum(logq, axis=1)
    a = jnp.asarray(defensive, u.dtype)
    kc, kn = jax.random.split(jax.random.fold_in(key, 2))
    nominal = jax.random.uniform(kc, (n,)) < a
    u = jnp.where(nominal[:, None], jax.random.uniform(kn, (n, D), u.dtype), u)
    logq = jnp.where(nominal, log_density(proposal, u), logq)
    log_mix = jnp.where(a > 0, jnp.logaddexp(jnp.log(a), jnp.log1p(-a) + logq), logq)
    return u, -log_mix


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


@dataclasses.dataclass(frozen=True)
class Search:
    """A cross-entropy search's outcome."""

    proposal: Proposal
    levels: tuple[float, ...]  # the score level of each stage
    samples: int  # samples spent
    stalled: bool  # stopped because the level stopped falling (not at 0, not out of stages)
    worst_score: float  # lowest score among the search's samples
    worst_u: np.ndarray  # (D,), the variates of that sample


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
    patience: int = 0,
    progress: float = 0.01,
) -> Search:
    """The proposal for P(score < 0) and the search's record. Stage t draws from fold_in(key,
    t). It stops at level 0, after `stages`, or (patience > 0) once `patience` stages in a row
    have not brought the level below (1 - progress) times the lowest level before them: the
    score has stopped improving towards failure (a worst case the strategy holds, or an atom
    of the class, e.g. winds on the bound)."""
    if not 0 < elite_fraction < 1:
        raise ValueError(f"elite_fraction must lie in (0, 1), got {elite_fraction}")
    proposal = Proposal.nominal(dimension)
    levels: list[float] = []
    best, idle, stalled = math.inf, 0, False
    worst_score, worst_u = math.inf, np.full(dimension, np.nan)
    for t in range(stages):
        u, logw = draw(proposal, jax.random.fold_in(key, t), population)
        u, logw = np.asarray(u), np.asarray(logw)
        s = score(u)
        if float(np.min(s)) < worst_score:
            worst_score, worst_u = float(np.min(s)), u[int(np.argmin(s))]
        level = max(float(np.quantile(s, elite_fraction)), 0.0)
        levels.append(level)
        elite = s <= level
        w = np.exp(logw[elite] - logw[elite].max())
        proposal = refit(proposal, u[elite], w, smoothing, floor, spread)
        log.debug("cross-entropy stage %d: level %.4g, %d elite", t, level, int(elite.sum()))
        if level <= 0.0:
            break
        idle = idle + 1 if level > (1 - progress) * best else 0
        best = min(best, level)
        if patience and idle >= patience:
            stalled = True
            break
    return Search(proposal, tuple(levels), population * len(levels), stalled, worst_score, worst_u)


def mixture_bound(failures: int, samples: int, defensive: float, confidence: float = 0.95) -> float:
    """A one-sided upper confidence bound on P(F) from `failures` among `samples` i.i.d. draws
    of a defensive mixture a + (1 - a) q (a = `defensive` > 0): the likelihood ratio is at most
    1 / a everywhere, so P(F) = E_mix[1_F w] <= P_mix(F) / a, and the one-sided
    Clopper-Pearson bound on P_mix(F) holds exactly (no asymptotics), whatever q is and
    whether or not the search found F. inf for a = 0."""
    if not 0 <= defensive <= 1:
        raise ValueError(f"defensive must lie in [0, 1], got {defensive}")
    if defensive == 0:
        return math.inf
    return min(1.0, stats.clopper_pearson_upper(failures, samples, confidence) / defensive)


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
    defensive: float = 0.0,
    patience: int = 0,
) -> Estimate:
    """P(score(u) < 0), u uniform on [0, 1)^dimension, by cross-entropy importance sampling:
    the search on keys folded from fold_in(key, 0) with score(u, False), the estimate on
    `samples` draws from fold_in(key, 1) with score(u, True) (`Failure.score`) of the
    defensive mixture with share `defensive` of the nominal density. When the search stops
    above level 0, `level_bound` is the CLT upper end for P(score <= level), which contains
    the failure set when score(u, True) lies below the true score; `mixture_bound` is the
    exact one-sided bound of `mixture_bound` (inf without a defensive share)."""
    search = cross_entropy(
        lambda u: score(u, False),
        dimension,
        jax.random.fold_in(key, 0),
        population,
        elite_fraction,
        stages,
        smoothing,
        floor,
        spread,
        patience,
    )
    level = search.levels[-1]
    if level > 0:
        log.info(
            "importance: the cross-entropy search stopped at level %.4g > 0 after %d stages%s",
            level,
            len(search.levels),
            " (stalled)" if search.stalled else "",
        )
    final = jax.random.fold_in(key, 1)
    y, below = np.empty(samples), np.empty(samples)
    hits = 0
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        u, logw = draw(search.proposal, jax.random.fold_in(final, start), n, defensive)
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
        search_samples=search.samples,
        stages=len(search.levels),
        levels=search.levels,
        level_bound=clt_interval(below)[3] if level > 0 else high,
        level_effective_samples=_effective(below) if level > 0 else ess,
        defensive=defensive,
        mixture_bound=mixture_bound(hits, samples, defensive),
        stalled=search.stalled,
        worst_score=search.worst_score,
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
