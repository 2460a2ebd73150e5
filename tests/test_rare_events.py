"""The [rare_events] section: its configuration's errors, the validation row's arithmetic, and
(-m slow) a small run whose brute force and importance sampling agree."""

import math
import re
from pathlib import Path

import pandas as pd
import pytest
from conftest import section_context

from jaxscp.config import ConfigError, from_mapping
from jaxscp.montecarlo import importance, rare_events, stats
from jaxscp.study import load_study

ROOT = Path(__file__).parent.parent


@pytest.mark.parametrize(
    "table, field",
    [
        ({"strategy": "funnel"}, "rare_events.strategy"),
        ({"strategy": "nope"}, "rare_events.strategy"),
        ({"wind_classes": ["gusty"]}, "rare_events.wind_classes"),
        ({"defensive": 1.0}, "rare_events.defensive"),
        ({"patience": -1}, "rare_events.patience"),
        (
            {"is_only": [{"strategy": "lqr", "wind_classes": ["constant"]}]},
            "rare_events.is_only[0].strategy",
        ),
        (
            {"is_only": [{"strategy": "funnel", "wind_classes": ["constant"]}]},
            "rare_events.is_only[0].strategy",  # no funnel_file
        ),
        (
            {
                "is_only": [
                    {
                        "strategy": "tracking_scp_margin",
                        "wind_classes": ["constant"],
                        "events": ["escape"],
                    }
                ]
            },
            "rare_events.is_only[0].events",
        ),
        (
            {"is_only": [{"strategy": "tracking_scp", "wind_classes": ["constant", "constant"]}]},
            "rare_events.is_only[0].wind_classes",
        ),
        (
            {"is_only": [{"strategy": "tracking_scp", "wind_classes": ["x"], "defensive": 0}]},
            "rare_events.is_only[0].wind_classes",
        ),
        (
            {
                "is_only": [
                    {"strategy": "tracking_scp", "wind_classes": ["bang_bang"], "defensive": 0}
                ]
            },
            "rare_events.is_only[0].defensive",
        ),
        ({"elite_fraction": 1.0}, "rare_events.elite_fraction"),
        ({"population": 5}, "rare_events.population"),
        ({"brute_force_samples": 0}, "rare_events.brute_force_samples"),
        ({"nominal_margin": -1.0}, "rare_events.nominal_margin"),
        ({"stages": 0}, "rare_events.stages"),
    ],
)
def test_bad_config_names_the_field(table, field):
    with pytest.raises(ConfigError, match=re.escape(field)):
        from_mapping(rare_events.RareEventsConfig, table, "rare_events")


def test_the_shipped_study_loads():
    study = load_study(ROOT / "studies" / "rare_events.toml")
    cfg = study.sections["rare_events"]
    assert cfg.brute_force_samples == 10_000_000 and cfg.strategy == "lqr"
    cases = {case.strategy: case for case in cfg.is_only}
    assert set(cases) == {"funnel", "tracking_scp_margin"}
    assert cases["funnel"].events == ("collision", "escape")


def test_validation_row_arithmetic():
    """Interval membership and the variance-reduction factor from the numbers themselves:
    brute force needs (1 - p) / (p r^2) samples for relative error r."""
    est = importance.Estimate(
        probability=1.2e-4,
        std_error=2.4e-6,
        ci95_low=1.15e-4,
        ci95_high=1.25e-4,
        samples=10_000,
        failures=4000,
        effective_failures=2000.0,
        search_samples=50_000,
        stages=5,
        levels=(0.1, 0.0),
        level_bound=1.25e-4,
        level_effective_samples=2000.0,
    )
    cfg = rare_events.RareEventsConfig()
    row = rare_events._validation_row(cfg, "piecewise_interval", 1300, 10_000_000, est, 1.0, 1.0)
    low, high = stats.clopper_pearson(1300, 10_000_000)
    assert row["is_in_bf_interval"] == (low <= 1.2e-4 <= high)
    assert row["bf_in_is_interval"] is False  # 1.3e-4 lies above 1.25e-4
    p, r = 1.3e-4, 2.4e-6 / 1.2e-4
    assert row["variance_reduction"] == pytest.approx((1 - p) / (p * r**2) / 10_000)
    assert row["variance_reduction_with_search"] == pytest.approx((1 - p) / (p * r**2) / 60_000)
    assert row["bf_relative_error"] == pytest.approx(math.sqrt((1 - p) / (p * 1e7)))
    assert list(row) == list(rare_events.VALIDATION_COLUMNS)


