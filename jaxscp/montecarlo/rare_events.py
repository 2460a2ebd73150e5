"""The `[rare_events]` study section: importance sampling checked against streamed brute force.

A linear-feedback strategy (`rollout.POLICIES`) flies about a nominal planned with every
radius grown by `nominal_margin` (collisions count against the true radii), so that it
collides rarely. For each wind class the section streams `brute_force_samples` samples
(`montecarlo.stream`: exact collision verdicts, the two-sided 95 % Clopper-Pearson interval)
and estimates the same probability by cross-entropy importance sampling
(`montecarlo.importance`: CLT interval on the weighted mean, its effective failures), and
writes validation.csv: both estimates with their intervals, whether each lies in the other's
interval, and the variance-reduction factor (brute-force samples needed for the importance
estimate's relative error, over its final samples and over all its samples, search included).
The brute-force summary (the Monte Carlo summary's columns) goes to summary.csv.

With a `funnel_file`, the funnel's feedback also flies about its own nominal through every
class of `funnel_wind_classes`, its collision probability estimated by importance sampling
alone (is_only.csv): where no sample fails the estimate is 0 with no interval, and
`is_level_bound` bounds the probability from above by that of the lowest clearance level the
search reached (`importance.estimate`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp.config import ConfigError, Scenario, axis_indices, check_wind_axes
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import importance, rollout, stats, stream
from jaxscp.montecarlo.section import named_key
from jaxscp.wind import WIND_CLASSES, WindSpec, sample_wind

log = logging.getLogger("jaxscp")

VALIDATION_COLUMNS = (
    "strategy",
    "wind_class",
    "w_max",
    "nominal_margin",
    "bf_samples",
    "bf_collisions",
    "bf_rate",
    "bf_cp95_two_sided_low",
    "bf_cp95_two_sided_high",
    "bf_relative_error",
    "is_estimate",
    "is_clt95_low",
    "is_clt95_high",
    "is_relative_error",
    "is_samples",
    "is_search_samples",
    "is_failures",
    "is_effective_failures",
    "is_stages",
    "is_in_bf_interval",
    "bf_in_is_interval",
    "variance_reduction",
    "variance_reduction_with_search",
    "bf_s",
    "is_s",
)


@dataclass(frozen=True, kw_only=True)
class RareEventsConfig:
    """A rare-collision case: brute force and importance sampling on the same probability."""

    strategy: str = "lqr"  # linear-feedback strategy flown (rollout.POLICIES, not funnel)
    wind_classes: tuple[str, ...] = ("piecewise_interval",)
    w_max: float = 1.0  # m/s (drift) or m/s^2 (force), bound on ||w(t)||_2
    wind_axes: str = "y"  # axes the wind may blow along
    extreme_fraction: float = 0.5  # share of samples with amplitude on the bound
    n_substeps: int = 20  # sub-steps per interval (wind and clearance resolution)
    nominal_margin: float = 0.77  # m, added to every radius when planning the nominal flown
    seed: int = 0  # brute-force winds as the [montecarlo] section keys them; IS keys too
    brute_force_samples: int = 10_000_000  # per wind class, streamed in bounded memory
    chunk_size: int = 10000  # samples per jitted batch
    is_samples: int = 10000  # importance sampling: final-stage samples per wind class
    population: int = 10000  # cross-entropy samples per stage
    elite_fraction: float = 0.1  # cross-entropy elite share per stage
    stages: int = 20  # at most this many cross-entropy stages
    funnel_file: str | None = None  # funnel.npz: also IS estimates of the funnel's collisions
    funnel_wind_classes: tuple[str, ...] = ()  # the funnel rows' classes (empty: wind_classes)
    funnel_stages: int = 8  # at most this many cross-entropy stages for the funnel

    def __post_init__(self) -> None:
        for name in ("n_substeps", "brute_force_samples", "chunk_size", "is_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"rare_events.{name}: must be >= 1, got {getattr(self, name)}")
        if self.population < 10:
            raise ConfigError(f"rare_events.population: must be >= 10, got {self.population}")
        for name in ("stages", "funnel_stages"):
            if getattr(self, name) < 1:
                raise ConfigError(f"rare_events.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0 < self.elite_fraction < 1:
            raise ConfigError("rare_events.elite_fraction: must lie in (0, 1)")
        if self.strategy not in rollout.POLICIES or self.strategy == "funnel":
            known = ", ".join(p for p in rollout.POLICIES if p != "funnel")
            raise ConfigError(f"rare_events.strategy: unknown {self.strategy!r} (known: {known})")
        if not self.wind_classes:
            raise ConfigError("rare_events.wind_classes: must name at least one class")
        for name in ("wind_classes", "funnel_wind_classes"):
            classes = getattr(self, name)
            for c in classes:
                if c not in WIND_CLASSES:
                    raise ConfigError(
                        f"rare_events.{name}: unknown wind class {c!r} "
                        f"(known: {', '.join(WIND_CLASSES)})"
                    )
            if len(set(classes)) != len(classes):
                raise ConfigError(f"rare_events.{name}: names must be unique")
        check_wind_axes(self.wind_axes)
        if not 0 <= self.extreme_fraction <= 1:
            raise ConfigError("rare_events.extreme_fraction: must lie in [0, 1]")
        if not (0 <= self.w_max < math.inf):
            raise ConfigError(f"rare_events.w_max: must be finite and >= 0, got {self.w_max}")
        if not (0 <= self.nominal_margin < math.inf):
            raise ConfigError("rare_events.nominal_margin: must be finite and >= 0")

    def wind_spec(self, scenario: Scenario) -> WindSpec:
        return WindSpec(
            w_max=self.w_max,
            axes=axis_indices(self.wind_axes),
            n_intervals=scenario.n_intervals,
            n_substeps=self.n_substeps,
            dt=scenario.dt,
            extreme_fraction=self.extreme_fraction,
        )


CONFIG = RareEventsConfig


def validate(cfg: RareEventsConfig, scenario: Scenario) -> None:
    """Cross-checks against the scenario before any work."""
    if not jax.config.jax_enable_x64:
        raise ConfigError("rare_events: needs jax_enable_x64 (float64, set by the CLI)")
    if cfg.funnel_file is not None:
        rollout.load_funnel(Path(cfg.funnel_file), scenario, "rare_events.funnel_file")


def _margin_nominal(ctx, cfg: RareEventsConfig) -> tuple[np.ndarray, np.ndarray]:
    """The nominal planned with radii + nominal_margin, re-propagated exactly (x, u)."""
    from jaxscp.funnel.synthesis import propagate_nominal
    from jaxscp.planning import nominal_segment
    from jaxscp.study import StudyFailed, obstacle_hint

    scenario = ctx.study.scenario
    if cfg.nominal_margin == 0:
        u = np.asarray(ctx.nominal.u, float)
    else:
        segment = dataclasses.replace(nominal_segment(scenario), radius_margin=cfg.nominal_margin)
        result = ctx.engine.solve(segment)
        if not result.converged:
            hint = obstacle_hint(scenario, cfg.nominal_margin + ctx.study.scp.clearance_buffer)
            raise StudyFailed(
                f"rare_events: margin nominal SCP (radii + {cfg.nominal_margin:g} m): "
                f"{result.message}{hint}"
            )
        u = np.asarray(result.trajectory.u, float)
    return propagate_nominal(scenario, np.array(scenario.x_init), u), u


def _validation_row(cfg, wind_class, k, n, est, bf_s, is_s) -> dict[str, Any]:
    low, high = stats.clopper_pearson(k, n)
    rate = k / n
    vr, vr_all = importance.variance_reduction(est, rate if k else None)
    return dict(
        strategy=cfg.strategy,
        wind_class=wind_class,
        w_max=cfg.w_max,
        nominal_margin=cfg.nominal_margin,
        bf_samples=n,
        bf_collisions=k,
        bf_rate=rate,
        bf_cp95_two_sided_low=low,
        bf_cp95_two_sided_high=high,
        bf_relative_error=math.sqrt((1 - rate) / (rate * n)) if k else math.inf,
        is_estimate=est.probability,
        is_clt95_low=est.ci95_low,
        is_clt95_high=est.ci95_high,
        is_relative_error=est.relative_error,
        is_samples=est.samples,
        is_search_samples=est.search_samples,
        is_failures=est.failures,
        is_effective_failures=est.effective_failures,
        is_stages=est.stages,
        is_in_bf_interval=bool(low <= est.probability <= high),
        bf_in_is_interval=bool(est.ci95_low <= rate <= est.ci95_high),
        variance_reduction=vr,
        variance_reduction_with_search=vr_all,
        bf_s=bf_s,
        is_s=is_s,
    )


# A level bound is reported when its event's effective sample size is at least this.
MIN_EFFECTIVE = 100.0


def _estimate(cfg, failure: importance.Failure, key, stages: int) -> importance.Estimate:
    return importance.estimate(
        failure.score,
        failure.dimension,
        key,
        cfg.is_samples,
        cfg.population,
        cfg.elite_fraction,
        stages,
        cfg.chunk_size,
    )


def run(ctx, cfg: RareEventsConfig) -> dict[str, Any]:
    """Write validation.csv and summary.csv (and is_only.csv with a funnel); return manifest
    entries."""
    scenario = ctx.study.scenario
    axes = axis_indices(cfg.wind_axes)
    plant = rollout.make_plant(scenario, cfg.n_substeps, axes)
    spec = cfg.wind_spec(scenario)
    x_nom, u_nom = _margin_nominal(ctx, cfg)
    clear_nom = float(
        np.min(np.linalg.norm(x_nom[:, None, :3] - scenario.centers, axis=-1) - scenario.radii)
    )
    log.info(
        "rare_events: nominal planned with radii + %.3g m, node clearance %.4g m",
        cfg.nominal_margin,
        clear_nom,
    )
    funnel = None
    if cfg.funnel_file is not None:
        funnel = rollout.load_funnel(Path(cfg.funnel_file), scenario, "rare_events.funnel_file")
    source = rollout.PolicySource(
        scenario=scenario, lqr_gains=tracking_gains(scenario, ctx.study.lqr), funnel=funnel
    )
    ref = rollout.reference(scenario, x_nom, u_nom)
    policy = rollout.POLICIES[cfg.strategy](source, jnp.float64)
    rows, summaries, is_only = [], [], []
    streamed_rate = []
    for wind_class in cfg.wind_classes:
        key = named_key(cfg.seed, "wind", wind_class)  # the [montecarlo] section's winds

        def batch(idx, key=key, wind_class=wind_class):
            wind = sample_wind(key, jnp.asarray(idx), wind_class, spec)
            return wind, jnp.zeros((len(idx), 6))

        t0 = time.perf_counter()
        brute = stream.stream(
            plant,
            {cfg.strategy: (ref, policy, False)},
            batch,
            cfg.brute_force_samples,
            cfg.chunk_size,
            progress=ctx.options.progress,
            label=f"rare_events brute force {wind_class}",
        )[cfg.strategy]
        bf_s = time.perf_counter() - t0
        streamed_rate.append(cfg.brute_force_samples / bf_s)
        summaries.append(
            stream.finalise(
                brute.summary,
                cfg.strategy,
                wind_class,
                scenario.wind_channel,
                cfg.w_max,
                False,
                brute.clearance_min,
            )
        )
        t0 = time.perf_counter()
        failure = importance.Failure(plant, ref, policy, wind_class, spec)
        key = named_key(cfg.seed, "importance", cfg.strategy, wind_class)
        est = _estimate(cfg, failure, key, cfg.stages)
        is_s = time.perf_counter() - t0
        k, n = int(brute.summary.collisions), cfg.brute_force_samples
        row = _validation_row(cfg, wind_class, k, n, est, bf_s, is_s)
        rows.append(row)
        log.info(
            "rare_events: %s, %s: brute force %d / %d = %.3g [%.3g, %.3g] in %.3g s; "
            "importance %.3g [%.3g, %.3g] (%d + %d samples, %.3g effective failures) in %.3g "
            "s; variance reduction %.3g (%.3g with the search)",
            cfg.strategy,
            wind_class,
            k,
            n,
            row["bf_rate"],
            row["bf_cp95_two_sided_low"],
            row["bf_cp95_two_sided_high"],
            bf_s,
            est.probability,
            est.ci95_low,
            est.ci95_high,
            est.samples,
            est.search_samples,
            est.effective_failures,
            is_s,
            row["variance_reduction"],
            row["variance_reduction_with_search"],
        )
    if funnel is not None:
        f_ref = rollout.reference(scenario, funnel.x_nom, funnel.u_nom)
        f_policy = rollout.POLICIES["funnel"](source, jnp.float64)
        for wind_class in cfg.funnel_wind_classes or cfg.wind_classes:
            failure = importance.Failure(plant, f_ref, f_policy, wind_class, spec)
            key = named_key(cfg.seed, "importance", "funnel", wind_class)
            est = _estimate(cfg, failure, key, cfg.funnel_stages)
            bound = est.level_bound
            if est.level_effective_samples < MIN_EFFECTIVE:
                log.warning(
                    "rare_events: funnel, %s: the level event's effective sample size is %.3g "
                    "(< %g): no bound reported",
                    wind_class,
                    est.level_effective_samples,
                    MIN_EFFECTIVE,
                )
                bound = math.nan
            is_only.append(
                dict(
                    strategy="funnel",
                    wind_class=wind_class,
                    w_max=cfg.w_max,
                    is_estimate=est.probability,
                    is_clt95_low=est.ci95_low,
                    is_clt95_high=est.ci95_high,
                    is_failures=est.failures,
                    is_effective_failures=est.effective_failures,
                    is_samples=est.samples,
                    is_search_samples=est.search_samples,
                    is_last_level=est.levels[-1],
                    is_level_effective_samples=est.level_effective_samples,
                    is_level_bound=bound,
                )
            )
    pd.DataFrame(rows, columns=list(VALIDATION_COLUMNS)).to_csv(
        ctx.out_dir / "validation.csv", index=False, float_format="%.6g"
    )
    stats.summary_table(summaries).assign(fuel_std=[s["fuel_std"] for s in summaries]).to_csv(
        ctx.out_dir / "summary.csv", index=False, float_format="%.6g"
    )
    if is_only:
        pd.DataFrame(is_only).to_csv(ctx.out_dir / "is_only.csv", index=False, float_format="%.6g")
    return {
        "nominal_margin_m": cfg.nominal_margin,
        "nominal_node_clearance_m": clear_nom,
        "streamed_samples_per_s": streamed_rate,
        "binning": dataclasses.asdict(stream.BINNING),
        "interval_brute_force": "two-sided 95 % Clopper-Pearson",
        "interval_importance": "asymptotic 95 % CLT interval on the weighted mean (bounded "
        "likelihood ratios, final samples independent of the search)",
    }
