"""The SCP engine: one DPP convex subproblem per horizon length, built once and re-solved."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import pandas as pd

from jaxscp.config import ConfigError, Scenario, ScpConfig
from jaxscp.dynamics import NU, NX, foh_map, intra_interval_maps
from jaxscp.obstacles import DEGENERATE, Cylinder, Sphere
from jaxscp.trajectory import Trajectory

ACCEPTED_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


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
    """The convex subproblem of thesis section 4 for a fixed horizon, as a DPP cvxpy problem."""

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
        if config.obstacle_linearization == "barrier":
            for j, obstacle in enumerate(scenario.obstacles):
                if not isinstance(obstacle, Sphere):
                    raise ConfigError(
                        f"scp.obstacle_linearization: 'barrier' is defined for spheres only, "
                        f"obstacles[{j}] is a {type(obstacle).__name__.lower()}"
                    )
        N, K, J = n_intervals, n_intervals + 1, len(scenario.obstacles)
        P = config.points_per_interval
        step = foh_map(scenario)
        self.taus = scenario.dt * np.arange(1, P + 1) / (P + 1)  # (P,), s, strictly inside
        self.intra = intra_interval_maps(scenario, self.taus)
        self.z_gravity = step.z
        self.n_points = K + N * P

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
                X[:-1] @ self.intra.A[j, :3].T
                + U[:-1] @ self.intra.B_minus[j, :3].T
                + U[1:] @ self.intra.B_plus[j, :3].T
            )
        positions = cp.vstack(points) if P else points[0]

        c = config
        cost = (
            c.w_trust * (cp.sum_squares(dX) + cp.sum_squares(dU))
            + c.w_fuel * cp.sum(cp.norm(U[:-1], 2, axis=1))
            + c.w_virtual * cp.sum(cp.abs(nu_dyn))
            + c.w_terminal * cp.sum_squares(X[N] - self.x_final)
        )
        if J:
            cost += c.w_slack * sum(cp.sum_squares(v) for v in nu_obs)
        if n_walls:
            cost += c.w_wall * sum(cp.sum(e) for e in eps)
        cons = [
            dX == X - self.x_ref,
            dU == U - self.u_ref,
            X[0] == self.x_init,
            X[1:]
            == X[:-1] @ step.A.T
            + U[:-1] @ step.B_minus.T
            + U[1:] @ step.B_plus.T
            + self.z
            + nu_dyn,
            cp.norm(dX[1:, :3], 1, axis=1) <= c.trust_radius,  # x_0 is fixed
            U >= np.array(scenario.u_min),
            U <= np.array(scenario.u_max),
            X >= np.array(scenario.x_min),
            X <= np.array(scenario.x_max),
        ]
        if terminal == "hard":
            cons.append(X[N] == self.x_final)
        elif terminal == "exact":  # an exact penalty: the hard solution whenever one exists
            cost += c.w_terminal_exact * cp.norm(X[N] - self.x_final, 1)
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
        s = scenario
        if s.thrust_min is not None or s.thrust_max is not None or s.tilt_max_deg is not None:
            sigma = cp.Variable(K, name="sigma")
            cons.append(cp.norm(U, 2, axis=1) <= sigma)
            if s.thrust_min is not None:
                cons.append(sigma >= s.thrust_min)
            if s.thrust_max is not None:
                cons.append(sigma <= s.thrust_max)
            if s.tilt_max_deg is not None:
                cons.append(sigma * np.cos(np.deg2rad(s.tilt_max_deg)) <= U[:, 2])
        self.X, self.U, self.nu_dyn = X, U, nu_dyn
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.problem.is_dcp(dpp=True):
            raise AssertionError("SCP subproblem is not DPP")

    def reference_points(self, ref: Trajectory, offsets: np.ndarray) -> np.ndarray:
        """Positions (n_points, 3) of the reference at the nodes and intermediate points, given
        the intermediate points' constant offsets (P, N, 3) from `point_offsets`."""
        x, u = np.asarray(ref.x), np.asarray(ref.u)
        m = self.intra
        inner = (
            np.einsum("jab,kb->jka", m.A[:, :3], x[:-1])
            + np.einsum("jab,kb->jka", m.B_minus[:, :3], u[:-1])
            + np.einsum("jab,kb->jka", m.B_plus[:, :3], u[1:])
            + offsets
        )
        return np.vstack([x[:, :3], inner.reshape(-1, 3)])

    def point_offsets(self, z_offset: np.ndarray) -> np.ndarray:
        """Constant offsets (P, N, 3) of the intermediate positions: gravity plus the interval's
        extra affine term, taken in proportion to tau / dt."""
        frac = (self.taus / self.scenario.dt)[:, None, None]
        return self.intra.z[:, None, :3] + frac * z_offset[None, :, :3]

    def linearize_obstacles(self, ref: Trajectory, segment: Segment) -> None:
        """Set obstacle rows a . p >= b - nu from the reference trajectory."""
        if not self.obs_a:
            return
        scen, cfg = self.scenario, self.config
        inner_offsets = self.point_offsets(self._z_offset(segment))
        p_ref = self.reference_points(ref, inner_offsets)
        offsets = np.concatenate(
            [np.zeros((self.n_intervals + 1, 3)), inner_offsets.reshape(-1, 3)]
        )
        tangent = np.asarray(segment.x_final[:3]) - np.asarray(segment.x_init[:3])
        tie_break = tie_break_normal(cfg.tie_break_direction, tangent)
        radial = horizontal_tie_break(cfg.tie_break_direction, tangent)
        slab = (scen.x_min[2], scen.x_max[2])  # m, the heights the state box allows
        for j, obstacle in enumerate(scen.obstacles):
            grown = obstacle.inflated(cfg.clearance_buffer).inflated(segment.radius_margin)
            grown = grown.seen_from_slab(*slab)
            a, b = grown.halfspace(p_ref, radial if isinstance(grown, Cylinder) else tie_break)
            if cfg.obstacle_linearization == "barrier":
                a, b = _barrier_rows(grown, p_ref, a, b)
            self.obs_a[j].value = a
            self.obs_b[j].value = b - np.sum(a * offsets, axis=1)

    def _z_offset(self, segment: Segment) -> np.ndarray:
        if segment.z_offset is None:
            return np.zeros((self.n_intervals, NX))
        return np.asarray(segment.z_offset, dtype=float)

    def set_segment(self, segment: Segment) -> None:
        self.x_init.value = np.asarray(segment.x_init, dtype=float)
        self.x_final.value = np.asarray(segment.x_final, dtype=float)
        self.z.value = self.z_gravity[None, :] + self._z_offset(segment)
        if self.u_init is not None:
            self.u_init.value = np.asarray(segment.u_init, dtype=float)
        if self.u_final is not None:
            self.u_final.value = np.asarray(segment.u_final, dtype=float)
        for a, b, wall in zip(self.wall_a, self.wall_b, segment.walls):
            a.value = np.asarray(wall.normal, dtype=float)
            b.value = float(wall.offset)

    def solve(self) -> tuple[str, float]:
        """Solve with the configured solver; returns (status, wall seconds)."""
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=self.config.solver, canon_backend=cp.SCIPY_CANON_BACKEND)
        except cp.SolverError as err:
            return f"solver_error: {err}".splitlines()[0], time.perf_counter() - t0
        return str(self.problem.status), time.perf_counter() - t0


