"""A bad-input sweep of every CLI command, each case a real ``ddscbf-gp`` process.

Every case must exit non-zero with exactly one line of output, starting ``error:`` and naming the thing at
fault, no traceback, and leave every file that already existed unchanged (and no temp files behind). The
cases run in one module fixture, as processes forked two at a time (CI has 2 cores) from one process that has
imported the CLI once (``tests/cli/_cli_fork.py``: the console script's own ``app()``, exit status and output of
each child); the Ctrl-C cases are plain subprocesses of the console script. Each case is then its own test.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(sys.executable).parent / "ddscbf-gp"
CMD = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-c", "from ddscbf_gp.cli import app; app()"]

# (id, argv, expected text in the one error line); "{...}" are files of the fixture folder
CASES = [
    # missing files
    ("inspect-missing", ["inspect", "missing.npz"], "does not exist"),
    ("fit-missing", ["fit", "missing.npz", "--out", "m.pt"], "does not exist"),
    ("run-missing-toml", ["run", "missing.toml"], "neither a pinned experiment"),
    ("verify-missing-toml", ["verify", "missing.toml"], "neither a pinned experiment"),
    ("simulate-missing-system", ["simulate", "missing.py:make"], "does not exist"),
    ("collect-missing-system", ["collect", "missing.py:make", "--out", "x.npz"], "does not exist"),
    ("collect-unknown-system", ["collect", "pendulm", "--out", "x.npz"], "unknown name 'pendulm'"),
    # unwritable outputs (checked before any work)
    (
        "collect-out-under-file",
        ["collect", "pendulum", "--draws", "5000000", "--out", "afile/x.npz"],
        "--out:",
    ),
    (
        "collect-json-under-file",
        ["collect", "pendulum", "--draws", "5000000", "--out", "x.npz", "--json", "afile/c.json"],
        "--json:",
    ),
    ("simulate-json-under-file", ["simulate", "pendulum", "--json", "afile/s.json"], "--json:"),
    ("inspect-json-folder", ["inspect", "good.npz", "--json", "adir"], "--json:"),
    ("fit-out-under-file", ["fit", "good.npz", "--out", "afile/m.pt"], "--out:"),
    ("fit-json-folder", ["fit", "good.npz", "--out", "m.pt", "--json", "adir"], "--json:"),
    ("run-json-under-file", ["run", "pendulum", "--json", "afile/r.json"], "--json:"),
    ("run-record-under-file", ["run", "pendulum", "--record", "afile/r.rrd"], "--record:"),
    ("verify-record-under-file", ["verify", "pendulum", "--record", "afile/v.rrd"], "--record:"),
    ("verify-json-folder", ["verify", "pendulum", "--json", "adir"], "--json:"),
    # wrong types
    ("collect-points-text", ["collect", "pendulum", "--points", "abc", "--out", "x.npz"], "'--points'"),
    ("simulate-trajectories-float", ["simulate", "pendulum", "--trajectories", "1.5"], "'--trajectories'"),
    ("fit-delta-text", ["fit", "good.npz", "--delta", "x", "--out", "m.pt"], "'--delta'"),
    ("run-trajectories-text", ["run", "pendulum", "--trajectories", "ten"], "'--trajectories'"),
    ("verify-seed-text", ["verify", "pendulum", "--seed", "abc"], "'--seed'"),
    ("collect-missing-out", ["collect", "pendulum"], "'--out'"),
    ("fit-unknown-option", ["fit", "good.npz", "--out", "m.pt", "--lerner", "gp"], "--lerner"),
    ("unknown-command", ["colect", "pendulum"], "No such command 'colect'"),
    # out-of-range numbers
    ("collect-points-zero", ["collect", "pendulum", "--points", "0", "--out", "x.npz"], "points: got 0"),
    ("collect-draws-one", ["collect", "pendulum", "--draws", "1", "--out", "x.npz"], "draws: got 1"),
    ("collect-dt-negative", ["collect", "pendulum", "--dt", "-0.01", "--out", "x.npz"], "dt"),
    (
        "collect-memory-zero",
        ["collect", "pendulum", "--memory-mb", "0", "--out", "x.npz"],
        "memory_mb: got 0",
    ),
    ("collect-seed-negative", ["collect", "pendulum", "--seed", "-1", "--out", "x.npz"], "'--seed'"),
    (
        "collect-noise-negative",
        ["collect", "pendulum", "--noise-scale", "-2", "--out", "x.npz"],
        "noise_scale: got -2",
    ),
    ("simulate-trajectories-zero", ["simulate", "pendulum", "--trajectories", "0"], "'--trajectories'"),
    ("simulate-dt-zero", ["simulate", "pendulum", "--dt", "0"], "dt"),
    ("simulate-horizon-nan", ["simulate", "pendulum", "--horizon", "nan"], "horizon: got nan"),
    ("fit-delta-above-one", ["fit", "good.npz", "--delta", "1.5", "--out", "m.pt"], "delta: got 1.5"),
    (
        "fit-beta-negative",
        ["fit", "good.npz", "--margin", "beta", "--beta", "-1", "--out", "m.pt"],
        "beta: got -1",
    ),
    ("run-trajectories-zero", ["run", "pendulum", "--trajectories", "0"], "trajectories: got 0"),
    ("run-noise-negative", ["run", "pendulum", "--noise-scale", "-1"], "noise_scale: got -1"),
    # unknown choices
    (
        "collect-estimator",
        ["collect", "pendulum", "--estimator", "foo", "--out", "x.npz"],
        "estimator: got 'foo'",
    ),
    ("collect-design", ["collect", "pendulum", "--design", "grid", "--out", "x.npz"], "design: got 'grid'"),
    ("fit-learner", ["fit", "good.npz", "--learner", "svm", "--out", "m.pt"], "learner: got 'svm'"),
    ("fit-kernel", ["fit", "good.npz", "--kernel", "poly", "--out", "m.pt"], "kernel: got 'poly'"),
    ("fit-margin", ["fit", "good.npz", "--margin", "wide", "--out", "m.pt"], "wide"),
    ("fit-optimizer", ["fit", "good.npz", "--optimizer", "sgd", "--out", "m.pt"], "optimizer: got 'sgd'"),
    ("simulate-controller", ["simulate", "pendulum", "--controller", "pid"], "controller: got 'pid'"),
    ("run-qp", ["run", "pendulum", "--qp", "gurobi"], "qp: got 'gurobi'"),
    ("verify-check", ["verify", "pendulum", "--check", "nosuch"], "--check: unknown ['nosuch']"),
    # truncated and foreign files
    ("inspect-truncated", ["inspect", "trunc.npz"], "corrupt or truncated"),
    ("fit-truncated", ["fit", "trunc.npz", "--out", "m.pt"], "corrupt or truncated"),
    ("inspect-foreign-npz", ["inspect", "foreign.npz"], "not a ddscbf-gp dataset"),
    ("inspect-text-file", ["inspect", "text.npz"], "corrupt or truncated"),
    ("inspect-model-as-data", ["inspect", "good.pt"], "not a ddscbf-gp dataset"),
    ("inspect-other-version", ["inspect", "future.npz"], "written by ddscbf-gp 9.9.9"),
    ("fit-other-version", ["fit", "future.npz", "--out", "m.pt"], "written by ddscbf-gp 9.9.9"),
    ("run-invalid-toml", ["run", "bad.toml"], "not valid TOML"),
    ("run-unknown-key", ["run", "unknown_key.toml"], "unknown key 'kernal'"),
    ("run-wrong-type-in-toml", ["run", "wrongtype.toml"], "trajectories"),
    ("run-beta-text-in-toml", ["run", "betatext.toml"], "gp.beta: got 'wide'"),
    ("run-two-epsilons-in-toml", ["run", "twoeps.toml"], "epsilon: set in [gp]"),
    ("verify-negative-in-toml", ["verify", "negative.toml", "--quick"], "trajectories: got -5"),
    # user systems
    (
        "collect-f-nan-inside-X",
        ["collect", "nan_sys.py:make", "--points", "60", "--draws", "50", "--out", "x.npz"],
        "f/g: the drift",
    ),
    ("run-f-nan-inside-X", ["run", "nan.toml"], "f/g: the drift"),
    ("simulate-system-import-error", ["simulate", "broken.py:make"], "raised ZeroDivisionError"),
    ("simulate-factory-wrong-type", ["simulate", "wrongret.py:make"], "returned dict"),
    ("collect-system-without-b", ["collect", "nob.py:make", "--out", "x.npz"], "no simulator"),
    (
        "fit-system-wrong-dimension",
        ["fit", "nob_data.npz", "--system", "benchmark4d", "--out", "m.pt"],
        "n=4",
    ),
    ("inspect-system-unresolvable", ["inspect", "bare.npz"], "cannot be resolved"),
]
# Ctrl-C (SIGINT) once the command is under way: the existing output must survive untouched
SIGINT_CASES = [
    (
        "collect-sigint",
        [
            "collect",
            "pendulum",
            "--points",
            "200",
            "--draws",
            "2000000",
            "--out",
            "good.npz",
            "--json",
            "good.json",
        ],
    ),
    ("run-sigint", ["run", "pendulum", "--json", "good.json", "--record", "keep.rrd"]),
]

SYSTEM_NAN = """
import torch
from ddscbf_gp import Box, make_system

