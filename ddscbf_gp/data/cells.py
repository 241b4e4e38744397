r"""Cells of a regular grid over the state box X: how logged transitions become GP observations.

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

The Σ-mode targets ``T_kl = e_k e_l / dt`` (:func:`sigma_cells`), the Δ-mode targets
``q = ½ eᵀ∇²h e / dt`` (:func:`delta_cells`) and the drift targets ``e/dt`` (:func:`drift_cells`) of a
:class:`~ddscbf_gp.data.logs.TransitionLog` are aggregated here; exact replicates of Algorithm 1
(:func:`sigma_cells_replicates`) are the ``cells_per_dim=None`` case. The GP fits of these cells are in
:mod:`ddscbf_gp.learners`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..errors import ConfigError, DataError, ShapeError

__all__ = [
    "CellData",
    "MAX_CELLS",
    "cell_index",
    "pooled_var",
    "entries_for",
    "aggregate",
    "sigma_cells",
    "sigma_cells_replicates",
    "delta_cells",
    "drift_cells",
]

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
        return torch.where(c >= 2, var, pooled_var(self).expand_as(var))


def pooled_var(cells: CellData) -> Tensor:
    """Pooled per-transition variance ``(E,)`` of the targets over all transitions."""
    c = cells.count.to(torch.float64).unsqueeze(-1)
    tot = (cells.mean * c).sum(0) / c.sum()
    return (cells.sumsq.sum(0) / c.sum() - tot**2).clamp_min(1e-300) * c.sum() / (c.sum() - 1).clamp_min(1)


def cell_index(x: Tensor, low: Tensor, width: Tensor, per_dim: int) -> Tensor:
    """Flat index ``(B,)`` of the cell of ``x (B, n)`` in the grid of ``per_dim`` cells per axis over the box
    ``[low, low + width]`` (``(n,)`` each; points outside are clamped to the border cells)."""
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
        key = cell_index(x, low, width, per_dim)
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
