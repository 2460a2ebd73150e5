"""The `jaxscp` command line: bad input, failed solves, the files of a successful run,
interrupts, OS errors, what it prints on stderr, `check`, `--help` and `--version`."""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxscp.cli import main
from jaxscp.scp import ConvexSubproblem
from jaxscp.study import SECTIONS, load_study, study_from_mapping

ROOT = Path(__file__).parent.parent
PAPER = ROOT / "studies" / "paper.toml"
CUSTOM = ROOT / "studies" / "custom_scenario.toml"
STUDIES = sorted((ROOT / "studies").glob("*.toml"))
NOMINAL_COLUMNS = ["t", "px", "py", "pz", "vx", "vy", "vz", "ux", "uy", "uz"]
HISTORY_COLUMNS = ["iteration", "cost", "fuel", "step", "virtual_control", "status", "solve_s"]


def foundation_toml() -> str:
    """studies/paper.toml without the optional section tables (strategies, funnel, Monte
    Carlo), which other tests cover: the nominal part of the study only."""
    keep, out = True, []
    for line in PAPER.read_text().splitlines():
        header = re.match(r"^\s*\[\[?\s*([A-Za-z_][\w-]*)\s*[\].]", line)
        if header:
            keep = header.group(1) not in SECTIONS
        if keep:
            out.append(line)
    return "\n".join(out) + "\n"


def with_scenario_lines(text: str, *lines: str) -> str:
    """Insert `lines` at the top of the [scenario] table."""
    head, sep, tail = text.partition("[scenario]\n")
    assert sep, "paper.toml has no [scenario] table"
    return head + sep + "".join(line + "\n" for line in lines) + tail


def run_cli(tmp_path: Path, text: str, capsys) -> tuple[int, str, Path]:
    study = tmp_path / "paper.toml"
    study.write_text(text)
    results = tmp_path / "results"
    rc = main(["run", str(study), "--results", str(results), "--no-progress"])
    return rc, capsys.readouterr().err, results


def assert_one_line_error(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxscp: error:"), err
    for w in words:
        assert w in lines[0], (w, err)
    assert "Traceback" not in err


BAD_SCENARIO = [
    ("negative_radius", ['obstacles = [{center = [0.0, 5.0, 0.0], radius = -1.0}]'],
     ["scenario.obstacles[0].radius"]),
    ("zero_radius", ['obstacles = [{center = [0.0, 5.0, 0.0], radius = 0.0}]'],
     ["scenario.obstacles[0].radius"]),
    ("start_inside", ["x_init = [-5.0, -1.0, 0.0, 0.0, 0.0, 0.0]"],
     ["scenario.x_init", "obstacles[0]"]),
    ("goal_inside", ["x_final = [5.0, 1.5, 0.0, 0.0, 0.0, 0.0]"],
     ["scenario.x_final", "obstacles[2]"]),
    ("no_hover", ["u_max = [20.0, 20.0, 9.0]"], ["scenario.u_max", "hover"]),
    ("dt_zero", ["dt = 0.0"], ["scenario.dt"]),
    ("dt_negative", ["dt = -0.4"], ["scenario.dt"]),
    ("n_zero", ["n_intervals = 0"], ["scenario.n_intervals"]),
    ("n_negative", ["n_intervals = -5"], ["scenario.n_intervals"]),
    ("unknown_key", ["colour = 'red'"], ["scenario.colour", "unknown key"]),
    ("wrong_type", ["dt = 'fast'"], ["scenario.dt"]),
]  # fmt: skip


@pytest.mark.parametrize(("lines", "words"), [c[1:] for c in BAD_SCENARIO],
                         ids=[c[0] for c in BAD_SCENARIO])  # fmt: skip
def test_bad_scenario_through_the_cli(tmp_path, capsys, lines, words):
    rc, err, results = run_cli(tmp_path, with_scenario_lines(foundation_toml(), *lines), capsys)
    assert rc != 0
    assert_one_line_error(err, *words)
    assert not results.exists()


FULL_SCENARIO = """name = "paper"
[scenario]
x_init = [-10.0, 0.0, 0.0, 0.0, 0.0, 0.0]
x_final = [10.0, 0.0, 0.0, 0.0, 0.0, 0.0]
n_intervals = 20
u_min = [-20.0, -20.0, -20.0]
u_max = [20.0, 20.0, 20.0]
x_min = [-10.0, -10.0, -10.0, -50.0, -50.0, -50.0]
x_max = [10.0, 10.0, 10.0, 50.0, 50.0, 50.0]
"""


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("name = 'paper'\n[scenario\npreset = 'paper'\n", ["malformed TOML"]),
        ("name = 'paper'\n[scenario]\npreset = 'paper'\ndt = 0.4\ndt = 0.5\n", ["malformed TOML"]),
        (FULL_SCENARIO, ["scenario.dt", "missing"]),  # no preset, no dt
        ("name = 'paper'\n", ["scenario", "missing"]),
        (FULL_SCENARIO + "dt = 0.4\n[scp]\ntrust_radus = 4.0\n", ["scp.trust_radus", "unknown"]),
        (FULL_SCENARIO + "dt = 0.4\n[scp]\nsolver = 'MOSEK'\n", ["scp.solver"]),
        (FULL_SCENARIO + "dt = 0.4\n[plots]\nshow = true\n", ["plots", "unknown"]),
    ],
    ids=["malformed", "duplicate_key", "missing_field", "missing_table", "unknown_scp_key",
         "bad_solver", "unknown_table"],
)  # fmt: skip
def test_bad_study_file_through_the_cli(tmp_path, capsys, text, words):
    rc, err, results = run_cli(tmp_path, text, capsys)
    assert rc != 0
    assert_one_line_error(err, *words)
    assert not results.exists()


