"""Studies: a TOML file naming a scenario, SCP settings and optional sections, run into an
atomically written result folder."""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import multiprocessing
import os
import platform
import re
import shutil
import signal
import tempfile
import threading
import time
import tomllib
import warnings
from collections.abc import Collection, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from jaxscp.config import (
    ConfigError,
    Scenario,
    ScpConfig,
    WindConfig,
    from_mapping,
    scenario_from_mapping,
    to_mapping,
)
from jaxscp.executor import check_address
from jaxscp.lqr import LqrConfig
from jaxscp.obstacles import Obstacle, Sphere
from jaxscp.planning import nominal_segment
from jaxscp.scp import ScpEngine, ScpResult
from jaxscp.trajectory import Trajectory

log = logging.getLogger("jaxscp")

# Optional study sections, run in this order: table name -> module with CONFIG, validate, run.
SECTIONS: dict[str, str] = {
    "strategies": "jaxscp.strategies.section",
    "funnel": "jaxscp.funnel.section",
    "montecarlo": "jaxscp.montecarlo.section",
    "rare_events": "jaxscp.montecarlo.rare_events",
}


# Sections whose module has `precompute(study, cfg)`: work a study can start in another
# process (`Worker`) while this one works on the other sections.
PRECOMPUTED = ("strategies",)

# Sections that read the `[wind]` table, and its fields -> the section config's field names.
WIND_SECTIONS = ("funnel", "montecarlo")
WIND_FIELDS = {"w_max": "w_max", "axes": "wind_axes"}


@dataclass(frozen=True, kw_only=True)
class Study:
    """A parsed study file."""

    name: str
    scenario: Scenario
    scp: ScpConfig
    lqr: LqrConfig = field(default_factory=LqrConfig)
    wind: WindConfig | None = None  # the wind bound the funnel and the Monte Carlo share
    sections: Mapping[str, Any] = field(default_factory=dict)  # table name -> section config
    source: Path | None = None

    def to_mapping(self) -> dict[str, Any]:
        """The study as the tables of its file (JSON-ready; `study_from_mapping` inverts it)."""
        out = {
            "name": self.name,
            "scenario": to_mapping(self.scenario),
            "scp": to_mapping(self.scp),
            "lqr": to_mapping(self.lqr),
        }
        if self.wind is not None:
            out["wind"] = to_mapping(self.wind)
        for key, cfg in self.sections.items():
            table = to_mapping(cfg)
            if key in WIND_SECTIONS:
                for name in WIND_FIELDS.values():
                    table.pop(name)
            out[key] = table
        return out


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """Command-line choices that do not change the study's results."""

    samples_csv: bool = False  # also write per-sample rows
    progress: bool = True  # show progress bars on stderr
    scheduler: str | None = None  # dask scheduler address; overrides the study's, "" a local pool
    # sections with `precompute` start it in a spawned process (the calling script needs the
    # `if __name__ == "__main__":` guard); the CLI sets it
    background: bool = False
    worker: Worker | None = None  # a process started ahead for it (`start_worker`)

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
    precomputed: dict[str, Any] = field(default_factory=dict)  # table name -> its `precompute`


def section_module(name: str):
    return importlib.import_module(SECTIONS[name])


def study_from_mapping(data: Mapping[str, Any], source: Path | None = None) -> Study:
    data = dict(data)
    known = {"name", "scenario", "scp", "lqr", "wind", *SECTIONS}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    if "scenario" not in data:
        raise ConfigError("scenario: missing required table")
    name = data.get("name") or (source.stem if source else None)
    if not isinstance(name, str) or not name:
        raise ConfigError("name: missing study name")
    check_study_name(name)
    scenario = scenario_from_mapping(data["scenario"])
    scp = from_mapping(ScpConfig, data.get("scp", {}), "scp")
    lqr = from_mapping(LqrConfig, data.get("lqr", {}), "lqr")
    wind = None if "wind" not in data else _table(WindConfig, data["wind"], "wind")
    sections = {}
    for key in SECTIONS:
        if key in data:
            table = _table(dict, data[key], key)
            if key in WIND_SECTIONS:
                table = _with_wind(table, wind, key)
            module = section_module(key)
            cfg = from_mapping(module.CONFIG, table, key)
            module.validate(cfg, scenario, scp)
            sections[key] = cfg
    return Study(
        name=name, scenario=scenario, scp=scp, lqr=lqr, wind=wind, sections=sections, source=source
    )


