"""Derivative-free falsification: a cross-entropy search over bounded wind profiles.

For strategies with no gradient through their flight (the batched tracking SCP, the receding
horizon SCP) the worst wind is searched with a black-box batched score, `score(winds)`, winds
(n, N, P, 3) -> (n,), lower is worse (the flight's min path clearance, m). A profile is a few
control points per wind axis over the flight (`pieces`), held piecewise constant or linearly
interpolated at the midpoints of the P parts of each interval, then projected pointwise onto the
ball ||w|| <= w_max of the study's wind axes as `adversarial._project_wind` does. The search
keeps a Gaussian over the control points, draws a population per iteration (one `score` call:
the batched solver flies it at once), refits mean and std on the elite (the lowest scores, with
smoothing), and keeps the worst flight it has seen. `random_search` is its baseline: the same
number of flights drawn from a named wind class.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.config import Scenario
from jaxscp.montecarlo.tracking import TrackingPlan, sample_metrics
from jaxscp.wind import WindSpec, sample_wind

Score = Callable[[np.ndarray], np.ndarray]  # winds (n, N, P, 3) -> (n,), lower is worse
Interpolation = Literal["constant", "linear"]
# The Gaussian's mean is fitted to the raw (unprojected) elite and kept inside this many w_max:
# a mean beyond the bound puts the samples on it, so selection then acts on their direction
# alone (a mean held on the bound spends the elite on samples that happen to point outwards).
MEAN_RADIUS = 2.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class FalsificationResult:
    """The worst flight a search found and how the search got there."""

    score: float  # the lowest score seen (e.g. min path clearance, m)
    wind: np.ndarray  # (N, P, 3), the wind of that flight
    flights: int  # scores evaluated: population x iterations
    iteration: int  # the iteration whose population held it (0: the first, random one)
    best: np.ndarray  # (iterations,), lowest score of each population
    elite_threshold: np.ndarray  # (iterations,), highest score inside each population's elite
    elite_mean: np.ndarray  # (iterations,), mean score of each elite
    std: np.ndarray  # (iterations,), mean sampling std of each population (fraction of w_max)


def _rng(seed: int | jax.Array) -> np.random.Generator:
    """A numpy Generator from an int seed or a JAX PRNG key (typed or raw)."""
    if isinstance(seed, jax.Array):
        data = (
            jax.random.key_data(seed) if jnp.issubdtype(seed.dtype, jax.dtypes.prng_key) else seed
        )
        return np.random.default_rng([int(v) for v in np.asarray(data).ravel()])
    return np.random.default_rng(int(seed))


def _ball(v: np.ndarray, radius: float) -> np.ndarray:
    """Vectors (..., d) scaled onto the ball of `radius` where outside it."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, radius / np.maximum(norm, 1e-300))


def _weights(spec: WindSpec, pieces: int, parts: int, interpolation: Interpolation) -> np.ndarray:
    """(N P, pieces): each part's wind as a combination of the control points, at its midpoint."""
    N = spec.n_intervals
    t = (np.arange(N * parts) + 0.5) / (N * parts)  # part midpoints, fraction of the flight
    if interpolation == "constant":
        piece = np.minimum(np.floor(t * pieces).astype(int), pieces - 1)
        return np.eye(pieces)[piece]
    knots = np.linspace(0.0, 1.0, pieces)
    return np.stack([np.interp(t, knots, np.eye(pieces)[i]) for i in range(pieces)], axis=1)


def profile_winds(
    points: np.ndarray,
    spec: WindSpec,
    parts: int,
    interpolation: Interpolation = "constant",
) -> np.ndarray:
    """Winds (n, N, parts, 3) of control points (n, pieces, len(spec.axes)): interpolated at the
    part midpoints (pieces equal spans of the flight, or points from its start to its end),
    placed on the wind axes (zero off them) and projected pointwise onto ||w|| <= w_max."""
    points = np.asarray(points, dtype=float)
    n, pieces, _ = points.shape
    if interpolation not in ("constant", "linear"):
        raise ValueError(f"interpolation: must be 'constant' or 'linear', got {interpolation!r}")
    if interpolation == "linear" and pieces < 2:
        raise ValueError("pieces: linear interpolation needs >= 2 control points")
    on_axes = np.einsum("tp,npa->nta", _weights(spec, pieces, parts, interpolation), points)
    w = np.zeros((n, spec.n_intervals * parts, 3))
    w[..., list(spec.axes)] = on_axes
    return _ball(w, spec.w_max).reshape(n, spec.n_intervals, parts, 3)


def _scores(score: Score, winds: np.ndarray) -> np.ndarray:
    s = np.asarray(score(winds), dtype=float)
    if s.shape != (winds.shape[0],):
        raise ValueError(f"score: must return shape ({winds.shape[0]},), got {s.shape}")
    return s


