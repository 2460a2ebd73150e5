"""The certificate's S-procedure bound for wind along several axes, against independent methods."""

from __future__ import annotations

import numpy as np
import pytest

from jaxscp.funnel.certificate import sprocedure_bound, sprocedure_weights, step_ratio


def _ascent_max(blocks, rng, starts=200, iters=2000):
    """Independent lower bound on sup ||sum_i M_i x_i||^2 over ||x_i|| <= 1: block-wise
    linearised ascent (x_i <- M_i' y / ||M_i' y||, y = M x, monotone for a convex objective)
    from many random starts on the product of spheres; the best value reached."""
    M = np.hstack(blocks)
    cuts = np.cumsum([0] + [b.shape[1] for b in blocks])
    X = rng.standard_normal((starts, M.shape[1]))
    for _ in range(iters):
        Y = X @ M.T @ M  # the gradient / 2 of ||M x||^2 in x
        for a, b in zip(cuts[:-1], cuts[1:]):
            X[:, a:b] = Y[:, a:b] / np.linalg.norm(Y[:, a:b], axis=1, keepdims=True)
    return float(np.max(np.sum((X @ M.T) ** 2, axis=1)))


def _dense_bound(blocks, mu):
    """lambda_max(D M'M D), D = diag(1 / sqrt(mu_i)) per block: the S-procedure bound in the
    stacked (not the output) space, for mu on the simplex."""
    M = np.hstack(blocks)
    d = np.repeat(1.0 / np.sqrt(np.asarray(mu, float)), [b.shape[1] for b in blocks])
    return float(np.linalg.eigvalsh(d[:, None] * (M.T @ M) * d[None, :])[-1])


def _random_case(rng, axes):
    """(Acl, Q0, s0, Q1, s1, channels) of a random 4-state step with wind channels of `axes`."""
    n = 4
    L0, L1 = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    Q0, Q1 = L0 @ L0.T + 0.2 * np.eye(n), L1 @ L1.T + 0.2 * np.eye(n)
    Acl = 0.6 * rng.standard_normal((n, n))
    channels = [rng.uniform(0.1, 1.0) * rng.standard_normal((n, m)) for m in axes]
    return Acl, Q0, rng.uniform(0.5, 2.0), Q1, rng.uniform(0.5, 2.0), channels


def _as_blocks(Acl, Q0, s0, Q1, s1, channels):
    """The step's blocks in the variables eta = sqrt(s0) R0 u, zeta_i, measured by Q1 / s1:
    sup of ||sum M_i x_i||^2 over unit balls equals the step ratio's sup."""
    R0 = np.linalg.cholesky(Q0) * np.sqrt(s0)
    W = np.linalg.cholesky(np.linalg.inv(Q1)).T / np.sqrt(s1)  # ||W v||^2 = v' Q1^-1 v / s1
    return [W @ Acl @ R0, *(W @ F for F in channels)]


@pytest.mark.parametrize("axes", [(2,), (3,), (2, 2)])
def test_bound_against_the_sampled_sup(rng, axes):
    """Wind channels along 2 or 3 axes (one channel, or two for varying force wind): never below
    the sampled sup; equal to it wherever the top eigenvalue at the weights is simple (then the
    S-procedure is exact: x_i = M_i' v / (mu_i sqrt(bound)) attains it), as generically."""
    tight = 0
    for _ in range(4):
        case = _random_case(rng, axes)
        value = step_ratio(*case)
        blocks = _as_blocks(*case)
        sampled = _ascent_max(blocks, rng)
        assert sampled <= value * (1 + 1e-12)
        mu = sprocedure_weights(blocks)
        top = np.linalg.eigvalsh(sum(b @ b.T / m for b, m in zip(blocks, mu)))[-2:]
        if top[1] - top[0] > 1e-6 * top[1]:
            tight += 1
            assert value <= sampled * (1 + 1e-11)
    assert tight >= 2


