"""Tutorial "from trajectory logs to a Σ model": no resets, one model of Σ(x) = b bᵀ for any barrier.

    python examples/logs_to_sigma.py

A robot produces trajectory logs (episodes of consecutive states and inputs), not the repeated resets of
Algorithm 1. Here the logs come from the pendulum's simulator at noise ×10 under its nominal law plus
exploration noise (``collect_rollouts``); with your robot, write a CSV with the columns
``episode, t, x0..x{n-1}, u0..u{p-1}`` and read it with ``load_log``. The innovations
e = x' − x − F dt of each transition give unbiased targets e eᵀ/dt of Σ(x); the log is aggregated into
cells of X and one GP is fitted per entry of Σ. Δ̂_h = ½ tr(Σ̂ ∇²h) then serves every barrier h of the
same state space — also one written after the data were taken — with its uniform margin
½ Σ_kl |∇²h_kl| m_kl(x) (per-entry Lederer bounds, a union bound over the entries).
"""

from __future__ import annotations

import torch

from ddscbf_gp import Barrier, Learned, Shield, learn, load_system
from ddscbf_gp.data import RolloutConfig, collect_rollouts, load_log
from ddscbf_gp.margins import compute_margin


def tilted_ellipse(system) -> Barrier:
    """A second barrier, written after the data: h₂ = 0.5 − ‖x − c‖²_Q with a tilted Q (constant Hessian)."""
    c = torch.tensor([0.05, 0.0], dtype=torch.float64)
    Q = torch.tensor([[8.0, 2.0], [2.0, 1.5]], dtype=torch.float64)

    def h(x):  # (B, 2) -> (B,)
        z = x - c
        return 0.5 - ((z @ Q) * z).sum(-1)

    return Barrier(
        h,
        domain=system.dynamics.domain,
        grad=lambda x: -2.0 * (x - c) @ Q,  # (B, 2)
        hessian=lambda x: (-2.0 * Q).expand(x.shape[0], 2, 2).clone(),  # (B, 2, 2)
        name="h2 (tilted ellipse)",
    )


def main(
    *,
    episodes: int = 300,
    transitions: int = 10_000,
    cells_per_dim: int = 16,
    margin: str = "auto",
    out: str = "log.csv",
) -> dict:
    system = load_system("pendulum", noise_scale=10.0)
    cfg = RolloutConfig(
        episodes=episodes, episode_horizon=2.0, exploration=1.0, transitions=transitions, seed=0
    )
    log = collect_rollouts(system, cfg)  # a TransitionLog: episode, t, x (rows, n), u (rows, p)
    log.to_csv(out)  # the same format your robot's logs come in
    log = load_log(out, system)  # validated: widths, finite values, increasing t per episode
    print(f"{log.episodes} episodes, {log.num_transitions} transitions")

    # targets e eᵀ/dt aggregated per cell, one GP per learned entry of Σ, the margin of the system's barrier
    learned = learn(log, system=system, target="sigma", cells_per_dim=cells_per_dim, seed=0, margin=margin)
    sigma = learned.model  # the barrier-agnostic Σ model
    grid = system.margin_grid(seed=0)  # (G, n): the grid of C every margin's sup is taken over
    results = {}
    for barrier in (system.barrier, tilted_ellipse(system)):
        model = sigma.for_barrier(barrier)  # Δ̂_h = ½ tr(Σ̂ ∇²h), no refit
        m = compute_margin(margin, model, grid=grid, domain=system.dynamics.domain, delta=0.05)
        pred = model.predict(grid)
        results[barrier.name] = {
            "sup_margin": m.global_value,
            "sup_abs_delta_hat": float(pred.mean.abs().max()),
        }
        print(
            f"{barrier.name}: sup |Δ̂| {results[barrier.name]['sup_abs_delta_hat']:.3g}, uniform margin sup {m.global_value:.3g}"
        )
    learned.save("sigma.pt")  # one bundle: `ddscbf-gp run my.toml --model sigma.pt`, or a Shield in your loop
    shield = Shield(system, Learned.load("sigma.pt", system=system))
    x = system.barrier.sample(1, torch.Generator().manual_seed(0))[0]  # a state of C, (n,)
    print(f"shield at {x.tolist()}: {shield.filter(x, torch.zeros(system.p, dtype=torch.float64))}")
    return results


if __name__ == "__main__":
    main()
