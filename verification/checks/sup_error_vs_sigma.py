"""Assumption 1(ii): E sup_C |Δ − Δ̂| ≤ σ, over R independent datasets and GP fits.

The sup is over a grid of ≥ 10⁴ points of C; the rule: the upper end of the two-sided 95%
t-interval of E sup lies at or below the global σ of the first fit. Negative controls, same fits
and rule: σ ÷ 30 and σ = 0 must fail.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as sps

from ..base import CheckResult, Context, Curve
from ._common import control, fitted, grid_of_C

ALPHA = 0.05


def sup_error_vs_sigma(ctx: Context) -> CheckResult:
    s = ctx.system
    R = ctx.size(3, 10)
    grid = grid_of_C(ctx, 10_000)
    true = s.oracle.delta(grid, s.barrier)
    sups, sigmas = [], []
    for r in range(R):
        _, gp, margin = fitted(ctx, replicate=r)
        mu = gp.predict(grid).mean
        sups.append(float((mu - true).abs().max()))
        sigmas.append(float(margin.global_value))
    sups, sigmas = np.array(sups), np.array(sigmas)
    mean = float(sups.mean())
    half = float(sps.t.ppf(1 - ALPHA / 2, R - 1) * sups.std(ddof=1) / np.sqrt(R)) if R > 1 else float("inf")
    sigma_used = float(sigmas[0])
    passed = mean + half <= sigma_used
    ctrls = tuple(
        control(
            name, mean + half <= sig, mean + half, sig, "upper end of the 95% t-interval of E sup against σ"
        )
        for name, sig in (("σ ÷ 30", sigma_used / 30), ("σ = 0", 0.0))
    )
    return CheckResult(
        name="sup_error_vs_sigma",
        statistic=mean,
        bound=sigma_used,
        passed=bool(passed),
        negative_controls=ctrls,
        details={
            "datasets": R,
            "sup_errors": sups,
            "sigmas": sigmas,
            "ci95": [mean - half, mean + half],
            "sigma_mean": float(sigmas.mean()),
            "margin_kind": ctx.experiment.gp.margin,
            "sup_abs_delta": float(true.abs().max()),
            "pass_rule": "the 95% t-interval's upper end of E sup|Δ − Δ̂| lies at or below the global σ of the first fit",
            "false_failure_probability": f"≤ {ALPHA / 2} if E sup = σ exactly and the R sup errors are roughly normal "
            "(one-sided t); smaller the further E sup lies below σ",
        },
        curves=(
            Curve(
                name="sup_error_vs_sigma",
                x=list(range(R)),
                y=sups.tolist(),
                bound=sigmas.tolist(),
                bound_label="global σ of that fit",
                xlabel="dataset",
                ylabel="sup_C |Δ − μ|",
            ),
        ),
    )
