"""The :class:`Report`: sections of blocks and figures, built by the section functions of :data:`SECTIONS`
(one module per section; a new section is a new module and one line in :data:`SECTIONS`)."""

from __future__ import annotations

import base64
from collections.abc import Callable


class Report:
    """Collects the sections and the figures (name → PNG bytes) of one report."""

    def __init__(self, data: dict) -> None:
        self.d = data
        self.units = data["units"]  # "stage/id" -> payload
        self.figures: dict[str, bytes] = {}
        self.sections: list[dict] = []

    def unit(self, stage: str, uid: str) -> dict | None:
        return self.units.get(f"{stage}/{uid}")

    def figure(self, name: str, png: bytes, caption: str) -> dict:
        self.figures[name] = png
        return {
            "kind": "figure",
            "name": name,
            "file": f"figures/{name}.png",
            "caption": caption,
            "b64": base64.b64encode(png).decode(),
        }

    def section(self, title: str, blocks: list[dict]) -> None:
        self.sections.append(
            {
                "id": f"s{len(self.sections) + 1}",
                "number": len(self.sections) + 1,
                "title": title,
                "blocks": blocks,
            }
        )

    def build(self) -> Report:
        for part in sections():
            part(self)
        return self


def sections() -> tuple[Callable[[Report], None], ...]:
    """The report's sections, in order: each a function that adds its section(s) to the report."""
    from . import data_efficiency, estimators, learning, logs, setup, sweep, tables, timings, verification
    from . import mismatch as mismatch_section
    from . import obstacles as obstacles_section

    return (
        setup.setup,
        learning.learning,
        learning.portraits,
        tables.tables,
        sweep.sweep,
        data_efficiency.data_efficiency,
        logs.section,
        obstacles_section.add,
        mismatch_section.add,
        estimators.estimators,
        verification.verification,
        timings.timings,
    )
