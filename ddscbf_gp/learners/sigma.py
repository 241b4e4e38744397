r"""Σ-mode: a barrier-agnostic GP model of the diffusion Σ(x) = b bᵀ, learned from transitions.

Targets (DESIGN.md §7). For a transition ``(x, u) → x'`` over ``dt`` with the known drift
``F = f + g u``, the innovation ``e = x' − x − F dt`` is, under Euler–Maruyama, ``N(0, Σ(x) dt)``;
so ``T_kl = e_k e_l / dt`` is unbiased for ``Σ_kl(x)`` and (Isserlis) has variance
``v_kl(x) = Σ_kk Σ_ll + Σ_kl²``. One GP per unique entry ``(k, l), k ≤ l`` (or per entry among
the rows of b that a user declares possibly non-zero, ``structure``) gives
``Δ̂_h(x) = ½ tr(Σ̂(x) ∇²h(x))`` for **every** barrier h — also one written after the data.

**Aggregation (how 10⁶ transitions fit the memory budget).** Transitions are binned into the
cells of a regular grid over the state box X (``cells_per_dim`` per axis); a cell contributes one
observation: the mean target at the centroid x̄_c of its transition start states, with noise
variance ``v(x̄_c)/count_c``. For exact replicates (``cells_per_dim=None``: Algorithm 1, or
duplicates in a log) this is *exactly* equivalent to the GP on the individual targets with those
variances (the mean is sufficient for a common mean under equal Gaussian noise). For cells it is
an approximation: the cell mean estimates the average of Σ over the cell's start states, which
equals Σ(x̄_c) exactly when Σ is affine in x and differs by ≤ ½ sup‖∇²Σ_kl‖ · s_c² otherwise, with
``s_c² = mean ‖x − x̄_c‖²`` the cell's spread (reported as ``max_cell_spread`` in ``fit_info``; it
shrinks like the squared cell width). Small in absolute terms, that bias is many standard errors
where Σ → 0 (the noise ∝ Σ vanishes there, e.g. the pendulum at θ = 0), which made the posterior SD
overconfident on logs (``docs/decisions.md``, "Cell-centroid correction"); so each plug-in
iteration also corrects the targets by the pilot GP's cell average minus its centroid value
(:meth:`CellData.correction`, ``cell_correction=True``), leaving a second-order residual. The fit
then costs O(C³) for C occupied cells, independent of the number of transitions; binning and the
correction are O(M·C). Where Σ changes by a large factor inside a cell (next to a zero of Σ — the
pendulum's s²θ² at θ = 0, where a stabilising policy keeps most logged transitions) the equal-weight cell
mean also wastes information (5/9 of it in the cell [0, w] of θ², whatever w): after the polynomial pilot
such cells are halved along the axis that separates their noise SDs (:meth:`CellData.refine`; its measured
effect on the posterior SD and the error of Δ̂ is in ``docs/decisions.md``, "Cell refinement").

**Noise model (which and why).** ``noise="plugin"`` (default): the exact per-transition variance
``v_kl = Σ_kk Σ_ll + Σ_kl²`` evaluated at a pilot estimate Σ̂ — iteration 0 fits with a pooled
(homoscedastic) variance — with a basis (the default) the pilot is instead the polynomial alone, fitted by
IRLS (:func:`_poly_pilots`) — each further iteration (``plugin_iters``) plugs the previous means in
(diagonals clamped at ≥ 0, a floor of 1e−8·max v) and refits. It is right for Gaussian innovations
and stable in thin cells. The pilot's |Σ̂_kl| is taken at its upper value ``|μ| + plugin_upper·sd``
(:data:`PLUGIN_UPPER` = 2): where the logs are thin an underestimated pilot would understate the
noise and make the GP overconfident. The alternative ``noise="empirical"`` uses each cell's sample variance
of the targets (pooled where a cell has < 2 transitions); with few transitions per cell (the
exploration-log case) those variances are themselves χ²-noisy, often far too small, which makes
the GP overconfident exactly where the data are thin — ``tests/test_sigma.py``
(``test_plugin_noise_model_vs_empirical``) measures both on the same data: at 10⁴ pendulum ×10
transitions the empirical model's uniform margin is exceeded (max excess > 0), the plug-in's is not. (Fitting the Gaussian likelihood of e itself
would need a non-Gaussian-likelihood GP per entry and is not done.)

Margin (:func:`ddscbf_gp.margins.sigma.sigma_margin`): per-entry Lederer et al. (2019) bounds, each at confidence
``1 − δ/E`` (union bound over the E learned entries), combined as
``|Δ_h − Δ̂_h| ≤ ½ Σ_kl |∇²h_kl(x)| m_kl(x)`` — a uniform bound on X for any barrier h; and the
heuristic β·sd(Δ̂_h). Entries whose every target is below ``zero_tol`` times the largest diagonal
target mean (e.g. the rows of b that are zero, observed exactly as zero innovations up to round-off)
are *structural zeros*: predicted 0 with margin 0, and listed in ``fit_info``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from ..errors import ConfigError, DataError, ModelError, ShapeError
from ..provenance import plain
from .base import Prediction, check_query, save_atomic
from .gp import GPModel, fit_gp
from .kernels import basis_degree, basis_features

__all__ = [
    "CellData",
    "SigmaModel",
    "SigmaDelta",
    "entries_for",
    "aggregate",
    "sigma_cells",
    "sigma_cells_replicates",
    "delta_cells",
    "fit_sigma",
    "fit_delta_cells",
    "data_reach",
]

SIGMA_FORMAT = "ddscbf_gp.SigmaModel"
SIGMA_VERSION = 1
NOISE_MODELS = ("plugin", "empirical")
#: Relative variance floor of the plug-in noise model.
VAR_FLOOR = 1e-8
#: Cell refinement (:meth:`CellData.refine`): split a cell whose mean keeps less than this fraction of its
#: transitions' information, with at least this many transitions, at most this many halvings per axis, while
#: the cells number at most this factor times the original.
REFINE_EFFICIENCY = 0.9
REFINE_MIN_COUNT = 4
REFINE_LEVELS = 4
REFINE_GROWTH = 2


def entries_for(n: int, structure=None) -> list[tuple[int, int]]:
    """Unique entries ``(k, l), k ≤ l`` of Σ among the rows ``structure`` of b that may be non-zero (all if None)."""
    rows = list(range(n)) if structure is None else sorted({int(r) for r in structure})
    if not rows or any(r < 0 or r >= n for r in rows):
        raise ConfigError(
            f"noise_structure: got {structure!r}; give the rows of b (0..{n - 1}) that may be non-zero, e.g. [0]"
        )
    return [(k, m) for i, k in enumerate(rows) for m in rows[i:]]


@dataclass(frozen=True, kw_only=True)
class CellData:
    """Aggregated targets: centroids ``x (C, n)``, ``count (C,)``, per-entry ``mean (C, E)``, ``sumsq (C, E)``
    (sum of squared targets), ``spread (C,)`` (mean ‖x − x̄‖² in the cell)."""

    x: Tensor
    count: Tensor
    mean: Tensor
    sumsq: Tensor
    spread: Tensor
    entries: list
    cells_per_dim: int | None
    transitions: int
    hess_semidefinite: bool | None = None  # Δ-mode: ∇²h semi-definite on every transition (plug-in 2Δ̂² valid)
    meta: dict = field(default_factory=dict)
    starts: Tensor | None = field(default=None, repr=False)  # (M, n) transition starts (cells only)
    inv: Tensor | None = field(default=None, repr=False)  # (M,) cell of each transition
    targets: Tensor | None = field(default=None, repr=False)  # (M, E) per-transition targets (cells only)
    box: tuple | None = field(default=None, repr=False)  # (low, high) of the state box X (cells only)
    levels: Tensor | None = field(
        default=None, repr=False
    )  # (M, n) halvings of each transition's cell per axis
    #: exact replicates: the drift targets e/dt per point as cells (:func:`sigma_cells_replicates`)
    drift: CellData | None = field(default=None, repr=False)

    def refine(self, sd: Tensor) -> CellData:
        """Split the cells where aggregation loses information, given per-transition target SDs ``sd (M, E)``.

        Why: a cell's mean target weights its transitions equally, but their noise SDs s_i ∝ Σ(x_i) differ
        wherever Σ changes by a large factor inside the cell — next to a zero of Σ (the pendulum's s²θ² at
        θ = 0, exactly where a stabilising policy keeps the logs). For Σ = c·Σ₀ the cell mean then carries a
        fraction ``eff = (Σ s_i)² / (count·Σ s_i²)`` of its transitions' information about c (Cauchy–Schwarz;
        5/9 for the cell [0, w] of θ², whatever w). So each cell with ``eff <`` :data:`REFINE_EFFICIENCY`
        (the smallest over entries) and at least :data:`REFINE_MIN_COUNT` transitions is halved along the axis
        that best separates its s_i (largest between-halves sum of squares), the most lossy first (lost
        information count·(1 − eff)), at most :data:`REFINE_LEVELS` times per cell and while the cells number
        at most :data:`REFINE_GROWTH` × the original. Cells stay boxes of the grid refined by powers of two, so
        the correction and the plug-in variances apply unchanged. Exact replicates are returned as they are.
        """
        if self.starts is None or self.inv is None or self.targets is None or self.box is None:
            return self
        sd = torch.as_tensor(sd, dtype=torch.float64)
        M, n = self.starts.shape
        if sd.ndim != 2 or sd.shape[0] != M or sd.shape[1] < 1:
            raise ShapeError(
                f"sd: got {tuple(sd.shape)}, expected ({M}, k): per-transition SDs of k ≥ 1 targets"
            )
        low, high = self.box
        z = ((self.starts - low) / (high - low)).clamp(0.0, 1.0)
        s = sd / sd.square().mean(0).sqrt().clamp_min(1e-300)  # each entry on its own scale
        lev = torch.zeros(M, n, dtype=torch.long) if self.levels is None else self.levels.clone()
        base = self.x.shape[0]
        budget = REFINE_GROWTH * base
        split = 0
        for _ in range(REFINE_LEVELS * n):
            inv, C = _refined_cells(z, lev, self.cells_per_dim)
            cnt = torch.bincount(inv, minlength=C).to(torch.float64)
            s1 = torch.zeros(C, s.shape[1], dtype=torch.float64).index_add_(0, inv, s)
            s2 = torch.zeros(C, s.shape[1], dtype=torch.float64).index_add_(0, inv, s * s)
            eff = (s1.square() / (cnt.unsqueeze(-1) * s2).clamp_min(1e-300)).min(-1).values
            room = budget - C
            cell_lev = torch.zeros(C, n, dtype=torch.long)
            cell_lev[inv] = lev  # one level vector per cell (cells are keyed by it)
            open_ = cell_lev < REFINE_LEVELS  # (C, n) axes that may still be halved
            bad = (eff < REFINE_EFFICIENCY) & (cnt >= REFINE_MIN_COUNT) & open_.any(-1)
            if room <= 0 or not bool(bad.any()):
                break
            loss = torch.where(bad, cnt * (1.0 - eff), torch.zeros_like(cnt))
            order = torch.argsort(loss, descending=True, stable=True)[: min(int(bad.sum()), room)]
            chosen = torch.zeros(C, dtype=torch.bool)
            chosen[order] = True
            # the axis of each chosen cell: largest between-halves sum of squares of s
            best = torch.full((C,), -1.0, dtype=torch.float64)
            axis = torch.zeros(C, dtype=torch.long)
            for d in range(n):
                half = (z[:, d] * self.cells_per_dim * 2.0 ** (lev[:, d] + 1)).floor().long() % 2
                c1 = torch.zeros(C, dtype=torch.float64).index_add_(0, inv, half.to(torch.float64))
                m1 = torch.zeros(C, s.shape[1], dtype=torch.float64).index_add_(
                    0, inv, s * half.unsqueeze(-1)
                )
                c0 = cnt - c1
                m0 = s1 - m1
                ss = (c0 * c1 / cnt.clamp_min(1.0)).unsqueeze(-1) * (
                    m0 / c0.clamp_min(1.0).unsqueeze(-1) - m1 / c1.clamp_min(1.0).unsqueeze(-1)
                ).square()
                ss = torch.where(open_[:, d], ss.sum(-1), torch.full_like(best, -1.0))
                better = ss > best
                best = torch.where(better, ss, best)
                axis = torch.where(better, torch.full_like(axis, d), axis)
            r = chosen[inv].nonzero().squeeze(-1)
            lev[r, axis[inv[r]]] += 1
            split += int(chosen.sum())
        if split == 0:
            return self
        inv, _ = _refined_cells(z, lev, self.cells_per_dim)
        out = _aggregate_by(
            self.starts, self.targets, inv, entries=self.entries, cells_per_dim=self.cells_per_dim
        )
        meta = {
            **self.meta,
            "refined": {"splits": split, "cells_before": base, "cells_after": int(out.x.shape[0])},
        }
        return CellData(
            **{
                **out.__dict__,
                "box": self.box,
                "levels": lev,
                "meta": meta,
                "hess_semidefinite": self.hess_semidefinite,
            }
        )

    def average_over_starts(self, fn, per_start: bool = True) -> Tensor:
        """``(C, ·)``: the cell averages of ``fn`` over the cells' transition start states (``per_start``; in
        chunks of 65536), or ``fn`` at the centroids (exact replicates, or ``per_start=False``)."""
        if not per_start or self.starts is None or self.inv is None:
            return fn(self.x)
        vals = torch.cat([fn(self.starts[s : s + 65536]) for s in range(0, self.starts.shape[0], 65536)])
        out = torch.zeros(self.x.shape[0], *vals.shape[1:], dtype=torch.float64).index_add_(0, self.inv, vals)
        return out / self.count.to(torch.float64).reshape(-1, *([1] * (vals.ndim - 1)))

    def correction(self, gp) -> Tensor:
        """Plug-in cell-average correction ``(C,)``: mean over a cell's starts of μ(x_i) minus μ(x̄_c).

        The cell mean target estimates the cell average of Σ_kl (not Σ_kl at the centroid); subtracting
        this difference under a pilot GP μ makes it a target for the centroid, up to the cell average of
        (Σ − μ) minus its centroid value (second order in the pilot's error). Zero for exact replicates.
        """
        if self.starts is None or self.inv is None:
            return torch.zeros(self.x.shape[0], dtype=torch.float64)
        mu = torch.cat(
            [
                gp.predict(self.starts[s : s + 65536]).mean.to(torch.float64)
                for s in range(0, self.starts.shape[0], 65536)
            ]
        )
        avg = torch.zeros(self.x.shape[0], dtype=torch.float64).index_add_(0, self.inv, mu) / self.count.to(
            torch.float64
        )
        return avg - gp.predict(self.x).mean.to(torch.float64)

    def empirical_var(self) -> Tensor:
        """Per-transition sample variance ``(C, E)`` (pooled over all transitions where count < 2)."""
        c = self.count.to(torch.float64).unsqueeze(-1)
        var = (self.sumsq - c * self.mean**2).clamp_min(0.0) / (c - 1).clamp_min(1)
        return torch.where(c >= 2, var, _pooled_var(self).expand_as(var))


def _cell_index(x: Tensor, low: Tensor, width: Tensor, per_dim: int) -> Tensor:
    idx = ((x - low) / width * per_dim).floor().clamp(0, per_dim - 1).long()
    mult = per_dim ** torch.arange(x.shape[1] - 1, -1, -1)
    return (idx * mult).sum(-1)


#: The most occupied cells an aggregation keeps (before refinement, which at most doubles them): the exact GP per
#: Σ entry costs O(C³) to fit and O(C²) per predicted state. A grid of ``cells_per_dim`` per axis has up to
#: ``cells_per_dim^n`` cells — 576 in 2-D at the default 24, but 24⁴ in 4-D, where nearly every transition of a log
#: opens its own cell — so above this cap the grid is coarsened to the finest resolution ≤ ``cells_per_dim``
#: that fits (the bias of coarser cells is what the centroid correction removes;
#: ``meta["cells_per_dim_requested"]`` records the request; the calibration per cap: ``docs/decisions.md``).
MAX_CELLS = 600


def _coarsened(
    x: Tensor, low: Tensor, width: Tensor, per_dim: int, max_cells: int | None
) -> tuple[int, Tensor]:
    """The finest resolution ≤ ``per_dim`` whose occupied cells number ≤ ``max_cells``, and its cell keys."""
    while True:
        key = _cell_index(x, low, width, per_dim)
        if max_cells is None or per_dim == 1 or int(torch.unique(key).numel()) <= max_cells:
            return per_dim, key
        per_dim -= 1


def aggregate(
    x: Tensor,
    targets: Tensor,
    *,
    domain,
    cells_per_dim: int | None,
    entries: list,
    max_cells: int | None = MAX_CELLS,
) -> CellData:
    """Bin ``x (M, n)`` with ``targets (M, E)`` into cells of X (or exact duplicates when ``cells_per_dim`` is None).

    ``max_cells``: coarsen the grid below ``cells_per_dim`` per axis until at most this many cells are occupied
    (:data:`MAX_CELLS`; None: never)."""
    if x.ndim != 2 or targets.ndim != 2 or targets.shape[0] != x.shape[0]:
        raise ShapeError(
            f"aggregate: got x {tuple(x.shape)} and targets {tuple(targets.shape)}, expected (M, n) and (M, E)"
        )
    M = x.shape[0]
    if M == 0:
        raise DataError(
            "transitions: none start in C ∩ X; collect more episodes or check the log against the system"
        )
    if cells_per_dim is None:
        _, inv = torch.unique(x, dim=0, return_inverse=True)
    else:
        if not isinstance(cells_per_dim, int) or cells_per_dim < 1:
            raise ConfigError(
                f"cells_per_dim: got {cells_per_dim!r}, need an integer >= 1 (or None for exact replicates)"
            )
        if max_cells is not None and (not isinstance(max_cells, int) or max_cells < 1):
            raise ConfigError(f"max_cells: got {max_cells!r}, need an integer >= 1 (or None for no cap)")
        low, high = domain.tensors(dtype=x.dtype)
        requested = cells_per_dim
        cells_per_dim, key = _coarsened(x, low, high - low, cells_per_dim, max_cells)
        _, inv = torch.unique(key, return_inverse=True)
    out = _aggregate_by(x, targets, inv, entries=entries, cells_per_dim=cells_per_dim)
    if cells_per_dim is None:
        return out
    meta = {**out.meta, "cells_per_dim_requested": requested, "max_cells": max_cells}
    return CellData(**{**out.__dict__, "box": (low, high), "meta": meta})


def _refined_cells(z: Tensor, lev: Tensor, per_dim: int) -> tuple[Tensor, int]:
    """Cell of each point ``z (M, n)`` in [0, 1]ⁿ whose axis d is cut into ``per_dim·2^lev[:, d]`` parts."""
    res = per_dim * 2**lev
    idx = torch.minimum((z * res).floor().long(), res - 1)
    span = int(per_dim * 2 ** int(lev.max())) if lev.numel() else per_dim
    base = (int(lev.max()) + 1) * span  # codes lev·span + idx per axis are < base
    if base ** z.shape[1] < 2**62:  # one int64 key per point (torch.unique over rows is ~50× slower)
        mult = base ** torch.arange(z.shape[1], dtype=torch.long)
        _, inv = torch.unique(((lev * span + idx) * mult).sum(-1), return_inverse=True)
    else:
        _, inv = torch.unique(torch.cat([lev, idx], -1), dim=0, return_inverse=True)
    return inv, int(inv.max()) + 1


def _aggregate_by(x: Tensor, targets: Tensor, inv: Tensor, *, entries: list, cells_per_dim) -> CellData:
    """Cell means, sums of squares, centroids and spreads of ``x (M, n)``, ``targets (M, E)`` by cell ``inv``."""
    M = x.shape[0]
    C = int(inv.max()) + 1
    count = torch.bincount(inv, minlength=C)
    cnt = count.to(x.dtype).unsqueeze(-1)
    xbar = torch.zeros(C, x.shape[1], dtype=x.dtype).index_add_(0, inv, x) / cnt
    mean = torch.zeros(C, targets.shape[1], dtype=x.dtype).index_add_(0, inv, targets) / cnt
    sumsq = torch.zeros(C, targets.shape[1], dtype=x.dtype).index_add_(0, inv, targets * targets)
    spread = torch.zeros(C, dtype=x.dtype).index_add_(0, inv, ((x - xbar[inv]) ** 2).sum(-1)) / count.to(
        x.dtype
    )
    cells = cells_per_dim is not None
    return CellData(
        x=xbar,
        count=count,
        mean=mean,
        sumsq=sumsq,
        spread=spread,
        entries=list(entries),
        cells_per_dim=cells_per_dim,
        transitions=M,
        starts=x if cells else None,
        inv=inv if cells else None,
        targets=targets if cells else None,
    )


def _sigma_targets(e: Tensor, dt: Tensor, entries: list) -> Tensor:
    k = torch.tensor([a for a, _ in entries])
    l_ = torch.tensor([b for _, b in entries])
    return e[:, k] * e[:, l_] / dt.reshape(-1, 1)


def _innovations(tr, system, drift) -> Tensor:
    """``e = x' − x − F dt``, less ``d̂(x) dt`` for a learned drift error (so e eᵀ/dt does not absorb d dᵀ dt)."""
    e = tr.innovations(system)
    if drift is not None and drift.detected:
        e = e - drift.mean(tr.x) * tr.dt.reshape(-1, 1)
    return e


def drift_cells(
    log, system, *, cells_per_dim: int | None = 24, max_cells: int | None = MAX_CELLS
) -> CellData:
    """Drift targets ``e/dt`` (means ``d(x) = f_true − f``) of the transitions of ``log`` starting in C ∩ X,
    aggregated into cells: one entry per state coordinate."""
    tr = log.transitions(system)
    e = tr.innovations(system)
    return aggregate(
        tr.x,
        e / tr.dt.reshape(-1, 1),
        domain=system.dynamics.domain,
        cells_per_dim=cells_per_dim,
        entries=[(i, i) for i in range(system.n)],
        max_cells=max_cells,
    )


def sigma_cells(
    log,
    system,
    *,
    cells_per_dim: int | None = 24,
    structure=None,
    drift=None,
    max_cells: int | None = MAX_CELLS,
) -> CellData:
    """Σ targets ``e eᵀ/dt`` of the transitions of ``log`` that start in C ∩ X, aggregated into cells
    (``drift``: a learned drift error subtracted from e first)."""
    tr = log.transitions(system)
    e = _innovations(tr, system, drift)
    ent = entries_for(system.n, structure)
    cd = aggregate(
        tr.x,
        _sigma_targets(e, tr.dt, ent),
        domain=system.dynamics.domain,
        cells_per_dim=cells_per_dim,
        entries=ent,
        max_cells=max_cells,
    )
    return cd


def delta_cells(
    log, system, *, cells_per_dim: int | None = 24, drift=None, max_cells: int | None = MAX_CELLS
) -> CellData:
    """Δ-mode targets ``q = ½ eᵀ∇²h(x) e/dt`` of the transitions of ``log`` starting in C ∩ X, aggregated
    (``drift``: a learned drift error subtracted from e first)."""
    tr = log.transitions(system)
    e = _innovations(tr, system, drift)
    H = system.barrier.hessian(tr.x)
    q = 0.5 * torch.einsum("bn,bnm,bm->b", e, H, e) / tr.dt
    ev = torch.linalg.eigvalsh(0.5 * (H + H.transpose(1, 2)))
    tol = 1e-12 * ev.abs().max().clamp_min(1e-300)
    semidef = bool((ev <= tol).all() or (ev >= -tol).all())
    cd = aggregate(
        tr.x,
        q.unsqueeze(-1),
        domain=system.dynamics.domain,
        cells_per_dim=cells_per_dim,
        entries=[("q", "q")],
        max_cells=max_cells,
    )
    return CellData(**{**cd.__dict__, "hess_semidefinite": semidef})


def sigma_cells_replicates(system, config, *, structure=None, centre: bool = False) -> CellData:
    """Algorithm 1 for Σ: N start points in C × n one-step draws each (u = 0), per-point sums of ``e eᵀ/dt``.

    Memory-bounded like :func:`ddscbf_gp.data.collect` (blocks of draws); exact replicates, so the
    aggregation is the exact sufficient statistic. Uses only the system's sampler. ``drift`` of the result
    holds the per-point drift targets e/dt; ``centre``: the Σ targets are the per-point sample covariances
    of e (ddof 1) over dt, which a drift error ``d`` does not bias (``e eᵀ/dt`` has the bias ``d dᵀ dt``).
    """
    from ..sde import make_generator

    gen = make_generator(config.seed)
    x = system.barrier.sample(config.points, gen, h_min=config.h_min, method=config.design)
    N, n, p, d, m = x.shape[0], system.n, system.p, system.d, config.draws
    ent = entries_for(n, structure)
    u = torch.zeros(N, p, dtype=x.dtype)
    sampler = system.sampler()
    per_draw = 8 * (d + 4 * n + 2 * len(ent) + 8)
    block = max(2, int(config.memory_mb * 2**20) // (per_draw * N))
    s1 = torch.zeros(N, len(ent), dtype=x.dtype)
    s2 = torch.zeros(N, len(ent), dtype=x.dtype)
    k = torch.tensor([a for a, _ in ent])
    l_ = torch.tensor([b for _, b in ent])
    es = torch.zeros(N, n, dtype=x.dtype)
    ess = torch.zeros(N, n, dtype=x.dtype)
    for j in range(0, m, block):
        mm = min(block, m - j)
        xi = torch.randn((N, mm, d), generator=gen, dtype=x.dtype)
        _, e = sampler.step_draws_innovations(x, u, config.dt, xi)
        t = e[..., k] * e[..., l_] / config.dt
        s1 += t.sum(1)
        s2 += (t * t).sum(1)
        es += e.sum(1)
        ess += (e * e).sum(1)
    count = torch.full((N,), m, dtype=torch.long)
    dt = config.dt
    drift = CellData(
        x=x,
        count=count,
        mean=es / (m * dt),
        sumsq=ess / dt**2,
        spread=torch.zeros(N, dtype=x.dtype),
        entries=[(i, i) for i in range(n)],
        cells_per_dim=None,
        transitions=N * m,
    )
    mean = s1 / m
    if centre:
        ebar = es / m
        mean = (s1 - m * ebar[:, k] * ebar[:, l_] / dt) / max(m - 1, 1)
    return CellData(
        x=x,
        count=count,
        drift=drift,
        mean=mean,
        sumsq=s2,
        spread=torch.zeros(N, dtype=x.dtype),
        entries=ent,
        cells_per_dim=None,
        transitions=N * m,
        meta={"source": "algorithm1", "points": N, "draws": m},
    )


# -- the model -------------------------------------------------------------------------------------


class SigmaModel:
    """A fitted model of Σ(x): one exact GP per learned entry (``None`` for structural zeros).

    ``predict(x)`` → ``(mean (B, E), sd (B, E))`` over ``entries``; ``matrix(x)`` → Σ̂ ``(B, n, n)``;
    ``for_barrier(barrier)`` → a Δ̂_h learner (:class:`SigmaDelta`). It carries no barrier.
    """

    def __init__(
        self, *, n: int, d: int | None, domain: dict, entries: list, models: list, fit_info: dict, cells: dict
    ):
        self.n, self.d, self.domain = int(n), d, {"low": list(domain["low"]), "high": list(domain["high"])}
        self.entries = [tuple(int(v) for v in e) for e in entries]
        self.models = models
        self.fit_info = fit_info
        self.cells = cells  # {"x": (C, n), "count": (C,), "cells_per_dim": int | None}

    @property
    def learned(self) -> list[int]:
        return [i for i, m in enumerate(self.models) if m is not None]

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x, _ = check_query(x, self.n)
        B, E = x.shape[0], len(self.entries)
        mean = torch.zeros(B, E, dtype=torch.float64)
        sd = torch.zeros(B, E, dtype=torch.float64)
        for i in self.learned:
            pr = self.models[i].predict(x)
            mean[:, i], sd[:, i] = pr.mean, pr.sd
        return mean, sd

    def entry_means(self, x: Tensor) -> Tensor:
        """Differentiable entry means ``(B, E)``."""
        cols = [
            self.models[i].mean(x) if self.models[i] is not None else torch.zeros(x.shape[0], dtype=x.dtype)
            for i in range(len(self.entries))
        ]
        return torch.stack(cols, -1)

    def matrix(self, x: Tensor) -> Tensor:
        """Σ̂(x) ``(B, n, n)`` (symmetric; not projected onto the PSD cone)."""
        mean, _ = self.predict(x)
        S = torch.zeros(x.shape[0], self.n, self.n, dtype=torch.float64)
        for i, (k, l_) in enumerate(self.entries):
            S[:, k, l_] = mean[:, i]
            S[:, l_, k] = mean[:, i]
        return S

    def check_compatible(self, system) -> None:
        """Raise :class:`ModelError` unless ``system`` has the same n and state box X (and d when known)."""
        if system.n != self.n:
            raise ModelError(
                f"model: fitted for n={self.n} states, system {system.name} has n={system.n}; fit a Σ model for this system"
            )
        dom = system.dynamics.domain.to_dict()
        if any(
            abs(a - b) > 1e-12 * max(1.0, abs(b))
            for a, b in zip(
                list(dom["low"]) + list(dom["high"]), self.domain["low"] + self.domain["high"], strict=True
            )
        ):
            raise ModelError(
                f"model: fitted on the state box X={self.domain}, system {system.name} has X={dom}; the Σ model is valid only on its own X — refit"
            )
        if self.d is not None and system.d != self.d:
            raise ModelError(
                f"model: fitted for d={self.d} noise channels, system {system.name} has d={system.d}; refit"
            )

    def for_barrier(self, barrier) -> SigmaDelta:
        if barrier.n != self.n:
            raise ModelError(f"barrier: has n={barrier.n}, the Σ model n={self.n}")
        return SigmaDelta(self, barrier)

    def save(self, path) -> Path:
        d = {
            "format": SIGMA_FORMAT,
            "version": SIGMA_VERSION,
            "n": self.n,
            "d": self.d,
            "domain": self.domain,
            "entries": [list(e) for e in self.entries],
            "models": [None if m is None else m.to_dict("ddscbf_gp.GPModel") for m in self.models],
            "fit_info": plain(self.fit_info, keep_tensors=True),
            "cells": plain(self.cells, keep_tensors=True),
        }
        path = Path(path)
        save_atomic(d, path)
        return path

    @classmethod
    def load(cls, path) -> SigmaModel:
        path = Path(path)
        if not path.is_file():
            raise ModelError(
                f"model: {str(path)!r} does not exist; fit one with `ddscbf-gp fit LOG --target sigma --out {path}`"
            )
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise ModelError(
                f"model: {str(path)!r} is not a ddscbf-gp model file ({type(exc).__name__}: {exc})"
            ) from exc
        if not isinstance(d, dict) or d.get("format") != SIGMA_FORMAT:
            fmt = d.get("format") if isinstance(d, dict) else None
            raise ModelError(
                f"model: {str(path)!r} holds {fmt!r}, expected a Σ model ({SIGMA_FORMAT}); fit one with --target sigma"
            )
        if d.get("version") != SIGMA_VERSION:
            raise ModelError(
                f"model: {str(path)!r} has version {d.get('version')}, this library reads {SIGMA_VERSION}"
            )
        return cls(
            n=d["n"],
            d=d["d"],
            domain=d["domain"],
            entries=d["entries"],
            models=[None if m is None else GPModel.from_dict(m) for m in d["models"]],
            fit_info=d["fit_info"],
            cells=d["cells"],
        )


class SigmaDelta:
    """Δ̂_h(x) = ½ tr(Σ̂(x)∇²h(x)) of a :class:`SigmaModel` for one barrier; the learner interface of the filters.

    ``predict(x)`` → ``Prediction(mean, sd)`` with sd² = Σ_e w_e² s_e² (entries' posteriors independent);
    ``weights(x)`` → ``w (B, E)`` (``½∇²h_kk`` on the diagonal, ``∇²h_kl`` off it).
    """

    def __init__(self, sigma: SigmaModel, barrier):
        self.sigma, self.barrier, self.n = sigma, barrier, sigma.n
        self._cache: tuple | None = None

    def weights(self, x: Tensor) -> Tensor:
        H = self.barrier.hessian(x.to(torch.float64))
        w = torch.stack([(0.5 if k == l_ else 1.0) * H[:, k, l_] for k, l_ in self.sigma.entries], -1)
        return w

    def entry_prediction(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(w, mean, sd)``, each ``(B, E)``; cached for the last ``x`` object (one GP pass per filter step)."""
        if self._cache is not None and self._cache[0] is x and self._cache[1] == x._version:
            return self._cache[2]
        mean, sd = self.sigma.predict(x)
        out = (self.weights(x), mean, sd)
        self._cache = (x, x._version, out)  # an in-place change of x bumps _version: no stale reuse
        return out

    def predict(self, x: Tensor) -> Prediction:
        w, mean, sd = self.entry_prediction(x)
        dt = x.dtype if x.is_floating_point() else torch.float64
        return Prediction(mean=(w * mean).sum(-1).to(dt), sd=((w * sd) ** 2).sum(-1).sqrt().to(dt))

    def mean(self, x: Tensor) -> Tensor:
        return (self.weights(x) * self.sigma.entry_means(x)).sum(-1)

    def __call__(self, x: Tensor) -> Prediction:
        return self.predict(x)


#: The explicit basis of the Σ-entry (and logs Δ-mode) GPs: a quadratic polynomial with a vague prior on its
#: coefficients plus the stationary GP for the residual (:func:`ddscbf_gp.learners.gp.fit_gp`, R&W §2.7).
#: Why: Σ = b bᵀ is exactly quadratic in x when b is affine — additive plus state-multiplicative noise, the
#: common noise models — and a stationary GP reverts to its constant mean where the logs thin out, so it
#: flattens a growing Σ exactly at the edges of C. Where Σ is not a polynomial the residual GP carries the rest
#: (``tests/test_basis.py``), kept only where :func:`ddscbf_gp.learners.gp_fit.residual_test` says the data
#: need it. The errors with and without the basis are in ``docs/decisions.md`` ("The explicit quadratic basis").
DEFAULT_BASIS = "quadratic"

#: Posterior SDs added to the pilot's |Σ̂_kl| in the plug-in variance of a cell's mean target. The pilot is
#: least accurate where the logs are thin, and there an underestimated Σ̂ gives an underestimated noise
#: variance 2Σ̂²/n — the GP then trusts a few low targets (χ²₁-distributed, skewed to small values) and is
#: overconfident. Evaluating the variance at the upper value is pessimistic exactly there and changes
#: little where the data are dense (sd ≪ μ). With the quadratic basis and its IRLS pilot the choice matters
#: less. The coverage measured with 0 and 2 is in ``docs/decisions.md`` ("The plug-in variance").
PLUGIN_UPPER = 2.0


def _pooled_var(cells: CellData) -> Tensor:
    """Pooled per-transition variance ``(E,)`` of the targets over all transitions."""
    c = cells.count.to(torch.float64).unsqueeze(-1)
    tot = (cells.mean * c).sum(0) / c.sum()
    return (cells.sumsq.sum(0) / c.sum() - tot**2).clamp_min(1e-300) * c.sum() / (c.sum() - 1).clamp_min(1)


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
    var = _pooled_var(cells).expand_as(cells.mean).clone()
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


def _fit_cells(
    x, y, var, count, *, kernel, restarts, seed, basis=DEFAULT_BASIS, basis_residual="test"
) -> GPModel:
    """Exact GP on cell means ``y (C,)`` with noise variances ``var/count`` (per-transition ``var`` floored)."""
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
    )


def fit_sigma(
    cells: CellData,
    *,
    system_spec: dict,
    kernel: str = "rbf",
    restarts: int = 2,
    noise: str = "plugin",
    plugin_iters: int = 1,
    plugin_upper: float = PLUGIN_UPPER,
    zero_tol: float = 1e-16,
    cell_correction: bool = True,
    seed: int = 0,
    basis: str = DEFAULT_BASIS,
    cell_variance: bool = True,
    basis_residual: str = "test",
    refine: bool = True,
) -> SigmaModel:
    """Fit one exact heteroscedastic GP per entry of Σ to aggregated targets (see the module docstring).

    ``system_spec``: ``System.spec()`` of the system (n, d and the state box X are stored).
    ``plugin_upper``: the plug-in variance Σ_kkΣ_ll + Σ_kl² of a cell is evaluated at the pilot's
    ``|μ| + plugin_upper·sd`` (see :data:`PLUGIN_UPPER`). ``basis``: the explicit polynomial basis of every
    entry's GP (:data:`DEFAULT_BASIS`). ``cell_variance``: the variance of a cell's mean target is the
    average of the per-transition plug-in variances over its start states, divided by the count — exact
    under the pilot; False evaluates it at the centroid, which understates it where v is convex (v ∝ Σ²
    near Σ = 0, by Jensen), the cells where the closed loop is most sensitive. ``basis_residual``: keep each
    entry's residual GP only where the evidence needs it (``test``, :func:`ddscbf_gp.learners.gp_fit.residual_test`)
    or always (``keep``). ``refine``: after the polynomial pilot, split the cells whose mean target wastes
    information (:meth:`CellData.refine`, the pilot's per-transition SDs); logs only, with a basis.
    """
    if not isinstance(plugin_upper, int | float) or not math.isfinite(plugin_upper) or plugin_upper < 0:
        raise ConfigError(f"plugin_upper: got {plugin_upper!r}, need a finite number >= 0 (posterior SDs)")
    if noise not in NOISE_MODELS:
        raise ConfigError(f"noise: got {noise!r}, choose one of {NOISE_MODELS}")
    if not isinstance(plugin_iters, int) or plugin_iters < 0:
        raise ConfigError(f"plugin_iters: got {plugin_iters!r}, need an integer >= 0")
    t0 = time.perf_counter()
    ent = cells.entries
    n = int(system_spec["n"])
    X, mean, cnt = cells.x, cells.mean, cells.count.to(torch.float64)
    diag = [i for i, (k, l_) in enumerate(ent) if k == l_]
    scale = float(mean[:, diag].abs().max()) if diag else 0.0
    if not scale > 0:
        raise DataError(
            "targets: every diagonal target e_k²/dt is zero; the log shows no noise at all (check dt and the drift)"
        )
    absmax = (cells.sumsq / cnt.unsqueeze(-1)).sqrt().max(0).values  # RMS-max per entry
    zero_diag = {ent[i][0] for i in diag if float(absmax[i]) <= zero_tol * scale}
    zero = [i for i, (k, l_) in enumerate(ent) if k in zero_diag or l_ in zero_diag]
    learn = [i for i in range(len(ent)) if i not in zero]
    emp = cells.empirical_var()
    models: list = [None] * len(ent)
    history = []

    shift = torch.zeros_like(mean)  # plug-in cell-average corrections (CellData.correction)

    def fit_all(var: Tensor, it: int) -> None:
        for i in learn:
            models[i] = _fit_cells(
                X,
                mean[:, i] - shift[:, i],
                var[:, i],
                cnt,
                kernel=kernel,
                restarts=restarts,
                seed=seed + 97 * i,
                basis=basis,
                basis_residual=basis_residual,
            )
        history.append(
            {
                "iteration": it,
                "neg_mll": [models[i].fit_info.get("best_neg_mll") for i in learn],
                "max_abs_cell_correction": float(shift.abs().max()),
            }
        )

    degree = basis_degree(basis)
    pilot_kind = None
    if noise == "empirical":
        fit_all(emp, 0)
    else:
        if degree >= 0 and plugin_iters >= 1:  # iteration 0: the basis alone by IRLS (no GP hyper-parameters)
            pilots = _poly_pilots(cells, learn, ent, n, degree)
            pilot_kind = f"{basis} IRLS ({PILOT_IRLS_ITERS} reweightings)"
            if refine and cells.starts is not None:  # split the cells whose mean wastes information
                sd = _plugin_var(pilots, cells.starts, learn, ent, n, 0.0)[:, learn].sqrt()
                cells = cells.refine(sd)
                X, mean, cnt = cells.x, cells.mean, cells.count.to(torch.float64)
                shift = torch.zeros_like(mean)
        else:  # iteration 0: a GP with one pooled variance
            fit_all(_pooled_var(cells).expand_as(mean).clone(), 0)
            pilots = {i: models[i] for i in learn}
            pilot_kind = "GP, pooled variance"
        for it in range(1, plugin_iters + 1):
            var = cells.average_over_starts(
                lambda x, p=pilots: _plugin_var(p, x, learn, ent, n, plugin_upper), cell_variance
            )
            if cell_correction:
                for i in learn:
                    shift[:, i] = cells.correction(pilots[i])
            fit_all(var, it)
            pilots = {i: models[i] for i in learn}
    info = {
        "target": "sigma",
        "entries": [list(e) for e in ent],
        "learned_entries": [list(ent[i]) for i in learn],
        "structural_zero_entries": [list(ent[i]) for i in zero],
        "noise": noise,
        "plugin_iters": plugin_iters if noise == "plugin" else 0,
        "plugin_upper": float(plugin_upper) if noise == "plugin" else None,
        "plugin_pilot": pilot_kind,
        "cell_variance": "average over starts" if cell_variance and cells.starts is not None else "centroid",
        "cell_correction": bool(cell_correction and noise == "plugin" and cells.starts is not None),
        "cells": int(X.shape[0]),
        "cells_per_dim": cells.cells_per_dim,
        "refined": cells.meta.get("refined"),
        "transitions": int(cells.transitions),
        "max_cell_spread": float(cells.spread.max()),
        "kernel": kernel,
        "basis": basis,
        "basis_residual": [models[i].fit_info.get("basis_residual") for i in learn],
        "restarts": restarts,
        "seed": seed,
        "history": history,
        "fit_seconds": time.perf_counter() - t0,
        **cells.meta,
    }
    return SigmaModel(
        n=n,
        d=system_spec.get("d"),
        domain=system_spec["domain"],
        entries=ent,
        models=models,
        fit_info=info,
        cells={"x": X.clone(), "count": cells.count.clone(), "cells_per_dim": cells.cells_per_dim},
    )


def fit_delta_cells(
    cells: CellData,
    *,
    kernel: str = "rbf",
    restarts: int = 2,
    noise: str = "plugin",
    plugin_iters: int = 1,
    plugin_upper: float = PLUGIN_UPPER,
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
    :func:`fit_sigma`, the pilot is taken at ``|Δ̂| + plugin_upper·sd`` (:data:`PLUGIN_UPPER`), averaged
    over each cell's start states (``cell_variance``).
    """
    if noise not in NOISE_MODELS:
        raise ConfigError(f"noise: got {noise!r}, choose one of {NOISE_MODELS}")
    cnt = cells.count.to(torch.float64)
    y = cells.mean[:, 0]
    emp = cells.empirical_var()[:, 0]
    used = noise if (noise == "empirical" or cells.hess_semidefinite) else "empirical (indefinite Hessian)"

    def fit(x, y_, v, c):
        return _fit_cells(
            x,
            y_,
            v,
            c,
            kernel=kernel,
            restarts=restarts,
            seed=seed,
            basis=basis,
            basis_residual=basis_residual,
        )

    if used.startswith("empirical"):
        gp = fit(cells.x, y, emp, cnt)
    else:
        var = _pooled_var(cells)[0].expand_as(y)
        shift = torch.zeros_like(y)
        fits = plugin_iters + 1

        def plug(model) -> Tensor:  # pessimistic plug-in, as in fit_sigma: 2(|Δ̂| + plugin_upper·sd)²
            def v(x):
                pr = model.predict(x)
                return 2.0 * (pr.mean.to(torch.float64).abs() + plugin_upper * pr.sd.to(torch.float64)) ** 2

            return cells.average_over_starts(v, cell_variance)

        if basis_degree(basis) >= 0 and plugin_iters >= 1:  # the IRLS pilot of fit_sigma (n = 1, Σ ≡ Δ)
            pilot = _poly_pilots(cells, [0], [(0, 0)], 1, basis_degree(basis), signed=True)[0]
            if refine and cells.starts is not None:  # as in fit_sigma; the SD of one q is √2|Δ̂|
                cells = cells.refine(pilot.predict(cells.starts).mean.to(torch.float64).abs().unsqueeze(-1))
                cnt, y = cells.count.to(torch.float64), cells.mean[:, 0]
                shift = torch.zeros_like(y)
            var = plug(pilot)
            shift = cells.correction(pilot) if cell_correction else shift
            fits = plugin_iters
        for it in range(fits):
            gp = fit(cells.x, y - shift, var, cnt)
            if it < fits - 1:
                var = plug(gp)
                if cell_correction:
                    shift = cells.correction(gp)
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
        }
    )
    return gp


def _residual_prior_sd(gp) -> float:
    """Prior SD of a GP's stationary part in original units — as ML-II fitted it, also where the residual test
    then switched the residual off (its outputscale at the bound would make every point look unreached)."""
    test = gp.fit_info.get("basis_residual")
    if test and not test.get("kept", True):
        return math.sqrt(float(test["fitted_outputscale"])) * gp.y_scale
    return math.sqrt(gp.hyperparameters["outputscale"])


def data_reach(
    model, grid: Tensor, *, domain, cells_x: Tensor, cells_per_dim: int | None, sd_ratio: float = 0.5
) -> dict:
    """Fraction of the grid of C within the data's reach: (a) grid points whose cell holds a transition,
    (b) points where every learned GP's posterior SD is ≤ ``sd_ratio`` × its prior SD (:func:`_residual_prior_sd`)."""
    grid = torch.as_tensor(grid, dtype=torch.float64)
    gps = [model.sigma.models[i] for i in model.sigma.learned] if isinstance(model, SigmaDelta) else [model]
    ok = torch.ones(grid.shape[0], dtype=torch.bool)
    for gp in gps:
        prior = _residual_prior_sd(gp)
        ok &= gp.predict(grid).sd.to(torch.float64) <= sd_ratio * prior
    out = {"sd_ratio": sd_ratio, "fraction_sd_below_ratio_of_prior": float(ok.double().mean())}
    if cells_per_dim is not None:
        low, high = domain.tensors(dtype=torch.float64)
        occupied = set(_cell_index(cells_x, low, high - low, cells_per_dim).tolist())
        gk = _cell_index(grid, low, high - low, cells_per_dim)
        out["fraction_in_occupied_cells"] = float(
            torch.tensor([int(k) in occupied for k in gk.tolist()]).double().mean()
        )
    return out
