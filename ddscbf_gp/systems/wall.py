"""A 1-D double integrator in front of a wall: the textbook relative-degree-2 barrier (our settings).

State ``x = (p, v)``, input ``u`` = acceleration, ``|u| ≤ u_max``: ``dp = v dt``, ``dv = u dt + s dW``
(one noise channel, on the velocity only). The barrier keeps the position out of the ball of radius 1
around ``p = −1``, ``h = (p + 1)² − 1`` (:func:`~ddscbf_gp.barriers.ball` on the position coordinate),
so on X (where ``p ≥ −0.5``) safe means ``p ≥ 0``. ``L_g h ≡ 0``: relative degree 2, the stochastic HOCBF
of :mod:`ddscbf_gp.filters` with ``ψ = 2(p + 1)v + α₁h``.

Here ``∇h·b = 0`` (h carries no diffusion) and also ``Δ_h = ½tr(bbᵀ∇²h) = 0`` and ``½tr(bbᵀ∇²ψ) = 0``
(∇²h and ∇²ψ vanish on the velocity block), so the CBF and the oracle SCBF coincide; what the noise
does is the martingale term ``∇ψ·b dW = 2(p + 1)s dW`` of ψ, which is why ψ ≥ 0 cannot hold for all t.
The nominal controller pushes into the wall at a constant ``u_nom``.
"""

from __future__ import annotations

import math

import torch

from ..barriers import ball
from ..box import Box
from .base import System, make_system


def wall(
    noise_scale: float = 1.0,
    *,
    s: float = 0.12,
    alpha1: float = 2.0,
    alpha2: float = 5.0,
    u_max: float = 2.0,
    u_nom: float = -1.0,
    p_max: float = 3.0,
    v_max: float = 3.0,
) -> System:
    """The wall system at ``noise_scale`` × s on the box ``X = [−0.5, p_max] × [−v_max, v_max]``."""
    if not (math.isfinite(noise_scale) and noise_scale >= 0):
        raise ValueError(f"noise_scale: got {noise_scale!r}, need a finite scale >= 0")
    sv = float(s) * noise_scale

    def f(x):
        return torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], -1)

    def g(x):
        out = x.new_zeros(x.shape[0], 2, 1)
        out[:, 1, 0] = 1.0
        return out

    def b(x):
        out = x.new_zeros(x.shape[0], 2, 1)
        out[:, 1, 0] = sv
        return out

    def nominal(x):
        return torch.full((x.shape[0], 1), float(u_nom), dtype=x.dtype, device=x.device)

    barrier = ball([-1.0], 1.0, n=2, coords=[0], name="wall", degree=2, alpha1=alpha1, alpha2=alpha2)
    return make_system(
        name="wall",
        f=f,
        g=g,
        b=b,
        barriers=[barrier],
        domain=Box(low=(-0.5, -v_max), high=(p_max, v_max)),
        inputs=Box(low=(-u_max,), high=(u_max,)),
        nominal=nominal,
        description="double integrator, a wall at p = 0 (h = (p+1)² − 1, degree 2), noise on the velocity",
        params={
            "noise_scale": noise_scale,
            "s": s,
            "alpha1": alpha1,
            "alpha2": alpha2,
            "u_max": u_max,
            "u_nom": u_nom,
            "p_max": p_max,
            "v_max": v_max,
        },
    )
