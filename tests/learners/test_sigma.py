"""Σ-mode learner: aggregation, the plug-in noise model, uniform margins for any barrier, reach, save/load."""

import math

import pytest
import torch

from ddscbf_gp.data import CollectConfig, RolloutConfig, collect, collect_rollouts
from ddscbf_gp.data.cells import aggregate, delta_cells, entries_for, sigma_cells, sigma_cells_replicates
from ddscbf_gp.errors import ModelError
from ddscbf_gp.learners import fit_gp
from ddscbf_gp.learners.cell_fit import fit_delta_cells
from ddscbf_gp.learners.sigma import SigmaModel, data_reach, fit_sigma
from ddscbf_gp.margins import compute_margin, evaluate
from ddscbf_gp.systems import load_system
from ddscbf_gp.systems.pendulum import pendulum
from reports.stages.logs import second_barrier_system


def _log(system, M, seed, **kw):
    per_episode = 50 if system.name == "pendulum" else 150
    cfg = dict(
        episodes=max(20, 3 * M // per_episode), episode_horizon=2.0, exploration=1.0, seed=seed, transitions=M
    )
    cfg.update(kw)
    return collect_rollouts(system, RolloutConfig(**cfg))


def _fit(system, log, noise="plugin"):
    cells = sigma_cells(log, system, cells_per_dim=24)
    return fit_sigma(cells, system_spec=system.spec(), noise=noise, seed=0), cells


def _excess(system, learner, margin, grid=None):
    grid = system.barrier.grid(100) if grid is None else grid
    return evaluate(learner, margin, grid, system.oracle.delta(grid, system.barrier))


def test_entries_and_exact_replicate_aggregation():
    assert entries_for(3) == [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    assert entries_for(3, [2, 0]) == [(0, 0), (0, 2), (2, 2)]
    x = torch.tensor([[0.0, 1.0], [0.5, 0.5], [0.0, 1.0], [0.5, 0.5], [0.0, 1.0]], dtype=torch.float64)
    t = torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]], dtype=torch.float64)
    cd = aggregate(x, t, domain=None, cells_per_dim=None, entries=[(0, 0)])
    order = torch.argsort(cd.x[:, 0])
    assert torch.equal(cd.count[order], torch.tensor([3, 2]))
    assert torch.allclose(cd.mean[order, 0], torch.tensor([3.0, 3.0], dtype=torch.float64))
    assert torch.allclose(cd.sumsq[order, 0], torch.tensor([35.0, 20.0], dtype=torch.float64))
    assert float(cd.spread.max()) == 0.0


@pytest.mark.statistical
def test_isserlis_variance_of_the_targets(gen):
    """Var(e_k e_l/dt) = Σ_kk Σ_ll + Σ_kl² (the plug-in noise model). 4·10⁵ Gaussian draws; the relative
    SE of a sample variance of these targets is ≲ 0.6 %, so the 4 % tolerance fails with probability < 1e-9."""
    S = torch.tensor([[0.5, 0.3], [0.3, 0.4]], dtype=torch.float64)
    dt = 0.01
    e = (
        torch.randn(400_000, 2, generator=gen, dtype=torch.float64)
        @ torch.linalg.cholesky(S).T
        * math.sqrt(dt)
    )
    for k, l_ in ((0, 0), (0, 1), (1, 1)):
        T = e[:, k] * e[:, l_] / dt
        assert abs(float(T.mean()) - float(S[k, l_])) < 0.01
        assert abs(float(T.var()) / float(S[k, k] * S[l_, l_] + S[k, l_] ** 2) - 1) < 0.04


@pytest.fixture(scope="module")
def pend10():
    system = load_system("pendulum", noise_scale=10.0)
    log = _log(system, 10_000, seed=1)
    return system, log, _fit(system, log)


@pytest.mark.statistical
@pytest.mark.parametrize("name", ["pendulum", "polynomial"])
@pytest.mark.parametrize("M", [10_000, 100_000])
def test_uniform_margin_holds_at_every_grid_point(name, M):
    """The Σ-mode Lederer margin covers |Δ − Δ̂| at every point of a 100×100 grid of C (max excess ≤ 0), on
    the pinned systems (noise ×1) from 10⁴ and 10⁵ logged rollout transitions — and margin/30 does not
    (the check can fail). Seeded; each fit fails with probability ≤ δ = 0.01 under Thm 3.1's assumptions
    (Σ_kl a sample of the fitted GP prior), so the four cases together ≤ 0.04."""
    system = load_system(name)
    log = _log(system, M, seed=2)
    sm, _ = _fit(system, log)
    learner = sm.for_barrier(system.barrier)
    grid = system.barrier.dense_points(4000)
    m = compute_margin("lederer", learner, grid=grid, domain=system.dynamics.domain, delta=0.01)
    ev = _excess(system, learner, m)
    assert ev["max_excess"] <= 0.0, ev
    assert ev["sup_error"] > 0
    weak = type(m)(
        **{**m.__dict__, "offsets": tuple(o / 30 for o in m.offsets), "coefs": tuple(c / 30 for c in m.coefs)}
    )
    assert _excess(system, learner, weak)["max_excess"] > 0.0
    assert m.breakdown["learned_entries"] == 1 and len(m.breakdown["structural_zero_entries"]) == 2


