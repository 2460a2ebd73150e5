"""receding_scp in the Monte Carlo section: flights through the executor against
`closed_loop.fly(RecedingScp(...))` in this process, the same table from every executor (an
in-process loop, a local pool, a dask LocalCluster), the solver columns, and the settings'
errors. A 6-interval version of the paper scenario keeps the cvxpy flights fast."""

import dataclasses
import pickle

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import section_context

from jaxscp.closed_loop import fly
from jaxscp.config import ConfigError, from_mapping
from jaxscp.executor import DaskExecutor, LocalExecutor
from jaxscp.montecarlo import receding, rollout, section, tracking
from jaxscp.montecarlo.stats import SUMMARY_COLUMNS
from jaxscp.scp import ScpEngine
from jaxscp.simulate import substep_maps
from jaxscp.strategies.replanning import RecedingScp
from jaxscp.study import RunOptions, nominal_segment
from jaxscp.wind import sample_wind

S = 5
N_REC = 3  # receding samples per class
METRICS = (
    "fuel",
    "fuel_integral",
    "node_violation",
    "min_clearance_node",
    "min_clearance_path",
    "terminal_error",
    "max_thrust",
)


@pytest.fixture(scope="module")
def small(paper):
    """The paper study on 6 intervals of 4/3 s (the same 8 s flight), and its nominal."""
    scenario = dataclasses.replace(paper.scenario, n_intervals=6, dt=8.0 / 6)
    study = dataclasses.replace(paper, scenario=scenario, sections={})
    result = ScpEngine(scenario, paper.scp).solve(nominal_segment(scenario))
    assert result.converged, result.message
    return study, result.trajectory


@pytest.fixture(scope="module")
def pool():
    """A local pool of two spawned workers, kept warm (engines built) across the tests here."""
    with LocalExecutor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def dask_executor():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        with DaskExecutor(cluster.scheduler_address) as ex:
            yield ex


def mc_config(**kw):
    base = dict(
        strategies=["lqr", "receding_scp"],
        wind_classes=["constant", "bang_bang"],
        samples=8,
        receding_samples=N_REC,
        w_max=1.0,
        wind_axes="y",
        n_substeps=S,
        chunk_size=8,
        adversarial_starts=0,
        figure_samples=0,
        workers=1,
    )
    base.update(kw)
    return from_mapping(section.MonteCarloConfig, base, "montecarlo")


def run_section(small, out, cfg, executor=None):
    study, nominal = small
    section.validate(cfg, study.scenario)
    resources = None if executor is None else {"montecarlo": executor}
    ctx = section_context(study, nominal, out, resources, samples_csv=True)
    entry = section.run(ctx, cfg)
    return entry, pd.read_csv(out / "summary.csv"), pd.read_csv(out / "samples.csv")


def winds(cfg, scenario, wind_class, n):
    """The winds (n, N, P, 3) the section's samples 0..n-1 of `wind_class` meet."""
    key = section.class_key(cfg, wind_class)
    return np.asarray(sample_wind(key, jnp.arange(n), wind_class, cfg.wind_spec(scenario)))


def reference_flights(small, wind, n_substeps):
    """`RecedingScp` flown in this process by `closed_loop.fly`, a fresh engine per flight."""
    study, nominal = small
    expanded = np.asarray(tracking.expand_wind(jnp.asarray(wind), n_substeps))
    maps = substep_maps(study.scenario, n_substeps)
    return [
        fly(
            RecedingScp(engine=ScpEngine(study.scenario, study.scp), nominal=nominal),
            study.scenario,
            w,
            maps,
        )
        for w in expanded
    ]


def row(frame, strategy, wind_class):
    (i,) = np.flatnonzero((frame["strategy"] == strategy) & (frame["wind_class"] == wind_class))
    return frame.iloc[i]


