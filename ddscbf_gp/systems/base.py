"""Control-affine SDEs ``dX = (f(X) + g(X) u) dt + b(X) dW`` with the diffusion b hidden.

The type structure enforces the oracle rule of DESIGN.md: the known part of a system
(:class:`ControlAffineDynamics`: f, g, X, U) and the barrier are public; the diffusion b — and, for a
plant whose drift the model gets wrong, the true drift ``f_true`` — live only in a :class:`DiffusionOracle`.
The simulated plant is ``dX = (f_true + g u) dt + b dW``; the model the filters use has ``f``. Learning code receives an :class:`EulerMaruyamaSampler`
(``System.sampler()``), which can draw transitions but exposes no b. ``System.oracle`` is read only
by the SCBF baseline, ``verification/`` and the named evaluation points listed in
``docs/concepts/oracle-rule.md``; ``tests/test_oracle_rule.py`` enforces the list.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .._checks import as_state, check_shape
from ..barriers import Barrier
from ..box import Box
from ..errors import ConfigError, DomainError, ShapeError
from ..sde import em_step
from ..single_state import SingleState, check_single_state

TensorFn = Callable[[torch.Tensor], torch.Tensor]

#: Points of the design of C over which every margin takes its sup (``System.margin_grid``): a tensor grid of
#: about this many points of X kept where h >= 0 for n <= 3 (63² = 3 969 cells for n = 2), a Sobol sample of
#: C beyond. ``ddscbf-gp fit``, ``ddscbf-gp run``, the experiments and ``ddscbf_gp.learn`` all use it.
MARGIN_GRID_POINTS = 4000


def _probe(fn: TensorFn, x: torch.Tensor, expected: tuple, what: str) -> None:
    """Call a user function on a dummy batch and check its output shape and finiteness."""
    if fn is None:
        raise ConfigError(f"{what}: missing; every system needs it")
    try:
        out = fn(x)
    except Exception as exc:  # noqa: BLE001 - re-raised with context
        raise ConfigError(
            f"{what}: raised {type(exc).__name__}: {exc} on a dummy batch of shape {tuple(x.shape)}"
        ) from exc
    if not isinstance(out, torch.Tensor):
        raise ConfigError(
            f"{what}: returned {type(out).__name__}, expected a torch.Tensor of shape {expected}"
        )
    exp = tuple(x.shape[0] if e == "B" else e for e in expected)
    if tuple(out.shape) != exp:
        raise ShapeError(
            f"{what}: got shape {tuple(out.shape)}, expected {exp} for a batch x of shape {tuple(x.shape)}"
        )
    if not torch.isfinite(out).all():
        raise ConfigError(
            f"{what}: returned non-finite values on a dummy batch of X; it must be finite on the state box"
        )


@dataclass(frozen=True, kw_only=True)
class ControlAffineDynamics:
    """The known part of the SDE: drift ``f (B, n)``, input matrix ``g (B, n, p)``, state box X, input box U."""

    f: TensorFn
    g: TensorFn
    domain: Box
    inputs: Box
    d: int

    @property
    def n(self) -> int:
        return self.domain.dim

    @property
    def p(self) -> int:
        return self.inputs.dim

    def validate(self, probe: torch.Tensor) -> None:
        _probe(self.f, probe, ("B", self.n), "f")
        _probe(self.g, probe, ("B", self.n, self.p), "g")

    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``F = f(x) + g(x) u``: ``(B, n)`` from ``x (B, n)``, ``u (B, p)``."""
        check_shape(u, (x.shape[0], self.p), "u")
        return self.f(x) + torch.einsum("bnp,bp->bn", self.g(x), u)


