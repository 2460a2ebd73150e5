"""Bounded wind profiles ||w(t)||_2 <= w_max, sampled in pure JAX from a PRNG key.

A profile holds the wind over P equal parts of each interval: shape (N, P, 3) per sample,
(n, N, P, 3) for n samples, with P = 1 for the classes constant over an interval and P = S
(the sub-steps) otherwise. Sample i is drawn from `fold_in(key, i)`, so a sample does not
depend on how a batch is chunked. Amplitudes lie on the bound for a fraction
`extreme_fraction` of the samples (the extreme cases) and are uniform in the ball otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxscp import batching
from jaxscp.config import Scenario, WindAxes

WIND_CLASSES = (
    "constant",  # one vector for the whole flight
    "piecewise_interval",  # a new vector every interval
    "piecewise_substep",  # a new vector every sub-step
    "bang_bang",  # +a before and -a after a random switch inside each interval
    "sinusoid",  # a sin(2 pi f t + phi), f in [0.1, 2] Hz
    "telegraph",  # +-a, sign flips at Poisson rate 1 / s
    "one_minus_cos",  # one gust a (1 - cos(2 pi (t - t0) / T)) / 2, T in [0.5, 3] s
)
PER_INTERVAL = ("constant", "piecewise_interval")  # classes held over whole intervals (P = 1)


def check_axes(axes: tuple[int, ...], field: str = "axes") -> None:
    """ValueError naming `field` unless `axes` is a non-empty subset of (0, 1, 2)."""
    WindAxes.of(axes, field)


@dataclasses.dataclass(frozen=True, kw_only=True)
class WindSpec:
    """Static description of the profiles to draw (hashable, a jit static argument)."""

    w_max: float  # m/s (drift) or m/s^2 (force)
    axes: tuple[int, ...] = (0, 1, 2)  # `WindAxes.indices`, e.g. (1,) for y only
    n_intervals: int
    n_substeps: int
    dt: float  # s
    extreme_fraction: float = 0.5  # share of samples whose amplitude is on the bound

    def __post_init__(self) -> None:
        if not self.w_max >= 0:
            raise ValueError(f"w_max: must be >= 0, got {self.w_max}")
        check_axes(self.axes)
        if not 0 <= self.extreme_fraction <= 1:
            raise ValueError("extreme_fraction: must lie in [0, 1]")

    @classmethod
    def along(
        cls,
        axes: WindAxes,
        scenario: Scenario,
        *,
        w_max: float,
        n_substeps: int,
        extreme_fraction: float = 0.5,
    ) -> WindSpec:
        """The profiles ||w(t)|| <= w_max along `axes` over the scenario's intervals."""
        return cls(
            w_max=w_max,
            axes=axes.indices,
            n_intervals=scenario.n_intervals,
            n_substeps=n_substeps,
            dt=scenario.dt,
            extreme_fraction=extreme_fraction,
        )


class Bound(NamedTuple):
    """A spec's amplitude settings, traced inside the sampler."""

    w_max: float | jax.Array  # m/s (drift) or m/s^2 (force)
    extreme_fraction: float | jax.Array


def _direction(key: jax.Array, spec: WindSpec, shape: tuple[int, ...] = ()) -> jax.Array:
    """Unit vectors (*shape, 3) uniform on the sphere of the wind axes."""
    if len(spec.axes) == 1:
        g = jnp.where(jax.random.bernoulli(key, 0.5, (*shape, 1)), 1.0, -1.0)
    else:
        g = jax.random.normal(key, (*shape, len(spec.axes)))
    g = g / jnp.linalg.norm(g, axis=-1, keepdims=True)
    zero = jnp.zeros(shape)
    return jnp.stack(
        [g[..., spec.axes.index(a)] if a in spec.axes else zero for a in range(3)], axis=-1
    )


