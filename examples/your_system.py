"""Tutorial "your system in a file": a factory returning ``make_system(...)``, loaded by ``file.py:factory``.

    python examples/your_system.py
    ddscbf-gp simulate examples/your_system.py:make --controller nominal --trajectories 200 --horizon 5

The system: a mildly unstable oscillator x = (position, velocity) with a force input, velocity noise
that grows with the distance from the origin, and an elliptic safe set of the phase plane. Every function
is batched: it takes states ``(B, n)`` and returns the documented shape for all B at once.
"""

from __future__ import annotations

import torch

from ddscbf_gp import Box, DDSCBFError, load_system, make_system
from ddscbf_gp.montecarlo import nominal_policy, rollout


def make(noise_scale: float = 1.0):
    """The factory ``load_system("examples/your_system.py:make", noise_scale=...)`` calls."""
    s = 0.15 * noise_scale

    def f(x):  # (B, 2) -> (B, 2): the known drift
        return torch.stack([x[:, 1], 0.4 * x[:, 0] - 0.5 * x[:, 1]], -1)

    def g(x):  # (B, 2) -> (B, 2, 1): the input acts on the velocity
        return torch.stack([torch.zeros_like(x[:, 0]), torch.ones_like(x[:, 0])], -1).unsqueeze(-1)

    def b(x):  # (B, 2) -> (B, 2, 1): the unknown diffusion; only the simulator (oracle) reads it
        return torch.stack([torch.zeros_like(x[:, 0]), s * (0.5 + x[:, 0].abs())], -1).unsqueeze(-1)

    def h(x):  # (B, 2) -> (B,): safe where h ≥ 0 (inside an ellipse)
        return 1.0 - x[:, 0] ** 2 - 0.5 * x[:, 1] ** 2

    def nominal(x):  # (B, 2) -> (B, 1): a weak controller that does not keep the state in C on its own
        return (-0.2 * x[:, 0]).unsqueeze(-1)

    return make_system(
        name="oscillator",
        f=f,
        g=g,
        b=b,
        h=h,
        domain=Box(low=(-1.2, -1.6), high=(1.2, 1.6)),  # the compact state box X
        inputs=Box(low=(-3.0,), high=(3.0,)),  # the input box U
        nominal=nominal,
        params={"noise_scale": noise_scale},  # recorded in bundles and fingerprints
    )


def main(*, noise_scale: float = 1.0, states: int = 256, horizon: float = 5.0) -> dict:
    system = load_system(f"{__file__}:make", noise_scale=noise_scale)  # what the CLI does with file.py:make
    print(system)  # name, n, p, d, the boxes, sup_C h
    x = system.barrier.sample(states, torch.Generator().manual_seed(0))  # (states, n) uniform in C
    ev = system.barrier.evaluate(x)  # value (B,), gradient (B, n), Hessian (B, n, n): autograd unless given
    lie_g = torch.einsum("bn,bnp->bp", ev.grad, system.dynamics.g(x))  # L_g h, (B, p)
    print(f"h on {states} states of C: min {float(ev.value.min()):.3f}, sup_C h = {system.barrier.sup():.3f}")
    print(
        f"|L_g h| < 1e-3 on {100 * float((lie_g.abs() < 1e-3).double().mean()):.1f}% of them (degree-1 check)"
    )
    # make_system probes every function on a batch of X: a wrong shape is one error naming it
    try:
        make_system(
            name="broken",
            f=lambda x: x,
            g=lambda x: torch.ones(x.shape[0], 2),  # should be (B, 2, 1)
            h=lambda x: 1.0 - (x**2).sum(-1),
            domain=Box(low=(-1.0, -1.0), high=(1.0, 1.0)),
            inputs=Box(low=(-1.0,), high=(1.0,)),
            noise_dim=1,
        )
    except DDSCBFError as exc:  # here a ShapeError
        print(f"a wrong g is refused: {exc}")
    # the nominal controller alone, closed loop under the true noise (the simulator samples b; you never see it)
    res = rollout(system, nominal_policy(system, "nominal"), x, dt=0.01, horizon=horizon, seed=1)
    summ = res.summary()
    lo, hi = summ["ci95"]
    print(
        f"nominal controller: safe rate {100 * summ['safe_rate']:.1f}% (95% CI {100 * lo:.1f}–{100 * hi:.1f}%)"
    )
    return {
        "n": system.n,
        "p": system.p,
        "d": system.d,
        "sup_h": system.barrier.sup(),
        "safe_rate": summ["safe_rate"],
    }


if __name__ == "__main__":
    main()
