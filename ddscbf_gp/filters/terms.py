"""The Itô terms of each method, per barrier: what a constraint adds to ``L_f h`` and what it subtracts as margin.

One type, :class:`BarrierTerms`, holds them for every method and barrier degree:

- ``cbf`` (:func:`cbf_terms`): Δ̂ ≡ 0, no margin (the deterministic CBF);
- ``scbf`` (:func:`oracle_terms`): the true ``½tr(bbᵀ∇²h)`` (and ``½tr(bbᵀ∇²ψ)``) with the model's f — with the
  full oracle the only places outside verification/ that read b;
- ``oracle``: the full oracle, the true Δ plus ``∇h·(f_true − f)`` (it also knows the plant's drift);
- learned (:func:`learned_terms`, :func:`sigma_terms`): a model's mean and its margin — a Δ model per barrier
  (and per ψ̂ of a degree-2 barrier) or one Σ model for all, optionally with a learned drift error
  (:func:`drift_terms`).

For one barrier of degree 1 the terms are a single pair function ``x -> (Δ̂ (B,), m (B,))`` (:data:`DeltaFn`:
:func:`zero_delta`, :func:`oracle_delta`, :func:`full_oracle_delta`, :func:`learned_delta`);
``BarrierTerms(first=fn)`` carries it into the filter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ..barriers import Barrier, psi_function
from ..errors import ConfigError
from ..systems.base import System

__all__ = [
    "BarrierTerms",
    "DeltaFn",
    "cbf_terms",
    "drift_terms",
    "full_oracle_delta",
    "learned_delta",
    "learned_terms",
    "margin_family",
    "oracle_delta",
    "oracle_terms",
    "sigma_drift_terms",
    "sigma_margin_fn",
    "sigma_terms",
    "zero_delta",
]

DiffFn = Callable[[torch.Tensor], torch.Tensor]  # differentiable (B, n) -> (B,)
PairFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # x -> (Δ̂ (B,), m (B,))
DeltaFn = PairFn  # the terms of one barrier of degree 1: x (B, n) -> (Δ̂ (B,), m (B,))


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
    from ..margins.core import resolve_margin_kind

    kind = resolve_margin_kind(kind, int(grid.shape[-1]))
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

    # the posterior SD is needed only by a margin offset + coef·s(x); a table (band), a constant or no margin
    # looks up or repeats a number, so the learner's mean alone is computed (no triangular solve per state)
    mean_only = callable(getattr(model, "mean", None)) and (
        margin is None or scope == "global" or not margin.needs_sd
    )

    def fn(x):
        if mean_only:
            mean = model.mean(x).to(x.dtype)
            pred = None
        else:
            pred = model.predict(x)
            mean = pred.mean.to(x.dtype)
        if margin is None:
            m = torch.zeros_like(mean)
        elif scope == "global":
            m = torch.full_like(mean, float(margin.global_value))
        elif pred is None:  # a table or a constant: no SD needed
            m = margin.pointwise(x).to(x.dtype)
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