def cross_entropy_search(
    score: Score,
    spec: WindSpec,
    seed: int | jax.Array,
    *,
    pieces: int,
    population: int,
    iterations: int,
    elite_fraction: float = 0.1,
    smoothing: float = 0.7,
    init_std: float = 1.0,
    min_std: float = 0.0,
    interpolation: Interpolation = "constant",
    parts: int = 1,
) -> FalsificationResult:
    """Minimise `score` over wind profiles of `pieces` control points per wind axis, with a
    Gaussian refitted on the `elite_fraction` lowest scores of each population of `population`
    flights (mean and std moved by `smoothing` towards the elite's, std at least `min_std`;
    std starts at `init_std`, both fractions of w_max, mean at 0). `parts` is P of the winds
    scored (1: held over each interval; n_substeps: varying inside). Deterministic in `seed`
    (an int or a JAX key); `score` is called once per iteration on the whole population. A NaN
    score ranks as +inf (never worst)."""
    if pieces < 1 or population < 1 or iterations < 1 or parts < 1:
        raise ValueError("pieces, population, iterations and parts: must be >= 1")
    if not 0 < elite_fraction <= 1:
        raise ValueError(f"elite_fraction: must lie in (0, 1], got {elite_fraction}")
    if not 0 < smoothing <= 1:
        raise ValueError(f"smoothing: must lie in (0, 1], got {smoothing}")
    if not (init_std >= 0 and min_std >= 0):
        raise ValueError("init_std, min_std: must be >= 0")
    rng = _rng(seed)
    n_elite = max(1, math.ceil(elite_fraction * population))
    shape = (pieces, len(spec.axes))
    mean = np.zeros(shape)
    std = np.full(shape, max(init_std, min_std) * spec.w_max)
    best_rank, best_score, best_wind, best_iter = math.inf, math.nan, None, 0
    stats = {k: np.empty(iterations) for k in ("best", "threshold", "elite_mean", "std")}
    for i in range(iterations):
        raw = mean + std * rng.standard_normal((population, *shape))
        winds = profile_winds(raw, spec, parts, interpolation)
        s = _scores(score, winds)
        rank = np.where(np.isnan(s), np.inf, s)
        elite = np.argsort(rank, kind="stable")[:n_elite]
        j = int(elite[0])
        if best_wind is None or rank[j] < best_rank:
            best_rank, best_score, best_wind, best_iter = rank[j], float(s[j]), winds[j].copy(), i
        stats["best"][i] = s[j]
        stats["threshold"][i] = s[elite[-1]]
        stats["elite_mean"][i] = np.mean(s[elite])
        stats["std"][i] = np.mean(std) / spec.w_max if spec.w_max > 0 else 0.0
        mean = smoothing * np.mean(raw[elite], axis=0) + (1 - smoothing) * mean
        mean = _ball(mean, MEAN_RADIUS * spec.w_max)
        std = smoothing * np.std(raw[elite], axis=0) + (1 - smoothing) * std
        std = np.maximum(std, min_std * spec.w_max)
    return FalsificationResult(
        score=best_score,
        wind=best_wind,
        flights=population * iterations,
        iteration=best_iter,
        best=stats["best"],
        elite_threshold=stats["threshold"],
        elite_mean=stats["elite_mean"],
        std=stats["std"],
    )


def random_search(
    score: Score,
    spec: WindSpec,
    key: jax.Array,
    flights: int,
    batch: int,
    wind_class: str = "piecewise_interval",
) -> tuple[float, np.ndarray]:
    """The lowest score over samples 0..flights-1 of `wind_class` drawn by
    `jaxscp.wind.sample_wind` from `key` (the very winds a Monte Carlo run with that class key
    meets), scored `batch` at a time (the last batch may be smaller); (score, wind (N, P, 3))."""
    if flights < 1 or batch < 1:
        raise ValueError("flights, batch: must be >= 1")
    best_rank, best_score, best_wind = math.inf, math.nan, None
    for start in range(0, flights, batch):
        idx = jnp.arange(start, min(start + batch, flights))
        winds = np.asarray(sample_wind(key, idx, wind_class, spec))
        s = _scores(score, winds)
        rank = np.where(np.isnan(s), np.inf, s)
        j = int(np.argmin(rank))
        if best_wind is None or rank[j] < best_rank:
            best_rank, best_score, best_wind = rank[j], float(s[j]), winds[j].copy()
    return best_score, best_wind


def clearance_score(scenario: Scenario, plan: TrackingPlan) -> Score:
    """The score of a batched tracking plan: each flight's min path clearance (m)."""

    def score(winds: np.ndarray) -> np.ndarray:
        flights = plan.fly(jnp.asarray(winds, dtype=jnp.float64))
        return sample_metrics(scenario, flights)["min_clearance_path"]

    return score
