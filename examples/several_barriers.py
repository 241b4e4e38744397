"""Tutorial "several barriers and relative degree two": obstacles on positions, speed limits on velocities.

    python examples/several_barriers.py

Safe means every h_j ≥ 0 (and x ∈ X). A disc obstacle on the positions of a double integrator has
relative degree 2 (L_g h ≡ 0): the filter enforces the stochastic high-order condition on
ψ = L_f h + Δ̂_h − m_h + α₁h, i.e. L_f ψ + L_g ψ u + Δ̂_ψ − m_ψ ≥ −α₂ψ; the speed limits have degree 1.
All constraints go into one QP per state: ``Shield`` in a control loop, and the experiment runner
(``experiments.run_experiment``, the path of ``ddscbf-gp run obstacles``) for Monte Carlo.
"""

from __future__ import annotations

import torch

from ddscbf_gp import Box, Shield, make_system
from ddscbf_gp.barriers import ball, box_limits
from ddscbf_gp.experiments import run_experiment
from ddscbf_gp.experiments.schema import experiment_from_dict


def my_system(noise_scale: float = 1.0):
    """A planar double integrator x = (p_x, p_y, v_x, v_y) with one disc obstacle and per-axis speed faces."""

    def f(x):  # (B, 4) -> (B, 4): ṗ = v, v̇ = 0 (+ u)
        return torch.cat([x[:, 2:], torch.zeros_like(x[:, 2:])], -1)

    def g(x):  # (B, 4) -> (B, 4, 2): u is the acceleration
        out = x.new_zeros(x.shape[0], 4, 2)
        out[:, 2, 0] = out[:, 3, 1] = 1.0
        return out

    def b(x):  # (B, 4) -> (B, 4, 4): velocity noise
        return torch.diag_embed(x.new_tensor([0.0, 0.0, 0.1, 0.1]).expand(x.shape[0], 4) * noise_scale)

    barriers = [
        ball((2.0, 0.2), 0.4, n=4, coords=[0, 1], name="disc", degree=2, alpha1=2.0, alpha2=5.0),  # keep out
        *box_limits((-1.0, -1.0), (1.0, 1.0), n=4, coords=[2, 3], name="speed", sharpness=4.0, alpha=0.1),
    ]
    return make_system(
        name="one-disc",
        f=f,
        g=g,
        b=b,
        barriers=barriers,
        domain=Box(low=(-1.0, -2.0, -1.5, -1.5), high=(4.0, 2.0, 1.5, 1.5)),
        inputs=Box(low=(-2.0, -2.0), high=(2.0, 2.0)),
        nominal=lambda x: (-(x[:, :2] - x.new_tensor([3.5, 0.0])) - 1.5 * x[:, 2:]).clamp(-2.0, 2.0),
    )


def main(*, trajectories: int = 100, points: int = 40, draws: int = 1_000, horizon: float = 3.0) -> dict:
    system = my_system()
    for spec in system.barriers:
        print(f"{spec.name}: relative degree {spec.degree}")
    # the CBF shield (Δ̂ ≡ 0) on a batch of states: one QP per state, every barrier's constraint in it
    shield = Shield(
        system, alpha=1.0
    )  # learned=Learned.load(...) for DDSCBF-GP (a Σ model, see logs-to-sigma)
    x = torch.tensor([[0.0, 0.1, 1.0, 0.0], [1.2, 0.2, 1.0, 0.0]], dtype=torch.float64)  # (B, n)
    out = shield.filter(x, system.nominal(x))  # u (B, p); constraint, margin, Δ̂, h: (B, m), one per barrier
    print(
        f"CBF shield at two states heading for the disc: u = {out.u.tolist()}, nominal {system.nominal(x).tolist()}"
    )
    print(f"constraint values per barrier {out.barriers}: {out.constraint.tolist()}")
    print(
        f"QP status {out.status}, fallback to the most-safe input {out.fallback.tolist()}"
    )  # the 2nd is too late

    # an experiment on this system at a reduced size: CBF, oracle SCBF and DDSCBF-GP on common random numbers.
    # DDSCBF-GP learns one Σ = b bᵀ model (noise on rows 2, 3 of b) that serves every barrier and ψ̂.
    # The full-size two-disc experiment is `ddscbf-gp run obstacles` (ddscbf_gp/experiments/obstacles.toml).
    exp = experiment_from_dict(
        {
            "name": "one-disc",
            "system": f"{__file__}:my_system",
            "horizon": horizon,
            "trajectories": trajectories,
            "methods": ["cbf", "scbf", "ddscbf-gp"],
            "x0": {"kind": "uniform", "h_min": 0.05},
            "data": {"points": points, "draws": draws},
            "gp": {"target": "sigma", "noise_structure": [2, 3], "restarts": 1},
            "filter": {"alpha": 1.0, "qp": "piqp"},
        }
    )
    run = run_experiment(exp, system=system)
    rates = {m: r["safe_rate"] for m, r in run.summary()["methods"].items()}
    for m, r in rates.items():
        print(f"{m:>10}: safe rate {100 * r:.1f}% of {trajectories}")
    return rates


if __name__ == "__main__":
    main()