@pytest.mark.slow  # the executor table test below also compares the pool with in-process
def test_pool_flights_equal_in_process_flights(small, pool):
    study, nominal = small
    cfg = mc_config()
    w = {c: winds(cfg, study.scenario, c, N_REC) for c in ("constant", "bang_bang")}
    counted = []
    metrics, paths, statuses = receding.evaluate(
        pool, study.scenario, study.scp, nominal, w, S, 2, counted.append
    )
    assert sum(counted) == 2 * N_REC
    assert sum(statuses.values()) == 2 * N_REC * study.scenario.n_intervals
    kinds = []
    for c, wind in w.items():
        flights = reference_flights(small, wind, S)
        ref, _ = receding.sample_metrics(study.scenario, flights)
        assert list(metrics[c]) == list(ref)
        for k, v in ref.items():  # bit for bit: the same flights, whichever process flew them
            np.testing.assert_array_equal(metrics[c][k], v, err_msg=f"{c} {k}")
        for i, f in enumerate(flights):
            plain = f.metrics(study.scenario).to_dict()  # the unbatched metrics
            for k in METRICS:
                assert metrics[c][k][i] == pytest.approx(plain[k], rel=1e-12, abs=1e-12), k
            assert bool(metrics[c]["collided"][i]) == plain["collided"]
            bad = [k for k, s in enumerate(f.statuses) if s != "ok"]
            assert metrics[c]["flagged_nodes"][i] == len(bad)
            assert metrics[c]["failed_node"][i] == (bad[0] if bad else -1)
            assert metrics[c]["solver_flagged"][i] == bool(bad)
            assert metrics[c]["saturated"][i] == f.saturated
            kinds += [s.split(" ")[0] for s in f.statuses]
        if c == "constant":  # the positions along the first two flights of the first class
            np.testing.assert_array_equal(paths, np.stack([f.path[:, :3] for f in flights[:2]]))
    assert statuses == {k: kinds.count(k) for k in sorted(set(kinds))}
    assert len({float(v) for m in metrics.values() for v in m["fuel"]}) == 2 * N_REC


def test_a_flight_does_not_depend_on_the_flights_before_it(small):
    study, nominal = small
    cfg = mc_config()
    wind = np.asarray(
        tracking.expand_wind(jnp.asarray(winds(cfg, study.scenario, "bang_bang", 3)), S)
    )
    maps = substep_maps(study.scenario, S)
    fresh = receding.fly_receding(ScpEngine(study.scenario, study.scp), nominal, wind[2], maps)
    used = ScpEngine(study.scenario, study.scp)
    for w in wind:
        last = receding.fly_receding(used, nominal, w, maps)
    np.testing.assert_array_equal(last.path, fresh.path)
    np.testing.assert_array_equal(last.u_start, fresh.u_start)
    assert last.statuses == fresh.statuses


@pytest.mark.slow  # 20 s with a dask cluster; the pool and pickling tests stay
def test_every_executor_gives_the_same_table(small, pool, dask_executor, tmp_path, monkeypatch):
    # tasks of 2 flights: 4 samples per class make two tasks per class, as 16 would at the
    # default 8, so each executor orders tasks within and across classes
    monkeypatch.setattr(receding, "TASK_SAMPLES", 2)
    cfg = mc_config(strategies=["receding_scp"], receding_samples=4, samples=4)
    files = {}
    for name, ex in (("in_process", None), ("pool", pool), ("dask", dask_executor)):
        entry, _, samples = run_section(small, tmp_path / name, cfg, ex)
        assert entry["receding"]["receding_scp"]["executor"] == (
            "in-process (1 worker)" if ex is None else ex.description
        )
        files[name] = [(tmp_path / name / f).read_bytes() for f in ("summary.csv", "samples.csv")]
    assert files["pool"] == files["in_process"]
    assert files["dask"] == files["in_process"]
    assert len(samples) == 8 and samples["fuel"].nunique() >= 4  # two tasks per class


