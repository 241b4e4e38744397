"""Proposition 1: strict-mode safe rates from level sets h(x₀) = c·sup_C h against h(x₀)/sup_C h.

Judged at the noise scale ×10 (where the plain CBF can fall below the certificate) on the same states
and Brownian paths for: DDSCBF-GP (the verdict), the oracle SCBF (positive control: it must pass, else
the setting is inconclusive with that reason), and the negative controls — the plain CBF (Δ̂ ≡ 0, no
margin: a filter that ignores its model) and a planted learning error Δ̂ = Δ + c (margin 0) with c twice
the size at which the c-martingale form of the certificate, (h₀ − (c − ε)T)/sup h, is ≤ 0. The
pinned-noise run is reported beside it. Proposition 1's hypothesis (sup_{u∈U} Âh ≥ σ + ε at every
x ∈ C) is a gate: where it fails at any point of the grid of C, or more than 1% of the simulated steps
fall back to the most-safe input, the all-of-C certificate is inconclusive with that reason (the theorem
does not apply, so a shortfall is no contradiction). Then the certificate is tested where the
hypothesis holds, on the band {0 < h < top} below the lowest failing grid or local-search point and the
lowest visited state where DDSCBF-GP or the oracle fell back (:func:`_band`: it covers leaving C before h
first reaches ``top``), over ``BAND_HORIZON`` times the experiment's horizon, when that band is at least
``MIN_BAND`` of sup_C h; otherwise the gate stays. (At a smooth maximiser x* of h inside X, ∇h = 0 gives L_f h = L_g h = 0 and
∇²h ⪯ 0 gives Δ(x*) = ½tr(Σ∇²h) ≤ 0 < σ + ε: the hypothesis on all of C needs sup_C h on the boundary of X.)
"""

from __future__ import annotations

import dataclasses

from ..base import CheckResult, Context
from ._certificates import (
    CONTROLS,
    DISCRIMINATING_NOISE,
    EXITS_NOTE,
    GATE_FALLBACK,
    GATE_INFEASIBLE,
    PLANTED_FACTOR,
    POSITIVE,
    control_list,
    judge,
    level_set_rates,
    rate_curve,
    run_settings,
    strict_hypothesis,
)
from ._common import fitted

CONFIDENCE = 0.999
BAND_LEVELS = (0.5, 0.75, 0.95)  # start levels as fractions of top
MIN_BAND = 0.2  # a band {0 < h < top} thinner than this share of sup_C h is not tested (the gate stays)
BAND_NOISE = (DISCRIMINATING_NOISE, 5.0, 3.0, 2.0)  # the band is tested at the largest of these with a band
#: the band's horizon in multiples of the experiment's: Proposition 1 bounds P[stay in C for all t ≥ 0], so a
#: longer simulated horizon is closer to what it claims; over the experiment's own horizon the plain CBF (whose
#: omitted Itô term Δ < 0 pulls h down only slowly) stays within about one SE of the certificate
BAND_HORIZON = 3.0


