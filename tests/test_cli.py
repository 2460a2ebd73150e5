"""The `jaxscp run` command: bad input, failed solves, and the files of a successful run."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxscp.cli import main
from jaxscp.scp import ConvexSubproblem
from jaxscp.study import SECTIONS, load_study, study_from_mapping

PAPER = Path(__file__).parent.parent / "studies" / "paper.toml"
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
    assert leftovers(results) == []  # no study folder, no temporary folder


def test_failed_solve_keeps_the_previous_results(tmp_path, capsys, monkeypatch):
    old = tmp_path / "results" / "paper"
    old.mkdir(parents=True)
    (old / "marker.txt").write_text("previous run")
    monkeypatch.setattr(ConvexSubproblem, "solve", lambda self: ("solver_error: boom", 0.0))
    rc, err, results = run_cli(tmp_path, foundation_toml(), capsys)
    assert rc != 0
    assert_one_line_error(err, "solver_error", "iteration 1")
    assert leftovers(results) == ["paper"]
    assert (old / "marker.txt").read_text() == "previous run"


def test_non_convergence_is_an_error(tmp_path, capsys):
    text = foundation_toml().replace("max_iterations = 60", "max_iterations = 2")
    assert "max_iterations = 2" in text
    rc, err, results = run_cli(tmp_path, text, capsys)
    assert rc != 0
    assert_one_line_error(err, "2 iterations")
    assert leftovers(results) == []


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
    stale.mkdir(parents=True)
    (stale / "stale.txt").write_text("old")
    assert main(["run", str(study), "--results", str(results), "--no-progress"]) == 0
    assert not (stale / "stale.txt").exists()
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
        ({"JAXSCP_CACHE_DIR": "/somewhere"}, "/somewhere"),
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
