"""`tracking_scp` / `tracking_scp_margin` flown in closed loop over a batch of winds, in JAX.

At node k each sample solves the subproblem of `jaxscp.strategies.replanning.TrackingScp`
(from its observed state towards the nominal node k + H, H = min(horizon, N - k), linearised
about the nominal, radii inflated by `margin`, the first force fixed to the one the previous
ramp ended on) with the batched solver of `jaxscp.batched.qp`, applies the ramp u_prev -> U_1
(saturated) and is propagated by the one simulator. The shrinking horizon near the end is
handled by padding every node to `horizon` stages, so one `lax.scan` runs over all nodes,
vmapped over samples. Each node's matrices are shared by all samples; every solve is
warm-started from the previous node's polished solution and duals.

A solve that is infeasible (the observed state or the held force outside its box) or does not
reach tolerance is never applied: as `TrackingScp` does on a solver failure, the sample flies
u_prev -> nominal u_{k+1} for that interval (the next node holds that force), the node's flags
record it and `failed_node` names the first such node.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.batched.qp import (
    AdmmSettings,
    AdmmState,
    QpData,
    QpSolution,
    cold_state,
    node_layout,
    shifted_state,
    solve,
    stack_layouts,
    unpack,
)
from jaxscp.config import Scenario, ScpConfig
from jaxscp.scp import Segment
from jaxscp.simulate import SubstepMaps, propagate_interval, saturate
from jaxscp.subproblem import form, lower
from jaxscp.trajectory import Trajectory


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrackingFlights:
    """Closed-loop flights of a batch of n samples over N intervals with S sub-steps."""

    x: jax.Array  # (n, N + 1, 6), node states
    u_start: jax.Array  # (n, N, 3), N, applied (saturated) ramp start
    u_end: jax.Array  # (n, N, 3), N, applied ramp end
    path: jax.Array  # (n, N * S + 1, 6), states at every sub-step boundary, the start included
    saturated: jax.Array  # (n,), bool: some applied force was clipped
    prim_res: jax.Array  # (n, N), primal optimality residual of each node's polished solve
    dual_res: jax.Array  # (n, N)
    converged: jax.Array  # (n, N), bool: the solve reached tolerance
    feasible: jax.Array  # (n, N), bool: the subproblem was feasible
    failed_node: jax.Array  # (n,), first node whose solve was not applied; -1 if none

    @property
    def ok(self) -> jax.Array:
        """(n,) bool: every node's solve was feasible, converged and applied."""
        return self.failed_node < 0


def tracking_problems(
    scenario: Scenario,
    config: ScpConfig,
    nominal: Trajectory,
    horizon: int,
    margin: float,
    settings: AdmmSettings,
) -> QpData:
    """The subproblem of every node k = 0..N-1, stacked along a leading node axis."""
    N = scenario.n_intervals
    if not 1 <= horizon <= N:
        raise ValueError(f"horizon: must lie in [1, {N}], got {horizon}")
    if not margin >= 0:
        raise ValueError(f"margin: must be >= 0, got {margin}")
    x, u = np.asarray(nominal.x, dtype=float), np.asarray(nominal.u, dtype=float)
    t = np.asarray(nominal.t, dtype=float)
    forms = {H: form(scenario, config, H) for H in sorted({min(horizon, N - k) for k in range(N)})}
    layouts = []
    for k in range(N):
        H = min(horizon, N - k)
        ref = Trajectory(x=x[k : k + H + 1], u=u[k : k + H + 1], t=t[k : k + H + 1])
        data = lower(forms[H], scenario, config, tracking_segment(ref, margin), ref)
        layouts.append(node_layout(data, horizon, settings))
    return stack_layouts(layouts, settings)


