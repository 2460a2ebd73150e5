"""The study runner: names, the result writer (never removes what it did not write), failed
runs kept for diagnosis, the shared `[wind]` table, and warnings recorded."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import warnings
from pathlib import Path

import pytest

from jaxscp.config import ConfigError
from jaxscp.study import (
    FAILURE,
    MANIFEST,
    RunOptions,
    Study,
    StudyFailed,
    load_study,
    obstacle_hint,
    run_study,
    study_from_mapping,
)

QUIET = RunOptions(progress=False)


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under `root` with its bytes (None for folders)."""
    return {
        str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes())
        for p in sorted(root.rglob("*"))
    }


@pytest.fixture
def nominal_only(paper) -> Study:
    """The paper study's nominal part (no sections)."""
    return dataclasses.replace(paper, sections={}, name="paper")


@pytest.mark.parametrize(
    "name", [".", "..", "../../etc", "/tmp/x", "a/b", "..\\x", ".hidden", "-rf", "", "x" * 101]
)
def test_a_study_name_must_be_a_plain_folder_name(paper, name):
    data = paper.to_mapping()
    data["name"] = name
    with pytest.raises(ConfigError, match="name"):
        study_from_mapping(data)


@pytest.mark.parametrize("name", [".", "..", "../outside", "/tmp/absolute"])
def test_a_bad_name_touches_nothing_even_past_the_loader(nominal_only, tmp_path, name):
    root = tmp_path / "checkout" / "results"
    (root / "other").mkdir(parents=True)
    (root / "other" / "keep.txt").write_text("other study")
    (tmp_path / "checkout" / "README.md").write_text("project")
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError, match="name"):
        run_study(dataclasses.replace(nominal_only, name=name), root, QUIET)
    assert snapshot(tmp_path) == before


def test_a_folder_jaxscp_did_not_write_is_never_replaced(nominal_only, tmp_path):
    root = tmp_path / "results"
    (root / "paper").mkdir(parents=True)
    (root / "paper" / "thesis.tex").write_text("someone's work")
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError, match="not a jaxscp folder"):
        run_study(nominal_only, root, QUIET)
    assert snapshot(tmp_path) == before
    (root / "paper" / MANIFEST).write_text(json.dumps({"study": "another"}))
    with pytest.raises(ConfigError, match="not a jaxscp folder"):  # a result of another study
        run_study(nominal_only, root, QUIET)


def test_rerun_replaces_its_own_folder_with_the_usual_mode(nominal_only, tmp_path):
    root = tmp_path / "results"
    old_umask = os.umask(0o022)
    try:
        first = run_study(nominal_only, root, QUIET)
        (first / "extra.txt").write_text("from the first run")
        second = run_study(nominal_only, root, QUIET)
    finally:
        os.umask(old_umask)
    assert first == second == root / "paper"
    assert not (second / "extra.txt").exists()
    assert sorted(p.name for p in root.iterdir()) == ["paper"]  # no .tmp-*, no .old-*
    assert stat.S_IMODE(second.stat().st_mode) == 0o755
    manifest = json.loads((second / MANIFEST).read_text())
    assert manifest["study"] == "paper" and isinstance(manifest["warnings"], list)


def test_a_failed_section_keeps_its_partial_output_marked_failed(
    nominal_only, tmp_path, monkeypatch
):
    from jaxscp.strategies import section as strategies

    root = tmp_path / "results"
    good = run_study(nominal_only, root, QUIET)
    before = snapshot(good)

    def fail(ctx, cfg):
        raise StudyFailed("strategies: boom")

    monkeypatch.setattr(strategies, "run", fail)
    study = dataclasses.replace(nominal_only, sections={"strategies": strategies.CONFIG()})
    with pytest.raises(StudyFailed, match="boom"):
        run_study(study, root, QUIET)
    assert snapshot(good) == before  # the previous results are intact
    failed = root / "paper.failed"
    assert sorted(p.name for p in root.iterdir()) == ["paper", "paper.failed"]
    assert json.loads((failed / FAILURE).read_text()) == {
        "study": "paper",
        "failed": True,
        "cause": "strategies: boom",
    }
    assert not (failed / MANIFEST).exists()  # never mistaken for a result
    assert (failed / "figures" / "nominal_xy.png").exists()  # what it made, for diagnosis
    with pytest.raises(StudyFailed):  # a second failure replaces the first's output
        run_study(study, root, QUIET)
    assert sorted(p.name for p in root.iterdir()) == ["paper", "paper.failed"]


