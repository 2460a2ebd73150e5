"""Metrics against hand-computed values and closed forms."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp.metrics import (
    clearance,
    flight_metrics,
    fuel,
    fuel_integral,
    node_violation,
    plan_metrics,
)

CENTERS = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
RADII = np.array([2.0, 1.0])


def test_node_violation_by_hand():
    p = np.array(
        [
            [1.0, 0.0, 0.0],  # 1 m inside sphere 0 (d = 1, R = 2), 2 m outside sphere 1
            [0.0, 0.5, 0.0],  # 1.5 m inside sphere 0
            [0.0, 0.0, 3.0],  # outside both
            [4.0, 0.0, 0.6],  # 0.4 m inside sphere 1
            [2.5, 0.0, 0.0],  # 0.5 m outside both
            [3.0, 4.0, 0.0],  # far
        ]
    )
    assert float(node_violation(p, CENTERS, RADII)) == pytest.approx(1.0 + 1.5 + 0.4, abs=1e-12)
    # Inside two overlapping spheres at once counts both: 0.5 m and 1.5 m deep.
    centers = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    both = np.array([[0.5, 0.0, 0.0]])
    assert float(node_violation(both, centers, np.array([1.0, 2.0]))) == pytest.approx(0.5 + 1.5)
    assert float(node_violation(np.zeros((0, 3)), CENTERS, RADII)) == 0.0
    assert float(node_violation(p, np.zeros((0, 3)), np.zeros(0))) == 0.0


def test_fuel_by_hand():
    u = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 9.81], [1.0, 2.0, 2.0], [-2.0, -3.0, -6.0]])
    assert float(fuel(u)) == pytest.approx(5.0 + 9.81 + 3.0 + 7.0, abs=1e-12)
    batch = np.stack([u, 2 * u])
    np.testing.assert_allclose(fuel(batch), [24.81, 49.62], atol=1e-12)


def test_fuel_integral_of_a_constant():
    dt, N = 0.4, 20
    u = np.tile([0.0, 0.0, 9.81], (N, 1))
    assert float(fuel_integral(u, u, dt)) == pytest.approx(9.81 * 8.0, rel=1e-13)


def test_fuel_integral_of_a_ramp_along_one_direction():
    """||u|| = 5 ((1 - s) a + s b) with a, b > 0: integral dt 5 (a + b) / 2 per interval."""
    d = np.array([3.0, 4.0, 0.0])
    a, b = np.array([1.0, 2.0, 0.5]), np.array([3.0, 0.25, 0.5])
    u0, u1 = a[:, None] * d, b[:, None] * d
    dt = 0.37
    expected = dt * 5.0 * np.sum((a + b) / 2)
    assert float(fuel_integral(u0, u1, dt)) == pytest.approx(expected, rel=1e-13)


def test_fuel_integral_of_a_turning_ramp():
    """u(s) = (1 - s) e_x + s e_y: int_0^1 sqrt(2 s^2 - 2 s + 1) ds
    = 1/2 + sqrt(2)/4 ln(1 + sqrt 2). The norm is not linear here; eight Gauss points get it
    to ~1e-6."""
    expected = 0.5 + math.sqrt(2) / 4 * math.log(1 + math.sqrt(2))
    u0, u1 = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]])
    assert float(fuel_integral(u0, u1, 1.0)) == pytest.approx(expected, rel=1e-5)
    # Near hover the lateral part is small and the quadrature essentially exact.
    h = np.array([[0.0, 0.0, 9.81]])
    u0, u1 = h + [[1.0, 0.0, 0.0]], h + [[0.0, 1.0, 0.0]]
    s = np.linspace(0, 1, 200001)
    f = np.linalg.norm((1 - s)[:, None] * u0 + s[:, None] * u1, axis=1)
    trapezoid = float(np.sum((f[1:] + f[:-1]) / 2) * (s[1] - s[0]))
    assert float(fuel_integral(u0, u1, 1.0)) == pytest.approx(trapezoid, rel=1e-9)


def test_clearance_by_hand():
    p = np.array([[0.0, 3.0, 0.0], [4.0, 0.0, 0.25], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # sphere 0: 3-2 = 1, sphere 1: 5-1 = 4  -> 1
    # sphere 1: 0.25-1 = -0.75             -> -0.75
    # sphere 0: 1-2 = -1                    -> -1
    # sphere 0: 0 ; sphere 1: 2-1 = 1       -> 0
    np.testing.assert_allclose(clearance(p, CENTERS, RADII), [1.0, -0.75, -1.0, 0.0], atol=1e-12)
    assert clearance(p.reshape(2, 2, 3), CENTERS, RADII).shape == (2, 2)
    assert np.all(np.isinf(clearance(p, np.zeros((0, 3)), np.zeros(0))))


def test_flight_metrics_by_hand():
    x = np.zeros((3, 6))
    x[:, 0] = [-3.0, 2.5, 5.0]
    x[-1, 3] = 0.3
    x_final = np.array([5.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    u_start = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    u_end = np.array([[0.0, 0.0, 2.0], [0.0, 6.0, 8.0]])
    path = np.vstack([x[:, :3], [[4.0, 0.0, 0.5]]])  # one path point 0.5 m inside sphere 1
    m = flight_metrics(
        jnp.asarray(x),
        jnp.asarray(u_start),
        jnp.asarray(u_end),
        jnp.asarray(path),
        CENTERS,
        RADII,
        jnp.asarray(x_final),
        0.5,
    )
    assert float(m.fuel) == pytest.approx(5.0 + 2.0)
    # node clearances: -3 -> 1 (sphere 0); 2.5 -> 0.5 (sphere 0: 0.5, sphere 1: 0.5); 5 -> 0
    assert float(m.min_clearance_node) == pytest.approx(0.0, abs=1e-12)
    assert float(m.min_clearance_path) == pytest.approx(-0.5)
    assert bool(m.collided)
    assert float(m.node_violation) == pytest.approx(0.0, abs=1e-12)
    assert float(m.terminal_error) == pytest.approx(math.hypot(0.3, 0.4))
    assert float(m.max_thrust) == pytest.approx(10.0)
    d = m.to_dict()
    assert d["collided"] is True and d["fuel"] == pytest.approx(7.0)


def test_flight_metrics_vmap():
    x = np.zeros((2, 4, 6))
    x[1, :, 0] = 10.0
    u = np.ones((2, 3, 3))
    path = x[..., :3]
    m = jax.vmap(lambda a, b, c: flight_metrics(a, b, b, c, CENTERS, RADII, np.zeros(6), 0.4))(
        jnp.asarray(x), jnp.asarray(u), jnp.asarray(path)
    )
    np.testing.assert_array_equal(np.asarray(m.collided), [True, False])
    np.testing.assert_allclose(m.fuel, [3 * math.sqrt(3)] * 2)
    assert len(m.to_dataframe()) == 2


def test_plan_metrics_of_the_nominal_by_independent_evaluation(paper, nominal):
    """Path clearance from the FOH cubic written here, at the same 20 points per interval."""
    scen = paper.scenario
    x, u = np.asarray(nominal.x), np.asarray(nominal.u)
    m = plan_metrics(scen, nominal)
    m_dt, dt, g = scen.mass, scen.dt, np.asarray(scen.gravity)
    taus = dt * np.arange(20) / 20
    t = taus[None, :, None]
    p = (
        x[:-1, None, :3]
        + x[:-1, None, 3:] * t
        + (u[:-1, None] * t**2 / 2 + (u[1:] - u[:-1])[:, None] * t**3 / (6 * dt)) / m_dt
        + g * t**2 / 2
    ).reshape(-1, 3)
    p = np.vstack([p, x[-1, :3]])
    d = np.linalg.norm(p[:, None] - scen.centers[None], axis=-1) - scen.radii
    assert float(m.min_clearance_path) == pytest.approx(d.min(), abs=1e-9)
    node_d = np.linalg.norm(x[:, None, :3] - scen.centers[None], axis=-1) - scen.radii
    assert float(m.min_clearance_node) == pytest.approx(node_d.min(), abs=1e-12)
    assert float(m.min_clearance_path) <= float(m.min_clearance_node)
    assert float(m.fuel) == pytest.approx(np.linalg.norm(u[:-1], axis=1).sum(), rel=1e-12)
    assert float(m.node_violation) == 0.0 and not bool(m.collided)
    assert float(m.terminal_error) == pytest.approx(
        np.linalg.norm(x[-1] - np.asarray(scen.x_final)), abs=1e-12
    )
    assert float(m.max_thrust) == pytest.approx(np.linalg.norm(u, axis=1).max(), rel=1e-12)
    # The integral fuel: fine trapezoid of ||u(t)|| over the ramps.
    s = np.linspace(0, 1, 4001)[:, None, None]
    norms = np.linalg.norm((1 - s) * u[None, :-1] + s * u[None, 1:], axis=-1)  # (S, N)
    trap = dt * np.sum((norms[1:] + norms[:-1]) / 2, axis=0).sum() * (1 / 4000)
    assert float(m.fuel_integral) == pytest.approx(trap, rel=1e-7)


def test_host_metrics_equal_the_jitted_ones(rng):
    """plan_metrics evaluates the same formulas with numpy: equal to rounding on random
    flights, with collisions and without, and with no obstacles at all."""
    from jaxscp.metrics import _metrics

    for k in range(20):
        x = rng.normal(size=(6, 6)) * 3
        u_start, u_end = rng.normal(size=(5, 3)) * 5, rng.normal(size=(5, 3)) * 5
        path = rng.normal(size=(41, 3)) * 3
        centers, radii = (CENTERS, RADII) if k % 5 else (np.zeros((0, 3)), np.zeros(0))
        args = (x, u_start, u_end, path, centers, radii, rng.normal(size=6), 0.4)
        host, jitted = _metrics(np, *args).to_dict(), flight_metrics(*args).to_dict()
        assert host.keys() == jitted.keys()
        for name, value in host.items():
            assert value == pytest.approx(jitted[name], rel=1e-14, abs=1e-14), name
