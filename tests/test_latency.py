"""Start-up: what a nominal-only study imports, JAX set up when it is first imported, and the
latency bench's rows."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxscp.latency import (
    COLUMNS,
    NOMINAL_STUDY,
    WATCHED,
    import_times,
    run_latency_bench,
)

ROOT = Path(__file__).parent.parent


def _python(script: str, **env: str) -> str:
    """stdout of `script` in a fresh process (no JAX imported there yet), with `env` added;
    without the tests' own compilation cache setting when `env` sets the CLI's."""
    base = dict(os.environ)
    if "JAXSCP_CACHE_DIR" in env:
        base.pop("JAX_COMPILATION_CACHE_DIR", None)
    done = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env={**base, **env},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_import_times_reads_python_importtime_output():
    stderr = "\n".join(
        [
            "import time: self [us] | cumulative | imported package",
            "import time:       100 |        100 |   _io",
            "import time:       200 |        300 | site",
            "jaxscp: a line of the command's own",
            "import time:        50 |         50 |     numpy.core",
            "import time:      1000 |       1050 |   numpy",
            "import time:      2000 |       3050 | cvxpy",
        ]
    )
    times = import_times(stderr)
    assert times["total"] == pytest.approx(300e-6 + 3050e-6)  # the top-level lines only
    assert times["numpy"] == pytest.approx(1050e-6)
    assert times["numpy.core"] == pytest.approx(50e-6)
    assert "jaxscp: a line of the command's own" not in times


def test_a_nominal_study_loads_neither_jax_nor_dask(tmp_path):
    """The nominal-only study in a fresh process, as `jaxscp run` runs it: no JAX (so no XLA
    compilation), no dask; its manifest's metrics equal the jitted ones to rounding."""
    report = tmp_path / "report.json"
    args = [str(report), "run", str(NOMINAL_STUDY), "--results", str(tmp_path), "-q"]
    script = (
        "import sys; from jaxscp.latency import instrumented_main; "
        f"sys.exit(instrumented_main({args!r}))"
    )
    _python(script, JAXSCP_CACHE_DIR="off")
    info = json.loads(report.read_text())
    assert info["status"] == 0 and info["events"] == {}
    assert set(info["modules"]) == set(WATCHED)
    assert not info["modules"]["jax"]
    assert not info["modules"]["dask"] and not info["modules"]["distributed"]
    assert info["modules"]["matplotlib"]  # the nominal's figures
    folder = tmp_path / "nominal"
    assert {p.name for p in (folder / "figures").iterdir()} == {"nominal_xy.png", "nominal_3d.png"}

    from jaxscp.metrics import flight_metrics
    from jaxscp.study import load_study
    from jaxscp.trajectory import Trajectory

    manifest = json.loads((folder / "manifest.json").read_text())
    scenario = load_study(NOMINAL_STUDY).scenario
    plan = Trajectory.from_csv(folder / "nominal.csv")  # 12 digits: compare to 1e-9
    from jaxscp.dynamics import dense_states

    _, states = dense_states(scenario, plan.x, plan.u, 20)
    jitted = flight_metrics(
        plan.x,
        plan.u[:-1],
        plan.u[1:],
        states[:, :3],
        scenario.centers,
        scenario.radii,
        np.asarray(scenario.x_final),
        scenario.dt,
    ).to_dict()
    for name, value in manifest["nominal"]["metrics"].items():
        assert value == pytest.approx(jitted[name], rel=1e-9, abs=1e-9), name


def test_jax_is_set_up_and_trajectories_registered_when_it_is_first_imported(tmp_path):
    out = _python(
        "import sys\n"
        "from jaxscp import cli\n"
        "from jaxscp.deferred import on_jax_import\n"
        "from jaxscp.trajectory import Trajectory\n"
        "cli._set_up_jax()\n"
        "seen = []\n"
        "on_jax_import(lambda jax: seen.append('first'))\n"
        "assert 'jax' not in sys.modules and 'cvxpy' in sys.modules\n"
        "import jax\n"
        "on_jax_import(lambda jax: seen.append('after'))\n"
        "import numpy as np\n"
        "t = Trajectory(x=np.zeros((2, 6)), u=np.ones((2, 3)), t=np.arange(2.0))\n"
        "print(len(jax.tree_util.tree_leaves(t)), jax.config.jax_enable_x64, seen)\n"
        "print(jax.config.jax_compilation_cache_dir)\n"
        "print(jax.numpy.zeros(1).dtype, type(jax.jit(lambda t: t).__call__(t)).__name__)\n",
        JAXSCP_CACHE_DIR=str(tmp_path),
    )
    lines = out.splitlines()
    assert lines[0] == "3 True ['first', 'after']"
    assert lines[1] == str(tmp_path / "xla")
    assert lines[2] == "float64 Trajectory"


def test_cvxpy_without_its_jax_probe_finds_the_same_solvers():
    """import_cvxpy skips only the MPAX probe's `import jax`: the solvers cvxpy finds
    installed at import are those a plain `import cvxpy` finds."""
    listed = "from cvxpy.reductions.solvers.defines import INSTALLED_SOLVERS as s; print(s)"
    deferred = _python(
        "import sys; from jaxscp.deferred import import_cvxpy; import_cvxpy(); "
        f"print('jax' in sys.modules); {listed}"
    ).split("\n", 1)
    plain = _python(f"import cvxpy; {listed}")
    assert deferred[1] == plain
    assert deferred[0] == str("MPAX" in plain)  # JAX is loaded only where MPAX can be used


@pytest.mark.slow
def test_latency_bench_writes_its_rows(tmp_path):
    folder = run_latency_bench(tmp_path, repeats=1)
    frame = pd.read_csv(folder / "latency.csv")
    assert list(frame.columns) == COLUMNS
    values = dict(zip(frame["name"], frame["value"]))
    solve = values["nominal_scp_solve_s"]
    for label in ("cache_warm", "cache_off"):
        assert values[f"nominal_process_s_{label}"] > solve > 0
        assert values[f"nominal_process_cpu_s_{label}"] > solve
        assert values[f"nominal_xla_programs_{label}"] == 0
        assert values[f"paper_process_s_{label}"] > values[f"nominal_process_s_{label}"]
    # One cvxpy problem for the nominal: compiled without the cache, loaded compiled with it.
    assert values["nominal_cvxpy_compiled_cache_off"] == 1
    assert values["nominal_cvxpy_loaded_cache_off"] == 0
    assert values["nominal_cvxpy_compiled_cache_warm"] == 0
    assert values["nominal_cvxpy_loaded_cache_warm"] == 1
    # The paper study's own process: its nominal, the funnel SDP, the thesis's variant (the
    # strategies' problems too when they fly here rather than in the background process).
    assert values["paper_cvxpy_compiled_cache_warm"] == 0
    assert values["paper_cvxpy_loaded_cache_warm"] >= 3
    assert values["paper_cvxpy_compiled_cache_off"] >= 3
    assert 0 < values["nominal_imports_s"] < values["nominal_process_s_cache_warm"]
    assert values["nominal_loads_jax"] == 0 and values["nominal_loads_cvxpy"] == 1
    with_base = frame[frame["baseline"].notna()]
    ratio = with_base["value"] / with_base["baseline_value"]
    assert ((ratio - with_base["ratio"]).abs() <= 1e-4 * ratio).all()
