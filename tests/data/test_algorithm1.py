"""Data collection (Algorithm 1), estimators with standard errors, Dataset IO and recorded transitions."""

import json
import math

import numpy as np
import pytest
import torch
from scipy import stats as sps
from typer.testing import CliRunner

from ddscbf_gp import ConfigError, DataError, DomainError, load_system
from ddscbf_gp.cli import app
from ddscbf_gp.data import CollectConfig, Dataset, collect, from_transitions, load_transitions
from ddscbf_gp.estimators import ESTIMATORS, paper_se_theory
from ddscbf_gp.sde import make_generator

Z_FAMILY = sps.norm.ppf(1 - 1e-4 / 2)  # two-sided 1e-4


def _z_checks(z: torch.Tensor, alpha: float = 1e-4):
    """Mean z-score (CLT: N(0, 1/N)) and max |z| (Bonferroni over N points) at level alpha each."""
    N = z.numel()
    assert abs(float(z.mean())) * math.sqrt(N) < sps.norm.ppf(1 - alpha / 2), float(z.mean())
    assert float(z.abs().max()) < sps.norm.ppf(1 - alpha / (2 * N)), float(z.abs().max())


@pytest.fixture(scope="module")
def pendulum_data():
    s = load_system("pendulum", noise_scale=3.0)
    return s, collect(s, CollectConfig(points=120, draws=20_000, seed=11))


@pytest.mark.statistical
@pytest.mark.parametrize("system_name", ["pendulum", "polynomial"])
def test_unbiased_estimators_z_scores(system_name, stat_seed):
    """drift_shifted and quadratic_variation are unbiased for the quadratic paper barriers.

    z_i = (Δ̃_i − Δ(x_i))/se_i is ≈ N(0, 1) (CLT over n = 20 000 draws). The mean z-score and
    the max |z| over the N = 120 points are each tested at level 1e-4 (Bonferroni for the max),
    so the false-failure probability of this test is ≤ 4e-4 per system.
    """
    s = load_system(system_name, noise_scale=3.0)
    ds = collect(s, CollectConfig(points=120, draws=20_000, seed=stat_seed))
    true = s.oracle.delta(ds.points, s.barrier)
    for est in ("drift_shifted", "quadratic_variation"):
        val, se = ds.estimate(est)
        keep = se > 0
        _z_checks((val - true)[keep] / se[keep])


@pytest.mark.statistical
def test_paper_bias_and_se(stat_seed):
    """The paper estimator's bias equals ½Fᵀ∇²hF dt within its SE, and its SE matches |bᵀ∇h|/√(n dt).

    For quadratic h the bias is exactly ½Fᵀ∇²hF dt, so z_i = (Δ̃_i − Δ_i − bias_i)/se_i ≈ N(0,1):
    tested as in the unbiased case (false-failure ≤ 2e-4). The sample SD has relative SE
    ½√((μ₄ − σ⁴)/n)/σ²: for quadratic h the per-draw term is exactly Aξ + B(ξ² − 1) with
    A = (∇h + dt·∇²h F)·b/√dt, B = ½ bᵀ∇²h b, so σ² = A² + 2B² and μ₄ = 3A⁴ + 60A²B² + 60B⁴;
    each point's SE must match σ/√n within 6 of those relative SEs (Bonferroni over N: ≤ 1e-6), and
    the leading-order formula |bᵀ∇h|/√(n dt) must match the median within 15%: it omits the
    deterministic O(dt) term dt·∇²hF in A, which is 5–15% of ∇h on the pendulum (|F| ≈ 6).
    """
    s = load_system("pendulum", noise_scale=3.0)
    n, dt = 20_000, 0.01
    ds = collect(s, CollectConfig(points=120, draws=n, seed=stat_seed, h_min=0.02))
    x = ds.points
    true = s.oracle.delta(x, s.barrier)
    val, se = ds.estimate("paper")
    _z_checks((val - true - ds.bias_paper) / se)
    b = s.oracle.b(x)
    grad, H = s.barrier.gradient(x), s.barrier.hessian(x)
    F = s.dynamics.drift(x, ds.inputs)
    lin = torch.einsum("bn,bnd->bd", grad + dt * torch.einsum("bnm,bm->bn", H, F), b)[:, 0]
    quad = torch.einsum("bnd,bnm,bmd->b", b, H, b)
    A, B = lin / math.sqrt(dt), 0.5 * quad
    var = A**2 + 2 * B**2
    mu4 = 3 * A**4 + 60 * A**2 * B**2 + 60 * B**4
    rel_se = 0.5 * torch.sqrt((mu4 - var**2) / n) / var
    assert float(((se / torch.sqrt(var / n) - 1).abs() / rel_se).max()) < 6
    ratio = se / paper_se_theory(grad, b, n, dt)
    assert abs(float(ratio.median()) - 1) < 0.15