@pytest.mark.slow
def test_small_run_brute_force_and_importance_agree(paper, nominal, tmp_path):
    """LQR about a nominal with radii + 0.72 m (about 1.6 % collide): 2e4 streamed samples and
    importance sampling lie in each other's intervals; summary.csv has the Monte Carlo
    summary's columns."""
    import dataclasses

    from jaxscp.scp import ScpEngine

    cfg = from_mapping(
        rare_events.RareEventsConfig,
        dict(
            nominal_margin=0.72,
            n_substeps=10,
            brute_force_samples=20_000,
            is_samples=4000,
            population=4000,
        ),
        "rare_events",
    )
    study = dataclasses.replace(paper, sections={"rare_events": cfg})
    ctx = section_context(study, nominal, tmp_path)
    ctx.engine = ScpEngine(paper.scenario, paper.scp)
    rare_events.run(ctx, cfg)
    row = pd.read_csv(tmp_path / "validation.csv").iloc[0]
    assert 100 <= row["bf_collisions"] <= 1000
    assert row["is_in_bf_interval"] and row["bf_in_is_interval"]
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert list(summary.columns) == [*stats.SUMMARY_COLUMNS, "fuel_std"]
    assert int(summary["collisions"].iloc[0]) == row["bf_collisions"]


@pytest.mark.slow
def test_is_only_cases_write_a_row_per_class_and_event(paper, nominal, tmp_path):
    """is_only.csv from the cases as data: an undersized funnel (some winds escape it), its
    collision and escape rows, and tracking with margin's collision row; the escape row finds
    failures, and every row's exact bound is CP(k, n) / a of its own counts."""
    import dataclasses

    import numpy as np
    from test_montecarlo import lyapunov_funnel

    from jaxscp.lqr import tracking_gains
    from jaxscp.montecarlo import rollout
    from jaxscp.scp import ScpEngine

    K = tracking_gains(paper.scenario, paper.lqr)
    funnel = lyapunov_funnel(paper.scenario, nominal, K, 1.0, shrink=0.8)
    rollout.funnel_to_npz(funnel, tmp_path / "funnel.npz")
    cases = [
        dict(
            strategy="funnel",
            wind_classes=["constant"],
            events=["collision", "escape"],
            samples=2000,
            population=1000,
            stages=4,
        ),
        dict(
            strategy="tracking_scp_margin",
            wind_classes=["constant"],
            samples=64,
            population=64,
            stages=2,
        ),
    ]
    cfg = from_mapping(
        rare_events.RareEventsConfig,
        dict(
            nominal_margin=0.72,
            n_substeps=4,
            brute_force_samples=2000,
            is_samples=1000,
            population=1000,
            stages=4,
            funnel_file=str(tmp_path / "funnel.npz"),
            is_only=cases,
        ),
        "rare_events",
    )
    study = dataclasses.replace(paper, sections={"rare_events": cfg})
    ctx = section_context(study, nominal, tmp_path / "out")
    ctx.engine = ScpEngine(paper.scenario, paper.scp)
    rare_events.run(ctx, cfg)
    rows = pd.read_csv(tmp_path / "out" / "is_only.csv")
    assert list(rows.columns) == list(rare_events.IS_ONLY_COLUMNS)
    got = list(zip(rows.strategy, rows.event, strict=True))
    assert got == [
        ("funnel", "collision"),
        ("funnel", "escape"),
        ("tracking_scp_margin", "collision"),
    ]
    escape = rows.iloc[1]
    assert escape.is_failures > 0 and escape.is_estimate > 0 and escape.is_worst_score < 0
    assert bool(escape.certificate_covers)  # 'varying' at the section's 1 m/s
    assert pd.isna(rows.iloc[2].certificate_covers)
    for r in rows.itertuples():
        want = stats.clopper_pearson_upper(int(r.is_failures), int(r.is_samples)) / 0.5
        assert r.is_mixture_cp95_one_sided_high == pytest.approx(min(1.0, want), rel=1e-5)
    assert np.all(rows.is_samples == [2000, 2000, 64])
