"""Batched closed-loop Monte Carlo: K trajectories × T/dt Euler–Maruyama steps with a policy in the loop.

Common random numbers: the Brownian increments depend only on ``seed`` (one ``(K, d)`` draw per
step from one generator), so every method run with the same seed sees the same noise paths and
their safe flags can be compared pairwise.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import as_state, check_finite, check_shape
from ._threads import torch_threads
from .errors import ConfigError, DomainError
from .filters import Action
from .sde import check_dt, make_generator
from .stats import paired_difference, wilson
from .systems.base import System

Policy = Callable[[torch.Tensor], "Action | torch.Tensor"]


@dataclass(frozen=True)
class RolloutResult:
    """Per-trajectory outcomes of one closed-loop Monte Carlo run (numpy arrays, length K)."""

    safe: np.ndarray  # (K,) bool: h > 0 (and x ∈ X) at every step t ≤ T
    exit_time: np.ndarray  # (K,) float: first time with h ≤ 0 or x ∉ X; inf if none
    left_domain: np.ndarray  # (K,) bool: exited through the box X while h > 0
    min_h: np.ndarray  # (K,) min over the steps (up to the exit)
    mean_abs_u: np.ndarray  # (K,) time-average of |u|₁ while inside C
    fallbacks: np.ndarray  # (K,) int: QP fallbacks
    dt: float
    horizon: float
    seed: int
    paths: np.ndarray | None = None  # (R, T+1, n) first R trajectories (frozen after exit)
    h_paths: np.ndarray | None = None  # (R, T+1)
    u_paths: np.ndarray | None = None  # (R, T, p)
    fallback_paths: np.ndarray | None = None  # (R, T) bool: QP fallback at that step
    final_state: np.ndarray | None = None  # (K, n)
    numerical_failure: np.ndarray | None = (
        None  # (K,) bool: the state became NaN/inf (unsafe, but not "left C")
    )
    nominal_fallbacks: np.ndarray | None = None  # (K,) int: steps where the nominal controller fell back

    def __repr__(self) -> str:
        return (
            f"RolloutResult(K={self.trajectories}, safe={int(self.safe.sum())}/{self.trajectories}, "
            f"fallbacks={int(self.fallbacks.sum())}, T={self.horizon:g}s, dt={self.dt:g}, seed={self.seed})"
        )

    @property
    def trajectories(self) -> int:
        return int(self.safe.size)

    def summary(self, reference: RolloutResult | None = None) -> dict:
        """Safe rate with a 95% Wilson interval and, given a reference run on the same noise, the paired difference."""
        prop = wilson(int(self.safe.sum()), self.trajectories)
        out = {
            "safe_rate": prop.rate,
            "ci95": [prop.lo, prop.hi],
            "trajectories": self.trajectories,
            "fallbacks": int(self.fallbacks.sum()),
            "trajectories_with_fallback": int((self.fallbacks > 0).sum()),
            "mean_abs_u": float(self.mean_abs_u.mean()),
            "left_domain": int(self.left_domain.sum()),
            "numerical_failures": int(self.numerical_failure.sum())
            if self.numerical_failure is not None
            else 0,
            "nominal_fallbacks": int(self.nominal_fallbacks.sum())
            if self.nominal_fallbacks is not None
            else 0,
            "trajectories_with_nominal_fallback": int((self.nominal_fallbacks > 0).sum())
            if self.nominal_fallbacks is not None
            else 0,
            "mean_min_h": float(self.min_h.mean()),
            "safe_flags": np.packbits(self.safe.astype(np.uint8)).tobytes().hex(),
        }
        if reference is not None:
            out["diff_vs_reference"] = list(paired_difference(self.safe, reference.safe))
        return out


def _as_action(out, K: int, p: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    if isinstance(out, Action):
        u, fb, nfb = out.u, out.fallback, out.nominal_fallback
    else:
        u, fb, nfb = out, None, None
    if not isinstance(u, torch.Tensor):
        raise ConfigError(f"policy: returned {type(u).__name__}, expected a tensor (K, {p}) or an Action")
    check_shape(u, (K, p), "policy output u")
    if not torch.isfinite(u).all():
        raise DomainError(
            f"policy output u: {int((~torch.isfinite(u)).any(-1).sum())} non-finite inputs; the controller returned NaN/inf"
        )
    if fb is None:
        fb = torch.zeros(K, dtype=torch.bool, device=u.device)
    if nfb is not None:
        check_shape(nfb, (K,), "policy nominal_fallback")
    return u, fb, nfb


def rollout(
    system: System,
    policy: Policy,
    x0,
    *,
    dt: float,
    horizon: float,
    seed: int,
    record: int = 0,
    noise: bool = True,
    threads: int | None = None,
    active_only: bool = True,
) -> RolloutResult:
    """Simulate ``x0 (K, n)`` under ``policy`` for ``horizon`` seconds; batched over K, no loop over trajectories.

    A trajectory is unsafe from the first step where ``h ≤ 0`` or it leaves the box X (C = {h ≥ 0} ∩ X);
    it is frozen there. ``record`` keeps the full paths of the first ``record`` trajectories.
    ``noise=False`` simulates the deterministic system (b = 0), used for Fig. 3 (a, b) and x₀ selection.
    ``threads``: torch intra-op threads during the loop (default 1: the per-step tensors are small,
    where multi-threading is erratic; see :func:`ddscbf_gp._threads.torch_threads`).
    ``active_only``: call the policy only on the trajectories still in C and the ``record`` ones (a frozen
    trajectory's input is never used); the Brownian draws stay ``(K, d)`` per step, so the noise paths and
    every live trajectory are the same either way. Pass ``False`` for a policy that keeps per-row state
    (it then always sees all K rows in their original order).
    """
    with torch_threads(threads):
        return _rollout(
            system,
            policy,
            x0,
            dt=dt,
            horizon=horizon,
            seed=seed,
            record=record,
            noise=noise,
            active_only=active_only,
        )


def _policy_on(policy, x: torch.Tensor, rows: torch.Tensor | None, K: int, p: int):
    """``policy`` on the rows ``rows`` of ``x`` (all rows when None), scattered back to ``(K, p)`` with zero input
    and no fallback on the others."""
    if rows is None:
        return _as_action(policy(x), K, p)
    u = torch.zeros(K, p, dtype=x.dtype)
    fb = torch.zeros(K, dtype=torch.bool)
    if rows.numel() == 0:
        return u, fb, None
    ua, fba, nfba = _as_action(policy(x[rows]), int(rows.numel()), p)
    u[rows] = ua.to(u.dtype)
    fb[rows] = fba.to(fb.device)
    nfb = None
    if nfba is not None:
        nfb = torch.zeros(K, dtype=torch.bool)
        nfb[rows] = nfba.to(nfb.device)
    return u, fb, nfb


def _rollout(system, policy, x0, *, dt, horizon, seed, record, noise, active_only) -> RolloutResult:
    dt = check_dt(dt)
    if not (math.isfinite(horizon) and horizon > 0):
        raise ConfigError(f"horizon: got {horizon!r}, expected a finite number of seconds > 0")
    x = as_state(x0, system.n, "x0").clone()
    system.check_states(x, "x0")
    K, n, p, d = x.shape[0], system.n, system.p, system.d
    steps = int(round(horizon / dt))
    sampler = system.sampler()
    barrier, domain = system.barrier, system.dynamics.domain
    gen = make_generator(seed)
    h = barrier.value(x)
    alive = h > 0
    exit_step = torch.full((K,), -1, dtype=torch.long)
    exit_step[~alive] = 0
    left = torch.zeros(K, dtype=torch.bool)
    min_h = h.clone()
    effort = torch.zeros(K, dtype=x.dtype)
    alive_steps = torch.zeros(K, dtype=x.dtype)
    fallbacks = torch.zeros(K, dtype=torch.long)
    nominal_fb = torch.zeros(K, dtype=torch.long)
    numerical = torch.zeros(K, dtype=torch.bool)
    R = min(record, K)
    paths = torch.empty(R, steps + 1, n, dtype=x.dtype) if R else None
    hp = torch.empty(R, steps + 1, dtype=x.dtype) if R else None
    up = torch.zeros(R, steps, p, dtype=x.dtype) if R else None
    fp = torch.zeros(R, steps, dtype=torch.bool) if R else None
    if R:
        paths[:, 0], hp[:, 0] = x[:R], h[:R]
    zeros_xi = torch.zeros(K, d, dtype=x.dtype)
    kept = torch.arange(K) < R  # the recorded trajectories: their inputs are kept after the exit too
    for t in range(steps):
        active = alive | kept
        rows = None if not active_only or bool(active.all()) else active.nonzero().squeeze(-1)
        u, fb, nfb = _policy_on(policy, x, rows, K, p)
        xi = torch.randn((K, d), generator=gen, dtype=x.dtype) if noise else zeros_xi
        x_new = sampler.step(x, u, dt, xi)
        was_alive = alive
        # a NaN/inf state (e.g. the user's f overflowing) ends its trajectory as a numerical failure; the
        # trajectory keeps its last finite state, so the policy never sees a non-finite input
        finite = torch.isfinite(x_new).all(-1)
        numerical |= alive & ~finite
        x = torch.where((alive & finite).unsqueeze(-1), x_new, x)
        effort += torch.where(alive, u.abs().sum(-1), 0.0)
        alive_steps += alive.to(x.dtype)
        fallbacks += (fb & alive).long()
        if nfb is not None:
            nominal_fb += (nfb & alive).long()
        h = barrier.value(x)
        in_box = domain.contains(x)
        now_unsafe = alive & ((h <= 0) | ~in_box | ~finite)
        left |= now_unsafe & (h > 0) & finite
        exit_step[now_unsafe] = t + 1
        min_h = torch.where(alive, torch.minimum(min_h, h), min_h)
        alive = alive & ~now_unsafe
        if R:
            paths[:, t + 1], hp[:, t + 1], up[:, t], fp[:, t] = x[:R], h[:R], u[:R], fb[:R] & was_alive[:R]
    check_finite(min_h, "min h")
    if bool(numerical.any()):
        warnings.warn(
            f"rollout: {int(numerical.sum())} of {K} trajectories reached a non-finite state (NaN/inf) — counted as "
            "numerical failures (unsafe, distinct from leaving C); check the system's f, g, b and dt",
            RuntimeWarning,
            stacklevel=3,
        )
    exit_time = torch.where(exit_step >= 0, exit_step.to(x.dtype) * dt, torch.full_like(min_h, math.inf))
    return RolloutResult(
        safe=alive.numpy().copy(),
        exit_time=exit_time.numpy(),
        left_domain=left.numpy(),
        min_h=min_h.numpy(),
        mean_abs_u=(effort / alive_steps.clamp(min=1)).numpy(),
        fallbacks=fallbacks.numpy(),
        dt=dt,
        horizon=horizon,
        seed=seed,
        paths=paths.numpy() if R else None,
        h_paths=hp.numpy() if R else None,
        u_paths=up.numpy() if R else None,
        fallback_paths=fp.numpy() if R else None,
        final_state=x.numpy(),
        numerical_failure=numerical.numpy(),
        nominal_fallbacks=nominal_fb.numpy(),
    )


def nominal_policy(system: System, controller: str = "nominal") -> Policy:
    """``zero`` or the system's ``nominal`` controller as a policy (outputs clipped to U)."""
    from .controllers import make_nominal

    if controller not in ("zero", "nominal"):
        raise ConfigError(f"controller: got {controller!r}, expected 'zero' or 'nominal'")
    if controller == "zero":
        return make_nominal(system, "zero")
    if system.nominal is None:
        raise ConfigError(
            f"controller: system {system.name} has no nominal controller; use 'zero' or give one"
        )
    from ._checks import last_fallback

    ctrl = make_nominal(system, "system")
    return lambda x: Action(u=system.dynamics.inputs.clip(ctrl(x)), nominal_fallback=last_fallback(ctrl))
