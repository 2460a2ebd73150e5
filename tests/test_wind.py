import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp.config import WindAxes, preset
from jaxscp.wind import PER_INTERVAL, WIND_CLASSES, WindSpec, check_axes, sample_wind

N, S = 20, 10


def spec(axes=(0, 1, 2), w_max=1.5, extreme=0.5):
    return WindSpec(
        w_max=w_max, axes=axes, n_intervals=N, n_substeps=S, dt=0.4, extreme_fraction=extreme
    )


CASES = [(c, (0, 2)) for c in WIND_CLASSES] + [("piecewise_substep", (1,)), ("sinusoid", (1,))]
SLOW_CASES = [(c, axes) for c in WIND_CLASSES for axes in [(0, 1, 2), (1,)]]


@pytest.mark.parametrize(
    "wind_class,axes", CASES + [pytest.param(*c, marks=pytest.mark.slow) for c in SLOW_CASES]
)
def test_within_bound_on_axes_and_extremes(wind_class, axes):
    sp = spec(axes)
    w = np.asarray(sample_wind(jax.random.key(3), jnp.arange(400), wind_class, sp))
    P = 1 if wind_class in PER_INTERVAL else S
    assert w.shape == (400, N, P, 3)
    norm = np.linalg.norm(w, axis=-1)
    assert norm.max() <= sp.w_max * (1 + 1e-12)
    off = [a for a in range(3) if a not in axes]
    assert np.all(w[..., off] == 0.0)
    peak = norm.reshape(400, -1).max(axis=1)
    # Extreme cases: a good share of the samples reach the bound.
    assert np.mean(peak > sp.w_max * (1 - 1e-3)) > 0.2
    assert np.all(np.isfinite(w))


def test_sample_independent_of_batch():
    sp = spec()
    key = jax.random.key(7)
    a = sample_wind(key, jnp.arange(50), "piecewise_substep", sp)
    np.testing.assert_array_equal(
        np.asarray(a), np.asarray(sample_wind(key, jnp.arange(50), "piecewise_substep", sp))
    )
    # sample i comes from fold_in(key, i): the same profile in any batch
    b = sample_wind(key, jnp.arange(40, 90), "piecewise_substep", sp)
    np.testing.assert_array_equal(np.asarray(a[40:]), np.asarray(b[:10]))
    c = sample_wind(jax.random.key(8), jnp.arange(50), "piecewise_substep", sp)
    assert not np.allclose(a, c)


@pytest.mark.parametrize("wind_class", ["sinusoid", "constant"])
def test_a_sample_has_its_bits_in_any_batch(wind_class):
    """XLA computes a few sinusoids by other loops than many, and a batch of 2,000 constant
    three-axis winds otherwise than one of 1,024 (their last bits differ); the sampler draws in
    blocks of 1,024 (`jaxscp.batching`), so a sample is the same bits alone, in a small batch
    and anywhere in a large one."""
    sp, key = spec(), jax.random.key(3)
    large = np.asarray(sample_wind(key, jnp.arange(2500), wind_class, sp))
    for start, n in ((0, 1), (40, 3), (1000, 30), (1500, 1000), (0, 2048)):
        small = sample_wind(key, jnp.arange(start, start + n), wind_class, sp)
        np.testing.assert_array_equal(np.asarray(small), large[start : start + n])


def test_bang_bang_switches_inside_each_interval():
    sp = spec(axes=(1,))
    w = np.asarray(sample_wind(jax.random.key(0), jnp.arange(30), "bang_bang", sp))[..., 1]
    assert np.allclose(np.abs(w), sp.w_max)
    flips = np.sum(np.diff(np.sign(w), axis=-1) != 0, axis=-1)
    assert np.all(flips == 1)


def test_uniform_interior_when_no_extremes():
    sp = spec(axes=(1,), extreme=0.0)
    w = np.asarray(sample_wind(jax.random.key(0), jnp.arange(4000), "constant", sp))[:, 0, 0, 1]
    # uniform on [-w_max, w_max]: mean |w| = w_max / 2
    assert abs(np.mean(np.abs(w)) - sp.w_max / 2) < 0.03
    assert np.abs(w).max() < sp.w_max


def test_float32_and_bad_input():
    w = sample_wind(jax.random.key(0), jnp.arange(5), "sinusoid", spec(), jnp.float32)
    assert w.dtype == jnp.float32
    with pytest.raises(ValueError, match="unknown wind class"):
        sample_wind(jax.random.key(0), jnp.arange(5), "hurricane", spec())
    with pytest.raises(ValueError, match="w_max"):
        spec(w_max=-1.0)
    with pytest.raises(ValueError, match="w_max"):
        spec(w_max=float("nan"))


def test_spec_along_a_study_wind_axes():
    """`WindSpec.along` takes the scenario's grid and the axes' integer form; its profiles
    blow along those axes alone."""
    sc = preset("paper")
    sp = WindSpec.along(WindAxes.parse("zx"), sc, w_max=0.7, n_substeps=4, extreme_fraction=1.0)
    assert sp == WindSpec(
        w_max=0.7, axes=(0, 2), n_intervals=20, n_substeps=4, dt=0.4, extreme_fraction=1.0
    )
    w = np.asarray(sample_wind(jax.random.key(1), jnp.arange(50), "telegraph", sp))
    assert np.all(w[..., 1] == 0.0) and np.all(np.abs(w[..., [0, 2]]).max(axis=(1, 2)) > 0)
    # every sample on the bound (extreme_fraction = 1): telegraph holds |w| = w_max
    np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 0.7, rtol=1e-12)


def test_integer_axes_are_checked_with_the_field_named():
    check_axes((2, 0))
    for bad in [(), (3,), (0, -1)]:
        with pytest.raises(ValueError, match="wind_axes: must be a non-empty subset"):
            check_axes(bad, "wind_axes")
        with pytest.raises(ValueError, match="axes: must be a non-empty subset"):
            spec(axes=bad)
