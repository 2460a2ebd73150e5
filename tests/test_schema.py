"""`jaxscp schema`: every key of every study table is documented, and docs/reference.md is what
`jaxscp schema --markdown` prints."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from jaxscp import schema
from jaxscp.cli import main
from jaxscp.config import ConfigError, Cylinder, Scenario, ScpConfig, Sphere, WindConfig, to_mapping
from jaxscp.lqr import LqrConfig
from jaxscp.study import SECTIONS, WIND_FIELDS, WIND_SECTIONS, section_module, study_from_mapping

ROOT = Path(__file__).parent.parent
REFERENCE = ROOT / "docs" / "reference.md"
STUDIES = sorted((ROOT / "studies").glob("*.toml"))


def by_name() -> dict[str, schema.Table]:
    return {t.name: t for t in schema.tables()}


def init_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


CONFIGS = {
    "scenario": Scenario,
    "scenario.obstacles": Sphere,
    "scenario.obstacles.cylinder": Cylinder,
    "scp": ScpConfig,
    "lqr": LqrConfig,
    "wind": WindConfig,
    **{key: section_module(key).CONFIG for key in SECTIONS},
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_field_of_every_config_dataclass_is_listed(name):
    """Checked against dataclasses.fields: a new field without documentation fails here."""
    cls, table = CONFIGS[name], by_name()[name]
    assert table.config is cls
    fields = [f.name for f in init_fields(cls)]
    if name in WIND_SECTIONS:  # set once, in [wind]
        fields = [f for f in fields if f not in WIND_FIELDS.values()]
    extra = {"scenario": ["preset"], "scenario.obstacles.cylinder": ["shape"]}.get(name, [])
    assert [k.name for k in table.keys] == extra + fields
    for key in table.keys:
        assert key.doc.strip() and key.type and key.default, (name, key.name)


def test_every_top_level_key_of_a_study_is_documented():
    """The keys a study file may have (from the loader's own error) are the schema's tables."""
    with pytest.raises(ConfigError) as err:
        study_from_mapping({"no_such_table": {}})
    known = set(re.search(r"known: ([^)]*)\)", str(err.value)).group(1).split(", "))
    tables = by_name()
    documented = {n for n in tables if n and "." not in n} | {k.name for k in tables[""].keys}
    assert documented == known


def test_every_key_of_the_shipped_studies_is_in_the_schema():
    tables = by_name()
    for path in STUDIES:
        data = tomllib.loads(path.read_text())
        for key, value in data.items():
            if not isinstance(value, dict):
                assert key in {k.name for k in tables[""].keys}, (path.name, key)
                continue
            assert set(value) <= {k.name for k in tables[key].keys}, (path.name, key)
            for obstacle in value.get("obstacles", []) if key == "scenario" else []:
                shape = ".cylinder" if obstacle.get("shape") == "cylinder" else ""
                keys = {k.name for k in tables["scenario.obstacles" + shape].keys}
                assert set(obstacle) - {"shape"} <= keys


@pytest.mark.parametrize("name", list(CONFIGS))
def test_defaults_are_the_toml_of_the_dataclass_defaults(name):
    fields = {f.name: f for f in init_fields(CONFIGS[name])}
    for key in by_name()[name].keys:
        if key.name not in fields:
            continue
        f = fields[key.name]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            assert (key.default, key.literal) == ("required", False), key
        elif (f.default_factory() if f.default is dataclasses.MISSING else f.default) is None:
            assert (key.default, key.literal) == ("unset", False), key
        else:
            value = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            assert key.literal
            assert tomllib.loads(f"v = {key.default}")["v"] == to_mapping(value), key


@dataclasses.dataclass(frozen=True, kw_only=True)
class Documented:
    """A dataclass documented three ways."""

    a: float = 1.0  # m, a trailing comment
    # a comment block
    # above the field
    b: int = 2
    c: str = dataclasses.field(default="x", metadata={"doc": "from metadata"})


@dataclasses.dataclass(frozen=True, kw_only=True)
class Undocumented:
    """A dataclass with a field nobody documented."""

    a: float = 1.0  # documented
    b: int = 2


def test_field_docs_read_comments_and_metadata():
    assert schema.field_docs(Documented) == {
        "a": "m, a trailing comment",
        "b": "a comment block above the field",
        "c": "from metadata",
    }


def test_an_undocumented_field_is_an_error():
    with pytest.raises(schema.SchemaError, match=r"Undocumented\.b: undocumented field"):
        schema.field_docs(Undocumented)


def test_the_supplement_documents_only_fields_without_a_comment():
    classes = {cls.__name__: cls for cls in CONFIGS.values()}
    for entry in schema.SUPPLEMENT:
        cls_name, field_name = entry.split(".")
        assert cls_name in classes, entry
        assert field_name in {f.name for f in init_fields(classes[cls_name])}, entry
        assert field_name not in schema._comments(classes[cls_name]), (
            f"{entry} now has a comment: remove it from jaxscp.schema.SUPPLEMENT"
        )


def test_markdown_cells_escape_pipes_and_tags_outside_code():
    assert schema._cell("||u|| <= 1, RESULTS/<name>/, `<b>`") == (
        "\\|\\|u\\|\\| <= 1, RESULTS/&lt;name>/, `<b>`"
    )


def test_docs_reference_is_what_the_command_prints(capsys):
    assert main(["schema", "--markdown"]) == 0
    out = capsys.readouterr().out
    assert out == schema.markdown()
    assert REFERENCE.read_text() == out, (
        "docs/reference.md is stale: regenerate it with "
        "`jaxscp schema --markdown > docs/reference.md`"
    )
    for table in schema.tables():
        if table.name:
            assert f"## `{table.header}`" in out


def test_schema_prints_every_table(capsys):
    assert main(["schema"]) == 0
    out = capsys.readouterr().out
    headers = [line.split("  ")[0] for line in out.splitlines() if line and line[0] != " "]
    assert headers == [t.header for t in schema.tables()]


def test_schema_prints_one_table(capsys):
    assert main(["schema", "[scp]"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("[scp]") and "[lqr]" not in out
    for f in init_fields(ScpConfig):
        assert re.search(rf"^  {f.name}  ", out, re.M), f.name


def test_schema_rejects_an_unknown_table(capsys):
    assert main(["schema", "plots"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxscp: error: plots: unknown table (known: scenario,")
    assert "\n" not in err
