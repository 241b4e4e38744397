"""Σ model from trajectory logs: its uniform margin covers |Δ_h − Δ̂_h| at every point of C, for the experiment's
barrier and for a second barrier the model never saw (max excess ≤ 0), at 10⁴ and 10⁵ logged transitions.

Protocol (no resets, the rollout logs of `experiments.logs.collect_log`): K episodes of ≤ 2 s started uniformly in C under the system's
nominal law + N(0, 1²) exploration on u (clipped to U), ended on leaving C ∩ X, truncated to M transitions;
one exact heteroscedastic GP per entry of Σ = b bᵀ on cell means with the plug-in noise model
(:mod:`ddscbf_gp.learners.sigma`); the margin combines the per-entry Lederer bounds (union bound over the
learned entries) as ½ Σ_kl |∇²h_kl(x)| m_kl(x). The second barrier is a tilted ellipse centred in X,
h₂ = 1 − (x − c)ᵀQ(x − c) with Q = D⁻¹((1 − ρ)I + ρ11ᵀ)D⁻¹, ρ = 0.4, D = 0.45 × the half-widths of X:
its off-diagonal Hessian uses the off-diagonal entries of Σ̂. The rule, as in ``gp_coverage``: the maximum
of the excess over a grid of ≥ 10⁴ points of C and a local search from its worst points, for both
barriers at every M. Negative controls (the same logs, the same rule; they must fail, and where one holds the
verdict is inconclusive — they are never retuned until they fail): a wrong ``noise_structure`` (the user
declares only the row of b that carries the least noise over C, so the noisy entries are never learned), the
margin ÷ 30, the margin 0, and two plausible defects of the fit itself: the noise model without its three
corrections (the pilot at its mean instead of ``|μ| + 2 sd``, no cell-centroid correction, no cell
refinement) and the fit without the explicit polynomial basis. The Lederer margin is loose (``tightness`` =
max |Δ_h − Δ̂_h| / m_h over the grid, reported; Lederer's √β is many posterior SDs), so where a fit defect or
the margin ÷ 30 is still covered the check says *inconclusive* — it cannot tell that defect from the real
fit, and its pass is evidence only against the defects that fail. Which controls hold on the pinned systems,
and why the posterior band 1·sd(Δ̂_h) and the ``empirical`` noise model are not controls (one covers by
chance on a smooth error, the other fails by chance), is measured in ``docs/decisions.md`` ("Checks that can
fail").
"""

from __future__ import annotations

import dataclasses

import torch

from ddscbf_gp.barriers import Barrier
from ddscbf_gp.data.cells import sigma_cells
from ddscbf_gp.experiments.logs import collect_log, episodes_for, fit_sigma_model
from ddscbf_gp.margins import compute_margin, evaluate

from ..base import CheckResult, Context, Curve
from ._common import control, grid_of_C
from .gp_coverage import GRID, judge_margin

SIZES = (10_000, 100_000)
QUICK_SIZES = (10_000,)
EXPLORATION = 1.0
EPISODE_HORIZON = 2.0
RHO = 0.4
SCALED = 30.0  # the scaled control: the margin ÷ 30 (a control that holds makes the verdict inconclusive)
PLAIN = "no plug-in upper value, no cell correction, no refinement"
NO_BASIS = "basis = none"


def second_barrier(system) -> Barrier:
    """The tilted ellipse h₂ centred in X (see the module docstring), with its constant Hessian −2Q."""
    lo, hi = system.dynamics.domain.tensors(dtype=torch.float64)
    n = system.n
    c, D = 0.5 * (lo + hi), 0.45 * 0.5 * (hi - lo)
    M = (1 - RHO) * torch.eye(n, dtype=torch.float64) + RHO * torch.ones(n, n, dtype=torch.float64)
    Q = M / D.unsqueeze(0) / D.unsqueeze(1)

    def h(x):
        z = x - c.to(x)
        return 1.0 - ((z @ Q.to(x)) * z).sum(-1)

    return Barrier(
        h,
        domain=system.dynamics.domain,
        grad=lambda x: -2.0 * (x - c.to(x)) @ Q.to(x),
        hessian=lambda x: (-2.0 * Q.to(x)).expand(x.shape[0], n, n).clone(),
        sup_value=1.0,
        name="h2 (tilted ellipse)",
    )


def _scaled(margin, factor: float):
    """A Σ-model uniform margin times ``factor`` (a planted defect)."""
    return dataclasses.replace(
        margin,
        offsets=tuple(factor * o for o in margin.offsets),
        coefs=tuple(factor * c for c in margin.coefs),
        epsilon=factor * margin.epsilon,
        global_value=factor * margin.global_value,
    )


def logs_experiment(ctx: Context, transitions: int):
    """The context's experiment with the protocol's rollout logs of ``transitions`` transitions, Σ-mode."""
    return ctx.experiment.with_overrides(
        **{
            "data.source": "rollouts",
            "data.policy": "nominal",
            "data.exploration": EXPLORATION,
            "data.episodes": episodes_for(transitions),
            "data.episode_horizon": EPISODE_HORIZON,
            "data.transitions": transitions,
            "gp.target": "sigma",
            "gp.margin": "lederer",
            "seed": ctx.seed,
        }
    )


