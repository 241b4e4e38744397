"""The report's content, built once as a list of sections of blocks, then written as HTML and Markdown (jinja2).

Blocks: ``p`` (text), ``ul`` (items), ``h3``, ``table`` (header, rows of cells), ``figure`` (a PNG).
A table cell is a string or ``{"text", "src"}`` where ``src = [results file, dotted JSON path, format]``
names the number it shows, so the numbers of a table can be checked against results/*.json.
"""

from __future__ import annotations

import base64
import math
from pathlib import Path

import jinja2

from . import figures

HERE = Path(__file__).resolve().parent
METHOD_ORDER = ("scbf", "ddscbf-nn", "ddscbf-gp", "cbf")
LABELS = figures.METHOD_LABELS
ESTIMATORS = ("paper", "drift_shifted", "quadratic_variation")


# -- formatting (the test re-implements these four to check the tables) ---------------------------


def fmt(value, kind: str) -> str:
    if value is None:
        return "–"
    if kind == "pct":
        return f"{100 * value:.1f}%"
    if kind == "ci":
        return f"[{100 * value[0]:.1f}, {100 * value[1]:.1f}]"
    if kind == "pp":
        return f"{100 * value[0]:+.1f} pp [{100 * value[1]:+.1f}, {100 * value[2]:+.1f}]"
    if kind == "paper":
        return f"{value:g}%"
    if kind == "int":
        return str(int(value))
    if kind == "g3":
        return f"{value:.3g}"
    if kind == "g6":
        return f"{value:.6g}"
    if kind == "e2":
        return f"{value:.2e}"
    if kind == "s":
        return f"{value:.1f} s"
    raise ValueError(kind)


def cell(results: str, payload: dict, path: str, kind: str) -> dict:
    """A table cell showing ``payload[path]`` (dotted; list indices allowed) formatted as ``kind``."""
    return {"text": fmt(lookup(payload, path), kind), "src": [results, path, kind]}


def lookup(obj, path: str):
    for part in path.split("."):
        if obj is None:
            return None
        obj = obj[int(part)] if isinstance(obj, list) else obj.get(part)
    return obj


def verdict_of(check: dict) -> str:
    """pass / fail / inconclusive from a check's JSON (``verdict``, else derived from its fields)."""
    if "verdict" in check:
        return check["verdict"]
    if not check["passed"]:
        return "fail"
    return "pass" if check.get("conclusive") else "inconclusive"


def check_sentence(check: dict) -> str:
    """What a check's numbers say, in one or two sentences generated from them."""
    ctrls = check.get("negative_controls", [])
    n_fail = sum(not x["passed"] for x in ctrls)
    v = verdict_of(check)
    text = (
        f"Statistic {fmt(check['statistic'], 'g6')} against bound {fmt(check['bound'], 'g6')}: the real thing "
        f"{'passes' if check['passed'] else 'fails'}; {n_fail} of {len(ctrls)} negative controls fail. Verdict: {v}."
    )
    if v == "inconclusive" and check.get("reason"):
        text += f" Why: {check['reason']}."
    return text


def verification_summary(checks: list[tuple[dict, str]]) -> str:
    """The summary line: counts of pass / fail / inconclusive, and what failed or was inconclusive."""
    by = {"pass": [], "fail": [], "inconclusive": []}
    for c, exp in checks:
        by[verdict_of(c)].append(f"{c['name']} ({exp})")
    text = f"Of {len(checks)} check runs: {len(by['pass'])} pass, {len(by['fail'])} fail, {len(by['inconclusive'])} inconclusive."
    if by["fail"]:
        text += f" Failed: {', '.join(by['fail'])}."
    if by["inconclusive"]:
        text += f" Inconclusive: {', '.join(by['inconclusive'])}."
    return text


def coverage_clause(coverage: float, margin_kind: str) -> str:
    """The reading of a biased-data margin's coverage, from the number (no stale text)."""
    if coverage >= 1.0:
        return f": the {margin_kind} margin adds the estimator's bias (its sup over C), so it covers every grid point"
    return (
        f": {100 * (1 - coverage):.1f}% of C lies outside the {margin_kind} margin, so that part of the estimator's "
        "error is not covered"
    )


def two_by_two(uid: str, pinned: tuple[str, dict], estimators: tuple[str, dict]) -> list[list]:
    """The learner × estimator rows of one system. The pinned unit trains the GP on QV data and the MLP on
    paper data (the paper's method); the ``estimators`` unit swaps both (GP on paper, MLP on QV)."""
    rows = []
    for learner, m in (("MLP", "ddscbf-nn"), ("GP", "ddscbf-gp")):
        paper_src = pinned if m == "ddscbf-nn" else estimators
        qv_src = estimators if m == "ddscbf-nn" else pinned
        rows.append(
            [uid, learner]
            + [
                x
                for res, u in (paper_src, qv_src)
                for x in (
                    cell(res, u, f"summary.methods.{m}.safe_rate", "pct"),
                    cell(res, u, f"summary.methods.{m}.diff_vs_scbf", "pp"),
                    cell(res, u, f"behaviour.{m}.intervention", "g3"),
                )
            ]
        )
    return rows


def results_name(stage: str, uid: str) -> str:
    return f"{stage}-{uid}.json"


def pct(v) -> str:
    return fmt(v, "pct")


def pp1(v) -> str:
    return f"{100 * v:+.1f} pp"


