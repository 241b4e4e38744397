"""Experiments on a system with barriers (``barriers=[...]``): collect → fit per barrier → Monte Carlo,
the branch of :func:`~ddscbf_gp.experiments.run_experiment` for m ≥ 1 barriers of degree 1 or 2.

In Δ-mode every barrier gets its own model of its Itô term, fitted on Algorithm-1 data at the same
points of C (the composite safe set): Δ_h for every barrier and, for a degree-2 barrier, also Δ_ψ for
the learned auxiliary ψ̂ = L_f h + μ_h − m̄_h + α₁h (its quadratic-variation data use ψ̂'s Hessian by
autograd through the learner's mean; only points of C with ψ̂ ≥ 0 are used). In Σ-mode
(``gp.target = "sigma"``, and always from logs or a saved Σ model) one Σ model serves every barrier
(:mod:`.sigma`).

Uniform guarantee: with M GP models the margins are computed at confidence δ/M each (union bound),
so all M uniform bounds hold together with probability ≥ 1 − δ.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from ..barriers import Barrier, psi_function
from ..data import collect
from ..errors import ConfigError
from ..filters import BarrierTerms, drift_terms, learned_terms, make_filter
from ..montecarlo import rollout
from ..sde import make_generator, named_seed
from ..systems import System
from .results import ExperimentRun

__all__ = ["run_barrier_experiment", "fit_barrier_models", "barrier_initial_states"]


def barrier_initial_states(exp, system: System) -> torch.Tensor:
    """``(K, n)`` initial states: ``x0.kind = 'uniform'`` in {every h_j ≥ h_min} ∩ X, or ``'start'``: the
    system's own start distribution (``system.params['start_sampler']`` names a built-in sampler)."""
    gen = make_generator(named_seed(exp.seed, "x0"))
    if exp.x0.kind == "uniform":
        return system.barrier.sample(exp.trajectories, gen, h_min=max(exp.x0.h_min, 1e-9))
    if system.name == "obstacles":
        from ..systems.obstacles import start_states

        return start_states(exp.trajectories, gen)
    raise ConfigError(
        f"x0.kind: {exp.x0.kind!r} is not available for the multi-barrier system {system.name}; use 'uniform'"
    )


def _sub_system(system: System, barrier: Barrier) -> System:
    return dataclasses.replace(system, barrier=barrier, barriers=(), single_state=None)


def _fit(kind: str, exp, X, y, se, grid, domain, delta):
    from ..learners import fit_mlp
    from ..learners.gp import fit_gp_config
    from ..margins import compute_margin

    if kind == "mlp":
        return fit_mlp(X, y, epochs=exp.mlp.epochs, lr=exp.mlp.lr, seed=exp.seed), None
    gp = fit_gp_config(X, y, se, exp.gp.fit_config(seed=exp.seed))
    margin = compute_margin(
        exp.gp.margin,
        gp,
        X=X,
        y=y,
        se=se,
        grid=grid,
        domain=domain,
        delta=delta,
        beta=exp.gp.beta,
        epsilon=exp.gp.epsilon,
    )
    return gp, margin


def _plus(f, d):
    return lambda x: f(x) + d(x)


def _grad_of(spec, x):
    if spec.analytic_grad is not None:
        return spec.analytic_grad(x)
    with torch.enable_grad():
        xr = x.detach().clone().requires_grad_(True)
        return torch.autograd.grad(spec.h(xr).sum(), xr)[0]


