"""`evaluate`: controllers flown through the same sampled bounded winds, vmapped, and their
per-sample results and summary statistics."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxscp.config import ConfigError, Scenario, WindConfig, axis_indices
from jaxscp.control import Affine, Controller

if TYPE_CHECKING:
    import pandas as pd

    from jaxscp.trajectory import Trajectory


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
        from jaxscp.montecarlo.stats import summary_row, summary_table

        rows = [
            summary_row(name, wind_class, self.channel, self.w_max, m, name in self.funnels)
            for wind_class, per_controller in self.samples.items()
            for name, m in per_controller.items()
        ]
        return summary_table(rows)

    def frame(self, controller: str, wind_class: str) -> pd.DataFrame:
        """The per-sample metrics of one controller in one wind class, a row per sample."""
        import pandas as pd

        return pd.DataFrame(dict(self.samples[wind_class][controller]))


def _is_funnel(controller: Any) -> bool:
    """A funnel (`jaxscp.funnel.Funnel`, or `load_funnel`'s form of a funnel.npz)."""
    return all(hasattr(controller, a) for a in ("x_nom", "u_nom", "Q", "c", "gains"))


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
) -> Evaluation:
    """Fly every controller (name -> `Controller`, or a funnel: its feedback about its own
    nominal, with containment ratios and escapes) about `nominal` through n winds of each
    class, ||w(t)|| <= wind.w_max along wind.axes, sample i of a class drawn from a key folded
    from (seed, the class's name, i): the same winds for every controller, and those of a
    Monte Carlo study with the same seed. Collision verdicts are exact in continuous time
    (`exactness`: see `rollout.evaluate`). Arrays are float64 when JAX's x64 mode is on,
    float32 otherwise."""
    import jax
    import jax.numpy as jnp

    from jaxscp.montecarlo import rollout
    from jaxscp.montecarlo.section import named_key
    from jaxscp.wind import WIND_CLASSES, WindSpec, sample_wind

    classes = (wind_classes,) if isinstance(wind_classes, str) else tuple(wind_classes)
    if not controllers:
        raise ConfigError("controllers: give at least one (name -> Controller)")
    for name, controller in controllers.items():
        if not (isinstance(controller, Controller) or _is_funnel(controller)):
            raise ConfigError(
                f"controllers[{name!r}]: must be a jaxscp.Controller or a funnel, "
                f"got {type(controller)}"
            )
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
    dtype = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
    axes = axis_indices(wind.axes)
    spec = WindSpec(
        w_max=wind.w_max,
        axes=axes,
        n_intervals=scenario.n_intervals,
        n_substeps=n_substeps,
        dt=scenario.dt,
        extreme_fraction=extreme_fraction,
    )
    plant = rollout.make_plant(scenario, n_substeps, axes)
    ref = rollout.reference(scenario, nominal.x, nominal.u, dtype)
    flights = {}
    for name, c in controllers.items():
        if _is_funnel(c):
            funnel_ref = rollout.reference(scenario, c.x_nom, c.u_nom, dtype, c)
            flights[name] = (funnel_ref, Affine.funnel(c.gains).as_policy(dtype), True)
        elif isinstance(c, Affine):
            flights[name] = (ref, c.as_policy(dtype), False)
        else:
            flights[name] = (ref, rollout.ControllerPolicy(c), False)
    samples: dict[str, Any] = {}
    for wind_class in classes:
        key = named_key(seed, "wind", wind_class)

        def batch(idx, key=key, wind_class=wind_class):
            winds = sample_wind(key, jnp.asarray(idx), wind_class, spec, dtype)
            return winds, jnp.zeros((len(idx), 6), dtype)

        samples[wind_class] = rollout.evaluate(
            plant, flights, batch, n, chunk_size, label=wind_class, exactness=exactness
        )
    funnels = tuple(name for name, c in controllers.items() if _is_funnel(c))
    return Evaluation(
        samples=samples, channel=scenario.wind_channel, w_max=wind.w_max, funnels=funnels
    )
