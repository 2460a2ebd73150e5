"""Benchmark rows: batched closed-loop `tracking_scp_margin` in JAX against cvxpy one problem at
a time, measured in the same call, and the cvxpy closed loop it is compared with."""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.batched.qp import AdmmSettings
from jaxscp.batched.tracking import fly_tracking_jit, tracking_problems
from jaxscp.config import Scenario, ScpConfig
from jaxscp.scp import ScpEngine, Segment
from jaxscp.simulate import SubstepMaps, propagate_interval, saturate, substep_maps
from jaxscp.trajectory import Trajectory


@dataclass(frozen=True, kw_only=True)
class CvxpyFlight:
    """One sample flown with `ScpEngine.solve_once` at every node."""

    x: np.ndarray  # (N + 1, 6)
    u_start: np.ndarray  # (N, 3), applied
    u_end: np.ndarray  # (N, 3)
    ok: np.ndarray  # (N,), bool: the node's solve succeeded and was applied


def cvxpy_tracking(
    engine: ScpEngine,
    nominal: Trajectory,
    wind: np.ndarray,
    horizon: int,
    margin: float,
    maps: SubstepMaps,
) -> CvxpyFlight:
    """The closed loop of `tracking_scp(_margin)` for one wind (N, S, 3), one cvxpy solve per
    node; a failed solve flies the nominal ramp."""
    N = engine.scenario.n_intervals
    nx, nu, nt = (np.asarray(a, dtype=float) for a in (nominal.x, nominal.u, nominal.t))
    x = nx[0]
    xs, ua, ub, oks = [x], [], [], []
    for k in range(N):
        H = min(horizon, N - k)
        ref = Trajectory(x=nx[k : k + H + 1], u=nu[k : k + H + 1], t=nt[k : k + H + 1])
        segment = Segment(
            x_init=x,
            x_final=nx[k + H],
            n_intervals=H,
            t0=float(nt[k]),
            radius_margin=margin,
            terminal="soft",
        )
        result = engine.solve_once(segment, ref)
        plan = result.trajectory if result.ok else ref
        a, _ = saturate(jnp.asarray(plan.u[0]), maps)
        b, _ = saturate(jnp.asarray(plan.u[1]), maps)
        x = np.asarray(propagate_interval(jnp.asarray(x), a, b, jnp.asarray(wind[k]), maps)[-1])
        xs.append(x)
        ua.append(np.asarray(a))
        ub.append(np.asarray(b))
        oks.append(result.ok)
    return CvxpyFlight(x=np.array(xs), u_start=np.array(ua), u_end=np.array(ub), ok=np.array(oks))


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


def tracking_bench_rows(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    n_samples: int,
    *,
    horizon: int = 1,
    margin: float = 1.0,
    n_substeps: int = 4,
    w_max: float = 1.0,
    n_cvxpy: int = 3,
    settings: AdmmSettings = AdmmSettings(),
    seed: int = 0,
) -> list[dict]:
    """Closed-loop samples per second of batched `tracking_scp_margin` and of cvxpy one
    problem at a time (`n_cvxpy` samples, scaled per sample), on the same winds."""
    maps = substep_maps(scenario, n_substeps)
    wind = planar_winds(scenario, n_samples, n_substeps, w_max, seed)
    problems = tracking_problems(scenario, scp, nominal, horizon, margin, settings)
    args = (problems, jnp.asarray(nominal.u), jnp.asarray(nominal.x[0]))
    jax.block_until_ready(fly_tracking_jit(*args, jnp.asarray(wind), maps, settings))  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(fly_tracking_jit(*args, jnp.asarray(wind), maps, settings))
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
        }
    ]
