"""Obstacle shapes (jaxscp.obstacles): closed forms, the SCP half-space, the funnel clearance,
loading, and a pillar through the planner, the metrics and the Monte Carlo kernel."""

import dataclasses
import json
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp.config import ConfigError, preset, scenario_from_mapping, to_mapping
from jaxscp.dynamics import dense_states
from jaxscp.metrics import plan_metrics
from jaxscp.obstacles import Cylinder, Sphere, support_clearance, tie_break_normal
from jaxscp.planning import plan

PILLAR = Cylinder(center=(1.0, 2.0), radius=0.5, z_min=0.0, z_max=3.0)


def pillar_distance(p, cx, cy, R, lo, hi):
    """Euclidean distance from points p (n, 3) outside to a capped pillar, by the closest point
    (radial clamp to the disc, z clamp to the caps): no signed-distance formula involved."""
    d = p[:, :2] - np.array([cx, cy])
    rho = np.linalg.norm(d, axis=1)
    scale = np.minimum(1.0, R / np.maximum(rho, 1e-300))
    q_xy = np.array([cx, cy]) + d * scale[:, None]
    q_z = np.clip(p[:, 2], lo, hi)
    return np.linalg.norm(p - np.column_stack([q_xy, q_z]), axis=1)


@pytest.mark.parametrize(
    "p, sd, n",
    [
        ((1.1, 2.0, 4.0), 1.0, (0.0, 0.0, 1.0)),  # above the top cap
        ((1.0, 2.3, -2.0), 2.0, (0.0, 0.0, -1.0)),  # below the bottom cap
        ((2.0, 2.0, 1.0), 0.5, (1.0, 0.0, 0.0)),  # beside the side
        ((1.0 + 0.5 + 0.3, 2.0, 3.4), 0.5, (0.6, 0.0, 0.8)),  # beyond the rim (3-4-5)
        ((1.0, 2.5, 3.0), 0.0, (0.0, 1.0, 0.0)),  # on the rim: the side's normal
        ((1.4, 2.0, 1.5), -0.1, (1.0, 0.0, 0.0)),  # inside, the side nearest
        ((1.0, 1.9, 2.9), -0.1, (0.0, 0.0, 1.0)),  # inside, the top nearest
    ],
)
def test_cylinder_signed_distance_and_normal_closed_forms(p, sd, n):
    p = np.array(p)
    assert float(PILLAR.signed_distance(p)) == pytest.approx(sd, abs=1e-12)
    np.testing.assert_allclose(PILLAR.normal(p), n, atol=1e-12)
    pj = jnp.asarray(p)
    assert float(PILLAR.signed_distance(pj, jnp)) == pytest.approx(sd, abs=1e-12)
    np.testing.assert_allclose(np.asarray(PILLAR.normal(pj, xp=jnp)), n, atol=1e-12)


def test_signed_distance_outside_is_the_distance_to_the_closest_point(rng):
    p = rng.uniform([-2.0, -1.0, -2.0], [4.0, 5.0, 5.0], size=(2000, 3))
    sd = PILLAR.signed_distance(p)
    out = sd > 0
    assert out.sum() > 1000
    want = pillar_distance(p[out], 1.0, 2.0, 0.5, 0.0, 3.0)
    np.testing.assert_allclose(sd[out], want, rtol=0, atol=1e-12)
    unbounded = Cylinder(center=(1.0, 2.0), radius=0.5)
    np.testing.assert_allclose(
        unbounded.signed_distance(p), np.linalg.norm(p[:, :2] - [1.0, 2.0], axis=1) - 0.5
    )
    sphere = Sphere(center=(1.0, 2.0, 0.5), radius=0.7)
    np.testing.assert_allclose(
        sphere.signed_distance(p), np.linalg.norm(p - [1.0, 2.0, 0.5], axis=1) - 0.7
    )


