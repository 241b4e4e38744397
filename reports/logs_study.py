"""Issue 14 study: DDSCBF-GP from trajectory logs (no resets) on the pendulum at noise ×10, against the oracle SCBF.

``python -m reports.logs_study [--sizes 1000 10000 ...] [--trajectories K] [--out FILE]``

For each log size M (transitions of rollouts started uniformly in C under the nominal law + N(0, 1)
exploration on u), target (Σ-mode, Δ-mode) and margin (the uniform ``lederer`` bound, the ``beta``
heuristic, ``none``): one fit and a closed-loop Monte Carlo of DDSCBF-GP on the experiment's initial
states and Brownian paths (common random numbers), so the paired difference to SCBF uses the
per-trajectory safe flags (Newcombe's interval, ``ddscbf_gp.stats.paired_difference``). CBF and SCBF
are simulated once. A second part fits one Σ model on the pendulum's logs and uses it, unchanged,
for a second barrier written afterwards (a tilted ellipse with an off-diagonal Hessian).
Writes ``reports/out/logs_study.json``; every number in it is measured by this script.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

DEFAULT_OUT = Path(__file__).resolve().parent / "out" / "logs_study.json"


def second_barrier_system(noise_scale: float):
    """The pendulum with a barrier written after the data: a tilted ellipse with an off-diagonal Hessian."""
    from ddscbf_gp.systems import make_system
    from ddscbf_gp.systems.pendulum import pendulum

    base = pendulum(noise_scale)
    s = 0.1 * noise_scale

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        out[:, 0, 0] = s * x[:, 0]
        return out

    def h(x):
        return 0.12 - 1.5 * x[:, 0] ** 2 - 0.8 * x[:, 0] * x[:, 1] - x[:, 1] ** 2

    return make_system(
        name="pendulum-h2",
        f=base.dynamics.f,
        g=base.dynamics.g,
        b=b,
        h=h,
        domain=base.dynamics.domain,
        inputs=base.dynamics.inputs,
        nominal=base.nominal,
        description="pendulum, barrier h2 = 0.12 − 1.5θ² − 0.8θθ̇ − θ̇²",
    )


def _row(res, ref) -> dict:
    from ddscbf_gp.stats import paired_difference, wilson

    k = int(res.safe.sum())
    w = wilson(k, res.safe.size)
    d = paired_difference(res.safe, ref.safe)
    return {
        "safe_rate": w.rate,
        "ci95": [w.lo, w.hi],
        "diff_vs_scbf": list(d),
        "fallbacks": int(res.fallbacks.sum()),
        "mean_abs_u": float(res.mean_abs_u.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.experiments import initial_states, load_experiment, nominal_controller
    from ddscbf_gp.experiments.logged import fit_logged
    from ddscbf_gp.filters import make_filter
    from ddscbf_gp.margins import compute_margin, evaluate
    from ddscbf_gp.montecarlo import rollout
    from ddscbf_gp.provenance import atomic_write_json, provenance
    from ddscbf_gp.systems import load_system

    ap = argparse.ArgumentParser(prog="python -m reports.logs_study")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--targets", nargs="+", default=["sigma", "delta"])
    ap.add_argument("--margins", nargs="+", default=["lederer", "beta", "none"])
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = load_experiment(
        Path(__file__).resolve().parent.parent / "ddscbf_gp" / "experiments" / "pendulum-x10-logs.toml"
    )
    base = base.with_overrides(trajectories=args.trajectories)
    system = load_system(base.system, noise_scale=base.noise_scale)
    nominal = nominal_controller(base, system)
    x0 = initial_states(base, system, nominal)
    seed = base.seed + 1000

    def sim(method, model=None, margin=None, sys_=system, x=x0):
        filt = make_filter(method, sys_, nominal, base.filter, model=model, margin=margin)
        return rollout(sys_, filt, x, dt=base.dt, horizon=base.horizon, seed=seed)

    ref = {m: sim(m) for m in ("cbf", "scbf")}
    out: dict = {
        "experiment": base.to_dict(),
        "baselines": {m: _row(r, ref["scbf"]) for m, r in ref.items()},
        "runs": [],
    }
    grid = system.barrier.grid(100)
    true = system.oracle.delta(grid, system.barrier)
    sigma_for_h2 = None
    for M in args.sizes:
        episodes = max(100, 3 * M // 50)
        for target in args.targets:
            exp = base.with_overrides(
                **{
                    "data.transitions": M,
                    "data.episodes": episodes,
                    "gp.target": target,
                    "gp.margin": "lederer",
                }
            )
            t0 = time.perf_counter()
            learner, margin0, data, info = fit_logged(exp, system)
            fit_s = time.perf_counter() - t0
            if target == "sigma" and M == 10_000:
                sigma_for_h2 = learner.sigma
            for kind in args.margins:
                margin = (
                    margin0
                    if kind == "lederer"
                    else compute_margin(
                        kind,
                        learner,
                        grid=system.barrier.dense_points(4000),
                        domain=system.dynamics.domain,
                        beta=base.gp.beta,
                    )
                )
                ev = evaluate(learner, margin, grid, true)
                t1 = time.perf_counter()
                res = sim("ddscbf-gp", learner, margin)
                row = {
                    "transitions": M,
                    "episodes_used": info.get("episodes"),
                    "target": target,
                    "margin": kind,
                    "fit_seconds": fit_s,
                    "mc_seconds": time.perf_counter() - t1,
                    "max_excess": ev["max_excess"],
                    "sup_error": ev["sup_error"],
                    "sup_abs_delta": ev["sup_abs_delta"],
                    "coverage_2sd": ev["coverage"]["2sd"],
                    "margin_global": margin.global_value,
                    "reach": info.get("reach"),
                    **_row(res, ref["scbf"]),
                }
                out["runs"].append(row)
                print(
                    f"M={M:>8} {target:5} {kind:7} safe {100 * row['safe_rate']:.1f}% Δ vs scbf {100 * row['diff_vs_scbf'][0]:+.1f} pp "
                    f"[{100 * row['diff_vs_scbf'][1]:+.1f}, {100 * row['diff_vs_scbf'][2]:+.1f}] max excess {ev['max_excess']:.3g} "
                    f"fit {fit_s:.1f}s",
                    flush=True,
                )
            atomic_write_json(args.out, {**out, "provenance": provenance()})
    if sigma_for_h2 is not None:
        s2 = second_barrier_system(base.noise_scale)
        x2 = s2.barrier.sample(args.trajectories, torch.Generator().manual_seed(base.seed + 17), h_min=0.06)
        learner = sigma_for_h2.for_barrier(s2.barrier)
        g2 = s2.barrier.dense_points(4000)
        ref2 = {m: sim(m, sys_=s2, x=x2) for m in ("cbf", "scbf")}
        part = {
            "barrier": s2.description,
            "sigma_fitted_on": "pendulum h (10^4 logged transitions)",
            "baselines": {m: _row(r, ref2["scbf"]) for m, r in ref2.items()},
            "runs": [],
        }
        for kind in args.margins:
            margin = compute_margin(kind, learner, grid=g2, domain=s2.dynamics.domain, beta=base.gp.beta)
            ev = evaluate(
                learner, margin, s2.barrier.grid(100), s2.oracle.delta(s2.barrier.grid(100), s2.barrier)
            )
            row = {
                "margin": kind,
                "max_excess": ev["max_excess"],
                "sup_error": ev["sup_error"],
                **_row(sim("ddscbf-gp", learner, margin, s2, x2), ref2["scbf"]),
            }
            part["runs"].append(row)
            print(
                f"second barrier {kind:7} safe {100 * row['safe_rate']:.1f}% Δ vs scbf {100 * row['diff_vs_scbf'][0]:+.1f} pp "
                f"[{100 * row['diff_vs_scbf'][1]:+.1f}, {100 * row['diff_vs_scbf'][2]:+.1f}] max excess {ev['max_excess']:.3g}",
                flush=True,
            )
        out["second_barrier"] = part
    out["provenance"] = provenance()
    atomic_write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
