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
through cvxpy they have none.

With a scheduler, or a pool of `workers` > 1 (`spreads`), every phase's chunks of samples go
through that executor: the linear strategies' and the funnel check's chunks
(`evaluation.fly_pieces`: flown there, their flagged verdicts made exact here), the tracking
chunks (`tracking.TrackingTask`), each receding variant's batch for the batched solver
(`receding.BatchedTask`) and the cvxpy receding tasks. A task holds plain arrays and frozen
configs; a worker rebuilds and compiles what it needs once per process. The executor changes
how fast, never what: the tables are the same whichever executor flew the samples.

`run` wires these phases together, one function each (linear strategies, tracking, receding,
funnel check, adversarial search), and writes their results. The flights the figures draw are
recorded in the phase that flies them (`flights.npz` beside summary.csv, `montecarlo.figures`),
and the figures are drawn from that file alone: `figures.draw(folder)` redraws them.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp import registry
from jaxscp.config import W_MAX_LIMIT, ConfigError, Scenario, ScpConfig, wind_directions
from jaxscp.evaluation import fly_pieces
from jaxscp.executor import check_address, open_executor
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import adversarial, compare, figures, receding, rollout, stats, tracking
from jaxscp.registry import TRACKING_HORIZON, TRACKING_MARGIN
from jaxscp.scp import HalfSpace
from jaxscp.trajectory import Trajectory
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
    scheduler: str = ""  # dask.distributed scheduler tcp://HOST:PORT: flies every strategy
    workers: int = 0  # pool processes; > 1: fly every strategy; 0: one per core, cvxpy receding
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
        _ = self.directions  # parses and checks `wind_axes`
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

    directions = wind_directions("wind_axes")

    @property
    def axes(self) -> tuple[int, ...]:
        """The wind axes as the integer axes of the kernel."""
        return self.directions.indices

    @property
    def array_dtype(self) -> Any:
        """The JAX dtype of `dtype`."""
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    def wind_spec(self, scenario: Scenario) -> WindSpec:
        """The sampled profiles: the study's wind over the scenario's intervals."""
        return WindSpec.along(
            self.directions,
            scenario,
            w_max=self.w_max,
            n_substeps=self.n_substeps,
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


def validate(cfg: MonteCarloConfig, scenario: Scenario, scp: ScpConfig | None = None) -> None:
    """Cross-checks against the scenario, the SCP settings (where given) and this machine
    before any work."""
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
    if cfg.receding_strategies and cfg.receding_backend == "batched" and scp is not None:
        from jaxscp.batched.receding import check_supported

        check_supported(scenario, scp)


def _scheduler(cfg: MonteCarloConfig, options) -> str:
    """The scheduler of `options` (the CLI's --scheduler) or of `cfg`; "": a local pool."""
    return cfg.scheduler if options.scheduler is None else options.scheduler


def spreads(cfg: MonteCarloConfig, options) -> bool:
    """Whether every strategy's chunks of samples fly on the executor (a scheduler, or a pool
    of `workers` > 1), not only receding_scp's through cvxpy."""
    return bool(_scheduler(cfg, options)) or cfg.workers > 1


def prepare(cfg: MonteCarloConfig, options) -> AbstractContextManager:
    """The executor, opened before the study does any work: the scheduler (`_scheduler`),
    else a local pool of `cfg.workers`; none when nothing runs on one (no scheduler,
    workers <= 1 and no receding strategy through cvxpy). Raises ConfigError when the
    scheduler cannot be reached."""
    if not (cfg.executor_strategies or spreads(cfg, options)):
        return nullcontext()
    return open_executor(_scheduler(cfg, options), cfg.workers)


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


@dataclass(kw_only=True)
class _Evaluation:
    """What the phases of `run` fill in: the per-sample results (wind class -> strategy ->
    metrics), the summary rows and per-sample frames, the figures' flights as they are flown,
    timings and the rollout count."""

    per_class: dict[str, dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)
    frames: list[pd.DataFrame] = field(default_factory=list)
    figure_flights: dict[str, figures.Flights] = field(default_factory=dict)
    ratios: dict[str, np.ndarray] = field(default_factory=dict)
    ratio_worst: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    rollouts: int = 0

    @contextmanager
    def timed(self, key: str) -> Iterator[None]:
        """Add the time the block takes to timings[key]."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0


def run(ctx, cfg: MonteCarloConfig) -> dict[str, Any]:
    """Write summary.csv, comparisons.csv, flights.npz (the figures' flights, recorded as they
    are flown), samples.csv when asked, and the figures drawn from flights.npz; return manifest
    entries. With `spreads`, every phase's chunks of samples fly on the executor."""
    with _executor(ctx, cfg) as executor:
        return _run(ctx, cfg, executor, executor if spreads(cfg, ctx.options) else None)


def _run(ctx, cfg: MonteCarloConfig, executor, spread) -> dict[str, Any]:
    scenario = ctx.study.scenario
    funnel = _funnel(ctx, cfg)
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.axes)
    flights = linear_flights(ctx, cfg, funnel, cfg.linear_strategies)
    spec, check_spec = cfg.wind_spec(scenario), _check_spec(cfg, scenario, funnel)
    ev = _Evaluation()
    n_track = cfg.tracking_samples if cfg.tracking_strategies else 0
    n_rec = cfg.receding_samples if cfg.receding_strategies else 0
    plans = _tracking_plans(ctx, cfg, ev) if n_track else {}
    ev.timings["sampled_s"] = ev.timings["tracking_s"] = 0.0
    receding_winds = {}
    for wind_class in cfg.wind_classes:
        n_capture = max(n_track, n_rec)
        firsts = _sampled(ctx, cfg, (plant, flights, funnel), wind_class, n_capture, ev, spread)
        if n_track:
            _tracking(ctx, cfg, plans, wind_class, firsts[:n_track], ev, spread)
        if n_rec:
            receding_winds[wind_class] = firsts[:n_rec]
    receding_entries = _receding(ctx, cfg, receding_winds, ev, executor, spread) if n_rec else {}
    solver_strategies = (*plans, *cfg.receding_strategies)
    _summary_rows(cfg, scenario, funnel, solver_strategies, ev)
    if plans:
        _log_tracking(plans, n_track * len(plans) * len(cfg.wind_classes), ev)
    if funnel is not None and "funnel" in flights:
        _funnel_check(ctx, cfg, plant, flights["funnel"], funnel, check_spec, ev, spread)
    with ev.timed("adversarial_s"):
        worst = _adversarial(cfg, plant, flights, spec, check_spec)
        falsified = _falsify(ctx, cfg, _falsify_scores(ctx, cfg, plans), spec)
    _record_worst(cfg, plant, flights, worst, ev)
    _adversarial_columns(ev.rows, worst, falsified)
    for name, entry in receding_entries.items():
        if name in falsified:
            entry["adversarial"] = falsified[name]
    table = _write_tables(ctx, bool(solver_strategies), ev)
    with ev.timed("figures_s"):
        _write_figures(ctx, cfg, ev)
    ctx.shared["montecarlo_summary"] = table
    return _manifest(cfg, plans, n_track, receding_entries, falsified, worst, ev)


