"""compute_margin: the one dispatch from a margin kind and a fitted learner to its :class:`Margin`
(:mod:`.paper`, :mod:`.lederer`, :mod:`.heuristic`, and :mod:`.sigma` for a Σ model's Δ̂_h), and
:func:`evaluate` (errors of a learner against the true Δ on a grid)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..box import Box
from ..errors import ConfigError, ShapeError
from ..learners.sigma import SigmaDelta
from .band import band_margin
from .cells import cell_bias_sup
from .core import (
    AUTO,
    Margin,
    MarginKind,
    as_points,
    as_vector,
    check_margin_options,
    resolve_beta,
    resolve_margin_kind,
)
from .heuristic import beta_margin, none_margin
from .lederer import lederer_margin
from .paper import paper_margin
from .sigma import sigma_margin

__all__ = ["compute_margin", "evaluate", "pilot_delta_of", "UNIFORM_KINDS"]


def compute_margin(
    kind: MarginKind | str,
    model,
    *,
    X: Tensor | None = None,
    y: Tensor | None = None,
    se: Tensor | None = None,
    bias_bound: Tensor | None = None,
    grid: Tensor | None = None,
    domain: Box | None = None,
    delta: float = 0.05,
    beta: float | None = None,
    epsilon: float = 0.0,
    lipschitz_delta: float | None = None,
    bias_fn=None,
    seed: int = 0,
    band_hyper: str = "laplace",
) -> Margin:
    """The margin of the given ``kind`` for a fitted learner.

    ``X (N, n)``, ``y (N,)``, ``se (N,)``: the training data (``paper``); ``bias_bound (N,)``: a
    bound on each estimate's deterministic bias (default 0); ``grid (G, n)``: points of the safe set
    C (the sup is taken over them); ``domain``: the state box X (``paper`` with a GP's L_Δ, and
    ``lederer``); ``delta`` ∈ (0, 1): failure probability; ``beta`` > 0 (``beta`` kind; ``None``: z_{1−δ}, the
    one-sided pointwise (1 − δ) bound, :func:`~ddscbf_gp.margins.core.resolve_beta`);
    ``epsilon`` ≥ 0: Proposition 1's ε, added to every kind; ``lipschitz_delta``: a known
    Lipschitz constant of Δ (``paper``); ``bias_fn``: ``x (B, n) ↦ |bias(x)| (B,)``, the estimator's
    bias as a function of the state (:meth:`Dataset.bias_function`). ``lederer`` adds its sup over
    the grid of C (the GP learns Δ + bias, and |Δ − μ| ≤ |Δ + b − μ| + sup_C |b|); a non-zero
    ``bias_bound`` without ``bias_fn`` is refused there (the max over the training points is not a
    bound over C). ``paper`` uses ``bias_bound`` (else ``bias_fn`` at the training points) in its δ.

    Breakdown keys — ``paper``: eta, delta, theta, L, L_mu, L_delta, L_delta_source,
    fill_distance, sigma (= η + δ + 2θ), epsilon, total (= σ + ε), confidence_delta;
    ``lederer``: tau, beta, gamma, L_k, L_mu (rigorous, used), L_mu_grid (max ‖∇μ‖, reported),
    L_delta, omega, norm_Kinv, norm_alpha, delta, delta_thm31, delta_L, log_covering, sd_max,
    tau_at_grid_edge (True when the best τ is an end of the τ grid),
    epsilon, total; ``band`` (:mod:`.band`; ``seed`` names its draws' streams, ``band_hyper`` ``laplace`` or
    ``none``): c, c_plugin, c_hyper, draws, rank_k, delta_split, grid_nodes, cells, claim, claim_text, …
    (a per-cell table; Δ-mode GPs and Σ models alike).

    A model fitted with a simultaneous (Scheffé) pilot band (``fit_info["pilot_delta"]`` = δ_p, cell fits of logs)
    has spent δ_p of the union bound: every uniform kind is computed at δ − δ_p, and its breakdown records
    ``pilot_delta`` and ``delta_total`` = δ.
    """
    if isinstance(kind, str) and kind == AUTO:
        dim = domain.dim if domain is not None else (None if grid is None else int(grid.shape[-1]))
        kind = resolve_margin_kind(kind, dim if dim is not None else getattr(model, "n", None))
    kind = check_margin_options(kind, delta=delta, beta=beta, epsilon=epsilon)
    pilot = pilot_delta_of(model) if kind in UNIFORM_KINDS else 0.0
    if pilot > 0.0:
        if not float(delta) > pilot:
            raise ConfigError(
                f"delta: got {delta:g}, but the model's Scheffé pilot band spent pilot_delta = {pilot:g}; need "
                "delta > pilot_delta (refit with a smaller pilot_delta)"
            )
        m = _compute_margin(
            kind, model, X=X, y=y, se=se, bias_bound=bias_bound, grid=grid, domain=domain,
            delta=float(delta) - pilot, beta=beta, epsilon=epsilon, lipschitz_delta=lipschitz_delta,
            bias_fn=bias_fn, seed=seed, band_hyper=band_hyper,
        )  # fmt: skip
        m.breakdown.update({"pilot_delta": pilot, "delta_total": float(delta)})
        return m
    return _compute_margin(
        kind, model, X=X, y=y, se=se, bias_bound=bias_bound, grid=grid, domain=domain, delta=delta,
        beta=beta, epsilon=epsilon, lipschitz_delta=lipschitz_delta, bias_fn=bias_fn, seed=seed,
        band_hyper=band_hyper,
    )  # fmt: skip


#: the kinds that claim a uniform bound with probability ≥ 1 − δ (they spend δ)
UNIFORM_KINDS = (MarginKind.BAND, MarginKind.LEDERER, MarginKind.LEDERER_PATCHED)


def pilot_delta_of(model) -> float:
    """δ_p a model's fit spent on a simultaneous pilot band (0 if none): a GP's ``fit_info`` or a Σ model's."""
    info = getattr(getattr(model, "sigma", model), "fit_info", None) or {}
    return float(info.get("pilot_delta") or 0.0)


