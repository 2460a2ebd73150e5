"""A section's precompute in a spawned process: the result folder is the one-process run's."""

import dataclasses
import json
import multiprocessing

import pytest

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
    monkeypatch.setattr(study_module, "_worth_a_process", lambda sections: True)  # even busy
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


def test_a_worker_started_ahead_flies_the_strategies(paper, tmp_path, monkeypatch):
    """RunOptions.worker (the CLI starts it while it loads the study) is used whatever the
    load: the flights and figures come from it, and the folder is the one-process run's."""
    from jaxscp.strategies import section

    strategies = dataclasses.replace(paper.sections["strategies"], names=("open_loop", "lqr"))
    study = dataclasses.replace(paper, sections={"strategies": strategies})
    flown_here = []
    fly_all = section.fly_all
    monkeypatch.setattr(section, "fly_all", lambda *a: flown_here.append(1) or fly_all(*a))
    here = run_study(study, tmp_path / "one", RunOptions(progress=False))
    worker = study_module.Worker("jaxscp.strategies.section").start()
    there = run_study(study, tmp_path / "two", RunOptions(progress=False, worker=worker))
    assert flown_here == [1]  # one section only, no background: the worker was used anyway
    assert files(there) == files(here)
    assert not multiprocessing.active_children()  # closed with the run


def test_every_section_with_precompute_is_listed():
    for key in study_module.SECTIONS:
        module = study_module.section_module(key)
        assert hasattr(module, "precompute") == (key in study_module.PRECOMPUTED), key


def _study_file(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, spare, started",
    [
        ("[scenario]\n[strategies]\n[funnel]\n", True, True),
        ("[scenario]\n[strategies]\n[funnel]\n", False, False),  # no idle core
        ("[scenario]\n[strategies]\n", True, False),  # nothing to overlap it with
        ("[scenario]\n[funnel]\n[montecarlo]\n", True, False),  # nothing to precompute
        ("[scenario\n[strategies]\n[funnel]\n", True, False),  # malformed: loading says why
    ],
)
def test_start_worker_only_where_it_pays(tmp_path, monkeypatch, text, spare, started):
    monkeypatch.setattr(study_module, "_cores_to_spare", lambda: spare)
    worker = study_module.start_worker(_study_file(tmp_path, text))
    assert (worker is not None) == started
    if worker is not None:
        worker.close()  # still importing: stopped at once
    assert study_module.start_worker(tmp_path / "absent.toml") is None
    assert not multiprocessing.active_children()


def test_a_study_that_fails_to_load_stops_the_worker_started_for_it(tmp_path, monkeypatch, capsys):
    from jaxscp.cli import main

    monkeypatch.setattr(study_module, "_cores_to_spare", lambda: True)
    started, start = [], study_module.Worker.start
    monkeypatch.setattr(study_module.Worker, "start", lambda w: started.append(w) or start(w))
    text = "name = 'x'\n[scenario]\npreset = 'paper'\nbogus = 1\n[strategies]\n[funnel]\n"
    rc = main(["run", str(_study_file(tmp_path, text)), "--results", str(tmp_path / "r")])
    assert rc == 2 and "bogus" in capsys.readouterr().err
    assert len(started) == 1
    assert not multiprocessing.active_children()
    assert not (tmp_path / "r").exists()


def test_idle_cores_from_the_kernel_counters(monkeypatch):
    from jaxscp import executor

    ticks = iter([(100, 1000), (150, 1100)])  # half of all ticks idle over the window
    monkeypatch.setattr(executor, "_cpu_ticks", lambda: next(ticks))
    monkeypatch.setattr(executor.os, "cpu_count", lambda: 4)
    monkeypatch.setattr(executor, "cpu_count", lambda: 4)
    assert executor.idle_cores(0.0) == 2.0
    monkeypatch.setattr(executor, "cpu_count", lambda: 1)  # this process may use one core
    ticks = iter([(100, 1000), (150, 1100)])
    assert executor.idle_cores(0.0) == 1.0

    def unreadable():
        raise OSError("no /proc/stat")

    monkeypatch.setattr(executor, "_cpu_ticks", unreadable)
    monkeypatch.setattr(executor.os, "getloadavg", lambda: (0.25, 0.0, 0.0))
    assert executor.idle_cores(0.0) == 0.75
