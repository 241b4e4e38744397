"""The result type and shared context of the verification checks (the registry: :mod:`.registry`)."""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ddscbf_gp.experiments import Experiment, load_experiment
from ddscbf_gp.systems import System, load_system


@dataclass(frozen=True)
class Curve:
    """A figure's data: ``y`` (with optional interval ``y_lo``/``y_hi``) against ``x``, and a bound curve."""

    name: str
    x: list
    y: list
    xlabel: str
    ylabel: str
    bound: list | None = None
    y_lo: list | None = None
    y_hi: list | None = None
    logx: bool = False
    logy: bool = False
    bound_label: str = "bound"

    def to_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "name",
                "x",
                "y",
                "xlabel",
                "ylabel",
                "bound",
                "y_lo",
                "y_hi",
                "logx",
                "logy",
                "bound_label",
            )
        }


@dataclass(frozen=True)
class Control:
    """A negative control: a planted defect judged by the check's own rule, which it must fail."""

    name: str
    passed: bool
    statistic: float
    bound: float
    note: str = ""

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "passed": bool(self.passed),
            "statistic": _num(self.statistic),
            "bound": _num(self.bound),
            "note": self.note,
        }


class Verdict:
    PASS, FAIL, INCONCLUSIVE = "pass", "fail", "inconclusive"


@dataclass(frozen=True)
class CheckResult:
    """One check: the measured ``statistic`` beside its ``bound``, whether it ``passed``, and the details.

    ``negative_controls``: planted defects run under the same settings, judged by the same rule; the
    check is ``conclusive`` only when every control fails (and its gate, if any, holds — ``reason``
    says why not). Verdict: ``inconclusive`` when a gate fails (the theorem's hypothesis does not
    hold, so its bound is not claimed); else ``fail`` when the real thing fails; ``pass`` when it
    passes and the check is conclusive; otherwise ``inconclusive`` (never ``pass``).
    """

    name: str
    statistic: float
    bound: float
    passed: bool
    details: dict = field(default_factory=dict)
    curves: tuple[Curve, ...] = ()
    seconds: float = 0.0
    negative_controls: tuple[Control, ...] = ()
    gate_reason: str = ""

    @property
    def conclusive(self) -> bool:
        return (
            bool(self.negative_controls)
            and not any(c.passed for c in self.negative_controls)
            and not self.gate_reason
        )

    @property
    def reason(self) -> str:
        """Why the check is inconclusive ('' when it is conclusive)."""
        why = [self.gate_reason] if self.gate_reason else []
        if not self.negative_controls:
            why.append("no negative control")
        held = [c.name for c in self.negative_controls if c.passed]
        if held:
            why.append(
                f"negative control(s) {', '.join(held)} did not fail under these settings, so the check cannot "
                "tell them from the real thing"
            )
        return "; ".join(why)

    @property
    def verdict(self) -> str:
        if self.gate_reason:  # the theorem's hypothesis does not hold: neither a pass nor a contradiction
            return Verdict.INCONCLUSIVE
        if not self.passed:
            return Verdict.FAIL
        return Verdict.PASS if self.conclusive else Verdict.INCONCLUSIVE

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "statistic": _num(self.statistic),
            "bound": _num(self.bound),
            "passed": bool(self.passed),
            "conclusive": self.conclusive,
            "verdict": self.verdict,
            "reason": self.reason,
            "gate_reason": self.gate_reason,
            "negative_controls": [c.to_dict() for c in self.negative_controls],
            "details": {**_jsonable(self.details), "curves": [c.to_dict() for c in self.curves]},
            "seconds": self.seconds,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CheckResult:
        """Rebuild from :meth:`to_dict` (curves are kept inside ``details``)."""
        ctrls = tuple(
            Control(c["name"], c["passed"], _unnum(c["statistic"]), _unnum(c["bound"]), c.get("note", ""))
            for c in d.get("negative_controls", [])
        )
        gate = d.get("gate_reason", "") or ""
        curves = tuple(Curve(**cv) for cv in d.get("details", {}).get("curves", []))
        return cls(
            d["name"],
            _unnum(d["statistic"]),
            _unnum(d["bound"]),
            d["passed"],
            d.get("details", {}),
            curves,
            d.get("seconds", 0.0),
            ctrls,
            gate,
        )


def _unnum(v):
    return float("nan") if v is None else float(v)


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.detach().cpu().numpy())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return _num(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


@dataclass
class Context:
    """What a check needs: the experiment, its system (with the oracle: verification may read b), size and seed."""

    experiment: Experiment
    system: System
    quick: bool
    seed: int
    cache: dict = field(default_factory=dict)
    tag: str = ""  # distinguishes derived settings of one system (e.g. "noise x10") in the stream keys

    @classmethod
    def build(
        cls, experiment: str | Experiment = "pendulum", *, quick: bool = False, seed: int = 0
    ) -> Context:
        exp = load_experiment(experiment) if isinstance(experiment, str) else experiment
        return cls(exp, load_system(exp.system, noise_scale=exp.noise_scale), quick, seed)

    def with_noise(self, factor: float) -> Context:
        """The same experiment with its noise scale multiplied by ``factor`` (cached; own random streams)."""
        if factor == 1:
            return self
        key = ("noise", float(factor))
        if key not in self.cache:
            exp = self.experiment.with_overrides(noise_scale=self.experiment.noise_scale * factor)
            self.cache[key] = Context(
                exp,
                load_system(exp.system, noise_scale=exp.noise_scale),
                self.quick,
                self.seed,
                tag=f"{self.tag}|noise x{factor:g}",
            )
        return self.cache[key]

    def size(self, quick, full):
        return quick if self.quick else full

    def stream(self, check: str, *task: int) -> np.random.SeedSequence:
        """The child stream of ``check`` (and ``task``) for this system: ``SeedSequence(seed)`` spawned by
        system, then by check, then by task (``SeedSequence(seed, spawn_key=k)`` is exactly the
        child that ``spawn`` gives along the path ``k``; the system and check keys are stable CRC-32s
        of their names), so no two systems, checks or tasks share random numbers."""
        key = (
            zlib.crc32(f"{self.experiment.name}{self.tag}".encode()),
            zlib.crc32(check.encode()),
            *map(int, task),
        )
        return np.random.SeedSequence(self.seed, spawn_key=key)

    def seed_for(self, check: str, *task: int) -> int:
        """A 32-bit integer seed drawn from :meth:`stream` (for APIs that take an int seed)."""
        return int(self.stream(check, *task).generate_state(1)[0])

    def generator(self, check: str, *task: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.seed_for(check, *task))


#: A check: a function of the :class:`Context` returning its :class:`CheckResult`.
CheckFn = Callable[[Context], CheckResult]
