"""Provenance recorded with every output (package versions, git revision) and atomic file writes."""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
import tempfile
from functools import cache
from importlib import metadata
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = (
    "ddscbf-gp",
    "torch",
    "gpytorch",
    "numpy",
    "scipy",
    "cvxpy",
    "piqp",
    "rerun-sdk",
    "dask",
    "distributed",
)


def versions() -> dict[str, str]:
    """Installed versions of the packages that determine the numbers."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def git_revision() -> str:
    """The git revision of the source tree (``+dirty`` if modified), or ``unknown``."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def source_hash(entries: tuple[str, ...], root: str | os.PathLike = ROOT) -> str:
    """sha256 over the source files (``*.py``, ``*.toml``) of ``entries`` (folders or files under ``root``), in path order.

    The code version in cache keys (report units, sweep tasks): any edit of those files changes it.
    """
    root = Path(root)
    h = hashlib.sha256()
    files = []
    for entry in entries:
        p = root / entry
        files += (
            [p]
            if p.is_file()
            else [f for f in p.rglob("*") if f.suffix in (".py", ".toml") and "__pycache__" not in f.parts]
        )
    for f in sorted(files):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@cache
def package_source_hash() -> str:
    """The code version of the library itself (:func:`source_hash` of ``ddscbf_gp/``)."""
    return source_hash(("ddscbf_gp",))


def provenance() -> dict:
    return {
        "versions": versions(),
        "git": git_revision(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }


def current_umask() -> int:
    """The process umask (read from /proc where possible; else set-and-restore)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file: ``0o666 & ~umask`` (e.g. 0644)."""
    return 0o666 & ~current_umask()


def make_temp_file(path: Path) -> tuple[int, str]:
    """A temp file beside ``path`` (for an atomic rename onto it) with the normal, umask-respecting mode.

    ``tempfile.mkstemp`` creates files 0600; renamed onto ``path`` that would hide the user's files from
    their group and others, unlike every other program's output.
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, default_file_mode())
    except OSError:  # pragma: no cover - e.g. a filesystem without modes
        pass
    return fd, tmp


def check_writable(path: str | os.PathLike, option: str) -> Path:
    """Raise :class:`~ddscbf_gp.errors.ConfigError` naming ``option`` unless a file can be written at ``path``.

    Checked before any work is done (so a long run never dies at the end): ``path`` must not be a folder,
    its nearest existing ancestor must be a folder, and a probe file must be creatable there (this also
    catches read-only file systems, and works for root, which ``os.access`` does not).
    """
    from .errors import ConfigError

    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError(
                f"{option}: {str(p)!r} is a folder; give a file path such as {str(p / 'out')!r}"
            )
        anc = p.parent
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        if not anc.is_dir():
            raise ConfigError(
                f"{option}: cannot write {str(p)!r}: {str(anc)!r} is a file, not a folder; choose another path"
            )
        fd, tmp = tempfile.mkstemp(prefix=".ddscbf-write-check.", dir=anc)
        os.close(fd)
        os.unlink(tmp)
        if p.exists() and not os.access(p, os.W_OK):
            raise ConfigError(
                f"{option}: {str(p)!r} exists and is not writable; choose another path or fix its permissions"
            )
    except OSError as exc:
        raise ConfigError(
            f"{option}: cannot write {str(p)!r} ({exc.strerror or exc}); choose a writable location"
        ) from exc
    return p


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temp file in the same folder and an atomic rename (umask-respecting mode)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = make_temp_file(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_json(path: str | os.PathLike, obj) -> Path:
    return atomic_write_bytes(
        path, (json.dumps(obj, indent=2, sort_keys=False, default=_default) + "\n").encode()
    )


def plain(obj, *, keep_tensors: bool = False):
    """The one converter of nested results (dicts, lists, tensors) to plain data, used by every ``to_dict``,
    JSON writer and model file.

    Dicts become dicts with ``str`` keys and lists/tuples become lists, recursively. ``keep_tensors=False``
    (JSON): tensors become nested lists and non-finite floats the strings ``"inf"``/``"nan"``; everything
    else is left as is (``json.dumps`` converts numpy values, paths and enums through :func:`_default`, as
    :func:`atomic_write_json` does). ``keep_tensors=True`` (``torch.save`` read back with
    ``weights_only=True``): tensors become detached CPU copies, ``bool``/``int``/``float``/``str``/``None``
    stay, anything else becomes its ``str``.
    """
    if isinstance(obj, dict):
        return {str(k): plain(v, keep_tensors=keep_tensors) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v, keep_tensors=keep_tensors) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone() if keep_tensors else obj.detach().cpu().tolist()
    if keep_tensors:
        return obj if isinstance(obj, (bool, int, float, str)) or obj is None else str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def _default(o):
    """The leaves :func:`plain` leaves to ``json.dumps``: numpy scalars and arrays, paths, enums."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value") and hasattr(o, "name"):
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
