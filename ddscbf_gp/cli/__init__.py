"""The ``ddscbf-gp`` command line (typer + rich)."""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..errors import ConfigError, DDSCBFError

warnings.filterwarnings("ignore", message=".*torch.jit.script.*is deprecated", category=DeprecationWarning)


class _App(typer.Typer):
    """The Typer app, whose usage errors (wrong types, out-of-range numbers, unknown options) print one line."""

    def __call__(self, *args, **kwargs):
        import sys

        try:  # typer >= 0.2x vendors click: its exceptions, not those of a separately installed click
            from typer import _click as click
        except ImportError:
            import click

        aborts = tuple(
            t for t in (getattr(click.exceptions, "Abort", None), getattr(typer, "Abort", None)) if t
        )
        if kwargs.get("standalone_mode", True) is not True:
            return super().__call__(*args, **kwargs)
        try:
            rv = super().__call__(*args, **{**kwargs, "standalone_mode": False})
        except click.exceptions.ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # `ddscbf-gp` / `ddscbf-gp CMD` alone: the help
                exc.show()
                sys.exit(exc.exit_code)
            ctx = getattr(exc, "ctx", None)
            where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
            console.print(
                f"[bold red]error:[/] {escape(' '.join(exc.format_message().split()))}{where}", soft_wrap=True
            )
            sys.exit(exc.exit_code)
        except aborts:
            console.print("[bold red]error:[/] aborted", soft_wrap=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = _App(
    add_completion=False, no_args_is_help=True, help="Data-driven stochastic CBFs with GP-learned diffusion."
)
console = Console(width=None if __import__("sys").stdout.isatty() else 150)


def _fail(exc: Exception) -> None:
    console.print(f"[bold red]error:[/] {escape(' '.join(str(exc).split()))}", soft_wrap=True)
    raise typer.Exit(code=2)


def _interruptible(fn):
    """Ctrl-C (SIGINT) during a command: one line on the console and exit code 130, no traceback. Outputs are
    written atomically (temp file + rename), so an interrupted command leaves existing files as they were."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            console.print(
                f"[bold red]error:[/] interrupted (Ctrl-C) during `{fn.__name__}`; nothing was written "
                "(files it was writing were discarded, existing files are unchanged)",
                soft_wrap=True,
            )
            raise typer.Exit(code=130) from None

    return wrapper


@contextlib.contextmanager
def _warnings_to_console():
    """Collect the library's warnings during a command and print each distinct one once, in one line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        try:
            yield
        finally:
            seen = set()
            for w in caught:
                msg = " ".join(str(w.message).split())
                if msg in seen:
                    continue
                seen.add(msg)
                console.print(f"[bold yellow]warning:[/] {escape(msg)}", soft_wrap=True)


def _check_outputs(**paths) -> None:
    """Check every output path (``--out``, ``--json``, ``--record``) before any work; one-line error naming the option."""
    from ..provenance import check_writable

    for option, path in paths.items():
        if path is not None:
            check_writable(path, "--" + option.replace("_", "-"))


@app.command()
@_interruptible
def systems() -> None:
    """List the built-in systems with n, p, d, domain and sup_C h."""
    from ..systems import BUILTIN

    table = Table(title="built-in systems")
    for col in ("name", "n", "p", "d", "state box X", "input box U", "sup_C h"):
        table.add_column(col)
    for name, factory in BUILTIN.items():
        s = factory()
        table.add_row(
            name,
            str(s.n),
            str(s.p),
            str(s.d),
            _box(s.dynamics.domain),
            _box(s.dynamics.inputs),
            f"{s.barrier.sup():.4g}",
        )
    console.print(table)
    for name, factory in BUILTIN.items():
        console.print(f"  {name}: {escape(factory().description)}")


def _box(box) -> str:
    pairs = [f"[{lo:g}, {hi:g}]" for lo, hi in zip(box.low, box.high, strict=True)]
    return (
        escape(pairs[0] + (f"^{len(pairs)}" if len(pairs) > 1 else ""))
        if len(set(pairs)) == 1
        else escape(" × ".join(pairs))
    )


@app.command()
@_interruptible
def simulate(
    system: str = typer.Argument(..., help="built-in name or file.py:factory"),
    controller: str = typer.Option("nominal", help="zero | nominal"),
    trajectories: int = typer.Option(1000, min=1),
    horizon: float = typer.Option(6.5, help="seconds"),
    dt: float = typer.Option(0.01),
    seed: int = typer.Option(0, min=0),
    noise_scale: float = typer.Option(1.0),
    h_min: float = typer.Option(0.0, help="initial states uniform in {h >= h_min} ∩ X"),
    json_path: Path | None = typer.Option(None, "--json"),
) -> None:
    """Open-loop / nominal closed-loop Monte Carlo; prints the safe rate with a 95% Wilson interval."""
    from ..montecarlo import nominal_policy, rollout
    from ..provenance import atomic_write_json, provenance
    from ..sde import make_generator
    from ..systems import load_system

    try:
        _check_outputs(json=json_path)
        sys_ = load_system(system, noise_scale=noise_scale)
        x0 = sys_.barrier.sample(trajectories, make_generator(seed), h_min=max(h_min, 1e-12))
        t0 = time.perf_counter()
        with _warnings_to_console():
            res = rollout(sys_, nominal_policy(sys_, controller), x0, dt=dt, horizon=horizon, seed=seed + 1)
        secs = time.perf_counter() - t0
    except DDSCBFError as exc:
        _fail(exc)
    summ = res.summary()
    console.print(
        f"{sys_.name} · controller={controller} · K={trajectories} · T={horizon:g}s: safe rate "
        f"[bold]{100 * summ['safe_rate']:.1f}%[/] (95% CI {100 * summ['ci95'][0]:.1f}–{100 * summ['ci95'][1]:.1f}%) "
        f"in {secs:.2f}s"
        + (
            f"; {summ['numerical_failures']} numerical failures (NaN/inf states)"
            if summ["numerical_failures"]
            else ""
        )
        + (f"; {summ['nominal_fallbacks']} nominal-controller fallbacks" if summ["nominal_fallbacks"] else "")
    )
    if json_path:
        atomic_write_json(
            json_path,
            {
                "system": sys_.name,
                "safe_rate": summ["safe_rate"],
                "ci95": summ["ci95"],
                "trajectories": trajectories,
                "seed": seed,
                "controller": controller,
                "horizon": horizon,
                "dt": dt,
                "noise_scale": noise_scale,
                "h_min": h_min,
                "seconds": secs,
                "numerical_failures": summ["numerical_failures"],
                "nominal_fallbacks": summ["nominal_fallbacks"],
                "left_domain": summ["left_domain"],
                "provenance": provenance(),
            },
        )


SYSTEM_OPTION_HELP = (
    "the data's system (built-in name or file.py:factory); default: the spec the file records"
)


def resolve_system(
    recorded: dict, override: str | None, *, source: str, n: int | None = None, p: int | None = None
):
    """The system a data/model file belongs to: ``override`` (``--system``) if given, else the load spec the
    file records, else its name when that is a built-in. An unresolvable system raises ``SystemLoadError``
    saying so and showing ``--system``; a system whose n/p differ from the file's raises too."""
    from ..errors import SystemLoadError
    from ..systems import BUILTIN, load_system

    recorded = recorded if isinstance(recorded, dict) else {}
    scale = recorded.get("noise_scale", recorded.get("params", {}).get("noise_scale", 1.0))
    spec = (
        override
        or recorded.get("spec")
        or (recorded.get("name") if recorded.get("name") in BUILTIN else None)
    )
    if spec is None:
        raise SystemLoadError(
            f"{source}: its system {recorded.get('name', '?')!r} cannot be resolved: the file records no load spec and "
            f"the name is not a built-in ({', '.join(BUILTIN)}); give it with --system FILE.py:factory"
        )
    try:
        system = load_system(spec, noise_scale=float(scale))
    except SystemLoadError as exc:
        how = "--system" if override else f"the spec recorded in the file ({spec!r})"
        raise SystemLoadError(
            f"{source}: its system cannot be resolved from {how}: {exc}; give it with --system FILE.py:factory"
        ) from exc
    for what, want, got in (("n", n, system.n), ("p", p, system.p)):
        if want is not None and want != got:
            raise SystemLoadError(
                f"{source}: system {system.name!r} has {what}={got} but the file's data have {what}={want}; "
                "give the right one with --system FILE.py:factory"
            )
    return system


def _true_error(ds, system):
    """Error of the dataset's estimates against the true Δ when the system's oracle is available."""
    import torch

    if system is None or system.oracle is None:
        return None, None
    true = system.oracle.delta(ds.points, system.barrier)
    err = (ds.estimates - true).abs()
    return {"median": float(err.median()), "max": float(err.max())}, torch.as_tensor(true)


@app.command()
@_interruptible
def collect(
    system: str = typer.Argument(..., help="built-in name or file.py:factory"),
    points: int = typer.Option(200, help="N sample points in C"),
    draws: int = typer.Option(50_000, help="n one-step transitions per point"),
    estimator: str = typer.Option("quadratic_variation", help="paper | drift_shifted | quadratic_variation"),
    seed: int = typer.Option(0, min=0),
    dt: float = typer.Option(0.01),
    design: str = typer.Option("uniform", help="uniform | sobol"),
    noise_scale: float = typer.Option(1.0),
    memory_mb: float = typer.Option(32.0, help="memory budget of the sampler (MiB)"),
    out: Path = typer.Option(..., help="output .npz"),
    json_path: Path | None = typer.Option(None, "--json"),
    source: str = typer.Option("algorithm1", help="algorithm1 | rollouts (trajectory log; see --policy)"),
    from_log: Path | None = typer.Option(
        None, "--from-log", help="validate a CSV/.npz log (episode,t,x0..,u0..) → log .npz"
    ),
    policy: str = typer.Option("nominal", help="rollouts: nominal | zero | file.py:function"),
    exploration: float = typer.Option(
        0.0, help="rollouts: SD of the Gaussian noise added to u (clipped to U)"
    ),
    episodes: int = typer.Option(100, help="rollouts: K episodes started uniformly in C"),
    episode_horizon: float = typer.Option(1.0, help="rollouts: seconds per episode at most"),
    transitions: int | None = typer.Option(None, help="rollouts/--from-log: keep the first M transitions"),
) -> None:
    """Algorithm 1 (default), or a trajectory log: `--source rollouts` or `--from-log FILE`."""
    if source != "algorithm1" or from_log is not None:
        from .log_commands import collect_log_command

        try:
            collect_log_command(
                console,
                system=system,
                source=source,
                from_log=from_log,
                policy=policy,
                exploration=exploration,
                episodes=episodes,
                episode_horizon=episode_horizon,
                transitions=transitions,
                dt=dt,
                seed=seed,
                noise_scale=noise_scale,
                out=out,
                json_path=json_path,
            )
        except DDSCBFError as exc:
            _fail(exc)
        return
    from ..data import CollectConfig
    from ..data import collect as collect_data
    from ..provenance import atomic_write_json, provenance
    from ..systems import load_system

    try:
        _check_outputs(out=out, json=json_path)
        sys_ = load_system(system, noise_scale=noise_scale)
        cfg = CollectConfig(points=points, draws=draws, dt=dt, design=design, seed=seed, memory_mb=memory_mb)
        t0 = time.perf_counter()
        ds = collect_data(sys_, cfg, estimator=estimator, progress=True)
        secs = time.perf_counter() - t0
        ds.save(out)
        err, _ = _true_error(ds, sys_)
    except DDSCBFError as exc:
        _fail(exc)
    med_se = float(ds.se.median())
    console.print(
        f"collected {points}×{draws} transitions ({estimator}) in {secs:.2f}s → {out}; median SE {med_se:.3g}"
    )
    if err:
        console.print(f"error vs true Δ: median {err['median']:.3g}, max {err['max']:.3g}")
    if json_path:
        atomic_write_json(
            json_path,
            {
                "points": points,
                "draws": draws,
                "estimator": estimator,
                "seconds": secs,
                "median_se": med_se,
                "true_error": err,
                "seed": seed,
                "system": system,
                "noise_scale": noise_scale,
                "out": str(out),
                "config": cfg.to_dict(),
                "provenance": provenance(),
            },
        )


@app.command()
@_interruptible
def inspect(
    data: Path = typer.Argument(..., help="dataset .npz"),
    system: str | None = typer.Option(None, "--system", help=SYSTEM_OPTION_HELP),
    json_path: Path | None = typer.Option(None, "--json"),
) -> None:
    """Per-point SE and signal-to-noise of a dataset, and its error against the true Δ when an oracle exists."""
    import numpy as np

    from ..data import Dataset
    from ..estimators import ESTIMATORS
    from ..provenance import atomic_write_json, provenance

    try:
        _check_outputs(json=json_path)
        ds = Dataset.load(data)
        sys_ = resolve_system(
            ds.system, system, source=str(data), n=int(ds.points.shape[1]), p=int(ds.inputs.shape[1])
        )
    except DDSCBFError as exc:
        _fail(exc)
    table = Table(title=f"{data} · N={ds.N} · n={ds.draws} · dt={ds.dt:g} · current estimator {ds.estimator}")
    for col in ("estimator", "median Δ̃", "median SE", "median |Δ̃|/SE", "median |Δ̃−Δ|", "max |Δ̃−Δ|"):
        table.add_column(col)
    rows = {}
    for est in ESTIMATORS:
        d2 = ds.with_estimator(est)
        val, se = d2.estimate()
        snr = (val.abs() / se.clamp(min=1e-300)).numpy()
        err, _ = _true_error(d2, sys_)
        rows[est] = {
            "median_estimate": float(val.median()),
            "median_se": float(se.median()),
            "se": se.numpy().tolist(),
            "snr_median": float(np.median(snr)),
            "true_error": err,
        }
        table.add_row(
            est,
            f"{rows[est]['median_estimate']:.3g}",
            f"{rows[est]['median_se']:.3g}",
            f"{rows[est]['snr_median']:.3g}",
            f"{err['median']:.3g}" if err else "–",
            f"{err['max']:.3g}" if err else "–",
        )
    console.print(table)
    if sys_.oracle is None:
        console.print(
            f"note: system {escape(sys_.name)!s} has no oracle (no b): the error against the true Δ is skipped"
        )
    if json_path:
        atomic_write_json(
            json_path,
            {
                "data": str(data),
                "N": ds.N,
                "draws": ds.draws,
                "dt": ds.dt,
                "estimator": ds.estimator,
                "system": ds.system,
                "seed": ds.seed,
                "config": ds.config,
                "estimators": rows,
                "provenance": provenance(),
            },
        )


def _rows(spec: str | None):
    """``"1,3"`` → ``(1, 3)`` (a one-line error on anything else); ``None`` stays ``None``."""
    if spec is None:
        return None
    try:
        return tuple(int(v) for v in spec.split(",") if v.strip())
    except ValueError:
        _fail(
            DDSCBFError(
                f"drift-structure: got {spec!r}, expected comma-separated state indices, e.g. 1 or 0,2"
            )
        )


@app.command()
@_interruptible
def fit(
    data: Path = typer.Argument(..., help="dataset .npz from `collect`"),
    learner: str = typer.Option("gp", help="gp | gp-sparse | mlp"),
    kernel: str = typer.Option("rbf", help="rbf | matern52"),
    margin: str = typer.Option("lederer", help="paper | lederer | band | beta | none"),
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
) -> None:
    """Fit a learner of Δ (or of Σ with --target sigma) and its margin — one bundle (Learned.load, Shield,
    run --model); with the oracle, evaluate on a grid of C."""
    from ..data.logs import LOG_FORMAT

    if target not in ("delta", "sigma"):
        _fail(DDSCBFError(f"target: got {target!r}, expected delta or sigma"))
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
            )
        except DDSCBFError as exc:
            _fail(exc)
        return
    from ..data import Dataset
    from ..learned import learn
    from ..margins import evaluate
    from ..provenance import atomic_write_json, provenance

    if learner not in ("gp", "gp-sparse", "mlp"):
        _fail(DDSCBFError(f"learner: got {learner!r}, expected gp, gp-sparse or mlp"))
    try:
        _check_outputs(out=out, json=json_path)
        from ..margins import check_margin_options

        check_margin_options(margin, delta=delta, beta=beta)  # before the (slow) fit
        ds = Dataset.load(data)
        if estimator:
            ds = ds.with_estimator(estimator)
        system = resolve_system(
            ds.system, system_spec, source=str(data), n=int(ds.points.shape[1]), p=int(ds.inputs.shape[1])
        )
        t0 = time.perf_counter()
        with _warnings_to_console():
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
        _fail(exc)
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
@_interruptible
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
        _check_outputs(json=json_path, record=record)
        exp = load_experiment(experiment)
        exp = exp.with_overrides(
            trajectories=trajectories,
            seed=seed,
            noise_scale=noise_scale,
            system=system,
            **{"data.estimator": estimator, "filter.qp": qp, "gp.drift": drift},
        )
        with _warnings_to_console():
            result = run_experiment(
                exp, record=record_trajectories if record else 0, progress=True, model=model
            )
    except DDSCBFError as exc:
        _fail(exc)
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
@_interruptible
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
        _check_outputs(json=json_path, record=record)
        from verification import REGISTRY

        unknown = [c for c in check if c not in REGISTRY]
        if unknown:  # before the (slow) context is built
            raise ConfigError(f"--check: unknown {unknown}; valid checks are {', '.join(REGISTRY)}")
        ctx = Context.build(experiment, quick=quick, seed=seed)
        results = run_checks(
            check, context=ctx, progress=lambda name: console.print(f"[dim]running {name}…[/]")
        )
    except DDSCBFError as exc:
        _fail(exc)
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
        _fail(exc)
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


def main() -> None:  # pragma: no cover
    app()
