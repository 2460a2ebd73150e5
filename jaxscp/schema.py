"""The study file's reference: every table and key with its type, default and meaning, read
from the configuration dataclasses (the comment after each field is its documentation)."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import io
import re
import textwrap
import tokenize
import types
import typing
from dataclasses import dataclass
from typing import Any

# Documentation for fields that carry no comment in their class, keyed "ClassName.field".
# A field with neither is an error (see `field_docs`), so a new key cannot go undocumented.
SUPPLEMENT: dict[str, str] = {
    "Scenario.x_max": "(m, m/s), upper corner of the state box",
    "Scenario.wind_channel": "how the wind enters: drift (p' = v + w, wind in m/s), "
    "force (v' = u/m + g + w, wind in m/s^2) or drag (v' = u/m + g - (c/m)(v - w), m/s)",
    "ScpConfig.solver": "conic solver of the convex subproblem",
    "ScpConfig.obstacle_linearization": "obstacle rows: signed-distance linearisation or the "
    "barrier linearisation",
    "ScpConfig.max_iterations": "SCP iterations before the solve counts as not converged",
    "ScpConfig.terminal": "hard: x_N = x_final as a constraint; soft: only the w_terminal term",
    "LqrConfig.q_final": "terminal state weight, per (m, m/s)^2",
    "StrategiesConfig.names": "strategies to fly, in this order (the default lists every one)",
    "FunnelConfig.objective": "synthesis objective: kim or tube (see w_c, w_q, w_nu)",
    "FunnelConfig.solver": "SDP solver of the funnel synthesis",
    "FunnelConfig.bisect_steps": "bisection steps on the wind bound (with bisect_wind)",
    "MonteCarloConfig.wind_classes": "wind profile classes to sample: constant, "
    "piecewise_interval, piecewise_substep, bang_bang, sinusoid, telegraph, one_minus_cos",
    "MonteCarloConfig.seed": "random seed of the sampled winds (the same seed, the same samples)",
    "MonteCarloConfig.dtype": "floating-point precision of the vmapped rollouts",
    "RareEventsConfig.wind_classes": "wind profile classes of the validation, as "
    "[montecarlo] wind_classes",
}


class SchemaError(LookupError):
    """A configuration field has no documentation, or a table name is unknown."""


@dataclass(frozen=True)
class Key:
    """One key of a study table."""

    name: str
    type: str
    default: str  # TOML text, or words: "required", "unset" (an optional key without a value)
    doc: str
    literal: bool = True  # `default` is TOML text


@dataclass(frozen=True)
class Table:
    """One table of a study file."""

    name: str  # "" for the top level, else the table's dotted name
    header: str  # how the table is written in TOML: [scp], [[scenario.obstacles]]
    doc: str
    keys: tuple[Key, ...]
    config: type | None = None  # the dataclass the table is read into


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> documentation: `metadata["doc"]`, else the comment on the field's lines
    (or the comment lines just above it), else SUPPLEMENT; SchemaError when none."""
    found: dict[str, str] = {}
    for base in reversed(cls.__mro__):  # a subclass's comment wins over its base's
        if dataclasses.is_dataclass(base):
            found.update(_comments(base))
    docs = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        doc = (
            f.metadata.get("doc") or found.get(f.name) or SUPPLEMENT.get(f"{cls.__name__}.{f.name}")
        )
        if not doc:
            raise SchemaError(
                f"{cls.__name__}.{f.name}: undocumented field (add a comment after it, "
                f"or an entry in jaxscp.schema.SUPPLEMENT)"
            )
        docs[f.name] = doc
    return docs


def _comments(cls: type) -> dict[str, str]:
    """Field name -> the comments on its lines in the class body, or the comment-only lines
    directly above it."""
    source = textwrap.dedent(inspect.getsource(cls))
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    found = {}
    body = ast.parse(source).body[0]
    assert isinstance(body, ast.ClassDef)
    for node in body.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        lines = range(node.lineno, (node.end_lineno or node.lineno) + 1)
        text = [comments[n] for n in lines if n in comments]
        above, n = [], node.lineno - 1
        while n in comments and n not in code_lines:
            above.insert(0, comments[n])
            n -= 1
        if text or above:
            found[node.target.id] = " ".join(text or above)
    return found


def type_text(annotation: Any) -> str:
    """A TOML-flavoured name for a field's type annotation."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return " or ".join(dict.fromkeys(type_text(a) for a in inner))  # table | table: table
    if origin is typing.Literal:
        return "one of " + ", ".join(_toml(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array of {_plural(type_text(args[0]))}"
        if len(set(args)) == 1:
            return f"array of {len(args)} {_plural(type_text(args[0]))}"
        return "array [" + ", ".join(type_text(a) for a in args) + "]"
    if dataclasses.is_dataclass(annotation):
        return "table"
    names = {float: "float", int: "integer", bool: "boolean", str: "string"}
    if annotation in names:
        return names[annotation]
    raise TypeError(f"no TOML name for annotation {annotation!r}")


def _plural(text: str) -> str:
    if text.startswith("array of "):
        return "arrays of " + text[len("array of ") :]
    if text.startswith("one of "):
        return text
    return text + "s"


def _toml(value: Any) -> str:
    """`value` as TOML text."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, int | float):
        return repr(value)
    if dataclasses.is_dataclass(value):
        items = (f"{f.name} = {_toml(getattr(value, f.name))}" for f in dataclasses.fields(value))
        return "{" + ", ".join(items) + "}"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"no TOML text for {value!r}")


def _default(f: dataclasses.Field) -> tuple[str, bool]:
    """The field's default as (text, whether the text is a TOML value)."""
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "required", False
    return ("unset", False) if value is None else (_toml(value), True)


