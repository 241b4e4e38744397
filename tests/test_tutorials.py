"""Every tutorial script of the docs site runs, at small sizes, and its page includes it verbatim.

Each script in ``examples/`` that a tutorial page includes (``--8<-- "examples/NAME.py"``) has a ``main(...)``
taking its sizes; the tests call it in a temporary folder with reduced sizes and check what it returns.
"""

from __future__ import annotations

import logging
import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TUTORIALS = ROOT / "docs" / "tutorials"


def _main(name: str):
    return runpy.run_path(str(ROOT / "examples" / f"{name}.py"))["main"]


def test_every_tutorial_page_includes_a_script_that_has_a_test():
    included = {}
    for page in sorted(TUTORIALS.glob("*.md")):
        for script in re.findall(r'--8<-- "examples/([\w-]+)\.py"', page.read_text()):
            included[script] = page.name
    tested = {n.removeprefix("test_").removesuffix("_runs") for n in globals() if n.startswith("test_")}
    assert len(included) >= 6, included
    for script, page in included.items():
        assert (ROOT / "examples" / f"{script}.py").is_file(), f"{page} includes a missing script {script}"
        assert script in tested, f"examples/{script}.py (in {page}) has no test_{script}_runs"


def test_your_system_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = _main("your_system")(states=64, horizon=1.0)
    assert (out["n"], out["p"], out["d"]) == (2, 1, 1)
    assert out["sup_h"] == pytest.approx(1.0, abs=1e-6)  # h = 1 − x₁² − ½x₂², its max 1 at 0
    assert 0.0 <= out["safe_rate"] <= 1.0


def test_shield_loop_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = _main("shield_loop")(points=30, draws=500, plants=16, steps=60, margin="lederer")
    assert (tmp_path / "learned.pt").is_file()
    assert set(out["safe"]) == {"no shield", "CBF shield", "DDSCBF-GP shield"}
    assert out["u"].shape == (1,)


def test_logs_to_sigma_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = _main("logs_to_sigma")(episodes=100, transitions=2_000, cells_per_dim=8, margin="lederer")
    assert (tmp_path / "log.csv").is_file() and (tmp_path / "sigma.pt").is_file()
    assert len(out) == 2  # the system's barrier and the one written after the data
    for res in out.values():
        assert res["sup_margin"] > 0


def test_model_mismatch_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = _main("model_mismatch")(points=60, draws=3000, plants=60, steps=300, margin="lederer")
    assert (tmp_path / "mismatch.pt").is_file()
    assert out["tests"][1]["decision"] == "learned" and out["tests"][0]["decision"] == "declared zero"
    assert out["safe"]["Δ and drift learned"] > out["safe"]["Δ model, f trusted"] + 0.3


def test_several_barriers_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rates = _main("several_barriers")(trajectories=10, points=20, draws=200, horizon=0.5)
    assert set(rates) == {"cbf", "scbf", "ddscbf-gp"}
    assert all(0.0 <= r <= 1.0 for r in rates.values())


def test_dask_sweep_runs(tmp_path):
    """On an in-process Dask client started and closed here (127.0.0.1 only); a second call resumes."""
    distributed = pytest.importorskip("distributed")
    main = _main("dask_sweep")
    small = {"trajectories": 10, "horizon": 0.3, "points": 10, "draws": 100, "replicates": 1}
    with distributed.Client(
        processes=False,
        n_workers=1,
        threads_per_worker=1,
        dashboard_address=None,
        silence_logs=logging.CRITICAL,
    ) as client:
        first = main(out=str(tmp_path / "sweep"), client=client, **small)
        again = main(out=str(tmp_path / "sweep"), client=client, **small)
    assert len(first) == 4  # noise 1, 10 × margin lederer, none
    assert [r["key"] for r in again] == [r["key"] for r in first]  # resumed: nothing recomputed
    assert {r["point"]["gp.margin"] for r in first} == {"lederer", "none"}


def test_verify_model_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    verdicts = _main("verify_model")(checks=("estimator_bias",), points=40, draws=1_000)
    assert set(verdicts) == {"estimator_bias"} and verdicts["estimator_bias"] in (
        "pass",
        "fail",
        "inconclusive",
    )
    rule = runpy.run_path(str(ROOT / "examples" / "verify_model.py"))["verdict_rule"]()
    assert rule == {
        "every control fails": "pass",
        "a control holds": "inconclusive",
        "no control": "inconclusive",
    }
