"""The drift error d = f_true − f: the plant behind the sampler, its per-point estimates, the centred Δ
estimate, the drift learner's keep/drop rule and the filter and full oracle that use it.

Each test names the defect it catches."""

from __future__ import annotations

import math

import pytest
import torch

from ddscbf_gp import make_system
from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.errors import ConfigError
from ddscbf_gp.experiments import load_experiment
from ddscbf_gp.experiments.steps import fit_drift_model, fit_gp_model
from ddscbf_gp.filters import FilterConfig, make_filter
from ddscbf_gp.systems import load_system
from ddscbf_gp.systems.pendulum import MISMATCH


def _toy(f_true=True, s=0.3):
    """1-D ``dx = (f_true + u) dt + s dW`` with model f = 0 and the plant's d(x) = 2 + x."""
    return make_system(
        name="toy",
        f=lambda x: torch.zeros_like(x),
        g=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype),
        b=lambda x: torch.full((x.shape[0], 1, 1), s, dtype=x.dtype),
        f_true=(lambda x: 2.0 + x) if f_true else None,
        h=lambda x: 1.0 - x[:, 0] ** 2,
        domain=((-1.5,), (1.5,)),
        inputs=((-3.0,), (3.0,)),
    )


def test_sampler_steps_the_plant_and_filters_see_the_model():
    """Catches a sampler that steps the model's f (the drift error would be invisible to every learner)
    and an oracle that leaks f_true into the known dynamics."""
    sys_ = _toy()
    x = torch.tensor([[0.5]], dtype=torch.float64)
    assert float(sys_.dynamics.f(x)[0, 0]) == 0.0
    xn = sys_.sampler().step(
        x, torch.zeros(1, 1, dtype=torch.float64), 0.1, torch.zeros(1, 1, dtype=torch.float64)
    )
    assert float(xn[0, 0]) == pytest.approx(0.5 + 2.5 * 0.1)
    assert float(sys_.oracle.drift_error(x)[0, 0]) == pytest.approx(2.5)
    assert not _toy(f_true=False).oracle.has_drift_error


def test_f_true_needs_a_simulator_and_is_probed():
    with pytest.raises(ConfigError, match="f_true"):
        make_system(
            name="t",
            f=lambda x: x,
            g=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype),
            noise_dim=1,
            f_true=lambda x: x,
            h=lambda x: 1 - x[:, 0] ** 2,
            domain=((-1.0,), (1.0,)),
            inputs=((-1.0,), (1.0,)),
        )
    with pytest.raises(Exception, match="f_true"):
        make_system(
            name="t",
            f=lambda x: x,
            g=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype),
            b=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype),
            f_true=lambda x: x[:, :0],
            h=lambda x: 1 - x[:, 0] ** 2,
            domain=((-1.0,), (1.0,)),
            inputs=((-1.0,), (1.0,)),
        )


def test_drift_estimates_are_unbiased_within_their_standard_errors():
    """Catches an estimate of d that divides by the wrong dt or a wrong SE (z-scores off N(0, 1)):
    the mean z over 40 points is N(0, 1/40) and the mean z² is ≈ 1 (false failure < 1e-4 each)."""
    sys_ = _toy()
    ds = collect(sys_, CollectConfig(points=40, draws=4000, dt=0.01, seed=3))
    d_mean, d_se = ds.drift_estimate()
    z = (d_mean[:, 0] - (2.0 + ds.points[:, 0])) / d_se[:, 0]
    assert abs(float(z.mean())) < 4 / math.sqrt(40)
    assert 0.4 < float((z * z).mean()) < 1.9


def test_centred_qv_estimate_removes_the_drift_bias():
    """Catches a Σ/Δ estimate that absorbs the drift (e eᵀ/dt has the bias d dᵀ dt): with d = 2 + x ∈ [1, 3] and
    dt = 0.05 the plain QV mean is off by ½dᵀ∇²h d·dt (≥ 0.025 here, > 10 SEs), the centred one is not."""
    sys_ = _toy(s=0.3)
    ds = collect(sys_, CollectConfig(points=30, draws=20000, dt=0.05, seed=4))
    true = sys_.oracle.delta(ds.points, sys_.barrier)
    plain, se = ds.estimate()
    centred, _ = ds.centred_estimate()
    zc = (centred - true) / se
    zp = (plain - true) / se
    assert float(zc.abs().max()) < 5.0
    assert float(zp.abs().min()) > 10.0


