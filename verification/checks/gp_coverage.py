"""GP error-bound coverage: over a dense grid of C, the fraction where |Δ − μ| ≤ m(x), per margin type."""

from __future__ import annotations

import numpy as np

from ddscbf_gp.margins import compute_margin, evaluate

from ..base import CheckResult, Context, Curve, register
from ._common import fitted

KINDS = ("lederer", "paper", "beta", "none")


@register("gp_coverage")
def gp_coverage(ctx: Context) -> CheckResult:
    s, exp = ctx.system, ctx.experiment
    ds, gp, _ = fitted(ctx)
    y, se = ds.estimate()
    grid = s.barrier.dense_points(ctx.size(2500, 10_000))
    true = s.oracle.delta(grid, s.barrier)
    delta = exp.gp.delta
    per = {}
    for kind in KINDS:
        m = compute_margin(kind, gp, X=ds.points, y=y, se=se, bias_fn=ds.bias_function(s), grid=grid,
                           domain=s.dynamics.domain, delta=delta, beta=exp.gp.beta)
        ev = evaluate(gp, m, grid, true)
        per[kind] = {"coverage": ev["coverage"]["margin"], "global_margin": m.global_value, "heuristic": m.heuristic,
                     "evaluation": ev}
    rigorous = [k for k in ("lederer", "paper") if per[k]["coverage"] is not None]
    passed = all(per[k]["coverage"] >= 1 - delta for k in rigorous)
    ks = [1, 2, 3]
    cov_sd = [per["none"]["evaluation"]["coverage"].get(f"{k}sd") for k in ks]
    return CheckResult(
        name="gp_coverage",
        statistic=float(per["lederer"]["coverage"]),
        bound=1 - delta,
        passed=bool(passed),
        details={
            "grid_points": int(grid.shape[0]), "estimator": ds.estimator, "N": ds.N, "draws": ds.draws, "per_margin": per,
            "sup_error": per["none"]["evaluation"]["sup_error"], "sup_abs_delta": per["none"]["evaluation"]["sup_abs_delta"],
            "note": "Lederer's bound holds w.p. ≥ 1−δ for Δ drawn from the GP prior; here Δ is the fixed true function, "
                    "so coverage below 1−δ would mean the prior (or the estimator's noise model) is misspecified. "
                    "`beta` is a heuristic and `none` is the zero margin: reported, not tested.",
        },
        curves=(Curve(name="gp_coverage/k_sd", x=ks, y=[c if c is not None else np.nan for c in cov_sd],
                      bound=[0.6827, 0.9545, 0.9973], bound_label="Gaussian P(|Z| ≤ k)", xlabel="k",
                      ylabel="fraction of C with |Δ − μ| ≤ k·s(x)"),),
    )