def _check_spec(cfg: MonteCarloConfig, scenario: Scenario, funnel: rollout.Funnel | None):
    """The wind of the funnel check and of the ratio search: the study's, at most at the
    funnel's certified bound."""
    if funnel is not None and funnel.w_max < cfg.w_max:
        log.info("montecarlo: funnel check at the certified bound w_max = %.4g", funnel.w_max)
        return funnel_check_spec(cfg, scenario, funnel)
    return cfg.wind_spec(scenario)


def _figure_count(cfg: MonteCarloConfig) -> int:
    """Flights drawn per strategy."""
    return min(cfg.figure_samples, cfg.samples)


def _sampled(ctx, cfg, linear, wind_class: str, n_capture: int, ev, spread) -> np.ndarray:
    """The linear-feedback strategies (`linear`: plant, flights, funnel) through a wind class's
    samples (`rollout.evaluate`, or its chunks on `spread`), into ev.per_class; the first
    class's first figure flights recorded. Returns the class's first `n_capture` winds, for
    the solver strategies."""
    plant, flights, funnel = linear
    captured: list[np.ndarray] = []  # the first n_capture winds of this class's batch
    draw = sample_batch(cfg, ctx.study.scenario, wind_class)

    def batch(idx):
        wind, eta0 = draw(idx)
        take = int(np.sum(np.asarray(idx) < n_capture))
        if take:
            captured.append(np.asarray(wind[:take], dtype=np.float64))
        return wind, eta0

    result: dict[str, dict[str, np.ndarray]] = {}
    with ev.timed("sampled_s"):
        if flights and spread is not None:
            setup = _LinearSetup.of(ctx, cfg, funnel, tuple(flights))
            result = _fly_spread(ctx, cfg, spread, setup, plant, flights, wind_class, cfg.samples)
            ev.rollouts += cfg.samples * len(flights)
            devices = jax.device_count()  # the in-process chunks draw the captured winds
            for idx in rollout.chunks(cfg.samples, cfg.chunk_size * devices, devices):
                if idx[0] >= n_capture:
                    break
                batch(idx)
        elif flights:
            result = rollout.evaluate(
                plant, flights, batch, cfg.samples, cfg.chunk_size, ctx.options.progress, wind_class
            )
            ev.rollouts += cfg.samples * len(flights)
        elif n_capture:
            batch(np.arange(n_capture))
    ev.per_class[wind_class] = result
    n = _figure_count(cfg)
    if n and flights and wind_class == cfg.wind_classes[0]:
        with ev.timed("figure_flights_s"):
            wind, eta0 = draw(np.arange(n))
            for name, (ref, policy, _) in flights.items():
                _, states = _recorded(plant, ref, policy, wind, eta0, n + 1)
                ev.figure_flights[name] = figures.Flights(
                    paths=_paths(ref, states),
                    collided=result[name]["collided"][:n].copy(),
                    nominal=np.asarray(ref.x_nom),
                )
    return np.concatenate(captured) if captured else np.zeros((0,))


