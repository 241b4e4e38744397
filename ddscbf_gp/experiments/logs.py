"""Experiments on trajectory logs and with Σ models: data → (Σ- or Δ-mode GP) → margin → Monte Carlo.

``[data] source``: ``algorithm1`` (resets; Σ-mode uses exact replicate sums), ``rollouts`` (K
episodes of the simulator under ``policy`` + exploration noise) or ``log`` (a CSV/.npz file).
``[gp] target``: ``delta`` (a GP on Δ_h for the experiment's barrier) or ``sigma`` (a GP per entry
of Σ = b bᵀ, serving any barrier). ``model=`` a saved Σ model skips collection and fitting; the
system must have the same n, d and state box X. The paper's MLP needs Algorithm-1 data, so
``ddscbf-nn`` is left out of these runs (listed under ``skipped_methods``).
"""

from __future__ import annotations

import time
from pathlib import Path

from ..data.cells import delta_cells, drift_cells, sigma_cells, sigma_cells_replicates
from ..data.logs import RolloutConfig, TransitionLog, collect_rollouts, load_log
from ..errors import ConfigError
from ..learners.cell_fit import DEFAULT_BASIS, fit_delta_cells
from ..learners.sigma import SigmaModel, data_reach, fit_sigma
from ..margins import compute_margin
from ..systems import System, load_system

__all__ = ["collect_log", "fit_logged", "fit_sigma_model", "run_logged", "episodes_for"]


def fit_sigma_model(exp, system: System, cells, *, seed: int | None = None, **options) -> SigmaModel:
    """One Σ model on ``cells`` (:class:`~ddscbf_gp.data.cells.CellData`) with the experiment's ``[gp]``
    kernel, restarts and noise model; ``seed`` defaults to the experiment's; ``options`` go to
    :func:`~ddscbf_gp.learners.sigma.fit_sigma` over these (e.g. ``basis``, ``plugin_upper``)."""
    g = exp.gp
    kw = {
        "kernel": g.kernel,
        "restarts": g.restarts,
        "noise": g.noise_model,
        "seed": exp.seed if seed is None else seed,
        "basis": g.basis or DEFAULT_BASIS,
        "basis_residual": g.basis_residual,
        **options,
    }
    return fit_sigma(cells, system_spec=system.spec(), **kw)


def load_sigma_model(path) -> SigmaModel:
    """The Σ model of a :class:`~ddscbf_gp.learned.Learned` bundle (``fit --target sigma``) or of a bare
    :meth:`SigmaModel.save` file."""
    from ..errors import ModelError
    from ..learned import Learned

    try:
        learned = Learned.load(path)
    except ModelError:
        return SigmaModel.load(path)
    if learned.target != "sigma":
        raise ModelError(
            f"model: {str(path)!r} holds a Δ model; --model needs a Σ model (fit --target sigma)"
        )
    return learned.model


