"""Markdown tables and paragraphs of the result CSVs, and their refresh between markers in a
document (`<!-- NAME -->` ... `<!-- /NAME -->`). Reads results only; never runs a study."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from jaxscp.registry import STRATEGIES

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


# How the paragraphs name wind classes (strategies: `registry.StrategyInfo.label`).
CLASS_NAMES: dict[str, str] = {"one_minus_cos": "1−cos"}

# The pairs the comparisons paragraph reads (a, b), in this order, where comparisons.csv has them.
COMPARISON_PAIRS: tuple[tuple[str, str], ...] = (
    ("receding_scp_warc", "tracking_scp_margin"),
    ("receding_scp_warc", "receding_scp"),
    ("tracking_scp_margin", "tracking_scp"),
    ("tracking_scp_margin", "funnel"),
    ("tracking_scp", "lqr"),
)
LEVEL = 0.05  # family-wise level of the Holm-adjusted exact McNemar p-values


def _strategy(name: str) -> str:
    info = STRATEGIES.get(name)
    return name if info is None else info.label


def _classes(names: list[str], of: int = 0) -> str:
    """The classes' names in a list; "every class" when they are all `of` classes."""
    if of and len(names) == of:
        return "every class"
    shown = [CLASS_NAMES.get(c, c.replace("_", "-")) for c in names]
    return shown[0] if len(shown) == 1 else ", ".join(shown[:-1]) + " and " + shown[-1]


def _where(names: list[str], of: int) -> str:
    """'in every class' or 'under X and Y wind'."""
    return "in every class" if len(names) == of else f"under {_classes(names)} wind"


def _p(p: float) -> str:
    """A largest p-value as its bound."""
    return "< 1e-300" if p < 1e-300 else f"≤ {p:.2g}"


def _span(values: list[float], fmt: str) -> str:
    low, high = min(values), max(values)
    return (
        format(low, fmt)
        if format(low, fmt) == format(high, fmt)
        else (f"{format(low, fmt)}–{format(high, fmt)}")
    )


