"""``exact``: the batched closed form for one constraint and a diagonal ``R`` (no loop over states)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..errors import ConfigError
from .problem import QPBatch, _Solver


class ExactSolver(_Solver):
    """Batched closed-form solution for one constraint and a diagonal ``R`` (no loop over states).

    With ``w = R⁻¹c``, the solution is ``u(λ) = clip(u_nom + λ w, lo, hi)`` for the smallest ``λ >= 0`` with
    ``φ(λ) = a + cᵀu(λ) >= 0``. ``φ`` is piecewise linear and nondecreasing; its breakpoints are where a
    component meets a bound, so sorting them and interpolating on the segment where ``φ`` crosses 0 gives
    ``λ*`` exactly. The problem is infeasible iff ``max_box φ = a + Σ_j max(c_j lo_j, c_j hi_j) < 0``.
    For p = 1 a short direct formula is used.
    """

    name = "exact"

    def __init__(self, *, R=None, lo, hi, tol: float = 1e-9) -> None:
        super().__init__(R=R, lo=lo, hi=hi, tol=tol)
        if not self.spec.is_diagonal:
            raise ConfigError(
                "R: the exact backend needs a diagonal R (it has off-diagonal entries); "
                "use make_solver('piqp', ...) for a general symmetric positive-definite R"
            )

    def _solve(self, batch: QPBatch) -> tuple[Tensor, Tensor, Tensor]:
        if batch.k != 1:
            raise ConfigError(
                f"a: the exact backend solves one constraint per state (k = 1), got k = {batch.k}; "
                "use make_solver('piqp', ...) for several constraints"
            )
        d, lo, hi = batch.R.diagonal(), batch.lo, batch.hi
        a, c, u_nom = batch.a[:, 0], batch.c[:, 0, :], batch.u_nom
        if batch.p == 1:
            u, lam = self._solve_scalar(a, c[:, 0], u_nom[:, 0], d, lo, hi)
            u, lam = u.unsqueeze(-1), lam.unsqueeze(-1)
        else:
            u, lam = self._solve_vector(a, c, u_nom, d, lo, hi)
        return u, lam, batch.box_infeasible().to(torch.int8)  # INFEASIBLE is 1

    @staticmethod
    def _solve_scalar(a: Tensor, c: Tensor, u_nom: Tensor, d: Tensor, lo: Tensor, hi: Tensor):
        """p = 1, all ``(B,)``: ``u = clip(u_nom)`` if that satisfies ``a + c u >= 0``, else the root ``−a/c``.

        Returns ``u``, ``λ`` (both ``(B,)``; meaningless where infeasible). ``λ = d (u − u_nom) / c`` from
        stationarity, floored at 0 for the degenerate case where the root is also a bound (then ``λ = 0`` and
        the bound multiplier carries stationarity).
        """
        u0 = u_nom.clamp(lo, hi)
        phi0 = torch.addcmul(a, c, u0)
        need = phi0 < 0
        u = torch.where(need, torch.addcdiv(u0, phi0, c, value=-1).clamp(lo, hi), u0)  # u0 − φ(u0)/c = −a/c
        lam = torch.where(need, ((u - u_nom) * d / c).clamp_min(0), 0)
        return u, lam

    @staticmethod
    def _solve_vector(a: Tensor, c: Tensor, u_nom: Tensor, d: Tensor, lo: Tensor, hi: Tensor):
        """p >= 2: ``a (B,)``, ``c (B, p)``, ``u_nom (B, p)`` → ``u (B, p)``, ``λ (B, 1)`` (junk where infeasible)."""
        u0 = u_nom.clamp(lo, hi)
        phi0 = a + (c * u0).sum(-1)
        w = c / d
        # Component j is free for λ in [t_in, t_out] (clipped to λ >= 0), where it leaves the bound it starts
        # at and reaches the other one; while free it adds s_j = c_j w_j >= 0 to the slope of φ.
        # Components with w_j = 0 never move: their events sit at 0 and change nothing.
        inv = torch.where(w == 0, 0, 1 / w)
        start = torch.where(w > 0, lo, hi)
        events = torch.cat([(start - u_nom) * inv, (lo + hi - start - u_nom) * inv], -1).clamp_min(0)
        s = c * w
        events, order = events.sort(-1)  # (B, 2p): the breakpoints of φ, ascending
        # Slope of φ after each breakpoint: +s_j where component j starts moving, −s_j where it stops.
        slope = torch.cat([s, -s], -1).gather(-1, order).cumsum(-1).clamp_min(0)
        # φ at the breakpoints (nondecreasing): φ(events[0]) = φ(0), since nothing moves before the first one.
        rise = (slope[:, :-1] * events.diff(dim=-1)).cumsum(-1)
        phi = torch.cat([phi0.unsqueeze(-1), phi0.unsqueeze(-1) + rise], -1)
        # Where needed φ(0) < 0 <= φ(last) = max φ: interpolate on the segment where φ crosses 0.
        m = torch.searchsorted(phi, phi0.new_zeros(phi0.shape[0], 1)).clamp(1, phi.shape[1] - 1) - 1
        rate = slope.gather(-1, m)
        lam = events.gather(-1, m) - phi.gather(-1, m) / torch.where(rate > 0, rate, 1)
        lam = torch.where((phi0 < 0).unsqueeze(-1), lam, 0)
        return (u_nom + lam * w).clamp(lo, hi), lam
