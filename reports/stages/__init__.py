"""The report's units of work. Each takes a JSON-able spec, computes, and writes its cache entry.

They run in worker processes (one torch thread each: with 2 intra-op threads torch is 8–15× slower
on this project's small tensors, see DESIGN.md §5) or inline with ``--jobs 1``.

- ``pinned``: one pinned experiment at the report size: the run's summary, closed-loop behaviour
  per method, learned-Δ statistics, estimator statistics; optionally the arrays of Fig. 1/2 (every
  estimator's data, a GP per estimator, the MLP) and of Fig. 3 (phase portraits); its .rrd recording.
- ``sweep``: a pinned experiment at another noise scale (new data, new fits, new Monte Carlo).
- ``estimators``: the same experiment with the GP trained on the ``paper`` estimator and the MLP on
  ``quadratic_variation`` — with the pinned run, the 2×2 of learner {MLP, GP} × estimator {paper, QV}.
- ``verify``: one verification check.
- ``logs``: DDSCBF-GP from trajectory logs / Algorithm-1 data at one transition count (``reports/stages/logs.py``).
- ``mismatch``: one pendulum-mismatch experiment (the model's f is wrong, the drift error learned;
  ``reports/stages/mismatch.py``).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch

from ddscbf_gp.sde import named_seed

from ..cache import Unit

#: payload keys that are measurements of the run, not results (they differ between equal runs)
TIMING_KEYS = ("seconds", "cpu_seconds", "started", "worker", "torch_threads")
LEARNING_POINTS = 400  # validation points of Fig. 1/2 (the paper's "red dots")
PORTRAIT_TRAJECTORIES = 8  # trajectories per panel of Fig. 3


def resolve(spec: dict):
    """The Experiment of a spec: a pinned name plus overrides (top-level and dotted keys)."""
    from ddscbf_gp.experiments import load_experiment

    over = dict(spec.get("overrides", {}))
    if "methods" in over:
        over["methods"] = tuple(over["methods"])
    return load_experiment(spec["experiment"]).with_overrides(**over)


# -- measurements on a finished run ---------------------------------------------------------------


def behaviour(run) -> dict:
    """Per method, how much the filter holds the state away from what the nominal controller does.

    ``intervention``: time-average of |u − u_nom|₁ over the steps inside C, averaged over the
    recorded trajectories; ``final_dist``: mean ‖x(T)‖ over the trajectories that stayed safe
    (the nominal objective of Example 2 is the origin); ``recorded``: how many trajectories; for the
    unsafe trajectories the median exit time, the share that leave C in the first 10% of the horizon
    and their median h(x₀) (beside ``h0_median`` over all trajectories).
    """
    from ddscbf_gp.experiments import nominal_controller

    system = run.system
    nominal = nominal_controller(run.experiment, system)
    h0 = system.barrier.value(run.x0).numpy()
    out = {"h0_median": float(np.median(h0)), "sup_h": float(system.barrier.sup())}
    for name, res in run.results.items():
        row = {"mean_abs_u": float(res.mean_abs_u.mean()), "mean_min_h": float(res.min_h.mean())}
        safe = res.safe
        if (
            ~safe
        ).any():  # where the failures come from: how early they leave C and how close to ∂C they start
            row.update(
                {
                    "unsafe_exit_median": float(np.median(res.exit_time[~safe])),
                    "unsafe_early_fraction": float(np.mean(res.exit_time[~safe] <= 0.1 * res.horizon)),
                    "unsafe_h0_median": float(np.median(h0[~safe])),
                }
            )
        fin = np.linalg.norm(res.final_state[safe], axis=-1) if safe.any() else np.array([np.nan])
        row["final_dist"] = float(np.mean(fin))
        if res.paths is not None:
            R, T = res.u_paths.shape[:2]
            x = torch.as_tensor(res.paths[:, :-1].reshape(R * T, -1))
            u_nom = system.dynamics.inputs.clip(nominal(x)).numpy().reshape(R, T, -1)
            exit_step = np.where(np.isfinite(res.exit_time[:R]), np.round(res.exit_time[:R] / res.dt), T + 1)
            alive = np.arange(T)[None, :] < exit_step[:, None]
            gap = np.abs(res.u_paths - u_nom).sum(-1)
            per = (gap * alive).sum(1) / np.maximum(alive.sum(1), 1)
            row["intervention"] = float(per.mean())
            row["recorded"] = int(R)
        out[name] = row
    return out


def learned_stats(run) -> dict:
    """Over a dense grid of C: the true Δ, the GP mean and margin and the MLP, and their errors."""
    system = run.system
    grid = system.barrier.dense_points(4000, seed=run.experiment.seed)
    true = system.oracle.delta(grid, system.barrier)
    out = {
        "grid_points": int(grid.shape[0]),
        "true_mean": float(true.mean()),
        "true_min": float(true.min()),
        "true_max": float(true.max()),
    }
    for name, model in (("gp", run.gp), ("mlp", run.mlp)):
        if model is None:
            continue
        pred = model.predict(grid)
        err = (pred.mean - true).abs()
        row = {
            "mean_pred": float(pred.mean.mean()),
            "sup_error": float(err.max()),
            "mean_abs_error": float(err.mean()),
        }
        if name == "gp" and run.margin is not None:
            m = run.margin.pointwise(grid)
            row.update(
                {
                    "margin_global": float(run.margin.global_value),
                    "margin_mean": float(m.mean()),
                    "coverage": float((err <= m).double().mean()),
                }
            )
        out[name] = row
    return out


def estimator_stats(run) -> dict:
    """Per estimator at the N data points: error of Δ̃ against the true Δ, its SE, and the bias bound."""
    from ddscbf_gp.estimators import ESTIMATORS

    ds, system = run.dataset, run.system
    true = system.oracle.delta(ds.points, system.barrier)
    out = {
        "true_mean": float(true.mean()),
        "true_abs_max": float(true.abs().max()),
        "N": ds.N,
        "draws": ds.draws,
    }
    for e in ESTIMATORS:
        y, se = ds.estimate(e)
        err = y - true
        N = err.numel()
        mean_err = float(err.mean())
        out[e] = {
            "mean_error": mean_err,  # the bias, averaged over the points
            "mean_error_se": float(se.pow(2).mean().sqrt()) / math.sqrt(N),
            "mean_se": float(se.mean()),
            "rmse": float(err.pow(2).mean().sqrt()),
            "max_abs_error": float(err.abs().max()),
            "bias_bound_mean": float(ds.bias_paper.mean()) if e == "paper" else 0.0,
            "snr": float((true.abs() / se).median()),
        }
    return out


def learning_arrays(run, axis: int) -> dict[str, np.ndarray]:
    """Fig. 1/2: every estimator's data with SEs, and at validation points the true Δ, a GP (mean and
    margin) fitted to each estimator's data, and the paper's MLP (trained on the ``paper`` data)."""
    from ddscbf_gp.estimators import ESTIMATORS
    from ddscbf_gp.experiments import fit_models

    exp, system, ds = run.experiment, run.system, run.dataset
    V = system.barrier.sample(
        LEARNING_POINTS, torch.Generator().manual_seed(named_seed(exp.seed, "learning-points"))
    )
    arr = {
        "X": ds.points.numpy(),
        "V": V.numpy(),
        "axis": np.array(axis),
        "true_X": system.oracle.delta(ds.points, system.barrier).numpy(),
        "true_V": system.oracle.delta(V, system.barrier).numpy(),
        "mlp_V": run.mlp.predict(V).mean.numpy(),
    }
    for e in ESTIMATORS:
        y, se = ds.estimate(e)
        arr[f"y_{e}"], arr[f"se_{e}"] = y.numpy(), se.numpy()
        if e == exp.data.estimator:
            gp, margin = run.gp, run.margin
        else:  # the library's own fit (GP + margin) on this estimator's data; its MLP is not used, so 1 epoch
            gp, margin, _ = fit_models(
                exp.with_overrides(**{"data.estimator": e, "mlp.epochs": 1}), system, ds.with_estimator(e)
            )
        arr[f"gp_{e}"] = gp.predict(V).mean.numpy()
        arr[f"margin_{e}"] = margin.pointwise(V).numpy()
        arr[f"margin_global_{e}"] = np.array(margin.global_value)
    return arr


def portrait_arrays(run, count: int) -> dict[str, np.ndarray]:
    """Fig. 3: (a) the nominal controller alone and (b) CLF+CBF on the noise-free system (b = 0),
    (c) CBF and (d) DDSCBF-GP under noise (the recorded paths of the run), from the same initial states:
    the first ``count // 2`` whose CBF run left C under noise and the first ones whose CBF run stayed safe."""
    from ddscbf_gp.experiments import nominal_controller
    from ddscbf_gp.filters import make_filter
    from ddscbf_gp.montecarlo import rollout

    exp, system = run.experiment, run.system
    cbf_safe = run.results["cbf"].safe
    unsafe = np.flatnonzero(~cbf_safe)[: count // 2]
    idx = np.sort(np.concatenate([unsafe, np.flatnonzero(cbf_safe)[: count - unsafe.size]]))
    x0 = run.x0[torch.as_tensor(idx)]
    nominal = nominal_controller(exp, system)
    arr = {}
    policies = {
        "a": lambda x: system.dynamics.inputs.clip(nominal(x)),
        "b": make_filter("cbf", system, nominal, exp.filter),
    }
    for panel, pol in policies.items():
        res = rollout(system, pol, x0, dt=exp.dt, horizon=exp.horizon, seed=0, record=idx.size, noise=False)
        arr[f"paths_{panel}"], arr[f"exit_{panel}"] = res.paths, res.exit_time
    for panel, method in (("c", "cbf"), ("d", "ddscbf-gp")):
        res = run.results[method]
        arr[f"paths_{panel}"], arr[f"exit_{panel}"] = res.paths[idx], res.exit_time[idx]
    lines = system.barrier.boundary_lines()
    arr["boundary"] = np.concatenate([np.vstack([ln, np.full((1, 2), np.nan)]) for ln in lines])
    box = system.dynamics.domain
    arr["box"] = np.array([box.low[:2], box.high[:2]], dtype=float)
    arr["dt"] = np.array(exp.dt)
    arr["index"] = idx
    return arr


# -- the units ------------------------------------------------------------------------------------


def _pinned(spec: dict, unit: Unit):
    from ddscbf_gp.experiments import run_experiment
    from ddscbf_gp.recording import record_run

    exp = resolve(spec)
    run = run_experiment(exp, record=exp.trajectories)
    payload = {
        "summary": run.summary(),
        "behaviour": behaviour(run),
        "learned": learned_stats(run),
        "estimators": estimator_stats(run),
    }
    arrays = {}
    if spec.get("learning_axis") is not None:
        arrays.update(learning_arrays(run, spec["learning_axis"]))
    if spec.get("portrait"):
        arrays.update({f"portrait_{k}": v for k, v in portrait_arrays(run, PORTRAIT_TRAJECTORIES).items()})
    if spec.get("rrd"):
        record_run(run, unit.rrd, max_trajectories=spec["rrd"])
    return payload, arrays


def _sweep(spec: dict, unit: Unit):
    from ddscbf_gp.experiments import run_experiment

    run = run_experiment(resolve(spec))
    return {"summary": run.summary(), "learned": learned_stats(run)}, None


def _estimators(spec: dict, unit: Unit):
    from ddscbf_gp.experiments import run_experiment

    exp = resolve(spec)
    run = run_experiment(exp, record=exp.trajectories)
    return {"summary": run.summary(), "behaviour": behaviour(run), "learned": learned_stats(run)}, None


#: the verification Context of each (experiment, quick, seed) in this worker process (see :func:`_verify`)
_CONTEXTS: dict[tuple, object] = {}


def _verify(spec: dict, unit: Unit):
    """One check, on the worker's Context of its (experiment, size, seed).

    The checks of one experiment share that Context, as ``ddscbf-gp check`` runs them: its cache holds what
    several checks need — the experiment's dataset and GP fit (``verification.checks._common.fitted``), test
    points, grids — each drawn from a stream named by what it is, not by the check that asks first, so a
    check's result is the same whichever checks ran before it in the process; the collect and the fit are paid
    once per worker instead of once per check."""
    import sys

    from verification import REGISTRY, Context, run_checks

    key = (spec["experiment"], bool(spec["quick"]), int(spec["seed"]))
    if key not in _CONTEXTS:
        _CONTEXTS[key] = Context.build(spec["experiment"], quick=spec["quick"], seed=spec["seed"])
    ctx = _CONTEXTS[key]
    (res,) = run_checks([spec["check"]], context=ctx)
    doc = (sys.modules[REGISTRY[spec["check"]].__module__].__doc__ or "").strip().split("\n\n")[0]
    return {"check": res.to_dict(), "doc": " ".join(doc.split()), "experiment": spec["experiment"]}, None


def _logs(spec: dict, unit: Unit):
    from . import logs as logs_stage

    exp = logs_stage.logs_experiment(
        noise_scale=spec["noise_scale"],
        source=spec.get("source", "rollouts"),
        transitions=spec.get("transitions", 10_000),
        target=spec.get("target", "sigma"),
        trajectories=spec["trajectories"],
        system=spec.get("system", "pendulum"),
    )
    if spec["part"] == "baselines":
        return logs_stage.baselines(exp), None
    if spec["part"] == "second-barrier":
        return logs_stage.second_barrier(exp), None
    if spec["part"] == "margin-price":
        return logs_stage.margin_price(exp, learned=tuple(spec.get("learned", ()))), None
    return logs_stage.learned_run(
        exp, margins=tuple(spec.get("margins", logs_stage.MARGINS)), figure=spec.get("figure", False)
    )


def _obstacles(spec: dict, unit: Unit):
    from .obstacles import compute  # several barriers

    return compute(spec, unit)


def _mismatch(spec: dict, unit: Unit):
    from .mismatch import compute  # the plant whose drift the model gets wrong

    return compute(spec, unit)


def _efficiency(spec: dict, unit: Unit):
    """One task of the report's reduced data-efficiency sweep: the sweep's own worker function and payload."""
    from ddscbf_gp.sweeps import run_task

    res = run_task({**spec["task"], "key": unit.key, "config": spec["config"], "system_file": None})
    if not res["ok"]:
        raise RuntimeError(res["error"])
    return res["payload"], None


COMPUTE = {
    "pinned": _pinned,
    "sweep": _sweep,
    "estimators": _estimators,
    "verify": _verify,
    "obstacles": _obstacles,
    "logs": _logs,
    "mismatch": _mismatch,
    "efficiency": _efficiency,
}


def init_worker(threads: int = 1) -> None:
    torch.set_num_threads(threads)
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def unit_task(spec: dict, cache_dir: str) -> dict:
    """:func:`run_unit` as a task that never raises: ``{"payload": ...}`` or ``{"error": "Type: message"}``."""
    init_worker()
    try:
        return {"payload": run_unit(spec, cache_dir)}
    except Exception as exc:  # noqa: BLE001 - reported, the build fails at the end
        return {"error": f"{type(exc).__name__}: {exc}"}


def run_unit(spec: dict, cache_dir: str) -> dict:
    """Compute one unit and write its cache entry (arrays and recording first, the JSON last)."""
    import os
    import socket

    unit = Unit(cache_dir, spec)
    started, t, c = time.time(), time.perf_counter(), time.process_time()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        payload, arrays = COMPUTE[spec["stage"]](spec, unit)
    msgs = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
    payload["warnings"] = msgs[:20]
    payload["seconds"] = time.perf_counter() - t  # wall
    payload["cpu_seconds"] = time.process_time() - c  # this worker process's CPU time (all its threads)
    payload["started"] = started  # Unix time: build.json places the unit on its worker's timeline
    payload["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    payload["torch_threads"] = torch.get_num_threads()
    return unit.save(payload, arrays)
