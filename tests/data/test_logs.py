"""Trajectory logs: rollouts (batched, episodes end on leaving C ∩ X), the CSV/.npz formats and their validation."""

import numpy as np
import pytest
import torch

from ddscbf_gp.data import RolloutConfig, TransitionLog, collect_rollouts, load_log
from ddscbf_gp.errors import ConfigError, DataError
from ddscbf_gp.systems import load_system


@pytest.fixture(scope="module")
def pend():
    return load_system("pendulum", noise_scale=10.0)


@pytest.fixture(scope="module")
def log(pend):
    return collect_rollouts(pend, RolloutConfig(episodes=60, episode_horizon=1.0, exploration=1.0, seed=3))


def test_rollouts_end_on_leaving_and_keep_only_starts_in_C(pend, log):
    tr = log.transitions()
    assert tr.M == log.num_transitions > 0 and log.episodes == 60
    assert bool(pend.barrier.contains(tr.x).all())  # every transition starts in C ∩ X
    # the last row of each episode is its first state outside C ∩ X, or the horizon (1 s = 100 steps)
    ends = torch.cat([log.episode[1:] != log.episode[:-1], torch.tensor([True])])
    last_x, last_t = log.x[ends], log.t[ends]
    outside = ~pend.barrier.contains(last_x) | (pend.barrier.value(last_x) <= 0)
    assert bool((outside | (last_t >= 1.0 - 1e-9)).all()) and bool(outside.any())
    # no state before the last one of an episode is outside C (the episode would have ended there)
    assert bool((pend.barrier.value(log.x[~ends]) > 0).all())
    assert bool((log.u.abs() <= 5.0).all()) and torch.allclose(tr.dt, torch.full_like(tr.dt, 0.01))


def test_rollouts_are_seeded_and_capped(pend):
    cfg = RolloutConfig(episodes=40, episode_horizon=1.0, exploration=0.5, seed=9, transitions=700)
    a, b = collect_rollouts(pend, cfg), collect_rollouts(pend, cfg)
    assert a.num_transitions == 700 and torch.equal(a.x, b.x) and torch.equal(a.u, b.u)
    c = collect_rollouts(
        pend, RolloutConfig(episodes=40, episode_horizon=1.0, exploration=0.5, seed=10, transitions=700)
    )
    assert not torch.equal(a.x, c.x)
    with pytest.warns(RuntimeWarning, match="fewer than transitions"):
        collect_rollouts(pend, RolloutConfig(episodes=2, episode_horizon=0.05, transitions=10_000))


def test_exploration_noise_changes_inputs(pend):
    z = collect_rollouts(
        pend, RolloutConfig(episodes=20, episode_horizon=0.3, policy="zero", exploration=0.0, seed=1)
    )
    assert float(z.u.abs().max()) == 0.0
    e = collect_rollouts(
        pend, RolloutConfig(episodes=20, episode_horizon=0.3, policy="zero", exploration=2.0, seed=1)
    )
    sd = float(e.transitions().u.std())
    assert 1.5 < sd < 2.5  # N(0, 2²) clipped to |u| ≤ 5


def test_policy_from_file(pend, tmp_path):
    f = tmp_path / "pol.py"
    f.write_text("import torch\ndef push(x):\n    return torch.full((x.shape[0], 1), 0.25, dtype=x.dtype)\n")
    lg = collect_rollouts(pend, RolloutConfig(episodes=5, episode_horizon=0.1, policy=f"{f}:push", seed=0))
    u = lg.transitions().u
    assert u.shape[0] > 0 and torch.allclose(u, torch.full_like(u, 0.25))
    with pytest.raises(ConfigError, match="policy"):
        RolloutConfig(policy="")


def test_csv_and_npz_round_trip(pend, log, tmp_path):
    for path in (log.to_csv(tmp_path / "l.csv"), log.save(tmp_path / "l.npz")):
        back = load_log(path, pend)
        assert torch.equal(back.episode, log.episode) and torch.allclose(back.x, log.x, rtol=0, atol=0)
        assert torch.equal(back.t, log.t) and back.num_transitions == log.num_transitions
    # the column-per-array .npz form
    arrs = {
        "episode": log.episode.numpy(),
        "t": log.t.numpy(),
        "x0": log.x[:, 0].numpy(),
        "x1": log.x[:, 1].numpy(),
        "u0": log.u[:, 0].numpy(),
    }
    np.savez(tmp_path / "cols.npz", **arrs)
    assert torch.equal(load_log(tmp_path / "cols.npz", pend).x, log.x)


