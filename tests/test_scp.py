"""The SCP engine: DPP structure, reuse of the compiled problem, the nominal's feasibility
(checked with closed forms written here), the degenerate tie-break and failure reporting."""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest

from jaxscp.scp import (
    ConvexSubproblem,
    ScpEngine,
    ScpError,
    ScpIteration,
    Segment,
    converged,
    straight_line,
)
from jaxscp.study import nominal_segment
from jaxscp.trajectory import Trajectory

I3, Z3 = np.eye(3), np.zeros((3, 3))


# ----------------------------------------------------------------------------------------------
# Independent closed forms of the point mass under FOH control (m, dt, g from the scenario).


def exact_foh(scen):
    m, dt, g = scen.mass, scen.dt, np.asarray(scen.gravity)
    A = np.block([[I3, dt * I3], [Z3, I3]])
    B_minus = np.vstack([dt**2 / (3 * m) * I3, dt / (2 * m) * I3])
    B_plus = np.vstack([dt**2 / (6 * m) * I3, dt / (2 * m) * I3])
    z = np.concatenate([g * dt**2 / 2, g * dt])
    return A, B_minus, B_plus, z


def path_positions(scen, x, u, taus):
    """Positions (N, len(taus), 3) inside every interval from the FOH cubic
    p(tau) = p_k + v_k tau + (u_k tau^2/2 + (u_{k+1} - u_k) tau^3 / (6 dt)) / m + g tau^2/2."""
    m, dt, g = scen.mass, scen.dt, np.asarray(scen.gravity)
    x, u = np.asarray(x), np.asarray(u)
    t = np.asarray(taus)[None, :, None]
    p, v = x[:-1, None, :3], x[:-1, None, 3:]
    u0, du = u[:-1, None], (u[1:] - u[:-1])[:, None]
    return p + v * t + (u0 * t**2 / 2 + du * t**3 / (6 * dt)) / m + g * t**2 / 2


def min_path_clearance(scen, traj, points=25):
    taus = scen.dt * np.linspace(0.0, 1.0, points)
    pts = path_positions(scen, traj.x, traj.u, taus).reshape(-1, 3)
    pts = np.vstack([pts, np.asarray(traj.x)[:, :3]])
    d = np.linalg.norm(pts[:, None] - scen.centers[None], axis=-1) - scen.radii
    return float(d.min())


def assert_feasible_nominal(scen, traj, tol_dyn=1e-6, tol_box=1e-7):
    x, u = np.asarray(traj.x), np.asarray(traj.u)
    N = scen.n_intervals
    assert x.shape == (N + 1, 6) and u.shape == (N + 1, 3)
    A, B_minus, B_plus, z = exact_foh(scen)
    defect = x[1:] - (x[:-1] @ A.T + u[:-1] @ B_minus.T + u[1:] @ B_plus.T + z)
    assert np.max(np.abs(defect)) <= tol_dyn
    np.testing.assert_allclose(x[0], scen.x_init, atol=1e-7)
    np.testing.assert_allclose(x[-1], scen.x_final, atol=1e-7)
    if scen.u_init is not None:
        np.testing.assert_allclose(u[0], scen.u_init, atol=1e-7)
    if scen.u_final is not None:
        np.testing.assert_allclose(u[-1], scen.u_final, atol=1e-7)
    assert np.all(u >= np.array(scen.u_min) - tol_box)
    assert np.all(u <= np.array(scen.u_max) + tol_box)
    assert np.all(x >= np.array(scen.x_min) - tol_box)
    assert np.all(x <= np.array(scen.x_max) + tol_box)
    np.testing.assert_allclose(traj.t, scen.dt * np.arange(N + 1), atol=1e-12)
    assert min_path_clearance(scen, traj) > 0.0


# ----------------------------------------------------------------------------------------------
# Structure: DPP and reuse.


@pytest.mark.parametrize(
    ("n_intervals", "n_walls", "fix_u_init", "fix_u_final", "terminal"),
    [
        (20, 0, True, True, "hard"),
        (20, 2, False, False, "soft"),
        (5, 1, True, False, "hard"),
        (3, 1, True, True, "exact"),
    ],
)
def test_subproblem_is_dpp(paper, n_intervals, n_walls, fix_u_init, fix_u_final, terminal):
    sub = ConvexSubproblem(
        paper.scenario, paper.scp, n_intervals, n_walls, fix_u_init, fix_u_final, terminal
    )
    assert sub.problem.is_dcp(dpp=True)
    assert sub.problem.parameters()  # the data enters through Parameters, not constants


