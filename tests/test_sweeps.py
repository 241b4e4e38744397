"""`ddscbf-gp sweep` on Dask: expansion and validation, results written atomically per point, failures
reported and the rest going on, Ctrl-C and a killed worker followed by ``--resume`` recomputing only
the missing points, a real multi-process cluster (``dask scheduler`` + 2 ``dask worker``) giving the
same results as the LocalCluster, and the report builder's Dask path giving the serial payloads."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ddscbf_gp.errors import ConfigError
from ddscbf_gp.sweeps import expand, load_sweep, replicate_seeds, run_task, sweep_from_dict

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CLI = [str(BIN / "ddscbf-gp")]

# A user system in its own file (shipped with each task); it refuses noise_scale > 5, so those
# grid points fail on the worker while the others finish.
SYSTEM_FILE = """
from ddscbf_gp.systems import load_system


def make(noise_scale: float = 1.0):
    if noise_scale > 5:
        raise RuntimeError(f"planted failure at noise_scale={noise_scale}")
    return load_system("pendulum", noise_scale=noise_scale)
"""

FAST = {"trajectories": 40, "horizon": 0.5, "methods": ["cbf", "scbf"], "data.points": 10, "data.draws": 100}


def write_sweep(tmp: Path, *, noise=(1.0, 3.0, 10.0), replicates=2, extra: dict | None = None) -> Path:
    (tmp / "mine.py").write_text(SYSTEM_FILE)
    exp = tmp / "mine.toml"
    exp.write_text('name = "mine"\nsystem = "mine.py:make"\n')
    over = {**FAST, **(extra or {})}
    lines = [
        'name = "t"',
        'experiment = "mine.toml"',
        f"replicates = {replicates}",
        'keep = ["methods.cbf.safe_rate", "methods.scbf.safe_rate", "methods.scbf.safe_flags"]',
        "[overrides]",
    ]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in over.items()]
    lines += ["[axes]", f"noise_scale = {list(noise)}"]
    path = tmp / "sweep.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def cli(*args, timeout=300):
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def outputs(out: Path) -> dict:
    return {p.name: json.loads(p.read_text())["outputs"] for p in sorted((out / "results").glob("*.json"))}


def test_expand_validates_every_point_and_spawns_independent_seeds(tmp_path):
    tasks = expand(load_sweep(write_sweep(tmp_path)))
    assert len(tasks) == 6
    seeds = [t["point"]["seed"] for t in tasks]
    assert seeds[:2] == replicate_seeds(0, 2) and len(set(seeds[:2])) == 2 and seeds[:2] == seeds[2:4]
    assert len({t["key"] for t in tasks}) == 6
    assert all(t["system_file"]["source"].strip().startswith("from ddscbf_gp") for t in tasks)
    assert expand(load_sweep(tmp_path / "sweep.toml"))[0]["key"] == tasks[0]["key"]  # keys are stable
    with pytest.raises(ConfigError, match="trajectories"):
        expand(sweep_from_dict({"experiment": "pendulum", "axes": {"trajectories": [0]}}))
    with pytest.raises(ConfigError, match="nosuchkey"):
        expand(sweep_from_dict({"experiment": "pendulum", "axes": {"data.nosuchkey": [1]}}))
    with pytest.raises(ConfigError, match="replicates"):
        sweep_from_dict({"experiment": "pendulum", "replicates": 2, "axes": {"seed": [1, 2]}})
    with pytest.raises(ConfigError, match="unknown key"):
        sweep_from_dict({"experiment": "pendulum", "axis": {}})


def test_run_task_ships_the_system_file_and_reports_errors(tmp_path):
    task = expand(load_sweep(write_sweep(tmp_path, noise=(1.0, 10.0), replicates=1)))
    (tmp_path / "mine.py").unlink()  # the worker cannot see the user's file: the shipped source is used
    ok = run_task(task[0])
    assert ok["ok"], ok.get("traceback")
    assert 0 <= ok["payload"]["outputs"]["methods.scbf.safe_rate"] <= 1
    bad = run_task(task[1])
    assert not bad["ok"] and "planted failure" in bad["error"] and "Traceback" in bad["traceback"]
    assert bad["config"]["noise_scale"] == 10.0


@pytest.mark.slow
def test_sweep_failures_resume_and_refusal(tmp_path):
    sweep = write_sweep(tmp_path)
    out = tmp_path / "out"
    proc = cli("sweep", sweep, "--out", out, "--workers", 2)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert len(list((out / "results").glob("*.json"))) == 4
    fails = json.loads((out / "failures.json").read_text())
    assert len(fails) == 2 and all(
        "planted failure" in f["error"] and f["config"]["noise_scale"] == 10.0 for f in fails
    )
    first = outputs(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}
    again = cli("sweep", sweep, "--out", out)
    assert (
        again.returncode == 2
        and "--resume" in again.stdout
        and "Traceback" not in again.stdout + again.stderr
    )
    resumed = cli("sweep", sweep, "--out", out, "--resume", "--workers", 1)
    assert "4 cached, 0 computed, 2 failed" in resumed.stdout, resumed.stdout
    assert {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")} == mtimes
    assert outputs(out) == first
    index = json.loads((out / "index.json").read_text())
    assert sum(r["result"] is None for r in index) == 2


def _children(pid: int) -> list:
    import psutil

    return psutil.Process(pid).children(recursive=True)


@pytest.mark.slow
def _default_sigint() -> None:
    """In the child before exec: SIGINT to its default disposition and unblocked (as in an interactive shell)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@pytest.mark.slow  # three CLI sweeps, each starting its own Dask cluster (in `make test`, not `make test-fast`)
