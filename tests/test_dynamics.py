"""Exact discretisation: closed forms, an independent matrix exponential, DOP853, solve_ivp."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from jaxscp.config import Scenario
from jaxscp.dynamics import (
    dense_states,
    foh_map,
    foh_map_numerical,
    intra_interval_maps,
    zoh_map,
)

I3 = np.eye(3)
Z3 = np.zeros((3, 3))
GRAVITY = np.array([0.3, -0.2, -9.81])  # a tilted gravity exercises every axis


def scenario(mass: float = 1.7, dt: float = 0.37, channel: str = "drift", n: int = 5):
    """A small obstacle-free scenario; values differ from the paper's to catch hard-coding."""
    return Scenario(
        mass=mass,
        gravity=tuple(GRAVITY),
        x_init=(0.0,) * 6,
        x_final=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        n_intervals=n,
        dt=dt,
        u_min=(-30.0, -30.0, -30.0),
        u_max=(30.0, 30.0, 30.0),
        x_min=(-100.0,) * 6,
        x_max=(100.0,) * 6,
        wind_channel=channel,
    )


def blocks(top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    return np.vstack([top, bottom])


def closed_form_foh(m: float, tau: float, ramp: float, g: np.ndarray, channel: str):
    """FOH map over [0, tau] with u(s) = u0 + (u1 - u0) s / ramp, integrated by hand:
    v(tau) = v0 + (u0 tau + (u1 - u0) tau^2 / (2 ramp)) / m + g tau,
    p(tau) = p0 + v0 tau + (u0 tau^2 / 2 + (u1 - u0) tau^3 / (6 ramp)) / m + g tau^2 / 2."""
    A = np.block([[I3, tau * I3], [Z3, I3]])
    b_plus_p, b_plus_v = tau**3 / (6 * ramp * m), tau**2 / (2 * ramp * m)
    b_minus_p, b_minus_v = tau**2 / (2 * m) - b_plus_p, tau / m - b_plus_v
    B_minus = blocks(b_minus_p * I3, b_minus_v * I3)
    B_plus = blocks(b_plus_p * I3, b_plus_v * I3)
    z = np.concatenate([g * tau**2 / 2, g * tau])
    if channel == "drift":  # p' = v + w
        E = blocks(tau * I3, Z3)
    else:  # v' = u/m + g + w
        E = blocks(tau**2 / 2 * I3, tau * I3)
    return A, B_minus, B_plus, z, E


def expm_foh(m: float, tau: float, g: np.ndarray, channel: str):
    """FOH map from one matrix exponential of an augmented system built here, independently of
    the package: y = [x (6), u (3), du (3), w (3), 1], u' = du, with du = (u1 - u0) / tau."""
    n = 16
    M = np.zeros((n, n))
    M[0:3, 3:6] = I3  # p' = v
    M[3:6, 6:9] = I3 / m  # v' = u/m
    M[3:6, 15] = g  # + g
    M[6:9, 9:12] = I3  # u' = du
    if channel == "drift":
        M[0:3, 12:15] = I3
    else:
        M[3:6, 12:15] = I3
    F = scipy.linalg.expm(M * tau)[:6]
    A, G_u, G_du, E, z = F[:, :6], F[:, 6:9], F[:, 9:12], F[:, 12:15], F[:, 15]
    # u0 * G_u + (u1 - u0) / tau * G_du
    return A, G_u - G_du / tau, G_du / tau, z, E


@pytest.mark.parametrize("channel", ["drift", "force"])
@pytest.mark.parametrize(("mass", "dt"), [(1.0, 0.4), (1.7, 0.37), (0.45, 1.3)])
def test_foh_map_matches_closed_form_and_independent_expm(channel, mass, dt):
    m = foh_map(scenario(mass=mass, dt=dt, channel=channel))
    for ref in (
        closed_form_foh(mass, dt, dt, GRAVITY, channel),
        expm_foh(mass, dt, GRAVITY, channel),
    ):
        A, B_minus, B_plus, z, E = ref
        np.testing.assert_allclose(m.A, A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.B_minus, B_minus, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.B_plus, B_plus, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.z, z, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.E, E, rtol=0, atol=1e-12)


def test_foh_map_paper_values_by_hand():
    """The double integrator with m = 1, dt = 0.4: B- = [dt^2/3; dt/2], B+ = [dt^2/6; dt/2]."""
    m = foh_map(scenario(mass=1.0, dt=0.4))
    np.testing.assert_allclose(m.B_minus[:3], 0.16 / 3 * I3, atol=1e-14)
    np.testing.assert_allclose(m.B_minus[3:], 0.2 * I3, atol=1e-14)
    np.testing.assert_allclose(m.B_plus[:3], 0.16 / 6 * I3, atol=1e-14)
    np.testing.assert_allclose(m.B_plus[3:], 0.2 * I3, atol=1e-14)
    np.testing.assert_allclose(m.E, blocks(0.4 * I3, Z3), atol=1e-14)  # 0.4 m per node at 1 m/s


@pytest.mark.parametrize("channel", ["drift", "force"])
@pytest.mark.parametrize(("mass", "dt"), [(1.0, 0.4), (1.7, 0.37)])
def test_zoh_map_matches_closed_form(channel, mass, dt):
    z = zoh_map(scenario(mass=mass, dt=dt, channel=channel))
    A = np.block([[I3, dt * I3], [Z3, I3]])
    B = blocks(dt**2 / (2 * mass) * I3, dt / mass * I3)
    np.testing.assert_allclose(z.A, A, atol=1e-12)
    np.testing.assert_allclose(z.B, B, atol=1e-12)
    np.testing.assert_allclose(z.z, np.concatenate([GRAVITY * dt**2 / 2, GRAVITY * dt]), atol=1e-12)
    E = blocks(dt * I3, Z3) if channel == "drift" else blocks(dt**2 / 2 * I3, dt * I3)
    np.testing.assert_allclose(z.E, E, atol=1e-12)


@pytest.mark.parametrize("channel", ["drift", "force"])
def test_zoh_map_matches_independent_expm(channel):
    mass, dt = 1.3, 0.52
    # Van Loan for a constant input: expm([[A_c, [B_c, g, E_c]], [0, 0]] dt).
    M = np.zeros((13, 13))
    M[0:3, 3:6] = I3
    M[3:6, 6:9] = I3 / mass
    M[3:6, 9] = GRAVITY
    M[(0 if channel == "drift" else 3) + np.arange(3), 10:13] = I3
    F = scipy.linalg.expm(M * dt)[:6]
    z = zoh_map(scenario(mass=mass, dt=dt, channel=channel))
    np.testing.assert_allclose(z.A, F[:, :6], atol=1e-12)
    np.testing.assert_allclose(z.B, F[:, 6:9], atol=1e-12)
    np.testing.assert_allclose(z.z, F[:, 9], atol=1e-12)
    np.testing.assert_allclose(z.E, F[:, 10:13], atol=1e-12)


@pytest.mark.parametrize("channel", ["drift", "force"])
def test_foh_map_agrees_with_dop853_variational_path(channel):
    scen = scenario(mass=1.7, dt=0.37, channel=channel)
    exact, numeric = foh_map(scen), foh_map_numerical(scen)
    for name in ("A", "B_minus", "B_plus", "z", "E"):
        np.testing.assert_allclose(
            getattr(numeric, name), getattr(exact, name), rtol=0, atol=1e-10, err_msg=name
        )


def test_foh_with_constant_control_equals_zoh():
    scen = scenario(mass=1.7, dt=0.37, channel="force")
    f, z = foh_map(scen), zoh_map(scen)
    np.testing.assert_allclose(f.B_minus + f.B_plus, z.B, atol=1e-13)
    np.testing.assert_allclose(f.z, z.z, atol=1e-13)


def fall_closed_form(p0, v0, t):
    t = np.asarray(t)[:, None]
    return p0 + v0 * t + GRAVITY * t**2 / 2, v0 + GRAVITY * t


def test_zero_control_free_fall_matches_closed_form():
    scen = scenario(mass=1.7, dt=0.37, n=12)
    p0, v0 = np.array([1.0, -2.0, 30.0]), np.array([0.5, 1.5, 4.0])
    f, z = foh_map(scen), zoh_map(scen)
    x_foh = [np.concatenate([p0, v0])]
    x_zoh = [x_foh[0]]
    for _ in range(scen.n_intervals):
        x_foh.append(f.A @ x_foh[-1] + f.z)
        x_zoh.append(z.A @ x_zoh[-1] + z.z)
    t = scen.dt * np.arange(scen.n_intervals + 1)
    p, v = fall_closed_form(p0, v0, t)
    for x in (np.array(x_foh), np.array(x_zoh)):
        np.testing.assert_allclose(x[:, :3], p, atol=1e-10)
        np.testing.assert_allclose(x[:, 3:], v, atol=1e-10)
    # Between nodes as well.
    td, states = dense_states(scen, np.array(x_foh), np.zeros((scen.n_intervals + 1, 3)), 23)
    p, v = fall_closed_form(p0, v0, td)
    np.testing.assert_allclose(states[:, :3], p, atol=1e-10)
    np.testing.assert_allclose(states[:, 3:], v, atol=1e-10)


@pytest.mark.parametrize("channel", ["drift", "force"])
def test_intra_interval_maps_match_closed_form(channel):
    mass, dt = 1.7, 0.37
    taus = dt * np.array([0.0, 0.1, 0.25, 0.5, 0.9, 1.0])
    m = intra_interval_maps(scenario(mass=mass, dt=dt, channel=channel), taus)
    assert m.A.shape == (6, 6, 6) and m.B_minus.shape == (6, 6, 3)
    for j, tau in enumerate(taus):
        A, B_minus, B_plus, z, E = closed_form_foh(mass, tau, dt, GRAVITY, channel)
        np.testing.assert_allclose(m.A[j], A, atol=1e-12)
        np.testing.assert_allclose(m.B_minus[j], B_minus, atol=1e-12)
        np.testing.assert_allclose(m.B_plus[j], B_plus, atol=1e-12)
        np.testing.assert_allclose(m.z[j], z, atol=1e-12)
        np.testing.assert_allclose(m.E[j], E, atol=1e-12)
    # At tau = 0 the state is x_k; at tau = dt the full-interval map.
    np.testing.assert_allclose(m.A[0], np.eye(6), atol=1e-15)
    np.testing.assert_allclose(m.B_minus[0], 0.0, atol=1e-15)
    full = foh_map(scenario(mass=mass, dt=dt, channel=channel))
    np.testing.assert_allclose(m.B_plus[-1], full.B_plus, atol=1e-13)


def foh_rhs(scen: Scenario, u: np.ndarray, wind: np.ndarray):
    """The continuous ODE under the FOH control through the nodes u (K, 3), with a constant
    wind in the scenario's channel."""
    g, m, dt = np.asarray(scen.gravity), scen.mass, scen.dt
    N = u.shape[0] - 1

    def rhs(t, x):
        k = min(int(t // dt), N - 1)
        s = t / dt - k
        uk = (1 - s) * u[k] + s * u[k + 1]
        dp, dv = x[3:].copy(), uk / m + g
        if scen.wind_channel == "drift":
            dp = dp + wind
        else:
            dv = dv + wind
        return np.concatenate([dp, dv])

    return rhs


def integrate(scen, x0, u, wind, t_eval):
    """Fine integration interval by interval (so the kinks of u are break points)."""
    rhs = foh_rhs(scen, u, wind)
    out, x = [], np.asarray(x0, dtype=float)
    nodes = [x]
    for k in range(u.shape[0] - 1):
        t0, t1 = k * scen.dt, (k + 1) * scen.dt
        inside = t_eval[(t_eval >= t0) & (t_eval < t1)]
        sol = scipy.integrate.solve_ivp(
            rhs, (t0, t1), x, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True
        )
        out.extend(sol.sol(t) for t in inside)
        x = sol.y[:, -1]
        nodes.append(x)
    return np.array(nodes), np.array(out)


def test_dense_states_match_fine_integration(rng):
    scen = scenario(mass=1.7, dt=0.37, n=6)
    K = scen.n_intervals + 1
    u = rng.uniform(-15, 15, size=(K, 3))
    x0 = rng.normal(size=6)
    P = 20
    t_dense = scen.dt * np.arange(scen.n_intervals * P) / P
    nodes, inside = integrate(scen, x0, u, np.zeros(3), t_dense)
    t, states = dense_states(scen, nodes, u, P)
    assert t.shape == (scen.n_intervals * P + 1,) and states.shape == (t.size, 6)
    np.testing.assert_allclose(t[:-1], t_dense, atol=1e-14)
    assert t[-1] == pytest.approx(scen.t_final)
    np.testing.assert_allclose(states[:-1], inside, atol=1e-9)
    np.testing.assert_allclose(states[-1], nodes[-1], atol=1e-12)
    # The exact node map reproduces the integration too.
    f = foh_map(scen)
    pred = nodes[:-1] @ f.A.T + u[:-1] @ f.B_minus.T + u[1:] @ f.B_plus.T + f.z
    np.testing.assert_allclose(pred, nodes[1:], atol=1e-9)


@pytest.mark.parametrize("channel", ["drift", "force"])
def test_wind_enters_maps_as_the_ode_says(channel, rng):
    scen = scenario(mass=1.7, dt=0.37, channel=channel, n=1)
    u = rng.uniform(-15, 15, size=(2, 3))
    x0, wind = rng.normal(size=6), np.array([0.7, -1.1, 0.4])
    taus = scen.dt * np.array([0.2, 0.55, 0.8])
    nodes, inside = integrate(scen, x0, u, wind, taus)
    f = foh_map(scen)
    pred = f.A @ x0 + f.B_minus @ u[0] + f.B_plus @ u[1] + f.z + f.E @ wind
    np.testing.assert_allclose(pred, nodes[1], atol=1e-9)
    m = intra_interval_maps(scen, taus)
    for j in range(taus.size):
        pred = m.A[j] @ x0 + m.B_minus[j] @ u[0] + m.B_plus[j] @ u[1] + m.z[j] + m.E[j] @ wind
        np.testing.assert_allclose(pred, inside[j], atol=1e-9)
