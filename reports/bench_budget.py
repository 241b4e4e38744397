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

ROOT = Path(__file__).resolve().parent.parent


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


def bench_budget(sz, timed) -> dict:
    """The ``budget`` stage of :mod:`reports.bench` (see the module docstring)."""
    return {
        "report": bench_report(sz.budget_report_size),
        "verify_context": bench_verify_context(sz.budget_experiment, sz.budget_checks, sz.budget_verify_size),
        "psi_hessian": bench_psi_hessian(
            timed, sz.budget_hessian_states, sz.budget_hessian_points, sz.budget_hessian_repeats
        ),
    }


def main(argv: list[str] | None = None) -> int:
    """Only this stage: ``python -m reports.bench_budget [--quick] [--out FILE]``."""
    import argparse

    from ddscbf_gp.provenance import atomic_write_json, provenance
    from reports.bench import Sizes, machine_info, timed

    ap = argparse.ArgumentParser(prog="python -m reports.bench_budget")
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
    print(
        f"ψ̂ Hessian B={h['states']}: ×{h['speedup']:.1f} (max rel diff {h['max_rel_difference']:.1e}); wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
