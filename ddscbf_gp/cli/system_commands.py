"""Commands on systems and data: ``systems``, ``simulate``, ``collect``, ``inspect`` (and the system resolver
the other commands use)."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import DDSCBFError
from .app import app, check_outputs, console, fail, interruptible, warnings_to_console


@app.command()
@interruptible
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
@interruptible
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
    from ..sde import make_generator, named_seed
    from ..systems import load_system

    try:
        check_outputs(json=json_path)
        sys_ = load_system(system, noise_scale=noise_scale)
        x0 = sys_.barrier.sample(trajectories, make_generator(seed), h_min=max(h_min, 1e-12))
        t0 = time.perf_counter()
        with warnings_to_console():
            res = rollout(
                sys_,
                nominal_policy(sys_, controller),
                x0,
                dt=dt,
                horizon=horizon,
                seed=named_seed(seed, "brownian"),
            )
        secs = time.perf_counter() - t0
    except DDSCBFError as exc:
        fail(exc)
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
@interruptible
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
            fail(exc)
        return
    from ..data import CollectConfig
    from ..data import collect as collect_data
    from ..provenance import atomic_write_json, provenance
    from ..systems import load_system

    try:
        check_outputs(out=out, json=json_path)
        sys_ = load_system(system, noise_scale=noise_scale)
        cfg = CollectConfig(points=points, draws=draws, dt=dt, design=design, seed=seed, memory_mb=memory_mb)
        t0 = time.perf_counter()
        ds = collect_data(sys_, cfg, estimator=estimator, progress=True)
        secs = time.perf_counter() - t0
        ds.save(out)
        err, _ = _true_error(ds, sys_)
    except DDSCBFError as exc:
        fail(exc)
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
@interruptible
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
        check_outputs(json=json_path)
        ds = Dataset.load(data)
        sys_ = resolve_system(
            ds.system, system, source=str(data), n=int(ds.points.shape[1]), p=int(ds.inputs.shape[1])
        )
    except DDSCBFError as exc:
        fail(exc)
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
