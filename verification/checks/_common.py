"""Helpers shared by the checks: fixed test points, the experiment's fitted GP, level-set initial states."""

from __future__ import annotations

import math

import torch
from scipy import stats as sps

from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.estimators import draw_terms, point_terms
from ddscbf_gp.experiments import fit_gp_model, nominal_controller

from ..base import Context, Control
from ..quadrature import hermite_rule, moments_after_step


def bonferroni_z(alpha: float, count: int) -> float:
    """Two-sided normal quantile for family-wise level ``alpha`` over ``count`` comparisons."""
    return float(sps.norm.ppf(1 - alpha / (2 * max(count, 1))))


def test_points(ctx: Context, count: int) -> torch.Tensor:
    """``count`` fixed points of C where h(X_dt) has a non-degenerate spread (quantiles of its SD)."""
    key = ("points", count)
    if key not in ctx.cache:
        s = ctx.system
        cand = s.barrier.sample(400, ctx.generator("test_points"), h_min=0.05 * s.barrier.sup())
        u = torch.zeros(cand.shape[0], s.p, dtype=cand.dtype)
        _, sd = moments_after_step(s, cand, u, ctx.experiment.dt)
        order = torch.argsort(sd)
        qs = torch.linspace(0.5, 0.98, count)
        ctx.cache[key] = cand[order[(qs * (cand.shape[0] - 1)).long()]]
    return ctx.cache[key]


def exact_term_moments(system, x: torch.Tensor, tau: float) -> tuple[dict, dict, dict]:
    """Exact mean and SD of every estimator's per-draw term after one EM step of length τ from
    ``x (B, n)`` at u = 0 (Gauss–Hermite; exact for quadratic h): ``(mean, sd, point_terms)``, dicts of ``(B,)``."""
    u = torch.zeros(x.shape[0], system.p, dtype=x.dtype)
    nodes, w = hermite_rule(system.d, None, x.dtype)
    xi = nodes.unsqueeze(0).expand(x.shape[0], -1, -1)
    pt = point_terms(system, x, u, tau)
    terms = draw_terms(system, pt, x, system.sampler().step_draws(x, u, tau, xi), tau)
    mean = {k: (v * w).sum(-1) for k, v in terms.items()}
    sd = {k: (((v - mean[k].unsqueeze(-1)) ** 2) * w).sum(-1).clamp(min=0).sqrt() for k, v in terms.items()}
    return mean, sd, pt


def discriminating_points(ctx: Context, count: int, draws: int) -> tuple[torch.Tensor, dict]:
    """``count`` fixed points of C where the estimator checks can tell a biased estimator from an unbiased
    one: the paper estimator's bias ½FᵀHF·dt is ≥ 10 of its SEs at ``draws`` draws (so its planted
    defect "declared unbiased" is visible) and the QV term has a non-degenerate spread; among them,
    quantiles 0.5–0.98 of that spread. Falls back to :func:`test_points` (and says so) if none qualify."""
    key = ("disc_points", count, draws)
    if key not in ctx.cache:
        s, dt = ctx.system, ctx.experiment.dt
        cand = s.barrier.sample(2000, ctx.generator("discriminating_points"), h_min=0.05 * s.barrier.sup())
        mean, sd, pt = exact_term_moments(s, cand, dt)
        visible = (pt["bias_paper"].abs() >= 10 * sd["paper"] / math.sqrt(draws)) & (
            sd["quadratic_variation"] > 0
        )
        info = {
            "candidates": int(cand.shape[0]),
            "qualifying": int(visible.sum()),
            "rule": f"|½FᵀHF·dt| ≥ 10·SD(paper term)/√{draws} and SD(QV term) > 0",
        }
        if int(visible.sum()) >= count:
            c, q = cand[visible], sd["quadratic_variation"][visible]
            order = torch.argsort(q)
            qs = torch.linspace(0.5, 0.98, count)
            pts = c[order[(qs * (c.shape[0] - 1)).long()]]
        else:
            pts = test_points(ctx, count)
            info["fallback"] = "too few qualifying points: the quantile test points are used instead"
        ctx.cache[key] = (pts, info)
    return ctx.cache[key]


def grid_of_C(ctx: Context, target: int) -> torch.Tensor:
    """A tensor grid of X restricted to C with at least ``target`` points (the per-axis count is raised
    until C holds ``target``), plus the maximiser of h: ``(G, n)``."""
    key = ("grid", target)
    if key not in ctx.cache:
        b = ctx.system.barrier
        per = max(3, math.ceil(target ** (1 / b.n)))
        g = b.grid(per)
        while g.shape[0] < target:
            per = math.ceil(per * (target / max(g.shape[0], 1)) ** (1 / b.n) * 1.02) + 1
            g = b.grid(per)
        ctx.cache[key] = torch.cat([g, b.argmax().unsqueeze(0).to(g.dtype)])
    return ctx.cache[key]


def fitted(ctx: Context, replicate: int = 0, estimator: str | None = None):
    """(dataset, gp, margin) for the experiment's data settings (reduced under --quick); ``replicate``
    indexes independent datasets, ``estimator`` overrides the experiment's (a new GP on the same draws)."""
    key = ("fitted", replicate, estimator)
    if key not in ctx.cache:
        exp = ctx.experiment
        d = exp.data
        if estimator is not None and ("fitted", replicate, None) in ctx.cache:
            ds = ctx.cache[("fitted", replicate, None)][0]
        else:
            cfg = exp.collect_config(
                points=ctx.size(min(d.points, 80), d.points),
                draws=ctx.size(min(d.draws, 10_000), d.draws),
                memory_mb=CollectConfig().memory_mb,
                seed=ctx.seed_for("data", replicate),
            )
            ds = collect(ctx.system, cfg, estimator=d.estimator)
        if estimator is not None:
            ds = ds.with_estimator(estimator)
        exp_q = exp.with_overrides(
            **{"gp.restarts": ctx.size(1, exp.gp.restarts)}, seed=ctx.seed_for("gp", replicate)
        )
        gp, margin = fit_gp_model(exp_q, ctx.system, ds)
        ctx.cache[key] = (ds, gp, margin)
    return ctx.cache[key]


def level_set_states(ctx: Context, level: float, count: int, check: str, index: int) -> torch.Tensor:
    """``count`` states with h(x₀) ≈ level·sup_C h (within 1% of sup_C h), by rejection from C."""
    s = ctx.system
    sup = s.barrier.sup()
    gen = ctx.generator(check, 1000 + index)
    kept, have = [], 0
    for _ in range(500):
        cand = s.barrier.sample(20_000, gen, h_min=max(level - 0.01, 1e-6) * sup)
        sel = cand[s.barrier.value(cand) <= (level + 0.01) * sup]
        kept.append(sel)
        have += sel.shape[0]
        if have >= count:
            return torch.cat(kept)[:count]
    raise RuntimeError(f"could not sample {count} states on the level set h = {level}·sup h")


def control(name: str, passed: bool, statistic: float, bound: float, note: str = "") -> Control:
    return Control(name=name, passed=bool(passed), statistic=float(statistic), bound=float(bound), note=note)


def nominal(ctx: Context):
    return nominal_controller(ctx.experiment, ctx.system)


def sqrt2pi() -> float:
    return math.sqrt(2 / math.pi)
