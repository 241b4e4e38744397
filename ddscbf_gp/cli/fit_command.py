"""The ``fit`` command: a GP (Δ- or Σ-mode, with its margin) from recorded transitions, trajectory logs or
Algorithm-1 data, saved as one bundle."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.markup import escape

from ..errors import DDSCBFError
from .app import app, check_outputs, console, fail, interruptible, warnings_to_console
from .system_commands import SYSTEM_OPTION_HELP, resolve_system


def _rows(spec: str | None):
    """``"1,3"`` → ``(1, 3)`` (a one-line error on anything else); ``None`` stays ``None``."""
    if spec is None:
        return None
    try:
        return tuple(int(v) for v in spec.split(",") if v.strip())
    except ValueError:
        fail(
            DDSCBFError(
                f"drift-structure: got {spec!r}, expected comma-separated state indices, e.g. 1 or 0,2"
            )
        )


@app.command()
@interruptible
def fit(
    data: Path = typer.Argument(..., help="dataset .npz from `collect`"),
    learner: str = typer.Option("gp", help="gp | gp-sparse | mlp"),
    kernel: str = typer.Option("rbf", help="rbf | matern52"),
    margin: str = typer.Option(
        "auto",
        help="auto (band for n ≤ 3, lederer-patched beyond) | band | lederer | lederer-patched | paper | beta | none",
    ),
    beta: float | None = typer.Option(
        None, help="β of the heuristic `beta` margin (unset: z_(1−δ), the one-sided pointwise bound)"
    ),
    delta: float = typer.Option(0.05, help="confidence 1 − δ of the margins"),
    estimator: str | None = typer.Option(None, help="re-estimate the data with this estimator first"),
    seed: int = typer.Option(0, min=0),
    optimizer: str = typer.Option("lbfgs", help="GP hyper-parameter optimiser: lbfgs | adam"),
    system_spec: str | None = typer.Option(None, "--system", help=SYSTEM_OPTION_HELP),
    out: Path = typer.Option(..., help="model file (.pt)"),
    json_path: Path | None = typer.Option(None, "--json"),
    target: str = typer.Option(
        "delta", help="delta | sigma (Σ = b bᵀ, any barrier; needs a trajectory log or --source data)"
    ),
    cells_per_dim: int = typer.Option(24, help="logs: aggregation cells per axis of X (the finest)"),
    max_cells: int = typer.Option(
        600,
        min=1,
        help="logs: the most occupied cells; a finer grid is coarsened to fit (the exact GP is O(C³))",
    ),
    noise_model: str = typer.Option("plugin", help="logs/Σ: plugin | empirical"),
    basis: str | None = typer.Option(
        None, help="explicit GP basis: none | linear | quadratic (default: quadratic on logs, none otherwise)"
    ),
    drift: str = typer.Option(
        "known", help="known | learn: learn the drift error f_true − f from the same transitions too"
    ),
    drift_structure: str | None = typer.Option(
        None, help="with --drift learn: the rows of f that may be wrong, comma-separated (e.g. 1); unset: all"
    ),
    drift_bound: str = typer.Option(
        "gp",
        help="with --drift learn: how a dropped row is still bounded: gp (a GP band) | bonferroni (per point)",
    ),
) -> None:
    """Fit a learner of Δ (or of Σ with --target sigma) and its margin — one bundle (Learned.load, Shield,
    run --model); with the oracle, evaluate on a grid of C."""
    from ..data.logs import LOG_FORMAT

    if target not in ("delta", "sigma"):
        fail(DDSCBFError(f"target: got {target!r}, expected delta or sigma"))
    if target == "sigma" or _is_log(data, LOG_FORMAT):
        from .log_commands import fit_log_command

        try:
            fit_log_command(
                console,
                data=data,
                target=target,
                kernel=kernel,
                margin=margin,
                beta=beta,
                delta=delta,
                seed=seed,
                out=out,
                json_path=json_path,
                cells_per_dim=cells_per_dim,
                max_cells=max_cells,
                noise_model=noise_model,
                basis=basis,
                drift=drift,
                drift_structure=_rows(drift_structure),
                drift_bound=drift_bound,
            )
        except DDSCBFError as exc:
            fail(exc)
        return
    from ..data import Dataset
    from ..learned import learn
    from ..margins import evaluate
    from ..provenance import atomic_write_json, provenance

    if learner not in ("gp", "gp-sparse", "mlp"):
        fail(DDSCBFError(f"learner: got {learner!r}, expected gp, gp-sparse or mlp"))
    try:
        check_outputs(out=out, json=json_path)
        from ..margins import check_margin_options

        check_margin_options(margin, delta=delta, beta=beta)  # before the (slow) fit
        ds = Dataset.load(data)
        if estimator:
            ds = ds.with_estimator(estimator)
        system = resolve_system(
            ds.system, system_spec, source=str(data), n=int(ds.points.shape[1]), p=int(ds.inputs.shape[1])
        )
        t0 = time.perf_counter()
        with warnings_to_console():
            learned = learn(
                ds,
                system=system,
                learner=learner,
                kernel=kernel,
                margin=margin,
                beta=beta,
                delta=delta,
                seed=seed,
                optimizer=optimizer,
                basis=basis,
                estimator=ds.estimator,
                drift=drift,
                drift_structure=_rows(drift_structure),
                drift_bound=drift_bound,
            )
        fit_seconds = time.perf_counter() - t0
        model, m = learned.model, learned.margin
        grid = system.margin_grid(seed=seed)
        learned.save(out)  # one bundle: Learned.load(out), Shield(system, learned), run --model
        ev = (
            evaluate(model, m, grid, system.oracle.delta(grid, system.barrier))
            if system.oracle is not None
            else None
        )
    except DDSCBFError as exc:
        fail(exc)
    console.print(
        f"{learner} ({kernel if learner != 'mlp' else '100-30'}) on {ds.N} points of {ds.estimator} data in "
        f"{fit_seconds:.2f}s → {out}; {margin} margin: global {m.global_value:.3g}"
        + (" [heuristic]" if m.heuristic else "")
        + (
            f"; c = {m.breakdown['c']:.3g}, claim: {m.breakdown['claim_text']}"
            if "claim" in m.breakdown
            else ""
        )
    )
    from ..experiments import fit_report

    conv = fit_report(model) if learner != "mlp" else None
    if conv:
        console.print(
            f"hyper-parameters ({conv['optimizer']}): {'converged' if conv['converged'] else 'NOT converged'} after "
            f"{conv['iterations']} iterations, {conv['failed_restarts']} of {conv['restarts']} restarts failed"
        )
    if ev is None:
        console.print(
            f"note: system {escape(system.name)} has no oracle (no b): the evaluation against the true Δ is skipped"
        )
    if ev:
        cov = ev["coverage"]
        console.print(
            f"on {grid.shape[0]} grid points of C: sup|Δ−μ| {ev['sup_error']:.3g} "
            f"({100 * ev['sup_error'] / ev['sup_abs_delta']:.1f}% of sup|Δ| = {ev['sup_abs_delta']:.3g}), "
            f"rmse {ev['rmse']:.3g}, coverage of |Δ−μ| ≤ m(x): {100 * cov['margin']:.1f}%"
        )
    if json_path:
        atomic_write_json(
            json_path,
            {
                "learner": learner,
                "margin": margin,
                "global_margin": m.global_value,
                "sup_error": ev["sup_error"] if ev else None,
                "rmse": ev["rmse"] if ev else None,
                "sup_abs_delta": ev["sup_abs_delta"] if ev else None,
                "coverage": {k: ev["coverage"].get(k) for k in ("margin", "1sd", "2sd", "3sd")}
                if ev
                else None,
                "fit_seconds": fit_seconds,
                "jitter_escalations": int(getattr(model, "jitter_escalations", 0)),
                "optimizer": optimizer if learner != "mlp" else None,
                "converged": conv["converged"] if conv else None,
                "iterations": conv["iterations"] if conv else None,
                "failed_restarts": conv["failed_restarts"] if conv else None,
                "neg_mll_per_point": conv["neg_mll_per_point"] if conv else None,
                "fit": conv,
                "estimator": ds.estimator,
                "kernel": kernel,
                "delta": delta,
                "beta": beta,
                "seed": seed,
                "margin_breakdown": m.to_dict(),
                "drift": None if learned.drift is None else learned.drift.summary(),
                "data": str(data),
                "provenance": provenance(),
            },
        )


def _is_log(path: Path, fmt: str) -> bool:
    """True when ``path`` is a trajectory log (.csv, or .npz whose metadata names ``fmt``)."""
    import json
    import zipfile

    import numpy as np

    if path.suffix.lower() == ".csv":
        return True
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["metadata"])).get("format") == fmt
    except (OSError, KeyError, ValueError, AttributeError, zipfile.BadZipFile):
        return False
