"""The receding-horizon strategies as Monte Carlo strategies: `receding_scp` and its variants
`receding_scp_halfspace` (a soft wall) and `receding_scp_warc` (`RecedingScp`: the SCP re-solved
over the remaining horizon from every observed node) flown through the sampled winds, either
with cvxpy (`closed_loop.fly`, the samples spread over an executor, `jaxscp.executor`: a local
process pool or a dask scheduler; `evaluate`) or with the batched JAX solver of
`jaxscp.batched.receding` in this process (`evaluate_batched`, `receding_backend = "batched"`).

Every node runs a full SCP (up to `[scp] max_iterations` convex solves, warm-started from the
previous plan): about one closed-loop sample per second and worker through cvxpy on the paper
scenario, so they fly only the first `receding_samples` samples of each wind class's batch, the
very winds every other strategy meets there. Per-sample metrics are those of
`tracking.sample_metrics`: `jaxscp.metrics.flight_metrics` of the flown node states, ramps and
sub-step path, plus

    solver_flagged  bool, some node's re-solve did not end with status ok
                    ('virtual_control', 'max_iterations', 'solver_failed', 'infeasible')
    flagged_nodes   number of such nodes
    failed_node     the first such node, -1 if none

A re-solve that returns no plan keeps flying the previous plan; one that returns an unconverged
plan flies it (`RecedingScp`). Flagged samples stay in every statistic; the manifest counts
every node status. The goal enters every re-solve as an exact penalty (`RecedingScp`), so the
last re-solves stay feasible under wind and the miss is the terminal error. No adversarial
search (no gradient through the solves): the adversarial columns stay NaN.

Results do not depend on the executor: every flight starts from fresh solver state (cvxpy keeps
the last Clarabel solver per problem and updates it in place, which changes the last digits of
the next solve), so a flight is a function of its wind alone, whichever process flew it after
whichever other flights. The batched backend agrees with cvxpy to the solvers' tolerances
(tests/test_batched_receding.py), not bit for bit.
"""

from __future__ import annotations

import dataclasses
import threading
import warnings
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.batched.receding import OK, STATUSES, RecedingSettings, batched_receding_flights
from jaxscp.closed_loop import Flight, fly
from jaxscp.config import Scenario, ScpConfig
from jaxscp.executor import Executor
from jaxscp.metrics import batch_flight_metrics
from jaxscp.montecarlo.tracking import expand_wind
from jaxscp.scp import HalfSpace, ScpEngine
from jaxscp.simulate import SubstepMaps, substep_maps
from jaxscp.strategies.replanning import RecedingScp
from jaxscp.trajectory import Trajectory

BACKENDS = ("batched", "cvxpy")
DEFAULT_SETTINGS = RecedingSettings()
TASK_SAMPLES = 8  # flights per executor task: amortises pickling, keeps the workers balanced

_memo = threading.local()  # per worker thread: cvxpy problems are not thread-safe


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecedingTask:
    """Flights for one executor task: winds (c, N, P, 3) held over P parts of each interval."""

    scenario: Scenario
    scp: ScpConfig
    nominal: Trajectory
    winds: np.ndarray
    n_substeps: int
    keep_paths: int = 0  # return the positions along the first `keep_paths` flights
    walls: tuple[HalfSpace, ...] = ()  # receding_scp_halfspace
    warc: bool = False  # receding_scp_warc


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskResult:
    """Per-sample metrics (c,) of a task's flights, their node statuses (c, N) and the
    positions along the first flights (keep, N S + 1, 3)."""

    metrics: dict[str, np.ndarray]
    statuses: np.ndarray
    paths: np.ndarray
    warnings: tuple[str, ...] = ()  # Python warnings the task raised (first lines), in order


def engine_for(scenario: Scenario, scp: ScpConfig) -> ScpEngine:
    """This thread's engine for (scenario, scp), built once: its cvxpy problems are reused."""
    engines = _memo.__dict__.setdefault("engines", {})
    key = (scenario, scp)
    if key not in engines:
        engines[key] = ScpEngine(scenario, scp)
    return engines[key]


def _maps_for(scenario: Scenario, n_substeps: int) -> SubstepMaps:
    maps = _memo.__dict__.setdefault("maps", {})
    if (scenario, n_substeps) not in maps:
        maps[(scenario, n_substeps)] = substep_maps(scenario, n_substeps)
    return maps[(scenario, n_substeps)]


def variant(name: str, wall: HalfSpace) -> dict:
    """The `RecedingScp` options of a receding strategy: walls or WARC."""
    return {
        "receding_scp": {},
        "receding_scp_halfspace": {"walls": (wall,)},
        "receding_scp_warc": {"warc": True},
    }[name]


def fly_receding(
    engine: ScpEngine,
    nominal: Trajectory,
    wind: np.ndarray,
    maps: SubstepMaps,
    walls: tuple[HalfSpace, ...] = (),
    warc: bool = False,
) -> Flight:
    """One `RecedingScp` flight through wind (N, S, 3), from fresh solver state."""
    engine.reset_solver_state()
    strategy = RecedingScp(engine=engine, nominal=nominal, walls=walls, warc=warc)
    return fly(strategy, engine.scenario, wind, maps)


