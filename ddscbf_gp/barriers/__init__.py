"""Barriers: one barrier's calculus (:mod:`.core`: value, ∇h, ∇²h, sampling and grids of C) and the
specifications of several barriers with their relative degree and gains (:mod:`.specs`: factories with
analytic derivatives, the composite safe set, ψ of a degree-2 barrier)."""

from .core import Barrier, BarrierEval
from .specs import (
    BarrierSpec,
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
    "BarrierSpec",
    "half_space",
    "ellipsoid",
    "ball",
    "box_limits",
    "composite_barrier",
    "first_violated",
    "psi_function",
]
