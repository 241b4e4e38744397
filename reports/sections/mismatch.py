"""The report section of the ``mismatch`` stage: the pendulum whose model f is wrong.

``add(report)`` appends the section to a :class:`reports.sections.Report`: the plant and what each method
knows, the methods of both units (safe rate, Wilson interval, paired differences to the full oracle and to
SCBF, QP fallbacks), the drift learner's decision per state coordinate (χ² test, the bound a dropped row pays),
the two parts of DDSCBF-GP's margin, the learned drift against the truth, and the figure of d and d̂. Every
sentence with a number is generated from the cached payloads.
"""

from __future__ import annotations

from .format import cell, fmt, pct, results_name

TITLE = "Unknown drift: pendulum-mismatch"
UNITS = ("pendulum-mismatch", "pendulum-mismatch-logs")  # the stage's units (reports/build.py MISMATCH)
METHODS = ("cbf", "scbf", "oracle", "ddscbf-nn", "ddscbf-gp")
#: what each method knows on this plant (the report's usual labels call SCBF "the oracle"; here it is not)
LABELS = {
    "cbf": "CBF (model f)",
    "scbf": "SCBF (model f, true b)",
    "oracle": "oracle (true f and b)",
    "ddscbf-nn": "DDSCBF-NN (model f, MLP Δ̂)",
    "ddscbf-gp": "DDSCBF-GP (f + d̂, learned)",
}


def _data_text(u: dict) -> str:
    """The data a unit learned from, from its config."""
    cfg = u["summary"]["config"]
    d = cfg["data"]
    if d["source"] == "algorithm1":
        return f"Algorithm 1, N = {d['points']} reset states × n = {d['draws']:,} draws"
    logged = u["summary"].get("logged") or {}
    M = logged.get("transitions", d.get("transitions"))
    return f"logged rollouts, M = {M:,} transitions" + (
        f" in {logged['episodes']:,} episodes" if logged.get("episodes") else ""
    )


def _model_text(u: dict) -> str:
    t = u["margins"]["target"]
    return "a Δ-GP (Δ-mode)" if t == "delta" else "a GP per entry of Σ = bbᵀ (Σ-mode)"


def _p(v) -> str:
    """``p = …`` of a χ² test (a p-value below double precision is 0.0: written as a bound)."""
    if v is None:
        return "p = –"
    return "p < 1e-300 (below double precision)" if v == 0 else f"p = {v:.3g}"


def _decision_text(r: dict) -> str:
    name = r["name"]
    if r["decision"] == "declared zero":
        return (
            f"{name}: declared zero (gp.drift_structure: the model's row is taken as exact, nothing is paid)"
        )
    test = f"χ² = {r['chi2']:.3g} on {r['df']} degrees of freedom, {_p(r['p_value'])} at level {r['level']:g}"
    if r["decision"] == "dropped" and r.get("bound") == "gp":
        return (
            f"{name}: dropped ({test}: consistent with d_{name} = 0), so d̂_{name} = 0 — and the margin still pays "
            f"|∂_{name}h|·(|μ_{name}| + m_{name}), a GP band on |d_{name}| (explicit linear basis, its own "
            f"{r['margin_kind']} margin; sup over C {r['bound_sup']:.3g}, against the per-point Bonferroni bound "
            f"U_{name} = {r['upper_bound']:.3g})"
        )
    if r["decision"] == "dropped":
        return (
            f"{name}: dropped ({test}: consistent with d_{name} = 0), so d̂_{name} = 0 — and the margin still pays "
            f"|∂_{name}h|·U_{name} with U_{name} = {r['upper_bound']:.3g}, its Bonferroni upper bound on |d_{name}| over the data points"
        )
    return (
        f"{name}: learned ({test}), a GP on the per-point drift estimates with its own {r['margin_kind']} margin, "
        f"sup over C {r['margin_global']:.3g}"
    )


def _method_rows(rep, uid: str, u: dict) -> list:
    res = results_name("mismatch", uid)
    rows = []
    for m in METHODS:
        if m not in u["summary"]["methods"]:
            continue
        b = f"summary.methods.{m}"
        rows.append(
            [
                uid,
                LABELS[m],
                cell(res, u, f"{b}.safe_rate", "pct"),
                cell(res, u, f"{b}.ci95", "ci"),
                cell(res, u, f"{b}.diff_vs_oracle", "pp"),
                cell(res, u, f"{b}.diff_vs_scbf", "pp"),
                cell(res, u, f"{b}.fallbacks", "int"),
            ]
        )
    return rows


