"""Shared Monte Carlo for the probability certificates: level-set initial states under a DDSCBF-GP filter."""

from __future__ import annotations

import numpy as np
import torch

from ddscbf_gp.filters import FilterConfig, make_filter
from ddscbf_gp.montecarlo import rollout
from ddscbf_gp.stats import wilson

from ..base import Context
from ._common import fitted, level_set_states, nominal


def level_set_rates(ctx: Context, config: FilterConfig, levels, K: int, horizon: float):
    """Safe rates with Wilson intervals and fallback counts per level set ``h(x₀) = c·sup_C h``."""
    s = ctx.system
    _, gp, margin = fitted(ctx)
    filt = make_filter("ddscbf-gp", s, nominal(ctx), config, model=gp, margin=margin)
    rows = []
    for i, c in enumerate(levels):
        x0 = level_set_states(ctx, c, K, "certificates", i)
        res = rollout(s, filt, x0, dt=ctx.experiment.dt, horizon=horizon, seed=ctx.seed_for("certificates", i))
        prop = wilson(int(res.safe.sum()), K)
        rows.append({
            "level": c, "h0_over_sup": float((s.barrier.value(x0) / s.barrier.sup()).mean()), "safe": prop.k,
            "safe_rate": prop.rate,
            "ci95": [prop.lo, prop.hi], "trajectories": K, "fallbacks": int(res.fallbacks.sum()),
            "trajectories_with_fallback": int((res.fallbacks > 0).sum()),
        })
    return rows, margin


def strict_hypothesis(ctx: Context, margin_value: float, epsilon: float) -> dict:
    """Where Proposition 1's hypothesis sup_{u∈U} Âh(x) ≥ σ + ε fails on a grid of C."""
    s = ctx.system
    _, gp, _ = fitted(ctx)
    # the dense grid plus the maximiser of h, where ∇h = 0 (grids rarely hit it exactly)
    grid = torch.cat([s.barrier.dense_points(ctx.size(2500, 10_000)), s.barrier.argmax().unsqueeze(0)])
    dyn = s.dynamics
    grad = s.barrier.gradient(grid)
    lf, lg = s.barrier.lie(dyn.f(grid), dyn.g(grid), grad)
    lo, hi = dyn.inputs.tensors(grid)
    best = lf + torch.maximum(lg * lo, lg * hi).sum(-1) + gp.predict(grid).mean
    fails = best < margin_value + epsilon
    gnorm = grad.norm(dim=-1)
    return {
        "grid_points": int(grid.shape[0]), "fraction_infeasible": float(fails.double().mean()),
        "infeasible_at_argmax_h": bool(fails[-1]), "argmax_h": grid[-1],
        "min_grad_norm_where_infeasible": float(gnorm[fails].min()) if fails.any() else None,
        "median_h_where_infeasible": float(s.barrier.value(grid[fails]).median()) if fails.any() else None,
        "note": "where sup_u Âh < σ+ε the strict QP is infeasible and the filter applies the most-safe input "
                "(counted as fallbacks); near ∇h = 0 (e.g. the pendulum's origin, the maximiser of h) L_g h = 0 "
                "and no input can meet the strict condition, so Proposition 1's hypothesis fails there.",
    }


def judge(rows: list[dict], certificate, confidence: float) -> bool:
    """Add each level's ``certificate``, its one-sided Wilson ``upper`` bound at ``confidence`` and whether
    the certificate ``holds`` (upper ≥ certificate); True when it holds on every level."""
    for r in rows:
        r["certificate"] = float(certificate(r))
        r["upper"] = wilson(r["safe"], r["trajectories"], confidence).hi
        r["holds"] = r["upper"] >= r["certificate"]
    return all(r["holds"] for r in rows)


def kushner_finite(h0_over_sup: float, alpha: float, T: float) -> float:
    return float(h0_over_sup * np.exp(-alpha * T))
