"""Vmapped rollouts: `jax.vmap` over samples of a `lax.scan` over nodes, sub-steps in closed form.

The physics is that of `jaxscp.simulate`: in interval k the force ramps from u_start_k to
u_end_k (saturated), S sub-steps of h = dt / S with the wind held over each, each propagated
with the exact FOH sub-step map. The point mass is a double integrator per axis, so the
sub-step map is a handful of scalars per axis (`Plant`); the kernel is written with scalar
components, which XLA turns into fused loops over the batch. The plant and the obstacles are
plain numbers compiled in as constants, and the sub-step minimum of the distances to all
spheres is one reduction per node, so the sub-step positions are computed once. A scenario
with cylinders (`jaxscp.obstacles`) adds their signed distances to that reduction (a generic
path; a sphere-only scenario compiles the same kernel as without it).

Path clearance is sampled at every sub-step end (`fly`); between two ends the path can dip
closer to an obstacle. `fly_bounded` adds a certified bound on that dip, `fly_exact` the
minimum over the continuous path (`jaxscp.montecarlo.exact`), and `evaluate` uses them so that
collision verdicts are exact for every flight (under drag, which has no cubic path, the
flights the bound leaves open are minimised on the host).

A policy gives the correction added to the nominal ramp from the deviation eta_k = x_k - x_nom_k
observed at node k. Policies are pytrees with `node_inputs()` (arrays with a leading node axis,
scanned) and `correction(inputs_k, eta) -> (du_start, du_end)` on scalar components; a new
vmappable strategy is an entry of `jaxscp.registry` (montecarlo "policy") with its builder in
`POLICIES`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable, Iterator, Mapping
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp import batching
from jaxscp.config import ConfigError, Scenario
from jaxscp.metrics import (
    cylinder_gaps,
    penetration,
    ramp_norms,
    sphere_arrays,
    sphere_gaps,
    squared_distances,
)
from jaxscp.montecarlo import exact as exact_clearance
from jaxscp.montecarlo.exact import no_exact_cylinders
from jaxscp.obstacles import Cylinder
from jaxscp.simulate import substep_maps
from jaxscp.wind import check_axes

log = logging.getLogger("jaxscp")
Scalars = tuple[jax.Array, ...]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Plant:
    """One sub-step of the exact FOH map, per axis: p+ = p + pv v + pm ua + pp ub + zp + pw w,
    v+ = v + vm ua + vp ub + zv + vw w; and the actuator limits. Plain numbers, so a jitted
    flight has them as constants."""

    pv: float  # s
    pm: float  # s^2 / kg
    pp: float
    vm: float  # s / kg
    vp: float
    pw: float  # wind into position
    vw: float  # wind into velocity
    zp: tuple[float, float, float]  # m, gravity
    zv: tuple[float, float, float]  # m/s
    u_min: tuple[float, float, float]  # N
    u_max: tuple[float, float, float]  # N
    thrust_max: float  # N, inf if none
    n_substeps: int
    dt: float  # s
    wind_axes: tuple[int, ...]  # the axes the wind blows along; its other components are ignored
    vv: float = 1.0  # velocity kept per sub-step, exp(-c h / m) under linear drag c (else 1)


# A pytree without leaves: every field is static, so jit specialises on the plant.
jax.tree_util.register_dataclass(
    Plant, data_fields=[], meta_fields=[f.name for f in dataclasses.fields(Plant)]
)


def make_plant(
    scenario: Scenario, n_substeps: int, wind_axes: tuple[int, ...] = (0, 1, 2)
) -> Plant:
    """The scalar sub-step map of `simulate.substep_maps`, checked to have the point-mass form
    (a double integrator per axis, its velocity decaying under drag); the wind acts along
    `wind_axes` (a study's wind axes: the products with the always-zero components of the
    others are left out)."""
    check_axes(wind_axes, "wind_axes")
    m = substep_maps(scenario, n_substeps)
    A, Bm, Bp, E, z = (np.asarray(a) for a in (m.A, m.B_minus, m.B_plus, m.E, m.z))
    I3, O3 = np.eye(3), np.zeros((3, 3))
    pv, vv = A[0, 3], A[3, 3]
    pm, vm, pp, vp, pw, vw = Bm[0, 0], Bm[3, 0], Bp[0, 0], Bp[3, 0], E[0, 0], E[3, 0]
    expected = (
        (A, np.block([[I3, pv * I3], [O3, vv * I3]])),
        (Bm, np.vstack([pm * I3, vm * I3])),
        (Bp, np.vstack([pp * I3, vp * I3])),
        (E, np.vstack([pw * I3, vw * I3])),
    )
    for got, want in expected:
        if not np.allclose(got, want, rtol=0, atol=1e-14):
            raise ValueError("the sub-step map is not that of a point mass per axis")

    def vec(a):
        return tuple(float(x) for x in a)

    return Plant(
        pv=float(pv),
        pm=float(pm),
        pp=float(pp),
        vm=float(vm),
        vp=float(vp),
        pw=float(pw),
        vw=float(vw),
        zp=vec(z[:3]),
        zv=vec(z[3:]),
        u_min=vec(scenario.u_min),
        u_max=vec(scenario.u_max),
        thrust_max=math.inf if scenario.thrust_max is None else float(scenario.thrust_max),
        n_substeps=n_substeps,
        dt=scenario.dt,
        wind_axes=tuple(sorted(set(wind_axes))),
        vv=1.0 if scenario.drag == 0 else float(vv),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """What a flight is measured against: the nominal it tracks, goal, obstacles, funnel.
    The obstacles are plain numbers, compiled in as constants like the plant."""

    x_nom: jax.Array  # (K, 6)
    u_nom: jax.Array  # (K, 3), N
    x_final: jax.Array  # (6,)
    q_inv: jax.Array  # (K, 6, 6), funnel shape inverse Q_k^-1 (zeros without a funnel)
    c: jax.Array  # (K,), funnel levels
    centers: tuple[tuple[float, float, float], ...] = dataclasses.field(
        metadata=dict(static=True)
    )  # (J, 3), m
    radii: tuple[float, ...] = dataclasses.field(metadata=dict(static=True))  # (J,), m
    cylinders: tuple[Cylinder, ...] = dataclasses.field(default=(), metadata=dict(static=True))


class Policy(Protocol):
    """A vmappable feedback law on scalar components."""

    def node_inputs(self) -> Any: ...

    def correction(self, inputs: Any, eta: Scalars) -> tuple[Scalars, Scalars]: ...


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LinearFeedback:
    """u_start = u_nom_k + G_k eta_k, u_end = u_nom_{k+1} + G_k eta_k (held over interval k)."""

    gains: jax.Array  # (N, 3, 6)

    def node_inputs(self) -> jax.Array:
        return self.gains

    def correction(self, G: jax.Array, eta: Scalars) -> tuple[Scalars, Scalars]:
        du = tuple(sum(G[a, b] * eta[b] for b in range(6)) for a in range(3))
        return du, du


_STATIC = (bool, int, str, type(None))  # controller fields compiled in, not traced


@jax.tree_util.register_pytree_node_class
class ControllerPolicy:
    """A `jaxscp.control.Controller` in the kernel: its `step` at every node, its memory in the
    scan's carry. The controller's float and array fields are the pytree's leaves, its other
    fields static; it is rebuilt from them without running its __init__."""

    def __init__(self, controller: Any):
        self.controller = controller

    def tree_flatten(self) -> tuple[list, tuple]:
        c = self.controller
        if not dataclasses.is_dataclass(c):
            return [], (c, None, None)
        names = tuple(f.name for f in dataclasses.fields(c))
        values = [getattr(c, name) for name in names]
        traced = tuple(not isinstance(v, _STATIC) for v in values)
        static = tuple(v for v, t in zip(values, traced) if not t)
        return [v for v, t in zip(values, traced) if t], (type(c), names, (traced, static))

    @classmethod
    def tree_unflatten(cls, aux: tuple, leaves: list) -> ControllerPolicy:
        kind, names, split = aux
        if names is None:
            return cls(kind)
        traced, static = split
        leaves, static = iter(leaves), iter(static)
        controller = object.__new__(kind)
        for name, t in zip(names, traced):
            object.__setattr__(controller, name, next(leaves) if t else next(static))
        return cls(controller)

    def node_inputs(self) -> jax.Array:
        return None  # the controller reads its own data (ref, its fields); nothing is scanned


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SampleMetrics:
    """Per-sample metrics of simulated flights (leading sample axis in a batch)."""

    fuel: jax.Array  # N, sum_{k<N} ||u_start_k||
    fuel_integral: jax.Array  # N s, int ||u(t)|| dt
    node_violation: jax.Array  # m, sum over nodes and spheres of the penetration depth
    min_clearance_node: jax.Array  # m
    min_clearance_path: jax.Array  # m, at every sub-step end and node (`fly`), or along the
    # continuous path (`fly_exact`; `evaluate`: see its exactness)
    collided: jax.Array  # bool, path clearance < 0
    terminal_error: jax.Array  # ||x_N - x_f||_2
    max_thrust: jax.Array  # N
    saturated: jax.Array  # bool, any force clipped by the actuator limits
    ratio_max: jax.Array  # max_k c_k eta_k^T Q_k^-1 eta_k (0 without a funnel)
    ratio_peak_node: jax.Array  # int, node of ratio_max
    ratio_max_after_start: jax.Array  # max over k >= 1 (node 0 is fixed by the start)

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _saturate(u: Scalars, plant: Plant) -> tuple[Scalars, jax.Array]:
    """Clip to the box and the norm bound, as `simulate.saturate`."""
    c = tuple(jnp.clip(u[i], plant.u_min[i], plant.u_max[i]) for i in range(3))
    if math.isfinite(plant.thrust_max):
        norm = jnp.sqrt(c[0] ** 2 + c[1] ** 2 + c[2] ** 2)
        scale = jnp.minimum(1.0, plant.thrust_max / jnp.maximum(norm, 1e-300))
        c = tuple(ci * scale for ci in c)
    sat = (jnp.abs(c[0] - u[0]) > 1e-12) | (jnp.abs(c[1] - u[1]) > 1e-12)
    return c, sat | (jnp.abs(c[2] - u[2]) > 1e-12)


def _ramp(
    plant: Plant, policy: Policy, pol_in: Any, ua_nom, ub_nom, eta: Scalars
) -> tuple[Scalars, Scalars, jax.Array]:
    """The saturated force ramp (u_start, u_end) of an interval from the deviation at its
    start, and whether the actuator limits clipped it."""
    du_a, du_b = policy.correction(pol_in, eta)
    us, sat_a = _saturate(tuple(ua_nom[i] + du_a[i] for i in range(3)), plant)
    ue, sat_b = _saturate(tuple(ub_nom[i] + du_b[i] for i in range(3)), plant)
    return us, ue, sat_a | sat_b


def _ratio(q_inv: jax.Array, c: jax.Array, eta: Scalars) -> jax.Array:
    diag = sum(q_inv[a, a] * eta[a] ** 2 for a in range(6))
    off = sum(q_inv[a, b] * eta[a] * eta[b] for a in range(6) for b in range(a + 1, 6))
    return c * (diag + 2.0 * off)


@jax.custom_jvp
def _min_over_substeps(arrays: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    """Per array (S,) its minimum, as one reduction: the operands' shared inputs (the sub-step
    positions) are computed once for all of them. Differentiated like `jnp.min`."""
    return jax.lax.reduce(
        arrays,
        tuple(jnp.array(jnp.inf, a.dtype) for a in arrays),
        lambda a, b: tuple(jnp.minimum(x, y) for x, y in zip(a, b)),
        (0,),
    )


@_min_over_substeps.defjvp
def _min_over_substeps_jvp(primals, tangents):
    (arrays,), (dots,) = primals, tangents
    mins = _min_over_substeps(arrays)
    return mins, tuple(
        jax.jvp(partial(jnp.min, axis=0), (a,), (t,))[1] for a, t in zip(arrays, dots)
    )


def _coefficients(plant: Plant, pieces: int) -> dict[str, dict[str, np.ndarray]]:
    """Closed form of the sub-step recursion over one interval: the position and velocity at
    the end of sub-step j (j = 1..S) as x0 + t v0 + a us + b du + z + M w, per axis, for a
    ramp us -> us + du and a wind held over `pieces` equal parts of the interval."""
    S = plant.n_substeps
    if S % pieces:
        raise ValueError(f"wind pieces per interval ({pieces}) must divide n_substeps ({S})")
    if plant.vv != 1.0:
        return _damped_coefficients(plant, pieces)
    j = np.arange(1, S + 1)[:, None]
    i = np.arange(S)[None, :]
    mask = (i < j).astype(float)  # (S, S): sub-step i precedes the end of sub-step j
    lag = plant.pv * (j - 1 - i)  # s, time from the end of sub-step i to the end of j
    dv_us = plant.vm + plant.vp
    dv_du = (plant.vm * i + plant.vp * (i + 1)) / S
    dp_us = plant.pm + plant.pp
    dp_du = (plant.pm * i + plant.pp * (i + 1)) / S
    group = np.kron(np.eye(pieces), np.ones((S // pieces, 1)))  # (S, pieces)
    zp, zv = np.asarray(plant.zp), np.asarray(plant.zv)

    def rows(a):
        return np.sum(mask * a, axis=-1)

    p = dict(
        x=np.ones(S),
        v=plant.pv * j[:, 0],
        us=rows(dp_us + lag * dv_us),
        du=rows(dp_du + lag * dv_du),
        z=rows(zp[:, None, None] + lag * zv[:, None, None]).T,  # (S, 3)
        w=(mask * (plant.pw + lag * plant.vw)) @ group,  # (S, pieces)
    )
    v = dict(
        x=np.zeros(S),
        v=np.ones(S),
        us=rows(dv_us + 0 * lag),
        du=rows(dv_du + 0 * lag),
        z=(mask.sum(axis=1)[None, :] * zv[:, None]).T,
        w=(mask * plant.vw) @ group,
    )
    return dict(p=p, v=v, v_end={k: a[-1:] for k, a in v.items()})


def _damped_coefficients(plant: Plant, pieces: int) -> dict[str, dict[str, np.ndarray]]:
    """`_coefficients` of a velocity that decays by `plant.vv` per sub-step (drag), by running
    the sub-step recursion on the coefficients of every input."""
    S = plant.n_substeps
    per_piece = S // pieces
    zp, zv = np.asarray(plant.zp), np.asarray(plant.zv)
    zero = dict(x=0.0, v=0.0, us=0.0, du=0.0, z=np.zeros(3), w=np.zeros(pieces))
    p, v = dict(zero, x=1.0), dict(zero, v=1.0)  # the coefficients of the sub-step's start
    rows_p, rows_v = [], []
    for i in range(S):
        fa, fb = i / S, (i + 1) / S  # the ramp's fraction at the sub-step's ends
        w_i = np.eye(pieces)[i // per_piece]
        new_p = {k: p[k] + plant.pv * v[k] for k in p}
        new_v = {k: plant.vv * v[k] for k in v}
        for new, bm, bp, z, e in (
            (new_p, plant.pm, plant.pp, zp, plant.pw),
            (new_v, plant.vm, plant.vp, zv, plant.vw),
        ):
            new["us"] = new["us"] + bm + bp
            new["du"] = new["du"] + bm * fa + bp * fb
            new["z"] = new["z"] + z
            new["w"] = new["w"] + e * w_i
        p, v = new_p, new_v
        rows_p.append(p)
        rows_v.append(v)
    p_rows, v_rows = (
        {k: np.array([r[k] for r in rows], dtype=float) for k in rows[0]}
        for rows in (rows_p, rows_v)
    )
    return dict(p=p_rows, v=v_rows, v_end={k: a[-1:] for k, a in v_rows.items()})


def _closed_form(c, x0, v0, us, du, w, i, windy):
    """One axis of the closed form: vectors over the sub-steps (or the last one); the wind
    term only where the axis is `windy`."""
    const = partial(jnp.asarray, dtype=x0.dtype)
    out = const(c["x"]) * x0 + const(c["v"]) * v0 + const(c["us"]) * us + const(c["du"]) * du
    out = out + const(c["z"][:, i])
    if not windy:
        return out
    if w.shape[0] == 1:
        return out + const(c["w"][:, 0]) * w[0]
    return out + const(c["w"]) @ w  # a (sub-steps x pieces) product: a matmul over the batch


def fly(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
    record: bool = False,
) -> SampleMetrics | tuple[SampleMetrics, dict[str, jax.Array]]:
    """One flight: wind (N, P, 3) held over P equal parts of each interval (P divides S),
    initial deviation eta0 (6,). Path clearance at every sub-step end and node. With
    `record`, also the states at every sub-step end (N, S, 6) and the saturated ramps
    u_start, u_end (N, 3)."""
    return _flight(plant, ref, policy, wind, eta0, with_ratio, record, "sampled")


def fly_bounded(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
) -> tuple[SampleMetrics, jax.Array]:
    """`fly`, and a certified lower bound of the continuous path clearance (the sampled
    minimum less the most the path can dip between two sampled ends, `exact.sampled_bound`)."""
    return _flight(plant, ref, policy, wind, eta0, with_ratio, False, "bounded")


def fly_exact(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
) -> tuple[SampleMetrics, jax.Array]:
    """`fly` with the path clearance refined in continuous time (`jaxscp.montecarlo.exact`):
    min_clearance_path is attained on the path and, with `collided`, exact unless it exceeds
    the certified lower bound returned alongside by more than `exact.exact_tol`."""
    return _flight(plant, ref, policy, wind, eta0, with_ratio, False, "exact")


def _flight(plant, ref, policy, wind, eta0, with_ratio, record, mode):
    """`fly` (mode "sampled"), `fly_bounded` ("bounded") or `fly_exact` ("exact")."""
    J, C = len(ref.radii), len(ref.cylinders)  # spheres; cylinders (a generic path)
    if C and mode == "exact":  # the in-kernel refinement minimises sphere distances
        raise ConfigError(no_exact_cylinders("all"))
    damped = plant.vv != 1.0  # drag: no cubic path form, the bounds of `exact.damped_form`
    if damped and mode == "exact":
        raise ConfigError(
            "fly_exact refines the path's cubic form inside the kernel, which drag does not "
            "have: use fly_bounded and exact.reexamine"
        )
    stepped = isinstance(policy, ControllerPolicy)  # a Controller, its memory carried
    refine = mode == "exact" and J > 0  # nothing to refine without obstacles
    bounded = mode == "bounded" and J + C > 0
    form = exact_clearance.polynomial_form(plant) if (refine or bounded) and not damped else {}
    b = ()  # one sample: scalar carries
    dtype = wind.dtype
    co = _coefficients(plant, wind.shape[1])
    x0 = tuple(ref.x_nom[0, i] + eta0[i] for i in range(6))
    zero = jnp.zeros(b, dtype)
    d0 = squared_distances(x0[:3], ref.centers)
    carry0 = dict(
        x=x0,
        fuel=zero,
        fuel_integral=zero,
        max_thrust=zero,
        saturated=jnp.zeros(b, bool),
        ratio_max=jnp.full(b, -jnp.inf, dtype) if with_ratio else zero,
        ratio_peak_node=jnp.zeros(b, jnp.int32),
        ratio_later=jnp.full(b, -jnp.inf, dtype) if with_ratio else zero,
    )
    carry0["path_d2"] = tuple(d0)
    g0 = cylinder_gaps(x0[:3], ref.cylinders, jnp)
    if C:
        carry0.update(path_gap=tuple(g0), node_gap=tuple(g0))
    if stepped:
        carry0["memory"] = policy.controller.init(jnp.stack(x0))
    if refine:  # node states and per-interval sampled clearance come out of the scan instead
        carry0["accel_max"] = zero
    else:
        carry0.update(node_d2=tuple(d0), node_violation=zero)
    if bounded:  # the path's speed bound
        carry0["path_speed"] = zero
        if damped or form["wind2"]:
            carry0["wind_max"] = zero

    def node_step(carry, xs):
        k, x_nom, ua_nom, ub_nom, pol_in, w, q_inv, c = xs
        x = carry["x"]
        eta = tuple(x[i] - x_nom[i] for i in range(6))
        out = dict(carry)
        if not refine:
            d2 = squared_distances(x[:3], ref.centers)
            out["node_d2"] = tuple(jnp.minimum(a, b) for a, b in zip(carry["node_d2"], d2))
            out["node_violation"] = carry["node_violation"] + sum(
                penetration(g, jnp) for g in sphere_gaps(d2, ref.radii, jnp)
            )
            if C:
                g = cylinder_gaps(x[:3], ref.cylinders, jnp)
                out["node_gap"] = tuple(jnp.minimum(a, b) for a, b in zip(carry["node_gap"], g))
                out["node_violation"] += sum(penetration(gj, jnp) for gj in g)
        if with_ratio:
            r = _ratio(q_inv, c, eta)
            worse = r > carry["ratio_max"]
            out["ratio_max"] = jnp.where(worse, r, carry["ratio_max"])
            out["ratio_peak_node"] = jnp.where(worse, k, carry["ratio_peak_node"])
            later = jnp.where(k > 0, r, -jnp.inf)
            out["ratio_later"] = jnp.maximum(carry["ratio_later"], later)
        if stepped:
            (ua, ub), out["memory"] = policy.controller.step(k, jnp.stack(x), carry["memory"], ref)
            (us, sat_a), (ue, sat_b) = (_saturate((u[0], u[1], u[2]), plant) for u in (ua, ub))
            sat = sat_a | sat_b
        else:
            us, ue, sat = _ramp(plant, policy, pol_in, ua_nom, ub_nom, eta)
        out["saturated"] = carry["saturated"] | sat
        du = tuple(ue[i] - us[i] for i in range(3))
        norm_start, norm_end, mean_norm = ramp_norms(us, ue, jnp)
        out["fuel"] = carry["fuel"] + norm_start
        out["fuel_integral"] = carry["fuel_integral"] + plant.dt * mean_norm
        out["max_thrust"] = jnp.maximum(carry["max_thrust"], jnp.maximum(norm_start, norm_end))
        if refine:  # |u / m + g| along the ramp is largest at an end
            accel = [_accel_norm(plant, u) for u in (us, ue)]
            out["accel_max"] = jnp.maximum(carry["accel_max"], jnp.maximum(*accel))
        # The sub-step positions read the node's state and ramp from memory: without the
        # barrier XLA fuses the feedback into the sub-step kernel, recomputing it per sub-step.
        x, us, du = jax.lax.optimization_barrier((x, us, du))

        def closed_form(c, i):
            windy = i in plant.wind_axes
            return _closed_form(c, x[i], x[3 + i], us[i], du[i], w[:, i], i, windy)

        p = [closed_form(co["p"], i) for i in range(3)]
        if J and not C:
            mins = _min_over_substeps(tuple(squared_distances(p, ref.centers)))
            out["path_d2"] = tuple(jnp.minimum(a, m) for a, m in zip(carry["path_d2"], mins))
        elif C:
            gaps = cylinder_gaps(p, ref.cylinders, jnp)
            mins = _min_over_substeps((*squared_distances(p, ref.centers), *gaps))
            out["path_d2"] = tuple(jnp.minimum(a, m) for a, m in zip(carry["path_d2"], mins))
            out["path_gap"] = tuple(jnp.minimum(a, m) for a, m in zip(carry["path_gap"], mins[J:]))
        v_end = [closed_form(co["v_end"], i)[0] for i in range(3)]
        out["x"] = tuple(pi[-1] for pi in p) + tuple(v_end)
        if bounded and damped:  # |v(t)| <= |v_k| + F t and <= e^{a (dt - t)} (|v_k+1| +
            # F (dt - t)) for |u / m + g + a w| <= F: at most their values at t = dt / 2
            wmax = exact_clearance.wind_norm(w, plant.wind_axes)
            speeds = [jnp.sqrt(sum(v[3 + i] ** 2 for i in range(3))) for v in (x, out["x"])]
            force = jnp.maximum(*(_accel_norm(plant, u) for u in (us, ue)))
            half = (force + exact_clearance.damped_form(plant)["rate"] * wmax) * plant.dt / 2.0
            growth = plant.vv ** (-plant.n_substeps / 2.0)  # e^{a dt / 2}
            speed = jnp.maximum(speeds[0] + half, growth * (speeds[1] + half))
            out["wind_max"] = jnp.maximum(carry["wind_max"], wmax)
            out["path_speed"] = jnp.maximum(carry["path_speed"], speed)
        elif bounded:  # in the interval |p'| <= (|v_k| + |v_k+1| + A_k dt) / 2 + |w| (drift)
            wmax = exact_clearance.wind_norm(w, plant.wind_axes)
            speeds = [jnp.sqrt(sum(v[3 + i] ** 2 for i in range(3))) for v in (x, out["x"])]
            accel = jnp.maximum(*(_accel_norm(plant, u) for u in (us, ue)))
            if form["wind2"]:
                accel = accel + wmax
                out["wind_max"] = jnp.maximum(carry["wind_max"], wmax)
            speed = (speeds[0] + speeds[1] + accel * plant.dt) / 2.0
            if form["wind1"]:
                speed = speed + wmax
            out["path_speed"] = jnp.maximum(carry["path_speed"], speed)
        if record:
            v = [closed_form(co["v"], i) for i in range(3)]
            ys = (jnp.stack(p + v, axis=-1), jnp.stack(us), jnp.stack(ue))
        elif refine:
            clear = sphere_gaps(mins, ref.radii, jnp)
            ys = (tuple(x), functools.reduce(jnp.minimum, clear), (us, ue) if stepped else ())
        else:
            ys = None
        return out, ys

    N = ref.x_nom.shape[0] - 1
    xs = (
        jnp.arange(N, dtype=jnp.int32),
        ref.x_nom[:-1],
        ref.u_nom[:-1],
        ref.u_nom[1:],
        policy.node_inputs(),
        wind,
        ref.q_inv[:-1],
        ref.c[:-1],
    )
    carry, ys = jax.lax.scan(node_step, carry0, xs)
    x = carry["x"]
    if refine:  # the node metrics from the interval starts and the end
        nodes, node_clear_sampled, ramps = ys
        positions = tuple(jnp.concatenate([nodes[i], x[i][None]]) for i in range(3))
        d2_nodes = squared_distances(positions, ref.centers)
        node_d2 = [jnp.min(a) for a in d2_nodes]
        node_violation = sum(
            jnp.sum(penetration(g, jnp)) for g in sphere_gaps(d2_nodes, ref.radii, jnp)
        )
    else:
        d2 = squared_distances(x[:3], ref.centers)
        node_d2 = [jnp.minimum(a, b) for a, b in zip(carry["node_d2"], d2)]
        node_violation = carry["node_violation"] + sum(
            penetration(g, jnp) for g in sphere_gaps(d2, ref.radii, jnp)
        )
        if C:
            g = cylinder_gaps(x[:3], ref.cylinders, jnp)
            node_gap = [jnp.minimum(a, b) for a, b in zip(carry["node_gap"], g)]
            node_violation = node_violation + sum(penetration(gj, jnp) for gj in g)
    ratio_max, peak, later = carry["ratio_max"], carry["ratio_peak_node"], carry["ratio_later"]
    if with_ratio:
        r = _ratio(ref.q_inv[N], ref.c[N], tuple(x[i] - ref.x_nom[N, i] for i in range(6)))
        peak = jnp.where(r > ratio_max, N, peak)
        ratio_max = jnp.maximum(r, ratio_max)
        later = jnp.maximum(r, later)
    lower = jnp.full(b, jnp.inf, dtype)
    if refine:

        def ramp_at(k, x_k):  # interval k's force ramp from its start state
            if stepped:  # as flown: the controller's memory is not recomputed
                return jax.tree.map(lambda a: a[k], ramps)
            pol_in = jax.tree.map(lambda a: a[k], policy.node_inputs())
            eta = tuple(x_k[i] - ref.x_nom[k, i] for i in range(6))
            us, ue, _ = _ramp(plant, policy, pol_in, ref.u_nom[k], ref.u_nom[k + 1], eta)
            return us, ue

        node_clear = jnp.min(jnp.stack(sphere_gaps(node_d2, ref.radii, jnp)), axis=0)
        path_clear, lower = exact_clearance.refine_flight(
            plant,
            ref,
            ramp_at,
            wind,
            nodes,
            x,
            node_clear_sampled,
            tuple(d0),
            carry["path_d2"],
            carry["accel_max"],
        )
    elif J or C:
        cylinder_node = node_gap if C else []
        cylinder_path = list(carry["path_gap"]) if C else []
        node_clear = jnp.min(
            jnp.stack(sphere_gaps(node_d2, ref.radii, jnp) + cylinder_node),
            axis=0,
        )
        path_d2 = carry["path_d2"]
        path_clear = jnp.min(
            jnp.stack(sphere_gaps(path_d2, ref.radii, jnp) + cylinder_path),
            axis=0,
        )
        path_clear = jnp.minimum(path_clear, node_clear)
    else:
        node_clear = path_clear = jnp.full(b, jnp.inf, dtype)
    if bounded and J:
        lower = exact_clearance.sampled_bound(
            plant,
            ref,
            carry["path_d2"],
            carry["max_thrust"],
            carry["path_speed"],
            carry.get("wind_max", zero),
        )
    if bounded and C:  # sd is 1-Lipschitz: between sub-step ends it dips at most speed * h / 2
        dip = carry["path_speed"] * (plant.dt / plant.n_substeps / 2.0)
        lower = jnp.minimum(lower, functools.reduce(jnp.minimum, carry["path_gap"]) - dip)
    metrics = SampleMetrics(
        fuel=carry["fuel"],
        fuel_integral=carry["fuel_integral"],
        node_violation=node_violation,
        min_clearance_node=node_clear,
        min_clearance_path=path_clear,
        collided=path_clear < 0,
        terminal_error=jnp.sqrt(sum((x[i] - ref.x_final[i]) ** 2 for i in range(6))),
        max_thrust=carry["max_thrust"],
        saturated=carry["saturated"],
        ratio_max=ratio_max,
        ratio_peak_node=peak,
        ratio_max_after_start=later,
    )
    if mode != "sampled":
        return metrics, lower
    if not record:
        return metrics
    states, us, ue = ys
    return metrics, dict(states=states, u_start=us, u_end=ue)


def _accel_norm(plant: Plant, u: Scalars) -> jax.Array:
    """|u / m + g| (m/s^2) for a force u (N): the plant's velocity map per unit force and time."""
    inv_mass = (plant.vm + plant.vp) / plant.pv
    return jnp.sqrt(sum((inv_mass * u[i] + plant.zv[i] / plant.pv) ** 2 for i in range(3)))


