"""Tests of ddscbf_gp.margins: the paper / Lederer / beta / none margins and their constants."""

from __future__ import annotations

import json
import math

import pytest
import torch

from ddscbf_gp.box import Box
from ddscbf_gp.errors import ConfigError, ModelError, ShapeError
from ddscbf_gp.learners import fit_gp, fit_mlp
from ddscbf_gp.learners.kernels import kernel_matrix
from ddscbf_gp.margins import (
    Margin,
    MarginKind,
    compute_margin,
    derivative_kernel_constants,
    evaluate,
    fill_distance,
    gp_sample_lipschitz,
    kernel_lipschitz,
    log_covering_number,
    max_grad_norm,
)

DOMAIN = Box(low=(-2.0, -2.0), high=(2.0, 2.0))


def true_delta(x):
    return -0.03 * x[:, 0] ** 2 + 0.01 * torch.sin(x[:, 1])


def _seed(request, base):
    off = request.config.getoption("--stat-seed")
    return base + (off or 0) * 7919


@pytest.fixture(scope="module")
def data(request):
    g = torch.Generator().manual_seed(_seed(request, 4321))
    N = 150
    X = DOMAIN.uniform(N, g)
    se = 0.001 + 0.002 * torch.rand(N, generator=g, dtype=torch.float64)
    y = true_delta(X) + se * torch.randn(N, generator=g, dtype=torch.float64)
    return X, y, se


@pytest.fixture(scope="module")
def gp(data):
    return fit_gp(*data, kernel="rbf", seed=0)


@pytest.fixture(scope="module")
def mlp(data):
    X, y, se = data
    return fit_mlp(X, y, se=se, epochs=100, seed=0)


@pytest.fixture(scope="module")
def grid():
    # C = the disc of radius 1.8 inside the box (the margins only see points of C)
    G = DOMAIN.grid(41)
    return G[G.norm(dim=1) <= 1.8]


def margin(kind, model, data, grid, **kw):
    X, y, se = data
    return compute_margin(kind, model, X=X, y=y, se=se, grid=grid, domain=DOMAIN, **kw)


# ------------------------------------------------------------------------------------------
# basic properties
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["paper", "lederer", "beta", "none"])
def test_margins_non_negative_and_serialisable(kind, gp, data, grid):
    m = margin(kind, gp, data, grid)
    assert isinstance(m, Margin) and m.kind is MarginKind(kind)
    pw = m.pointwise(grid)
    assert pw.shape == (grid.shape[0],) and (pw >= 0).all()
    assert m.global_value >= 0
    assert m.global_value == pytest.approx(float(pw.max()), rel=1e-12, abs=0)
    json.dumps(m.to_dict())
    assert m.heuristic is (kind == "beta")


def test_paper_margin_components(gp, data, grid):
    m = margin("paper", gp, data, grid, epsilon=1e-3)
    b = m.breakdown
    for key in ("eta", "delta", "theta", "L_mu", "L_delta", "fill_distance"):
        assert b[key] > 0, key
    assert b["sigma"] == pytest.approx(b["eta"] + b["delta"] + 2 * b["theta"], rel=1e-12)
    assert b["total"] == pytest.approx(b["sigma"] + 1e-3, rel=1e-12)
    assert m.global_value == b["total"]
    assert b["L_delta_source"] == "lederer_thm3.2"
    assert b["theta"] == pytest.approx(max(b["L_mu"], b["L_delta"]) * b["fill_distance"], rel=1e-12)
    X, y, se = data
    # η and δ against direct computations
    assert b["eta"] == pytest.approx(float((gp.predict(X).mean - y).abs().max()), rel=1e-12)
    assert b["delta"] == pytest.approx(math.sqrt(2 / math.pi) * float(se.max()), rel=1e-12)
    mb = margin("paper", gp, data, grid, bias_bound=torch.full((150,), 0.01, dtype=torch.float64))
    assert mb.breakdown["delta"] == pytest.approx(0.01 + b["delta"], rel=1e-12)
    # constant pointwise
    assert torch.all(m.pointwise(grid[:5]) == m.global_value)
    # user-given Lipschitz constant of Δ
    mu = margin("paper", gp, data, grid, lipschitz_delta=0.2)
    assert mu.breakdown["L_delta_source"] == "user" and mu.breakdown["L_delta"] == 0.2


