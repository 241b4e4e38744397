"""Bench stage ``budget``: the report's wall time and the before/after speed-ups of its hot paths, in one run.

1. ``report`` — a fresh ``python -m reports.build --fresh --size S --out TMP`` in a subprocess (``S`` =
   ``Sizes.budget_report_size``: ``full`` for ``make bench``, none under ``--quick``): its wall time, and from
   its build.json the compute and CPU seconds per stage and the critical path. Beside it, the last
   ``reports/out/build.json`` if there is one (the user's own ``make report``; its code version says whether it
   is this code), never a substitute for the measurement.
2. ``verify_context`` — one experiment's checks that use the fitted data and GP (``Sizes.budget_checks``) run as
   report units with a fresh verification Context per check (before) and with the worker's shared Context
   (after, :func:`reports.stages._verify`): wall and CPU seconds, and whether every payload (timings aside)
   is identical — the speed-up counts only if it is.
3. ``psi_hessian`` — the closed-form ∇²μ of an RBF GP mean (the ψ̂ Hessian of the degree-2 barriers, every step of
   the obstacles Monte Carlo): the direct ``(B, N, n)`` form (before) and the expanded form (after) at
   ``B = Sizes.budget_hessian_states`` states of a GP with ``N = Sizes.budget_hessian_points`` points in 4-D, and
   their largest difference relative to the largest entry.

4. ``live_rows`` — the obstacles CBF rollout (``Sizes.budget_rollout_trajectories`` states, the experiment's
   horizon) calling the policy on all K rows every step (before) and on the live and recorded rows only
   (after, ``rollout(active_only=True)``), and whether every output is identical.
5. ``enum_qp`` — the enum QP on the constraints of that rollout's states: the earlier enumeration (every
   state, LAPACK 1×1/2×2 solves, a broadcast product summed over the inputs; kept here as the reference) and
   the current one, with the largest difference of their inputs.
6. ``dask_malloc`` — the same rollout in a fresh process with ``MALLOC_TRIM_THRESHOLD_=65536`` (what Dask's
   nanny gives a worker unless :func:`ddscbf_gp.sweeps.dask_client` removes it) and without: wall seconds and
   minor page faults of each.

7. ``user_logs`` — a user's run from logs: ``run_experiment`` of the built-in ``benchmark4d`` and of a 3-state
   system written as a user would (:func:`three_state`: Σ not a polynomial) learned from
   ``Sizes.budget_logs_transitions`` logged rollout transitions (``[gp] target = "sigma"``, K =
   ``Sizes.budget_logs_trajectories``): the fit and the whole run's wall seconds, the cells the fit used, and the
   calibration of the uniform margin on 20 000 points of C (max of |Δ − Δ̂| − m, the ratio |Δ − Δ̂|/m and the
   1- and 2-SD coverage; the true Σ read at these evaluation points only).

Machines are shared: every entry records wall and CPU seconds and the load average around it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]


def _load() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def _build_summary(log: dict) -> dict:
    """The parts of a build.json that say where its time went."""
    return {
        "size": log.get("size"),
        "fresh": log.get("fresh"),
        "jobs": log.get("jobs"),
        "code_version": log.get("code_version"),
        "finished": log.get("finished"),
        "wall_seconds": log.get("wall_seconds"),
        "stage_times": log.get("stage_times", {}),
        "critical_path": log.get("critical_path", {}),
        "study_units": log.get("study_units", {}),
    }


def bench_report(size: str | None) -> dict:
    """A fresh report build of ``size`` (none if ``size`` is None) and the last build.json of reports/out."""
    from reports.cache import code_version

    out: dict = {"code_version": code_version(), "size": size}
    last = ROOT / "reports" / "out" / "build.json"
    if last.is_file():
        prev = _build_summary(json.loads(last.read_text()))
        prev["is_this_code"] = prev["code_version"] == out["code_version"]
        out["last_build"] = prev
    if size is None:
        out["note"] = "no build measured at this bench size"
        return out
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        load0, t0 = _load(), time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "reports.build", "--fresh", "--size", size, "--out", tmp],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        out.update({"wall_seconds": wall, "returncode": proc.returncode, "loadavg": [load0, _load()]})
        log = Path(tmp) / "build.json"
        if proc.returncode == 0 and log.is_file():
            out["build"] = _build_summary(json.loads(log.read_text()))
        else:
            out["stderr_tail"] = proc.stderr[-2000:]
    return out


def bench_verify_context(experiment: str, checks: tuple[str, ...], size: str) -> dict:
    """The checks of one experiment as report units: a fresh Context per check, then one shared Context."""
    from reports import stages
    from reports.build import plan
    from reports.cache import Unit

    specs = [
        s
        for s in plan(size)
        if s["stage"] == "verify" and s["experiment"] == experiment and s["check"] in checks
    ]

    def strip(p: dict) -> str:
        p = {k: v for k, v in p.items() if k not in stages.TIMING_KEYS}
        p["check"] = {k: v for k, v in p["check"].items() if k != "seconds"}
        return json.dumps(p, sort_keys=True, default=str)

    out: dict = {"experiment": experiment, "checks": [s["check"] for s in specs], "size": size}
    payloads: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-verify-") as tmp:
        for mode in ("fresh", "shared"):
            stages._CONTEXTS.clear()
            load0, t, c = _load(), time.perf_counter(), time.process_time()
            for s in specs:
                if mode == "fresh":
                    stages._CONTEXTS.clear()
                payload, _ = stages._verify(s, Unit(tmp, s))
                payloads.setdefault(mode, []).append(strip(payload))
            out[mode] = {
                "wall_seconds": time.perf_counter() - t,
                "cpu_seconds": time.process_time() - c,
                "loadavg": [load0, _load()],
            }
        stages._CONTEXTS.clear()
    out["identical"] = payloads["fresh"] == payloads["shared"]
    out["speedup_cpu"] = out["fresh"]["cpu_seconds"] / max(out["shared"]["cpu_seconds"], 1e-9)
    return out


def bench_psi_hessian(timed, states: int, points: int, repeats: int) -> dict:
    """The direct and the expanded closed-form ∇²μ of one fitted RBF GP (4-D), same states, same model."""
    from ddscbf_gp.learners import fit_gp

    gen = torch.Generator().manual_seed(0)
    X = torch.rand(points, 4, generator=gen, dtype=torch.float64) * 2 - 1
    y = torch.sin(2 * X[:, 0]) * torch.cos(X[:, 1]) + 0.3 * X[:, 2] * X[:, 3]
    se = torch.full((points,), 1e-3, dtype=torch.float64)
    gp = fit_gp(X, y + se * torch.randn(points, generator=gen, dtype=torch.float64), se, restarts=1, seed=0)
    xq = torch.rand(states, 4, generator=gen, dtype=torch.float64) * 2 - 1
    before, R = timed(lambda: gp.mean_hessian(xq, direct=True), repeats=repeats, warmup=1)
    after, H = timed(lambda: gp.mean_hessian(xq), repeats=repeats, warmup=1)
    return {
        "states": states,
        "points": points,
        "before_seconds": before,
        "after_seconds": after,
        "speedup": before["median"] / max(after["median"], 1e-12),
        "max_rel_difference": float((H - R).abs().max() / R.abs().max()),
    }


def _obstacles_rollout_setup(K: int, horizon: float | None = None):
    from ddscbf_gp.experiments import load_experiment, nominal_controller
    from ddscbf_gp.experiments.barriers import barrier_initial_states
    from ddscbf_gp.filters import make_filter
    from ddscbf_gp.systems import load_system

    exp = load_experiment("obstacles").with_overrides(
        trajectories=K, methods=["cbf"], **({} if horizon is None else {"horizon": horizon})
    )
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    nominal = nominal_controller(exp, system)
    filt = make_filter("cbf", system, nominal, exp.filter)
    return exp, system, filt, barrier_initial_states(exp, system)


def _rollout_once(K: int, active_only: bool = True, horizon: float | None = None):
    from ddscbf_gp.experiments.steps import brownian_seed
    from ddscbf_gp.montecarlo import rollout

    exp, system, filt, x0 = _obstacles_rollout_setup(K, horizon)
    return rollout(
        system,
        filt,
        x0,
        dt=exp.dt,
        horizon=exp.horizon,
        seed=brownian_seed(exp),
        record=10,
        active_only=active_only,
    )


def bench_live_rows(K: int, horizon: float | None = None) -> dict:
    """The obstacles CBF rollout with the policy on every row (before) and on the live rows only (after)."""
    import numpy as np

    out: dict = {"trajectories": K, "horizon": horizon}
    res = {}
    for mode, flag in (("before", False), ("after", True)):
        load0, t, c = _load(), time.perf_counter(), time.process_time()
        res[mode] = _rollout_once(K, active_only=flag, horizon=horizon)
        out[mode] = {
            "wall_seconds": time.perf_counter() - t,
            "cpu_seconds": time.process_time() - c,
            "loadavg": [load0, _load()],
        }
    a, b = res["before"], res["after"]
    out["identical"] = all(
        np.array_equal(getattr(a, k), getattr(b, k))
        for k in ("safe", "exit_time", "min_h", "fallbacks", "final_state", "paths", "u_paths")
    )
    out["safe_rate"] = float(b.safe.mean())
    out["speedup_cpu"] = out["before"]["cpu_seconds"] / max(out["after"]["cpu_seconds"], 1e-9)
    return out


def _enum_before(solver, batch):
    """The enumeration as it was before (reference for :func:`bench_enum_qp`): every state, ``solve_ex`` and
    ``det`` on the 1×1/2×2 Gram systems, the rows' products as a broadcast ``(B, n, M, p)`` sum."""
    B, k, p = batch.B, batch.k, batch.p
    M = k + 2 * p
    R, u0 = batch.R, batch.u_nom
    eye = torch.eye(p, dtype=R.dtype)
    G = torch.cat([-batch.c, eye.expand(B, p, p), -eye.expand(B, p, p)], 1)
    h = torch.cat([batch.a, batch.hi.expand(B, p), -batch.lo.expand(B, p)], 1)
    W = G @ torch.linalg.inv(R)
    r = (G @ u0.unsqueeze(-1)).squeeze(-1) - h
    scale = 1 + h.abs() + (G.abs() * u0.abs().unsqueeze(1)).sum(-1)
    ok0 = (r <= solver.feas_tol * scale).all(-1)
    best_cost = torch.where(ok0, 0.0, torch.inf).to(R.dtype)
    best_u = u0.clone()
    for idx in solver.subsets(M):
        GS, WS = G[:, idx], W[:, idx]
        gram = WS @ GS.transpose(-1, -2)
        lam, info = torch.linalg.solve_ex(gram, r[:, idx].unsqueeze(-1))
        lam = lam.squeeze(-1)
        det_ok = torch.linalg.det(gram).abs() > 1e-12 * gram.diagonal(dim1=-2, dim2=-1).prod(-1)
        u = u0.unsqueeze(1) - (WS.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)
        viol = (G.unsqueeze(1) @ u.unsqueeze(-1)).squeeze(-1) - h.unsqueeze(1)
        sc = 1 + h.abs().unsqueeze(1) + (G.abs().unsqueeze(1) * u.abs().unsqueeze(2)).sum(-1)
        feas = (viol <= solver.feas_tol * sc).all(-1) & det_ok & (info == 0)
        d = u - u0.unsqueeze(1)
        cost = torch.where(feas, 0.5 * ((d @ R) * d).sum(-1), torch.inf)
        cmin, j = cost.min(1)
        better = cmin < best_cost
        best_cost = torch.where(better, cmin, best_cost)
        best_u = torch.where(better.unsqueeze(-1), u[torch.arange(B), j], best_u)
    return best_u.clamp(batch.lo, batch.hi)