def test_missing_study_file(tmp_path, capsys):
    results = tmp_path / "results"
    rc = main(["run", str(tmp_path / "nope.toml"), "--results", str(results)])
    assert rc != 0
    assert_one_line_error(capsys.readouterr().err, "nope.toml")
    assert not results.exists()


def test_bad_input_in_a_real_process(tmp_path):
    """The installed command's exit status and stderr, not only main()'s return value."""
    study = tmp_path / "paper.toml"
    study.write_text(with_scenario_lines(foundation_toml(), "n_intervals = 0"))
    results = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "jaxscp.cli", "run", str(study), "--results", str(results)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert_one_line_error(proc.stderr, "scenario.n_intervals")
    assert not results.exists()


def test_console_script_is_registered():
    scripts = {e.name: e.value for e in metadata.entry_points(group="console_scripts")}
    assert scripts.get("jaxscp") == "jaxscp.cli:main"


def leftovers(results: Path) -> list[str]:
    return sorted(p.name for p in results.iterdir()) if results.exists() else []


def without_failed(results: Path) -> list[str]:
    """What the results root holds besides the partial output a failed run keeps
    (`<name>.failed/`): result folders and temporary folders."""
    return [n for n in leftovers(results) if not n.endswith(".failed")]


def previous_results(folder: Path, name: str = "paper") -> dict[str, bytes]:
    """A result folder of an earlier run of study `name` (its manifest names it); its files."""
    (folder / "figures").mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps({"study": name}) + "\n")
    (folder / "marker.txt").write_text("previous run")
    (folder / "figures" / "nominal_xy.png").write_bytes(bytes(range(256)))
    return snapshot(folder)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_failed_solve_names_status_and_iteration(tmp_path, capsys, monkeypatch):
    original = ConvexSubproblem.solve
    calls = []

    def fail_second(self):
        calls.append(1)
        return ("infeasible", 0.0) if len(calls) == 2 else original(self)

    monkeypatch.setattr(ConvexSubproblem, "solve", fail_second)
    rc, err, results = run_cli(tmp_path, foundation_toml(), capsys)
    assert rc != 0
    assert_one_line_error(err, "infeasible", "iteration 2")
    assert without_failed(results) == []  # no study folder, no temporary folder


def test_failed_solve_keeps_the_previous_results(tmp_path, capsys, monkeypatch):
    old = tmp_path / "results" / "paper"
    before = previous_results(old)
    monkeypatch.setattr(ConvexSubproblem, "solve", lambda self: ("solver_error: boom", 0.0))
    rc, err, results = run_cli(tmp_path, foundation_toml(), capsys)
    assert rc != 0
    assert_one_line_error(err, "solver_error", "iteration 1")
    assert without_failed(results) == ["paper"]
    assert snapshot(old) == before


def test_non_convergence_is_an_error(tmp_path, capsys):
    text = foundation_toml().replace("max_iterations = 60", "max_iterations = 2")
    assert "max_iterations = 2" in text
    rc, err, results = run_cli(tmp_path, text, capsys)
    assert rc != 0
    assert_one_line_error(err, "2 iterations")
    assert without_failed(results) == []


RECEDING_TABLE = """
[montecarlo]
strategies = ["receding_scp"]
wind_classes = ["constant"]
samples = 4
receding_samples = 2
"""


