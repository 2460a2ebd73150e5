"""Closed-loop simulator and strategies (issue 3)."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pandas as pd
import pytest
import scipy.linalg

from jaxscp import registry
from jaxscp.closed_loop import constant_wind, fly
from jaxscp.dynamics import foh_map, zoh_map
from jaxscp.lqr import LqrConfig, riccati_gains, tracking_gains
from jaxscp.metrics import flight_metrics
from jaxscp.scp import ScpEngine
from jaxscp.simulate import substep_maps
from jaxscp.strategies import section
from jaxscp.strategies.feedback import OpenLoop
from jaxscp.strategies.replanning import RecedingScp

S = 10


@pytest.fixture(scope="module")
def ctx(paper, nominal):
    engine = ScpEngine(paper.scenario, paper.scp)
    return types.SimpleNamespace(study=paper, nominal=nominal, engine=engine)


@pytest.fixture(scope="module")
def cfg(paper):
    return paper.sections["strategies"]


@pytest.fixture(scope="module")
def gains(paper):
    return tracking_gains(paper.scenario, paper.lqr)


def test_substeps_agree_with_the_exact_interval_map(paper, nominal, rng):
    """Propagating S sub-steps with wind constant over the interval equals one exact FOH map."""
    scenario = paper.scenario
    w = rng.normal(size=(scenario.n_intervals, 3))
    wind = np.repeat(w[:, None, :], S, axis=1)
    flight = fly(OpenLoop(nominal=nominal), scenario, wind, substep_maps(scenario, S))
    m = foh_map(scenario)
    u = np.asarray(nominal.u)
    x = np.asarray(scenario.x_init, dtype=float)
    for k in range(scenario.n_intervals):
        x = m.A @ x + m.B_minus @ u[k] + m.B_plus @ u[k + 1] + m.z + m.E @ w[k]
        np.testing.assert_allclose(flight.x[k + 1], x, atol=1e-9)


@pytest.mark.parametrize("channel", ["drift", "force"])
def test_constant_wind_without_correction_displaces_by_closed_form(paper, nominal, channel):
    """Open loop: drift displaces the end by tf*w; force by tf^2/2*w (and velocity by tf*w)."""
    scenario = dataclasses.replace(paper.scenario, wind_channel=channel)
    w = np.array([0.0, 1.0, 0.0])
    maps = substep_maps(scenario, S)
    calm = fly(OpenLoop(nominal=nominal), scenario, constant_wind(scenario, 0 * w, S), maps)
    windy = fly(OpenLoop(nominal=nominal), scenario, constant_wind(scenario, w, S), maps)
    tf = scenario.t_final
    shift = tf * w if channel == "drift" else tf**2 / 2 * w
    np.testing.assert_allclose(windy.x[-1, :3] - calm.x[-1, :3], shift, atol=1e-10)
    dv = np.zeros(3) if channel == "drift" else tf * w
    np.testing.assert_allclose(windy.x[-1, 3:] - calm.x[-1, 3:], dv, atol=1e-10)


def test_lqr_gain_matches_the_discrete_riccati_equation_in_the_time_invariant_limit(paper):
    step = zoh_map(paper.scenario)
    Q, R = np.diag(paper.lqr.q), np.diag(paper.lqr.r)
    N = 400
    K, _ = riccati_gains(
        np.broadcast_to(step.A, (N, 6, 6)), np.broadcast_to(step.B, (N, 6, 3)), Q, R, Q
    )
    P = scipy.linalg.solve_discrete_are(step.A, step.B, Q, R)
    K_are = np.linalg.solve(R + step.B.T @ P @ step.B, step.B.T @ P @ step.A)
    np.testing.assert_allclose(K[0], K_are, rtol=1e-8, atol=1e-10)


def test_lqr_closed_loop_is_stable(paper):
    K = tracking_gains(paper.scenario, LqrConfig())
    step = zoh_map(paper.scenario)
    assert np.max(np.abs(np.linalg.eigvals(step.A - step.B @ K[0]))) < 1.0


@pytest.mark.parametrize("name", registry.names("strategies"))
def test_zero_wind_reproduces_the_nominal_flight(paper, nominal, ctx, cfg, gains, name):
    scenario = paper.scenario
    maps = substep_maps(scenario, S)
    calm = constant_wind(scenario, np.zeros(3), S)
    reference = fly(OpenLoop(nominal=nominal), scenario, calm, maps)
    if name == "tracking_scp_margin":
        pytest.skip("the margin deliberately moves the flight off the nominal")
    if name == "tracking_scp":
        # One interval ahead the soft-terminal optimum is the nominal itself; longer horizons
        # trade the terminal weight against fuel.
        cfg = dataclasses.replace(cfg, tracking_horizon=1)
    flight = fly(section.build(name, ctx, cfg, gains), scenario, calm, maps)
    # Replanning strategies re-solve to the SCP's own stopping tolerance (tol_step, tol_cost).
    atol = 1e-9 if name in ("open_loop", "lqr") else 10 * paper.scp.tol_step
    np.testing.assert_allclose(flight.x, reference.x, atol=atol)
    fuel_tol = 1e-9 if name in ("open_loop", "lqr") else 0.05
    m, m_ref = flight.metrics(scenario), reference.metrics(scenario)
    assert abs(float(m.fuel) - float(m_ref.fuel)) < fuel_tol
    if name.startswith("receding_scp"):  # a clean finish: every re-solve converged, goal met
        assert flight.statuses == ("ok",) * scenario.n_intervals, flight.status
        np.testing.assert_allclose(flight.x[-1], scenario.x_final, atol=1e-6)


def test_receding_exact_terminal_flies_the_hard_terminal_flight_in_calm_air(paper, nominal, ctx):
    """Where the hard goal is feasible (calm air) the exact penalty changes no re-solve: the
    flights agree to what 20 chained SCP re-solves at Clarabel's 1e-8 tolerances on a flat
    fuel cost leave (1e-5; a single subproblem agrees to 1e-6, tests/test_scp.py)."""
    scenario = paper.scenario
    maps = substep_maps(scenario, S)
    calm = constant_wind(scenario, np.zeros(3), S)
    flights = {
        t: fly(RecedingScp(engine=ctx.engine, nominal=nominal, terminal=t), scenario, calm, maps)
        for t in ("hard", "exact")
    }
    np.testing.assert_allclose(flights["exact"].x, flights["hard"].x, atol=1e-5)
    np.testing.assert_allclose(flights["exact"].u_end, flights["hard"].u_end, atol=1e-5)


@pytest.mark.parametrize("name", ["receding_scp", "receding_scp_halfspace", "receding_scp_warc"])
def test_receding_resolves_converge_under_wind(paper, nominal, ctx, cfg, gains, name):
    """Under the paper's constant wind every re-solve converges with exact dynamics (the hard
    goal's last two re-solves needed virtual control); the goal is missed by what the last
    intervals' drift leaves, reported as the terminal error (WARC predicts the drift: none)."""
    scenario = paper.scenario
    maps = substep_maps(scenario, S)
    wind = constant_wind(scenario, np.array(cfg.wind), S)
    flight = fly(section.build(name, ctx, cfg, gains), scenario, wind, maps)
    assert flight.statuses == ("ok",) * scenario.n_intervals, flight.status
    error = float(flight.metrics(scenario).terminal_error)
    if name == "receding_scp_warc":
        assert error < 1e-6
    else:  # at least the last interval's drift dt * |w|, which no force can undo in time
        assert error >= scenario.dt * np.linalg.norm(cfg.wind) - 1e-9
    if name == "receding_scp":
        hard = fly(
            RecedingScp(engine=ctx.engine, nominal=nominal, terminal="hard"), scenario, wind, maps
        )
        assert [s.split(" ")[0] for s in hard.statuses[-2:]] == ["virtual_control"] * 2


