"""Cell refinement of the aggregated Σ / Δ targets (:meth:`ddscbf_gp.data.cells.CellData.refine`): where
the transitions' noise SDs differ by a large factor inside a cell the cell mean wastes information, so such
cells are halved along the axis that separates the SDs; it must help exactly there and nowhere else."""

import pytest
import torch

from ddscbf_gp.box import Box
from ddscbf_gp.data import RolloutConfig, collect_rollouts
from ddscbf_gp.data.cells import REFINE_EFFICIENCY, aggregate, sigma_cells
from ddscbf_gp.learners.sigma import fit_sigma
from ddscbf_gp.systems.pendulum import pendulum

BOX = Box(low=(-0.5, -0.5), high=(0.5, 0.5))


def _cells(M=20_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(M, 2, generator=g, dtype=torch.float64) - 0.5
    sig = x[:, :1] ** 2  # Σ ∝ θ²: a zero at θ = 0, no dependence on ω
    t = sig * torch.randn(M, 1, generator=g, dtype=torch.float64) ** 2
    return x, sig, aggregate(x, t, domain=BOX, cells_per_dim=8, entries=[(0, 0)])


def _efficiency(cells, s):
    inv = cells.inv
    C = cells.x.shape[0]
    s1 = torch.zeros(C, dtype=torch.float64).index_add_(0, inv, s)
    s2 = torch.zeros(C, dtype=torch.float64).index_add_(0, inv, s * s)
    return s1.square() / (cells.count.to(torch.float64) * s2)


def test_refine_splits_only_where_the_cell_mean_wastes_information_and_along_the_right_axis():
    """Σ ∝ θ² on 8×8 cells: the cells next to θ = 0 keep 5/9 of their information (whatever their width), the
    others ≥ 0.94. Refinement halves only θ (axis 0; splitting ω cannot help, and a wrong-axis rule keeps the
    information lost and fails the second assertion), the information kept rises, the transitions and
    the targets' sums are preserved, and the cells' means stay means of their own transitions."""
    x, sig, cells = _cells()
    before = _efficiency(cells, sig[:, 0])
    assert float(before.min()) < 0.6
    out = cells.refine(sig)
    lev = out.levels
    assert int(lev[:, 1].max()) == 0 and int(lev[:, 0].max()) >= 2  # only θ is halved
    after = _efficiency(out, sig[:, 0])
    # the information the cell means keep, Σ count·eff / M: the cell [0, w] keeps 5/9 at any width, but
    # fewer and fewer transitions sit in it (measured 0.84 → 0.93, the cell budget 2× binding)
    kept = [float((c.count * e).sum()) / x.shape[0] for c, e in ((cells, before), (out, after))]
    assert kept[1] > kept[0] + 0.05, kept
    assert int(out.count.sum()) == x.shape[0] == out.transitions
    assert torch.allclose(
        (out.mean[:, 0] * out.count).sum(), (cells.mean[:, 0] * cells.count).sum(), rtol=1e-12
    )
    inv = out.inv
    direct = torch.zeros(out.x.shape[0], dtype=torch.float64).index_add_(0, inv, out.targets[:, 0])
    assert torch.allclose(direct / out.count, out.mean[:, 0], rtol=1e-12)
    assert out.meta["refined"]["cells_after"] == out.x.shape[0] <= 2 * cells.x.shape[0]


def test_refine_leaves_homoscedastic_cells_alone():
    """Equal SDs in every cell (efficiency 1 ≥ REFINE_EFFICIENCY): nothing to gain, the cells come back as
    they were (the same object); exact replicates (no start states) likewise."""
    _, sig, cells = _cells()
    assert cells.refine(torch.ones_like(sig)) is cells
    assert REFINE_EFFICIENCY < 1.0


def test_refine_makes_the_sigma_fit_on_logs_more_efficient():
    """Pendulum ×10, 10⁴ rollout transitions (the policy keeps them near θ = 0, where Σ₀₀ = s²θ² vanishes),
    seeds 0–3: the median posterior SD of Δ̂ where |Δ| > 20 % of its max, relative to |Δ|, is smaller with
    refinement than without on every seed (measured ratios with/without 0.87/0.88/0.90/0.83). The polynomial alone (``basis_residual="drop"``, Σ₀₀ is in its span): where the
    residual GP is kept its prior variance, not the cells' weighting, sets the SD at the rim. Deterministic
    given the seeds; with a refinement that does nothing the ratio is 1 and the assertion fails."""
    system = pendulum(10.0)
    grid = system.barrier.grid(60)
    true = system.oracle.delta(grid, system.barrier)
    big = true.abs() > 0.2 * true.abs().max()
    for seed in range(4):
        log = collect_rollouts(
            system,
            RolloutConfig(episodes=600, episode_horizon=2.0, exploration=1.0, seed=seed, transitions=10_000),
        )
        cells = sigma_cells(log, system, cells_per_dim=24)
        rel = {}
        for refine in (True, False):
            lr = fit_sigma(
                cells, system_spec=system.spec(), seed=0, refine=refine, basis_residual="drop"
            ).for_barrier(system.barrier)
            rel[refine] = float((lr.predict(grid).sd / true.abs())[big].median())
        assert rel[True] < 0.95 * rel[False], (seed, rel)


def test_max_cells_coarsens_the_grid_only_where_the_cells_would_exceed_it():
    """The exact GP costs O(C³), and a grid of 24 per axis in 4-D leaves ~10⁴ cells occupied: above ``max_cells``
    the grid is coarsened to the finest resolution that fits (recorded), below it the cells are exactly the
    uncapped ones. Fails if the cap is ignored, if it coarsens a grid that fits (the pinned 2-D logs would
    change), or if it overshoots to a coarser grid than needed."""

    from ddscbf_gp.errors import ConfigError

    g = torch.Generator().manual_seed(0)
    box4 = Box.symmetric((1.0,) * 4)
    x = torch.rand(20_000, 4, generator=g, dtype=torch.float64) * 2 - 1
    t = torch.ones(20_000, 1, dtype=torch.float64)
    capped = aggregate(x, t, domain=box4, cells_per_dim=24, entries=[(0, 0)], max_cells=600)
    assert capped.x.shape[0] <= 600 and capped.cells_per_dim < 24
    finer = aggregate(
        x, t, domain=box4, cells_per_dim=capped.cells_per_dim + 1, entries=[(0, 0)], max_cells=None
    )
    assert finer.x.shape[0] > 600  # the finest resolution that fits, not a coarser one
    assert capped.meta["cells_per_dim_requested"] == 24
    assert aggregate(x, t, domain=box4, cells_per_dim=24, entries=[(0, 0)], max_cells=None).x.shape[0] > 600
    x2, _, _ = _cells(M=5_000)
    a = aggregate(x2, x2[:, :1], domain=BOX, cells_per_dim=24, entries=[(0, 0)])  # 576 ≤ the default cap
    b = aggregate(x2, x2[:, :1], domain=BOX, cells_per_dim=24, entries=[(0, 0)], max_cells=None)
    assert a.cells_per_dim == 24 and torch.equal(a.x, b.x) and torch.equal(a.mean, b.mean)
    with pytest.raises(ConfigError, match="max_cells"):
        aggregate(x, t, domain=box4, cells_per_dim=24, entries=[(0, 0)], max_cells=0)
