"""tracking_scp and tracking_scp_margin in the Monte Carlo section: the batched closed loop's
rows against `closed_loop.fly(TrackingScp(...))` (cvxpy + Clarabel), the solver-flag columns,
and the settings' errors."""

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import section_context

from jaxscp.closed_loop import fly
from jaxscp.config import ConfigError, from_mapping
from jaxscp.montecarlo import section, tracking
from jaxscp.montecarlo.stats import SUMMARY_COLUMNS
from jaxscp.scp import ScpEngine
from jaxscp.simulate import substep_maps
from jaxscp.strategies.replanning import TrackingScp
from jaxscp.wind import sample_wind

S = 10
N_TRACK = 2  # tracking samples per class: one compiled shape for every test here
METRICS = (
    "fuel",
    "fuel_integral",
    "node_violation",
    "min_clearance_node",
    "min_clearance_path",
    "terminal_error",
    "max_thrust",
)


def mc_config(**kw):
    base = dict(
        strategies=["lqr", "tracking_scp", "tracking_scp_margin"],
        wind_classes=["constant", "bang_bang"],
        samples=16,
        tracking_samples=N_TRACK,
        tracking_horizon=2,
        tracking_margin=1.0,
        w_max=1.0,
        wind_axes="y",
        n_substeps=S,
        chunk_size=16,
        adversarial_starts=0,
        figure_samples=0,
        falsify_population=16,  # the chunk's shape: no other compilation
        falsify_iterations=2,
    )
    base.update(kw)
    return from_mapping(section.MonteCarloConfig, base, "montecarlo")


def run_section(paper, nominal, out, cfg):
    section.validate(cfg, paper.scenario)
    entry = section.run(section_context(paper, nominal, out, samples_csv=True), cfg)
    return entry, pd.read_csv(out / "summary.csv"), pd.read_csv(out / "samples.csv")


@pytest.fixture(scope="module")
def engine(paper):
    return ScpEngine(paper.scenario, paper.scp)


def cvxpy_flight(engine, nominal, wind, horizon, margin):
    """The reference closed loop: TrackingScp (one cvxpy solve per node) through wind (N, S, 3)."""
    strategy = TrackingScp(engine=engine, nominal=nominal, horizon=horizon, margin=margin)
    return fly(strategy, engine.scenario, wind, substep_maps(engine.scenario, S))


def winds(cfg, scenario, wind_class, n):
    """The winds (n, N, S, 3) the section's samples 0..n-1 of `wind_class` meet."""
    key = section.class_key(cfg, wind_class)
    w = sample_wind(key, jnp.arange(n), wind_class, cfg.wind_spec(scenario))
    return np.asarray(tracking.expand_wind(w, S))


def row(frame, strategy, wind_class):
    (i,) = np.flatnonzero((frame["strategy"] == strategy) & (frame["wind_class"] == wind_class))
    return frame.iloc[i]


@pytest.mark.slow  # 27 s; the same comparison under wind stays in the default run
def test_zero_wind_reproduces_cvxpy_closed_loop(paper, nominal, engine, tmp_path):
    cfg = mc_config(w_max=0.0, wind_classes=["constant"])
    _, summary, samples = run_section(paper, nominal, tmp_path, cfg)
    calm = np.zeros((paper.scenario.n_intervals, S, 3))
    for name, margin in (("tracking_scp", 0.0), ("tracking_scp_margin", 1.0)):
        ref = cvxpy_flight(engine, nominal, calm, 2, margin).metrics(paper.scenario).to_dict()
        r = row(summary, name, "constant")  # summary.csv: 6 significant digits
        assert r["n"] == N_TRACK and r["collisions"] == 0 and r["solver_flagged"] == 0
        assert r["fuel_mean"] == pytest.approx(ref["fuel"], rel=1e-5)
        got = samples[samples["strategy"] == name]  # samples.csv: 9 significant digits
        assert len(got) == N_TRACK and not got["collided"].any()
        for k in ("fuel", "fuel_integral", "max_thrust"):
            np.testing.assert_allclose(got[k], ref[k], rtol=1e-6, err_msg=k)
        for k in ("terminal_error", "min_clearance_path", "min_clearance_node"):
            np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-6, err_msg=k)
        assert ref["min_clearance_path"] > 0


