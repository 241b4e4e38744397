"""Fitting the GP's hyper-parameters on normalised data (the inputs in the unit cube, standardised targets):
restarts of L-BFGS-B on the analytic exact marginal likelihood (:mod:`._exact_mll`) or of Adam on gpytorch's,
and the sparse path (an exact fit on a seeded subset, minibatch Adam on the ELBO, the closed-form q(u)).
:func:`ddscbf_gp.learners.gp.fit_gp` normalises the data and builds the fitted model from what these return.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError, FitWarning, NumericalError
from .gpytorch_model import (
    ADDITIONAL_NOISE_FLOOR,
    LENGTHSCALE_BOUNDS,
    SPARSE_JITTER,
    exact_module_class,
    get_hypers,
    make_likelihood,
    set_hypers,
    sparse_module_class,
)
from .kernels import kernel_matrix, robust_cholesky
from .posterior import SparsePosterior, optimal_q

__all__ = [
    "OPTIMIZERS",
    "LBFGS_SCREEN_ITERS",
    "SPARSE_INIT_SUBSET",
    "SPARSE_INIT_ITERS",
    "fit_exact_hypers",
    "RESIDUAL_TEST_LEVEL",
    "BASIS_RESIDUAL",
    "residual_test",
    "fit_sparse",
    "warn_fit",
]

#: Sparse path: size of the seeded subset whose exact fit initialises the hyper-parameters, and its Adam steps.
SPARSE_INIT_SUBSET, SPARSE_INIT_ITERS = 300, 100

_TRAIN_ERRORS: tuple = (RuntimeError, ValueError)  # NotPSDError, LinAlgError are RuntimeErrors


def _exact_objective(Z, y, noise, *, kernel, mean, learn_additional_noise, basis=None):
    from ._exact_mll import ExactMLL, Layout
    from .kernels import basis_features

    # the bounds set_hypers clamps to (strictly inside gpytorch's constraints), so a fit moves to gpytorch exactly
    lay = Layout(
        n=Z.shape[1],
        constant=mean == "constant",
        learn_noise=learn_additional_noise,
        ls_bounds=(LENGTHSCALE_BOUNDS[0] * 1.001, LENGTHSCALE_BOUNDS[1] * 0.999),
        noise_floor=ADDITIONAL_NOISE_FLOOR * 1.01,
    )
    if basis is None:
        return ExactMLL(kernel, Z, y, noise, lay)
    return ExactMLL(kernel, Z, y, noise, lay, basis_phi=basis_features(Z, basis[0]), basis_var=basis[1])


#: Level α of the evidence test that keeps a basis' residual GP (:func:`residual_test`), and the choices.
RESIDUAL_TEST_LEVEL = 0.05
BASIS_RESIDUAL = ("test", "keep", "drop")


#: Dropping a residual the test does not need is allowed only where it is negligible: on a lattice of the
#: region the margin will be judged on, the residual may raise the posterior SD and move the mean together by
#: at most this many posterior SDs of the polynomial alone (a margin is ≥ 2–3 such SDs, so ≤ 0.3 SD is ≤ 10–15 %
#: of it). Where the data are thin the residual's prior variance is not negligible, and the residual is kept.
RESIDUAL_NEGLIGIBLE_SD = 0.3
#: Lattice points (at most) on which the residual's contribution is judged.
RESIDUAL_LATTICE = 4096


def refit_null(Z, y, noise, hypers, *, kernel, mean, learn_additional_noise, basis):
    """``((lengthscale, outputscale, constant, additional noise), neg. MLL per point)`` of the polynomial alone:
    the outputscale at its lower bound and the constant and additional noise re-optimised (L-BFGS-B), so
    that the null model is the best fit without the residual, not the residual fit with its GP switched off."""
    from scipy.optimize import minimize

    from ._exact_mll import LOG_OUTPUTSCALE_BOUNDS

    obj = _exact_objective(
        Z, y, noise, kernel=kernel, mean=mean, learn_additional_noise=learn_additional_noise, basis=basis
    )
    lay = obj.layout
    th = lay.pack(*hypers)
    th[lay.n] = LOG_OUTPUTSCALE_BOUNDS[0]
    free = list(range(lay.n + 1, lay.size))
    if free:
        bounds = lay.bounds()

        def f(v):
            t = th.copy()
            t[free] = v
            val, g = obj(t)
            if not math.isfinite(val) or g is None:
                return math.inf, np.zeros(len(free))
            return val, g[free]

        start, _ = obj(th, grad=False)
        res = minimize(f, th[free], jac=True, method="L-BFGS-B", bounds=[bounds[i] for i in free])
        if math.isfinite(res.fun) and (not math.isfinite(start) or res.fun <= start):
            th[free] = res.x
    val, _ = obj(th, grad=False)
    return lay.unpack(th), float(val)


def residual_contribution(alt, null, region: tuple[Tensor, Tensor]) -> dict:
    """How much the residual GP changes the posterior over ``region`` (normalised inputs, ``(low, high)``):
    ``max_z (s_alt(z) − s_null(z) + |μ_alt(z) − μ_null(z)|) / s_null(z)`` on a lattice of at most
    :data:`RESIDUAL_LATTICE` points, with the argmax. ``alt``/``null``: the two :class:`ExactPosterior`."""
    lo, hi = region
    n = int(lo.shape[0])
    per = max(2, int(RESIDUAL_LATTICE ** (1.0 / n)))
    axes = [torch.linspace(float(lo[i]), float(hi[i]), per, dtype=torch.float64) for i in range(n)]
    z = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n)
    ma, va = alt.mean_var(z)
    m0, v0 = null.mean_var(z)
    sa, s0 = va.clamp_min(0.0).sqrt(), v0.clamp_min(0.0).sqrt()
    ratio = ((sa - s0).clamp_min(0.0) + (ma - m0).abs()) / s0.clamp_min(1e-12)
    k = int(torch.argmax(ratio))
    return {"max_sd_ratio": float(ratio[k]), "at_normalised": z[k].tolist(), "lattice": int(z.shape[0])}


def residual_test(
    Z, y, noise, hypers, *, kernel, mean, learn_additional_noise, basis, level=RESIDUAL_TEST_LEVEL
):
    """Does the data support the stationary residual GP beside an explicit basis? A likelihood-ratio test.

    ``hypers`` = ``(lengthscale, outputscale, constant, additional noise)`` of the ML-II fit with the residual.
    The statistic is the log Bayes factor of type II, ``log p(y | fit) − log p(y | same, outputscale at its
    lower bound 1e−6)`` (the polynomial alone, the residual switched off). The residual is kept when it exceeds
    ``½ χ²_{n+1}(1 − level)``: the n lengthscales and the outputscale that the residual adds are fitted to the
    data, so under "the polynomial suffices" twice the statistic is at most ≈ χ² with n + 1 degrees of freedom
    (the null's constant and additional noise are re-optimised, :func:`refit_null`). Why a test at all: ML-II always finds *some*
    residual, also on a Σ the basis represents exactly (the pendulum's s²θ²), where the needless residual's
    posterior variance inflates the SD of Δ̂ at the rim of C — and with it the price of a calibrated margin;
    where the basis cannot represent Σ (the wavy diffusion of ``tests/learners/test_basis.py``) the factor is large.
    The measured factors are in ``docs/decisions.md`` ("The residual-GP test").
    Returns ``{log_bayes_factor, threshold, level, dof, kept, null_hypers}``. The test alone does not drop the
    residual: :func:`residual_contribution` must also find it negligible where the margin is judged.
    """
    from scipy.special import chdtri  # χ²_k(1 − α) = chdtri(k, α); scipy.stats costs 1.5 s to import

    obj = _exact_objective(
        Z, y, noise, kernel=kernel, mean=mean, learn_additional_noise=learn_additional_noise, basis=basis
    )
    th = obj.layout.pack(*hypers)
    alt, _ = obj(th, grad=False)
    null_hypers, null = refit_null(
        Z,
        y,
        noise,
        hypers,
        kernel=kernel,
        mean=mean,
        learn_additional_noise=learn_additional_noise,
        basis=basis,
    )
    dof = int(Z.shape[1]) + 1
    thr = 0.5 * float(chdtri(dof, level))
    lbf = float(Z.shape[0] * (null - alt)) if math.isfinite(null) and math.isfinite(alt) else math.inf
    return {
        "log_bayes_factor": lbf,
        "threshold": thr,
        "level": level,
        "dof": dof,
        "kept": bool(lbf > thr),
        "null_hypers": null_hypers,
    }


def _train_exact(Z, y, noise, *, kernel, mean, ls0, iters, lr, learn_additional_noise, objective):
    """One restart of Adam on the exact MLL; returns ``(module, likelihood, final_loss, run info)``.

    Stops early when :func:`~ddscbf_gp.learners._exact_mll.convergence` holds (checked every 10 steps
    with the analytic gradient in the log-parameters), else after ``iters`` steps.
    """
    import gpytorch

    from ._exact_mll import convergence, projected_gradient_norm

    lik = make_likelihood(noise, learn_additional_noise)
    mod = exact_module_class()(Z, y, lik, kernel, mean).to(torch.float64)
    set_hypers(mod, lik, ls0, 1.0, 0.0, 1e-3 if learn_additional_noise else None)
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
            th = objective.layout.pack(*get_hypers(mod, lik))
            cur, g = objective(th)
            pg = projected_gradient_norm(th, g, objective.layout) if g is not None else math.inf
            if len(losses) >= 2 and convergence(losses[-2], cur, pg):
                converged = True
                break
    th = objective.layout.pack(*get_hypers(mod, lik))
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


def _fit_exact_lbfgs(Z, y, noise, *, kernel, mean, restarts, iters, learn_additional_noise, gen, basis=None):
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
            basis=basis,
        )


def _fit_exact_lbfgs_inner(
    Z, y, noise, *, kernel, mean, restarts, iters, learn_additional_noise, gen, lbfgs, basis=None
):
    obj = _exact_objective(
        Z, y, noise, kernel=kernel, mean=mean, learn_additional_noise=learn_additional_noise, basis=basis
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


def fit_exact_hypers(
    Z,
    y,
    noise,
    *,
    kernel,
    mean,
    restarts,
    iters,
    lr,
    learn_additional_noise,
    gen,
    optimizer="lbfgs",
    basis=None,
):
    """Restarts of the exact-MLL fit (``optimizer`` ``"lbfgs"`` or ``"adam"``); returns the best ``(module, lik, info)``.

    ``info`` holds ``converged``, ``iterations`` (of the kept restart), ``failed_restarts``, ``best_neg_mll``
    (the per-point negative exact MLL in normalised units, by the same analytic formula for both optimisers)
    and ``gpytorch_numerical_warnings``; problems are also reported by :func:`warn_fit` (one ``FitWarning``).
    """
    import gpytorch
    from gpytorch.utils.warnings import NumericalWarning

    if basis is not None and optimizer != "lbfgs":
        raise ConfigError(
            f"basis: an explicit basis is fitted by optimizer='lbfgs' only (got optimizer={optimizer!r}); "
            "use optimizer='lbfgs' or basis='none'"
        )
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
            basis=basis,
        )
        if best is None:
            raise NumericalError(
                f"GP hyper-parameter fit failed in all {len(runs)} restarts (last: {runs[-1]['error']}); the training "
                "kernel matrix could not be factorised — check for duplicate inputs with tiny noise, or enable "
                "learn_additional_noise=True"
            )
        ls, os_, const, add = obj.layout.unpack(best["theta"])
        lik = make_likelihood(noise, learn_additional_noise)
        mod = None  # gpytorch's reference model has no explicit basis
        if basis is None:
            mod = exact_module_class()(Z, y, lik, kernel, mean).to(torch.float64)
            set_hypers(mod, lik, ls, os_, const, add if learn_additional_noise else None)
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


def warn_fit(info: dict, what: str = "GP fit") -> None:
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


def fit_sparse(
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
    optimizer="lbfgs",
):
    """The sparse (variational) path on normalised data; returns ``(posterior, additional_noise, info, module,
    likelihood)`` (:func:`ddscbf_gp.learners.gp.fit_gp` builds the model)."""
    import gpytorch
    from gpytorch.utils.warnings import NumericalWarning

    N, n = Z.shape
    # 1. hyper-parameters from an exact fit on a seeded subset
    sub = torch.randperm(N, generator=gen)[: min(N, SPARSE_INIT_SUBSET)]
    mod0, lik0, info0 = fit_exact_hypers(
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
    ls, os_, const, add = hyp0 if hyp0 is not None else get_hypers(mod0, lik0)
    # 2. inducing points: a seeded subset of the inputs
    M = min(inducing, N)
    Zi0 = Z[torch.randperm(N, generator=gen)[:M]].clone()
    lik = make_likelihood(noise, learn_additional_noise)
    mod = sparse_module_class()(Zi0, kernel, mean).to(torch.float64)
    set_hypers(mod, lik, ls, os_, const, add if learn_additional_noise else None)
    vs = mod.variational_strategy
    Kzz = kernel_matrix(kernel, Zi0, Zi0, ls, os_) + SPARSE_JITTER * torch.eye(M, dtype=torch.float64)
    L0, _, _ = robust_cholesky(Kzz, what="inducing-point kernel matrix K_ZZ")
    m0, C0 = optimal_q(kernel, Zi0, Z, yn, noise + add, ls, os_, const, L0)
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
    ls, os_, const, add = get_hypers(mod, lik)
    Zi = vs.inducing_points.detach().clone()
    Kzz = kernel_matrix(kernel, Zi, Zi, ls, os_) + SPARSE_JITTER * torch.eye(M, dtype=torch.float64)
    L1, _, _ = robust_cholesky(Kzz, what="inducing-point kernel matrix K_ZZ")
    m1, C1 = optimal_q(kernel, Zi, Z, yn, noise + add, ls, os_, const, L1)
    with torch.no_grad():
        vs._variational_distribution.variational_mean.copy_(m1)
        vs._variational_distribution.chol_variational_covar.copy_(C1)
    post = SparsePosterior(kernel, Zi, m1, C1, ls, os_, const, jitter=SPARSE_JITTER)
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
    return post, add, info, mod, lik
