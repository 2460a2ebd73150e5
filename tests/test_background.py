"""A section's precompute in a spawned process: the result folder is the one-process run's."""

import dataclasses
import json

from jaxscp import study as study_module
from jaxscp.study import RunOptions, run_study

TIMINGS = {"wall_s", "solve_s", "build_s", "per_iteration_s", "wall_s_per_strategy"}


def without_timings(value):
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def files(folder):
    return {
        p.relative_to(folder): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name not in ("manifest.json", "scp_history.csv")
    }


def test_flights_flown_in_the_background_write_the_same_folder(paper, tmp_path, monkeypatch):
    from jaxscp.strategies import section

    strategies = dataclasses.replace(
        paper.sections["strategies"], names=("open_loop", "lqr", "tracking_scp")
    )
    study = dataclasses.replace(paper, sections={"strategies": strategies})
    flown_here = []
    fly_all = section.fly_all
    monkeypatch.setattr(section, "fly_all", lambda *a: flown_here.append(1) or fly_all(*a))
    monkeypatch.setattr(study_module, "_worth_a_process", lambda study: True)  # even if busy
    here = run_study(study, tmp_path / "one", RunOptions(progress=False))
    assert flown_here == [1]
    there = run_study(study, tmp_path / "two", RunOptions(progress=False, background=True))
    assert flown_here == [1]  # the flights came from the spawned process
    assert files(there) == files(here)
    manifests = [json.loads((f / "manifest.json").read_text()) for f in (here, there)]
    assert without_timings(manifests[1]) == without_timings(manifests[0])
    assert set(manifests[1]["sections"]["strategies"]["wall_s_per_strategy"]) == {
        "nominal",
        *strategies.names,
    }
