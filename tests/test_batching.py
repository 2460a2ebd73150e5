import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp import batching
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout
from jaxscp.wind import WindSpec, sample_wind


@pytest.mark.parametrize(
    "n,size", [(1, 64), (64, 64), (65, 128), (1000, 1024), (1024, 1024), (1025, 1025)]
)
def test_small_batches_run_at_powers_of_two_from_64(n, size):
    assert batching.padded_size(n) == size
    rows = batching.padding(n)
    if size == n:
        assert rows is None
    else:  # the batch's own rows first, then its first sample again
        np.testing.assert_array_equal(rows, np.r_[np.arange(n), np.zeros(size - n, int)])


def test_a_flight_has_its_bits_in_any_batch(paper, nominal):
    """A flight's metrics and recorded states are the same bits alone, in a small batch and
    in a large unpadded one of a multiple of 64 samples (the vmapped kernel's loops differ for
    arrays of a few samples)."""
    sc = paper.scenario
    src = rollout.PolicySource(scenario=sc, lqr_gains=tracking_gains(sc, paper.lqr))
    policy = rollout.POLICIES["lqr"](src, jnp.float64)
    plant = rollout.make_plant(sc, 10, (1,))
    ref = rollout.reference(sc, nominal.x, nominal.u)
    spec = WindSpec(w_max=3.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=10, dt=sc.dt)
    n = batching.LARGEST + 64
    wind = sample_wind(jax.random.key(5), jnp.arange(n), "sinusoid", spec)
    eta0 = 0.05 * jax.random.normal(jax.random.key(6), (n, 6))
    large = jax.tree.map(np.asarray, rollout.fly_batch(plant, ref, policy, wind, eta0, True, True))
    for start, count in ((0, 1), (7, 3), (1000, 30)):
        rows = slice(start, start + count)
        small = rollout.fly_batch(plant, ref, policy, wind[rows], eta0[rows], True, True)
        for got, want in zip(jax.tree.leaves(small), jax.tree.leaves(large)):
            np.testing.assert_array_equal(np.asarray(got), want[rows])
