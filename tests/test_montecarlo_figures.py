"""The Monte Carlo figures come from the flights the section recorded while it evaluated:
the recorded flights are the evaluated samples, and a result folder redraws its figures with no
flight and no solver."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from conftest import section_context
from test_montecarlo import S, lyapunov_funnel, mc_config

from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import adversarial, figures, receding, rollout, section, tracking


def clearance(scenario, points: np.ndarray) -> np.ndarray:
    """min over the points (axis -2) and spheres of ||p - c|| - r."""
    gaps = [
        np.linalg.norm(points - np.asarray(o.center), axis=-1) - o.radius
        for o in scenario.obstacles
    ]
    return np.min(np.stack(gaps), axis=(0, -1))


N_DRAWN = 3  # figure_samples


@pytest.fixture(scope="module")
def recorded_run(paper, nominal, tmp_path_factory):
    """One section run with a funnel and the adversarial search: its folder, config, context."""
    tmp = tmp_path_factory.mktemp("recorded")
    K = tracking_gains(paper.scenario, paper.lqr)
    rollout.funnel_to_npz(lyapunov_funnel(paper.scenario, nominal, K, 0.5), tmp / "funnel.npz")
    cfg = mc_config(  # test_replay's run (its compiled programs), with figures
        strategies=["open_loop", "lqr", "funnel"],
        wind_classes=["constant", "telegraph"],
        w_max=0.5,
        funnel_file=str(tmp / "funnel.npz"),
        funnel_samples=200,
        figure_samples=N_DRAWN,
        adversarial_starts=2,
        adversarial_steps=2,
    )
    ctx = section_context(paper, nominal, tmp / "out", samples_csv=True)
    section.run(ctx, cfg)
    return tmp / "out", cfg, ctx


def test_recorded_flights_are_the_evaluated_samples(paper, recorded_run):
    folder, cfg, ctx = recorded_run
    recorded = figures.load(folder / figures.FILE)
    samples = pd.read_csv(folder / "samples.csv")
    summary = pd.read_csv(folder / "summary.csv").set_index(["strategy", "wind_class"])
    first = cfg.wind_classes[0]
    assert recorded.wind_class == first
    assert list(recorded.flights) == ["open_loop", "lqr", "funnel"]
    scenario, n = paper.scenario, N_DRAWN
    plant = rollout.make_plant(scenario, cfg.n_substeps, cfg.axes)
    flights = section.linear_flights(
        ctx, cfg, rollout.load_funnel(cfg.funnel_file, scenario), cfg.strategies
    )
    wind, eta0 = section.sample_batch(cfg, scenario, first)(np.arange(n))
    for name, f in recorded.flights.items():
        rows = samples[(samples["strategy"] == name) & (samples["wind_class"] == first)]
        rows = rows.set_index("sample").loc[range(n)]
        assert f.paths.shape == (n, 1 + scenario.n_intervals * S, 3)
        np.testing.assert_allclose(f.paths[:, 0], np.broadcast_to(f.nominal[0, :3], (n, 3)))
        # The nodes are every S-th point: their clearance is the evaluation's node column.
        np.testing.assert_allclose(
            clearance(scenario, f.paths[:, ::S]), rows["min_clearance_node"], rtol=0, atol=1e-12
        )
        # The path column is the sampled minimum along the recorded points, or the exact
        # (continuous) minimum where the evaluation re-examined the flight.
        ref, policy, with_ratio = flights[name]
        exact = rollout.exact_path_clearance(plant, ref, policy, wind, eta0, with_ratio)
        sampled, column = clearance(scenario, f.paths), rows["min_clearance_path"].to_numpy()
        kept = np.isclose(column, sampled, rtol=0, atol=1e-12)
        assert np.all(kept | np.isclose(column, exact, rtol=0, atol=1e-9))
        assert np.all(exact <= sampled + 1e-12)
        np.testing.assert_array_equal(f.collided, rows["collided"])
        # The worst flight drawn is the one the adversarial search reported (6 digits).
        assert clearance(scenario, f.worst) == pytest.approx(
            summary.loc[(name, first), "adversarial_min_clearance"], rel=1e-5
        )
    for wind_class, hists in recorded.histograms.items():
        assert list(hists) == ["open_loop", "lqr", "funnel", "funnel_check"]
        for name, (counts, edges) in hists.items():
            m = samples[(samples["strategy"] == name) & (samples["wind_class"] == wind_class)]
            expected = np.histogram(m["min_clearance_path"], bins=figures.HISTOGRAM_BINS)
            np.testing.assert_array_equal(counts, expected[0])
            np.testing.assert_allclose(edges, expected[1], rtol=1e-15)
    assert tuple(recorded.ratios) == cfg.wind_classes
    assert all(r.shape == (n, scenario.n_intervals + 1) for r in recorded.ratios.values())
    for r in recorded.ratios.values():  # the starts lie on the boundary of E_0
        np.testing.assert_allclose(r[:, 0], 1.0, rtol=1e-9)
    assert max(recorded.ratio_worst[1:]) == pytest.approx(
        summary.loc[("funnel", first), "adversarial_ratio_max"], rel=1e-5
    )


def test_figures_redraw_from_the_folder_without_flying(paper, recorded_run, monkeypatch):
    folder = recorded_run[0]
    drawn = {p.name: p.read_bytes() for p in (folder / "figures").iterdir()}
    assert set(drawn) == {
        "flights_open_loop.png",
        "flights_lqr.png",
        "flights_funnel.png",
        "min_clearance.png",
        "containment_ratio.png",
    }

    def no(*args, **kwargs):
        raise AssertionError("the figures flew or solved")

    for module, names in (
        (rollout, ("fly_batch", "fly_samples", "evaluate", "_flight", "_fly_batch_jit")),
        (adversarial, ("search",)),
        (tracking, ("evaluate",)),
        (receding, ("evaluate", "evaluate_batched")),
    ):
        for name in names:
            monkeypatch.setattr(module, name, no)
    monkeypatch.setattr("cvxpy.Problem.solve", no)
    (folder / "manifest.json").write_text(json.dumps({"configuration": paper.to_mapping()}))
    for scenario in (paper.scenario, None):  # None: the scenario the manifest records
        for p in (folder / "figures").iterdir():
            p.unlink()
        written = figures.draw(folder, scenario)
        assert {p.name for p in written} == set(drawn)
        for p in written:
            assert p.read_bytes() == drawn[p.name], p.name  # the same figure, pixel for pixel


def test_a_study_without_flights_drawn_records_only_histograms(paper, nominal, tmp_path):
    section.run(section_context(paper, nominal, tmp_path), mc_config(samples=16))
    recorded = figures.load(tmp_path / figures.FILE)
    assert recorded.flights == {} and recorded.ratios == {} and recorded.ratio_worst is None
    assert list(recorded.histograms) == ["constant", "bang_bang"]
    assert sum(recorded.histograms["constant"]["lqr"][0]) == 16
    assert {p.name for p in (tmp_path / "figures").iterdir()} == {"min_clearance.png"}


@pytest.mark.parametrize("values", [np.array([0.25]), np.linspace(-1.0, 2.0, 7)])
def test_histogram_round_trips_through_the_file(values, tmp_path):
    counts, edges = figures.histogram(values)
    recorded = figures.Recorded(
        wind_class="constant",
        w_max=1.0,
        flights={},
        histograms={"constant": {"lqr": (counts, edges)}},
        ratios={},
    )
    figures.save(recorded, tmp_path / "f.npz")
    (back,) = figures.load(tmp_path / "f.npz").histograms["constant"].values()
    assert back[0].sum() == len(values) and len(back[1]) == figures.HISTOGRAM_BINS + 1
    np.testing.assert_array_equal(back[0], counts)
    np.testing.assert_array_equal(back[1], edges)
