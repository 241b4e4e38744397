"""The verification checks in their --quick form (statistical), the verify CLI and recordings read back."""

import json

import pytest
from typer.testing import CliRunner

from ddscbf_gp.cli import app
from ddscbf_gp.recording import read_entities, verify_file
from verification import REGISTRY, CheckResult, Context, Control, run_checks


def _brief(res):
    return {k: v for k, v in res.to_dict().items() if k != "details"}


EXPECTED = [
    "lln_l1",
    "estimator_bias",
    "estimator_l1",
    "gp_coverage",
    "sigma_coverage",
    "band_coverage",
    "sup_error_vs_sigma",
    "prob_bound_strict",
    "prob_bound_finite",
    "degree2_bound",
    "drift_coverage",
]


def test_registry_order():
    assert list(REGISTRY) == EXPECTED


@pytest.mark.statistical
@pytest.mark.parametrize("name", ["lln_l1", "estimator_bias", "estimator_l1"])
def test_estimator_checks_mutation(quick_ctx, name):
    """Mutation test: the real estimators pass and every planted defect fails, so the check is conclusive.

    Real passes: CLT/Bonferroni bands with family-wise false-failure probability ≤ 1e-3 each (stated
    in each check's details); the slope bands (±0.1 around −½, ±0.05 around 1) are ≥ 5 standard errors
    wide (two-sided normal tail ≤ 6e-7). Controls: "paper estimator" (lln_l1: slope ≈ 0, 5 band widths
    from −½), "declared unbiased" (|z| ≥ 10 by construction of the test points: the bias is ≥ 10 SE) and
    "SE ÷ 10" (statistic = 10× a max of |z|-like values whose expectation is ≥ 0.8 per point, measured
    ≥ 7 against bounds ≈ 4.2): a control holding would need |z| < 0.42 at every one of ≥ 24 points
    (probability ≤ 0.33²⁴ < 1e-11). Total false-failure probability ≤ 1.1e-3.
    """
    (res,) = run_checks([name], context=quick_ctx)
    assert res.passed, _brief(res)
    assert res.negative_controls and all(not c.passed for c in res.negative_controls), _brief(res)
    assert res.conclusive and res.verdict == "pass"
    assert "false_failure_probability" in res.details


@pytest.mark.statistical
@pytest.mark.slow
def test_sup_error_mutation(quick_ctx):
    """E sup_C |Δ − Δ̂| ≤ σ passes and σ ÷ 30, σ = 0 fail. False failure ≤ 0.025 at the boundary E sup = σ
    (one-sided t); measured E sup ≈ σ/8 here, so the real rule passes with a wide margin, and σ/30 lies
    below the smallest sup error of the fits (measured ratio ≥ 3)."""
    (res,) = run_checks(["sup_error_vs_sigma"], context=quick_ctx)
    assert res.passed and res.conclusive, _brief(res)


@pytest.mark.statistical
@pytest.mark.slow
@pytest.mark.filterwarnings(
    "ignore::ddscbf_gp.errors.FitWarning"
)  # a lost GP restart (seed 17) is reported, not fatal
def test_finite_certificate_conclusive(quick_ctx):
    """At noise ×10 on the pendulum the finite-time Kushner certificate is conclusive and passes: DDSCBF-GP
    and the oracle SCBF (positive control) meet it, the plain CBF (Δ̂ ≡ 0, margin 0: a filter that ignores
    its model) and the planted learning error Δ̂ = Δ + c (c twice the size at which the error-corrected
    certificate is ≤ 0) fall below it.

    False failure: DDSCBF-GP and the SCBF each ≤ 1.5e-3 if the certificate holds (one-sided 99.9% Wilson
    upper bounds over 3 levels). The CBF's shortfall (upper bound − certificate at the worst level, K = 500)
    was measured at −0.051 to −0.096 over seeds 0, 1, 2, 3, 5, 8, 13 (SD ≈ 0.013), so it holds with
    probability ≈ Φ(−4); the planted control's shortfall was −0.27 (seed 0), > 10 SDs. Total ≤ 4e-3."""
    (res,) = run_checks(["prob_bound_finite"], context=quick_ctx)
    by = {c.name: c for c in res.negative_controls}
    assert not by["cbf (noise ×10)"].passed, _brief(res)
    assert not by["Δ̂ = Δ + c (planted learning error) (noise ×10)"].passed, _brief(res)
    run = res.details["runs"]["noise ×10"]
    assert run["positive_control_passes"] and run["holds"]["scbf"], run["worst"]
    assert res.passed and res.conclusive and res.verdict == "pass", _brief(res)
    assert "pinned_noise" in res.details and "exits_via_box" in res.details