def test_dataset_round_trip_keeps_the_innovations(tmp_path):
    ds = collect(_toy(), CollectConfig(points=5, draws=50, seed=1))
    back = type(ds).load(ds.save(tmp_path / "d.npz"))
    assert torch.equal(back.innov_sums, ds.innov_sums) and torch.equal(back.innov_sumsq, ds.innov_sumsq)
    assert torch.allclose(back.centred_estimate(_toy().barrier)[0], ds.centred_estimate()[0])


@pytest.fixture(scope="module")
def mismatch_fit():
    exp = load_experiment("pendulum-mismatch").with_overrides(
        **{"data.points": 80, "data.draws": 5000, "gp.restarts": 1}
    )
    system = load_system(exp.system)
    ds = collect(system, exp.collect_config())
    return exp, system, ds, fit_gp_model(exp, system, ds), fit_drift_model(exp, system, ds)


def test_mismatch_drift_is_learned_and_its_margin_covers_the_error(mismatch_fit):
    """Catches a drift model that is dropped where d is there, and a margin that does not cover
    |∇h·(d − d̂) + Δ − Δ̂| on a grid of C (the union bound of learners/drift.py)."""
    exp, system, ds, (gp, margin), drift = mismatch_fit
    assert drift.learned == [1] and drift.tests[0]["decision"] == "declared zero"
    grid = system.margin_grid()
    grad = system.barrier.gradient(grid)
    pred = gp.predict(grid)
    eff, md = drift.terms(grid, grad)
    est = pred.mean + eff
    true = system.oracle.delta(grid, system.barrier) + system.oracle.drift_effect(grid, system.barrier)
    assert float(((true - est).abs() - margin.at(grid, pred) - md).max()) <= 0
    # the planted defect: without the drift the same check fails by a wide margin
    assert float(((true - pred.mean).abs() - margin.at(grid, pred)).max()) > 0.1


def test_correct_f_detects_no_drift():
    """Catches a keep rule that learns noise: on the pinned pendulum (f right) the noise-free row ω is
    dropped (χ² consistent with d = 0) at a bound of round-off size, so nothing else changes."""
    exp = load_experiment("pendulum").with_overrides(
        **{"data.points": 40, "data.draws": 2000, "gp.drift": "learn", "gp.drift_structure": (1,)}
    )
    system = load_system(exp.system)
    ds = collect(system, exp.collect_config())
    drift = fit_drift_model(exp, system, ds)
    assert not drift.detected and drift.tests[1]["decision"] == "dropped"
    assert drift.dropped[1] < 1e-6 and drift.tests[1]["bound"] == "bonferroni"  # noise-free: U is exact


def test_correct_f_on_log_cells_detects_no_drift(monkeypatch):
    """The pinned ×10 pendulum's 10⁴ logged transitions, f right and nothing declared: θ's noisy row is dropped.
    Planted defect: the plain χ² over every cell (TEST_MIN_COUNT = 1). Cells with a handful of transitions give
    t-statistics with heavy tails (and θ's noise varies inside a cell), and the plain test takes the correct f
    for a drift (the p-values of both are in docs/decisions.md, "An unknown drift")."""
    from ddscbf_gp.data.cells import drift_cells
    from ddscbf_gp.experiments.logs import collect_log
    from ddscbf_gp.learners import drift as drift_mod

    exp = load_experiment("pendulum-x10-logs").with_overrides(**{"gp.drift": "learn", "gp.restarts": 1})
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    cells = drift_cells(collect_log(exp, system), system, cells_per_dim=exp.data.cells_per_dim)
    model = fit_drift_model(exp, system, cells)
    assert not model.detected and model.tests[0]["decision"] == "dropped"
    assert model.tests[0]["df"] < int(cells.count.shape[0])  # the small cells were merged
    monkeypatch.setattr(drift_mod, "TEST_MIN_COUNT", 1)
    assert fit_drift_model(exp, system, cells).tests[0]["decision"] == "learned"


