"""The paper's margin (§III-B): σ = η + δ + 2θ (+ ε) — optimisation error, L1 estimation error, and the
Lipschitz constant times the fill distance of the training points over the grid of C.
"""

from __future__ import annotations

import math

import torch

from ..errors import ConfigError
from .core import Margin, MarginKind, as_points, as_vector, fill_distance, max_grad_norm
from .lederer import gp_lipschitz_delta

__all__ = ["paper_margin"]


def _is_gp(model) -> bool:
    from ..learners.gp import GPModel, SparseGPModel

    return isinstance(model, (GPModel, SparseGPModel))


def paper_margin(model, *, X, y, se, bias_bound, grid, domain, delta, epsilon, lipschitz_delta) -> Margin:
    n = getattr(model, "n", grid.shape[1])
    X = as_points(X, n, "X")
    N = X.shape[0]
    y = as_vector(_required(y, "y"), N, "y")
    se = as_vector(_required(se, "se"), N, "se")
    if (se < 0).any():
        raise ConfigError("se: standard errors must be >= 0")
    bias = (
        torch.zeros(N, dtype=torch.float64) if bias_bound is None else as_vector(bias_bound, N, "bias_bound")
    )
    if (bias < 0).any():
        raise ConfigError("bias_bound: must be >= 0 (a bound on |bias|)")
    eta = float((model.predict(X).mean.to(torch.float64) - y).abs().max())
    est = float((bias + math.sqrt(2.0 / math.pi) * se).max())
    h = fill_distance(grid, X)
    L_mu = max_grad_norm(model, grid)
    notes = [
        "L_mu is the max of ||grad mu|| over the grid (a numerical sup)",
        "fill_distance is measured over the grid of C, not the continuum",
    ]
    heuristic = False
    extra: dict = {}
    if lipschitz_delta is not None:
        L_delta, source = float(lipschitz_delta), "user"
    elif _is_gp(model):
        L_delta, extra = gp_lipschitz_delta(model, domain, delta)
        source = "lederer_thm3.2"
        notes.append(f"L_delta holds with probability >= 1 - {delta} (Lederer et al. 2019, Thm 3.2)")
    else:
        L_delta, source, heuristic = L_mu, "heuristic_max_grad_mu", True
        notes.append("heuristic: L_delta taken equal to max ||grad mu|| of the MLP; no guarantee")
    L = max(L_mu, L_delta)
    theta = L * h
    sigma = eta + est + 2.0 * theta
    total = sigma + epsilon
    breakdown = {
        "eta": eta,
        "delta": est,
        "theta": theta,
        "L": L,
        "L_mu": L_mu,
        "L_delta": L_delta,
        "L_delta_source": source,
        "fill_distance": h,
        "sigma": sigma,
        "epsilon": epsilon,
        "total": total,
        "confidence_delta": delta if source == "lederer_thm3.2" else None,
        "N": N,
        "grid_points": grid.shape[0],
        "notes": notes,
        **extra,
    }
    return Margin(
        kind=MarginKind.PAPER,
        global_value=total,
        breakdown=breakdown,
        heuristic=heuristic,
        offset=total,
        sd_coefficient=0.0,
        model=model,
    )


def _required(t, name):
    if t is None:
        raise ConfigError(f"{name}: required for the 'paper' margin")
    return t
