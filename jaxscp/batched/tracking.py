"""`tracking_scp` / `tracking_scp_margin` flown in closed loop over a batch of winds, in JAX.

At node k each sample solves the subproblem of `jaxscp.strategies.replanning.TrackingScp`
(from its observed state towards the nominal node k + H, H = min(horizon, N - k), linearised
about the nominal, radii inflated by `margin`) with the batched ADMM of `jaxscp.batched.qp`,
applies the solution's first ramp U_0 -> U_1 (saturated) and is propagated by the one simulator.
The shrinking horizon near the end is handled by padding every node to `horizon` stages with
inactive ones, so one `lax.scan` runs over all nodes, vmapped over samples. Each node's matrices
are shared by all samples; every solve is warm-started from the previous node's solution.

A solve that is infeasible (X_0's box or trust row violated) or does not reach tolerance is
never applied: the sample flies the nominal ramp for that interval (as `TrackingScp` does when
the solver fails), the node's flags record it and `failed_node` names the first such node.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.batched.qp import (
    AdmmSettings,
    AdmmState,
    QpData,
    QpSolution,
    cold_state,
    shifted_state,
    solve,
    tracking_qp,
    unpack,
)
from jaxscp.config import Scenario, ScpConfig
from jaxscp.simulate import SubstepMaps, propagate_interval, saturate
from jaxscp.trajectory import Trajectory


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrackingFlights:
    """Closed-loop flights of a batch of n samples over N intervals with S sub-steps."""

    x: jax.Array  # (n, N + 1, 6), node states
    u_start: jax.Array  # (n, N, 3), N, applied (saturated) ramp start
    u_end: jax.Array  # (n, N, 3), N, applied ramp end
    path: jax.Array  # (n, N * S + 1, 6), states at every sub-step boundary
    saturated: jax.Array  # (n, N), bool
    prim_res: jax.Array  # (n, N), ADMM primal residual of each node's solve
    dual_res: jax.Array  # (n, N)
    iterations: jax.Array  # (n, N)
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
    nodes = []
    for k in range(N):
        H = min(horizon, N - k)
        nodes.append(
            tracking_qp(
                scenario, config, x[k : k + H + 1], u[k : k + H + 1], horizon, margin, settings
            )
        )
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *nodes)


def _node(
    data: QpData,
    x_obs: jax.Array,
    previous: QpSolution,
    warm: jax.Array,
    wind: jax.Array,
    u_nominal: tuple[jax.Array, jax.Array],
    maps: SubstepMaps,
    settings: AdmmSettings,
):
    """One sample at one node: solve, apply the first ramp (or the nominal's), propagate."""
    cold, shifted = cold_state(data, x_obs), shifted_state(data, x_obs, previous)
    start = jax.tree_util.tree_map(lambda a, b: jnp.where(warm, a, b), shifted, cold)
    sol = solve(data, x_obs, start, settings)
    _, U = unpack(data, sol.x, x_obs)
    ok = sol.feasible & sol.converged
    u_a = jnp.where(ok, U[0], u_nominal[0])
    u_b = jnp.where(ok, U[1], u_nominal[1])
    (u_a, sat_a), (u_b, sat_b) = saturate(u_a, maps), saturate(u_b, maps)
    states = propagate_interval(x_obs, u_a, u_b, wind, maps)
    return sol, ok, u_a, u_b, sat_a | sat_b, states


def fly_tracking(
    problems: QpData,
    nominal_u: jax.Array,
    x0: jax.Array,
    wind: jax.Array,
    maps: SubstepMaps,
    settings: AdmmSettings,
) -> TrackingFlights:
    """Fly every sample from x0 (6,) through its wind (n, N, S, 3); `problems` from
    `tracking_problems`, `nominal_u` (N + 1, 3) the nominal's controls (the fallback ramp)."""
    n, N = wind.shape[0], wind.shape[1]
    node = jax.vmap(_node, in_axes=(None, 0, 0, 0, 0, None, None, None))
    x_start = jnp.broadcast_to(jnp.asarray(x0, dtype=float), (n, x0.shape[-1]))
    n_x, m = problems.P.shape[-1], problems.A.shape[-2]
    blank = QpSolution(
        x=jnp.zeros((n, n_x)),
        state=AdmmState(z=jnp.zeros((n, m)), y=jnp.zeros((n, m))),
        prim_res=jnp.zeros(n),
        dual_res=jnp.zeros(n),
        iterations=jnp.zeros(n, int),
        converged=jnp.zeros(n, bool),
        feasible=jnp.zeros(n, bool),
    )

    def body(carry, xs):
        x_obs, previous, warm = carry
        data, w, ua, ub = xs
        sol, ok, u_a, u_b, sat, states = node(
            data, x_obs, previous, warm, w, (ua, ub), maps, settings
        )
        flags = (sol.prim_res, sol.dual_res, sol.iterations, sol.converged, sol.feasible)
        return (states[:, -1], sol, ok), (u_a, u_b, sat, states, *flags)

    xs = (problems, jnp.swapaxes(wind, 0, 1), nominal_u[:-1], nominal_u[1:])
    _, (u_a, u_b, sat, states, prim, dual, iters, conv, feas) = jax.lax.scan(
        body, (x_start, blank, jnp.zeros(n, bool)), xs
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
        saturated=jnp.swapaxes(sat, 0, 1),
        prim_res=prim.T,
        dual_res=dual.T,
        iterations=iters.T,
        converged=conv.T,
        feasible=feas.T,
        failed_node=failed,
    )


fly_tracking_jit = jax.jit(fly_tracking, static_argnames=("settings",))
