"""The ``band`` margin (ddscbf_gp.margins.band): the lookup table, the rank constant, the margin on a GP and a Σ
model, every front door (learn, bundles, Shield), and its simultaneous coverage on synthetic truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ddscbf_gp import Shield, learn, load_system
from ddscbf_gp.barriers import Barrier
from ddscbf_gp.box import Box
from ddscbf_gp.errors import ConfigError, ModelError
from ddscbf_gp.learned import LearnedDelta
from ddscbf_gp.learners import fit_gp, fit_mlp
from ddscbf_gp.margins import CellTable, MarginKind, compute_margin
from ddscbf_gp.margins.band import band_constant, band_margin

DOMAIN = Box(low=(-2.0, -2.0), high=(2.0, 2.0))


@pytest.fixture(scope="module")
def gp():
    g = torch.Generator().manual_seed(77)
    X = DOMAIN.uniform(80, g)
    se = 0.01 + 0.02 * torch.rand(80, generator=g, dtype=torch.float64)
    y = torch.sin(X[:, 0]) * torch.cos(0.5 * X[:, 1]) + se * torch.randn(80, generator=g, dtype=torch.float64)
    return fit_gp(X, y, se, seed=0, restarts=2)


@pytest.fixture(scope="module")
def grid():
    return DOMAIN.grid(41)


def test_cell_table_lookup_matches_single_state_and_outside():
    g = torch.Generator().manual_seed(0)
    t = CellTable(
        low=torch.tensor([-1.0, 0.0], dtype=torch.float64),
        step=torch.tensor([0.5, 0.25], dtype=torch.float64),
        shape=(4, 8),
        values=torch.rand(32, generator=g, dtype=torch.float64),
        outside=9.0,
    )
    x = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([3.0, 3.0]) - torch.tensor(
        [1.5, 0.5]
    )
    got = t.lookup(x)
    for i in range(x.shape[0]):
        a, b = math.floor((x[i, 0] + 1.0) / 0.5), math.floor(x[i, 1] / 0.25)
        want = float(t.values[a * 8 + b]) if 0 <= a < 4 and 0 <= b < 8 else 9.0
        assert float(got[i]) == want == t.lookup_one(x[i].tolist())
    back = CellTable.from_state(t.state())
    assert torch.equal(back.lookup(x), got)


def test_band_constant_is_the_rank_statistic_and_refuses_too_few_draws():
    T = torch.randperm(1999, generator=torch.Generator().manual_seed(1)).double() + 1.0
    c, k = band_constant(T, 0.05)
    assert k == math.ceil(0.95 * 2000) == 1900 and c == 1900.0
    with pytest.raises(ConfigError, match="draws"):
        band_constant(T[:10], 0.05)


def test_band_margin_on_a_gp(gp, grid):
    m = band_margin(gp, grid=grid, domain=DOMAIN, delta=0.05, max_nodes=400, hyper="none", draws=999)
    b = m.breakdown
    assert m.kind is MarginKind.BAND and not m.heuristic and m.table is not None
    assert b["claim"] == "continuum" and b["grid_nodes"] <= 400 and b["draws"] == 999
    assert 1.645 < b["c"] < 6.0
    assert b["delta_split"]["grid"] + b["delta_split"]["continuum"] + b["delta_split"][
        "jitter"
    ] == pytest.approx(0.05)
    # on the grid nodes the table is at least c·σ (each node is a corner of the cell it indexes)
    inner = grid[(grid < 1.9).all(1)]
    sd = gp.predict(inner).sd
    assert bool((m.pointwise(inner) >= b["c"] * sd * (1 - 1e-9)).all())
    again = band_margin(gp, grid=grid, domain=DOMAIN, delta=0.05, max_nodes=400, hyper="none", draws=999)
    assert again.breakdown["c"] == b["c"]  # seeded by name
    other = band_margin(
        gp, grid=grid, domain=DOMAIN, delta=0.05, max_nodes=400, hyper="none", draws=999, seed=5
    )
    assert other.breakdown["c"] != b["c"]
    assert m.to_dict()["offset"] is None and m.to_dict()["breakdown"]["claim_text"].startswith("uniform on C")


def test_band_with_laplace_hyperparameters_reports_both_constants(gp, grid):
    m = band_margin(gp, grid=grid, domain=DOMAIN, delta=0.05, max_nodes=300, hyper="laplace", draws=999)
    b = m.breakdown
    assert b["hyper"] == "laplace" and b["c"] == b["c_hyper"] and b["c_plugin"] is not None
    assert b["hyper_info"]["samples"] >= 1


def test_laplace_resampling_drops_hyper_parameters_the_data_reject():
    """A quadratic truth under a quadratic basis: the residual GP's hyper-parameters are barely identified, so
    the Laplace curvature is near zero and its (capped) proposals reach values the likelihood rejects. Catches
    the capped Laplace used as is (the defect the importance weights remove): some proposal lies ≥ 10 nats
    below the fit, yet every value kept lies within 6 nats, and the weights concentrate (ESS < proposals)."""
    from ddscbf_gp.margins.band import HYPER_PROPOSALS, laplace_hypers

    g = torch.Generator().manual_seed(3)
    X = DOMAIN.uniform(100, g)
    se = 0.2 + torch.rand(100, generator=g, dtype=torch.float64)
    y = X[:, 1] ** 2 + se * torch.randn(100, generator=g, dtype=torch.float64)
    model = fit_gp(X, y, se, seed=0, restarts=2, basis="quadratic", basis_residual="keep")
    thetas, info = laplace_hypers(model, 8, torch.Generator().manual_seed(0))
    assert len(thetas) == 8 and info["proposals"] == 8 * HYPER_PROPOSALS
    assert info["dnll_max_proposals"] >= 10.0
    assert info["dnll_max_resampled"] <= 6.0
    assert info["effective_sample_size"] < info["proposals"] / 2


def test_band_refuses_what_it_cannot_bound(gp, grid):
    X = DOMAIN.uniform(40, torch.Generator().manual_seed(3))
    mlp = fit_mlp(X, X[:, 0], epochs=5, seed=0)
    with pytest.raises(ModelError, match="band margin"):
        compute_margin("band", mlp, grid=grid, domain=DOMAIN)
    with pytest.raises(ConfigError, match="band_hyper"):
        compute_margin("band", gp, grid=grid, domain=DOMAIN, band_hyper="full")


def test_sigma_mode_band_shares_draws_between_barriers():
    from ddscbf_gp.experiments import load_experiment
    from ddscbf_gp.experiments.logs import fit_logged

    exp = load_experiment("pendulum-x10-logs").with_overrides(
        **{"data.transitions": 3000, "data.episodes": 150}
    )
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    learner, _, _, _ = fit_logged(exp, system)
    grid = system.margin_grid(seed=0)
    m1 = band_margin(
        learner, grid=grid, domain=system.dynamics.domain, delta=0.05, max_nodes=500, hyper="none"
    )
    assert m1.breakdown["mode"] == "sigma" and m1.breakdown["draws_reused"] == 0
    assert m1.breakdown["claim"] == "continuum"  # the pendulum's barrier is quadratic: ∇²h constant per cell
    h = system.barrier
    double = Barrier(lambda x: 2.0 * h.h(x), domain=h.domain, name="2h")
    m2 = band_margin(
        learner.sigma.for_barrier(double),
        grid=grid,
        domain=system.dynamics.domain,
        delta=0.05,
        max_nodes=500,
        hyper="none",
    )
    assert m2.breakdown["draws_reused"] == 1
    # Δ_2h = 2Δ_h, so the same draws give the same c and twice the table
    assert m2.breakdown["c"] == pytest.approx(m1.breakdown["c"], rel=1e-9)
    x = grid[::7]
    assert torch.allclose(m2.pointwise(x), 2.0 * m1.pointwise(x), rtol=1e-9)
    # a family of barriers: one c from the max over the family (≥ each member's own c, same draws)
    from ddscbf_gp.margins.band import band_margins

    other = Barrier(lambda x: 0.3 - x[:, 0] ** 2 - 0.2 * x[:, 1] ** 2, domain=h.domain, name="ellipse")
    lo = learner.sigma.for_barrier(other)
    kw = dict(grid=grid, domain=system.dynamics.domain, delta=0.05, max_nodes=500, hyper="none")
    own = band_margin(lo, **kw)
    fam = band_margins([learner, lo], **kw)
    assert fam[0].breakdown["c"] == fam[1].breakdown["c"] and fam[0].breakdown["family_size"] == 2
    assert fam[0].breakdown["c"] >= max(m1.breakdown["c"], own.breakdown["c"]) - 1e-12
    # the patched Lederer bound is selectable in Σ-mode too, and tighter than the original
    dom = system.dynamics.domain
    old = compute_margin("lederer", learner, grid=grid, domain=dom)
    new = compute_margin("lederer-patched", learner, grid=grid, domain=dom)
    assert new.kind is MarginKind.LEDERER_PATCHED and new.global_value < old.global_value


@pytest.fixture(scope="module")
def learned_band():
    with pytest.MonkeyPatch.context() as mp:  # a small grid: the front door, not the size, is under test
        mp.setattr("ddscbf_gp.margins.band.BAND_MAX_NODES", 600)
        return learn(load_system("pendulum"), points=50, draws=2_000, seed=0, margin="band", restarts=1)


def test_fit_cli_band_prints_the_claim(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from ddscbf_gp.cli import app

    monkeypatch.setattr("ddscbf_gp.margins.band.BAND_MAX_NODES", 400)
    runner = CliRunner()
    data = tmp_path / "d.npz"
    res = runner.invoke(app, ["collect", "pendulum", "--points", "40", "--draws", "2000", "--out", str(data)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["fit", str(data), "--margin", "band", "--out", str(tmp_path / "m.pt")])
    assert res.exit_code == 0, res.output
    out = " ".join(res.output.split())  # rich wraps at the console width (a long tmp path moves the breaks)
    assert "band margin" in out and "claim: uniform on C" in out


def test_learn_band_bundle_and_shield(learned_band, tmp_path):
    ld = learned_band
    system = load_system("pendulum")
    assert ld.margin.kind is MarginKind.BAND and ld.margin.breakdown["hyper"] == "laplace"
    x = system.barrier.sample(64, torch.Generator().manual_seed(4))
    _, m = ld.predict(x)
    assert torch.equal(m, ld.margin.pointwise(x))
    path = ld.save(tmp_path / "b.pt")
    back = LearnedDelta.load(path, system=system)
    assert torch.equal(back.margin.pointwise(x), ld.margin.pointwise(x))
    assert back.margin.breakdown["c"] == ld.margin.breakdown["c"]
    shield = Shield(system, back)
    u_nom = torch.zeros(64, 1, dtype=torch.float64)
    out = shield.filter(x, u_nom)
    assert torch.allclose(torch.as_tensor(out.margin), ld.margin.pointwise(x))
    one = shield.filter(x[3].numpy(), np.zeros(1))
    assert one.margin == pytest.approx(float(ld.margin.pointwise(x[3:4])[0]), rel=1e-12)


def test_band_warns_when_its_continuum_term_sets_the_margin():
    """In 4-D under a small node cap the cells are a third of each axis wide: the continuum term between grid
    nodes then dwarfs the posterior band and the margin says so (MarginWarning naming the fix). The 2-D fits of
    this file build their bands with no warning (pytest turns warnings into errors)."""
    from ddscbf_gp.errors import MarginWarning

    g = torch.Generator().manual_seed(3)
    X = torch.rand(120, 4, generator=g, dtype=torch.float64)
    y = torch.sin(6.0 * X[:, 0]) * torch.cos(5.0 * X[:, 1]) + 0.01 * torch.randn(
        120, generator=g, dtype=torch.float64
    )
    gp = fit_gp(X, y, torch.full((120,), 0.01, dtype=torch.float64), seed=0, restarts=1)
    box = Box(low=(0.0,) * 4, high=(1.0,) * 4)
    grid = torch.rand(2000, 4, generator=g, dtype=torch.float64)
    with pytest.warns(MarginWarning, match="continuum term"):
        m = band_margin(gp, grid=grid, domain=box, delta=0.05, draws=199, max_nodes=81, hyper="none")
    assert m.breakdown["eta_over_band_median"] > 1.0


def test_the_default_margin_is_the_band_up_to_three_dimensions():
    """``margin = "auto"`` (the default of learn, fit and the TOML) resolves to the band for n ≤ 3 and to lederer
    beyond, where the band's grid is too coarse; without n it is a one-line error, never a silent choice."""
    import inspect

    from ddscbf_gp.experiments.schema import GPConfig
    from ddscbf_gp.margins import AUTO, check_margin_options, resolve_margin_kind

    assert [resolve_margin_kind(AUTO, n) for n in (1, 2, 3, 4, 6)] == ["band"] * 3 + ["lederer-patched"] * 2
    assert resolve_margin_kind("beta", 2) == "beta"
    with pytest.raises(ConfigError, match="margin: 'auto' needs the state dimension"):
        resolve_margin_kind(AUTO, None)
    assert check_margin_options(AUTO) is None
    with pytest.raises(ConfigError, match="auto"):
        check_margin_options("wide")
    assert GPConfig().margin == AUTO and inspect.signature(learn).parameters["margin"].default == AUTO