def test_interrupt_and_killed_worker_then_resume_recomputes_only_missing(tmp_path):
    sweep = write_sweep(
        tmp_path, noise=(1.0, 2.0, 3.0), replicates=2, extra={"trajectories": 150, "horizon": 1.5}
    )
    out = tmp_path / "out"
    # 1) SIGKILL one worker mid-sweep: Dask reschedules its task; the sweep still finishes every point.
    killed_out = tmp_path / "killed"
    proc = subprocess.Popen(
        [*CLI, "sweep", str(sweep), "--out", str(killed_out), "--workers", "2"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((killed_out / "results").glob("*.json")):
        time.sleep(0.2)
    workers = [
        c
        for c in _children(proc.pid)
        if "spawn" in " ".join(c.cmdline()) or "multiprocessing" in " ".join(c.cmdline())
    ]
    assert workers, [c.cmdline() for c in _children(proc.pid)]
    workers[-1].send_signal(signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout + stderr
    assert len(list((killed_out / "results").glob("*.json"))) == 6

    # 2) Ctrl-C (SIGINT) of the client after the first point: exit 130, finished points kept. The child gets
    # the default SIGINT disposition: a test run started in the background (`make test &`, nohup) ignores
    # SIGINT, children inherit SIG_IGN and Python then installs no KeyboardInterrupt handler.
    proc = subprocess.Popen(
        [*CLI, "sweep", str(sweep), "--out", str(out), "--workers", "1"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "results").glob("*.json")):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    state = f"parent SIGINT handler {signal.getsignal(signal.SIGINT)}, blocked {signal.pthread_sigmask(signal.SIG_BLOCK, [])}"
    assert proc.returncode == 130, stdout + stderr + state
    assert "Traceback" not in stdout + stderr and "--resume" in stdout
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}
    assert 1 <= len(kept) < 6
    resumed = cli("sweep", sweep, "--out", out, "--resume", "--workers", 2)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{len(kept)} cached, {6 - len(kept)} computed, 0 failed" in resumed.stdout, resumed.stdout
    assert all((out / "results" / k).stat().st_mtime_ns == v for k, v in kept.items())
    # the interrupted-and-resumed sweep and the one with a killed worker hold the same numbers
    assert outputs(out) == outputs(killed_out)


@pytest.mark.slow
def test_real_multiprocess_cluster_gives_the_local_cluster_results(tmp_path):
    sweep = write_sweep(tmp_path, noise=(1.0, 3.0), replicates=2)
    local = tmp_path / "local"
    proc = cli("sweep", sweep, "--out", local, "--workers", 2)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [
        subprocess.Popen(
            [
                str(BIN / "dask"),
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not sched_file.is_file():
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        str(BIN / "dask"),
                        "worker",
                        address,
                        "--nworkers",
                        "1",
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                    ],
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        remote = tmp_path / "remote"
        proc = cli("sweep", sweep, "--out", remote, "--scheduler", address)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        workers = {json.loads(p.read_text())["worker"] for p in (remote / "results").glob("*.json")}
        assert workers and all(w.startswith("tcp://127.0.0.1") for w in workers)
        assert outputs(remote) == outputs(local)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    bad = cli("sweep", sweep, "--out", tmp_path / "x", "--scheduler", "tcp://127.0.0.1:1")
    assert bad.returncode == 2 and "--scheduler" in bad.stdout and "Traceback" not in bad.stdout + bad.stderr


@pytest.mark.slow
def test_report_units_on_dask_equal_the_serial_run(tmp_path):
    from reports.build import execute, plan
    from reports.stages import TIMING_KEYS

    specs = [
        s
        for s in plan("quick")
        if s["stage"] == "verify"
        and s.get("check") in ("estimator_bias", "estimator_l1")
        and s["experiment"] == "pendulum"
    ]
    assert len(specs) == 2
    serial, _ = execute(specs, tmp_path / "serial", fresh=True, jobs=1)
    dask, log = execute(specs, tmp_path / "dask", fresh=True, jobs=2)
    assert not log["errors"]

    def strip(p):
        return {k: v for k, v in p.items() if k not in TIMING_KEYS} | {
            "check": {k: v for k, v in p["check"].items() if k != "seconds"}
        }

    assert {k: strip(v) for k, v in serial.items()} == {k: strip(v) for k, v in dask.items()}


def _result(exp, seed_gap, *, N=100, n=10, est="quadratic_variation", margin="lederer", noise=10.0, K=500):
    scbf = 0.8
    return {
        "experiment": exp,
        "point": {"noise_scale": noise, "data.estimator": est, "gp.margin": margin},
        "config": {"data": {"points": N, "draws": n}},
        "outputs": {
            "methods.scbf": {"safe_rate": scbf, "trajectories": K},
            "methods.ddscbf-gp": {"safe_rate": scbf + seed_gap, "trajectories": K},
        },
    }


def test_study_summary_t_interval_and_smallest_budget():
    """Seeds are the unit: mean gap ± t(0.975, S−1)·sd/√S; 'within x pp' = the interval inside ±x pp."""
    from scipy import stats as sps

    from reports.sections import Report
    from reports.sections.data_efficiency import data_efficiency
    from reports.studies.data_efficiency import summarise

    # 10³: far safer than SCBF (a conservative margin), which a one-sided rule would count as "within"
    gaps = {1000: [0.20, 0.22, 0.21], 10_000: [-0.02, -0.01, -0.015], 100_000: [0.0, -0.002, 0.001]}
    res = [_result("pendulum", g, n=b // 100) for b, gs in gaps.items() for g in gs]
    s = summarise(res)
    row = next(r for r in s["rows"] if r["budget"] == 10_000)
    want = sps.t.ppf(0.975, 2) * float(__import__("numpy").std(gaps[10_000], ddof=1)) / 3**0.5
    assert abs(row["gap"] + 0.015) < 1e-12 and abs((row["hi"] - row["lo"]) / 2 - want) < 1e-12
    (b,) = s["budgets"]
    assert b["within_1pp"] == 100_000 and b["within_3pp"] == 10_000
    assert next(r for r in s["rows"] if r["budget"] == 1000)["lo"] > 0.03  # counted out by the upper bound
    # a defect that pools the wrong way (e.g. the best seed only) would put 1 pp at 10⁴: it is not
    assert row["lo"] < -0.01
    rep = Report({"units": {}, "study": {"name": "t", "tasks": 9, "results": 9, "code": "x", "summary": s}})
    data_efficiency(rep)
    sec = rep.sections[-1]
    assert sec["title"] == "Data efficiency" and "data_efficiency" in rep.figures
    assert [blk["id"] for blk in sec["blocks"] if blk["kind"] == "table"] == [
        "table-data-efficiency-budget",
        "table-data-efficiency",
    ]
