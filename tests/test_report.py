"""Markdown tables of the result CSVs and their refresh between markers."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxscp import report
from jaxscp.montecarlo.stats import SUMMARY_COLUMNS

ROOT = Path(__file__).parent.parent


def summary(**kw):
    row = {c: np.nan for c in SUMMARY_COLUMNS}
    row.update(
        strategy="lqr",
        wind_class="constant",
        n=100,
        collisions=3,
        collision_rate=0.03,
        collision_cp95_two_sided_low=0.00622,
        collision_cp95_two_sided_high=0.0852,
        collision_cp95_one_sided_high=0.0757,
        fuel_mean=199.123,
        fuel_p95=201.0,
        terminal_error_p95=0.5,
        min_clearance_p01=-0.25,
        min_clearance_min=-0.3,
    )
    row.update(kw)
    return pd.DataFrame([row])


def test_montecarlo_row_formats_and_missing_values():
    (line,) = report.montecarlo_table(summary()).splitlines()[2:]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:7] == [
        "lqr",
        "constant",
        "100",
        "3 (0.030, 0.006–0.085; ≤ 7.6e-02)",
        "199.12 / 201.00",
        "0.500",
        "-0.250 / -0.300",
    ]
    assert cells[7:] == ["—", "— / —", "—"]  # no funnel, no adversarial search, no solver
    funnel = summary(escapes=0, escape_cp95_one_sided_high=3.0e-4, ratio_max=0.96, solver_flagged=2)
    cells = report.montecarlo_table(funnel).splitlines()[2].strip("|").split("|")
    assert cells[7].strip() == "0 (≤ 3.0e-04), 0.9600" and cells[9].strip() == "2"
    outside = summary(escapes=9, escape_cp95_one_sided_high=0.1, ratio_max=2.0)
    outside["certificate_covers"] = False
    cells = report.montecarlo_table(outside).splitlines()[2].strip("|").split("|")
    assert cells[7].strip() == "9 (≤ 1.0e-01), 2.0000, not covered by the certificate"


def strategy_row(**kw):
    row = dict(
        strategy="lqr",
        fuel=198.9012,
        fuel_integral=79.5476,
        node_violation=1.14963,
        min_clearance_node=-0.595086,
        min_clearance_path=-0.735116,
        collided=True,
        terminal_error=1.01045,
        max_thrust=10.3815,
    )
    row.update(kw)
    return row


def test_strategies_row_formats_and_thesis_column():
    other = strategy_row(
        strategy="new_strategy",
        fuel=1.0,
        fuel_integral=2.0,
        node_violation=0.0,
        min_clearance_node=0.5,
        min_clearance_path=0.25,
        collided=False,
        terminal_error=0.0,
        max_thrust=3.0,
    )
    frame = pd.DataFrame([strategy_row(), other])
    lines = report.strategies_table(frame, report.THESIS_FUEL_VIOLATION).splitlines()
    assert lines[2] == (
        "| lqr | 198.90 | 79.55 | 1.150 | -0.595 / -0.735 | yes | 1.010 | 10.38 | 214.04 / 2.99 |"
    )
    assert lines[3].endswith("| no | 0.000 | 3.00 | — |")  # not in the thesis
    assert "thesis" not in report.strategies_table(frame).splitlines()[0]


def test_replace_between_keeps_the_rest_and_needs_both_markers():
    text = "a\n<!-- T -->\nold\n<!-- /T -->\nb\n"
    assert report.replace_between(text, "T", "new") == "a\n<!-- T -->\nnew\n<!-- /T -->\nb\n"
    with pytest.raises(ValueError, match="T: no"):
        report.replace_between("a\n<!-- T -->\n", "T", "new")


def test_refresh_rewrites_marked_tables_only(tmp_path):
    (tmp_path / "montecarlo").mkdir()
    summary().to_csv(tmp_path / "montecarlo" / "summary.csv", index=False)
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- MC_TABLE -->\nstale\n<!-- /MC_TABLE -->\nend\n")
    assert report.refresh(doc, tmp_path) == ["MC_TABLE"]
    text = doc.read_text()
    assert "stale" not in text and "| lqr | constant | 100 |" in text
    assert text.startswith("intro\n") and text.endswith("end\n")


def test_readme_tables_are_the_committed_results():
    """The README shows what results/ holds (refresh it with `jaxscp report`)."""
    text = (ROOT / "README.md").read_text()
    for marker, (csv, make) in report.TABLES.items():
        shown = text.split(f"<!-- {marker} -->\n")[1].split(f"\n<!-- /{marker} -->")[0]
        assert shown == make(pd.read_csv(ROOT / "results" / csv)), marker
