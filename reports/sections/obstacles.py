"""The report section of the ``obstacles`` unit: several barriers, relative degree two.

``add(report)`` appends the section to a :class:`reports.sections.Report`: the four methods with Wilson
intervals and the paired difference to SCBF, which barrier each unsafe trajectory hit first, the
per-constraint QP fallbacks (and slacks in elastic mode), the learned models' margins, the noise-free
check and the phase portrait. Every sentence with a number is generated from the cached payload.
"""

from __future__ import annotations

from .format import LABELS, cell, fmt, margin_label, results_name

METHODS = ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp")
TITLE = "Several barriers: obstacles"


def _pp(d) -> str:
    return fmt(d, "pp")


def sentences(s: dict) -> list[str]:
    """The target checks (within 3 pp of SCBF, ≥ 10 pp above the CBF), from the numbers."""
    ms = s["methods"]
    out = []
    if "ddscbf-gp" in ms and "scbf" in ms:
        d = ms["ddscbf-gp"]["diff_vs_scbf"]
        inside = -0.03 <= d[1] and d[2] <= 0.03
        out.append(
            f"DDSCBF-GP − SCBF = {_pp(d)} (paired, Newcombe): the 95% interval lies "
            + (
                "inside ±3 pp — within 3 pp of the oracle."
                if inside
                else "outside ±3 pp — the 3 pp target is not met."
            )
        )
    if "ddscbf-gp" in ms and "cbf" in ms:
        gap = ms["ddscbf-gp"]["safe_rate"] - ms["cbf"]["safe_rate"]
        out.append(
            f"DDSCBF-GP − CBF = {100 * gap:+.1f} pp ({'meets' if gap >= 0.10 else 'misses'} the ≥ 10 pp target)."
        )
    return out


def study_blocks(rep) -> list[dict]:
    """The options table of ``python -m reports.studies.obstacles`` (Σ vs Δ models × margins), when it has been run."""
    import json
    from pathlib import Path

    folder = (rep.d.get("study") or {}).get("folder")
    path = Path(folder).parent / "obstacles_study.json" if folder else None
    if path is None or not path.is_file():
        return []
    st = json.loads(path.read_text())
    rows = [
        [
            f"{v['target']} / {margin_label(v['margin'])}",
            fmt(v["safe_rate"], "pct"),
            fmt(v["ci95"], "ci"),
            fmt(v["diff_vs_scbf"], "pp"),
            ", ".join(
                f"{k.split(':', 1)[1]} {m['margin_h']:.2g}"
                for k, m in v["margins"].items()
                if m.get("margin_h")
            ),
        ]
        for v in st["variants"]
    ]
    K = st["variants"][0]["trajectories"] if st["variants"] else 0
    return [
        {
            "kind": "p",
            "text": (
                "Which model of the Itô terms (`python -m reports.studies.obstacles`, read from "
                f"`{path.name}`): DDSCBF-GP refitted per variant on the same data sizes, K = {K}, the same initial states "
                f"and Brownian paths; SCBF {fmt(st['baselines']['scbf']['safe_rate'], 'pct')}, CBF "
                f"{fmt(st['baselines']['cbf']['safe_rate'], 'pct')}. `none` (no margin) separates the learned mean's error "
                "from the margin's conservatism."
            ),
        },
        {
            "kind": "table",
            "id": "table-obstacles-options",
            "caption": "DDSCBF-GP variants on obstacles: model (Σ or Δ per barrier) / margin",
            "header": [
                "model / margin",
                "safe rate",
                "95% CI",
                "Δ vs SCBF [95% CI]",
                "global margin per barrier",
            ],
            "rows": rows,
        },
    ]


