"""Discrete-time funnel synthesis as a cvxpy SDP with a line search on lambda.

Deviation map eta+ = (A + B K_k) eta + d_k (ZOH map, ZOH feedback on top of the FOH nominal),
funnel E_k = {eta : eta' Q_k^-1 eta <= 1/c_k}, Y_k = K_k Q_k. The SDP is built once; lambda and
the disturbance matrices are Parameters, so the line search and a bisection on the wind bound
re-solve without recompiling.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import typing
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np
import pandas as pd
import scipy.special

from jaxscp.config import ConfigError, Scenario, wind_directions
from jaxscp.cvxpy_cache import compiled
from jaxscp.dynamics import foh_map, intra_interval_maps, zoh_map
from jaxscp.executor import cpu_count
from jaxscp.funnel.certificate import Certificate, certify

log = logging.getLogger("jaxscp")

ACCEPTED = ("optimal", "optimal_inaccurate")


@dataclass(frozen=True, kw_only=True)
class FunnelConfig:
    """Funnel synthesis settings (the study's `[funnel]` table)."""

    w_max: float = 1.0  # wind bound: m/s (drift) or m/s^2 (force)
    wind_axes: str = "y"  # axis letters the wind blows along, e.g. "y" or "xy"
    wind_class: typing.Literal["zoh", "varying"] = "zoh"  # constant per interval, or varying inside
    alpha: float = 0.95  # level contraction per interval, in (0, 1)
    lambda_grid: int = 10  # line-search values of lambda = alpha * j / (lambda_grid + 1)
    init_pos_radius: float = 0.05  # m, initial set: per-axis semi-axis of the position deviation
    init_vel_radius: float = 0.05  # m/s, per-axis semi-axis of the velocity deviation
    floor: float = 1.0e-6  # physical floor Q_k >= floor * I ((m, m/s)^2)
    c_min: float = 1.0e-6  # lower bound on c_k (keeps levels finite)
    objective: typing.Literal["kim", "tube"] = "kim"
    w_c: float = 1.0  # Kim: weight of c_0; tube: weight of -sum c_k
    w_q: float = 1.0  # Kim: weight of -log det Q_0
    w_nu: float = 1.0  # weight of sum nu_k (Kim: Q_k <= nu_k I; tube: Q_k,pp <= nu_k I)
    solver: typing.Literal["CLARABEL", "SCS", "MOSEK"] = "CLARABEL"
    lmi_margin: float = 1.0e-6  # relative slack in the invariance LMI, absorbs solver tolerance
    constrain_between: int = 2  # obstacle LMIs at this many intermediate points per interval
    check_between: int = 8  # certificate's intermediate points per interval
    nominal_margin: float = 0.0  # m, radius margin of the nominal the funnel is built around
    require_certificate: bool = True  # fail the study when no certified funnel is found
    bisect_wind: bool = True  # if w_max fails, certify the largest bound found by bisection
    bisect_steps: int = 6
    thesis_variant: bool = True  # also run the thesis's finite-difference formulation
    thesis_gamma: float = 0.1  # thesis: Lipschitz constant of the (absent) nonlinearity
    thesis_lambda_w: float = 1.0  # thesis: disturbance multiplier (fixed, it multiplies Q)

    def __post_init__(self) -> None:
        if not self.w_max > 0:
            raise ConfigError(f"w_max: must be > 0, got {self.w_max}")
        _ = self.directions  # parses and checks `wind_axes`
        if not 0 < self.alpha < 1:
            raise ConfigError(f"alpha: must lie in (0, 1), got {self.alpha}")
        if self.lambda_grid < 1:
            raise ConfigError("lambda_grid: must be >= 1")
        for name in ("init_pos_radius", "init_vel_radius", "floor", "c_min"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0")
        if not self.c_min < 1:
            raise ConfigError("c_min: must be < 1")
        for name in ("w_c", "w_q", "w_nu", "lmi_margin", "nominal_margin"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name}: must be >= 0")
        for name in ("thesis_gamma", "thesis_lambda_w"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0")
        for name in ("constrain_between", "check_between", "bisect_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0")

    directions = wind_directions("wind_axes")

    def lambdas(self) -> np.ndarray:
        """The line-search grid, strictly inside (0, alpha)."""
        return self.alpha * np.arange(1, self.lambda_grid + 1) / (self.lambda_grid + 1)


def wind_basis(cfg: FunnelConfig) -> np.ndarray:
    """Wind axes W (3, m): the identity's columns of cfg.wind_axes, in x, y, z order."""
    return cfg.directions.basis


def disturbance_channels(
    scenario: Scenario, cfg: FunnelConfig, w_max: float, tau: float | None = None
) -> list[np.ndarray]:
    """Disturbance matrices F_i (6, m) over [0, tau]: d = sum_i F_i zeta_i, ||zeta_i|| <= 1.

    ZOH wind: one channel, the exact ZOH wind map times w_max W. Varying wind: drift has the
    same single channel (the drift displacement is int w ds, exactly the ball of radius tau
    w_max); force has two, [tau^2/2 W; 0] and [0; tau W] times w_max; drag has two likewise,
    [e_p W; 0] and [0; e_v W] times w_max with e_p, e_v its ZOH wind map's position and
    velocity entries (the impulse responses of both are >= 0, so a wind of norm <= w_max
    displaces each by at most the constant wind's amount)."""
    tau = scenario.dt if tau is None else tau
    W = wind_basis(cfg)
    if cfg.wind_class == "zoh" or scenario.wind_channel == "drift":
        return [w_max * zoh_map(scenario, tau).E @ W]
    Z = np.zeros_like(W)
    if scenario.wind_channel == "drag":
        E = zoh_map(scenario, tau).E
        return [w_max * np.vstack([E[0, 0] * W, Z]), w_max * np.vstack([Z, E[3, 0] * W])]
    return [w_max * np.vstack([tau**2 / 2 * W, Z]), w_max * np.vstack([Z, tau * W])]


def position_wind_radius(scenario: Scenario, w_max: float, tau: float) -> float:
    """Radius (m) of the wind's position displacement after tau (ball in the wind axes)."""
    if scenario.wind_channel == "drag":  # its impulse response is >= 0: the constant wind's
        return w_max * float(zoh_map(scenario, tau).E[0, 0])
    return w_max * (tau if scenario.wind_channel == "drift" else tau**2 / 2)


def propagate_nominal(scenario: Scenario, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Exact FOH propagation of the controls u (K, 3) from x0: the funnel's x_nom (K, 6)."""
    m = foh_map(scenario)
    x = np.empty((len(u), 6))
    x[0] = x0
    for k in range(len(u) - 1):
        x[k + 1] = m.A @ x[k] + m.B_minus @ u[k] + m.B_plus @ u[k + 1] + m.z
    return x


def _offsets(n: int, dt: float) -> np.ndarray:
    return dt * np.arange(1, n + 1) / (n + 1)


def _obstacle_gap(scenario: Scenario, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each obstacle's outward unit normal at p (J, 3) and the signed distance of p (J,): the
    set n' Q n <= c gap^2 keeps the ellipsoid on p's side of the tangent plane."""
    if not scenario.cylinders:  # spheres only: one array expression
        diff = p[None, :] - scenario.centers
        dist = np.linalg.norm(diff, axis=1)
        return diff / np.maximum(dist, 1e-12)[:, None], dist - scenario.radii
    pairs = [obstacle.gap(p) for obstacle in scenario.obstacles]
    return np.array([n for n, _ in pairs]), np.array([g for _, g in pairs])


@dataclass(frozen=True, kw_only=True)
class SolveRecord:
    """One SDP solve of the line search."""

    lam: float
    w_max: float
    status: str
    objective: float
    solve_s: float


class FunnelProblem:
    """The SDP for one nominal; lambda and the disturbance matrices are Parameters."""

    def __init__(self, scenario: Scenario, x_nom: np.ndarray, u_nom: np.ndarray, cfg: FunnelConfig):
        self.scenario, self.cfg = scenario, cfg
        self.x_nom, self.u_nom = x_nom, u_nom
        N = len(u_nom) - 1
        n = 6
        step = zoh_map(scenario)
        A, B = step.A, step.B
        W = wind_basis(cfg)
        self.channel_sizes = [F.shape[1] for F in disturbance_channels(scenario, cfg, 1.0)]
        self.lam = cp.Parameter(nonneg=True, name="lam")
        self.F = [cp.Parameter((n, m), name=f"F{i}") for i, m in enumerate(self.channel_sizes)]
        self.Q = [cp.Variable((n, n), symmetric=True, name=f"Q{k}") for k in range(N + 1)]
        self.Y = [cp.Variable((3, n), name=f"Y{k}") for k in range(N)]
        self.c = cp.Variable(N + 1, name="c")
        nu = cp.Variable(N + 1, name="nu")
        Q, Y, c = self.Q, self.Y, self.c
        q_init = np.diag([cfg.init_pos_radius**2] * 3 + [cfg.init_vel_radius**2] * 3)
        cons = [c <= 1, c >= cfg.c_min, cfg.alpha * c[1:] <= c[:-1], Q[0] >> c[0] * q_init]
        contraction = (cfg.alpha - self.lam) * (1.0 - cfg.lmi_margin)
        n_ch = len(self.F)
        mults = cp.Variable((N, n_ch), nonneg=True, name="lam_i") if n_ch > 1 else None
        hi, lo = np.array(scenario.u_max), np.array(scenario.u_min)
        for k in range(N + 1):
            cons.append(Q[k] >> cfg.floor * np.eye(n))
            block = Q[k] if cfg.objective == "kim" else Q[k][:3, :3]
            cons.append(block << nu[k] * np.eye(block.shape[0]))
            normals, gaps = _obstacle_gap(scenario, x_nom[k, :3])
            if np.any(gaps <= 0):
                raise ConfigError(f"funnel: nominal node {k} is not clear of the obstacles")
            for nrm, gap in zip(normals, gaps):
                cons.append(nrm @ Q[k][:3, :3] @ nrm <= c[k] * gap**2)
        self.between_gap2 = []
        taus = _offsets(cfg.constrain_between, scenario.dt)
        inner = intra_interval_maps(scenario, taus) if len(taus) else None
        for k in range(N):
            G = A @ Q[k] + B @ Y[k]
            lam_blocks = (
                [self.lam * np.eye(self.channel_sizes[0])]
                if n_ch == 1
                else [mults[k, i] * np.eye(m) for i, m in enumerate(self.channel_sizes)]
            )
            Fcat = cp.hstack(self.F)
            md = sum(self.channel_sizes)
            Lam = cp.bmat(
                [
                    [
                        lam_blocks[i] if i == j else np.zeros((mi, mj))
                        for j, mj in enumerate(self.channel_sizes)
                    ]
                    for i, mi in enumerate(self.channel_sizes)
                ]
            )
            lmi = cp.bmat(
                [
                    [contraction * Q[k], np.zeros((n, md)), G.T],
                    [np.zeros((md, n)), Lam, Fcat.T],
                    [G, Fcat, Q[k + 1]],
                ]
            )
            cons.append(0.5 * (lmi + lmi.T) >> 0)
            if n_ch > 1:
                cons.append(cp.sum(mults[k]) == self.lam)
            u0, u1 = u_nom[k], u_nom[k + 1]
            margin = np.minimum(hi - np.maximum(u0, u1), np.minimum(u0, u1) - lo)
            if np.any(margin <= 0):
                raise ConfigError(f"funnel: nominal control at interval {k} is on the box limit")
            for i in range(3):
                row = Y[k][i : i + 1, :]
                m2 = cp.bmat(
                    [[cp.reshape(c[k] * margin[i] ** 2, (1, 1), order="C"), row], [row.T, Q[k]]]
                )
                cons.append(0.5 * (m2 + m2.T) >> 0)
            if scenario.thrust_max is not None:
                rho = scenario.thrust_max - max(np.linalg.norm(u0), np.linalg.norm(u1))
                if rho <= 0:
                    raise ConfigError(f"funnel: nominal thrust at interval {k} is at thrust_max")
                m3 = cp.bmat([[c[k] * rho**2 * np.eye(3), Y[k]], [Y[k].T, Q[k]]])
                cons.append(0.5 * (m3 + m3.T) >> 0)
            for j, tau in enumerate(taus):
                zm = zoh_map(scenario, float(tau))
                p = (
                    inner.A[j] @ x_nom[k]
                    + inner.B_minus[j] @ u0
                    + inner.B_plus[j] @ u1
                    + inner.z[j]
                )[:3]
                normals, gaps = _obstacle_gap(scenario, p)
                Gt = zm.A[:3] @ Q[k] + zm.B[:3] @ Y[k]
                for nrm, gap in zip(normals, gaps):
                    g2 = cp.Parameter(nonneg=True)
                    self.between_gap2.append((g2, gap, float(np.linalg.norm(W.T @ nrm)), tau))
                    row = cp.reshape(nrm @ Gt, (1, n), order="C")
                    m4 = cp.bmat([[cp.reshape(c[k] * g2, (1, 1), order="C"), row], [row.T, Q[k]]])
                    cons.append(0.5 * (m4 + m4.T) >> 0)
        if cfg.objective == "kim":
            obj = cfg.w_c * c[0] - cfg.w_q * cp.log_det(Q[0]) + cfg.w_nu * cp.sum(nu)
        else:
            obj = cfg.w_nu * cp.sum(nu) - cfg.w_c * cp.sum(c)
        # Compiled now, or loaded compiled with its own Variables and Parameters.
        self.problem, (self.lam, self.F, self.Q, self.Y, self.c, self.between_gap2) = compiled(
            cp.Problem(cp.Minimize(obj), cons),
            (self.lam, self.F, self.Q, self.Y, self.c, self.between_gap2),
            solver=cfg.solver,
            solver_opts={},
        )

    def set_wind(self, w_max: float) -> bool:
        """Set the wind bound; False when the wind alone reaches an obstacle between nodes."""
        for F, val in zip(self.F, disturbance_channels(self.scenario, self.cfg, w_max)):
            F.value = val
        ok = True
        for g2, gap, scale, tau in self.between_gap2:
            room = gap - position_wind_radius(self.scenario, w_max, tau) * scale
            ok &= room > 0
            g2.value = max(room, 0.0) ** 2
        return bool(ok)

    def solve(self, lam: float, w_max: float) -> SolveRecord:
        """Solve at (lambda, w_max); the variables hold the solution when the status is accepted."""
        return self.solve_all([lam], w_max, workers=1)[0][0]

    def solve_all(
        self, lams: typing.Sequence[float], w_max: float, workers: int | None = None
    ) -> list[tuple[SolveRecord, tuple[np.ndarray, np.ndarray, np.ndarray] | None]]:
        """Solve at each lambda with w_max: per lambda its record and, when accepted, its
        `solution()`. The solver runs on `workers` threads at once (default one per core; it
        releases the GIL); each SDP is set up and read back here, in order, so every solve
        is the one `solve` would make."""
        if not self.set_wind(w_max):
            status = "infeasible (between-node wind reach)"
            return [
                (
                    SolveRecord(lam=lam, w_max=w_max, status=status, objective=np.inf, solve_s=0.0),
                    None,
                )
                for lam in map(float, lams)
            ]
        jobs = []  # (lam, problem data, solving chain, inverse data or a set-up error, set-up s)
        for lam in map(float, lams):
            t0 = time.perf_counter()
            self.lam.value = lam
            try:
                jobs.append((lam, *self.problem.get_problem_data(self.cfg.solver, solver_opts={})))
            except cp.error.SolverError as err:
                jobs.append((lam, None, None, err))
            jobs[-1] += (time.perf_counter() - t0,)

        def run(job: tuple) -> tuple[Any, float]:
            _, data, chain, _, _ = job
            if chain is None:
                return None, 0.0
            t0 = time.perf_counter()
            solution = chain.solve_via_data(self.problem, data, False, False, {})  # no warm start
            return solution, time.perf_counter() - t0

        pool = ThreadPoolExecutor(max(1, min(workers or cpu_count(), len(jobs))))
        try:
            raw = list(pool.map(run, jobs))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        out = []
        for (lam, _, chain, inverse, setup_s), (solution, solve_s) in zip(jobs, raw):
            t0 = time.perf_counter()
            try:
                if chain is None:
                    raise inverse
                self.problem.unpack_results(solution, chain, inverse)
                status = self.problem.status
            except cp.error.SolverError as err:
                status = f"solver_error ({err})".splitlines()[0]
            value = self.problem.value if status in ACCEPTED else np.inf
            seconds = setup_s + solve_s + time.perf_counter() - t0
            log.info("funnel SDP: lam=%.4f w=%.4g %s in %.2f s", lam, w_max, status, seconds)
            record = SolveRecord(
                lam=lam, w_max=w_max, status=status, objective=float(value), solve_s=seconds
            )
            out.append((record, self.solution() if status in ACCEPTED else None))
        return out

    def solution(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Q (K,6,6), c (K,), gains (N,3,6)) of the last accepted solve."""
        Q = np.stack([0.5 * (q.value + q.value.T) for q in self.Q])
        gains = np.stack([y.value @ np.linalg.inv(Q[k]) for k, y in enumerate(self.Y)])
        return Q, np.asarray(self.c.value, float), gains


@dataclass(frozen=True, kw_only=True)
class Funnel:
    """A synthesised funnel with its independent certificate.

    The certified sets are {eta : c_k eta' Q_k^-1 eta <= 1} with c the *tightened* levels
    1/s_k (>= the solver's c_solver); u = u_nom + gains (x - x_nom) in interval k."""

    label: str  # "discrete" (exact ZOH deviation map) or "thesis" (finite-difference, comparison)
    t: np.ndarray  # (K,), s
    x_nom: np.ndarray  # (K, 6)
    u_nom: np.ndarray  # (K, 3)
    Q: np.ndarray  # (K, 6, 6)
    c: np.ndarray  # (K,), tightened levels 1/s_k
    c_solver: np.ndarray  # (K,)
    gains: np.ndarray  # (N, 3, 6)
    F: np.ndarray  # (6, m_total), the disturbance channels side by side
    channel_sizes: tuple[int, ...]
    dt: float
    alpha: float
    lam: float
    w_max: float
    channel: str
    wind_class: str
    certificate: Certificate
    solves: tuple[SolveRecord, ...] = ()

    @property
    def certified(self) -> bool:
        return self.certificate.certified

    def to_dataframe(self) -> pd.DataFrame:
        """One row per node: k, t, c, volume, pos_semi_axis_max, clearance_min,
        thrust_margin_min, step_check."""
        cert = self.certificate
        K = len(self.t)
        shape = self.Q / self.c[:, None, None]
        unit_ball = np.pi**3 / scipy.special.gamma(4.0)
        volume = unit_ball * np.sqrt(np.maximum(np.linalg.det(shape), 0.0))
        semi = np.sqrt(np.linalg.eigvalsh(shape[:, :3, :3])[:, -1])
        between = np.append(cert.clearance_between, np.inf)
        return pd.DataFrame(
            {
                "k": np.arange(K),
                "t": self.t,
                "c": self.c,
                "volume": volume,
                "pos_semi_axis_max": semi,
                "clearance_min": np.minimum(cert.clearance_node, between),
                "thrust_margin_min": np.append(cert.thrust_margin, np.nan),
                "step_check": np.append(cert.step_check, np.nan),
            }
        )

    def to_npz(self, path: Path) -> None:
        np.savez(
            path,
            x_nom=self.x_nom,
            u_nom=self.u_nom,
            t=self.t,
            Q=self.Q,
            c=self.c,
            c_solver=self.c_solver,
            gains=self.gains,
            F=self.F,
            channel_sizes=np.array(self.channel_sizes),
            dt=self.dt,
            alpha=self.alpha,
            lam=self.lam,
            w_max=self.w_max,
            channel=self.channel,
            wind_class=self.wind_class,
            certified=self.certified,
            label=self.label,
        )


def certify_solution(
    scenario: Scenario,
    cfg: FunnelConfig,
    x_nom: np.ndarray,
    u_nom: np.ndarray,
    Q: np.ndarray,
    c: np.ndarray,
    gains: np.ndarray,
    lam: float,
    w_max: float,
    levels: np.ndarray | None = None,
) -> Certificate:
    """The independent certificate of (Q, c, gains) under the configured wind at w_max."""
    return certify(
        scenario,
        x_nom,
        u_nom,
        Q,
        c,
        gains,
        disturbance_channels(scenario, cfg, w_max),
        cfg.alpha,
        lam,
        wind_basis(cfg),
        lambda tau: position_wind_radius(scenario, w_max, tau),
        cfg.check_between,
        levels,
    )


def build_funnel(
    scenario: Scenario,
    cfg: FunnelConfig,
    x_nom: np.ndarray,
    u_nom: np.ndarray,
    Q: np.ndarray,
    c_solver: np.ndarray,
    gains: np.ndarray,
    lam: float,
    w_max: float,
    cert: Certificate,
    solves: tuple[SolveRecord, ...],
    label: str = "discrete",
) -> Funnel:
    channels = disturbance_channels(scenario, cfg, w_max)
    return Funnel(
        label=label,
        t=scenario.dt * np.arange(len(x_nom)),
        x_nom=x_nom,
        u_nom=u_nom,
        Q=Q,
        c=1.0 / cert.levels,
        c_solver=c_solver,
        gains=gains,
        F=np.hstack(channels),
        channel_sizes=tuple(F.shape[1] for F in channels),
        dt=scenario.dt,
        alpha=cfg.alpha,
        lam=lam,
        w_max=w_max,
        channel=scenario.wind_channel,
        wind_class=cfg.wind_class,
        certificate=cert,
        solves=solves,
    )


@dataclass(frozen=True, kw_only=True)
class SynthesisOutcome:
    """Best funnel at one wind bound (None when no lambda gave a certified funnel)."""

    funnel: Funnel | None
    solves: tuple[SolveRecord, ...]
    reason: str  # why it failed ("" when certified)


def line_search(problem: FunnelProblem, w_max: float, lambdas: np.ndarray) -> SynthesisOutcome:
    """Solve for every lambda; certify the candidates best objective first."""
    records, sols = [], []
    for rec, solution in problem.solve_all(lambdas, w_max):
        records.append(rec)
        if solution is not None:
            sols.append((rec.objective, rec.lam, solution))
    if not sols:
        statuses = ", ".join(sorted({r.status for r in records}))
        return SynthesisOutcome(
            funnel=None,
            solves=tuple(records),
            reason=f"w_max={w_max:g}: solver {problem.cfg.solver} status {statuses} for every "
            f"lambda ({len(records)} tried)",
        )
    first = ""
    for _, lam, (Q, c, gains) in sorted(sols, key=lambda s: s[0]):
        cert = certify_solution(
            problem.scenario, problem.cfg, problem.x_nom, problem.u_nom, Q, c, gains, lam, w_max
        )
        if cert.certified:
            funnel = build_funnel(
                problem.scenario,
                problem.cfg,
                problem.x_nom,
                problem.u_nom,
                Q,
                c,
                gains,
                lam,
                w_max,
                cert,
                tuple(records),
            )
            return SynthesisOutcome(funnel=funnel, solves=tuple(records), reason="")
        first = first or f"best lambda {lam:.4g}: {cert.reason}"
    return SynthesisOutcome(
        funnel=None,
        solves=tuple(records),
        reason=f"w_max={w_max:g}: not certified ({len(sols)} of {len(records)} lambdas solved, "
        f"{first})",
    )


def synthesize(
    scenario: Scenario, x_nom: np.ndarray, u_nom: np.ndarray, cfg: FunnelConfig
) -> tuple[SynthesisOutcome, FunnelProblem]:
    """Line search at cfg.w_max; then, if allowed and it failed, bisect the wind bound for the
    largest certifiable one (coarser line search inside the bisection). A failed or reduced
    outcome's reason names every bound tried, with its outcome."""
    problem = FunnelProblem(scenario, x_nom, u_nom, cfg)
    outcome = line_search(problem, cfg.w_max, cfg.lambdas())
    if outcome.funnel is not None or not cfg.bisect_wind:
        return outcome, problem
    lo, hi, best = 0.0, cfg.w_max, None
    solves = list(outcome.solves)
    tried = [outcome.reason]
    coarse = cfg.lambdas()[:: max(1, cfg.lambda_grid // 4)]
    for _ in range(cfg.bisect_steps):
        mid = 0.5 * (lo + hi)
        trial = line_search(problem, mid, coarse)
        solves.extend(trial.solves)
        tried.append(trial.reason or f"w_max={mid:g}: certified (lambda {trial.funnel.lam:.4g})")
        if trial.funnel is not None:
            lo, best = mid, trial
        else:
            hi = mid
    history = "; ".join(tried)
    if best is None:
        reason = f"no bound certified, tried {history}"
        return SynthesisOutcome(funnel=None, solves=tuple(solves), reason=reason), problem
    final = line_search(problem, lo, cfg.lambdas())
    solves.extend(final.solves)
    if final.funnel is None:
        final = best
    funnel = dataclasses.replace(final.funnel, solves=tuple(solves))
    reason = (
        f"w_max={cfg.w_max:g} not certifiable; largest certified bound {lo:.4g}, tried {history}"
    )
    return SynthesisOutcome(funnel=funnel, solves=tuple(solves), reason=reason), problem
