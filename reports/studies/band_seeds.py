"""The ``band`` margin on an oracle system over independent data seeds: does μ − Δ ≤ m hold at every point of a
fine grid of C on every seed, and what does it cost against the oracle SCBF?

``python -m reports.studies.band_seeds [--experiment pendulum-x10-logs] [--noise-scale S] [--seeds 20]
[--grid 200] [--closed-loop-seeds 0] [--trajectories 2000] [--out reports/out/band_seeds_study.json]``

Per seed s (the experiment's ``seed = s``: its own logs, fit and band draws, through the library's own
pipeline :func:`ddscbf_gp.experiments.logs.fit_logged` with ``gp.margin = "band"``): the max over a
``grid × grid`` lattice of C of ``μ − Δ − m`` (≤ 0: covered), of ``(μ − Δ)/m`` and of the standardised error
``(μ − Δ)/sd`` beside the band's c (the slack). The failure count over seeds gets a Clopper–Pearson 95 % upper
bound, to be compared with δ. The first ``--closed-loop-seeds`` seeds also run the closed loop (CBF, SCBF,
DDSCBF-GP on common random numbers, K trajectories): the paired difference to the SCBF with its interval.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "band_seeds_study.json"


def seed_row(exp, system, grid_n: int) -> dict:
    """One seed's coverage numbers (see the module docstring)."""
    from ddscbf_gp.experiments.logs import fit_logged

    t = time.perf_counter()
    learner, margin, _, info = fit_logged(exp, system)
    grid = system.barrier.grid(grid_n)
    true = system.oracle.delta(grid, system.barrier)
    pred = learner.predict(grid)
    err = pred.mean.to(torch.float64) - true
    m = margin.pointwise(grid).to(torch.float64)
    sd = pred.sd.to(torch.float64)
    keep = sd > 1e-9 * float(sd.max())
    b = margin.breakdown
    return {
        "seed": exp.seed,
        "max_excess": float((err - m).max()),
        "covered": bool(float((err - m).max()) <= 0.0),
        "max_error_over_margin": float((err / m.clamp_min(1e-300)).max()),
        "max_standardised_error": float((err[keep] / sd[keep]).max()),
        "c": b.get("c"),
        "claim": b.get("claim"),
        "margin_mean": float(m.mean()),
        "margin_global": float(margin.global_value),
        "reach": info.get("reach"),
        "residual_kept": [t.get("kept") for t in (info.get("fit") or {}).get("basis_residual", [])],
        "grid_points": int(grid.shape[0]),
        "seconds": time.perf_counter() - t,
    }


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.experiments import load_experiment, run_experiment
    from ddscbf_gp.provenance import atomic_write_json, provenance
    from ddscbf_gp.stats import clopper_pearson, paired_difference
    from ddscbf_gp.systems import load_system

    ap = argparse.ArgumentParser(prog="python -m reports.studies.band_seeds")
    ap.add_argument("--experiment", default="pendulum-x10-logs")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--noise-scale", type=float, default=None, help="override the experiment's noise scale")
    ap.add_argument("--grid", type=int, default=200)
    ap.add_argument("--closed-loop-seeds", type=int, default=0)
    ap.add_argument("--trajectories", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    a = ap.parse_args(argv)
    base = load_experiment(a.experiment).with_overrides(**{"gp.margin": "band"})
    if a.noise_scale is not None:
        base = base.with_overrides(noise_scale=a.noise_scale)
    system = load_system(base.system, noise_scale=base.noise_scale)
    rows, loops = [], []
    for s in range(a.seeds):
        exp = base.with_overrides(seed=s)
        rows.append(seed_row(exp, system, a.grid))
        r = rows[-1]
        print(
            f"seed {s}: max excess {r['max_excess']:+.3g}, max (μ−Δ)/m {r['max_error_over_margin']:.3f}, "
            f"max (μ−Δ)/sd {r['max_standardised_error']:.2f} vs c {r['c']:.2f}",
            flush=True,
        )
        if s < a.closed_loop_seeds:
            run = run_experiment(
                exp.with_overrides(trajectories=a.trajectories, methods=("cbf", "scbf", "ddscbf-gp"))
            )
            res = run.results
            d = paired_difference(res["ddscbf-gp"].safe, res["scbf"].safe)
            loops.append(
                {
                    "seed": s,
                    "trajectories": a.trajectories,
                    "safe_rate": {k: float(v.safe.mean()) for k, v in res.items()},
                    "ddscbf_gp_minus_scbf": list(d),
                }
            )
            print(
                f"  closed loop K={a.trajectories}: DDSCBF-GP − SCBF {100 * d[0]:+.1f} pp "
                f"[{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]",
                flush=True,
            )
    fails = sum(not r["covered"] for r in rows)
    cp = clopper_pearson(fails, len(rows))
    out = {
        "experiment": a.experiment,
        "margin": "band",
        "delta": base.gp.delta,
        "seeds": len(rows),
        "failures": fails,
        "failure_rate_clopper_pearson_95": [cp.lo, cp.hi],
        "compatible_with_delta": bool(cp.lo <= base.gp.delta),
        "rows": rows,
        "closed_loop": loops,
        "config": base.to_dict(),
        "provenance": provenance(),
    }
    atomic_write_json(a.out, out)
    print(
        f"{fails}/{len(rows)} seeds uncovered; Clopper–Pearson 95 % [{cp.lo:.3f}, {cp.hi:.3f}] vs δ = "
        f"{base.gp.delta} → {a.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
