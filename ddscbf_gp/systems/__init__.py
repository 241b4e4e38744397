"""Built-in systems and the loader for user systems (``path/to/file.py:factory`` or ``pkg.module:factory``)."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import inspect
import math
import sys
from collections.abc import Callable
from pathlib import Path

from ..errors import SystemLoadError
from .base import ControlAffineDynamics, DiffusionOracle, EulerMaruyamaSampler, System, make_system
from .benchmark import benchmark_nd
from .obstacles import obstacles
from .pendulum import pendulum, pendulum_mismatch
from .polynomial import clf_nominal, polynomial
from .wall import wall

BUILTIN: dict[str, Callable[..., System]] = {
    "pendulum": pendulum,
    "pendulum-mismatch": pendulum_mismatch,
    "polynomial": polynomial,
    "benchmark2d": lambda noise_scale=1.0: benchmark_nd(2, noise_scale),
    "benchmark4d": lambda noise_scale=1.0: benchmark_nd(4, noise_scale),
    "benchmark8d": lambda noise_scale=1.0: benchmark_nd(8, noise_scale),
    "obstacles": obstacles,
    "wall": wall,
}

__all__ = [
    "BUILTIN",
    "ControlAffineDynamics",
    "DiffusionOracle",
    "EulerMaruyamaSampler",
    "System",
    "benchmark_nd",
    "clf_nominal",
    "load_system",
    "make_system",
    "obstacles",
    "pendulum",
    "polynomial",
    "wall",
]


def _load_factory(spec: str) -> Callable[..., object]:
    target, _, attr = spec.rpartition(":")
    if not target or not attr:
        raise SystemLoadError(
            f"system: {spec!r} is neither a built-in ({', '.join(BUILTIN)}) nor a 'file.py:factory' / "
            "'package.module:factory' spec"
        )
    if target.endswith(".py") or "/" in target:
        path = Path(target).expanduser()
        if not path.is_file():
            raise SystemLoadError(
                f"system: file {str(path)!r} does not exist; give the path to a .py file, e.g. examples/my_system.py:make"
            )
        mod_name = f"ddscbf_user_{abs(hash(str(path.resolve())))}"
        mod_spec = importlib.util.spec_from_file_location(mod_name, path)
        if mod_spec is None or mod_spec.loader is None:
            raise SystemLoadError(f"system: cannot import {str(path)!r} as a Python module")
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules[mod_name] = module
        try:
            mod_spec.loader.exec_module(module)
        except Exception as exc:  # noqa: BLE001
            raise SystemLoadError(
                f"system: importing {str(path)!r} raised {type(exc).__name__}: {exc}"
            ) from exc
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise SystemLoadError(f"system: cannot import module {target!r}: {exc}") from exc
    factory = getattr(module, attr, None)
    if factory is None or not callable(factory):
        raise SystemLoadError(
            f"system: {target!r} has no callable {attr!r}; define `def {attr}(noise_scale=1.0): return make_system(...)`"
        )
    return factory


def load_system(spec: str, *, noise_scale: float = 1.0) -> System:
    """A built-in system by name, or a user factory ``file.py:factory`` / ``package.module:factory``.

    The factory may accept ``noise_scale``; it must return a :class:`System` (build it with
    :func:`make_system`, which validates every callable on a dummy batch).
    """
    if not isinstance(noise_scale, int | float) or not math.isfinite(noise_scale) or noise_scale < 0:
        raise SystemLoadError(
            f"noise_scale: got {noise_scale!r}, need a finite scale >= 0 (it multiplies the system's noise)"
        )
    if not isinstance(spec, str) or not spec:
        raise SystemLoadError(
            f"system: got {spec!r}, expected a built-in name ({', '.join(BUILTIN)}) or 'file.py:factory'"
        )
    if spec in BUILTIN:
        return dataclasses.replace(
            BUILTIN[spec](noise_scale=noise_scale), load_spec=spec, load_noise_scale=float(noise_scale)
        )
    if ":" not in spec:
        raise SystemLoadError(
            f"system: unknown name {spec!r}; built-in systems are {', '.join(BUILTIN)}, or give 'file.py:factory'"
        )
    factory = _load_factory(spec)
    params = inspect.signature(factory).parameters
    system = factory(noise_scale=noise_scale) if "noise_scale" in params else factory()
    if not isinstance(system, System):
        raise SystemLoadError(
            f"system: factory {spec!r} returned {type(system).__name__}, expected ddscbf_gp.System; "
            "build it with ddscbf_gp.make_system(...)"
        )
    return dataclasses.replace(system, load_spec=_canonical_spec(spec), load_noise_scale=float(noise_scale))


def _canonical_spec(spec: str) -> str:
    """``file.py:factory`` with the file made absolute (so a dataset's recorded spec resolves from any folder)."""
    target, _, attr = spec.rpartition(":")
    if target.endswith(".py") or "/" in target:
        return f"{Path(target).expanduser().resolve()}:{attr}"
    return spec
