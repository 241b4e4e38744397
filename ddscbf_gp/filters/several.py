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

Fail-closed as in :mod:`ddscbf_gp.qp`: a state whose QP is not SOLVED gets the input in U that maximises
the worst constraint (the max-min LP for m > 1); every fallback is counted, and per constraint the
fallbacks where that constraint is still negative at the applied input. ``elastic=True`` solves the
always-feasible slack QP instead (box hard, ``a_j + c_jᵀu + s_j ≥ 0``, ``s ≥ 0``, penalty ``ρ₁1ᵀs + ½ρ₂|s|²``)
and reports the slacks.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from .._checks import Controller, checked
from ..barriers import Barrier, psi_function
from ..errors import ConfigError
from ..qp import ElasticPiqpSolver, make_solver
from ..systems.base import System
from .single import Action, FilterConfig, Mode

__all__ = [
    "BarrierTerms",
    "ConstraintValues",
    "MultiBarrierFilter",
    "ElasticPiqpSolver",
    "cbf_terms",
    "oracle_terms",
    "learned_terms",
    "degree_warning",
    "degree_problems",
    "drift_terms",
    "make_multi_filter",
    "sigma_drift_terms",
    "sigma_margin_fn",
    "margin_family",
    "sigma_terms",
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


def _zeros(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)


def _grad_h(spec: Barrier, x: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """``∇h (B, n)`` at ``x`` (which requires grad), differentiable when ``create_graph``."""
    if spec.analytic_grad is not None:
        return spec.analytic_grad(x)
    (g,) = torch.autograd.grad(spec.h(x).sum(), x, create_graph=create_graph)
    return g


def _hess_h(spec: Barrier, x: torch.Tensor) -> torch.Tensor:
    """``∇²h (B, n, n)`` at ``x`` (differentiable in x when analytic; autograd double backward otherwise)."""
    if spec.analytic_hessian is not None:
        return spec.analytic_hessian(x)
    g = _grad_h(spec, x, create_graph=True)
    rows = [
        torch.autograd.grad(g[:, i].sum(), x, create_graph=True, allow_unused=True)[0]
        for i in range(x.shape[1])
    ]
    return torch.stack([torch.zeros_like(x) if r is None else r for r in rows], 1)


def cbf_terms(spec: Barrier) -> BarrierTerms:
    """The deterministic CBF: Δ̂ ≡ 0, Σ ≡ 0, no margins."""
    return BarrierTerms(
        first=lambda x: (_zeros(x), _zeros(x)),
        psi_delta=_zeros,
        second=lambda x, psi: (_zeros(x), _zeros(x)),
    )


def oracle_terms(system: System, spec: Barrier) -> BarrierTerms:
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


def _full_oracle_terms(system: System, spec: Barrier) -> BarrierTerms:
    """The full oracle: :func:`oracle_terms` with the true drift error f_true − f (:func:`drift_terms`)."""
    terms = oracle_terms(system, spec)
    if not system.oracle.has_drift_error:
        return terms
    return drift_terms(terms, spec, system.oracle.drift_error)


def drift_terms(
    terms: BarrierTerms, spec: Barrier, mean, drift=None, *, scope: str = "pointwise"
) -> BarrierTerms:
    """``terms`` with a drift error ``mean(x) (B, n)`` (differentiable) added to the model's f.

    Degree 1: Δ̂_h gains ∇h·d̂. Degree 2: ψ gains ∇h·d̂ (so ∇ψ, computed by the filter, holds ∇(∇h·d̂)) and Aψ's
    term gains ∇ψ·d̂. ``drift``: the learned :class:`~ddscbf_gp.learners.drift.DriftModel` whose margins cover
    ``|v·(d − d̂)|`` for ``v = ∇h`` (degree 1; inside ψ as its sup over the grid, a constant, like m̄_h) and
    ``v = ∇ψ`` (Aψ); ``None`` for the full oracle (no margin).
    """

    def grad_h(x, create_graph=False):
        with torch.enable_grad():
            xr = x if x.requires_grad else x.detach().clone().requires_grad_(True)
            return _grad_h(spec, xr, create_graph=create_graph)

    def first(x):
        d, m = terms.first(x)
        g = grad_h(x).detach()
        d = d + (g * mean(x).detach()).sum(-1)
        if drift is not None:
            m = m + (
                drift.margin_for(x, g)
                if scope == "pointwise"
                else torch.full_like(d, drift.global_value(lambda z: grad_h(z).detach(), spec.name))
            )
        return d, m

    if spec.degree == 1:
        return BarrierTerms(first=first, psi_delta=terms.psi_delta, second=terms.second)
    mbar = 0.0 if drift is None else drift.global_value(lambda z: grad_h(z).detach(), spec.name)

    def psi_delta(x):  # x requires grad inside the filter's ψ
        return terms.psi_delta(x) + (_grad_h(spec, x, create_graph=True) * mean(x)).sum(-1) - mbar

    def second(x, psi):
        d, m = terms.second(x, psi)
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            (gpsi,) = torch.autograd.grad(psi(xr).sum(), xr)
        d = d + (gpsi * mean(x).detach()).sum(-1)
        if drift is not None:
            m = m + drift.margin_for(x, gpsi)
        return d, m

    return BarrierTerms(first=first, psi_delta=psi_delta, second=second)


def sigma_drift_terms(terms: list, system: System, drift, *, scope: str = "pointwise") -> list:
    """A Σ model's barrier terms (:func:`sigma_terms`) with a learned drift error (:func:`drift_terms`).

    Σ-mode's Δ̂_ψ̂ = ½tr(Σ̂∇²ψ̂) is built from ψ̂ without ∇h·d̂, so a degree-2 barrier whose ∇h a learned drift row
    enters is refused (ψ̂'s Itô term would miss ½tr(Σ̂∇²(∇h·d̂))).
    """
    if drift.detected:
        grid = system.margin_grid()
        for spec in system.barriers:
            if spec.degree != 2:
                continue
            with torch.enable_grad():
                g = _grad_h(spec, grid.detach().clone().requires_grad_(True), create_graph=False).detach()
            if any(float(g[:, i].abs().max()) > 0 for i in drift.learned):
                raise ConfigError(
                    f"gp.drift: the learned drift rows {drift.learned} enter ∇h of the degree-2 barrier "
                    f"{spec.name!r}; Σ-mode with a learned drift covers degree-2 barriers only where ∇h·d̂ ≡ 0 — "
                    "use gp.target = 'delta'"
                )
    return [
        drift_terms(t, spec, drift.mean, drift, scope=scope)
        for t, spec in zip(terms, system.barriers, strict=True)
    ]


def _pair(model, margin, scope: str) -> PairFn:
    from .single import learned_delta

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


class _SharedSigma:
    """A :class:`~ddscbf_gp.learners.sigma.SigmaModel` whose ``predict(x)`` is computed once per state batch and
    shared by every barrier's :class:`~ddscbf_gp.learners.sigma.SigmaDelta` (the filter evaluates all m
    constraints at the same ``x`` object; an in-place change of ``x`` bumps its version and recomputes)."""

    def __init__(self, sigma):
        self._sigma = sigma
        self._cache = None

    def __getattr__(self, name):
        return getattr(self._sigma, name)

    def predict(self, x):
        c = self._cache
        if c is not None and c[0] is x and c[1] == x._version:
            return c[2]
        out = self._sigma.predict(x)
        self._cache = (x, x._version, out)
        return out


def _rebind(first, model, grid):
    """The margin of another barrier from the per-entry bounds of ``first`` (the same τ, β and event per entry):
    ``½ Σ_kl |∇²h_kl| (offset_kl + coef_kl s_kl(x))``, its sup over ``grid`` as the global value."""
    import dataclasses

    m = dataclasses.replace(first, model=model, global_value=0.0)
    g = float(m.pointwise(grid).max())
    sd = float(model.predict(grid).sd.max())
    return dataclasses.replace(m, global_value=g, breakdown={**first.breakdown, "total": g, "sd_max": sd})


def _sparse_mean(model):
    """Differentiable Δ̂_h(x) = Σ_e w_e(x) μ_e(x) over the entries whose weight is not zero at every state of x
    (a disc's ∇²h touches only the two position entries: 2 of 10 GP means on ψ̂'s autograd path)."""

    def mean(x):
        w = model.weights(x)
        used = (w != 0).any(0).tolist()
        out = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for i, u in enumerate(used):
            gp = model.sigma.models[i]
            if u and gp is not None:
                out = out + w[:, i] * gp.mean(x)
        return out

    return mean


#: States of X (uniform, fixed seed) on which :func:`_psi_hessian` decides once whether ∇²h is constant.
CONSTANT_HESSIAN_PROBE = 64


def _psi_hessian(spec, f, model):
    """``∇²ψ̂ (B, n, n)``: autograd on ``∇h·f + α₁h`` (no learner in it; a constant, computed once, where it is
    constant at the probe states) plus ``Σ_e w_e ∇²μ_e`` in closed form, valid when ∇²h is constant (w constant,
    e.g. a disc); None when that does not apply (autograd then).

    Whether ∇²h is constant is decided once, from the barrier — its weights at ``CONSTANT_HESSIAN_PROBE``
    fixed states of X — never from the batch being filtered (a single state would always look constant).
    """
    H0 = spec.analytic_hessian
    if H0 is None:
        return None
    domain = model.barrier.domain
    probe = domain.uniform(CONSTANT_HESSIAN_PROBE, torch.Generator().manual_seed(0))
    w_probe = model.weights(probe)
    if not bool((w_probe == w_probe[:1]).all()):  # ∇²h varies with x: its derivatives enter ∇²Δ̂_h
        return None
    w0 = w_probe[0]

    def cheap(x):
        grad = (
            spec.analytic_grad(x)
            if spec.analytic_grad is not None
            else torch.autograd.grad(spec.h(x).sum(), x, create_graph=True)[0]
        )
        return (grad * f(x)).sum(-1) + spec.alpha1 * spec.h(x)

    cheap_bar = Barrier(cheap, domain=domain, name=f"{spec.name}.psi0")
    # ∇²(∇h·f + α₁h) is constant when h is quadratic and f affine (a disc of a double integrator): decided once,
    # like w, from bitwise-equal Hessians at the probe states — then it is the same arithmetic at every x
    H_probe = cheap_bar.autograd(probe).hess
    H_const = H_probe[0] if bool((H_probe == H_probe[:1]).all()) else None

    def hess(x):
        out = (
            cheap_bar.autograd(x).hess
            if H_const is None
            else H_const.to(x).expand(x.shape[0], *H_const.shape).clone()
        )
        for i, used in enumerate((w0 != 0).tolist()):
            gp = model.sigma.models[i]
            if used and gp is not None:
                Hi = gp.mean_hessian(x)
                if Hi is None:
                    return None
                out = out + w0[i].to(out) * Hi
        return out

    return hess


def _terms(model_h, margin_h, model_psi, margin_psi, scope: str) -> BarrierTerms:
    from .single import learned_delta

    first = learned_delta(model_h, margin_h, scope=scope)
    mbar = 0.0 if margin_h is None else float(margin_h.global_value)
    second = None
    if model_psi is not None:
        pair = learned_delta(model_psi, margin_psi, scope=scope)
        second = lambda x, psi: pair(x)  # noqa: E731
    delta_mean = _sparse_mean(model_h)
    return BarrierTerms(first=first, psi_delta=lambda x: delta_mean(x) - mbar, second=second)


MarginFn = Callable[[str, str, object], object]  # (barrier name, "h" | "psi", model) -> margin


def sigma_margin_fn(
    kind: str,
    *,
    grid: torch.Tensor,
    domain,
    delta: float,
    beta,
    epsilon: float,
    seed: int = 0,
    family: int = 1,
) -> MarginFn:
    """The margins of every barrier's Δ̂_h and Δ̂_ψ̂ from one Σ model, over ``grid (G, n)``.

    A ``lederer`` (or ``lederer-patched``) margin is a union bound over the Σ entries whose per-entry bounds do
    not depend on the barrier: one event of probability ≥ 1 − δ covers every barrier and every ψ̂ at once
    (``lederer``'s are computed once, for the first barrier, and re-combined for the others, :func:`_rebind`).
    A ``band`` is one event per Δ̂ it bands: the ``family`` margins (one per barrier plus one per ψ̂) each
    take δ/family, so that they hold together with probability ≥ 1 − δ (a union bound). Other kinds
    (``beta``, ``none``) carry no probability.
    """
    from ..margins import compute_margin

    first: list = []
    d_each = delta / family if kind == "band" else delta

    def margin(name, part, model):
        if first and kind == "lederer":
            return _rebind(first[0], model, grid)
        out = compute_margin(
            kind, model, grid=grid, domain=domain, delta=d_each, beta=beta, epsilon=epsilon, seed=seed
        )
        first.append(out)
        return out

    return margin


def margin_family(system: System) -> int:
    """How many margins a Σ model carries for ``system``: one per barrier plus one per ψ̂ of a degree-2 barrier."""
    return sum(1 + (spec.degree == 2) for spec in system.barriers)


def sigma_terms(
    sigma, system: System, margin_for: MarginFn, *, scope: str = "pointwise"
) -> tuple[list[BarrierTerms], dict]:
    """One :class:`BarrierTerms` per barrier of ``system.barriers`` from one Σ model (fitted once).

    Per barrier, ``Δ̂_h = ½ tr(Σ̂ ∇²h)`` (a :class:`~ddscbf_gp.learners.sigma.SigmaDelta`) with the margin
    ``margin_for(name, "h", model)``; for degree 2 also ψ̂ = L_f h + Δ̂_h − m̄_h + α₁h (m̄_h the global value of
    Δ̂_h's margin) and ``Δ̂_ψ̂ = ½ tr(Σ̂ ∇²ψ̂)`` with ``margin_for(name, "psi", model)``. Σ̂ is evaluated once per
    state batch for all barriers. Returns ``(terms, parts)``, ``parts[name]`` holding ``model_h``,
    ``margin_h``, ``model_psi`` and ``margin_psi`` (``None`` for degree 1).
    """
    from ..learners.sigma import SigmaDelta

    domain, f = system.dynamics.domain, system.dynamics.f
    shared = _SharedSigma(sigma)
    terms, parts = [], {}
    for spec in system.barriers:
        model_h = SigmaDelta(shared, spec.on(domain))
        margin_h = margin_for(spec.name, "h", model_h)
        model_psi = margin_psi = None
        if spec.degree == 2:
            mbar = float(margin_h.global_value)
            psi = psi_function(spec, f, _sparse_mean(model_h), mbar)
            fast, auto = _psi_hessian(spec, f, model_h), Barrier(psi, domain=domain, name=f"{spec.name}.psi")

            def psi_hess(x, fast=fast, auto=auto):
                H = None if fast is None else fast(x)
                return auto.autograd(x).hess if H is None else H

            model_psi = SigmaDelta(
                shared, Barrier(psi, domain=domain, hessian=psi_hess, name=f"{spec.name}.psi")
            )
            margin_psi = margin_for(spec.name, "psi", model_psi)
        terms.append(_terms(model_h, margin_h, model_psi, margin_psi, scope))
        parts[spec.name] = {
            "model_h": model_h,
            "margin_h": margin_h,
            "model_psi": model_psi,
            "margin_psi": margin_psi,
        }
    return terms, parts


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
        specs: Sequence[Barrier],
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
            raise ConfigError("specs: got no barriers; give at least one Barrier")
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

    def constraints(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``a (B, m)``, ``c (B, m, p)`` of the constraints ``a + c u ≥ 0`` at ``x (B, n)``."""
        ev = self.evaluate(x)
        return ev.a, ev.c

    def evaluate(self, x: torch.Tensor) -> ConstraintValues:
        """The constraints at ``x (B, n)`` with the per-barrier Itô term, margin and barrier value.

        For a degree-2 barrier ``delta``/``margin`` are those of Aψ (Δ̂_ψ, m_ψ) and ``h`` is ψ̂'s own barrier h.
        """
        dyn = self.system.dynamics
        f, g = dyn.f(x), dyn.g(x)
        cols_a, cols_c, cols_d, cols_m, cols_h = [], [], [], [], []
        for spec, t in zip(self.specs, self.terms, strict=True):
            if spec.degree == 1:
                with torch.enable_grad():
                    xr = x.detach().clone().requires_grad_(True)
                    grad = _grad_h(spec, xr, create_graph=False).detach()
                delta, margin = t.first(x)
                alpha = self.config.alpha if spec.alpha is None else spec.alpha
                hx = spec.h(x)
                a = (grad * f).sum(-1) + delta - margin + alpha * hx
                c = torch.einsum("bn,bnp->bp", grad, g)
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
            cols_d.append(torch.as_tensor(delta).detach().expand(x.shape[0]))
            cols_m.append(torch.as_tensor(margin).detach().expand(x.shape[0]))
            cols_h.append(hx.detach())
        return ConstraintValues(
            a=torch.stack(cols_a, -1),
            c=torch.stack(cols_c, 1),
            delta=torch.stack(cols_d, -1),
            margin=torch.stack(cols_m, -1),
            h=torch.stack(cols_h, -1),
        )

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
    elif method == "oracle":
        terms = [_full_oracle_terms(system, s) for s in specs]
    elif method in ("ddscbf-nn", "ddscbf-gp"):
        if learned is None:
            raise ConfigError(
                f"{method}: needs learned=[BarrierTerms per barrier] (see filters.learned_terms)"
            )
        terms = list(learned)
    else:
        raise ConfigError(f"method: got {method!r}, expected one of cbf, scbf, oracle, ddscbf-nn, ddscbf-gp")
    return MultiBarrierFilter(system, nominal, specs, terms, config, name=method, **kw)
