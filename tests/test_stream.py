"""Streamed brute force: counts independent of the chunk size, equal to the in-memory
evaluator's; histogram quantiles within their stated bin error of np.quantile."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from test_montecarlo import S, lyapunov_funnel, mc_config

from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout, section, stats, stream

N_SAMPLES = 4_000
COUNTS = ("n", "collisions", "escapes", "saturated", "clearance_hist", "fuel_hist")


@pytest.fixture(scope="module")
def setup(paper, nominal):
    sc = paper.scenario
    K = tracking_gains(sc, paper.lqr)
    funnel = lyapunov_funnel(sc, nominal, K, 0.5, shrink=0.9)  # undersized: some escapes
    src = rollout.PolicySource(scenario=sc, lqr_gains=K, funnel=funnel)
    flights = {
        "lqr": (
            rollout.reference(sc, nominal.x, nominal.u),
            rollout.POLICIES["lqr"](src, jnp.float64),
            False,
        ),
        "funnel": (
            rollout.reference(sc, funnel.x_nom, funnel.u_nom, funnel=funnel),
            rollout.POLICIES["funnel"](src, jnp.float64),
            True,
        ),
    }
    cfg = mc_config(w_max=0.5, wind_classes=["piecewise_interval"])
    batch = section.funnel_check_batch(cfg, sc, funnel, "piecewise_interval")
    plant = rollout.make_plant(sc, S, cfg.axes)
    return dict(plant=plant, flights=flights, batch=batch, scenario=sc)


@pytest.fixture(scope="module")
def streamed(setup):
    """The same samples streamed in chunks of 2,000 and of 1,400 (three chunks of 1,334)."""
    run = {}
    for size in (2_000, 1_400):
        run[size] = stream.stream(setup["plant"], setup["flights"], setup["batch"], N_SAMPLES, size)
    return run


def test_counts_do_not_depend_on_the_chunk_size(streamed):
    a, b = streamed[2_000], streamed[1_400]
    for name in a:
        sa, sb = a[name].summary, b[name].summary
        for field in COUNTS + ("terminal_error_hist",):
            np.testing.assert_array_equal(getattr(sa, field), getattr(sb, field), err_msg=field)
        for field in ("fuel_max", "terminal_error_max", "clearance_min", "ratio_max"):
            assert float(getattr(sa, field)) == float(getattr(sb, field)), field
        assert a[name].clearance_min == b[name].clearance_min
        for field in ("fuel_sum", "fuel_sq_sum", "terminal_error_sum"):  # summation order only
            assert float(getattr(sa, field)) == pytest.approx(float(getattr(sb, field)), rel=1e-12)
    assert int(a["lqr"].summary.collisions) > 0 and int(a["funnel"].summary.escapes) > 0


def test_streamed_equals_the_in_memory_evaluator(setup, streamed):
    per_sample = rollout.evaluate(
        setup["plant"], setup["flights"], setup["batch"], N_SAMPLES, 2_000
    )
    binning = stream.BINNING
    for name, m in per_sample.items():
        s = streamed[2_000][name]
        funnel = name == "funnel"
        got = stream.finalise(
            s.summary, name, "piecewise_interval", "drift", 0.5, funnel, s.clearance_min
        )
        want = stats.summary_row(name, "piecewise_interval", "drift", 0.5, m, funnel)
        for key in (
            "n",
            "collisions",
            "collision_cp95_two_sided_low",
            "collision_cp95_two_sided_high",
            "collision_cp95_one_sided_high",
            "fuel_max",
            "terminal_error_max",
            "min_clearance_min",  # exact in both
            "saturation_rate",
            "escapes",
            "ratio_max",
        ):
            assert got[key] == want[key] or (np.isnan(got[key]) and np.isnan(want[key])), key
        for key in ("fuel_mean", "terminal_error_mean"):
            assert got[key] == pytest.approx(want[key], rel=1e-12)
        assert got["fuel_std"] == pytest.approx(float(np.std(m["fuel"], ddof=1)), rel=1e-9)
        # quantiles: within a bin of an order statistic next to np.quantile's
        for key, values, bins, q in (
            ("fuel_p50", m["fuel"], binning.fuel, 0.5),
            ("fuel_p95", m["fuel"], binning.fuel, 0.95),
            ("terminal_error_p95", m["terminal_error"], binning.terminal_error, 0.95),
            ("min_clearance_p01", m["min_clearance_path"], binning.clearance, 0.01),
            ("min_clearance_p05", m["min_clearance_path"], binning.clearance, 0.05),
        ):
            x = np.sort(values)
            h = q * (len(x) - 1)
            lo, hi = x[math.floor(h)], x[math.ceil(h)]
            err = bins.error * (max(abs(lo), abs(hi)) * 1.0001 if bins.log else 1.0)
            # evaluate makes a few more flights' clearance exact (at most a few mm lower)
            slack = 0.01 if key.startswith("min_clearance") else 0.0
            assert lo - err - slack <= got[key] <= hi + err, key
            assert abs(got[key] - want[key]) <= (hi - lo) + err + slack, key


def test_merge_of_two_halves_is_the_whole(setup, streamed):
    """Samples 0..1,999 and 2,000..3,999 streamed apart and merged."""
    plant, flights, batch = setup["plant"], setup["flights"], setup["batch"]
    first = stream.stream(plant, flights, batch, 2_000, 2_000)

    def second_batch(idx):
        return batch(np.asarray(idx) + 2_000)

    second = stream.stream(plant, flights, second_batch, 2_000, 2_000)
    for name in flights:
        merged = stream.merge(first[name].summary, second[name].summary)
        whole = streamed[2_000][name].summary
        for field in COUNTS:
            np.testing.assert_array_equal(getattr(merged, field), getattr(whole, field))
        exact = min(first[name].clearance_min, second[name].clearance_min)
        assert exact == streamed[2_000][name].clearance_min


def test_quantile_against_numpy(rng):
    """On 5,001 normal values: each quantile within a bin of np.quantile's neighbours."""
    x = rng.normal(0.0, 0.3, 5001)
    positive = np.exp(x)
    metrics = dict(
        min_clearance_path=x,
        fuel=positive,
        terminal_error=positive,
        ratio_max_after_start=positive,
        collided=x < 0,
        saturated=np.zeros(len(x), bool),
    )
    s = stream.update(stream.empty(), metrics, jnp.ones(len(x), bool))
    assert int(s.collisions) == int(np.sum(x < 0)) and int(s.escapes) == int(np.sum(positive > 1))
    assert int(np.sum(s.clearance_hist)) == len(x) and float(s.clearance_min) == x.min()
    b = stream.BINNING
    for values, hist, bins in ((x, s.clearance_hist, b.clearance), (positive, s.fuel_hist, b.fuel)):
        v = np.sort(values)
        for q in (0.01, 0.3, 0.5, 0.99):
            got = stream.quantile(hist, bins, q)
            h = q * (len(v) - 1)
            lo, hi = v[math.floor(h)], v[math.ceil(h)]
            err = bins.error * (hi * 1.0001 if bins.log else 1.0)
            assert lo - err <= got <= hi + err
    # values outside the bins: their quantile is NaN, not a number from an end bin
    two = stream.Bins(low=0.0, high=1.0, count=2)
    assert math.isnan(stream.quantile(np.array([5, 0, 0, 0]), two, 0.5))
    assert stream.quantile(np.array([0, 0, 5, 0]), two, 0.5) == 0.75
    # a logarithmic bin holds values within `error` (relative) of its middle
    log_bins = stream.Bins(low=-2.0, high=2.0, count=400, log=True)
    v = np.array([0.0123, 1.0, 57.3])
    mid = np.array([log_bins.middle(int(i)) for i in np.asarray(log_bins.index(jnp.asarray(v)))])
    assert np.all(np.abs(mid / v - 1) <= log_bins.error + 1e-12)
    assert np.array_equal(np.asarray(log_bins.index(jnp.asarray([1e-9, 1e9]))), [0, 401])