class DiffusionOracle:
    """The true diffusion ``b (B, n, d)`` and the true drift error ``f_true − f (B, n)``. Only the oracle
    baselines, verification/ and the named evaluation points (``docs/concepts/oracle-rule.md``) may use it."""

    def __init__(self, b: TensorFn, *, n: int, d: int, drift_error: TensorFn | None = None) -> None:
        self._b = b
        self._drift_error = drift_error
        self.n, self.d = n, d

    def b(self, x: torch.Tensor) -> torch.Tensor:
        """``b(x)``: ``(B, n, d)``."""
        return self._b(x)

    @property
    def has_drift_error(self) -> bool:
        """Whether the plant's drift differs from the model's f (``make_system(f_true=...)``)."""
        return self._drift_error is not None

    def drift_error(self, x: torch.Tensor) -> torch.Tensor:
        """``f_true(x) − f(x)``: ``(B, n)`` (zeros when the model's f is the plant's)."""
        if self._drift_error is None:
            return torch.zeros_like(x)
        return self._drift_error(x)

    def drift_effect(self, x: torch.Tensor, barrier: Barrier) -> torch.Tensor:
        """``∇h·(f_true − f)``: the model error of ``L_f h``, ``(B,)``."""
        if self._drift_error is None:
            return torch.zeros(x.shape[0], dtype=x.dtype)
        return (barrier.gradient(x) * self._drift_error(x)).sum(-1)

    def delta(self, x: torch.Tensor, barrier: Barrier) -> torch.Tensor:
        """The true ``Δ(x) = ½ tr(b bᵀ ∇²h)``: ``(B,)``."""
        bx = self._b(x)
        return 0.5 * torch.einsum("bnd,bnm,bmd->b", bx, barrier.hessian(x), bx)


