"""Aerodynamic drag as a wind channel: v' = u/m + g - (c/m)(v - w)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jaxscp as js
from jaxscp.closed_loop import fly
from jaxscp.dynamics import foh_map, foh_map_numerical
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo.section import named_key
from jaxscp.simulate import substep_maps
from jaxscp.strategies.feedback import Lqr
from jaxscp.wind import WindSpec, sample_wind

ROOT = Path(__file__).parent.parent
PLANAR = dict(
    x_min=(-10.0, -10.0, 0.0, -50.0, -50.0, 0.0), x_max=(10.0, 10.0, 0.0, 50.0, 50.0, 0.0)
)


def drag_scenario(c: float) -> js.Scenario:
    return dataclasses.replace(js.preset("paper"), wind_channel="drag", drag=c, **PLANAR)


@pytest.fixture(scope="module")
def damped():
    scenario = drag_scenario(0.5)
    return scenario, js.plan(scenario).raise_for_status().trajectory


def test_map_is_exact():
    """Van Loan's maps against DOP853 and against the closed form of one axis."""
    scenario = drag_scenario(0.8)
    exact, numerical = foh_map(scenario), foh_map_numerical(scenario)
    for name in ("A", "B_minus", "B_plus", "z", "E"):
        np.testing.assert_allclose(getattr(exact, name), getattr(numerical, name), atol=1e-12)
    a, dt = 0.8, scenario.dt  # c/m (1/s), s
    decay = np.exp(-a * dt)
    assert exact.A[4, 4] == pytest.approx(decay, rel=1e-14)
    assert exact.A[1, 4] == pytest.approx((1 - decay) / a, rel=1e-14)
    assert exact.E[4, 1] == pytest.approx(1 - decay, rel=1e-13)  # v -> w under a held wind
    assert exact.E[1, 1] == pytest.approx(dt - (1 - decay) / a, rel=1e-12)


def test_bad_drag_is_named():
    with pytest.raises(js.ConfigError, match="drag: must be >= 0"):
        drag_scenario(-1.0)
    with pytest.raises(js.ConfigError, match="needs wind_channel = 'drag'"):
        dataclasses.replace(js.preset("paper"), drag=0.5)


def test_no_drag_means_no_wind(nominal):
    """c = 0: the wind has no way in; every flight is the calm one."""
    scenario = drag_scenario(0.0)
    out = js.evaluate(
        {"open_loop": js.Affine.open_loop(scenario)},
        scenario,
        nominal,
        wind=js.WindConfig(w_max=3.0, axes="xy"),
        wind_classes="piecewise_substep",
        n=64,
    )
    m = out.samples["piecewise_substep"]["open_loop"]
    assert np.ptp(m["fuel"]) == 0 and np.ptp(m["min_clearance_path"]) == 0
    assert np.max(m["terminal_error"]) < 1e-9


def test_vmapped_flights_equal_the_host_simulator(damped):
    scenario, nominal = damped
    S, n, cls = 20, 3, "piecewise_substep"
    out = js.evaluate(
        {"lqr": js.Affine.lqr(scenario)},
        scenario,
        nominal,
        wind=js.WindConfig(w_max=2.0, axes="y"),
        wind_classes=cls,
        n=n,
        exactness="sampled",
    )
    spec = WindSpec(w_max=2.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=0.4)
    winds = np.asarray(sample_wind(named_key(0, "wind", cls), jnp.arange(n), cls, spec))
    host = Lqr(nominal=nominal, gains=tracking_gains(scenario, js.LqrConfig()))
    maps = substep_maps(scenario, S)
    for i in range(n):
        flight = fly(host, scenario, winds[i], maps).metrics(scenario)
        for name in ("fuel", "fuel_integral", "min_clearance_path", "terminal_error"):
            got = out.samples[cls]["lqr"][name][i]
            np.testing.assert_allclose(got, float(getattr(flight, name)), rtol=1e-9, atol=1e-9)


def test_exact_verdicts_under_drag(damped):
    """The default exactness flies under drag: its verdicts are those of exactness "all" (every
    flight's continuous path minimised), they catch every sampled collision, and the exact
    minimum clearance lies at or below the sampled one."""
    scenario, nominal = damped
    runs = {
        exactness: js.evaluate(
            {"lqr": js.Affine.lqr(scenario)},
            scenario,
            nominal,
            wind=js.WindConfig(w_max=2.0, axes="y"),
            wind_classes="piecewise_substep",
            n=96,
            exactness=exactness,
        ).samples["piecewise_substep"]["lqr"]
        for exactness in ("sampled", "verdicts", "all")
    }
    sampled, verdicts, every = runs["sampled"], runs["verdicts"], runs["all"]
    np.testing.assert_array_equal(verdicts["collided"], every["collided"])
    assert np.all(verdicts["collided"] >= sampled["collided"]) and every["collided"].any()
    assert np.all(every["min_clearance_path"] <= sampled["min_clearance_path"] + 1e-12)
    assert verdicts["min_clearance_path"].min() == pytest.approx(
        every["min_clearance_path"].min(), abs=1e-9
    )


