"""The public loop API: learn / LearnedDelta / Shield (shapes, types, the single-state path, bundles)."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ddscbf_gp
from ddscbf_gp import LearnedDelta, ModelError, ShapeError, Shield, learn, load_system
from ddscbf_gp.data import CollectConfig, collect
from ddscbf_gp.filters import FilterConfig, make_filter
from ddscbf_gp.learned import system_fingerprint
from ddscbf_gp.margins import compute_margin

ROOT = Path(__file__).resolve().parent.parent
UNICYCLE = str(ROOT / "examples" / "unicycle_obstacle.py") + ":make_system_factory"


@pytest.fixture(scope="module")
def pendulum():
    return load_system("pendulum")


@pytest.fixture(scope="module")
def learned(pendulum):
    return learn(pendulum, points=60, draws=2_000, seed=0, margin="lederer")


def _states(system, B, seed):
    gen = torch.Generator().manual_seed(seed)
    x = system.barrier.sample(B, gen)
    lo, hi = system.dynamics.inputs.low[0], system.dynamics.inputs.high[0]
    u = torch.empty(B, system.p, dtype=torch.float64).uniform_(
        2 * lo, 2 * hi, generator=gen
    )  # some outside U
    return x, u


# -- the single-state path against the batched path --------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"mode": "strict", "epsilon": 2.0},
        {"margin_scope": "global"},
        {"alpha": 5.0},
    ],
)
@pytest.mark.parametrize("use_learned", [False, True])
def test_single_state_path_equals_batched_path(pendulum, learned, kw, use_learned):
    shield = Shield(pendulum, learned if use_learned else None, **kw)
    assert shield._fast
    x, u = _states(pendulum, 400, seed=3)
    batch = shield.filter(x, u)  # the batched SafetyFilter path (B > 1)
    for i in range(x.shape[0]):
        one = shield.filter(x[i].numpy(), u[i].numpy())
        assert abs(float(shield(x[i], u[i])[0]) - float(batch.u[i, 0])) <= 1e-9
        assert abs(float(one.u[0]) - float(batch.u[i, 0])) <= 1e-9
        for name in ("constraint", "margin", "delta", "h"):
            assert abs(getattr(one, name) - float(getattr(batch, name)[i])) <= 1e-9, name
        assert one.status == batch.status[i] and one.fallback == bool(batch.fallback[i])
    if kw.get("mode") == "strict":  # the case exercises both branches
        assert 0 < int(batch.fallback.sum()) < x.shape[0]


def test_shield_batched_path_is_the_filter_of_the_experiments(pendulum, learned):
    """Shield(x, nominal(x)) at a batch equals make_filter(...)(x): the same QP as the pinned runs."""
    x, _ = _states(pendulum, 300, seed=5)
    for lrn, method in ((None, "cbf"), (learned, "ddscbf-gp")):
        kw = {} if lrn is None else {"model": lrn.model, "margin": lrn.margin}
        filt = make_filter(method, pendulum, pendulum.nominal, FilterConfig(), **kw)
        ref = filt(x)
        got = Shield(pendulum, lrn)(x, pendulum.nominal(x))
        assert torch.equal(got, ref.u)


def test_single_state_path_other_learners(pendulum, tmp_path):
    """A non-exact-GP learner (here the MLP) takes the torch Δ̂ at B = 1 and still equals the batched path."""
    ld = learn(pendulum, points=40, draws=1_000, seed=1, learner="mlp", margin="none")
    back = LearnedDelta.load(ld.save(tmp_path / "mlp.pt"), system=pendulum)
    assert back.learner == "mlp" and back.margin.model is back.model
    shield = Shield(pendulum, ld)
    assert shield.method == "ddscbf-nn" and shield._gp is None
    x, u = _states(pendulum, 50, seed=6)
    batch = shield.filter(x, u)
    for i in range(50):
        assert abs(float(shield(x[i], u[i])[0]) - float(batch.u[i, 0])) <= 1e-9
    assert torch.equal(Shield(pendulum, back)(x, u), batch.u)


# -- layouts, types, errors ----------------------------------------------------------------------


def test_layout_and_type_follow_x(pendulum, learned):
    shield = Shield(pendulum, learned)
    x, u = _states(pendulum, 4, seed=7)
    out = shield(x[0].numpy(), u[0].numpy())
    assert isinstance(out, np.ndarray) and out.shape == (1,) and out.dtype == np.float64
    out = shield(x.numpy(), u.numpy())
    assert isinstance(out, np.ndarray) and out.shape == (4, 1)
    out = shield(x[:1], u[:1])
    assert isinstance(out, torch.Tensor) and out.shape == (1, 1)
    out = shield(x[0].float(), u[0].float())
    assert isinstance(out, torch.Tensor) and out.shape == (1,) and out.dtype == torch.float32
    res = shield.filter(x, u)
    assert isinstance(res.u, torch.Tensor) and res.u.shape == (4, 1) and res.margin.shape == (4,)
    assert isinstance(res.status, tuple) and len(res.status) == 4
    one = shield.filter(x[0].tolist(), u[0].tolist())
    assert isinstance(one.u, np.ndarray) and isinstance(one.margin, float) and isinstance(one.fallback, bool)
    mean, m = learned.predict(x[0].numpy())
    assert isinstance(mean, np.ndarray) and mean.shape == () and float(m) > 0
    mean, m = learned.predict(x)
    assert mean.shape == (4,) and torch.equal(m, learned.margin.pointwise(x))


@pytest.mark.parametrize(
    "x, u, match",
    [
        (np.zeros(3), np.zeros(1), r"x: got shape \(3,\), expected \(2,\) or \(B, 2\)"),
        (np.zeros((4, 2, 1)), np.zeros(1), r"x: got shape \(4, 2, 1\)"),
        (np.zeros(2), np.zeros(2), r"u_nom: got shape \(2,\), expected \(1,\)"),
        (np.zeros((3, 2)), np.zeros((2, 1)), r"u_nom: got shape \(2, 1\), expected \(B, p\) = \(3, 1\)"),
        (np.zeros(2), np.zeros((1, 1)), r"u_nom: got shape \(1, 1\), expected \(1,\)"),
    ],
)
def test_shape_errors_name_the_parameter(pendulum, x, u, match):
    shield = Shield(pendulum)
    with pytest.raises(ShapeError, match=match):
        shield(x, u)
    with pytest.raises(ShapeError, match=match):
        shield.filter(x, u)


def test_non_finite_state_raises(pendulum):
    with pytest.raises(ddscbf_gp.DomainError, match="x: 1 non-finite"):
        Shield(pendulum)(np.array([np.nan, 0.0]), np.zeros(1))


def test_dynamics_barrier_pair_and_bad_arguments(pendulum, learned):
    pair = (pendulum.dynamics, pendulum.barrier)
    x, u = _states(pendulum, 20, seed=8)
    assert torch.equal(Shield(pair)(x, u), Shield(pendulum)(x, u))
    assert torch.equal(Shield(pair, learned)(x, u), Shield(pendulum, learned)(x, u))
    with pytest.raises(ddscbf_gp.ConfigError, match="system: got int"):
        Shield(3)
    with pytest.raises(ddscbf_gp.ConfigError, match="learned: got Margin"):
        Shield(pendulum, learned.margin)
    with pytest.raises(ddscbf_gp.ConfigError, match="qp: got 'cvxpy'"):
        Shield(pendulum, qp="cvxpy")
    with pytest.raises(ddscbf_gp.ConfigError, match="alpha"):
        Shield(pendulum, alpha=0.0)


def test_piqp_backend_agrees(pendulum, learned):
    x, u = _states(pendulum, 30, seed=9)
    ex, pq = Shield(pendulum, learned), Shield(pendulum, learned, qp="piqp")
    assert not pq._fast
    assert float((ex(x, u) - pq(x, u)).abs().max()) <= 1e-6
    assert abs(float(ex(x[0], u[0])[0]) - float(pq(x[0], u[0])[0])) <= 1e-6


# -- the margin belongs to its model; fingerprints; bundles ---------------------------------------


def test_margin_of_another_model_is_refused(pendulum, learned):
    other = learn(pendulum, points=40, draws=1_000, seed=2, margin="beta")
    with pytest.raises(ModelError, match="margin: was computed for another model"):
        LearnedDelta(
            model=learned.model,
            margin=other.margin,
            fingerprint=learned.fingerprint,
            learner="gp",
            config={},
            data={},
            versions={},
        )


def test_shield_refuses_learned_delta_of_another_system(learned):
    with pytest.raises(ModelError, match=r"differs in params"):
        Shield(load_system("pendulum", noise_scale=3.0), learned)
    with pytest.raises(ModelError, match=r"differs in p, d, domain, inputs"):
        Shield(load_system(UNICYCLE), learned)
    pend = load_system("pendulum")
    other = ddscbf_gp.Barrier(lambda x: 0.15 - (x * x).sum(-1), domain=pend.dynamics.domain)
    with pytest.raises(ModelError, match=r"differs in h \(barrier\), ∇h;"):
        Shield((pend.dynamics, other), learned)


def test_fingerprint_is_stable_and_sensitive(pendulum):
    a, b = system_fingerprint(pendulum), system_fingerprint(load_system("pendulum"))
    assert a["digest"] == b["digest"]
    assert system_fingerprint(load_system("pendulum", noise_scale=2.0))["digest"] != a["digest"]


def test_bundle_roundtrip(tmp_path, pendulum, learned):
    path = learned.save(tmp_path / "b.pt")
    raw = torch.load(path, weights_only=True)  # safe loading works on the bundle
    assert raw["format"] == "ddscbf_gp.LearnedDelta" and "torch" in raw["versions"]
    back = LearnedDelta.load(path, system=pendulum)
    x, u = _states(pendulum, 50, seed=10)
    for a, b in zip(learned.predict(x), back.predict(x), strict=True):
        assert torch.equal(a, b)
    assert back.margin.model is back.model and back.margin.global_value == learned.margin.global_value
    assert torch.equal(Shield(pendulum, back)(x, u), Shield(pendulum, learned)(x, u))
    assert back.summary()["data"] == learned.summary()["data"]
    assert re.fullmatch(
        r"LearnedDelta\(gp rbf, N=60, quadratic_variation data, lederer margin sup=.*\)", repr(back)
    )
    with pytest.raises(ModelError, match="differs in params"):
        LearnedDelta.load(path, system=load_system("pendulum", noise_scale=2.0))
    with pytest.raises(ModelError, match="does not exist"):
        LearnedDelta.load(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a bundle")
    with pytest.raises(ModelError, match="not a ddscbf-gp bundle"):
        LearnedDelta.load(tmp_path / "bad.pt")
    torch.save({"format": "something"}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="expected a 'ddscbf_gp.LearnedDelta' bundle"):
        LearnedDelta.load(tmp_path / "other.pt")


# -- one margin grid ------------------------------------------------------------------------------


def test_learn_from_a_dataset_uses_the_experiments_margin(pendulum):
    """learn(dataset) and the experiments' fit give the same GP margin: one grid (System.margin_grid)."""
    from ddscbf_gp.experiments import fit_gp_model, load_experiment

    exp = load_experiment("pendulum")
    ds = collect(pendulum, CollectConfig(points=40, draws=1_000, seed=4))
    gp, margin = fit_gp_model(exp, pendulum, ds)
    ld = learn(ds, system=pendulum, seed=exp.seed, margin=exp.gp.margin)
    assert ld.margin.global_value == margin.global_value
    grid = pendulum.margin_grid(seed=exp.seed)
    again = compute_margin("lederer", ld.model, grid=grid, domain=pendulum.dynamics.domain)
    assert again.global_value == ld.margin.global_value
    coarse = compute_margin(
        "lederer", ld.model, grid=pendulum.barrier.dense_points(400), domain=pendulum.dynamics.domain
    )
    assert coarse.global_value != ld.margin.global_value  # the grid matters, so choosing it in one place does


