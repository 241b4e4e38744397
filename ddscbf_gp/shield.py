"""The public loop API: ``shield = Shield(system, learned=...)``, then ``u = shield(x, u_nom)`` in your own loop.

``Shield`` solves, per state, the filter QP of :mod:`ddscbf_gp.filters`

    min ½‖u − u_nom‖²_R   s.t.   L_f h + L_g h u + Δ̂(x) − m(x) ≥ −α h(x)   (relaxed; strict: ≥ ε),   u ∈ U,

with Δ̂ = m = 0 without a learned Δ (the deterministic CBF) and Δ̂, m from a :class:`~ddscbf_gp.LearnedDelta`
otherwise (DDSCBF-GP with a GP). ``u_nom`` is clipped to U first. A QP that is not solved never applies
``u_nom``: the most-safe input in U is returned and ``fallback`` is set.

Inputs ``x (n,)`` / ``u_nom (p,)`` or ``x (B, n)`` / ``u_nom (B, p)``, torch tensors or numpy arrays; the
output has the layout and type of ``x``. Computation is float64.

The single-state path (B = 1) is a hot path for control loops: the system's f, g, h, ∇h are called once on
a ``(1, n)`` tensor — or, where the system gives them (:class:`~ddscbf_gp.single_state.SingleState`, checked
against the torch functions), as plain float functions of the state, which saves their torch dispatch — the exact GP posterior is evaluated from precomputed numpy factors (``α = K̃⁻¹(y − c)``
and ``L⁻¹``) and the one-constraint QP is solved in closed form in float arithmetic (any p, diagonal R). It gives the
batched path's outputs to rounding (a test compares them on many random states); batches (B > 1) and
``qp="piqp"`` take the batched path; learners other than the exact GP give Δ̂ through their torch ``predict``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ._checks import as_inputs_like, as_state_or_batch
from .errors import ConfigError
from .filters import (
    DeltaFn,
    FilterConfig,
    SafetyFilter,
    cbf_terms,
    degree_problems,
    learned_delta,
    zero_delta,
)
from .learned import Learned, _parts
from .margins import Margin
from .qp import ENUM_MAX_INPUTS, ENUM_MAX_ROWS, QPStatus
from .single_state import SingleState, check_single_state
from .systems.base import System

__all__ = ["Shield", "ShieldOutput"]

#: A degree-1 barrier whose L_g h vanishes on more than this share of C (an open set, not the isolated zeros
#: of a smooth barrier) is refused: the one-constraint filter cannot act there. E.g. the composite min_j h_j
#: of position obstacles and speed limits, where a position barrier is the minimum.
DEGREE_SHARE = 0.01

_SOLVED, _INFEASIBLE = QPStatus.SOLVED.value, QPStatus.INFEASIBLE.value
_STATUS_NAMES = {s.code: s.value for s in QPStatus}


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
        barriers: for a system with several barriers (or one of degree 2), their names; ``constraint``,
            ``margin``, ``delta`` and ``h`` then have a last axis of that length, ``(m,)`` or ``(B, m)``, with
            Δ̂ and m those of Aψ for a degree-2 barrier. Empty for the single-barrier filter.
    """

    u: object
    status: object
    constraint: object
    margin: object
    delta: object
    h: object
    fallback: object
    barriers: tuple = ()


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
        # explicit basis (R&W eq. 2.41, ExactPosterior): mean + φᵀw, variance + ‖LM⁻¹(φ − Bᵀv)‖², v = L⁻¹k
        self.basis = fac.get("basis")
        if self.basis is not None:
            self.degree = int(self.basis[0])
            self.w = np.ascontiguousarray(fac["basis_weights"].numpy())
            self.BT = np.ascontiguousarray(fac["B"].T.numpy())  # (p, N)
            LM = fac["LM"]
            self.LMinv = np.ascontiguousarray(
                torch.linalg.solve_triangular(LM, torch.eye(LM.shape[0], dtype=LM.dtype), upper=False).numpy()
            )

    def _phi(self, x: list[float]) -> np.ndarray:
        """``kernels.basis_features`` at one state in float arithmetic (the same feature order; a tensor call
        would cost more than the whole B = 1 budget). Checked against it in ``tests/learners/test_basis.py``."""
        c = [(xi - lo) / w - 0.5 for xi, lo, w in zip(x, self.x_low, self.x_width, strict=True)]
        cols = [1.0]
        if self.degree >= 1:
            cols += c
        if self.degree >= 2:
            cols += [c[i] * c[j] for i in range(len(c)) for j in range(i, len(c))]
        return np.asarray(cols)

    def __call__(self, x: list[float], need_sd: bool) -> tuple[float, float]:
        q2, d = self._q2, self._d
        for i, (xi, lo, w, ls, Zi) in enumerate(
            zip(x, self.x_low, self.x_width, self.ls, self.Zs, strict=True)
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
        phi = self._phi(x) if self.basis is not None else None
        extra = 0.0 if phi is None else float(phi @ self.w)
        if not need_sd:
            return self.y_offset + self.y_scale * (self.constant + float(self.alpha @ k) + extra), 0.0
        r = self.W @ k
        v = r[1:]
        var = self.outputscale - float(v @ v)
        if phi is not None:
            q = self.LMinv @ (phi - self.BT @ v)
            var += float(q @ q)
        mean = self.y_offset + self.y_scale * (self.constant + float(r[0]) + extra)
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
        single_state: float versions of f, g, h, ∇h for single states (default: the system's own
            ``single_state``, if any); checked against the torch functions here.

    Call ``shield(x, u_nom) -> u`` or ``shield.filter(x, u_nom) -> ShieldOutput``.
    """

    def __init__(
        self,
        system,
        learned: Learned | None = None,
        *,
        alpha: float = 0.1,
        mode: str = "relaxed",
        epsilon: float = 0.0,
        qp: str | None = None,
        margin_scope: str = "pointwise",
        R=None,
        single_state: SingleState | None = None,
        elastic: bool = False,
    ) -> None:
        dyn, bar, _ = _parts(system)
        given = system
        if single_state is not None:
            check_single_state(
                single_state, dyn, bar, name=getattr(system, "name", "the (dynamics, barrier) pair")
            )
        if not isinstance(system, System):
            system = System(name="user", dynamics=dyn, barrier=bar, oracle=None, single_state=single_state)
        elif single_state is None:
            single_state = system.single_state
        if learned is not None and not isinstance(learned, Learned):
            raise ConfigError(
                f"learned: got {type(learned).__name__}, expected a ddscbf_gp.Learned (from ddscbf_gp.learn) or None"
            )
        self.system, self.learned = system, learned
        self.n, self.p = dyn.n, dyn.p
        self._several = False
        specs = tuple(system.barriers)
        if len(specs) > 1 or any(sp.degree == 2 for sp in specs):
            self._init_several(specs, alpha, mode, epsilon, qp, margin_scope, R, elastic)
            return
        if elastic:
            raise ConfigError("elastic: the slack QP is for several barriers; this system has one barrier")
        qp = qp or "exact"
        if qp not in ("exact", "piqp"):
            raise ConfigError(f"qp: got {qp!r}, expected 'exact' or 'piqp' for one barrier")
        spec = specs[0] if specs else bar  # the single h is a Barrier of degree 1 already
        problems = degree_problems(system, [spec], share=DEGREE_SHARE)
        if problems:
            raise ConfigError(problems[0] + " and give the system barriers=[...] (ddscbf_gp.barriers)")
        config = FilterConfig(mode=mode, alpha=alpha, epsilon=epsilon, qp=qp, margin_scope=margin_scope, R=R)
        fn: DeltaFn
        self._model = self._margin = None
        self._drift = None
        if learned is None:
            fn, name = zero_delta, "cbf"
        else:
            self._model, self._margin = learned.delta_model(given)
            drift = getattr(learned, "drift", None)
            self._drift = drift  # a drift with dropped rows only still pays their bounds
            fn = learned_delta(
                self._model, self._margin, scope=margin_scope, drift=self._drift, barrier=system.barrier
            )
            name = "ddscbf-" + ("nn" if learned.learner == "mlp" else "gp")
        self.config, self.method = config, name
        # u_nom comes with each call; the degree was checked above
        self._filter = SafetyFilter(system, _no_nominal, fn, config, name=name, check_degree=False)
        self._setup_fast_path(single_state)

    def _init_several(self, specs, alpha, mode, epsilon, qp, margin_scope, R, elastic) -> None:
        """The m-constraint :class:`~ddscbf_gp.filters.SafetyFilter` for ``specs``."""
        system, learned = self.system, self.learned
        problems = degree_problems(system, specs, share=DEGREE_SHARE)
        if problems:
            raise ConfigError(problems[0])
        if mode != "relaxed":
            raise ConfigError(
                f"mode: got {mode!r}; with {len(specs)} barriers (or degree 2) the filter enforces the relaxed "
                "form Ah ≥ −αh, use mode='relaxed'"
            )
        if learned is None:
            terms, name = [cbf_terms(sp) for sp in specs], "cbf"
        else:
            terms, name = learned.barrier_terms(system, scope=margin_scope), "ddscbf-gp"
        if qp is None:  # the exact batched enumeration where it applies, PIQP beyond
            qp = "enum" if self.p <= ENUM_MAX_INPUTS and len(specs) + 2 * self.p <= ENUM_MAX_ROWS else "piqp"
        if qp not in ("enum", "piqp"):
            raise ConfigError(f"qp: got {qp!r}, expected 'enum' or 'piqp' for {len(specs)} barriers")
        config = FilterConfig(
            mode=mode,
            alpha=alpha,
            epsilon=epsilon,
            qp=qp,
            margin_scope=margin_scope,
            R=R,
            slack="elastic" if elastic else "none",
        )
        self.config, self.method = config, name
        self._several = True
        self._filter = SafetyFilter(
            system, _no_nominal, terms, config, name=name, barriers=specs, check_degree=False
        )
        self._fast = False
        self._names = tuple(sp.name for sp in specs)

    def _filter_several(self, x, u_nom) -> ShieldOutput:
        xt, single = as_state_or_batch(x, self.n, "x")
        sol = self._filter.solve(xt, as_inputs_like(u_nom, xt.shape[0], self.p, single))
        ev, u, fallback, con = sol.values, sol.u, sol.fallback, sol.constraint
        status = tuple(_STATUS_NAMES[c] for c in sol.code.tolist())
        return ShieldOutput(
            u=_out(u, x, single),
            status=status[0] if single else status,
            constraint=_out(con, x, single),
            margin=_out(ev.margin, x, single),
            delta=_out(ev.delta, x, single),
            h=_out(ev.h, x, single),
            fallback=bool(fallback[0]) if single else _out(fallback, x, False),
            barriers=self._names,
        )

    # -- set-up of the single-state path ---------------------------------------------------------
    def _setup_fast_path(self, single: SingleState | None) -> None:
        cfg, dyn, bar = self.config, self.system.dynamics, self.system.barrier
        self._single_state = single
        self._fast = cfg.qp == "exact"  # the exact backend's R is diagonal (checked when it was built)
        self._lo, self._hi = list(dyn.inputs.low), list(dyn.inputs.high)
        R = self._filter.solver.spec.R  # QPSpec fills None with the identity when it is built
        self._rdiag = (torch.ones(self.p) if R is None else R.diagonal()).tolist()
        self._f, self._g, self._h, self._grad = dyn.f, dyn.g, bar.value, bar.gradient
        self._relaxed = cfg.mode == "relaxed"
        self._alpha, self._eps = float(cfg.alpha), float(cfg.epsilon)
        self._gp, self._delta_fn = None, None
        self._offset, self._coef = 0.0, 0.0
        self._table: Any = None  # a band margin's CellTable (lookup_one per state)
        if self.learned is not None:
            from .learners.gp import GPModel

            m = self._margin
            fast_drift = self._setup_fast_drift(cfg.margin_scope)
            if fast_drift and isinstance(self._model, GPModel) and isinstance(m, Margin):
                if cfg.margin_scope == "global":
                    self._offset = float(m.global_value)
                elif m.table is not None:  # a per-cell table (band): looked up in _one
                    self._table = m.table
                else:
                    self._offset, self._coef = float(m.offset), float(m.sd_coefficient)
                self._gp = _FastGP(self._model)
            else:  # other learners (MLP, sparse GP, a Σ model's Δ̂_h): their own Δ̂ and margin functions
                self._delta_fn = self._filter.terms[0].first

    def _setup_fast_drift(self, scope: str) -> bool:
        """The learned drift's rows for the float path: ``(row, _FastGP, offset, coef, table, learned)`` per learned
        row (``learned``: ∇h·μ enters the constraint) and per GP-bounded dropped row (``|∂_i h|·|μ|`` enters the
        margin), ``(row, U)`` per Bonferroni-bounded one (or the drift's global margin); False when a row's model
        has no float path."""
        from .learners.gp import GPModel

        self._drift_rows: list = []
        self._drift_dropped: list = []
        self._drift_global = 0.0
        d = self._drift
        if d is None:
            return True
        rows = [(i, gp, True) for i, gp in d.models.items()] + [(i, gp, False) for i, gp in d.bounds.items()]
        if not all(isinstance(gp, GPModel) and isinstance(d.margins[i], Margin) for i, gp, _ in rows):
            return False
        for i, gp, learned in rows:
            m = d.margins[i]
            if scope == "global":
                if learned:  # a bounded row adds nothing to the constraint; the global margin holds its bound
                    self._drift_rows.append((i, _FastGP(gp), 0.0, 0.0, None, True))
            elif m.table is not None:
                self._drift_rows.append((i, _FastGP(gp), 0.0, 0.0, m.table, learned))
            else:
                self._drift_rows.append(
                    (i, _FastGP(gp), float(m.offset), float(m.sd_coefficient), None, learned)
                )
        if scope == "global":
            bar = self.system.barrier
            self._drift_global = d.global_value(bar.gradient, bar.name)
        else:
            self._drift_dropped = sorted(d.dropped.items())
        return True

    def _one(self, x1: torch.Tensor, xs: list[float], u_nom: list[float]) -> tuple:
        """The single-state QP in float arithmetic: ``(u, status, constraint, margin, delta, h, fallback)``.

        ``x1 (1, n)`` float64 tensor, ``xs`` the same state as n floats, ``u_nom`` p floats; ``u`` is a
        list of p floats. The arithmetic is that of :class:`~ddscbf_gp.qp.ExactSolver` for one state.
        """
        ss = self._single_state
        if ss is not None:  # the system's float functions (checked against the torch ones when built)
            fx, gx, gr, hx = ss.f(xs), ss.g(xs), ss.grad(xs), float(ss.h(xs))
        else:
            fx = self._f(x1).tolist()[0]
            gx = self._g(x1).tolist()[0]
            gr = self._grad(x1).tolist()[0]
            hx = self._h(x1).item()
        lf = 0.0
        for gi, fi in zip(gr, fx, strict=True):
            lf += gi * fi
        lg = [0.0] * self.p
        for gi, row in zip(gr, gx, strict=True):
            for j, gij in enumerate(row):
                lg[j] += gi * gij
        if self._gp is not None:
            delta, sd = self._gp(xs, self._coef != 0.0)
            margin = self._offset + self._coef * sd if self._coef != 0.0 else self._offset
            if self._table is not None:
                margin = self._table.lookup_one(xs)
        elif self._delta_fn is not None:
            dv, mv = self._delta_fn(x1)
            delta, margin = float(dv[0]), float(mv[0])
        else:
            delta = margin = 0.0
        if self._gp is not None and self._drift is not None:  # the learned drift: ∇h·d̂ and its margin
            for i, fgp, off, coef, table, learned in self._drift_rows:
                mu, sd = fgp(xs, coef != 0.0)
                if learned:
                    delta += gr[i] * mu
                else:  # a dropped row's GP bound |d_i| ≤ |μ_i| + m_i
                    margin += abs(gr[i]) * abs(mu)
                if table is not None:
                    margin += abs(gr[i]) * table.lookup_one(xs)
                else:
                    margin += abs(gr[i]) * (off + coef * sd)
            for i, bound in self._drift_dropped:
                margin += abs(gr[i]) * bound
            margin += self._drift_global
        a = (lf + delta - margin + self._alpha * hx) if self._relaxed else (lf + delta - margin - self._eps)
        lo, hi = self._lo, self._hi
        box_max = a
        for c, low, high in zip(lg, lo, hi, strict=True):
            box_max += max(c * low, c * high)
        if box_max < 0:  # negative on the whole box: the most-safe input (qp._most_safe, k = 1)
            u = [
                high if c > 0 else (low if c < 0 else min(max(0.0, low), high))
                for c, low, high in zip(lg, lo, hi, strict=True)
            ]
            return u, _INFEASIBLE, _value(a, lg, u), margin, delta, hx, True
        u0 = [
            min(max(v, low), high) for v, low, high in zip(u_nom, lo, hi, strict=True)
        ]  # u_nom clipped to U
        if self.p == 1:  # ExactSolver._solve_scalar
            c = lg[0]
            phi0 = a + c * u0[0]
            u = [min(max(u0[0] - phi0 / c, lo[0]), hi[0])] if phi0 < 0 else u0
        else:
            u = _vector_qp(a, lg, u0, self._rdiag, lo, hi)  # the filter's u_nom is the clipped one
        return u, _SOLVED, _value(a, lg, u), margin, delta, hx, False

    def _single(self, x, u_nom):
        """``(x1 (1, n) tensor, xs list, u_nom list)`` for one float64 state, else ``None``.

        Cheap checks for the hot path (numpy or torch ``(n,)`` / ``(1, n)`` float64, finite, a matching
        ``u_nom``); anything else returns ``None`` and goes through the general validation.
        """
        n = self.n
        if type(x) is np.ndarray:
            if x.dtype != np.float64 or x.ndim > 2 or x.shape[-1:] != (n,) or x.size != n:
                return None
            if not x.flags.writeable:  # torch.from_numpy warns on read-only arrays
                x = x.copy()
            x1 = torch.from_numpy(x if x.ndim == 2 else x[None])
            xs = x.ravel().tolist()
        elif isinstance(x, torch.Tensor):
            if (
                x.dtype != torch.float64
                or x.ndim > 2
                or x.numel() != n
                or x.shape[-1] != n
                or x.requires_grad
            ):
                return None
            x1 = x.reshape(1, n)
            xs = x1.tolist()[0]
        else:
            return None
        if not (type(u_nom) is np.ndarray or isinstance(u_nom, torch.Tensor)) or u_nom.shape != x.shape[
            :-1
        ] + (self.p,):
            return None
        un = u_nom.reshape(self.p).tolist()
        if not math.isfinite(sum(xs) + sum(un)):
            return None
        return x1, xs, un

    # -- the API -------------------------------------------------------------------------------
    def __call__(self, x, u_nom):
        """The filtered input ``u``: ``(p,)`` for ``x (n,)``, ``(B, p)`` for ``x (B, n)``, in the type of ``x``."""
        if self._several:
            return self._filter_several(x, u_nom).u
        if self._fast:
            one = self._single(x, u_nom)
            if one is not None:
                u = self._one(*one)[0]
                if type(x) is np.ndarray:
                    return np.array(u) if x.ndim == 1 else np.array([u])
                return torch.tensor(u if x.ndim == 1 else [u], dtype=torch.float64)
        xt, single = as_state_or_batch(x, self.n, "x")
        if self._fast and xt.shape[0] == 1:
            return self.filter(x, u_nom).u
        sol = self._filter.solve(xt, as_inputs_like(u_nom, xt.shape[0], self.p, single))
        return _out(sol.u, x, single)

    def filter(self, x, u_nom) -> ShieldOutput:
        """The filtered input with the QP status, constraint value, margin, Δ̂, h and the fallback flag."""
        if self._several:
            return self._filter_several(x, u_nom)
        if self._fast and getattr(x, "ndim", 0) == 1:
            one = self._single(x, u_nom)
            if one is not None:
                u, status, con, margin, delta, hx, fb = self._one(*one)
                u_out = np.array(u) if type(x) is np.ndarray else torch.tensor(u, dtype=torch.float64)
                return ShieldOutput(u_out, status, con, margin, delta, hx, fb)
        xt, single = as_state_or_batch(x, self.n, "x")
        B = xt.shape[0]
        un = as_inputs_like(u_nom, B, self.p, single)
        if self._fast and B == 1:
            u, status, con, margin, delta, hx, fb = self._one(xt, xt.tolist()[0], un[0].tolist())
            u_t = torch.tensor([u], dtype=torch.float64)
            if single:
                return ShieldOutput(_out(u_t, x, True), status, con, margin, delta, hx, fb)
            con_b, margin_b, delta_b, h_b = (
                _out(torch.tensor([v], dtype=torch.float64), x, False) for v in (con, margin, delta, hx)
            )
            return ShieldOutput(
                _out(u_t, x, False),
                (status,),
                con_b,
                margin_b,
                delta_b,
                h_b,
                _out(torch.tensor([fb]), x, False),
            )
        sol = self._filter.solve(xt, un)
        t = sol.values
        values, margin, delta, h = sol.constraint[:, 0], t.margin[:, 0], t.delta[:, 0], t.h[:, 0]
        status = tuple(_STATUS_NAMES[c] for c in sol.code.tolist())
        if single:
            return ShieldOutput(
                _out(sol.u, x, True),
                status[0],
                float(values[0]),
                float(margin[0]),
                float(delta[0]),
                float(h[0]),
                bool(sol.fallback[0]),
            )
        con_b, margin_b, delta_b, h_b = (_out(v, x, False) for v in (values, margin, delta, h))
        return ShieldOutput(
            _out(sol.u, x, False), status, con_b, margin_b, delta_b, h_b, _out(sol.fallback, x, False)
        )

    def __repr__(self) -> str:
        c = self.config
        several = "" if not self._several else f", barriers={list(self._names)}"
        margin = ""
        if self.learned is not None:
            kind = (
                next(iter(self.learned.margins.values()))["h"]["kind"]
                if self._several or self._margin is None
                else self._margin.kind.value
            )
            margin = f", margin={kind} {c.margin_scope}"
        return (
            f"Shield({self.method}, system={self.system.name}{several}, alpha={c.alpha:g}, mode={c.mode}, "
            f"qp={c.qp}{margin})"
        )


def _no_nominal(x: torch.Tensor) -> torch.Tensor:
    raise ConfigError("Shield: the nominal input comes with each call, shield(x, u_nom); the filter has none")


def _value(a: float, c: list[float], u: list[float]) -> float:
    """The constraint value ``a + cᵀu``."""
    for cj, uj in zip(c, u, strict=True):
        a += cj * uj
    return a


def _vector_qp(a: float, c: list[float], u_nom: list[float], d, lo, hi) -> list[float]:
    """:meth:`ExactSolver._solve_vector` for one feasible state (p >= 2), in float arithmetic.

    ``u(λ) = clip(u_nom + λ R⁻¹c)``; the breakpoints of ``φ(λ) = a + cᵀu(λ)`` sorted, φ interpolated on the
    segment where it crosses 0.
    """
    phi0 = _value(a, c, u_nom)  # u_nom is inside U, so u0 = clip(u_nom) = u_nom
    if not phi0 < 0:
        return u_nom
    w = [cj / dj for cj, dj in zip(c, d, strict=True)]
    starts, stops = [], []
    for cj, wj, un, low, high in zip(c, w, u_nom, lo, hi, strict=True):
        inv = 0.0 if wj == 0 else 1.0 / wj
        start = low if wj > 0 else high
        s = cj * wj
        starts.append((max((start - un) * inv, 0.0), s))
        stops.append((max((low + high - start - un) * inv, 0.0), -s))
    ev = sorted(
        starts + stops, key=lambda e: e[0]
    )  # ties: see ExactSolver (the chosen segment ends a tie group)
    slope, cum = [], 0.0
    for _, ds in ev:
        cum += ds
        slope.append(cum if cum > 0 else 0.0)
    phi, rise = [phi0], 0.0
    for k in range(len(ev) - 1):
        rise += slope[k] * (ev[k + 1][0] - ev[k][0])
        phi.append(phi0 + rise)
    m = next((i for i, v in enumerate(phi) if v >= 0), len(phi))  # searchsorted(phi, 0), left
    m = min(max(m, 1), len(phi) - 1) - 1
    rate = slope[m]
    lam = ev[m][0] - phi[m] / (rate if rate > 0 else 1.0)
    return [min(max(un + lam * wj, low), high) for un, wj, low, high in zip(u_nom, w, lo, hi, strict=True)]


def _out(t: torch.Tensor, x, single: bool):
    """``t (B, ...)`` in the type of ``x``, without the batch axis when ``single``."""
    if single:
        t = t[0]
    if isinstance(x, torch.Tensor):
        return t.to(x.dtype) if (x.is_floating_point() and t.is_floating_point()) else t
    return t.numpy()
