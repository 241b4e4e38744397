"""Tests of ddscbf_gp.qp: three backends agree, KKT holds, the fallback is fail-closed, inputs are checked."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddscbf_gp.errors import ConfigError, InfeasibleQPError, ShapeError
from ddscbf_gp.qp import (
    CvxpySolver,
    ExactSolver,
    PiqpSolver,
    QPResult,
    QPSolver,
    QPStatus,
    kkt_residual,
    make_solver,
    most_safe_input,
)

CATEGORIES = ("inactive", "box", "active", "infeasible")
AGREE = 1e-7  # max |Δu| between backends
KKT = 1e-7


# --------------------------------------------------------------------------------------------------
# Random instances, one category at a time
# --------------------------------------------------------------------------------------------------


def _instances(rng: np.random.Generator, category: str, n: int, lo: np.ndarray, hi: np.ndarray, k: int = 1):
    """``n`` QPs of one category: ``u_nom (n, p)``, ``a (n, k)``, ``c (n, k, p)`` as float64 tensors.

    inactive: u_nom inside the box, every constraint satisfied with margin >= 0.1.
    box: u_nom outside the box in one component, constraints satisfied with margin at clip(u_nom).
    active: clip(u_nom) violates constraint 0 by a margin, which the box can still satisfy (k = 1 only).
    infeasible: constraint 0 is below -0.1 everywhere in the box.
    Gradients have entries ±U(0.2, 2); for p >= 2 one row in ten has a zero entry.
    """
    if category == "active":
        # Keep the instances where the box leaves room beyond clip(u_nom): no degenerate ones.
        kept = [_instances(rng, "active_raw", 2 * n, lo, hi, k) for _ in range(3)]
        u_nom, a, c = (torch.cat([part[i] for part in kept]) for i in range(3))
        at_u0 = (c[:, 0] * u_nom.clamp(torch.as_tensor(lo), torch.as_tensor(hi))).sum(-1)
        room = torch.maximum(c[:, 0] * torch.as_tensor(lo), c[:, 0] * torch.as_tensor(hi)).sum(-1) - at_u0
        ok = torch.nonzero(room > 0.1).flatten()[:n]
        assert ok.numel() == n
        return u_nom[ok], a[ok], c[ok]
    p = lo.size
    c = rng.choice([-1.0, 1.0], (n, k, p)) * rng.uniform(0.2, 2.0, (n, k, p))
    if p >= 2:
        zero = rng.random(n) < 0.1
        c[zero, :, rng.integers(0, p, zero.sum())] = 0.0
    u_nom = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (n, p))
    if category in ("box", "active_raw"):
        j = rng.integers(0, p, n)
        above = rng.random(n) < 0.5
        step = np.where(above, 1, -1) * rng.uniform(0.1, 1.0, n)
        u_nom[np.arange(n), j] = np.where(above, hi[j], lo[j]) + step
    u0 = np.clip(u_nom, lo, hi)
    at_u0 = np.einsum("nkp,np->nk", c, u0)
    best = np.maximum(c * lo, c * hi).sum(-1)  # max over the box of c·u, per constraint
    if category in ("inactive", "box"):
        a = -at_u0 + rng.uniform(0.1, 1.0, (n, k))
    elif category == "active_raw":
        assert k == 1
        a = -at_u0 - rng.uniform(0.1, 0.9, (n, k)) * (best - at_u0)
    else:
        a = -best + rng.uniform(0.1, 1.0, (n, k))
        a[:, 0] = -best[:, 0] - rng.uniform(0.1, 1.0, n)
    return tuple(torch.as_tensor(x, dtype=torch.float64) for x in (u_nom, a, c))


def _mixed(seed: int, n: int, p: int):
    """``n`` QPs (a multiple of 4) with the categories interleaved, the box, a diagonal R and the labels."""
    rng = np.random.default_rng(seed)
    lo, hi = -rng.uniform(0.5, 2.0, p), rng.uniform(0.5, 2.0, p)
    R = torch.diag(torch.as_tensor(rng.uniform(0.5, 2.0, p)))
    parts = [_instances(rng, cat, n // 4, lo, hi) for cat in CATEGORIES]
    u_nom, a, c = (torch.stack([part[i] for part in parts], 1).flatten(0, 1) for i in range(3))
    labels = np.tile(np.array(CATEGORIES), n // 4)
    return u_nom, a, c, R, lo, hi, labels


# (p, instances, of which cvxpy solves the first ...): cvxpy takes ~0.7 ms per solve.
SIZES = {1: (10_000, 1_000), 2: (2_000, 300), 3: (2_000, 300)}


@pytest.fixture(scope="module", params=sorted(SIZES), ids=lambda p: f"p={p}")
def solved(request):
    """The mixed instances for one p, solved by every backend."""
    p = request.param
    n, n_cvx = SIZES[p]
    u_nom, a, c, R, lo, hi, labels = _mixed(seed=100 + p, n=n, p=p)
    results = {
        name: make_solver(name, R=R, lo=lo, hi=hi).solve(
            *((u_nom, a, c) if name != "cvxpy" else (u_nom[:n_cvx], a[:n_cvx], c[:n_cvx]))
        )
        for name in ("exact", "piqp", "cvxpy")
    }
    return {"inputs": (u_nom, a, c), "labels": labels, "results": results, "n_cvx": n_cvx}


def test_every_category_is_present_and_classified(solved):
    res, labels = solved["results"]["exact"], solved["labels"]
    for cat in CATEGORIES:
        assert (labels == cat).sum() > 0
    mask = {cat: torch.as_tensor(labels == cat) for cat in CATEGORIES}
    assert res.solved[~mask["infeasible"]].all()
    assert (res.infeasible == mask["infeasible"]).all()
    assert not res.active[mask["inactive"]].any() and not res.box_active[mask["inactive"]].any()
    assert not res.active[mask["box"]].any() and res.box_active[mask["box"]].any(-1).all()
    assert res.active[mask["active"]].all()
    assert (res.lam[mask["active"]] > 0).all() and (res.lam[~mask["active"]] == 0).all()


@pytest.mark.parametrize("other", ["piqp", "cvxpy"])
def test_backends_agree_with_exact(solved, other):
    exact, res = solved["results"]["exact"], solved["results"][other]
    m = res.u.shape[0]
    assert (exact.u[:m] - res.u).abs().max() <= AGREE
    assert (exact.fallback[:m] == res.fallback).all()
    if other == "cvxpy":  # the cvxpy subset holds every category
        assert set(solved["labels"][:m]) == set(CATEGORIES)


@pytest.mark.parametrize("name", ["exact", "piqp", "cvxpy"])
def test_kkt_residual_of_solved_states(solved, name):
    res = solved["results"][name]
    assert res.solved.sum() > 0
    assert res.kkt_residual[res.solved].max() <= KKT
    assert res.kkt_residual[res.fallback].isnan().all()
    # The shared helper on the stored problem gives the same numbers.
    b = res.batch
    direct = kkt_residual(res.u, b.u_nom, b.a, b.c, b.lo, b.hi, b.R, res.lam)
    assert torch.equal(direct[res.solved], res.kkt_residual[res.solved])


@pytest.mark.parametrize("name", ["exact", "piqp", "cvxpy"])
def test_fallback_is_most_safe_input_never_u_nom(solved, name):
    res = solved["results"][name]
    u_nom, a, c = (t[: res.u.shape[0]] for t in solved["inputs"])
    fb = res.fallback
    assert fb.sum() > 0
    lo, hi = res.batch.lo, res.batch.hi
    assert torch.equal(res.u[fb], most_safe_input(a[fb], c[fb], lo, hi))
    assert ((res.u[fb] - u_nom[fb]).abs().amax(-1) > 0).all()
    assert (res.lam[fb] == 0).all()


# --------------------------------------------------------------------------------------------------
# Single instances
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["exact", "piqp", "cvxpy"])
def test_infeasible_instance(name):
    solver = make_solver(name, lo=[-1.0, -1.0], hi=[1.0, 1.0])
    u_nom = torch.tensor([[0.3, -0.2]])
    res = solver.solve(u_nom, torch.tensor([[-5.0]]), torch.tensor([[[1.0, -2.0]]]))  # needs u1 - 2 u2 >= 5
    assert res.statuses() == [QPStatus.INFEASIBLE]
    assert res.fallback.tolist() == [True] and res.solved.tolist() == [False]
    assert torch.equal(res.u, torch.tensor([[1.0, -1.0]]))  # the vertex maximising u1 - 2 u2
    assert not torch.equal(res.u, u_nom)
    with pytest.raises(InfeasibleQPError, match="1 of 1 QPs not solved"):
        res.require_solved()


@pytest.mark.parametrize("name", ["piqp", "cvxpy"])
def test_jointly_infeasible_constraints(name):
    """Each constraint alone is feasible, together not: PIQP 0.6.4 ends at MAX_ITER (FAILED); fallback either way."""
    solver = make_solver(name, lo=[-1.0, -1.0], hi=[1.0, 1.0])
    u_nom, a = torch.tensor([[0.3, 0.0]]), torch.tensor([[-1.5, 0.5]])
    c = torch.tensor([[[1.0, 1.0], [-1.0, -1.0]]])  # 1.5 <= u1 + u2 <= 0.5
    res = solver.solve(u_nom, a, c)
    assert res.statuses()[0] in (QPStatus.INFEASIBLE, QPStatus.FAILED) and res.fallback.all()
    assert abs(res.u.sum().item() - 1.0) < 1e-9  # most safe: u1 + u2 = 1, both constraints at -0.5
    assert not torch.equal(res.u, u_nom)


def test_piqp_failure_falls_back():
    """A PIQP status other than SOLVED/PRIMAL_INFEASIBLE (here MAX_ITER) is FAILED and falls back."""
    solver = PiqpSolver(lo=[-1.0], hi=[1.0])
    solver.workspace(1).solver.settings.max_iter = 1
    u_nom = torch.tensor([[0.2]])
    res = solver.solve(u_nom, torch.tensor([[0.5]]), torch.tensor([[[-1.0]]]))  # u <= 0.5: feasible
    assert res.statuses() == [QPStatus.FAILED]
    assert res.fallback.all() and torch.equal(res.u, torch.tensor([[-1.0]]))
    assert res.to_dict()["failed"] == 1


def test_exact_scalar_path_matches_vector_path():
    """For p = 1 the short formula and the breakpoint algorithm agree."""
    u_nom, a, c, R, lo, hi, _ = _mixed(seed=7, n=2_000, p=1)
    lo_t, hi_t, d = torch.as_tensor(lo), torch.as_tensor(hi), R.diagonal()
    ok = ~ExactSolver(R=R, lo=lo, hi=hi).spec.batch(u_nom, a, c).box_infeasible()
    u1, lam1 = ExactSolver._solve_scalar(a[:, 0], c[:, 0, 0], u_nom[:, 0], d, lo_t, hi_t)
    u2, lam2 = ExactSolver._solve_vector(a[:, 0], c[:, 0], u_nom, d, lo_t, hi_t)
    assert (u1[ok] - u2[ok, 0]).abs().max() <= 1e-12
    assert (lam1[ok] - lam2[ok, 0]).abs().max() <= 1e-10


def test_zero_gradient():
    solver = ExactSolver(lo=[-1.0, 0.5], hi=[1.0, 2.0])
    u_nom = torch.tensor([[3.0, 0.0], [0.1, 1.0]])
    res = solver.solve(u_nom, torch.tensor([[0.0], [-1.0]]), torch.zeros(2, 1, 2))
    assert res.statuses() == [QPStatus.SOLVED, QPStatus.INFEASIBLE]
    assert torch.equal(res.u, torch.tensor([[1.0, 0.5], [0.0, 0.5]]))  # projection; fallback clip(0)


def test_most_safe_input():
    lo, hi = [-1.0, 0.5, -2.0], [1.0, 2.0, -1.0]
    c = torch.tensor([[[2.0, -1.0, 0.0]]])
    assert torch.equal(most_safe_input(torch.zeros(1, 1), c, lo, hi), torch.tensor([[1.0, 0.5, -1.0]]))
    # k = 2, contradictory: u1 >= 1.5 and u1 <= 0.5 → best worst-case value at u1 = 1 (both constraints = -0.5).
    a = torch.tensor([[-1.5, 0.5]])
    c2 = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])
    u = most_safe_input(a, c2, [-2.0, -1.0], [2.0, 1.0])
    assert abs(u[0, 0].item() - 1.0) < 1e-9
    with pytest.raises(ShapeError, match="c: got shape"):
        most_safe_input(a, c2[:, :1], [-2.0, -1.0], [2.0, 1.0])


def test_float32_follows_inputs():
    u_nom = torch.tensor([[0.3], [2.0]], dtype=torch.float32)
    a = torch.tensor([[-0.5], [1.0]], dtype=torch.float32)
    c = torch.tensor([[[1.0]], [[1.0]]], dtype=torch.float32)
    for name in ("exact", "piqp"):
        res = make_solver(name, lo=[-1.0], hi=[1.0]).solve(u_nom, a, c)
        assert res.u.dtype == torch.float32 and res.lam.dtype == torch.float32
        assert torch.allclose(res.u, torch.tensor([[0.5], [1.0]]))
        assert res.active.tolist() == [[True], [False]] and res.box_active.tolist() == [[False], [True]]


def test_result_summary():
    res = make_solver("exact", lo=[-1.0], hi=[1.0]).solve(
        torch.tensor([[0.0], [0.0], [5.0]]), torch.tensor([[-0.5], [-5.0], [1.0]]), torch.ones(3, 1, 1)
    )
    assert isinstance(res, QPResult)
    summary = res.to_dict()
    json.dumps(summary)
    assert summary == {
        "backend": "exact",
        "count": 3,
        "solved": 2,
        "infeasible": 1,
        "failed": 0,
        "fallback": 1,
        "constraint_active": 1,
        "box_active": 1,
        "max_kkt_residual": 0.0,
    }
    assert res.code.dtype == torch.int8
    assert [s.code for s in res.statuses()] == res.code.tolist()


def test_empty_batch():
    res = make_solver("piqp", lo=[-1.0], hi=[1.0]).solve(
        torch.zeros(0, 1), torch.zeros(0, 1), torch.zeros(0, 1, 1)
    )
    assert res.u.shape == (0, 1) and res.to_dict()["count"] == 0


# --------------------------------------------------------------------------------------------------
# Several constraints
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("p", [2, 3])
def test_two_constraints_piqp_matches_cvxpy(p):
    rng = np.random.default_rng(200 + p)
    lo, hi = -rng.uniform(0.5, 2.0, p), rng.uniform(0.5, 2.0, p)
    A = rng.normal(size=(p, p))
    R = torch.as_tensor(A @ A.T + p * np.eye(p))  # a general (non-diagonal) SPD weight
    n = 100
    feasible = _instances(rng, "inactive", n, lo, hi, k=2)
    # Pull u_nom well outside so both constraints and the box interact; shift a so that some bind.
    u_nom = feasible[0] * 3.0
    a = feasible[1] - torch.as_tensor(rng.uniform(0.0, 1.5, (n, 2)))
    infeasible = _instances(rng, "infeasible", n // 4, lo, hi, k=2)
    u_nom, a, c = (
        torch.cat([u_nom, infeasible[0]]),
        torch.cat([a, infeasible[1]]),
        torch.cat([feasible[2], infeasible[2]]),
    )
    res_p = PiqpSolver(R=R, lo=lo, hi=hi).solve(u_nom, a, c)
    res_c = CvxpySolver(R=R, lo=lo, hi=hi).solve(u_nom, a, c)
    assert (res_p.u - res_c.u).abs().max() <= AGREE
    assert torch.equal(res_p.fallback, res_c.fallback)
    assert res_p.fallback[n:].all() and res_p.solved.sum() > 0.5 * n
    assert (res_p.active.all(-1) & res_p.solved).any()  # some states with both constraints binding
    for res in (res_p, res_c):
        assert res.kkt_residual[res.solved].max() <= KKT


def test_exact_rejects_several_constraints_and_general_R():
    with pytest.raises(ConfigError, match="piqp"):
        ExactSolver(lo=[-1.0], hi=[1.0]).solve(torch.zeros(1, 1), torch.ones(1, 2), torch.ones(1, 2, 1))
    with pytest.raises(ConfigError, match=r"R: the exact backend needs a diagonal R.*piqp"):
        make_solver("exact", R=[[2.0, 0.5], [0.5, 1.0]], lo=[-1.0, -1.0], hi=[1.0, 1.0])


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "pattern"),
    [
        ({"R": [[1.0, 0.0], [0.0, -1.0]]}, ConfigError, r"R: not positive definite.*torch\.eye\(2\)"),
        ({"R": [[1.0, 0.3], [0.0, 1.0]]}, ConfigError, r"R: not symmetric"),
        ({"R": [[1.0]]}, ShapeError, r"R: got shape \(1, 1\), expected \(p, p\) = \(2, 2\)"),
        ({"lo": [-1.0, 1.0], "hi": [1.0, 1.0]}, ConfigError, r"lo, hi: need lo < hi.*component 1"),
        ({"lo": [-1.0, -np.inf]}, ConfigError, r"lo, hi: the input box must be finite"),
        ({"hi": [1.0]}, ShapeError, r"hi: got shape \(1,\), expected \(p,\) = \(2,\)"),
        ({"tol": -1.0}, ConfigError, r"tol: got -1.0"),
    ],
)
@pytest.mark.parametrize("name", ["exact", "piqp", "cvxpy"])
def test_bad_configuration(name, kwargs, error, pattern):
    config = {"lo": [-1.0, -1.0], "hi": [1.0, 1.0], **kwargs}
    with pytest.raises(error, match=pattern):
        make_solver(name, **config)


def test_unknown_backend():
    with pytest.raises(ConfigError, match=r"name: unknown QP backend 'osqp'"):
        make_solver("osqp", lo=[-1.0], hi=[1.0])


@pytest.mark.parametrize("name", ["exact", "piqp", "cvxpy"])
def test_bad_batch(name):
    solver = make_solver(name, lo=[-1.0, -1.0], hi=[1.0, 1.0])
    u_nom, a, c = torch.zeros(4, 2), torch.ones(4, 1), torch.ones(4, 1, 2)
    with pytest.raises(ShapeError, match=r"u_nom: got shape \(4,\), expected \(B, p\) = \(B, 2\)"):
        solver.solve(u_nom[:, 0], a, c)
    with pytest.raises(ShapeError, match=r"u_nom: got shape \(4, 1, 2\)"):
        solver.solve(u_nom.unsqueeze(1), a, c)
    with pytest.raises(ShapeError, match=r"a: got shape \(4,\), expected \(B, k\) = \(4, k\)"):
        solver.solve(u_nom, a[:, 0], c)
    with pytest.raises(ShapeError, match=r"c: got shape \(4, 2\), expected \(B, k, p\) = \(4, 1, 2\)"):
        solver.solve(u_nom, a, c[:, 0])
    bad = a.clone()
    bad[2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"^a: 1 non-finite"):
        solver.solve(u_nom, bad, c)


def test_piqp_update_shapes_checked_before_update():
    """PIQP ignores a wrong-dimension update; the workspace refuses it before calling update()."""
    workspace = PiqpSolver(lo=[-1.0, -1.0], hi=[1.0, 1.0]).workspace(1)

    class Recorder:
        calls = 0

        def update(self, **kwargs):
            Recorder.calls += 1

    workspace.solver = Recorder()
    q, G, h = np.zeros((3, 2)), np.zeros((3, 1, 2)), np.zeros((3, 1))
    for bad, pattern in [
        ((np.zeros((3, 3)), G, h), r"q: got shape \(3, 3\), expected \(3, 2\)"),
        ((q, np.zeros((3, 2, 2)), h), r"G: got shape \(3, 2, 2\), expected \(3, 1, 2\)"),
        ((q, G, np.zeros(3)), r"h: got shape \(3,\), expected \(3, 1\)"),
        ((np.zeros(2), G, h), r"q: got shape \(2,\), expected \(B, 2\)"),
    ]:
        with pytest.raises(ShapeError, match=pattern):
            workspace.solve_all(*bad)
    assert Recorder.calls == 0


def test_solvers_satisfy_protocol():
    for name in ("exact", "piqp", "cvxpy"):
        assert isinstance(make_solver(name, lo=[-1.0], hi=[1.0]), QPSolver)
