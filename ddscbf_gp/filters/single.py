"""Safety filters: the CBF / SCBF (oracle) / DDSCBF-NN / DDSCBF-GP constraints and the QP around a nominal controller.

Every filter solves, per state (batched),

    min ½(u − u_nom)ᵀR(u − u_nom)   s.t.   L_f h + L_g h u + Δ̂(x) − m(x) ≥ −α h(x)   (relaxed)
                                       or   L_f h + L_g h u + Δ̂(x) − m(x) ≥ ε          (strict, Prop. 1)
                                    and   u ∈ U,

i.e. one affine constraint ``a(x) + c(x)ᵀu ≥ 0`` with ``a = L_f h + Δ̂ − m + αh`` (or ``− ε``) and
``c = L_g h``. Methods differ only in Δ̂ and m:

- ``cbf``: Δ̂ = 0, m = 0 (the deterministic CBF);
- ``scbf``: Δ̂ = the true Δ from the system's oracle (the model's f) — with ``oracle`` the only places outside
  verification/ that read b;
- ``oracle``: the full oracle: Δ̂ = the true Δ + ∇h·(f_true − f) (it also knows the plant's drift);
- ``ddscbf-nn``: Δ̂ = the paper's MLP, m = 0 unless given;
- ``ddscbf-gp``: Δ̂ = GP mean, m = the GP margin (pointwise m(x) or its global sup σ); with a learned drift
  error (:mod:`ddscbf_gp.learners.drift`) Δ̂ also holds ∇h·d̂ and m the drift margin.

A QP that is not SOLVED never applies u_nom: the QP layer returns the most-safe input in U and
the fallback is counted (``Action.fallback``).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .._checks import Controller, checked, last_fallback
from ..errors import ConfigError, DomainError
from ..qp import QPResult, make_solver
from ..systems.base import System

__all__ = [
    "Action",
    "ConstraintTerms",
    "DeltaFn",
    "FilterConfig",
    "DEFAULT_METHODS",
    "METHODS",
    "Method",
    "Mode",
    "SafetyFilter",
    "learned_delta",
    "make_filter",
    "oracle_delta",
    "zero_delta",
]


@dataclass(frozen=True)
class Action:
    """A policy's output: inputs ``u (K, p)``, which states fell back to the most-safe input ``(K,)``, and
    where the nominal controller itself fell back (could not meet its own specification, e.g. a CLF-QP
    that is infeasible in U or has L_gV = 0) ``(K,)``."""

    u: torch.Tensor
    fallback: torch.Tensor | None = None
    nominal_fallback: torch.Tensor | None = None


@dataclass(frozen=True)
class ConstraintTerms:
    """The pieces of the filter constraint at ``B`` states, all ``(B,)`` except ``lg (B, p)``.

    ``h``: barrier value; ``lf``, ``lg``: Lie derivatives; ``delta``: Δ̂(x); ``margin``: m(x).
    """

    h: torch.Tensor
    lf: torch.Tensor
    lg: torch.Tensor
    delta: torch.Tensor
    margin: torch.Tensor


DeltaFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # x (B,n) -> (Δ̂ (B,), m (B,))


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
        "none"  # or "elastic": the always-feasible slack QP of the multi-barrier filter (filters/several.py)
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


class SafetyFilter:
    """The QP safety filter around ``nominal`` for one method; callable as a Monte-Carlo policy."""

    def __init__(
        self, system: System, nominal: Controller, delta_fn: DeltaFn, config: FilterConfig, *, name: str
    ) -> None:
        self.system = system
        self.nominal = checked(nominal, system.p, "nominal controller")
        self.delta_fn = delta_fn
        self.config = config
        self.name = name
        inputs = system.dynamics.inputs
        R = None if config.R is None else torch.as_tensor(config.R, dtype=torch.float64)
        self.solver = make_solver(config.qp, R=R, lo=inputs.low, hi=inputs.high)

    def terms(self, x: torch.Tensor) -> ConstraintTerms:
        """h, L_f h, L_g h, Δ̂ and m at ``x (B, n)`` (one learner call)."""
        dyn, bar = self.system.dynamics, self.system.barrier
        grad = bar.gradient(x)
        f, g = dyn.f(x), dyn.g(x)
        bad = ~(torch.isfinite(f).all(-1) & torch.isfinite(g).flatten(1).all(-1))
        if bool(bad.any()):
            first = [round(v, 6) for v in x[bad][0].tolist()]
            raise DomainError(
                f"f/g: the drift f(x), g(x) is NaN/inf at {int(bad.sum())} of {x.shape[0]} states of the "
                f"closed loop (first at x = {first}); the system's f and g must be finite on C"
            )
        lf, lg = bar.lie(f, g, grad)
        delta, margin = self.delta_fn(x)
        return ConstraintTerms(h=bar.value(x), lf=lf, lg=lg, delta=delta, margin=margin)

    def constraint_from(self, t: ConstraintTerms) -> tuple[torch.Tensor, torch.Tensor]:
        """``a (B, 1)``, ``c (B, 1, p)`` of the constraint ``a + cᵀu ≥ 0`` from its :class:`ConstraintTerms`."""
        if self.config.mode == Mode.RELAXED.value:
            a = t.lf + t.delta - t.margin + self.config.alpha * t.h
        else:
            a = t.lf + t.delta - t.margin - self.config.epsilon
        return a.unsqueeze(-1), t.lg.unsqueeze(1)

    def constraint(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``a (B, 1)``, ``c (B, 1, p)`` of the constraint ``a + cᵀu ≥ 0`` at ``x (B, n)``."""
        return self.constraint_from(self.terms(x))

    def solve(self, x: torch.Tensor, u_nom: torch.Tensor) -> tuple[QPResult, ConstraintTerms]:
        """The filter QP at ``x (B, n)`` around the given ``u_nom (B, p)`` (clipped to U first)."""
        t = self.terms(x)
        a, c = self.constraint_from(t)
        return self.solver.solve(self.system.dynamics.inputs.clip(u_nom), a, c), t

    def __call__(self, x: torch.Tensor) -> Action:
        res, _ = self.solve(x, self.nominal(x))
        return Action(u=res.u, fallback=res.fallback, nominal_fallback=last_fallback(self.nominal))


