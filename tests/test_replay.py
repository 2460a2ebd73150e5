"""Replay: one sample flown again has the metrics the batch gave it, bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from conftest import section_context
from test_montecarlo import lyapunov_funnel, mc_config
from test_montecarlo_receding import mc_config as receding_config
from test_montecarlo_receding import run_section as run_receding_section
from test_montecarlo_receding import small  # noqa: F401, F811 (a fixture)

from jaxscp.cli import main
from jaxscp.config import ConfigError
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout, section
from jaxscp.montecarlo.replay import replay

METRICS = ("fuel", "min_clearance_path", "min_clearance_node", "terminal_error", "collided")


def batch_row(samples: pd.DataFrame, strategy: str, wind_class: str, i: int) -> dict:
    """Sample i's row of samples.csv (written with 17 significant digits: exact in float64)."""
    rows = samples[(samples["strategy"] == strategy) & (samples["wind_class"] == wind_class)]
    return rows[rows["sample"] == i].iloc[0].to_dict()


@pytest.fixture(scope="module")
def flown(paper, nominal, tmp_path_factory):
    """A section run of 300 samples in chunks of 128 (the last chunk padded), with a funnel;
    its samples.csv."""
    out = tmp_path_factory.mktemp("flown")
    K = tracking_gains(paper.scenario, paper.lqr)
    rollout.funnel_to_npz(lyapunov_funnel(paper.scenario, nominal, K, 0.5), out / "funnel.npz")
    cfg = mc_config(
        strategies=["open_loop", "lqr", "funnel"],
        wind_classes=["constant", "telegraph"],
        w_max=0.5,
        funnel_file=str(out / "funnel.npz"),
        funnel_samples=200,
        figure_samples=3,  # as test_montecarlo_figures's run: the same compiled programs
        adversarial_starts=2,
        adversarial_steps=2,
    )
    ctx = section_context(paper, nominal, out / "run", samples_csv=True)
    section.run(ctx, cfg)
    return ctx, cfg, pd.read_csv(out / "run" / "samples.csv")


@pytest.mark.parametrize(
    "strategy, wind_class, i",
    [
        ("lqr", "telegraph", 290),  # in the padded last chunk
        ("open_loop", "constant", 5),
        ("funnel", "telegraph", 131),
        ("funnel_check", "telegraph", 77),
    ],
)
def test_a_replay_has_the_batch_metrics_bit_for_bit(flown, strategy, wind_class, i):
    ctx, cfg, samples = flown
    r = replay(ctx, cfg, strategy, wind_class, i)
    want = batch_row(samples, strategy, wind_class, i)
    for name in METRICS:
        assert r.metrics[name] == want[name], name
    # the recorded path is the same flight: its sampled clearance is no lower than the exact
    p = r.path
    d = np.linalg.norm(p[:, None, :] - ctx.study.scenario.centers[None], axis=-1)
    sampled = np.min(d - ctx.study.scenario.radii[None])
    assert sampled >= r.metrics["min_clearance_path"] - 1e-9
    assert sampled == pytest.approx(r.metrics["min_clearance_path"], abs=1e-2)


def test_the_adversarial_worst_replays_the_search(flown):
    ctx, cfg, _ = flown
    r = replay(ctx, cfg, "lqr", "constant", "adversarial")
    worst = pd.read_csv(ctx.out_dir / "summary.csv").query("strategy == 'lqr'")
    assert r.metrics["min_clearance_path"] == pytest.approx(
        worst["adversarial_min_clearance"].iloc[0], abs=1e-6
    )


def test_a_check_inside_the_certificate_is_marked_covered(flown):
    """The drift-channel funnel checked within its certified bound: every funnel row says the
    certificate covers it (a class it does not cover: test_montecarlo_section)."""
    ctx, _, _ = flown
    summary = pd.read_csv(ctx.out_dir / "summary.csv")
    rows = summary[summary["strategy"].isin(["funnel", "funnel_check"])]
    assert rows["certificate_covers"].tolist() == [True] * 4  # NaN or False would differ


@pytest.mark.parametrize(
    "args, words",
    [
        (("lqr", "bang_bang", 0), "wind_class: 'bang_bang' is not one of"),
        (("pid", "constant", 0), "strategy: 'pid' is not one of"),
        (("lqr", "constant", 300), "sample: lqr flew samples 0..299, got 300"),
        (("funnel_check", "constant", 200), "flew samples 0..199"),
    ],
)
def test_replay_refuses_what_the_run_never_flew(flown, args, words):
    ctx, cfg, _ = flown
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(".", r"\.")):
        replay(ctx, cfg, *args)


