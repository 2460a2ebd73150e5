"""Receding-horizon SCP (`jaxscp.strategies.replanning.RecedingScp`: plain, half-space walls,
WARC) flown in closed loop over a batch of winds, in JAX.

At node k every sample re-solves the SCP over its remaining horizon R = N - k from its observed
state, its first force fixed to the one the ramp has reached and its last at u_final, linearised
about its own previous plan (warm start: that plan shifted one stage, the observed state in
front), iterating convex subproblems to the stopping test of `jaxscp.scp.converged`. Each
subproblem is the one `jaxscp.scp.ConvexSubproblem` builds (trust, fuel, l1 virtual control,
squared obstacle slack at the nodes and `points_per_interval` inner points, l1 trust region,
boxes, wall slack, the goal as a hard constraint or as the exact l1 penalty), written in stage
form: stage i holds s_i = (X_i, U_i) (9,), every row couples stages i and i + 1 only,

    minimise  sum_i 1/2 s_i' P_i s_i + q_i' s_i + g(r),   r_i = G0_i s_i + G1_i s_{i+1} + c_i,

with g separable over row blocks, each with a closed-form prox: dynamics and an exact goal
(soft threshold), fuel (block soft threshold: the second-order cone, exactly), trust region
(projection on the l1 ball), boxes and a hard goal (clip), obstacles (squared hinge), walls
(hinge). Fixed entries (X_0, U_0, U_R, state components pinned by equal bounds, the stages
past R of the padded horizon) are held at their values. Every matrix is per sample, so every
sample factorises its own P + A' H A, which is block tridiagonal: a block Cholesky
factorisation over the stages (9 x 9 blocks, unrolled into scalar operations that vectorise
across samples) replaces a dense one, for ADMM's x-update and for the active-set Newton polish
alike. ADMM (relaxation alpha, per-block penalties rho) finds the active set, the safeguarded
polish of `jaxscp.batched.qp` (two chains of Newton steps on the active-set model, each point
scored by its optimality residuals, only a better one kept) brings the pair to 1e-9. A round
is `iterations` ADMM iterations and a polish; a pair still above tolerance after
`retry_rounds` more rounds fails the re-solve, as a solver failure does in the cvxpy engine.

Per node and sample the status is one of STATUSES: 'ok' (converged), 'virtual_control'
(settled with virtual control), 'max_iterations', 'solver_failed' (a subproblem did not reach
tolerance; the previous plan is flown) and 'infeasible' (the observed state lies outside the
state box, where Clarabel reports infeasibility; the previous plan is flown). Horizons are
padded to N stages, so every sample runs one program.

Each flight is a state machine (`Machine`: node, SCP iteration, subproblem round) advanced one
round per step of a single `lax.while_loop`, vmapped over samples. Samples need different
numbers of SCP iterations and rounds at a node (a mean of 4 SCP iterations per node and a
maximum of 20 over 32 paper winds); nested loops over nodes, iterations and rounds would make
every sample wait for the slowest at every node, while the machine makes a chunk wait only for
its slowest flight in total (110 rounds per flight on average, 197 at most).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.batched.qp import project_l1_ball
from jaxscp.config import ConfigError, Scenario, ScpConfig
from jaxscp.dynamics import NU, NX
from jaxscp.simulate import SubstepMaps, propagate_interval, saturate
from jaxscp.subproblem import form, grown_obstacles, linearize
from jaxscp.trajectory import Trajectory

NS = NX + NU  # entries per stage, s_i = (X_i, U_i)
BIG = 1.0e20  # bound of an inactive row
STATUSES = ("ok", "virtual_control", "max_iterations", "solver_failed", "infeasible")
OK, VIRTUAL, MAX_ITER, FAILED, INFEASIBLE = range(len(STATUSES))


@dataclass(frozen=True, kw_only=True)
class RecedingSettings:
    """Penalties, iteration budgets and tolerances of the batched receding solver."""

    rho_dyn: float = 1.0e3  # dynamics and goal rows (near-equalities)
    rho_fuel: float = 1.0
    rho_trust: float = 1.0
    rho_box: float = 10.0  # (1.0 stalls where a plan rides a state bound)
    rho_obs: float = 30.0  # (100: 18 % more rounds per flight on the paper's winds)
    rho_wall: float = 1.0e2
    alpha: float = 1.6  # over-relaxation
    iterations: int = 60  # ADMM iterations per round (warm-started)
    polish_steps: int = 3  # Newton steps per polish chain (two chains) on a first round; the
    # polish runs until every sample of a chunk is within tolerance, so they cost every sample
    retry_polish_steps: int = 6  # on later rounds (3 leaves some last-node WARC subproblems
    # unsolved)
    retry_rounds: int = 66  # more rounds before a subproblem fails (~4,000 ADMM iterations)
    sigma: float = 1.0e7  # augmented-Lagrangian penalty of the polish's equalities
    eps_abs: float = 1.0e-9
    eps_rel: float = 1.0e-9
    feas_tol: float = 1.0e-7  # observed state against its box
    chunk: int = 64  # samples per vmapped chunk


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Plant:
    """What every sample shares: the scenario's maps, bounds, obstacles and weights."""

    A: jax.Array  # (6, 6), FOH map of one interval
    B_minus: jax.Array  # (6, 3)
    B_plus: jax.Array  # (6, 3)
    z: jax.Array  # (6,), gravity
    iA: jax.Array  # (P, 3, 6), positions at the inner points
    iB_minus: jax.Array  # (P, 3, 3)
    iB_plus: jax.Array  # (P, 3, 3)
    iz: jax.Array  # (P, 3)
    frac: jax.Array  # (P,), tau / dt of the inner points
    lo: jax.Array  # (9,), box of a stage (x_min, u_min)
    hi: jax.Array  # (9,)
    pinned: jax.Array  # (9,) bool, state components pinned by equal bounds
    x_final: jax.Array  # (6,)
    u_final: jax.Array  # (3,)
    wall_n: jax.Array  # (W, 3)
    wall_b: jax.Array  # (W,)
    rho: jax.Array  # (m_s,), per row of a stage
    warc: jax.Array  # (), 1.0: the WARC correction enters every remaining interval
    weights: dict  # w_trust, w_fuel, w_virtual, w_terminal, w_terminal_exact, w_slack, w_wall
    obstacles: tuple = dataclasses.field(metadata=dict(static=True))  # `grown_obstacles`
    linearization: str = dataclasses.field(metadata=dict(static=True))
    tie_break_direction: tuple = dataclasses.field(metadata=dict(static=True))
    trust_radius: float = dataclasses.field(metadata=dict(static=True))
    fix_u_final: bool = dataclasses.field(metadata=dict(static=True))
    hard_terminal: bool = dataclasses.field(metadata=dict(static=True))
    tol_step: float = dataclasses.field(metadata=dict(static=True))
    tol_cost: float = dataclasses.field(metadata=dict(static=True))
    tol_virtual: float = dataclasses.field(metadata=dict(static=True))
    max_iterations: int = dataclasses.field(metadata=dict(static=True))


