"""The report's figures (matplotlib, Agg): each function takes cached results and returns PNG bytes."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ddscbf_gp.colors import method_color  # noqa: E402

METHOD_LABELS = {
    "cbf": "CBF",
    "scbf": "SCBF (oracle)",
    "ddscbf-nn": "DDSCBF-NN (paper)",
    "ddscbf-gp": "DDSCBF-GP (ours)",
}
ESTIMATOR_LABELS = {
    "paper": "paper (eq. E:est_Ah)",
    "drift_shifted": "drift-shifted",
    "quadratic_variation": "quadratic variation",
}
AXIS_LABELS = {0: r"$\theta$ ($x_1$)", 1: r"$x_2$"}

plt.rcParams.update(
    {
        "font.size": 9,
        "axes.titlesize": 10,
        "figure.dpi": 100,
        "savefig.dpi": 110,
        "axes.grid": True,
        "grid.alpha": 0.3,
    }
)


def color(method: str):
    return tuple(c / 255 for c in method_color(method))


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def learning(arr: dict, title: str) -> bytes:
    """Fig. 1/2: per estimator the data Δ̃ (± SE), the true Δ, the GP mean with its margin band; then the MLP."""
    ax_i = int(arr["axis"])
    xd, xv = arr["X"][:, ax_i], arr["V"][:, ax_i]
    order = np.argsort(xv)
    ests = ("paper", "drift_shifted", "quadratic_variation")
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.9))
    for ax, e in zip(axes, ests, strict=False):
        y, se = arr[f"y_{e}"], arr[f"se_{e}"]
        mu, m = arr[f"gp_{e}"], arr[f"margin_{e}"]
        ax.vlines(xv, mu - m, mu + m, color="tab:red", alpha=0.12, lw=1.5, label="GP mean ± margin m(x)")
        ax.errorbar(
            xd,
            y,
            yerr=se,
            fmt="o",
            ms=2,
            color="black",
            ecolor="0.6",
            elinewidth=0.6,
            label=r"data $\tilde\Delta$ ± SE",
        )
        ax.plot(
            xv[order],
            arr["true_V"][order],
            color="goldenrod",
            lw=2.2,
            alpha=0.85,
            zorder=3,
            label=r"true $\Delta$",
        )
        ax.plot(xv, mu, ".", ms=2.5, color="tab:red", zorder=4, label=r"GP mean $\hat\Delta$")
        bias = float(np.mean(y - arr["true_X"]))
        ax.set_title(
            f"{ESTIMATOR_LABELS[e]}\nmean(Δ̃ − Δ) = {bias:+.2e}, median SE = {np.median(se):.1e}", fontsize=9
        )
        ax.set_xlabel(AXIS_LABELS.get(ax_i, f"x{ax_i + 1}"))
    axes[0].set_ylabel(r"$\Delta(x) = \frac{1}{2}\mathrm{tr}(bb^\top\nabla^2 h)$")
    ax = axes[3]
    ax.errorbar(
        xd,
        arr["y_paper"],
        yerr=arr["se_paper"],
        fmt="o",
        ms=2.5,
        color="black",
        ecolor="0.6",
        elinewidth=0.6,
        label=r"paper-estimator data $\tilde\Delta$",
    )
    ax.plot(xv[order], arr["true_V"][order], color="goldenrod", lw=2.2, label=r"true $\Delta$")
    ax.plot(xv, arr["mlp_V"], ".", ms=3, color=color("ddscbf-nn"), label="MLP 100-30 output")
    ax.set_title(
        f"MLP (the paper's learner, on paper-estimator data)\nmean MLP − Δ = {np.mean(arr['mlp_V'] - arr['true_V']):+.2e}",
        fontsize=9,
    )
    ax.set_xlabel(AXIS_LABELS.get(ax_i, f"x{ax_i + 1}"))
    handles = {}
    for a in axes:
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(
        handles.values(),
        handles.keys(),
        loc="lower center",
        ncol=6,
        bbox_to_anchor=(0.5, -0.06),
        frameon=False,
    )
    fig.suptitle(title, y=1.03)
    return _png(fig)


def portraits(arr: dict, titles: dict[str, str]) -> bytes:
    """Fig. 3 (a–d): phase portraits with the boundary h = 0 and the state box X."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.6), sharex=True, sharey=True)
    bnd, box = arr["portrait_boundary"], arr["portrait_box"]
    cmap = plt.get_cmap("tab10")
    for ax, panel in zip(axes.ravel(), "abcd", strict=True):
        ax.plot(bnd[:, 0], bnd[:, 1], color="black", lw=1.6, label="h = 0 (boundary of C)")
        lo, hi = box
        ax.plot(
            [lo[0], hi[0], hi[0], lo[0], lo[0]],
            [lo[1], lo[1], hi[1], hi[1], lo[1]],
            ls="--",
            color="0.5",
            lw=1,
            label="state box X",
        )
        paths, exits = arr[f"portrait_paths_{panel}"], arr[f"portrait_exit_{panel}"]
        for j in range(paths.shape[0]):
            p = paths[j]
            ax.plot(p[:, 0], p[:, 1], color=cmap(j % 10), lw=1.0)
            ax.plot(p[0, 0], p[0, 1], "o", color=cmap(j % 10), ms=4)
            if np.isfinite(exits[j]):
                k = min(int(round(exits[j] / float(arr["portrait_dt"]))), p.shape[0] - 1)
                ax.plot(p[k, 0], p[k, 1], "x", color="red", ms=8, mew=2)
        unsafe = int(np.isfinite(exits).sum())
        ax.set_title(
            f"({panel}) {titles[panel]}\n{unsafe} of {paths.shape[0]} trajectories leave C", fontsize=9
        )
        ax.set_xlim(lo[0] - 0.1, hi[0] + 0.1)
        ax.set_ylim(lo[1] - 0.1, hi[1] + 0.1)
    for ax in axes[1]:
        ax.set_xlabel(r"$x_1$")
    for ax in axes[:, 0]:
        ax.set_ylabel(r"$x_2$")
    axes[0, 0].plot([], [], "o", color="0.3", ms=4, label="initial state")
    axes[0, 0].plot([], [], "x", color="red", ms=8, mew=2, label="exit from C (unsafe)")
    fig.legend(
        *axes[0, 0].get_legend_handles_labels(),
        loc="lower center",
        ncol=4,
        bbox_to_anchor=(0.5, -0.03),
        frameon=False,
    )
    return _png(fig)


