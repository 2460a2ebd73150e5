"""Flight metrics, one set of formulas for two array namespaces: jax.numpy (`flight_metrics`,
jitted, for one flight and vmapped batches alike) and numpy (`plan_metrics`, one planned
trajectory on the host, without importing JAX or compiling anything).

The formulas read vectors per axis (`axes`): a force ramp's norms (`ramp_norms`), squared
distances to sphere centres and the gaps they give (`squared_distances`, `sphere_gaps`),
cylinder gaps, penetration. The whole-flight metrics here apply them to recorded arrays; the
Monte Carlo kernel (`jaxscp.montecarlo.rollout`) applies the same functions to its per-axis
states as it streams a flight through its scan, keeping running minima of squared distances."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxscp.deferred import pytree
from jaxscp.obstacles import Cylinder

if TYPE_CHECKING:
    import jax
    import pandas as pd

# 8-point Gauss-Legendre nodes and weights on [0, 1]: exact for the linear ramps' smooth norms
# to ~1e-12 unless the force passes through zero.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
GL_NODES = (_GL_X + 1.0) / 2.0
GL_WEIGHTS = _GL_W / 2.0

# `xp` below is the array namespace: numpy on the host, jax.numpy in traced code.


def axes(a: Any) -> tuple[Any, Any, Any]:
    """The three components of vectors a (..., 3), as the per-axis form the formulas below
    read (the Monte Carlo kernel carries its states that way)."""
    return a[..., 0], a[..., 1], a[..., 2]


def squared_norm(v: Sequence[Any]) -> Any:
    """|v|^2 of vectors v given per axis."""
    return v[0] ** 2 + v[1] ** 2 + v[2] ** 2


def ramp_norms(us: Sequence[Any], ue: Sequence[Any], xp: ModuleType = np) -> tuple[Any, Any, Any]:
    """Of the linear force ramp us -> ue (per axis) over an interval: ||us||, ||ue|| and the
    mean of ||u(s)|| over s in [0, 1] by 8-point Gauss-Legendre (through
    ||us + s du||^2 = a + s (2 b + s c), du = ue - us)."""
    du = [ue[i] - us[i] for i in range(3)]
    qa = squared_norm(us)
    qb = us[0] * du[0] + us[1] * du[1] + us[2] * du[2]
    qc = squared_norm(du)
    norm_start = xp.sqrt(qa)
    norm_end = xp.sqrt(xp.maximum(qa + 2.0 * qb + qc, 0.0))
    mean = sum(
        float(wg) * xp.sqrt(xp.maximum(qa + float(sg) * (2.0 * qb + float(sg) * qc), 0.0))
        for sg, wg in zip(GL_NODES, GL_WEIGHTS)
    )
    return norm_start, norm_end, mean


def fuel(u_start: Any, xp: ModuleType = np) -> Any:
    """The thesis's fuel sum_{k<N} ||u_k||_2 (N), u_start (N, 3)."""
    return xp.sum(xp.sqrt(squared_norm(axes(u_start))), axis=-1)


def fuel_integral(u_start: Any, u_end: Any, dt: float, xp: ModuleType = np) -> Any:
    """int_0^tf ||u(t)||_2 dt (N s) for controls ramping from u_start to u_end in each interval."""
    return dt * xp.sum(ramp_norms(axes(u_start), axes(u_end), xp)[2], axis=-1)


def squared_distances(p: Sequence[Any], centers: Any) -> list[Any]:
    """|p - c_j|^2 (m^2) of positions p (per axis, arrays of one shape) to each sphere centre
    c_j of centers (J, 3)."""
    return [sum((p[i] - c[i]) ** 2 for i in range(3)) for c in centers]


def sphere_gaps(d2: Sequence[Any], radii: Any, xp: ModuleType = np) -> list[Any]:
    """Signed distances (m) to the spheres' surfaces from squared centre distances d2 (one
    array per sphere, `squared_distances`; a minimum of them gives the minimum gap)."""
    return [xp.sqrt(d) - radii[j] for j, d in enumerate(d2)]


def cylinder_gaps(p: Sequence[Any], cylinders: tuple[Cylinder, ...], xp: ModuleType = np) -> list:
    """Signed distances (m) of positions p (per axis) to each cylinder."""
    if not cylinders:
        return []
    points = xp.stack(xp.broadcast_arrays(*p), axis=-1)
    return [cylinder.signed_distance(points, xp) for cylinder in cylinders]


def penetration(gap: Any, xp: ModuleType = np) -> Any:
    """max(0, -gap) (m): how deep a point lies inside an obstacle."""
    return xp.maximum(0.0, -gap)


def _gaps(p: Any, centers: Any, radii: Any, xp: ModuleType, cylinders: tuple) -> list[Any]:
    """Per obstacle (spheres, then cylinders) the signed distances of positions p (..., 3)."""
    p = axes(p)
    return sphere_gaps(squared_distances(p, centers), radii, xp) + cylinder_gaps(p, cylinders, xp)


