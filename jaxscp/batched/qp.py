"""A batched fixed-structure ADMM solver, with an active-set polish, for the tracking-style SCP
subproblem.

The SCP subproblem lowered by `jaxscp.subproblem.lower` (the data `jaxscp.scp.ConvexSubproblem`
sets its Parameters from; here with a soft terminal, no walls, the first control fixed) is
packed by `node_layout` into the form

    minimise  1/2 x'Px + q'x + g(Ax + c),   c = c0 + C theta,   theta = (x_obs, u_prev),

where x holds the free entries of (X_1..X_H, U_1..U_H): X_0 = x_obs, U_0 = u_prev and the state
components pinned by equal box bounds are eliminated. P is diagonal (trust and terminal
penalties) and g is separable over row blocks, each with a closed-form prox:

    dyn    X_{i+1} - A X_i - B- U_i - B+ U_{i+1} - z   w_virtual ||.||_1  (soft threshold)
    fuel   U_i, 1 <= i < H                             w_fuel ||.||_2     (block soft threshold)
    trust  X_i[:3] - x_ref_i[:3], i >= 1               indicator of the l1 ball (projection)
    box    rows of x near a bound of the reference     indicator of the box (clip)
    obs    a . p near an obstacle, nodes and inner     w_slack max(0, b - .)^2 (closed form)
           points

Rows that cannot matter at the reference (a bound or a grown obstacle farther than `reach`)
are left out of the solve and checked at its solution instead: if they hold there, the solution
is optimal for the full problem (leaving out a term that is zero at the optimum, or a constraint
that holds there, does not move it); if not, the sample is flagged. Rows on X_0, U_0 alone are
constant: the boxes on them are checked directly (a violation is infeasible, as Clarabel
reports it), their obstacle slacks do not move the optimum.

Every matrix depends on the node only (never on the sample): (P + A'RA)^-1 is formed once per
node and shared by all samples. A fixed budget of ADMM iterations (OSQP's iteration, relaxation
alpha, per-row penalties rho, g's prox in place of the projection) finds the active set; a few
Newton steps on the active set (equalities by an augmented Lagrangian, the fuel norm by its
Hessian) polish x and the duals. The polish is safeguarded: every point is scored by its
combined optimality residual and only a better one replaces the ADMM iterate (a wrong
active-set guess can throw Newton far off); a second chain starts with every dynamics row held
at zero. A sample still above tolerance gets up to `retry_rounds` rounds of more ADMM iterations
and another polish; the residuals of the best pair decide whether the solve converged, and one
that did not is flagged (the closed loop then flies the failure policy). Horizons shorter than
`horizon` are padded with inactive stages and every node with inert rows, so every node of a
run shares one layout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.dynamics import NU, NX
from jaxscp.subproblem import Form, Lowered

BIG = 1.0e20  # bound of an inactive row
NT = NX + NU  # per-sample data theta = (x_obs, u_prev)


@dataclass(frozen=True, kw_only=True)
class AdmmSettings:
    """Penalties, iteration budget, polish and tolerances of the batched solver."""

    rho_dyn: float = 1.0e3  # dynamics rows (exact l1 penalty: near-equalities)
    rho_fuel: float = 1.0
    rho_trust: float = 1.0
    rho_box: float = 1.0
    rho_obs: float = 1.0e2
    alpha: float = 1.6  # over-relaxation
    iterations: int = 15  # ADMM iterations per solve: the warm start makes few enough
    polish_steps: int = 6  # active-set Newton steps after ADMM (each chain: see `solve`)
    retry_rounds: int = 4  # if still above tolerance: this many rounds of more ADMM + polish
    retry_iterations: int = 100  # ADMM iterations of each retry round
    sigma: float = 1.0e7  # augmented-Lagrangian penalty of the polish's equalities
    eps_abs: float = 1.0e-9  # residual tolerances: eps_abs + eps_rel * scale
    eps_rel: float = 1.0e-9
    feas_tol: float = 1.0e-7  # tolerance of the boxes on X_0, U_0 and of the checked rows
    box_reach: float = 8.0  # a state's box row is solved when the reference is this close to
    # its bound (controls' always: the last one is cheap to move)
    obstacle_reach: float = 5.0  # m, an obstacle row is solved when the reference is this close
    chunk: int = 100  # samples per vmapped chunk (cache-sized)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class QpData:
    """One node's subproblem (shared across samples); arrays may carry a leading node axis."""

    K: jax.Array  # (n, m), (P + A'RA)^-1 A'
    kq: jax.Array  # (n,), (P + A'RA)^-1 q
    A: jax.Array  # (m, n)
    outer: jax.Array  # (m, n * n), a_r a_r' of every row (the polish's Hessian)
    rho: jax.Array  # (m,)
    c0: jax.Array  # (m,)
    C: jax.Array  # (m, 9), dependence of the row offsets on theta
    P: jax.Array  # (n,), diagonal
    q: jax.Array  # (n,)
    lo: jax.Array  # (n_box,), box rows
    hi: jax.Array  # (n_box,)
    obs_b: jax.Array  # (n_obs,)
    chk_A: jax.Array  # (n_chk, n), rows left out of the solve, checked at its solution
    chk_c0: jax.Array  # (n_chk,)
    chk_C: jax.Array  # (n_chk, 9)
    chk_lo: jax.Array  # (n_chk,)
    chk_hi: jax.Array  # (n_chk,)
    x_guess: jax.Array  # (n,), the reference: cold start and fill of the shifted warm start
    theta_lo: jax.Array  # (9,), boxes on X_0 and U_0
    theta_hi: jax.Array  # (9,)
    S: jax.Array  # (9 (H + 1), n), full (X, U) = S x + T theta + e0
    T: jax.Array  # (9 (H + 1), 9)
    e0: jax.Array  # (9 (H + 1),)
    x_shift: jax.Array  # (n,) int, entry of the previous node's x for each entry; -1: none
    row_shift: jax.Array  # (m,) int, the same for the rows
    horizon: int = dataclasses.field(metadata=dict(static=True))  # padded H
    n_dyn: int = dataclasses.field(metadata=dict(static=True))
    n_fuel: int = dataclasses.field(metadata=dict(static=True))
    n_trust: int = dataclasses.field(metadata=dict(static=True))
    n_box: int = dataclasses.field(metadata=dict(static=True))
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
    state: AdmmState  # the polished pair: z = A x + c, y the duals
    prim_res: jax.Array  # (), max |A x + c - prox(A x + c + y / rho)|
    dual_res: jax.Array  # (), max |P x + q + A'y|
    converged: jax.Array  # (), bool: residuals below tolerance, checked rows hold
    feasible: jax.Array  # (), bool: x_obs, u_prev lie in their boxes


