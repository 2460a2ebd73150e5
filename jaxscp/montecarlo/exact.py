"""Continuous-time path clearance for the vmapped rollouts.

Inside a sub-step of length h the force ramps linearly from ua to ub and the wind w is held,
so each position axis is a cubic in the sub-step's normalised time s in [0, 1]:

    p(s) = p0 + (h v0 + cw1 w) s + ((h^2 / 2m) ua + h^2 g / 2 + cw2 w) s^2 + (h^2 / 6m)(ub - ua) s^3

(cw1 = h, cw2 = 0 for drift wind; cw1 = 0, cw2 = h^2 / 2 for force wind; every coefficient is
read off the plant's exact sub-step map, `polynomial_form`). The squared distance to a sphere
centre, D(s) = |p(s) - c|^2, is a polynomial of degree 6 in s, and between two sampled ends
the clearance dips by a bounded amount: D'' = 2 |p'|^2 + 2 (p - c) . p'' <= 2 (V^2 + rho A)
for path speed <= V, acceleration <= A and distance <= rho.

Three layers, from cheap to exact:

- `sampled_bound` (`rollout.fly_bounded`, one extra carry in the kernel): a certified lower
  bound of a flight's continuous clearance, its sampled minimum less that dip (a few mm).
- `refine_flight` (`rollout.fly_exact`, per flight inside the vmapped kernel): the nearest
  sphere's two intervals around the sampled minimum recomputed, the 2 * WINDOW_HALF sub-steps
  around it minimised exactly (Newton on D', certified by a lower bound on D'' and bounded
  below by strong convexity), every other sub-step bounded below (those two intervals' from
  their end values, all others' from their sampled minima); the result is exact, to
  `exact_tol` (1e-9 m in float64), when that lower bound meets the minimum found.
- `reexamine`, for the flights `refine_flight` leaves uncertified (nearly equal minima further
  apart, a non-convex sub-step): the flight re-flown with its sub-step states recorded and
  every sub-step minimised as in the window; where that still leaves a gap (a non-convex
  sub-step), every sub-step whose lower bound lies below the best value by the real roots of
  D' from its companion matrix, polished by Newton (numpy, `exact_clearance`).

Under the drag channel (v' = u / m + g + a (w - v), a = c / m) the path within a sub-step has
exponential terms, no cubic form: `sampled_bound` takes the speed and acceleration bounds of
the damped path (`damped_form`), nothing is refined inside the kernel, and `reexamine` bounds
every sub-step of the exact damped solution (`damped_state`) by branch and bound
(`damped_clearance`), as it does the cylinders' on the cubic path.

`rollout.evaluate` combines them; see its `exactness` for what is exact for which flight.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.obstacles import Cylinder, Sphere

if TYPE_CHECKING:  # the rollout module imports this one
    from jaxscp.montecarlo.rollout import Plant, Reference

Scalars = tuple[jax.Array, ...]
Cubics = tuple[tuple[jax.Array, ...], ...]  # per axis (a0, a1, a2, a3) of a0 + a1 s + ...
NEWTON_STEPS = 4  # from s = 1/2; D is nearly quadratic over a sub-step: 3 steps reach 1e-15
WINDOW_HALF = 2  # sub-steps minimised exactly on each side of the sampled minimum's end
TINY = 1e-30  # guards divisions, representable in float32


def no_exact_cylinders(exactness: str) -> str:
    """The one-line refusal of the in-kernel exact clearance for a scenario with a cylinder."""
    return (
        f"exactness: {exactness!r} refines the clearance to sphere centres inside the kernel; "
        "the scenario has a cylinder: use exactness = 'verdicts' or 'sampled'"
    )


def _spheres_only(ref: Reference, what: str) -> None:
    if ref.cylinders:
        raise ValueError(f"{what}: {no_exact_cylinders('all')}")


def exact_tol(dtype: Any) -> float:
    """A certified flight's clearance is within this (m) of the continuous minimum."""
    return 1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-4


def polynomial_form(plant: Plant) -> dict[str, float]:
    """The coefficients of the sub-step cubic p(s) (module docstring) from the plant's map,
    checked to be those of a double integrator."""
    h = plant.pv
    form = dict(
        h=h,
        ramp2=plant.pm + plant.pp,  # h^2 / 2m, s^2 coefficient of the ramp's start force
        ramp3=plant.pp,  # h^2 / 6m, s^3 coefficient of the ramp's change ub - ua
        wind1=plant.pw - plant.vw * h / 2.0,  # the wind in p' (drift)
        wind2=plant.vw * h / 2.0,  # the wind in p'' (force)
        inv_mass=(plant.vm + plant.vp) / h,  # 1 / m
    )
    checks = (
        (form["ramp2"], h * (plant.vm + plant.vp) / 2.0),
        (form["ramp3"], h * plant.vp / 3.0),
        *((zp, h * zv / 2.0) for zp, zv in zip(plant.zp, plant.zv)),
    )
    for got, want in checks:
        if not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-300):
            raise ValueError("the sub-step map is not that of a double integrator")
    return form


def substep_cubics(
    plant: Plant, form: dict[str, float], p0: Scalars, v0: Scalars, ua, ub, w
) -> Cubics:
    """The cubics of p(s) - (centre) over one sub-step from its start (p0 already relative to
    the centre), its force ramp ua -> ub and its wind w (per axis sequences)."""
    h = form["h"]
    out = []
    for i in range(3):
        a1 = h * v0[i]
        a2 = form["ramp2"] * ua[i] + plant.zp[i]
        if i in plant.wind_axes:
            a1 = a1 + form["wind1"] * w[i]
            a2 = a2 + form["wind2"] * w[i]
        out.append((p0[i], a1, a2, form["ramp3"] * (ub[i] - ua[i])))
    return tuple(out)