@functools.cache
def _compiler_options() -> dict[str, str]:
    """XLA:CPU hands single reductions to the YNNPACK library, which runs the per-node path
    reduction several times slower than XLA's own fused loop; keep them in XLA where the
    option exists."""
    options = {"xla_cpu_experimental_ynn_fusion_type": ""}
    try:
        jax.jit(lambda x: x, compiler_options=options).lower(0.0).compile()
    except Exception:  # an XLA without this option
        return {}
    return options


def _fly_vmapped(plant, ref, policy, wind, eta0, with_ratio, record, mode="sampled"):
    return jax.vmap(_flight, in_axes=(None, None, None, 0, 0, None, None, None))(
        plant, ref, policy, wind, eta0, with_ratio, record, mode
    )


@functools.cache
def _fly_batch_jit() -> Callable:
    options = _compiler_options()
    return jax.jit(_fly_vmapped, static_argnums=(5, 6, 7), compiler_options=options)


def _fly_padded(plant, ref, policy, wind, eta0, with_ratio, record, mode):
    """The vmapped flight of a batch, a small one padded to one of few sizes
    (`jaxscp.batching`: few programs, and each sample's bits those of a large batch)."""

    def fly(wind, eta0):
        return _fly_batch_jit()(plant, ref, policy, wind, eta0, with_ratio, record, mode)

    return batching.padded(fly, wind, eta0)


