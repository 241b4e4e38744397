"""The safety filter: m ≥ 1 barriers of relative degree 1 or 2, one QP per state around a nominal input.

Per state (batched), with one affine constraint per barrier ``j = 1..m``,

    min ½(u − u_nom)ᵀR(u − u_nom)   s.t.   a_j(x) + c_j(x)ᵀu ≥ 0  (j = 1..m),   u ∈ U.

**Relative degree 1** (``L_g h_j ≠ 0``): ``a_j = L_f h_j + Δ̂_j − m_j + α_j h_j`` (relaxed) or
``a_j = L_f h_j + Δ̂_j − m_j − ε`` (strict, Proposition 1), ``c_j = L_g h_j``. With one barrier this is the
paper's filter and the ``exact`` backend solves it in closed form. Methods differ only in Δ̂ and m (their
:class:`~ddscbf_gp.filters.terms.BarrierTerms`): the CBF (0, 0), the oracle SCBF (the true Δ, 0), the full
oracle (also ∇h·(f_true − f)), DDSCBF-NN (the paper's MLP) and DDSCBF-GP (the GP mean and its margin, with a
learned drift error ∇h·d̂ and its margin where one is fitted).

**Relative degree 2** (``L_g h ≡ 0``): the stochastic high-order CBF of Sarkar, Ghose and Theodorou,
"High-relative degree stochastic control Lyapunov and barrier functions" (arXiv 2004.03856): with the
auxiliary function

    ψ(x) = L_f h(x) + Δ̂_h(x) + α₁ h(x)          (Δ̂_h = ½tr(Σ∇²h) minus its margin),

enforce ``Aψ = L_fψ + L_gψ u + ½tr(Σ∇²ψ) ≥ −α₂ ψ`` (minus the margin of the learned ``½tr(Σ∇²ψ)``),
i.e. ``a = L_fψ + Δ̂_ψ − m_ψ + α₂ψ``, ``c = L_gψ``. ∇ψ comes from autograd through ``∇h``, ``f`` and
Δ̂_h (through the learner's differentiable mean); for the oracle SCBF ``½tr(bbᵀ∇²ψ)`` is computed with
Hessian-vector products of ψ along the columns of b; for the CBF Σ ≡ 0; for a learner Δ̂_ψ is a second
model (a Δ model fitted for ψ̂ as a barrier, or the same Σ model's ``½tr(Σ̂∇²ψ̂)``). Only the relaxed form
is defined for degree 2.

What is guaranteed and when. ``Aψ ≥ −α₂ψ`` is a stochastic *zeroing* condition on ψ (here ψ̂, the ψ the
filter uses: ``ψ̂ = L_f h + Δ̂_h − m̄_h + α₁h``), and ψ̂ has its own diffusion ``∇ψ̂·b`` (it contains ``∇h·f``,
which depends on the velocities), so ψ̂ ≥ 0 for all t has probability → 0 over long horizons even when
``∇h·b = 0``; nothing almost-sure or pathwise is claimed (So, Clark and Fan, arXiv 2312.02430, show why
almost-sure claims for stochastic zeroing conditions fail).
What holds is a finite-horizon Kushner-type bound: where the true ``Aψ̂ ≥ −α₂ψ̂`` holds on a region D (the
states where the QP is solved, i.e. no fallback, and the learned ``Δ̂_ψ − m_ψ`` is below the true
``½tr(Σ∇²ψ̂)``), ``e^{α₂t}ψ̂(X_t)`` is a submartingale until X leaves D, and for ``λ_ψ ≥ sup_D ψ̂``

    P[ψ̂(X_t) ≥ 0 for all t ∈ [0, T] (until X leaves D)] ≥ (ψ̂(x₀)/λ_ψ)·e^{−α₂T};

with D the band ``{0 ≤ ψ̂ < λ_ψ}`` the same holds for any ``λ_ψ > ψ̂(x₀)``, the event then ending when ψ̂
first reaches λ_ψ.

On that event, if ``∇h·b = 0`` (h's value carries no diffusion: e.g. a position barrier of a system whose
noise enters only the velocities) h is C¹ along paths with ``dh = (L_f h + Δ_h) dt`` (``∇h·b ≡ 0`` does
not make ``Δ_h = ½tr(bbᵀ∇²h)`` vanish), and if the margin covers Δ_h (``Δ̂_h − m̄_h ≤ Δ_h`` along the
path), ``ψ̂ ≥ 0`` gives ``ḣ ≥ −α₁h``, hence h ≥ 0 on [0, T]. When ``∇h·b ≠ 0`` (noise in the positions, as
in the ``obstacles`` experiment) the ψ̂-bound still holds but h ≥ 0 does not follow from it; safety rates
are then measured by Monte Carlo. The bound is checked by ``verification/checks/degree2_bound.py``.
Noise-free (b = 0), both conditions are the deterministic HOCBF and forward invariance of
{h ≥ 0} ∩ {ψ ≥ 0} holds in continuous time (up to the Euler step).

Fail-closed as in :mod:`ddscbf_gp.qp`: a state whose QP is not SOLVED never gets u_nom but the input in U
that maximises the worst constraint (the max-min LP for m > 1); every fallback is counted
(``Action.fallback``), and per constraint the fallbacks where that constraint is still negative at the
applied input. ``FilterConfig(slack="elastic")`` solves the always-feasible slack QP instead (box hard,
``a_j + c_jᵀu + s_j ≥ 0``, ``s ≥ 0``, penalty ``ρ₁1ᵀs + ½|s|²``) and reports the slacks.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .._checks import Controller, checked, last_fallback
from ..barriers import Barrier
from ..errors import ConfigError, DomainError
from ..qp import ElasticPiqpSolver, QPResult, QPStatus, make_solver
from ..systems.base import System
from .config import METHODS, Action, FilterConfig, Method, Mode
from .terms import (
    BarrierTerms,
    DeltaFn,
    DiffFn,
    _full_oracle_terms,
    _grad_h,
    cbf_terms,
    full_oracle_delta,
    learned_delta,
    oracle_delta,
    oracle_terms,
    zero_delta,
)

__all__ = [
    "ConstraintValues",
    "FilterSolution",
    "SafetyFilter",
    "degree_problems",
    "degree_warning",
    "make_filter",
]

_SOLVED, _FAILED = QPStatus.SOLVED.code, QPStatus.FAILED.code


@dataclass(frozen=True)
class ConstraintValues:
    """The m constraints ``a + c u ≥ 0`` at a batch of states, with their parts.

    ``a (B, m)``, ``c (B, m, p)``; ``delta (B, m)`` and ``margin (B, m)`` the Itô term and margin in each
    constraint (of Aψ for a degree-2 barrier); ``h (B, m)`` the barrier values.
    """

    a: torch.Tensor
    c: torch.Tensor
    delta: torch.Tensor
    margin: torch.Tensor
    h: torch.Tensor


@dataclass(frozen=True)
class FilterSolution:
    """The filter's answer at ``B`` states: the applied ``u (B, p)``, ``fallback (B,)`` (the most-safe input was
    applied), the :class:`~ddscbf_gp.qp.QPStatus` ``code (B,)`` per state, the constraints ``values`` and their
    value ``constraint (B, m)`` at ``u``; ``slack (B, m)`` for the elastic QP (else None) and the backend's
    :class:`~ddscbf_gp.qp.QPResult` (None for the elastic QP)."""

    u: torch.Tensor
    fallback: torch.Tensor
    code: torch.Tensor
    values: ConstraintValues
    slack: torch.Tensor | None = None
    result: QPResult | None = None

    @property
    def constraint(self) -> torch.Tensor:
        """``a + c u`` at the applied input: ``(B, m)``."""
        v = self.values
        return v.a + (v.c @ self.u.unsqueeze(-1)).squeeze(-1)


def _as_terms(terms) -> tuple[BarrierTerms, ...]:
    """``terms`` as one :class:`BarrierTerms` per barrier: a pair function ``x -> (Δ̂, m)`` (one barrier of
    degree 1), a :class:`BarrierTerms`, or a sequence of either."""
    items = [terms] if callable(terms) or isinstance(terms, BarrierTerms) else list(terms)
    out = []
    for j, t in enumerate(items):
        if isinstance(t, BarrierTerms):
            out.append(t)
        elif callable(t):
            out.append(BarrierTerms(first=t))
        else:
            raise ConfigError(
                f"terms[{j}]: got {type(t).__name__}, expected a BarrierTerms or a function x -> (Δ̂, m)"
            )
    return tuple(out)


class SafetyFilter:
    """The QP safety filter of one method around ``nominal``, for the barriers of ``system``; callable as a
    Monte-Carlo policy.

    ``terms``: the Itô terms of each barrier (:class:`~ddscbf_gp.filters.terms.BarrierTerms`, e.g.
    :func:`~ddscbf_gp.filters.terms.cbf_terms`, :func:`~ddscbf_gp.filters.terms.oracle_terms`,
    :func:`~ddscbf_gp.filters.terms.learned_terms`, :func:`~ddscbf_gp.filters.terms.sigma_terms`), one per
    barrier; for one barrier of degree 1 a pair function ``x -> (Δ̂, m)`` is enough. ``barriers``: the
    barriers to enforce (default: ``system.barriers``, or the system's single h). ``check_degree`` warns for a
    degree-1 barrier whose ``L_g h`` vanishes on much of C (:func:`degree_warning`).

    Per-step diagnostics accumulate in :attr:`stats` over the states that are still in the system's C (h > 0 and
    x ∈ X), the states a rollout counts: ``steps``, ``fallback``, ``fallback_by_constraint (m,)`` (fallbacks
    where barrier j's constraint is negative at the applied input), and with the elastic QP,
    ``slack_active (m,)`` (steps with s_j > 1e-9) and ``slack_max (m,)``.
    """

    def __init__(
        self,
        system: System,
        nominal: Controller,
        terms,
        config: FilterConfig = FilterConfig(),
        *,
        name: str,
        barriers: Sequence[Barrier] | None = None,
        check_degree: bool = True,
    ) -> None:
        self.system = system
        self.nominal = checked(nominal, system.p, "nominal controller")
        self.config, self.name = config, name
        if barriers is None:
            barriers = system.barriers or (system.barrier,)
        self.barriers = tuple(barriers)
        self.terms = _as_terms(terms)
        if not self.barriers:
            raise ConfigError("barriers: got none; give at least one Barrier")
        if len(self.terms) != len(self.barriers):
            raise ConfigError(
                f"terms: got {len(self.terms)} for {len(self.barriers)} barriers; give one BarrierTerms per barrier"
            )
        for spec, t in zip(self.barriers, self.terms, strict=True):
            if spec.degree == 2 and (t.psi_delta is None or t.second is None):
                raise ConfigError(
                    f"terms: barrier {spec.name!r} has degree 2 but its terms lack psi_delta/second; learn Δ_ψ too"
                )
            if spec.degree == 2 and config.mode != Mode.RELAXED.value:
                raise ConfigError(
                    f"mode: barrier {spec.name!r} has degree 2, whose condition Aψ ≥ −α₂ψ is relaxed only; "
                    f"got {config.mode!r}, use mode = 'relaxed'"
                )
        self.elastic = config.slack == "elastic"
        inputs = system.dynamics.inputs
        R = None if config.R is None else torch.as_tensor(config.R, dtype=torch.float64)
        if self.elastic:
            self.solver = ElasticPiqpSolver(
                R=R, lo=inputs.low, hi=inputs.high, linear_weight=config.slack_weight
            )
        else:
            if config.qp == "exact" and self.m > 1:
                raise ConfigError(
                    f"qp: 'exact' solves one constraint, this filter has m = {self.m}; use qp = 'enum' or 'piqp'"
                )
            self.solver = make_solver(config.qp, R=R, lo=inputs.low, hi=inputs.high)
        self.warnings = degree_warning(system, self.barriers) if check_degree else []
        self.reset_stats()

    @property
    def m(self) -> int:
        """The number of constraints (barriers)."""
        return len(self.barriers)

    def reset_stats(self) -> None:
        z = lambda: torch.zeros(self.m, dtype=torch.long)  # noqa: E731
        self.stats = {
            "steps": 0,
            "fallback": 0,
            "fallback_by_constraint": z(),
            "slack_active": z(),
            "slack_max": torch.zeros(self.m, dtype=torch.float64),
        }

    def psi(self, spec: Barrier, terms: BarrierTerms) -> DiffFn:
        """The differentiable auxiliary ``ψ = ∇h·f + Δ̂_h + α₁h`` of a degree-2 barrier."""
        f = self.system.dynamics.f

        def psi(x):
            return (
                (_grad_h(spec, x, create_graph=True) * f(x)).sum(-1)
                + terms.psi_delta(x)
                + spec.alpha1 * spec.h(x)
            )

        return psi

    def evaluate(self, x: torch.Tensor) -> ConstraintValues:
        """The constraints at ``x (B, n)`` with the per-barrier Itô term, margin and barrier value.

        For a degree-2 barrier ``delta``/``margin`` are those of Aψ (Δ̂_ψ, m_ψ) and ``h`` is ψ̂'s own barrier h.
        """
        dyn, cfg = self.system.dynamics, self.config
        f, g = dyn.f(x), dyn.g(x)
        bad = ~(torch.isfinite(f).all(-1) & torch.isfinite(g).flatten(1).all(-1))
        if bool(bad.any()):
            first = [round(v, 6) for v in x[bad][0].tolist()]
            raise DomainError(
                f"f/g: the drift f(x), g(x) is NaN/inf at {int(bad.sum())} of {x.shape[0]} states of the "
                f"closed loop (first at x = {first}); the system's f and g must be finite on C"
            )
        B = x.shape[0]
        cols_a, cols_c, cols_d, cols_m, cols_h = [], [], [], [], []
        for spec, t in zip(self.barriers, self.terms, strict=True):
            if spec.degree == 1:
                lf, c = spec.lie(f, g, spec.gradient(x))
                delta, margin = t.first(x)
                hx = spec.value(x)
                if cfg.mode == Mode.RELAXED.value:
                    alpha = cfg.alpha if spec.alpha is None else spec.alpha
                    a = lf + delta - margin + alpha * hx
                else:
                    a = lf + delta - margin - cfg.epsilon
            else:
                psi = self.psi(spec, t)
                with torch.enable_grad():
                    xr = x.detach().clone().requires_grad_(True)
                    pv = psi(xr)
                    (gpsi,) = torch.autograd.grad(pv.sum(), xr)
                pv = pv.detach()
                delta, margin = t.second(x, psi)
                a = (gpsi * f).sum(-1) + delta - margin + spec.alpha2 * pv
                c = torch.einsum("bn,bnp->bp", gpsi, g)
                hx = spec.h(x)
            cols_a.append(a.detach())
            cols_c.append(c.detach())
            cols_d.append(torch.as_tensor(delta).detach().expand(B))
            cols_m.append(torch.as_tensor(margin).detach().expand(B))
            cols_h.append(hx.detach())
        return ConstraintValues(
            a=torch.stack(cols_a, -1),
            c=torch.stack(cols_c, 1),
            delta=torch.stack(cols_d, -1),
            margin=torch.stack(cols_m, -1),
            h=torch.stack(cols_h, -1),
        )

    def constraints(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``a (B, m)``, ``c (B, m, p)`` of the constraints ``a + c u ≥ 0`` at ``x (B, n)``."""
        ev = self.evaluate(x)
        return ev.a, ev.c

    def solve(self, x: torch.Tensor, u_nom: torch.Tensor) -> FilterSolution:
        """The filter QP at ``x (B, n)`` around the given ``u_nom (B, p)`` (clipped to U first)."""
        ev = self.evaluate(x)
        un = self.system.dynamics.inputs.clip(u_nom)
        if self.elastic:
            u, slack, fallback = self.solver.solve(un, ev.a, ev.c)
            code = torch.where(fallback, _FAILED, _SOLVED).to(torch.int8)
            return FilterSolution(u=u, fallback=fallback, code=code, values=ev, slack=slack)
        res = self.solver.solve(un, ev.a, ev.c)
        return FilterSolution(u=res.u, fallback=res.fallback, code=res.code, values=ev, result=res)

    def __call__(self, x: torch.Tensor) -> Action:
        sol = self.solve(x, self.nominal(x))
        u, fallback = sol.u, sol.fallback
        alive = (self.system.barrier.value(x) > 0) & self.system.dynamics.domain.contains(x)
        st = self.stats
        st["steps"] += int(alive.sum())
        fb = fallback & alive
        st["fallback"] += int(fb.sum())
        if bool(fb.any()):
            st["fallback_by_constraint"] += ((sol.constraint < 0) & fb.unsqueeze(-1)).sum(0)
        if sol.slack is not None:
            sa = sol.slack.masked_fill(~alive.unsqueeze(-1), 0.0)
            st["slack_active"] += (sa > 1e-9).sum(0)
            st["slack_max"] = torch.maximum(st["slack_max"], sa.amax(0).to(torch.float64).cpu())
        return Action(u=u, fallback=fallback, nominal_fallback=last_fallback(self.nominal))

    def stats_dict(self) -> dict:
        """JSON-ready per-constraint diagnostics (names in barrier order)."""
        st = self.stats
        names = [s.name for s in self.barriers]
        out = {
            "steps": st["steps"],
            "fallback": st["fallback"],
            "fallback_share": st["fallback"] / max(st["steps"], 1),
            "fallback_by_constraint": dict(zip(names, st["fallback_by_constraint"].tolist(), strict=True)),
        }
        if self.elastic:
            out["slack_active"] = dict(zip(names, st["slack_active"].tolist(), strict=True))
            out["slack_max"] = dict(zip(names, st["slack_max"].tolist(), strict=True))
        return out


def degree_warning(
    system: System, specs: Sequence[Barrier], *, points: int = 2000, share: float = 0.25, seed: int = 0
) -> list[str]:
    """Warn for each barrier declared degree 1 whose ``L_g h`` vanishes on more than ``share`` of C.

    ``L_g h ≈ 0`` means ``‖L_g h‖ ≤ 1e-9·(1 + ‖∇h‖·‖g‖_F)``, tested at ``points`` uniform states of C.
    Returns the warning messages (also issued with :func:`warnings.warn`).
    """
    msgs = degree_problems(system, specs, points=points, share=share, seed=seed)
    for msg in msgs:
        warnings.warn(msg, stacklevel=2)
    return msgs


def degree_problems(
    system: System, specs: Sequence[Barrier], *, points: int = 2000, share: float = 0.25, seed: int = 0
) -> list[str]:
    """The messages of :func:`degree_warning` without warning: one per degree-1 barrier whose ``L_g h``
    vanishes on more than ``share`` of C (the :class:`~ddscbf_gp.Shield` refuses such a system)."""
    x = system.barrier.sample(points, torch.Generator().manual_seed(seed))
    g = system.dynamics.g(x)
    msgs = []
    for spec in specs:
        if spec.degree != 1:
            continue
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            grad = _grad_h(spec, xr, create_graph=False).detach()
        lg = torch.einsum("bn,bnp->bp", grad, g)
        tiny = lg.norm(dim=-1) <= 1e-9 * (1 + grad.norm(dim=-1) * g.flatten(1).norm(dim=-1))
        frac = float(tiny.double().mean())
        if frac > share:
            msg = (
                f"barrier {spec.name!r}: declared relative degree 1 but L_g h ≈ 0 on {100 * frac:.0f}% of C; "
                "the constraint cannot act there — declare degree=2 (Barrier(..., degree=2))"
            )
            msgs.append(msg)
    return msgs


def make_filter(
    method: str,
    system: System,
    nominal: Controller,
    config: FilterConfig = FilterConfig(),
    *,
    model=None,
    margin=None,
    drift=None,
    learned: Sequence[BarrierTerms] | None = None,
    check_degree: bool = True,
) -> SafetyFilter:
    """The safety filter of ``method`` (``cbf``, ``scbf``, ``oracle``, ``ddscbf-nn``, ``ddscbf-gp``) on the
    barriers of ``system``.

    A system with one h: a learned method takes ``model`` (its Δ̂), ``margin`` and, for ``ddscbf-gp``, a learned
    ``drift`` error (:mod:`ddscbf_gp.learners.drift`). A system with ``barriers=[...]``: a learned method takes
    ``learned``, one :class:`~ddscbf_gp.filters.terms.BarrierTerms` per barrier
    (:func:`~ddscbf_gp.filters.terms.learned_terms`, :func:`~ddscbf_gp.filters.terms.sigma_terms`).
    """
    try:
        m = Method(method)
    except ValueError:
        raise ConfigError(f"method: got {method!r}, expected one of {', '.join(METHODS)}") from None
    learned_method = m in (Method.DDSCBF_NN, Method.DDSCBF_GP)
    terms: list | DeltaFn
    if system.barriers:
        if model is not None or margin is not None or drift is not None:
            raise ConfigError(
                f"{m.value}: system {system.name} has barriers=[...]; give learned=[BarrierTerms per barrier] "
                "(filters.learned_terms / filters.sigma_terms), not model/margin/drift"
            )
        if m is Method.CBF:
            terms = [cbf_terms(s) for s in system.barriers]
        elif m is Method.SCBF:
            terms = [oracle_terms(system, s) for s in system.barriers]
        elif m is Method.ORACLE:
            terms = [_full_oracle_terms(system, s) for s in system.barriers]
        else:
            if learned is None:
                raise ConfigError(
                    f"{m.value}: needs learned=[BarrierTerms per barrier] (see filters.learned_terms)"
                )
            terms = list(learned)
    else:
        if config.slack != "none":
            raise ConfigError(
                f"filter.slack: {config.slack!r} is for systems with several barriers (barriers=[...]); "
                "a single-barrier filter falls back fail-closed, use slack = 'none'"
            )
        if learned is not None:
            terms = list(learned)
        elif m is Method.CBF:
            terms = zero_delta
        elif m is Method.SCBF:
            terms = oracle_delta(system)
        elif m is Method.ORACLE:
            terms = full_oracle_delta(system)
        else:
            if model is None:
                raise ConfigError(f"{m.value}: needs a fitted model (model=...)")
            terms = learned_delta(
                model,
                margin,
                scope=config.margin_scope,
                drift=drift if m is Method.DDSCBF_GP else None,
                barrier=system.barrier,
            )
    if learned is not None and not learned_method:
        raise ConfigError(f"{m.value}: takes no learned terms; learned=... is for ddscbf-nn and ddscbf-gp")
    return SafetyFilter(system, nominal, terms, config, name=m.value, check_degree=check_degree)
