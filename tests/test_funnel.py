"""Funnel synthesis and its independent certificate (issue 4)."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pandas as pd
import pytest

from jaxscp.config import ConfigError, from_mapping
from jaxscp.dynamics import zoh_map
from jaxscp.funnel.certificate import (
    point_ellipsoid_distance,
    step_ratio,
    sum_distance,
    tightened_levels,
    trust_region_max,
)
from jaxscp.funnel.synthesis import (
    FunnelConfig,
    FunnelProblem,
    certify_solution,
    disturbance_channels,
    line_search,
    propagate_nominal,
    synthesize,
    wind_basis,
)
from jaxscp.funnel.thesis_variant import thesis_funnel

MARGIN = 1.0  # m, the funnel's nominal is planned with radii + 1 m (as studies/funnel.toml)
LAM = 0.3455  # one lambda of the study's grid, so the fixture costs one SDP solve


def _nominal(paper, margin):
    """(x_nom, u_nom) of the paper nominal planned with radii + margin."""
    from jaxscp.scp import ScpEngine
    from jaxscp.study import nominal_segment

    segment = dataclasses.replace(nominal_segment(paper.scenario), radius_margin=margin)
    result = ScpEngine(paper.scenario, paper.scp).solve(segment)
    assert result.converged, result.message
    u = np.asarray(result.trajectory.u)
    return propagate_nominal(paper.scenario, np.array(paper.scenario.x_init), u), u


@pytest.fixture(scope="module")
def margin_nominal(paper):
    return _nominal(paper, MARGIN)


@pytest.fixture(scope="module")
def problem(paper, margin_nominal):
    x, u = margin_nominal
    return FunnelProblem(paper.scenario, x, u, FunnelConfig(constrain_between=0))


@pytest.fixture(scope="module")
def funnel(problem):
    outcome = line_search(problem, 1.0, np.array([LAM]))
    assert outcome.funnel is not None, outcome.reason
    return outcome.funnel


def _boundary(rng, Q, level, n):
    """n points with eta' Q^-1 eta = level."""
    u = rng.standard_normal((n, Q.shape[0]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.sqrt(level) * u @ np.linalg.cholesky(Q).T


def test_certified_at_paper_bound(funnel):
    cert = funnel.certificate
    assert funnel.certified, cert.failures
    assert np.max(cert.step_check) <= 1 + 1e-9
    assert np.min(cert.clearance_node) >= 0 and np.min(cert.clearance_between) >= 0
    assert np.min(cert.thrust_margin) >= 0


def test_lmi_implies_one_step_bound(paper, funnel, rng):
    """Random eta on the boundary of the solver's E_k and random zeta: eta+ lies in E_{k+1}."""
    step = zoh_map(paper.scenario)
    F = funnel.F
    for k in range(len(funnel.gains)):
        Acl = step.A + step.B @ funnel.gains[k]
        eta = _boundary(rng, funnel.Q[k], 1.0 / funnel.c_solver[k], 400)
        zeta = np.concatenate([rng.uniform(-1, 1, (300, 1)), np.tile([[1.0], [-1.0]], (50, 1))])
        nxt = eta @ Acl.T + zeta @ F.T
        P = np.linalg.inv(funnel.Q[k + 1])
        r = funnel.c_solver[k + 1] * np.einsum("ni,ij,nj->n", nxt, P, nxt)
        assert r.max() <= 1 + 1e-9
        # and the certificate's exact worst case bounds every sample of the tightened sets
        s = funnel.certificate.levels
        eta = _boundary(rng, funnel.Q[k], s[k], 400)
        nxt = eta @ Acl.T + zeta @ F.T
        ratio = np.einsum("ni,ij,nj->n", nxt, P, nxt) / s[k + 1]
        assert ratio.max() <= funnel.certificate.step_check[k] + 1e-9


def test_trust_region_max_exact(rng):
    for _ in range(20):
        G, h = rng.standard_normal((6, 6)), rng.standard_normal(6)
        value = trust_region_max(G, h)
        u = rng.standard_normal((20000, 6))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        sampled = np.max(np.sum((u @ G.T + h) ** 2, axis=1))
        assert sampled <= value + 1e-9
        # the maximiser of the dual is attained: ascend from the best sample
        best = u[np.argmax(np.sum((u @ G.T + h) ** 2, axis=1))]
        for _ in range(2000):
            best = G.T @ (G @ best + h)
            best /= np.linalg.norm(best)
        assert abs(np.sum((G @ best + h) ** 2) - value) <= 1e-6 * value
    # hard case: h orthogonal to the top singular direction
    G = np.diag([3.0, 1.0, 0.5])
    h = np.array([0.0, 0.2, 0.0])
    assert trust_region_max(G, h) == pytest.approx(9.045, abs=1e-9)  # u = (., 0.025, 0)


def test_step_ratio_sprocedure_is_upper_bound(rng):
    """Two-axis wind: the S-procedure bound is never below sampled worst cases."""
    Q0 = np.eye(6) + 0.1 * np.ones((6, 6))
    Q1 = 2.0 * np.eye(6)
    Acl = 0.5 * rng.standard_normal((6, 6))
    F = [0.3 * rng.standard_normal((6, 2))]
    value = step_ratio(Acl, Q0, 1.0, Q1, 1.0, F)
    eta = _boundary(rng, Q0, 1.0, 5000)
    z = rng.standard_normal((5000, 2))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    nxt = eta @ Acl.T + z @ F[0].T
    assert np.max(np.einsum("ni,ij,nj->n", nxt, np.linalg.inv(Q1), nxt)) <= value + 1e-9


def test_sphere_ellipsoid_distance_vs_surface_sampling(rng):
    for _ in range(10):
        L = rng.standard_normal((3, 3))
        M = L @ L.T + 0.05 * np.eye(3)
        center = rng.standard_normal(3)
        p = center + rng.standard_normal(3) * 4.0
        exact = point_ellipsoid_distance(p, center, M)
        u = rng.standard_normal((200000, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        surface = center + u @ np.linalg.cholesky(M).T
        brute = np.min(np.linalg.norm(surface - p, axis=1))
        if exact == 0.0:
            assert (p - center) @ np.linalg.solve(M, p - center) <= 1.0
        else:
            assert exact <= brute + 1e-12
            assert brute - exact <= 2e-3 * max(1.0, exact)
    # inside -> 0
    assert point_ellipsoid_distance(np.zeros(3), np.zeros(3), np.eye(3)) == 0.0


def test_sum_distance_vs_sampling(rng):
    M = np.diag([0.5, 0.2, 0.1])
    W = np.array([[0.0], [1.0], [0.0]])
    p = np.array([1.5, 1.0, 0.2])
    exact = sum_distance(p, np.zeros(3), M, W, 0.4)
    z = np.linspace(-1, 1, 801)
    brute = min(point_ellipsoid_distance(p - zz * 0.4 * W[:, 0], np.zeros(3), M) for zz in z)
    assert exact <= brute + 1e-9 and brute - exact <= 1e-5


def test_tightened_levels_never_smaller(funnel, rng):
    assert np.all(funnel.c >= funnel.c_solver * (1 - 1e-12))
    alpha = 0.9
    for _ in range(50):
        lam = rng.uniform(0.01, alpha - 0.01)
        c = [rng.uniform(0.05, 1.0)]
        for _ in range(20):
            c.append(rng.uniform(0.01, min(1.0, c[-1] / alpha)))
        c = np.array(c)
        assert np.all(1.0 / tightened_levels(c, alpha, lam) >= c * (1 - 1e-12))


def test_corrupted_funnel_fails(paper, problem, funnel):
    cfg = problem.cfg
    cert = certify_solution(
        paper.scenario,
        cfg,
        funnel.x_nom,
        funnel.u_nom,
        0.5 * funnel.Q,
        funnel.c_solver,
        funnel.gains,
        funnel.lam,
        funnel.w_max,
    )
    assert not cert.certified
    assert any(f.startswith("invariance at step") for f in cert.failures)
    # an indefinite Q (what an inaccurate first-order solve can return) is reported, not raised
    broken = funnel.Q.copy()
    broken[3] = -broken[3]
    cert = certify_solution(
        paper.scenario,
        cfg,
        funnel.x_nom,
        funnel.u_nom,
        broken,
        funnel.c_solver,
        funnel.gains,
        funnel.lam,
        funnel.w_max,
    )
    assert not cert.certified and "Q_3 not positive definite" in cert.failures[0]
    # a larger wind than the funnel was built for also fails
    cert = certify_solution(
        paper.scenario,
        cfg,
        funnel.x_nom,
        funnel.u_nom,
        funnel.Q,
        funnel.c_solver,
        funnel.gains,
        funnel.lam,
        1.5,
    )
    assert not cert.certified


def test_funnel_tables(funnel, tmp_path):
    frame = funnel.to_dataframe()
    assert list(frame.columns) == [
        "k",
        "t",
        "c",
        "volume",
        "pos_semi_axis_max",
        "clearance_min",
        "thrust_margin_min",
        "step_check",
    ]
    assert len(frame) == len(funnel.t) and frame["step_check"].max() <= 1 + 1e-9
    funnel.to_npz(tmp_path / "f.npz")
    data = np.load(tmp_path / "f.npz")
    assert data["Q"].shape == (21, 6, 6) and data["gains"].shape == (20, 3, 6)
    assert data["F"].shape == (6, 1) and str(data["channel"]) == "drift"
    assert isinstance(funnel.certificate.to_dataframe(), pd.DataFrame)


def test_wind_too_large_reports_reason(problem):
    outcome = line_search(problem, 20.0, np.array([LAM]))
    assert outcome.funnel is None
    assert "w_max=20" in outcome.reason and "CLARABEL" in outcome.reason


def test_thesis_variant_not_certified(paper, margin_nominal):
    x, u = margin_nominal
    comparison = thesis_funnel(paper.scenario, x, u, FunnelConfig())
    summary = comparison.summary()
    assert summary["certified"] is False
    if comparison.funnel is not None:
        assert summary["max_spectral_radius"] > 1.0  # unstable on the sampled system
        assert summary["n_failures"] > 0


def test_force_channels_cover_varying_wind(paper):
    scenario = dataclasses.replace(paper.scenario, wind_channel="force")
    cfg = FunnelConfig(wind_class="varying")
    F = disturbance_channels(scenario, cfg, 1.0)
    assert len(F) == 2
    zoh = disturbance_channels(scenario, FunnelConfig(), 1.0)[0]
    # a constant wind is one point of the two-channel set
    assert np.allclose(F[0] + F[1], zoh)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("alpha", 1.0),
        ("alpha", 0.0),
        ("lambda_grid", 0),
        ("w_max", -1.0),
        ("objective", "x"),
        ("wind_axes", ""),
        ("wind_axes", "yy"),
        ("wind_axes", "xw"),
        ("wind_axes", [[0.0, 1.0, 0.0]]),
    ],
)
def test_config_rejects(key, value):
    with pytest.raises(ConfigError, match=f"funnel.{key}") as err:
        from_mapping(FunnelConfig, {key: value}, "funnel")
    assert "\n" not in str(err.value)


def test_wind_basis_is_identity_columns_in_axis_order():
    assert np.array_equal(wind_basis(FunnelConfig()), [[0.0], [1.0], [0.0]])
    assert np.array_equal(wind_basis(FunnelConfig(wind_axes="zx")), np.eye(3)[:, [0, 2]])
    assert np.array_equal(wind_basis(FunnelConfig(wind_axes="yzx")), np.eye(3))
    with pytest.raises(ConfigError, match="wind_axes: must be distinct letters"):
        FunnelConfig(wind_axes=((0.0, 1.0, 0.0),))


def test_study_writes_and_fails_cleanly(paper, tmp_path):
    from jaxscp.funnel import section
    from jaxscp.study import Study, StudyFailed, run_study

    cfg = FunnelConfig(lambda_grid=2, thesis_variant=False, nominal_margin=MARGIN)
    study = Study(name="f", scenario=paper.scenario, scp=paper.scp, sections={"funnel": cfg})
    folder = run_study(study, tmp_path)
    data = np.load(folder / "funnel.npz")
    assert bool(data["certified"]) and float(data["w_max"]) == 1.0
    assert (folder / "figures" / "funnel_xy.png").exists()
    assert (folder / "figures" / "funnel_xz.png").exists()
    assert list(pd.read_csv(folder / "funnel.csv").columns)[0] == "k"
    with pytest.raises(ConfigError, match="init_pos_radius"):
        section.validate(dataclasses.replace(cfg, init_pos_radius=2.0), paper.scenario)
    bad = dataclasses.replace(cfg, w_max=20.0, lambda_grid=1, bisect_wind=False)
    section.validate(bad, paper.scenario)
    with pytest.raises(StudyFailed, match="funnel"):
        run_study(dataclasses.replace(study, name="bad", sections={"funnel": bad}), tmp_path)
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_funnel_study_file(tmp_path):
    from pathlib import Path

    from jaxscp.study import load_study, run_study

    study = load_study(Path(__file__).parent.parent / "studies" / "funnel.toml")
    folder = run_study(study, tmp_path)
    data = np.load(folder / "funnel.npz")
    assert bool(data["certified"])


def test_tube_objective_certifies_tighter(paper, margin_nominal, funnel):
    x, u = margin_nominal
    tube = FunnelProblem(paper.scenario, x, u, FunnelConfig(objective="tube", constrain_between=0))
    outcome = line_search(tube, 1.0, np.array([0.6045]))
    assert outcome.funnel is not None and outcome.funnel.certified, outcome.reason
    semi = outcome.funnel.to_dataframe()["pos_semi_axis_max"]
    assert semi.iloc[1:].max() < funnel.to_dataframe()["pos_semi_axis_max"].iloc[1:].max()


def test_two_axis_wind_certifies_at_the_paper_bound(paper, margin_nominal, rng):
    """Wind along x and y, w_max = 1: certified without bisection, and sampled initial states
    on the certified sets' boundaries with winds on the bound never escape."""
    x, u = margin_nominal
    cfg = FunnelConfig(wind_axes="xy", constrain_between=0, lambda_grid=2)
    outcome, _ = synthesize(paper.scenario, x, u, cfg)
    assert outcome.funnel is not None and outcome.reason == "", outcome.reason
    funnel = outcome.funnel
    assert funnel.w_max == 1.0 and funnel.certified and funnel.F.shape == (6, 2)
    cert = funnel.certificate
    assert np.max(cert.step_check) <= 1 + 1e-9
    step = zoh_map(paper.scenario)
    angle = rng.uniform(0.0, 2 * np.pi, 600)
    zeta = np.column_stack([np.cos(angle), np.sin(angle)])  # ||zeta|| = 1 in the xy plane
    for k in range(len(funnel.gains)):
        Acl = step.A + step.B @ funnel.gains[k]
        eta = _boundary(rng, funnel.Q[k], cert.levels[k], 600)
        nxt = eta @ Acl.T + zeta @ funnel.F.T
        ratio = np.einsum("ni,ij,nj->n", nxt, np.linalg.inv(funnel.Q[k + 1]), nxt)
        assert np.max(ratio / cert.levels[k + 1]) <= cert.step_check[k] + 1e-9


def test_ratio_failure_shows_the_excess(paper, problem, funnel):
    """A level lowered so that step 0's ratio is 1 + 3e-7 exactly: the message shows it."""
    cert = funnel.certificate
    levels = cert.levels.copy()
    levels[1] *= cert.step_check[0] / (1 + 3e-7)  # the step-0 sup does not depend on s_1
    bad = certify_solution(
        paper.scenario,
        problem.cfg,
        funnel.x_nom,
        funnel.u_nom,
        funnel.Q,
        funnel.c_solver,
        funnel.gains,
        funnel.lam,
        funnel.w_max,
        levels=levels,
    )
    assert bad.failures == (f"invariance at step 0: ratio {bad.step_check[0]:.10g} > 1 + 1e-09",)
    shown = float(re.search(r"ratio (\S+) >", bad.failures[0]).group(1))
    assert shown - 1 == pytest.approx(3e-7, rel=1e-6)
    assert bad.reason == f"step ratio {shown:.10g} > 1 + 1e-09 at step 0"
    assert cert.reason == ""


def _entries(reason):
    """The per-bound entries of a synthesis reason: [(w_max, text)]."""
    tried = reason.split(", tried ", 1)[1]
    out = []
    for entry in tried.split("; "):
        head, text = entry.split(": ", 1)
        out.append((float(head.removeprefix("w_max=")), text))
    return out


def test_bisection_reason_names_every_bound(paper):
    """Nominal with radii + 0.6 m and no obstacle LMIs between nodes: w_max = 1 solves but the
    certificate finds the tube inside an obstacle between nodes; the reason names every bound
    the bisection tried (those the solve records hold), each with its outcome."""
    x, u = _nominal(paper, 0.6)
    cfg = FunnelConfig(constrain_between=0, lambda_grid=1, bisect_steps=2)
    outcome, problem = synthesize(paper.scenario, x, u, cfg)
    assert outcome.funnel is not None and outcome.funnel.w_max < 1.0
    entries = _entries(outcome.reason)
    bounds = list(dict.fromkeys(r.w_max for r in outcome.solves))  # in the order tried
    assert [w for w, _ in entries] == bounds and len(bounds) == 1 + cfg.bisect_steps
    certified = [w for w, text in entries if text.startswith("certified")]
    assert max(certified) == outcome.funnel.w_max
    assert f"largest certified bound {outcome.funnel.w_max:.4g}" in outcome.reason
    assert all(w > outcome.funnel.w_max for w, t in entries if not t.startswith("certified"))
    # the binding check named for w_max = 1 is the certificate's worst failing clearance
    text = dict(entries)[1.0]
    match = re.search(r"clearance (\S+) m < 0 inside interval (\d+)", text)
    assert text.startswith("not certified") and match, text
    problem.solve(float(cfg.lambdas()[0]), 1.0)
    Q, c, gains = problem.solution()
    cert = certify_solution(paper.scenario, cfg, x, u, Q, c, gains, float(cfg.lambdas()[0]), 1.0)
    k = int(match.group(2))
    assert cert.clearance_between[k] == np.min(cert.clearance_between) < 0
    assert float(match.group(1)) == pytest.approx(cert.clearance_between[k], rel=1e-3)


def test_failed_synthesis_names_every_bound(paper, margin_nominal):
    """Wind far beyond what the funnel can take: every bound of the bisection is named with the
    solver's status."""
    x, u = margin_nominal
    cfg = FunnelConfig(w_max=20.0, constrain_between=0, lambda_grid=1, bisect_steps=2)
    outcome, _ = synthesize(paper.scenario, x, u, cfg)
    assert outcome.funnel is None and outcome.reason.startswith("no bound certified")
    entries = _entries(outcome.reason)
    assert [w for w, _ in entries] == [20.0, 10.0, 5.0]
    statuses = {r.w_max: r.status for r in outcome.solves}
    for w, text in entries:
        assert text == f"solver CLARABEL status {statuses[w]} for every lambda (1 tried)"
    assert "\n" not in outcome.reason