def fly_batch(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
    record: bool = False,
) -> SampleMetrics | tuple[SampleMetrics, dict[str, jax.Array]]:
    """`fly` vmapped over samples: wind (n, N, P, 3), eta0 (n, 6); jitted once per shape."""
    return _fly_padded(plant, ref, policy, wind, eta0, with_ratio, record, "sampled")


def fly_batch_bounded(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
) -> tuple[SampleMetrics, jax.Array]:
    """`fly_bounded` vmapped over samples; jitted once per shape."""
    return _fly_padded(plant, ref, policy, wind, eta0, with_ratio, False, "bounded")


def fly_batch_exact(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: jax.Array,
    eta0: jax.Array,
    with_ratio: bool = False,
) -> tuple[SampleMetrics, jax.Array]:
    """`fly_exact` vmapped over samples: metrics and certified lower bounds of the path
    clearance (n,); jitted once per shape."""
    return _fly_padded(plant, ref, policy, wind, eta0, with_ratio, False, "exact")


def reference(
    scenario: Scenario,
    x_nom: Any,
    u_nom: Any,
    dtype: Any = jnp.float64,
    funnel: Funnel | None = None,
) -> Reference:
    """A Reference about the nominal (x_nom, u_nom), with the funnel's ellipsoids if given."""
    K = np.shape(x_nom)[0]
    if funnel is None:
        q_inv, c = np.zeros((K, 6, 6)), np.zeros(K)
    else:
        q_inv, c = np.linalg.inv(funnel.Q), funnel.c
    a = partial(jnp.asarray, dtype=dtype)
    centers, radii = sphere_arrays(scenario)
    return Reference(
        x_nom=a(x_nom),
        u_nom=a(u_nom),
        x_final=a(scenario.x_final),
        q_inv=a(q_inv),
        c=a(c),
        centers=tuple(tuple(float(v) for v in row) for row in centers),
        radii=tuple(float(r) for r in radii),
        cylinders=scenario.cylinders,
    )


