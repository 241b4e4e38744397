"""Foundation: systems, barrier calculus, Euler–Maruyama, loader, CLI."""

import json
import math

import numpy as np
import pytest
import torch
from scipy import stats as sps
from typer.testing import CliRunner

from ddscbf_gp import (
    Box,
    ConfigError,
    DDSCBFError,
    DomainError,
    NumericalError,
    ShapeError,
    SystemLoadError,
    load_system,
    make_system,
)
from ddscbf_gp.barriers import Barrier
from ddscbf_gp.cli import app
from ddscbf_gp.montecarlo import nominal_policy, rollout
from ddscbf_gp.sde import check_dt, em_step, make_generator


@pytest.mark.parametrize("name", ["pendulum", "polynomial", "benchmark4d"])
def test_autograd_hessian_matches_analytic(name):
    s = load_system(name)
    x = s.barrier.sample(64, make_generator(0))
    auto = s.barrier.autograd(x)
    assert torch.allclose(auto.grad, s.barrier.gradient(x), atol=1e-12)
    assert torch.allclose(auto.hess, s.barrier.hessian(x), atol=1e-12)


def test_lie_derivatives_pendulum_closed_form():
    s = load_system("pendulum")
    x = s.barrier.sample(32, make_generator(1))
    th, om = x[:, 0], x[:, 1]
    dyn = s.dynamics
    lf, lg = s.barrier.lie(dyn.f(x), dyn.g(x), s.barrier.gradient(x))
    r3 = math.sqrt(3)
    exp_lf = -(2 * r3 * th + 2 * om) * om - (2 * th + 2 * r3 * om) * (10 / 0.7) * torch.sin(th)
    exp_lg = -(2 * th + 2 * r3 * om) / 0.49
    assert torch.allclose(lf, exp_lf, atol=1e-12) and torch.allclose(lg[:, 0], exp_lg, atol=1e-12)


def test_true_delta_closed_forms():
    pen, pol = load_system("pendulum", noise_scale=2.0), load_system("polynomial")
    x = pen.barrier.sample(16, make_generator(2))
    assert torch.allclose(pen.oracle.delta(x, pen.barrier), -math.sqrt(3) * (0.2 * x[:, 0]) ** 2)
    y = pol.barrier.sample(16, make_generator(3))
    assert torch.allclose(pol.oracle.delta(y, pol.barrier), -((0.1 * y[:, 1]) ** 2))


def test_safe_set_sampling_and_grid():
    s = load_system("polynomial")
    pts = s.barrier.sample(500, make_generator(4), h_min=0.5)
    assert (
        pts.shape == (500, 2)
        and (s.barrier.value(pts) >= 0.5).all()
        and s.dynamics.domain.contains(pts).all()
    )
    sob = s.barrier.sample(200, make_generator(4), method="sobol")
    assert (s.barrier.value(sob) >= 0).all()
    grid = s.barrier.grid(41)
    assert (s.barrier.value(grid) >= 0).all() and grid.shape[0] > 500
    # sup by optimisation when no closed form is given
    b = Barrier(s.barrier.h, domain=s.dynamics.domain)
    assert abs(b.sup() - 3.0) < 1e-9


@pytest.mark.statistical
def test_em_one_step_mean_and_covariance(stat_seed):
    """Empirical mean and covariance of one EM step equal F dt and b bᵀ dt.

    For M i.i.d. draws, each coordinate of (x' − x − F dt)/√dt is exactly N(0, (bbᵀ)_kk); the
    sample mean's z-score and the sample variance's chi-square statistic are tested at a
    two-sided level of 1e-4 each; with 4 tests the family-wise false-failure probability is ≤ 4e-4.
    """
    s = load_system("benchmark2d", noise_scale=3.0)
    sampler = s.sampler()
    x = torch.tensor([[0.4, -0.3]], dtype=torch.float64)
    M, dt = 200_000, 0.01
    gen = make_generator(stat_seed)
    xi = torch.randn(1, M, s.d, generator=gen, dtype=torch.float64)
    draws = sampler.step_draws(x, torch.zeros(1, s.p, dtype=torch.float64), dt, xi)[0]
    F = s.dynamics.drift(x, torch.zeros(1, s.p, dtype=torch.float64))[0]
    e = (draws - x[0] - F * dt) / math.sqrt(dt)
    bb = (s.oracle.b(x)[0] @ s.oracle.b(x)[0].T).numpy()
    zq = sps.norm.ppf(1 - 0.5e-4)
    for k in range(2):
        sd = math.sqrt(bb[k, k])
        z = float(e[:, k].mean()) / (sd / math.sqrt(M))
        assert abs(z) < zq
        chi = float(((e[:, k]) ** 2).sum()) / bb[k, k]
        lo, hi = sps.chi2.ppf(0.5e-4, M), sps.chi2.ppf(1 - 0.5e-4, M)
        assert lo < chi < hi
    emp_cov = np.cov(e.numpy().T)
    assert np.allclose(emp_cov, bb, atol=6 * bb.max() / math.sqrt(M) * 3)


