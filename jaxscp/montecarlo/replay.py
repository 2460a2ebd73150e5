"""Replay: one Monte Carlo sample flown again, with the metrics the batch gave it.

The vmapped kernels are not bit-identical across batch shapes (XLA vectorises a batch
differently from a single flight), so a replay flies the sample the way the section did: the
same winds, drawn in the same chunks, through the same evaluator and chunk size, on the same
devices. Its metrics are then those of `samples.csv` bit for bit. The path written with it is
recorded from the single flight (it agrees with the batch to rounding). `sample =
"adversarial"` replays a linear strategy's worst case from the gradient search.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp.config import ConfigError
from jaxscp.montecarlo import adversarial, receding, rollout, tracking
from jaxscp.montecarlo.section import (
    MonteCarloConfig,
    _funnel,
    funnel_check_batch,
    funnel_check_spec,
    linear_flights,
    named_key,
    sample_batch,
)
from jaxscp.scp import HalfSpace

ADVERSARIAL = "adversarial"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Replay:
    """One sample flown again: its metrics as the batch gave them, its wind and path."""

    strategy: str
    wind_class: str
    sample: int | str  # sample number, or "adversarial"
    metrics: dict[str, Any]  # the sample's row of per-sample metrics
    wind: np.ndarray  # (N, P, 3), m/s or m/s^2
    eta0: np.ndarray  # (6,), initial deviation from the nominal
    path: np.ndarray  # (M, 3), m, positions along the flight (nodes and sub-step ends)


def _row(m: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    return {k: np.asarray(v)[i].item() for k, v in m.items()}


def section_winds(cfg: MonteCarloConfig, scenario, wind_class: str, n: int) -> np.ndarray:
    """The first n winds of a class as the section draws them for the solver strategies:
    in the chunks of the linear strategies' evaluator when the study has any, else at once."""
    batch = sample_batch(cfg, scenario, wind_class)
    if not cfg.linear_strategies:
        return np.asarray(batch(np.arange(n))[0], dtype=np.float64)
    devices = len(jax.devices())
    parts = []
    for idx in rollout.chunks(cfg.samples, cfg.chunk_size * devices, devices):
        take = int(np.sum(idx < n))
        if take:
            parts.append(np.asarray(batch(idx)[0][:take], dtype=np.float64))
    return np.concatenate(parts)[:n]


def _check(sample: int, n: int, what: str) -> None:
    if not 0 <= sample < n:
        raise ConfigError(f"sample: {what} flew samples 0..{n - 1}, got {sample}")


def replay(ctx, cfg: MonteCarloConfig, strategy: str, wind_class: str, sample: int | str) -> Replay:
    """Fly sample `sample` of `wind_class` for `strategy` (a Monte Carlo strategy, or
    "funnel_check") as the section flew it; ConfigError for a sample or name it never flew."""
    if wind_class not in cfg.wind_classes:
        raise ConfigError(
            f"wind_class: {wind_class!r} is not one of the study's ({', '.join(cfg.wind_classes)})"
        )
    known = (*cfg.strategies, *(("funnel_check",) if "funnel" in cfg.strategies else ()))
    if strategy not in known:
        raise ConfigError(f"strategy: {strategy!r} is not one of the study's ({', '.join(known)})")
    if sample == ADVERSARIAL:
        return _adversarial(ctx, cfg, strategy, wind_class)
    if not isinstance(sample, int):
        raise ConfigError(f"sample: a sample number or {ADVERSARIAL!r}, got {sample!r}")
    if strategy in cfg.linear_strategies or strategy == "funnel_check":
        return _linear(ctx, cfg, strategy, wind_class, sample)
    if strategy in cfg.tracking_strategies:
        return _tracking(ctx, cfg, strategy, wind_class, sample)
    return _receding(ctx, cfg, strategy, wind_class, sample)