def test_cli_fit_uses_the_margin_grid(tmp_path, pendulum):
    import json

    from typer.testing import CliRunner

    from ddscbf_gp.cli import app

    ds = collect(pendulum, CollectConfig(points=40, draws=1_000, seed=4))
    ds = type(ds)(**{**ds.__dict__, "system": {**ds.system, "spec": "pendulum"}})
    ds.save(tmp_path / "d.npz")
    res = CliRunner().invoke(
        app,
        [
            "fit",
            str(tmp_path / "d.npz"),
            "--margin",
            "lederer",
            "--out",
            str(tmp_path / "m.pt"),
            "--json",
            str(tmp_path / "f.json"),
        ],
    )
    assert res.exit_code == 0, res.output
    fit = json.loads((tmp_path / "f.json").read_text())
    assert fit["global_margin"] == learn(tmp_path / "d.npz", seed=0, margin="lederer").margin.global_value


# -- the README snippet and the import surface ---------------------------------------------------


def _readme_snippet() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- snippet: own-loop[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, "README: the 'Use it in your own loop' snippet is missing"
    return m.group(1)


def test_readme_snippet_is_short():
    assert len(_readme_snippet().strip().splitlines()) <= 15


@pytest.mark.parametrize("spec", ["pendulum", UNICYCLE])
def test_readme_snippet_runs(tmp_path, monkeypatch, spec):
    code = _readme_snippet()
    assert 'load_system("pendulum")' in code
    code = code.replace('load_system("pendulum")', f"load_system({spec!r})")
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md:own-loop", "exec"), ns)  # noqa: S102 - the test runs the documented snippet
    assert (tmp_path / "learned.pt").is_file()
    shield, x = ns["shield"], ns["x"]
    assert shield.learned is not None and x.shape == (shield.n,)
    assert bool(shield.system.barrier.contains(x[None])[0])  # the filtered loop stayed in C


def test_core_import_needs_no_optional_packages():
    code = (
        "import sys, ddscbf_gp; "
        "bad = [m for m in ('gymnasium', 'rerun', 'cvxpy', 'matplotlib', 'jinja2') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"import ddscbf_gp imported {out.stdout.strip()}"


def test_public_names():
    for name in ("learn", "LearnedDelta", "Shield", "ShieldOutput"):
        assert name in ddscbf_gp.__all__ and hasattr(ddscbf_gp, name)
    assert (Path(ddscbf_gp.__file__).parent / "py.typed").is_file()


def test_single_state_path_matern_kernel(pendulum):
    ld = learn(pendulum, points=40, draws=1_000, seed=3, kernel="matern52", restarts=1, margin="lederer")
    shield = Shield(pendulum, ld)
    assert shield._gp is not None and shield._gp.kernel == "matern52"
    x, u = _states(pendulum, 200, seed=11)
    batch = shield.filter(x, u)
    for i in range(200):
        one = shield.filter(x[i].numpy(), u[i].numpy())
        assert abs(float(one.u[0]) - float(batch.u[i, 0])) <= 1e-9
        assert (
            abs(one.margin - float(batch.margin[i])) <= 1e-9
            and abs(one.delta - float(batch.delta[i])) <= 1e-9
        )


@pytest.mark.parametrize("R", [None, ((2.0, 0.0), (0.0, 0.5))])
def test_single_state_path_several_inputs(R):
    """p = 2 (the examples/ system): the float vector QP equals the batched exact solver."""
    system = load_system(UNICYCLE)
    ld = learn(system, points=40, draws=1_000, seed=0, restarts=1, margin="lederer")
    for lrn, kw in ((None, {}), (ld, {}), (None, {"mode": "strict", "epsilon": 1.0})):
        shield = Shield(system, lrn, R=R, **kw)
        x, u = _states(system, 300, seed=12)
        batch = shield.filter(x, u)
        active = 0
        for i in range(300):
            one = shield.filter(x[i].numpy(), u[i].numpy())
            assert np.abs(one.u - batch.u[i].numpy()).max() <= 1e-9
            assert torch.equal(torch.as_tensor(shield(x[i], u[i])), torch.as_tensor(one.u))
            assert abs(one.constraint - float(batch.constraint[i])) <= 1e-9 and one.status == batch.status[i]
            active += (not one.fallback) and abs(one.constraint) < 1e-9
        assert active > 10  # the constraint is active at many states: the breakpoint search is exercised
