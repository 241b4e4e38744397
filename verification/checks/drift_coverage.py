"""The learned drift and Δ together: |∇h·(d − d̂) + Δ − Δ̂| ≤ m_Δ(x) + m_d(x) at every point of C.

``gp.drift = "learn"`` adds ∇h·d̂ to the filter's L_f h and the drift margin m_d to its margin
(:mod:`ddscbf_gp.learners.drift`); the filter is right only where the total margin covers the total error of
the generator estimate. The rule is the max over a grid of ≥ 10⁴ points of C (and a local search from its
worst points) of that excess, ≤ 0. Negative controls, same data and rule, each must fail: the drift model
dropped (d̂ = 0, m_d = 0: the filter of ``drift = "known"`` on the same Δ model), the drift margin ÷ 30, and
the drift learned but Δ (or Σ) estimated without removing it (the plain QV term, biased by ½dᵀ∇²h d·dt; on
logs e eᵀ/dt, biased by d dᵀ dt). On a plant whose f is the model's the first control cannot fail, so the
check is inconclusive there by design; on Algorithm-1 data with a noise-free drift row d̂ is nearly exact
and the ÷ 30 control can hold too — the trajectory-log experiment (cell means, a drift error of the size
of its margin) is where the check discriminates.
"""

from __future__ import annotations

import torch

from ddscbf_gp.experiments.steps import drift_delta_share, fit_drift_model, fit_gp_model

from ..base import CheckResult, Context
from ._common import control, fitted, grid_of_C
from .gp_coverage import local_search

GRID = 10_000


class _Scaled:
    """A drift model whose margin is multiplied by ``factor`` (a negative control)."""

    def __init__(self, drift, factor: float):
        self._d, self._f = drift, factor

    def terms(self, x, grad, **kw):
        eff, m = self._d.terms(x, grad, **kw)
        return eff, m * self._f


def _excess_fn(ctx: Context, gp, margin, drift):
    s = ctx.system

    def f(x: torch.Tensor) -> torch.Tensor:
        grad = s.barrier.gradient(x)
        pred = gp.predict(x)
        est = pred.mean.to(torch.float64)
        m = margin.at(x, pred).to(torch.float64)
        if drift is not None:
            eff, md = drift.terms(x, grad)
            est, m = est + eff, m + md
        true = s.oracle.delta(x, s.barrier) + s.oracle.drift_effect(x, s.barrier)
        return (true - est).abs() - m

    return f


def _judge(ctx: Context, gp, margin, drift, grid, tag: str) -> dict:
    f = _excess_fn(ctx, gp, margin, drift)
    on_grid = f(grid)
    search, at = local_search(ctx, f, grid, on_grid, f"drift/{tag}")
    return {
        "max_excess_grid": float(on_grid.max()),
        "max_excess_search": search,
        "max_excess": max(float(on_grid.max()), search),
    }


def _fit_logs(ctx: Context, exp):
    """(Δ̂ learner, margin, drift, uncentred learner, its margin, data info) on the experiment's log."""
    from ddscbf_gp.experiments.logs import fit_logged

    s = ctx.system
    n = ctx.size(min(exp.data.transitions or 10**5, 20_000), exp.data.transitions)
    exp_q = exp.with_overrides(**{"data.transitions": n}, seed=ctx.seed_for("logs", 0))
    learner, margin, data, info = fit_logged(exp_q, s)
    plain = exp_q.with_overrides(**{"gp.drift": "known", "gp.delta": drift_delta_share(exp_q, s)})
    learner_p, margin_p, _, _ = fit_logged(plain, s)
    return learner, margin, info["drift"], learner_p, margin_p, {"transitions": data.num_transitions}


def drift_coverage(ctx: Context) -> CheckResult:
    s, exp = ctx.system, ctx.experiment
    exp_l = exp if exp.gp.drift == "learn" else exp.with_overrides(**{"gp.drift": "learn"})
    exp_q = exp_l.with_overrides(**{"gp.restarts": ctx.size(1, exp.gp.restarts)}, seed=ctx.seed_for("gp", 0))
    if exp.data.source == "algorithm1":
        ds, _, _ = fitted(ctx)
        gp, margin = fit_gp_model(exp_q, s, ds)
        drift = fit_drift_model(exp_q, s, ds)
        plain_exp = exp_q.with_overrides(**{"gp.drift": "known", "gp.delta": drift_delta_share(exp_q, s)})
        gp_plain, margin_plain = fit_gp_model(plain_exp, s, ds)
        data_info = {"source": "algorithm1", "N": ds.N, "draws": ds.draws}
    else:  # a trajectory log: the drift from cell means, Σ or Δ from the drift-corrected innovations
        gp, margin, drift, gp_plain, margin_plain, data_info = _fit_logs(ctx, exp_q)
        data_info["source"] = exp.data.source
    grid = grid_of_C(ctx, GRID)
    main = _judge(ctx, gp, margin, drift, grid, "learned")
    plants = {
        "drift model dropped": (gp, margin, None),
        "drift margin ÷ 30": (gp, margin, _Scaled(drift, 1 / 30)),
        "Δ/Σ estimate absorbing the drift (e eᵀ/dt biased by d dᵀ dt)": (gp_plain, margin_plain, drift),
    }
    ctrls, per = [], {}
    for name, (g, m, d) in plants.items():
        r = _judge(ctx, g, m, d, grid, name)
        per[name] = r
        ctrls.append(control(name, r["max_excess"] <= 0, r["max_excess"], 0.0))
    true_effect = s.oracle.drift_effect(grid, s.barrier).abs()
    return CheckResult(
        name="drift_coverage",
        statistic=main["max_excess"],
        bound=0.0,
        passed=main["max_excess"] <= 0,
        details={
            "grid_points": int(grid.shape[0]),
            "learned": main,
            "controls": per,
            "drift": drift.summary(),
            "sup_true_drift_effect": float(true_effect.max()),
            "data": data_info,
            "statistic_is": "max_x (|∇h·(d − d̂) + Δ − Δ̂| − m_Δ(x) − m_d(x)) over the grid of C and a local search",
            "pass_rule": "max excess ≤ 0 (the union bound holds at every point)",
            "false_failure_probability": f"≤ δ = {exp.gp.delta} (union bound over Δ and the tested drift coordinates) "
            "when each margin's own assumptions hold",
        },
        negative_controls=tuple(ctrls),
    )