@pytest.mark.statistical
def test_plugin_noise_model_vs_empirical(pend10):
    """At 10⁴ exploration transitions (≈ 37 per cell) the empirical per-cell variance makes the GP overconfident:
    its posterior band is exceeded; the plug-in model's margin holds everywhere. Seeded (deterministic); the
    plug-in side fails with probability ≤ δ = 0.05 under Thm 3.1's assumptions. The empirical fit is compared without
    the cell-target bias term (margins/cells.py): that term is a plug-in of the fitted curvature, which on the
    empirical fit is its residual GP's wiggle through the χ² scatter, and it would hide the overconfidence."""
    system, log, (sm, _) = pend10
    grid = system.barrier.dense_points(4000)
    emp = _fit(system, log, noise="empirical")[0]
    for i in emp.learned:
        emp.models[i].fit_info.pop("cell_spread", None)
    ev = {}
    for noise, model in (("plugin", sm), ("empirical", emp)):
        learner = model.for_barrier(system.barrier)
        ev[noise] = _excess(
            system, learner, compute_margin("lederer", learner, grid=grid, domain=system.dynamics.domain)
        )
    assert ev["plugin"]["max_excess"] <= 0.0 < ev["empirical"]["max_excess"], ev


def test_delta_mode_on_logs_matches_sigma_mode_for_rank_one_b(pend10):
    """b = [sθ, 0] is rank one and ∇²h is constant, so q = ½∇²h₀₀ e₀²/dt ∝ the Σ₀₀ target: Δ-mode and Σ-mode
    must agree up to the optimiser (a wrong weight ½ vs 1 on the diagonal would differ by 2×)."""
    system, log, (sm, _) = pend10
    gp = fit_delta_cells(delta_cells(log, system, cells_per_dim=24), seed=0)
    assert gp.fit_info["noise"] == "plugin"
    grid = system.barrier.dense_points(2000)
    a, b = sm.for_barrier(system.barrier).predict(grid), gp.predict(grid)
    scale = float(system.oracle.delta(grid, system.barrier).abs().max())
    assert float((a.mean - b.mean).abs().max()) < 0.02 * scale
    assert float((a.sd / b.sd).log().abs().max()) < 0.1


def test_sd_and_margin_grow_away_from_the_data():
    """Logs near the centre of C only (h ≥ 0.17, short episodes, no exploration): the posterior SD and the
    margin at the rim of C exceed those at the centre, and the reach reports part of C as unvisited."""
    system = pendulum(10.0)
    log = collect_rollouts(system, RolloutConfig(episodes=400, episode_horizon=0.05, h_min=0.17, seed=4))
    sm, cells = _fit(system, log)
    learner = sm.for_barrier(system.barrier)
    grid = system.barrier.dense_points(4000)
    m = compute_margin("lederer", learner, grid=grid, domain=system.dynamics.domain)
    h = system.barrier.value(grid)
    centre, rim = grid[h > 0.17], grid[h < 0.02]
    sd_c, sd_r = learner.predict(centre).sd, learner.predict(rim).sd
    assert float(sd_r.median()) > 3 * float(sd_c.median())
    assert float(m.pointwise(rim).median()) > 2 * float(m.pointwise(centre).median())
    reach = data_reach(
        grid,
        domain=system.dynamics.domain,
        cells_x=cells.x,
        cells_per_dim=24,
        cells_count=cells.count,
    )
    assert reach["fraction_in_occupied_cells"] < 0.6
    assert reach["fraction_reached"] <= reach["fraction_in_occupied_cells"]
    ev = _excess(system, learner, m)
    assert ev["max_excess"] <= 0.0, ev


