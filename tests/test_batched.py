"""The batched ADMM tracking solver against cvxpy + Clarabel, alone and in closed loop."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import run_on_two_host_devices

from jaxscp.batched import qp
from jaxscp.batched.bench import cvxpy_tracking, planar_winds, tracking_bench_rows
from jaxscp.batched.tracking import batched_tracking_flights, fly_sharded, tracking_problems
from jaxscp.dynamics import foh_map
from jaxscp.scp import ScpEngine, Segment
from jaxscp.simulate import substep_maps
from jaxscp.trajectory import Trajectory

MARGIN = 1.0
SETTINGS = qp.AdmmSettings()
COLD = dataclasses.replace(SETTINGS, iterations=400)  # cold starts need more


def cvxpy_objective(sub, scenario, config, X, U, x_ref, u_ref):
    """ConvexSubproblem's cost at (X, U), from its own obstacle parameters, with the slacks
    and virtual controls at their optimal values given (X, U)."""
    step = foh_map(scenario)
    nu = X[1:] - (X[:-1] @ step.A.T + U[:-1] @ step.B_minus.T + U[1:] @ step.B_plus.T + step.z)
    m = sub.intra
    points = [X[:, :3]] + [
        X[:-1] @ m.A[j, :3].T + U[:-1] @ m.B_minus[j, :3].T + U[1:] @ m.B_plus[j, :3].T
        for j in range(config.points_per_interval)
    ]
    p = np.vstack(points)
    slack = sum(
        np.sum(np.maximum(0.0, b.value - np.sum(a.value * p, axis=1)) ** 2)
        for a, b in zip(sub.obs_a, sub.obs_b)
    )
    c = config
    return (
        c.w_trust * (np.sum((X - x_ref) ** 2) + np.sum((U - u_ref) ** 2))
        + c.w_fuel * np.sum(np.linalg.norm(U[:-1], axis=1))
        + c.w_virtual * np.sum(np.abs(nu))
        + c.w_terminal * np.sum((X[-1] - x_ref[-1]) ** 2)
        + c.w_slack * slack
    )


def violation(scenario, config, X, U, x_ref, x_obs):
    """Largest violation of the hard constraints: X_0 = x_obs, boxes, trust region on X_1..."""
    return max(
        np.max(np.abs(X[0] - x_obs)),
        np.max(np.maximum(0.0, np.asarray(scenario.x_min) - X)),
        np.max(np.maximum(0.0, X - np.asarray(scenario.x_max))),
        np.max(np.maximum(0.0, np.asarray(scenario.u_min) - U)),
        np.max(np.maximum(0.0, U - np.asarray(scenario.u_max))),
        np.max(np.sum(np.abs(X[1:, :3] - x_ref[1:, :3]), axis=1) - config.trust_radius),
    )


@pytest.fixture(scope="module")
def setup(paper, nominal):
    maps = substep_maps(paper.scenario, 4)
    wind = planar_winds(paper.scenario, 6, 4, 1.0, seed=1)
    return paper.scenario, paper.scp, nominal, maps, wind


def fly(setup, horizon, wind, settings=SETTINGS, x0=None):
    scenario, config, nominal, maps, _ = setup
    problems = tracking_problems(scenario, config, nominal, horizon, MARGIN, settings)
    x0 = jnp.broadcast_to(jnp.asarray(nominal.x[0] if x0 is None else x0), (len(wind), 6))
    return problems, fly_sharded(
        problems, jnp.asarray(nominal.u), x0, jnp.asarray(wind), maps, settings
    )


@pytest.mark.parametrize("horizon", [2, pytest.param(1, marks=pytest.mark.slow)])
def test_agrees_with_clarabel_on_rollout_subproblems(setup, horizon):
    scenario, config, nominal, _, wind = setup
    problems, flights = fly(setup, horizon, wind)
    engine = ScpEngine(scenario, config)
    solve = jax.jit(jax.vmap(qp.solve, in_axes=(None, 0, 0, None)), static_argnums=3)
    cold = jax.jit(jax.vmap(qp.cold_state, in_axes=(None, 0)))
    N = scenario.n_intervals
    gaps, violations, active, n_solved = [], [], 0, 0
    for k in range(N):
        H = min(horizon, N - k)
        data = jax.tree_util.tree_map(lambda a, k=k: a[k], problems)
        theta = jnp.concatenate([flights.x[:, k], flights.u_start[:, k]], axis=1)
        sol = solve(data, theta, cold(data, theta), COLD)
        x_ref, u_ref = np.asarray(nominal.x)[k : k + H + 1], np.asarray(nominal.u)[k : k + H + 1]
        ref = Trajectory(x=x_ref, u=u_ref, t=np.asarray(nominal.t)[k : k + H + 1])
        for i in range(len(theta)):
            xo, uo = np.asarray(theta[i, :6]), np.asarray(theta[i, 6:])
            segment = Segment(
                x_init=xo,
                x_final=x_ref[-1],
                n_intervals=H,
                t0=float(nominal.t[k]),
                radius_margin=MARGIN,
                terminal="soft",
                u_init=uo,
            )
            result = engine.solve_once(segment, ref)
            assert bool(sol.feasible[i]) == result.ok, (k, i, result.message)
            if not result.ok:
                continue
            assert bool(sol.converged[i]), (k, i, float(sol.prim_res[i]))
            sub = engine.subproblem_for(segment)
            X, U = (np.asarray(a)[: H + 1] for a in qp.unpack(data, sol.x[i], theta[i]))
            np.testing.assert_allclose(U[0], uo, atol=1e-12)
            ours = cvxpy_objective(sub, scenario, config, X, U, x_ref, u_ref)
            theirs = float(sub.problem.value)
            gaps.append((ours - theirs) / abs(theirs))
            violations.append(violation(scenario, config, X, U, x_ref, xo))
            active += theirs > 1.5 * float(np.sum(np.linalg.norm(U[:-1], axis=1)))
            n_solved += 1
    assert n_solved >= 100
    assert active >= 10  # obstacle rows bind in a good share of the subproblems
    assert max(gaps) <= 1e-6, max(gaps)  # ours below cvxpy's value is fine (its tolerance)
    assert max(violations) <= 1e-6, max(violations)


def test_closed_loop_equals_cvxpy_closed_loop(setup):
    scenario, config, nominal, maps, wind = setup
    flights = batched_tracking_flights(scenario, config, nominal, 2, MARGIN, wind, maps, SETTINGS)
    engine = ScpEngine(scenario, config)
    failures = 0
    for i in range(len(wind)):
        ref = cvxpy_tracking(engine, nominal, wind[i], 2, MARGIN, maps)
        ok = np.asarray(flights.converged[i] & flights.feasible[i])
        np.testing.assert_array_equal(ok, [s == "ok" for s in ref.statuses])
        failures += int(np.sum(~ok))
        np.testing.assert_allclose(np.asarray(flights.x[i]), ref.x, atol=1e-6)
        np.testing.assert_allclose(np.asarray(flights.path[i]), ref.path, atol=1e-6)
        np.testing.assert_allclose(np.asarray(flights.u_start[i]), ref.u_start, atol=1e-6)
        np.testing.assert_allclose(np.asarray(flights.u_end[i]), ref.u_end, atol=1e-6)
        assert bool(flights.saturated[i]) == ref.saturated
    assert failures > 0  # the failure policy (hold u_prev, ramp to the nominal's) is exercised


def test_infeasible_and_unconverged_samples_are_flagged(setup):
    scenario, config, nominal, _, wind = setup
    # Sample 0 starts 0.5 m above the plane that the state box pins: infeasible at node 0.
    # All six winds, so the closed loop is the one the agreement test compiled.
    x0 = np.tile(np.asarray(nominal.x[0]), (len(wind), 1))
    x0[0, 2] += 0.5
    _, flights = fly(setup, 2, wind, x0=x0)
    assert not bool(flights.feasible[0, 0])
    assert int(flights.failed_node[0]) == 0
    assert bool(np.all(flights.feasible[1:, 0]))
    assert np.all(np.isfinite(np.asarray(flights.x)))
    engine = ScpEngine(scenario, config)
    first = Segment(
        x_init=x0[0],
        x_final=np.asarray(nominal.x[2]),
        n_intervals=2,
        terminal="soft",
        u_init=np.asarray(nominal.u[0]),
    )
    ref = Trajectory(x=nominal.x[:3], u=nominal.u[:3], t=nominal.t[:3])
    assert not engine.solve_once(dataclasses.replace(first, radius_margin=MARGIN), ref).ok
    # No iterations, no polish, no retry: every solve is flagged unconverged and never applied.
    starved = dataclasses.replace(SETTINGS, iterations=0, polish_steps=0, retry_rounds=0)
    _, flights = fly(setup, 2, wind, starved)
    assert not np.any(np.asarray(flights.converged))
    np.testing.assert_array_equal(np.asarray(flights.failed_node), 0)
    np.testing.assert_allclose(
        np.asarray(flights.u_start), np.broadcast_to(nominal.u[:-1], flights.u_start.shape)
    )
    np.testing.assert_allclose(
        np.asarray(flights.u_end), np.broadcast_to(nominal.u[1:], flights.u_end.shape)
    )


@pytest.mark.slow
def test_bench_rows(paper, nominal):
    rows = tracking_bench_rows(paper.scenario, paper.scp, nominal, 20, n_cvxpy=1)
    (row,) = rows
    assert row["name"] == "tracking_scp_margin_samples_per_s"
    assert row["baseline"] == "cvxpy_one_at_a_time"
    assert row["value"] > 0 and row["baseline_value"] > 0
    assert row["ratio"] == pytest.approx(row["value"] / row["baseline_value"])


SHARDED = """
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from pathlib import Path
from jaxscp.batched.bench import paper_winds
from jaxscp.batched.qp import AdmmSettings
from jaxscp.batched.tracking import fly_chunked, fly_sharded, tracking_problems
from jaxscp.scp import ScpEngine
from jaxscp.simulate import substep_maps
from jaxscp.study import load_study, nominal_segment

