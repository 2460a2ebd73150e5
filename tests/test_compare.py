"""Paired strategy comparisons: exact McNemar, paired t intervals and the comparison table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from jaxscp.montecarlo.compare import (
    COMPARISON_COLUMNS,
    compare,
    holm,
    mcnemar_exact,
    paired_difference,
)

COUNTS = [0, 1, 2, 3, 5, 10, 37, 100, 1000, 5000]


@pytest.mark.parametrize("b", COUNTS)
@pytest.mark.parametrize("c", COUNTS)
def test_mcnemar_exact_matches_binomtest_and_is_symmetric(b, c):
    p = mcnemar_exact(b, c)
    want = 1.0 if b + c == 0 else scipy.stats.binomtest(min(b, c), b + c, 0.5).pvalue
    assert p == pytest.approx(want, rel=1e-9, abs=1e-300)
    assert mcnemar_exact(c, b) == p
    assert 0.0 <= p <= 1.0


def test_mcnemar_exact_small_cases_by_hand():
    # 0 of 5 discordant the other way: 2 * 0.5^5; equal counts: no evidence at all
    assert mcnemar_exact(5, 0) == pytest.approx(2 * 0.5**5, rel=1e-14)
    assert mcnemar_exact(1, 0) == 1.0
    assert mcnemar_exact(7, 7) == 1.0
    assert mcnemar_exact(0, 0) == 1.0
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 3)


@pytest.mark.parametrize("n", [2, 3, 10, 500])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_paired_difference_matches_ttest_rel(n, confidence):
    rng = np.random.default_rng(n)
    a = rng.normal(3.0, 1.0, n)
    b = a + rng.normal(-0.2, 0.5, n)
    mean, low, high = paired_difference(a, b, confidence)
    ci = scipy.stats.ttest_rel(a, b).confidence_interval(confidence)
    assert mean == pytest.approx(np.mean(a - b), rel=1e-12)
    assert low == pytest.approx(ci.low, rel=1e-10)
    assert high == pytest.approx(ci.high, rel=1e-10)
    assert low < mean < high


def test_paired_difference_of_a_constant_shift_has_zero_width():
    rng = np.random.default_rng(1)
    # dyadic values: the shift is exact in floating point, so the mean is exactly the constant
    a = rng.integers(0, 4096, 200) / 64.0
    assert paired_difference(a, a + 0.75) == (-0.75, -0.75, -0.75)
    assert paired_difference(a + 0.75, a) == (0.75, 0.75, 0.75)
    # any floats: the shift carries rounding noise, yet still gives zero width
    fuel = rng.uniform(5.0, 50.0, 1000)
    mean, low, high = paired_difference(fuel + 0.3, fuel)
    assert low == mean == high
    assert mean == pytest.approx(0.3, rel=1e-12)


def test_paired_difference_degenerate_and_bad_input():
    assert paired_difference(np.array([2.0]), np.array([0.5])) == (1.5, 1.5, 1.5)
    with pytest.raises(ValueError):
        paired_difference(np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError):
        paired_difference(np.zeros(3), np.zeros(4))


def test_holm_by_hand():
    # sorted 0.01, 0.02, 0.04, 0.3 -> 4*0.01, 3*0.02, max(2*0.04, .06), max(0.3, .08)
    got = holm([0.3, 0.01, 0.04, 0.02])
    np.testing.assert_allclose(got, [0.3, 0.04, 0.08, 0.06], rtol=1e-12)
    np.testing.assert_allclose(holm([0.5, 0.6]), [1.0, 1.0])


def _metrics(rng, n, rate, fuel_mean):
    return {
        "collided": rng.random(n) < rate,
        "fuel": rng.normal(fuel_mean, 1.0, n),
        "terminal_error": rng.random(n),
    }


@pytest.fixture
def per_class():
    rng = np.random.default_rng(7)
    n = 400
    out = {}
    for wind_class, rate in (("constant", 0.05), ("bang_bang", 0.3)):
        out[wind_class] = {
            "open_loop": _metrics(rng, n, rate * 3, 10.0),
            "lqr": _metrics(rng, n, rate, 12.0),
            "tracking_scp": _metrics(rng, 150, rate, 11.0),
            # other initial states, more samples: must not be compared
            "funnel_check": _metrics(rng, 2 * n, rate, 12.0),
        }
    return out


def test_compare_rows_columns_and_skip_funnel_check(per_class):
    table = compare(per_class)
    assert tuple(table.columns) == COMPARISON_COLUMNS
    pairs = [("open_loop", "lqr"), ("open_loop", "tracking_scp"), ("lqr", "tracking_scp")]
    want = [(wc, a, b) for wc in ("constant", "bang_bang") for a, b in pairs]
    assert list(table[["wind_class", "strategy_a", "strategy_b"]].itertuples(index=False)) == want
    assert "funnel_check" not in set(table["strategy_a"]) | set(table["strategy_b"])
    with pytest.raises(ValueError):
        compare(per_class, [("lqr", "funnel_check")])
    with pytest.raises(ValueError):
        compare(per_class, [("lqr", "nope")])


def test_compare_counts_match_crosstab_on_paired_samples(per_class):
    table = compare(per_class).set_index(["wind_class", "strategy_a", "strategy_b"])
    for (wc, a, b), row in table.iterrows():
        ma, mb = per_class[wc][a], per_class[wc][b]
        n = min(len(ma["collided"]), len(mb["collided"]))
        assert row["n"] == n
        assert n == (150 if "tracking_scp" in (a, b) else 400)
        ct = pd.crosstab(
            pd.Series(ma["collided"][:n], name="a"), pd.Series(mb["collided"][:n], name="b")
        ).reindex(index=[False, True], columns=[False, True], fill_value=0)
        assert row["a_only"] == ct.loc[True, False]
        assert row["b_only"] == ct.loc[False, True]
        assert row["collisions_a"] == ct.loc[True].sum()
        assert row["collisions_b"] == ct[True].sum()
        assert row["collision_rate_diff"] == pytest.approx(
            (ct.loc[True].sum() - ct[True].sum()) / n, rel=1e-12
        )
        assert row["mcnemar_exact_p"] == pytest.approx(
            mcnemar_exact(ct.loc[True, False], ct.loc[False, True]), rel=1e-12
        )
        ci = scipy.stats.ttest_rel(ma["fuel"][:n], mb["fuel"][:n]).confidence_interval(0.95)
        assert row["fuel_diff_mean"] == pytest.approx(np.mean(ma["fuel"][:n] - mb["fuel"][:n]))
        assert row["fuel_diff_ci95_low"] == pytest.approx(ci.low, rel=1e-10)
        assert row["fuel_diff_ci95_high"] == pytest.approx(ci.high, rel=1e-10)
    # over all rows: Holm never below the per-row p-value, and open_loop (3x the rate) is worse
    assert (table["mcnemar_holm_p"] >= table["mcnemar_exact_p"]).all()
    row = table.loc[("bang_bang", "open_loop", "lqr")]
    assert row["mcnemar_exact_p"] < 0.05
    assert row["verdict"].startswith("a collides more (p = ")


def test_compare_swapping_a_and_b_flips_signs_and_swaps_counts(per_class):
    ab = compare(per_class, [("open_loop", "lqr"), ("lqr", "tracking_scp")])
    ba = compare(per_class, [("lqr", "open_loop"), ("tracking_scp", "lqr")])
    assert (ab["strategy_a"] == ba["strategy_b"]).all()
    assert (ab["n"] == ba["n"]).all()
    for x, y in (("collisions_a", "collisions_b"), ("a_only", "b_only")):
        assert (ab[x] == ba[y]).all() and (ab[y] == ba[x]).all()
    assert (ab["mcnemar_exact_p"] == ba["mcnemar_exact_p"]).all()
    assert (ab["mcnemar_holm_p"] == ba["mcnemar_holm_p"]).all()
    np.testing.assert_allclose(ab["collision_rate_diff"], -ba["collision_rate_diff"], atol=0)
    np.testing.assert_allclose(ab["fuel_diff_mean"], -ba["fuel_diff_mean"], rtol=1e-12)
    np.testing.assert_allclose(ab["fuel_diff_ci95_low"], -ba["fuel_diff_ci95_high"], rtol=1e-12)
    np.testing.assert_allclose(ab["fuel_diff_ci95_high"], -ba["fuel_diff_ci95_low"], rtol=1e-12)
    for va, vb in zip(ab["verdict"], ba["verdict"]):
        if va.startswith("a collides"):
            assert vb == "b" + va[1:]
        else:
            assert va == vb


def test_compare_verdicts_no_difference_and_no_samples():
    same = {"collided": np.array([True, False, True, False]), "fuel": np.arange(4.0)}
    flipped = {"collided": np.array([False, True, True, False]), "fuel": np.arange(4.0) + 1.0}
    empty = {"collided": np.zeros(0, bool), "fuel": np.zeros(0)}
    table = compare({"constant": {"x": same, "y": flipped, "z": empty}})
    x_y = table.iloc[0]
    assert (x_y["a_only"], x_y["b_only"], x_y["mcnemar_exact_p"]) == (1, 1, 1.0)
    assert x_y["verdict"] == "no significant difference (p = 1)"
    assert (x_y["fuel_diff_mean"], x_y["fuel_diff_ci95_low"], x_y["fuel_diff_ci95_high"]) == (
        -1.0,
        -1.0,
        -1.0,
    )
    x_z = table.iloc[1]
    assert x_z["n"] == 0 and x_z["verdict"] == "no paired samples"
    assert np.isnan(x_z["fuel_diff_mean"]) and np.isnan(x_z["collision_rate_diff"])


def test_compare_verdict_far_below_the_smallest_float():
    hits = {"collided": np.ones(3000, bool), "fuel": np.zeros(3000)}
    safe = {"collided": np.zeros(3000, bool), "fuel": np.zeros(3000)}
    table = compare({"bang_bang": {"open_loop": hits, "lqr": safe}})
    assert table.loc[0, "verdict"] == "a collides more (p < 1e-300)"
    assert compare({}).columns.tolist() == list(COMPARISON_COLUMNS)