@pytest.mark.statistical
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::ddscbf_gp.errors.FitWarning")
def test_strict_certificate_on_the_band_where_the_hypothesis_holds(quick_ctx):
    """On all of C the pendulum's strict check stays gated (Proposition 1's hypothesis fails at the maximiser
    of h, where ∇h = 0, and at ×10 also near the boundary on the line L_g h = 0); the certificate is then
    judged on the band {0 < h < top} below the lowest failing grid point and the lowest visited fallback,
    at the largest noise of the scan with a band ≥ 20% of sup h (×5), over 3× the horizon. There DDSCBF-GP
    and the oracle SCBF meet h(x₀)/top and the planted learning error falls far below it (measured −0.26 at
    the worst level, seed 0). Under --quick's smaller data the plain CBF is within about one SE of the
    certificate (measured upper − certificate −0.01; −0.05 to −0.10 at full size on seeds 0–2), so the
    verdict may be inconclusive, never a fail. False failure ≤ 3e-3 (two one-sided 99.9% Wilson families
    over 3 levels); the planted control holding needs a > 10 SD deviation."""
    (res,) = run_checks(["prob_bound_strict"], context=quick_ctx)
    assert "maximiser of h" in res.details["full_C"]["gate_reason"], res.details["full_C"]
    assert res.details["verdict_from"] == "band", res.details["band"].get("why")
    band = res.details["band"]["run"]
    assert band["holds"]["ddscbf-gp"] and band["positive_control_passes"], band["worst"]
    assert not band["holds"]["Δ̂ = Δ + c (planted learning error)"], band["worst"]
    assert res.passed and res.verdict in ("pass", "inconclusive"), _brief(res)
    if res.verdict == "inconclusive":
        assert "cbf" in res.reason and not res.gate_reason, _brief(res)


@pytest.mark.statistical
def test_degree2_bound_on_the_wall(quick_ctx):
    """The degree-2 bound P[ψ̂ ≥ 0 on [0, T] until ψ̂ reaches λ] ≥ (ψ̂(x₀)/λ)e^{−α₂T} on the double-integrator
    wall (the pendulum has no degree-2 barrier, so only the wall runs; λ = 2ψ̂(x₀)): DDSCBF-GP and the oracle
    SCBF meet it and its h consequence (no path reaches h ≤ 0 while ψ̂ ≥ 0), the planted Δ̂_ψ + c fails the
    bound (measured 0 of 1 000 successes against a bound 0.11) and the planted Δ̂_h + c_h breaks the
    implication (≈ 600 paths).

    False failure ≤ 1e-3 per filter if the bound holds (one-sided Wilson at 99.95%, union over the ψ̂ and h
    rates); a control holding would need ≥ 20 successes where 0 were measured, or 0 implication violations
    where ~600 were (both > 10 SDs)."""
    (res,) = run_checks(["degree2_bound"], context=quick_ctx)
    (row,) = res.details["rows"]
    assert row["setting"] == "wall" and row["no_diffusion_in_h"]
    f = row["filters"]
    for name in ("ddscbf-gp", "scbf"):
        assert f[name]["holds"] and f[name]["h_holds"] and f[name]["implication_violations"] == 0, f[name]
    assert f["Δ̂_h + c_h"]["implication_violations"] > 0
    assert res.conclusive and res.verdict == "pass", _brief(res)
    assert {c.name for c in res.negative_controls} == {"Δ̂_ψ + c (wall:wall)", "Δ̂_h + c_h (wall:wall)"}


@pytest.mark.statistical
@pytest.mark.slow
def test_strict_gate_polynomial(quick_poly):
    """Proposition 1's hypothesis fails on ~20–30% of C of the polynomial system and almost every step
    falls back: the strict check must be inconclusive with that reason (deterministic given the fit;
    measured 20.6–30.2% of C and 98% of steps)."""
    (res,) = run_checks(["prob_bound_strict"], context=quick_poly)
    assert res.verdict == "inconclusive" and "Proposition 1's hypothesis" in res.gate_reason, _brief(res)


def test_verdict_mapping():
    """pass needs the real thing to pass and every control to fail; a holding control or a gate → inconclusive."""
    real = dict(name="x", statistic=0.0, bound=1.0, passed=True)
    fails, holds = Control("c", False, 2.0, 1.0), Control("d", True, 0.5, 1.0)
    assert CheckResult(**real, negative_controls=(fails,)).verdict == "pass"
    assert CheckResult(**real, negative_controls=(fails, holds)).verdict == "inconclusive"
    assert CheckResult(**real).verdict == "inconclusive"  # no control: never pass
    assert (
        CheckResult(**real, negative_controls=(fails,), gate_reason="hypothesis fails").verdict
        == "inconclusive"
    )
    assert CheckResult(**{**real, "passed": False}, negative_controls=(fails,)).verdict == "fail"
    # a failed hypothesis gate: the bound is not claimed, so even a shortfall is inconclusive, not a failure
    assert (
        CheckResult(**{**real, "passed": False}, negative_controls=(fails,), gate_reason="h").verdict
        == "inconclusive"
    )
    d = CheckResult(**real, negative_controls=(fails, holds)).to_dict()
    assert d["conclusive"] is False and d["verdict"] == "inconclusive" and "d" in d["reason"]
    assert d["negative_controls"][0] == {
        "name": "c",
        "passed": False,
        "statistic": 2.0,
        "bound": 1.0,
        "note": "",
    }
    back = CheckResult.from_dict(d)
    assert back.verdict == "inconclusive" and back.negative_controls == (fails, holds)


