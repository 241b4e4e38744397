"""Multi-barrier experiments (a system built with ``barriers=[...]``): collect → fit per barrier → Monte Carlo.

For the learned methods every barrier gets its own model of its Itô term, fitted on data at the same
points of C (the composite safe set): Δ_h for every barrier and, for a degree-2 barrier, also Δ_ψ for
the learned auxiliary ψ̂ = L_f h + μ_h − m̄_h + α₁h (its quadratic-variation data use ψ̂'s Hessian by
autograd through the learner's mean; only points of C with ψ̂ ≥ 0 are used). This is the "one Δ-model
per barrier" path; it does not use a learned Σ(x).

Uniform guarantee: with M GP models the margins are computed at confidence δ/M each (union bound),
so all M uniform bounds hold together with probability ≥ 1 − δ.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..barriers import Barrier, first_violated, psi_function
from ..data import collect
from ..errors import ConfigError
from ..filters import BarrierTerms, SafetyFilter, drift_terms, learned_terms, make_filter
from ..montecarlo import RolloutResult, rollout
from ..provenance import provenance
from ..sde import make_generator
from ..stats import paired_difference
from ..systems import System
from .results import summary_header

__all__ = ["MultiExperimentRun", "run_multi_experiment", "fit_barrier_models", "multi_initial_states"]


@dataclass
class MultiExperimentRun:
    """Configs, per-barrier models, per-method rollouts and filter diagnostics of one multi-barrier run."""

    experiment: object
    system: System
    models: dict
    x0: torch.Tensor
    results: dict[str, RolloutResult]
    filters: dict[str, SafetyFilter]
    timings: dict[str, float]

    def summary(self) -> dict:
        exp, specs = self.experiment, self.system.barriers
        names = [s.name for s in specs]
        ref = self.results.get("scbf")
        methods = {}
        for name, res in self.results.items():
            s = res.summary()
            s.pop("diff_vs_reference", None)
            s["diff_vs_scbf"] = None if ref is None else list(paired_difference(res.safe, ref.safe))
            hit = first_violated(specs, torch.as_tensor(res.final_state))
            hit = torch.where(torch.as_tensor(res.safe), torch.full_like(hit, -1), hit)
            s["first_violated"] = {nm: int((hit == j).sum()) for j, nm in enumerate(names)}
            s["first_violated"]["state_box"] = int(res.left_domain.sum())
            s["filter"] = self.filters[name].stats_dict()
            methods[name] = s
        return {
            **summary_header(exp),
            "barriers": [s.to_dict() for s in specs],
            "methods": methods,
            "paper": dict(exp.paper),
            "models": {k: v for k, v in self.models.get("summary", {}).items()},
            "seconds": float(sum(self.timings.values())),
            "timings": dict(self.timings),
            "config": exp.to_dict(),
            "provenance": provenance(),
        }


def multi_initial_states(exp, system: System) -> torch.Tensor:
    """``(K, n)`` initial states: ``x0.kind = 'uniform'`` in {every h_j ≥ h_min} ∩ X, or ``'start'``: the
    system's own start distribution (``system.params['start_sampler']`` names a built-in sampler)."""
    gen = make_generator(exp.seed + 17)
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


def fit_barrier_models(exp, system: System, methods) -> dict:
    """Per barrier and learned method, the fitted Δ_h model (and Δ_ψ model for degree 2) as :class:`BarrierTerms`.

    Returns ``{"ddscbf-gp": [BarrierTerms...], "ddscbf-nn": [...], "summary": {...}}``.
    """
    specs, domain, d = system.barriers, system.dynamics.domain, exp.data
    kinds = [k for k, m in (("gp", "ddscbf-gp"), ("mlp", "ddscbf-nn")) if m in methods]
    out: dict = {"summary": {}}
    if "gp" in kinds and exp.gp.target == "sigma":  # one Σ model for every barrier (experiments/sigma.py)
        from .sigma import fit_sigma_barrier_terms

        out["ddscbf-gp"], out["summary"] = fit_sigma_barrier_terms(exp, system, models=out)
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


def run_multi_experiment(
    exp, *, system: System | None = None, record: int = 0, progress: bool = False
) -> MultiExperimentRun:
    """collect → fit per barrier → closed-loop Monte Carlo of every method (common random numbers).

    ``record``: keep the full paths of the first ``record`` trajectories per method (for recordings and
    figures). ``exp.filter.slack = 'elastic'`` runs the slack QP.
    """
    from ..systems import load_system
    from .steps import nominal_controller

    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = system or load_system(exp.system, noise_scale=exp.noise_scale)
    if not system.barriers:
        raise ConfigError(f"system {system.name}: has a single h; use ddscbf_gp.experiments.run_experiment")
    models = fit_barrier_models(exp, system, exp.methods)
    timings["collect+fit"] = time.perf_counter() - t
    nominal = nominal_controller(exp, system)
    x0 = multi_initial_states(exp, system)
    results, filters = {}, {}
    noise_seed = exp.seed + 1000
    for method in exp.methods:
        t = time.perf_counter()
        filt = make_filter(method, system, nominal, exp.filter, learned=models.get(method))
        results[method] = rollout(
            system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=noise_seed, record=record
        )
        filters[method] = filt
        timings[f"mc:{method}"] = time.perf_counter() - t
    return MultiExperimentRun(exp, system, models, x0, results, filters, timings)


def _flags(hexstr: str, K: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(bytes.fromhex(hexstr), dtype=np.uint8))[:K].astype(bool)
