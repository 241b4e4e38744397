"""Axis-aligned boxes: the state domain X and the input set U."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class Box:
    """The box ``{z : low <= z <= high}`` in R^dim (compact: every bound finite)."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        low = tuple(float(v) for v in self.low)
        high = tuple(float(v) for v in self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if len(low) != len(high) or not low:
            raise ConfigError(
                f"Box: low has {len(low)} entries and high {len(high)}; give one pair per dimension"
            )
        for i, (lo, hi) in enumerate(zip(low, high, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
                raise ConfigError(f"Box: dimension {i} has low={lo}, high={hi}; need finite low < high")

    @classmethod
    def symmetric(cls, radius: float | tuple[float, ...], dim: int | None = None) -> Box:
        """The box ``[-r, r]^dim`` (or per-dimension radii)."""
        r = (radius,) * (dim or 1) if isinstance(radius, (int, float)) else tuple(radius)
        return cls(low=tuple(-v for v in r), high=tuple(r))

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def widths(self) -> tuple[float, ...]:
        return tuple(hi - lo for lo, hi in zip(self.low, self.high, strict=True))

    def tensors(
        self, like: torch.Tensor | None = None, dtype=torch.float64
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` as ``(dim,)`` tensors with the dtype/device of ``like``."""
        kw = {"dtype": like.dtype, "device": like.device} if like is not None else {"dtype": dtype}
        return torch.tensor(self.low, **kw), torch.tensor(self.high, **kw)

    def contains(self, z: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """``(B,)`` boolean: which rows of ``z (B, dim)`` lie in the box (within ``tol``)."""
        lo, hi = self.tensors(z)
        return ((z >= lo - tol) & (z <= hi + tol)).all(dim=-1)

    def clip(self, z: torch.Tensor) -> torch.Tensor:
        lo, hi = self.tensors(z)
        return torch.clamp(z, lo, hi)

    def uniform(self, count: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
        """``(count, dim)`` points uniform in the box."""
        lo, hi = self.tensors(dtype=dtype)
        return lo + (hi - lo) * torch.rand((count, self.dim), generator=generator, dtype=dtype)

    def grid(self, per_dim: int, dtype=torch.float64) -> torch.Tensor:
        """``(per_dim**dim, dim)`` tensor-product grid including the faces."""
        axes = [
            torch.linspace(lo, hi, per_dim, dtype=dtype) for lo, hi in zip(self.low, self.high, strict=True)
        ]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], dim=-1)

    def to_dict(self) -> dict:
        return {"low": list(self.low), "high": list(self.high)}
