"""``learn``: data + learner + margins in one object, and the deployable bundle (``Learned.save/load``).

A :class:`Learned` holds the fitted learner — of Δ(x) = ½ tr(b bᵀ ∇²h) for one barrier, or of Σ = b bᵀ for
every barrier of the system (``target = "sigma"``) — and the margins computed *for that learner* (the margin is built here from the model and bound to it; a margin of another model is
refused), the fingerprint of the system it was fitted for (the known part only: f, g, h and ∇h on a fixed
probe batch, n, p, d, the boxes X and U and the system's parameters — b stays hidden), the configuration
and the package versions. ``predict(x)`` returns ``(Δ̂(x), m(x))`` for ``(n,)`` or ``(B, n)`` states,
torch or numpy, in the layout given.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._checks import as_state_or_batch
from .barriers import Barrier
from .errors import ConfigError, ModelError
from .provenance import plain
from .systems.base import ControlAffineDynamics, System

__all__ = [
    "Learned",
    "LearnedDelta",
    "learn",
    "TARGETS",
    "system_fingerprint",
    "fingerprint_mismatches",
    "LEARNERS",
]

LEARNERS = ("gp", "gp-sparse", "mlp")
#: What a learner models: Δ of one barrier, or Σ = b bᵀ (any barrier).
TARGETS = ("delta", "sigma")
_FORMAT = "ddscbf_gp.LearnedDelta"
_VERSION = 1
#: The fixed probe batch of a fingerprint: this many states uniform in X from a generator with this seed.
PROBE_POINTS, PROBE_SEED = 8, 20_261_213
#: Relative / absolute tolerance when comparing probe values (a refactored but equal f, g, h passes).
PROBE_RTOL, PROBE_ATOL = 1e-9, 1e-12


# --------------------------------------------------------------------------------------------------
# Fingerprints
# --------------------------------------------------------------------------------------------------


def _parts(system) -> tuple[ControlAffineDynamics, Barrier, dict | None]:
    if isinstance(system, System):
        return system.dynamics, system.barrier, dict(system.params)
    if isinstance(system, tuple) and len(system) == 2:
        dyn, bar = system
        if isinstance(dyn, ControlAffineDynamics) and isinstance(bar, Barrier):
            return dyn, bar, None
    raise ConfigError(
        f"system: got {type(system).__name__}, expected a ddscbf_gp.System or a (ControlAffineDynamics, Barrier) pair"
    )


def _plain_params(params: Mapping | None) -> dict | None:
    if params is None:
        return None
    out = {}
    for k, v in params.items():
        if isinstance(v, (bool, int, float, str)) or v is None:
            out[str(k)] = v
        else:
            out[str(k)] = repr(v)
    return out


def system_fingerprint(system) -> dict:
    """The fingerprint of a :class:`System` or ``(dynamics, barrier)`` pair (known part only; b is never read).

    Keys: ``n, p, d, domain, inputs, params`` and ``probe`` — ``x (P, n)`` (``PROBE_POINTS`` states uniform in
    X, seed ``PROBE_SEED``) with ``f (P, n)``, ``g (P, n, p)``, ``h (P,)``, ``grad (P, n)`` there — and
    ``digest``, a short sha256 of all of it (probe values rounded to 10 significant digits). A
    ``(dynamics, barrier)`` pair has no parameters (``params`` is ``None``, not compared).
    """
    dyn, bar, params = _parts(system)
    x = dyn.domain.uniform(PROBE_POINTS, torch.Generator().manual_seed(PROBE_SEED))
    with torch.no_grad():
        probe = {
            "x": x,
            "f": dyn.f(x).detach().to(torch.float64).clone(),
            "g": dyn.g(x).detach().to(torch.float64).clone(),
            "h": bar.value(x).detach().to(torch.float64).clone(),
        }
    probe["grad"] = bar.gradient(x).detach().to(torch.float64).clone()
    fp = {
        "n": dyn.n,
        "p": dyn.p,
        "d": dyn.d,
        "domain": dyn.domain.to_dict(),
        "inputs": dyn.inputs.to_dict(),
        "params": _plain_params(params),
        "probe": probe,
    }
    h = hashlib.sha256(repr({k: fp[k] for k in ("n", "p", "d", "domain", "inputs", "params")}).encode())
    for key in ("f", "g", "h", "grad"):
        h.update(
            np.array2string(probe[key].numpy(), precision=10, floatmode="maxprec", separator=",").encode()
        )
    fp["digest"] = h.hexdigest()[:16]
    return fp


def fingerprint_mismatches(saved: Mapping, current: Mapping) -> list[str]:
    """The parts in which two fingerprints differ (empty when they match); probe values within tolerance."""
    bad = [k for k in ("n", "p", "d", "domain", "inputs") if saved.get(k) != current.get(k)]
    if (
        saved.get("params") is not None
        and current.get("params") is not None
        and saved["params"] != current["params"]
    ):
        bad.append("params")
    if bad and any(k in bad for k in ("n", "p", "d")):
        return bad
    sp, cp = saved.get("probe", {}), current.get("probe", {})
    for key, what in (("f", "f (drift)"), ("g", "g (input matrix)"), ("h", "h (barrier)"), ("grad", "∇h")):
        a, b = sp.get(key), cp.get(key)
        if a is None or b is None or tuple(a.shape) != tuple(b.shape):
            bad.append(what)
        elif not torch.allclose(a.to(torch.float64), b.to(torch.float64), rtol=PROBE_RTOL, atol=PROBE_ATOL):
            bad.append(what)
    return bad


# --------------------------------------------------------------------------------------------------
# Learned
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Info:
    learner: str
    config: dict
    data: dict
    versions: dict


class Learned:
    """A fitted learner with its margins, for one system. Build it with :func:`learn` or :meth:`load`.

    ``target = "delta"``: ``model`` learns Δ(x) of the system's barrier h (``GPModel``, ``SparseGPModel``
    or ``MLPModel``) and ``margin`` is the :class:`~ddscbf_gp.margins.Margin` computed for it.
    ``target = "sigma"``: ``model`` is a barrier-agnostic :class:`~ddscbf_gp.learners.sigma.SigmaModel` of
    Σ = b bᵀ; its margins, one per barrier (and one for ψ̂ of each degree-2 barrier), computed when it was
    fitted, are stored as plain numbers and rebound to the barriers by :meth:`barrier_terms` /
    :meth:`delta_model`. Both carry ``fingerprint`` (:func:`system_fingerprint` of the system it was fitted
    for), ``config``, ``data`` (data summary) and ``versions``, and save/load as one bundle.
    """

    def __init__(
        self,
        *,
        model,
        margin=None,
        fingerprint: dict,
        learner: str,
        config: dict,
        data: dict,
        versions: dict,
        target: str = "delta",
        margins: dict | None = None,
        drift=None,
    ):
        if target not in TARGETS:
            raise ConfigError(f"target: got {target!r}, expected one of {', '.join(TARGETS)}")
        if target == "delta" and getattr(margin, "model", None) is not model:
            raise ModelError(
                "margin: was computed for another model than the one given; a margin is valid only for the "
                "model it was computed for — build the pair with ddscbf_gp.learn(...)"
            )
        if target == "sigma" and not margins:
            raise ModelError(
                "margins: a Σ model needs its per-barrier margin states — build it with learn(...)"
            )
        n_model = getattr(model, "n", fingerprint["n"])
        if n_model != fingerprint["n"]:
            raise ModelError(
                f"model: has n={n_model} inputs, the system fingerprint has n={fingerprint['n']}"
            )
        self.model: Any = model
        self.target = target
        self.margin = margin
        #: Σ mode: {barrier name: {"h": margin state, "psi": state | None}}; empty for a Δ model
        self.margins: dict[str, dict] = dict(margins or {})
        self.fingerprint = fingerprint
        #: the learned drift error d = f_true − f (``learn(..., drift="learn")``), or None: the model's f is trusted
        self.drift: Any = drift
        self.cells: Any = (
            None  # the CellData a cell fit was made on (in memory only, for diagnostics; not saved)
        )
        self._info = _Info(learner=learner, config=dict(config), data=dict(data), versions=dict(versions))

    # -- read-only views -----------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.fingerprint["n"])

    @property
    def learner(self) -> str:
        return self._info.learner

    @property
    def config(self) -> dict:
        return dict(self._info.config)

    @property
    def data(self) -> dict:
        return dict(self._info.data)

    @property
    def versions(self) -> dict:
        return dict(self._info.versions)

    # -- prediction ----------------------------------------------------------------------------
    def predict(self, x):
        """``(Δ̂(x), m(x))`` at ``x (n,)`` or ``(B, n)`` (torch or numpy): floats-in-0-d for one state, ``(B,)`` else.

        ``m`` is the pointwise margin ``margin.pointwise(x)`` (``offset + sd_coefficient · s(x)``); outputs
        have the type of ``x`` (torch tensors of ``x``'s floating dtype, or numpy float64 arrays).
        """
        if self.target != "delta":
            raise ModelError(
                "predict: a Σ model has no single Δ̂; use learned.delta_model(system) for one barrier's "
                "(Δ̂_h, margin), or learned.model.matrix(x) for Σ̂(x)"
            )
        t, single = as_state_or_batch(x, self.n, "x")
        pred = self.model.predict(t)
        mean = pred.mean.to(torch.float64)
        if self.margin.table is not None:  # a table margin (band): looked up per cell
            m = self.margin.pointwise(t.to(torch.float64)).to(torch.float64)
        elif self.margin.sd_coefficient == 0.0:
            m = torch.full_like(mean, float(self.margin.offset))
        else:
            m = self.margin.offset + self.margin.sd_coefficient * pred.sd.to(torch.float64)
        return _like(mean, x, single), _like(m, x, single)

    def delta_model(self, system):
        """``(learner, margin)`` of Δ̂ for the single barrier h of ``system`` (its fingerprint is checked).

        ``target = "delta"``: the model and margin as fitted. ``"sigma"``: Δ̂_h = ½ tr(Σ̂ ∇²h) of the Σ model for
        ``system.barrier`` with the margin computed for it when fitted.
        """
        self.check_system(system)
        if self.target == "delta":
            return self.model, self.margin
        from .margins import margin_from_state

        _, bar, _ = _parts(system)
        if bar.name not in self.margins or len(self.margins) != 1:
            raise ModelError(
                f"system: the Σ model's margins are for barriers {sorted(self.margins)}, not the single barrier "
                f"{bar.name!r}; learn it for this system with learn(..., target='sigma')"
            )
        model = self.model.for_barrier(bar)
        return model, margin_from_state(self.margins[bar.name]["h"], model)

    def barrier_terms(self, system: System, *, scope: str = "pointwise") -> list:
        """One :class:`~ddscbf_gp.filters.BarrierTerms` per barrier of ``system.barriers`` (Σ models only).

        The stored margins are rebound to Δ̂_h and Δ̂_ψ̂ of each barrier (:func:`~ddscbf_gp.filters.sigma_terms`);
        nothing is recomputed, so a loaded bundle filters exactly like the fitted one.
        """
        self.check_system(system)
        if self.target != "sigma":
            raise ModelError(
                f"learned: a Δ model is fitted for one barrier h; system {system.name} has "
                f"{len(system.barriers)} barriers — learn a Σ model with learn(..., target='sigma')"
            )
        from .filters import sigma_terms
        from .margins import margin_from_state

        names = [s.name for s in system.barriers]
        if sorted(names) != sorted(self.margins):
            raise ModelError(
                f"system: has barriers {names}, the Σ model's margins were computed for {sorted(self.margins)}; "
                "learn it for this system"
            )

        def margin_for(name, part, model):
            return margin_from_state(self.margins[name][part], model)

        terms, _ = sigma_terms(self.model, system, margin_for, scope=scope)
        if self.drift is not None:  # the learned drift error in every barrier's constraint
            from .filters import sigma_drift_terms

            terms = sigma_drift_terms(terms, system, self.drift, scope=scope)
        return terms

    def check_system(self, system) -> None:
        """Raise :class:`ModelError` naming the differing parts unless ``system`` matches the fingerprint."""
        current = system_fingerprint(system)
        bad = fingerprint_mismatches(self.fingerprint, current)
        if bad:
            raise ModelError(
                f"system: does not match the system this model was fitted for (differs in {', '.join(bad)}; "
                f"fingerprint {self.fingerprint.get('digest')} saved, {current['digest']} given); refit with "
                "ddscbf_gp.learn(system, ...) or load the bundle for this system"
            )

    def summary(self) -> dict:
        """JSON-ready: learner, data, margin (kind, global value, breakdown), config, fingerprint digest, versions."""
        return {
            "learner": self.learner,
            "n": self.n,
            "target": self.target,
            "model": self.model.summary() if self.target == "delta" else plain(self.model.fit_info),
            "margin": self.margin.to_dict() if self.target == "delta" else None,
            "margins": self.margins,
            "drift": None if self.drift is None else plain(self.drift.summary()),
            "data": self.data,
            "config": self.config,
            "system": {
                k: self.fingerprint[k] for k in ("n", "p", "d", "domain", "inputs", "params", "digest")
            },
            "versions": self.versions,
        }

    def __repr__(self) -> str:
        name = self._info.data.get("system", "?")
        if self.target == "sigma":
            sups = ", ".join(f"{k}={v['h']['global_value']:.3g}" for k, v in self.margins.items())
            kind = next(iter(self.margins.values()))["h"]["kind"]
            return (
                f"Learned(Σ model, {len(self.model.learned)} GP entries, {kind} margins sup: {sups}, "
                f"system={name} [{self.fingerprint.get('digest')}])"
            )
        kernel = getattr(self.model, "kernel_name", None)
        what = self.learner + (f" {kernel}" if kernel else "")
        return (
            f"LearnedDelta({what}, N={self._info.data.get('N')}, {self._info.data.get('estimator')} data, "
            f"{self.margin.kind.value} margin sup={self.margin.global_value:.4g}"
            f"{' (heuristic)' if self.margin.heuristic else ''}, system={name} [{self.fingerprint.get('digest')}])"
        )

    # -- the bundle ----------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the deployable bundle (``torch.save`` of plain tensors and primitives; atomic)."""
        from .margins import margin_state
        from .margins.drift import drift_state
        from .provenance import atomic_write_bytes

        with tempfile.TemporaryDirectory() as tmp:  # the learner's own file format, embedded as a dict
            f = Path(tmp) / "model.pt"
            self.model.save(f)
            model_state = torch.load(f, map_location="cpu", weights_only=True)
            bundle = {
                "format": _FORMAT,
                "version": _VERSION,
                "target": self.target,
                "learner": self.learner,
                "model": model_state,
                "margin": None if self.margin is None else margin_state(self.margin),
                "margins": self.margins,
                "drift": None if self.drift is None else drift_state(self.drift),
                "fingerprint": self.fingerprint,  # primitives and the probe tensors
                "config": self.config,
                "data": self.data,
                "versions": self.versions,
            }
            out = Path(tmp) / "bundle.pt"
            torch.save(bundle, out)
            return atomic_write_bytes(path, out.read_bytes())

    @classmethod
    def load(cls, path, *, system=None) -> Learned:
        """Load a bundle written by :meth:`save` (``torch.load(weights_only=True)``: no code is unpickled).

        ``system``: the system it will filter (a :class:`System` or ``(dynamics, barrier)``); when given, a
        mismatch with the saved fingerprint raises :class:`ModelError` naming the differing parts.
        """
        from .learners import load_model
        from .margins import margin_from_state

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"path: {str(path)!r} does not exist; write a bundle with learned.save(path)")
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad bundle
            raise ModelError(
                f"path: {str(path)!r} is not a ddscbf-gp bundle ({type(exc).__name__}: {exc})"
            ) from exc
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            fmt = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise ModelError(
                f"path: {str(path)!r} holds {fmt!r}, expected a {_FORMAT!r} bundle (learned.save)"
            )
        if d.get("version") != _VERSION:
            raise ModelError(
                f"path: {str(path)!r} has bundle version {d.get('version')}, this library reads {_VERSION}"
            )
        target = d.get("target", "delta")
        model: Any
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / "model.pt"
            torch.save(d["model"], f)
            if target == "sigma":
                from .learners.sigma import SigmaModel

                model = SigmaModel.load(f)
            else:
                model = load_model(f, data_hash=None)
        margin = margin_from_state(d["margin"], model) if target == "delta" else None
        drift = None
        if d.get("drift") is not None:
            from .margins.drift import drift_from_state

            drift = drift_from_state(d["drift"])
        out = cls(
            model=model,
            margin=margin,
            target=target,
            margins=d.get("margins"),
            drift=drift,
            fingerprint=d["fingerprint"],
            learner=d["learner"],
            config=d["config"],
            data=d["data"],
            versions=d["versions"],
        )
        if system is not None:
            out.check_system(system)
        return out