def closed_port() -> int:
    """A local TCP port with nothing listening on it."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("where", ["cli", "study"])
def test_unreachable_scheduler_fails_before_any_work(tmp_path, capsys, monkeypatch, where):
    import jaxscp.study

    def no_work(*args, **kwargs):
        raise AssertionError("the study started work before connecting to the scheduler")

    monkeypatch.setattr(jaxscp.study, "ScpEngine", no_work)
    address = f"tcp://127.0.0.1:{closed_port()}"
    text = foundation_toml() + RECEDING_TABLE
    if where == "study":
        text += f'scheduler = "{address}"\n'
    study = tmp_path / "paper.toml"
    study.write_text(text)
    results = tmp_path / "results"
    argv = ["run", str(study), "--results", str(results), "--no-progress"]
    rc = main(argv + (["--scheduler", address] if where == "cli" else []))
    assert rc != 0
    assert_one_line_error(capsys.readouterr().err, f"scheduler {address}: cannot connect")
    assert not results.exists()


@pytest.mark.parametrize(
    ("flag", "line", "words"),
    [
        (["--scheduler", "localhost:8786"], "", ["--scheduler", "tcp://HOST:PORT"]),
        ([], 'scheduler = "127.0.0.1"', ["montecarlo.scheduler", "tcp://HOST:PORT"]),
        ([], "workers = -2", ["montecarlo.workers", ">= 0"]),
        ([], "receding_samples = 5", ["montecarlo.receding_samples", "<= samples (4)"]),
    ],
)
def test_bad_executor_settings_through_the_cli(tmp_path, capsys, flag, line, words):
    table = RECEDING_TABLE
    if line.startswith("receding_samples"):
        table, line = table.replace("receding_samples = 2", line), ""
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml() + table + line + "\n")
    results = tmp_path / "results"
    rc = main(["run", str(study), "--results", str(results), "--no-progress", *flag])
    assert rc != 0
    assert_one_line_error(capsys.readouterr().err, *words)
    assert not results.exists()


# ----------------------------------------------------------------------------------------------
# A successful run.


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """`jaxscp run` on the paper study's nominal part, once for the tests below."""
    root = tmp_path_factory.mktemp("run")
    study = root / "paper.toml"
    study.write_text(foundation_toml())
    assert dict(load_study(study).sections) == {}
    results = root / "results"
    rc = main(["run", str(study), "--results", str(results), "--no-progress"])
    assert rc == 0
    return study, results