class PicklingExecutor:
    """Runs every task in this process, the function, each task and each result through
    pickle as a pool sends them; counts the tasks per worker function."""

    description = "in-process, pickled"
    n_workers = 2

    def __init__(self):
        self.calls = {}

    def map(self, fn, tasks, on_result=None):
        out = []
        for task in tasks:
            fly = pickle.loads(pickle.dumps(fn))
            result = pickle.loads(pickle.dumps(fly(pickle.loads(pickle.dumps(task)))))
            self.calls[fn.__name__] = self.calls.get(fn.__name__, 0) + 1
            if on_result is not None:
                on_result(result)
            out.append(result)
        return out


def every_family(**kw):
    """A linear, a tracking and a batched receding strategy, two chunks of 8 samples per class
    (the linear kernels are the ones the other tests here compile)."""
    base = dict(
        strategies=["lqr", "tracking_scp", "receding_scp"],
        receding_backend="batched",
        samples=16,
        chunk_size=8,
        tracking_samples=16,
        tracking_horizon=3,
        receding_samples=2,
        figure_samples=2,
        falsify_iterations=0,
        receding_falsify_iterations=0,
    )
    return mc_config(**(base | kw))


def tables(folder):
    return [(folder / f).read_bytes() for f in ("summary.csv", "comparisons.csv", "samples.csv")]


