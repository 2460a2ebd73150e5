"""One SCP convex subproblem (thesis section 4), lowered to plain arrays that every backend reads.

`Form` is what the subproblems of one horizon share: the interval's FOH map, the maps to the
positions at the `points_per_interval` inner points, the boxes, the trust radius and the cost
weights. `lower` linearises one subproblem of a `Segment` about a reference into a `Lowered`:
the boundary conditions, every interval's affine term, the obstacle rows at every node and inner
point (`obstacle_rows` of the `grown_obstacles`: `linearize`, the one obstacle linearisation)
and the walls. Both backends read it: `jaxscp.scp.ConvexSubproblem` builds its DPP cvxpy
problem from a `Form` once and sets its Parameters from each `Lowered`;
`jaxscp.batched.qp.node_layout` packs a `Lowered` into the batched solver's rows. The batched
receding solver re-linearises inside its JAX loop with the same `linearize` in jax.numpy.

The subproblem, over X (K, 6), U (K, 3), K = N + 1:

    minimise  w_trust (|X - x_ref|^2 + |U - u_ref|^2) + w_fuel sum_{i<N} |U_i|_2
              + w_virtual |nu|_1 + w_terminal |X_N - x_final|^2 + w_slack sum nu_obs^2
              + w_wall sum eps  (+ w_terminal_exact |X_N - x_final|_1: the 'exact' terminal)
    s.t.      X_{i+1} = A X_i + B- U_i + B+ U_{i+1} + z_i + nu_i,   X_0 = x_init,
              |X_i[:3] - x_ref_i[:3]|_1 <= trust_radius (i >= 1),   boxes on X and U,
              obs_a[j, r] . p_r >= obs_b[j, r] - nu_obs[j, r],      wall . X_i[:3] <= b + eps_i,
              (X_N = x_final: 'hard'; U_0 = u_init, U_N = u_final where given),

with the positions p (n_points, 3): the K nodes' X_i[:3], then the inner points j-major (row
K + j N + i: inner time j of interval i), p = inner.A[j, :3] X_i + inner.B_minus[j, :3] U_i
+ inner.B_plus[j, :3] U_{i+1} + offsets[row].
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxscp.config import ConfigError, Scenario, ScpConfig
from jaxscp.dynamics import NX, FohMap, foh_map, intra_interval_maps
from jaxscp.obstacles import (
    DEGENERATE,
    Cylinder,
    Obstacle,
    Sphere,
    horizontal_tie_break,
    tie_break_normal,
)

if TYPE_CHECKING:
    from jaxscp.scp import Segment
    from jaxscp.trajectory import Trajectory

TERMINALS = ("hard", "soft", "exact")


@dataclass(frozen=True, kw_only=True)
class Form:
    """What every subproblem of one horizon shares."""

    n_intervals: int  # N
    A: np.ndarray  # (6, 6), FOH map of one interval
    B_minus: np.ndarray  # (6, 3)
    B_plus: np.ndarray  # (6, 3)
    z_gravity: np.ndarray  # (6,), gravity's part of every interval's affine term
    taus: np.ndarray  # (P,), s, the inner points' times, strictly inside an interval
    inner: FohMap  # (P, ...) maps to the states at the inner points
    x_min: np.ndarray  # (6,)
    x_max: np.ndarray  # (6,)
    u_min: np.ndarray  # (3,), N
    u_max: np.ndarray  # (3,), N
    thrust_min: float | None  # N, bounds on |U_i|
    thrust_max: float | None
    tilt_max_deg: float | None  # deg, angle of U_i from +z
    trust_radius: float  # m, l1 bound on each node's position step
    w_trust: float
    w_fuel: float
    w_virtual: float
    w_terminal: float
    w_terminal_exact: float
    w_slack: float
    w_wall: float

    @property
    def n_points(self) -> int:
        """Positions with obstacle rows: the nodes and the inner points."""
        return self.n_intervals + 1 + self.n_intervals * len(self.taus)


@dataclass(frozen=True, kw_only=True)
class ObstacleRows:
    """Keep-out rows a . p >= b of every obstacle (J) at positions (n, 3)."""

    a: Any  # (J, n, 3), numpy or jax arrays (`linearize`'s namespace)
    b: Any  # (J, n)
    gap: Any  # (J, n), m, the positions' signed distance to each grown obstacle
    tie_break: Any  # (J, n) bool, the position sits on a centre (axis): the normal is
    # the tie-break direction, which depends on the segment's x_init


@dataclass(frozen=True, kw_only=True)
class Lowered:
    """One subproblem linearised about a reference, as arrays (K = N + 1 nodes)."""

    form: Form
    x_ref: np.ndarray  # (K, 6)
    u_ref: np.ndarray  # (K, 3)
    x_init: np.ndarray  # (6,)
    x_final: np.ndarray  # (6,)
    u_init: np.ndarray | None  # (3,), the fixed first control; None: free
    u_final: np.ndarray | None  # (3,), the fixed last control
    terminal: str  # 'hard', 'soft' or 'exact'
    z: np.ndarray  # (N, 6), every interval's affine term
    offsets: np.ndarray  # (n_points, 3), the positions' constant parts (0 at the nodes)
    p_ref: np.ndarray  # (n_points, 3), the reference's positions
    obstacles: ObstacleRows  # at p_ref, (J, n_points)
    wall_normal: np.ndarray  # (W, 3), soft walls wall_normal . p <= wall_offset + eps
    wall_offset: np.ndarray  # (W,), m


def check_linearization(scenario: Scenario, config: ScpConfig) -> None:
    """ConfigError where the barrier linearisation meets an obstacle that is not a sphere."""
    if config.obstacle_linearization != "barrier":
        return
    for j, obstacle in enumerate(scenario.obstacles):
        if not isinstance(obstacle, Sphere):
            raise ConfigError(
                f"scp.obstacle_linearization: 'barrier' is defined for spheres only, "
                f"obstacles[{j}] is a {type(obstacle).__name__.lower()}"
            )


def form(scenario: Scenario, config: ScpConfig, n_intervals: int) -> Form:
    """The shared part of the subproblems over `n_intervals` intervals."""
    check_linearization(scenario, config)
    s, c, P = scenario, config, config.points_per_interval
    step = foh_map(s)
    taus = s.dt * np.arange(1, P + 1) / (P + 1)
    return Form(
        n_intervals=n_intervals,
        A=step.A,
        B_minus=step.B_minus,
        B_plus=step.B_plus,
        z_gravity=step.z,
        taus=taus,
        inner=intra_interval_maps(s, taus),
        x_min=np.array(s.x_min, dtype=float),
        x_max=np.array(s.x_max, dtype=float),
        u_min=np.array(s.u_min, dtype=float),
        u_max=np.array(s.u_max, dtype=float),
        thrust_min=s.thrust_min,
        thrust_max=s.thrust_max,
        tilt_max_deg=s.tilt_max_deg,
        trust_radius=float(c.trust_radius),
        w_trust=float(c.w_trust),
        w_fuel=float(c.w_fuel),
        w_virtual=float(c.w_virtual),
        w_terminal=float(c.w_terminal),
        w_terminal_exact=float(c.w_terminal_exact),
        w_slack=float(c.w_slack),
        w_wall=float(c.w_wall),
    )


def grown_obstacles(scenario: Scenario, config: ScpConfig, margin: float) -> tuple[Obstacle, ...]:
    """The obstacles the subproblem keeps out of: each grown by the clearance buffer and
    `margin` (m) and seen from the state box's heights."""
    slab = (scenario.x_min[2], scenario.x_max[2])  # m, the heights the state box allows
    return tuple(
        o.inflated(config.clearance_buffer).inflated(margin).seen_from_slab(*slab)
        for o in scenario.obstacles
    )


