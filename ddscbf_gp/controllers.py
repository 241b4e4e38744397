"""Nominal controllers, all batched ``(B, n) -> (B, p)``: zero, linear state feedback, min-norm CLF-QP, user callables."""

from __future__ import annotations

from collections.abc import Callable

import torch

from ._checks import Controller, checked
from .box import Box
from .errors import ConfigError


def zero(p: int) -> Controller:
    """``u = 0``."""

    def ctrl(x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], p, dtype=x.dtype, device=x.device)

    return ctrl


def linear_feedback(K, *, inputs: Box | None = None) -> Controller:
    """``u = −K x`` (``K (p, n)``), clipped to U when given. The pendulum's law is ``K = [[0.75 m g l, 0]]``."""
    K = torch.as_tensor(K, dtype=torch.float64)
    if K.ndim != 2:
        raise ConfigError(f"K: got shape {tuple(K.shape)}, expected (p, n)")

    def ctrl(x: torch.Tensor) -> torch.Tensor:
        u = -x @ K.to(x).T
        return inputs.clip(u) if inputs is not None else u

    return ctrl


def clf_qp(
    V: Callable[[torch.Tensor], torch.Tensor],
    f: Callable[[torch.Tensor], torch.Tensor],
    g: Callable[[torch.Tensor], torch.Tensor],
    *,
    inputs: Box,
    gamma: float = 1.0,
) -> Controller:
    """Min-norm CLF-QP: ``min |u|²`` s.t. ``L_fV + L_gV u ≤ −γ V``, ``u ∈ U`` (batched exact QP).

    Where the decrease condition cannot be met inside U the QP layer's most-decreasing input is used.
    """
    from .qp import make_solver

    if gamma <= 0:
        raise ConfigError(f"gamma: got {gamma}, the CLF decay rate must be > 0")
    return _ClfQp(V, f, g, inputs, gamma, make_solver("exact", lo=inputs.low, hi=inputs.high))


class _ClfQp:
    """The CLF-QP law of :func:`clf_qp`; ``last_fallback`` (:class:`~ddscbf_gp._checks.ReportsFallback`) marks
    the states of the last call where the decrease condition could not be met inside U."""

    def __init__(self, V, f, g, inputs: Box, gamma: float, solver) -> None:
        self.V, self.f, self.g, self.inputs, self.gamma, self.solver = V, f, g, inputs, gamma, solver
        self.last_fallback: torch.Tensor | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            v = self.V(xr)
            (dv,) = torch.autograd.grad(v.sum(), xr)
        lfv = (dv * self.f(x)).sum(-1)
        lgv = torch.einsum("bn,bnp->bp", dv, self.g(x))
        a = (-lfv - self.gamma * v.detach()).unsqueeze(-1)
        c = (-lgv).unsqueeze(1)
        u_nom = torch.zeros(x.shape[0], self.inputs.dim, dtype=x.dtype, device=x.device)
        res = self.solver.solve(u_nom, a, c)
        # where L_gV = 0 and the decrease condition fails the QP is infeasible: also a fallback
        self.last_fallback = res.fallback
        return res.u


NOMINAL_KINDS = ("system", "zero", "linear", "clf")


def make_nominal(system, kind: str = "system", *, K=None, gamma: float = 1.0) -> Controller:
    """The one nominal-controller factory (experiments' ``[nominal]``, ``simulate --controller``, the report).

    ``system``: the system's own law (validated by :func:`checked`); ``zero``; ``linear``: ``u = −K x`` clipped
    to U (``K (p, n)`` required); ``clf``: the min-norm CLF-QP with ``V = |x|²`` and decay ``gamma``.
    """
    if kind == "system":
        if system.nominal is None:
            raise ConfigError(
                f"nominal: system {system.name} defines no nominal controller; use kind 'zero', 'linear' or 'clf'"
            )
        return checked(system.nominal, system.p, "nominal controller")
    if kind == "zero":
        return zero(system.p)
    if kind == "linear":
        if K is None:
            raise ConfigError("K: a linear nominal controller needs K = [[...], ...] (p × n)")
        return linear_feedback(K, inputs=system.dynamics.inputs)
    if kind == "clf":
        dyn = system.dynamics
        return clf_qp(lambda x: (x * x).sum(-1), dyn.f, dyn.g, inputs=dyn.inputs, gamma=gamma)
    raise ConfigError(f"kind: got {kind!r}, expected one of {', '.join(NOMINAL_KINDS)}")