def _table(cls: type, value: Any, key: str) -> Any:
    """`value` as the table `key` of a study: a dict, or the config `cls` built from it."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
    return dict(value) if cls is dict else from_mapping(cls, value, key)


def _with_wind(table: dict, wind: WindConfig | None, key: str) -> dict:
    """A wind-reading section's table with the `[wind]` table's bound and axes filled in."""
    for name in WIND_FIELDS.values():
        if name in table:
            raise ConfigError(
                f"{key}.{name}: the wind is set once, in the [wind] table (w_max, axes)"
            )
    if wind is None:
        raise ConfigError(f"wind: missing table (w_max, axes); the [{key}] table needs it")
    return {**table, **{f: getattr(wind, w) for w, f in WIND_FIELDS.items()}}


def load_study(path: Path) -> Study:
    """Parse and validate a study file; raises ConfigError naming the field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a study file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the study file ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: malformed TOML ({err})") from None
    return study_from_mapping(data, source=path)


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
    """A study could not complete; its partial output went to `<name>.failed/`, if anywhere."""


MANIFEST = "manifest.json"  # marks a complete result folder
FAILURE = "FAILED.json"  # marks a failed study's partial output


def run_study(study: Study, results_root: Path, options: RunOptions | None = None) -> Path:
    """Run every part of `study` into `results_root/<name>`, written whole or not at all.
    A section module's optional `prepare(cfg, options)` (a context manager: an executor, say)
    is entered before any work, so a resource that cannot be had fails the run at once."""
    options = options or RunOptions()
    check_study_name(study.name)
    results_root = Path(results_root)
    check_replaceable(results_root / study.name, study.name, MANIFEST)
    with contextlib.ExitStack() as stack:
        resources = {}
        for key, cfg in study.sections.items():
            prepare = getattr(section_module(key), "prepare", None)
            if prepare is not None:
                resources[key] = stack.enter_context(prepare(cfg, options))
        return _run(study, results_root, options, resources)


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}")


def check_study_name(name: str) -> None:
    """A study name is a plain folder name: letters, digits, '_', '-', '.', not starting with
    '.' or '-' (so never '.', '..', a path or an absolute path)."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name.startswith("-"):
        raise ConfigError(
            f"name: {name!r} is not a plain folder name (letters, digits, '_', '-', '.'; "
            "at most 100 characters, not starting with '.' or '-')"
        )


def check_replaceable(folder: Path, name: str, marker: str) -> None:
    """Raise ConfigError unless `folder` is absent or is a jaxscp folder of study `name` (it
    holds `marker`, a JSON file naming the study): jaxscp never removes what it did not write."""
    if not folder.exists() and not folder.is_symlink():
        return
    try:
        owner = json.loads((folder / marker).read_text()).get("study")
    except (OSError, ValueError, AttributeError):
        owner = None
    if folder.is_symlink() or not folder.is_dir() or owner != name:
        raise ConfigError(
            f"{folder}: exists and is not a jaxscp folder of study {name!r} (no {marker} naming "
            "it); jaxscp will not replace it: move it away or choose another --results"
        )


def _make_temporary(results_root: Path, name: str) -> Path:
    """A fresh temporary folder in `results_root` with the usual (umask) permissions."""
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=results_root))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    return tmp


def _replace(tmp: Path, final: Path, name: str, marker: str) -> None:
    """Move `tmp` to `final`; a previous `final` (checked to be ours) is moved aside first and
    removed only once the new folder is in place."""
    check_replaceable(final, name, marker)
    with _signals_deferred():
        old = None
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".old-{name}-", dir=final.parent))
            os.replace(final, old / name)
        try:
            os.replace(tmp, final)
        except BaseException:
            if old is not None:  # put the previous result back
                os.replace(old / name, final)
            raise
        finally:
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT and SIGTERM (delivered on exit) while folders are swapped, where the OS
    and the thread allow it."""
    held = {signal.SIGINT, signal.SIGTERM}
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not (
        threading.main_thread()
    ):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _keep_failed(tmp: Path, results_root: Path, name: str, err: Exception) -> Path | None:
    """Keep a failed study's partial output as `<name>.failed/` with FAILED.json naming the
    cause; None (and the output dropped) where a folder of that name is not ours."""
    failed = results_root / f"{name}.failed"
    cause = str(err) or type(err).__name__
    write_json(tmp / FAILURE, {"study": name, "failed": True, "cause": cause})
    try:
        _replace(tmp, failed, name, FAILURE)
    except (ConfigError, OSError) as why:
        log.warning("%s: partial output not kept (%s)", name, why)
        return None
    return failed