def test_subproblem_with_thrust_and_tilt_is_dpp(paper):
    scen = dataclasses.replace(paper.scenario, thrust_min=1.0, thrust_max=15.0, tilt_max_deg=30.0)
    sub = ConvexSubproblem(scen, paper.scp, 20, 0, True, True, "hard")
    assert sub.problem.is_dcp(dpp=True)


def test_engine_compiles_once_and_reuses_the_problem(paper, monkeypatch, compilations):
    """Every SCP iteration of two full solves goes through cvxpy's cached parametric program:
    the reduction chain is applied (a compilation) exactly once."""
    monkeypatch.setenv("JAXSCP_CACHE_DIR", "off")  # compiled here, not loaded compiled
    engine = ScpEngine(paper.scenario, paper.scp)
    seg = nominal_segment(paper.scenario)
    first = engine.solve(seg)
    sub = engine.subproblem(20, 0, True, True)
    param_prog = sub.problem._cache.param_prog
    assert param_prog is not None  # cvxpy cached the DPP program
    second = engine.solve(seg)
    assert first.converged and second.converged
    assert len(first.history) > 1
    assert engine.subproblem(20, 0, True, True) is sub
    assert len(engine._problems) == 1
    assert sub.problem._cache.param_prog is param_prog
    assert len(compilations) == 1 and compilations[0] is sub.problem
    # Re-solving from the same guess is deterministic: nothing leaks between solves.
    np.testing.assert_allclose(second.trajectory.x, first.trajectory.x, atol=1e-9)
    np.testing.assert_allclose(second.trajectory.u, first.trajectory.u, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# The nominal.


def test_nominal_is_feasible_and_collision_free(paper, nominal):
    assert_feasible_nominal(paper.scenario, nominal)


def test_nominal_stays_in_the_plane(paper, nominal):
    """studies/paper.toml pins z and vz to 0 through the state box."""
    assert np.max(np.abs(np.asarray(nominal.x)[:, [2, 5]])) <= 1e-7


@pytest.fixture(scope="module")
def nominal_result(paper):
    return ScpEngine(paper.scenario, paper.scp).solve(nominal_segment(paper.scenario))


def test_nominal_history_satisfies_the_stated_convergence_test(paper, nominal_result):
    result = nominal_result
    cfg, h = paper.scp, result.history
    assert result.converged and 1 < len(h) < cfg.max_iterations
    assert [it.iteration for it in h] == list(range(1, len(h) + 1))
    assert all(it.status in ("optimal", "optimal_inaccurate") for it in h)
    last = h[-1]
    assert last.virtual_control <= cfg.tol_virtual
    rel = abs(h[-2].fuel - last.fuel) / abs(last.fuel)
    assert last.step <= cfg.tol_step or rel <= cfg.tol_cost
    # The stated test had not held before the last iteration.
    for i in range(1, len(h) - 1):
        rel_i = abs(h[i - 1].fuel - h[i].fuel) / abs(h[i].fuel)
        assert h[i].virtual_control > cfg.tol_virtual or (
            h[i].step > cfg.tol_step and rel_i > cfg.tol_cost
        )
    # The recorded fuel is the thesis's sum_{k<N} ||u_k|| of the returned trajectory.
    u = np.asarray(result.trajectory.u)
    assert last.fuel == pytest.approx(sum(np.linalg.norm(uk) for uk in u[:-1]), rel=1e-9)
    frame = result.history_frame()
    assert list(frame.columns) == [
        "iteration",
        "cost",
        "fuel",
        "step",
        "virtual_control",
        "status",
        "solve_s",
    ]
    assert len(frame) == len(h)


def test_subproblem_without_intermediate_points(paper):
    cfg = dataclasses.replace(paper.scp, points_per_interval=0)
    sub = ConvexSubproblem(paper.scenario, cfg, 20, 0, True, True, "hard")
    assert sub.problem.is_dcp(dpp=True)
    assert sub.n_points == paper.scenario.n_intervals + 1


ECOS_BARRIER_FAILS = pytest.mark.xfail(
    strict=True,
    reason="with studies/paper.toml's weights (w_trust 0.01) ECOS raises SolverError on the "
    "barrier linearisation's 6th subproblem (the 5th returned optimal_inaccurate); Clarabel "
    "solves the same sequence",
)


@pytest.mark.parametrize(
    "overrides",
    [
        {"obstacle_linearization": "barrier"},
        {"solver": "ECOS"},
        pytest.param(
            {"solver": "ECOS", "obstacle_linearization": "barrier"}, marks=ECOS_BARRIER_FAILS
        ),
    ],
)
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_barrier_and_ecos_give_feasible_collision_free_nominal(paper, overrides):
    cfg = dataclasses.replace(paper.scp, **overrides)
    result = ScpEngine(paper.scenario, cfg).solve(nominal_segment(paper.scenario))
    assert result.converged, result.message
    assert_feasible_nominal(paper.scenario, result.trajectory)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_thrust_magnitude_and_tilt_limits_hold(paper, nominal):
    """Limits tighter than the free nominal's maximum thrust and tilt."""
    u_free = np.asarray(nominal.u)
    norm_free = np.linalg.norm(u_free, axis=1)
    tilt_free = np.degrees(np.arccos(u_free[:, 2] / norm_free))
    hover = float(np.linalg.norm(paper.scenario.hover_force))
    thrust_max = hover + 0.9 * (norm_free.max() - hover)
    tilt_max = 0.7 * tilt_free.max()
    assert norm_free.max() > thrust_max > hover and tilt_max > 1.0
    scen = dataclasses.replace(paper.scenario, thrust_max=thrust_max, tilt_max_deg=tilt_max)
    result = ScpEngine(scen, paper.scp).solve(nominal_segment(scen))
    assert result.converged, result.message
    assert_feasible_nominal(scen, result.trajectory)
    u = np.asarray(result.trajectory.u)
    norms = np.linalg.norm(u, axis=1)
    assert norms.max() <= thrust_max + 1e-6
    assert np.degrees(np.arccos(u[:, 2] / norms)).max() <= tilt_max + 1e-5


# ----------------------------------------------------------------------------------------------
# Obstacle linearisation.


@pytest.mark.parametrize("linearization", ["signed_distance", "barrier"])
@pytest.mark.parametrize(
    ("direction", "expected"),
    [
        ((0.0, 1.0, 0.0), (0.0, 1.0, 0.0)),
        ((0.0, -1.0, 0.0), (0.0, -1.0, 0.0)),
        ((1.0, 1.0, 0.0), (0.0, 1.0, 0.0)),  # the component along the path is removed
        ((2.0, 0.0, 0.0), None),  # along the path: any unit direction orthogonal to it
    ],
)
def test_degenerate_tie_break_at_obstacle_centre(paper, linearization, direction, expected):
    scen = paper.scenario
    cfg = dataclasses.replace(
        paper.scp, tie_break_direction=direction, obstacle_linearization=linearization
    )
    seg = nominal_segment(scen)
    guess = straight_line(seg, scen)
    center = np.asarray(scen.obstacles[1].center)
    np.testing.assert_array_equal(guess.x[10, :3], center)  # the thesis's degenerate guess
    sub = ConvexSubproblem(scen, cfg, scen.n_intervals, 0, True, True, "hard")
    sub.load(sub.lower(seg, guess))
    a, b = sub.obs_a[1].value[10], sub.obs_b[1].value[10]
    assert np.all(np.isfinite(a)) and np.isfinite(b)
    n = a / np.linalg.norm(a)
    path = np.asarray(scen.x_final[:3]) - np.asarray(scen.x_init[:3])
    assert abs(n @ path) <= 1e-12 * np.linalg.norm(path)
    if expected is not None:
        np.testing.assert_allclose(n, expected, atol=1e-12)
    # The row a.p >= b is the tangent plane of the inflated sphere: it excludes the centre and
    # is tight at centre + R n.
    R = scen.obstacles[1].radius + cfg.clearance_buffer
    assert a @ center - b < -0.5
    assert a @ (center + R * n) - b == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("linearization", ["signed_distance", "barrier"])
def test_linearisation_rows_match_the_constraint_function(paper, nominal, linearization):
    """At the reference (here the nominal), every row, nodes and intermediate points, evaluates
    to the linearised function itself: ||p - c|| / R - 1 (signed distance) or
    ||p - c||^2 / R^2 - 1 (barrier), with the positions computed here from the cubic."""
    scen = paper.scenario
    cfg = dataclasses.replace(paper.scp, obstacle_linearization=linearization)
    P, N = cfg.points_per_interval, scen.n_intervals
    sub = ConvexSubproblem(scen, cfg, N, 0, True, True, "hard")
    seg = nominal_segment(scen)
    sub.load(sub.lower(seg, nominal))
    taus = scen.dt * np.arange(1, P + 1) / (P + 1)
    inner = path_positions(scen, nominal.x, nominal.u, taus)  # (N, P, 3)
    points = np.vstack([np.asarray(nominal.x)[:, :3], inner.transpose(1, 0, 2).reshape(-1, 3)])
    g = np.asarray(scen.gravity)
    offsets = np.vstack([np.zeros((N + 1, 3)), np.repeat(g * taus[:, None] ** 2 / 2, N, axis=0)])
    for j, sphere in enumerate(scen.obstacles):
        a, b = sub.obs_a[j].value, sub.obs_b[j].value
        assert a.shape == (N + 1 + N * P, 3)
        R = sphere.radius + cfg.clearance_buffer
        dist = np.linalg.norm(points - np.asarray(sphere.center), axis=1)
        expected = dist / R - 1 if linearization == "signed_distance" else dist**2 / R**2 - 1
        # The cvxpy row is a . (p - offset) >= b - nu.
        lhs = np.sum(a * (points - offsets), axis=1) - b
        np.testing.assert_allclose(lhs, expected, atol=1e-9)


def test_tie_break_direction_chooses_the_side_of_obstacle_2(paper):
    """From the straight line through obstacle 2's centre, the side the nominal passes on is the
    configured tie-break direction."""
    scen, center = paper.scenario, np.asarray(paper.scenario.obstacles[1].center)
    for sign in (1.0, -1.0):
        cfg = dataclasses.replace(paper.scp, tie_break_direction=(0.0, sign, 0.0))
        result = ScpEngine(scen, cfg).solve(nominal_segment(scen))
        assert result.converged, result.message
        assert_feasible_nominal(scen, result.trajectory)
        x = np.asarray(result.trajectory.x)
        k = int(np.argmin(np.abs(x[:, 0] - center[0])))
        assert sign * (x[k, 1] - center[1]) > 0.5


# ----------------------------------------------------------------------------------------------
# Failures and the stopping test.


def test_solver_failure_reports_status_and_iteration(paper, monkeypatch):
    original = ConvexSubproblem.solve
    calls = []

    def failing_third(self):
        calls.append(1)
        if len(calls) == 3:
            return "infeasible", 0.0
        return original(self)

    monkeypatch.setattr(ConvexSubproblem, "solve", failing_third)
    result = ScpEngine(paper.scenario, paper.scp).solve(nominal_segment(paper.scenario))
    assert result.status == "solver_failed" and not result.converged
    assert result.trajectory is None
    assert len(result.history) == 3 and result.history[-1].status == "infeasible"
    assert "infeasible" in result.message and "iteration 3" in result.message
    with pytest.raises(ScpError, match="iteration 3.*infeasible"):
        result.raise_for_status()


def test_really_infeasible_subproblem_is_reported(paper):
    """A fixed first control outside the control box makes the first subproblem infeasible."""
    seg = dataclasses.replace(nominal_segment(paper.scenario), u_init=np.array([100.0, 0, 0]))
    result = ScpEngine(paper.scenario, paper.scp).solve(seg)
    assert result.status == "solver_failed"
    assert "iteration 1" in result.message and "infeasible" in result.message


def test_solver_exception_becomes_a_status(paper, monkeypatch):
    def boom(self, *args, **kwargs):
        raise cp.SolverError("solver crashed\nsecond line")

    sub = ConvexSubproblem(paper.scenario, paper.scp, 20, 0, True, True, "hard")
    monkeypatch.setattr(cp.Problem, "solve", boom)
    status, seconds = sub.solve()
    assert status.startswith("solver_error") and "crashed" in status and "\n" not in status
    assert seconds >= 0


def test_iteration_limit_is_not_convergence(paper):
    cfg = dataclasses.replace(paper.scp, max_iterations=2)
    result = ScpEngine(paper.scenario, cfg).solve(nominal_segment(paper.scenario))
    assert result.status == "max_iterations" and not result.converged
    assert len(result.history) == 2
    with pytest.raises(ScpError, match="2 iterations"):
        result.raise_for_status()


def _it(i, fuel, step, virtual):
    return ScpIteration(
        iteration=i,
        cost=0.0,
        fuel=fuel,
        step=step,
        virtual_control=virtual,
        status="optimal",
        solve_s=0.0,
    )


def test_convergence_test_by_hand(paper):
    cfg = dataclasses.replace(paper.scp, tol_step=1e-3, tol_cost=1e-5, tol_virtual=1e-6)
    assert converged([_it(1, 200.0, 5e-4, 0.0)], cfg)  # small step
    assert not converged([_it(1, 200.0, 5e-4, 1e-3)], cfg)  # virtual control too large
    assert not converged([_it(1, 200.0, 0.5, 0.0)], cfg)  # big step, no previous fuel
    assert converged([_it(1, 200.0, 0.5, 0.0), _it(2, 200.001, 0.5, 0.0)], cfg)  # 5e-6 change
    assert not converged([_it(1, 200.0, 0.5, 0.0), _it(2, 200.01, 0.5, 0.0)], cfg)  # 5e-5
    assert not converged([_it(1, 200.0, 0.5, 0.0), _it(2, 200.0, 0.5, 2e-6)], cfg)


# ----------------------------------------------------------------------------------------------
# The exact terminal penalty (receding-horizon re-solves).


def test_exact_terminal_penalty_equals_the_hard_terminal_where_that_is_feasible(paper, nominal):
    """Exact-penalty theory: with a weight above the goal's multipliers the l1 penalty's optimum
    is the hard-terminal optimum. One subproblem about the nominal's last 4 intervals, from the
    nominal's own state and force (feasible), both ways."""
    k = paper.scenario.n_intervals - 4
    engine = ScpEngine(paper.scenario, paper.scp)
    tail = Trajectory(x=nominal.x[k:], u=nominal.u[k:], t=nominal.t[k:])
    plans = {}
    for terminal in ("hard", "exact"):
        segment = Segment(
            x_init=np.asarray(nominal.x[k]),
            x_final=np.asarray(paper.scenario.x_final, dtype=float),
            n_intervals=4,
            t0=float(nominal.t[k]),
            u_init=np.asarray(nominal.u[k]),
            u_final=np.asarray(paper.scenario.u_final),
            terminal=terminal,
        )
        result = engine.solve_once(segment, tail)
        assert result.ok, result.message
        plans[terminal] = result.trajectory
    np.testing.assert_allclose(plans["exact"].x, plans["hard"].x, atol=1e-6)
    np.testing.assert_allclose(plans["exact"].u, plans["hard"].u, atol=1e-6)
    np.testing.assert_allclose(plans["exact"].x[-1], paper.scenario.x_final, atol=1e-7)


def test_exact_terminal_penalty_keeps_the_dynamics_where_the_goal_is_unreachable(paper, nominal):
    """One interval left, both forces fixed, the state 0.4 m off the plan in y: no force is free,
    so the goal is out of reach. The hard goal needs virtual control; the exact penalty flies
    the fixed ramp exactly (zero virtual control) and misses the goal by the 0.4 m offset."""
    scen = paper.scenario
    k = scen.n_intervals - 1
    x = np.asarray(nominal.x[k], dtype=float) + np.array([0.0, 0.4, 0.0, 0.0, 0.0, 0.0])
    engine = ScpEngine(scen, paper.scp)
    out = {}
    for terminal in ("hard", "exact"):
        segment = Segment(
            x_init=x,
            x_final=np.asarray(scen.x_final, dtype=float),
            n_intervals=1,
            t0=float(nominal.t[k]),
            u_init=np.asarray(nominal.u[k]),
            u_final=np.asarray(scen.u_final),
            terminal=terminal,
        )
        out[terminal] = engine.solve(segment)
    assert out["hard"].status == "virtual_control"
    exact = out["exact"]
    assert exact.converged, exact.message
    assert exact.history[-1].virtual_control <= paper.scp.tol_virtual
    A, B_minus, B_plus, z = exact_foh(scen)  # the fixed ramp, propagated exactly
    x1 = A @ x + B_minus @ nominal.u[k] + B_plus @ np.asarray(scen.u_final) + z
    np.testing.assert_allclose(exact.trajectory.x[-1], x1, atol=1e-6)
    assert abs(exact.trajectory.x[-1, 1] - scen.x_final[1]) == pytest.approx(0.4, abs=2e-3)