def test_full_oracle_knows_the_drift_and_scbf_does_not():
    system = load_system("pendulum-mismatch")
    x = system.barrier.sample(64, torch.Generator().manual_seed(0))
    nominal = lambda z: torch.zeros(z.shape[0], 1, dtype=z.dtype)  # noqa: E731
    fo = make_filter("oracle", system, nominal, FilterConfig())
    sc = make_filter("scbf", system, nominal, FilterConfig())
    gap = fo.evaluate(x).delta[:, 0] - sc.evaluate(x).delta[:, 0]
    assert torch.allclose(gap, system.oracle.drift_effect(x, system.barrier))
    assert float(gap.abs().max()) > 0.5
    assert system.params["payload"] == MISMATCH["payload"]


def test_drift_learn_refuses_an_estimator_that_absorbs_the_drift(mismatch_fit):
    exp, system, ds, _, _ = mismatch_fit
    with pytest.raises(ConfigError, match="estimator"):
        fit_gp_model(exp, system, ds.with_estimator("paper"))


def test_bad_drift_options_are_one_line_errors():
    with pytest.raises(ConfigError, match="gp.drift"):
        load_experiment("pendulum").with_overrides(**{"gp.drift": "maybe"})
    from ddscbf_gp.experiments.schema import GPConfig

    with pytest.raises(ConfigError, match="gp.drift_structure"):
        GPConfig(drift="learn", drift_structure=("a",))


def test_learn_with_drift_saves_loads_and_keeps_the_shield_safe(tmp_path):
    """The user's path: ``learn(system, drift="learn")`` → bundle → ``Shield`` in a closed loop on the
    mismatched pendulum. Catches a bundle that loses the drift model (the loaded Shield would filter like
    the drift-less one) and a Shield that ignores it: with the drift the loop stays safe where the same
    Shield on a drift-less model fails (K = 200, noise on; the gap is ≈ 90 pp at K = 1000). Seeded, so
    deterministic; the bounds 0.8 and 0.1 sit > 4 binomial SEs (at K = 200) from the rates of ≈ 0.9 and 0."""
    from ddscbf_gp import Learned, Shield, learn
    from ddscbf_gp.montecarlo import rollout

    system = load_system("pendulum-mismatch")
    common = dict(points=60, draws=4000, restarts=1, seed=2, margin="lederer")
    with_d = learn(system, drift="learn", drift_structure=[1], **common)
    without = learn(system, **common)
    assert with_d.drift is not None and with_d.drift.learned == [1] and without.drift is None
    back = Learned.load(with_d.save(tmp_path / "b.pt"), system=system)
    x0 = system.barrier.sample(200, torch.Generator().manual_seed(5), h_min=0.1)
    sh = Shield(system, learned=back)
    assert torch.allclose(Shield(system, learned=with_d)(x0, system.nominal(x0)), sh(x0, system.nominal(x0)))

    def safe(shield):
        res = rollout(system, lambda x: shield(x, system.nominal(x)), x0, dt=0.01, horizon=6.5, seed=3)
        return float(res.safe.mean())

    # the float single-state path (∇h·d̂ and the drift margin in float arithmetic) agrees with the batched one
    one = torch.stack(
        [
            torch.as_tensor(sh.filter(x0[i].numpy(), system.nominal(x0[i : i + 1])[0].numpy()).u)
            for i in range(20)
        ]
    )
    batch = sh.filter(x0[:20], system.nominal(x0[:20]))
    assert torch.allclose(one.reshape(-1), batch.u.reshape(-1), atol=1e-5)  # the float SD: √(k − vᵀv) near 0
    assert torch.allclose(
        torch.tensor(
            [
                float(sh.filter(x0[i].numpy(), system.nominal(x0[i : i + 1])[0].numpy()).margin)
                for i in range(20)
            ],
            dtype=torch.float64,
        ),
        batch.margin.reshape(-1),
        atol=1e-5,
    )
    assert safe(sh) >= 0.8
    assert safe(Shield(system, learned=without)) <= 0.1


