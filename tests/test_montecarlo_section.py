"""The Monte Carlo section's bookkeeping: sample streams keyed by name, and the funnel check's
rows saying whether the certificate covers the wind they were flown in."""

from __future__ import annotations

import dataclasses
import logging

import pandas as pd
import pytest
from conftest import section_context
from test_montecarlo import lyapunov_funnel, mc_config

from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout, section


def test_a_class_keeps_its_winds_when_another_class_is_added(paper, nominal, tmp_path):
    rows = {}
    for name, classes in (("alone", ["bang_bang"]), ("after", ["telegraph", "bang_bang"])):
        ctx = section_context(paper, nominal, tmp_path / name, samples_csv=True)
        section.run(ctx, mc_config(wind_classes=classes, samples=64))
        samples = pd.read_csv(tmp_path / name / "samples.csv")
        rows[name] = samples[samples["wind_class"] == "bang_bang"].reset_index(drop=True)
    pd.testing.assert_frame_equal(rows["alone"], rows["after"])


def test_comparisons_pair_the_strategies_on_the_same_winds(paper, nominal, tmp_path):
    ctx = section_context(paper, nominal, tmp_path, samples_csv=True)
    section.run(ctx, mc_config(wind_classes=["telegraph"], samples=64))
    samples = pd.read_csv(tmp_path / "samples.csv")
    (row,) = pd.read_csv(tmp_path / "comparisons.csv").to_dict("records")
    a, b = (samples[samples["strategy"] == s].set_index("sample") for s in ("open_loop", "lqr"))
    assert (row["strategy_a"], row["strategy_b"], row["n"]) == ("open_loop", "lqr", 64)
    assert row["a_only"] == int((a["collided"] & ~b["collided"]).sum())
    assert row["b_only"] == int((~a["collided"] & b["collided"]).sum())
    assert row["fuel_diff_mean"] == pytest.approx((a["fuel"] - b["fuel"]).mean(), rel=1e-5)


@pytest.mark.parametrize(
    "channel, certified, wind_class, w_max, covers",
    [
        ("force", "zoh", "piecewise_interval", 0.5, True),
        ("force", "zoh", "constant", 0.5, True),
        ("force", "zoh", "telegraph", 0.5, False),  # varies inside an interval
        ("force", "zoh", "bang_bang", 0.5, False),
        ("force", "varying", "telegraph", 0.5, True),
        ("drift", "zoh", "telegraph", 0.5, True),  # drift: the same set either way
        ("drift", "varying", "constant", 0.6, False),  # above the certified bound
    ],
)
def test_certificate_covers(paper, nominal, channel, certified, wind_class, w_max, covers):
    K = tracking_gains(paper.scenario, paper.lqr)
    funnel = dataclasses.replace(
        lyapunov_funnel(paper.scenario, nominal, K, 0.5), wind_class=certified
    )
    assert section.certificate_covers(funnel, channel, wind_class, w_max) is covers


def test_a_check_outside_the_certificate_is_marked_and_logged(paper, nominal, tmp_path, caplog):
    """A funnel certified for wind held over each interval, in the force channel, checked
    under winds that vary inside an interval: the row says the certificate does not cover it
    (a class it covers, test_certificate_covers; one class: the force channel's kernels are
    this test's own)."""
    force = dataclasses.replace(
        paper, scenario=dataclasses.replace(paper.scenario, wind_channel="force")
    )
    K = tracking_gains(force.scenario, force.lqr)
    funnel = dataclasses.replace(lyapunov_funnel(force.scenario, nominal, K, 0.5), wind_class="zoh")
    path = tmp_path / "funnel.npz"
    rollout.funnel_to_npz(funnel, path)
    cfg = mc_config(
        strategies=["funnel"],
        wind_classes=["telegraph"],
        w_max=0.5,
        samples=32,
        funnel_samples=32,
        funnel_file=str(path),
    )
    with caplog.at_level(logging.WARNING, logger="jaxscp"):
        section.run(section_context(force, nominal, tmp_path / "out"), cfg)
    frame = pd.read_csv(tmp_path / "out" / "summary.csv").set_index(["strategy", "wind_class"])
    covers = frame["certificate_covers"]
    assert covers[("funnel_check", "telegraph")] == False  # noqa: E712
    assert covers[("funnel", "telegraph")] == False  # noqa: E712
    outside = [r.message for r in caplog.records if "outside the certificate" in r.message]
    assert (
        len(outside) == 1
        and "telegraph" in outside[0]
        and "not certificate failures" in (outside[0])
    )