def _d2_parts(q: Cubics, s):
    """D(s), D'(s), D''(s) for D = sum_i q_i(s)^2."""
    d, d1, d2 = 0.0, 0.0, 0.0
    for a0, a1, a2, a3 in q:
        v = a0 + s * (a1 + s * (a2 + s * a3))
        v1 = a1 + s * (2.0 * a2 + 3.0 * s * a3)
        v2 = 2.0 * a2 + 6.0 * s * a3
        d, d1, d2 = d + v * v, d1 + 2.0 * v * v1, d2 + 2.0 * (v1 * v1 + v * v2)
    return d, d1, d2


def _curvature_bounds(q: Cubics, maximum=jnp.maximum, minimum=jnp.minimum):
    """Lower and upper bounds of D''(s) over s in [0, 1], from its degree-4 coefficients."""
    f = [0.0] * 5  # D'' / 2 = sum_n f_n s^n
    for a0, a1, a2, a3 in q:
        f[0] = f[0] + a1 * a1 + 2.0 * a0 * a2
        f[1] = f[1] + 6.0 * (a1 * a2 + a0 * a3)
        f[2] = f[2] + 6.0 * a2 * a2 + 12.0 * a1 * a3
        f[3] = f[3] + 20.0 * a2 * a3
        f[4] = f[4] + 15.0 * a3 * a3
    low = f[0] + sum(minimum(0.0, fn) for fn in f[1:4])
    high = f[0] + sum(maximum(0.0, fn) for fn in f[1:4]) + f[4]
    return 2.0 * low, 2.0 * high


def interpolation_bound(da, db, q, where=jnp.where, minimum=jnp.minimum, maximum=jnp.maximum):
    """min over s in [0, 1] of (1 - s) da + s db - q s (1 - s): a lower bound of any function
    with end values da, db and second derivative in s at most 2 q (q >= 0)."""
    delta = db - da
    inner = da - (q - delta) ** 2 / (4.0 * maximum(q, TINY))
    return where(abs(delta) < q, inner, minimum(da, db))


def minimise_substep(q: Cubics) -> tuple[jax.Array, jax.Array]:
    """(min D attained on [0, 1], a rigorous lower bound of min D) for D = |q(s)|^2. Convex D
    (a positive lower bound on D''): Newton on D' from s = 1/2, bounded below by strong
    convexity; otherwise the interpolation bound of the end values."""
    low, high = _curvature_bounds(q)
    s = jnp.full_like(q[0][0], 0.5)
    for _ in range(NEWTON_STEPS):
        _, d1, d2 = _d2_parts(q, s)
        step = jnp.where(d2 > 0, -d1 / jnp.where(d2 > 0, d2, 1.0), -jnp.sign(d1))
        s = jnp.clip(s + step, 0.0, 1.0)
    s = jax.lax.stop_gradient(s)  # the minimum's gradient is that of D at the minimiser
    d, d1, _ = _d2_parts(q, s)
    d_start, d_end = _d2_parts(q, 0.0)[0], _d2_parts(q, 1.0)[0]
    value = jnp.minimum(d, jnp.minimum(d_start, d_end))
    mu = jnp.maximum(low, TINY)
    s_low = jnp.clip(s - d1 / mu, 0.0, 1.0)  # minimiser of the strong-convexity minorant
    convex = d + d1 * (s_low - s) + 0.5 * mu * (s_low - s) ** 2
    other = interpolation_bound(d_start, d_end, jnp.maximum(high, 0.0) / 2.0)
    bound = jnp.where(low > 0, jnp.minimum(convex, value), other)
    return value, jax.lax.stop_gradient(bound)


def far_bound(clear, radius: float, speed, accel, h: float):
    """Lower bound of the clearance along any sub-step whose two end clearances are >= `clear`,
    for path speed <= `speed` and acceleration <= `accel`: D'' <= 2 (V^2 + rho A) with the
    distance rho <= d + 1.5 V h over the sub-step, and the result increases with d."""
    d = radius + clear
    d2 = d * d - (speed**2 + (d + 1.5 * speed * h) * accel) * h * h / 4.0
    bound = jnp.sqrt(jnp.maximum(d2, 0.0)) - radius
    bound = jnp.where(d < accel * h * h / 8.0, -radius, bound)  # too near the centre to say
    return jnp.where(jnp.isfinite(clear), bound, jnp.inf)


def _minimum(arrays):
    return functools.reduce(jnp.minimum, arrays)


def wind_norm(w: jax.Array, axes: tuple[int, ...]) -> jax.Array:
    """The largest |w| over the pieces (..., P, 3) along the wind axes, (...)."""
    return jnp.sqrt(jnp.max(sum(w[..., a] ** 2 for a in axes), axis=-1))


