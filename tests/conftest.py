import importlib.util
import os
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # as the CLI: results independent of the core count

# Compiled XLA programs and cvxpy problems are kept between test runs, as the CLI keeps them
# between studies: most of a default run is compiling the same programs again. The folder is
# the rootdir's .pytest_cache/jaxscp (JAXSCP_TEST_CACHE names another, "off" disables both);
# set before JAX is imported, so the processes the tests start (the CLI, pool workers) share
# it. The XLA programs have a size bound, which makes JAX lock the folder while it reads or
# writes an entry (without filelock, no XLA cache).
_CACHE = os.environ.get("JAXSCP_TEST_CACHE") or str(
    Path(__file__).resolve().parent.parent / ".pytest_cache" / "jaxscp"
)
os.environ.setdefault("JAXSCP_CACHE_DIR", _CACHE)  # "off": the CLI under test keeps nothing
if (
    _CACHE != "off"
    and "JAX_COMPILATION_CACHE_DIR" not in os.environ
    and importlib.util.find_spec("filelock")
):
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(_CACHE, "xla")
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 * 2**30))  # bytes
    # every program, however quick to compile: a default run compiles some hundred of 10-100 ms
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def paper():
    """The paper study's scenario (planar, as studies/paper.toml) and SCP settings."""
    from pathlib import Path

    from jaxscp.study import load_study

    return load_study(Path(__file__).parent.parent / "studies" / "paper.toml")


@pytest.fixture(scope="session")
def nominal(paper):
    """The paper study's nominal trajectory, solved once per test session."""
    from jaxscp.scp import ScpEngine
    from jaxscp.study import nominal_segment

    result = ScpEngine(paper.scenario, paper.scp).solve(nominal_segment(paper.scenario))
    assert result.converged, result.message
    return result.trajectory


@pytest.fixture
def compilations(monkeypatch):
    """The problems cvxpy's reduction chain is applied to (compiled) during the test."""
    from cvxpy.reductions.solvers.solving_chain import SolvingChain

    seen = []
    original = SolvingChain.apply

    def counting_apply(self, problem, verbose=False):
        seen.append(problem)
        return original(self, problem, verbose)

    monkeypatch.setattr(SolvingChain, "apply", counting_apply)
    return seen


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def run_on_two_host_devices(script: str) -> str:
    """Run a Python script in a fresh process that sees two XLA host devices; its stdout."""
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = Path(__file__).parent.parent
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=root, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def section_context(study, nominal, out, resources=None, **options):
    """A StudyContext for calling a section's `run` directly, writing into `out`: no engine,
    no progress bars, `options` for the rest of RunOptions."""
    from jaxscp.study import RunOptions, StudyContext

    out.mkdir(parents=True, exist_ok=True)
    return StudyContext(
        study=study,
        nominal=nominal,
        nominal_result=None,
        engine=None,
        out_dir=out,
        options=RunOptions(progress=False, **options),
        resources=resources or {},
    )


# The default run spreads whole files over three processes (`--dist loadfile`), handing them
# out in collection order: the files that take longest (mostly XLA compiling their kernels) go
# first, so that no process is left with a long file at the end. Order only; every test runs
# as before.
LONGEST_FIRST = (
    "test_montecarlo_exact.py",
    "test_replay.py",
    "test_montecarlo_receding.py",
    "test_montecarlo.py",
    "test_api.py",
    "test_batched_receding.py",
    "test_montecarlo_tracking.py",
    "test_montecarlo_figures.py",
    "test_cli.py",
    "test_importance.py",
    "test_funnel.py",
    "test_drag.py",
    "test_montecarlo_section.py",
    "test_falsify.py",
    "test_strategies.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files keep order
