"""``make bench``: timings of the hot paths, each against its target, written to ``reports/out/bench.json``.

Stages:

1. ``collect`` — Algorithm 1 on the pendulum, N = 200 points × n = 50 000 draws, float64, against a bare
   baseline in the same run: the same number of ``torch.randn`` normals, in the same blocks, and one
   evaluation of h per draw (``h(x + √dt·ξ)``, summed per point) — nothing else.
2. ``gp`` — ``fit_gp`` wall time for N ∈ {200, 1 000, 5 000, 20 000} (exact up to the sparse threshold 2 000,
   sparse above) and ``predict`` (mean + SD) of 1 000 points at N = 200; for N ∈ {200, 1 000} the exact fit with
   the old optimiser (Adam, 200 fixed steps) beside the default L-BFGS on the same data, with both fits' exact
   marginal likelihood (``gp.optimizers.{adam,lbfgs}.{fit_seconds,fit_mll}``).
3. ``qp`` — µs per state of the batched ``exact`` solver, the PIQP update+solve loop and the cvxpy reference,
   all on the same filter QPs (the pendulum DDSCBF-GP constraint at states of C).
4. ``closed_loop`` — K = 1 000 trajectories × 1 000 steps (dt 0.01, 10 s) of the pendulum under the DDSCBF-GP
   filter (pointwise Lederer margin, ``exact`` QP), against the same loop with a per-state PIQP / cvxpy QP
   (timed on the first steps and scaled per step).
5. ``scaling`` — closed-loop time against K (pendulum, DDSCBF-GP) and against the state dimension
   (``benchmark_nd``, CBF filter), with log-log growth exponents.
6. ``latency`` — the control-loop API ``Shield(x, u_nom)`` on the pendulum: µs per call for one state
   (B = 1, numpy ``(n,)`` in, the single-state float path) and µs per state at B = 1 000, for the CBF and
   DDSCBF-GP (pointwise Lederer margin, ``exact`` QP), against the batched filter of the experiments
   (``make_filter(...)(x)``) called per state at B = 1 and at B = 1 000 in the same run; the largest
   difference between the B = 1 and the batched outputs is recorded.

Every figure is the median over ``repeats`` timed calls after ``warmup`` untimed ones (both recorded next to
it); every ratio is formed from figures measured in this run. Speed claims live here, never in tests.

CLI: ``python -m reports.bench [--quick] [--out PATH] [--threads T]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import platform
import statistics
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "bench.json"
TOP_LEVEL_KEYS = (
    "collect",
    "gp",
    "qp",
    "closed_loop",
    "scaling",
    "latency",
    "sigma",
    "band",
    "drift",
    "sweep",
    "multi_constraint",
    "budget",
    "machine",
    "targets",
    "provenance",
)


# --------------------------------------------------------------------------------------------------
# Sizes
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Sizes:
    """Every size and repeat count of one bench run (``full`` = the target sizes, ``quick`` = for the test)."""

    name: str
    repeats: int = 5
    warmup: int = 1
    # 1. collect
    collect_points: int = 200
    collect_draws: int = 50_000
    # 2. GP
    fit_N: tuple[int, ...] = (200, 1_000, 5_000, 20_000)
    fit_draws_small: int = 50_000  # draws per point for N = fit_N[0] (the collect stage's dataset)
    fit_draws_large: int = 2_000  # draws per point for the larger N (only the fit is timed)
    fit_single_repeat_from: int = 5_000  # N at and above which one timed fit is accepted (say so in the JSON)
    sparse_threshold: int = 2_000
    fit_options: dict = field(default_factory=dict)  # extra fit_gp keyword arguments (quick mode only)
    compare_N: tuple[int, ...] = (
        200,
        1_000,
    )  # exact fits timed with both optimisers (old Adam vs new L-BFGS)
    compare_single_repeat_from: int = 1_000  # N at and above which one timed Adam fit is accepted
    predict_points: int = 1_000
    predict_repeats: int = 200
    margin_grid: int = 4_000
    # 3. QP
    qp_states: int = 1_000
    qp_cvxpy_states: int = 200
    qp_exact_repeats: int = 50
    qp_exact_large_states: int = 10_000
    # 4. closed loop
    cl_trajectories: int = 1_000
    cl_steps: int = 1_000
    cl_dt: float = 0.01
    cl_piqp_steps: int = 20
    cl_cvxpy_steps: int = 2
    # 5. scaling
    scale_K: tuple[int, ...] = (100, 1_000, 10_000)
    scale_dims: tuple[int, ...] = (2, 4, 8)
    scale_dim_K: int = 1_000
    scale_steps: int = 200
    # 6. latency
    latency_states: int = 2_000  # distinct states cycled through by the B = 1 loops
    latency_old_states: int = 500  # the old per-state dispatch is slower: fewer states per timed call
    latency_batch: int = 1_000
    latency_batch_calls: int = (
        20  # batched calls per timed repeat (one 1 000-state call is ~1 ms: too short alone)
    )
    # 7. Σ-mode from trajectory logs (reports/bench/sigma.py)
    sigma_M: tuple[int, ...] = (100_000, 1_000_000)
    sigma_cells_per_dim: int = 24
    sigma_restarts: int = 2
    # the drift error on pendulum-mismatch (reports/bench/drift.py)
    drift_points: int = 200
    drift_draws: int = 50_000
    drift_log_M: int = 100_000
    drift_restarts: int = 2
    drift_repeats: int = 3
    drift_shield_states: int = 500
    # 8. sweeps on Dask
    sweep_points: int = 8
    sweep_trajectories: int = 500
    sweep_workers: tuple[int, ...] = (1, 2)
    # 9. several constraints (bench_multi_constraint)
    mc_trajectories: int = 1_000
    mc_steps: int = 20
    # 10. the report's budget (reports/bench/budget.py)
    budget_report_size: str | None = "full"  # a fresh report build of this size (None: none)
    budget_experiment: str = "pendulum"
    budget_checks: tuple[str, ...] = (
        "gp_coverage",
        "sup_error_vs_sigma",
        "prob_bound_strict",
        "prob_bound_finite",
    )
    budget_verify_size: str = "quick"  # the report size whose verify units are timed (quick: --quick checks)
    budget_hessian_states: int = 1_000
    budget_hessian_points: int = 200
    budget_hessian_repeats: int = 20
    # obstacles CBF rollouts of the live-row, enum and malloc entries
    budget_rollout_trajectories: int = 1_000
    budget_rollout_horizon: float | None = None  # None: the experiment's
    # a user's run from logs (benchmark4d and a 3-state system); max_cells None: the experiments' default
    budget_logs_transitions: int = 100_000
    budget_logs_trajectories: int = 1_000
    budget_logs_max_cells: int | None = None

    @classmethod
    def full(cls) -> Sizes:
        return cls(name="full")

    @classmethod
    def quick(cls) -> Sizes:
        return cls(
            name="quick",
            collect_points=40,
            collect_draws=2_000,
            fit_N=(40, 80, 160, 320),
            fit_draws_small=2_000,
            fit_draws_large=200,
            fit_single_repeat_from=160,
            sparse_threshold=100,
            compare_N=(40, 80),
            compare_single_repeat_from=80,
            fit_options={"restarts": 1, "iters": 15, "inducing": 32, "batch_size": 64},
            predict_repeats=20,
            margin_grid=400,
            qp_states=200,
            qp_cvxpy_states=20,
            qp_exact_repeats=10,
            qp_exact_large_states=2_000,
            cl_trajectories=100,
            cl_steps=40,
            cl_piqp_steps=4,
            cl_cvxpy_steps=1,
            scale_K=(20, 50, 100),
            scale_dim_K=50,
            scale_steps=10,
            latency_states=200,
            latency_old_states=50,
            latency_batch=200,
            latency_batch_calls=3,
            sigma_M=(2_000, 5_000),
            sigma_cells_per_dim=8,
            sigma_restarts=1,
            drift_points=40,
            drift_draws=2_000,
            drift_log_M=5_000,
            drift_restarts=1,
            drift_repeats=1,
            drift_shield_states=50,
            sweep_points=4,
            sweep_trajectories=20,
            mc_trajectories=40,
            mc_steps=2,
            budget_report_size=None,
            budget_checks=("estimator_bias", "estimator_l1"),
            budget_hessian_states=100,
            budget_hessian_points=40,
            budget_hessian_repeats=5,
            budget_rollout_trajectories=20,
            budget_rollout_horizon=1.0,
            budget_logs_transitions=3_000,
            budget_logs_trajectories=20,
            budget_logs_max_cells=100,
        )


# --------------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------------


def timed(fn: Callable[[], object], *, repeats: int, warmup: int) -> tuple[dict, object]:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` untimed ones; returns (stats, last result).

    One full garbage collection before the repeats, not one per repeat (that cost up to 0.3 s each in a bench
    process holding every earlier stage's objects, more than many timed calls); the collector stays on during
    the repeats, so code that allocates (a Python loop over states) pays its own collections."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    gc.collect()
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    stats = {
        "median": statistics.median(times),
        "min": min(times),
        "max": max(times),
        "repeats": repeats,
        "warmup": warmup,
        "all": times,
    }
    return stats, out


# --------------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------------


def _pendulum():
    from ddscbf_gp.systems import load_system

    return load_system("pendulum")


def bench_collect(sz: Sizes, system) -> tuple[dict, object]:
    """Stage 1: ``collect`` against randn + one h per draw, in the same blocks."""
    from ddscbf_gp.data import CollectConfig, collect
    from ddscbf_gp.sde import make_generator

    cfg = CollectConfig(points=sz.collect_points, draws=sz.collect_draws, seed=0)
    collect_stats, ds = timed(lambda: collect(system, cfg), repeats=sz.repeats, warmup=sz.warmup)

    # The baseline draws exactly N·m·d normals in blocks of the same shape as collect's memory budget gives
    # (data.collect: bytes per (point, draw) = 8·(d + 4n + 8)), and evaluates h once per draw.
    x = ds.points
    N, n, d, m = x.shape[0], system.n, system.d, cfg.draws
    budget = int(cfg.memory_mb * 2**20)
    per_draw = 8 * (d + 4 * n + 8)
    draw_block = max(2, min(m, budget // per_draw))
    point_block = max(1, min(N, budget // (per_draw * draw_block)))
    h, sdt = system.barrier.value, math.sqrt(cfg.dt)
    if d != 1 and d != n:
        raise ValueError(
            f"baseline: needs d == 1 or d == n to broadcast the noise onto the state, got d={d}, n={n}"
        )

    def baseline():
        gen = make_generator(cfg.seed)
        acc = torch.zeros(N, dtype=x.dtype)
        for i in range(0, N, point_block):
            xs = x[i : i + point_block]
            for j in range(0, m, draw_block):
                xi = torch.randn((xs.shape[0], min(draw_block, m - j), d), generator=gen, dtype=x.dtype)
                acc[i : i + point_block] += h(xs.unsqueeze(1) + sdt * xi).sum(1)
        return acc

    base_stats, _ = timed(baseline, repeats=sz.repeats, warmup=sz.warmup)
    out = {
        "seconds": collect_stats["median"],
        "baseline_seconds": base_stats["median"],
        "ratio": collect_stats["median"] / base_stats["median"],
        "points": N,
        "draws": m,
        "total_draws": N * m,
        "dtype": str(x.dtype),
        "system": system.name,
        "ns_per_draw": collect_stats["median"] / (N * m) * 1e9,
        "blocks": {"point_block": point_block, "draw_block": draw_block, "memory_mb": cfg.memory_mb},
        "baseline": "per block: torch.randn((points, draws, d)) and h(x + sqrt(dt)*xi) summed over the draws; "
        "the same number of normals, the same block shapes and generator type as collect, nothing else",
        "timing": {"collect": collect_stats, "baseline": base_stats},
    }
    return out, ds


def bench_gp(sz: Sizes, system, ds) -> tuple[dict, object]:
    """Stage 2: fit times over N, predict time at the smallest N. Returns (figures, the smallest-N model)."""
    from ddscbf_gp.data import CollectConfig, collect
    from ddscbf_gp.errors import FitWarning
    from ddscbf_gp.learners.gp import fit_gp

    opts = dict(sz.fit_options)
    fit, details, mll = {}, {}, {}
    model_small = None
    caught_fit_warnings: list[str] = []
    for N in sz.fit_N:
        if N == sz.fit_N[0] and ds.N == N and ds.draws == sz.fit_draws_small:
            data = ds
        else:
            draws = sz.fit_draws_small if N == sz.fit_N[0] else sz.fit_draws_large
            data = collect(system, CollectConfig(points=N, draws=draws, seed=1))
        X = data.points
        y, se = data.estimate()
        sparse = N > sz.sparse_threshold
        reps = 1 if N >= sz.fit_single_repeat_from else sz.repeats
        if N == sz.fit_N[0]:
            warm = sz.warmup  # warms the exact path (the larger exact fits share it)
        elif sparse and not any(int(n) > sz.sparse_threshold for n in fit):
            warm = 0
            w = min(N, 400)  # a tiny sparse fit warms the sparse code path
            fit_gp(X[:w], y[:w], se[:w], sparse=True, iters=5, restarts=1, inducing=16, batch_size=32)
        else:
            warm = 0
        with warnings.catch_warnings(record=True) as wlog:
            warnings.simplefilter("always", FitWarning)
            stats, model = timed(
                lambda X=X, y=y, se=se: fit_gp(X, y, se, sparse_threshold=sz.sparse_threshold, **opts),
                repeats=reps,
                warmup=warm,
            )
        caught_fit_warnings += [f"N={N}: {w.message}" for w in wlog if issubclass(w.category, FitWarning)]
        fit[str(N)] = stats["median"]
        if not model.is_sparse:
            mll[str(N)] = -model.fit_info["best_neg_mll"]
        details[str(N)] = {
            "path": "sparse" if model.is_sparse else "exact",
            "draws_per_point": data.draws,
            "repeats": reps,
            "warmup": warm
            if N == sz.fit_N[0]
            else (
                "none: the exact path was warmed by the first N"
                if not sparse
                else "one tiny sparse fit before the first sparse N (warms the sparse path)"
            ),
            "single_repeat": reps == 1,
            "fit_seconds_reported_by_model": model.fit_seconds,
            "timing": stats,
        }
        if N in sz.compare_N and not sparse:
            details[str(N)]["optimizers"] = _compare_optimizers(
                sz, X, y, se, opts, stats, model, caught_fit_warnings, N
            )
        if N == sz.fit_N[0]:
            model_small = model
    xq = system.barrier.sample(sz.predict_points, torch.Generator().manual_seed(7))
    pstats, pred = timed(lambda: model_small.predict(xq), repeats=sz.predict_repeats, warmup=5)
    if pred.sd is None:
        raise RuntimeError("predict returned no SD")
    comp = {
        opt: {
            "fit_seconds": {
                N: details[N]["optimizers"][opt]["seconds"] for N in details if "optimizers" in details[N]
            },
            "fit_mll": {
                N: details[N]["optimizers"][opt]["mll_per_point"]
                for N in details
                if "optimizers" in details[N]
            },
            "converged": {
                N: details[N]["optimizers"][opt]["converged"] for N in details if "optimizers" in details[N]
            },
        }
        for opt in ("adam", "lbfgs")
    }
    out = {
        "fit_seconds": fit,
        "fit_mll": mll,
        "optimizers": comp,
        "fit_warnings": caught_fit_warnings,
        "predict_ms_1000": pstats["median"] * 1e3,
        "predict": {
            "points": sz.predict_points,
            "N": sz.fit_N[0],
            "outputs": "mean and SD",
            "timing": pstats,
        },
        "fit": details,
        "sparse_threshold": sz.sparse_threshold,
        "fit_options": opts or "fit_gp defaults",
        "notes": [
            f"exact GP for N <= {sz.sparse_threshold}, sparse (variational) above",
            f"N >= {sz.fit_single_repeat_from}: one timed fit (slow); smaller N: median of {sz.repeats} after a warm-up",
            f"N = {sz.fit_N[0]} uses the {sz.fit_draws_small}-draw dataset of the collect stage; larger N are "
            f"collected with {sz.fit_draws_large} draws per point (only the fit is timed)",
            "fit_seconds/fit_mll use fit_gp's default optimiser (lbfgs); 'optimizers' times the old Adam and the new "
            f"L-BFGS exact fit on the same data for N in {list(sz.compare_N)}; fit_mll is the exact log marginal "
            "likelihood per point at the fitted hyper-parameters (normalised units; higher is better), by the same formula for both",
        ],
    }
    return out, model_small


def _compare_optimizers(
    sz: Sizes, X, y, se, opts: dict, lbfgs_stats: dict, lbfgs_model, log: list, N: int
) -> dict:
    """The exact fit at one N with the old optimiser (Adam) beside the default (L-BFGS, timed by the caller)."""
    from ddscbf_gp.errors import FitWarning
    from ddscbf_gp.learners.gp import fit_gp

    reps = 1 if N >= sz.compare_single_repeat_from else sz.repeats
    with warnings.catch_warnings(record=True) as wlog:
        warnings.simplefilter("always", FitWarning)
        stats, model = timed(
            lambda: fit_gp(X, y, se, sparse=False, optimizer="adam", **opts), repeats=reps, warmup=0
        )
    log += [f"N={N} adam: {w.message}" for w in wlog if issubclass(w.category, FitWarning)]
    out = {}
    for opt, st, m in (("adam", stats, model), ("lbfgs", lbfgs_stats, lbfgs_model)):
        fi = m.fit_info
        out[opt] = {
            "seconds": st["median"],
            "mll_per_point": -fi["best_neg_mll"],
            "converged": fi["converged"],
            "iterations": fi["iterations"],
            "total_iterations": fi["total_iterations"],
            "failed_restarts": fi["failed_restarts"],
            "single_repeat": st["repeats"] == 1,
        }
        if opt == "adam":
            out[opt]["timing"] = st
    out["mll_lbfgs_minus_adam"] = out["lbfgs"]["mll_per_point"] - out["adam"]["mll_per_point"]
    out["speedup"] = out["adam"]["seconds"] / out["lbfgs"]["seconds"]
    return out


def _gp_filter(system, model, margin, qp: str):
    from ddscbf_gp.filters import FilterConfig, make_filter

    return make_filter("ddscbf-gp", system, system.nominal, FilterConfig(qp=qp), model=model, margin=margin)


def bench_qp(sz: Sizes, system, model, margin) -> dict:
    """Stage 3: per-state time of exact / PIQP / cvxpy on the same filter QPs."""
    from ddscbf_gp.qp import make_solver

    inputs = system.dynamics.inputs
    filt = _gp_filter(system, model, margin, "exact")
    B = max(sz.qp_states, sz.qp_exact_large_states)
    x = system.barrier.sample(B, torch.Generator().manual_seed(11))
    u_nom = inputs.clip(system.nominal(x))
    a, c = filt.constraints(x)
    solvers = {name: make_solver(name, lo=inputs.low, hi=inputs.high) for name in ("exact", "piqp", "cvxpy")}
    sl, slc = slice(0, sz.qp_states), slice(0, sz.qp_cvxpy_states)

    ex, res_ex = timed(
        lambda: solvers["exact"].solve(u_nom[sl], a[sl], c[sl]), repeats=sz.qp_exact_repeats, warmup=3
    )
    exL, _ = timed(lambda: solvers["exact"].solve(u_nom, a, c), repeats=sz.qp_exact_repeats, warmup=3)
    pq, res_pq = timed(
        lambda: solvers["piqp"].solve(u_nom[sl], a[sl], c[sl]), repeats=sz.repeats, warmup=sz.warmup
    )
    cv, res_cv = timed(
        lambda: solvers["cvxpy"].solve(u_nom[slc], a[slc], c[slc]), repeats=sz.repeats, warmup=sz.warmup
    )
    # The bare PIQP loop (update + solve per state, no torch conversion or validation) for reference.
    ws = solvers["piqp"].workspace(1)
    q, G, hh = res_pq.batch.solver_form()
    raw, _ = timed(lambda: ws.solve_all(q, G, hh), repeats=sz.repeats, warmup=sz.warmup)

    us = {
        "exact": ex["median"] / sz.qp_states * 1e6,
        "piqp": pq["median"] / sz.qp_states * 1e6,
        "cvxpy": cv["median"] / sz.qp_cvxpy_states * 1e6,
    }
    agree = float((res_ex.u - res_pq.u).abs().max())
    agree_cv = float((res_ex.u[slc] - res_cv.u).abs().max())
    return {
        "exact_us_per_state": us["exact"],
        "piqp_us_per_state": us["piqp"],
        "cvxpy_us_per_state": us["cvxpy"],
        "ratios": {
            "piqp_over_exact": us["piqp"] / us["exact"],
            "cvxpy_over_piqp": us["cvxpy"] / us["piqp"],
            "cvxpy_over_exact": us["cvxpy"] / us["exact"],
        },
        "states": {"exact": sz.qp_states, "piqp": sz.qp_states, "cvxpy": sz.qp_cvxpy_states},
        "exact_us_per_state_large_batch": {"states": B, "us_per_state": exL["median"] / B * 1e6},
        "piqp_bare_loop_us_per_state": raw["median"] / sz.qp_states * 1e6,
        "problem": "pendulum DDSCBF-GP constraint (Lederer pointwise margin, alpha 0.1) at uniform states of C, "
        "u_nom = the nominal controller clipped to U; one constraint, p = 1, box |u| <= 5",
        "active_fraction": float(res_ex.active[:, 0].float().mean()),
        "fallbacks": {
            "exact": int(res_ex.fallback.sum()),
            "piqp": int(res_pq.fallback.sum()),
            "cvxpy": int(res_cv.fallback.sum()),
        },
        "max_abs_u_difference": {"exact_vs_piqp": agree, "exact_vs_cvxpy": agree_cv},
        "timing": {"exact": ex, "exact_large_batch": exL, "piqp": pq, "piqp_bare_loop": raw, "cvxpy": cv},
    }


def _x0(system, K: int, seed: int, h_min: float) -> torch.Tensor:
    return system.barrier.sample(K, torch.Generator().manual_seed(seed), h_min=h_min)


def bench_closed_loop(sz: Sizes, system, model, margin) -> dict:
    """Stage 4: the pendulum loop with the exact QP, against per-state PIQP and cvxpy (scaled per step).

    Per-state costs in this and the scaling and multi-constraint stages are over all K rows at every step
    (``rollout(active_only=False)``), so that methods with different exit times compare on the same work."""
    from ddscbf_gp.montecarlo import rollout

    K, steps, dt = sz.cl_trajectories, sz.cl_steps, sz.cl_dt
    x0 = _x0(system, K, 21, 0.1)

    def run(qp: str, n_steps: int):
        filt = _gp_filter(system, model, margin, qp)
        return lambda: rollout(system, filt, x0, dt=dt, horizon=n_steps * dt, seed=3, active_only=False)

    ex, res = timed(run("exact", steps), repeats=sz.repeats, warmup=sz.warmup)
    ex_sub, _ = timed(run("exact", sz.cl_piqp_steps), repeats=sz.repeats, warmup=sz.warmup)
    pq, _ = timed(run("piqp", sz.cl_piqp_steps), repeats=sz.repeats, warmup=sz.warmup)
    cv, _ = timed(run("cvxpy", sz.cl_cvxpy_steps), repeats=sz.repeats, warmup=sz.warmup)
    pq_scaled = pq["median"] / sz.cl_piqp_steps * steps
    cv_scaled = cv["median"] / sz.cl_cvxpy_steps * steps
    return {
        "seconds": ex["median"],
        "vs_piqp": pq_scaled / ex["median"],
        "vs_cvxpy": cv_scaled / ex["median"],
        "trajectories": K,
        "steps": steps,
        "dt": dt,
        "horizon_s": steps * dt,
        "system": system.name,
        "method": "ddscbf-gp",
        "margin": f"{margin.kind.value} (pointwise)",
        "qp": "exact",
        "us_per_trajectory_step": ex["median"] / (K * steps) * 1e6,
        "safe_rate": float(res.safe.mean()),
        "fallbacks": int(res.fallbacks.sum()),
        "baselines": {
            "piqp": {
                "steps_timed": sz.cl_piqp_steps,
                "seconds_timed": pq["median"],
                "seconds_scaled": pq_scaled,
            },
            "cvxpy": {
                "steps_timed": sz.cl_cvxpy_steps,
                "seconds_timed": cv["median"],
                "seconds_scaled": cv_scaled,
            },
            "note": f"the per-state PIQP / cvxpy loops are timed on the first {sz.cl_piqp_steps} / "
            f"{sz.cl_cvxpy_steps} steps and scaled linearly to {steps} steps (every step filters all K states, "
            "frozen trajectories included, so the per-step work is constant)",
            "exact_same_steps_as_piqp": {
                "steps_timed": sz.cl_piqp_steps,
                "seconds_timed": ex_sub["median"],
                "seconds_scaled": ex_sub["median"] / sz.cl_piqp_steps * steps,
            },
        },
        "timing": {"exact": ex, "exact_first_steps": ex_sub, "piqp": pq, "cvxpy": cv},
    }


def bench_scaling(sz: Sizes, system, model, margin) -> dict:
    """Stage 5: closed-loop time against K (pendulum, DDSCBF-GP) and against n (benchmark_nd, CBF)."""
    from ddscbf_gp.filters import FilterConfig, make_filter
    from ddscbf_gp.montecarlo import rollout
    from ddscbf_gp.stats import loglog_slope
    from ddscbf_gp.systems import benchmark_nd

    steps, dt = sz.scale_steps, sz.cl_dt
    filt = _gp_filter(system, model, margin, "exact")
    k_secs = []
    k_timing = {}
    for K in sz.scale_K:
        x0 = _x0(system, K, 31, 0.1)
        st, _ = timed(
            lambda x0=x0: rollout(system, filt, x0, dt=dt, horizon=steps * dt, seed=4, active_only=False),
            repeats=sz.repeats,
            warmup=sz.warmup,
        )
        k_secs.append(st["median"])
        k_timing[str(K)] = st
    d_secs, d_timing, ps = [], {}, []
    K = sz.scale_dim_K
    for n in sz.scale_dims:
        sysn = benchmark_nd(n)
        ps.append(sysn.p)
        fn = make_filter("cbf", sysn, sysn.nominal, FilterConfig(qp="exact"))
        x0 = _x0(sysn, K, 41, 0.1)
        st, _ = timed(
            lambda sysn=sysn, fn=fn, x0=x0: rollout(
                sysn, fn, x0, dt=dt, horizon=steps * dt, seed=5, active_only=False
            ),
            repeats=sz.repeats,
            warmup=sz.warmup,
        )
        d_secs.append(st["median"])
        d_timing[str(n)] = st
    return {
        "trajectories": {
            "system": system.name,
            "method": "ddscbf-gp",
            "margin": f"{margin.kind.value} (pointwise)",
            "qp": "exact",
            "steps": steps,
            "K": list(sz.scale_K),
            "seconds": k_secs,
            "us_per_trajectory_step": [
                s / (k * steps) * 1e6 for s, k in zip(k_secs, sz.scale_K, strict=True)
            ],
            "exponent": loglog_slope(sz.scale_K, k_secs).to_dict(),
            "timing": k_timing,
        },
        "dimension": {
            "system": "benchmark_nd",
            "method": "cbf",
            "qp": "exact (diagonal R = I; vector path for p > 1)",
            "why_cbf": "isolates the cost of the dynamics, barrier and the p-dimensional exact QP from the GP, "
            "whose cost grows with N, not n (its n-dependence is one kernel term per dimension)",
            "trajectories": K,
            "steps": steps,
            "n": list(sz.scale_dims),
            "p": ps,
            "seconds": d_secs,
            "us_per_trajectory_step": [s / (K * steps) * 1e6 for s in d_secs],
            "exponent": loglog_slope(sz.scale_dims, d_secs).to_dict(),
            "timing": d_timing,
        },
    }


def bench_latency(sz: Sizes, system, model, margin) -> dict:
    """Stage 6: µs per ``Shield`` call at B = 1 and per state at B = 1 000, against the experiments' filter."""
    from ddscbf_gp import LearnedDelta, Shield
    from ddscbf_gp.filters import FilterConfig, make_filter
    from ddscbf_gp.learned import system_fingerprint

    learned = LearnedDelta(
        model=model,
        margin=margin,
        fingerprint=system_fingerprint(system),
        learner="gp",
        config={"note": "the bench's GP and margin"},
        data={"N": model.N},
        versions={},
    )
    gen = torch.Generator().manual_seed(51)
    S, Bb = sz.latency_states, sz.latency_batch
    x = system.barrier.sample(max(S, Bb), gen)
    u_nom = system.dynamics.inputs.clip(system.nominal(x))
    xs, us = list(x[:S].numpy()), list(u_nom[:S].numpy())
    xo = [x[i : i + 1] for i in range(sz.latency_old_states)]
    out: dict = {
        "system": system.name,
        "states_b1": S,
        "batch": Bb,
        "old_states_b1": sz.latency_old_states,
        "batch_calls_per_repeat": sz.latency_batch_calls,
    }
    timing: dict = {}
    xb, ub, R = x[:Bb], u_nom[:Bb], sz.latency_batch_calls
    for key, method, lrn, kw in (
        ("cbf", "cbf", None, {}),
        ("ddscbf_gp", "ddscbf-gp", learned, {"model": model, "margin": margin}),
    ):
        shield = Shield(system, lrn)
        old = make_filter(method, system, system.nominal, FilterConfig(qp="exact"), **kw)

        def loop_new(shield=shield):
            for xi, ui in zip(xs, us, strict=True):
                shield(xi, ui)

        def loop_old(old=old):
            for xi in xo:
                old(xi)

        t_new, _ = timed(loop_new, repeats=sz.repeats, warmup=sz.warmup)
        t_old, _ = timed(loop_old, repeats=sz.repeats, warmup=sz.warmup)

        def batch_new(shield=shield):
            for _ in range(R):
                out = shield(xb, ub)
            return out

        def batch_old(old=old):
            for _ in range(R):
                old(xb)

        bare = Shield(dataclasses.replace(system, single_state=None), lrn)  # f, g, h, ∇h through torch

        def loop_torch_fns(shield=bare):
            for xi, ui in zip(xs, us, strict=True):
                shield(xi, ui)

        t_tf, _ = timed(loop_torch_fns, repeats=sz.repeats, warmup=sz.warmup)
        out[f"{key}_b1_torch_functions_us"] = t_tf["median"] / S * 1e6
        timing[f"{key}_b1_torch_functions"] = t_tf
        t_nb, res = timed(batch_new, repeats=sz.repeats, warmup=sz.warmup)
        t_ob, _ = timed(batch_old, repeats=sz.repeats, warmup=sz.warmup)
        one = torch.as_tensor(np.stack([shield(xi, ui) for xi, ui in zip(xs, us, strict=True)]))
        agree = float((one - res[:S]).abs().max()) if S <= Bb else float((one[:Bb] - res).abs().max())
        out[f"{key}_b1_us"] = t_new["median"] / S * 1e6
        out[f"{key}_b{Bb}_us_per_state"] = t_nb["median"] / (R * Bb) * 1e6
        out[f"old_{key}_b1_us"] = t_old["median"] / sz.latency_old_states * 1e6
        out[f"old_{key}_b{Bb}_us_per_state"] = t_ob["median"] / (R * Bb) * 1e6
        out[f"{key}_b1_speedup_vs_old"] = out[f"old_{key}_b1_us"] / out[f"{key}_b1_us"]
        out[f"{key}_max_abs_u_difference_b1_vs_batched"] = agree
        timing.update(
            {f"{key}_b1": t_new, f"old_{key}_b1": t_old, f"{key}_b{Bb}": t_nb, f"old_{key}_b{Bb}": t_ob}
        )
    if Bb != 1_000:  # the documented keys are the B = 1 000 ones; quick sizes say which B they used
        for key in ("cbf", "ddscbf_gp"):
            out[f"{key}_b1000_us_per_state"] = out[f"{key}_b{Bb}_us_per_state"]
    out["how"] = (
        "new: ddscbf_gp.Shield(x, u_nom) with numpy x (n,), u_nom (p,) (the single-state float path, with the "
        "system's SingleState float f, g, h, grad), one call per state over distinct states of C, and the same "
        "Shield at a (B, n) batch; *_b1_torch_functions_us: the same single-state path with the system's torch "
        "f, g, h, grad (a system without SingleState); old: the experiments' "
        "make_filter(method, ...)(x) (nominal inside) called with x of shape (1, n) per state (per-call dispatch) "
        "and at the batch (batch_calls_per_repeat calls per timed repeat); every figure is the median of the timed "
        "repeats divided by the calls or states"
    )
    out["timing"] = timing
    out["obstacles_sigma"] = bench_latency_several(sz)
    return out


