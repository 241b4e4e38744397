"""The report's ``obstacles`` unit: the multi-barrier experiment at the report size.

Payload: the run's summary (all four methods, Wilson intervals, paired differences to SCBF, first-hit
barrier per unsafe trajectory, per-constraint fallbacks and slacks) and the noise-free check (every
method's filter on the deterministic system from the same starts: which barriers are ever hit).
Arrays (for :mod:`reports.figures.obstacles`): the x–y paths of the first ``portrait`` trajectories
per method under noise and of the nominal controller without noise, their exit times, the disc
boundaries, the goal and the start square. The unit also writes the run's rerun recording.
"""

from __future__ import annotations

import numpy as np
import torch

PORTRAIT = 40  # trajectories per method kept for the figure (and the first RRD of them for the recording)


def noise_free(run, count: int) -> dict:
    """Every method's filter on the noise-free system (b = 0) from the first ``count`` starts: unsafe count and first hits."""
    from ddscbf_gp.barriers import first_violated
    from ddscbf_gp.montecarlo import rollout

    exp, system = run.experiment, run.system
    x0 = run.x0[:count]
    out = {"trajectories": int(x0.shape[0])}
    for method, filt in run.filters.items():
        filt.reset_stats()
        res = rollout(system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=0, noise=False)
        hit = first_violated(system.barriers, torch.as_tensor(res.final_state))
        hit = torch.where(torch.as_tensor(res.safe), torch.full_like(hit, -1), hit)
        out[method] = {
            "unsafe": int((~res.safe).sum()),
            "first_violated": {s.name: int((hit == j).sum()) for j, s in enumerate(system.barriers)},
        }
    return out


def compute(spec: dict, unit) -> tuple[dict, dict]:
    from ddscbf_gp.experiments import run_experiment
    from ddscbf_gp.montecarlo import rollout
    from ddscbf_gp.recording import record_run
    from ddscbf_gp.recording.barriers import plane_boundaries

    from . import resolve

    exp = resolve(spec)
    R = min(int(spec.get("portrait", PORTRAIT)), exp.trajectories)
    run = run_experiment(exp, record=R)
    summary = run.summary()  # before the noise-free runs reset the filters' statistics
    if spec.get("rrd"):
        record_run(run, unit.rrd, max_trajectories=int(spec["rrd"]))
    system = run.system
    arrays: dict[str, np.ndarray] = {}
    for method, res in run.results.items():
        arrays[f"paths_{method}"] = res.paths[:R, :, :2].astype(np.float32)
        arrays[f"exit_{method}"] = res.exit_time[:R]
    nominal = rollout(
        system,
        lambda x: system.dynamics.inputs.clip(system.nominal(x)),
        run.x0[:R],
        dt=exp.dt,
        horizon=exp.horizon,
        seed=0,
        record=R,
        noise=False,
    )
    arrays["paths_nominal"] = nominal.paths[:, :, :2].astype(np.float32)
    arrays["exit_nominal"] = nominal.exit_time
    for name, line in plane_boundaries(system).items():
        arrays[f"boundary_{name}"] = line
    arrays["dt"] = np.array(exp.dt)
    arrays["goal"] = np.asarray(system.params.get("goal", [np.nan, np.nan]), dtype=float)
    arrays["box"] = np.array([system.dynamics.domain.low[:2], system.dynamics.domain.high[:2]], dtype=float)
    payload = {
        "summary": summary,
        "noise_free": noise_free(run, int(spec.get("noise_free", 100))),
        "portrait": R,
    }
    return payload, arrays
