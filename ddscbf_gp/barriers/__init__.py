"""Barriers: one type, :class:`Barrier` (:mod:`.core`: value, ∇h, ∇²h, relative degree and gains, sampling
and grids of C), and the factories of several barriers (:mod:`.specs`: half-space, ellipsoid/ball, box
limits with analytic derivatives, the composite safe set, ψ of a degree-2 barrier)."""

from .core import Barrier, BarrierEval
from .specs import (
    ball,
    box_limits,
    composite_barrier,
    ellipsoid,
    first_violated,
    half_space,
    psi_function,
)

__all__ = [
    "Barrier",
    "BarrierEval",
    "half_space",
    "ellipsoid",
    "ball",
    "box_limits",
    "composite_barrier",
    "first_violated",
    "psi_function",
]
