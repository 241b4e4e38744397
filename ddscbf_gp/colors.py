"""One colour per method, shared by the rerun recordings and the report's matplotlib figures (no rerun here)."""

from __future__ import annotations

from .filters import Method

__all__ = ["DEFAULT_METHOD_COLOR", "METHOD_COLORS", "method_color"]

#: Fixed colour (RGB, 0-255) per method; other names get :data:`DEFAULT_METHOD_COLOR`.
METHOD_COLORS: dict[str, tuple[int, int, int]] = {
    Method.CBF.value: (31, 119, 180),  # blue
    Method.SCBF.value: (255, 127, 14),  # orange
    Method.DDSCBF_NN.value: (148, 103, 189),  # purple
    Method.DDSCBF_GP.value: (44, 160, 44),  # green
}
DEFAULT_METHOD_COLOR: tuple[int, int, int] = (127, 127, 127)


def method_color(method: str) -> tuple[int, int, int]:
    """RGB colour of a method: a fixed palette for cbf, scbf, ddscbf-nn, ddscbf-gp, grey otherwise."""
    return METHOD_COLORS.get(method, DEFAULT_METHOD_COLOR)
