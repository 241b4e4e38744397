"""The margins without a learning-error bound: ``beta`` (β·s(x) + ε, a heuristic with no guarantee) and
``none`` (ε alone)."""

from __future__ import annotations

from torch import Tensor

from ..errors import ModelError
from .core import Margin, MarginKind

__all__ = ["beta_margin", "none_margin"]


def none_margin(model, *, epsilon: float) -> Margin:
    """m(x) = ε: no learning-error margin."""
    return Margin(
        kind=MarginKind.NONE,
        global_value=epsilon,
        heuristic=False,
        offset=epsilon,
        sd_coefficient=0.0,
        breakdown={"epsilon": epsilon, "total": epsilon, "note": "no learning-error margin"},
        model=model,
    )


def beta_margin(model, *, grid: Tensor, beta: float, epsilon: float) -> Margin:
    """m(x) = β·s(x) + ε, its sup over ``grid (G, n)`` of C; :class:`ModelError` for a learner without s(x)."""
    sd = model.predict(grid).sd
    if sd is None:
        raise ModelError(
            f"beta margin: the {type(model).__name__} has no uncertainty (sd=None); use kind='paper' or 'none'"
        )
    sd_max = float(sd.max())
    return Margin(
        kind=MarginKind.BETA,
        global_value=beta * sd_max + epsilon,
        heuristic=True,
        offset=epsilon,
        sd_coefficient=beta,
        breakdown={
            "beta": beta,
            "sd_max": sd_max,
            "epsilon": epsilon,
            "total": beta * sd_max + epsilon,
            "note": "heuristic, no guarantee: beta * s(x)",
        },
        model=model,
    )