def config_keys(cls: type) -> tuple[Key, ...]:
    """The keys of the table read into dataclass `cls`, in field order."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    keys = []
    for f in dataclasses.fields(cls):
        if f.init:
            default, literal = _default(f)
            keys.append(Key(f.name, type_text(hints[f.name]), default, docs[f.name], literal))
    return tuple(keys)


def _summary(cls: type) -> str:
    return inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0].replace("\n", " ")


def config_table(
    name: str, cls: type, header: str | None = None, note: str = "", omit: tuple[str, ...] = ()
) -> Table:
    """The table `name` read into dataclass `cls`, without the fields in `omit`."""
    doc = " ".join(part for part in (_summary(cls), note) if part)
    keys = tuple(k for k in config_keys(cls) if k.name not in omit)
    return Table(name=name, header=header or f"[{name}]", doc=doc, keys=keys, config=cls)


def tables() -> list[Table]:
    """Every table of a study file, top level first, then in the order a study reads them."""
    from jaxscp.config import PRESETS, Cylinder, Scenario, ScpConfig, Sphere, WindConfig
    from jaxscp.lqr import LqrConfig
    from jaxscp.study import SECTIONS, WIND_FIELDS, WIND_SECTIONS

    top = Table(
        name="",
        header="top level",
        doc="Keys before the first table.",
        keys=(
            Key(
                name="name",
                type="string",
                default="the file's name without .toml",
                doc="the study's name, a plain folder name: `jaxscp run` writes RESULTS/<name>/",
                literal=False,
            ),
        ),
    )
    scenario = config_table(
        "scenario",
        Scenario,
        note="Required. Keys marked required may be left out only with a preset.",
    )
    preset = Key(
        name="preset",
        type="one of " + ", ".join(_toml(p) for p in PRESETS),
        default="unset",
        literal=False,
        doc="start from this named scenario (paper: the thesis's scenario, a free 3-D box; "
        "paper_planar: the same with z and v_z pinned to 0); the other keys of the table "
        "override it",
    )
    scenario = dataclasses.replace(scenario, keys=(preset, *scenario.keys))
    cylinder = config_table(
        "scenario.obstacles.cylinder",
        Cylinder,
        header='[[scenario.obstacles]] with shape = "cylinder"',
    )
    shape = Key(
        name="shape",
        type='"cylinder"',
        default="required",
        literal=False,
        doc='the obstacle\'s shape: "cylinder" (left out, or "sphere": a sphere)',
    )
    cylinder = dataclasses.replace(cylinder, keys=(shape, *cylinder.keys))
    wind_users = " and ".join(f"[{k}]" for k in WIND_SECTIONS)
    out = [
        top,
        scenario,
        config_table(
            "scenario.obstacles",
            Sphere,
            header="[[scenario.obstacles]]",
            note="One table per sphere (or an inline array of {center, radius} tables); "
            'shape = "sphere" may be written, a cylinder is the next table.',
        ),
        cylinder,
        config_table("scp", ScpConfig, note="Optional."),
        config_table("lqr", LqrConfig, note="Optional."),
        config_table("wind", WindConfig, note=f"Required with {wind_users}, which read it."),
    ]
    for key, module in SECTIONS.items():
        cls = importlib.import_module(module).CONFIG
        note, omit = "Optional: the study runs it when present.", ()
        if key in WIND_SECTIONS:
            omit = tuple(WIND_FIELDS.values())
            note += f" Its {' and '.join(omit)} come from [wind]."
        out.append(config_table(key, cls, note=note, omit=omit))
    return out


def find(name: str) -> Table:
    """The table called `name` (written with or without brackets)."""
    bare = name.strip("[] ")
    for table in tables():
        if table.name == bare:
            return table
    known = ", ".join(t.name for t in tables() if t.name)
    raise SchemaError(f"{name}: unknown table (known: {known})")


def text(selected: list[Table] | None = None) -> str:
    """A plain-text reference, one block per table, for a terminal."""
    blocks = []
    for table in tables() if selected is None else selected:
        rows = [("key", "type", "default", "meaning")]
        rows += [(k.name, k.type, k.default, k.doc) for k in table.keys]
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        lines = [f"{table.header}  {table.doc}"]
        for r in rows:
            lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3])
        blocks.append("\n".join(line.rstrip() for line in lines))
    return "\n\n".join(blocks) + "\n"


def _cell(value: str) -> str:
    """`value` for a Markdown table cell: pipes escaped, and outside code spans an angle
    bracket that would open an HTML tag (RESULTS/<name>/)."""
    parts = value.replace("|", "\\|").split("`")
    for i in range(0, len(parts), 2):
        parts[i] = re.sub(r"<(?=[A-Za-z/!?])", "&lt;", parts[i])
    return "`".join(parts)


def markdown() -> str:
    """The Markdown reference that docs/reference.md holds."""
    lines = [
        "# Study file reference",
        "",
        "Every table and key of a study file (`studies/*.toml`). Generated from the",
        "configuration dataclasses by `jaxscp schema --markdown > docs/reference.md`; do not",
        "edit by hand. `jaxscp check STUDY` validates a file without running it.",
    ]
    for table in tables():
        title = "Top level" if not table.name else f"`{table.header}`"
        lines += ["", f"## {title}", "", table.doc, ""]
        lines += ["| key | type | default | meaning |", "|---|---|---|---|"]
        for k in table.keys:
            default = f"`{k.default}`" if k.literal else k.default
            cells = (f"`{k.name}`", k.type, default, k.doc)
            lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"
