"""The `[funnel]` study section: synthesise, certify independently, write npz/csv/figures."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
from cvxpy.reductions.solvers.defines import INSTALLED_SOLVERS  # probed once, at import

from jaxscp.config import ConfigError, Scenario, ScpConfig
from jaxscp.funnel.plots import funnel_figures
from jaxscp.funnel.synthesis import FunnelConfig, propagate_nominal, synthesize
from jaxscp.funnel.thesis_variant import thesis_funnel

log = logging.getLogger("jaxscp")

CONFIG = FunnelConfig


def validate(cfg: FunnelConfig, scenario: Scenario, scp: ScpConfig | None = None) -> None:
    """Cross-checks before any work: solver installed, initial set clear of the obstacles
    (`scp`, the study's SCP settings, as every section's `validate` takes them)."""
    if cfg.solver not in INSTALLED_SOLVERS:
        raise ConfigError(f"funnel.solver: {cfg.solver} is not installed (or not licensed)")
    reach = np.sqrt(3.0) * cfg.init_pos_radius
    p0 = np.array(scenario.x_init[:3])
    for j, obstacle in enumerate(scenario.obstacles):
        if obstacle.signed_distance(p0) <= reach:
            raise ConfigError(
                f"funnel.init_pos_radius: the initial set reaches obstacles[{j}] from x_init"
            )


def run(ctx: Any, cfg: FunnelConfig) -> dict[str, Any]:
    """Synthesise and certify the funnel around the (margin) nominal; write its files."""
    from jaxscp.study import StudyFailed, nominal_segment, obstacle_hint

    scenario = ctx.study.scenario
    nominal = ctx.nominal
    if cfg.nominal_margin > 0:
        segment = dataclasses.replace(nominal_segment(scenario), radius_margin=cfg.nominal_margin)
        result = ctx.engine.solve(segment)
        if not result.converged:
            hint = obstacle_hint(scenario, cfg.nominal_margin + ctx.study.scp.clearance_buffer)
            raise StudyFailed(
                f"funnel: margin nominal SCP (radii + {cfg.nominal_margin:g} m): "
                f"{result.message}{hint}"
            )
        nominal = result.trajectory
    u_nom = np.asarray(nominal.u, dtype=float)
    x_nom = propagate_nominal(scenario, np.array(scenario.x_init), u_nom)
    defect = float(np.max(np.abs(x_nom - np.asarray(nominal.x))))
    log.info(
        "funnel: nominal (margin %.3g m) re-propagated exactly, defect %.2e",
        cfg.nominal_margin,
        defect,
    )
    try:
        outcome, _ = synthesize(scenario, x_nom, u_nom, cfg)
    except ConfigError as err:
        raise StudyFailed(str(err)) from None
    solves = [dataclasses.asdict(r) for r in outcome.solves]
    times = np.array([r.solve_s for r in outcome.solves if r.solve_s > 0])
    entry: dict[str, Any] = {
        "requested_w_max": cfg.w_max,
        "wind_axes": cfg.wind_axes,
        "channel": scenario.wind_channel,
        "wind_class": cfg.wind_class,
        "nominal_margin_m": cfg.nominal_margin,
        "nominal_defect": defect,
        "initial_set": {
            "pos_semi_axis_m": cfg.init_pos_radius,
            "vel_semi_axis_mps": cfg.init_vel_radius,
        },
        "solves": solves,
        "n_solves": len(solves),
        "solve_s_total": float(times.sum()) if len(times) else 0.0,
        "solve_s_median": float(np.median(times)) if len(times) else None,
        "note": outcome.reason,
    }
    funnel = outcome.funnel
    if funnel is None:
        if cfg.require_certificate:
            raise StudyFailed(f"funnel: no certified funnel: {outcome.reason}")
        log.warning("funnel: no certified funnel: %s", outcome.reason)
        return {**entry, "certified": False}
    if not funnel.certified:  # defensive: synthesize only returns certified funnels
        raise StudyFailed(f"funnel: certificate failed: {funnel.certificate.failures[0]}")
    cert = funnel.certificate
    npz = ctx.out_dir / "funnel.npz"
    funnel.to_npz(npz)
    funnel.to_dataframe().to_csv(ctx.out_dir / "funnel.csv", index=False, float_format="%.10g")
    figures = ctx.out_dir / "figures"
    figures.mkdir(exist_ok=True)
    funnel_figures(scenario, funnel, figures)
    ctx.shared["funnel"] = funnel
    ctx.shared["funnel_npz"] = npz
    entry.update(
        certified=True,
        w_max=funnel.w_max,
        bound_reduced=funnel.w_max < cfg.w_max,
        alpha=funnel.alpha,
        lam=funnel.lam,
        c=funnel.c.tolist(),
        c_solver=funnel.c_solver.tolist(),
        max_step_check=float(np.max(cert.step_check)),
        min_clearance_node_m=float(np.min(cert.clearance_node)),
        min_clearance_between_m=float(np.min(cert.clearance_between)),
        min_thrust_margin_N=float(np.min(cert.thrust_margin)),
        check_points_per_interval=cfg.check_between,
        certifies=(
            f"every closed-loop path u = u_nom + K_k (x_k - x_nom_k) (ZOH correction on the FOH "
            f"nominal) that starts in E_0 (containing the initial set) stays in E_k at every node, "
            f"clear of every sphere at the nodes and at {cfg.check_between} intermediate points "
            f"per interval, with both ramp ends inside the actuator limits, for every "
            f"{cfg.wind_class} wind ||w|| <= {funnel.w_max:.4g} along the wind axes "
            f"({scenario.wind_channel} channel)"
        ),
    )
    if cfg.thesis_variant:
        comparison = thesis_funnel(scenario, x_nom, u_nom, cfg)
        entry["thesis_variant"] = comparison.summary()
        if comparison.funnel is not None:
            comparison.funnel.to_dataframe().to_csv(
                ctx.out_dir / "funnel_thesis.csv", index=False, float_format="%.10g"
            )
    return entry
