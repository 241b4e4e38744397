"""Batched Euler–Maruyama for control-affine SDEs ``dX = (f + g u) dt + b dW``."""

from __future__ import annotations

import math

import torch

from .errors import ConfigError


def check_dt(dt: float) -> float:
    """Validate the time step (finite, > 0)."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt: got {dt!r}; the time step must be a finite number > 0 (e.g. dt=0.01)")
    return float(dt)


def em_step(
    x: torch.Tensor, drift: torch.Tensor, diffusion: torch.Tensor, dt: float, xi: torch.Tensor
) -> torch.Tensor:
    """One Euler–Maruyama step ``x + F dt + b √dt ξ``.

    ``x, drift (B, n)``, ``diffusion (B, n, d)``, ``xi (B, d)`` standard normals → ``(B, n)``.
    """
    return x + drift * dt + math.sqrt(dt) * torch.einsum("bnd,bd->bn", diffusion, xi)


def named_seed(seed: int, name: str) -> int:
    """The seed of the random stream ``name`` of the root ``seed``: a ``SeedSequence`` child keyed by the name."""
    import zlib

    import numpy as np

    ss = np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(name.encode()),))
    return int(ss.generate_state(1)[0])


def make_generator(seed: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed``."""
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: got {seed!r}, expected a non-negative integer")
    gen = torch.Generator()
    gen.manual_seed(seed)
    return gen
