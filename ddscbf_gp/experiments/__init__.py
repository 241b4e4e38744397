"""Experiments: TOML files → frozen configs → collect → fit (GP and MLP) → closed-loop Monte Carlo of all methods.

The pinned experiments of DESIGN.md §4 ship as ``pendulum.toml``, ``polynomial-s010.toml`` and
``polynomial-s015.toml`` in this folder; ``load_experiment`` takes one of those names or a path.
"""

from __future__ import annotations

import dataclasses
import difflib
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..controllers import NOMINAL_KINDS, Controller, make_nominal
from ..data import CollectConfig, Dataset, collect
from ..errors import ConfigError
from ..estimators import Estimator
from ..filters import METHODS, FilterConfig, make_filter
from ..margins import _jsonable
from ..montecarlo import RolloutResult, rollout
from ..provenance import provenance
from ..sde import make_generator
from ..stats import paired_difference
from ..systems import System, load_system

HERE = Path(__file__).resolve().parent
PINNED = ("pendulum", "polynomial-s010", "polynomial-s015")


@dataclass(frozen=True, kw_only=True)
class X0Config:
    """Initial states: ``uniform`` in {h ≥ h_min} ∩ X, or ``nominal_unsafe``: uniform in C among the
    states from which the noise-free nominal controller alone leaves C within ``horizon`` seconds, or
    ``start``: a multi-barrier system's own start distribution (see ``experiments.multi``)."""

    kind: str = "uniform"
    h_min: float = 0.0
    horizon: float | None = None

    def __post_init__(self):
        if self.kind not in ("uniform", "nominal_unsafe", "start"):
            raise ConfigError(f"x0.kind: got {self.kind!r}, expected 'uniform', 'nominal_unsafe' or 'start'")


@dataclass(frozen=True, kw_only=True)
class DataConfig:
    points: int = 200
    draws: int = 50_000
    estimator: str = Estimator.QUADRATIC_VARIATION.value
    design: str = "uniform"
    h_min: float = 0.0
    memory_mb: float = 32.0
    # trajectory logs (issue 14; see ddscbf_gp/logs.py and experiments/logged.py)
    source: str = "algorithm1"  # or "rollouts" | "log"
    policy: str = "nominal"
    exploration: float = 0.0
    episodes: int = 100
    episode_horizon: float = 1.0
    log: str | None = None
    transitions: int | None = None
    cells_per_dim: int = 24

    def __post_init__(self):
        Estimator.parse(self.estimator)
        if self.source not in ("algorithm1", "rollouts", "log"):
            raise ConfigError(f"data.source: got {self.source!r}, expected 'algorithm1', 'rollouts' or 'log'")
        if self.source == "log" and not self.log:
            raise ConfigError("data.log: source = 'log' needs log = 'path/to/log.csv' (or .npz)")


@dataclass(frozen=True, kw_only=True)
class GPConfig:
    kernel: str = "rbf"
    mean: str = "constant"
    margin: str = "lederer"
    delta: float = 0.05
    beta: float = 2.0
    epsilon: float = 0.0
    restarts: int = 3
    optimizer: str = (
        "lbfgs"  # lbfgs (L-BFGS-B on the analytic exact MLL) | adam (the original fixed-step Adam)
    )
    target: str = "delta"  # or "sigma": a barrier-agnostic model of Σ = b bᵀ (learners/sigma.py)
    noise_structure: tuple | None = None  # rows of b that may be non-zero (Σ-mode)
    noise_model: str = "plugin"  # or "empirical" (Σ-mode and Δ-mode on logs)

    def __post_init__(self):
        if self.optimizer not in ("lbfgs", "adam"):
            raise ConfigError(f"gp.optimizer: got {self.optimizer!r}, expected 'lbfgs' or 'adam'")
        if not isinstance(self.restarts, int) or self.restarts < 1:
            raise ConfigError(f"gp.restarts: got {self.restarts!r}, need an integer >= 1")
        if self.target not in ("delta", "sigma"):
            raise ConfigError(f"gp.target: got {self.target!r}, expected 'delta' or 'sigma'")


