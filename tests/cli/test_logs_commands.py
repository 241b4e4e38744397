"""A user system from a file with its logs in CSV: `collect --from-log`, `fit --target sigma`, `run --model`."""

import json
import math

import numpy as np
from typer.testing import CliRunner

from ddscbf_gp.cli import app

SYSTEM = """
import torch
from ddscbf_gp import make_system

def make(noise_scale=1.0):
    s = 0.8 * noise_scale
    def f(x):
        return torch.stack([x[:, 1], -0.5 * x[:, 0] + 0.3 * x[:, 1]], -1)
    def g(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        out[:, 1, 0] = 1.0
        return out
    def b(x):  # state-dependent noise on both states (full Σ)
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        out[:, 0, 0] = s * (0.2 + x[:, 1])
        out[:, 1, 0] = s * 0.5 * (0.3 + x[:, 0])
        return out
    def h(x):
        return 0.25 - x[:, 0] ** 2 - x[:, 1] ** 2
    def nominal(x):
        return (0.5 * x[:, 1]).unsqueeze(-1)
    return make_system(name="user2d", f=f, g=g, b=b, h=h, domain=((-0.6, -0.6), (0.6, 0.6)), inputs=((-2.0,), (2.0,)),
                       nominal=nominal)
"""

EXPERIMENT = """
name = "user2d-model"
system = "user2d.py:make"
dt = 0.01
horizon = 2.0
trajectories = 200
methods = ["cbf", "scbf", "ddscbf-gp"]
[x0]
h_min = 0.05
[gp]
target = "sigma"
margin = "lederer"
"""


def _robot_log(path):
    """The 'robot': simulate episodes with a plain numpy Euler–Maruyama loop and write the documented CSV."""
    rng = np.random.default_rng(7)
    rows, dt = [], 0.01
    for ep in range(120):
        r, a = 0.45 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        x = np.array([r * math.cos(a), r * math.sin(a)])
        t = 0.0
        for _ in range(60):
            u = float(np.clip(0.5 * x[1] + rng.normal(0, 0.5), -2, 2))
            rows.append([ep, t, x[0], x[1], u])
            if 0.25 - x @ x <= 0:
                break
            step = dt * (1.0 + 0.5 * rng.uniform())  # irregular time steps
            f = np.array([x[1], -0.5 * x[0] + 0.3 * x[1] + u])
            bb = 0.8 * np.array([0.2 + x[1], 0.5 * (0.3 + x[0])])
            x = x + f * step + bb * math.sqrt(step) * rng.normal()
            t += step
    arr = np.array(rows)
    np.savetxt(path, arr, delimiter=",", header="episode,t,x0,x1,u0", comments="", fmt="%.17g")
    return len(rows)


def test_user_system_csv_logs_through_collect_fit_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "user2d.py").write_text(SYSTEM)
    (tmp_path / "exp.toml").write_text(EXPERIMENT)
    runner = CliRunner()
    rows = _robot_log(tmp_path / "log.csv")
    res = runner.invoke(
        app, ["collect", "user2d.py:make", "--from-log", "log.csv", "--out", "log.npz", "--json", "c.json"]
    )
    assert res.exit_code == 0, res.output
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["rows"] == rows and c["transitions"] > 4000
    res = runner.invoke(
        app,
        [
            "fit",
            "log.npz",
            "--target",
            "sigma",
            "--margin",
            "lederer",
            "--out",
            "sigma.pt",
            "--json",
            "f.json",
        ],
    )
    assert res.exit_code == 0, res.output
    f = json.loads((tmp_path / "f.json").read_text())
    assert f["target"] == "sigma" and f["evaluation"]["max_excess"] <= 0.0 and f["global_margin"] > 0
    assert set(f["margin_breakdown"]["breakdown"]["entries"]) == {
        "(0, 0)",
        "(0, 1)",
        "(1, 1)",
    }  # full Σ learned
    # the same log without --target: the Δ-mode GP for the system's barrier (a log is detected as such)
    res = runner.invoke(
        app, ["fit", "log.npz", "--margin", "lederer", "--out", "delta.pt", "--json", "fd.json"]
    )
    assert res.exit_code == 0, res.output
    fd = json.loads((tmp_path / "fd.json").read_text())
    assert fd["target"] == "delta" and fd["evaluation"]["max_excess"] <= 0.0
    res = runner.invoke(
        app, ["run", "exp.toml", "--model", "sigma.pt", "--trajectories", "100", "--json", "r.json"]
    )
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "r.json").read_text())
    assert set(r["methods"]) == {"cbf", "scbf", "ddscbf-gp"} and r["logged"]["source"] == "model"
    # a model of another state box is refused with a clear error
    res = runner.invoke(app, ["run", "pendulum", "--model", "sigma.pt", "--trajectories", "10"])
    assert res.exit_code == 2 and "state box X" in res.output


def test_fit_sigma_needs_a_log(tmp_path):
    runner = CliRunner()
    data = tmp_path / "d.npz"
    assert (
        runner.invoke(
            app, ["collect", "pendulum", "--points", "20", "--draws", "100", "--out", str(data)]
        ).exit_code
        == 0
    )
    res = runner.invoke(app, ["fit", str(data), "--target", "sigma", "--out", str(tmp_path / "s.pt")])
    assert res.exit_code == 2 and "not a trajectory log" in res.output
    res = runner.invoke(
        app, ["fit", str(tmp_path / "x.csv"), "--target", "sigma", "--out", str(tmp_path / "s.pt")]
    )
    assert res.exit_code == 2 and "does not exist" in res.output


def test_collect_rollouts_command(tmp_path):
    runner = CliRunner()
    out, js = tmp_path / "log.npz", tmp_path / "c.json"
    args = ["collect", "pendulum", "--source", "rollouts", "--episodes", "30", "--episode-horizon", "0.5"]
    res = runner.invoke(
        app, [*args, "--exploration", "0.5", "--transitions", "400", "--out", str(out), "--json", str(js)]
    )
    assert res.exit_code == 0, res.output
    c = json.loads(js.read_text())
    assert c["transitions"] == c["transitions_in_C"] == 400 and c["config"]["exploration"] == 0.5
    res = runner.invoke(app, ["collect", "pendulum", "--source", "resets", "--out", str(out)])
    assert res.exit_code == 2 and "source" in res.output
    res = runner.invoke(app, [*args, "--policy", "lqr", "--out", str(out)])
    assert res.exit_code == 2 and "policy" in res.output