def _run(study: Study, results_root: Path, options: RunOptions, resources: dict) -> Path:
    results_root.mkdir(parents=True, exist_ok=True)
    tmp = _make_temporary(results_root, study.name)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            manifest = _write_results(study, tmp, options, resources)
        manifest["warnings"] = summarise_warnings(caught)
        write_json(tmp / MANIFEST, manifest)
        final = results_root / study.name
        _replace(tmp, final, study.name, MANIFEST)
        return final
    except Exception as err:
        kept = _keep_failed(tmp, results_root, study.name, err) if tmp.exists() else None
        if kept is not None:
            log.info("%s: partial output of the failed run kept in %s", study.name, kept)
        raise
    finally:  # an interrupt (KeyboardInterrupt, the CLI's SIGTERM) leaves nothing behind
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def summarise_warnings(caught: list[warnings.WarningMessage]) -> list[dict[str, Any]]:
    """Python warnings raised during a run (solver accuracy notes, say), counted by message,
    and logged once each."""
    counts: dict[tuple[str, str], int] = {}
    for w in caught:
        key = (w.category.__name__, str(w.message).strip().splitlines()[0])
        counts[key] = counts.get(key, 0) + 1
    for (category, message), n in counts.items():
        log.warning("warning (%d x, %s): %s", n, category, message)
    return [{"category": c, "message": m, "count": n} for (c, m), n in counts.items()]


def _write_results(study: Study, tmp: Path, options: RunOptions, resources: dict) -> dict:
    """Every part of the study written into `tmp`; returns the manifest. A section module's
    optional `precompute(study, cfg)` (work that needs the study alone, and no other section's
    output) runs in another process from the start with `options.background`, where there are
    other sections to overlap it with and a core for it; its value reaches the section's `run`
    as ctx.precomputed[key], and that section runs after the others. What each section warns
    is replayed in the study's order, so the manifest is the one a run in one process writes."""
    from jaxscp import plotting  # matplotlib only when a study actually runs
    from jaxscp.metrics import plan_metrics

    t_start = time.perf_counter()
    with contextlib.ExitStack() as stack:
        background = {}
        ahead = options.worker  # started before the study was loaded: already judged worth it
        for key, cfg in study.sections.items():
            if key not in PRECOMPUTED:
                continue
            if ahead is not None:
                worker, ahead = ahead, None
            elif options.background and _worth_a_process(study.sections):
                worker = Worker(SECTIONS[key])
            else:
                continue
            background[key] = stack.enter_context(_Background(key, study, cfg, worker))
        engine = ScpEngine(study.scenario, study.scp)
        segment = nominal_segment(study.scenario)
        t0 = time.perf_counter()
        engine.subproblem_for(segment)
        build_s = time.perf_counter() - t0
        result = engine.solve(segment)
        result.history_frame().to_csv(tmp / "scp_history.csv", index=False, float_format="%.10g")
        if not result.converged:
            hint = obstacle_hint(study.scenario, study.scp.clearance_buffer)
            raise StudyFailed(f"nominal SCP: {result.message}{hint}")
        nominal = result.trajectory
        log.info(
            "nominal: %s in %d iterations, %.3f s",
            result.status,
            len(result.history),
            result.solve_s,
        )
        nominal.to_csv(tmp / "nominal.csv")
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
        order = [k for k in study.sections if k not in background] + list(background)
        entries, said = {}, {}
        for key in order:
            t0 = time.perf_counter()
            with _held(said.setdefault(key, [])):
                if key in background:
                    ctx.precomputed[key] = background[key].result(said[key])
                entry = section_module(key).run(ctx, study.sections[key])
            entries[key] = {**(entry or {}), "wall_s": time.perf_counter() - t0}
    for key in study.sections:  # the sections' warnings in the study's order
        for record in said.get(key, []):
            _replay(record)
    iterations = len(result.history)
    return {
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
        "sections": {key: entries[key] for key in study.sections},
        "wall_s": time.perf_counter() - t_start,
    }


