"""The SCP engine: one DPP convex subproblem per horizon length, built once and re-solved."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import pandas as pd

from jaxscp import cvxpy_cache
from jaxscp.config import Scenario, ScpConfig
from jaxscp.dynamics import NU, NX
from jaxscp.subproblem import Lowered, form, lower
from jaxscp.trajectory import Trajectory

ACCEPTED_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
# cvxpy's COO backend compiles these problems in half the SciPy backend's time, to the same
# cone program bit for bit.
CANON_BACKEND = cp.COO_CANON_BACKEND
# ConvexSubproblem's Variables and Parameters, which a compiled problem carries with it.
_HANDLES = (
    "X", "U", "nu_dyn", "x_ref", "u_ref", "x_init", "x_final", "u_init", "u_final", "z",
    "obs_a", "obs_b", "wall_a", "wall_b",
)  # fmt: skip


class ScpError(RuntimeError):
    """An SCP solve failed; the message carries the solver status and the iteration."""


@dataclass(frozen=True, kw_only=True)
class HalfSpace:
    """A soft wall normal . p <= offset + eps on the position, eps >= 0 penalised."""

    normal: tuple[float, float, float]
    offset: float  # m


@dataclass(frozen=True, kw_only=True)
class Segment:
    """One planning problem: from x_init to x_final over n_intervals intervals of dt."""

    x_init: np.ndarray  # (6,)
    x_final: np.ndarray  # (6,)
    n_intervals: int
    t0: float = 0.0  # s, time of the first node
    z_offset: np.ndarray | None = None  # (N, 6), added to each interval's affine term
    radius_margin: float = 0.0  # m, added to every obstacle radius
    walls: tuple[HalfSpace, ...] = ()
    u_init: np.ndarray | None = None  # (3,), N, fixed first control; None leaves it free
    u_final: np.ndarray | None = None  # (3,), N, fixed last control
    terminal: str | None = None  # "hard", "soft" or "exact"; None takes ScpConfig.terminal


@dataclass(frozen=True, kw_only=True)
class ScpIteration:
    iteration: int
    cost: float
    fuel: float  # N, sum_{k<N} ||u_k||
    step: float  # max_k max(||x_k - x_ref_k||_inf, ||u_k - u_ref_k||_inf)
    virtual_control: float  # ||nu_dyn||_1
    status: str  # solver status
    solve_s: float  # s, wall time of the cvxpy solve call


@dataclass(frozen=True, kw_only=True)
class ScpResult:
    """Outcome of an SCP run. `status` is 'converged', 'solved' (a single subproblem),
    'virtual_control' (settled but needing virtual control), 'max_iterations' or
    'solver_failed'."""

    trajectory: Trajectory | None
    history: tuple[ScpIteration, ...]
    status: str
    message: str = ""

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    @property
    def ok(self) -> bool:
        return self.status in ("converged", "solved")

    @property
    def solve_s(self) -> float:
        return float(sum(it.solve_s for it in self.history))

    def history_frame(self) -> pd.DataFrame:
        columns = [f.name for f in dataclasses.fields(ScpIteration)]
        return pd.DataFrame([dataclasses.asdict(it) for it in self.history], columns=columns)

    def raise_for_status(self) -> ScpResult:
        if not self.ok:
            raise ScpError(self.message)
        return self


def straight_line(segment: Segment, scenario: Scenario) -> Trajectory:
    """The thesis's initial guess: states interpolated linearly, hover force."""
    K = segment.n_intervals + 1
    s = np.linspace(0.0, 1.0, K)[:, None]
    x = (1 - s) * np.asarray(segment.x_init) + s * np.asarray(segment.x_final)
    u = np.tile(scenario.hover_force, (K, 1))
    return Trajectory(x=x, u=u, t=segment.t0 + scenario.dt * np.arange(K))


