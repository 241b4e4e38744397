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


def rows_for_budget(bytes_per_row: int, budget_bytes: int, minimum: int = 16) -> int:
    """How many batch rows fit a memory budget (never fewer than ``minimum``: torch is slow on tiny chunks)."""
    return max(minimum, int(budget_bytes // max(bytes_per_row, 1)))


def brownian_increments(
    shape: tuple[int, ...], generator: torch.Generator, dtype=torch.float64
) -> torch.Tensor:
    """Standard normals ``ξ`` of the given shape from an explicit generator."""
    return torch.randn(shape, generator=generator, dtype=dtype)


def make_generator(seed: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed``."""
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: got {seed!r}, expected a non-negative integer")
    gen = torch.Generator()
    gen.manual_seed(seed)
    return gen


def child_generator(generator: torch.Generator, *, stream: int = 0) -> torch.Generator:
    """A child stream derived deterministically from ``generator`` (advances it by one draw)."""
    seed = int(torch.randint(0, 2**62, (1,), generator=generator)) ^ (
        0x9E3779B97F4A7C15 * (stream + 1) % 2**62
    )
    return make_generator(seed)