# -- content --------------------------------------------------------------------------------------


class Report:
    """Collects the sections and the figures (name → PNG bytes) of one report."""

    def __init__(self, data: dict) -> None:
        self.d = data
        self.units = data["units"]  # "stage/id" -> payload
        self.figures: dict[str, bytes] = {}
        self.sections: list[dict] = []

    def unit(self, stage: str, uid: str) -> dict | None:
        return self.units.get(f"{stage}/{uid}")

    def figure(self, name: str, png: bytes, caption: str) -> dict:
        self.figures[name] = png
        return {
            "kind": "figure",
            "name": name,
            "file": f"figures/{name}.png",
            "caption": caption,
            "b64": base64.b64encode(png).decode(),
        }

    def section(self, title: str, blocks: list[dict]) -> None:
        self.sections.append(
            {
                "id": f"s{len(self.sections) + 1}",
                "number": len(self.sections) + 1,
                "title": title,
                "blocks": blocks,
            }
        )

    # 1 ------------------------------------------------------------------------------------------
    def setup(self) -> None:
        exps, systems = self.d["experiments"], self.d["systems"]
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
            lambda e, s: (
                f"{e['filter']['qp']} solver, margin {e['filter']['margin_scope']}, most-safe fallback"
            ),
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
        size = self.d["size"]
        blocks = [
            {
                "kind": "p",
                "text": f"Report size: {size['name']} ({size['text']}). All numbers below come from the cached "
                f"results in results/*.json (code version {self.d['code_version']}).",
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
        self.section("Set-up", blocks)

    # 2 ------------------------------------------------------------------------------------------
    def learning(self) -> None:
        blocks = [
            {
                "kind": "p",
                "text": (
                    "Each row reproduces the paper's Fig. 1 (pendulum) or Fig. 2 (polynomial, b = 0.1x₂): the training data Δ̃ "
                    "(black, with its standard error), the true Δ (yellow), and the learned Δ̂ at 400 validation points of C (red). "
                    "One panel per estimator, each with a GP fitted to that estimator's data (mean and margin band m(x) of the "
                    "experiment's margin kind), and the paper's MLP trained on the paper-estimator data. The true Δ depends on one "
                    "coordinate only (pendulum: Δ = −√3(sθ)²; polynomial: Δ = −(s x₂)²), so each panel plots against it; the "
                    "scatter of the data and of Δ̂ at one abscissa comes from the other coordinate. Note the different y-ranges: "
                    "the paper estimator's O(dt) bias ½FᵀHF·dt is orders of magnitude larger than Δ itself."
                ),
            }
        ]
        for uid, fig_no in (("pendulum", 1), ("polynomial-s010", 2)):
            arr = self.d["arrays"].get(f"pinned/{uid}")
            if not arr:
                continue
            u = self.unit("pinned", uid)
            est = u["estimators"]
            title = f"Fig. {fig_no} — {uid}: learning Δ from {est['N']} points × {est['draws']} draws"
            cap = (
                f"Fig. {fig_no} reproduced ({uid}). Paper-estimator bias averaged over the data points: "
                f"{est['paper']['mean_error']:+.3g} (its predicted leading term ½FᵀHF·dt averages {est['paper']['bias_bound_mean']:+.3g}); "
                f"true Δ averages {est['true_mean']:+.3g}."
            )
            blocks.append(self.figure(f"fig{fig_no}_{uid}_learning", figures.learning(arr, title), cap))
        self.section("Figures 1 and 2: learning Δ", blocks)

    # 3 ------------------------------------------------------------------------------------------
    def portraits(self) -> None:
        uid = "polynomial-s010"
        arr = self.d["arrays"].get(f"pinned/{uid}")
        blocks = []
        if arr and "portrait_boundary" in arr:
            s = self.d["systems"][uid]["params"]["s"]
            titles = {
                "a": "CLF alone, b = 0",
                "b": "CLF + CBF, b = 0",
                "c": f"CBF, b = {s:g}·x₂",
                "d": f"DDSCBF-GP, b = {s:g}·x₂",
            }
            n = arr["portrait_paths_a"].shape[0]
            idx = [int(i) for i in arr["portrait_index"]]
            cbf_unsafe = int(sum(1 for e in arr["portrait_exit_c"] if e < float("inf")))
            blocks.append(
                {
                    "kind": "p",
                    "text": (
                        f"Fig. 3 of the paper, reproduced on {uid} with the same {n} initial states in every panel, drawn from the "
                        "Monte Carlo's x₀ (states from which the noise-free CLF controller alone leaves C): the first "
                        f"{cbf_unsafe} whose CBF trajectory left C under noise and the first {n - cbf_unsafe} whose CBF trajectory "
                        f"stayed safe (trajectory numbers {', '.join(map(str, idx))}) — chosen so that panel (c) shows the failure the "
                        "paper illustrates, at its true frequency given in Table II. (a) and (b) simulate the noise-free system "
                        "(b = 0); (c) and (d) are the CBF and DDSCBF-GP trajectories of the Monte Carlo runs on the same Brownian "
                        "paths. Red crosses mark where a trajectory leaves C (h ≤ 0 or x ∉ X)."
                    ),
                }
            )
            blocks.append(
                self.figure(
                    "fig3_phase_portraits",
                    figures.portraits(arr, titles),
                    f"Fig. 3 (a–d) reproduced ({uid}), safe set boundary h = 0 in black.",
                )
            )
        self.section("Figure 3: phase portraits", blocks)

    # 4 ------------------------------------------------------------------------------------------
    def tables(self) -> None:
        blocks = []
        head = [
            "method",
            "safe rate (ours)",
            "95% CI (Wilson)",
            "paper",
            "Δ vs SCBF (paired, 95% CI)",
            "QP fallbacks",
            "mean |u|",
        ]
        t1 = self.unit("pinned", "pendulum")
        if t1:
            blocks.append(
                self.method_table(
                    "table-1",
                    f"Table I — pendulum, {t1['summary']['methods']['scbf']['trajectories']} runs",
                    [("pendulum", t1)],
                    head,
                )
            )
        polys = [
            (uid, self.unit("pinned", uid))
            for uid in ("polynomial-s010", "polynomial-s015")
            if self.unit("pinned", uid)
        ]
        if polys:
            blocks.append(
                self.method_table(
                    "table-2",
                    "Table II — polynomial system, b = 0.1x₂ and b = 0.15x₂",
                    polys,
                    ["safe rate", "95% CI", "paper", "Δ vs SCBF"],
                )
            )
        fits = []
        for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
            u = self.unit("pinned", uid)
            fit = (u or {}).get("summary", {}).get("gp", {}).get("fit") if u else None
            if fit:
                state = "converged" if fit.get("converged") else "did NOT converge"
                fits.append(
                    f"{uid}: {fit.get('optimizer')} {state} after {fit.get('iterations')} iterations of the kept restart "
                    f"({fit.get('total_iterations')} in all, {fit.get('failed_restarts')} of {fit.get('restarts')} restarts "
                    f"failed, −MLL/N = {fit.get('neg_mll_per_point', float('nan')):.4g})"
                )
        if fits:
            blocks.append(
                {
                    "kind": "p",
                    "text": "GP hyper-parameter fits of these runs (exact marginal likelihood): "
                    + "; ".join(fits)
                    + ".",
                }
            )
        blocks.append({"kind": "h3", "text": "Where our measurements differ from the paper, and why"})
        blocks.append({"kind": "ul", "items": self.differences()})
        self.section("Tables I and II: safe rates", blocks)

    def method_table(self, tid: str, caption: str, units: list, head: list[str]) -> dict:
        multi = len(units) > 1
        header = ["method"] + ([f"{h} ({uid})" for uid, _ in units for h in head] if multi else head[1:])
        rows = []
        for m in METHOD_ORDER:
            row = [LABELS[m]]
            for uid, u in units:
                res = results_name("pinned", uid)
                if m not in u["summary"]["methods"]:
                    row += ["–"] * (len(head) if multi else len(head) - 1)
                    continue
                base = f"summary.methods.{m}"
                row += [
                    cell(res, u, f"{base}.safe_rate", "pct"),
                    cell(res, u, f"{base}.ci95", "ci"),
                    cell(res, u, f"summary.paper.{m}", "paper") if m in u["summary"]["paper"] else "–",
                    cell(res, u, f"{base}.diff_vs_scbf", "pp"),
                ]
                if not multi:
                    row += [
                        cell(res, u, f"{base}.fallbacks", "int"),
                        cell(res, u, f"{base}.mean_abs_u", "g3"),
                    ]
            rows.append(row)
        return {"kind": "table", "id": tid, "caption": caption, "header": header, "rows": rows}

    def sweep_points(self, uid: str) -> dict[float, dict]:
        """noise scale → summary, for the pinned run and its sweep runs (and polynomial-s015 as ×1.5)."""
        pts = {}
        base = self.unit("pinned", uid)
        if base:
            pts[base["summary"]["noise_scale"]] = (results_name("pinned", uid), base)
        if uid == "polynomial-s010" and self.unit("pinned", "polynomial-s015"):
            u = self.unit("pinned", "polynomial-s015")
            pts[u["summary"]["noise_scale"]] = (results_name("pinned", "polynomial-s015"), u)
        for key, u in self.units.items():
            if key.startswith("sweep/") and u["spec"]["experiment"] == uid:
                pts[u["summary"]["noise_scale"]] = (results_name("sweep", key.split("/", 1)[1]), u)
        return dict(sorted(pts.items()))

    def differences(self) -> list[str]:
        out = []
        for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
            u = self.unit("pinned", uid)
            if not u:
                continue
            ms, paper = u["summary"]["methods"], u["summary"]["paper"]
            sc = ms["scbf"]
            for m in ("scbf", "ddscbf-nn", "cbf"):
                if m not in paper or m not in ms:
                    continue
                r, (lo, hi), p = ms[m]["safe_rate"], ms[m]["ci95"], paper[m] / 100
                head = f"{uid}, {LABELS[m]}: paper {paper[m]:g}%, ours {pct(r)} {fmt((lo, hi), 'ci')}"
                if lo <= p <= hi:
                    out.append(head + " — consistent: the paper's value lies inside our 95% interval.")
                    continue
                why = ""
                if m == "scbf":
                    why = (
                        "the oracle SCBF uses the true Δ, so its safe rate depends only on the set-up the paper leaves open "
                        "(x₀ set, horizon, α, nominal controller, m, the state box): this difference is one of set-up, not of learning."
                    )
                elif m == "cbf":
                    d = ms["cbf"]["diff_vs_scbf"]
                    why = (
                        f"at the paper's noise the CBF and SCBF differ by only {fmt(d, 'pp')} (paired, same noise paths), "
                        f"because |Δ| ≤ {u['estimators']['true_abs_max']:.2g} on C is small beside the other terms of the constraint "
                        f"(α·sup h = {u['summary']['config']['filter']['alpha'] * self.d['systems'][uid]['sup_h']:.2g}); "
                        f"the paper's CBF–SCBF gap is {paper['scbf'] - paper['cbf']:.1f} pp"
                    )
                    why += self.sweep_gap(uid) + "."
                elif m == "ddscbf-nn":
                    lr = u["learned"]
                    b = u.get("behaviour", {})
                    why = (
                        f"the MLP is trained on the paper estimator, whose O(dt) bias averages {u['estimators']['paper']['mean_error']:+.3g} "
                        f"while the true Δ averages {lr['true_mean']:+.3g}; the MLP's Δ̂ averages {lr['mlp']['mean_pred']:+.3g} over C "
                        f"(sup error {lr['mlp']['sup_error']:.3g}). "
                    )
                    if lr["mlp"]["mean_pred"] < lr["true_mean"]:
                        why += "The filter believes h falls faster than it does and demands h grow where the oracle lets it shrink"
                    else:
                        why += "The filter believes h falls more slowly than it does, so it is less cautious than the oracle"
                    why += f" (safe {pct(r)} vs SCBF {pct(sc['safe_rate'])}"
                    if "ddscbf-nn" in b and "scbf" in b:
                        bn, bs_ = b["ddscbf-nn"], b["scbf"]
                        why += (
                            f"; mean min_t h {bn['mean_min_h']:.3g} vs {bs_['mean_min_h']:.3g}, final ‖x‖ {bn['final_dist']:.3g} vs "
                            f"{bs_['final_dist']:.3g}, mean |u| {bn['mean_abs_u']:.3g} vs {bs_['mean_abs_u']:.3g}"
                        )
                    why += f"; {ms['ddscbf-nn']['fallbacks']} QP fallback steps vs {sc['fallbacks']})."
                out.append(f"{head} — differs by {pp1(r - p)}: {why}")
            gp = ms.get("ddscbf-gp")
            if gp:
                lr = u["learned"]["gp"]
                out.append(
                    f"{uid}, {LABELS['ddscbf-gp']} (not in the paper): {pct(gp['safe_rate'])} {fmt(gp['ci95'], 'ci')}, "
                    f"{fmt(gp['diff_vs_scbf'], 'pp')} vs the oracle SCBF; its GP mean has sup error {lr['sup_error']:.2g} on C "
                    f"and its margin (global {lr['margin_global']:.2g}) covers |Δ − μ| on {100 * lr['coverage']:.1f}% of C."
                )
            b = u.get("behaviour", {})
            bs = b.get("scbf", {})
            if "unsafe_exit_median" in bs:
                n_unsafe = round((1 - sc["safe_rate"]) * sc["trajectories"])
                txt = (
                    f"{uid}: where the failures come from — the oracle SCBF's {n_unsafe} unsafe trajectories leave C after a median "
                    f"{bs['unsafe_exit_median']:.2g} s ({100 * bs['unsafe_early_fraction']:.0f}% within the first 10% of T = "
                    f"{u['summary']['config']['horizon']:g} s) and start at a median h(x₀) = {bs['unsafe_h0_median']:.2g}, "
                    f"against {b['h0_median']:.2g} over all x₀ (sup_C h = {b['sup_h']:g})"
                )
                if bs["unsafe_h0_median"] < 0.5 * b["h0_median"]:
                    txt += (
                        "; they start close to the boundary, where the noise can carry the state out before any filter "
                        "acts, which is why all four methods lose about the same trajectories"
                    )
                out.append(txt + ".")
            fb = {m: ms[m]["fallbacks"] for m in ms if ms[m]["fallbacks"]}
            if fb:
                parts = ", ".join(
                    f"{LABELS[m]} {v} steps in {ms[m]['trajectories_with_fallback']} trajectories"
                    for m, v in fb.items()
                )
                out.append(
                    f"{uid}: the QP was infeasible at some steps ({parts}): no input with |u| ≤ 5 satisfies the constraint "
                    "there, and the filter applies the most-safe input in U (fail-closed) instead of u_nom."
                )
        out.append(
            f"Sampling noise: with K runs a safe rate has a binomial standard error √(p(1−p)/K) ≈ "
            f"{100 * math.sqrt(0.25 / max(1, self.d['size']['trajectories'])):.1f} pp at most (K = {self.d['size']['trajectories']}), "
            "and the paper's own 1000-run numbers carry about 1 pp; differences of 2–3 pp are not evidence of a discrepancy."
        )
        return out

    def sweep_gap(self, uid: str) -> str:
        pts = self.sweep_points(uid)
        if len(pts) < 2:
            return ""
        parts = []
        for s, (_, u) in pts.items():
            d = u["summary"]["methods"]["cbf"]["diff_vs_scbf"]
            parts.append(f"×{s:g}: {fmt(d, 'pp')}")
        return (
            "; the sweep shows them separating as the noise grows (CBF − SCBF at noise "
            + ", ".join(parts)
            + ")"
        )

    # 5 ------------------------------------------------------------------------------------------
    def sweep(self) -> None:
        panels, rows = [], []
        for uid in ("pendulum", "polynomial-s010"):
            pts = self.sweep_points(uid)
            if not pts:
                continue
            methods = [m for m in METHOD_ORDER if all(m in u["summary"]["methods"] for _, u in pts.values())]
            panels.append(
                {
                    "title": uid,
                    "points": {
                        m: [
                            (s, u["summary"]["methods"][m]["safe_rate"], *u["summary"]["methods"][m]["ci95"])
                            for s, (_, u) in pts.items()
                        ]
                        for m in methods
                    },
                }
            )
            for s, (res, u) in pts.items():
                K = u["summary"]["methods"]["scbf"]["trajectories"]
                rows.append(
                    [uid, f"×{s:g}", str(K)]
                    + [cell(res, u, f"summary.methods.{m}.safe_rate", "pct") for m in METHOD_ORDER]
                    + [
                        cell(res, u, "summary.methods.cbf.diff_vs_scbf", "pp"),
                        cell(res, u, "summary.methods.ddscbf-gp.diff_vs_scbf", "pp"),
                    ]
                )
        blocks = [
            {
                "kind": "p",
                "text": (
                    "The same systems with the diffusion b multiplied by the noise scale; every scale has its own data, fits and "
                    f"Monte Carlo (Δ changes with the noise). ×1 is the pinned run; {self.d['size']['sweep_text']}. On the polynomial "
                    "system polynomial-s015 (b = 0.15x₂) is the point ×1.5."
                ),
            }
        ]
        if panels:
            blocks.append(
                self.figure(
                    "noise_sweep",
                    figures.sweep(panels),
                    "Safe rate against noise scale, 95% Wilson intervals.",
                )
            )
            blocks.append(
                {
                    "kind": "table",
                    "id": "table-sweep",
                    "caption": "Noise sweep: safe rates",
                    "rows": rows,
                    "header": ["system", "noise", "K"]
                    + [LABELS[m] for m in METHOD_ORDER]
                    + ["CBF − SCBF", "DDSCBF-GP − SCBF"],
                }
            )
            blocks.append({"kind": "ul", "items": self.sweep_text()})
        self.section("Noise sweep", blocks)

    def data_efficiency(self) -> None:
        """The data-efficiency study of ``make study`` (a ``ddscbf-gp sweep`` folder), if it has been run."""
        from . import study

        st = self.d.get("study") or {}
        summ = st.get("summary")
        if not summ or not summ["rows"]:
            self.section(
                "Data efficiency",
                [
                    {
                        "kind": "p",
                        "text": (
                            "Not built here: the study is a Dask sweep of its own (`make study`, or `make study STUDY=quick` for the "
                            "reduced grid; resumable, and `SCHEDULER=tcp://host:8786` runs it on a cluster). Its results are read from "
                            f"`{st.get('folder', 'reports/out/study')}` by the next `make report`."
                        ),
                    }
                ],
            )
            return
        rows = [
            [
                r["group"]["experiment"],
                f"×{r['group']['noise_scale']:g}",
                "QV"
                if r["group"]["data.estimator"] == "quadratic_variation"
                else r["group"]["data.estimator"],
                r["group"]["gp.margin"],
                str(r["N"]),
                str(r["n"]),
                f"{r['budget']:.0e}",
                str(r["seeds"]),
                str(r["K"]),
                pct(r["scbf"]),
                pct(r["ddscbf_gp"]),
                f"{100 * r['gap']:+.1f} [{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}]",
            ]
            for r in summ["rows"]
        ]
        best = [
            [
                b["group"]["experiment"],
                f"×{b['group']['noise_scale']:g}",
                "QV"
                if b["group"]["data.estimator"] == "quadratic_variation"
                else b["group"]["data.estimator"],
                b["group"]["gp.margin"],
                "none ≤ 10⁷" if b["within_1pp"] is None else f"{b['within_1pp']:.0e}",
                "none ≤ 10⁷" if b["within_3pp"] is None else f"{b['within_3pp']:.0e}",
            ]
            for b in summ["budgets"]
        ]
        seeds = sorted({r["seeds"] for r in summ["rows"]})
        blocks = [
            {
                "kind": "p",
                "text": (
                    f"Sweep `{st['name']}` ({st['results']} of {st['tasks']} points finished, code {st['code']}): the safe-rate gap "
                    "DDSCBF-GP − SCBF against the number of one-step transitions N·n (the paper uses 10⁷). Each seed draws its own "
                    f"data, GP and Monte Carlo on common random numbers; the interval is a 95% Student-t interval over the {seeds} "
                    "seeds of the per-seed paired gaps. 'Within x pp' = the whole interval inside ±x pp (equivalence; a large "
                    "positive gap is conservatism, not a match)."
                ),
            },
            self.figure(
                "data_efficiency",
                study.figure(summ),
                "DDSCBF-GP − SCBF (pp) against N·n, the better N/n split per budget, 95% t-intervals over seeds.",
            ),
            {
                "kind": "table",
                "id": "table-data-efficiency-budget",
                "caption": "Smallest budget N·n within 1 pp and 3 pp of SCBF",
                "header": ["system", "noise", "estimator", "margin", "within 1 pp", "within 3 pp"],
                "rows": best,
            },
            {
                "kind": "table",
                "id": "table-data-efficiency",
                "caption": "Data efficiency: every grid point (means over seeds)",
                "header": [
                    "system",
                    "noise",
                    "estimator",
                    "margin",
                    "N",
                    "n",
                    "N·n",
                    "seeds",
                    "K",
                    "SCBF",
                    "DDSCBF-GP",
                    "gap pp [95% CI]",
                ],
                "rows": rows,
            },
        ]
        self.section("Data efficiency", blocks)

    def sweep_text(self) -> list[str]:
        out = []
        for uid in ("pendulum", "polynomial-s010"):
            pts = self.sweep_points(uid)
            if len(pts) < 2:
                continue
            lo_s, hi_s = min(pts), max(pts)
            a, b = pts[lo_s][1]["summary"]["methods"], pts[hi_s][1]["summary"]["methods"]
            txt = (
                f"{uid}: from noise ×{lo_s:g} to ×{hi_s:g} the SCBF safe rate goes {pct(a['scbf']['safe_rate'])} → {pct(b['scbf']['safe_rate'])}, "
                f"CBF {pct(a['cbf']['safe_rate'])} → {pct(b['cbf']['safe_rate'])} (CBF − SCBF {pp1(a['cbf']['diff_vs_scbf'][0])} → "
                f"{pp1(b['cbf']['diff_vs_scbf'][0])}), DDSCBF-GP {pct(a['ddscbf-gp']['safe_rate'])} → {pct(b['ddscbf-gp']['safe_rate'])} "
                f"(vs SCBF {pp1(b['ddscbf-gp']['diff_vs_scbf'][0])} at ×{hi_s:g}), DDSCBF-NN {pct(a['ddscbf-nn']['safe_rate'])} → "
                f"{pct(b['ddscbf-nn']['safe_rate'])}."
            )
            out.append(txt)
        return out

    # 6 ------------------------------------------------------------------------------------------
    def estimators(self) -> None:
        rows = []
        for uid in ("pendulum", "polynomial-s010", "polynomial-s015"):
            u = self.unit("pinned", uid)
            if not u:
                continue
            res = results_name("pinned", uid)
            for e in ESTIMATORS:
                b = f"estimators.{e}"
                rows.append(
                    [
                        uid,
                        figures.ESTIMATOR_LABELS[e],
                        cell(res, u, f"{b}.mean_error", "e2"),
                        cell(res, u, f"{b}.mean_error_se", "e2"),
                        cell(res, u, f"{b}.bias_bound_mean", "e2"),
                        cell(res, u, f"{b}.mean_se", "e2"),
                        cell(res, u, f"{b}.rmse", "e2"),
                        cell(res, u, f"{b}.max_abs_error", "e2"),
                        cell(res, u, f"{b}.snr", "g3"),
                        cell(res, u, "estimators.true_abs_max", "e2"),
                    ]
                )
        blocks = [
            {
                "kind": "p",
                "text": "Estimates Δ̃ at the N data points of each pinned dataset against the true Δ (verification-side oracle). "
                "'mean error' is the bias averaged over the points (± its standard error); 'predicted bias' is the paper "
                "estimator's leading term ½FᵀHF·dt averaged over the points (0 for the unbiased estimators); SNR is the median "
                "of |Δ|/SE.",
            },
            {
                "kind": "table",
                "id": "table-estimators",
                "caption": "Estimators: bias, standard error and error against the true Δ",
                "header": [
                    "dataset",
                    "estimator",
                    "mean error (bias)",
                    "± SE of mean",
                    "predicted bias",
                    "mean SE",
                    "RMSE",
                    "max |error|",
                    "median SNR",
                    "max |Δ|",
                ],
                "rows": rows,
            },
            {"kind": "h3", "text": "Effect of the biased estimator on the closed loop"},
            {
                "kind": "p",
                "text": (
                    "DDSCBF-GP trained on the paper estimator's data against the default quadratic-variation data (same samples, same "
                    "x₀, same noise paths). 'mean |u − u_nom|' is how far the filter holds the input from the nominal controller: the "
                    "time-average of |u − u_nom| over the steps inside C, averaged over all trajectories; 'mean min_t h' is how far "
                    "from the boundary the trajectories stay (the minimum of h along each, averaged); 'final ‖x‖' is the mean "
                    "distance from the origin at T of the trajectories that stayed safe (the nominal objective of Example 2 is the origin)."
                ),
            },
        ]
        rows, twobytwo = [], []
        for uid in ("pendulum", "polynomial-s010"):
            base, alt = self.unit("pinned", uid), self.unit("estimators", uid)
            if not base or not alt:
                continue
            rb, ra = results_name("pinned", uid), results_name("estimators", uid)
            for label, res, u, m, est in (
                ("GP", rb, base, "ddscbf-gp", "quadratic_variation"),
                ("GP", ra, alt, "ddscbf-gp", "paper"),
                ("SCBF (oracle)", rb, base, "scbf", "true Δ"),
            ):
                s = f"summary.methods.{m}"
                rows.append(
                    [
                        uid,
                        label,
                        est,
                        cell(res, u, f"{s}.safe_rate", "pct"),
                        cell(res, u, f"{s}.ci95", "ci"),
                        cell(res, u, f"{s}.diff_vs_scbf", "pp"),
                        cell(res, u, f"behaviour.{m}.intervention", "g3"),
                        cell(res, u, f"behaviour.{m}.mean_abs_u", "g3"),
                        cell(res, u, f"behaviour.{m}.mean_min_h", "g3"),
                        cell(res, u, f"behaviour.{m}.final_dist", "g3"),
                        cell(res, u, f"{s}.fallbacks", "int"),
                        cell(res, u, "learned.gp.mean_pred", "e2")
                        if m == "ddscbf-gp"
                        else cell(res, u, "learned.true_mean", "e2"),
                    ]
                )
            twobytwo += two_by_two(uid, (rb, base), (ra, alt))
        if rows:
            blocks.append(
                {
                    "kind": "table",
                    "id": "table-estimator-effect",
                    "caption": "DDSCBF-GP: paper estimator vs quadratic variation",
                    "header": [
                        "system",
                        "learner",
                        "training data",
                        "safe rate",
                        "95% CI",
                        "Δ vs SCBF",
                        "mean |u − u_nom|",
                        "mean |u|",
                        "mean min_t h",
                        "final ‖x‖",
                        "QP fallbacks",
                        "mean Δ̂ over C (true: SCBF row)",
                    ],
                    "rows": rows,
                }
            )
            blocks.append({"kind": "h3", "text": "Learner × estimator (DESIGN.md §3)"})
            blocks.append(
                {
                    "kind": "p",
                    "text": "The 2×2 separates the two changes from the paper's method: the learner (MLP → GP with a "
                    "margin) and the estimator (paper → quadratic variation). DDSCBF-NN is the paper's cell (MLP, paper).",
                }
            )
            blocks.append(
                {
                    "kind": "table",
                    "id": "table-2x2",
                    "caption": "Safe rate, paired difference vs SCBF and mean |u − u_nom| per learner and estimator",
                    "header": [
                        "system",
                        "learner",
                        "paper: safe rate",
                        "paper: Δ vs SCBF",
                        "paper: |u − u_nom|",
                        "QV: safe rate",
                        "QV: Δ vs SCBF",
                        "QV: |u − u_nom|",
                    ],
                    "rows": twobytwo,
                }
            )
            blocks.append({"kind": "ul", "items": self.estimator_text()})
        self.section("Estimators", blocks)

    def estimator_text(self) -> list[str]:
        out = []
        for uid in ("pendulum", "polynomial-s010"):
            base, alt = self.unit("pinned", uid), self.unit("estimators", uid)
            if not base or not alt:
                continue
            e = base["estimators"]
            qv, pa = base["summary"]["methods"]["ddscbf-gp"], alt["summary"]["methods"]["ddscbf-gp"]
            bq, bp = base["behaviour"]["ddscbf-gp"], alt["behaviour"]["ddscbf-gp"]
            ratio = e["paper"]["mean_se"] / e["quadratic_variation"]["mean_se"]
            out.append(
                f"{uid}: the paper estimator's bias averages {e['paper']['mean_error']:+.2e} against a true Δ of at most "
                f"{e['true_abs_max']:.2e} in magnitude, and its SE is {ratio:.0f}× that of quadratic variation. A GP on those data "
                f"learns Δ̂ ≈ {alt['learned']['gp']['mean_pred']:+.2e} on average (true {alt['learned']['true_mean']:+.2e}), with a "
                f"margin of {alt['learned']['gp']['margin_global']:.2g} (QV: {base['learned']['gp']['margin_global']:.2g}) that covers |Δ − μ| on "
                f"{100 * alt['learned']['gp']['coverage']:.1f}% of C (QV: {100 * base['learned']['gp']['coverage']:.1f}%)"
                + coverage_clause(alt["learned"]["gp"]["coverage"], base["summary"]["config"]["gp"]["margin"])
                + ". Closed loop: safe "
                f"{pct(pa['safe_rate'])} vs {pct(qv['safe_rate'])} with QV data, mean |u − u_nom| {bp['intervention']:.3g} vs {bq['intervention']:.3g}, "
                f"mean min_t h {bp['mean_min_h']:.3g} vs {bq['mean_min_h']:.3g}, final ‖x‖ {bp['final_dist']:.3g} vs {bq['final_dist']:.3g}, "
                f"QP fallback steps {pa['fallbacks']} vs {qv['fallbacks']}. "
            )
            if bp["mean_min_h"] > 1.5 * bq["mean_min_h"] and bp["intervention"] < bq["intervention"]:
                out[-1] += (
                    "The biased Δ̂ makes the filter drive the state towards the interior of C early; once there the "
                    "constraint is inactive, which is why its time-averaged |u − u_nom| is smaller, not larger."
                )
        return out

    # 7 ------------------------------------------------------------------------------------------
    def verification(self) -> None:
        rows, ctrl_rows, figs, checks = [], [], [], []
        for key, u in self.units.items():
            if not key.startswith("verify/"):
                continue
            c = u["check"]
            checks.append((c, u["experiment"]))
            res = results_name("verify", key.split("/", 1)[1])
            ctrls = c.get("negative_controls", [])
            n_fail = sum(not x["passed"] for x in ctrls)
            rows.append(
                [
                    c["name"],
                    u["experiment"],
                    cell(res, u, "check.statistic", "g6"),
                    cell(res, u, "check.bound", "g6"),
                    "yes" if c["passed"] else "no",
                    f"{n_fail}/{len(ctrls)}",
                    verdict_of(c),
                    cell(res, u, "check.seconds", "s"),
                ]
            )
            for i, x in enumerate(ctrls):
                ctrl_rows.append(
                    [
                        c["name"],
                        u["experiment"],
                        x["name"],
                        cell(res, u, f"check.negative_controls.{i}.statistic", "g6"),
                        cell(res, u, f"check.negative_controls.{i}.bound", "g6"),
                        "fails (as it must)"
                        if not x["passed"]
                        else "holds: cannot be told from the real thing",
                    ]
                )
            figs.append({"kind": "h3", "text": f"{c['name']} — {u['experiment']}: {verdict_of(c)}"})
            figs.append({"kind": "p", "text": f"{u['doc']} " + check_sentence(c)})
            figs.append(
                self.figure(
                    f"verify_{u['experiment']}_{c['name']}",
                    figures.check_curves(c),
                    f"{c['name']} on {u['experiment']}",
                )
            )
        blocks = [
            {
                "kind": "p",
                "text": f"The verification checks ({self.d['size']['verify_text']}), each with its measured statistic, its bound, "
                "its negative controls (planted defects run under the same settings, which must fail) and its "
                "verdict: pass only when the real thing passes and every control fails; inconclusive when a "
                "control holds (the check cannot tell it from the real thing) or a stated hypothesis gate fails. "
                + verification_summary(checks),
            },
            {
                "kind": "table",
                "id": "table-verification",
                "caption": "Verification checks",
                "header": [
                    "check",
                    "experiment",
                    "statistic",
                    "bound",
                    "passed",
                    "controls failed",
                    "verdict",
                    "seconds",
                ],
                "rows": rows,
            },
            {
                "kind": "table",
                "id": "table-verification-controls",
                "caption": "Negative controls (each must fail)",
                "header": ["check", "experiment", "control", "statistic", "bound", "outcome"],
                "rows": ctrl_rows,
            },
        ] + figs
        self.section("Verification", blocks)

    # 8 ------------------------------------------------------------------------------------------
    def timings(self) -> None:
        per_stage: dict[str, list] = {}
        rows = []
        for key, u in self.units.items():
            stage, uid = key.split("/", 1)
            per_stage.setdefault(stage, []).append(u["seconds"])
            tm = u.get("summary", {}).get("timings", {})
            detail = ", ".join(f"{k} {v:.1f}" for k, v in tm.items()) if tm else ""
            rows.append([stage, uid, fmt(u["seconds"], "s"), detail, u["key"]])
        total = sum(sum(v) for v in per_stage.values())
        stage_rows = [[s, str(len(v)), fmt(sum(v), "s")] for s, v in per_stage.items()] + [
            ["total", str(len(rows)), fmt(total, "s")]
        ]
        prov = self.d["provenance"]
        env = [[k, v] for k, v in prov.get("versions", {}).items()]
        env += [
            ["git revision", prov.get("git", "unknown")],
            ["code version (cache key)", self.d["code_version"]],
            ["machine", f"{prov.get('machine')} · {prov.get('cpus')} CPUs"],
            ["torch threads per worker", str(self.d["threads"])],
            ["seed", str(self.d["seed"])],
            ["report size", self.d["size"]["name"]],
        ]
        blocks = [
            {
                "kind": "p",
                "text": "Compute time of each unit of work as measured when it was computed (a cached build reuses them; "
                "units run in parallel worker processes, so the wall time of a build is shorter than the total). "
                "This build's own wall time and cache hits are in build.json.",
            },
            {
                "kind": "table",
                "id": "table-stage-times",
                "caption": "Compute time per stage",
                "header": ["stage", "units", "compute time"],
                "rows": stage_rows,
            },
            {
                "kind": "table",
                "id": "table-unit-times",
                "caption": "Compute time per unit (and the experiment's own breakdown, s)",
                "header": ["stage", "unit", "time", "breakdown", "cache key"],
                "rows": rows,
            },
            {
                "kind": "table",
                "id": "table-environment",
                "caption": "Environment (of the computed results)",
                "header": ["item", "value"],
                "rows": env,
            },
        ]
        warns = sorted({w for u in self.units.values() for w in u.get("warnings", [])})
        if warns:
            blocks.append({"kind": "p", "text": "Warnings raised while computing:"})
            blocks.append({"kind": "ul", "items": warns[:30]})
        self.section("Timings and environment", blocks)

    def obstacles(self) -> None:
        from . import obstacles_section  # several barriers (issue 15)

        obstacles_section.add(self)

    def build(self) -> Report:
        for part in (
            self.setup,
            self.learning,
            self.portraits,
            self.tables,
            self.sweep,
            self.data_efficiency,
            self.obstacles,
            self.estimators,
            self.verification,
            self.timings,
        ):
            part()
        return self


def box(b: dict) -> str:
    return " × ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(b["low"], b["high"], strict=True))


def x0_text(e: dict) -> str:
    x0 = e["x0"]
    if x0["kind"] == "uniform":
        return f"uniform in {{h ≥ {x0['h_min']:g}}} ∩ X"
    return (
        f"uniform in C ∩ X among the states from which the noise-free nominal controller alone leaves C within "
        f"{x0['horizon'] or e['horizon']:g} s"
    )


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


# -- writing --------------------------------------------------------------------------------------

_ENV = jinja2.Environment(
    loader=jinja2.FileSystemLoader(HERE / "templates"),
    autoescape=jinja2.select_autoescape(["html"]),
    trim_blocks=True,
    lstrip_blocks=True,
    undefined=jinja2.StrictUndefined,
)


def write(report: Report, meta: dict) -> tuple[str, str]:
    """(HTML, Markdown) of the report."""
    ctx = {"sections": report.sections, "meta": meta}
    return _ENV.get_template("report.html.j2").render(**ctx), _ENV.get_template("report.md.j2").render(**ctx)