@pytest.mark.statistical
def test_em_strong_order_half(stat_seed):
    """Strong order ½ of EM against the exact solution of geometric Brownian motion dX = a X dt + s X dW.

    The mean absolute endpoint error at dt = T/2^k (k = 2..7) is estimated from 4000 paths
    sharing one Brownian path per resolution; the fitted log-log slope has a standard error
    ≈ 0.02 here, and the band [0.35, 0.75] lies > 7 SE from 0.5 on either side (false-failure
    probability < 1e-10 under the CLT); for this multiplicative noise the slope is 0.5 in theory.
    """
    from ddscbf_gp.stats import loglog_slope

    a, s_, T, M = 0.5, 0.8, 1.0, 4000
    gen = make_generator(stat_seed)
    fine = 2**10
    dW = torch.randn(M, fine, generator=gen, dtype=torch.float64) * math.sqrt(T / fine)
    W = dW.sum(1)
    exact = torch.exp((a - 0.5 * s_**2) * T + s_ * W)
    errs, dts = [], []
    for k in range(2, 8):
        steps = 2**k
        inc = dW.reshape(M, steps, fine // steps).sum(-1)
        x = torch.ones(M, 1, dtype=torch.float64)
        h = T / steps
        for j in range(steps):
            x = em_step(x, a * x, (s_ * x).unsqueeze(-1), h, (inc[:, j] / math.sqrt(h)).unsqueeze(-1))
        errs.append(float((x[:, 0] - exact).abs().mean()))
        dts.append(h)
    slope = loglog_slope(dts, errs).slope
    assert 0.35 < slope < 0.75, slope


def test_rollout_determinism_and_crn():
    s = load_system("pendulum")
    x0 = s.barrier.sample(50, make_generator(5), h_min=0.1)
    pol = nominal_policy(s, "nominal")
    r1 = rollout(s, pol, x0, dt=0.01, horizon=0.5, seed=7, record=3)
    r2 = rollout(s, pol, x0, dt=0.01, horizon=0.5, seed=7, record=3)
    assert np.array_equal(r1.paths, r2.paths) and np.array_equal(r1.safe, r2.safe)
    r3 = rollout(s, pol, x0, dt=0.01, horizon=0.5, seed=8, record=3)
    assert not np.array_equal(r1.paths, r3.paths)
    g1 = make_generator(3)
    g2 = make_generator(3)
    assert torch.equal(torch.randn(5, generator=g1), torch.randn(5, generator=g2))


def test_noise_free_rollout_is_deterministic_and_nominal_pendulum_leaves():
    s = load_system("pendulum")
    x0 = torch.tensor([[0.1, 0.0]], dtype=torch.float64)
    r = rollout(s, nominal_policy(s), x0, dt=0.01, horizon=6.5, seed=0, noise=False)
    assert not r.safe[0] and np.isfinite(r.exit_time[0])


# -- bad input -----------------------------------------------------------------------------------


def _good_parts():
    return dict(
        name="toy",
        f=lambda x: -x,
        g=lambda x: torch.ones(x.shape[0], 2, 1, dtype=x.dtype),
        b=lambda x: 0.1 * x.unsqueeze(-1),
        h=lambda x: 1 - (x**2).sum(-1),
        domain=Box(low=(-1.5, -1.5), high=(1.5, 1.5)),
        inputs=Box(low=(-1.0,), high=(1.0,)),
    )


def test_make_system_wrong_shapes_name_the_function():
    parts = _good_parts()
    parts["g"] = lambda x: torch.ones(x.shape[0], 2, dtype=x.dtype)
    with pytest.raises(ShapeError, match=r"g: got shape \(16, 2\), expected \(16, 2, 1\)"):
        make_system(**parts)
    parts = _good_parts()
    parts["h"] = lambda x: (x**2).sum(-1, keepdim=True)
    with pytest.raises(ShapeError, match="h: got shape"):
        make_system(**parts)
    parts = _good_parts()
    parts["f"] = lambda x: x / 0.0
    with pytest.raises(ConfigError, match="f: returned non-finite"):
        make_system(**parts)
    parts = _good_parts()
    parts["f"] = None
    with pytest.raises(ConfigError, match="f: missing"):
        make_system(**parts)


def test_non_finite_and_outside_states_raise():
    s = load_system("pendulum")
    pol = nominal_policy(s)
    with pytest.raises(DomainError, match="x0: 1 non-finite"):
        rollout(s, pol, torch.tensor([[float("nan"), 0.0]]), dt=0.01, horizon=1, seed=0)
    with pytest.raises(DomainError, match="outside the state box"):
        rollout(s, pol, torch.tensor([[0.9, 0.0]], dtype=torch.float64), dt=0.01, horizon=1, seed=0)
    with pytest.raises(ShapeError, match=r"expected \(B, 2\)"):
        rollout(s, pol, torch.zeros(3, dtype=torch.float64), dt=0.01, horizon=1, seed=0)
    with pytest.raises(DomainError, match="outside the safe set"):
        s.barrier.check_in_safe_set(torch.tensor([[0.4, 0.4]], dtype=torch.float64))


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")])
def test_bad_dt(dt):
    with pytest.raises(ConfigError, match="dt: got"):
        check_dt(dt)


def test_loader_errors(tmp_path):
    with pytest.raises(SystemLoadError, match="unknown name 'pendulm'"):
        load_system("pendulm")
    with pytest.raises(SystemLoadError, match="does not exist"):
        load_system(str(tmp_path / "missing.py") + ":make")
    bad = tmp_path / "bad.py"
    bad.write_text("def make():\n    return 42\n")
    with pytest.raises(SystemLoadError, match="returned int, expected ddscbf_gp.System"):
        load_system(f"{bad}:make")
    with pytest.raises(SystemLoadError, match="no callable 'nothere'"):
        load_system(f"{bad}:nothere")
    assert issubclass(SystemLoadError, DDSCBFError)


def test_non_finite_hessian_raises():
    b = Barrier(lambda x: 1 - torch.sqrt((x**2).sum(-1)), domain=Box(low=(-1, -1), high=(1, 1)))
    with pytest.raises(NumericalError, match="Hessian is non-finite"):
        b.hessian(torch.zeros(1, 2, dtype=torch.float64))


def test_module_factory_and_example_file():
    s = load_system("examples/unicycle_obstacle.py:make_system_factory", noise_scale=2.0)
    assert (s.n, s.p, s.d) == (2, 2, 2)
    s2 = load_system("ddscbf_gp.systems.pendulum:pendulum")
    assert s2.name == "pendulum"


def test_cli_systems_and_simulate(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["systems"])
    assert res.exit_code == 0 and "pendulum" in res.output and "polynomial" in res.output
    out = tmp_path / "out.json"
    res = runner.invoke(
        app,
        [
            "simulate",
            "pendulum",
            "--controller",
            "nominal",
            "--trajectories",
            "200",
            "--horizon",
            "2",
            "--json",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert set(data) >= {"system", "safe_rate", "ci95", "trajectories", "seed"}
    assert data["ci95"][0] <= data["safe_rate"] <= data["ci95"][1]
    res = runner.invoke(
        app,
        [
            "simulate",
            "examples/unicycle_obstacle.py:make_system_factory",
            "--trajectories",
            "50",
            "--horizon",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["simulate", "nosuch"])
    assert res.exit_code == 2 and "unknown name" in res.output


def test_gradient_without_override_matches_analytic():
    s = load_system("polynomial")
    bare = Barrier(s.barrier.h, domain=s.dynamics.domain)
    x = s.barrier.sample(32, make_generator(9))
    assert torch.allclose(bare.gradient(x), s.barrier.gradient(x), atol=1e-12)
    assert torch.allclose(bare.evaluate(x).hess, s.barrier.hessian(x), atol=1e-12)