def _band(ctx: Context, cfg, K: int, eps: float) -> dict:
    """Proposition 1 on the band ``{0 < h < top}`` of C on whose grid points its hypothesis holds (``top`` =
    the smallest h at a grid point where sup_u Âh < σ + ε or, for the oracle, sup_u Ah < ε), at the largest
    noise factor of ``BAND_NOISE`` whose band is at least ``MIN_BAND``·sup_C h (the larger the noise, the
    more the CBF falls short, but the more of C fails the hypothesis: at ×10 on the pendulum it fails next to
    the boundary, on the line L_g h = 0).

    Kushner's argument on the band: h(X_{t∧τ}) is a submartingale up to the exit τ of the band, so
    ``P[h > 0 until T or until h first reaches top] ≥ h(x₀)/top``: what the certificate then covers is
    leaving C before reaching the top level set, not staying in C forever. Levels 0.5, 0.75, 0.95 of top;
    judged like the full check, with the same controls (planted c twice the size at which the
    c-martingale form (h₀ − (c − ε)T)/top is ≤ 0) and the oracle SCBF as positive control."""
    scanned = {}
    for factor in BAND_NOISE:
        sub = ctx.with_noise(factor)
        margin = fitted(sub)[2]
        sup, top = sub.system.barrier.sup(), strict_hypothesis(sub, margin.global_value, eps)["band_top"]
        scanned[f"×{factor:g}"] = top / sup
        if top >= MIN_BAND * sup:
            break
    else:
        return {
            "run": None,
            "band_top_over_sup": scanned,
            "why": "the hypothesis fails near h = 0 at every noise scanned",
        }
    fr = list(BAND_LEVELS)
    levels = [c * top / sup for c in fr]
    T = BAND_HORIZON * sub.experiment.horizon
    planted = PLANTED_FACTOR * (eps + max(fr) * top / T)
    grid_top = top
    rows, margin, top = level_set_rates(sub, cfg, levels, K, T, "prob_bound_strict_band", planted, top=top)
    if not rows["ddscbf-gp"]:
        return {
            "run": None,
            "band_top_over_sup": scanned,
            "why": f"every level starts above the band's top {top:.4g} (the lowest h at a fallback)",
        }
    held = {n: judge(r, lambda r: r["h0_over_sup"] * sup / top, CONFIDENCE) for n, r in rows.items()}
    share = sum(r["fallbacks"] for r in rows["ddscbf-gp"]) / max(
        sum(r["steps"] for r in rows["ddscbf-gp"]), 1
    )
    # no fallback-share gate on the band: its top lies at or below every fallback of DDSCBF-GP and the oracle
    # (level_set_rates), so the share of fallbacks inside the band is 0 by construction (reported, not gated)
    why = []
    if not held[POSITIVE]:
        why.append("positive control failed: the oracle SCBF falls below h(x₀)/top on the band")
    run = {
        "rows": rows,
        "holds": held,
        "margin": margin.to_dict(),
        "planted_c": planted,
        "worst": {n: min(r["upper"] - r["certificate"] for r in rs) for n, rs in rows.items()},
        "min_rate_minus_certificate": {
            n: min(r["safe_rate"] - r["certificate"] for r in rs) for n, rs in rows.items()
        },
        "exits_via_box": {n: sum(r["exits_via_box"] for r in rs) for n, rs in rows.items()},
        "controls_fail": all(not held[c] for c in CONTROLS),
        "positive_control_passes": bool(held[POSITIVE]),
        "gate_reason": "; ".join(why),
        "fallback_share": share,
    }
    run["conclusive"] = run["controls_fail"] and not run["gate_reason"]
    run["noise_factor"] = factor
    return {
        "run": run,
        "top": top,
        "top_over_sup": top / sup,
        "grid_top_over_sup": grid_top / sup,
        "horizon": T,
        "levels_of_top": fr,
        "band_top_over_sup": scanned,
    }


def _gate(eps):
    def gate(sub: Context, margin, rows) -> str:
        hyp = strict_hypothesis(sub, margin.global_value, eps)
        share = sum(r["fallbacks"] for r in rows) / max(sum(r["steps"] for r in rows), 1)
        why = []
        if hyp["fraction_infeasible"] > GATE_INFEASIBLE:
            where = " (including the maximiser of h, where ∇h = 0)" if hyp["infeasible_at_argmax_h"] else ""
            why.append(
                f"Proposition 1's hypothesis sup_u Âh ≥ σ + ε fails on {100 * hyp['fraction_infeasible']:.2f}% of C{where}; "
                "it must hold at every x ∈ C"
            )
        if share > GATE_FALLBACK:
            why.append(
                f"{100 * share:.1f}% of the simulated steps fell back to the most-safe input (> {100 * GATE_FALLBACK:g}%)"
            )
        gate.last = {"hypothesis": hyp, "fallback_share": share}
        return "; ".join(why)

    return gate


