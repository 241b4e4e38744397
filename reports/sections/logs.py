"""The report section "Trajectory logs and Σ models", from the ``logs`` stage's payloads.

Paired differences to the oracle SCBF are Newcombe intervals on the per-trajectory safe flags
(common random numbers: every unit runs on the same initial states and Brownian paths as its
``baselines`` unit). "Within x pp" would need the whole interval inside ±x pp.
"""

from __future__ import annotations

import io

import numpy as np

from ..stages.logs import unflag
from .format import margin_label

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


SYSTEM_TEXT = {
    "pendulum": "pendulum (b = [sθ, 0])",
    "polynomial": "polynomial-s010 (b = [0, s x₂])",
}


def _unit_system(key: str, v: dict) -> str:
    return v.get("system") or key.split("-x", 1)[0]


def _price_block(price: dict) -> dict:
    """The margin-price table of one system: the oracle with a margin r·|Δ(x)|, and DDSCBF-GP from 10⁴ logs,
    against the unit's own SCBF run on the same states and Brownian paths."""
    from ddscbf_gp.stats import paired_difference

    scbf = unflag(price["scbf"]["safe"])
    rows = [["SCBF (oracle)", "0", _pct(price["scbf"]), "—"]]
    for r in price["runs"]:
        d = paired_difference(unflag(r["safe"]), scbf)
        if r["kind"] == "learned":
            what = (
                f"DDSCBF-GP, {r['target']}-mode, {r['transitions']:,} logged transitions, "
                f"margin {margin_label(r['margin'])}"
            )
            rel = "—"
        else:
            what = (
                f"oracle, floor at M = {r['transitions']:,}"
                if r["kind"] == "floor"
                else f"oracle, fixed {100 * r['relative']:g}%"
            )
            rel = f"{100 * r['relative']:.2f}%"
        rows.append([what, rel, _pct(r), _pp(d)])
    return {
        "kind": "table",
        "id": f"table-logs-price-{price['system']}",
        "caption": (
            f"What a calibrated margin costs, {price['system']} ×{price['noise_scale']:g}, {price['trajectories']} "
            f"trajectories (one sample of initial states and Brownian paths for every row): the oracle SCBF run "
            f"with a margin r·|Δ(x)|. 'floor at M': r = z·√(2/(rank·M)), z = {price['z']:.3f} (one-sided "
            f"{100 * (1 - price['delta']):g}%), rank {price['rank']} — no unbiased estimator of Σ from M transitions, "
            "not even one that knows Σ up to a scale, justifies a smaller pointwise margin (Cramér–Rao, "
            "ddscbf_gp.stats.relative_sd_floor), so no calibrated learner with M transitions beats that row. "
            "DDSCBF-GP's β·sd margin uses the same one-sided z as its β unless the experiment sets gp.beta."
        ),
        "header": ["controller", "r", "safe rate", "vs SCBF (pp)"],
        "rows": rows,
    }


