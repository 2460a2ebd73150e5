"""The comparisons paragraph and the rare-event tables read their CSVs: numbers, orientation
and grouping checked against frames written here by hand."""

import pandas as pd

from jaxscp import report


def row(wind_class, a, b, a_only, b_only, holm, fuel, low, high, n=16):
    return dict(
        wind_class=wind_class,
        strategy_a=a,
        strategy_b=b,
        n=n,
        collisions_a=a_only + 1,
        collisions_b=b_only + 1,
        a_only=a_only,
        b_only=b_only,
        mcnemar_exact_p=holm / 2,
        mcnemar_holm_p=holm,
        collision_rate_diff=(a_only - b_only) / n,
        fuel_diff_mean=fuel,
        fuel_diff_ci95_low=low,
        fuel_diff_ci95_high=high,
        verdict="",
    )


def test_a_pair_stored_the_other_way_round_is_read_in_the_paragraphs_order():
    """The CSV holds (tracking_scp_margin, receding_scp_warc): the WARC-first sentence swaps
    the discordant counts and negates the fuel difference and its interval."""
    frame = pd.DataFrame(
        [
            row("telegraph", "tracking_scp_margin", "receding_scp_warc", 0, 9, 0.01, -30, -36, -24),
            row("constant", "tracking_scp_margin", "receding_scp_warc", 0, 2, 0.9, 1.0, -2.0, 4.0),
        ]
    )
    text = report.comparisons_paragraph(frame, (("receding_scp_warc", "tracking_scp_margin"),))
    assert text.startswith("- **WARC vs tracking with margin** (16 paired flights per class")
    assert "WARC collides more under telegraph wind (9 flights where only it collides" in text
    assert "against 0; Holm-adjusted exact McNemar p ≤ 0.01)" in text
    # the constant class: not significant, its discordant flights summed in WARC's order
    assert "2 flights where only WARC collides against 0 where only tracking" in text
    assert (
        "WARC spends 30.0 N more fuel per flight than tracking with margin under telegraph" in text
    )
    assert "contains 0 in 1 classes" in text


def test_pairs_absent_from_the_csv_are_left_out_and_every_class_is_said_so():
    frame = pd.DataFrame(
        [
            row(c, "tracking_scp", "tracking_scp_margin", 500 + i, 0, 0.0, -25 - i, -26 - i, -24)
            for i, c in enumerate(["constant", "bang_bang"])
        ]
    )
    text = report.comparisons_paragraph(frame)
    assert text.count("\n") == 0  # one pair of COMPARISON_PAIRS is present
    assert text.startswith("- **tracking with margin vs tracking SCP**")
    assert "tracking SCP collides more in every class (500–501 flights" in text
    assert "p < 1e-300" in text
    assert "spends 25.0–26.0 N more fuel per flight than tracking SCP in every class" in text


def test_is_only_table_shows_the_bounds_and_a_missing_level_bound():
    frame = pd.DataFrame(
        [
            dict(
                strategy="funnel",
                wind_class="constant",
                event="escape",
                certificate_covers=True,
                is_failures=0,
                is_samples=20000,
                is_search_samples=40000,
                is_estimate=0.0,
                is_mixture_cp95_one_sided_high=2.995e-4,
                is_level_bound=float("nan"),
                is_worst_score=0.03724,
                is_stages=4,
                is_stalled=True,
            )
        ]
    )
    table = report.is_only_table(frame).splitlines()
    assert table[2] == (
        "| the funnel's feedback | constant | escape | yes | 0 / 20000 (+ 40000) | 0 | "
        "≤ 3.0e-04 | — | 0.03724 | 4 (stalled) |"
    )