@pytest.mark.parametrize("obstacle", [PILLAR, Sphere(center=(1.0, 2.0, 0.5), radius=0.7)])
def test_gradient_of_signed_distance_is_the_normal(obstacle, rng):
    """Away from the edges (rim, axis, the inside ridge where two faces tie) jax.grad of the
    signed distance equals the normal."""
    grad = jax.jit(jax.vmap(jax.grad(lambda q: obstacle.signed_distance(q, jnp))))
    p = rng.uniform([-1.0, 0.0, -1.5], [3.0, 4.0, 4.5], size=(400, 3))
    if isinstance(obstacle, Cylinder):
        rho = np.linalg.norm(p[:, :2] - obstacle.center, axis=1)
        dr, dz = rho - obstacle.radius, np.maximum(-p[:, 2], p[:, 2] - 3.0)
        keep = (np.abs(dr) > 1e-3) & (rho > 1e-3) & (np.abs(dr - dz) > 1e-3)
        keep &= (np.abs(dz) > 1e-3) & (np.abs(p[:, 2] - 1.5) > 1e-3)
        p = p[keep]
    g = np.asarray(grad(jnp.asarray(p)))
    np.testing.assert_allclose(g, obstacle.normal(p), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)


def test_degenerate_points_take_the_tie_break():
    tie = np.array([0.0, 0.6, 0.8])
    on_axis = np.array([1.0, 2.0, 1.5])  # the centre of the pillar: the side is nearest
    np.testing.assert_allclose(PILLAR.normal(on_axis, tie), [0.0, 1.0, 0.0], atol=1e-15)
    sphere = Sphere(center=(0.0, 0.0, 0.0), radius=1.0)
    np.testing.assert_allclose(sphere.normal(np.zeros(3), tie), tie, atol=1e-15)


@pytest.mark.parametrize(
    "obstacle",
    [PILLAR, Cylinder(center=(1.0, 2.0), radius=0.5), Sphere(center=(1.0, 2.0, 1.0), radius=0.8)],
)
def test_halfspace_is_tangent_and_keeps_the_obstacle_on_the_far_side(obstacle, rng):
    p_ref = rng.uniform([-1.0, 0.0, -1.5], [3.0, 4.0, 4.5], size=(300, 3))  # inside ones too
    a, b = obstacle.halfspace(p_ref)
    sd = obstacle.signed_distance(p_ref)
    nearest = p_ref - sd[:, None] * obstacle.normal(p_ref)  # the surface point it touches
    np.testing.assert_allclose(np.sum(a * nearest, axis=1), b, atol=1e-12)
    # every point of the obstacle (its bounded part) satisfies a . x <= b: the keep-out side
    x = rng.uniform([0.0, 1.0, -3.0], [2.0, 3.0, 6.0], size=(20000, 3))
    x = x[obstacle.signed_distance(x) <= 0]
    assert len(x) > 1000
    assert np.max(x @ a.T - b) <= 1e-12
    # and p_ref lies sd / R beyond it (the rows are scaled by 1 / R)
    gap = np.sum(a * p_ref, axis=1) - b
    np.testing.assert_allclose(gap * obstacle.radius, sd, atol=1e-12)
    a_jax, b_jax = jax.jit(lambda p: obstacle.halfspace(p, xp=jnp))(jnp.asarray(p_ref))
    np.testing.assert_allclose(np.asarray(a_jax), a, atol=1e-15)
    np.testing.assert_allclose(np.asarray(b_jax), b, atol=1e-12)


def pillar_scenario():
    return dataclasses.replace(
        preset("paper_planar"),
        obstacles=(
            Cylinder(center=(-5.0, -0.8), radius=1.5, z_min=-3.0, z_max=3.0),
            Sphere(center=(0.0, 0.3, 0.0), radius=1.2),
            Cylinder(center=(5.0, 0.9), radius=1.6),
        ),
    )


@pytest.fixture(scope="module")
def pillar_plan():
    scenario = pillar_scenario()
    result = plan(scenario)
    assert result.converged, result.message
    return scenario, result.trajectory


def independent_clearance(path):
    """Clearance (m) of positions (M, 3) at z within the caps, by hand: hypot - R."""
    rows = [
        np.hypot(path[:, 0] + 5.0, path[:, 1] + 0.8) - 1.5,
        np.linalg.norm(path - [0.0, 0.3, 0.0], axis=1) - 1.2,
        np.hypot(path[:, 0] - 5.0, path[:, 1] - 0.9) - 1.6,
    ]
    return np.min(rows, axis=0)


