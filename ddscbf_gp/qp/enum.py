"""A batched exact solver for small filter QPs (few inputs, a few constraints, the box): active-set enumeration.

    minimise ½(u − u_nom)ᵀR(u − u_nom)   s.t.   a_j + c_jᵀu ≥ 0 (j = 1..k),   lo ≤ u ≤ hi.

Write all M = k + 2p inequalities as ``G u ≤ h``. For every set S of at most p rows with linearly
independent G_S (in the R⁻¹ metric), the R-projection of u_nom onto ``{G_S u = h_S}`` is a candidate;
the solution is the feasible candidate of least cost. Why this is exact: at the optimum u*, KKT gives
``R(u_nom − u*) = G_Aᵀλ, λ ≥ 0`` over the active rows A; by Carathéodory's theorem for cones the same
vector is a non-negative combination of a linearly independent subset S ⊆ A (|S| ≤ p), so u* is the
candidate of S, and every other feasible candidate costs at least as much. No feasible candidate ⇔ the
QP is infeasible (up to the feasibility tolerance), and the state falls back fail-closed like every
backend (:func:`ddscbf_gp.qp.most_safe_input`).

All candidates of all states are computed at once in torch (no loop over states): ``Σ_{s≤p} C(M, s)``
candidates per state, e.g. 56 for p = 2 and k = 6. Meant for p ≤ 3 and M ≤ 16 (checked); PIQP is the
general path. Degenerate ties (two nearly parallel constraint rows that are both needed) are resolved
by the tolerance; the test compares with PIQP on random instances.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from ..errors import ConfigError
from .problem import QPBatch, _Solver

__all__ = ["EnumSolver", "MAX_ROWS", "MAX_INPUTS"]

MAX_INPUTS = 3
MAX_ROWS = 16


def _rows_times(Gt: Tensor, u: Tensor) -> Tensor:
    """``(B, n, M)``: ``G_i · u_c`` for every row i of ``G`` (given as ``Gt = Gᵀ (B, p, M)``, contiguous) and every
    candidate c of ``u (B, n, p)``, summed over the p ≤ 3 inputs one product at a time (a broadcast product
    summed over p, or a batched matmul with inner size p, costs several times more)."""
    out = u[..., :1] * Gt[:, None, 0, :]
    for k in range(1, u.shape[-1]):
        out = out + u[..., k : k + 1] * Gt[:, None, k, :]
    return out


def _gram_solve(gram: Tensor, r: Tensor) -> tuple[Tensor, Tensor]:
    """``λ = gram⁻¹ r`` for the batched symmetric ``(…, s, s)`` Gram matrices of candidate active sets, and
    whether the rows are linearly independent (``|det| > 1e-12 · Π diag``). s = 1 and 2 in closed form (the
    batched LAPACK calls cost more than the arithmetic at this size); s = 3 through ``solve_ex``."""
    s = gram.shape[-1]
    diag = gram.diagonal(dim1=-2, dim2=-1)
    if s == 1:
        g = gram[..., 0, 0]
        ok = g.abs() > 1e-12 * g
        return torch.where(ok, r[..., 0] / torch.where(ok, g, 1.0), 0.0).unsqueeze(-1), ok
    if s == 2:
        a, b, d = gram[..., 0, 0], gram[..., 0, 1], gram[..., 1, 1]
        det = a * d - b * b
        ok = det.abs() > 1e-12 * diag.prod(-1)
        inv = torch.where(ok, 1.0 / torch.where(ok, det, 1.0), 0.0)
        r0, r1 = r[..., 0], r[..., 1]
        return torch.stack([(d * r0 - b * r1) * inv, (a * r1 - b * r0) * inv], -1), ok
    lam, info = torch.linalg.solve_ex(gram, r.unsqueeze(-1))
    ok = (torch.linalg.det(gram).abs() > 1e-12 * diag.prod(-1)) & (info == 0)
    return lam.squeeze(-1), ok


class EnumSolver(_Solver):
    """Batched active-set enumeration (see the module docstring); name ``"enum"``; any SPD ``R``, p ≤ 3."""

    name = "enum"

    def __init__(self, *, R=None, lo, hi, tol: float = 1e-9, feas_tol: float = 1e-9) -> None:
        super().__init__(R=R, lo=lo, hi=hi, tol=tol)
        if self.spec.p > MAX_INPUTS:
            raise ConfigError(
                f"inputs: the enum backend enumerates active sets for p <= {MAX_INPUTS} inputs, got p = {self.spec.p}; "
                "use qp = 'piqp'"
            )
        self.feas_tol = float(feas_tol)
        self._subsets: dict[int, list[Tensor]] = {}

    def subsets(self, M: int) -> list[Tensor]:
        """Per size s = 1..p, the ``(C(M, s), s)`` row indices of the candidate active sets."""
        if M not in self._subsets:
            p = self.spec.p
            self._subsets[M] = [
                torch.tensor(list(itertools.combinations(range(M), s)), dtype=torch.long)
                for s in range(1, min(p, M) + 1)
            ]
        return self._subsets[M]

    def _solve(self, batch: QPBatch) -> tuple[Tensor, Tensor, Tensor]:
        B, k, p = batch.B, batch.k, batch.p
        M = k + 2 * p
        if M > MAX_ROWS:
            raise ConfigError(
                f"a: the enum backend takes k + 2p <= {MAX_ROWS} rows, got k = {k} constraints and p = {p}; use qp = 'piqp'"
            )
        R, u0 = batch.R, batch.u_nom
        eye = torch.eye(p, dtype=R.dtype, device=R.device)
        G = torch.cat([-batch.c, eye.expand(B, p, p), -eye.expand(B, p, p)], 1)  # (B, M, p)
        h = torch.cat([batch.a, batch.hi.expand(B, p), -batch.lo.expand(B, p)], 1)  # (B, M)
        Rinv = torch.linalg.inv(R)
        W = G @ Rinv  # rows G_i R⁻¹
        r = (G @ u0.unsqueeze(-1)).squeeze(-1) - h  # (B, M): G u0 − h (> 0 where u0 violates row i)
        scale = 1 + h.abs() + (G.abs() * u0.abs().unsqueeze(1)).sum(-1)
        # S = ∅: u0 itself, the solution wherever it is feasible (every other candidate costs ≥ 0); the
        # candidates are enumerated only for the states where it is not
        ok0 = (r <= self.feas_tol * scale).all(-1)
        best_cost = torch.where(ok0, 0.0, torch.inf).to(R.dtype)
        best_u = u0.clone()
        best_lam = torch.zeros(B, M, dtype=R.dtype, device=R.device)
        rows = (~ok0).nonzero().squeeze(-1)
        if rows.numel():
            c_cost, c_u, c_lam = self._enumerate(G[rows], W[rows], r[rows], h[rows], u0[rows], R, M)
            best_cost[rows], best_u[rows], best_lam[rows] = c_cost, c_u, c_lam
        solved = torch.isfinite(best_cost)
        u = best_u.clamp(batch.lo, batch.hi)
        code = torch.where(solved, 0, 1).to(torch.int8)  # no feasible candidate: INFEASIBLE
        return u, best_lam[:, :k], code

    def _enumerate(self, G, W, r, h, u0, R, M) -> tuple[Tensor, Tensor, Tensor]:
        """Over the non-empty candidate sets: the least feasible cost (inf if none), its u and its λ ≥ 0."""
        B = G.shape[0]
        Gt, Gt_abs = G.transpose(-1, -2).contiguous(), G.abs().transpose(-1, -2).contiguous()  # (B, p, M)
        best_cost = torch.full((B,), torch.inf, dtype=R.dtype, device=R.device)
        best_u = u0.clone()
        best_lam = torch.zeros(B, M, dtype=R.dtype, device=R.device)
        for idx in self.subsets(M):
            GS = G[:, idx]  # (B, n, s, p)
            WS = W[:, idx]
            gram = WS @ GS.transpose(-1, -2)  # (B, n, s, s) = G_S R⁻¹ G_Sᵀ
            rS = r[:, idx]  # (B, n, s)
            lam, independent = _gram_solve(gram, rS)  # independent: linearly independent rows
            u = u0.unsqueeze(1) - (WS.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)  # (B, n, p)
            viol = _rows_times(Gt, u) - h.unsqueeze(1)  # (B, n, M)
            sc = 1 + h.abs().unsqueeze(1) + _rows_times(Gt_abs, u.abs())
            feas = (viol <= self.feas_tol * sc).all(-1) & independent
            d = u - u0.unsqueeze(1)
            cost = 0.5 * ((d @ R) * d).sum(-1)
            cost = torch.where(feas, cost, torch.inf)
            cmin, j = cost.min(1)
            better = cmin < best_cost
            if bool(better.any()):
                rows = torch.arange(B, device=R.device)
                best_cost = torch.where(better, cmin, best_cost)
                best_u = torch.where(better.unsqueeze(-1), u[rows, j], best_u)
                lam_full = torch.zeros(B, M, dtype=R.dtype, device=R.device)
                lam_full.scatter_(1, idx[j], lam[rows, j].clamp_min(0))
                best_lam = torch.where(better.unsqueeze(-1), lam_full, best_lam)
        return best_cost, best_u, best_lam
