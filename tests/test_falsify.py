"""The cross-entropy falsifier of `jaxscp.montecarlo.falsify`: the closed-form worst wind of an
open-loop drift past a sphere, determinism, the wind bound and axes of every flight it scores,
and a batched tracking plan flown through the winds it finds."""

import jax
import numpy as np
import pytest

from jaxscp.montecarlo import falsify, tracking
from jaxscp.wind import WindSpec

# Open-loop drift p' = v + w along a straight nominal p(t) = P0 + V t past one sphere.
P0, V = np.array([-5.0, 0.0, 0.0]), np.array([1.5, 0.0, 0.0])
CENTER, RADIUS = np.array([4.0, 2.5, 1.0]), 1.0  # closest at the end: the worst is unimodal
N, DT, W_MAX = 10, 0.5, 0.5


def drift_spec(axes=(0, 1, 2), n_substeps=4):
    return WindSpec(w_max=W_MAX, axes=axes, n_intervals=N, n_substeps=n_substeps, dt=DT)


def drift_clearance(winds: np.ndarray) -> np.ndarray:
    """Min clearance (n,) to the sphere over the part boundaries of winds (n, N, P, 3): the
    displacement from the nominal is the integral of the wind."""
    n, _, P, _ = winds.shape
    h = DT / P
    t = np.arange(N * P + 1) * h
    d = np.concatenate([np.zeros((n, 1, 3)), np.cumsum(winds.reshape(n, N * P, 3) * h, axis=1)], 1)
    p = P0 + V * t[:, None] + d
    return np.min(np.linalg.norm(p - CENTER, axis=-1), axis=1) - RADIUS


def drift_worst(P: int) -> float:
    """The exact worst over ||w|| <= W_MAX (every axis free): |p(t) - c| >= |p_nom(t) - c| -
    W_MAX t at each time, with equality for the constant wind towards the nominal's point at the
    minimising time (while that stays >= 0, as here)."""
    t = np.arange(N * P + 1) * DT / P
    dist = np.linalg.norm(P0 + V * t[:, None] - CENTER, axis=-1)
    assert np.all(dist - W_MAX * t > 0)  # the bound is attained: no pass through the centre
    return float(np.min(dist - W_MAX * t)) - RADIUS


def test_drift_closed_form_worst_check():
    """The closed form is attained by its constant wind and no sampled wind beats it."""
    spec = drift_spec()
    t = np.arange(N + 1) * DT
    m = int(np.argmin(np.linalg.norm(P0 + V * t[:, None] - CENTER, axis=-1) - W_MAX * t))
    u = CENTER - (P0 + V * t[m])
    w = np.broadcast_to(W_MAX * u / np.linalg.norm(u), (1, N, 1, 3))
    assert drift_clearance(w)[0] == pytest.approx(drift_worst(1), abs=1e-12)
    for wind_class in ("constant", "piecewise_substep", "one_minus_cos"):
        _, sampled = falsify.random_search(
            drift_clearance, spec, jax.random.key(0), 512, 512, wind_class
        )
        margin = drift_clearance(sampled[None])[0] - drift_worst(sampled.shape[1])
        assert margin > 0, wind_class  # the best of 512 random winds
        if wind_class == "constant":  # the worst's own class comes close
            assert margin < 0.2


@pytest.mark.parametrize("axes", [pytest.param((0, 1, 2), marks=pytest.mark.slow), (1,)])
def test_cross_entropy_reaches_the_closed_form_worst(axes):
    spec = drift_spec(axes)
    r = falsify.cross_entropy_search(
        drift_clearance, spec, 3, pieces=5, population=100, iterations=25
    )
    if axes == (1,):  # only y: w_y = +W_MAX throughout (the sphere lies above, beyond W_MAX T)
        t = np.arange(N + 1) * DT
        assert W_MAX * t[-1] <= CENTER[1]
        drift = np.array([0.0, W_MAX, 0.0]) * t[:, None]
        worst = np.min(np.linalg.norm(P0 + V * t[:, None] + drift - CENTER, axis=-1)) - RADIUS
    else:
        worst = drift_worst(1)
    assert r.wind.shape == (N, 1, 3) and r.flights == 2500
    assert worst <= r.score <= worst + 1e-4
    assert r.score == drift_clearance(r.wind[None])[0]
    assert r.best[r.iteration] == r.score and np.all(r.best >= r.score)
    assert np.all(r.elite_threshold >= r.best) and r.std[0] == 1.0 and r.std[-1] < 0.1
    if axes == (0, 1, 2):  # a random start is far from the worst direction
        assert r.best[-1] < r.best[0] - 0.1
    for wind_class in ("constant", "piecewise_interval", "piecewise_substep", "telegraph"):
        rand, w = falsify.random_search(
            drift_clearance, spec, jax.random.key(7), r.flights, 500, wind_class
        )
        assert r.score <= rand
        assert drift_clearance(w[None])[0] == rand


