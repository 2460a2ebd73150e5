"""Benchmark rows: batched closed-loop `tracking_scp_margin` in JAX against cvxpy one problem at
a time (`TrackingScp` flown by `jaxscp.closed_loop.fly`), measured in the same call."""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxscp.batched.qp import AdmmSettings
from jaxscp.batched.tracking import batched_tracking_flights
from jaxscp.closed_loop import Flight, fly
from jaxscp.config import Scenario, ScpConfig
from jaxscp.scp import ScpEngine
from jaxscp.simulate import SubstepMaps, substep_maps
from jaxscp.strategies.replanning import TrackingScp
from jaxscp.trajectory import Trajectory

DEFAULT_SETTINGS = AdmmSettings()


def cvxpy_tracking(
    engine: ScpEngine,
    nominal: Trajectory,
    wind: np.ndarray,
    horizon: int,
    margin: float,
    maps: SubstepMaps,
) -> Flight:
    """The closed loop of `tracking_scp(_margin)` for one wind (N, S, 3), one cvxpy solve per
    node: `TrackingScp` flown by the one closed-loop simulator."""
    strategy = TrackingScp(engine=engine, nominal=nominal, horizon=horizon, margin=margin)
    return fly(strategy, engine.scenario, wind, maps)


def planar_winds(
    scenario: Scenario, n_samples: int, n_substeps: int, w_max: float, seed: int
) -> np.ndarray:
    """Winds (n, N, S, 3) piecewise constant per interval, uniform in the x-y disc of radius
    w_max (the paper study flies in the plane)."""
    rng = np.random.default_rng(seed)
    N = scenario.n_intervals
    r = w_max * np.sqrt(rng.uniform(size=(n_samples, N)))
    phi = rng.uniform(0.0, 2 * np.pi, size=(n_samples, N))
    w = np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(r)], axis=-1)
    return np.repeat(w[:, :, None, :], n_substeps, axis=2)


def paper_winds(
    scenario: Scenario, n_samples: int, n_substeps: int, w_max: float, seed: int
) -> np.ndarray:
    """Winds (n, N, S, 3) along y, piecewise constant per interval, uniform in [-w_max, w_max]
    (the paper's wind, as studies/montecarlo.toml samples it)."""
    rng = np.random.default_rng(seed)
    w = np.zeros((n_samples, scenario.n_intervals, 3))
    w[..., 1] = rng.uniform(-w_max, w_max, size=w.shape[:2])
    return np.repeat(w[:, :, None, :], n_substeps, axis=2)


def tracking_bench_rows(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    n_samples: int,
    *,
    horizon: int = 2,
    margin: float = 1.0,
    n_substeps: int = 4,
    w_max: float = 1.0,
    n_cvxpy: int = 3,
    settings: AdmmSettings = DEFAULT_SETTINGS,
    seed: int = 0,
) -> list[dict]:
    """Closed-loop samples per second of batched `tracking_scp_margin` (problem build included,
    compilation excluded) and of cvxpy one problem at a time (`n_cvxpy` samples), on the same
    winds; also the share of samples whose every node's solve was applied."""
    maps = substep_maps(scenario, n_substeps)
    wind = paper_winds(scenario, n_samples, n_substeps, w_max, seed)
    args = (scenario, scp, nominal, horizon, margin, wind, maps, settings)
    jax.block_until_ready(batched_tracking_flights(*args))  # compile
    t0 = time.perf_counter()
    flights = jax.block_until_ready(batched_tracking_flights(*args))
    jax_rate = n_samples / (time.perf_counter() - t0)

    engine = ScpEngine(scenario, scp)
    cvxpy_tracking(engine, nominal, wind[0], horizon, margin, maps)  # build the cvxpy problems
    t0 = time.perf_counter()
    for i in range(n_cvxpy):
        cvxpy_tracking(engine, nominal, wind[i % n_samples], horizon, margin, maps)
    cvxpy_rate = n_cvxpy / (time.perf_counter() - t0)
    return [
        {
            "name": "tracking_scp_margin_samples_per_s",
            "value": jax_rate,
            "unit": "samples/s",
            "baseline": "cvxpy_one_at_a_time",
            "baseline_value": cvxpy_rate,
            "ratio": jax_rate / cvxpy_rate,
            "ok_share": float(np.mean(np.asarray(flights.ok))),
        }
    ]
