"""The noise sweeps: safe rates against the noise scale."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .. import figures
from .format import LABELS, METHOD_ORDER, cell, fmt, pct, pp1, results_name

if TYPE_CHECKING:
    from .report import Report


def sweep(rep: Report) -> None:
    panels, rows = [], []
    for uid in ("pendulum", "polynomial-s010"):
        pts = sweep_points(rep, uid)
        if not pts:
            continue
        methods = [m for m in METHOD_ORDER if all(m in u["summary"]["methods"] for _, u in pts.values())]
        panels.append(
            {
                "title": uid,
                "points": {
                    m: [
                        (s, u["summary"]["methods"][m]["safe_rate"], *u["summary"]["methods"][m]["ci95"])
                        for s, (_, u) in pts.items()
                    ]
                    for m in methods
                },
            }
        )
        for s, (res, u) in pts.items():
            K = u["summary"]["methods"]["scbf"]["trajectories"]
            rows.append(
                [uid, f"×{s:g}", str(K)]
                + [cell(res, u, f"summary.methods.{m}.safe_rate", "pct") for m in METHOD_ORDER]
                + [
                    cell(res, u, "summary.methods.cbf.diff_vs_scbf", "pp"),
                    cell(res, u, "summary.methods.ddscbf-gp.diff_vs_scbf", "pp"),
                ]
            )
    blocks = [
        {
            "kind": "p",
            "text": (
                "The same systems with the diffusion b multiplied by the noise scale; every scale has its own data, fits and "
                f"Monte Carlo (Δ changes with the noise). ×1 is the pinned run; {rep.d['size']['sweep_text']}. On the polynomial "
                "system polynomial-s015 (b = 0.15x₂) is the point ×1.5."
            ),
        }
    ]
    if panels:
        blocks.append(
            rep.figure(
                "noise_sweep",
                figures.sweep(panels),
                "Safe rate against noise scale, 95% Wilson intervals.",
            )
        )
        blocks.append(
            {
                "kind": "table",
                "id": "table-sweep",
                "caption": "Noise sweep: safe rates",
                "rows": rows,
                "header": ["system", "noise", "K"]
                + [LABELS[m] for m in METHOD_ORDER]
                + ["CBF − SCBF", "DDSCBF-GP − SCBF"],
            }
        )
        blocks.append({"kind": "ul", "items": sweep_text(rep)})
    rep.section("Noise sweep", blocks)


def sweep_points(rep: Report, uid: str) -> dict[float, dict]:
    """noise scale → summary, for the pinned run and its sweep runs (and polynomial-s015 as ×1.5)."""
    pts = {}
    base = rep.unit("pinned", uid)
    if base:
        pts[base["summary"]["noise_scale"]] = (results_name("pinned", uid), base)
    if uid == "polynomial-s010" and rep.unit("pinned", "polynomial-s015"):
        u = rep.unit("pinned", "polynomial-s015")
        pts[u["summary"]["noise_scale"]] = (results_name("pinned", "polynomial-s015"), u)
    for key, u in rep.units.items():
        if key.startswith("sweep/") and u["spec"]["experiment"] == uid:
            pts[u["summary"]["noise_scale"]] = (results_name("sweep", key.split("/", 1)[1]), u)
    return dict(sorted(pts.items()))


def sweep_gap(rep: Report, uid: str) -> str:
    pts = sweep_points(rep, uid)
    if len(pts) < 2:
        return ""
    parts = []
    for s, (_, u) in pts.items():
        d = u["summary"]["methods"]["cbf"]["diff_vs_scbf"]
        parts.append(f"×{s:g}: {fmt(d, 'pp')}")
    return (
        "; the sweep shows them separating as the noise grows (CBF − SCBF at noise " + ", ".join(parts) + ")"
    )


def sweep_text(rep: Report) -> list[str]:
    out = []
    for uid in ("pendulum", "polynomial-s010"):
        pts = sweep_points(rep, uid)
        if len(pts) < 2:
            continue
        lo_s, hi_s = min(pts), max(pts)
        a, b = pts[lo_s][1]["summary"]["methods"], pts[hi_s][1]["summary"]["methods"]
        txt = (
            f"{uid}: from noise ×{lo_s:g} to ×{hi_s:g} the SCBF safe rate goes {pct(a['scbf']['safe_rate'])} → {pct(b['scbf']['safe_rate'])}, "
            f"CBF {pct(a['cbf']['safe_rate'])} → {pct(b['cbf']['safe_rate'])} (CBF − SCBF {pp1(a['cbf']['diff_vs_scbf'][0])} → "
            f"{pp1(b['cbf']['diff_vs_scbf'][0])}), DDSCBF-GP {pct(a['ddscbf-gp']['safe_rate'])} → {pct(b['ddscbf-gp']['safe_rate'])} "
            f"(vs SCBF {pp1(b['ddscbf-gp']['diff_vs_scbf'][0])} at ×{hi_s:g}), DDSCBF-NN {pct(a['ddscbf-nn']['safe_rate'])} → "
            f"{pct(b['ddscbf-nn']['safe_rate'])}."
        )
        out.append(txt)
    return out
