"""Finite-horizon time-varying LQR about a nominal (thesis 6.3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxscp.config import ConfigError, Scenario
from jaxscp.dynamics import zoh_map

Vec6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True, kw_only=True)
class LqrConfig:
    """Diagonal LQR weights on deviations from the nominal."""

    q: Vec6 = (10.0, 10.0, 10.0, 1.0, 1.0, 1.0)  # state weight, per (m, m/s)^2
    r: tuple[float, float, float] = (0.1, 0.1, 0.1)  # control weight, per N^2
    q_final: Vec6 = (100.0, 100.0, 100.0, 10.0, 10.0, 10.0)

    def __post_init__(self) -> None:
        if min(self.q) < 0 or min(self.q_final) < 0:
            raise ConfigError("q: LQR state weights must be >= 0")
        if min(self.r) <= 0:
            raise ConfigError("r: LQR control weights must be > 0")


def riccati_gains(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Q_final: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Backward Riccati recursion. A (N, n, n), B (N, n, m) -> gains K (N, m, n) for
    u = u_ref - K (x - x_ref), and cost-to-go P (N + 1, n, n)."""
    N, n, m = B.shape
    P = np.empty((N + 1, n, n))
    K = np.empty((N, m, n))
    P[N] = Q_final
    for k in range(N - 1, -1, -1):
        BtP = B[k].T @ P[k + 1]
        K[k] = np.linalg.solve(BtP @ B[k] + R, BtP @ A[k])
        P[k] = Q + A[k].T @ P[k + 1] @ (A[k] - B[k] @ K[k])
        P[k] = 0.5 * (P[k] + P[k].T)
    return K, P


def tracking_gains(scenario: Scenario, config: LqrConfig) -> np.ndarray:
    """LQR gains (N, 3, 6) for the ZOH deviation map of the scenario; the correction
    -K_k (x_k - x_ref_k) is held over interval k on top of the nominal FOH control."""
    step = zoh_map(scenario)
    N = scenario.n_intervals
    A = np.broadcast_to(step.A, (N, 6, 6))
    B = np.broadcast_to(step.B, (N, 6, 3))
    K, _ = riccati_gains(A, B, np.diag(config.q), np.diag(config.r), np.diag(config.q_final))
    return K