@dataclass(frozen=True, kw_only=True)
class MLPConfig:
    epochs: int = 500
    lr: float = 1e-3
    estimator: str = Estimator.PAPER.value

    def __post_init__(self):
        Estimator.parse(self.estimator)


@dataclass(frozen=True, kw_only=True)
class NominalConfig:
    """``system`` (the system's own nominal law), ``zero``, ``linear`` (u = −Kx) or ``clf`` (min-norm CLF-QP, V = |x|²)."""

    kind: str = "system"
    K: tuple | None = None
    gamma: float = 1.0

    def __post_init__(self):
        if self.kind not in NOMINAL_KINDS:
            raise ConfigError(
                f"nominal.kind: got {self.kind!r}, expected 'system', 'zero', 'linear' or 'clf'"
            )
        if self.kind == "linear" and self.K is None:
            raise ConfigError("nominal.K: a linear nominal controller needs K = [[...], ...] (p × n)")


@dataclass(frozen=True, kw_only=True)
class Experiment:
    name: str
    system: str
    noise_scale: float = 1.0
    dt: float = 0.01
    horizon: float = 10.0
    trajectories: int = 1000
    seed: int = 0
    methods: tuple = METHODS
    x0: X0Config = field(default_factory=X0Config)
    data: DataConfig = field(default_factory=DataConfig)
    gp: GPConfig = field(default_factory=GPConfig)
    mlp: MLPConfig = field(default_factory=MLPConfig)
    nominal: NominalConfig = field(default_factory=NominalConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    paper: dict = field(default_factory=dict)
    description: str = ""

    def __post_init__(self):
        if self.trajectories < 1:
            raise ConfigError(f"trajectories: got {self.trajectories}, need K >= 1")
        if not self.noise_scale >= 0:
            raise ConfigError(f"noise_scale: got {self.noise_scale}, need a scale >= 0")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ConfigError(f"methods: unknown {bad}; valid methods are {list(METHODS)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def collect_config(self, **overrides) -> CollectConfig:
        """The Algorithm-1 :class:`~ddscbf_gp.data.CollectConfig` of ``[data]`` with this experiment's ``dt`` and
        ``seed`` (the one place it is built); ``overrides`` replace fields (e.g. ``points=``, ``seed=``)."""
        d = self.data
        cfg = CollectConfig(
            points=d.points,
            draws=d.draws,
            dt=self.dt,
            design=d.design,
            h_min=d.h_min,
            memory_mb=d.memory_mb,
            seed=self.seed,
        )
        return dataclasses.replace(cfg, **overrides) if overrides else cfg

    def with_overrides(self, **kw) -> Experiment:
        """Top-level or dotted (``data.estimator``) overrides; ``None`` values are ignored."""
        top, nested = {}, {}
        for k, v in kw.items():
            if v is None:
                continue
            if "." in k:
                sec, key = k.split(".", 1)
                nested.setdefault(sec, {})[key] = v
            else:
                top[k] = v
        for sec, vals in nested.items():
            top[sec] = dataclasses.replace(getattr(self, sec), **vals)
        return dataclasses.replace(self, **top)


_SECTIONS = {
    "x0": X0Config,
    "data": DataConfig,
    "gp": GPConfig,
    "mlp": MLPConfig,
    "nominal": NominalConfig,
    "filter": FilterConfig,
}


def _check_keys(given: dict, cls, where: str) -> None:
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in given:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                f"{where}: unknown key {key!r}{hint}; valid keys are {', '.join(valid)} (this is ddscbf-gp "
                f"{__version__}; a file written for another version may use other keys)"
            )


_SCALAR_TYPES = {int: (int,), float: (int, float), str: (str,), bool: (bool,)}


def _check_types(given: dict, cls, where: str) -> None:
    """A value whose type differs from its field's default (e.g. ``trajectories = "many"``): one error naming the key."""
    for f in dataclasses.fields(cls):
        if f.name not in given or f.default is dataclasses.MISSING or f.default is None:
            continue
        want = _SCALAR_TYPES.get(type(f.default))
        val = given[f.name]
        if want is None or val is None:
            continue
        if not isinstance(val, want) or (bool not in want and isinstance(val, bool)):
            raise ConfigError(
                f"{where}: {f.name} = {val!r} is a {type(val).__name__}, expected a {type(f.default).__name__} "
                f"(e.g. {f.name} = {f.default!r})"
            )


def experiment_from_dict(raw: dict, *, source: str = "<dict>") -> Experiment:
    """Build and validate an :class:`Experiment` from a parsed TOML table."""
    raw = dict(raw)
    _check_keys(raw, Experiment, source)
    _check_types(raw, Experiment, source)
    kw = {}
    for key, val in raw.items():
        if key in _SECTIONS:
            if not isinstance(val, dict):
                raise ConfigError(f"{source}: [{key}] must be a table")
            _check_keys(val, _SECTIONS[key], f"{source} [{key}]")
            _check_types(val, _SECTIONS[key], f"{source} [{key}]")
            val = {
                k: (tuple(tuple(r) if isinstance(r, list) else r for r in v) if isinstance(v, list) else v)
                for k, v in val.items()
            }
            kw[key] = _SECTIONS[key](**val)
        elif key == "methods":
            kw[key] = tuple(val)
        else:
            kw[key] = val
    if "name" not in kw or "system" not in kw:
        raise ConfigError(f"{source}: an experiment needs `name` and `system`")
    return Experiment(**kw)


def load_experiment(spec: str | Path) -> Experiment:
    """A pinned experiment by name (``pendulum``, ``polynomial-s010``, ``polynomial-s015``) or a TOML path.

    A relative ``system = "file.py:factory"`` in a TOML file is resolved against the file's folder.
    """
    path = Path(spec)
    if not path.suffix and (HERE / f"{spec}.toml").is_file():
        path = HERE / f"{spec}.toml"
    if not path.is_file():
        raise ConfigError(
            f"experiment: {str(spec)!r} is neither a pinned experiment ({', '.join(PINNED)}) nor a TOML file"
        )
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"experiment: {path} is not valid TOML: {exc}") from exc
    sysspec = raw.get("system", "")
    if isinstance(sysspec, str) and ":" in sysspec and not Path(sysspec.split(":")[0]).is_absolute():
        cand = path.parent / sysspec.split(":")[0]
        if cand.is_file():
            raw["system"] = f"{cand}:{sysspec.split(':', 1)[1]}"
    logspec = raw.get("data", {}).get("log") if isinstance(raw.get("data"), dict) else None
    if isinstance(logspec, str) and not Path(logspec).is_absolute() and (path.parent / logspec).is_file():
        raw["data"] = {**raw["data"], "log": str(path.parent / logspec)}
    return experiment_from_dict(raw, source=str(path))


