"""A :class:`~ddscbf_gp.margins.core.Margin` as plain data and back (the deployable bundle of
:class:`ddscbf_gp.learned.LearnedDelta` stores it next to its model)."""

from __future__ import annotations

from .core import Margin, MarginKind

__all__ = ["margin_state", "margin_from_state"]


def margin_state(m) -> dict:
    """The margin's numbers as primitives (the breakdown JSON-ready: plain numbers, lists and strings; a
    ``band`` margin's per-cell table as tensors under ``table``)."""
    out = {
        "kind": m.kind.value,
        "global_value": float(m.global_value),
        "heuristic": bool(m.heuristic),
        "offset": float(m.offset),
        "sd_coefficient": float(m.sd_coefficient),
        "breakdown": m.to_dict()["breakdown"],
    }
    table = getattr(m, "table", None)
    if table is not None:
        out["table"] = table.state()
    return out


def margin_from_state(d: dict, model) -> Margin:
    """The :class:`Margin` of a :func:`margin_state` dict, for ``model`` (the learner it was computed for)."""
    from .band import CellTable

    return Margin(
        kind=MarginKind(d["kind"]),
        global_value=d["global_value"],
        breakdown=d["breakdown"],
        heuristic=d["heuristic"],
        offset=d["offset"],
        sd_coefficient=d["sd_coefficient"],
        model=model,
        table=CellTable.from_state(d["table"]) if d.get("table") is not None else None,
    )
