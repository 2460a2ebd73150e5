"""Exact discretisation of the point mass p' = v (+ w), v' = u/m + g (+ w) or, with linear
drag c, v' = u/m + g - (c/m)(v - w).

Continuous model: x' = A_c x + B_c u + g_aff + E w with x = [p, v]. The maps are computed from
the matrix exponential of an augmented system (Van Loan), so they are exact for first-order
hold (FOH) and zero-order hold (ZOH) controls and for wind held constant over the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.integrate
import scipy.linalg

from jaxscp.config import Scenario

NX = 6
NU = 3


def continuous_matrices(scenario: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_c (6,6), B_c (6,3), g_aff (6,)) of the continuous model; in the drag channel the
    velocity decays at c/m."""
    A = np.zeros((NX, NX))
    A[:3, 3:] = np.eye(3)
    if scenario.drag:
        A[3:, 3:] = -scenario.drag / scenario.mass * np.eye(3)
    B = np.zeros((NX, NU))
    B[3:, :] = np.eye(3) / scenario.mass
    g = np.concatenate([np.zeros(3), np.asarray(scenario.gravity, dtype=float)])
    return A, B, g


def wind_matrix(channel: str, drag_rate: float = 0.0) -> np.ndarray:
    """E (6,3): how wind w (m/s in `drift` and `drag`, m/s^2 in `force`) enters x';
    `drag_rate` c/m (1/s) in the drag channel, v' = ... - (c/m)(v - w)."""
    E = np.zeros((NX, 3))
    if channel == "drift":
        E[:3, :] = np.eye(3)
    elif channel == "force":
        E[3:, :] = np.eye(3)
    elif channel == "drag":
        E[3:, :] = drag_rate * np.eye(3)
    else:
        raise ValueError(f"wind channel must be 'drift', 'force' or 'drag', got {channel!r}")
    return E


def scenario_wind_matrix(scenario: Scenario) -> np.ndarray:
    """E (6,3) of the scenario's wind channel."""
    return wind_matrix(scenario.wind_channel, scenario.drag / scenario.mass)


@dataclass(frozen=True, kw_only=True)
class FohMap:
    """x(tau) = A x_k + B_minus u_k + B_plus u_{k+1} + z + E w, u ramping over `ramp` seconds."""

    A: np.ndarray  # (6, 6)
    B_minus: np.ndarray  # (6, 3), coefficient of the ramp's start control
    B_plus: np.ndarray  # (6, 3), coefficient of the ramp's end control
    z: np.ndarray  # (6,), gravity's contribution
    E: np.ndarray  # (6, 3), coefficient of a wind held constant over [0, tau]


@dataclass(frozen=True, kw_only=True)
class ZohMap:
    """x(tau) = A x_k + B u_k + z + E w for u and w held constant."""

    A: np.ndarray  # (6, 6)
    B: np.ndarray  # (6, 3)
    z: np.ndarray  # (6,)
    E: np.ndarray  # (6, 3)


