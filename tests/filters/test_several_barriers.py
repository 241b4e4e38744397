"""The m-constraint filter QP: PIQP against the exact closed form (m = 1) and cvxpy (m = 2, 3, 5), fail-closed
fallbacks, and the elastic (slack) mode. All instances are seeded; no test is statistical."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ddscbf_gp.qp import ElasticPiqpSolver, make_solver, most_safe_input


def _instances(gen: torch.Generator, B: int, m: int, p: int, *, shift: float = 0.0):
    """Random problems: box [lo, hi] around 0, u_nom partly outside the box, a ~ N(shift, 1), c ~ N(0, 1)."""
    lo = -0.2 - torch.rand(p, generator=gen, dtype=torch.float64)
    hi = 0.2 + torch.rand(p, generator=gen, dtype=torch.float64)
    u_nom = 1.5 * torch.randn(B, p, generator=gen, dtype=torch.float64)
    a = shift + torch.randn(B, m, generator=gen, dtype=torch.float64)
    c = torch.randn(B, m, p, generator=gen, dtype=torch.float64)
    return lo, hi, u_nom, a, c


def _maxmin(a, c, lo, hi):
    """The max-min value max_{u ∈ U} min_j a_j + c_jᵀu (via the LP of most_safe_input) and its maximiser."""
    u = most_safe_input(a, c, lo, hi)
    return (a + (c @ u.unsqueeze(-1)).squeeze(-1)).amin(-1), u


@pytest.mark.parametrize("p", [1, 2, 3])
def test_piqp_matches_exact_single_constraint(p):
    """10 000 random one-constraint instances per p: PIQP and the exact closed form give the same u to 1e-7
    and flag the same states infeasible. Catches a wrong sign in the solver form (G = −c, h = a), a wrong
    linear term (−R u_nom) or a mis-ordered breakpoint in the exact solver (each moves u by O(1))."""
    gen = torch.Generator().manual_seed(100 + p)
    lo, hi, u_nom, a, c = _instances(gen, 10_000, 1, p, shift=0.5)
    ex = make_solver("exact", lo=lo, hi=hi).solve(u_nom, a, c)
    pq = make_solver("piqp", lo=lo, hi=hi).solve(u_nom, a, c)
    assert torch.equal(ex.fallback, pq.fallback)
    solved = ~ex.fallback
    assert int(solved.sum()) > 5000 and int((~solved).sum()) > 50  # both regimes occur
    assert float((ex.u[solved] - pq.u[solved]).abs().max()) <= 1e-7


@pytest.mark.parametrize("m", [2, 3, 5])
def test_piqp_matches_cvxpy_several_constraints(m):
    """~2 000 random instances per m (3 × 700 with p ∈ {2, 3}): PIQP and the cvxpy reference agree to 1e-6 on
    every instance both solve, and flag the same infeasible ones (away from the feasibility boundary).
    Catches PIQP reading stale data after a wrong-dimension update (it keeps the previous answer) and
    multiplier/row mix-ups between constraints."""
    gen = torch.Generator().manual_seed(200 + m)
    for p, B in ((2, 700), (3, 700), (2, 600)):
        lo, hi, u_nom, a, c = _instances(gen, B, m, p, shift=1.0)
        pq = make_solver("piqp", lo=lo, hi=hi).solve(u_nom, a, c)
        cv = make_solver("cvxpy", lo=lo, hi=hi).solve(u_nom, a, c)
        best, _ = _maxmin(a, c, lo, hi)
        clear = best.abs() > 1e-6  # instances not on the feasibility boundary
        assert torch.equal(pq.fallback[clear], (best < 0)[clear])
        assert torch.equal(cv.fallback[clear], (best < 0)[clear])
        both = ~pq.fallback & ~cv.fallback
        assert int(both.sum()) > B // 3
        assert float((pq.u[both] - cv.u[both]).abs().max()) <= 1e-6


@pytest.mark.parametrize("m", [1, 2, 5])
def test_infeasible_instances_fail_closed(m):
    """Every infeasible instance (max-min value < 0) is flagged, gets an input inside U that attains the
    max-min value (the most-safe input, to 1e-7), and never u_nom where u_nom is worse. Catches a solver
    that returns u_nom or an unclipped iterate on failure."""
    gen = torch.Generator().manual_seed(300 + m)
    lo, hi, u_nom, a, c = _instances(gen, 3000, m, 2, shift=-1.0)
    u_nom = u_nom.clamp(lo, hi)  # inside the box: returning it would be a silent fail-open
    best, _ = _maxmin(a, c, lo, hi)
    infeasible = best < -1e-9
    assert int(infeasible.sum()) > 200
    res = make_solver("piqp", lo=lo, hi=hi).solve(u_nom, a, c)
    assert bool(res.fallback[infeasible].all())
    u = res.u[infeasible]
    assert bool(((u >= lo - 1e-12) & (u <= hi + 1e-12)).all())
    worst = (a + (c @ res.u.unsqueeze(-1)).squeeze(-1)).amin(-1)[infeasible]
    assert float((worst - best[infeasible]).abs().max()) <= 1e-7
    nom_worst = (a + (c @ u_nom.unsqueeze(-1)).squeeze(-1)).amin(-1)[infeasible]
    worse = nom_worst < best[infeasible] - 1e-6
    assert int(worse.sum()) > 100
    assert bool(((u[worse] - u_nom[infeasible][worse]).abs().amax(-1) > 1e-9).all())


def test_elastic_mode_matches_hard_qp_when_feasible_and_reports_slack():
    """Elastic mode: zero slack and the hard QP's u (to 1e-6) on feasible instances; on infeasible ones a
    positive slack, u inside U, and a + c u + s ≥ 0. Catches a penalty too small to be exact (slack > 0
    on feasible instances) and a slack sign error (constraint violated by more than the slack)."""
    gen = torch.Generator().manual_seed(400)
    lo, hi, u_nom, a, c = _instances(gen, 1500, 3, 2, shift=0.3)
    hard = make_solver("piqp", lo=lo, hi=hi).solve(u_nom, a, c)
    u, s, fb = ElasticPiqpSolver(lo=lo, hi=hi).solve(u_nom, a, c)
    assert not bool(fb.any())
    feas = ~hard.fallback
    assert int(feas.sum()) > 300 and int((~feas).sum()) > 100
    assert float(s[feas].max()) <= 1e-6
    assert float((u[feas] - hard.u[feas]).abs().max()) <= 1e-6
    assert bool((s[~feas].amax(-1) > 1e-6).all())
    assert bool(((u >= lo - 1e-12) & (u <= hi + 1e-12)).all())
    vals = a + (c @ u.unsqueeze(-1)).squeeze(-1) + s
    assert float(vals.min()) >= -1e-7


def test_elastic_rejects_bad_weight():
    with pytest.raises(Exception, match="linear_weight"):
        ElasticPiqpSolver(lo=[-1.0], hi=[1.0], linear_weight=float("nan"))


def test_instances_are_reproducible():
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert all(
        np.array_equal(x.numpy(), y.numpy())
        for x, y in zip(_instances(g1, 5, 2, 2), _instances(g2, 5, 2, 2), strict=True)
    )
