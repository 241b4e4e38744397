"""What one experiment run produced (:class:`ExperimentRun`: its JSON summary, the GP fit report) and the
per-trajectory safe flags."""

from __future__ import annotations

from dataclasses import dataclass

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
    """Everything one run produced: configs, data, models, per-method rollouts, timings and the JSON summary."""

    experiment: Experiment
    system: System
    dataset: Dataset | None
    gp: object
    margin: object
    mlp: object
    x0: torch.Tensor
    results: dict[str, RolloutResult]
    timings: dict[str, float]
    drift: object = None  # the learned drift error (gp.drift = "learn"), learners/drift.py

    def __repr__(self) -> str:
        rates = ", ".join(f"{m}={100 * float(r.safe.mean()):.1f}%" for m, r in self.results.items())
        return (
            f"ExperimentRun({self.experiment.name!r}, system={self.system.name!r}, N={self.dataset.N if self.dataset is not None else 0}, "
            f"K={self.x0.shape[0]}, safe: {rates})"
        )

    def summary(self) -> dict:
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
            **({"logged": plain(self.logged_info)} if getattr(self, "logged_info", None) is not None else {}),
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
