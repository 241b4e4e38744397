"""The per-state backends' shared loop: one solver workspace per constraint count k, a solve per state."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch
from torch import Tensor

from ..errors import ShapeError
from .problem import _INFEASIBLE, QPBatch, _Solver


class _Workspace:
    """A per-state solver set up for fixed dimensions ``(p, k)``; solves a batch in solver form state by state."""

    def __init__(self, R: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> None:
        self.p, self.k = R.shape[0], k

    def solve_all(
        self, q: np.ndarray, G: np.ndarray, h: np.ndarray, skip: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve ``min ½uᵀRu + q_bᵀu  s.t.  G_b u <= h_b, lo <= u <= hi`` for each row b.

        Args: ``q (B, p)``, ``G (B, k, p)``, ``h (B, k)`` float64; ``skip (B,)`` bool: rows known to be
        infeasible, reported INFEASIBLE without a solve. Shapes are checked before any update (PIQP ignores
        a wrong-dimension update and silently returns the previous answer).
        Returns ``x (B, p)``, ``lam (B, k)`` (multipliers of ``G u <= h``) and ``code (B,)`` int8.
        """
        B, p, k = q.shape[0] if q.ndim == 2 else "B", self.p, self.k
        for name, arr, shape in (("q", q, (B, p)), ("G", G, (B, k, p)), ("h", h, (B, k))):
            if arr.shape != shape:
                raise ShapeError(
                    f"{name}: got shape {arr.shape}, expected ({', '.join(map(str, shape))}) "
                    f"for a solver set up with p={p}, k={k}"
                )
        x, lam = np.zeros((B, p)), np.zeros((B, k))
        code = np.full(B, _INFEASIBLE, dtype=np.int8)
        for b in range(B) if skip is None else np.flatnonzero(~skip):
            code[b] = self._solve_one(q[b], G[b], h[b], x[b], lam[b])
        return x, lam, code

    def _solve_one(self, q: np.ndarray, G: np.ndarray, h: np.ndarray, x: np.ndarray, lam: np.ndarray) -> int:
        """Solve one state, write the solution into ``x (p,)`` and ``lam (k,)``, return the status code."""
        raise NotImplementedError


class _PerStateSolver(_Solver):
    """A backend that loops over states with one :class:`_Workspace` per constraint count k."""

    workspace_type: ClassVar[type[_Workspace]]

    def __init__(self, *, R=None, lo, hi, tol: float = 1e-9) -> None:
        super().__init__(R=R, lo=lo, hi=hi, tol=tol)
        self._workspaces: dict[int, _Workspace] = {}

    def workspace(self, k: int) -> _Workspace:
        """The workspace for ``k`` constraints, set up on first use."""
        if k not in self._workspaces:
            s = self.spec
            self._workspaces[k] = self.workspace_type(s.R.numpy(), s.lo.numpy(), s.hi.numpy(), k)
        return self._workspaces[k]

    def _solve(self, batch: QPBatch) -> tuple[Tensor, Tensor, Tensor]:
        skip = batch.box_infeasible().cpu().numpy()
        x, lam, code = self.workspace(batch.k).solve_all(*batch.solver_form(), skip=skip)
        kw = {"dtype": batch.u_nom.dtype, "device": batch.u_nom.device}
        return (
            torch.as_tensor(x, **kw),
            torch.as_tensor(lam, **kw),
            torch.as_tensor(code, device=kw["device"]),
        )
