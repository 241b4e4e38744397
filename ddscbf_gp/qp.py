"""Safety-filter QPs, batched: a least-distance problem per state, with a fail-closed fallback.

For each of ``B`` states the filter solves

    minimise   ½ (u − u_nom)ᵀ R (u − u_nom)        over u ∈ R^p
    subject to a_i + c_iᵀ u ≥ 0   (i = 1..k),    lo ≤ u ≤ hi.

Three backends share the validation (:class:`QPSpec`, :meth:`QPSpec.batch`), the fallback and the
diagnostics (:class:`QPResult`):

* ``exact`` (:class:`ExactSolver`): batched closed form in torch, no loop over states; one constraint
  (k = 1) and a diagonal ``R``;
* ``piqp`` (:class:`PiqpSolver`): PIQP's dense interior-point solver, set up once per k and updated
  state by state (the per-state reference path, any k and any ``R``);
* ``cvxpy`` (:class:`CvxpySolver`): the reference model (DPP parameters, solved by PIQP through cvxpy),
  about 100× slower than ``piqp``; for tests.

Fail closed: a state whose QP is not SOLVED never gets ``u_nom``. It gets :func:`most_safe_input`
(the input in the box that maximises the worst constraint value), and :attr:`QPResult.fallback` says so.
"""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
import piqp
import torch
from torch import Tensor

from ._checks import check_finite
from .errors import ConfigError, InfeasibleQPError, NumericalError, ShapeError

__all__ = [
    "QPStatus",
    "QPSpec",
    "QPBatch",
    "QPResult",
    "QPSolver",
    "ExactSolver",
    "PiqpSolver",
    "CvxpySolver",
    "make_solver",
    "most_safe_input",
    "kkt_residual",
]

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


