"""§1 set-up: the pinned settings and where they go beyond the paper."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .format import LABELS, box, x0_text

if TYPE_CHECKING:
    from .report import Report


def setup(rep: Report) -> None:
    exps, systems = rep.d["experiments"], rep.d["systems"]
    names = list(exps)
    rows = []

    def row(label, fn):
        rows.append([label] + [str(fn(exps[n], systems[n])) for n in names])

    row("paper example", lambda e, s: "Example 1" if s["name"] == "pendulum" else "Example 2")
    row("system", lambda e, s: s["description"])
    row("noise gain s (b ∝ s)", lambda e, s: f"{s['params']['s']:g} (noise scale ×{e['noise_scale']:g})")
    row("state box X", lambda e, s: box(s["domain"]))
    row("input box U", lambda e, s: box(s["inputs"]))
    row("sup_C h", lambda e, s: f"{s['sup_h']:g}")
    row("dt (data and closed loop)", lambda e, s: f"{e['dt']:g} s")
    row("horizon T", lambda e, s: f"{e['horizon']:g} s ({round(e['horizon'] / e['dt'])} steps)")
    row("trajectories K (pinned)", lambda e, s: e["trajectories"])
    row("seed", lambda e, s: e["seed"])
    row("initial states x₀", lambda e, s: x0_text(e))
    row("nominal controller", lambda e, s: s["nominal"])
    row(
        "safety condition",
        lambda e, s: (
            f"{e['filter']['mode']}: L_f h + L_g h u + Δ̂ − m(x) ≥ −α h, α = {e['filter']['alpha']:g}"
        ),
    )
    row(
        "QP",
        lambda e, s: f"{e['filter']['qp']} solver, margin {e['filter']['margin_scope']}, most-safe fallback",
    )
    row(
        "data (Algorithm 1)",
        lambda e, s: (
            f"N = {e['data']['points']} points ({e['data']['design']} in C, u = 0) × n = {e['data']['draws']} one-step draws"
        ),
    )
    row(
        "GP",
        lambda e, s: (
            f"{e['gp']['kernel']} ARD, {e['gp']['mean']} mean, on {e['data']['estimator']} data, "
            f"{e['gp']['restarts']} restarts ({e['gp'].get('optimizer', 'adam')}); margin {e['gp']['margin']} (δ = {e['gp']['delta']:g})"
        ),
    )
    row(
        "MLP (paper)",
        lambda e, s: (
            f"100-30 ReLU, MSE, {e['mlp']['epochs']} epochs, Adam lr {e['mlp']['lr']:g}, on {e['mlp']['estimator']} data"
        ),
    )
    row(
        "paper's safe rates",
        lambda e, s: ", ".join(f"{LABELS.get(k, k)} {v:g}%" for k, v in e["paper"].items()),
    )
    size = rep.d["size"]
    blocks = [
        {
            "kind": "p",
            "text": f"Report size: {size['name']} ({size['text']}). All numbers below come from the cached "
            f"results in results/*.json (code version {rep.d['code_version']}).",
        },
        {
            "kind": "p",
            "text": "The pinned experiments of DESIGN.md §4 (from ddscbf_gp/experiments/*.toml):",
        },
        {
            "kind": "table",
            "id": "table-settings",
            "caption": "Pinned settings (generated from the Experiment configs)",
            "header": ["setting"] + names,
            "rows": rows,
        },
        {"kind": "h3", "text": "Where the set-up goes beyond the paper"},
        {
            "kind": "p",
            "text": "The paper (§V) leaves these open or does not mention them; every one of them is our choice:",
        },
        {"kind": "ul", "items": beyond_paper(exps, systems)},
    ]
    if size["name"] != "full":
        blocks.insert(
            1,
            {
                "kind": "p",
                "text": f"This is not the full report: size '{size['name']}' overrides the pinned "
                f"settings with {size['overrides']}; numbers are not comparable to the paper's.",
            },
        )
    rep.section("Set-up", blocks)


def beyond_paper(exps: dict, systems: dict) -> list[str]:
    """The settings the paper leaves open, with the values of the pinned configs."""
    items = []
    pend = {n: e for n, e in exps.items() if systems[n]["name"] == "pendulum"}
    poly = {n: e for n, e in exps.items() if systems[n]["name"] == "polynomial"}
    for n, e in pend.items():
        p = systems[n]["params"]
        items += [
            f"{n}: mass m = {p['m']:g} (the paper gives g = {p['g']:g} and l = {p['l']:g} but no m; the input gain 1/(ml²) depends on it).",
            f"{n}: nominal controller u = −{p['gain']:g}·m·g·l·θ, a weak proportional law that cannot stabilise the upright "
            "pendulum alone (the paper does not state its nominal controller).",
            f"{n}: initial states {x0_text(e)}; horizon T = {e['horizon']:g} s; α = {e['filter']['alpha']:g}; "
            f"state box X = {box(systems[n]['domain'])} (contains C). The paper states none of these.",
        ]
    if poly:
        n0, e0 = next(iter(poly.items()))
        items += [
            f"{', '.join(poly)}: the bounded domain of Example 2, X = {box(systems[n0]['domain'])}: C = {{h ≥ 0}} ∩ X, leaving X counts as "
            f"unsafe, so sup_C h = {systems[n0]['sup_h']:g} is finite (needed for the Kushner/Proposition 1 certificates; the paper's C is unbounded).",
            f"{', '.join(poly)}: nominal controller = {systems[n0]['nominal']} (the paper says only 'a CLF').",
            f"{', '.join(poly)}: initial states {x0_text(e0)} — the cases where a safety filter matters (the paper: "
            f"'randomly sample 1000 trajectories'); horizon T = {e0['horizon']:g} s; α = {e0['filter']['alpha']:g}.",
            "polynomial-s015 is the same experiment at noise scale ×1.5 (b = 0.15x₂).",
        ]
    items += [
        "The safety condition is the relaxed form L_f h + L_g h u + Δ̂ − m(x) ≥ −α h(x) (the paper's §V does not give the QP), "
        "solved per state with the input bound |u| ≤ 5; an infeasible QP applies the most-safe input in U and is counted as a fallback.",
        "Safe means h(X_t) > 0 and X_t ∈ X at every Euler–Maruyama step t ≤ T with dt = 0.01 (the paper gives dt = 0.01 only for the data).",
        "Data: the N = 200 points are uniform in C (the paper: 'within state space'), taken at u = 0.",
        "MLP details: ReLU, Adam (lr 1e-3), minibatches of 32, standardised inputs and targets (the paper gives only the 100-30 layers, "
        "MSE and 500 epochs).",
        "Everything about the GP (quadratic-variation estimator, heteroscedastic exact GP, RBF ARD kernel, Lederer et al. margin with "
        "δ = 0.05) is ours: the paper names Gaussian-process regression only as future work.",
    ]
    return items