def _toy_drift_fit(f_true, seed, *, bound="gp", margin="lederer", gp_config=None):
    """A 1-D plant with noise s = 0.3 (f = 0 in the model), 40 points × 2 000 draws: the drift fit with its
    margins at δ = 0.025 (``gp_config`` overrides the dropped row's bound GP: a planted defect)."""
    from ddscbf_gp.learners.drift import DriftConfig, fit_drift
    from ddscbf_gp.learners.gp import GPFitConfig, fit_gp_config
    from ddscbf_gp.margins.drift import drift_margins

    sys_ = make_system(
        name="toy",
        f=lambda x: torch.zeros_like(x),
        g=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype),
        b=lambda x: torch.full((x.shape[0], 1, 1), 0.3, dtype=x.dtype),
        f_true=f_true,
        h=lambda x: 1.0 - x[:, 0] ** 2,
        domain=((-1.5,), (1.5,)),
        inputs=((-3.0,), (3.0,)),
    )
    ds = collect(sys_, CollectConfig(points=40, draws=2000, dt=0.01, seed=seed))
    d_mean, d_se = ds.drift_estimate()
    grid = sys_.margin_grid()
    model = fit_drift(
        ds.points,
        d_mean,
        d_se,
        config=DriftConfig(dropped_bound=bound),
        gp_config=GPFitConfig(restarts=1),
        grid=grid,
        grad_sup=torch.ones(1, dtype=torch.float64),
        delta=0.025,
    )
    if gp_config is not None and model.bounds:  # the defect: the bound GP refitted with other options
        X, y, se = model.data[0]
        model.bounds[0] = fit_gp_config(X, y, se, gp_config)
    return drift_margins(model, margin, domain=sys_.dynamics.domain, delta=0.025), grid


def _covers(model, grid, d: float) -> bool:
    """A missed drift stays covered: learned, or the dropped row's bound ≥ |d| at every grid point of C."""
    return model.detected or float(model.row_bound(0, grid).min()) >= d


def test_a_gp_bounded_dropped_row_survives_the_bundle_and_the_shields_float_path(tmp_path):
    """The pinned pendulum with f right and nothing declared: θ's noisy row is dropped and bounded by its GP
    (d̂ = 0, the margin pays |∂_θ h|·(|μ| + m)), ω's noise-free row pays its round-off U. Catches a bundle that
    loses the bound GP, a float Shield path that adds μ to the constraint instead of |μ| to the margin (the
    two paths would differ), and a bound that is not paid (the margin is the Δ margin plus the rows' bounds)."""
    from ddscbf_gp import Learned, Shield, learn

    system = load_system("pendulum")
    common = dict(points=60, draws=4000, restarts=1, seed=2, margin="lederer")
    with_d = learn(system, drift="learn", **common)
    d = with_d.drift
    assert not d.detected and sorted(d.bounds) == [0] and sorted(d.dropped) == [1]
    assert d.tests[0]["bound"] == "gp" and d.tests[1]["bound"] == "bonferroni"
    back = Learned.load(with_d.save(tmp_path / "b.pt"), system=system)
    assert sorted(back.drift.bounds) == [0]
    x0 = system.barrier.sample(20, torch.Generator().manual_seed(5), h_min=0.1)
    grid = system.margin_grid(seed=2)
    assert torch.allclose(back.drift.row_bound(0, grid), d.row_bound(0, grid))
    sh = Shield(system, learned=back)
    batch = sh.filter(x0, system.nominal(x0))
    one = [sh.filter(x0[i].numpy(), system.nominal(x0[i : i + 1])[0].numpy()) for i in range(20)]
    assert torch.allclose(
        torch.tensor([float(o.margin) for o in one], dtype=torch.float64), batch.margin, atol=1e-5
    )
    assert torch.allclose(
        torch.tensor([float(o.delta) for o in one], dtype=torch.float64), batch.delta, atol=1e-5
    )
    grad = system.barrier.gradient(x0).abs()
    bound = grad[:, 0] * d.row_bound(0, x0) + grad[:, 1] * d.dropped[1]
    delta_part = back.margin.at(x0, back.model.predict(x0))
    assert float(bound.min()) > 0
    assert torch.allclose(batch.margin, delta_part + bound, atol=1e-8)