def _vector(key: jax.Array, spec: WindSpec, bound: Bound, shape: tuple[int, ...] = ()) -> jax.Array:
    """Vectors (*shape, 3) in the ball of radius w_max: on the bound with probability
    extreme_fraction, uniform in the ball otherwise."""
    kd, kr, ke = jax.random.split(key, 3)
    radius = jax.random.uniform(kr, shape) ** (1.0 / len(spec.axes))
    radius = jnp.where(jax.random.uniform(ke, shape) < bound.extreme_fraction, 1.0, radius)
    return bound.w_max * radius[..., None] * _direction(kd, spec, shape)


def _times(spec: WindSpec) -> jax.Array:
    """Sub-step midpoints (N, S), s."""
    h = spec.dt / spec.n_substeps
    k = jnp.arange(spec.n_intervals)[:, None]
    j = jnp.arange(spec.n_substeps)[None, :]
    return k * spec.dt + (j + 0.5) * h


def _one(key: jax.Array, wind_class: str, spec: WindSpec, bound: Bound) -> jax.Array:
    N, S = spec.n_intervals, spec.n_substeps
    k1, k2, k3 = jax.random.split(key, 3)
    if wind_class == "constant":
        w = jnp.broadcast_to(_vector(k1, spec, bound), (N, 1, 3))
    elif wind_class == "piecewise_interval":
        w = _vector(k1, spec, bound, (N,))[:, None, :]
    elif wind_class == "piecewise_substep":
        w = _vector(k1, spec, bound, (N, S))
    elif wind_class == "bang_bang":
        a = bound.w_max * _direction(k1, spec)
        sign = jnp.where(jax.random.bernoulli(k2, 0.5, (N,)), 1.0, -1.0)
        switch = jax.random.randint(k3, (N,), 1, max(S, 2))
        before = jnp.arange(S)[None, :] < switch[:, None]
        w = (sign[:, None] * jnp.where(before, 1.0, -1.0))[..., None] * a
    elif wind_class == "sinusoid":
        f = jax.random.uniform(k2, minval=0.1, maxval=2.0)
        phase = jax.random.uniform(k3, maxval=2 * jnp.pi)
        w = jnp.sin(2 * jnp.pi * f * _times(spec) + phase)[..., None] * _vector(k1, spec, bound)
    elif wind_class == "telegraph":
        h = spec.dt / S
        flips = jax.random.bernoulli(k2, 1.0 - jnp.exp(-1.0 * h), (N * S,))
        start = jax.random.bernoulli(k3, 0.5)
        parity = (jax.lax.associative_scan(jnp.add, flips.astype(jnp.int32)) + start) % 2
        w = jnp.where(parity == 0, 1.0, -1.0).reshape(N, S)[..., None] * _vector(k1, spec, bound)
    elif wind_class == "one_minus_cos":
        tf = N * spec.dt
        T = jax.random.uniform(k2, minval=min(0.5, tf), maxval=min(3.0, tf))
        t0 = jax.random.uniform(k3) * (tf - T)
        s = (_times(spec) - t0) / T
        shape = jnp.where((s >= 0) & (s <= 1), 0.5 * (1 - jnp.cos(2 * jnp.pi * s)), 0.0)
        w = shape[..., None] * _vector(k1, spec, bound)
    else:
        raise ValueError(f"unknown wind class {wind_class!r} (known: {', '.join(WIND_CLASSES)})")
    # Guard the bound against rounding: scale any vector above w_max back onto the sphere.
    norm = jnp.linalg.norm(w, axis=-1, keepdims=True)
    return w * jnp.minimum(1.0, bound.w_max / jnp.maximum(norm, 1e-300))