def _like(t: torch.Tensor, x, single: bool):
    """``t (B,)`` float64 in the type of ``x``: a 0-d value for a single state, ``(B,)`` else."""
    if single:
        t = t.reshape(())
    if isinstance(x, torch.Tensor):
        return t.to(x.dtype) if x.is_floating_point() else t
    return t.numpy()


# --------------------------------------------------------------------------------------------------
# learn
# --------------------------------------------------------------------------------------------------


def learn(
    source,
    *,
    target: str = "delta",
    system: System | None = None,
    points: int = 200,
    draws: int = 50_000,
    dt: float = 0.01,
    design: str = "uniform",
    estimator: str = "quadratic_variation",
    learner: str = "gp",
    kernel: str = "rbf",
    margin: str = "auto",
    delta: float = 0.05,
    beta: float | None = None,
    epsilon: float = 0.0,
    seed: int = 0,
    restarts: int = 3,
    optimizer: str = "lbfgs",
    cells_per_dim: int | None = 24,
    max_cells: int | None = 600,
    noise_structure=None,
    noise_model: str = "plugin",
    basis: str | None = None,
    basis_residual: str = "test",
    drift: str = "known",
    drift_structure=None,
    drift_bound: str = "gp",
    progress: bool = False,
) -> Learned:
    """Collect (or take) data, fit a learner and its margins: one :class:`Learned`.

    Args:
        source: a :class:`System` (Algorithm 1 collects ``points`` × ``draws`` transitions through its sampler),
            a :class:`~ddscbf_gp.data.Dataset` or the path of a dataset ``.npz`` (Δ estimates, ``target="delta"``),
            or a :class:`~ddscbf_gp.data.logs.TransitionLog` of trajectories (cells of ``cells_per_dim`` per axis, coarser
            where more than ``max_cells`` would be occupied: :data:`~ddscbf_gp.data.cells.MAX_CELLS`).
        target: ``delta`` (a GP on Δ of the system's barrier h) or ``sigma`` (one GP per entry of Σ = b bᵀ, with
            margins for every barrier of ``system.barriers`` and ψ̂ of each degree-2 barrier — one union bound
            over the entries covers them all).
        system: the system of a dataset (default: loaded from the dataset's recorded spec) or of a log
            (required); not used with a System.
        estimator: ``quadratic_variation`` (default), ``drift_shifted`` or ``paper`` (Δ on Algorithm-1 data).
        learner: ``gp`` (exact, or sparse above 2 000 points), ``gp-sparse`` or ``mlp`` (Δ on Algorithm-1 data).
        kernel: ``rbf`` or ``matern52`` (GPs). margin: ``auto`` (default: ``band`` for a state of dimension
            ≤ 3, ``lederer-patched`` beyond — the band's grid is too coarse in n ≥ 4), ``band``, ``lederer``,
            ``lederer-patched``, ``paper`` (Δ only), ``beta`` or ``none``.
        delta: failure probability of the margin; beta: the ``beta`` margin's factor (unset: z_(1−δ), the
            one-sided pointwise quantile — a heuristic band); epsilon: Proposition 1's ε.
        noise_structure, noise_model, basis, basis_residual: the Σ / cell fit's settings
            (:func:`~ddscbf_gp.learners.sigma.fit_sigma`; ``basis`` unset: quadratic on cells, none on Δ estimates).
        seed: seeds the collection, the fit and the margin grid (``System.margin_grid``).
        drift: ``known`` (the system's f is trusted) or ``learn``: the drift error d = f_true − f is learned from
            the same transitions (:mod:`~ddscbf_gp.learners.drift`; rows ``drift_structure`` of f may be wrong,
            default all; a row the data are consistent with zero on is dropped, a bound on it still paid:
            ``drift_bound`` ``gp`` (a GP band on |d_i|) or ``bonferroni`` (per point)), Δ/Σ are
            estimated with it removed, δ is split between Δ and the drift coordinates, and the filters built
            from the result add ∇h·d̂ and the drift margin. Δ on Algorithm-1 data or on a log (Δ or Σ target).

    With ``seed = s`` and the defaults this gives the model and margin that ``ddscbf-gp run`` fits for an
    experiment with seed ``s`` (same collect settings, same grid).
    """
    from .data import CollectConfig, Dataset, collect
    from .data.logs import TransitionLog, check_compatible_log
    from .margins.core import check_margin_options, resolve_margin_kind

    check_margin_options(margin, delta=delta, beta=beta, epsilon=epsilon)
    if target not in TARGETS:
        raise ConfigError(f"target: got {target!r}, expected one of {', '.join(TARGETS)}")
    if learner not in LEARNERS:
        raise ConfigError(f"learner: got {learner!r}, expected one of {', '.join(LEARNERS)}")
    if isinstance(source, System):
        if system is not None and system is not source:
            raise ConfigError("system: give the system once (as source), not a second one")
        system = source
    elif isinstance(source, TransitionLog):
        if system is None:
            raise ConfigError(
                "system: a TransitionLog records states and inputs only; pass system=... (the System it was logged on)"
            )
        check_compatible_log(source, system)
    if (
        target == "delta"
        and system is not None
        and (len(system.barriers) > 1 or any(spec.degree == 2 for spec in system.barriers))
    ):
        raise ConfigError(
            f"target: system {system.name} has {len(system.barriers)} barriers (or one of degree 2); a Δ model "
            "learns one barrier's Itô term — use target='sigma' (one Σ model, a margin for every barrier)"
        )
    if drift not in ("known", "learn"):
        raise ConfigError(f"drift: got {drift!r}, expected 'known' or 'learn'")
    drift_opts = _DriftOpts(drift, drift_structure, delta, kernel, restarts, seed, margin, beta, drift_bound)
    cells_cfg = {
        "kernel": kernel,
        "restarts": restarts,
        "noise": noise_model,
        "seed": seed,
        "basis_residual": basis_residual,
    }
    if target == "sigma" or isinstance(source, TransitionLog):
        assert system is not None  # the source itself, or system= (checked above)
        margin = drift_opts.margin = resolve_margin_kind(margin, system.n)
        return _learn_cells(
            source,
            system,
            target=target,
            collect_cfg=CollectConfig(points=points, draws=draws, dt=dt, design=design, seed=seed),
            fit_cfg=cells_cfg,
            basis=basis,
            cells_per_dim=cells_per_dim,
            max_cells=max_cells,
            structure=noise_structure,
            margin=margin,
            delta=delta,
            beta=beta,
            epsilon=epsilon,
            learner=learner,
            drift=drift_opts,
        )
    from .estimators import Estimator
    from .learners import fit_gp, fit_mlp
    from .margins import compute_margin
    from .provenance import versions as pkg_versions
    from .systems import load_system

    est = Estimator.parse(estimator).value
    if isinstance(source, System):
        cfg = CollectConfig(points=points, draws=draws, dt=dt, design=design, seed=seed)
        ds = collect(source, cfg, estimator=est, progress=progress)
    else:
        if isinstance(source, (str, Path)):
            source = Dataset.load(source)
        if not isinstance(source, Dataset):
            raise ConfigError(
                f"source: got {type(source).__name__}, expected a System, a Dataset, the path of a dataset .npz "
                "or a TransitionLog"
            )
        ds = source.with_estimator(est)
        if system is None:
            spec = ds.system.get("spec", ds.system.get("name"))
            if not spec:
                raise ConfigError(
                    "system: the dataset records no system; pass system=... (the System it was collected on)"
                )
            system = load_system(spec, noise_scale=ds.system.get("params", {}).get("noise_scale", 1.0))
        if system.n != ds.points.shape[1]:  # system: given, or loaded from the dataset's spec
            raise ConfigError(f"system: has n={system.n}, the dataset's points have n={ds.points.shape[1]}")
    assert system is not None
    margin = drift_opts.margin = resolve_margin_kind(margin, system.n)
    drift_model = None
    if drift == "learn":
        if est != "quadratic_variation" or learner == "mlp":
            raise ConfigError(
                "drift: 'learn' needs estimator='quadratic_variation' and a GP learner (the paper estimator absorbs "
                "∇h·d into Δ̂)"
            )
        drift_model = drift_opts.fit(ds, system)
        y, se = ds.centred_estimate(system.barrier)
    else:
        y, se = ds.estimate()
    delta_share = drift_opts.share(system)
    model: Any
    if learner == "mlp":
        model = fit_mlp(ds.points, y, seed=seed)
    else:
        model = fit_gp(
            ds.points,
            y,
            se,
            kernel=kernel,
            restarts=restarts,
            seed=seed,
            sparse=True if learner == "gp-sparse" else None,
            optimizer=optimizer,
            basis=basis or "none",
            basis_residual=basis_residual,
        )
    bias_fn = ds.bias_function(system)
    from .margins.band import warn_if_few_draws

    warn_if_few_draws(margin, ds.counts)
    m = compute_margin(
        margin,
        model,
        X=ds.points,
        y=y,
        se=se,
        bias_bound=bias_fn(ds.points),
        bias_fn=bias_fn,
        grid=system.margin_grid(seed=seed),
        domain=system.dynamics.domain,
        delta=delta_share,
        beta=beta,
        epsilon=epsilon,
        seed=seed,
    )
    config = {
        "target": "delta",
        "drift": drift,
        "drift_bound": drift_bound if drift == "learn" else None,
        "learner": learner,
        "kernel": kernel if learner != "mlp" else None,
        "margin": margin,
        "delta": delta,
        "beta": beta,
        "epsilon": epsilon,
        "seed": seed,
        "restarts": restarts,
        "optimizer": optimizer,
        "estimator": est,
    }
    data = {
        "N": ds.N,
        "draws": ds.draws,
        "dt": ds.dt,
        "estimator": est,
        "hash": ds.hash(),
        "source": ds.source,
        "system": system.name,
        "system_spec": system.spec(),
        "collect": dict(ds.config),
    }
    return Learned(
        model=model,
        margin=m,
        fingerprint=system_fingerprint(system),
        learner=learner,
        config=config,
        data=data,
        versions=pkg_versions(),
        drift=drift_model,
    )