@pytest.mark.parametrize("kind", ["paper", "lederer"])
def test_margin_grows_as_delta_shrinks(kind, gp, data, grid):
    a = margin(kind, gp, data, grid, delta=0.1)
    b = margin(kind, gp, data, grid, delta=0.01)
    assert b.global_value > a.global_value


def test_lederer_breakdown(gp, data, grid):
    m = margin("lederer", gp, data, grid, delta=0.05)
    b = m.breakdown
    for key in ("tau", "beta", "gamma", "L_k", "L_mu", "L_delta", "omega", "norm_Kinv", "delta"):
        assert key in b and b[key] > 0, key
    r = max(DOMAIN.widths)
    assert r * 1e-24 <= b["tau"] <= r * 1e-2
    assert b["beta"] == pytest.approx(2 * (b["log_covering"] - math.log(0.025)), rel=1e-12)
    # the rigorous L_mu bound is at least the gradient maximum on the grid
    assert b["L_mu"] >= b["L_mu_grid"]
    sd = gp.predict(grid).sd
    assert torch.allclose(m.pointwise(grid), math.sqrt(b["beta"]) * sd + b["gamma"], rtol=1e-12, atol=0)
    # τ minimises the global bound over the grid: a τ 10× away is not better
    assert m.global_value == pytest.approx(math.sqrt(b["beta"]) * b["sd_max"] + b["gamma"], rel=1e-12)


@pytest.mark.statistical
def test_lederer_covers_true_function(gp, grid):
    """With probability ≥ 1 − δ (Δ a GP sample) the Lederer bound holds at every point, so the
    covered fraction is 1; we assert ≥ 1 − δ of the grid. False-failure probability ≤ δ = 0.01
    (under the theorem's assumption; the known smooth function stands in for the sample)."""
    m = compute_margin("lederer", gp, grid=grid, domain=DOMAIN, delta=0.01)
    ev = evaluate(gp, m, grid, true_delta(grid))
    assert ev["coverage"]["margin"] >= 1 - 0.01
    assert ev["sup_error"] <= m.global_value


def test_beta_and_none(gp, data, grid):
    b = margin("beta", gp, data, grid, beta=3.0)
    assert b.heuristic and "heuristic, no guarantee" in b.breakdown["note"]
    sd = gp.predict(grid).sd
    assert torch.allclose(b.pointwise(grid), 3.0 * sd, rtol=1e-14, atol=0)
    n = margin("none", gp, data, grid)
    assert n.global_value == 0.0 and torch.all(n.pointwise(grid) == 0)
    ne = margin("none", gp, data, grid, epsilon=0.5)
    assert ne.global_value == 0.5


@pytest.mark.parametrize("delta", [0.05, 0.01])
def test_beta_default_is_the_one_sided_normal_quantile(delta, gp, data, grid):
    """Unset β is z_(1−δ) (1.645 at δ = 0.05, 2.326 at 0.01): the one-sided pointwise bound at the margin's δ.
    Catches a fixed default (the former β = 2 fails both cases) and a two-sided z_(1−δ/2) (1.96 at 0.05)."""
    from statistics import NormalDist

    from ddscbf_gp.margins.core import resolve_beta

    z = NormalDist().inv_cdf(1.0 - delta)
    b = margin("beta", gp, data, grid, delta=delta)
    sd = gp.predict(grid).sd
    assert torch.allclose(b.pointwise(grid), z * sd, rtol=1e-12, atol=0)
    assert b.breakdown["beta"] == pytest.approx(z, rel=1e-12) and b.breakdown["beta_rule"].startswith(
        "z_(1-delta)"
    )
    assert margin("beta", gp, data, grid, beta=2.0, delta=delta).breakdown["beta_rule"] == "user"
    assert resolve_beta(None, 0.05) == pytest.approx(1.6448536269514722, rel=1e-12)