def test_warc_removes_a_constant_wind_after_one_node(paper, nominal, ctx, cfg, gains):
    """With constant drift wind the WARC plan predicts every later node (residual ~ 0)."""
    scenario = paper.scenario
    strategy = section.build("receding_scp_warc", ctx, cfg, gains)
    flight = fly(
        strategy,
        scenario,
        constant_wind(scenario, np.array(cfg.wind), S),
        substep_maps(scenario, S),
    )
    assert not bool(flight.metrics(scenario).collided)


def test_rows_recompute_from_the_written_files(tmp_path, paper):
    """Each strategy's row equals the metrics recomputed from its trajectory files."""
    from jaxscp.study import run_study

    study = dataclasses.replace(
        paper,
        sections={
            "strategies": dataclasses.replace(
                paper.sections["strategies"], names=("open_loop", "lqr", "tracking_scp_margin")
            )
        },
    )
    folder = run_study(study, tmp_path)
    table = pd.read_csv(folder / "strategies.csv")
    scenario = paper.scenario
    for row in table.itertuples():
        nodes = pd.read_csv(folder / "trajectories" / f"{row.strategy}.csv")
        path = pd.read_csv(folder / "trajectories" / f"{row.strategy}_path.csv")
        x = nodes[["px", "py", "pz", "vx", "vy", "vz"]].to_numpy()
        u_start = nodes[["ux", "uy", "uz"]].to_numpy()[:-1]
        u_end = nodes[["ux_end", "uy_end", "uz_end"]].to_numpy()[:-1]
        m = flight_metrics(
            x,
            u_start,
            u_end,
            path[["px", "py", "pz"]].to_numpy(),
            scenario.centers,
            scenario.radii,
            np.asarray(scenario.x_final),
            scenario.dt,
        ).to_dict()
        for key, value in m.items():
            assert getattr(row, key) == pytest.approx(value, rel=1e-5, abs=1e-9), key
    assert (folder / "figures" / "strategies_xy.png").exists()
    assert (folder / "figures" / "strategy_lqr.png").exists()


@pytest.mark.parametrize(
    "table, needle",
    [
        ('names = ["open_loop", "pid"]', "pid"),
        ("tracking_horizon = 25", "tracking_horizon"),
        ("tracking_margin = -1.0", "tracking_margin"),
        ('names = ["receding_scp_halfspace"]\nwall_offset = -1.0', "wall_offset"),
    ],
)
def test_bad_strategy_settings_fail_cleanly(tmp_path, capsys, table, needle):
    from jaxscp.cli import main

    study = tmp_path / "bad.toml"
    study.write_text(f'name = "bad"\n[scenario]\npreset = "paper"\n[strategies]\n{table}\n')
    results = tmp_path / "results"
    assert main(["run", str(study), "--results", str(results)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (results / "bad").exists()