def test_band_warns_on_standard_errors_from_a_handful_of_draws():
    """The band takes Algorithm-1 SEs as noise SDs; from < 100 draws per point they are too rough (on the
    pendulum ×10 it did not cover at 10 and 30 draws, docs/decisions.md), so it says so and names the fix;
    lederer and enough draws stay silent (pytest turns warnings into errors)."""
    from ddscbf_gp.errors import MarginWarning
    from ddscbf_gp.margins.band import BAND_MIN_DRAWS, warn_if_few_draws

    with pytest.warns(MarginWarning, match="draws"):
        warn_if_few_draws("band", torch.tensor([BAND_MIN_DRAWS, 10]))
    warn_if_few_draws("lederer", torch.tensor([10]))
    warn_if_few_draws(MarginKind.BAND, torch.tensor([BAND_MIN_DRAWS]))


def test_band_of_a_delta_no_learned_entry_enters_is_zero():
    """Δ_h of an affine h (∇²h = 0) has σ = 0 at every node: the rank statistic is 0, not an error."""
    from ddscbf_gp.margins.band import _statistic

    assert torch.equal(_statistic(torch.randn(5, 7), torch.zeros(7)), torch.zeros(5, dtype=torch.float64))


def _coupled_system():
    """Rank-one noise entering both states (Σ = a(x)² [[1, 1], [1, 1]]): the three entries' targets are perfectly
    correlated, and h = 1 − |x|² weights Σ_00 and Σ_11 with the same sign."""
    from ddscbf_gp.systems.base import make_system

    def f(x):
        return torch.stack([x[:, 1], -x[:, 0] - 0.5 * x[:, 1]], -1)

    def g(x):
        out = x.new_zeros(x.shape[0], 2, 1)
        out[:, 1, 0] = 1.0
        return out

    def b(x):
        out = x.new_zeros(x.shape[0], 2, 1)
        amp = 0.3 * (1.0 + 0.5 * x[:, 0] ** 2)
        out[:, 0, 0] = amp
        out[:, 1, 0] = amp
        return out

    return make_system(
        name="coupled",
        f=f,
        g=g,
        b=b,
        h=lambda x: 1.0 - x[:, 0] ** 2 - x[:, 1] ** 2,
        domain=((-1.2, -1.2), (1.2, 1.2)),
        inputs=((-2.0,), (2.0,)),
        nominal=lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype),
    )


