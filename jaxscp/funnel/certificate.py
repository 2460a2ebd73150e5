"""Solver-independent certificate of a discrete-time funnel.

Closed loop (shared with the simulator): in interval k the force is the nominal FOH ramp plus
K_k eta_k held over the interval, so eta_{k+1} = (A + B K_k) eta_k + d_k exactly, with (A, B)
the ZOH map and d_k in the disturbance set D = {sum_i F_i zeta_i : ||zeta_i|| <= 1}.

The certificate never trusts the solver: it recomputes the tightened levels
s_0 = 1/c_0, s_{k+1} = (alpha - lambda) s_k + lambda and checks, with the gains fixed, that
  * sup over eta in {eta' Q_k^-1 eta <= s_k}, d in D of V_{k+1}(eta+) <= s_{k+1} (exact
    S-lemma value of a trust-region maximisation; vertices of D when every channel is 1-D,
    otherwise the S-procedure bound at its minimising weights, exact when its top eigenvalue
    there is simple);
  * the position projection s_k Q_k,pp keeps its exact distance from every sphere centre
    >= the radius, at the nodes and at intermediate points of each interval (there the set is
    the image of E_k plus the position part of the wind so far); from every cylinder its
    support-function separation (`jaxscp.obstacles.support_clearance`, a lower bound on the
    distance, the distance itself at its best direction) >= 0;
  * the worst-case control over E_k at both ends of the FOH ramp stays in the actuator limits.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.optimize

from jaxscp.config import Scenario
from jaxscp.dynamics import intra_interval_maps, zoh_map
from jaxscp.metrics import sphere_arrays

TOL = 1e-9  # relative slack of the ratio checks (floating point only)
RTOL = 4 * np.finfo(float).eps


def trust_region_max(G: np.ndarray, h: np.ndarray) -> float:
    """max ||G u + h||^2 over ||u|| <= 1, by the exact S-lemma dual (an upper bound for any
    multiplier, tight at the minimiser): min_{mu >= l_max} mu + h'h + b'(mu I - G'G)^-1 b."""
    M = G.T @ G
    b = G.T @ h
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    beta2 = (V.T @ b) ** 2
    lmax = float(lam[-1])
    hh = float(h @ h)
    nb = float(np.sqrt(beta2.sum()))
    if nb == 0.0:
        return lmax + hh

    def phi(mu: float) -> float:
        return float(np.sum(beta2 / (mu - lam) ** 2)) - 1.0

    lo = lmax + 1e-14 * max(1.0, abs(lmax))
    hi = lmax + nb * (1.0 + 1e-9) + 1e-300
    while phi(hi) > 0.0:
        hi = lmax + 2.0 * (hi - lmax)
    if phi(lo) <= 0.0:  # hard case: the dual is minimised at the spectral boundary
        mu = lmax
        keep = lam < lmax - 1e-12 * max(1.0, abs(lmax))
        rest = float(np.sum(beta2[keep] / (mu - lam[keep])))
        # terms with lam == lmax have beta ~ 0; bound them at `lo` so the value stays an upper bound
        rest += float(np.sum(beta2[~keep])) / (lo - lmax)
        return mu + hh + rest
    mu = scipy.optimize.brentq(phi, lo, hi, xtol=1e-300, rtol=RTOL, maxiter=500)
    return float(mu + hh + np.sum(beta2 / (mu - lam)))


def point_ellipsoid_distance(p: np.ndarray, center: np.ndarray, M: np.ndarray) -> float:
    """Exact Euclidean distance from point p to {x : (x - center)' M^-1 (x - center) <= 1}."""
    a2, V = np.linalg.eigh(0.5 * (M + M.T))
    return _distance(np.maximum(a2, 1e-300), V.T @ (np.asarray(p, float) - center))


def _distance(a2: np.ndarray, y: np.ndarray) -> float:
    """Distance from y to {x : sum x_i^2 / a2_i <= 1} (principal axes)."""
    a, yy = [float(v) for v in a2], [float(v) for v in y]
    if sum(yi * yi / ai for ai, yi in zip(a, yy)) <= 1.0:
        return 0.0
    ay2 = [ai * yi * yi for ai, yi in zip(a, yy)]

    def g(t: float) -> float:  # decreasing in t; its root gives the closest point
        return sum(c / ((ai + t) * (ai + t)) for c, ai in zip(ay2, a)) - 1.0

    hi = math.sqrt(sum(yi * yi for yi in yy) * max(a)) * (1.0 + 1e-9)  # g(hi) <= 0
    while g(hi) > 0.0:
        hi *= 2.0
    t = scipy.optimize.brentq(g, 0.0, hi, xtol=1e-300, rtol=RTOL, maxiter=500)
    return math.sqrt(sum((yi * t / (ai + t)) ** 2 for ai, yi in zip(a, yy)))


def sum_distance(
    p: np.ndarray, center: np.ndarray, M: np.ndarray, W: np.ndarray, rho: float
) -> float:
    """Lower bound on the distance from p to ellipsoid(center, M) + {rho W z : ||z|| <= 1}.

    One-axis W: golden-section search of the convex distance along the segment, minus the
    Lipschitz bound rho * (final bracket width), so the result never exceeds the exact value
    and is within ~1e-7 rho of it. Several axes: the triangle bound dist(p, E) - rho."""
    a2, V = np.linalg.eigh(0.5 * (M + M.T))
    a2 = np.maximum(a2, 1e-300)
    y0 = V.T @ (np.asarray(p, float) - center)
    if rho == 0.0:
        return _distance(a2, y0)
    if W.shape[1] > 1:
        return max(0.0, _distance(a2, y0) - rho)
    w = rho * (V.T @ W[:, 0])

    def f(z: float) -> float:
        return _distance(a2, y0 - z * w)

    lo, hi = -1.0, 1.0
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = f(x1), f(x2)
    best = min(f(lo), f(hi), f1, f2)
    while hi - lo > 1e-7:
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = f(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = f(x2)
        best = min(best, f1, f2)
    return max(0.0, best - float(np.linalg.norm(w)) * (hi - lo))


def min_clearance(
    centers: np.ndarray, radii: np.ndarray, p: np.ndarray, M: np.ndarray, W: np.ndarray, rho: float
) -> float:
    """min_j sum_distance(centre_j, ...) - radius_j, the spheres visited best-bound first (the
    bound dist(p, centre) - radius - max semi-axis - rho) and pruned once it cannot win."""
    reach = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (M + M.T))[-1], 0.0))) + rho
    bounds = np.linalg.norm(centers - p, axis=1) - radii - reach
    best = np.inf
    for j in np.argsort(bounds):
        if bounds[j] >= best:
            break
        best = min(best, sum_distance(centers[j], p, M, W, rho) - radii[j])
    return best


