"""Assumption 1(ii): E sup_C |Δ − Δ̂| ≤ σ, over R independent datasets and GP fits."""

from __future__ import annotations

import numpy as np
from scipy import stats as sps

from ..base import CheckResult, Context, Curve, register
from ._common import fitted

ALPHA = 0.05


@register("sup_error_vs_sigma")
def sup_error_vs_sigma(ctx: Context) -> CheckResult:
    s = ctx.system
    R = ctx.size(3, 10)
    grid = s.barrier.dense_points(ctx.size(2500, 10_000))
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
    return CheckResult(
        name="sup_error_vs_sigma",
        statistic=mean,
        bound=sigma_used,
        passed=bool(passed),
        details={"datasets": R, "sup_errors": sups, "sigmas": sigmas, "ci95": [mean - half, mean + half],
                 "sigma_mean": float(sigmas.mean()), "margin_kind": ctx.experiment.gp.margin,
                 "sup_abs_delta": float(true.abs().max()),
                 "pass_rule": "the 95% t-interval's upper end of E sup|Δ − Δ̂| lies at or below the global σ of the first fit"},
        curves=(Curve(name="sup_error_vs_sigma", x=list(range(R)), y=sups.tolist(), bound=sigmas.tolist(),
                      bound_label="global σ of that fit", xlabel="dataset", ylabel="sup_C |Δ − μ|"),),
    )
