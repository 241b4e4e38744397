"""The public loop API: ``shield = Shield(system, learned=...)``, then ``u = shield(x, u_nom)`` in your own loop.

``Shield`` solves, per state, the filter QP of :mod:`ddscbf_gp.filters`

    min ½‖u − u_nom‖²_R   s.t.   L_f h + L_g h u + Δ̂(x) − m(x) ≥ −α h(x)   (relaxed; strict: ≥ ε),   u ∈ U,

with Δ̂ = m = 0 without a learned Δ (the deterministic CBF) and Δ̂, m from a :class:`~ddscbf_gp.LearnedDelta`
otherwise (DDSCBF-GP with a GP). ``u_nom`` is clipped to U first. A QP that is not solved never applies
``u_nom``: the most-safe input in U is returned and ``fallback`` is set.

Inputs ``x (n,)`` / ``u_nom (p,)`` or ``x (B, n)`` / ``u_nom (B, p)``, torch tensors or numpy arrays; the
output has the layout and type of ``x``. Computation is float64.

The single-state path (B = 1) is a hot path for control loops: the system's f, g, h, ∇h are called once on
a ``(1, n)`` tensor, the exact GP posterior is evaluated from precomputed numpy factors (``α = K̃⁻¹(y − c)``
and ``L⁻¹``) and the one-constraint, one-input QP is solved in closed form in float arithmetic. It gives the
batched path's outputs to rounding (a test compares them on many random states); batches (B > 1), several
inputs (p > 1), ``qp="piqp"`` and learners other than the exact GP take the batched path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import as_inputs_like, as_state_or_batch
from .controllers import zero
from .errors import ConfigError
from .filters import FilterConfig, SafetyFilter, learned_delta, zero_delta
from .learned import LearnedDelta, _parts
from .qp import QPStatus
from .systems.base import System

__all__ = ["Shield", "ShieldOutput"]

_SOLVED, _INFEASIBLE = QPStatus.SOLVED.value, QPStatus.INFEASIBLE.value


@dataclass(frozen=True)
class ShieldOutput:
    """The filter's answer, in the layout and type of ``x``.

    For one state ``x (n,)``: ``u (p,)`` and Python scalars; for ``x (B, n)``: ``u (B, p)`` and ``(B,)`` arrays.

    Attributes:
        u: the applied input (the QP solution, or the most-safe input where ``fallback``).
        status: ``"solved"``, ``"infeasible"`` or ``"failed"`` (a tuple of them for a batch).
        constraint: the constraint value ``a + cᵀu`` at the applied ``u`` (``≥ 0`` when satisfied).
        margin: m(x) (0 without a learned Δ). delta: Δ̂(x). h: h(x).
        fallback: the QP was not solved and the most-safe input was applied.
    """

    u: object
    status: object
    constraint: object
    margin: object
    delta: object
    h: object
    fallback: object


class _FastGP:
    """The exact GP posterior at one state from precomputed numpy factors (no torch, no autograd).

    The same arithmetic as :meth:`GPModel.predict` (differences per input dimension, no ‖a‖² + ‖b‖² − 2ab
    expansion); ``alpha`` and ``L⁻¹`` are stacked so one matrix-vector product gives the mean and ``L⁻¹k``.
    """

    def __init__(self, model) -> None:
        fac = model.posterior_factors()
        self.kernel = fac["kernel"]
        ls = fac["lengthscale"]
        self.x_low = fac["x_low"].tolist()
        self.x_width = fac["x_width"].tolist()
        self.ls = ls.tolist()
        self.Zs = [
            np.ascontiguousarray(row) for row in (fac["Z"] / ls).T.numpy()
        ]  # one (N,) row per dimension
        L = fac["L"]
        Linv = torch.linalg.solve_triangular(L, torch.eye(L.shape[0], dtype=L.dtype), upper=False)
        self.W = np.ascontiguousarray(torch.cat([fac["alpha"][None], Linv]).numpy())  # (N + 1, N)
        self.alpha = np.ascontiguousarray(fac["alpha"].numpy())
        self.outputscale, self.constant = float(fac["outputscale"]), float(fac["constant"])
        self.y_offset, self.y_scale = float(fac["y_offset"]), float(fac["y_scale"])
        self._q2 = np.empty(L.shape[0])
        self._d = np.empty(L.shape[0])

    def __call__(self, x: np.ndarray, need_sd: bool) -> tuple[float, float]:
        q2, d = self._q2, self._d
        for i, (xi, lo, w, ls, Zi) in enumerate(
            zip(x.tolist(), self.x_low, self.x_width, self.ls, self.Zs, strict=True)
        ):
            np.subtract((xi - lo) / w / ls, Zi, out=d if i else q2)
            if i:
                np.multiply(d, d, out=d)
                q2 += d
            else:
                np.multiply(q2, q2, out=q2)
        if self.kernel == "rbf":
            np.multiply(q2, -0.5, out=q2)
            k = np.exp(q2, out=q2)
            k *= self.outputscale
        else:  # matern52
            q = np.sqrt(np.maximum(q2, 1e-300))
            k = (1.0 + math.sqrt(5.0) * q + (5.0 / 3.0) * q2) * np.exp(q * -math.sqrt(5.0)) * self.outputscale
        if not need_sd:
            return self.y_offset + self.y_scale * (self.constant + float(self.alpha @ k)), 0.0
        r = self.W @ k
        v = r[1:]
        var = self.outputscale - float(v @ v)
        mean = self.y_offset + self.y_scale * (self.constant + float(r[0]))
        return mean, self.y_scale * math.sqrt(var if var > 0.0 else 0.0)


class Shield:
    """A safety filter for your own control loop.

    Args:
        system: a :class:`System`, or a ``(ControlAffineDynamics, Barrier)`` pair.
        learned: a :class:`LearnedDelta` fitted for this system (its fingerprint is checked), or ``None``
            for the deterministic CBF (Δ̂ = 0, m = 0).
        alpha: class-K gain of the relaxed condition ``≥ −α h``; mode: ``"relaxed"`` or ``"strict"`` (``≥ ε``);
        epsilon: ε of the strict condition; qp: ``"exact"`` (closed form) or ``"piqp"``;
        margin_scope: ``"pointwise"`` m(x) or ``"global"`` (its sup over C); R: ``(p, p)`` weight (identity).

    Call ``shield(x, u_nom) -> u`` or ``shield.filter(x, u_nom) -> ShieldOutput``.
    """

    def __init__(
        self,
        system,
        learned: LearnedDelta | None = None,
        *,
        alpha: float = 0.1,
        mode: str = "relaxed",
        epsilon: float = 0.0,
        qp: str = "exact",
        margin_scope: str = "pointwise",
        R=None,
    ) -> None:
        dyn, bar, _ = _parts(system)
        given = system
        if not isinstance(system, System):
            system = System(name="user", dynamics=dyn, barrier=bar, oracle=None)
        if qp not in ("exact", "piqp"):
            raise ConfigError(f"qp: got {qp!r}, expected 'exact' or 'piqp'")
        config = FilterConfig(mode=mode, alpha=alpha, epsilon=epsilon, qp=qp, margin_scope=margin_scope, R=R)
        if learned is None:
            fn, name = zero_delta, "cbf"
        elif isinstance(learned, LearnedDelta):
            learned.check_system(given)
            fn, name = (
                learned_delta(learned.model, learned.margin, scope=margin_scope),
                "ddscbf-" + ("nn" if learned.learner == "mlp" else "gp"),
            )
        else:
            raise ConfigError(
                f"learned: got {type(learned).__name__}, expected a ddscbf_gp.LearnedDelta (from ddscbf_gp.learn) or None"
            )
        self.system, self.learned, self.config, self.method = system, learned, config, name
        self.n, self.p = dyn.n, dyn.p
        self._filter = SafetyFilter(system, zero(dyn.p), fn, config, name=name)
        self._setup_fast_path()

    # -- set-up of the single-state path ---------------------------------------------------------
    def _setup_fast_path(self) -> None:
        cfg, dyn, bar = self.config, self.system.dynamics, self.system.barrier
        self._fast = cfg.qp == "exact" and self.p == 1
        self._lo, self._hi = dyn.inputs.low[0], dyn.inputs.high[0]
        self._f, self._g, self._h, self._grad = dyn.f, dyn.g, bar.value, bar.gradient
        self._relaxed = cfg.mode == "relaxed"
        self._alpha, self._eps = float(cfg.alpha), float(cfg.epsilon)
        self._gp, self._delta_fn = None, None
        self._offset, self._coef = 0.0, 0.0
        if self.learned is not None:
            from .learners.gp import GPModel

            m = self.learned.margin
            if cfg.margin_scope == "global":
                self._offset = float(m.global_value)
            else:
                self._offset, self._coef = float(m.offset), float(m.sd_coefficient)
            if isinstance(self.learned.model, GPModel):
                self._gp = _FastGP(self.learned.model)
            else:
                self._delta_fn = self._filter.delta_fn

    def _one(self, x1: torch.Tensor, xs: np.ndarray, u_nom: float) -> tuple:
        """The single-state QP in float arithmetic: ``(u, status, constraint, margin, delta, h, fallback)``.

        ``x1 (1, n)`` float64 tensor and ``xs (n,)`` the same state as a numpy view.
        """
        fx = self._f(x1).tolist()[0]
        gx = self._g(x1).tolist()[0]
        gr = self._grad(x1).tolist()[0]
        hx = self._h(x1).item()
        lf = 0.0
        lg = 0.0
        for gi, fi, row in zip(gr, fx, gx, strict=True):
            lf += gi * fi
            lg += gi * row[0]
        if self._gp is not None:
            delta, sd = self._gp(xs, self._coef != 0.0)
            margin = self._offset + self._coef * sd if self._coef != 0.0 else self._offset
        elif self._delta_fn is not None:
            dv, mv = self._delta_fn(x1)
            delta, margin = float(dv[0]), float(mv[0])
        else:
            delta = margin = 0.0
        a = (lf + delta - margin + self._alpha * hx) if self._relaxed else (lf + delta - margin - self._eps)
        lo, hi = self._lo, self._hi
        u0 = min(max(u_nom, lo), hi)  # the nominal input is clipped to U first
        if a + max(lg * lo, lg * hi) < 0:  # negative on the whole box: most-safe input
            u = hi if lg > 0 else (lo if lg < 0 else min(max(0.0, lo), hi))
            return u, _INFEASIBLE, a + lg * u, margin, delta, hx, True
        phi0 = a + lg * u0
        u = min(max(u0 - phi0 / lg, lo), hi) if phi0 < 0 else u0
        return u, _SOLVED, a + lg * u, margin, delta, hx, False

    def _single(self, x, u_nom):
        """``(x1 (1, n) tensor, xs (n,) numpy, u_nom float)`` for one float state and p = 1, else ``None``.

        Cheap checks for the hot path (numpy or torch ``(n,)`` / ``(1, n)`` float64 and a finite state); anything
        else returns ``None`` and goes through the general validation.
        """
        if type(x) is np.ndarray:
            if x.dtype != np.float64 or x.shape[-1:] != (self.n,) or x.ndim > 2 or x.size != self.n:
                return None
            xs = x.reshape(self.n)
            x1 = torch.from_numpy(xs).reshape(1, self.n)
        elif isinstance(x, torch.Tensor):
            if (
                x.dtype != torch.float64
                or x.numel() != self.n
                or x.ndim > 2
                or x.shape[-1] != self.n
                or x.requires_grad
            ):
                return None
            x1 = x.reshape(1, self.n)
            xs = x1.numpy()[0]
        else:
            return None
        if not math.isfinite(xs.sum()):
            return None
        if type(u_nom) is np.ndarray or isinstance(u_nom, torch.Tensor):
            if u_nom.shape != x.shape[:-1] + (1,):
                return None
            un = float(u_nom.reshape(()) if u_nom.ndim == 0 else u_nom.reshape(1)[0])
        else:
            return None
        if not math.isfinite(un):
            return None
        return x1, xs, un

    # -- the API -------------------------------------------------------------------------------
    def __call__(self, x, u_nom):
        """The filtered input ``u``: ``(p,)`` for ``x (n,)``, ``(B, p)`` for ``x (B, n)``, in the type of ``x``."""
        if self._fast:
            one = self._single(x, u_nom)
            if one is not None:
                u = self._one(*one)[0]
                if type(x) is np.ndarray:
                    return np.array([u]) if x.ndim == 1 else np.array([[u]])
                return torch.tensor([u] if x.ndim == 1 else [[u]], dtype=torch.float64)
        return self.filter(x, u_nom).u

    def filter(self, x, u_nom) -> ShieldOutput:
        """The filtered input with the QP status, constraint value, margin, Δ̂, h and the fallback flag."""
        xt, single = as_state_or_batch(x, self.n, "x")
        B = xt.shape[0]
        un = as_inputs_like(u_nom, B, self.p, single)
        if self._fast and B == 1:
            u, status, con, margin, delta, hx, fb = self._one(xt, xt.numpy()[0], float(un[0, 0]))
            u_t = torch.tensor([[u]], dtype=torch.float64)
            if single:
                return ShieldOutput(_out(u_t, x, True), status, con, margin, delta, hx, fb)
            vals = [_out(torch.tensor([v], dtype=torch.float64), x, False) for v in (con, margin, delta, hx)]
            return ShieldOutput(_out(u_t, x, False), (status,), *vals, _out(torch.tensor([fb]), x, False))
        res, t = self._filter.solve(xt, un)
        values = res.batch.values(res.u)[:, 0]
        status = tuple(s.value for s in res.statuses())
        if single:
            return ShieldOutput(
                _out(res.u, x, True),
                status[0],
                float(values[0]),
                float(t.margin[0]),
                float(t.delta[0]),
                float(t.h[0]),
                bool(res.fallback[0]),
            )
        return ShieldOutput(
            _out(res.u, x, False),
            status,
            *(_out(v, x, False) for v in (values, t.margin, t.delta, t.h)),
            _out(res.fallback, x, False),
        )

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Shield({self.method}, system={self.system.name}, alpha={c.alpha:g}, mode={c.mode}, qp={c.qp}"
            f"{'' if self.learned is None else ', margin=' + self.learned.margin.kind.value + ' ' + c.margin_scope})"
        )


def _out(t: torch.Tensor, x, single: bool):
    """``t (B, ...)`` in the type of ``x``, without the batch axis when ``single``."""
    if single:
        t = t[0]
    if isinstance(x, torch.Tensor):
        return t.to(x.dtype) if (x.is_floating_point() and t.is_floating_point()) else t
    return t.numpy()
