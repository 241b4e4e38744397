"""Several barriers: one Σ model for several barriers (and ψ), slack mode from TOML, recordings of multi-barrier runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ddscbf_gp.errors import ConfigError
from ddscbf_gp.experiments import experiment_from_dict, load_experiment, nominal_controller, run_experiment
from ddscbf_gp.filters import make_filter, oracle_terms
from ddscbf_gp.systems import load_system

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"data.points": 60, "data.draws": 4000, "gp.restarts": 1, "gp.target": "sigma"}


@pytest.fixture(scope="module")
def sigma_fit():
    from ddscbf_gp.experiments.sigma import fit_sigma_barrier_terms

    exp = load_experiment("obstacles").with_overrides(**SMALL)
    system = load_system(exp.system, noise_scale=exp.noise_scale)
    learners: list = []
    terms, summary = fit_sigma_barrier_terms(exp, system, learners=learners)
    return exp, system, terms, summary, learners


def _excess(system, exp, terms, scale: float) -> dict[str, float]:
    """max over the margin grid of |Δ − Δ̂| − scale·m(x), per barrier h_j and per learned ψ̂_j."""
    filt = make_filter("ddscbf-gp", system, nominal_controller(exp, system), exp.filter, learned=terms)
    x = system.margin_grid(seed=exp.seed)
    out = {}
    for spec, t in zip(system.barriers, terms, strict=True):
        oracle = oracle_terms(system, spec)
        est, m = t.first(x)
        out[spec.name] = float(((oracle.first(x)[0] - est).abs() - scale * m).max())
        if spec.degree == 2:
            psi = filt.psi(spec, t)
            est2, m2 = t.second(x, psi)
            out[f"{spec.name}.psi"] = float(((oracle.second(x, psi)[0] - est2).abs() - scale * m2).max())
    return out


def test_sigma_margin_covers_every_barrier_and_psi_uniformly(sigma_fit):
    """One Σ model (a GP per entry, Lederer bounds at δ/10 each) bounds |Δ_h − Δ̂_h| at all 4000 grid points of C
    for all 6 barriers and |Δ_ψ̂ − Δ̂_ψ̂| for both learned ψ̂ (max excess ≤ 0). Negative control: the same check
    with the margin ÷ 30 fails (so the check can fail); it fails for the speed faces, whose Itô term dominates.

    Seeded (seed 0). False-failure probability ≤ δ = 0.05 by the union bound (the event that every entry's
    bound holds); the margins are conservative, the measured excess is far below 0.
    """
    exp, system, terms, _, _ = sigma_fit
    full = _excess(system, exp, terms, 1.0)
    assert len(full) == 8
    assert max(full.values()) <= 0, full
    control = _excess(system, exp, terms, 1 / 30)
    assert max(control[k] for k in control if k.startswith("speed")) > 0, control


def test_sigma_summary_states_one_union_bound(sigma_fit):
    """The Σ path splits δ over the learned entries once (not over barriers): confidence_delta_each = δ/E."""
    exp, system, _, summary, _ = sigma_fit
    E = len(summary["sigma_fit"]["learned_entries"])
    assert E == 10 and summary["target"] == "sigma"
    assert summary["confidence_delta_each"] == pytest.approx(exp.gp.delta / E)
    assert all(f"ddscbf-gp:{s.name}" in summary for s in system.barriers)


def _raw(**filter_kw) -> dict:
    return {"name": "t", "system": "obstacles", "filter": {"qp": "piqp", **filter_kw}}


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"slack": "soft"}, "filter.slack"),
        ({"slack_weight": -1.0}, "filter.slack_weight"),
        ({"slack_weight": 0.0}, "filter.slack_weight"),
    ],
)
def test_slack_mode_validated_with_the_key(kw, key):
    import re

    with pytest.raises(ConfigError, match="^" + re.escape(key) + ": got"):
        experiment_from_dict(_raw(**kw))
    assert experiment_from_dict(_raw(slack="elastic")).filter.slack == "elastic"


def test_slack_on_single_barrier_filter_is_refused():
    from ddscbf_gp.filters import FilterConfig, make_filter

    system = load_system("pendulum")
    with pytest.raises(ConfigError, match="filter.slack: 'elastic' is for systems with several barriers"):
        make_filter("cbf", system, system.nominal, FilterConfig(slack="elastic"))


def _short(**over):
    return load_experiment("obstacles").with_overrides(
        trajectories=12, horizon=2.0, methods=("cbf", "scbf"), noise_scale=4.0, **over
    )


def test_elastic_mode_from_toml_reports_slacks_per_constraint():
    """``[filter] slack = "elastic"`` reaches the filter and the run summary reports slacks per constraint.
    Catches the key being parsed but not passed on (then no ``slack_active``/``slack_max`` in the JSON)."""
    exp = _short()
    exp = exp.with_overrides(filter=type(exp.filter)(**{**exp.filter.to_dict(), "slack": "elastic"}))
    s = run_experiment(exp).summary()
    names = [b["name"] for b in s["barriers"]]
    for m in ("cbf", "scbf"):
        f = s["methods"][m]["filter"]
        assert list(f["slack_active"]) == names and list(f["slack_max"]) == names
        assert all(v >= 0 for v in f["slack_max"].values())
    assert s["config"]["filter"]["slack"] == "elastic"
    plain = run_experiment(_short()).summary()
    assert "slack_active" not in plain["methods"]["cbf"]["filter"]


def test_record_run_of_barriers_writes_a_valid_recording(tmp_path):
    from ddscbf_gp.recording import read_entities, record_run, verify_file
    from ddscbf_gp.recording.barriers import plane_boundaries

    run = run_experiment(_short(), record=5)
    path = record_run(run, tmp_path / "o.rrd", max_trajectories=4)
    ents = read_entities(path)
    for e in (
        "/world/safe_set",
        "/world/goal",
        "/methods/cbf/phase",
        "/methods/scbf/phase",
        "/methods/cbf/h/3",
    ):
        assert e in ents, sorted(ents)[:20]
    assert "/methods/cbf/h/4" not in ents
    assert verify_file(path)
    disc = plane_boundaries(run.system)
    assert set(disc) == {"disc1", "disc2"}  # the speed faces do not live in the x–y plane
    spec = run.system.barriers[0]
    pts = torch.as_tensor(disc["disc1"][~torch.isnan(torch.as_tensor(disc["disc1"][:, 0])).numpy()])
    x = torch.zeros(pts.shape[0], 4, dtype=torch.float64)
    x[:, :2] = pts
    assert float(spec.h(x).abs().max()) < 2e-3  # on the circle |p − c| = r (241² grid)


def test_cli_run_obstacles_with_record(tmp_path):
    """``ddscbf-gp run obstacles --record`` used to refuse; now it writes the recording and the JSON."""
    toml = (ROOT / "ddscbf_gp/experiments/obstacles.toml").read_text()
    toml = toml.replace("horizon = 8.0", "horizon = 1.0").replace(
        'methods = ["cbf", "scbf", "ddscbf-nn", "ddscbf-gp"]', 'methods = ["cbf", "scbf"]'
    )
    (tmp_path / "o.toml").write_text(toml)
    proc = subprocess.run(
        [sys.executable, "-m", "ddscbf_gp.cli", "run", str(tmp_path / "o.toml"), "--trajectories", "6",
         "--record", str(tmp_path / "o.rrd"), "--record-trajectories", "3", "--json", str(tmp_path / "o.json")],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (tmp_path / "o.rrd").stat().st_size > 0
    s = json.loads((tmp_path / "o.json").read_text())
    assert set(s["methods"]) == {"cbf", "scbf"} and "first_violated" in s["methods"]["cbf"]


def test_psi_hessian_closed_form_matches_autograd(sigma_fit):
    """The closed-form ∇²ψ̂ of the Σ path (RBF GP-mean Hessians, experiments/sigma.py) equals autograd's
    double backward through ψ̂ to 1e-9 at 300 states. Catches a dropped chain-rule factor 1/x_width² or a wrong
    sign of the −D term (errors of the size of ∇²μ itself)."""
    from ddscbf_gp.barriers import Barrier

    exp, system, terms, _, learners = sigma_fit
    filt = make_filter("ddscbf-gp", system, nominal_controller(exp, system), exp.filter, learned=terms)
    x = system.barrier.sample(300, torch.Generator().manual_seed(3))
    for spec, t, (_, model) in zip(system.barriers, terms, learners, strict=True):
        if spec.degree != 2:
            continue
        psi = filt.psi(spec, t)
        fast = model.barrier.hessian(x)
        auto = Barrier(psi, domain=system.dynamics.domain).autograd(x).hess
        assert float((fast - auto).abs().max()) <= 1e-9 * (1 + float(auto.abs().max()))


@pytest.mark.parametrize(
    "line, key",
    [
        ('slack = "soft"', "filter.slack: got 'soft'"),
        ("slack_weight = -3.0", "filter.slack_weight: got -3.0"),
    ],
)
def test_cli_bad_slack_is_one_error_line(tmp_path, line, key):
    """A bad slack setting in the TOML: exit ≠ 0, exactly one ``error:`` line naming the key, no traceback."""
    toml = (ROOT / "ddscbf_gp/experiments/obstacles.toml").read_text()
    toml = (
        toml.replace('slack = "none"', line)
        if "slack =" in line
        else toml.replace("slack_weight = 1e4", line)
    )
    (tmp_path / "bad.toml").write_text(toml)
    proc = subprocess.run(
        [sys.executable, "-m", "ddscbf_gp.cli", "run", str(tmp_path / "bad.toml")],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "Traceback" not in out
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and key in errors[0], out[-1000:]


def test_obstacles_from_a_log_runs_every_barrier_through_one_sigma_model():
    """The runner's barrier branch takes trajectory logs: one Σ model from the log's cells serves both discs
    (degree 2) and the speed faces, the summary names the log and the skipped MLP. Catches a log run of a
    system with barriers falling back to the composite min_j h_j as one degree-1 barrier (then no
    per-barrier ``first_violated``/``filter`` entries), and Δ-mode from logs being accepted silently."""
    exp = load_experiment("obstacles").with_overrides(
        methods=("cbf", "ddscbf-gp", "ddscbf-nn"),
        trajectories=6,
        horizon=1.0,
        noise_scale=4.0,
        **{"data.source": "rollouts", "data.max_cells": 150},
    )
    s = run_experiment(exp).summary()
    names = [b["name"] for b in s["barriers"]]
    assert set(s["methods"]) == {"cbf", "ddscbf-gp"}
    assert list(s["methods"]["ddscbf-gp"]["filter"]["fallback_by_constraint"]) == names
    assert s["models"]["target"] == "sigma" and s["models"]["source"]["log"] == "rollouts"
    assert s["logged"]["skipped_methods"] == ["ddscbf-nn"]
    assert all(f"ddscbf-gp:{n}" in s["models"] for n in names)
    with pytest.raises(ConfigError, match="gp.target"):
        run_experiment(exp.with_overrides(**{"gp.target": "delta"}))