class EulerMaruyamaSampler:
    """One-step Euler–Maruyama transitions of the full SDE. Holds b privately; exposes none of it."""

    def __init__(self, dynamics: ControlAffineDynamics, oracle: DiffusionOracle) -> None:
        self.dynamics = dynamics
        self.__oracle = oracle  # name-mangled: not part of the sampler's interface

    @property
    def noise_dim(self) -> int:
        return self.dynamics.d

    def _plant_drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        F = self.dynamics.drift(x, u)
        if self.__oracle.has_drift_error:
            F = F + self.__oracle.drift_error(x)
        return F

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float, xi: torch.Tensor) -> torch.Tensor:
        """``x' = x + (f_true + g u) dt + b √dt ξ`` for ``x (B, n)``, ``u (B, p)``, ``xi (B, d)``."""
        return em_step(x, self._plant_drift(x, u), self.__oracle.b(x), dt, xi)

    def step_draws(self, x: torch.Tensor, u: torch.Tensor, dt: float, xi: torch.Tensor) -> torch.Tensor:
        """``n`` one-step draws from each of B states: ``x (B, n_x)``, ``xi (B, m, d)`` → ``(B, m, n_x)``.

        The drift and b are evaluated once per state and broadcast over the m draws.
        """
        return self.step_draws_innovations(x, u, dt, xi)[0]

    def step_draws_innovations(
        self, x: torch.Tensor, u: torch.Tensor, dt: float, xi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`step_draws`, also returning the innovations ``e = x' − x − F dt (B, m, n)``.

        ``F = f + g u`` is the *model's* drift, so ``e`` is a function of the observed transition and the
        known model, and returning it reveals nothing beyond ``x'``; it saves the estimators a full pass over
        the draws. With a drift error ``e`` has the mean ``(f_true − f) dt``.
        """
        F = self.dynamics.drift(x, u)
        e = torch.einsum("bnd,bmd->bmn", self.__oracle.b(x), xi).mul_(math.sqrt(dt))
        if self.__oracle.has_drift_error:
            e = e + (self.__oracle.drift_error(x) * dt).unsqueeze(1)
        return e + (x + F * dt).unsqueeze(1), e


@dataclass(frozen=True, kw_only=True)
class System:
    """A named benchmark: known dynamics, a barrier, the hidden diffusion and a nominal controller.

    ``oracle`` is ``None`` for a system known only through recorded transitions.
    """

    name: str
    dynamics: ControlAffineDynamics
    barrier: Barrier
    oracle: DiffusionOracle | None
    nominal: TensorFn | None = None
    description: str = ""
    params: dict = field(default_factory=dict)
    #: How to load this system again (``load_system(load_spec, noise_scale=load_noise_scale)``); set by
    #: :func:`~ddscbf_gp.systems.load_system`, ``None`` for a system built in code.
    load_spec: str | None = None
    load_noise_scale: float | None = None
    #: the barriers of a multi-barrier system (``barrier`` is then their composite ``min_j h_j``); empty
    #: for a single-barrier system. See :mod:`ddscbf_gp.barriers`.
    barriers: tuple = ()
    #: optional float versions of f, g, h, ∇h at one state for the control-loop hot path
    #: (:class:`~ddscbf_gp.single_state.SingleState`, checked against the torch functions when built)
    single_state: SingleState | None = None

    def __repr__(self) -> str:
        oracle = "oracle" if self.oracle is not None else "no oracle"
        spec = f", spec={self.load_spec!r}" if self.load_spec else ""
        return f"System(name={self.name!r}, n={self.n}, p={self.p}, d={self.d}, {oracle}{spec})"

    @property
    def n(self) -> int:
        return self.dynamics.n

    @property
    def p(self) -> int:
        return self.dynamics.p

    @property
    def d(self) -> int:
        return self.dynamics.d

    def sampler(self) -> EulerMaruyamaSampler:
        """The transition sampler that data collection uses (no access to b)."""
        if self.oracle is None:
            raise ConfigError(
                f"system {self.name}: no simulator (oracle) available; load recorded transitions instead"
            )
        return EulerMaruyamaSampler(self.dynamics, self.oracle)

    def check_states(self, x, name: str = "x") -> torch.Tensor:
        """Validate ``x (B, n)``: finite and inside the state box X."""
        x = as_state(x, self.n, name)
        inside = self.dynamics.domain.contains(x, tol=1e-12)
        if not inside.all():
            raise DomainError(
                f"{name}: {int((~inside).sum())} states lie outside the state box X={self.dynamics.domain.to_dict()}; "
                "clip them or enlarge the system's domain"
            )
        return x

    def margin_grid(self, seed: int = 0) -> torch.Tensor:
        """``(G, n)`` points of C over which a margin takes its sup: ``barrier.dense_points(MARGIN_GRID_POINTS)``.

        The one place the margin grid is chosen (a tensor grid for n <= 3, a Sobol sample seeded by ``seed``
        beyond); every caller (CLI ``fit`` and ``run``, the experiments, :func:`ddscbf_gp.learn`) uses it.
        """
        return self.barrier.dense_points(MARGIN_GRID_POINTS, seed=seed)

    def spec(self) -> dict:
        """JSON-serialisable description (no callables)."""
        return {
            "name": self.name,
            "n": self.n,
            "p": self.p,
            "d": self.d,
            "domain": self.dynamics.domain.to_dict(),
            "inputs": self.dynamics.inputs.to_dict(),
            "params": dict(self.params),
            "has_oracle": self.oracle is not None,
            **({"spec": self.load_spec} if self.load_spec else {}),
            **({"noise_scale": self.load_noise_scale} if self.load_noise_scale is not None else {}),
        }


def make_system(
    *,
    name: str,
    f: TensorFn,
    g: TensorFn,
    h: TensorFn | None = None,
    domain: Box | tuple,
    inputs: Box | tuple,
    b: TensorFn | None = None,
    noise_dim: int | None = None,
    f_true: TensorFn | None = None,
    nominal: TensorFn | None = None,
    h_grad: TensorFn | None = None,
    h_hessian: TensorFn | None = None,
    sup_h: float | None = None,
    description: str = "",
    params: dict | None = None,
    barriers: list | tuple | None = None,
    single_state: SingleState | None = None,
) -> System:
    """Build and validate a :class:`System` from plain batched torch callables.

    ``f: (B, n) -> (B, n)``, ``g: (B, n) -> (B, n, p)``, ``b: (B, n) -> (B, n, d)``,
    ``h: (B, n) -> (B,)``, ``nominal: (B, n) -> (B, p)``. ``domain``/``inputs`` are boxes
    (a :class:`Box` or a ``(low, high)`` pair). Every callable is probed on a dummy batch of X;
    a wrong shape, a non-finite output or a missing piece raises an error naming the function.

    ``barriers``: instead of ``h``, several :class:`~ddscbf_gp.barriers.Barrier` (safe where every
    ``h_j >= 0``); each is probed like ``h`` and ``System.barrier`` becomes their composite ``min_j h_j``.

    ``f_true``: the plant's drift when the model's ``f`` is wrong (``(B, n) -> (B, n)``): the simulator steps
    ``f_true``, every filter uses ``f``, and ``f_true`` is hidden with b in the oracle (absent: ``f_true = f``).
    It needs ``b`` (a simulator); a system known only from recorded data has no ``f_true``.

    ``single_state``: optional float versions of f, g, h, ∇h at one state (:class:`SingleState`), used by
    :class:`~ddscbf_gp.Shield` for single states; they are checked against the torch functions here.
    """
    domain = domain if isinstance(domain, Box) else Box(low=domain[0], high=domain[1])
    inputs = inputs if isinstance(inputs, Box) else Box(low=inputs[0], high=inputs[1])
    probe = domain.uniform(16, torch.Generator().manual_seed(0))
    if b is None and noise_dim is None:
        raise ConfigError(
            "b: missing; give the diffusion b (for a simulator) or noise_dim (recorded data only)"
        )
    if b is not None:
        try:
            bout = b(probe)
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(
                f"b: raised {type(exc).__name__}: {exc} on a dummy batch of shape {tuple(probe.shape)}"
            ) from exc
        if not isinstance(bout, torch.Tensor) or bout.ndim != 3 or bout.shape[:2] != (16, domain.dim):
            got = tuple(bout.shape) if isinstance(bout, torch.Tensor) else type(bout).__name__
            raise ShapeError(
                f"b: got shape {got}, expected (B, {domain.dim}, d) for a batch x of shape {tuple(probe.shape)}"
            )
        d = int(bout.shape[2])
        if noise_dim is not None and noise_dim != d:
            raise ShapeError(f"b: returns d={d} noise channels but noise_dim={noise_dim}")
        _probe(b, probe, ("B", domain.dim, d), "b")
    else:
        d = int(noise_dim)
    dyn = ControlAffineDynamics(f=f, g=g, domain=domain, inputs=inputs, d=d)
    dyn.validate(probe)
    if nominal is not None:
        _probe(nominal, probe, ("B", inputs.dim), "nominal")
    specs = _barrier_specs(barriers, h, (h_grad, h_hessian, sup_h), probe, domain)
    if specs:
        from ..barriers import composite_barrier

        barrier = composite_barrier(specs, domain, name=f"{name}.min")
    else:
        _probe(h, probe, ("B",), "h")
        barrier = Barrier(h, domain=domain, grad=h_grad, hessian=h_hessian, sup_value=sup_h, name=f"{name}.h")
    if not (barrier.value(domain.grid(max(3, int(round(4096 ** (1 / domain.dim)))))) >= 0).any():
        raise ConfigError(
            f"h: no point of a grid of X has h >= 0; the safe set C of system {name} looks empty"
        )
    if single_state is not None:
        if specs:
            raise ConfigError(
                "single_state: not supported with barriers=[...]; give it for a single-h system or leave it out"
            )
        check_single_state(single_state, dyn, barrier, name=name)
    drift_error = None
    if f_true is not None:
        if b is None:
            raise ConfigError(
                "f_true: the plant's drift needs a simulator; give b as well, or leave f_true out for recorded data"
            )
        _probe(f_true, probe, ("B", domain.dim), "f_true")

        def drift_error(x, _ft=f_true, _f=f):
            return _ft(x) - _f(x)

    oracle = DiffusionOracle(b, n=domain.dim, d=d, drift_error=drift_error) if b is not None else None
    return System(
        name=name,
        dynamics=dyn,
        barrier=barrier,
        oracle=oracle,
        nominal=nominal,
        description=description,
        params=dict(params or {}),
        barriers=specs,
        single_state=single_state,
    )


def _barrier_specs(barriers, h, single_extras, probe: torch.Tensor, domain) -> tuple:
    """Validate ``barriers`` (or ``()`` for the single-``h`` path); probe every h_j and analytic derivative;
    the barriers bound to the state box ``domain``."""
    n = domain.dim
    if barriers is None:
        return ()
    from ..barriers import Barrier

    if h is not None or any(e is not None for e in single_extras):
        raise ConfigError(
            "barriers: give either h (with h_grad, h_hessian, sup_h) or barriers=[...], not both"
        )
    specs = tuple(barriers)
    if not specs:
        raise ConfigError("barriers: got an empty list; give at least one Barrier or use h=")
    for j, spec in enumerate(specs):
        if not isinstance(spec, Barrier):
            raise ConfigError(
                f"barriers[{j}]: got {type(spec).__name__}, expected a ddscbf_gp.barriers.Barrier"
            )
        _probe(spec.h, probe, ("B",), f"barrier {spec.name} h")
        if spec.analytic_grad is not None:
            _probe(spec.analytic_grad, probe, ("B", n), f"barrier {spec.name} grad")
        if spec.analytic_hessian is not None:
            _probe(spec.analytic_hessian, probe, ("B", n, n), f"barrier {spec.name} hessian")
    return tuple(spec.on(domain) for spec in specs)
