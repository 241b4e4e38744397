"""An experiment run end to end (:func:`run_experiment`), whatever its kind: collect → fit → initial states →
closed loop of every method. Systems with barriers branch to :mod:`.barriers`, trajectory logs and Σ
models of a single h to :mod:`.logs`; every branch returns one :class:`~.results.ExperimentRun`."""

from __future__ import annotations

import time
from pathlib import Path

from ..data import collect
from ..systems import System, load_system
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
    exp: Experiment,
    *,
    system: System | None = None,
    record: int = 0,
    progress: bool = False,
    model: str | Path | None = None,
) -> ExperimentRun:
    """collect → fit (GP and MLP) → closed-loop Monte Carlo of every method on common random numbers.

    ``system``: the system to run (default: ``load_system(exp.system, noise_scale=exp.noise_scale)``).
    Systems with barriers run through :func:`.barriers.run_barrier_experiment`; trajectory logs
    (``data.source`` ``rollouts``/``log``), Σ-mode (``gp.target = "sigma"``) and a saved Σ ``model``
    (skips collection and fitting) of a single h through :func:`.logs.run_logged`.
    """
    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = system or load_system(exp.system, noise_scale=exp.noise_scale)
    if system.barriers:
        from .barriers import run_barrier_experiment

        return run_barrier_experiment(exp, system=system, record=record, progress=progress, model=model)
    if model is not None or exp.data.source != "algorithm1" or exp.gp.target != "delta":
        from .logs import run_logged

        return run_logged(exp, system=system, record=record, model=model)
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
    return ExperimentRun(
        exp, system, x0, results, timings, dataset=ds, gp=gp, margin=margin, mlp=mlp, drift=drift
    )
