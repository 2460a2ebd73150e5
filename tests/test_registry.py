"""The strategy registry (jaxscp.registry) is the one source of strategy names: every section
accepts exactly its entries, classifies them as the entries say, and lists them when a name is
unknown."""

import re
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from jaxscp import registry
from jaxscp.config import ConfigError
from jaxscp.montecarlo import rollout
from jaxscp.montecarlo.section import MonteCarloConfig
from jaxscp.strategies import section
from jaxscp.strategies.section import StrategiesConfig

STUDIES = sorted((Path(__file__).parent.parent / "studies").glob("*.toml"))
SECTIONS = {
    "strategies": (StrategiesConfig, "names"),
    "montecarlo": (MonteCarloConfig, "strategies"),
}


def known_in(err: pytest.ExceptionInfo) -> list[str]:
    return re.search(r"known: ([^)]*)\)", str(err.value)).group(1).split(", ")


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_each_section_accepts_exactly_the_registry_entries_for_it(name):
    cls, field = SECTIONS[name]
    accepted = [s for s in registry.STRATEGIES if _accepts(cls, field, s)]
    assert accepted == list(registry.names(name))
    assert accepted == [s for s, info in registry.STRATEGIES.items() if name in info.sections]
    with pytest.raises(ConfigError) as err:
        cls(**{field: ("lqr", "pid")})
    assert known_in(err) == list(registry.names(name))
    assert "\n" not in str(err.value) and str(err.value).startswith(f"{field}: unknown")


def _accepts(cls, field, name) -> bool:
    try:
        cls(**{field: (name,)})
    except ConfigError as err:
        assert "unknown strategy" in str(err), err
        return False
    return True


def test_a_strategy_of_another_section_says_where_it_flies():
    with pytest.raises(ConfigError, match=r"'funnel' flies in \[montecarlo\] only"):
        StrategiesConfig(names=("lqr", "funnel"))
    with pytest.raises(ConfigError, match="listed twice"):
        MonteCarloConfig(strategies=("lqr", "lqr"))


def test_the_monte_carlo_flies_each_strategy_as_its_entry_says():
    every = registry.names("montecarlo")
    cfg = MonteCarloConfig(strategies=every)
    by_path = {
        "policy": cfg.linear_strategies,
        "batched": cfg.tracking_strategies,
        "executor": cfg.receding_strategies,
    }
    for how, flown in by_path.items():
        assert flown == registry.names("montecarlo", montecarlo=how)
    assert sorted(sum(by_path.values(), ())) == sorted(every)  # each flown one way, none left
    assert sorted(rollout.POLICIES) == sorted(registry.names(montecarlo="policy"))


def test_the_host_section_builds_every_registry_strategy_under_its_name(paper, nominal):
    cfg = StrategiesConfig()
    assert cfg.names == registry.names("strategies")  # the default flies every one
    ctx = SimpleNamespace(nominal=nominal, engine=None)
    gains = np.zeros((paper.scenario.n_intervals, 3, 6))
    for name in cfg.names:
        strategy = section.build(name, ctx, cfg, gains)
        assert strategy.name == name
        margin = getattr(strategy, "margin", 0.0)
        assert margin == (cfg.tracking_margin if registry.STRATEGIES[name].margin else 0.0)


def test_tracking_settings_default_alike_and_no_study_relies_on_them():
    for field in ("tracking_horizon", "tracking_margin"):
        assert getattr(StrategiesConfig(), field) == getattr(MonteCarloConfig(), field)
    assert StrategiesConfig().tracking_horizon == registry.TRACKING_HORIZON == 2
    for path in STUDIES:  # the default moved from 1 to 2 in [strategies]: no study read it
        table = tomllib.loads(path.read_text()).get("strategies")
        if table is not None and set(table.get("names", registry.names("strategies"))) & set(
            registry.names(family="tracking SCP")
        ):
            assert "tracking_horizon" in table, path


def test_entries_are_well_formed():
    for name, info in registry.STRATEGIES.items():
        assert info.name == name and info.description and "\n" not in info.description
        assert set(info.sections) <= set(registry.SECTION_FIELDS)
        assert (info.montecarlo is None) == ("montecarlo" not in info.sections)
        assert not info.margin or info.family == "tracking SCP"


def test_check_lists_each_sections_strategies_from_the_registry(capsys):
    from jaxscp.cli import main

    paper = Path(__file__).parent.parent / "studies" / "paper.toml"
    assert main(["check", "--strategies", str(paper)]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = tomllib.loads(paper.read_text())["strategies"]["names"]
    families = ", ".join(f"{n} ({registry.STRATEGIES[n].family})" for n in names)
    assert lines[1:] == [f"  strategies: {families}"]