def prob_bound_strict(ctx: Context) -> CheckResult:
    exp = ctx.experiment
    levels = [0.5, 0.75, 0.95]
    K = 500  # quick and full: at K = 200 the CBF control held on 1 seed of 20 (its shortfall is ~1.5 SE there)
    eps = exp.filter.epsilon
    cfg = dataclasses.replace(exp.filter, mode="strict", margin_scope="global")
    gate = _gate(eps)
    hyps = {}

    def recorded_gate(sub, margin, rows):
        why = gate(sub, margin, rows)
        hyps[sub.tag or "pinned"] = gate.last
        return why

    # with a constant over-estimate c the true generator gives only Ah ≥ ε − c, and the c-martingale form of
    # the certificate weakens to (h₀ − (c − ε)T)/sup h: ≤ 0 at every level once c ≥ ε + h₀/T
    c_star = eps + max(levels) * ctx.system.barrier.sup() / exp.horizon
    runs = run_settings(
        ctx,
        cfg,
        levels,
        K,
        exp.horizon,
        "prob_bound_strict",
        lambda r: r["h0_over_sup"],
        CONFIDENCE,
        PLANTED_FACTOR * c_star,
        gate=recorded_gate,
    )
    label = f"noise ×{DISCRIMINATING_NOISE:g}"
    full = runs[label]
    band = _band(ctx, cfg, K, eps) if full["gate_reason"] else {"run": None, "why": "not needed"}
    use_band = bool(full["gate_reason"]) and band.get("run") is not None
    primary = band["run"] if use_band else full
    ctrl_label = f"noise ×{band['run']['noise_factor']:g}, band" if use_band else label
    rows = primary["rows"]["ddscbf-gp"]
    return CheckResult(
        name="prob_bound_strict",
        statistic=primary["min_rate_minus_certificate"]["ddscbf-gp"],
        bound=0.0,
        passed=bool(primary["holds"]["ddscbf-gp"]),
        details={
            "setting": (
                f"noise ×{band['run']['noise_factor']:g}, band 0 < h < {band['top']:.4g} where the hypothesis holds"
                if use_band
                else label
            ),
            "verdict_from": "band" if use_band else "all of C",
            "full_C": {
                "gate_reason": full["gate_reason"],
                "holds": full["holds"],
                "conclusive": full["conclusive"],
            },
            "band": band,
            "runs": runs,
            "levels": rows,
            "epsilon": eps,
            "horizon": exp.horizon,
            "trajectories": K,
            "sigma": primary["margin"]["global_value"],
            "hypothesis": hyps,
            "gate": {"max_infeasible_fraction": GATE_INFEASIBLE, "max_fallback_share": GATE_FALLBACK},
            "pinned_noise": {
                "holds": runs["pinned noise"]["holds"],
                "conclusive": runs["pinned noise"]["conclusive"],
                "gate_reason": runs["pinned noise"]["gate_reason"],
                "label": "pinned noise: reported, not the verdict",
            },
            "statistic_is": (
                f"min over levels of (safe rate − h(x₀)/top) of DDSCBF-GP on the band at noise ×{band['run']['noise_factor']:g}"
                if use_band
                else f"min over levels of (safe rate − h(x₀)/sup_C h) of DDSCBF-GP at {label}"
            ),
            "pass_rule": f"no {100 * CONFIDENCE:g}% Wilson upper bound falls below h(x₀)/sup_C h",
            "exits_via_box": primary["exits_via_box"],
            "exits_note": EXITS_NOTE,
            "note": "Proposition 1 bounds P[X stays in C° for all t ≥ 0]; we simulate [0, T] (T = the experiment's "
            "horizon), whose safe rate can only be larger, so this finite-T check is necessary, not sufficient.",
            "false_failure_probability": f"≤ {len(rows) * (1 - CONFIDENCE):.1e} if the certificate holds (one-sided Wilson, "
            "union over levels)",
        },
        curves=(
            rate_curve(
                "prob_bound_strict",
                rows,
                "h(x₀)/top" if use_band else "h(x₀)/sup_C h",
                f"safe rate (strict mode, {label}{', band' if use_band else ''})",
            ),
        ),
        negative_controls=control_list(primary, ctrl_label),
        gate_reason=primary["gate_reason"],
    )
