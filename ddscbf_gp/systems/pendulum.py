"""Example 1 of the paper: the inverted pendulum with state-dependent noise on θ (DESIGN.md §4)."""

from __future__ import annotations

import math

import torch

from ..box import Box
from ..single_state import SingleState
from .base import System, make_system

GRAVITY, LENGTH, MASS = 10.0, 0.7, 1.0
P = ((math.sqrt(3.0), 1.0), (1.0, math.sqrt(3.0)))
C_LEVEL = 0.2


def pendulum(
    noise_scale: float = 1.0,
    *,
    sigma: float = 0.1,
    gain: float = 0.75,
    payload: float = 0.0,
    friction: float = 0.0,
    omega_noise: float = 0.0,
) -> System:
    """The pendulum ``θ̈ = (g/l) sin θ + u/(m l²)`` with ``b = [s θ, 0]ᵀ``, ``s = sigma·noise_scale``.

    ``h = 0.2 − xᵀPx``, ``P = [[√3, 1], [1, √3]]``; ``|u| ≤ 5``; nominal ``u = −gain·m g l θ``.
    The state box X = [−0.5, 0.5]² contains the ellipse C (max |θ| = max |θ̇| ≈ 0.416 on it).

    ``payload``, ``friction``: a plant the model gets wrong. The plant's gravity torque is ``(1 + payload)``
    times the model's (a payload moving the centre of mass out) and its hinge has viscous friction
    ``friction`` (N·m·s): ``θ̈ = (1 + payload)(g/l) sin θ − friction·θ̇/(m l²) + u/(m l²)``. The input gain
    ``1/(m l²)`` is the model's (identified); the filters see only the model's f (``make_system(f_true=...)``).
    ``omega_noise``: a second entry of b on θ̇ (``b = [s θ, omega_noise·noise_scale]ᵀ``, the same channel).
    """
    s = sigma * noise_scale
    Pm = torch.tensor(P, dtype=torch.float64)
    inertia = MASS * LENGTH**2

    def f(x):
        return torch.stack([x[:, 1], (GRAVITY / LENGTH) * torch.sin(x[:, 0])], dim=-1)

    def f_true(x):
        acc = (1.0 + payload) * (GRAVITY / LENGTH) * torch.sin(x[:, 0]) - (friction / inertia) * x[:, 1]
        return torch.stack([x[:, 1], acc], dim=-1)

    mismatch = payload != 0.0 or friction != 0.0

    def g(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        out[:, 1, 0] = 1.0 / (MASS * LENGTH**2)
        return out

    s_omega = omega_noise * noise_scale

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        out[:, 0, 0] = s * x[:, 0]
        if s_omega:
            out[:, 1, 0] = s_omega
        return out

    def h(x):  # written out elementwise: 3× faster than x @ P on millions of rows
        th, om = x[..., 0], x[..., 1]
        return C_LEVEL - (P[0][0] * th * th + 2.0 * P[0][1] * th * om + P[1][1] * om * om)

    def h_grad(x):
        return -2.0 * x @ Pm.to(x)

    def h_hess(x):
        return (-2.0 * Pm.to(x)).expand(x.shape[0], 2, 2).clone()

    def nominal(x):
        return (-gain * MASS * GRAVITY * LENGTH * x[:, 0]).unsqueeze(-1)

    g_col = ((0.0,), (1.0 / (MASS * LENGTH**2),))
    p00, p01, p11 = P[0][0], P[0][1], P[1][1]
    single = SingleState(  # the same arithmetic as f, g, h, h_grad above, for one state (Shield's hot path)
        f=lambda x: (x[1], (GRAVITY / LENGTH) * math.sin(x[0])),
        g=lambda x: g_col,
        h=lambda x: C_LEVEL - (p00 * x[0] * x[0] + 2.0 * p01 * x[0] * x[1] + p11 * x[1] * x[1]),
        grad=lambda x: (-2.0 * (p00 * x[0] + p01 * x[1]), -2.0 * (p01 * x[0] + p11 * x[1])),
    )

    return make_system(
        name="pendulum-mismatch" if mismatch else "pendulum",
        f=f,
        g=g,
        b=b,
        f_true=f_true if mismatch else None,
        h=h,
        h_grad=h_grad,
        h_hessian=h_hess,
        sup_h=C_LEVEL,
        domain=Box(low=(-0.5, -0.5), high=(0.5, 0.5)),
        inputs=Box(low=(-5.0,), high=(5.0,)),
        nominal=nominal,
        description="Example 1: inverted pendulum, g=10, l=0.7, m=1, b=[s·θ, 0], h=0.2−xᵀPx"
        + (
            f"; plant: gravity torque ×{1 + payload:g}, friction {friction:g} N·m·s (not in the model)"
            if mismatch
            else ""
        ),
        params={"noise_scale": noise_scale, "s": s, "gain": gain, "m": MASS, "g": GRAVITY, "l": LENGTH}
        | ({"payload": payload, "friction": friction} if mismatch else {})
        | ({"omega_noise": omega_noise} if omega_noise else {}),
        single_state=single,
    )


#: the plant of the ``pendulum-mismatch`` experiment: 25 % more gravity torque, friction 0.1 N·m·s
MISMATCH = {"payload": 0.25, "friction": 0.1}


def pendulum_mismatch(noise_scale: float = 1.0) -> System:
    """The pendulum whose model misses a payload and the hinge friction (:data:`MISMATCH`)."""
    return pendulum(noise_scale, **MISMATCH)


def pendulum_mismatch_noisy(noise_scale: float = 1.0) -> System:
    """:func:`pendulum_mismatch` with noise on θ̇ too (``omega_noise = 0.05``): the drift row is observed with
    noise, so d̂ has an error of the size of its posterior SD (the setting where ``drift_coverage``'s controls
    can fail)."""
    return pendulum(noise_scale, omega_noise=0.05, **MISMATCH)


def true_delta(x: torch.Tensor, noise_scale: float = 1.0, sigma: float = 0.1) -> torch.Tensor:
    """Closed form ``Δ = −√3 (s θ)²`` (eq. E:pen_ana), for tests."""
    s = sigma * noise_scale
    return -math.sqrt(3.0) * (s * x[:, 0]) ** 2
