"""The report's ``mismatch`` stage: the pendulum whose model f is wrong (``pendulum-mismatch``).

Two units, each one experiment at the report size: ``pendulum-mismatch`` (Algorithm-1 data, Δ-mode GP, the
drift error learned from the same transitions) and ``pendulum-mismatch-logs`` (logged rollouts, Σ-mode).

Payload: the run's summary (every method's safe rate with its Wilson interval, the paired differences to the
full ``oracle`` and to SCBF, the per-trajectory safe flags, QP fallbacks, timings), ``plant`` (the payload and
friction the model lacks), ``drift`` (per state coordinate the learner's decision — declared zero, dropped or
learned — with its χ² statistic, p-value, level, the bound a dropped row pays (its kind, sup over C, and the
Bonferroni U_i); the learned rows' own global margins), ``margins`` (the Δ/Σ margin's and the drift margin's global value sup over C of the barrier
h, and the confidence each gets) and ``evaluation`` (the learned drift against the true one on a grid of C,
:func:`true_drift_error`, the only reader of the truth here). Arrays (the unit with ``figure``, for
:mod:`reports.figures.mismatch`): d and d̂ of the figure's row on a regular grid of the state box (NaN outside C),
its drift margin, the slice at ω = 0 and the data points.
"""

from __future__ import annotations

import numpy as np
import torch

STATE_NAMES = ("θ", "ω")  # the pendulum's state coordinates
FIGURE_ROW = 1  # ω: the only non-zero row of d (the kinematic row θ̇ = ω is exact)
FIGURE_CELLS = 81  # grid points per axis of the figure
EVAL_POINTS = 4000  # dense points of C for the evaluation statistics


def true_drift_error(system, x: torch.Tensor) -> torch.Tensor:
    """Evaluation point: the plant's true drift error ``d(x) = f_true(x) − f(x)`` ``(B, n)`` — read only to
    compare the learned d̂ with it (statistics and the figure), never to learn or to control."""
    return system.oracle.drift_error(x)


def drift_payload(run) -> dict:
    """Per state coordinate the drift learner's decision and its numbers (from the model, no truth)."""
    drift, n = run.drift, run.system.n
    rows = []
    for i in range(n):
        t = dict(drift.tests.get(i, {}))
        rows.append(
            {
                "row": i,
                "name": STATE_NAMES[i] if i < len(STATE_NAMES) else f"x{i + 1}",
                "decision": t.get("decision"),
                **{
                    k: t.get(k)
                    for k in ("chi2", "df", "p_value", "level", "upper_bound", "effect_bound", "z", "bound")
                },
                "bound_sup": float(drift.row_bound(i, drift.grid).max()) if len(drift.grid) else None,
                "margin_kind": str(getattr(drift.margins[i].kind, "value", drift.margins[i].kind))
                if i in drift.margins
                else None,
                "margin_global": float(drift.margins[i].global_value) if i in drift.margins else None,
            }
        )
    dropped = sorted(int(k) for k, t in drift.tests.items() if t.get("decision") == "dropped")
    return {"learned": list(drift.learned), "dropped": dropped, "rows": rows}


def margins_payload(run) -> dict:
    """The two parts of DDSCBF-GP's margin for the barrier h, each as its sup over C (the grid of the model)."""
    from ddscbf_gp.experiments.steps import drift_delta_share

    exp, system = run.experiment, run.system
    b = system.barrier
    return {
        "target": exp.gp.target,
        "kind": exp.gp.margin,
        "delta": exp.gp.delta,
        "delta_each": drift_delta_share(exp, system),  # the union bound: δ/(1 + tested rows of d)
        "tested_rows": len([r for r in run.drift.tests.values() if r.get("decision") != "declared zero"]),
        "delta_margin_global": float(run.margin.global_value),
        "drift_margin_global": float(run.drift.global_value(b.gradient, b.name)),
        "scope": exp.filter.margin_scope,
    }


def _eval_grid(run) -> torch.Tensor:
    return run.system.barrier.dense_points(EVAL_POINTS, seed=run.experiment.seed)