def test_same_seed_same_result_other_seed_other_result():
    spec = drift_spec()
    kw = dict(pieces=4, population=32, iterations=5, interpolation="linear", parts=4)
    a = falsify.cross_entropy_search(drift_clearance, spec, 11, **kw)
    b = falsify.cross_entropy_search(drift_clearance, spec, 11, **kw)
    c = falsify.cross_entropy_search(drift_clearance, spec, 12, **kw)
    for f in ("wind", "best", "elite_threshold", "elite_mean", "std"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.score == b.score and a.iteration == b.iteration
    assert not np.array_equal(a.best, c.best)
    k = falsify.cross_entropy_search(drift_clearance, spec, jax.random.key(5), **kw)
    again = falsify.cross_entropy_search(drift_clearance, spec, jax.random.key(5), **kw)
    np.testing.assert_array_equal(k.wind, again.wind)
    assert not np.array_equal(k.best, a.best)


@pytest.mark.parametrize(
    "axes,interpolation,parts",
    [((0, 1), "constant", 1), ((1,), "linear", 4), ((0, 2), "linear", 4), ((2,), "constant", 4)],
)
def test_every_scored_wind_is_bounded_and_on_the_axes(axes, interpolation, parts):
    spec = drift_spec(axes)
    seen: list[np.ndarray] = []

    def score(winds):
        seen.append(winds.copy())
        return drift_clearance(winds)

    r = falsify.cross_entropy_search(
        score,
        spec,
        0,
        pieces=3,
        population=40,
        iterations=6,
        init_std=3.0,
        interpolation=interpolation,
        parts=parts,
    )
    assert len(seen) == 6 and all(w.shape == (40, N, parts, 3) for w in seen)
    winds = np.concatenate(seen)
    assert len(winds) == r.flights == 240
    norm = np.linalg.norm(winds, axis=-1)
    assert np.all(norm <= W_MAX * (1 + 1e-12))
    assert np.mean(norm > W_MAX * (1 - 1e-12)) > 0.2  # init_std 3: many on the bound
    off = [a for a in range(3) if a not in axes]
    assert np.all(winds[..., off] == 0) and np.all(np.any(winds[..., list(axes)] != 0, axis=-1))
    if interpolation == "linear":  # varies inside an interval
        assert np.any(winds[:, :, 0] != winds[:, :, -1])
    else:  # 3 pieces over the flight: each wind changes twice
        step = np.any(np.diff(winds.reshape(len(winds), N * parts, 3), axis=1) != 0, axis=-1)
        assert np.all(np.sum(step, axis=1) <= 2) and np.any(np.sum(step, axis=1) == 2)
    assert np.any(np.all(winds == r.wind, axis=(1, 2, 3)))  # the returned wind was flown


def test_profile_winds_interpolate_then_project():
    spec = drift_spec((0, 2))
    points = np.array([[[0.2, -0.1], [0.0, 0.3], [2.0, 0.0]]])  # the last one beyond W_MAX
    held = falsify.profile_winds(points, spec, 2, "constant")
    assert held.shape == (1, N, 2, 3) and np.all(held[..., 1] == 0)
    t = (np.arange(N * 2) + 0.5) / (N * 2)  # part midpoints over the flight
    piece = np.minimum((t * 3).astype(int), 2)
    expect = np.zeros((N * 2, 3))
    expect[:, [0, 2]] = points[0, piece]
    expect[t > 2 / 3] = [W_MAX, 0.0, 0.0]  # (2, 0) projected onto the bound
    np.testing.assert_allclose(held[0].reshape(-1, 3), expect, rtol=0, atol=1e-15)
    ramp = falsify.profile_winds(points, spec, 2, "linear")[0].reshape(-1, 3)
    expect = np.zeros((N * 2, 3))
    for j, a in enumerate((0, 2)):
        expect[:, a] = np.interp(t, [0.0, 0.5, 1.0], points[0, :, j])
    norm = np.linalg.norm(expect, axis=-1, keepdims=True)
    expect *= np.minimum(1.0, W_MAX / norm)
    np.testing.assert_allclose(ramp, expect, rtol=0, atol=1e-15)
    assert np.any(np.linalg.norm(ramp, axis=-1) < W_MAX - 0.1)  # inside the ball early on


@pytest.mark.parametrize(
    "kw,message",
    [
        (dict(pieces=0), "pieces"),
        (dict(population=0), "population"),
        (dict(elite_fraction=0.0), "elite_fraction"),
        (dict(smoothing=1.5), "smoothing"),
        (dict(interpolation="cubic"), "interpolation"),
        (dict(pieces=1, interpolation="linear"), "pieces"),
    ],
)
def test_bad_arguments(kw, message):
    args = dict(pieces=3, population=8, iterations=2)
    args.update(kw)
    with pytest.raises(ValueError, match=message):
        falsify.cross_entropy_search(drift_clearance, drift_spec(), 0, **args)


def test_a_score_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match=r"score: must return shape \(8,\), got \(3,\)"):
        falsify.cross_entropy_search(
            lambda w: np.zeros(3), drift_spec(), 0, pieces=2, population=8, iterations=1
        )


