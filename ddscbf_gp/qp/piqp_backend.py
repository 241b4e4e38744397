"""``piqp``: PIQP's dense interior-point solver per state, hard and elastic (the library's only PIQP import)."""

from __future__ import annotations

import math

import numpy as np
import piqp
import torch

from ..errors import ConfigError
from .per_state import _PerStateSolver, _Workspace
from .problem import _FAILED, _INFEASIBLE, _SOLVED, QPSpec, _most_safe

#: PIQP settings of both backends that call it (``piqp`` directly, ``cvxpy`` as solver options).
#: Tight tolerances, the duality gap included, make them agree with ``exact`` to ~1e-10: with the default
#: gap tolerance (1e-8) a weakly active bound is off by up to ~1e-5. The Ruiz preconditioner is off because
#: with it PIQP 0.6.4 cycles to MAX_ITER on some trivial problems (p = 1, a far-from-active constraint such as
#: 0.109 u <= 2.6 inside the box [-0.56, 0.72]); without it none of 60 000 random test problems failed.
PIQP_SETTINGS: dict[str, float | int] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "eps_duality_gap_abs": 1e-14,
    "eps_duality_gap_rel": 1e-14,
    "preconditioner_iter": 0,
}


class _PiqpWorkspace(_Workspace):
    def __init__(self, R: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> None:
        super().__init__(R, lo, hi, k)
        self.solver = piqp.DenseSolver()
        self.solver.settings.verbose = False
        for key, value in PIQP_SETTINGS.items():
            setattr(self.solver.settings, key, value)
        p = self.p
        self.solver.setup(P=R, c=np.zeros(p), G=np.zeros((k, p)), h_u=np.zeros(k), x_l=lo, x_u=hi)

    def _solve_one(self, q, G, h, x, lam) -> int:
        self.solver.update(c=q, G=G, h_u=h)
        status = self.solver.solve()
        if status == piqp.PIQP_SOLVED:
            x[:], lam[:] = self.solver.result.x, self.solver.result.z_u
            return _SOLVED
        return _INFEASIBLE if status == piqp.PIQP_PRIMAL_INFEASIBLE else _FAILED


class PiqpSolver(_PerStateSolver):
    """PIQP's dense solver, set up once per constraint count k and updated per state (any k, any SPD ``R``).

    The constraint ``a + c u >= 0`` is passed as ``G u <= h_u`` with ``G = −c``, ``h_u = a``; the objective as
    ``P = R``, linear term ``−R u_nom``. PIQP_PRIMAL_INFEASIBLE → INFEASIBLE; any other status but
    PIQP_SOLVED → FAILED.
    """

    name = "piqp"
    workspace_type = _PiqpWorkspace


class ElasticPiqpSolver:
    """The always-feasible slack QP per state, PIQP set up once per constraint count m:

    ``min ½(u−u_nom)ᵀR(u−u_nom) + ρ₁1ᵀs + ½ρ₂|s|²  s.t.  a + c u + s ≥ 0,  s ≥ 0,  lo ≤ u ≤ hi``.

    With ``ρ₁`` above the largest constraint multiplier the slack is zero wherever the hard QP is
    feasible (exact penalty). A state that PIQP does not solve falls back to the most-safe input.
    Returns ``(u (B, p), slack (B, m), fallback (B,) bool)``.
    """

    name = "piqp-elastic"

    def __init__(self, *, R=None, lo, hi, linear_weight: float = 1e4, quadratic_weight: float = 1.0) -> None:
        for key, v in (("linear_weight", linear_weight), ("quadratic_weight", quadratic_weight)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{key}: got {v!r}, the slack penalty weight must be a finite number > 0")
        self.spec = QPSpec(R=R, lo=lo, hi=hi)
        self.rho1, self.rho2 = float(linear_weight), float(quadratic_weight)
        self._solvers: dict[int, piqp.DenseSolver] = {}

    def _solver(self, m: int) -> piqp.DenseSolver:
        if m not in self._solvers:
            p = self.spec.p
            P = np.zeros((p + m, p + m))
            P[:p, :p] = self.spec.R.numpy()
            P[p:, p:] = self.rho2 * np.eye(m)
            s = piqp.DenseSolver()
            s.settings.verbose = False
            for key, value in PIQP_SETTINGS.items():
                setattr(s.settings, key, value)
            G = np.zeros((m, p + m))
            G[:, p:] = -np.eye(m)
            xl = np.r_[self.spec.lo.numpy(), np.zeros(m)]
            xu = np.r_[self.spec.hi.numpy(), np.full(m, np.inf)]
            s.setup(P=P, c=np.zeros(p + m), G=G, h_u=np.zeros(m), x_l=xl, x_u=xu)
            self._solvers[m] = s
        return self._solvers[m]

    def solve(self, u_nom, a, c):
        batch = self.spec.batch(u_nom, a, c)
        q, Gu, h = batch.solver_form()  # G u <= h with G = −c, h = a
        B, m, p = batch.B, batch.k, batch.p
        solver = self._solver(m)
        eye = -np.eye(m)
        cz = np.empty(p + m)
        cz[p:] = self.rho1
        x = np.zeros((B, p + m))
        ok = np.zeros(B, dtype=bool)
        G = np.empty((m, p + m))
        G[:, p:] = eye
        for b in range(B):
            cz[:p] = q[b]
            G[:, :p] = Gu[b]
            solver.update(c=cz, G=G, h_u=h[b])
            if solver.solve() == piqp.PIQP_SOLVED:
                x[b], ok[b] = solver.result.x, True
        kw = {"dtype": batch.u_nom.dtype, "device": batch.u_nom.device}
        u = torch.as_tensor(x[:, :p], **kw).clamp(
            batch.lo, batch.hi
        )  # interior-point iterates sit ~1e-10 outside
        slack = torch.as_tensor(x[:, p:], **kw).clamp_min(0)
        fallback = torch.as_tensor(~ok, device=kw["device"])
        if bool(fallback.any()):
            idx = fallback.nonzero().squeeze(-1)
            u[idx] = _most_safe(batch.a[idx], batch.c[idx], batch.lo, batch.hi)
            slack[idx] = (-batch.values(u)[idx]).clamp_min(0)
        return u, slack, fallback
