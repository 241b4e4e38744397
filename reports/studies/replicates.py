"""Σ-mode on Algorithm-1 (replicate) data against today's Δ-mode on the same experiment.

``python -m reports.studies.replicates [--experiments pendulum polynomial-s010] [--noise-scale S] [--trajectories K]``

For each experiment: Δ-mode (the existing ``run_experiment``: Algorithm 1, QV estimator, exact GP,
Lederer margin) and Σ-mode (``gp.target = "sigma"``: the same N × n design, per-point sums of
``e eᵀ/dt``, one GP per learned entry, the per-entry Lederer margin) on the same initial states and
Brownian paths, so the DDSCBF-GP safe flags are paired (Newcombe's interval). Also the max excess
of each margin over |Δ − Δ̂| on a 100×100 grid of C. Writes ``reports/out/replicates_study.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "replicates_study.json"


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.experiments import load_experiment, run_experiment
    from ddscbf_gp.margins import evaluate
    from ddscbf_gp.provenance import atomic_write_json, provenance
    from ddscbf_gp.stats import paired_difference

    ap = argparse.ArgumentParser(prog="python -m reports.studies.replicates")
    ap.add_argument("--experiments", nargs="+", default=["pendulum", "polynomial-s010"])
    ap.add_argument("--noise-scale", type=float, default=None)
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict = {"runs": {}}
    for name in args.experiments:
        base = load_experiment(name).with_overrides(
            trajectories=args.trajectories, noise_scale=args.noise_scale, methods=("cbf", "scbf", "ddscbf-gp")
        )
        row: dict = {}
        safe = {}
        for target in ("delta", "sigma"):
            run = run_experiment(base.with_overrides(**{"gp.target": target}))
            s = run.summary()
            grid = run.system.barrier.grid(100)
            ev = evaluate(run.gp, run.margin, grid, run.system.oracle.delta(grid, run.system.barrier))
            safe[target] = run.results["ddscbf-gp"].safe
            row[target] = {
                "methods": {
                    m: {k: v[k] for k in ("safe_rate", "ci95", "diff_vs_scbf")}
                    for m, v in s["methods"].items()
                },
                "max_excess": ev["max_excess"],
                "sup_error": ev["sup_error"],
                "sup_abs_delta": ev["sup_abs_delta"],
                "margin_global": run.margin.global_value,
                "seconds": s["seconds"],
            }
        row["sigma_minus_delta"] = list(paired_difference(safe["sigma"], safe["delta"]))
        out["runs"][f"{name} x{base.noise_scale:g}"] = row
        d = row["sigma_minus_delta"]
        print(
            f"{name} ×{base.noise_scale:g}: ddscbf-gp Δ-mode {100 * row['delta']['methods']['ddscbf-gp']['safe_rate']:.1f}% "
            f"Σ-mode {100 * row['sigma']['methods']['ddscbf-gp']['safe_rate']:.1f}% (Σ − Δ {100 * d[0]:+.1f} pp "
            f"[{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]); max excess Δ {row['delta']['max_excess']:.3g}, "
            f"Σ {row['sigma']['max_excess']:.3g}",
            flush=True,
        )
        atomic_write_json(args.out, {**out, "provenance": provenance()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
