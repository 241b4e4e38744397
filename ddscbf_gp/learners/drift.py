"""The drift error ``d = f_true − f`` learned from the same one-step transitions as Δ or Σ.

Under Euler–Maruyama the innovation ``e = x' − x − (f + g u) dt`` of a transition has the mean ``d(x) dt``
and the covariance ``Σ(x) dt``, so the per-point (or per-cell) means of ``e/dt`` estimate d with standard
errors ``sd(e)/(dt √n)``. The drift enters the generator as ``∇h·d``, so the filter adds ``∇h·d̂`` to
``L_f h`` and its margin covers ``|∇h·(d − d̂)| ≤ Σ_i |∂_i h| |d_i − d̂_i|`` beside the Δ error: a union bound,
the confidence δ split evenly between Δ and the learned coordinates of d.

Coordinates of d:

- **declared zeros** (``structure``: the rows of f the model may get wrong; e.g. the kinematic rows
  ``θ̇ = ω`` of a mechanical system are exact): d̂_i = 0, nothing paid;
- **dropped**: the data are consistent with ``d_i = 0`` at the N points (``T_i = Σ_k (d̃_ik/se_ik)²`` below the
  ``1 − α`` quantile of χ²_N, α the coordinate's share of δ: a correct f is taken for a drift with probability
  ≤ α; on the cells of a log, those with fewer than :data:`TEST_MIN_COUNT` transitions enter as one merged
  cell, so every term is a self-normalised mean of many transitions); d̂_i = 0, the filter uses the model's f
  on that row. Dropping is never trusted blindly — the dangerous error is a drift that is there but too small
  for the test — so the margin still pays a bound on ``|d_i|`` (``DriftConfig.dropped_bound``):

  - ``"gp"`` (default): a GP with an explicit linear basis (the basis' coefficients carry their posterior
    covariance, so a constant offset the test missed is in the SD, unlike a fitted constant mean) on the row's
    data, and ``|d_i(x)| ≤ |μ_i(x)| + m_i(x)`` with ``m_i`` the row's margin of the experiment's kind at the
    row's share of δ. It pools the N points, so it shrinks like the posterior SD rather than like one point's
    SE; it carries the margin kind's assumptions (d_i a sample of, or bounded in the RKHS of, the fitted prior).
  - ``"bonferroni"``: ``U_i = max_k |d̃_ik| + z·se_ik`` (z the Bonferroni normal quantile over the N points at
    the same share), a simultaneous upper confidence bound on ``|d_i|`` at the data points; between them it
    assumes |d_i| no larger than at the points (the design covers C); on a log's cells it takes each cell's
    SE as exact, which cells with a handful of transitions make optimistic. No smoothness assumed, but it pays
    one point's resolution (≈ 5–10 SE) everywhere.

  A row observed without noise (every SE at the floor: the per-point values are d_i itself) pays ``U_i`` under
  either choice — there it is the exact maximum of |d_i| at the points, and a GP on exact zeros is degenerate;
- **learned**: a heteroscedastic GP on ``(x_k, d̃_ik, se_ik)`` (the Δ-mode GP of :func:`fit_gp_config`), its margin
  of the experiment's kind at its share of δ (:func:`ddscbf_gp.margins.drift.drift_margins`).

A learned coordinate and a GP-bounded dropped one carry their margin kind's own assumptions.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from statistics import NormalDist

import torch
from torch import Tensor

from ..errors import ConfigError

__all__ = ["DriftConfig", "DriftModel", "fit_drift", "refine_on_cells"]

#: the smallest standard error of a drift estimate (state units per second): a noise-free row of the state has
#: e_i/dt = d_i exactly, and its SE is round-off
SE_FLOOR = 1e-9

#: cells of a log with fewer transitions enter the keep/drop test merged into one: their mean over a standard
#: error from a handful of transitions is t-distributed with few degrees of freedom (and the noise varies within
#: a cell), whose heavy tails inflate a χ² statistic of (d̃/se)² far above its nominal level
TEST_MIN_COUNT = 30

#: how a dropped row's |d_i| is bounded (see the module docstring)
DROPPED_BOUNDS = ("gp", "bonferroni")


@dataclass(frozen=True, kw_only=True)
class DriftConfig:
    """How the drift error is learned: ``structure``, the rows of f that may be wrong (None: all);
    ``dropped_bound``, how a row the test drops is still bounded (:data:`DROPPED_BOUNDS`)."""

    structure: tuple | None = None
    dropped_bound: str = "gp"

    def __post_init__(self) -> None:
        if self.dropped_bound not in DROPPED_BOUNDS:
            raise ConfigError(f"gp.drift_bound: got {self.dropped_bound!r}, choose one of {DROPPED_BOUNDS}")
        if self.structure is not None:
            s = tuple(self.structure)
            if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in s):
                raise ConfigError(
                    f"gp.drift_structure: got {self.structure!r}, expected a list of state indices (e.g. [1])"
                )

    def rows(self, n: int) -> tuple[int, ...]:
        if self.structure is None:
            return tuple(range(n))
        bad = [i for i in self.structure if i >= n]
        if bad:
            raise ConfigError(
                f"gp.drift_structure: indices {bad} are not state coordinates of an n = {n} system"
            )
        return tuple(sorted(set(self.structure)))


class DriftModel:
    """``d̂(x) (B, n)`` with a margin on ``|∇h·(d − d̂)|`` for any barrier.

    ``models``: learned coordinate → GP (d̂_i = μ_i); ``bounds``: dropped coordinate → the GP whose
    ``|μ_i| + m_i`` bounds |d_i| (d̂_i = 0); ``margins``: coordinate of either → its margin; ``dropped``: dropped
    coordinate → the Bonferroni bound ``U_i`` paid; ``tests``: per coordinate the decision and its numbers;
    ``grid``: the points of C the global values use.
    """

    def __init__(
        self,
        n: int,
        models: dict,
        margins: dict,
        dropped: dict,
        tests: dict,
        grid: Tensor,
        data: dict | None = None,
        bounds: dict | None = None,
    ):
        self.n = n
        self.models, self.margins, self.dropped, self.tests = models, margins, dropped, tests
        self.bounds: dict = dict(bounds or {})
        self.grid = grid
        #: coordinate → (X, y, se) the GP (learned or bound) was fitted on (for its margin; not saved)
        self.data: dict = dict(data or {})
        self._global: dict = {}

    @property
    def learned(self) -> list[int]:
        return sorted(self.models)

    @property
    def detected(self) -> bool:
        """Whether any coordinate of d was learned (the data showed a drift error)."""
        return bool(self.models)

    def __repr__(self) -> str:
        return (
            f"DriftModel(n={self.n}, learned={self.learned}, dropped={sorted([*self.dropped, *self.bounds])})"
        )

    def mean(self, x: Tensor) -> Tensor:
        """``d̂(x)``: ``(B, n)``; zero on declared and dropped coordinates; differentiable in ``x``."""
        cols = [
            self.models[i].mean(x).to(x.dtype) if i in self.models else torch.zeros(x.shape[0], dtype=x.dtype)
            for i in range(self.n)
        ]
        return torch.stack(cols, -1)

    def margin_for(self, x: Tensor, grad: Tensor) -> Tensor:
        """The pointwise bound ``Σ_i |v_i| m_i(x)`` on ``|v·(d − d̂)|`` for any vector field ``v = grad (B, n)``
        (∇h of a barrier, or ∇ψ of a degree-2 barrier's auxiliary)."""
        return self.terms(x, grad, scope="pointwise")[1]

    def terms(self, x: Tensor, grad: Tensor, *, scope: str = "pointwise", key=None) -> tuple[Tensor, Tensor]:
        """``(∇h·d̂ (B,), m_d (B,))`` at ``x (B, n)`` for a barrier with gradient ``grad (B, n)``.

        ``m_d = Σ_learned |∂_i h| m_i(x) + Σ_GP-bounded |∂_i h| (|μ_i(x)| + m_i(x)) + Σ_Bonferroni |∂_i h| U_i``;
        ``scope="global"``: its sup over the grid, computed once per ``key`` (a barrier) from ``grad_fn`` — see
        :meth:`global_value`.
        """
        effect = torch.zeros(x.shape[0], dtype=x.dtype)
        margin = torch.zeros(x.shape[0], dtype=x.dtype)
        for i, gp in self.models.items():
            pred = gp.predict(x)
            effect = effect + grad[:, i] * pred.mean.to(x.dtype)
            if scope == "pointwise":
                margin = margin + grad[:, i].abs() * self.margins[i].at(x, pred).to(x.dtype)
        if scope == "pointwise":
            for i in self.bounds:
                margin = margin + grad[:, i].abs() * self.row_bound(i, x).to(x.dtype)
            for i, u in self.dropped.items():
                margin = margin + grad[:, i].abs() * u
        else:
            margin = torch.full_like(margin, self._global[key])
        return effect, margin

    def global_value(self, grad_fn, key) -> float:
        """``sup_grid m_d``: the drift part of Proposition 1's constant margin for the barrier ``key``."""
        if key not in self._global:
            g = grad_fn(self.grid)
            self._global[key] = float(self.terms(self.grid, g, scope="pointwise")[1].max()) if len(g) else 0.0
        return self._global[key]

    def row_bound(self, i: int, x: Tensor) -> Tensor:
        """The bound on ``|d_i − d̂_i|`` at ``x (B, n)``: the margin of a learned row, ``|μ_i| + m_i`` of a
        GP-bounded dropped one, ``U_i`` of a Bonferroni-bounded one, 0 on a declared zero."""
        if i in self.models:
            return self.margins[i].pointwise(x).to(torch.float64)
        if i in self.bounds:
            pred = self.bounds[i].predict(x)
            return (pred.mean.abs() + self.margins[i].at(x, pred)).to(torch.float64)
        if i in self.dropped:
            return torch.full((x.shape[0],), float(self.dropped[i]), dtype=torch.float64)
        return torch.zeros(x.shape[0], dtype=torch.float64)

    def summary(self) -> dict:
        return {
            "learned": self.learned,
            "dropped": {str(k): v for k, v in sorted(self.dropped.items())},
            "bounded": sorted(self.bounds),
            "tests": {str(k): v for k, v in sorted(self.tests.items())},
            "margins": {str(i): m.to_dict() for i, m in sorted(self.margins.items())},
        }


def fit_drift(
    X: Tensor,
    d_mean: Tensor,
    d_se: Tensor,
    *,
    config: DriftConfig,
    gp_config,
    grid: Tensor,
    grad_sup: Tensor,
    delta: float,
    cells=None,
) -> DriftModel:
    """Fit the drift error from per-point estimates ``d_mean, d_se (N, n)`` at ``X (N, n)``: the keep/drop
    test per coordinate and a GP per kept one. The margins are added by
    :func:`ddscbf_gp.margins.drift.drift_margins` (a layer above).

    ``grad_sup (n,)``: ``sup_C |∂_i h|`` over every barrier (reported: the effect bound of a dropped row);
    ``delta``: the share of the confidence given to each coordinate that is tested (the χ² test's level and the
    Bonferroni bound's); ``cells``: the :class:`~ddscbf_gp.data.cells.CellData` the estimates come from (a
    log), whose cells with few transitions the test merges (:data:`TEST_MIN_COUNT`).
    """
    from scipy import stats as sps

    from .gp import fit_gp_config

    N, n = X.shape
    rows = config.rows(n)
    z = NormalDist().inv_cdf(1.0 - delta / (2.0 * N))
    models, dropped, tests, data, bounds = {}, {}, {}, {}, {}
    for i in range(n):
        if i not in rows:
            tests[i] = {"decision": "declared zero"}
            continue
        y, se = d_mean[:, i], d_se[:, i].clamp_min(SE_FLOOR)
        stat, df = _chi2_statistic(y, se, cells, i)
        p_value = float(sps.chi2.sf(stat, df=df))
        upper = float((y.abs() + z * se).max())
        tests[i] = {
            "chi2": stat,
            "df": df,
            "p_value": p_value,
            "level": delta,
            "upper_bound": upper,
            "effect_bound": upper * float(grad_sup[i]),
            "z": z,
        }
        if p_value > delta:  # consistent with d_i = 0: dropped (d̂_i = 0), a bound on |d_i| still paid
            tests[i]["decision"] = "dropped"
            noise_free = bool((d_se[:, i] <= SE_FLOOR).all())
            if config.dropped_bound == "bonferroni" or noise_free:
                dropped[i] = upper
                tests[i]["bound"] = "bonferroni"
                continue
            tests[i]["bound"] = "gp"
            bound_config = replace(gp_config, basis="linear", mean="zero", basis_residual="test")
            bounds[i] = fit_gp_config(X, y, se, bound_config)
            data[i] = (X, y, se)
            continue
        tests[i]["decision"] = "learned"
        scale = float(y.std()) if N > 1 else 1.0
        se_fit = torch.clamp(
            se, min=1e-6 * max(scale, 1e-12)
        )  # a noise-free coordinate: e_i/dt is d_i exactly
        models[i] = fit_gp_config(X, y, se_fit, gp_config)
        data[i] = (X, y, se_fit)
    return DriftModel(n, models, {}, dropped, tests, grid, data, bounds)


def _chi2_statistic(y: Tensor, se: Tensor, cells, i: int) -> tuple[float, int]:
    """``(Σ_k (d̃_k/se_k)², degrees of freedom)`` of row ``i``; on ``cells``, the cells with fewer than
    :data:`TEST_MIN_COUNT` transitions pooled into one term (their transitions' mean over its standard error
    from their pooled sample variance)."""
    if cells is None:
        return float(((y / se) ** 2).sum()), int(y.shape[0])
    big = cells.count >= TEST_MIN_COUNT
    stat = float(((y[big] / se[big]) ** 2).sum())
    df = int(big.sum())
    small = ~big
    c = cells.count[small].to(torch.float64)
    n = float(c.sum())
    if n >= 2:
        total = float((c * cells.mean[small, i]).sum())
        mean = total / n
        var = max(float(cells.sumsq[small, i].sum()) - n * mean * mean, 0.0) / (n - 1)
        se_small = max((var / n) ** 0.5, SE_FLOOR)
        stat += (mean / se_small) ** 2
        df += 1
    return stat, max(df, 1)


def refine_on_cells(model: DriftModel, cells, gp_config) -> DriftModel:
    """A second pass for drift cells of a log (per-transition targets ``e/dt`` kept in ``cells``).

    A cell's mean of ``e/dt`` estimates the cell average of d, and its sample variance holds the spread of d
    across the cell beside the noise (on a noise-free row it is all spread). With the first-pass GP μ as a
    pilot, each learned row is refitted on targets corrected to the centroid, ``ȳ_c − (mean_c μ(x_j) − μ(x̄_c))``,
    with standard errors from the residuals ``e_j/dt − μ(x_j)`` (their sample variance over the cell, ddof 1,
    over its count; the pooled variance where a cell has one transition) — the Σ model's cell correction
    (:meth:`~ddscbf_gp.data.cells.CellData.correction`) applied to d.
    """
    from .gp import fit_gp_config

    if cells.targets is None or cells.inv is None or not model.models:
        return model
    c = cells.count.to(torch.float64)
    C = cells.x.shape[0]
    for i, gp in list(model.models.items()):
        mu = torch.cat(
            [
                gp.predict(cells.starts[s : s + 65536]).mean.to(torch.float64)
                for s in range(0, cells.starts.shape[0], 65536)
            ]
        )
        avg = torch.zeros(C, dtype=torch.float64).index_add_(0, cells.inv, mu) / c
        y = cells.mean[:, i] - (avg - gp.predict(cells.x).mean.to(torch.float64))
        r = cells.targets[:, i] - mu
        rbar = torch.zeros(C, dtype=torch.float64).index_add_(0, cells.inv, r) / c
        ss = torch.zeros(C, dtype=torch.float64).index_add_(0, cells.inv, (r - rbar[cells.inv]) ** 2)
        pooled = float(ss.sum() / (c - 1).clamp_min(0).sum().clamp_min(1))
        var = torch.where(c >= 2, ss / (c - 1).clamp_min(1), torch.full_like(ss, pooled))
        se = (var / c).sqrt().clamp_min(SE_FLOOR)
        scale = float(y.std()) if C > 1 else 1.0
        se = torch.clamp(se, min=1e-6 * max(scale, 1e-12))
        model.models[i] = fit_gp_config(cells.x, y, se, gp_config)
        model.data[i] = (cells.x, y, se)
        model.tests[i]["refined_on_cells"] = True
    return model
