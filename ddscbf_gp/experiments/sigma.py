"""Several barriers from one barrier-agnostic Σ model (``[gp] target = "sigma"``): fit once, serve every h_j and ψ_j.

One exact GP per entry of Σ = b bᵀ (:mod:`ddscbf_gp.learners.sigma`), fitted once — on Algorithm-1
replicates at points of the composite safe set C, on the cells of a trajectory log, or loaded from a
saved Σ model — gives for every barrier

    Δ̂_h(x) = ½ tr(Σ̂(x) ∇²h(x)),    |Δ_h − Δ̂_h| ≤ ½ Σ_kl |∇²h_kl(x)| m_kl(x),

and, for a relative-degree-2 barrier, the Itô term of the learned auxiliary function
ψ̂ = L_f h + Δ̂_h − m̄_h + α₁h (a known function once Σ̂ is fixed) as ``½ tr(Σ̂ ∇²ψ̂)`` with ∇²ψ̂ by
autograd through Σ̂'s mean, and the same per-entry bound with the weights |∇²ψ̂_kl|.

Why this and not one Δ-GP per barrier (:func:`ddscbf_gp.experiments.barriers.fit_barrier_models`):
(1) the barrier's known curvature ∇²h enters analytically, so the GP learns only the unknown Σ(x) —
on ``obstacles`` a smooth bump in p_x — instead of Δ_h, which for an exponential speed face varies as
e^{k(v−1)} (a factor e^{2k·v_box} ≈ 3000 across C) and needs a short length scale, i.e. a large posterior
SD between 200 points in ℝ⁴; the margin then also scales with |∇²h|, vanishing away from the face;
(2) the uniform guarantee: the E per-entry Lederer bounds hold together with probability ≥ 1 − δ
(union bound, δ/E each), and on that one event the bound above holds for *every* barrier and every ψ̂
simultaneously — no further split over the m barriers, and no second, noisier ψ dataset.
"""

from __future__ import annotations

from pathlib import Path

from ..data.cells import drift_cells, sigma_cells_replicates
from ..errors import ConfigError
from ..filters import BarrierTerms, margin_family, sigma_margin_fn, sigma_terms
from ..systems import System
from .logs import collect_log, fit_sigma_model, load_sigma_model, log_sigma_cells

__all__ = ["fit_sigma_barrier_terms"]


def fit_sigma_barrier_terms(
    exp,
    system: System,
    *,
    learners: list | None = None,
    models: dict | None = None,
    model: str | Path | None = None,
) -> tuple[list[BarrierTerms], dict]:
    """``([BarrierTerms per barrier], summary)`` for ``ddscbf-gp`` from one Σ model (see the module docstring).

    The Σ model is fitted on the experiment's data source — Algorithm-1 replicates, or the cells of a
    trajectory log (``data.source = "rollouts"`` or ``"log"``) — or loaded from a saved ``model``.

    ``learners``: if a list is given, ``(Δ̂_h learner, Δ̂_ψ̂ learner or None)`` per barrier is appended to it;
    ``models``: if a dict is given, a learned drift model (``gp.drift = "learn"``) is stored under ``"drift"``.

    Margins (``exp.gp.margin``) take their sup over :meth:`System.margin_grid` — for h_j and ψ̂_j alike, so
    each entry's Lederer bound (its τ is chosen on that grid) is one event shared by every barrier;
    ``scope`` is ``exp.filter.margin_scope``.
    """
    from .steps import drift_delta_share, fit_drift_model

    g, d = exp.gp, exp.data
    learn_drift = g.drift == "learn"
    drift, delta, log = None, drift_delta_share(exp, system), None
    if model is not None:  # a saved Σ model: no collection, no fit
        if learn_drift:
            raise ConfigError(
                "gp.drift: 'learn' needs data to learn from; leave it 'known' with a saved --model"
            )
        sm = load_sigma_model(model)
        sm.check_compatible(system)
    elif d.source == "algorithm1":
        cells = sigma_cells_replicates(
            system, exp.collect_config(), structure=g.noise_structure, centre=learn_drift
        )
        sm = fit_sigma_model(exp, system, cells)
        if learn_drift:  # the drift error from the same replicates; δ split between Σ and the drift rows
            drift = fit_drift_model(exp, system, cells.drift, share=delta)
    else:  # a trajectory log: cells of the state box, the drift (if learned) subtracted before Σ
        log = collect_log(exp, system)
        if learn_drift:
            dc = drift_cells(log, system, cells_per_dim=d.cells_per_dim, max_cells=d.max_cells)
            drift = fit_drift_model(exp, system, dc, share=delta)
        cells = log_sigma_cells(exp, system, log, drift=drift)
        sm = fit_sigma_model(exp, system, cells)
    margin_for = sigma_margin_fn(
        g.margin,
        grid=system.margin_grid(seed=exp.seed),
        domain=system.dynamics.domain,
        delta=delta,
        beta=g.beta,
        epsilon=g.epsilon,
        seed=exp.seed,
        family=margin_family(system),
    )
    terms, parts = sigma_terms(sm, system, margin_for, scope=exp.filter.margin_scope)
    if drift is not None:
        from ..filters import sigma_drift_terms

        terms = sigma_drift_terms(terms, system, drift, scope=exp.filter.margin_scope)
    summary = {}
    for name, part in parts.items():
        info = {"margin_h": part["margin_h"].global_value}
        if part["margin_psi"] is not None:
            info["margin_psi"] = part["margin_psi"].global_value
        if learners is not None:
            learners.append((part["model_h"], part["model_psi"]))
        summary[f"ddscbf-gp:{name}"] = info
    learned = len(sm.learned)
    summary["target"] = "sigma"
    summary["sigma_fit"] = {
        k: sm.fit_info.get(k)
        for k in ("learned_entries", "structural_zero_entries", "fit_seconds", "transitions")
    }
    if model is not None:
        summary["source"] = {"model": str(model)}
    elif log is not None:
        summary["source"] = {"log": d.source, "transitions": log.num_transitions, "episodes": log.episodes}
    summary["confidence_delta_each"] = delta / max(1, learned)
    from ..margins.core import resolve_margin_kind

    if resolve_margin_kind(g.margin, system.n) == "band":
        k = margin_family(system)
        summary["union_bound"] = f"{k} bands (each barrier and ψ̂) at δ/{k} each; they hold together"
    else:
        summary["union_bound"] = (
            f"{learned} Σ entries at δ/{learned} each; holds for every barrier and ψ̂ at once"
        )
    if drift is not None:
        summary["drift"] = drift.summary()
        if models is not None:
            models["drift"] = drift
    return terms, summary