class ConvexSubproblem:
    """The convex subproblem of thesis section 4 for a fixed horizon, as a DPP cvxpy problem
    built once from its `jaxscp.subproblem.Form`; `load` sets its Parameters from a
    `jaxscp.subproblem.Lowered`."""

    def __init__(
        self,
        scenario: Scenario,
        config: ScpConfig,
        n_intervals: int,
        n_walls: int,
        fix_u_init: bool,
        fix_u_final: bool,
        terminal: str,
    ):
        self.scenario, self.config, self.n_intervals = scenario, config, n_intervals
        self.form = f = form(scenario, config, n_intervals)
        self.n_walls, self.terminal = n_walls, terminal
        N, K, J = n_intervals, n_intervals + 1, len(scenario.obstacles)
        P = config.points_per_interval
        self.intra = f.inner
        self.n_points = f.n_points

        X = cp.Variable((K, NX), name="x")
        U = cp.Variable((K, NU), name="u")
        # Deviation variables keep the trust terms well scaled for ECOS.
        dX = cp.Variable((K, NX), name="dx")
        dU = cp.Variable((K, NU), name="du")
        nu_dyn = cp.Variable((N, NX), name="nu_dyn")
        self.x_ref = cp.Parameter((K, NX), name="x_ref")
        self.u_ref = cp.Parameter((K, NU), name="u_ref")
        self.x_init = cp.Parameter(NX, name="x_init")
        self.x_final = cp.Parameter(NX, name="x_final")
        self.u_init = cp.Parameter(NU, name="u_init") if fix_u_init else None
        self.u_final = cp.Parameter(NU, name="u_final") if fix_u_final else None
        self.z = cp.Parameter((N, NX), name="z")
        self.obs_a = [cp.Parameter((self.n_points, 3), name=f"obs_a{j}") for j in range(J)]
        self.obs_b = [cp.Parameter(self.n_points, name=f"obs_b{j}") for j in range(J)]
        self.wall_a = [cp.Parameter(3, name=f"wall_a{i}") for i in range(n_walls)]
        self.wall_b = [cp.Parameter(name=f"wall_b{i}") for i in range(n_walls)]
        nu_obs = [cp.Variable(self.n_points, nonneg=True, name=f"nu_obs{j}") for j in range(J)]
        eps = [cp.Variable(K, nonneg=True, name=f"eps{i}") for i in range(n_walls)]

        # Positions at nodes and at the intermediate points, without their constant offsets.
        points = [X[:, :3]]
        for j in range(P):
            points.append(
                X[:-1] @ f.inner.A[j, :3].T
                + U[:-1] @ f.inner.B_minus[j, :3].T
                + U[1:] @ f.inner.B_plus[j, :3].T
            )
        positions = cp.vstack(points) if P else points[0]

        cost = (
            f.w_trust * (cp.sum_squares(dX) + cp.sum_squares(dU))
            + f.w_fuel * cp.sum(cp.norm(U[:-1], 2, axis=1))
            + f.w_virtual * cp.sum(cp.abs(nu_dyn))
            + f.w_terminal * cp.sum_squares(X[N] - self.x_final)
        )
        if J:
            cost += f.w_slack * sum(cp.sum_squares(v) for v in nu_obs)
        if n_walls:
            cost += f.w_wall * sum(cp.sum(e) for e in eps)
        cons = [
            dX == X - self.x_ref,
            dU == U - self.u_ref,
            X[0] == self.x_init,
            X[1:] == X[:-1] @ f.A.T + U[:-1] @ f.B_minus.T + U[1:] @ f.B_plus.T + self.z + nu_dyn,
            cp.norm(dX[1:, :3], 1, axis=1) <= f.trust_radius,  # x_0 is fixed
            U >= f.u_min,
            U <= f.u_max,
            X >= f.x_min,
            X <= f.x_max,
        ]
        if terminal == "hard":
            cons.append(X[N] == self.x_final)
        elif terminal == "exact":  # an exact penalty: the hard solution whenever one exists
            cost += f.w_terminal_exact * cp.norm(X[N] - self.x_final, 1)
        elif terminal != "soft":
            raise ValueError(f"terminal: must be 'hard', 'soft' or 'exact', got {terminal!r}")
        if self.u_init is not None:
            cons.append(U[0] == self.u_init)
        if self.u_final is not None:
            cons.append(U[N] == self.u_final)
        for a, b, v in zip(self.obs_a, self.obs_b, nu_obs):
            cons.append(cp.sum(cp.multiply(a, positions), axis=1) >= b - v)
        for a, b, e in zip(self.wall_a, self.wall_b, eps):
            cons.append(X[:, :3] @ a <= b + e)
        if f.thrust_min is not None or f.thrust_max is not None or f.tilt_max_deg is not None:
            sigma = cp.Variable(K, name="sigma")
            cons.append(cp.norm(U, 2, axis=1) <= sigma)
            if f.thrust_min is not None:
                cons.append(sigma >= f.thrust_min)
            if f.thrust_max is not None:
                cons.append(sigma <= f.thrust_max)
            if f.tilt_max_deg is not None:
                cons.append(sigma * np.cos(np.deg2rad(f.tilt_max_deg)) <= U[:, 2])
        self.X, self.U, self.nu_dyn = X, U, nu_dyn
        problem = cp.Problem(cp.Minimize(cost), cons)
        if not problem.is_dcp(dpp=True):
            raise AssertionError("SCP subproblem is not DPP")
        # Compiled now, or loaded compiled with its own Variables and Parameters.
        self.problem, handles = cvxpy_cache.compiled(
            problem,
            {name: getattr(self, name) for name in _HANDLES},
            solver=config.solver,
            canon_backend=CANON_BACKEND,
        )
        vars(self).update(handles)

    def lower(self, segment: Segment, reference: Trajectory) -> Lowered:
        """`segment`'s subproblem linearised about `reference`, as data."""
        return lower(self.form, self.scenario, self.config, segment, reference)

    def load(self, data: Lowered) -> None:
        """Set every Parameter from `data`, a subproblem of this structure. The obstacle rows
        enter as a . (p - offset) >= b - a . offset (the positions' constant parts moved to the
        right-hand side)."""
        structure = (len(data.wall_offset), data.u_init is not None, data.u_final is not None)
        mine = (self.n_walls, self.u_init is not None, self.u_final is not None)
        if data.form is not self.form or structure != mine or data.terminal != self.terminal:
            raise ValueError("load: the data is another structure's subproblem")
        self.x_ref.value = data.x_ref
        self.u_ref.value = data.u_ref
        self.x_init.value = data.x_init
        self.x_final.value = data.x_final
        self.z.value = data.z
        if self.u_init is not None:
            self.u_init.value = data.u_init
        if self.u_final is not None:
            self.u_final.value = data.u_final
        rows = data.obstacles
        for j, (a, b) in enumerate(zip(self.obs_a, self.obs_b)):
            a.value = rows.a[j]
            b.value = rows.b[j] - np.sum(rows.a[j] * data.offsets, axis=1)
        for i, (a, b) in enumerate(zip(self.wall_a, self.wall_b)):
            a.value = data.wall_normal[i]
            b.value = data.wall_offset[i]

    def solve(self) -> tuple[str, float]:
        """Solve with the configured solver; returns (status, wall seconds)."""
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=self.config.solver, canon_backend=CANON_BACKEND)
        except cp.SolverError as err:
            return f"solver_error: {err}".splitlines()[0], time.perf_counter() - t0
        return str(self.problem.status), time.perf_counter() - t0