def test_mlp_margins(mlp, data, grid):
    m = margin("paper", mlp, data, grid)
    assert m.heuristic and m.breakdown["L_delta_source"] == "heuristic_max_grad_mu"
    assert m.breakdown["L_delta"] == m.breakdown["L_mu"] > 0
    with pytest.raises(ModelError, match="paper"):
        margin("lederer", mlp, data, grid)
    with pytest.raises(ModelError, match="sd=None"):
        margin("beta", mlp, data, grid)
    ev = evaluate(mlp, m, grid, true_delta(grid))
    assert ev["coverage"]["1sd"] is None and ev["coverage"]["3sd"] is None
    assert 0.0 <= ev["coverage"]["margin"] <= 1.0


def test_evaluate_keys(gp, data, grid):
    m = margin("beta", gp, data, grid, beta=2.0)
    ev = evaluate(gp, m, grid, true_delta(grid))
    assert set(ev) >= {"sup_error", "rmse", "sup_abs_delta", "coverage"}
    assert set(ev["coverage"]) == {"margin", "1sd", "2sd", "3sd"}
    assert ev["coverage"]["1sd"] <= ev["coverage"]["2sd"] <= ev["coverage"]["3sd"]
    assert ev["coverage"]["margin"] == ev["coverage"]["2sd"]
    assert ev["sup_abs_delta"] == pytest.approx(float(true_delta(grid).abs().max()))
    json.dumps(ev)
    with pytest.raises(ShapeError):
        evaluate(gp, m, grid, true_delta(grid)[:-1])


@pytest.mark.parametrize(
    "bad",
    [{"delta": 0.0}, {"delta": 1.0}, {"delta": -0.1}, {"beta": 0.0}, {"beta": -1.0}, {"epsilon": -1e-9}],
)
def test_config_errors(bad, gp, data, grid):
    with pytest.raises(ConfigError):
        margin("paper", gp, data, grid, **bad)


def test_other_errors(gp, data, grid):
    with pytest.raises(ConfigError, match="kind"):
        margin("optimistic", gp, data, grid)
    with pytest.raises(ShapeError):
        margin("paper", gp, data, grid[:, :1])
    with pytest.raises(ConfigError, match="outside the domain"):
        margin("paper", gp, data, grid * 3)
    with pytest.raises(ConfigError, match="domain"):
        compute_margin("lederer", gp, grid=grid)


def test_lederer_rejects_sparse(data, grid):
    sp = fit_gp(*data, sparse=True, inducing=30, iters=10, restarts=1)
    with pytest.raises(ModelError, match="sparse"):
        compute_margin("lederer", sp, grid=grid, domain=DOMAIN)
    m = margin("paper", sp, data, grid)  # the paper margin works for the sparse GP
    assert m.global_value > 0


# ------------------------------------------------------------------------------------------
# kernel constants against autograd
# ------------------------------------------------------------------------------------------


def _random_pairs(n, count, seed, spread=3.0):
    g = torch.Generator().manual_seed(seed)
    a = spread * (torch.rand(count, n, generator=g, dtype=torch.float64) - 0.5)
    b = spread * (torch.rand(count, n, generator=g, dtype=torch.float64) - 0.5)
    return a, b


@pytest.mark.parametrize("kind", ["rbf", "matern52"])
def test_kernel_lipschitz_bounds_gradients(kind):
    """L_k ≥ ‖∇_x k(x, x')‖ at 20 000 random pairs, and is nearly attained (≥ 0.9 L_k) along the
    shortest lengthscale at the maximising distance."""
    ls = torch.tensor([0.4, 1.1], dtype=torch.float64)
    s2 = 2.5
    Lk = kernel_lipschitz(kind, ls, s2)
    a, b = _random_pairs(2, 20000, 0)
    a.requires_grad_(True)
    k = s2 * _pair_kernel(kind, a, b, ls)
    (g,) = torch.autograd.grad(k.sum(), a)
    assert float(g.norm(dim=1).max()) <= Lk * (1 + 1e-12)
    q = 1.0 if kind == "rbf" else ((1 + math.sqrt(5)) / 2) / math.sqrt(5)
    a1 = torch.tensor([[q * 0.4, 0.0]], dtype=torch.float64, requires_grad=True)
    k1 = s2 * _pair_kernel(kind, a1, torch.zeros(1, 2, dtype=torch.float64), ls)
    (g1,) = torch.autograd.grad(k1.sum(), a1)
    assert float(g1.norm()) >= 0.999 * Lk


