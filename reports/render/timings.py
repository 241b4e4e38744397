"""Timings of every unit of work."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .format import fmt

if TYPE_CHECKING:
    from .report import Report


def timings(rep: Report) -> None:
    per_stage: dict[str, list] = {}
    rows = []
    for key, u in rep.units.items():
        stage, uid = key.split("/", 1)
        per_stage.setdefault(stage, []).append(u["seconds"])
        tm = u.get("summary", {}).get("timings", {})
        detail = ", ".join(f"{k} {v:.1f}" for k, v in tm.items()) if tm else ""
        rows.append([stage, uid, fmt(u["seconds"], "s"), detail, u["key"]])
    total = sum(sum(v) for v in per_stage.values())
    stage_rows = [[s, str(len(v)), fmt(sum(v), "s")] for s, v in per_stage.items()] + [
        ["total", str(len(rows)), fmt(total, "s")]
    ]
    prov = rep.d["provenance"]
    env = [[k, v] for k, v in prov.get("versions", {}).items()]
    env += [
        ["git revision", prov.get("git", "unknown")],
        ["code version (cache key)", rep.d["code_version"]],
        ["machine", f"{prov.get('machine')} · {prov.get('cpus')} CPUs"],
        ["torch threads per worker", str(rep.d["threads"])],
        ["seed", str(rep.d["seed"])],
        ["report size", rep.d["size"]["name"]],
    ]
    blocks = [
        {
            "kind": "p",
            "text": "Compute time of each unit of work as measured when it was computed (a cached build reuses them; "
            "units run in parallel worker processes, so the wall time of a build is shorter than the total). "
            "This build's own wall time and cache hits are in build.json.",
        },
        {
            "kind": "table",
            "id": "table-stage-times",
            "caption": "Compute time per stage",
            "header": ["stage", "units", "compute time"],
            "rows": stage_rows,
        },
        {
            "kind": "table",
            "id": "table-unit-times",
            "caption": "Compute time per unit (and the experiment's own breakdown, s)",
            "header": ["stage", "unit", "time", "breakdown", "cache key"],
            "rows": rows,
        },
        {
            "kind": "table",
            "id": "table-environment",
            "caption": "Environment (of the computed results)",
            "header": ["item", "value"],
            "rows": env,
        },
    ]
    warns = sorted({w for u in rep.units.values() for w in u.get("warnings", [])})
    if warns:
        blocks.append({"kind": "p", "text": "Warnings raised while computing:"})
        blocks.append({"kind": "ul", "items": warns[:30]})
    rep.section("Timings and environment", blocks)
