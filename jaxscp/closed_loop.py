"""Closed-loop flights: a strategy observes the state at the nodes only and commands a force
ramp for the next interval; the one simulator (`jaxscp.simulate`) flies it through the wind."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp.config import Scenario
from jaxscp.metrics import FlightMetrics, flight_metrics, sphere_arrays
from jaxscp.simulate import SubstepMaps, propagate_interval, saturate
from jaxscp.trajectory import COLUMNS, Trajectory


@dataclass(frozen=True, kw_only=True)
class Command:
    """The force ramp a strategy commands for one interval, and how it was obtained."""

    u_start: np.ndarray  # (3,), N, at the interval's start
    u_end: np.ndarray  # (3,), N, at its end
    status: str = "ok"  # anything else is a failure or warning, recorded in the flight


class Strategy(Protocol):
    """A feedback law on node observations; `memory` carries its own state between nodes."""

    name: str

    def initial_memory(self) -> Any: ...

    def command(self, k: int, x: np.ndarray, memory: Any) -> tuple[Command, Any]: ...


@dataclass(frozen=True, kw_only=True)
class Flight:
    """A simulated flight: node states, the applied ramps, and the path at sub-step resolution."""

    x: np.ndarray  # (K, 6)
    u_start: np.ndarray  # (N, 3), N, applied (after saturation)
    u_end: np.ndarray  # (N, 3), N
    t: np.ndarray  # (K,), s
    path: np.ndarray  # (N * S + 1, 6), states at every sub-step boundary
    path_t: np.ndarray  # (N * S + 1,), s
    saturated: bool
    statuses: tuple[str, ...]  # one per interval
    wall_s: float  # s, strategy and simulation time

    def metrics(self, scenario: Scenario) -> FlightMetrics:
        """The flight's metrics against every obstacle of the scenario (spheres, cylinders)."""
        return flight_metrics(  # host arrays in: one compiled program, no staging
            np.asarray(self.x),
            np.asarray(self.u_start),
            np.asarray(self.u_end),
            np.asarray(self.path[:, :3]),
            *sphere_arrays(scenario),
            np.asarray(scenario.x_final, dtype=float),
            scenario.dt,
            cylinders=scenario.cylinders,
        )

    @property
    def status(self) -> str:
        """'ok', or a summary of the intervals whose command was not obtained cleanly."""
        bad = [(k, s) for k, s in enumerate(self.statuses) if s != "ok"]
        if not bad:
            return "ok"
        return (
            f"{len(bad)} of {len(self.statuses)} nodes: "
            + "; ".join(f"node {k}: {s}" for k, s in bad[:3])
            + ("; ..." if len(bad) > 3 else "")
        )

    def to_dataframe(self) -> pd.DataFrame:
        """Nodes with the force applied from each node (the last row: the final ramp's end),
        plus the ramp's end force of each interval (`*_end`)."""
        u = np.vstack([self.u_start, self.u_end[-1:]])
        u_end = np.vstack([self.u_end, np.full((1, 3), np.nan)])
        frame = pd.DataFrame(np.column_stack([self.t, self.x, u]), columns=list(COLUMNS))
        frame[["ux_end", "uy_end", "uz_end"]] = u_end
        return frame

    def path_dataframe(self) -> pd.DataFrame:
        cols = ["px", "py", "pz", "vx", "vy", "vz"]
        return pd.DataFrame(np.column_stack([self.path_t, self.path]), columns=["t", *cols])

    def trajectory(self) -> Trajectory:
        return Trajectory(x=self.x, u=np.vstack([self.u_start, self.u_end[-1:]]), t=self.t)


_propagate = jax.jit(propagate_interval)
_saturate = jax.jit(saturate)


def constant_wind(scenario: Scenario, w: np.ndarray, n_substeps: int) -> np.ndarray:
    """A constant wind vector as the simulator's per-sub-step array (N, S, 3)."""
    return np.broadcast_to(np.asarray(w, dtype=float), (scenario.n_intervals, n_substeps, 3))


def fly(strategy: Strategy, scenario: Scenario, wind: np.ndarray, maps: SubstepMaps) -> Flight:
    """Fly `strategy` from the scenario's initial state through `wind` (N, S, 3)."""
    N, S = scenario.n_intervals, maps.n_substeps
    wind = np.asarray(wind, dtype=float)
    if wind.shape != (N, S, 3):
        raise ValueError(f"wind: expected shape {(N, S, 3)}, got {wind.shape}")
    if not np.all(np.isfinite(wind)):
        raise ValueError("wind: contains NaN or infinite values")
    t0 = time.perf_counter()
    x = np.asarray(scenario.x_init, dtype=float)
    xs, u_starts, u_ends, path, statuses = [x], [], [], [x], []
    saturated = False
    memory = strategy.initial_memory()
    for k in range(N):
        cmd, memory = strategy.command(k, x, memory)
        ua, sat_a = _saturate(jnp.asarray(cmd.u_start, dtype=float), maps)
        ub, sat_b = _saturate(jnp.asarray(cmd.u_end, dtype=float), maps)
        saturated |= bool(sat_a) or bool(sat_b)
        states = np.asarray(_propagate(jnp.asarray(x), ua, ub, jnp.asarray(wind[k]), maps))
        x = states[-1]
        xs.append(x)
        u_starts.append(np.asarray(ua))
        u_ends.append(np.asarray(ub))
        path.extend(states)
        statuses.append(cmd.status)
    return Flight(
        x=np.array(xs),
        u_start=np.array(u_starts),
        u_end=np.array(u_ends),
        t=scenario.times(),
        path=np.array(path),
        path_t=scenario.dt * np.arange(N * S + 1) / S,
        saturated=saturated,
        statuses=tuple(statuses),
        wall_s=time.perf_counter() - t0,
    )