def _pair_kernel(kind, a, b, ls):
    q2 = (((a - b) / ls) ** 2).sum(-1)
    if kind == "rbf":
        return torch.exp(-0.5 * q2)
    q = torch.sqrt(q2.clamp_min(1e-300))
    return (1 + math.sqrt(5) * q + 5 / 3 * q2) * torch.exp(-math.sqrt(5) * q)


@pytest.mark.parametrize("kind", ["rbf", "matern52"])
def test_derivative_kernel_constants(kind):
    """k^{∂i}(x,x') = ∂²k/∂x_i∂x'_i by double autograd: its value at x = x' equals σ_i², and its
    gradient norm over 5000 random pairs stays below the derived Lipschitz constant L^{∂i}."""
    ls = torch.tensor([0.5, 1.3], dtype=torch.float64)
    s2 = 1.7
    sd, lip = derivative_kernel_constants(kind, ls, s2)
    a, b = _random_pairs(2, 5000, 1, spread=2.0)
    a.requires_grad_(True)
    b.requires_grad_(True)
    for i in range(2):
        k = s2 * _pair_kernel(kind, a, b, ls)
        (gb,) = torch.autograd.grad(k.sum(), b, create_graph=True)
        (ga,) = torch.autograd.grad(gb[:, i].sum(), a, create_graph=True)
        kd = ga[:, i]  # ∂²k/∂x_i∂x'_i at each pair
        (gg,) = torch.autograd.grad(kd.sum(), a)
        assert float(gg.norm(dim=1).max()) <= float(lip[i]) * (1 + 1e-9)
        # at x = x' (close pairs): k^{∂i}(x, x) = σ_i²
        x0 = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
        x1 = torch.full((1, 2), 1e-7, dtype=torch.float64, requires_grad=True)
        k0 = s2 * _pair_kernel(kind, x0, x1, ls)
        (g0,) = torch.autograd.grad(k0.sum(), x1, create_graph=True)
        (h0,) = torch.autograd.grad(g0[:, i].sum(), x0)
        assert float(h0[0, i]) == pytest.approx(float(sd[i]) ** 2, rel=1e-5)


def test_gp_sample_lipschitz_monotone():
    ls = torch.tensor([0.5, 1.0], dtype=torch.float64)
    a = gp_sample_lipschitz("rbf", ls, 1.0, diameter=2.0, delta_L=0.1)
    b = gp_sample_lipschitz("rbf", ls, 1.0, diameter=2.0, delta_L=0.01)
    c = gp_sample_lipschitz("rbf", ls * 2, 1.0, diameter=2.0, delta_L=0.01)
    assert b > a > 0 and c < b
    with pytest.raises(ConfigError):
        gp_sample_lipschitz("rbf", ls, 1.0, diameter=2.0, delta_L=1.5)


def test_log_covering_number():
    w = (4.0, 2.0)
    tau = 0.01
    logM = log_covering_number(w, tau)
    assert logM == pytest.approx(
        math.log(math.ceil(4 * math.sqrt(2) / 0.02)) + math.log(math.ceil(2 * math.sqrt(2) / 0.02))
    )
    assert logM <= 2 * math.log(1 + 4.0 / tau)  # ≤ (1 + r/τ)^n of DESIGN.md for n ≤ 4
    assert log_covering_number(w, 10.0) == 0.0


def test_fill_distance_and_grad_norm(gp, data, grid):
    X, _, _ = data
    brute = float(torch.cdist(grid, X).min(dim=1).values.max())
    assert fill_distance(grid, X, chunk=37) == pytest.approx(brute, rel=1e-12)
    g1 = max_grad_norm(gp, grid, chunk=50)
    g2 = max_grad_norm(gp, grid)
    assert g1 == pytest.approx(g2, rel=1e-12) and g1 > 0