def converged(history: list[ScpIteration], config: ScpConfig) -> bool:
    """The stopping test: virtual control below tol_virtual, and either the step below
    tol_step or the fuel's relative change since the previous iteration below tol_cost."""
    last = history[-1]
    if last.virtual_control > config.tol_virtual:
        return False
    if last.step <= config.tol_step:
        return True
    if len(history) < 2:
        return False
    change = abs(history[-2].fuel - last.fuel) / max(abs(last.fuel), 1e-12)
    return change <= config.tol_cost


class ScpEngine:
    """Runs SCP on segments of a scenario; subproblems are cached per horizon length."""

    def __init__(self, scenario: Scenario, config: ScpConfig):
        self.scenario, self.config = scenario, config
        self._problems: dict[tuple, ConvexSubproblem] = {}

    def subproblem(
        self,
        n_intervals: int,
        n_walls: int = 0,
        fix_u_init: bool = False,
        fix_u_final: bool = False,
        terminal: str | None = None,
    ) -> ConvexSubproblem:
        """The cached subproblem for this structure (terminal None: ScpConfig.terminal)."""
        key = (n_intervals, n_walls, fix_u_init, fix_u_final, terminal or self.config.terminal)
        if key not in self._problems:
            self._problems[key] = ConvexSubproblem(self.scenario, self.config, *key)
        return self._problems[key]

    def reset_solver_state(self) -> None:
        """Forget the solver objects cvxpy keeps between solves of the cached problems (a
        re-solve updates them in place), so the next solves do not depend on earlier ones:
        a flight started after a reset is the same in any process, after any other flights."""
        for sub in self._problems.values():
            sub.problem._solver_cache.clear()

    def subproblem_for(self, segment: Segment) -> ConvexSubproblem:
        """The cached subproblem matching `segment`'s structure."""
        return self.subproblem(
            segment.n_intervals,
            len(segment.walls),
            segment.u_init is not None,
            segment.u_final is not None,
            segment.terminal,
        )

    def solve_once(self, segment: Segment, reference: Trajectory) -> ScpResult:
        """One convex subproblem linearised about `reference` (tracking-style replanning)."""
        sub = self.subproblem_for(segment)
        return self._iterate(sub, segment, reference, max_iterations=1)

    def solve(self, segment: Segment, guess: Trajectory | None = None) -> ScpResult:
        """Iterate convex subproblems from `guess` (default: straight line) to convergence."""
        sub = self.subproblem_for(segment)
        ref = guess if guess is not None else straight_line(segment, self.scenario)
        return self._iterate(sub, segment, ref, self.config.max_iterations)

    def _iterate(
        self, sub: ConvexSubproblem, segment: Segment, ref: Trajectory, max_iterations: int
    ) -> ScpResult:
        cfg = self.config
        t = segment.t0 + self.scenario.dt * np.arange(segment.n_intervals + 1)
        history: list[ScpIteration] = []
        for i in range(1, max_iterations + 1):
            sub.load(sub.lower(segment, ref))
            status, seconds = sub.solve()
            if status not in ACCEPTED_STATUSES:
                history.append(
                    ScpIteration(
                        iteration=i,
                        cost=float("nan"),
                        fuel=float("nan"),
                        step=float("nan"),
                        virtual_control=float("nan"),
                        status=status,
                        solve_s=seconds,
                    )
                )
                return ScpResult(
                    trajectory=None,
                    history=tuple(history),
                    status="solver_failed",
                    message=f"SCP iteration {i}: solver {cfg.solver} returned status {status!r}",
                )
            new = Trajectory(x=np.array(sub.X.value), u=np.array(sub.U.value), t=t)
            step = float(
                max(np.max(np.abs(new.x - np.asarray(ref.x))), np.max(np.abs(new.u - ref.u)))
            )
            virtual = float(np.sum(np.abs(sub.nu_dyn.value)))
            history.append(
                ScpIteration(
                    iteration=i,
                    cost=float(sub.problem.value),
                    fuel=float(np.sum(np.linalg.norm(new.u[:-1], axis=1))),  # numpy: no compile
                    step=step,
                    virtual_control=virtual,
                    status=status,
                    solve_s=seconds,
                )
            )
            ref = new
            if max_iterations == 1:
                return ScpResult(trajectory=ref, history=tuple(history), status="solved")
            if converged(history, cfg):
                return ScpResult(trajectory=ref, history=tuple(history), status="converged")
            if step <= cfg.tol_step:  # settled, but only with virtual control
                return ScpResult(
                    trajectory=ref,
                    history=tuple(history),
                    status="virtual_control",
                    message=(
                        f"SCP iteration {i}: settled with virtual control {virtual:.3g} > "
                        f"{cfg.tol_virtual:g}; the segment cannot meet its dynamics and "
                        "boundary conditions exactly"
                    ),
                )
        return ScpResult(
            trajectory=ref,
            history=tuple(history),
            status="max_iterations",
            message=(
                f"SCP did not converge in {cfg.max_iterations} iterations "
                f"(last step {history[-1].step:.3g}, virtual control "
                f"{history[-1].virtual_control:.3g})"
            ),
        )