def tracking_segment(reference: Trajectory, margin: float) -> Segment:
    """The segment of `TrackingScp`'s subproblem about `reference`: towards its last state
    (soft terminal), the first force fixed, radii grown by `margin`. Its x_init and u_init
    are the reference's; the batched solver takes the sample's from theta."""
    x, u = np.asarray(reference.x), np.asarray(reference.u)
    return Segment(
        x_init=x[0],
        x_final=x[-1],
        n_intervals=len(x) - 1,
        t0=float(reference.t[0]),
        radius_margin=margin,
        terminal="soft",
        u_init=u[0],
    )


def _node(
    data: QpData,
    x_obs: jax.Array,
    u_prev: jax.Array,
    previous: QpSolution,
    warm: jax.Array,
    wind: jax.Array,
    u_next: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
):
    """One sample at one node: solve, apply u_prev -> U_1 (or -> the nominal's), propagate."""
    theta = jnp.concatenate([x_obs, u_prev])
    cold, shifted = cold_state(data, theta), shifted_state(data, theta, previous)
    start = jax.tree_util.tree_map(lambda a, b: jnp.where(warm, a, b), shifted, cold)
    sol = solve(data, theta, start, settings)
    _, U = unpack(data, sol.x, theta)
    ok = sol.feasible & sol.converged
    u_end = jnp.where(ok, U[1], u_next)
    (u_a, sat_a), (u_b, sat_b) = saturate(u_prev, maps), saturate(u_end, maps)
    states = propagate_interval(x_obs, u_a, u_b, wind, maps)
    return sol, ok, u_end, u_a, u_b, sat_a | sat_b, states


def fly_tracking(
    problems: QpData,
    nominal_u: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
) -> TrackingFlights:
    """Fly every sample from x0 ((6,) or (n, 6)) through its wind (n, N, S, 3); `problems` from
    `tracking_problems`, `nominal_u` (N + 1, 3) the nominal's controls (the first held force
    and the fallback ramp ends)."""
    n, N = wind.shape[0], wind.shape[1]
    node = jax.vmap(_node, in_axes=(None, 0, 0, 0, 0, 0, None, None, None))
    x_start = jnp.broadcast_to(jnp.asarray(x0, dtype=float), (n, 6))
    n_x, m = problems.P.shape[-1], problems.A.shape[-2]
    blank = QpSolution(
        x=jnp.zeros((n, n_x)),
        state=AdmmState(z=jnp.zeros((n, m)), y=jnp.zeros((n, m))),
        prim_res=jnp.zeros(n),
        dual_res=jnp.zeros(n),
        converged=jnp.zeros(n, bool),
        feasible=jnp.zeros(n, bool),
    )

    def body(carry, xs):
        x_obs, u_prev, previous, warm = carry
        data, w, u_next = xs
        sol, ok, u_end, u_a, u_b, sat, states = node(
            data, x_obs, u_prev, previous, warm, w, u_next, maps, settings
        )
        flags = (sol.prim_res, sol.dual_res, sol.converged, sol.feasible)
        return (states[:, -1], u_end, sol, ok), (u_a, u_b, sat, states, *flags)

    u_first = jnp.broadcast_to(nominal_u[0], (n, 3))
    xs = (problems, jnp.swapaxes(wind, 0, 1), nominal_u[1:])
    _, (u_a, u_b, sat, states, prim, dual, conv, feas) = jax.lax.scan(
        body, (x_start, u_first, blank, jnp.zeros(n, bool)), xs
    )
    states = jnp.swapaxes(states, 0, 1)  # (n, N, S, 6)
    ok = feas & conv  # (N, n)
    failed = jnp.where(jnp.all(ok, axis=0), -1, jnp.argmin(ok, axis=0))
    S = states.shape[2]
    return TrackingFlights(
        x=jnp.concatenate([x_start[:, None], states[:, :, -1]], axis=1),
        u_start=jnp.swapaxes(u_a, 0, 1),
        u_end=jnp.swapaxes(u_b, 0, 1),
        path=jnp.concatenate([x_start[:, None], states.reshape(n, N * S, -1)], axis=1),
        saturated=jnp.any(sat, axis=0),
        prim_res=prim.T,
        dual_res=dual.T,
        converged=conv.T,
        feasible=feas.T,
        failed_node=failed,
    )