# -- running -------------------------------------------------------------------------------------------


def nominal_controller(exp: Experiment, system: System) -> Controller:
    """The experiment's ``[nominal]`` controller (:func:`ddscbf_gp.controllers.make_nominal`)."""
    nc = exp.nominal
    return make_nominal(system, nc.kind, K=nc.K, gamma=nc.gamma)


def initial_states(exp: Experiment, system: System, nominal: Controller) -> torch.Tensor:
    """``(K, n)`` initial states per ``exp.x0`` (seeded by ``exp.seed``)."""
    gen = make_generator(exp.seed + 17)
    K = exp.trajectories
    h_min = max(exp.x0.h_min, 1e-9)
    if exp.x0.kind == "uniform":
        return system.barrier.sample(K, gen, h_min=h_min)
    if exp.x0.kind == "start":
        raise ConfigError(
            "x0.kind: 'start' needs a multi-barrier system with a start distribution; use 'uniform'"
        )
    horizon = exp.x0.horizon or exp.horizon
    pol = lambda x: system.dynamics.inputs.clip(nominal(x))  # noqa: E731
    kept, have = [], 0
    for _ in range(200):
        cand = system.barrier.sample(max(4 * K, 1000), gen, h_min=h_min)
        res = rollout(system, pol, cand, dt=exp.dt, horizon=horizon, seed=0, noise=False)
        sel = cand[torch.as_tensor(~res.safe & ~res.left_domain)]
        kept.append(sel)
        have += sel.shape[0]
        if have >= K:
            return torch.cat(kept)[:K]
    raise ConfigError(
        "x0: the noise-free nominal controller leaves C from almost no state; use x0.kind = 'uniform'"
    )