@dataclass(frozen=True, kw_only=True)
class NodeLayout:
    """A node's problem in numpy before padding, with the keys that match its entries and rows
    to the next node's (stage i here is stage i - 1 there)."""

    form: Form  # the weights and the trust radius
    arrays: dict[str, np.ndarray]
    x_keys: list[tuple]
    row_keys: dict[str, list[tuple]]  # per row block


def _check_supported(data: Lowered) -> None:
    f = data.form
    if f.thrust_min is not None or f.thrust_max is not None or f.tilt_max_deg is not None:
        raise NotImplementedError(
            "batched tracking solver: thrust magnitude and tilt constraints are not supported"
        )
    if data.terminal != "soft" or data.u_init is None or data.u_final is not None:
        raise ValueError("batched tracking solver: a soft terminal, u_init fixed, u_final free")
    if len(data.wall_offset):
        raise NotImplementedError("batched tracking solver: walls are not supported")
    if np.any(data.obstacles.tie_break[:, 1:]):  # its direction needs x_obs; a nominal never
        raise ValueError(  # gets here
            "batched tracking solver: a reference point is on an obstacle's centre or axis"
        )


def node_layout(data: Lowered, horizon: int, settings: AdmmSettings) -> NodeLayout:
    """The lowered subproblem (H + 1 nodes, H <= horizon) in the solver's form; its X_0 and
    U_0 are the sample's theta (the lowered x_init and u_init are not read)."""
    _check_supported(data)
    f, x_ref, u_ref = data.form, data.x_ref, data.u_ref
    H, Hm, s = f.n_intervals, horizon, settings
    if not 1 <= H <= Hm:
        raise ValueError(f"reference of {H} intervals for horizon {Hm}")
    K = Hm + 1
    nv = NT * K
    X = np.arange(NX * K).reshape(K, NX)  # full-vector index of each state entry
    U = NX * K + np.arange(NU * K).reshape(K, NU)
    x_lo, x_hi, u_lo, u_hi = f.x_min, f.x_max, f.u_min, f.u_max
    v_keys = [("x", i, a) for i in range(K) for a in range(NX)]
    v_keys += [("u", i, a) for i in range(K) for a in range(NU)]

    # Quadratic terms over the full vector: 1/2 v'Pv + q'v; the full reference v_ref.
    P, q, v_ref = np.ones(nv), np.zeros(nv), np.zeros(nv)
    for i in range(H + 1):
        P[X[i]], q[X[i]], v_ref[X[i]] = 2 * f.w_trust, -2 * f.w_trust * x_ref[i], x_ref[i]
        P[U[i]], q[U[i]], v_ref[U[i]] = 2 * f.w_trust, -2 * f.w_trust * u_ref[i], u_ref[i]
    P[X[H]] += 2 * f.w_terminal
    q[X[H]] += -2 * f.w_terminal * data.x_final
    lo_v, hi_v = np.full(nv, -BIG), np.full(nv, BIG)
    for i in range(H + 1):
        lo_v[X[i]], hi_v[X[i]], lo_v[U[i]], hi_v[U[i]] = x_lo, x_hi, u_lo, u_hi

    # Elimination: X_0 = x_obs, U_0 = u_prev, pinned state components at their bound.
    fixed = np.zeros(nv, bool)
    e0 = np.zeros(nv)
    fixed[X[0]] = fixed[U[0]] = True
    pinned = x_lo == x_hi
    for i in range(1, K):
        fixed[X[i][pinned]] = True
        e0[X[i][pinned]] = x_lo[pinned]
    free = np.flatnonzero(~fixed)
    n = len(free)
    S = np.zeros((nv, n))
    S[free, np.arange(n)] = 1.0
    T = np.zeros((nv, NT))
    T[np.concatenate([X[0], U[0]]), np.arange(NT)] = 1.0

    def rows(G: np.ndarray, g0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows G v + g0 over the full vector as (A, c0, C) over (x, theta)."""
        return G @ S, G @ e0 + g0, G @ T

    dyn, dyn_g = np.zeros((Hm, NX, nv)), np.zeros((Hm, NX))
    for i in range(H):
        dyn[i][:, X[i + 1]] = np.eye(NX)
        dyn[i][:, X[i]] = -f.A
        dyn[i][:, U[i]] = -f.B_minus
        dyn[i][:, U[i + 1]] = -f.B_plus
        dyn_g[i] = -data.z[i]
    fuel = np.zeros((Hm - 1, NU, nv))
    for i in range(1, H):
        fuel[i - 1][:, U[i]] = np.eye(NU)
    trust, trust_g = np.zeros((Hm, 3, nv)), np.zeros((Hm, 3))
    for i in range(H):
        trust[i][:, X[i + 1][:3]] = np.eye(3)
        trust_g[i] = -x_ref[i + 1, :3]

    # Box rows on the free entries: solved where the reference is near a bound, else checked.
    is_u = np.zeros(nv, bool)
    is_u[U.ravel()] = True
    near = (np.minimum(v_ref - lo_v, hi_v - v_ref) < s.box_reach)[free] | is_u[free]
    bounded = (lo_v > -BIG)[free]
    eye = np.eye(nv)[free]

    # Obstacle rows at nodes 1..H and the inner points of intervals 0..H-1 (the lowered rows
    # but node 0's, constant): a . (G v + offset) >= b.
    m = f.inner
    pts, keys = [], []
    for i in range(1, H + 1):
        G = np.zeros((3, nv))
        G[:, X[i][:3]] = np.eye(3)
        pts.append(G)
        keys.append(("node", i))
    for j in range(len(f.taus)):
        for i in range(H):
            G = np.zeros((3, nv))
            G[:, X[i]], G[:, U[i]], G[:, U[i + 1]] = m.A[j, :3], m.B_minus[j, :3], m.B_plus[j, :3]
            pts.append(G)
            keys.append(("inner", j, i))
    keep_out = data.obstacles
    obs_a, obs_b, gap = keep_out.a[:, 1:], keep_out.b[:, 1:], keep_out.gap[:, 1:]
    obs_G = np.einsum("jpa,pav->jpv", obs_a, np.array(pts).reshape(-1, 3, nv))
    obs_g0 = np.einsum("jpa,pa->jp", obs_a, data.offsets[1:])

    blocks = {
        "dyn": (*rows(dyn.reshape(-1, nv), dyn_g.ravel()), None, None),
        "fuel": (*rows(fuel.reshape(-1, nv), np.zeros(fuel.shape[0] * NU)), None, None),
        "trust": (*rows(trust.reshape(-1, nv), trust_g.ravel()), None, None),
    }
    box_A, box_c0, box_C = rows(eye[near & bounded], np.zeros(int(np.sum(near & bounded))))
    blocks["box"] = (box_A, box_c0, box_C, lo_v[free][near & bounded], hi_v[free][near & bounded])
    solved = (gap < s.obstacle_reach).ravel()
    o_A, o_c0, o_C = rows(obs_G.reshape(-1, nv), obs_g0.ravel())
    blocks["obs"] = (o_A[solved], o_c0[solved], o_C[solved], obs_b.ravel()[solved], None)
    chk_box = ~near & bounded
    b_A, b_c0, b_C = rows(eye[chk_box], np.zeros(int(np.sum(chk_box))))
    blocks["chk"] = (
        np.concatenate([b_A, o_A[~solved]]),
        np.concatenate([b_c0, o_c0[~solved]]),
        np.concatenate([b_C, o_C[~solved]]),
        np.concatenate([lo_v[free][chk_box], obs_b.ravel()[~solved]]),
        np.concatenate([hi_v[free][chk_box], np.full(int(np.sum(~solved)), BIG)]),
    )
    obs_keys = [("obs", j, *k) for j in range(len(obs_a)) for k in keys]
    row_keys = {
        "dyn": [("dyn", i, a) for i in range(Hm) for a in range(NX)],
        "fuel": [("fuel", i, a) for i in range(1, Hm) for a in range(NU)],
        "trust": [("trust", i, a) for i in range(Hm) for a in range(3)],
        "box": [v_keys[k] for k in free[near & bounded]],
        "obs": [k for k, keep in zip(obs_keys, solved) if keep],
    }
    v_guess = np.where(fixed, 0.0, v_ref)
    arrays = dict(P=P[free], q=q[free], S=S, T=T, e0=e0, x_guess=v_guess[free])
    arrays["theta_lo"] = np.concatenate([x_lo, u_lo])
    arrays["theta_hi"] = np.concatenate([x_hi, u_hi])
    for name, (A_, c0_, C_, lo_, hi_) in blocks.items():
        arrays |= {f"{name}_A": A_, f"{name}_c0": c0_, f"{name}_C": C_}
        if lo_ is not None:
            arrays[f"{name}_lo"] = lo_
        if hi_ is not None:
            arrays[f"{name}_hi"] = hi_
    x_keys = [v_keys[k] for k in free]
    return NodeLayout(form=f, arrays=arrays, x_keys=x_keys, row_keys=row_keys)


def _shift(keys: list, previous: list) -> np.ndarray:
    """For each key (kind, stage, ...), the index of (kind, stage + 1, ...) in `previous`."""
    where = {k: i for i, k in enumerate(previous) if k is not None}
    out = [where.get((k[0], k[1] + 1, *k[2:]) if k[0] != "obs" else _obs_next(k), -1) for k in keys]
    return np.asarray(out, dtype=int) if out else np.zeros(0, dtype=int)


def _obs_next(key: tuple) -> tuple:
    """The key of the same obstacle point at the previous node (its stage one higher)."""
    _, j, kind, *rest = key
    if kind == "node":
        return ("obs", j, "node", rest[0] + 1)
    return ("obs", j, "inner", rest[0], rest[1] + 1)


def _pad(arrays: dict[str, np.ndarray], name: str, size: int) -> tuple:
    """Block `name`'s (A, c0, C) padded with inert zero rows to `size` rows, and the count."""
    A, c0, C = arrays[f"{name}_A"], arrays[f"{name}_c0"], arrays[f"{name}_C"]
    extra = size - len(c0)
    return (
        np.concatenate([A, np.zeros((extra, A.shape[1]))]),
        np.concatenate([c0, np.zeros(extra)]),
        np.concatenate([C, np.zeros((extra, NT))]),
        extra,
    )


def stack_layouts(layouts: list[NodeLayout], settings: AdmmSettings) -> QpData:
    """Pad every node's rows to common block sizes, form the shared factorisations and the
    warm-start maps, and stack along a leading node axis."""
    s = settings
    sizes = {b: max(len(lay.row_keys[b]) for lay in layouts) for b in ("box", "obs")}
    n_chk = max(len(lay.arrays["chk_c0"]) for lay in layouts)
    rho_of = dict(dyn=s.rho_dyn, fuel=s.rho_fuel, trust=s.rho_trust, box=s.rho_box, obs=s.rho_obs)
    nodes, previous_keys, previous_x = [], None, None
    for lay in layouts:
        a = lay.arrays
        n = len(a["P"])

        blocks, keys = [], []
        for name in ("dyn", "fuel", "trust", "box", "obs"):
            size = sizes.get(name, len(a[f"{name}_c0"]))
            A_, c0_, C_, extra = _pad(a, name, size)
            blocks.append((A_, c0_, C_, np.full(size, rho_of[name])))
            keys += lay.row_keys[name] + [None] * extra
        A = np.concatenate([b[0] for b in blocks])
        rho = np.concatenate([b[3] for b in blocks])
        extra_box = sizes["box"] - len(lay.row_keys["box"])
        extra_obs = sizes["obs"] - len(lay.row_keys["obs"])
        chk_A, chk_c0, chk_C, extra_chk = _pad(a, "chk", n_chk)
        M = np.diag(a["P"]) + A.T @ (rho[:, None] * A)
        Minv = np.linalg.solve(M, np.eye(n))
        x_shift = np.zeros(n, int) - 1 if previous_x is None else _shift(lay.x_keys, previous_x)
        row_shift = np.zeros(len(keys), int) - 1
        if previous_keys is not None:
            row_shift = _shift([k if k is not None else ("pad", -9) for k in keys], previous_keys)
        nodes.append(
            QpData(
                K=jnp.asarray(Minv @ A.T),
                kq=jnp.asarray(Minv @ a["q"]),
                A=jnp.asarray(A),
                outer=jnp.asarray(np.einsum("ra,rb->rab", A, A).reshape(len(A), -1)),
                rho=jnp.asarray(rho),
                c0=jnp.asarray(np.concatenate([b[1] for b in blocks])),
                C=jnp.asarray(np.concatenate([b[2] for b in blocks])),
                P=jnp.asarray(a["P"]),
                q=jnp.asarray(a["q"]),
                lo=jnp.asarray(np.concatenate([a["box_lo"], np.full(extra_box, -BIG)])),
                hi=jnp.asarray(np.concatenate([a["box_hi"], np.full(extra_box, BIG)])),
                obs_b=jnp.asarray(np.concatenate([a["obs_lo"], np.full(extra_obs, -BIG)])),
                chk_A=jnp.asarray(chk_A),
                chk_c0=jnp.asarray(chk_c0),
                chk_C=jnp.asarray(chk_C),
                chk_lo=jnp.asarray(np.concatenate([a["chk_lo"], np.full(extra_chk, -BIG)])),
                chk_hi=jnp.asarray(np.concatenate([a["chk_hi"], np.full(extra_chk, BIG)])),
                x_guess=jnp.asarray(a["x_guess"]),
                theta_lo=jnp.asarray(a["theta_lo"]),
                theta_hi=jnp.asarray(a["theta_hi"]),
                S=jnp.asarray(a["S"]),
                T=jnp.asarray(a["T"]),
                e0=jnp.asarray(a["e0"]),
                x_shift=jnp.asarray(x_shift),
                row_shift=jnp.asarray(row_shift),
                horizon=(len(a["e0"]) // NT) - 1,
                n_dyn=len(a["dyn_c0"]),
                n_fuel=len(a["fuel_c0"]),
                n_trust=len(a["trust_c0"]),
                n_box=sizes["box"],
                w_virtual=lay.form.w_virtual,
                w_fuel=lay.form.w_fuel,
                w_slack=lay.form.w_slack,
                trust_radius=lay.form.trust_radius,
            )
        )
        previous_keys, previous_x = keys, lay.x_keys
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *nodes)


def project_l1_ball(v: jax.Array, radius: float) -> jax.Array:
    """Euclidean projection of each row of v (..., d) onto {||.||_1 <= radius}."""
    a = jnp.abs(v)
    if v.shape[-1] == 3:  # a sorting network: XLA's sort is a slow loop on CPU
        hi, lo = jnp.max(a, axis=-1), jnp.min(a, axis=-1)
        s = jnp.stack([hi, jnp.sum(a, axis=-1) - hi - lo, lo], axis=-1)
    else:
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
    i4 = i3 + data.n_box
    return v[..., :i1], v[..., i1:i2], v[..., i2:i3], v[..., i3:i4], v[..., i4:]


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


def row_offset(data: QpData, theta: jax.Array) -> jax.Array:
    """c = c0 + C theta (m,)."""
    return data.c0 + data.C @ theta


def feasible(data: QpData, theta: jax.Array, tol: float) -> jax.Array:
    """Whether x_obs and u_prev satisfy their boxes, the only hard rows x cannot repair."""
    return jnp.all((theta >= data.theta_lo - tol) & (theta <= data.theta_hi + tol))


def cold_state(data: QpData, theta: jax.Array) -> AdmmState:
    """Start from the reference: z the prox of its rows, y zero."""
    r = data.A @ data.x_guess + row_offset(data, theta)
    return AdmmState(z=prox(data, r), y=jnp.zeros_like(r))


def shifted_state(data: QpData, theta: jax.Array, previous: QpSolution) -> AdmmState:
    """Warm start from the previous node's polished solution moved one stage forward; entries
    without a predecessor start from the reference, their duals at zero."""
    x = jnp.where(data.x_shift >= 0, previous.x[data.x_shift], data.x_guess)
    r = data.A @ x + row_offset(data, theta)
    has = data.row_shift >= 0
    y = jnp.where(has, previous.state.y[data.row_shift], 0.0)
    return AdmmState(z=prox(data, r + y / data.rho), y=y)


def _unrolled_cholesky_solve(M: jax.Array, b: jax.Array) -> jax.Array:
    """Solve M x = b for a small SPD M (n, n) with scalar operations (vectorises under vmap)."""
    n = b.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(M[j, j] - sum((L[j][k] ** 2 for k in range(j)), 0.0))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) / d
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), 0.0)) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / L[i][i]
    return jnp.stack(x)


