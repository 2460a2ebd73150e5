"""Configuration: the paper preset against the thesis (section 6.1), strict loading, validation
messages that name the field, and the JSON round trip."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from jaxscp.config import (
    ConfigError,
    Scenario,
    ScpConfig,
    Sphere,
    WindAxes,
    WindConfig,
    from_mapping,
    preset,
    scenario_from_mapping,
    to_mapping,
)
from jaxscp.study import study_from_mapping


def test_paper_preset_has_the_thesis_values():
    """The thesis's scenario, section 6.1."""
    s = preset("paper")
    assert s.mass == 1.0
    assert s.gravity == (0.0, 0.0, -9.81)
    assert s.x_init == (-10.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert s.x_final == (10.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert s.dt == 0.4 and s.n_intervals == 20
    assert s.t_final == pytest.approx(8.0)
    np.testing.assert_allclose(s.times(), np.linspace(0.0, 8.0, 21), atol=1e-12)
    assert [o.center for o in s.obstacles] == [(-5.0, -1.1, 0.0), (0.0, 0.0, 0.0), (5.0, 0.9, 0.0)]
    assert [o.radius for o in s.obstacles] == [1.7, 1.2, 1.8]
    assert s.u_min == (-20.0,) * 3 and s.u_max == (20.0,) * 3
    assert s.x_min == (-10.0,) * 3 + (-50.0,) * 3
    assert s.x_max == (10.0,) * 3 + (50.0,) * 3
    assert s.wind_channel == "drift"
    np.testing.assert_allclose(s.hover_force, [0.0, 0.0, 9.81])
    assert s.centers.shape == (3, 3) and s.radii.shape == (3,)


def test_paper_study_file(paper):
    """studies/paper.toml: the preset with z pinned to the plane, every SCP setting written."""
    s = paper.scenario
    assert paper.name == "paper"
    assert s.x_min[2] == s.x_max[2] == 0.0 and s.x_min[5] == s.x_max[5] == 0.0
    assert s.obstacles == preset("paper").obstacles
    assert paper.scp.solver == "CLARABEL"
    assert paper.scp.obstacle_linearization == "signed_distance"


def test_study_json_round_trip(paper):
    data = json.loads(json.dumps(paper.to_mapping()))
    again = study_from_mapping(data)
    assert again.name == paper.name
    assert again.scenario == paper.scenario
    assert again.scp == paper.scp
    assert again.lqr == paper.lqr
    assert dict(again.sections) == dict(paper.sections)
    assert again.to_mapping() == paper.to_mapping()


def test_scenario_round_trip_with_optional_fields():
    s = dataclasses.replace(preset("paper"), thrust_min=1.0, thrust_max=15.0, tilt_max_deg=30.0)
    again = scenario_from_mapping(json.loads(json.dumps(to_mapping(s))))
    assert again == s and isinstance(again.obstacles[0], Sphere)
    assert isinstance(again.x_init, tuple)


def test_preset_overrides():
    s = scenario_from_mapping({"preset": "paper", "dt": 0.5, "wind_channel": "force"})
    assert s.dt == 0.5 and s.wind_channel == "force"
    assert s.obstacles == preset("paper").obstacles


def paper_table(**changes):
    data = to_mapping(preset("paper"))
    data.update(changes)
    return data


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        (paper_table(colour="red"), "scenario.colour", "unknown key"),
        ({k: v for k, v in paper_table().items() if k != "dt"}, "scenario.dt", "missing"),
        (paper_table(dt=0.0), "scenario.dt", "> 0"),
        (paper_table(dt=-0.4), "scenario.dt", "> 0"),
        (paper_table(n_intervals=0), "scenario.n_intervals", ">= 1"),
        (paper_table(n_intervals=-3), "scenario.n_intervals", ">= 1"),
        (paper_table(n_intervals=2.5), "scenario.n_intervals", "integer"),
        (paper_table(n_intervals=True), "scenario.n_intervals", "integer"),
        (paper_table(dt="0.4"), "scenario.dt", "number"),
        (paper_table(mass=0.0), "scenario.mass", "> 0"),
        (paper_table(x_init=[0.0] * 5), "scenario.x_init", "6 values"),
        (paper_table(wind_channel="gust"), "scenario.wind_channel", "one of"),
        (
            paper_table(
                obstacles=[
                    {"center": [0.0, 5.0, 0.0], "radius": 1.0},
                    {"center": [0.0, -5.0, 0.0], "radius": -1.0},
                ]
            ),  # noqa: E501
            "scenario.obstacles[1].radius",
            "> 0",
        ),
        (
            paper_table(obstacles=[{"center": [0.0, 5.0, 0.0], "radius": 1.0, "soft": True}]),
            "scenario.obstacles[0].soft",
            "unknown key",
        ),
        (paper_table(x_init=[0.0, 0.5, 0.0, 0.0, 0.0, 0.0]), "scenario.x_init", "obstacles[1]"),
        (paper_table(x_final=[5.0, 0.9, 0.0, 0.0, 0.0, 0.0]), "scenario.x_final", "obstacles[2]"),
        (paper_table(u_max=[20.0, 20.0, 9.0]), "scenario.u_max", "hover"),
        (paper_table(u_min=[-20.0, -20.0, 10.0]), "scenario.u_max", "hover"),
        (paper_table(mass=3.0), "scenario.u_max", "hover"),  # 29.4 N > 20 N
        (paper_table(thrust_max=9.0), "scenario.thrust_max", "hover"),
        (paper_table(tilt_max_deg=90.0), "scenario.tilt_max_deg", "(0, 90)"),
        (paper_table(x_init=[-11.0, 0.0, 0.0, 0.0, 0.0, 0.0]), "scenario.x_init", "state box"),
        (paper_table(u_init=[0.0, 0.0, 25.0]), "scenario.u_init", "control box"),
    ],
)
def test_bad_scenario_names_the_field(data, field, words):
    with pytest.raises(ConfigError) as err:
        scenario_from_mapping(data)
    message = str(err.value)
    assert message.startswith(field + ":"), message
    assert words in message
    assert "\n" not in message


