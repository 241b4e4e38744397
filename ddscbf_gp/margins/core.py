"""The margin type: :class:`MarginKind`, :class:`Margin` (m(x) = offset + sd_coefficient · s(x)), the option
check every kind shares, and the grid helpers (input checks, fill distance, max ‖∇μ‖ over a grid).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..errors import ConfigError, ShapeError
from ..provenance import plain

__all__ = [
    "MarginKind",
    "Margin",
    "AUTO",
    "BAND_MAX_DIM",
    "check_margin_options",
    "resolve_margin_kind",
    "resolve_beta",
    "as_points",
    "as_vector",
    "fill_distance",
    "max_grad_norm",
]


#: the default margin setting: the ``band`` on systems of dimension ≤ :data:`BAND_MAX_DIM`, ``lederer-patched``
#: beyond (under the band's node cap a grid of C in n ≥ 4 has a handful of nodes per axis and its continuum term,
#: not the data, sets the margin; the patched Lederer bound is the tightest uniform margin with a continuum claim
#: there; docs/decisions.md); resolved by :func:`resolve_margin_kind` once n is known
AUTO = "auto"
BAND_MAX_DIM = 3


def resolve_margin_kind(kind, n: int | None):
    """``kind`` with :data:`AUTO` resolved for a state of dimension ``n`` (any other kind unchanged)."""
    if isinstance(kind, str) and kind == AUTO:
        if n is None:
            raise ConfigError("margin: 'auto' needs the state dimension; give the grid or the domain")
        return MarginKind.BAND.value if int(n) <= BAND_MAX_DIM else MarginKind.LEDERER_PATCHED.value
    return kind


class MarginKind(enum.Enum):
    PAPER = "paper"
    LEDERER = "lederer"
    LEDERER_PATCHED = "lederer-patched"
    BETA = "beta"
    NONE = "none"
    BAND = "band"


@dataclass(frozen=True, kw_only=True)
class Margin:
    """A margin m(x) = ``offset + sd_coefficient · s(x)`` (s the learner's posterior SD), or a per-cell table.

    ``global_value``: sup over the grid of C (Proposition 1's σ + ε). ``breakdown``: the components
    (see :func:`compute_margin`). ``heuristic``: True when no guarantee backs the value. ``table``: a
    :class:`~ddscbf_gp.margins.band.CellTable` (the ``band`` kind): then m(x) is looked up per cell,
    ``offset``/``sd_coefficient`` are NaN (they do not describe it): :meth:`at`, :meth:`pointwise` and
    :meth:`lookup_one` look it up instead of reading the two numbers.
    """

    kind: MarginKind
    global_value: float
    breakdown: dict
    heuristic: bool
    offset: float = 0.0
    sd_coefficient: float = 0.0
    model: object = field(default=None, repr=False, compare=False)
    table: object = field(default=None, repr=False, compare=False)

    @property
    def needs_sd(self) -> bool:
        """Whether m(x) reads the learner's posterior SD at x (``offset + coef·s(x)``); a table (``band``) or a
        constant does not, so a filter can compute the learner's mean alone."""
        return self.table is None and self.sd_coefficient != 0.0

    def lookup_one(self, xs) -> float:
        """m at one state given as n floats (a table margin's single-state path)."""
        return self.table.lookup_one(xs)

    def __repr__(self) -> str:
        tag = ", heuristic" if self.heuristic else ""
        if self.table is not None:
            b = self.breakdown
            return (
                f"Margin(kind={self.kind.value!r}, global={self.global_value:.4g}, c={b.get('c', float('nan')):.4g}, "
                f"cells={b.get('cells')}, claim={b.get('claim')!r}{tag})"
            )
        return (
            f"Margin(kind={self.kind.value!r}, global={self.global_value:.4g}, offset={self.offset:.4g}, "
            f"sd_coefficient={self.sd_coefficient:.4g}{tag})"
        )

    def pointwise(self, x: Tensor) -> Tensor:
        """m(x) ``(B,)`` at ``x (B, n)``; a constant for ``paper``/``none``, a table lookup for ``band``."""
        if not isinstance(x, Tensor) or x.ndim != 2:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ShapeError(f"x: got {shape}, expected (B, n)")
        n = getattr(self.model, "n", None)
        if n is not None and x.shape[1] != n:
            raise ShapeError(f"x: got shape {tuple(x.shape)}, expected (B, {n})")
        dt = x.dtype if x.is_floating_point() else torch.float64
        if self.table is not None:
            return self.table.lookup(x).to(dt)
        if self.sd_coefficient == 0.0:
            return torch.full((x.shape[0],), float(self.offset), dtype=dt, device=x.device)
        sd = self.model.predict(x).sd
        return (self.offset + self.sd_coefficient * sd).to(dt)

    def at(self, x: Tensor, pred) -> Tensor:
        """m(x) ``(B,)`` given the learner's prediction ``pred`` at ``x (B, n)`` (no second learner call):
        ``offset + sd_coefficient · pred.sd``, or the table's value for ``band``. Every margin type has it; the
        filters call it."""
        if self.table is not None:
            return self.table.lookup(x).to(pred.mean.dtype)
        if self.sd_coefficient == 0.0:
            return torch.full_like(pred.mean, float(self.offset))
        return self.offset + self.sd_coefficient * pred.sd

    def to_dict(self) -> dict:
        return {
            "kind": self.kind.value,
            "global_value": self.global_value,
            "heuristic": self.heuristic,
            "offset": None if self.table is not None else self.offset,
            "sd_coefficient": None if self.table is not None else self.sd_coefficient,
            "breakdown": plain(self.breakdown),
        }


def resolve_beta(beta: float | None, delta: float) -> float:
    """β of the ``beta`` margin: ``beta`` itself, or ``None`` → ``z_{1−δ} = Φ⁻¹(1 − δ)`` (1.645 at δ = 0.05).

    Why that default: the filter needs only a *lower* bound on Δ (it enforces the condition with Δ̂ − m), so
    under a Gaussian posterior ``Δ̂ − z_{1−δ}·s(x)`` is the one-sided (1 − δ) pointwise bound with the margin's
    own δ — the same δ as the ``lederer``/``paper`` bounds and as the Cramér–Rao floor of the margin-price
    study (:func:`ddscbf_gp.stats.relative_sd_floor`). A two-sided β = 2 (95.4 %) over-covers a one-sided
    requirement and costs safety (measured in ``docs/decisions.md``, "β = z_{1−δ}").
    """
    if beta is None:
        from statistics import NormalDist

        return NormalDist().inv_cdf(1.0 - float(delta))
    return float(beta)


def check_margin_options(
    kind, *, delta: float = 0.05, beta: float | None = None, epsilon: float = 0.0
) -> MarginKind | None:
    """Validate a margin's kind and numbers (before any fit); returns the :class:`MarginKind` (None for
    :data:`AUTO`, which needs the state dimension: :func:`resolve_margin_kind`)."""
    if isinstance(kind, str) and kind == AUTO:
        resolved = None
    else:
        try:
            resolved = MarginKind(kind) if not isinstance(kind, MarginKind) else kind
        except ValueError:
            raise ConfigError(
                f"kind: got {kind!r}, choose one of {[AUTO, *(k.value for k in MarginKind)]}"
            ) from None
    if not (isinstance(delta, (int, float)) and 0.0 < float(delta) < 1.0):
        raise ConfigError(f"delta: got {delta!r}, need 0 < delta < 1 (a failure probability)")
    if beta is not None and not (
        isinstance(beta, (int, float)) and float(beta) > 0.0 and math.isfinite(beta)
    ):
        raise ConfigError(f"beta: got {beta!r}, need a finite beta > 0 (or leave it unset: z_(1-delta))")
    if not (isinstance(epsilon, (int, float)) and float(epsilon) >= 0.0 and math.isfinite(epsilon)):
        raise ConfigError(f"epsilon: got {epsilon!r}, need a finite epsilon >= 0")
    return resolved


def as_points(t, n: int | None, name: str) -> Tensor:
    if t is None:
        raise ConfigError(f"{name}: required for this margin kind")
    t = torch.as_tensor(t).detach().to(torch.float64)
    if t.ndim != 2 or (n is not None and t.shape[1] != n) or t.shape[0] < 1:
        raise ShapeError(
            f"{name}: got shape {tuple(t.shape)}, expected (G, {n if n is not None else 'n'}) with G >= 1"
        )
    if not torch.isfinite(t).all():
        raise ConfigError(f"{name}: has non-finite entries")
    return t


def as_vector(t, N: int, name: str) -> Tensor:
    t = torch.as_tensor(t).detach().to(torch.float64)
    if t.ndim != 1 or t.shape[0] != N:
        raise ShapeError(f"{name}: got shape {tuple(t.shape)}, expected ({N},)")
    if not torch.isfinite(t).all():
        raise ConfigError(f"{name}: has non-finite entries")
    return t


def fill_distance(grid: Tensor, X: Tensor, *, chunk: int = 4096) -> float:
    """``max_g min_i ‖g − x_i‖`` over ``grid (G, n)`` and training points ``X (N, n)`` (chunked)."""
    best = 0.0
    for s in range(0, grid.shape[0], chunk):
        d = torch.cdist(grid[s : s + chunk], X, compute_mode="donot_use_mm_for_euclid_dist")
        best = max(best, float(d.min(dim=1).values.max()))
    return best


def max_grad_norm(model, grid: Tensor, *, chunk: int = 4096) -> float:
    """``max_g ‖∇μ(g)‖`` over ``grid (G, n)``, by autograd through ``model.mean``."""
    best = 0.0
    for s in range(0, grid.shape[0], chunk):
        x = grid[s : s + chunk].detach().to(torch.float64).clone().requires_grad_(True)
        with torch.enable_grad():
            mu = model.mean(x)
            (g,) = torch.autograd.grad(mu.sum(), x)
        best = max(best, float(g.norm(dim=1).max()))
    return best
