"""Build the report: ``python -m reports.build [--fresh] [--size quick|full] [--only STAGE] [--out DIR] [--jobs N]``.

Stages (each a set of cached units, see :mod:`reports.stages`): ``pinned`` (the three pinned
experiments, with the data of Figs 1–3 and the recordings), ``sweep`` (noise ×3, ×10), ``estimators``
(the GP on paper-estimator data, the MLP on QV data), ``verify`` (every check), ``obstacles`` (the
multi-barrier experiment), ``logs`` (DDSCBF-GP from trajectory logs and Algorithm-1 data at equal transition
counts, Δ- and Σ-mode, :mod:`reports.stages.logs`), ``mismatch`` (pendulum-mismatch: the model's f is wrong and
the drift error is learned, from Algorithm-1 data and from logs, :mod:`reports.stages.mismatch`). ``--only record``
computes what the recordings need (pinned, verify, obstacles) and writes only reports/out/recordings/;
``--only report`` (the default) builds everything and writes report.html, report.md, results/,
figures/ and recordings/. A finished unit is reused unless ``--fresh``; the outputs are written
atomically, so an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from .cache import Unit, code_version

HERE = Path(__file__).resolve().parent
STAGES = ("pinned", "sweep", "estimators", "verify", "obstacles", "logs", "mismatch", "efficiency")
ONLY = (*STAGES, "record", "report")
NEEDS = {"record": ("pinned", "verify", "obstacles"), "report": STAGES}
SEED = 0
SWEEP = {"pendulum": (3.0, 10.0), "polynomial-s010": (3.0, 10.0)}
LEARNING_AXIS = {"pendulum": 0, "polynomial-s010": 1}  # Δ depends on θ (pendulum) and on x₂ (polynomial)
PORTRAIT = ("polynomial-s010",)
ESTIMATOR_RUNS = ("pendulum", "polynomial-s010")
VERIFY = ("pendulum", "polynomial-s010")
#: Checks the report runs once, at their --quick size, on the experiment named: ``band_coverage`` calibrates the band
#: on synthetic GP truths (it does not depend on the experiment); its full size (R = 2 000 per setting and 1 000
#: ML-II + Laplace refits, hours) is ``ddscbf-gp verify pendulum --check band_coverage``.
QUICK_CHECKS = {"band_coverage": "pendulum"}
#: Checks that run only on the named experiments instead of on :data:`VERIFY`: ``drift_coverage`` judges the
#: learned drift error, which is zero on the VERIFY systems (their f is the plant's), so there its "drift model
#: dropped" control cannot fail and the check is inconclusive by design. On pendulum-mismatch the drift row is
#: noise-free, d̂ is nearly exact and the "÷ 30" control can hold (inconclusive: the margin is that loose);
#: pendulum-mismatch-noisy observes the drift row with noise, where the check discriminates. The other checks
#: stay off both (the report's budget).
CHECK_EXPERIMENTS = {"drift_coverage": ("pendulum-mismatch", "pendulum-mismatch-noisy")}
#: the full build runs the degree-2 bound on ``obstacles`` (its two discs and the double-integrator wall) in place of
#: the wall alone on each VERIFY system (neither has a degree-2 barrier); the quick build keeps the wall (a minute less)
FULL_CHECK_EXPERIMENTS = {**CHECK_EXPERIMENTS, "degree2_bound": ("obstacles",)}
#: the margins of the logs units where the uniform margins are compared: the posterior-sampled band (the library's
#: defaults: Laplace hyper-parameters), the patched Lederer bound beside the original, the pointwise heuristic, none
UNIFORM_COMPARISON = ("band", "lederer-patched", "lederer", "beta", "none")
RRD_TRAJECTORIES = 20
OBSTACLES = "obstacles"  # the multi-barrier experiment: reports/obstacles_*.py
#: the experiments of the ``mismatch`` stage (reports/mismatch_*.py), one unit each; the first one's fit is the figure
MISMATCH = ("pendulum-mismatch", "pendulum-mismatch-logs")
SIZES = {
    "full": {
        "trajectories": None,
        # the budget of `make report` (≤ 10 min on a fresh 2-core clone, bootstrap included): the obstacles unit (four
        # methods, eight constraints, 800 steps) at K = 400 instead of its TOML's 1 000 (`ddscbf-gp run obstacles`
        # runs the 1 000; docs/decisions.md, "The report's budget"), and the strict certificate on the pendulum only
        # (on polynomial-s010 it is judged by tests/verification/test_checks.py and
        # `ddscbf-gp verify polynomial-s010 --check prob_bound_strict`)
        "obstacles_trajectories": 400,
        "verify_skip": (("polynomial-s010", "prob_bound_strict"),),
        "overrides": {},
        "sweep_trajectories": None,
        "verify_quick": False,
        "check_experiments": FULL_CHECK_EXPERIMENTS,
        # (system, noise scale, data source, transition counts, targets) of the logs stage, K = 1000
        # (Δ- and Σ-mode coincide when Σ has one non-zero entry and ∇²h is constant, as on both systems: Δ-mode only at
        # 10⁴ transitions; coverage at 10⁴ and 10⁵ on the pinned systems is the verification check sigma_coverage)
        # Δ-mode from logs equals Σ-mode on both systems (one Σ entry, constant ∇²h; shown on Algorithm-1 data at 10⁴);
        # noise ×10 only (at ×1 every margin is within its CI of the SCBF: the noise sweep shows that regime).
        # A sixth element: the unit's margins instead of reports.stages.logs.MARGINS — the uniform margins'
        # comparison (band, lederer-patched beside lederer, β·sd, none) where the numbers are
        "logs": (
            ("pendulum", 10.0, "rollouts", (10_000, 100_000), ("sigma",), UNIFORM_COMPARISON),
            ("pendulum", 10.0, "rollouts", (1_000,), ("sigma",)),
            ("pendulum", 10.0, "algorithm1", (10_000,), ("sigma", "delta")),
            ("pendulum", 10.0, "algorithm1", (1_000, 100_000), ("delta",)),
            ("polynomial", 10.0, "rollouts", (10_000,), ("sigma",), UNIFORM_COMPARISON),
        ),
        # (system, noise scale, trajectories, DDSCBF-GP margins) of the margin-price units: the oracle with the
        # Cramér–Rao margin and, on the same K states, DDSCBF-GP from 10⁴ logs
        "logs_price": (("pendulum", 10.0, 1000, ("beta",)), ("polynomial", 10.0, 1000, ())),
        "logs_trajectories": 1000,
        # the long variants (`make study`, see STUDY_NOTE): the 10⁶-transition logs unit, and the pendulum's
        # margin price at K = 5000 (±0.4 pp intervals) in place of the report's K = 1000
        # the reduced data-efficiency sweep of the report (its tasks are units of the `efficiency` stage), and
        # overrides of it (none at full size)
        "efficiency": ("data-efficiency-report.toml", {}),
        # overrides of the mismatch stage's experiments (beside `trajectories`; none at full size)
        "mismatch": {},
        "study_logs": (("pendulum", 10.0, "rollouts", (1_000_000,), ("sigma",), UNIFORM_COMPARISON),),
        "study_logs_price": (("pendulum", 10.0, 5000, ("beta",)),),
    },
    "quick": {
        "trajectories": 100,
        # the obstacles unit (a Σ model at each of 800 steps, 6 constraints) is the quick build's longest: its
        # 40 portrait trajectories are all the figure and the tests need
        "obstacles_trajectories": 40,
        # the certificates are a minute per system at any size (K = 500 per level, see the checks) and the Σ
        # coverage check the slowest of the rest: the quick build (the tests' report, which needs one unit of each
        # check) runs them on the pendulum only; test_verification judges the strict gate and sigma_coverage on
        # polynomial-s010, and the full build runs everything on both
        "verify_skip": (
            ("polynomial-s010", "prob_bound_strict"),
            ("polynomial-s010", "prob_bound_finite"),
            ("polynomial-s010", "sigma_coverage"),
        ),
        "overrides": {"data.points": 60, "data.draws": 5000, "mlp.epochs": 100, "gp.restarts": 1},
        "sweep_trajectories": 100,
        "verify_quick": True,
        "check_experiments": CHECK_EXPERIMENTS,
        "logs": (
            ("pendulum", 10.0, "rollouts", (10_000,), ("sigma",), UNIFORM_COMPARISON),
            ("pendulum", 10.0, "algorithm1", (10_000,), ("delta",)),
        ),
        "logs_price": (("pendulum", 10.0, 100, ("beta",)),),
        "logs_trajectories": 100,
        "efficiency": ("data-efficiency-report.toml", {"trajectories": 50, "cases": 2, "replicates": 2}),
        "mismatch": {
            "pendulum-mismatch": {"data.points": 60, "data.draws": 5000, "mlp.epochs": 100, "gp.restarts": 1},
            "pendulum-mismatch-logs": {"data.transitions": 10_000, "data.episodes": 600, "gp.restarts": 1},
        },
        "study_logs": (),
        "study_logs_price": (("pendulum", 10.0, 200, ("beta",)),),
    },
}
#: what `make study` adds to the report (the long variants of plan(size, study=True); read when present)
STUDY_NOTE = (
    "the 10⁶-transition logs unit and the pendulum's margin price at K = 5000 are long variants computed by "
    "`make study` (python -m reports.build --study, resumable); a plain build uses them when they are in the cache "
    "and otherwise its own reduced units (no 10⁶ row; the margin price at K = 1000)"
)
LOGS_FIGURE = ("pendulum", 10.0, "rollouts", 10_000, "sigma")  # the unit whose fit the logs figure shows
# Rough compute seconds per unit (one thread, full size): the longest are started first.
COST = {
    "verify/sup_error_vs_sigma": 45,
    "verify/prob_bound_strict": 40,
    "verify/prob_bound_finite": 45,
    "verify/degree2_bound": 75,
    "verify/gp_coverage": 25,
    "verify/sigma_coverage": 20,
    "verify/drift_coverage": 5,
    "verify/band_coverage": 40,
    "mismatch/pendulum-mismatch": 18,
    "mismatch/pendulum-mismatch-logs": 75,
    "pinned": 25,
    "sweep": 15,
    "estimators": 15,
    "verify": 10,
    "obstacles": 150,
    "logs": 15,
    "mismatch": 75,
    "efficiency": 6,
}

console = Console(stderr=True, highlight=False)


# -- the plan -------------------------------------------------------------------------------------


def plan(size: str, *, study: bool = False) -> list[dict]:
    """The units of a report of this size (specs: JSON-able, hashed into the cache keys).

    ``study``: only the long variants of ``make study`` (:data:`STUDY_NOTE`) instead, each marked
    ``"study": True``; a variant has the id of the report unit it replaces, or a new id."""
    from ddscbf_gp.experiments import PINNED, load_experiment
    from verification import REGISTRY

    from .stages import resolve

    sz = SIZES[size]
    specs = []
    logs_units: list[dict] = []

    def add(stage, uid, name, overrides, **extra):
        spec = {"stage": stage, "id": uid, "experiment": name, "overrides": overrides, "size": size, **extra}
        specs.append({**spec, "config": resolve(spec).to_dict()})  # logs units: see the end of plan()

    for name in PINNED:
        base = load_experiment(name)
        over = {"trajectories": sz["trajectories"] or base.trajectories, **sz["overrides"]}
        add(
            "pinned",
            name,
            name,
            over,
            learning_axis=LEARNING_AXIS.get(name),
            portrait=name in PORTRAIT,
            rrd=RRD_TRAJECTORIES,
        )
        for scale in SWEEP.get(name, ()):
            K = sz["sweep_trajectories"] or base.trajectories
            add(
                "sweep",
                f"{name}-x{scale:g}",
                name,
                {**over, "trajectories": K, "noise_scale": base.noise_scale * scale},
            )
        if name in ESTIMATOR_RUNS:
            add(
                "estimators",
                name,
                name,
                {
                    **over,
                    "data.estimator": "paper",
                    "mlp.estimator": "quadratic_variation",
                    "methods": ["scbf", "ddscbf-nn", "ddscbf-gp"],
                },
            )
    base = load_experiment(OBSTACLES)
    over = {
        "trajectories": sz.get("obstacles_trajectories") or sz["trajectories"] or base.trajectories,
        **sz["overrides"],
    }
    add("obstacles", OBSTACLES, OBSTACLES, over, rrd=RRD_TRAJECTORIES)
    for name in MISMATCH:
        base = load_experiment(name)
        over = {"trajectories": sz["trajectories"] or base.trajectories, **sz["mismatch"].get(name, {})}
        add("mismatch", name, name, over, figure=name == MISMATCH[0])
    for name in VERIFY:
        for check in REGISTRY:
            if (name, check) in sz.get("verify_skip", ()):
                continue
            if check not in QUICK_CHECKS and check not in sz["check_experiments"]:
                add("verify", f"{name}-{check}", name, {}, check=check, quick=sz["verify_quick"], seed=SEED)
    for check, names in sz["check_experiments"].items():
        for name in names:
            add("verify", f"{name}-{check}", name, {}, check=check, quick=sz["verify_quick"], seed=SEED)
    for check, name in QUICK_CHECKS.items():
        add("verify", f"{name}-{check}", name, {}, check=check, quick=True, seed=SEED)
    specs += efficiency_units(size)
    if study:
        specs.clear()
        logs_units = [
            {**u, "study": True}
            for u in _logs_units(sz["study_logs"], sz["study_logs_price"], baselines=False)
        ]
    else:
        logs_units += _logs_units(sz["logs"], sz["logs_price"], baselines=True)
    from .stages.logs import logs_experiment

    for u in logs_units:
        u = {"trajectories": sz["logs_trajectories"], **u}
        exp = logs_experiment(
            noise_scale=u["noise_scale"],
            source=u.get("source", "rollouts"),
            transitions=u.get("transitions", 10_000),
            target=u["target"],
            trajectories=u["trajectories"],
            system=u["system"],
        )
        specs.append({**u, "size": size, "experiment": exp.name, "config": exp.to_dict()})
    return specs


def _logs_units(rows, price_rows, *, baselines: bool) -> list[dict]:
    """Specs (before :func:`plan` adds the config) of the logs stage: one ``baselines`` unit per (system, noise)
    of ``rows`` (if ``baselines``, which also adds the second-barrier unit), one ``learned`` unit per (system,
    noise, source, M, target) of ``rows``, one ``margin-price`` unit per row of ``price_rows``."""
    units: list[dict] = []
    if baselines:
        for system, ns in sorted({row[:2] for row in rows}, key=lambda r: (r[0], -r[1])):
            units.append(
                {
                    "stage": "logs",
                    "id": f"{system}-x{ns:g}-baselines",
                    "part": "baselines",
                    "system": system,
                    "noise_scale": ns,
                    "target": "sigma",
                }
            )
    for system, ns, source, sizes, targets, *margins in rows:
        for M in sizes:
            for target in targets:
                units.append(
                    {
                        "stage": "logs",
                        "id": f"{system}-x{ns:g}-{source}-{M}-{target}",
                        "part": "learned",
                        "system": system,
                        "noise_scale": ns,
                        "source": source,
                        "transitions": M,
                        "target": target,
                        "figure": (system, ns, source, M, target) == LOGS_FIGURE,
                        **({"margins": list(margins[0])} if margins else {}),
                    }
                )
    for system, ns, k_price, learned in price_rows:
        units.append(
            {
                "stage": "logs",
                "id": f"{system}-x{ns:g}-margin-price",
                "part": "margin-price",
                "system": system,
                "noise_scale": ns,
                "target": "sigma",
                "transitions": 10_000,
                "trajectories": k_price,
                "learned": list(learned),
            }
        )
    if baselines:
        units.append(
            {
                "stage": "logs",
                "id": "pendulum-second-barrier",
                "part": "second-barrier",
                "system": "pendulum",
                "noise_scale": 10.0,
                "target": "sigma",
            }
        )
    return units


def efficiency_units(size: str) -> list[dict]:
    """The tasks of the report's reduced data-efficiency sweep (``SIZES[size]["efficiency"]``) as units of the
    ``efficiency`` stage: each runs :func:`ddscbf_gp.sweeps.run_task` and returns the sweep's result payload, so
    the section summarises them exactly as it summarises a ``make study`` folder."""
    from ddscbf_gp.sweeps import expand, load_sweep

    name, over = SIZES[size]["efficiency"]
    sweep = load_sweep(HERE / "sweeps" / name)
    if over:
        import dataclasses

        sweep = dataclasses.replace(
            sweep,
            overrides={
                **sweep.overrides,
                **({"trajectories": over["trajectories"]} if "trajectories" in over else {}),
            },
            cases=sweep.cases[: over.get("cases", len(sweep.cases))],
            replicates=over.get("replicates", sweep.replicates),
        )
    units = []
    for task in expand(sweep):
        cfg = task["config"]
        units.append(
            {
                "stage": "efficiency",
                "id": f"{task['experiment']}-N{cfg['data']['points']}-n{cfg['data']['draws']}-r{task['replicate']}",
                "experiment": task["experiment"],
                "size": size,
                "sweep": sweep.name,
                "task": {k: task[k] for k in ("experiment", "point", "replicate", "keep", "threads")},
                "config": cfg,
            }
        )
    return units


def with_study(specs: list[dict], long: list[dict], cache_dir: Path, *, compute: bool) -> tuple[list, dict]:
    """The report's units with the long variants of ``make study`` in place: each variant of ``long`` replaces
    the report unit of its stage and id (or joins the plan) when ``compute`` or when it is already in the cache,
    so a plain build reads what ``make study`` computed and otherwise keeps its own reduced unit.

    Returns ``(specs, {"stage/id": True if the variant is used, False if the reduced unit stands})``."""
    out = list(specs)
    index = {f"{s['stage']}/{s['id']}": i for i, s in enumerate(out)}
    used = {}
    for spec in long:
        key = f"{spec['stage']}/{spec['id']}"
        used[key] = compute or Unit(cache_dir, spec).done()
        if not used[key]:
            continue
        if key in index:
            out[index[key]] = spec
        else:
            out.append(spec)
    return out, used


def cost(spec: dict) -> float:
    if spec["stage"] == "logs":  # the closed loops grow with the horizon, collection and the fit with M
        k = spec["trajectories"] / 1000
        band = 30.0 if "band" in spec.get("margins", ()) else 0.0  # the band's construction (Laplace)
        return COST["logs"] * k * spec["config"]["horizon"] / 6.5 + 5e-5 * spec.get("transitions", 0) + band
    key = f"{spec['stage']}/{spec.get('check') or spec['id']}"  # a check's or a unit's own entry
    return COST.get(key, COST[spec["stage"]])


# -- running --------------------------------------------------------------------------------------


def _unit_task_star(item: tuple[dict, str]) -> dict:
    from .stages import unit_task

    return unit_task(*item)


def execute(
    specs: list[dict], cache_dir: Path, *, fresh: bool, jobs: int, scheduler: str | None = None
) -> tuple[dict, dict]:
    """Run (or reuse) every unit; returns ``({"stage/id": payload}, build log)``. Progress bar per stage.

    ``jobs`` > 1 runs the units as tasks on a Dask LocalCluster of ``jobs`` workers (or on the cluster
    at ``scheduler``); ``jobs == 1`` runs them inline. Both give the same payloads (timings aside).
    """
    from .stages import init_worker, unit_task

    t0, t0_unix = time.perf_counter(), time.time()
    units = {f"{s['stage']}/{s['id']}": Unit(cache_dir, s) for s in specs}
    payloads, log = {}, {"units": {}, "stages": {}, "stage_times": {}}
    pending = []
    for key, u in units.items():
        if not fresh and u.done():
            payloads[key] = u.load()
            log["units"][key] = {"status": "cached", **_unit_times(payloads[key])}
        else:
            pending.append(key)
    pending.sort(key=lambda k: -cost(units[k].spec))
    stages = [s for s in STAGES if any(u.stage == s for u in units.values())]
    errors = {}
    with Progress(
        TextColumn("{task.description:<11}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[note]}"),
        console=console,
    ) as prog:
        tasks, left, start = {}, {}, {}
        for s in stages:
            n = sum(u.stage == s for u in units.values())
            cached = sum(1 for k, u in units.items() if u.stage == s and k in payloads)
            tasks[s] = prog.add_task(s, total=n, completed=cached, note="")
            left[s], start[s] = n - cached, time.perf_counter()

        def finished(key, payload=None, error=None):
            s = units[key].stage
            if error is None:
                payloads[key] = payload
                log["units"][key] = {"status": "computed", **_unit_times(payload, t0_unix)}
            else:
                errors[key] = error
                log["units"][key] = {"status": "failed", "error": error}
            left[s] -= 1
            prog.advance(tasks[s])
            prog.update(tasks[s], note=key.split("/", 1)[1])
            if left[s] == 0:
                stage_summary(s)

        def stage_summary(s):
            keys = [k for k, u in units.items() if u.stage == s]
            done = [k for k in keys if k in payloads]
            computed = [k for k in done if log["units"][k]["status"] == "computed"]
            comp = sum(payloads[k]["seconds"] for k in computed)
            wall = time.perf_counter() - start[s] if computed else 0.0
            log["stage_times"][s] = {
                "units": len(keys),
                "computed": len(computed),
                "cached": len(done) - len(computed),
                "failed": sum(k in errors for k in keys),
                "compute_seconds": comp,  # the sum of its computed units' wall times
                "cpu_seconds": sum(payloads[k].get("cpu_seconds", 0.0) for k in computed),
                "wall_seconds": wall,  # from the build's start to the stage's last unit
                "cached_compute_seconds": sum(payloads[k]["seconds"] for k in done if k not in computed),
            }
            line = (
                f"{s}: {len(keys)} units, {len(keys) - len(computed) - len([k for k in keys if k in errors])} cached, "
                f"{len(computed)} computed ({comp:.1f} s of compute, {wall:.1f} s wall)"
                + (f", {sum(k in errors for k in keys)} FAILED" if any(k in errors for k in keys) else "")
            )
            log["stages"][s] = line
            prog.update(tasks[s], note="done")
            prog.console.print(f"[bold]stage[/] {line}")

        for s in stages:
            if left[s] == 0:
                stage_summary(s)
        if pending and not scheduler and (jobs <= 1 or len(pending) == 1):
            init_worker()
            for key in pending:
                res = unit_task(units[key].spec, str(cache_dir))
                finished(key, res.get("payload"), res.get("error"))
        elif pending:
            # The same path as `ddscbf-gp sweep`: a Dask LocalCluster (one process and one torch thread
            # per worker) or the cluster at --scheduler. Units write their files atomically (JSON last),
            # so an interrupted build loses no finished unit.
            from ddscbf_gp.sweeps import dashboard_link, dask_client, map_unordered

            with dask_client(scheduler=scheduler, workers=min(jobs, len(pending))) as client:
                dash = dashboard_link(client)
                if dash:
                    prog.console.print(f"[dim]dask dashboard {dash}[/]")
                items = [(units[k].spec, str(cache_dir)) for k in pending]
                for i, res in map_unordered(
                    client, _unit_task_star, items, [f"unit-{units[k].key}-{k}" for k in pending]
                ):
                    finished(pending[i], res.get("payload"), res.get("error"))
    log["compute_wall_seconds"] = time.perf_counter() - t0
    log["errors"] = errors
    log["critical_path"] = critical_path(log["units"], jobs=max(1, jobs))
    return payloads, log


def _unit_times(payload: dict, t0_unix: float | None = None) -> dict:
    """A unit's times for build.json: wall and CPU seconds as measured when it was computed, its worker and,
    for a unit computed by this build, its start and end in seconds after the build began."""
    out = {
        "wall_seconds": payload.get("seconds"),
        "cpu_seconds": payload.get("cpu_seconds"),
        "worker": payload.get("worker"),
    }
    if t0_unix is not None and payload.get("started") is not None:
        out["start"] = payload["started"] - t0_unix
        out["end"] = out["start"] + payload["seconds"]
    return out


def critical_path(units: dict, *, jobs: int) -> dict:
    """What bounds this build's wall time, from the build log's units (``{"stage/id": {...}}``).

    ``chain``: the units computed in this build on the worker that finished last, in order (the path that
    ended the compute phase: with units started longest-first, the wall time is this chain plus its idle gaps).
    ``longest_unit``: the unit with the largest wall time (cached ones by their recorded time), and
    ``lower_bound_seconds`` = max(that time, total compute / workers): no schedule on ``jobs`` workers of
    these units (at their recorded times) finishes faster; ``startup_seconds``: the wait before the first
    computed unit began. A fully cached build has an empty chain.
    """
    timed = {k: u for k, u in units.items() if u.get("wall_seconds") is not None}
    total = sum(u["wall_seconds"] for u in timed.values())
    longest = max(timed, key=lambda k: timed[k]["wall_seconds"], default=None)
    run = {k: u for k, u in timed.items() if u["status"] == "computed" and "end" in u}
    chain: list[str] = []
    if run:
        last = max(run, key=lambda k: run[k]["end"])
        chain = sorted(
            (k for k, u in run.items() if u["worker"] == run[last]["worker"]), key=lambda k: run[k]["start"]
        )
    return {
        "jobs": jobs,
        "chain": chain,
        "chain_compute_seconds": sum(run[k]["wall_seconds"] for k in chain),
        "chain_end_seconds": run[chain[-1]]["end"] if chain else 0.0,
        "longest_unit": longest,
        "longest_unit_seconds": timed[longest]["wall_seconds"] if longest else 0.0,
        "total_compute_seconds": total,
        "total_cpu_seconds": sum(u.get("cpu_seconds") or 0.0 for u in timed.values()),
        "lower_bound_seconds": max(timed[longest]["wall_seconds"] if longest else 0.0, total / max(jobs, 1)),
        # the time before the first computed unit started (the worker processes' start, imports, the plan)
        "startup_seconds": min((u["start"] for u in run.values()), default=0.0),
    }


# -- outputs --------------------------------------------------------------------------------------


def write_if_changed(path: Path, data: bytes) -> None:
    from ddscbf_gp.provenance import atomic_write_bytes

    if not (path.is_file() and path.read_bytes() == data):
        atomic_write_bytes(path, data)


def write_results(out: Path, specs: list[dict], payloads: dict, size: str) -> None:
    from ddscbf_gp.provenance import atomic_write_json

    keys = [k for k in (f"{s['stage']}/{s['id']}" for s in specs) if k in payloads]
    for key in keys:
        data = (json.dumps(payloads[key], indent=2, default=str) + "\n").encode()
        write_if_changed(out / "results" / f"{key.replace('/', '-', 1)}.json", data)
    index = {
        "size": size,
        "code_version": code_version(),
        "units": {
            k: {
                "file": f"{k.replace('/', '-', 1)}.json",
                "key": payloads[k]["key"],
                "seconds": payloads[k]["seconds"],
            }
            for k in keys
        },
    }
    atomic_write_json(out / "results" / "index.json", index)


def write_recordings(out: Path, cache_dir: Path, specs: list[dict], payloads: dict) -> list[Path]:
    """The runs' recordings (written by the pinned units) and one recording of each experiment's checks."""
    from verification import CheckResult, record_checks

    written = []
    for s in specs:
        if s["stage"] in ("pinned", "obstacles") and s.get("rrd"):
            u = Unit(cache_dir, s)
            if u.rrd.is_file():
                dest = out / "recordings" / f"{s['id']}.rrd"
                write_if_changed(dest, u.rrd.read_bytes())
                written.append(dest)
    by_exp: dict[str, list] = {}
    for s in specs:
        if s["stage"] == "verify" and f"verify/{s['id']}" in payloads:
            by_exp.setdefault(s["experiment"], []).append(payloads[f"verify/{s['id']}"])
    for name, checks in by_exp.items():
        rec = Unit(
            cache_dir, {"stage": "record", "id": f"verification-{name}", "checks": [c["key"] for c in checks]}
        )
        if not rec.done():
            results = []
            for c in (p["check"] for p in checks):
                results.append(CheckResult.from_dict(c))
            rid = f"verify-{name}-seed{SEED}-{checks[0]['spec']['size']}"
            record_checks(results, rec.rrd, recording_id=rid)
            rec.save({"seconds": 0.0})
        dest = out / "recordings" / f"verification-{name}.rrd"
        write_if_changed(dest, rec.rrd.read_bytes())
        written.append(dest)
    return written


def report_data(specs: list[dict], payloads: dict, cache_dir: Path, size: str) -> dict:
    from ddscbf_gp.experiments import PINNED, load_experiment
    from ddscbf_gp.systems import load_system

    exps, systems = {}, {}
    for name in PINNED:
        e = load_experiment(name)
        s = load_system(e.system, noise_scale=e.noise_scale)
        doc = (
            (getattr(s.nominal, "__doc__", None) or "")
            .strip()
            .split("\n")[0]
            .split(": ``(")[0]
            .replace("``", "")
        )
        gain = s.params.get("gain")
        nominal = f"u = −{gain:g}·m·g·l·θ" if gain is not None else (doc.rstrip(".") or "the system's own")
        exps[name] = e.to_dict()
        systems[name] = {
            "name": s.name,
            "description": s.description,
            "params": s.params,
            "domain": s.dynamics.domain.to_dict(),
            "inputs": s.dynamics.inputs.to_dict(),
            "sup_h": s.barrier.sup(),
            "nominal": nominal,
        }
    sz = SIZES[size]
    K = sz["trajectories"] or max(e["trajectories"] for e in exps.values())
    arrays = {
        f"{s['stage']}/{s['id']}": Unit(cache_dir, s).arrays()
        for s in specs
        if (s["stage"] in ("pinned", "obstacles") or (s["stage"] in ("logs", "mismatch") and s.get("figure")))
        and f"{s['stage']}/{s['id']}" in payloads
    }
    first = next((p for k, p in payloads.items() if k.startswith("pinned/")), None)
    study_dir = cache_dir.parent / "study"
    study: dict = {"folder": str(study_dir)}
    from .studies import data_efficiency as study_mod

    results = study_mod.load(study_dir) if (study_dir / "sweep.json").is_file() else []
    reduced = [payloads[k] for k in payloads if k.startswith("efficiency/")]
    if not results and reduced:  # no `make study` results: the report's own reduced sweep
        first_spec = next(s for s in specs if s["stage"] == "efficiency")
        study.update(
            {
                "name": first_spec["sweep"],
                "reduced": True,
                "tasks": sum(s["stage"] == "efficiency" for s in specs),
                "results": len(reduced),
                "code": code_version(),
                "summary": study_mod.summarise(reduced),
            }
        )
    elif results:
        manifest = json.loads((study_dir / "sweep.json").read_text())
        study.update(
            {
                "name": manifest["sweep"]["name"],
                "tasks": len(manifest["tasks"]),
                "results": len(results),
                "code": manifest["code"],
                "summary": study_mod.summarise(results),
            }
        )
    return {
        "study": study,
        "units": {
            k: payloads[k]
            for k in (
                f"{s['stage']}/{s['id']}" for s in sorted(specs, key=lambda s: STAGES.index(s["stage"]))
            )
            if k in payloads
        },
        "arrays": arrays,
        "experiments": exps,
        "systems": systems,
        "code_version": code_version(),
        "seed": SEED,
        "threads": (first or {}).get("torch_threads", 1),
        "provenance": (first or {}).get("summary", {}).get("provenance", {}),
        "size": {
            "name": size,
            "trajectories": K,
            "overrides": {"trajectories": K, **sz["overrides"]},
            "text": (
                "the pinned data sizes and K = 1000 trajectories per method"
                if size == "full"
                else f"K = {K} trajectories, {', '.join(f'{k} = {v}' for k, v in sz['overrides'].items())}, verification --quick"
            ),
            "sweep_text": (
                f"the sweep runs use K = {sz['sweep_trajectories'] or K} trajectories per method and the same data sizes as the pinned runs"
            ),
            "verify_text": f"{'--quick' if sz['verify_quick'] else 'full'} size, on {', '.join(VERIFY)}"
            + "".join(f"; {c} only on {', '.join(n)}" for c, n in sz["check_experiments"].items())
            + "".join(f"; {c} once, at its --quick size (synthetic truths)" for c in QUICK_CHECKS)
            + "".join(f"; not {c} on {n}" for n, c in sz.get("verify_skip", ()))
            + f", seed {SEED}",
        },
    }


def render(
    out: Path, specs: list[dict], payloads: dict, cache_dir: Path, size: str, study_used: dict | None = None
) -> dict:
    from .sections import Report, write

    t = time.perf_counter()
    data = report_data(specs, payloads, cache_dir, size)
    data["study_units"] = dict(study_used or {})
    rep = Report(data).build()
    for name, png in rep.figures.items():
        write_if_changed(out / "figures" / f"{name}.png", png)
    meta = {
        "title": "ddscbf-gp — data-driven stochastic CBFs with a GP-learned diffusion term: reproduction report",
        "subtitle": f"Size {size} · code version {code_version()} · seed {SEED} · "
        f"{len(payloads)} units of work · generated by python -m reports.build",
    }
    html, md = write(rep, meta)
    write_if_changed(out / "report.html", html.encode())
    write_if_changed(out / "report.md", md.encode())
    return {"figures": len(rep.figures), "seconds": time.perf_counter() - t, "html_bytes": len(html)}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reports.build", description=__doc__.split("\n\n")[0])
    ap.add_argument("--fresh", action="store_true", help="recompute every unit (ignore the cache)")
    ap.add_argument("--size", choices=tuple(SIZES), default="full")
    ap.add_argument(
        "--only", choices=ONLY, default="report", help="build only this stage (and what it needs)"
    )
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument(
        "--study",
        action="store_true",
        help="also compute the long variants of `make study` (the 10⁶-transition logs unit, the K = 5000 margin price)",
    )
    ap.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="Dask workers of the local cluster (1 process, 1 thread each); 1 = inline",
    )
    ap.add_argument(
        "--scheduler", default=None, help="run the units on the Dask scheduler at this address instead"
    )
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = args.out.resolve()
    cache_dir = out / "cache"
    specs, study_used = with_study(
        plan(args.size), plan(args.size, study=True), cache_dir, compute=args.study
    )
    stages = NEEDS.get(args.only, (args.only,))
    specs = [s for s in specs if s["stage"] in stages]
    console.print(
        f"[bold]reports.build[/] size={args.size} only={args.only} units={len(specs)} jobs={args.jobs} "
        f"code={code_version()} → {out}"
    )
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        payloads, log = execute(specs, cache_dir, fresh=args.fresh, jobs=args.jobs, scheduler=args.scheduler)
    except KeyboardInterrupt:
        done = sum(Unit(cache_dir, s).done() for s in specs)
        console.print(
            f"[yellow]interrupted[/]: {done} of {len(specs)} units are finished and cached; run again to resume"
        )
        return 130
    if log["errors"]:
        for k, e in log["errors"].items():
            console.print(f"[red]FAILED[/] {k}: {e}")
        return 1
    if args.only in ("record", "report"):
        t = time.perf_counter()
        recs = write_recordings(out, cache_dir, specs, payloads)
        log["stages"]["record"] = f"record: {len(recs)} recordings in {time.perf_counter() - t:.1f} s"
        console.print(f"[bold]stage[/] {log['stages']['record']}")
    if args.only == "report" or args.only in STAGES:
        write_results(out, specs, payloads, args.size)
    if args.only == "report":
        info = render(out, specs, payloads, cache_dir, args.size, study_used)
        log["stages"]["render"] = (
            f"render: {info['figures']} figures, report.html {info['html_bytes'] / 1e6:.1f} MB in {info['seconds']:.1f} s"
        )
        console.print(f"[bold]stage[/] {log['stages']['render']}")
    log.update(
        {
            "size": args.size,
            "only": args.only,
            "study_units": study_used,
            "fresh": args.fresh,
            "jobs": args.jobs,
            "code_version": code_version(),
            "wall_seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
    )
    from ddscbf_gp.provenance import atomic_write_json

    atomic_write_json(out / "build.json", log)
    console.print(
        f"[bold green]done[/] in {log['wall_seconds']:.1f} s → {out / 'report.html' if args.only == 'report' else out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