def bench_latency_several(sz: Sizes) -> dict:
    """µs per ``Shield`` call on ``obstacles`` (6 barriers, two of degree 2) with a Σ model, at B = 1 and per
    state at a batch: the m-constraint filter (enum QP, ψ̂ and its Itô term through autograd)."""
    from ddscbf_gp import Shield, learn, load_system
    from ddscbf_gp.data import RolloutConfig, collect_rollouts

    system = load_system("obstacles", noise_scale=2.0)
    log = collect_rollouts(system, RolloutConfig(episodes=40, episode_horizon=1.0, exploration=0.5, seed=0))
    learned = learn(log, system=system, target="sigma", cells_per_dim=6, restarts=1)
    x = system.barrier.sample(max(sz.latency_old_states, sz.latency_batch), torch.Generator().manual_seed(52))
    u_nom = system.dynamics.inputs.clip(system.nominal(x))
    S, Bb = sz.latency_old_states, sz.latency_batch
    xs, us = list(x[:S].numpy()), list(u_nom[:S].numpy())
    out: dict = {"system": system.name, "barriers": len(system.barriers), "states_b1": S, "batch": Bb}
    for key, lrn in (("cbf", None), ("ddscbf_gp_sigma", learned)):
        shield = Shield(system, lrn, alpha=1.0)

        def loop(shield=shield):
            for xi, ui in zip(xs, us, strict=True):
                shield(xi, ui)

        def batch(shield=shield):
            return shield(x[:Bb], u_nom[:Bb])

        t1, _ = timed(loop, repeats=sz.repeats, warmup=sz.warmup)
        tb, _ = timed(batch, repeats=sz.repeats, warmup=sz.warmup)
        out[f"{key}_b1_us"] = t1["median"] / S * 1e6
        out[f"{key}_b{Bb}_us_per_state"] = tb["median"] / Bb * 1e6
    out["how"] = (
        "Shield(system, learned) on obstacles (noise x2) with a Σ model from a 2 200-transition log (cells of 6 "
        "per axis, 1 restart); numpy x (4,) per call over distinct states of C, and one (B, 4) batch call"
    )
    return out