def check_foundation_outputs(study_path: Path, results: Path) -> None:
    study = load_study(study_path)
    scen = study.scenario
    folder = results / study.name
    assert leftovers(results) == [study.name]
    assert (folder / "figures").is_dir()

    nominal = pd.read_csv(folder / "nominal.csv")
    assert list(nominal.columns) == NOMINAL_COLUMNS
    assert len(nominal) == scen.n_intervals + 1 == 21
    np.testing.assert_allclose(nominal["t"], 0.4 * np.arange(21), atol=1e-9)
    x = nominal[NOMINAL_COLUMNS[1:7]].to_numpy()
    u = nominal[NOMINAL_COLUMNS[7:]].to_numpy()
    np.testing.assert_allclose(x[0], scen.x_init, atol=1e-9)
    np.testing.assert_allclose(x[-1], scen.x_final, atol=1e-9)
    np.testing.assert_allclose(u[0], scen.u_init, atol=1e-9)
    np.testing.assert_allclose(u[-1], scen.u_final, atol=1e-9)
    # The written nominal satisfies the exact FOH dynamics (m = 1, dt = 0.4).
    dt, g = 0.4, np.array([0.0, 0.0, -9.81])
    p_next = x[:-1, :3] + dt * x[:-1, 3:] + dt**2 * (u[:-1] / 3 + u[1:] / 6) + g * dt**2 / 2
    v_next = x[:-1, 3:] + dt * (u[:-1] + u[1:]) / 2 + g * dt
    np.testing.assert_allclose(x[1:, :3], p_next, atol=1e-6)
    np.testing.assert_allclose(x[1:, 3:], v_next, atol=1e-6)

    history = pd.read_csv(folder / "scp_history.csv")
    assert list(history.columns) == HISTORY_COLUMNS
    n_it = len(history)
    assert n_it >= 2
    assert history["iteration"].tolist() == list(range(1, n_it + 1))
    assert set(history["status"]) <= {"optimal", "optimal_inaccurate"}
    assert (history["solve_s"] > 0).all()
    assert history["fuel"].iloc[-1] == pytest.approx(np.linalg.norm(u[:-1], axis=1).sum(), 1e-8)
    assert history["virtual_control"].iloc[-1] <= study.scp.tol_virtual

    manifest = json.loads((folder / "manifest.json").read_text())
    config = manifest["configuration"]
    assert config == json.loads(json.dumps(study.to_mapping()))
    again = study_from_mapping(config)
    assert (again.scenario, again.scp, again.lqr) == (study.scenario, study.scp, study.lqr)
    versions = manifest["versions"]
    for name in ("python", "jaxscp", "jax", "numpy", "scipy", "cvxpy", "clarabel"):
        assert versions.get(name) and versions[name] != "not installed", name
    assert versions["jaxscp"] == metadata.version("jaxscp")
    assert manifest["solver"] == study.scp.solver == "CLARABEL"
    nom = manifest["nominal"]
    assert nom["status"] == "converged" and nom["iterations"] == n_it
    assert nom["solve_s"] == pytest.approx(history["solve_s"].sum(), rel=1e-6)
    assert nom["per_iteration_s"] == pytest.approx(nom["solve_s"] / n_it, rel=1e-9)
    assert 0 < nom["solve_s"] < manifest["wall_s"]
    assert nom["metrics"]["fuel"] == pytest.approx(np.linalg.norm(u[:-1], axis=1).sum(), 1e-8)
    assert nom["metrics"]["collided"] is False

    for name in ("nominal_xy.png", "nominal_3d.png"):
        data = (folder / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


def test_run_writes_the_results_folder(paper_run):
    study, results = paper_run
    check_foundation_outputs(study, results)


def test_run_replaces_a_previous_folder(paper_run, tmp_path):
    study, _ = paper_run
    results = tmp_path / "results"
    stale = results / "paper"
    previous_results(stale)
    assert main(["run", str(study), "--results", str(results), "--no-progress"]) == 0
    assert not (stale / "marker.txt").exists()
    check_foundation_outputs(study, results)


@pytest.mark.slow
def test_run_the_full_paper_study(tmp_path):
    """`jaxscp run studies/paper.toml` as shipped, every section included."""
    results = tmp_path / "results"
    assert main(["run", str(PAPER), "--results", str(results), "--no-progress"]) == 0
    check_foundation_outputs(PAPER, results)


class _Config:
    def __init__(self):
        self.values = {}

    def update(self, name, value):
        self.values[name] = value


class _Jax:
    def __init__(self):
        self.config = _Config()


@pytest.mark.parametrize(
    "env, expected",
    [
        ({"JAXSCP_CACHE_DIR": "/somewhere"}, "/somewhere/xla"),
        ({"XDG_CACHE_HOME": "/xdg"}, "/xdg/jaxscp/xla"),
        ({"JAXSCP_CACHE_DIR": "off"}, None),
        ({"JAX_COMPILATION_CACHE_DIR": "/theirs"}, None),  # JAX reads the user's own setting
    ],
)
def test_compilation_cache_folder(monkeypatch, env, expected):
    from jaxscp import cli

    for name in ("JAXSCP_CACHE_DIR", "XDG_CACHE_HOME", "JAX_COMPILATION_CACHE_DIR"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    fake = _Jax()
    cli._compilation_cache(fake)
    assert fake.config.values.get("jax_compilation_cache_dir") == expected


def test_report_rewrites_the_tables_and_fails_cleanly(tmp_path, capsys):
    import pandas as pd

    from jaxscp.cli import main

    (tmp_path / "bench").mkdir()
    pd.DataFrame(
        [dict(name="x_per_s", value=2.0, unit="1/s", baseline="y", baseline_value=1.0, ratio=2.0)]
    ).to_csv(tmp_path / "bench" / "bench.csv", index=False)
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- BENCH_TABLE -->\n<!-- /BENCH_TABLE -->\n")
    assert main(["report", str(doc), "--results", str(tmp_path)]) == 0
    assert "| x_per_s | 2 | 1/s | y | 1 | 2 |" in doc.read_text()
    doc.write_text("<!-- MC_TABLE -->\n<!-- /MC_TABLE -->\n")  # no montecarlo/summary.csv
    assert main(["report", str(doc), "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxscp: error: MC_TABLE:") and "\n" not in err


# ----------------------------------------------------------------------------------------------
# Interrupts: one line, exit status 128 + signal, no temporary folder, the previous results as
# they were, no worker process left.

POOL_TABLE = """
[montecarlo]
strategies = ["receding_scp"]
wind_classes = ["constant"]
samples = 64
receding_samples = 64
workers = 2
"""


def cli_process(*args: str) -> subprocess.Popen:
    """`python -m jaxscp.cli ARGS` in its own session (a signal to it reaches nothing else)."""
    return subprocess.Popen(
        [sys.executable, "-m", "jaxscp.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def wait_until(condition, proc: subprocess.Popen, what: str) -> None:
    """Poll `condition` until it holds; fail if the process exits first (or hangs for 5 min)."""
    deadline = time.monotonic() + 300
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"jaxscp exited with {proc.returncode} before {what}:\n{out}{err}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {what} after 300 s")
        time.sleep(0.02)


def temporaries(results: Path) -> list[str]:
    return [n for n in leftovers(results) if n.startswith(".")]


@pytest.mark.parametrize(
    ("signum", "phase"),
    [
        (signal.SIGINT, "start"),
        (signal.SIGTERM, "start"),
        (signal.SIGINT, "workers"),
        # ~40 s on 2 cores (SIGINT among the workers: ~7 s); that case and SIGTERM at the
        # start are the fast default versions of this check
        pytest.param(signal.SIGTERM, "workers", marks=pytest.mark.slow),
    ],
    ids=["sigint_start", "sigterm_start", "sigint_workers", "sigterm_workers"],
)
def test_an_interrupted_run_leaves_everything_as_it_was(tmp_path, signum, phase):
    """SIGINT / SIGTERM as soon as the temporary folder exists (the nominal solve in this
    process), or while the local pool's workers fly receding-horizon samples (SIGINT then to
    the process group, as Ctrl-C sends it). Under load the SIGINT case used to lose the
    signal: it came while the workers started, when SIGINT was ignored rather than held."""
    psutil = pytest.importorskip("psutil")
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml() + POOL_TABLE)
    results = tmp_path / "results"
    before = previous_results(results / "paper")
    proc = cli_process("run", str(study), "--results", str(results), "--quiet")
    parent, workers = psutil.Process(proc.pid), []
    try:
        wait_until(lambda: temporaries(results), proc, "a temporary folder")
        if phase == "workers":

            def pool_started() -> bool:
                workers[:] = [c for c in parent.children() if "spawn_main" in " ".join(c.cmdline())]
                return len(workers) == 2

            wait_until(pool_started, proc, "two pool workers")
        if (signum, phase) == (signal.SIGINT, "workers"):
            os.killpg(proc.pid, signum)  # Ctrl-C at a terminal: the whole process group
        else:
            proc.send_signal(signum)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err
    assert err == f"jaxscp: interrupted ({name})\n"
    assert out == ""
    assert leftovers(results) == ["paper"]  # no temporary, failed or moved-aside folder
    assert snapshot(results / "paper") == before
    running = [w for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]
    assert running == []


SECOND_SIGNAL = """
import os, signal, sys, time
from jaxscp import cli

def command(args):
    try:
        print("ready", flush=True)
        while True:
            time.sleep(0.01)
    finally:  # a cleanup that a second signal interrupts
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(60)

cli._command = command
sys.exit(cli.main(["schema"]))
"""


def test_a_second_signal_during_cleanup_exits_at_once():
    proc = subprocess.Popen(
        [sys.executable, "-c", SECOND_SIGNAL],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout.readline() == "ready\n"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130  # the first signal's status
    assert err == "jaxscp: interrupted again (SIGTERM), exiting now\n"


LAUNCH = """
import os, signal, sys, time
from multiprocessing.context import SpawnProcess
from jaxscp import cli

class Worker(SpawnProcess):
    @staticmethod
    def _Popen(process_obj):
        popen = SpawnProcess._Popen(process_obj)
        with open(sys.argv[1], "w") as f:
            f.write(str(popen.pid))
        os.kill(os.getpid(), signal.SIGTERM)  # the worker runs, and `start` has not returned
        for _ in range(1000):
            pass
        return popen

def command(args):
    Worker(target=time.sleep, args=(600,)).start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        time.sleep(0.01)
    return 0

if __name__ == "__main__":  # a file, so that the spawned worker can import `Worker`
    cli._command = command
    sys.exit(cli.main(["schema"]))
"""


def test_an_interrupt_while_a_worker_is_launched_stops_it(tmp_path):
    psutil = pytest.importorskip("psutil")
    script, pid_file, err_file = tmp_path / "launch.py", tmp_path / "pid", tmp_path / "stderr"
    script.write_text(LAUNCH)
    with err_file.open("w") as err:  # a file, not a pipe: a live worker would hold a pipe open
        proc = subprocess.run([sys.executable, str(script), str(pid_file)], stderr=err, timeout=60)
    try:
        worker = psutil.Process(int(pid_file.read_text()))
        alive = worker.is_running() and worker.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:  # stopped and reaped
        alive = False
    if alive:
        worker.kill()
    assert not alive
    assert proc.returncode == 143
    assert err_file.read_text() == "jaxscp: interrupted (SIGTERM)\n"


def test_an_interrupt_swallowed_by_a_finaliser_is_raised_again(monkeypatch, capsys):
    """A signal handled inside `__del__` (or a gc callback) raises where Python only reports
    the exception; the command raises it again in its own code."""
    from jaxscp import cli

    class Finaliser:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(100):  # the handler runs here, and its exception is swallowed
                pass

    def command(args):
        Finaliser()  # dropped at once: its __del__ runs here
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            time.sleep(0.01)
        return 0

    monkeypatch.setattr(cli, "_command", command)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    assert main(["schema"]) == 143
    assert capsys.readouterr().err == "jaxscp: interrupted (SIGTERM)\n"
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


# ----------------------------------------------------------------------------------------------
# OS errors: one line naming the path and the cause, exit status 2.


def test_results_root_that_is_a_file(tmp_path, capsys):
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml())
    results = tmp_path / "results"
    results.write_text("not a folder")
    rc = main(["run", str(study), "--results", str(results), "--no-progress"])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(results), "is a file, not a folder")
    assert results.read_text() == "not a folder"


@pytest.mark.parametrize("latency", [False, True], ids=["throughput", "latency"])
def test_bench_checks_its_results_root_first(tmp_path, capsys, latency):
    """Both benches refuse a results root that is a file before measuring anything."""
    results = tmp_path / "results"
    results.write_text("not a folder")
    rc = main(["bench", "--results", str(results), "--quick", *(["--latency"] * latency)])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(results), "is a file, not a folder")


def test_results_root_below_a_file(tmp_path, capsys):
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml())
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc = main(["run", str(study), "--results", str(blocker / "results"), "--no-progress"])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, f"{blocker} is a file, not a folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_unwritable_results_root(tmp_path, capsys):
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml())
    results = tmp_path / "results"
    results.mkdir()
    results.chmod(0o500)
    try:
        rc = main(["run", str(study), "--results", str(results), "--no-progress"])
    finally:
        results.chmod(0o700)
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(results), "not writable")


