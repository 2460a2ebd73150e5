"""Studies: a TOML file naming a scenario, SCP settings and optional sections, run into an
atomically written result folder."""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from jaxscp.config import (
    ConfigError,
    Scenario,
    ScpConfig,
    from_mapping,
    scenario_from_mapping,
    to_mapping,
)
from jaxscp.executor import check_address
from jaxscp.lqr import LqrConfig
from jaxscp.scp import ScpEngine, ScpResult, Segment
from jaxscp.trajectory import Trajectory

log = logging.getLogger("jaxscp")

# Optional study sections, run in this order: table name -> module with CONFIG, validate, run.
SECTIONS: dict[str, str] = {
    "strategies": "jaxscp.strategies.section",
    "funnel": "jaxscp.funnel.section",
    "montecarlo": "jaxscp.montecarlo.section",
}


@dataclass(frozen=True, kw_only=True)
class Study:
    """A parsed study file."""

    name: str
    scenario: Scenario
    scp: ScpConfig
    lqr: LqrConfig = field(default_factory=LqrConfig)
    sections: Mapping[str, Any] = field(default_factory=dict)  # table name -> section config
    source: Path | None = None

    def to_mapping(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "scenario": to_mapping(self.scenario),
            "scp": to_mapping(self.scp),
            "lqr": to_mapping(self.lqr),
            **{k: to_mapping(v) for k, v in self.sections.items()},
        }


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """Command-line choices that do not change the study's results."""

    samples_csv: bool = False  # also write per-sample rows
    progress: bool = True  # show progress bars on stderr
    scheduler: str | None = None  # dask scheduler address; overrides the study's, "" a local pool

    def __post_init__(self) -> None:
        if self.scheduler:
            check_address(self.scheduler, "--scheduler")


@dataclass(kw_only=True)
class StudyContext:
    """What a section sees: the study, its nominal, the engine, and the folder to write into."""

    study: Study
    nominal: Trajectory
    nominal_result: ScpResult
    engine: ScpEngine
    out_dir: Path
    options: RunOptions
    shared: dict[str, Any] = field(default_factory=dict)  # results handed between sections
    resources: dict[str, Any] = field(default_factory=dict)  # table name -> what `prepare` opened


def section_module(name: str):
    return importlib.import_module(SECTIONS[name])


def study_from_mapping(data: Mapping[str, Any], source: Path | None = None) -> Study:
    data = dict(data)
    known = {"name", "scenario", "scp", "lqr", *SECTIONS}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    if "scenario" not in data:
        raise ConfigError("scenario: missing required table")
    name = data.get("name") or (source.stem if source else None)
    if not isinstance(name, str) or not name:
        raise ConfigError("name: missing study name")
    scenario = scenario_from_mapping(data["scenario"])
    scp = from_mapping(ScpConfig, data.get("scp", {}), "scp")
    lqr = from_mapping(LqrConfig, data.get("lqr", {}), "lqr")
    sections = {}
    for key in SECTIONS:
        if key in data:
            module = section_module(key)
            cfg = from_mapping(module.CONFIG, data[key], key)
            module.validate(cfg, scenario)
            sections[key] = cfg
    return Study(name=name, scenario=scenario, scp=scp, lqr=lqr, sections=sections, source=source)


def load_study(path: Path) -> Study:
    """Parse and validate a study file; raises ConfigError naming the field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: malformed TOML ({err})") from None
    return study_from_mapping(data, source=path)


def nominal_segment(scenario: Scenario) -> Segment:
    return Segment(
        x_init=np.array(scenario.x_init),
        x_final=np.array(scenario.x_final),
        n_intervals=scenario.n_intervals,
        u_init=None if scenario.u_init is None else np.array(scenario.u_init),
        u_final=None if scenario.u_final is None else np.array(scenario.u_final),
    )


def package_versions() -> dict[str, str]:
    names = ["jaxscp", "jax", "jaxlib", "numpy", "scipy", "cvxpy", "clarabel", "ecos", "pandas"]
    out = {"python": platform.python_version()}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = "not installed"
    return out


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class StudyFailed(RuntimeError):
    """A study could not complete; nothing was written to its result folder."""


def run_study(study: Study, results_root: Path, options: RunOptions | None = None) -> Path:
    """Run every part of `study` into `results_root/<name>`, written whole or not at all.
    A section module's optional `prepare(cfg, options)` (a context manager: an executor, say)
    is entered before any work, so a resource that cannot be had fails the run at once."""
    options = options or RunOptions()
    with contextlib.ExitStack() as stack:
        resources = {}
        for key, cfg in study.sections.items():
            prepare = getattr(section_module(key), "prepare", None)
            if prepare is not None:
                resources[key] = stack.enter_context(prepare(cfg, options))
        return _run(study, Path(results_root), options, resources)


def _run(study: Study, results_root: Path, options: RunOptions, resources: dict) -> Path:
    from jaxscp import plotting  # matplotlib only when a study actually runs
    from jaxscp.metrics import plan_metrics

    results_root.mkdir(parents=True, exist_ok=True)
    final = results_root / study.name
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{study.name}-", dir=results_root))
    try:
        t_start = time.perf_counter()
        engine = ScpEngine(study.scenario, study.scp)
        segment = nominal_segment(study.scenario)
        t0 = time.perf_counter()
        engine.subproblem_for(segment)
        build_s = time.perf_counter() - t0
        result = engine.solve(segment)
        if not result.converged:
            raise StudyFailed(f"nominal SCP: {result.message}")
        nominal = result.trajectory
        log.info(
            "nominal: %s in %d iterations, %.3f s",
            result.status,
            len(result.history),
            result.solve_s,
        )
        nominal.to_csv(tmp / "nominal.csv")
        result.history_frame().to_csv(tmp / "scp_history.csv", index=False, float_format="%.10g")
        (tmp / "figures").mkdir()
        plotting.nominal_figures(study.scenario, nominal, tmp / "figures")
        ctx = StudyContext(
            study=study,
            nominal=nominal,
            nominal_result=result,
            engine=engine,
            out_dir=tmp,
            options=options,
            resources=resources,
        )
        sections_manifest = {}
        for key, cfg in study.sections.items():
            t0 = time.perf_counter()
            entry = section_module(key).run(ctx, cfg)
            sections_manifest[key] = {**(entry or {}), "wall_s": time.perf_counter() - t0}
        iterations = len(result.history)
        manifest = {
            "study": study.name,
            "source": str(study.source) if study.source else None,
            "configuration": study.to_mapping(),
            "versions": package_versions(),
            "solver": study.scp.solver,
            "nominal": {
                "status": result.status,
                "iterations": iterations,
                "build_s": build_s,
                "solve_s": result.solve_s,
                "per_iteration_s": result.solve_s / iterations,
                "metrics": plan_metrics(study.scenario, nominal).to_dict(),
            },
            "sections": sections_manifest,
            "wall_s": time.perf_counter() - t_start,
        }
        write_json(tmp / "manifest.json", manifest)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        return final
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
