"""Deliberate torch intra-op thread counts for small-tensor loops (DESIGN.md §5)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

from .errors import ConfigError


@contextmanager
def torch_threads(threads: int | None) -> Iterator[int]:
    """Run a block with ``threads`` intra-op threads (default 1), restoring the previous setting.

    torch's multi-threaded kernels on small and mid-size tensors (GP fits with N ≤ a few
    thousand, closed-loop steps over K ≤ 10⁴ states) are erratic on a 2-core machine, several times
    slower in wall time than one thread when other work runs beside them (``docs/decisions.md``,
    "Threads"). One thread is therefore the default for fits and Monte-Carlo loops; pass ``threads=k``
    to override.
    """
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"threads: got {threads!r}, need an integer >= 1 (or None for 1)")
    want = 1 if threads is None else threads
    prev = torch.get_num_threads()
    if want != prev:
        torch.set_num_threads(want)
    try:
        yield want
    finally:
        if want != prev:
            torch.set_num_threads(prev)
