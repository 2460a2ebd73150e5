"""A batched fixed-structure ADMM solver for the tracking-style SCP subproblem.

The subproblem of `jaxscp.scp.ConvexSubproblem` (soft terminal, no walls, free end controls) is
rebuilt here from the scenario, the SCP settings and the reference, in the form

    minimise  1/2 x'Px + q'x + g(Ax + c),   c = c0 + C x_obs,

where x holds the free entries of (X_1..X_H, U_0..U_H): X_0 = x_obs and the state components
pinned by equal box bounds are eliminated. P is diagonal (trust region and soft terminal
penalties) and g is separable over row blocks, each with a closed-form prox:

    dyn    X_{i+1} - A X_i - B- U_i - B+ U_{i+1} - z   w_virtual ||.||_1  (soft threshold)
    fuel   U_i, i < H                                  w_fuel ||.||_2     (block soft threshold,
                                                       the prox of the second-order-cone epigraph)
    trust  X_i[:3] - x_ref_i[:3], i >= 1               indicator of the l1 ball (projection)
    box    x                                           indicator of the box (clip)
    obs    a . p at nodes and intermediate points      w_slack max(0, b - .)^2 (closed form)

Constraints on X_0 alone (its box and trust row) do not involve x: they are checked directly and
a violation marks the sample infeasible, as Clarabel would report it. Every matrix depends on the
node only (never on the sample), so (P + A'RA)^-1 is formed once per node and shared by all
samples; the iteration is OSQP's (relaxation alpha, per-row penalties rho) with g's prox in place
of the projection. Horizons shorter than `horizon` are padded with inactive stages (unit
curvature, zero rows), so every node of a run shares one layout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.config import Scenario, ScpConfig
from jaxscp.dynamics import NU, NX, foh_map, intra_interval_maps

BIG = 1.0e20  # bound of an inactive row


@dataclass(frozen=True, kw_only=True)
class AdmmSettings:
    """Penalties, relaxation and stopping rule of the batched ADMM."""

    rho_dyn: float = 1.0e3  # dynamics rows (exact l1 penalty: near-equalities)
    rho_fuel: float = 10.0
    rho_trust: float = 10.0
    rho_box: float = 1.0
    rho_obs: float = 1.0e2
    alpha: float = 1.6  # over-relaxation
    max_iter: int = 4000
    check_every: int = 25  # iterations between residual checks
    eps_prim: float = 1.0e-9  # max-norm of A x + c - z
    eps_dual: float = 1.0e-9  # max-norm of P x + q + A'y
    feas_tol: float = 1.0e-7  # tolerance of the X_0 box and trust rows


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class QpData:
    """One node's subproblem (shared across samples); arrays may carry a leading node axis."""

    K: jax.Array  # (n, m), (P + A'RA)^-1 A'
    kq: jax.Array  # (n,), (P + A'RA)^-1 q
    A: jax.Array  # (m, n)
    rho: jax.Array  # (m,)
    c0: jax.Array  # (m,)
    C: jax.Array  # (m, 6), dependence of the row offsets on x_obs
    P: jax.Array  # (n,), diagonal
    q: jax.Array  # (n,)
    lo: jax.Array  # (n,), box rows
    hi: jax.Array  # (n,)
    obs_b: jax.Array  # (n_obs,)
    x_guess: jax.Array  # (n,), the reference: cold start and fill of the shifted warm start
    x0_lo: jax.Array  # (6,), box on X_0
    x0_hi: jax.Array  # (6,)
    x0_ref: jax.Array  # (6,), reference at node 0
    S: jax.Array  # (9 (H + 1), n), full (X, U) = S x + T x_obs + e0
    T: jax.Array  # (9 (H + 1), 6)
    e0: jax.Array  # (9 (H + 1),)
    x_shift: jax.Array  # (n,) int, entry of the previous node's x for each entry; -1: none
    row_shift: jax.Array  # (m,) int, the same for the rows
    horizon: int = dataclasses.field(metadata=dict(static=True))  # padded H
    n_dyn: int = dataclasses.field(metadata=dict(static=True))
    n_fuel: int = dataclasses.field(metadata=dict(static=True))
    n_trust: int = dataclasses.field(metadata=dict(static=True))
    w_virtual: float = dataclasses.field(metadata=dict(static=True))
    w_fuel: float = dataclasses.field(metadata=dict(static=True))
    w_slack: float = dataclasses.field(metadata=dict(static=True))
    trust_radius: float = dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class AdmmState:
    """The iterate ADMM carries between solves: row values z and multipliers y."""

    z: jax.Array  # (m,)
    y: jax.Array  # (m,)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class QpSolution:
    """A solve's outcome for one sample (leading axes under vmap)."""

    x: jax.Array  # (n,)
    state: AdmmState
    prim_res: jax.Array  # (), max |A x + c - z|
    dual_res: jax.Array  # (), max |P x + q + A'y|
    iterations: jax.Array  # ()
    converged: jax.Array  # (), bool: residuals below tolerance
    feasible: jax.Array  # (), bool: the X_0 rows hold


