"""Gaussian-process learner of Δ(x) = ½ tr(b bᵀ ∇²h) from noisy pointwise estimates.

Pipeline (DESIGN.md §3):

1. Normalise: inputs to the unit cube with the data's per-dimension min/max, targets by their
   sample SD (and centred when the prior mean is ``"constant"``); the standard errors are divided
   by the same SD, so the noise variances stay consistent.
2. Fit an exact gpytorch ``ExactGP`` (float64, ``FixedNoiseGaussianLikelihood(noise=se², learn_
   additional_noise=True)``, ARD RBF or Matérn-5/2 in a ``ScaleKernel``) by the exact marginal
   likelihood: Adam from ``restarts`` initial lengthscales (the first at 0.3 in the unit cube, the
   others log-uniform in [0.05, 2], from a seeded ``torch.Generator``); the best final MLL is kept.
   Training runs under ``gpytorch.settings.max_cholesky_size(10**9)`` (exact Cholesky, no CG).
3. Build a pure-torch cached posterior: ``α = K̃⁻¹(y − m)``, ``L = chol(K̃)``, so ``predict(x)``
   evaluates ``k(x, X)`` once: ``mean = m + k α``, ``var = k(x,x) − ‖L⁻¹k‖²`` (clamped ≥ 0).
   The Cholesky escalates jitter (1e-10·mean diag, ×10, six tries) and raises
   :class:`~ddscbf_gp.errors.NumericalError` if it still fails.

For ``N > sparse_threshold`` (or ``sparse=True``) a variational GP (``ApproximateGP`` +
``VariationalStrategy`` (whitened) + ``CholeskyVariationalDistribution``, learned inducing
locations) is trained by minibatch Adam on the ELBO with the heteroscedastic
``FixedNoiseGaussianLikelihood`` (per-batch noise passed as ``noise=``); its hyper-parameters start
from an exact fit on a seeded subset, and after training the variational distribution is set to
its closed-form optimum for the final hyper-parameters and inducing points (exact for a Gaussian
likelihood). Prediction is again pure torch.

The fitted models hold no gpytorch state that is needed for prediction; ``save``/``load`` use a
plain dict of tensors and primitives (``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from .._checks import check_finite
from .._threads import torch_threads as fit_threads
from ..errors import ConfigError, DataError, FitWarning, FormatError, ModelError, NumericalError, ShapeError

__all__ = [
    "Prediction",
    "GPModel",
    "SparseGPModel",
    "fit_gp",
    "data_hash",
    "KERNELS",
    "MEANS",
]

KERNELS = ("rbf", "matern52")
MEANS = ("constant", "zero")

_FORMAT_EXACT = "ddscbf_gp.GPModel"
_FORMAT_SPARSE = "ddscbf_gp.SparseGPModel"
_FILE_VERSION = 1

#: Lengthscale bounds in the normalised (unit-cube) input space.
LENGTHSCALE_BOUNDS = (5e-3, 1e2)
#: Lower bound of the learned additional noise variance, relative to the standardised target variance.
ADDITIONAL_NOISE_FLOOR = 1e-8
#: Jitter escalation: first jitter relative to the mean diagonal, growth factor, number of tries.
JITTER_START, JITTER_GROWTH, JITTER_TRIES = 1e-10, 10.0, 6
#: Jitter added to K_ZZ of the sparse model (standardised units), also given to gpytorch's strategy.
SPARSE_JITTER = 1e-8
#: Sparse path: size of the seeded subset whose exact fit initialises the hyper-parameters, and its Adam steps.
SPARSE_INIT_SUBSET, SPARSE_INIT_ITERS = 300, 100

_SQRT5 = math.sqrt(5.0)


# --------------------------------------------------------------------------------------------
# Shared helpers (used by mlp.py and margins.py too)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Prediction:
    """A learner's prediction at ``B`` points.

    ``mean``: ``(B,)`` Δ̂(x) = μ(x). ``sd``: ``(B,)`` posterior SD s(x) of the latent function
    (observation noise not included), or ``None`` for learners without uncertainty (the MLP).
    """

    mean: Tensor
    sd: Tensor | None

    def __repr__(self) -> str:
        return f"Prediction(B={int(self.mean.shape[0])}, sd={'yes' if self.sd is not None else 'none'})"

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.detach().cpu().tolist(),
            "sd": None if self.sd is None else self.sd.detach().cpu().tolist(),
        }


def data_hash(X: Tensor, y: Tensor, se: Tensor | None = None) -> str:
    """SHA-256 (hex) of the float64 bytes of ``X (N, n)``, ``y (N,)`` and ``se (N,)``.

    The shapes are hashed first (``"N,n;"``), so a reshaped array does not collide. ``se=None``
    (the MLP, which is trained without standard errors) hashes ``X`` and ``y`` only.
    """
    h = hashlib.sha256()
    X = torch.as_tensor(X)
    h.update(f"{tuple(X.shape)};".encode())
    for t in (X, y, se):
        if t is None:
            continue
        arr = torch.as_tensor(t).detach().to(device="cpu", dtype=torch.float64).contiguous()
        h.update(arr.numpy().tobytes())
    return h.hexdigest()


def _as_f64(t, name: str) -> Tensor:
    if not isinstance(t, torch.Tensor):
        try:
            t = torch.as_tensor(t, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{name}: cannot be converted to a float64 tensor ({exc})") from exc
    return t.detach().to(dtype=torch.float64).clone()


def _check_finite_data(t: Tensor, name: str) -> None:
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).sum())
        raise DataError(
            f"{name}: {bad} non-finite entries (NaN or inf) in the training data; "
            "drop or re-estimate those points before fitting"
        )


def _validate_training_data(X, y, se, *, need_se: bool) -> tuple[Tensor, Tensor, Tensor | None]:
    """Shapes ``X (N, n)``, ``y (N,)``, ``se (N,)``; finiteness; ``se > 0``; enough points; non-constant y."""
    X = _as_f64(X, "X")
    y = _as_f64(y, "y")
    if X.ndim != 2:
        raise ShapeError(f"X: got shape {tuple(X.shape)}, expected (N, n); pass a batch of states")
    N, n = X.shape
    if y.ndim != 1 or y.shape[0] != N:
        raise ShapeError(
            f"y: got shape {tuple(y.shape)}, expected ({N},) to match X of shape {tuple(X.shape)}"
        )
    if se is not None or need_se:
        if se is None:
            raise ShapeError(f"se: missing, expected a tensor of shape ({N},) of standard errors")
        se = _as_f64(se, "se")
        if se.ndim != 1 or se.shape[0] != N:
            raise ShapeError(
                f"se: got shape {tuple(se.shape)}, expected ({N},) to match X of shape {tuple(X.shape)}"
            )
    _check_finite_data(X, "X")
    _check_finite_data(y, "y")
    if se is not None:
        _check_finite_data(se, "se")
        if (se <= 0).any():
            k = int((se <= 0).sum())
            raise DataError(
                f"se: {k} standard errors are <= 0 (min {float(se.min()):.3g}); every estimate needs a "
                "positive standard error (sample SD / sqrt(n))"
            )
    need = 2 * n + 1
    if N < need:
        raise ModelError(
            f"too few points for the kernel: got N={N} training points in n={n} dimensions, need at "
            f"least 2n+1={need} (ARD lengthscales, scale, mean and noise are fitted); sample more points"
        )
    if float(y.std()) == 0.0 or not math.isfinite(float(y.std())):
        raise ModelError(
            f"y: the {N} targets are constant (all equal to {float(y[0]):.6g}); a GP/MLP cannot be "
            "standardised or fitted to constant data — check the estimator output"
        )
    width = X.max(dim=0).values - X.min(dim=0).values
    if (width <= 0).any():
        dims = [int(i) for i in torch.nonzero(width <= 0).reshape(-1)]
        raise ModelError(
            f"X: input dimension(s) {dims} are constant across the {N} points; their lengthscale cannot "
            "be learned — sample the points over the whole set"
        )
    return X, y, se


def _check_query(x, n: int, name: str = "x") -> tuple[Tensor, torch.dtype]:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim != 2 or x.shape[1] != n:
        raise ShapeError(
            f"{name}: got shape {tuple(x.shape)}, expected (B, {n}); pass a batch of states, e.g. x.reshape(-1, {n})"
        )
    check_finite(x, name)
    out_dtype = x.dtype if x.is_floating_point() else torch.float64
    return x.to(torch.float64), out_dtype


def _save_atomic(d: dict, path) -> None:
    """``torch.save`` of a model dict through an atomic, umask-respecting write (no half-written model files)."""
    import io

    from ..provenance import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(d, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def _check_hash(saved: str, expected: str | None, path) -> None:
    if expected is not None and saved != expected:
        raise ModelError(
            f"{path}: the model was fitted on data with hash {saved}, but the data given has hash "
            f"{expected}; refit the model on this dataset or load the file that belongs to it"
        )


def _load_dict(path, expected_format: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise ModelError(f"{path}: no such model file")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad model file
        raise ModelError(f"{path}: not a ddscbf-gp model file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(d, dict) or "format" not in d:
        raise ModelError(f"{path}: not a ddscbf-gp model file (no 'format' entry)")
    if d["format"] != expected_format:
        raise ModelError(
            f"{path}: holds a {d['format']!r}, expected {expected_format!r}; use "
            "ddscbf_gp.learners.load_model(path, data_hash=...) to load any learner"
        )
    _check_model_version(path, d)
    return d


def _check_model_version(path, d: dict, required: tuple[str, ...] = ()) -> None:
    """A model file from another package version/format: one message naming both versions (never a KeyError)."""
    from .. import __version__

    theirs = d.get("ddscbf_gp_version", "unknown (before 0.1.0 files recorded it)")
    missing = [k for k in required if k not in d]
    try:
        version = int(d.get("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != _FILE_VERSION or missing:
        what = f"model file version {d.get('version')}" + (f", lacking {missing}" if missing else "")
        raise FormatError(
            f"{path}: written by ddscbf-gp {theirs} ({what}); this is ddscbf-gp {__version__}, which reads model "
            f"file version {_FILE_VERSION}: refit the model with this version (ddscbf-gp fit ...)"
        )


# --------------------------------------------------------------------------------------------
# Kernels in pure torch (normalised space) and the robust Cholesky
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Pure-torch posteriors (normalised space)
# --------------------------------------------------------------------------------------------


class _ExactPosterior:
    """Cached exact posterior in normalised space: ``Z (N, n)``, ``y (N,)``, ``noise (N,)`` variances."""

    def __init__(self, kind, Z, y, noise, lengthscale, outputscale, constant, *, jitter: float | None):
        self.kind, self.Z, self.y, self.noise = kind, Z, y, noise
        self.lengthscale, self.outputscale, self.constant = lengthscale, float(outputscale), float(constant)
        K = kernel_matrix(kind, Z, Z, lengthscale, self.outputscale)
        Kt = K + torch.diag(noise)
        if jitter is None:
            L, jitter, esc = robust_cholesky(Kt, what="training kernel matrix K̃ = K + diag(noise)")
        else:
            esc = 0
            Kj = Kt + jitter * torch.eye(Kt.shape[0], dtype=Kt.dtype) if jitter > 0 else Kt
            L, _, _ = robust_cholesky(Kj, what="training kernel matrix K̃ = K + diag(noise) (saved jitter)")
        self.Ktilde = Kt if jitter == 0 else Kt + jitter * torch.eye(Kt.shape[0], dtype=Kt.dtype)
        self.L, self.jitter, self.escalations = L, float(jitter), esc
        self.alpha = torch.cholesky_solve((y - self.constant).unsqueeze(-1), L).squeeze(-1)

    def mean(self, z: Tensor) -> Tensor:
        return (
            self.constant
            + kernel_matrix(self.kind, z, self.Z, self.lengthscale, self.outputscale) @ self.alpha
        )

    def mean_var(self, z: Tensor) -> tuple[Tensor, Tensor]:
        k = kernel_matrix(self.kind, z, self.Z, self.lengthscale, self.outputscale)
        mean = self.constant + k @ self.alpha
        v = torch.linalg.solve_triangular(self.L, k.T, upper=False)
        var = (self.outputscale - (v * v).sum(0)).clamp_min(0.0)
        return mean, var


class _SparsePosterior:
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


# --------------------------------------------------------------------------------------------
# Public models
# --------------------------------------------------------------------------------------------


class _GPBase:
    """Shared normalisation, prediction and bookkeeping of the exact and sparse GP models."""

    is_sparse: bool = False

    @classmethod
    def _from_saved(cls, d: dict, post):
        """Rebuild a model from the dict written by ``save`` and its posterior."""
        keys = (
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
        return cls(posterior=post, **{k: d[k] for k in keys})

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
        x, dt = _check_query(x, self.n)
        with torch.no_grad():
            m, v = self._post.mean_var(self._to_z(x))
        return Prediction(mean=(self.y_offset + self.y_scale * m).to(dt), sd=(self.y_scale * v.sqrt()).to(dt))

    def mean(self, x: Tensor) -> Tensor:
        """Posterior mean μ(x) ``(B,)`` at ``x (B, n)``, differentiable through autograd (∇μ, ∇²μ)."""
        xx, dt = _check_query(x, self.n)  # .to(float64) keeps the autograd graph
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
                "reference_predict: this model was loaded from a file and holds no gpytorch module; "
                "use predict(), or refit to compare against gpytorch"
            )
        import gpytorch

        x, dt = _check_query(x, self.n)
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
            "version": _FILE_VERSION,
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
            "fit_info": _plain(self.fit_info),
        }


_SAVED_KEYS = (
    "kernel_name",
    "mean_kind",
    "x_low",
    "x_width",
    "y_offset",
    "y_scale",
    "additional_noise",
    "lengthscale",
    "outputscale",
    "constant",
    "N",
    "data_hash",
    "fit_seconds",
    "jitter_escalations",
    "fit_info",
)


def _plain(obj):
    """Restrict a nested structure to what ``torch.load(weights_only=True)`` accepts."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (bool, int, float, str)) or obj is None:
        return obj
    if isinstance(obj, Tensor):
        return obj.detach().cpu().clone()
    return str(obj)


