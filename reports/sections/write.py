"""Writing a built :class:`~reports.sections.report.Report` as HTML and Markdown (jinja2 templates)."""

from __future__ import annotations

from pathlib import Path

import jinja2

from .report import Report

HERE = Path(__file__).resolve().parent.parent

_ENV = jinja2.Environment(
    loader=jinja2.FileSystemLoader(HERE / "templates"),
    autoescape=jinja2.select_autoescape(["html"]),
    trim_blocks=True,
    lstrip_blocks=True,
    undefined=jinja2.StrictUndefined,
)


def write(report: Report, meta: dict) -> tuple[str, str]:
    """(HTML, Markdown) of the report."""
    ctx = {"sections": report.sections, "meta": meta}
    return _ENV.get_template("report.html.j2").render(**ctx), _ENV.get_template("report.md.j2").render(**ctx)