def test_qv_se_much_smaller_than_paper(pendulum_data):
    _, ds = pendulum_data
    ratio = ds.estimate("paper")[1].median() / ds.estimate("quadratic_variation")[1].median()
    assert ratio > 10


def test_round_trip_and_re_estimate(tmp_path, pendulum_data):
    _, ds = pendulum_data
    path = ds.save(tmp_path / "d.npz")
    assert (tmp_path / "d.npz.json").is_file()
    loaded = Dataset.load(path)
    for est in ESTIMATORS:
        a, b = ds.estimate(est), loaded.with_estimator(est).estimate()
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert loaded.hash() == ds.hash() and loaded.estimator == ds.estimator
    assert loaded.with_estimator("paper").hash() != ds.hash()


def test_determinism_and_memory_budget():
    s = load_system("polynomial")
    a = collect(s, CollectConfig(points=30, draws=2000, seed=5))
    b = collect(s, CollectConfig(points=30, draws=2000, seed=5))
    assert torch.equal(a.sums, b.sums)
    small = collect(s, CollectConfig(points=30, draws=2000, seed=5, memory_mb=0.05))  # many blocks
    assert torch.equal(small.points, a.points) and small.draws == 2000
    assert torch.isfinite(small.sums).all()


def test_recorded_transitions_match_collection_path(tmp_path):
    """from_transitions (per-transition terms, grouped) and collect (raw sums, affine algebra) agree exactly."""
    s = load_system("pendulum")
    gen = make_generator(3)
    pts = s.barrier.sample(12, gen)
    m = 300
    u = torch.zeros(12, 1, dtype=torch.float64)
    xi = torch.randn(12, m, 1, generator=gen, dtype=torch.float64)
    nxt = s.sampler().step_draws(pts, u, 0.01, xi)
    x = pts.unsqueeze(1).expand(12, m, 2).reshape(-1, 2)
    rec = tmp_path / "rec.npz"
    np.savez(rec, x=x.numpy(), x_next=nxt.reshape(-1, 2).numpy(), u=np.zeros((12 * m, 1)), dt=0.01)
    arr = load_transitions(rec)
    ds = from_transitions(s, arr["x"], arr["x_next"], arr["u"], arr["dt"])
    # the same samples through the collection path
    from ddscbf_gp.estimators import point_terms, raw_terms, stats_from_raw

    pt = point_terms(s, pts, u, 0.01)
    a, q = raw_terms(s, pt, pts, nxt, 0.01)
    raw = torch.stack([a.sum(1), (a * a).sum(1), q.sum(1), (q * q).sum(1)], -1)
    sums, sumsq = stats_from_raw(pt, raw, torch.full((12,), m), 0.01)
    order = [int(torch.nonzero((ds.points == p).all(-1))[0]) for p in pts]
    assert torch.allclose(ds.sums[order], sums, rtol=1e-9, atol=1e-9)
    assert torch.allclose(
        ds.estimate("quadratic_variation")[1][order],
        torch.sqrt(torch.clamp(sumsq[:, 2] / m - (sums[:, 2] / m) ** 2, min=0) * m / (m - 1) / m),
        rtol=1e-6,
    )


# -- bad input ---------------------------------------------------------------------------------------


def test_bad_sizes():
    with pytest.raises(ConfigError, match="draws: got 1"):
        CollectConfig(draws=1)
    with pytest.raises(ConfigError, match="points: got 0"):
        CollectConfig(points=0)


def test_points_outside_c():
    s = load_system("pendulum")
    with pytest.raises(DomainError, match="outside the safe set"):
        collect(
            s, CollectConfig(points=1, draws=10), points=torch.tensor([[0.45, 0.45]], dtype=torch.float64)
        )


