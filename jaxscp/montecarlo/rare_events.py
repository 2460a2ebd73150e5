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

The strategies that never failed in the Monte Carlo table (`is_only`, a list of cases: the
certified funnel's feedback with a `funnel_file`, the batched tracking strategies) get importance
sampling alone, per wind class and event (is_only.csv): `collision`, and for the funnel
`escape` (the state leaves the certified ellipsoid at a node after the start; score
1 + ESCAPE_TOL - max_k c_k eta_k' Q_k^-1 eta_k, the certificate's margin). The search stops
when its level stops falling (`patience`): a worst case the strategy holds. The final samples
come from a defensive mixture with share `defensive` of the nominal density, so every
likelihood ratio is at most 1 / defensive. Each row gives the estimate (0 without a failure),
the worst score the search found, and two upper bounds (`importance`): the exact one-sided
95 % bound Clopper-Pearson(k, n) / defensive, valid whatever the search did, and the
asymptotic CLT bound on P(score <= the search's last level), an event containing the failure
set (NaN where that event's effective sample size is below `MIN_EFFECTIVE`). A funnel row
says whether the certificate covers the class (`certificate_covers`): there an escape is
impossible by the certificate, whatever sampling says.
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

from jaxscp import registry
from jaxscp.config import ConfigError, Scenario, ScpConfig, wind_directions
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import importance, rollout, stats, stream
from jaxscp.montecarlo.section import certificate_covers, named_key
from jaxscp.montecarlo.tracking import make_plans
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


def _check_classes(classes: tuple[str, ...], field: str) -> None:
    for c in classes:
        if c not in WIND_CLASSES:
            raise ConfigError(
                f"{field}: unknown wind class {c!r} (known: {', '.join(WIND_CLASSES)})"
            )
    if len(set(classes)) != len(classes):
        raise ConfigError(f"{field}: names must be unique")


TRACKING_STRATEGIES = registry.names(montecarlo="batched")  # jaxscp.registry
IS_ONLY_STRATEGIES = ("funnel", *TRACKING_STRATEGIES)


@dataclass(frozen=True, kw_only=True)
class IsOnlyCase:
    """A strategy too safe for brute force: importance sampling alone, per class and event."""

    strategy: str  # "funnel" (the funnel_file's feedback) or a batched tracking strategy
    wind_classes: tuple[str, ...]
    events: tuple[str, ...] = ("collision",)  # importance.EVENTS; "escape" for the funnel only
    samples: int = 10000  # final samples per class and event
    population: int = 10000  # cross-entropy samples per stage (tracking: its batch too)
    stages: int = 20  # at most this many cross-entropy stages
    defensive: float = 0.5  # share of the nominal density in the final samples' mixture

    def __post_init__(self) -> None:
        if self.strategy not in IS_ONLY_STRATEGIES:
            known = ", ".join(IS_ONLY_STRATEGIES)
            raise ConfigError(f"strategy: unknown {self.strategy!r} (known: {known})")
        if not self.wind_classes:
            raise ConfigError("wind_classes: must name at least one class")
        _check_classes(self.wind_classes, "wind_classes")
        if not self.events or len(set(self.events)) != len(self.events):
            raise ConfigError("events: must name at least one event, each once")
        for e in self.events:
            if e not in importance.EVENTS:
                raise ConfigError(f"events: unknown {e!r} (known: {', '.join(importance.EVENTS)})")
            if e == "escape" and self.strategy != "funnel":
                raise ConfigError("events: 'escape' needs a funnel (strategy 'funnel')")
        for name in ("samples", "stages"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.population < 10:
            raise ConfigError(f"population: must be >= 10, got {self.population}")
        if not 0 < self.defensive < 1:
            raise ConfigError(f"defensive: must lie in (0, 1), got {self.defensive}")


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
    defensive: float = 0.1  # share of the nominal density in the final samples' mixture
    patience: int = 3  # the search stops after this many stages without progress (0: never)
    funnel_file: str | None = None  # funnel.npz: the funnel strategy of the is_only cases
    tracking_horizon: int = 2  # intervals per tracking subproblem (as [montecarlo])
    tracking_margin: float = 1.0  # m, added to every radius by tracking_scp_margin
    is_only: tuple[IsOnlyCase, ...] = ()  # importance sampling alone (is_only.csv)

    def __post_init__(self) -> None:
        for name in ("n_substeps", "brute_force_samples", "chunk_size", "is_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"rare_events.{name}: must be >= 1, got {getattr(self, name)}")
        if self.population < 10:
            raise ConfigError(f"rare_events.population: must be >= 10, got {self.population}")
        if self.stages < 1:
            raise ConfigError(f"rare_events.stages: must be >= 1, got {self.stages}")
        if self.patience < 0:
            raise ConfigError(f"rare_events.patience: must be >= 0, got {self.patience}")
        if not 0 <= self.defensive < 1:
            raise ConfigError(f"rare_events.defensive: must lie in [0, 1), got {self.defensive}")
        if not self.tracking_horizon >= 1:
            raise ConfigError("rare_events.tracking_horizon: must be >= 1")
        if not 0 <= self.tracking_margin < math.inf:
            raise ConfigError("rare_events.tracking_margin: must be finite and >= 0")
        for i, case in enumerate(self.is_only):
            if case.strategy == "funnel" and self.funnel_file is None:
                raise ConfigError(f"rare_events.is_only[{i}].strategy: 'funnel' needs funnel_file")
        if not 0 < self.elite_fraction < 1:
            raise ConfigError("rare_events.elite_fraction: must lie in (0, 1)")
        if self.strategy not in rollout.POLICIES or self.strategy == "funnel":
            known = ", ".join(p for p in rollout.POLICIES if p != "funnel")
            raise ConfigError(f"rare_events.strategy: unknown {self.strategy!r} (known: {known})")
        if not self.wind_classes:
            raise ConfigError("rare_events.wind_classes: must name at least one class")
        _check_classes(self.wind_classes, "rare_events.wind_classes")
        _ = self.directions  # parses and checks `wind_axes`
        if not 0 <= self.extreme_fraction <= 1:
            raise ConfigError("rare_events.extreme_fraction: must lie in [0, 1]")
        if not (0 <= self.w_max < math.inf):
            raise ConfigError(f"rare_events.w_max: must be finite and >= 0, got {self.w_max}")
        if not (0 <= self.nominal_margin < math.inf):
            raise ConfigError("rare_events.nominal_margin: must be finite and >= 0")

    directions = wind_directions("wind_axes")


CONFIG = RareEventsConfig


def validate(cfg: RareEventsConfig, scenario: Scenario, scp: ScpConfig | None = None) -> None:
    """Cross-checks against the scenario before any work (`scp`, the study's SCP settings, as
    every section's `validate` takes them)."""
    if not jax.config.jax_enable_x64:
        raise ConfigError("rare_events: needs jax_enable_x64 (float64, set by the CLI)")
    if cfg.funnel_file is not None:
        rollout.load_funnel(Path(cfg.funnel_file), scenario, "rare_events.funnel_file")
    tracking = any(case.strategy in TRACKING_STRATEGIES for case in cfg.is_only)
    if tracking and not cfg.tracking_horizon <= scenario.n_intervals:
        raise ConfigError(
            f"rare_events.tracking_horizon: must be <= the scenario's {scenario.n_intervals} "
            f"intervals, got {cfg.tracking_horizon}"
        )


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


def _estimate(cfg, failure, key) -> importance.Estimate:
    """The validation's estimate: the study's population, stages and defensive share."""
    return importance.estimate(
        failure.score,
        failure.dimension,
        key,
        cfg.is_samples,
        cfg.population,
        cfg.elite_fraction,
        cfg.stages,
        cfg.chunk_size,
        defensive=cfg.defensive,
        patience=cfg.patience,
    )


IS_ONLY_COLUMNS = (
    "strategy",
    "wind_class",
    "event",
    "w_max",
    "certificate_covers",
    "is_estimate",
    "is_clt95_low",
    "is_clt95_high",
    "is_failures",
    "is_effective_failures",
    "is_samples",
    "is_search_samples",
    "is_stages",
    "is_stalled",
    "is_worst_score",
    "is_last_level",
    "is_level_effective_samples",
    "is_level_bound",
    "is_defensive",
    "is_mixture_cp95_one_sided_high",
    "is_s",
)


def _is_only_row(cfg, case, wind_class, event, covers, est, seconds) -> dict[str, Any]:
    bound = est.level_bound
    if est.level_effective_samples < MIN_EFFECTIVE:
        log.warning(
            "rare_events: %s, %s, %s: the level event's effective sample size is %.3g (< %g): "
            "no level bound reported",
            case.strategy,
            wind_class,
            event,
            est.level_effective_samples,
            MIN_EFFECTIVE,
        )
        bound = math.nan
    return dict(
        strategy=case.strategy,
        wind_class=wind_class,
        event=event,
        w_max=cfg.w_max,
        certificate_covers=covers,
        is_estimate=est.probability,
        is_clt95_low=est.ci95_low,
        is_clt95_high=est.ci95_high,
        is_failures=est.failures,
        is_effective_failures=est.effective_failures,
        is_samples=est.samples,
        is_search_samples=est.search_samples,
        is_stages=est.stages,
        is_stalled=est.stalled,
        is_worst_score=est.worst_score,
        is_last_level=est.levels[-1],
        is_level_effective_samples=est.level_effective_samples,
        is_level_bound=bound,
        is_defensive=est.defensive,
        is_mixture_cp95_one_sided_high=est.mixture_bound,
        is_s=seconds,
    )


def _is_only(ctx, cfg, plant, spec, source) -> list[dict[str, Any]]:
    """The is_only cases' rows: one per case, wind class and event."""
    scenario = ctx.study.scenario
    funnel = source.funnel
    rows = []
    for case in cfg.is_only:
        if case.strategy == "funnel":
            ref = rollout.reference(scenario, funnel.x_nom, funnel.u_nom, funnel=funnel)
            policy = rollout.POLICIES["funnel"](source, jnp.float64)
        else:
            plan = make_plans(
                scenario,
                ctx.study.scp,
                ctx.nominal,
                (case.strategy,),
                cfg.tracking_horizon,
                cfg.tracking_margin,
                cfg.n_substeps,
            )[case.strategy]
        for wind_class in case.wind_classes:
            for event in case.events:
                if case.strategy == "funnel":
                    failure = importance.Failure(plant, ref, policy, wind_class, spec, event)
                    covers = certificate_covers(
                        funnel, scenario.wind_channel, wind_class, cfg.w_max
                    )
                else:
                    failure = importance.TrackingFailure(
                        scenario, plan, wind_class, spec, case.population
                    )
                    covers = None
                key = named_key(cfg.seed, "importance", case.strategy, wind_class, event)
                t0 = time.perf_counter()
                est = importance.estimate(
                    failure.score,
                    failure.dimension,
                    key,
                    case.samples,
                    case.population,
                    cfg.elite_fraction,
                    case.stages,
                    case.population,
                    defensive=case.defensive,
                    patience=cfg.patience,
                )
                seconds = time.perf_counter() - t0
                rows.append(_is_only_row(cfg, case, wind_class, event, covers, est, seconds))
                log.info(
                    "rare_events: %s, %s, %s: importance %.3g (%d failures in %d + %d samples, "
                    "%d stages%s), worst score %.4g, exact bound %.3g, level bound %.3g, %.3g s",
                    case.strategy,
                    wind_class,
                    event,
                    est.probability,
                    est.failures,
                    est.samples,
                    est.search_samples,
                    est.stages,
                    ", stalled" if est.stalled else "",
                    est.worst_score,
                    est.mixture_bound,
                    rows[-1]["is_level_bound"],
                    seconds,
                )
    return rows


def run(ctx, cfg: RareEventsConfig) -> dict[str, Any]:
    """Write validation.csv and summary.csv (and is_only.csv with a funnel); return manifest
    entries."""
    scenario = ctx.study.scenario
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.directions.indices)
    spec = WindSpec.along(
        cfg.directions,
        scenario,
        w_max=cfg.w_max,
        n_substeps=cfg.n_substeps,
        extreme_fraction=cfg.extreme_fraction,
    )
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
    rows, summaries = [], []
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
        est = _estimate(cfg, failure, key)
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
    is_only = _is_only(ctx, cfg, plant, spec, source)
    pd.DataFrame(rows, columns=list(VALIDATION_COLUMNS)).to_csv(
        ctx.out_dir / "validation.csv", index=False, float_format="%.6g"
    )
    stats.summary_table(summaries).assign(fuel_std=[s["fuel_std"] for s in summaries]).to_csv(
        ctx.out_dir / "summary.csv", index=False, float_format="%.6g"
    )
    if is_only:
        pd.DataFrame(is_only, columns=list(IS_ONLY_COLUMNS)).to_csv(
            ctx.out_dir / "is_only.csv", index=False, float_format="%.6g"
        )
    return {
        "nominal_margin_m": cfg.nominal_margin,
        "nominal_node_clearance_m": clear_nom,
        "streamed_samples_per_s": streamed_rate,
        "binning": dataclasses.asdict(stream.BINNING),
        "interval_brute_force": "two-sided 95 % Clopper-Pearson",
        "interval_importance": "asymptotic 95 % CLT interval on the weighted mean (bounded "
        "likelihood ratios, final samples independent of the search)",
        "bound_mixture": "exact one-sided 95 %: Clopper-Pearson upper bound of the failures "
        "among the final samples, over the defensive share (likelihood ratio <= 1 / share)",
        "bound_level": "asymptotic: CLT upper end of P(score <= the search's last level), an "
        "event containing the failure set",
    }
