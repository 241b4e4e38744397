"""Explicit polynomial basis of the GP prior (R&W §2.7): posterior, marginal likelihood, Lederer constants,
save/load and fast paths, and what it buys the Σ-mode learner on logs (and where Σ is not a polynomial)."""

import math

import pytest
import torch

from ddscbf_gp.box import Box
from ddscbf_gp.data import RolloutConfig, collect_rollouts
from ddscbf_gp.data.cells import sigma_cells
from ddscbf_gp.errors import ConfigError, ModelError
from ddscbf_gp.learners import fit_gp
from ddscbf_gp.learners._exact_mll import ExactMLL, Layout
from ddscbf_gp.learners.gp import GPModel
from ddscbf_gp.learners.kernels import basis_features, basis_jacobian_bound, kernel_matrix
from ddscbf_gp.learners.sigma import fit_sigma
from ddscbf_gp.margins import compute_margin, evaluate
from ddscbf_gp.systems import make_system
from ddscbf_gp.systems.pendulum import pendulum


def _quadratic_data(seed=0, N=120, sd=0.02):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, 2, generator=g, dtype=torch.float64) * 2 - 1
    f = lambda X: 0.3 + X[:, 0] ** 2 + 0.7 * X[:, 0] * X[:, 1]  # noqa: E731
    se = torch.full((N,), sd, dtype=torch.float64)
    return X, f(X) + se * torch.randn(N, generator=g, dtype=torch.float64), se, f


def test_posterior_is_the_gp_with_the_summed_kernel(tmp_path):
    """Mean and SD equal the dense GP with kernel k + b φφᵀ; ``mean()`` (autograd path), a saved and loaded
    copy and the Shield's single-state fast path give the same numbers."""
    X, y, se, _ = _quadratic_data()
    m = fit_gp(X, y, se, basis="quadratic", restarts=1)
    p = m.exact_posterior
    assert p.basis == (2, 1e3) and m.hyperparameters["basis"] == "quadratic"
    xq = torch.rand(300, 2, dtype=torch.float64) * 2.4 - 1.2  # also outside the data box
    zq = m._to_z(xq)
    P, Pq = basis_features(p.Z, 2), basis_features(zq, 2)
    K = kernel_matrix(p.kind, p.Z, p.Z, p.lengthscale, p.outputscale) + 1e3 * P @ P.T + torch.diag(p.noise)
    ks = kernel_matrix(p.kind, zq, p.Z, p.lengthscale, p.outputscale) + 1e3 * Pq @ P.T
    mu = p.constant + ks @ torch.linalg.solve(K, p.y - p.constant)
    var = p.outputscale + 1e3 * Pq.square().sum(-1) - (ks * torch.linalg.solve(K, ks.T).T).sum(-1)
    pr = m.predict(xq)
    scale = float(y.std())
    assert torch.allclose(pr.mean, m.y_offset + m.y_scale * mu, atol=1e-8 * scale)
    assert torch.allclose(pr.sd, m.y_scale * var.clamp_min(0).sqrt(), atol=1e-6 * scale)
    assert torch.allclose(m.mean(xq), pr.mean, atol=1e-8 * scale)
    m.save(tmp_path / "m.pt")
    m2 = GPModel.load(tmp_path / "m.pt", data_hash=None)
    assert torch.allclose(m2.predict(xq).mean, pr.mean, atol=1e-9 * scale)
    assert m2.exact_posterior.basis == p.basis
    from ddscbf_gp.shield import _FastGP

    fast = _FastGP(m)
    for i in range(5):
        mu1, sd1 = fast(xq[i].tolist(), True)
        assert abs(mu1 - float(pr.mean[i])) < 1e-8 * scale and abs(sd1 - float(pr.sd[i])) < 1e-6 * scale
    with pytest.raises(ModelError, match="explicit basis"):
        m.reference_predict(xq)


