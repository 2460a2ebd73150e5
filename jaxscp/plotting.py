"""Figures. Plotting reads results (trajectories, tables) and never calls a solver."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxscp.config import Scenario  # noqa: E402
from jaxscp.dynamics import dense_states  # noqa: E402
from jaxscp.trajectory import Trajectory  # noqa: E402

OBSTACLE_STYLE = dict(facecolor="tab:gray", edgecolor="k", alpha=0.35, lw=1.0)


def draw_obstacles(ax, scenario: Scenario, plane: str = "xy", margin: float = 0.0) -> None:
    """Obstacle cross-sections through their centres, to scale, in `plane` ('xy' or 'xz')."""
    i, j = (0, 1) if plane == "xy" else (0, 2)
    for s in scenario.obstacles:
        c = np.asarray(s.center)
        ax.add_patch(plt.Circle((c[i], c[j]), s.radius, **OBSTACLE_STYLE))
        if margin > 0:
            ax.add_patch(
                plt.Circle((c[i], c[j]), s.radius + margin, fill=False, ls="--", ec="k", lw=0.8)
            )
    ax.set_aspect("equal")
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.grid(alpha=0.3)


def scene_limits(scenario: Scenario, axis: int, pad: float = 1.0) -> tuple[float, float]:
    """The span (m) along `axis` of the start, the goal and every obstacle, padded by `pad`."""
    ends = [scenario.x_init[axis], scenario.x_final[axis]]
    for s in scenario.obstacles:
        ends += [s.center[axis] - s.radius, s.center[axis] + s.radius]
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
        c = np.asarray(s.center)
        ax.plot_surface(
            c[0] + s.radius * np.cos(u) * np.sin(v),
            c[1] + s.radius * np.sin(u) * np.sin(v),
            c[2] + s.radius * np.cos(v),
            color="tab:gray",
            alpha=0.3,
            linewidth=0,
        )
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
    scenario: Scenario,
    paths: Mapping[str, np.ndarray],
    file: Path,
    title: str,
    margin: float = 0.0,
) -> None:
    """Several flights' paths (label -> (M, 3) positions) over the obstacles, x-y and x-z."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, plane, j in ((axes[0], "xy", 1), (axes[1], "xz", 2)):
        draw_obstacles(ax, scenario, plane, margin)
        for label, p in paths.items():
            ax.plot(p[:, 0], p[:, j], lw=1.3, label=label)
        ax.set_xlim(*scene_limits(scenario, 0))
    axes[0].set_title(title)
    axes[0].legend(loc="upper left", fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(file, dpi=130)
    plt.close(fig)