def _worth_a_process(sections: Collection[str]) -> bool:
    """Whether a section's precompute pays for its own process: the study has other
    `sections` to overlap it with, and a core is idle besides this process's (on busy cores
    the process only adds its start)."""
    return len(sections) > 1 and _cores_to_spare()


def _cores_to_spare() -> bool:
    from jaxscp.executor import idle_cores

    return idle_cores() >= 1.5


def start_worker(path: Path) -> Worker | None:
    """The process for the precompute of the study file at `path`, started now so that it
    imports while this process loads the study (`RunOptions.worker`); None where the study
    has no section to overlap it with, no core is idle, or the file does not parse (loading
    it says why)."""
    try:
        keys = set(tomllib.loads(Path(path).read_text(encoding="utf-8")))
    except (OSError, ValueError):  # TOMLDecodeError and UnicodeDecodeError are ValueErrors
        return None
    sections = [key for key in SECTIONS if key in keys]
    ahead = [key for key in sections if key in PRECOMPUTED]
    if not ahead or not _worth_a_process(sections):
        return None
    return Worker(SECTIONS[ahead[0]]).start()


class Worker:
    """One spawned process (JAX is not fork-safe) for a section's precompute, importing the
    section's `module` as it starts. It starts at `start` or at the first `submit`; `close`
    stops it if it is still busy, and waits for it."""

    def __init__(self, module: str):
        self._pool = ProcessPoolExecutor(
            1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=importlib.import_module,
            initargs=(module,),
        )
        self._futures: list[Future] = []

    def start(self) -> Worker:
        self.submit(int)
        return self

    def submit(self, fn: Any, *args: Any) -> Future:
        from jaxscp.executor import sigint_held_from_children

        with sigint_held_from_children():  # Ctrl-C reaches this process, which stops the worker
            self._futures.append(self._pool.submit(fn, *args))
        return self._futures[-1]

    def close(self) -> None:
        if not all(f.done() for f in self._futures):  # a failure or an interrupt: stop it now
            for process in list(self._pool._processes.values()):  # (no public handle)
                process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# A record held for replay: a Python warning, or a log record.
Said = warnings.WarningMessage | logging.LogRecord


class _Holder(logging.Handler):
    def __init__(self, into: list[Said]):
        super().__init__()
        self.into = into

    def emit(self, record: logging.LogRecord) -> None:
        record.msg, record.args, record.exc_info = record.getMessage(), None, None
        self.into.append(record)


@contextlib.contextmanager
def _held(into: list[Said], logs: bool = False):
    """Python warnings of the block (with `logs`, jaxscp's log records too) appended to `into`
    for replay instead of recorded or shown."""
    own = logging.getLogger("jaxscp")
    holder, propagate = _Holder(into), own.propagate
    if logs:
        own.addHandler(holder)
        own.propagate = False
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                yield
            finally:
                into.extend(caught)
    finally:
        own.removeHandler(holder)
        own.propagate = propagate


