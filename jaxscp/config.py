"""Frozen, keyword-only configuration: scenario, SCP settings, and a strict mapping loader."""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from jaxscp.obstacles import SHAPES, Cylinder, Obstacle, Sphere, obstacle_from_mapping

T = TypeVar("T")

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


# Every number in a study, in SI units, is at most this in magnitude: far beyond any physical
# value of a quadrotor study, and far from where products and squares overflow.
MAGNITUDE_LIMIT = 1.0e9


class ConfigError(ValueError):
    """A configuration value is missing, unknown or invalid; the message names the field."""


def _fail(path: str, message: str) -> typing.NoReturn:
    raise ConfigError(f"{path}: {message}")


def _convert(value: Any, annotation: Any, path: str) -> Any:
    """Convert a TOML/JSON value to `annotation`, raising ConfigError naming `path`."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) > 1 and set(inner) <= set(SHAPES.values()):  # `shape` picks the class
            return obstacle_from_mapping(value, path)
        return _convert(value, inner[0], path)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            _fail(path, f"expected a table, got {type(value).__name__}")
        return from_mapping(annotation, value, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            _fail(path, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(path, f"expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is typing.Literal:
        if value not in args:
            _fail(path, f"must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(path, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            _fail(path, f"must be finite, got {value!r}")
        if abs(value) > MAGNITUDE_LIMIT:
            _fail(path, f"must be at most {MAGNITUDE_LIMIT:g} in magnitude, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(path, f"expected an integer, got {value!r}")
        if abs(value) > MAGNITUDE_LIMIT:
            _fail(path, f"must be at most {MAGNITUDE_LIMIT:g} in magnitude, got {value!r}")
        return int(value)
    if annotation is bool:
        if not isinstance(value, bool):
            _fail(path, f"expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            _fail(path, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {annotation!r} at {path}")


def from_mapping(cls: type[T], data: Mapping[str, Any], path: str | None = None) -> T:
    """Build the frozen dataclass `cls` from a mapping; unknown or missing keys are errors."""
    path = path or cls.__name__
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        _fail(f"{path}.{unknown[0]}", f"unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], f"{path}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            _fail(f"{path}.{name}", "missing required field")
    try:
        return cls(**kwargs)
    except ConfigError as err:
        if str(err).startswith(path):
            raise
        raise ConfigError(f"{path}.{err}") from None


def to_mapping(obj: Any) -> Any:
    """JSON-ready form of a config dataclass (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_mapping(v) for v in obj]
    return obj


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """The planning problem: vehicle, boundary states, time grid, obstacles and limits."""

    mass: float = 1.0  # kg
    gravity: Vec3 = (0.0, 0.0, -9.81)  # m/s^2
    x_init: Vec6  # (m, m/s)
    x_final: Vec6  # (m, m/s)
    n_intervals: int  # N; the grid has N + 1 nodes
    dt: float  # s, node spacing
    # spheres and vertical cylinders to avoid, each a table (see [[scenario.obstacles]])
    obstacles: tuple[Obstacle, ...] = ()
    u_min: Vec3  # N, per-axis force box
    u_max: Vec3  # N
    x_min: Vec6  # (m, m/s), state box
    x_max: Vec6
    u_init: Vec3 | None = None  # N, control at the first node (thesis 3.2: T(0) = T_i)
    u_final: Vec3 | None = None  # N, control at the last node (T(tf) = T_f)
    thrust_min: float | None = None  # N, lower bound on the magnitude proxy sigma
    thrust_max: float | None = None  # N, upper bound on ||u||
    tilt_max_deg: float | None = None  # deg, thrust cone about +z
    wind_channel: typing.Literal["drift", "force", "drag"] = "drift"
    drag: float = 0.0  # kg/s, linear drag c in v' = u/m + g - (c/m)(v - w) ("drag" channel)

    def __post_init__(self) -> None:
        if not self.mass > 0:
            raise ConfigError(f"mass: must be > 0, got {self.mass}")
        if not self.drag >= 0:
            raise ConfigError(f"drag: must be >= 0 (kg/s), got {self.drag}")
        if self.drag > 0 and self.wind_channel != "drag":
            raise ConfigError(
                f"drag: {self.drag} kg/s needs wind_channel = 'drag' (got {self.wind_channel!r})"
            )
        if self.n_intervals < 1:
            raise ConfigError(f"n_intervals: must be >= 1, got {self.n_intervals}")
        if not self.dt > 0:
            raise ConfigError(f"dt: must be > 0, got {self.dt}")
        lo, hi = np.array(self.u_min), np.array(self.u_max)
        if np.any(lo >= hi):
            raise ConfigError("u_min: must be below u_max on every axis")
        if np.any(np.array(self.x_min) > np.array(self.x_max)):
            raise ConfigError("x_min: must not exceed x_max on any axis")
        hover = self.hover_force
        if np.any(hover < lo) or np.any(hover > hi):
            raise ConfigError(
                f"u_max: the control box [{self.u_min}, {self.u_max}] N cannot hold hover "
                f"force {tuple(hover.round(3))} N"
            )
        for name in ("u_init", "u_final"):
            u = getattr(self, name)
            if u is not None and (np.any(np.array(u) < lo) or np.any(np.array(u) > hi)):
                raise ConfigError(f"{name}: outside the control box")
        if self.thrust_max is not None and not self.thrust_max > np.linalg.norm(hover):
            raise ConfigError(
                f"thrust_max: {self.thrust_max} N is below hover thrust "
                f"{np.linalg.norm(hover):.3f} N"
            )
        if self.thrust_min is not None and self.thrust_max is not None:
            if not 0 <= self.thrust_min < self.thrust_max:
                raise ConfigError("thrust_min: must satisfy 0 <= thrust_min < thrust_max")
        if self.tilt_max_deg is not None and not 0 < self.tilt_max_deg < 90:
            raise ConfigError(f"tilt_max_deg: must lie in (0, 90), got {self.tilt_max_deg}")
        for name in ("x_init", "x_final"):
            x = np.array(getattr(self, name))
            if np.any(x < np.array(self.x_min)) or np.any(x > np.array(self.x_max)):
                raise ConfigError(f"{name}: outside the state box")
            for j, obstacle in enumerate(self.obstacles):
                if isinstance(obstacle, Sphere):
                    d = np.linalg.norm(x[:3] - np.array(obstacle.center))
                    if d <= obstacle.radius:
                        raise ConfigError(
                            f"{name}: position {tuple(x[:3])} lies inside obstacles[{j}] "
                            f"(distance {d:.3f} m <= radius {obstacle.radius} m)"
                        )
                elif (sd := float(obstacle.signed_distance(x[:3]))) <= 0:
                    raise ConfigError(
                        f"{name}: position {tuple(x[:3])} lies inside obstacles[{j}] "
                        f"(a cylinder; signed distance {sd:.3f} m <= 0)"
                    )

    @property
    def hover_force(self) -> np.ndarray:
        """Force (N) that cancels gravity."""
        return -self.mass * np.array(self.gravity)

    @property
    def t_final(self) -> float:
        return self.n_intervals * self.dt

    def _spheres_only(self, what: str) -> tuple[Sphere, ...]:
        for j, obstacle in enumerate(self.obstacles):
            if not isinstance(obstacle, Sphere):
                raise ConfigError(
                    f"scenario.obstacles[{j}]: a {type(obstacle).__name__.lower()}, but "
                    f"{what} is defined for spheres only (see jaxscp.obstacles)"
                )
        return self.obstacles

    @property
    def centers(self) -> np.ndarray:
        """Sphere centres, shape (J, 3), m; ConfigError if an obstacle is not a sphere."""
        spheres = self._spheres_only("Scenario.centers")
        return np.array([s.center for s in spheres], dtype=float).reshape(-1, 3)

    @property
    def radii(self) -> np.ndarray:
        """Sphere radii, shape (J,), m; ConfigError if an obstacle is not a sphere."""
        return np.array([s.radius for s in self._spheres_only("Scenario.radii")], dtype=float)

    @property
    def spheres(self) -> tuple[Sphere, ...]:
        """The obstacles that are spheres, in order."""
        return tuple(o for o in self.obstacles if isinstance(o, Sphere))

    @property
    def cylinders(self) -> tuple[Cylinder, ...]:
        """The obstacles that are cylinders, in order."""
        return tuple(o for o in self.obstacles if isinstance(o, Cylinder))

    def times(self) -> np.ndarray:
        """Node times, shape (N + 1,), s."""
        return self.dt * np.arange(self.n_intervals + 1)


