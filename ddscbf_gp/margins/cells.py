r"""The cell-target bias term of a GP fitted to cell means of logged transitions (Σ entries, Δ on logs).

A cell's mean target estimates the average of Σ (or Δ) over the cell's start states x_j, and the fit takes it, after
subtracting the pilot p's cell average minus its centroid value (:meth:`~ddscbf_gp.data.cells.CellData.correction`),
as a target at the centroid x̄_c. What is left is ``r_c = avg_j g(x_j) − g(x̄_c)`` with ``g = Σ − p``; the
first-order term averages out at the centroid, so to second order ``r_c = ½ tr(∇²g(x̄_c) Cov_c)`` (``Cov_c`` the
starts' covariance about x̄_c). The posterior mean is linear in the targets, ``μ(x) = … + Σ_c A(x, c) y_c``
(:func:`~ddscbf_gp.margins.band.posterior_smoother`), so the targets' bias moves it by

    b(x) = ½ |Σ_c A(x, c) tr(H_c Cov_c)| + ½ u ‖Σ_c A(x, c) Cov_c‖_F

(signed through the smoother: its weights sum to 1, their absolute values to far more with a polynomial basis, so
a bound through |A| would be loose by that factor; docs/decisions.md). Every uniform margin adds ``sup_C b``.

``H_c`` is a **plug-in**: the fitted basis part's Hessian minus the pilot's (both constant for a quadratic basis)
plus the residual GP's Hessian at x̄_c; where the residual GP was dropped, ``u`` = :data:`HESSIAN_SDS` posterior
SDs (Frobenius) of the basis part's Hessian covers the error of its constant part; beside a residual GP (whose
split from the basis is not identified) u is that many posterior SDs of the whole model's diagonal second
derivatives, at their max over the centroids. It is a second-order estimate, not a proven sup. A GP pilot's Hessian
is not kept: then ``b = V Σ_c |A(x, c)| s_c²`` with V = max‖∇²μ‖₂ on the grid (``s_c² = tr Cov_c``). Zero for exact
replicates (Algorithm 1) and for models fitted without cells.
"""

from __future__ import annotations

import zlib

import torch
from torch import Tensor

__all__ = ["HESSIAN_SDS", "cell_bias", "cell_bias_sup"]


def _hessians(gp, x: Tensor) -> tuple[Tensor, Tensor]:
    """``(∇² of the basis part (n, n), ∇² of the rest at x (B, n, n))`` of the posterior mean, original units."""
    from ..learners.kernels import basis_mean_hessian

    n = x.shape[1]
    Hmu = gp.mean_hessian(x)
    if (
        Hmu is None
    ):  # no closed-form Hessian (Matérn): μ(x_b) depends on x_b alone, so n backward passes give every row
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            (g,) = torch.autograd.grad(gp.mean(xr).sum(), xr, create_graph=True)
            rows = [torch.autograd.grad(g[:, k].sum(), xr, retain_graph=k < n - 1)[0] for k in range(n)]
        Hmu = torch.stack(rows, 1).detach()  # (B, n, n)
    post = gp.exact_posterior
    Hb = torch.zeros(n, n, dtype=torch.float64)
    if post.basis is not None:
        w = 1.0 / gp.x_width.to(torch.float64)
        Hb = gp.y_scale * basis_mean_hessian(post.basis_weights, post.basis[0], n) * w[:, None] * w[None, :]
    return Hb, Hmu.to(torch.float64) - Hb


#: posterior SDs of the basis part's Hessian added to its plug-in (the curvature of Σ is estimated, not known)
HESSIAN_SDS = 3.0


def _basis_hessian_sd(gp) -> Tensor:
    """Posterior SD ``(n, n)`` of the basis part's Hessian (original units): linear in the coefficients w, whose
    posterior covariance is M⁻¹ (:class:`~ddscbf_gp.learners.posterior.ExactPosterior`)."""
    from ..learners.kernels import basis_mean_hessian

    post = gp.exact_posterior
    n = int(gp.x_width.shape[0])
    if post.basis is None or post.basis[0] < 2:
        return torch.zeros(n, n, dtype=torch.float64)
    p = int(post.Phi.shape[1])
    Hf = torch.stack(
        [basis_mean_hessian(torch.eye(p, dtype=torch.float64)[f], post.basis[0], n) for f in range(p)]
    )
    Minv = torch.cholesky_inverse(post.LM)
    var = torch.einsum("fij,fg,gij->ij", Hf, Minv, Hf).clamp_min(0.0)
    w = 1.0 / gp.x_width.to(torch.float64)
    return gp.y_scale * var.sqrt() * w[:, None] * w[None, :]