def test_basis_is_validated():
    X, y, se, _ = _quadratic_data(N=40)
    with pytest.raises(ConfigError, match="basis"):
        fit_gp(X, y, se, basis="cubic")
    with pytest.raises(ConfigError, match="exact GP only"):
        fit_gp(X, y, se, basis="quadratic", sparse=True)
    with pytest.raises(ConfigError, match="lbfgs"):
        fit_gp(X, y, se, basis="quadratic", optimizer="adam", restarts=1, iters=5)
    from ddscbf_gp.experiments.schema import GPConfig

    with pytest.raises(ConfigError, match="gp.basis"):
        GPConfig(basis="cubic")


@pytest.mark.parametrize("kind", ["rbf", "matern52"])
def test_mll_gradient_with_a_basis_matches_finite_differences(kind):
    """The basis adds a fixed matrix b ΦΦᵀ (Woodbury): the loss equals the dense formula and the analytic
    gradient (stationary part only) matches central differences of the loss (planted defect, run by hand:
    dropping the HᵀH term of K̃⁻¹ breaks every component by ≫ the 1e-5 tolerance)."""
    X, y, se, _ = _quadratic_data(N=60)
    Z = (X - X.min(0).values) / (X.max(0).values - X.min(0).values)
    yn = (y - y.mean()) / y.std()
    Phi = basis_features(Z, 2)
    lay = Layout(n=2, constant=True, learn_noise=True, ls_bounds=(1e-3, 1e3), noise_floor=1e-10)
    f = ExactMLL(kind, Z, yn, (se / y.std()) ** 2, lay, basis_phi=Phi, basis_var=1e3)
    th = lay.pack(torch.tensor([0.4, 0.9]), 0.7, 0.1, 1e-3)
    loss, g = f(th)
    # the Woodbury loss equals the dense one with K̃ = K + diag(noise) + b ΦΦᵀ
    ls, os_, c, add = lay.unpack(th)
    Kd = kernel_matrix(kind, Z, Z, ls, os_) + 1e3 * Phi @ Phi.T + torch.diag((se / y.std()) ** 2 + add)
    r = yn - c
    dense = (0.5 * r @ torch.linalg.solve(Kd, r) + 0.5 * torch.linalg.slogdet(Kd)[1]) / 60 + 0.5 * math.log(
        2 * math.pi
    )
    assert abs(loss - float(dense)) < 1e-8 * max(1.0, abs(loss))
    for k in range(th.size):
        e = 1e-6
        tp, tm = th.copy(), th.copy()
        tp[k] += e
        tm[k] -= e
        fd = (f(tp, grad=False)[0] - f(tm, grad=False)[0]) / (2 * e)
        assert abs(fd - g[k]) <= 1e-5 * max(1.0, abs(fd)), (k, fd, g[k])


