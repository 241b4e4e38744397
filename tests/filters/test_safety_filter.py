"""Safety filters, nominal controllers, closed-loop Monte Carlo and experiment files."""

import json

import numpy as np
import pytest
import torch

from ddscbf_gp import ConfigError, DomainError, ShapeError, load_system
from ddscbf_gp.controllers import clf_qp, linear_feedback
from ddscbf_gp.experiments import PINNED, experiment_from_dict, load_experiment, run_experiment
from ddscbf_gp.filters import FilterConfig, make_filter
from ddscbf_gp.montecarlo import rollout
from ddscbf_gp.sde import make_generator
from ddscbf_gp.systems.polynomial import clf_nominal


def _small(name="pendulum", **kw):
    exp = load_experiment(name)
    return exp.with_overrides(
        trajectories=60,
        horizon=1.0,
        **{"data.points": 40, "data.draws": 4000, "mlp.epochs": 50, "gp.restarts": 1},
        **kw,
    )


@pytest.fixture(scope="module")
def small_run():
    return run_experiment(_small())


def test_small_closed_loop_every_method(small_run):
    s = small_run.summary()
    assert set(s["methods"]) == {"cbf", "scbf", "ddscbf-nn", "ddscbf-gp"}
    for m in s["methods"].values():
        assert 0 <= m["ci95"][0] <= m["safe_rate"] <= m["ci95"][1] <= 1 and m["trajectories"] == 60
        lo, est, hi = m["diff_vs_scbf"][1], m["diff_vs_scbf"][0], m["diff_vs_scbf"][2]
        assert lo <= est <= hi
    json.dumps(s)


def test_same_seed_identical_results():
    a = run_experiment(_small(methods=("cbf", "scbf"))).summary()
    b = run_experiment(_small(methods=("cbf", "scbf"))).summary()
    for k in ("provenance", "seconds", "timings"):
        a.pop(k), b.pop(k)
    a["gp"].pop("fit_seconds"), b["gp"].pop("fit_seconds")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_common_random_numbers_pair_methods():
    """With Δ̂ ≡ Δ the DDSCBF filter is the SCBF filter: identical inputs, identical noise → identical flags."""
    s = load_system("pendulum", noise_scale=10.0)
    x0 = s.barrier.sample(200, make_generator(0), h_min=0.05)

    class Oracle:
        def predict(self, x):
            from ddscbf_gp.learners import Prediction

            return Prediction(mean=s.oracle.delta(x, s.barrier), sd=None)

    f1 = make_filter("scbf", s, s.nominal)
    f2 = make_filter("ddscbf-nn", s, s.nominal, model=Oracle())
    r1 = rollout(s, f1, x0, dt=0.01, horizon=2.0, seed=3)
    r2 = rollout(s, f2, x0, dt=0.01, horizon=2.0, seed=3)
    assert np.array_equal(r1.safe, r2.safe) and np.array_equal(r1.final_state, r2.final_state)


def test_piqp_and_exact_same_flags():
    s = load_system("polynomial", noise_scale=3.0)
    x0 = s.barrier.sample(40, make_generator(1), h_min=0.1)
    out = {}
    for qp in ("exact", "piqp"):
        f = make_filter("cbf", s, s.nominal, FilterConfig(alpha=1.0, qp=qp))
        out[qp] = rollout(s, f, x0, dt=0.01, horizon=1.0, seed=5)
    assert np.array_equal(out["exact"].safe, out["piqp"].safe)
    assert np.allclose(out["exact"].final_state, out["piqp"].final_state, atol=1e-6)


def test_filter_keeps_the_deterministic_system_safe():
    s = load_system("pendulum", noise_scale=0.0)
    x0 = s.barrier.sample(100, make_generator(2), h_min=0.05)
    r = rollout(s, make_filter("cbf", s, s.nominal), x0, dt=0.01, horizon=3.0, seed=0, noise=False)
    assert r.safe.all()
    r0 = rollout(
        s, lambda x: s.dynamics.inputs.clip(s.nominal(x)), x0, dt=0.01, horizon=3.0, seed=0, noise=False
    )
    assert not r0.safe.all()


