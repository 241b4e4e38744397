"""Bench stage of the ``band`` margin: its construction time (Δ-mode with and without the Laplace
hyper-parameters, Σ-mode over its learned entries) and the filter's per-state margin cost with the lookup table
against the posterior-SD margin (``lederer``: offset + √β·s(x)), at B = 1 000 and through ``Shield``.

Sizes: at most ``BAND_MAX_NODES`` (4 000) grid nodes and ``BAND_DRAWS`` (1 999) draws in the full run; the quick
run (the bench test) uses 300 nodes and 199 draws.
"""

from __future__ import annotations

import time

import torch


def bench_band(sz, system, gp, timed) -> dict:
    """The band stage: ``system`` (the pendulum), ``gp`` its fitted exact GP (Δ-mode), ``timed`` the bench's timer."""
    from ddscbf_gp import LearnedDelta, Shield
    from ddscbf_gp.learned import system_fingerprint
    from ddscbf_gp.margins import compute_margin
    from ddscbf_gp.margins.band import BAND_DRAWS, BAND_HYPER_SAMPLES, BAND_MAX_NODES, band_margin

    quick = sz.name != "full"
    nodes, draws = (300, 199) if quick else (BAND_MAX_NODES, BAND_DRAWS)
    grid = system.margin_grid(seed=0)
    dom = system.dynamics.domain
    out: dict = {
        "system": system.name,
        "max_nodes": nodes,
        "draws": draws,
        "hyper_samples": BAND_HYPER_SAMPLES,
    }

    def build(model, hyper):
        return band_margin(
            model, grid=grid, domain=dom, delta=0.05, draws=draws, max_nodes=nodes, hyper=hyper
        )

    construct: dict = {}
    margins: dict = {}
    for hyper in ("none", "laplace"):
        st, m = timed(lambda hyper=hyper: build(gp, hyper), repeats=1, warmup=0)
        construct[f"delta_{hyper}"] = {**st, "grid_nodes": m.breakdown["grid_nodes"], "c": m.breakdown["c"]}
        margins[hyper] = m
    # Σ-mode: one Σ model from a rollout log (not timed), then the band over its learned entries
    from ddscbf_gp.data import RolloutConfig, collect_rollouts
    from ddscbf_gp.data.cells import sigma_cells
    from ddscbf_gp.learners.sigma import fit_sigma

    M = 2_000 if quick else 10_000
    log = collect_rollouts(
        system,
        RolloutConfig(
            episodes=max(50, 3 * M // 50), episode_horizon=2.0, exploration=1.0, seed=0, transitions=M
        ),
    )
    sm = fit_sigma(sigma_cells(log, system, cells_per_dim=24), system_spec=system.spec(), restarts=1, seed=0)
    learner = sm.for_barrier(system.barrier)
    st, ms = timed(lambda: build(learner, "none"), repeats=1, warmup=0)
    construct["sigma_none"] = {
        **st,
        "grid_nodes": ms.breakdown["grid_nodes"],
        "learned_entries": len(sm.learned),
        "c": ms.breakdown["c"],
    }
    t0 = time.perf_counter()
    again = build(learner, "none")  # a second barrier's band: the cached draws
    construct["sigma_reuse_seconds"] = time.perf_counter() - t0
    construct["sigma_reuse_draws_reused"] = again.breakdown["draws_reused"]
    out["construct_seconds"] = construct
    out["target_seconds"] = 10.0

    # per-state margin cost at B = 1 000: table lookup vs the posterior SD (one GP variance per state)
    B = 1_000
    xq = system.barrier.sample(B, torch.Generator().manual_seed(11))
    led = compute_margin("lederer", gp, grid=grid, domain=dom)
    band = margins["laplace"]
    reps = max(3, sz.repeats)
    t_band, _ = timed(lambda: band.pointwise(xq), repeats=reps, warmup=2)
    t_sd, _ = timed(lambda: led.pointwise(xq), repeats=reps, warmup=2)
    t_mean, _ = timed(lambda: gp.mean(xq).detach(), repeats=reps, warmup=2)
    out["margin_per_state_us"] = {
        "band_table": 1e6 * t_band["median"] / B,
        "posterior_sd": 1e6 * t_sd["median"] / B,
        "posterior_mean_only": 1e6 * t_mean["median"] / B,
        "B": B,
    }
    # through Shield: B = 1 000 per state and B = 1 per call, band vs lederer
    fp = system_fingerprint(system)
    shield_us: dict = {}
    for name, m in (("band", band), ("lederer", led)):
        lrn = LearnedDelta(model=gp, margin=m, fingerprint=fp, learner="gp", config={}, data={}, versions={})
        sh = Shield(system, lrn)
        u = torch.zeros(B, system.p, dtype=torch.float64)
        tb, _ = timed(lambda sh=sh, u=u: sh.filter(xq, u), repeats=reps, warmup=2)
        x1, u1 = xq[0].numpy(), u[0].numpy()
        t1, _ = timed(
            lambda sh=sh, x1=x1, u1=u1: [sh.filter(x1, u1) for _ in range(200)], repeats=reps, warmup=1
        )
        shield_us[name] = {"B1000_per_state": 1e6 * tb["median"] / B, "B1_per_call": 1e6 * t1["median"] / 200}
    out["shield_us"] = shield_us
    out["note"] = (
        "construction: one timed build each (ML-II plug-in, Laplace mixture, Σ-mode plug-in over the learned "
        "entries; the reuse line is a second barrier on the same Σ model); per-state: medians at B = 1 000"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    """Only this stage: ``python -m reports.bench.band [--quick] [--out FILE]``."""
    import argparse
    from pathlib import Path

    from ddscbf_gp.data import CollectConfig, collect
    from ddscbf_gp.learners import fit_gp
    from ddscbf_gp.provenance import atomic_write_json, provenance
    from reports.bench import Sizes, _pendulum, machine_info, timed

    ap = argparse.ArgumentParser(prog="python -m reports.bench.band")
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "out" / "bench_band.json"
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sz = Sizes.quick() if args.quick else Sizes.full()
    system = _pendulum()
    ds = collect(system, CollectConfig(points=sz.collect_points, draws=sz.collect_draws, seed=0))
    gp = fit_gp(ds.points, *ds.estimate(), seed=0)
    res = {"band": bench_band(sz, system, gp, timed), "machine": machine_info(), "provenance": provenance()}
    atomic_write_json(args.out, res)
    b = res["band"]
    for k, v in b["construct_seconds"].items():
        print(
            k,
            v
            if not isinstance(v, dict)
            else f"{v['median']:.2f} s ({v.get('grid_nodes')} nodes, c {v.get('c')})",
        )
    print("margin per state (µs):", b["margin_per_state_us"])
    print("Shield (µs):", b["shield_us"], "; wrote", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
