"""Several barriers: factories, make_system(barriers=...), the degree check, the relative-degree-2 filter."""

from __future__ import annotations

import warnings

import pytest
import torch

from ddscbf_gp import Box, make_system
from ddscbf_gp.barriers import Barrier, ball, box_limits, ellipsoid, first_violated, half_space
from ddscbf_gp.errors import ConfigError, ShapeError
from ddscbf_gp.filters import (
    FilterConfig,
    SafetyFilter,
    cbf_terms,
    degree_warning,
    make_filter,
    oracle_terms,
)
from ddscbf_gp.montecarlo import nominal_policy, rollout
from ddscbf_gp.systems import load_system
from ddscbf_gp.systems.obstacles import obstacles, start_states

DOM = Box(low=(-2.0, -2.0, -1.5, -1.5), high=(3.0, 2.0, 1.5, 1.5))


def _specs():
    Q = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    return [
        half_space([1.0, -2.0], 0.5, n=4, coords=[0, 3], name="hs"),
        ellipsoid([0.2, -0.1], Q, n=4, coords=[1, 2], name="ell_out"),
        ellipsoid([0.2, -0.1], Q, n=4, coords=[0, 1], name="ell_in", inside=True),
        ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc"),
        *box_limits([-1.0], [1.0], n=4, coords=[2], name="box"),
        *box_limits([-1.0, -0.5], [1.0, 0.8], n=4, coords=[2, 3], name="qbox", quadratic=True),
        *box_limits([-1.0, -0.5], [1.0, 0.8], n=4, coords=[2, 3], name="ebox", sharpness=3.0),
    ]


def test_factories_analytic_derivatives_match_autograd():
    """Analytic ∇h and ∇²h of every factory equal autograd's at 200 random states (to 1e-12). Catches a
    dropped factor 2, a sign flip of the keep-in form, or derivatives written into the wrong coordinates."""
    x = DOM.uniform(200, torch.Generator().manual_seed(0))
    for spec in _specs():
        ev = Barrier(spec.h, domain=DOM, name=spec.name).autograd(x)
        assert torch.allclose(spec.analytic_grad(x), ev.grad, atol=1e-12), spec.name
        assert torch.allclose(spec.hessian(x), ev.hess, atol=1e-12), spec.name


def test_factory_values_and_signs():
    x = torch.tensor([[1.0, 0.5, 0.0, 0.0], [3.0, 0.5, 2.0, 0.0]], dtype=torch.float64)
    disc = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="d")
    assert torch.allclose(disc.h(x), torch.tensor([-0.49, 4 - 0.49], dtype=torch.float64))
    keep_in = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="d", inside=True)
    assert torch.allclose(keep_in.h(x), -disc.h(x))
    lo, hi = box_limits([-1.0], [1.0], n=4, coords=[2], name="b")
    assert (lo.name, hi.name) == ("b.2.lo", "b.2.hi")
    assert torch.allclose(lo.h(x), torch.tensor([1.0, 3.0], dtype=torch.float64))
    assert torch.allclose(hi.h(x), torch.tensor([1.0, -1.0], dtype=torch.float64))


def test_factory_errors_name_the_parameter():
    with pytest.raises(ShapeError, match="center"):
        ball([0.0], 1.0, n=4, coords=[0, 1], name="d")
    with pytest.raises(ConfigError, match="radius"):
        ball([0.0, 0.0], -1.0, n=4, coords=[0, 1], name="d")
    with pytest.raises(ConfigError, match="coords"):
        ball([0.0, 0.0], 1.0, n=4, coords=[0, 7], name="d")
    with pytest.raises(ConfigError, match="positive definite"):
        ellipsoid([0.0, 0.0], [[1.0, 0.0], [0.0, -1.0]], n=4, coords=[0, 1], name="e")
    with pytest.raises(ConfigError, match="degree"):
        Barrier(h=lambda x: x[:, 0], name="h", degree=3)
    with pytest.raises(ConfigError, match="alpha1"):
        Barrier(h=lambda x: x[:, 0], name="h", degree=2, alpha1=0.0)
    with pytest.raises(ConfigError, match="low < high"):
        box_limits([1.0], [0.0], n=4, coords=[2], name="b")


def _di(barriers=None, h=None, **kw):
    f = lambda x: torch.cat([x[:, 2:], torch.zeros_like(x[:, 2:])], -1)  # noqa: E731

    def g(x):
        eye = torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)
        return torch.cat([torch.zeros(x.shape[0], 2, 2, dtype=x.dtype), eye], 1)

    b = lambda x: 0.1 * torch.eye(4, dtype=x.dtype).expand(x.shape[0], 4, 4)  # noqa: E731
    return make_system(
        name="di",
        f=f,
        g=g,
        b=b,
        h=h,
        barriers=barriers,
        domain=DOM,
        inputs=Box(low=(-1.0, -1.0), high=(1.0, 1.0)),
        **kw,
    )