def _van_loan(A: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Phi(tau), Gamma0 = int_0^tau Phi(tau-s) ds, Gamma1 = int_0^tau Phi(tau-s) s ds."""
    n = A.shape[0]
    M = np.zeros((3 * n, 3 * n))
    M[:n, :n] = A
    M[:n, n : 2 * n] = np.eye(n)
    M[n : 2 * n, 2 * n :] = np.eye(n)
    F = scipy.linalg.expm(M * tau)
    return F[:n, :n], F[:n, n : 2 * n], F[:n, 2 * n :]


def foh_map(scenario: Scenario, tau: float | None = None, ramp: float | None = None) -> FohMap:
    """Exact FOH map over [0, tau] (default dt), the control ramp spanning `ramp` (default tau)."""
    tau = scenario.dt if tau is None else float(tau)
    ramp = tau if ramp is None else float(ramp)
    A_c, B_c, g = continuous_matrices(scenario)
    Phi, G0, G1 = _van_loan(A_c, tau)
    return FohMap(
        A=Phi,
        B_minus=(G0 - G1 / ramp) @ B_c,
        B_plus=(G1 / ramp) @ B_c,
        z=G0 @ g,
        E=G0 @ scenario_wind_matrix(scenario),
    )


def zoh_map(scenario: Scenario, tau: float | None = None) -> ZohMap:
    """Exact ZOH map over [0, tau] (default dt)."""
    tau = scenario.dt if tau is None else float(tau)
    A_c, B_c, g = continuous_matrices(scenario)
    Phi, G0, _ = _van_loan(A_c, tau)
    return ZohMap(A=Phi, B=G0 @ B_c, z=G0 @ g, E=G0 @ scenario_wind_matrix(scenario))


def foh_map_numerical(scenario: Scenario, tau: float | None = None) -> FohMap:
    """The same FOH map from the variational equations integrated with DOP853 (thesis 2.5)."""
    tau = scenario.dt if tau is None else float(tau)
    A_c, B_c, g = continuous_matrices(scenario)
    E_c = scenario_wind_matrix(scenario)
    n = NX

    def rhs(s: float, y: np.ndarray) -> np.ndarray:
        Phi = y[: n * n].reshape(n, n)
        Phi_inv = np.linalg.inv(Phi)
        sig_minus, sig_plus = (tau - s) / tau, s / tau
        d_phi = A_c @ Phi
        d_bm = Phi_inv @ B_c * sig_minus
        d_bp = Phi_inv @ B_c * sig_plus
        d_z = Phi_inv @ g
        d_e = Phi_inv @ E_c
        return np.concatenate([d_phi.ravel(), d_bm.ravel(), d_bp.ravel(), d_z, d_e.ravel()])

    y0 = np.concatenate([np.eye(n).ravel(), np.zeros(n * NU * 2 + n + n * 3)])
    sol = scipy.integrate.solve_ivp(rhs, (0.0, tau), y0, method="DOP853", rtol=1e-13, atol=1e-13)
    if not sol.success:
        raise RuntimeError(f"DOP853 integration failed: {sol.message}")
    y = sol.y[:, -1]
    sizes = [n * n, n * NU, n * NU, n, n * 3]
    parts = np.split(y, np.cumsum(sizes)[:-1])
    Phi = parts[0].reshape(n, n)
    return FohMap(
        A=Phi,
        B_minus=Phi @ parts[1].reshape(n, NU),
        B_plus=Phi @ parts[2].reshape(n, NU),
        z=Phi @ parts[3],
        E=Phi @ parts[4].reshape(n, 3),
    )


def intra_interval_maps(scenario: Scenario, taus: np.ndarray) -> FohMap:
    """Stacked FOH maps at offsets `taus` (M,) inside an interval whose ramp spans dt.

    Returns a FohMap whose arrays carry a leading axis M: x(t_k + tau) = A x_k + B_minus u_k
    + B_plus u_{k+1} + z (+ E w for a wind constant over the interval).
    """
    maps = [foh_map(scenario, tau=float(t), ramp=scenario.dt) for t in np.atleast_1d(taus)]
    if not maps:
        return FohMap(
            A=np.zeros((0, NX, NX)),
            B_minus=np.zeros((0, NX, NU)),
            B_plus=np.zeros((0, NX, NU)),
            z=np.zeros((0, NX)),
            E=np.zeros((0, NX, 3)),
        )
    return FohMap(
        A=np.stack([m.A for m in maps]),
        B_minus=np.stack([m.B_minus for m in maps]),
        B_plus=np.stack([m.B_plus for m in maps]),
        z=np.stack([m.z for m in maps]),
        E=np.stack([m.E for m in maps]),
    )


def dense_states(
    scenario: Scenario, x: np.ndarray, u: np.ndarray, points_per_interval: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """Exact states of an FOH trajectory (no wind) at `points_per_interval` points per interval.

    x (K, 6) and u (K, 3) at the nodes; returns (t (N*P + 1,), states (N*P + 1, 6)).
    """
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    N, P = x.shape[0] - 1, points_per_interval
    taus = scenario.dt * np.arange(P) / P
    m = intra_interval_maps(scenario, taus)
    # states[k, j] = A_j x_k + Bm_j u_k + Bp_j u_{k+1} + z_j
    states = (
        np.einsum("jab,kb->kja", m.A, x[:-1])
        + np.einsum("jab,kb->kja", m.B_minus, u[:-1])
        + np.einsum("jab,kb->kja", m.B_plus, u[1:])
        + m.z[None]
    ).reshape(N * P, NX)
    t = (scenario.dt * np.arange(N)[:, None] + taus[None]).reshape(-1)
    return np.append(t, scenario.dt * N), np.vstack([states, x[-1]])
