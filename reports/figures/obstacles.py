"""Phase portrait of the ``obstacles`` experiment (x–y plane): one panel per method, trajectories around the discs."""

from __future__ import annotations

import numpy as np

from . import METHOD_LABELS, _png, color, plt

METHODS = ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp")


def portrait(arr: dict) -> bytes:
    """PNG: per method (2×2 panels) the recorded x–y paths under noise (red ×: where a trajectory left C),
    the noise-free nominal paths from the same starts (grey, dashed), the disc boundaries and the goal."""
    methods = [m for m in METHODS if f"paths_{m}" in arr]
    fig, axes = plt.subplots(2, 2, figsize=(10, 5.2), sharex=True, sharey=True)
    boundaries = {k[len("boundary_") :]: v for k, v in arr.items() if k.startswith("boundary_")}
    box = arr["box"]
    for ax, m in zip(axes.flat, methods, strict=False):
        for p in arr["paths_nominal"]:
            ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.6, ls="--", zorder=1)
        paths, exits = arr[f"paths_{m}"], arr[f"exit_{m}"]
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], color=color(m), lw=0.7, alpha=0.8, zorder=2)
        bad = np.isfinite(exits)
        if bad.any():
            k = np.clip(np.round(exits[bad] / float(arr["dt"])).astype(int), 0, paths.shape[1] - 1)
            pts = paths[np.flatnonzero(bad), k]
            ax.plot(pts[:, 0], pts[:, 1], "x", color="tab:red", ms=5, mew=1.2, zorder=4)
        for line in boundaries.values():
            ax.fill(
                line[np.isfinite(line[:, 0]), 0], line[np.isfinite(line[:, 0]), 1], color="0.85", zorder=0
            )
            ax.plot(line[:, 0], line[:, 1], color="k", lw=1.2, zorder=3)
        g = arr["goal"]
        ax.plot([g[0]], [g[1]], marker="*", color="gold", mec="k", ms=12, zorder=5)
        ax.set_title(f"{METHOD_LABELS[m]}: {int((~bad).sum())}/{len(exits)} shown stayed safe")
        ax.set_aspect("equal")
        ax.set_xlim(box[0, 0], box[1, 0])
        ax.set_ylim(-1.4, 1.4)
    for ax in axes[-1]:
        ax.set_xlabel("$p_x$ (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("$p_y$ (m)")
    fig.tight_layout()
    return _png(fig)