def _layout(J: int, P: int, W: int) -> dict[str, slice]:
    """Row blocks of a stage."""
    sizes = [("dyn", NX), ("fuel", NU), ("trust", 3), ("box", NS), ("term", NX)]
    sizes += [("obs", J * (1 + P)), ("wall", W)]
    out, start = {}, 0
    for name, n in sizes:
        out[name] = slice(start, start + n)
        start += n
    out["m"] = slice(0, start)
    return out


def check_supported(scenario: Scenario, config: ScpConfig) -> None:
    """ConfigError (one line, naming the field) for what the batched receding solver does not
    solve; `montecarlo.receding_backend = 'cvxpy'` flies every receding case."""
    hint = "(montecarlo.receding_backend = 'cvxpy' flies it)"
    for field in ("thrust_min", "thrust_max", "tilt_max_deg"):
        if getattr(scenario, field) is not None:
            raise ConfigError(
                f"scenario.{field}: the batched receding solver has no {field} bound {hint}"
            )
    if config.obstacle_linearization != "signed_distance":  # the barrier's rows leave some
        # subproblems unsolved within the rounds
        raise ConfigError(
            f"scp.obstacle_linearization: the batched receding solver has 'signed_distance' "
            f"rows only {hint}"
        )
    if scenario.u_final is None:
        raise ConfigError(f"scenario.u_final: the batched receding solver needs it fixed {hint}")


def make_plant(
    scenario: Scenario,
    config: ScpConfig,
    settings: RecedingSettings,
    walls: tuple = (),
    warc: bool = False,
    terminal: str = "exact",
) -> Plant:
    """The shared data of a receding variant (walls: `jaxscp.scp.HalfSpace`s)."""
    s = scenario
    check_supported(s, config)
    if terminal not in ("hard", "exact"):
        raise ValueError(f"terminal: must be 'hard' or 'exact', got {terminal!r}")
    fm = form(s, config, s.n_intervals)
    Pn, intra = len(fm.taus), fm.inner
    # One inert wall row when there is none: every variant shares one compiled program.
    wall_n = np.array([w.normal for w in walls] or [(0.0, 0.0, 0.0)], float)
    wall_b = np.array([w.offset for w in walls] or [BIG], float)
    J, W = len(s.obstacles), len(wall_n)
    lay = _layout(J, Pn, W)
    rho = np.zeros(lay["m"].stop)
    rho[lay["dyn"]] = rho[lay["term"]] = settings.rho_dyn
    rho[lay["fuel"]] = settings.rho_fuel
    rho[lay["trust"]] = settings.rho_trust
    rho[lay["box"]] = settings.rho_box
    rho[lay["obs"]] = settings.rho_obs
    rho[lay["wall"]] = settings.rho_wall
    lo = np.concatenate([fm.x_min, fm.u_min])
    hi = np.concatenate([fm.x_max, fm.u_max])
    pinned = np.concatenate([fm.x_min == fm.x_max, np.zeros(NU, bool)])
    c = config
    f = jnp.asarray
    return Plant(
        A=f(fm.A),
        B_minus=f(fm.B_minus),
        B_plus=f(fm.B_plus),
        z=f(fm.z_gravity),
        iA=f(intra.A[:, :3]).reshape(Pn, 3, NX),
        iB_minus=f(intra.B_minus[:, :3]).reshape(Pn, 3, NU),
        iB_plus=f(intra.B_plus[:, :3]).reshape(Pn, 3, NU),
        iz=f(intra.z[:, :3]).reshape(Pn, 3),
        frac=f(fm.taus / s.dt),
        lo=f(lo),
        hi=f(hi),
        pinned=f(pinned),
        x_final=f(np.asarray(s.x_final, float)),
        u_final=f(np.asarray(s.u_final, float)),
        wall_n=f(wall_n.reshape(W, 3)),
        wall_b=f(wall_b.reshape(W)),
        rho=f(rho),
        weights={
            k: f(getattr(fm, k))
            for k in (
                "w_trust",
                "w_fuel",
                "w_virtual",
                "w_terminal",
                "w_terminal_exact",
                "w_slack",
                "w_wall",
            )
        },
        obstacles=grown_obstacles(s, c, 0.0),
        linearization=c.obstacle_linearization,
        tie_break_direction=tuple(float(v) for v in c.tie_break_direction),
        trust_radius=fm.trust_radius,
        fix_u_final=True,
        hard_terminal=terminal == "hard",
        warc=f(1.0 if warc else 0.0),
        tol_step=float(c.tol_step),
        tol_cost=float(c.tol_cost),
        tol_virtual=float(c.tol_virtual),
        max_iterations=int(c.max_iterations),
    )


# ----------------------------------------------------------------------------------------------
# Block-tridiagonal Cholesky with unrolled 9 x 9 blocks.


