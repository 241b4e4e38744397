"""Reading a recording back: entity counts, a content digest that ignores rerun's fresh ids, and
``rerun rrd verify``."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

from ..errors import ConfigError
from .validate import _ROW_ID

__all__ = ["read_entities", "content_digest", "verify_file"]


def _recording_chunks(path: str | os.PathLike):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    recs = reader.recordings()
    if len(recs) != 1:
        raise ConfigError(f"{path}: expected one recording, found {len(recs)}")
    return recs[0], reader.stream(store=recs[0]).to_chunks()


def read_entities(path: str | os.PathLike) -> dict[str, int]:
    """Entity path -> row count of the recording in ``path`` (read with ``rerun.chunk.RrdReader``).

    The count is the number of non-static rows of the entity; an entity with only static data
    (e.g. the safe set) maps to its number of static rows. Entity paths are as rerun writes them,
    with a leading ``/`` (e.g. ``"/methods/cbf/h/0"``); ``/__properties`` is included.
    """
    _, chunks = _recording_chunks(path)
    temporal: dict[str, int] = {}
    static: dict[str, int] = {}
    for c in chunks:
        d = static if c.is_static else temporal
        d[c.entity_path] = d.get(c.entity_path, 0) + c.num_rows
    out = dict(static)
    out.update(temporal)
    return dict(sorted(out.items()))


def content_digest(path: str | os.PathLike) -> str:
    """SHA-256 of the recording's contents, independent of rerun's row ids, chunk ids and chunking.

    Covers the application id, the recording id and, for every row, its entity path, whether it
    is static, its timeline values and its component values, in logging order. Two files with the
    same digest show the same data in the viewer. The blueprint (viewer layout) is not included.
    """
    entry, chunks = _recording_chunks(path)
    rows: list[tuple[bytes, str, bool, list]] = []
    for c in chunks:
        rb = c.to_record_batch()
        names = rb.schema.names
        rid = rb.column(names.index(_ROW_ID)).to_pylist()
        cols = {n: rb.column(n).to_pylist() for n in names if n != _ROW_ID}
        keys = sorted(cols)
        for r in range(rb.num_rows):
            rows.append((rid[r], c.entity_path, bool(c.is_static), [(k, cols[k][r]) for k in keys]))
    rows.sort(key=lambda x: x[0])  # row ids increase in logging order
    h = hashlib.sha256()
    h.update(repr((entry.application_id, entry.recording_id)).encode())
    for _, ent, st, vals in rows:
        h.update(repr((ent, st, vals)).encode())
    return h.hexdigest()


def _rerun_executable() -> str:
    exe = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if exe.exists():
        return str(exe)
    import shutil

    found = shutil.which("rerun")
    if found is None:
        raise ConfigError("cannot find the `rerun` executable next to the Python interpreter or on PATH")
    return found


def verify_file(path: str | os.PathLike, *, timeout: float = 120.0) -> bool:
    """Run ``rerun rrd verify PATH`` (the ``rerun`` next to ``sys.executable``); True on exit status 0."""
    try:
        res = subprocess.run(
            [_rerun_executable(), "rrd", "verify", str(path)],
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


# -- views of whole runs --------------------------------------------------------------------------------
