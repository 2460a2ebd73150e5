"""The public API: imports without side effects, the README's example, and the generic
controller path against the fast path and the host simulator."""

from __future__ import annotations

import dataclasses
import importlib
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxscp as js
from jaxscp.closed_loop import Command, fly
from jaxscp.montecarlo import rollout
from jaxscp.montecarlo.section import named_key
from jaxscp.simulate import substep_maps
from jaxscp.wind import WindSpec, sample_wind

README = Path(__file__).parent.parent / "README.md"


def test_import_loads_no_dependency():
    code = (
        "import sys, jaxscp; "
        "print(sorted(m for m in ('jax', 'numpy', 'cvxpy', 'pandas', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_export_comes_from_its_module():
    for name in js.__all__:
        module = importlib.import_module(js._EXPORTS[name])
        assert getattr(js, name) is getattr(module, name), name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        js.nope  # noqa: B018


@pytest.fixture(scope="module")
def example() -> dict:
    """The namespace after running the README's Python API example."""
    text = README.read_text()
    section = text[text.index("## Python API") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, "README.md (Python API)", "exec", dont_inherit=True), namespace)
    return namespace


def test_readme_example_summarises_both_controllers(example):
    summary = example["summary"]
    assert list(summary["strategy"]) == ["lqr", "pid"]
    assert (summary["n"] == 10_000).all() and (summary["wind_class"] == "piecewise_interval").all()
    frame = example["evaluation"].frame("pid", "piecewise_interval")
    assert len(frame) == 10_000 and frame["collided"].sum() == summary["collisions"].iloc[1]
    # the user's scenario, not the paper's: its two spheres are what the clearance is against
    assert len(example["scenario"].obstacles) == 2


@dataclasses.dataclass(frozen=True)
class GenericAffine(js.Controller):
    """The affine law written as a plain controller (not `js.Affine`: no fast path)."""

    K: object

    def step(self, k, x, memory, ref):
        du = -self.K[k] @ (x - ref.x_nom[k])
        return (ref.u_nom[k] + du, ref.u_nom[k + 1] + du), memory


def test_generic_path_equals_fast_path(example):
    scenario, nominal = example["scenario"], example["nominal"]
    lqr = js.Affine.lqr(scenario)
    out = js.evaluate(
        {"fast": lqr, "generic": GenericAffine(K=lqr.K)},
        scenario,
        nominal,
        wind=js.WindConfig(w_max=2.0, axes="xy"),
        wind_classes="piecewise_substep",
        n=256,
        chunk_size=256,
    )
    for per_class in out.samples.values():
        fast, generic = per_class["fast"], per_class["generic"]
        np.testing.assert_array_equal(fast["collided"], generic["collided"])
        for name in ("fuel", "fuel_integral", "min_clearance_path", "terminal_error"):
            np.testing.assert_allclose(generic[name], fast[name], rtol=1e-12, atol=1e-12)


def test_stateful_controller_matches_the_host_simulator(example):
    """The PID's vmapped flights against `closed_loop.fly` (numpy, sub-step by sub-step)."""
    scenario, nominal, pid = example["scenario"], example["nominal"], example["Pid"]()
    S, n, cls = 20, 4, "piecewise_interval"
    out = js.evaluate(
        {"pid": pid},
        scenario,
        nominal,
        wind=js.WindConfig(w_max=1.0, axes="y"),
        wind_classes=cls,
        n=n,
        exactness="sampled",
    )
    ref = rollout.reference(scenario, nominal.x, nominal.u)
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=0.4)
    winds = sample_wind(named_key(0, "wind", cls), jnp.arange(n), cls, spec)

    class Host:
        def initial_memory(self):
            return pid.init(jnp.asarray(scenario.x_init))

        def command(self, k, x, memory):
            (u0, u1), memory = pid.step(k, jnp.asarray(x), memory, ref)
            return Command(u_start=np.asarray(u0), u_end=np.asarray(u1)), memory

    maps = substep_maps(scenario, S)
    for i in range(n):
        wind = np.repeat(np.asarray(winds[i]), S, axis=1)  # (N, S, 3): held over each interval
        host = fly(Host(), scenario, wind, maps).metrics(scenario)
        for name in ("fuel", "fuel_integral", "min_clearance_path", "terminal_error"):
            got = out.samples[cls]["pid"][name][i]
            np.testing.assert_allclose(got, float(getattr(host, name)), rtol=1e-9, atol=1e-9)