# ----------------------------------------------------------------------------- funnels


@dataclasses.dataclass(frozen=True, kw_only=True)
class Funnel:
    """A funnel certificate in the `funnel.npz` format: E_k = {eta : eta^T Q_k^-1 eta <= 1/c_k}."""

    x_nom: np.ndarray  # (K, 6)
    u_nom: np.ndarray  # (K, 3), N
    Q: np.ndarray  # (K, 6, 6)
    c: np.ndarray  # (K,)
    gains: np.ndarray  # (K - 1, 3, 6), u = u_nom + G_k (x - x_nom)
    F: np.ndarray  # (6, m), disturbance matrix
    dt: float  # s
    alpha: float
    lam: float
    w_max: float
    channel: str
    wind_class: str


FUNNEL_ARRAYS = ("x_nom", "u_nom", "Q", "c", "gains", "F")
FUNNEL_SCALARS = ("dt", "alpha", "lam", "w_max")
FUNNEL_STRINGS = ("channel", "wind_class")


def funnel_to_npz(funnel: Funnel, path: Path) -> None:
    """Write a funnel in the `funnel.npz` format."""
    np.savez(
        path, **{f.name: np.asarray(getattr(funnel, f.name)) for f in dataclasses.fields(funnel)}
    )


def load_funnel(path: Path, scenario: Scenario, field: str = "funnel_file") -> Funnel:
    """Read and check a `funnel.npz` against the scenario; ConfigError naming `field`."""
    try:
        with np.load(path, allow_pickle=False) as data:
            raw = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise ConfigError(f"{field}: cannot read funnel {path} ({err})") from None
    missing = [k for k in (*FUNNEL_ARRAYS, *FUNNEL_SCALARS, *FUNNEL_STRINGS) if k not in raw]
    if missing:
        raise ConfigError(f"{field}: {path} lacks {', '.join(missing)}")
    K = scenario.n_intervals + 1
    shapes = dict(x_nom=(K, 6), u_nom=(K, 3), Q=(K, 6, 6), c=(K,), gains=(K - 1, 3, 6))
    for name, shape in shapes.items():
        if raw[name].shape != shape:
            raise ConfigError(
                f"{field}: {name} has shape {raw[name].shape}, the scenario needs {shape}"
            )
    if raw["F"].ndim != 2 or raw["F"].shape[0] != 6:
        raise ConfigError(f"{field}: F has shape {raw['F'].shape}, expected (6, m)")
    f = Funnel(
        **{k: np.asarray(raw[k], dtype=float) for k in FUNNEL_ARRAYS},
        **{k: float(raw[k]) for k in FUNNEL_SCALARS},
        **{k: str(raw[k]) for k in FUNNEL_STRINGS},
    )
    if not math.isclose(f.dt, scenario.dt, rel_tol=1e-12):
        raise ConfigError(
            f"{field}: funnel dt {f.dt} s differs from the scenario's {scenario.dt} s"
        )
    if f.channel != scenario.wind_channel:
        raise ConfigError(
            f"{field}: funnel channel {f.channel!r} differs from the scenario's "
            f"{scenario.wind_channel!r}"
        )
    if not np.allclose(f.x_nom[0], scenario.x_init, atol=1e-6):
        raise ConfigError(f"{field}: funnel nominal does not start at the scenario's x_init")
    if not (np.all(np.isfinite(f.Q)) and np.all(f.c > 0) and np.all(np.isfinite(f.gains))):
        raise ConfigError(f"{field}: Q, c and gains must be finite with c > 0")
    if np.any(np.linalg.eigvalsh(0.5 * (f.Q + np.swapaxes(f.Q, 1, 2))) <= 0):
        raise ConfigError(f"{field}: every Q_k must be positive definite")
    return f