assert len(jax.devices()) == 2
study = load_study(Path("studies/paper.toml"))
s = study.scenario
nominal = ScpEngine(s, study.scp).solve(nominal_segment(s)).trajectory
settings = AdmmSettings(chunk=2)
maps = substep_maps(s, 4)
wind = jnp.asarray(paper_winds(s, 5, 4, 1.0, seed=3))  # odd: the last device's share is padded
problems = tracking_problems(s, study.scp, nominal, 2, 1.0, settings)
args = (problems, jnp.asarray(nominal.u), jnp.asarray(nominal.x[0]), wind, maps)
two = fly_sharded(*args, settings)
x0 = jnp.broadcast_to(args[2], (5, 6))
one = jax.jit(fly_chunked, static_argnames="settings")(*args[:2], x0, *args[3:], settings)
assert two.x.shape == (5, s.n_intervals + 1, 6)
assert bool(jnp.all(two.ok)) and bool(jnp.all(one.ok))
for name in ("x", "u_start", "u_end", "path"):
    np.testing.assert_allclose(getattr(two, name), getattr(one, name), atol=1e-9, err_msg=name)
print("sharded ok")
"""


@pytest.mark.slow
def test_sample_axis_sharded_over_two_host_devices():
    assert "sharded ok" in run_on_two_host_devices(SHARDED)