def sample_wind(
    key: jax.Array,
    indices: jax.Array,
    wind_class: str,
    spec: WindSpec,
    dtype: jnp.dtype = jnp.float64,
) -> jax.Array:
    """Profiles (n, N, P, 3) for sample numbers `indices` (n,), sample i from fold_in(key, i):
    drawn in blocks of `batching.LARGEST` samples, so a sample is the same bits in any batch
    and one program is compiled per class and profile shape, whatever the batch size, w_max
    and extreme_fraction."""
    bound = Bound(w_max=float(spec.w_max), extreme_fraction=float(spec.extreme_fraction))
    shape_only = dataclasses.replace(spec, w_max=0.0, extreme_fraction=0.0)
    idx = jnp.asarray(indices)
    if len(idx) == 0:
        return _sample_wind(key, idx, bound, wind_class, shape_only, dtype)
    parts = [
        _sample_wind(key, idx[rows], bound, wind_class, shape_only, dtype)
        for rows in batching.blocks(len(idx))
    ]
    return parts[0] if len(idx) == batching.LARGEST else batching.joined(parts, len(idx))


@partial(jax.jit, static_argnames=("wind_class", "spec", "dtype"))
def _sample_wind(key, indices, bound, wind_class, spec, dtype):
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(indices)
    return jax.vmap(lambda k: _one(k, wind_class, spec, bound))(keys).astype(dtype)


# ----------------------------------------------------------------------------- variates
#
# Each class is a transform of standard random variates: uniforms on [0, 1) and, for the
# directions of a wind with several axes, standard normals. `class_variates` draws them from a
# key exactly as `sample_wind` does (bang_bang's switch, an integer draw, as a uniform whose
# floor gives it back), `wind_from_variates` maps them to the profile; `wind_from_uniforms`
# reads every variate from one vector uniform on the unit cube (a normal one is ndtri(u)), and
# `wind_from_normals` from one standard normal vector (a uniform one is ndtr(z)), so the
# density of a profile's variates is known (1 on the cube, or the standard normal's) whatever
# the class, mixtures and on-the-bound amplitudes included.


def variate_layout(wind_class: str, spec: WindSpec) -> tuple[tuple[str, tuple[int, ...], str], ...]:
    """The variates of one profile of a class: (name, shape, "uniform" or "normal") each."""
    N, S = spec.n_intervals, spec.n_substeps
    one_axis = len(spec.axes) == 1

    def vector(shape: tuple[int, ...]) -> tuple[tuple[str, tuple[int, ...], str], ...]:
        direction = (*shape, 1) if one_axis else (*shape, len(spec.axes))
        return (
            ("direction", direction, "uniform" if one_axis else "normal"),
            ("radius", shape, "uniform"),
            ("extreme", shape, "uniform"),
        )

    if wind_class == "constant":
        return vector(())
    if wind_class == "piecewise_interval":
        return vector((N,))
    if wind_class == "piecewise_substep":
        return vector((N, S))
    if wind_class == "bang_bang":
        direction = ((1,), "uniform") if one_axis else ((len(spec.axes),), "normal")
        return (
            ("direction", *direction),
            ("sign", (N,), "uniform"),
            ("switch", (N,), "uniform"),
        )
    if wind_class in ("sinusoid", "one_minus_cos"):
        return (*vector(()), ("first", (), "uniform"), ("second", (), "uniform"))
    if wind_class == "telegraph":
        return (*vector(()), ("flips", (N * S,), "uniform"), ("start", (), "uniform"))
    raise ValueError(f"unknown wind class {wind_class!r} (known: {', '.join(WIND_CLASSES)})")


def n_variates(wind_class: str, spec: WindSpec) -> int:
    """How many standard variates one profile of the class transforms."""
    return sum(math.prod(shape) for _, shape, _ in variate_layout(wind_class, spec))


def _direction_variates(key: jax.Array, spec: WindSpec, shape: tuple[int, ...] = ()) -> jax.Array:
    """The variates `_direction` draws: uniforms (*shape, 1) for one axis (bernoulli(p) is
    uniform < p), standard normals (*shape, len(axes)) otherwise."""
    if len(spec.axes) == 1:
        return jax.random.uniform(key, (*shape, 1))
    return jax.random.normal(key, (*shape, len(spec.axes)))


def _vector_variates(key: jax.Array, spec: WindSpec, shape: tuple[int, ...] = ()) -> dict:
    """The variates `_vector` draws."""
    kd, kr, ke = jax.random.split(key, 3)
    return dict(
        direction=_direction_variates(kd, spec, shape),
        radius=jax.random.uniform(kr, shape),
        extreme=jax.random.uniform(ke, shape),
    )


