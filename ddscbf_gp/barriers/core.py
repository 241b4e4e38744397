"""Barrier calculus: value, gradient, Hessian, Lie derivatives and the safe set C = {h >= 0} ∩ X."""

from __future__ import annotations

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
    """A barrier function ``h: (B, n) -> (B,)`` with its safe set ``C = {h >= 0} ∩ X``.

    Gradient and Hessian come from torch autograd (double backward, one pass per state
    dimension, batched over states) unless analytic ``grad``/``hessian`` overrides are given.
    ``sup_value`` may give ``sup_C h`` in closed form; otherwise it is found on a grid of X
    refined by local optimisation.
    """

    def __init__(
        self,
        h: BarrierFn,
        *,
        domain: Box,
        grad: Callable[[torch.Tensor], torch.Tensor] | None = None,
        hessian: Callable[[torch.Tensor], torch.Tensor] | None = None,
        sup_value: float | None = None,
        name: str = "h",
    ) -> None:
        self.h = h
        self.domain = domain
        self.n = domain.dim
        self._grad = grad
        self._hessian = hessian
        self._sup = sup_value
        self.name = name
        probe = domain.grid(3)
        val = h(probe)
        if not isinstance(val, torch.Tensor):
            raise ConfigError(
                f"barrier {name}: h returned {type(val).__name__}, expected a torch.Tensor of shape (B,)"
            )
        check_shape(val, (probe.shape[0],), f"barrier {name}: h(x) for x of shape {tuple(probe.shape)}")

    # -- calculus -----------------------------------------------------------------------------
    def value(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``: ``(B,)``."""
        return self.h(x)

    def gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``∇h(x)``: ``(B, n)``."""
        if self._grad is not None:
            return self._grad(x)
        with torch.enable_grad():  # first derivatives only: no Hessian passes on the filter's hot path
            xr = x.detach().clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.h(xr).sum(), xr)
        return grad

    def hessian(self, x: torch.Tensor) -> torch.Tensor:
        """``∇²h(x)``: ``(B, n, n)``; raises :class:`NumericalError` if non-finite."""
        hess = self._hessian(x) if self._hessian is not None else self.autograd(x).hess
        return self._checked_hessian(hess)

    def evaluate(self, x: torch.Tensor) -> BarrierEval:
        """Value, gradient and Hessian in one call (analytic overrides where given)."""
        if self._grad is not None and self._hessian is not None:
            return BarrierEval(self.h(x), self._grad(x), self._checked_hessian(self._hessian(x)))
        ev = self.autograd(x)
        grad = self._grad(x) if self._grad is not None else ev.grad
        hess = self._hessian(x) if self._hessian is not None else ev.hess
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
            for i in range(self.n):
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