def tightened_levels(c: np.ndarray, alpha: float, lam: float) -> np.ndarray:
    """s_0 = 1/c_0, s_{k+1} = (alpha - lambda) s_k + lambda."""
    s = np.empty(len(c))
    s[0] = 1.0 / c[0]
    for k in range(len(c) - 1):
        s[k + 1] = (alpha - lam) * s[k] + lam
    return s


def step_ratio(
    Acl: np.ndarray, Q0: np.ndarray, s0: float, Q1: np.ndarray, s1: float, channels: list
) -> float:
    """sup V_{k+1}(Acl eta + d) / s1 over eta' Q0^-1 eta <= s0 and d in the disturbance set."""
    L1 = np.linalg.cholesky(np.linalg.inv(0.5 * (Q1 + Q1.T)))  # Q1^-1 = L1 L1'
    R0 = np.linalg.cholesky(0.5 * (Q0 + Q0.T)) * np.sqrt(s0)  # eta = R0 u, ||u|| <= 1
    G = L1.T @ Acl @ R0
    Hs = [L1.T @ F for F in channels]
    if all(H.shape[1] == 1 for H in Hs):
        worst = 0.0
        for signs in itertools.product((-1.0, 1.0), repeat=len(Hs)):
            h = sum(sg * H[:, 0] for sg, H in zip(signs, Hs)) if Hs else np.zeros(G.shape[0])
            worst = max(worst, trust_region_max(G, h))
        return worst / s1
    blocks = [G, *Hs]  # the S-procedure over the blocks of (u, zeta_1, ...)
    return sprocedure_bound(blocks, sprocedure_weights(blocks)) / s1