# --------------------------------------------------------------------------------------------------
# Targets, machine, table
# --------------------------------------------------------------------------------------------------


def bench_sweep(sz: Sizes) -> dict:
    """Stage 6: wall time of one sweep (``sweep_points`` pendulum CBF/SCBF runs) on a LocalCluster of 1 and 2
    workers, cluster start-up and shutdown included; ``speedup`` = wall(1 worker) / wall(2 workers)."""
    import tempfile

    from ddscbf_gp.sweeps import run_sweep, sweep_from_dict

    sweep = sweep_from_dict(
        {
            "name": "bench",
            "experiment": "pendulum",
            "replicates": sz.sweep_points,
            "keep": ["methods"],
            "overrides": {"trajectories": sz.sweep_trajectories, "horizon": 2.0, "methods": ["cbf", "scbf"]},
        }
    )
    out = {
        "points": sz.sweep_points,
        "trajectories": sz.sweep_trajectories,
        "horizon_steps": 200,
        "workers": {},
    }
    for w in sz.sweep_workers:
        with tempfile.TemporaryDirectory() as tmp:
            ready = []
            t = time.perf_counter()
            res = run_sweep(sweep, tmp, workers=w, on_start=lambda *a, r=ready: r.append(time.perf_counter()))
            end = time.perf_counter()
            wall = end - t
            task_seconds = sum(
                json.loads(p.read_text())["seconds"] for p in (Path(tmp) / "results").glob("*.json")
            )
        out["workers"][str(w)] = {
            "wall_seconds": wall,
            "cluster_start_seconds": ready[0] - t,
            "task_seconds": task_seconds,
            "computed": res.computed,
        }
    w1, w2 = (out["workers"][str(w)]["wall_seconds"] for w in sz.sweep_workers[:2])
    out["speedup"] = w1 / w2
    out["note"] = (
        "wall includes starting and closing the LocalCluster (cluster_start_seconds is the start alone)"
    )
    return out