def test_scp_plans_around_pillars_and_metrics_agree(pillar_plan):
    scenario, nominal = pillar_plan
    line = np.linspace(scenario.x_init[:3], scenario.x_final[:3], 200)
    assert independent_clearance(line).min() < -0.5  # the straight line runs through them
    _, states = dense_states(scenario, nominal.x, nominal.u, 50)
    clear = independent_clearance(states[:, :3])
    assert np.all(np.abs(states[:, 2]) < 3.0)  # within the capped pillar's height
    assert clear.min() >= -1e-6
    metrics = plan_metrics(scenario, nominal, points_per_interval=50)
    assert metrics.min_clearance_path == pytest.approx(clear.min(), abs=1e-12)
    assert not metrics.collided and metrics.node_violation == 0.0


def test_a_pillar_capped_below_the_flight_plane_is_flown_over():
    """The cap's rows: a pillar ending 0.5 m below z = 0 leaves the obstacle-free straight
    flight as it is; one reaching 0.5 m above it is flown around."""
    free = plan(dataclasses.replace(preset("paper_planar"), obstacles=()))
    assert free.converged
    results = {}
    for top in (-0.5, 0.5):
        pillar = Cylinder(center=(0.0, 0.0), radius=2.0, z_min=-3.0, z_max=top)
        scenario = dataclasses.replace(preset("paper_planar"), obstacles=(pillar,))
        results[top] = plan(scenario)
        assert results[top].converged, results[top].message
    below, above = results[-0.5].trajectory, results[0.5].trajectory
    np.testing.assert_allclose(below.x, free.trajectory.x, atol=1e-3)  # ScpConfig.tol_step
    assert np.max(np.abs(np.asarray(below.x)[:, 1])) < 1e-9  # straight along y = 0
    assert np.max(np.abs(np.asarray(above.x)[:, 1])) > 1.9  # around the 2 m radius
    _, states = dense_states(scenario, above.x, above.u, 50)
    assert np.min(np.hypot(states[:, 0], states[:, 1])) >= 2.0 - 1e-6


@pytest.fixture(scope="module")
def pillar_flights(pillar_plan):
    from jaxscp.lqr import LqrConfig, tracking_gains
    from jaxscp.montecarlo import rollout
    from jaxscp.wind import WindSpec, sample_wind

    scenario, nominal = pillar_plan
    S, n = 8, 6
    plant = rollout.make_plant(scenario, S, (1,))
    ref = rollout.reference(scenario, nominal.x, nominal.u)
    src = rollout.PolicySource(scenario=scenario, lqr_gains=tracking_gains(scenario, LqrConfig()))
    spec = WindSpec(w_max=1.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=0.4)
    return dict(
        scenario=scenario,
        nominal=nominal,
        S=S,
        n=n,
        plant=plant,
        ref=ref,
        policy=rollout.POLICIES["lqr"](src, jnp.float64),
        wind=sample_wind(jax.random.key(1), jnp.arange(n), "piecewise_interval", spec),
        eta=jnp.zeros((n, 6)),
    )


def test_monte_carlo_kernel_clearance_on_a_pillar_scenario(pillar_flights):
    """The generic (cylinder) path of the vmapped kernel: its path clearance is the minimum of
    the hand formula over the recorded sub-step states."""
    from jaxscp.montecarlo import rollout

    F = pillar_flights
    S, n = F["S"], F["n"]
    m, rec = rollout.fly_batch(F["plant"], F["ref"], F["policy"], F["wind"], F["eta"], record=True)
    states = np.asarray(rec["states"]).reshape(n, -1, 6)
    start = np.broadcast_to(np.asarray(F["nominal"].x)[0, :3], (n, 1, 3))
    path = np.concatenate([start, states[..., :3]], axis=1)
    want = [independent_clearance(p).min() for p in path]
    np.testing.assert_allclose(np.asarray(m.min_clearance_path), want, atol=1e-12)
    nodes = np.concatenate([start, states[:, S - 1 :: S, :3]], axis=1)
    node_want = [independent_clearance(p).min() for p in nodes]
    np.testing.assert_allclose(np.asarray(m.min_clearance_node), node_want, atol=1e-12)


