"""L1 convergence of the library's estimators of A h (paper eq. E: l1, Appendix), through ``collect`` + ``Dataset.estimate``.

At fixed points x, M independent datasets of n draws each (one ``collect`` call: the points
repeated M times) give E|Ã h(x) − A h(x)| for every estimator, against the exact generator value.
The unbiased quadratic-variation estimator must follow the CLT, √(2/π)·SD/√n (log-log slope −½,
inside the CLT band); the paper estimator plateaus at its O(dt) bias |½FᵀHF·dt| — its planted
defect: judged by the same −½ rule it must fail.
"""

from __future__ import annotations

import numpy as np
import torch

from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.stats import loglog_slope

from ..base import CheckResult, Context, Curve
from ._common import bonferroni_z, control, discriminating_points, exact_term_moments, sqrt2pi

ALPHA = 1e-3  # family-wise false-failure probability of the CLT bands
SLOPE_TOL = 0.1


def l1_curves(ctx: Context, pts: torch.Tensor, ns, M: int, check: str = "lln_l1") -> dict:
    """E|Ã h − A h| ``(P, len(ns))`` per estimator (mean over M datasets) and its SE, through the library."""
    s, dt = ctx.system, ctx.experiment.dt
    P = pts.shape[0]
    true = s.oracle.delta(pts, s.barrier)
    out = {}
    for j, n in enumerate(ns):
        ds = collect(
            s,
            CollectConfig(points=P * M, draws=int(n), dt=dt, seed=ctx.seed_for(check, j)),
            points=pts.repeat(M, 1),
        )
        for e in ("quadratic_variation", "paper"):
            est, se = ds.estimate(e)
            err = (est.reshape(M, P) - true).abs().numpy()
            d = out.setdefault(
                e,
                {
                    "l1": np.zeros((P, len(ns))),
                    "l1_se": np.zeros((P, len(ns))),
                    "mean_se": np.zeros((P, len(ns))),
                },
            )
            d["l1"][:, j] = err.mean(0)
            d["l1_se"][:, j] = err.std(0, ddof=1) / np.sqrt(M)
            d["mean_se"][:, j] = se.reshape(M, P).mean(0).numpy()
    return out


def lln_l1(ctx: Context) -> CheckResult:
    s, dt = ctx.system, ctx.experiment.dt
    ns = ctx.size([100, 1000, 10_000, 100_000], [100, 316, 1000, 3162, 10_000, 31_623, 100_000])
    M = ctx.size(64, 200)
    pts, pick = discriminating_points(ctx, 3, max(ns))
    mean, sd, pt = exact_term_moments(s, pts, dt)
    true = s.oracle.delta(pts, s.barrier)
    cur = l1_curves(ctx, pts, ns, M)
    z = bonferroni_z(ALPHA, len(ns) * pts.shape[0])
    sq = sd["quadratic_variation"].numpy()[:, None]
    expected = sqrt2pi() * sq / np.sqrt(np.array(ns, dtype=float))[None, :]
    band = z * expected * np.sqrt(np.pi / 2 - 1) / np.sqrt(M)  # SE of the mean of |N(0, v)| over M datasets
    l1 = cur["quadratic_variation"]["l1"]
    within = np.abs(l1 - expected) <= band
    slopes = [loglog_slope(ns, l1[i]) for i in range(pts.shape[0])]
    slope = float(np.mean([sl.slope for sl in slopes]))
    slope_ok = all(abs(sl.slope + 0.5) <= SLOPE_TOL for sl in slopes)
    passed = bool(slope_ok and within.all())
    # control 1: the paper estimator (biased by ½FᵀHF·dt) judged by the same −½ rule
    lp = cur["paper"]["l1"]
    p_slopes = [loglog_slope(ns, lp[i]) for i in range(pts.shape[0])]
    p_ok = all(abs(sl.slope + 0.5) <= SLOPE_TOL for sl in p_slopes)
    worst_p = max(p_slopes, key=lambda sl: abs(sl.slope + 0.5)).slope
    bias_exact = (mean["paper"] - true).numpy()
    # control 2: the CLT band built from SEs divided by 10
    small = np.abs(l1 - expected / 10) <= band / 10
    ctrls = (
        control(
            "paper estimator (bias ½FᵀHF·dt) under the −½ rule",
            p_ok,
            worst_p,
            -0.5,
            f"its L1 error plateaus at |bias| (exact: {np.abs(bias_exact).min():.3g}–{np.abs(bias_exact).max():.3g}); "
            f"L1 at n = {ns[-1]}: {lp[:, -1].min():.3g}–{lp[:, -1].max():.3g}",
        ),
        control(
            "QV with SEs ÷ 10 in the CLT band",
            bool(small.all()),
            float(np.abs(l1 / (expected / 10)).max()),
            1.0,
            "max ratio of measured L1 to the ÷10 CLT prediction",
        ),
    )
    curves = tuple(
        Curve(
            name=f"lln_l1/point{i}",
            x=list(map(float, ns)),
            y=l1[i].tolist(),
            y_lo=(l1[i] - 2 * cur["quadratic_variation"]["l1_se"][i]).tolist(),
            y_hi=(l1[i] + 2 * cur["quadratic_variation"]["l1_se"][i]).tolist(),
            bound=expected[i].tolist(),
            bound_label="√(2/π)·SD/√n (CLT)",
            xlabel="n (draws)",
            ylabel="E|Ãh − Ah| (QV, library)",
            logx=True,
            logy=True,
        )
        for i in range(pts.shape[0])
    ) + (
        Curve(
            name="lln_l1/paper",
            x=list(map(float, ns)),
            y=lp.max(0).tolist(),
            bound=[float(np.abs(bias_exact).max())] * len(ns),
            bound_label="|½FᵀHF·dt| (exact bias)",
            xlabel="n (draws)",
            ylabel="max E|Ãh − Ah| (paper, library)",
            logx=True,
            logy=True,
        ),
    )
    return CheckResult(
        name="lln_l1",
        statistic=slope,
        bound=-0.5,
        passed=passed,
        details={
            "points": pts,
            "point_choice": pick,
            "n": ns,
            "replications": M,
            "true_delta": true,
            "sd_qv_term": sd["quadratic_variation"],
            "sd_paper_term": sd["paper"],
            "paper_bias_exact": bias_exact,
            "l1": cur,
            "clt": expected,
            "within_clt_band": within,
            "slopes": [sl.to_dict() for sl in slopes],
            "paper_slopes": [sl.to_dict() for sl in p_slopes],
            "slope_band": [-0.5 - SLOPE_TOL, -0.5 + SLOPE_TOL],
            "pass_rule": f"QV (collect + Dataset.estimate): every point's log-log slope within −½ ± {SLOPE_TOL} and every "
            "L1 inside its CLT band",
            "false_failure_probability": f"≤ {ALPHA} for the CLT bands (Bonferroni, z = {z:.2f}); the slope band "
            f"±{SLOPE_TOL} is ≥ 5 SE of the fitted slope (M = {M})",
        },
        curves=curves,
        negative_controls=ctrls,
    )
