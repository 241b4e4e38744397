"""The report's plan (reports/build.py): the split between `make report` and `make study`, the reduced
data-efficiency sweep, and the critical path of build.json. No unit is computed here."""

from __future__ import annotations

import pytest

from reports.build import critical_path, efficiency_units, plan, with_study
from reports.cache import Unit


@pytest.fixture(scope="module")
def full():
    return plan("full"), plan("full", study=True)


def _by_key(specs):
    return {f"{s['stage']}/{s['id']}": s for s in specs}


def test_report_plan_leaves_the_long_units_to_the_study(full):
    """`make report` has no 10⁶-transition unit and its margin price runs at K = 1000; the study variants are
    exactly those, with the report unit's id where they replace one; the pinned units stay at K = 1000."""
    specs, long = full
    keys = _by_key(specs)
    assert not any(s.get("transitions") == 1_000_000 for s in specs)
    assert keys["logs/pendulum-x10-margin-price"]["trajectories"] == 1000
    assert all(s["config"]["trajectories"] == 1000 for k, s in keys.items() if k.startswith("pinned/"))
    lk = _by_key(long)
    assert set(lk) == {"logs/pendulum-x10-rollouts-1000000-sigma", "logs/pendulum-x10-margin-price"}
    assert lk["logs/pendulum-x10-margin-price"]["trajectories"] == 5000
    assert all(s["study"] for s in long)
    assert len(keys) == len(specs)  # ids unique


def test_study_variants_are_used_only_when_cached_or_computed(tmp_path, full):
    """A plain build keeps its reduced unit until the variant's cache entry exists; then it reads the variant
    (replacing the unit of the same id, or joining the plan); --study computes them all."""
    specs, long = full
    out, used = with_study(specs, long, tmp_path, compute=False)
    assert out == specs and not any(used.values())
    price = next(s for s in long if s["id"] == "pendulum-x10-margin-price")
    Unit(tmp_path, price).save({"seconds": 1.0})
    out, used = with_study(specs, long, tmp_path, compute=False)
    assert used == {"logs/pendulum-x10-margin-price": True, "logs/pendulum-x10-rollouts-1000000-sigma": False}
    assert _by_key(out)["logs/pendulum-x10-margin-price"]["trajectories"] == 5000 and len(out) == len(specs)
    out, used = with_study(specs, long, tmp_path, compute=True)
    assert all(used.values()) and len(out) == len(specs) + 1
    assert _by_key(out)["logs/pendulum-x10-rollouts-1000000-sigma"]["transitions"] == 1_000_000


def test_report_builds_a_reduced_data_efficiency_sweep():
    """The `efficiency` stage: one unit per task of reports/sweeps/data-efficiency-report.toml (12 at full size,
    4 at quick), unique ids, the sweep's own configs (K = 200, SCBF and DDSCBF-GP, budgets 10³ … 10⁶)."""
    full, quick = efficiency_units("full"), efficiency_units("quick")
    assert len(full) == 12 and len(quick) == 4
    assert len({u["id"] for u in full}) == 12
    assert {u["config"]["trajectories"] for u in full} == {200}
    assert {tuple(u["config"]["methods"]) for u in full} == {("scbf", "ddscbf-gp")}
    budgets = sorted({u["config"]["data"]["points"] * u["config"]["data"]["draws"] for u in full})
    assert budgets == [1_000, 10_000, 100_000, 1_000_000]
    seeds = {u["config"]["seed"] for u in full}
    assert len(seeds) == 3  # spawned replicate seeds, shared across budgets
    assert sum(s["stage"] == "efficiency" for s in plan("quick")) == 4


def test_report_plan_has_the_mismatch_stage_and_drift_coverage_only_there(full):
    """The `mismatch` stage: one unit per pendulum-mismatch experiment (Algorithm-1 data with the figure, logs), at
    K = 1000 and the experiments' own data at full size, the size's K and reduced data at quick; drift_coverage is
    planned on pendulum-mismatch only (inconclusive by design where f is the plant's), and no other check runs there."""
    from reports.build import COST, MISMATCH, VERIFY, cost

    specs, _ = full
    keys = _by_key(specs)
    assert MISMATCH == ("pendulum-mismatch", "pendulum-mismatch-logs")
    mis = {k: s for k, s in keys.items() if s["stage"] == "mismatch"}
    assert set(mis) == {f"mismatch/{name}" for name in MISMATCH}
    alg1, logs = mis["mismatch/pendulum-mismatch"], mis["mismatch/pendulum-mismatch-logs"]
    assert alg1["figure"] and not logs["figure"]
    assert alg1["config"]["data"]["source"] == "algorithm1" and logs["config"]["data"]["source"] == "rollouts"
    assert alg1["config"]["data"]["points"] * alg1["config"]["data"]["draws"] == 10_000_000
    assert logs["config"]["data"]["transitions"] == 100_000
    for s in mis.values():
        assert s["config"]["trajectories"] == 1000 and s["config"]["gp"]["drift"] == "learn"
        assert "oracle" in s["config"]["methods"] and "scbf" in s["config"]["methods"]
        assert f"mismatch/{s['id']}" in COST and cost(s) == COST[f"mismatch/{s['id']}"]
    quick = {s["id"]: s for s in plan("quick") if s["stage"] == "mismatch"}
    assert set(quick) == set(MISMATCH)
    assert {s["config"]["trajectories"] for s in quick.values()} == {100}
    assert quick["pendulum-mismatch"]["config"]["data"]["points"] == 60
    assert quick["pendulum-mismatch-logs"]["config"]["data"]["transitions"] == 10_000
    verify = [s for s in specs if s["stage"] == "verify"]
    drift = [s for s in verify if s["check"] == "drift_coverage"]
    assert [s["experiment"] for s in drift] == ["pendulum-mismatch", "pendulum-mismatch-noisy"]
    assert {s["experiment"] for s in verify if s["check"] not in ("drift_coverage", "degree2_bound")} == set(
        VERIFY
    )
    # the full build runs the degree-2 bound on obstacles (its discs and the wall), the quick build on VERIFY (the wall)
    assert [s["experiment"] for s in verify if s["check"] == "degree2_bound"] == ["obstacles"]
    assert {s["experiment"] for s in plan("quick") if s.get("check") == "degree2_bound"} <= set(VERIFY)
    assert "verify/drift_coverage" in COST


def test_critical_path_is_the_chain_of_the_worker_that_finished_last():
    units = {
        "a/1": {
            "status": "computed",
            "wall_seconds": 10.0,
            "cpu_seconds": 9.0,
            "worker": "w1",
            "start": 1,
            "end": 11,
        },
        "a/2": {
            "status": "computed",
            "wall_seconds": 4.0,
            "cpu_seconds": 4.0,
            "worker": "w2",
            "start": 1,
            "end": 5,
        },
        "a/3": {
            "status": "computed",
            "wall_seconds": 8.0,
            "cpu_seconds": 7.0,
            "worker": "w2",
            "start": 5,
            "end": 13,
        },
        "b/1": {"status": "cached", "wall_seconds": 30.0, "cpu_seconds": 20.0, "worker": "w9"},
    }
    cp = critical_path(units, jobs=2)
    assert cp["chain"] == ["a/2", "a/3"] and cp["chain_end_seconds"] == 13
    assert cp["chain_compute_seconds"] == 12.0 and cp["startup_seconds"] == 1
    assert cp["longest_unit"] == "b/1" and cp["total_compute_seconds"] == 52.0
    assert cp["lower_bound_seconds"] == 30.0  # max(longest, 52 / 2)
    assert critical_path(units, jobs=1)["lower_bound_seconds"] == 52.0
