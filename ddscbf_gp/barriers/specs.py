"""Several barriers: factories with analytic derivatives, and the composite safe set.

Each barrier ``h_j`` of a specification ``C = ∩_j {h_j ≥ 0} ∩ X`` is a :class:`~ddscbf_gp.barriers.Barrier`:
a batched function with optional analytic ``∇h_j``/``∇²h_j``, a name, a relative degree (1 or 2) and its
class-K gains (``alpha`` for degree 1; ``alpha1``, ``alpha2`` for degree 2, see
:mod:`ddscbf_gp.filters`). The factories build the usual shapes with analytic derivatives:

- :func:`half_space`: ``h = bᵀ − aᵀx_S`` style affine constraint ``h = offset − normalᵀ x_S``;
- :func:`ellipsoid`: ``h = ±((x_S − c)ᵀ Q (x_S − c) − 1)`` — an obstacle (keep out, ``inside=False``)
  or a region to stay in (keep in, ``inside=True``); a disc/ball is ``Q = I / r²``;
- :func:`box_limits`: one affine barrier per face of a box on chosen coordinates.

``x_S`` are chosen state coordinates (e.g. the positions of a double integrator). The composite
:class:`~ddscbf_gp.barriers.Barrier` of :func:`composite_barrier` is ``min_j h_j``: the rollout's safety
test (safe while every ``h_j > 0``) and the sampling of C use it, nothing differentiates it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from ..box import Box
from ..errors import ConfigError, ShapeError
from .core import Barrier

TensorFn = Callable[[torch.Tensor], torch.Tensor]

__all__ = [
    "half_space",
    "ellipsoid",
    "ball",
    "box_limits",
    "composite_barrier",
    "first_violated",
    "psi_function",
]


def _coords(coords: Sequence[int], n: int | None, what: str) -> torch.Tensor:
    idx = torch.as_tensor(list(coords), dtype=torch.long)
    if idx.ndim != 1 or idx.numel() == 0:
        raise ConfigError(f"{what}: coords got {list(coords)!r}, expected a non-empty list of state indices")
    if len(set(idx.tolist())) != idx.numel():
        raise ConfigError(f"{what}: coords {idx.tolist()} repeat an index; give each state coordinate once")
    if (idx < 0).any() or (n is not None and (idx >= n).any()):
        raise ConfigError(f"{what}: coords {idx.tolist()} out of range for a state of dimension n={n}")
    return idx


def _check_n(x: torch.Tensor, n: int, what: str) -> None:
    if x.ndim != 2 or x.shape[1] != n:
        raise ShapeError(f"{what}: got x of shape {tuple(x.shape)}, expected (B, {n})")


def half_space(
    normal: Sequence[float],
    offset: float,
    *,
    n: int,
    coords: Sequence[int] | None = None,
    name: str,
    degree: int = 1,
    **gains,
) -> Barrier:
    """``h = offset − normalᵀ x_S`` (safe on the side ``normalᵀ x_S ≤ offset``); ∇²h = 0.

    ``coords``: the state indices S (default all n); ``normal`` has one entry per index of S.
    """
    idx = _coords(range(n) if coords is None else coords, n, f"half_space {name!r}")
    a = torch.as_tensor(list(normal), dtype=torch.float64)
    if a.shape != (idx.numel(),):
        raise ShapeError(
            f"half_space {name!r}: normal got shape {tuple(a.shape)}, expected ({idx.numel()},), one entry per coordinate"
        )
    if not (torch.isfinite(a).all() and float(a.abs().max()) > 0):
        raise ConfigError(f"half_space {name!r}: normal must be finite and nonzero; got {a.tolist()}")
    full = torch.zeros(n, dtype=torch.float64)
    full[idx] = a
    off = float(offset)

    def h(x):
        return off - x @ full.to(x)

    def grad(x):
        _check_n(x, n, name)
        return (-full).to(x).expand(x.shape[0], n).clone()

    def hess(x):
        return x.new_zeros(x.shape[0], n, n)

    return Barrier(h=h, grad=grad, hessian=hess, name=name, degree=degree, **gains)


def ellipsoid(
    center: Sequence[float],
    Q,
    *,
    n: int,
    coords: Sequence[int],
    name: str,
    inside: bool = False,
    degree: int = 1,
    **gains,
) -> Barrier:
    """An ellipsoid ``E = {(x_S − c)ᵀQ(x_S − c) ≤ 1}`` on the coordinates S, ``Q`` symmetric positive definite.

    ``inside=False`` (an obstacle): ``h = (x_S − c)ᵀQ(x_S − c) − 1``, safe outside E;
    ``inside=True`` (a region to stay in): ``h = 1 − (x_S − c)ᵀQ(x_S − c)``.
    ∇h and ∇²h are analytic: ``±2Q(x_S − c)`` and ``±2Q`` on the S block.
    """
    idx = _coords(coords, n, f"ellipsoid {name!r}")
    k = idx.numel()
    c = torch.as_tensor(list(center), dtype=torch.float64)
    Qt = torch.as_tensor(Q, dtype=torch.float64)
    if c.shape != (k,):
        raise ShapeError(
            f"ellipsoid {name!r}: center got shape {tuple(c.shape)}, expected ({k},), one entry per coordinate"
        )
    if Qt.shape != (k, k):
        raise ShapeError(f"ellipsoid {name!r}: Q got shape {tuple(Qt.shape)}, expected ({k}, {k})")
    if not torch.allclose(Qt, Qt.T, atol=1e-12) or float(torch.linalg.eigvalsh(Qt).min()) <= 0:
        raise ConfigError(
            f"ellipsoid {name!r}: Q must be symmetric positive definite (e.g. torch.eye({k}) / r**2)"
        )
    sign = -1.0 if inside else 1.0
    H = torch.zeros(n, n, dtype=torch.float64)
    H[idx.unsqueeze(-1), idx] = 2 * sign * Qt

    def h(x):
        z = x[:, idx] - c.to(x)
        return sign * (torch.einsum("bi,ij,bj->b", z, Qt.to(x), z) - 1.0)

    def grad(x):
        _check_n(x, n, name)
        out = x.new_zeros(x.shape[0], n)
        out[:, idx] = 2 * sign * (x[:, idx] - c.to(x)) @ Qt.to(x)
        return out

    def hess(x):
        return H.to(x).expand(x.shape[0], n, n).clone()

    return Barrier(h=h, grad=grad, hessian=hess, name=name, degree=degree, **gains)


def ball(
    center: Sequence[float],
    radius: float,
    *,
    n: int,
    coords: Sequence[int],
    name: str,
    inside: bool = False,
    degree: int = 1,
    **gains,
) -> Barrier:
    """A disc/ball of ``radius`` around ``center`` on the coordinates S, scaled so that ``h = |x_S − c|² − r²``.

    (Keep out for ``inside=False``, keep in for ``inside=True``.) Same shape as :func:`ellipsoid` with
    ``Q = I/r²`` times ``r²``, so h has physical units of squared length.
    """
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise ConfigError(f"ball {name!r}: radius got {radius!r}, expected a finite number > 0")
    k = len(list(coords))
    base = ellipsoid(
        center,
        torch.eye(k, dtype=torch.float64) / radius**2,
        n=n,
        coords=coords,
        name=name,
        inside=inside,
        degree=degree,
        **gains,
    )
    r2 = float(radius) ** 2
    h0, g0, H0 = base.h, base.analytic_grad, base.analytic_hessian
    return Barrier(
        h=lambda x: r2 * h0(x),
        grad=lambda x: r2 * g0(x),
        hessian=lambda x: r2 * H0(x),
        name=name,
        degree=degree,
        **gains,
    )


def box_limits(
    low: Sequence[float],
    high: Sequence[float],
    *,
    n: int,
    coords: Sequence[int],
    name: str,
    degree: int = 1,
    quadratic: bool = False,
    sharpness: float | None = None,
    **gains,
) -> list[Barrier]:
    """Box limits ``low ≤ x_S ≤ high``.

    Default: one affine barrier per face, ``x_i − low_i ≥ 0`` (``{name}.{i}.lo``) and ``high_i − x_i ≥ 0``
    (``{name}.{i}.hi``), ``i`` the state index; ∇²h = 0, so these carry no Itô term (Δ ≡ 0).
    ``quadratic=True``: one concave barrier per coordinate, ``h = (x_i − low_i)(high_i − x_i)`` (``{name}.{i}``),
    ∇²h = −2 on the diagonal entry, whose Itô term ``−Σ_ii`` the stochastic filters can compensate.
    ``sharpness=k``: one concave exponential barrier per face, ``h = 1 − exp(k(x_i − high_i))`` and
    ``h = 1 − exp(k(low_i − x_i))`` (same names as the affine faces): the same safe set, curvature/slope
    ratio ``k`` at the face, so the Itô term ``−½k²e^{…}Σ_ii`` is large against the slope.
    """
    if sharpness is not None and quadratic:
        raise ConfigError(f"box_limits {name!r}: give quadratic=True or sharpness=k, not both")
    if sharpness is not None and not (
        isinstance(sharpness, (int, float)) and math.isfinite(sharpness) and sharpness > 0
    ):
        raise ConfigError(f"box_limits {name!r}: sharpness got {sharpness!r}, expected a finite number > 0")
    idx = _coords(coords, n, f"box_limits {name!r}")
    lo, hi = (torch.as_tensor(list(v), dtype=torch.float64) for v in (low, high))
    if lo.shape != (idx.numel(),) or hi.shape != lo.shape:
        raise ShapeError(
            f"box_limits {name!r}: low/high got shapes {tuple(lo.shape)}/{tuple(hi.shape)}, expected ({idx.numel()},)"
        )
    if not (lo < hi).all():
        raise ConfigError(
            f"box_limits {name!r}: need low < high in every coordinate; got low={lo.tolist()}, high={hi.tolist()}"
        )
    out = []
    for i, l_, h_ in zip(idx.tolist(), lo.tolist(), hi.tolist(), strict=True):
        if quadratic:
            out.append(_axis_quadratic(i, l_, h_, n=n, name=f"{name}.{i}", degree=degree, **gains))
            continue
        if sharpness is not None:
            out.append(_exp_face(i, l_, -1.0, sharpness, n=n, name=f"{name}.{i}.lo", degree=degree, **gains))
            out.append(_exp_face(i, h_, 1.0, sharpness, n=n, name=f"{name}.{i}.hi", degree=degree, **gains))
            continue
        out.append(half_space([-1.0], -l_, n=n, coords=[i], name=f"{name}.{i}.lo", degree=degree, **gains))
        out.append(half_space([1.0], h_, n=n, coords=[i], name=f"{name}.{i}.hi", degree=degree, **gains))
    return out


def _axis_quadratic(i: int, lo: float, hi: float, *, n: int, name: str, degree: int, **gains) -> Barrier:
    """``h = (x_i − lo)(hi − x_i)`` with analytic ∇h = (lo + hi − 2x_i) e_i and ∇²h = −2 e_i e_iᵀ."""

    def h(x):
        return (x[:, i] - lo) * (hi - x[:, i])

    def grad(x):
        _check_n(x, n, name)
        out = x.new_zeros(x.shape[0], n)
        out[:, i] = lo + hi - 2 * x[:, i]
        return out

    def hess(x):
        out = x.new_zeros(x.shape[0], n, n)
        out[:, i, i] = -2.0
        return out

    return Barrier(h=h, grad=grad, hessian=hess, name=name, degree=degree, **gains)


def _exp_face(
    i: int, bound: float, sign: float, k: float, *, n: int, name: str, degree: int, **gains
) -> Barrier:
    """``h = 1 − exp(k·sign·(x_i − bound))``: safe on the side ``sign·(x_i − bound) ≤ 0``; analytic derivatives."""

    def e(x):
        return torch.exp(k * sign * (x[:, i] - bound))

    def h(x):
        return 1.0 - e(x)

    def grad(x):
        _check_n(x, n, name)
        out = x.new_zeros(x.shape[0], n)
        out[:, i] = -k * sign * e(x)
        return out

    def hess(x):
        out = x.new_zeros(x.shape[0], n, n)
        out[:, i, i] = -(k**2) * e(x)
        return out

    return Barrier(h=h, grad=grad, hessian=hess, name=name, degree=degree, **gains)


def psi_function(
    spec: Barrier,
    f: Callable[[torch.Tensor], torch.Tensor],
    delta_mean: Callable[[torch.Tensor], torch.Tensor],
    mbar: float,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The learned auxiliary function of a degree-2 barrier, ``ψ̂(x) = ∇h·f + Δ̂_h(x) − m̄_h + α₁h``.

    ``f``: the drift ``(B, n) -> (B, n)``; ``delta_mean``: Δ̂_h ``(B, n) -> (B,)``, differentiable in x;
    ``mbar``: the global margin of Δ̂_h. Returns ``ψ̂: (B, n) -> (B,)``, differentiable in x when x requires
    grad (∇h from ``spec.analytic_grad`` or autograd), detached otherwise.
    """

    def psi(x):
        with torch.enable_grad():
            xr = x if x.requires_grad else x.detach().clone().requires_grad_(True)
            grad = (
                spec.analytic_grad(xr)
                if spec.analytic_grad is not None
                else torch.autograd.grad(spec.h(xr).sum(), xr, create_graph=True)[0]
            )
            out = (grad * f(xr)).sum(-1) + delta_mean(xr) - mbar + spec.alpha1 * spec.h(xr)
        return out if x.requires_grad else out.detach()

    return psi


def composite_barrier(specs: Sequence[Barrier], domain: Box, *, name: str = "min") -> Barrier:
    """The composite ``h = min_j h_j`` (``(B,)``) on ``domain``: C = {every h_j ≥ 0} ∩ X.

    Used for the safety test, the sampling of C and sup/grids; it is not differentiated (min is not
    smooth): the filters use the individual barriers.
    """
    specs = tuple(specs)
    if not specs:
        raise ConfigError("barriers: got an empty list; give at least one Barrier")
    names = [s.name for s in specs]
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise ConfigError(f"barriers: names {dup} repeat; give every barrier a unique name")

    def h(x):
        return torch.stack([s.h(x) for s in specs], -1).amin(-1)

    return Barrier(h, domain=domain, name=name)


def first_violated(specs: Sequence[Barrier], x: torch.Tensor) -> torch.Tensor:
    """``(B,)`` long: index of the barrier with the smallest value at ``x (B, n)`` where some ``h_j ≤ 0``, else −1."""
    vals = torch.stack([s.h(x) for s in specs], -1)
    j = vals.argmin(-1)
    return torch.where((vals <= 0).any(-1), j, torch.full_like(j, -1))
