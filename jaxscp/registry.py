"""The strategies jaxscp flies: one table of names, each entry saying what the strategy is, its
family, the study sections that fly it and how the Monte Carlo evaluates it.

Every consumer reads its names here: the `[strategies]` section (host flights through
`jaxscp.closed_loop`), the `[montecarlo]` section, the validation of a study's strategy lists
and `jaxscp check`. The modules that implement a strategy key their builders by these names.

How the Monte Carlo flies a strategy (`montecarlo`):

    policy    a pure-JAX policy vmapped over the samples (`montecarlo.rollout`), every sample
    batched   the batched ADMM subproblem solver in JAX (`montecarlo.tracking`), the first
              `tracking_samples`
    executor  a host solver per node (cvxpy) spread over the executor, or the batched JAX
              receding solver (`receding_backend`), the first `receding_samples`
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

Family = Literal["feedback", "tracking SCP", "receding SCP", "funnel"]
Section = Literal["strategies", "montecarlo"]
MonteCarloPath = Literal["policy", "batched", "executor"]

# The tracking SCP family's settings, the same default in every section that flies it.
TRACKING_HORIZON = 2  # intervals per tracking subproblem (with the node force fixed for
# continuity, one interval leaves only u_{k+1} free: too weak to steer)
TRACKING_MARGIN = 1.0  # m, added to every radius by the strategies with `margin`


@dataclass(frozen=True, kw_only=True)
class StrategyInfo:
    """What a strategy is and where it flies."""

    name: str
    label: str  # how prose (the README's generated paragraphs) names it
    description: str  # one line: what it commands
    family: Family
    sections: tuple[Section, ...]  # the study sections that fly it
    montecarlo: MonteCarloPath | None  # how the Monte Carlo flies it (None: not there)
    margin: bool = False  # its subproblems grow every obstacle by the section's tracking_margin


def _entries(*infos: StrategyInfo) -> dict[str, StrategyInfo]:
    return {info.name: info for info in infos}


BOTH: tuple[Section, ...] = ("strategies", "montecarlo")

STRATEGIES: dict[str, StrategyInfo] = _entries(
    StrategyInfo(
        name="open_loop",
        label="open loop",
        description="the nominal controls, no correction (thesis 6.2)",
        family="feedback",
        sections=BOTH,
        montecarlo="policy",
    ),
    StrategyInfo(
        name="lqr",
        label="LQR",
        description="u = u_nom - K_k (x_k - x_nom_k), LQR gains about the nominal (thesis 6.3)",
        family="feedback",
        sections=BOTH,
        montecarlo="policy",
    ),
    StrategyInfo(
        name="receding_scp",
        label="receding SCP",
        description="the SCP re-solved over the remaining horizon from every node (thesis 6.4)",
        family="receding SCP",
        sections=BOTH,
        montecarlo="executor",
    ),
    StrategyInfo(
        name="receding_scp_halfspace",
        label="receding SCP with the wall",
        description="receding_scp with a soft wall normal . p <= offset (thesis 6.5.1)",
        family="receding SCP",
        sections=BOTH,
        montecarlo="executor",
    ),
    StrategyInfo(
        name="receding_scp_warc",
        label="WARC",
        description="receding_scp with the observed drift added to every re-solve (WARC, 6.5.2)",
        family="receding SCP",
        sections=BOTH,
        montecarlo="executor",
    ),
    StrategyInfo(
        name="tracking_scp",
        label="tracking SCP",
        description="one convex subproblem per node towards the nominal (thesis 6.6)",
        family="tracking SCP",
        sections=BOTH,
        montecarlo="batched",
    ),
    StrategyInfo(
        name="tracking_scp_margin",
        label="tracking with margin",
        description="tracking_scp with every obstacle grown by tracking_margin (thesis 6.7)",
        family="tracking SCP",
        sections=BOTH,
        montecarlo="batched",
        margin=True,
    ),
    StrategyInfo(
        name="funnel",
        label="the funnel's feedback",
        description="the funnel certificate's feedback gains about its nominal (thesis 5)",
        family="funnel",
        sections=("montecarlo",),
        montecarlo="policy",
    ),
)


def names(
    section: Section | None = None,
    *,
    family: Family | None = None,
    montecarlo: MonteCarloPath | None = None,
) -> tuple[str, ...]:
    """The strategies (in the table's order) that `section` flies, of `family`, flown by the
    Monte Carlo as `montecarlo`; every strategy where all are None."""
    return tuple(
        info.name
        for info in STRATEGIES.values()
        if (section is None or section in info.sections)
        and (family is None or info.family == family)
        and (montecarlo is None or info.montecarlo == montecarlo)
    )


def check_names(listed: Iterable[str], section: Section, field: str) -> None:
    """ConfigError naming `field` unless every name is a strategy `section` flies, once."""
    from jaxscp.config import ConfigError

    listed = tuple(listed)
    known = names(section)
    for name in listed:
        if name not in known:
            elsewhere = STRATEGIES[name].sections if name in STRATEGIES else ()
            where = f"; {name!r} flies in [{', '.join(elsewhere)}] only" if elsewhere else ""
            raise ConfigError(
                f"{field}: unknown strategy {name!r} (known: {', '.join(known)}){where}"
            )
    if len(set(listed)) != len(listed):
        raise ConfigError(f"{field}: a strategy is listed twice")


# The study sections that fly strategies -> their configuration's field listing them.
SECTION_FIELDS: dict[Section, str] = {"strategies": "names", "montecarlo": "strategies"}


def chosen(sections: Mapping[str, Any]) -> dict[Section, tuple[str, ...]]:
    """The strategies each of a study's sections (name -> configuration) flies, in order."""
    return {
        section: tuple(getattr(sections[section], field))
        for section, field in SECTION_FIELDS.items()
        if section in sections
    }


def describe(name: str, section: Section) -> str:
    """'name (family)', and in the Monte Carlo how it flies there: 'lqr (feedback, policy)'."""
    info = STRATEGIES[name]
    how = f", {info.montecarlo}" if section == "montecarlo" else ""
    return f"{name} ({info.family}{how})"