def make(noise_scale=1.0):
    def f(x):  # NaN in a band of X that make_system's seeded probe points miss
        out = -0.2 * x
        bad = (x[:, 0] > 0.31) & (x[:, 0] < 0.39)
        return torch.where(bad.unsqueeze(-1), torch.full_like(out, float("nan")), out)
    return make_system(name="nan-f", f=f, g=lambda x: torch.ones(x.shape[0], 2, 1, dtype=x.dtype),
                       b=lambda x: 0.3 * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2),
                       h=lambda x: 1.0 - (x * x).sum(-1), domain=Box(low=(-1.5, -1.5), high=(1.5, 1.5)),
                       inputs=Box(low=(-1.0,), high=(1.0,)), nominal=lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype))
"""
SYSTEM_NO_B = """
import torch
from ddscbf_gp import Box, make_system

def make():
    return make_system(name="mine-no-b", f=lambda x: -0.5 * x,
                       g=lambda x: torch.stack([torch.ones_like(x[:, 0]), torch.zeros_like(x[:, 0])], -1).unsqueeze(-1),
                       h=lambda x: 1.0 - (x * x).sum(-1), domain=Box(low=(-1.5, -1.5), high=(1.5, 1.5)),
                       inputs=Box(low=(-1.0,), high=(1.0,)), noise_dim=2)