def test_exact_verdicts_on_a_pillar_scenario_against_dense_sampling(pillar_flights):
    """Bounded mode's lower bound and the host's branch and bound against the hand formula on
    every sub-step cubic sampled at 2,001 points; the in-kernel refinement is refused."""
    from jaxscp.montecarlo import exact, rollout

    F = pillar_flights
    args = (F["plant"], F["ref"], F["policy"], F["wind"], F["eta"])
    sampled, rec = rollout.fly_batch(*args, record=True)
    _, lower = rollout.fly_batch_bounded(*args)
    clear = rollout.exact_path_clearance(*args)
    start = np.asarray(F["nominal"].x)[0] + np.asarray(F["eta"])
    cubics = exact.path_cubics(
        F["plant"],
        start,
        *(np.asarray(rec[k]) for k in ("states", "u_start", "u_end")),
        np.asarray(F["wind"]),
    )
    s = np.linspace(0.0, 1.0, 2001)
    p = np.einsum("nksam,tm->nksta", cubics, s[:, None] ** np.arange(4))
    dense = independent_clearance(p.reshape(-1, 3)).reshape(F["n"], -1).min(axis=1)
    assert np.all(clear <= dense + 1e-12)  # attained on the path
    assert np.all(clear >= dense - 1e-6)  # and as low as the dense minimum
    assert np.all(np.asarray(lower) <= clear + 1e-12)
    assert np.all(clear <= np.asarray(sampled.min_clearance_path) + 1e-12)
    with pytest.raises(ConfigError, match="exactness: 'all'.*cylinder"):
        rollout.fly_samples(
            F["plant"], {"lqr": (F["ref"], F["policy"], False)}, None, 0, 6, 6, "all"
        )


def brute_clearance(obstacle, p, M, n_points=400_000, rng=None):
    """min over sampled points of the ellipsoid's boundary of the signed distance."""
    z = rng.normal(size=(n_points, 3))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    boundary = p + z @ np.linalg.cholesky(M).T
    return float(np.min(obstacle.signed_distance(boundary)))


@pytest.mark.parametrize(
    "p",
    [(2.3, 2.2, 1.0), (1.2, 2.1, 4.0), (1.9, 2.4, 3.8)],  # beside, above the cap, by the rim
)
def test_funnel_clearance_of_an_ellipsoid_against_boundary_sampling(p, rng):
    A = rng.normal(size=(3, 3))
    M = 0.05 * (A @ A.T + 0.5 * np.eye(3))
    bound = support_clearance(PILLAR, np.array(p), M)
    brute = brute_clearance(PILLAR, np.array(p), M, rng=rng)
    assert brute > 0
    assert bound <= brute + 1e-12  # a lower bound
    assert brute - bound < 2e-3  # and tight (the sampling resolution)
    # with a wind segment rho W [-1, 1] added: its worst end
    W = np.array([[0.0], [1.0], [0.0]])
    shifted = [
        brute_clearance(PILLAR, np.array(p) + s * 0.1 * W[:, 0], M, 100_000, rng) for s in (-1, 1)
    ]
    bound_w = support_clearance(PILLAR, np.array(p), M, W, 0.1)
    assert bound_w <= min(shifted) + 1e-12


def test_sphere_ellipsoid_clearance_is_the_certificate_distance(rng):
    """For a sphere the separation maximised over directions is the exact distance of the
    certificate (the distance from the centre to the ellipsoid less the radius)."""
    from jaxscp.funnel.certificate import point_ellipsoid_distance

    sphere = Sphere(center=(1.0, 2.0, 0.5), radius=0.7)
    checked = 0
    for _ in range(8):
        A = rng.normal(size=(3, 3))
        M = 0.05 * (A @ A.T + 0.5 * np.eye(3))
        p = np.asarray(sphere.center) + rng.normal(size=3) * 2.0
        exact = point_ellipsoid_distance(np.asarray(sphere.center), p, M) - sphere.radius
        if exact <= 0.05:
            continue
        bound = sphere.ellipsoid_clearance(p, M)
        assert exact - 1e-6 <= bound <= exact + 1e-12
        checked += 1
    assert checked >= 4