def results_items(units: dict) -> list[str]:
    """Per unit: DDSCBF-GP and the model-f baselines against the full oracle, from the numbers."""
    out = []
    for uid, u in units.items():
        ms = u["summary"]["methods"]
        if "oracle" not in ms:
            continue
        parts = [f"oracle {pct(ms['oracle']['safe_rate'])} {fmt(ms['oracle']['ci95'], 'ci')}"]
        for m in ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp"):
            if m in ms:
                parts.append(f"{LABELS[m].split(' (')[0]} − oracle = {fmt(ms[m]['diff_vs_oracle'], 'pp')}")
        gp = ms.get("ddscbf-gp")
        tail = ""
        if gp is not None:
            d = gp["diff_vs_oracle"]
            if d[1] > 0:
                tail = "; DDSCBF-GP's interval lies above zero: more trajectories stay safe than under the oracle"
            elif d[2] < 0:
                tail = "; DDSCBF-GP's interval lies below zero: fewer trajectories stay safe than under the oracle"
            else:
                tail = "; DDSCBF-GP's interval contains zero: it cannot be told from the oracle at this K"
        K = u["trajectories"]
        out.append(f"{uid} ({_data_text(u)}; K = {K}, paired, Newcombe): " + ", ".join(parts) + tail + ".")
        nn = ms.get("ddscbf-nn")
        if nn and nn["fallbacks"]:
            out.append(
                f"{uid}: DDSCBF-NN's QP was infeasible at {nn['fallbacks']} steps in "
                f"{nn['trajectories_with_fallback']} trajectories, where the filter applies the most-safe input in U "
                "(fail-closed) instead of u_nom: its safe rate is partly that of the fallback."
            )
    return out