def _chol(M: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small SPD M (n, n) in scalar operations."""
    n = M.shape[-1]
    L = [[jnp.zeros((), M.dtype)] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(jnp.maximum(M[j, j] - sum((L[j][k] ** 2 for k in range(j)), 0.0), 1e-300))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) / d
    return jnp.stack([jnp.stack(row) for row in L])


def _lower_solve(L: jax.Array, b: jax.Array) -> jax.Array:
    """L^-1 b for lower-triangular L (n, n), b (n,) or (n, k)."""
    n = L.shape[-1]
    y = []
    for i in range(n):
        acc = b[i] - sum((L[i, k] * y[k] for k in range(i)), 0.0)
        y.append(acc / L[i, i])
    return jnp.stack(y)


def block_factor(D: jax.Array, E: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Block Cholesky of the SPD block-tridiagonal matrix with diagonal blocks D (K, 9, 9) and
    super-diagonal blocks E (K, 9, 9) (E_i couples stages i and i + 1; E_{K-1} unused): the
    inverses of the diagonal factors Li (K, 9, 9), Li_i = L_i^-1, and the sub-diagonal blocks
    Wt (K, 9, 9), Wt_i = L_{i-1}^-1 E_{i-1}. (The inverses turn every solve with the factors
    into matrix-vector products.)"""
    E_prev = jnp.concatenate([jnp.zeros_like(E[:1]), E[:-1]])
    eye = jnp.eye(NS, dtype=D.dtype)

    def step(Li_prev, inputs):
        D_i, E_i, first = inputs
        Wt = jnp.where(first, 0.0, Li_prev @ E_i)
        Li = _lower_solve(_chol(D_i - Wt.T @ Wt), eye)
        return Li, (Li, Wt)

    first = jnp.arange(D.shape[0]) == 0
    _, (Li, Wt) = jax.lax.scan(step, eye, (D, E_prev, first))
    return Li, Wt


def block_solve(Li: jax.Array, Wt: jax.Array, b: jax.Array) -> jax.Array:
    """Solve M x = b (K, 9) with the factors of `block_factor`."""

    def fwd(y_prev, inputs):
        Li_i, Wt_i, b_i = inputs
        y = Li_i @ (b_i - Wt_i.T @ y_prev)
        return y, y

    _, y = jax.lax.scan(fwd, jnp.zeros(NS, b.dtype), (Li, Wt, b), unroll=True)
    Wt_next = _next(Wt)

    def bwd(x_next, inputs):
        Li_i, Wt_n, y_i = inputs
        x = Li_i.T @ (y_i - Wt_n @ x_next)
        return x, x

    _, x = jax.lax.scan(bwd, jnp.zeros(NS, b.dtype), (Li, Wt_next, y), reverse=True, unroll=True)
    return x


# ----------------------------------------------------------------------------------------------
# The subproblem in stage form.


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Stages:
    """One sample's subproblem; stage i is node k + i, stages past R are inert."""

    G0: jax.Array  # (K, m, 9)
    G1: jax.Array  # (K, m, 9)
    c: jax.Array  # (K, m), fixed entries' contribution included
    P: jax.Array  # (K, 9), diagonal
    q: jax.Array  # (K, 9)
    free: jax.Array  # (K, 9), 1.0 where the entry is a variable
    s_fix: jax.Array  # (K, 9), values of the fixed entries (0 on free ones)
    lo: jax.Array  # (K, 9), box rows
    hi: jax.Array  # (K, 9)
    obs_b: jax.Array  # (K, J (1 + P))
    wall_b: jax.Array  # (K, W)
    interval_on: jax.Array  # (K,), 1.0 on stages 0..R-1 (dynamics rows)
    inner_on: jax.Array  # (K,), 1.0 on stages 1..R (trust, node obstacle and wall rows)
    obs0: jax.Array  # (K, J (1 + P), 9), obstacle rows' coefficients of stage i
    obs1: jax.Array  # (K, J (1 + P), 3), and of U_{i+1}
    fuel_on: jax.Array  # (K,), 1.0 on stages 1..R-1 (the fuel rows that vary)
    term_on: jax.Array  # (K,), 1.0 on stage R


def build_stages(
    plant: Plant, ref: jax.Array, R: jax.Array, x_obs: jax.Array, z_off: jax.Array
) -> Stages:
    """The subproblem linearised about the reference (K, 9) over R remaining intervals from
    x_obs, the first force ref[0, 6:], z_off (6,) added to every interval's affine term."""
    K = ref.shape[0]
    Pn, J, W = plant.iA.shape[0], len(plant.obstacles), plant.wall_n.shape[0]
    lay = _layout(J, Pn, W)
    m = lay["m"].stop
    i = jnp.arange(K)
    active = i <= R  # stages 0..R
    interval = i < R  # intervals 0..R-1
    inner = (i >= 1) & active
    w = plant.weights

    # Fixed entries: X_0, U_0, U_R, pinned state components, everything past R.
    fixed = jnp.zeros((K, NS), bool)
    fixed = fixed.at[0].set(True)
    fixed = fixed | (plant.pinned[None] & active[:, None])
    fixed = fixed | ((i == R)[:, None] & (jnp.arange(NS) >= NX)[None])
    fixed = fixed | ~active[:, None]
    s_fix = jnp.zeros((K, NS))
    s_fix = s_fix.at[0].set(jnp.concatenate([x_obs, ref[0, NX:]]))
    s_fix = jnp.where(plant.pinned[None] & (i >= 1)[:, None], plant.lo[None], s_fix)
    s_fix = jnp.where(
        ((i == R)[:, None] & (jnp.arange(NS) >= NX)[None]),
        jnp.concatenate([jnp.zeros(NX), plant.u_final])[None],
        s_fix,
    )
    s_fix = jnp.where(fixed & active[:, None], s_fix, 0.0)
    free = (~fixed).astype(float)

    G0 = jnp.zeros((K, m, NS))
    G1 = jnp.zeros((K, m, NS))
    c = jnp.zeros((K, m))
    on = interval.astype(float)[:, None, None]
    d = lay["dyn"]
    G0 = G0.at[:, d, :NX].set(-plant.A * on).at[:, d, NX:].set(-plant.B_minus * on)
    G1 = G1.at[:, d, :NX].set(jnp.eye(NX) * on).at[:, d, NX:].set(-plant.B_plus * on)
    c = c.at[:, d].set(-(plant.z + z_off)[None] * on[:, :, 0])
    fuel_on = (interval & (i >= 1)).astype(float)
    G0 = G0.at[:, lay["fuel"], NX:].set(jnp.eye(NU) * fuel_on[:, None, None])
    t_on = inner.astype(float)
    G0 = G0.at[:, lay["trust"], :3].set(jnp.eye(3) * t_on[:, None, None])
    c = c.at[:, lay["trust"]].set(-ref[:, :3] * t_on[:, None])
    G0 = G0.at[:, lay["box"], :].set(jnp.eye(NS)[None] * free[:, :, None])
    lo = jnp.where(free > 0, plant.lo[None], -BIG)
    hi = jnp.where(free > 0, plant.hi[None], BIG)
    term_on = (i == R).astype(float)
    G0 = G0.at[:, lay["term"], :NX].set(jnp.eye(NX) * term_on[:, None, None])
    c = c.at[:, lay["term"]].set(-plant.x_final[None] * term_on[:, None])

    # Obstacle rows at nodes 1..R and at the inner points of intervals 0..R-1 (a . p >= b).
    x_r, u_r = ref[:, :NX], ref[:, NX:]
    u_next = jnp.concatenate([u_r[1:], u_r[-1:]])
    off = plant.iz[:, None, :] + plant.frac[:, None, None] * z_off[None, None, :3]  # (P, 1, 3)
    p_in = (
        jnp.einsum("pab,kb->pka", plant.iA, x_r)
        + jnp.einsum("pab,kb->pka", plant.iB_minus, u_r)
        + jnp.einsum("pab,kb->pka", plant.iB_plus, u_next)
        + off
    )  # (P, K, 3)
    p_all = jnp.concatenate([x_r[None, :, :3], p_in])  # (1 + P, K, 3)
    tangent = plant.x_final[:3] - x_obs[:3]
    lin = linearize(
        plant.obstacles,
        plant.linearization,
        plant.tie_break_direction,
        p_all.reshape(-1, 3),
        tangent,
        jnp,
    )
    a = lin.a.reshape(J, 1 + Pn, K, 3)
    b = lin.b.reshape(J, 1 + Pn, K) - jnp.concatenate(
        [jnp.zeros((J, 1, K)), jnp.einsum("jpka,pza->jpk", a[:, 1:], off)], axis=1
    )
    node_on = inner.astype(float)
    row_on = jnp.concatenate(
        [node_on[None], jnp.broadcast_to(interval.astype(float), (Pn, K))]
    )  # (1 + P, K)
    g0_node = jnp.zeros((J, 1, K, NS)).at[..., :3].set(a[:, :1])
    g0_in = jnp.concatenate(
        [
            jnp.einsum("jpka,pab->jpkb", a[:, 1:], plant.iA),
            jnp.einsum("jpka,pab->jpkb", a[:, 1:], plant.iB_minus),
        ],
        axis=-1,
    )
    g1_in = jnp.concatenate(
        [jnp.zeros((J, Pn, K, NX)), jnp.einsum("jpka,pab->jpkb", a[:, 1:], plant.iB_plus)],
        axis=-1,
    )
    g0_obs = jnp.concatenate([g0_node, g0_in], axis=1) * row_on[None, :, :, None]
    g1_obs = jnp.concatenate([jnp.zeros((J, 1, K, NS)), g1_in], axis=1) * row_on[None, :, :, None]
    to_rows = lambda v: jnp.moveaxis(v.reshape(J * (1 + Pn), K, *v.shape[3:]), 1, 0)  # noqa: E731
    G0 = G0.at[:, lay["obs"]].set(to_rows(g0_obs))
    G1 = G1.at[:, lay["obs"]].set(to_rows(g1_obs))
    obs_b = jnp.where(to_rows(row_on[None].repeat(J, 0)) > 0, to_rows(b), -BIG)

    # Walls n . p <= b + eps at nodes 1..R.
    G0 = G0.at[:, lay["wall"], :3].set(plant.wall_n[None] * node_on[:, None, None])
    wall_b = jnp.where(node_on[:, None] > 0, plant.wall_b[None], BIG)

    # Objective: trust on every stage 0..R, the squared goal term at stage R.
    P = jnp.where(active[:, None], 2.0 * w["w_trust"], 1.0) * jnp.ones((K, NS))
    q = jnp.where(active[:, None], -2.0 * w["w_trust"] * ref, 0.0)
    term = (term_on[:, None] * (jnp.arange(NS) < NX)[None]).astype(float)
    P = P + 2.0 * w["w_terminal"] * term
    q = q - 2.0 * w["w_terminal"] * term * jnp.concatenate([plant.x_final, jnp.zeros(NU)])
    # Fixed entries enter the rows as constants.
    s_next = _next(s_fix)
    c = c + jnp.einsum("kmn,kn->km", G0, s_fix) + jnp.einsum("kmn,kn->km", G1, s_next)
    G0 = G0 * free[:, None, :]
    G1 = G1 * _next(free)[:, None, :]
    return Stages(
        G0=G0,
        G1=G1,
        c=c,
        P=P,
        q=q * free,
        free=free,
        s_fix=s_fix,
        lo=lo,
        hi=hi,
        obs_b=obs_b,
        wall_b=wall_b,
        interval_on=interval.astype(float),
        inner_on=node_on,
        obs0=to_rows(g0_obs),
        obs1=to_rows(g1_obs)[..., NX:],
        fuel_on=fuel_on,
        term_on=term_on,
    )


def rows(plant: Plant, st: Stages, x: jax.Array) -> jax.Array:
    """r = A x + c (K, m) for the free part x (K, 9), from the rows' structure (the dense G0,
    G1 of `st` are for the factorisations)."""
    x = x * st.free
    X, U = x[:, :NX], x[:, NX:]
    X1, U1 = _next(X), _next(U)
    dyn = (X1 - X @ plant.A.T - U @ plant.B_minus.T - U1 @ plant.B_plus.T) * st.interval_on[:, None]
    obs = jnp.einsum("krn,kn->kr", st.obs0, x) + jnp.einsum("krn,kn->kr", st.obs1, U1)
    wall = (X[:, :3] @ plant.wall_n.T) * st.inner_on[:, None]
    r = [dyn, U * st.fuel_on[:, None], X[:, :3] * st.inner_on[:, None], x]
    r += [X * st.term_on[:, None], obs, wall]
    return jnp.concatenate(r, axis=-1) + st.c


def rows_T(plant: Plant, st: Stages, y: jax.Array) -> jax.Array:
    """A' y (K, 9)."""
    b = _blocks(plant, y)
    yd = b["dyn"] * st.interval_on[:, None]
    X = -yd @ plant.A + b["term"] * st.term_on[:, None]
    X = X.at[:, :3].add((b["trust"] + b["wall"] @ plant.wall_n) * st.inner_on[:, None])
    U = -yd @ plant.B_minus + b["fuel"] * st.fuel_on[:, None]
    X1, U1 = yd, -yd @ plant.B_plus + jnp.einsum("krn,kr->kn", st.obs1, b["obs"])
    out = jnp.concatenate([X, U], axis=-1) + b["box"] + jnp.einsum("krn,kr->kn", st.obs0, b["obs"])
    out = out + _prev(jnp.concatenate([X1, U1], axis=-1))
    return out * st.free


def _next(a: jax.Array) -> jax.Array:
    """Stage i + 1's entries at stage i (zero past the last)."""
    return jnp.concatenate([a[1:], jnp.zeros_like(a[:1])])


def _prev(a: jax.Array) -> jax.Array:
    """Stage i - 1's entries at stage i (zero before the first)."""
    return jnp.concatenate([jnp.zeros_like(a[:1]), a[:-1]])


def _assemble(plant: Plant, st: Stages, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Blocks of P + A' diag(h) A: the rows that couple entries (dynamics, obstacles, walls)
    contracted, the unit rows (fuel, trust, box, goal) added on the diagonal."""
    lay = _layout(len(plant.obstacles), plant.iA.shape[0], plant.wall_n.shape[0])
    coupled = np.r_[lay["dyn"], lay["obs"], lay["wall"]]
    G0, G1, hc = st.G0[:, coupled], st.G1[:, coupled], h[:, coupled, None]
    D = jnp.einsum("kmn,kmo->kno", G0 * hc, G0)
    D1 = jnp.einsum("kmn,kmo->kno", G1 * hc, G1)
    E = jnp.einsum("kmn,kmo->kno", G0 * hc, G1)
    b = _blocks(plant, h)
    unit = st.P + b["box"] * st.free
    unit = unit.at[:, :NX].add(b["term"] * st.term_on[:, None])
    unit = unit.at[:, :3].add(b["trust"] * st.inner_on[:, None])
    unit = unit.at[:, NX:].add(b["fuel"] * st.fuel_on[:, None])
    D = D + _prev(D1) + jax.vmap(jnp.diag)(unit)
    return D, E


def _dirichlet(st: Stages, D: jax.Array, E: jax.Array) -> tuple[jax.Array, jax.Array]:
    f = st.free
    f_next = _next(f)
    D = D * f[:, :, None] * f[:, None, :] + jax.vmap(jnp.diag)(1.0 - f)
    E = E * f[:, :, None] * f_next[:, None, :]
    return D, E


def _blocks(plant: Plant, v: jax.Array) -> dict[str, jax.Array]:
    J, Pn, W = len(plant.obstacles), plant.iA.shape[0], plant.wall_n.shape[0]
    return {k: v[..., s] for k, s in _layout(J, Pn, W).items() if k != "m"}


def prox(plant: Plant, st: Stages, v: jax.Array) -> jax.Array:
    """prox of g / rho at v (K, m)."""
    b, rho, w = _blocks(plant, v), _blocks(plant, plant.rho), plant.weights
    t = w["w_virtual"] / rho["dyn"]
    dyn = jnp.sign(b["dyn"]) * jnp.maximum(jnp.abs(b["dyn"]) - t, 0.0)
    f = b["fuel"]
    norm = jnp.linalg.norm(f, axis=-1, keepdims=True)
    tf = w["w_fuel"] / rho["fuel"][0]
    f = f * jnp.maximum(0.0, 1.0 - tf / jnp.maximum(norm, 1e-300))
    trust = project_l1_ball(b["trust"], plant.trust_radius)
    box = jnp.clip(b["box"], st.lo, st.hi)
    if plant.hard_terminal:
        term = jnp.zeros_like(b["term"])
    else:
        tt = w["w_terminal_exact"] / rho["term"]
        term = jnp.sign(b["term"]) * jnp.maximum(jnp.abs(b["term"]) - tt, 0.0)
    r_o, w2 = rho["obs"], 2.0 * w["w_slack"]
    o = b["obs"]
    obs = jnp.where(o >= st.obs_b, o, (r_o * o + w2 * st.obs_b) / (r_o + w2))
    tw = w["w_wall"] / rho["wall"]
    wl = b["wall"]
    wall = jnp.where(wl <= st.wall_b, wl, jnp.maximum(wl - tw, st.wall_b))
    return jnp.concatenate([dyn, f, trust, box, term, obs, wall], axis=-1)


# ----------------------------------------------------------------------------------------------
# ADMM and the safeguarded polish.


def _score(plant: Plant, st: Stages, x: jax.Array, y: jax.Array, s: RecedingSettings):
    r = rows(plant, st, x)
    prim = jnp.max(jnp.abs(r - prox(plant, st, r + y / plant.rho)))
    Px, Aty = st.P * x, rows_T(plant, st, y)
    dual = jnp.max(jnp.abs((Px + st.q + Aty) * st.free))
    sp = jnp.maximum(jnp.max(jnp.abs(r)), 1.0)
    sd = jnp.maximum(
        jnp.max(jnp.abs(jnp.concatenate([Px, Aty, st.q]) * jnp.tile(st.free, (3, 1)))), 1.0
    )
    score = jnp.maximum(prim / (s.eps_abs + s.eps_rel * sp), dual / (s.eps_abs + s.eps_rel * sd))
    return jnp.where(jnp.isfinite(score), score, jnp.inf)


def _model(plant: Plant, st: Stages, x: jax.Array, y: jax.Array, s: RecedingSettings, dyn_equal):
    """The active-set model at the pair (x, y): a function giving its gradient in row space
    at row values r, its diagonal row curvature h, and the extra stage blocks (fuel Hessian,
    trust faces) at x."""
    sig, w = s.sigma, plant.weights
    r = rows(plant, st, x)
    v = _blocks(plant, r + y / plant.rho)
    yb = _blocks(plant, y)
    rho = _blocks(plant, plant.rho)
    eq_dyn = (jnp.abs(v["dyn"]) * rho["dyn"] <= w["w_virtual"]) | dyn_equal
    if plant.hard_terminal:
        eq_term = jnp.ones_like(v["term"], bool)
    else:
        eq_term = jnp.abs(v["term"]) * rho["term"] <= w["w_terminal_exact"]
    target = jnp.clip(v["box"], st.lo, st.hi)
    at = target != v["box"]
    below = v["obs"] < st.obs_b
    tw = w["w_wall"] / rho["wall"]
    w_eq = (v["wall"] > st.wall_b) & (v["wall"] < st.wall_b + tw)
    w_lin = v["wall"] >= st.wall_b + tw
    face = jnp.sign(project_l1_ball(v["trust"], plant.trust_radius))
    t_on = jnp.sum(jnp.abs(v["trust"]), axis=-1) > plant.trust_radius
    mu = jnp.sum(face * yb["trust"], axis=-1) / jnp.maximum(jnp.sum(face**2, axis=-1), 1.0)
    w_term = w["w_terminal_exact"]

    def grad_rows(r):
        b = _blocks(plant, r)
        f = b["fuel"]
        fn = jnp.linalg.norm(f, axis=-1, keepdims=True)
        excess = jnp.sum(face * b["trust"], axis=-1) - plant.trust_radius
        return jnp.concatenate(
            [
                jnp.where(eq_dyn, yb["dyn"] + sig * b["dyn"], w["w_virtual"] * jnp.sign(v["dyn"])),
                w["w_fuel"] * f / jnp.maximum(fn, 1e-300) * (fn > 0),
                jnp.where(t_on, mu + sig * excess, 0.0)[..., None] * face,
                jnp.where(at, yb["box"] + sig * (b["box"] - target), 0.0),
                jnp.where(eq_term, yb["term"] + sig * b["term"], w_term * jnp.sign(v["term"])),
                jnp.where(below, -2.0 * w["w_slack"] * (st.obs_b - b["obs"]), 0.0),
                jnp.where(w_eq, yb["wall"] + sig * (b["wall"] - st.wall_b), w["w_wall"] * w_lin),
            ],
            axis=-1,
        )

    K = x.shape[0]
    h = jnp.concatenate(
        [
            jnp.where(eq_dyn, sig, 0.0),
            jnp.zeros((K, NU + 3)),
            jnp.where(at, sig, 0.0),
            jnp.where(eq_term, sig, 0.0),
            jnp.where(below, 2.0 * w["w_slack"], 0.0),
            jnp.where(w_eq, sig, 0.0),
        ],
        axis=-1,
    )
    f = _blocks(plant, r)["fuel"]
    fn = jnp.maximum(jnp.linalg.norm(f, axis=-1, keepdims=True), 1e-300)
    uh = f / fn
    h_fuel = w["w_fuel"] * (jnp.eye(NU) - uh[:, :, None] * uh[:, None, :]) / fn[:, :, None]
    h_fuel = h_fuel * st.fuel_on[:, None, None]
    lay = _layout(len(plant.obstacles), plant.iA.shape[0], plant.wall_n.shape[0])
    wt = jnp.einsum("ka,kan->kn", face, st.G0[:, lay["trust"]])
    extra = sig * t_on[:, None, None] * wt[:, :, None] * wt[:, None, :]
    extra = extra.at[:, NX:, NX:].add(h_fuel)  # fuel rows are U_i itself
    return grad_rows, h, extra


def _polish_step(plant: Plant, st: Stages, x, y, s: RecedingSettings, dyn_equal: jax.Array):
    """One Newton step on the active set of (x, y); the new x and duals. `dyn_equal`: every
    dynamics row held at zero, whatever the pair says (the second chain's first step)."""
    grad_rows, h, extra = _model(plant, st, x, y, s, dyn_equal)
    D, E = _assemble(plant, st, h)
    D, E = _dirichlet(st, D + extra, E)
    Li, Wt = block_factor(D, E)
    g = (st.P * x + st.q + rows_T(plant, st, grad_rows(rows(plant, st, x)))) * st.free
    x_new = x - block_solve(Li, Wt, g) * st.free
    return x_new, grad_rows(rows(plant, st, x_new))


def _keep_better(best, x, y, score):
    better = score < best[2]
    return (
        jnp.where(better, x, best[0]),
        jnp.where(better, y, best[1]),
        jnp.minimum(score, best[2]),
    )


def _polish(plant, st, x, y, s: RecedingSettings, best, P):
    """Two chains of P Newton steps from (x, y), until a pair within tolerance; the best."""

    def step(carry):
        j, xp, yp, best, _ = carry
        settled = best[2] <= 1.0
        restart = (j % P) == 0
        xp, yp = jnp.where(restart, x, xp), jnp.where(restart, y, yp)
        xp, yp = _polish_step(plant, st, xp, yp, s, dyn_equal=j == P)
        best = _keep_better(best, xp, yp, _score(plant, st, xp, yp, s))
        return j + 1, xp, yp, best, settled

    def pending(carry):
        j, _, _, _, settled = carry
        return (j < 2 * P) & ~settled

    start = (jnp.asarray(0), x, y, best, jnp.asarray(False))
    return jax.lax.while_loop(pending, step, start)[3]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RecedingFlights:
    """Closed-loop flights of a batch of n samples over N intervals with S sub-steps."""

    x: jax.Array  # (n, N + 1, 6), node states
    u_start: jax.Array  # (n, N, 3), N, applied (saturated) ramp start
    u_end: jax.Array  # (n, N, 3), N, applied ramp end
    path: jax.Array  # (n, N * S + 1, 6), states at every sub-step boundary, the start included
    saturated: jax.Array  # (n,), bool
    status: jax.Array  # (n, N), int, index into STATUSES
    iterations: jax.Array  # (n, N), SCP iterations per node
    rounds: jax.Array  # (n, N), subproblem rounds (ADMM iterations and a polish) per node
    plans: jax.Array | None  # (n, N, N + 1, 9), each node's plan (stage 0 = that node), padded

    @property
    def ok(self) -> jax.Array:
        return jnp.all(self.status == OK, axis=-1)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Qp:
    """ADMM state of one subproblem between rounds, and the best pair scored so far."""

    z: jax.Array  # (K, m), row values
    y: jax.Array  # (K, m), multipliers
    best_x: jax.Array  # (K, 9), free part
    best_y: jax.Array  # (K, m)
    best_score: jax.Array  # (), optimality residual over tolerance (<= 1: solved)
    rounds: jax.Array  # (), int, rounds run on this subproblem (0: not started)


def _qp_start(plant: Plant, st: Stages, full_x: jax.Array, y: jax.Array, s) -> Qp:
    """The subproblem's ADMM state warm-started from a plan (K, 9) and its multipliers."""
    x0 = (full_x - st.s_fix) * st.free
    z0 = prox(plant, st, rows(plant, st, x0) + y / plant.rho)
    score = _score(plant, st, x0, y, s)
    return Qp(z=z0, y=y, best_x=x0, best_y=y, best_score=score, rounds=jnp.asarray(0))


def qp_round(plant: Plant, st: Stages, qp: Qp, s: RecedingSettings) -> Qp:
    """`s.iterations` ADMM iterations from the state, then the safeguarded polish of the
    iterate; the best pair kept."""
    D, E = _dirichlet(st, *_assemble(plant, st, jnp.broadcast_to(plant.rho, st.c.shape)))
    Li, Wt = block_factor(D, E)
    rho = plant.rho

    def x_step(z, y):
        return (
            block_solve(Li, Wt, (rows_T(plant, st, rho * (z - st.c) - y) - st.q) * st.free)
            * st.free
        )

    def iterate(_, zy):
        z, y = zy
        x = x_step(z, y)
        r = s.alpha * rows(plant, st, x) + (1 - s.alpha) * z
        z = prox(plant, st, r + y / rho)
        return z, y + rho * (r - z)

    z, y = jax.lax.fori_loop(0, s.iterations, iterate, (qp.z, qp.y))
    x = x_step(z, y)
    best = _keep_better((qp.best_x, qp.best_y, qp.best_score), x, y, _score(plant, st, x, y, s))
    P = jnp.where(qp.rounds == 0, s.polish_steps, s.retry_polish_steps)
    best_x, best_y, score = _polish(plant, st, x, y, s, best, P)
    return Qp(z=z, y=y, best_x=best_x, best_y=best_y, best_score=score, rounds=qp.rounds + 1)


# ----------------------------------------------------------------------------------------------
# The closed loop: one state machine per sample.


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Machine:
    """One sample's flight between rounds: where it is (node k, SCP iteration, subproblem
    round) and what it has flown."""

    k: jax.Array  # (), int, the node being solved (N: landed)
    x: jax.Array  # (6,), the observed state at node k
    plan: jax.Array  # (K, 9), the previous node's plan shifted one stage (flown on failure)
    correction: jax.Array  # (6,), the WARC correction (0 without WARC)
    it: jax.Array  # (), int, SCP iterations done at node k
    ref: jax.Array  # (K, 9), the reference the subproblem is linearised about
    full_x: jax.Array  # (K, 9), the last subproblem's plan (the warm start)
    y: jax.Array  # (K, m), its multipliers
    fuel_prev: jax.Array  # (), N s, the last iterate's fuel
    status: jax.Array  # (), int, the last iterate's status
    qp: Qp
    u_start: jax.Array  # (N, 3), N, applied ramp start per node
    u_end: jax.Array  # (N, 3)
    saturated: jax.Array  # (N,), bool
    states: jax.Array  # (N, S, 6), states at the ends of the sub-steps
    statuses: jax.Array  # (N,), int, per node
    iterations: jax.Array  # (N,), int, SCP iterations per node
    rounds: jax.Array  # (N,), int, subproblem rounds per node (so far, at node k)
    plans: jax.Array  # (N, K, 9), each node's flown plan (size 0 when not kept)


def _shift(a: jax.Array) -> jax.Array:
    return jnp.concatenate([a[1:], a[-1:]])


def _select(flag: jax.Array, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(flag, u, v), a, b)


def _at_node(plant: Plant, c: Machine, x: jax.Array, plan: jax.Array, correction: jax.Array):
    """`c` at the start of a node: observed state x, fallback plan, WARC correction."""
    correction = correction + plant.warc * (x - plan[0, :NX])
    return dataclasses.replace(
        c,
        x=x,
        plan=plan,
        correction=correction,
        it=jnp.asarray(0),
        ref=plan.at[0, :NX].set(x),
        fuel_prev=jnp.asarray(jnp.nan, x.dtype),
        status=jnp.asarray(MAX_ITER),
        qp=dataclasses.replace(c.qp, rounds=jnp.asarray(0)),
    )


def _round(plant: Plant, wind: jax.Array, maps: SubstepMaps, s: RecedingSettings, c: Machine):
    """One subproblem round of one sample; where it closes an SCP iteration, the convergence
    test of `jaxscp.scp.converged`; where that ends the node, the interval flown."""
    N = wind.shape[0]
    K = N + 1
    R = N - c.k
    st = build_stages(plant, c.ref, R, c.x, c.correction)
    qp = _select(c.qp.rounds == 0, _qp_start(plant, st, c.full_x, c.y, s), c.qp)
    qp = qp_round(plant, st, qp, s)
    ok = qp.best_score <= 1.0
    qp_done = ok | (qp.rounds > s.retry_rounds)

    # Box rows are unit rows on x: move x onto its bounds (by at most the primal tolerance).
    new = jnp.clip(qp.best_x, st.lo, st.hi) * st.free + st.s_fix
    active = (jnp.arange(K) <= R)[:, None]
    step = jnp.max(jnp.where(active, jnp.abs(new - c.ref), 0.0))
    virtual = jnp.sum(jnp.abs(_blocks(plant, rows(plant, st, new - st.s_fix))["dyn"]))
    fuel = jnp.sum(jnp.linalg.norm(new[:, NX:], axis=-1) * (jnp.arange(K) < R))
    change = jnp.abs(c.fuel_prev - fuel) / jnp.maximum(jnp.abs(fuel), 1e-12)
    conv = (virtual <= plant.tol_virtual) & (
        (step <= plant.tol_step) | ((c.it >= 1) & (change <= plant.tol_cost))
    )
    settled = step <= plant.tol_step
    status = jnp.where(ok, jnp.where(conv, OK, jnp.where(settled, VIRTUAL, MAX_ITER)), FAILED)
    it = c.it + 1
    node_done = qp_done & (conv | settled | ~ok | (it >= plant.max_iterations))
    iterated = dataclasses.replace(
        c,
        it=it,
        ref=jnp.where(ok, new, c.ref),
        full_x=new,
        y=qp.best_y,
        fuel_prev=fuel,
        status=status,
        qp=dataclasses.replace(qp, rounds=jnp.asarray(0)),
    )
    nxt = _select(qp_done, iterated, dataclasses.replace(c, qp=qp))
    nxt = dataclasses.replace(nxt, rounds=nxt.rounds + (jnp.arange(N) == c.k))

    # The node's end: fly its plan (the previous one where none), move on to node k + 1.
    infeasible = ~jnp.all((c.x >= plant.lo[:NX] - s.feas_tol) & (c.x <= plant.hi[:NX] + s.feas_tol))
    has_plan = ok & ~infeasible
    flown = jnp.where(has_plan, new, c.plan)
    u_a, sat_a = saturate(flown[0, NX:], maps)
    u_b, sat_b = saturate(flown[1, NX:], maps)
    w = jax.lax.dynamic_index_in_dim(wind, jnp.minimum(c.k, N - 1), keepdims=False)
    states = propagate_interval(c.x, u_a, u_b, w, maps)
    here = jnp.arange(N) == c.k
    put = lambda rec, v: jnp.where(here.reshape(-1, *[1] * v.ndim), v[None], rec)  # noqa: E731
    landed = dataclasses.replace(
        nxt,
        k=c.k + 1,
        full_x=_shift(new),
        y=_shift(qp.best_y).at[-1].set(0.0),
        u_start=put(c.u_start, u_a),
        u_end=put(c.u_end, u_b),
        saturated=put(c.saturated, sat_a | sat_b),
        states=put(c.states, states),
        statuses=put(c.statuses, jnp.where(infeasible, INFEASIBLE, status)),
        iterations=put(c.iterations, it),
        plans=put(c.plans, flown) if c.plans.shape[0] else c.plans,
    )
    landed = _at_node(plant, landed, states[-1], _shift(flown), c.correction)
    return _select(c.k < N, _select(node_done, landed, nxt), c)


def fly_one(
    plant: Plant,
    nominal: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    s: RecedingSettings,
    keep_plans: bool = False,
) -> RecedingFlights:
    """One sample's flight through wind (N, S, 3); nominal (N + 1, 9) the plan at node 0.

    The flight is a state machine advanced one subproblem round at a time, so that under vmap
    a sample that needs more SCP iterations or ADMM rounds at one node holds up the others
    only by its total over the flight, not by the slowest sample's count at every node."""
    N, S = wind.shape[0], maps.n_substeps
    K, m = N + 1, plant.rho.shape[0]
    zeros_qp = Qp(
        z=jnp.zeros((K, m)),
        y=jnp.zeros((K, m)),
        best_x=jnp.zeros((K, NS)),
        best_y=jnp.zeros((K, m)),
        best_score=jnp.asarray(jnp.inf),
        rounds=jnp.asarray(0),
    )
    start = Machine(
        k=jnp.asarray(0),
        x=x0,
        plan=nominal,
        correction=jnp.zeros(NX),
        it=jnp.asarray(0),
        ref=nominal,
        full_x=nominal,
        y=jnp.zeros((K, m)),
        fuel_prev=jnp.asarray(jnp.nan),
        status=jnp.asarray(MAX_ITER),
        qp=zeros_qp,
        u_start=jnp.zeros((N, NU)),
        u_end=jnp.zeros((N, NU)),
        saturated=jnp.zeros(N, bool),
        states=jnp.zeros((N, S, NX)),
        statuses=jnp.zeros(N, int),
        iterations=jnp.zeros(N, int),
        rounds=jnp.zeros(N, int),
        plans=jnp.zeros((N if keep_plans else 0, K, NS)),
    )
    start = _at_node(plant, start, x0, nominal, start.correction)
    end = jax.lax.while_loop(lambda c: c.k < N, partial(_round, plant, wind, maps, s), start)
    return RecedingFlights(
        x=jnp.concatenate([x0[None], end.states[:, -1]]),
        u_start=end.u_start,
        u_end=end.u_end,
        path=jnp.concatenate([x0[None], end.states.reshape(N * S, -1)]),
        saturated=jnp.any(end.saturated),
        status=end.statuses,
        iterations=end.iterations,
        rounds=end.rounds,
        plans=end.plans if keep_plans else None,
    )


def _fly_chunked(plant, nominal, x0, wind, maps, settings, keep_plans):
    """`fly_one` vmapped over winds (n, N, S, 3) in chunks of `settings.chunk` samples in turn;
    the batch is padded to whole chunks (repeating the last wind) and cut back."""
    n = wind.shape[0]
    size = min(settings.chunk, n)
    pad = -n % size
    w_all = jnp.concatenate([wind, jnp.broadcast_to(wind[-1:], (pad, *wind.shape[1:]))])

    def one(w_c):
        return jax.vmap(fly_one, in_axes=(None, None, None, 0, None, None, None))(
            plant, nominal, x0, w_c, maps, settings, keep_plans
        )

    out = jax.lax.map(one, w_all.reshape(-1, size, *wind.shape[1:]))
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:])[:n], out)