def _polish_step(
    data: QpData,
    x: jax.Array,
    c: jax.Array,
    y: jax.Array,
    settings: AdmmSettings,
    dyn_equal: bool | jax.Array = False,
) -> tuple[jax.Array, jax.Array]:
    """One Newton step on the active set that the pair (x, y) identifies; returns the new
    x and duals. Equalities (dyn rows at zero, box rows at a bound, a trust face) are held by
    an augmented Lagrangian whose multipliers start at y. `dyn_equal`: every dynamics row is
    held at zero (no virtual control), whatever the pair says; a wrong guess there shows in
    the duals (|y| > w_virtual), and the next step of a chain corrects it."""
    sig = settings.sigma
    r = data.A @ x + c
    v = r + y / data.rho
    v_dyn, _, v_trust, v_box, v_obs = _blocks(data, v)
    y_dyn, _, y_trust, y_box, _ = _blocks(data, y)
    # The active set, from the pair: dyn rows held at zero where the soft threshold zeroes
    # them (else the l1 slope), box rows at the bound they leave, obstacle rows on the
    # quadratic hinge where below b, trust rows on the face of the l1 ball the projection
    # lands on.
    eq = (jnp.abs(v_dyn) * data.rho[: data.n_dyn] <= data.w_virtual) | dyn_equal
    target = jnp.clip(v_box, data.lo, data.hi)
    at = target != v_box
    below = v_obs < data.obs_b
    vt = v_trust.reshape(-1, 3)
    face = jnp.sign(project_l1_ball(vt, data.trust_radius))
    on = jnp.sum(jnp.abs(vt), axis=1) > data.trust_radius
    mu = jnp.sum(face * y_trust.reshape(-1, 3), axis=1) / jnp.maximum(jnp.sum(face**2, axis=1), 1.0)

    def model_gradient(r: jax.Array) -> jax.Array:
        """The gradient of the active-set model of g at row values r: the duals there."""
        dyn, fuel, trust, box, obs = _blocks(data, r)
        f = fuel.reshape(-1, NU)
        excess = jnp.sum(face * trust.reshape(-1, 3), axis=1) - data.trust_radius
        return jnp.concatenate(
            [
                jnp.where(eq, y_dyn + sig * dyn, data.w_virtual * jnp.sign(v_dyn)),
                (
                    data.w_fuel * f / jnp.maximum(jnp.linalg.norm(f, axis=1, keepdims=True), 1e-300)
                ).ravel(),
                (jnp.where(on, mu + sig * excess, 0.0)[:, None] * face).ravel(),
                jnp.where(at, y_box + sig * (box - target), 0.0),
                jnp.where(below, -2.0 * data.w_slack * (data.obs_b - obs), 0.0),
            ]
        )

    # The model's Hessian: sigma on held rows, the hinge's curvature, the fuel norm's.
    f = _blocks(data, r)[1].reshape(-1, NU)
    fn = jnp.maximum(jnp.linalg.norm(f, axis=1, keepdims=True), 1e-300)
    u_hat = f / fn
    h_fuel = data.w_fuel * (jnp.eye(NU) - u_hat[:, :, None] * u_hat[:, None, :]) / fn[:, :, None]
    zeros = jnp.zeros(data.n_fuel + data.n_trust)
    h = jnp.concatenate(
        [
            jnp.where(eq, sig, 0.0),
            zeros,
            jnp.where(at, sig, 0.0),
            jnp.where(below, 2.0 * data.w_slack, 0.0),
        ]
    )
    grad_rows = model_gradient(r)
    n = x.shape[-1]
    M = jnp.diag(data.P) + (h @ data.outer).reshape(n, n)
    i1, i2 = data.n_dyn, data.n_dyn + data.n_fuel
    A_f = data.A[i1:i2].reshape(-1, NU, n)
    M = M + jnp.einsum("kan,kab,kbm->nm", A_f, h_fuel, A_f)
    A_t = data.A[i2 : i2 + data.n_trust].reshape(-1, 3, n)
    w_t = jnp.einsum("ka,kan->kn", face, A_t)
    M = M + sig * jnp.einsum("k,kn,km->nm", on.astype(x.dtype), w_t, w_t)
    grad = data.P * x + data.q + data.A.T @ grad_rows
    x_new = x - _unrolled_cholesky_solve(M, grad)

    return x_new, model_gradient(data.A @ x_new + c)  # the duals at the new point


