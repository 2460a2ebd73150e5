"""Markdown tables of the result CSVs, and their refresh between markers in a document
(`<!-- NAME -->` ... `<!-- /NAME -->`). Reads results only; never runs a study."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pandas as pd

MISSING = "—"


def _num(value: object, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)) or value is pd.NA:
        return MISSING
    return format(value, fmt)


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def montecarlo_table(summary: pd.DataFrame) -> str:
    """The Monte Carlo summary (`summary.csv`) as a Markdown table, one row per strategy and
    wind class."""
    header = [
        "strategy",
        "wind class",
        "n",
        "collisions (rate, two-sided 95 % CP interval; one-sided 95 % bound)",
        "fuel mean / p95 (N)",
        "terminal error p95",
        "min clearance p01 / min (m)",
        "escapes (one-sided 95 % bound), ratio max",
        "adversarial min clearance / ratio",
        "solver-flagged samples",
    ]
    rows = []
    for r in summary.to_dict("records"):
        escapes = MISSING
        if not pd.isna(r["escapes"]):
            ci, ratio = _num(r["escape_cp95_one_sided_high"], ".1e"), _num(r["ratio_max"], ".4f")
            escapes = f"{int(r['escapes'])} (≤ {ci}), {ratio}"
            if str(r.get("certificate_covers")) == "False":  # NaN where no funnel
                escapes += ", not covered by the certificate"
        flagged = r.get("solver_flagged", float("nan"))
        rows.append(
            [
                str(r["strategy"]),
                str(r["wind_class"]),
                str(int(r["n"])),
                f"{int(r['collisions'])} ({r['collision_rate']:.3f}, "
                f"{r['collision_cp95_two_sided_low']:.3f}–"
                f"{r['collision_cp95_two_sided_high']:.3f}; "
                f"≤ {r['collision_cp95_one_sided_high']:.1e})",
                f"{r['fuel_mean']:.2f} / {r['fuel_p95']:.2f}",
                f"{r['terminal_error_p95']:.3f}",
                f"{r['min_clearance_p01']:.3f} / {r['min_clearance_min']:.3f}",
                escapes,
                f"{_num(r['adversarial_min_clearance'], '.3f')} / "
                f"{_num(r['adversarial_ratio_max'], '.7f')}",
                MISSING if pd.isna(flagged) else str(int(flagged)),
            ]
        )
    return _markdown(header, rows)


def bench_table(bench: pd.DataFrame) -> str:
    """`bench.csv` (or `latency.csv`, in the same columns) as a Markdown table."""
    header = ["measure", "value", "unit", "baseline", "baseline value", "ratio"]
    rows = [
        [
            str(r["name"]),
            _num(r["value"], ".4g"),
            str(r["unit"]),
            "" if pd.isna(r["baseline"]) else str(r["baseline"]),
            "" if pd.isna(r["baseline_value"]) else _num(r["baseline_value"], ".4g"),
            "" if pd.isna(r["ratio"]) else _num(r["ratio"], ".3g"),
        ]
        for r in bench.to_dict("records")
    ]
    return _markdown(header, rows)


# The thesis's fuel and obstacle violation per strategy, as its figure captions print them
# (Figures 1, 3-8; open loop is Figure 2).
THESIS_FUEL_VIOLATION: dict[str, str] = {
    "nominal": "214.04 / 0.0",
    "open_loop": "214.04 / 0.0",
    "lqr": "214.04 / 2.99",
    "receding_scp": "226.47 / 0",
    "receding_scp_halfspace": "215.72 / 0",
    "receding_scp_warc": "214.61 / 0",
    "tracking_scp": "214.60 / 4.978",
    "tracking_scp_margin": "215.81 / 0",
}


def strategies_table(strategies: pd.DataFrame, thesis: dict[str, str] | None = None) -> str:
    """A strategies study's `strategies.csv` as a Markdown table, one row per strategy; with
    `thesis`, a last column of the thesis's fuel / violation."""
    header = [
        "strategy",
        "fuel (N)",
        "∫‖u‖dt (N s)",
        "node violation (m)",
        "min clearance nodes / path (m)",
        "collided",
        "terminal error",
        "max thrust (N)",
    ]
    if thesis is not None:
        header.append("thesis fuel / violation")
    rows = []
    for r in strategies.to_dict("records"):
        row = [
            str(r["strategy"]),
            f"{r['fuel']:.2f}",
            f"{r['fuel_integral']:.2f}",
            f"{r['node_violation']:.3f}",
            f"{r['min_clearance_node']:.3f} / {r['min_clearance_path']:.3f}",
            "yes" if r["collided"] else "no",
            f"{r['terminal_error']:.3f}",
            f"{r['max_thrust']:.2f}",
        ]
        if thesis is not None:
            row.append(thesis.get(str(r["strategy"]), MISSING))
        rows.append(row)
    return _markdown(header, rows)


# marker -> (CSV under the results root, table maker)
TABLES: dict[str, tuple[str, Callable[[pd.DataFrame], str]]] = {
    "STRATEGY_TABLE": (
        "paper/strategies.csv",
        lambda frame: strategies_table(frame, THESIS_FUEL_VIOLATION),
    ),
    "FORCE_TABLE": ("paper_force/strategies.csv", strategies_table),
    "DRAG_TABLE": ("paper_drag/strategies.csv", strategies_table),
    "MC_TABLE": ("montecarlo/summary.csv", montecarlo_table),
    "BENCH_TABLE": ("bench/bench.csv", bench_table),
    "LATENCY_TABLE": ("bench/latency.csv", bench_table),
}


def replace_between(text: str, marker: str, body: str) -> str:
    """`text` with everything between `<!-- marker -->` and `<!-- /marker -->` replaced by
    `body`; ValueError if the pair is missing."""
    start, end = f"<!-- {marker} -->", f"<!-- /{marker} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{marker}: no '{start}' ... '{end}' pair in the document")
    return text[: i + len(start)] + "\n" + body + "\n" + text[j:]


def refresh(document: Path, results: Path) -> list[str]:
    """Rewrite every table of `TABLES` whose marker pair the document has, from the CSVs
    under `results`; returns the markers rewritten."""
    text = Path(document).read_text()
    done = []
    for marker, (csv, make) in TABLES.items():
        if f"<!-- {marker} -->" not in text:
            continue
        path = Path(results) / csv
        if not path.exists():
            raise FileNotFoundError(f"{marker}: {path} does not exist (run the study first)")
        text = replace_between(text, marker, make(pd.read_csv(path)))
        done.append(marker)
    Path(document).write_text(text)
    return done
