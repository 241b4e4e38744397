"""The m-constraint safety filter: several barriers, relative degree one and two, one QP per state.

Per state (batched), with one affine constraint per barrier ``j = 1..m``,

    min ½(u − u_nom)ᵀR(u − u_nom)   s.t.   a_j(x) + c_j(x)ᵀu ≥ 0  (j = 1..m),   u ∈ U.

**Relative degree 1** (``L_g h_j ≠ 0``): ``a_j = L_f h_j + Δ̂_j − m_j + α_j h_j``, ``c_j = L_g h_j`` — the
single-barrier constraint of :mod:`ddscbf_gp.filters`, one per barrier, each with its own Δ̂_j and
margin m_j(x).

**Relative degree 2** (``L_g h ≡ 0``): the stochastic high-order CBF of Sarkar, Ghose and Theodorou,
"High-relative degree stochastic control Lyapunov and barrier functions" (arXiv 2004.03856): with the
auxiliary function

    ψ(x) = L_f h(x) + Δ̂_h(x) + α₁ h(x)          (Δ̂_h = ½tr(Σ∇²h) minus its margin),

enforce ``Aψ = L_fψ + L_gψ u + ½tr(Σ∇²ψ) ≥ −α₂ ψ`` (minus the margin of the learned ``½tr(Σ∇²ψ)``),
i.e. ``a = L_fψ + Δ̂_ψ − m_ψ + α₂ψ``, ``c = L_gψ``. ∇ψ comes from autograd through ``∇h``, ``f`` and
Δ̂_h (through the learner's differentiable mean); for the oracle SCBF ``½tr(bbᵀ∇²ψ)`` is computed with
Hessian-vector products of ψ along the columns of b; for the CBF Σ ≡ 0; for a learner Δ̂_ψ is a second
model fitted on quadratic-variation estimates for the (known, learned) function ψ as a barrier.

What is guaranteed and when. ``Aψ ≥ −α₂ψ`` is a stochastic *zeroing* condition on ψ (here ψ̂, the ψ the
filter uses: ``ψ̂ = L_f h + Δ̂_h − m̄_h + α₁h``), and ψ̂ has its own diffusion ``∇ψ̂·b`` (it contains ``∇h·f``,
which depends on the velocities), so ψ̂ ≥ 0 for all t has probability → 0 over long horizons even when
``∇h·b = 0``; nothing almost-sure or pathwise is claimed (So, Clark and Fan, arXiv 2312.02430, show why almost-sure
claims for stochastic zeroing conditions fail).
What holds is a finite-horizon Kushner-type bound: where the true ``Aψ̂ ≥ −α₂ψ̂`` holds on a region D (the
states where the QP is solved, i.e. no fallback, and the learned ``Δ̂_ψ − m_ψ`` is below the true
``½tr(Σ∇²ψ̂)``), ``e^{α₂t}ψ̂(X_t)`` is a submartingale until X leaves D, and for ``λ_ψ ≥ sup_D ψ̂``

    P[ψ̂(X_t) ≥ 0 for all t ∈ [0, T] (until X leaves D)] ≥ (ψ̂(x₀)/λ_ψ)·e^{−α₂T}.

On that event, if ``∇h·b = 0`` (h's value carries no diffusion: e.g. a position barrier of a system whose
noise enters only the velocities) h is C¹ along paths with ``dh = (L_f h + Δ_h) dt`` (``∇h·b ≡ 0`` does
not make ``Δ_h = ½tr(bbᵀ∇²h)`` vanish), and if the margin covers Δ_h (``Δ̂_h − m̄_h ≤ Δ_h`` along the
path), ``ψ̂ ≥ 0`` gives ``ḣ ≥ −α₁h``, hence h ≥ 0 on [0, T]. When ``∇h·b ≠ 0`` (noise in the positions, as
in the ``obstacles`` experiment) the ψ̂-bound still holds but h ≥ 0 does not follow from it; safety rates
are then measured by Monte Carlo. The bound is checked by ``verification/checks/degree2_bound.py``.
Noise-free (b = 0), both conditions are the deterministic HOCBF and forward invariance of
{h ≥ 0} ∩ {ψ ≥ 0} holds in continuous time (up to the Euler step).

Fail-closed as in :mod:`ddscbf_gp.qp`: a state whose QP is not SOLVED gets the input in U that maximises
the worst constraint (the max-min LP for m > 1); every fallback is counted, and per constraint the
fallbacks where that constraint is still negative at the applied input. ``elastic=True`` solves the
always-feasible slack QP instead (box hard, ``a_j + c_jᵀu + s_j ≥ 0``, ``s ≥ 0``, penalty ``ρ₁1ᵀs + ½ρ₂|s|²``)
and reports the slacks.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import piqp
import torch

from .controllers import Controller, checked
from .errors import ConfigError
from .filters import FilterConfig, Mode
from .montecarlo import Action
from .multibarrier import BarrierSpec
from .qp import PIQP_SETTINGS, QPSpec, _most_safe, make_solver
from .systems.base import System

__all__ = [
    "BarrierTerms",
    "MultiBarrierFilter",
    "ElasticPiqpSolver",
    "cbf_terms",
    "oracle_terms",
    "learned_terms",
    "degree_warning",
    "make_multi_filter",
]

DiffFn = Callable[[torch.Tensor], torch.Tensor]  # differentiable (B, n) -> (B,)
PairFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # x -> (Δ̂ (B,), m (B,))


@dataclass(frozen=True)
class BarrierTerms:
    """The estimated Itô terms of one barrier.

    ``first(x) -> (Δ̂_h, m_h)`` is used by a degree-1 constraint. For degree 2, ``psi_delta(x)`` is the
    differentiable ``Δ̂_h − m̄_h`` inside ψ and ``second(x, psi) -> (Δ̂_ψ, m_ψ)`` the term of Aψ, where
    ``psi`` is the differentiable ψ (the oracle differentiates it twice).
    """

    first: PairFn
    psi_delta: DiffFn | None = None
    second: Callable[[torch.Tensor, DiffFn], tuple[torch.Tensor, torch.Tensor]] | None = None


def _zeros(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)


def _grad_h(spec: BarrierSpec, x: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """``∇h (B, n)`` at ``x`` (which requires grad), differentiable when ``create_graph``."""
    if spec.grad is not None:
        return spec.grad(x)
    (g,) = torch.autograd.grad(spec.h(x).sum(), x, create_graph=create_graph)
    return g


def _hess_h(spec: BarrierSpec, x: torch.Tensor) -> torch.Tensor:
    """``∇²h (B, n, n)`` at ``x`` (differentiable in x when analytic; autograd double backward otherwise)."""
    if spec.hessian is not None:
        return spec.hessian(x)
    g = _grad_h(spec, x, create_graph=True)
    rows = [
        torch.autograd.grad(g[:, i].sum(), x, create_graph=True, allow_unused=True)[0]
        for i in range(x.shape[1])
    ]
    return torch.stack([torch.zeros_like(x) if r is None else r for r in rows], 1)


def cbf_terms(spec: BarrierSpec) -> BarrierTerms:
    """The deterministic CBF: Δ̂ ≡ 0, Σ ≡ 0, no margins."""
    return BarrierTerms(
        first=lambda x: (_zeros(x), _zeros(x)),
        psi_delta=_zeros,
        second=lambda x, psi: (_zeros(x), _zeros(x)),
    )


def oracle_terms(system: System, spec: BarrierSpec) -> BarrierTerms:
    """The oracle SCBF: the true ``½tr(bbᵀ∇²h)`` and ``½tr(bbᵀ∇²ψ)``. Reads b: only the SCBF baseline may use it."""
    if system.oracle is None:
        raise ConfigError(
            f"scbf: system {system.name} has no oracle (recorded data only); the SCBF baseline needs the true b"
        )
    oracle = system.oracle

    def delta_h(x):  # differentiable in x when x requires grad
        with torch.enable_grad():
            xr = x if x.requires_grad else x.detach().clone().requires_grad_(True)
            b = oracle.b(xr)
            out = 0.5 * torch.einsum("bnd,bnm,bmd->b", b, _hess_h(spec, xr), b)
        return out if x.requires_grad else out.detach()

    def second(x, psi):
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            (gpsi,) = torch.autograd.grad(psi(xr).sum(), xr, create_graph=True, allow_unused=True)
            total = _zeros(x)
            if gpsi is None or not gpsi.requires_grad:  # ∇ψ constant in x (affine ψ): ∇²ψ = 0, no Itô term
                return total, _zeros(x)
            b = oracle.b(x).detach()
            for k in range(b.shape[2]):  # ½ Σ_k b_kᵀ ∇²ψ b_k by Hessian-vector products
                v = b[:, :, k]
                (hv,) = torch.autograd.grad((gpsi * v).sum(), xr, retain_graph=True, allow_unused=True)
                if hv is not None:
                    total = total + 0.5 * (hv * v).sum(-1)
        return total.detach(), _zeros(x)

    return BarrierTerms(first=lambda x: (delta_h(x), _zeros(x)), psi_delta=delta_h, second=second)


def _pair(model, margin, scope: str) -> PairFn:
    from .filters import learned_delta

    return learned_delta(model, margin, scope=scope)


def learned_terms(
    model_h, margin_h=None, model_psi=None, margin_psi=None, *, scope: str = "pointwise"
) -> BarrierTerms:
    """A learner's terms: Δ̂_h = ``model_h`` (margin ``margin_h``); for degree 2, ψ uses ``μ_h − m̄_h``
    (``m̄_h`` the global value of ``margin_h``, a constant, so ∇ψ needs only ∇μ_h) and Aψ's diffusion
    term is ``model_psi`` with ``margin_psi``. Both models need a differentiable ``mean(x)``."""
    first = _pair(model_h, margin_h, scope)
    mbar = 0.0 if margin_h is None else float(margin_h.global_value)

    def psi_delta(x):
        return model_h.mean(x) - mbar

    second = None
    if model_psi is not None:
        pair = _pair(model_psi, margin_psi, scope)
        second = lambda x, psi: pair(x)  # noqa: E731
    return BarrierTerms(first=first, psi_delta=psi_delta, second=second)


def degree_warning(
    system: System, specs: Sequence[BarrierSpec], *, points: int = 2000, share: float = 0.25, seed: int = 0
) -> list[str]:
    """Warn for each barrier declared degree 1 whose ``L_g h`` vanishes on more than ``share`` of C.

    ``L_g h ≈ 0`` means ``‖L_g h‖ ≤ 1e-9·(1 + ‖∇h‖·‖g‖_F)``, tested at ``points`` uniform states of C.
    Returns the warning messages (also issued with :func:`warnings.warn`).
    """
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
                "the constraint cannot act there — declare degree=2 (BarrierSpec(..., degree=2))"
            )
            warnings.warn(msg, stacklevel=2)
            msgs.append(msg)
    return msgs


class ElasticPiqpSolver:
    """The always-feasible slack QP per state, PIQP set up once per constraint count m:

    ``min ½(u−u_nom)ᵀR(u−u_nom) + ρ₁1ᵀs + ½ρ₂|s|²  s.t.  a + c u + s ≥ 0,  s ≥ 0,  lo ≤ u ≤ hi``.

    With ``ρ₁`` above the largest constraint multiplier the slack is zero wherever the hard QP is
    feasible (exact penalty). A state that PIQP does not solve falls back to the most-safe input.
    Returns ``(u (B, p), slack (B, m), fallback (B,) bool)``.
    """

    name = "piqp-elastic"

    def __init__(self, *, R=None, lo, hi, linear_weight: float = 1e4, quadratic_weight: float = 1.0) -> None:
        for key, v in (("linear_weight", linear_weight), ("quadratic_weight", quadratic_weight)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{key}: got {v!r}, the slack penalty weight must be a finite number > 0")
        self.spec = QPSpec(R=R, lo=lo, hi=hi)
        self.rho1, self.rho2 = float(linear_weight), float(quadratic_weight)
        self._solvers: dict[int, piqp.DenseSolver] = {}

    def _solver(self, m: int) -> piqp.DenseSolver:
        if m not in self._solvers:
            p = self.spec.p
            P = np.zeros((p + m, p + m))
            P[:p, :p] = self.spec.R.numpy()
            P[p:, p:] = self.rho2 * np.eye(m)
            s = piqp.DenseSolver()
            s.settings.verbose = False
            for key, value in PIQP_SETTINGS.items():
                setattr(s.settings, key, value)
            G = np.zeros((m, p + m))
            G[:, p:] = -np.eye(m)
            xl = np.r_[self.spec.lo.numpy(), np.zeros(m)]
            xu = np.r_[self.spec.hi.numpy(), np.full(m, np.inf)]
            s.setup(P=P, c=np.zeros(p + m), G=G, h_u=np.zeros(m), x_l=xl, x_u=xu)
            self._solvers[m] = s
        return self._solvers[m]

    def solve(self, u_nom, a, c):
        batch = self.spec.batch(u_nom, a, c)
        q, Gu, h = batch.solver_form()  # G u <= h with G = −c, h = a
        B, m, p = batch.B, batch.k, batch.p
        solver = self._solver(m)
        eye = -np.eye(m)
        cz = np.empty(p + m)
        cz[p:] = self.rho1
        x = np.zeros((B, p + m))
        ok = np.zeros(B, dtype=bool)
        G = np.empty((m, p + m))
        G[:, p:] = eye
        for b in range(B):
            cz[:p] = q[b]
            G[:, :p] = Gu[b]
            solver.update(c=cz, G=G, h_u=h[b])
            if solver.solve() == piqp.PIQP_SOLVED:
                x[b], ok[b] = solver.result.x, True
        kw = {"dtype": batch.u_nom.dtype, "device": batch.u_nom.device}
        u = torch.as_tensor(x[:, :p], **kw).clamp(
            batch.lo, batch.hi
        )  # interior-point iterates sit ~1e-10 outside
        slack = torch.as_tensor(x[:, p:], **kw).clamp_min(0)
        fallback = torch.as_tensor(~ok, device=kw["device"])
        if bool(fallback.any()):
            idx = fallback.nonzero().squeeze(-1)
            u[idx] = _most_safe(batch.a[idx], batch.c[idx], batch.lo, batch.hi)
            slack[idx] = (-batch.values(u)[idx]).clamp_min(0)
        return u, slack, fallback


class MultiBarrierFilter:
    """The m-constraint QP filter of one method around ``nominal``; callable as a Monte-Carlo policy.

    ``terms[j]`` are the Itô terms of barrier ``specs[j]`` (:func:`cbf_terms`, :func:`oracle_terms`,
    :func:`learned_terms`). Per-step diagnostics accumulate in :attr:`stats` over the states that are
    still in C (every h_j > 0 and x ∈ X), the states the rollout counts: ``steps``, ``fallback``,
    ``fallback_by_constraint (m,)`` (fallbacks where barrier j's constraint is negative at the applied
    input), and with ``elastic``, ``slack_active (m,)`` (steps with s_j > 1e-9) and ``slack_max (m,)``.
    """

    def __init__(
        self,
        system: System,
        nominal: Controller,
        specs: Sequence[BarrierSpec],
        terms: Sequence[BarrierTerms],
        config: FilterConfig = FilterConfig(qp="piqp"),
        *,
        name: str,
        elastic: bool = False,
        slack_weight: float = 1e4,
        check_degree: bool = True,
    ) -> None:
        self.system, self.specs, self.terms = system, tuple(specs), tuple(terms)
        self.nominal = checked(nominal, system.p, "nominal controller")
        self.config, self.name, self.elastic = config, name, bool(elastic)
        if not self.specs:
            raise ConfigError("specs: got no barriers; give at least one BarrierSpec")
        if len(self.terms) != len(self.specs):
            raise ConfigError(
                f"terms: got {len(self.terms)} for {len(self.specs)} barriers; give one BarrierTerms per barrier"
            )
        if config.mode != Mode.RELAXED.value:
            raise ConfigError(
                f"mode: the multi-barrier filter enforces the relaxed form (Ah ≥ −αh); got {config.mode!r}, use 'relaxed'"
            )
        for spec, t in zip(self.specs, self.terms, strict=True):
            if spec.degree == 2 and (t.psi_delta is None or t.second is None):
                raise ConfigError(
                    f"terms: barrier {spec.name!r} has degree 2 but its terms lack psi_delta/second; learn Δ_ψ too"
                )
        m = len(self.specs)
        inputs = system.dynamics.inputs
        R = None if config.R is None else torch.as_tensor(config.R, dtype=torch.float64)
        if self.elastic:
            self.solver = ElasticPiqpSolver(R=R, lo=inputs.low, hi=inputs.high, linear_weight=slack_weight)
        else:
            if config.qp == "exact" and m > 1:
                raise ConfigError(
                    f"qp: 'exact' solves one constraint, this filter has m = {m}; use qp = 'piqp'"
                )
            self.solver = make_solver(config.qp, R=R, lo=inputs.low, hi=inputs.high)
        self.warnings = degree_warning(system, self.specs) if check_degree else []
        self.reset_stats()

    @property
    def m(self) -> int:
        return len(self.specs)

    def reset_stats(self) -> None:
        m = self.m
        z = lambda: torch.zeros(m, dtype=torch.long)  # noqa: E731
        self.stats = {
            "steps": 0,
            "fallback": 0,
            "fallback_by_constraint": z(),
            "slack_active": z(),
            "slack_max": torch.zeros(m, dtype=torch.float64),
            "infeasible_like": 0,
        }

    def psi(self, spec: BarrierSpec, terms: BarrierTerms) -> DiffFn:
        """The differentiable auxiliary ``ψ = ∇h·f + Δ̂_h + α₁h`` of a degree-2 barrier."""
        f = self.system.dynamics.f

        def psi(x):
            return (
                (_grad_h(spec, x, create_graph=True) * f(x)).sum(-1)
                + terms.psi_delta(x)
                + spec.alpha1 * spec.h(x)
            )

        return psi

    def constraints(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``a (B, m)``, ``c (B, m, p)`` of the constraints ``a + c u ≥ 0`` at ``x (B, n)``."""
        dyn = self.system.dynamics
        f, g = dyn.f(x), dyn.g(x)
        cols_a, cols_c = [], []
        for spec, t in zip(self.specs, self.terms, strict=True):
            if spec.degree == 1:
                with torch.enable_grad():
                    xr = x.detach().clone().requires_grad_(True)
                    grad = _grad_h(spec, xr, create_graph=False).detach()
                delta, margin = t.first(x)
                alpha = self.config.alpha if spec.alpha is None else spec.alpha
                a = (grad * f).sum(-1) + delta - margin + alpha * spec.h(x)
                c = torch.einsum("bn,bnp->bp", grad, g)
            else:
                psi = self.psi(spec, t)
                with torch.enable_grad():
                    xr = x.detach().clone().requires_grad_(True)
                    pv = psi(xr)
                    (gpsi,) = torch.autograd.grad(pv.sum(), xr)
                pv = pv.detach()
                d2, m2 = t.second(x, psi)
                a = (gpsi * f).sum(-1) + d2 - m2 + spec.alpha2 * pv
                c = torch.einsum("bn,bnp->bp", gpsi, g)
            cols_a.append(a.detach())
            cols_c.append(c.detach())
        return torch.stack(cols_a, -1), torch.stack(cols_c, 1)

    def __call__(self, x: torch.Tensor) -> Action:
        u_nom = self.system.dynamics.inputs.clip(self.nominal(x))
        a, c = self.constraints(x)
        if self.elastic:
            u, slack, fallback = self.solver.solve(u_nom, a, c)
        else:
            res = self.solver.solve(u_nom, a, c)
            u, slack, fallback = res.u, None, res.fallback
        alive = (self.system.barrier.value(x) > 0) & self.system.dynamics.domain.contains(x)
        st = self.stats
        st["steps"] += int(alive.sum())
        fb = fallback & alive
        st["fallback"] += int(fb.sum())
        if bool(fb.any()):
            vals = a + (c @ u.unsqueeze(-1)).squeeze(-1)
            st["fallback_by_constraint"] += ((vals < 0) & fb.unsqueeze(-1)).sum(0)
        if slack is not None:
            sa = slack.masked_fill(~alive.unsqueeze(-1), 0.0)
            st["slack_active"] += (sa > 1e-9).sum(0)
            st["slack_max"] = torch.maximum(st["slack_max"], sa.amax(0).to(torch.float64).cpu())
        return Action(u=u, fallback=fallback)

    def stats_dict(self) -> dict:
        """JSON-ready per-constraint diagnostics (names in barrier order)."""
        st = self.stats
        names = [s.name for s in self.specs]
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


def make_multi_filter(
    method: str, system: System, nominal: Controller, config: FilterConfig, *, learned=None, **kw
) -> MultiBarrierFilter:
    """The multi-barrier filter of ``method`` on ``system.barriers``.

    ``cbf`` and ``scbf`` need nothing else; ``ddscbf-nn``/``ddscbf-gp`` need ``learned``: one
    :class:`BarrierTerms` per barrier (build them with :func:`learned_terms`).
    """
    specs = system.barriers
    if not specs:
        raise ConfigError(
            f"system {system.name}: has no barriers=[...]; use ddscbf_gp.filters.make_filter for a single h"
        )
    if method == "cbf":
        terms = [cbf_terms(s) for s in specs]
    elif method == "scbf":
        terms = [oracle_terms(system, s) for s in specs]
    elif method in ("ddscbf-nn", "ddscbf-gp"):
        if learned is None:
            raise ConfigError(
                f"{method}: needs learned=[BarrierTerms per barrier] (see multifilter.learned_terms)"
            )
        terms = list(learned)
    else:
        raise ConfigError(f"method: got {method!r}, expected one of cbf, scbf, ddscbf-nn, ddscbf-gp")
    return MultiBarrierFilter(system, nominal, specs, terms, config, name=method, **kw)