def sigma_coverage(ctx: Context) -> CheckResult:
    s = ctx.system
    grid = grid_of_C(ctx, GRID)
    barriers = {"h": s.barrier, "h2": second_barrier(s)}
    truth = {k: s.oracle.delta(grid, b) for k, b in barriers.items()}
    per: dict = {}
    ctrls = []
    worst = -float("inf")
    sizes = ctx.size(QUICK_SIZES, SIZES)
    # the row of b that carries the least noise over C (b(grid): (G, n, d)), for the planted defect
    quiet = int(torch.argmin((s.oracle.b(grid) ** 2).sum(-1).mean(0)))
    for M in sizes:
        exp = logs_experiment(ctx, M)
        g = exp.gp
        log = collect_log(exp, s)
        cells = sigma_cells(log, s, cells_per_dim=exp.data.cells_per_dim, structure=g.noise_structure)
        wrong = sigma_cells(log, s, cells_per_dim=exp.data.cells_per_dim, structure=(quiet,))
        fits = {
            "plugin": fit_sigma_model(exp, s, cells, seed=ctx.seed),
            # the planted defects: noise_structure declares only the row of b that carries the least noise …
            "wrong structure": fit_sigma_model(exp, s, wrong, seed=ctx.seed),
            # … the fit without the three corrections of the noise model (pilot at its mean, no cell-centroid
            # correction, no cell refinement) …
            PLAIN: fit_sigma_model(
                exp, s, cells, seed=ctx.seed, plugin_upper=0.0, cell_correction=False, refine=False
            ),
            # … and without the explicit polynomial basis
            NO_BASIS: fit_sigma_model(exp, s, cells, seed=ctx.seed, basis="none"),
        }
        mgrid = s.margin_grid(seed=exp.seed)
        res: dict = {"transitions": log.num_transitions, "episodes": log.episodes}
        for name, b in barriers.items():
            plants = {}
            for kind, sm in fits.items():
                learner = sm.for_barrier(b)
                m = compute_margin("lederer", learner, grid=mgrid, domain=s.dynamics.domain, delta=g.delta)
                if kind == "plugin":
                    r = judge_margin(ctx, learner, m, grid, truth[name], f"sigma/{M}/{name}", barrier=b)
                    r["coverage_2sd"] = r["evaluation"]["coverage"]["2sd"]
                    err = (learner.predict(grid).mean - truth[name]).abs()
                    r["tightness"] = float((err / m.pointwise(grid).clamp_min(1e-300)).max())
                    res[name] = {k: v for k, v in r.items() if k != "evaluation"}
                    worst = max(worst, r["max_excess"])
                    plants[f"margin ÷ {SCALED:g}"] = (learner, _scaled(m, 1 / SCALED))
                    plants["margin 0"] = (learner, compute_margin("none", learner))
                elif kind == "wrong structure":
                    plants[f"noise_structure = [{quiet}] (the quietest row of b only)"] = (learner, m)
                else:
                    plants[kind] = (learner, m)
            for pname, (learner, m) in plants.items():
                r = judge_margin(ctx, learner, m, grid, truth[name], f"sigma/{M}/{name}/{pname}", barrier=b)
                ev = evaluate(learner, m, grid, truth[name])
                ctrls.append(
                    control(
                        f"{pname} ({name}, M = {M:,})",
                        r["max_excess"] <= 0,
                        r["max_excess"],
                        0.0,
                        f"covered fraction {ev['coverage']['margin']:.4f}",
                    )
                )
        per[str(M)] = res
    return CheckResult(
        name="sigma_coverage",
        statistic=float(worst),
        bound=0.0,
        passed=bool(worst <= 0),
        details={
            "grid_points": int(grid.shape[0]),
            "per_transitions": per,
            "protocol": {
                "exploration": EXPLORATION,
                "episode_horizon": EPISODE_HORIZON,
                "policy": "nominal",
                "second_barrier": barriers["h2"].name,
                "rho": RHO,
            },
            "statistic_is": "max over M and the two barriers of max_x (|Δ_h − Δ̂_h| − m_h(x)), x on the grid of C "
            "and along the local search",
            "pass_rule": "max excess ≤ 0 for both barriers at every M (the margin holds at every point)",
            "false_failure_probability": f"≤ δ = {ctx.experiment.gp.delta} per (M, model) if every entry of Σ is a "
            "sample of its GP prior (Lederer Thm 3.1, union bound over entries; the same event serves every "
            "barrier); Σ is a fixed function here, so a failure means the prior or the noise model is misspecified",
        },
        curves=(
            Curve(
                name="sigma_coverage/max_excess",
                x=[int(M) for M in sizes],
                y=[per[str(M)]["h"]["max_excess"] for M in sizes],
                bound=[0.0 for _ in sizes],
                bound_label="0 (covers)",
                logx=True,
                xlabel="logged transitions M",
                ylabel="max excess |Δ − Δ̂| − m over C (h)",
            ),
        ),
        negative_controls=tuple(ctrls),
    )