def test_bad_arguments_are_named():
    scenario = js.preset("paper")
    nominal = js.Trajectory(x=np.zeros((3, 6)), u=np.zeros((3, 3)), t=np.arange(3.0))
    wind = js.WindConfig(w_max=1.0)
    with pytest.raises(js.ConfigError, match="controllers"):
        js.evaluate({}, scenario, nominal, wind=wind)
    with pytest.raises(js.ConfigError, match=r"controllers\['x'\]"):
        js.evaluate({"x": object()}, scenario, nominal, wind=wind)
    with pytest.raises(js.ConfigError, match="wind_classes"):
        js.evaluate(
            {"x": js.Affine.open_loop(scenario)}, scenario, nominal, wind=wind, wind_classes="gusty"
        )
    with pytest.raises(js.ConfigError, match="nominal: needs 21 nodes"):
        js.evaluate({"x": js.Affine.open_loop(scenario)}, scenario, nominal, wind=wind)
    assert jax.config.read("jax_enable_x64")  # the tests run in float64 (conftest)


def test_figure_limits_follow_the_scenario(example):
    from jaxscp.plotting import scene_limits

    paper, mine = js.preset("paper"), example["scenario"]
    assert scene_limits(paper, 0) == (-11.0, 11.0)  # start -10, goal 10, padded by 1 m
    # the README's scene: start -6, goal 6, spheres reaching -3 and 3.7 in x, 1.8 in y
    assert scene_limits(mine, 0, pad=0.0) == (-6.0, 6.0)
    assert scene_limits(mine, 1, pad=0.0) == pytest.approx((-1.5, 1.8))


def test_api_reproduces_the_montecarlo_study():
    """js.evaluate with the study's settings gives results/montecarlo/summary.csv's LQR and
    funnel rows (the same winds, the same kernels; the CSV holds 6 significant digits)."""
    import pandas as pd

    root = Path(__file__).parent.parent
    study = js.load_study(root / "studies" / "montecarlo.toml")
    nominal = js.plan(study.scenario, study.scp).raise_for_status().trajectory
    funnel = js.load_funnel(root / "results" / "montecarlo" / "funnel.npz", study.scenario)
    cls = "sinusoid"
    out = js.evaluate(
        {"lqr": js.Affine.lqr(study.scenario, study.lqr), "funnel": funnel},
        study.scenario,
        nominal,
        wind=study.wind,
        wind_classes=cls,
        n=10_000,
    )
    got = out.summary().set_index("strategy")
    table = pd.read_csv(root / "results" / "montecarlo" / "summary.csv")
    want = table[table["wind_class"] == cls].set_index("strategy")
    for name in ("lqr", "funnel"):
        assert got.loc[name, "collisions"] == want.loc[name, "collisions"]
        for column in ("fuel_mean", "fuel_p95", "min_clearance_min", "terminal_error_max"):
            assert got.loc[name, column] == pytest.approx(want.loc[name, column], rel=1e-5)
    assert got.loc["funnel", "escapes"] == want.loc["funnel", "escapes"]
    assert got.loc["funnel", "ratio_max"] == pytest.approx(
        want.loc["funnel", "ratio_max"], rel=1e-5
    )


def _pool_and_in_process(example, executor):
    """Two evaluations of the README's scenario, in process and through `executor`."""
    scenario, nominal = example["scenario"], example["nominal"]
    controllers = {"generic": GenericAffine(K=js.Affine.lqr(scenario).K)}
    kw = dict(wind=js.WindConfig(w_max=1.0, axes="y"), wind_classes="sinusoid", n=250)
    here = js.evaluate(controllers, scenario, nominal, chunk_size=100, **kw)
    there = js.evaluate(controllers, scenario, nominal, chunk_size=100, executor=executor, **kw)
    return here, there


def _assert_same(here, there):
    for wind_class, per_controller in here.samples.items():
        for name, metrics in per_controller.items():
            for key, values in metrics.items():
                np.testing.assert_array_equal(values, there.samples[wind_class][name][key])
    assert here.summary().equals(there.summary())


class PicklingExecutor:
    """Runs the tasks here, each task and result through pickle as to another process."""

    def map(self, fn, tasks, on_result=None):
        import pickle

        return [pickle.loads(pickle.dumps(fn(pickle.loads(pickle.dumps(t))))) for t in tasks]


def test_chunks_flown_elsewhere_give_the_same_evaluation(example):
    _assert_same(*_pool_and_in_process(example, PicklingExecutor()))


