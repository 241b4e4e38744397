"""The drift error of ``pendulum-mismatch``: the true d = f_true − f, the learned d̂, and |d − d̂| beside the margin."""

from __future__ import annotations

import numpy as np

from . import _png, plt


def drift(arr: dict, names=("θ", "ω")) -> bytes:
    """PNG of the ``mismatch`` unit's arrays (:func:`reports.stages.mismatch.figure_arrays`): (a) d_i over C,
    (b) d̂_i over C on the same colour scale with the data points, (c) the slice ω = 0: |d_i − d̂_i| and the
    row's drift margin m_i (log scale). ``i`` is the figure's row (``fig_row``)."""
    i = int(arr["fig_row"])
    row = names[i] if i < len(names) else f"x{i + 1}"
    th, om = arr["fig_theta"], arr["fig_omega"]
    true, hat = arr["fig_true"], arr["fig_hat"]
    lo = float(np.nanmin([np.nanmin(true), np.nanmin(hat)]))
    hi = float(np.nanmax([np.nanmax(true), np.nanmax(hat)]))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    for ax, data, title in (
        (axes[0], true, f"(a) true $d_{{{row}}}(x) = (f_{{true}} - f)_{{{row}}}$"),
        (axes[1], hat, rf"(b) learned $\hat d_{{{row}}}(x)$"),
    ):
        mesh = ax.pcolormesh(th, om, data, shading="nearest", cmap="viridis", vmin=lo, vmax=hi)
        ax.contour(th, om, arr["fig_h"], levels=[0.0], colors="k", linewidths=1.0)
        ax.set_title(title)
        ax.set_xlabel(r"$\theta$")
        ax.set_ylabel(r"$\omega$")
        ax.set_aspect("equal")
        ax.grid(False)
        fig.colorbar(mesh, ax=ax, shrink=0.85)
    X = arr["data_X"]
    if len(X):
        axes[1].plot(X[:, 0], X[:, 1], ".", color="w", mec="k", mew=0.4, ms=4)
    ax = axes[2]
    ts = arr["slice_theta"]
    err = np.abs(arr["slice_true"] - arr["slice_hat"])
    ax.semilogy(ts, np.maximum(err, 1e-16), color="tab:red", label=rf"$|d_{{{row}}} - \hat d_{{{row}}}|$")
    ax.semilogy(ts, arr["slice_margin"], color="tab:green", label=rf"drift margin $m_{{{row}}}$")
    ax.set_title(r"(c) the slice $\omega = 0$ inside C")
    ax.set_xlabel(r"$\theta$")
    ax.legend(loc="best")
    fig.tight_layout()
    return _png(fig)
