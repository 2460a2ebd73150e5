"""Funnel figures: projections of E_k onto position planes (the Q_pp / c block), not slices."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxscp.config import Scenario
from jaxscp.dynamics import dense_states
from jaxscp.funnel.synthesis import Funnel
from jaxscp.plotting import draw_obstacles, plt, scene_limits

PLANES = {"xy": (0, 1), "xz": (0, 2)}


def ellipse_points(center: np.ndarray, shape: np.ndarray, n: int = 120) -> np.ndarray:
    """Boundary (n, 2) of {p : (p - center)' shape^-1 (p - center) <= 1} in 2-D."""
    theta = np.linspace(0.0, 2 * np.pi, n)
    L = np.linalg.cholesky(0.5 * (shape + shape.T) + 1e-15 * np.eye(2))
    return center[None, :] + (L @ np.vstack([np.cos(theta), np.sin(theta)])).T


def funnel_figures(scenario: Scenario, funnel: Funnel, folder: Path) -> list[Path]:
    """figures/funnel_xy.png and figures/funnel_xz.png into `folder`; returns the paths."""
    path = dense_states(scenario, funnel.x_nom, funnel.u_nom, 20)[1]
    shapes = funnel.Q[:, :3, :3] / funnel.c[:, None, None]
    status = "certified" if funnel.certified else "NOT certified"
    out = []
    for plane, (i, j) in PLANES.items():
        fig, ax = plt.subplots(figsize=(11, 4.8))
        draw_obstacles(ax, scenario, plane)
        for k in range(len(funnel.x_nom)):
            sub = shapes[k][np.ix_([i, j], [i, j])]
            pts = ellipse_points(funnel.x_nom[k, [i, j]], sub)
            ax.fill(pts[:, 0], pts[:, 1], color="tab:orange", alpha=0.18, lw=0)
            ax.plot(pts[:, 0], pts[:, 1], color="tab:orange", lw=0.8)
        ax.plot(path[:, i], path[:, j], "-", color="tab:blue", lw=1.2, label="nominal path")
        ax.plot(funnel.x_nom[:, i], funnel.x_nom[:, j], "o", color="tab:blue", ms=3)
        ax.plot([], [], color="tab:orange", label=r"projection of $E_k$ ($Q_{pp}/c_k$)")
        ax.set_xlim(*scene_limits(scenario, 0, pad=2.5))
        ax.set_title(
            f"Funnel ({funnel.label}, {status}): wind <= {funnel.w_max:.3g} along the wind axes, "
            f"{funnel.channel} channel, {funnel.wind_class} class; {plane} projection"
        )
        ax.legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        target = Path(folder) / f"funnel_{plane}.png"
        fig.savefig(target, dpi=130)
        plt.close(fig)
        out.append(target)
    return out
