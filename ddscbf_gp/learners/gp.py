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

Where the parts live: :class:`GPFitConfig` and :func:`fit_gp` here; the kernels and the robust Cholesky
in :mod:`.kernels`; the posteriors and the fitted :class:`GPModel` / :class:`SparseGPModel` in
:mod:`.posterior`; the gpytorch modules in :mod:`.gpytorch_model`; the hyper-parameter fits in
:mod:`.gp_fit`; what every learner shares in :mod:`.base`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import ConfigError
from .base import Prediction, data_hash, fit_threads, validate_training_data
from .gp_fit import (
    BASIS_RESIDUAL,
    OPTIMIZERS,
    RESIDUAL_NEGLIGIBLE_SD,
    fit_exact_hypers,
    fit_sparse,
    refit_null,
    residual_contribution,
    residual_test,
    warn_fit,
)
from .gpytorch_model import get_hypers
from .kernels import BASIS_VARIANCE, KERNELS, basis_degree, kernel_matrix, robust_cholesky
from .posterior import ExactPosterior, GPModel, SparseGPModel

__all__ = [
    "GPFitConfig",
    "Prediction",
    "GPModel",
    "SparseGPModel",
    "fit_gp",
    "fit_gp_config",
    "data_hash",
    "kernel_matrix",
    "robust_cholesky",
    "KERNELS",
    "MEANS",
    "OPTIMIZERS",
]

MEANS = ("constant", "zero")


