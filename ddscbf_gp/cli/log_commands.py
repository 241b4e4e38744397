"""CLI bodies for trajectory logs and Σ models, kept out of cli.py: `collect --source rollouts`,
`collect --from-log`, `fit --target sigma` and `fit` on a log."""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np

from ..errors import DataError


def _log_meta(path: Path) -> dict:
    if path.suffix.lower() == ".csv":
        raise DataError(
            f"data: {str(path)!r} is a CSV log; validate it first with `ddscbf-gp collect SYSTEM --from-log {path} --out log.npz`"
        )
    try:
        with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
            return json.loads(str(z["metadata"]))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise DataError(
            f"data: {str(path)!r} is not a trajectory log .npz ({type(exc).__name__}); write one with `collect --source rollouts` or `--from-log`"
        ) from exc


def collect_log_command(
    console,
    *,
    system,
    source,
    from_log,
    policy,
    exploration,
    episodes,
    episode_horizon,
    transitions,
    dt,
    seed,
    noise_scale,
    out,
    json_path,
) -> None:
    from ..data.logs import RolloutConfig, collect_rollouts, load_log
    from ..errors import ConfigError
    from ..provenance import atomic_write_json, provenance
    from ..systems import load_system

    sys_ = load_system(system, noise_scale=noise_scale)
    t0 = time.perf_counter()
    if from_log is not None:
        log = load_log(from_log, sys_)
        if transitions:
            log = log.truncate(transitions)
        cfg = {"from_log": str(from_log), "transitions": transitions}
    elif source == "rollouts":
        rc = RolloutConfig(
            episodes=episodes,
            episode_horizon=episode_horizon,
            dt=dt,
            policy=policy,
            exploration=exploration,
            transitions=transitions,
            seed=seed,
        )
        log = collect_rollouts(sys_, rc)
        cfg = rc.to_dict()
    else:
        raise ConfigError(
            f"source: got {source!r}, expected algorithm1 or rollouts (or give --from-log FILE)"
        )
    log = type(log)(**{**log.__dict__, "system": {**sys_.spec(), "spec": system}})
    log.save(out)
    secs = time.perf_counter() - t0
    kept = log.transitions(sys_).M
    console.print(
        f"log: {log.rows} rows, {log.episodes} episodes, {log.num_transitions} transitions ({kept} start in C ∩ X) "
        f"in {secs:.2f}s → {out}"
    )
    if json_path:
        atomic_write_json(
            json_path,
            {
                "rows": log.rows,
                "episodes": log.episodes,
                "transitions": log.num_transitions,
                "transitions_in_C": kept,
                "seconds": secs,
                "system": system,
                "noise_scale": noise_scale,
                "config": cfg,
                "out": str(out),
                "provenance": provenance(),
            },
        )


def fit_log_command(
    console,
    *,
    data,
    target,
    kernel,
    margin,
    beta,
    delta,
    seed,
    out,
    json_path,
    cells_per_dim,
    noise_model,
    basis=None,
    drift="known",
    drift_structure=None,
    drift_bound="gp",
    max_cells=600,
) -> None:
    from ..data.logs import LOG_FORMAT, load_log
    from ..learned import learn
    from ..learners.cell_fit import DEFAULT_BASIS
    from ..learners.sigma import data_reach
    from ..margins import evaluate
    from ..provenance import atomic_write_json, provenance
    from ..systems import load_system

    data = Path(data)
    if not data.is_file():
        raise DataError(f"data: {str(data)!r} does not exist")
    meta = _log_meta(data)
    if meta.get("format") != LOG_FORMAT:
        raise DataError(
            f"data: {str(data)!r} is not a trajectory log (Σ-mode needs transitions e eᵀ); collect one with "
            "`collect SYSTEM --source rollouts` or `--from-log`, or use an experiment with [data] source = 'algorithm1'"
        )
    sysinfo = meta.get("system", {})
    spec = sysinfo.get("spec", sysinfo.get("name"))
    system = load_system(spec, noise_scale=sysinfo.get("params", {}).get("noise_scale", 1.0))
    log = load_log(data, system)
    basis = basis or DEFAULT_BASIS
    t0 = time.perf_counter()
    learned = learn(
        log,
        system=system,
        target=target,
        kernel=kernel,
        margin=margin,
        beta=beta,
        delta=delta,
        seed=seed,
        cells_per_dim=cells_per_dim,
        max_cells=max_cells,
        noise_model=noise_model,
        basis=basis,
        drift=drift,
        drift_structure=drift_structure,
        drift_bound=drift_bound,
    )
    fit_seconds = time.perf_counter() - t0
    learned.save(out)  # one bundle: `Shield(system, Learned.load(out))`, `run --model out`
    cells = learned.cells
    model, m = learned.delta_model(system)
    grid = system.margin_grid(seed=seed)
    reach = data_reach(
        grid,
        domain=system.dynamics.domain,
        cells_x=cells.x,
        cells_per_dim=cells.cells_per_dim,
        cells_count=cells.count,
    )
    ev = (
        evaluate(model, m, grid, system.oracle.delta(grid, system.barrier))
        if system.oracle is not None
        else None
    )
    console.print(
        f"{target}-mode GP on {cells.transitions} transitions ({cells.x.shape[0]} cells) in {fit_seconds:.2f}s → {out}; "
        f"{margin} margin for {system.barrier.name}: global {m.global_value:.3g}; C in cells with "
        f"≥ {reach['min_transitions']} transitions {100 * reach.get('fraction_reached', float('nan')):.1f}%"
        + (
            f"; c = {m.breakdown['c']:.3g}, claim: {m.breakdown['claim_text']}"
            if "claim" in m.breakdown
            else ""
        )
    )
    if ev:
        console.print(
            f"on {grid.shape[0]} grid points of C: sup|Δ−Δ̂| {ev['sup_error']:.3g} (sup|Δ| {ev['sup_abs_delta']:.3g}), "
            f"max excess over the margin {ev['max_excess']:.3g}, 2-sd coverage {100 * ev['coverage']['2sd']:.1f}%"
        )
    if json_path:
        atomic_write_json(
            json_path,
            {
                "target": target,
                "margin": margin,
                "global_margin": m.global_value,
                "margin_breakdown": m.to_dict(),
                "evaluation": ev,
                "reach": reach,
                "fit_seconds": fit_seconds,
                "transitions": cells.transitions,
                "cells": int(cells.x.shape[0]),
                "noise_model": noise_model,
                "basis": basis,
                "drift": None if learned.drift is None else learned.drift.summary(),
                "kernel": kernel,
                "seed": seed,
                "data": str(data),
                "provenance": provenance(),
            },
        )