def test_an_interrupt_leaves_nothing_behind(nominal_only, tmp_path, monkeypatch):
    from jaxscp.strategies import section as strategies

    root = tmp_path / "results"
    run_study(nominal_only, root, QUIET)
    before = snapshot(root)

    def interrupt(ctx, cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(strategies, "run", interrupt)
    study = dataclasses.replace(nominal_only, sections={"strategies": strategies.CONFIG()})
    with pytest.raises(KeyboardInterrupt):
        run_study(study, root, QUIET)
    assert snapshot(root) == before


def test_warnings_are_recorded_in_the_manifest(nominal_only, tmp_path, monkeypatch):
    from jaxscp.strategies import section as strategies

    def noisy(ctx, cfg):
        for _ in range(3):
            warnings.warn("Solution may be inaccurate.", UserWarning, stacklevel=1)
        return {}

    monkeypatch.setattr(strategies, "run", noisy)
    study = dataclasses.replace(nominal_only, sections={"strategies": strategies.CONFIG()})
    folder = run_study(study, tmp_path, QUIET)
    recorded = json.loads((folder / MANIFEST).read_text())["warnings"]
    assert {"category": "UserWarning", "message": "Solution may be inaccurate.", "count": 3} in (
        recorded
    )


def test_overlapping_obstacles_are_named(paper):
    scenario = paper.scenario  # spheres 5.10 m and 5.09 m apart, radii 1.7, 1.2, 1.8 m
    assert obstacle_hint(scenario, 0.0) == ""
    hint = obstacle_hint(scenario, 1.2)  # radii + 1.2: 2.9 + 2.4 > 5.10, 2.4 + 3.0 > 5.09
    assert "obstacles[0] and [1]" in hint and "obstacles[1] and [2]" in hint
    assert "obstacles[0] and [2]" not in hint  # 10.0 m apart


def test_overlapping_pillars_are_named_not_refused(paper):
    """A pillar beside a sphere and another pillar: overlaps by the closed forms (a sphere's
    distance to the axis less both radii; two pillars' axes and their height ranges)."""
    from jaxscp.obstacles import Cylinder, Sphere

    scenario = dataclasses.replace(
        paper.scenario,
        obstacles=(
            Cylinder(center=(0.0, 0.0), radius=1.0, z_max=2.0),
            Sphere(center=(3.0, 0.0, 0.0), radius=1.0),  # 1 m from the pillar
            Cylinder(center=(0.0, 3.0), radius=1.0, z_min=5.0),  # 1 m from [0], far above
            Cylinder(center=(-3.0, 0.0), radius=1.0, z_max=0.0),  # 1 m from [0], up to z = 0
        ),
    )
    assert obstacle_hint(scenario, 0.4) == ""
    hint = obstacle_hint(scenario, 0.6)  # every radius 1.6: 3.2 m > 3 m apart
    assert "obstacles[0] and [1] (overlapping by 0.2 m)" in hint
    assert "obstacles[0] and [3] (overlapping by 0.2 m)" in hint
    assert "[2]" not in hint  # its bottom cap (grown to 4.4 m) is above [0]'s and [3]'s top
    far = dataclasses.replace(scenario, obstacles=scenario.obstacles[2:])
    assert obstacle_hint(far, 4.0) == (  # heights [1, inf) and (-inf, 4]: 3 m in common
        "; note: overlapping obstacles grown by 4 m: obstacles[0] and [1] (overlapping by 3 m)"
    )


# The [wind] table: one place, one syntax.


def study_text(*tables: str) -> str:
    root = Path(__file__).parent.parent / "studies"
    head = (root / "paper.toml").read_text().split("[strategies]")[0]
    return head + "\n".join(tables)


WIND = '[wind]\nw_max = 0.5\naxes = "y"\n'
MC = '[montecarlo]\nstrategies = ["lqr"]\nsamples = 10\n'


def load(tmp_path: Path, text: str) -> Study:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return load_study(path)


def test_the_wind_table_feeds_the_monte_carlo_and_round_trips(tmp_path):
    study = load(tmp_path, study_text(WIND, MC))
    mc = study.sections["montecarlo"]
    assert (mc.w_max, mc.wind_axes, mc.axes) == (0.5, "y", (1,))
    data = json.loads(json.dumps(study.to_mapping()))
    assert "w_max" not in data["montecarlo"] and data["wind"] == {"w_max": 0.5, "axes": "y"}
    assert study_from_mapping(data).sections == study.sections


@pytest.mark.parametrize(
    "tables, words",
    [
        ((MC,), "wind: missing table"),
        ((WIND, MC + "w_max = 1.0\n"), "montecarlo.w_max: the wind is set once"),
        ((WIND, MC + 'wind_axes = "y"\n'), "montecarlo.wind_axes: the wind is set once"),
        (('[wind]\nw_max = 1e308\naxes = "y"\n', MC), "wind.w_max: must be at most 1e+09"),
        (('[wind]\nw_max = 5e3\naxes = "y"\n', MC), "wind.w_max: must lie in [0, 1000]"),
        (('[wind]\nw_max = 1.0\naxes = "yw"\n', MC), "wind.axes"),
        (('[wind]\nw_max = 1.0\naxes = "yy"\n', MC), "wind.axes"),
        (("[wind]\nw_max = 1.0\nspeed = 2\n", MC), "wind.speed: unknown key"),
    ],
)
def test_bad_wind_tables_name_the_field(tmp_path, tables, words):
    with pytest.raises(ConfigError) as err:
        load(tmp_path, study_text(*tables))
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_wind_that_is_not_a_table(paper):
    with pytest.raises(ConfigError, match="^wind: expected a table, got int$"):
        study_from_mapping({**paper.to_mapping(), "wind": 3})


def test_a_monte_carlo_that_cannot_fit_in_memory_is_refused(tmp_path):
    text = study_text(WIND, MC.replace("samples = 10", "samples = 1000000000"))
    with pytest.raises(ConfigError, match=r"montecarlo.samples: .* GiB .* use fewer samples"):
        load(tmp_path, text)
