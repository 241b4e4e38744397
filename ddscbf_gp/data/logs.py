"""Trajectory logs: episodes of ``(t, x_t, u_t)`` rows, from rollouts of the simulator or from files.

A :class:`TransitionLog` is the data a robot produces: no resets, whatever states the policy
visited. Row ``i`` and row ``i + 1`` of the same episode form one transition
``(x_i, u_i) → x_{i+1}`` over ``dt_i = t_{i+1} − t_i`` (irregular steps are allowed). The last
row of an episode only ends it. File formats (documented columns, one row per time step):

* CSV with the header ``episode,t,x0,...,x{n-1},u0,...,u{p-1}``;
* ``.npz`` with arrays of those names (each ``(R,)``), or with ``episode (R,)``, ``t (R,)``,
  ``x (R, n)``, ``u (R, p)`` (what :meth:`TransitionLog.save` writes, plus a JSON ``metadata``).

Validation (any violation raises :class:`~ddscbf_gp.errors.DataError` naming the first bad row,
0-based among the data rows): finite values, rows of one episode contiguous, ``t`` strictly
increasing within an episode, and the widths n, p of the system.

:func:`collect_rollouts` runs K episodes at once (batched; the only loop is over time steps):
start states uniform in C, ``u = clip(policy(x) + S·ξ, U)`` with ξ ~ N(0, I_p), an episode ends
at its first state outside C ∩ X (that state is logged, and no transition starts from it). It
uses the system's transition sampler only (the oracle rule: b is never read).
"""

from __future__ import annotations

import io
import json
import math
import time
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from .._checks import checked
from ..errors import ConfigError, DataError, ShapeError
from ..provenance import atomic_write_bytes, provenance
from ..sde import check_dt, make_generator
from ..systems.base import System

__all__ = ["TransitionLog", "RolloutConfig", "collect_rollouts", "load_log", "load_policy", "Transitions"]

LOG_FORMAT = "ddscbf_gp.TransitionLog"
LOG_VERSION = 1


@dataclass(frozen=True)
class Transitions:
    """One-step transitions ``x (M, n)``, ``u (M, p)``, ``x_next (M, n)``, ``dt (M,)`` of a log."""

    x: torch.Tensor
    u: torch.Tensor
    x_next: torch.Tensor
    dt: torch.Tensor

    @property
    def M(self) -> int:
        return int(self.x.shape[0])

    def innovations(self, system: System) -> torch.Tensor:
        """``e = x' − x − F(x, u) dt`` ``(M, n)``, with the known drift F = f + g u only."""
        dyn = system.dynamics
        F = dyn.f(self.x) + torch.einsum("bnp,bp->bn", dyn.g(self.x), self.u)
        return self.x_next - self.x - F * self.dt.unsqueeze(-1)