def _switch_range(spec: WindSpec) -> int:
    """bang_bang's switch sub-step is uniform on {1, ..., M - 1}."""
    return max(spec.n_substeps, 2)


def class_variates(key: jax.Array, wind_class: str, spec: WindSpec) -> dict[str, jax.Array]:
    """The variates `sample_wind` draws from `key` for one profile, by `variate_layout` name:
    `wind_from_variates` of them is `sample_wind`'s profile of that key."""
    N, S = spec.n_intervals, spec.n_substeps
    k1, k2, k3 = jax.random.split(key, 3)
    if wind_class == "constant":
        return _vector_variates(k1, spec)
    if wind_class == "piecewise_interval":
        return _vector_variates(k1, spec, (N,))
    if wind_class == "piecewise_substep":
        return _vector_variates(k1, spec, (N, S))
    if wind_class == "bang_bang":
        M = _switch_range(spec)
        switch = jax.random.randint(k3, (N,), 1, M)
        # a uniform whose floor gives the integer back: (switch - 1 + v) / (M - 1), v uniform
        v = jax.random.uniform(jax.random.fold_in(k3, 1), (N,))
        return dict(
            direction=_direction_variates(k1, spec),
            sign=jax.random.uniform(k2, (N,)),
            switch=(switch - 1 + v) / (M - 1),
        )
    if wind_class in ("sinusoid", "one_minus_cos"):
        return dict(
            _vector_variates(k1, spec),
            first=jax.random.uniform(k2),
            second=jax.random.uniform(k3),
        )
    if wind_class == "telegraph":
        return dict(
            _vector_variates(k1, spec),
            flips=jax.random.uniform(k2, (N * S,)),
            start=jax.random.uniform(k3),
        )
    raise ValueError(f"unknown wind class {wind_class!r} (known: {', '.join(WIND_CLASSES)})")


def _unit(direction: jax.Array, spec: WindSpec) -> jax.Array:
    """`_direction`'s unit vectors (*shape, 3) from its variates."""
    if len(spec.axes) == 1:
        g = jnp.where(direction < 0.5, 1.0, -1.0)
    else:
        g = direction
    g = g / jnp.linalg.norm(g, axis=-1, keepdims=True)
    zero = jnp.zeros(g.shape[:-1])
    return jnp.stack(
        [g[..., spec.axes.index(a)] if a in spec.axes else zero for a in range(3)], axis=-1
    )


def _vector_of(v: dict[str, jax.Array], spec: WindSpec) -> jax.Array:
    """`_vector`'s vectors from its variates."""
    radius = v["radius"] ** (1.0 / len(spec.axes))
    radius = jnp.where(v["extreme"] < spec.extreme_fraction, 1.0, radius)
    return spec.w_max * radius[..., None] * _unit(v["direction"], spec)


