"""The batched active-set enumeration solver (``qp = "enum"``) against PIQP and the exact m = 1 solver. Seeded, not statistical."""

from __future__ import annotations

import pytest
import torch

from ddscbf_gp.errors import ConfigError
from ddscbf_gp.qp import EnumSolver, make_solver, most_safe_input


def _instances(gen, B, m, p, shift):
    lo = -(0.5 + torch.rand(p, generator=gen, dtype=torch.float64))
    hi = 0.5 + torch.rand(p, generator=gen, dtype=torch.float64)
    u_nom = 2 * torch.randn(B, p, generator=gen, dtype=torch.float64)
    a = torch.randn(B, m, generator=gen, dtype=torch.float64) - shift
    c = torch.randn(B, m, p, generator=gen, dtype=torch.float64)
    return lo, hi, u_nom, a, c


@pytest.mark.parametrize("m", [1, 2, 3, 5, 6])
def test_enum_matches_piqp(m):
    """2 000 random instances per m (p = 2 and 3, identity and a full SPD R): enum and PIQP flag the same states
    infeasible (away from the feasibility boundary) and give the same u to 1e-7 where both solve. Catches a wrong
    projection sign or metric (R vs R⁻¹: u off by O(1) with the non-diagonal R), and a missing box row pair (then
    enum returns clipped, suboptimal inputs on box-active instances)."""
    gen = torch.Generator().manual_seed(300 + m)
    Rfull = torch.tensor([[2.0, 0.6], [0.6, 1.0]], dtype=torch.float64)
    for p, B, R in ((2, 700, None), (2, 600, Rfull), (3, 700, None)):
        lo, hi, u_nom, a, c = _instances(gen, B, m, p, shift=0.9 - 0.3 * m)
        en = make_solver("enum", R=R, lo=lo, hi=hi).solve(u_nom, a, c)
        pq = make_solver("piqp", R=R, lo=lo, hi=hi).solve(u_nom, a, c)
        u = most_safe_input(a, c, lo, hi)
        best = (a + (c @ u.unsqueeze(-1)).squeeze(-1)).amin(-1)
        clear = best.abs() > 1e-6
        assert torch.equal(en.fallback[clear], (best < 0)[clear])
        assert torch.equal(pq.fallback[clear], (best < 0)[clear])
        both = ~en.fallback & ~pq.fallback
        assert int(both.sum()) > B // 10 and int(en.fallback.sum()) > 10  # both regimes occur
        assert float((en.u[both] - pq.u[both]).abs().max()) <= 1e-7
        assert float(en.kkt_residual[both].max()) <= 1e-7
        assert ((en.u >= lo - 1e-12) & (en.u <= hi + 1e-12)).all()  # inside U, fallbacks included
        fb = en.fallback
        assert not torch.equal(en.u[fb], u_nom.clamp(lo, hi)[fb]) or not bool(fb.any())


def test_enum_matches_exact_single_constraint():
    """10 000 one-constraint instances (p = 2): enum equals the exact closed form to 1e-9 and flags the same states."""
    gen = torch.Generator().manual_seed(7)
    lo, hi, u_nom, a, c = _instances(gen, 10_000, 1, 2, shift=0.5)
    en = make_solver("enum", lo=lo, hi=hi).solve(u_nom, a, c)
    ex = make_solver("exact", lo=lo, hi=hi).solve(u_nom, a, c)
    assert torch.equal(en.fallback, ex.fallback)
    ok = ~ex.fallback
    assert float((en.u[ok] - ex.u[ok]).abs().max()) <= 1e-9


def test_enum_limits_are_errors():
    with pytest.raises(ConfigError, match="p <= 3"):
        EnumSolver(lo=[-1.0] * 4, hi=[1.0] * 4)
    s = EnumSolver(lo=[-1.0, -1.0], hi=[1.0, 1.0])
    z = torch.zeros(3, 13, dtype=torch.float64)
    with pytest.raises(ConfigError, match="k \\+ 2p <= 16"):
        s.solve(torch.zeros(3, 2, dtype=torch.float64), z, torch.zeros(3, 13, 2, dtype=torch.float64))