def bench_multi_constraint(sz: Sizes) -> dict:
    """Stage 9: closed-loop cost per state of the m-constraint PIQP filter (m = 1, 2, 5) against the exact m = 1 path.

    The ``obstacles`` system with the CBF terms (no learning): m = 1 is disc 1 (relative degree 2), m = 2 both
    discs, m = 5 both discs and three affine speed faces |v_i| ≤ 1; the exact path solves the same m = 1 problem;
    ``enum`` is the batched active-set enumeration (:mod:`ddscbf_gp.qp.enum`, no loop over states).

    Why PIQP at m = 5 is cheaper per state than at m = 2 (measured on the fixed states of ``split_us``: the
    constraint build is 1.3–2.5 µs for every m, the QP is the rest): PIQP's interior-point iteration count.
    On 300 of those states the mean iterations were 16.8 (m = 1), 23.9 (m = 2) and 14.1 (m = 5): at m ≤ 2 the
    disc constraints are far from active (median slack ≈ 36 at the saturated u_nom) and the tight duality-gap
    tolerance (1e-14) takes many iterations to drive their multipliers to zero; at m = 5 a speed face is
    active at u_nom (mean 1.18 active constraints at the solution), which centres the problem.
    """
    import dataclasses

    from ddscbf_gp.barriers import box_limits, composite_barrier
    from ddscbf_gp.filters import FilterConfig, make_filter
    from ddscbf_gp.montecarlo import rollout
    from ddscbf_gp.systems.obstacles import obstacles, start_states

    full = obstacles(noise_scale=1.0)
    pool = (*full.barriers[:2], *box_limits((-1.0, -1.0), (1.0, 1.0), n=4, coords=[2, 3], name="v"))
    K, steps = sz.mc_trajectories, sz.mc_steps
    x0 = start_states(K, torch.Generator().manual_seed(0))
    out: dict = {
        "system": "obstacles",
        "method": "cbf",
        "trajectories": K,
        "steps": steps,
        "per_state_us": {},
        "timing": {},
    }
    # one fixed set of mid-course states (the nominal law, noise-free, after 1 s) for the split per step
    mid = rollout(
        full,
        lambda x: full.dynamics.inputs.clip(full.nominal(x)),
        x0,
        dt=0.01,
        horizon=1.0,
        seed=0,
        noise=False,
    )
    X = torch.as_tensor(mid.final_state)
    out["split_us"] = {}
    for label, m, qp in (
        ("exact_m1", 1, "exact"),
        ("piqp_m1", 1, "piqp"),
        ("piqp_m2", 2, "piqp"),
        ("piqp_m5", 5, "piqp"),
        ("enum_m1", 1, "enum"),
        ("enum_m2", 2, "enum"),
        ("enum_m5", 5, "enum"),
    ):
        specs = pool[:m]
        system = dataclasses.replace(
            full, barriers=specs, barrier=composite_barrier(specs, full.dynamics.domain)
        )
        filt = make_filter("cbf", system, system.nominal, FilterConfig(qp=qp), check_degree=False)
        stats, _ = timed(
            lambda system=system, filt=filt: rollout(
                system, filt, x0, dt=0.01, horizon=steps * 0.01, seed=1, active_only=False
            ),
            repeats=sz.repeats,
            warmup=sz.warmup,
        )
        out["timing"][label] = stats
        out["per_state_us"][label] = stats["median"] / (K * steps) * 1e6
        # the same step split in its parts, on the fixed states X: constraints (autograd, ψ) and the QP alone
        u_nom = system.dynamics.inputs.clip(system.nominal(X))
        st_c, (a, c) = timed(lambda filt=filt: filt.constraints(X), repeats=sz.repeats, warmup=1)
        st_q, res = timed(
            lambda filt=filt, a=a, c=c, u_nom=u_nom: filt.solver.solve(u_nom, a, c),
            repeats=sz.repeats,
            warmup=1,
        )
        out["split_us"][label] = {
            "constraints": st_c["median"] / X.shape[0] * 1e6,
            "qp": st_q["median"] / X.shape[0] * 1e6,
            "fallback_share": float(res.fallback.double().mean()),
            "active_constraints_mean": float(res.active.sum(-1).double().mean()),
        }
    out["ratio_to_exact_m1"] = {
        k: v / out["per_state_us"]["exact_m1"] for k, v in out["per_state_us"].items()
    }
    out["note"] = (
        "per state = one trajectory step (constraints by autograd, the QP, the Euler–Maruyama step); split_us: "
        "the constraint build and the QP alone on one fixed set of mid-course states (the nominal law after 1 s)"
    )
    return out