def _residual_parts(
    data: QpData, x: jax.Array, c: jax.Array, y: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Primal and dual max-norm residuals of (x, y) and the scales of their relative
    tolerances: y is a subgradient of g at Ax + c iff Ax + c = prox(Ax + c + y / rho)."""
    r = data.A @ x + c
    prim = jnp.max(jnp.abs(r - prox(data, r + y / data.rho)))
    Px, Aty = data.P * x, data.A.T @ y
    dual = jnp.max(jnp.abs(Px + data.q + Aty))
    scale_p = jnp.maximum(jnp.max(jnp.abs(r)), 1.0)
    scale_d = jnp.maximum(jnp.max(jnp.abs(jnp.concatenate([Px, Aty, data.q]))), 1.0)
    return prim, dual, scale_p, scale_d


def residuals(
    data: QpData, x: jax.Array, c: jax.Array, y: jax.Array, settings: AdmmSettings
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(primal, dual) max-norm optimality residuals of a pair (x, y) and whether both are
    within tolerance."""
    prim, dual, scale_p, scale_d = _residual_parts(data, x, c, y)
    s = settings
    ok = (prim <= s.eps_abs + s.eps_rel * scale_p) & (dual <= s.eps_abs + s.eps_rel * scale_d)
    return prim, dual, ok


def _score(
    data: QpData, x: jax.Array, c: jax.Array, y: jax.Array, settings: AdmmSettings
) -> jax.Array:
    """The combined residual: max of primal and dual residual over their tolerances (<= 1:
    converged); +inf where not finite."""
    prim, dual, scale_p, scale_d = _residual_parts(data, x, c, y)
    s = settings
    score = jnp.maximum(
        prim / (s.eps_abs + s.eps_rel * scale_p), dual / (s.eps_abs + s.eps_rel * scale_d)
    )
    return jnp.where(jnp.isfinite(score), score, jnp.inf)


def _keep_better(
    best: tuple[jax.Array, jax.Array, jax.Array], x: jax.Array, y: jax.Array, score: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`best` (x, y, score), replaced by (x, y, score) where that scores lower."""
    better = score < best[2]
    return (
        jnp.where(better, x, best[0]),
        jnp.where(better, y, best[1]),
        jnp.where(better, score, best[2]),
    )


def _polish(
    data: QpData,
    x: jax.Array,
    c: jax.Array,
    y: jax.Array,
    settings: AdmmSettings,
    best: tuple[jax.Array, jax.Array, jax.Array],
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Safeguarded polish from the ADMM pair (x, y): two chains of `polish_steps` active-set
    Newton steps, one with the active set ADMM's pair identifies, one with every dynamics row
    held at zero first. Every point of either chain is scored; `best` (x, y, score) is kept
    unless a point reduces the combined residual, so a wrong active-set guess never replaces
    a better iterate (a chain goes on from its own point: later steps correct the guess).
    The steps stop one step after the best pair is within tolerance (that step takes Newton
    to full precision; under vmap, once every sample's is)."""
    P = settings.polish_steps

    def step(carry):
        j, xp, yp, best, _ = carry
        settled = best[2] <= 1.0
        restart = (j % P) == 0
        xp, yp = jnp.where(restart, x, xp), jnp.where(restart, y, yp)
        xp, yp = _polish_step(data, xp, c, yp, settings, dyn_equal=j == P)
        best = _keep_better(best, xp, yp, _score(data, xp, c, yp, settings))
        return j + 1, xp, yp, best, settled

    def pending(carry):
        j, _, _, _, settled = carry
        return (j < 2 * P) & ~settled

    if P == 0:
        return best
    start = (jnp.asarray(0), x, y, best, jnp.asarray(False))
    return jax.lax.while_loop(pending, step, start)[3]


def solve(data: QpData, theta: jax.Array, start: AdmmState, settings: AdmmSettings) -> QpSolution:
    """ADMM from `start` for one sample, then the safeguarded polish; while the best pair is
    still above tolerance, up to `retry_rounds` rounds of `retry_iterations` more ADMM
    iterations (from the ADMM iterate, never from a polished point) and another polish. The
    pair returned is the best scored of all (ADMM iterates included); vmap over samples,
    `data` shared. Under vmap a round runs while any sample of the batch needs it."""
    s = settings
    c = row_offset(data, theta)

    def x_step(state: AdmmState) -> jax.Array:
        return data.K @ (data.rho * (state.z - c) - state.y) - data.kq

    def iterate(_, state: AdmmState) -> AdmmState:
        r = s.alpha * (data.A @ x_step(state) + c) + (1 - s.alpha) * state.z
        z = prox(data, r + state.y / data.rho)
        return AdmmState(z=z, y=state.y + data.rho * (r - z))

    def round_(carry):
        state, best, rounds = carry
        n_iter = jnp.where(rounds == 0, s.iterations, s.retry_iterations)
        state = jax.lax.fori_loop(0, n_iter, iterate, state)
        x, y = x_step(state), state.y
        best = _keep_better(best, x, y, _score(data, x, c, y, s))
        return state, _polish(data, x, c, y, s, best), rounds + 1

    feas = feasible(data, theta, s.feas_tol)

    def pending(carry):  # an infeasible sample (x_obs or u_prev off its box) never converges
        _, best, rounds = carry
        return (rounds == 0) | ((rounds <= s.retry_rounds) & (best[2] > 1.0) & feas)

    x0 = x_step(start)
    best = (x0, start.y, jnp.asarray(jnp.inf, dtype=x0.dtype))
    _, best, _ = jax.lax.while_loop(pending, round_, (start, best, jnp.asarray(0)))
    x, y, _ = best
    # Box rows are unit rows on x: move x onto its bounds (by at most the primal tolerance),
    # so a hard bound holds exactly, as an interior-point solution does.
    box, A_box = _blocks(data, data.A @ x + c)[3], _blocks(data, data.A.T)[3]
    x = x + A_box @ (jnp.clip(box, data.lo, data.hi) - box)
    prim, dual, ok = residuals(data, x, c, y, s)
    chk = data.chk_A @ x + data.chk_c0 + data.chk_C @ theta
    held = jnp.all((chk >= data.chk_lo - s.feas_tol) & (chk <= data.chk_hi + s.feas_tol))
    return QpSolution(
        x=x,
        state=AdmmState(z=data.A @ x + c, y=y),
        prim_res=prim,
        dual_res=dual,
        converged=ok & held,
        feasible=feas,
    )


def unpack(data: QpData, x: jax.Array, theta: jax.Array) -> tuple[jax.Array, jax.Array]:
    """States (H + 1, 6) and controls (H + 1, 3) of the padded horizon from x."""
    v = data.S @ x + data.T @ theta + data.e0
    K = data.horizon + 1
    return v[: NX * K].reshape(K, NX), v[NX * K :].reshape(K, NU)
