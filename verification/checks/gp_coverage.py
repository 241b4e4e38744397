"""GP error bound, uniformly: |Δ − μ| ≤ m(x) at every point of C (max excess ≤ 0), on QV and paper-estimator data.

Lederer et al.'s bound is uniform — with probability ≥ 1 − δ it holds at *every* x — so the rule
is the maximum of the excess |Δ(x) − μ(x)| − m(x) over a grid of ≥ 10⁴ points of C and the points a
local search reaches from the worst grid points, never a covered fraction (reported beside it).
Run on the experiment's (QV) data and on paper-estimator data, where the GP learns Δ + bias and
the margin must add the bias' sup over C. Negative controls (same data, same rule, must fail): the
margin ÷ 30, the margin 0 and — on paper data — the Lederer margin without its bias term.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import torch

from ddscbf_gp.margins import compute_margin, evaluate

from ..base import CheckResult, Context, Curve
from ._common import control, fitted, grid_of_C

GRID = 10_000
STARTS, DIRECTIONS, ROUNDS = 24, 16, 40


def excess_fn(ctx: Context, gp, margin, barrier=None):
    """``x ↦ |Δ_h(x) − μ(x)| − m(x)`` for ``barrier`` (the system's own h when None)."""
    s = ctx.system
    h = s.barrier if barrier is None else barrier

    def f(x: torch.Tensor) -> torch.Tensor:
        err = (gp.predict(x).mean.to(torch.float64) - s.oracle.delta(x, h)).abs()
        return err - margin.pointwise(x).to(torch.float64)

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


def judge_margin(ctx: Context, gp, margin, grid, true, tag: str, barrier=None) -> dict:
    """Max excess of ``margin`` over ``grid`` (of C) and a local search from its worst points, for ``barrier``."""
    f = excess_fn(ctx, gp, margin, barrier)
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
            "pass_rule": "max excess ≤ 0 (the bound holds at every point) for the Lederer margin on every data setting; "
            "the paper margin (σ = η + δ + 2θ bounds E sup, Assumption 1(ii)) is reported, not judged here",
            "false_failure_probability": f"≤ δ = {delta} per data setting if Δ is a sample of the GP prior (Lederer Thm 3.1); "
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