def _barrier_rows(
    sphere: Sphere, p_ref: np.ndarray, a_sd: np.ndarray, b_sd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The rows of the barrier 1 - |p - c|^2 / R^2 <= 0 linearised about p_ref; at the centre,
    where its gradient vanishes, the signed-distance rows (a_sd, b_sd)."""
    center, R = np.asarray(sphere.center), sphere.radius
    diff = p_ref - center
    dist = np.linalg.norm(diff, axis=1)
    degenerate = dist < DEGENERATE * R
    g = 1.0 - dist**2 / R**2
    a = 2.0 * diff / R**2
    b = g + np.sum(a * p_ref, axis=1)
    a[degenerate] = a_sd[degenerate]
    b[degenerate] = b_sd[degenerate]
    return a, b


def tie_break_normal(direction: tuple[float, float, float], tangent: np.ndarray) -> np.ndarray:
    """Unit push-out direction used where the reference sits exactly on a sphere's centre:
    `direction` with its component along the path tangent removed."""
    d = np.asarray(direction, dtype=float)
    t = np.asarray(tangent, dtype=float)
    if np.linalg.norm(t) > 0:
        t = t / np.linalg.norm(t)
        d = d - (d @ t) * t
    if np.linalg.norm(d) < 1e-12:
        d = np.cross(t, [0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.cross(t, [1.0, 0.0, 0.0])
    return d / np.linalg.norm(d)


def horizontal_tie_break(direction: tuple[float, float, float], tangent: np.ndarray) -> np.ndarray:
    """Unit horizontal push-out direction used where the reference sits on a cylinder's axis:
    `tie_break_normal` of the horizontal parts of `direction` and the path tangent (+x if
    both vanish)."""
    d, t = np.array([*direction[:2], 0.0]), np.append(np.asarray(tangent, float)[:2], 0.0)
    if np.linalg.norm(d) == 0 and np.linalg.norm(t) == 0:
        return np.array([1.0, 0.0, 0.0])
    return tie_break_normal(tuple(d), t)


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
        """The cached subproblem matching `segment`'s structure, its data set from `segment`."""
        sub = self.subproblem(
            segment.n_intervals,
            len(segment.walls),
            segment.u_init is not None,
            segment.u_final is not None,
            segment.terminal,
        )
        sub.set_segment(segment)
        return sub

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
            sub.x_ref.value = np.asarray(ref.x, dtype=float)
            sub.u_ref.value = np.asarray(ref.u, dtype=float)
            sub.linearize_obstacles(ref, segment)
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
