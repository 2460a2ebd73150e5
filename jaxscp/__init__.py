"""jaxscp: robust SCP trajectory planning for a quadrotor under wind, and its Monte Carlo
evaluation in JAX.

The public API is re-exported here. Importing jaxscp has no side effects and imports none of
its dependencies: each name is loaded from its module on first use."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS = {
    "Scenario": "jaxscp.config",
    "Sphere": "jaxscp.obstacles",
    "Cylinder": "jaxscp.obstacles",
    "ScpConfig": "jaxscp.config",
    "WindConfig": "jaxscp.config",
    "ConfigError": "jaxscp.config",
    "preset": "jaxscp.config",
    "LqrConfig": "jaxscp.lqr",
    "Trajectory": "jaxscp.trajectory",
    "ScpEngine": "jaxscp.scp",
    "ScpResult": "jaxscp.scp",
    "ScpError": "jaxscp.scp",
    "Segment": "jaxscp.scp",
    "plan": "jaxscp.planning",
    "Controller": "jaxscp.control",
    "Affine": "jaxscp.control",
    "evaluate": "jaxscp.evaluation",
    "Evaluation": "jaxscp.evaluation",
    "Receding": "jaxscp.evaluation",
    "HalfSpace": "jaxscp.scp",
    "fly": "jaxscp.evaluation",
    "RecordedFlight": "jaxscp.evaluation",
    "load_funnel": "jaxscp.montecarlo.rollout",
    "load_study": "jaxscp.study",
    "run_study": "jaxscp.study",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from jaxscp.config import ConfigError as ConfigError
    from jaxscp.config import Scenario as Scenario
    from jaxscp.config import ScpConfig as ScpConfig
    from jaxscp.config import WindConfig as WindConfig
    from jaxscp.config import preset as preset
    from jaxscp.control import Affine as Affine
    from jaxscp.control import Controller as Controller
    from jaxscp.evaluation import Evaluation as Evaluation
    from jaxscp.evaluation import Receding as Receding
    from jaxscp.evaluation import RecordedFlight as RecordedFlight
    from jaxscp.evaluation import evaluate as evaluate
    from jaxscp.evaluation import fly as fly
    from jaxscp.lqr import LqrConfig as LqrConfig
    from jaxscp.montecarlo.rollout import load_funnel as load_funnel
    from jaxscp.obstacles import Cylinder as Cylinder
    from jaxscp.obstacles import Sphere as Sphere
    from jaxscp.planning import plan as plan
    from jaxscp.scp import HalfSpace as HalfSpace
    from jaxscp.scp import ScpEngine as ScpEngine
    from jaxscp.scp import ScpError as ScpError
    from jaxscp.scp import ScpResult as ScpResult
    from jaxscp.scp import Segment as Segment
    from jaxscp.study import load_study as load_study
    from jaxscp.study import run_study as run_study
    from jaxscp.trajectory import Trajectory as Trajectory


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxscp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