"""


def _make_files(d: Path) -> None:
    from ddscbf_gp import load_system
    from ddscbf_gp.data import CollectConfig, Dataset, collect, from_transitions
    from ddscbf_gp.learners import fit_gp

    ds = collect(load_system("pendulum"), CollectConfig(points=20, draws=200, seed=0))
    ds.save(d / "good.npz")
    y, se = ds.estimate()
    fit_gp(ds.points, y, se, restarts=1).save(d / "good.pt")
    (d / "good.json").write_text('{"keep": true}\n')
    (d / "keep.rrd").write_bytes(b"an earlier recording")
    raw = (d / "good.npz").read_bytes()
    (d / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    np.savez(d / "foreign.npz", x=np.zeros((3, 2)), x_next=np.zeros((3, 2)))
    (d / "text.npz").write_text("hello, not a zip\n")
    with np.load(d / "good.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["metadata"]))
    arrays["metadata"] = np.array(json.dumps({**meta, "format_version": 7, "ddscbf_gp_version": "9.9.9"}))
    np.savez(d / "future.npz", **arrays)
    (d / "afile").write_text("a file where a folder is expected\n")
    (d / "adir").mkdir()
    (d / "bad.toml").write_text('name = "x"\nsystem = \n')
    (d / "unknown_key.toml").write_text('name = "x"\nsystem = "pendulum"\n[gp]\nkernal = "rbf"\n')
    (d / "wrongtype.toml").write_text('name = "x"\nsystem = "pendulum"\ntrajectories = "many"\n')
    (d / "betatext.toml").write_text('name = "x"\nsystem = "pendulum"\n[gp]\nbeta = "wide"\n')
    (d / "negative.toml").write_text('name = "x"\nsystem = "pendulum"\ntrajectories = -5\n')
    (d / "twoeps.toml").write_text(
        'name = "x"\nsystem = "pendulum"\n[gp]\nepsilon = 0.01\n[filter]\nmode = "strict"\nepsilon = 0.01\n'
    )
    (d / "nan.toml").write_text(
        'name = "nan"\nsystem = "nan_sys.py:make"\nhorizon = 1.0\ntrajectories = 20\n'
        'methods = ["cbf"]\n[data]\npoints = 60\ndraws = 50\n'
    )
    (d / "nan_sys.py").write_text(textwrap.dedent(SYSTEM_NAN))
    (d / "nob.py").write_text(textwrap.dedent(SYSTEM_NO_B))
    (d / "broken.py").write_text("x = 1 / 0\n")
    (d / "wrongret.py").write_text("def make():\n    return {'not': 'a system'}\n")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.6, 0.6, size=(15, 2))
    x = np.repeat(pts, 10, axis=0)
    x_next = x - 0.005 * x + 0.03 * rng.standard_normal(x.shape)
    cwd = os.getcwd()
    os.chdir(d)
    try:
        nob = load_system("nob.py:make")
        nd = from_transitions(nob, x, x_next, np.zeros((len(x), 1)), 0.01, group=np.repeat(np.arange(15), 10))
        nd.save(d / "nob_data.npz")
        Dataset(**{**nd.__dict__, "system": {k: v for k, v in nd.system.items() if k != "spec"}}).save(
            d / "bare.npz"
        )
    finally:
        os.chdir(cwd)


def _snapshot(d: Path) -> dict[str, str]:
    return {
        p.relative_to(d).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in d.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }


def _env() -> dict:
    return {**os.environ, "COLUMNS": "120", "DDSCBF_TEST_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _run_forked(d: Path, cases: list[tuple[str, list[str]]], outdir: Path) -> dict:
    spec = outdir / "cases.json"
    spec.write_text(json.dumps([{"id": cid, "argv": argv, "cwd": str(d)} for cid, argv in cases]))
    runner = Path(__file__).with_name("_cli_fork.py")
    p = subprocess.run(
        [sys.executable, str(runner), str(spec), str(outdir)],
        capture_output=True,
        text=True,
        timeout=900,
        env=_env(),
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


STARTUP_CPU_S = (
    4.0  # imports cost ~2 s of CPU; past 4 s the command is at work (CPU time, not wall: CI may be loaded)
)


def _run_sigint(d: Path, argv: list[str]) -> dict:
    p = subprocess.Popen(
        CMD + argv,
        cwd=d,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_env(),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # a background shell ignores SIGINT
    t0 = time.monotonic()
    while p.poll() is None and _cpu_seconds(p.pid) < STARTUP_CPU_S and time.monotonic() - t0 < 300:
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    return {"rc": p.returncode, "out": out}


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_inputs")
    _make_files(d)
    before = _snapshot(d)
    results = _run_forked(d, [(cid, argv) for cid, argv, _ in CASES], tmp_path_factory.mktemp("outputs"))
    for cid, argv in SIGINT_CASES:  # one at a time, after the others (the interrupt must land mid-work)
        if Path("/proc/self/stat").exists():
            results[cid] = _run_sigint(d, argv)
    after = _snapshot(d)
    return {"results": results, "before": before, "after": after}


def _one_error_line(out: str) -> str:
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, "expected exactly one line:\n" + out
    assert "Traceback" not in out
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def test_sweep_has_enough_cases():
    assert len(CASES) + len(SIGINT_CASES) >= 40


@pytest.mark.parametrize("cid, argv, expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input(sweep, cid, argv, expected):
    r = sweep["results"][cid]
    line = _one_error_line(r["out"])
    assert r["rc"] != 0, r
    assert expected in line, line


@pytest.mark.parametrize("cid, argv", SIGINT_CASES, ids=[c[0] for c in SIGINT_CASES])
def test_ctrl_c(sweep, cid, argv):
    if cid not in sweep["results"]:
        pytest.skip("needs /proc to see when the command is under way")
    r = sweep["results"][cid]
    line = _one_error_line(r["out"])
    assert r["rc"] == 130 and "interrupted (Ctrl-C)" in line, r


def test_nothing_already_written_is_corrupted(sweep):
    before, after = sweep["before"], sweep["after"]
    changed = [k for k in before if after.get(k) != before[k]]
    assert not changed, f"files changed by failing commands: {changed}"
    new = sorted(set(after) - set(before))
    assert not new, f"failing commands left files behind: {new}"