def test_start_on_an_obstacle_surface_is_inside():
    """Distance equal to the radius counts as inside (the test is d <= R)."""
    with pytest.raises(ConfigError, match="x_init"):
        scenario_from_mapping(paper_table(x_init=[0.0, 1.2, 0.0, 0.0, 0.0, 0.0]))
    ok = scenario_from_mapping(paper_table(x_init=[0.0, 1.25, 0.0, 0.0, 0.0, 0.0]))
    assert ok.x_init[1] == 1.25


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"w_fuel": -1.0}, "scp.w_fuel"),
        ({"trust_radius": 0.0}, "scp.trust_radius"),
        ({"max_iterations": 0}, "scp.max_iterations"),
        ({"points_per_interval": -1}, "scp.points_per_interval"),
        ({"solver": "MOSEK"}, "scp.solver"),
        ({"tie_break_direction": [0.0, 0.0, 0.0]}, "scp.tie_break_direction"),
        ({"w_trust": float("nan")}, "scp.w_trust"),
        ({"tol_virtual": 0.0}, "scp.tol"),
        ({"trust_radus": 4.0}, "scp.trust_radus"),
    ],
)
def test_bad_scp_names_the_field(data, field):
    with pytest.raises(ConfigError) as err:
        from_mapping(ScpConfig, data, "scp")
    assert str(err.value).startswith(field), str(err.value)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"name": "x", "scenario": {"preset": "paper"}, "extra": {}}, "extra"),
        ({"name": "x"}, "scenario"),
        ({"name": "x", "scenario": {"preset": "moon"}}, "scenario.preset"),
        ({"name": "", "scenario": {"preset": "paper"}}, "name"),
        ({"name": "x", "scenario": {"preset": "paper"}, "scp": {"bogus": 1}}, "scp.bogus"),
        ({"name": "x", "scenario": {"preset": "paper"}, "lqr": {"r": [0.0, 1.0, 1.0]}}, "lqr"),
    ],
)
def test_bad_study_names_the_field(data, field):
    with pytest.raises(ConfigError) as err:
        study_from_mapping(data)
    assert str(err.value).startswith(field), str(err.value)


