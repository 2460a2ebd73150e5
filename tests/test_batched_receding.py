"""The batched receding-horizon SCP (`jaxscp.batched.receding`) against the cvxpy engine
(`RecedingScp` flown by `closed_loop.fly`), the reference: node by node the plans agree where
both converge, and the flights' collision verdicts and min clearances agree. Also the block
tridiagonal factorisation against a dense solve. A 6-interval version of the paper scenario
keeps the cvxpy flights fast; the 100-flight version is marked slow."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxscp.batched import receding as br
from jaxscp.closed_loop import fly
from jaxscp.metrics import flight_metrics, sphere_arrays
from jaxscp.montecarlo.tracking import expand_wind
from jaxscp.obstacles import Cylinder, Sphere
from jaxscp.scp import HalfSpace, ScpEngine, Segment
from jaxscp.simulate import substep_maps
from jaxscp.strategies.replanning import RecedingScp
from jaxscp.study import nominal_segment
from jaxscp.subproblem import form, lower
from jaxscp.trajectory import Trajectory
from jaxscp.wind import WindSpec, sample_wind

S = 5
WALL = HalfSpace(normal=(0.0, 1.0, 0.0), offset=2.0)
VARIANTS = {
    "receding_scp": dict(),
    "receding_scp_halfspace": dict(walls=(WALL,)),
    "receding_scp_warc": dict(warc=True),
}


PILLARS = (  # as studies/pillars.toml: a capped pillar, a sphere, an unbounded pillar
    Cylinder(center=(-5.0, -0.8), radius=1.5, z_min=-3.0, z_max=3.0),
    Sphere(center=(0.0, 0.3, 0.0), radius=1.2),
    Cylinder(center=(5.0, 0.9), radius=1.6),
)


def _small(paper, obstacles=None):
    """The paper scenario on 6 intervals of 4/3 s (the same 8 s flight), other obstacles where
    given, and its nominal."""
    scenario = dataclasses.replace(paper.scenario, n_intervals=6, dt=8.0 / 6)
    if obstacles is not None:
        scenario = dataclasses.replace(scenario, obstacles=obstacles)
    result = ScpEngine(scenario, paper.scp).solve(nominal_segment(scenario))
    assert result.converged, result.message
    return scenario, paper.scp, result.trajectory


@pytest.fixture(scope="module")
def small(paper):
    return _small(paper)


@pytest.fixture(scope="module", params=["spheres", "pillars"])
def small_any(request, paper, small):
    """`small`, and `small` around the pillars."""
    return _small(paper, obstacles=PILLARS) if request.param == "pillars" else small


class Recorder:
    """`RecedingScp` that records the plan of every node (the memory it hands on)."""

    def __init__(self, strategy):
        self.strategy, self.name, self.plans = strategy, strategy.name, []

    def initial_memory(self):
        return self.strategy.initial_memory()

    def command(self, k, x, memory):
        cmd, memory = self.strategy.command(k, x, memory)
        self.plans.append(np.column_stack([memory[0].x, memory[0].u]))
        return cmd, memory


def winds(scenario, wind_class, n, seed=0):
    import jax

    spec = WindSpec(
        w_max=1.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=S, dt=scenario.dt
    )
    key = jax.random.PRNGKey(seed)
    return np.asarray(expand_wind(sample_wind(key, jnp.arange(n), wind_class, spec), S))


def test_block_tridiagonal_factorisation_solves_the_dense_system(rng):
    """An SPD block-tridiagonal matrix (5 stages of 9 x 9), solved against numpy's dense solve."""
    K = 5
    G = rng.normal(size=(K * 9 + 20, K * 9))
    for r in range(G.shape[0]):  # rows coupling at most two neighbouring stages
        i = rng.integers(0, K - 1)
        mask = np.zeros(K * 9)
        mask[9 * i : 9 * (i + 2)] = 1.0
        G[r] *= mask
    M = G.T @ G + np.eye(K * 9)
    D = np.stack([M[9 * i : 9 * i + 9, 9 * i : 9 * i + 9] for i in range(K)])
    E = np.stack(
        [M[9 * i : 9 * i + 9, 9 * i + 9 : 9 * i + 18] for i in range(K - 1)] + [np.zeros((9, 9))]
    )
    b = rng.normal(size=(K, 9))
    L, Wt = br.block_factor(jnp.asarray(D), jnp.asarray(E))
    x = np.asarray(br.block_solve(L, Wt, jnp.asarray(b)))
    np.testing.assert_allclose(x.ravel(), np.linalg.solve(M, b.ravel()), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("R", [6, 3])
def test_stage_obstacle_rows_are_the_lowered_ones(small_any, rng, R):
    """The stage form's obstacle rows (`jaxscp.subproblem.linearize` in jax.numpy) against the
    rows `jaxscp.subproblem.lower` gives the cvxpy engine (numpy) for the same remaining
    segment: nodes 1..R and the inner points of intervals 0..R-1, with a WARC offset and an
    observed state off the plan; spheres and pillars."""
    scenario, scp, nominal = small_any
    plant = br.make_plant(scenario, scp, br.RecedingSettings(), warc=True)
    ref = np.column_stack([nominal.x, nominal.u]) + 0.1 * rng.normal(size=(7, 9))
    x_obs = np.asarray(scenario.x_init, float) + 0.2
    z_off = np.full(6, 0.01)
    st = br.build_stages(plant, jnp.asarray(ref), R, jnp.asarray(x_obs), jnp.asarray(z_off))
    segment = Segment(
        x_init=x_obs,
        x_final=np.asarray(scenario.x_final, float),
        n_intervals=R,
        z_offset=np.tile(z_off, (R, 1)),
        u_init=ref[0, 6:],
        u_final=np.asarray(scenario.u_final, float),
        terminal="exact",
    )
    reference = Trajectory(x=ref[: R + 1, :6], u=ref[: R + 1, 6:], t=np.arange(R + 1.0))
    data = lower(form(scenario, scp, R), scenario, scp, segment, reference)
    a, b, m = data.obstacles.a, data.obstacles.b, data.form.inner
    P = len(data.form.taus)
    obs0, obs1, obs_b = (np.asarray(v) for v in (st.obs0, st.obs1, st.obs_b))
    for j in range(len(scenario.obstacles)):
        node = j * (1 + P)
        for i in range(1, R + 1):
            np.testing.assert_allclose(obs0[i, node], np.r_[a[j, i], np.zeros(6)], atol=1e-12)
            np.testing.assert_allclose(obs_b[i, node], b[j, i], atol=1e-12)
        for p in range(P):
            for i in range(R):
                r, row = R + 1 + p * R + i, node + 1 + p
                g0 = np.r_[a[j, r] @ m.A[p, :3], a[j, r] @ m.B_minus[p, :3]]
                np.testing.assert_allclose(obs0[i, row], g0, atol=1e-12)
                np.testing.assert_allclose(obs1[i, row], a[j, r] @ m.B_plus[p, :3], atol=1e-12)
                lowered_b = b[j, r] - a[j, r] @ data.offsets[r]
                np.testing.assert_allclose(obs_b[i, row], lowered_b, atol=1e-12)


@pytest.mark.parametrize("R", [6, 3, 1])
def test_structured_rows_equal_the_dense_stage_matrices(small, rng, R):
    """`rows`, `rows_T` and the assembled blocks (from the rows' structure) against the dense
    G0, G1 of the stages, with walls, a WARC offset and an observed state off the plan."""
    scenario, scp, nominal = small
    plant = br.make_plant(scenario, scp, br.RecedingSettings(), walls=(WALL,), warc=True)
    ref = np.column_stack([nominal.x, nominal.u]) + 0.1 * rng.normal(size=(7, 9))
    x_obs = np.asarray(scenario.x_init, float) + 0.2
    st = br.build_stages(plant, jnp.asarray(ref), R, jnp.asarray(x_obs), jnp.full(6, 0.01))
    x = rng.normal(size=(7, 9)) * np.asarray(st.free)
    y = rng.normal(size=st.c.shape)
    G0, G1, c = (np.asarray(a) for a in (st.G0, st.G1, st.c))
    x_next = np.concatenate([x[1:], np.zeros((1, 9))])
    dense = np.einsum("kmn,kn->km", G0, x) + np.einsum("kmn,kn->km", G1, x_next) + c
    b = np.einsum("kmn,km->kn", G1, y)
    dense_T = np.einsum("kmn,km->kn", G0, y) + np.concatenate([np.zeros((1, 9)), b[:-1]])
    np.testing.assert_allclose(br.rows(plant, st, jnp.asarray(x)), dense, atol=1e-12)
    np.testing.assert_allclose(br.rows_T(plant, st, jnp.asarray(y)), dense_T, atol=1e-12)
    # The blocks of P + A' diag(h) A on the free entries.
    h = rng.uniform(0.5, 2.0, size=st.c.shape)
    D = np.einsum("kmn,km,kmo->kno", G0, h, G0) + np.stack([np.diag(p) for p in st.P])
    D1 = np.einsum("kmn,km,kmo->kno", G1, h, G1)
    D[1:] += D1[:-1]
    E = np.einsum("kmn,km,kmo->kno", G0, h, G1)
    D_mine, E_mine = br._dirichlet(st, *br._assemble(plant, st, jnp.asarray(h)))
    D_ref, E_ref = br._dirichlet(st, jnp.asarray(D), jnp.asarray(E))
    np.testing.assert_allclose(D_mine, D_ref, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(E_mine, E_ref, rtol=1e-12, atol=1e-9)


def agreement(small, variant, wind):
    """Per flight: the cvxpy and batched node plans, statuses, collided flags, min clearances."""
    scenario, scp, nominal = small
    maps = substep_maps(scenario, S)
    kw = VARIANTS[variant]
    batched = br.batched_receding_flights(
        scenario, scp, nominal, wind, maps, br.RecedingSettings(chunk=8), keep_plans=True, **kw
    )
    out = []
    for i, w in enumerate(wind):
        engine = ScpEngine(scenario, scp)
        rec = Recorder(RecedingScp(engine=engine, nominal=nominal, name=variant, **kw))
        flight = fly(rec, scenario, w, maps)
        ref = flight.metrics(scenario)
        mine = flight_metrics(
            np.asarray(batched.x[i]),
            np.asarray(batched.u_start[i]),
            np.asarray(batched.u_end[i]),
            np.asarray(batched.path[i, :, :3]),
            *sphere_arrays(scenario),
            np.asarray(scenario.x_final, float),
            scenario.dt,
            scenario.cylinders,
        )
        # cvxpy reports an infeasible subproblem as a solver failure with Clarabel's status;
        # its only hard row a state can break is X_0's box, which the batched solver checks
        cvx_status = [
            "infeasible" if "status 'infeasible'" in s else s.split(" ")[0] for s in flight.statuses
        ]
        out.append(
            dict(
                cvx_plans=rec.plans,
                plans=np.asarray(batched.plans[i]),
                cvx_status=cvx_status,
                status=[br.STATUSES[s] for s in np.asarray(batched.status[i])],
                cvx_collided=bool(ref.collided),
                collided=bool(mine.collided),
                cvx_clearance=float(ref.min_clearance_path),
                clearance=float(mine.min_clearance_path),
            )
        )
    return out


def check(results, min_agree):
    agree = 0
    for r in results:
        same = r["cvx_status"] == r["status"]
        for k, (p_cvx, s_cvx, s_b) in enumerate(zip(r["cvx_plans"], r["cvx_status"], r["status"])):
            if not same:
                break
            if s_cvx == s_b == "ok":
                np.testing.assert_allclose(r["plans"][k][: len(p_cvx)], p_cvx, atol=1e-5)
        if (
            same
            and r["cvx_collided"] == r["collided"]
            and abs(r["cvx_clearance"] - r["clearance"]) <= 1e-4
        ):
            agree += 1
    assert agree >= min_agree, [
        (r["cvx_status"], r["status"], r["cvx_clearance"], r["clearance"]) for r in results
    ]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_batched_receding_agrees_with_cvxpy(small, variant):
    """Two flights in each of two wind classes: every one agrees."""
    scenario = small[0]
    wind = np.concatenate([winds(scenario, c, 2) for c in ("constant", "piecewise_interval")])
    check(agreement(small, variant, wind), len(wind))


@pytest.mark.slow  # the default run holds the pillars' stage rows equal to the lowered ones
# (test_stage_obstacle_rows_are_the_lowered_ones) and the spheres' flights equal to cvxpy's
def test_batched_receding_agrees_with_cvxpy_around_pillars(paper):
    """The plain variant around the pillars (cylinders through the plane): a flight in each of
    two wind classes agrees."""
    small = _small(paper, PILLARS)
    wind = np.concatenate([winds(small[0], c, 1) for c in ("constant", "piecewise_interval")])
    check(agreement(small, "receding_scp", wind), len(wind))


def test_calm_air_batched_receding_finishes_at_the_goal(small):
    """Every node converged, the goal met, for every variant."""
    scenario, scp, nominal = small
    maps = substep_maps(scenario, S)
    wind = np.zeros((4, scenario.n_intervals, S, 3))  # the agreement test's shapes: no compile
    settings = br.RecedingSettings(chunk=8)
    for kw in VARIANTS.values():
        f = br.batched_receding_flights(
            scenario, scp, nominal, wind, maps, settings, keep_plans=True, **kw
        )
        assert np.all(np.asarray(f.status) == br.OK)
        np.testing.assert_allclose(
            np.asarray(f.x[:, -1]), np.broadcast_to(scenario.x_final, (4, 6)), atol=1e-6
        )


@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_batched_receding_agrees_with_cvxpy_on_100_flights(small, variant):
    """50 flights in each of two wind classes: at least 98 of 100 agree."""
    scenario = small[0]
    wind = np.concatenate([winds(scenario, c, 50, 1) for c in ("constant", "piecewise_interval")])
    check(agreement(small, variant, wind), 98)