def test_os_error_while_writing_the_results(tmp_path, capsys, monkeypatch):
    """An OSError the writer meets (the folder's permissions changed, the disk is full)."""
    import jaxscp.study

    def refuse(prefix, dir):
        raise PermissionError(errno.EACCES, "Permission denied", f"{dir}/{prefix}x")

    monkeypatch.setattr(jaxscp.study.tempfile, "mkdtemp", refuse)
    rc, err, results = run_cli(tmp_path, foundation_toml(), capsys)
    assert rc == 2
    assert_one_line_error(err, f"{results}/.tmp-paper-x: Permission denied")


def test_study_path_that_is_a_folder(tmp_path, capsys):
    rc = main(["run", str(tmp_path), "--results", str(tmp_path / "results")])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(tmp_path), "is a folder")
    assert not (tmp_path / "results").exists()


def test_study_file_that_is_not_text(tmp_path, capsys):
    study = tmp_path / "paper.toml"
    study.write_bytes(b"name = '\xff\xfe'\n")
    rc = main(["run", str(study), "--results", str(tmp_path / "results")])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(study), "not UTF-8")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may read any file")
def test_unreadable_study_file(tmp_path, capsys):
    study = tmp_path / "paper.toml"
    study.write_text(foundation_toml())
    study.chmod(0o200)
    rc = main(["run", str(study), "--results", str(tmp_path / "results")])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, str(study), "Permission denied")