@pytest.mark.statistical
def test_one_sigma_model_serves_a_second_barrier(pend10, tmp_path):
    """Fitted once for the pendulum (h₁), saved, loaded and used for h₂ (not seen at fit time): the margin
    covers |Δ_h₂ − Δ̂_h₂| on the grid of C₂. Seeded; fails with probability ≤ δ = 0.05 under Thm 3.1's assumptions."""
    system, _, (sm, _) = pend10
    path = sm.save(tmp_path / "sigma.pt")
    back = SigmaModel.load(path)
    x = system.barrier.dense_points(500)
    for a, b in zip(back.predict(x), sm.predict(x), strict=True):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)
    s2 = second_barrier_system(10.0)
    back.check_compatible(s2)
    learner = back.for_barrier(s2.barrier)
    grid = s2.barrier.dense_points(4000)
    m = compute_margin("lederer", learner, grid=grid, domain=s2.dynamics.domain)
    ev = _excess(s2, learner, m)
    assert ev["max_excess"] <= 0.0 and ev["sup_error"] < 0.5 * ev["sup_abs_delta"], ev
    beta = compute_margin("beta", learner, grid=grid, domain=s2.dynamics.domain, beta=2.0)
    assert beta.heuristic and beta.global_value < m.global_value


def test_model_compatibility_errors(pend10, tmp_path):
    _, _, (sm, _) = pend10
    with pytest.raises(ModelError, match="state box X"):
        sm.check_compatible(load_system("polynomial"))
    with pytest.raises(ModelError, match="n=2 states"):
        sm.check_compatible(load_system("benchmark4d"))
    bad = tmp_path / "x.pt"
    torch.save({"format": "other"}, bad)
    with pytest.raises(ModelError, match="expected a Σ model"):
        SigmaModel.load(bad)
    with pytest.raises(ModelError, match="does not exist"):
        SigmaModel.load(tmp_path / "none.pt")


@pytest.mark.statistical
def test_replicates_give_the_delta_mode_answer():
    """Algorithm-1 data (40 points × 4000 draws, pendulum ×10): Σ-mode on the exact replicate sums and today's
    Δ-mode GP agree within 4 combined posterior SDs everywhere on C, and both are within their margins of the
    truth. Independent draws for the two; each |difference|/sd is ≈ N(0, 1) pointwise, and 4 SDs on a smooth
    difference fails with probability ≲ 1e-3 (seeded)."""
    system = pendulum(10.0)
    cfg = CollectConfig(points=40, draws=4000, seed=5)
    sm = fit_sigma(sigma_cells_replicates(system, cfg), system_spec=system.spec(), seed=0)
    ds = collect(system, CollectConfig(points=40, draws=4000, seed=6))
    y, se = ds.estimate()
    gp = fit_gp(ds.points, y, se, restarts=2, seed=0)
    grid = system.barrier.dense_points(2000)
    a, b = sm.for_barrier(system.barrier).predict(grid), gp.predict(grid)
    z = (a.mean - b.mean).abs() / (a.sd**2 + b.sd**2).sqrt()
    assert float(z.max()) < 4.0, float(z.max())
    assert sm.fit_info["cells_per_dim"] is None and sm.fit_info["transitions"] == 160_000


def test_filter_step_cache_is_not_stale(pend10):
    """The Σ-model learner caches one prediction per x object (one GP pass per filter step); an in-place change
    of x must not return the old prediction."""
    system, _, (sm, _) = pend10
    learner = sm.for_barrier(system.barrier)
    x = system.barrier.dense_points(50)
    a = learner.predict(x).mean.clone()
    x.mul_(0.5)
    b = learner.predict(x).mean
    assert not torch.allclose(a, b) and torch.allclose(b, learner.predict(x.clone()).mean)


@pytest.mark.statistical
def test_cell_correction_calibrates_the_posterior_sd():
    """Cells of X average Σ over their start states; where Σ → 0 (θ = 0) that bias is many SEs and the posterior
    SD is overconfident. With the plug-in cell correction the 2-sd coverage of |Δ − Δ̂| on C at 10⁵ pendulum ×10
    transitions is ≥ 0.9 (measured 1.00), without it (and without the cell refinement, which halves the cells
    next to θ = 0 and so shrinks the same bias: 0.94 with refinement alone) < 0.9 (measured 0.76). Seeded
    (deterministic); a correct correction misses 0.9 only if the GP's own 2-sd band fails on > 10 % of C."""
    system = pendulum(10.0)
    cells = sigma_cells(_log(system, 100_000, seed=1), system, cells_per_dim=24)
    grid = system.barrier.grid(100)
    true = system.oracle.delta(grid, system.barrier)
    cov = {}
    for corr in (True, False):
        learner = fit_sigma(
            cells, system_spec=system.spec(), cell_correction=corr, seed=0, refine=corr
        ).for_barrier(system.barrier)
        pr = learner.predict(grid)
        cov[corr] = float(((pr.mean - true).abs() <= 2 * pr.sd).double().mean())
    assert cov[True] >= 0.9 > cov[False], cov


