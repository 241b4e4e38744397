"""The experiment schema: the frozen configs of a TOML experiment file (``[x0]``, ``[data]``, ``[gp]``,
``[mlp]``, ``[nominal]``, ``[filter]``, ``[paper]``), key and type checks naming the valid keys, and
loading a pinned experiment or a TOML file."""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..controllers import NOMINAL_KINDS
from ..data import CollectConfig
from ..errors import ConfigError
from ..estimators import Estimator
from ..filters import DEFAULT_METHODS, METHODS, FilterConfig
from ..learners.gp import GPFitConfig

HERE = Path(__file__).resolve().parent
PINNED = ("pendulum", "polynomial-s010", "polynomial-s015")


@dataclass(frozen=True, kw_only=True)
class X0Config:
    """Initial states: ``uniform`` in {h ≥ h_min} ∩ X, or ``nominal_unsafe``: uniform in C among the
    states from which the noise-free nominal controller alone leaves C within ``horizon`` seconds, or
    ``start``: a multi-barrier system's own start distribution (see ``experiments.barriers``)."""

    kind: str = "uniform"  # uniform | nominal_unsafe | start
    h_min: float = 0.0  # uniform starts in {h ≥ h_min} ∩ X
    horizon: float | None = None  # nominal_unsafe: leaves C within this time (s); unset: `horizon`

    def __post_init__(self):
        if self.kind not in ("uniform", "nominal_unsafe", "start"):
            raise ConfigError(f"x0.kind: got {self.kind!r}, expected 'uniform', 'nominal_unsafe' or 'start'")


@dataclass(frozen=True, kw_only=True)
class DataConfig:
    points: int = 200  # Algorithm 1: sample points N in C
    draws: int = 50_000  # Algorithm 1: one-step draws per point
    estimator: str = Estimator.QUADRATIC_VARIATION.value  # paper | drift_shifted | quadratic_variation
    design: str = "uniform"  # sample points: uniform | sobol
    h_min: float = 0.0  # sample points in {h ≥ h_min}
    memory_mb: float = 32.0  # memory bound of one collection block
    # trajectory logs (see ddscbf_gp/data/logs.py and experiments/logs.py)
    source: str = "algorithm1"  # or "rollouts" | "log"
    policy: str = "nominal"  # rollouts: the logging policy
    exploration: float = 0.0  # rollouts: SD of the exploration noise added to the policy's input
    episodes: int = 100  # rollouts: number of episodes K
    episode_horizon: float = 1.0  # rollouts: seconds per episode
    log: str | None = None  # source = "log": the log file (CSV or .npz), relative to the TOML
    transitions: int | None = None  # cap on the transitions used (unset: all)
    cells_per_dim: int = 24  # logs: aggregation cells per axis of X (the finest; coarser above max_cells)
    max_cells: int | None = 600  # logs: the most occupied cells (data/cells.py MAX_CELLS; unset: no cap)

    def __post_init__(self):
        Estimator.parse(self.estimator)
        if self.source not in ("algorithm1", "rollouts", "log"):
            raise ConfigError(f"data.source: got {self.source!r}, expected 'algorithm1', 'rollouts' or 'log'")
        if self.source == "log" and not self.log:
            raise ConfigError("data.log: source = 'log' needs log = 'path/to/log.csv' (or .npz)")


