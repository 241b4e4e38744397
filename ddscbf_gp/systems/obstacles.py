"""A planar double integrator past two disc obstacles (the ``obstacles`` experiment; our settings).

State ``x = (p_x, p_y, v_x, v_y)``, input ``u`` = acceleration (``|u_i| ≤ u_max``):
``dp = v dt + b_p(x) dW_p``, ``dv = u dt + b_v(x) dW_v`` with ``d = 4`` independent channels and
state-dependent intensities that grow in the corridor between the obstacles,
``b = diag(s_p σ(x), s_p σ(x), s_v σ(x), s_v σ(x))``, ``σ(x) = 0.3 + 1.2 exp(−(p_x − 1.2)²)`` (largest where the speed limits are reached, small at the obstacles).

Barriers (safe where all are ≥ 0):
- two disc obstacles on the positions, ``h = |p − c|² − r²``, relative degree 2 (``L_g h ≡ 0``);
- speed limits per axis and face, ``|v_i| ≤ v_box``, as the concave exponential faces
  ``h = 1 − exp(k(±v_i − v_box))`` (``box_limits(sharpness=k)``), relative degree 1. Their Itô term
  ``−½k²e^{…}Σ_vv,ii < 0`` is what separates the CBF from the SCBF. Affine faces carry none: with them
  CBF and SCBF coincided in a trial layout (``docs/decisions.md``, "Several barriers"). Per-axis quadratic boxes
  ``(v_i + v_box)(v_box − v_i)`` have ``L_g h = 0`` at ``v_i = 0`` where their Itô term can exceed ``α h``,
  so the SCBF's QP is infeasible at rest in the noisy region; the exponential faces avoid both.
The nominal controller is a saturated PD law to the goal, ``u = −k_p(p − goal) − k_d v``.
"""

from __future__ import annotations

import math

import torch

from ..barriers import ball, box_limits
from ..box import Box
from .base import System, make_system

#: the layout (positions in metres, speeds in m/s)
START = (0.0, 0.0)
GOAL = (5.0, 0.0)
OBSTACLES = (((3.2, 0.45), 0.45), ((4.1, -0.45), 0.45))
V_BOX = 1.0
U_MAX = 2.0


def obstacles(
    noise_scale: float = 1.0,
    *,
    s_p: float = 0.005,
    s_v: float = 0.12,
    kp: float = 1.0,
    kd: float = 1.5,
    alpha1: float = 2.0,
    alpha2: float = 5.0,
    alpha_speed: float = 0.1,
    sharpness: float = 4.0,
) -> System:
    """The ``obstacles`` system at ``noise_scale`` × (s_p, s_v)."""
    if not (math.isfinite(noise_scale) and noise_scale >= 0):
        raise ValueError(f"noise_scale: got {noise_scale!r}, need a finite scale >= 0")
    sp, sv = s_p * noise_scale, s_v * noise_scale
    goal = torch.tensor(GOAL, dtype=torch.float64)

    def f(x):
        return torch.cat([x[:, 2:], torch.zeros_like(x[:, 2:])], -1)

    def g(x):
        out = x.new_zeros(x.shape[0], 4, 2)
        out[:, 2, 0] = 1.0
        out[:, 3, 1] = 1.0
        return out

    def b(x):
        sig = 0.3 + 1.2 * torch.exp(-((x[:, 0] - 1.2) ** 2))
        scale = torch.tensor([sp, sp, sv, sv], dtype=x.dtype, device=x.device)
        return torch.diag_embed(sig.unsqueeze(-1) * scale)

    def nominal(x):
        u = -kp * (x[:, :2] - goal.to(x)) - kd * x[:, 2:]
        return u.clamp(-U_MAX, U_MAX)

    barriers = [
        ball(c, r, n=4, coords=[0, 1], name=f"disc{j + 1}", degree=2, alpha1=alpha1, alpha2=alpha2)
        for j, (c, r) in enumerate(OBSTACLES)
    ]
    barriers += box_limits(
        (-V_BOX, -V_BOX),
        (V_BOX, V_BOX),
        n=4,
        coords=[2, 3],
        name="speed",
        sharpness=sharpness,
        alpha=alpha_speed,
    )
    return make_system(
        name="obstacles",
        f=f,
        g=g,
        b=b,
        barriers=barriers,
        domain=Box(low=(-1.0, -2.0, -1.5, -1.5), high=(6.5, 2.0, 1.5, 1.5)),
        inputs=Box(low=(-U_MAX, -U_MAX), high=(U_MAX, U_MAX)),
        nominal=nominal,
        description="planar double integrator, two disc obstacles (degree 2), per-axis speed limits (degree 1)",
        params={
            "noise_scale": noise_scale,
            "s_p": s_p,
            "s_v": s_v,
            "kp": kp,
            "kd": kd,
            "alpha1": alpha1,
            "alpha2": alpha2,
            "alpha_speed": alpha_speed,
            "sharpness": sharpness,
            "goal": list(GOAL),
            "start": list(START),
            "obstacles": [[list(c), r] for c, r in OBSTACLES],
            "v_box": V_BOX,
            "u_max": U_MAX,
        },
    )


def start_states(count: int, generator: torch.Generator, *, spread: float = 0.4) -> torch.Tensor:
    """``(count, 4)`` starts near START at rest: positions uniform in a square of half-width ``spread``."""
    pos = torch.tensor(START, dtype=torch.float64) + spread * (
        2 * torch.rand(count, 2, generator=generator, dtype=torch.float64) - 1
    )
    return torch.cat([pos, torch.zeros(count, 2, dtype=torch.float64)], -1)
