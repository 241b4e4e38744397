"""Timings of every unit of work."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .format import fmt

if TYPE_CHECKING:
    from .report import Report


def timings(rep: Report) -> None:
    per_stage: dict[str, list] = {}
    cpu_stage: dict[str, list] = {}
    rows = []

    def cpu_text(v):
        return "–" if v is None else fmt(v, "s")

    for key, u in rep.units.items():
        stage, uid = key.split("/", 1)
        per_stage.setdefault(stage, []).append(u["seconds"])
        cpu_stage.setdefault(stage, []).append(u.get("cpu_seconds"))
        tm = u.get("summary", {}).get("timings", {})
        detail = ", ".join(f"{k} {v:.1f}" for k, v in tm.items()) if tm else ""
        rows.append([stage, uid, fmt(u["seconds"], "s"), cpu_text(u.get("cpu_seconds")), detail, u["key"]])

    def cpu_sum(vs):
        return None if any(v is None for v in vs) else sum(vs)

    total = sum(sum(v) for v in per_stage.values())
    all_cpu = [c for v in cpu_stage.values() for c in v]
    stage_rows = [
        [s, str(len(v)), fmt(sum(v), "s"), cpu_text(cpu_sum(cpu_stage[s]))] for s, v in per_stage.items()
    ] + [["total", str(len(rows)), fmt(total, "s"), cpu_text(cpu_sum(all_cpu))]]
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
            "units run in parallel worker processes, so the wall time of a build is shorter than the total): wall "
            "seconds, and the CPU seconds of its worker process — on a shared machine the wall time grows with the "
            "load and the CPU time much less. This build's own wall time, cache hits and critical path are in "
            "build.json.",
        },
        {
            "kind": "table",
            "id": "table-stage-times",
            "caption": "Compute time per stage",
            "header": ["stage", "units", "compute time (wall)", "CPU"],
            "rows": stage_rows,
        },
        {
            "kind": "table",
            "id": "table-unit-times",
            "caption": "Compute time per unit (and the experiment's own breakdown, s)",
            "header": ["stage", "unit", "wall", "CPU", "breakdown", "cache key"],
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