def test_toml_and_json_round_trip():
    text = """
    preset = "paper_planar"
    obstacles = [
      { center = [-5.0, -1.1, 0.0], radius = 1.7 },
      { shape = "cylinder", center = [0.0, 0.5], radius = 1.0, z_min = -2.0, z_max = 2.0 },
      { shape = "cylinder", center = [5.0, 0.9], radius = 1.2 },
      { shape = "sphere", center = [2.0, -3.0, 0.0], radius = 0.5 },
    ]
    """
    scenario = scenario_from_mapping(tomllib.loads(text))
    kinds = [type(o) for o in scenario.obstacles]
    assert kinds == [Sphere, Cylinder, Cylinder, Sphere]
    assert scenario.obstacles[2].z_range == (-np.inf, np.inf)
    mapping = to_mapping(scenario)
    assert mapping["obstacles"][0] == {"center": [-5.0, -1.1, 0.0], "radius": 1.7}  # no shape
    assert mapping["obstacles"][1]["shape"] == "cylinder"
    again = scenario_from_mapping(json.loads(json.dumps(mapping)))
    assert again == scenario
    assert scenario.spheres == (scenario.obstacles[0], scenario.obstacles[3])


@pytest.mark.parametrize(
    "entry, message",
    [
        ({"shape": "cone", "center": [0.0, 0.0], "radius": 1.0}, r"obstacles\[0\]\.shape: must"),
        ({"shape": "cylinder", "center": [0.0, 3.0], "radius": -1.0}, r"obstacles\[0\]\.radius"),
        (
            {"shape": "cylinder", "center": [0.0, 3.0], "radius": 1.0, "z_min": 2.0, "z_max": 2.0},
            r"obstacles\[0\]\.z_min: must be below z_max",
        ),
        ({"shape": "cylinder", "center": [0.0, 3.0, 0.0], "radius": 1.0}, r"center: expected 2"),
        ({"shape": "cylinder", "center": [-10.0, 0.5], "radius": 1.0}, r"x_init: .*cylinder"),
    ],
)
def test_bad_obstacles_are_one_line_errors_naming_the_field(entry, message):
    with pytest.raises(ConfigError, match=message) as err:
        scenario_from_mapping({"preset": "paper_planar", "obstacles": [entry]})
    assert "\n" not in str(err.value)


def test_sphere_only_consumers_refuse_a_cylinder():
    scenario = pillar_scenario()
    with pytest.raises(ConfigError, match=r"obstacles\[0\]: a cylinder"):
        scenario.centers  # noqa: B018
    from jaxscp.config import ScpConfig
    from jaxscp.scp import ScpEngine

    engine = ScpEngine(scenario, ScpConfig(obstacle_linearization="barrier"))
    with pytest.raises(ConfigError, match="barrier.*spheres only"):
        engine.subproblem(scenario.n_intervals)


def test_strategies_section_flies_a_pillar_scenario(pillar_plan):
    """The `[strategies]` flights on pillars: every flight's metrics are the hand formula's
    clearance over its recorded sub-step path and nodes."""
    from types import SimpleNamespace

    from jaxscp.config import ScpConfig
    from jaxscp.lqr import LqrConfig, tracking_gains
    from jaxscp.scp import ScpEngine
    from jaxscp.strategies import section

    scenario, nominal = pillar_plan
    cfg = section.StrategiesConfig(
        names=("open_loop", "lqr", "tracking_scp_margin"), n_substeps=8, tracking_horizon=2
    )
    ctx = SimpleNamespace(
        study=SimpleNamespace(scenario=scenario),
        nominal=nominal,
        engine=ScpEngine(scenario, ScpConfig()),
    )
    flights = section.fly_all(ctx, cfg, tracking_gains(scenario, LqrConfig()))
    for name, flight in flights.items():
        row = section.flight_row(name, "wind", flight, scenario)
        path_clear = independent_clearance(flight.path[:, :3]).min()
        node_clear = independent_clearance(flight.x[:, :3]).min()
        assert row["status"] == "ok"
        assert row["min_clearance_path"] == pytest.approx(path_clear, abs=1e-12), name
        assert row["min_clearance_node"] == pytest.approx(node_clear, abs=1e-12), name
        assert row["collided"] == (path_clear < 0)
    assert flights["lqr"].metrics(scenario).collided  # the 1 m/s wind pushes it into a pillar
    assert not flights["nominal"].metrics(scenario).collided