def _replay(said: Said) -> None:
    if isinstance(said, logging.LogRecord):
        logging.getLogger(said.name).handle(said)
    else:
        warnings.warn_explicit(said.message, said.category, said.filename, said.lineno)


def _precompute(key: str, study: Study, cfg: Any, jax_settings: dict, level: int) -> tuple:
    """In the background process: section `key`'s `precompute`, in the settings of the study's
    process; returns its value and what it warned and logged."""
    import jax

    for name, value in jax_settings.items():
        jax.config.update(name, value)
    logging.getLogger("jaxscp").setLevel(level)
    said: list[Said] = []
    with _held(said, logs=True):
        value = section_module(key).precompute(study, cfg)
    for w in said:  # warnings travel as their category and first line
        if isinstance(w, warnings.WarningMessage):
            w.message, w.source, w.file = _first_line(w.message), None, None
    return value, said


def _first_line(message: Warning | str) -> str:
    return (str(message).strip().splitlines() or [""])[0]


JAX_SETTINGS = (
    "jax_enable_x64",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
)


class _Background:
    """`_precompute` for one section in `worker`, submitted on entering; the worker is closed
    on leaving (stopped if it has not finished)."""

    def __init__(self, key: str, study: Study, cfg: Any, worker: Worker):
        self.key, self.study, self.cfg, self.worker = key, study, cfg, worker

    def __enter__(self) -> _Background:
        import jax

        settings = {name: getattr(jax.config, name) for name in JAX_SETTINGS}
        level = logging.getLogger("jaxscp").getEffectiveLevel()
        self._future = self.worker.submit(
            _precompute, self.key, self.study, self.cfg, settings, level
        )
        return self

    def result(self, said: list[Said]) -> Any:
        """The section's precomputed value; its log records are handled now, its warnings go
        to `said`."""
        try:
            value, records = self._future.result()
        except BrokenProcessPool as err:
            raise StudyFailed(
                f"{self.key}: the background process died ({err}; a script that runs a study "
                "with RunOptions(background=True) needs the `if __name__ == '__main__':` guard)"
            ) from None
        for record in records:
            if isinstance(record, logging.LogRecord):
                _replay(record)
            else:
                said.append(record)
        return value

    def __exit__(self, *exc: object) -> None:
        self.worker.close()


def obstacle_hint(scenario: Scenario, margin: float) -> str:
    """A note naming the obstacles that overlap once every one grows by `margin` (m), for
    the message of a failed solve ('' when none do)."""
    grown = [o.inflated(margin) for o in scenario.obstacles]
    pairs = []
    for i in range(len(grown)):
        for j in range(i + 1, len(grown)):
            a, b = grown[i], grown[j]
            if isinstance(a, Sphere) and isinstance(b, Sphere):
                d = float(np.linalg.norm(np.subtract(a.center, b.center)))
                if d < a.radius + b.radius:
                    pairs.append(
                        f"obstacles[{i}] and [{j}] ({d:.3g} m apart, radii {a.radius:.3g} + "
                        f"{b.radius:.3g} m)"
                    )
            elif (depth := _overlap(a, b)) > 0:
                pairs.append(f"obstacles[{i}] and [{j}] (overlapping by {depth:.3g} m)")
    if not pairs:
        return ""
    grown_by = f" grown by {margin:g} m" if margin else ""
    return f"; note: overlapping obstacles{grown_by}: {', '.join(pairs)}"


def _overlap(a: Obstacle, b: Obstacle) -> float:
    """How far (m) a cylinder and another obstacle reach into each other (<= 0: apart, as the
    horizontal or vertical gap for two pillars, the sphere's distance to the pillar less its
    radius for a sphere)."""
    if isinstance(a, Sphere):
        a, b = b, a
    if isinstance(b, Sphere):
        return b.radius - float(a.signed_distance(np.asarray(b.center, dtype=float)))
    side = a.radius + b.radius - float(np.linalg.norm(np.subtract(a.center, b.center)))
    (lo_a, hi_a), (lo_b, hi_b) = a.z_range, b.z_range
    return min(side, min(hi_a, hi_b) - max(lo_a, lo_b))
