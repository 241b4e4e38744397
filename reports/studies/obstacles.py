"""A study: which model of the Itô terms makes DDSCBF-GP on ``obstacles`` match the oracle SCBF.

``python -m reports.studies.obstacles [--trajectories K] [--out FILE] [--quick]``

Variants of DDSCBF-GP, each with its own fit and a closed-loop Monte Carlo on the experiment's initial
states and Brownian paths (common random numbers, so the paired difference to SCBF uses per-trajectory
safe flags, Newcombe's interval): ``gp.target`` ∈ {``sigma`` (one Σ = bbᵀ model for every barrier and ψ̂),
``delta`` (one Δ-GP per barrier and per ψ)} × ``gp.margin`` ∈ {``lederer``, ``none``}. CBF and SCBF are
simulated once. ``none`` separates the error of the learned mean from the conservatism of the margin.
Writes ``reports/out/obstacles_study.json``; the report's obstacles section shows it when present.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "obstacles_study.json"
VARIANTS = (("sigma", "lederer"), ("sigma", "none"), ("delta", "lederer"), ("delta", "none"))


def _row(res, ref) -> dict:
    from ddscbf_gp.stats import paired_difference, wilson

    k = int(res.safe.sum())
    w = wilson(k, res.safe.size)
    return {
        "safe_rate": w.rate,
        "ci95": [w.lo, w.hi],
        "trajectories": int(res.safe.size),
        "diff_vs_scbf": list(paired_difference(res.safe, ref.safe)),
    }


def main(argv: list[str] | None = None) -> int:
    import torch

    from ddscbf_gp.experiments import load_experiment, run_experiment
    from ddscbf_gp.provenance import atomic_write_json, provenance

    ap = argparse.ArgumentParser(
        prog="python -m reports.studies.obstacles", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument(
        "--quick", action="store_true", help="small data (60 points × 4000 draws, 1 restart): a smoke test"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    small = {"data.points": 60, "data.draws": 4000, "gp.restarts": 1} if args.quick else {}
    base = load_experiment("obstacles").with_overrides(trajectories=args.trajectories, **small)
    t = time.perf_counter()
    ref_run = run_experiment(base.with_overrides(methods=("cbf", "scbf")))
    ref = ref_run.results["scbf"]
    out: dict = {
        "experiment": base.to_dict(),
        "baselines": {m: _row(r, ref) for m, r in ref_run.results.items()},
        "variants": [],
    }
    for target, margin in VARIANTS:
        t0 = time.perf_counter()
        exp = base.with_overrides(methods=("ddscbf-gp",), **{"gp.target": target, "gp.margin": margin})
        run = run_experiment(exp)
        s = run.summary()
        out["variants"].append(
            {
                "target": target,
                "margin": margin,
                **_row(run.results["ddscbf-gp"], ref),
                "margins": {k: v for k, v in s["models"].items() if k.startswith("ddscbf-gp:")},
                "first_violated": s["methods"]["ddscbf-gp"]["first_violated"],
                "seconds": time.perf_counter() - t0,
            }
        )
        print(
            target, margin, out["variants"][-1]["safe_rate"], out["variants"][-1]["diff_vs_scbf"], flush=True
        )
    out["seconds"] = time.perf_counter() - t
    out["provenance"] = provenance()
    atomic_write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
