"""The estimators and the learner × estimator 2×2."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .. import figures
from .format import ESTIMATORS, cell, pct, results_name
from .text import coverage_clause, two_by_two

if TYPE_CHECKING:
    from .report import Report


def estimators(rep: Report) -> None:
    rows = []
    for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
        u = rep.unit("pinned", uid)
        if not u:
            continue
        res = results_name("pinned", uid)
        for e in ESTIMATORS:
            b = f"estimators.{e}"
            rows.append(
                [
                    uid,
                    figures.ESTIMATOR_LABELS[e],
                    cell(res, u, f"{b}.mean_error", "e2"),
                    cell(res, u, f"{b}.mean_error_se", "e2"),
                    cell(res, u, f"{b}.bias_bound_mean", "e2"),
                    cell(res, u, f"{b}.mean_se", "e2"),
                    cell(res, u, f"{b}.rmse", "e2"),
                    cell(res, u, f"{b}.max_abs_error", "e2"),
                    cell(res, u, f"{b}.snr", "g3"),
                    cell(res, u, "estimators.true_abs_max", "e2"),
                ]
            )
    blocks = [
        {
            "kind": "p",
            "text": "Estimates Δ̃ at the N data points of each pinned dataset against the true Δ (verification-side oracle). "
            "'mean error' is the bias averaged over the points (± its standard error); 'predicted bias' is the paper "
            "estimator's leading term ½FᵀHF·dt averaged over the points (0 for the unbiased estimators); SNR is the median "
            "of |Δ|/SE.",
        },
        {
            "kind": "table",
            "id": "table-estimators",
            "caption": "Estimators: bias, standard error and error against the true Δ",
            "header": [
                "dataset",
                "estimator",
                "mean error (bias)",
                "± SE of mean",
                "predicted bias",
                "mean SE",
                "RMSE",
                "max |error|",
                "median SNR",
                "max |Δ|",
            ],
            "rows": rows,
        },
        {"kind": "h3", "text": "Effect of the biased estimator on the closed loop"},
        {
            "kind": "p",
            "text": (
                "DDSCBF-GP trained on the paper estimator's data against the default quadratic-variation data (same samples, same "
                "x₀, same noise paths). 'mean |u − u_nom|' is how far the filter holds the input from the nominal controller: the "
                "time-average of |u − u_nom| over the steps inside C, averaged over all trajectories; 'mean min_t h' is how far "
                "from the boundary the trajectories stay (the minimum of h along each, averaged); 'final ‖x‖' is the mean "
                "distance from the origin at T of the trajectories that stayed safe (the nominal objective of Example 2 is the origin)."
            ),
        },
    ]
    rows, twobytwo = [], []
    for uid in ("pendulum", "polynomial-s010"):
        base, alt = rep.unit("pinned", uid), rep.unit("estimators", uid)
        if not base or not alt:
            continue
        rb, ra = results_name("pinned", uid), results_name("estimators", uid)
        for label, res, u, m, est in (
            ("GP", rb, base, "ddscbf-gp", "quadratic_variation"),
            ("GP", ra, alt, "ddscbf-gp", "paper"),
            ("SCBF (oracle)", rb, base, "scbf", "true Δ"),
        ):
            s = f"summary.methods.{m}"
            rows.append(
                [
                    uid,
                    label,
                    est,
                    cell(res, u, f"{s}.safe_rate", "pct"),
                    cell(res, u, f"{s}.ci95", "ci"),
                    cell(res, u, f"{s}.diff_vs_scbf", "pp"),
                    cell(res, u, f"behaviour.{m}.intervention", "g3"),
                    cell(res, u, f"behaviour.{m}.mean_abs_u", "g3"),
                    cell(res, u, f"behaviour.{m}.mean_min_h", "g3"),
                    cell(res, u, f"behaviour.{m}.final_dist", "g3"),
                    cell(res, u, f"{s}.fallbacks", "int"),
                    cell(res, u, "learned.gp.mean_pred", "e2")
                    if m == "ddscbf-gp"
                    else cell(res, u, "learned.true_mean", "e2"),
                ]
            )
        twobytwo += two_by_two(uid, (rb, base), (ra, alt))
    if rows:
        blocks.append(
            {
                "kind": "table",
                "id": "table-estimator-effect",
                "caption": "DDSCBF-GP: paper estimator vs quadratic variation",
                "header": [
                    "system",
                    "learner",
                    "training data",
                    "safe rate",
                    "95% CI",
                    "Δ vs SCBF",
                    "mean |u − u_nom|",
                    "mean |u|",
                    "mean min_t h",
                    "final ‖x‖",
                    "QP fallbacks",
                    "mean Δ̂ over C (true: SCBF row)",
                ],
                "rows": rows,
            }
        )
        blocks.append({"kind": "h3", "text": "Learner × estimator (DESIGN.md §3)"})
        blocks.append(
            {
                "kind": "p",
                "text": "The 2×2 separates the two changes from the paper's method: the learner (MLP → GP with a "
                "margin) and the estimator (paper → quadratic variation). DDSCBF-NN is the paper's cell (MLP, paper).",
            }
        )
        blocks.append(
            {
                "kind": "table",
                "id": "table-2x2",
                "caption": "Safe rate, paired difference vs SCBF and mean |u − u_nom| per learner and estimator",
                "header": [
                    "system",
                    "learner",
                    "paper: safe rate",
                    "paper: Δ vs SCBF",
                    "paper: |u − u_nom|",
                    "QV: safe rate",
                    "QV: Δ vs SCBF",
                    "QV: |u − u_nom|",
                ],
                "rows": twobytwo,
            }
        )
        blocks.append({"kind": "ul", "items": estimator_text(rep)})
    rep.section("Estimators", blocks)


def estimator_text(rep: Report) -> list[str]:
    out = []
    for uid in ("pendulum", "polynomial-s010"):
        base, alt = rep.unit("pinned", uid), rep.unit("estimators", uid)
        if not base or not alt:
            continue
        e = base["estimators"]
        qv, pa = base["summary"]["methods"]["ddscbf-gp"], alt["summary"]["methods"]["ddscbf-gp"]
        bq, bp = base["behaviour"]["ddscbf-gp"], alt["behaviour"]["ddscbf-gp"]
        ratio = e["paper"]["mean_se"] / e["quadratic_variation"]["mean_se"]
        out.append(
            f"{uid}: the paper estimator's bias averages {e['paper']['mean_error']:+.2e} against a true Δ of at most "
            f"{e['true_abs_max']:.2e} in magnitude, and its SE is {ratio:.0f}× that of quadratic variation. A GP on those data "
            f"learns Δ̂ ≈ {alt['learned']['gp']['mean_pred']:+.2e} on average (true {alt['learned']['true_mean']:+.2e}), with a "
            f"margin of {alt['learned']['gp']['margin_global']:.2g} (QV: {base['learned']['gp']['margin_global']:.2g}) that covers |Δ − μ| on "
            f"{100 * alt['learned']['gp']['coverage']:.1f}% of C (QV: {100 * base['learned']['gp']['coverage']:.1f}%)"
            + coverage_clause(alt["learned"]["gp"]["coverage"], base["summary"]["config"]["gp"]["margin"])
            + ". Closed loop: safe "
            f"{pct(pa['safe_rate'])} vs {pct(qv['safe_rate'])} with QV data, mean |u − u_nom| {bp['intervention']:.3g} vs {bq['intervention']:.3g}, "
            f"mean min_t h {bp['mean_min_h']:.3g} vs {bq['mean_min_h']:.3g}, final ‖x‖ {bp['final_dist']:.3g} vs {bq['final_dist']:.3g}, "
            f"QP fallback steps {pa['fallbacks']} vs {qv['fallbacks']}. "
        )
        if bp["mean_min_h"] > 1.5 * bq["mean_min_h"] and bp["intervention"] < bq["intervention"]:
            out[-1] += (
                "The biased Δ̂ makes the filter drive the state towards the interior of C early; once there the "
                "constraint is inactive, which is why its time-averaged |u − u_nom| is smaller, not larger."
            )
    return out
