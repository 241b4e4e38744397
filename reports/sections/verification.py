"""The verification checks: each statistic beside its bound, and the negative controls."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .. import figures
from .format import cell, results_name
from .text import check_sentence, verdict_of, verification_summary

if TYPE_CHECKING:
    from .report import Report


def verification(rep: Report) -> None:
    rows, ctrl_rows, figs, checks = [], [], [], []
    for key, u in rep.units.items():
        if not key.startswith("verify/"):
            continue
        c = u["check"]
        checks.append((c, u["experiment"]))
        res = results_name("verify", key.split("/", 1)[1])
        ctrls = c.get("negative_controls", [])
        n_fail = sum(not x["passed"] for x in ctrls)
        rows.append(
            [
                c["name"],
                u["experiment"],
                cell(res, u, "check.statistic", "g6"),
                cell(res, u, "check.bound", "g6"),
                "yes" if c["passed"] else "no",
                f"{n_fail}/{len(ctrls)}",
                verdict_of(c),
                cell(res, u, "check.seconds", "s"),
            ]
        )
        for i, x in enumerate(ctrls):
            ctrl_rows.append(
                [
                    c["name"],
                    u["experiment"],
                    x["name"],
                    cell(res, u, f"check.negative_controls.{i}.statistic", "g6"),
                    cell(res, u, f"check.negative_controls.{i}.bound", "g6"),
                    "fails (as it must)" if not x["passed"] else "holds: cannot be told from the real thing",
                ]
            )
        figs.append({"kind": "h3", "text": f"{c['name']} — {u['experiment']}: {verdict_of(c)}"})
        figs.append({"kind": "p", "text": f"{u['doc']} " + check_sentence(c)})
        figs.append(
            rep.figure(
                f"verify_{u['experiment']}_{c['name']}",
                figures.check_curves(c),
                f"{c['name']} on {u['experiment']}",
            )
        )
    blocks = [
        {
            "kind": "p",
            "text": f"The verification checks ({rep.d['size']['verify_text']}), each with its measured statistic, its bound, "
            "its negative controls (planted defects run under the same settings, which must fail) and its "
            "verdict: pass only when the real thing passes and every control fails; inconclusive when a "
            "control holds (the check cannot tell it from the real thing) or a stated hypothesis gate fails. "
            + verification_summary(checks),
        },
        {
            "kind": "table",
            "id": "table-verification",
            "caption": "Verification checks",
            "header": [
                "check",
                "experiment",
                "statistic",
                "bound",
                "passed",
                "controls failed",
                "verdict",
                "seconds",
            ],
            "rows": rows,
        },
        {
            "kind": "table",
            "id": "table-verification-controls",
            "caption": "Negative controls (each must fail)",
            "header": ["check", "experiment", "control", "statistic", "bound", "outcome"],
            "rows": ctrl_rows,
        },
    ] + figs
    rep.section("Verification", blocks)