@dataclass
class ExperimentRun:
    """Everything one run produced: configs, data, models, per-method rollouts, timings and the JSON summary."""

    experiment: Experiment
    system: System
    dataset: Dataset | None
    gp: object
    margin: object
    mlp: object
    x0: torch.Tensor
    results: dict[str, RolloutResult]
    timings: dict[str, float]

    def __repr__(self) -> str:
        rates = ", ".join(f"{m}={100 * float(r.safe.mean()):.1f}%" for m, r in self.results.items())
        return (
            f"ExperimentRun({self.experiment.name!r}, system={self.system.name!r}, N={self.dataset.N if self.dataset is not None else 0}, "
            f"K={self.x0.shape[0]}, safe: {rates})"
        )

    def summary(self) -> dict:
        exp = self.experiment
        ref = self.results.get("scbf")
        methods = {}
        for name, res in self.results.items():
            s = res.summary()
            if ref is None:
                s["diff_vs_scbf"] = None
            elif name == "scbf":
                s["diff_vs_scbf"] = [0.0, 0.0, 0.0]
            else:
                s["diff_vs_scbf"] = list(paired_difference(res.safe, ref.safe))
            s.pop("diff_vs_reference", None)
            methods[name] = s
        return {
            "experiment": exp.name,
            "seed": exp.seed,
            "noise_scale": exp.noise_scale,
            "estimator": exp.data.estimator,
            "qp": exp.filter.qp,
            "methods": methods,
            "paper": dict(exp.paper),
            "margin": self.margin.to_dict() if self.margin is not None else None,
            "gp": {
                "hyperparameters": getattr(self.gp, "hyperparameters", None),
                "fit_seconds": getattr(self.gp, "fit_seconds", None),
                "fit": fit_report(self.gp),
            },
            "seconds": float(sum(self.timings.values())),
            "timings": dict(self.timings),
            "config": exp.to_dict(),
            "provenance": provenance(),
            **(
                {"logged": _jsonable(self.logged_info)}
                if getattr(self, "logged_info", None) is not None
                else {}
            ),
        }


def fit_report(model) -> dict | None:
    """``converged``, ``iterations``, ``failed_restarts``, ``optimizer`` and the MLL of a GP fit (None without a GP)."""
    info = getattr(model, "fit_info", None)
    if info is None:
        return None
    src = info.get("init_from_subset", info) if info.get("path") == "sparse" else info
    return {
        "optimizer": src.get("optimizer", info.get("optimizer")),
        "converged": src.get("converged"),
        "iterations": src.get("iterations"),
        "total_iterations": src.get("total_iterations"),
        "failed_restarts": src.get("failed_restarts"),
        "restarts": len(src.get("restarts", [])),
        "neg_mll_per_point": src.get("best_neg_mll"),
        "gpytorch_numerical_warnings": info.get("gpytorch_numerical_warnings"),
        "path": info.get("path"),
    }


def fit_gp_model(exp: Experiment, system: System, ds: Dataset):
    """The GP on the dataset's estimator and its margin (``exp.gp``); returns ``(gp, margin)``."""
    from ..learners import fit_gp
    from ..margins import compute_margin

    y, se = ds.estimate()
    gp = fit_gp(
        ds.points,
        y,
        se,
        kernel=exp.gp.kernel,
        mean=exp.gp.mean,
        restarts=exp.gp.restarts,
        seed=exp.seed,
        optimizer=exp.gp.optimizer,
    )
    grid = system.margin_grid(seed=exp.seed)
    bias_fn = ds.bias_function(system)
    margin = compute_margin(
        exp.gp.margin,
        gp,
        X=ds.points,
        y=y,
        se=se,
        bias_bound=bias_fn(ds.points),
        bias_fn=bias_fn,
        grid=grid,
        domain=system.dynamics.domain,
        delta=exp.gp.delta,
        beta=exp.gp.beta,
        epsilon=exp.gp.epsilon,
    )
    return gp, margin


