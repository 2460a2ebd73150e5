"""`jaxscp bench --latency`: how long a user waits for a nominal plan, and for the paper
study, from the shell.

Whole processes of `jaxscp run studies/nominal.toml` (the paper scenario, no sections) and of
`jaxscp run studies/paper.toml` (nominal, strategies, funnel), timed from spawn to exit (wall
time, and CPU time, user + system, which other load on the machine inflates less): the median
of `repeats` runs after a warm-up, with the compilation caches (XLA programs, cvxpy problems)
warm and with them off, against the nominal SCP solve those runs report (the baseline
measured in the same run). One more process per study, run with `python -X importtime` and
counting JAX's compilation events and `jaxscp.cvxpy_cache`'s log, gives the time spent
importing (in all, and per heavy package) and how many XLA programs and cvxpy problems the
study compiles (or loads compiled); whether it loaded JAX, dask, pandas or matplotlib is a
row each. Rows go to RESULTS/bench/latency.csv in the columns of bench.csv.

This module imports only the standard library until it writes the table, so the processes it
instruments are the command's own.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

NOMINAL_STUDY = Path(__file__).resolve().parent.parent / "studies" / "nominal.toml"
PAPER_STUDY = NOMINAL_STUDY.with_name("paper.toml")  # nominal, strategies, funnel
COLUMNS = ["name", "value", "unit", "baseline", "baseline_value", "ratio"]

# packages whose import a nominal plan should not pay for, or pays the most for
WATCHED = (
    "jax",
    "dask",
    "distributed",
    "pandas",
    "matplotlib",
    "matplotlib.pyplot",
    "cvxpy",
    "scipy.stats",
)
_COMPILED = "/jax/core/compile/backend_compile_duration"  # each XLA program, cached or not
_CACHE_HIT = "/jax/compilation_cache/cache_hits"

_RUN_MAIN = "import sys; from jaxscp.cli import main; sys.exit(main())"
_RUN_INSTRUMENTED = (
    "import sys; from jaxscp.latency import instrumented_main; sys.exit(instrumented_main())"
)


def instrumented_main(argv: Sequence[str] | None = None) -> int:
    """`jaxscp` with `argv[1:]`, then a JSON report written to `argv[0]`: the exit status,
    JAX's compilation events by name, and which of `WATCHED` were imported."""
    from jaxscp.deferred import on_jax_import

    argv = list(sys.argv[1:] if argv is None else argv)
    report, args = Path(argv[0]), argv[1:]
    events: dict[str, int] = {}

    def count(name: str, *_: Any, **__: Any) -> None:
        events[name] = events.get(name, 0) + 1

    def listen(jax: Any) -> None:
        import jax.monitoring

        jax.monitoring.register_event_listener(count)
        jax.monitoring.register_event_duration_secs_listener(count)

    on_jax_import(listen)
    problems = {"compiled": 0, "loaded": 0}  # cvxpy problems, from jaxscp.cvxpy_cache's log

    class Counter(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            for what in problems:
                problems[what] += record.getMessage().startswith(f"cvxpy cache: {what}")

    cache_log = logging.getLogger("jaxscp.cvxpy_cache")
    cache_log.addHandler(Counter())
    cache_log.setLevel(logging.DEBUG)
    cache_log.propagate = False  # counted here, not printed
    from jaxscp.cli import main

    status = main(args)
    modules = {name: name in sys.modules for name in WATCHED}
    info = {"status": status, "events": events, "problems": problems, "modules": modules}
    report.write_text(json.dumps(info))
    return status


def import_times(stderr: str) -> dict[str, float]:
    """From `python -X importtime` output: 'total' (s, every top-level import, those made
    inside functions at run time included) and each module's import (s, cumulative)."""
    total, times = 0.0, {}
    for line in stderr.splitlines():
        parts = line.split("|")
        if not line.startswith("import time:") or len(parts) != 3:
            continue
        cumulative, name = parts[1].strip(), parts[2]
        if not cumulative.isdigit():
            continue  # the header line
        times[name.strip()] = int(cumulative) * 1e-6  # each module is listed once
        if name[1:2] != " ":  # one space before a top-level name, more for nested ones
            total += int(cumulative) * 1e-6
    return {"total": total, **times}


def _env(cache: bool) -> dict[str, str]:
    env = dict(os.environ)
    if not cache:
        env["JAXSCP_CACHE_DIR"] = "off"
    return env


def _jaxscp(command: str, args: Sequence[str], env: Mapping[str, str], *flags: str):
    """One `jaxscp` process: (wall s from spawn to exit, its CPU s, completed process)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, *flags, "-c", command, *args], env=env, capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"jaxscp {' '.join(args)}: exit status {done.returncode}: {tail}")
    return wall, cpu, done


def _solve_s(results: Path, name: str) -> float:
    return float(json.loads((results / name / "manifest.json").read_text())["nominal"]["solve_s"])


def latency_rows(study: Path = NOMINAL_STUDY, repeats: int = 3) -> list[tuple]:
    """The latency rows (name, value, unit, baseline, baseline_value, ratio) of `study`: wall
    and CPU time (user + system, less sensitive to other load on the machine) per process."""
    study = Path(study)
    name = _study_name(study)
    rows: list[tuple] = []
    with tempfile.TemporaryDirectory(prefix="jaxscp-latency-") as tmp:
        results = Path(tmp) / "results"
        args = ["run", str(study), "--results", str(results), "--quiet"]
        _jaxscp(_RUN_MAIN, args, _env(cache=True))  # warm-up: disk caches, the XLA cache
        timed: dict[str, tuple[float, float]] = {}
        solves = []
        for label, cache in (("cache_warm", True), ("cache_off", False)):
            runs = []
            for _ in range(repeats):
                runs.append(_jaxscp(_RUN_MAIN, args, _env(cache))[:2])
                solves.append(_solve_s(results, name))
            timed[label] = tuple(statistics.median(r[i] for r in runs) for i in (0, 1))
        solve = statistics.median(solves)
        base = f"{name}_scp_solve_s"
        for label, (wall, cpu) in timed.items():
            rows.append((f"{name}_process_s_{label}", wall, "s", base, solve))
            rows.append((f"{name}_process_cpu_s_{label}", cpu, "s", base, solve))
        rows.append((base, solve, "s", "", None))

        report = Path(tmp) / "report.json"
        imports: dict[str, float] = {}
        modules: dict[str, bool] = {}
        for label, cache in (("cache_warm", True), ("cache_off", False)):
            flags = ("-X", "importtime")
            done = _jaxscp(_RUN_INSTRUMENTED, [str(report), *args], _env(cache), *flags)[2]
            info = json.loads(report.read_text())
            compiled, hits = info["events"].get(_COMPILED, 0), info["events"].get(_CACHE_HIT, 0)
            rows.append((f"{name}_xla_programs_{label}", compiled, "programs", "", None))
            rows.append((f"{name}_xla_cache_hits_{label}", hits, "programs", "", None))
            for what, count in info["problems"].items():
                rows.append((f"{name}_cvxpy_{what}_{label}", count, "problems", "", None))
            if label == "cache_warm":
                imports, modules = import_times(done.stderr), info["modules"]
        warm = f"{name}_process_s_cache_warm"
        rows.append((f"{name}_imports_s", imports["total"], "s", warm, timed["cache_warm"][0]))
        for module in WATCHED:
            if modules[module]:
                rows.append((f"{name}_imports_s_{module}", imports.get(module, 0.0), "s", "", None))
        for module in WATCHED:
            rows.append((f"{name}_loads_{module}", int(modules[module]), "bool", "", None))
    return [(*r, r[1] / r[4] if r[4] else None) for r in rows]


def _study_name(study: Path) -> str:
    import tomllib

    return tomllib.loads(study.read_text(encoding="utf-8")).get("name") or study.stem


def run_latency_bench(results_root: Path, repeats: int = 3) -> Path:
    """Measure the nominal and the paper study's latency into results_root/bench/latency.csv;
    the folder."""
    import pandas as pd

    rows = latency_rows(NOMINAL_STUDY, repeats)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    rows.append(("python_start_s", time.perf_counter() - t0, "s", "", None, None))
    rows += latency_rows(PAPER_STUDY, repeats)
    folder = Path(results_root) / "bench"
    folder.mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame(rows, columns=COLUMNS)
    frame.to_csv(folder / "latency.csv", index=False, float_format="%.6g")
    return folder
