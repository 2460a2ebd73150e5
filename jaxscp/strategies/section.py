"""The `[strategies]` study section: every strategy flown through the same wind."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd

from jaxscp import registry
from jaxscp.closed_loop import Flight, Strategy, constant_wind, fly
from jaxscp.config import ConfigError, Scenario, ScpConfig
from jaxscp.lqr import tracking_gains
from jaxscp.registry import TRACKING_HORIZON, TRACKING_MARGIN
from jaxscp.scp import HalfSpace, ScpEngine
from jaxscp.simulate import substep_maps
from jaxscp.strategies.feedback import Lqr, OpenLoop
from jaxscp.strategies.replanning import RecedingScp, TrackingScp
from jaxscp.trajectory import Trajectory

log = logging.getLogger("jaxscp")

ROW_COLUMNS = (
    "strategy",
    "wind",
    "fuel",
    "fuel_integral",
    "node_violation",
    "min_clearance_node",
    "min_clearance_path",
    "collided",
    "terminal_error",
    "max_thrust",
    "saturated",
    "status",
)  # timings are not results: wall seconds per strategy go to manifest.json


@dataclass(frozen=True, kw_only=True)
class StrategiesConfig:
    """Which strategies to fly, the wind they meet, and their settings."""

    names: tuple[str, ...] = registry.names("strategies")
    wind: tuple[float, float, float] = (0.0, 1.0, 0.0)  # m/s (drift) or m/s^2 (force)
    n_substeps: int = 20  # simulator sub-steps per interval
    tracking_horizon: int = TRACKING_HORIZON  # intervals per tracking subproblem
    tracking_margin: float = TRACKING_MARGIN  # m, added to every radius by tracking_scp_margin
    wall_normal: tuple[float, float, float] = (0.0, 1.0, 0.0)  # soft wall normal . p <= offset
    wall_offset: float = 2.0  # m

    def __post_init__(self) -> None:
        registry.check_names(self.names, "strategies", "names")
        if self.n_substeps < 1:
            raise ConfigError(f"n_substeps: must be >= 1, got {self.n_substeps}")
        if self.tracking_horizon < 1:
            raise ConfigError(f"tracking_horizon: must be >= 1, got {self.tracking_horizon}")
        if not self.tracking_margin >= 0:
            raise ConfigError(f"tracking_margin: must be >= 0, got {self.tracking_margin}")
        if np.linalg.norm(self.wall_normal) == 0:
            raise ConfigError("wall_normal: must be non-zero")


CONFIG = StrategiesConfig


def validate(cfg: StrategiesConfig, scenario: Scenario, scp: ScpConfig | None = None) -> None:
    """Cross-checks before any work (`scp`, the study's SCP settings, as every section's
    `validate` takes them)."""
    if cfg.tracking_horizon > scenario.n_intervals:
        raise ConfigError(
            f"strategies.tracking_horizon: {cfg.tracking_horizon} exceeds the "
            f"{scenario.n_intervals} intervals of the scenario"
        )
    if "receding_scp_halfspace" in cfg.names:
        p0 = np.asarray(scenario.x_init[:3])
        if float(np.dot(cfg.wall_normal, p0)) > cfg.wall_offset:
            raise ConfigError(
                f"strategies.wall_offset: the wall {tuple(cfg.wall_normal)} . p <= "
                f"{cfg.wall_offset} excludes the start {tuple(p0)}"
            )


def build(name: str, ctx: Any, cfg: StrategiesConfig, gains: np.ndarray) -> Strategy:
    """The strategy called `name` (one of `registry.names("strategies")`) for the study in
    `ctx`."""
    nominal, engine = ctx.nominal, ctx.engine
    wall = HalfSpace(normal=cfg.wall_normal, offset=cfg.wall_offset)

    def tracking() -> TrackingScp:
        margin = cfg.tracking_margin if registry.STRATEGIES[name].margin else 0.0
        return TrackingScp(
            engine=engine, nominal=nominal, horizon=cfg.tracking_horizon, margin=margin, name=name
        )

    return {
        "open_loop": lambda: OpenLoop(nominal=nominal),
        "lqr": lambda: Lqr(nominal=nominal, gains=gains),
        "receding_scp": lambda: RecedingScp(engine=engine, nominal=nominal),
        "receding_scp_halfspace": lambda: RecedingScp(
            engine=engine, nominal=nominal, walls=(wall,), name="receding_scp_halfspace"
        ),
        "receding_scp_warc": lambda: RecedingScp(
            engine=engine, nominal=nominal, warc=True, name="receding_scp_warc"
        ),
        "tracking_scp": tracking,
        "tracking_scp_margin": tracking,
    }[name]()


def flight_row(name: str, wind_label: str, flight: Flight, scenario: Scenario) -> dict:
    m = flight.metrics(scenario).to_dict()
    return {
        "strategy": name,
        "wind": wind_label,
        **m,
        "saturated": flight.saturated,
        "status": flight.status,
    }


def fly_all(ctx: Any, cfg: StrategiesConfig, gains: np.ndarray) -> dict[str, Flight]:
    """The section's flights: the nominal in calm air, then every strategy through the wind
    (`ctx` carries the study, its nominal and the SCP engine)."""
    scenario = ctx.study.scenario
    maps = substep_maps(scenario, cfg.n_substeps)
    calm = constant_wind(scenario, np.zeros(3), cfg.n_substeps)
    wind = constant_wind(scenario, np.asarray(cfg.wind), cfg.n_substeps)
    flights = {"nominal": fly(OpenLoop(nominal=ctx.nominal), scenario, calm, maps)}
    for name in cfg.names:
        flights[name] = fly(build(name, ctx, cfg, gains), scenario, wind, maps)
    return flights


@dataclass(frozen=True, kw_only=True)
class Flown:
    """The flights `precompute` made, their figures, and the nominal they were flown about."""

    nominal: Trajectory | None  # None: the nominal did not converge
    flights: dict[str, Flight]
    figures: dict[str, bytes]  # file name -> PNG


def wind_label(cfg: StrategiesConfig, scenario: Scenario) -> str:
    """The section's wind as the tables and figures name it, e.g. '[0 1 0] drift'."""
    return "[" + " ".join(f"{w:g}" for w in cfg.wind) + f"] {scenario.wind_channel}"


