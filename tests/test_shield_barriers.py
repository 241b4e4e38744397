"""The Shield on systems with several barriers and relative degree two: the obstacles system, Σ models
learned from trajectory logs into one bundle, and the systems it must refuse."""

import re
from pathlib import Path

import pytest
import torch

from ddscbf_gp import ConfigError, Learned, ModelError, Shield, learn, load_system
from ddscbf_gp.barriers import composite_barrier, half_space
from ddscbf_gp.data import RolloutConfig, collect_rollouts
from ddscbf_gp.systems import make_system

ROOT = Path(__file__).resolve().parent.parent


def _min_h(system, x):
    return torch.stack([s.h(x) for s in system.barriers], -1).amin(-1)


@pytest.fixture(scope="module")
def obstacles_sigma():
    """A Σ model of the obstacles system (noise ×2) from a small exploratory log, and its system."""
    system = load_system("obstacles", noise_scale=2.0)
    log = collect_rollouts(system, RolloutConfig(episodes=40, episode_horizon=1.0, exploration=0.5, seed=0))
    return system, learn(log, system=system, target="sigma", cells_per_dim=6, restarts=1, margin="lederer")


@pytest.mark.slow
def test_noise_free_obstacles_shield_keeps_every_start_safe():
    """No noise, 200 states of C at rest, the system's nominal law: no trajectory touches a disc or a speed
    limit in 6 s (the filter enforces each barrier's own constraint, degree 2 for the discs). A filter on the
    composite min_j h_j as one degree-1 barrier is refused instead (next test): it let most of them crash."""
    system = load_system("obstacles", noise_scale=0.0)
    shield = Shield(system, alpha=1.0)
    assert shield.config.qp == "enum" and shield.method == "cbf"
    x = system.barrier.sample(200, torch.Generator().manual_seed(0))
    x[:, 2:] = 0.0
    assert bool((_min_h(system, x) > 0).all())
    f, g = system.dynamics.f, system.dynamics.g
    worst = _min_h(system, x)
    for _ in range(600):
        u = shield(x, system.nominal(x))
        x = x + 0.01 * (f(x) + torch.einsum("bnp,bp->bn", g(x), u))
        worst = torch.minimum(worst, _min_h(system, x))
    assert int((worst <= 0).sum()) == 0, f"{int((worst <= 0).sum())} of 200 trajectories left C"


def test_composite_barrier_as_one_degree_one_barrier_is_refused():
    """``(dynamics, min_j h_j)``: L_g h ≡ 0 wherever a disc is the minimum — one line naming the fix."""
    system = load_system("obstacles", noise_scale=0.0)
    bar = composite_barrier(system.barriers, system.dynamics.domain)
    with pytest.raises(ConfigError, match=r"L_g h ≈ 0 on \d+% of C.*degree=2") as exc:
        Shield((system.dynamics, bar))
    assert "\n" not in str(exc.value)


def test_several_barriers_refuse_a_delta_model_strict_mode_and_exact_qp(obstacles_sigma):
    system, _ = obstacles_sigma
    pend = load_system("pendulum")
    delta_model = learn(pend, points=30, draws=500, seed=0, margin="lederer")
    with pytest.raises(ModelError, match="does not match"):
        Shield(system, delta_model)
    with pytest.raises(ConfigError, match="target: system obstacles has 6 barriers"):
        learn(system, target="delta", points=10, draws=10)
    with pytest.raises(ConfigError, match="relaxed"):
        Shield(system, mode="strict")
    with pytest.raises(ConfigError, match="'enum' or 'piqp'"):
        Shield(system, qp="exact")


def test_sigma_bundle_round_trip_filters_identically(obstacles_sigma, tmp_path):
    """A Σ model saved and loaded gives the same inputs, margins and Δ̂ (bitwise) at 64 states, torch and
    numpy, batched and single; per barrier, its margins are the ones computed at fit time."""
    system, learned = obstacles_sigma
    assert learned.target == "sigma" and set(learned.margins) == {s.name for s in system.barriers}
    path = learned.save(tmp_path / "obstacles.pt")
    loaded = Learned.load(path, system=system)
    a, b = Shield(system, learned, alpha=1.0), Shield(system, loaded, alpha=1.0)
    x = system.barrier.sample(64, torch.Generator().manual_seed(1))
    x[:, 2:] = 0.3
    u_nom = system.nominal(x)
    oa, ob = a.filter(x, u_nom), b.filter(x, u_nom)
    for key in ("u", "constraint", "margin", "delta", "h"):
        assert torch.equal(getattr(oa, key), getattr(ob, key)), key
    assert oa.margin.shape == (64, len(system.barriers)) and oa.barriers == b.filter(x[0], u_nom[0]).barriers
    one = b.filter(x[0].numpy(), u_nom[0].numpy())
    assert one.u.shape == (2,) and one.margin.shape == (len(system.barriers),)
    assert torch.allclose(torch.as_tensor(one.u), oa.u[0], atol=1e-12)
    assert bool((oa.margin > 0).all())  # a uniform margin on every barrier's Itô term


def test_sigma_model_of_the_wrong_system_is_refused(obstacles_sigma, tmp_path):
    system, learned = obstacles_sigma
    path = learned.save(tmp_path / "o.pt")
    from ddscbf_gp.systems.obstacles import obstacles

    other = obstacles(2.0, kp=2.0)
    with pytest.raises(ModelError, match="params"):
        Learned.load(path, system=other)


