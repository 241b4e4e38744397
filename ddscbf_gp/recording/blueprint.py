"""The default viewer layout (rerun blueprint) of a recording: the phase plane with the safe set and all
trajectories, one h / u plot per method, the GP field, the verification curves, the text logs."""

from __future__ import annotations

from typing import Any

import rerun.blueprint as rrb

__all__ = ["make_blueprint"]


def make_blueprint(rec) -> rrb.Blueprint:
    """The default viewer layout of what ``rec`` (a :class:`~ddscbf_gp.recording.recorder.Recorder`) logged."""
    tabs: list[Any] = []
    plane = list(rec._world) + [f"methods/{m}/{part}" for m in rec._methods for part in ("phase", "exits")]
    plane += [f"{e}/**" for e in rec._world]
    if plane:
        tabs.append(rrb.Spatial2DView(name="phase plane", origin="/", contents=[f"+ /{c}" for c in plane]))
    for m in rec._methods:
        tabs.append(
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"{m}: h(X_t)", origin=f"/methods/{m}/h"),
                rrb.TimeSeriesView(name=f"{m}: u(t)", origin=f"/methods/{m}/u"),
                name=m,
            )
        )
    if "gp" in rec._parts:
        g = rec._gp_entity
        over = [f"+ /{e}" for e in rec._world]
        views = [
            rrb.Spatial2DView(name="GP mean", origin="/", contents=[f"+ /{g}/mean", *over]),
            rrb.Spatial2DView(name="GP band width", origin="/", contents=[f"+ /{g}/band", *over]),
        ]
        if "gp_true" in rec._parts:
            views.append(
                rrb.Spatial2DView(name="true delta", origin="/", contents=[f"+ /{g}/true_delta", *over])
            )
        views.append(rrb.TextDocumentView(name="GP legend", origin=f"/{g}/legend"))
        tabs.append(rrb.Grid(*views, name="GP field"))
    for c in rec._curves:
        tabs.append(rrb.TimeSeriesView(name=c, origin=f"/{c}"))
    if rec._text_entities:
        tabs.append(
            rrb.TextLogView(name="events", origin="/", contents=[f"+ /{e}" for e in rec._text_entities])
        )
    if not tabs:
        return rrb.Blueprint(auto_layout=True, auto_views=True)
    parts: list[Any] = [rrb.Tabs(*tabs)]
    timeline = "t" if rec._methods else ("index" if rec._curves else None)
    if timeline is not None:
        parts.append(rrb.TimePanel(timeline=timeline))
    return rrb.Blueprint(*parts, collapse_panels=False)