@dataclass(frozen=True, kw_only=True)
class ScpConfig:
    """Weights, trust region, tolerances and solver of the SCP engine."""

    solver: typing.Literal["CLARABEL", "ECOS"] = "CLARABEL"
    obstacle_linearization: typing.Literal["signed_distance", "barrier"] = "signed_distance"
    w_trust: float = 0.01  # weight of ||x - x_ref||^2 + ||u - u_ref||^2
    w_fuel: float = 1.0  # weight of sum_k ||u_k||_2
    w_slack: float = 1.0e4  # weight of sum nu_obs^2
    w_virtual: float = 1.0e4  # weight of ||nu_dyn||_1
    w_terminal: float = 1.0e2  # weight of ||x_N - x_f||^2
    w_wall: float = 1.0e2  # weight of half-space wall slack epsilon
    w_terminal_exact: float = 1.0e3  # weight of ||x_N - x_f||_1 under terminal = "exact"
    trust_radius: float = 4.0  # m, l1 bound on each node's position step
    max_iterations: int = 60
    tol_step: float = 1.0e-3  # max_k max(||x_k - x_ref_k||_inf, ||u_k - u_ref_k||_inf)
    tol_cost: float = 1.0e-7  # relative change of the fuel between two iterations
    tol_virtual: float = 1.0e-6  # ||nu_dyn||_1
    points_per_interval: int = 4  # intermediate obstacle checks strictly inside each interval
    clearance_buffer: float = 0.05  # m added to every radius inside the planner only
    tie_break_direction: Vec3 = (0.0, 1.0, 0.0)  # push-out direction at a sphere's centre
    terminal: typing.Literal["hard", "soft"] = "hard"

    def __post_init__(self) -> None:
        weights = ("w_trust", "w_fuel", "w_slack", "w_virtual", "w_terminal", "w_wall")
        for name in (*weights, "w_terminal_exact"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name}: must be >= 0")
        if not self.trust_radius > 0:
            raise ConfigError(f"trust_radius: must be > 0, got {self.trust_radius}")
        if self.max_iterations < 1:
            raise ConfigError("max_iterations: must be >= 1")
        if not (self.tol_step > 0 and self.tol_virtual > 0 and self.tol_cost > 0):
            raise ConfigError("tol_step: tolerances must be > 0")
        if self.points_per_interval < 0:
            raise ConfigError("points_per_interval: must be >= 0")
        if not self.clearance_buffer >= 0:
            raise ConfigError("clearance_buffer: must be >= 0")
        if np.linalg.norm(self.tie_break_direction) == 0:
            raise ConfigError("tie_break_direction: must be non-zero")