def test_os_error_text_names_the_paths():
    from jaxscp.cli import os_error_text

    err = OSError(errno.EXDEV, "Invalid cross-device link", "/a/tmp", None, "/b/paper")
    assert os_error_text(err) == "/a/tmp -> /b/paper: Invalid cross-device link"
    assert os_error_text(OSError("no path here")) == "no path here"


# ----------------------------------------------------------------------------------------------
# stderr carries jaxscp's own lines only.

NOISY = """
import sys, warnings
import jaxscp.study
from jaxscp.cli import main
from jaxscp.scp import ConvexSubproblem

load, solve = jaxscp.study.load_study, ConvexSubproblem.solve

def noisy_load(path):
    for _ in range(3):
        warnings.warn("jaxscp-test: before the run")
    return load(path)

def noisy_solve(self):
    warnings.warn("jaxscp-test: inside the run")
    return solve(self)

jaxscp.study.load_study = noisy_load
ConvexSubproblem.solve = noisy_solve
sys.exit(main(sys.argv[1:]))
"""


def test_stderr_carries_only_jaxscp_lines(tmp_path):
    """studies/custom_scenario.toml through the command, with warnings raised before the run
    (the command prints each once) and inside it (the study counts them)."""
    results = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-c", NOISY, "run", str(CUSTOM), "--results", str(results)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == f"wrote {results / 'custom_scenario'}\n"
    lines = proc.stderr.splitlines()
    assert lines and all(line.startswith("jaxscp: ") for line in lines), proc.stderr
    for noise in ("Traceback", "backend 'tpu'", "warnings.warn(", "UserWarning: "):
        assert noise not in proc.stderr, noise
    assert [x for x in lines if "before the run" in x] == [
        "jaxscp: warning (UserWarning): jaxscp-test: before the run"
    ]
    assert len([x for x in lines if "inside the run" in x]) == 1, proc.stderr
    assert any(x.startswith("jaxscp: nominal: converged") for x in lines)
    manifest = json.loads((results / "custom_scenario" / "manifest.json").read_text())
    assert manifest["nominal"]["metrics"]["collided"] is False
    assert list(manifest["sections"]) == ["strategies"]