def obstacle_rows(
    scenario: Scenario, config: ScpConfig, p_ref: np.ndarray, margin: float, tangent: np.ndarray
) -> ObstacleRows:
    """The obstacle rows linearised about positions p_ref (n, 3), every obstacle grown by the
    clearance buffer and `margin` (m) (`grown_obstacles`, `linearize`)."""
    check_linearization(scenario, config)
    grown = grown_obstacles(scenario, config, margin)
    return linearize(
        grown, config.obstacle_linearization, config.tie_break_direction, p_ref, tangent
    )


def linearize(
    obstacles: tuple[Obstacle, ...],
    linearization: str,
    tie_break_direction: tuple[float, float, float],
    p_ref: Any,
    tangent: Any,
    xp: ModuleType = np,
) -> ObstacleRows:
    """The one obstacle linearisation, in the array namespace `xp` (numpy for the cvxpy
    engine and the batched tracking solver, jax.numpy inside the batched receding solver):
    about positions p_ref (n, 3), each obstacle's keep-out half-space (signed distance) or
    the linearised barrier 1 - |p - c|^2 / R^2 <= 0 (spheres; the signed-distance row at the
    centre, where the barrier's gradient vanishes). On a centre (axis) the push-out direction
    is `tie_break_normal` (`horizontal_tie_break`) of `tie_break_direction` and the path
    `tangent` (3,)."""
    tie = tie_break_normal(tie_break_direction, tangent, xp)
    radial = horizontal_tie_break(tie_break_direction, tangent, xp)
    rows = []
    for obstacle in obstacles:
        on_centre = obstacle.no_normal(p_ref, xp)
        cylinder = isinstance(obstacle, Cylinder)
        a, b = obstacle.halfspace(p_ref, radial if cylinder else tie, xp)
        if linearization == "barrier":
            a, b = _barrier_rows(obstacle, p_ref, a, b, xp)
        rows.append((a, b, obstacle.signed_distance(p_ref, xp), on_centre))
    J, n = len(rows), p_ref.shape[0]
    if not rows:
        empty = xp.zeros((0, n))
        return ObstacleRows(a=xp.zeros((0, n, 3)), b=empty, gap=empty, tie_break=empty > 0)
    a_all, b_all, gap, on = (xp.stack(v) for v in zip(*rows))
    return ObstacleRows(a=a_all.reshape(J, n, 3), b=b_all, gap=gap, tie_break=on)