def _oriented(frame: pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """The rows of pair (a, b), flipped into that order where the CSV has (b, a)."""
    rows = frame[(frame.strategy_a == a) & (frame.strategy_b == b)]
    flipped = frame[(frame.strategy_a == b) & (frame.strategy_b == a)].copy()
    if len(flipped):
        swap = {"a_only": "b_only", "b_only": "a_only", "collisions_a": "collisions_b"}
        swap["collisions_b"] = "collisions_a"
        flipped = flipped.rename(columns=swap)
        flipped["fuel_diff_mean"] = -flipped["fuel_diff_mean"]
        low, high = -flipped["fuel_diff_ci95_high"], -flipped["fuel_diff_ci95_low"]
        flipped["fuel_diff_ci95_low"], flipped["fuel_diff_ci95_high"] = low, high
    return pd.concat([rows, flipped]) if len(flipped) else rows


def _pair_sentence(rows: pd.DataFrame, a: str, b: str) -> str:
    """One pair's reading over its wind classes: collisions (Holm-adjusted exact McNemar) and
    the paired fuel difference a - b (95 % t intervals)."""
    A, B = _strategy(a), _strategy(b)
    records = rows.to_dict("records")
    ns = [int(r["n"]) for r in records]
    head = f"**{A} vs {B}** ({_span(ns, 'd')} paired flights per class, {len(records)} classes)"
    parts = []
    for who, mine, theirs in ((A, "a_only", "b_only"), (B, "b_only", "a_only")):
        sig = [r for r in records if r["mcnemar_holm_p"] < LEVEL and r[mine] > r[theirs]]
        if sig:
            parts.append(
                f"{who} collides more {_where([r['wind_class'] for r in sig], len(records))} "
                f"({_span([r[mine] for r in sig], 'd')} flights where only it collides, against "
                f"{_span([r[theirs] for r in sig], 'd')}; Holm-adjusted exact McNemar p "
                f"{_p(max(r['mcnemar_holm_p'] for r in sig))})"
            )
    rest = [r for r in records if not r["mcnemar_holm_p"] < LEVEL]
    if rest:
        every = len(rest) == len(records)
        lead = "no class shows a" if every else "the other classes show no"
        where = (
            f"summed over the {len(rest)} classes"
            if every
            else _where([r["wind_class"] for r in rest], len(records))
        )
        parts.append(
            f"{lead} significant collision difference (Holm-adjusted p ≥ {LEVEL:g}; "
            f"{sum(r['a_only'] for r in rest)} flights where only {A} collides against "
            f"{sum(r['b_only'] for r in rest)} where only {B} does, {where})"
        )
    fuel = []
    more = [r for r in records if r["fuel_diff_ci95_low"] > 0]
    less = [r for r in records if r["fuel_diff_ci95_high"] < 0]
    for group, word in ((more, "more"), (less, "less")):
        if group:
            where = (
                "in every class"
                if len(group) == len(records)
                else (f"under {_classes([r['wind_class'] for r in group])} wind")
            )
            fuel.append(
                f"{A} spends {_span([abs(r['fuel_diff_mean']) for r in group], '.1f')} N "
                f"{word} fuel per flight than {B} {where}"
            )
    even = len(records) - len(more) - len(less)
    if even:
        fuel.append(f"the 95 % t interval of the difference contains 0 in {even} classes")
    return f"{head}: " + "; ".join(parts) + ". Fuel: " + "; ".join(fuel) + "."


def comparisons_paragraph(
    comparisons: pd.DataFrame, pairs: tuple[tuple[str, str], ...] = COMPARISON_PAIRS
) -> str:
    """`comparisons.csv` read as one bullet per strategy pair of `pairs` that it holds."""
    lines = []
    for a, b in pairs:
        rows = _oriented(comparisons, a, b)
        if len(rows):
            lines.append("- " + _pair_sentence(rows, a, b))
    return "\n".join(lines)


def _bound(value: object) -> str:
    return MISSING if pd.isna(value) else f"≤ {value:.1e}"


def is_only_table(rows: pd.DataFrame) -> str:
    """`is_only.csv` (importance sampling alone) as a Markdown table."""
    header = [
        "strategy",
        "wind class",
        "event",
        "certificate covers",
        "failures / final samples (+ search)",
        "estimate",
        "exact bound (one-sided 95 %)",
        "level bound (CLT)",
        "worst score found",
        "stages",
    ]
    body = []
    for r in rows.to_dict("records"):
        covers = r["certificate_covers"]
        body.append(
            [
                _strategy(str(r["strategy"])),
                str(r["wind_class"]),
                str(r["event"]),
                MISSING if pd.isna(covers) else ("yes" if str(covers) == "True" else "no"),
                f"{int(r['is_failures'])} / {int(r['is_samples'])} "
                f"(+ {int(r['is_search_samples'])})",
                f"{r['is_estimate']:.2g}",
                _bound(r["is_mixture_cp95_one_sided_high"]),
                _bound(r["is_level_bound"]),
                f"{r['is_worst_score']:.4g}",
                f"{int(r['is_stages'])}{' (stalled)' if str(r['is_stalled']) == 'True' else ''}",
            ]
        )
    return _markdown(header, body)


def validation_table(rows: pd.DataFrame) -> str:
    """`validation.csv` (brute force against importance sampling) as a Markdown table."""
    header = ["strategy, class", "estimate", "samples", "probability", "95 % interval"]
    body = []
    for r in rows.to_dict("records"):
        case = f"{_strategy(str(r['strategy']))}, {r['wind_class']}"
        body.append(
            [
                case,
                "brute force, streamed",
                f"{int(r['bf_samples']):,} ({int(r['bf_collisions']):,} collisions)",
                f"{r['bf_rate']:.3g}",
                f"{r['bf_cp95_two_sided_low']:.3g} – {r['bf_cp95_two_sided_high']:.3g} "
                "(two-sided Clopper–Pearson)",
            ]
        )
        body.append(
            [
                case,
                "importance sampling",
                f"{int(r['is_samples']):,} final + {int(r['is_search_samples']):,} search",
                f"{r['is_estimate']:.3g}",
                f"{r['is_clt95_low']:.3g} – {r['is_clt95_high']:.3g} "
                f"(CLT; {r['is_effective_failures']:,.0f} effective failures)",
            ]
        )
    return _markdown(header, body)


# marker -> (CSV under the results root, table maker)
TABLES: dict[str, tuple[str, Callable[[pd.DataFrame], str]]] = {
    "STRATEGY_TABLE": (
        "paper/strategies.csv",
        lambda frame: strategies_table(frame, THESIS_FUEL_VIOLATION),
    ),
    "FORCE_TABLE": ("paper_force/strategies.csv", strategies_table),
    "DRAG_TABLE": ("paper_drag/strategies.csv", strategies_table),
    "MC_TABLE": ("montecarlo/summary.csv", montecarlo_table),
    "RECEDING_TABLE": ("receding/summary.csv", montecarlo_table),
    "BENCH_TABLE": ("bench/bench.csv", bench_table),
    "LATENCY_TABLE": ("bench/latency.csv", bench_table),
    "COMPARISONS": ("montecarlo/comparisons.csv", comparisons_paragraph),
    "RARE_VALIDATION_TABLE": ("rare_events/validation.csv", validation_table),
    "RARE_IS_ONLY_TABLE": ("rare_events/is_only.csv", is_only_table),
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