# ----------------------------------------------------------------------------- policies


@dataclasses.dataclass(frozen=True, kw_only=True)
class PolicySource:
    """What policy builders may use."""

    scenario: Scenario
    lqr_gains: np.ndarray  # (N, 3, 6), u = u_nom - K (x - x_nom)
    funnel: Funnel | None = None


def _open_loop(src: PolicySource, dtype: Any) -> LinearFeedback:
    return LinearFeedback(gains=jnp.zeros((src.scenario.n_intervals, 3, 6), dtype))


def _lqr(src: PolicySource, dtype: Any) -> LinearFeedback:
    return LinearFeedback(gains=-jnp.asarray(src.lqr_gains, dtype))


def _funnel(src: PolicySource, dtype: Any) -> LinearFeedback:
    if src.funnel is None:
        raise ConfigError("strategies: 'funnel' needs a funnel (funnel_file or a [funnel] table)")
    return LinearFeedback(gains=jnp.asarray(src.funnel.gains, dtype))


# The builders of the registry's vmapped strategies (`jaxscp.registry`, montecarlo "policy"):
# name -> builder(source, dtype) -> Policy.
POLICIES: dict[str, Callable[[PolicySource, Any], Policy]] = {
    "open_loop": _open_loop,
    "lqr": _lqr,
    "funnel": _funnel,
}


