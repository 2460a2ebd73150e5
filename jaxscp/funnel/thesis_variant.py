"""THESIS VARIANT (comparison only): the finite-difference funnel of the thesis, section 7.2.

What it does, as the thesis writes it: the continuous-time DLMI of Kim's method with
Qdot_k ~ (Q_{k+1} - Q_k)/dt at dt = 0.4 s, Lipschitz blocks (E = C = I, D = 0, gamma) on a
model that is exactly linear, F = I, a fixed disturbance multiplier lambda_w, six axis-aligned
half-spaces per sphere, the input bound dropped, "maximise c_0", plus its ad-hoc constraints
(c monotone and smooth, Q_{k+1} >= beta Q_k, trace Q_N >= eps). Its gains are then flown on the
real sampled system (ZOH feedback, exact maps, the study's wind set) and checked by the same
independent certificate with the variant's own claimed sets {eta' Q_k^-1 eta <= 1/c_k}.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from jaxscp.config import Scenario
from jaxscp.cvxpy_cache import compiled
from jaxscp.dynamics import continuous_matrices, zoh_map
from jaxscp.funnel.synthesis import (
    ACCEPTED,
    Funnel,
    FunnelConfig,
    SolveRecord,
    build_funnel,
    certify_solution,
)

BETA = 0.9  # thesis 7.2.4: Q_{k+1} >= beta Q_k
SMOOTH = 0.1  # thesis 7.2.4: |c_{k+1} - c_k| <= eps
TRACE_MIN = 1e-3  # thesis 7.2.4: trace(Q_N) >= eps


@dataclass(frozen=True, kw_only=True)
class ThesisComparison:
    """The thesis variant's outcome on the sampled system."""

    status: str  # solver status of the finite-difference SDP
    solve_s: float
    funnel: Funnel | None  # None when its SDP has no solution
    spectral_radius: np.ndarray  # (N,), of A + B K_k on the sampled (ZOH, dt) system

    def summary(self) -> dict:
        cert = None if self.funnel is None else self.funnel.certificate
        return {
            "label": "thesis finite-difference variant (comparison, not a certificate)",
            "status": self.status,
            "solve_s": self.solve_s,
            "certified": bool(cert is not None and cert.certified),
            "failures": [] if cert is None else list(cert.failures[:5]),
            "n_failures": 0 if cert is None else len(cert.failures),
            "max_step_check": None if cert is None else float(np.max(cert.step_check)),
            "max_spectral_radius": (
                float(np.max(self.spectral_radius)) if len(self.spectral_radius) else None
            ),
        }


def thesis_funnel(
    scenario: Scenario, x_nom: np.ndarray, u_nom: np.ndarray, cfg: FunnelConfig
) -> ThesisComparison:
    """Solve the thesis's finite-difference SDP and check its gains on the sampled system."""
    N, n, dt = len(u_nom) - 1, 6, scenario.dt
    A, B, _ = continuous_matrices(scenario)
    alpha, lam_w, gamma = cfg.alpha, cfg.thesis_lambda_w, cfg.thesis_gamma
    Q = [cp.Variable((n, n), symmetric=True) for _ in range(N + 1)]
    Y = [cp.Variable((3, n)) for _ in range(N)]
    c = cp.Variable(N + 1)
    nu = cp.Variable(N, nonneg=True)
    vq = cp.Variable(N + 1)
    q_init = np.diag([cfg.init_pos_radius**2] * 3 + [cfg.init_vel_radius**2] * 3)
    eye, Z = np.eye(n), np.zeros((n, n))
    t = dt * np.arange(N + 1)
    cons = [c <= 1, c >= cfg.c_min, cp.multiply(np.exp(-alpha * t), c) <= c[0]]
    cons += [c[1:] <= c[:-1], cp.abs(c[1:] - c[:-1]) <= SMOOTH, Q[0] >> c[0] * q_init]
    cons += [cp.trace(Q[N]) >= TRACE_MIN, vq >= cfg.floor]
    for k in range(N + 1):
        cons += [Q[k] >> cfg.floor * eye, Q[k] << vq[k] * eye]
        p = x_nom[k, :3]
        for obstacle in scenario.obstacles:
            for axis in range(3):
                for sign in (1.0, -1.0):
                    a = np.zeros(3)
                    a[axis] = sign
                    gap = obstacle.plane_gap(a, p)  # nominal beyond this bounding-box face
                    if gap > 0:
                        cons.append(a @ Q[k][:3, :3] @ a <= c[k] * gap**2)
    for k in range(N):
        Qdot = (Q[k + 1] - Q[k]) / dt
        M = A @ Q[k] + Q[k] @ A.T + B @ Y[k] + Y[k].T @ B.T + (alpha + lam_w) * Q[k]
        H = cp.bmat(
            [
                [M - Qdot, nu[k] * eye, eye, Q[k]],
                [nu[k] * eye, -nu[k] * eye, Z, Z],
                [eye, Z, -lam_w * eye, Z],
                [Q[k], Z, Z, -(nu[k] / gamma**2) * eye],
            ]
        )
        cons.append(0.5 * (H + H.T) << 0)
        cons.append(Q[k + 1] >> BETA * Q[k])
    t0 = time.perf_counter()
    try:  # compiled now, or loaded compiled with its own Variables
        problem, (Q, Y, c) = compiled(
            cp.Problem(cp.Maximize(c[0]), cons), (Q, Y, c), solver=cfg.solver
        )
        problem.solve(solver=cfg.solver)
        status = problem.status
    except cp.error.SolverError as err:
        status = f"solver_error ({err})".splitlines()[0]
    seconds = time.perf_counter() - t0
    if status not in ACCEPTED:
        return ThesisComparison(
            status=status, solve_s=seconds, funnel=None, spectral_radius=np.array([])
        )
    Qv = np.stack([0.5 * (q.value + q.value.T) for q in Q])
    cv = np.asarray(c.value, float)
    gains = np.stack([y.value @ np.linalg.inv(Qv[k]) for k, y in enumerate(Y)])
    step = zoh_map(scenario)
    rho = np.array([np.max(np.abs(np.linalg.eigvals(step.A + step.B @ K))) for K in gains])
    cert = certify_solution(
        scenario, cfg, x_nom, u_nom, Qv, cv, gains, 0.0, cfg.w_max, levels=1.0 / cv
    )
    record = SolveRecord(
        lam=lam_w, w_max=cfg.w_max, status=status, objective=float(problem.value), solve_s=seconds
    )
    funnel = build_funnel(
        scenario, cfg, x_nom, u_nom, Qv, cv, gains, 0.0, cfg.w_max, cert, (record,), "thesis"
    )
    return ThesisComparison(status=status, solve_s=seconds, funnel=funnel, spectral_radius=rho)
