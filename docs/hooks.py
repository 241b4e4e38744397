"""MkDocs hooks: the pages that must not drift from the code are generated at build time.

A page contains a marker comment and this hook replaces it before Markdown rendering:

- ``<!-- gen:cli -->``: the CLI reference: the commands of ``ddscbf_gp.cli:app`` and each one's ``--help`` as
  typer prints it (usage, arguments, options with their types, defaults and help);
- ``<!-- gen:schema -->``: the experiment TOML schema, rendered from the frozen config dataclasses of
  ``ddscbf_gp.experiments.schema`` (key, type, default) with the comment written beside each field in the
  source, and the sweep file's keys from ``ddscbf_gp.sweeps.Sweep``;
- ``<!-- gen:api -->``: one mkdocstrings ``:::`` block per name of ``ddscbf_gp.__all__``, grouped by the
  module that defines it, so a new export appears in the reference without editing a page.

After rendering, Sphinx roles left in docstrings (``:func:`x```) are shown as plain code (:func:`strip_roles`).

The generators are plain functions (``cli_reference``, ``schema_reference``, ``api_reference``) so the tests
can call them without a build.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import re
import textwrap
import tokenize

MARKERS = {"cli": "<!-- gen:cli -->", "schema": "<!-- gen:schema -->", "api": "<!-- gen:api -->"}


def _cell(text: object) -> str:
    """One Markdown table cell: a single line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


# -- CLI -----------------------------------------------------------------------------------------------


def _help_text(args: list[str]) -> str:
    """``ddscbf-gp ARGS --help`` as typer prints it (88 columns, no colour), trailing spaces stripped."""
    from typer.testing import CliRunner

    from ddscbf_gp.cli import app

    env = {"COLUMNS": "88", "NO_COLOR": "1", "TERM": "dumb"}
    res = CliRunner().invoke(app, [*args, "--help"], prog_name="ddscbf-gp", env=env)
    if res.exit_code != 0:
        raise RuntimeError(f"`ddscbf-gp {' '.join(args)} --help` exited {res.exit_code}: {res.output}")
    return "\n".join(line.rstrip() for line in res.output.strip("\n").splitlines())


def cli_reference() -> str:
    """Markdown for every command of ``ddscbf_gp.cli:app``: a table of the commands, then each one's ``--help``."""
    import typer.main

    from ddscbf_gp.cli import app

    commands = typer.main.get_command(app).commands
    out = ["| command | what it does |", "|---|---|"]
    for name, cmd in commands.items():
        first = inspect.cleandoc(cmd.help or "").split("\n\n")[0]
        out.append(f"| [`{name}`](#{name}) | {_cell(first)} |")
    out += ["", "```text", _help_text([]), "```"]
    for name in commands:
        out += ["", f"## {name}", "", "```text", _help_text([name]), "```"]
    return "\n".join(out) + "\n"


# -- experiment schema --------------------------------------------------------------------------------


def _field_comments(cls) -> dict[str, str]:
    """The comments written beside each field in ``cls``'s source: the block right above it and those on its lines."""
    src = textwrap.dedent(inspect.getsource(cls))
    lines = src.splitlines()
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    node = ast.parse(src).body[0]
    out = {}
    for stmt in node.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        above, ln = [], stmt.lineno - 1
        while ln >= 1 and lines[ln - 1].strip().startswith("#"):
            above.insert(0, comments[ln])
            ln -= 1
        beside = [
            comments[i] for i in range(stmt.lineno, (stmt.end_lineno or stmt.lineno) + 1) if i in comments
        ]
        out[stmt.target.id] = " ".join(above + beside)
    return out


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        val = f.default
    elif f.default_factory is not dataclasses.MISSING:
        val = f.default_factory()
    else:
        return "required"
    if dataclasses.is_dataclass(val):
        return "(table)"
    if isinstance(val, tuple):
        val = list(val)
    return "unset" if val is None else f"`{val!r}`".replace("'", '"')


def _table(cls, *, skip: tuple[str, ...] = ()) -> list[str]:
    notes = _field_comments(cls)
    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        if f.name in skip or dataclasses.is_dataclass(
            f.default_factory if callable(f.default_factory) else None
        ):
            continue
        rows.append(
            f"| `{f.name}` | `{_cell(f.type)}` | {_cell(_default(f))} | {_cell(notes.get(f.name, ''))} |"
        )
    return rows


def _doc(cls) -> str:
    doc = inspect.getdoc(cls) or ""
    generated = doc.startswith(f"{cls.__name__}(")  # the dataclass' own signature line, not a docstring
    return "" if generated else re.sub(r":\w+:`~?([^`]+)`", r"`\1`", doc)


def schema_reference() -> str:
    """Markdown tables of the experiment TOML (top-level keys, then one table per ``[section]``) and the sweep file."""
    from ddscbf_gp import sweeps
    from ddscbf_gp.experiments import schema

    sections = schema._SECTIONS
    out = [
        "## Top-level keys",
        "",
        *_table(schema.Experiment, skip=tuple(sections)),
    ]
    for name, cls in sections.items():
        out += ["", f"## `[{name}]`", "", f"`{cls.__module__}.{cls.__name__}`", ""]
        doc = _doc(cls)
        if doc:
            out += [doc, ""]
        out += _table(cls)
    out += [
        "",
        "## Sweep files",
        "",
        'A sweep TOML (`ddscbf-gp sweep FILE`) has these keys; `experiment = "name"` is accepted for a '
        "single experiment, and `[overrides]`, `[axes]` and `[[cases]]` take dotted keys of the tables above "
        '(e.g. `"gp.margin"`).',
        "",
        *_table(sweeps.Sweep),
    ]
    return "\n".join(out) + "\n"


# -- API ------------------------------------------------------------------------------------------------

_GROUP_TITLES = {
    "learned": "Learning: `learn` and its result",
    "shield": "The shield in your loop",
    "systems": "Systems",
    "box": "Systems",
    "single_state": "Systems",
    "barrier": "Barriers",
    "errors": "Errors",
}


def api_reference() -> str:
    """One ``::: ddscbf_gp.NAME`` per exported name (``ddscbf_gp.__all__``), grouped by defining module."""
    import ddscbf_gp

    groups: dict[str, list[str]] = {}
    for name in ddscbf_gp.__all__:
        if name.startswith("__"):
            continue
        obj = getattr(ddscbf_gp, name)
        mod = getattr(obj, "__module__", "ddscbf_gp").removeprefix("ddscbf_gp.").split(".")[0]
        title = _GROUP_TITLES.get(mod, f"`ddscbf_gp.{mod}`")
        groups.setdefault(title, []).append(name)
    order = list(dict.fromkeys(_GROUP_TITLES.values()))
    out = []
    for title, names in sorted(
        groups.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)
    ):
        out += [f"## {title}", ""]
        for name in names:
            out += [f"::: ddscbf_gp.{name}", ""]
    return "\n".join(out)


_GENERATORS = {"cli": cli_reference, "schema": schema_reference, "api": api_reference}


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 - the MkDocs hook signature
    for key, marker in MARKERS.items():
        if marker in markdown:
            markdown = markdown.replace(marker, _GENERATORS[key]())
    return markdown


_ROLE = re.compile(r":(?:func|meth|class|mod|data|attr|obj|exc):(<code>)~?")


def strip_roles(html: str) -> str:
    """Sphinx roles in docstrings (``:func:`learn```, ``:class:`~pkg.Name```) rendered as plain code."""
    return _ROLE.sub(r"\1", html)


def on_page_content(html: str, page, config, files) -> str:  # noqa: ARG001 - the MkDocs hook signature
    return strip_roles(html)