@dataclass(frozen=True, kw_only=True)
class TransitionLog:
    """Episodes of rows: ``episode (R,)`` ints, ``t (R,)`` seconds, ``x (R, n)``, ``u (R, p)``; validated on build."""

    episode: torch.Tensor
    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    system: dict = field(default_factory=dict)
    source: str = "file"
    config: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate_rows(self.episode, self.t, self.x, self.u)

    @property
    def rows(self) -> int:
        return int(self.x.shape[0])

    @property
    def n(self) -> int:
        return int(self.x.shape[1])

    @property
    def p(self) -> int:
        return int(self.u.shape[1])

    @property
    def episodes(self) -> int:
        return int(torch.unique(self.episode).numel()) if self.rows else 0

    def _pairs(self) -> torch.Tensor:
        """Indices ``i`` (M,) of rows that start a transition (row i + 1 is in the same episode)."""
        if self.rows < 2:
            return torch.zeros(0, dtype=torch.long)
        return torch.nonzero(self.episode[1:] == self.episode[:-1]).reshape(-1)

    @property
    def num_transitions(self) -> int:
        return int(self._pairs().numel())

    def transitions(self, system: System | None = None) -> Transitions:
        """All transitions; with ``system``, only those that start in C ∩ X (h(x) ≥ 0 and x ∈ X)."""
        i = self._pairs()
        tr = Transitions(x=self.x[i], u=self.u[i], x_next=self.x[i + 1], dt=self.t[i + 1] - self.t[i])
        if system is None:
            return tr
        check_compatible_log(self, system)
        keep = system.barrier.contains(tr.x)
        return Transitions(x=tr.x[keep], u=tr.u[keep], x_next=tr.x_next[keep], dt=tr.dt[keep])

    def truncate(self, transitions: int) -> TransitionLog:
        """The first ``transitions`` transitions in (episode, t) order (the last episode is cut short)."""
        if transitions < 1:
            raise ConfigError(f"transitions: got {transitions}, need >= 1")
        i = self._pairs()
        if i.numel() <= transitions:
            return self
        last_row = int(i[transitions - 1]) + 1  # the end state of the last kept transition
        sl = slice(0, last_row + 1)
        return TransitionLog(
            episode=self.episode[sl],
            t=self.t[sl],
            x=self.x[sl],
            u=self.u[sl],
            system=self.system,
            source=self.source,
            config={**self.config, "truncated_to": int(transitions)},
            meta=self.meta,
        )

    def metadata(self) -> dict:
        return {
            "format": LOG_FORMAT,
            "format_version": LOG_VERSION,
            "ddscbf_gp_version": __version__,
            "rows": self.rows,
            "n": self.n,
            "p": self.p,
            "episodes": self.episodes,
            "transitions": self.num_transitions,
            "system": self.system,
            "source": self.source,
            "config": self.config,
            **self.meta,
        }

    def save(self, path: str | Path) -> Path:
        """Write ``.npz`` (``episode, t, x, u`` and JSON ``metadata``; no pickle), atomically."""
        path = Path(path)
        buf = io.BytesIO()
        np.savez(
            buf,
            episode=self.episode.numpy(),
            t=self.t.numpy(),
            x=self.x.numpy(),
            u=self.u.numpy(),
            metadata=np.array(json.dumps(self.metadata())),
        )
        atomic_write_bytes(path, buf.getvalue())
        return path

    def to_csv(self, path: str | Path) -> Path:
        """Write the documented CSV (header ``episode,t,x0..,u0..``)."""
        path = Path(path)
        cols = ["episode", "t"] + [f"x{i}" for i in range(self.n)] + [f"u{j}" for j in range(self.p)]
        arr = np.concatenate(
            [
                self.episode.numpy()[:, None].astype(np.float64),
                self.t.numpy()[:, None],
                self.x.numpy(),
                self.u.numpy(),
            ],
            1,
        )
        buf = io.StringIO()
        np.savetxt(buf, arr, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
        atomic_write_bytes(path, buf.getvalue().encode())
        return path


def _first_bad(mask: torch.Tensor) -> int:
    return int(torch.nonzero(mask).reshape(-1)[0])


def _validate_rows(episode, t, x, u) -> None:
    for name, arr in (("episode", episode), ("t", t), ("x", x), ("u", u)):
        if not isinstance(arr, torch.Tensor):
            raise DataError(f"log: {name} must be a torch.Tensor, got {type(arr).__name__}")
    R = x.shape[0] if x.ndim == 2 else -1
    if x.ndim != 2 or u.ndim != 2 or episode.shape != (R,) or t.shape != (R,) or u.shape[0] != R:
        raise ShapeError(
            f"log: got episode {tuple(episode.shape)}, t {tuple(t.shape)}, x {tuple(x.shape)}, u {tuple(u.shape)}; "
            "expected (R,), (R,), (R, n), (R, p) for R rows"
        )
    for name, arr in (("t", t), ("x", x), ("u", u)):
        bad = ~torch.isfinite(arr) if arr.ndim == 1 else ~torch.isfinite(arr).all(-1)
        if bad.any():
            raise DataError(
                f"log: row {_first_bad(bad)} has a non-finite {name} (NaN or inf); drop that row or end the episode before it"
            )
    if R < 2:
        return
    same = episode[1:] == episode[:-1]
    starts = torch.cat([torch.ones(1, dtype=torch.bool), ~same])
    if torch.unique(episode).numel() != int(starts.sum()):
        seen: set[int] = set()
        for i in torch.nonzero(starts).reshape(-1).tolist():
            e = int(episode[i])
            if e in seen:
                raise DataError(
                    f"log: row {i} restarts episode {e}, whose rows are not contiguous; sort the rows by (episode, t)"
                )
            seen.add(e)
    bad = same & (t[1:] <= t[:-1])
    if bad.any():
        i = _first_bad(bad) + 1
        raise DataError(
            f"log: row {i} has t = {float(t[i]):.6g} <= t = {float(t[i - 1]):.6g} of the previous row of episode "
            f"{int(episode[i])}; t must increase strictly within an episode"
        )


def check_compatible_log(log: TransitionLog, system: System) -> None:
    if log.n != system.n or log.p != system.p:
        raise DataError(
            f"log: rows have n={log.n} states and p={log.p} inputs, system {system.name} has n={system.n}, p={system.p}"
        )


# -- files ----------------------------------------------------------------------------------------


def _columns(n: int, p: int) -> list[str]:
    return ["episode", "t"] + [f"x{i}" for i in range(n)] + [f"u{j}" for j in range(p)]


def _from_table(arr: np.ndarray, n: int, p: int, *, what: str) -> tuple:
    if arr.ndim != 2 or arr.shape[1] != 2 + n + p:
        raise DataError(
            f"log: {what} has {arr.shape[1] if arr.ndim == 2 else '?'} columns, expected {2 + n + p} "
            f"({','.join(_columns(n, p))}) for a system with n={n}, p={p}"
        )
    ep = arr[:, 0]
    fin = np.isfinite(ep)
    if not fin.all() or (ep != np.round(ep)).any():
        i = int(np.nonzero(~fin | (ep != np.round(np.nan_to_num(ep))))[0][0])
        raise DataError(f"log: row {i} has episode {ep[i]!r}; episode ids must be finite integers")
    return (
        torch.as_tensor(ep.astype(np.int64)),
        torch.as_tensor(arr[:, 1], dtype=torch.float64),
        torch.as_tensor(np.ascontiguousarray(arr[:, 2 : 2 + n]), dtype=torch.float64),
        torch.as_tensor(np.ascontiguousarray(arr[:, 2 + n :]), dtype=torch.float64),
    )


def load_log(path: str | Path, system: System) -> TransitionLog:
    """Read a log (CSV, or ``.npz`` as documented in the module) for ``system`` and validate it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"log: {str(path)!r} does not exist; give a .csv or .npz with columns {','.join(_columns(system.n, system.p))}"
        )
    n, p = system.n, system.p
    meta: dict = {}
    if path.suffix.lower() == ".csv":
        text = path.read_text()
        header = text.split("\n", 1)[0].strip()
        expect = ",".join(_columns(n, p))
        if [c.strip() for c in header.split(",")] != _columns(n, p):
            raise DataError(
                f"log: {str(path)!r} has header {header!r}, expected {expect!r} for system {system.name}"
            )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                arr = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
        except (ValueError, UserWarning) as exc:
            raise DataError(
                f"log: {str(path)!r} is not a valid table ({exc}); every row needs {len(_columns(n, p))} numeric values"
            ) from exc
        ep, t, x, u = _from_table(arr, n, p, what=str(path))
    elif path.suffix.lower() == ".npz":
        try:
            with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
                arrays = {k: np.asarray(z[k]) for k in z.files}
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise DataError(f"log: {str(path)!r} is not a readable .npz ({exc})") from exc
        if "metadata" in arrays:
            meta = json.loads(str(arrays.pop("metadata")))
        if {"episode", "t", "x", "u"} <= set(arrays):
            R = arrays["episode"].shape[0]
            xs, us = arrays["x"].reshape(R, -1), arrays["u"].reshape(R, -1)
            if xs.shape[1] != n or us.shape[1] != p:
                raise DataError(
                    f"log: {str(path)!r} has x of width {xs.shape[1]} and u of width {us.shape[1]}, system {system.name} needs {n} and {p}"
                )
            arr = np.concatenate(
                [arrays["episode"].reshape(R, 1).astype(np.float64), arrays["t"].reshape(R, 1), xs, us], 1
            )
        else:
            missing = [c for c in _columns(n, p) if c not in arrays]
            if missing:
                raise DataError(
                    f"log: {str(path)!r} lacks columns {missing}; expected arrays {_columns(n, p)} or episode, t, x, u"
                )
            arr = np.stack([arrays[c].reshape(-1).astype(np.float64) for c in _columns(n, p)], 1)
        ep, t, x, u = _from_table(arr, n, p, what=str(path))
    else:
        raise DataError(f"log: {str(path)!r} has suffix {path.suffix!r}; expected .csv or .npz")
    return TransitionLog(
        episode=ep,
        t=t,
        x=x,
        u=u,
        system=meta.get("system", system.spec()),
        source=meta.get("source", f"file:{path.name}"),
        config=meta.get("config", {}),
        meta={"loaded_from": str(path)},
    )


# -- rollouts ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RolloutConfig:
    """K ``episodes`` of at most ``episode_horizon`` seconds at step ``dt`` under ``policy`` + N(0, ``exploration``²) on u."""

    episodes: int = 100
    episode_horizon: float = 1.0
    dt: float = 0.01
    policy: str = "nominal"
    exploration: float = 0.0
    h_min: float = 0.0
    transitions: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ConfigError(f"episodes: got {self.episodes!r}, need an integer K >= 1")
        if not (math.isfinite(self.episode_horizon) and self.episode_horizon > 0):
            raise ConfigError(
                f"episode_horizon: got {self.episode_horizon!r}, need a finite number of seconds > 0"
            )
        check_dt(self.dt)
        if not (math.isfinite(self.exploration) and self.exploration >= 0):
            raise ConfigError(
                f"exploration: got {self.exploration!r}, need a finite SD >= 0 of the noise added to u"
            )
        if self.transitions is not None and (not isinstance(self.transitions, int) or self.transitions < 1):
            raise ConfigError(f"transitions: got {self.transitions!r}, need an integer >= 1 (or omit it)")
        if not isinstance(self.policy, str) or not self.policy:
            raise ConfigError(
                f"policy: got {self.policy!r}, expected 'nominal', 'zero' or 'file.py:function'"
            )

    def to_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "episodes",
                "episode_horizon",
                "dt",
                "policy",
                "exploration",
                "h_min",
                "transitions",
                "seed",
            )
        }


def load_policy(spec: str, system: System) -> Callable[[torch.Tensor], torch.Tensor]:
    """``nominal`` (the system's law), ``zero``, or ``file.py:function`` with ``function(x (B, n)) -> (B, p)``."""
    if spec == "zero":
        return checked(lambda x: x.new_zeros(x.shape[0], system.p), system.p, "zero policy")
    if spec == "nominal":
        if system.nominal is None:
            raise ConfigError(
                f"policy: system {system.name} defines no nominal controller; use policy 'zero' or 'file.py:function'"
            )
        return checked(system.nominal, system.p, "nominal policy")
    if ":" not in spec:
        raise ConfigError(f"policy: got {spec!r}, expected 'nominal', 'zero' or 'file.py:function'")
    from ..systems import _load_factory

    fn = _load_factory(spec)
    return checked(fn, system.p, f"policy {spec}")


def collect_rollouts(system: System, config: RolloutConfig = RolloutConfig()) -> TransitionLog:
    """K episodes started uniformly in {h ≥ h_min} ∩ X, batched over episodes (a loop over time steps only)."""
    gen = make_generator(config.seed)
    policy = load_policy(config.policy, system)
    sampler = system.sampler()
    barrier, domain, inputs = system.barrier, system.dynamics.domain, system.dynamics.inputs
    K, n, p, d = config.episodes, system.n, system.p, system.d
    steps = int(round(config.episode_horizon / config.dt))
    x = barrier.sample(K, gen, h_min=max(config.h_min, 1e-12))
    xs = torch.empty(steps + 1, K, n, dtype=x.dtype)
    us = torch.zeros(steps + 1, K, p, dtype=x.dtype)
    rec = torch.zeros(steps + 1, K, dtype=torch.bool)
    alive = torch.ones(K, dtype=torch.bool)  # every logged state so far lay in C ∩ X
    for k in range(steps + 1):
        xs[k] = x
        rec[k] = alive
        inside = (
            torch.isfinite(x).all(-1)
            & domain.contains(torch.nan_to_num(x))
            & (barrier.value(torch.nan_to_num(x)) > 0)
        )
        alive = alive & inside  # a state outside C ∩ X is logged, then its episode ends
        if k == steps or not alive.any():
            break
        u_nom = policy(torch.nan_to_num(x))
        noise = (
            config.exploration * torch.randn((K, p), generator=gen, dtype=x.dtype)
            if config.exploration > 0
            else 0.0
        )
        u = inputs.clip(torch.nan_to_num(u_nom + noise))
        us[k] = u
        xi = torch.randn((K, d), generator=gen, dtype=x.dtype)
        x = torch.where(alive.unsqueeze(-1), sampler.step(x, u, config.dt, xi), x)
    last = k
    rec = rec[: last + 1].T  # (K, T) episode-major order
    xs, us = xs[: last + 1].transpose(0, 1), us[: last + 1].transpose(0, 1)
    rec &= torch.isfinite(xs).all(-1)
    ep = torch.arange(K).unsqueeze(1).expand(K, last + 1)
    tt = (torch.arange(last + 1, dtype=x.dtype) * config.dt).unsqueeze(0).expand(K, last + 1)
    log = TransitionLog(
        episode=ep[rec].contiguous(),
        t=tt[rec].contiguous(),
        x=xs[rec].contiguous(),
        u=us[rec].contiguous(),
        system=system.spec(),
        source="rollouts",
        config=config.to_dict(),
        meta={"provenance": provenance(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
    )
    if config.transitions is not None:
        if log.num_transitions < config.transitions:
            warnings.warn(
                f"rollouts: only {log.num_transitions} transitions from {K} episodes, fewer than transitions="
                f"{config.transitions}; raise episodes or episode_horizon",
                RuntimeWarning,
                stacklevel=2,
            )
        log = log.truncate(config.transitions)
    return log