def test_batched_tracking_on_pillars_equals_the_cvxpy_closed_loop(pillar_plan):
    """The batched ADMM tracking solver linearises each pillar through its own half-space: one
    flight through a constant wind equals `TrackingScp` (cvxpy + Clarabel) to the solvers'
    tolerances, and its metrics are the hand formula's."""
    from jaxscp.closed_loop import constant_wind, fly
    from jaxscp.config import ScpConfig
    from jaxscp.montecarlo import tracking
    from jaxscp.scp import ScpEngine
    from jaxscp.simulate import substep_maps
    from jaxscp.strategies.replanning import TrackingScp

    scenario, nominal = pillar_plan
    scp, S, w = ScpConfig(), 4, np.array([0.0, 1.0, 0.0])
    plans = tracking.make_plans(scenario, scp, nominal, ("tracking_scp",), 2, 0.0, S)
    flights = plans["tracking_scp"].fly(jnp.broadcast_to(w, (1, scenario.n_intervals, 1, 3)))
    strategy = TrackingScp(engine=ScpEngine(scenario, scp), nominal=nominal, horizon=2)
    ref = fly(strategy, scenario, constant_wind(scenario, w, S), substep_maps(scenario, S))
    assert ref.status == "ok" and not np.asarray(flights.failed_node[0]) >= 0
    np.testing.assert_allclose(np.asarray(flights.x[0]), ref.x, atol=1e-6)
    np.testing.assert_allclose(np.asarray(flights.u_start[0]), ref.u_start, atol=1e-6)
    m = tracking.sample_metrics(scenario, flights)
    want = independent_clearance(np.asarray(flights.path[0, :, :3])).min()
    assert m["min_clearance_path"][0] == pytest.approx(want, abs=1e-12)
    assert want < 0  # the flight grazes a pillar: the clearance is the pillar's