def log_record(name: str, level: int, message: str) -> logging.LogRecord:
    return logging.LogRecord(name, level, __file__, 1, message, None, None)


def test_other_libraries_log_a_line_per_warning_and_no_chatter():
    from jaxscp import cli

    session = cli._Session()
    keep, line = cli._LineFilter(session).filter, cli._LineFormatter().format
    tpu = log_record("jax._src.xla_bridge", logging.INFO, "Unable to initialize backend 'tpu'")
    assert not keep(tpu)
    lost = log_record("distributed.nanny", logging.WARNING, "worker lost\n  a second line")
    assert keep(lost)
    assert line(lost) == "jaxscp: warning: distributed.nanny: worker lost"
    assert not keep(log_record("distributed.nanny", logging.WARNING, "worker lost"))
    own = log_record("jaxscp", logging.INFO, "nominal: converged")
    assert keep(own) and line(own) == "jaxscp: nominal: converged"
    session.signum = signal.SIGINT  # interrupted: nothing but the final line
    assert not keep(own)


def test_warnings_outside_a_run_are_one_line_each(caplog):
    import warnings

    from jaxscp import cli

    session = cli._Session()
    with caplog.at_level(logging.WARNING, logger="jaxscp"), cli._warning_lines(session):
        for _ in range(3):
            warnings.warn_explicit("solution may be inaccurate\nmore", UserWarning, "x.py", 1)
        warnings.warn_explicit("another", RuntimeWarning, "x.py", 2)
    assert caplog.messages == [
        "warning (UserWarning): solution may be inaccurate",
        "warning (RuntimeWarning): another",
    ]


# ----------------------------------------------------------------------------------------------
# check, --help, --version.


def test_check_accepts_every_shipped_study(capsys, monkeypatch):
    import jaxscp.study

    def no_work(*args, **kwargs):
        raise AssertionError("check started work")

    def written() -> set:  # the project's files and results (hidden caches aside)
        top = [p for p in ROOT.iterdir() if not p.name.startswith(".")]
        return {(p, p.stat().st_mtime_ns) for p in [*top, *(ROOT / "results").rglob("*")]}

    monkeypatch.setattr(jaxscp.study, "ScpEngine", no_work)
    monkeypatch.chdir(ROOT)  # as the README runs them: rare_events reads results/montecarlo
    before = written()
    assert main(["check", *map(str, STUDIES)]) == 0
    out = capsys.readouterr()
    expected = []
    for path in STUDIES:
        sections = ", ".join(load_study(path).sections) or "none"
        expected.append(f"ok: {path.stem} ({path}; sections: {sections})")
    assert out.out.splitlines() == expected
    assert out.err == ""
    assert written() == before  # nothing written