def _tracking_plans(ctx, cfg: MonteCarloConfig, ev) -> dict[str, Any]:
    """The batched solver's plans of the tracking strategies."""
    with ev.timed("tracking_setup_s"):
        return tracking.make_plans(
            ctx.study.scenario,
            ctx.study.scp,
            ctx.nominal,
            cfg.tracking_strategies,
            cfg.tracking_horizon,
            cfg.tracking_margin,
            cfg.n_substeps,
        )


def _tracking_recipe(ctx, cfg: MonteCarloConfig) -> tracking.PlanRecipe:
    """What a worker builds the tracking plans of `_tracking_plans` from."""
    return tracking.PlanRecipe(
        scenario=ctx.study.scenario,
        scp=ctx.study.scp,
        nominal=_numpy(ctx.nominal),
        names=cfg.tracking_strategies,
        horizon=cfg.tracking_horizon,
        margin=cfg.tracking_margin,
        n_substeps=cfg.n_substeps,
    )


def _tracking(ctx, cfg, plans, wind_class: str, winds: np.ndarray, ev, spread) -> None:
    """The tracking strategies through a wind class's first winds (`tracking.evaluate`, its
    chunks on `spread` when given), into ev.per_class; the first class's first flights kept
    for the figures."""
    n_track = len(winds)

    def wind_of(idx):
        return jnp.asarray(winds[np.minimum(idx, n_track - 1)])

    keep = min(cfg.figure_samples, n_track) if wind_class == cfg.wind_classes[0] else 0
    with ev.timed("tracking_s"):
        track, paths = tracking.evaluate(
            ctx.study.scenario,
            plans,
            wind_of,
            n_track,
            cfg.chunk_size,
            keep,
            ctx.options.progress,
            f"tracking {wind_class}",
            executor=spread,
            recipe=_tracking_recipe(ctx, cfg) if spread is not None else None,
        )
    ev.per_class[wind_class].update(track)
    if keep:
        _keep_solver_paths(ctx, paths, track, ev)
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