def _compute_margin(
    kind: MarginKind,
    model,
    *,
    X,
    y,
    se,
    bias_bound,
    grid,
    domain,
    delta,
    beta,
    epsilon,
    lipschitz_delta,
    bias_fn,
    seed,
    band_hyper,
) -> Margin:
    """:func:`compute_margin` after the kind is resolved and checked and δ_p taken off."""
    if lipschitz_delta is not None and not (float(lipschitz_delta) >= 0.0 and math.isfinite(lipschitz_delta)):
        raise ConfigError(f"lipschitz_delta: got {lipschitz_delta!r}, need a finite value >= 0")
    delta, epsilon = float(delta), float(epsilon)
    beta_rule = "z_(1-delta): one-sided pointwise (1 - delta) bound" if beta is None else "user"
    beta = resolve_beta(beta, delta)
    n = getattr(model, "n", None)

    if kind is MarginKind.NONE:
        return none_margin(model, epsilon=epsilon)
    if kind is MarginKind.BAND:
        grid_b = as_points(grid, n, "grid")
        if domain is not None and domain.dim != grid_b.shape[1]:
            raise ShapeError(f"domain: has dimension {domain.dim}, grid has {grid_b.shape[1]}")
        bias_max = 0.0
        if bias_fn is not None:
            bias_max = float(torch.as_tensor(bias_fn(grid_b), dtype=torch.float64).abs().max())
        elif bias_bound is not None and float(torch.as_tensor(bias_bound).abs().max()) > 0.0:
            raise ConfigError(
                "bias_fn: the band margin needs the estimator's bias as a function of x (its sup over C), "
                "not bias_bound at the training points"
            )
        cb = cell_bias_sup(model, grid_b)
        m = band_margin(
            model,
            grid=grid_b,
            domain=domain,
            delta=delta,
            epsilon=epsilon,
            bias_max=bias_max + cb,
            seed=seed,
            hyper=band_hyper,
        )
        m.breakdown["cell_bias"] = cb
        return m
    if isinstance(model, SigmaDelta):  # Δ̂_h of a Σ model: per-entry bounds (margins/sigma.py)
        m = sigma_margin(
            kind,
            model,
            grid=as_points(grid, n, "grid"),
            domain=domain,
            delta=delta,
            beta=beta,
            epsilon=epsilon,
            compute_margin=compute_margin,
        )
        if kind is MarginKind.BETA:
            m.breakdown["beta_rule"] = beta_rule
        return m

    grid = as_points(grid, n, "grid")
    if domain is not None:
        if domain.dim != grid.shape[1]:
            raise ShapeError(f"domain: has dimension {domain.dim}, grid has {grid.shape[1]}")
        if not bool(domain.contains(grid, tol=1e-9 * max(domain.widths)).all()):
            raise ConfigError("grid: some points lie outside the domain box; the grid must sample C ⊂ X")

    if kind is MarginKind.BETA:
        m = beta_margin(model, grid=grid, beta=beta, epsilon=epsilon)
        m.breakdown["beta_rule"] = beta_rule
        return m

    if domain is None:
        raise ConfigError(f"domain: required for the {kind.value!r} margin (the state box X)")

    if kind is MarginKind.PAPER:
        if bias_bound is None and bias_fn is not None:
            bias_bound = torch.as_tensor(bias_fn(as_points(X, n, "X")), dtype=torch.float64).abs()
        return paper_margin(
            model,
            X=X,
            y=y,
            se=se,
            bias_bound=bias_bound,
            grid=grid,
            domain=domain,
            delta=delta,
            epsilon=epsilon,
            lipschitz_delta=lipschitz_delta,
        )
    if bias_fn is not None:
        bias_max = float(torch.as_tensor(bias_fn(grid), dtype=torch.float64).abs().max())
    else:
        bias_max = 0.0
        if bias_bound is not None:
            bb = as_vector(bias_bound, int(getattr(model, "N", len(bias_bound))), "bias_bound")
            if (bb < 0).any():
                raise ConfigError("bias_bound: must be >= 0 (a bound on |bias|)")
            if float(bb.max()) > 0.0:
                raise ConfigError(
                    "bias_fn: the lederer margin needs the estimator's bias as a function of x (its sup over C, "
                    "e.g. Dataset.bias_function(system)), not bias_bound at the training points"
                )
    cb = cell_bias_sup(model, grid)
    m = lederer_margin(
        model,
        grid=grid,
        domain=domain,
        delta=delta,
        epsilon=epsilon,
        bias_max=bias_max + cb,
        patched=kind is MarginKind.LEDERER_PATCHED,
    )
    m.breakdown["cell_bias"] = cb
    return m


