"""Unwritable output paths fail up front naming the option; written files respect the umask."""

from __future__ import annotations

import os
import stat

import pytest
from typer.testing import CliRunner

from ddscbf_gp.cli import app
from ddscbf_gp.errors import ConfigError
from ddscbf_gp.provenance import atomic_write_json, check_writable


@pytest.fixture
def umask027():
    old = os.umask(0o027)
    try:
        yield 0o640
    finally:
        os.umask(old)


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_written_files_respect_the_umask(tmp_path, umask027):
    from ddscbf_gp import load_system
    from ddscbf_gp.data import CollectConfig, collect
    from ddscbf_gp.learners import fit_gp, fit_mlp
    from ddscbf_gp.recording import Recorder

    want = umask027
    atomic_write_json(tmp_path / "r.json", {"a": 1})
    ds = collect(load_system("pendulum"), CollectConfig(points=12, draws=100, seed=0))
    ds.save(tmp_path / "d.npz")
    y, se = ds.estimate()
    fit_gp(ds.points, y, se, restarts=1).save(tmp_path / "gp.pt")
    fit_mlp(ds.points, y, epochs=2).save(tmp_path / "mlp.pt")
    with Recorder(tmp_path / "x.rrd", recording_id="modes") as rec:
        assert rec is not None
    for name in ("r.json", "d.npz", "d.npz.json", "gp.pt", "mlp.pt", "x.rrd"):
        assert _mode(tmp_path / name) == want, (name, oct(_mode(tmp_path / name)))
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left behind


def test_cli_outputs_get_normal_mode(tmp_path):
    old = os.umask(0o022)
    try:
        res = CliRunner().invoke(
            app,
            [
                "collect",
                "pendulum",
                "--points",
                "10",
                "--draws",
                "100",
                "--out",
                str(tmp_path / "x.npz"),
                "--json",
                str(tmp_path / "c.json"),
            ],
        )
    finally:
        os.umask(old)
    assert res.exit_code == 0, res.output
    for name in ("x.npz", "x.npz.json", "c.json"):
        assert _mode(tmp_path / name) == 0o644


def test_check_writable(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match=r"^--out: cannot write .*'.*f' is a file, not a folder"):
        check_writable(tmp_path / "f" / "inside" / "x.npz", "--out")
    with pytest.raises(ConfigError, match=r"^--json: .* is a folder"):
        check_writable(tmp_path, "--json")
    assert (
        check_writable(tmp_path / "new" / "deeper" / "x.json", "--json")
        == tmp_path / "new" / "deeper" / "x.json"
    )
    assert not (tmp_path / "new").exists()  # the check creates nothing


@pytest.mark.parametrize(
    "argv, option",
    [
        (
            ["collect", "pendulum", "--points", "200", "--draws", "5000000", "--out", "{F}/inside/x.npz"],
            "--out",
        ),
        (
            [
                "collect",
                "pendulum",
                "--points",
                "200",
                "--draws",
                "5000000",
                "--out",
                "{D}/x.npz",
                "--json",
                "{F}/c.json",
            ],
            "--json",
        ),
        (["simulate", "pendulum", "--trajectories", "100000", "--json", "{F}/x/s.json"], "--json"),
        (["run", "pendulum", "--record", "{F}/r.rrd"], "--record"),
        (["run", "pendulum", "--json", "{D}"], "--json"),
        (["verify", "pendulum", "--json", "{F}/v.json"], "--json"),
    ],
)
def test_unwritable_output_fails_before_work(tmp_path, argv, option):
    f = tmp_path / "file.npz"
    f.write_bytes(b"keep")
    argv = [a.replace("{F}", str(f)).replace("{D}", str(tmp_path)) for a in argv]
    res = CliRunner().invoke(app, argv)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {option}:"), res.output
    assert f.read_bytes() == b"keep"
