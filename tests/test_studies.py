"""Every shipped study file loads, validates, and survives a JSON round trip unchanged."""

import json
from pathlib import Path

import pytest

from jaxscp.study import load_study, study_from_mapping

STUDIES = sorted((Path(__file__).parent.parent / "studies").glob("*.toml"))


def test_the_shipped_studies_are_found():
    names = {p.stem for p in STUDIES}
    assert {"paper", "paper_force", "funnel", "montecarlo", "montecarlo_speed"} <= names


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.stem)
def test_study_loads_and_round_trips_through_json(path):
    study = load_study(path)
    assert study.name == path.stem  # results/<name>/ matches the file name
    again = study_from_mapping(json.loads(json.dumps(study.to_mapping())))
    assert again.to_mapping() == study.to_mapping()
    assert again.scenario == study.scenario and again.scp == study.scp
    assert again.sections == study.sections
