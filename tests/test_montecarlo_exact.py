"""Continuous-time path clearance of the Monte Carlo kernel (`jaxscp.montecarlo.exact`) against
an independent dense check: numpy flights through the Van Loan maps of `jaxscp.dynamics`, the
path sampled at 200 points per sub-step (4,000 per interval)."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxscp as js
from jaxscp.dynamics import foh_map
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import exact, rollout
from jaxscp.scp import ScpEngine
from jaxscp.study import load_study, nominal_segment
from jaxscp.wind import WindSpec, sample_wind

S = 20  # the studies' sub-steps per interval
DENSE = 200  # dense points per sub-step: 4,000 per interval


def dense_check(sc, x_nom, u_nom, gains, wind, eta0, centers, radii, points=DENSE):
    """Per flight (n,): the minimum clearance over `points` points per sub-step (its end
    included) and a bound on how far that lies above the continuous minimum.

    The flights are flown node by node in numpy with u = u_nom + G (x - x_nom) saturated as
    `jaxscp.simulate.saturate`, each sub-step by the exact FOH map of `jaxscp.dynamics`, the
    points inside a sub-step by that map over a part of it. Only sub-steps that can hold the
    minimum get the points: clearance is 1-Lipschitz in position, so inside a sub-step it is at
    least the smaller end clearance less V h / 2 (V bounds |p'| there); the others cannot go
    below the flight's smallest end clearance.

    The bound, per sphere: a point lies within e = h / (2 points) of the minimum's time t*,
    the path is smooth inside a sub-step and a minimum at a sub-step end is a point itself, so
    the sampled minimum distance d to the centre is at most sup|d''| e^2 / 2 above the
    continuous one, with d'' <= |p'|^2 / d + |p''| (V, A: the flight's largest |p'|, |p''|;
    d >= d_sampled - V e near t*); and, smooth where d is not (through the centre), D = d^2 has
    D'' = 2 |p'|^2 + 2 (p - c) . p'' <= 2 (V^2 + d A), so d >= sqrt(d_sampled^2 - (V^2 + d A)
    e^2). The smaller of the two, the largest over the spheres."""
    x_nom, u_nom, gains = (np.asarray(a, float) for a in (x_nom, u_nom, gains))
    wind, eta0 = np.asarray(wind, float), np.asarray(eta0, float)
    n, N, P, _ = wind.shape
    h = sc.dt / S
    step = foh_map(sc, tau=h)
    lo, hi = np.asarray(sc.u_min, float), np.asarray(sc.u_max, float)
    tmax = np.inf if sc.thrust_max is None else sc.thrust_max
    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    inv_mass, g = 1.0 / sc.mass, np.asarray(sc.gravity, float)
    rate = sc.drag / sc.mass  # drag: v' = u / m + g + rate (w - v)
    drift, force = sc.wind_channel == "drift", sc.wind_channel == "force"

    def saturate(u):
        u = np.clip(u, lo, hi)
        norm = np.linalg.norm(u, axis=-1, keepdims=True)
        return u * np.minimum(1.0, tmax / np.maximum(norm, 1e-300))

    def distances(p):  # p (..., 3) -> distance to every centre (..., J)
        return np.linalg.norm(p[..., None, :] - centers, axis=-1)

    # the flights, sub-step by sub-step: starts, ramps, winds, end distances, path bounds
    x = x_nom[0] + eta0
    start_d = distances(x[:, :3])
    subs = {
        k: np.zeros((n, N, S) + shape)
        for k, shape in (("x", (6,)), ("ua", (3,)), ("ub", (3,)), ("w", (3,)))
    }
    ends = np.zeros((n, N, S, len(radii)))
    speed, accel = np.zeros((n, N, S)), np.zeros((n, N, S))
    for k in range(N):
        du = (x - x_nom[k]) @ gains[k].T
        us, ue = saturate(u_nom[k] + du), saturate(u_nom[k + 1] + du)
        for j in range(S):
            ua, ub = us + (ue - us) * j / S, us + (ue - us) * (j + 1) / S
            w = wind[:, k, j * P // S]
            x_next = x @ step.A.T + ua @ step.B_minus.T + ub @ step.B_plus.T + step.z
            x_next = x_next + w @ step.E.T
            a = np.maximum(*(np.linalg.norm(u * inv_mass + g, axis=-1) for u in (ua, ub)))
            a = a + np.linalg.norm(w, axis=-1) * (1.0 if force else rate)
            v_start, v_end = (np.linalg.norm(y[:, 3:], axis=-1) for y in (x, x_next))
            # |v'| <= a + rate |v| inside the sub-step: |v(t)| <= |v_start| + a t and
            # <= e^{rate (h - t)} (|v_end| + a (h - t)); the drift wind adds to p'
            v = np.maximum(v_start + a * h / 2.0, np.exp(rate * h / 2.0) * (v_end + a * h / 2.0))
            speed[:, k, j] = v + (np.linalg.norm(w, axis=-1) if drift else 0.0)
            accel[:, k, j] = a + rate * v
            for name, value in (("x", x), ("ua", ua), ("ub", ub), ("w", w)):
                subs[name][:, k, j] = value
            ends[:, k, j] = distances(x_next[:, :3])
            x = x_next
    clear_end = np.min(ends - radii, axis=-1)  # (n, N, S)
    clear_start = np.concatenate(
        [np.min(start_d - radii, axis=-1)[:, None], clear_end.reshape(n, -1)[:, :-1]], axis=1
    ).reshape(n, N, S)
    best_end = np.minimum(np.min(start_d - radii, axis=-1), clear_end.reshape(n, -1).min(axis=1))
    floor = np.minimum(clear_start, clear_end) - speed * h / 2.0  # Lipschitz bound in each
    flight, kk, jj = np.nonzero(floor <= best_end[:, None, None])

    # the points inside the candidate sub-steps
    taus = h * np.arange(1, points + 1) / points
    parts = [foh_map(sc, tau=t, ramp=h) for t in taus]
    rows = {
        name: np.stack([getattr(m, name)[:3] for m in parts])  # (points, 3, .)
        for name in ("A", "B_minus", "B_plus", "E")
    }
    z = np.stack([m.z[:3] for m in parts])
    best = np.minimum(start_d, ends.min(axis=(1, 2)))  # (n, J) nearest distance per sphere
    pick = {name: a[flight, kk, jj] for name, a in subs.items()}
    p = (
        np.einsum("mab,cb->cma", rows["A"], pick["x"])
        + np.einsum("mab,cb->cma", rows["B_minus"], pick["ua"])
        + np.einsum("mab,cb->cma", rows["B_plus"], pick["ub"])
        + np.einsum("mab,cb->cma", rows["E"], pick["w"])
        + z
    )  # (candidates, points, 3)
    np.minimum.at(best, flight, distances(p).min(axis=1))
    e = h / points / 2.0
    V, A = speed.max(axis=(1, 2))[:, None], accel.max(axis=(1, 2))[:, None]
    near = best - V * e
    smooth = np.where(near > 0, (V**2 / np.maximum(near, 1e-300) + A) * e**2 / 2.0, np.inf)
    squared = best - np.sqrt(np.maximum(best**2 - (V**2 + (best + V * e) * A) * e**2, 0.0))
    resolution = np.minimum(smooth, squared).max(axis=1)
    return np.min(best - radii, axis=1), resolution


@pytest.fixture(scope="module")
def setup(paper, nominal):
    sc = paper.scenario
    K = tracking_gains(sc, paper.lqr)
    src = rollout.PolicySource(scenario=sc, lqr_gains=K)
    return dict(
        scenario=sc,
        K=K,
        plant=rollout.make_plant(sc, S, (1,)),
        ref=rollout.reference(sc, nominal.x, nominal.u),
        policies={name: rollout.POLICIES[name](src, jnp.float64) for name in ("open_loop", "lqr")},
    )


def _winds(sc, wind_class, n, key, w_max=1.0):
    spec = WindSpec(w_max=w_max, axes=(1,), n_intervals=sc.n_intervals, n_substeps=S, dt=sc.dt)
    return sample_wind(jax.random.key(key), jnp.arange(n), wind_class, spec)


def _evaluate(plant, ref, policy, wind, eta0, exactness, with_ratio=False):
    def batch(idx):
        return wind[idx[0] : idx[-1] + 1], eta0[idx[0] : idx[-1] + 1]

    flights = {"s": (ref, policy, with_ratio)}
    return rollout.evaluate(plant, flights, batch, len(wind), 4096, exactness=exactness)["s"]


def _gains(name, K):
    return np.zeros_like(K) if name == "open_loop" else -K


CASES = [  # (strategy, wind class): classes held over intervals and over sub-steps
    ("lqr", "piecewise_interval"),
    ("lqr", "piecewise_substep"),
    ("lqr", "sinusoid"),
    ("open_loop", "bang_bang"),
    ("open_loop", "telegraph"),
    ("open_loop", "one_minus_cos"),
]
SLOW_CASES = [(*case, 2000) for case in CASES + [("lqr", "constant"), ("open_loop", "constant")]]


def _agree_with_dense(plant, ref, policy, wind, eta0, dense, resolution):
    """Exactness "all": each flight's clearance within its own dense-check resolution below the
    dense minimum, never above, the same verdicts; "verdicts": the same verdicts and the
    minimum over the flights at or below the dense one by at most the resolution of the flight
    holding it. Returns both evaluations."""
    every = _evaluate(plant, ref, policy, wind, eta0, "all")
    gap = dense - every["min_clearance_path"]
    assert gap.min() >= -1e-10 and np.all(gap <= resolution + 1e-10), (gap.min(), gap.max())
    np.testing.assert_array_equal(every["collided"], dense < 0)
    verdicts = _evaluate(plant, ref, policy, wind, eta0, "verdicts")
    np.testing.assert_array_equal(verdicts["collided"], dense < 0)
    below = dense.min() - verdicts["min_clearance_path"].min()
    assert -1e-10 <= below <= resolution[np.argmin(every["min_clearance_path"])] + 1e-10
    return every, verdicts


@pytest.mark.parametrize(  # lqr under interval-held wind: 2,000 flights under -m slow
    "strategy,wind_class,n",
    [(*case, 512) for case in CASES if case != ("lqr", "piecewise_interval")],
)
def test_exact_clearance_matches_the_dense_check(setup, nominal, strategy, wind_class, n):
    """Every flight, exactness "all": the kernel's clearance lies within the dense check's own
    resolution bound below the dense minimum and never above it, the verdicts agree; "verdicts"
    gives the same verdicts, the same minimum over the flights, and for every other flight an
    upper bound within its certified dip bound of the dense minimum."""
    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    policy = setup["policies"][strategy]
    wind = _winds(sc, wind_class, n, 11)
    eta0 = jnp.zeros((n, 6))
    dense, resolution = dense_check(
        sc, nominal.x, nominal.u, _gains(strategy, setup["K"]), wind, eta0, sc.centers, sc.radii
    )
    # the check resolves the minimum to 1e-6 m or better (mostly ~1e-7), except for the few
    # flights passing within millimetres of a sphere's centre, where the distance has a kink
    # and the bound is of first order: each flight is held to its own bound
    assert np.quantile(resolution, 0.98) < 1e-6
    every, verdicts = _agree_with_dense(plant, ref, policy, wind, eta0, dense, resolution)
    _, lower = rollout.fly_batch_bounded(plant, ref, policy, wind, eta0)
    sampled = rollout.fly_batch(plant, ref, policy, wind, eta0).min_clearance_path
    dip = np.asarray(sampled) - np.asarray(lower)  # the certified most the path dips below
    above = verdicts["min_clearance_path"] - dense
    assert above.min() >= -resolution.max() - 1e-10 and np.all(above <= dip + 1e-10)
    assert np.all(np.asarray(lower) <= dense + 1e-10)  # the bound is a lower bound


@pytest.mark.slow
@pytest.mark.parametrize("strategy,wind_class,n", SLOW_CASES)
def test_exact_clearance_matches_the_dense_check_many(setup, nominal, strategy, wind_class, n):
    """The same on 2,000 flights per case."""
    test_exact_clearance_matches_the_dense_check(setup, nominal, strategy, wind_class, n)


def test_force_wind_matches_the_dense_check(nominal):
    """The force channel (wind in p''): exact kernel and host re-examination against the
    dense check."""
    study = load_study(Path(__file__).parent.parent / "studies" / "paper_force.toml")
    sc = study.scenario
    K = tracking_gains(sc, study.lqr)
    plant = rollout.make_plant(sc, S, (1,))
    ref = rollout.reference(sc, nominal.x, nominal.u)
    policy = rollout.POLICIES["lqr"](rollout.PolicySource(scenario=sc, lqr_gains=K), jnp.float64)
    n = 200
    wind = _winds(sc, "sinusoid", n, 5, w_max=2.0)
    eta0 = 0.05 * jax.random.normal(jax.random.key(6), (n, 6)).at[:, [2, 5]].set(0.0)
    dense, resolution = dense_check(sc, nominal.x, nominal.u, -K, wind, eta0, sc.centers, sc.radii)
    got = rollout.exact_path_clearance(plant, ref, policy, wind, eta0)
    gap = dense - got
    assert gap.min() >= -1e-10 and np.all(gap <= resolution + 1e-10)

    def recorded(w, e):
        return rollout.fly_batch(plant, ref, policy, w, e, record=True)

    host = exact.reexamine(plant, ref, np.asarray(wind[:16]), np.asarray(eta0[:16]), recorded)
    assert np.all(dense[:16] - host >= -1e-10) and np.all(dense[:16] - host <= resolution[:16])


def test_funnel_check_flights_match_the_dense_check(setup, nominal):
    """Flights with containment ratios and initial deviations (the funnel check's path)."""
    sc, plant = setup["scenario"], setup["plant"]
    K = setup["K"]
    Kn = sc.n_intervals + 1
    funnel = rollout.Funnel(
        x_nom=np.asarray(nominal.x),
        u_nom=np.asarray(nominal.u),
        Q=np.tile(np.eye(6) * 0.04, (Kn, 1, 1)),
        c=np.ones(Kn),
        gains=-K,
        F=np.zeros((6, 1)),
        dt=sc.dt,
        alpha=1.0,
        lam=0.5,
        w_max=0.5,
        channel=sc.wind_channel,
        wind_class="varying",
    )
    ref = rollout.reference(sc, funnel.x_nom, funnel.u_nom, funnel=funnel)
    src = rollout.PolicySource(scenario=sc, lqr_gains=K, funnel=funnel)
    policy = rollout.POLICIES["funnel"](src, jnp.float64)
    n = 256
    wind = _winds(sc, "piecewise_substep", n, 8, w_max=0.5)
    eta0 = rollout.boundary_deviations(
        jax.random.key(9), jnp.arange(n), jnp.asarray(funnel.Q[0]), 1.0, 0.8
    )
    dense, resolution = dense_check(sc, nominal.x, nominal.u, -K, wind, eta0, sc.centers, sc.radii)
    every = _evaluate(plant, ref, policy, wind, eta0, "all", with_ratio=True)
    gap = dense - every["min_clearance_path"]
    assert gap.min() >= -1e-10 and np.all(gap <= resolution + 1e-10)
    verdicts = _evaluate(plant, ref, policy, wind, eta0, "verdicts", with_ratio=True)
    np.testing.assert_array_equal(verdicts["collided"], dense < 0)
    sampled = rollout.fly_batch(plant, ref, policy, wind, eta0, True).to_numpy()
    for k in ("ratio_max", "fuel", "terminal_error"):  # the rest of the metrics: unchanged
        np.testing.assert_allclose(verdicts[k], sampled[k], rtol=1e-12, atol=1e-12, err_msg=k)


def _grazing_case(setup):
    """An open-loop flight through constant wind past one sphere whose radius lies between the
    flight's continuous and its sampled distance to the centre: clear at every sub-step end,
    colliding in between."""
    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    policy = setup["policies"]["open_loop"]
    n = 64
    wind = _winds(sc, "constant", n, 3)
    eta0 = jnp.zeros((n, 6))
    sampled = np.asarray(rollout.fly_batch(plant, ref, policy, wind, eta0).min_clearance_path)
    exact_clear = rollout.exact_path_clearance(plant, ref, policy, wind, eta0)
    i = int(np.argmax(sampled - exact_clear))  # the flight that dips most between sub-step ends
    _, rec = rollout.fly_batch(plant, ref, policy, wind[i : i + 1], eta0[:1], record=True)
    p = np.asarray(rec["states"])[0, ..., :3].reshape(-1, 3)
    d = np.linalg.norm(p[:, None] - np.asarray(sc.centers), axis=-1)  # (N S, J)
    j = int(np.argmin(np.min(d - np.asarray(sc.radii), axis=0)))  # the nearest sphere
    dip = sampled[i] - exact_clear[i]
    radius = float(np.min(d[:, j])) - dip / 2.0
    one = dataclasses.replace(ref, centers=(ref.centers[j],), radii=(radius,))
    return one, policy, wind[i : i + 1], dip


def test_collision_between_substep_ends_is_caught(setup, nominal):
    """The sampled verdict misses a collision that happens only between sub-step ends; the
    independent dense check and the exact verdicts see it."""
    sc, plant = setup["scenario"], setup["plant"]
    ref, policy, wind, dip = _grazing_case(setup)
    assert dip > 1e-4  # the path dips by more than 0.1 mm below its sampled minimum
    eta0 = jnp.zeros((1, 6))
    old = rollout.fly_batch(plant, ref, policy, wind, eta0)
    assert not bool(old.collided[0]) and float(old.min_clearance_path[0]) > 0
    zero_gains = np.zeros_like(setup["K"])
    dense, resolution = dense_check(
        sc, nominal.x, nominal.u, zero_gains, wind, eta0, ref.centers, ref.radii
    )
    assert dense[0] < -resolution[0]  # it does collide, beyond the check's resolution
    for exactness in ("verdicts", "all"):
        new = _evaluate(plant, ref, policy, wind, eta0, exactness)
        assert bool(new["collided"][0]), exactness
        assert new["min_clearance_path"][0] == pytest.approx(dense[0], abs=1e-6)


@pytest.mark.slow  # 16 s of its own kernels; the dense checks above hold the refinement
def test_refinement_changes_nothing_far_from_obstacles(setup, nominal):
    """Spheres behind the start: every flight's nearest point is its start, which the sampled
    kernel already holds, so the continuous clearance equals the sampled one exactly and no
    verdict or other metric moves."""
    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    x0 = np.asarray(nominal.x[0, :3])
    far = dataclasses.replace(
        ref,
        centers=tuple(tuple(x0 + [-3.0 - 2 * j, 0.5 * j, 0.0]) for j in range(3)),
        radii=(1.0,) * 3,
    )
    policy = setup["policies"]["lqr"]
    n = 128
    wind = _winds(sc, "piecewise_substep", n, 4)
    eta0 = jnp.zeros((n, 6))
    sampled = rollout.fly_batch(plant, far, policy, wind, eta0).to_numpy()
    for exactness in ("verdicts", "all"):
        got = _evaluate(plant, far, policy, wind, eta0, exactness)
        for k, v in sampled.items():
            np.testing.assert_allclose(got[k], v, rtol=1e-13, atol=1e-13, err_msg=(exactness, k))
    assert not sampled["collided"].any()


@pytest.mark.slow  # 16 s of its own kernels; the adversarial search differentiates `fly`,
# whose gradient test_montecarlo checks by default
def test_exact_clearance_is_differentiable(setup):
    """jax.grad through fly_exact's clearance equals central differences of it (the minimum's
    envelope derivative)."""
    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    policy = setup["policies"]["lqr"]
    wind = _winds(sc, "piecewise_substep", 1, 7)[0]
    eta = jnp.array([0.2, -0.1, 0.0, 0.1, 0.3, 0.0])

    @jax.jit
    def clearance(w):
        return rollout.fly_exact(plant, ref, policy, w, eta)[0].min_clearance_path

    g = np.asarray(jax.grad(clearance)(wind))
    assert np.abs(g).max() > 1e-3
    k, j = np.unravel_index(np.argmax(np.abs(g[..., 1])), g.shape[:2])
    eps = 1e-6
    bump = jnp.zeros_like(wind).at[k, j, 1].set(eps)
    fd = (float(clearance(wind + bump)) - float(clearance(wind - bump))) / (2 * eps)
    assert g[k, j, 1] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_polynomial_form_needs_a_double_integrator(setup):
    plant = setup["plant"]
    exact.polynomial_form(plant)
    with pytest.raises(ValueError, match="double integrator"):
        exact.polynomial_form(dataclasses.replace(plant, pp=plant.pp * 1.01))


def test_unknown_exactness(setup):
    sc, plant, ref = setup["scenario"], setup["plant"], setup["ref"]
    wind = _winds(sc, "constant", 2, 1)
    with pytest.raises(ValueError, match="exactness"):
        _evaluate(plant, ref, setup["policies"]["lqr"], wind, jnp.zeros((2, 6)), "dense")


def test_progress_says_compiling_before_the_first_chunk(setup, capsys):
    """The bar reads "(compiling)" while the first chunk of a kernel not yet run compiles, and
    not when the same kernel runs again."""
    sc = setup["scenario"]
    ref = dataclasses.replace(setup["ref"], centers=(), radii=())  # no obstacles: quick to
    plant = rollout.make_plant(sc, 4, (1,))  # compile, a kernel no other test ran
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=sc.n_intervals, n_substeps=4, dt=sc.dt)

    def batch(idx):
        return sample_wind(jax.random.key(0), jnp.asarray(idx), "constant", spec), jnp.zeros(
            (len(idx), 6)
        )

    flights = {"lqr": (ref, setup["policies"]["lqr"], False)}
    for expect in (True, False):
        rollout.evaluate(plant, flights, batch, 20, 10, progress=True, label="bar")
        err = capsys.readouterr().err
        assert ("bar (compiling)" in err) is expect, err
        assert "bar" in err


