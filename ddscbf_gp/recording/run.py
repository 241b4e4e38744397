"""A recording of one experiment run (:func:`record_run`): safe set, training data, GP field and the
trajectories of every method."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .recorder import Recorder

__all__ = ["record_run"]


def record_run(run, path, *, max_trajectories: int | None = None) -> Path:
    """A recording of an :class:`~ddscbf_gp.experiments.ExperimentRun`: safe set, training data, the GP
    mean and margin band over C, and per method the recorded trajectories with h(t), u(t), exits and fallbacks."""
    import torch

    if run.system.barriers:  # several barriers (or one of degree 2): their level sets, per-constraint events
        from .barriers import record_barrier_run

        return record_barrier_run(run, path, max_trajectories=max_trajectories)
    exp, system = run.experiment, run.system
    rid = f"{exp.name}-seed{exp.seed}-noise{exp.noise_scale:g}"
    box = system.dynamics.domain
    with Recorder(path, recording_id=rid, name=exp.name) as rec:
        rec.safe_set(
            system.barrier.boundary_lines(), domain_box=(np.array(box.low[:2]), np.array(box.high[:2]))
        )
        if run.dataset is not None:  # runs of the CBF/SCBF alone collect no data
            rec.training_points(run.dataset.points.numpy(), run.dataset.estimates.numpy())
        if run.gp is not None and system.n == 2:
            grid = system.margin_grid(seed=exp.seed)
            pred = run.gp.predict(grid)
            band = run.margin.pointwise(grid) if run.margin is not None else torch.zeros_like(pred.mean)
            true = system.oracle.delta(grid, system.barrier) if system.oracle is not None else None
            rec.gp_field(
                grid.numpy(),
                pred.mean.numpy(),
                band.numpy(),
                true_delta=None if true is None else true.numpy(),
            )
        for method, res in run.results.items():
            if res.paths is None:
                continue
            R = res.paths.shape[0] if max_trajectories is None else min(max_trajectories, res.paths.shape[0])
            steps = np.where(np.isfinite(res.exit_time[:R]), np.round(res.exit_time[:R] / res.dt), -1).astype(
                int
            )
            fb = None if res.fallback_paths is None else res.fallback_paths[:R]
            rec.trajectories(
                method, res.paths[:R], res.h_paths[:R], res.u_paths[:R], res.dt, exit_steps=steps, fallback=fb
            )
        summary = run.summary()
        for method, m in summary["methods"].items():
            rec.text(
                f"{method}: safe rate {100 * m['safe_rate']:.1f}% (95% CI {100 * m['ci95'][0]:.1f}–{100 * m['ci95'][1]:.1f}%), "
                f"{m['fallbacks']} QP fallbacks",
                level="INFO",
            )
    return Path(path)
