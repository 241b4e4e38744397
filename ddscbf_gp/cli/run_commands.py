"""The commands that run the study: ``run`` (an experiment), ``verify`` (the checks), ``sweep`` (a Dask grid)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import ConfigError, DDSCBFError
from .app import app, check_outputs, console, fail, interruptible, warnings_to_console


def print_run_table(summary: dict, title: str) -> None:
    """The per-method table of a run, beside the paper's numbers."""
    table = Table(title=title)
    for col in ("method", "safe rate", "95% CI", "paper", "Δ vs scbf [95% CI]", "fallbacks", "mean |u|"):
        table.add_column(col, justify="right" if col != "method" else "left")
    for name, m in summary["methods"].items():
        paper = summary["paper"].get(name)
        d = m.get("diff_vs_scbf")
        table.add_row(
            name,
            f"{100 * m['safe_rate']:.1f}%",
            f"{100 * m['ci95'][0]:.1f}–{100 * m['ci95'][1]:.1f}%",
            "–" if paper is None else f"{paper:g}%",
            "–" if d is None else f"{100 * d[0]:+.1f} pp [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]",
            str(m["fallbacks"]),
            f"{m['mean_abs_u']:.3g}",
        )
    console.print(table)
    extra = [
        f"{name}: {m.get('nominal_fallbacks', 0)} nominal-controller fallbacks, {m.get('numerical_failures', 0)} numerical "
        "failures"
        for name, m in summary["methods"].items()
        if m.get("nominal_fallbacks") or m.get("numerical_failures")
    ]
    if extra:
        console.print("; ".join(extra), soft_wrap=True)


@app.command()
@interruptible
def run(
    experiment: str = typer.Argument(
        ..., help="pinned name (pendulum, polynomial-s010, polynomial-s015) or a TOML file"
    ),
    trajectories: int | None = typer.Option(None, help="K (default: the experiment's)"),
    seed: int | None = typer.Option(None, min=0),
    noise_scale: float | None = typer.Option(None, help="multiplies the system's noise (sweeps)"),
    estimator: str | None = typer.Option(None, help="estimator of the GP's training data"),
    qp: str | None = typer.Option(None, help="exact | piqp | cvxpy"),
    system: str | None = typer.Option(
        None, "--system", help="override the experiment's system (built-in name or file.py:factory)"
    ),
    json_path: Path | None = typer.Option(None, "--json"),
    record: Path | None = typer.Option(None, "--record", help="write a rerun recording (.rrd)"),
    record_trajectories: int = typer.Option(20, help="trajectories per method in the recording"),
    model: Path | None = typer.Option(
        None, "--model", help="a saved Σ model (fit --target sigma): skips collection and fitting"
    ),
    drift: str | None = typer.Option(
        None, help="known | learn: override [gp] drift (learn the drift error f_true − f from the data)"
    ),
) -> None:
    """collect → fit (GP and MLP) → closed-loop Monte Carlo of cbf, scbf, ddscbf-nn, ddscbf-gp (and the full
    oracle where the experiment names it); prints the table."""
    from ..experiments import load_experiment, run_experiment
    from ..provenance import atomic_write_json

    try:
        check_outputs(json=json_path, record=record)
        exp = load_experiment(experiment)
        exp = exp.with_overrides(
            trajectories=trajectories,
            seed=seed,
            noise_scale=noise_scale,
            system=system,
            **{"data.estimator": estimator, "filter.qp": qp, "gp.drift": drift},
        )
        with warnings_to_console():
            result = run_experiment(
                exp, record=record_trajectories if record else 0, progress=True, model=model
            )
    except DDSCBFError as exc:
        fail(exc)
    summary = result.summary()
    print_run_table(
        summary,
        f"{exp.name} · noise ×{exp.noise_scale:g} · K={exp.trajectories} · seed {exp.seed} · "
        f"{exp.data.estimator} · qp={exp.filter.qp} · {summary['seconds']:.1f}s",
    )
    if json_path:
        atomic_write_json(json_path, summary)
    if record:
        from ..recording import record_run

        record_run(result, record)
        console.print(f"recording → {record}  (open with `rerun {record}`)")


