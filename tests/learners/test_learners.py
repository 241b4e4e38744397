"""Tests of ddscbf_gp.learners: the exact / sparse GP and the MLP baseline.

The known function is Δ(x) = −0.03·x₁² + 0.01·sin(x₂) on [−2, 2]², observed at N = 150 uniform
points with heteroscedastic Gaussian noise of known standard errors se_i ∈ [0.001, 0.003].
"""

from __future__ import annotations

import math

import pytest
import torch

from ddscbf_gp.box import Box
from ddscbf_gp.errors import ConfigError, DataError, DomainError, ModelError, NumericalError, ShapeError
from ddscbf_gp.learners import GPModel, MLPModel, SparseGPModel, data_hash, fit_gp, fit_mlp, load_model
from ddscbf_gp.learners.kernels import kernel_matrix, robust_cholesky

DOMAIN = Box(low=(-2.0, -2.0), high=(2.0, 2.0))


def true_delta(x: torch.Tensor) -> torch.Tensor:
    return -0.03 * x[:, 0] ** 2 + 0.01 * torch.sin(x[:, 1])


def make_data(seed: int, N: int = 150):
    g = torch.Generator().manual_seed(seed)
    X = DOMAIN.uniform(N, g)
    se = 0.001 + 0.002 * torch.rand(N, generator=g, dtype=torch.float64)
    y = true_delta(X) + se * torch.randn(N, generator=g, dtype=torch.float64)
    return X, y, se


def _seed(request, base: int) -> int:
    off = request.config.getoption("--stat-seed")
    return base + (off or 0) * 7919


@pytest.fixture(scope="module")
def data(request):
    return make_data(_seed(request, 1234))


@pytest.fixture(scope="module")
def gp_rbf(data):
    X, y, se = data
    return fit_gp(X, y, se, kernel="rbf", seed=0)


@pytest.fixture(scope="module")
def gp_matern(data):
    X, y, se = data
    return fit_gp(X, y, se, kernel="matern52", seed=0)


@pytest.fixture(scope="module")
def grid():
    return DOMAIN.grid(41)  # 1681 points


# ------------------------------------------------------------------------------------------
# GP: accuracy and calibration
# ------------------------------------------------------------------------------------------


@pytest.mark.statistical
@pytest.mark.parametrize("which", ["gp_rbf", "gp_matern"])
def test_gp_recovers_known_function(which, request, grid):
    """The posterior band covers the known function.

    Tolerances. If the GP is calibrated, each grid error e(x) = Δ(x) − μ(x) is ~N(0, s(x)²) but the
    1681 errors are strongly correlated (lengthscales ≈ the box width), so a binomial quantile over
    the grid would be invalid; we use two bounds that hold under any dependence:
    (a) union bound: P(∃x: |e(x)| > 5 s(x)) ≤ 1681 · P(|N(0,1)| > 5) = 1681 · 5.7e-7 ≈ 9.6e-4;
    (b) Markov on the miss fraction F of the 3-sd band, E[F] = 0.0027: P(F > 0.1) ≤ 0.027.
    False-failure probability ≤ 1e-3 + 0.027 < 3% per kernel under calibration (the seeded run
    passes with margin: the 3-sd coverage is ≈ 1). Accuracy: sup|e| ≤ 0.15·sup|Δ| is a plain
    (seeded, deterministic) accuracy requirement; the fits reach ≈ 5–6%.
    """
    model = request.getfixturevalue(which)
    p = model.predict(grid)
    f = true_delta(grid)
    err = (p.mean - f).abs()
    assert p.mean.shape == (grid.shape[0],) and p.sd.shape == (grid.shape[0],)
    assert (p.sd >= 0).all()
    assert bool((err <= 5 * p.sd).all()), f"max |e|/s = {float((err / p.sd).max()):.2f}"
    assert float((err <= 3 * p.sd).double().mean()) >= 0.9
    assert float(err.max()) <= 0.15 * float(f.abs().max())


