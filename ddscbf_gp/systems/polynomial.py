"""Example 2 of the paper: a polynomial system with noise on x₂, on the state box X = [−2, 1] × [−2, 2]."""

from __future__ import annotations

import torch

from ..box import Box
from ..single_state import SingleState
from .base import System, make_system


def clf_nominal(
    x: torch.Tensor, *, gamma: float = 1.0, u_max: float = 5.0, fallback_out: list | None = None
) -> torch.Tensor:
    """Min-norm CLF law for ``V = x₁² + x₂²``, ``L_fV + L_gV u ≤ −γV``, clipped to ``|u| ≤ u_max``: ``(B, 1)``.

    ``L_fV = 2x₁(−0.6x₁ − x₂) + 2x₂x₁³``, ``L_gV = 2x₂²``; ``u = −max(0, L_fV + γV)/L_gV`` (0 where L_gV = 0).
    ``fallback_out``: if given, receives the ``(B,)`` mask of states where the returned u does not meet the
    decrease condition (L_gV = 0 with a violation, or the needed u clipped to the bound).
    """
    x1, x2 = x[:, 0], x[:, 1]
    lfv = 2 * x1 * (-0.6 * x1 - x2) + 2 * x2 * x1**3
    lgv = 2 * x2**2
    viol = torch.clamp(lfv + gamma * (x1**2 + x2**2), min=0.0)
    has_lgv = lgv > 1e-12
    safe_lgv = torch.where(has_lgv, lgv, torch.ones_like(lgv))
    u = torch.where(has_lgv, -viol / safe_lgv, torch.zeros_like(lgv))
    if fallback_out is not None:
        fallback_out.append((~has_lgv & (viol > 0)) | (u.abs() > u_max))
    return torch.clamp(u, -u_max, u_max).unsqueeze(-1)


class CLFNominal:
    """Min-norm CLF law for V = x₁² + x₂² (the polynomial system's nominal controller); ``last_fallback`` ``(B,)``
    marks the states of the last call where it could not meet the decrease condition (counted per run)."""

    def __init__(self, gamma: float = 1.0, u_max: float = 5.0) -> None:
        self.gamma, self.u_max = gamma, u_max
        self.last_fallback: torch.Tensor | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out: list = []
        u = clf_nominal(x, gamma=self.gamma, u_max=self.u_max, fallback_out=out)
        self.last_fallback = out[0]
        return u


def polynomial(noise_scale: float = 1.0, *, sigma: float = 0.1) -> System:
    """``f = [−0.6x₁ − x₂, x₁³]``, ``g = [0, x₂]ᵀ``, ``b = [0, s x₂]ᵀ``, ``h = 1 − x₁ − x₂²``, ``|u| ≤ 5``.

    ``s = sigma·noise_scale`` (the paper's 0.1 and 0.15). ``sup_C h = 3`` at (−2, 0).
    """
    s = sigma * noise_scale

    def f(x):
        return torch.stack([-0.6 * x[:, 0] - x[:, 1], x[:, 0] ** 3], dim=-1)

    def g(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        out[:, 1, 0] = x[:, 1]
        return out

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        out[:, 1, 0] = s * x[:, 1]
        return out

    def h(x):
        return 1.0 - x[:, 0] - x[:, 1] ** 2

    def h_grad(x):
        return torch.stack([-torch.ones_like(x[:, 0]), -2.0 * x[:, 1]], dim=-1)

    def h_hess(x):
        out = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype, device=x.device)
        out[:, 1, 1] = -2.0
        return out

    single = SingleState(  # the same arithmetic as f, g, h, h_grad above, for one state (Shield's hot path)
        f=lambda x: (-0.6 * x[0] - x[1], x[0] ** 3),
        g=lambda x: ((0.0,), (x[1],)),
        h=lambda x: 1.0 - x[0] - x[1] ** 2,
        grad=lambda x: (-1.0, -2.0 * x[1]),
    )
    return make_system(
        name="polynomial",
        f=f,
        g=g,
        b=b,
        h=h,
        h_grad=h_grad,
        h_hessian=h_hess,
        sup_h=3.0,
        domain=Box(low=(-2.0, -2.0), high=(1.0, 2.0)),
        inputs=Box(low=(-5.0,), high=(5.0,)),
        nominal=CLFNominal(),
        description="Example 2: polynomial system, b=[0, s·x₂], h=1−x₁−x₂² on X=[−2,1]×[−2,2]",
        params={"noise_scale": noise_scale, "s": s, "sigma": sigma},
        single_state=single,
    )