def _thin_rim_system(amp=1.0, at=0.40, width=0.03):
    """The pendulum with a Σ no polynomial represents, its feature where rollout logs are thin: b₀ = sθ(1 +
    A·exp(−((|θ| − a)/w)²)), a bump at |θ| ≈ 0.40 (the rim of C is at 0.416; ~16 of 10⁴ transitions get there)."""
    from ddscbf_gp.systems import make_system

    base = pendulum(10.0)

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        th = x[:, 0]
        out[:, 0, 0] = 1.0 * th * (1.0 + amp * torch.exp(-(((th.abs() - at) / width) ** 2)))
        return out

    return make_system(
        name="pendulum-thin-rim",
        f=base.dynamics.f,
        g=base.dynamics.g,
        b=b,
        h=base.barrier.h,
        domain=base.dynamics.domain,
        inputs=base.dynamics.inputs,
        nominal=base.nominal,
    )


def test_reach_counts_transitions_where_a_bump_in_sigma_hides_in_thin_logs():
    """A Σ with a narrow bump at the rim of C, 10⁴ rollout transitions (seed 0): the fitted model misses the bump
    (ML-II finds no residual; the uniform margin does not cover it — the bound's assumption fails there, see
    docs/decisions.md), and the reach from transition counts says so: < 80 % of C lies in cells with ≥ 10
    transitions while > 90 % lies in occupied cells (measured 73 % and 96 %). Deterministic given the seed;
    a reach that counted occupied cells only (or the old posterior-SD ratio, 95–100 %) fails the first assertion."""
    system = _thin_rim_system()
    M = 10_000
    log = collect_rollouts(
        system,
        RolloutConfig(episodes=3 * M // 50, episode_horizon=2.0, exploration=1.0, seed=0, transitions=M),
    )
    cells = sigma_cells(log, system, cells_per_dim=24)
    learner = fit_sigma(cells, system_spec=system.spec(), seed=0).for_barrier(system.barrier)
    grid = system.margin_grid(seed=0)
    reach = data_reach(
        grid,
        domain=system.dynamics.domain,
        cells_x=cells.x,
        cells_per_dim=24,
        cells_count=cells.count,
    )
    assert reach["fraction_reached"] < 0.8 and reach["fraction_in_occupied_cells"] > 0.9, reach
    t = learner.sigma.fit_info["basis_residual"][0]
    assert not t["test_kept"]  # the likelihood-ratio test cannot see the bump from these logs


@pytest.mark.statistical
def test_scheffe_pilot_band_is_simultaneous_and_the_pointwise_one_is_not():
    """The polynomial pilot's upper value |μ| + c·sd bounds Σ at every cell at once (Scheffé's c = √χ²_p(1 − δ_p))
    on thin, skewed cells (Σ = 0.05 + x², 300 transitions, most near x = −1; R = 400 SeedSequence children).
    Nominal δ_p = 0.05; measured 0.07 (the GLS covariance is taken at the fitted weights, which are low exactly
    where the estimate is low), so the check is ≤ 0.10 (false failure ≈ 1 % at a true 0.07). Planted defect:
    the pointwise 2-SD upper value (the old ``PLUGIN_UPPER``) must fail on ≥ 12 % of the replicates (measured
    18 %; false failure < 0.1 % at a true 0.18)."""
    import numpy as np

    from ddscbf_gp.box import Box
    from ddscbf_gp.learners.cell_fit import _poly_pilots, pilot_multiplier

    dom = Box(low=(-1.0,), high=(1.0,))
    R, M = 400, 300
    fails = {"scheffe": 0, "pointwise": 0}
    c = None
    for child in np.random.SeedSequence(7).spawn(R):
        g = torch.Generator().manual_seed(int(child.generate_state(1)[0]))
        x = torch.rand(M, 1, generator=g, dtype=torch.float64) ** 2 * 2.0 - 1.0
        truth_fn = lambda z: 0.05 + z[:, 0] ** 2  # noqa: E731
        t = truth_fn(x) * torch.randn(M, generator=g, dtype=torch.float64) ** 2
        cells = aggregate(x, t.unsqueeze(-1), domain=dom, cells_per_dim=20, entries=[(0, 0)])
        pilot = _poly_pilots(cells, [0], [(0, 0)], 1, 2)[0]
        pr = pilot.predict(cells.x)
        c = pilot_multiplier("scheffe", features=int(pilot.coef.shape[0]), entries=1, pilot_delta=0.05)
        truth = truth_fn(cells.x)
        fails["scheffe"] += int(((pr.mean + c * pr.sd) < truth).any())
        fails["pointwise"] += int(((pr.mean + 2.0 * pr.sd) < truth).any())
    assert c == pytest.approx(math.sqrt(7.814727903), rel=1e-6)  # √χ²_3(0.95)
    assert fails["scheffe"] / R <= 0.10, fails
    assert fails["pointwise"] / R >= 0.12, fails


def test_a_scheffe_pilot_spends_its_delta_in_the_margin(pend10):
    """A Σ model fitted with the Scheffé pilot records δ_p; every uniform margin of it is computed at δ − δ_p (one
    union bound) and says so; the pointwise pilot spends nothing; δ ≤ δ_p is a one-line error."""
    from ddscbf_gp.errors import ConfigError

    system, log, _ = pend10
    cells = sigma_cells(log, system, cells_per_dim=12)
    sm = fit_sigma(cells, system_spec=system.spec(), restarts=1, seed=0)
    assert sm.fit_info["pilot_band"] == "scheffe" and sm.fit_info["pilot_delta"] > 0
    lr = sm.for_barrier(system.barrier)
    grid = system.margin_grid(seed=0)
    m = compute_margin("lederer", lr, grid=grid, domain=system.dynamics.domain, delta=0.05)
    assert m.breakdown["delta_total"] == 0.05
    assert m.breakdown["delta"] == pytest.approx(0.05 - sm.fit_info["pilot_delta"])
    beta = compute_margin("beta", lr, grid=grid, domain=system.dynamics.domain, delta=0.05)
    assert "pilot_delta" not in beta.breakdown  # a heuristic spends no δ
    with pytest.raises(ConfigError, match="pilot_delta"):
        compute_margin("lederer", lr, grid=grid, domain=system.dynamics.domain, delta=0.001)
    old = fit_sigma(cells, system_spec=system.spec(), restarts=1, seed=0, plugin_upper=2.0)
    assert old.fit_info["pilot_band"] == "pointwise" and old.fit_info["pilot_delta"] == 0.0
    m_old = compute_margin(
        "lederer", old.for_barrier(system.barrier), grid=grid, domain=system.dynamics.domain
    )
    assert "pilot_delta" not in m_old.breakdown and m_old.breakdown["delta"] == 0.05


def test_cell_bias_term_covers_the_centroid_bias_of_uncorrected_cells(pend10):
    """The margins' cell-target bias term (margins/cells.py) against the truth: fitted without the centroid
    correction, a cell's target is biased by r_c = avg_j Σ(x_j) − Σ(x̄_c) (computed from the true Σ at the logged
    starts), and the posterior mean by A(x)·r. The term b(x) = ½|tr(H̄ Σ_c A Cov_c)| + ½V Σ_c|A| s_c² must cover it at
    every grid point (its H̄, V are plug-ins from the fit; the truth's Σ = s²θ² is in the basis). Planted defect:
    the constant part H̄ left out (the basis' curvature forgotten) must fall below the true effect."""
    from ddscbf_gp.margins.band import posterior_smoother
    from ddscbf_gp.margins.cells import cell_bias

    system, log, _ = pend10
    cells = sigma_cells(log, system, cells_per_dim=12)
    sm = fit_sigma(cells, system_spec=system.spec(), restarts=1, seed=0, cell_correction=False, refine=False)
    (i,) = sm.learned
    gp = sm.models[i]
    k, l_ = sm.entries[i]

    def sig(x):
        b = system.oracle.b(x)
        return (b @ b.transpose(-1, -2))[:, k, l_]

    r = torch.zeros(cells.x.shape[0], dtype=torch.float64).index_add_(0, cells.inv, sig(cells.starts))
    r = r / cells.count.to(torch.float64) - sig(cells.x)
    grid = system.barrier.grid(40)
    true_effect = (posterior_smoother(gp.exact_posterior, gp._to_z(grid)) @ r).abs()
    b = cell_bias(gp, grid)
    assert float(true_effect.max()) > 0
    assert bool((b >= true_effect).all()), float((true_effect - b).max())
    from ddscbf_gp.margins.cells import _hessians

    # defect: the pilot's curvature taken as the fit's (as if a correction had removed it): H̄ = 0, V from the
    # (dropped) residual only
    gp.fit_info["pilot_hessian"] = _hessians(gp, grid[:1])[0]
    weak = cell_bias(gp, grid)
    assert not bool((weak >= true_effect).all())