def sample_metrics(
    scenario: Scenario, flights: list[Flight]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-sample metrics (n,) of flights, with the keys of `tracking.sample_metrics`, and
    their node statuses (n, N)."""
    x = np.stack([f.x for f in flights])
    u_start = np.stack([f.u_start for f in flights])
    u_end = np.stack([f.u_end for f in flights])
    path = np.stack([f.path[:, :3] for f in flights])
    m = batch_flight_metrics(scenario, x, u_start, u_end, path)
    out = {f.name: np.asarray(getattr(m, f.name)) for f in dataclasses.fields(m)}
    n = len(flights)
    statuses = np.array([f.statuses for f in flights], dtype=str).reshape(n, -1)
    flagged = statuses != "ok"
    out["saturated"] = np.array([f.saturated for f in flights])
    out["ratio_max"] = np.zeros(n)
    out["ratio_peak_node"] = np.zeros(n, np.int32)
    out["ratio_max_after_start"] = np.zeros(n)
    out["solver_flagged"] = flagged.any(axis=1)
    out["flagged_nodes"] = flagged.sum(axis=1)
    out["failed_node"] = np.where(flagged.any(axis=1), np.argmax(flagged, axis=1), -1)
    return out, statuses


def fly_task(task: RecedingTask) -> TaskResult:
    """The executor's worker function: the task's flights and their metrics (in float64)."""
    jax.config.update("jax_enable_x64", True)
    engine = engine_for(task.scenario, task.scp)
    maps = _maps_for(task.scenario, task.n_substeps)
    winds = np.asarray(task.winds, dtype=np.float64)
    P = winds.shape[2]
    if task.n_substeps % P:
        raise ValueError(f"wind pieces per interval ({P}) must divide n_substeps")
    winds = np.repeat(winds, task.n_substeps // P, axis=2)  # as tracking.expand_wind
    with warnings.catch_warnings(record=True) as caught:  # handed back, not printed by a worker
        warnings.simplefilter("always")
        flights = [
            fly_receding(engine, task.nominal, w, maps, task.walls, task.warc) for w in winds
        ]
    metrics, statuses = sample_metrics(task.scenario, flights)
    paths = np.stack([f.path[:, :3] for f in flights[: task.keep_paths]] or [np.zeros((0, 3))])
    return TaskResult(
        metrics=metrics,
        statuses=statuses,
        paths=paths[: task.keep_paths],
        warnings=tuple(str(w.message).strip().splitlines()[0] for w in caught),
    )


def evaluate(
    executor: Executor,
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    winds: Mapping[str, np.ndarray],
    n_substeps: int,
    keep_paths: int = 0,
    on_sample: Callable[[int], None] | None = None,
    walls: tuple[HalfSpace, ...] = (),
    warc: bool = False,
) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray, dict[str, int]]:
    """Fly `receding_scp` (with `walls` or `warc`: its variants) through the winds
    (n, N, P, 3) of every wind class on `executor`, in tasks of at most TASK_SAMPLES flights.
    Returns per class the per-sample metrics (n,), the positions along the first `keep_paths`
    flights of the first class, and the count of every node status over all flights ('ok',
    'virtual_control', ...). `on_sample(count)` reports finished flights."""
    nominal = Trajectory(x=np.asarray(nominal.x), u=np.asarray(nominal.u), t=np.asarray(nominal.t))
    tasks, owners = [], []
    for c, (wind_class, w) in enumerate(winds.items()):
        w = np.asarray(w, dtype=np.float64)
        for start in range(0, len(w), TASK_SAMPLES):
            keep = min(keep_paths, len(w)) - start if c == 0 else 0
            task = RecedingTask(
                scenario=scenario,
                scp=scp,
                nominal=nominal,
                winds=w[start : start + TASK_SAMPLES],
                n_substeps=n_substeps,
                keep_paths=int(np.clip(keep, 0, TASK_SAMPLES)),
                walls=tuple(walls),
                warc=warc,
            )
            tasks.append(task)
            owners.append(wind_class)

    def done(result: TaskResult) -> None:
        if on_sample is not None:
            on_sample(len(result.metrics["fuel"]))

    results = executor.map(fly_task, tasks, on_result=done)
    for message in (m for r in results for m in r.warnings):  # raised here, where a run counts
        warnings.warn(message, UserWarning, stacklevel=2)
    metrics: dict[str, dict[str, np.ndarray]] = {}
    for wind_class in winds:
        parts = [r.metrics for r, o in zip(results, owners) if o == wind_class]
        metrics[wind_class] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    kinds, n = np.unique(
        [s.split(" ")[0] for r in results for s in r.statuses.ravel()], return_counts=True
    )
    counts = {str(k): int(c) for k, c in zip(kinds, n)}
    paths = [r.paths for r in results if len(r.paths)]  # only the first class's keep any
    kept = np.concatenate(paths)[:keep_paths] if paths else np.zeros((0, 0, 3))
    return metrics, kept, counts


def evaluate_batched(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    winds: Mapping[str, np.ndarray],
    n_substeps: int,
    keep_paths: int = 0,
    on_sample: Callable[[int], None] | None = None,
    walls: tuple[HalfSpace, ...] = (),
    warc: bool = False,
    settings: RecedingSettings = DEFAULT_SETTINGS,
    paths_of: str | None = None,
) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray, dict[str, int]]:
    """`evaluate` with the batched JAX solver (`jaxscp.batched.receding`) in this process:
    the same per-sample metrics, paths (the first `keep_paths` of class `paths_of`, by default
    the first class) and node-status counts. A node the batched solver flags is flown as
    `RecedingScp` flies it (an unconverged plan is flown, a failed re-solve keeps the previous
    plan) and counted. Every class's winds fly in one batch, in the order given."""
    maps = substep_maps(scenario, n_substeps)
    metrics: dict[str, dict[str, np.ndarray]] = {}
    # Every class's winds in one batch, so that the chunks are full.
    sizes = [len(w) for w in winds.values()]
    wind = jnp.concatenate([expand_wind(jnp.asarray(w, float), n_substeps) for w in winds.values()])
    flights = batched_receding_flights(
        scenario, scp, nominal, wind, maps, settings, walls=tuple(walls), warc=warc
    )
    m = _flight_metrics(scenario, flights)
    every = {f.name: np.asarray(getattr(m, f.name)) for f in dataclasses.fields(m)}
    status = np.asarray(flights.status)
    flagged = status != OK
    every["saturated"] = np.asarray(flights.saturated)
    every["ratio_max"] = np.zeros(len(status))
    every["ratio_peak_node"] = np.zeros(len(status), np.int32)
    every["ratio_max_after_start"] = np.zeros(len(status))
    every["solver_flagged"] = flagged.any(axis=1)
    every["flagged_nodes"] = flagged.sum(axis=1)
    every["failed_node"] = np.where(flagged.any(axis=1), np.argmax(flagged, axis=1), -1)
    bounds = np.cumsum([0, *sizes])
    for c, wind_class in enumerate(winds):
        part = slice(bounds[c], bounds[c + 1])
        metrics[wind_class] = {k: v[part] for k, v in every.items()}
        if on_sample is not None:
            on_sample(sizes[c])
    counts = np.bincount(status.ravel(), minlength=len(STATUSES))
    c = list(winds).index(paths_of) if paths_of is not None else 0
    start = bounds[c]
    stop = start + min(keep_paths, sizes[c])
    kept = np.asarray(flights.path[start:stop, :, :3]) if stop > start else np.zeros((0, 0, 3))
    return metrics, kept, {STATUSES[i]: int(k) for i, k in enumerate(counts) if k}


@dataclasses.dataclass(frozen=True, kw_only=True)
class BatchedTask:
    """One receding strategy's batch for an executor: `evaluate_batched` of every class's
    winds (n, N, P, 3), on `devices` XLA devices. The batch is the unit the batched solver
    flies in this process (its chunks of `settings.chunk` samples iterate until all of them
    converge, so a sample's last digits depend on its chunk): sent whole, it flies the same."""

    scenario: Scenario
    scp: ScpConfig
    nominal: Trajectory  # numpy arrays
    winds: dict[str, np.ndarray]
    n_substeps: int
    keep_paths: int
    walls: tuple[HalfSpace, ...] = ()
    warc: bool = False
    settings: RecedingSettings = DEFAULT_SETTINGS
    devices: int = 1


def fly_batched_task(
    task: BatchedTask,
) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray, dict[str, int]]:
    """The executor's worker function: `evaluate_batched` of the task (float64)."""
    from jaxscp.executor import check_devices

    jax.config.update("jax_enable_x64", True)
    check_devices(task.devices)
    return evaluate_batched(
        task.scenario,
        task.scp,
        task.nominal,
        task.winds,
        task.n_substeps,
        task.keep_paths,
        walls=task.walls,
        warc=task.warc,
        settings=task.settings,
    )


def _flight_metrics(scenario: Scenario, flights):
    """The per-sample metrics of batched receding flights."""
    return batch_flight_metrics(
        scenario, flights.x, flights.u_start, flights.u_end, flights.path[..., :3]
    )


def clearance_score(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    n_substeps: int,
    walls: tuple[HalfSpace, ...] = (),
    warc: bool = False,
    settings: RecedingSettings = DEFAULT_SETTINGS,
) -> Callable[[np.ndarray], np.ndarray]:
    """The black-box score of `jaxscp.montecarlo.falsify` for a receding variant flown by the
    batched solver: winds (n, N, P, 3) -> each flight's min path clearance (n,), m."""
    maps = substep_maps(scenario, n_substeps)

    def score(winds: np.ndarray) -> np.ndarray:
        wind = expand_wind(jnp.asarray(winds, float), n_substeps)
        flights = batched_receding_flights(
            scenario, scp, nominal, wind, maps, settings, walls=tuple(walls), warc=warc
        )
        return np.asarray(_flight_metrics(scenario, flights).min_clearance_path)

    return score
