"""Bench stage: Σ-mode fit time from trajectory logs at 10⁵ and 10⁶ transitions, predict time for 1 000 states.

The log is produced by batched rollouts of the pendulum (not timed); the timed fit is everything a user
pays for after logging: innovations, binning into cells, and the per-entry GPs with plug-in noise.
"""

from __future__ import annotations

import resource
import time

import torch


def bench_sigma(sz, system, timed) -> dict:
    from ddscbf_gp.data import RolloutConfig, collect_rollouts
    from ddscbf_gp.data.cells import sigma_cells
    from ddscbf_gp.learners.sigma import fit_sigma

    out: dict = {"system": system.name, "fit_seconds": {}, "cells": {}, "log_seconds": {}}
    model = None
    for M in sz.sigma_M:
        t0 = time.perf_counter()
        log = collect_rollouts(
            system,
            RolloutConfig(
                episodes=max(50, 3 * M // 50), episode_horizon=2.0, exploration=1.0, seed=0, transitions=M
            ),
        )
        out["log_seconds"][str(M)] = time.perf_counter() - t0

        def fit(log=log):
            cells = sigma_cells(log, system, cells_per_dim=sz.sigma_cells_per_dim)
            return fit_sigma(cells, system_spec=system.spec(), restarts=sz.sigma_restarts, seed=0)

        stats, model = timed(fit, repeats=1, warmup=0)
        out["fit_seconds"][str(M)] = stats
        out["cells"][str(M)] = model.fit_info["cells"]
    learner = model.for_barrier(system.barrier)
    xq = system.barrier.sample(sz.predict_points, torch.Generator().manual_seed(7))

    def predict():
        learner._cache = None  # no reuse of the previous call's entries
        return learner.predict(xq)

    out["predict_seconds"], _ = timed(predict, repeats=sz.predict_repeats, warmup=2)
    out["predict_points"] = sz.predict_points
    out["transitions"] = list(sz.sigma_M)
    out["cells_per_dim"] = sz.sigma_cells_per_dim
    out["restarts"] = sz.sigma_restarts
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["single_repeat"] = True
    out["note"] = (
        "fit = innovations + binning + per-entry exact GPs (plug-in noise, 1 iteration); one timed fit per size"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    """Only this stage, at the full sizes: ``python -m reports.bench.sigma [--out FILE]``."""
    import argparse
    from pathlib import Path

    from ddscbf_gp.provenance import atomic_write_json, provenance
    from reports.bench import Sizes, _pendulum, machine_info, timed

    ap = argparse.ArgumentParser(prog="python -m reports.bench.sigma")
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "out" / "bench_sigma.json"
    )
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sz = Sizes.quick() if args.quick else Sizes.full()
    res = {
        "sigma": bench_sigma(sz, _pendulum(), timed),
        "machine": machine_info(),
        "provenance": provenance(),
    }
    atomic_write_json(args.out, res)
    for M, st in res["sigma"]["fit_seconds"].items():
        print(f"Σ-mode fit, {M} transitions ({res['sigma']['cells'][M]} cells): {st['median']:.2f} s")
    print(
        f"predict {res['sigma']['predict_points']} states: {1e3 * res['sigma']['predict_seconds']['median']:.2f} ms; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