def test_sigma_band_draws_carry_the_entries_shared_noise(monkeypatch):
    """Entries fitted to targets of the same transitions have correlated errors (Cov(T_kl, T_mn) = Σ_kmΣ_ln +
    Σ_knΣ_lm): the Σ-mode band draws each entry's error as its prior part minus A·noise with the noise shared
    across entries, and standardises by the SD with the cross terms. Checks: the draws' variance of e_h at the
    nodes matches that SD (S = 1 999; the relative SE of a variance is √(2/S) = 3 %, so 15 % is > 4 SE); the SD
    without the cross terms (the planted defect: entries taken as independent) is ≥ 20 % below it; and the margin
    covers Δ_h on a grid of C."""
    import warnings

    from ddscbf_gp.data import RolloutConfig, collect_rollouts
    from ddscbf_gp.data.cells import sigma_cells
    from ddscbf_gp.learners.sigma import fit_sigma
    from ddscbf_gp.margins import band as band_mod
    from ddscbf_gp.margins import evaluate

    system = _coupled_system()
    log = collect_rollouts(
        system, RolloutConfig(episodes=100, episode_horizon=2.0, exploration=1.0, seed=0, transitions=3000)
    )
    sm = fit_sigma(sigma_cells(log, system, cells_per_dim=10), system_spec=system.spec(), restarts=1, seed=0)
    assert len(sm.learned) == 3
    corr = band_mod.target_correlation(sm)
    assert corr is not None and float(corr[:, 0, 2].min()) > 0.99
    lr = sm.for_barrier(system.barrier)
    seen = []
    real = band_mod._sigma_combination

    def spy(model, pe, learned, bg, corr=None):
        seen.append((pe, learned, bg, corr))
        return real(model, pe, learned, bg, corr)

    monkeypatch.setattr(band_mod, "_sigma_combination", spy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", band_mod.MarginWarning)
        m = compute_margin(
            "band", lr, grid=system.margin_grid(seed=0), domain=system.dynamics.domain, band_hyper="none"
        )
    pe, learned, bg, corr_used = seen[0]
    assert corr_used is not None
    sd, e_plug, *_ = real(lr, pe, learned, bg, corr_used)
    sd_indep, *_ = real(lr, pe, learned, bg, None)
    keep = sd > 0.1 * float(sd.max())
    ratio = e_plug.double().var(0)[keep] / sd[keep] ** 2
    assert float((ratio - 1.0).abs().median()) < 0.15, ratio.median()
    assert float((sd_indep[keep] / sd[keep]).median()) < 0.8
    grid = system.barrier.grid(60)
    ev = evaluate(lr, m, grid, system.oracle.delta(grid, system.barrier))
    assert ev["max_excess"] <= 0.0
