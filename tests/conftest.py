import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # as the CLI: results independent of the core count

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("JAXSCP_CACHE_DIR", "off")  # the CLI under test writes no user cache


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