def add(rep) -> None:
    u = rep.unit("obstacles", "obstacles")
    if u is None:
        return
    s, res = u["summary"], results_name("obstacles", "obstacles")
    names = [b["name"] for b in s["barriers"]]
    degree = {b["name"]: b["degree"] for b in s["barriers"]}
    cfg = s["config"]
    K = next(iter(s["methods"].values()))["trajectories"]
    target = cfg["gp"].get("target", "delta")
    blocks = [
        {
            "kind": "p",
            "text": (
                f"Our multi-barrier experiment (not from the paper): a planar double integrator (n = 4, p = 2, d = 4, state-dependent "
                f"noise in positions and velocities, noise ×{s['noise_scale']:g}), a saturated PD law to the goal past two discs "
                f"(relative degree 2, stochastic HOCBF after Sarkar et al., arXiv 2004.03856) and exponential speed faces (relative "
                f"degree 1), {len(names)} constraints in one PIQP QP per state. K = {K} trajectories per method on common random numbers; "
                f"DDSCBF-GP learns "
                + (
                    "one barrier-agnostic Σ = bbᵀ model (a GP per entry) that serves every barrier and ψ function"
                    if target == "sigma"
                    else "one Δ-GP per barrier and per ψ function"
                )
                + f", with the {cfg['gp']['margin']} margin at δ = {cfg['gp']['delta']:g} (union bound, "
                f"δ/{round(cfg['gp']['delta'] / s['models']['confidence_delta_each'])} each)."
            ),
        },
        {"kind": "ul", "items": sentences(s)},
    ]
    rows = []
    for m in METHODS:
        if m not in s["methods"]:
            continue
        b = f"summary.methods.{m}"
        fv = s["methods"][m]["first_violated"]
        rows.append(
            [
                LABELS[m],
                cell(res, u, f"{b}.safe_rate", "pct"),
                cell(res, u, f"{b}.ci95", "ci"),
                cell(res, u, f"{b}.diff_vs_scbf", "pp"),
                ", ".join(f"{k} {v}" for k, v in fv.items() if v) or "none",
                cell(res, u, f"{b}.filter.fallback", "int"),
                cell(res, u, f"{b}.mean_abs_u", "g3"),
            ]
        )
    blocks.append(
        {
            "kind": "table",
            "id": "table-obstacles",
            "caption": f"obstacles: safe rates (Wilson 95%), K = {K}; first barrier hit by the unsafe trajectories",
            "header": [
                "method",
                "safe rate",
                "95% CI",
                "Δ vs SCBF [95% CI]",
                "first hit",
                "QP fallbacks",
                "mean |u|",
            ],
            "rows": rows,
        }
    )
    crow = []
    for nm in names:
        row = [nm, str(degree[nm])]
        for m in METHODS:
            if m not in s["methods"]:
                row.append("–")
                continue
            f = s["methods"][m]["filter"]
            txt = str(f["fallback_by_constraint"][nm])
            if "slack_active" in f:
                txt += f" · slack {f['slack_active'][nm]} (max {f['slack_max'][nm]:.2g})"
            row.append(txt)
        mh = s["models"].get(f"ddscbf-gp:{nm}", {})
        row.append(
            "–"
            if mh.get("margin_h") is None
            else f"{mh['margin_h']:.2g}"
            + (f" / ψ {mh['margin_psi']:.2g}" if mh.get("margin_psi") is not None else "")
        )
        crow.append(row)
    blocks.append(
        {
            "kind": "table",
            "id": "table-obstacles-constraints",
            "caption": "Per constraint: relative degree, QP fallbacks where that constraint is violated at the applied input"
            + (" (and elastic slacks)" if cfg["filter"].get("slack") == "elastic" else "")
            + ", and DDSCBF-GP's global margin sup over C (h, and ψ for degree 2)",
            "header": [
                "barrier",
                "degree",
                *[LABELS[m] for m in METHODS if m in s["methods"]],
                "DDSCBF-GP margin",
            ],
            "rows": crow,
        }
    )
    nf = u.get("noise_free")
    if nf:
        blocks.append(
            {
                "kind": "p",
                "text": "Noise-free check (b = 0, the same filters, the first "
                f"{nf['trajectories']} starts): "
                + "; ".join(f"{LABELS[m]} {nf[m]['unsafe']} unsafe" for m in METHODS if m in nf)
                + ". Disc hits without noise: "
                + ", ".join(
                    f"{LABELS[m]} {sum(v for k, v in nf[m]['first_violated'].items() if degree[k] == 2)}"
                    for m in METHODS
                    if m in nf
                )
                + ".",
            }
        )
    blocks += study_blocks(rep)
    arr = rep.d["arrays"].get("obstacles/obstacles")
    if arr and "paths_nominal" in arr:
        from ..figures import obstacles as obstacles_figure

        blocks.append(
            rep.figure(
                "obstacles_portrait",
                obstacles_figure.portrait(arr),
                f"obstacles: the first {u['portrait']} trajectories per method in the x–y plane under noise (coloured), the "
                "noise-free nominal PD law from the same starts (grey, dashed, mostly hidden under them), discs in black, goal ★, "
                "red × where a trajectory left C.",
            )
        )
    blocks.append(
        {
            "kind": "p",
            "text": "The run's rerun recording is recordings/obstacles.rrd (`rerun reports/out/recordings/obstacles.rrd`).",
        }
    )
    rep.section(TITLE, blocks)
