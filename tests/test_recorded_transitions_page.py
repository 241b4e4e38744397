"""Walk the docs page "Recorded transitions (no simulator)" literally on a user system without b."""

import re
import shlex
import textwrap
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from ddscbf_gp.cli import app

PAGE = Path(__file__).resolve().parent.parent / "docs" / "tutorials" / "recorded-transitions.md"

USER_SYSTEM = textwrap.dedent(
    """
    import torch
    from ddscbf_gp import Box, make_system

    def make():
        return make_system(
            name="mine-no-b",
            f=lambda x: -0.5 * x,
            g=lambda x: torch.stack([torch.ones_like(x[:, 0]), torch.zeros_like(x[:, 0])], -1).unsqueeze(-1),
            h=lambda x: 1.0 - (x * x).sum(-1),
            domain=Box(low=(-1.5, -1.5), high=(1.5, 1.5)),
            inputs=Box(low=(-1.0,), high=(1.0,)),
            noise_dim=2,
        )
    """
)


def _section() -> str:
    return PAGE.read_text()


def _write_transitions(path: Path, seed: int = 0) -> None:
    """Transitions of the user's (unknown to the library) diffusion b = 0.3·diag(1 + 0.5 x₁, 1)."""
    rng = np.random.default_rng(seed)
    G, m, dt = 30, 40, 0.01
    r = 0.9 * np.sqrt(rng.uniform(size=G))
    a = rng.uniform(0, 2 * np.pi, size=G)
    pts = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    x = np.repeat(pts, m, axis=0)
    u = np.zeros((G * m, 1))
    b = 0.3 * np.stack([1 + 0.5 * x[:, 0], np.ones(G * m)], -1)
    x_next = x + (-0.5 * x) * dt + b * np.sqrt(dt) * rng.standard_normal(x.shape)
    np.savez(path, x=x, x_next=x_next, u=u, dt=np.array(dt), group=np.repeat(np.arange(G), m))


def test_recorded_transitions_page_runs_as_written(tmp_path, monkeypatch):
    sec = _section()
    code = re.findall(r"```python\n(.*?)```", sec, re.S)
    cmds = [
        ln.split("#")[0].strip()
        for blk in re.findall(r"```bash\n(.*?)```", sec, re.S)
        for ln in blk.splitlines()
    ]
    cmds = [c for c in cmds if c]
    assert len(code) == 1 and code[0].count("ds.save(") == 1
    assert any(c.startswith("ddscbf-gp fit data.npz") for c in cmds) and any(
        c.startswith("ddscbf-gp inspect data.npz") for c in cmds
    )
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_system.py").write_text(USER_SYSTEM)
    _write_transitions(tmp_path / "transitions.npz")
    exec(compile(code[0], str(PAGE.name), "exec"), {})  # noqa: S102 - the page's snippet, verbatim
    assert (tmp_path / "data.npz").is_file()
    runner = CliRunner()
    for cmd in cmds:
        argv = shlex.split(cmd)
        assert argv[0] == "ddscbf-gp"
        res = runner.invoke(app, argv[1:])
        assert res.exit_code == 0, f"{cmd}\n{res.output}"
        assert "Traceback" not in res.output
        assert "no oracle" in res.output  # the oracle-based evaluation is skipped with a note
    assert (tmp_path / "m.pt").is_file()


def test_dataset_records_spec_and_system_override(tmp_path, monkeypatch):
    from ddscbf_gp import load_system
    from ddscbf_gp.data import Dataset, from_transitions, load_transitions

    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_system.py").write_text(USER_SYSTEM)
    _write_transitions(tmp_path / "transitions.npz")
    arr = load_transitions("transitions.npz")
    system = load_system("my_system.py:make")
    ds = from_transitions(system, arr["x"], arr["x_next"], arr["u"], arr["dt"], group=arr.get("group"))
    ds.save("data.npz")
    rec = Dataset.load("data.npz").system
    assert rec["spec"] == f"{(tmp_path / 'my_system.py').resolve()}:make" and rec["has_oracle"] is False
    # a system built in code (no load spec): the commands say it cannot be resolved and show --system
    from ddscbf_gp.data import Dataset as D

    bare = D(**{**ds.__dict__, "system": {k: v for k, v in rec.items() if k != "spec"}})
    bare.save("bare.npz")
    runner = CliRunner()
    for cmd in (["fit", "bare.npz", "--out", "b.pt"], ["inspect", "bare.npz"]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 2, res.output
        assert (
            "cannot be resolved" in res.output and "--system" in res.output and "Traceback" not in res.output
        )
    res = runner.invoke(app, ["fit", "bare.npz", "--out", "b.pt", "--system", "my_system.py:make"])
    assert res.exit_code == 0, res.output
    # the bundle records the system's spec
    from ddscbf_gp import Learned

    assert Learned.load("b.pt").data["system_spec"]["spec"].endswith("my_system.py:make")
    # a --system of the wrong dimension is refused, naming n
    res = runner.invoke(app, ["inspect", "bare.npz", "--system", "benchmark4d"])
    assert res.exit_code == 2 and "n=4" in res.output


def test_concise_reprs(tmp_path):
    from ddscbf_gp import load_system
    from ddscbf_gp.data import CollectConfig, collect
    from ddscbf_gp.learners import fit_gp, fit_mlp
    from ddscbf_gp.margins import compute_margin

    system = load_system("pendulum")
    ds = collect(system, CollectConfig(points=20, draws=200, seed=0))
    y, se = ds.estimate()
    gp = fit_gp(ds.points, y, se, restarts=1, seed=0)
    mlp = fit_mlp(ds.points, y, epochs=5, seed=0)
    m = compute_margin(
        "beta",
        gp,
        X=ds.points,
        y=y,
        se=se,
        bias_bound=ds.bias_bound(),
        grid=system.barrier.dense_points(200),
        domain=system.dynamics.domain,
        beta=2.0,
    )
    for obj, head in (
        (ds, "Dataset(N=20"),
        (gp, "GPModel("),
        (mlp, "MLPModel("),
        (m, "Margin(kind='beta'"),
        (system, "System(name='pendulum'"),
        (gp.predict(ds.points), "Prediction(B=20"),
    ):
        r = repr(obj)
        assert r.startswith(head), r
        assert "\n" not in r and "tensor(" not in r and len(r) < 200, r
