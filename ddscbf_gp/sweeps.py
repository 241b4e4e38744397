"""Sweeps on Dask: a grid of experiment configs, each point one task, run on any Dask cluster.

A sweep file (TOML) names base experiments and the axes to vary::

    name = "noise-and-data"
    experiments = ["pendulum"]            # pinned names or TOML paths (relative to this file)
    replicates = 5                        # seeds per grid point, spawned from `seed` (SeedSequence)
    seed = 0
    keep = ["methods", "margin", "gp"]    # which parts of each run's summary to keep (dotted paths)

    [overrides]                           # applied to every point (any dotted key of the schema)
    trajectories = 200

    [axes]                                # the cartesian product of these
    noise_scale = [1.0, 10.0]
    "gp.margin" = ["lederer", "none"]

    [[cases]]                             # optional: zipped groups, crossed with the axes
    "data.points" = 20
    "data.draws" = 50

Every grid point is validated when the sweep is expanded (a bad value fails before any work), and
becomes a task keyed by the hash of its resolved config and of the code version (:func:`task_key`,
the same rule as the report cache). The client writes each finished task atomically to
``OUT/results/<key>.json``, so a killed sweep resumes (``resume=True``) with nothing lost and
nothing recomputed; a task that raises is written to ``OUT/failures.json`` with its config and
traceback and the rest go on.

Tasks ship configs, never tensors: a worker rebuilds the experiment from its JSON config and seeds
from the task's own seed (the replicates' seeds are independent child streams of the sweep seed).
A user system given as ``file.py:factory`` is shipped with the task (its source text) and loaded
from a worker-local copy when the worker cannot see the file; a factory that imports other local
modules needs them on the workers' ``PYTHONPATH``, and a worker that cannot import it fails the
task with that advice.

The cluster (:func:`dask_client`): a ``distributed.LocalCluster`` (one process per worker, one
thread each) by default, an existing scheduler by address (``tcp://host:8786``), or any cluster
object returned by a ``file.py:factory`` (e.g. ``dask_jobqueue.SLURMCluster``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import os
import tempfile
import time
import tomllib
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, DDSCBFError, SystemLoadError
from .provenance import atomic_write_json, package_source_hash, provenance

SWEEP_FORMAT = 1
DEFAULT_KEEP = ("methods", "margin", "gp")


@dataclass(frozen=True, kw_only=True)
class Sweep:
    """A validated sweep definition (see the module docstring for the TOML form)."""

    name: str  # the sweep's name
    experiments: tuple[str, ...]  # pinned names or TOML paths (relative to the sweep file)
    overrides: dict = field(default_factory=dict)  # dotted keys applied to every point
    axes: dict = field(default_factory=dict)  # dotted key -> list of values: the cartesian product
    cases: tuple[dict, ...] = ({},)  # zipped groups of dotted keys, crossed with the axes
    replicates: int = 1  # seeds per point: SeedSequence children of `seed`
    seed: int = 0  # the sweep's root seed
    keep: tuple[str, ...] = DEFAULT_KEEP  # dotted paths of each run's summary to keep
    threads: int = 1  # torch threads per task

    def __post_init__(self):
        if not self.experiments:
            raise ConfigError("sweep: `experiments` is empty; name at least one experiment")
        if not isinstance(self.replicates, int) or self.replicates < 1:
            raise ConfigError(f"sweep.replicates: got {self.replicates!r}, need an integer >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"sweep.seed: got {self.seed!r}, need an integer >= 0")
        if not isinstance(self.threads, int) or self.threads < 1:
            raise ConfigError(f"sweep.threads: got {self.threads!r}, need an integer >= 1")
        for key, values in self.axes.items():
            if not isinstance(values, list | tuple) or not values:
                raise ConfigError(f"sweep.axes.{key}: got {values!r}, need a non-empty list of values")
        if self.replicates > 1 and (
            "seed" in self.axes or any("seed" in c for c in self.cases) or "seed" in self.overrides
        ):
            raise ConfigError(
                "sweep: give either `replicates` (spawned seeds) or `seed` as an axis/override, not both"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_SWEEP_KEYS = {f.name for f in dataclasses.fields(Sweep)} | {"experiment"}


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML; experiment paths are resolved against the file's folder."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"sweep: {str(path)!r} is not a file; give a sweep TOML (see docs/tutorials/dask-sweeps.md)"
        )
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"sweep: {path} is not valid TOML: {exc}") from exc
    return sweep_from_dict(raw, base_dir=path.parent, source=str(path))


def sweep_from_dict(raw: dict, *, base_dir: str | Path = ".", source: str = "<dict>") -> Sweep:
    raw = dict(raw)
    bad = sorted(set(raw) - _SWEEP_KEYS)
    if bad:
        raise ConfigError(f"{source}: unknown key(s) {bad}; valid keys are {', '.join(sorted(_SWEEP_KEYS))}")
    if "experiment" in raw and "experiments" in raw:
        raise ConfigError(f"{source}: give `experiment` or `experiments`, not both")
    exps = raw.pop("experiment", None)
    exps = raw.pop("experiments", exps)
    if exps is None:
        raise ConfigError(f'{source}: a sweep needs `experiment = "pendulum"` or `experiments = [...]`')
    exps = [exps] if isinstance(exps, str) else list(exps)
    base_dir = Path(base_dir)
    resolved = []
    for e in exps:
        cand = base_dir / e
        resolved.append(str(cand.resolve()) if e.endswith(".toml") and cand.is_file() else e)
    cases = raw.pop("cases", [{}])
    if not isinstance(cases, list) or not all(isinstance(c, dict) for c in cases):
        raise ConfigError(f"{source}: `cases` must be an array of tables ([[cases]])")
    for name in ("overrides", "axes"):
        if name in raw and not isinstance(raw[name], dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
    keep = raw.pop("keep", DEFAULT_KEEP)
    return Sweep(
        experiments=tuple(resolved),
        cases=tuple(cases or [{}]),
        keep=tuple(keep),
        name=raw.pop("name", Path(source).stem),
        **raw,
    )


# -- expansion ----------------------------------------------------------------------------------------


def replicate_seeds(seed: int, replicates: int) -> list[int]:
    """Independent child seeds of ``seed`` (``numpy.random.SeedSequence.spawn``), one per replicate."""
    if replicates == 1:
        return [seed]
    return [int(c.generate_state(1)[0]) for c in np.random.SeedSequence(seed).spawn(replicates)]


def task_key(config: dict, code: str, extra: str = "") -> str:
    """The cache key of one task: sha256 of its resolved config, the code version and ``extra``."""
    blob = json.dumps({"config": config, "code": code, "extra": extra}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _system_file(spec: str) -> dict | None:
    """The source of a ``file.py:factory`` system, shipped with the task (None for other specs)."""
    if ":" not in spec:
        return None
    file, _, factory = spec.rpartition(":")
    if not file.endswith(".py"):
        return None
    p = Path(file)
    if not p.is_file():
        raise ConfigError(f"system: file {file!r} of {spec!r} does not exist")
    src = p.read_text()
    return {
        "path": str(p.resolve()),
        "factory": factory,
        "source": src,
        "sha256": hashlib.sha256(src.encode()).hexdigest(),
    }


def expand(sweep: Sweep) -> list[dict]:
    """The tasks of a sweep, in grid order: experiments × cases × axes × replicates.

    Each task is a JSON-able dict: ``key``, ``point`` (the overrides that define it), ``config``
    (the resolved :class:`~ddscbf_gp.experiments.Experiment`), ``keep``, ``threads`` and the
    shipped ``system_file`` if any. Every config is built (and so validated) here.
    """
    from .experiments import load_experiment

    code = package_source_hash()
    names, values = list(sweep.axes), [list(v) for v in sweep.axes.values()]
    tasks, seen = [], set()
    for exp_spec in sweep.experiments:
        base = load_experiment(exp_spec)
        sysfile = _system_file(base.system)
        for case in sweep.cases:
            for combo in itertools.product(*values):
                point = {**sweep.overrides, **case, **dict(zip(names, combo, strict=True))}
                seeds = replicate_seeds(
                    point.get("seed", base.seed if sweep.replicates == 1 else sweep.seed), sweep.replicates
                )
                for r, seed in enumerate(seeds):
                    over = {**point, "seed": seed}
                    if "methods" in over:
                        over["methods"] = tuple(over["methods"])
                    try:
                        exp = base.with_overrides(**over)
                    except TypeError as exc:  # an unknown key: dataclasses.replace names it
                        raise ConfigError(
                            f"sweep point {point}: {exc}; keys are dotted names of the experiment schema"
                        ) from exc
                    config = exp.to_dict()
                    key = task_key(config, code, sysfile["sha256"] if sysfile else "")
                    if key in seen:
                        raise ConfigError(
                            f"sweep: two grid points resolve to the same config ({point}); remove the duplicate"
                        )
                    seen.add(key)
                    tasks.append(
                        {
                            "key": key,
                            "experiment": base.name,
                            "point": {**point, "seed": seed},
                            "replicate": r,
                            "config": config,
                            "keep": list(sweep.keep),
                            "threads": sweep.threads,
                            "system_file": sysfile,
                        }
                    )
    return tasks


# -- the worker side -----------------------------------------------------------------------------------


def _select(summary: dict, keep: Iterable[str]) -> dict:
    out = {}
    for path in keep:
        node, ok = summary, True
        for part in path.split("."):
            if isinstance(node, dict) and part in node:
                node = node[part]
            else:
                ok = False
                break
        if ok:
            out[path] = node
    return out


def _local_system_spec(sysfile: dict) -> str:
    """A spec that loads the shipped system file on this worker (the original path if it is identical)."""
    p = Path(sysfile["path"])
    if p.is_file() and hashlib.sha256(p.read_bytes()).hexdigest() == sysfile["sha256"]:
        return f"{p}:{sysfile['factory']}"
    folder = Path(tempfile.gettempdir()) / "ddscbf-gp-systems" / sysfile["sha256"][:16]
    folder.mkdir(parents=True, exist_ok=True)
    local = folder / p.name
    if not local.is_file():
        tmp = folder / f".{p.name}.{os.getpid()}.tmp"
        tmp.write_text(sysfile["source"])
        os.replace(tmp, local)
    return f"{local}:{sysfile['factory']}"


def run_task(task: dict) -> dict:
    """Run one sweep task (on a worker). Never raises: errors come back as ``{"ok": False, ...}``."""
    import warnings

    from ._threads import torch_threads
    from .experiments import experiment_from_dict, run_experiment

    t0 = time.perf_counter()
    where = _worker_address()
    try:
        config = dict(task["config"])
        if task.get("system_file"):
            config["system"] = _local_system_spec(task["system_file"])
        with torch_threads(task.get("threads", 1)), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            exp = experiment_from_dict(config, source=f"task {task['key']}")
            try:
                run = run_experiment(exp)
            except (ImportError, SystemLoadError) as exc:
                raise SystemLoadError(
                    f"worker {where} could not load the system {config['system']!r}: {exc}; "
                    "put the modules it imports on the workers' PYTHONPATH"
                ) from exc
            summary = run.summary()
        return {
            "ok": True,
            "payload": {
                "key": task["key"],
                "experiment": task["experiment"],
                "point": task["point"],
                "outputs": _select(summary, task["keep"]),
                "seconds": time.perf_counter() - t0,
                "worker": where,
                "config": task["config"],
                "provenance": summary["provenance"],
                "format": SWEEP_FORMAT,
            },
        }
    except Exception as exc:  # noqa: BLE001 - reported in failures.json, the sweep goes on
        return {
            "ok": False,
            "key": task["key"],
            "point": task["point"],
            "config": task["config"],
            "worker": where,
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
        }


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return "local"


# -- the client side -----------------------------------------------------------------------------------


def _need_distributed():
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - installed by make setup
        raise ConfigError(
            "sweeps need Dask: pip install 'ddscbf-gp[sweep]' (make setup installs it)"
        ) from exc
    return distributed


@contextmanager
def dask_client(
    *,
    scheduler: str | None = None,
    cluster: str | None = None,
    workers: int | None = None,
    threads_per_worker: int = 1,
) -> Iterator:
    """A ``distributed.Client``: on ``scheduler`` (an address), on the cluster a ``file.py:factory``
    returns (``cluster``), or on a new ``LocalCluster`` of ``workers`` processes (default: cores).

    The local cluster listens on 127.0.0.1 only, its dashboard on a free port; both are closed on exit.
    """
    distributed = _need_distributed()
    if scheduler and cluster:
        raise ConfigError("--scheduler and --cluster: give one of them")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"--workers: got {workers!r}, need an integer >= 1")
    owned: Any = None
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(
                f"--scheduler: cannot reach a Dask scheduler at {scheduler!r} ({exc}); start one with "
                "`dask scheduler` or omit --scheduler for a local cluster"
            ) from exc
    elif cluster:
        from .systems import _load_factory

        try:
            owned = _load_factory(cluster)()
        except DDSCBFError:
            raise
        except Exception as exc:  # noqa: BLE001 - a user factory
            raise ConfigError(
                f"--cluster: the factory {cluster!r} raised {type(exc).__name__}: {exc}"
            ) from exc
        client = distributed.Client(owned)
    else:
        import dask

        # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand memory back to the OS). Any
        # explicit malloc setting also switches off glibc's dynamic mmap threshold, so every temporary tensor
        # above 128 kB is mmap-ed and page-faulted afresh, and the Monte-Carlo loops run several times slower
        # in workers than in a plain process (measured: docs/decisions.md). The workers keep glibc's defaults.
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            owned = distributed.LocalCluster(
                n_workers=workers or (os.cpu_count() or 1),
                threads_per_worker=threads_per_worker,
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",
                # CRITICAL, not ERROR: on Ctrl-C a worker logs "Failed to communicate with scheduler during
                # heartbeat" with a traceback at ERROR (seen once in make test); task errors reach us via futures
                silence_logs=logging.CRITICAL,
            )
        client = distributed.Client(owned)
    try:
        yield client
    finally:
        client.close()
        if owned is not None:
            owned.close()


def dashboard_link(client) -> str | None:
    try:
        return client.dashboard_link
    except Exception:  # noqa: BLE001 - no bokeh: no dashboard
        return None


def map_unordered(client, fn: Callable, items: list, keys: list[str]) -> Iterator[tuple[int, object]]:
    """Submit ``fn(item)`` for every item (Dask keys ``keys``); yield ``(index, result)`` as they finish.

    On exit (normal, error or Ctrl-C) every unfinished future is cancelled.
    """
    distributed = _need_distributed()
    futures = [client.submit(fn, it, key=k, pure=False) for it, k in zip(items, keys, strict=True)]
    index = {f.key: i for i, f in enumerate(futures)}
    try:
        for fut in distributed.as_completed(futures):
            yield index[fut.key], fut.result()
    finally:
        client.cancel([f for f in futures if not f.done()])


@dataclass
class SweepOutcome:
    """What a sweep call did: task counts and where the files are."""

    out: Path
    total: int
    cached: int
    computed: int
    failed: int
    seconds: float
    dashboard: str | None = None

    def __repr__(self) -> str:
        return (
            f"SweepOutcome({self.total} tasks: {self.cached} cached, {self.computed} computed, {self.failed} failed; "
            f"{self.seconds:.1f} s → {self.out})"
        )


def result_path(out: Path, key: str) -> Path:
    return Path(out) / "results" / f"{key}.json"


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    scheduler: str | None = None,
    cluster: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    client=None,
    on_start: Callable[[str | None, int, int], None] | None = None,
    on_done: Callable[[dict], None] | None = None,
) -> SweepOutcome:
    """Run every task of ``sweep`` that has no result in ``out`` yet; write results as they finish.

    Files in ``out``: ``sweep.json`` (the definition and every task's key and point),
    ``results/<key>.json`` (one per finished task, written atomically), ``failures.json`` (tasks that
    raised, with config and traceback) and ``index.json`` (point → result file, written at the end).
    ``resume=False`` refuses a folder that already holds results (so two sweeps never mix).
    ``on_start(dashboard, pending, total)`` and ``on_done(record)`` drive a progress display.
    """
    t0 = time.perf_counter()
    out = Path(out)
    tasks = expand(sweep)
    done = [t for t in tasks if result_path(out, t["key"]).is_file()]
    existing = list((out / "results").glob("*.json")) if (out / "results").is_dir() else []
    if existing and not resume:
        raise ConfigError(
            f"--out: {out} already holds {len(existing)} results; pass --resume to continue that sweep "
            "or choose an empty folder"
        )
    atomic_write_json(
        out / "sweep.json",
        {
            "format": SWEEP_FORMAT,
            "sweep": sweep.to_dict(),
            "code": package_source_hash(),
            "tasks": [{"key": t["key"], "experiment": t["experiment"], "point": t["point"]} for t in tasks],
            "provenance": provenance(),
        },
    )
    pending = [t for t in tasks if not result_path(out, t["key"]).is_file()]
    failures = _read_failures(out)
    failures = {k: v for k, v in failures.items() if k in {t["key"] for t in pending}}
    computed = failed = 0
    dash = None

    def finish(res):
        nonlocal computed, failed
        if res["ok"]:
            atomic_write_json(result_path(out, res["payload"]["key"]), res["payload"])
            failures.pop(res["payload"]["key"], None)
            computed += 1
        else:
            failures[res["key"]] = res
            failed += 1
        atomic_write_json(out / "failures.json", list(failures.values()))
        if on_done:
            on_done(res)

    if pending:
        ctx = (
            dask_client(scheduler=scheduler, cluster=cluster, workers=workers)
            if client is None
            else _nullcontext(client)
        )
        with ctx as cl:
            dash = dashboard_link(cl)
            if on_start:
                on_start(dash, len(pending), len(tasks))
            for _, res in map_unordered(cl, run_task, pending, [f"sweep-{t['key']}" for t in pending]):
                finish(res)
    elif on_start:
        on_start(None, 0, len(tasks))
    atomic_write_json(out / "failures.json", list(failures.values()))
    index = [
        {
            "key": t["key"],
            "experiment": t["experiment"],
            "point": t["point"],
            "result": f"results/{t['key']}.json" if result_path(out, t["key"]).is_file() else None,
        }
        for t in tasks
    ]
    atomic_write_json(out / "index.json", index)
    return SweepOutcome(
        out=out,
        total=len(tasks),
        cached=len(done),
        computed=computed,
        failed=failed,
        seconds=time.perf_counter() - t0,
        dashboard=dash,
    )


@contextmanager
def _nullcontext(value):
    yield value


def _read_failures(out: Path) -> dict:
    p = Path(out) / "failures.json"
    if not p.is_file():
        return {}
    try:
        return {f["key"]: f for f in json.loads(p.read_text())}
    except (json.JSONDecodeError, KeyError, TypeError):
        return {}


def load_results(out: str | Path) -> list[dict]:
    """Every finished result of the sweep in ``out``, in grid order."""
    out = Path(out)
    manifest = out / "sweep.json"
    if not manifest.is_file():
        raise ConfigError(
            f"sweep: {out} holds no sweep.json; run `ddscbf-gp sweep SWEEP.toml --out {out}` first"
        )
    tasks = json.loads(manifest.read_text())["tasks"]
    return [
        json.loads(result_path(out, t["key"]).read_text())
        for t in tasks
        if result_path(out, t["key"]).is_file()
    ]
