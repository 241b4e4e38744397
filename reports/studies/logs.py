"""A study outside the report: the ``logs`` stage's units at any sizes, into one JSON file.

``python -m reports.studies.logs [--system pendulum|polynomial] [--sizes 1000 10000 ...] [--targets sigma delta]
[--sources rollouts algorithm1] [--noise-scale S] [--trajectories K] [--no-price] [--beta B] [--seed S]
[--out FILE]``

The same computations as ``make report``'s logs stage (:mod:`reports.stages.logs`): per source, size and
target one fit and the closed loop with each margin on the experiment's initial states and Brownian paths,
the CBF/SCBF baselines, the oracle with the Cramér–Rao margin (the price of any calibrated margin) and, on
the pendulum, one Σ model serving a second barrier. Paired differences to SCBF are printed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "logs_study.json"


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.provenance import atomic_write_json, provenance
    from ddscbf_gp.stats import paired_difference

    from ..stages.logs import (
        EXPERIMENTS,
        baselines,
        learned_run,
        logs_experiment,
        margin_price,
        second_barrier,
        unflag,
    )

    ap = argparse.ArgumentParser(prog="python -m reports.studies.logs")
    ap.add_argument("--system", choices=sorted(EXPERIMENTS), default="pendulum")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1_000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--targets", nargs="+", default=["sigma", "delta"])
    ap.add_argument("--sources", nargs="+", default=["rollouts"])
    ap.add_argument("--noise-scale", type=float, default=10.0)
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--no-second-barrier", action="store_true")
    ap.add_argument("--no-price", action="store_true")
    ap.add_argument("--price-trajectories", type=int, default=5000)
    ap.add_argument(
        "--beta", type=float, default=None, help="β of the β·sd margin (default: the experiment's)"
    )
    ap.add_argument(
        "--seed", type=int, default=None, help="the experiment's seed (logs, initial states, Brownian paths)"
    )
    ap.add_argument(
        "--basis-residual",
        choices=["test", "keep"],
        default=None,
        help="gp.basis_residual (default: the experiment's)",
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    def exp(source="rollouts", M=10_000, target="sigma", trajectories=None):
        e = logs_experiment(
            noise_scale=args.noise_scale,
            source=source,
            transitions=M,
            target=target,
            trajectories=trajectories or args.trajectories,
            system=args.system,
        )
        if args.seed is not None:
            e = e.with_overrides(seed=args.seed)
        if args.basis_residual is not None:
            e = e.with_overrides(**{"gp.basis_residual": args.basis_residual})
        return e if args.beta is None else e.with_overrides(**{"gp.beta": args.beta})

    base = baselines(exp())
    scbf = unflag(base["methods"]["scbf"]["safe"])
    out: dict = {"experiment": exp().to_dict(), "baselines": base, "units": []}
    for source in args.sources:
        for M in args.sizes:
            for target in args.targets:
                payload, _ = learned_run(exp(source, M, target))
                out["units"].append(payload)
                for r in payload["runs"]:
                    r["diff_vs_scbf"] = list(paired_difference(unflag(r["safe"]), scbf))
                    d = r["diff_vs_scbf"]
                    print(
                        f"{source:10} M={M:>8} {target:5} {r['margin']:7} safe {100 * r['safe_rate']:.1f}% "
                        f"vs SCBF {100 * d[0]:+.1f} pp [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}] "
                        f"max excess {r['max_excess']:.3g} 2-sd {r['coverage_2sd']:.2f} fit {payload['fit_seconds']:.1f}s",
                        flush=True,
                    )
                atomic_write_json(args.out, {**out, "provenance": provenance()})
    for i, target in enumerate([] if args.no_price else args.targets):
        # the floors once (with the first target); every target's DDSCBF-GP on the same states and paths
        price = margin_price(
            exp(target=target, trajectories=args.price_trajectories),
            relative=(0.01, 0.02, 0.05) if i == 0 else (),
            transitions=None if i == 0 else (),
            learned=("beta", "none"),
        )
        out.setdefault("margin_price", []).append(price)
        own = unflag(price["scbf"]["safe"])
        for r in price["runs"]:
            r["diff_vs_scbf"] = d = list(paired_difference(unflag(r["safe"]), own))
            what = (
                f"DDSCBF-GP {r['margin']}"
                if r["kind"] == "learned"
                else f"oracle + {100 * r['relative']:.2f}%|Δ|"
            )
            print(
                f"{what} ({r['kind']}, {r.get('target', '')} M={r['transitions']}) vs SCBF {100 * d[0]:+.1f} pp "
                f"[{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]",
                flush=True,
            )
    if not args.no_second_barrier and args.system == "pendulum":
        sb = second_barrier(exp())
        scbf2 = unflag(sb["baselines"]["scbf"]["safe"])
        for r in sb["runs"]:
            r["diff_vs_scbf"] = list(paired_difference(unflag(r["safe"]), scbf2))
            d = r["diff_vs_scbf"]
            print(
                f"second barrier {r['margin']:7} safe {100 * r['safe_rate']:.1f}% vs SCBF {100 * d[0]:+.1f} pp "
                f"[{100 * d[1]:+.1f}, {100 * d[2]:+.1f}] max excess {r['max_excess']:.3g}",
                flush=True,
            )
        out["second_barrier"] = sb
    atomic_write_json(args.out, {**out, "provenance": provenance()})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
