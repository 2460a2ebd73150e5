import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import run_on_two_host_devices, section_context

from jaxscp.config import ConfigError, from_mapping
from jaxscp.dynamics import foh_map, zoh_map
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import adversarial, rollout, section
from jaxscp.simulate import propagate_interval, saturate, substep_maps
from jaxscp.wind import WindSpec, sample_wind

S = 10
_propagate = jax.jit(propagate_interval)
_saturate = jax.jit(saturate)
_fly = jax.jit(rollout.fly, static_argnames=("with_ratio", "record"))


@pytest.fixture(scope="module")
def setup(paper, nominal):
    sc = paper.scenario
    K = tracking_gains(sc, paper.lqr)
    src = rollout.PolicySource(scenario=sc, lqr_gains=K)
    return dict(
        scenario=sc,
        K=K,
        plant=rollout.make_plant(sc, S),
        ref=rollout.reference(sc, nominal.x, nominal.u),
        lqr=rollout.POLICIES["lqr"](src, jnp.float64),
        open_loop=rollout.POLICIES["open_loop"](src, jnp.float64),
        maps=substep_maps(sc, S),
    )


def python_loop(sc, maps, nominal, K, wind, eta0):
    """The strategies simulator's physics: propagate_interval driven node by node."""
    x_nom, u_nom = np.asarray(nominal.x), np.asarray(nominal.u)
    x = x_nom[0] + eta0
    states, us, ue = [], [], []
    for k in range(sc.n_intervals):
        du = -K[k] @ (x - x_nom[k])
        a, _ = _saturate(jnp.asarray(u_nom[k] + du), maps)
        b, _ = _saturate(jnp.asarray(u_nom[k + 1] + du), maps)
        w = np.repeat(wind[k], S // wind.shape[1], axis=0)
        st = np.asarray(_propagate(jnp.asarray(x), a, b, jnp.asarray(w), maps))
        x = st[-1]
        states.append(st)
        us.append(np.asarray(a))
        ue.append(np.asarray(b))
    return np.array(states), np.array(us), np.array(ue)


def lyapunov_funnel(sc, nominal, K, w_max, shrink=1.0):
    """A valid funnel for drift wind along y: LQR gains, the minimum-trace outer ellipsoid of
    the closed-loop image plus the disturbance set; Q_k (k >= 1) scaled by `shrink`."""
    step = zoh_map(sc)
    F = w_max * step.E[:, [1]]
    Q = [np.diag([0.05**2] * 6)]
    for k in range(sc.n_intervals):
        Acl = step.A - step.B @ K[k]
        M, D = Acl @ Q[-1] @ Acl.T, F @ F.T
        p = np.sqrt(np.trace(D) / np.trace(M))
        Q.append((1 + 1 / p) * M + (1 + p) * D)
    Q = np.array(Q)
    Q[1:] *= shrink
    K_ = sc.n_intervals + 1
    return rollout.Funnel(
        x_nom=np.asarray(nominal.x),
        u_nom=np.asarray(nominal.u),
        Q=Q,
        c=np.ones(K_),
        gains=-K,
        F=F,
        dt=sc.dt,
        alpha=1.0,
        lam=0.5,
        w_max=w_max,
        channel=sc.wind_channel,
        wind_class="varying",
    )


def test_plant_is_the_substep_map(paper):
    p = rollout.make_plant(paper.scenario, 4)
    m = foh_map(paper.scenario, tau=paper.scenario.dt / 4)
    assert float(p.pv) == pytest.approx(paper.scenario.dt / 4)
    assert float(p.pm) == m.B_minus[0, 0] and float(p.vp) == m.B_plus[3, 0]


def test_zero_wind_reproduces_nominal(setup, nominal):
    """No wind: the flight is the nominal's exact FOH propagation (its SCP defect ~1e-9)."""
    sc, n = setup["scenario"], 3
    wind = jnp.zeros((n, sc.n_intervals, 1, 3))
    eta = jnp.zeros((n, 6))
    for name in ("open_loop", "lqr"):
        m, rec = rollout.fly_batch(
            setup["plant"], setup["ref"], setup[name], wind, eta, record=True
        )
        nodes = np.asarray(rec["states"])[:, :, -1]
        np.testing.assert_allclose(nodes[0], np.asarray(nominal.x)[1:], atol=1e-6)
        u = np.asarray(nominal.u)
        np.testing.assert_allclose(np.asarray(rec["u_start"])[0], u[:-1], atol=1e-5)
        assert np.asarray(m.fuel)[0] == pytest.approx(
            np.sum(np.linalg.norm(u[:-1], axis=1)), abs=1e-4
        )
    m_ol, rec_ol = rollout.fly_batch(
        setup["plant"], setup["ref"], setup["open_loop"], wind, eta, record=True
    )
    # open loop: exactly the FOH map of the nominal controls, node by node
    A = foh_map(sc)
    x, xs = np.asarray(nominal.x)[0], []
    for k in range(sc.n_intervals):
        x = A.A @ x + A.B_minus @ u[k] + A.B_plus @ u[k + 1] + A.z
        xs.append(x)
    np.testing.assert_allclose(np.asarray(rec_ol["states"])[0, :, -1], np.array(xs), atol=1e-11)
    assert not bool(m_ol.saturated[0])


@pytest.mark.parametrize("wind_class", ["piecewise_interval", "piecewise_substep"])
def test_vmap_equals_single_sample(setup, wind_class):
    sc, plant, ref, pol = setup["scenario"], setup["plant"], setup["ref"], setup["lqr"]
    spec = WindSpec(w_max=1.0, axes=(0, 1), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(1), jnp.arange(6), wind_class, spec)
    eta = 0.1 * jax.random.normal(jax.random.key(2), (6, 6))
    batch = rollout.fly_batch(plant, ref, pol, wind, eta).to_numpy()
    for i in range(6):
        one = _fly(plant, ref, pol, wind[i], eta[i]).to_numpy()
        for k, v in one.items():
            np.testing.assert_allclose(batch[k][i], v, rtol=1e-13, atol=1e-13, err_msg=k)


@pytest.mark.parametrize("wind_class", ["piecewise_interval", "piecewise_substep"])
def test_plant_wind_axes_leave_out_only_zero_products(setup, wind_class):
    """A plant for y-wind flies y-winds exactly like the full plant, and ignores the wind's
    other components (the study's wind has none)."""
    sc, ref, pol = setup["scenario"], setup["ref"], setup["lqr"]
    y_only = rollout.make_plant(sc, S, (1,))
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(9), jnp.arange(4), wind_class, spec)
    eta = 0.1 * jax.random.normal(jax.random.key(10), (4, 6))
    full = rollout.fly_batch(setup["plant"], ref, pol, wind, eta).to_numpy()
    got = rollout.fly_batch(y_only, ref, pol, wind, eta).to_numpy()
    stray = wind.at[..., 0].set(0.7).at[..., 2].set(-0.4)
    ignored = rollout.fly_batch(y_only, ref, pol, stray, eta).to_numpy()
    for k in full:
        np.testing.assert_array_equal(got[k], full[k], err_msg=k)
        np.testing.assert_array_equal(ignored[k], full[k], err_msg=k)
    with pytest.raises(ValueError, match="wind_axes"):
        rollout.make_plant(sc, S, (3,))