AXES = {"x": 0, "y": 1, "z": 2}  # wind axis letters
W_MAX_LIMIT = 1.0e3  # m/s or m/s^2: far beyond any wind a quadrotor study needs


@dataclass(frozen=True, kw_only=True)
class WindAxes:
    """The axes the wind blows along, jaxscp's one description of them: parsed once from a
    study's letters ("y", "xy"), read as the integer axes the vmapped kernel and the wind
    sampler take (`indices`) or as the direction basis W the funnel uses (`basis`)."""

    indices: tuple[int, ...] = (0, 1, 2)  # distinct and sorted, of 0 (x), 1 (y), 2 (z)

    def __post_init__(self) -> None:
        if not self.indices or tuple(sorted(set(self.indices) & {0, 1, 2})) != self.indices:
            raise ValueError(
                f"indices: must be distinct sorted axes of (0, 1, 2), got {self.indices}"
            )

    @classmethod
    def parse(cls, letters: str, field: str = "wind_axes") -> WindAxes:
        """The axes of distinct letters of 'xyz' in any order; ConfigError naming `field`."""
        if (
            not isinstance(letters, str)
            or not letters
            or any(a not in AXES for a in letters)
            or len(set(letters)) != len(letters)
        ):
            raise ConfigError(f"{field}: must be distinct letters of 'xyz', got {letters!r}")
        return cls(indices=tuple(sorted(AXES[a] for a in letters)))

    @classmethod
    def of(cls, axes: typing.Iterable[int], field: str = "axes") -> WindAxes:
        """The axes of integer axes (repeats and order ignored); ValueError naming `field`
        unless they are a non-empty subset of (0, 1, 2)."""
        axes = tuple(axes)
        if not axes or any(a not in (0, 1, 2) for a in axes):
            raise ValueError(f"{field}: must be a non-empty subset of (0, 1, 2), got {axes}")
        return cls(indices=tuple(sorted(set(axes))))

    @property
    def basis(self) -> np.ndarray:
        """The direction basis W (3, m): the identity's columns of the axes, in x, y, z order."""
        return np.eye(3)[:, list(self.indices)]


