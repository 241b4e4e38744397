"""An experiment run end to end (:func:`run_experiment`): collect → fit → initial states → closed loop of
every method; trajectory-log (:mod:`.logged`) and multi-barrier (:mod:`.multi`) experiments branch off here."""

from __future__ import annotations

import time
from pathlib import Path

from ..data import collect
from ..systems import load_system
from .results import ExperimentRun
from .schema import Experiment
from .steps import (
    fit_drift_model,
    fit_gp_model,
    fit_mlp_model,
    initial_states,
    nominal_controller,
    simulate_methods,
)


def run_experiment(
    exp: Experiment, *, record: int = 0, progress: bool = False, model: str | Path | None = None
) -> ExperimentRun:
    """collect → fit (GP and MLP) → closed-loop Monte Carlo of every method on common random numbers.

    Trajectory logs (``data.source`` ``rollouts``/``log``), Σ-mode (``gp.target = "sigma"``) and a
    saved Σ ``model`` (skips collection and fitting) run through :func:`.logged.run_logged`.
    """
    if model is None and exp.data.source == "algorithm1" and load_system(exp.system).barriers:
        from .barriers import run_multi_experiment  # several barriers (Δ- or Σ-mode): experiments/barriers.py

        return run_multi_experiment(exp, record=record, progress=progress)
    if model is not None or exp.data.source != "algorithm1" or exp.gp.target != "delta":
        from .logs import run_logged

        return run_logged(exp, record=record, model=model)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    if system.barriers:  # several barriers: per-barrier models and the m-constraint filter
        from .barriers import run_multi_experiment

        return run_multi_experiment(exp, system=system, record=record, progress=progress)
    d = exp.data
    learned = [m for m in exp.methods if m in ("ddscbf-gp", "ddscbf-nn")]
    ds = (
        collect(
            system,
            exp.collect_config(),
            estimator=d.estimator,
            progress=progress,
        )
        if learned
        else None
    )  # the CBF and the oracle SCBF learn nothing
    timings["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    gp, margin = fit_gp_model(exp, system, ds) if "ddscbf-gp" in exp.methods else (None, None)
    drift = fit_drift_model(exp, system, ds) if "ddscbf-gp" in exp.methods else None
    mlp = fit_mlp_model(exp, ds) if "ddscbf-nn" in exp.methods else None
    timings["fit"] = time.perf_counter() - t
    t = time.perf_counter()
    nominal = nominal_controller(exp, system)
    x0 = initial_states(exp, system, nominal)
    timings["x0"] = time.perf_counter() - t
    results = simulate_methods(
        exp,
        system,
        nominal,
        x0,
        exp.methods,
        gp=gp,
        mlp=mlp,
        margin=margin,
        drift=drift,
        record=record,
        timings=timings,
    )
    return ExperimentRun(exp, system, ds, gp, margin, mlp, x0, results, timings, drift=drift)