# ----------------------------------------------------------------------------- chunked runs


def chunks(n: int, chunk_size: int, multiple: int = 1) -> Iterator[np.ndarray]:
    """Sample indices in ceil(n / chunk_size) equal chunks of a size divisible by `multiple`
    (the last one padded past n, so one batch shape is compiled)."""
    count = -(-n // chunk_size)
    size = -(-n // (count * multiple)) * multiple
    for start in range(0, n, size):
        yield np.arange(start, start + size)


EXACTNESS = ("verdicts", "all", "sampled")
_COMPILED: set[Any] = set()  # kernels this process has run: their first chunk compiles no more


def exact_path_clearance(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    wind: Any,
    eta0: Any,
    with_ratio: bool = False,
) -> np.ndarray:
    """The exact minimum path clearance (n,) of flights (winds (n, N, P, 3), initial deviations
    (n, 6)): `fly_batch_exact` (the batch padded to one of few sizes, so few shapes compile),
    and the flights it does not certify re-examined on the host (`exact.reexamine`)."""
    wind, eta0 = np.asarray(wind), np.asarray(eta0)
    n = len(wind)
    if n == 0:
        return np.zeros(0)
    if ref.cylinders or plant.vv != 1.0:  # no in-kernel refinement (cylinders, drag): every
        # flight minimised on the host

        def recorded(w, e):
            return fly_batch(plant, ref, policy, w, e, with_ratio, record=True)

        return exact_clearance.reexamine(plant, ref, wind, eta0, recorded)
    pad = exact_clearance.padding(n)
    w, e = jnp.asarray(wind[pad]), jnp.asarray(eta0[pad])
    metrics, lower = fly_batch_exact(plant, ref, policy, w, e, with_ratio)
    clear = np.array(metrics.min_clearance_path, dtype=float)[:n]
    lower = np.asarray(lower, dtype=float)[:n]
    uncertified = np.nonzero(clear - lower > exact_clearance.exact_tol(wind.dtype))[0]
    if len(uncertified):

        def recorded(w, e):
            return fly_batch(plant, ref, policy, w, e, with_ratio, record=True)

        exact = exact_clearance.reexamine(
            plant, ref, wind[uncertified], eta0[uncertified], recorded
        )
        clear[uncertified] = np.minimum(clear[uncertified], exact)
    return clear


@jax.jit
def _take_jit(wind: jax.Array, eta0: jax.Array, rows: jax.Array) -> tuple[jax.Array, jax.Array]:
    return wind[rows], eta0[rows]


def _take(wind: jax.Array, eta0: jax.Array, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a chunk's winds and initial deviations. On the host's CPU the arrays are read in
    place (no copy, and no computation queued behind the next chunk's kernels); on another
    device they are taken there (the row count padded to few sizes) and only the rows copied."""
    if all(d.platform == "cpu" for d in wind.devices()):
        return np.asarray(wind)[rows], np.asarray(eta0)[rows]
    taken = _take_jit(wind, eta0, jnp.asarray(rows[exact_clearance.padding(len(rows))]))
    return tuple(np.asarray(a)[: len(rows)] for a in taken)


def _kernel_key(plant, flights, wind, eta0, exactness) -> tuple:
    """What the compiled kernels of a chunk depend on (static data, shapes, dtypes)."""
    shapes = tuple((a.shape, str(a.dtype)) for a in (wind, eta0))
    statics = tuple(
        (ref.centers, ref.radii, ref.cylinders, jax.tree.structure(policy), with_ratio)
        for ref, policy, with_ratio in flights.values()
    )
    return plant, shapes, statics, exactness


def evaluate(
    plant: Plant,
    flights: Mapping[str, tuple[Reference, Policy, bool]],
    batch: Callable[[np.ndarray], tuple[jax.Array, jax.Array]],
    n: int,
    chunk_size: int,
    progress: bool = False,
    label: str = "",
    exactness: str = "verdicts",
    report: dict[str, int] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Fly every strategy (name -> (reference, policy, with_ratio)) through the same n samples,
    chunk by chunk (`chunk_size` samples per device). `batch(indices)` gives
    (wind (c, N, P, 3), eta0 (c, 6)); returns per strategy the per-sample metrics (n,).

    `exactness` of the path clearance (`jaxscp.montecarlo.exact`):
    "verdicts" (default): `collided` is exact for every flight, and so is min_clearance_path
        for every flight whose sampled minimum lies within its certified dip bound of 0 or of
        the smallest sampled minimum of the n flights (so the strategy's minimum over the
        flights is exact too); the others keep the sampled minimum, an upper bound at most
        their dip bound (a few mm) above the continuous one;
    "all": min_clearance_path exact for every flight (a slower kernel; under drag every
        flight re-examined on the host);
    "sampled": clearance at the sub-step ends only (`fly`).
    `report`, when given, receives per strategy the number of flights re-examined exactly.
    The same as `fly_samples` over consecutive pieces of range(n) (anywhere), then `refine`."""
    from tqdm import tqdm

    with tqdm(total=n, disable=not progress, desc=label, unit="sample", leave=False) as bar:
        flown = fly_samples(plant, flights, batch, 0, n, chunk_size, exactness, bar, label)
        if exactness != "sampled":
            bar.set_description_str(f"{label} (exact clearance)".strip())
        return refine(plant, flights, [flown], exactness, label, report)


@dataclasses.dataclass(frozen=True)
class Flown:
    """`fly_samples`' result for the samples start..stop - 1: per strategy the per-sample
    metrics, and the flights flagged for an exact look (sample numbers, winds, initial
    deviations, certified lower bounds, sampled minima)."""

    metrics: dict[str, dict[str, np.ndarray]]
    pending: dict[str, list[tuple]]


def fly_samples(
    plant: Plant,
    flights: Mapping[str, tuple[Reference, Policy, bool]],
    batch: Callable[[np.ndarray], tuple[jax.Array, jax.Array]],
    start: int,
    stop: int,
    chunk_size: int,
    exactness: str = "verdicts",
    bar: Any = None,
    label: str = "",
    pad_to: int | None = None,
) -> Flown:
    """The first phase of `evaluate` for samples start..stop - 1, in chunks of `chunk_size`
    per device (the last padded, so one shape compiles), or as one chunk padded to `pad_to`
    samples; `bar`, a tqdm bar to advance."""
    if exactness not in EXACTNESS:
        raise ValueError(f"exactness must be one of {EXACTNESS}, got {exactness!r}")
    if exactness == "all" and any(ref.cylinders for ref, _, _ in flights.values()):
        raise ConfigError(no_exact_cylinders(exactness))
    n = stop - start
    parts: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in flights}
    pending: dict[str, list[tuple]] = {name: [] for name in flights}  # flagged flights
    running_min = {name: np.inf for name in flights}
    devices = jax.devices()
    sharding = None
    if len(devices) > 1:  # shard the sample axis across the visible devices
        mesh = jax.sharding.Mesh(np.array(devices), ("samples",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("samples"))

    def describe(text: str) -> None:
        if bar is not None:
            bar.set_description_str(text.strip())

    def dispatched() -> Iterator[tuple]:
        """Each chunk with its kernels dispatched (they run while the host reads the last)."""
        if pad_to is None:
            pieces: Any = chunks(n, chunk_size * len(devices), len(devices))
        else:
            pieces = [np.arange(pad_to)]
        for idx in pieces:
            wind, eta0 = batch(start + idx)
            drawn = (wind, eta0)  # the flagged rows are read from these, not the shards
            key = _kernel_key(plant, flights, wind, eta0, exactness)
            if key not in _COMPILED:  # XLA compiles the kernels on the first chunk
                describe(f"{label} (compiling)")
            if sharding is not None:
                wind, eta0 = jax.device_put((wind, eta0), sharding)
            if exactness == "sampled":
                fly_chunk = fly_batch
            else:
                in_kernel = exactness == "all" and plant.vv == 1.0  # drag: on the host
                fly_chunk = fly_batch_exact if in_kernel else fly_batch_bounded
            out = {
                name: fly_chunk(plant, ref, policy, wind, eta0, with_ratio)
                for name, (ref, policy, with_ratio) in flights.items()
            }
            yield idx, key, drawn, out

    stream = dispatched()
    item = next(stream, None)
    while item is not None:
        idx, key, drawn, out = item
        item = next(stream, None)  # the next chunk's kernels run meanwhile
        valid = np.asarray(idx) < n
        for name, flown in out.items():
            if exactness == "sampled":
                parts[name].append(flown.to_numpy())
                continue
            metrics, lower = flown
            m, lower = metrics.to_numpy(), np.asarray(lower)
            clear = m["min_clearance_path"]
            if exactness == "all":  # those the kernel does not certify
                flagged = valid & (clear - lower > exact_clearance.exact_tol(clear.dtype))
            else:  # a verdict that may change, or a candidate for the smallest minimum
                running_min[name] = min(running_min[name], float(np.min(clear[valid])))
                flagged = valid & (((lower < 0) & (clear >= 0)) | (lower < running_min[name]))
            rows = np.nonzero(flagged)[0]
            if len(rows):
                w, e = _take(*drawn, rows)
                pending[name].append(
                    (start + np.asarray(idx)[rows], w, e, lower[rows], clear[rows])
                )
            parts[name].append(m)
        if key not in _COMPILED:
            _COMPILED.add(key)
            describe(label)
        if bar is not None:
            bar.update(min(len(idx), n - int(idx[0])))
    metrics = {
        name: {k: np.concatenate([p[k] for p in ps])[:n] for k in ps[0]}
        for name, ps in parts.items()
    }
    return Flown(metrics=metrics, pending=pending)


def refine(
    plant: Plant,
    flights: Mapping[str, tuple[Reference, Policy, bool]],
    pieces: list[Flown],
    exactness: str = "verdicts",
    label: str = "",
    report: dict[str, int] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """The second phase of `evaluate`: `fly_samples`' pieces, which cover range(n) in order,
    joined, and the flagged flights' path clearance and verdicts made exact."""
    results = {
        name: {
            k: np.concatenate([p.metrics[name][k] for p in pieces]) for k in pieces[0].metrics[name]
        }
        for name in flights
    }
    for name, m in results.items():
        broken = ~np.isfinite(m["fuel"]) | ~np.isfinite(m["terminal_error"])
        broken |= np.isnan(m["min_clearance_path"])
        if broken.any():
            raise ConfigError(
                f"{name}: {int(broken.sum())} of {len(broken)} flights have non-finite states "
                f"or forces (first: sample {int(np.argmax(broken))}); no statistic is computed"
            )
    if exactness == "sampled":
        return results
    counts = {
        name: _refine(
            results[name], [t for p in pieces for t in p.pending[name]], exactness, plant, *flight
        )
        for name, flight in flights.items()
    }
    if report is not None:
        report.update(counts)
    n = len(next(iter(results.values()))["fuel"])
    log.info(
        "rollout %s: exact path clearance (%s): flights re-examined %s, of %d",
        label,
        exactness,
        ", ".join(f"{name} {count}" for name, count in counts.items()),
        n,
    )
    return results


def _refine(m, pending, exactness, plant, ref, policy, with_ratio) -> int:
    """Replace the flagged flights' path clearance and collision verdict by the exact ones,
    each distinct flight (wind and initial deviation) flown once; returns how many distinct
    flights were re-examined."""
    if not pending:
        return 0
    index, wind, eta0, lower, sampled = (np.concatenate(a) for a in zip(*pending))
    if exactness == "verdicts":  # drop candidates above the final smallest minimum
        keep = ((lower < 0) & (sampled >= 0)) | (lower < np.min(m["min_clearance_path"]))
        index, wind, eta0 = index[keep], wind[keep], eta0[keep]
    if not len(index):
        return 0
    flights = np.concatenate([wind.reshape(len(wind), -1), eta0], axis=1)
    _, first, same = np.unique(flights, axis=0, return_index=True, return_inverse=True)
    wind, eta0 = wind[first], eta0[first]
    if exactness == "all":

        def recorded(w, e):
            return fly_batch(plant, ref, policy, w, e, with_ratio, record=True)

        exact = exact_clearance.reexamine(plant, ref, wind, eta0, recorded)
    else:
        exact = exact_path_clearance(plant, ref, policy, wind, eta0, with_ratio)
    clear = m["min_clearance_path"]
    clear[index] = np.minimum(clear[index], exact[same.reshape(-1)].astype(clear.dtype))
    m["collided"][index] = clear[index] < 0
    return len(first)


def boundary_deviations(
    key: jax.Array,
    indices: jax.Array,
    Q0: jax.Array,
    c0: float,
    boundary_fraction: float,
) -> jax.Array:
    """Initial deviations (n, 6) in E_0 = {eta^T Q0^-1 eta <= 1/c0}: on its boundary for a
    fraction `boundary_fraction`, uniform inside otherwise; sample i from fold_in(key, i), a
    small batch padded (`jaxscp.batching`) so that its samples have their large-batch bits."""

    def draw(indices):
        return _boundary_deviations(key, indices, Q0, c0, boundary_fraction)

    return batching.padded(draw, jnp.asarray(indices))


@jax.jit
def _boundary_deviations(key, indices, Q0, c0, boundary_fraction):
    L = jnp.linalg.cholesky(Q0) / jnp.sqrt(c0)

    def one(i):
        kd, kr, kb = jax.random.split(jax.random.fold_in(key, i), 3)
        z = jax.random.normal(kd, (6,), Q0.dtype)
        z = z / jnp.linalg.norm(z)
        r = jax.random.uniform(kr, (), Q0.dtype) ** (1.0 / 6.0)
        r = jnp.where(jax.random.uniform(kb) < boundary_fraction, 1.0, r)
        return L @ (r * z)

    return jax.vmap(one)(indices)