class QPStatus(enum.Enum):
    """Outcome of one state's QP. Anything but SOLVED makes the state fall back to the most-safe input."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"  #: shown infeasible, by the solver or by a constraint negative on the whole box
    FAILED = "failed"  #: neither solved nor shown infeasible (iteration limit, numerics, solver error)

    @property
    def code(self) -> int:
        """The integer stored in :attr:`QPResult.code` (SOLVED 0, INFEASIBLE 1, FAILED 2)."""
        return _STATUSES.index(self)


_STATUSES = tuple(QPStatus)
_SOLVED, _INFEASIBLE, _FAILED = (s.code for s in _STATUSES)


# --------------------------------------------------------------------------------------------------
# Problem data
# --------------------------------------------------------------------------------------------------


def _float_dtype(*xs) -> torch.dtype:
    """The promoted floating dtype of the tensor arguments (float64 if none is floating)."""
    dtypes = [x.dtype for x in xs if isinstance(x, Tensor) and x.is_floating_point()]
    if not dtypes:
        return torch.float64
    out = dtypes[0]
    for dt in dtypes[1:]:
        out = torch.promote_types(out, dt)
    return out


def _config_tensor(x, name: str) -> Tensor:
    """A configuration value (tensor or sequence) as a float64 CPU tensor."""
    try:
        return torch.as_tensor(x).detach().to("cpu", torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ConfigError(
            f"{name}: cannot be read as a tensor of numbers ({err}); pass a tensor or a sequence"
        ) from err


def _check_constraints(a: Tensor, c: Tensor, B: int | None, p: int) -> None:
    """Raise :class:`ShapeError` unless ``a`` is ``(B, k)``, k >= 1, and ``c`` is ``(B, k, p)`` (B from ``a`` if None)."""
    if B is None and a.ndim == 2:
        B = a.shape[0]
    if a.ndim != 2 or a.shape[0] != B or a.shape[1] < 1:
        raise ShapeError(
            f"a: got shape {tuple(a.shape)}, expected (B, k) = ({'B' if B is None else B}, k) with k >= 1 constraints; "
            "pass one row of constraint offsets per state, e.g. a.reshape(-1, 1) for one constraint"
        )
    k = a.shape[1]
    if tuple(c.shape) != (B, k, p):
        raise ShapeError(
            f"c: got shape {tuple(c.shape)}, expected (B, k, p) = ({B}, {k}, {p}); "
            "row i of c[b] is the gradient of constraint i in u"
        )


def _check_all_finite(**tensors: Tensor) -> None:
    """Raise naming the first non-finite tensor (one reduction on the common, all-finite path)."""
    if not math.isfinite(sum(float(t.sum()) for t in tensors.values())):
        for name, t in tensors.items():
            check_finite(t, name)


@dataclass(frozen=True, kw_only=True)
class QPSpec:
    """The fixed part of a family of filter QPs, validated when built.

    Attributes:
        lo, hi: ``(p,)`` float64 input box, finite, ``lo < hi``.
        R: ``(p, p)`` float64 symmetric positive-definite weight (identity when given as ``None``).
        tol: absolute/relative tolerance for the active-set flags of :class:`QPResult`.
    """

    lo: Tensor
    hi: Tensor
    R: Tensor | None = None
    tol: float = 1e-9

    def __post_init__(self) -> None:
        lo, hi = _config_tensor(self.lo, "lo"), _config_tensor(self.hi, "hi")
        if lo.ndim != 1 or lo.numel() == 0:
            raise ShapeError(
                f"lo: got shape {tuple(lo.shape)}, expected (p,) with p >= 1; one bound per input"
            )
        p = lo.numel()
        if hi.shape != lo.shape:
            raise ShapeError(f"hi: got shape {tuple(hi.shape)}, expected (p,) = ({p},), the shape of lo")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ConfigError(f"lo, hi: the input box must be finite; got lo={lo.tolist()}, hi={hi.tolist()}")
        if (lo >= hi).any():
            j = int((lo >= hi).nonzero()[0, 0])
            raise ConfigError(
                f"lo, hi: need lo < hi in every component; component {j} has lo={lo[j].item()}, "
                f"hi={hi[j].item()}; swap or widen the bounds"
            )
        R = torch.eye(p, dtype=torch.float64) if self.R is None else _config_tensor(self.R, "R")
        if tuple(R.shape) != (p, p):
            raise ShapeError(f"R: got shape {tuple(R.shape)}, expected (p, p) = ({p}, {p}) for {p} inputs")
        if not torch.isfinite(R).all():
            raise ConfigError("R: has non-finite entries; pass a finite symmetric positive-definite weight")
        asym = float((R - R.T).abs().max())
        if asym > 1e-12 * max(1.0, float(R.abs().max())):
            raise ConfigError(
                f"R: not symmetric (max |R - R.T| = {asym:.3g}); pass a symmetric positive-definite weight, "
                "e.g. (R + R.T) / 2"
            )
        R = (R + R.T) / 2
        min_eig = float(torch.linalg.eigvalsh(R).min())
        if not min_eig > 0:
            raise ConfigError(
                f"R: not positive definite (smallest eigenvalue {min_eig:.3g}); the objective needs a "
                f"symmetric positive-definite weight, e.g. torch.eye({p}) or a diagonal with positive entries"
            )
        if not (isinstance(self.tol, (int, float)) and 0 < self.tol < 1):
            raise ConfigError(f"tol: got {self.tol!r}, expected a number in (0, 1), e.g. 1e-9")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "tol", float(self.tol))

    @property
    def p(self) -> int:
        """Input dimension."""
        return self.lo.numel()

    @property
    def is_diagonal(self) -> bool:
        return bool((self.R == torch.diag(self.R.diagonal())).all())

    def batch(self, u_nom, a, c) -> QPBatch:
        """Validate one batch of states against this spec.

        Args:
            u_nom: ``(B, p)`` nominal inputs.
            a: ``(B, k)`` constraint offsets, k >= 1.
            c: ``(B, k, p)`` constraint gradients.

        All three are converted to their promoted floating dtype (float64 for non-tensors) on the device
        of ``u_nom``; ``R``, ``lo``, ``hi`` follow. Wrong shapes raise :class:`ShapeError`, non-finite
        entries :class:`~ddscbf_gp.errors.DomainError`, each naming the parameter.
        """
        dtype = _float_dtype(u_nom, a, c)
        device = u_nom.device if isinstance(u_nom, Tensor) else torch.device("cpu")
        u_nom, a, c = (torch.as_tensor(t, dtype=dtype, device=device) for t in (u_nom, a, c))
        p = self.p
        if u_nom.ndim != 2 or u_nom.shape[1] != p:
            raise ShapeError(
                f"u_nom: got shape {tuple(u_nom.shape)}, expected (B, p) = (B, {p}); "
                f"pass one nominal input per row, e.g. u_nom.reshape(-1, {p})"
            )
        _check_constraints(a, c, u_nom.shape[0], p)
        _check_all_finite(u_nom=u_nom, a=a, c=c)
        kw = {"dtype": dtype, "device": device}
        return QPBatch(u_nom=u_nom, a=a, c=c, R=self.R.to(**kw), lo=self.lo.to(**kw), hi=self.hi.to(**kw))


@dataclass(frozen=True, kw_only=True)
class QPBatch:
    """``B`` validated filter QPs in one dtype/device; build it with :meth:`QPSpec.batch`.

    Attributes: ``u_nom (B, p)``, ``a (B, k)``, ``c (B, k, p)``, ``R (p, p)``, ``lo (p,)``, ``hi (p,)``.
    """

    u_nom: Tensor
    a: Tensor
    c: Tensor
    R: Tensor
    lo: Tensor
    hi: Tensor

    @property
    def B(self) -> int:  # noqa: N802 - the batch size is B everywhere in the docs
        return self.u_nom.shape[0]

    @property
    def k(self) -> int:
        return self.a.shape[1]

    @property
    def p(self) -> int:
        return self.u_nom.shape[1]

    def box_infeasible(self) -> Tensor:
        """``(B,)`` bool: some constraint is negative on the whole box, ``a_i + Σ_j max(c_ij lo_j, c_ij hi_j) < 0``.

        A certificate of infeasibility (for k = 1 the exact criterion); the per-state backends skip these states.
        """
        return (self.a + torch.maximum(self.c * self.lo, self.c * self.hi).sum(-1) < 0).any(-1)

    def values(self, u: Tensor) -> Tensor:
        """``(B, k)`` constraint values ``a + c u`` at inputs ``u (B, p)``."""
        return self.a + (self.c @ u.unsqueeze(-1)).squeeze(-1)

    def solver_form(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Float64 solver form ``min ½uᵀRu + qᵀu  s.t.  G u <= h``: ``q (B, p)``, ``G (B, k, p)``, ``h (B, k)``."""

        def f64(t: Tensor) -> np.ndarray:
            return t.detach().to("cpu", torch.float64).numpy()

        return (
            -f64(self.u_nom) @ f64(self.R),
            np.ascontiguousarray(-f64(self.c)),
            np.ascontiguousarray(f64(self.a)),
        )


