"""Algorithm 1 (one-step transition sampling), the Dataset type, its npz IO, and recorded transitions.

A :class:`Dataset` holds, per sample point x_i: the input u_i, the number of draws and the
sufficient statistics (sum, sum of squares) of every estimator's per-draw term, plus the
per-point bias bound of the ``paper`` estimator. ``estimates``/``se`` are derived from the
statistics for the dataset's current estimator, and :meth:`Dataset.with_estimator` switches
estimator without re-sampling.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from .._checks import check_finite
from ..errors import ConfigError, DataError, DDSCBFError, DomainError, FormatError, ShapeError
from ..estimators import ESTIMATORS, Estimator, draw_terms, estimate, point_terms, raw_terms, stats_from_raw
from ..provenance import atomic_write_bytes, atomic_write_json, provenance
from ..sde import check_dt, make_generator
from ..systems.base import System

__all__ = [
    "CollectConfig",
    "Dataset",
    "collect",
    "load_transitions",
    "from_transitions",
    "FORMAT_VERSION",
    "RECORDED_KEYS",
]

FORMAT_VERSION = 1
_ARRAYS = ("points", "inputs", "counts", "bias_paper", "sums", "sumsq")
#: per-point innovation statistics (Σ_j e_j, Σ_j e_j², Σ_j ½e_jᵀ∇²h e_j centring term), kept for the drift
#: learner; optional in a file (a dataset written before them reads without, and cannot learn a drift)
_INNOV = ("innov_sums", "innov_sumsq")


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    """Settings of Algorithm 1: ``points`` start states in C × ``draws`` one-step transitions each."""

    points: int = 200
    draws: int = 50_000
    dt: float = 0.01
    design: str = "uniform"  # or "sobol"
    h_min: float = 0.0
    memory_mb: float = 32.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.points < 1:
            raise ConfigError(f"points: got {self.points}, need N >= 1 sample points")
        if self.draws < 2:
            raise ConfigError(
                f"draws: got {self.draws}, need n >= 2 draws per point (the standard error needs two)"
            )
        check_dt(self.dt)
        if self.design not in ("uniform", "sobol"):
            raise ConfigError(f"design: got {self.design!r}, expected 'uniform' or 'sobol'")
        if self.memory_mb <= 0:
            raise ConfigError(f"memory_mb: got {self.memory_mb}, expected a positive budget in MiB")

    def to_dict(self) -> dict:
        return {
            k: getattr(self, k) for k in ("points", "draws", "dt", "design", "h_min", "memory_mb", "seed")
        }


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """Estimates of Δ at N points with their standard errors and the statistics behind them."""

    points: torch.Tensor  # (N, n)
    inputs: torch.Tensor  # (N, p)
    counts: torch.Tensor  # (N,) draws per point
    sums: torch.Tensor  # (N, E) per-estimator sums of the per-draw terms (E = len(ESTIMATORS))
    sumsq: torch.Tensor  # (N, E)
    bias_paper: torch.Tensor  # (N,) ½ Fᵀ∇²h F dt, the paper estimator's leading bias
    dt: float
    innov_sums: torch.Tensor | None = None  # (N, n) Σ_j e_j, e = x' − x − (f + g u) dt
    innov_sumsq: torch.Tensor | None = None  # (N, n) Σ_j e_j² (per coordinate)
    hess: torch.Tensor | None = None  # (N, n, n) ∇²h at the points (the centred QV estimate; not saved)
    estimator: str = Estimator.QUADRATIC_VARIATION.value
    system: dict = field(default_factory=dict)
    source: str = "simulator"
    seed: int | None = None
    config: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        sysname = self.system.get("spec") or self.system.get("name") or "?"
        return (
            f"Dataset(N={self.N}, n={int(self.points.shape[1])}, p={int(self.inputs.shape[1])}, draws={self.draws}, "
            f"dt={self.dt:g}, estimator={self.estimator!r}, source={self.source!r}, system={sysname!r})"
        )

    def __post_init__(self) -> None:
        Estimator.parse(self.estimator)
        N = self.points.shape[0]
        for name, arr, shape in (
            ("inputs", self.inputs, (N, None)),
            ("counts", self.counts, (N,)),
            ("sums", self.sums, (N, len(ESTIMATORS))),
            ("sumsq", self.sumsq, (N, len(ESTIMATORS))),
            ("bias_paper", self.bias_paper, (N,)),
        ):
            if arr.ndim != len(shape) or any(
                e is not None and e != s for e, s in zip(shape, arr.shape, strict=False)
            ):
                raise DataError(
                    f"dataset: {name} has shape {tuple(arr.shape)}, expected {shape} for N={N} points"
                )

    # -- derived --------------------------------------------------------------------------------
    @property
    def has_innovations(self) -> bool:
        """Whether the per-point innovation statistics (the drift learner's data) are present."""
        return self.innov_sums is not None and self.innov_sumsq is not None

    def drift_estimate(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(d̃ (N, n), se (N, n))``: the per-point means of ``e/dt`` — estimates of the drift error
        ``d = f_true − f`` (``E[e] = d dt`` under Euler–Maruyama) — and their standard errors."""
        if not self.has_innovations:
            raise DataError(
                "dataset: no innovation statistics (written by an older ddscbf-gp or built without them); "
                "collect it again to learn a drift"
            )
        c = self.counts.to(torch.float64).unsqueeze(-1)
        mean = self.innov_sums / c
        var = torch.clamp((self.innov_sumsq - self.innov_sums * mean) / torch.clamp(c - 1, min=1), min=0.0)
        return mean / self.dt, torch.sqrt(var / c) / self.dt

    def centred_estimate(self, barrier=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Δ̃ (N,), se (N,))`` of the quadratic-variation estimator centred on each point's mean innovation.

        ``½ tr(∇²h S)/dt`` with ``S`` the per-point sample covariance (ddof 1) of e: unbiased for Δ whatever the
        drift error, where the plain QV term ``½eᵀ∇²h e/dt`` has the bias ``½ dᵀ∇²h d · dt``. ``∇²h`` at the
        points comes from the dataset (set by :func:`collect`) or from ``barrier``. The SE is the plain QV's.
        """
        if self.hess is None and barrier is None:
            raise ConfigError(
                "barrier: the centred estimate needs ∇²h at the points; pass the system's barrier"
            )
        H = self.hess if self.hess is not None else barrier.hessian(self.points)
        d_mean, _ = self.drift_estimate()
        ebar = d_mean * self.dt
        c = self.counts.to(torch.float64)
        j = self._col(Estimator.QUADRATIC_VARIATION.value)
        sq = self.sums[:, j]
        centre = 0.5 * torch.einsum("bn,bnm,bm->b", ebar, H, ebar) / self.dt
        mean = (sq - c * centre) / torch.clamp(c - 1, min=1)
        _, se = estimate(self.sums[:, j], self.sumsq[:, j], self.counts)
        return mean, se

    @property
    def N(self) -> int:
        return int(self.points.shape[0])

    @property
    def draws(self) -> int:
        return int(self.counts.min())

    def _col(self, estimator: str | None = None) -> int:
        return ESTIMATORS.index(Estimator.parse(estimator or self.estimator).value)

    def estimate(self, estimator: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Δ̃ (N,), se (N,))`` for ``estimator`` (default: the dataset's)."""
        j = self._col(estimator)
        return estimate(self.sums[:, j], self.sumsq[:, j], self.counts)

    @property
    def estimates(self) -> torch.Tensor:
        return self.estimate()[0]

    @property
    def se(self) -> torch.Tensor:
        return self.estimate()[1]

    def bias_bound(self, estimator: str | None = None) -> torch.Tensor:
        """Per-point bound on |bias|: ``|½Fᵀ∇²hF dt|`` for ``paper``, 0 for the unbiased estimators
        (exactly unbiased: QV under Euler–Maruyama, drift-shifted for quadratic h)."""
        if Estimator.parse(estimator or self.estimator) is Estimator.PAPER:
            return self.bias_paper.abs()
        return torch.zeros_like(self.bias_paper)

    def bias_function(self, system: System, estimator: str | None = None):
        """``x (B, n) ↦ |bias(x)| (B,)``: the estimator's deterministic bias as a function of the state,
        for margins that need its sup over C (not its values at the training points).

        ``quadratic_variation``: 0 (unbiased under Euler–Maruyama for any h). ``paper``: ``|½FᵀHF·dt|``
        and ``drift_shifted``: 0 — both exact only for a quadratic barrier, so a non-quadratic h raises
        :class:`ConfigError` (the leading-order formula is not a bound). ``F = f + g u`` at the data's
        input, which must then be the same at every point.
        """
        est = Estimator.parse(estimator or self.estimator)
        if est is Estimator.QUADRATIC_VARIATION:
            return lambda x: torch.zeros(x.shape[0], dtype=torch.float64)
        if not system.barrier.is_quadratic():
            raise ConfigError(
                f"estimator: {est.value!r} has a bias bound only for a quadratic barrier (½FᵀHF·dt is its leading "
                f"term, not a bound, for h = {system.barrier.name}); use estimator='quadratic_variation'"
            )
        if est is Estimator.DRIFT_SHIFTED:
            return lambda x: torch.zeros(x.shape[0], dtype=torch.float64)
        u0 = self.inputs[:1].to(torch.float64)
        if not bool((self.inputs == self.inputs[:1]).all()):
            raise ConfigError(
                "inputs: the paper estimator's bias ½FᵀHF·dt depends on u; a bias function over C needs "
                "data taken at one common input (default 0)"
            )
        dt = self.dt

        def bias(x: torch.Tensor) -> torch.Tensor:
            x = x.to(torch.float64)
            return point_terms(system, x, u0.expand(x.shape[0], -1), dt)["bias_paper"].abs()

        return bias

    def with_estimator(self, estimator: str) -> Dataset:
        """The same samples, re-estimated with another estimator (no re-sampling)."""
        return replace(self, estimator=Estimator.parse(estimator).value)

    def hash(self) -> str:
        """sha256 of the training data (points, estimates, SEs) of the current estimator."""
        est, se = self.estimate()
        h = hashlib.sha256()
        for t in (self.points, est, se):
            h.update(t.detach().to(torch.float64).contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    def metadata(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "ddscbf_gp_version": __version__,
            "estimator": self.estimator,
            "dt": self.dt,
            "N": self.N,
            "n": int(self.points.shape[1]),
            "p": int(self.inputs.shape[1]),
            "estimators": list(ESTIMATORS),
            "system": self.system,
            "source": self.source,
            "seed": self.seed,
            "config": self.config,
            **self.meta,
        }

    # -- IO -------------------------------------------------------------------------------------
    def save(self, path: str | Path, *, sidecar: bool = True) -> Path:
        """Write ``path`` (.npz, no pickle: the metadata is a JSON string array) and ``path.json``; atomic."""
        path = Path(path)
        meta = self.metadata()
        buf = io.BytesIO()
        extra = {k: getattr(self, k).detach().cpu().numpy() for k in _INNOV if getattr(self, k) is not None}
        np.savez(
            buf,
            **{k: getattr(self, k).detach().cpu().numpy() for k in _ARRAYS},
            **extra,
            metadata=np.array(json.dumps(meta)),
        )
        atomic_write_bytes(path, buf.getvalue())
        if sidecar:
            atomic_write_json(path.with_suffix(path.suffix + ".json"), meta)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a dataset written by :meth:`save`; a corrupt, truncated or mismatched file raises :class:`DataError`."""
        path = Path(path)
        if not path.is_file():
            raise DataError(
                f"dataset: {str(path)!r} does not exist; create it with `ddscbf-gp collect ... --out {path}`"
            )
        try:
            with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
                files = set(z.files)
                if "metadata" not in files:
                    raise DataError(
                        f"dataset: {str(path)!r} is an .npz but not a ddscbf-gp dataset (no 'metadata'; it holds "
                        f"{sorted(files)[:8]}); recorded transitions go through data.from_transitions (docs/tutorials/recorded-transitions.md)"
                    )
                meta = json.loads(str(z["metadata"]))
                if not isinstance(meta, dict):
                    raise DataError(
                        f"dataset: {str(path)!r} has metadata of type {type(meta).__name__}, not a ddscbf-gp dataset"
                    )
                _check_format(path, meta, files)
                arrays = {k: z[k] for k in _ARRAYS}
                innov = {k: z[k] for k in _INNOV if k in files}
        except DDSCBFError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError) as exc:
            raise DataError(
                f"dataset: {str(path)!r} is corrupt or truncated ({type(exc).__name__}: {exc}); collect it again"
            ) from exc
        if list(meta.get("estimators", [])) != list(ESTIMATORS):
            raise FormatError(
                f"dataset: {str(path)!r} (written by ddscbf-gp {meta.get('ddscbf_gp_version', '?')}) stores estimators "
                f"{meta.get('estimators')}; this is ddscbf-gp {__version__}, which expects {list(ESTIMATORS)}; collect it again"
            )
        N, n = meta["N"], meta["n"]
        if arrays["points"].shape != (N, n):
            raise DataError(f"dataset: points have shape {arrays['points'].shape}, metadata says ({N}, {n})")
        for k, v in arrays.items():
            if k != "counts" and not np.isfinite(v).all():
                raise DataError(f"dataset: {k} holds non-finite values; the file is corrupt")
        known = {
            "format_version",
            "ddscbf_gp_version",
            "estimator",
            "dt",
            "N",
            "n",
            "p",
            "estimators",
            "system",
            "source",
            "seed",
            "config",
        }
        for k, v in innov.items():
            if v.shape != (N, n) or not np.isfinite(v).all():
                raise DataError(f"dataset: {k} has shape {v.shape} or non-finite values, expected ({N}, {n})")
        return cls(
            **{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()},
            **{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in innov.items()},
            dt=float(meta["dt"]),
            estimator=meta["estimator"],
            system=meta.get("system", {}),
            source=meta.get("source", "simulator"),
            seed=meta.get("seed"),
            config=meta.get("config", {}),
            meta={k: v for k, v in meta.items() if k not in known},
        )


_META_KEYS = ("N", "n", "dt", "estimator")


def _check_format(path: Path, meta: dict, files: set) -> None:
    """A dataset from another package version/format: one message naming both versions (never a KeyError)."""
    fv, theirs = meta.get("format_version"), meta.get("ddscbf_gp_version", "unknown")
    missing = [k for k in _META_KEYS if k not in meta] + [k for k in _ARRAYS if k not in files]
    if fv != FORMAT_VERSION or missing:
        what = f"dataset format {fv}" if fv != FORMAT_VERSION else f"dataset format {fv} but lacks {missing}"
        raise FormatError(
            f"dataset: {str(path)!r} was written by ddscbf-gp {theirs} ({what}); this is ddscbf-gp {__version__}, "
            f"which reads dataset format {FORMAT_VERSION}: re-create it with this version (ddscbf-gp collect ... or "
            f"from_transitions) or read it with ddscbf-gp {theirs}"
        )


def collect(
    system: System,
    config: CollectConfig = CollectConfig(),
    *,
    estimator: str = Estimator.QUADRATIC_VARIATION.value,
    inputs: torch.Tensor | None = None,
    points: torch.Tensor | None = None,
    progress: bool = False,
) -> Dataset:
    """Algorithm 1: N start points in C, n one-step EM transitions from each (reset after each), batched.

    The draws are processed in blocks of (points × draws) sized to ``config.memory_mb``; per
    block only the per-point sums are kept, so memory never exceeds the budget. ``inputs``
    ``(N, p)`` sets u_i (default 0). ``points`` overrides the sampled design (they must lie in C).
    """
    Estimator.parse(estimator)
    gen = make_generator(config.seed)
    n, p, d = system.n, system.p, system.d
    if points is None:
        x = system.barrier.sample(config.points, gen, h_min=config.h_min, method=config.design)
    else:
        x = system.barrier.check_in_safe_set(points, "points")
    N = x.shape[0]
    u = torch.zeros(N, p, dtype=x.dtype) if inputs is None else inputs.to(x.dtype)
    if u.shape != (N, p):
        raise ShapeError(f"inputs: got shape {tuple(u.shape)}, expected ({N}, {p})")
    check_finite(u, "inputs")
    sampler = system.sampler()
    m = config.draws
    # bytes per (point, draw), float64: xi (d) + x_next (n) + innovations (n) + temporaries + a, q and squares
    per_draw = 8 * (d + 4 * n + 8)
    budget = int(config.memory_mb * 2**20)
    draw_block = max(2, min(m, budget // per_draw))
    point_block = max(1, min(N, budget // (per_draw * draw_block)))
    F = system.dynamics.drift(x, u)
    bad = ~torch.isfinite(F).all(-1)
    if bool(bad.any()):
        first = x[bad][0].tolist()
        raise DomainError(
            f"f/g: the drift f(x) + g(x)u is NaN/inf at {int(bad.sum())} of the {N} sample points in C (first at x = "
            f"{[round(v, 6) for v in first]}); the system's f and g must be finite on C"
        )
    pt_all = point_terms(system, x, u, config.dt)
    raw = torch.zeros(N, 4, dtype=x.dtype)  # Σa, Σa², Σq, Σq² (estimators.raw_terms)
    e_sum = torch.zeros(N, n, dtype=x.dtype)  # Σe, Σe² per coordinate: the drift learner's statistics
    e_sumsq = torch.zeros(N, n, dtype=x.dtype)
    blocks = [(i, j) for i in range(0, N, point_block) for j in range(0, m, draw_block)]
    bar = _progress(progress, len(blocks), f"collect {N}×{m}")
    for i, j in blocks:
        sl = slice(i, min(i + point_block, N))
        mm = min(draw_block, m - j)
        xi = torch.randn((sl.stop - sl.start, mm, d), generator=gen, dtype=x.dtype)
        x_next, e = sampler.step_draws_innovations(x[sl], u[sl], config.dt, xi)
        pt = {k: v[sl] for k, v in pt_all.items()}
        a, q = raw_terms(system, pt, x[sl], x_next, config.dt, e)
        raw[sl] += torch.stack([a.sum(1), (a * a).sum(1), q.sum(1), (q * q).sum(1)], -1)
        e_sum[sl] += e.sum(1)
        e_sumsq[sl] += (e * e).sum(1)
        if bar is not None:
            bar[0].advance(bar[1])
    if bar is not None:
        bar[0].stop()
    check_finite(raw, "collected statistics")
    counts = torch.full((N,), m, dtype=torch.long)
    sums, sumsq = stats_from_raw(pt_all, raw, counts, config.dt)
    return Dataset(
        points=x,
        inputs=u,
        counts=counts,
        sums=sums,
        sumsq=sumsq,
        bias_paper=pt_all["bias_paper"],
        dt=config.dt,
        innov_sums=e_sum,
        innov_sumsq=e_sumsq,
        hess=pt_all["hess"],
        estimator=Estimator.parse(estimator).value,
        system=system.spec(),
        source="simulator",
        seed=config.seed,
        config=config.to_dict(),
        meta={"provenance": provenance(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
    )


def _progress(enabled: bool, total: int, label: str):
    if not enabled or total < 4:
        return None
    from rich.progress import Progress

    prog = Progress(transient=True)
    prog.start()
    return prog, prog.add_task(label, total=total)


# -- recorded transitions ---------------------------------------------------------------------------

RECORDED_KEYS = ("x", "x_next", "u", "dt")


def load_transitions(path: str | Path) -> dict[str, np.ndarray]:
    """Read a recorded-transition file (.npz with ``x (M, n)``, ``x_next (M, n)``, ``u (M, p)``, ``dt``,
    optional ``group (M,)`` ints) and validate it; bad files raise :class:`DataError` naming the array."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"transitions: {str(path)!r} does not exist")
    try:
        with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise DataError(f"transitions: {str(path)!r} is not a readable .npz ({exc})") from exc
    missing = [k for k in RECORDED_KEYS if k not in arrays]
    if missing:
        raise DataError(
            f"transitions: {str(path)!r} lacks {missing}; it needs arrays x (M,n), x_next (M,n), u (M,p) and scalar dt"
        )
    return arrays


def from_transitions(
    system: System,
    x,
    x_next,
    u,
    dt: float,
    *,
    group=None,
    estimator: str = Estimator.QUADRATIC_VARIATION.value,
    source: str = "recorded",
) -> Dataset:
    """A :class:`Dataset` from recorded transitions ``x (M, n) → x_next (M, n)`` under ``u (M, p)``.

    Transitions are grouped into sample points by ``group (M,)`` or, if absent, by identical
    start states. Only the known drift (f, g) and h of ``system`` are used; no simulator is needed.
    """
    dt = check_dt(float(np.asarray(dt)))
    x, x_next, u = (torch.as_tensor(np.asarray(a), dtype=torch.float64) for a in (x, x_next, u))
    M = x.shape[0]
    n, p = system.n, system.p
    for name, arr, shape in (("x", x, (M, n)), ("x_next", x_next, (M, n)), ("u", u, (M, p))):
        if tuple(arr.shape) != shape:
            raise DataError(
                f"transitions: {name} has shape {tuple(arr.shape)}, expected {shape} (M={M} transitions of x)"
            )
        if not torch.isfinite(arr).all():
            raise DataError(
                f"transitions: {name} holds {int((~torch.isfinite(arr)).sum())} NaN/inf entries; drop those transitions"
            )
    if group is None:
        _, inv = np.unique(x.numpy(), axis=0, return_inverse=True)
        group = inv.reshape(-1)
    group = torch.as_tensor(np.asarray(group), dtype=torch.long)
    if group.shape != (M,):
        raise DataError(f"transitions: group has shape {tuple(group.shape)}, expected ({M},)")
    G = int(group.max()) + 1
    counts = torch.bincount(group, minlength=G)
    if (counts < 2).any():
        raise DataError(
            f"transitions: {int((counts < 2).sum())} sample points have fewer than 2 transitions; need n >= 2 per point"
        )
    first = torch.full((G,), M, dtype=torch.long).scatter_reduce(0, group, torch.arange(M), reduce="amin")
    pts = x[first]
    system.barrier.check_in_safe_set(pts, "transitions x")
    pt = point_terms(system, x, u, dt)
    terms = draw_terms(system, pt, x, x_next.unsqueeze(1), dt)
    stacked = torch.stack([terms[e][:, 0] for e in ESTIMATORS], dim=-1)
    sums = torch.zeros(G, len(ESTIMATORS), dtype=torch.float64).index_add_(0, group, stacked)
    sumsq = torch.zeros_like(sums).index_add_(0, group, stacked * stacked)
    bias = torch.zeros(G, dtype=torch.float64).index_add_(0, group, pt["bias_paper"]) / counts
    u_pts = torch.zeros(G, p, dtype=torch.float64).index_add_(0, group, u) / counts.unsqueeze(-1)
    e = x_next - x - pt["F"] * dt
    e_sum = torch.zeros(G, n, dtype=torch.float64).index_add_(0, group, e)
    e_sumsq = torch.zeros(G, n, dtype=torch.float64).index_add_(0, group, e * e)
    return Dataset(
        points=pts,
        inputs=u_pts,
        counts=counts,
        sums=sums,
        sumsq=sumsq,
        bias_paper=bias,
        dt=dt,
        innov_sums=e_sum,
        innov_sumsq=e_sumsq,
        hess=system.barrier.hessian(pts),
        estimator=Estimator.parse(estimator).value,
        system=system.spec(),
        source=source,
        meta={"provenance": provenance(), "transitions": M},
    )
