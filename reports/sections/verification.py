"""The verification checks: each statistic beside its bound, and the negative controls."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .. import figures
from .format import cell, results_name
from .text import check_sentence, verdict_of, verification_summary

if TYPE_CHECKING:
    from .report import Report


def verification(rep: Report) -> None:
    rows, ctrl_rows, figs, checks, synthetic = [], [], [], [], []
    for key, u in rep.units.items():
        if not key.startswith("verify/"):
            continue
        c = u["check"]
        checks.append((c, u["experiment"]))
        res = results_name("verify", key.split("/", 1)[1])
        ctrls = c.get("negative_controls", [])
        n_fail = sum(not x["passed"] for x in ctrls)
        where = SYNTHETIC if c["name"] in SYNTHETIC_CHECKS else u["experiment"]
        if c["name"] in SYNTHETIC_CHECKS:
            synthetic.append((c, res, u))
        rows.append(
            [
                c["name"],
                where,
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
                    where,
                    x["name"],
                    cell(res, u, f"check.negative_controls.{i}.statistic", "g6"),
                    cell(res, u, f"check.negative_controls.{i}.bound", "g6"),
                    "fails (as it must)" if not x["passed"] else "holds: cannot be told from the real thing",
                ]
            )
        if c["name"] in SYNTHETIC_CHECKS:  # its table (below) is its figure
            continue
        figs.append({"kind": "h3", "text": f"{c['name']} — {where}: {verdict_of(c)}"})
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
    ]
    for c, res, u in synthetic:
        blocks += synthetic_coverage(c, res, u)
    rep.section("Verification", blocks + figs)


#: checks whose truth is synthetic (drawn from a known prior), not the experiment's system
SYNTHETIC_CHECKS = ("band_coverage",)
SYNTHETIC = "synthetic GP truths"


def synthetic_coverage(c: dict, res: str, u: dict) -> list[dict]:
    """The band's simultaneous coverage on synthetic truths: per setting, the band's violation rate and each
    planted defect's, against the pass bound δ + 2·SE; the ML-II + Laplace pipeline's rate beside them."""
    from verification.checks.band_coverage import CONTROLS

    d = c["details"]
    rows = []
    for k, o in enumerate(d["settings"]):
        st = o["setting"]
        rates = o["rates"]
        rows.append(
            [
                f"known prior: ℓ = {st['lengthscale']:g}, N = {st['points']}, SE {st['se'][0]:g}–{st['se'][1]:g}",
                str(o["R"]),
                cell(res, u, f"check.details.settings.{k}.rates.band", "g3"),
                *(f"{rates[name]:.3g}" for name in CONTROLS),  # names with a dot: no cell path
                f"{c['bound']:.3g}",
                f"{o['c']:.3g}",
            ]
        )
    ml2 = d.get("ml2") or {}
    if ml2:
        st = d["settings"][0]["setting"]
        rows.append(
            [
                f"ML-II + Laplace (the library's fit), ℓ = {st['lengthscale']:g}, N = {st['points']}"
                + ("" if ml2.get("in_verdict") else "; reported, not in the verdict"),
                str(ml2["replicates"]),
                cell(res, u, "check.details.ml2.rate_laplace", "g3"),
                f"{ml2['rate_laplace_c_div_1.15']:.3g}",
                "–",
                "–",
                "–",
                f"{ml2['bound']:.3g}",
                f"{ml2['c_laplace_median']:.3g} (plug-in {ml2['c_plugin_median']:.3g})",
            ]
        )
    R = d["R"]
    return [
        {
            "kind": "p",
            "text": "Simultaneous coverage of the band on synthetic truth (check band_coverage, "
            f"`ddscbf-gp verify pendulum --quick --check band_coverage`; R = {R} replicates per setting): Δ drawn "
            "from a known GP prior on [0, 1]², the library's band built from the noisy data, a violation when "
            "Δ̂ − Δ > m anywhere on a lattice 4× finer than the band's grid. Pass: violation rate ≤ δ + 2·SE (δ = "
            f"{d['delta']:g}; false-failure probability {d['false_failure_probability']:.3f} per setting at a true "
            "rate of exactly δ). Each planted defect (c ÷ 1.15, the pointwise 1.645·sd band, a truth rougher than "
            "the prior (ℓ × 0.9), SEs ÷ 3 in the fit) must exceed that bound. The ML-II replicates refit the GP per "
            "replicate (seconds each); they enter the verdict from 200 replicates, at full size. Verdict: "
            f"{verdict_of(c)}.",
        },
        {
            "kind": "table",
            "id": "table-synthetic-coverage",
            "caption": "Synthetic coverage of the band (violation rates; the controls must exceed the bound)",
            "header": [
                "setting",
                "replicates",
                "band",
                "c ÷ 1.15",
                "pointwise 1.645·sd",
                "truth ℓ × 0.9",
                "SEs ÷ 3",
                "bound δ + 2·SE",
                "c (median)",
            ],
            "rows": rows,
        },
    ]