def test_obstacle_rows_of_spheres_are_the_tangent_planes(paper):
    """Sphere rows: a = n / R, b = 1 + n . c / R, gap = |p - c| - R (R grown by the buffer and
    the margin), bit for bit; a pillar's are its own half-space, the barrier refused."""
    from jaxscp.config import ScpConfig
    from jaxscp.subproblem import obstacle_rows

    scenario, scp = paper.scenario, paper.scp
    p = np.random.default_rng(3).normal(scale=3.0, size=(50, 3))
    tangent = np.array([1.0, 0.0, 0.0])
    rows = obstacle_rows(scenario, scp, p, 0.5, tangent)
    assert not rows.tie_break.any()
    for j, sphere in enumerate(scenario.obstacles):
        c, R = np.asarray(sphere.center), sphere.radius + scp.clearance_buffer + 0.5
        d = np.linalg.norm(p - c, axis=1)
        n = (p - c) / d[:, None]
        np.testing.assert_array_equal(rows.a[j], n / R)
        np.testing.assert_array_equal(rows.b[j], 1.0 + n @ c / R)
        np.testing.assert_array_equal(rows.gap[j], d - R)
    pillars = pillar_scenario()  # flown in z = 0: the capped pillar's caps are out of reach
    rows = obstacle_rows(pillars, ScpConfig(clearance_buffer=0.1), p, 0.2, tangent)
    for j, (c, R) in {0: ((-5.0, -0.8), 1.8), 2: ((5.0, 0.9), 1.9)}.items():
        rho = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
        n = np.column_stack([(p[:, 0] - c[0]) / rho, (p[:, 1] - c[1]) / rho, 0 * rho])
        np.testing.assert_allclose(rows.a[j], n / R, atol=1e-15)
        np.testing.assert_allclose(rows.b[j], 1.0 + n[:, :2] @ c / R, atol=1e-12)
        np.testing.assert_allclose(rows.gap[j], rho - R, atol=1e-12)
    with pytest.raises(ConfigError, match="barrier.*spheres only") as err:
        obstacle_rows(pillars, ScpConfig(obstacle_linearization="barrier"), p, 0.0, tangent)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("direction", "tangent", "expected"),
    [
        ((1.0, 1.0, 0.0), (3.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # its part along the path removed
        ((0.0, 2.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # no path: the direction itself
        ((2.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),  # along the path: t x e_z
        ((0.0, 0.0, 1.0), (0.0, 0.0, -2.0), (0.0, -1.0, 0.0)),  # vertical path: t x e_x
    ],
)
def test_tie_break_normal_in_numpy_and_jax(direction, tangent, expected):
    """The unit push-out direction, by hand, the same in numpy (the cvxpy and ADMM rows) and
    traced JAX (the batched receding solver)."""
    host = tie_break_normal(direction, np.asarray(tangent))
    traced = jax.jit(lambda d, t: tie_break_normal(d, t, jnp))(jnp.asarray(direction), tangent)
    np.testing.assert_allclose(host, expected, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(traced), host)


def test_points_on_a_centre_or_axis_take_the_tie_break(paper):
    """A position on a sphere's centre or a pillar's axis is flagged and pushed out along the
    tie-break direction less its part along the path (here y, the path along x)."""
    from jaxscp.config import ScpConfig
    from jaxscp.subproblem import obstacle_rows

    pillars = pillar_scenario()
    p = np.array([[-5.0, -0.8, 0.0], [0.0, 0.3, 0.0], [5.0, 0.9, 0.0], [1.0, 1.0, 0.0]])
    cfg = ScpConfig(clearance_buffer=0.0, tie_break_direction=(1.0, 1.0, 0.0))
    rows = obstacle_rows(pillars, cfg, p, 0.0, np.array([10.0, 0.0, 0.0]))
    np.testing.assert_array_equal(rows.tie_break, np.eye(3, 4, dtype=bool))
    for j, R in enumerate((1.5, 1.2, 1.6)):
        np.testing.assert_allclose(rows.a[j, j], np.array([0.0, 1.0, 0.0]) / R, atol=1e-15)
        assert rows.a[j, j] @ p[j] - rows.b[j, j] == pytest.approx(-1.0, abs=1e-12)


def test_receding_strategies_fly_pillars_and_their_metrics_read_every_obstacle(pillar_plan):
    """The Monte Carlo accepts the receding strategies on pillars (their rows are
    `subproblem.linearize`'s, in both backends), and the receding sample metrics of a flight
    through a pillar scenario are the hand formula's clearance over its path and nodes."""
    from jaxscp.closed_loop import constant_wind, fly
    from jaxscp.montecarlo import receding, section
    from jaxscp.simulate import substep_maps
    from jaxscp.strategies.feedback import OpenLoop

    scenario, nominal = pillar_plan
    cfg = section.MonteCarloConfig(strategies=("lqr", "tracking_scp", "receding_scp_warc"))
    section.validate(cfg, scenario)
    maps = substep_maps(scenario, 4)
    flight = fly(
        OpenLoop(nominal=nominal), scenario, constant_wind(scenario, (0.0, -1.0, 0.0), 4), maps
    )
    m, _ = receding.sample_metrics(scenario, [flight])
    path_clear = independent_clearance(flight.path[:, :3]).min()
    node_clear = independent_clearance(flight.x[:, :3]).min()
    assert m["min_clearance_path"][0] == pytest.approx(path_clear, abs=1e-12)
    assert m["min_clearance_node"][0] == pytest.approx(node_clear, abs=1e-12)
    assert m["collided"][0] == (path_clear < 0) and path_clear < 0  # the wind pushes it in
