import numpy as np
import pytest
import scipy.stats

from jaxscp.montecarlo.stats import (
    ESCAPE_TOL,
    SUMMARY_COLUMNS,
    clopper_pearson,
    clopper_pearson_upper,
    summary_row,
    summary_table,
)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (10, 10), (3, 1000), (0, 10000)])
def test_clopper_pearson_matches_beta_quantiles(k, n):
    low, high = clopper_pearson(k, n)
    want_low = 0.0 if k == 0 else scipy.stats.beta.ppf(0.025, k, n - k + 1)
    want_high = 1.0 if k == n else scipy.stats.beta.ppf(0.975, k + 1, n - k)
    assert low == pytest.approx(want_low, rel=1e-10, abs=1e-15)
    assert high == pytest.approx(want_high, rel=1e-10, abs=1e-15)
    assert low <= k / n <= high


def test_clopper_pearson_zero_of_n_rule_of_three():
    # 0 of n: the upper bound is 1 - 0.025^(1/n), about 3.69 / n for large n
    assert clopper_pearson(0, 10000)[1] == pytest.approx(1 - 0.025 ** (1 / 10000), rel=1e-9)
    with pytest.raises(ValueError):
        clopper_pearson(3, 0)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (9, 10), (3, 1000), (0, 10**7)])
def test_one_sided_upper_bound_is_the_beta_quantile(k, n):
    # P(K <= k | p = bound) = 0.05: the binomial tail at the bound is exactly 1 - confidence
    bound = clopper_pearson_upper(k, n)
    assert scipy.stats.binom.cdf(k, n, bound) == pytest.approx(0.05, rel=1e-8)
    assert clopper_pearson(k, n)[1] > bound  # the two-sided end spends only 2.5 % above


def test_one_sided_zero_failures_in_ten_million():
    # what a zero-failure row cites: 1 - 0.05^(1/n), 3.0e-7 at 1e7
    bound = clopper_pearson_upper(0, 10**7)
    assert bound == pytest.approx(1 - 0.05 ** (1e-7), rel=1e-9)
    assert f"{bound:.1e}" == "3.0e-07"
    assert clopper_pearson_upper(10, 10) == 1.0


def test_summary_row_values():
    n = 200
    rng = np.random.default_rng(0)
    clear = rng.normal(0.5, 0.3, n)
    ratio = np.where(np.arange(n) < 3, 1.2, 0.5)
    ratio[3] = 1.0 + ESCAPE_TOL / 2  # on the boundary: not an escape
    m = dict(
        fuel=rng.uniform(190, 210, n),
        terminal_error=rng.uniform(0, 1, n),
        min_clearance_path=clear,
        collided=clear < 0,
        saturated=np.arange(n) % 4 == 0,
        ratio_max_after_start=ratio,
    )
    row = summary_row("funnel", "constant", "drift", 1.0, m, funnel=True)
    assert row["collisions"] == int(np.sum(clear < 0))
    assert row["min_clearance_min"] == clear.min()
    assert row["min_clearance_p05"] == pytest.approx(np.quantile(clear, 0.05))
    assert row["saturation_rate"] == 0.25
    assert row["escapes"] == 3
    assert row["escape_cp95_two_sided_high"] == pytest.approx(clopper_pearson(3, n)[1])
    assert row["escape_cp95_one_sided_high"] == pytest.approx(clopper_pearson_upper(3, n))
    low, high = clopper_pearson(row["collisions"], n)
    assert (row["collision_cp95_two_sided_low"], row["collision_cp95_two_sided_high"]) == (
        low,
        high,
    )
    assert row["ratio_max"] == 1.2
    table = summary_table([row, summary_row("lqr", "constant", "drift", 1.0, m, funnel=False)])
    assert tuple(table.columns) == SUMMARY_COLUMNS
    assert table["escapes"].isna().tolist() == [False, True]
