"""§2–3: the learned Δ̂ (Figs. 1–2) and the phase portraits (Fig. 3)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .. import figures

if TYPE_CHECKING:
    from .report import Report


def learning(rep: Report) -> None:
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
        arr = rep.d["arrays"].get(f"pinned/{uid}")
        if not arr:
            continue
        u = rep.unit("pinned", uid)
        est = u["estimators"]
        title = f"Fig. {fig_no} — {uid}: learning Δ from {est['N']} points × {est['draws']} draws"
        cap = (
            f"Fig. {fig_no} reproduced ({uid}). Paper-estimator bias averaged over the data points: "
            f"{est['paper']['mean_error']:+.3g} (its predicted leading term ½FᵀHF·dt averages {est['paper']['bias_bound_mean']:+.3g}); "
            f"true Δ averages {est['true_mean']:+.3g}."
        )
        blocks.append(rep.figure(f"fig{fig_no}_{uid}_learning", figures.learning(arr, title), cap))
    rep.section("Figures 1 and 2: learning Δ", blocks)


def portraits(rep: Report) -> None:
    uid = "polynomial-s010"
    arr = rep.d["arrays"].get(f"pinned/{uid}")
    blocks = []
    if arr and "portrait_boundary" in arr:
        s = rep.d["systems"][uid]["params"]["s"]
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
            rep.figure(
                "fig3_phase_portraits",
                figures.portraits(arr, titles),
                f"Fig. 3 (a–d) reproduced ({uid}), safe set boundary h = 0 in black.",
            )
        )
    rep.section("Figure 3: phase portraits", blocks)