def evaluation(run, d_true: torch.Tensor, grid: torch.Tensor) -> dict:
    """The learned drift against the truth ``d_true`` at ``grid`` (points of C): per row sup |d|, sup |d − d̂|
    and the share of points where the row's margin covers the error; for h, sup |∇h·d|, sup |∇h·(d − d̂)| and
    the share where the drift margin m_d(x) covers it."""
    drift, b = run.drift, run.system.barrier
    d_hat = drift.mean(grid).detach().to(torch.float64)
    err = (d_true - d_hat).abs()
    rows = {}
    for i in range(run.system.n):
        m = drift.row_bound(i, grid)
        rows[str(i)] = {
            "sup_true": float(d_true[:, i].abs().max()),
            "sup_error": float(err[:, i].max()),
            "coverage": float((err[:, i] <= m).double().mean()),
        }
    grad = b.gradient(grid)
    eff_true = (grad * d_true).sum(-1)
    eff_hat, m_d = drift.terms(grid, grad)
    eff_err = (eff_true - eff_hat.detach()).abs()
    return {
        "grid_points": int(grid.shape[0]),
        "rows": rows,
        "sup_true_effect": float(eff_true.abs().max()),
        "sup_effect_error": float(eff_err.max()),
        "effect_coverage": float((eff_err <= m_d.detach()).double().mean()),
    }


def figure_arrays(run, truth) -> dict[str, np.ndarray]:
    """The figure's grids: ``truth(x)`` is :func:`true_drift_error` bound to the system."""
    system, drift = run.system, run.drift
    box = system.dynamics.domain
    i = FIGURE_ROW
    th = np.linspace(box.low[0], box.high[0], FIGURE_CELLS)
    om = np.linspace(box.low[1], box.high[1], FIGURE_CELLS)
    T, W = np.meshgrid(th, om, indexing="xy")
    x = torch.as_tensor(np.stack([T.ravel(), W.ravel()], -1), dtype=torch.float64)
    h = system.barrier.value(x).numpy()
    inside = h >= 0

    def grid(v):
        out = np.where(inside, v, np.nan)
        return out.reshape(T.shape).astype(np.float32)

    with torch.no_grad():
        d = truth(x)[:, i].numpy()
        dh = drift.mean(x)[:, i].detach().numpy()
        m = drift.row_bound(i, x).numpy()
    # the slice ω = 0 inside C
    ts = np.linspace(box.low[0], box.high[0], 401)
    xs = torch.as_tensor(np.stack([ts, np.zeros_like(ts)], -1), dtype=torch.float64)
    keep = system.barrier.value(xs).numpy() >= 0
    xs, ts = xs[torch.as_tensor(keep)], ts[keep]
    with torch.no_grad():
        s_true = truth(xs)[:, i].numpy()
        s_hat = drift.mean(xs)[:, i].detach().numpy()
        s_m = drift.row_bound(i, xs).numpy()
    X = run.dataset.points.numpy() if run.dataset is not None else np.zeros((0, system.n))
    return {
        "fig_theta": th,
        "fig_omega": om,
        "fig_h": h.reshape(T.shape).astype(np.float32),
        "fig_true": grid(d),
        "fig_hat": grid(dh),
        "fig_margin": grid(m),
        "fig_row": np.array(i),
        "slice_theta": ts,
        "slice_true": s_true,
        "slice_hat": s_hat,
        "slice_margin": s_m,
        "data_X": X.astype(np.float32),
    }


def plant(system) -> dict:
    """What the model's f lacks (the system's parameters) and the system's one-line description."""
    p = system.params
    return {
        "system": system.name,
        "description": system.description,
        "payload": p.get("payload"),
        "friction": p.get("friction"),
        "gravity_factor": 1.0 + float(p.get("payload", 0.0)),
        "noise_scale": p.get("noise_scale"),
    }


def compute(spec: dict, unit) -> tuple[dict, dict | None]:
    from ddscbf_gp.experiments import run_experiment

    from . import resolve

    exp = resolve(spec)
    run = run_experiment(exp)
    if run.drift is None:
        raise ValueError(f"{exp.name}: the mismatch stage needs gp.drift = 'learn'")
    summary = run.summary()
    grid = _eval_grid(run)
    payload = {
        "summary": summary,
        "plant": plant(run.system),
        "drift": drift_payload(run),
        "margins": margins_payload(run),
        "evaluation": evaluation(run, true_drift_error(run.system, grid), grid),
        "trajectories": int(run.x0.shape[0]),
        "source": exp.data.source,
    }
    arrays = None
    if spec.get("figure"):
        arrays = figure_arrays(run, lambda x: true_drift_error(run.system, x))
    return payload, arrays