def test_make_system_with_barriers_composite_safe_set():
    """C is the intersection: the composite h is min_j h_j, and first_violated names the most violated barrier."""
    specs = [
        ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc", degree=2),
        *box_limits([-1.0], [1.0], n=4, coords=[2], name="vx"),
    ]
    sysm = _di(barriers=specs)
    # the system holds its barriers bound to its state box X (same h, degree and gains)
    assert [(b.h, b.name, b.degree) for b in sysm.barriers] == [(s.h, s.name, s.degree) for s in specs]
    assert all(b.domain is DOM for b in sysm.barriers)
    x = DOM.uniform(500, torch.Generator().manual_seed(1))
    vals = torch.stack([s.h(x) for s in specs], -1)
    assert torch.equal(sysm.barrier.value(x), vals.amin(-1))
    fv = first_violated(specs, x)
    assert torch.equal(fv >= 0, (vals <= 0).any(-1))
    assert torch.equal(fv[fv >= 0], vals.argmin(-1)[fv >= 0])
    assert _di(h=lambda x: 1 - x[:, 0] ** 2).barriers == ()


def test_make_system_barrier_errors():
    spec = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc")
    with pytest.raises(ConfigError, match="either h"):
        _di(barriers=[spec], h=lambda x: x[:, 0])
    with pytest.raises(ConfigError, match="repeat"):
        _di(barriers=[spec, spec])
    with pytest.raises(ShapeError, match="barrier bad h"):
        _di(barriers=[Barrier(h=lambda x: x[:, :2], name="bad")])
    with pytest.raises(ConfigError, match="barriers\\[0\\]"):
        _di(barriers=[lambda x: x[:, 0]])


def test_degree_warning_flags_position_barrier_declared_degree_one():
    """A disc on the positions of a double integrator has L_g h ≡ 0: declared degree 1 it warns, degree 2 it
    does not, and a velocity limit (L_g h ≠ 0) never does."""
    disc1 = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc")
    disc2 = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc", degree=2)
    vx = box_limits([-1.0], [1.0], n=4, coords=[2], name="vx", quadratic=True)
    sysm = _di(barriers=[disc1, *vx])
    with pytest.warns(UserWarning, match="disc.*degree=2"):
        msgs = degree_warning(sysm, sysm.barriers, points=300)
    assert len(msgs) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert degree_warning(_di(barriers=[disc2, *vx]), [disc2, *vx], points=300) == []


def test_oracle_psi_term_matches_full_hessian():
    """The oracle's ½Σ_k b_kᵀ∇²ψ b_k (Hessian-vector products) equals ½tr(bbᵀ∇²ψ) from ψ's full autograd
    Hessian, on the obstacles system (ψ contains the true Δ_h, so ∇²ψ involves third derivatives of b's
    state dependence). Catches a missing column, a missing ½ or HVPs taken along the wrong vectors."""
    sysm = obstacles(noise_scale=2.0)
    spec = sysm.barriers[0]
    filt = SafetyFilter(
        sysm,
        sysm.nominal,
        [oracle_terms(sysm, spec)],
        FilterConfig(qp="piqp"),
        name="scbf",
        barriers=[spec],
        check_degree=False,
    )
    psi = filt.psi(spec, filt.terms[0])
    x = sysm.barrier.sample(64, torch.Generator().manual_seed(3))
    got, _ = filt.terms[0].second(x, psi)
    H = Barrier(psi, domain=sysm.dynamics.domain, name="psi").autograd(x).hess
    b = sysm.oracle.b(x)
    want = 0.5 * torch.einsum("bnd,bnm,bmd->b", b, H, b)
    assert torch.allclose(got, want, rtol=1e-10, atol=1e-14)
    assert float(want.abs().max()) > 0


@pytest.mark.parametrize("method", ["cbf", "scbf"])
def test_degree_two_filter_keeps_discs_noise_free(method):
    """Noise-free (b = 0), the relative-degree-2 filter keeps both discs (and the speed limits) on every one of
    40 trajectories from the start region for 8 s, while the unfiltered nominal controller hits a disc on a
    large share of them (so the test can fail: a degree-1 treatment of the discs, L_g h ≡ 0, cannot stop them)."""
    sysm = obstacles(noise_scale=1.0)
    x0 = start_states(40, torch.Generator().manual_seed(5))
    free = rollout(sysm, nominal_policy(sysm), x0, dt=0.01, horizon=8.0, seed=0, noise=False)
    assert (~free.safe).mean() > 0.3
    filt = make_filter(method, sysm, sysm.nominal, FilterConfig(qp="piqp"))
    res = rollout(sysm, filt, x0, dt=0.01, horizon=8.0, seed=0, noise=False)
    assert bool(res.safe.all())
    assert float(res.min_h.min()) > 0
    assert filt.stats["fallback"] == 0