def bench_enum_qp(timed, K: int, repeats: int) -> dict:
    """The enum QP on the obstacles constraints at K states of C: the earlier and the current enumeration."""
    exp, system, filt, x0 = _obstacles_rollout_setup(K)
    u_nom = system.dynamics.inputs.clip(filt.nominal(x0))
    a, c = filt.constraints(x0)
    solver = filt.solver
    batch = solver.spec.batch(u_nom, a, c)
    before, ub = timed(lambda: _enum_before(solver, batch), repeats=repeats, warmup=1)
    after, ua = timed(lambda: solver._solve(batch)[0], repeats=repeats, warmup=1)
    return {
        "states": K,
        "before_seconds": before,
        "after_seconds": after,
        "speedup": before["median"] / max(after["median"], 1e-12),
        "max_abs_u_difference": float((ua - ub).abs().max()),
    }


def bench_dask_malloc(K: int, horizon: float | None = None) -> dict:
    """The obstacles CBF rollout in a fresh process with and without the Dask nanny's malloc setting."""
    out: dict = {"trajectories": K, "horizon": horizon}
    code = (
        "import json, resource, time, torch; torch.set_num_threads(1)\n"
        "from reports.bench.budget import _rollout_once\n"
        f"t = time.perf_counter(); _rollout_once({K}, horizon={horizon!r}); w = time.perf_counter() - t\n"
        "print(json.dumps({'wall_seconds': w, 'minor_faults': resource.getrusage(resource.RUSAGE_SELF).ru_minflt}))"
    )
    for mode, extra in (("trim_65536", {"MALLOC_TRIM_THRESHOLD_": "65536"}), ("glibc_default", {})):
        env = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}
        load0 = _load()
        proc = subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env={**env, **extra}
        )
        if proc.returncode != 0:
            out[mode] = {"error": proc.stderr[-1000:]}
            continue
        out[mode] = {**json.loads(proc.stdout.strip().splitlines()[-1]), "loadavg": [load0, _load()]}
    if "wall_seconds" in out.get("trim_65536", {}) and "wall_seconds" in out.get("glibc_default", {}):
        out["speedup"] = out["trim_65536"]["wall_seconds"] / max(out["glibc_default"]["wall_seconds"], 1e-9)
    return out