@pytest.mark.slow
def test_a_process_pool_flies_the_same_evaluation(example):
    from jaxscp.executor import LocalExecutor

    with LocalExecutor(2) as pool:  # chunks of 100 (the last padded) in two other processes
        _assert_same(*_pool_and_in_process(example, pool))


@pytest.mark.slow
def test_a_dask_cluster_flies_the_same_evaluation(example):
    distributed = pytest.importorskip("distributed")
    from jaxscp.executor import DaskExecutor

    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        with DaskExecutor(cluster.scheduler_address) as dask:
            _assert_same(*_pool_and_in_process(example, dask))


def test_one_flight_is_the_evaluated_one(example):
    """js.fly of sample 3 of a class: the metrics js.evaluate gives it, bit for bit, and a
    recorded path whose clearance is the metric's."""
    scenario, nominal, pid = example["scenario"], example["nominal"], example["Pid"]()
    cls, S = "sinusoid", 20
    out = js.evaluate(
        {"pid": pid},
        scenario,
        nominal,
        wind=js.WindConfig(w_max=1.0, axes="y"),
        wind_classes=cls,
        n=4,
        exactness="sampled",
    )
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=0.4)
    wind = np.asarray(sample_wind(named_key(0, "wind", cls), jnp.arange(4), cls, spec))[3]
    flight = js.fly(pid, scenario, nominal, wind, wind_axes="y")
    for name, value in flight.metrics.items():
        assert value == out.samples[cls]["pid"][name][3], name
    p = flight.x[:, :3]
    clearance = min(
        np.min(np.linalg.norm(p - s.center, axis=1)) - s.radius for s in scenario.obstacles
    )
    assert clearance == pytest.approx(flight.metrics["min_clearance_path"], abs=1e-12)
    assert flight.t[-1] == pytest.approx(scenario.t_final) and len(flight.t) == len(flight.x)
    with pytest.raises(js.ConfigError, match="wind: needs shape"):
        js.fly(pid, scenario, nominal, wind[:-1])


@dataclasses.dataclass(frozen=True)
class OneForce(js.Controller):
    def step(self, k, x, memory, ref):
        return ref.u_nom[k], memory


@dataclasses.dataclass(frozen=True)
class Growing(js.Controller):
    def init(self, x0):
        return jnp.zeros(1)

    def step(self, k, x, memory, ref):
        return (ref.u_nom[k], ref.u_nom[k + 1]), jnp.concatenate([memory, memory])


@dataclasses.dataclass(frozen=True)
class Broken(js.Controller):
    def step(self, k, x, memory, ref):
        return (x[:3] @ jnp.ones(4), ref.u_nom[k]), memory


@dataclasses.dataclass(frozen=True)
class Exploding(js.Controller):
    def step(self, k, x, memory, ref):
        du = jnp.full(3, jnp.nan) * (k == 7)
        return (ref.u_nom[k] + du, ref.u_nom[k + 1] + du), memory


@pytest.mark.parametrize(
    "controller, message",
    [
        (OneForce(), r"controllers\['bad'\]: step must return \(\(u_start"),
        (Growing(), r"controllers\['bad'\]: step must return its memory with init's shapes"),
        (Broken(), r"controllers\['bad'\]: init/step failed"),
        (Exploding(), r"bad: 16 of 16 flights have non-finite states"),
    ],
)
def test_a_faulty_controller_is_named(nominal, controller, message):
    scenario = js.preset("paper_planar")
    with pytest.raises(js.ConfigError, match=message):
        js.evaluate({"bad": controller}, scenario, nominal, wind=js.WindConfig(w_max=1.0), n=16)


def test_comparisons_pair_the_same_winds(example):
    import scipy.stats

    evaluation = example["evaluation"]
    row = evaluation.comparisons().iloc[0]
    lqr = evaluation.samples["piecewise_interval"]["lqr"]["collided"]
    pid = evaluation.samples["piecewise_interval"]["pid"]["collided"]
    assert (row["strategy_a"], row["strategy_b"]) == ("lqr", "pid")
    assert row["a_only"] == np.sum(lqr & ~pid) and row["b_only"] == np.sum(pid & ~lqr)
    discordant = int(row["a_only"] + row["b_only"])
    p = scipy.stats.binomtest(int(row["a_only"]), discordant, 0.5).pvalue
    assert row["mcnemar_exact_p"] == pytest.approx(p, rel=1e-9)


