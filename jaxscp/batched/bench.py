"""Benchmark rows: batched closed-loop `tracking_scp_margin` and the receding-horizon SCP family
in JAX against cvxpy one problem (one flight) at a time (`TrackingScp`, `RecedingScp` flown by
`jaxscp.closed_loop.fly`), measured in the same call."""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxscp.batched.qp import AdmmSettings
from jaxscp.batched.receding import RecedingSettings, batched_receding_flights
from jaxscp.batched.tracking import batched_tracking_flights
from jaxscp.closed_loop import Flight, fly
from jaxscp.config import Scenario, ScpConfig
from jaxscp.metrics import flight_metrics
from jaxscp.scp import HalfSpace, ScpEngine
from jaxscp.simulate import SubstepMaps, substep_maps
from jaxscp.strategies.replanning import TrackingScp
from jaxscp.trajectory import Trajectory

DEFAULT_SETTINGS = AdmmSettings()
DEFAULT_RECEDING = RecedingSettings()
PAPER_WALL = HalfSpace(normal=(0.0, 1.0, 0.0), offset=2.0)  # the wall y <= 2 of thesis 6.5.1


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


def receding_bench_rows(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    n_samples: int,
    *,
    n_substeps: int = 4,
    w_max: float = 1.0,
    n_cvxpy: int = 2,
    wall: HalfSpace = PAPER_WALL,
    settings: RecedingSettings = DEFAULT_RECEDING,
    seed: int = 0,
) -> list[tuple]:
    """Closed-loop samples per second of the batched receding-horizon SCP
    (`jaxscp.batched.receding`, compilation excluded: the three variants share one program)
    against cvxpy one flight at a time (`n_cvxpy` flights, the first of the same winds), for
    `receding_scp`, `receding_scp_halfspace` and `receding_scp_warc`; also each variant's
    share of samples with every node converged and the largest difference of min path
    clearance between the two on the flights both flew. Rows (name, value, unit, baseline,
    baseline value, ratio)."""
    from jaxscp.montecarlo.receding import fly_receding, sample_metrics, variant

    maps = substep_maps(scenario, n_substeps)
    wind = paper_winds(scenario, n_samples, n_substeps, w_max, seed)
    jax.block_until_ready(
        batched_receding_flights(scenario, scp, nominal, wind, maps, settings)
    )  # compile
    engine = ScpEngine(scenario, scp)
    fly_receding(engine, nominal, wind[0], maps)  # build the cvxpy problems
    rows = []
    for name in ("receding_scp", "receding_scp_halfspace", "receding_scp_warc"):
        options = variant(name, wall)
        t0 = time.perf_counter()
        flights = jax.block_until_ready(
            batched_receding_flights(scenario, scp, nominal, wind, maps, settings, **options)
        )
        rate = n_samples / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = [fly_receding(engine, nominal, w, maps, **options) for w in wind[:n_cvxpy]]
        cvxpy_rate = n_cvxpy / (time.perf_counter() - t0)
        ref_clear = sample_metrics(scenario, ref)[0]["min_clearance_path"]
        clear = np.array(
            [
                float(
                    flight_metrics(
                        np.asarray(flights.x[i]),
                        np.asarray(flights.u_start[i]),
                        np.asarray(flights.u_end[i]),
                        np.asarray(flights.path[i, :, :3]),
                        scenario.centers,
                        scenario.radii,
                        np.asarray(scenario.x_final, dtype=float),
                        scenario.dt,
                    ).min_clearance_path
                )
                for i in range(n_cvxpy)
            ]
        )
        rows.append(
            (
                f"{name}_batched_samples_per_s",
                rate,
                "samples/s",
                "cvxpy_one_at_a_time",
                cvxpy_rate,
                rate / cvxpy_rate,
            )
        )
        ok = float(np.mean(np.asarray(flights.ok)))
        rows.append((f"{name}_batched_ok_share", ok, "fraction", "", np.nan, np.nan))
        diff = float(np.max(np.abs(clear - ref_clear)))
        rows.append((f"max_abs_diff_{name}_batched_min_clearance", diff, "m", "", np.nan, np.nan))
    return rows
