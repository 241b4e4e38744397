"""Learners of Δ(x) from noisy pointwise estimates: the heteroscedastic GP (exact or sparse,
:mod:`.gp`) and the paper's MLP baseline (:mod:`.mlp`).

All take plain tensors ``X (N, n)``, ``y (N,)`` (estimates of Δ) and ``se (N,)`` (their standard
errors), return a fitted model with ``predict(x) -> Prediction(mean (B,), sd (B,) | None)``,
a differentiable ``mean(x)``, and ``save(path)`` / ``load(path, data_hash=...)`` — the
:class:`~ddscbf_gp.learners.base.Learner` protocol (:mod:`.base` holds what every learner shares).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import ModelError
from .base import Learner, Prediction, data_hash
from .gp import GPFitConfig, GPModel, SparseGPModel, fit_gp
from .mlp import MLPModel, fit_mlp

__all__ = [
    "GPModel",
    "SparseGPModel",
    "MLPModel",
    "Prediction",
    "GPFitConfig",
    "fit_gp",
    "fit_mlp",
    "data_hash",
    "load_model",
    "Learner",
]

_BY_FORMAT = {
    "ddscbf_gp.GPModel": GPModel,
    "ddscbf_gp.SparseGPModel": SparseGPModel,
    "ddscbf_gp.MLPModel": MLPModel,
}


def load_model(path, *, data_hash: str | None) -> Learner:
    """Load any learner saved by ``save`` (dispatch on the file's ``format``); ``data_hash`` as in
    ``GPModel.load`` (``None`` skips the dataset check)."""
    p = Path(path)
    if not p.exists():
        raise ModelError(f"{p}: no such model file")
    try:
        d = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise ModelError(f"{p}: not a ddscbf-gp model file ({type(exc).__name__}: {exc})") from exc
    fmt = d.get("format") if isinstance(d, dict) else None
    if fmt not in _BY_FORMAT:
        raise ModelError(f"{p}: unknown model format {fmt!r}; expected one of {sorted(_BY_FORMAT)}")
    return _BY_FORMAT[fmt].load(p, data_hash=data_hash)