def test_strict_mode_and_fallback_counting():
    s = load_system("polynomial")
    x0 = s.barrier.sample(50, make_generator(3), h_min=0.2)
    f = make_filter("cbf", s, s.nominal, FilterConfig(mode="strict", epsilon=0.5))
    act = f(x0)
    a, c = f.constraints(x0)
    assert act.u.shape == (50, 1)
    # where the strict condition cannot be met in U the most-safe input (box vertex maximising c u) is applied
    feasible = (a[:, 0] + (c[:, 0].abs() * 5).sum(-1)) >= 0
    assert feasible.any() and (~feasible).any()  # both cases are exercised
    assert torch.equal(act.fallback, ~feasible)
    assert torch.allclose(act.u[~feasible], 5.0 * torch.sign(c[~feasible, 0]) + (c[~feasible, 0] == 0) * 0.0)


def test_clf_qp_matches_closed_form_min_norm_law():
    s = load_system("polynomial")
    x = s.barrier.sample(500, make_generator(4))
    ctrl = clf_qp(lambda z: (z * z).sum(-1), s.dynamics.f, s.dynamics.g, inputs=s.dynamics.inputs, gamma=1.0)
    assert torch.allclose(ctrl(x), clf_nominal(x), atol=1e-9)


def test_linear_feedback_is_pendulum_law():
    s = load_system("pendulum")
    x = s.barrier.sample(10, make_generator(5))
    ctrl = linear_feedback([[0.75 * 1.0 * 10.0 * 0.7, 0.0]], inputs=s.dynamics.inputs)
    assert torch.allclose(ctrl(x), s.nominal(x))


# -- bad input -------------------------------------------------------------------------------------


def test_bad_alpha_and_R():
    with pytest.raises(ConfigError, match="alpha: got 0"):
        FilterConfig(alpha=0.0)
    with pytest.raises(ConfigError, match="alpha"):
        FilterConfig(alpha=-1.0)
    s = load_system("pendulum")
    with pytest.raises(ConfigError, match="R"):
        make_filter("cbf", s, s.nominal, FilterConfig(R=((-1.0,),)))


def test_bad_nominal_controllers():
    s = load_system("pendulum")
    x0 = s.barrier.sample(5, make_generator(6), h_min=0.1)
    f = make_filter("cbf", s, lambda x: torch.zeros(x.shape[0], 2, dtype=x.dtype))
    with pytest.raises(
        ShapeError, match=r"nominal controller output u: got shape \(5, 2\), expected \(5, 1\)"
    ):
        f(x0)
    f = make_filter("cbf", s, lambda x: torch.full((x.shape[0], 1), float("nan"), dtype=x.dtype))
    with pytest.raises(DomainError, match="nominal controller output u: 5 non-finite"):
        f(x0)
    with pytest.raises(ConfigError, match="method: got 'sbcf'"):
        make_filter("sbcf", s, s.nominal)


def test_experiment_file_errors(tmp_path):
    with pytest.raises(
        ConfigError, match=r"unknown key 'trajectores' \(did you mean 'trajectories'\?\); valid keys are"
    ):
        experiment_from_dict({"name": "x", "system": "pendulum", "trajectores": 10})
    with pytest.raises(ConfigError, match=r"\[filter\]: unknown key 'alhpa' \(did you mean 'alpha'\?\)"):
        experiment_from_dict({"name": "x", "system": "pendulum", "filter": {"alhpa": 1}})
    p = tmp_path / "e.toml"
    p.write_text('name = "u"\nsystem = "my_sys.py:make"\n[data]\nestimatr = "paper"\n')
    with pytest.raises(ConfigError, match="estimatr"):
        load_experiment(p)
    with pytest.raises(ConfigError, match="neither a pinned experiment"):
        load_experiment("nonexistent")


def test_pinned_experiments_load():
    for name in PINNED:
        exp = load_experiment(name)
        assert exp.trajectories == 1000 and exp.data.points == 200 and exp.data.draws == 50_000
    assert (
        load_experiment("pendulum").filter.alpha == 0.1
        and load_experiment("polynomial-s010").filter.alpha == 1.0
    )


def test_user_experiment_with_file_system(tmp_path):
    import shutil

    shutil.copy("examples/unicycle_obstacle.py", tmp_path / "sys.py")
    p = tmp_path / "e.toml"
    p.write_text(
        'name = "user"\nsystem = "sys.py:make_system_factory"\nhorizon = 0.5\ntrajectories = 20\n'
        'methods = ["cbf", "scbf"]\n[x0]\nh_min = 0.2\n[data]\npoints = 20\ndraws = 500\n'
    )
    run = run_experiment(load_experiment(p))
    assert set(run.summary()["methods"]) == {"cbf", "scbf"}