# --------------------------------------------------------------------------------------------------
# Result, diagnostics, fallback
# --------------------------------------------------------------------------------------------------


def kkt_residual(
    u: Tensor, u_nom: Tensor, a: Tensor, c: Tensor, lo: Tensor, hi: Tensor, R: Tensor, lam: Tensor
) -> Tensor:
    """``(B,)`` KKT residual of inputs ``u (B, p)`` with constraint multipliers ``lam (B, k)``.

    The box multipliers come from stationarity: with ``g = R(u − u_nom) − Σ_i lam_i c_i``, ``μ_lo = max(g, 0)``
    and ``μ_hi = max(−g, 0)``, so stationarity ``g − μ_lo + μ_hi = 0`` holds by construction and its
    violation shows in the box complementarity. Returned: the largest of the primal violations
    (``−(a + c u)``, ``lo − u``, ``u − hi``), dual infeasibility ``−lam`` and the complementarity products
    ``|lam_i (a_i + c_iᵀu)|``, ``|μ_lo (u − lo)|``, ``|μ_hi (hi − u)|``. Shapes: ``u_nom (B, p)``, ``a (B, k)``,
    ``c (B, k, p)``, ``lo, hi (p,)``, ``R (p, p)`` symmetric.
    """
    val = a + (c @ u.unsqueeze(-1)).squeeze(-1)
    g = (u - u_nom) @ R - (lam.unsqueeze(-1) * c).sum(1)
    mu_lo, mu_hi = g.clamp_min(0), (-g).clamp_min(0)
    terms = (
        (-val).clamp_min(0),
        (lo - u).clamp_min(0),
        (u - hi).clamp_min(0),
        (-lam).clamp_min(0),
        (lam * val).abs(),
        (mu_lo * (u - lo)).abs(),
        (mu_hi * (hi - u)).abs(),
    )
    return torch.cat(terms, dim=-1).amax(dim=-1)


