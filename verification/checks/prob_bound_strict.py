"""Proposition 1: strict-mode safe rates from level sets h(x₀) = c·sup_C h against h(x₀)/sup_C h.

Judged at the noise scale ×10 (where the plain CBF can fall below the certificate), with the
plain CBF (Δ̂ ≡ 0, no margin) and DDSCBF-GP without its margin as negative controls on the same
states and Brownian paths; the pinned-noise run is reported beside it. Proposition 1's hypothesis
(sup_{u∈U} Âh ≥ σ + ε at every x ∈ C) is a gate: where it fails at any point of the grid of C, or more
than 1% of the simulated steps fall back to the most-safe input, the check is inconclusive with that
reason (the theorem does not apply, so a shortfall is no contradiction).
"""

from __future__ import annotations

import dataclasses

from ..base import CheckResult, Context
from ._certificates import (
    DISCRIMINATING_NOISE,
    EXITS_NOTE,
    GATE_FALLBACK,
    GATE_INFEASIBLE,
    PLANTED_FACTOR,
    control_list,
    rate_curve,
    run_settings,
    strict_hypothesis,
)

CONFIDENCE = 0.999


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
    primary = runs[label]
    rows = primary["rows"]["ddscbf-gp"]
    return CheckResult(
        name="prob_bound_strict",
        statistic=primary["min_rate_minus_certificate"]["ddscbf-gp"],
        bound=0.0,
        passed=bool(primary["holds"]["ddscbf-gp"]),
        details={
            "setting": label,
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
            "statistic_is": f"min over levels of (safe rate − h(x₀)/sup_C h) of DDSCBF-GP at {label}",
            "pass_rule": f"no {100 * CONFIDENCE:g}% Wilson upper bound falls below h(x₀)/sup_C h",
            "exits_via_box": primary["exits_via_box"],
            "exits_note": EXITS_NOTE,
            "note": "Proposition 1 bounds P[X stays in C° for all t ≥ 0]; we simulate [0, T] (T = the experiment's "
            "horizon), whose safe rate can only be larger, so this finite-T check is necessary, not sufficient.",
            "false_failure_probability": f"≤ {len(rows) * (1 - CONFIDENCE):.1e} if the certificate holds (one-sided Wilson, "
            "union over levels)",
        },
        curves=(rate_curve("prob_bound_strict", rows, "h(x₀)/sup_C h", f"safe rate (strict mode, {label})"),),
        negative_controls=control_list(primary, label),
        gate_reason=primary["gate_reason"],
    )