def sweep(panels: list[dict]) -> bytes:
    """Safe rate vs noise scale per method, with 95% Wilson intervals; one panel per system.

    ``panels``: ``{"title", "points": {method: [(scale, rate, lo, hi), ...]}}``.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.2), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        methods = list(panel["points"])
        for i, m in enumerate(methods):
            pts = sorted(panel["points"][m])
            s = np.array([p[0] for p in pts]) * (1 + 0.025 * (i - (len(methods) - 1) / 2))
            r, lo, hi = (100 * np.array([p[k] for p in pts]) for k in (1, 2, 3))
            ax.errorbar(
                s,
                r,
                yerr=[r - lo, hi - r],
                fmt="-o",
                ms=4,
                capsize=3,
                color=color(m),
                label=METHOD_LABELS.get(m, m),
            )
        ax.set_xscale("log")
        scales = sorted({p[0] for m in methods for p in panel["points"][m]})
        ax.set_xticks(scales)
        ax.set_xticklabels([f"×{s:g}" for s in scales])
        ax.minorticks_off()
        ax.set_xlabel("noise scale (b multiplied by)")
        ax.set_ylabel("safe rate [%] (95% Wilson interval)")
        ax.set_title(panel["title"])
        ax.legend(fontsize=8)
    return _png(fig)


def _num(v):
    return np.nan if v is None else float(v)


def check_curves(check: dict) -> bytes:
    """A verification check's curves, drawn from its generic format (y with optional band, against x, and a bound)."""
    curves = check["details"].get("curves", [])
    k = max(1, len(curves))
    cols = min(k, 3)
    rows = (k + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.8 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.ravel()[k:]:
        ax.set_visible(False)
    if not curves:
        axes[0, 0].text(0.5, 0.5, "no curves", ha="center", va="center", transform=axes[0, 0].transAxes)
    for ax, c in zip(axes.ravel(), curves, strict=False):
        x = np.array([_num(v) for v in c["x"]])
        y = np.array([_num(v) for v in c["y"]])
        if c.get("y_lo") is not None and c.get("y_hi") is not None:
            ax.fill_between(
                x,
                [_num(v) for v in c["y_lo"]],
                [_num(v) for v in c["y_hi"]],
                color="tab:blue",
                alpha=0.2,
                label="95% interval",
            )
        ax.plot(x, y, "-o", ms=4, color="tab:blue", label="measured")
        if c.get("bound") is not None:
            ax.plot(
                x,
                [_num(v) for v in c["bound"]],
                "--",
                color="black",
                lw=1.3,
                label=c.get("bound_label") or "bound",
            )
        if c.get("logx"):
            ax.set_xscale("log")
        if c.get("logy"):
            ax.set_yscale("log")
        ax.set_xlabel(c["xlabel"])
        ax.set_ylabel(c["ylabel"])
        ax.set_title(c["name"], fontsize=9)
        ax.legend(fontsize=7)
    verdict = "PASS" if check["passed"] else "FAIL"
    fig.suptitle(f"{check['name']}: {verdict}", y=1.0 if rows == 1 else 0.995)
    fig.tight_layout()
    return _png(fig)
