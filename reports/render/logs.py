"""The report section "Trajectory logs and Σ models" (issue 14), from the ``logs`` stage's payloads.

Paired differences to the oracle SCBF are Newcombe intervals on the per-trajectory safe flags
(common random numbers: every unit runs on the same initial states and Brownian paths as its
``baselines`` unit). "Within x pp" would need the whole interval inside ±x pp.
"""

from __future__ import annotations

import io

import numpy as np

from ..logs_stage import unflag

SOURCE = {"rollouts": "logs (rollouts)", "algorithm1": "Algorithm 1 (resets)"}


def _pp(d) -> str:
    return f"{100 * d[0]:+.1f} [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]"


def _pct(r) -> str:
    return f"{100 * r['safe_rate']:.1f}% [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]"


def figure(arr: dict) -> bytes:
    """Logged transitions per cell, the uniform margin m(x) and |Δ − Δ̂| over C, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.colors as mcolors
    import matplotlib.pyplot as plt

    x, y = arr["fig_x"], arr["fig_y"]
    counts, m, err = arr["fig_counts"], arr["fig_margin"], arr["fig_error"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    c = np.where(counts > 0, counts, np.nan)
    im0 = axes[0].pcolormesh(x, y, c.T, norm=mcolors.LogNorm(), cmap="viridis", shading="nearest")
    axes[0].set_title(f"logged transitions per cell ({int(counts.sum()):,} in C)")
    vmax = float(np.nanmax(m))
    im1 = axes[1].pcolormesh(x, y, m.T, cmap="magma", shading="nearest", vmin=0, vmax=vmax)
    axes[1].set_title("uniform margin m(x)")
    im2 = axes[2].pcolormesh(x, y, err.T, cmap="magma", shading="nearest", vmin=0, vmax=vmax)
    axes[2].set_title(r"$|\Delta - \hat\Delta|$ (colour scale of m)")
    for ax, im in zip(axes, (im0, im1, im2), strict=True):
        ax.contour(x, y, np.isfinite(m).T.astype(float), levels=[0.5], colors="w", linewidths=1.0)
        ax.set_xlabel(r"$\theta$")
        ax.set_ylabel(r"$\dot\theta$")
        fig.colorbar(im, ax=ax)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def section(report) -> None:
    """Append the section to ``report`` (a :class:`reports.render.report.Report`)."""
    from ddscbf_gp.stats import paired_difference

    units = {k.split("/", 1)[1]: v for k, v in report.units.items() if k.startswith("logs/")}
    if not units:
        return
    blocks: list[dict] = []
    rows, scales = [], sorted({v["noise_scale"] for v in units.values() if "noise_scale" in v}, reverse=True)
    summary = []
    for ns in scales:
        base = units.get(f"x{ns:g}-baselines")
        if base is None:
            continue
        scbf = unflag(base["methods"]["scbf"]["safe"])
        cbf = base["methods"]["cbf"]
        learned = [v for k, v in units.items() if k.startswith(f"x{ns:g}-") and "runs" in v and "source" in v]
        learned.sort(key=lambda v: (v["transitions"], v["source"] != "rollouts", v["target"]))
        for v in learned:
            for r in v["runs"]:
                d = paired_difference(unflag(r["safe"]), scbf)
                rows.append(
                    [
                        f"×{ns:g}",
                        f"{v['transitions']:,}",
                        SOURCE.get(v["source"], v["source"]),
                        v["target"],
                        r["margin"],
                        _pct(r),
                        _pp(d),
                        f"{r['max_excess']:.3g}",
                        f"{r['coverage_2sd']:.2f}",
                        f"{r['margin_mean']:.3g}",
                        f"{100 * v['reach']['fraction_in_occupied_cells']:.0f}%"
                        if "fraction_in_occupied_cells" in (v.get("reach") or {})
                        else "—",
                    ]
                )
                if v["source"] == "rollouts" and v["transitions"] == 10_000 and ns == max(scales):
                    summary.append((v["target"], r["margin"], d))
        summary_text = (
            f"×{ns:g}: SCBF (oracle) {_pct(base['methods']['scbf'])}, CBF {_pct(cbf)} "
            f"({base['trajectories']} trajectories)."
        )
        blocks.append({"kind": "p", "text": summary_text})
    if rows:
        blocks.insert(
            0,
            {
                "kind": "p",
                "text": (
                    "DDSCBF-GP on the pendulum learned from trajectory logs (no resets: episodes started uniformly in C "
                    "under the nominal law + N(0, 1) exploration on u, ended on leaving C) and from Algorithm-1 data with the "
                    "same number of one-step transitions (100 reset states × M/100 draws), in Δ-mode (a GP on Δ_h) and "
                    "Σ-mode (a GP per entry of Σ = b bᵀ). Each row is one fit and one closed loop on common random numbers; "
                    "'vs SCBF' is the paired difference of safe rates (pp, Newcombe 95% interval); 'max excess' = max over a "
                    "100×100 grid of C of |Δ − Δ̂| − m(x) (≤ 0: the margin covers everywhere); '2-sd' = share of that grid "
                    "where |Δ − Δ̂| ≤ 2 sd; 'in cells' = share of C in occupied cells of the log."
                ),
            },
        )
        blocks.append(
            {
                "kind": "table",
                "id": "table-logs",
                "caption": "Trajectory logs vs Algorithm 1 at equal transition counts",
                "header": [
                    "noise",
                    "transitions",
                    "data",
                    "mode",
                    "margin",
                    "safe rate",
                    "vs SCBF (pp)",
                    "max excess",
                    "2-sd",
                    "mean m",
                    "in cells",
                ],
                "rows": rows,
            }
        )
    if summary:
        blocks.append(
            {
                "kind": "ul",
                "items": [
                    f"10⁴ logged transitions, {t}-mode, margin {m}: {_pp(d)} pp vs SCBF"
                    + (" — within 1 pp" if -0.01 <= d[1] and d[2] <= 0.01 else "")
                    for t, m, d in summary
                ],
            }
        )
    sb = units.get("second-barrier")
    if sb:
        scbf2 = unflag(sb["baselines"]["scbf"]["safe"])
        blocks.append(
            {
                "kind": "table",
                "id": "table-logs-second-barrier",
                "caption": f"One Σ model ({sb['fitted_on']}) serving a second barrier written afterwards: {sb['barrier']}",
                "header": ["margin", "safe rate", "vs SCBF (pp)", "max excess"],
                "rows": [
                    ["SCBF (oracle)", _pct(sb["baselines"]["scbf"]), "—", "—"],
                    [
                        "CBF",
                        _pct(sb["baselines"]["cbf"]),
                        _pp(paired_difference(unflag(sb["baselines"]["cbf"]["safe"]), scbf2)),
                        "—",
                    ],
                ]
                + [
                    [
                        r["margin"],
                        _pct(r),
                        _pp(paired_difference(unflag(r["safe"]), scbf2)),
                        f"{r['max_excess']:.3g}",
                    ]
                    for r in sb["runs"]
                ],
            }
        )
    fig_key = next(
        (k for k, v in report.d.get("arrays", {}).items() if k.startswith("logs/") and "fig_margin" in v),
        None,
    )
    if fig_key:
        arr = report.d["arrays"][fig_key]
        blocks.append(
            report.figure(
                "logs_margin_density",
                figure(arr),
                f"{fig_key.split('/', 1)[1]}: where the logs went (transitions per cell), the uniform Σ-mode margin m(x) "
                "and the error |Δ − Δ̂| (oracle Δ, evaluation only) on the same colour scale. The margin grows where the "
                "logs are thin.",
            )
        )
    report.section("Trajectory logs and Σ models", blocks)
