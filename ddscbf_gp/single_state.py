"""Optional single-state float versions of a system's known functions, for the control-loop hot path.

A system's f, g, h and ∇h are batched torch callables. At one state (B = 1) each torch call costs a few
microseconds of dispatch per operation — for the pendulum the four functions together cost more than the
rest of the filter (``make bench``, ``latency``). A system may therefore also give them as plain Python functions of one state:

    SingleState(f=lambda x: (x[1], 14.3 * math.sin(x[0])),   # x: a list of n floats -> n floats
                g=lambda x: ((0.0,), (2.04,)),               # -> n rows of p floats
                h=lambda x: 0.2 - x[0] ** 2 - x[1] ** 2,     # -> a float
                grad=lambda x: (-2.0 * x[0], -2.0 * x[1]))   # -> n floats

(``make_system(..., single_state=SingleState(...))``, or ``Shield(..., single_state=...)`` for a
``(dynamics, barrier)`` pair). They are checked against the batched torch functions on
:data:`CHECK_STATES` states of X when the system (or the Shield) is built, and a disagreement beyond
``rtol = CHECK_RTOL`` raises :class:`~ddscbf_gp.errors.ConfigError` naming the function and the state:
the float path is an implementation detail of the same system, never a second model of it.
:class:`~ddscbf_gp.Shield` uses them for single states; everything batched uses the torch functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from .errors import ConfigError

__all__ = ["CHECK_RTOL", "CHECK_STATES", "SingleState", "check_single_state"]

#: states of X (uniform, fixed seed) on which the float functions are compared with the torch ones
CHECK_STATES = 64
#: relative tolerance of that comparison (absolute floor: ``CHECK_RTOL`` times the output's largest entry, or 1e-12)
CHECK_RTOL = 1e-9


@dataclass(frozen=True)
class SingleState:
    """f, g, h, ∇h of one state ``x`` (a list of n floats) in plain Python arithmetic.

    ``f(x) -> n floats``, ``g(x) -> n rows of p floats``, ``h(x) -> float``, ``grad(x) -> n floats``
    (tuples, lists or 1-D/2-D numpy arrays all work).
    """

    f: Callable[[list[float]], Sequence[float]]
    g: Callable[[list[float]], Sequence[Sequence[float]]]
    h: Callable[[list[float]], float]
    grad: Callable[[list[float]], Sequence[float]]


def check_single_state(single: SingleState, dynamics, barrier, *, name: str = "system") -> None:
    """Compare ``single`` with the batched torch functions on :data:`CHECK_STATES` states of X.

    Raises :class:`ConfigError` naming the function, the state and both values at the first disagreement.
    """
    if not isinstance(single, SingleState):
        raise ConfigError(
            f"single_state: got {type(single).__name__}, expected a ddscbf_gp.SingleState(f=, g=, h=, grad=)"
        )
    x = dynamics.domain.uniform(CHECK_STATES, torch.Generator().manual_seed(20261212))
    with torch.no_grad():
        ref = {
            "f": dynamics.f(x),
            "g": dynamics.g(x),
            "h": barrier.value(x),
        }
    ref["grad"] = barrier.gradient(x).detach()
    shapes = {"f": (dynamics.n,), "g": (dynamics.n, dynamics.p), "h": (), "grad": (dynamics.n,)}
    for key, want in ref.items():
        fn = getattr(single, key)
        scale = float(want.abs().max())
        tol_abs = max(CHECK_RTOL * scale, 1e-12)
        for i, xi in enumerate(x.tolist()):
            try:
                got = torch.as_tensor(fn(list(xi)), dtype=torch.float64)
            except Exception as exc:  # noqa: BLE001 - re-raised with the function and the state named
                raise ConfigError(
                    f"single_state.{key} of {name}: raised {type(exc).__name__}: {exc} at x={xi}"
                ) from exc
            if tuple(got.shape) != shapes[key]:
                raise ConfigError(
                    f"single_state.{key} of {name}: got shape {tuple(got.shape)} at x={xi}, "
                    f"expected {shapes[key]} (one state)"
                )
            ref_i = want[i].to(torch.float64)
            err = float((got - ref_i).abs().max()) if got.numel() else 0.0
            if not math.isfinite(err) or err > tol_abs + CHECK_RTOL * float(ref_i.abs().max()):
                raise ConfigError(
                    f"single_state.{key} of {name}: {got.tolist()} at x={xi} but the batched {key} gives "
                    f"{ref_i.tolist()}; the float version must compute the same function"
                )