def add(rep) -> None:
    units = {uid: rep.unit("mismatch", uid) for uid in UNITS}
    units = {k: v for k, v in units.items() if v is not None}
    if not units:
        return
    first = next(iter(units.values()))
    pl = first["plant"]
    cfg = first["summary"]["config"]
    blocks = [
        {
            "kind": "p",
            "text": (
                f"A plant the model gets wrong (not from the paper): the pendulum of Example 1 carries a payload, so its gravity "
                f"torque is ×{pl['gravity_factor']:g} the model's, and its hinge has viscous friction {pl['friction']:g} N·m·s; "
                f"the model's f has neither (the input gain and b are as before, noise ×{pl['noise_scale']:g}). CBF and SCBF use "
                "the model's f (SCBF with the true b, i.e. the true Δ); the full `oracle` knows f_true and b and is this "
                "section's reference; DDSCBF-NN learns Δ with the paper's MLP and uses the model's f. DDSCBF-GP learns the drift "
                "error d = f_true − f per state coordinate from the same transitions as its Δ or Σ model (the innovation "
                "e = x′ − x − (f + g u) dt has mean d(x) dt): a χ² test per coordinate keeps or drops it, a GP is fitted to a "
                "kept one, and the filter adds ∇h·d̂ to L_f h. Units: "
                + "; ".join(f"{uid} — {_data_text(u)}, {_model_text(u)}" for uid, u in units.items())
                + f"; K = {first['trajectories']} trajectories per method on common random numbers, h₀ ≥ "
                f"{cfg['x0'].get('h_min', 0):g}."
            ),
        },
        {"kind": "ul", "items": results_items(units)},
    ]
    rows = [r for uid, u in units.items() for r in _method_rows(rep, uid, u)]
    blocks.append(
        {
            "kind": "table",
            "id": "table-mismatch",
            "caption": "pendulum-mismatch: safe rates (Wilson 95%) and paired differences (Newcombe 95%) to the full oracle "
            "and to SCBF, per unit",
            "header": [
                "unit",
                "method",
                "safe rate",
                "95% CI",
                "Δ vs oracle [95% CI]",
                "Δ vs SCBF [95% CI]",
                "QP fallbacks",
            ],
            "rows": rows,
        }
    )
    items = []
    for uid, u in units.items():
        items.append(f"{uid}: " + "; ".join(_decision_text(r) for r in u["drift"]["rows"]) + ".")
    blocks.append({"kind": "p", "text": "What the drift learner decided, per state coordinate of d:"})
    blocks.append({"kind": "ul", "items": items})
    mg = first["margins"]
    blocks.append(
        {
            "kind": "p",
            "text": (
                "DDSCBF-GP's margin covers the error of its generator estimate by a union bound: "
                "|∇h·(d − d̂) + Δ − Δ̂| ≤ m_Δ(x) + Σ_i |∂_i h(x)|·m_i(x), where m_Δ is the Δ (or Σ) model's margin and m_i a "
                "learned coordinate's GP margin; a dropped coordinate contributes |∂_i h(x)|·U_i in place of m_i — it still "
                f"pays its Bonferroni bound — and a declared zero nothing. The confidence δ = {mg['delta']:g} is split evenly "
                f"between Δ and the {mg['tested_rows']} tested coordinate(s) of d (δ/{1 + mg['tested_rows']} = "
                f"{mg['delta_each']:.3g} each). With the {mg['kind']} margins this is a uniform bound over C under the GP's "
                "assumptions (Δ — or each learned entry of Σ — and each learned d_i a sample of its fitted GP prior, the "
                "hyper-parameters as fitted); "
                "a dropped coordinate's U_i bounds |d_i| at the data points and assumes it no larger between them. "
                "It is a probabilistic bound under these assumptions, not a certainty."
            ),
        }
    )
    mrows = []
    for uid, u in units.items():
        res, ev = results_name("mismatch", uid), u["evaluation"]
        learned = u["drift"]["learned"]
        mrows.append(
            [
                uid,
                _model_text(u),
                ", ".join(u["drift"]["rows"][i]["name"] for i in learned) or "none",
                ", ".join(u["drift"]["rows"][int(i)]["name"] for i in u["drift"]["dropped"]) or "none",
                cell(res, u, "margins.delta_margin_global", "g3"),
                cell(res, u, "margins.drift_margin_global", "g3"),
                cell(res, u, "evaluation.sup_true_effect", "g3"),
                cell(res, u, "evaluation.sup_effect_error", "g3"),
                f"{100 * ev['effect_coverage']:.1f}%",
                cell(res, u, "seconds", "s"),
            ]
        )
    blocks.append(
        {
            "kind": "table",
            "id": "table-mismatch-margins",
            "caption": "DDSCBF-GP on pendulum-mismatch: the rows of d learned and dropped, the two parts of its margin for h "
            "(sup over C), and — an evaluation against the truth on points of C — sup |∇h·d|, sup |∇h·(d − d̂)| and the "
            "share of points where the drift margin covers it; the unit's compute time",
            "header": [
                "unit",
                "Δ model",
                "d learned",
                "d dropped",
                "Δ/Σ margin sup_C",
                "drift margin sup_C",
                "sup_C |∇h·d|",
                "sup_C |∇h·(d − d̂)|",
                "covered",
                "seconds",
            ],
            "rows": mrows,
        }
    )
    parts = []
    for uid, u in units.items():
        m = u["margins"]
        if m["delta_margin_global"] > 0:
            parts.append(
                f"{uid}: the drift part {m['drift_margin_global']:.3g} is "
                f"{m['drift_margin_global'] / m['delta_margin_global']:.3g}× the {'Δ' if m['target'] == 'delta' else 'Σ'} "
                f"part {m['delta_margin_global']:.3g}"
            )
    if parts:
        blocks.append(
            {
                "kind": "p",
                "text": "The two parts of the margin (sup over C, the filter applies them pointwise): "
                + "; ".join(parts)
                + ".",
            }
        )
    arr_key = next(
        (k for k in rep.d["arrays"] if k.startswith("mismatch/") and "fig_true" in rep.d["arrays"][k]), None
    )
    if arr_key:
        from ..figures import mismatch as mismatch_figure

        uid = arr_key.split("/", 1)[1]
        u = rep.unit("mismatch", uid)
        i = int(rep.d["arrays"][arr_key]["fig_row"])
        ev = u["evaluation"]["rows"][str(i)]
        name = u["drift"]["rows"][i]["name"]
        others = [r for k, r in u["evaluation"]["rows"].items() if int(k) != i]
        only = " (the only non-zero row)" if all(r["sup_true"] == 0 for r in others) else ""
        blocks.append(
            rep.figure(
                "mismatch_drift",
                mismatch_figure.drift(rep.d["arrays"][arr_key]),
                f"{uid} ({_data_text(u)}): (a) the true drift error d_{name} = (f_true − f)_{name} over C{only}, "
                f"(b) the learned d̂_{name} on the same colour scale, the data points as dots, (c) on the slice "
                f"ω = 0 the error |d_{name} − d̂_{name}| beside the row's drift margin m_{name} (log scale). On "
                f"{u['evaluation']['grid_points']} points of C: sup |d_{name}| = {ev['sup_true']:.3g}, sup |d_{name} − "
                f"d̂_{name}| = {ev['sup_error']:.3g}, margin covers the error at {100 * ev['coverage']:.1f}% of them.",
            )
        )
    rep.section(TITLE, blocks)