def test_nan_scores_never_rank_worst():
    """A NaN flight (say a diverged solve) neither wins nor blocks a later, worse flight."""
    calls = []

    def score(winds):
        calls.append(1)
        s = drift_clearance(winds)
        return np.full_like(s, np.nan) if len(calls) == 1 else s

    r = falsify.cross_entropy_search(score, drift_spec(), 0, pieces=2, population=16, iterations=3)
    assert np.isfinite(r.score) and r.iteration > 0 and np.isnan(r.best[0])


def test_tracking_plan_worst_wind(paper, nominal):
    """tracking_scp (paper scenario, y-wind w_max 1): the search's worst flight is no better
    than its random first population, flying its wind alone gives its score, and it is worse
    than the calm flight and every random constant wind of the same budget."""
    S = 10
    (plan,) = tracking.make_plans(
        paper.scenario, paper.scp, nominal, ("tracking_scp",), 2, 1.0, S
    ).values()
    score = falsify.clearance_score(paper.scenario, plan)
    spec = WindSpec(
        w_max=1.0,
        axes=(1,),
        n_intervals=paper.scenario.n_intervals,
        n_substeps=S,
        dt=paper.scenario.dt,
    )
    seen = []

    def recorded(winds):
        s = score(winds)
        seen.append((winds, s))
        return s

    r = falsify.cross_entropy_search(recorded, spec, 0, pieces=10, population=64, iterations=3)
    assert len(seen) == 3 and r.flights == 192
    first = seen[0][1]  # the random start: N(0, w_max^2) control points
    assert r.score <= np.min(first) and r.best[0] == np.min(first)
    assert r.score == min(float(np.min(s)) for _, s in seen)
    alone = score(np.broadcast_to(r.wind, (64, *r.wind.shape)))  # the search's batch shape
    assert alone.shape == (64,) and alone[0] == pytest.approx(r.score, abs=1e-9, rel=0)
    assert np.all(np.linalg.norm(r.wind, axis=-1) <= 1.0 + 1e-12)
    assert np.all(r.wind[..., [0, 2]] == 0)
    calm = score(np.zeros((64, spec.n_intervals, 1, 3)))
    assert r.score < calm[0]
    rand, _ = falsify.random_search(score, spec, jax.random.key(0), r.flights, 64, "constant")
    assert r.score < rand