def test_gp_attributes_and_summary(gp_rbf, data):
    X, y, se = data
    assert gp_rbf.kernel_name == "rbf" and gp_rbf.n == 2 and gp_rbf.N == 150
    assert gp_rbf.data_hash == data_hash(X, y, se)
    assert gp_rbf.jitter_escalations == 0
    assert gp_rbf.fit_seconds > 0
    hp = gp_rbf.hyperparameters
    assert len(hp["lengthscale"]) == 2 and all(v > 0 for v in hp["lengthscale"])
    assert hp["outputscale"] > 0 and hp["additional_noise"] >= 0
    # lengthscales are reported in original units: normalised × data width
    for l_o, l_n, w in zip(hp["lengthscale"], hp["lengthscale_normalised"], hp["x_width"], strict=True):
        assert l_o == pytest.approx(l_n * w, rel=1e-12)
    import json

    json.dumps(gp_rbf.summary())
    assert len(gp_rbf.fit_info["restarts"]) == 3


@pytest.mark.parametrize("which", ["gp_rbf", "gp_matern"])
def test_predict_matches_gpytorch_posterior(which, request):
    """Pure-torch cached predictor vs gpytorch's exact latent posterior (Cholesky path), 1e-8 relative."""
    model = request.getfixturevalue(which)
    g = torch.Generator().manual_seed(7)
    xt = DOMAIN.uniform(300, g)
    p, r = model.predict(xt), model.reference_predict(xt)
    scale_m = float(r.mean.abs().max())
    assert float((p.mean - r.mean).abs().max()) <= 1e-8 * scale_m
    prior_var = model.hyperparameters["outputscale"]
    assert float((p.sd**2 - r.sd**2).abs().max()) <= 1e-8 * prior_var


