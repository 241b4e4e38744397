"""Bench stage: the drift error (``gp.drift = "learn"``) on ``pendulum-mismatch`` — its fit beside the Δ and Σ
fits on the same data, and the filter's per-state cost with and without the drift term.

Data are produced untimed (Algorithm 1: ``drift_points`` × ``drift_draws``; a rollout log of ``drift_log_M``
transitions); the timed fits are what a user pays after collecting: the keep/drop test, one GP per learned row
and its margin (``drift``), against the Δ-mode GP with its margin on the same dataset and the Σ-mode cells + GPs
on the same log. Per-state cost: ``make_filter("ddscbf-gp", …)`` at a batch of B states (the Monte-Carlo path)
and ``Shield`` at B = 1, each with and without the learned drift, in one run.
"""

from __future__ import annotations

import torch


def bench_drift(sz, timed) -> dict:
    from ddscbf_gp import Learned, Shield
    from ddscbf_gp.data import CollectConfig, RolloutConfig, collect, collect_rollouts
    from ddscbf_gp.data.cells import drift_cells, sigma_cells
    from ddscbf_gp.filters import FilterConfig, make_filter
    from ddscbf_gp.learned import system_fingerprint
    from ddscbf_gp.learners import fit_gp
    from ddscbf_gp.learners.sigma import fit_sigma
    from ddscbf_gp.margins import compute_margin
    from ddscbf_gp.margins.drift import fit_drift_with_margins
    from ddscbf_gp.systems import load_system

    system = load_system("pendulum-mismatch")
    grid = system.margin_grid()
    ds = collect(system, CollectConfig(points=sz.drift_points, draws=sz.drift_draws, seed=0))
    out: dict = {"system": system.name, "points": ds.N, "draws": ds.draws, "log_transitions": sz.drift_log_M}

    def fit_drift():
        return fit_drift_with_margins(ds, system, structure=(1,), restarts=sz.drift_restarts)

    def fit_delta():
        y, se = ds.centred_estimate()
        gp = fit_gp(ds.points, y, se, restarts=sz.drift_restarts, seed=0)
        return gp, compute_margin(
            "lederer", gp, X=ds.points, y=y, se=se, grid=grid, domain=system.dynamics.domain
        )

    t_drift, drift = timed(fit_drift, repeats=sz.drift_repeats, warmup=0)
    t_delta, (gp, margin) = timed(fit_delta, repeats=sz.drift_repeats, warmup=0)
    out["algorithm1"] = {
        "drift_fit": t_drift,
        "delta_fit": t_delta,
        "drift_over_delta": t_drift["median"] / t_delta["median"],
    }
    log = collect_rollouts(
        system,
        RolloutConfig(
            episodes=max(50, 3 * sz.drift_log_M // 50),
            episode_horizon=2.0,
            exploration=1.0,
            seed=0,
            transitions=sz.drift_log_M,
        ),
    )

    def fit_drift_log():
        return fit_drift_with_margins(
            drift_cells(log, system, cells_per_dim=sz.sigma_cells_per_dim),
            system,
            structure=(1,),
            restarts=sz.drift_restarts,
        )

    def fit_sigma_log():
        cells = sigma_cells(log, system, cells_per_dim=sz.sigma_cells_per_dim)
        return fit_sigma(cells, system_spec=system.spec(), restarts=sz.drift_restarts, seed=0)

    t_dl, _ = timed(fit_drift_log, repeats=1, warmup=0)
    t_sl, _ = timed(fit_sigma_log, repeats=1, warmup=0)
    out["log"] = {"drift_fit": t_dl, "sigma_fit": t_sl, "drift_over_sigma": t_dl["median"] / t_sl["median"]}

    gen = torch.Generator().manual_seed(52)
    B = sz.latency_batch
    xb = system.barrier.sample(B, gen)
    per_state = {}
    for key, d in (("without_drift", None), ("with_drift", drift)):
        filt = make_filter(
            "ddscbf-gp", system, system.nominal, FilterConfig(qp="exact"), model=gp, margin=margin, drift=d
        )

        def batch(filt=filt):
            for _ in range(sz.latency_batch_calls):
                filt(xb)

        t, _ = timed(batch, repeats=sz.repeats, warmup=sz.warmup)
        per_state[f"{key}_b{B}_us_per_state"] = t["median"] / (sz.latency_batch_calls * B) * 1e6
        per_state[f"{key}_b{B}_timing"] = t
        learned = Learned(
            model=gp,
            margin=margin,
            fingerprint=system_fingerprint(system),
            learner="gp",
            config={},
            data={},
            versions={},
            drift=d,
        )
        shield = Shield(system, learned)
        xs = list(xb[: sz.drift_shield_states].numpy())
        us = list(system.dynamics.inputs.clip(system.nominal(xb[: sz.drift_shield_states])).numpy())

        def loop(shield=shield, xs=xs, us=us):
            for xi, ui in zip(xs, us, strict=True):
                shield(xi, ui)

        t1, _ = timed(loop, repeats=sz.repeats, warmup=sz.warmup)
        per_state[f"{key}_shield_b1_us"] = t1["median"] / len(xs) * 1e6
        per_state[f"{key}_shield_b1_timing"] = t1
    per_state["drift_cost_ratio_batched"] = (
        per_state[f"with_drift_b{B}_us_per_state"] / per_state[f"without_drift_b{B}_us_per_state"]
    )
    per_state["drift_cost_ratio_shield_b1"] = (
        per_state["with_drift_shield_b1_us"] / per_state["without_drift_shield_b1_us"]
    )
    out["filter"] = per_state
    out["learned_rows"] = drift.learned
    out["fit_repeats_note"] = (
        f"fits timed {sz.drift_repeats}× (Algorithm 1) and once (log): seconds each, like the Σ-mode fits"
    )
    out["how"] = (
        "fits: median wall time (one thread) of the drift learner (test + GP per learned row + lederer margin) and "
        "of the Δ-mode GP + lederer margin on the same Algorithm-1 dataset, and of drift cells + fit against Σ "
        "cells + fit on the same log; filter: the DDSCBF-GP filter with the same Δ model with and without the "
        "learned drift, batched and through the Shield at B = 1 (the Shield's generic path when a drift is present)"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    """Only this stage: ``python -m reports.bench.drift [--quick] [--out FILE]``."""
    import argparse
    from pathlib import Path

    from ddscbf_gp.provenance import atomic_write_json, provenance
    from reports.bench import Sizes, machine_info, timed

    ap = argparse.ArgumentParser(prog="python -m reports.bench.drift")
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "out" / "bench_drift.json"
    )
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sz = Sizes.quick() if args.quick else Sizes.full()
    res = {"drift": bench_drift(sz, timed), "machine": machine_info(), "provenance": provenance()}
    atomic_write_json(args.out, res)
    d = res["drift"]
    a, lg, f = d["algorithm1"], d["log"], d["filter"]
    print(
        f"Algorithm 1 ({d['points']}×{d['draws']}): drift fit {a['drift_fit']['median']:.2f} s, Δ fit "
        f"{a['delta_fit']['median']:.2f} s; log ({d['log_transitions']} transitions): drift {lg['drift_fit']['median']:.2f} s, "
        f"Σ {lg['sigma_fit']['median']:.2f} s; filter per state ×{f['drift_cost_ratio_batched']:.2f} batched, "
        f"Shield B=1 {f['without_drift_shield_b1_us']:.1f} → {f['with_drift_shield_b1_us']:.1f} µs; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
