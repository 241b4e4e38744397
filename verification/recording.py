"""A rerun recording of verification results (the recording layer, :mod:`ddscbf_gp.recording`, does the writing)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddscbf_gp.recording import Recorder

__all__ = ["record_checks"]


def record_checks(results, path, *, recording_id: str) -> Path:
    """A recording of verification results: each check's curves (and its bound) on the ``index`` timeline."""
    with Recorder(path, recording_id=recording_id, name="verification") as rec:
        for res in results:
            for c in res.curves:
                name = c.name.replace("/", ".")
                ys = np.asarray(c.y, dtype=float)
                bound = None if c.bound is None else np.asarray(c.bound, dtype=float)
                rec.curve(name, np.asarray(c.x, dtype=float), ys, bound=bound)
            rec.text(
                f"{res.name}: statistic {res.statistic:.4g} vs bound {res.bound:.4g} → "
                f"{'PASS' if res.passed else 'FAIL'}",
                level="INFO" if res.passed else "WARN",
            )
    return Path(path)