def test_metrics_equal_cvxpy_closed_loop_on_the_same_winds(paper, nominal, engine, tmp_path):
    cfg = mc_config()
    entry, summary, samples = run_section(paper, nominal, tmp_path, cfg)
    assert tuple(summary.columns) == (*SUMMARY_COLUMNS, *tracking.FLAG_COLUMNS)
    assert list(summary["strategy"]) == ["lqr", "tracking_scp", "tracking_scp_margin"] * 2
    lqr = row(summary, "lqr", "constant")
    assert lqr["n"] == 16 and np.isnan(lqr["solver_flagged"])  # no solver: empty
    for wind_class in cfg.wind_classes:  # constant: P = 1, expanded; bang_bang: P = S
        w = winds(cfg, paper.scenario, wind_class, N_TRACK)
        for name, margin in (("tracking_scp", 0.0), ("tracking_scp_margin", 1.0)):
            r = row(summary, name, wind_class)
            assert r["n"] == N_TRACK
            # the cross-entropy search's worst, one value per strategy for every class
            found = entry["tracking"]["adversarial"][name]
            assert r["adversarial_min_clearance"] == pytest.approx(
                found["search"]["min_clearance"], rel=1e-6
            )
            assert found["search"]["flights"] == found["random_same_flights"]["flights"] == 32
            got = samples[(samples["strategy"] == name) & (samples["wind_class"] == wind_class)]
            assert len(got) == N_TRACK
            for i in range(N_TRACK):
                flight = cvxpy_flight(engine, nominal, w[i], 2, margin)
                ref = flight.metrics(paper.scenario).to_dict()
                g = got.iloc[i]
                for k in METRICS:
                    assert g[k] == pytest.approx(ref[k], rel=1e-6, abs=1e-6), (name, i, k)
                assert bool(g["collided"]) == ref["collided"]
                assert bool(g["saturated"]) == flight.saturated
                bad = [k for k, s in enumerate(flight.statuses) if s != "ok"]
                assert int(g["failed_node"]) == (bad[0] if bad else -1)
                assert int(g["flagged_nodes"]) == len(bad)
            assert r["solver_flagged"] == int(np.sum(got["solver_flagged"]))
            assert r["collisions"] == int(np.sum(got["collided"]))
            assert r["fuel_mean"] == pytest.approx(np.mean(got["fuel"]), rel=1e-5)  # %.6g
    assert entry["tracking"]["samples_per_class"] == N_TRACK
    assert entry["rollouts"] == 16 * 2  # the linear strategy only


def test_flagged_samples_are_counted_not_dropped(paper, nominal, engine, tmp_path):
    # A 30 m/s drift pushes the vehicle out of the |y| <= 10 m state box: the observed state
    # is outside the subproblem's box, so the solve is infeasible and flagged.
    cfg = mc_config(
        strategies=["tracking_scp_margin"],
        wind_classes=["constant"],
        samples=N_TRACK,
        w_max=30.0,
        extreme_fraction=1.0,
        figure_samples=2,
    )
    entry, summary, samples = run_section(paper, nominal, tmp_path, cfg)
    r = row(summary, "tracking_scp_margin", "constant")
    flagged = samples["failed_node"] >= 0
    assert r["n"] == N_TRACK == len(samples)  # nothing excluded
    assert r["solver_flagged"] == int(flagged.sum()) > 0
    assert r["solver_flagged_nodes"] == int(samples["flagged_nodes"].sum())
    assert entry["tracking"]["solver_flagged"]["tracking_scp_margin"]["constant"] > 0
    # the batched loop's flags agree with cvxpy's failures on a flagged sample
    i = int(np.flatnonzero(flagged)[0])
    flight = cvxpy_flight(engine, nominal, winds(cfg, paper.scenario, "constant", N_TRACK)[i], 2, 1)
    bad = [k for k, s in enumerate(flight.statuses) if s != "ok"]
    assert bad and bad[0] == samples["failed_node"].iloc[i]
    for f in ("flights_tracking_scp_margin.png", "min_clearance.png"):
        assert (tmp_path / "figures" / f).stat().st_size > 1000