def _linear(ctx, cfg, strategy, wind_class, sample) -> Replay:
    scenario = ctx.study.scenario
    funnel = _funnel(ctx, cfg)
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.axes)
    if strategy == "funnel_check":
        n, flights = (
            cfg.funnel_samples,
            {strategy: linear_flights(ctx, cfg, funnel, ("funnel",))["funnel"]},
        )
        batch = funnel_check_batch(cfg, scenario, funnel, wind_class)
    else:
        n, flights = cfg.samples, linear_flights(ctx, cfg, funnel, (strategy,))
        batch = sample_batch(cfg, scenario, wind_class)
    _check(sample, n, strategy)
    m = rollout.evaluate(plant, flights, batch, n, cfg.chunk_size)[strategy]
    wind, eta0 = (np.asarray(a[0]) for a in batch(np.array([sample])))
    ref, policy, with_ratio = flights[strategy]
    return Replay(
        strategy=strategy,
        wind_class=wind_class,
        sample=sample,
        metrics=_row(m, sample),
        wind=wind,
        eta0=eta0,
        path=_recorded_path(plant, ref, policy, wind, eta0, with_ratio),
    )


def _recorded_path(plant, ref, policy, wind, eta0, with_ratio) -> np.ndarray:
    """Positions (1 + N S, 3) along one flight, from its recorded sub-step states."""
    S = plant.n_substeps
    w = jnp.repeat(jnp.asarray(wind)[None], S // wind.shape[1], axis=2)
    _, rec = rollout.fly_batch(
        plant, ref, policy, w, jnp.asarray(eta0)[None], with_ratio, record=True
    )
    states = np.asarray(rec["states"])[0]
    x0 = np.asarray(ref.x_nom[0, :3]) + eta0[:3]
    return np.vstack([x0, states[..., :3].reshape(-1, 3)])


def _tracking(ctx, cfg, strategy, wind_class, sample) -> Replay:
    scenario = ctx.study.scenario
    n = cfg.tracking_samples
    _check(sample, n, strategy)
    winds = section_winds(cfg, scenario, wind_class, n)
    plans = tracking.make_plans(
        scenario,
        ctx.study.scp,
        ctx.nominal,
        (strategy,),
        cfg.tracking_horizon,
        cfg.tracking_margin,
        cfg.n_substeps,
    )

    def wind_of(idx):
        return jnp.asarray(winds[np.minimum(idx, len(winds) - 1)])

    m, paths = tracking.evaluate(scenario, plans, wind_of, n, cfg.chunk_size, sample + 1)
    return Replay(
        strategy=strategy,
        wind_class=wind_class,
        sample=sample,
        metrics=_row(m[strategy], sample),
        wind=winds[sample],
        eta0=np.zeros(6),
        path=np.asarray(paths[strategy][sample]),
    )


def _receding(ctx, cfg, strategy, wind_class, sample) -> Replay:
    scenario = ctx.study.scenario
    n = cfg.receding_samples
    _check(sample, n, strategy)
    wall = HalfSpace(normal=cfg.receding_wall_normal, offset=cfg.receding_wall_offset)
    if cfg.receding_backend == "batched":  # the batch that flew it: every class's samples
        every = {c: section_winds(cfg, scenario, c, n) for c in cfg.wind_classes}
        metrics, paths, _ = receding.evaluate_batched(
            scenario,
            ctx.study.scp,
            ctx.nominal,
            every,
            cfg.n_substeps,
            sample + 1,
            paths_of=wind_class,
            **receding.variant(strategy, wall),
        )
        return Replay(
            strategy=strategy,
            wind_class=wind_class,
            sample=sample,
            metrics=_row(metrics[wind_class], sample),
            wind=every[wind_class][sample],
            eta0=np.zeros(6),
            path=paths[sample],
        )
    winds = section_winds(cfg, scenario, wind_class, n)
    start = sample // receding.TASK_SAMPLES * receding.TASK_SAMPLES
    task = receding.RecedingTask(
        scenario=scenario,
        scp=ctx.study.scp,
        nominal=ctx.nominal,
        winds=winds[start : start + receding.TASK_SAMPLES],
        n_substeps=cfg.n_substeps,
        keep_paths=sample - start + 1,
        **receding.variant(strategy, wall),
    )
    result = receding.fly_task(task)  # the task that flew it, in this process
    return Replay(
        strategy=strategy,
        wind_class=wind_class,
        sample=sample,
        metrics=_row(result.metrics, sample - start),
        wind=winds[sample],
        eta0=np.zeros(6),
        path=np.asarray(result.paths[sample - start]),
    )


def _adversarial(ctx, cfg, strategy, wind_class) -> Replay:
    scenario = ctx.study.scenario
    name = "funnel" if strategy == "funnel_check" else strategy
    if name not in cfg.linear_strategies:
        raise ConfigError(f"sample: {strategy} has no adversarial search (no gradient)")
    funnel = _funnel(ctx, cfg)
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.axes)
    ref, policy, with_ratio = linear_flights(ctx, cfg, funnel, (name,))[name]
    objective = "ratio" if strategy == "funnel_check" else "penetration"
    spec = cfg.wind_spec(scenario)
    key = named_key(cfg.seed, "adversarial", name)
    if objective == "ratio":
        spec = funnel_check_spec(cfg, scenario, funnel)
        key = jax.random.fold_in(key, 1)
    worst = adversarial.search(
        plant, ref, policy, spec, key, cfg.adversarial_starts, cfg.adversarial_steps, objective
    )
    m = rollout.fly_batch(
        plant, ref, policy, jnp.asarray(worst.wind)[None], jnp.asarray(worst.eta0)[None], True
    ).to_numpy()
    return Replay(
        strategy=strategy,
        wind_class=wind_class,
        sample=ADVERSARIAL,
        metrics=_row(m, 0),
        wind=np.asarray(worst.wind),
        eta0=np.asarray(worst.eta0),
        path=_recorded_path(plant, ref, policy, np.asarray(worst.wind), worst.eta0, with_ratio),
    )