def _keep_solver_paths(ctx, paths: dict[str, np.ndarray], metrics: dict, ev) -> None:
    """The figure flights of solver strategies (paths the evaluation kept, about the nominal)."""
    for name, p in paths.items():
        ev.figure_flights[name] = figures.Flights(
            paths=p,
            collided=metrics[name]["collided"][: len(p)].copy(),
            nominal=np.asarray(ctx.nominal.x),
        )


def _receding(ctx, cfg, winds: dict[str, np.ndarray], ev, executor, spread) -> dict[str, dict]:
    """The receding strategies through every class's first winds (cvxpy on `executor`, or the
    batched solver here or, one strategy's batch a task, on `spread`), into ev.per_class;
    returns their manifest entries."""
    keep = min(cfg.figure_samples, cfg.receding_samples)
    entries = {}
    with ev.timed("receding_s"):
        batches = {}
        if spread is not None and cfg.receding_backend == "batched":
            batches = _fly_receding_batches(ctx, cfg, spread, winds, keep)
        for name in cfg.receding_strategies:
            t1 = time.perf_counter()
            if name in batches:
                (metrics, paths, statuses), seconds = batches[name]
            else:
                metrics, paths, statuses = _fly_receding(ctx, cfg, executor, winds, keep, name)
                seconds = time.perf_counter() - t1
            for wind_class, m in metrics.items():
                ev.per_class[wind_class][name] = m
            if keep:
                first = metrics[cfg.wind_classes[0]]
                _keep_solver_paths(ctx, {name: paths}, {name: first}, ev)
            where = "batched JAX solver"
            if name in batches:
                where = f"batched JAX solver on {spread.description}"
            elif cfg.receding_backend == "cvxpy":
                where = executor.description
            entries[name] = _receding_entry(cfg, name, where, statuses, seconds, ev.per_class)
    return entries


def _summary_rows(cfg, scenario: Scenario, funnel, solver_strategies: tuple, ev) -> None:
    """Per wind class and strategy (the configured order) a summary row and its samples."""
    for wind_class in cfg.wind_classes:
        result = {name: ev.per_class[wind_class][name] for name in cfg.strategies}
        ev.per_class[wind_class] = result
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
            ev.rows.append(row)
            ev.frames.append(_samples_frame(name, wind_class, m))


def _log_tracking(plans: dict, samples_run: int, ev) -> None:
    log.info(
        "montecarlo: tracking strategies (%s), %d closed-loop samples, %.3g samples/s "
        "(compilation included)",
        ", ".join(plans),
        samples_run,
        samples_run / max(ev.timings["tracking_s"], 1e-9),
    )


def _funnel_check(ctx, cfg, plant, flight, funnel, check_spec: WindSpec, ev, spread) -> None:
    """The funnel's gains from starts in E_0 through every class (rows `funnel_check`; its
    chunks on `spread` when given), and the containment-ratio figure's flights (starts on the
    boundary of E_0) recorded."""
    scenario = ctx.study.scenario
    ref, policy, _ = flight
    checked = {"funnel_check": (ref, policy, True)}
    with ev.timed("funnel_check_s"):
        for wind_class in cfg.wind_classes:
            label = f"funnel check {wind_class}"
            if spread is not None:
                setup = _LinearSetup.of(ctx, cfg, funnel, ("funnel",), check=True)
                m = _fly_spread(
                    ctx, cfg, spread, setup, plant, checked, wind_class, cfg.funnel_samples, label
                )["funnel_check"]
            else:
                m = rollout.evaluate(
                    plant,
                    checked,
                    funnel_check_batch(cfg, scenario, funnel, wind_class),
                    cfg.funnel_samples,
                    cfg.chunk_size,
                    ctx.options.progress,
                    label,
                )["funnel_check"]
            ev.rollouts += cfg.funnel_samples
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
            ev.rows.append(row)
            ev.frames.append(_samples_frame("funnel_check", wind_class, m))
            ev.per_class.setdefault(wind_class, {})["funnel_check"] = m
    with ev.timed("figure_flights_s"):
        n = max(_figure_count(cfg), 1)
        eta = rollout.boundary_deviations(
            named_key(cfg.seed, "figure"),
            jnp.arange(n),
            jnp.linalg.inv(ref.q_inv[0]),
            ref.c[0],
            1.0,
        )
        spec = cfg.wind_spec(scenario)
        for wc in cfg.wind_classes[:3]:
            wind = sample_wind(class_key(cfg, wc), jnp.arange(n), wc, spec, ref.x_nom.dtype)
            _, states = _recorded(plant, ref, policy, wind, eta, n + 1)
            ev.ratios[wc] = _node_ratios(ref, eta, states)