@dataclass(frozen=True, kw_only=True)
class GPFitConfig:
    """The options of :func:`fit_gp` (see there), validated when built (:class:`ConfigError` names the option)."""

    kernel: str = "rbf"
    mean: str = "constant"
    restarts: int = 3
    iters: int | None = None
    lr: float | None = None
    seed: int = 0
    sparse: bool | None = None
    sparse_threshold: int = 2000
    inducing: int = 500
    batch_size: int = 1024
    learn_additional_noise: bool = True
    threads: int | None = None
    optimizer: str = "lbfgs"
    basis: str = "none"
    basis_residual: str = "test"
    residual_region: tuple | None = None  # (low, high) in the inputs' units; None: the training inputs' box

    def __post_init__(self) -> None:
        lr = 0.1 if self.lr is None else self.lr
        basis_degree(self.basis)  # validates (with the sparse path it is refused in _fit_gp, which knows N)
        if self.basis_residual not in BASIS_RESIDUAL:
            raise ConfigError(f"basis_residual: got {self.basis_residual!r}, choose one of {BASIS_RESIDUAL}")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"optimizer: got {self.optimizer!r}, choose one of {OPTIMIZERS}")
        if self.kernel not in KERNELS:
            raise ConfigError(f"kernel: got {self.kernel!r}, choose one of {KERNELS}")
        if self.mean not in MEANS:
            raise ConfigError(f"mean: got {self.mean!r}, choose one of {MEANS}")
        if not isinstance(self.restarts, int) or self.restarts < 1:
            raise ConfigError(f"restarts: got {self.restarts!r}, need an integer >= 1")
        if self.iters is not None and (not isinstance(self.iters, int) or self.iters < 1):
            raise ConfigError(f"iters: got {self.iters!r}, need an integer >= 1 (or None for the default)")
        if not (lr > 0):
            raise ConfigError(f"lr: got {lr!r}, need > 0")
        if not isinstance(self.sparse_threshold, int) or self.sparse_threshold < 1:
            raise ConfigError(f"sparse_threshold: got {self.sparse_threshold!r}, need an integer >= 1")
        if not isinstance(self.inducing, int) or self.inducing < 1:
            raise ConfigError(f"inducing: got {self.inducing!r}, need an integer >= 1")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ConfigError(f"batch_size: got {self.batch_size!r}, need an integer >= 1")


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
    basis: str = "none",
    basis_residual: str = "test",
    residual_region: tuple | None = None,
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
    closed-form optimum. ``sparse=False`` forces the exact path. ``basis`` (``none``, ``linear``,
    ``quadratic``; exact path, L-BFGS only): explicit polynomial basis functions with a vague Gaussian prior
    on their coefficients (:data:`~ddscbf_gp.learners.kernels.BASES`, R&W §2.7) — the GP then models the
    residual from a polynomial whose coefficients are learned, and their uncertainty is in the posterior SD.
    ``basis_residual``: ``test`` (default) keeps the residual GP only where a likelihood-ratio test at level
    :data:`~ddscbf_gp.learners.gp_fit.RESIDUAL_TEST_LEVEL` says the data need it (else its outputscale is set
    to the lower bound: the polynomial alone, its constant and additional noise re-fitted;
    :func:`~ddscbf_gp.learners.gp_fit.residual_test`, reported as ``fit_info["basis_residual"]``) — and only
    where the residual is also negligible over ``residual_region`` (``(low, high)``, default the training
    inputs' box; the region the margin will be judged on, e.g. the state box X): dropping a residual the data
    needed is the dangerous error, since the margin then is a parametric band
    (:func:`~ddscbf_gp.learners.gp_fit.residual_contribution`); ``keep`` always keeps the ML-II residual;
    ``drop`` never does (the polynomial alone, re-fitted: valid only if the target is in the basis' span, an
    assumption the caller makes). ``threads``: intra-op threads
    during the fit (default 1, see :func:`fit_threads`; restored afterwards).

    Raises :class:`ShapeError` (mismatched shapes), :class:`DataError` (non-finite data, se <= 0),
    :class:`ModelError` (too few points, constant targets or inputs), :class:`ConfigError`
    (options), :class:`NumericalError` (Cholesky fails even after jitter escalation).
    """
    cfg = GPFitConfig(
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
        threads=threads,
        optimizer=optimizer,
        basis=basis,
        basis_residual=basis_residual,
        residual_region=residual_region,
    )
    return fit_gp_config(X, y, se, cfg)


def fit_gp_config(X: Tensor, y: Tensor, se: Tensor, config: GPFitConfig) -> GPModel | SparseGPModel:
    """:func:`fit_gp` with its options as one :class:`GPFitConfig`."""
    cfg = config
    X, y, se = validate_training_data(X, y, se, need_se=True)
    with fit_threads(cfg.threads) as nthreads:
        model = _fit_gp(X, y, se, cfg)
    model.fit_info["threads"] = nthreads
    warn_fit(
        model.fit_info if not model.is_sparse else model.fit_info["init_from_subset"],
        "GP fit" if not model.is_sparse else "sparse GP initialisation (exact fit on a subset)",
    )
    return model


def _fit_gp(X: Tensor, y: Tensor, se: Tensor, cfg: GPFitConfig) -> GPModel | SparseGPModel:
    """Normalise, fit the hyper-parameters (:mod:`.gp_fit`) and build the model around its posterior."""
    kernel, mean, iters, lr, seed, optimizer = (
        cfg.kernel,
        cfg.mean,
        cfg.iters,
        cfg.lr,
        cfg.seed,
        cfg.optimizer,
    )
    learn_additional_noise = cfg.learn_additional_noise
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
    use_sparse = (N > cfg.sparse_threshold) if cfg.sparse is None else bool(cfg.sparse)
    degree = basis_degree(cfg.basis)
    basis = (degree, BASIS_VARIANCE) if degree >= 0 else None
    if basis is not None and use_sparse:
        why = "sparse=True" if cfg.sparse else f"N = {N} > sparse_threshold = {cfg.sparse_threshold}"
        raise ConfigError(
            f"basis: an explicit basis ({cfg.basis!r}) is available for the exact GP only ({why} selects the "
            "sparse GP); pass sparse=False (or aggregate the data) or basis='none'"
        )
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        if not use_sparse:
            mod, lik, info = fit_exact_hypers(
                Z,
                yn,
                noise,
                kernel=kernel,
                mean=mean,
                restarts=cfg.restarts,
                iters=iters or 200,
                lr=lr or 0.1,
                learn_additional_noise=learn_additional_noise,
                gen=gen,
                optimizer=optimizer,
                basis=basis,
            )
            hyp = info.pop("_hypers", None)
            ls, os_, const, add = hyp if hyp is not None else get_hypers(mod, lik)
            if (
                basis is not None and cfg.basis_residual == "drop"
            ):  # the user's assumption: Σ in the basis span
                ls, os_, const, add = refit_null(
                    Z,
                    yn,
                    noise,
                    (ls, os_, const, add),
                    kernel=kernel,
                    mean=mean,
                    learn_additional_noise=learn_additional_noise,
                    basis=basis,
                )[0]
                info["basis_residual"] = {"kept": False, "test_kept": None, "mode": "drop"}
            if basis is not None and cfg.basis_residual == "test":
                test = residual_test(
                    Z,
                    yn,
                    noise,
                    (ls, os_, const, add),
                    kernel=kernel,
                    mean=mean,
                    learn_additional_noise=learn_additional_noise,
                    basis=basis,
                )
                null_h = test.pop("null_hypers")
                test["test_kept"] = test["kept"]
                fitted_os = os_
                if not test["kept"]:  # the test would drop it: only if it is negligible where m is judged
                    alt = ExactPosterior(kernel, Z, yn, noise + add, ls, os_, const, jitter=None, basis=basis)
                    ls0, os0, c0, add0 = null_h
                    null = ExactPosterior(kernel, Z, yn, noise + add0, ls0, os0, c0, jitter=None, basis=basis)
                    if cfg.residual_region is None:
                        region = (torch.zeros(n, dtype=torch.float64), torch.ones(n, dtype=torch.float64))
                    else:
                        lo_r, hi_r = (torch.as_tensor(v, dtype=torch.float64) for v in cfg.residual_region)
                        region = ((lo_r - x_low) / x_width, (hi_r - x_low) / x_width)
                    contrib = residual_contribution(alt, null, region)
                    test["contribution"] = {**contrib, "negligible_below": RESIDUAL_NEGLIGIBLE_SD}
                    if contrib["max_sd_ratio"] <= RESIDUAL_NEGLIGIBLE_SD:
                        ls, os_, const, add = null_h  # the polynomial alone, re-fitted
                    else:
                        test["kept"] = True
                        test["kept_because"] = "not negligible over the region (thin data)"
                info["basis_residual"] = {**test, "fitted_outputscale": fitted_os}
            post = ExactPosterior(kernel, Z, yn, noise + add, ls, os_, const, jitter=None, basis=basis)
            info.update(
                {
                    "path": "exact",
                    "max_iters": iters or 200,
                    "lr": (lr or 0.1) if optimizer == "adam" else None,
                    "optimizer": optimizer,
                    "seed": int(seed),
                    "jitter": post.jitter,
                    "basis": cfg.basis,
                }
            )
            cls: type[GPModel] | type[SparseGPModel] = GPModel
        else:
            post, add, info, mod, lik = fit_sparse(
                Z,
                yn,
                noise,
                kernel=kernel,
                mean=mean,
                restarts=cfg.restarts,
                iters=iters or 300,
                lr=lr or 0.01,
                inducing=cfg.inducing,
                batch_size=cfg.batch_size,
                learn_additional_noise=learn_additional_noise,
                gen=gen,
                seed=int(seed),
                optimizer=optimizer,
            )
            cls = SparseGPModel
    model = cls(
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
    model._gp_module, model._gp_likelihood = mod, lik
    return model