def most_safe_input(a, c, lo, hi) -> Tensor:
    """``(B, p)`` input in the box ``lo <= u <= hi`` that maximises the worst constraint ``min_i a_i + c_iᵀu``.

    The fail-closed fallback of every backend. For one constraint (``a (B, 1)``, ``c (B, 1, p)``) it is the
    box vertex ``u_j = hi_j`` if ``c_j > 0``, ``lo_j`` if ``c_j < 0`` and ``clip(0)`` if ``c_j = 0``, batched;
    for k > 1 constraints a small LP per state (scipy HiGHS). ``lo, hi``: ``(p,)`` tensors or sequences.
    """
    spec = QPSpec(lo=lo, hi=hi)
    dtype = _float_dtype(a, c)
    device = a.device if isinstance(a, Tensor) else torch.device("cpu")
    a, c = (torch.as_tensor(t, dtype=dtype, device=device) for t in (a, c))
    _check_constraints(a, c, None, spec.p)
    _check_all_finite(a=a, c=c)
    return _most_safe(a, c, spec.lo.to(a), spec.hi.to(a))


def _most_safe(a: Tensor, c: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """:func:`most_safe_input` on validated tensors of one dtype/device."""
    if a.shape[1] == 1:
        c1 = c[:, 0, :]
        return torch.where(c1 > 0, hi, torch.where(c1 < 0, lo, torch.zeros_like(lo).clamp(lo, hi)))
    from scipy.optimize import linprog

    # Variables (u, t): maximise t subject to t <= a_i + c_iᵀu, lo <= u <= hi, t free.
    A, C = a.detach().cpu().double().numpy(), c.detach().cpu().double().numpy()
    k, p = C.shape[1:]
    cost = np.r_[np.zeros(p), -1.0]
    bounds = [*zip(lo.tolist(), hi.tolist(), strict=True), (None, None)]
    out = np.empty((A.shape[0], p))
    for b in range(A.shape[0]):
        res = linprog(
            cost, A_ub=np.hstack([-C[b], np.ones((k, 1))]), b_ub=A[b], bounds=bounds, method="highs"
        )
        if res.status != 0:
            raise NumericalError(f"most_safe_input: the max-min LP of state {b} failed ({res.message})")
        out[b] = res.x[:p]
    return torch.as_tensor(out, dtype=a.dtype, device=a.device)


@dataclass(frozen=True, kw_only=True)
class QPResult:
    """The filter's answer for a batch of ``B`` states.

    Attributes:
        u: ``(B, p)`` applied input: the QP solution where SOLVED, else :func:`most_safe_input`.
        lam: ``(B, k)`` constraint multipliers (``>= 0``; zero where not SOLVED).
        code: ``(B,)`` int8 :attr:`QPStatus.code` per state; see :meth:`statuses`.
        batch: the validated problem data.
        backend: name of the solver that produced it.
        tol: tolerance of the active-set flags.

    Derived (computed on first access): :attr:`solved`, :attr:`fallback`, :attr:`infeasible`,
    :attr:`active`, :attr:`box_active` (both describe ``u`` for every state, fallbacks included) and
    :attr:`kkt_residual` (NaN where not SOLVED).
    """

    u: Tensor
    lam: Tensor
    code: Tensor
    batch: QPBatch = field(repr=False)
    backend: str
    tol: float

    @cached_property
    def solved(self) -> Tensor:
        """``(B,)`` bool: the QP was solved and ``u`` is its solution."""
        return self.code == _SOLVED

    @cached_property
    def fallback(self) -> Tensor:
        """``(B,)`` bool: not solved; ``u`` is the most-safe input."""
        return ~self.solved

    @cached_property
    def infeasible(self) -> Tensor:
        """``(B,)`` bool: status INFEASIBLE."""
        return self.code == _INFEASIBLE

    @property
    def _flag_tol(self) -> float:
        """``tol``, but at least 8 ulps of the result's dtype (float32 results cannot meet 1e-9)."""
        return max(self.tol, 8 * torch.finfo(self.u.dtype).eps)

    @cached_property
    def active(self) -> Tensor:
        """``(B, k)`` bool: ``|a_i + c_iᵀu| <= tol·(1 + |a_i| + Σ_j |c_ij u_j|)``."""
        b = self.batch
        scale = 1 + b.a.abs() + (b.c.abs() @ self.u.abs().unsqueeze(-1)).squeeze(-1)
        return b.values(self.u).abs() <= self._flag_tol * scale

    @cached_property
    def box_active(self) -> Tensor:
        """``(B, p)`` bool: ``u_j`` within ``tol·(1 + |bound|)`` of ``lo_j`` or ``hi_j``."""
        lo, hi, u, tol = self.batch.lo, self.batch.hi, self.u, self._flag_tol
        return (u - lo <= tol * (1 + lo.abs())) | (hi - u <= tol * (1 + hi.abs()))

    @cached_property
    def kkt_residual(self) -> Tensor:
        """``(B,)`` :func:`kkt_residual` of the solution; NaN where not SOLVED (no QP solution to check)."""
        b = self.batch
        res = kkt_residual(self.u, b.u_nom, b.a, b.c, b.lo, b.hi, b.R, self.lam)
        return res.masked_fill(self.fallback, float("nan"))

    def statuses(self) -> list[QPStatus]:
        """The status of every state (a Python list; prefer the boolean tensors in hot loops)."""
        return [_STATUSES[i] for i in self.code.tolist()]

    def require_solved(self) -> QPResult:
        """Return ``self``, or raise :class:`InfeasibleQPError` if any state fell back."""
        n = int(self.fallback.sum())
        if n:
            first = int(self.fallback.nonzero()[0, 0])
            raise InfeasibleQPError(
                f"{n} of {self.batch.B} QPs not solved ({int(self.infeasible.sum())} infeasible), first at "
                f"index {first} ({self.statuses()[first].value}); use the fallback (result.u, result.fallback) "
                "or relax the constraint (a smaller margin, a larger input box)"
            )
        return self

    def to_dict(self) -> dict:
        """Summary counts, JSON-ready."""
        res = self.kkt_residual[self.solved]
        return {
            "backend": self.backend,
            "count": self.batch.B,
            "solved": int(self.solved.sum()),
            "infeasible": int(self.infeasible.sum()),
            "failed": int((self.code == _FAILED).sum()),
            "fallback": int(self.fallback.sum()),
            "constraint_active": int((self.active & self.solved.unsqueeze(-1)).any(-1).sum()),
            "box_active": int((self.box_active & self.solved.unsqueeze(-1)).any(-1).sum()),
            "max_kkt_residual": float(res.max()) if res.numel() else None,
        }


# --------------------------------------------------------------------------------------------------
# Solvers
# --------------------------------------------------------------------------------------------------


@runtime_checkable
class QPSolver(Protocol):
    """A batched filter-QP solver (see :func:`make_solver`): its fixed :class:`QPSpec` and a batched ``solve``."""

    spec: QPSpec

    def solve(self, u_nom: Tensor, a: Tensor, c: Tensor) -> QPResult:
        """Solve ``B`` QPs: ``u_nom (B, p)``, ``a (B, k)``, ``c (B, k, p)`` → :class:`QPResult`."""
        ...


class _Solver:
    """Shared part of the backends: the spec, validation of each batch and the fail-closed finish."""

    name: ClassVar[str]

    def __init__(self, *, R=None, lo, hi, tol: float = 1e-9) -> None:
        self.spec = QPSpec(R=R, lo=lo, hi=hi, tol=tol)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(p={self.spec.p}, lo={self.spec.lo.tolist()}, hi={self.spec.hi.tolist()})"
        )

    def solve(self, u_nom: Tensor, a: Tensor, c: Tensor) -> QPResult:
        """Solve ``B`` QPs: ``u_nom (B, p)``, ``a (B, k)``, ``c (B, k, p)`` → :class:`QPResult`."""
        batch = self.spec.batch(u_nom, a, c)
        u, lam, code = self._solve(batch)
        if bool(code.any()):  # SOLVED is 0
            idx = code.nonzero().squeeze(-1)
            u, lam = u.clone(), lam.clone()
            u[idx] = _most_safe(batch.a[idx], batch.c[idx], batch.lo, batch.hi)
            lam[idx] = 0
        return QPResult(u=u, lam=lam, code=code, batch=batch, backend=self.name, tol=self.spec.tol)

    def _solve(self, batch: QPBatch) -> tuple[Tensor, Tensor, Tensor]:
        """``(u (B, p), lam (B, k), code (B,) int8)``; rows that are not SOLVED may hold anything."""
        raise NotImplementedError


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