@pytest.fixture(scope="module")
def small_paper(paper):
    """The paper scenario on 6 intervals of 4/3 s (the same 8 s flight), and its nominal."""
    scenario = dataclasses.replace(paper.scenario, n_intervals=6, dt=8.0 / 6)
    nominal = js.plan(scenario, paper.scp).raise_for_status().trajectory
    return scenario, paper.scp, nominal


def _receding_evaluation(small_paper, backend, executor=None):
    scenario, scp, nominal = small_paper
    return js.evaluate(
        {
            "open_loop": js.Affine.open_loop(scenario),
            "warc": js.Receding(scp=scp, warc=True, backend=backend),
        },
        scenario,
        nominal,
        wind=js.WindConfig(w_max=1.0, axes="y"),
        wind_classes="piecewise_interval",
        n=3,
        n_substeps=5,
        exactness="sampled",
        executor=executor,
    )


def _host_flights(small_paper, strategy_of):
    """Metrics of closed_loop.fly(strategy) through samples 0..2 of the class, here."""
    scenario, scp, nominal = small_paper
    S, cls = 5, "piecewise_interval"
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=6, n_substeps=S, dt=scenario.dt)
    winds = sample_wind(named_key(0, "wind", cls), jnp.arange(3), cls, spec)
    maps = substep_maps(scenario, S)
    return [
        fly(strategy_of(), scenario, np.repeat(np.asarray(w), S, axis=1), maps).metrics(scenario)
        for w in winds
    ]


def test_receding_scp_flies_the_winds_every_controller_meets(small_paper):
    """`js.Receding` (WARC through cvxpy) in `js.evaluate`: its rows are `RecedingScp` flown by
    the host closed loop through the very winds the open loop meets on the fast path (whose
    rows are that closed loop's too); the summary gains the solver columns, empty for the
    open loop."""
    from jaxscp.scp import ScpEngine
    from jaxscp.strategies.feedback import OpenLoop
    from jaxscp.strategies.replanning import RecedingScp

    scenario, scp, nominal = small_paper
    out = _receding_evaluation(small_paper, "cvxpy")
    open_loop = _host_flights(small_paper, lambda: OpenLoop(nominal=nominal))
    warc = _host_flights(
        small_paper,
        lambda: RecedingScp(engine=ScpEngine(scenario, scp), nominal=nominal, warc=True),
    )
    for name, host in (("open_loop", open_loop), ("warc", warc)):
        frame = out.frame(name, "piecewise_interval")
        for i, ref in enumerate(host):
            for k in ("fuel", "fuel_integral", "min_clearance_path", "terminal_error"):
                assert frame[k][i] == pytest.approx(float(getattr(ref, k)), abs=1e-9), (name, k)
    summary = out.summary()
    assert list(summary["strategy"]) == ["open_loop", "warc"]
    assert summary["solver_flagged"].isna().tolist() == [True, False]
    assert summary["solver_flagged"][1] == 0  # every re-solve converged


@pytest.mark.slow  # the batched solver agrees with cvxpy node by node in
# test_batched_receding.py; this is the same route through js.evaluate
def test_receding_scp_batched_equals_cvxpy_through_evaluate(small_paper):
    """The batched rows against the cvxpy ones, and the same batch flown on a 2-process pool
    equal to the in-process one bit for bit."""
    from jaxscp.executor import LocalExecutor

    cvxpy = _receding_evaluation(small_paper, "cvxpy").frame("warc", "piecewise_interval")
    batched = _receding_evaluation(small_paper, "batched").frame("warc", "piecewise_interval")
    clearance = batched["min_clearance_path"], cvxpy["min_clearance_path"]
    np.testing.assert_allclose(*clearance, atol=1e-4)
    np.testing.assert_array_equal(batched["collided"], cvxpy["collided"])
    with LocalExecutor(2) as pool:
        pooled = _receding_evaluation(small_paper, "batched", pool)
    pd_testing = pytest.importorskip("pandas.testing")
    pd_testing.assert_frame_equal(pooled.frame("warc", "piecewise_interval"), batched)


def test_receding_scp_it_cannot_fly_is_named(small_paper):
    scenario, scp, nominal = small_paper
    with pytest.raises(js.ConfigError, match="backend: must be one of batched, cvxpy"):
        js.Receding(backend="gpu")
    barrier = dataclasses.replace(scp, obstacle_linearization="barrier")
    with pytest.raises(js.ConfigError, match=r"controllers\['w'\]: scp.obstacle_linearization"):
        js.evaluate(
            {"w": js.Receding(scp=barrier)},
            scenario,
            nominal,
            wind=js.WindConfig(w_max=1.0, axes="y"),
            n=2,
        )
