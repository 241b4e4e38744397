"""Estimators of Δ(x) = ½ tr(b bᵀ ∇²h) from one-step transitions (DESIGN.md §3).

Each estimator is a per-transition term whose mean over the n draws from a point is the
estimate and whose sample SD / √n is its standard error. Only the per-point sums and sums of
squares of each term are kept (the sufficient statistics), so a dataset can be re-estimated
with another estimator without re-sampling.

- ``paper`` (eq. E:est_Ah):  y = (h(x') − h(x))/dt − L_f h − L_g h u.  Bias ½ Fᵀ∇²h F dt (+ O(dt²)).
- ``drift_shifted``:         y = (h(x') − h(x + F dt))/dt.             Exactly unbiased for quadratic h.
- ``quadratic_variation``:   y = ½ eᵀ ∇²h(x) e / dt,  e = x' − x − F dt.  Unbiased under Euler–Maruyama for any h;
                             it drops the martingale term ∇h·b dW, hence an SE ~100× smaller.
"""

from __future__ import annotations

import enum
import math

import torch

from .errors import ConfigError
from .systems.base import System


class Estimator(enum.StrEnum):
    PAPER = "paper"
    DRIFT_SHIFTED = "drift_shifted"
    QUADRATIC_VARIATION = "quadratic_variation"

    @classmethod
    def parse(cls, name: str | Estimator) -> Estimator:
        try:
            return cls(name if isinstance(name, str) else name.value)
        except ValueError:
            raise ConfigError(
                f"estimator: got {name!r}, expected one of {', '.join(e.value for e in cls)}"
            ) from None


ESTIMATORS = tuple(e.value for e in Estimator)


def point_terms(system: System, x: torch.Tensor, u: torch.Tensor, dt: float) -> dict[str, torch.Tensor]:
    """Per-start-point quantities: ``h``, ``h_shift = h(x + F dt)``, ``lie = L_f h + L_g h u``, ``F``,
    ``hess`` and the paper estimator's leading bias ``½ Fᵀ∇²h F dt``; shapes ``(B,)``, ``(B, n)``, ``(B, n, n)``."""
    ev = system.barrier.evaluate(x)
    dyn = system.dynamics
    fx, gx = dyn.f(x), dyn.g(x)
    lf, lg = system.barrier.lie(fx, gx, ev.grad)
    F = fx + torch.einsum("bnp,bp->bn", gx, u)
    return {
        "h": ev.value,
        "h_shift": system.barrier.value(x + F * dt),
        "lie": lf + (lg * u).sum(-1),
        "F": F,
        "hess": ev.hess,
        "bias_paper": 0.5 * torch.einsum("bn,bnm,bm->b", F, ev.hess, F) * dt,
    }


def draw_terms(
    system: System, pt: dict[str, torch.Tensor], x: torch.Tensor, x_next: torch.Tensor, dt: float
) -> dict[str, torch.Tensor]:
    """Per-draw terms of every estimator for ``x (B, n)`` and draws ``x_next (B, m, n)`` → ``(B, m)`` each."""
    a, q = raw_terms(system, pt, x, x_next, dt)
    return {
        "paper": a / dt - pt["lie"].unsqueeze(1),
        "drift_shifted": (a - (pt["h_shift"] - pt["h"]).unsqueeze(1)) / dt,
        "quadratic_variation": q,
    }


def raw_terms(
    system: System,
    pt: dict[str, torch.Tensor],
    x: torch.Tensor,
    x_next: torch.Tensor,
    dt: float,
    e: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two raw per-draw quantities ``a = h(x') − h(x)`` and ``q = ½ eᵀ∇²h e / dt``: ``(B, m)`` each.

    ``e = x' − x − F dt (B, m, n)`` is recomputed from ``x_next`` unless given.
    """
    B, m, n = x_next.shape
    a = system.barrier.value(x_next.reshape(B * m, n)).reshape(B, m).sub_(pt["h"].unsqueeze(1))
    if e is None:
        e = x_next - (x + pt["F"] * dt).unsqueeze(1)
    q = torch.einsum("bmn,bnk,bmk->bm", e, pt["hess"], e) * (0.5 / dt)
    return a, q


def stats_from_raw(
    pt: dict[str, torch.Tensor], raw: torch.Tensor, count: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-estimator sums and sums of squares ``(N, E)`` from the raw sums ``raw (N, 4) = [Σa, Σa², Σq, Σq²]``.

    Every estimator's term is an affine map of a raw quantity (paper: a/dt − lie, drift-shifted:
    a/dt − (h_shift − h)/dt, QV: q), so its sums follow exactly from the raw ones.
    """
    c = count.to(raw.dtype)
    sa, saa, sq, sqq = raw.unbind(-1)
    sums, sumsq = [], []
    for shift in (pt["lie"], (pt["h_shift"] - pt["h"]) / dt):
        sums.append(sa / dt - c * shift)
        sumsq.append(saa / dt**2 - 2 * shift * sa / dt + c * shift**2)
    sums.append(sq)
    sumsq.append(sqq)
    return torch.stack(sums, -1), torch.stack(sumsq, -1)


def estimate(
    sums: torch.Tensor, sumsq: torch.Tensor, count: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard error (sample SD with ddof=1, over √count) from per-point sums: ``(N,)`` each."""
    count = count.to(sums.dtype)
    mean = sums / count
    var = torch.clamp((sumsq - sums * mean) / torch.clamp(count - 1, min=1), min=0.0)
    return mean, torch.sqrt(var / count)


def paper_se_theory(grad: torch.Tensor, b: torch.Tensor, draws: int, dt: float) -> torch.Tensor:
    """Leading-order SE of the paper estimator, ``|bᵀ∇h| / √(n dt)``: ``(B,)`` (verification/tests only)."""
    return torch.linalg.norm(torch.einsum("bn,bnd->bd", grad, b), dim=-1) / math.sqrt(draws * dt)
