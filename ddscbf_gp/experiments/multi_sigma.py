"""Several barriers from one barrier-agnostic Σ model (``[gp] target = "sigma"``): fit once, serve every h_j and ψ_j.

One exact GP per entry of Σ = b bᵀ (:mod:`ddscbf_gp.learners.sigma`), fitted once on Algorithm-1
replicates at points of the composite safe set C, gives for every barrier

    Δ̂_h(x) = ½ tr(Σ̂(x) ∇²h(x)),    |Δ_h − Δ̂_h| ≤ ½ Σ_kl |∇²h_kl(x)| m_kl(x),

and, for a relative-degree-2 barrier, the Itô term of the learned auxiliary function
ψ̂ = L_f h + Δ̂_h − m̄_h + α₁h (a known function once Σ̂ is fixed) as ``½ tr(Σ̂ ∇²ψ̂)`` with ∇²ψ̂ by
autograd through Σ̂'s mean, and the same per-entry bound with the weights |∇²ψ̂_kl|.

Why this and not one Δ-GP per barrier (:func:`ddscbf_gp.experiments.multi.fit_barrier_models`):
(1) the barrier's known curvature ∇²h enters analytically, so the GP learns only the unknown Σ(x) —
on ``obstacles`` a smooth bump in p_x — instead of Δ_h, which for an exponential speed face varies as
e^{k(v−1)} (a factor e^{2k·v_box} ≈ 3000 across C) and needs a short length scale, i.e. a large posterior
SD between 200 points in ℝ⁴; the margin then also scales with |∇²h|, vanishing away from the face;
(2) the uniform guarantee: the E per-entry Lederer bounds hold together with probability ≥ 1 − δ
(union bound, δ/E each), and on that one event the bound above holds for *every* barrier and every ψ̂
simultaneously — no further split over the m barriers, and no second, noisier ψ dataset.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..barrier import Barrier
from ..learners.sigma import SigmaDelta, sigma_cells_replicates
from ..margins import compute_margin
from ..multibarrier import psi_function
from ..multifilter import BarrierTerms
from ..systems import System
from .logged import fit_sigma_model

__all__ = ["fit_sigma_barrier_terms"]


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


def _basis_hessian(post, n: int) -> Tensor:
    """``∇²_z φ(z)ᵀw (n, n)`` of an explicit basis mean (constant: degree ≤ 2, features ordered as
    :func:`~ddscbf_gp.learners.kernels.basis_features`: 1, c_i, then c_i c_j for i ≤ j)."""
    H = torch.zeros(n, n, dtype=torch.float64)
    if post.basis[0] < 2:
        return H
    w = post.basis_weights
    k = 1 + n
    for i in range(n):
        for j in range(i, n):
            if i == j:
                H[i, i] = 2.0 * w[k]
            else:
                H[i, j] = H[j, i] = w[k]
            k += 1
    return H


def _rbf_mean_hessian(gp, x):
    """``∇²μ(x) (B, n, n)`` of an exact RBF GP's posterior mean in closed form, or None for other models.

    ``μ(x) = y_off + y_scale (c + Σ_i α_i s² e^{−½|D^{½}(z − Z_i)|²})`` with ``z = (x − x_low)/x_width`` and
    ``D = diag(ℓ⁻²)``: ``∇²_z k_i = k_i (D d_i d_iᵀ D − D)``, ``d_i = z − Z_i``, and ``∇²_x = W ∇²_z W``,
    ``W = diag(1/x_width)``. With ``a_i = α_i k_i`` the sum ``Σ_i a_i d_i d_iᵀ`` is expanded as
    ``s zzᵀ − z mᵀ − m zᵀ + S₂`` (``s = Σ a_i``, ``m = Σ a_i Z_i``, ``S₂ = Σ a_i Z_i Z_iᵀ``): two ``(B, N)``
    matrix products instead of a ``(B, N, n)`` tensor (the reference form is :func:`_rbf_mean_hessian_reference`;
    the two agree to rounding, an absolute error of a few ulp of ``Σ|a_i|``).
    """
    post = getattr(gp, "_post", None)
    if post is None or getattr(post, "kind", None) != "rbf" or not hasattr(post, "alpha"):
        return None
    z = gp._to_z(x.to(torch.float64))
    B, n = z.shape
    inv_l2 = post.lengthscale.to(z) ** -2  # (n,)
    Z = post.Z.to(z)  # (N, n)
    zs, Zs = z * inv_l2, Z * inv_l2
    sq = ((z * zs).sum(-1, keepdim=True) - 2.0 * zs @ Z.T + (Z * Zs).sum(-1)).clamp_min(0.0)  # (B, N)
    a = post.outputscale * torch.exp(-0.5 * sq) * post.alpha.to(z)  # (B, N) = α_i k_i
    s = a.sum(-1)  # (B,)
    m = a @ Z  # (B, n)
    S2 = (a @ (Z.unsqueeze(-1) * Z.unsqueeze(-2)).reshape(-1, n * n)).reshape(B, n, n)
    M = s[:, None, None] * (z.unsqueeze(-1) * z.unsqueeze(-2)) - z.unsqueeze(-1) * m.unsqueeze(-2)
    M = M - m.unsqueeze(-1) * z.unsqueeze(-2) + S2
    Hz = inv_l2[:, None] * M * inv_l2[None, :] - s[:, None, None] * torch.diag(inv_l2)
    if getattr(post, "basis", None) is not None:
        Hz = Hz + _basis_hessian(post, n).to(z)
    w = 1.0 / gp.x_width.to(z)
    return (gp.y_scale * Hz * w[:, None] * w[None, :]).to(x.dtype)


def _rbf_mean_hessian_reference(gp, x):
    """The direct form of :func:`_rbf_mean_hessian` (a ``(B, N, n)`` tensor of ``D d_i``): tests and the bench."""
    post = getattr(gp, "_post", None)
    if post is None or getattr(post, "kind", None) != "rbf" or not hasattr(post, "alpha"):
        return None
    z = gp._to_z(x.to(torch.float64))
    inv_l2 = post.lengthscale.to(z) ** -2  # (n,)
    d = (z.unsqueeze(1) - post.Z.to(z).unsqueeze(0)) * inv_l2  # (B, N, n) = D d_i
    k = post.outputscale * torch.exp(-0.5 * (d * d / inv_l2).sum(-1))  # (B, N)
    ka = k * post.alpha.to(z)  # (B, N)
    Hz = torch.einsum("bn,bni,bnj->bij", ka, d, d) - ka.sum(-1)[:, None, None] * torch.diag(inv_l2)
    if getattr(post, "basis", None) is not None:
        Hz = Hz + _basis_hessian(post, z.shape[1]).to(z)
    w = 1.0 / gp.x_width.to(z)
    return (gp.y_scale * Hz * w[:, None] * w[None, :]).to(x.dtype)


def _psi_hessian(spec, f, model):
    """``∇²ψ̂ (B, n, n)``: autograd on ``∇h·f + α₁h`` (no learner in it) plus ``Σ_e w_e ∇²μ_e`` in closed form,
    valid when ∇²h is constant (w constant, e.g. a disc); None when that does not apply (autograd then)."""
    H0 = spec.hessian
    if H0 is None:
        return None

    def cheap(x):
        grad = (
            spec.grad(x)
            if spec.grad is not None
            else torch.autograd.grad(spec.h(x).sum(), x, create_graph=True)[0]
        )
        return (grad * f(x)).sum(-1) + spec.alpha1 * spec.h(x)

    cheap_bar = Barrier(cheap, domain=model.barrier.domain, name=f"{spec.name}.psi0")

    def hess(x):
        w = model.weights(x)
        if not bool((w == w[:1]).all()):  # ∇²h varies with x: its derivatives enter ∇²Δ̂_h
            return None
        out = cheap_bar.autograd(x).hess
        for i, used in enumerate((w[0] != 0).tolist()):
            gp = model.sigma.models[i]
            if used and gp is not None:
                Hi = _rbf_mean_hessian(gp, x)
                if Hi is None:
                    return None
                out = out + w[0, i] * Hi
        return out

    return hess


def _terms(model_h, margin_h, model_psi, margin_psi, scope: str) -> BarrierTerms:
    from ..filters import learned_delta

    first = learned_delta(model_h, margin_h, scope=scope)
    mbar = 0.0 if margin_h is None else float(margin_h.global_value)
    second = None
    if model_psi is not None:
        pair = learned_delta(model_psi, margin_psi, scope=scope)
        second = lambda x, psi: pair(x)  # noqa: E731
    delta_mean = _sparse_mean(model_h)
    return BarrierTerms(first=first, psi_delta=lambda x: delta_mean(x) - mbar, second=second)


def fit_sigma_barrier_terms(
    exp, system: System, *, learners: list | None = None
) -> tuple[list[BarrierTerms], dict]:
    """``([BarrierTerms per barrier], summary)`` for ``ddscbf-gp`` from one Σ model (see the module docstring).

    ``learners``: if a list is given, ``(Δ̂_h learner, Δ̂_ψ̂ learner or None)`` per barrier is appended to it.

    Margins (``exp.gp.margin``) take their sup over :meth:`System.margin_grid` — for h_j and ψ̂_j alike, so
    each entry's Lederer bound (its τ is chosen on that grid) is one event shared by every barrier;
    ``scope`` is ``exp.filter.margin_scope``.
    """
    g, domain = exp.gp, system.dynamics.domain
    cells = sigma_cells_replicates(system, exp.collect_config(), structure=g.noise_structure)
    sm = fit_sigma_model(exp, system, cells)
    shared = _SharedSigma(sm)
    grid = system.margin_grid(seed=exp.seed)
    f = system.dynamics.f
    first: list = []

    def margin(model, pts):
        if (
            first and g.margin == "lederer"
        ):  # per-entry bounds do not depend on the barrier: compute them once
            return _rebind(first[0], model, pts)
        out = compute_margin(
            g.margin, model, grid=pts, domain=domain, delta=g.delta, beta=g.beta, epsilon=g.epsilon
        )
        first.append(out)
        return out

    terms, summary = [], {}
    for spec in system.barriers:
        model_h = SigmaDelta(shared, spec.barrier(domain))
        margin_h = margin(model_h, grid)
        info = {"margin_h": margin_h.global_value}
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
            margin_psi = margin(model_psi, grid)  # the same grid: each entry's τ, hence its event, is shared
            info["margin_psi"] = margin_psi.global_value
        terms.append(_terms(model_h, margin_h, model_psi, margin_psi, exp.filter.margin_scope))
        if learners is not None:
            learners.append((model_h, model_psi))
        summary[f"ddscbf-gp:{spec.name}"] = info
    learned = len(sm.learned)
    summary["target"] = "sigma"
    summary["sigma_fit"] = {
        k: sm.fit_info[k]
        for k in ("learned_entries", "structural_zero_entries", "fit_seconds", "transitions")
    }
    summary["confidence_delta_each"] = g.delta / max(1, learned)
    summary["union_bound"] = f"{learned} Σ entries at δ/{learned} each; holds for every barrier and ψ̂ at once"
    return terms, summary
