"""Gymnasium integration (the optional ``gym`` extra): a shield wrapper and a System as an environment.

- :class:`SafetyShield` — a ``gymnasium.Wrapper`` that replaces every action by the :class:`~ddscbf_gp.Shield`'s
  filtered input and reports ``info["shield"]`` (status, fallback, h, margin, Δ̂, constraint value, u_nom, u).
- :class:`SystemEnv` — a :class:`~ddscbf_gp.System` as a ``gymnasium.Env``: its SDE stepped by Euler–Maruyama
  through the system's sampler (``System.sampler()``, which holds b privately; the env never reads b),
  Brownian increments from the env's seeded ``np_random``. An episode ends (``terminated``) at the first
  step with ``h ≤ 0`` or a state outside X — the safe-set exit of the Monte-Carlo runs — and is truncated
  after ``horizon`` seconds. ``info["safe"]`` is ``True`` while the trajectory has stayed in C.

``import ddscbf_gp`` does not import this module (nor gymnasium).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "ddscbf_gp.gym needs gymnasium: pip install 'ddscbf-gp[gym]' (make setup installs it)"
    ) from exc

import numpy as np
import torch

from .errors import ConfigError
from .sde import check_dt
from .shield import Shield
from .systems.base import System

__all__ = ["SafetyShield", "SystemEnv"]


class SystemEnv(gymnasium.Env):
    """A :class:`System` as a Gymnasium environment (observation = the state x, action = the input u).

    Args:
        system: a system with a simulator (``System.sampler()``; recorded-data systems have none).
        dt: Euler–Maruyama step (s); horizon: episode length (s), then ``truncated``.
        h_min: initial states uniform in ``{h ≥ h_min} ∩ X`` (``reset(options={"x0": ...})`` sets one).
        control_cost: weight of ``|u|²`` in the reward ``−(|x|² + control_cost·|u|²)·dt`` (a regulation task).
        unsafe_penalty: added (negated) to the reward of the step that leaves C.

    Actions outside U are clipped to U. The observation space is X widened by its width on every side (a state
    may leave X on its last step; that observation is clipped to the space); X is ``system.dynamics.domain``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        system: System,
        *,
        dt: float = 0.01,
        horizon: float = 6.5,
        h_min: float = 0.1,
        control_cost: float = 0.01,
        unsafe_penalty: float = 10.0,
    ) -> None:
        if not isinstance(system, System):
            raise ConfigError(f"system: got {type(system).__name__}, expected a ddscbf_gp.System")
        self.system = system
        self._sampler = system.sampler()  # the only access to the SDE's noise; b stays hidden in it
        self.dt = check_dt(dt)
        if not horizon > 0:
            raise ConfigError(f"horizon: got {horizon!r}, expected a number of seconds > 0")
        self.max_steps = max(1, int(round(horizon / self.dt)))
        self.h_min, self.control_cost, self.unsafe_penalty = (
            float(h_min),
            float(control_cost),
            float(unsafe_penalty),
        )
        n, inputs = system.n, system.dynamics.inputs
        dom = system.dynamics.domain
        w = np.array(dom.widths)
        self._obs_lo, self._obs_hi = np.array(dom.low) - w, np.array(dom.high) + w
        self.observation_space = spaces.Box(self._obs_lo, self._obs_hi, shape=(n,), dtype=np.float64)
        self.action_space = spaces.Box(np.array(inputs.low), np.array(inputs.high), dtype=np.float64)
        self._lo, self._hi = np.array(inputs.low), np.array(inputs.high)
        self._x: torch.Tensor | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        x0 = None if options is None else options.get("x0")
        bar = self.system.barrier
        if x0 is None:
            gen = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**62)))
            x = bar.sample(1, gen, h_min=max(self.h_min, 1e-12))
        else:
            x = bar.check_in_safe_set(torch.as_tensor(np.asarray(x0, dtype=np.float64)).reshape(1, -1), "x0")
        self._x, self._t = x.clone(), 0
        h = float(bar.value(self._x)[0])
        return self._x[0].numpy().copy(), {"h": h, "safe": h > 0, "t": 0.0}

    def step(self, action):
        if self._x is None:
            raise ConfigError("step: call reset() before the first step")
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.system.p), self._lo, self._hi)
        xi = self.np_random.standard_normal(self.system.d)
        x = self._sampler.step(self._x, torch.from_numpy(u)[None], self.dt, torch.from_numpy(xi)[None])
        self._x, self._t = x, self._t + 1
        h = float(self.system.barrier.value(x)[0])
        finite = bool(torch.isfinite(x).all())
        safe = finite and h > 0 and bool(self.system.dynamics.domain.contains(x)[0])
        obs = np.clip(np.nan_to_num(x[0].numpy(), nan=0.0), self._obs_lo, self._obs_hi)
        reward = -(float(obs @ obs) + self.control_cost * float(u @ u)) * self.dt - (
            0.0 if safe else self.unsafe_penalty
        )
        terminated = not safe
        truncated = (not terminated) and self._t >= self.max_steps
        return obs, reward, terminated, truncated, {"h": h, "safe": safe, "t": self._t * self.dt}


class SafetyShield(gymnasium.Wrapper):
    """Replace every action of ``env`` by the input ``shield`` lets through.

    Args:
        env: any Gymnasium env whose actions are the system's inputs u (after ``nominal``).
        shield: a :class:`~ddscbf_gp.Shield` for the env's system.
        state_fn: observation → state ``x (n,)`` (default: the observation is the state), e.g.
            ``lambda obs: env.unwrapped.state`` for an env whose observation is not the state.
        nominal: ``(action, x) → u_nom (p,)``: maps the agent's action to the nominal input (default: the action
            itself), e.g. to rescale a normalised action or to add a baseline controller.

    ``info["shield"]``: ``status`` (``"solved"`` / ``"infeasible"``), ``fallback`` (the most-safe input was
    applied), ``h`` and ``margin`` and ``delta`` at the state the action was filtered at, ``constraint`` (its
    value at the applied input), ``u_nom``, ``u`` and ``modified`` (u differs from u_nom clipped to U).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        shield: Shield,
        *,
        state_fn: Callable[[Any], Any] | None = None,
        nominal: Callable[[Any, np.ndarray], Any] | None = None,
    ) -> None:
        super().__init__(env)
        if not isinstance(shield, Shield):
            raise ConfigError(f"shield: got {type(shield).__name__}, expected a ddscbf_gp.Shield")
        self.shield = shield
        self.state_fn = state_fn
        self.nominal = nominal
        inputs = shield.system.dynamics.inputs
        self._lo, self._hi = np.array(inputs.low), np.array(inputs.high)
        self._obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise ConfigError("step: call reset() before the first step")
        x = np.asarray(self._obs if self.state_fn is None else self.state_fn(self._obs), dtype=np.float64)
        u_nom = np.asarray(action if self.nominal is None else self.nominal(action, x), dtype=np.float64)
        out = self.shield.filter(x, u_nom)
        u = np.asarray(out.u, dtype=getattr(self.env.action_space, "dtype", np.float64))
        obs, reward, terminated, truncated, info = self.env.step(u)
        self._obs = obs
        info = dict(info)
        info["shield"] = {
            "status": out.status,
            "fallback": out.fallback,
            "h": out.h,
            "margin": out.margin,
            "delta": out.delta,
            "constraint": out.constraint,
            "u_nom": u_nom,
            "u": out.u,
            "modified": bool(np.any(np.abs(out.u - np.clip(u_nom, self._lo, self._hi)) > 1e-12)),
        }
        return obs, reward, terminated, truncated, info