def test_pillar_clearance_under_drag_against_dense_points(damped):
    """A pillar beside a drag flight's path: the exact clearance (branch and bound on the
    damped path) against the pillar's signed distance at 1,000 points per sub-step of the Van
    Loan maps, within that grid's own bound V dt_grid / 2 (sd is 1-Lipschitz), and never above
    it; and the kernel's certified lower bound below it."""
    from jaxscp.montecarlo import rollout
    from jaxscp.obstacles import Cylinder

    scenario, nominal = damped
    S, points = 20, 1000
    plant = rollout.make_plant(scenario, S, (1,))
    K = tracking_gains(scenario, js.LqrConfig())
    src = rollout.PolicySource(scenario=scenario, lqr_gains=K)
    policy = rollout.POLICIES["lqr"](src, jnp.float64)
    spec = WindSpec(w_max=2.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=0.4)
    wind = sample_wind(named_key(1, "wind"), jnp.arange(1), "sinusoid", spec)
    eta0 = jnp.zeros((1, 6))
    ref = rollout.reference(scenario, nominal.x, nominal.u)
    _, rec = rollout.fly_batch(plant, ref, policy, wind, eta0, record=True)
    states = np.asarray(rec["states"])[0]  # (N, S, 6)
    mid = states[8, 10, :2] + np.array([0.0, 0.6])  # a pillar 0.6 m off the path, radius 0.5
    pillar = Cylinder(center=tuple(float(c) for c in mid), radius=0.5)
    one = dataclasses.replace(ref, centers=(), radii=(), cylinders=(pillar,))
    got = float(rollout.exact_path_clearance(plant, one, policy, wind, eta0)[0])

    h = scenario.dt / S
    taus = h * np.arange(1, points + 1) / points
    maps = [foh_map(scenario, tau=t, ramp=h) for t in taus]
    starts = np.concatenate([(np.asarray(nominal.x[0]))[None], states.reshape(-1, 6)[:-1]])
    us, ue = np.asarray(rec["u_start"])[0], np.asarray(rec["u_end"])[0]
    frac = np.arange(S + 1) / S
    ramp = us[:, None] + (ue - us)[:, None] * frac[:, None]  # (N, S + 1, 3)
    ua, ub = ramp[:, :-1].reshape(-1, 3), ramp[:, 1:].reshape(-1, 3)
    w = np.repeat(np.asarray(wind)[0], S // wind.shape[2], axis=1).reshape(-1, 3)
    w[:, [0, 2]] = 0.0
    p = np.stack(
        [
            starts @ m.A[:3].T
            + ua @ m.B_minus[:3].T
            + ub @ m.B_plus[:3].T
            + w @ m.E[:3].T
            + m.z[:3]
            for m in maps
        ]
    )  # (points, N S, 3)
    dense = float(
        np.min(pillar.signed_distance(np.concatenate([starts[:1, :3], p.reshape(-1, 3)])))
    )
    speed = np.max(np.linalg.norm(np.diff(p, axis=0), axis=-1)) / (h / points)
    assert got <= dense + 1e-9 and dense - got <= speed * h / points / 2.0 + 1e-9
    assert dense < 0.2  # the pillar is near the path
    _, lower = rollout.fly_batch_bounded(plant, one, policy, wind, eta0)
    assert float(lower[0]) <= got


def test_the_drag_funnel_holds_under_its_winds():
    """results/paper_drag's certificate (zoh wind, ||w|| <= 2 m/s) against sampled flights of
    the classes it covers: no escape, no collision."""
    study = js.load_study(ROOT / "studies" / "paper_drag.toml")
    funnel = js.load_funnel(ROOT / "results" / "paper_drag" / "funnel.npz", study.scenario)
    assert funnel.channel == "drag" and funnel.w_max == pytest.approx(2.0)
    out = js.evaluate(
        {"funnel": funnel},
        study.scenario,
        js.Trajectory(x=funnel.x_nom, u=funnel.u_nom, t=study.scenario.times()),
        wind=study.wind,
        wind_classes=("constant", "piecewise_interval"),
        n=2000,
        exactness="sampled",
    )
    summary = out.summary()
    assert (summary["escapes"] == 0).all() and (summary["collisions"] == 0).all()
    assert (summary["ratio_max"] <= 1.0).all()
