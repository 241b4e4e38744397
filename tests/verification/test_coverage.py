"""The coverage checks of the learned margins in their --quick form (statistical): ``gp_coverage`` (Lederer and
the band on Algorithm-1 data) and ``sigma_coverage`` (Σ models from logs), each with its controls. A file of its
own so that the test workers share the load (``--dist loadfile``)."""

import pytest

from verification import run_checks


def _brief(res):
    return {k: v for k, v in res.to_dict().items() if k != "details"}


@pytest.mark.statistical
@pytest.mark.slow
@pytest.mark.parametrize("system", ["pendulum", "polynomial-s010"])
def test_gp_coverage_uniform_and_mutations(quick_ctx, quick_poly, system):
    """The Lederer margin covers |Δ − μ| at every grid point and along the local search (max excess ≤ 0) on
    QV data and on paper-estimator data of both pinned systems, and the band covers μ − Δ on QV data with
    the max standardised error inside its posterior-sample distribution; ÷30, 0 and (paper data) the margin
    without its bias term all leave points uncovered.

    False-failure probability ≤ 2δ + δ₁ ≈ 0.15 under the GP-sample assumption per system; Δ is a fixed
    function here and the outcome is decided by the model, not by chance: it is the regression test of the
    uniform bounds. The plausible defects (Lederer's √β without its covering number, the band's c ÷ 1.15, the
    pointwise 1.645·sd band) are covered on these smooth Δ's — the fitted posterior is conservative there
    (the standardised error sits low in its posterior distribution) — so the verdict must then say
    *inconclusive*: this test pins that honesty (a pass only when every control fails)."""
    ctx = quick_ctx if system == "pendulum" else quick_poly
    (res,) = run_checks(["gp_coverage"], context=ctx)
    for data, per in res.details["per_data"].items():
        assert per["lederer"]["max_excess"] <= 0, (system, data, per["lederer"]["max_excess"])
        assert res.details["grid_points"] >= 10_000
    qv = res.details["per_data"][ctx.experiment.data.estimator]
    assert qv["band"]["max_excess"] <= 0 and qv["max_standardised_error"]["passed"], qv["band"]
    assert res.passed, _brief(res)
    by_name = {c.name: c for c in res.negative_controls}
    for name in (
        "Lederer margin ÷ 30 (quadratic_variation data)",
        "margin 0 (quadratic_variation data)",
        "Lederer margin without its bias term (paper data)",
    ):
        assert not by_name[name].passed, (name, by_name[name])
    assert {
        "band c ÷ 1.15 (quadratic_variation data)",
        "Lederer √β without its covering number (quadratic_variation data)",
        "pointwise 1.645·sd band (heuristic) (quadratic_variation data)",
    } <= set(by_name)
    holds = [c.name for c in res.negative_controls if c.passed]
    assert res.verdict == ("inconclusive" if holds else "pass"), (res.verdict, holds)


@pytest.mark.statistical
@pytest.mark.parametrize("system", ["pendulum", "polynomial-s010"])
def test_sigma_coverage_on_logs_and_mutations(quick_ctx, quick_poly, system):
    """The Σ model fitted on 10⁴ rollout-logged transitions (no resets) covers |Δ_h − Δ̂_h| at every grid point
    and along the local search, for the system's barrier and a second barrier it never saw; a wrong
    noise_structure and the margin 0 leave points uncovered on every seed.

    False-failure probability ≤ δ = 0.05 per system under Lederer's assumption (each entry of Σ a GP
    sample); Σ is a fixed function here. Measured (seed 0, 10⁴ transitions): max excess −1.6e-5 (pendulum),
    −1.6e-4 (polynomial-s010). The plausible defects of the fit (no plug-in upper value / cell correction /
    refinement; no basis) are still covered by the loose Lederer margin on both systems, and so is the margin
    ÷ 30 on polynomial-s010 (tightness ≈ 0.02–0.03): the verdict is then *inconclusive*, which is what the
    check must say when a plausible defect passes it — this test pins that honesty: a pass only when every
    control fails."""
    ctx = quick_ctx if system == "pendulum" else quick_poly
    (res,) = run_checks(["sigma_coverage"], context=ctx)
    per = res.details["per_transitions"]["10000"]
    assert per["h"]["max_excess"] <= 0 and per["h2"]["max_excess"] <= 0, per
    assert res.details["grid_points"] >= 10_000
    assert res.passed and res.verdict in ("pass", "inconclusive"), _brief(res)
    names = {c.name for c in res.negative_controls}
    assert any(n.startswith("noise_structure") for n in names) and len(names) == 10, names
    by = {c.name: c for c in res.negative_controls}
    for name, c in by.items():
        if name.startswith(("noise_structure", "margin 0")):
            assert not c.passed, c  # the gross defects are caught on every seed
    held = {n for n, c in by.items() if c.passed}
    assert res.conclusive == (not held) and (res.verdict == "pass") == (not held), _brief(res)
    if held:
        assert held <= {n for n in names if n.startswith(("margin ÷ 30", "no plug-in", "basis = none"))}, held
