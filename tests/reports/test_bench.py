"""The bench harness (reports/bench/__init__.py): structure of bench.json only — never speed (that lives in bench.json)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ddscbf_gp.data.cells import REFINE_GROWTH
from reports import bench

ROOT = Path(__file__).resolve().parents[2]


def _positive_finite(v, where: str) -> None:
    assert isinstance(v, (int, float)) and not isinstance(v, bool), f"{where}: {v!r} is not a number"
    assert math.isfinite(v) and v > 0, f"{where}: {v!r} is not a positive finite number"


def _check_timing(t: dict, where: str) -> None:
    for key in ("median", "min", "max"):
        _positive_finite(t[key], f"{where}.{key}")
    assert t["min"] <= t["median"] <= t["max"], where
    assert isinstance(t["repeats"], int) and t["repeats"] >= 1, where
    assert len(t["all"]) == t["repeats"], where
    for i, x in enumerate(t["all"]):
        _positive_finite(x, f"{where}.all[{i}]")


def _timings(obj, path=""):
    """Every ``timing`` dict (a mapping with median/min/max/repeats) anywhere in the result."""
    if isinstance(obj, dict):
        if {"median", "min", "max", "repeats", "all"} <= obj.keys():
            yield path, obj
            return
        for k, v in obj.items():
            yield from _timings(v, f"{path}.{k}")


def test_timed_median_and_last_result():
    calls = []
    stats, out = bench.timed(lambda: calls.append(1) or len(calls), repeats=5, warmup=2)
    assert out == 7 and len(calls) == 7
    assert stats["repeats"] == 5 and stats["warmup"] == 2 and len(stats["all"]) == 5
    assert stats["median"] == sorted(stats["all"])[2]


@pytest.mark.slow
def test_quick_bench_writes_complete_json(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, "-m", "reports.bench", "--quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "stage" in proc.stdout and "met" in proc.stdout  # the rich table
    d = json.loads(out.read_text())

    assert list(d) == list(bench.TOP_LEVEL_KEYS)
    assert d["provenance"]["bench"]["quick"] is True
    assert "versions" in d["provenance"] and "git" in d["provenance"]

    c = d["collect"]
    for k in ("seconds", "baseline_seconds", "ratio"):
        _positive_finite(c[k], f"collect.{k}")

    g = d["gp"]
    assert len(g["fit_seconds"]) == 4
    for N, s in g["fit_seconds"].items():
        assert int(N) > 0
        _positive_finite(s, f"gp.fit_seconds[{N}]")
    assert {g["fit"][N]["path"] for N in g["fit_seconds"]} == {"exact", "sparse"}  # both paths exercised
    _positive_finite(g["predict_ms_1000"], "gp.predict_ms_1000")

    for k in ("exact_us_per_state", "piqp_us_per_state", "cvxpy_us_per_state"):
        _positive_finite(d["qp"][k], f"qp.{k}")
    for k, v in d["qp"]["ratios"].items():
        _positive_finite(v, f"qp.ratios.{k}")

    for k in ("seconds", "vs_piqp", "vs_cvxpy"):
        _positive_finite(d["closed_loop"][k], f"closed_loop.{k}")

    for part, xs in (("trajectories", "K"), ("dimension", "n")):
        s = d["scaling"][part]
        assert len(s[xs]) == len(s["seconds"]) == 3
        for i, v in enumerate(s["seconds"]):
            _positive_finite(v, f"scaling.{part}.seconds[{i}]")
        assert math.isfinite(s["exponent"]["slope"]) and math.isfinite(s["exponent"]["stderr"])

    lat = d["latency"]
    for k in (
        "cbf_b1_us",
        "ddscbf_gp_b1_us",
        "cbf_b1000_us_per_state",
        "ddscbf_gp_b1000_us_per_state",
        "old_cbf_b1_us",
        "old_ddscbf_gp_b1_us",
    ):
        _positive_finite(lat[k], f"latency.{k}")
    for k in ("cbf", "ddscbf_gp"):  # the single-state path gives the batched path's inputs
        assert lat[f"{k}_max_abs_u_difference_b1_vs_batched"] <= 1e-9
    sg = d["sigma"]
    assert list(sg["fit_seconds"]) == [str(M) for M in sg["transitions"]] and sg["predict_points"] == 1000
    assert all(0 < sg["cells"][M] <= REFINE_GROWTH * 8**2 for M in sg["cells"])  # 8² cells, refined ≤ 2×
    dr = d["drift"]
    for k in ("drift_over_delta",):
        _positive_finite(dr["algorithm1"][k], f"drift.algorithm1.{k}")
    _positive_finite(dr["log"]["drift_over_sigma"], "drift.log.drift_over_sigma")
    for k in ("drift_cost_ratio_batched", "drift_cost_ratio_shield_b1"):
        _positive_finite(dr["filter"][k], f"drift.filter.{k}")
    sw = d["sweep"]
    assert set(sw["workers"]) == {"1", "2"} and all(
        w["computed"] == sw["points"] for w in sw["workers"].values()
    )
    for w in sw["workers"].values():
        _positive_finite(w["wall_seconds"], "sweep.wall_seconds")
    _positive_finite(sw["speedup"], "sweep.speedup")
    mc = d["multi_constraint"]
    labels = {"exact_m1", "piqp_m1", "piqp_m2", "piqp_m5", "enum_m1", "enum_m2", "enum_m5"}
    assert set(mc["per_state_us"]) == labels and set(mc["split_us"]) == labels
    for k, v in mc["split_us"].items():
        _positive_finite(v["constraints"], f"multi_constraint.split_us.{k}.constraints")
        _positive_finite(v["qp"], f"multi_constraint.split_us.{k}.qp")
    for k, v in mc["per_state_us"].items():
        _positive_finite(v, f"multi_constraint.per_state_us.{k}")
    assert mc["ratio_to_exact_m1"]["exact_m1"] == 1.0

    m = d["machine"]
    for k in ("cpu_count", "torch_threads", "platform", "blas_env"):
        assert k in m
    assert m["torch_threads"] == 1

    for opt in ("adam", "lbfgs"):  # old and new exact-fit optimiser on the same data, with their MLLs
        o = g["optimizers"][opt]
        assert set(o["fit_seconds"]) == set(o["fit_mll"]) == {"40", "80"}
        for N in o["fit_seconds"]:
            _positive_finite(o["fit_seconds"][N], f"gp.optimizers.{opt}.fit_seconds[{N}]")
            assert math.isfinite(o["fit_mll"][N])
    expected = {
        "collect.ratio",
        "gp.fit_seconds_5000",
        "gp.fit_seconds_40",
        "gp.fit_seconds_80",
        "gp.fit_mll_gain",
        "gp.predict_ms_1000",
        "closed_loop.seconds",
        "closed_loop.vs_piqp",
        "closed_loop.vs_cvxpy",
        "latency.ddscbf_gp_b1_us",
        "latency.cbf_b1_us",
        "band.shield_b1000_us_per_state",
    }
    assert set(d["targets"]) == expected
    for k, t in d["targets"].items():
        if k == "gp.fit_mll_gain":  # a difference of log-likelihoods: any finite sign
            assert math.isfinite(t["value"]) and isinstance(t["met"], bool)
            continue
        _positive_finite(t["value"], f"targets.{k}.value")
        assert isinstance(t["met"], bool) and t["target"].startswith(("<=", ">="))

    b = d["budget"]  # the report's budget: before/after of one run, and their results equal
    assert b["verify_context"]["identical"] is True and len(b["verify_context"]["checks"]) == 2
    assert b["psi_hessian"]["max_rel_difference"] < 1e-10
    assert "wall_seconds" not in b["report"]  # no report build at the quick bench size
    found = list(_timings(d))
    assert len(found) >= 15
    for where, t in found:
        _check_timing(t, where)
        # a single repeat is allowed only where the JSON says so (the slow GP fits)
        if t["repeats"] < 5 and where.startswith(".sigma.fit_seconds."):
            assert d["sigma"]["single_repeat"] is True  # one timed Σ-mode fit per log size, said in the JSON
            continue
        if t["repeats"] < 5 and where.startswith(".band.construct_seconds."):
            continue  # one timed construction per band variant (seconds each), like the Σ-mode fits
        if t["repeats"] < 5 and (where.startswith(".drift.algorithm1.") or where.startswith(".drift.log.")):
            assert d["drift"]["fit_repeats_note"], (
                where
            )  # the drift/Δ/Σ fits: few timed fits, said in the JSON
            continue
        if t["repeats"] < 5:
            assert where.startswith(".gp.fit.") and where.endswith(".timing"), where
            N = where.split(".")[3]
            if ".optimizers." in where:
                assert g["fit"][N]["optimizers"][where.split(".")[5]]["single_repeat"] is True
            else:
                assert g["fit"][N]["single_repeat"] is True

    assert len(bench.table_rows(d)) >= 20
