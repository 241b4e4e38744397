"""First-step error of each estimator against the sampling time τ_s (paper §III-B, eq. E: primary).

For each estimator the exact expectation after one EM step of length τ_s (Gauss–Hermite) minus
the true generator value gives its bias: ``paper`` ≈ ½Fᵀ∇²hF·τ_s (slope 1 in τ_s), the
``drift_shifted`` and ``quadratic_variation`` estimators 0 for quadratic h. Monte Carlo estimates
with n draws (``collect`` + ``Dataset.estimate``) check that every estimator, less its bias bound,
stays within its SE. Negative controls: the paper estimator declared unbiased (bias bound 0), and
every SE divided by 10, judged by the same z rule, must fail. The points are chosen where the
paper bias is visible at n draws (see ``discriminating_points``). δ(τ) = C₁τ + C₂√τ is fitted to
the paper estimator's L1 error (bias plus √(2/π)·SE at n draws) by non-negative least squares.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import nnls

from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.estimators import ESTIMATORS, draw_terms, point_terms
from ddscbf_gp.stats import loglog_slope

from ..base import CheckResult, Context, Curve
from ..quadrature import hermite_rule
from ._common import bonferroni_z, control, discriminating_points, sqrt2pi

ALPHA = 1e-3


def exact_expectations(system, x, tau):
    """Exact E of each estimator's per-draw term after one EM step of length τ: dict of ``(B,)``."""
    u = torch.zeros(x.shape[0], system.p, dtype=x.dtype)
    nodes, w = hermite_rule(system.d, None, x.dtype)
    xi = nodes.unsqueeze(0).expand(x.shape[0], -1, -1)
    pt = point_terms(system, x, u, tau)
    nxt = system.sampler().step_draws(x, u, tau, xi)
    terms = draw_terms(system, pt, x, nxt, tau)
    return {k: (v * w).sum(-1) for k, v in terms.items()}, pt


def estimator_bias(ctx: Context) -> CheckResult:
    s = ctx.system
    taus = ctx.size([1e-3, 1e-2, 1e-1], list(np.logspace(-4, -1, 7)))
    n = ctx.size(5000, 20_000)
    pts, pick = discriminating_points(ctx, 3, n)
    true = s.oracle.delta(pts, s.barrier)
    z = bonferroni_z(ALPHA, len(ESTIMATORS) * len(taus) * pts.shape[0])
    bias = {e: np.zeros((pts.shape[0], len(taus))) for e in ESTIMATORS}
    predicted = np.zeros((pts.shape[0], len(taus)))
    mc_z = {e: np.zeros((pts.shape[0], len(taus))) for e in ESTIMATORS}
    mc_se = {e: np.zeros((pts.shape[0], len(taus))) for e in ESTIMATORS}
    z_unbiased_claim = np.zeros((pts.shape[0], len(taus)))
    for j, tau in enumerate(taus):
        ex, pt = exact_expectations(s, pts, float(tau))
        for e in ESTIMATORS:
            bias[e][:, j] = (ex[e] - true).numpy()
        predicted[:, j] = pt["bias_paper"].numpy()
        ds = collect(
            s,
            CollectConfig(
                points=pts.shape[0], draws=n, dt=float(tau), seed=ctx.seed_for("estimator_bias", j)
            ),
            points=pts,
        )
        for e in ESTIMATORS:
            est, se = ds.estimate(e)
            mc_se[e][:, j] = se.numpy()
            mc_z[e][:, j] = ((est - true - (ds.bias_paper if e == "paper" else 0.0)) / se).numpy()
            if e == "paper":
                z_unbiased_claim[:, j] = ((est - true) / se).numpy()
    slopes = [loglog_slope(taus, np.abs(bias["paper"][i])) for i in range(pts.shape[0])]
    ratio = bias["paper"] / predicted
    mc_ok = all(np.abs(mc_z[e]).max() < z for e in ESTIMATORS)
    max_z = max(float(np.abs(mc_z[e]).max()) for e in ESTIMATORS)
    exact_zero = max(float(np.abs(bias[e]).max()) for e in ("drift_shifted", "quadratic_variation"))
    # δ(τ) = C₁ τ + C₂ √τ fitted to the worst point's L1 error of each estimator at n draws
    fits = {}
    for e in ESTIMATORS:
        l1 = np.abs(bias[e]).max(0) + sqrt2pi() * mc_se[e].max(0)
        A = np.stack([np.array(taus), np.sqrt(taus)], 1)
        (c1, c2), _ = nnls(A, l1)
        fits[e] = {"C1": float(c1), "C2": float(c2), "l1": l1.tolist()}
    slope = float(np.mean([sl.slope for sl in slopes]))
    # exact (quadrature) bias = ½FᵀHFτ up to round-off: relative to the largest predicted bias, so that
    # points where the prediction is ~1e-7 are not judged by the cancellation error of (E h − h)/τ
    scale = np.abs(predicted).max()
    matches = np.abs(bias["paper"] - predicted) <= 1e-6 * scale
    passed = bool(all(abs(sl.slope - 1) < 0.05 for sl in slopes) and matches.all() and mc_ok)
    ctrls = (
        control(
            "paper estimator declared unbiased (bias bound 0)",
            np.abs(z_unbiased_claim).max() < z,
            float(np.abs(z_unbiased_claim).max()),
            z,
            "max |z| of (Ã − A h)/SE with no bias subtracted",
        ),
        control(
            "SEs ÷ 10", 10 * max_z < z, 10 * max_z, z, "max |z| over estimators, points and τ with SE/10"
        ),
    )
    curves = [
        Curve(
            name="estimator_bias/paper",
            x=list(map(float, taus)),
            y=np.abs(bias["paper"]).max(0).tolist(),
            bound=np.abs(predicted).max(0).tolist(),
            bound_label="½|Fᵀ∇²hF|·τ_s",
            xlabel="τ_s (s)",
            ylabel="max |first-step bias| (paper)",
            logx=True,
            logy=True,
        ),
        Curve(
            name="estimator_bias/unbiased_z",
            x=list(map(float, taus)),
            y=np.abs(mc_z["quadratic_variation"]).max(0).tolist(),
            bound=[z] * len(taus),
            bound_label="Bonferroni z",
            xlabel="τ_s (s)",
            ylabel="max |z| of QV estimates",
            logx=True,
        ),
    ]
    return CheckResult(
        name="estimator_bias",
        statistic=slope,
        bound=1.0,
        passed=passed,
        details={
            "tau": taus,
            "draws": n,
            "points": pts,
            "exact_bias": bias,
            "predicted_paper_bias": predicted,
            "paper_bias_ratio_max_dev": float(np.abs(ratio - 1).max()),
            "paper_bias_max_abs_dev_rel": float(np.abs(bias["paper"] - predicted).max() / scale),
            "point_choice": pick,
            "pass_rule": "slopes within 1 ± 0.05, |exact bias − ½FᵀHFτ| ≤ 1e-6·max|½FᵀHFτ|, every estimator's MC |z| "
            "(less its bias bound) below the Bonferroni z",
            "slopes": [sl.to_dict() for sl in slopes],
            "unbiased_exact_max_abs": exact_zero,
            "mc_z": mc_z,
            "mc_z_paper_declared_unbiased": z_unbiased_claim,
            "z_crit": z,
            "delta_fit": fits,
            "false_failure_probability": f"≤ {ALPHA} for the Monte-Carlo z-scores (Bonferroni); the exact parts are deterministic",
        },
        curves=tuple(curves),
        negative_controls=ctrls,
    )


__all__ = ["estimator_bias", "exact_expectations"]
