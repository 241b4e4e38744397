"""Contracts every built-in system and every learner keeps (DESIGN.md §2 shapes): batched shapes of f, g, h,
∇h, ∇²h and of the oracle's b and Δ; analytic barrier derivatives equal autograd's; learners fit, predict
with the documented shapes and survive a save/load round trip bit for bit."""

from __future__ import annotations

import pytest
import torch

from ddscbf_gp.learners import GPModel, Learner, MLPModel, SparseGPModel, fit_gp, fit_mlp, load_model
from ddscbf_gp.sde import make_generator
from ddscbf_gp.systems import BUILTIN, load_system

B = 7


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_system_shapes(name):
    s = load_system(name)
    n, p, d = s.n, s.p, s.d
    x = s.barrier.sample(B, make_generator(0))
    assert x.shape == (B, n) and x.dtype == torch.float64
    assert s.dynamics.f(x).shape == (B, n)
    assert s.dynamics.g(x).shape == (B, n, p)
    assert s.dynamics.drift(x, torch.zeros(B, p, dtype=torch.float64)).shape == (B, n)
    assert s.barrier.value(x).shape == (B,)
    assert s.barrier.gradient(x).shape == (B, n)
    assert s.barrier.hessian(x).shape == (B, n, n)
    assert s.oracle is not None
    assert s.oracle.b(x).shape == (B, n, d)
    assert s.oracle.delta(x, s.barrier).shape == (B,)
    if s.nominal is not None:
        assert s.nominal(x).shape == (B, p)


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_system_analytic_derivatives_match_autograd(name):
    s = load_system(name)
    x = s.barrier.sample(32, make_generator(1))
    auto = s.barrier.autograd(x)
    assert torch.allclose(auto.value, s.barrier.value(x), atol=1e-12, rtol=0)
    assert torch.allclose(auto.grad, s.barrier.gradient(x), atol=1e-10, rtol=1e-10)
    assert torch.allclose(auto.hess, s.barrier.hessian(x), atol=1e-10, rtol=1e-10)


@pytest.fixture(scope="module")
def data():
    gen = torch.Generator().manual_seed(3)
    X = torch.rand(40, 2, generator=gen, dtype=torch.float64) * 2 - 1
    y = torch.sin(2 * X[:, 0]) + 0.5 * X[:, 1] ** 2
    se = torch.full((40,), 0.05, dtype=torch.float64)
    return X, y + se * torch.randn(40, generator=gen, dtype=torch.float64), se


LEARNERS = {
    "gp": lambda X, y, se: fit_gp(X, y, se, restarts=1, seed=0),
    "sparse_gp": lambda X, y, se: fit_gp(X, y, se, sparse=True, inducing=10, iters=20, restarts=1, seed=0),
    "mlp": lambda X, y, se: fit_mlp(X, y, se=se, hidden=(8,), epochs=5, seed=0),
}
TYPES = {"gp": GPModel, "sparse_gp": SparseGPModel, "mlp": MLPModel}


@pytest.mark.parametrize("kind", sorted(LEARNERS))
def test_learner_fit_predict_save_load(kind, data, tmp_path):
    X, y, se = data
    model = LEARNERS[kind](X, y, se)
    assert isinstance(model, TYPES[kind]) and isinstance(model, Learner)
    assert (model.n, model.N) == (2, 40)
    q = torch.rand(B, 2, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    pred = model.predict(q)
    assert pred.mean.shape == (B,)
    assert (pred.sd is None) == (kind == "mlp")
    if pred.sd is not None:
        assert pred.sd.shape == (B,) and bool((pred.sd >= 0).all())
    qq = q.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model.mean(qq).sum(), qq)
    assert g.shape == (B, 2)
    path = tmp_path / f"{kind}.pt"
    model.save(path)
    back = load_model(path, data_hash=model.data_hash)
    assert type(back) is type(model)
    again = back.predict(q)
    assert torch.equal(again.mean, pred.mean)
    assert (again.sd is None and pred.sd is None) or torch.equal(again.sd, pred.sd)
    assert isinstance(model.summary(), dict)