def test_per_constraint_fallback_counts():
    """Two contradicting velocity limits (v_x ≤ −0.5 and v_x ≥ 0.5): every step falls back, and only the
    constraint still violated at the most-safe input is counted."""
    lo = half_space([1.0], -0.5, n=4, coords=[2], name="vmax")  # −0.5 − v_x ≥ 0
    hi = half_space([-1.0], -0.5, n=4, coords=[2], name="vmin")  # v_x − 0.5 ≥ 0
    far = half_space([1.0], 100.0, n=4, coords=[3], name="far")
    sysm = _di(barriers=[far], nominal=lambda x: torch.zeros(x.shape[0], 2, dtype=x.dtype))
    filt = SafetyFilter(
        sysm,
        sysm.nominal,
        [cbf_terms(s) for s in (lo, hi, far)],
        FilterConfig(qp="piqp", alpha=1.0),
        name="cbf",
        barriers=[lo, hi, far],
    )
    x = torch.zeros(7, 4, dtype=torch.float64)
    act = filt(x)
    assert bool(act.fallback.all())
    st = filt.stats_dict()
    assert st["steps"] == 7 and st["fallback"] == 7
    assert st["fallback_by_constraint"]["far"] == 0
    assert st["fallback_by_constraint"]["vmax"] + st["fallback_by_constraint"]["vmin"] >= 7


def test_obstacles_experiment_summary_reports_per_barrier_outcomes():
    """The pinned TOML loads; a short CBF/SCBF run of it reports, per method, which barrier was hit first
    (the counts add up to the unsafe trajectories) and the per-constraint filter diagnostics."""
    from ddscbf_gp.experiments import PINNED, load_experiment, run_experiment

    exp = load_experiment("obstacles").with_overrides(
        trajectories=12, horizon=3.0, methods=("cbf", "scbf"), noise_scale=4.0
    )
    assert "obstacles" not in PINNED  # the report builds it as its own stage (reports/stages/obstacles.py)
    s = run_experiment(exp).summary()
    names = [b["name"] for b in s["barriers"]]
    assert names == ["disc1", "disc2", "speed.2.lo", "speed.2.hi", "speed.3.lo", "speed.3.hi"]
    for m in ("cbf", "scbf"):
        rec = s["methods"][m]
        unsafe = round((1 - rec["safe_rate"]) * 12)
        assert sum(rec["first_violated"].values()) == unsafe
        assert set(rec["filter"]["fallback_by_constraint"]) == set(names)
        assert rec["filter"]["steps"] > 0
    assert (
        s["methods"]["cbf"]["safe_rate"] < 1.0
    )  # noise ×4 breaks some trajectories, so the counts are exercised


def test_oracle_degree_two_affine_psi_half_space():
    """A degree-2 ``half_space`` (the textbook HOCBF: ψ = ∇h·f + α₁h is affine in x, so ∇ψ is constant and
    ∇²ψ = 0): the oracle SCBF builds its constraint (it used to raise "element 0 of tensors does not
    require grad"), its Itô terms are exactly 0, so its constraint equals the CBF's, and noise-free it
    keeps p ≥ 0 on every trajectory while the unfiltered nominal law crosses the wall."""
    sysm = load_system("wall")
    hs = half_space([-1.0], 0.0, n=2, coords=[0], name="hs", degree=2, alpha1=2.0, alpha2=5.0)
    kw = dict(config=FilterConfig(qp="exact"), check_degree=False)
    scbf = SafetyFilter(sysm, sysm.nominal, [oracle_terms(sysm, hs)], name="scbf", barriers=[hs], **kw)
    cbf = SafetyFilter(sysm, sysm.nominal, [cbf_terms(hs)], name="cbf", barriers=[hs], **kw)
    x = sysm.barrier.sample(50, torch.Generator().manual_seed(2))
    a_s, c_s = scbf.constraints(x)
    a_c, c_c = cbf.constraints(x)
    assert torch.equal(a_s, a_c) and torch.equal(c_s, c_c)
    psi = scbf.psi(hs, scbf.terms[0])
    assert torch.equal(scbf.terms[0].second(x, psi)[0], torch.zeros(50, dtype=x.dtype))
    x0 = torch.tensor([[0.5, 0.0], [1.0, -1.0], [2.0, 0.5]], dtype=torch.float64)
    free = rollout(sysm, nominal_policy(sysm), x0, dt=0.01, horizon=5.0, seed=0, noise=False)
    assert not free.safe.any()
    res = rollout(sysm, scbf, x0, dt=0.01, horizon=5.0, seed=0, noise=False)
    assert bool(res.safe.all()) and scbf.stats["fallback"] == 0


