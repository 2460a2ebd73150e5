"""`tracking_scp` and `tracking_scp_margin` as Monte Carlo strategies: the batched ADMM closed
loop of `jaxscp.batched.tracking` flown through the sampled winds, measured by the metrics module.

Unlike the linear-feedback policies of `rollout` these solve a convex subproblem per
node and sample (a few thousand closed-loop samples per second on 2 CPU cores), so they fly only
the first `tracking_samples` samples of each wind class's batch, the very winds every other
strategy meets there. Per-sample metrics are `jaxscp.metrics.flight_metrics` (vmapped) of the
flown node states, ramps and sub-step path, plus the solver's flags:

    solver_flagged  bool, some node's solve was infeasible or did not reach tolerance
    flagged_nodes   number of such nodes
    failed_node     the first such node, -1 if none

A flagged node's solution is never applied: the sample flies the failure policy of
`TrackingScp` there (u_prev -> the nominal's next force) and goes on. Flagged samples stay in
every statistic (nothing is excluded) and are counted in the summary's `solver_flagged` column.
The closed loop always runs in float64 (the batched solver's tolerances need it), whatever the
study's `dtype`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp import registry
from jaxscp.batched.qp import AdmmSettings, QpData
from jaxscp.batched.tracking import TrackingFlights, fly_sharded, tracking_problems
from jaxscp.config import Scenario, ScpConfig
from jaxscp.metrics import batch_flight_metrics
from jaxscp.simulate import SubstepMaps, substep_maps
from jaxscp.trajectory import Trajectory

if TYPE_CHECKING:
    from jaxscp.executor import Executor

DEFAULT_SETTINGS = AdmmSettings()
FLAG_COLUMNS = ("solver_flagged", "solver_flagged_nodes")  # added to the summary
_COMPILED: set[tuple] = set()  # closed loops this process has flown: they compile no more
_PLANS: dict[tuple, dict] = {}  # a worker's plans, per recipe


def expand_wind(wind: jax.Array, n_substeps: int) -> jax.Array:
    """Winds held over P equal parts of each interval (n, N, P, 3) as the closed loop's
    per-sub-step array (n, N, S, 3); P must divide S (P = 1 or S from `jaxscp.wind`)."""
    P = wind.shape[2]
    if n_substeps % P:
        raise ValueError(f"wind pieces per interval ({P}) must divide n_substeps ({n_substeps})")
    return jnp.repeat(jnp.asarray(wind, dtype=jnp.float64), n_substeps // P, axis=2)


def sample_metrics(scenario: Scenario, flights: TrackingFlights) -> dict[str, np.ndarray]:
    """Per-sample metrics (n,) of batched tracking flights, with the keys of
    `rollout.SampleMetrics` (containment ratios 0: no funnel) plus the solver's flags."""
    m = batch_flight_metrics(
        scenario, flights.x, flights.u_start, flights.u_end, flights.path[..., :3]
    )
    flagged = ~(np.asarray(flights.converged) & np.asarray(flights.feasible))  # (n, N)
    out = {f.name: np.asarray(getattr(m, f.name)) for f in dataclasses.fields(m)}
    n = len(out["fuel"])
    out["saturated"] = np.asarray(flights.saturated)
    out["ratio_max"] = np.zeros(n)
    out["ratio_peak_node"] = np.zeros(n, np.int32)
    out["ratio_max_after_start"] = np.zeros(n)
    failed = np.asarray(flights.failed_node)
    out["solver_flagged"] = failed >= 0
    out["flagged_nodes"] = np.sum(flagged, axis=1)
    out["failed_node"] = failed
    return out


@dataclasses.dataclass(frozen=True)
class TrackingPlan:
    """One tracking strategy, its node problems built once and flown batch by batch."""

    name: str
    horizon: int
    margin: float  # m
    problems: QpData
    nominal_u: jax.Array  # (N + 1, 3)
    x0: jax.Array  # (6,)
    maps: SubstepMaps
    settings: AdmmSettings

    def fly(self, wind: jax.Array) -> TrackingFlights:
        """Closed-loop flights through winds (n, N, P, 3), P expanded to the sub-steps."""
        wind = expand_wind(wind, self.maps.n_substeps)
        return fly_sharded(self.problems, self.nominal_u, self.x0, wind, self.maps, self.settings)


