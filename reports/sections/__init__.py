"""The report's content, built once as a list of sections of blocks, then written as HTML and Markdown (jinja2).

Blocks: ``p`` (text), ``ul`` (items), ``h3``, ``table`` (header, rows of cells), ``figure`` (a PNG).
A table cell is a string or ``{"text", "src"}`` where ``src = [results file, dotted JSON path, format]``
names the number it shows, so the numbers of a table can be checked against results/*.json.

Modules: :mod:`.report` (the :class:`Report` and the ordered list of its sections), one module per section
(:mod:`.setup`, :mod:`.learning`, :mod:`.tables`, :mod:`.sweep`, :mod:`.data_efficiency`, :mod:`.estimators`,
:mod:`.verification`, :mod:`.timings`), :mod:`.format` (shared table and number formatting), :mod:`.text`
(sentences from results), :mod:`.write` (HTML and Markdown).
"""

from __future__ import annotations

from .format import ESTIMATORS, LABELS, METHOD_ORDER, box, cell, fmt, lookup, pct, pp1, results_name, x0_text
from .report import Report, sections
from .text import check_sentence, coverage_clause, two_by_two, verdict_of, verification_summary
from .write import write

__all__ = [
    "ESTIMATORS",
    "LABELS",
    "METHOD_ORDER",
    "Report",
    "box",
    "cell",
    "check_sentence",
    "coverage_clause",
    "fmt",
    "lookup",
    "pct",
    "pp1",
    "results_name",
    "sections",
    "two_by_two",
    "verdict_of",
    "verification_summary",
    "write",
    "x0_text",
]
