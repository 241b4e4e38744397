"""Tutorial "when your model's f is wrong": learn the drift error from the same transitions as Δ.

    python examples/model_mismatch.py

The plant is the pendulum with a payload (25 % more gravity torque) and hinge friction that the model's f
lacks (``load_system("pendulum-mismatch")``; your own plant: ``make_system(..., f=model_f, f_true=plant_f)``
in a simulator, or just your logs). ``learn(..., drift="learn")`` estimates ``d = f_true − f`` from the
mean innovations, keeps a GP on each row where the data show a drift (``drift_structure``: the rows that
may be wrong; θ̇ = ω is kinematics), removes it from the Δ estimate and adds ``∇h·d̂`` and its margin to the
filter. Two shields run on the same plants and noise: one whose Δ model trusts f, one with the drift.
"""

from __future__ import annotations

import torch

from ddscbf_gp import Learned, Shield, learn, load_system


def main(
    *,
    points: int = 120,
    draws: int = 10_000,
    plants: int = 200,
    steps: int = 650,
    margin: str = "auto",
    out: str = "mismatch.pt",
) -> dict:
    system = load_system("pendulum-mismatch")
    trusting = learn(
        system, points=points, draws=draws, seed=0, margin=margin
    )  # Δ only: the model's f is taken as the plant's
    learned = learn(
        system, points=points, draws=draws, seed=0, margin=margin, drift="learn", drift_structure=[1]
    )
    for row, test in learned.drift.tests.items():
        print(
            f"row {row}: {test['decision']}"
            + (f" (χ² p = {test['p_value']:.2g})" if "p_value" in test else "")
        )
    learned.save(out)  # the bundle holds the drift model and its margins too
    shields = {
        "Δ model, f trusted": Shield(system, learned=trusting),
        "Δ and drift learned": Shield(system, learned=Learned.load(out, system=system)),
    }
    dt, sampler = 0.01, system.sampler()  # the plant: steps f_true (hidden), the shields see only f
    gen = torch.Generator().manual_seed(1)
    x0 = system.barrier.sample(plants, gen, h_min=0.1)
    xi = torch.randn(steps, plants, system.d, generator=gen, dtype=torch.float64)
    safe = {}
    for name, shield in shields.items():
        x, ok = x0.clone(), torch.ones(plants, dtype=torch.bool)
        for k in range(steps):
            xa = x[ok]
            u = shield(xa, system.nominal(xa))
            xn = sampler.step(xa, u, dt, xi[k][ok])
            inside = system.barrier.contains(xn) & system.dynamics.domain.contains(xn)
            x[ok] = xn
            ok[ok.clone()] = inside
        safe[name] = float(ok.double().mean())
        print(f"{name}: {100 * safe[name]:.1f}% of {plants} plants stayed in C for {steps * dt:g} s")
    return {"safe": safe, "tests": learned.drift.tests}


if __name__ == "__main__":
    main()