def targets(result: dict, sz: Sizes) -> dict:
    fit = result["gp"]["fit_seconds"]
    at = (
        "5000" if "5000" in fit else str(next((n for n in sz.fit_N if n > sz.sparse_threshold), sz.fit_N[-1]))
    )
    comp = result["gp"]["optimizers"]
    n_small, n_mid = (str(n) for n in sz.compare_N[:2])
    rows = {
        "collect.ratio": ("collect", "collect / baseline", result["collect"]["ratio"], "<=", 2.0),
        f"gp.fit_seconds_{n_small}": (
            "gp",
            f"exact fit N={n_small}, lbfgs (s)",
            comp["lbfgs"]["fit_seconds"][n_small],
            "<=",
            0.5,
        ),
        f"gp.fit_seconds_{n_mid}": (
            "gp",
            f"exact fit N={n_mid}, lbfgs (s)",
            comp["lbfgs"]["fit_seconds"][n_mid],
            "<=",
            5.0,
        ),
        "gp.fit_mll_gain": (
            "gp",
            "min over N of MLL/N lbfgs − adam",
            min(comp["lbfgs"]["fit_mll"][n] - comp["adam"]["fit_mll"][n] for n in comp["lbfgs"]["fit_mll"]),
            ">=",
            0.0,
        ),
        "gp.fit_seconds_5000": ("gp", f"fit N={at} (s)", fit[at], "<=", 60.0),
        "gp.predict_ms_1000": ("gp", "predict 1000 pts (ms)", result["gp"]["predict_ms_1000"], "<=", 5.0),
        "closed_loop.seconds": (
            "closed_loop",
            f"K={sz.cl_trajectories} x {sz.cl_steps} steps (s)",
            result["closed_loop"]["seconds"],
            "<=",
            5.0,
        ),
        "closed_loop.vs_piqp": (
            "closed_loop",
            "per-state PIQP / exact",
            result["closed_loop"]["vs_piqp"],
            ">=",
            5.0,
        ),
        "closed_loop.vs_cvxpy": (
            "closed_loop",
            "per-state cvxpy / exact",
            result["closed_loop"]["vs_cvxpy"],
            ">=",
            100.0,
        ),
        "latency.ddscbf_gp_b1_us": (
            "latency",
            "Shield B=1, DDSCBF-GP (us)",
            result["latency"]["ddscbf_gp_b1_us"],
            "<=",
            50.0,
        ),
        "latency.cbf_b1_us": ("latency", "Shield B=1, CBF (us)", result["latency"]["cbf_b1_us"], "<=", 50.0),
    }
    band = result.get("band", {})
    if "shield_us" in band and "construct_seconds" in band:
        rows["band.shield_b1000_us_per_state"] = (
            "band",
            "Shield B=1000, DDSCBF-GP with the band's table margin (us/state)",
            band["shield_us"]["band"]["B1000_per_state"],
            "<=",
            1.0,
        )
    rep = result.get("budget", {}).get("report", {})
    if "wall_seconds" in rep:  # the budget: a fresh `make report` (setup aside) within 10 minutes
        rows["budget.report_wall"] = (
            "budget",
            f"fresh report build, size {rep['size']} (s)",
            rep["wall_seconds"],
            "<=",
            600.0,
        )
    for name, u in result.get("budget", {}).get("user_logs", {}).items():
        if isinstance(u, dict) and sz.name == "full":  # the user run from 10⁵ logged transitions
            rows[f"budget.user_logs.{name}.run"] = (
                "budget",
                f"{name}: run from logs (s)",
                u["run_seconds"],
                "<=",
                180.0,
            )
            rows[f"budget.user_logs.{name}.fit"] = (
                "budget",
                f"{name}: collection + Σ fit from logs (s)",
                u["collect_fit_seconds"],
                "<=",
                30.0,
            )
    out = {}
    for key, (stage, figure, value, op, thr) in rows.items():
        met = value <= thr if op == "<=" else value >= thr
        out[key] = {
            "stage": stage,
            "figure": figure,
            "value": value,
            "target": f"{op} {thr:g}",
            "threshold": thr,
            "met": bool(met),
        }
        if key == "gp.fit_mll_gain":
            out[key]["note"] = "same-or-better marginal likelihood of the new optimiser (0 = equal)"
        if key == "gp.fit_seconds_5000":
            out[key]["N"] = int(at)
        if sz.name != "full":
            out[key]["note"] = "quick sizes: not comparable with the target"
    return out


