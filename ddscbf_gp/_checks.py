"""Small validation helpers shared by the library (shapes, finiteness, dtypes)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from .errors import ConfigError, DomainError, ShapeError

#: A batched controller ``(B, n) -> (B, p)``.
Controller = Callable[[torch.Tensor], torch.Tensor]


def as_state(x, n: int, name: str = "x", *, dtype=torch.float64) -> torch.Tensor:
    """Return ``x`` as a finite ``(B, n)`` tensor, or raise naming ``name``."""
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=dtype)
    if x.ndim != 2 or x.shape[1] != n:
        raise ShapeError(
            f"{name}: got shape {tuple(x.shape)}, expected (B, {n}); pass a batch of states, "
            f"e.g. x.reshape(-1, {n})"
        )
    check_finite(x, name)
    return x


def check_shape(t: torch.Tensor, expected: tuple, name: str) -> torch.Tensor:
    """Raise :class:`ShapeError` unless ``t.shape == expected`` (``None`` entries match anything)."""
    shape = tuple(t.shape)
    ok = len(shape) == len(expected) and all(
        e is None or e == s for e, s in zip(expected, shape, strict=True)
    )
    if not ok:
        exp = "(" + ", ".join("B" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: got shape {shape}, expected {exp}")
    return t


def check_finite(t: torch.Tensor, name: str) -> torch.Tensor:
    """Raise :class:`DomainError` if ``t`` has a NaN or inf entry."""
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).sum())
        raise DomainError(f"{name}: {bad} non-finite entries (NaN or inf); check the inputs that produced it")
    return t


def as_state_or_batch(x, n: int, name: str = "x") -> tuple[torch.Tensor, bool]:
    """``x (n,)`` or ``(B, n)`` (tensor, numpy array or sequence) as a finite float64 ``(B, n)`` tensor.

    Returns the tensor and whether ``x`` was a single ``(n,)`` state; raise :class:`ShapeError` naming ``name``.
    """
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.array(x, copy=True))
    if t.ndim == 1 and t.shape[0] == n:
        single, t = True, t.reshape(1, n)
    elif t.ndim == 2 and t.shape[1] == n:
        single = False
    else:
        raise ShapeError(f"{name}: got shape {tuple(t.shape)}, expected ({n},) or (B, {n})")
    if t.dtype != torch.float64:
        if not (
            t.is_floating_point()
            or t.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
        ):
            raise ShapeError(f"{name}: got dtype {t.dtype}, expected real numbers")
        t = t.to(torch.float64)
    check_finite(t, name)
    return t, single


def as_inputs_like(u, B: int, p: int, single: bool, name: str = "u_nom") -> torch.Tensor:
    """``u (p,)`` (when ``single``) or ``(B, p)`` as a finite float64 ``(B, p)`` tensor, or raise naming ``name``."""
    t = u.detach() if isinstance(u, torch.Tensor) else torch.as_tensor(np.array(u, copy=True))
    expected = (p,) if single else (B, p)
    if tuple(t.shape) != expected:
        exp = f"({p},)" if single else f"(B, p) = ({B}, {p})"
        raise ShapeError(f"{name}: got shape {tuple(t.shape)}, expected {exp} to match x")
    t = t.to(torch.float64).reshape(B, p)
    check_finite(t, name)
    return t


@runtime_checkable
class ReportsFallback(Protocol):
    """A controller that reports where its last call could not meet its own specification: after a call at
    ``x (B, n)``, ``last_fallback`` is a ``(B,)`` bool mask (or None). The CLF-QP of
    :func:`ddscbf_gp.controllers.clf_qp`, the polynomial system's CLF law and :func:`checked` implement it."""

    last_fallback: torch.Tensor | None

    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...


def last_fallback(ctrl) -> torch.Tensor | None:
    """The ``(B,)`` fallback mask of ``ctrl``'s last call when it implements :class:`ReportsFallback`; else None."""
    if isinstance(ctrl, ReportsFallback) and isinstance(ctrl.last_fallback, torch.Tensor):
        return ctrl.last_fallback
    return None


class CheckedController:
    """A controller whose output is checked (shape ``(B, p)``, finite) with an error naming it; it passes on the
    wrapped controller's fallbacks (:class:`ReportsFallback`)."""

    def __init__(self, ctrl: Controller, p: int, name: str = "controller") -> None:
        self.ctrl, self.p, self.name = ctrl, int(p), name
        self.last_fallback: torch.Tensor | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        u = self.ctrl(x)
        if not isinstance(u, torch.Tensor):
            raise ConfigError(
                f"{self.name}: returned {type(u).__name__}, expected a torch.Tensor of shape (B, {self.p})"
            )
        check_shape(u, (x.shape[0], self.p), f"{self.name} output u")
        check_finite(u, f"{self.name} output u")
        self.last_fallback = last_fallback(self.ctrl)  # the nominal controller's own fallbacks
        return u


def checked(ctrl: Controller, p: int, name: str = "controller") -> CheckedController:
    """Wrap a user controller so a wrong shape or a NaN raises an error naming it."""
    return CheckedController(ctrl, p, name)