def sprocedure_bound(blocks: list[np.ndarray], mu: np.ndarray) -> float:
    """Upper bound on sup ||sum_i M_i x_i||^2 over ||x_i|| <= 1, valid for every mu >= 0:
    sum(mu) lambda_max(sum_i M_i M_i' / mu_i), i.e. lambda_max(D M'M D) with M = [M_1 ...] and
    D = diag(1 / sqrt(mu_i)) when mu lies on the simplex; inf if mu_i = 0 on a nonzero block."""
    S = np.zeros((blocks[0].shape[0],) * 2)
    for M, m in zip(blocks, np.asarray(mu, float)):
        A = M @ M.T
        if np.any(A):
            if not m > 0:
                return np.inf
            S += A / m
    return float(np.linalg.eigvalsh(0.5 * (S + S.T))[-1]) * float(np.sum(mu))


def sprocedure_weights(blocks: list[np.ndarray], tol: float = 1e-12) -> np.ndarray:
    """Simplex weights mu minimising sprocedure_bound(blocks, mu) to `tol` relative (zero blocks
    get mu_i = 0).

    In stick-breaking logits (mu_1 = sigmoid(t_1), the rest share 1 - mu_1 alike) the bound is a
    sum of PSD matrices times exponentials of linear forms under lambda_max: convex, with
    |d bound / d t_j| <= bound. So nested golden-section searches (partial minimisation keeps
    convexity) to width `tol` in t are within about `tol` relative of the minimum, kinks too."""
    As = [M @ M.T for M in blocks]
    gains = [float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (A + A.T))[-1], 0.0))) for A in As]
    live = [i for i, (A, g) in enumerate(zip(As, gains)) if np.any(A) and g > 0]
    mu = np.zeros(len(blocks))
    if len(live) <= 1:
        mu[live[0] if live else 0] = 1.0
        return mu
    zero = np.zeros_like(As[0])
    _, nu = _nested_min([As[i] for i in live], [gains[i] for i in live], zero, 1.0, tol)
    mu[live] = nu
    return mu


T_CAP = 64.0  # |logit| cap: every weight searched is at least sigmoid(-64), about 1.6e-28


def _nested_min(
    As: list[np.ndarray], gains: list[float], C: np.ndarray, scale: float, tol: float
) -> tuple[float, np.ndarray]:
    """(min, argmin) over nu on the simplex of lambda_max(C + scale * sum_i A_i / nu_i)."""
    if len(As) == 1:
        S = C + scale * As[0]
        return float(np.linalg.eigvalsh(0.5 * (S + S.T))[-1]), np.ones(1)

    def f(t: float) -> tuple[float, np.ndarray]:
        inv_p, inv_q = 1.0 + math.exp(-t), 1.0 + math.exp(t)  # 1 / nu_1 and 1 / (1 - nu_1)
        value, rest = _nested_min(As[1:], gains[1:], C + scale * inv_p * As[0], scale * inv_q, tol)
        return value, np.concatenate([[1.0 / inv_p], rest / inv_q])

    t0 = math.log(gains[0] / sum(gains[1:]))  # weights ~ sqrt of the blocks' sizes to start
    return _golden_convex(f, min(max(t0, -T_CAP), T_CAP), tol)


