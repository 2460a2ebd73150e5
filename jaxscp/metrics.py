"""Flight metrics, one set of formulas for two array namespaces: jax.numpy (`flight_metrics`,
jitted, for one flight and vmapped batches alike) and numpy (`plan_metrics`, one planned
trajectory on the host, without importing JAX or compiling anything)."""

from __future__ import annotations

import dataclasses
import functools
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxscp.deferred import pytree

if TYPE_CHECKING:
    import jax
    import pandas as pd

# 8-point Gauss-Legendre nodes and weights on [0, 1]: exact for the linear ramps' smooth norms
# to ~1e-12 unless the force passes through zero.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
GL_NODES = (_GL_X + 1.0) / 2.0
GL_WEIGHTS = _GL_W / 2.0

# `xp` below is the array namespace: numpy on the host, jax.numpy in traced code.


def fuel(u_start: Any, xp: ModuleType = np) -> Any:
    """The thesis's fuel sum_{k<N} ||u_k||_2 (N), u_start (N, 3)."""
    return xp.sum(xp.linalg.norm(u_start, axis=-1), axis=-1)


def fuel_integral(u_start: Any, u_end: Any, dt: float, xp: ModuleType = np) -> Any:
    """int_0^tf ||u(t)||_2 dt (N s) for controls ramping from u_start to u_end in each interval."""
    s = xp.asarray(GL_NODES)[:, None, None]
    u = u_start[..., None, :, :] * (1 - s) + u_end[..., None, :, :] * s  # (..., 8, N, 3)
    norms = xp.linalg.norm(u, axis=-1)
    return dt * xp.sum(xp.asarray(GL_WEIGHTS)[:, None] * norms, axis=(-2, -1))


def clearance(p: Any, centers: Any, radii: Any, xp: ModuleType = np) -> Any:
    """Signed distance (m) to the nearest sphere surface, p (..., 3) -> (...)."""
    if centers.shape[0] == 0:
        return xp.full(p.shape[:-1], xp.inf)
    d = xp.linalg.norm(p[..., None, :] - centers, axis=-1) - radii
    return xp.min(d, axis=-1)


def node_violation(p: Any, centers: Any, radii: Any, xp: ModuleType = np) -> Any:
    """The thesis's sum_k sum_j max(0, R_j - ||p_k - c_j||) (m), p (K, 3)."""
    if centers.shape[0] == 0:
        return xp.zeros(p.shape[:-2])
    d = xp.linalg.norm(p[..., None, :] - centers, axis=-1) - radii
    return xp.sum(xp.maximum(0.0, -d), axis=(-2, -1))


@pytree  # registered with jax.tree_util once JAX is imported
@dataclasses.dataclass(frozen=True)
class FlightMetrics:
    """Metrics of one flight (or a batch, with leading axes)."""

    fuel: jax.Array | np.ndarray  # N, sum_{k<N} ||u_k||
    fuel_integral: jax.Array | np.ndarray  # N s, int ||u(t)|| dt
    node_violation: jax.Array | np.ndarray  # m
    min_clearance_node: jax.Array | np.ndarray  # m
    min_clearance_path: jax.Array | np.ndarray  # m
    collided: jax.Array | np.ndarray  # bool, path clearance < 0
    terminal_error: jax.Array | np.ndarray  # ||x_N - x_f||_2 (mixed m and m/s, as in the thesis)
    max_thrust: jax.Array | np.ndarray  # N

    def to_dict(self) -> dict[str, float | bool]:
        out = {}
        for f in dataclasses.fields(self):
            v = np.asarray(getattr(self, f.name))
            out[f.name] = bool(v) if v.dtype == bool else float(v)
        return out

    def to_dataframe(self) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(
            {f.name: np.ravel(np.asarray(getattr(self, f.name))) for f in dataclasses.fields(self)}
        )


def _metrics(xp, x, u_start, u_end, path, centers, radii, x_final, dt) -> FlightMetrics:
    centers, radii = xp.asarray(centers), xp.asarray(radii)
    p = x[..., :3]
    node_clear = xp.min(clearance(p, centers, radii, xp), axis=-1)
    path_clear = xp.minimum(xp.min(clearance(path, centers, radii, xp), axis=-1), node_clear)
    thrust = xp.maximum(xp.linalg.norm(u_start, axis=-1), xp.linalg.norm(u_end, axis=-1))
    return FlightMetrics(
        fuel=fuel(u_start, xp),
        fuel_integral=fuel_integral(u_start, u_end, dt, xp),
        node_violation=node_violation(p, centers, radii, xp),
        min_clearance_node=node_clear,
        min_clearance_path=path_clear,
        collided=path_clear < 0,
        terminal_error=xp.linalg.norm(x[..., -1, :] - x_final, axis=-1),
        max_thrust=xp.max(thrust, axis=-1),
    )


@functools.cache
def _jitted_metrics():
    import jax
    import jax.numpy as jnp

    return jax.jit(functools.partial(_metrics, jnp), static_argnames=("dt",))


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
    return _jitted_metrics()(x, u_start, u_end, path, centers, radii, x_final, dt=dt)


def plan_metrics(scenario, plan, points_per_interval: int = 20) -> FlightMetrics:
    """Metrics of a planned FOH trajectory flown without wind, path from the exact
    intra-interval states; computed with numpy on the host (equal to `flight_metrics` to
    rounding)."""
    from jaxscp.dynamics import dense_states

    x, u = np.asarray(plan.x, dtype=float), np.asarray(plan.u, dtype=float)
    _, states = dense_states(scenario, x, u, points_per_interval)
    return _metrics(
        np,
        x,
        u[:-1],
        u[1:],
        states[:, :3],
        np.asarray(scenario.centers, dtype=float),
        np.asarray(scenario.radii, dtype=float),
        np.asarray(scenario.x_final, dtype=float),
        scenario.dt,
    )