def test_check_rejects_a_malformed_study(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(FULL_SCENARIO + "dt = 0.4\n[scp]\ntrust_radus = 4.0\n")
    assert main(["check", str(CUSTOM), str(bad)]) == 2
    out = capsys.readouterr()
    assert out.out == f"ok: custom_scenario ({CUSTOM}; sections: strategies)\n"
    assert_one_line_error(out.err, "scp.trust_radus", "unknown key")


def test_check_in_a_real_process(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'bad'\n[scenario\n")
    proc = subprocess.run(
        [sys.executable, "-m", "jaxscp.cli", "check", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert_one_line_error(proc.stderr, str(bad), "malformed TOML")
    assert proc.stdout == ""


def test_version(capsys):
    with pytest.raises(SystemExit) as exit:
        main(["--version"])
    assert exit.value.code == 0
    assert capsys.readouterr().out == f"jaxscp {metadata.version('jaxscp')}\n"


def parsers(parser: argparse.ArgumentParser):
    """The parser and every subcommand's parser."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from parsers(sub)


def test_every_command_and_argument_has_help():
    from jaxscp.cli import _parser

    seen = 0
    for parser in parsers(_parser()):
        assert parser.description, parser.prog
        for action in parser._actions:
            assert action.help and action.help != argparse.SUPPRESS, (parser.prog, action.dest)
            seen += 1
            if isinstance(action, argparse._SubParsersAction):
                for choice in action._choices_actions:
                    assert choice.help, (parser.prog, choice.dest)
    assert seen > 20


def test_run_help_says_what_the_arguments_mean(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for text in ("study TOML file, e.g. studies/paper.toml", "results root folder", "--quiet"):
        assert text in out, text


def test_a_closed_stdout_is_no_error():
    """`jaxscp schema --markdown | head -1`: the reader went away; no traceback, status 1."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxscp.cli", "schema", "--markdown"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 1
    assert err == b""


@pytest.mark.parametrize("user, want", [(None, "1"), ("3", "3")])
def test_the_cli_runs_blas_single_threaded_unless_told(user, want):
    """A threaded BLAS rounds with the thread count: the CLI pins it (before numpy loads) so
    results do not depend on the machine's cores; a user's own setting wins."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if user is not None:
        env["OPENBLAS_NUM_THREADS"] = user
    script = (
        "import os, sys; from jaxscp.cli import single_threaded_blas; "
        "assert 'numpy' not in sys.modules; single_threaded_blas(); "
        "print(os.environ['OPENBLAS_NUM_THREADS'])"
    )
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == want


def recorded_folder(folder: Path, paper) -> Path:
    """A Monte Carlo result folder as a run leaves it: flights.npz (one strategy's flights
    along the nominal's straight line, histograms of two classes), manifest.json, and a
    figure of another section."""
    from jaxscp.montecarlo import figures

    line = np.linspace([-10.0, 0.0, 0.0], [10.0, 0.0, 0.0], 1 + 20 * 4)
    recorded = figures.Recorded(
        wind_class="constant",
        w_max=1.0,
        flights={
            "lqr": figures.Flights(
                paths=np.stack([line, line + [0.0, 0.5, 0.0]]),
                collided=np.array([True, False]),
                nominal=np.zeros((21, 6)),
            )
        },
        histograms={
            c: {"lqr": figures.histogram(np.linspace(-1.0, 1.0, 9))}
            for c in ("constant", "sinusoid")
        },
        ratios={},
    )
    (folder / "figures").mkdir(parents=True)
    figures.save(recorded, folder / figures.FILE)
    (folder / "manifest.json").write_text(json.dumps({"configuration": paper.to_mapping()}))
    (folder / "figures" / "nominal_xy.png").write_bytes(b"the nominal section's figure")
    (folder / "figures" / "min_clearance.png").write_bytes(b"a stale figure")
    return folder


def test_figures_redraws_a_monte_carlo_folder(tmp_path, capsys, paper):
    from jaxscp.montecarlo import figures

    folder = recorded_folder(tmp_path / "run", paper)
    assert main(["figures", str(folder)]) == 0
    assert capsys.readouterr().out == f"wrote 2 figures into {folder / 'figures'}\n"
    drawn = {p.name: p.read_bytes() for p in (folder / "figures").iterdir()}
    assert set(drawn) == {"nominal_xy.png", "flights_lqr.png", "min_clearance.png"}
    assert drawn["nominal_xy.png"] == b"the nominal section's figure"  # other figures kept
    # the same figures as montecarlo.figures.draw, drawn in another folder
    expected = figures.draw(recorded_folder(tmp_path / "again", paper))
    assert {p.name: p.read_bytes() for p in expected} == {
        k: v for k, v in drawn.items() if k != "nominal_xy.png"
    }
    assert sorted(p.name for p in folder.iterdir()) == ["figures", "flights.npz", "manifest.json"]


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda f: None, "no such folder, not a Monte Carlo result folder"),
        (lambda f: f.write_text("x"), "is a file, not a Monte Carlo result folder"),
        (lambda f: f.mkdir(), "not a Monte Carlo result folder (no flights.npz"),
        (lambda f: (f.mkdir(), (f / "flights.npz").write_bytes(b"x")), "(no manifest.json"),
        (
            lambda f: (
                f.mkdir(),
                (f / "flights.npz").write_bytes(b"not a zip"),
                (f / "manifest.json").write_text("{}"),
            ),
            "cannot read its recorded figures data",
        ),
    ],
)
def test_figures_of_a_folder_that_is_no_monte_carlo_result(tmp_path, capsys, make, words):
    folder = tmp_path / "run"
    make(folder)
    assert main(["figures", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxscp: error: {folder}: ") and words in err
    assert not (folder / "figures").exists()
    if folder.is_dir():
        assert not [p for p in folder.iterdir() if p.name.startswith(".figures-")]
