"""``cvxpy``: the reference model (DPP parameters, solved by PIQP through cvxpy), for tests; ~100× slower."""

from __future__ import annotations

import warnings

import numpy as np

from .per_state import _PerStateSolver, _Workspace
from .piqp_backend import PIQP_SETTINGS
from .problem import _FAILED, _INFEASIBLE, _SOLVED


class _CvxpyWorkspace(_Workspace):
    def __init__(self, R: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> None:
        import cvxpy as cp

        super().__init__(R, lo, hi, k)
        self._cp = cp
        p = self.p
        self.u = cp.Variable(p)
        self.q, self.G, self.h = cp.Parameter(p), cp.Parameter((k, p)), cp.Parameter(k)
        self.constraint = self.G @ self.u <= self.h
        objective = cp.Minimize(0.5 * cp.quad_form(self.u, cp.psd_wrap(R)) + self.q @ self.u)
        self.problem = cp.Problem(objective, [self.constraint, self.u >= lo, self.u <= hi])

    def _solve_one(self, q, G, h, x, lam) -> int:
        cp = self._cp
        self.q.value, self.G.value, self.h.value = q, G, h
        try:
            with warnings.catch_warnings():  # "Solution may be inaccurate": reported as FAILED below
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=cp.PIQP, **PIQP_SETTINGS)
        except cp.SolverError:
            return _FAILED
        if self.problem.status == cp.OPTIMAL:
            x[:], lam[:] = self.u.value, self.constraint.dual_value
            return _SOLVED
        return _INFEASIBLE if self.problem.status == cp.INFEASIBLE else _FAILED


class CvxpySolver(_PerStateSolver):
    """Reference model in cvxpy (DPP parameters, ``solver=cp.PIQP``), one solve per state (~0.7 ms each).

    cvxpy status ``optimal`` → SOLVED, ``infeasible`` → INFEASIBLE, anything else (including
    ``optimal_inaccurate`` and solver errors) → FAILED.
    """

    name = "cvxpy"
    workspace_type = _CvxpyWorkspace
