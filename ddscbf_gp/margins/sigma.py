r"""The Σ-model margin: a uniform bound on |Δ_h − Δ̂_h| for Δ̂_h = ½ tr(Σ̂ ∇²h) of a Σ model (DESIGN.md §7).

Per learned entry of Σ the Lederer et al. (2019) Thm 3.1 bound at δ/E (a union bound over the E learned
entries; each entry's own δ is split again between Thm 3.1 and its Lipschitz constant), combined as
``|Δ_h − Δ̂_h| ≤ ½ Σ_kl |∇²h_kl(x)| m_kl(x)``; structural zeros contribute 0. ``beta``: β·sd(Δ̂_h), a
heuristic. The model (:class:`ddscbf_gp.learners.sigma.SigmaDelta`) lives with the learners; everything
about its margin lives here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..errors import ModelError, ShapeError
from ..provenance import plain
from .core import MarginKind, resolve_beta

if TYPE_CHECKING:
    from ..learners.sigma import SigmaDelta

__all__ = ["SigmaMargin", "sigma_margin"]


@dataclass(frozen=True, kw_only=True)
class SigmaMargin:
    """m(x) for Δ̂_h of a Σ model: ``Σ_e |w_e(x)| (offset_e + coef_e s_e(x)) + ε`` (uniform) or ``β·sd(Δ̂_h) + ε``.

    Has the interface of :class:`ddscbf_gp.margins.Margin` (``kind``, ``global_value``, ``breakdown``,
    ``heuristic``, ``pointwise``, ``at``, ``to_dict``).
    """

    kind: object
    global_value: float
    breakdown: dict
    heuristic: bool
    model: SigmaDelta = field(repr=False, compare=False)
    offsets: tuple = ()
    coefs: tuple = ()
    beta: float | None = None
    epsilon: float = 0.0
    offset: float = 0.0
    sd_coefficient: float = float("nan")

    def pointwise(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[1] != self.model.n:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ShapeError(f"x: got {shape}, expected (B, {self.model.n})")
        w, _, sd = self.model.entry_prediction(x)
        if self.beta is not None:
            m = self.beta * ((w * sd) ** 2).sum(-1).sqrt()
        else:
            off = torch.tensor(self.offsets, dtype=torch.float64)
            co = torch.tensor(self.coefs, dtype=torch.float64)
            m = (w.abs() * (off + co * sd)).sum(-1)
        return (m + self.epsilon).to(x.dtype if x.is_floating_point() else torch.float64)

    @property
    def needs_sd(self) -> bool:
        """True: m(x) reads the entries' posterior SDs (see :attr:`ddscbf_gp.margins.Margin.needs_sd`)."""
        return True

    def at(self, x: Tensor, pred) -> Tensor:
        """m(x) ``(B,)`` at ``x (B, n)``: from the entries' prediction (cached by the model for this ``x``)."""
        return self.pointwise(x)

    def to_dict(self) -> dict:
        return {
            "kind": getattr(self.kind, "value", self.kind),
            "global_value": self.global_value,
            "heuristic": self.heuristic,
            "offset": None,
            "sd_coefficient": None,
            "breakdown": plain(self.breakdown),
        }


def sigma_margin(
    kind,
    model: SigmaDelta,
    *,
    grid: Tensor,
    domain,
    delta: float = 0.05,
    beta: float | None = None,
    epsilon: float = 0.0,
    compute_margin,
):
    """The margin of Δ̂_h from a Σ model (called by :func:`ddscbf_gp.margins.compute_margin`, which passes
    itself as ``compute_margin``: the per-entry bound, so that this module imports nothing above it).

    ``lederer``: per learned entry the Lederer et al. Thm 3.1 bound at δ/E (union bound over the
    E learned entries; each entry's own δ is split again between Thm 3.1 and its Lipschitz
    constant), combined as ½ Σ_kl |∇²h_kl| m_kl(x); structural zeros contribute 0.
    ``beta``: β·sd(Δ̂_h) (heuristic; ``beta=None``: z_{1−δ}, :func:`.core.resolve_beta`). ``none``: ε.
    """
    beta = resolve_beta(beta, delta)
    kind = MarginKind(kind) if not isinstance(kind, MarginKind) else kind
    sig = model.sigma
    if kind is MarginKind.NONE:
        return compute_margin(kind, model, grid=grid, domain=domain, epsilon=epsilon)
    if kind is MarginKind.PAPER:
        raise ModelError(
            "paper margin: not defined for a Σ model (it bounds one Δ fit); use kind='lederer', 'beta' or 'none'"
        )
    grid = torch.as_tensor(grid, dtype=torch.float64)
    E = len(sig.entries)
    if kind is MarginKind.BETA:
        mm = SigmaMargin(
            kind=kind,
            global_value=0.0,
            breakdown={},
            heuristic=True,
            model=model,
            beta=float(beta),
            epsilon=epsilon,
        )
        g = float(mm.pointwise(grid).max())
        return SigmaMargin(
            kind=kind,
            global_value=g,
            heuristic=True,
            model=model,
            beta=float(beta),
            epsilon=epsilon,
            breakdown={
                "beta": beta,
                "epsilon": epsilon,
                "total": g,
                "note": "heuristic, no guarantee: beta * sd(Delta_h)",
            },
        )
    learned = sig.learned
    d_e = delta / max(1, len(learned))
    offsets, coefs, per = [0.0] * E, [0.0] * E, {}
    for i in learned:
        mi = compute_margin(
            kind, sig.models[i], grid=grid, domain=domain, delta=d_e
        )  # lederer or lederer-patched
        offsets[i], coefs[i] = float(mi.offset), float(mi.sd_coefficient)
        per[str(tuple(sig.entries[i]))] = {
            "offset": offsets[i],
            "sqrt_beta": coefs[i],
            "global": mi.global_value,
            "tau": mi.breakdown["tau"],
            "gamma": mi.breakdown["gamma"],
            "cell_bias": mi.breakdown.get("cell_bias", 0.0),
        }
    mm = SigmaMargin(
        kind=kind,
        global_value=0.0,
        breakdown={},
        heuristic=False,
        model=model,
        offsets=tuple(offsets),
        coefs=tuple(coefs),
        epsilon=epsilon,
    )
    g = float(mm.pointwise(grid).max())
    breakdown = {
        "entries": per,
        "delta": delta,
        "delta_per_entry": d_e,
        "learned_entries": len(learned),
        "structural_zero_entries": [list(sig.entries[i]) for i in range(E) if i not in learned],
        "combination": "1/2 sum_kl |d2h_kl(x)| m_kl(x) (union bound over entries)",
        "epsilon": epsilon,
        "total": g,
        "sd_max": float(model.predict(grid).sd.max()),
    }
    return SigmaMargin(
        kind=kind,
        global_value=g,
        breakdown=breakdown,
        heuristic=False,
        model=model,
        offsets=tuple(offsets),
        coefs=tuple(coefs),
        epsilon=epsilon,
    )
