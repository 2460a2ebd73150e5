"""The `[montecarlo]` study section: every vmapped strategy through the same sampled winds.

The strategies are those of `jaxscp.registry` that the Monte Carlo flies, each as its entry
says. The linear-feedback policies (`policy`: open_loop, lqr, funnel) fly all `samples` of each
wind class; the batched-solver strategies (`batched`: `tracking_scp` and `tracking_scp_margin`,
`montecarlo.tracking`) fly the first `tracking_samples` of the same batch. Their rows carry the
solver columns `solver_flagged` (samples with a node whose solve was infeasible or unconverged)
and `solver_flagged_nodes`; those columns are in the summary whenever a tracking strategy is,
and empty for the strategies without a solver. There is no gradient through the ADMM
iterations, so the tracking strategies' adversarial column comes from a cross-entropy search
over wind profiles (`montecarlo.falsify`, `falsify_population` x `falsify_iterations` flights),
reported in the manifest beside random sampling with the same number of flights.

The `executor` strategies `receding_scp`, `receding_scp_halfspace` (wall
`receding_wall_normal . p <= receding_wall_offset`) and `receding_scp_warc`
(`montecarlo.receding`: the SCP re-solved at every node) fly the first `receding_samples` of the
same batch, with cvxpy through an executor (`receding_backend = "cvxpy"`: a local pool of
`workers` processes, or the `dask.distributed` scheduler that `scheduler` (or `jaxscp run
--scheduler`) names, connected before the study does any work, `prepare`) or with the batched
JAX solver (`"batched"`). Their rows carry the same solver columns (present whenever a tracking
or receding strategy is). With the batched solver their adversarial column comes from the same
cross-entropy search (`receding_falsify_population` x `receding_falsify_iterations` flights);
through cvxpy they have none. The executor changes how fast, never what: the table is the same
whichever executor flew the samples.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import zlib
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp import registry
from jaxscp.config import W_MAX_LIMIT, ConfigError, Scenario, axis_indices, check_wind_axes
from jaxscp.executor import check_address, open_executor
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import adversarial, compare, receding, rollout, stats, tracking
from jaxscp.obstacles import Sphere
from jaxscp.registry import TRACKING_HORIZON, TRACKING_MARGIN
from jaxscp.scp import HalfSpace
from jaxscp.wind import PER_INTERVAL, WIND_CLASSES, WindSpec, sample_wind

log = logging.getLogger("jaxscp")


@dataclass(frozen=True, kw_only=True)
class MonteCarloConfig:
    """Samples, wind and strategies of a Monte Carlo evaluation."""

    strategies: tuple[str, ...] = ("open_loop", "lqr")  # of jaxscp.registry, in this order
    wind_classes: tuple[str, ...] = ("constant", "piecewise_interval", "bang_bang")
    samples: int = 1000  # per strategy and wind class
    w_max: float = 1.0  # m/s (drift) or m/s^2 (force), bound on ||w(t)||_2
    wind_axes: str = "xyz"  # axes the wind may blow along, e.g. "y"
    extreme_fraction: float = 0.5  # share of samples with amplitude on the bound
    n_substeps: int = 20  # sub-steps per interval (wind and clearance resolution)
    seed: int = 0
    dtype: Literal["float64", "float32"] = "float64"
    chunk_size: int = 10000  # samples per jitted batch (about the fastest on 2 CPU cores)
    funnel_file: str | None = None  # funnel.npz path (relative to the working directory)
    funnel_samples: int = 10000  # funnel-check samples per wind class, starts in E_0
    boundary_fraction: float = 0.8  # share of funnel-check starts on the boundary of E_0
    adversarial_starts: int = 64  # gradient-ascent starts per strategy
    adversarial_steps: int = 40  # gradient steps per start
    falsify_population: int = 128  # tracking strategies: winds per cross-entropy iteration
    falsify_iterations: int = 15  # cross-entropy iterations (0: no search)
    figure_samples: int = 40  # flights drawn per strategy
    tracking_horizon: int = TRACKING_HORIZON  # intervals per tracking subproblem (tracking_scp*)
    tracking_margin: float = TRACKING_MARGIN  # m, added to every radius by tracking_scp_margin
    tracking_samples: int = 1000  # per wind class: the first of the same `samples`
    receding_samples: int = 100  # per wind class (receding_scp): the first of the same `samples`
    scheduler: str = ""  # dask.distributed scheduler for receding_scp, tcp://HOST:PORT; "": local
    workers: int = 0  # local pool processes for receding_scp; 0: one per CPU core
    receding_backend: Literal["cvxpy", "batched"] = "cvxpy"  # receding: executor or batched JAX
    receding_wall_normal: tuple[float, float, float] = (0.0, 1.0, 0.0)  # receding_scp_halfspace
    receding_wall_offset: float = 2.0  # m, its wall normal . p <= offset
    receding_falsify_population: int = 16  # receding (batched backend): cross-entropy winds
    receding_falsify_iterations: int = 4  # per iteration, and iterations (0: no search)

    def __post_init__(self) -> None:
        for name in (
            "samples",
            "n_substeps",
            "chunk_size",
            "funnel_samples",
            "tracking_horizon",
            "tracking_samples",
            "receding_samples",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in (
            "adversarial_starts",
            "adversarial_steps",
            "figure_samples",
            "workers",
            "falsify_population",
            "falsify_iterations",
            "receding_falsify_population",
            "receding_falsify_iterations",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.w_max <= W_MAX_LIMIT:
            raise ConfigError(
                f"w_max: must lie in [0, {W_MAX_LIMIT:g}] (m/s or m/s^2), got {self.w_max}"
            )
        if not 0 <= self.tracking_margin < float("inf"):
            raise ConfigError(
                f"tracking_margin: must be finite and >= 0, got {self.tracking_margin}"
            )
        if not self.strategies:
            raise ConfigError("strategies: must name at least one strategy")
        registry.check_names(self.strategies, "montecarlo", "strategies")
        if self.tracking_strategies and self.tracking_samples > self.samples:
            raise ConfigError(
                f"tracking_samples: must be <= samples ({self.samples}), got "
                f"{self.tracking_samples} (tracking flies the first of the same samples)"
            )
        if self.receding_strategies and self.receding_samples > self.samples:
            raise ConfigError(
                f"receding_samples: must be <= samples ({self.samples}), got "
                f"{self.receding_samples} (receding flies the first of the same samples)"
            )
        if self.scheduler:
            check_address(self.scheduler)
        if np.linalg.norm(self.receding_wall_normal) == 0:
            raise ConfigError("receding_wall_normal: must be non-zero")
        if not self.wind_classes:
            raise ConfigError("wind_classes: must name at least one class")
        for c in self.wind_classes:
            if c not in WIND_CLASSES:
                raise ConfigError(
                    f"wind_classes: unknown wind class {c!r} (known: {', '.join(WIND_CLASSES)})"
                )
        if len(set(self.wind_classes)) != len(self.wind_classes):
            raise ConfigError("wind_classes: names must be unique")
        check_wind_axes(self.wind_axes)
        for name in ("extreme_fraction", "boundary_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name}: must lie in [0, 1]")

    @property
    def tracking_strategies(self) -> tuple[str, ...]:
        """The batched-solver strategies among `strategies`."""
        return self._flown_as("batched")

    @property
    def receding_strategies(self) -> tuple[str, ...]:
        """The receding-horizon strategies among `strategies` (the executor or batched)."""
        return self._flown_as("executor")

    @property
    def executor_strategies(self) -> tuple[str, ...]:
        """The strategies that run through the executor (cvxpy per node)."""
        return self.receding_strategies if self.receding_backend == "cvxpy" else ()

    @property
    def linear_strategies(self) -> tuple[str, ...]:
        """The linear-feedback strategies (vmapped policies) among `strategies`."""
        return self._flown_as("policy")

    def _flown_as(self, how: registry.MonteCarloPath) -> tuple[str, ...]:
        return tuple(s for s in self.strategies if registry.STRATEGIES[s].montecarlo == how)

    @property
    def axes(self) -> tuple[int, ...]:
        return axis_indices(self.wind_axes)

    @property
    def array_dtype(self) -> Any:
        """The JAX dtype of `dtype`."""
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    def wind_spec(self, scenario: Scenario) -> WindSpec:
        return WindSpec(
            w_max=self.w_max,
            axes=self.axes,
            n_intervals=scenario.n_intervals,
            n_substeps=self.n_substeps,
            dt=scenario.dt,
            extreme_fraction=self.extreme_fraction,
        )


CONFIG = MonteCarloConfig


def named_key(seed: int, *names: str) -> jax.Array:
    """A PRNG key derived from the seed and names alone (CRC-32 of each name folded in), so a
    stream does not move when another class or strategy is added to a study."""
    key = jax.random.key(seed)
    for name in names:
        key = jax.random.fold_in(key, zlib.crc32(name.encode()))
    return key


def class_key(cfg: MonteCarloConfig, wind_class: str) -> jax.Array:
    """The key of a wind class's samples: sample i is drawn from fold_in(class_key, i), so every
    strategy (and every run with the same seed) meets the same winds, whatever other classes
    the study has."""
    return named_key(cfg.seed, "wind", wind_class)


def certificate_covers(funnel: rollout.Funnel, channel: str, wind_class: str, w_max: float) -> bool:
    """Whether the funnel's certificate speaks of `wind_class` winds bounded by `w_max`: a
    'varying' certificate covers every class, and so does one in the drift channel (there the
    displacement is the wind's integral, the same set either way); a 'zoh' certificate in the
    force channel covers only the classes held over whole intervals."""
    if w_max > funnel.w_max * (1 + 1e-12):
        return False
    return funnel.wind_class == "varying" or channel == "drift" or wind_class in PER_INTERVAL


# Bytes held per sample, strategy and wind class until the summary is written: the per-sample
# metrics (about 15 eight-byte columns) and their copy into the table.
BYTES_PER_SAMPLE = 240


def memory_estimate(cfg: MonteCarloConfig) -> int:
    """Bytes of per-sample results the section holds at its peak (an estimate)."""
    rows = len(cfg.strategies) + ("funnel" in cfg.strategies)  # + the funnel check
    return BYTES_PER_SAMPLE * max(cfg.samples, cfg.funnel_samples) * len(cfg.wind_classes) * rows


def physical_memory() -> int | None:
    """This machine's memory in bytes, where the OS says."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def validate(cfg: MonteCarloConfig, scenario: Scenario) -> None:
    """Cross-checks against the scenario and this machine before any work."""
    need, have = memory_estimate(cfg), physical_memory()
    if have is not None and need > have / 2:
        raise ConfigError(
            f"montecarlo.samples: {cfg.samples} samples x {len(cfg.wind_classes)} wind classes "
            f"x {len(cfg.strategies)} strategies keep about {need / 2**30:.3g} GiB of per-sample "
            f"results, more than half of this machine's {have / 2**30:.3g} GiB; use fewer samples"
        )
    if cfg.funnel_file is not None:
        rollout.load_funnel(Path(cfg.funnel_file), scenario, "montecarlo.funnel_file")
    if cfg.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError("dtype: float64 needs jax_enable_x64 (set by the CLI)")
    if cfg.tracking_strategies and not cfg.tracking_horizon <= scenario.n_intervals:
        raise ConfigError(
            f"montecarlo.tracking_horizon: must be <= the scenario's {scenario.n_intervals} "
            f"intervals, got {cfg.tracking_horizon}"
        )
    if cfg.tracking_strategies and not jax.config.jax_enable_x64:
        raise ConfigError(
            "montecarlo.strategies: the tracking strategies need jax_enable_x64 (float64, "
            "set by the CLI)"
        )
    if cfg.receding_strategies and not jax.config.jax_enable_x64:
        raise ConfigError(
            "montecarlo.strategies: receding_scp needs jax_enable_x64 (float64, set by the CLI)"
        )
    cylinders = [j for j, o in enumerate(scenario.obstacles) if not isinstance(o, Sphere)]
    if cfg.receding_strategies and cylinders:
        raise ConfigError(
            f"montecarlo.strategies: the Monte Carlo flies {', '.join(cfg.receding_strategies)} "
            f"with sphere obstacles only (its receding closed loops read Scenario.centers), but "
            f"scenario.obstacles[{cylinders[0]}] is a cylinder"
        )


def prepare(cfg: MonteCarloConfig, options) -> AbstractContextManager:
    """The executor receding_scp runs on, opened before the study does any work: the scheduler
    of `options` (the CLI's --scheduler) or of `cfg`, else a local pool of `cfg.workers`.
    Raises ConfigError when the scheduler cannot be reached."""
    scheduler = cfg.scheduler if options.scheduler is None else options.scheduler
    if not cfg.executor_strategies:
        if scheduler:
            log.warning(
                "montecarlo: scheduler %s not used (no strategy runs through the executor)",
                scheduler,
            )
        return nullcontext()
    return open_executor(scheduler, cfg.workers)


def _funnel(ctx, cfg: MonteCarloConfig) -> rollout.Funnel | None:
    scenario = ctx.study.scenario
    if cfg.funnel_file is not None:
        return rollout.load_funnel(Path(cfg.funnel_file), scenario, "montecarlo.funnel_file")
    if "funnel_npz" in ctx.shared:
        return rollout.load_funnel(Path(ctx.shared["funnel_npz"]), scenario, "funnel_npz")
    if "funnel" in cfg.strategies:
        raise ConfigError(
            "montecarlo.strategies: 'funnel' needs montecarlo.funnel_file or a [funnel] table"
        )
    return None


def run(ctx, cfg: MonteCarloConfig) -> dict[str, Any]:
    """Write summary.csv (and samples.csv when asked) and figures; return manifest entries."""
    scenario = ctx.study.scenario
    funnel = _funnel(ctx, cfg)
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.axes)
    flights = linear_flights(ctx, cfg, funnel, cfg.linear_strategies)
    spec = cfg.wind_spec(scenario)
    timings: dict[str, float] = {}
    rollouts = 0
    rows, sample_frames, per_class = [], [], {}
    n_track = cfg.tracking_samples if cfg.tracking_strategies else 0
    n_rec = cfg.receding_samples if cfg.receding_strategies else 0
    n_capture = max(n_track, n_rec)  # the first winds of each class, for the solver strategies
    receding_winds: dict[str, np.ndarray] = {}
    plans = {}
    if n_track:
        t0 = time.perf_counter()
        plans = tracking.make_plans(
            scenario,
            ctx.study.scp,
            ctx.nominal,
            cfg.tracking_strategies,
            cfg.tracking_horizon,
            cfg.tracking_margin,
            cfg.n_substeps,
        )
        timings["tracking_setup_s"] = time.perf_counter() - t0
    tracking_paths: dict[str, np.ndarray] = {}
    timings["sampled_s"] = timings["tracking_s"] = 0.0

    for wind_class in cfg.wind_classes:
        captured: list[np.ndarray] = []  # the first n_capture winds of this class's batch
        draw = sample_batch(cfg, scenario, wind_class)

        def batch(idx, draw=draw, captured=captured):
            wind, eta0 = draw(idx)
            take = int(np.sum(np.asarray(idx) < n_capture))
            if take:
                captured.append(np.asarray(wind[:take], dtype=np.float64))
            return wind, eta0

        result: dict[str, dict[str, np.ndarray]] = {}
        t0 = time.perf_counter()
        if flights:
            result = rollout.evaluate(
                plant, flights, batch, cfg.samples, cfg.chunk_size, ctx.options.progress, wind_class
            )
            rollouts += cfg.samples * len(flights)
        elif n_capture:
            batch(np.arange(n_capture))
        timings["sampled_s"] += time.perf_counter() - t0
        if n_track:
            t0 = time.perf_counter()
            winds = np.concatenate(captured)[:n_track]

            def wind_of(idx, winds=winds):
                return jnp.asarray(winds[np.minimum(idx, len(winds) - 1)])

            keep = min(cfg.figure_samples, n_track) if wind_class == cfg.wind_classes[0] else 0
            track, paths = tracking.evaluate(
                scenario,
                plans,
                wind_of,
                n_track,
                cfg.chunk_size,
                keep,
                ctx.options.progress,
                f"tracking {wind_class}",
            )
            timings["tracking_s"] += time.perf_counter() - t0
            result.update(track)
            if keep:
                tracking_paths = paths
            for name, m in track.items():
                flagged = int(np.sum(m["solver_flagged"]))
                if flagged:
                    log.warning(
                        "montecarlo: %s, %s: %d of %d samples with a flagged (infeasible or "
                        "unconverged) node, flown with the failure policy there and kept in "
                        "the statistics",
                        name,
                        wind_class,
                        flagged,
                        n_track,
                    )
        if n_rec:
            receding_winds[wind_class] = np.concatenate(captured)[:n_rec]
        per_class[wind_class] = result
    receding_entry: dict[str, Any] = {}
    if n_rec:
        t0 = time.perf_counter()
        keep = min(cfg.figure_samples, n_rec)
        with _executor(ctx, cfg) as executor:
            entries = {}
            for name in cfg.receding_strategies:
                t1 = time.perf_counter()
                metrics, paths, statuses = _fly_receding(
                    ctx, cfg, executor, receding_winds, keep, name
                )
                seconds = time.perf_counter() - t1
                for wind_class, m in metrics.items():
                    per_class[wind_class][name] = m
                if keep:
                    tracking_paths[name] = paths
                entries[name] = _receding_entry(cfg, name, executor, statuses, seconds, per_class)
        timings["receding_s"] = time.perf_counter() - t0
        receding_entry = {"receding": entries}
    solver_strategies = (*plans, *cfg.receding_strategies)
    for wind_class in cfg.wind_classes:
        result = {name: per_class[wind_class][name] for name in cfg.strategies}
        per_class[wind_class] = result
        for name, m in result.items():
            row = stats.summary_row(
                name, wind_class, scenario.wind_channel, cfg.w_max, m, name == "funnel"
            )
            if name == "funnel":
                row["certificate_covers"] = certificate_covers(
                    funnel, scenario.wind_channel, wind_class, cfg.w_max
                )
            if solver_strategies:
                row.update(tracking.flag_columns(m if name in solver_strategies else None))
            rows.append(row)
            sample_frames.append(_samples_frame(name, wind_class, m))
    if plans:
        samples_run = n_track * len(plans) * len(cfg.wind_classes)
        log.info(
            "montecarlo: tracking strategies (%s), %d closed-loop samples, %.3g samples/s "
            "(compilation included)",
            ", ".join(plans),
            samples_run,
            samples_run / max(timings["tracking_s"], 1e-9),
        )

    check_spec = spec
    if funnel is not None and funnel.w_max < cfg.w_max:
        check_spec = funnel_check_spec(cfg, scenario, funnel)
        log.info("montecarlo: funnel check at the certified bound w_max = %.4g", funnel.w_max)
    if funnel is not None and "funnel" in flights:
        t0 = time.perf_counter()
        ref, policy, _ = flights["funnel"]
        for wind_class in cfg.wind_classes:
            m = rollout.evaluate(
                plant,
                {"funnel_check": (ref, policy, True)},
                funnel_check_batch(cfg, scenario, funnel, wind_class),
                cfg.funnel_samples,
                cfg.chunk_size,
                ctx.options.progress,
                f"funnel check {wind_class}",
            )["funnel_check"]
            rollouts += cfg.funnel_samples
            row = stats.summary_row(
                "funnel_check", wind_class, scenario.wind_channel, check_spec.w_max, m, True
            )
            row["certificate_covers"] = certificate_covers(
                funnel, scenario.wind_channel, wind_class, check_spec.w_max
            )
            if not row["certificate_covers"]:
                log.warning(
                    "montecarlo: funnel check under %s wind lies outside the certificate's "
                    "assumptions (certified for %s wind up to %.4g in the %s channel): its "
                    "%d escapes are not certificate failures",
                    wind_class,
                    funnel.wind_class,
                    funnel.w_max,
                    scenario.wind_channel,
                    row["escapes"],
                )
            rows.append(row)
            sample_frames.append(_samples_frame("funnel_check", wind_class, m))
            per_class.setdefault(wind_class, {})["funnel_check"] = m
        timings["funnel_check_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    worst = {}
    if cfg.adversarial_starts and cfg.adversarial_steps:
        for name, (ref, policy, with_ratio) in flights.items():
            k = named_key(cfg.seed, "adversarial", name)
            worst[name] = {
                "penetration": adversarial.search(
                    plant,
                    ref,
                    policy,
                    spec,
                    k,
                    cfg.adversarial_starts,
                    cfg.adversarial_steps,
                    "penetration",
                )
            }
            if with_ratio:
                worst[name]["ratio"] = adversarial.search(
                    plant,
                    ref,
                    policy,
                    check_spec,
                    jax.random.fold_in(k, 1),
                    cfg.adversarial_starts,
                    cfg.adversarial_steps,
                    "ratio",
                )
    falsified = _falsify(ctx, cfg, _falsify_scores(ctx, cfg, plans), spec)
    timings["adversarial_s"] = time.perf_counter() - t0
    for name, entry in receding_entry.get("receding", {}).items():
        if name in falsified:
            entry["adversarial"] = falsified[name]
    for row in rows:
        name = "funnel" if row["strategy"] == "funnel_check" else row["strategy"]
        if name in worst:
            row["adversarial_min_clearance"] = worst[name]["penetration"].min_clearance
            if "ratio" in worst[name]:
                row["adversarial_ratio_max"] = worst[name]["ratio"].ratio_max
        if name in falsified:
            row["adversarial_min_clearance"] = falsified[name]["search"]["min_clearance"]

    table = stats.summary_table(rows)
    if solver_strategies:
        for c in tracking.FLAG_COLUMNS:
            table[c] = pd.array([row.get(c) for row in rows], dtype="Int64")
    table.to_csv(ctx.out_dir / "summary.csv", index=False, float_format="%.6g")
    comparisons = compare.compare(per_class)
    comparisons.to_csv(ctx.out_dir / "comparisons.csv", index=False, float_format="%.6g")
    if ctx.options.samples_csv:
        pd.concat(sample_frames).to_csv(
            ctx.out_dir / "samples.csv", index=False, float_format="%.17g"
        )
    t0 = time.perf_counter()
    figures = ctx.out_dir / "figures"
    figures.mkdir(exist_ok=True)
    _figures(ctx, cfg, plant, flights, spec, per_class, worst, figures, tracking_paths)
    timings["figures_s"] = time.perf_counter() - t0
    ctx.shared["montecarlo_summary"] = table
    linear_s = timings["sampled_s"] + timings.get("funnel_check_s", 0.0)
    rate = rollouts / linear_s if rollouts else 0.0
    log.info("montecarlo: %d rollouts, %.3g rollouts/s (compilation included)", rollouts, rate)
    tracking_entry = {}
    if plans:
        samples_run = n_track * len(plans) * len(cfg.wind_classes)
        tracking_entry = {
            "tracking": {
                "strategies": {
                    name: {"horizon": plan.horizon, "margin": plan.margin}
                    for name, plan in plans.items()
                },
                "samples_per_class": n_track,
                "closed_loop_samples": samples_run,
                "samples_per_s": samples_run / max(timings["tracking_s"], 1e-9),
                "solver_flagged": {
                    name: {
                        wc: int(np.sum(per_class[wc][name]["solver_flagged"])) for wc in per_class
                    }
                    for name in plans
                },
                "adversarial": {n: falsified[n] for n in plans if n in falsified}
                or "skipped: falsify_iterations = 0 (no gradient through the ADMM solver)",
            }
        }
    return {
        "rollouts": rollouts,
        "rollouts_per_s": rate,
        **timings,
        **tracking_entry,
        **receding_entry,
        "devices": [str(d) for d in jax.devices()],
        "adversarial": {
            name: {
                obj: dataclasses.asdict(w) | {"wind": None, "eta0": w.eta0.tolist()}
                for obj, w in ws.items()
            }
            for name, ws in worst.items()
        },
    }


def linear_flights(
    ctx, cfg: MonteCarloConfig, funnel: rollout.Funnel | None, names: tuple[str, ...]
) -> dict[str, tuple[rollout.Reference, rollout.Policy, bool]]:
    """The linear-feedback strategies `names` as (reference, policy, with_ratio)."""
    scenario = ctx.study.scenario
    dtype = cfg.array_dtype
    source = rollout.PolicySource(
        scenario=scenario, lqr_gains=tracking_gains(scenario, ctx.study.lqr), funnel=funnel
    )
    flights = {}
    for name in names:
        policy = rollout.POLICIES[name](source, dtype)
        if name == "funnel":
            ref = rollout.reference(scenario, funnel.x_nom, funnel.u_nom, dtype, funnel)
            flights[name] = (ref, policy, True)
        else:
            ref = rollout.reference(scenario, ctx.nominal.x, ctx.nominal.u, dtype)
            flights[name] = (ref, policy, False)
    return flights


def sample_batch(cfg: MonteCarloConfig, scenario: Scenario, wind_class: str) -> Callable:
    """`batch(indices)` -> (wind, eta0 = 0) of a wind class's samples."""
    return wind_batch(cfg.seed, wind_class, cfg.wind_spec(scenario), cfg.array_dtype)


def wind_batch(seed: int, wind_class: str, spec: WindSpec, dtype: Any) -> Callable:
    """`batch(indices)` -> (wind, eta0 = 0): sample i of the class from fold_in(its key, i),
    the key `named_key(seed, "wind", wind_class)`."""
    key = named_key(seed, "wind", wind_class)

    def batch(idx):
        wind = sample_wind(key, jnp.asarray(idx), wind_class, spec, dtype)
        return wind, jnp.zeros((len(idx), 6), dtype)

    return batch


def funnel_check_spec(cfg: MonteCarloConfig, scenario: Scenario, funnel: rollout.Funnel):
    """The wind of the funnel check: the study's, at most at the certified bound."""
    spec = cfg.wind_spec(scenario)
    return dataclasses.replace(spec, w_max=min(spec.w_max, funnel.w_max))


def funnel_check_batch(
    cfg: MonteCarloConfig, scenario: Scenario, funnel: rollout.Funnel, wind_class: str
) -> Callable:
    """`batch(indices)` -> (wind, eta0 in E_0) of a wind class's funnel-check samples."""
    dtype = cfg.array_dtype
    spec, key = funnel_check_spec(cfg, scenario, funnel), class_key(cfg, wind_class)
    eta_key = named_key(cfg.seed, "funnel_check", wind_class)
    q0 = jnp.asarray(funnel.Q[0], dtype)

    def batch(idx):
        idx = jnp.asarray(idx)
        wind = sample_wind(key, idx, wind_class, spec, dtype)
        eta = rollout.boundary_deviations(
            eta_key, idx, q0, float(funnel.c[0]), cfg.boundary_fraction
        )
        return wind, eta

    return batch


def _falsify_scores(ctx, cfg: MonteCarloConfig, plans: dict) -> dict[str, tuple]:
    """Per solver strategy with a search budget: its black-box clearance score and the
    budget (population, iterations). The tracking plans, and the receding variants when the
    batched solver flies them."""
    from jaxscp.montecarlo.falsify import clearance_score

    scenario = ctx.study.scenario
    out = {}
    if cfg.falsify_iterations and cfg.falsify_population:
        budget = (cfg.falsify_population, cfg.falsify_iterations)
        out |= {name: (clearance_score(scenario, plan), budget) for name, plan in plans.items()}
    budget = (cfg.receding_falsify_population, cfg.receding_falsify_iterations)
    if cfg.receding_backend == "batched" and all(budget):
        wall = HalfSpace(normal=cfg.receding_wall_normal, offset=cfg.receding_wall_offset)
        for name in cfg.receding_strategies:
            score = receding.clearance_score(
                scenario,
                ctx.study.scp,
                ctx.nominal,
                cfg.n_substeps,
                **receding.variant(name, wall),
            )
            out[name] = (score, budget)
    return out


def _falsify(ctx, cfg: MonteCarloConfig, scores: dict, spec: WindSpec) -> dict[str, dict]:
    """The solver strategies' worst winds by a cross-entropy search (no gradient through the
    batched solvers), each against random sampling with the same number of flights."""
    from jaxscp.montecarlo.falsify import cross_entropy_search, random_search

    out = {}
    scenario = ctx.study.scenario
    for name, (score, (population, iterations)) in scores.items():
        found = cross_entropy_search(
            score,
            spec,
            named_key(cfg.seed, "falsify", name),
            pieces=scenario.n_intervals,
            population=population,
            iterations=iterations,
        )
        random_worst, _ = random_search(
            score,
            spec,
            named_key(cfg.seed, "falsify_random", name),
            found.flights,
            population,
        )
        log.info(
            "montecarlo: %s: cross-entropy search, worst min clearance %.4f m in %d flights "
            "(random piecewise_interval winds, the same number of flights: %.4f m)",
            name,
            found.score,
            found.flights,
            random_worst,
        )
        out[name] = {
            "search": {"min_clearance": found.score, "flights": found.flights},
            "random_same_flights": {"min_clearance": random_worst, "flights": found.flights},
            "method": "cross-entropy over one wind point per interval (no gradient)",
        }
    return out


def _executor(ctx, cfg: MonteCarloConfig) -> AbstractContextManager:
    """The executor the study opened (`prepare`), else one opened here."""
    opened = ctx.resources.get("montecarlo")
    return nullcontext(opened) if opened is not None else prepare(cfg, ctx.options)


def _receding_entry(cfg, name, executor, statuses, seconds, per_class) -> dict[str, Any]:
    """The manifest entry of one receding strategy, logged."""
    samples_run = cfg.receding_samples * len(cfg.wind_classes)
    rate = samples_run / max(seconds, 1e-9)
    where = executor.description if cfg.receding_backend == "cvxpy" else "batched JAX solver"
    if statuses.get("solver_failed") or statuses.get("infeasible"):
        log.warning(
            "montecarlo: %s: %d re-solves without a plan (the previous plan was flown on); "
            "those samples are flagged and kept in the statistics",
            name,
            statuses.get("solver_failed", 0) + statuses.get("infeasible", 0),
        )
    log.info(
        "montecarlo: %s, %d closed-loop samples on %s, %.3g samples/s (start-up and "
        "compilation included); node statuses %s",
        name,
        samples_run,
        where,
        rate,
        ", ".join(f"{k} {v}" for k, v in statuses.items()),
    )
    return {
        "samples_per_class": cfg.receding_samples,
        "closed_loop_samples": samples_run,
        "samples_per_s": rate,
        "backend": cfg.receding_backend,
        "executor": where,
        "node_statuses": statuses,
        "solver_flagged": {
            wc: int(np.sum(per_class[wc][name]["solver_flagged"])) for wc in cfg.wind_classes
        },
        "adversarial": "skipped: no gradient through the re-solves; the cross-entropy search "
        "needs the batched backend and receding_falsify_population/iterations > 0",
    }


def _fly_receding(
    ctx, cfg: MonteCarloConfig, executor, winds: dict[str, np.ndarray], keep: int, name: str
):
    from tqdm import tqdm

    wall = HalfSpace(normal=cfg.receding_wall_normal, offset=cfg.receding_wall_offset)
    options = receding.variant(name, wall)
    total = sum(len(w) for w in winds.values())
    with tqdm(total=total, disable=not ctx.options.progress, desc=name, unit="sample") as bar:
        args = (ctx.study.scenario, ctx.study.scp, ctx.nominal, winds, cfg.n_substeps, keep)
        if cfg.receding_backend == "batched":
            return receding.evaluate_batched(*args, bar.update, **options)
        return receding.evaluate(executor, *args, bar.update, **options)


def _samples_frame(strategy: str, wind_class: str, m: dict[str, np.ndarray]) -> pd.DataFrame:
    frame = pd.DataFrame(m)
    frame.insert(0, "sample", np.arange(len(frame)))
    frame.insert(0, "wind_class", wind_class)
    frame.insert(0, "strategy", strategy)
    return frame


def _figures(
    ctx, cfg, plant, flights, spec, per_class, worst, folder: Path, tracking_paths=None
) -> None:
    """flights_<strategy>.png, min_clearance.png and, with a funnel, containment_ratio.png.
    `tracking_paths`: positions (n, N S + 1, 3) of the first flights of each tracking strategy
    through the first wind class."""
    from jaxscp import plotting

    plt = plotting.plt
    scenario = ctx.study.scenario
    n = min(cfg.figure_samples, cfg.samples)
    wind_class = cfg.wind_classes[0]
    if n:
        idx = jnp.arange(n)
        wind_key = class_key(cfg, wind_class)
        dtype = cfg.array_dtype
        wind = sample_wind(wind_key, idx, wind_class, spec, dtype)
        for name, paths in (tracking_paths or {}).items():
            hits = per_class[wind_class][name]["collided"][: len(paths)]
            nom = np.asarray(ctx.nominal.x)
            _flights_figure(plt, plotting, scenario, cfg, name, paths, hits, nom, None, folder)
        for name, (ref, policy, _) in flights.items():
            w = worst.get(name, {}).get("penetration")
            extra = (w.wind, w.eta0) if w is not None else None
            m, states = _record(plant, ref, policy, wind, jnp.zeros((n, 6), dtype), extra)
            paths = _paths(ref, states)
            nom = np.asarray(ref.x_nom)
            hits = np.asarray(m.collided)[:n]
            pw = paths[n] if w is not None else None
            _flights_figure(plt, plotting, scenario, cfg, name, paths[:n], hits, nom, pw, folder)

    cols = min(4, len(cfg.wind_classes))
    rows = -(-len(cfg.wind_classes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat[len(cfg.wind_classes) :]:
        ax.set_visible(False)
    for ax, wc in zip(axes.flat, cfg.wind_classes):
        for name, m in per_class[wc].items():
            ax.hist(m["min_clearance_path"], bins=50, histtype="step", label=name, density=True)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_title(wc, fontsize=9)
        ax.set_xlabel("min path clearance [m]")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "min_clearance.png", dpi=120)
    plt.close(fig)

    if "funnel" in flights:
        ref, policy, _ = flights["funnel"]
        n = max(n, 1)
        q0 = ref.q_inv[0]
        eta = rollout.boundary_deviations(
            named_key(cfg.seed, "figure"), jnp.arange(n), jnp.linalg.inv(q0), ref.c[0], 1.0
        )
        fig, ax = plt.subplots(figsize=(8, 4))
        w = worst.get("funnel", {}).get("ratio")
        extra = (w.wind, w.eta0) if w is not None else None
        for wc in cfg.wind_classes[:3]:
            wind = sample_wind(class_key(cfg, wc), jnp.arange(n), wc, spec, ref.x_nom.dtype)
            _, states = _record(plant, ref, policy, wind, eta, extra)
            eta_all = jnp.concatenate([eta, jnp.asarray(w.eta0)[None]]) if w is not None else eta
            r = _node_ratios(ref, eta_all, states[: len(eta_all)])
            ax.plot(np.arange(r.shape[1]), r[:n].T, lw=0.5, alpha=0.5)
        if w is not None:
            ax.plot(np.arange(r.shape[1]), r[n], "k", lw=1.8, label="adversarial worst")
            ax.legend(fontsize=8)
        ax.axhline(1.0, color="tab:red", lw=1.2)
        ax.set_xlabel("node k")
        ax.set_ylabel(r"$c_k\,\eta_k^T Q_k^{-1} \eta_k$")
        ax.set_title("Funnel containment ratio per node (starts on the boundary of E_0)")
        fig.tight_layout()
        fig.savefig(folder / "containment_ratio.png", dpi=120)
        plt.close(fig)


def _flights_figure(plt, plotting, scenario, cfg, name, paths, hits, nom, worst, folder) -> None:
    """flights_<name>.png: the flights over the obstacles, red where collided."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    plotting.draw_obstacles(ax, scenario, "xy")
    for p, hit in zip(paths, hits):
        ax.plot(p[:, 0], p[:, 1], lw=0.7, color="tab:red" if hit else "tab:blue", alpha=0.6)
    ax.plot(nom[:, 0], nom[:, 1], "k--", lw=1.0, label="nominal nodes")
    if worst is not None:
        ax.plot(worst[:, 0], worst[:, 1], color="k", lw=1.6, label="adversarial worst")
    ax.set_xlim(*plotting.scene_limits(scenario, 0))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(
        f"{name}: {len(paths)} flights, wind {cfg.wind_classes[0]}, |w| <= {cfg.w_max} "
        f"({scenario.wind_channel}), red = collided"
    )
    fig.tight_layout()
    fig.savefig(folder / f"flights_{name}.png", dpi=120)
    plt.close(fig)


def _record(plant, ref, policy, wind, eta0, extra=None):
    """Metrics and recorded sub-step states of figure flights: winds (n, N, P, 3) from eta0
    (n, 6), plus one more flight `extra` = (wind (N, S, 3), eta0 (6,)) (the adversarial worst;
    without one, the first flight again). Winds go to sub-step resolution (exact: a wind held
    over an interval is held over its sub-steps), so every figure shares one compiled shape."""
    S = plant.n_substeps
    wind = jnp.repeat(wind, S // wind.shape[2], axis=2)
    w1, e1 = (wind[0], eta0[0]) if extra is None else (jnp.asarray(extra[0]), extra[1])
    wind = jnp.concatenate([wind, jnp.asarray(w1, wind.dtype)[None]])
    eta0 = jnp.concatenate([eta0, jnp.asarray(e1, eta0.dtype)[None]])
    m, rec = rollout.fly_batch(plant, ref, policy, wind, eta0, True, record=True)
    return m, rec["states"]


def _paths(ref, states) -> np.ndarray:
    """Positions along the flights (n, 1 + N S, 3) from the recorded sub-step states."""
    states = np.asarray(states)
    n = states.shape[0]
    x0 = np.broadcast_to(np.asarray(ref.x_nom[0, :3]), (n, 1, 3))
    return np.concatenate([x0, states[..., :3].reshape(n, -1, 3)], axis=1)


def _node_ratios(ref, eta0, states) -> np.ndarray:
    """c_k eta_k^T Q_k^-1 eta_k (n, K) at every node of recorded flights."""
    nodes = np.concatenate(
        [
            np.asarray(ref.x_nom[0])[None, None] + np.asarray(eta0)[:, None],
            np.asarray(states)[:, :, -1],
        ],
        axis=1,
    )
    eta = nodes - np.asarray(ref.x_nom)[None]
    return np.asarray(ref.c)[None] * np.einsum("nka,kab,nkb->nk", eta, np.asarray(ref.q_inv), eta)
