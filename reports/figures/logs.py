"""A figure outside the report: logged states over C beside the uniform margin m(x) and |Δ − Δ̂|.

``python -m reports.figures.logs [--transitions M] [--target sigma|delta] [--out FILE.png]``: the same figure as
the report's logs section (:func:`reports.sections.logs.figure` of :func:`reports.stages.logs.figure_arrays`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "out" / "logs_margin_density.png"


def main(argv: list[str] | None = None) -> int:
    from ddscbf_gp.systems import load_system

    from ..sections.logs import figure
    from ..stages.logs import figure_arrays, fit, logs_experiment

    ap = argparse.ArgumentParser(prog="python -m reports.figures.logs")
    ap.add_argument("--transitions", type=int, default=10_000)
    ap.add_argument("--target", choices=("sigma", "delta"), default="sigma")
    ap.add_argument("--noise-scale", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    exp = logs_experiment(
        noise_scale=args.noise_scale,
        source="rollouts",
        transitions=args.transitions,
        target=args.target,
        trajectories=1,
    )
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    learner, margin, _, log = fit(exp, system)
    arr = figure_arrays(log, system, learner, margin)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(figure(arr))
    excess = float(torch.nan_to_num(torch.as_tensor(arr["fig_error"] - arr["fig_margin"]), nan=-1e300).max())
    print(f"wrote {args.out}; max of |Δ−Δ̂| − m over the figure's cells of C: {excess:.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
