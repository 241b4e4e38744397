"""Experiments: TOML files → frozen configs → collect → fit (GP and MLP) → closed-loop Monte Carlo of all methods.

The pinned experiments of DESIGN.md §4 ship as ``pendulum.toml``, ``polynomial-s010.toml`` and
``polynomial-s015.toml`` in this folder; ``load_experiment`` takes one of those names or a path.

Modules: :mod:`.schema` (the configs, key/type checks, loading TOML), :mod:`.results`
(:class:`ExperimentRun`, its JSON summary, safe flags), :mod:`.steps` (nominal controller, initial
states, fitting, the closed loop of every method), :mod:`.run` (:func:`run_experiment`), and the
trajectory-log (:mod:`.logged`) and multi-barrier (:mod:`.multi`) experiments.
"""

from __future__ import annotations

from .results import ExperimentRun, fit_report, safe_flags
from .run import run_experiment
from .schema import (
    HERE,
    PINNED,
    DataConfig,
    Experiment,
    GPConfig,
    MLPConfig,
    NominalConfig,
    X0Config,
    experiment_from_dict,
    load_experiment,
)
from .steps import (
    fit_gp_model,
    fit_mlp_model,
    fit_models,
    initial_states,
    nominal_controller,
    simulate_methods,
)

__all__ = [
    "HERE",
    "PINNED",
    "DataConfig",
    "Experiment",
    "ExperimentRun",
    "GPConfig",
    "MLPConfig",
    "NominalConfig",
    "X0Config",
    "experiment_from_dict",
    "fit_gp_model",
    "fit_mlp_model",
    "fit_models",
    "fit_report",
    "initial_states",
    "load_experiment",
    "nominal_controller",
    "run_experiment",
    "safe_flags",
    "simulate_methods",
]