def oracle_delta(system: System) -> DeltaFn:
    """The true Δ (SCBF baseline). Reads the hidden diffusion: only the oracle baseline may call this."""
    if system.oracle is None:
        raise ConfigError(
            f"scbf: system {system.name} has no oracle (recorded data only); the SCBF baseline needs the true b"
        )
    oracle, barrier = system.oracle, system.barrier

    def fn(x):
        return oracle.delta(x, barrier), torch.zeros(x.shape[0], dtype=x.dtype)

    return fn


def full_oracle_delta(system: System) -> DeltaFn:
    """The true Δ plus the true drift error's effect ∇h·(f_true − f) (the full oracle baseline): :func:`oracle_delta`
    with the plant's drift."""
    base = oracle_delta(system)
    oracle, barrier = system.oracle, system.barrier

    def fn(x):
        delta, margin = base(x)
        return delta + oracle.drift_effect(x, barrier), margin

    return fn


def learned_delta(model, margin=None, *, scope: str = "pointwise", drift=None, barrier=None) -> DeltaFn:
    """Δ̂ = the learner's mean; m = ``margin.pointwise(x)`` or its global value (0 without a margin).

    ``drift``: a learned drift error (:class:`~ddscbf_gp.learners.drift.DriftModel`) for ``barrier``: Δ̂ gains
    ∇h·d̂ and m the drift margin (union bound, see there)."""
    if drift is not None and barrier is None:
        raise ConfigError("barrier: a learned drift needs the barrier whose gradient it enters through")
    if drift is not None and scope == "global":
        drift.global_value(barrier.gradient, barrier.name)

    def fn(x):
        pred = model.predict(x)
        mean = pred.mean.to(x.dtype)
        if margin is None:
            m = torch.zeros_like(mean)
        elif scope == "global":
            m = torch.full_like(mean, float(margin.global_value))
        else:  # the margin at x from the same prediction (one learner call per step)
            m = margin.at(x, pred).to(x.dtype)
        if drift is not None:
            eff, md = drift.terms(x, barrier.gradient(x), scope=scope, key=barrier.name)
            mean, m = mean + eff, m + md
        return mean, m

    return fn


def zero_delta(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    z = torch.zeros(x.shape[0], dtype=x.dtype)
    return z, z


def make_filter(
    method: str,
    system: System,
    nominal: Controller,
    config: FilterConfig = FilterConfig(),
    *,
    model=None,
    margin=None,
    drift=None,
) -> SafetyFilter:
    """The safety filter of ``method`` (``cbf``, ``scbf``, ``oracle``, ``ddscbf-nn``, ``ddscbf-gp``);
    ``drift``: a learned drift error for ``ddscbf-gp`` (:mod:`ddscbf_gp.learners.drift`)."""
    try:
        m = Method(method)
    except ValueError:
        raise ConfigError(f"method: got {method!r}, expected one of {', '.join(METHODS)}") from None
    if config.slack != "none":
        raise ConfigError(
            f"filter.slack: {config.slack!r} is for systems with several barriers (barriers=[...]); "
            "a single-barrier filter falls back fail-closed, use slack = 'none'"
        )
    if m is Method.CBF:
        fn = zero_delta
    elif m is Method.SCBF:
        fn = oracle_delta(system)
    elif m is Method.ORACLE:
        fn = full_oracle_delta(system)
    else:
        if model is None:
            raise ConfigError(f"{m.value}: needs a fitted model (model=...)")
        fn = learned_delta(
            model,
            margin,
            scope=config.margin_scope,
            drift=drift if m is Method.DDSCBF_GP else None,
            barrier=system.barrier,
        )
    return SafetyFilter(system, nominal, fn, config, name=m.value)