def fit_barrier_models(exp, system: System, methods, *, model: str | Path | None = None) -> dict:
    """Per barrier and learned method, the fitted Δ_h model (and Δ_ψ model for degree 2) as :class:`BarrierTerms`.

    Returns ``{"ddscbf-gp": [BarrierTerms...], "ddscbf-nn": [...], "summary": {...}}``. With
    ``gp.target = "sigma"`` one Σ model serves every barrier (fitted on the experiment's data source or
    loaded from ``model``); the per-barrier Δ models need Algorithm-1 data at points of C.
    """
    specs, domain, d = system.barriers, system.dynamics.domain, exp.data
    kinds = [k for k, m in (("gp", "ddscbf-gp"), ("mlp", "ddscbf-nn")) if m in methods]
    out: dict = {"summary": {}}
    if "gp" in kinds and (
        exp.gp.target == "sigma" or model is not None
    ):  # one Σ model (experiments/sigma.py)
        from .sigma import fit_sigma_barrier_terms

        out["ddscbf-gp"], out["summary"] = fit_sigma_barrier_terms(exp, system, models=out, model=model)
        kinds.remove("gp")
    if not kinds:
        return out
    n_gp = len(specs) + sum(s.degree == 2 for s in specs)
    learn_drift = exp.gp.drift == "learn"
    rows = 0
    if learn_drift:
        from ..learners.drift import DriftConfig

        rows = len(DriftConfig(structure=exp.gp.drift_structure).rows(system.n))
    delta = exp.gp.delta / (n_gp + rows)  # union bound over the n_gp uniform GP bounds (and the drift rows)
    cfg = exp.collect_config()
    X = system.barrier.sample(d.points, make_generator(exp.seed), h_min=d.h_min, method=d.design)
    grid = system.margin_grid(seed=exp.seed)
    datasets = [
        collect(_sub_system(system, s.on(domain)), cfg, estimator=d.estimator, points=X) for s in specs
    ]
    drift = None
    if learn_drift:  # one drift model from the innovations (the same draws serve every barrier)
        from .steps import fit_drift_model

        drift = fit_drift_model(exp, system, datasets[0], share=delta)
        out["drift"] = drift
        out["summary"]["drift"] = drift.summary()

    def estimate(ds, est):
        if learn_drift and est == "quadratic_variation":
            return ds.centred_estimate()
        return ds.estimate(est)

    for kind in kinds:
        method = "ddscbf-gp" if kind == "gp" else "ddscbf-nn"
        est = d.estimator if kind == "gp" else exp.mlp.estimator
        terms: list[BarrierTerms] = []
        for spec, ds in zip(specs, datasets, strict=True):
            y, se = estimate(ds, est)
            model_h, margin_h = _fit(kind, exp, X, y, se, grid, domain, delta)
            info = {"margin_h": None if margin_h is None else margin_h.global_value}
            model_psi = margin_psi = None
            if spec.degree == 2:
                mbar = 0.0 if margin_h is None else float(margin_h.global_value)
                f = system.dynamics.f

                if (
                    drift is not None
                ):  # ψ̂ with the learned drift: f + d̂ and the drift's margin (filters.drift_terms)
                    f = _plus(f, drift.mean)
                    mbar += drift.global_value(lambda z, s=spec: _grad_of(s, z), spec.name)
                psi = psi_function(spec, f, model_h.mean, mbar)

                psi_barrier = Barrier(psi, domain=domain, name=f"{spec.name}.psi")
                keep = psi(X) >= 0
                Xp = X[keep]
                ds_psi = collect(_sub_system(system, psi_barrier), cfg, estimator=d.estimator, points=Xp)
                yp, sep = estimate(ds_psi, est)
                gridp = grid[psi(grid) >= 0]
                model_psi, margin_psi = _fit(kind, exp, Xp, yp, sep, gridp, domain, delta)
                info.update(
                    {
                        "psi_points": int(keep.sum()),
                        "margin_psi": None if margin_psi is None else margin_psi.global_value,
                    }
                )
            t = learned_terms(model_h, margin_h, model_psi, margin_psi, scope=exp.filter.margin_scope)
            if drift is not None and kind == "gp":
                t = drift_terms(t, spec, drift.mean, drift, scope=exp.filter.margin_scope)
            terms.append(t)
            out["summary"][f"{method}:{spec.name}"] = info
        out[method] = terms
        if kind == "gp":
            out["summary"]["confidence_delta_each"] = delta
    return out


def run_barrier_experiment(
    exp,
    *,
    system: System | None = None,
    record: int = 0,
    progress: bool = False,
    model: str | Path | None = None,
) -> ExperimentRun:
    """collect → fit per barrier → closed-loop Monte Carlo of every method (common random numbers), for a
    system with several barriers (or one of degree 2); called by :func:`~ddscbf_gp.experiments.run_experiment`.

    ``record``: keep the full paths of the first ``record`` trajectories per method (for recordings and
    figures). ``exp.filter.slack = 'elastic'`` runs the slack QP. From logs or a saved Σ ``model`` the
    learned filter is the Σ-mode one; the paper's MLP needs Algorithm-1 data and is left out there.
    """
    from ..systems import load_system
    from .steps import brownian_seed, nominal_controller

    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = system or load_system(exp.system, noise_scale=exp.noise_scale)
    if not system.barriers:
        raise ConfigError(f"system {system.name}: has a single h; use ddscbf_gp.experiments.run_experiment")
    from_logs = exp.data.source != "algorithm1" or model is not None
    if from_logs and "ddscbf-gp" in exp.methods and exp.gp.target != "sigma" and model is None:
        raise ConfigError(
            f"gp.target: {exp.gp.target!r} with several barriers and data.source = {exp.data.source!r} — "
            "logs give one Σ model for every barrier; set gp.target = 'sigma'"
        )
    methods = [m for m in exp.methods if not (from_logs and m == "ddscbf-nn")]
    models = fit_barrier_models(exp, system, methods, model=model)
    timings["collect+fit"] = time.perf_counter() - t
    nominal = nominal_controller(exp, system)
    x0 = barrier_initial_states(exp, system)
    results, filters = {}, {}
    noise_seed = brownian_seed(exp)
    for method in methods:
        t = time.perf_counter()
        filt = make_filter(method, system, nominal, exp.filter, learned=models.get(method))
        results[method] = rollout(
            system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=noise_seed, record=record
        )
        filters[method] = filt
        timings[f"mc:{method}"] = time.perf_counter() - t
    logged = None
    if from_logs:
        logged = {"source": "model" if model is not None else exp.data.source}
        logged["skipped_methods"] = [m for m in exp.methods if m not in methods]
    return ExperimentRun(exp, system, x0, results, timings, models=models, filters=filters, logged=logged)