@pytest.mark.slow  # horizon 1 compiles its own loop; horizon 2 (the default) stays
def test_horizon_one_zero_wind_flies_the_nominal(paper, nominal, tmp_path):
    """With horizon 1 and no margin the subproblem's optimum is the nominal's next node: the
    calm flight's fuel is the nominal's. (With the 1 m margin the calm flight leaves the
    nominal on purpose, in cvxpy and batched alike.)"""
    cfg = mc_config(w_max=0.0, wind_classes=["constant"], tracking_horizon=1)
    _, summary, samples = run_section(paper, nominal, tmp_path, cfg)
    fuel = float(np.sum(np.linalg.norm(np.asarray(nominal.u)[:-1], axis=1)))
    r = row(summary, "tracking_scp", "constant")
    assert r["collisions"] == 0 and r["solver_flagged"] == 0
    got = samples[samples["strategy"] == "tracking_scp"]
    np.testing.assert_allclose(got["fuel"], fuel, rtol=1e-6)


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(tracking_horizon=0), "montecarlo.tracking_horizon: must be >= 1"),
        (dict(tracking_samples=0), "montecarlo.tracking_samples: must be >= 1"),
        (dict(tracking_samples=-3), "montecarlo.tracking_samples: must be >= 1"),
        (dict(tracking_margin=-1.0), "montecarlo.tracking_margin: must be finite and >= 0"),
        (dict(tracking_margin=float("nan")), "montecarlo.tracking_margin"),
        (dict(tracking_samples=17), r"montecarlo.tracking_samples: must be <= samples \(16\)"),
        (dict(tracking_horizn=2), "montecarlo.tracking_horizn: unknown key"),
        (dict(strategies=["tracking_mpc"]), "unknown strategy 'tracking_mpc'"),
    ],
)
def test_bad_settings(change, message):
    with pytest.raises(ConfigError, match=message) as err:
        mc_config(**change)
    assert "\n" not in str(err.value)


def test_bad_settings_against_the_scenario(paper):
    cfg = mc_config(tracking_horizon=21)
    with pytest.raises(ConfigError, match="montecarlo.tracking_horizon: must be <= the") as err:
        section.validate(cfg, paper.scenario)
    assert "\n" not in str(err.value)
    # without a tracking strategy, tracking_samples is not held against samples
    mc_config(strategies=["lqr"], tracking_samples=5000)


@pytest.mark.slow
def test_statistics_of_a_few_hundred_samples_equal_cvxpy(paper, nominal, engine):
    """The summary row of tracking_scp_margin over 200 sampled winds, flown by the batched
    closed loop and by cvxpy one problem at a time, agree (collisions exactly)."""
    from jaxscp.montecarlo.stats import summary_row

    cfg = mc_config(wind_classes=["piecewise_interval"], samples=200, tracking_samples=200)
    w = winds(cfg, paper.scenario, "piecewise_interval", 200)
    (plan,) = tracking.make_plans(
        paper.scenario, paper.scp, nominal, ("tracking_scp_margin",), 2, 1.0, S
    ).values()
    ours = tracking.sample_metrics(paper.scenario, plan.fly(jnp.asarray(w)))
    flights = [cvxpy_flight(engine, nominal, wi, 2, 1.0) for wi in w]
    ref = [f.metrics(paper.scenario).to_dict() for f in flights]
    theirs = {k: np.array([r[k] for r in ref]) for k in ref[0]}
    theirs["saturated"] = np.array([f.saturated for f in flights])
    for k in METRICS:
        np.testing.assert_allclose(ours[k], theirs[k], rtol=1e-6, atol=1e-6, err_msg=k)
    a = summary_row("m", "c", "drift", 1.0, ours, funnel=False)
    b = summary_row("m", "c", "drift", 1.0, theirs, funnel=False)
    assert a["collisions"] == b["collisions"] and a["saturation_rate"] == b["saturation_rate"]
    for k, v in b.items():
        if isinstance(v, float) and np.isfinite(v):
            assert a[k] == pytest.approx(v, rel=1e-6, abs=1e-6), k
    assert not np.any(ours["solver_flagged"])