def test_clearance_gradient_is_that_of_the_path_minimum(setup):
    """The one-pass sub-step minimum differentiates like jnp.min over the recorded path."""
    sc, plant, ref, pol = setup["scenario"], setup["plant"], setup["ref"], setup["lqr"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(7), jnp.arange(1), "piecewise_substep", spec)[0]
    eta = jnp.array([0.2, -0.1, 0.0, 0.1, 0.3, 0.0])
    centers, radii = jnp.asarray(sc.centers), jnp.asarray(sc.radii)

    def from_metrics(w):
        return rollout.fly(plant, ref, pol, w, eta).min_clearance_path

    def from_path(w):
        _, rec = rollout.fly(plant, ref, pol, w, eta, record=True)
        p = jnp.concatenate(
            [ref.x_nom[0, :3][None] + eta[:3], rec["states"][..., :3].reshape(-1, 3)]
        )
        return jnp.min(jnp.linalg.norm(p[:, None] - centers, axis=-1) - radii)

    assert float(from_metrics(wind)) == pytest.approx(float(from_path(wind)), abs=1e-12)
    g, g_ref = jax.grad(from_metrics)(wind), jax.grad(from_path)(wind)
    assert float(jnp.max(jnp.abs(g_ref))) > 1e-3  # the minimum moves with the wind
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-12)