def wind_directions(field: str) -> functools.cached_property[WindAxes]:
    """A config's `directions`: the `WindAxes` its letters field `field` names, parsed once
    (a ConfigError naming `field` unless they are distinct letters of 'xyz')."""

    def directions(self: Any) -> WindAxes:
        return WindAxes.parse(getattr(self, field), field)

    return functools.cached_property(directions)


@dataclass(frozen=True, kw_only=True)
class WindConfig:
    """A study's wind bound, the `[wind]` table: ||w(t)||_2 <= w_max along `axes`; the
    funnel certifies against it and the Monte Carlo samples within it."""

    w_max: float  # m/s (drift channel) or m/s^2 (force channel)
    axes: str = "y"  # axis letters the wind blows along, e.g. "y" or "xy"

    def __post_init__(self) -> None:
        if not 0 <= self.w_max <= W_MAX_LIMIT:
            raise ConfigError(
                f"w_max: must lie in [0, {W_MAX_LIMIT:g}] (m/s or m/s^2), got {self.w_max}"
            )
        _ = self.directions  # parses and checks `axes`

    directions = wind_directions("axes")


def _paper_scenario() -> Scenario:
    return Scenario(
        mass=1.0,
        gravity=(0.0, 0.0, -9.81),
        x_init=(-10.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        x_final=(10.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        n_intervals=20,
        dt=0.4,
        obstacles=(
            Sphere(center=(-5.0, -1.1, 0.0), radius=1.7),
            Sphere(center=(0.0, 0.0, 0.0), radius=1.2),
            Sphere(center=(5.0, 0.9, 0.0), radius=1.8),
        ),
        u_min=(-20.0, -20.0, -20.0),
        u_max=(20.0, 20.0, 20.0),
        x_min=(-10.0, -10.0, -10.0, -50.0, -50.0, -50.0),
        x_max=(10.0, 10.0, 10.0, 50.0, 50.0, 50.0),
        u_init=(0.0, 0.0, 9.81),
        u_final=(0.0, 0.0, 9.81),
        wind_channel="drift",
    )


def _paper_planar_scenario() -> Scenario:
    return dataclasses.replace(
        _paper_scenario(),
        x_min=(-10.0, -10.0, 0.0, -50.0, -50.0, 0.0),
        x_max=(10.0, 10.0, 0.0, 50.0, 50.0, 0.0),
    )


PRESETS: dict[str, Any] = {"paper": _paper_scenario, "paper_planar": _paper_planar_scenario}


def preset(name: str) -> Scenario:
    """A named scenario preset: `paper`, the thesis's section 6.1 (a free 3-D box, where the
    fuel optimum dives under the spheres); `paper_planar`, the same with z and v_z pinned to 0,
    as every paper study flies it."""
    if name not in PRESETS:
        raise ConfigError(f"scenario.preset: unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[name]()


def scenario_from_mapping(data: Mapping[str, Any], path: str = "scenario") -> Scenario:
    """A scenario from a table; `preset = "paper"` starts from the preset and overrides keys."""
    data = dict(data)
    name = data.pop("preset", None)
    if name is None:
        return from_mapping(Scenario, data, path)
    base = to_mapping(preset(name))
    base.update(data)
    return from_mapping(Scenario, base, path)


__all__ = [
    "AXES",
    "ConfigError",
    "Cylinder",
    "WindAxes",
    "WindConfig",
    "wind_directions",
    "Scenario",
    "ScpConfig",
    "Sphere",
    "from_mapping",
    "preset",
    "scenario_from_mapping",
    "to_mapping",
]
