r"""The exact GP of cell means: the noise model of a cell's mean target, the polynomial pilots, and Δ-mode on cells.

**Noise model (which and why).** ``noise="plugin"`` (default): the exact per-transition variance
``v_kl = Σ_kk Σ_ll + Σ_kl²`` evaluated at a pilot estimate Σ̂ — iteration 0 fits with a pooled
(homoscedastic) variance — with a basis (the default) the pilot is instead the polynomial alone, fitted by
IRLS (:func:`_poly_pilots`) — each further iteration (``plugin_iters``) plugs the previous means in
(diagonals clamped at ≥ 0, a floor of 1e−8·max v) and refits. It is right for Gaussian innovations
and stable in thin cells. The pilot's |Σ̂_kl| is taken at its upper value ``|μ| + c·sd``: where the logs are
thin an underestimated pilot would understate the noise and make the GP overconfident. With the polynomial
pilot c is Scheffé's simultaneous multiplier (:data:`SCHEFFE`, the default; its δ_p joins the margin's union
bound), otherwise the pointwise :data:`PLUGIN_UPPER` = 2. The alternative ``noise="empirical"`` uses each cell's sample variance
of the targets (pooled where a cell has < 2 transitions); with few transitions per cell (the
exploration-log case) those variances are themselves χ²-noisy, often far too small, which makes
the GP overconfident exactly where the data are thin — ``tests/learners/test_sigma.py``
(``test_plugin_noise_model_vs_empirical``) measures both on the same data: at 10⁴ pendulum ×10
transitions the empirical model's uniform margin is exceeded (max excess > 0), the plug-in's is not. (Fitting the Gaussian likelihood of e itself
would need a non-Gaussian-likelihood GP per entry and is not done.)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..data.cells import CellData, pooled_var
from ..errors import ConfigError
from .base import Prediction
from .gp import GPModel, fit_gp
from .kernels import basis_degree, basis_features

__all__ = [
    "NOISE_MODELS",
    "DEFAULT_BASIS",
    "PLUGIN_UPPER",
    "PILOT_DELTA",
    "SCHEFFE",
    "fit_cells",
    "fit_delta_cells",
    "pilot_multiplier",
]

NOISE_MODELS = ("plugin", "empirical")
#: Relative variance floor of the plug-in noise model.
VAR_FLOOR = 1e-8

DEFAULT_BASIS = "quadratic"

#: Posterior SDs added to the pilot's |Σ̂_kl| in the plug-in variance of a cell's mean target where the pilot is
#: a GP (no basis, or a plug-in iteration after the first) and with ``plugin_upper`` given as a number. The pilot
#: is least accurate where the logs are thin, and there an underestimated Σ̂ gives an underestimated noise
#: variance 2Σ̂²/n — the GP then trusts a few low targets (χ²₁-distributed, skewed to small values) and is
#: overconfident. Evaluating the variance at the upper value is pessimistic exactly there and changes
#: little where the data are dense (sd ≪ μ). This is a pointwise band: the variance can still be understated
#: at some cells. The coverage measured with 0 and 2 is in ``docs/decisions.md`` ("The plug-in variance").
PLUGIN_UPPER = 2.0
#: ``plugin_upper = "scheffe"`` (the default): the polynomial pilot's |Σ̂_kl| at its **simultaneous** upper value,
#: Scheffé's ``√χ²_p(1 − δ_p/E)`` GLS SDs (p basis features, E learned entries, a union over the entries), so
#: the plug-in variances bound the true ones at every cell at once with probability ≥ 1 − δ_p when Σ is in the
#: basis' span (over-stated noise variances keep a Gaussian-prior bound conservative: the posterior's error
#: variance exceeds the stated one by ``k_xᵀK̃⁻¹(D − D̃)K̃⁻¹k_x`` only when the true D exceeds the stated D̃).
#: δ_p (``pilot_delta``, :data:`PILOT_DELTA`) is recorded in ``fit_info`` and every uniform margin of the model
#: spends δ − δ_p (:func:`ddscbf_gp.margins.compute_margin`): one union bound.
SCHEFFE = "scheffe"
PILOT_DELTA = 0.0025


def pilot_multiplier(plugin_upper, *, features: int, entries: int, pilot_delta: float) -> float:
    """The SDs added to the pilot's |Σ̂_kl|: ``plugin_upper`` itself (a number), or for :data:`SCHEFFE` the
    simultaneous ``√χ²_p(1 − δ_p/E)`` of a polynomial pilot with ``features`` = p and ``entries`` = E."""
    if plugin_upper == SCHEFFE:
        from scipy.stats import chi2

        return math.sqrt(float(chi2.isf(pilot_delta / max(int(entries), 1), int(features))))
    return float(plugin_upper)


def check_plugin_upper(plugin_upper, pilot_delta) -> None:
    """One-line errors for the plug-in settings."""
    if plugin_upper != SCHEFFE and not (
        isinstance(plugin_upper, int | float) and math.isfinite(plugin_upper) and plugin_upper >= 0
    ):
        raise ConfigError(
            f"plugin_upper: got {plugin_upper!r}, need {SCHEFFE!r} or a finite number >= 0 (posterior SDs)"
        )
    if not (isinstance(pilot_delta, int | float) and 0.0 < float(pilot_delta) < 1.0):
        raise ConfigError(
            f"pilot_delta: got {pilot_delta!r}, need 0 < pilot_delta < 1 (a failure probability)"
        )


def _plugin_var(
    pilots: dict, x: Tensor, learn: list, ent: list, n: int, upper: float, *, signed: bool = False
) -> Tensor:
    """Per-transition plug-in variances ``(B, E)`` of the targets at ``x``: ``Σ̂_kkΣ̂_ll + Σ̂_kl²`` with the
    pilots' means (diagonals clamped ≥ 0 unless ``signed``: a Δ target, variance 2Δ̂²), each |Σ̂_kl| taken at
    its upper value ``|μ| + upper·sd``."""
    S = torch.zeros(x.shape[0], n, n, dtype=torch.float64)
    for i in learn:
        k, l_ = ent[i]
        pr = pilots[i].predict(x)
        mu = pr.mean.to(torch.float64)
        if k == l_ and not signed:
            mu = mu.clamp_min(0.0)
        if upper:  # pessimistic plug-in: |Σ_kl| at its upper confidence value
            mu = mu + upper * pr.sd.to(torch.float64) * (1.0 if k == l_ else torch.sign(mu))
        S[:, k, l_] = mu
        S[:, l_, k] = mu
    return torch.stack([S[:, k, k] * S[:, l_, l_] + S[:, k, l_] ** 2 for k, l_ in ent], -1)


#: Reweightings of the iteration-0 pilot with a basis (IRLS of the polynomial alone; converged well before).
PILOT_IRLS_ITERS = 5


class _PolyPilot:
    """The polynomial pilot of one entry: ``μ = φ(z)ᵀc`` with its GLS standard deviation ``√(φᵀ V φ)``."""

    def __init__(self, low, width, degree, coef, cov):
        self.low, self.width, self.degree, self.coef, self.cov = low, width, degree, coef, cov

    def predict(self, x: Tensor) -> Prediction:
        P = basis_features((x.to(torch.float64) - self.low) / self.width, self.degree)
        return Prediction(mean=P @ self.coef, sd=((P @ self.cov) * P).sum(-1).clamp_min(0.0).sqrt())


def _poly_pilots(
    cells: CellData, learn: list, ent: list, n: int, degree: int, *, signed: bool = False
) -> dict:
    """Iteration-0 pilots with a basis: per learned entry the polynomial of ``degree`` fitted to the cell means
    by iteratively reweighted least squares with the plug-in variances ``(Σ_kkΣ_ll + Σ_kl²)/count`` (from a
    pooled variance, :data:`PILOT_IRLS_ITERS` reweightings). Why not a GP with a pooled variance (the pilot
    without a basis): where Σ → 0 the pooled variance is far too large and elsewhere too small, and the
    pooled-variance GP then fitted a tiny lengthscale to the χ² scatter on some logs (``docs/decisions.md``,
    "The polynomial pilot")."""
    X, cnt = cells.x, cells.count.to(torch.float64)
    low = X.min(0).values
    width = (X.max(0).values - low).clamp_min(1e-12)
    P = basis_features((X - low) / width, degree)
    var = pooled_var(cells).expand_as(cells.mean).clone()
    out: dict = {}
    for _ in range(PILOT_IRLS_ITERS):
        for i in learn:
            v = var[:, i].clamp_min(VAR_FLOOR * float(var[:, i].max()) + 1e-300) / cnt
            w = v.rsqrt()
            # gelsd (SVD): CPU's default gelsy is not bitwise reproducible from run to run
            coef = torch.linalg.lstsq(P * w[:, None], cells.mean[:, i] * w, driver="gelsd").solution
            cov = torch.linalg.pinv((P * (w * w)[:, None]).T @ P, hermitian=True)
            out[i] = _PolyPilot(low, width, degree, coef, cov)
        var = _plugin_var(out, X, learn, ent, n, 0.0, signed=signed)
    return out


def pilot_hessian(pilot, n: int) -> Tensor:
    """∇²p ``(n, n)`` of a polynomial pilot (constant for a basis of degree ≤ 2), by autograd at one point."""
    x0 = pilot.low.to(torch.float64).unsqueeze(0) + 0.5 * pilot.width.to(torch.float64).unsqueeze(0)
    H = torch.autograd.functional.hessian(lambda v: pilot.predict(v.unsqueeze(0)).mean.sum(), x0[0])
    return H.reshape(n, n).detach()


def record_cell_bias_inputs(gp: GPModel, cells: CellData, pilot_H: Tensor | None, corrected: bool) -> None:
    """What the margin needs for the cell-target bias bound (:func:`ddscbf_gp.margins.cells.cell_bias_sup`), in
    ``gp.fit_info``: ``cell_spread (C,)`` (mean ‖x − x̄_c‖² of each cell's starts; zeros for replicates),
    ``cell_cov (C, n, n)`` (their covariance about the centroid) and
    ``pilot_hessian``: ∇² of the pilot whose cell average was subtracted (a polynomial's constant matrix; zeros
    when nothing was subtracted; None for a GP pilot, whose Hessian the bound takes at the fitted mean's)."""
    n = int(cells.x.shape[1])
    gp.fit_info["cell_spread"] = cells.spread.to(torch.float64).clone()
    cov = torch.zeros(cells.x.shape[0], n, n, dtype=torch.float64)
    if cells.starts is not None and cells.inv is not None:  # within-cell covariance of the starts (C, n, n)
        d = cells.starts.to(torch.float64) - cells.x.to(torch.float64)[cells.inv]
        cov.index_add_(0, cells.inv, d.unsqueeze(-1) * d.unsqueeze(-2))
        cov /= cells.count.to(torch.float64).clamp_min(1.0).view(-1, 1, 1)
    gp.fit_info["cell_cov"] = cov
    if not corrected:
        gp.fit_info["pilot_hessian"] = torch.zeros(n, n, dtype=torch.float64)
    else:
        gp.fit_info["pilot_hessian"] = None if pilot_H is None else pilot_H.clone()


def fit_cells(
    x,
    y,
    var,
    count,
    *,
    kernel,
    restarts,
    seed,
    basis=DEFAULT_BASIS,
    basis_residual="test",
    residual_region=None,
) -> GPModel:
    """Exact GP on cell means ``y (C,)`` with noise variances ``var/count`` (per-transition ``var`` floored);
    ``residual_region``: where a dropped basis residual must be negligible (:func:`~ddscbf_gp.learners.fit_gp`)."""
    v = var.clamp_min(VAR_FLOOR * float(var.max()) + 1e-300)
    return fit_gp(
        x,
        y,
        (v / count).sqrt(),
        kernel=kernel,
        restarts=restarts,
        seed=seed,
        sparse=False,
        basis=basis,
        basis_residual=basis_residual,
        residual_region=residual_region,
    )


def fit_delta_cells(
    cells: CellData,
    *,
    kernel: str = "rbf",
    restarts: int = 2,
    noise: str = "plugin",
    plugin_iters: int = 1,
    plugin_upper: float | str = SCHEFFE,
    pilot_delta: float = PILOT_DELTA,
    cell_correction: bool = True,
    seed: int = 0,
    basis: str = DEFAULT_BASIS,
    cell_variance: bool = True,
    basis_residual: str = "test",
    refine: bool = True,
) -> GPModel:
    """Δ-mode on logs: the existing heteroscedastic GP on aggregated ``q = ½eᵀ∇²h e/dt`` (with the explicit
    basis ``basis``, :data:`DEFAULT_BASIS`: Δ_h = ½ tr(Σ∇²h) is quadratic when b is affine and ∇²h constant).

    Plug-in variance of one q: ``½ tr((∇²hΣ)²) ≤ 2Δ²`` when ∇²h is semi-definite (eigenvalues of
    ∇²hΣ share a sign, Σλ² ≤ (Σλ)²; equality for rank-one b), so ``2Δ̂²`` is used there; otherwise
    (indefinite ∇²h) the cells' empirical variance is used and ``fit_info['noise']`` says so. As in
    :func:`fit_sigma`, the pilot is taken at ``|Δ̂| + c·sd`` (c: :func:`pilot_multiplier`; Scheffé's for the
    polynomial pilot with ``plugin_upper = "scheffe"``, at ``pilot_delta``), averaged over each cell's start
    states (``cell_variance``).
    """
    if noise not in NOISE_MODELS:
        raise ConfigError(f"noise: got {noise!r}, choose one of {NOISE_MODELS}")
    check_plugin_upper(plugin_upper, pilot_delta)
    band = {"pilot_band": None, "pilot_delta": 0.0, "pilot_multiplier": None}
    cnt = cells.count.to(torch.float64)
    y = cells.mean[:, 0]
    emp = cells.empirical_var()[:, 0]
    used = noise if (noise == "empirical" or cells.hess_semidefinite) else "empirical (indefinite Hessian)"

    def fit(x, y_, v, c):
        return fit_cells(
            x,
            y_,
            v,
            c,
            kernel=kernel,
            restarts=restarts,
            seed=seed,
            basis=basis,
            basis_residual=basis_residual,
            residual_region=cells.box,
        )

    shift_from = None  # the model whose cell averages were subtracted from the targets (the correction)
    if used.startswith("empirical"):
        gp = fit(cells.x, y, emp, cnt)
    else:
        var = pooled_var(cells)[0].expand_as(y)
        shift = torch.zeros_like(y)
        fits = plugin_iters + 1

        def plug(model, c: float) -> Tensor:  # pessimistic plug-in, as in fit_sigma: 2(|Δ̂| + c·sd)²
            def v(x):
                pr = model.predict(x)
                return 2.0 * (pr.mean.to(torch.float64).abs() + c * pr.sd.to(torch.float64)) ** 2

            return cells.average_over_starts(v, cell_variance)

        gp_upper = PLUGIN_UPPER if plugin_upper == SCHEFFE else float(plugin_upper)

        if basis_degree(basis) >= 0 and plugin_iters >= 1:  # the IRLS pilot of fit_sigma (n = 1, Σ ≡ Δ)
            pilot = _poly_pilots(cells, [0], [(0, 0)], 1, basis_degree(basis), signed=True)[0]
            if refine and cells.starts is not None:  # as in fit_sigma; the SD of one q is √2|Δ̂|
                cells = cells.refine(pilot.predict(cells.starts).mean.to(torch.float64).abs().unsqueeze(-1))
                cnt, y = cells.count.to(torch.float64), cells.mean[:, 0]
                shift = torch.zeros_like(y)
            c = pilot_multiplier(
                plugin_upper, features=int(pilot.coef.shape[0]), entries=1, pilot_delta=pilot_delta
            )
            var = plug(pilot, c)
            band = {
                "pilot_band": "scheffe" if plugin_upper == SCHEFFE else "pointwise",
                "pilot_delta": float(pilot_delta) if plugin_upper == SCHEFFE else 0.0,
                "pilot_multiplier": c,
            }
            shift = cells.correction(pilot) if cell_correction else shift
            shift_from = pilot if cell_correction else None
            fits = plugin_iters
        for it in range(fits):
            gp = fit(cells.x, y - shift, var, cnt)
            if it < fits - 1:
                var = plug(gp, gp_upper)
                band = {"pilot_band": "pointwise", "pilot_delta": 0.0, "pilot_multiplier": gp_upper}
                if cell_correction:
                    shift = cells.correction(gp)
                    shift_from = gp
    corrected = shift_from is not None and cells.starts is not None
    record_cell_bias_inputs(
        gp,
        cells,
        pilot_hessian(shift_from, int(cells.x.shape[1])) if isinstance(shift_from, _PolyPilot) else None,
        corrected,
    )
    gp.fit_info.update(
        {
            "target": "delta",
            "noise": used,
            "cell_correction": bool(
                cell_correction and not used.startswith("empirical") and cells.starts is not None
            ),
            "cells": int(cells.x.shape[0]),
            "transitions": int(cells.transitions),
            "cells_per_dim": cells.cells_per_dim,
            "refined": cells.meta.get("refined"),
            "max_cell_spread": float(cells.spread.max()),
            **band,
        }
    )
    return gp
