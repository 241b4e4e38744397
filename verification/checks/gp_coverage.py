"""GP error bound, uniformly: |Δ − μ| ≤ m(x) at every point of C (max excess ≤ 0), on QV and paper-estimator data.

Lederer et al.'s bound is uniform — with probability ≥ 1 − δ it holds at *every* x — so the rule
is the maximum of the excess |Δ(x) − μ(x)| − m(x) over a grid of ≥ 10⁴ points of C and the points a
local search reaches from the worst grid points, never a covered fraction (reported beside it).
Run on the experiment's (QV) data and on paper-estimator data, where the GP learns Δ + bias and
the margin must add the bias' sup over C. On the experiment's data the ``band`` margin (a simultaneous
posterior band, one-sided: it claims μ − Δ ≤ m, the side the filter needs) is judged by the same rule on
that side, and the largest standardised error at the band's grid nodes against its distribution under the
posterior (S draws of the band's own statistic; rank p-value). Negative controls (same data, same rule,
must fail; where one holds the verdict is inconclusive, and they are never retuned until they fail): the
margin ÷ 30, the margin 0, the Lederer √β without its covering number (the pointwise Chernoff factor),
— on paper data — the Lederer margin without its bias term, and for the band its c ÷ 1.15 and the
pointwise 1.645·sd band (a heuristic: under a calibrated posterior it fails somewhere on C).
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np
import torch

from ddscbf_gp.margins import compute_margin, evaluate

from ..base import CheckResult, Context, Curve
from ._common import control, fitted, grid_of_C

GRID = 10_000
#: the band of the --quick form: S draws and grid nodes (the full form uses the band's defaults)
QUICK_BAND_DRAWS, QUICK_BAND_NODES = 999, 1600
STARTS, DIRECTIONS, ROUNDS = 24, 16, 40


def excess_fn(ctx: Context, gp, margin, barrier=None, *, one_sided: bool = False):
    """``x ↦ |Δ_h(x) − μ(x)| − m(x)`` for ``barrier`` (the system's own h when None); ``one_sided``:
    ``μ(x) − Δ_h(x) − m(x)``, the side the ``band`` claims (and the only side the filter needs)."""
    s = ctx.system
    h = s.barrier if barrier is None else barrier

    def f(x: torch.Tensor) -> torch.Tensor:
        err = gp.predict(x).mean.to(torch.float64) - s.oracle.delta(x, h)
        return (err if one_sided else err.abs()) - margin.pointwise(x).to(torch.float64)

    return f


def local_search(
    ctx: Context, f, grid: torch.Tensor, values: torch.Tensor, tag: str
) -> tuple[float, torch.Tensor]:
    """Maximise ``f`` over C by a batched random pattern search from the ``STARTS`` worst grid points
    (step: the grid spacing, halved when no direction improves); returns the max and its point."""
    s = ctx.system
    gen = ctx.generator("gp_coverage", zlib.crc32(tag.encode()))
    x = grid[torch.topk(values, min(STARTS, grid.shape[0])).indices].clone()
    fx = f(x)
    lo, hi = s.dynamics.domain.tensors(dtype=grid.dtype)
    step = (hi - lo) / (grid.shape[0] ** (1 / grid.shape[1]))
    step = step.expand(x.shape[0], -1).clone()
    for _ in range(ROUNDS):
        d = torch.randn((x.shape[0], DIRECTIONS, x.shape[1]), generator=gen, dtype=x.dtype)
        cand = (x.unsqueeze(1) + step.unsqueeze(1) * d).reshape(-1, x.shape[1])
        inside = s.barrier.contains(cand)
        fc = torch.full((cand.shape[0],), -torch.inf, dtype=x.dtype)
        if inside.any():
            fc[inside] = f(cand[inside])
        fc = fc.reshape(x.shape[0], DIRECTIONS)
        best, j = fc.max(1)
        better = best > fx
        x = torch.where(
            better.unsqueeze(-1), cand.reshape(x.shape[0], DIRECTIONS, -1)[torch.arange(x.shape[0]), j], x
        )
        fx = torch.where(better, best, fx)
        step = torch.where(better.unsqueeze(-1), step, step * 0.5)
    k = int(torch.argmax(fx))
    return float(fx[k]), x[k]


def judge_margin(
    ctx: Context, gp, margin, grid, true, tag: str, barrier=None, *, one_sided: bool = False
) -> dict:
    """Max excess of ``margin`` over ``grid`` (of C) and a local search from its worst points, for ``barrier``
    (``one_sided``: the excess of μ − Δ, see :func:`excess_fn`)."""
    f = excess_fn(ctx, gp, margin, barrier, one_sided=one_sided)
    ev = evaluate(gp, margin, grid, true)
    on_grid = f(grid)
    search_max, search_at = local_search(ctx, f, grid, on_grid, tag)
    return {
        "max_excess_grid": float(on_grid.max()),
        "max_excess_search": search_max,
        "argmax_search": search_at,
        "max_excess": max(float(on_grid.max()), search_max),
        "covered_fraction": ev["coverage"]["margin"],
        "global_margin": margin.global_value,
        "sup_error": ev["sup_error"],
        "evaluation": ev,
    }


def band_c_divided(margin, factor: float):
    """The ``band`` margin with its constant c divided by ``factor`` (the table rebuilt from its per-cell SDs:
    m − c(1 − 1/factor)·sd), the plausible defect of a band calibrated too optimistically."""
    t = margin.table
    c = float(margin.breakdown["c"])
    tab = ~torch.isnan(t.sd)
    vals = t.values.clone()
    vals[tab] = t.values[tab] - t.sd[tab] * c * (1.0 - 1.0 / factor)
    out = float(vals[tab].max())
    vals[~tab] = out  # off the tabulated cells: the table's max, as band_margin sets it
    table = dataclasses.replace(t, values=vals, outside=out)
    return dataclasses.replace(margin, table=table, global_value=out)


def without_covering_number(margin):
    """The Lederer margin with √β = √(2 log(1/δ₁)) — the pointwise Chernoff factor, without the log covering
    number of Thm 3.1's union over the τ-cover — in both the SD term and γ's modulus term."""
    b = margin.breakdown
    sqb = math.sqrt(2.0 * math.log(1.0 / b["delta_thm31"]))
    cut = (b["sqrt_beta"] - sqb) * b["omega"]
    return dataclasses.replace(
        margin,
        offset=margin.offset - cut,
        sd_coefficient=sqb,
        global_value=margin.global_value - cut - (b["sqrt_beta"] - sqb) * b["sd_max"],
    )


def max_standardised_error(ctx: Context, gp, margin, grid, seed: int) -> dict:
    """The largest standardised error ``T = max_g (μ − Δ)(g)/σ(g)`` at the band's grid nodes against its
    distribution under the posterior: ``T_s`` of S posterior error draws at the same nodes (the band's own
    statistic, ML-II plug-in). Calibrated posterior ⇒ the rank p-value ``(1 + #{T_s ≥ T})/(S + 1)`` is
    uniform, and ``p ≤ δ₁`` (T above the band's rank quantile) has probability ≤ δ₁."""
    from ddscbf_gp.margins import band as band_mod

    s = ctx.system
    b = margin.breakdown
    ls = torch.as_tensor(gp.hyperparameters["lengthscale"], dtype=torch.float64)
    spacing = float(torch.prod(gp.x_width) / gp.N) ** (1.0 / gp.x_width.shape[0])
    # the band's own grid (band_margin's rule, on the grid of C it was given)
    nodes_max = ctx.size(QUICK_BAND_NODES, band_mod.BAND_MAX_NODES)
    bg = band_mod.band_grid(grid, s.dynamics.domain, ls, spacing, max_nodes=nodes_max)
    nodes = bg.nodes
    _gp_draws, _statistic = band_mod._gp_draws, band_mod._statistic
    p = _gp_draws(gp, nodes, draws=int(b["draws"]), hyper="none", hyper_samples=0, seed=seed)
    T_s = _statistic(p["plugin"], p["sd"])
    err = gp.predict(nodes).mean.to(torch.float64) - s.oracle.delta(nodes, s.barrier)
    keep = p["sd"] > 1e-9 * float(p["sd"].max())
    T = float((err[keep] / p["sd"][keep]).max())
    S = int(T_s.shape[0])
    pval = (1 + int((T_s >= T).sum())) / (S + 1)
    d1 = float(b["delta_split"]["grid"])
    return {
        "T": T,
        "p_value": pval,
        "delta_1": d1,
        "passed": bool(pval > d1),
        "draws": S,
        "nodes": int(nodes.shape[0]),
        "T_s_quantiles": {q: float(torch.quantile(T_s, q)) for q in (0.5, 0.9, 0.99)},
    }


def scaled(margin, factor: float):
    return dataclasses.replace(
        margin,
        offset=margin.offset * factor,
        sd_coefficient=margin.sd_coefficient * factor,
        global_value=margin.global_value * factor,
    )


def gp_coverage(ctx: Context) -> CheckResult:
    s, exp = ctx.system, ctx.experiment
    grid = grid_of_C(ctx, GRID)
    true = s.oracle.delta(grid, s.barrier)
    delta = exp.gp.delta
    per, ctrls = {}, []
    passed = True
    for data in dict.fromkeys([exp.data.estimator, "paper"]):
        ds, gp, _ = fitted(ctx, estimator=None if data == exp.data.estimator else data)
        y, se = ds.estimate()
        bias_fn = ds.bias_function(s)
        common = dict(X=ds.points, y=y, se=se, grid=grid, domain=s.dynamics.domain, delta=delta)
        led = compute_margin("lederer", gp, bias_fn=bias_fn, **common)
        paper = compute_margin("paper", gp, bias_fn=bias_fn, **common)
        res = {
            "lederer": judge_margin(ctx, gp, led, grid, true, f"{data}/lederer"),
            "paper": judge_margin(ctx, gp, paper, grid, true, f"{data}/paper"),
        }
        res["lederer"]["breakdown"] = led.breakdown
        res["paper"]["breakdown"] = paper.breakdown
        passed &= res["lederer"]["max_excess"] <= 0
        plants = {"Lederer margin ÷ 30": scaled(led, 1 / 30), "margin 0": compute_margin("none", gp)}
        if led.breakdown["estimator_bias"] > 0:
            plants["Lederer margin without its bias term"] = dataclasses.replace(
                led,
                offset=led.offset - led.breakdown["estimator_bias"],
                global_value=led.global_value - led.breakdown["estimator_bias"],
            )
        for name, m in plants.items():
            r = judge_margin(ctx, gp, m, grid, true, f"{data}/{name}")
            res[name] = {k: v for k, v in r.items() if k != "evaluation"}
            ctrls.append(
                control(
                    f"{name} ({data} data)",
                    r["max_excess"] <= 0,
                    r["max_excess"],
                    0.0,
                    f"covered fraction {r['covered_fraction']:.4f}",
                )
            )
        r = judge_margin(ctx, gp, without_covering_number(led), grid, true, f"{data}/no-cover")
        res["Lederer sqrt(beta) without its covering number"] = {
            k: v for k, v in r.items() if k != "evaluation"
        }
        ctrls.append(
            control(
                f"Lederer √β without its covering number ({data} data)",
                r["max_excess"] <= 0,
                r["max_excess"],
                0.0,
                f"covered fraction {r['covered_fraction']:.4f}",
            )
        )
        if (
            data == exp.data.estimator
        ):  # the band (one-sided, the side the filter needs) on the experiment's data
            from ddscbf_gp.margins.band import band_margin

            seed = ctx.seed_for("gp_coverage", 1)
            bias_max = (
                float(torch.as_tensor(bias_fn(grid), dtype=torch.float64).abs().max()) if bias_fn else 0.0
            )
            band = band_margin(  # --quick: a coarser band (fewer nodes and draws), the same construction
                gp,
                grid=grid,
                domain=s.dynamics.domain,
                delta=delta,
                bias_max=bias_max,
                seed=seed,
                draws=ctx.size(QUICK_BAND_DRAWS, None),
                max_nodes=ctx.size(QUICK_BAND_NODES, None),
            )
            rb = judge_margin(ctx, gp, band, grid, true, f"{data}/band", one_sided=True)
            res["band"] = {k: v for k, v in rb.items() if k != "evaluation"}
            res["band"]["breakdown"] = {
                k: band.breakdown.get(k) for k in ("c", "c_plugin", "c_hyper", "claim", "grid_nodes", "draws")
            }
            mse = max_standardised_error(ctx, gp, band, grid, ctx.seed_for("gp_coverage", 2))
            res["max_standardised_error"] = mse
            passed &= rb["max_excess"] <= 0 and mse["passed"]
            band_plants = {
                "band c ÷ 1.15": band_c_divided(band, 1.15),
                "pointwise 1.645·sd band (heuristic)": compute_margin("beta", gp, grid=grid, beta=1.645),
            }
            for name, m in band_plants.items():
                r = judge_margin(ctx, gp, m, grid, true, f"{data}/{name}", one_sided=True)
                res[name] = {k: v for k, v in r.items() if k != "evaluation"}
                ctrls.append(
                    control(
                        f"{name} ({data} data)",
                        r["max_excess"] <= 0,
                        r["max_excess"],
                        0.0,
                        f"one-sided; covered fraction {r['covered_fraction']:.4f}",
                    )
                )
        res["estimator"], res["N"], res["draws"], res["bias_sup_over_C"] = (
            data,
            ds.N,
            ds.draws,
            led.breakdown["estimator_bias"],
        )
        per[data] = res
    main = per[exp.data.estimator]["lederer"]
    cov_sd = [per[exp.data.estimator]["lederer"]["evaluation"]["coverage"].get(f"{k}sd") for k in (1, 2, 3)]
    return CheckResult(
        name="gp_coverage",
        statistic=float(max(p["lederer"]["max_excess"] for p in per.values())),
        bound=0.0,
        passed=bool(passed),
        details={
            "grid_points": int(grid.shape[0]),
            "per_data": per,
            "covered_fraction": main["covered_fraction"],
            "local_search": {"starts": STARTS, "directions": DIRECTIONS, "rounds": ROUNDS},
            "statistic_is": "max over data settings of max_x (|Δ − μ| − m(x)) for the Lederer margin, x on the grid of C "
            "and along the local search",
            "pass_rule": "max excess ≤ 0 (the bound holds at every point) for the Lederer margin on every data setting, "
            "and on the experiment's data the one-sided max excess of μ − Δ over the band ≤ 0 and the max "
            "standardised error at the band's nodes below its posterior-sample (1 − δ₁) quantile (rank p-value > δ₁); "
            "the paper margin (σ = η + δ + 2θ bounds E sup, Assumption 1(ii)) is reported, not judged here",
            "false_failure_probability": f"≤ δ = {delta} per data setting for Lederer and ≤ δ for the band and ≤ δ₁ for "
            "the standardised-error rank if Δ is a sample of the GP prior (Lederer Thm 3.1; the band's rank argument); "
            "Δ is a fixed function here, so a failure means the prior or noise model is misspecified",
        },
        curves=(
            Curve(
                name="gp_coverage/k_sd",
                x=[1, 2, 3],
                y=[c if c is not None else np.nan for c in cov_sd],
                bound=[0.6827, 0.9545, 0.9973],
                bound_label="Gaussian P(|Z| ≤ k)",
                xlabel="k",
                ylabel="fraction of C with |Δ − μ| ≤ k·s(x)",
            ),
        ),
        negative_controls=tuple(ctrls),
    )
