"""`evaluate`: controllers flown through the same sampled bounded winds, vmapped, and their
per-sample results and summary statistics."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxscp.config import ConfigError, Scenario, ScpConfig, WindAxes, WindConfig
from jaxscp.control import Affine, Controller

if TYPE_CHECKING:
    import pandas as pd

    from jaxscp.executor import Executor
    from jaxscp.scp import HalfSpace
    from jaxscp.trajectory import Trajectory
    from jaxscp.wind import WindSpec


RECEDING_BACKENDS = ("batched", "cvxpy")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Receding:
    """Receding-horizon SCP as a controller of `evaluate` (thesis 6.4-6.5): at every node the
    SCP re-solved over the remaining horizon from the observed state, warm-started from the
    previous plan, with soft `walls` or WARC's drift correction. Flown by the batched JAX
    solver (`backend="batched"`, `jaxscp.batched.receding`) or by the cvxpy engine one flight
    at a time on the evaluation's executor ("cvxpy", the reference). Its rows add the solver
    columns: samples with a node not converged, and such nodes in all."""

    scp: ScpConfig = dataclasses.field(default_factory=ScpConfig)
    walls: tuple[HalfSpace, ...] = ()  # soft walls normal . p <= offset + eps (thesis 6.5.1)
    warc: bool = False  # WARC: the observed drift added to every re-solve (thesis 6.5.2)
    backend: str = "batched"

    def __post_init__(self) -> None:
        if self.backend not in RECEDING_BACKENDS:
            raise ConfigError(
                f"backend: must be one of {', '.join(RECEDING_BACKENDS)}, got {self.backend!r}"
            )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Evaluation:
    """Per-sample metrics (`rollout.SampleMetrics` fields, arrays (n,)) of every controller in
    every wind class, all flown through the same n winds of a class."""

    samples: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]]  # class -> controller -> metric
    channel: str  # the scenario's wind channel
    w_max: float  # m/s (drift) or m/s^2 (force)
    funnels: tuple[str, ...] = ()  # the controllers that are funnels (containment columns)

    def summary(self) -> pd.DataFrame:
        """One row per controller and wind class: collisions with Clopper-Pearson intervals,
        fuel, terminal error and clearance statistics (the Monte Carlo summary's columns)."""
        import pandas as pd

        from jaxscp.montecarlo.stats import summary_row, summary_table
        from jaxscp.montecarlo.tracking import FLAG_COLUMNS, flag_columns

        per_row = [
            (summary_row(name, wind_class, self.channel, self.w_max, m, name in self.funnels), m)
            for wind_class, per_controller in self.samples.items()
            for name, m in per_controller.items()
        ]
        table = summary_table([row for row, _ in per_row])
        if any("solver_flagged" in m for _, m in per_row):  # a receding controller's columns
            flags = [flag_columns(m) for _, m in per_row]
            for c in FLAG_COLUMNS:
                table[c] = pd.array([f[c] for f in flags], dtype="Int64")
        return table

    def comparisons(self, pairs: Sequence[tuple[str, str]] | None = None) -> pd.DataFrame:
        """Paired comparisons per wind class (every pair, or `pairs`): the exact McNemar test on
        the collision outcomes and the paired fuel difference with its interval
        (`montecarlo.compare`); valid because every controller met the same winds."""
        from jaxscp.montecarlo.compare import compare

        return compare(self.samples, pairs)

    def frame(self, controller: str, wind_class: str) -> pd.DataFrame:
        """The per-sample metrics of one controller in one wind class, a row per sample."""
        import pandas as pd

        return pd.DataFrame(dict(self.samples[wind_class][controller]))


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Setup:
    """What a process needs to fly chunks of an evaluation (picklable)."""

    scenario: Scenario
    x_nom: np.ndarray  # (N + 1, 6)
    u_nom: np.ndarray  # (N + 1, 3), N
    controllers: dict[str, Any]
    spec: WindSpec
    seed: int
    x64: bool  # JAX's x64 mode in the process that asked

    def flights(self) -> tuple[Any, dict[str, tuple]]:
        """The plant and the flights (reference, policy, with_ratio) of `rollout.evaluate`."""
        import jax.numpy as jnp

        from jaxscp.montecarlo import rollout

        dtype = jnp.float64 if self.x64 else jnp.float32
        plant = rollout.make_plant(self.scenario, self.spec.n_substeps, self.spec.axes)
        ref = rollout.reference(self.scenario, self.x_nom, self.u_nom, dtype)
        flights = {}
        for name, c in self.controllers.items():
            if _is_funnel(c):
                funnel_ref = rollout.reference(self.scenario, c.x_nom, c.u_nom, dtype, c)
                flights[name] = (funnel_ref, Affine.funnel(c.gains).as_policy(dtype), True)
            elif isinstance(c, Affine):
                flights[name] = (ref, c.as_policy(dtype), False)
            else:
                flights[name] = (ref, rollout.ControllerPolicy(c), False)
        return plant, flights

    def batch(self, wind_class: str) -> Callable:
        """`batch(indices)` -> (winds, eta0 = 0): sample i from fold_in(class key, i)."""
        import jax.numpy as jnp

        from jaxscp.montecarlo.section import wind_batch

        return wind_batch(
            self.seed, wind_class, self.spec, jnp.float64 if self.x64 else jnp.float32
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Piece:
    """One chunk of an evaluation: samples start..stop - 1 of a class, flown padded to `size`
    (the in-process chunk's shape) on `devices` XLA devices. `setup` is anything picklable
    with `flights()` -> (plant, flights), `batch(wind_class)` and `x64` (`_Setup`, or the
    Monte Carlo section's linear strategies)."""

    setup: Any
    wind_class: str
    start: int
    stop: int
    size: int
    exactness: str
    devices: int


_BUILT: dict[bytes, tuple] = {}  # pickled setup's digest -> its (plant, flights), per process


def _built(setup: Any) -> tuple:
    """`setup.flights()`, built once per process for every piece of the same setup."""
    import hashlib
    import pickle

    key = hashlib.sha256(pickle.dumps(setup)).digest()
    if key not in _BUILT:
        if len(_BUILT) >= 4:
            _BUILT.pop(next(iter(_BUILT)))
        _BUILT[key] = setup.flights()
    return _BUILT[key]


def _fly_piece(piece: _Piece) -> Any:
    """`rollout.fly_samples` of one chunk, in whatever process runs it."""
    import jax

    from jaxscp.executor import check_devices
    from jaxscp.montecarlo import rollout

    if piece.setup.x64:
        jax.config.update("jax_enable_x64", True)
    check_devices(piece.devices)
    plant, flights = _built(piece.setup)
    batch = piece.setup.batch(piece.wind_class)
    return rollout.fly_samples(
        plant,
        flights,
        batch,
        piece.start,
        piece.stop,
        piece.size,
        piece.exactness,
        label=piece.wind_class,
        pad_to=piece.size,
    )


def fly_pieces(
    executor: Executor,
    setup: Any,
    plant: Any,
    flights: Mapping[str, tuple],
    wind_class: str,
    n: int,
    chunk_size: int,
    exactness: str = "verdicts",
    on_samples: Callable[[int], None] | None = None,
    label: str = "",
) -> dict[str, dict[str, np.ndarray]]:
    """`rollout.evaluate` of `setup`'s flights (here `plant`, `flights`) through n samples of
    a wind class, its chunks (the in-process chunks: `chunk_size` samples per device) flown
    on `executor` and the flagged verdicts made exact here: the same results.
    `on_samples(count)` reports each chunk's samples as it arrives."""
    import jax

    from jaxscp.montecarlo import rollout

    devices = jax.device_count()
    pieces = [
        _Piece(
            setup=setup,
            wind_class=wind_class,
            start=int(idx[0]),
            stop=min(int(idx[-1]) + 1, n),
            size=len(idx),
            exactness=exactness,
            devices=devices,
        )
        for idx in rollout.chunks(n, chunk_size * devices, devices)
    ]

    sizes = iter([p.stop - p.start for p in pieces])  # results arrive in piece order

    def done(_: Any) -> None:
        if on_samples is not None:
            on_samples(next(sizes))

    flown = executor.map(_fly_piece, pieces, on_result=done)
    return rollout.refine(plant, flights, flown, exactness, label or wind_class)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecordedFlight:
    """One flight flown by the evaluator's kernel, with its path recorded."""

    t: np.ndarray  # (N S + 1,), s: the start and every sub-step end
    x: np.ndarray  # (N S + 1, 6): position (m), velocity (m/s) at those times
    u_start: np.ndarray  # (N, 3), N: each interval's applied (saturated) ramp start
    u_end: np.ndarray  # (N, 3), N: and end
    metrics: Mapping[str, float]  # `rollout.SampleMetrics` of the flight (sampled clearance)


def fly(
    controller: Any,
    scenario: Scenario,
    nominal: Trajectory,
    wind: Any,
    *,
    n_substeps: int = 20,
    wind_axes: str | WindAxes = "xyz",
) -> RecordedFlight:
    """Fly one controller (a `Controller` or a funnel) through `wind` (N, P, 3): held over P
    equal parts of every interval (P divides n_substeps), along `wind_axes` (letters such as
    "y", or a `WindAxes`); the same kernel as `evaluate`, so its metrics are those `evaluate`
    gives this wind (clearance at the sub-step ends)."""
    import jax
    import jax.numpy as jnp

    from jaxscp.montecarlo import rollout
    from jaxscp.wind import WindSpec

    axes = wind_axes if isinstance(wind_axes, WindAxes) else WindAxes.parse(wind_axes)
    wind = np.asarray(wind, dtype=float)
    N = scenario.n_intervals
    if wind.ndim != 3 or wind.shape[0] != N or wind.shape[2] != 3 or n_substeps % wind.shape[1]:
        raise ConfigError(
            f"wind: needs shape ({N}, P, 3) with P dividing n_substeps = {n_substeps}, "
            f"got {wind.shape}"
        )
    if not np.all(np.isfinite(wind)):
        raise ConfigError("wind: must be finite")
    setup = _Setup(
        scenario=scenario,
        x_nom=np.asarray(nominal.x, dtype=float),
        u_nom=np.asarray(nominal.u, dtype=float),
        controllers={"flight": controller},
        spec=WindSpec.along(
            axes,
            scenario,
            w_max=float(np.max(np.linalg.norm(wind, axis=-1))),
            n_substeps=n_substeps,
        ),
        seed=0,
        x64=bool(jax.config.read("jax_enable_x64")),
    )
    plant, flights = setup.flights()
    ref, policy, with_ratio = flights["flight"]
    if not _is_funnel(controller):
        _check_controller("flight", controller, ref)
    dtype = ref.x_nom.dtype
    w = jnp.asarray(wind, dtype)[None]
    metrics, rec = rollout.fly_batch(
        plant, ref, policy, w, jnp.zeros((1, 6), dtype), with_ratio, record=True
    )
    states = np.asarray(rec["states"][0], dtype=float).reshape(N * n_substeps, 6)
    return RecordedFlight(
        t=scenario.dt * np.arange(N * n_substeps + 1) / n_substeps,
        x=np.vstack([np.asarray(ref.x_nom[0], dtype=float), states]),
        u_start=np.asarray(rec["u_start"][0], dtype=float),
        u_end=np.asarray(rec["u_end"][0], dtype=float),
        metrics={k: v[0].item() for k, v in metrics.to_numpy().items()},
    )


def _check_controller(name: str, controller: Controller, ref: Any) -> None:
    """One traced step of the controller (no computation): a ConfigError naming it if it
    fails, gives ramps other than two (3,) forces, or changes its memory's shapes."""
    import jax

    from jaxscp.montecarlo import rollout

    x = jax.ShapeDtypeStruct((6,), ref.x_nom.dtype)
    k = jax.ShapeDtypeStruct((), "int32")
    policy = rollout.ControllerPolicy(controller)
    try:
        memory = jax.eval_shape(lambda p, x0: p.controller.init(x0), policy, x)
        ramp, after = jax.eval_shape(
            lambda p, k, x, m: p.controller.step(k, x, m, ref), policy, k, x, memory
        )
    except Exception as err:
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ConfigError(f"controllers[{name!r}]: init/step failed: {reason}") from None
    shapes = jax.tree.map(lambda a: (a.shape, str(a.dtype)), ramp)
    if not (isinstance(ramp, tuple) and len(ramp) == 2 and all(s[0] == (3,) for s in shapes)):
        raise ConfigError(
            f"controllers[{name!r}]: step must return ((u_start (3,), u_end (3,)), memory), "
            f"got a ramp of {shapes}"
        )
    before = jax.tree.map(lambda a: a.shape, memory)
    if jax.tree.structure(memory) != jax.tree.structure(after) or before != jax.tree.map(
        lambda a: a.shape, after
    ):
        raise ConfigError(
            f"controllers[{name!r}]: step must return its memory with init's shapes "
            f"{before}, got {jax.tree.map(lambda a: a.shape, after)}"
        )


def _is_funnel(controller: Any) -> bool:
    """A funnel (`jaxscp.funnel.Funnel`, or `load_funnel`'s form of a funnel.npz)."""
    return all(hasattr(controller, a) for a in ("x_nom", "u_nom", "Q", "c", "gains"))


def _check_receding(name: str, controller: Receding, scenario: Scenario) -> None:
    """ConfigError naming the controller where its solver cannot fly the scenario."""
    import jax

    if not jax.config.read("jax_enable_x64"):
        raise ConfigError(f"controllers[{name!r}]: receding SCP needs jax_enable_x64 (float64)")
    if controller.backend == "batched":
        from jaxscp.batched.receding import check_supported

        try:
            check_supported(scenario, controller.scp)
        except ConfigError as err:
            raise ConfigError(f"controllers[{name!r}]: {err}") from None


def _fly_receding(
    controller: Receding,
    setup: _Setup,
    nominal: Trajectory,
    wind_class: str,
    n: int,
    executor: Executor | None,
) -> dict[str, np.ndarray]:
    """The per-sample metrics (and solver columns) of a `Receding` controller through samples
    0..n-1 of the class: the winds every other controller meets."""
    from jaxscp.executor import LocalExecutor
    from jaxscp.montecarlo import receding

    wind, _ = setup.batch(wind_class)(np.arange(n))
    winds = {wind_class: np.asarray(wind, dtype=np.float64)}
    options = dict(walls=tuple(controller.walls), warc=controller.warc)
    S, scenario, scp = setup.spec.n_substeps, setup.scenario, controller.scp
    if controller.backend == "batched" and executor is None:
        return receding.evaluate_batched(scenario, scp, nominal, winds, S, **options)[0][wind_class]
    if controller.backend == "batched":  # the batch whole, as the Monte Carlo section sends it
        import jax

        from jaxscp.trajectory import Trajectory

        task = receding.BatchedTask(
            scenario=scenario,
            scp=scp,
            nominal=Trajectory(x=setup.x_nom, u=setup.u_nom, t=np.asarray(nominal.t)),
            winds=winds,
            n_substeps=S,
            keep_paths=0,
            devices=len(jax.devices()),
            **options,
        )
        return executor.map(receding.fly_batched_task, [task])[0][0][wind_class]
    with LocalExecutor(1) if executor is None else contextlib.nullcontext(executor) as ex:
        return receding.evaluate(ex, scenario, scp, nominal, winds, S, **options)[0][wind_class]


def evaluate(
    controllers: Mapping[str, Any],
    scenario: Scenario,
    nominal: Trajectory,
    *,
    wind: WindConfig,
    wind_classes: str | Sequence[str] = "piecewise_interval",
    n: int = 10_000,
    seed: int = 0,
    n_substeps: int = 20,
    extreme_fraction: float = 0.5,
    chunk_size: int = 10_000,
    exactness: str = "verdicts",
    executor: Executor | None = None,
) -> Evaluation:
    """Fly every controller (name -> `Controller`; a funnel: its feedback about its own
    nominal, with containment ratios and escapes; or `Receding`, re-solving the SCP at every
    node) about `nominal` through n winds of each class, ||w(t)|| <= wind.w_max along
    wind.axes, sample i of a class drawn from a key folded
    from (seed, the class's name, i): the same winds for every controller, and those of a
    Monte Carlo study with the same seed. Collision verdicts are exact in continuous time
    (`exactness`: see `rollout.evaluate`). Arrays are float64 when JAX's x64 mode is on,
    float32 otherwise.

    `executor` (`jaxscp.executor`: a local process pool or a dask.distributed cluster) flies
    the chunks of `chunk_size` samples where it runs them, and this process joins them and
    makes the flagged verdicts exact: the results equal the in-process ones. Its workers must
    be able to unpickle the controllers (a process pool imports their module; dask pickles
    them by value)."""
    import jax

    from jaxscp.montecarlo import rollout
    from jaxscp.wind import WIND_CLASSES, WindSpec

    classes = (wind_classes,) if isinstance(wind_classes, str) else tuple(wind_classes)
    if not controllers:
        raise ConfigError("controllers: give at least one (name -> Controller)")
    for name, controller in controllers.items():
        if not isinstance(controller, Controller | Receding) and not _is_funnel(controller):
            raise ConfigError(
                f"controllers[{name!r}]: must be a jaxscp.Controller, a funnel or a "
                f"jaxscp.Receding, got {type(controller)}"
            )
        if isinstance(controller, Receding):
            _check_receding(name, controller, scenario)
    unknown = [c for c in classes if c not in WIND_CLASSES]
    if unknown or not classes:
        raise ConfigError(
            f"wind_classes: unknown {unknown or 'none given'} (known: {', '.join(WIND_CLASSES)})"
        )
    if n < 1 or chunk_size < 1:
        raise ConfigError(f"n, chunk_size: must be >= 1, got {n}, {chunk_size}")
    if np.shape(nominal.x) != (scenario.n_intervals + 1, 6):
        raise ConfigError(
            f"nominal: needs {scenario.n_intervals + 1} nodes of 6 states, "
            f"got {np.shape(nominal.x)}"
        )
    setup = _Setup(
        scenario=scenario,
        x_nom=np.asarray(nominal.x, dtype=float),
        u_nom=np.asarray(nominal.u, dtype=float),
        controllers={k: c for k, c in controllers.items() if not isinstance(c, Receding)},
        spec=WindSpec.along(
            wind.directions,
            scenario,
            w_max=wind.w_max,
            n_substeps=n_substeps,
            extreme_fraction=extreme_fraction,
        ),
        seed=seed,
        x64=bool(jax.config.read("jax_enable_x64")),
    )
    plant, flights = setup.flights()
    for name, c in setup.controllers.items():
        if not _is_funnel(c):
            _check_controller(name, c, flights[name][0])
    samples: dict[str, Any] = {}
    for wind_class in classes:
        receding = {
            name: _fly_receding(c, setup, nominal, wind_class, n, executor)
            for name, c in controllers.items()
            if isinstance(c, Receding)
        }
        if not flights:
            samples[wind_class] = receding
        elif executor is None:
            samples[wind_class] = rollout.evaluate(
                plant,
                flights,
                setup.batch(wind_class),
                n,
                chunk_size,
                label=wind_class,
                exactness=exactness,
            )
        else:
            samples[wind_class] = fly_pieces(
                executor, setup, plant, flights, wind_class, n, chunk_size, exactness
            )
        samples[wind_class] = {  # in the order the controllers were given
            name: receding[name] if name in receding else samples[wind_class][name]
            for name in controllers
        }
    funnels = tuple(name for name, c in controllers.items() if _is_funnel(c))
    return Evaluation(
        samples=samples, channel=scenario.wind_channel, w_max=wind.w_max, funnels=funnels
    )
