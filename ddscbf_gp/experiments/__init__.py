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

from ..controllers import Controller, checked, clf_qp, linear_feedback, zero
from ..data import CollectConfig, Dataset, collect
from ..errors import ConfigError
from ..estimators import Estimator
from ..filters import METHODS, FilterConfig, make_filter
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

    def __post_init__(self):
        Estimator.parse(self.estimator)


@dataclass(frozen=True, kw_only=True)
class GPConfig:
    kernel: str = "rbf"
    mean: str = "constant"
    margin: str = "lederer"
    delta: float = 0.05
    beta: float = 2.0
    epsilon: float = 0.0
    restarts: int = 3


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
        if self.kind not in ("system", "zero", "linear", "clf"):
            raise ConfigError(f"nominal.kind: got {self.kind!r}, expected 'system', 'zero', 'linear' or 'clf'")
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


_SECTIONS = {"x0": X0Config, "data": DataConfig, "gp": GPConfig, "mlp": MLPConfig, "nominal": NominalConfig, "filter": FilterConfig}


def _check_keys(given: dict, cls, where: str) -> None:
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in given:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{where}: unknown key {key!r}{hint}; valid keys are {', '.join(valid)}")


def experiment_from_dict(raw: dict, *, source: str = "<dict>") -> Experiment:
    """Build and validate an :class:`Experiment` from a parsed TOML table."""
    raw = dict(raw)
    _check_keys(raw, Experiment, source)
    kw = {}
    for key, val in raw.items():
        if key in _SECTIONS:
            if not isinstance(val, dict):
                raise ConfigError(f"{source}: [{key}] must be a table")
            _check_keys(val, _SECTIONS[key], f"{source} [{key}]")
            val = {k: (tuple(tuple(r) if isinstance(r, list) else r for r in v) if isinstance(v, list) else v) for k, v in val.items()}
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
        raise ConfigError(f"experiment: {str(spec)!r} is neither a pinned experiment ({', '.join(PINNED)}) nor a TOML file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"experiment: {path} is not valid TOML: {exc}") from exc
    sysspec = raw.get("system", "")
    if isinstance(sysspec, str) and ":" in sysspec and not Path(sysspec.split(":")[0]).is_absolute():
        cand = path.parent / sysspec.split(":")[0]
        if cand.is_file():
            raw["system"] = f"{cand}:{sysspec.split(':', 1)[1]}"
    return experiment_from_dict(raw, source=str(path))


# -- running -------------------------------------------------------------------------------------------

def nominal_controller(exp: Experiment, system: System) -> Controller:
    nc = exp.nominal
    if nc.kind == "system":
        if system.nominal is None:
            raise ConfigError(f"nominal: system {system.name} defines no nominal controller; set [nominal] kind = 'zero'|'linear'|'clf'")
        return checked(system.nominal, system.p, "nominal controller")
    if nc.kind == "zero":
        return zero(system.p)
    if nc.kind == "linear":
        return linear_feedback(nc.K, inputs=system.dynamics.inputs)
    return clf_qp(lambda x: (x * x).sum(-1), system.dynamics.f, system.dynamics.g, inputs=system.dynamics.inputs, gamma=nc.gamma)


def initial_states(exp: Experiment, system: System, nominal: Controller) -> torch.Tensor:
    """``(K, n)`` initial states per ``exp.x0`` (seeded by ``exp.seed``)."""
    gen = make_generator(exp.seed + 17)
    K = exp.trajectories
    h_min = max(exp.x0.h_min, 1e-9)
    if exp.x0.kind == "uniform":
        return system.barrier.sample(K, gen, h_min=h_min)
    if exp.x0.kind == "start":
        raise ConfigError("x0.kind: 'start' needs a multi-barrier system with a start distribution; use 'uniform'")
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
    raise ConfigError("x0: the noise-free nominal controller leaves C from almost no state; use x0.kind = 'uniform'")


@dataclass
class ExperimentRun:
    """Everything one run produced: configs, data, models, per-method rollouts, timings and the JSON summary."""

    experiment: Experiment
    system: System
    dataset: Dataset
    gp: object
    margin: object
    mlp: object
    x0: torch.Tensor
    results: dict[str, RolloutResult]
    timings: dict[str, float]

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
            "gp": {"hyperparameters": getattr(self.gp, "hyperparameters", None), "fit_seconds": getattr(self.gp, "fit_seconds", None)},
            "seconds": float(sum(self.timings.values())),
            "timings": dict(self.timings),
            "config": exp.to_dict(),
            "provenance": provenance(),
        }


def fit_gp_model(exp: Experiment, system: System, ds: Dataset):
    """The GP on the dataset's estimator and its margin (``exp.gp``); returns ``(gp, margin)``."""
    from ..learners import fit_gp
    from ..margins import compute_margin

    y, se = ds.estimate()
    gp = fit_gp(ds.points, y, se, kernel=exp.gp.kernel, mean=exp.gp.mean, restarts=exp.gp.restarts, seed=exp.seed)
    grid = system.barrier.dense_points(4000, seed=exp.seed)
    margin = compute_margin(
        exp.gp.margin, gp, X=ds.points, y=y, se=se, bias_bound=ds.bias_bound(), grid=grid, domain=system.dynamics.domain,
        delta=exp.gp.delta, beta=exp.gp.beta, epsilon=exp.gp.epsilon,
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


def run_experiment(exp: Experiment, *, record: int = 0, progress: bool = False) -> ExperimentRun:
    """collect → fit (GP and MLP) → closed-loop Monte Carlo of every method on common random numbers."""
    timings: dict[str, float] = {}
    t = time.perf_counter()
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    if system.barriers:  # several barriers: per-barrier models and the m-constraint filter
        from .multi import run_multi_experiment

        return run_multi_experiment(exp, system=system, record=record, progress=progress)
    d = exp.data
    ds = collect(
        system,
        CollectConfig(points=d.points, draws=d.draws, dt=exp.dt, design=d.design, h_min=d.h_min, memory_mb=d.memory_mb, seed=exp.seed),
        estimator=d.estimator,
        progress=progress,
    )
    timings["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    need_models = any(m.startswith("ddscbf") for m in exp.methods)
    gp, margin, mlp = fit_models(exp, system, ds) if need_models else (None, None, None)
    timings["fit"] = time.perf_counter() - t
    t = time.perf_counter()
    nominal = nominal_controller(exp, system)
    x0 = initial_states(exp, system, nominal)
    timings["x0"] = time.perf_counter() - t
    results = {}
    noise_seed = exp.seed + 1000  # the same Brownian paths for every method (common random numbers)
    for method in exp.methods:
        t = time.perf_counter()
        model = mlp if method == "ddscbf-nn" else gp
        filt = make_filter(method, system, nominal, exp.filter, model=model, margin=margin if method == "ddscbf-gp" else None)
        results[method] = rollout(system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=noise_seed, record=record)
        timings[f"mc:{method}"] = time.perf_counter() - t
    return ExperimentRun(exp, system, ds, gp, margin, mlp, x0, results, timings)


def safe_flags(run: ExperimentRun) -> dict[str, np.ndarray]:
    return {m: r.safe for m, r in run.results.items()}