def three_state(noise_scale: float = 1.0):
    """A 3-state system as a user would write it: a weakly expanding rotation in (x₀, x₁) coupled to a damped x₂,
    inputs on x₁ and x₂, state-dependent noise that is not a polynomial in x (``1 + ½ sin 2x₀`` and
    ``½ + x₁²``), the unit ball as the barrier."""
    from ddscbf_gp import Box, make_system

    s = 0.1 * noise_scale
    A = torch.tensor([[0.1, 1.0, 0.0], [-1.0, 0.1, 0.3], [0.0, -0.3, -0.2]], dtype=torch.float64)
    G = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)

    def b(x):
        d = torch.stack(
            [1.0 + 0.5 * torch.sin(2.0 * x[:, 0]), 0.5 + x[:, 1] ** 2, torch.full_like(x[:, 2], 0.3)], -1
        )
        return s * torch.diag_embed(d)

    return make_system(
        name="three-state",
        f=lambda x: x @ A.T.to(x),
        g=lambda x: G.to(x).expand(x.shape[0], 3, 2),
        b=b,
        h=lambda x: 1.0 - (x * x).sum(-1),
        domain=Box.symmetric((1.05,) * 3),
        inputs=Box.symmetric((5.0, 5.0)),
        nominal=lambda x: torch.zeros(x.shape[0], 2, dtype=x.dtype),
        description="3-state user system: rotation + damped coupling, non-polynomial Σ, ball barrier",
    )


