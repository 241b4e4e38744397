"""SingleState: a system's float f, g, h, ∇h for one state — checked against the torch functions, used by Shield."""

import dataclasses
import math

import pytest
import torch

from ddscbf_gp import ConfigError, Shield, SingleState, learn, load_system
from ddscbf_gp.systems.pendulum import C_LEVEL, GRAVITY, LENGTH, MASS, P


@pytest.fixture(scope="module")
def pendulum():
    return load_system("pendulum")


def _pendulum_single(**change):
    fns = {
        "f": lambda x: (x[1], (GRAVITY / LENGTH) * math.sin(x[0])),
        "g": lambda x: ((0.0,), (1.0 / (MASS * LENGTH**2),)),
        "h": lambda x: C_LEVEL - (P[0][0] * x[0] ** 2 + 2 * P[0][1] * x[0] * x[1] + P[1][1] * x[1] ** 2),
        "grad": lambda x: (
            -2.0 * (P[0][0] * x[0] + P[0][1] * x[1]),
            -2.0 * (P[0][1] * x[0] + P[1][1] * x[1]),
        ),
    }
    fns.update(change)
    return SingleState(**fns)


@pytest.mark.parametrize("name", ["pendulum", "polynomial"])
def test_builtin_float_path_gives_the_torch_path(name):
    """The built-in systems' float functions give the same filter outputs as the torch single-state path."""
    system = load_system(name)
    assert system.single_state is not None
    bare = dataclasses.replace(system, single_state=None)
    ld = learn(system, points=40, draws=1_000, seed=0, restarts=1, margin="lederer")
    gen = torch.Generator().manual_seed(5)
    x = system.barrier.sample(300, gen)
    u = torch.empty(300, 1, dtype=torch.float64).uniform_(-8.0, 8.0, generator=gen)
    for lrn in (None, ld):
        fast, slow = Shield(system, lrn), Shield(bare, lrn)
        assert fast._single_state is not None and slow._single_state is None
        for i in range(300):
            a, b = fast.filter(x[i].numpy(), u[i].numpy()), slow.filter(x[i].numpy(), u[i].numpy())
            assert abs(float(a.u[0]) - float(b.u[0])) <= 1e-12
            assert abs(a.constraint - b.constraint) <= 1e-12 and abs(a.h - b.h) <= 1e-15
            assert a.status == b.status and a.fallback == b.fallback


def test_pair_with_single_state(pendulum):
    shield = Shield((pendulum.dynamics, pendulum.barrier), single_state=_pendulum_single())
    ref = Shield(dataclasses.replace(pendulum, single_state=None))
    x = pendulum.barrier.sample(50, torch.Generator().manual_seed(1))
    for xi in x:
        assert (
            abs(float(shield(xi, torch.tensor([3.0]))[0]) - float(ref(xi, torch.tensor([3.0]))[0])) <= 1e-12
        )


@pytest.mark.parametrize(
    "change, match",
    [
        ({"h": lambda x: C_LEVEL + 1e-6 - x[0] * x[0]}, r"single_state\.h of .*: .* but the batched h gives"),
        (
            {"grad": lambda x: (-2.0 * (P[0][0] * x[0] + P[0][1] * x[1]), 0.0)},
            r"single_state\.grad of",
        ),
        ({"f": lambda x: (x[1], (GRAVITY / LENGTH) * x[0])}, r"single_state\.f of"),  # sin θ ≈ θ: a defect
        (
            {"g": lambda x: (0.0, 1.0 / (MASS * LENGTH**2))},
            r"single_state\.g of .*got shape \(2,\).*expected \(2, 1\)",
        ),
        ({"h": lambda x: x[2]}, r"single_state\.h of .*raised IndexError"),
    ],
)
def test_a_float_function_that_differs_is_refused(pendulum, change, match):
    """Each defect (a shifted h, a wrong ∇h entry, a linearised f, a g of the wrong shape, a crash) is caught."""
    with pytest.raises(ConfigError, match=match):
        Shield(pendulum, single_state=_pendulum_single(**change))


def test_small_linearisation_error_is_caught(pendulum):
    """sin θ vs θ − θ³/6 differs by ≤ θ⁵/120 ≈ 2.6e-4 on X: far above the 1e-9 tolerance, so it is refused."""
    with pytest.raises(ConfigError, match=r"single_state\.f"):
        Shield(
            pendulum,
            single_state=_pendulum_single(f=lambda x: (x[1], (GRAVITY / LENGTH) * (x[0] - x[0] ** 3 / 6))),
        )


def test_not_a_single_state_and_multibarrier_refused(pendulum):
    with pytest.raises(ConfigError, match="single_state: got dict"):
        Shield(pendulum, single_state={"f": None})
    obstacles = load_system("obstacles")
    assert obstacles.single_state is None
    from ddscbf_gp.systems.base import make_system

    spec = obstacles.barriers
    with pytest.raises(ConfigError, match="single_state: not supported with barriers"):
        make_system(
            name="o",
            f=obstacles.dynamics.f,
            g=obstacles.dynamics.g,
            noise_dim=obstacles.d,
            domain=obstacles.dynamics.domain,
            inputs=obstacles.dynamics.inputs,
            barriers=spec,
            single_state=_pendulum_single(),
        )