def _padded(x0: jax.Array, wind: jax.Array, multiple: int) -> tuple[jax.Array, jax.Array]:
    """Initial states (n', 6) and winds (n', ...) padded by repeating the last sample to n', the
    next multiple of `multiple`."""
    n = wind.shape[0]
    pad = -n % multiple
    x_all = jnp.broadcast_to(jnp.asarray(x0, dtype=float), (n, 6))
    x_all = jnp.concatenate([x_all, jnp.broadcast_to(x_all[-1:], (pad, 6))])
    w_all = jnp.concatenate([wind, jnp.broadcast_to(wind[-1:], (pad, *wind.shape[1:]))])
    return x_all, w_all


def fly_chunked(
    problems: QpData,
    nominal_u: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
) -> TrackingFlights:
    """`fly_tracking` over chunks of `settings.chunk` samples in turn (each chunk's iterates
    stay in cache); the batch is padded to whole chunks and cut back."""
    n = wind.shape[0]
    size = min(settings.chunk, n)
    x_all, w_all = _padded(x0, wind, size)
    n_chunks = w_all.shape[0] // size

    def one(chunk):
        x_c, w_c = chunk
        return fly_tracking(problems, nominal_u, x_c, w_c, maps, settings)

    chunks = (
        x_all.reshape(n_chunks, size, 6),
        w_all.reshape(n_chunks, size, *wind.shape[1:]),
    )
    out = jax.lax.map(one, chunks)
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:])[:n], out)


@partial(jax.jit, static_argnames=("settings",))
def fly_sharded(
    problems: QpData,
    nominal_u: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
) -> TrackingFlights:
    """`fly_chunked` with the sample axis split evenly across the visible devices (one XLA
    host device per core on CPU: see the CLI), every device flying its share in chunks; the
    batch is padded to a multiple of the device count and cut back."""
    devices = jax.devices()
    if len(devices) == 1:
        return fly_chunked(problems, nominal_u, x0, wind, maps, settings)
    n = wind.shape[0]
    x_all, w_all = _padded(x0, wind, len(devices))
    mesh = jax.sharding.Mesh(np.array(devices), ("samples",))
    spec, shared = jax.sharding.PartitionSpec("samples"), jax.sharding.PartitionSpec()

    def local(problems, nominal_u, x, w, maps):
        return fly_chunked(problems, nominal_u, x, w, maps, settings)

    out = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(shared, shared, spec, spec, shared),
        out_specs=spec,
        check_vma=False,
    )(problems, nominal_u, x_all, w_all, maps)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


def batched_tracking_flights(
    scenario: Scenario,
    scp_config: ScpConfig,
    nominal: Trajectory,
    horizon: int,
    margin: float,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
) -> TrackingFlights:
    """Closed-loop `tracking_scp` (margin 0) / `tracking_scp_margin` flights of n samples
    through their winds (n, N, S, 3) from the scenario's initial state, as
    `jaxscp.closed_loop.fly(TrackingScp(...))` flies one. Builds the node problems (numpy,
    once per call) and runs the jitted, chunked closed loop."""
    N, S = scenario.n_intervals, maps.n_substeps
    wind = jnp.asarray(wind, dtype=float)
    if wind.ndim != 4 or wind.shape[1:] != (N, S, 3):
        raise ValueError(f"wind: expected shape (n, {N}, {S}, 3), got {wind.shape}")
    problems = tracking_problems(scenario, scp_config, nominal, horizon, margin, settings)
    x0 = jnp.asarray(scenario.x_init, dtype=float)
    return fly_sharded(problems, jnp.asarray(nominal.u, dtype=float), x0, wind, maps, settings)
