"""Issue 14 figure: logged states over C beside the uniform margin m(x) and the error |Δ − Δ̂| of a Σ model.

``python -m reports.logs_figure [--transitions M] [--out FILE.png]``: pendulum ×10, rollouts as in
``pendulum-x10-logs.toml``; three panels on a grid of C: transitions per cell (log scale), the
Σ-mode Lederer margin m(x), and |Δ − Δ̂| (the oracle Δ, for the figure only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

DEFAULT_OUT = Path(__file__).resolve().parent / "out" / "logs_margin_density.png"


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ddscbf_gp.experiments import load_experiment
    from ddscbf_gp.experiments.logged import collect_log
    from ddscbf_gp.learners.sigma import fit_sigma, sigma_cells
    from ddscbf_gp.margins import compute_margin
    from ddscbf_gp.systems import load_system

    ap = argparse.ArgumentParser(prog="python -m reports.logs_figure")
    ap.add_argument("--transitions", type=int, default=10_000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    exp = load_experiment(
        Path(__file__).resolve().parent.parent / "ddscbf_gp" / "experiments" / "pendulum-x10-logs.toml"
    )
    exp = exp.with_overrides(
        **{"data.transitions": args.transitions, "data.episodes": max(100, 3 * args.transitions // 50)}
    )
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    log = collect_log(exp, system)
    cells = sigma_cells(log, system, cells_per_dim=exp.data.cells_per_dim)
    learner = fit_sigma(cells, system_spec=system.spec(), seed=exp.seed).for_barrier(system.barrier)
    margin = compute_margin(
        "lederer", learner, grid=system.barrier.dense_points(4000), domain=system.dynamics.domain
    )
    lo, hi = system.dynamics.domain.low, system.dynamics.domain.high
    g = 120
    xs, ys = np.linspace(lo[0], hi[0], g), np.linspace(lo[1], hi[1], g)
    X, Y = np.meshgrid(xs, ys)
    pts = torch.as_tensor(np.stack([X.ravel(), Y.ravel()], 1))
    inside = system.barrier.contains(pts).numpy()
    m = margin.pointwise(pts).numpy()
    err = (learner.predict(pts).mean - system.oracle.delta(pts, system.barrier)).abs().numpy()
    m[~inside], err[~inside] = np.nan, np.nan
    tr = log.transitions(system).x.numpy()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    H, xe, ye = np.histogram2d(
        tr[:, 0], tr[:, 1], bins=exp.data.cells_per_dim, range=[[lo[0], hi[0]], [lo[1], hi[1]]]
    )
    im0 = axes[0].pcolormesh(
        xe, ye, np.where(H.T > 0, H.T, np.nan), norm=matplotlib.colors.LogNorm(), cmap="viridis"
    )
    axes[0].set_title(f"logged transitions per cell ({tr.shape[0]:,} in all)")
    im1 = axes[1].pcolormesh(X, Y, m.reshape(g, g), cmap="magma")
    axes[1].set_title(f"uniform margin m(x) (global {margin.global_value:.3g})")
    im2 = axes[2].pcolormesh(X, Y, err.reshape(g, g), cmap="magma", vmax=np.nanmax(m))
    axes[2].set_title(r"$|\Delta - \hat\Delta|$ (same colour scale as m)")
    for ax, im in zip(axes, (im0, im1, im2), strict=True):
        ax.contour(
            X, Y, system.barrier.value(pts).numpy().reshape(g, g), levels=[0.0], colors="w", linewidths=1.0
        )
        ax.set_xlabel(r"$\theta$")
        ax.set_ylabel(r"$\dot\theta$")
        fig.colorbar(im, ax=ax)
    fig.suptitle(f"pendulum ×{exp.noise_scale:g}: Σ-mode from {tr.shape[0]:,} logged rollout transitions")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, bbox_inches="tight", dpi=100)
    print(f"wrote {args.out}; max of |Δ−Δ̂| − m over C: {np.nanmax(err - m):.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