def _csv(tmp_path, rows, header="episode,t,x0,x1,u0"):
    p = tmp_path / "bad.csv"
    p.write_text(header + "\n" + "\n".join(rows) + "\n")
    return p


def test_csv_validation_names_the_row(pend, tmp_path):
    good = ["0,0.0,0.1,0.0,0.0", "0,0.01,0.1,0.01,0.0", "1,0.0,0.0,0.1,0.0", "1,0.02,0.0,0.09,0.0"]
    assert load_log(_csv(tmp_path, good), pend).num_transitions == 2
    bad = list(good)
    bad[2] = "1,0.0,nan,0.1,0.0"
    with pytest.raises(DataError, match="row 2 has a non-finite x"):
        load_log(_csv(tmp_path, bad), pend)
    bad = list(good)
    bad[3] = "1,0.0,0.0,0.09,0.0"
    with pytest.raises(DataError, match="row 3 has t = 0 <= t = 0"):
        load_log(_csv(tmp_path, bad), pend)
    bad = list(good)
    bad[1] = "0,0.01,0.1,0.01"
    with pytest.raises(DataError, match="not a valid table"):
        load_log(_csv(tmp_path, bad), pend)
    with pytest.raises(DataError, match="header"):
        load_log(_csv(tmp_path, good, header="episode,t,x0,x1"), pend)
    bad = good + ["0,0.5,0.1,0.0,0.0"]
    with pytest.raises(DataError, match="row 4 restarts episode 0"):
        load_log(_csv(tmp_path, bad), pend)
    with pytest.raises(DataError, match="does not exist"):
        load_log(tmp_path / "nope.csv", pend)


def test_irregular_dt_and_truncate(pend):
    x = torch.tensor([[0.1, 0.0], [0.1, 0.01], [0.1, 0.03], [0.0, 0.1], [0.0, 0.2]], dtype=torch.float64)
    lg = TransitionLog(
        episode=torch.tensor([0, 0, 0, 1, 1]),
        t=torch.tensor([0.0, 0.01, 0.04, 0.0, 0.5], dtype=torch.float64),
        x=x,
        u=torch.zeros(5, 1, dtype=torch.float64),
    )
    tr = lg.transitions()
    assert torch.allclose(tr.dt, torch.tensor([0.01, 0.03, 0.5], dtype=torch.float64))
    t2 = lg.truncate(2)
    assert t2.num_transitions == 2 and t2.rows == 3


def test_experiment_data_keys_and_relative_log(pend, log, tmp_path):
    from ddscbf_gp.experiments import experiment_from_dict, load_experiment
    from ddscbf_gp.experiments.logs import collect_log

    log.to_csv(tmp_path / "robot.csv")
    (tmp_path / "e.toml").write_text(
        'name = "e"\nsystem = "pendulum"\nnoise_scale = 10.0\n[data]\nsource = "log"\nlog = "robot.csv"\ntransitions = 500\n'
        '[gp]\ntarget = "sigma"\nnoise_structure = [0]\n'
    )
    exp = load_experiment(tmp_path / "e.toml")
    assert exp.data.log == str(tmp_path / "robot.csv") and exp.gp.noise_structure == (0,)
    got = collect_log(exp, pend)
    assert got.num_transitions == 500 and torch.equal(got.x[:10], log.x[:10])
    roll = collect_log(exp.with_overrides(**{"data.source": "rollouts", "data.episodes": 30}), pend)
    assert roll.source == "rollouts" and roll.num_transitions == 500
    with pytest.raises(ConfigError, match="data.log"):
        experiment_from_dict({"name": "e", "system": "pendulum", "data": {"source": "log"}})
    with pytest.raises(ConfigError, match="data.source"):
        experiment_from_dict({"name": "e", "system": "pendulum", "data": {"source": "robot"}})
    with pytest.raises(ConfigError, match="gp.target"):
        experiment_from_dict({"name": "e", "system": "pendulum", "gp": {"target": "sd"}})
