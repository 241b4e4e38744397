"""Exact expectations over one Euler–Maruyama step by Gauss–Hermite quadrature.

``E h(x + F τ + b √τ ξ)``, ``ξ ~ N(0, I_d)``, with a tensor-product probabilists' Gauss–Hermite
rule: ``k`` nodes per noise dimension integrate polynomials of degree ≤ 2k − 1 exactly, so the
expectation is exact for quadratic (indeed any polynomial of low degree) h and converges
spectrally for smooth h.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch


def hermite_rule(d: int, k: int | None = None, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes ``(K, d)`` and weights ``(K,)`` (summing to 1) for the standard normal in R^d."""
    k = k or (24 if d <= 2 else 8 if d <= 4 else 4)
    z, w = np.polynomial.hermite_e.hermegauss(k)
    w = w / math.sqrt(2 * math.pi)
    nodes = np.array(list(itertools.product(z, repeat=d)))
    weights = np.prod(np.array(list(itertools.product(w, repeat=d))), axis=1)
    return torch.as_tensor(nodes, dtype=dtype), torch.as_tensor(weights, dtype=dtype)


def moments_after_step(
    system, x: torch.Tensor, u: torch.Tensor, tau: float, *, k: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and SD of ``h(X_τ)`` after one EM step: ``(B,)`` each."""
    nodes, weights = hermite_rule(system.d, k, x.dtype)
    xi = nodes.unsqueeze(0).expand(x.shape[0], -1, -1)
    nxt = system.sampler().step_draws(x, u, tau, xi)
    B, K, n = nxt.shape
    hv = system.barrier.value(nxt.reshape(B * K, n)).reshape(B, K)
    mean = (hv * weights).sum(-1)
    var = ((hv - mean.unsqueeze(-1)) ** 2 * weights).sum(-1)
    return mean, var.clamp(min=0).sqrt()
