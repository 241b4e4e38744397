"""E|Ãh(x_i) − Ah(x_i)| per point against the δ each estimator claims (paper eq. E: prod1).

R independent datasets at the same N points (one ``collect`` call, the points repeated R times)
give the L1 error per point; the claim is δ_i = |bias bound_i| + √(2/π)·se_i (the dataset's own bias
bound and the mean SE over datasets). Negative controls, same data and rule: the paper estimator
declared unbiased (bias bound 0) and every SE divided by 10 must exceed their claims.
"""

from __future__ import annotations

import numpy as np

from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.estimators import ESTIMATORS

from ..base import CheckResult, Context, Curve
from ._common import bonferroni_z, control, sqrt2pi

ALPHA = 1e-3


def estimator_l1(ctx: Context) -> CheckResult:
    s, exp = ctx.system, ctx.experiment
    N, R, n = ctx.size(12, 30), ctx.size(40, 60), ctx.size(2000, 10_000)
    pts = s.barrier.sample(N, ctx.generator("estimator_l1"), h_min=0.05 * s.barrier.sup())
    true = s.oracle.delta(pts, s.barrier)
    ds = collect(
        s,
        CollectConfig(points=N * R, draws=n, dt=exp.dt, seed=ctx.seed_for("estimator_l1", 0)),
        points=pts.repeat(R, 1),
    )
    z = bonferroni_z(ALPHA, N * len(ESTIMATORS))
    per = {}
    worst = 0.0
    ok = True
    ctrl_z = {"unbiased": -np.inf, "se10": -np.inf}
    for e in ESTIMATORS:
        est, se = ds.estimate(e)
        E = (est.reshape(R, N) - true).abs().numpy()
        l1, l1_se = E.mean(0), E.std(0, ddof=1) / np.sqrt(R)
        bias = ds.bias_bound(e)[:N].numpy()
        mean_se = se.reshape(R, N).mean(0).numpy()
        claim = bias + sqrt2pi() * mean_se
        excess_z = (l1 - claim) / l1_se
        within = excess_z <= z
        ok &= bool(within.all())
        worst = max(worst, float(excess_z.max()))
        ctrl_z["se10"] = max(ctrl_z["se10"], float(((l1 - (bias + sqrt2pi() * mean_se / 10)) / l1_se).max()))
        if e == "paper":
            ctrl_z["unbiased"] = float(((l1 - sqrt2pi() * mean_se) / l1_se).max())
        per[e] = {
            "l1": l1,
            "l1_se": l1_se,
            "claimed_delta": claim,
            "bias_bound": bias,
            "within": within,
            "max_ratio": float((l1 / claim).max()),
        }
    ctrls = (
        control(
            "paper estimator declared unbiased (bias bound 0)",
            ctrl_z["unbiased"] <= z,
            ctrl_z["unbiased"],
            z,
            "max (L1 − √(2/π)·SE)/SE(L1) of the paper estimator",
        ),
        control(
            "SEs ÷ 10",
            ctrl_z["se10"] <= z,
            ctrl_z["se10"],
            z,
            "max (L1 − claim with SE/10)/SE(L1) over estimators",
        ),
    )
    order = np.argsort(per["paper"]["claimed_delta"])
    curves = tuple(
        Curve(
            name=f"estimator_l1/{e}",
            x=list(range(N)),
            y=per[e]["l1"][np.argsort(per[e]["claimed_delta"])].tolist(),
            bound=np.sort(per[e]["claimed_delta"]).tolist(),
            bound_label="claimed δ_i",
            xlabel="point (sorted by δ_i)",
            ylabel=f"E|Ã h − A h| ({e})",
            logy=True,
        )
        for e in ESTIMATORS
    )
    return CheckResult(
        name="estimator_l1",
        statistic=worst,
        bound=z,
        passed=ok,
        details={
            "points": pts,
            "replications": R,
            "draws": n,
            "per_estimator": per,
            "z_crit": z,
            "order": order,
            "statistic_is": "max over estimators and points of (measured L1 − claimed δ)/SE; passes below the Bonferroni z",
            "false_failure_probability": f"≤ {ALPHA} (CLT over R datasets, Bonferroni over points × estimators)",
        },
        curves=curves,
        negative_controls=ctrls,
    )