def _adversarial(cfg, plant, flights, spec: WindSpec, check_spec: WindSpec) -> dict[str, dict]:
    """The linear strategies' worst flights by projected gradient ascent: the deepest
    penetration, and with a funnel the largest containment ratio (wind at the certified
    bound)."""
    worst: dict[str, dict[str, adversarial.WorstCase]] = {}
    if not (cfg.adversarial_starts and cfg.adversarial_steps):
        return worst
    for name, (ref, policy, with_ratio) in flights.items():
        k = named_key(cfg.seed, "adversarial", name)
        search = partial(
            adversarial.search,
            plant,
            ref,
            policy,
            n_starts=cfg.adversarial_starts,
            n_steps=cfg.adversarial_steps,
        )
        worst[name] = {"penetration": search(spec=spec, key=k, objective="penetration")}
        if with_ratio:
            worst[name]["ratio"] = search(
                spec=check_spec, key=jax.random.fold_in(k, 1), objective="ratio"
            )
    return worst


def _record_worst(cfg, plant, flights, worst: dict[str, dict], ev) -> None:
    """The adversarial worst flights recorded for the figures that draw them."""
    rows = max(_figure_count(cfg), 1) + 1  # the figure flights' compiled shape
    with ev.timed("figure_flights_s"):
        for name, found in worst.items():
            ref, policy, _ = flights[name]
            for objective, w in found.items():
                wind, eta0 = w.wind[None], w.eta0[None]
                if objective == "penetration" and name in ev.figure_flights:
                    _, states = _recorded(plant, ref, policy, wind, eta0, rows)
                    ev.figure_flights[name] = dataclasses.replace(
                        ev.figure_flights[name], worst=_paths(ref, states)[0]
                    )
                if objective == "ratio" and ev.ratios:
                    _, states = _recorded(plant, ref, policy, wind, eta0, rows)
                    ev.ratio_worst = _node_ratios(ref, eta0, states)[0]


def _adversarial_columns(rows: list[dict], worst: dict, falsified: dict) -> None:
    """The adversarial columns of the summary rows (funnel_check rows: the funnel's)."""
    for row in rows:
        name = "funnel" if row["strategy"] == "funnel_check" else row["strategy"]
        if name in worst:
            row["adversarial_min_clearance"] = worst[name]["penetration"].min_clearance
            if "ratio" in worst[name]:
                row["adversarial_ratio_max"] = worst[name]["ratio"].ratio_max
        if name in falsified:
            row["adversarial_min_clearance"] = falsified[name]["search"]["min_clearance"]


def _write_tables(ctx, solver_columns: bool, ev) -> pd.DataFrame:
    """summary.csv, comparisons.csv and, when asked, samples.csv; returns the summary."""
    table = stats.summary_table(ev.rows)
    if solver_columns:
        for c in tracking.FLAG_COLUMNS:
            table[c] = pd.array([row.get(c) for row in ev.rows], dtype="Int64")
    table.to_csv(ctx.out_dir / "summary.csv", index=False, float_format="%.6g")
    comparisons = compare.compare(ev.per_class)
    comparisons.to_csv(ctx.out_dir / "comparisons.csv", index=False, float_format="%.6g")
    if ctx.options.samples_csv:
        pd.concat(ev.frames).to_csv(ctx.out_dir / "samples.csv", index=False, float_format="%.17g")
    return table