def evaluate(model, margin: Margin, grid: Tensor, true_delta: Tensor) -> dict:
    """Errors of ``model`` against the true Δ on ``grid (G, n)`` (``true_delta (G,)``).

    Returns ``sup_error``, ``rmse``, ``sup_abs_delta``, ``max_excess`` (max of |μ − Δ| − m(x);
    ≤ 0 when the margin covers everywhere), ``max_excess_one_sided`` (max of μ − Δ − m(x): the side the
    filter needs, and the only side the one-sided ``band`` claims), ``margin_global`` and ``coverage``: fractions of grid
    points with |μ − Δ| ≤ m(x) (``margin``) and ≤ k·s(x) (``1sd``, ``2sd``, ``3sd``; None when the
    model has no uncertainty).
    """
    grid = as_points(grid, getattr(model, "n", None), "grid")
    true_delta = as_vector(true_delta, grid.shape[0], "true_delta")
    pred = model.predict(grid)
    err = (pred.mean.to(torch.float64) - true_delta).abs()
    m = margin.pointwise(grid).to(torch.float64)
    lower = pred.mean.to(torch.float64) - true_delta  # what the filter needs bounded: μ − Δ ≤ m
    cov = {"margin": float((err <= m).double().mean())}
    for k in (1, 2, 3):
        cov[f"{k}sd"] = (
            None if pred.sd is None else float((err <= k * pred.sd.to(torch.float64)).double().mean())
        )
    return {
        "sup_error": float(err.max()),
        "rmse": float(err.pow(2).mean().sqrt()),
        "sup_abs_delta": float(true_delta.abs().max()),
        "max_excess": float((err - m).max()),
        "max_excess_one_sided": float((lower - m).max()),
        "margin_global": margin.global_value,
        "margin_kind": margin.kind.value,
        "grid_points": int(grid.shape[0]),
        "coverage": cov,
    }