def test_basis_jacobian_bound_is_the_sup():
    """The bound is attained at the corner and no sampled point of the box exceeds it (planted defect: the
    unit-cube constants, a = ½, are exceeded by the sampled box with a_i up to 1.3)."""
    a = torch.tensor([0.7, 0.5, 1.3], dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    z = 0.5 + (torch.rand(20000, 3, generator=g, dtype=torch.float64) * 2 - 1) * a
    z = torch.cat([z, (0.5 + a).unsqueeze(0)])
    for deg in (1, 2):
        phi = basis_features(z, deg).norm(dim=-1)
        J = torch.func.vmap(torch.func.jacrev(lambda v, d=deg: basis_features(v.unsqueeze(0), d)[0]))(z)
        jn = J.flatten(1).norm(dim=-1)
        bphi, bj = basis_jacobian_bound(a, deg)
        assert float(phi.max()) <= bphi * (1 + 1e-12) and float(jn.max()) <= bj * (1 + 1e-12)
        assert float(phi[-1]) == pytest.approx(bphi) and float(jn[-1]) == pytest.approx(bj)
        uphi, uj = basis_jacobian_bound(torch.full((3,), 0.5), deg)
        assert float(phi.max()) > uphi and (deg == 1 or float(jn.max()) > uj)  # degree 1: J is constant


@pytest.mark.parametrize("truth", ["quadratic", "sinusoidal"])
def test_lederer_margin_with_a_basis_covers(truth):
    """With the basis the Lederer bound (its basis constants included) holds at every point of a grid over X
    (max excess ≤ 0), for a quadratic truth and for a truth the basis cannot represent; the bound is
    loose (margins ≫ errors), so a failure is a defect, not chance."""
    g = torch.Generator().manual_seed(1)
    X = torch.rand(150, 2, generator=g, dtype=torch.float64) * 2 - 1
    if truth == "quadratic":
        f = lambda X: 0.3 + X[:, 0] ** 2 + 0.7 * X[:, 0] * X[:, 1]  # noqa: E731
    else:
        f = lambda X: 0.5 * torch.sin(3 * X[:, 0]) * torch.cos(2 * X[:, 1])  # noqa: E731
    se = torch.full((150,), 0.01, dtype=torch.float64)
    y = f(X) + se * torch.randn(150, generator=g, dtype=torch.float64)
    dom = Box(low=(-1.0, -1.0), high=(1.0, 1.0))
    grid = torch.stack(
        torch.meshgrid(*[torch.linspace(-1, 1, 60, dtype=torch.float64)] * 2, indexing="ij"), -1
    )
    grid = grid.reshape(-1, 2)
    m = fit_gp(X, y, se, basis="quadratic", restarts=2)
    mg = compute_margin("lederer", m, grid=grid, domain=dom, delta=0.05)
    ev = evaluate(m, mg, grid, f(grid))
    assert ev["max_excess"] <= 0.0
    assert mg.breakdown["basis"]["degree"] == 2 and mg.breakdown["basis"]["L_sample"] > 0


def test_residual_test_drops_a_residual_the_data_do_not_need():
    """Quadratic truth (in the basis' span), 20 seeds: the residual GP is switched off unless the likelihood-ratio
    test at level α = 0.05 rejects "the polynomial suffices". Under that null a seed keeps it with probability
    ≲ α (χ²_{n+1} approximation, conservative), so ≥ 5 keeps of 20 has probability ≤ 0.003 (binomial;
    measured: log Bayes factors 0.0–0.94, none kept). A sinusoidal truth the basis cannot represent keeps it
    on every seed (measured log Bayes factors 2·10⁴–3·10⁴ against the threshold ½χ²₃(0.95) = 3.9).
    With ``basis_residual="keep"`` the fitted outputscale stays. Negative control: a test that always keeps
    (threshold −∞) fails the first assertion; one that never keeps fails the second. A residual the test would
    drop is dropped only where it is negligible over the region (``contribution``); otherwise it stays."""
    kept = by_contribution = 0
    for seed in range(20):
        X, y, se, _ = _quadratic_data(seed)
        m = fit_gp(X, y, se, basis="quadratic", restarts=1, seed=seed)
        t = m.fit_info["basis_residual"]
        assert t["dof"] == 3 and t["threshold"] == pytest.approx(0.5 * 7.814727903251178, rel=1e-9)
        kept += t["test_kept"]
        if not t["kept"]:
            assert m.hyperparameters["outputscale_normalised"] == pytest.approx(1e-6)
            assert t["contribution"]["max_sd_ratio"] <= t["contribution"]["negligible_below"]
        elif not t["test_kept"]:  # the test would drop it, but it is not negligible over the region
            assert t["contribution"]["max_sd_ratio"] > t["contribution"]["negligible_below"]
            by_contribution += 1
    assert kept <= 4
    # the contribution rule acts (measured: 9 of 20 seeds keep a residual the test alone would drop); a rule
    # that always drops (RESIDUAL_NEGLIGIBLE_SD = ∞) keeps none and fails here. Deterministic given the seeds.
    assert by_contribution >= 1
    for seed in range(5):
        g = torch.Generator().manual_seed(100 + seed)
        X = torch.rand(150, 2, generator=g, dtype=torch.float64) * 2 - 1
        se = torch.full((150,), 0.01, dtype=torch.float64)
        y = 0.5 * torch.sin(3 * X[:, 0]) * torch.cos(2 * X[:, 1]) + se * torch.randn(
            150, generator=g, dtype=torch.float64
        )
        m = fit_gp(X, y, se, basis="quadratic", restarts=1, seed=seed)
        assert m.fit_info["basis_residual"]["kept"] and m.fit_info["basis_residual"]["log_bayes_factor"] > 20
    X, y, se, _ = _quadratic_data(0)
    keep = fit_gp(X, y, se, basis="quadratic", restarts=1, basis_residual="keep")
    assert "basis_residual" not in keep.fit_info
    assert keep.hyperparameters["outputscale_normalised"] > 1e-6
    with pytest.raises(ConfigError, match="basis_residual"):
        fit_gp(X, y, se, basis="quadratic", basis_residual="always")


def _wavy_system(noise_scale=10.0):
    """The pendulum's f, g and barrier with a diffusion no polynomial represents: b₀ = s·θ·(1 + ½ sin 8θ)."""
    base = pendulum(noise_scale)
    s = 0.1 * noise_scale

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        out[:, 0, 0] = s * x[:, 0] * (1.0 + 0.5 * torch.sin(8.0 * x[:, 0]))
        return out

    return make_system(
        name="pendulum-wavy",
        f=base.dynamics.f,
        g=base.dynamics.g,
        b=b,
        h=base.barrier.h,
        domain=base.dynamics.domain,
        inputs=base.dynamics.inputs,
        nominal=base.nominal,
    )


def _sigma_fit(system, M, seed, basis):
    log = collect_rollouts(
        system,
        RolloutConfig(episodes=3 * M // 50, episode_horizon=2.0, exploration=1.0, seed=seed, transitions=M),
    )
    cells = sigma_cells(log, system, cells_per_dim=24)
    return fit_sigma(cells, system_spec=system.spec(), seed=0, basis=basis).for_barrier(system.barrier)


def _rel_rmse(system, learner):
    grid = system.barrier.grid(100)
    true = system.oracle.delta(grid, system.barrier)
    keep = true.abs() > 0.1 * true.abs().max()
    return float(((learner.predict(grid).mean - true)[keep] / true[keep]).square().mean().sqrt())


@pytest.mark.slow
def test_quadratic_basis_on_pendulum_logs_is_more_accurate_and_still_covers():
    """Pendulum ×10, 10⁴ rollout transitions, seeds 0–2: the relative RMS error of Δ̂ over C (|Δ| > 10 % of
    its max) is below 0.6× the error without the basis (measured 9.7 → 0.7 %, 10.7 → 4.3 %, 19.5 → 3.3 %:
    ratios 0.07, 0.41, 0.17; seeds 3–7: 0.04–0.40; polynomial-s010 ×10: 0.10, 0.11, 0.21), and the uniform
    margin still holds at every grid point. On the wavy
    system (a diffusion the basis cannot represent) the uniform margin holds too and the error is no worse
    than 1.25× the error without the basis. Deterministic given the seeds. (It also caught a defect of the
    L-BFGS convergence test: a continuation that stopped after one iteration was reported 'not converged',
    because the loss before it was taken as +∞ — a FitWarning on seed 1's fit.)"""
    system = pendulum(10.0)
    for seed in range(3):
        with_b = _sigma_fit(system, 10_000, seed, "quadratic")
        # Σ₀₀ = s²θ² is in the basis' span: the likelihood-ratio test finds no need for the residual (log BF
        # ≤ 1.2); it is still kept where it is not negligible over X (thin data at the rim), the safe error
        assert not any(t["test_kept"] for t in with_b.sigma.fit_info["basis_residual"])
        without = _sigma_fit(system, 10_000, seed, "none")
        assert _rel_rmse(system, with_b) < 0.6 * _rel_rmse(system, without)
        grid = system.barrier.grid(100)
        mg = compute_margin("lederer", with_b, grid=system.margin_grid(seed=0), domain=system.dynamics.domain)
        assert evaluate(with_b, mg, grid, system.oracle.delta(grid, system.barrier))["max_excess"] <= 0.0
    wavy = _wavy_system()
    with_b, without = _sigma_fit(wavy, 10_000, 0, "quadratic"), _sigma_fit(wavy, 10_000, 0, "none")
    assert all(
        t["kept"] for t in with_b.sigma.fit_info["basis_residual"]
    )  # not a polynomial: kept (log BF 471)
    assert _rel_rmse(wavy, with_b) <= 1.25 * _rel_rmse(wavy, without)
    grid = wavy.barrier.grid(100)
    mg = compute_margin("lederer", with_b, grid=wavy.margin_grid(seed=0), domain=wavy.dynamics.domain)
    assert evaluate(with_b, mg, grid, wavy.oracle.delta(grid, wavy.barrier))["max_excess"] <= 0.0
    assert not math.isnan(mg.global_value)


def test_closed_form_mean_hessian_includes_the_basis():
    """The closed-form ∇²μ used for ψ̂ of degree-2 barriers (filters/terms.py) equals autograd's with a quadratic
    basis (planted defect: leaving out the basis Hessian is off by ≈ 2, the θ² curvature of the truth)."""
    X, y, se, _ = _quadratic_data(N=80)
    m = fit_gp(X, y, se, basis="quadratic", restarts=1)
    xq = torch.rand(4, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 2 - 1
    H = m.mean_hessian(xq)
    Ha = torch.stack(
        [torch.autograd.functional.hessian(lambda v: m.mean(v.unsqueeze(0)).sum(), xq[i]) for i in range(4)]
    )
    assert torch.allclose(H, Ha, atol=1e-9 * float(Ha.abs().max()))


def test_expanded_mean_hessian_equals_the_direct_form():
    """The expanded closed form (two (B, N) products) equals the direct (B, N, n) form to rounding, with and without
    a basis, at states inside and outside the data's box (planted defect: the expansion without its cross terms
    −z mᵀ − m zᵀ is off by O(1) relative)."""
    X, y, se, _ = _quadratic_data(N=80)
    xq = torch.rand(300, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 3 - 1.5
    for basis in ("none", "quadratic"):
        m = fit_gp(X, y, se, basis=basis, restarts=1)
        H, R = m.mean_hessian(xq), m.mean_hessian(xq, direct=True)
        scale = float(R.abs().max())
        assert torch.allclose(H, R, rtol=0, atol=1e-10 * scale), float((H - R).abs().max()) / scale
        assert torch.allclose(H, H.transpose(1, 2), rtol=0, atol=1e-12 * scale)
    post = m._post  # the defect: Σ a_i D d_i d_iᵀ D without the cross terms is far outside that tolerance
    z, inv_l2 = m._to_z(xq), post.lengthscale**-2
    d = (z.unsqueeze(1) - post.Z) * inv_l2
    a = post.outputscale * torch.exp(-0.5 * (d * d / inv_l2).sum(-1)) * post.alpha
    direct = torch.einsum("bn,bni,bnj->bij", a, d, d)
    S2 = torch.einsum("bn,ni,nj->bij", a, post.Z, post.Z)
    no_cross = (
        inv_l2[:, None] * (a.sum(-1)[:, None, None] * (z.unsqueeze(-1) * z.unsqueeze(-2)) + S2) * inv_l2
    )
    assert float((no_cross - direct).abs().max()) > 0.1 * float(direct.abs().max())


def test_sigma_fit_with_a_basis_is_bitwise_reproducible():
    """The same cells and seed give the same model to the last bit (planted defect: the IRLS pilot with torch's
    default CPU least-squares driver, gelsy, differed from run to run in the 6th digit of the margins)."""
    system = pendulum(10.0)
    log = collect_rollouts(
        system, RolloutConfig(episodes=120, episode_horizon=2.0, exploration=1.0, seed=0, transitions=2000)
    )
    cells = sigma_cells(log, system, cells_per_dim=24)
    x = system.barrier.grid(30)
    a, b = (fit_sigma(cells, system_spec=system.spec(), seed=0).predict(x) for _ in range(2))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
