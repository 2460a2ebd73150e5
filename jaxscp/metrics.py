"""Flight metrics, written with jax.numpy so they serve one flight and vmapped batches alike."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

# 8-point Gauss-Legendre nodes and weights on [0, 1]: exact for the linear ramps' smooth norms
# to ~1e-12 unless the force passes through zero.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
GL_NODES = (_GL_X + 1.0) / 2.0
GL_WEIGHTS = _GL_W / 2.0


def fuel(u_start: jax.Array) -> jax.Array:
    """The thesis's fuel sum_{k<N} ||u_k||_2 (N), u_start (N, 3)."""
    return jnp.sum(jnp.linalg.norm(u_start, axis=-1), axis=-1)


def fuel_integral(u_start: jax.Array, u_end: jax.Array, dt: float) -> jax.Array:
    """int_0^tf ||u(t)||_2 dt (N s) for controls ramping from u_start to u_end in each interval."""
    s = jnp.asarray(GL_NODES)[:, None, None]
    u = u_start[..., None, :, :] * (1 - s) + u_end[..., None, :, :] * s  # (..., 8, N, 3)
    norms = jnp.linalg.norm(u, axis=-1)
    return dt * jnp.sum(jnp.asarray(GL_WEIGHTS)[:, None] * norms, axis=(-2, -1))


def clearance(p: jax.Array, centers: jax.Array, radii: jax.Array) -> jax.Array:
    """Signed distance (m) to the nearest sphere surface, p (..., 3) -> (...)."""
    if centers.shape[0] == 0:
        return jnp.full(p.shape[:-1], jnp.inf)
    d = jnp.linalg.norm(p[..., None, :] - centers, axis=-1) - radii
    return jnp.min(d, axis=-1)


def node_violation(p: jax.Array, centers: jax.Array, radii: jax.Array) -> jax.Array:
    """The thesis's sum_k sum_j max(0, R_j - ||p_k - c_j||) (m), p (K, 3)."""
    if centers.shape[0] == 0:
        return jnp.zeros(p.shape[:-2])
    d = jnp.linalg.norm(p[..., None, :] - centers, axis=-1) - radii
    return jnp.sum(jnp.maximum(0.0, -d), axis=(-2, -1))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightMetrics:
    """Metrics of one flight (or a batch, with leading axes)."""

    fuel: jax.Array  # N, sum_{k<N} ||u_k||
    fuel_integral: jax.Array  # N s, int ||u(t)|| dt
    node_violation: jax.Array  # m
    min_clearance_node: jax.Array  # m
    min_clearance_path: jax.Array  # m
    collided: jax.Array  # bool, path clearance < 0
    terminal_error: jax.Array  # ||x_N - x_f||_2 (mixed m and m/s, as in the thesis)
    max_thrust: jax.Array  # N

    def to_dict(self) -> dict[str, float | bool]:
        out = {}
        for f in dataclasses.fields(self):
            v = np.asarray(getattr(self, f.name))
            out[f.name] = bool(v) if v.dtype == bool else float(v)
        return out

    def to_dataframe(self) -> pd.DataFrame:
        return pd.DataFrame(
            {f.name: np.ravel(np.asarray(getattr(self, f.name))) for f in dataclasses.fields(self)}
        )


@functools.partial(jax.jit, static_argnames=("dt",))
def flight_metrics(
    x: jax.Array,
    u_start: jax.Array,
    u_end: jax.Array,
    path: jax.Array,
    centers: jax.Array,
    radii: jax.Array,
    x_final: jax.Array,
    dt: float,
) -> FlightMetrics:
    """Metrics of a flight: nodes x (K, 6), controls per interval u_start/u_end (N, 3), and the
    positions along the continuous path (M, 3) including the nodes. One compiled program per
    shape (vmapped inside the batch evaluators)."""
    centers, radii = jnp.asarray(centers), jnp.asarray(radii)
    p = x[..., :3]
    node_clear = jnp.min(clearance(p, centers, radii), axis=-1)
    path_clear = jnp.minimum(jnp.min(clearance(path, centers, radii), axis=-1), node_clear)
    thrust = jnp.maximum(jnp.linalg.norm(u_start, axis=-1), jnp.linalg.norm(u_end, axis=-1))
    return FlightMetrics(
        fuel=fuel(u_start),
        fuel_integral=fuel_integral(u_start, u_end, dt),
        node_violation=node_violation(p, centers, radii),
        min_clearance_node=node_clear,
        min_clearance_path=path_clear,
        collided=path_clear < 0,
        terminal_error=jnp.linalg.norm(x[..., -1, :] - x_final, axis=-1),
        max_thrust=jnp.max(thrust, axis=-1),
    )


def plan_metrics(scenario, plan, points_per_interval: int = 20) -> FlightMetrics:
    """Metrics of a planned FOH trajectory flown without wind, path from the exact
    intra-interval states."""
    from jaxscp.dynamics import dense_states

    x, u = np.asarray(plan.x, dtype=float), np.asarray(plan.u, dtype=float)
    _, states = dense_states(scenario, x, u, points_per_interval)
    return flight_metrics(  # host arrays in: one compiled program, no staging
        x,
        u[:-1],
        u[1:],
        states[:, :3],
        scenario.centers,
        scenario.radii,
        np.asarray(scenario.x_final, dtype=float),
        scenario.dt,
    )