def episodes_for(transitions: int) -> int:
    """Episodes to collect for a log truncated to ``transitions``: 3 per 50 transitions (≥ 100), enough for
    the pinned systems, whose episodes under nominal + exploration last ≈ 50 steps before leaving C."""
    return max(100, 3 * transitions // 50)


def collect_log(exp, system: System) -> TransitionLog:
    """The experiment's trajectory log (``data.source`` ``rollouts`` or ``log``), truncated to ``data.transitions``."""
    d = exp.data
    if d.source == "rollouts":
        return collect_rollouts(
            system,
            RolloutConfig(
                episodes=d.episodes,
                episode_horizon=d.episode_horizon,
                dt=exp.dt,
                policy=d.policy,
                exploration=d.exploration,
                h_min=d.h_min,
                transitions=d.transitions,
                seed=exp.seed,
            ),
        )
    if d.source == "log":
        log = load_log(d.log, system)
        return log.truncate(d.transitions) if d.transitions else log
    raise ConfigError(f"data.source: {d.source!r} is not a log source; expected 'rollouts' or 'log'")


def log_sigma_cells(exp, system: System, log: TransitionLog, *, drift=None):
    """The Σ cells of a trajectory log with the experiment's ``[data]`` cells and ``[gp]`` noise structure; a
    learned ``drift`` is subtracted from the innovations first."""
    d = exp.data
    return sigma_cells(
        log,
        system,
        cells_per_dim=d.cells_per_dim,
        structure=exp.gp.noise_structure,
        drift=drift,
        max_cells=d.max_cells,
    )


def fit_logged(exp, system: System, *, model: str | Path | None = None):
    """``(learner, margin, data, info)``: Δ̂ for the experiment's barrier and its margin.

    ``gp.drift = "learn"`` (logs only): the drift error is learned first from the cells' mean ``e/dt``
    (``info["drift"]`` holds the model) and subtracted from the innovations before Σ or Δ is aggregated."""
    from .steps import drift_delta_share, fit_drift_model

    d, g = exp.data, exp.gp
    info: dict = {"target": g.target, "source": d.source}
    data = None
    drift = None
    if g.drift == "learn":
        if model is not None or d.source == "algorithm1":
            raise ConfigError(
                "gp.drift: 'learn' with logs or Σ models needs data.source = 'rollouts' or 'log' (and no --model); "
                "on Algorithm-1 data use gp.target = 'delta'"
            )
        data = collect_log(exp, system)
        drift = fit_drift_model(
            exp, system, drift_cells(data, system, cells_per_dim=d.cells_per_dim, max_cells=d.max_cells)
        )
        info["drift"] = drift
    if model is not None:
        sm = load_sigma_model(model)
        sm.check_compatible(system)
        learner = sm.for_barrier(system.barrier)
        info.update({"model": str(model), "target": "sigma", "source": "model"})
        cells_x, cpd, cnt = sm.cells["x"], sm.cells["cells_per_dim"], sm.cells.get("count")
    elif g.target == "sigma":
        if d.source == "algorithm1":
            cfg = exp.collect_config()
            cells = sigma_cells_replicates(system, cfg, structure=g.noise_structure)
        else:
            data = data if data is not None else collect_log(exp, system)
            cells = log_sigma_cells(exp, system, data, drift=drift)
        sm = fit_sigma_model(exp, system, cells)
        learner = sm.for_barrier(system.barrier)
        info["fit"] = sm.fit_info
        cells_x, cpd, cnt = cells.x, cells.cells_per_dim, cells.count
    else:
        data = data if data is not None else collect_log(exp, system)
        cells = delta_cells(data, system, cells_per_dim=d.cells_per_dim, drift=drift, max_cells=d.max_cells)
        learner = fit_delta_cells(
            cells,
            kernel=g.kernel,
            restarts=g.restarts,
            noise=g.noise_model,
            seed=exp.seed,
            basis=g.basis or DEFAULT_BASIS,
            basis_residual=g.basis_residual,
        )
        info["fit"] = learner.fit_info
        cells_x, cpd, cnt = cells.x, cells.cells_per_dim, cells.count
    grid = system.margin_grid(seed=exp.seed)
    margin = compute_margin(
        g.margin,
        learner,
        grid=grid,
        domain=system.dynamics.domain,
        delta=drift_delta_share(exp, system),
        beta=g.beta,
        epsilon=g.epsilon,
        seed=exp.seed,
    )
    info["reach"] = data_reach(
        grid, domain=system.dynamics.domain, cells_x=cells_x, cells_per_dim=cpd, cells_count=cnt
    )
    if data is not None:
        info["transitions"] = data.num_transitions
        info["episodes"] = data.episodes
    return learner, margin, data, info


def run_logged(exp, *, system: System | None = None, record: int = 0, model: str | Path | None = None):
    """The run of a single-h system from a trajectory log, in Σ-mode or from a saved Σ ``model``."""
    from .results import ExperimentRun
    from .steps import initial_states, nominal_controller

    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = system or load_system(exp.system, noise_scale=exp.noise_scale)
    methods = [m for m in exp.methods if m != "ddscbf-nn"]
    need = "ddscbf-gp" in methods
    learner, margin, data, info = fit_logged(exp, system, model=model) if need else (None, None, None, {})
    drift = info.pop("drift", None)
    timings["collect+fit"] = time.perf_counter() - t
    t = time.perf_counter()
    nominal = nominal_controller(exp, system)
    x0 = initial_states(exp, system, nominal)
    timings["x0"] = time.perf_counter() - t
    from .steps import simulate_methods

    results = simulate_methods(
        exp,
        system,
        nominal,
        x0,
        methods,
        gp=learner,
        mlp=learner,
        margin=margin,
        drift=drift,
        record=record,
        timings=timings,
    )
    return ExperimentRun(
        exp,
        system,
        x0,
        results,
        timings,
        dataset=data,
        gp=learner,
        margin=margin,
        drift=drift,
        logged={**info, "skipped_methods": [m for m in exp.methods if m not in methods]},
    )