@app.command()
@interruptible
def verify(
    experiment: str = typer.Argument("pendulum", help="pinned name or TOML file"),
    check: list[str] = typer.Option([], "--check", help="run only these checks (repeatable)"),
    quick: bool = typer.Option(False, "--quick", help="small sizes (the test-suite form)"),
    seed: int = typer.Option(0, min=0),
    json_path: Path | None = typer.Option(None, "--json"),
    record: Path | None = typer.Option(
        None, "--record", help="write the verification curves to a rerun recording"
    ),
) -> None:
    """Empirical checks of the theory (LLN L1 rate, estimator bias, GP coverage, E sup error ≤ σ, certificates)."""
    from verification import Context, run_checks

    from ..provenance import atomic_write_json, provenance

    try:
        check_outputs(json=json_path, record=record)
        from verification import REGISTRY

        unknown = [c for c in check if c not in REGISTRY]
        if unknown:  # before the (slow) context is built
            raise ConfigError(f"--check: unknown {unknown}; valid checks are {', '.join(REGISTRY)}")
        ctx = Context.build(experiment, quick=quick, seed=seed)
        results = run_checks(
            check, context=ctx, progress=lambda name: console.print(f"[dim]running {name}…[/]")
        )
    except DDSCBFError as exc:
        fail(exc)
    table = Table(
        title=f"verification · {ctx.experiment.name} · {'quick' if quick else 'full'} · seed {seed}"
    )
    for col in ("check", "statistic", "bound", "passed", "controls failed", "verdict", "seconds"):
        table.add_column(col)
    colour = {"pass": "green", "fail": "red", "inconclusive": "yellow"}
    for r in results:
        failed = sum(not c.passed for c in r.negative_controls)
        table.add_row(
            r.name,
            f"{r.statistic:.4g}",
            f"{r.bound:.4g}",
            "[green]yes[/]" if r.passed else "[red]no[/]",
            f"{failed}/{len(r.negative_controls)}",
            f"[{colour[r.verdict]}]{r.verdict}[/]",
            f"{r.seconds:.1f}",
        )
    console.print(table)
    counts = {v: sum(r.verdict == v for r in results) for v in ("pass", "fail", "inconclusive")}
    console.print(", ".join(f"{k} {v}" for k, v in counts.items()))
    for r in results:
        if r.verdict == "inconclusive":
            console.print(f"[yellow]{r.name}[/] inconclusive: {r.reason}")
    payload = {
        "checks": [r.to_dict() for r in results],
        "seed": seed,
        "quick": quick,
        "experiment": ctx.experiment.name,
        "provenance": provenance(),
    }
    if json_path:
        atomic_write_json(json_path, payload)
    if record:
        from verification import record_checks

        record_checks(
            results,
            record,
            recording_id=f"verify-{ctx.experiment.name}-seed{seed}-{'quick' if quick else 'full'}",
        )
        console.print(f"recording → {record}")


@app.command()
def sweep(
    sweep_file: Path = typer.Argument(
        ..., help="a sweep TOML: base experiment(s), [overrides], [axes], [[cases]], replicates, keep"
    ),
    out: Path = typer.Option(
        ..., "--out", help="folder for sweep.json, results/<key>.json, failures.json, index.json"
    ),
    scheduler: str | None = typer.Option(
        None, help="address of a running Dask scheduler, e.g. tcp://host:8786"
    ),
    cluster: str | None = typer.Option(
        None, help="FILE.py:factory returning a Dask cluster object (e.g. dask_jobqueue.SLURMCluster)"
    ),
    workers: int | None = typer.Option(
        None, min=1, help="worker processes of the local cluster (default: cores)"
    ),
    resume: bool = typer.Option(
        False, "--resume", help="continue a sweep in --out: finished points are not recomputed"
    ),
) -> None:
    """Run a grid of experiments as Dask tasks (LocalCluster by default); resumable, failures reported."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..sweeps import load_sweep, run_sweep

    try:
        spec = load_sweep(sweep_file)
        with Progress(
            TextColumn("sweep"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[note]}"),
            console=console,
            transient=False,
        ) as prog:
            bar = {}

            def start(dash, pending, total):
                console.print(
                    f"[bold]{spec.name}[/]: {total} points, {total - pending} already done, {pending} to run"
                    + (f" · dashboard {dash}" if dash else "")
                )
                bar["id"] = prog.add_task("sweep", total=total, completed=total - pending, note="")

            def done(res):
                prog.advance(bar["id"])
                if not res["ok"]:
                    prog.console.print(f"[red]failed[/] {res['point']}: {escape(res['error'])}")

            outcome = run_sweep(
                spec,
                out,
                scheduler=scheduler,
                cluster=cluster,
                workers=workers,
                resume=resume,
                on_start=start,
                on_done=done,
            )
    except DDSCBFError as exc:
        fail(exc)
    except KeyboardInterrupt:
        console.print(
            f"[yellow]interrupted[/]: finished points are in {out}/results; re-run with --resume to continue"
        )
        raise typer.Exit(code=130) from None
    console.print(
        f"{outcome.total} points: {outcome.cached} cached, {outcome.computed} computed, {outcome.failed} failed "
        f"in {outcome.seconds:.1f} s → {out}"
        + (f" (failures: {out / 'failures.json'})" if outcome.failed else "")
    )
    if outcome.failed:
        raise typer.Exit(code=1)