def wind_from_variates(v: dict[str, jax.Array], wind_class: str, spec: WindSpec) -> jax.Array:
    """The profile (N, P, 3) of one sample's variates (`variate_layout` names and shapes)."""
    N, S = spec.n_intervals, spec.n_substeps
    if wind_class == "constant":
        w = jnp.broadcast_to(_vector_of(v, spec), (N, 1, 3))
    elif wind_class == "piecewise_interval":
        w = _vector_of(v, spec)[:, None, :]
    elif wind_class == "piecewise_substep":
        w = _vector_of(v, spec)
    elif wind_class == "bang_bang":
        M = _switch_range(spec)
        a = spec.w_max * _unit(v["direction"], spec)
        sign = jnp.where(v["sign"] < 0.5, 1.0, -1.0)
        switch = jnp.clip(1 + jnp.floor(v["switch"] * (M - 1)), 1, M - 1)
        before = jnp.arange(S)[None, :] < switch[:, None]
        w = (sign[:, None] * jnp.where(before, 1.0, -1.0))[..., None] * a
    elif wind_class == "sinusoid":
        lo, hi = jnp.asarray(0.1), jnp.asarray(2.0)  # as jax.random.uniform's minval, maxval
        f = jnp.maximum(lo, v["first"] * (hi - lo) + lo)
        phase = v["second"] * (2 * jnp.pi)
        w = jnp.sin(2 * jnp.pi * f * _times(spec) + phase)[..., None] * _vector_of(v, spec)
    elif wind_class == "telegraph":
        h = spec.dt / S
        flips = v["flips"] < 1.0 - jnp.exp(-1.0 * h)
        start = v["start"] < 0.5
        parity = (jax.lax.associative_scan(jnp.add, flips.astype(jnp.int32)) + start) % 2
        w = jnp.where(parity == 0, 1.0, -1.0).reshape(N, S)[..., None] * _vector_of(v, spec)
    elif wind_class == "one_minus_cos":
        tf = N * spec.dt
        lo, hi = jnp.asarray(min(0.5, tf)), jnp.asarray(min(3.0, tf))
        T = jnp.maximum(lo, v["first"] * (hi - lo) + lo)
        t0 = v["second"] * (tf - T)
        s = (_times(spec) - t0) / T
        shape = jnp.where((s >= 0) & (s <= 1), 0.5 * (1 - jnp.cos(2 * jnp.pi * s)), 0.0)
        w = shape[..., None] * _vector_of(v, spec)
    else:
        raise ValueError(f"unknown wind class {wind_class!r} (known: {', '.join(WIND_CLASSES)})")
    norm = jnp.linalg.norm(w, axis=-1, keepdims=True)
    return w * jnp.minimum(1.0, spec.w_max / jnp.maximum(norm, 1e-300))


def variates_from_uniforms(u: jax.Array, wind_class: str, spec: WindSpec) -> dict[str, jax.Array]:
    """One sample's variates read from a vector u (n_variates,) uniform on [0, 1): a uniform
    variate is u_i itself, a normal one ndtri(u_i)."""
    out, start = {}, 0
    for name, shape, kind in variate_layout(wind_class, spec):
        size = math.prod(shape)
        part = u[start : start + size].reshape(shape)
        out[name] = part if kind == "uniform" else jax.scipy.special.ndtri(part)
        start += size
    return out


@partial(jax.jit, static_argnames=("wind_class", "spec", "dtype"))
def wind_from_uniforms(
    u: jax.Array, wind_class: str, spec: WindSpec, dtype: jnp.dtype = jnp.float64
) -> jax.Array:
    """Profiles (n, N, P, 3) of vectors u (n, n_variates): u uniform on the unit cube gives the
    class's profiles in distribution (the density of a profile's variates is 1 on the cube)."""

    def one(ui):
        return wind_from_variates(variates_from_uniforms(ui, wind_class, spec), wind_class, spec)

    return jax.vmap(one)(u).astype(dtype)


def variates_from_normals(z: jax.Array, wind_class: str, spec: WindSpec) -> dict[str, jax.Array]:
    """One sample's variates read from a standard normal vector z (n_variates,): a uniform
    variate is ndtr(z_i), a normal one z_i itself."""
    out, start = {}, 0
    for name, shape, kind in variate_layout(wind_class, spec):
        size = math.prod(shape)
        part = z[start : start + size].reshape(shape)
        out[name] = jax.scipy.special.ndtr(part) if kind == "uniform" else part
        start += size
    return out


@partial(jax.jit, static_argnames=("wind_class", "spec", "dtype"))
def wind_from_normals(
    z: jax.Array, wind_class: str, spec: WindSpec, dtype: jnp.dtype = jnp.float64
) -> jax.Array:
    """Profiles (n, N, P, 3) of standard normal vectors z (n, n_variates): z ~ N(0, I) gives
    the class's profiles in distribution (the density of a profile's variates is known)."""

    def one(zi):
        return wind_from_variates(variates_from_normals(zi, wind_class, spec), wind_class, spec)

    return jax.vmap(one)(z).astype(dtype)