def test_closed_forms_with_three_blocks(rng):
    """Orthogonal output ranges: sup = sum_i ||M_i||^2 (a kink of the bound at the optimum);
    one shared output direction: sup = (sum_i ||M_i||)^2. The bound is tight for both."""
    U, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    blocks = [
        U[:, :2] @ rng.standard_normal((2, 6)),
        U[:, 2:4] @ rng.standard_normal((2, 2)),
        1e-3 * U[:, 4:] @ rng.standard_normal((2, 2)),
    ]
    exact = sum(np.linalg.norm(b, 2) ** 2 for b in blocks)
    assert sprocedure_bound(blocks, sprocedure_weights(blocks)) == pytest.approx(exact, rel=1e-11)
    e = U[:, 0]
    sizes = [3.0, 0.5, 0.02]
    blocks = [g * np.outer(e, rng.standard_normal(m)) for g, m in zip(sizes, (6, 2, 3))]
    exact = sum(np.linalg.norm(b, 2) for b in blocks) ** 2
    assert sprocedure_bound(blocks, sprocedure_weights(blocks)) == pytest.approx(exact, rel=1e-11)
    # through step_ratio: Q0 = Q1 = I, s0 = s1 = 1 leave the blocks as they are
    value = step_ratio(blocks[0], np.eye(6), 1.0, np.eye(6), 1.0, blocks[1:])
    assert value == pytest.approx(exact, rel=1e-11)


def _grid_min(f, points=2001, levels=5):
    """min of a convex f on (0, 1) by nested grids, each zoomed to the best point's neighbours."""
    lo, hi, best = 0.0, 1.0, np.inf
    for _ in range(levels):
        p = np.linspace(lo, hi, points)
        values = np.array([f(q) if 0.0 < q < 1.0 else np.inf for q in p])
        i = int(np.argmin(values))
        best = min(best, float(values[i]))
        lo, hi = p[max(i - 1, 0)], p[min(i + 1, points - 1)]
    return best


@pytest.mark.parametrize("scale", [1.0, 1e-3, 30.0])
def test_two_block_minimiser_matches_a_fine_grid(rng, scale):
    """The weights found give the grid's minimum of the (dense-form) bound to 1e-9 relative,
    and no grid point does better."""
    G, H = rng.standard_normal((6, 6)), scale * rng.standard_normal((6, 2))
    mu = sprocedure_weights([G, H])
    assert mu.sum() == pytest.approx(1.0, abs=1e-15) and np.all(mu > 0)
    found = _dense_bound([G, H], mu)
    grid = _grid_min(lambda p: _dense_bound([G, H], [p, 1.0 - p]))
    assert found <= grid * (1 + 1e-12)
    assert grid <= found * (1 + 1e-9)
    # step_ratio reports the bound at those weights (Q0 = Q1 = I, s0 = s1 = 1)
    assert step_ratio(G, np.eye(6), 1.0, np.eye(6), 1.0, [H]) == pytest.approx(found, rel=1e-12)


def test_bound_is_valid_at_any_weights(rng):
    """Any mu on the simplex (not only the minimiser) bounds the sampled sup; a zero block
    needs no weight, a nonzero one does."""
    blocks = [rng.standard_normal((5, 5)), rng.standard_normal((5, 2)), rng.standard_normal((5, 2))]
    sampled = _ascent_max(blocks, rng, starts=200, iters=1000)
    for _ in range(20):
        mu = rng.dirichlet(np.ones(3))
        assert sampled <= sprocedure_bound(blocks, mu) * (1 + 1e-12)
        assert sprocedure_bound(blocks, mu) == pytest.approx(_dense_bound(blocks, mu), rel=1e-12)
    with_zero = [*blocks[:2], np.zeros((5, 2))]
    mu = sprocedure_weights(with_zero)
    assert mu[2] == 0.0
    assert sprocedure_bound(with_zero, mu) == pytest.approx(
        sprocedure_bound(blocks[:2], sprocedure_weights(blocks[:2])), rel=1e-12
    )
    assert sprocedure_bound(blocks, [0.5, 0.5, 0.0]) == np.inf