def _write_figures(ctx, cfg, ev) -> None:
    """flights.npz (the recorded figure flights, and the per-sample min path clearance's
    histograms) and the figures drawn from it alone."""
    recorded = figures.Recorded(
        wind_class=cfg.wind_classes[0],
        w_max=cfg.w_max,
        flights={
            name: ev.figure_flights[name] for name in cfg.strategies if name in ev.figure_flights
        },
        histograms={
            wc: {name: figures.histogram(m["min_clearance_path"]) for name, m in result.items()}
            for wc, result in ev.per_class.items()
        },
        ratios=ev.ratios,
        ratio_worst=ev.ratio_worst,
    )
    figures.save(recorded, ctx.out_dir / figures.FILE)
    figures.draw(ctx.out_dir, ctx.study.scenario)


def _manifest(cfg, plans, n_track, receding_entries, falsified, worst, ev) -> dict[str, Any]:
    """The section's manifest entries (logged rate)."""
    timings = ev.timings
    linear_s = timings["sampled_s"] + timings.get("funnel_check_s", 0.0)
    rate = ev.rollouts / linear_s if ev.rollouts else 0.0
    log.info("montecarlo: %d rollouts, %.3g rollouts/s (compilation included)", ev.rollouts, rate)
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
                        wc: int(np.sum(ev.per_class[wc][name]["solver_flagged"]))
                        for wc in ev.per_class
                    }
                    for name in plans
                },
                "adversarial": {n: falsified[n] for n in plans if n in falsified}
                or "skipped: falsify_iterations = 0 (no gradient through the ADMM solver)",
            }
        }
    return {
        "rollouts": ev.rollouts,
        "rollouts_per_s": rate,
        **timings,
        **tracking_entry,
        **({"receding": receding_entries} if receding_entries else {}),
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
    gains = tracking_gains(scenario, ctx.study.lqr)
    return _policies(scenario, ctx.nominal, gains, funnel, names, cfg.array_dtype)


def _policies(scenario, nominal, lqr_gains, funnel, names, dtype) -> dict[str, tuple]:
    source = rollout.PolicySource(scenario=scenario, lqr_gains=lqr_gains, funnel=funnel)
    flights = {}
    for name in names:
        policy = rollout.POLICIES[name](source, dtype)
        if name == "funnel":
            ref = rollout.reference(scenario, funnel.x_nom, funnel.u_nom, dtype, funnel)
            flights[name] = (ref, policy, True)
        else:
            ref = rollout.reference(scenario, nominal.x, nominal.u, dtype)
            flights[name] = (ref, policy, False)
    return flights


@dataclass(frozen=True, kw_only=True)
class _LinearSetup:
    """What a worker needs to fly chunks of the linear strategies `names` (picklable, the
    `setup` of `evaluation.fly_pieces`): the study's samples, or with `check` the funnel
    check's (the funnel's flight from starts in E_0)."""

    cfg: MonteCarloConfig
    scenario: Scenario
    nominal: Any  # Trajectory, numpy arrays
    lqr_gains: np.ndarray  # (N, 3, 6)
    funnel: rollout.Funnel | None
    names: tuple[str, ...]
    check: bool = False
    x64: bool = True

    @classmethod
    def of(cls, ctx, cfg: MonteCarloConfig, funnel, names: tuple[str, ...], check: bool = False):
        return cls(
            cfg=cfg,
            scenario=ctx.study.scenario,
            nominal=_numpy(ctx.nominal),
            lqr_gains=np.asarray(tracking_gains(ctx.study.scenario, ctx.study.lqr)),
            funnel=funnel,
            names=names,
            check=check,
            x64=bool(jax.config.read("jax_enable_x64")),
        )

    def flights(self) -> tuple[rollout.Plant, dict[str, tuple]]:
        """The plant and the flights (reference, policy, with_ratio), as `run` builds them."""
        cfg = self.cfg
        plant = rollout.make_plant(self.scenario, cfg.n_substeps, cfg.axes)
        flights = _policies(
            self.scenario, self.nominal, self.lqr_gains, self.funnel, self.names, cfg.array_dtype
        )
        if self.check:
            ref, policy, _ = flights["funnel"]
            flights = {"funnel_check": (ref, policy, True)}
        return plant, flights

    def batch(self, wind_class: str) -> Callable:
        """`batch(indices)` of the class's samples (or funnel-check samples)."""
        if self.check:
            return funnel_check_batch(self.cfg, self.scenario, self.funnel, wind_class)
        return sample_batch(self.cfg, self.scenario, wind_class)


def _numpy(nominal: Trajectory) -> Trajectory:
    """The nominal with numpy arrays, for a task."""
    return Trajectory(x=np.asarray(nominal.x), u=np.asarray(nominal.u), t=np.asarray(nominal.t))


def _fly_spread(ctx, cfg, spread, setup, plant, flights, wind_class, n, label=""):
    """`rollout.evaluate` of the setup's flights with its chunks flown on `spread`."""
    from tqdm import tqdm

    label = label or wind_class
    with tqdm(total=n, disable=not ctx.options.progress, desc=label, unit="sample") as bar:
        return fly_pieces(
            spread,
            setup,
            plant,
            flights,
            wind_class,
            n,
            cfg.chunk_size,
            on_samples=bar.update,
            label=label,
        )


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


def _receding_entry(cfg, name, where: str, statuses, seconds, per_class) -> dict[str, Any]:
    """The manifest entry of one receding strategy flown `where`, logged."""
    samples_run = cfg.receding_samples * len(cfg.wind_classes)
    rate = samples_run / max(seconds, 1e-9)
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


def _fly_receding_batches(ctx, cfg, spread, winds: dict[str, np.ndarray], keep: int) -> dict:
    """Every receding strategy's batch (the batched solver) a task on `spread`: per strategy
    its `evaluate_batched` result and the seconds until it arrived."""
    wall = HalfSpace(normal=cfg.receding_wall_normal, offset=cfg.receding_wall_offset)
    tasks = [
        receding.BatchedTask(
            scenario=ctx.study.scenario,
            scp=ctx.study.scp,
            nominal=_numpy(ctx.nominal),
            winds=winds,
            n_substeps=cfg.n_substeps,
            keep_paths=keep,
            devices=jax.device_count(),
            **receding.variant(name, wall),
        )
        for name in cfg.receding_strategies
    ]
    t0, arrived = time.perf_counter(), []
    results = spread.map(
        receding.fly_batched_task,
        tasks,
        on_result=lambda _: arrived.append(time.perf_counter() - t0),
    )
    return dict(zip(cfg.receding_strategies, zip(results, arrived)))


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


def _recorded(plant, ref, policy, wind, eta0, rows: int):
    """Metrics (numpy) and recorded sub-step states (n, N, S, 6) of a few flights, winds
    (n, N, P, 3) from eta0 (n, 6), flown as one batch of `rows` >= n (the last flight repeated)
    with winds at sub-step resolution (exact: a wind held over an interval is held over its
    sub-steps), so every recorded figure flight shares one compiled shape."""
    wind = jnp.asarray(wind)
    wind = jnp.repeat(wind, plant.n_substeps // wind.shape[2], axis=2)
    n = len(wind)
    pad = jnp.asarray(np.minimum(np.arange(rows), n - 1))
    eta0 = jnp.asarray(eta0, wind.dtype)
    m, rec = rollout.fly_batch(plant, ref, policy, wind[pad], eta0[pad], True, record=True)
    return {k: v[:n] for k, v in m.to_numpy().items()}, np.asarray(rec["states"])[:n]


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