class GPModel(_GPBase):
    """A fitted exact GP (use :func:`fit_gp`). Attributes: ``kernel_name``, ``n``, ``N``,
    ``hyperparameters`` (dict, original units), ``jitter_escalations``, ``fit_seconds``,
    ``data_hash``, ``fit_info``."""

    is_sparse = False

    def lederer_terms(self) -> dict:
        """Quantities of Lederer et al. (2019) Thm 3.1 in **original units** (inputs and targets).

        ``K̃ = σ_y²(K_n + diag(noise_n) + jitter)`` is the training matrix in target units, so
        ``‖K̃⁻¹‖₂ = 1/(σ_y² λ_min(K̃_n))`` and ``‖K̃⁻¹(y − m)‖₂ = ‖α_n‖/σ_y``.
        """
        p = self._post
        if getattr(p, "lam_min", None) is None:
            p.lam_min = float(torch.linalg.eigvalsh(p.Ktilde)[0])
        lam_min = p.lam_min
        if not lam_min > 0:
            raise NumericalError(
                f"lederer_terms: the training kernel matrix has smallest eigenvalue {lam_min:.3g} <= 0; "
                "refit with learn_additional_noise=True"
            )
        return {
            "kernel": self.kernel_name,
            "N": self.N,
            "lengthscale": (p.lengthscale * self.x_width).tolist(),
            "outputscale": p.outputscale * self.y_scale**2,
            "norm_Kinv": 1.0 / (lam_min * self.y_scale**2),
            "norm_alpha": float(p.alpha.norm()) / self.y_scale,
            "max_k": p.outputscale * self.y_scale**2,
        }

    def posterior_factors(self) -> dict:
        """The cached exact posterior, for single-state fast paths (``ddscbf_gp.shield``); tensors are copies.

        In normalised space ``z = (x − x_low)/x_width``: ``Z (N, n)`` training inputs, ``alpha (N,) = K̃⁻¹(y − c)``,
        ``L (N, N)`` lower Cholesky factor of K̃, ``lengthscale (n,)``, ``outputscale``, ``constant`` c; and the
        affine maps back, so that ``μ(x) = y_offset + y_scale (c + k(z, Z) alpha)`` and
        ``s(x) = y_scale √(outputscale − ‖L⁻¹k(z, Z)‖²)`` as in :meth:`predict`.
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
            "x_low": self.x_low.clone(),
            "x_width": self.x_width.clone(),
            "y_offset": self.y_offset,
            "y_scale": self.y_scale,
        }

    def to_dict(self, fmt: str = _FORMAT_EXACT) -> dict:
        """The model as a plain dict of tensors/primitives (what :meth:`save` writes; :meth:`from_dict` reads it)."""
        d = self._base_dict(fmt)
        d.update(
            {
                "Z": self._post.Z.clone(),
                "y": self._post.y.clone(),
                "noise": self._post.noise.clone(),
                "jitter": self._post.jitter,
            }
        )
        return d

    @classmethod
    def from_dict(cls, d: dict) -> GPModel:
        """The model of a :meth:`to_dict` dict (already version-checked)."""
        post = _ExactPosterior(
            d["kernel_name"],
            d["Z"],
            d["y"],
            d["noise"],
            d["lengthscale"],
            d["outputscale"],
            d["constant"],
            jitter=float(d["jitter"]),
        )
        return cls._from_saved(d, post)

    def save(self, path) -> None:
        """Write the model as a plain dict of tensors/primitives (``torch.save``)."""
        _save_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path, *, data_hash: str | None) -> GPModel:
        """Load a model saved by :meth:`save`; ``data_hash`` (or ``None`` to skip the check) must match
        the hash of the data the model was fitted on, else :class:`ModelError` names both hashes."""
        d = _load_dict(path, _FORMAT_EXACT)
        _check_model_version(path, d, _SAVED_KEYS + ("Z", "y", "noise", "jitter"))
        _check_hash(d["data_hash"], data_hash, path)
        return cls.from_dict(d)


class SparseGPModel(_GPBase):
    """A fitted variational (sparse) GP (use :func:`fit_gp` with ``N > sparse_threshold`` or
    ``sparse=True``); same API as :class:`GPModel`. ``inducing`` is the number of inducing points."""

    is_sparse = True

    @property
    def inducing(self) -> int:
        return int(self._post.Zi.shape[0])

    def save(self, path) -> None:
        d = self._base_dict(_FORMAT_SPARSE)
        d.update(
            {
                "Zi": self._post.Zi.clone(),
                "m": self._post.m.clone(),
                "C": self._post.C.clone(),
                "jitter": self._post.jitter,
            }
        )
        _save_atomic(d, path)

    @classmethod
    def load(cls, path, *, data_hash: str | None) -> SparseGPModel:
        d = _load_dict(path, _FORMAT_SPARSE)
        _check_model_version(path, d, _SAVED_KEYS + ("Zi", "m", "C", "jitter"))
        _check_hash(d["data_hash"], data_hash, path)
        post = _SparsePosterior(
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


# --------------------------------------------------------------------------------------------
# gpytorch modules and training
# --------------------------------------------------------------------------------------------


def _make_kernel(kind: str, n: int):
    import gpytorch
    from gpytorch.constraints import Interval

    lc = Interval(*LENGTHSCALE_BOUNDS)
    if kind == "rbf":
        base = gpytorch.kernels.RBFKernel(ard_num_dims=n, lengthscale_constraint=lc)
    else:
        base = gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=n, lengthscale_constraint=lc)
    return gpytorch.kernels.ScaleKernel(base)


def _make_mean(kind: str):
    import gpytorch

    return gpytorch.means.ConstantMean() if kind == "constant" else gpytorch.means.ZeroMean()


def _make_likelihood(noise: Tensor, learn_additional_noise: bool):
    import gpytorch
    from gpytorch.constraints import GreaterThan

    # min_fixed_noise (1e-6 in float64 by default) would silently round tiny standardised noise
    # variances up (with a warning); the learned additional noise floor keeps K̃ conditioned instead.
    with gpytorch.settings.min_fixed_noise(float_value=0.0, double_value=0.0):
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(
            noise=noise,
            learn_additional_noise=learn_additional_noise,
            noise_constraint=GreaterThan(ADDITIONAL_NOISE_FLOOR),
        )
    return lik.to(torch.float64)


def _exact_module_class():
    import gpytorch

    class _ExactGPModule(gpytorch.models.ExactGP):
        def __init__(self, Z, y, lik, kernel, mean):
            super().__init__(Z, y, lik)
            self.mean_module = _make_mean(mean)
            self.covar_module = _make_kernel(kernel, Z.shape[1])

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return _ExactGPModule


def _sparse_module_class():
    import gpytorch
    from gpytorch.variational import CholeskyVariationalDistribution, VariationalStrategy

    class _SVGPModule(gpytorch.models.ApproximateGP):
        def __init__(self, Zi, kernel, mean):
            vd = CholeskyVariationalDistribution(Zi.shape[0])
            vs = VariationalStrategy(self, Zi, vd, learn_inducing_locations=True, jitter_val=SPARSE_JITTER)
            super().__init__(vs)
            self.mean_module = _make_mean(mean)
            self.covar_module = _make_kernel(kernel, Zi.shape[1])

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return _SVGPModule


def _set_hypers(
    module, lik, ls: Tensor, outputscale: float, constant: float, add_noise: float | None
) -> None:
    module.covar_module.base_kernel.lengthscale = ls.reshape(1, -1).clamp(
        LENGTHSCALE_BOUNDS[0] * 1.001, LENGTHSCALE_BOUNDS[1] * 0.999
    )
    module.covar_module.outputscale = torch.tensor(float(outputscale), dtype=torch.float64)
    if hasattr(module.mean_module, "constant"):
        module.mean_module.constant = torch.tensor(float(constant), dtype=torch.float64)
    if add_noise is not None and lik.second_noise_covar is not None:
        lik.second_noise = torch.tensor(
            max(float(add_noise), ADDITIONAL_NOISE_FLOOR * 1.01), dtype=torch.float64
        )


def _get_hypers(module, lik) -> tuple[Tensor, float, float, float]:
    ls = module.covar_module.base_kernel.lengthscale.detach().reshape(-1).clone()
    os_ = float(module.covar_module.outputscale.detach())
    const = float(module.mean_module.constant.detach()) if hasattr(module.mean_module, "constant") else 0.0
    add = float(lik.second_noise.detach().reshape(-1)[0]) if lik.second_noise_covar is not None else 0.0
    return ls, os_, const, add


_TRAIN_ERRORS: tuple = (RuntimeError, ValueError)  # NotPSDError, LinAlgError are RuntimeErrors


def _exact_objective(Z, y, noise, *, kernel, mean, learn_additional_noise):
    from ._exact_mll import ExactMLL, Layout

    # the bounds _set_hypers clamps to (strictly inside gpytorch's constraints), so a fit moves to gpytorch exactly
    lay = Layout(
        n=Z.shape[1],
        constant=mean == "constant",
        learn_noise=learn_additional_noise,
        ls_bounds=(LENGTHSCALE_BOUNDS[0] * 1.001, LENGTHSCALE_BOUNDS[1] * 0.999),
        noise_floor=ADDITIONAL_NOISE_FLOOR * 1.01,
    )
    return ExactMLL(kernel, Z, y, noise, lay)


def _train_exact(Z, y, noise, *, kernel, mean, ls0, iters, lr, learn_additional_noise, objective):
    """One restart of Adam on the exact MLL; returns ``(module, likelihood, final_loss, run info)``.

    Stops early when :func:`~ddscbf_gp.learners._exact_mll.convergence` holds (checked every 10 steps
    with the analytic gradient in the log-parameters), else after ``iters`` steps.
    """
    import gpytorch

    from ._exact_mll import convergence, projected_gradient_norm

    lik = _make_likelihood(noise, learn_additional_noise)
    mod = _exact_module_class()(Z, y, lik, kernel, mean).to(torch.float64)
    _set_hypers(mod, lik, ls0, 1.0, 0.0, 1e-3 if learn_additional_noise else None)
    mod.train()
    lik.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, mod)
    opt = torch.optim.Adam(mod.parameters(), lr=lr)
    losses: list[float] = []
    converged, pg, it = False, math.inf, 0
    for it in range(1, iters + 1):
        opt.zero_grad(set_to_none=True)
        loss = -mll(mod(Z), y)
        if not torch.isfinite(loss):
            raise NumericalError("marginal log-likelihood became non-finite during Adam")
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if it % 10 == 0 or it == iters:
            th = objective.layout.pack(*_get_hypers(mod, lik))
            cur, g = objective(th)
            pg = projected_gradient_norm(th, g, objective.layout) if g is not None else math.inf
            if len(losses) >= 2 and convergence(losses[-2], cur, pg):
                converged = True
                break
    th = objective.layout.pack(*_get_hypers(mod, lik))
    final, _ = objective(th, grad=False)
    return mod, lik, final, {"iterations": it, "converged": converged, "pgnorm": pg}


def _initial_lengthscales(n: int, restarts: int, gen) -> list[Tensor]:
    inits = [torch.full((n,), 0.3, dtype=torch.float64)]
    for _ in range(restarts - 1):
        u = torch.rand(n, generator=gen, dtype=torch.float64)
        inits.append(torch.exp(math.log(0.05) + u * (math.log(2.0) - math.log(0.05))))
    return inits


#: L-BFGS: iterations each restart gets before the best one is continued to convergence (early stopping).
LBFGS_SCREEN_ITERS = 10
OPTIMIZERS = ("lbfgs", "adam")


def _fit_exact_lbfgs(Z, y, noise, *, kernel, mean, restarts, iters, learn_additional_noise, gen):
    """L-BFGS-B on the analytic exact MLL: every restart screened for ``LBFGS_SCREEN_ITERS`` iterations (restarts
    after the first warm-start outputscale, mean and noise from the best so far, with their own lengthscales),
    then the best continued to convergence or ``iters`` iterations in all."""
    from threadpoolctl import threadpool_limits

    from ._exact_mll import lbfgs

    with threadpool_limits(
        limits=1, user_api="blas"
    ):  # scipy's own BLAS threads: ~15× slower steps on 2 cores
        return _fit_exact_lbfgs_inner(
            Z,
            y,
            noise,
            kernel=kernel,
            mean=mean,
            restarts=restarts,
            iters=iters,
            learn_additional_noise=learn_additional_noise,
            gen=gen,
            lbfgs=lbfgs,
        )


def _fit_exact_lbfgs_inner(Z, y, noise, *, kernel, mean, restarts, iters, learn_additional_noise, gen, lbfgs):
    obj = _exact_objective(
        Z, y, noise, kernel=kernel, mean=mean, learn_additional_noise=learn_additional_noise
    )
    lay = obj.layout
    runs, best = [], None
    for r, ls0 in enumerate(_initial_lengthscales(Z.shape[1], restarts, gen)):
        if best is None:
            th0 = lay.pack(ls0, 1.0, 0.0, 1e-3)
        else:
            _, os_b, c_b, a_b = lay.unpack(best["theta"])
            th0 = lay.pack(ls0, os_b, c_b, a_b)
        try:
            res = lbfgs(obj, th0, maxiter=min(iters, LBFGS_SCREEN_ITERS))
            err = None if math.isfinite(res["loss"]) else res["message"]
        except (NumericalError, *_TRAIN_ERRORS) as exc:
            res, err = (
                {"loss": math.inf, "iterations": 0, "converged": False, "pgnorm": math.inf},
                f"{type(exc).__name__}: {exc}",
            )
        runs.append(
            {
                "restart": r,
                "init_lengthscale": ls0.tolist(),
                "final_neg_mll": res["loss"],
                "error": err,
                "iterations": res["iterations"],
                "converged": res["converged"],
            }
        )
        if err is None and (best is None or res["loss"] < best["loss"]):
            best = {**res, "restart": r}
    if best is None:
        return None, runs, obj
    total = sum(run["iterations"] for run in runs)
    if not best["converged"] and iters > LBFGS_SCREEN_ITERS:
        more = lbfgs(obj, best["theta"], maxiter=iters - best["iterations"])
        if math.isfinite(more["loss"]) and more["loss"] <= best["loss"]:
            best = {**more, "restart": best["restart"], "iterations": best["iterations"] + more["iterations"]}
            runs[best["restart"]].update(
                final_neg_mll=best["loss"], converged=best["converged"], iterations=best["iterations"]
            )
        total += more["iterations"]
    best["total_iterations"] = total
    return best, runs, obj


def _fit_exact_hypers(
    Z, y, noise, *, kernel, mean, restarts, iters, lr, learn_additional_noise, gen, optimizer="lbfgs"
):
    """Restarts of the exact-MLL fit (``optimizer`` ``"lbfgs"`` or ``"adam"``); returns the best ``(module, lik, info)``.

    ``info`` holds ``converged``, ``iterations`` (of the kept restart), ``failed_restarts``, ``best_neg_mll``
    (the per-point negative exact MLL in normalised units, by the same analytic formula for both optimisers)
    and ``gpytorch_numerical_warnings``; problems are also reported by :func:`_warn_fit` (one ``FitWarning``).
    """
    import gpytorch
    from gpytorch.utils.warnings import NumericalWarning

    if optimizer == "lbfgs":
        best, runs, obj = _fit_exact_lbfgs(
            Z,
            y,
            noise,
            kernel=kernel,
            mean=mean,
            restarts=restarts,
            iters=iters,
            learn_additional_noise=learn_additional_noise,
            gen=gen,
        )
        if best is None:
            raise NumericalError(
                f"GP hyper-parameter fit failed in all {len(runs)} restarts (last: {runs[-1]['error']}); the training "
                "kernel matrix could not be factorised — check for duplicate inputs with tiny noise, or enable "
                "learn_additional_noise=True"
            )
        ls, os_, const, add = obj.layout.unpack(best["theta"])
        lik = _make_likelihood(noise, learn_additional_noise)
        mod = _exact_module_class()(Z, y, lik, kernel, mean).to(torch.float64)
        _set_hypers(mod, lik, ls, os_, const, add if learn_additional_noise else None)
        info = {
            "restarts": runs,
            "best_restart": best["restart"],
            "best_neg_mll": best["loss"],
            "converged": bool(best["converged"]),
            "iterations": int(best["iterations"]),
            "total_iterations": int(best["total_iterations"]),
            "projected_gradient_norm": best["pgnorm"],
            "failed_restarts": sum(1 for r in runs if r["error"] is not None),
            "gpytorch_numerical_warnings": 0,
            "mll_evaluations": obj.evaluations,
            "cholesky_failures_in_line_search": obj.cholesky_failures,
            "_hypers": (ls, os_, const, add),
        }
        return mod, lik, info
    if optimizer != "adam":  # pragma: no cover - validated earlier
        raise ConfigError(f"optimizer: got {optimizer!r}, choose one of {OPTIMIZERS}")
    obj = _exact_objective(
        Z, y, noise, kernel=kernel, mean=mean, learn_additional_noise=learn_additional_noise
    )
    best = None
    runs = []
    n_warn, first_warn = 0, None
    for r, ls0 in enumerate(_initial_lengthscales(Z.shape[1], restarts, gen)):
        with warnings.catch_warnings(record=True) as caught, gpytorch.settings.max_cholesky_size(10**9):
            warnings.simplefilter("always", NumericalWarning)
            try:
                mod, lik, final, rinfo = _train_exact(
                    Z,
                    y,
                    noise,
                    kernel=kernel,
                    mean=mean,
                    ls0=ls0,
                    iters=iters,
                    lr=lr,
                    learn_additional_noise=learn_additional_noise,
                    objective=obj,
                )
                err = None
            except (NumericalError, *_TRAIN_ERRORS) as exc:
                mod, lik, final, err = None, None, math.inf, f"{type(exc).__name__}: {exc}"
                rinfo = {"iterations": 0, "converged": False, "pgnorm": math.inf}
        numw = [w for w in caught if issubclass(w.category, NumericalWarning)]
        n_warn += len(numw)
        if numw and first_warn is None:
            first_warn = str(numw[0].message)
        for w in caught:  # pass on anything that is not gpytorch's internal jitter chatter
            if not issubclass(w.category, (NumericalWarning, DeprecationWarning)):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        runs.append(
            {"restart": r, "init_lengthscale": ls0.tolist(), "final_neg_mll": final, "error": err, **rinfo}
        )
        if err is None and math.isfinite(final) and (best is None or final < best[2]):
            best = (mod, lik, final, r, rinfo)
    if best is None:
        raise NumericalError(
            f"GP hyper-parameter fit failed in all {len(runs)} restarts (last: {runs[-1]['error']}); the training "
            "kernel matrix could not be factorised — check for duplicate inputs with tiny noise, or enable "
            "learn_additional_noise=True"
        )
    info = {
        "restarts": runs,
        "best_restart": best[3],
        "best_neg_mll": best[2],
        "converged": bool(best[4]["converged"]),
        "iterations": int(best[4]["iterations"]),
        "total_iterations": int(sum(r["iterations"] for r in runs)),
        "projected_gradient_norm": best[4]["pgnorm"],
        "failed_restarts": sum(1 for r in runs if r["error"] is not None),
        "gpytorch_numerical_warnings": n_warn,
        "first_numerical_warning": first_warn,
    }
    return best[0], best[1], info


def _warn_fit(info: dict, what: str = "GP fit") -> None:
    """One :class:`FitWarning` naming every problem of a fit (not converged, failed restarts, gpytorch warnings)."""
    problems = []
    if info.get("converged") is False:
        problems.append(
            f"did not converge in {info.get('iterations')} iterations ({info.get('optimizer')}; projected gradient "
            f"{info.get('projected_gradient_norm', math.nan):.2g}) — raise iters or use optimizer='lbfgs'"
        )
    if info.get("failed_restarts"):
        errs = [r["error"] for r in info.get("restarts", []) if r.get("error")]
        problems.append(
            f"{info['failed_restarts']} of {len(info.get('restarts', []))} restarts failed (first: {errs[0] if errs else '?'})"
        )
    if info.get("gpytorch_numerical_warnings"):
        problems.append(
            f"gpytorch raised {info['gpytorch_numerical_warnings']} NumericalWarning(s) (first: {info.get('first_numerical_warning')})"
        )
    if problems:
        warnings.warn(f"{what}: " + "; ".join(problems), FitWarning, stacklevel=3)


def _validate_options(
    kernel, mean, restarts, iters, lr, sparse_threshold, inducing, batch_size, optimizer="lbfgs"
):
    if optimizer not in OPTIMIZERS:
        raise ConfigError(f"optimizer: got {optimizer!r}, choose one of {OPTIMIZERS}")
    if kernel not in KERNELS:
        raise ConfigError(f"kernel: got {kernel!r}, choose one of {KERNELS}")
    if mean not in MEANS:
        raise ConfigError(f"mean: got {mean!r}, choose one of {MEANS}")
    if not isinstance(restarts, int) or restarts < 1:
        raise ConfigError(f"restarts: got {restarts!r}, need an integer >= 1")
    if iters is not None and (not isinstance(iters, int) or iters < 1):
        raise ConfigError(f"iters: got {iters!r}, need an integer >= 1 (or None for the default)")
    if not (lr > 0):
        raise ConfigError(f"lr: got {lr!r}, need > 0")
    if not isinstance(sparse_threshold, int) or sparse_threshold < 1:
        raise ConfigError(f"sparse_threshold: got {sparse_threshold!r}, need an integer >= 1")
    if not isinstance(inducing, int) or inducing < 1:
        raise ConfigError(f"inducing: got {inducing!r}, need an integer >= 1")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size: got {batch_size!r}, need an integer >= 1")


def fit_gp(
    X: Tensor,
    y: Tensor,
    se: Tensor,
    *,
    kernel: str = "rbf",
    mean: str = "constant",
    restarts: int = 3,
    iters: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    sparse: bool | None = None,
    sparse_threshold: int = 2000,
    inducing: int = 500,
    batch_size: int = 1024,
    learn_additional_noise: bool = True,
    threads: int | None = None,
    optimizer: str = "lbfgs",
) -> GPModel | SparseGPModel:
    """Fit a heteroscedastic GP to estimates ``y (N,)`` of Δ at ``X (N, n)`` with standard errors ``se (N,)``.

    Exact path (``N <= sparse_threshold`` and ``sparse`` not True): the exact marginal likelihood is
    maximised from ``restarts`` initial lengthscales, the best kept. ``optimizer="lbfgs"`` (default):
    L-BFGS-B on the analytic MLL (one Cholesky per evaluation, see :mod:`._exact_mll`), each restart
    screened for 10 iterations and the best continued to convergence, at most ``iters`` (default 200)
    in all; ``optimizer="adam"`` (the original): Adam on gpytorch's MLL, ``iters`` steps (default 200,
    ``lr`` default 0.1) per restart, stopping early at convergence. Both report ``converged``,
    ``iterations`` and ``failed_restarts`` in ``fit_info`` and warn (one :class:`FitWarning`) when the
    fit did not converge, restarts failed or gpytorch raised NumericalWarnings. Sparse path (``N > sparse_threshold`` or ``sparse=True``): ``inducing`` inducing points
    (a seeded subset of X, then learned), hyper-parameters initialised by an exact fit on a seeded
    subset of ``min(N, 300)`` points (100 Adam steps per restart), then ``iters`` minibatch Adam
    steps on all parameters (default 300, batches of
    ``batch_size``, ``lr`` default 0.01) on the variational ELBO; finally q(u) is set to its
    closed-form optimum. ``sparse=False`` forces the exact path. ``threads``: intra-op threads
    during the fit (default 1, see :func:`fit_threads`; restored afterwards).

    Raises :class:`ShapeError` (mismatched shapes), :class:`DataError` (non-finite data, se <= 0),
    :class:`ModelError` (too few points, constant targets or inputs), :class:`ConfigError`
    (options), :class:`NumericalError` (Cholesky fails even after jitter escalation).
    """
    _validate_options(
        kernel,
        mean,
        restarts,
        iters,
        0.1 if lr is None else lr,
        sparse_threshold,
        inducing,
        batch_size,
        optimizer,
    )
    X, y, se = _validate_training_data(X, y, se, need_se=True)
    with fit_threads(threads) as nthreads:
        model = _fit_gp(
            X,
            y,
            se,
            kernel=kernel,
            mean=mean,
            restarts=restarts,
            iters=iters,
            lr=lr,
            seed=seed,
            sparse=sparse,
            sparse_threshold=sparse_threshold,
            inducing=inducing,
            batch_size=batch_size,
            learn_additional_noise=learn_additional_noise,
            optimizer=optimizer,
        )
    model.fit_info["threads"] = nthreads
    _warn_fit(
        model.fit_info if not model.is_sparse else model.fit_info["init_from_subset"],
        "GP fit" if not model.is_sparse else "sparse GP initialisation (exact fit on a subset)",
    )
    return model


def _fit_gp(
    X,
    y,
    se,
    *,
    kernel,
    mean,
    restarts,
    iters,
    lr,
    seed,
    sparse,
    sparse_threshold,
    inducing,
    batch_size,
    learn_additional_noise,
    optimizer="lbfgs",
):
    t0 = time.perf_counter()
    N, n = X.shape
    x_low = X.min(dim=0).values
    x_width = X.max(dim=0).values - x_low
    y_offset = float(y.mean()) if mean == "constant" else 0.0
    y_scale = float(y.std())
    Z = (X - x_low) / x_width
    yn = (y - y_offset) / y_scale
    noise = (se / y_scale) ** 2
    h = data_hash(X, y, se)
    use_sparse = (N > sparse_threshold) if sparse is None else bool(sparse)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        if not use_sparse:
            mod, lik, info = _fit_exact_hypers(
                Z,
                yn,
                noise,
                kernel=kernel,
                mean=mean,
                restarts=restarts,
                iters=iters or 200,
                lr=lr or 0.1,
                learn_additional_noise=learn_additional_noise,
                gen=gen,
                optimizer=optimizer,
            )
            hyp = info.pop("_hypers", None)
            ls, os_, const, add = hyp if hyp is not None else _get_hypers(mod, lik)
            post = _ExactPosterior(kernel, Z, yn, noise + add, ls, os_, const, jitter=None)
            info.update(
                {
                    "path": "exact",
                    "max_iters": iters or 200,
                    "lr": (lr or 0.1) if optimizer == "adam" else None,
                    "optimizer": optimizer,
                    "seed": int(seed),
                    "jitter": post.jitter,
                }
            )
            model: GPModel | SparseGPModel = GPModel(
                posterior=post,
                kernel_name=kernel,
                mean_kind=mean,
                x_low=x_low,
                x_width=x_width,
                y_offset=y_offset,
                y_scale=y_scale,
                additional_noise=add,
                N=N,
                data_hash=h,
                fit_seconds=time.perf_counter() - t0,
                fit_info=info,
                jitter_escalations=post.escalations,
            )
        else:
            model = _fit_sparse(
                Z,
                yn,
                noise,
                kernel=kernel,
                mean=mean,
                restarts=restarts,
                iters=iters or 300,
                lr=lr or 0.01,
                inducing=inducing,
                batch_size=batch_size,
                learn_additional_noise=learn_additional_noise,
                gen=gen,
                seed=int(seed),
                x_low=x_low,
                x_width=x_width,
                y_offset=y_offset,
                y_scale=y_scale,
                data_hash_=h,
                t0=t0,
                optimizer=optimizer,
            )
            return model
    model._gp_module, model._gp_likelihood = mod, lik
    return model


def _optimal_q(kind, Zi, Z, y, noise, ls, os_, const, L) -> tuple[Tensor, Tensor]:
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


def _fit_sparse(
    Z,
    yn,
    noise,
    *,
    kernel,
    mean,
    restarts,
    iters,
    lr,
    inducing,
    batch_size,
    learn_additional_noise,
    gen,
    seed,
    x_low,
    x_width,
    y_offset,
    y_scale,
    data_hash_,
    t0,
    optimizer="lbfgs",
) -> SparseGPModel:
    import gpytorch
    from gpytorch.utils.warnings import NumericalWarning

    N, n = Z.shape
    # 1. hyper-parameters from an exact fit on a seeded subset
    sub = torch.randperm(N, generator=gen)[: min(N, SPARSE_INIT_SUBSET)]
    mod0, lik0, info0 = _fit_exact_hypers(
        Z[sub],
        yn[sub],
        noise[sub],
        kernel=kernel,
        mean=mean,
        restarts=restarts,
        iters=SPARSE_INIT_ITERS,
        lr=0.1,
        learn_additional_noise=learn_additional_noise,
        gen=gen,
        optimizer=optimizer,
    )
    hyp0 = info0.pop("_hypers", None)
    info0["optimizer"] = optimizer
    ls, os_, const, add = hyp0 if hyp0 is not None else _get_hypers(mod0, lik0)
    # 2. inducing points: a seeded subset of the inputs
    M = min(inducing, N)
    Zi0 = Z[torch.randperm(N, generator=gen)[:M]].clone()
    lik = _make_likelihood(noise, learn_additional_noise)
    mod = _sparse_module_class()(Zi0, kernel, mean).to(torch.float64)
    _set_hypers(mod, lik, ls, os_, const, add if learn_additional_noise else None)
    vs = mod.variational_strategy
    Kzz = kernel_matrix(kernel, Zi0, Zi0, ls, os_) + SPARSE_JITTER * torch.eye(M, dtype=torch.float64)
    L0, _, _ = robust_cholesky(Kzz, what="inducing-point kernel matrix K_ZZ")
    m0, C0 = _optimal_q(kernel, Zi0, Z, yn, noise + add, ls, os_, const, L0)
    with torch.no_grad():
        vs._variational_distribution.variational_mean.copy_(m0)
        vs._variational_distribution.chol_variational_covar.copy_(C0)
        vs.variational_params_initialized.fill_(1)
    # 3. minibatch Adam on the ELBO (per-batch heteroscedastic noise through `noise=`)
    mll = gpytorch.mlls.VariationalELBO(lik, mod, num_data=N)
    params = list(mod.parameters()) + [p for p in lik.parameters()]
    opt = torch.optim.Adam(params, lr=lr)
    mod.train()
    lik.train()
    n_warn, step, losses = 0, 0, []
    bs = min(batch_size, N)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NumericalWarning)
        while step < iters:
            perm = torch.randperm(N, generator=gen)
            for s in range(0, N - bs + 1, bs):
                if step >= iters:
                    break
                idx = perm[s : s + bs]
                opt.zero_grad(set_to_none=True)
                out = mod(Z[idx])
                loss = -mll(out, yn[idx], noise=noise[idx])
                if not torch.isfinite(loss):
                    raise NumericalError(f"sparse GP: the ELBO became non-finite at step {step}; lower lr")
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
                step += 1
    n_warn += sum(1 for w in caught if issubclass(w.category, NumericalWarning))
    for w in caught:
        if not issubclass(w.category, (NumericalWarning, DeprecationWarning)):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    # 4. closed-form optimal q(u) for the final hyper-parameters and inducing points
    ls, os_, const, add = _get_hypers(mod, lik)
    Zi = vs.inducing_points.detach().clone()
    Kzz = kernel_matrix(kernel, Zi, Zi, ls, os_) + SPARSE_JITTER * torch.eye(M, dtype=torch.float64)
    L1, _, _ = robust_cholesky(Kzz, what="inducing-point kernel matrix K_ZZ")
    m1, C1 = _optimal_q(kernel, Zi, Z, yn, noise + add, ls, os_, const, L1)
    with torch.no_grad():
        vs._variational_distribution.variational_mean.copy_(m1)
        vs._variational_distribution.chol_variational_covar.copy_(C1)
    post = _SparsePosterior(kernel, Zi, m1, C1, ls, os_, const, jitter=SPARSE_JITTER)
    tail = losses[-50:] if losses else [math.nan]
    info = {
        "path": "sparse",
        "inducing": M,
        "iters": iters,
        "lr": lr,
        "batch_size": bs,
        "optimizer": "adam",
        "seed": seed,
        "init_from_subset": info0,
        "final_neg_elbo_per_point_mean_last50": sum(tail) / len(tail),
        "gpytorch_numerical_warnings": n_warn + info0["gpytorch_numerical_warnings"],
        "likelihood": "FixedNoiseGaussianLikelihood (per-batch noise=se², learned additional noise)",
    }
    model = SparseGPModel(
        posterior=post,
        kernel_name=kernel,
        mean_kind=mean,
        x_low=x_low,
        x_width=x_width,
        y_offset=y_offset,
        y_scale=y_scale,
        additional_noise=add,
        N=N,
        data_hash=data_hash_,
        fit_seconds=time.perf_counter() - t0,
        fit_info=info,
        jitter_escalations=post.escalations,
    )
    model._gp_module, model._gp_likelihood = mod, lik
    return model
