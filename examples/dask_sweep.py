"""Tutorial "sweeps on a Dask cluster": a grid of experiment configs, one task per point, resumable.

    python examples/dask_sweep.py [--workers 2] [--scheduler tcp://host:8786]

The sweep below crosses two noise scales with two margins on the pendulum, two seeds per point
(independent ``SeedSequence`` children of ``seed``). Each point is one task keyed by the hash of its
resolved config and the code version; its result is written atomically to ``OUT/results/<key>.json``
as it finishes, so running the script again (``resume=True``) recomputes nothing. The tasks run on a
``distributed.LocalCluster`` (processes on 127.0.0.1; the dashboard address is printed) or on the
cluster at ``--scheduler``. A script that starts a LocalCluster keeps its top level under
``if __name__ == "__main__":`` because the workers are processes that re-import it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ddscbf_gp.sweeps import load_results, load_sweep, run_sweep

SWEEP = """
name = "noise-and-margin"
experiment = "pendulum"
replicates = {replicates}
seed = 0
keep = ["methods.cbf.safe_rate", "methods.ddscbf-gp.safe_rate", "margin.global_value"]

[overrides]
trajectories = {trajectories}
horizon = {horizon}
methods = ["cbf", "ddscbf-gp"]
"data.points" = {points}
"data.draws" = {draws}
"gp.restarts" = 1

[axes]
noise_scale = [1.0, 10.0]
"gp.margin" = ["lederer", "none"]
"""


def main(
    *,
    out: str = "sweep-out",
    workers: int | None = 2,
    scheduler: str | None = None,
    trajectories: int = 200,
    horizon: float = 6.5,
    points: int = 40,
    draws: int = 1_000,
    replicates: int = 2,
    client=None,
) -> list[dict]:
    """Write the sweep file into ``out``, run its missing points, print and return the results.

    ``client``: an existing ``distributed.Client`` to run on (e.g. an in-process one); otherwise a
    LocalCluster of ``workers`` processes, or the scheduler at ``scheduler``, started and closed here.
    """
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "sweep.toml"
    path.write_text(
        SWEEP.format(
            trajectories=trajectories, horizon=horizon, points=points, draws=draws, replicates=replicates
        )
    )
    sweep = load_sweep(path)  # validated: every grid point is built and checked before any work starts
    outcome = run_sweep(
        sweep,
        out_dir,
        workers=None if scheduler else workers,
        scheduler=scheduler,
        resume=True,
        client=client,
        on_start=lambda dash, pending, total: print(f"dashboard {dash}: {pending} of {total} tasks to run"),
    )
    print(outcome)  # tasks cached / computed / failed, seconds
    results = load_results(out_dir)  # in grid order: the point, the kept outputs, config, seed, versions
    for r in results:
        axes = {k: r["point"][k] for k in ("noise_scale", "gp.margin", "seed")}
        print(axes, r["outputs"])
    return results


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="sweep-out")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None)
    args = ap.parse_args()
    main(out=args.out, workers=args.workers, scheduler=args.scheduler)
