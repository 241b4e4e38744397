"""A :class:`~ddscbf_gp.margins.core.Margin` as plain data and back (the deployable bundle of
:class:`ddscbf_gp.learned.LearnedDelta` stores it next to its model)."""

from __future__ import annotations

from .core import Margin, MarginKind
from .sigma import SigmaMargin

__all__ = ["margin_state", "margin_from_state"]


def margin_state(m) -> dict:
    """The margin's numbers as primitives (the breakdown JSON-ready: plain numbers, lists and strings).

    A ``band`` margin's per-cell table is stored as tensors under ``table``; a
    :class:`~ddscbf_gp.margins.sigma.SigmaMargin` also stores its per-entry offsets and coefficients, β and ε.
    """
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
    if isinstance(m, SigmaMargin):
        out["sigma"] = {
            "offsets": [float(v) for v in m.offsets],
            "coefs": [float(v) for v in m.coefs],
            "beta": None if m.beta is None else float(m.beta),
            "epsilon": float(m.epsilon),
        }
    return out


def margin_from_state(d: dict, model):
    """The margin of a :func:`margin_state` dict, for ``model`` (the learner it was computed for): a
    :class:`Margin` (with its per-cell table for ``band``), or a
    :class:`~ddscbf_gp.margins.sigma.SigmaMargin` for a Σ model's Δ̂_h."""
    from .band import CellTable

    if "sigma" in d:
        sg = d["sigma"]
        return SigmaMargin(
            kind=MarginKind(d["kind"]),
            global_value=d["global_value"],
            breakdown=d["breakdown"],
            heuristic=d["heuristic"],
            model=model,
            offsets=tuple(sg["offsets"]),
            coefs=tuple(sg["coefs"]),
            beta=sg["beta"],
            epsilon=sg["epsilon"],
        )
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