def test_obstacles_are_compiled_in_but_not_stale(setup):
    """Obstacles are static: shrinking every radius by d recompiles and raises every
    clearance by exactly d."""
    sc, plant, ref, pol = setup["scenario"], setup["plant"], setup["ref"], setup["lqr"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(8), jnp.arange(5), "telegraph", spec)
    eta = jnp.zeros((5, 6))
    small = dataclasses.replace(ref, radii=tuple(r - 0.25 for r in ref.radii))
    a = rollout.fly_batch(plant, ref, pol, wind, eta)
    b = rollout.fly_batch(plant, small, pol, wind, eta)
    for k in ("min_clearance_path", "min_clearance_node"):
        np.testing.assert_allclose(getattr(b, k), getattr(a, k) + 0.25, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.fuel, a.fuel)


def test_figure_flights_share_one_shape_and_keep_the_physics(setup):
    """section._recorded: winds per interval flown at sub-step resolution give the same flights,
    and a flight padded into the shared batch shape is that flight alone."""
    sc, plant, ref, pol = setup["scenario"], setup["plant"], setup["ref"], setup["lqr"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(3), jnp.arange(4), "piecewise_interval", spec)
    eta = jnp.zeros((4, 6))
    direct, rec = rollout.fly_batch(plant, ref, pol, wind, eta, record=True)
    m, states = section._recorded(plant, ref, pol, wind, eta, 5)
    assert states.shape == (4, sc.n_intervals, S, 6)
    np.testing.assert_allclose(states, rec["states"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["min_clearance_path"], direct.min_clearance_path, atol=1e-12)
    extra = (np.full((sc.n_intervals, S, 3), [0.0, -1.0, 0.0]), 0.01 * np.ones(6))
    m, states = section._recorded(plant, ref, pol, extra[0][None], extra[1][None], 5)
    alone = _fly(plant, ref, pol, jnp.asarray(extra[0]), jnp.asarray(extra[1]))
    assert states.shape == (1, sc.n_intervals, S, 6)
    assert float(m["min_clearance_path"][0]) == pytest.approx(
        float(alone.min_clearance_path), abs=1e-12
    )


def test_rollout_equals_simulator_physics(setup, nominal):
    """The fast kernel flies the same wind exactly like propagate_interval node by node,
    including saturation (large initial deviations) and metrics from the path."""
    from jaxscp.metrics import flight_metrics

    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    spec = WindSpec(w_max=1.0, axes=(0, 1, 2), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    winds = sample_wind(jax.random.key(4), jnp.arange(3), "piecewise_substep", spec)
    etas = jnp.array([[0.0] * 6, [0.3, -0.2, 0.1, 0.2, 0.0, 0.0], [5.0, 4.0, 2.0, 8.0, -6.0, 4.0]])
    m, rec = rollout.fly_batch(plant, ref, setup["lqr"], winds, etas, record=True)
    for i in range(3):
        states, us, ue = python_loop(
            sc, setup["maps"], nominal, setup["K"], np.asarray(winds[i]), np.asarray(etas[i])
        )
        np.testing.assert_allclose(np.asarray(rec["states"][i]), states, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(np.asarray(rec["u_start"][i]), us, atol=1e-11)
        x = np.vstack([np.asarray(nominal.x)[0] + np.asarray(etas[i]), states[:, -1]])
        path = np.vstack([x[:1, :3], states[..., :3].reshape(-1, 3)])
        want = flight_metrics(
            jnp.asarray(x),
            jnp.asarray(us),
            jnp.asarray(ue),
            jnp.asarray(path),
            jnp.asarray(sc.centers),
            jnp.asarray(sc.radii),
            jnp.asarray(sc.x_final),
            sc.dt,
        ).to_dict()
        for k in (
            "fuel",
            "fuel_integral",
            "node_violation",
            "min_clearance_node",
            "min_clearance_path",
            "terminal_error",
            "max_thrust",
        ):
            assert float(getattr(m, k)[i]) == pytest.approx(want[k], rel=1e-10, abs=1e-10), k
    assert not bool(m.saturated[0]) and bool(m.saturated[2])


def test_rollout_equals_closed_loop_simulator(setup, nominal):
    from jaxscp.closed_loop import fly
    from jaxscp.strategies.feedback import Lqr, OpenLoop

    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(5), jnp.arange(2), "telegraph", spec)
    m = {
        name: rollout.fly_batch(plant, ref, setup[name], wind, jnp.zeros((2, 6)), record=True)
        for name in ("open_loop", "lqr")
    }
    strategies = dict(
        open_loop=OpenLoop(nominal=nominal), lqr=Lqr(nominal=nominal, gains=setup["K"])
    )
    for name, strategy in strategies.items():
        for i in range(2):
            flight = fly(strategy, sc, np.asarray(wind[i]), setup["maps"])
            np.testing.assert_allclose(
                np.asarray(m[name][1]["states"][i]).reshape(-1, 6), flight.path[1:], atol=1e-11
            )
            want = flight.metrics(sc).to_dict()
            got = m[name][0]
            for k in ("fuel", "min_clearance_path", "terminal_error", "max_thrust"):
                assert float(getattr(got, k)[i]) == pytest.approx(want[k], abs=1e-10), (name, k)


def test_float32_selectable(setup, paper, nominal):
    sc = setup["scenario"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(1), jnp.arange(8), "bang_bang", spec)
    m64 = rollout.fly_batch(setup["plant"], setup["ref"], setup["lqr"], wind, jnp.zeros((8, 6)))
    src = rollout.PolicySource(scenario=sc, lqr_gains=setup["K"])
    m32 = rollout.fly_batch(
        rollout.make_plant(sc, S),
        rollout.reference(sc, nominal.x, nominal.u, jnp.float32),
        rollout.POLICIES["lqr"](src, jnp.float32),
        wind.astype(jnp.float32),
        jnp.zeros((8, 6), jnp.float32),
    )
    assert m32.fuel.dtype == jnp.float32
    np.testing.assert_allclose(m32.min_clearance_path, m64.min_clearance_path, atol=1e-3)


def test_valid_funnel_holds_and_boundary_starts(setup, paper, nominal):
    sc = setup["scenario"]
    funnel = lyapunov_funnel(sc, nominal, setup["K"], 0.5)
    ref = rollout.reference(sc, funnel.x_nom, funnel.u_nom, funnel=funnel)
    policy = rollout.POLICIES["funnel"](
        rollout.PolicySource(scenario=sc, lqr_gains=setup["K"], funnel=funnel), jnp.float64
    )
    n = 1000
    spec = WindSpec(w_max=0.5, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    wind = sample_wind(jax.random.key(0), jnp.arange(n), "piecewise_substep", spec)
    eta = rollout.boundary_deviations(
        jax.random.key(1), jnp.arange(n), jnp.asarray(funnel.Q[0]), 1.0, 0.8
    )
    r0 = np.einsum("na,ab,nb->n", eta, np.linalg.inv(funnel.Q[0]), eta)
    assert np.all(r0 <= 1 + 1e-12) and 0.75 < np.mean(r0 > 1 - 1e-9) < 0.85
    m = rollout.fly_batch(setup["plant"], ref, policy, wind, eta, with_ratio=True)
    assert float(m.ratio_max.max()) <= 1 + 1e-9
    assert float(m.ratio_max_after_start.max()) < 1.0
    assert np.all((0 <= np.asarray(m.ratio_peak_node)) & (np.asarray(m.ratio_peak_node) <= 20))
    # a funnel shrunk to half its size is escaped by random samples
    small = lyapunov_funnel(sc, nominal, setup["K"], 0.5, shrink=0.5)
    ref_small = rollout.reference(sc, small.x_nom, small.u_nom, funnel=small)
    m = rollout.fly_batch(setup["plant"], ref_small, policy, wind, eta, with_ratio=True)
    assert float(m.ratio_max.max()) > 1.0


@pytest.mark.slow  # 21 s; the search's gradient and replay checks stay
def test_adversarial_beats_random_on_undersized_funnel(setup, paper, nominal):
    """A funnel shrunk so that random sampling rarely leaves it: gradient ascent does."""
    sc = setup["scenario"]
    funnel = lyapunov_funnel(sc, nominal, setup["K"], 0.5, shrink=0.9)
    ref = rollout.reference(sc, funnel.x_nom, funnel.u_nom, funnel=funnel)
    policy = rollout.POLICIES["funnel"](
        rollout.PolicySource(scenario=sc, lqr_gains=setup["K"], funnel=funnel), jnp.float64
    )
    spec = WindSpec(w_max=0.5, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    starts, steps = 8, 10
    worst = adversarial.search(
        setup["plant"], ref, policy, spec, jax.random.key(3), starts, steps, "ratio"
    )
    budget = 3 * worst.evaluations  # a gradient costs about three rollouts
    wind = sample_wind(jax.random.key(9), jnp.arange(budget), "piecewise_substep", spec)
    eta = rollout.boundary_deviations(
        jax.random.key(8), jnp.arange(budget), jnp.asarray(funnel.Q[0]), 1.0, 0.8
    )
    m = rollout.fly_batch(setup["plant"], ref, policy, wind, eta, with_ratio=True)
    random_worst = float(m.ratio_max_after_start.max())
    assert worst.ratio_max == worst.value > 1.0
    assert worst.ratio_max > random_worst
    # the worst case respects the bound and starts inside E_0
    assert np.linalg.norm(worst.wind, axis=-1).max() <= 0.5 * (1 + 1e-12)
    assert worst.eta0 @ np.linalg.inv(funnel.Q[0]) @ worst.eta0 <= 1 + 1e-9


@pytest.mark.slow  # 15 s; the wind-axes products and the gradient checks stay
def test_adversarial_ascent_stays_in_the_wind_axes(setup):
    """The ascent direction is the gradient within the study's wind axes: a plant that sees
    every axis and one that sees only y find the same worst open-loop flight."""
    sc, ref, pol = setup["scenario"], setup["ref"], setup["open_loop"]
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    found = [
        adversarial.search(plant, ref, pol, spec, jax.random.key(4), 4, 5, "penetration")
        for plant in (setup["plant"], rollout.make_plant(sc, S, (1,)))
    ]
    assert found[0].value == pytest.approx(found[1].value, rel=0, abs=1e-9)
    np.testing.assert_allclose(found[0].wind, found[1].wind, rtol=0, atol=1e-9)
    assert not np.any(found[0].wind[..., [0, 2]])


def mc_config(**kw):
    base = dict(
        strategies=["open_loop", "lqr"],
        wind_classes=["constant", "bang_bang"],
        samples=300,
        w_max=1.0,
        wind_axes="y",
        n_substeps=S,
        chunk_size=128,
        adversarial_starts=0,
        figure_samples=0,
    )
    base.update(kw)
    return from_mapping(section.MonteCarloConfig, base, "montecarlo")


def test_section_same_seed_bit_identical(paper, nominal, tmp_path):
    cfg = mc_config()
    entries = []
    for name in ("a", "b"):
        ctx = section_context(paper, nominal, tmp_path / name, samples_csv=True)
        entries.append(section.run(ctx, cfg))
    a, b = (tmp_path / n / "summary.csv" for n in ("a", "b"))
    assert a.read_bytes() == b.read_bytes()
    assert (tmp_path / "a" / "samples.csv").read_bytes() == (
        tmp_path / "b" / "samples.csv"
    ).read_bytes()
    import pandas as pd

    from jaxscp.montecarlo.stats import SUMMARY_COLUMNS

    frame = pd.read_csv(a)
    assert tuple(frame.columns) == SUMMARY_COLUMNS and len(frame) == 4
    assert set(frame["n"]) == {300}
    assert entries[0]["rollouts"] == 1200
    # a different seed gives a different table
    ctx = section_context(paper, nominal, tmp_path / "c")
    section.run(ctx, dataclasses.replace(cfg, seed=1))
    assert (tmp_path / "c" / "summary.csv").read_bytes() != a.read_bytes()
    assert not (tmp_path / "c" / "samples.csv").exists()


@pytest.mark.slow
def test_section_funnel_file(paper, nominal, tmp_path):
    """The funnel strategy from a funnel.npz, its check rows and adversarial columns."""
    import pandas as pd

    K = tracking_gains(paper.scenario, paper.lqr)
    funnel = lyapunov_funnel(paper.scenario, nominal, K, 0.5)
    path = tmp_path / "funnel.npz"
    rollout.funnel_to_npz(funnel, path)
    cfg = mc_config(
        strategies=["lqr", "funnel"],
        wind_classes=["piecewise_substep"],
        w_max=0.5,
        funnel_file=str(path),
        funnel_samples=256,
        adversarial_starts=4,
        adversarial_steps=3,
        figure_samples=3,
    )
    section.validate(cfg, paper.scenario)
    ctx = section_context(paper, nominal, tmp_path / "out")
    section.run(ctx, cfg)
    frame = pd.read_csv(tmp_path / "out" / "summary.csv")
    assert list(frame["strategy"]) == ["lqr", "funnel", "funnel_check"]
    check = frame.iloc[2]
    assert check["n"] == 256 and check["escapes"] == 0
    assert check["escape_cp95_two_sided_high"] < 0.02 and check["certificate_covers"]
    assert check["ratio_max"] <= 1 + 1e-9 and check["adversarial_ratio_max"] <= 1 + 1e-6
    assert np.isnan(frame.iloc[0]["escapes"]) and np.isfinite(
        frame.iloc[0]["adversarial_min_clearance"]
    )
    for f in (
        "flights_lqr.png",
        "flights_funnel.png",
        "min_clearance.png",
        "containment_ratio.png",
    ):
        assert (tmp_path / "out" / "figures" / f).stat().st_size > 1000


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(samples=0), "montecarlo.samples: must be >= 1"),
        (dict(w_max=-1.0), "montecarlo.w_max: must lie in"),
        (dict(w_max=float("nan")), "montecarlo.w_max: must be finite"),
        (dict(wind_classes=["hurricane"]), "unknown wind class 'hurricane'"),
        (dict(strategies=["lqr", "pid"]), "unknown strategy 'pid'"),
        (dict(wind_axes="yw"), "wind_axes"),
        (dict(funnel_samples=-5), "funnel_samples"),
    ],
)
def test_bad_config(change, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        mc_config(**change)


def test_funnel_file_must_match_scenario(paper, nominal, tmp_path):
    K = tracking_gains(paper.scenario, paper.lqr)
    funnel = lyapunov_funnel(paper.scenario, nominal, K, 0.5)
    bad = dataclasses.replace(funnel, Q=funnel.Q[:-1])
    rollout.funnel_to_npz(bad, tmp_path / "bad.npz")
    cfg = mc_config(strategies=["funnel"], funnel_file=str(tmp_path / "bad.npz"))
    with pytest.raises(ConfigError, match=r"montecarlo.funnel_file: Q has shape \(20, 6, 6\)"):
        section.validate(cfg, paper.scenario)
    rollout.funnel_to_npz(dataclasses.replace(funnel, channel="force"), tmp_path / "f.npz")
    with pytest.raises(ConfigError, match="channel"):
        section.validate(mc_config(funnel_file=str(tmp_path / "f.npz")), paper.scenario)
    with pytest.raises(ConfigError, match="cannot read"):
        section.validate(mc_config(funnel_file=str(tmp_path / "none.npz")), paper.scenario)
    ctx = section_context(paper, nominal, tmp_path / "out")
    with pytest.raises(ConfigError, match="'funnel' needs"):
        section.run(ctx, mc_config(strategies=["funnel"]))


SHARDED = """
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from pathlib import Path
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout
from jaxscp.study import load_study
from jaxscp.wind import WindSpec, sample_wind
assert len(jax.devices()) == 2
sc = load_study(Path("studies/paper.toml")).scenario
N = sc.n_intervals
x = np.linspace(sc.x_init, sc.x_final, N + 1)
u = np.tile(sc.hover_force, (N + 1, 1))
plant, ref = rollout.make_plant(sc, 4), rollout.reference(sc, x, u)
pol = rollout.LinearFeedback(gains=jnp.zeros((N, 3, 6)))
spec = WindSpec(w_max=1.0, n_intervals=N, n_substeps=4, dt=sc.dt)
def batch(idx):
    w = sample_wind(jax.random.key(0), jnp.asarray(idx), "piecewise_substep", spec)
    return w, jnp.zeros((len(idx), 6))
flights = {"ol": (ref, pol, False)}
m = rollout.evaluate(plant, flights, batch, 101, 25, exactness="sampled")["ol"]
wind, eta = batch(np.arange(101))
single = rollout.fly_batch(plant, ref, pol, wind, eta).to_numpy()
for k, v in single.items():
    np.testing.assert_allclose(m[k], v, rtol=1e-12, atol=1e-12, err_msg=k)
exact = rollout.exact_path_clearance(plant, ref, pol, wind, eta)
for exactness in ("verdicts", "all"):
    e = rollout.evaluate(plant, flights, batch, 101, 25, exactness=exactness)["ol"]
    np.testing.assert_array_equal(e["collided"], exact < 0)
    assert abs(e["min_clearance_path"].min() - exact.min()) < 1e-9
print("sharded ok")
"""


@pytest.mark.slow
def test_sharded_over_two_host_devices():
    assert "sharded ok" in run_on_two_host_devices(SHARDED)