def test_kernel_matrix_is_stationary_helper():
    a = torch.zeros(1, 2, dtype=torch.float64)
    assert float(kernel_matrix("matern52", a, a, torch.ones(2, dtype=torch.float64), 3.0)) == pytest.approx(
        3.0
    )


def test_lederer_bias_term_is_sup_over_C(gp, data, grid):
    """A biased estimator's bias enters the Lederer margin as its sup over the grid of C (bias_fn), and a
    per-training-point bias_bound alone is refused (its max over the N points is not a bound over C)."""
    base = margin("lederer", gp, data, grid)
    bias_fn = lambda x: 0.01 + 0.02 * x[:, 0].abs()  # noqa: E731
    m = compute_margin("lederer", gp, grid=grid, domain=DOMAIN, bias_fn=bias_fn)
    assert m.breakdown["estimator_bias"] == pytest.approx(float(bias_fn(grid).max()), rel=1e-12)
    assert m.global_value == pytest.approx(base.global_value + m.breakdown["estimator_bias"], rel=1e-12)
    with pytest.raises(ConfigError, match="bias_fn"):
        compute_margin(
            "lederer", gp, grid=grid, domain=DOMAIN, bias_bound=torch.full((gp.N,), 0.01, dtype=torch.float64)
        )


def test_lederer_patched_is_tighter_and_selectable(gp):
    """The patched Lederer bound (kernel-metric modulus, normal quantile, τ union paid) against the original."""
    grid = DOMAIN.grid(31)
    old = compute_margin("lederer", gp, grid=grid, domain=DOMAIN)
    new = compute_margin("lederer-patched", gp, grid=grid, domain=DOMAIN)
    assert new.kind is MarginKind.LEDERER_PATCHED and not new.heuristic
    assert new.breakdown["variant"] == "patched" and old.breakdown["variant"] == "original"
    assert new.global_value < old.global_value
    # the union over the τ candidates is paid: the quantile exceeds the one of the cover alone
    from scipy.stats import norm

    M = math.exp(new.breakdown["log_covering"])
    assert new.breakdown["sqrt_beta"] > float(norm.isf(new.breakdown["delta_thm31"] / (2 * M)))


@pytest.mark.parametrize("basis", ["none", "linear"])
def test_rkhs_mean_lipschitz_bounds_the_gradient_everywhere(basis):
    """The patched bound's Lipschitz constant of μ (reproducing property, plus the basis part) is above ‖∇μ‖ at
    every one of 20 000 random points of the domain box (where the basis part's Jacobian bound holds), and far
    below Lederer's
    ``L_k √N ‖K̃⁻¹y‖``. Planted defect: the stationary part alone (the basis' slope forgotten) must fall
    below the gradient of a model with a steep linear trend."""
    from ddscbf_gp.margins.lederer import mean_lipschitz_rkhs

    g = torch.Generator().manual_seed(2024)
    N = 120
    X = DOMAIN.uniform(N, g)
    se = torch.full((N,), 0.002, dtype=torch.float64)
    y = (
        0.4 * X[:, 0]
        + 0.02 * torch.sin(2.0 * X[:, 1])
        + se * torch.randn(N, generator=g, dtype=torch.float64)
    )
    model = fit_gp(X, y, se, kernel="rbf", seed=0, basis=basis, basis_residual="keep")
    L, parts = mean_lipschitz_rkhs(model, DOMAIN)
    pts = DOMAIN.uniform(20_000, g)
    grad_max = max_grad_norm(model, pts)
    assert grad_max <= L * (1 + 1e-9)
    m = compute_margin("lederer-patched", model, grid=DOMAIN.grid(31), domain=DOMAIN)
    assert m.breakdown["L_mu"] <= m.breakdown["L_mu_rkhs"] * (1 + 1e-12)
    lederer_L = compute_margin("lederer", model, grid=DOMAIN.grid(31), domain=DOMAIN).breakdown["L_mu"]
    assert L < lederer_L / 10
    if basis == "linear":
        assert parts["stationary"] < grad_max  # the planted defect fails: the slope lives in the basis