def sampled_bound(
    plant: Plant,
    ref: Reference,
    path_d2: tuple[jax.Array, ...],
    max_thrust: jax.Array,
    path_speed: jax.Array,
    wind_max: jax.Array,
) -> jax.Array:
    """A certified lower bound of a flight's continuous path clearance from its sampled minimum
    squared distance per sphere, its largest force (N), its path speed bound (m/s) and its
    largest |w| (force wind, drag): |p''| <= |u|max / m + |g| + |w| (force), and under drag
    (rate a = c / m) |p''| <= |u|max / m + |g| + a (|w| + V)."""
    if plant.vv != 1.0:  # drag: |p''| = |u / m + g + a w - a v| <= ... + a (|w| + V)
        form = damped_form(plant)
        h, rate = form["h"], form["rate"]
        gravity = math.sqrt(sum(g**2 for g in form["gravity"]))
        accel = form["inv_mass"] * max_thrust + gravity + rate * (wind_max + path_speed)
    else:
        form = polynomial_form(plant)
        h = form["h"]
        gravity = math.sqrt(sum((zv / h) ** 2 for zv in plant.zv))
        accel = form["inv_mass"] * max_thrust + gravity + (wind_max if form["wind2"] else 0.0)
    bounds = [
        far_bound(jnp.sqrt(d2) - r, r, path_speed, accel, h) for d2, r in zip(path_d2, ref.radii)
    ]
    return functools.reduce(jnp.minimum, bounds)


def _states_at(plant: Plant, form: dict[str, float], node, tau):
    """Positions and velocities (per axis, shaped like tau) at times tau (s) after the start of
    intervals given as node = (x (..., 6), us (..., 3), du (..., 3), w (..., P, 3)) that
    broadcast against tau: the interval's closed form (force ramp over dt, wind pieces of
    length dt / P), with no table look-ups."""
    x, us, du, w = node
    S, h = plant.n_substeps, form["h"]
    dt = S * h
    pieces = w.shape[-2]
    length = dt / pieces
    u = tau[..., None] - length * np.arange(pieces)  # time into each piece (..., P)
    inside = jnp.clip(u, 0.0, length)  # time spent in each piece so far
    swept = jnp.where(u <= length, 0.5 * inside**2, length * u - 0.5 * length**2)
    drift, force = form["wind1"] / h, 2.0 * form["wind2"] / h**2  # wind into p', into p''
    p, v = [], []
    for i in range(3):
        a = form["inv_mass"] * us[..., i] + plant.zv[i] / h
        b = form["inv_mass"] * du[..., i] / dt
        pi = x[..., i] + tau * (x[..., 3 + i] + tau * (a / 2.0 + tau * b / 6.0))
        vi = x[..., 3 + i] + tau * (a + tau * b / 2.0)
        if i in plant.wind_axes:
            wi = w[..., i]
            if drift:
                pi = pi + drift * jnp.sum(wi * inside, axis=-1)
            if force:
                pi = pi + force * jnp.sum(wi * swept, axis=-1)
                vi = vi + force * jnp.sum(wi * inside, axis=-1)
        p.append(pi)
        v.append(vi)
    return p, v


