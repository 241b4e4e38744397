"""Relaxed mode: safe rate on [0, T] against Kushner's finite-time certificate (h(x₀)/sup_C h)·e^{−αT}.

A lower-bound certificate is met by any safe-enough controller, so the check is judged where the
theory discriminates: at the noise scale ×10 (DESIGN.md §4's largest sweep scale), where the plain CBF
can fall below the certificate, over a horizon cut where e^{−αT} < ``E_FLOOR`` (beyond it the
certificate is vacuous). Same states and Brownian paths for: DDSCBF-GP (the verdict); the oracle SCBF,
a positive control (it meets the theorem's hypothesis, so it must pass, else the setting is
inconclusive with that reason); and the negative controls, which must fail — the plain CBF (Δ̂ ≡ 0,
margin 0: a filter that ignores its model) and a planted learning error Δ̂ = Δ + c (margin 0) with c
twice the size at which the error-corrected certificate (h₀ − c(e^{αT} − 1)/α)/sup h·e^{−αT} is ≤ 0 at
every level. (DDSCBF-GP without its margin is no control: with Δ̂ ≈ Δ the theory says it should pass.)
The pinned-noise run is reported beside it with its own controls (there the CBF usually meets it).
"""

from __future__ import annotations

import dataclasses
import math

from ..base import CheckResult, Context
from ._certificates import (
    DISCRIMINATING_NOISE,
    EXITS_NOTE,
    PLANTED_FACTOR,
    control_list,
    kushner_finite,
    rate_curve,
    run_settings,
)

CONFIDENCE = 0.999
E_FLOOR = 0.25  # the horizon is cut where e^{−αT} falls below this
VACUOUS = 0.05  # a certificate below this everywhere cannot be evidence: inconclusive


def prob_bound_finite(ctx: Context) -> CheckResult:
    exp = ctx.experiment
    levels = [0.5, 0.75, 0.95]
    K = 500  # quick and full: at K = 200 the CBF control held on 1 seed of 20 (its shortfall is ~1.5 SE there)
    alpha = exp.filter.alpha
    # the horizon: the experiment's, shortened so that e^{−αT} ≥ E_FLOOR (polynomial: α = 1, T = 10 s gives
    # e^{−10}, a vacuous certificate that any controller meets; the pendulum's 6.5 s is kept)
    T = min(exp.horizon, math.log(1 / E_FLOOR) / alpha)
    cfg = dataclasses.replace(exp.filter, mode="relaxed")
    # with a constant over-estimate c, e^{αt}h is a submartingale only up to c(e^{αT} − 1)/α, so the certificate
    # weakens to (h₀ − c(e^{αT} − 1)/α)/sup h·e^{−αT}: ≤ 0 at every level once c ≥ α·h₀/(e^{αT} − 1)
    c_star = alpha * max(levels) * ctx.system.barrier.sup() / math.expm1(alpha * T)
    runs = run_settings(
        ctx,
        cfg,
        levels,
        K,
        T,
        "prob_bound_finite",
        lambda r: kushner_finite(r["h0_over_sup"], alpha, T),
        CONFIDENCE,
        PLANTED_FACTOR * c_star,
    )
    label = f"noise ×{DISCRIMINATING_NOISE:g}"
    primary = runs[label]
    for run in runs.values():
        for rows in run["rows"].values():
            for r in rows:
                r["c_martingale"] = max(0.0, r["h0_over_sup"] - alpha * T)
    rows = primary["rows"]["ddscbf-gp"]
    cert_max = max(r["certificate"] for r in rows)
    vacuous = (
        (
            f"the certificate is at most {cert_max:.2g} at these levels (e^(−αT) = {kushner_finite(1.0, alpha, T):.2g}): "
            "vacuous, any controller meets it"
        )
        if cert_max < VACUOUS
        else ""
    )
    return CheckResult(
        name="prob_bound_finite",
        statistic=primary["min_rate_minus_certificate"]["ddscbf-gp"],
        bound=0.0,
        passed=bool(primary["holds"]["ddscbf-gp"]),
        details={
            "setting": label,
            "runs": runs,
            "levels": rows,
            "alpha": alpha,
            "horizon": T,
            "experiment_horizon": exp.horizon,
            "horizon_rule": f"min(experiment horizon, ln(1/{E_FLOOR:g})/α): longer horizons make the certificate vacuous",
            "trajectories": K,
            "largest_certificate": cert_max,
            "pinned_noise": {
                "holds": runs["pinned noise"]["holds"],
                "conclusive": runs["pinned noise"]["conclusive"],
                "label": "pinned noise: reported, not the verdict (the CBF meets the certificate there "
                "whenever its controls hold)",
            },
            "statistic_is": f"min over levels of (safe rate − certificate) of DDSCBF-GP at {label}",
            "certificates": "Kushner finite-time: (h₀/sup h)·e^{−αT}; c-martingale with c = α·sup_C h: h₀/sup h − αT",
            "pass_rule": f"no {100 * CONFIDENCE:g}% Wilson upper bound falls below the Kushner certificate",
            "exits_via_box": primary["exits_via_box"],
            "exits_note": EXITS_NOTE,
            "false_failure_probability": f"≤ {len(rows) * (1 - CONFIDENCE):.1e} if the certificate holds (one-sided Wilson, "
            "union over levels)",
        },
        curves=(
            rate_curve(
                "prob_bound_finite", rows, "(h₀/sup h)·e^{−αT}", f"safe rate on [0, T] (relaxed, {label})"
            ),
        ),
        negative_controls=control_list(primary, label),
        gate_reason=vacuous,
    )
