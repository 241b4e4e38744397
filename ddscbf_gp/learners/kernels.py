"""Stationary ARD kernels in pure torch (RBF, Matérn-5/2; the normalised space of :mod:`.gp`) and the
robust Cholesky factorisation (jitter escalation) every posterior uses.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from ..errors import ConfigError, NumericalError

__all__ = [
    "KERNELS",
    "BASES",
    "BASIS_VARIANCE",
    "basis_degree",
    "basis_name",
    "basis_features",
    "basis_jacobian_bound",
    "kernel_matrix",
    "robust_cholesky",
    "JITTER_START",
    "JITTER_GROWTH",
    "JITTER_TRIES",
]

KERNELS = ("rbf", "matern52")
#: Explicit basis functions of the GP prior (Rasmussen & Williams 2006, §2.7): ``f = φᵀβ + g``,
#: ``β ~ N(0, b I)`` independent of the stationary GP g, i.e. the kernel ``k + b φ(z)ᵀφ(z')``; φ = the
#: monomials of degree ≤ 1 (``linear``) or ≤ 2 (``quadratic``) of the centred normalised input ``z − ½``.
BASES = ("none", "linear", "quadratic")
#: Prior variance b of each basis coefficient, in the normalised space (inputs in the unit cube, standardised
#: targets): vague — the fitted coefficients of the pinned Σ fits are a small fraction of a prior SD — so the fit
#: is close to the limit b → ∞ of R&W eq. 2.41 (generalised least squares of the coefficients, their uncertainty
#: in the posterior variance); the measurements are in ``docs/decisions.md`` ("The basis prior"). b enters only through
#: the p × p matrix I/b + ΦᵀK_y⁻¹Φ (:class:`~ddscbf_gp.learners.posterior.ExactPosterior`), so a larger b costs
#: no conditioning.
BASIS_VARIANCE = 1e3
#: Jitter escalation: first jitter relative to the mean diagonal, growth factor, number of tries.
JITTER_START, JITTER_GROWTH, JITTER_TRIES = 1e-10, 10.0, 6

_SQRT5 = math.sqrt(5.0)


def basis_degree(basis: str) -> int:
    """Polynomial degree of a basis name (``none`` → −1)."""
    if basis not in BASES:
        raise ConfigError(f"basis: got {basis!r}, choose one of {BASES}")
    return {"none": -1, "linear": 1, "quadratic": 2}[basis]


def basis_name(degree: int | None) -> str:
    """The basis name of a degree (None or −1 → ``none``)."""
    return {None: "none", -1: "none", 1: "linear", 2: "quadratic"}[degree]


def basis_features(z: Tensor, degree: int) -> Tensor:
    """``φ(z) (B, p)``: the monomials of degree ≤ ``degree`` of ``c = z − ½`` (1, c_i, c_i c_j for i ≤ j)."""
    c = z - 0.5
    cols = [torch.ones_like(c[:, 0])]
    n = c.shape[1]
    if degree >= 1:
        cols += [c[:, i] for i in range(n)]
    if degree >= 2:
        cols += [c[:, i] * c[:, j] for i in range(n) for j in range(i, n)]
    return torch.stack(cols, -1)


def basis_jacobian_bound(a, degree: int) -> tuple[float, float]:
    """``(sup ‖φ(z)‖₂, sup ‖∂φ/∂z‖_F)`` over the box ``|z_i − ½| ≤ a_i`` (``a (n,)``; a = ½ is the unit cube).

    Both squared norms are sums of squares of monomials in the |c_i| (``c = z − ½``), increasing in every
    |c_i|, so the sup is at the corner c = a: ``∂c_i/∂c_k = δ_ik`` gives n (degree ≥ 1);
    ``∂(c_i c_j)/∂c_k = δ_ik c_j + δ_jk c_i`` gives ``a_i² + a_j²`` per pair i < j and ``4a_i²`` per square.
    """
    a = torch.as_tensor(a, dtype=torch.float64).reshape(-1).abs()
    n = a.shape[0]
    phi = float(basis_features(a.unsqueeze(0) + 0.5, degree).norm())
    jac2 = float(n) if degree >= 1 else 0.0
    if degree >= 2:
        a2 = a * a
        jac2 += float((n - 1) * a2.sum() + 4.0 * a2.sum())
    return phi, jac2**0.5


def kernel_matrix(
    kind: str, a: Tensor, b: Tensor, lengthscale: Tensor, outputscale: float | Tensor
) -> Tensor:
    """Stationary ARD kernel ``k(a_i, b_j)``: ``(A, B)`` from ``a (A, n)``, ``b (B, n)``, ``lengthscale (n,)``.

    ``rbf``: ``s² exp(−q²/2)``; ``matern52``: ``s² (1 + √5 q + 5q²/3) e^{−√5 q}``, with
    ``q = ‖(a − b)/ℓ‖``. Differences are formed directly, one input dimension at a time (exact,
    no cancellation as in the ‖a‖² + ‖b‖² − 2ab expansion), in row chunks of at most 2²² entries;
    differentiable in ``a`` (also at ``a = b``).
    """
    rows = max(1, (1 << 22) // max(1, b.shape[0]))
    a_s, b_s = a / lengthscale, b / lengthscale
    needs_grad = torch.is_grad_enabled() and (a_s.requires_grad or b_s.requires_grad)
    if not needs_grad and a.shape[0] <= rows:  # prediction fast path: one chunk, in place (no autograd graph)
        q2 = torch.square(a_s[:, :1] - b_s[:, 0])
        for i in range(1, a.shape[1]):
            q2.add_(torch.square(a_s[:, i : i + 1] - b_s[:, i]))
        if kind == "rbf":
            return q2.mul_(-0.5).exp_().mul_(outputscale)
        if kind == "matern52":
            q = torch.sqrt(q2.clamp_min(1e-300))
            return (
                (1.0 + _SQRT5 * q)
                .add_(q2, alpha=5.0 / 3.0)
                .mul_(torch.exp(q.mul_(-_SQRT5)))
                .mul_(outputscale)
            )
    outs = []
    for s in range(0, a.shape[0], rows):
        q2 = None
        for i in range(a.shape[1]):
            d = a_s[s : s + rows, i : i + 1] - b_s[:, i]
            q2 = d * d if q2 is None else q2 + d * d
        if kind == "rbf":
            outs.append(outputscale * torch.exp(-0.5 * q2))
        elif kind == "matern52":
            q = torch.sqrt(q2.clamp_min(1e-300))
            outs.append(outputscale * (1.0 + _SQRT5 * q + (5.0 / 3.0) * q2) * torch.exp(-_SQRT5 * q))
        else:  # pragma: no cover - validated earlier
            raise ConfigError(f"kernel: unknown {kind!r}; choose one of {KERNELS}")
    if not outs:
        return a.new_zeros((0, b.shape[0]))
    return torch.cat(outs, dim=0)


def robust_cholesky(A: Tensor, *, what: str) -> tuple[Tensor, float, int]:
    """Lower Cholesky factor of the symmetric ``A (N, N)`` with jitter escalation.

    Tries ``A`` as is, then ``A + j I`` with ``j = 1e-10·mean(diag A)``, ×10 each time, six tries.
    Returns ``(L, jitter, escalations)``; warns (``RuntimeWarning``) when jitter was needed. Raises
    :class:`NumericalError` naming ``what`` if ``A`` is non-finite or still fails (not positive
    definite, e.g. a non-PSD kernel matrix).
    """
    if not torch.isfinite(A).all():
        raise NumericalError(
            f"Cholesky of the {what} ({A.shape[0]}×{A.shape[0]}): the matrix has non-finite entries; "
            "check the training inputs, targets and hyper-parameters (NaN lengthscale or noise)"
        )
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) == 0 and torch.isfinite(L).all():
        return L, 0.0, 0
    scale = float(A.diagonal().mean())
    if not (scale > 0.0):
        raise NumericalError(
            f"Cholesky of the {what} failed: the mean diagonal is {scale:.3g} <= 0, so the matrix is not "
            "positive definite; check the kernel hyper-parameters and the noise variances"
        )
    eye = torch.eye(A.shape[0], dtype=A.dtype, device=A.device)
    jitter = JITTER_START * scale
    for k in range(1, JITTER_TRIES + 1):
        L, info = torch.linalg.cholesky_ex(A + jitter * eye)
        if int(info) == 0 and torch.isfinite(L).all():
            warnings.warn(
                f"Cholesky of the {what} needed jitter {jitter:.3g} ({jitter / scale:.1e} × mean diagonal, "
                f"{k} escalation(s)); the matrix is nearly singular (e.g. duplicate inputs with tiny noise)",
                RuntimeWarning,
                stacklevel=3,
            )
            return L, jitter, k
        jitter *= JITTER_GROWTH
    try:
        lam = float(torch.linalg.eigvalsh(A)[0])
        eig = f"smallest eigenvalue {lam:.3g}"
    except Exception:  # noqa: BLE001 - only for the message
        eig = "eigenvalues unavailable"
    raise NumericalError(
        f"Cholesky of the {what} ({A.shape[0]}×{A.shape[0]}) failed even after {JITTER_TRIES} jitter escalations "
        f"up to {jitter / JITTER_GROWTH:.3g} ({jitter / JITTER_GROWTH / scale:.1e} × mean diagonal; {eig}): the "
        "matrix is not positive definite. Fix: enable learn_additional_noise=True, remove duplicate inputs, "
        "or check that the standard errors are not far below the target scale"
    )


def rbf_mean_hessian(z: Tensor, Z: Tensor, alpha: Tensor, lengthscale: Tensor, outputscale: float) -> Tensor:
    """``∇²_z (Σ_i α_i k(z, Z_i)) (B, n, n)`` of an RBF kernel mean at ``z (B, n)``, in closed form.

    With ``D = diag(ℓ⁻²)``, ``d_i = z − Z_i`` and ``a_i = α_i k_i``: ``∇²_z k_i = k_i (D d_i d_iᵀ D − D)``, and
    ``Σ_i a_i d_i d_iᵀ`` is expanded as ``s zzᵀ − z mᵀ − m zᵀ + S₂`` (``s = Σ a_i``, ``m = Σ a_i Z_i``,
    ``S₂ = Σ a_i Z_i Z_iᵀ``): two ``(B, N)`` matrix products instead of a ``(B, N, n)`` tensor (the direct form
    is :func:`rbf_mean_hessian_direct`; they agree to rounding). ``Z (N, n)``, ``alpha (N,)``, ``lengthscale (n,)``.
    """
    B, n = z.shape
    inv_l2 = lengthscale.to(z) ** -2  # (n,)
    Z = Z.to(z)  # (N, n)
    zs, Zs = z * inv_l2, Z * inv_l2
    sq = ((z * zs).sum(-1, keepdim=True) - 2.0 * zs @ Z.T + (Z * Zs).sum(-1)).clamp_min(0.0)  # (B, N)
    a = outputscale * torch.exp(-0.5 * sq) * alpha.to(z)  # (B, N) = α_i k_i
    s = a.sum(-1)  # (B,)
    m = a @ Z  # (B, n)
    S2 = (a @ (Z.unsqueeze(-1) * Z.unsqueeze(-2)).reshape(-1, n * n)).reshape(B, n, n)
    M = s[:, None, None] * (z.unsqueeze(-1) * z.unsqueeze(-2)) - z.unsqueeze(-1) * m.unsqueeze(-2)
    M = M - m.unsqueeze(-1) * z.unsqueeze(-2) + S2
    return inv_l2[:, None] * M * inv_l2[None, :] - s[:, None, None] * torch.diag(inv_l2)


def rbf_mean_hessian_direct(
    z: Tensor, Z: Tensor, alpha: Tensor, lengthscale: Tensor, outputscale: float
) -> Tensor:
    """The direct form of :func:`rbf_mean_hessian` (a ``(B, N, n)`` tensor of ``D d_i``): the reference."""
    inv_l2 = lengthscale.to(z) ** -2  # (n,)
    d = (z.unsqueeze(1) - Z.to(z).unsqueeze(0)) * inv_l2  # (B, N, n) = D d_i
    k = outputscale * torch.exp(-0.5 * (d * d / inv_l2).sum(-1))  # (B, N)
    ka = k * alpha.to(z)  # (B, N)
    return torch.einsum("bn,bni,bnj->bij", ka, d, d) - ka.sum(-1)[:, None, None] * torch.diag(inv_l2)


def basis_mean_hessian(weights: Tensor, degree: int, n: int) -> Tensor:
    """``∇²_z φ(z)ᵀw (n, n)`` of an explicit basis mean (constant in z: degree ≤ 2), features ordered as
    :func:`basis_features` (1, z_i, then z_i z_j for i ≤ j)."""
    H = torch.zeros(n, n, dtype=torch.float64)
    if degree < 2:
        return H
    k = 1 + n
    for i in range(n):
        for j in range(i, n):
            if i == j:
                H[i, i] = 2.0 * weights[k]
            else:
                H[i, j] = H[j, i] = weights[k]
            k += 1
    return H