class _DriftOpts:
    """:func:`learn`'s drift options, passed to the cell fit."""

    def __init__(self, mode, structure, delta, kernel, restarts, seed, margin, beta, bound="gp"):
        from .learners.drift import DriftConfig

        self.mode = mode
        self.structure = None if structure is None else tuple(structure)
        self.bound = bound
        DriftConfig(structure=self.structure, dropped_bound=bound)  # validates
        self.delta, self.kernel, self.restarts, self.seed, self.margin, self.beta = (
            delta,
            kernel,
            restarts,
            seed,
            margin,
            beta,
        )

    def share(self, system) -> float:
        """δ of each bound (δ itself with the drift known)."""
        if self.mode != "learn":
            return self.delta
        from .margins.drift import drift_share

        return drift_share(self.delta, self.structure, system.n)

    def fit(self, source, system):
        """The drift model with its margins from ``source`` (a Dataset or drift cells)."""
        from .margins.drift import fit_drift_with_margins

        return fit_drift_with_margins(
            source,
            system,
            structure=self.structure,
            dropped_bound=self.bound,
            delta=self.delta,
            margin=self.margin,
            beta=self.beta,
            kernel=self.kernel,
            restarts=self.restarts,
            seed=self.seed,
        )


def _learn_cells(
    source,
    system: System,
    *,
    target: str,
    collect_cfg,
    fit_cfg: dict,
    basis: str | None,
    cells_per_dim,
    structure,
    margin: str,
    max_cells=600,
    delta: float,
    beta: float | None,
    epsilon: float,
    learner: str,
    drift=None,
) -> Learned:
    """:func:`learn` on cells: a Σ model (from a log or Algorithm-1 replicates) or a Δ-GP on a log's cells."""
    from .data.cells import delta_cells, sigma_cells, sigma_cells_replicates
    from .data.logs import TransitionLog
    from .filters import margin_family, sigma_margin_fn, sigma_terms
    from .learners.cell_fit import DEFAULT_BASIS, fit_delta_cells
    from .learners.sigma import fit_sigma
    from .margins import compute_margin, margin_state
    from .provenance import versions as pkg_versions

    if learner != "gp":
        raise ConfigError(
            f"learner: got {learner!r}; Σ models and logs are fitted with exact GPs on cells — use learner='gp'"
        )
    if not isinstance(source, (System, TransitionLog)):
        raise ConfigError(
            f"source: got {type(source).__name__}; target='sigma' needs a System (Algorithm 1) or a TransitionLog"
        )
    basis = basis or DEFAULT_BASIS
    drift_model = None
    if drift is not None and drift.mode == "learn":
        if not isinstance(source, TransitionLog):
            raise ConfigError(
                "drift: 'learn' with target='sigma' needs a TransitionLog; on Algorithm-1 data use target='delta'"
            )
        from .data.cells import drift_cells

        drift_model = drift.fit(
            drift_cells(source, system, cells_per_dim=cells_per_dim, max_cells=max_cells), system
        )
        delta = drift.share(system)
    if isinstance(source, TransitionLog):
        data = {
            "source": "log",
            "transitions": source.num_transitions,
            "episodes": source.episodes,
            "cells_per_dim": cells_per_dim,
        }
        if target == "sigma":
            cells = sigma_cells(
                source,
                system,
                cells_per_dim=cells_per_dim,
                structure=structure,
                drift=drift_model,
                max_cells=max_cells,
            )
        else:
            cells = delta_cells(
                source, system, cells_per_dim=cells_per_dim, drift=drift_model, max_cells=max_cells
            )
        data["cells_per_dim"] = cells.cells_per_dim  # coarser than asked above data.cells.MAX_CELLS
        data["cells_per_dim_requested"] = cells_per_dim
    else:
        data = {"source": "algorithm1", "collect": collect_cfg.to_dict()}
        cells = sigma_cells_replicates(system, collect_cfg, structure=structure)
    data["system"] = system.name
    data["system_spec"] = system.spec()
    grid = system.margin_grid(seed=fit_cfg["seed"])
    domain = system.dynamics.domain
    opts: dict[str, Any] = {"delta": delta, "beta": beta, "epsilon": epsilon}
    seeded = {**opts, "seed": fit_cfg["seed"]}  # the band margin's posterior draws
    margins: dict = {}
    model: Any
    fitted: dict[str, Any]
    if target == "delta":
        model = fit_delta_cells(cells, basis=basis, **fit_cfg)
        m = compute_margin(margin, model, grid=grid, domain=domain, **seeded)
        fitted = {"model": model, "margin": m}
    else:
        model = fit_sigma(cells, system_spec=system.spec(), basis=basis, **fit_cfg)
        if system.barriers:
            fn = sigma_margin_fn(margin, grid=grid, domain=domain, family=margin_family(system), **seeded)
            _, parts = sigma_terms(model, system, fn)
            for name, part in parts.items():
                psi = part["margin_psi"]
                margins[name] = {
                    "h": margin_state(part["margin_h"]),
                    "psi": None if psi is None else margin_state(psi),
                }
        else:
            m = compute_margin(margin, model.for_barrier(system.barrier), grid=grid, domain=domain, **seeded)
            margins[system.barrier.name] = {"h": margin_state(m), "psi": None}
        fitted = {"model": model, "margins": margins}
    config = {"target": target, "learner": "gp", "margin": margin, "basis": basis, **opts, **fit_cfg}
    data.update(cells=int(cells.x.shape[0]), cell_transitions=int(cells.transitions))
    out = Learned(
        **fitted,
        target=target,
        fingerprint=system_fingerprint(system),
        learner="gp",
        config=config,
        data=data,
        versions=pkg_versions(),
        drift=drift_model,
    )
    out.cells = cells
    return out


#: The name of :class:`Learned` before Σ models joined it (kept: bundles and user code use it).
LearnedDelta = Learned
