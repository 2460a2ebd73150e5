"""The one simulator: exact propagation of the point mass with sub-steps and wind.

Physics shared by every flight (closed-loop strategies and the vmapped evaluator): in interval
k the force ramps linearly from u_start_k to u_end_k (both clipped to the actuator limits);
the interval is split into S sub-steps of h = dt / S; the wind w_{k,j} is held over sub-step j;
each sub-step is propagated with the exact FOH map of length h.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.config import Scenario
from jaxscp.dynamics import foh_map


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SubstepMaps:
    """Exact FOH map of one sub-step, and the actuator limits."""

    A: jax.Array  # (6, 6)
    B_minus: jax.Array  # (6, 3)
    B_plus: jax.Array  # (6, 3)
    z: jax.Array  # (6,)
    E: jax.Array  # (6, 3)
    u_min: jax.Array  # (3,), N
    u_max: jax.Array  # (3,), N
    thrust_max: jax.Array  # (), N; inf when the scenario has no norm bound
    n_substeps: int = dataclasses.field(metadata=dict(static=True))


def substep_maps(scenario: Scenario, n_substeps: int) -> SubstepMaps:
    """Sub-step maps for `n_substeps` sub-steps per interval."""
    if n_substeps < 1:
        raise ValueError(f"n_substeps: must be >= 1, got {n_substeps}")
    m = foh_map(scenario, tau=scenario.dt / n_substeps)
    tmax = np.inf if scenario.thrust_max is None else scenario.thrust_max
    return SubstepMaps(
        A=jnp.asarray(m.A),
        B_minus=jnp.asarray(m.B_minus),
        B_plus=jnp.asarray(m.B_plus),
        z=jnp.asarray(m.z),
        E=jnp.asarray(m.E),
        u_min=jnp.asarray(scenario.u_min, dtype=float),
        u_max=jnp.asarray(scenario.u_max, dtype=float),
        thrust_max=jnp.asarray(tmax, dtype=float),
        n_substeps=n_substeps,
    )


def saturate(u: jax.Array, maps: SubstepMaps) -> tuple[jax.Array, jax.Array]:
    """Clip a force (..., 3) to the box and the norm bound; returns (u, saturated flag)."""
    clipped = jnp.clip(u, maps.u_min, maps.u_max)
    norm = jnp.linalg.norm(clipped, axis=-1, keepdims=True)
    scale = jnp.minimum(1.0, maps.thrust_max / jnp.maximum(norm, 1e-300))
    clipped = clipped * scale
    return clipped, jnp.any(jnp.abs(clipped - u) > 1e-12, axis=-1)


def propagate_interval(
    x: jax.Array, u_start: jax.Array, u_end: jax.Array, wind: jax.Array, maps: SubstepMaps
) -> jax.Array:
    """States at the end of each sub-step (S, 6) from x (6,), a force ramp u_start -> u_end
    (already saturated) and the wind per sub-step (S, 3)."""
    S = maps.n_substeps
    s = jnp.arange(S + 1) / S
    u_nodes = u_start[None, :] * (1 - s[:, None]) + u_end[None, :] * s[:, None]  # (S+1, 3)

    def step(state, inputs):
        ua, ub, w = inputs
        nxt = maps.A @ state + maps.B_minus @ ua + maps.B_plus @ ub + maps.z + maps.E @ w
        return nxt, nxt

    _, states = jax.lax.scan(step, x, (u_nodes[:-1], u_nodes[1:], wind))
    return states