def section(report) -> None:
    """Append the section to ``report`` (a :class:`reports.sections.report.Report`)."""
    from ddscbf_gp.stats import paired_difference

    units = {k.split("/", 1)[1]: v for k, v in report.units.items() if k.startswith("logs/")}
    if not units:
        return
    blocks: list[dict] = []
    rows, summary = [], []
    groups = sorted(
        {(_unit_system(k, v), v["noise_scale"]) for k, v in units.items() if "noise_scale" in v},
        key=lambda g: (g[0] != "pendulum", g[0], -g[1]),
    )
    floors: dict[tuple[str, float, int], tuple] = {}  # (system, noise, M) → (paired diff, unit)
    for system, ns in groups:
        tag = f"{system}-x{ns:g}-"
        base = units.get(f"{tag}baselines")
        if base is None:
            continue
        scbf = unflag(base["methods"]["scbf"]["safe"])
        cbf = base["methods"]["cbf"]
        learned = [v for k, v in units.items() if k.startswith(tag) and "runs" in v and "source" in v]
        learned.sort(key=lambda v: (v["transitions"], v["source"] != "rollouts", v["target"]))
        price = units.get(f"{tag}margin-price")
        if price is not None:
            own = unflag(price["scbf"]["safe"])
            for r in price["runs"]:
                if r["kind"] == "floor":
                    floors[(system, ns, r["transitions"])] = (
                        paired_difference(unflag(r["safe"]), own),
                        price,
                    )
        for v in learned:
            for r in v["runs"]:
                d = paired_difference(unflag(r["safe"]), scbf)
                rows.append(
                    [
                        system,
                        f"×{ns:g}",
                        f"{v['transitions']:,}",
                        SOURCE.get(v["source"], v["source"]),
                        v["target"],
                        margin_label(r["margin"]),
                        _pct(r),
                        _pp(d),
                        _excess(r),
                        f"{r['coverage_2sd']:.2f}",
                        f"{r['margin_mean']:.3g}",
                        _reach(v.get("reach") or {}),
                    ]
                )
                if v["source"] == "rollouts" and v["transitions"] == 10_000 and ns == 10.0:
                    summary.append((system, v["target"], r["margin"], d, base["trajectories"]))
        blocks.append(
            {
                "kind": "p",
                "text": (
                    f"{SYSTEM_TEXT.get(system, system)} ×{ns:g}: SCBF (oracle) {_pct(base['methods']['scbf'])}, "
                    f"CBF {_pct(cbf)} ({base['trajectories']} trajectories)."
                ),
            }
        )
        if price is not None:
            blocks.append(_price_block(price))
    if rows:
        blocks.insert(
            0,
            {
                "kind": "p",
                "text": (
                    "DDSCBF-GP learned from trajectory logs (no resets: episodes started uniformly in C under the "
                    "system's nominal law + N(0, 1) exploration on u, ended on leaving C) and from Algorithm-1 data with "
                    "the same number of one-step transitions (100 reset states × M/100 draws), in Δ-mode (a GP on Δ_h) "
                    "and Σ-mode (a GP per entry of Σ = b bᵀ), on the pendulum and on polynomial-s010. Each row is one "
                    "fit and one closed loop on common random numbers; 'vs SCBF' is the paired difference of safe rates "
                    "(pp, Newcombe 95% interval); 'max excess' = max over a 100×100 grid of C of |Δ − Δ̂| − m(x) (≤ 0: the "
                    "margin covers everywhere; for the one-sided band, of Δ̂ − Δ − m(x), the only side it claims and "
                    "the side the filter needs); '2-sd' = share of that grid where |Δ − Δ̂| ≤ 2 sd; 'in cells' = share of C "
                    "in cells of the log with ≥ 10 transitions (in occupied cells, in brackets). Δ- and Σ-mode coincide on both systems (the noise enters one state, so Σ "
                    "has one non-zero entry, and ∇²h is constant), so Δ-mode is run only at 10⁴ logged transitions and on Algorithm-1 data."
                ),
            },
        )
        blocks.append(
            {
                "kind": "table",
                "id": "table-logs",
                "caption": "Trajectory logs vs Algorithm 1 at equal transition counts",
                "header": [
                    "system",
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
        uniform = {(system, t): d for system, t, m, d, _ in summary if m == "lederer"}
        items = [
            f"{system} ×10, 10⁴ logged transitions, {t}-mode, margin {margin_label(m)}: {_pp(d)} pp vs SCBF "
            f"({k} trajectories)"
            + (" — within 1 pp" if -0.01 <= d[1] and d[2] <= 0.01 else "")
            + (
                f"; the uniform margin (lederer) costs {_pp(uniform[(system, t)])} pp here"
                if m == "beta" and (system, t) in uniform
                else f"; the original uniform margin (lederer) costs {_pp(uniform[(system, t)])} pp here"
                if m == "band" and (system, t) in uniform
                else ""
            )
            for system, t, m, d, k in summary
        ]
        for (system, ns, M), (d, price) in floors.items():
            if M != 10_000:
                continue
            items.append(
                f"{system} ×{ns:g}, {price['trajectories']} trajectories: the oracle with the Cramér–Rao margin of "
                f"10⁴ transitions {_pp(d)} pp vs SCBF"
            )
            own = unflag(price["scbf"]["safe"])
            for r in price["runs"]:
                if r["kind"] == "learned":
                    items.append(
                        f"{system} ×{ns:g}, {price['trajectories']} trajectories: DDSCBF-GP ({r['target']}-mode, "
                        f"10⁴ logged transitions, margin {margin_label(r['margin'])}) "
                        f"{_pp(paired_difference(unflag(r['safe']), own))} pp "
                        "vs SCBF"
                    )
        blocks.append({"kind": "ul", "items": items})
    sb = units.get("pendulum-second-barrier")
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
                        margin_label(r["margin"]),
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
    study = {
        k.split("/", 1)[1]: v for k, v in report.d.get("study_units", {}).items() if k.startswith("logs/")
    }
    if study:
        read = [k for k, v in study.items() if v]
        missing = [k for k, v in study.items() if not v]
        text = "Long variants (`make study`, resumable): " + (
            f"read from its results: {', '.join(read)}. " if read else ""
        )
        if missing:
            what = [
                "the margin price at the report's K" if "margin-price" in k else f"no {k} row"
                for k in sorted(missing)
            ]
            text += (
                f"Not computed yet: {', '.join(missing)}; this build shows its reduced version instead "
                f"({'; '.join(what)})."
            )
        blocks.append({"kind": "p", "text": text})
    report.section("Trajectory logs and Σ models", blocks)


def _excess(r: dict) -> str:
    """The row's max excess: one-sided (Δ̂ − Δ − m) for the band, which claims only that side; |Δ − Δ̂| − m else."""
    if r["margin"] == "band" and "max_excess_one_sided" in r:
        return f"{r['max_excess_one_sided']:.3g} (one-sided)"
    return f"{r['max_excess']:.3g}"


def _reach(r: dict) -> str:
    """'reached% (occupied%)' of a run's data reach (the share of C in cells with enough transitions)."""
    if "fraction_reached" in r:
        return f"{100 * r['fraction_reached']:.0f}% ({100 * r['fraction_in_occupied_cells']:.0f}%)"
    if "fraction_in_occupied_cells" in r:
        return f"{100 * r['fraction_in_occupied_cells']:.0f}%"
    return "—"
