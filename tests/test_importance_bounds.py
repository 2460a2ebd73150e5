"""The defensive mixture, the exact zero-failure bound, the search's stall, the escape score
against a direct ellipsoid check, and the tracking strategy's score against its own flights."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from test_montecarlo import lyapunov_funnel

from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import importance, rollout, stats
from jaxscp.wind import WindSpec, wind_from_uniforms

EDGES = (0.0, 0.01, 0.5, 0.9, 1.0)
PROBS = np.array([[0.7, 0.1, 0.1, 0.1], [0.05, 0.05, 0.45, 0.45]])


def test_defensive_mixture_density_and_weights():
    """Samples of a (uniform) + (1 - a) q: a bin's share is a width + (1 - a) prob, w is
    1 / (a + (1 - a) q(u)) from the bins alone, at most 1 / a, with mean 1."""
    a = 0.3
    q = importance.Proposal(probs=jnp.asarray(PROBS), edges=EDGES)
    u, logw = importance.draw(q, jax.random.key(7), 200_000, a)
    u, w = np.asarray(u), np.exp(np.asarray(logw))
    width = np.diff(EDGES)
    bins = np.searchsorted(EDGES, u, side="right") - 1
    for d in range(2):
        share = np.bincount(bins[:, d], minlength=4) / len(u)
        np.testing.assert_allclose(share, a * width + (1 - a) * PROBS[d], atol=0.005)
    density = np.prod(PROBS[np.arange(2), bins] / width[bins], axis=1)
    np.testing.assert_allclose(w, 1 / (a + (1 - a) * density), rtol=1e-12)
    assert w.max() <= 1 / a
    assert abs(w.mean() - 1) < 4 * w.std() / np.sqrt(len(w))
    # log_density is the same product
    np.testing.assert_allclose(
        np.exp(np.asarray(importance.log_density(q, jnp.asarray(u[:1000])))),
        density[:1000],
        rtol=1e-12,
    )


def test_mixture_bound_closed_form():
    """CP(k, n) / a: for k = 0, (1 - 0.05^(1/n)) / a; for k > 0, the Beta(k + 1, n - k) 95 %
    quantile over a; a = 1 is the brute-force one-sided bound; a = 0 gives no bound."""
    n = 20_000
    assert importance.mixture_bound(0, n, 1.0) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)
    assert importance.mixture_bound(0, n, 0.5) == pytest.approx(2 * (1 - 0.05 ** (1 / n)))
    want = scipy.stats.beta.ppf(0.95, 8, n - 7) / 0.25
    assert importance.mixture_bound(7, n, 0.25) == pytest.approx(want, rel=1e-9)
    assert importance.mixture_bound(0, n, 0.0) == math.inf
    assert importance.mixture_bound(5, 10, 0.1) == 1.0  # clipped: a probability


def test_mixture_bound_covers_a_failure_set_the_proposal_misses():
    """F = {u_0 < 1e-3}, P(F) = 1e-3, and a proposal that avoids it (the floor's mass only):
    over 400 repetitions of n = 600 the bound CP(k, n) / a covers P(F) in at least 95 % (the
    CLT interval of the same samples, with mostly zero failures, covers it far less)."""
    a, n, reps, p = 0.5, 600, 400, 1e-3
    edges = (0.0, 1e-3, 0.5, 1.0)
    q = importance.Proposal(probs=jnp.asarray([[1e-6, 0.5, 0.5 - 1e-6]]), edges=edges)
    u, logw = importance.draw(q, jax.random.key(8), n * reps, a)
    hit = (np.asarray(u)[:, 0] < p).reshape(reps, n)
    y = np.where(hit, np.exp(np.asarray(logw)).reshape(reps, n), 0.0)
    covered = [importance.mixture_bound(int(h.sum()), n, a) >= p for h in hit]
    assert np.mean(covered) >= 0.95
    clt = [importance.clt_interval(r)[3] >= p for r in y]
    assert np.mean(clt) < 0.5


def test_search_stalls_on_an_atom():
    """A constant score: the level never falls, so the search stops after `patience` stages
    beyond the first; with patience 0 it runs every stage."""
    ones = lambda u: np.ones(len(u))  # noqa: E731
    s = importance.cross_entropy(ones, 3, jax.random.key(0), 100, stages=20, patience=3)
    assert s.stalled and len(s.levels) == 4 and s.samples == 400 and s.worst_score == 1.0
    s = importance.cross_entropy(ones, 3, jax.random.key(0), 100, stages=6)
    assert not s.stalled and len(s.levels) == 6


def test_zero_failures_give_the_exact_bound_and_the_worst_case():
    """score = 1 + u_0 never fails: estimate 0, the exact bound (1 - 0.05^(1/n)) / a, and
    the worst score the search found just above the infimum 1 (the search walks u_0 to 0)."""
    n, a = 2000, 0.5

    def score(u, exact):
        return 1.0 + np.asarray(u)[:, 0]

    est = importance.estimate(score, 2, jax.random.key(3), n, 2000, defensive=a, patience=2)
    assert est.probability == 0 and est.failures == 0
    assert est.mixture_bound == pytest.approx((1 - 0.05 ** (1 / n)) / a)
    assert est.stalled and 1.0 <= est.worst_score < 1.0 + 1e-4


@pytest.fixture(scope="module")
def shrunk(paper, nominal):
    """An undersized funnel (Q_k, k >= 1, times 0.8): some 1 m/s y-winds escape it."""
    sc = paper.scenario
    K = tracking_gains(sc, paper.lqr)
    funnel = lyapunov_funnel(sc, nominal, K, 1.0, shrink=0.8)
    src = rollout.PolicySource(scenario=sc, lqr_gains=K, funnel=funnel)
    ref = rollout.reference(sc, nominal.x, nominal.u, funnel=funnel)
    plant = rollout.make_plant(sc, 4, (1,))
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=4, dt=sc.dt)
    return funnel, plant, ref, rollout.POLICIES["funnel"](src, jnp.float64), spec


@pytest.mark.parametrize("exact", [False, True])
def test_escape_score_is_the_ellipsoid_check_on_recorded_states(shrunk, exact):
    """The escape score of a batch is 1 + ESCAPE_TOL - max_{k>=1} c_k eta_k' Q_k^-1 eta_k
    computed here from each sample's recorded node states, flown alone (no vmap); its sign is
    the escape verdict, and some of these winds escape while others do not."""
    funnel, plant, ref, policy, spec = shrunk
    failure = importance.Failure(plant, ref, policy, "piecewise_interval", spec, "escape")
    u = jax.random.uniform(jax.random.key(9), (24, failure.dimension))
    got = failure.score(np.asarray(u), exact)
    wind = wind_from_uniforms(u, "piecewise_interval", spec)
    fly = jax.jit(rollout.fly, static_argnames=("with_ratio", "record"))
    q_inv = np.linalg.inv(funnel.Q)
    for i in range(len(u)):
        _, rec = fly(plant, ref, policy, wind[i], jnp.zeros(6), record=True)
        nodes = np.asarray(rec["states"])[:, -1]  # (N, 6): nodes 1..N
        eta = nodes - funnel.x_nom[1:]
        ratio = funnel.c[1:] * np.einsum("ka,kab,kb->k", eta, q_inv[1:], eta)
        want = 1 + stats.ESCAPE_TOL - ratio.max()
        assert got[i] == pytest.approx(want, rel=1e-9, abs=1e-12), i
    assert 0 < np.sum(got < 0) < len(u)


@pytest.mark.slow
def test_tracking_score_is_its_flights_clearance_and_batch_independent(paper, nominal):
    """TrackingFailure's score is the min over the flown path of the distance to each sphere
    less its radius (computed here from the flights' path), and a sample's score does not
    depend on the batch it is flown in (alone, padded, or among others)."""
    from jaxscp.montecarlo.tracking import make_plans

    sc = paper.scenario
    plan = make_plans(sc, paper.scp, nominal, ("tracking_scp_margin",), 2, 1.0, 4)[
        "tracking_scp_margin"
    ]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=4, dt=sc.dt)
    failure = importance.TrackingFailure(sc, plan, "constant", spec, batch=8)
    u = np.asarray(jax.random.uniform(jax.random.key(4), (11, failure.dimension)))
    got = failure.score(u)
    wind = wind_from_uniforms(jnp.asarray(u[:8]), "constant", spec)
    path = np.asarray(plan.fly(wind).path)[..., :3]  # (8, N S + 1, 3)
    d = np.linalg.norm(path[:, :, None] - np.asarray(sc.centers), axis=-1) - np.asarray(sc.radii)
    np.testing.assert_allclose(got[:8], d.min(axis=(1, 2)), rtol=1e-12, atol=1e-12)
    alone = importance.TrackingFailure(sc, plan, "constant", spec, batch=1)
    np.testing.assert_allclose(alone.score(u[8:]), got[8:], rtol=1e-9, atol=1e-9)


@pytest.mark.slow  # 2.6e4 exact-verdict flights in three shapes (45 s); closed forms stay
def test_escape_estimate_against_direct_sampling(shrunk):
    """Escapes of an undersized funnel (Q_k times 0.8, constant y-wind up to 1 m/s): the
    importance estimate with a defensive share and direct sampling of the same score on 2e4
    uniform cubes lie in each other's intervals (CLT; two-sided Clopper-Pearson)."""
    funnel, plant, ref, policy, spec = shrunk
    failure = importance.Failure(plant, ref, policy, "constant", spec, "escape")
    u = jax.random.uniform(jax.random.key(10), (20_000, failure.dimension))
    k = int(np.sum(failure.score(np.asarray(u), True) < 0))
    n = len(u)
    low, high = stats.clopper_pearson(k, n)
    est = importance.estimate(
        failure.score, failure.dimension, jax.random.key(11), 4000, 2000, defensive=0.2
    )
    assert 50 < k < n - 50, k
    assert est.ci95_low <= k / n <= est.ci95_high, (est, k)
    assert low <= est.probability <= high, (est, k)
    assert est.mixture_bound >= est.probability