def test_corrupt_and_truncated_npz(tmp_path, pendulum_data):
    _, ds = pendulum_data
    good = ds.save(tmp_path / "g.npz").read_bytes()
    (tmp_path / "t.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(DataError, match="corrupt or truncated"):
        Dataset.load(tmp_path / "t.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="corrupt or truncated"):
        Dataset.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(DataError):
        Dataset.load(tmp_path / "other.npz")
    with pytest.raises(DataError, match="does not exist"):
        Dataset.load(tmp_path / "missing.npz")


def test_atomic_save_leaves_nothing_on_failure(tmp_path, pendulum_data, monkeypatch):
    _, ds = pendulum_data
    import os

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        ds.save(tmp_path / "x.npz")
    assert list(tmp_path.iterdir()) == []


def test_recorded_bad_files(tmp_path):
    s = load_system("pendulum")
    x = np.zeros((10, 2))
    with pytest.raises(DataError, match=r"x_next has shape \(9, 2\), expected \(10, 2\)"):
        from_transitions(s, x, np.zeros((9, 2)), np.zeros((10, 1)), 0.01)
    bad = np.zeros((10, 2))
    bad[3, 1] = np.nan
    with pytest.raises(DataError, match="x_next holds 1 NaN"):
        from_transitions(s, x, bad, np.zeros((10, 1)), 0.01)
    with pytest.raises(DataError, match="fewer than 2 transitions"):
        from_transitions(s, np.array([[0.0, 0.0], [0.1, 0.0]]), np.zeros((2, 2)), np.zeros((2, 1)), 0.01)
    np.savez(tmp_path / "r.npz", x=x)
    with pytest.raises(DataError, match="lacks"):
        load_transitions(tmp_path / "r.npz")


def test_cli_collect_and_inspect(tmp_path):
    runner = CliRunner()
    out, js = tmp_path / "d.npz", tmp_path / "c.json"
    res = runner.invoke(
        app,
        [
            "collect",
            "pendulum",
            "--points",
            "20",
            "--draws",
            "2000",
            "--estimator",
            "paper",
            "--seed",
            "1",
            "--out",
            str(out),
            "--json",
            str(js),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert set(data) >= {"points", "draws", "estimator", "seconds", "median_se", "true_error"}
    assert data["true_error"]["max"] >= data["true_error"]["median"] > 0
    res = runner.invoke(app, ["inspect", str(out), "--json", str(tmp_path / "i.json")])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "i.json").read_text())
    assert set(info["estimators"]) == set(ESTIMATORS)
    res = runner.invoke(app, ["collect", "pendulum", "--draws", "1", "--out", str(out)])
    assert res.exit_code == 2 and "draws" in res.output


def test_bias_function_over_C_and_non_quadratic_refused():
    """The paper estimator's bias as a function of x is ½FᵀHF·dt (exact for the quadratic paper barriers,
    equal to the dataset's per-point values at its points); QV is 0; a non-quadratic h is refused for
    ``paper`` and ``drift_shifted`` with an error naming the estimator."""
    from types import SimpleNamespace

    from ddscbf_gp.barriers import Barrier
    from ddscbf_gp.box import Box

    s = load_system("pendulum")
    ds = collect(s, CollectConfig(points=10, draws=50, seed=3), estimator="paper")
    assert s.barrier.is_quadratic() and load_system("polynomial").barrier.is_quadratic()
    b = ds.bias_function(s)
    assert torch.allclose(b(ds.points), ds.bias_paper.abs(), rtol=1e-12, atol=0)
    assert torch.all(ds.bias_function(s, "quadratic_variation")(ds.points) == 0)
    bumpy = Barrier(
        lambda x: 0.2 - (x**2).sum(-1) + 0.05 * torch.sin(3 * x[:, 0]),
        domain=Box(low=(-1.0, -1.0), high=(1.0, 1.0)),
    )
    assert not bumpy.is_quadratic()
    other = SimpleNamespace(barrier=bumpy)
    for est in ("paper", "drift_shifted"):
        with pytest.raises(
            ConfigError, match=f"estimator: '{est}' has a bias bound only for a quadratic barrier"
        ):
            ds.bias_function(other, est)
    assert torch.all(ds.bias_function(other, "quadratic_variation")(ds.points) == 0)
