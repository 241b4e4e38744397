"""Input checks and colour helpers of the recording layer (arrays, entity names, colour maps), and the
scene colours."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from ..errors import ConfigError, DomainError, ShapeError

SAFE_SET_COLOR = (230, 230, 230)
DOMAIN_COLOR = (110, 110, 110)
EXIT_COLOR = (214, 39, 40)
TRAINING_COLOR = (200, 200, 200)

_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_PATH_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")
_ROW_ID = "rerun.controls.RowId"
# Viridis, 5 anchors; enough for a readable colour scale without matplotlib.
_VIRIDIS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)


def _array(x: Any, name: str, ndim: int | tuple[int, ...], *, dtype=np.float64) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=dtype)
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if a.ndim not in ndims:
        raise ShapeError(f"{name}: got shape {a.shape}, expected {' or '.join(f'{d}-D' for d in ndims)}")
    return a


def _expect(a: np.ndarray, shape: tuple, name: str) -> None:
    ok = a.ndim == len(shape) and all(e is None or e == s for e, s in zip(shape, a.shape, strict=True))
    if not ok:
        exp = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ShapeError(f"{name}: got shape {a.shape}, expected {exp}")


def _finite(a: np.ndarray, name: str) -> None:
    if not np.isfinite(a).all():
        raise DomainError(f"{name}: {int((~np.isfinite(a)).sum())} non-finite entries (NaN or inf)")


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(
            f"{what} {name!r}: use letters, digits, '_', '-' or '.' (it becomes an entity path part)"
        )
    return name


def _check_entity(entity: str) -> str:
    e = entity.strip("/") if isinstance(entity, str) else entity
    if not isinstance(e, str) or not _PATH_RE.match(e):
        raise ConfigError(
            f"entity {entity!r}: expected parts of letters, digits, '_', '-', '.' joined by '/'"
        )
    return e


def _colormap(
    values: np.ndarray, lo: float | None = None, hi: float | None = None
) -> tuple[np.ndarray, float, float]:
    """Viridis colours ``(N, 3)`` uint8 for ``values (N,)``; non-finite values are grey. Returns colours, lo, hi."""
    v = np.asarray(values, dtype=np.float64)
    fin = np.isfinite(v)
    if lo is None or hi is None:
        lo = float(v[fin].min()) if fin.any() else 0.0
        hi = float(v[fin].max()) if fin.any() else 1.0
    span = hi - lo
    s = np.zeros_like(v) if span <= 0 else np.clip((np.where(fin, v, lo) - lo) / span, 0.0, 1.0)
    pos = s * (len(_VIRIDIS) - 1)
    k = np.minimum(pos.astype(np.int64), len(_VIRIDIS) - 2)
    w = (pos - k)[:, None]
    rgb = (1.0 - w) * _VIRIDIS[k] + w * _VIRIDIS[k + 1]
    rgb[~fin] = 127.0
    return np.rint(rgb).astype(np.uint8), lo, hi


def _shade(rgb: tuple[int, int, int], j: int, m: int) -> list[int]:
    """Colour ``j`` of ``m`` variations of ``rgb`` (component 0 is ``rgb`` itself, later ones lighter)."""
    if m <= 1 or j == 0:
        return list(rgb)
    f = 0.6 * j / (m - 1)
    return [int(round(c + f * (255 - c))) for c in rgb]


def _finite_rows(xy: np.ndarray) -> np.ndarray:
    return xy[np.isfinite(xy).all(axis=1)]
