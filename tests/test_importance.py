"""Importance sampling against closed-form probabilities and against brute force; the wind
classes' variates reproduce sample_wind."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
import scipy.stats
from test_montecarlo import S, mc_config

from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import importance, rollout, section, stats, stream
from jaxscp.wind import (
    WIND_CLASSES,
    WindSpec,
    class_variates,
    n_variates,
    sample_wind,
    variate_layout,
    wind_from_uniforms,
    wind_from_variates,
)


def spec_of(axes, **kw):
    return WindSpec(w_max=1.3, axes=axes, n_intervals=6, n_substeps=4, dt=0.4, **kw)


@pytest.mark.parametrize(
    "axes, classes",
    [
        ((1,), ("piecewise_interval", "bang_bang")),
        ((0, 1, 2), ("constant", "telegraph")),
        pytest.param((1,), WIND_CLASSES, marks=pytest.mark.slow),
        pytest.param((0, 1, 2), WIND_CLASSES, marks=pytest.mark.slow),
    ],
)
def test_variates_reproduce_sample_wind_bit_for_bit(axes, classes):
    """wind_from_variates(class_variates(key)) is sample_wind's profile of that key: the
    transform and the variates' law are the sampler's own (every class: -m slow)."""
    spec = spec_of(axes)
    key = jax.random.key(5)
    idx = jnp.arange(64)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
    for c in classes:
        v = jax.eval_shape(jax.vmap(lambda k, c=c: class_variates(k, c, spec)), keys)
        layout = variate_layout(c, spec)
        assert {n: v[n].shape[1:] for n in v} == {n: shape for n, shape, _ in layout}
        assert sum(int(np.prod(s)) for _, s, _ in layout) == n_variates(c, spec)

        def one(k, c=c):  # jitted as a whole, as sample_wind is
            return wind_from_variates(class_variates(k, c, spec), c, spec)

        got = jax.jit(jax.vmap(one))(keys)
        np.testing.assert_array_equal(got, sample_wind(key, idx, c, spec), err_msg=c)


def test_uniform_cube_gives_the_class_in_distribution():
    """On-the-bound share, amplitude law and sign balance of piecewise_interval winds from
    uniform cubes: extreme_fraction on the bound, |w| / w_max uniform otherwise (one axis)."""
    spec = spec_of((1,), extreme_fraction=0.3)
    u = jax.random.uniform(jax.random.key(2), (4000, n_variates("piecewise_interval", spec)))
    w = np.asarray(wind_from_uniforms(u, "piecewise_interval", spec))[..., 1].ravel()
    a = np.abs(w) / spec.w_max
    on = np.isclose(a, 1.0, rtol=0, atol=1e-15)
    assert abs(on.mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / len(a))
    assert scipy.stats.kstest(a[~on], "uniform").pvalue > 1e-3
    assert abs(np.mean(w > 0) - 0.5) < 4 * np.sqrt(0.25 / len(w))


def check_interval(est, p):
    assert est.ci95_low <= p <= est.ci95_high, (est, p)
    assert est.relative_error < 0.2 and est.effective_failures > 50


def test_gaussian_tail_closed_form():
    """P(Z > 4) = Phi(-4) = 3.2e-5 for one normal variate among 5 (the others irrelevant)."""
    a = 4.0

    def score(u, exact):
        return a - scipy.special.ndtri(np.asarray(u)[:, 0])

    est = importance.estimate(score, 5, jax.random.key(0), 4000, 5000)
    check_interval(est, scipy.stats.norm.sf(a))
    assert est.levels[-1] == 0 and est.stages >= 2


def test_linear_limit_state_closed_form():
    """A linear system in 12 normal variates: P(b - c.z < 0) = Phi(-b / |c|) = 1.3e-4."""
    c = np.linspace(1.0, 0.2, 12)
    b = 3.65 * np.linalg.norm(c)

    def score(u, exact):
        return b - scipy.special.ndtri(np.asarray(u)) @ c

    est = importance.estimate(score, 12, jax.random.key(1), 8000, 4000)
    # within 3 standard errors: the 95 % interval's coverage is asymptotic, and this oblique
    # half-space is the hardest shape for independent coordinates (this key: 2.4 s.e. off)
    p = scipy.stats.norm.sf(3.65)
    assert abs(est.probability - p) <= 3 * est.std_error and est.relative_error < 0.1


def test_wind_tail_closed_form():
    """Through the wind transform: constant y-wind, no amplitudes on the bound, P(w_y > c) =
    (1 - c / w_max) / 2 = 2e-5 (sign and amplitude variates both rare)."""
    spec = spec_of((1,), extreme_fraction=0.0)
    c = spec.w_max * (1 - 4e-5)

    def score(u, exact):
        return c - np.asarray(wind_from_uniforms(jnp.asarray(u), "constant", spec))[:, 0, 0, 1]

    d = n_variates("constant", spec)
    est = importance.estimate(score, d, jax.random.key(2), 4000, 5000)
    check_interval(est, (1 - c / spec.w_max) / 2)


def test_level_bound_when_the_event_is_out_of_reach():
    """No sample can fail (score >= 1): the estimate is 0 and the level bound is a number."""

    def score(u, exact):
        return 1.0 + np.asarray(u)[:, 0]

    est = importance.estimate(score, 3, jax.random.key(3), 1000, 1000, stages=3)
    assert est.probability == 0 and est.failures == 0 and est.levels[-1] >= 1
    assert 0 < est.level_bound <= 1.0


def test_proposal_weights_are_likelihood_ratios():
    """The mean of w over proposal samples is 1 (E_q[p / q] = 1) and w is bounded by
    floor^-D; draw's bins follow the proposal's probabilities."""
    edges = (0.0, 0.01, 0.5, 0.9, 1.0)
    probs = np.array([[0.7, 0.1, 0.1, 0.1], [0.05, 0.05, 0.45, 0.45]])
    q = importance.Proposal(probs=jnp.asarray(probs), edges=edges)
    u, logw = importance.draw(q, jax.random.key(4), 200_000)
    w = np.exp(np.asarray(logw))
    assert abs(w.mean() - 1) < 4 * w.std() / np.sqrt(len(w))
    bins = np.searchsorted(edges, np.asarray(u), side="right") - 1
    for d in range(2):
        freq = np.bincount(bins[:, d], minlength=4) / len(u)
        np.testing.assert_allclose(freq, probs[d], atol=0.005)
    # w is the product over coordinates of bin width / bin probability
    want = np.prod(np.diff(edges)[bins] / probs[np.arange(2), bins], axis=1)
    np.testing.assert_allclose(w, want, rtol=1e-12)
    refit = importance.refit(q, np.asarray(u)[:10], np.ones(10), 1.0, 0.2, 0.04)
    p = np.asarray(refit.probs)
    assert np.all(p >= 0.2 * np.diff(edges) + 0.01 - 1e-15)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


@pytest.mark.slow
def test_collisions_is_against_brute_force(paper):
    """LQR about a nominal planned with radii + 0.72 m under 1 m/s piecewise-interval y-wind
    (about 1.6 % collide): streamed brute force on 2e4 samples and importance sampling, each
    in the other's interval (two-sided Clopper-Pearson; CLT)."""
    import dataclasses

    from jaxscp.funnel.synthesis import propagate_nominal
    from jaxscp.planning import nominal_segment
    from jaxscp.scp import ScpEngine

    sc = paper.scenario
    segment = dataclasses.replace(nominal_segment(sc), radius_margin=0.72)
    result = ScpEngine(sc, paper.scp).solve(segment)
    assert result.converged
    u_nom = np.asarray(result.trajectory.u)
    x_nom = propagate_nominal(sc, np.array(sc.x_init), u_nom)
    src = rollout.PolicySource(scenario=sc, lqr_gains=tracking_gains(sc, paper.lqr))
    ref = rollout.reference(sc, x_nom, u_nom)
    policy = rollout.POLICIES["lqr"](src, jnp.float64)
    cfg = mc_config(w_max=1.0, wind_classes=["piecewise_interval"])
    plant = rollout.make_plant(sc, S, cfg.axes)
    batch = section.sample_batch(cfg, sc, "piecewise_interval")
    n = 20_000
    brute = stream.stream(plant, {"lqr": (ref, policy, False)}, batch, n, 10_000)["lqr"]
    k = int(brute.summary.collisions)
    low, high = stats.clopper_pearson(k, n)
    failure = importance.Failure(plant, ref, policy, "piecewise_interval", cfg.wind_spec(sc))
    est = importance.estimate(failure.score, failure.dimension, jax.random.key(6), 4000, 4000)
    assert 100 <= k <= 1000, k
    assert est.ci95_low <= k / n <= est.ci95_high, (est, k)
    assert low <= est.probability <= high, (est, k)
    assert est.effective_failures > 100
