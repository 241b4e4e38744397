r"""The Lederer, Umlauft & Hirche (NeurIPS 2019) uniform bound (the ``lederer`` margin, Thm 3.1) and the
constants it needs: the kernels' Lipschitz constants, the derivative kernels and the probabilistic Lipschitz
constant of a GP sample (Thm 3.2), the covering number of the domain box, and the GP's Thm 3.1 terms
(‖K̃⁻¹‖, ‖K̃⁻¹(y − m)‖).

Kernel constants (derivations; all in original input/target units, i.e. lengthscales ``ℓ_i`` =
normalised lengthscale × data width, signal variance ``s² = σ_y² × outputscale``; ``u = (x−x')/ℓ``
componentwise, ``q = ‖u‖``, ``ℓ_min = min_i ℓ_i``):

* Lipschitz constant of ``k(·, x')`` (``L_k``). ``∇_x k = κ'(q) ∇_x q`` with
  ``‖∇_x q‖ = ‖D⁻¹u‖/q ≤ 1/ℓ_min``.
  RBF, ``κ(q) = s² e^{−q²/2}``: ``|κ'| = s² q e^{−q²/2} ≤ s² e^{−1/2}`` (at q = 1), so
  ``L_k = s² e^{−1/2}/ℓ_min`` (tight along the shortest lengthscale).
  Matérn-5/2, ``κ(q) = s²(1 + √5q + 5q²/3)e^{−√5q}``: ``κ'(q) = −(5/3)s² q(1 + √5q)e^{−√5q}``,
  maximal where ``5q² − √5q − 1 = 0``, i.e. ``√5q = φ`` (the golden ratio), so
  ``L_k = (5/3)(φ/√5)(1 + φ)e^{−φ} s²/ℓ_min ≈ 0.6261 s²/ℓ_min``.
* Derivative kernels ``k^{∂i} = ∂²k/∂x_i∂x'_i`` (Thm 3.2).
  RBF: ``k^{∂i} = (s²/ℓ_i²)(1 − u_i²)e^{−q²/2}``, so ``k^{∂i}(x,x) = s²/ℓ_i²``. Its gradient in u
  has squared norm ``e^{−q²}[(1 − a²)²b² + a²(3 − a²)²]`` (a = u_i, b² = q² − a²) ≤
  ``e^{−1} + max_t t(3 − t)²e^{−t}`` (t* = 3 − √6), hence
  ``L^{∂i} = C_RBF s²/(ℓ_i² ℓ_min)``, ``C_RBF = √(e^{−1} + t*(3 − t*)²e^{−t*}) ≈ 1.508``.
  Matérn-5/2: ``k^{∂i} = (5s²/(3ℓ_i²))(1 + √5q − 5u_i²)e^{−√5q}``, ``k^{∂i}(x,x) = 5s²/(3ℓ_i²)``;
  the u-gradient is ``e^{−√5q}(−5u + 5√5 u_i² u/q − 10u_i e_i)`` with norm ≤
  ``(15q + 5√5q²)e^{−√5q}``, maximal at ``q* = (√65 − √5)/10``, hence
  ``L^{∂i} = (5/3)·C_M·s²/(ℓ_i² ℓ_min)``, ``C_M ≈ 3.407``. (Matérn-5/2 has only two continuous
  derivatives at 0, fewer than the four Thm 3.2 asks for; the theorem's proof uses only the
  Lipschitz continuity of k^{∂i} through the Dudley bound, which holds here — stated in the
  breakdown.)
* Thm 3.2: with probability ≥ 1 − δ_L a sample is Lipschitz with constant ``‖L̂‖₂``,
  ``L̂_i = √(2 log(2n/δ_L))·σ_i + 12√(6n)·max(σ_i, √(r_X L^{∂i}))``, ``σ_i = √(k^{∂i}(x,x))`` and
  ``r_X`` the diameter (maximal extension) of the domain box.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..box import Box
from ..errors import ConfigError, ModelError, NumericalError
from ..learners.kernels import kernel_matrix
from .core import Margin, MarginKind, max_grad_norm

__all__ = [
    "kernel_lipschitz",
    "derivative_kernel_constants",
    "gp_sample_lipschitz",
    "basis_constants",
    "log_covering_number",
    "lederer_terms",
    "gp_lipschitz_delta",
    "lederer_margin",
    "mean_lipschitz_rkhs",
    "patched_modulus",
]

_PHI = (1.0 + math.sqrt(5.0)) / 2.0
_MATERN_LK = (5.0 / 3.0) * (_PHI / math.sqrt(5.0)) * (1.0 + _PHI) * math.exp(-_PHI)
_T_RBF = 3.0 - math.sqrt(6.0)
_C_RBF = math.sqrt(math.exp(-1.0) + _T_RBF * (3.0 - _T_RBF) ** 2 * math.exp(-_T_RBF))
_Q_M = (math.sqrt(65.0) - math.sqrt(5.0)) / 10.0
_C_MATERN = (15.0 * _Q_M + 5.0 * math.sqrt(5.0) * _Q_M**2) * math.exp(-math.sqrt(5.0) * _Q_M)
_TAU_GRID = 241


def _check_kernel(kind: str) -> None:
    if kind not in ("rbf", "matern52"):
        raise ConfigError(f"kernel: got {kind!r}; constants are derived for 'rbf' and 'matern52'")


def kernel_lipschitz(kind: str, lengthscale, outputscale: float) -> float:
    """``L_k``: Lipschitz constant of ``x ↦ k(x, x')`` for every ``x'`` (ARD, ``lengthscale (n,)``)."""
    _check_kernel(kind)
    lmin = float(torch.as_tensor(lengthscale, dtype=torch.float64).min())
    c = math.exp(-0.5) if kind == "rbf" else _MATERN_LK
    return c * float(outputscale) / lmin


def derivative_kernel_constants(kind: str, lengthscale, outputscale: float) -> tuple[Tensor, Tensor]:
    """``(σ_i, L^{∂i})`` ``(n,)`` each: ``σ_i = √(k^{∂i}(x,x))`` and the Lipschitz constant of ``k^{∂i}``."""
    _check_kernel(kind)
    ls = torch.as_tensor(lengthscale, dtype=torch.float64).reshape(-1)
    s2 = float(outputscale)
    if kind == "rbf":
        sd = math.sqrt(s2) / ls
        lip = _C_RBF * s2 / (ls**2 * ls.min())
    else:
        sd = math.sqrt(5.0 / 3.0 * s2) / ls
        lip = (5.0 / 3.0) * _C_MATERN * s2 / (ls**2 * ls.min())
    return sd, lip


def gp_sample_lipschitz(
    kind: str, lengthscale, outputscale: float, *, diameter: float, delta_L: float
) -> float:
    """Lederer et al. (2019) Thm 3.2: a Lipschitz constant of a GP sample on a set of the given
    ``diameter``, holding with probability ≥ 1 − ``delta_L``."""
    if not 0.0 < delta_L < 1.0:
        raise ConfigError(f"delta_L: got {delta_L}, need 0 < delta_L < 1")
    sd, lip = derivative_kernel_constants(kind, lengthscale, outputscale)
    n = sd.shape[0]
    per = math.sqrt(2.0 * math.log(2.0 * n / delta_L)) * sd + 12.0 * math.sqrt(6.0 * n) * torch.maximum(
        sd, torch.sqrt(diameter * lip)
    )
    return float(per.norm())


def log_covering_number(widths, tau: float) -> float:
    """``log M(τ)``, ``M(τ) = ∏_i max(1, ⌈w_i √n/(2τ)⌉)``: a Euclidean τ-cover of the box with widths ``w``."""
    w = [float(v) for v in widths]
    n = len(w)
    return sum(math.log(max(1.0, math.ceil(wi * math.sqrt(n) / (2.0 * tau)))) for wi in w)


def basis_constants(model, delta_L: float, domain: Box) -> dict | None:
    """Constants of an explicit basis part ``σ_y φ(z)ᵀβ``, ``β ~ N(0, b I_p)``, ``z = (x − x_low)/x_width``
    (None without a basis), in original units; every sup is over the image of the domain box X in z
    (:func:`ddscbf_gp.learners.kernels.basis_jacobian_bound`: ``Φ = sup‖φ‖``, ``J = sup‖∂φ/∂z‖_F``).

    * ``max_k``: ``σ_y² b Φ²`` (the basis part of sup k(x, x)).
    * ``L_k``: ``|∇_x σ_y² b φ(z)ᵀφ(z')| ≤ σ_y² b J Φ / w_min`` (w the data widths: ∂z/∂x = diag(1/w)).
    * ``L_sample``: ``‖∇_x σ_y φᵀβ‖ ≤ σ_y ‖β‖ J / w_min``, and ``‖β‖² ≤ b χ²_p(1 − δ_L)`` with probability
      ≥ 1 − δ_L (``δ_L`` is the share of Thm 3.2's confidence given to the basis part).
    """
    from scipy.stats import chi2

    from ..learners.kernels import basis_jacobian_bound

    post = getattr(model, "exact_posterior", None)
    basis = getattr(post, "basis", None)
    if basis is None:
        return None
    degree, b = basis
    lo, hi = domain.tensors(dtype=torch.float64)
    zc = [(v - model.x_low) / model.x_width - 0.5 for v in (lo, hi)]
    phi, jac = basis_jacobian_bound(torch.maximum(zc[0].abs(), zc[1].abs()), degree)
    p = int(post.Phi.shape[1])
    sy2 = model.y_scale**2
    wmin = float(model.x_width.min())
    return {
        "degree": degree,
        "variance_normalised": b,
        "features": p,
        "sup_phi": phi,
        "sup_jacobian": jac,
        "max_k": sy2 * b * phi**2,
        "L_k": sy2 * b * jac * phi / wmin,
        "L_sample": math.sqrt(sy2 * b * float(chi2.ppf(1.0 - delta_L, p))) * jac / wmin,
        "delta_L": delta_L,
    }


def lederer_terms(model) -> dict:
    """Quantities of Lederer et al. (2019) Thm 3.1 for an exact GP, in **original units** (inputs and targets).

    ``K̃ = σ_y²(K_n + diag(noise_n) + jitter)`` is the training matrix in target units, so
    ``‖K̃⁻¹‖₂ = 1/(σ_y² λ_min(K̃_n))`` and ``‖K̃⁻¹(y − m)‖₂ = ‖α_n‖/σ_y``.
    """
    p = model.exact_posterior
    lam_min = p.min_eigenvalue()
    if not lam_min > 0:
        raise NumericalError(
            f"lederer_terms: the training kernel matrix has smallest eigenvalue {lam_min:.3g} <= 0; "
            "refit with learn_additional_noise=True"
        )
    return {
        "kernel": model.kernel_name,
        "N": model.N,
        "lengthscale": (p.lengthscale * model.x_width).tolist(),
        "outputscale": p.outputscale * model.y_scale**2,
        "norm_Kinv": 1.0 / (lam_min * model.y_scale**2),
        "norm_alpha": float(p.alpha.norm()) / model.y_scale,
        "max_k": p.outputscale * model.y_scale**2,
    }


def gp_lipschitz_delta(model, domain: Box, delta_L: float) -> tuple[float, dict]:
    """Thm 3.2's Lipschitz constant of a sample of the fitted prior (plus the basis part, δ_L split evenly)."""
    hp = model.hyperparameters
    diam = math.sqrt(sum(w * w for w in domain.widths))
    bc = basis_constants(model, delta_L / 2.0, domain)
    L = gp_sample_lipschitz(
        model.kernel_name,
        hp["lengthscale"],
        hp["outputscale"],
        diameter=diam,
        delta_L=delta_L / 2.0 if bc else delta_L,
    )
    if bc:
        L += bc["L_sample"]
    return L, {"diameter": diam, "delta_L": delta_L, "basis": bc}


#: λ₂ = −ρ''(0) of the normalised kernel profile ρ (second spectral moment): 1 for RBF, 5/3 for Matérn-5/2.
#: For every stationary kernel with finite λ₂, ``1 − ρ(q) ≤ ½ λ₂ q²`` (``1 − cos ωq ≤ ω²q²/2`` under the spectral
#: integral), so the kernel metric ``d_k = √(2s²(1 − ρ(q)))`` is at most ``√λ₂ · s · ‖x − x'‖/ℓ_min``.
_LAMBDA2 = {"rbf": 1.0, "matern52": 5.0 / 3.0}


def patched_modulus(model, domain: Box) -> tuple[float, dict]:
    """``κ`` with ``|s(x) − s(x')| ≤ κ ‖x − x'‖`` for the posterior SD s of an exact GP (the patched bound's ω(τ) = κτ).

    ``|sd(e(x)) − sd(e(x'))| ≤ sd(e(x) − e(x'))`` for the posterior error e. Stationary part: its posterior variance
    of a difference is at most the prior one, ``d_k² ≤ λ₂ s² ‖x − x'‖²/ℓ_min²``. With an explicit basis
    ``σ_y φᵀβ``: ``Var(a + b) ≤ 2 Var a + 2 Var b`` and the basis difference has posterior variance
    ``σ_y² Δφᵀ M⁻¹ Δφ ≤ σ_y² λ_max(M⁻¹) J² ‖x − x'‖²/w_min²`` (M⁻¹ the coefficients' posterior covariance,
    J = sup ‖∂φ/∂z‖_F over the image of X, w the data widths).
    """
    hp = model.hyperparameters
    lmin = float(min(hp["lengthscale"]))
    s = math.sqrt(float(hp["outputscale"]))
    k_stat = math.sqrt(_LAMBDA2[model.kernel_name]) * s / lmin
    post = model.exact_posterior
    info = {"stationary": k_stat, "lambda2": _LAMBDA2[model.kernel_name]}
    if getattr(post, "basis", None) is None:
        return k_stat, info
    from ..learners.kernels import basis_jacobian_bound

    lo, hi = domain.tensors(dtype=torch.float64)
    zc = [(v - model.x_low) / model.x_width - 0.5 for v in (lo, hi)]
    _, jac = basis_jacobian_bound(torch.maximum(zc[0].abs(), zc[1].abs()), post.basis[0])
    Minv = torch.cholesky_inverse(post.LM)
    lam = float(torch.linalg.eigvalsh(0.5 * (Minv + Minv.T))[-1])
    k_basis = model.y_scale * math.sqrt(lam) * jac / float(model.x_width.min())
    info.update({"basis": k_basis, "basis_lambda_max_Minv": lam, "basis_jacobian": jac})
    return math.sqrt(2.0) * math.hypot(k_stat, k_basis), info


def mean_lipschitz_rkhs(model, domain: Box) -> tuple[float, dict]:
    """A Lipschitz constant of the posterior mean μ on the domain box from the reproducing property (exact GP).

    The stationary part ``μ_s = Σ_j α_j k(·, z_j)`` lies in the kernel's RKHS with ``‖μ_s‖²_H = αᵀKα`` (K without
    noise or jitter), and ``∂_i μ_s(z) = ⟨μ_s, ∂_i k(z, ·)⟩_H``, so for a unit direction v
    ``|v·∇μ_s(z)| ≤ ‖μ_s‖_H √(vᵀ ∇∇'k(z, z) v) = ‖μ_s‖_H √(λ₂ s²) ‖D⁻¹v‖ ≤ ‖μ_s‖_H √λ₂ s/ℓ_min`` at every z
    (∇∇'k(z, z) = λ₂ s² D⁻², D = diag ℓ, λ₂ the kernel's second spectral moment). ``αᵀKα ≤ yᵀK̃⁻¹y`` is set by the
    fit, not by ‖K̃⁻¹‖, so the constant does not blow up with the conditioning of K̃ as Lederer's
    ``L_k √N ‖K̃⁻¹y‖`` does. An explicit basis adds ``σ_y ‖w‖ J / w_min`` (w the coefficients' posterior mean,
    J = sup ‖∂φ/∂z‖_F over the image of X). A constant mean adds nothing."""
    post = model.exact_posterior
    K = kernel_matrix(post.kind, post.Z, post.Z, post.lengthscale, post.outputscale)
    a = post.alpha.to(torch.float64)
    norm_h = math.sqrt(max(float(a @ (K @ a)), 0.0))
    ls_x = post.lengthscale.to(torch.float64) * model.x_width.to(torch.float64)
    lam2 = _LAMBDA2[model.kernel_name]
    stat = model.y_scale * norm_h * math.sqrt(lam2 * post.outputscale) / float(ls_x.min())
    info = {"rkhs_norm_normalised": norm_h, "stationary": stat}
    total = stat
    if getattr(post, "basis", None) is not None:
        from ..learners.kernels import basis_jacobian_bound

        lo, hi = domain.tensors(dtype=torch.float64)
        zc = [(v - model.x_low) / model.x_width - 0.5 for v in (lo, hi)]
        _, jac = basis_jacobian_bound(torch.maximum(zc[0].abs(), zc[1].abs()), post.basis[0])
        basis = model.y_scale * float(post.basis_weights.norm()) * jac / float(model.x_width.min())
        info["basis"] = basis
        total += basis
    return total, info


def lederer_margin(
    model, *, grid, domain, delta, epsilon, bias_max: float = 0.0, patched: bool = False
) -> Margin:
    """The ``lederer`` margin (module docstring), or with ``patched=True`` the ``lederer-patched`` variant: the
    same cover, sample Lipschitz constant and δ split, with four changes — the kernel-metric modulus of s
    (:func:`patched_modulus`, ω(τ) = κτ instead of √(2τL_k(1 + N‖K̃⁻¹‖max k))), the two-sided normal quantile
    ``z(τ) = Φ⁻¹(1 − δ₁/(2·T·M(τ)))`` instead of √(2 log(M/δ₁)), the union over the T candidate τ paid
    (δ₁/T), so that choosing τ after seeing the bound is covered, and the mean's Lipschitz constant from the
    reproducing property (:func:`mean_lipschitz_rkhs`) where it is smaller than ``L_k √N ‖K̃⁻¹y‖``."""
    from scipy.stats import norm

    from ..learners.gp import GPModel, SparseGPModel

    if isinstance(model, SparseGPModel):
        raise ModelError(
            "lederer margin: Thm 3.1 bounds the exact GP posterior, and this is a sparse (variational) GP; "
            "refit with fit_gp(..., sparse=False) on fewer points, or use kind='paper' or 'beta'"
        )
    if not isinstance(model, GPModel):
        raise ModelError(
            f"lederer margin: needs an exact GP model, got {type(model).__name__}; use kind='paper' or 'none'"
        )
    t = lederer_terms(model)
    kern, ls, s2, N = t["kernel"], t["lengthscale"], t["outputscale"], t["N"]
    delta1 = delta_L = delta / 2.0
    # an explicit basis (R&W §2.7) is an independent GP part: its constants add (kernel sum, sample sum), and
    # Thm 3.2's δ_L is split evenly between the stationary sample and the basis coefficients
    bc = basis_constants(model, delta_L / 2.0, domain)
    L_k = kernel_lipschitz(kern, ls, s2) + (bc["L_k"] if bc else 0.0)
    if bc:
        t["max_k"] += bc["max_k"]
    L_mu = L_k * math.sqrt(N) * t["norm_alpha"]
    L_mu_rkhs, rkhs_info = mean_lipschitz_rkhs(model, domain) if patched else (None, None)
    if patched:  # two valid constants of the same μ: the smaller is valid
        L_mu = min(L_mu, L_mu_rkhs)
    L_mu_grid = max_grad_norm(model, grid)
    diam = math.sqrt(sum(w * w for w in domain.widths))
    L_delta = gp_sample_lipschitz(kern, ls, s2, diameter=diam, delta_L=delta_L / 2.0 if bc else delta_L)
    if bc:
        L_delta += bc["L_sample"]
    sd = model.predict(grid).sd.to(torch.float64)
    sd_max = float(sd.max())
    r = max(domain.widths)
    c_omega = 2.0 * L_k * (1.0 + N * t["norm_Kinv"] * t["max_k"])
    kappa, kappa_info = patched_modulus(model, domain) if patched else (None, None)
    best = None
    for e in torch.linspace(-24.0, -2.0, _TAU_GRID, dtype=torch.float64).tolist():
        tau = r * 10.0**e
        logM = log_covering_number(domain.widths, tau)
        if patched:  # log p with p = δ₁/(2 T M): the normal quantile from its log (M reaches 1e50)
            logp = math.log(delta1) - math.log(2.0 * _TAU_GRID) - logM
            z = float(norm.isf(math.exp(logp))) if logp > -700 else math.sqrt(-2.0 * logp)
            b = z * z
            omega = kappa * tau
        else:
            b = 2.0 * (logM - math.log(delta1))
            omega = math.sqrt(tau * c_omega)
        gamma = tau * (L_mu + L_delta) + math.sqrt(b) * omega
        bound = math.sqrt(b) * sd_max + gamma
        if best is None or bound < best[0]:
            best = (bound, tau, b, gamma, omega, logM)
    bound, tau, b, gamma, omega, logM = best
    sqb = math.sqrt(b)
    breakdown = {
        "tau": tau,
        "beta": b,
        "sqrt_beta": sqb,
        "gamma": gamma,
        "L_k": L_k,
        "L_mu": L_mu,
        "L_mu_grid": L_mu_grid,
        "L_mu_rkhs": L_mu_rkhs,
        "L_mu_rkhs_parts": rkhs_info,
        "L_delta": L_delta,
        "omega": omega,
        "norm_Kinv": t["norm_Kinv"],
        "norm_alpha": t["norm_alpha"],
        "max_k": t["max_k"],
        "delta": delta,
        "delta_thm31": delta1,
        "delta_L": delta_L,
        "log_covering": logM,
        "covering": "prod_i ceil(w_i sqrt(n) / (2 tau))",
        "sd_max": sd_max,
        "r_max_edge": r,
        "diameter": diam,
        "tau_grid": [r * 1e-24, r * 1e-2, _TAU_GRID],
        "tau_at_grid_edge": bool(tau <= r * 1e-24 * (1 + 1e-9) or tau >= r * 1e-2 * (1 - 1e-9)),
        "epsilon": epsilon,
        "estimator_bias": bias_max,
        "total": bound + bias_max + epsilon,
        "kernel": kern,
        "basis": bc,
        "N": N,
        "variant": "patched" if patched else "original",
        "patched_modulus": kappa_info,
        "quantile": (
            f"two-sided normal, union over the cover and the {_TAU_GRID} tau candidates"
            if patched
            else "Chernoff sqrt(2 log(M/delta_1))"
        ),
        "notes": [
            "Delta is assumed to be a sample of the fitted GP prior (hyper-parameters as fitted"
            + (
                "; with the explicit basis: the stationary GP plus a polynomial with N(0, b) coefficients, whose "
                "constants add to L_k, max k and the sample Lipschitz constant (delta_L split evenly)"
                if bc
                else ""
            )
            + ")",
            "delta split by a union bound: delta/2 for Thm 3.1, delta/2 for the Lipschitz constant (Thm 3.2)",
            "Thm 3.1 needs zero-mean noise: with a biased estimator the GP learns Delta + bias, so the sup over "
            "the grid of C of the estimator's bias |b(x)| is added (|Delta - mu| <= |Delta + b - mu| + sup_C|b|)",
        ]
        + (
            [
                "Matern-5/2 has fewer than the 4 derivatives Thm 3.2 assumes; its proof needs only Lipschitz "
                "derivative kernels, which hold"
            ]
            if kern == "matern52"
            else []
        ),
    }
    return Margin(
        kind=MarginKind.LEDERER_PATCHED if patched else MarginKind.LEDERER,
        global_value=bound + bias_max + epsilon,
        breakdown=breakdown,
        heuristic=False,
        offset=gamma + bias_max + epsilon,
        sd_coefficient=sqb,
        model=model,
    )