@pytest.mark.parametrize("with_tracking", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_every_family_through_a_pickling_executor_gives_the_same_tables(
    small, tmp_path, with_tracking
):
    """workers > 1: the linear strategy's chunks and the batched receding batch travel
    (pickled) through the executor, and the tables are byte-identical to the in-process run's
    (with the tracking chunks too: -m slow, here and on a pool and a cluster)."""
    families = every_family().strategies if with_tracking else ["lqr", "receding_scp"]
    run_section(small, tmp_path / "in_process", every_family(strategies=families, workers=1))
    executor = PicklingExecutor()
    cfg = every_family(strategies=families, workers=2)
    entry, _, samples = run_section(small, tmp_path / "pickled", cfg, executor)
    # two classes: 2 linear chunks each, (2 tracking chunks each,) one receding batch (its
    # 4 winds the shape test_replay's batched receding replay flies: one compiled solver)
    calls = {"_fly_piece": 4, "fly_batched_task": 1} | ({"fly_task": 4} if with_tracking else {})
    assert executor.calls == calls
    assert entry["receding"]["receding_scp"]["executor"].endswith("in-process, pickled")
    assert tables(tmp_path / "pickled") == tables(tmp_path / "in_process")
    assert samples.groupby("strategy")["fuel"].nunique().min() >= 2


@pytest.mark.slow  # 47 s: the paper scenario's funnel kernels in their own shapes
def test_the_funnel_and_its_check_through_a_pickling_executor_give_the_same_tables(
    paper, nominal, tmp_path
):
    """The funnel's chunks and the funnel check's (starts in E_0) travel as linear pieces;
    the paper scenario, whose LQR funnel is well conditioned."""
    from test_montecarlo import lyapunov_funnel

    from jaxscp.lqr import tracking_gains

    K = tracking_gains(paper.scenario, paper.lqr)
    rollout.funnel_to_npz(lyapunov_funnel(paper.scenario, nominal, K, 1.0), tmp_path / "f.npz")
    funnel = dict(
        strategies=["lqr", "funnel"], funnel_file=str(tmp_path / "f.npz"), funnel_samples=8
    )
    run_section((paper, nominal), tmp_path / "in_process", every_family(**funnel, workers=1))
    executor = PicklingExecutor()
    cfg = every_family(**funnel, workers=2)
    run_section((paper, nominal), tmp_path / "pickled", cfg, executor)
    assert executor.calls == {"_fly_piece": 8}  # 2 classes x 2 chunks, sampled and checked
    assert tables(tmp_path / "pickled") == tables(tmp_path / "in_process")
    summary = pd.read_csv(tmp_path / "pickled" / "summary.csv")
    assert (summary["strategy"] == "funnel_check").sum() == 2


@pytest.mark.slow  # ~1 min: every worker compiles the batched solvers (or reads them cached)
def test_every_family_on_a_pool_and_a_cluster_gives_the_same_tables(
    small, pool, dask_executor, tmp_path
):
    run_section(small, tmp_path / "in_process", every_family(workers=1))
    for name, ex in (("pool", pool), ("dask", dask_executor)):
        entry, _, _ = run_section(small, tmp_path / name, every_family(workers=2), ex)
        assert entry["receding"]["receding_scp"]["executor"].endswith(ex.description)
        assert tables(tmp_path / name) == tables(tmp_path / "in_process"), name


def test_section_rows_and_solver_columns(small, tmp_path):
    study, nominal = small
    cfg = mc_config(strategies=["receding_scp"], figure_samples=2)
    entry, summary, samples = run_section(small, tmp_path, cfg)
    assert tuple(summary.columns) == (*SUMMARY_COLUMNS, *tracking.FLAG_COLUMNS)
    assert list(summary["strategy"]) == ["receding_scp"] * 2
    for wind_class in cfg.wind_classes:
        r = row(summary, "receding_scp", wind_class)
        got = samples[
            (samples["strategy"] == "receding_scp") & (samples["wind_class"] == wind_class)
        ]
        assert r["n"] == N_REC == len(got)
        assert np.isnan(r["adversarial_min_clearance"])
        assert r["solver_flagged"] == int(got["solver_flagged"].sum())
        assert r["solver_flagged_nodes"] == int(got["flagged_nodes"].sum())
        assert r["collisions"] == int(got["collided"].sum())
        assert r["fuel_mean"] == pytest.approx(np.mean(got["fuel"]), rel=1e-5)  # %.6g
        # the very winds samples 0..N_REC-1 of the class meet, flown in this process
        flights = reference_flights(small, winds(cfg, study.scenario, wind_class, N_REC), S)
        for i, f in enumerate(flights):
            ref = f.metrics(study.scenario).to_dict()
            for k in METRICS:  # samples.csv: 9 significant digits
                assert got[k].iloc[i] == pytest.approx(ref[k], rel=1e-8, abs=1e-8), k
            bad = [k for k, s in enumerate(f.statuses) if s != "ok"]
            assert int(got["flagged_nodes"].iloc[i]) == len(bad)
    receding_entry = entry["receding"]["receding_scp"]
    assert receding_entry["samples_per_class"] == N_REC
    assert receding_entry["closed_loop_samples"] == 2 * N_REC
    assert sum(receding_entry["node_statuses"].values()) == 2 * N_REC * 6
    assert receding_entry["solver_flagged"] == {
        c: int(row(summary, "receding_scp", c)["solver_flagged"]) for c in cfg.wind_classes
    }
    assert entry["rollouts"] == 0  # no linear strategy
    assert (tmp_path / "figures" / "flights_receding_scp.png").stat().st_size > 1000


@pytest.mark.slow  # ~35 s: a compile of its own; tests/test_batched_receding.py agrees by default
def test_batched_backend_flies_the_cvxpy_rows(small, tmp_path):
    """receding_backend = "batched": the three receding strategies' samples agree with the
    cvxpy backend's (the reference) on the same winds: collided flags equal, path clearance to
    1e-4 m, fuel to 1e-4 N, the same node statuses; all in the solver columns."""
    names = ["receding_scp", "receding_scp_halfspace", "receding_scp_warc"]
    frames = {}
    for backend in ("cvxpy", "batched"):
        cfg = mc_config(strategies=names, receding_backend=backend, figure_samples=0)
        entry, summary, samples = run_section(small, tmp_path / backend, cfg)
        assert entry["receding"]["receding_scp_warc"]["backend"] == backend
        assert tuple(summary.columns) == (*SUMMARY_COLUMNS, *tracking.FLAG_COLUMNS)
        frames[backend] = samples
    a, b = frames["cvxpy"], frames["batched"]
    assert list(a["strategy"]) == list(b["strategy"]) and len(a) == 3 * 2 * N_REC
    np.testing.assert_array_equal(a["collided"], b["collided"])
    np.testing.assert_allclose(b["min_clearance_path"], a["min_clearance_path"], atol=1e-4)
    np.testing.assert_allclose(b["fuel"], a["fuel"], atol=1e-4)
    np.testing.assert_array_equal(a["flagged_nodes"], b["flagged_nodes"])


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(receding_samples=0), "montecarlo.receding_samples: must be >= 1"),
        (dict(receding_samples=9), r"montecarlo.receding_samples: must be <= samples \(8\)"),
        (dict(workers=-1), "montecarlo.workers: must be >= 0"),
        (dict(workers=1.5), "montecarlo.workers: expected an integer"),
        (dict(scheduler="localhost:8786"), "montecarlo.scheduler: expected a scheduler address"),
        (dict(scheduler=8786), "montecarlo.scheduler: expected a string"),
        (dict(strategies=["receding_mpc"]), "unknown strategy 'receding_mpc'"),
        (dict(receding_backend="gpu"), "montecarlo.receding_backend"),
        (dict(receding_wall_normal=[0.0, 0.0, 0.0]), "montecarlo.receding_wall_normal"),
    ],
)
def test_bad_settings(change, message):
    with pytest.raises(ConfigError, match=message) as err:
        mc_config(**change)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "scenario_change,scp_change,message",
    [
        (dict(thrust_max=15.0), {}, "scenario.thrust_max: the batched receding solver"),
        ({}, dict(obstacle_linearization="barrier"), "scp.obstacle_linearization: the batched"),
    ],
)
def test_what_the_batched_receding_solver_cannot_fly_is_refused_at_loading(
    paper, scenario_change, scp_change, message
):
    """Refused by the study's validation, in one line naming the field, before any work; the
    cvxpy backend takes the same study."""
    scenario = dataclasses.replace(paper.scenario, **scenario_change)
    scp = dataclasses.replace(paper.scp, **scp_change)
    with pytest.raises(ConfigError, match=message) as err:
        section.validate(mc_config(receding_backend="batched"), scenario, scp)
    assert "\n" not in str(err.value) and "receding_backend = 'cvxpy'" in str(err.value)
    section.validate(mc_config(receding_backend="cvxpy"), scenario, scp)
    section.validate(mc_config(strategies=["lqr"]), scenario, scp)


