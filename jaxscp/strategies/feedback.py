"""Strategies that need no solve in flight: the nominal open loop and LQR tracking."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxscp.closed_loop import Command
from jaxscp.trajectory import Trajectory


@dataclass(frozen=True, kw_only=True)
class OpenLoop:
    """The nominal controls, no correction (thesis 6.2)."""

    nominal: Trajectory
    name: str = "open_loop"

    def initial_memory(self) -> Any:
        return None

    def command(self, k: int, x: np.ndarray, memory: Any) -> tuple[Command, Any]:
        u = np.asarray(self.nominal.u)
        return Command(u_start=u[k], u_end=u[k + 1]), memory


@dataclass(frozen=True, kw_only=True)
class Lqr:
    """u = u_nom - K_k (x_k - x_nom_k), the correction held over interval k (thesis 6.3)."""

    nominal: Trajectory
    gains: np.ndarray  # (N, 3, 6)
    name: str = "lqr"

    def initial_memory(self) -> Any:
        return None

    def command(self, k: int, x: np.ndarray, memory: Any) -> tuple[Command, Any]:
        u = np.asarray(self.nominal.u)
        correction = -self.gains[k] @ (x - np.asarray(self.nominal.x)[k])
        return Command(u_start=u[k] + correction, u_end=u[k + 1] + correction), memory