@pytest.mark.statistical
def test_keep_drop_rule_error_rates():
    """The two errors of the keep/drop rule, 30 seeded datasets each of a 1-D plant with noise s = 0.3.

    False detection (a correct f taken for a drift): the χ² test at level α = 0.025 keeps a drift model on
    ≤ 5 of 30 (expected 0.75; false failure P[Bin(30, .025) ≥ 6] < 1e-4). The dangerous error (a drift that is
    there but too small to detect, d = 0.004, ≈ 0.06 SE of a point): whenever it is dropped the Bonferroni
    bound U paid in the margin covers |d|, on ≥ 27 of 30 (Bonferroni at α: P[miss] ≤ .025 each; false failure
    P[Bin(30, .025) ≥ 4] < 0.01). A drop rule without the paid bound, or a test at level 0.5, fails these."""
    false_keeps = sum(_toy_drift_fit(None, s, bound="bonferroni")[0].detected for s in range(30))
    assert false_keeps <= 5
    covered = sum(
        _covers(*_toy_drift_fit(lambda x: torch.full_like(x, 0.004), 100 + s, bound="bonferroni"), 0.004)
        for s in range(30)
    )
    assert covered >= 27


@pytest.mark.statistical
def test_a_dropped_rows_gp_bound_covers_a_drift_the_test_misses():
    """The default bound on a dropped row, ``|μ| + m`` of a GP with an explicit linear basis, on a drift the χ²
    test mostly misses (d = 0.02: 0.3 SE of one point, ≈ 2 SE of the pooled mean), 60 seeded datasets.

    Positive control: learned, or the bound ≥ |d| on all of C, on ≥ 55 of 60 (the lederer margin at
    δ = 0.025; false failure P[Bin(60, .025) ≥ 6] < 0.01). Negative control, the plausible defect: the same GP
    with a fitted constant mean and no basis (the mean's uncertainty is then not in the SD): it covers only
    where μ overshoots d or its SD happens to be wide, measured 22 of 30 at other seeds (≈ 0.7); it must cover
    on ≤ 50 (P[Bin(60, .7) ≥ 51] < 0.01). The bound pools the points, so on the median dropped seed it is
    below the Bonferroni U (not on every seed: with 40 points the pooling gain is small)."""
    import statistics

    from ddscbf_gp.learners.gp import GPFitConfig

    d = lambda x: torch.full_like(x, 0.02)  # noqa: E731
    good, bad, ratios = 0, 0, []
    for s in range(60):
        model, grid = _toy_drift_fit(d, 200 + s)
        good += _covers(model, grid, 0.02)
        defect, _ = _toy_drift_fit(d, 200 + s, gp_config=GPFitConfig(restarts=1, mean="constant"))
        bad += _covers(defect, grid, 0.02)
        if not model.detected:
            ratios.append(float(model.row_bound(0, grid).max()) / model.tests[0]["upper_bound"])
    assert len(ratios) >= 30  # the case the bound is for: the test misses the drift
    assert good >= 55
    assert bad <= 50
    assert statistics.median(ratios) < 0.8