@dataclass(frozen=True, kw_only=True)
class GPConfig:
    """``[gp]``: the GP fit's options (:class:`~ddscbf_gp.learners.gp.GPFitConfig` owns their defaults and
    their validation: :meth:`fit_config`) and what the experiment adds around it (margin, target, drift)."""

    kernel: str = GPFitConfig.kernel  # rbf | matern52
    mean: str = GPFitConfig.mean  # constant | zero
    # auto (band for n ≤ 3, lederer-patched beyond) | band | lederer | lederer-patched | paper | beta | none (see the
    # margins' guarantees in the docs)
    margin: str = "auto"
    delta: float = 0.05  # the margins' confidence is 1 − δ
    beta: float | None = None  # the `beta` margin's β; unset: z_(1−δ) (margins/core.py resolve_beta)
    epsilon: float = 0.0  # the user ε added to the margin
    restarts: int = GPFitConfig.restarts  # random restarts of the hyper-parameter optimiser
    # lbfgs (L-BFGS-B on the analytic exact MLL) | adam (the original fixed-step Adam)
    optimizer: str = GPFitConfig.optimizer
    target: str = "delta"  # or "sigma": a barrier-agnostic model of Σ = b bᵀ (learners/sigma.py)
    noise_structure: tuple | None = None  # rows of b that may be non-zero (Σ-mode)
    noise_model: str = "plugin"  # or "empirical" (Σ-mode and Δ-mode on logs)
    # explicit polynomial basis of the GP prior: none | linear | quadratic; unset: quadratic for Σ-mode and
    # Δ-mode on logs (learners/cell_fit.py DEFAULT_BASIS), none for Δ-mode on Algorithm-1 data (the paper's GP)
    basis: str | None = None
    # with a basis: "test" keeps the residual GP only where the evidence needs it, "keep" always (gp_fit.py)
    basis_residual: str = GPFitConfig.basis_residual
    # the model's drift f: "known" (trusted as the plant's) or "learn" (the drift error d = f_true − f is
    # learned from the same transitions, learners/drift.py)
    drift: str = "known"
    drift_structure: tuple | None = None  # rows of f the model may get wrong (unset: all)
    # how a row the keep/drop test drops is still bounded: "gp" (a GP band on |d_i|) or "bonferroni" (the
    # per-point bound at the data points), learners/drift.py
    drift_bound: str = "gp"

    def fit_config(self, *, seed: int, basis: str | None = None) -> GPFitConfig:
        """The :class:`~ddscbf_gp.learners.gp.GPFitConfig` of these options (``basis`` overrides ``self.basis``;
        both unset: ``none``, the paper's GP on Algorithm-1 Δ estimates)."""
        return GPFitConfig(
            kernel=self.kernel,
            mean=self.mean,
            restarts=self.restarts,
            seed=seed,
            optimizer=self.optimizer,
            basis=basis or self.basis or "none",
            basis_residual=self.basis_residual,
        )

    def __post_init__(self):
        if self.drift not in ("known", "learn"):
            raise ConfigError(f"gp.drift: got {self.drift!r}, expected 'known' or 'learn'")
        from ..learners.drift import DriftConfig

        DriftConfig(structure=self.drift_structure, dropped_bound=self.drift_bound)
        try:  # kernel, mean, restarts, optimizer, basis, basis_residual: validated where they are used
            self.fit_config(seed=0)
        except ConfigError as e:
            raise ConfigError(f"gp.{e}") from None
        if self.beta is not None and (
            isinstance(self.beta, bool)
            or not isinstance(self.beta, int | float)
            or not (math.isfinite(self.beta) and self.beta > 0)
        ):
            raise ConfigError(
                f"gp.beta: got {self.beta!r}, need a finite number > 0 (or leave it unset: z_(1-delta))"
            )
        if self.target not in ("delta", "sigma"):
            raise ConfigError(f"gp.target: got {self.target!r}, expected 'delta' or 'sigma'")


@dataclass(frozen=True, kw_only=True)
class MLPConfig:
    epochs: int = 500  # the paper's MLP baseline (100-30, MSE, Adam)
    lr: float = 1e-3  # Adam's learning rate
    estimator: str = Estimator.PAPER.value  # the estimator of the MLP's training data

    def __post_init__(self):
        Estimator.parse(self.estimator)


@dataclass(frozen=True, kw_only=True)
class NominalConfig:
    """``system`` (the system's own nominal law), ``zero``, ``linear`` (u = −Kx) or ``clf`` (min-norm CLF-QP, V = |x|²)."""

    kind: str = "system"  # system | zero | linear | clf
    K: tuple | None = None  # linear: the gain, p rows of n numbers
    gamma: float = 1.0  # clf: the decay rate γ of V

    def __post_init__(self):
        if self.kind not in NOMINAL_KINDS:
            raise ConfigError(
                f"nominal.kind: got {self.kind!r}, expected 'system', 'zero', 'linear' or 'clf'"
            )
        if self.kind == "linear" and self.K is None:
            raise ConfigError("nominal.K: a linear nominal controller needs K = [[...], ...] (p × n)")


@dataclass(frozen=True, kw_only=True)
class Experiment:
    name: str  # the experiment's name (outputs, report)
    system: str  # a built-in name or file.py:factory (relative to the TOML)
    noise_scale: float = 1.0  # multiplies the system's noise
    dt: float = 0.01  # Euler–Maruyama step (s), data and closed loop
    horizon: float = 10.0  # seconds; safe = h > 0 and x ∈ X at every step
    trajectories: int = 1000  # closed-loop Monte-Carlo trajectories per method
    seed: int = 0  # the root seed; every random stream is a named child of it
    methods: tuple = DEFAULT_METHODS  # cbf | scbf | oracle | ddscbf-nn | ddscbf-gp (any subset)
    x0: X0Config = field(default_factory=X0Config)
    data: DataConfig = field(default_factory=DataConfig)
    gp: GPConfig = field(default_factory=GPConfig)
    mlp: MLPConfig = field(default_factory=MLPConfig)
    nominal: NominalConfig = field(default_factory=NominalConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    paper: dict = field(default_factory=dict)  # the paper's numbers (percent), printed beside ours
    description: str = ""  # one line for the report

    def __post_init__(self):
        if self.trajectories < 1:
            raise ConfigError(f"trajectories: got {self.trajectories}, need K >= 1")
        if not self.noise_scale >= 0:
            raise ConfigError(f"noise_scale: got {self.noise_scale}, need a scale >= 0")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ConfigError(f"methods: unknown {bad}; valid methods are {list(METHODS)}")
        if self.gp.epsilon > 0 and self.filter.epsilon > 0:  # Proposition 1 has one ε: Âh ≥ σ + ε
            raise ConfigError(
                f"epsilon: set in [gp] ({self.gp.epsilon:g}, added to the margin) and in [filter] "
                f"({self.filter.epsilon:g}, the strict condition's): both would enter Âh ≥ σ + ε; set one of them"
            )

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