def fit_mlp_model(exp: Experiment, ds: Dataset):
    """The paper's MLP on ``exp.mlp.estimator``'s estimates of the same samples (default ``paper``)."""
    from ..learners import fit_mlp

    y_nn, _ = ds.estimate(exp.mlp.estimator)
    return fit_mlp(ds.points, y_nn, epochs=exp.mlp.epochs, lr=exp.mlp.lr, seed=exp.seed)


def fit_models(exp: Experiment, system: System, ds: Dataset):
    """``(gp, margin, mlp)``: the GP with its margin on the experiment's estimator and the paper's MLP."""
    gp, margin = fit_gp_model(exp, system, ds)
    return gp, margin, fit_mlp_model(exp, ds)


def simulate_methods(
    exp, system, nominal, x0, methods, *, gp=None, mlp=None, margin=None, record=0, timings=None
) -> dict:
    """Closed-loop Monte Carlo of ``methods`` from ``x0 (K, n)`` on common random numbers (the same Brownian
    paths for every method); ``gp``/``margin`` serve ``ddscbf-gp``, ``mlp`` serves ``ddscbf-nn``. Per-method
    seconds go to ``timings["mc:METHOD"]``."""
    results = {}
    noise_seed = exp.seed + 1000
    for method in methods:
        t = time.perf_counter()
        filt = make_filter(
            method,
            system,
            nominal,
            exp.filter,
            model=mlp if method == "ddscbf-nn" else gp,
            margin=margin if method == "ddscbf-gp" else None,
        )
        results[method] = rollout(
            system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=noise_seed, record=record
        )
        if timings is not None:
            timings[f"mc:{method}"] = time.perf_counter() - t
    return results


def run_experiment(
    exp: Experiment, *, record: int = 0, progress: bool = False, model: str | Path | None = None
) -> ExperimentRun:
    """collect → fit (GP and MLP) → closed-loop Monte Carlo of every method on common random numbers.

    Trajectory logs (``data.source`` ``rollouts``/``log``), Σ-mode (``gp.target = "sigma"``) and a
    saved Σ ``model`` (skips collection and fitting) run through :func:`.logged.run_logged`.
    """
    if model is None and exp.data.source == "algorithm1" and load_system(exp.system).barriers:
        from .multi import run_multi_experiment  # several barriers (Δ- or Σ-mode): experiments/multi.py

        return run_multi_experiment(exp, record=record, progress=progress)
    if model is not None or exp.data.source != "algorithm1" or exp.gp.target != "delta":
        from .logged import run_logged

        return run_logged(exp, record=record, model=model)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    if system.barriers:  # several barriers: per-barrier models and the m-constraint filter
        from .multi import run_multi_experiment

        return run_multi_experiment(exp, system=system, record=record, progress=progress)
    d = exp.data
    learned = [m for m in exp.methods if m in ("ddscbf-gp", "ddscbf-nn")]
    ds = (
        collect(
            system,
            exp.collect_config(),
            estimator=d.estimator,
            progress=progress,
        )
        if learned
        else None
    )  # the CBF and the oracle SCBF learn nothing
    timings["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    gp, margin = fit_gp_model(exp, system, ds) if "ddscbf-gp" in exp.methods else (None, None)
    mlp = fit_mlp_model(exp, ds) if "ddscbf-nn" in exp.methods else None
    timings["fit"] = time.perf_counter() - t
    t = time.perf_counter()
    nominal = nominal_controller(exp, system)
    x0 = initial_states(exp, system, nominal)
    timings["x0"] = time.perf_counter() - t
    results = simulate_methods(
        exp, system, nominal, x0, exp.methods, gp=gp, mlp=mlp, margin=margin, record=record, timings=timings
    )
    return ExperimentRun(exp, system, ds, gp, margin, mlp, x0, results, timings)


def safe_flags(run: ExperimentRun) -> dict[str, np.ndarray]:
    return {m: r.safe for m, r in run.results.items()}