def test_cli_fit_and_run_take_the_drift_option(tmp_path):
    """``collect`` → ``fit --drift learn`` → bundle with the drift model; ``run --drift`` overrides [gp] drift;
    a bad ``--drift-structure`` is a one-line error."""
    import json

    from typer.testing import CliRunner

    from ddscbf_gp import Learned
    from ddscbf_gp.cli import app

    runner = CliRunner()
    data = tmp_path / "d.npz"
    res = runner.invoke(
        app, ["collect", "pendulum-mismatch", "--points", "60", "--draws", "3000", "--out", str(data)]
    )
    assert res.exit_code == 0, res.output
    out, js = tmp_path / "m.pt", tmp_path / "m.json"
    args = [
        "fit",
        str(data),
        "--drift",
        "learn",
        "--drift-structure",
        "1",
        "--margin",
        "lederer",
        "--out",
        str(out),
        "--json",
        str(js),
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert Learned.load(out).drift.learned == [1]
    assert json.loads(js.read_text())["drift"]["learned"] == [1]
    res = runner.invoke(app, [*args[:5], "a,b", *args[6:]])
    assert res.exit_code != 0 and "drift-structure" in res.output
    res = runner.invoke(
        app,
        [
            "run",
            "pendulum-mismatch",
            "--trajectories",
            "20",
            "--drift",
            "maybe",
            "--json",
            str(tmp_path / "r.json"),
        ],
    )
    assert res.exit_code != 0 and "gp.drift" in res.output


WALL_FACTORY = """
import torch
from ddscbf_gp.systems import wall
from ddscbf_gp import make_system

def make(noise_scale=1.0):
    w = wall(noise_scale)
    push = lambda x: torch.stack([x[:, 1], torch.full_like(x[:, 1], -0.8)], -1)
    return make_system(name="wall-slope", f=w.dynamics.f, g=w.dynamics.g, f_true=push,
                       b=lambda x: w.oracle.b(x), barriers=list(w.barriers), domain=w.dynamics.domain,
                       inputs=w.dynamics.inputs, nominal=w.nominal)
"""


def test_degree_two_barrier_with_a_drift_error(tmp_path):
    """A wall (relative degree 2) on a slope the model lacks (v̇ = u − 0.8). Catches a ψ that leaves out
    ∇h·d and an Aψ that leaves out ∇ψ·d: the full oracle (drift_terms with the true d) keeps the noise-free
    loop off the wall (≈ 90 %: ψ still diffuses) where the SCBF with the model's f hits it (0 %), and DDSCBF-GP with the drift learned from
    Algorithm-1 replicates (several-barrier Σ-mode) does as well as the oracle."""
    from ddscbf_gp.experiments import Experiment
    from ddscbf_gp.experiments.barriers import fit_barrier_models
    from ddscbf_gp.experiments.schema import DataConfig, GPConfig
    from ddscbf_gp.filters import make_filter
    from ddscbf_gp.montecarlo import rollout

    f = tmp_path / "slope.py"
    f.write_text(WALL_FACTORY)
    exp = Experiment(
        name="wall-slope",
        system=f"{f}:make",
        noise_scale=0.1,
        data=DataConfig(points=80, draws=4000),
        gp=GPConfig(restarts=1, target="sigma", drift="learn", drift_structure=(1,), margin="lederer"),
    )
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    models = fit_barrier_models(exp, system, ("ddscbf-gp",))
    assert models["drift"].learned == [1]
    p0 = torch.linspace(0.5, 2.0, 100, dtype=torch.float64)
    x0 = torch.stack([p0, torch.zeros_like(p0)], -1)
    rates = {}
    for method in ("scbf", "oracle", "ddscbf-gp"):
        filt = make_filter(method, system, system.nominal, exp.filter, learned=models.get(method))
        rates[method] = float(rollout(system, filt, x0, dt=0.01, horizon=4.0, seed=0).safe.mean())
    assert rates["oracle"] >= 0.8 and rates["scbf"] <= rates["oracle"] - 0.5, rates
    assert rates["ddscbf-gp"] >= rates["oracle"] - 0.05, rates


def test_sigma_bundle_with_a_drift_serves_several_barriers(tmp_path):
    """A Σ model with a learned drift from a log of a several-barrier system: the bundle's barrier terms carry
    ∇h·d̂ (the Shield's constraints move by it). Catches a bundle that drops the drift for several barriers."""
    from ddscbf_gp import Learned, Shield, learn
    from ddscbf_gp.data import RolloutConfig, collect_rollouts

    f = tmp_path / "slope.py"
    f.write_text(WALL_FACTORY)
    system = load_system(f"{f}:make", noise_scale=1.0)
    log = collect_rollouts(system, RolloutConfig(episodes=60, exploration=0.5, seed=0, policy="nominal"))
    with_d = learn(
        log,
        system=system,
        target="sigma",
        cells_per_dim=6,
        restarts=1,
        drift="learn",
        drift_structure=[1],
        margin="lederer",
    )
    without = learn(log, system=system, target="sigma", cells_per_dim=6, restarts=1, margin="lederer")
    assert with_d.drift.learned == [1]
    back = Learned.load(with_d.save(tmp_path / "s.pt"), system=system)
    x = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    u = system.nominal(x)
    a_with = Shield(system, back, alpha=1.0).filter(x, u).constraint
    a_without = Shield(system, without, alpha=1.0).filter(x, u).constraint
    assert float((a_with - a_without).abs().max()) > 0.1  # the slope −0.8 enters Aψ through ∇ψ·d̂