def machine_info() -> dict:
    env = {k: os.environ[k] for k in sorted(os.environ) if k.startswith(("OPENBLAS", "OMP_", "MKL_", "GOTO"))}
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = None
    return {
        "cpu_count": os.cpu_count(),
        "cpus_available": affinity,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "blas_env": env,
        "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a >= 100:
        return f"{v:,.0f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}"


def table_rows(result: dict) -> list[tuple[str, str, str, str, str]]:
    """(stage, figure, value, target, met) rows for the printed table."""
    t = result["targets"]

    def tgt(key):
        return (t[key]["target"], "yes" if t[key]["met"] else "NO")

    c, g, q, cl, s = (result[k] for k in ("collect", "gp", "qp", "closed_loop", "scaling"))
    rows = [
        ("collect", f"{c['points']}x{c['draws']} draws (s)", _fmt(c["seconds"]), "", ""),
        ("collect", "bare baseline (s)", _fmt(c["baseline_seconds"]), "", ""),
        ("collect", "ratio", _fmt(c["ratio"]), *tgt("collect.ratio")),
    ]
    fit_at = str(t["gp.fit_seconds_5000"]["N"])
    for N, sec in g["fit_seconds"].items():
        path = g["fit"][N]["path"]
        reps = g["fit"][N]["repeats"]
        row = tgt("gp.fit_seconds_5000") if N == fit_at else ("", "")
        rows.append(("gp", f"fit N={N} ({path}, {reps} rep) (s)", _fmt(sec), *row))
    for N in g["optimizers"]["lbfgs"]["fit_seconds"]:
        for opt in ("adam", "lbfgs"):
            o = g["optimizers"][opt]
            key = f"gp.fit_seconds_{N}"
            row = tgt(key) if opt == "lbfgs" and key in t else ("", "")
            rows.append(
                (
                    "gp",
                    f"exact fit N={N}, {opt}: s (MLL/N {o['fit_mll'][N]:.5g}, "
                    f"{'conv' if o['converged'][N] else 'NOT conv'})",
                    _fmt(o["fit_seconds"][N]),
                    *row,
                )
            )
    rows.append(
        (
            "gp",
            "MLL/N lbfgs − adam (min over N)",
            f"{t['gp.fit_mll_gain']['value']:.3g}",
            *tgt("gp.fit_mll_gain"),
        )
    )
    rows.append(
        ("gp", "predict 1000 pts, mean+SD (ms)", _fmt(g["predict_ms_1000"]), *tgt("gp.predict_ms_1000"))
    )
    st = q["states"]
    rows += [
        ("qp", f"exact, B={st['exact']} (us/state)", _fmt(q["exact_us_per_state"]), "", ""),
        ("qp", f"piqp loop, B={st['piqp']} (us/state)", _fmt(q["piqp_us_per_state"]), "", ""),
        ("qp", f"cvxpy, B={st['cvxpy']} (us/state)", _fmt(q["cvxpy_us_per_state"]), "", ""),
        ("qp", "piqp / exact", _fmt(q["ratios"]["piqp_over_exact"]), "", ""),
        ("qp", "cvxpy / piqp", _fmt(q["ratios"]["cvxpy_over_piqp"]), "", ""),
        (
            "closed_loop",
            f"K={cl['trajectories']} x {cl['steps']} steps (s)",
            _fmt(cl["seconds"]),
            *tgt("closed_loop.seconds"),
        ),
        (
            "closed_loop",
            f"vs per-state PIQP ({cl['baselines']['piqp']['steps_timed']} steps, scaled)",
            _fmt(cl["vs_piqp"]),
            *tgt("closed_loop.vs_piqp"),
        ),
        (
            "closed_loop",
            f"vs per-state cvxpy ({cl['baselines']['cvxpy']['steps_timed']} steps, scaled)",
            _fmt(cl["vs_cvxpy"]),
            *tgt("closed_loop.vs_cvxpy"),
        ),
    ]
    lat = result["latency"]
    B = lat["batch"]
    for key, name in (("cbf", "CBF"), ("ddscbf_gp", "DDSCBF-GP")):
        rows += [
            (
                "latency",
                f"Shield B=1, {name} (us/call)",
                _fmt(lat[f"{key}_b1_us"]),
                *tgt(f"latency.{key}_b1_us"),
            ),
            (
                "latency",
                f"Shield B=1, {name}, torch f/g/h (us/call)",
                _fmt(lat[f"{key}_b1_torch_functions_us"]),
                "",
                "",
            ),
            ("latency", f"old filter B=1, {name} (us/call)", _fmt(lat[f"old_{key}_b1_us"]), "", ""),
            ("latency", f"Shield B={B}, {name} (us/state)", _fmt(lat[f"{key}_b{B}_us_per_state"]), "", ""),
            (
                "latency",
                f"old filter B={B}, {name} (us/state)",
                _fmt(lat[f"old_{key}_b{B}_us_per_state"]),
                "",
                "",
            ),
        ]
    sk, sd = s["trajectories"], s["dimension"]
    for K, sec in zip(sk["K"], sk["seconds"], strict=True):
        rows.append(("scaling", f"pendulum GP, K={K}, {sk['steps']} steps (s)", _fmt(sec), "", ""))
    rows.append(
        (
            "scaling",
            "exponent in K",
            f"{sk['exponent']['slope']:.2f} ± {sk['exponent']['stderr']:.2f}",
            "",
            "",
        )
    )
    for n, p, sec in zip(sd["n"], sd["p"], sd["seconds"], strict=True):
        rows.append(
            ("scaling", f"benchmark_nd n={n} p={p} CBF, K={sd['trajectories']} (s)", _fmt(sec), "", "")
        )
    rows.append(
        (
            "scaling",
            "exponent in n",
            f"{sd['exponent']['slope']:.2f} ± {sd['exponent']['stderr']:.2f}",
            "",
            "",
        )
    )
    sg = result.get("sigma")
    if sg:
        for M, st in sg["fit_seconds"].items():
            rows.append(
                (
                    "sigma",
                    f"Σ-mode fit, {int(M):,} log transitions ({sg['cells'][M]} cells) (s)",
                    _fmt(st["median"]),
                    "",
                    "",
                )
            )
        rows.append(
            (
                "sigma",
                f"Σ-mode predict Δ̂_h+SD, {sg['predict_points']} states (ms)",
                _fmt(1e3 * sg["predict_seconds"]["median"]),
                "",
                "",
            )
        )
    dr = result.get("drift")
    if dr:
        a, lg, f = dr["algorithm1"], dr["log"], dr["filter"]
        rows += [
            (
                "drift",
                f"drift fit, Algorithm 1 {dr['points']}×{dr['draws']} (s)",
                _fmt(a["drift_fit"]["median"]),
                "",
                "",
            ),
            ("drift", "  ÷ Δ-mode fit on the same data", _fmt(a["drift_over_delta"]), "", ""),
            (
                "drift",
                f"drift fit, {dr['log_transitions']:,} log transitions (s)",
                _fmt(lg["drift_fit"]["median"]),
                "",
                "",
            ),
            ("drift", "  ÷ Σ-mode fit on the same log", _fmt(lg["drift_over_sigma"]), "", ""),
            (
                "drift",
                "filter per state with/without the drift, batched",
                _fmt(f["drift_cost_ratio_batched"]),
                "",
                "",
            ),
            ("drift", "Shield B=1 with the drift (µs)", _fmt(f["with_drift_shield_b1_us"]), "", ""),
            ("drift", "  ÷ without", _fmt(f["drift_cost_ratio_shield_b1"]), "", ""),
        ]
    sw = result["sweep"]
    for w, row in sw["workers"].items():
        rows.append(
            (
                "sweep",
                f"{sw['points']} runs, LocalCluster {w} worker(s), wall (s)",
                _fmt(row["wall_seconds"]),
                "",
                "",
            )
        )
    rows.append(("sweep", "speedup 1 → 2 workers", _fmt(sw["speedup"]), "", ""))
    return rows


def print_table(result: dict, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    quick = result["provenance"]["bench"]["quick"]
    m = result["machine"]
    table = Table(
        title=f"ddscbf-gp bench{' (QUICK sizes)' if quick else ''} — {m['torch_threads']} torch thread(s), "
        f"{m['cpu_count']} CPUs"
    )
    for col, just in (
        ("stage", "left"),
        ("figure", "left"),
        ("value", "right"),
        ("target", "right"),
        ("met", "center"),
    ):
        table.add_column(col, justify=just)
    for stage, fig, val, tgt, met in table_rows(result):
        style = "bold red" if met == "NO" else ("green" if met == "yes" else None)
        table.add_row(stage, fig, val, tgt, met, style=style)
    console = Console(width=max(Console().width, 112))  # no wrapped rows when stdout is not a terminal
    console.print(table)
    console.print(f"wrote {out}")


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------


def run(sz: Sizes, *, log: Callable[[str], None] = lambda s: None) -> dict:
    """All five stages; returns the bench.json object."""
    from ddscbf_gp.margins import compute_margin
    from ddscbf_gp.provenance import provenance

    t_start = time.perf_counter()
    machine = machine_info()
    system = _pendulum()
    result: dict = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log("collect")
        result["collect"], ds = bench_collect(sz, system)
        log("gp")
        result["gp"], gp = bench_gp(sz, system, ds)
        grid = system.barrier.dense_points(sz.margin_grid, seed=0)
        margin = compute_margin("lederer", gp, grid=grid, domain=system.dynamics.domain)
        log("qp")
        result["qp"] = bench_qp(sz, system, gp, margin)
        log("closed loop")
        result["closed_loop"] = bench_closed_loop(sz, system, gp, margin)
        log("scaling")
        result["scaling"] = bench_scaling(sz, system, gp, margin)
        log("latency")
        result["latency"] = bench_latency(sz, system, gp, margin)
        log("sigma")
        from reports.bench.sigma import bench_sigma

        result["sigma"] = bench_sigma(sz, system, timed)
        log("band")
        result["band"] = __import__("reports.bench.band", fromlist=["bench_band"]).bench_band(
            sz, system, gp, timed
        )
        log("drift")
        from reports.bench.drift import bench_drift

        result["drift"] = bench_drift(sz, timed)
        log("sweep")
        result["sweep"] = bench_sweep(sz)
        log("multi constraint")
        result["multi_constraint"] = bench_multi_constraint(sz)
        log("budget")
        from reports.bench.budget import bench_budget

        result["budget"] = bench_budget(sz, timed)
    machine["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    machine["note"] = "timings are wall-clock medians; the machine may be shared (see loadavg)"
    result["machine"] = machine
    result["targets"] = targets(result, sz)
    counts = Counter(
        f"{w.category.__name__}: {str(w.message)[:160]}"
        for w in caught
        if not issubclass(w.category, DeprecationWarning)
    )
    result["provenance"] = {
        **provenance(),
        "bench": {
            "quick": sz.name != "full",
            "sizes": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(sz).items()},
            "argv": sys.argv[1:],
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "total_seconds": time.perf_counter() - t_start,
            "statistic": "median over `repeats` timed calls after `warmup` untimed ones (see each `timing`)",
            "gp_margin_for_qp_and_closed_loop": margin.to_dict()
            if hasattr(margin, "to_dict")
            else str(margin),
            "warnings": dict(counts),
        },
    }
    return {k: result[k] for k in TOP_LEVEL_KEYS}


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.provenance import atomic_write_json

    ap = argparse.ArgumentParser(prog="python -m reports.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="shrink every size (for the test); recorded in the JSON"
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output JSON (default {DEFAULT_OUT})")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads for every stage (default 1: torch with 2 threads is erratic on "
        "the small tensors of the QP and closed-loop stages, DESIGN.md §5)",
    )
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error("--threads: need >= 1")
    torch.set_num_threads(args.threads)
    sz = Sizes.quick() if args.quick else Sizes.full()
    from rich.console import Console

    err = Console(stderr=True)
    result = run(sz, log=lambda s: err.log(f"bench: {s}"))
    atomic_write_json(args.out, result)
    print_table(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