def test_kernel_matrix_matches_gpytorch():
    import gpytorch

    g = torch.Generator().manual_seed(3)
    a = torch.rand(20, 3, generator=g, dtype=torch.float64)
    b = torch.rand(15, 3, generator=g, dtype=torch.float64)
    ls = torch.tensor([0.3, 0.7, 1.4], dtype=torch.float64)
    for kind, k in (
        ("rbf", gpytorch.kernels.RBFKernel(ard_num_dims=3)),
        ("matern52", gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=3)),
    ):
        k = k.double()
        k.lengthscale = ls.reshape(1, -1)
        ref = k(a, b).to_dense().detach()
        mine = kernel_matrix(kind, a, b, ls, 1.0)
        assert torch.allclose(mine, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", ["gp_rbf", "gp_matern"])
def test_mean_gradient_matches_finite_differences(which, request, data):
    """∇μ by autograd vs central differences (h = 1e-5: truncation O(h²·μ''') ≈ 1e-12; rounding of the
    sum μ = m + σ_y Σ k_i α_i is at most 2·eps·σ_y·s²·‖α‖₁ per evaluation, so the difference quotient
    errs by ≤ 2·eps·σ_y·s²·‖α‖₁/h (≈ 6e-7 for the converged fit), against gradients of order 0.1)."""
    model = request.getfixturevalue(which)
    X, _, _ = data
    g = torch.Generator().manual_seed(11)
    x = torch.cat([DOMAIN.uniform(20, g), X[:3]])  # includes training points (q = 0 for Matérn)
    xr = x.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(model.mean(xr).sum(), xr)
    assert torch.isfinite(grad).all()
    h = 1e-5
    fd = torch.empty_like(x)
    for i in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[i] = h
        fd[:, i] = (model.predict(x + e).mean - model.predict(x - e).mean) / (2 * h)
    post = model._post
    rounding = (
        2
        * torch.finfo(torch.float64).eps
        * model.y_scale
        * post.outputscale
        * float(post.alpha.abs().sum())
        / h
    )
    assert float((grad - fd).abs().max()) <= 1e-8 + rounding
    # the differentiable mean and the cached predictor agree
    assert torch.allclose(model.mean(x), model.predict(x).mean, rtol=0, atol=1e-14)


def test_predict_input_checks(gp_rbf):
    with pytest.raises(ShapeError, match=r"expected \(B, 2\)"):
        gp_rbf.predict(torch.zeros(5, 3, dtype=torch.float64))
    with pytest.raises(ShapeError):
        gp_rbf.predict(torch.zeros(5, dtype=torch.float64))
    with pytest.raises(DomainError):
        gp_rbf.predict(torch.tensor([[0.0, float("nan")]], dtype=torch.float64))
    p32 = gp_rbf.predict(torch.zeros(4, 2, dtype=torch.float32))
    assert p32.mean.dtype == torch.float32


# ------------------------------------------------------------------------------------------
# save / load
# ------------------------------------------------------------------------------------------


def test_save_load_roundtrip_and_hash(gp_rbf, data, tmp_path, grid):
    X, y, se = data
    path = tmp_path / "gp.pt"
    gp_rbf.save(path)
    back = GPModel.load(path, data_hash=data_hash(X, y, se))
    p0, p1 = gp_rbf.predict(grid), back.predict(grid)
    assert torch.equal(p0.mean, p1.mean) and torch.equal(p0.sd, p1.sd)
    assert back.hyperparameters == gp_rbf.hyperparameters
    assert isinstance(load_model(path, data_hash=None), GPModel)
    # a different dataset: one target changed
    y2 = y.clone()
    y2[0] += 1e-9
    other = data_hash(X, y2, se)
    with pytest.raises(ModelError) as exc:
        GPModel.load(path, data_hash=other)
    assert gp_rbf.data_hash in str(exc.value) and other in str(exc.value)
    with pytest.raises(ModelError):
        load_model(path, data_hash=other)
    with pytest.raises(ModelError, match="loaded from a file"):
        back.reference_predict(grid[:3])


def test_load_rejects_foreign_files(tmp_path, data):
    X, y, se = data
    bad = tmp_path / "junk.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(ModelError):
        GPModel.load(bad, data_hash=None)
    with pytest.raises(ModelError):
        GPModel.load(tmp_path / "missing.pt", data_hash=None)
    mlp = fit_mlp(X, y, se=se, epochs=2)
    mpath = tmp_path / "mlp.pt"
    mlp.save(mpath)
    with pytest.raises(ModelError, match="MLPModel"):
        GPModel.load(mpath, data_hash=None)


def test_data_hash_is_stable_and_sensitive(data):
    X, y, se = data
    h = data_hash(X, y, se)
    assert h == data_hash(X.clone(), y.clone(), se.clone()) and len(h) == 64
    se2 = se.clone()
    se2[-1] *= 1.0 + 1e-12
    assert data_hash(X, y, se2) != h
    assert data_hash(X, y) != h
    assert data_hash(X.reshape(75, 4), y, se) != h


# ------------------------------------------------------------------------------------------
# sparse path
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sparse_agrees_with_exact_at_N1000(request):
    """Sparse (variational) GP vs exact GP on the same N = 1000 points.

    Both approximate the same posterior, so this is an approximation check, not a statistical
    one. Rule: |μ_sparse − μ_exact| ≤ s_sparse + s_exact at ≥ 99% of 400 test points, and the SDs
    within a factor 2 of each other everywhere. Also: the sparse pure-torch predictor matches
    gpytorch's variational posterior (mean to 1e-8 relative; variance to 1e-8 of the prior
    variance plus gpytorch's 1e-8 predictive jitter).
    """
    X, y, se = make_data(_seed(request, 99), N=1000)
    exact = fit_gp(X, y, se, restarts=1, iters=100, seed=0)
    sparse = fit_gp(X, y, se, sparse=True, inducing=150, iters=100, restarts=1, seed=0)
    assert isinstance(sparse, SparseGPModel) and isinstance(exact, GPModel)
    assert sparse.inducing == 150 and sparse.fit_info["path"] == "sparse"
    g = torch.Generator().manual_seed(5)
    xt = DOMAIN.uniform(400, g)
    pe, ps = exact.predict(xt), sparse.predict(xt)
    ok = (pe.mean - ps.mean).abs() <= pe.sd + ps.sd
    assert float(ok.double().mean()) >= 0.99
    ratio = ps.sd / pe.sd
    assert float(ratio.min()) >= 0.5 and float(ratio.max()) <= 2.0
    r = sparse.reference_predict(xt)
    assert float((ps.mean - r.mean).abs().max()) <= 1e-8 * float(r.mean.abs().max())
    os_ = sparse.hyperparameters["outputscale"]
    ys2 = sparse.hyperparameters["y_scale"] ** 2
    assert float((ps.sd**2 - r.sd**2).abs().max()) <= 1e-8 * os_ + 2e-8 * ys2


def test_sparse_save_load_and_threshold(tmp_path, data):
    X, y, se = data
    sp = fit_gp(X, y, se, sparse_threshold=100, inducing=40, iters=30, restarts=1)  # N = 150 > 100 → sparse
    assert isinstance(sp, SparseGPModel)
    path = tmp_path / "sp.pt"
    sp.save(path)
    back = load_model(path, data_hash=data_hash(X, y, se))
    assert isinstance(back, SparseGPModel)
    g = torch.Generator().manual_seed(1)
    xt = DOMAIN.uniform(50, g)
    assert torch.equal(sp.predict(xt).mean, back.predict(xt).mean)
    assert torch.equal(sp.predict(xt).sd, back.predict(xt).sd)
    xr = xt.clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(back.mean(xr).sum(), xr)
    assert torch.isfinite(gr).all()
    with pytest.raises(ModelError):
        SparseGPModel.load(path, data_hash="0" * 64)


# ------------------------------------------------------------------------------------------
# MLP baseline
# ------------------------------------------------------------------------------------------


def test_mlp_seeded_determinism(data, grid):
    X, y, se = data
    a = fit_mlp(X, y, epochs=15, seed=3)
    b = fit_mlp(X, y, epochs=15, seed=3)
    c = fit_mlp(X, y, epochs=15, seed=4)
    pa, pb, pc = a.predict(grid), b.predict(grid), c.predict(grid)
    assert torch.equal(pa.mean, pb.mean)
    assert not torch.equal(pa.mean, pc.mean)
    assert pa.sd is None
    # the global RNG is not touched
    s = torch.get_rng_state()
    fit_mlp(X, y, epochs=1, seed=0)
    assert torch.equal(s, torch.get_rng_state())


def test_mlp_fits_known_function(data, grid, tmp_path):
    """Paper settings (100-30, ReLU, Adam 1e-3, 500 epochs, batches of 32). The RMSE over the grid
    must be ≤ 15% of the SD of Δ over the grid (seeded; a deterministic accuracy check — the
    noise SD ≈ 0.002 is 5% of SD(Δ) ≈ 0.037, so a good fit is at ≈ 5%)."""
    X, y, se = data
    m = fit_mlp(X, y, se=se, seed=0)
    assert isinstance(m, MLPModel) and m.activation == "relu" and m.hidden == (100, 30)
    f = true_delta(grid)
    rmse = float((m.predict(grid).mean - f).pow(2).mean().sqrt())
    assert rmse <= 0.15 * float(f.std())
    assert m.data_hash == data_hash(X, y, se)
    path = tmp_path / "m.pt"
    m.save(path)
    back = MLPModel.load(path, data_hash=data_hash(X, y, se))
    assert torch.equal(back.predict(grid).mean, m.predict(grid).mean)
    with pytest.raises(ModelError):
        MLPModel.load(path, data_hash=data_hash(X, y))
    xr = grid[:10].clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(m.mean(xr).sum(), xr)
    assert gr.shape == (10, 2) and torch.isfinite(gr).all()


# ------------------------------------------------------------------------------------------
# bad input → typed errors
# ------------------------------------------------------------------------------------------


def test_too_few_points(data):
    X, y, se = data
    with pytest.raises(ModelError, match="too few points"):
        fit_gp(X[:4], y[:4], se[:4])
    with pytest.raises(ModelError, match="too few points"):
        fit_mlp(X[:4], y[:4])


def test_constant_targets(data):
    X, _, se = data
    with pytest.raises(ModelError, match="constant"):
        fit_gp(X, torch.full((150,), 0.5, dtype=torch.float64), se)
    with pytest.raises(ModelError, match="constant"):
        fit_mlp(X, torch.zeros(150, dtype=torch.float64))


@pytest.mark.parametrize("array", ["X", "y", "se"])
def test_non_finite_data(data, array):
    X, y, se = (t.clone() for t in data)
    {"X": X, "y": y, "se": se}[array].view(-1)[3] = float("nan")
    with pytest.raises(DataError, match=f"^{array}:"):
        fit_gp(X, y, se)


def test_bad_se_shapes_and_options(data):
    X, y, se = data
    with pytest.raises(DataError, match="se"):
        fit_gp(X, y, torch.zeros_like(se))
    with pytest.raises(DataError, match="se"):
        fit_gp(X, y, -se)
    with pytest.raises(ShapeError, match="y"):
        fit_gp(X, y[:-1], se)
    with pytest.raises(ShapeError, match="se"):
        fit_gp(X, y, se[:-1])
    with pytest.raises(ShapeError, match="X"):
        fit_gp(X[:, 0], y, se)
    with pytest.raises(ConfigError, match="kernel"):
        fit_gp(X, y, se, kernel="periodic")
    with pytest.raises(ConfigError, match="mean"):
        fit_gp(X, y, se, mean="linear")
    with pytest.raises(ConfigError, match="restarts"):
        fit_gp(X, y, se, restarts=0)
    with pytest.raises(ConfigError, match="activation"):
        fit_mlp(X, y, activation="gelu")


def test_robust_cholesky_escalates_then_fails():
    # PSD but singular: one escalation (1e-10 × mean diagonal) suffices, with a warning
    A = torch.ones(4, 4, dtype=torch.float64)
    with pytest.warns(RuntimeWarning, match="jitter"):
        L, jitter, esc = robust_cholesky(A, what="test matrix")
    assert esc >= 1 and jitter > 0 and torch.isfinite(L).all()
    # indefinite (eigenvalue −1): still fails after all escalations
    B = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64)
    with pytest.raises(NumericalError, match="test kernel.*not positive definite"):
        robust_cholesky(B, what="test kernel")
    with pytest.raises(NumericalError, match="non-finite"):
        robust_cholesky(torch.full((3, 3), float("nan"), dtype=torch.float64), what="K")


def test_fit_raises_numerical_error_when_cholesky_always_fails(data, monkeypatch):
    X, y, se = data

    def broken(A, *args, **kwargs):
        L = torch.zeros_like(A)
        return L, torch.ones(A.shape[:-2], dtype=torch.int32)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", broken)
    with pytest.raises(NumericalError, match="(?i)kernel matrix"):
        fit_gp(X, y, se, restarts=2, iters=5)


def test_mean_kind_zero(data):
    X, y, se = data
    m = fit_gp(X, y, se, mean="zero", restarts=1, iters=60)
    assert m.mean_kind == "zero" and m.hyperparameters["mean_constant"] == 0.0
    g = torch.Generator().manual_seed(2)
    xt = DOMAIN.uniform(100, g)
    p, r = m.predict(xt), m.reference_predict(xt)
    # two Cholesky solves of K̃ agree to about cond(K̃)·eps (the zero-mean optimum has a large outputscale)
    rtol = max(1e-8, 4 * float(torch.linalg.cond(m._post.Ktilde)) * torch.finfo(torch.float64).eps)
    assert torch.allclose(p.mean, r.mean, rtol=rtol, atol=0)
    assert math.isfinite(float(p.sd.max()))
