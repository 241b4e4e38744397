"""Rerun recordings of runs on systems with barriers (an :class:`ddscbf_gp.experiments.ExperimentRun` whose
system has ``barriers``; :func:`ddscbf_gp.recording.record_run` sends them here).

Uses :class:`ddscbf_gp.recording.Recorder` (the module that talks to rerun). The phase plane shows the
first two state coordinates (for ``obstacles`` the positions): the zero level sets of the barriers that
depend only on those coordinates (the discs), the state box, the training points, the goal when the
system declares one, and per method the recorded trajectories with ``min_j h_j(X_t)`` and ``u(t)``,
exits and QP fallbacks; one text line per method with its safe rate, which barrier each unsafe
trajectory hit first, and the per-constraint fallbacks (and slacks in elastic mode).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .recorder import Recorder

__all__ = ["record_barrier_run", "plane_boundaries"]


def plane_boundaries(system, *, resolution: int = 241) -> dict[str, np.ndarray]:
    """Per barrier that depends only on the first two coordinates: its zero level set ``(M, 2)`` in that plane
    (NaN rows separate pieces), traced on a grid of the box with the other coordinates at their box centre."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import pyplot as plt

    box = system.dynamics.domain
    lo, hi = np.asarray(box.low, float), np.asarray(box.high, float)
    xs, ys = np.linspace(lo[0], hi[0], resolution), np.linspace(lo[1], hi[1], resolution)
    X, Y = np.meshgrid(xs, ys)
    base = torch.as_tensor(np.tile((lo + hi) / 2, (X.size, 1)))
    base[:, 0], base[:, 1] = torch.as_tensor(X.ravel()), torch.as_tensor(Y.ravel())
    other = base.clone()
    other[:, 2:] = torch.as_tensor(
        lo[2:] + 0.25 * (hi[2:] - lo[2:])
    )  # a second slice of the other coordinates
    out = {}
    fig = plt.figure()
    try:
        for spec in system.barriers:
            v = spec.h(base).numpy()
            if not np.allclose(v, spec.h(other).numpy()):
                continue  # depends on more than the plane: no single curve to draw
            cs = plt.contour(X, Y, v.reshape(X.shape), levels=[0.0])
            pieces = [seg for seg in cs.allsegs[0] if len(seg) > 1]
            if pieces:
                out[spec.name] = np.concatenate([np.vstack([p, np.full((1, 2), np.nan)]) for p in pieces])
    finally:
        plt.close(fig)
    return out


def record_barrier_run(run, path, *, max_trajectories: int | None = None) -> Path:
    """Write the recording of a run with barriers to ``path`` (see the module docstring)."""
    exp, system = run.experiment, run.system
    rid = f"{exp.name}-seed{exp.seed}-noise{exp.noise_scale:g}"
    box = system.dynamics.domain
    summary = run.summary()
    with Recorder(path, recording_id=rid, name=exp.name) as rec:
        lines = [np.asarray(v) for v in plane_boundaries(system).values()]
        parts = [p for ln in lines for p in np.split(ln, np.flatnonzero(np.isnan(ln[:, 0]))) if len(p) > 1]
        parts = [p[np.isfinite(p[:, 0])] for p in parts]
        rec.safe_set(parts, domain_box=(np.array(box.low[:2]), np.array(box.high[:2])))
        goal = system.params.get("goal")
        if goal is not None:
            rec.training_points(np.asarray([goal], dtype=float), entity="world/goal")
        for method, res in run.results.items():
            if res.paths is None:
                continue
            R = res.paths.shape[0] if max_trajectories is None else min(max_trajectories, res.paths.shape[0])
            steps = np.where(np.isfinite(res.exit_time[:R]), np.round(res.exit_time[:R] / res.dt), -1)
            fb = None if res.fallback_paths is None else res.fallback_paths[:R]
            rec.trajectories(
                method,
                res.paths[:R],
                res.h_paths[:R],
                res.u_paths[:R],
                res.dt,
                exit_steps=steps.astype(int),
                fallback=fb,
            )
        for method, m in summary["methods"].items():
            hits = ", ".join(f"{k} {v}" for k, v in m["first_violated"].items() if v)
            filt = m["filter"]
            fbc = ", ".join(f"{k} {v}" for k, v in filt["fallback_by_constraint"].items() if v)
            slack = filt.get("slack_active")
            text = (
                f"{method}: safe rate {100 * m['safe_rate']:.1f}% (95% CI {100 * m['ci95'][0]:.1f}–"
                f"{100 * m['ci95'][1]:.1f}%); first hit: {hits or 'none'}; {filt['fallback']} QP fallbacks"
                + (f" ({fbc})" if fbc else "")
            )
            if slack is not None:
                text += "; slack active: " + ", ".join(f"{k} {v}" for k, v in slack.items())
            rec.text(text, level="INFO")
    return Path(path)