class PiqpSolver(_PerStateSolver):
    """PIQP's dense solver, set up once per constraint count k and updated per state (any k, any SPD ``R``).

    The constraint ``a + c u >= 0`` is passed as ``G u <= h_u`` with ``G = −c``, ``h_u = a``; the objective as
    ``P = R``, linear term ``−R u_nom``. PIQP_PRIMAL_INFEASIBLE → INFEASIBLE; any other status but
    PIQP_SOLVED → FAILED.
    """

    name = "piqp"
    workspace_type = _PiqpWorkspace


class CvxpySolver(_PerStateSolver):
    """Reference model in cvxpy (DPP parameters, ``solver=cp.PIQP``), one solve per state (~0.7 ms each).

    cvxpy status ``optimal`` → SOLVED, ``infeasible`` → INFEASIBLE, anything else (including
    ``optimal_inaccurate`` and solver errors) → FAILED.
    """

    name = "cvxpy"
    workspace_type = _CvxpyWorkspace


_BACKENDS: dict[str, type[_Solver]] = {"exact": ExactSolver, "piqp": PiqpSolver, "cvxpy": CvxpySolver}


def register_backend(name: str, cls: type[_Solver]) -> None:
    """Add a solver class under ``name`` for :func:`make_solver` (``qp_enum`` registers ``"enum"``: it is
    built on this module's classes, so it sits one layer above and registers itself when imported)."""
    _BACKENDS[name] = cls


def make_solver(name: str, *, R=None, lo, hi, tol: float = 1e-9) -> QPSolver:
    """Build a filter-QP solver.

    Args:
        name: ``"exact"`` (batched closed form; k = 1, diagonal R), ``"piqp"``, ``"cvxpy"`` (reference) or a
            registered backend (``"enum"``, :mod:`ddscbf_gp.qp_enum`, once imported — the filters import it).
        R: ``(p, p)`` symmetric positive-definite weight; identity if ``None``.
        lo, hi: ``(p,)`` finite input bounds, ``lo < hi`` (tensors or sequences).
        tol: tolerance of the active-set flags in the result.
    """
    if name not in _BACKENDS:
        raise ConfigError(f"name: unknown QP backend {name!r}; choose one of {sorted(_BACKENDS)}")
    return _BACKENDS[name](R=R, lo=lo, hi=hi, tol=tol)
