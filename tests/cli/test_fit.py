"""The `fit` command: JSON keys, evaluation against the oracle, and its errors."""

import json

from typer.testing import CliRunner

from ddscbf_gp import Learned
from ddscbf_gp.cli import app


def test_fit_gp_and_mlp(tmp_path):
    runner = CliRunner()
    data = tmp_path / "d.npz"
    res = runner.invoke(app, ["collect", "pendulum", "--points", "60", "--draws", "5000", "--out", str(data)])
    assert res.exit_code == 0, res.output
    for learner, margin in (("gp", "lederer"), ("mlp", "paper")):
        js, model = tmp_path / f"{learner}.json", tmp_path / f"{learner}.pt"
        res = runner.invoke(
            app,
            [
                "fit",
                str(data),
                "--learner",
                learner,
                "--margin",
                margin,
                "--out",
                str(model),
                "--json",
                str(js),
            ],
        )
        assert res.exit_code == 0, res.output
        out = json.loads(js.read_text())
        assert set(out) >= {
            "learner",
            "margin",
            "global_margin",
            "sup_error",
            "rmse",
            "sup_abs_delta",
            "coverage",
            "fit_seconds",
            "jitter_escalations",
        }
        assert out["global_margin"] >= 0 and out["sup_error"] >= 0 and 0 <= out["coverage"]["margin"] <= 1
        assert Learned.load(model).model is not None  # one bundle, like fit on logs
    gp = json.loads((tmp_path / "gp.json").read_text())
    assert gp["sup_error"] < 0.2 * gp["sup_abs_delta"] and gp["coverage"]["margin"] >= 0.95
    assert json.loads((tmp_path / "mlp.json").read_text())["coverage"]["1sd"] is None


def test_fit_errors(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["fit", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "m.pt")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(
        app, ["fit", str(tmp_path / "missing.npz"), "--learner", "svm", "--out", str(tmp_path / "m.pt")]
    )
    assert res.exit_code == 2 and "learner" in res.output