# ----------------------------------------------------------------------------- drag


@pytest.fixture(scope="module")
def drag_setup():
    """The drag study's scenario (c = 0.5 kg/s, a 1 kg vehicle) and its own nominal, planned
    with the drag: flights through y-wind of 2 m/s both miss and hit the spheres."""
    study = load_study(Path(__file__).parent.parent / "studies" / "paper_drag.toml")
    sc = study.scenario
    nom = ScpEngine(sc, study.scp).solve(nominal_segment(sc))
    assert nom.converged, nom.message
    K = tracking_gains(sc, study.lqr)
    src = rollout.PolicySource(scenario=sc, lqr_gains=K)
    return dict(
        scenario=sc,
        K=K,
        nominal=nom.trajectory,
        plant=rollout.make_plant(sc, S, (1,)),
        ref=rollout.reference(sc, nom.trajectory.x, nom.trajectory.u),
        policies={name: rollout.POLICIES[name](src, jnp.float64) for name in ("open_loop", "lqr")},
    )


@pytest.mark.parametrize(
    "strategy,wind_class", [("lqr", "piecewise_substep"), ("open_loop", "sinusoid")]
)
def test_drag_exact_clearance_matches_the_dense_check(drag_setup, strategy, wind_class):
    """Under drag (exponential terms in the path, no cubic form): exactness "all" and
    "verdicts" against the dense check of the Van Loan maps, and the kernel's certified lower
    bound never above the dense minimum."""
    sc, plant, ref, nom = (drag_setup[k] for k in ("scenario", "plant", "ref", "nominal"))
    policy = drag_setup["policies"][strategy]
    n = 128
    wind = _winds(sc, wind_class, n, 12, w_max=2.0)
    eta0 = 0.05 * jax.random.normal(jax.random.key(13), (n, 6)).at[:, [2, 5]].set(0.0)
    gains = _gains(strategy, drag_setup["K"])
    dense, resolution = dense_check(sc, nom.x, nom.u, gains, wind, eta0, sc.centers, sc.radii)
    assert np.quantile(resolution, 0.98) < 1e-6
    assert 0 < np.sum(dense < 0) < n  # some flights collide, some do not
    _agree_with_dense(plant, ref, policy, wind, eta0, dense, resolution)
    _, lower = rollout.fly_batch_bounded(plant, ref, policy, wind, eta0)
    sampled = np.asarray(rollout.fly_batch(plant, ref, policy, wind, eta0).min_clearance_path)
    assert np.all(np.asarray(lower) <= dense + 1e-10)  # the bound is a lower bound
    assert np.median(sampled - np.asarray(lower)) < 5e-3  # and a useful one: mostly mm


