"""What a filter is asked to do: the methods, the enforced condition and the QP settings (:class:`FilterConfig`),
and a policy's output (:class:`Action`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch

from ..errors import ConfigError

__all__ = ["Action", "DEFAULT_METHODS", "FilterConfig", "METHODS", "Method", "Mode"]


@dataclass(frozen=True)
class Action:
    """A policy's output: inputs ``u (K, p)``, which states fell back to the most-safe input ``(K,)``, and
    where the nominal controller itself fell back (could not meet its own specification, e.g. a CLF-QP
    that is infeasible in U or has L_gV = 0) ``(K,)``."""

    u: torch.Tensor
    fallback: torch.Tensor | None = None
    nominal_fallback: torch.Tensor | None = None


class Method(enum.StrEnum):
    CBF = "cbf"
    SCBF = "scbf"
    DDSCBF_NN = "ddscbf-nn"
    DDSCBF_GP = "ddscbf-gp"
    ORACLE = "oracle"


METHODS = tuple(m.value for m in Method)
#: the methods an experiment runs unless it names them (``oracle`` equals ``scbf`` when the model's f is right)
DEFAULT_METHODS = ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp")


class Mode(enum.StrEnum):
    RELAXED = "relaxed"
    STRICT = "strict"


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    """``mode`` relaxed (``≥ −αh``) or strict (``≥ ε``); ``qp`` backend; ``R (p, p)`` weight (identity if None)."""

    mode: str = Mode.RELAXED.value  # relaxed (Âh ≥ −α h) | strict (Âh ≥ ε, Proposition 1)
    alpha: float = 0.1  # the class-K gain α of the relaxed condition
    epsilon: float = 0.0  # the strict condition's ε
    qp: str = "exact"  # exact | piqp | cvxpy | enum
    margin_scope: str = "pointwise"  # or "global" (the sup over C, Proposition 1's constant)
    R: tuple | None = None  # the QP's input weight (p × p; unset: identity)
    slack: str = (
        "none"  # or "elastic": the always-feasible slack QP (several barriers; filters/safety_filter.py)
    )
    slack_weight: float = 1e4  # ρ₁ of the elastic penalty ρ₁1ᵀs + ½|s|² (above the largest multiplier)

    def __post_init__(self) -> None:
        try:
            Mode(self.mode)
        except ValueError:
            raise ConfigError(f"mode: got {self.mode!r}, expected 'relaxed' or 'strict'") from None
        if not self.alpha > 0:
            raise ConfigError(f"alpha: got {self.alpha}, the class-K gain α must be > 0 (e.g. alpha=0.1)")
        if self.epsilon < 0:
            raise ConfigError(f"epsilon: got {self.epsilon}, must be ≥ 0")
        if self.qp not in ("exact", "piqp", "cvxpy", "enum"):
            raise ConfigError(f"qp: got {self.qp!r}, expected 'exact', 'piqp', 'cvxpy' or 'enum'")
        if self.margin_scope not in ("pointwise", "global"):
            raise ConfigError(f"margin_scope: got {self.margin_scope!r}, expected 'pointwise' or 'global'")
        if self.slack not in ("none", "elastic"):
            raise ConfigError(f"filter.slack: got {self.slack!r}, expected 'none' or 'elastic'")
        w = self.slack_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w > 0):
            raise ConfigError(
                f"filter.slack_weight: got {w!r}, the slack penalty must be a finite number > 0"
            )

    def to_dict(self) -> dict:
        keys = ("mode", "alpha", "epsilon", "qp", "margin_scope", "R", "slack", "slack_weight")
        return {k: getattr(self, k) for k in keys}
