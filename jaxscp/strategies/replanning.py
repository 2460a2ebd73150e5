"""Strategies that solve the SCP engine's convex subproblems in flight (thesis 6.4-6.7)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxscp.closed_loop import Command
from jaxscp.scp import HalfSpace, ScpEngine, ScpResult, Segment
from jaxscp.trajectory import Trajectory


def _tail(plan: Trajectory, start: int) -> Trajectory:
    return Trajectory(x=plan.x[start:], u=plan.u[start:], t=plan.t[start:])


def _command_from(plan: Trajectory, result: ScpResult) -> Command:
    status = (
        "ok" if result.ok else result.status + (f" ({result.message})" if result.message else "")
    )
    return Command(u_start=np.asarray(plan.u[0]), u_end=np.asarray(plan.u[1]), status=status)


@dataclass(frozen=True, kw_only=True)
class RecedingScp:
    """Re-solve the SCP over the remaining horizon from every observed node state (thesis 6.4),
    warm-started from the previous plan; optional soft walls (6.5.1) and WARC (6.5.2).
    The force at the node is the previous plan's (the ramp in flight has reached it), so the
    applied force stays continuous.

    WARC: the deviation between the observed state and the state the previous plan predicted
    for this node is added to the affine term of every remaining interval; the correction
    accumulates over nodes (a plan that already carries it predicts the wind's drift).
    A failed re-solve keeps flying the previous plan and is recorded in the command's status.

    Terminal treatment ("exact", the default): the goal state enters every re-solve as the
    exact l1 penalty w_terminal_exact ||x_N - x_f||_1 instead of a hard constraint. With the
    node's force fixed for continuity and the final force fixed at hover, the last two
    re-solves have fewer free forces than goal components once the vehicle is off its plan,
    so a hard goal is infeasible there (the plan would need virtual control). The penalty
    returns the hard-terminal plan whenever that is feasible (its weight exceeds the goal's
    multipliers), and otherwise the plan that lands nearest the goal with exact dynamics;
    the miss is the flight's terminal error. "hard" keeps the goal as a constraint.
    """

    engine: ScpEngine
    nominal: Trajectory
    walls: tuple[HalfSpace, ...] = ()
    warc: bool = False
    terminal: str = "exact"
    name: str = "receding_scp"

    def initial_memory(self) -> Any:
        # The plan in force (indexed from its own first node) and the WARC correction (6,).
        return self.nominal, np.zeros(6)

    def command(self, k: int, x: np.ndarray, memory: Any) -> tuple[Command, Any]:
        scenario = self.engine.scenario
        plan, correction = memory
        remaining = scenario.n_intervals - k
        offset = int(round((float(plan.t[0]) - float(self.nominal.t[0])) / scenario.dt))
        previous = _tail(plan, k - offset)  # nodes k..N of the plan in force
        z_offset = None
        if self.warc:
            correction = correction + (x - np.asarray(previous.x[0]))
            z_offset = np.tile(correction, (remaining, 1))
        segment = Segment(
            x_init=x,
            x_final=np.asarray(scenario.x_final, dtype=float),
            n_intervals=remaining,
            t0=float(self.nominal.t[k]),
            z_offset=z_offset,
            walls=self.walls,
            u_init=np.asarray(previous.u[0], dtype=float),  # the force the ramp has reached
            u_final=None if scenario.u_final is None else np.asarray(scenario.u_final),
            terminal=self.terminal,
        )
        guess_x = np.array(previous.x, dtype=float)
        guess_x[0] = x
        guess = dataclasses.replace(previous, x=guess_x)
        result = self.engine.solve(segment, guess)
        if result.trajectory is None:
            return _command_from(previous, result), (previous, correction)
        return _command_from(result.trajectory, result), (result.trajectory, correction)


@dataclass(frozen=True, kw_only=True)
class TrackingScp:
    """One convex subproblem per node from the observed state towards the nominal node
    `horizon` steps ahead (soft terminal), linearised about the nominal, with `margin` added to
    every obstacle radius (thesis 6.6, 6.7). The force at the node is the one the previous ramp
    ended on (`memory`), so the applied force stays continuous."""

    engine: ScpEngine
    nominal: Trajectory
    horizon: int = 1
    margin: float = 0.0  # m
    name: str = "tracking_scp"

    def initial_memory(self) -> Any:
        return np.asarray(self.nominal.u[0], dtype=float)

    def segment(self, k: int, x: np.ndarray, u: np.ndarray) -> tuple[Segment, Trajectory]:
        """The subproblem at node k: segment and reference (the nominal's nodes k..k+H)."""
        H = min(self.horizon, self.engine.scenario.n_intervals - k)
        reference = Trajectory(
            x=np.asarray(self.nominal.x)[k : k + H + 1],
            u=np.asarray(self.nominal.u)[k : k + H + 1],
            t=np.asarray(self.nominal.t)[k : k + H + 1],
        )
        segment = Segment(
            x_init=np.asarray(x, dtype=float),
            x_final=np.asarray(reference.x[-1]),
            n_intervals=H,
            t0=float(reference.t[0]),
            radius_margin=self.margin,
            terminal="soft",
            u_init=np.asarray(u, dtype=float),
        )
        return segment, reference

    def command(self, k: int, x: np.ndarray, memory: Any) -> tuple[Command, Any]:
        segment, reference = self.segment(k, x, memory)
        result = self.engine.solve_once(segment, reference)
        plan = reference if result.trajectory is None else result.trajectory
        cmd = _command_from(plan, result)  # no plan: fly the nominal ramp, record the failure
        return Command(u_start=memory, u_end=cmd.u_end, status=cmd.status), cmd.u_end