def _barrier_rows(
    sphere: Sphere, p_ref: Any, a_sd: Any, b_sd: Any, xp: ModuleType = np
) -> tuple[Any, Any]:
    """The rows of the barrier 1 - |p - c|^2 / R^2 <= 0 linearised about p_ref; at the centre,
    where its gradient vanishes, the signed-distance rows (a_sd, b_sd)."""
    center, R = xp.asarray(sphere.center), sphere.radius
    diff = p_ref - center
    dist = xp.linalg.norm(diff, axis=1)
    degenerate = dist < DEGENERATE * R
    g = 1.0 - dist**2 / R**2
    a = 2.0 * diff / R**2
    b = g + xp.sum(a * p_ref, axis=1)
    return xp.where(degenerate[:, None], a_sd, a), xp.where(degenerate, b_sd, b)


def lower(
    form: Form, scenario: Scenario, config: ScpConfig, segment: Segment, reference: Trajectory
) -> Lowered:
    """The subproblem of `segment` (its `n_intervals` those of `form`) linearised about
    `reference`: the obstacles at the reference's positions, grown by the segment's
    radius_margin, tie-broken along x_final - x_init; the terminal ScpConfig.terminal where
    the segment leaves it None."""
    N = form.n_intervals
    if segment.n_intervals != N:
        raise ValueError(f"segment of {segment.n_intervals} intervals for a form of {N}")
    terminal = segment.terminal or config.terminal
    if terminal not in TERMINALS:
        raise ValueError(f"terminal: must be 'hard', 'soft' or 'exact', got {terminal!r}")
    x, u = np.asarray(reference.x, dtype=float), np.asarray(reference.u, dtype=float)
    z_offset = (
        np.zeros((N, NX)) if segment.z_offset is None else np.asarray(segment.z_offset, float)
    )
    m = form.inner
    frac = (form.taus / scenario.dt)[:, None, None]
    inner_offsets = m.z[:, None, :3] + frac * z_offset[None, :, :3]  # (P, N, 3), in proportion
    inner = (
        np.einsum("jab,kb->jka", m.A[:, :3], x[:-1])
        + np.einsum("jab,kb->jka", m.B_minus[:, :3], u[:-1])
        + np.einsum("jab,kb->jka", m.B_plus[:, :3], u[1:])
        + inner_offsets
    )
    p_ref = np.vstack([x[:, :3], inner.reshape(-1, 3)])
    x_init = np.asarray(segment.x_init, dtype=float)
    x_final = np.asarray(segment.x_final, dtype=float)
    walls = segment.walls
    return Lowered(
        form=form,
        x_ref=x,
        u_ref=u,
        x_init=x_init,
        x_final=x_final,
        u_init=None if segment.u_init is None else np.asarray(segment.u_init, dtype=float),
        u_final=None if segment.u_final is None else np.asarray(segment.u_final, dtype=float),
        terminal=terminal,
        z=form.z_gravity[None, :] + z_offset,
        offsets=np.concatenate([np.zeros((N + 1, 3)), inner_offsets.reshape(-1, 3)]),
        p_ref=p_ref,
        obstacles=obstacle_rows(
            scenario, config, p_ref, segment.radius_margin, x_final[:3] - x_init[:3]
        ),
        wall_normal=np.array([w.normal for w in walls], dtype=float).reshape(len(walls), 3),
        wall_offset=np.array([w.offset for w in walls], dtype=float),
    )