def _user_logs_experiment(system: str, transitions: int, trajectories: int, max_cells: int | None):
    from ddscbf_gp.experiments import load_experiment

    episodes = max(100, transitions // 100)
    return load_experiment("pendulum-x10-logs").with_overrides(
        name=f"{system}-logs",
        system=system,
        noise_scale=1.0,
        horizon=5.0,
        trajectories=trajectories,
        **{
            "x0.h_min": 0.1,
            "data.episodes": episodes,
            "data.episode_horizon": 2.0,
            "data.transitions": transitions,
            "filter.alpha": 1.0,
            **({} if max_cells is None else {"data.max_cells": max_cells}),
        },
    )


def bench_user_logs(transitions: int, trajectories: int, max_cells: int | None = None) -> dict:
    """``run_experiment`` from logs, Σ-mode, on benchmark4d and :func:`three_state` (see the module docstring)."""
    from ddscbf_gp.experiments import run_experiment
    from ddscbf_gp.margins import compute_margin

    out: dict = {"transitions": transitions, "trajectories": trajectories}
    for name in ("benchmark4d", "reports.bench.budget:three_state"):
        exp = _user_logs_experiment(name, transitions, trajectories, max_cells)
        load0, t = _load(), time.perf_counter()
        run = run_experiment(exp)
        wall = time.perf_counter() - t
        s = run.summary()
        fit = s.get("logged", {}).get("fit", {})
        system, lr = run.system, run.gp
        pts = system.barrier.dense_points(20_000, seed=1)
        true = system.oracle.delta(pts, system.barrier)
        pr = lr.predict(pts)
        m = compute_margin(
            "lederer",
            lr,
            grid=system.margin_grid(seed=0),
            domain=system.dynamics.domain,
            delta=exp.gp.delta,
            beta=None,
            epsilon=0.0,
            seed=0,
        ).pointwise(pts)
        err = (pr.mean - true).abs()
        out[system.name] = {
            "run_seconds": wall,
            "collect_fit_seconds": run.timings.get("collect+fit"),
            "timings": dict(run.timings),
            "loadavg": [load0, _load()],
            "cells": fit.get("cells"),
            "cells_per_dim": fit.get("cells_per_dim"),
            "cells_per_dim_requested": fit.get("cells_per_dim_requested"),
            "residual_kept": [
                bool(r.get("kept")) for r in fit.get("basis_residual", []) if isinstance(r, dict)
            ],
            "safe_rates": {k: v["safe_rate"] for k, v in s["methods"].items()},
            "calibration": {
                "sup_delta": float(true.abs().max()),
                "sup_error": float(err.max()),
                "max_excess": float((err - m).max()),
                "max_error_over_margin": float((err / m.clamp_min(1e-300)).max()),
                "coverage_1sd": float((err <= pr.sd).double().mean()),
                "coverage_2sd": float((err <= 2 * pr.sd).double().mean()),
            },
        }
    return out


def bench_budget(sz, timed) -> dict:
    """The ``budget`` stage of :mod:`reports.bench` (see the module docstring)."""
    return {
        "report": bench_report(sz.budget_report_size),
        "verify_context": bench_verify_context(sz.budget_experiment, sz.budget_checks, sz.budget_verify_size),
        "psi_hessian": bench_psi_hessian(
            timed, sz.budget_hessian_states, sz.budget_hessian_points, sz.budget_hessian_repeats
        ),
        "live_rows": bench_live_rows(sz.budget_rollout_trajectories, sz.budget_rollout_horizon),
        "enum_qp": bench_enum_qp(timed, sz.budget_rollout_trajectories, sz.budget_hessian_repeats),
        "dask_malloc": bench_dask_malloc(sz.budget_rollout_trajectories, sz.budget_rollout_horizon),
        "user_logs": bench_user_logs(
            sz.budget_logs_transitions, sz.budget_logs_trajectories, sz.budget_logs_max_cells
        ),
    }


def main(argv: list[str] | None = None) -> int:
    """Only this stage: ``python -m reports.bench.budget [--quick] [--out FILE]``."""
    import argparse

    from ddscbf_gp.provenance import atomic_write_json, provenance
    from reports.bench import Sizes, machine_info, timed

    ap = argparse.ArgumentParser(prog="python -m reports.bench.budget")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "out" / "bench_budget.json")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-report", action="store_true", help="skip the fresh report build")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sz = Sizes.quick() if args.quick else Sizes.full()
    if args.no_report:
        import dataclasses

        sz = dataclasses.replace(sz, budget_report_size=None)
    res = {"budget": bench_budget(sz, timed), "machine": machine_info(), "provenance": provenance()}
    atomic_write_json(args.out, res)
    b = res["budget"]
    if "wall_seconds" in b["report"]:
        print(f"report ({b['report']['size']}, fresh): {b['report']['wall_seconds']:.0f} s wall")
    v = b["verify_context"]
    print(
        f"verify {v['experiment']} {len(v['checks'])} checks: CPU {v['fresh']['cpu_seconds']:.1f} s fresh → "
        f"{v['shared']['cpu_seconds']:.1f} s shared (identical payloads: {v['identical']})"
    )
    h = b["psi_hessian"]
    print(f"ψ̂ Hessian B={h['states']}: ×{h['speedup']:.1f} (max rel diff {h['max_rel_difference']:.1e})")
    lr, eq, dm = b["live_rows"], b["enum_qp"], b["dask_malloc"]
    print(f"live rows K={lr['trajectories']}: CPU ×{lr['speedup_cpu']:.2f} (identical: {lr['identical']})")
    if "speedup" in eq:
        print(f"enum QP B={eq['states']}: ×{eq['speedup']:.1f} (max |Δu| {eq['max_abs_u_difference']:.1e})")
    print(f"Dask malloc setting: ×{dm.get('speedup', float('nan')):.2f} slower with it")
    for name, u in b["user_logs"].items():
        if isinstance(u, dict):
            c = u["calibration"]
            print(
                f"{name} from {b['user_logs']['transitions']} logged transitions: collect+fit {u['collect_fit_seconds']:.1f} s, "
                f"run {u['run_seconds']:.1f} s, {u['cells']} cells ({u['cells_per_dim']}/axis), "
                f"max excess {c['max_excess']:.1e}"
            )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