def test_streams_independent_per_system_and_check():
    """Child streams come from SeedSequence spawn keys: same (seed, system, check, task) → same numbers;
    another system, check or task → other numbers (the QV z-scores are no longer shared across systems)."""
    a, b = Context.build("pendulum", quick=True, seed=3), Context.build("polynomial-s010", quick=True, seed=3)
    assert a.seed_for("lln_l1", 0) == Context.build("pendulum", quick=True, seed=3).seed_for("lln_l1", 0)
    seeds = {
        a.seed_for("lln_l1", 0),
        b.seed_for("lln_l1", 0),
        a.seed_for("estimator_l1", 0),
        a.seed_for("lln_l1", 1),
        a.with_noise(10).seed_for("lln_l1", 0),
    }
    assert len(seeds) == 5
    assert a.stream("lln_l1", 0).spawn_key == (a.stream("x").spawn_key[0], a.stream("lln_l1").spawn_key[1], 0)


def test_verify_cli_json_and_record(tmp_path):
    runner = CliRunner()
    js, rrd = tmp_path / "v.json", tmp_path / "v.rrd"
    res = runner.invoke(
        app,
        [
            "verify",
            "pendulum",
            "--check",
            "lln_l1",
            "--check",
            "estimator_bias",
            "--quick",
            "--json",
            str(js),
            "--record",
            str(rrd),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["quick"] is True and data["seed"] == 0
    assert [c["name"] for c in data["checks"]] == ["lln_l1", "estimator_bias"]
    for c in data["checks"]:
        assert set(c) >= {
            "name",
            "statistic",
            "bound",
            "passed",
            "conclusive",
            "verdict",
            "negative_controls",
            "details",
        }
        assert c["negative_controls"] and all(not x["passed"] for x in c["negative_controls"])
    ents = read_entities(rrd)
    assert ents["/verification/lln_l1.point0/value"] == 4 and ents["/verification/lln_l1.point0/bound"] == 4
    assert verify_file(rrd)
    res = runner.invoke(app, ["verify", "--check", "nope", "--quick"])
    assert res.exit_code == 2 and "unknown" in res.output


def test_run_cli_record(tmp_path):
    runner = CliRunner()
    js, rrd = tmp_path / "r.json", tmp_path / "r.rrd"
    res = runner.invoke(
        app,
        [
            "run",
            str(_tiny_experiment(tmp_path)),
            "--json",
            str(js),
            "--record",
            str(rrd),
            "--record-trajectories",
            "4",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert set(data["methods"]) == {"cbf", "scbf", "ddscbf-nn", "ddscbf-gp"}
    for m in data["methods"].values():
        assert set(m) >= {"safe_rate", "ci95", "trajectories", "fallbacks", "mean_abs_u", "diff_vs_scbf"}
    ents = read_entities(rrd)
    steps = int(round(0.5 / 0.01)) + 1
    for method in data["methods"]:
        assert ents[f"/methods/{method}/h/0"] == steps
        assert f"/methods/{method}/phase" in ents
    assert "/world/safe_set" in ents and "/learning/gp/mean" in ents
    assert verify_file(rrd)


def _tiny_experiment(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(
        'name = "tiny"\nsystem = "pendulum"\nhorizon = 0.5\ntrajectories = 30\n'
        "[x0]\nh_min = 0.1\n[data]\npoints = 40\ndraws = 2000\n[gp]\nrestarts = 1\nmargin = 'lederer'\n[mlp]\nepochs = 50\n"
        "[filter]\nalpha = 0.1\n[paper]\nscbf = 92.0\n"
    )
    return p


def test_recording_logs_exits_and_fallbacks(tmp_path):
    """On the polynomial system L_g h = −2x₂² vanishes, so the CBF QP falls back: those steps and the exits
    appear as text events of the recording, one row each."""
    from ddscbf_gp.experiments import load_experiment, run_experiment
    from ddscbf_gp.recording import record_run

    exp = load_experiment("polynomial-s010").with_overrides(
        trajectories=40,
        horizon=2.0,
        methods=("cbf",),
        noise_scale=3.0,
        **{"data.points": 20, "data.draws": 200},
    )
    run = run_experiment(exp, record=40)
    res = run.results["cbf"]
    fallbacks = int(res.fallback_paths.sum())
    exits = int((res.exit_time < float("inf")).sum())
    assert fallbacks > 0 and exits > 0
    assert fallbacks == int(res.fallbacks.sum())
    path = record_run(run, tmp_path / "p.rrd")
    ents = read_entities(path)
    assert ents["/methods/cbf/events"] == fallbacks + exits
    assert verify_file(path)
