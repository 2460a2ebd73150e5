"""Figures. Plotting reads results (trajectories, tables) and never calls a solver."""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxscp.config import Scenario  # noqa: E402
from jaxscp.dynamics import dense_states  # noqa: E402
from jaxscp.obstacles import Cylinder, Obstacle  # noqa: E402
from jaxscp.trajectory import Trajectory  # noqa: E402

OBSTACLE_STYLE = dict(facecolor="tab:gray", edgecolor="k", alpha=0.35, lw=1.0)


def draw_obstacles(ax, scenario: Scenario, plane: str = "xy", margin: float = 0.0) -> None:
    """Obstacle cross-sections through their centres, to scale, in `plane` ('xy' or 'xz'): a
    sphere a circle; a cylinder a circle from above, a rectangle from the side (an unbounded
    end running off the panel, which it does not widen). `margin` > 0 adds the grown
    outline, dashed."""
    for obstacle in scenario.obstacles:
        shapes = [(obstacle, OBSTACLE_STYLE)]
        if margin > 0:
            shapes.append((obstacle.inflated(margin), dict(fill=False, ls="--", ec="k", lw=0.8)))
        for shape, style in shapes:
            patch = _outline(shape, plane, **style)
            unbounded = isinstance(shape, Cylinder) and not np.all(np.isfinite(shape.z_range))
            if plane == "xz" and unbounded:
                ax.add_artist(patch)  # clipped to the panel, left out of its limits
            else:
                ax.add_patch(patch)
    ax.set_aspect("equal")
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.grid(alpha=0.3)


FAR = 1.0e4  # m, where a side view draws a pillar's unbounded end (clipped to the panel)


def _outline(obstacle: Obstacle, plane: str, **style):
    """The patch of one obstacle's section in `plane`."""
    if isinstance(obstacle, Cylinder):
        x, y = obstacle.center
        if plane == "xy":
            return plt.Circle((x, y), obstacle.radius, **style)
        lo, hi = np.clip(obstacle.z_range, -FAR, FAR)
        return plt.Rectangle((x - obstacle.radius, lo), 2 * obstacle.radius, hi - lo, **style)
    i, j = (0, 1) if plane == "xy" else (0, 2)
    c = np.asarray(obstacle.center)
    return plt.Circle((c[i], c[j]), obstacle.radius, **style)


def _z_span(scenario: Scenario, cylinder: Cylinder, pad: float) -> tuple[float, float]:
    """A cylinder's (bottom, top) in m, an unbounded end cut `pad` beyond the scene's other
    heights (start, goal, spheres, caps)."""
    lo, hi = cylinder.z_range
    edge = _ends(scenario, 2)
    lo = lo if np.isfinite(lo) else min(edge) - pad
    hi = hi if np.isfinite(hi) else max(edge) + pad
    return lo, hi


def _ends(scenario: Scenario, axis: int) -> list[float]:
    """The start's, the goal's and every obstacle's extreme coordinates (m) along `axis` (a
    cylinder's caps along z, where it has them)."""
    ends = [scenario.x_init[axis], scenario.x_final[axis]]
    for o in scenario.obstacles:
        if isinstance(o, Cylinder) and axis == 2:
            ends += [z for z in (o.z_min, o.z_max) if z is not None]
        else:
            ends += [o.center[axis] - o.radius, o.center[axis] + o.radius]
    return ends


def scene_limits(scenario: Scenario, axis: int, pad: float = 1.0) -> tuple[float, float]:
    """The span (m) along `axis` of the start, the goal and every obstacle, padded by `pad`
    (a cylinder's unbounded ends left out)."""
    ends = _ends(scenario, axis)
    return min(ends) - pad, max(ends) + pad


def _path(scenario: Scenario, traj: Trajectory) -> np.ndarray:
    return dense_states(scenario, traj.x, traj.u, 20)[1]


def nominal_figures(scenario: Scenario, nominal: Trajectory, folder: Path) -> None:
    """figures/nominal_xy.png and figures/nominal_3d.png."""
    path = _path(scenario, nominal)
    x = np.asarray(nominal.x)
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, plane, j in ((axes[0], "xy", 1), (axes[1], "xz", 2)):
        draw_obstacles(ax, scenario, plane)
        ax.plot(path[:, 0], path[:, j], "-", color="tab:blue", lw=1.5, label="continuous path")
        ax.plot(x[:, 0], x[:, j], "o", color="tab:blue", ms=4, label="nodes")
        ax.set_xlim(*scene_limits(scenario, 0))
    axes[0].set_title("Nominal SCP trajectory (obstacle sections through their centres)")
    axes[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "nominal_xy.png", dpi=130)
    plt.close(fig)

    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(projection="3d")
    u, v = np.mgrid[0 : 2 * np.pi : 30j, 0 : np.pi : 15j]
    for s in scenario.obstacles:
        if isinstance(s, Cylinder):
            lo, hi = _z_span(scenario, s, pad=0.3)
            height = lo + (hi - lo) * v / np.pi
            surface = (s.center[0] + s.radius * np.cos(u), s.center[1] + s.radius * np.sin(u))
            surface += (height,)
        else:
            c = np.asarray(s.center)
            surface = (
                c[0] + s.radius * np.cos(u) * np.sin(v),
                c[1] + s.radius * np.sin(u) * np.sin(v),
                c[2] + s.radius * np.cos(v),
            )
        ax.plot_surface(*surface, color="tab:gray", alpha=0.3, linewidth=0)
    ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:blue", lw=1.5)
    ax.scatter(x[:, 0], x[:, 1], x[:, 2], color="tab:blue", s=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    limits = [scene_limits(scenario, i, pad=0.3) for i in range(3)]
    half = max(max(abs(a), abs(b)) for a, b in limits[1:])  # y and z: one symmetric range
    ax.set_ylim(-half, half)
    ax.set_zlim(-half, half)
    ax.set_box_aspect((limits[0][1] - limits[0][0], 2 * half, 2 * half))
    ax.set_title("Nominal SCP trajectory")
    fig.tight_layout()
    fig.savefig(folder / "nominal_3d.png", dpi=130)
    plt.close(fig)


def flights_figure(
    scenario: Scenario, paths: Mapping[str, np.ndarray], title: str, margin: float = 0.0
) -> bytes:
    """Several flights' paths (label -> (M, 3) positions) over the obstacles, x-y and x-z, as
    PNG."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, plane, j in ((axes[0], "xy", 1), (axes[1], "xz", 2)):
        draw_obstacles(ax, scenario, plane, margin)
        for label, p in paths.items():
            ax.plot(p[:, 0], p[:, j], lw=1.3, label=label)
        ax.set_xlim(*scene_limits(scenario, 0))
    axes[0].set_title(title)
    axes[0].legend(loc="upper left", fontsize=7, ncol=2)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, dpi=130, format="png")
    plt.close(fig)
    return png.getvalue()