def refine_flight(
    plant: Plant,
    ref: Reference,
    ramp: Callable[[jax.Array, jax.Array], tuple[Scalars, Scalars]],
    wind: jax.Array,
    nodes: Scalars,
    x_end: Scalars,
    node_clear: jax.Array,
    start_d2: tuple[jax.Array, ...],
    path_d2: tuple[jax.Array, ...],
    accel_max: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """(minimum path clearance, certified lower bound) of one flight: the minimum is attained
    on the path, and exact where the two agree (to `exact_tol`). From the interval start states
    `nodes` (6 arrays (N,)), the final state, the sampled minimum clearance of each interval's
    sub-step ends over all spheres `node_clear` (N,), the start's squared sphere distances,
    the sampled minimum squared distance per sphere `path_d2`, the flight's largest
    |u / m + g|, and `ramp(k, x)`: interval k's saturated force ramp from its start state."""
    _spheres_only(ref, "refine_flight")
    form = polynomial_form(plant)
    S, h, N = plant.n_substeps, plant.pv, nodes[0].shape[0]
    dt, dtype, J = S * h, nodes[0].dtype, len(ref.radii)
    centers, radii = jnp.asarray(ref.centers, dtype), jnp.asarray(ref.radii, dtype)
    sampled = jnp.sqrt(jnp.stack(path_d2)) - radii  # (J,) sampled minimum per sphere
    j1 = jnp.argmin(sampled)  # the sphere nearest to the path
    c1, r1 = centers[j1], radii[j1]
    k1 = jnp.argmin(node_clear)
    if N > 1:  # the interval of the minimum and its neighbour with the smaller minimum
        before = node_clear[jnp.maximum(k1 - 1, 0)] <= node_clear[jnp.minimum(k1 + 1, N - 1)]
        left = (k1 >= 1) & ((k1 == N - 1) | before)
        first = jnp.clip(k1 - left.astype(k1.dtype), 0, N - 2)
    else:
        first = jnp.zeros((), k1.dtype)
    n_pair = min(N, 2)
    x_all = jnp.stack([jnp.concatenate([nodes[i], x_end[i][None]]) for i in range(6)], axis=1)
    speeds = jnp.sqrt(jnp.sum(x_all[:, 3:] ** 2, axis=1))  # (N + 1,)
    rows = first + jnp.arange(n_pair)
    x_pair = x_all[rows]  # (2, 6)
    us, ue = jax.vmap(ramp)(rows, x_pair)
    us, ue = jnp.stack(us, axis=-1), jnp.stack(ue, axis=-1)  # (2, 3)
    du = ue - us
    w_pair = wind[rows]  # (2, P, 3)
    drift, force = form["wind1"] != 0.0, form["wind2"] != 0.0
    wmax = wind_norm(w_pair, plant.wind_axes)  # (2,)
    accel = [
        jnp.sqrt(sum((form["inv_mass"] * u[:, i] + plant.zv[i] / h) ** 2 for i in range(3)))
        for u in (us, ue)
    ]
    accel = jnp.maximum(*accel) + (wmax if force else 0.0)
    speed = (speeds[rows] + speeds[rows + 1] + accel * dt) / 2.0 + (wmax if drift else 0.0)

    # squared distances to the nearest sphere at the pair's sub-step ends 0..n_pair S
    tau = h * np.arange(1, S + 1)
    pair = (x_pair[:, None], us[:, None], du[:, None], w_pair[:, None])
    p, _ = _states_at(plant, form, pair, jnp.asarray(tau, dtype))  # (2, S) per axis
    d2_ends = sum((p[i] - c1[i]) ** 2 for i in range(3)).reshape(-1)
    d2_first = sum((x_pair[0, i] - c1[i]) ** 2 for i in range(3))
    d2_pair = jnp.concatenate([d2_first[None], d2_ends])  # (n_pair S + 1,)
    n_sub = n_pair * S  # sub-step r = 1..n_sub of the pair spans its ends r - 1 -> r

    # the window: the sub-steps around the minimum's end, minimised exactly
    r = jnp.argmin(d2_pair) + np.arange(1 - WINDOW_HALF, WINDOW_HALF + 1)  # (2 WINDOW_HALF,)
    valid = (r >= 1) & (r <= n_sub)
    r_c = jnp.clip(r, 1, n_sub)
    second = r_c > S
    j = jnp.where(second, r_c - S, r_c)  # sub-step 1..S of its interval
    pick = second.astype(jnp.int32)
    node = (x_pair[pick], us[pick], du[pick], w_pair[pick])
    p0, v0 = _states_at(plant, form, node, (j - 1) * h)
    ua = us[pick] + du[pick] * ((j - 1) / S)[:, None]
    ub = us[pick] + du[pick] * (j / S)[:, None]
    wj = w_pair[pick, (j - 1) // (S // w_pair.shape[1])]  # (2 WINDOW_HALF, 3)
    p0 = tuple(p0[i] - c1[i] for i in range(3))
    cubics = substep_cubics(plant, form, p0, v0, ua.T, ub.T, wj.T)
    value, low = minimise_substep(cubics)
    values = jnp.where(valid, jnp.sqrt(value) - r1, jnp.inf)
    lows = jnp.where(valid, jnp.sqrt(jnp.maximum(low, 0.0)) - r1, jnp.inf)

    # the pair's other sub-steps: the interpolation bound of their end values
    outside = jnp.all(np.arange(1, n_sub + 1)[:, None] != jnp.where(valid, r, -1), axis=1)
    speed_r, accel_r = jnp.repeat(speed, S), jnp.repeat(accel, S)
    da, db = d2_pair[:-1], d2_pair[1:]
    rho = jnp.sqrt(jnp.maximum(da, db)) + speed_r * h / 2.0  # distance bound over the sub-step
    q = (speed_r**2 + rho * accel_r) * h * h  # D'' in s is at most 2 q
    local = jnp.sqrt(jnp.maximum(interpolation_bound(da, db, q), 0.0)) - r1
    local_bound = jnp.min(jnp.where(outside, local, jnp.inf))

    # every other sub-step and sphere: the sampled ends' minimum and the flight's path bounds
    wmax_all = jnp.max(wind_norm(wind, plant.wind_axes))
    accel_far = accel_max + (wmax_all if force else 0.0)
    speed_far = jnp.max(speeds[:-1] + speeds[1:] + accel_far * dt) / 2.0
    speed_far = speed_far + (wmax_all if drift else 0.0)
    elsewhere = (np.arange(N) < first) | (np.arange(N) >= first + n_pair)
    far = jnp.min(jnp.where(elsewhere, node_clear, jnp.inf))
    # the pair's last end starts the next interval's first sub-step, the flight's start ends
    # the first sub-step when the pair does not hold it
    far = jnp.minimum(far, jnp.where(first + n_pair <= N - 1, jnp.sqrt(d2_pair[-1]) - r1, jnp.inf))
    start = jnp.sqrt(jnp.stack(start_d2)[j1]) - r1
    far = jnp.minimum(far, jnp.where(first > 0, start, jnp.inf))
    bounds = []
    for jj in range(J):  # the other spheres' sampled minima cover all their sub-steps; the
        # nearest sphere's sub-steps outside the pair have ends no nearer than `far`
        far_j = jnp.where(j1 == jj, far, sampled[jj])
        bounds.append(far_bound(far_j, ref.radii[jj], speed_far, accel_far, h))
    upper = jnp.minimum(jnp.min(values), jnp.min(sampled))
    lower = _minimum([jnp.min(lows), local_bound, *bounds])
    return upper, jax.lax.stop_gradient(jnp.minimum(lower, upper))


# ----------------------------------------------------------------------------- drag

SERIES_TERMS = 24  # of the phi functions' series for a h <= 1: the next term is below 1e-24


def damped_form(plant: Plant) -> dict[str, Any]:
    """The drag channel's sub-step (v' = u / m + g + a w - a v, rate a = c / m) from the plant's
    map: its length h (s), rate a (1/s), 1 / m and g, checked against the closed form."""
    h = plant.dt / plant.n_substeps
    rate = plant.vw / plant.pv  # (1 - e^{-a h}) / ((1 - e^{-a h}) / a), precise as a -> 0
    g1, g2, _ = (float(g) for g in phis(np.asarray(rate * h)))
    inv_mass = (plant.vm + plant.vp) / plant.pv
    gravity = tuple(z / plant.pv for z in plant.zv)
    form = dict(h=h, rate=rate, inv_mass=inv_mass, gravity=gravity)
    checks = (
        (plant.vv, math.exp(-rate * h)),  # v kept
        (plant.pv, h * g1),  # p from v
        (plant.vw, rate * h * g1),  # v from w
        (plant.pw, rate * h * h * g2),  # p from w
        (plant.pm + plant.pp, inv_mass * h * h * g2),  # p from a held force
    )
    for got, want in checks:
        if not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-300):
            raise ValueError("the sub-step map is not that of a point mass under linear drag")
    return form


def phis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g_k(x) = sum_n (-x)^n / (n + k)! for k = 1, 2, 3 (x >= 0): with t g_1(a t), t^2 g_2,
    t^3 g_3 the integrals of exp(-a t) once, twice and three times; by their series for x <= 1
    (no cancellation as a -> 0), in closed form above."""
    x = np.asarray(x, dtype=float)
    small = np.minimum(x, 1.0)
    out = []
    for k in (1, 2, 3):
        term = np.full_like(small, 1.0 / math.factorial(k))
        total = term
        for n in range(1, SERIES_TERMS):
            term = term * (-small) / (n + k)
            total = total + term
        out.append(total)
    big = np.maximum(x, 1.0)
    em = np.expm1(-big)
    closed = (-em / big, (big + em) / big**2, (big * big / 2.0 - big - em) / big**3)
    return tuple(np.where(x <= 1.0, o, c) for o, c in zip(out, closed))


def _substeps(
    plant: Plant,
    start: np.ndarray,
    states: np.ndarray,
    u_start: np.ndarray,
    u_end: np.ndarray,
    wind: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of recorded flights (starts (n, 6), sub-step end states (n, N, S, 6), ramps (n, N, 3),
    winds (n, N, P, 3)): every sub-step's start state (n, N, S, 6), the force at its ends
    (n, N, S + 1, 3) and its wind on the plant's wind axes (n, N, S, 3)."""
    S = states.shape[2]
    nodes = np.concatenate([start[:, None], states[:, :-1, -1]], axis=1)  # (n, N, 6)
    begin = np.concatenate([nodes[:, :, None], states[:, :, :-1]], axis=2)
    frac = np.arange(S + 1) / S
    ramp = u_start[:, :, None] + (u_end - u_start)[:, :, None] * frac[:, None]
    mask = np.zeros(3)
    mask[list(plant.wind_axes)] = 1.0
    return begin, ramp, np.repeat(wind, S // wind.shape[2], axis=2) * mask


def damped_segments(
    plant: Plant,
    start: np.ndarray,
    states: np.ndarray,
    u_start: np.ndarray,
    u_end: np.ndarray,
    wind: np.ndarray,
) -> dict[str, Any]:
    """Every sub-step of recorded flights under drag (starts (n, 6), sub-step end states
    (n, N, S, 6), ramps (n, N, 3), winds (n, N, P, 3)) as rows (n N S, 3): its start p0, v0 and
    its forcing f(t) = f0 + f1 t = u(t) / m + g + a w; with the rate a and the length h."""
    form = damped_form(plant)
    begin, ramp, w = _substeps(plant, start, states, u_start, u_end, wind)
    a, h, inv_mass = form["rate"], form["h"], form["inv_mass"]
    f0 = inv_mass * ramp[:, :, :-1] + np.asarray(form["gravity"]) + a * w
    f1 = inv_mass * (ramp[:, :, 1:] - ramp[:, :, :-1]) / h

    def rows(x):
        return x.reshape(-1, 3)

    return dict(
        p0=rows(begin[..., :3]), v0=rows(begin[..., 3:]), f0=rows(f0), f1=rows(f1), rate=a, h=h
    )


def damped_state(seg: dict[str, Any], idx: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Position, velocity and acceleration (m, 3) at times t (m,) (s) into sub-steps idx (m,)
    of `damped_segments`: the exact solution of v' = f0 + f1 t - a v."""
    a = seg["rate"]
    p0, v0, f0, f1 = (seg[k][idx] for k in ("p0", "v0", "f0", "f1"))
    g1, g2, g3 = (g[:, None] for g in phis(a * t))
    t = t[:, None]
    decay = np.exp(-a * t)
    p = p0 + t * (v0 * g1 + t * (f0 * g2 + t * f1 * g3))
    v = v0 * decay + t * (f0 * g1 + t * f1 * g2)
    acc = (f0 - a * v0) * decay + t * f1 * g1
    return p, v, acc


def damped_clearance(seg: dict[str, Any], n: int, obstacle: Sphere | Cylinder, tol: float):
    """The minimum signed distance (n,) to `obstacle` over the continuous damped path of n
    flights (`damped_segments`), attained on the path and within `tol` of the minimum
    (`branch_and_bound`). On an interval about t_m of half-width r h, with v'' = (f1 - a f0 +
    a^2 v0) exp(-a t) bounded by its value at t = 0: |v| <= |v(t_m)| + |v'(t_m)| r h + |v''|
    (r h)^2 / 2 and |v'| <= |v'(t_m)| + |v''| r h, per axis."""
    h, a = seg["h"], seg["rate"]
    jerk = np.abs(seg["f1"] - a * seg["f0"] + a * a * seg["v0"])  # >= |v''| on the sub-step

    def path(idx, mid, r):
        p, v, acc = damped_state(seg, idx, mid * h)
        rt = (r * h)[:, None]
        v_max = np.abs(v) + np.abs(acc) * rt + jerk[idx] * rt**2 / 2.0
        a_max = np.abs(acc) + jerk[idx] * rt
        return p, h * v, h * v_max, h * h * a_max  # in the normalised time s = t / h

    ends = (seg["p0"], damped_state(seg, np.arange(len(seg["p0"])), np.full(len(seg["p0"]), h))[0])
    return branch_and_bound(path, ends, n, obstacle, tol)


# ----------------------------------------------------------------------------- the host's check


def path_cubics(
    plant: Plant,
    start: np.ndarray,
    states: np.ndarray,
    u_start: np.ndarray,
    u_end: np.ndarray,
    wind: np.ndarray,
) -> np.ndarray:
    """The cubics of every sub-step's position (n, N, S, 3, 4) from recorded flights: the
    starts (n, 6), the sub-step end states (n, N, S, 6), the ramps (n, N, 3), winds (n, N, P, 3)."""
    form = polynomial_form(plant)
    begin, ramp, w = _substeps(plant, start, states, u_start, u_end, wind)
    h = form["h"]
    a1 = h * begin[..., 3:] + form["wind1"] * w
    a2 = form["ramp2"] * ramp[:, :, :-1] + np.asarray(plant.zp) + form["wind2"] * w
    a3 = form["ramp3"] * (ramp[:, :, 1:] - ramp[:, :, :-1])
    return np.stack([begin[..., :3], a1, a2, a3], axis=-1)


def exact_min_d2(cubics: np.ndarray, center: np.ndarray) -> np.ndarray:
    """min over s in [0, 1] of |p(s) - center|^2 for cubics (..., 3, 4): the degree-6
    polynomial at its ends and at the real parts of all roots of D' (the eigenvalues of its
    companion matrix, each also polished by Newton steps on D')."""
    a = np.array(cubics, dtype=float)
    a[..., 0] -= center
    flat = a.reshape(-1, 3, 4)
    rows = len(flat)
    d = np.zeros((rows, 7))  # D, low -> high
    for m in range(4):
        for k in range(4):
            d[:, m + k] += np.sum(flat[..., m] * flat[..., k], axis=-1)
    d1 = d[:, 1:] * np.arange(1, 7)  # D'
    d2 = d1[:, 1:] * np.arange(1, 6)  # D''
    scale = np.max(np.abs(d1), axis=1, keepdims=True)
    c = d1 / np.where(scale > 0, scale, 1.0)
    significant = np.abs(c) > 1e-13
    degree = np.where(significant.any(axis=1), 5 - np.argmax(significant[:, ::-1], axis=1), 0)
    roots = np.full((rows, 5), 0.5)
    for deg in range(1, 6):
        sel = np.nonzero(degree == deg)[0]
        if len(sel):
            comp = np.zeros((len(sel), deg, deg))
            comp[:, 1:, :-1] = np.eye(deg - 1)
            comp[:, :, -1] = -c[sel, :deg] / c[sel, deg : deg + 1]
            roots[sel, :deg] = np.clip(np.linalg.eigvals(comp).real, 0.0, 1.0)
    s = roots.copy()
    for _ in range(6):
        num, den = _poly(d1, s), _poly(d2, s)
        step = np.where(den > 0, -num / np.where(den > 0, den, 1.0), 0.0)
        s = np.clip(s + step, 0.0, 1.0)
    s = np.concatenate([np.zeros((rows, 1)), np.ones((rows, 1)), roots, s], axis=1)
    return np.min(_poly(d, s), axis=1).reshape(a.shape[:-2])


def _poly(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per row the polynomial with coefficients c (rows, n), low -> high, at s (rows, m)."""
    out = np.zeros_like(s)
    for k in range(c.shape[1] - 1, -1, -1):
        out = out * s + c[:, k : k + 1]
    return out


def substep_bounds(cubics: np.ndarray, center: np.ndarray) -> np.ndarray:
    """A rigorous lower bound of min |p(s) - center|^2 over each sub-step (...): the
    interpolation bound of its end values with the largest D'' over the sub-step."""
    a = np.array(cubics, dtype=float)
    a[..., 0] -= center
    q = tuple(tuple(a[..., i, m] for m in range(4)) for i in range(3))
    _, high = _curvature_bounds(q, np.maximum, np.minimum)
    da = sum(a[..., i, 0] ** 2 for i in range(3))
    db = sum(np.sum(a[..., i, :], axis=-1) ** 2 for i in range(3))
    return interpolation_bound(
        da, db, np.maximum(high, 0.0) / 2.0, np.where, np.minimum, np.maximum
    )


def exact_clearance(plant: Plant, ref: Reference, cubics: np.ndarray) -> np.ndarray:
    """The exact minimum path clearance (n,) of flights given as sub-step cubics
    (n, N, S, 3, 4): per sphere, every sub-step whose lower bound lies below the best value
    found so far is minimised exactly."""
    n = cubics.shape[0]
    best = np.full(n, np.inf)
    lows, centers = [], [np.asarray(c, float) for c in ref.centers]
    for c, r in zip(centers, ref.radii):
        ends = np.sqrt(np.sum((np.sum(cubics, axis=-1) - c) ** 2, axis=-1)) - r  # s = 1
        starts = np.sqrt(np.sum((cubics[..., 0] - c) ** 2, axis=-1)) - r  # s = 0
        best = np.minimum(best, np.minimum(ends, starts).reshape(n, -1).min(axis=1))
        low = substep_bounds(cubics, c)
        lows.append(np.sqrt(np.maximum(low, 0.0)) - r)
    for c, r, low in zip(centers, ref.radii, lows):
        flight, k, j = np.nonzero(low < best[:, None, None])
        if len(flight):
            value = np.sqrt(exact_min_d2(cubics[flight, k, j], c)) - r
            np.minimum.at(best, flight, value)
    return best


def padding(n: int, smallest: int = 64, factor: int = 2) -> np.ndarray:
    """Indices padding a batch of n >= 1 to the next of the sizes smallest * factor^i (the first
    flight repeated): batches of few flights compile one of few shapes."""
    size = smallest
    while size < n:
        size *= factor
    return np.concatenate([np.arange(n), np.zeros(size - n, int)])


@jax.jit
def _minimise_path(cubics: jax.Array, centers: jax.Array, radii: jax.Array):
    """(minimum attained, certified lower bound) of the clearance (n,) over every sub-step of
    flights given as sub-step cubics (n, N, S, 3, 4), each minimised by `minimise_substep`."""
    values, lows = [], []
    for j in range(centers.shape[0]):
        q = tuple(
            tuple(cubics[..., i, m] - (centers[j, i] if m == 0 else 0.0) for m in range(4))
            for i in range(3)
        )
        value, low = minimise_substep(q)
        values.append(jnp.min(jnp.sqrt(value), axis=(1, 2)) - radii[j])
        lows.append(jnp.min(jnp.sqrt(jnp.maximum(low, 0.0)), axis=(1, 2)) - radii[j])
    return jnp.min(jnp.stack(values), axis=0), jnp.min(jnp.stack(lows), axis=0)


def reexamine(
    plant: Plant,
    ref: Reference,
    wind: Any,
    eta0: Any,
    fly_recorded: Callable[..., tuple[Any, dict[str, Any]]],
) -> np.ndarray:
    """The exact minimum path clearance (n,) of flights (winds (n, N, P, 3), initial deviations
    (n, 6)), re-flown by `fly_recorded(wind, eta0)` with their sub-step states recorded (the
    batch padded to one of few sizes, so few shapes compile): every sub-step minimised as in
    the kernel's window, and the flights that leaves uncertified by the roots of D'
    (`exact_clearance`); the cylinders by `cylinder_clearance`; under drag every obstacle by
    `damped_clearance`. float64 whatever the flights' dtype."""
    wind, eta0 = np.asarray(wind), np.asarray(eta0)
    n = len(wind)
    pad = padding(n, smallest=8)
    _, rec = fly_recorded(jnp.asarray(wind[pad]), jnp.asarray(eta0[pad]))
    states, us, ue = (np.asarray(rec[k]).astype(float) for k in ("states", "u_start", "u_end"))
    start = np.asarray(ref.x_nom[0], float) + eta0[pad].astype(float)
    if plant.vv != 1.0:  # drag: no cubic form, every sub-step by branch and bound
        return _damped_reexamine(plant, ref, start, states, us, ue, wind[pad].astype(float), n)
    cubics = path_cubics(plant, start, states, us, ue, wind[pad].astype(float))
    cylinders = [cylinder_clearance(cubics[:n], c, exact_tol(np.float64)) for c in ref.cylinders]
    if not ref.centers:
        return functools.reduce(np.minimum, cylinders, np.full(n, np.inf))
    upper, lower = _minimise_path(
        jnp.asarray(cubics), jnp.asarray(ref.centers, float), jnp.asarray(ref.radii, float)
    )
    upper, lower = np.asarray(upper)[:n], np.asarray(lower)[:n]
    uncertified = np.nonzero(upper - lower > exact_tol(np.float64))[0]
    if len(uncertified):
        upper[uncertified] = np.minimum(
            upper[uncertified], exact_clearance(plant, ref, cubics[uncertified])
        )
    return functools.reduce(np.minimum, cylinders, upper)


DAMPED_CHUNK = 64  # flights per branch and bound under drag (bounded memory)


def _damped_reexamine(plant, ref, start, states, us, ue, wind, n: int) -> np.ndarray:
    """`reexamine` under drag: the first n recorded flights, DAMPED_CHUNK at a time."""
    obstacles = [Sphere(center=c, radius=r) for c, r in zip(ref.centers, ref.radii)]
    obstacles += list(ref.cylinders)
    best = np.full(n, np.inf)
    for lo in range(0, n, DAMPED_CHUNK):
        part = slice(lo, min(lo + DAMPED_CHUNK, n))
        seg = damped_segments(plant, start[part], states[part], us[part], ue[part], wind[part])
        for obstacle in obstacles:
            clear = damped_clearance(seg, len(start[part]), obstacle, exact_tol(np.float64))
            best[part] = np.minimum(best[part], clear)
    return best


def second_order(r: np.ndarray, value: np.ndarray, slope: np.ndarray, curvature: np.ndarray):
    """Lower bound of a function on [m - r, m + r] from its value and slope at m and a bound on
    the magnitude of its second derivative there."""
    return value - np.abs(slope) * r - curvature * r**2 / 2.0


def cylinder_clearance(cubics: np.ndarray, cylinder: Cylinder, tol: float) -> np.ndarray:
    """The minimum signed distance (n,) to `cylinder` over the continuous path of flights given
    as sub-step cubics (n, N, S, 3, 4), attained on the path and within `tol` of the minimum
    (`branch_and_bound`, the cubic's derivatives bounded on each interval)."""
    q = cubics.reshape(-1, 3, 4)

    def path(idx, mid, r):
        a, s, rr = q[idx], mid[:, None], r[:, None]
        p = a[..., 0] + s * (a[..., 1] + s * (a[..., 2] + s * a[..., 3]))
        v = a[..., 1] + s * (2.0 * a[..., 2] + 3.0 * s * a[..., 3])
        acc = 2.0 * a[..., 2] + 6.0 * s * a[..., 3]
        third = np.abs(a[..., 3])
        v_max = np.abs(v) + np.abs(acc) * rr + 3.0 * third * rr**2  # per axis, on the interval
        a_max = np.abs(acc) + 6.0 * third * rr
        return p, v, v_max, a_max

    ends = (q[..., 0], np.sum(q, axis=-1))
    return branch_and_bound(path, ends, cubics.shape[0], cylinder, tol)


def branch_and_bound(
    path: Callable[..., tuple[np.ndarray, ...]],
    ends: tuple[np.ndarray, np.ndarray],
    n: int,
    obstacle: Sphere | Cylinder,
    tol: float,
) -> np.ndarray:
    """The minimum signed distance (n,) to `obstacle` over the continuous path of flights whose
    sub-steps (rows, the flights' in order) give `path(rows, mid, r)`: the position p, its
    derivative v in the normalised time s and per-axis bounds of |p'| and |p''| on the
    intervals [mid - r, mid + r]; `ends`, the positions at s = 0 and 1 (rows, 3). The result is
    attained on the path and within `tol` of the minimum.

    Branch and bound on each sub-step's normalised time: an interval of half-width r about s_m
    is dropped once a lower bound of f = sd(p(s)) on it exceeds the best value less `tol`. The
    bounds, each valid on its own: f(s_m) - V r (V >= |p'| there, sd is 1-Lipschitz); where
    that is positive, f(s_m) - |f'(s_m)| r - K r^2 / 2 with K = V^2 / d + A >= |f''| (outside
    a convex set the distance's Hessian is at most 1 / d, A >= |p''|); and the same second-
    order bounds of the distance to a sphere's centre less its radius, or of a cylinder's side
    distance rho - R and cap distances z - z_max, z_min - z, which sd is never below (they hold
    inside, where a flight's minimum lies if it collides)."""
    rows = len(ends[0])
    owner = np.repeat(np.arange(n), rows // max(n, 1))
    best = np.full(n, np.inf)
    np.minimum.at(best, owner, np.minimum(*(obstacle.signed_distance(e) for e in ends)))
    idx, lo, hi = np.arange(rows), np.zeros(rows), np.ones(rows)
    for _ in range(200):  # halves the intervals: 200 levels is far below float resolution
        if not len(idx):
            break
        mid, r = (lo + hi) / 2.0, (hi - lo) / 2.0
        p, v, v_max, a_max = path(idx, mid, r)
        f = obstacle.signed_distance(p)
        np.minimum.at(best, owner[idx], f)
        low = _interval_bound(obstacle, p, v, v_max, a_max, f, r)
        keep = low < best[owner[idx]] - tol
        idx, lo, hi, mid = idx[keep], lo[keep], hi[keep], mid[keep]
        idx = np.concatenate([idx, idx])
        lo, hi = np.concatenate([lo, mid]), np.concatenate([mid, hi])
    return best


def _interval_bound(obstacle, p, v, v_max, a_max, f, r) -> np.ndarray:
    """`branch_and_bound`'s lower bound of sd(p(s)) on the intervals about their midpoints."""
    V, A = np.linalg.norm(v_max, axis=1), np.linalg.norm(a_max, axis=1)
    low = f - V * r
    slope = np.sum(obstacle.normal(p) * v, axis=1)
    positive = low > 0
    d = np.where(positive, low, 1.0)
    low = np.where(positive, np.maximum(low, second_order(r, f, slope, V**2 / d + A)), low)
    if isinstance(obstacle, Sphere):  # |p - c| - R, smooth off the centre
        radial = p - np.asarray(obstacle.center)
        return np.maximum(low, _radial_bound(radial, v, V, A, r, obstacle.radius))
    z_lo, z_hi = obstacle.z_range
    side = _radial_bound(
        p[:, :2] - np.asarray(obstacle.center),
        v[:, :2],
        np.linalg.norm(v_max[:, :2], axis=1),
        np.linalg.norm(a_max[:, :2], axis=1),
        r,
        obstacle.radius,
    )
    low = np.maximum(low, side)
    if np.isfinite(z_hi):
        low = np.maximum(low, second_order(r, p[:, 2] - z_hi, v[:, 2], a_max[:, 2]))
    if np.isfinite(z_lo):
        low = np.maximum(low, second_order(r, z_lo - p[:, 2], v[:, 2], a_max[:, 2]))
    return low


def _radial_bound(radial, v, V, A, r, radius) -> np.ndarray:
    """Lower bound of rho - radius on the intervals, rho = |radial| (the offset from a centre
    or axis, speed <= V, acceleration <= A there): second order where rho stays positive
    (rho'' <= V^2 / rho + A), -inf elsewhere."""
    rho = np.linalg.norm(radial, axis=1)
    rho_low = rho - V * r
    away = rho_low > 0  # off the centre on the whole interval: rho is smooth there
    e_r = radial / np.where(rho > 0, rho, 1.0)[:, None]
    bound = second_order(
        r, rho - radius, np.sum(e_r * v, axis=1), V**2 / np.where(away, rho_low, 1.0) + A
    )
    return np.where(away, bound, -np.inf)