def test_settings_that_are_fine():
    # without receding_scp, receding_samples is not held against samples
    mc_config(strategies=["lqr"], receding_samples=5000)
    assert mc_config(scheduler="tcp://10.0.0.2:8786").scheduler == "tcp://10.0.0.2:8786"
    assert section.MonteCarloConfig().workers == 0  # one process per core
    with pytest.raises(ConfigError, match="--scheduler: expected a scheduler address"):
        RunOptions(scheduler="10.0.0.2")


def test_a_scheduler_or_workers_above_one_spread_every_strategy():
    lqr = dict(strategies=["lqr"])
    assert not section.spreads(mc_config(**lqr, workers=0), RunOptions())
    assert not section.spreads(mc_config(**lqr, workers=1), RunOptions())
    assert section.spreads(mc_config(**lqr, workers=2), RunOptions())
    assert section.spreads(mc_config(**lqr), RunOptions(scheduler="tcp://10.0.0.2:8786"))
    with section.prepare(mc_config(**lqr, workers=0), RunOptions()) as ex:
        assert ex is None  # nothing runs on an executor
    with section.prepare(mc_config(**lqr, workers=2), RunOptions()) as ex:
        assert isinstance(ex, LocalExecutor) and ex.n_workers == 2
    with section.prepare(mc_config(workers=0), RunOptions()) as ex:  # receding_scp, cvxpy
        assert isinstance(ex, LocalExecutor)