@pytest.mark.slow
def test_a_tracking_replay_has_the_batch_metrics(paper, nominal, tmp_path):
    """The batched tracking closed loop (compiles the ADMM solver: slow)."""
    cfg = mc_config(
        strategies=["lqr", "tracking_scp_margin"],
        wind_classes=["telegraph"],
        samples=40,
        tracking_samples=24,
        falsify_iterations=0,
    )
    ctx = section_context(paper, nominal, tmp_path, samples_csv=True)
    section.run(ctx, cfg)
    samples = pd.read_csv(tmp_path / "samples.csv")
    r = replay(ctx, cfg, "tracking_scp_margin", "telegraph", 23)
    want = batch_row(samples, "tracking_scp_margin", "telegraph", 23)
    for name in METRICS:
        assert r.metrics[name] == want[name], name
    with pytest.raises(ConfigError, match="no adversarial search"):
        replay(ctx, cfg, "tracking_scp_margin", "telegraph", "adversarial")
    with pytest.raises(ConfigError, match=r"flew samples 0\.\.23"):
        replay(ctx, cfg, "tracking_scp_margin", "telegraph", 24)


def test_jaxscp_replay_writes_the_sample(paper, tmp_path, capsys):
    head = paper.source.read_text().split("[strategies]")[0].replace('name = "paper"', "")
    path = tmp_path / "mc.toml"
    path.write_text(
        'name = "mc"\n'
        + head
        + '[wind]\nw_max = 1.0\naxes = "y"\n'
        + '[montecarlo]\nstrategies = ["lqr"]\nwind_classes = ["telegraph"]\nsamples = 40\n'
        + "n_substeps = 10\nchunk_size = 16\nadversarial_starts = 0\nfigure_samples = 0\n"
    )
    results = tmp_path / "results"
    args = ["--results", str(results), "--quiet"]
    assert main(["run", str(path), "--samples-csv", "--no-progress", *args]) == 0
    replay_args = ["replay", str(path), "--strategy", "lqr", "--wind-class", "telegraph"]
    assert main([*replay_args, "--sample", "33", *args]) == 0, capsys.readouterr().err
    out = results / "mc" / "replays" / "lqr_telegraph_33"
    got = json.loads((out / "replay.json").read_text())["metrics"]
    want = batch_row(pd.read_csv(results / "mc" / "samples.csv"), "lqr", "telegraph", 33)
    for name in METRICS:
        assert got[name] == want[name], name
    assert (out / "path.png").stat().st_size > 10_000
    assert len(pd.read_csv(out / "wind.csv")) == paper.scenario.n_intervals * 10
    capsys.readouterr()
    assert main([*replay_args, "--sample", "x", *args]) == 2
    assert "--sample" in capsys.readouterr().err
    assert main([*replay_args, "--sample", "40", *args]) == 2
    assert "flew samples 0..39" in capsys.readouterr().err


@pytest.mark.slow  # cvxpy receding replay (25 s); the default batched backend's replay stays
def test_a_receding_replay_is_its_task_flown_again(small, tmp_path):  # noqa: F811
    """receding_scp on the 6-interval scenario: sample 2 flown again as the task that flew it
    (with the linear strategies' chunks giving its wind) has its batch row's metrics."""
    study, nominal = small
    variants = ("receding_scp", "receding_scp_halfspace", "receding_scp_warc")
    cfg = receding_config(
        strategies=["lqr", *variants], receding_samples=3, wind_classes=["bang_bang"]
    )
    _, _, samples = run_receding_section(small, tmp_path, cfg)
    ctx = section_context(study, nominal, tmp_path / "replay")
    for strategy in variants:  # each variant replays as itself (WARC's flight is another)
        r = replay(ctx, cfg, strategy, "bang_bang", 2)
        want = batch_row(samples, strategy, "bang_bang", 2)
        for name in METRICS:
            assert r.metrics[name] == want[name], (strategy, name)
    plain, warc = (batch_row(samples, s, "bang_bang", 2) for s in variants[::2])
    assert plain["fuel"] != warc["fuel"]


def test_a_batched_receding_replay_is_its_batch_flown_again(small, tmp_path):  # noqa: F811
    """receding_backend = "batched": a sample of the second class flown again (the whole
    batch of every class, as the run flew it) has its batch row's metrics, bit for bit."""
    study, nominal = small
    cfg = receding_config(
        strategies=["lqr", "receding_scp_warc"],
        receding_samples=2,
        wind_classes=["bang_bang", "sinusoid"],
        receding_backend="batched",
        receding_falsify_iterations=0,
    )
    _, _, samples = run_receding_section(small, tmp_path, cfg)
    ctx = section_context(study, nominal, tmp_path / "replay")
    r = replay(ctx, cfg, "receding_scp_warc", "sinusoid", 1)
    want = batch_row(samples, "receding_scp_warc", "sinusoid", 1)
    for name in METRICS:
        assert r.metrics[name] == want[name], name
    assert r.path.shape == (study.scenario.n_intervals * cfg.n_substeps + 1, 3)
