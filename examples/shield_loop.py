"""Tutorial "a shield in your control loop": learn Δ once, deploy the bundle, filter every input.

    python examples/shield_loop.py

``learn`` collects Algorithm-1 data through the system's sampler, fits the GP and its margin (one
``LearnedDelta``); ``Shield`` is the DDSCBF-GP filter around *your* controller. The plant here is the
system's own simulator (``System.sampler()``: it draws Euler–Maruyama transitions and exposes no b),
standing in for your robot; 64 copies of it run side by side as one batch ``(B, n)``, with and without
the CBF shield (Δ̂ ≡ 0) and the DDSCBF-GP shield, on the same noise.
"""

from __future__ import annotations

import numpy as np
import torch

from ddscbf_gp import LearnedDelta, Shield, learn, load_system


def main(
    *,
    system_spec: str = "pendulum",
    noise_scale: float = 10.0,
    points: int = 60,
    draws: int = 2_000,
    plants: int = 64,
    steps: int = 400,
    margin: str = "auto",
    out: str = "learned.pt",
) -> dict:
    system = load_system(system_spec, noise_scale=noise_scale)
    learned = learn(system, points=points, draws=draws, seed=0, margin=margin)  # auto: the band (n = 2)
    print(learned)
    learned.save(out)  # the deployable bundle: model, margin, config, versions, system fingerprint
    deployed = LearnedDelta.load(out, system=system)  # refuses a bundle fitted for another system
    shield = Shield(system, learned=deployed, alpha=0.1)

    dt, sampler = 0.01, system.sampler()
    gen = torch.Generator().manual_seed(1)
    x0 = system.barrier.sample(plants, gen, h_min=0.05)  # (B, n) start states in C
    xi = torch.randn(steps, plants, system.d, generator=gen, dtype=torch.float64)  # common noise, (T, B, d)
    safe = {}
    cbf = Shield(system, learned=None, alpha=0.1)  # the deterministic CBF: Δ̂ ≡ 0, no margin
    for name, filt in (("no shield", None), ("CBF shield", cbf), ("DDSCBF-GP shield", shield)):
        x, ok = x0.clone(), torch.ones(plants, dtype=torch.bool)  # a plant that leaves C ∩ X stops there
        for k in range(steps):
            xa = x[ok]  # the plants still in C, (B', n)
            u_nom = system.nominal(xa)  # your controller: (B', p)
            u = u_nom if filt is None else filt(xa, u_nom)  # the filtered input, (B', p)
            xn = sampler.step(xa, u, dt, xi[k][ok])  # your plant: one Euler–Maruyama step of the SDE
            inside = system.barrier.contains(xn) & system.dynamics.domain.contains(xn)
            x[ok] = torch.where(inside[:, None], xn, xa)
            ok[ok.clone()] = inside
        safe[name] = float(ok.double().mean())
        print(f"{name:>18}: {100 * safe[name]:.1f}% of {plants} plants stayed in C for {steps * dt:g} s")

    # one state at a time, as in a real loop; numpy in, numpy out; the diagnostics of one call
    x1 = np.asarray(system.barrier.argmax().tolist())
    out1 = shield.filter(x1, np.zeros(system.p))
    print(out1)  # status, constraint value, margin, Δ̂, h, fallback
    return {"safe": safe, "u": np.asarray(shield(x1, np.zeros(system.p)))}


if __name__ == "__main__":
    main()