def test_wall_oracle_terms_vanish_and_noise_free_hocbf_is_safe():
    """Double integrator with a position wall (``ball([-1], 1, coords=[0], degree=2)``, noise on v only):
    ∇h·b = 0, Δ_h = ½tr(bbᵀ∇²h) = 0 and ½tr(bbᵀ∇²ψ) = 0, so the oracle SCBF is the CBF; noise-free it keeps
    h > 0 for 10 s from x₀ = (0.5, 0) against u_nom = −1 (which alone hits the wall)."""
    sysm = load_system("wall")
    spec = sysm.barriers[0]
    scbf = make_filter("scbf", sysm, sysm.nominal, FilterConfig(qp="exact"))
    cbf = make_filter("cbf", sysm, sysm.nominal, FilterConfig(qp="exact"))
    x = sysm.barrier.sample(80, torch.Generator().manual_seed(4))
    assert torch.allclose(scbf.constraints(x)[0], cbf.constraints(x)[0], rtol=0, atol=1e-12)
    b = sysm.oracle.b(x)
    assert float(torch.einsum("bn,bnd->bd", spec.analytic_grad(x), b).abs().max()) == 0.0
    x0 = torch.tensor([[0.5, 0.0]], dtype=torch.float64).repeat(4, 1)
    assert not rollout(sysm, nominal_policy(sysm), x0, dt=0.01, horizon=10.0, seed=0, noise=False).safe.any()
    res = rollout(sysm, scbf, x0, dt=0.01, horizon=10.0, seed=0, noise=False)
    assert bool(res.safe.all()) and float(res.min_h.min()) > 0


@pytest.mark.statistical
def test_wall_oracle_is_not_pathwise_safe_under_noise(stat_seed):
    """The degree-2 guarantee is not pathwise: with ∇h·b = 0 and Δ_h = 0 the oracle SCBF on the wall at
    s = 0.12 is safe on [0, 3 s] for only about half of K = 400 trajectories from x₀ = (0.5, 0) (measured
    0.51 at K = 2 000, seed 1), because ψ = 2(p + 1)v + α₁h has the diffusion 2(p + 1)s and the active
    constraint makes it an Ornstein–Uhlenbeck-like process around 0. Asserted: safe rate ≤ 0.75 and ≥ 0.25
    (false failure: a Binomial(400, 0.51) outside [100, 300] is > 9 SDs away, probability < 1e-15)."""
    sysm = load_system("wall")
    scbf = make_filter("scbf", sysm, sysm.nominal, FilterConfig(qp="exact"))
    x0 = torch.tensor([[0.5, 0.0]], dtype=torch.float64).repeat(400, 1)
    res = rollout(sysm, scbf, x0, dt=0.01, horizon=3.0, seed=stat_seed)
    assert 0.25 <= res.safe.mean() <= 0.75, res.safe.mean()
    assert scbf.stats["fallback"] == 0


def test_one_barrier_type_binds_to_its_state_box():
    """A factory's barrier has calculus without X, needs X (one-line error naming the fix) for what is about C,
    and ``on(domain)`` binds it with the same h, derivatives, degree and gains."""
    disc = ball([1.0, 0.5], 0.7, n=4, coords=[0, 1], name="disc", degree=2, alpha1=2.0, alpha2=3.0)
    x = DOM.uniform(50, torch.Generator().manual_seed(0))
    assert disc.value(x).shape == (50,) and disc.gradient(x).shape == (50, 4)
    with pytest.raises(
        ConfigError, match=r"barrier 'disc': this needs the state box X; bind it with barrier\.on"
    ):
        disc.sample(10, torch.Generator().manual_seed(0))
    bound = disc.on(DOM)
    assert (bound.degree, bound.alpha1, bound.alpha2, bound.name) == (2, 2.0, 3.0, "disc")
    assert torch.equal(bound.hessian(x), disc.analytic_hessian(x))
    assert bool((bound.value(bound.sample(10, torch.Generator().manual_seed(0))) >= 0).all())
    with pytest.raises(ConfigError, match="degree got 3"):
        Barrier(lambda z: z[:, 0], name="h", degree=3)