def _golden_convex(f: Callable, t0: float, tol: float) -> tuple[float, np.ndarray]:
    """Best (value, payload) of a convex f(t) -> (value, payload) on [-T_CAP, T_CAP]: bracket by
    doubling steps from t0, then golden section to width tol."""
    best: list = [np.inf, None]

    def g(t: float) -> float:
        value, payload = f(t)
        if value < best[0]:
            best[:] = [value, payload]
        return value

    def descend(f0: float, d: float) -> tuple[float, float, bool]:
        """Walk from t0 in direction d while g falls: (near, far) end of a bracket, moved."""
        prev, cur, fcur, step, moved = t0, t0, f0, 1.0, False
        while True:
            nxt = min(max(cur + d * step, -T_CAP), T_CAP)
            if nxt == cur:  # at the cap
                return prev, cur, moved
            fn = g(nxt)
            if fn >= fcur:
                return prev, nxt, moved
            prev, cur, fcur, step, moved = cur, nxt, fn, 2.0 * step, True

    f0 = g(t0)
    near, far, moved = descend(f0, 1.0)
    if moved:
        lo, hi = near, far
    else:  # the minimum lies left of `far`
        near_l, far_l, moved_l = descend(f0, -1.0)
        lo, hi = far_l, near_l if moved_l else far
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = g(x1), g(x2)
    while hi - lo > tol:
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = g(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = g(x2)
    return best[0], best[1]


@dataclass(frozen=True, kw_only=True)
class Certificate:
    """Outcome of the independent re-check; arrays per node (K,) or per interval (N,)."""

    certified: bool
    levels: np.ndarray  # (K,), tightened s_k: certified set {eta' Q_k^-1 eta <= s_k}
    step_check: np.ndarray  # (N,), worst V_{k+1}/s_{k+1}; <= 1 when invariant
    clearance_node: np.ndarray  # (K,), m, exact min distance(sphere centre, E_k,pp) - radius
    clearance_between: np.ndarray  # (N,), m, same at intermediate points of interval k
    thrust_margin: np.ndarray  # (N,), N, min over limits of the worst-case slack in interval k
    failures: tuple[str, ...]  # one line per failed check: step and margin
    reason: str  # the failed checks on one line, the worst case of each kind ('' if certified)

    def to_dataframe(self) -> pd.DataFrame:
        N = len(self.step_check)
        pad = np.append
        return pd.DataFrame(
            {
                "k": np.arange(N + 1),
                "level": self.levels,
                "step_check": pad(self.step_check, np.nan),
                "clearance_node": self.clearance_node,
                "clearance_between": pad(self.clearance_between, np.nan),
                "thrust_margin": pad(self.thrust_margin, np.nan),
            }
        )


def thrust_margins(
    scenario: Scenario, u0: np.ndarray, u1: np.ndarray, K: np.ndarray, shape: np.ndarray
) -> float:
    """Worst-case slack (N) of u + K eta, eta in {eta' shape^-1 eta <= 1}, at both ramp ends."""
    KQK = K @ shape @ K.T
    reach = np.sqrt(np.maximum(np.diag(KQK), 0.0))
    hi, lo = np.array(scenario.u_max), np.array(scenario.u_min)
    margin = np.inf
    R = np.linalg.cholesky(0.5 * (shape + shape.T))
    for u in (u0, u1):
        margin = min(margin, float(np.min(hi - u - reach)), float(np.min(u - reach - lo)))
        if scenario.thrust_max is not None:
            worst = np.sqrt(trust_region_max(K @ R, u))
            margin = min(margin, scenario.thrust_max - worst)
    return margin


def certify(
    scenario: Scenario,
    x_nom: np.ndarray,
    u_nom: np.ndarray,
    Q: np.ndarray,
    c: np.ndarray,
    gains: np.ndarray,
    channels: list,
    alpha: float,
    lam: float,
    wind_axes: np.ndarray,
    between_radius: Callable[[float], float],
    points_per_interval: int = 8,
    levels: np.ndarray | None = None,
) -> Certificate:
    """Re-check a funnel with its gains fixed (see the module docstring).

    channels: the disturbance matrices F_i (6, m_i) of one interval; wind_axes W (3, m);
    between_radius(tau) gives the radius of the wind's position displacement after tau;
    `levels` replaces the tightened levels (to check a funnel's own claimed sets).
    """
    N = len(gains)
    s = tightened_levels(np.asarray(c, float), alpha, lam) if levels is None else levels
    failures = [
        f"Q_{k} not positive definite (min eigenvalue {e:.3g})"
        for k, e in enumerate(np.linalg.eigvalsh(0.5 * (Q + np.swapaxes(Q, 1, 2)))[:, 0])
        if not e > 0
    ]
    if not np.all(np.isfinite(s) & (s > 0)):
        failures.append("levels not finite and positive")
    if failures:  # nothing else can be evaluated
        nan = np.full(N, np.nan)
        return Certificate(
            certified=False,
            levels=s,
            step_check=np.full(N, np.inf),
            clearance_node=np.full(N + 1, np.nan),
            clearance_between=nan,
            thrust_margin=nan,
            failures=tuple(failures),
            reason=failures[0] + _count(failures),
        )
    step = zoh_map(scenario)
    ratio = np.empty(N)
    thrust = np.empty(N)
    for k in range(N):
        Acl = step.A + step.B @ gains[k]
        ratio[k] = step_ratio(Acl, Q[k], s[k], Q[k + 1], s[k + 1], channels)
        if not ratio[k] <= 1.0 + TOL:
            failures.append(f"invariance at step {k}: ratio {ratio[k]:.10g} > 1 + {TOL:g}")
        thrust[k] = thrust_margins(scenario, u_nom[k], u_nom[k + 1], gains[k], s[k] * Q[k])
        if not thrust[k] >= 0.0:
            failures.append(f"thrust at interval {k}: margin {thrust[k]:.4g} N < 0")
    centers, radii = sphere_arrays(scenario)

    def clearance(p: np.ndarray, M: np.ndarray, rho: float) -> float:
        best = min_clearance(centers, radii, p, M, wind_axes, rho)
        for cylinder in scenario.cylinders:
            best = min(best, cylinder.ellipsoid_clearance(p, M, wind_axes, rho))
        return best

    clear_node = np.full(N + 1, np.inf)
    for k in range(N + 1):
        M = s[k] * Q[k][:3, :3]
        clear_node[k] = clearance(x_nom[k, :3], M, 0.0)
        if not clear_node[k] >= 0.0:
            failures.append(f"clearance at node {k}: {clear_node[k]:.4g} m < 0")
    clear_between = np.full(N, np.inf)
    if points_per_interval > 0 and scenario.obstacles:
        taus = scenario.dt * np.arange(1, points_per_interval + 1) / (points_per_interval + 1)
        inner = intra_interval_maps(scenario, taus)
        zmaps = [zoh_map(scenario, float(t)) for t in taus]
        for k in range(N):
            for j, (tau, zm) in enumerate(zip(taus, zmaps)):
                p_nom = (
                    inner.A[j] @ x_nom[k]
                    + inner.B_minus[j] @ u_nom[k]
                    + inner.B_plus[j] @ u_nom[k + 1]
                    + inner.z[j]
                )[:3]
                Acl = (zm.A + zm.B @ gains[k])[:3]
                M = s[k] * Acl @ Q[k] @ Acl.T
                rho = float(between_radius(tau))
                clear_between[k] = min(clear_between[k], clearance(p_nom, M, rho))
            if not clear_between[k] >= 0.0:
                failures.append(f"clearance inside interval {k}: {clear_between[k]:.4g} m < 0")
    return Certificate(
        certified=not failures,
        levels=s,
        step_check=ratio,
        clearance_node=clear_node,
        clearance_between=clear_between,
        thrust_margin=thrust,
        failures=tuple(failures),
        reason=_reason(ratio, thrust, clear_node, clear_between),
    )


def _count(bad: list | np.ndarray) -> str:
    return f" ({len(bad)} failed)" if len(bad) > 1 else ""


def _reason(
    ratio: np.ndarray, thrust: np.ndarray, clear_node: np.ndarray, clear_between: np.ndarray
) -> str:
    """The failed checks on one line, the worst case of each kind ('' when all pass)."""
    parts = []
    bad = np.flatnonzero(~(ratio <= 1.0 + TOL))
    if len(bad):
        k = bad[np.argmax(np.nan_to_num(ratio[bad], nan=np.inf))]
        parts.append(f"step ratio {ratio[k]:.10g} > 1 + {TOL:g} at step {k}{_count(bad)}")
    for name, values, unit, where in (
        ("thrust margin", thrust, "N", "at interval"),
        ("clearance", clear_node, "m", "at node"),
        ("clearance", clear_between, "m", "inside interval"),
    ):
        bad = np.flatnonzero(~(values >= 0.0))
        if len(bad):
            k = bad[np.argmin(np.nan_to_num(values[bad], nan=-np.inf))]
            parts.append(f"{name} {values[k]:.4g} {unit} < 0 {where} {k}{_count(bad)}")
    return ", ".join(parts)
