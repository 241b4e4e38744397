"""Shared plumbing of every learner (GP, sparse GP, MLP, the Σ model's entries): the :class:`Learner`
protocol, :class:`Prediction`, training-data validation, query shape checks, dataset hashes and the
model-file IO (atomic ``torch.save``, ``weights_only`` loading, format/version checks).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from .._checks import check_finite
from .._threads import torch_threads as fit_threads
from ..errors import DataError, FormatError, ModelError, ShapeError

__all__ = [
    "Learner",
    "Prediction",
    "data_hash",
    "fit_threads",
    "validate_training_data",
    "check_query",
    "save_atomic",
    "load_dict",
    "check_hash",
    "check_model_version",
    "FILE_VERSION",
]

#: Version of the model-file layout every learner writes (``d["version"]``).
FILE_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class Prediction:
    """A learner's prediction at ``B`` points.

    ``mean``: ``(B,)`` Δ̂(x) = μ(x). ``sd``: ``(B,)`` posterior SD s(x) of the latent function
    (observation noise not included), or ``None`` for learners without uncertainty (the MLP).
    """

    mean: Tensor
    sd: Tensor | None

    def __repr__(self) -> str:
        return f"Prediction(B={int(self.mean.shape[0])}, sd={'yes' if self.sd is not None else 'none'})"

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.detach().cpu().tolist(),
            "sd": None if self.sd is None else self.sd.detach().cpu().tolist(),
        }


@runtime_checkable
class Learner(Protocol):
    """What every fitted learner offers (:class:`~ddscbf_gp.learners.gp.GPModel`,
    :class:`~ddscbf_gp.learners.gp.SparseGPModel`, :class:`~ddscbf_gp.learners.mlp.MLPModel`).

    ``n``: input dimension; ``N``: training points; ``data_hash``: :func:`data_hash` of the training
    data; ``predict(x (B, n)) -> Prediction``; ``mean(x (B, n)) -> (B,)`` differentiable;
    ``save(path)`` (and a classmethod ``load(path, *, data_hash)``); ``summary() -> dict``.
    """

    is_sparse: bool
    n: int
    N: int
    data_hash: str
    fit_info: dict

    def predict(self, x: Tensor) -> Prediction: ...

    def mean(self, x: Tensor) -> Tensor: ...

    def save(self, path) -> None: ...

    def summary(self) -> dict: ...


def data_hash(X: Tensor, y: Tensor, se: Tensor | None = None) -> str:
    """SHA-256 (hex) of the float64 bytes of ``X (N, n)``, ``y (N,)`` and ``se (N,)``.

    The shapes are hashed first (``"N,n;"``), so a reshaped array does not collide. ``se=None``
    (the MLP, which is trained without standard errors) hashes ``X`` and ``y`` only.
    """
    h = hashlib.sha256()
    X = torch.as_tensor(X)
    h.update(f"{tuple(X.shape)};".encode())
    for t in (X, y, se):
        if t is None:
            continue
        arr = torch.as_tensor(t).detach().to(device="cpu", dtype=torch.float64).contiguous()
        h.update(arr.numpy().tobytes())
    return h.hexdigest()


def _as_f64(t, name: str) -> Tensor:
    if not isinstance(t, torch.Tensor):
        try:
            t = torch.as_tensor(t, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{name}: cannot be converted to a float64 tensor ({exc})") from exc
    return t.detach().to(dtype=torch.float64).clone()


def _check_finite_data(t: Tensor, name: str) -> None:
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).sum())
        raise DataError(
            f"{name}: {bad} non-finite entries (NaN or inf) in the training data; "
            "drop or re-estimate those points before fitting"
        )


def validate_training_data(X, y, se, *, need_se: bool) -> tuple[Tensor, Tensor, Tensor | None]:
    """Shapes ``X (N, n)``, ``y (N,)``, ``se (N,)``; finiteness; ``se > 0``; enough points; non-constant y."""
    X = _as_f64(X, "X")
    y = _as_f64(y, "y")
    if X.ndim != 2:
        raise ShapeError(f"X: got shape {tuple(X.shape)}, expected (N, n); pass a batch of states")
    N, n = X.shape
    if y.ndim != 1 or y.shape[0] != N:
        raise ShapeError(
            f"y: got shape {tuple(y.shape)}, expected ({N},) to match X of shape {tuple(X.shape)}"
        )
    if se is not None or need_se:
        if se is None:
            raise ShapeError(f"se: missing, expected a tensor of shape ({N},) of standard errors")
        se = _as_f64(se, "se")
        if se.ndim != 1 or se.shape[0] != N:
            raise ShapeError(
                f"se: got shape {tuple(se.shape)}, expected ({N},) to match X of shape {tuple(X.shape)}"
            )
    _check_finite_data(X, "X")
    _check_finite_data(y, "y")
    if se is not None:
        _check_finite_data(se, "se")
        if (se <= 0).any():
            k = int((se <= 0).sum())
            raise DataError(
                f"se: {k} standard errors are <= 0 (min {float(se.min()):.3g}); every estimate needs a "
                "positive standard error (sample SD / sqrt(n))"
            )
    need = 2 * n + 1
    if N < need:
        raise ModelError(
            f"too few points for the kernel: got N={N} training points in n={n} dimensions, need at "
            f"least 2n+1={need} (ARD lengthscales, scale, mean and noise are fitted); sample more points"
        )
    if float(y.std()) == 0.0 or not math.isfinite(float(y.std())):
        raise ModelError(
            f"y: the {N} targets are constant (all equal to {float(y[0]):.6g}); a GP/MLP cannot be "
            "standardised or fitted to constant data — check the estimator output"
        )
    width = X.max(dim=0).values - X.min(dim=0).values
    if (width <= 0).any():
        dims = [int(i) for i in torch.nonzero(width <= 0).reshape(-1)]
        raise ModelError(
            f"X: input dimension(s) {dims} are constant across the {N} points; their lengthscale cannot "
            "be learned — sample the points over the whole set"
        )
    return X, y, se


def check_query(x, n: int, name: str = "x") -> tuple[Tensor, torch.dtype]:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim != 2 or x.shape[1] != n:
        raise ShapeError(
            f"{name}: got shape {tuple(x.shape)}, expected (B, {n}); pass a batch of states, e.g. x.reshape(-1, {n})"
        )
    check_finite(x, name)
    out_dtype = x.dtype if x.is_floating_point() else torch.float64
    return x.to(torch.float64), out_dtype


def save_atomic(d: dict, path) -> None:
    """``torch.save`` of a model dict through an atomic, umask-respecting write (no half-written model files)."""
    import io

    from ..provenance import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(d, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def check_hash(saved: str, expected: str | None, path) -> None:
    if expected is not None and saved != expected:
        raise ModelError(
            f"{path}: the model was fitted on data with hash {saved}, but the data given has hash "
            f"{expected}; refit the model on this dataset or load the file that belongs to it"
        )


def load_dict(path, expected_format: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise ModelError(f"{path}: no such model file")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad model file
        raise ModelError(f"{path}: not a ddscbf-gp model file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(d, dict) or "format" not in d:
        raise ModelError(f"{path}: not a ddscbf-gp model file (no 'format' entry)")
    if d["format"] != expected_format:
        raise ModelError(
            f"{path}: holds a {d['format']!r}, expected {expected_format!r}; use "
            "ddscbf_gp.learners.load_model(path, data_hash=...) to load any learner"
        )
    check_model_version(path, d)
    return d


def check_model_version(path, d: dict, required: tuple[str, ...] = ()) -> None:
    """A model file from another package version/format: one message naming both versions (never a KeyError)."""
    from .. import __version__

    theirs = d.get("ddscbf_gp_version", "unknown (before 0.1.0 files recorded it)")
    missing = [k for k in required if k not in d]
    try:
        version = int(d.get("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != FILE_VERSION or missing:
        what = f"model file version {d.get('version')}" + (f", lacking {missing}" if missing else "")
        raise FormatError(
            f"{path}: written by ddscbf-gp {theirs} ({what}); this is ddscbf-gp {__version__}, which reads model "
            f"file version {FILE_VERSION}: refit the model with this version (ddscbf-gp fit ...)"
        )
