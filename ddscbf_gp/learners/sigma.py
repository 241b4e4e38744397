r"""Σ-mode: a barrier-agnostic GP model of the diffusion Σ(x) = b bᵀ, learned from transitions.

Targets (DESIGN.md §7). For a transition ``(x, u) → x'`` over ``dt`` with the known drift
``F = f + g u``, the innovation ``e = x' − x − F dt`` is, under Euler–Maruyama, ``N(0, Σ(x) dt)``;
so ``T_kl = e_k e_l / dt`` is unbiased for ``Σ_kl(x)`` and (Isserlis) has variance
``v_kl(x) = Σ_kk Σ_ll + Σ_kl²``. One GP per unique entry ``(k, l), k ≤ l`` (or per entry among
the rows of b that a user declares possibly non-zero, ``structure``) gives
``Δ̂_h(x) = ½ tr(Σ̂(x) ∇²h(x))`` for **every** barrier h — also one written after the data.

Aggregation of transitions into cells (and its bias) is in :mod:`ddscbf_gp.data.cells`; the noise model of
the cell means and the exact GP per entry in :mod:`ddscbf_gp.learners.cell_fit`.

Margin (:func:`ddscbf_gp.margins.sigma.sigma_margin`): per-entry Lederer et al. (2019) bounds, each at confidence
``1 − δ/E`` (union bound over the E learned entries), combined as
``|Δ_h − Δ̂_h| ≤ ½ Σ_kl |∇²h_kl(x)| m_kl(x)`` — a uniform bound on X for any barrier h; and the
heuristic β·sd(Δ̂_h). Entries whose every target is below ``zero_tol`` times the largest diagonal
target mean (e.g. the rows of b that are zero, observed exactly as zero innovations up to round-off)
are *structural zeros*: predicted 0 with margin 0, and listed in ``fit_info``.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch import Tensor

from ..data.cells import CellData, cell_index, pooled_var
from ..errors import ConfigError, DataError, ModelError
from ..provenance import plain
from ..sde import named_seed
from .base import Prediction, check_query, save_atomic
from .cell_fit import (
    DEFAULT_BASIS,
    NOISE_MODELS,
    PILOT_DELTA,
    PILOT_IRLS_ITERS,
    PLUGIN_UPPER,
    SCHEFFE,
    _plugin_var,
    _poly_pilots,
    _PolyPilot,
    check_plugin_upper,
    fit_cells,
    pilot_hessian,
    pilot_multiplier,
    record_cell_bias_inputs,
)
from .gp import GPModel
from .kernels import basis_degree

__all__ = ["SigmaModel", "SigmaDelta", "fit_sigma", "data_reach"]

SIGMA_FORMAT = "ddscbf_gp.SigmaModel"
SIGMA_VERSION = 1


class SigmaModel:
    """A fitted model of Σ(x): one exact GP per learned entry (``None`` for structural zeros).

    ``predict(x)`` → ``(mean (B, E), sd (B, E))`` over ``entries``; ``matrix(x)`` → Σ̂ ``(B, n, n)``;
    ``for_barrier(barrier)`` → a Δ̂_h learner (:class:`SigmaDelta`). It carries no barrier.
    """

    def __init__(
        self, *, n: int, d: int | None, domain: dict, entries: list, models: list, fit_info: dict, cells: dict
    ):
        self.n, self.d, self.domain = int(n), d, {"low": list(domain["low"]), "high": list(domain["high"])}
        self.entries = [tuple(int(v) for v in e) for e in entries]
        self.models = models
        self.fit_info = fit_info
        self.cells = cells  # {"x": (C, n), "count": (C,), "cells_per_dim": int | None}

    @property
    def learned(self) -> list[int]:
        return [i for i, m in enumerate(self.models) if m is not None]

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x, _ = check_query(x, self.n)
        B, E = x.shape[0], len(self.entries)
        mean = torch.zeros(B, E, dtype=torch.float64)
        sd = torch.zeros(B, E, dtype=torch.float64)
        for i in self.learned:
            pr = self.models[i].predict(x)
            mean[:, i], sd[:, i] = pr.mean, pr.sd
        return mean, sd

    def entry_means(self, x: Tensor) -> Tensor:
        """Differentiable entry means ``(B, E)``."""
        cols = [
            self.models[i].mean(x) if self.models[i] is not None else torch.zeros(x.shape[0], dtype=x.dtype)
            for i in range(len(self.entries))
        ]
        return torch.stack(cols, -1)

    def matrix(self, x: Tensor) -> Tensor:
        """Σ̂(x) ``(B, n, n)`` (symmetric; not projected onto the PSD cone)."""
        mean, _ = self.predict(x)
        S = torch.zeros(x.shape[0], self.n, self.n, dtype=torch.float64)
        for i, (k, l_) in enumerate(self.entries):
            S[:, k, l_] = mean[:, i]
            S[:, l_, k] = mean[:, i]
        return S

    def check_compatible(self, system) -> None:
        """Raise :class:`ModelError` unless ``system`` has the same n and state box X (and d when known)."""
        if system.n != self.n:
            raise ModelError(
                f"model: fitted for n={self.n} states, system {system.name} has n={system.n}; fit a Σ model for this system"
            )
        dom = system.dynamics.domain.to_dict()
        if any(
            abs(a - b) > 1e-12 * max(1.0, abs(b))
            for a, b in zip(
                list(dom["low"]) + list(dom["high"]), self.domain["low"] + self.domain["high"], strict=True
            )
        ):
            raise ModelError(
                f"model: fitted on the state box X={self.domain}, system {system.name} has X={dom}; the Σ model is valid only on its own X — refit"
            )
        if self.d is not None and system.d != self.d:
            raise ModelError(
                f"model: fitted for d={self.d} noise channels, system {system.name} has d={system.d}; refit"
            )

    def for_barrier(self, barrier) -> SigmaDelta:
        if barrier.n != self.n:
            raise ModelError(f"barrier: has n={barrier.n}, the Σ model n={self.n}")
        return SigmaDelta(self, barrier)

    def save(self, path) -> Path:
        d = {
            "format": SIGMA_FORMAT,
            "version": SIGMA_VERSION,
            "n": self.n,
            "d": self.d,
            "domain": self.domain,
            "entries": [list(e) for e in self.entries],
            "models": [None if m is None else m.to_dict("ddscbf_gp.GPModel") for m in self.models],
            "fit_info": plain(self.fit_info, keep_tensors=True),
            "cells": plain(self.cells, keep_tensors=True),
        }
        path = Path(path)
        save_atomic(d, path)
        return path

    @classmethod
    def load(cls, path) -> SigmaModel:
        path = Path(path)
        if not path.is_file():
            raise ModelError(
                f"model: {str(path)!r} does not exist; fit one with `ddscbf-gp fit LOG --target sigma --out {path}`"
            )
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise ModelError(
                f"model: {str(path)!r} is not a ddscbf-gp model file ({type(exc).__name__}: {exc})"
            ) from exc
        if not isinstance(d, dict) or d.get("format") != SIGMA_FORMAT:
            fmt = d.get("format") if isinstance(d, dict) else None
            raise ModelError(
                f"model: {str(path)!r} holds {fmt!r}, expected a Σ model ({SIGMA_FORMAT}); fit one with --target sigma"
            )
        if d.get("version") != SIGMA_VERSION:
            raise ModelError(
                f"model: {str(path)!r} has version {d.get('version')}, this library reads {SIGMA_VERSION}"
            )
        return cls(
            n=d["n"],
            d=d["d"],
            domain=d["domain"],
            entries=d["entries"],
            models=[None if m is None else GPModel.from_dict(m) for m in d["models"]],
            fit_info=d["fit_info"],
            cells=d["cells"],
        )


class SigmaDelta:
    """Δ̂_h(x) = ½ tr(Σ̂(x)∇²h(x)) of a :class:`SigmaModel` for one barrier; the learner interface of the filters.

    ``predict(x)`` → ``Prediction(mean, sd)`` with sd² = Σ_e w_e² s_e² (entries' posteriors independent);
    ``weights(x)`` → ``w (B, E)`` (``½∇²h_kk`` on the diagonal, ``∇²h_kl`` off it).
    """

    def __init__(self, sigma: SigmaModel, barrier):
        self.sigma, self.barrier, self.n = sigma, barrier, sigma.n
        self._cache: tuple | None = None

    def weights(self, x: Tensor) -> Tensor:
        H = self.barrier.hessian(x.to(torch.float64))
        w = torch.stack([(0.5 if k == l_ else 1.0) * H[:, k, l_] for k, l_ in self.sigma.entries], -1)
        return w

    def entry_prediction(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(w, mean, sd)``, each ``(B, E)``; cached for the last ``x`` object (one GP pass per filter step)."""
        if self._cache is not None and self._cache[0] is x and self._cache[1] == x._version:
            return self._cache[2]
        mean, sd = self.sigma.predict(x)
        out = (self.weights(x), mean, sd)
        self._cache = (x, x._version, out)  # an in-place change of x bumps _version: no stale reuse
        return out

    def predict(self, x: Tensor) -> Prediction:
        w, mean, sd = self.entry_prediction(x)
        dt = x.dtype if x.is_floating_point() else torch.float64
        return Prediction(mean=(w * mean).sum(-1).to(dt), sd=((w * sd) ** 2).sum(-1).sqrt().to(dt))

    def mean(self, x: Tensor) -> Tensor:
        return (self.weights(x) * self.sigma.entry_means(x)).sum(-1)

    def __call__(self, x: Tensor) -> Prediction:
        return self.predict(x)


#: The explicit basis of the Σ-entry (and logs Δ-mode) GPs: a quadratic polynomial with a vague prior on its
#: coefficients plus the stationary GP for the residual (:func:`ddscbf_gp.learners.gp.fit_gp`, R&W §2.7).
#: Why: Σ = b bᵀ is exactly quadratic in x when b is affine — additive plus state-multiplicative noise, the
#: common noise models — and a stationary GP reverts to its constant mean where the logs thin out, so it
#: flattens a growing Σ exactly at the edges of C. Where Σ is not a polynomial the residual GP carries the rest
#: (``tests/learners/test_basis.py``), kept only where :func:`ddscbf_gp.learners.gp_fit.residual_test` says the data
#: need it. The errors with and without the basis are in ``docs/decisions.md`` ("The explicit quadratic basis").
def fit_sigma(
    cells: CellData,
    *,
    system_spec: dict,
    kernel: str = "rbf",
    restarts: int = 2,
    noise: str = "plugin",
    plugin_iters: int = 1,
    plugin_upper: float | str = SCHEFFE,
    pilot_delta: float = PILOT_DELTA,
    zero_tol: float = 1e-16,
    cell_correction: bool = True,
    seed: int = 0,
    basis: str = DEFAULT_BASIS,
    cell_variance: bool = True,
    basis_residual: str = "test",
    refine: bool = True,
) -> SigmaModel:
    """Fit one exact heteroscedastic GP per entry of Σ to aggregated targets (see the module docstring).

    ``system_spec``: ``System.spec()`` of the system (n, d and the state box X are stored).
    ``plugin_upper``: the plug-in variance Σ_kkΣ_ll + Σ_kl² of a cell is evaluated at the pilot's
    ``|μ| + c·sd``: ``"scheffe"`` (default) is Scheffé's simultaneous c for the polynomial pilot at ``pilot_delta``
    (:data:`~ddscbf_gp.learners.cell_fit.SCHEFFE`; a GP pilot gets :data:`PLUGIN_UPPER`), a number is c itself. ``basis``: the explicit polynomial basis of every
    entry's GP (:data:`DEFAULT_BASIS`). ``cell_variance``: the variance of a cell's mean target is the
    average of the per-transition plug-in variances over its start states, divided by the count — exact
    under the pilot; False evaluates it at the centroid, which understates it where v is convex (v ∝ Σ²
    near Σ = 0, by Jensen), the cells where the closed loop is most sensitive. ``basis_residual``: keep each
    entry's residual GP only where the evidence needs it (``test``, :func:`ddscbf_gp.learners.gp_fit.residual_test`)
    or always (``keep``). ``refine``: after the polynomial pilot, split the cells whose mean target wastes
    information (:meth:`CellData.refine`, the pilot's per-transition SDs); logs only, with a basis.
    """
    check_plugin_upper(plugin_upper, pilot_delta)
    if noise not in NOISE_MODELS:
        raise ConfigError(f"noise: got {noise!r}, choose one of {NOISE_MODELS}")
    if not isinstance(plugin_iters, int) or plugin_iters < 0:
        raise ConfigError(f"plugin_iters: got {plugin_iters!r}, need an integer >= 0")
    t0 = time.perf_counter()
    ent = cells.entries
    n = int(system_spec["n"])
    X, mean, cnt = cells.x, cells.mean, cells.count.to(torch.float64)
    diag = [i for i, (k, l_) in enumerate(ent) if k == l_]
    scale = float(mean[:, diag].abs().max()) if diag else 0.0
    if not scale > 0:
        raise DataError(
            "targets: every diagonal target e_k²/dt is zero; the log shows no noise at all (check dt and the drift)"
        )
    absmax = (cells.sumsq / cnt.unsqueeze(-1)).sqrt().max(0).values  # RMS-max per entry
    zero_diag = {ent[i][0] for i in diag if float(absmax[i]) <= zero_tol * scale}
    zero = [i for i, (k, l_) in enumerate(ent) if k in zero_diag or l_ in zero_diag]
    learn = [i for i in range(len(ent)) if i not in zero]
    emp = cells.empirical_var()
    models: list = [None] * len(ent)
    history = []

    shift = torch.zeros_like(mean)  # plug-in cell-average corrections (CellData.correction)
    shift_from: dict = {}  # per entry, the model whose cell averages were subtracted
    # where a dropped basis residual must be negligible: the state box X (the margin is judged on C ⊂ X)
    dom = system_spec.get("domain")
    region = cells.box if cells.box is not None else ((dom["low"], dom["high"]) if dom else None)

    def fit_all(var: Tensor, it: int) -> None:
        for i in learn:
            models[i] = fit_cells(
                X,
                mean[:, i] - shift[:, i],
                var[:, i],
                cnt,
                kernel=kernel,
                restarts=restarts,
                seed=named_seed(seed, f"sigma-entry-{i}"),
                basis=basis,
                basis_residual=basis_residual,
                residual_region=region,
            )
        history.append(
            {
                "iteration": it,
                "neg_mll": [models[i].fit_info.get("best_neg_mll") for i in learn],
                "max_abs_cell_correction": float(shift.abs().max()),
            }
        )

    degree = basis_degree(basis)
    pilot_kind = None
    band = {"pilot_band": None, "pilot_delta": 0.0, "pilot_multiplier": None}
    if noise == "empirical":
        fit_all(emp, 0)
    else:
        if degree >= 0 and plugin_iters >= 1:  # iteration 0: the basis alone by IRLS (no GP hyper-parameters)
            pilots = _poly_pilots(cells, learn, ent, n, degree)
            pilot_kind = f"{basis} IRLS ({PILOT_IRLS_ITERS} reweightings)"
            if refine and cells.starts is not None:  # split the cells whose mean wastes information
                sd = _plugin_var(pilots, cells.starts, learn, ent, n, 0.0)[:, learn].sqrt()
                cells = cells.refine(sd)
                X, mean, cnt = cells.x, cells.mean, cells.count.to(torch.float64)
                shift = torch.zeros_like(mean)
        else:  # iteration 0: a GP with one pooled variance
            fit_all(pooled_var(cells).expand_as(mean).clone(), 0)
            pilots = {i: models[i] for i in learn}
            pilot_kind = "GP, pooled variance"
        for it in range(1, plugin_iters + 1):
            if learn and isinstance(pilots[learn[0]], _PolyPilot):
                c = pilot_multiplier(
                    plugin_upper,
                    features=int(pilots[learn[0]].coef.shape[0]),
                    entries=len(learn),
                    pilot_delta=pilot_delta,
                )
                band = {
                    "pilot_band": "scheffe" if plugin_upper == SCHEFFE else "pointwise",
                    "pilot_delta": float(pilot_delta) if plugin_upper == SCHEFFE else 0.0,
                    "pilot_multiplier": c,
                }
            else:
                c = PLUGIN_UPPER if plugin_upper == SCHEFFE else float(plugin_upper)
                band = {"pilot_band": "pointwise", "pilot_delta": 0.0, "pilot_multiplier": c}
            var = cells.average_over_starts(
                lambda x, p=pilots, c=c: _plugin_var(p, x, learn, ent, n, c), cell_variance
            )
            if cell_correction:
                for i in learn:
                    shift[:, i] = cells.correction(pilots[i])
                    shift_from[i] = pilots[i]
            fit_all(var, it)
            pilots = {i: models[i] for i in learn}
    for i in learn:  # what the margin's cell-target bias bound needs (margins/cells.py)
        sf = shift_from.get(i)
        record_cell_bias_inputs(
            models[i],
            cells,
            pilot_hessian(sf, n) if isinstance(sf, _PolyPilot) else None,
            sf is not None and cells.starts is not None,
        )
    info = {
        "target": "sigma",
        "entries": [list(e) for e in ent],
        "learned_entries": [list(ent[i]) for i in learn],
        "structural_zero_entries": [list(ent[i]) for i in zero],
        "noise": noise,
        "plugin_iters": plugin_iters if noise == "plugin" else 0,
        "plugin_upper": (plugin_upper if plugin_upper == SCHEFFE else float(plugin_upper))
        if noise == "plugin"
        else None,
        **band,
        "plugin_pilot": pilot_kind,
        "cell_variance": "average over starts" if cell_variance and cells.starts is not None else "centroid",
        "cell_correction": bool(cell_correction and noise == "plugin" and cells.starts is not None),
        "cells": int(X.shape[0]),
        "cells_per_dim": cells.cells_per_dim,
        "refined": cells.meta.get("refined"),
        "transitions": int(cells.transitions),
        "max_cell_spread": float(cells.spread.max()),
        "kernel": kernel,
        "basis": basis,
        "basis_residual": [models[i].fit_info.get("basis_residual") for i in learn],
        "restarts": restarts,
        "seed": seed,
        "history": history,
        "fit_seconds": time.perf_counter() - t0,
        **cells.meta,
    }
    return SigmaModel(
        n=n,
        d=system_spec.get("d"),
        domain=system_spec["domain"],
        entries=ent,
        models=models,
        fit_info=info,
        cells={"x": X.clone(), "count": cells.count.clone(), "cells_per_dim": cells.cells_per_dim},
    )


#: Transitions a cell needs to count as reached: the relative SD of a cell's variance target e²/dt is
#: √(2/M_c), ≤ 0.45 from 10 transitions on.
REACH_MIN_TRANSITIONS = 10


def data_reach(
    grid: Tensor,
    *,
    domain,
    cells_x: Tensor,
    cells_per_dim: int | None,
    cells_count: Tensor | None = None,
    min_transitions: int = REACH_MIN_TRANSITIONS,
) -> dict:
    """Fraction of ``grid (G, n)`` (points of C) within the data's reach, from the transitions per cell of the
    state box ``domain``: (a) grid points whose cell holds a transition, (b) grid points whose cell holds
    ≥ ``min_transitions`` (``cells_count (C,)``, the transitions of each cell centroid of ``cells_x (C, n)``).
    A posterior-SD ratio is not used: it is judged against a prior that the fitted model may not contain (a
    residual GP dropped or of vanishing outputscale)."""
    grid = torch.as_tensor(grid, dtype=torch.float64)
    out: dict = {"min_transitions": int(min_transitions)}
    if cells_per_dim is None:
        return out
    low, high = domain.tensors(dtype=torch.float64)
    ck = cell_index(cells_x, low, high - low, cells_per_dim)
    gk = cell_index(grid, low, high - low, cells_per_dim)
    counts = torch.zeros(int(max(int(ck.max()), int(gk.max()))) + 1, dtype=torch.float64)
    cnt = (
        torch.ones(ck.shape[0], dtype=torch.float64) if cells_count is None else cells_count.to(torch.float64)
    )
    counts.index_add_(0, ck, cnt)
    at = counts[gk]
    out["fraction_in_occupied_cells"] = float((at > 0).double().mean())
    if cells_count is not None:
        out["fraction_reached"] = float((at >= min_transitions).double().mean())
        out["transitions_per_cell_at_C"] = {q: float(torch.quantile(at, q)) for q in (0.05, 0.5)}
    return out