def test_degree_two_half_space_wall_with_cbf_terms():
    """The textbook HOCBF wall ``p ≤ 1`` of a double integrator (degree 2, affine h): at rest next to the wall
    under a nominal push the Shield brakes, and h stays positive in a noise-free run."""
    wall = half_space([1.0], 1.0, n=2, coords=[0], name="wall", degree=2, alpha1=2.0, alpha2=5.0)
    system = make_system(
        name="double-integrator",
        f=lambda x: torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], -1),
        g=lambda x: torch.stack([torch.zeros_like(x[:, :1]), torch.ones_like(x[:, :1])], 1),
        b=lambda x: torch.zeros(x.shape[0], 2, 1, dtype=x.dtype),
        barriers=[wall],
        domain=((-3.0, -3.0), (3.0, 3.0)),
        inputs=((-2.0,), (2.0,)),
    )
    shield = Shield(system)
    x = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    worst = float("inf")
    for _ in range(500):
        u = shield(x, torch.ones(1, 1, dtype=torch.float64))
        x = x + 0.01 * torch.stack([x[:, 1], u[:, 0]], -1)
        worst = min(worst, float(wall.h(x)[0]))
    assert worst > 0


def test_psi_hessian_at_one_state_matches_autograd_on_a_curved_face(obstacles_sigma):
    """∇²ψ̂ of a degree-2 barrier with a non-constant ∇²h (an exponential face in v_x) at B = 1 and at
    B = 40 equals autograd's: the constant-Hessian shortcut is decided from the barrier, not from the batch."""
    from ddscbf_gp.barriers import Barrier
    from ddscbf_gp.filters import sigma_margin_fn, sigma_terms

    system, learned = obstacles_sigma

    def h(x):
        return 1.0 - torch.exp(2.0 * (x[:, 2] - 1.5))  # a face in v_x, where Σ̂ is large

    def grad(x):
        g = torch.zeros_like(x)
        g[:, 2] = -2.0 * torch.exp(2.0 * (x[:, 2] - 1.5))
        return g

    def hess(x):  # analytic: the closed-form ∇²ψ̂ path is taken only with one
        H = x.new_zeros(x.shape[0], 4, 4)
        H[:, 2, 2] = -4.0 * torch.exp(2.0 * (x[:, 2] - 1.5))
        return H

    face = Barrier(h=h, name="face", degree=2, alpha1=2.0, alpha2=5.0, grad=grad, hessian=hess)
    sysf = make_system(
        name="face",
        f=system.dynamics.f,
        g=system.dynamics.g,
        b=lambda x: torch.zeros(x.shape[0], 4, 4, dtype=x.dtype),
        barriers=[face],
        domain=system.dynamics.domain,
        inputs=system.dynamics.inputs,
    )
    grid = sysf.dynamics.domain.uniform(200, torch.Generator().manual_seed(0))
    fn = sigma_margin_fn("none", grid=grid, domain=sysf.dynamics.domain, delta=0.05, beta=None, epsilon=0.0)
    _, parts = sigma_terms(learned.model, sysf, fn)
    model = parts["face"]["model_psi"]
    psi = model.barrier.h  # ψ̂ itself; its Hessian by autograd is the reference
    x = sysf.barrier.sample(40, torch.Generator().manual_seed(2))
    for xb in (x[:1], x):
        fast = model.barrier.hessian(xb)
        auto = Barrier(psi, domain=sysf.dynamics.domain).autograd(xb).hess
        assert float((fast - auto).abs().max()) <= 1e-9 * (1 + float(auto.abs().max()))


def test_psi_hessian_of_a_disc_matches_autograd(obstacles_sigma):
    """∇²ψ̂ of the obstacles' discs (quadratic h, affine f: ∇²(∇h·f + α₁h) is constant and taken once from the
    probe states, plus the closed-form Σ_e w_e ∇²μ_e) equals autograd's Hessian of ψ̂ at B = 1 and B = 40."""
    from ddscbf_gp.barriers import Barrier
    from ddscbf_gp.filters import sigma_margin_fn, sigma_terms

    system, learned = obstacles_sigma
    grid = system.dynamics.domain.uniform(200, torch.Generator().manual_seed(0))
    fn = sigma_margin_fn("none", grid=grid, domain=system.dynamics.domain, delta=0.05, beta=None, epsilon=0.0)
    _, parts = sigma_terms(learned.model, system, fn)
    x = system.barrier.sample(40, torch.Generator().manual_seed(3))
    discs = [b.name for b in system.barriers if b.degree == 2]
    assert discs
    for name in discs:
        model = parts[name]["model_psi"]
        for xb in (x[:1], x):
            fast = model.barrier.hessian(xb)
            auto = Barrier(model.barrier.h, domain=system.dynamics.domain).autograd(xb).hess
            assert float((fast - auto).abs().max()) <= 1e-9 * (1 + float(auto.abs().max())), name


def test_readme_several_barriers_snippet_runs(tmp_path, monkeypatch):
    """README's several-barriers block, verbatim: a Σ model from a TransitionLog, saved, loaded, filtered in a
    user loop through both discs (degree 2) and the speed limits; the loop stays in C."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- snippet: several-barriers[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, "README: the several-barriers snippet is missing"
    code = m.group(1)
    assert len(code.strip().splitlines()) <= 15
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md:several-barriers", "exec"), ns)  # noqa: S102 - the documented snippet
    system, x, shield = ns["system"], ns["x"], ns["shield"]
    assert (tmp_path / "obstacles.pt").is_file() and shield.learned.target == "sigma"
    assert bool(system.barrier.contains(x[None])[0])
    out = shield.filter(x, system.nominal(x[None])[0])
    assert out.margin.shape == (len(system.barriers),) and len(out.barriers) == len(system.barriers)