def test_configs_are_frozen_and_keyword_only():
    s = preset("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.dt = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        Sphere((0.0, 0.0, 0.0), 1.0)  # type: ignore[misc]
    assert Scenario.__dataclass_params__.frozen and ScpConfig.__dataclass_params__.frozen


def test_planar_preset_is_what_the_paper_study_flies(paper):
    assert preset("paper_planar") == paper.scenario
    assert dataclasses.replace(
        preset("paper_planar"), x_min=preset("paper").x_min, x_max=preset("paper").x_max
    ) == preset("paper")


@pytest.mark.parametrize(
    ("letters", "indices"),
    [("y", (1,)), ("zx", (0, 2)), ("xz", (0, 2)), ("yzx", (0, 1, 2)), ("x", (0,))],
)
def test_wind_axes_parse_letters_in_any_order(letters, indices):
    axes = WindAxes.parse(letters)
    assert axes == WindAxes(indices=indices) == WindAxes.of(reversed(indices))
    W = axes.basis
    # orthonormal columns, each the unit vector of its axis, in x, y, z order
    np.testing.assert_array_equal(W.T @ W, np.eye(len(indices)))
    for col, axis in enumerate(indices):
        assert W[axis, col] == 1.0 and np.sum(np.abs(W[:, col])) == 1.0
    assert np.sum(W, axis=1).tolist() == [float(a in indices) for a in range(3)]


@pytest.mark.parametrize("letters", ["", "yy", "xw", "Y", 1, ["y"]])
def test_bad_wind_letters_name_the_field(letters):
    with pytest.raises(ConfigError, match="^montecarlo.wind_axes: must be distinct letters"):
        WindAxes.parse(letters, "montecarlo.wind_axes")
    with pytest.raises(ConfigError, match="^axes: must be distinct letters"):
        WindConfig(w_max=1.0, axes=letters)


def test_wind_axes_need_distinct_sorted_axes():
    assert WindAxes.of((2, 0, 2)) == WindAxes(indices=(0, 2))
    for bad in [(), (3,), (-1, 1)]:
        with pytest.raises(ValueError, match="wind_axes: must be a non-empty subset"):
            WindAxes.of(bad, "wind_axes")
    for bad in [(), (1, 0), (1, 1), (0, 3)]:
        with pytest.raises(ValueError, match="indices: must be distinct sorted"):
            WindAxes(indices=bad)


def test_every_section_reads_the_one_wind_description():
    """The [wind] table's letters reach the funnel's basis, the Monte Carlo's sampler and
    the rare-events section as the same axes (x and z here)."""
    from jaxscp.funnel.synthesis import wind_basis

    study = study_from_mapping(
        {
            "name": "x",
            "scenario": {"preset": "paper"},
            "wind": {"w_max": 0.5, "axes": "zx"},
            "funnel": {},
            "montecarlo": {"strategies": ["lqr"], "samples": 10},
            "rare_events": {"wind_axes": "xz"},
        }
    )
    xz = WindAxes(indices=(0, 2))
    assert study.wind.directions == xz
    assert {k: c.directions for k, c in study.sections.items()} == dict.fromkeys(study.sections, xz)
    mc = study.sections["montecarlo"]
    assert mc.axes == (0, 2) and mc.wind_spec(study.scenario).axes == (0, 2)
    np.testing.assert_array_equal(wind_basis(study.sections["funnel"]), [[1, 0], [0, 0], [0, 1]])
    assert study.to_mapping()["wind"] == {"w_max": 0.5, "axes": "zx"}  # the letters as written