def clearance(
    p: Any, centers: Any, radii: Any, xp: ModuleType = np, cylinders: tuple[Cylinder, ...] = ()
) -> Any:
    """Signed distance (m) to the nearest obstacle surface, p (..., 3) -> (...): the spheres
    (centres (J, 3), radii (J,)), then the cylinders."""
    gaps = _gaps(p, centers, radii, xp, cylinders)
    return functools.reduce(xp.minimum, gaps) if gaps else xp.full(p.shape[:-1], xp.inf)


def node_violation(
    p: Any, centers: Any, radii: Any, xp: ModuleType = np, cylinders: tuple[Cylinder, ...] = ()
) -> Any:
    """The thesis's sum_k sum_j max(0, -sd_j(p_k)) (m), p (K, 3): for a sphere
    max(0, R_j - ||p_k - c_j||); the spheres, then the cylinders."""
    total = xp.zeros(p.shape[:-2])
    for gap in _gaps(p, centers, radii, xp, cylinders):
        total = total + xp.sum(penetration(gap, xp), axis=-1)
    return total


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


def _metrics(
    xp, x, u_start, u_end, path, centers, radii, x_final, dt, cylinders=()
) -> FlightMetrics:
    centers, radii = xp.asarray(centers), xp.asarray(radii)
    p = x[..., :3]
    node_clear = xp.min(clearance(p, centers, radii, xp, cylinders), axis=-1)
    path_clear = clearance(path, centers, radii, xp, cylinders)
    path_clear = xp.minimum(xp.min(path_clear, axis=-1), node_clear)
    norm_start, norm_end, mean = ramp_norms(axes(u_start), axes(u_end), xp)
    return FlightMetrics(
        fuel=xp.sum(norm_start, axis=-1),
        fuel_integral=dt * xp.sum(mean, axis=-1),
        node_violation=node_violation(p, centers, radii, xp, cylinders),
        min_clearance_node=node_clear,
        min_clearance_path=path_clear,
        collided=path_clear < 0,
        terminal_error=xp.linalg.norm(x[..., -1, :] - x_final, axis=-1),
        max_thrust=xp.max(xp.maximum(norm_start, norm_end), axis=-1),
    )


@functools.cache
def _jitted_metrics():
    import jax
    import jax.numpy as jnp

    return jax.jit(functools.partial(_metrics, jnp), static_argnames=("dt", "cylinders"))


def flight_metrics(
    x: jax.Array,
    u_start: jax.Array,
    u_end: jax.Array,
    path: jax.Array,
    centers: jax.Array,
    radii: jax.Array,
    x_final: jax.Array,
    dt: float,
    cylinders: tuple[Cylinder, ...] = (),
) -> FlightMetrics:
    """Metrics of a flight: nodes x (K, 6), controls per interval u_start/u_end (N, 3), and the
    positions along the continuous path (M, 3) including the nodes, against the spheres
    (centers (J, 3), radii (J,)) and the cylinders (compiled in as constants). One compiled
    program per shape (vmapped inside the batch evaluators)."""
    return _jitted_metrics()(
        x, u_start, u_end, path, centers, radii, x_final, dt=dt, cylinders=tuple(cylinders)
    )


@functools.cache
def _jitted_batch_metrics():
    import jax

    def batch(x, u_start, u_end, path, centers, radii, x_final, dt, cylinders):
        one = functools.partial(flight_metrics, cylinders=cylinders)
        return jax.vmap(one, in_axes=(0, 0, 0, 0, None, None, None, None))(
            x, u_start, u_end, path, centers, radii, x_final, dt
        )

    return jax.jit(batch, static_argnames=("dt", "cylinders"))


def batch_flight_metrics(scenario, x: Any, u_start: Any, u_end: Any, path: Any) -> FlightMetrics:
    """`flight_metrics` of flights with a leading sample axis (x (n, K, 6), u_start/u_end
    (n, N, 3), path (n, M, 3)) against every obstacle of the scenario, in float64; one compiled
    program per shape (the batched solvers' per-sample metrics)."""
    import jax.numpy as jnp

    centers, radii = sphere_arrays(scenario)
    f64 = functools.partial(jnp.asarray, dtype=jnp.float64)
    return _jitted_batch_metrics()(
        f64(x),
        f64(u_start),
        f64(u_end),
        f64(path),
        f64(centers),
        f64(radii),
        f64(scenario.x_final),
        dt=float(scenario.dt),
        cylinders=scenario.cylinders,
    )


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
        *sphere_arrays(scenario),
        np.asarray(scenario.x_final, dtype=float),
        scenario.dt,
        scenario.cylinders,
    )


def sphere_arrays(scenario) -> tuple[np.ndarray, np.ndarray]:
    """The scenario's sphere centres (J, 3) and radii (J,) (m), its cylinders left out."""
    spheres = scenario.spheres
    centers = np.array([s.center for s in spheres], dtype=float).reshape(-1, 3)
    return centers, np.array([s.radius for s in spheres], dtype=float)