def make_plans(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    names: tuple[str, ...],
    horizon: int,
    margin: float,
    n_substeps: int,
    settings: AdmmSettings = DEFAULT_SETTINGS,
) -> dict[str, TrackingPlan]:
    """The plans of the tracking strategies `names`, `margin` (m) added to every radius for
    those whose registry entry says `margin` (`tracking_scp` flies margin 0)."""
    maps = substep_maps(scenario, n_substeps)
    plans = {}
    for name in names:
        r = margin if registry.STRATEGIES[name].margin else 0.0
        plans[name] = TrackingPlan(
            name=name,
            horizon=horizon,
            margin=r,
            problems=tracking_problems(scenario, scp, nominal, horizon, r, settings),
            nominal_u=jnp.asarray(nominal.u, dtype=jnp.float64),
            x0=jnp.asarray(scenario.x_init, dtype=jnp.float64),
            maps=maps,
            settings=settings,
        )
    return plans


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanRecipe:
    """What `make_plans` needs (picklable): a worker builds the plans from it once."""

    scenario: Scenario
    scp: ScpConfig
    nominal: Trajectory  # numpy arrays
    names: tuple[str, ...]
    horizon: int
    margin: float  # m
    n_substeps: int
    settings: AdmmSettings = DEFAULT_SETTINGS

    def plans(self) -> dict[str, TrackingPlan]:
        """The plans, built once per process."""
        nom = self.nominal
        key = (
            self.scenario,
            self.scp,
            self.names,
            self.horizon,
            self.margin,
            self.n_substeps,
            self.settings,
            *(np.asarray(a).tobytes() for a in (nom.x, nom.u, nom.t)),
        )
        if key not in _PLANS:
            _PLANS[key] = make_plans(
                self.scenario,
                self.scp,
                self.nominal,
                self.names,
                self.horizon,
                self.margin,
                self.n_substeps,
                self.settings,
            )
        return _PLANS[key]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackingTask:
    """One chunk for an executor: every plan of `recipe` through winds (c, N, P, 3), the
    positions along the first `keep` flights kept; flown on `devices` XLA devices."""

    recipe: PlanRecipe
    winds: np.ndarray
    keep: int
    devices: int


def _fly_chunk(
    scenario: Scenario,
    plans: Mapping[str, TrackingPlan],
    wind: jax.Array,
    keep: int,
    bar=None,
    label: str = "",
) -> dict[str, tuple[dict[str, np.ndarray], np.ndarray | None]]:
    """Every plan through a chunk's winds: per strategy the per-sample metrics and the
    positions along the first `keep` flights (None if 0); `bar`, a tqdm bar `label`led."""
    out = {}
    for name, plan in plans.items():
        key = (name, plan.horizon, plan.margin, plan.maps.n_substeps, wind.shape)
        compiling = bar is not None and key not in _COMPILED
        if compiling:  # XLA compiles the closed loop on its first chunk
            bar.set_description_str(f"{label} (compiling)".strip())
        flights = plan.fly(wind)
        paths = np.asarray(flights.path[:keep, :, :3]) if keep else None
        out[name] = (sample_metrics(scenario, flights), paths)
        if compiling:
            _COMPILED.add(key)
            bar.set_description_str(label)
    return out


def fly_task(task: TrackingTask) -> dict[str, tuple[dict[str, np.ndarray], np.ndarray | None]]:
    """The executor's worker function: every plan through the task's winds (float64)."""
    from jaxscp.executor import check_devices

    jax.config.update("jax_enable_x64", True)
    check_devices(task.devices)
    return _fly_chunk(task.recipe.scenario, task.recipe.plans(), jnp.asarray(task.winds), task.keep)


def evaluate(
    scenario: Scenario,
    plans: Mapping[str, TrackingPlan],
    wind_of: Callable[[np.ndarray], jax.Array],
    n: int,
    chunk_size: int,
    keep_paths: int = 0,
    progress: bool = False,
    label: str = "",
    executor: Executor | None = None,
    recipe: PlanRecipe | None = None,
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """Fly every plan through the same n samples, `wind_of(indices)` giving their winds
    (c, N, P, 3), in equal chunks of at most `chunk_size` (the last padded, so one shape is
    compiled). Returns per strategy the per-sample metrics (n,) and the positions along the
    first `keep_paths` flights (keep, N S + 1, 3), for figures. With an `executor` the chunks
    fly there, each worker building the plans from `recipe` (that `plans` came from): the
    same results."""
    from tqdm import tqdm

    from jaxscp.montecarlo.rollout import chunks

    pieces = list(chunks(n, chunk_size))
    kept = [max(0, min(keep_paths, n) - int(idx[0])) for idx in pieces]
    counts = [min(len(idx), n - int(idx[0])) * len(plans) for idx in pieces]
    total = n * len(plans)
    with tqdm(total=total, disable=not progress, desc=label, unit="sample", leave=False) as bar:
        if executor is None:
            flown = []
            for idx, keep, count in zip(pieces, kept, counts):
                flown.append(_fly_chunk(scenario, plans, wind_of(idx), keep, bar, label))
                bar.update(count)
        else:
            tasks = [
                TrackingTask(
                    recipe=recipe,
                    winds=np.asarray(wind_of(idx)),
                    keep=keep,
                    devices=jax.device_count(),
                )
                for idx, keep in zip(pieces, kept)
            ]
            arrived = iter(counts)
            flown = executor.map(fly_task, tasks, on_result=lambda _: bar.update(next(arrived)))
    metrics = {
        name: {k: np.concatenate([c[name][0][k] for c in flown])[:n] for k in flown[0][name][0]}
        for name in plans
    }
    kept_paths = {}
    for name in plans:
        ps = [c[name][1] for c in flown if c[name][1] is not None]
        kept_paths[name] = np.concatenate(ps)[:keep_paths] if ps else np.zeros((0, 0, 3))
    return metrics, kept_paths


def flag_columns(m: Mapping[str, np.ndarray] | None) -> dict[str, object]:
    """The summary's solver columns: samples with a flagged node and the flagged nodes in all;
    missing (NA) for strategies without a solver (`m` None)."""
    if m is None or "solver_flagged" not in m:
        return {c: None for c in FLAG_COLUMNS}
    return {
        "solver_flagged": int(np.sum(m["solver_flagged"])),
        "solver_flagged_nodes": int(np.sum(m["flagged_nodes"])),
    }