def test_bench_rows(small, pool):
    from jaxscp.bench import receding_bench_rows

    study, nominal = small
    w = winds(mc_config(), study.scenario, "bang_bang", 4)
    rows = receding_bench_rows(study.scenario, study.scp, nominal, w, S, {"pool_rate": pool}, 2)
    by_name = {r[0]: r for r in rows}
    assert set(by_name) == {
        "pool_rate",
        "cvxpy_one_at_a_time_receding_samples_per_s",
        "max_abs_diff_receding_scp_min_clearance",
    }
    name, value, unit, baseline, baseline_value, ratio = by_name["pool_rate"]
    assert unit == "samples/s" and baseline == "cvxpy_one_at_a_time"
    assert value > 0 and baseline_value > 0
    assert ratio == pytest.approx(value / baseline_value, rel=1e-12)
    assert by_name["cvxpy_one_at_a_time_receding_samples_per_s"][1] == baseline_value
    assert by_name["max_abs_diff_receding_scp_min_clearance"][1] == 0.0  # the same flights


def test_a_task_hands_its_warnings_back(small, monkeypatch):
    """Warnings raised while a task flies (a solver's accuracy note, say) travel back in its
    result and are raised in the process that runs the study, where they are counted; a
    worker never prints them."""
    import warnings

    study, nominal = small
    original = receding.fly_receding

    def noisy(*args):
        warnings.warn("Solution may be inaccurate.", UserWarning, stacklevel=1)
        return original(*args)

    monkeypatch.setattr(receding, "fly_receding", noisy)
    w = winds(mc_config(), study.scenario, "constant", 2)
    with LocalExecutor(1) as ex, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        receding.evaluate(ex, study.scenario, study.scp, nominal, {"constant": w}, S)
    messages = [str(c.message) for c in caught]
    assert messages.count("Solution may be inaccurate.") == 2  # once per flight


@pytest.mark.slow  # 27 s of cvxpy flights; the batched-vs-cvxpy agreement test stays
def test_receding_clearance_score_equals_the_cvxpy_flights(small):
    """The falsifier's black-box score of a receding variant (the batched solver) gives each
    wind's min path clearance as the cvxpy engine's closed loop flies it (1e-4 m)."""
    study, nominal = small
    scenario, cfg = study.scenario, mc_config()
    score = receding.clearance_score(scenario, study.scp, nominal, S, warc=True)
    engine = ScpEngine(scenario, study.scp)
    maps = substep_maps(scenario, S)
    for wind_class in ("constant", "bang_bang"):  # one wind per interval; S per interval
        w = winds(cfg, scenario, wind_class, 2)
        ref = [
            fly(RecedingScp(engine=engine, nominal=nominal, warc=True), scenario, wi, maps)
            .metrics(scenario)
            .min_clearance_path
            for wi in tracking.expand_wind(w, S)
        ]
        np.testing.assert_allclose(score(w), ref, atol=1e-4)


@pytest.mark.slow  # ~15 s: the batched solver compiled for the search's population
def test_batched_receding_rows_get_the_cross_entropy_worst(small, tmp_path):
    """With the batched backend a receding row's adversarial column is the cross-entropy
    search's worst flight, which the manifest reports beside random sampling."""
    cfg = mc_config(
        strategies=["receding_scp_warc"],
        receding_backend="batched",
        receding_falsify_population=4,
        receding_falsify_iterations=2,
    )
    entry, summary, _ = run_section(small, tmp_path, cfg)
    found = entry["receding"]["receding_scp_warc"]["adversarial"]
    assert found["search"]["flights"] == 8 == found["random_same_flights"]["flights"]
    rows = summary[summary["strategy"] == "receding_scp_warc"]
    assert tuple(rows["wind_class"]) == tuple(cfg.wind_classes)
    expected = found["search"]["min_clearance"]  # summary.csv holds 6 significant digits
    np.testing.assert_allclose(rows["adversarial_min_clearance"], expected, rtol=1e-5)