def cell_bias(gp, grid: Tensor) -> Tensor | None:
    """``b (G,)`` at ``grid (G, n)`` for a GP whose ``fit_info`` has its cells' spreads (None otherwise); cached on
    the GP per grid (every margin kind and control of one fit shares it)."""
    key = (zlib.crc32(grid.detach().to(torch.float64).contiguous().numpy().tobytes()), tuple(grid.shape))
    info = getattr(gp, "fit_info", None) or {}
    inputs = tuple(
        info.get(k) for k in ("cell_spread", "cell_cov", "pilot_hessian")
    )  # held: `is` stays sound
    held = getattr(gp, "_cell_bias_cache", None)
    if held is not None and held[0] == key and all(a is b for a, b in zip(held[1], inputs, strict=True)):
        return held[2]
    out = _cell_bias(gp, grid)
    gp._cell_bias_cache = (key, inputs, out)
    return out


def _cell_bias(gp, grid: Tensor) -> Tensor | None:
    info = getattr(gp, "fit_info", None) or {}
    spread, cov = info.get("cell_spread"), info.get("cell_cov")
    if spread is None or cov is None:
        return None
    spread = torch.as_tensor(spread, dtype=torch.float64)
    cov = torch.as_tensor(cov, dtype=torch.float64)
    if not bool((spread > 0).any()):
        return torch.zeros(grid.shape[0], dtype=torch.float64)
    from .band import posterior_smoother

    x = grid.to(torch.float64)
    post = gp.exact_posterior
    Hp = info.get("pilot_hessian")
    out = torch.empty(x.shape[0], dtype=torch.float64)
    if (
        Hp is None
    ):  # a GP pilot: its Hessian is not kept, so the curvature's sup bounds both (no cancellations)
        Hb, Hrest = _hessians(gp, x)
        V = 2.0 * float(torch.linalg.matrix_norm(Hrest + Hb, ord=2).max())
        for s in range(0, x.shape[0], 4096):
            A = posterior_smoother(post, gp._to_z(x[s : s + 4096]))
            out[s : s + 4096] = 0.5 * V * (A.abs() @ spread)
        return out
    # the curvature left at each cell centroid: the basis part minus the pilot's, plus the residual GP's there
    Xc = gp.x_low + post.Z * gp.x_width  # the cells' centroids (the GP's training inputs)
    Hb, Hres_c = _hessians(gp, Xc.to(torch.float64))
    Hcell = (Hb - torch.as_tensor(Hp, dtype=torch.float64)) + Hres_c  # (C, n, n)
    hc = torch.einsum("cij,cij->c", Hcell, cov)  # tr(H_c Cov_c)
    # the basis' coefficient SD is the uncertainty of the constant curvature where the basis is the whole model; with a
    # residual GP beside it the split between the two is not identified (the basis SD is then inflated), and the
    # residual's own curvature enters H_c
    resid = (info.get("basis_residual") or {}).get("kept", False)
    u = HESSIAN_SDS * float(_basis_hessian_sd(gp).norm())
    if (
        resid
    ):  # the whole model's curvature: the posterior SD of ∂²μ/∂x_i² at the centroids (RBF; diagonal terms)
        from .band import _second_derivative_sd

        sd2 = _second_derivative_sd(post, post.Z)  # (C, n), z units
        if sd2 is not None:
            w2 = gp.x_width.to(torch.float64) ** 2
            u = HESSIAN_SDS * gp.y_scale * float((sd2 / w2).norm(dim=-1).max())
    for s in range(0, x.shape[0], 4096):
        A = posterior_smoother(post, gp._to_z(x[s : s + 4096]))
        Mx = torch.einsum("gc,cij->gij", A, cov)  # Σ_c A(x, c) Cov_c (G, n, n)
        out[s : s + 4096] = 0.5 * (A @ hc).abs() + 0.5 * u * torch.linalg.matrix_norm(Mx)
    return out


def cell_bias_sup(model, grid: Tensor) -> float:
    """``sup_grid`` of the cell-target bias of a GP (Δ-mode) or of ``Δ̂_h = Σ_e w_e Σ̂_e`` for a Σ model's barrier
    (``Σ_e |w_e(x)| b_e(x)``); 0 where no model was fitted to cells."""
    sigma = getattr(model, "sigma", None)
    if sigma is None:
        b = cell_bias(model, grid)
        return 0.0 if b is None else float(b.max())
    w = model.weights(grid.to(torch.float64))
    total = torch.zeros(grid.shape[0], dtype=torch.float64)
    for i in sigma.learned:
        b = cell_bias(sigma.models[i], grid)
        if b is not None:
            total = total + w[:, i].abs() * b
    return float(total.max())
