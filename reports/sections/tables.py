"""Tables I–II: safe rates of every method beside the paper's, and the differences that matter."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .format import LABELS, METHOD_ORDER, cell, fmt, pct, pp1, results_name
from .sweep import sweep_gap

if TYPE_CHECKING:
    from .report import Report


def tables(rep: Report) -> None:
    blocks = []
    head = [
        "method",
        "safe rate (ours)",
        "95% CI (Wilson)",
        "paper",
        "Δ vs SCBF (paired, 95% CI)",
        "QP fallbacks",
        "mean |u|",
    ]
    t1 = rep.unit("pinned", "pendulum")
    if t1:
        blocks.append(
            method_table(
                rep,
                "table-1",
                f"Table I — pendulum, {t1['summary']['methods']['scbf']['trajectories']} runs",
                [("pendulum", t1)],
                head,
            )
        )
    polys = [
        (uid, rep.unit("pinned", uid))
        for uid in ("polynomial-s010", "polynomial-s015")
        if rep.unit("pinned", uid)
    ]
    if polys:
        blocks.append(
            method_table(
                rep,
                "table-2",
                "Table II — polynomial system, b = 0.1x₂ and b = 0.15x₂",
                polys,
                ["safe rate", "95% CI", "paper", "Δ vs SCBF"],
            )
        )
    fits = []
    for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
        u = rep.unit("pinned", uid)
        fit = (u or {}).get("summary", {}).get("gp", {}).get("fit") if u else None
        if fit:
            state = "converged" if fit.get("converged") else "did NOT converge"
            fits.append(
                f"{uid}: {fit.get('optimizer')} {state} after {fit.get('iterations')} iterations of the kept restart "
                f"({fit.get('total_iterations')} in all, {fit.get('failed_restarts')} of {fit.get('restarts')} restarts "
                f"failed, −MLL/N = {fit.get('neg_mll_per_point', float('nan')):.4g})"
            )
    if fits:
        blocks.append(
            {
                "kind": "p",
                "text": "GP hyper-parameter fits of these runs (exact marginal likelihood): "
                + "; ".join(fits)
                + ".",
            }
        )
    blocks.append({"kind": "h3", "text": "Where our measurements differ from the paper, and why"})
    blocks.append({"kind": "ul", "items": differences(rep)})
    rep.section("Tables I and II: safe rates", blocks)


def method_table(rep: Report, tid: str, caption: str, units: list, head: list[str]) -> dict:
    multi = len(units) > 1
    header = ["method"] + ([f"{h} ({uid})" for uid, _ in units for h in head] if multi else head[1:])
    rows = []
    for m in METHOD_ORDER:
        row = [LABELS[m]]
        for uid, u in units:
            res = results_name("pinned", uid)
            if m not in u["summary"]["methods"]:
                row += ["–"] * (len(head) if multi else len(head) - 1)
                continue
            base = f"summary.methods.{m}"
            row += [
                cell(res, u, f"{base}.safe_rate", "pct"),
                cell(res, u, f"{base}.ci95", "ci"),
                cell(res, u, f"summary.paper.{m}", "paper") if m in u["summary"]["paper"] else "–",
                cell(res, u, f"{base}.diff_vs_scbf", "pp"),
            ]
            if not multi:
                row += [
                    cell(res, u, f"{base}.fallbacks", "int"),
                    cell(res, u, f"{base}.mean_abs_u", "g3"),
                ]
        rows.append(row)
    return {"kind": "table", "id": tid, "caption": caption, "header": header, "rows": rows}


def differences(rep: Report) -> list[str]:
    out = []
    for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
        u = rep.unit("pinned", uid)
        if not u:
            continue
        ms, paper = u["summary"]["methods"], u["summary"]["paper"]
        sc = ms["scbf"]
        for m in ("scbf", "ddscbf-nn", "cbf"):
            if m not in paper or m not in ms:
                continue
            r, (lo, hi), p = ms[m]["safe_rate"], ms[m]["ci95"], paper[m] / 100
            head = f"{uid}, {LABELS[m]}: paper {paper[m]:g}%, ours {pct(r)} {fmt((lo, hi), 'ci')}"
            if lo <= p <= hi:
                out.append(head + " — consistent: the paper's value lies inside our 95% interval.")
                continue
            why = ""
            if m == "scbf":
                why = (
                    "the oracle SCBF uses the true Δ, so its safe rate depends only on the set-up the paper leaves open "
                    "(x₀ set, horizon, α, nominal controller, m, the state box): this difference is one of set-up, not of learning."
                )
            elif m == "cbf":
                d = ms["cbf"]["diff_vs_scbf"]
                why = (
                    f"at the paper's noise the CBF and SCBF differ by only {fmt(d, 'pp')} (paired, same noise paths), "
                    f"because |Δ| ≤ {u['estimators']['true_abs_max']:.2g} on C is small beside the other terms of the constraint "
                    f"(α·sup h = {u['summary']['config']['filter']['alpha'] * rep.d['systems'][uid]['sup_h']:.2g}); "
                    f"the paper's CBF–SCBF gap is {paper['scbf'] - paper['cbf']:.1f} pp"
                )
                why += sweep_gap(rep, uid) + "."
            elif m == "ddscbf-nn":
                lr = u["learned"]
                b = u.get("behaviour", {})
                why = (
                    f"the MLP is trained on the paper estimator, whose O(dt) bias averages {u['estimators']['paper']['mean_error']:+.3g} "
                    f"while the true Δ averages {lr['true_mean']:+.3g}; the MLP's Δ̂ averages {lr['mlp']['mean_pred']:+.3g} over C "
                    f"(sup error {lr['mlp']['sup_error']:.3g}). "
                )
                if lr["mlp"]["mean_pred"] < lr["true_mean"]:
                    why += "The filter believes h falls faster than it does and demands h grow where the oracle lets it shrink"
                else:
                    why += "The filter believes h falls more slowly than it does, so it is less cautious than the oracle"
                why += f" (safe {pct(r)} vs SCBF {pct(sc['safe_rate'])}"
                if "ddscbf-nn" in b and "scbf" in b:
                    bn, bs_ = b["ddscbf-nn"], b["scbf"]
                    why += (
                        f"; mean min_t h {bn['mean_min_h']:.3g} vs {bs_['mean_min_h']:.3g}, final ‖x‖ {bn['final_dist']:.3g} vs "
                        f"{bs_['final_dist']:.3g}, mean |u| {bn['mean_abs_u']:.3g} vs {bs_['mean_abs_u']:.3g}"
                    )
                why += f"; {ms['ddscbf-nn']['fallbacks']} QP fallback steps vs {sc['fallbacks']})."
            out.append(f"{head} — differs by {pp1(r - p)}: {why}")
        gp = ms.get("ddscbf-gp")
        if gp:
            lr = u["learned"]["gp"]
            out.append(
                f"{uid}, {LABELS['ddscbf-gp']} (not in the paper): {pct(gp['safe_rate'])} {fmt(gp['ci95'], 'ci')}, "
                f"{fmt(gp['diff_vs_scbf'], 'pp')} vs the oracle SCBF; its GP mean has sup error {lr['sup_error']:.2g} on C "
                f"and its margin (global {lr['margin_global']:.2g}) covers |Δ − μ| on {100 * lr['coverage']:.1f}% of C."
            )
        b = u.get("behaviour", {})
        bs = b.get("scbf", {})
        if "unsafe_exit_median" in bs:
            n_unsafe = round((1 - sc["safe_rate"]) * sc["trajectories"])
            txt = (
                f"{uid}: where the failures come from — the oracle SCBF's {n_unsafe} unsafe trajectories leave C after a median "
                f"{bs['unsafe_exit_median']:.2g} s ({100 * bs['unsafe_early_fraction']:.0f}% within the first 10% of T = "
                f"{u['summary']['config']['horizon']:g} s) and start at a median h(x₀) = {bs['unsafe_h0_median']:.2g}, "
                f"against {b['h0_median']:.2g} over all x₀ (sup_C h = {b['sup_h']:g})"
            )
            if bs["unsafe_h0_median"] < 0.5 * b["h0_median"]:
                txt += (
                    "; they start close to the boundary, where the noise can carry the state out before any filter "
                    "acts, which is why all four methods lose about the same trajectories"
                )
            out.append(txt + ".")
        fb = {m: ms[m]["fallbacks"] for m in ms if ms[m]["fallbacks"]}
        if fb:
            parts = ", ".join(
                f"{LABELS[m]} {v} steps in {ms[m]['trajectories_with_fallback']} trajectories"
                for m, v in fb.items()
            )
            out.append(
                f"{uid}: the QP was infeasible at some steps ({parts}): no input with |u| ≤ 5 satisfies the constraint "
                "there, and the filter applies the most-safe input in U (fail-closed) instead of u_nom."
            )
    out.append(
        f"Sampling noise: with K runs a safe rate has a binomial standard error √(p(1−p)/K) ≈ "
        f"{100 * math.sqrt(0.25 / max(1, rep.d['size']['trajectories'])):.1f} pp at most (K = {rep.d['size']['trajectories']}), "
        "and the paper's own 1000-run numbers carry about 1 pp; differences of 2–3 pp are not evidence of a discrepancy."
    )
    return out