@pytest.mark.slow  # 12 s; drag's dense check and the drift case of this test stay
def test_drag_collision_between_substep_ends_is_caught(drag_setup):
    """Under drag, a sphere that the path enters only between sub-step ends: sampled clear,
    dense and exact verdicts colliding."""
    sc, plant, nom = drag_setup["scenario"], drag_setup["plant"], drag_setup["nominal"]
    ref, policy, wind, dip = _grazing_case(drag_setup)
    assert dip > 1e-4
    eta0 = jnp.zeros((1, 6))
    old = rollout.fly_batch(plant, ref, policy, wind, eta0)
    assert not bool(old.collided[0]) and float(old.min_clearance_path[0]) > 0
    zero_gains = np.zeros_like(drag_setup["K"])
    dense, resolution = dense_check(
        sc, nom.x, nom.u, zero_gains, wind, eta0, ref.centers, ref.radii
    )
    assert dense[0] < -resolution[0]
    for exactness in ("verdicts", "all"):
        new = _evaluate(plant, ref, policy, wind, eta0, exactness)
        assert bool(new["collided"][0]), exactness
        assert new["min_clearance_path"][0] == pytest.approx(dense[0], abs=1e-6)


def test_weak_drag_tends_to_the_calm_cubic_path(drag_setup):
    """c = 1e-9 kg/s: the wind (2 m/s) barely enters, so each open-loop flight's exact damped
    clearance lies within the perturbation bound a (|w| + |v|) T^2 / 2 of the calm flight's
    exact cubic clearance (the drift channel, no wind). The damped path's phi functions are
    read off their series here: their closed forms lose everything to cancellation."""
    sc, nom = drag_setup["scenario"], drag_setup["nominal"]
    weak = dataclasses.replace(sc, drag=1e-9)
    calm = dataclasses.replace(sc, wind_channel="drift", drag=0.0)
    ref = rollout.reference(sc, nom.x, nom.u)
    src = rollout.PolicySource(scenario=sc, lqr_gains=drag_setup["K"])
    policy = rollout.POLICIES["open_loop"](src, jnp.float64)
    n = 16
    wind = _winds(sc, "piecewise_substep", n, 14, w_max=2.0)
    eta0 = jnp.zeros((n, 6))
    plant = rollout.make_plant(weak, S, (1,))
    assert plant.vv != 1.0  # the drag path
    got = rollout.exact_path_clearance(plant, ref, policy, wind, eta0)
    base = rollout.exact_path_clearance(
        rollout.make_plant(calm, S, (1,)), ref, policy, jnp.zeros_like(wind[:1]), eta0[:1]
    )
    speed = np.max(np.linalg.norm(np.asarray(nom.x)[:, 3:], axis=1)) + 1.0
    T = sc.dt * sc.n_intervals
    bound = 1e-9 / sc.mass * (2.0 + speed) * T**2 / 2.0  # ~2e-7 m
    assert np.all(np.abs(got - base[0]) <= bound) and np.ptp(got) > 0
    _, lower = rollout.fly_batch_bounded(plant, ref, policy, wind, eta0)
    assert np.all(np.asarray(lower) <= got + 1e-10)


def test_damped_form_needs_a_damped_point_mass(drag_setup):
    plant = drag_setup["plant"]
    assert exact.damped_form(plant)["rate"] == pytest.approx(0.5, rel=1e-12)
    with pytest.raises(ValueError, match="linear drag"):
        exact.damped_form(dataclasses.replace(plant, pw=plant.pw * 1.01))
    with pytest.raises(js.ConfigError, match="drag"):
        rollout.fly_exact(
            plant,
            drag_setup["ref"],
            drag_setup["policies"]["lqr"],
            jnp.zeros((20, 1, 3)),
            jnp.zeros(6),
        )
