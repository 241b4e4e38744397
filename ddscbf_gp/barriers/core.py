"""Barrier calculus: value, gradient, Hessian, Lie derivatives and the safe set C = {h >= 0} ∩ X."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .._checks import as_state, check_finite, check_shape
from ..box import Box
from ..errors import ConfigError, DomainError, NumericalError

BarrierFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class BarrierEval:
    """Value ``(B,)``, gradient ``(B, n)`` and Hessian ``(B, n, n)`` of h at a batch of states."""

    value: torch.Tensor
    grad: torch.Tensor
    hess: torch.Tensor


class Barrier:
    """A barrier function ``h: (B, n) -> (B,)``, safe where ``h >= 0``, with its relative degree and gains.

    One type for every barrier: the single ``h`` of a system, each of several barriers
    (``make_system(barriers=[...])``) and the factories of :mod:`ddscbf_gp.barriers` (half-space,
    ellipsoid/ball, box limits). Gradient and Hessian come from torch autograd (double backward, one pass
    per state dimension, batched over states) unless analytic ``grad``/``hessian`` are given
    (``analytic_grad``/``analytic_hessian``). ``sup_value`` may give ``sup_C h`` in closed form; otherwise
    it is found on a grid of X refined by local optimisation.

    ``domain``: the state box X, needed for what is about the safe set ``C = {h >= 0} ∩ X`` (sampling,
    grids, ``sup``); a barrier written before its system has none until :meth:`on` binds it (a
    :class:`~ddscbf_gp.systems.System` binds its barriers to its X).

    ``degree``: relative degree, 1 (``L_g h ≠ 0``: constraint ``Ah ≥ −αh``, with ``alpha`` or the filter's
    α when None) or 2 (``L_g h ≡ 0``: the stochastic high-order CBF ``ψ = L_f h + Δ_h + α₁h``,
    ``Aψ ≥ −α₂ψ`` of :mod:`ddscbf_gp.filters`, gains ``alpha1``, ``alpha2``).
    """

    def __init__(
        self,
        h: BarrierFn,
        *,
        domain: Box | None = None,
        grad: Callable[[torch.Tensor], torch.Tensor] | None = None,
        hessian: Callable[[torch.Tensor], torch.Tensor] | None = None,
        sup_value: float | None = None,
        name: str = "h",
        degree: int = 1,
        alpha: float | None = None,
        alpha1: float = 1.0,
        alpha2: float = 1.0,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"barrier name: got {name!r}, expected a non-empty string")
        if not callable(h):
            raise ConfigError(f"barrier {name!r}: h must be a callable (B, n) -> (B,)")
        if degree not in (1, 2):
            raise ConfigError(f"barrier {name!r}: degree got {degree!r}, expected 1 or 2")
        for key, v in (("alpha", alpha), ("alpha1", alpha1), ("alpha2", alpha2)):
            if v is not None and not (
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            ):
                raise ConfigError(
                    f"barrier {name!r}: {key} got {v!r}, a class-K gain must be a finite number > 0"
                )
        self.h = h
        self._domain = domain
        self.analytic_grad = grad
        self.analytic_hessian = hessian
        self._sup = sup_value
        self.name = name
        self.degree = degree
        self.alpha = alpha
        self.alpha1 = alpha1
        self.alpha2 = alpha2
        if domain is not None:
            probe = domain.grid(3)
            val = h(probe)
            if not isinstance(val, torch.Tensor):
                raise ConfigError(
                    f"barrier {name}: h returned {type(val).__name__}, expected a torch.Tensor of shape (B,)"
                )
            check_shape(val, (probe.shape[0],), f"barrier {name}: h(x) for x of shape {tuple(probe.shape)}")

    @property
    def domain(self) -> Box:
        """The state box X (:class:`ConfigError` for a barrier not yet bound with :meth:`on`)."""
        if self._domain is None:
            raise ConfigError(
                f"barrier {self.name!r}: this needs the state box X; bind it with barrier.on(domain) "
                "(make_system(barriers=[...]) binds every barrier to its X)"
            )
        return self._domain

    @property
    def n(self) -> int:
        return self.domain.dim

    def on(self, domain: Box) -> Barrier:
        """This barrier on the state box ``domain`` (same h, derivatives, degree and gains; h is probed there)."""
        return Barrier(
            self.h,
            domain=domain,
            grad=self.analytic_grad,
            hessian=self.analytic_hessian,
            sup_value=self._sup,
            name=self.name,
            degree=self.degree,
            alpha=self.alpha,
            alpha1=self.alpha1,
            alpha2=self.alpha2,
        )

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "degree": self.degree,
            "alpha": self.alpha,
            "alpha1": self.alpha1,
            "alpha2": self.alpha2,
        }

    def __repr__(self) -> str:
        gains = f"alpha={self.alpha}" if self.degree == 1 else f"alpha1={self.alpha1}, alpha2={self.alpha2}"
        return f"Barrier(name={self.name!r}, degree={self.degree}, {gains})"

    # -- calculus -----------------------------------------------------------------------------
    def value(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``: ``(B,)``."""
        return self.h(x)

    def gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``∇h(x)``: ``(B, n)``."""
        if self.analytic_grad is not None:
            return self.analytic_grad(x)
        with torch.enable_grad():  # first derivatives only: no Hessian passes on the filter's hot path
            xr = x.detach().clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.h(xr).sum(), xr)
        return grad

    def hessian(self, x: torch.Tensor) -> torch.Tensor:
        """``∇²h(x)``: ``(B, n, n)``; raises :class:`NumericalError` if non-finite."""
        hess = self.analytic_hessian(x) if self.analytic_hessian is not None else self.autograd(x).hess
        return self._checked_hessian(hess)

    def evaluate(self, x: torch.Tensor) -> BarrierEval:
        """Value, gradient and Hessian in one call (analytic overrides where given)."""
        if self.analytic_grad is not None and self.analytic_hessian is not None:
            return BarrierEval(
                self.h(x), self.analytic_grad(x), self._checked_hessian(self.analytic_hessian(x))
            )
        ev = self.autograd(x)
        grad = self.analytic_grad(x) if self.analytic_grad is not None else ev.grad
        hess = self.analytic_hessian(x) if self.analytic_hessian is not None else ev.hess
        return BarrierEval(ev.value, grad, self._checked_hessian(hess))

    def _checked_hessian(self, hess: torch.Tensor) -> torch.Tensor:
        if not torch.isfinite(hess).all():
            bad = int((~torch.isfinite(hess)).flatten(1).any(-1).sum())
            raise NumericalError(
                f"barrier {self.name}: the Hessian is non-finite at {bad} states; h must be twice "
                "continuously differentiable on X (check for sqrt/abs/log near zero)"
            )
        return hess

    def autograd(self, x: torch.Tensor) -> BarrierEval:
        """Value, gradient and Hessian by autograd (ignores analytic overrides)."""
        with torch.enable_grad():
            xr = x.detach().clone().requires_grad_(True)
            val = self.h(xr)
            (grad,) = torch.autograd.grad(val.sum(), xr, create_graph=True)
            rows = []
            for i in range(x.shape[-1]):
                if grad.requires_grad:
                    (hi,) = torch.autograd.grad(grad[:, i].sum(), xr, retain_graph=True, allow_unused=True)
                else:
                    hi = None
                rows.append(torch.zeros_like(x) if hi is None else hi)
            hess = torch.stack(rows, dim=1)
        return BarrierEval(val.detach(), grad.detach(), hess.detach())

    def is_quadratic(self) -> bool:
        """Whether h is a quadratic polynomial on X: its second-order Taylor expansion is exact
        (to 1e-9 relative) between the points of a 5-per-axis grid of X and their offsets, so
        ½Fᵀ∇²hF·dt is the paper estimator's exact bias. Cached."""
        if getattr(self, "_quadratic", None) is None:
            x = self.domain.grid(5)
            lo, hi = self.domain.tensors()
            v = (
                0.37
                * (hi - lo)
                * torch.cos(torch.arange(x.shape[0] * self.n, dtype=x.dtype).reshape(x.shape) * 1.7)
            )
            ev = self.autograd(x)
            taylor = ev.value + (ev.grad * v).sum(-1) + 0.5 * torch.einsum("bn,bnm,bm->b", v, ev.hess, v)
            actual = self.h(x + v)
            scale = float((actual - ev.value).abs().max()) + float(ev.value.abs().max())
            self._quadratic = bool((actual - taylor).abs().max() <= 1e-9 * max(scale, 1e-300))
        return self._quadratic

    def lie(self, f: torch.Tensor, g: torch.Tensor, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L_f h (B,), L_g h (B, p))`` from ``f (B, n)``, ``g (B, n, p)`` and ``∇h (B, n)``."""
        return (grad * f).sum(-1), torch.einsum("bn,bnp->bp", grad, g)

    # -- the safe set -------------------------------------------------------------------------
    def contains(self, x: torch.Tensor, h_min: float = 0.0) -> torch.Tensor:
        """``(B,)`` bool: ``x ∈ C`` (and ``h(x) >= h_min``)."""
        return self.domain.contains(x) & (self.h(x) >= h_min)

    def check_in_safe_set(self, x: torch.Tensor, name: str = "x") -> torch.Tensor:
        """Validate ``x (B, n)``: finite, inside X and inside C; raise :class:`DomainError` otherwise."""
        x = as_state(x, self.n, name)
        inside = self.domain.contains(x, tol=1e-12)
        if not inside.all():
            bad = int((~inside).sum())
            raise DomainError(
                f"{name}: {bad} states lie outside the state box X={self.domain.to_dict()}; clip or drop them"
            )
        hv = self.h(x)
        if (hv < 0).any():
            raise DomainError(
                f"{name}: {int((hv < 0).sum())} states lie outside the safe set C (h < 0, min h = {float(hv.min()):.3g}); "
                "sample points with Barrier.sample or drop the unsafe ones"
            )
        return x

    def boundary_lines(self, resolution: int = 301) -> list[np.ndarray]:
        """Polylines ``(M, 2)`` of the boundary h = 0 in the plane of the first two state coordinates (the
        others at the centre of X), clipped to X, from a ``resolution``² grid (contourpy)."""
        import contourpy

        box = self.domain
        xs = np.linspace(box.low[0], box.high[0], resolution)
        ys = np.linspace(box.low[1], box.high[1], resolution)
        X, Y = np.meshgrid(xs, ys)
        centre = [(lo + hi) / 2 for lo, hi in zip(box.low, box.high, strict=True)]
        pts = np.tile(np.asarray(centre), (X.size, 1))
        pts[:, 0], pts[:, 1] = X.ravel(), Y.ravel()
        H = self.value(torch.as_tensor(pts, dtype=torch.float64)).numpy().reshape(X.shape)
        lines = contourpy.contour_generator(xs, ys, H).lines(0.0)
        return [np.asarray(line) for line in lines if len(line) > 1]

    def sample(
        self,
        count: int,
        generator: torch.Generator,
        *,
        h_min: float = 0.0,
        method: str = "uniform",
        max_rounds: int = 1000,
        dtype=torch.float64,
    ) -> torch.Tensor:
        """``(count, n)`` points of C with ``h >= h_min``, by rejection from the box X.

        ``method="uniform"`` draws i.i.d. uniform proposals; ``"sobol"`` uses a scrambled Sobol
        sequence (seeded from ``generator``) so that the accepted points fill C evenly.
        """
        if count < 1:
            raise ConfigError(f"count: got {count}, need at least 1 point")
        if method not in ("uniform", "sobol"):
            raise ConfigError(f"method: got {method!r}, expected 'uniform' or 'sobol'")
        lo, hi = self.domain.tensors(dtype=dtype)
        accepted: list[torch.Tensor] = []
        have = 0
        batch = max(4 * count, 1024)
        sobol = None
        if method == "sobol":
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
            from scipy.stats import qmc  # lazy: scipy.stats costs ~0.5 s at CLI start-up

            sobol = qmc.Sobol(d=self.n, scramble=True, seed=seed)
        for _ in range(max_rounds):
            if sobol is not None:
                u = torch.as_tensor(sobol.random(1 << int(batch - 1).bit_length()), dtype=dtype)
            else:
                u = torch.rand((batch, self.n), generator=generator, dtype=dtype)
            z = lo + (hi - lo) * u
            keep = z[self.h(z) >= h_min]
            accepted.append(keep)
            have += keep.shape[0]
            if have >= count:
                return torch.cat(accepted)[:count]
        raise ConfigError(
            f"h_min: could not find {count} states of X with h >= {h_min} after {max_rounds} rounds; "
            "the set is empty or tiny — lower h_min or check h and the state box"
        )

    def grid(self, per_dim: int = 101, h_min: float = 0.0, dtype=torch.float64) -> torch.Tensor:
        """Points of a tensor grid of X (``per_dim`` per axis) that lie in C: ``(G, n)``."""
        z = self.domain.grid(per_dim, dtype=dtype)
        return z[self.h(z) >= h_min]

    def dense_points(self, target: int = 10_000, *, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
        """A dense design of C for sup/coverage evaluations: a grid for n ≤ 3, a Sobol sample beyond."""
        if self.n <= 3:
            return self.grid(max(3, int(round(target ** (1 / self.n)))), dtype=dtype)
        return self.sample(target, torch.Generator().manual_seed(seed), method="sobol", dtype=dtype)

    def sup(self, per_dim: int | None = None) -> float:
        """``sup_C h`` (closed form if given; else grid over X, refined with L-BFGS-B)."""
        if self._sup is not None:
            return float(self._sup)
        self._sup = float(self.h(self.argmax(per_dim).unsqueeze(0))[0])
        return self._sup

    def argmax(self, per_dim: int | None = None) -> torch.Tensor:
        """A maximiser of h over X ``(n,)``: the best point of a grid, refined with L-BFGS-B."""
        from scipy.optimize import minimize

        per_dim = per_dim or max(3, int(round(200_000 ** (1 / self.n))))
        z = self.domain.grid(per_dim)
        hv = self.h(z)
        check_finite(hv, f"barrier {self.name}: h on a grid of X")
        start = z[torch.argmax(hv)]

        def neg(v):
            t = torch.as_tensor(v, dtype=torch.float64).reshape(1, -1).requires_grad_(True)
            val = self.h(t).sum()
            (gr,) = torch.autograd.grad(val, t)
            return -float(val.detach()), -gr.reshape(-1).numpy()

        res = minimize(
            neg,
            start.numpy(),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(self.domain.low, self.domain.high, strict=True)),
        )
        best = torch.as_tensor(res.x, dtype=torch.float64)
        return best if -float(res.fun) >= float(hv.max()) else start
