"""The filter QP as data: its validated batch, statuses, result diagnostics and the fail-closed fallback.

For each of ``B`` states the filter solves

    minimise   ½ (u − u_nom)ᵀ R (u − u_nom)        over u ∈ R^p
    subject to a_i + c_iᵀ u ≥ 0   (i = 1..k),    lo ≤ u ≤ hi.

Every backend (:mod:`ddscbf_gp.qp`) shares the validation (:class:`QPSpec`, :meth:`QPSpec.batch`), the
fallback and the diagnostics (:class:`QPResult`) through :class:`_Solver`. Fail closed: a state whose QP is
not SOLVED never gets ``u_nom``. It gets :func:`most_safe_input` (the input in the box that maximises the
worst constraint value), and :attr:`QPResult.fallback` says so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from .._checks import check_finite
from ..errors import ConfigError, InfeasibleQPError, NumericalError, ShapeError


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
