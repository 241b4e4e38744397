"""Issue 14 report section (Markdown) from the JSON that the studies wrote: ``python -m reports.logs_section``.

Reads ``reports/out/{logs_study_1e4,logs_study_table,logs_study_1e6,replicates_study,replicates_study_x10,bench_sigma}.json``
(whichever exist) and writes ``reports/out/logs_section.md``; every number comes from those files.
"""

from __future__ import annotations

import json
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"


def _pp(d) -> str:
    return f"{100 * d[0]:+.1f} pp [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]"


def _load(name: str):
    p = OUT / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def render() -> str:
    lines = ["## Trajectory logs and Σ models (issue 14)", ""]
    runs, base = [], None
    for name in ("logs_study_1e4", "logs_study_table", "logs_study_1e6"):
        d = _load(name)
        if d:
            runs += d["runs"]
            base = base or d["baselines"]
    if runs:
        sc, cb = base["scbf"], base["cbf"]
        lines += [
            "Pendulum at noise ×10, DDSCBF-GP learned from logged rollout transitions (no resets; episodes from uniform starts",
            "in C under the nominal law + N(0, 1) exploration on u), 1000 closed-loop trajectories on common random numbers.",
            f"SCBF (oracle) {100 * sc['safe_rate']:.1f}% [{100 * sc['ci95'][0]:.1f}, {100 * sc['ci95'][1]:.1f}], "
            f"CBF {100 * cb['safe_rate']:.1f}%. Differences to SCBF are paired (Newcombe). `max excess` = max over a",
            "100×100 grid of C of |Δ − Δ̂| − m(x) (≤ 0: the margin covers everywhere).",
            "",
            "| transitions | mode | margin | safe rate | vs SCBF | max excess | sup abs err / sup abs Δ | C in occupied cells | collect+fit (s), shared CPU |",
            "|---:|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for r in sorted(runs, key=lambda r: (r["transitions"], r["target"], r["margin"])):
            lines.append(
                f"| {r['transitions']:,} | {r['target']} | {r['margin']} | {100 * r['safe_rate']:.1f}% | {_pp(r['diff_vs_scbf'])} | "
                f"{r['max_excess']:.3g} | {r['sup_error']:.3g} / {r['sup_abs_delta']:.3g} | "
                f"{100 * r['reach'].get('fraction_in_occupied_cells', float('nan')):.0f}% | {r['fit_seconds']:.0f} |"
            )
        lines.append("")
    d = _load("logs_study_1e4")
    if d and "second_barrier" in d:
        sb = d["second_barrier"]
        lines += [
            f"One Σ model ({sb['sigma_fitted_on']}) used unchanged for a second barrier, {sb['barrier']}: "
            f"SCBF {100 * sb['baselines']['scbf']['safe_rate']:.1f}%.",
            "",
            "| margin | safe rate | vs SCBF | max excess |",
            "|---|---:|---:|---:|",
        ]
        for r in sb["runs"]:
            lines.append(
                f"| {r['margin']} | {100 * r['safe_rate']:.1f}% | {_pp(r['diff_vs_scbf'])} | {r['max_excess']:.3g} |"
            )
        lines.append("")
    reps = {}
    for name in ("replicates_study", "replicates_study_x10"):
        d = _load(name)
        if d:
            reps.update(d["runs"])
    if reps:
        lines += [
            "Algorithm-1 (replicate) data, Σ-mode against today's Δ-mode (same design, 200 × 50 000 draws; paired safe flags):",
            "",
            "| experiment | Δ-mode | Σ-mode | Σ − Δ | max excess Δ / Σ |",
            "|---|---:|---:|---:|---:|",
        ]
        for k, r in reps.items():
            lines.append(
                f"| {k} | {100 * r['delta']['methods']['ddscbf-gp']['safe_rate']:.1f}% | "
                f"{100 * r['sigma']['methods']['ddscbf-gp']['safe_rate']:.1f}% | {_pp(r['sigma_minus_delta'])} | "
                f"{r['delta']['max_excess']:.3g} / {r['sigma']['max_excess']:.3g} |"
            )
        lines.append("")
    b = _load("bench_sigma")
    if b:
        s = b["sigma"]
        fits = ", ".join(
            f"{int(M):,} transitions: {st['median']:.1f} s ({s['cells'][M]} cells)"
            for M, st in s["fit_seconds"].items()
        )
        lines += [
            f"Bench (`reports/out/bench_sigma.json`, 1 torch thread, shared machine): Σ-mode fit from logs — {fits}; "
            f"predict Δ̂_h and its SD at {s['predict_points']} states: {1e3 * s['predict_seconds']['median']:.1f} ms; "
            f"peak RSS {s['peak_rss_mb']:.0f} MB.",
            "",
        ]
    if (OUT / "logs_margin_density.png").is_file():
        lines += ["![logged states, margin and error over C](logs_margin_density.png)", ""]
    return "\n".join(lines)


def main() -> int:
    text = render()
    (OUT / "logs_section.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