def _check_supported(scenario: Scenario) -> None:
    s = scenario
    if s.thrust_min is not None or s.thrust_max is not None or s.tilt_max_deg is not None:
        raise NotImplementedError(
            "batched tracking solver: thrust magnitude and tilt constraints are not supported"
        )


def _obstacle_rows(
    scenario: Scenario,
    config: ScpConfig,
    p_ref: np.ndarray,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Linearised rows a . p >= b (J, n_points, 3), (J, n_points) about positions p_ref."""
    a_all, b_all = [], []
    for sphere in scenario.obstacles:
        center = np.asarray(sphere.center, dtype=float)
        R = sphere.radius + config.clearance_buffer + margin
        diff = p_ref - center
        dist = np.linalg.norm(diff, axis=1)
        if np.any(dist < 1e-9 * R):  # scp.py's tie-break needs x_obs; a nominal never gets here
            raise ValueError("batched tracking solver: a reference point is an obstacle centre")
        normal = diff / dist[:, None]
        if config.obstacle_linearization == "signed_distance":
            a = normal / R
            b = 1.0 + normal @ center / R
        else:
            a = 2.0 * diff / R**2
            b = 1.0 - dist**2 / R**2 + np.sum(a * p_ref, axis=1)
        a_all.append(a)
        b_all.append(b)
    return np.array(a_all).reshape(-1, len(p_ref), 3), np.array(b_all).reshape(-1, len(p_ref))


def _stage_shift(n_stages: int, width: int, base: int = 0) -> np.ndarray:
    """Index of stage i + 1 for each entry of a (n_stages, width) block; -1 for the last."""
    idx = base + np.arange(n_stages * width).reshape(n_stages, width)
    out = np.full_like(idx, -1)
    out[:-1] = idx[1:]
    return out.ravel()


def tracking_qp(
    scenario: Scenario,
    config: ScpConfig,
    x_ref: np.ndarray,
    u_ref: np.ndarray,
    horizon: int,
    margin: float,
    settings: AdmmSettings,
) -> QpData:
    """The subproblem linearised about the reference (H + 1 nodes, H <= horizon), towards the
    reference's last state (soft terminal), with `margin` added to every obstacle radius."""
    _check_supported(scenario)
    x_ref, u_ref = np.asarray(x_ref, dtype=float), np.asarray(u_ref, dtype=float)
    H, Hm, c = len(x_ref) - 1, horizon, config
    if not 1 <= H <= Hm:
        raise ValueError(f"reference of {H} intervals for horizon {Hm}")
    K = Hm + 1
    nv = (NX + NU) * K
    Pn, J = c.points_per_interval, len(scenario.obstacles)
    X = np.arange(NX * K).reshape(K, NX)  # full-vector index of each state entry
    U = NX * K + np.arange(NU * K).reshape(K, NU)
    x_lo, x_hi = np.asarray(scenario.x_min, float), np.asarray(scenario.x_max, float)
    u_lo, u_hi = np.asarray(scenario.u_min, float), np.asarray(scenario.u_max, float)

    # Quadratic terms over the full vector: 1/2 v'Pv + q'v.
    P = np.ones(nv)
    q = np.zeros(nv)
    for i in range(H + 1):
        P[X[i]], q[X[i]] = 2 * c.w_trust, -2 * c.w_trust * x_ref[i]
        P[U[i]], q[U[i]] = 2 * c.w_trust, -2 * c.w_trust * u_ref[i]
    P[X[H]] += 2 * c.w_terminal
    q[X[H]] += -2 * c.w_terminal * x_ref[H]

    # Rows over the full vector: G v + g0.
    step = foh_map(scenario)
    dyn = np.zeros((Hm, NX, nv))
    dyn_g = np.zeros((Hm, NX))
    fuel = np.zeros((Hm, NU, nv))
    trust = np.zeros((Hm, 3, nv))
    trust_g = np.zeros((Hm, 3))
    for i in range(H):
        dyn[i][:, X[i + 1]] = np.eye(NX)
        dyn[i][:, X[i]] = -step.A
        dyn[i][:, U[i]] = -step.B_minus
        dyn[i][:, U[i + 1]] = -step.B_plus
        dyn_g[i] = -step.z
        fuel[i][:, U[i]] = np.eye(NU)
        trust[i][:, X[i + 1][:3]] = np.eye(3)
        trust_g[i] = -x_ref[i + 1, :3]

    taus = scenario.dt * np.arange(1, Pn + 1) / (Pn + 1)
    intra = intra_interval_maps(scenario, taus)
    n_pts = K + Hm * Pn
    pos = np.zeros((n_pts, 3, nv))  # positions at nodes, then (tau j, interval i)
    off = np.zeros((n_pts, 3))
    active = np.zeros(n_pts, bool)
    p_ref = np.zeros((n_pts, 3))
    for i in range(H + 1):
        pos[i][:, X[i][:3]] = np.eye(3)
        active[i] = True
        p_ref[i] = x_ref[i, :3]
    for j in range(Pn):
        for i in range(H):
            r = K + j * Hm + i
            pos[r][:, X[i]] = intra.A[j, :3]
            pos[r][:, U[i]] = intra.B_minus[j, :3]
            pos[r][:, U[i + 1]] = intra.B_plus[j, :3]
            off[r] = intra.z[j, :3]
            active[r] = True
            p_ref[r] = (
                intra.A[j, :3] @ x_ref[i]
                + intra.B_minus[j, :3] @ u_ref[i]
                + intra.B_plus[j, :3] @ u_ref[i + 1]
                + off[r]
            )
    obs_a, obs_b = _obstacle_rows(scenario, c, p_ref[active], margin)
    obs = np.zeros((J, n_pts, nv))
    b = np.full((J, n_pts), -BIG)
    for jj in range(J):
        obs[jj][active] = np.einsum("pa,pav->pv", obs_a[jj], pos[active])
        b[jj][active] = obs_b[jj] - np.sum(obs_a[jj] * off[active], axis=1)

    # Elimination: X_0 = x_obs, pinned state components at their bound, the rest free.
    fixed = np.zeros(nv, bool)
    e0 = np.zeros(nv)
    fixed[X[0]] = True
    pinned = x_lo == x_hi
    for i in range(1, K):
        fixed[X[i][pinned]] = True
        e0[X[i][pinned]] = x_lo[pinned]
    free = np.flatnonzero(~fixed)
    n = len(free)
    S = np.zeros((nv, n))
    S[free, np.arange(n)] = 1.0
    T = np.zeros((nv, NX))
    T[X[0], np.arange(NX)] = 1.0

    G = np.concatenate(
        [dyn.reshape(-1, nv), fuel.reshape(-1, nv), trust.reshape(-1, nv), obs.reshape(-1, nv)]
    )
    g0 = np.concatenate([dyn_g.ravel(), np.zeros(Hm * NU), trust_g.ravel(), np.zeros(J * n_pts)])
    n_dyn, n_fuel, n_trust = Hm * NX, Hm * NU, Hm * 3
    n_head = n_dyn + n_fuel + n_trust
    A = np.concatenate([(G @ S)[:n_head], np.eye(n), (G @ S)[n_head:]])
    c0 = np.concatenate([(G @ e0 + g0)[:n_head], np.zeros(n), (G @ e0 + g0)[n_head:]])
    Cx = np.concatenate([(G @ T)[:n_head], np.zeros((n, NX)), (G @ T)[n_head:]])

    bounds_lo = np.full(nv, -BIG)
    bounds_hi = np.full(nv, BIG)
    for i in range(H + 1):
        bounds_lo[X[i]], bounds_hi[X[i]] = x_lo, x_hi
        bounds_lo[U[i]], bounds_hi[U[i]] = u_lo, u_hi
    s = settings
    rho = np.concatenate(
        [
            np.full(n_dyn, s.rho_dyn),
            np.full(n_fuel, s.rho_fuel),
            np.full(n_trust, s.rho_trust),
            np.full(n, s.rho_box),
            np.full(J * n_pts, s.rho_obs),
        ]
    )
    Px, qx = P[free], q[free]
    M = np.diag(Px) + A.T @ (rho[:, None] * A)
    Minv = np.linalg.solve(M, np.eye(n))

    v_guess = np.zeros(nv)
    for i in range(H + 1):
        v_guess[X[i]], v_guess[U[i]] = x_ref[i], u_ref[i]
    v_guess[fixed] = 0.0

    # Warm-start maps: stage i of this node is stage i + 1 of the previous node's solution.
    v_shift = np.concatenate([_stage_shift(K, NX), _stage_shift(K, NU, NX * K)])
    where_free = np.full(nv, -1)
    where_free[free] = np.arange(n)
    x_shift = np.where(v_shift[free] >= 0, where_free[v_shift[free]], -1)
    obs_shift = []
    for jj in range(J):
        base = n_head + n + jj * n_pts
        nodes = _stage_shift(K, 1, base)
        inner = np.concatenate([_stage_shift(Hm, 1, base + K + j * Hm) for j in range(Pn)])
        obs_shift.append(np.concatenate([nodes, inner]))
    row_shift = np.concatenate(
        [
            _stage_shift(Hm, NX),
            _stage_shift(Hm, NU, n_dyn),
            _stage_shift(Hm, 3, n_dyn + n_fuel),
            np.where(x_shift >= 0, n_head + x_shift, -1),
            *obs_shift,
        ]
    )
    return QpData(
        K=jnp.asarray(Minv @ A.T),
        kq=jnp.asarray(Minv @ qx),
        A=jnp.asarray(A),
        rho=jnp.asarray(rho),
        c0=jnp.asarray(c0),
        C=jnp.asarray(Cx),
        P=jnp.asarray(Px),
        q=jnp.asarray(qx),
        lo=jnp.asarray(bounds_lo[free]),
        hi=jnp.asarray(bounds_hi[free]),
        obs_b=jnp.asarray(b.ravel()),
        x_guess=jnp.asarray(v_guess[free]),
        x0_lo=jnp.asarray(x_lo),
        x0_hi=jnp.asarray(x_hi),
        x0_ref=jnp.asarray(x_ref[0]),
        S=jnp.asarray(S),
        T=jnp.asarray(T),
        e0=jnp.asarray(e0),
        x_shift=jnp.asarray(x_shift),
        row_shift=jnp.asarray(row_shift),
        horizon=Hm,
        n_dyn=n_dyn,
        n_fuel=n_fuel,
        n_trust=n_trust,
        w_virtual=float(c.w_virtual),
        w_fuel=float(c.w_fuel),
        w_slack=float(c.w_slack),
        trust_radius=float(c.trust_radius),
    )


def project_l1_ball(v: jax.Array, radius: float) -> jax.Array:
    """Euclidean projection of each row of v (..., d) onto {||.||_1 <= radius}."""
    a = jnp.abs(v)
    s = -jnp.sort(-a, axis=-1)
    cs = jnp.cumsum(s, axis=-1)
    j = jnp.arange(1, v.shape[-1] + 1)
    count = jnp.sum(s - (cs - radius) / j > 0, axis=-1, keepdims=True)
    theta = (jnp.take_along_axis(cs, count - 1, axis=-1) - radius) / count
    inside = jnp.sum(a, axis=-1, keepdims=True) <= radius
    return jnp.where(inside, v, jnp.sign(v) * jnp.maximum(a - theta, 0.0))


def _blocks(data: QpData, v: jax.Array) -> tuple[jax.Array, ...]:
    i1 = data.n_dyn
    i2 = i1 + data.n_fuel
    i3 = i2 + data.n_trust
    i4 = i3 + data.P.shape[-1]
    return v[:i1], v[i1:i2], v[i2:i3], v[i3:i4], v[i4:]


def prox(data: QpData, v: jax.Array) -> jax.Array:
    """prox of g / rho, row block by row block, at v (m,)."""
    dyn, fuel, trust, box, obs = _blocks(data, v)
    r_dyn, r_fuel, _, _, r_obs = _blocks(data, data.rho)
    t = data.w_virtual / r_dyn
    dyn = jnp.sign(dyn) * jnp.maximum(jnp.abs(dyn) - t, 0.0)
    f = fuel.reshape(-1, NU)
    norm = jnp.linalg.norm(f, axis=1, keepdims=True)
    tf = (data.w_fuel / r_fuel).reshape(-1, NU)[:, :1]
    f = f * jnp.maximum(0.0, 1.0 - tf / jnp.maximum(norm, 1e-300))
    trust = project_l1_ball(trust.reshape(-1, 3), data.trust_radius).ravel()
    box = jnp.clip(box, data.lo, data.hi)
    w2 = 2.0 * data.w_slack
    obs = jnp.where(obs >= data.obs_b, obs, (r_obs * obs + w2 * data.obs_b) / (r_obs + w2))
    return jnp.concatenate([dyn, f.ravel(), trust, box, obs])


def row_offset(data: QpData, x_obs: jax.Array) -> jax.Array:
    """c = c0 + C x_obs (m,)."""
    return data.c0 + data.C @ x_obs


def feasible(data: QpData, x_obs: jax.Array, tol: float) -> jax.Array:
    """Whether the rows on X_0 alone (its box, its trust row) hold for x_obs."""
    box = jnp.all((x_obs >= data.x0_lo - tol) & (x_obs <= data.x0_hi + tol))
    trust = jnp.sum(jnp.abs(x_obs[:3] - data.x0_ref[:3])) <= data.trust_radius + tol
    return box & trust


def cold_state(data: QpData, x_obs: jax.Array) -> AdmmState:
    """Start from the reference: z the prox of its rows, y zero."""
    r = data.A @ data.x_guess + row_offset(data, x_obs)
    return AdmmState(z=prox(data, r), y=jnp.zeros_like(r))


def shifted_state(data: QpData, x_obs: jax.Array, previous: QpSolution) -> AdmmState:
    """Warm start from the previous node's solution moved one stage forward; entries without a
    predecessor (the last stage) start from the reference."""
    x = jnp.where(data.x_shift >= 0, previous.x[data.x_shift], data.x_guess)
    r = data.A @ x + row_offset(data, x_obs)
    has = data.row_shift >= 0
    z = jnp.where(has, previous.state.z[data.row_shift], prox(data, r))
    y = jnp.where(has, previous.state.y[data.row_shift], 0.0)
    return AdmmState(z=z, y=y)


def residuals(data: QpData, x: jax.Array, c: jax.Array, state: AdmmState):
    """(primal, dual) max-norm residuals of an iterate."""
    prim = jnp.max(jnp.abs(data.A @ x + c - state.z))
    dual = jnp.max(jnp.abs(data.P * x + data.q + data.A.T @ state.y))
    return prim, dual


def solve(data: QpData, x_obs: jax.Array, start: AdmmState, settings: AdmmSettings) -> QpSolution:
    """ADMM from `start` for one sample; vmap it over samples with `data` shared."""
    s = settings
    c = row_offset(data, x_obs)

    def x_step(state: AdmmState) -> jax.Array:
        return data.K @ (data.rho * (state.z - c) - state.y) - data.kq

    def iterate(_, state: AdmmState) -> AdmmState:
        r = s.alpha * (data.A @ x_step(state) + c) + (1 - s.alpha) * state.z
        z = prox(data, r + state.y / data.rho)
        return AdmmState(z=z, y=state.y + data.rho * (r - z))

    def chunk(carry):
        state, it, _, _ = carry
        state = jax.lax.fori_loop(0, s.check_every, iterate, state)
        prim, dual = residuals(data, x_step(state), c, state)
        return state, it + s.check_every, prim, dual

    def running(carry):
        _, it, prim, dual = carry
        done = (prim <= s.eps_prim) & (dual <= s.eps_dual)
        return (it < s.max_iter) & ~done

    inf = jnp.asarray(jnp.inf)
    state, it, _, _ = jax.lax.while_loop(running, chunk, (start, 0, inf, inf))
    x = x_step(state)
    prim, dual = residuals(data, x, c, state)
    return QpSolution(
        x=x,
        state=state,
        prim_res=prim,
        dual_res=dual,
        iterations=it,
        converged=(prim <= s.eps_prim) & (dual <= s.eps_dual),
        feasible=feasible(data, x_obs, s.feas_tol),
    )


def unpack(data: QpData, x: jax.Array, x_obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """States (H + 1, 6) and controls (H + 1, 3) of the padded horizon from x."""
    v = data.S @ x + data.T @ x_obs + data.e0
    K = data.horizon + 1
    return v[: NX * K].reshape(K, NX), v[NX * K :].reshape(K, NU)