def figures(
    scenario: Scenario, cfg: StrategiesConfig, flights: dict[str, Flight]
) -> dict[str, bytes]:
    """The section's figures (file name -> PNG): every path together, then each strategy's
    beside the nominal's."""
    from jaxscp.plotting import flights_figure

    label = wind_label(cfg, scenario)
    drawn = {}
    paths = {name: f.path for name, f in flights.items()}
    drawn["strategies_xy.png"] = flights_figure(scenario, paths, f"All strategies, wind {label}")
    for name in cfg.names:
        drawn[f"strategy_{name}.png"] = flights_figure(
            scenario,
            {"nominal (no wind)": flights["nominal"].path, name: flights[name].path},
            f"{name}, wind {label}",
            margin=cfg.tracking_margin if registry.STRATEGIES[name].margin else 0.0,
        )
    return drawn


def precompute(study: Any, cfg: StrategiesConfig) -> Flown:
    """The section's flights from the study alone: the nominal solved afresh (the same solve
    as the run's, in the same engine state), then `fly_all`. The study runs this in another
    process while it works on the other sections."""
    from jaxscp.planning import nominal_segment

    engine = ScpEngine(study.scenario, study.scp)
    result = engine.solve(nominal_segment(study.scenario))
    if not result.converged:  # the run's own nominal solve reports it
        return Flown(nominal=None, flights={}, figures={})
    ctx = SimpleNamespace(study=study, nominal=result.trajectory, engine=engine)
    flights = fly_all(ctx, cfg, tracking_gains(study.scenario, study.lqr))
    return Flown(
        nominal=result.trajectory, flights=flights, figures=figures(study.scenario, cfg, flights)
    )


def _same_nominal(a: Trajectory | None, b: Trajectory) -> bool:
    return a is not None and all(
        np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))) for f in "xut"
    )


def run(ctx: Any, cfg: StrategiesConfig) -> dict:
    scenario = ctx.study.scenario
    gains = tracking_gains(scenario, ctx.study.lqr)
    ctx.shared["lqr_gains"] = gains
    label = wind_label(cfg, scenario)

    flown = ctx.precomputed.get("strategies")
    if flown is not None and _same_nominal(flown.nominal, ctx.nominal):
        flights, drawn = flown.flights, flown.figures
    else:
        if flown is not None:
            log.warning("strategies: flights made in another process dropped (other nominal)")
        flights = fly_all(ctx, cfg, gains)
        drawn = figures(scenario, cfg, flights)
    folder = ctx.out_dir / "trajectories"
    folder.mkdir()
    rows = [flight_row("nominal", "none", flights["nominal"], scenario)]
    for name in cfg.names:
        flight = flights[name]
        rows.append(flight_row(name, label, flight, scenario))
        if flight.status != "ok":
            log.warning("%s: %s", name, flight.status)
        log.info(
            "%s: fuel %.2f, path clearance %.3f m, %.2f s",
            name,
            rows[-1]["fuel"],
            rows[-1]["min_clearance_path"],
            flight.wall_s,
        )
    for name, flight in flights.items():
        flight.to_dataframe().to_csv(folder / f"{name}.csv", index=False, float_format="%.12g")
        flight.path_dataframe().to_csv(
            folder / f"{name}_path.csv", index=False, float_format="%.12g"
        )
    table = pd.DataFrame(rows, columns=list(ROW_COLUMNS))
    table.to_csv(ctx.out_dir / "strategies.csv", index=False, float_format="%.6g")

    for file, png in drawn.items():
        (ctx.out_dir / "figures" / file).write_bytes(png)
    failures = {r["strategy"]: r["status"] for r in rows if r["status"] != "ok"}
    return {
        "wind": label,
        "wall_s_per_strategy": {name: f.wall_s for name, f in flights.items()},
        "failures": failures,
    }
