"""Margins of a learned drift error (:mod:`ddscbf_gp.learners.drift`) and its bundle state.

Each learned coordinate d̂_i gets a margin of the experiment's kind at its share of δ (the union bound of the
drift module); :func:`drift_state`/:func:`drift_from_state` turn the model with its margins into plain
tensors and primitives and back (a :class:`~ddscbf_gp.learned.Learned` bundle stores them).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from .compute import compute_margin
from .serialise import margin_from_state, margin_state

__all__ = [
    "drift_estimates",
    "drift_from_state",
    "drift_margins",
    "drift_share",
    "drift_state",
    "fit_drift_with_margins",
]


def drift_share(delta: float, structure, n: int) -> float:
    """The confidence of each bound when the drift is learned: δ/(1 + k), k the coordinates of d that are
    tested (not declared zero) — Δ (or Σ) and each of them get one share (a union bound)."""
    from ..learners.drift import DriftConfig

    return float(delta) / (1 + len(DriftConfig(structure=structure).rows(n)))


def drift_estimates(source):
    """``(X (N, n), d̃ (N, n), se (N, n))`` from a :class:`~ddscbf_gp.data.Dataset` (per-point means of e/dt) or
    from the drift cells of a log (:func:`~ddscbf_gp.data.cells.drift_cells`: cell means, SE from the
    per-transition sample variance)."""
    from ..data import Dataset

    if isinstance(source, Dataset):
        d_mean, d_se = source.drift_estimate()
        return source.points, d_mean, d_se
    se = (source.empirical_var() / source.count.to(torch.float64).unsqueeze(-1)).sqrt()
    return source.x, source.mean, se


def fit_drift_with_margins(
    source,
    system,
    *,
    structure=None,
    dropped_bound: str = "gp",
    delta: float = 0.05,
    margin: str = "lederer",
    beta: float | None = None,
    kernel: str = "rbf",
    mean: str = "constant",
    restarts: int = 3,
    optimizer: str = "lbfgs",
    seed: int = 0,
    share: float | None = None,
):
    """The drift error of ``system`` learned from ``source`` (see :func:`drift_estimates`) with its margins:
    the keep/drop test and GPs of :func:`~ddscbf_gp.learners.drift.fit_drift` at δ's share
    (:func:`drift_share`; ``delta`` is the total), the margin kind ``margin`` over ``system.margin_grid(seed)``;
    ``dropped_bound``: how a dropped row is still bounded (:class:`~ddscbf_gp.learners.drift.DriftConfig`).
    ``seed`` is the root seed: the GPs' restarts and the band's draws use its named child ``drift-gp``.
    ``share``: each tested coordinate's δ when the caller splits δ itself (several barriers: one union bound
    over every barrier's models and the drift rows)."""
    from ..data import Dataset
    from ..learners.drift import DriftConfig, fit_drift, refine_on_cells
    from ..learners.gp import GPFitConfig
    from ..sde import named_seed

    cfg = DriftConfig(structure=structure, dropped_bound=dropped_bound)
    share = drift_share(delta, structure, system.n) if share is None else float(share)
    grid = system.margin_grid(seed=seed)
    child = named_seed(seed, "drift-gp")
    X, d_mean, d_se = drift_estimates(source)
    gp_config = GPFitConfig(kernel=kernel, mean=mean, restarts=restarts, seed=child, optimizer=optimizer)
    model = fit_drift(
        X,
        d_mean,
        d_se,
        config=cfg,
        gp_config=gp_config,
        grid=grid,
        grad_sup=system.barrier.gradient(grid).abs().amax(0),
        delta=share,
        cells=None if isinstance(source, Dataset) else source,
    )
    if not isinstance(
        source, Dataset
    ):  # log cells: the centroid correction and residual noise (a second pass)
        model = refine_on_cells(model, source, gp_config)
    return drift_margins(model, margin, domain=system.dynamics.domain, delta=share, beta=beta, seed=child)


def drift_margins(model, kind: str, *, domain, delta: float, beta: float | None = None, seed: int = 0):
    """Compute the margin of every learned or GP-bounded coordinate of ``model`` in place (over ``model.grid``);
    returns it."""
    for i, gp in {**model.models, **model.bounds}.items():
        X, y, se = model.data[i]
        model.margins[i] = compute_margin(
            kind, gp, X=X, y=y, se=se, grid=model.grid, domain=domain, delta=delta, beta=beta, seed=seed
        )
    return model


def drift_state(model) -> dict:
    """Plain tensors and primitives of a :class:`~ddscbf_gp.learners.drift.DriftModel` with its margins."""

    def states(gps: dict) -> dict:
        out = {}
        with tempfile.TemporaryDirectory() as tmp:
            for i, gp in gps.items():
                f = Path(tmp) / f"d{i}.pt"
                gp.save(f)
                out[str(i)] = torch.load(f, map_location="cpu", weights_only=True)
        return out

    return {
        "n": model.n,
        "models": states(model.models),
        "bounds": states(model.bounds),
        "margins": {str(i): margin_state(m) for i, m in model.margins.items()},
        "dropped": {str(i): float(u) for i, u in model.dropped.items()},
        "tests": {str(i): dict(t) for i, t in model.tests.items()},
        "grid": model.grid,
    }


def drift_from_state(d: dict):
    """The inverse of :func:`drift_state`."""
    from ..learners import load_model
    from ..learners.drift import DriftModel

    def gps(states: dict) -> dict:
        out = {}
        with tempfile.TemporaryDirectory() as tmp:
            for k, st in states.items():
                f = Path(tmp) / f"d{k}.pt"
                torch.save(st, f)
                out[int(k)] = load_model(f, data_hash=None)
        return out

    models, bounds = gps(d["models"]), gps(d.get("bounds", {}))
    every = {**models, **bounds}
    margins = {int(k): margin_from_state(st, every[int(k)]) for k, st in d["margins"].items()}
    return DriftModel(
        int(d["n"]),
        models,
        margins,
        {int(k): float(u) for k, u in d["dropped"].items()},
        {int(k): dict(t) for k, t in d["tests"].items()},
        d["grid"],
        bounds=bounds,
    )
