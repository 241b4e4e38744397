"""An n-dimensional benchmark system for scaling studies (``make bench``).

Damped coupled oscillators pushed by a weak destabilising drift, one input per pair of
coordinates, multiplicative noise on every coordinate; the barrier is the ball ``h = r² − |x|²``.
"""

from __future__ import annotations

import torch

from ..box import Box
from .base import System, make_system


def benchmark_nd(
    dim: int = 4, noise_scale: float = 1.0, *, sigma: float = 0.1, radius: float = 1.0
) -> System:
    """``f = A x`` (rotations plus a weak expansion), ``g = [I_p; 0]`` with ``p = ceil(n/2)``, ``b = s·diag(x)``."""
    if dim < 2:
        from ..errors import ConfigError

        raise ConfigError(f"dim: got {dim}, the benchmark system needs dim >= 2")
    p = (dim + 1) // 2
    s = sigma * noise_scale
    A = 0.1 * torch.eye(dim, dtype=torch.float64)
    for i in range(0, dim - 1, 2):
        A[i, i + 1], A[i + 1, i] = 1.0, -1.0
    G = torch.zeros(dim, p, dtype=torch.float64)
    for j in range(p):
        G[min(2 * j + 1, dim - 1), j] = 1.0

    def f(x):
        return x @ A.T.to(x)

    def g(x):
        return G.to(x).expand(x.shape[0], dim, p)

    def b(x):
        return s * torch.diag_embed(x)

    def h(x):
        return radius**2 - (x * x).sum(-1)

    def nominal(x):
        return torch.zeros(x.shape[0], p, dtype=x.dtype, device=x.device)

    r = 1.05 * radius
    return make_system(
        name=f"benchmark{dim}d",
        f=f,
        g=g,
        b=b,
        h=h,
        h_grad=lambda x: -2.0 * x,
        h_hessian=lambda x: (
            (-2.0 * torch.eye(dim, dtype=x.dtype, device=x.device)).expand(x.shape[0], dim, dim).clone()
        ),
        sup_h=radius**2,
        domain=Box.symmetric((r,) * dim),
        inputs=Box.symmetric((5.0,) * p),
        nominal=nominal,
        description=f"{dim}-D benchmark: rotating, weakly expanding linear drift, b = s·diag(x), ball barrier",
        params={"dim": dim, "noise_scale": noise_scale, "s": s},
    )
