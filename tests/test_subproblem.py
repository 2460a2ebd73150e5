"""The lowered subproblem: one set of arrays sets the cvxpy Parameters and builds the batched
solver's QpData, and both backends find the same optimum from it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp.batched import qp
from jaxscp.dynamics import NX
from jaxscp.scp import ConvexSubproblem, HalfSpace, ScpEngine, Segment
from jaxscp.subproblem import form, lower
from jaxscp.trajectory import Trajectory

COLD = qp.AdmmSettings(iterations=400)  # a cold start needs more
H, J, P = 2, 3, 4  # intervals, spheres, inner points per interval


@pytest.fixture(scope="module")
def case(paper, nominal):
    """A tracking subproblem at node 6 over H intervals, from a state off the nominal."""
    k = 6
    x, u, t = (np.asarray(a) for a in (nominal.x, nominal.u, nominal.t))
    ref = Trajectory(x=x[k : k + H + 1], u=u[k : k + H + 1], t=t[k : k + H + 1])
    x_obs = x[k] + np.array([0.05, -0.2, 0.0, 0.1, -0.05, 0.0])  # z, vz pinned at 0
    u_prev = u[k] + np.array([0.3, -0.2, 0.0])
    segment = Segment(
        x_init=x_obs,
        x_final=x[k + H],
        n_intervals=H,
        t0=float(t[k]),
        radius_margin=1.0,
        terminal="soft",
        u_init=u_prev,
    )
    return paper.scenario, paper.scp, segment, ref


def test_parameters_are_the_lowered_arrays(case):
    scenario, config, segment, ref = case
    sub = ScpEngine(scenario, config).subproblem_for(segment)
    data = sub.lower(segment, ref)
    sub.load(data)
    for param, value in [
        (sub.x_ref, data.x_ref),
        (sub.u_ref, data.u_ref),
        (sub.x_init, segment.x_init),
        (sub.x_final, segment.x_final),
        (sub.u_init, segment.u_init),
        (sub.z, data.z),
    ]:
        np.testing.assert_array_equal(param.value, value)
    np.testing.assert_array_equal(data.z, np.tile(data.form.z_gravity, (H, 1)))
    rows = data.obstacles
    assert rows.a.shape == (J, sub.n_points, 3) == (J, H + 1 + P * H, 3)
    for j, (a, b) in enumerate(zip(sub.obs_a, sub.obs_b)):
        np.testing.assert_array_equal(a.value, rows.a[j])
        # the positions' constant parts moved to the right-hand side
        np.testing.assert_array_equal(b.value, rows.b[j] - np.sum(rows.a[j] * data.offsets, 1))
    # The offsets are gravity's part of the inner positions: g tau^2 / 2.
    g = np.asarray(scenario.gravity)
    inner = np.repeat(0.5 * g * data.form.taus[:, None] ** 2, H, axis=0)
    np.testing.assert_allclose(data.offsets[H + 1 :], inner, atol=1e-15)
    np.testing.assert_array_equal(data.offsets[: H + 1], 0.0)


def test_lowered_data_drives_both_backends_to_one_optimum(case):
    """cvxpy (Clarabel) with its Parameters set from the lowered data, and the ADMM solver on
    the QpData node_layout packs from the same data: the same states and forces."""
    scenario, config, segment, ref = case
    sub = ScpEngine(scenario, config).subproblem_for(segment)
    data = sub.lower(segment, ref)
    sub.load(data)
    status, _ = sub.solve()
    assert status == "optimal"
    assert sub.problem.value > 1.5 * np.sum(np.linalg.norm(sub.U.value[:-1], axis=1))  # slack
    problems = qp.stack_layouts([qp.node_layout(data, H, COLD)], COLD)
    node = jax.tree_util.tree_map(lambda a: a[0], problems)
    theta = jnp.concatenate([jnp.asarray(segment.x_init), jnp.asarray(segment.u_init)])
    solve = jax.jit(qp.solve, static_argnums=3)
    sol = solve(node, theta, qp.cold_state(node, theta), COLD)
    assert bool(sol.feasible) and bool(sol.converged)
    X, U = (np.asarray(a) for a in qp.unpack(node, sol.x, theta))
    np.testing.assert_allclose(X, sub.X.value, atol=1e-6)
    np.testing.assert_allclose(U, sub.U.value, atol=1e-6)
    # The QpData's obstacle rows are the lowered ones but node 0's (constant), solved or
    # checked at the solution (unbounded above, unlike the checked box rows): J (H + P H).
    n_checked = int(np.sum(np.asarray(node.chk_hi) >= qp.BIG))
    assert len(node.obs_b) + n_checked == J * (H + P * H)


def test_load_and_node_layout_refuse_other_structures(case, paper):
    scenario, config, segment, ref = case
    sub = ConvexSubproblem(scenario, config, H, 0, True, False, "hard")
    with pytest.raises(ValueError, match="another structure"):
        sub.load(sub.lower(segment, ref))  # soft terminal into a hard one
    other = lower(form(scenario, config, H), scenario, config, segment, ref)
    with pytest.raises(ValueError, match="another structure"):
        sub.load(other)  # another horizon's form
    walled = dataclasses.replace(segment, walls=(HalfSpace(normal=(0.0, 1.0, 0.0), offset=2.0),))
    data = lower(form(scenario, config, H), scenario, config, walled, ref)
    np.testing.assert_array_equal(data.wall_normal, [[0.0, 1.0, 0.0]])
    with pytest.raises(NotImplementedError, match="walls"):
        qp.node_layout(data, H, COLD)
    default = dataclasses.replace(segment, terminal=None)
    hard = lower(form(scenario, config, H), scenario, config, default, ref)
    assert hard.terminal == paper.scp.terminal == "hard"
    with pytest.raises(ValueError, match="soft terminal"):
        qp.node_layout(hard, H, COLD)


def test_z_offset_enters_the_dynamics_and_the_inner_positions(case):
    """An interval's extra affine term shifts its dynamics and its inner positions by
    tau / dt of it (the WARC correction's convention)."""
    scenario, config, segment, ref = case
    f = form(scenario, config, H)
    dz = np.full((H, NX), 0.01)
    base = lower(f, scenario, config, segment, ref)
    moved = lower(f, scenario, config, dataclasses.replace(segment, z_offset=dz), ref)
    np.testing.assert_allclose(moved.z - base.z, dz, atol=1e-15)
    frac = np.repeat(f.taus / scenario.dt, H)[:, None]
    shift = frac * np.full(3, 0.01)
    np.testing.assert_allclose(moved.offsets[H + 1 :] - base.offsets[H + 1 :], shift, atol=1e-15)
    np.testing.assert_allclose(moved.p_ref[H + 1 :] - base.p_ref[H + 1 :], shift, atol=1e-14)
