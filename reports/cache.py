"""The stage cache: every unit of work is keyed by a hash of its config and of the code version.

A unit's files live in ``cache/<stage>/<unit>-<key>.*``; its JSON is written last (atomically,
after the ``.npz`` and ``.rrd`` beside it), so a unit counts as done exactly when its JSON exists.
An interrupted build therefore resumes at the first unfinished unit and never reads a truncated file.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from functools import cache
from pathlib import Path

import numpy as np

from ddscbf_gp.provenance import atomic_write_bytes, atomic_write_json, source_hash

ROOT = Path(__file__).resolve().parent.parent
# The code whose output the cache holds: the library, the verification checks, and this builder's
# compute functions (figures and rendering are redone on every build, so they are not part of it).
CODE = (
    "ddscbf_gp",
    "verification",
    "reports/stages",
)


@cache
def code_version() -> str:
    """sha256 over the source files (``*.py``, ``*.toml``) of :data:`CODE`, in path order."""
    return source_hash(CODE, ROOT)


def unit_key(spec: dict) -> str:
    blob = json.dumps({"spec": spec, "code": code_version()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class Unit:
    """Paths of one unit of work in the cache."""

    def __init__(self, cache_dir: Path, spec: dict) -> None:
        self.spec = spec
        self.key = unit_key(spec)
        self.id = spec["id"]
        self.stage = spec["stage"]
        self.folder = Path(cache_dir) / self.stage
        base = f"{self.id}-{self.key}"
        self.json = self.folder / f"{base}.json"
        self.npz = self.folder / f"{base}.npz"
        self.rrd = self.folder / f"{base}.rrd"

    def done(self) -> bool:
        if not self.json.is_file():
            return False
        try:
            meta = json.loads(self.json.read_text())
        except (OSError, ValueError):
            return False
        return all((self.folder / name).is_file() for name in meta.get("files", []))

    def load(self) -> dict:
        return json.loads(self.json.read_text())

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.npz.is_file():
            return {}
        with np.load(io.BytesIO(self.npz.read_bytes()), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def save(self, payload: dict, arrays: dict[str, np.ndarray] | None = None) -> dict:
        """Write the arrays (if any), then the JSON that marks the unit done; drop stale keys of this unit."""
        files = list(payload.get("files", []))
        if arrays:
            buf = io.BytesIO()
            np.savez_compressed(buf, **arrays)
            atomic_write_bytes(self.npz, buf.getvalue())
            files.append(self.npz.name)
        if self.rrd.is_file():
            files.append(self.rrd.name)
        payload = {
            **payload,
            "id": self.id,
            "stage": self.stage,
            "key": self.key,
            "code_version": code_version(),
            "spec": self.spec,
            "files": sorted(set(files)),
        }
        atomic_write_json(self.json, payload)
        stale = re.compile(rf"^{re.escape(self.id)}-(?!{self.key})[0-9a-f]{{16}}\.")
        for old in self.folder.iterdir():
            if stale.match(old.name):
                old.unlink(missing_ok=True)
        return payload
