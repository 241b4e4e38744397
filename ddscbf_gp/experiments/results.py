"""What one experiment run produced, whatever its kind (:class:`ExperimentRun`: its JSON summary, the GP
fit report) and the per-trajectory safe flags."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..data import Dataset
from ..montecarlo import RolloutResult
from ..provenance import plain, provenance
from ..stats import paired_difference
from ..systems import System
from .schema import Experiment


@dataclass
class ExperimentRun:
    """Everything one run produced, for every kind of experiment (one barrier or several, Algorithm-1
    data or logs, Δ- or Σ-mode): configs, data, models, per-method rollouts, timings and the JSON summary.

    ``dataset``, ``gp``, ``margin``, ``mlp``, ``drift``: the learning inputs and models of a single-h run
    (None for the CBF and SCBF alone). ``models``: per barrier and learned method the fitted Itô terms of
    a run with several barriers (and their ``"summary"``); ``filters``: the filter of each method, whose
    per-constraint diagnostics the summary reports for several barriers; ``logged``: what a trajectory-log
    run used (transitions, cells, skipped methods)."""

    experiment: Experiment
    system: System
    x0: torch.Tensor
    results: dict[str, RolloutResult]
    timings: dict[str, float]
    dataset: Dataset | None = None
    gp: object = None
    margin: object = None
    mlp: object = None
    drift: object = None  # the learned drift error (gp.drift = "learn"), learners/drift.py
    models: dict = field(default_factory=dict)
    filters: dict = field(default_factory=dict)
    logged: dict | None = None

    def __repr__(self) -> str:
        rates = ", ".join(f"{m}={100 * float(r.safe.mean()):.1f}%" for m, r in self.results.items())
        n = self.dataset.N if self.dataset is not None else 0
        return (
            f"ExperimentRun({self.experiment.name!r}, system={self.system.name!r}, N={n}, "
            f"K={self.x0.shape[0]}, safe: {rates})"
        )

    def summary(self) -> dict:
        """The JSON summary: per method its safe rate and paired differences; for several barriers also
        which barrier each unsafe trajectory hit first and the filter's per-constraint diagnostics."""
        return self._summary_barriers() if self.system.barriers else self._summary_single()

    def _summary_single(self) -> dict:
        exp = self.experiment
        ref = self.results.get("scbf")
        full = self.results.get("oracle")
        methods = {}
        for name, res in self.results.items():
            s = res.summary()
            if ref is None:
                s["diff_vs_scbf"] = None
            elif name == "scbf":
                s["diff_vs_scbf"] = [0.0, 0.0, 0.0]
            else:
                s["diff_vs_scbf"] = list(paired_difference(res.safe, ref.safe))
            if full is not None:  # the full oracle (knows the plant's drift): the reference of a mismatch run
                s["diff_vs_oracle"] = (
                    [0.0, 0.0, 0.0] if name == "oracle" else list(paired_difference(res.safe, full.safe))
                )
            s.pop("diff_vs_reference", None)
            methods[name] = s
        return {
            **summary_header(exp),
            "methods": methods,
            "paper": dict(exp.paper),
            "margin": self.margin.to_dict() if self.margin is not None else None,
            "gp": {
                "hyperparameters": getattr(self.gp, "hyperparameters", None),
                "fit_seconds": getattr(self.gp, "fit_seconds", None),
                "fit": fit_report(self.gp),
            },
            **({"drift": plain(self.drift.summary())} if self.drift is not None else {}),
            "seconds": float(sum(self.timings.values())),
            "timings": dict(self.timings),
            "config": exp.to_dict(),
            "provenance": provenance(),
            **({"logged": plain(self.logged)} if self.logged is not None else {}),
        }

    def _summary_barriers(self) -> dict:
        from ..barriers import first_violated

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
            if name in self.filters:
                s["filter"] = self.filters[name].stats_dict()
            methods[name] = s
        return {
            **summary_header(exp),
            "barriers": [s.to_dict() for s in specs],
            "methods": methods,
            "paper": dict(exp.paper),
            "models": dict(self.models.get("summary", {})),
            "seconds": float(sum(self.timings.values())),
            "timings": dict(self.timings),
            "config": exp.to_dict(),
            "provenance": provenance(),
            **({"logged": plain(self.logged)} if self.logged is not None else {}),
        }


def summary_header(exp) -> dict:
    """The first keys of every run summary (single- and multi-barrier): experiment, seed, noise, estimator, QP."""
    return {
        "experiment": exp.name,
        "seed": exp.seed,
        "noise_scale": exp.noise_scale,
        "estimator": exp.data.estimator,
        "qp": exp.filter.qp,
    }


def fit_report(model) -> dict | None:
    """``converged``, ``iterations``, ``failed_restarts``, ``optimizer`` and the MLL of a GP fit (None without a GP)."""
    info = getattr(model, "fit_info", None)
    if info is None:
        return None
    src = info.get("init_from_subset", info) if info.get("path") == "sparse" else info
    return {
        "optimizer": src.get("optimizer", info.get("optimizer")),
        "converged": src.get("converged"),
        "iterations": src.get("iterations"),
        "total_iterations": src.get("total_iterations"),
        "failed_restarts": src.get("failed_restarts"),
        "restarts": len(src.get("restarts", [])),
        "neg_mll_per_point": src.get("best_neg_mll"),
        "gpytorch_numerical_warnings": info.get("gpytorch_numerical_warnings"),
        "path": info.get("path"),
    }


def safe_flags(run: ExperimentRun) -> dict[str, np.ndarray]:
    return {m: r.safe for m, r in run.results.items()}