@partial(jax.jit, static_argnames=("settings", "keep_plans"))
def fly_batch(
    plant: Plant,
    nominal: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: RecedingSettings,
    keep_plans: bool = False,
) -> RecedingFlights:
    """The closed loop of every wind (n, N, S, 3), the sample axis split evenly across the
    visible devices (one XLA host device per core on CPU: see the CLI), each flying its share
    in chunks; padded to a multiple of the device count and cut back."""
    devices = jax.devices()
    if len(devices) == 1:
        return _fly_chunked(plant, nominal, x0, wind, maps, settings, keep_plans)
    n = wind.shape[0]
    pad = -n % len(devices)
    w_all = jnp.concatenate([wind, jnp.broadcast_to(wind[-1:], (pad, *wind.shape[1:]))])
    mesh = jax.sharding.Mesh(np.array(devices), ("samples",))
    spec, shared = jax.sharding.PartitionSpec("samples"), jax.sharding.PartitionSpec()

    def local(plant, nominal, x0, w, maps):
        return _fly_chunked(plant, nominal, x0, w, maps, settings, keep_plans)

    out = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(shared, shared, shared, spec, shared),
        out_specs=spec,
        check_vma=False,
    )(plant, nominal, x0, w_all, maps)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


def batched_receding_flights(
    scenario: Scenario,
    scp_config: ScpConfig,
    nominal: Trajectory,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: RecedingSettings = RecedingSettings(),
    *,
    walls: tuple = (),
    warc: bool = False,
    terminal: str = "exact",
    keep_plans: bool = False,
) -> RecedingFlights:
    """Closed-loop `RecedingScp` flights (plain, `walls`, `warc`) of n samples through their
    winds (n, N, S, 3) from the scenario's initial state, as `jaxscp.closed_loop.fly` flies
    one with the cvxpy engine."""
    N, S = scenario.n_intervals, maps.n_substeps
    wind = jnp.asarray(wind, dtype=float)
    if wind.ndim != 4 or wind.shape[1:] != (N, S, 3):
        raise ValueError(f"wind: expected shape (n, {N}, {S}, 3), got {wind.shape}")
    plant = make_plant(scenario, scp_config, settings, walls, warc, terminal)
    nom = jnp.concatenate([jnp.asarray(nominal.x, float), jnp.asarray(nominal.u, float)], axis=1)
    x0 = jnp.asarray(scenario.x_init, dtype=float)
    return fly_batch(plant, nom, x0, wind, maps, settings, keep_plans)
