"""`plan`: the nominal trajectory of a scenario by the SCP engine."""

from __future__ import annotations

import numpy as np

from jaxscp.config import Scenario, ScpConfig
from jaxscp.scp import ScpEngine, ScpResult, Segment


def nominal_segment(scenario: Scenario) -> Segment:
    """The scenario's whole flight: its boundary states and forces over all its intervals."""
    return Segment(
        x_init=np.array(scenario.x_init),
        x_final=np.array(scenario.x_final),
        n_intervals=scenario.n_intervals,
        u_init=None if scenario.u_init is None else np.array(scenario.u_init),
        u_final=None if scenario.u_final is None else np.array(scenario.u_final),
    )


def plan(scenario: Scenario, config: ScpConfig | None = None) -> ScpResult:
    """The minimum-fuel nominal from the straight line (`ScpConfig`'s defaults if `config` is
    None). The result carries the status; `.raise_for_status()` turns a failure into an
    `ScpError` naming it."""
    return ScpEngine(scenario, config or ScpConfig()).solve(nominal_segment(scenario))
