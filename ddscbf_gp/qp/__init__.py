"""Safety-filter QPs, batched: a least-distance problem per state, with a fail-closed fallback.

For each of ``B`` states the filter solves

    minimise   ½ (u − u_nom)ᵀ R (u − u_nom)        over u ∈ R^p
    subject to a_i + c_iᵀ u ≥ 0   (i = 1..k),    lo ≤ u ≤ hi.

The backends (:data:`BACKENDS`, built by :func:`make_solver`) share the validation, the fallback and the
diagnostics of :mod:`.problem`:

* ``exact`` (:class:`ExactSolver`): batched closed form in torch, no loop over states; one constraint
  (k = 1) and a diagonal ``R`` — the paper's one-barrier filter;
* ``enum`` (:class:`EnumSolver`): batched active-set enumeration for small problems (p ≤ 3, k + 2p ≤ 16),
  exact, no loop over states — several barriers;
* ``piqp`` (:class:`PiqpSolver`): PIQP's dense interior-point solver, set up once per k and updated
  state by state (any k and any ``R``); :class:`ElasticPiqpSolver` is its always-feasible slack form;
* ``cvxpy`` (:class:`CvxpySolver`): the reference model, about 100× slower than ``piqp``; for tests.

Fail closed: a state whose QP is not SOLVED never gets ``u_nom``. It gets :func:`most_safe_input`
(the input in the box that maximises the worst constraint value), and :attr:`QPResult.fallback` says so.
"""

from __future__ import annotations

from ..errors import ConfigError
from .cvxpy_backend import CvxpySolver
from .enum import MAX_INPUTS as ENUM_MAX_INPUTS
from .enum import MAX_ROWS as ENUM_MAX_ROWS
from .enum import EnumSolver
from .exact import ExactSolver
from .piqp_backend import PIQP_SETTINGS, ElasticPiqpSolver, PiqpSolver
from .problem import (
    QPBatch,
    QPResult,
    QPSolver,
    QPSpec,
    QPStatus,
    _most_safe,
    _Solver,
    kkt_residual,
    most_safe_input,
)

__all__ = [
    "QPStatus",
    "QPSpec",
    "QPBatch",
    "QPResult",
    "QPSolver",
    "BACKENDS",
    "ExactSolver",
    "EnumSolver",
    "PiqpSolver",
    "ElasticPiqpSolver",
    "CvxpySolver",
    "PIQP_SETTINGS",
    "ENUM_MAX_INPUTS",
    "ENUM_MAX_ROWS",
    "make_solver",
    "most_safe_input",
    "kkt_residual",
    "_most_safe",
    "_Solver",
]

#: Every backend of :func:`make_solver`, by name (the elastic slack QP is built by the m-constraint filter).
BACKENDS: dict[str, type[_Solver]] = {
    "exact": ExactSolver,
    "enum": EnumSolver,
    "piqp": PiqpSolver,
    "cvxpy": CvxpySolver,
}


def make_solver(name: str, *, R=None, lo, hi, tol: float = 1e-9) -> QPSolver:
    """Build a filter-QP solver.

    Args:
        name: a key of :data:`BACKENDS`: ``"exact"`` (batched closed form; k = 1, diagonal R), ``"enum"``
            (batched enumeration; p ≤ 3), ``"piqp"`` or ``"cvxpy"`` (reference).
        R: ``(p, p)`` symmetric positive-definite weight; identity if ``None``.
        lo, hi: ``(p,)`` finite input bounds, ``lo < hi`` (tensors or sequences).
        tol: tolerance of the active-set flags in the result.
    """
    if name not in BACKENDS:
        raise ConfigError(f"name: unknown QP backend {name!r}; choose one of {sorted(BACKENDS)}")
    return BACKENDS[name](R=R, lo=lo, hi=hi, tol=tol)
