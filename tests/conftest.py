import os

import jax
import numpy as np
import pytest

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