def write_replay(
    study, results_root: Path, strategy: str, wind_class: str, sample: int | str
) -> Path:
    """Replay a sample of a study that has run (its funnel.npz is read from its results) and
    write `replays/<strategy>_<class>_<sample>/` in its result folder: replay.json (the
    metrics), path.csv, wind.csv and path.png."""
    from jaxscp import plotting
    from jaxscp.scp import ScpEngine
    from jaxscp.study import MANIFEST, RunOptions, StudyContext, nominal_segment, write_json

    if "montecarlo" not in study.sections:
        raise ConfigError(f"{study.name}: the study has no [montecarlo] table to replay")
    folder = Path(results_root) / study.name
    if not (folder / MANIFEST).exists():
        raise ConfigError(f"{folder}: no completed run of study {study.name!r}; run it first")
    cfg = study.sections["montecarlo"]
    engine = ScpEngine(study.scenario, study.scp)
    result = engine.solve(nominal_segment(study.scenario))
    if not result.converged:
        raise ConfigError(f"nominal SCP: {result.message}")
    shared = {"funnel_npz": folder / "funnel.npz"} if (folder / "funnel.npz").exists() else {}
    ctx = StudyContext(
        study=study,
        nominal=result.trajectory,
        nominal_result=result,
        engine=engine,
        out_dir=folder,
        options=RunOptions(progress=False),
        shared=shared,
    )
    r = replay(ctx, cfg, strategy, wind_class, sample)
    out = folder / "replays" / f"{strategy}_{wind_class}_{sample}"
    out.parent.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=out.parent))
    try:
        record = dataclasses.asdict(r) | {"wind": None, "path": None}
        write_json(tmp / "replay.json", {**record, "eta0": r.eta0.tolist(), "study": study.name})
        pd.DataFrame(r.path, columns=["px", "py", "pz"]).to_csv(
            tmp / "path.csv", index=False, float_format="%.17g"
        )
        N, P = r.wind.shape[:2]
        wind = pd.DataFrame(r.wind.reshape(N * P, 3), columns=["wx", "wy", "wz"])
        wind.insert(0, "part", np.tile(np.arange(P), N))
        wind.insert(0, "interval", np.repeat(np.arange(N), P))
        wind.to_csv(tmp / "wind.csv", index=False, float_format="%.17g")
        title = (
            f"{strategy}, {wind_class} sample {sample}: min clearance "
            f"{r.metrics['min_clearance_path']:.4f} m"
        )
        paths = {"nominal": np.asarray(result.trajectory.x)[:, :3], strategy: r.path}
        (tmp / "path.png").write_bytes(plotting.flights_figure(study.scenario, paths, title))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out
