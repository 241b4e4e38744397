"""GP posteriors: the pure-torch factors in the normalised space (no gpytorch state is needed to predict) —
the cached exact posterior (``α = K̃⁻¹(y − c)``, ``L = chol(K̃)``), the whitened variational posterior of the
sparse GP and the closed-form optimal variational distribution for a Gaussian likelihood — and the fitted
models :class:`GPModel` / :class:`SparseGPModel` around them (normalisation, prediction, save/load; fit
them with :func:`ddscbf_gp.learners.gp.fit_gp`).

Prediction evaluates ``k(x, X)`` once: ``mean = m + k α``, ``var = k(x,x) − ‖L⁻¹k‖²`` (clamped ≥ 0).
The fitted models hold no gpytorch state that is needed for prediction; ``save``/``load`` use a plain
dict of tensors and primitives (``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..errors import ModelError
from ..provenance import plain
from .base import (
    FILE_VERSION,
    Prediction,
    check_hash,
    check_model_version,
    check_query,
    fit_threads,
    load_dict,
    save_atomic,
)
from .kernels import (
    basis_features,
    basis_mean_hessian,
    basis_name,
    kernel_matrix,
    rbf_mean_hessian,
    rbf_mean_hessian_direct,
    robust_cholesky,
)

__all__ = [
    "GPModel",
    "SparseGPModel",
    "ExactPosterior",
    "SparsePosterior",
    "optimal_q",
    "FORMAT_EXACT",
    "FORMAT_SPARSE",
]

FORMAT_EXACT = "ddscbf_gp.GPModel"
FORMAT_SPARSE = "ddscbf_gp.SparseGPModel"


class ExactPosterior:
    """Cached exact posterior in normalised space: ``Z (N, n)``, ``y (N,)``, ``noise (N,)`` variances.

    With an explicit basis ``(degree, b)`` (R&W §2.7; the prior kernel is ``k + b φ(z)ᵀφ(z')``) the posterior
    is computed in the form of R&W eq. 2.41 with ``B = b I``: only ``K_y = K + diag(noise)`` is factorised
    (``L``), ``B_Φ = L⁻¹Φ``, ``M = I/b + B_Φᵀ B_Φ`` (``L_M``), the coefficients' posterior mean
    ``w = M⁻¹ ΦᵀK_y⁻¹(y − c)`` and ``α = K_y⁻¹(y − c − Φw)`` (= K̃⁻¹(y − c), Woodbury), so that
    ``mean = c + k(z, Z)α + φ(z)ᵀw`` and ``var = k(z, z) − ‖L⁻¹k‖² + ‖L_M⁻¹(φ(z) − B_Φᵀ L⁻¹k)‖²``. The
    alternative, factorising K̃ with the b ΦΦᵀ term in it, loses the small variances to cancellation against
    b‖φ‖² ~ 10³ and makes K̃ 10²× worse conditioned (it stalled L-BFGS short of convergence).
    """

    def __init__(
        self, kind, Z, y, noise, lengthscale, outputscale, constant, *, jitter: float | None, basis=None
    ):
        self.kind, self.Z, self.y, self.noise = kind, Z, y, noise
        self.lengthscale, self.outputscale, self.constant = lengthscale, float(outputscale), float(constant)
        self.basis = None if basis is None or int(basis[0]) < 0 else (int(basis[0]), float(basis[1]))
        K = kernel_matrix(kind, Z, Z, lengthscale, self.outputscale)
        Kt = K + torch.diag(noise)
        if jitter is None:
            L, jitter, esc = robust_cholesky(Kt, what="training kernel matrix K̃ = K + diag(noise)")
        else:
            esc = 0
            Kj = Kt + jitter * torch.eye(Kt.shape[0], dtype=Kt.dtype) if jitter > 0 else Kt
            L, _, _ = robust_cholesky(Kj, what="training kernel matrix K̃ = K + diag(noise) (saved jitter)")
        # K_y (the stationary part with noise); with a basis λ_min(K_y) ≤ λ_min(K̃), so 1/λ_min(K_y) bounds ‖K̃⁻¹‖
        self.Ktilde = Kt if jitter == 0 else Kt + jitter * torch.eye(Kt.shape[0], dtype=Kt.dtype)
        self.L, self.jitter, self.escalations = L, float(jitter), esc
        r = (y - self.constant).unsqueeze(-1)
        self.Phi = self.B = self.LM = self.basis_weights = None
        if self.basis:
            self.Phi = basis_features(Z, self.basis[0])
            self.B = torch.linalg.solve_triangular(L, self.Phi, upper=False)  # L⁻¹Φ (N, p)
            p = self.Phi.shape[1]
            Mm = torch.eye(p, dtype=torch.float64) / self.basis[1] + self.B.T @ self.B
            self.LM, _, _ = robust_cholesky(0.5 * (Mm + Mm.T), what="basis matrix I/b + ΦᵀK_y⁻¹Φ")
            g = self.B.T @ torch.linalg.solve_triangular(L, r, upper=False)  # ΦᵀK_y⁻¹r (p, 1)
            self.basis_weights = torch.cholesky_solve(g, self.LM).squeeze(-1)
            r = r - (self.Phi @ self.basis_weights).unsqueeze(-1)
        self.alpha = torch.cholesky_solve(r, L).squeeze(-1)
        self._lam_min: float | None = None

    def min_eigenvalue(self) -> float:
        """λ_min of the training matrix K_y (computed once; ‖K̃⁻¹‖₂ ≤ 1/λ_min for the Lederer margin, with
        equality without a basis)."""
        if self._lam_min is None:
            self._lam_min = float(torch.linalg.eigvalsh(self.Ktilde)[0])
        return self._lam_min

    def mean(self, z: Tensor) -> Tensor:
        m = (
            self.constant
            + kernel_matrix(self.kind, z, self.Z, self.lengthscale, self.outputscale) @ self.alpha
        )
        if self.basis:
            m = m + basis_features(z, self.basis[0]) @ self.basis_weights.to(z.dtype)
        return m

    def mean_var(self, z: Tensor) -> tuple[Tensor, Tensor]:
        k = kernel_matrix(self.kind, z, self.Z, self.lengthscale, self.outputscale)
        mean = self.constant + k @ self.alpha
        v = torch.linalg.solve_triangular(self.L, k.T, upper=False)
        var = self.outputscale - (v * v).sum(0)
        if self.basis:
            phi = basis_features(z.to(torch.float64), self.basis[0])
            mean = mean + phi @ self.basis_weights
            R = torch.linalg.solve_triangular(self.LM, phi.T - self.B.T @ v, upper=False)  # L_M⁻¹R (p, B)
            var = var + (R * R).sum(0)
        return mean, var.clamp_min(0.0)


class SparsePosterior:
    """Whitened variational posterior: inducing ``Zi (M, n)``, ``q(v) = N(m, C Cᵀ)``, ``u = L_Z v``."""

    def __init__(self, kind, Zi, m, C, lengthscale, outputscale, constant, *, jitter: float):
        self.kind, self.Zi, self.m, self.C = kind, Zi, m, C
        self.lengthscale, self.outputscale, self.constant = lengthscale, float(outputscale), float(constant)
        Kzz = kernel_matrix(kind, Zi, Zi, lengthscale, self.outputscale)
        Kzz = Kzz + jitter * torch.eye(Kzz.shape[0], dtype=Kzz.dtype)
        self.L, extra, self.escalations = robust_cholesky(Kzz, what="inducing-point kernel matrix K_ZZ")
        self.jitter = float(jitter) + extra

    def _interp(self, z: Tensor) -> Tensor:
        k = kernel_matrix(self.kind, z, self.Zi, self.lengthscale, self.outputscale)
        return torch.linalg.solve_triangular(self.L, k.T, upper=False)  # (M, B)

    def mean(self, z: Tensor) -> Tensor:
        return self.constant + self._interp(z).T @ self.m

    def mean_var(self, z: Tensor) -> tuple[Tensor, Tensor]:
        A = self._interp(z)
        mean = self.constant + A.T @ self.m
        CA = self.C.T @ A
        var = (self.outputscale - (A * A).sum(0) + (CA * CA).sum(0)).clamp_min(0.0)
        return mean, var


def optimal_q(kind, Zi, Z, y, noise, ls, os_, const, L) -> tuple[Tensor, Tensor]:
    """Closed-form optimal whitened q(v) = N(m, C Cᵀ) for a Gaussian likelihood with variances ``noise``.

    ``P = I + A Λ⁻¹ Aᵀ`` with ``A = L⁻¹ K_ZX``; ``S = P⁻¹``, ``m = P⁻¹ A Λ⁻¹ (y − c)``. Accumulated
    in chunks of 4096 data points (O(N M²)).
    """
    M = Zi.shape[0]
    P = torch.eye(M, dtype=torch.float64)
    rhs = torch.zeros(M, dtype=torch.float64)
    for s in range(0, Z.shape[0], 4096):
        k = kernel_matrix(kind, Zi, Z[s : s + 4096], ls, os_)
        A = torch.linalg.solve_triangular(L, k, upper=False)
        Aw = A / noise[s : s + 4096]
        P = P + Aw @ A.T
        rhs = rhs + Aw @ (y[s : s + 4096] - const)
    LP, _, _ = robust_cholesky(0.5 * (P + P.T), what="variational precision I + A Λ⁻¹ Aᵀ")
    m = torch.cholesky_solve(rhs.unsqueeze(-1), LP).squeeze(-1)
    S = torch.cholesky_inverse(LP)
    C, _, _ = robust_cholesky(0.5 * (S + S.T), what="variational covariance S")
    return m, C


# --------------------------------------------------------------------------------------------
# The fitted models
# --------------------------------------------------------------------------------------------


class _GPBase:
    """Shared normalisation, prediction and bookkeeping of the exact and sparse GP models."""

    is_sparse: bool = False

    def mean_hessian(self, x: Tensor) -> Tensor | None:
        """``∇²μ(x) (B, n, n)`` in closed form where the model has one (an exact RBF GP), else None (autograd)."""
        return None

    @classmethod
    def _from_saved(cls, d: dict, post):
        """Rebuild a model from the dict written by ``save`` and its posterior."""
        return cls(posterior=post, **{k: d[k] for k in _MODEL_KEYS})

    def __init__(
        self,
        *,
        posterior,
        kernel_name: str,
        mean_kind: str,
        x_low: Tensor,
        x_width: Tensor,
        y_offset: float,
        y_scale: float,
        additional_noise: float,
        N: int,
        data_hash: str,
        fit_seconds: float,
        fit_info: dict,
        jitter_escalations: int,
    ) -> None:
        self._post = posterior
        self.kernel_name = kernel_name
        self.mean_kind = mean_kind
        self.x_low, self.x_width = x_low, x_width
        self.y_offset, self.y_scale = float(y_offset), float(y_scale)
        self.additional_noise_normalised = float(additional_noise)
        self.n = int(x_low.shape[0])
        self.N = int(N)
        self.data_hash = data_hash
        self.fit_seconds = float(fit_seconds)
        self.fit_info = dict(fit_info)
        self.jitter_escalations = int(jitter_escalations)
        self._gp_module = None  # the fitted gpytorch module, kept only in the fitting process
        self._gp_likelihood = None

    def __repr__(self) -> str:
        extra = f", inducing={self._post.Zi.shape[0]}" if self.is_sparse else ""
        conv = self.fit_info.get("converged")
        conv_s = "" if conv is None else f", converged={conv}"
        return (
            f"{type(self).__name__}(kernel={self.kernel_name!r}, mean={self.mean_kind!r}, n={self.n}, N={self.N}"
            f"{extra}{conv_s}, fit_seconds={self.fit_seconds:.3g})"
        )

    # -- normalisation ------------------------------------------------------------------------
    def _to_z(self, x: Tensor) -> Tensor:
        return (x - self.x_low) / self.x_width

    @property
    def hyperparameters(self) -> dict:
        """Hyper-parameters in original units (and normalised), JSON-serialisable."""
        ls_n = self._post.lengthscale
        return {
            "kernel": self.kernel_name,
            "mean": self.mean_kind,
            "lengthscale": (ls_n * self.x_width).tolist(),
            "lengthscale_normalised": ls_n.tolist(),
            "outputscale": self._post.outputscale * self.y_scale**2,
            "outputscale_normalised": self._post.outputscale,
            "mean_constant": self.y_offset + self.y_scale * self._post.constant,
            "basis": _basis_name(self._post),
            "basis_variance_normalised": self._post.basis[1] if getattr(self._post, "basis", None) else None,
            "additional_noise": self.additional_noise_normalised * self.y_scale**2,
            "additional_noise_normalised": self.additional_noise_normalised,
            "jitter_normalised": self._post.jitter,
            "x_low": self.x_low.tolist(),
            "x_width": self.x_width.tolist(),
            "y_offset": self.y_offset,
            "y_scale": self.y_scale,
        }

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, x: Tensor) -> Prediction:
        """Latent posterior mean and SD at ``x (B, n)``: ``Prediction(mean (B,), sd (B,))``.

        Observation noise is not included. Runs under ``no_grad`` on the cached factors; the output
        dtype follows ``x`` (computations are float64).
        """
        x, dt = check_query(x, self.n)
        with torch.no_grad():
            m, v = self._post.mean_var(self._to_z(x))
        return Prediction(mean=(self.y_offset + self.y_scale * m).to(dt), sd=(self.y_scale * v.sqrt()).to(dt))

    def mean(self, x: Tensor) -> Tensor:
        """Posterior mean μ(x) ``(B,)`` at ``x (B, n)``, differentiable through autograd (∇μ, ∇²μ)."""
        xx, dt = check_query(x, self.n)  # .to(float64) keeps the autograd graph
        return (self.y_offset + self.y_scale * self._post.mean(self._to_z(xx))).to(dt)

    def __call__(self, x: Tensor) -> Prediction:
        return self.predict(x)

    def summary(self) -> dict:
        return {
            "learner": "sparse_gp" if self.is_sparse else "gp",
            "kernel": self.kernel_name,
            "mean": self.mean_kind,
            "n": self.n,
            "N": self.N,
            "data_hash": self.data_hash,
            "fit_seconds": self.fit_seconds,
            "jitter_escalations": self.jitter_escalations,
            "hyperparameters": self.hyperparameters,
            "fit_info": self.fit_info,
        }

    to_dict = summary

    def reference_predict(self, x: Tensor) -> Prediction:
        """gpytorch's own latent posterior at ``x (B, n)`` (for tests); only in the fitting process."""
        if self._gp_module is None:
            raise ModelError(
                "reference_predict: this model holds no gpytorch module (loaded from a file, or fitted with an "
                "explicit basis, which gpytorch's reference model lacks); use predict(), or refit with basis='none'"
            )
        import gpytorch

        x, dt = check_query(x, self.n)
        mod = self._gp_module
        mod.eval()
        self._gp_likelihood.eval()
        with (
            torch.no_grad(),
            gpytorch.settings.max_cholesky_size(10**9),
            gpytorch.settings.fast_pred_var(False),
        ):
            f = mod(self._to_z(x))
            m, v = f.mean, f.variance
        return Prediction(mean=(self.y_offset + self.y_scale * m).to(dt), sd=(self.y_scale * v.sqrt()).to(dt))

    def _base_dict(self, fmt: str) -> dict:
        from .. import __version__

        return {
            "format": fmt,
            "version": FILE_VERSION,
            "ddscbf_gp_version": __version__,
            "kernel_name": self.kernel_name,
            "mean_kind": self.mean_kind,
            "x_low": self.x_low.clone(),
            "x_width": self.x_width.clone(),
            "y_offset": self.y_offset,
            "y_scale": self.y_scale,
            "additional_noise": self.additional_noise_normalised,
            "lengthscale": self._post.lengthscale.clone(),
            "outputscale": self._post.outputscale,
            "constant": self._post.constant,
            "N": self.N,
            "data_hash": self.data_hash,
            "fit_seconds": self.fit_seconds,
            "jitter_escalations": self.jitter_escalations,
            "fit_info": plain(self.fit_info, keep_tensors=True),
        }


def _basis_name(post) -> str:
    b = getattr(post, "basis", None)
    return basis_name(None if b is None else b[0])


#: the constructor fields of a saved model (``_from_saved``); the file also holds the hyper-parameters
_MODEL_KEYS = (
    "kernel_name",
    "mean_kind",
    "x_low",
    "x_width",
    "y_offset",
    "y_scale",
    "additional_noise",
    "N",
    "data_hash",
    "fit_seconds",
    "fit_info",
    "jitter_escalations",
)
_SAVED_KEYS = _MODEL_KEYS + ("lengthscale", "outputscale", "constant")


class GPModel(_GPBase):
    """A fitted exact GP (use :func:`fit_gp`). Attributes: ``kernel_name``, ``n``, ``N``,
    ``hyperparameters`` (dict, original units), ``jitter_escalations``, ``fit_seconds``,
    ``data_hash``, ``fit_info``."""

    is_sparse = False

    @property
    def exact_posterior(self) -> ExactPosterior:
        """The cached exact posterior in normalised space (read it, do not change it; e.g. the Lederer margin's
        ‖K̃⁻¹‖ and ‖α‖ in :mod:`ddscbf_gp.margins.lederer`)."""
        return self._post

    def mean_hessian(self, x: Tensor, *, direct: bool = False) -> Tensor | None:
        """``∇²μ(x) (B, n, n)`` of the posterior mean at ``x (B, n)`` in closed form (RBF kernel), else None.

        ``μ(x) = y_off + y_scale (c + Σ_i α_i k(z, Z_i) + φ(z)ᵀw)`` with ``z = (x − x_low)/x_width``, so
        ``∇²_x μ = y_scale W (∇²_z Σ_i α_i k_i + ∇²_z φᵀw) W``, ``W = diag(1/x_width)``. ``direct``: the
        reference form of the kernel term (:func:`~ddscbf_gp.learners.kernels.rbf_mean_hessian_direct`).
        """
        post = self._post
        if post.kind != "rbf":
            return None
        z = self._to_z(x.to(torch.float64))
        form = rbf_mean_hessian_direct if direct else rbf_mean_hessian
        Hz = form(z, post.Z, post.alpha, post.lengthscale, post.outputscale)
        if post.basis is not None:
            Hz = Hz + basis_mean_hessian(post.basis_weights, post.basis[0], z.shape[1]).to(z)
        w = 1.0 / self.x_width.to(z)
        return (self.y_scale * Hz * w[:, None] * w[None, :]).to(x.dtype)

    def posterior_factors(self) -> dict:
        """The cached exact posterior, for single-state fast paths (``ddscbf_gp.shield``); tensors are copies.

        In normalised space ``z = (x − x_low)/x_width``: ``Z (N, n)`` training inputs, ``alpha (N,) = K̃⁻¹(y − c)``,
        ``L (N, N)`` lower Cholesky factor of K̃, ``lengthscale (n,)``, ``outputscale``, ``constant`` c; and the
        affine maps back, so that ``μ(x) = y_offset + y_scale (c + k(z, Z) alpha)`` and
        ``s(x) = y_scale √(outputscale − ‖L⁻¹k(z, Z)‖²)`` as in :meth:`predict`. With an explicit basis
        (``basis = (degree, b)``, else None) the mean adds ``φ(z)ᵀ basis_weights`` and the variance
        ``‖LM⁻¹(φ(z) − Bᵀ L⁻¹k)‖²`` (``B = L⁻¹Φ``, :class:`ExactPosterior`).
        """
        p = self._post
        return {
            "kernel": self.kernel_name,
            "Z": p.Z.clone(),
            "alpha": p.alpha.clone(),
            "L": p.L.clone(),
            "lengthscale": p.lengthscale.clone(),
            "outputscale": p.outputscale,
            "constant": p.constant,
            "basis": p.basis,
            "basis_weights": None if p.basis is None else p.basis_weights.clone(),
            "B": None if p.basis is None else p.B.clone(),
            "LM": None if p.basis is None else p.LM.clone(),
            "x_low": self.x_low.clone(),
            "x_width": self.x_width.clone(),
            "y_offset": self.y_offset,
            "y_scale": self.y_scale,
        }

    def to_dict(self, fmt: str = FORMAT_EXACT) -> dict:
        """The model as a plain dict of tensors/primitives (what :meth:`save` writes; :meth:`from_dict` reads it)."""
        d = self._base_dict(fmt)
        d.update(
            {
                "Z": self._post.Z.clone(),
                "y": self._post.y.clone(),
                "noise": self._post.noise.clone(),
                "jitter": self._post.jitter,
                "basis": None if self._post.basis is None else list(self._post.basis),
            }
        )
        return d

    @classmethod
    def from_dict(cls, d: dict) -> GPModel:
        """The model of a :meth:`to_dict` dict (already version-checked).

        The posterior is refactorised with the intra-op thread count of the fit (``fit_info["threads"]``,
        1 by default): MKL's Cholesky differs in the last bits between thread counts (L by ~3e-12 on a
        2-core machine), and a reloaded model must predict bitwise what the fitted one did."""
        threads = (d.get("fit_info") or {}).get("threads")
        with fit_threads(threads if isinstance(threads, int) and threads >= 1 else None):
            post = ExactPosterior(
                d["kernel_name"],
                d["Z"],
                d["y"],
                d["noise"],
                d["lengthscale"],
                d["outputscale"],
                d["constant"],
                jitter=float(d["jitter"]),
                basis=d.get("basis"),
            )
        return cls._from_saved(d, post)

    def save(self, path) -> None:
        """Write the model as a plain dict of tensors/primitives (``torch.save``)."""
        save_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path, *, data_hash: str | None) -> GPModel:
        """Load a model saved by :meth:`save`; ``data_hash`` (or ``None`` to skip the check) must match
        the hash of the data the model was fitted on, else :class:`ModelError` names both hashes."""
        d = load_dict(path, FORMAT_EXACT)
        check_model_version(path, d, _SAVED_KEYS + ("Z", "y", "noise", "jitter"))
        check_hash(d["data_hash"], data_hash, path)
        return cls.from_dict(d)


class SparseGPModel(_GPBase):
    """A fitted variational (sparse) GP (use :func:`fit_gp` with ``N > sparse_threshold`` or
    ``sparse=True``); same API as :class:`GPModel`. ``inducing`` is the number of inducing points."""

    is_sparse = True

    @property
    def inducing(self) -> int:
        return int(self._post.Zi.shape[0])

    def save(self, path) -> None:
        d = self._base_dict(FORMAT_SPARSE)
        d.update(
            {
                "Zi": self._post.Zi.clone(),
                "m": self._post.m.clone(),
                "C": self._post.C.clone(),
                "jitter": self._post.jitter,
            }
        )
        save_atomic(d, path)

    @classmethod
    def load(cls, path, *, data_hash: str | None) -> SparseGPModel:
        d = load_dict(path, FORMAT_SPARSE)
        check_model_version(path, d, _SAVED_KEYS + ("Zi", "m", "C", "jitter"))
        check_hash(d["data_hash"], data_hash, path)
        post = SparsePosterior(
            d["kernel_name"],
            d["Zi"],
            d["m"],
            d["C"],
            d["lengthscale"],
            d["outputscale"],
            d["constant"],
            jitter=float(d["jitter"]),
        )
        return cls._from_saved(d, post)
