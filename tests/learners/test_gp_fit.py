"""The exact GP fit reports convergence, warns when it did not converge or lost restarts,
surfaces gpytorch NumericalWarnings, and the L-BFGS fit on the analytic MLL matches gpytorch's MLL."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from ddscbf_gp.box import Box
from ddscbf_gp.errors import FitWarning
from ddscbf_gp.learners import fit_gp, gp_fit, gpytorch_model

DOMAIN = Box(low=(-2.0, -2.0), high=(2.0, 2.0))


def _data(seed=5, N=80):
    g = torch.Generator().manual_seed(seed)
    X = DOMAIN.uniform(N, g)
    se = 0.001 + 0.002 * torch.rand(N, generator=g, dtype=torch.float64)
    y = (
        -0.03 * X[:, 0] ** 2
        + 0.01 * torch.sin(X[:, 1])
        + se * torch.randn(N, generator=g, dtype=torch.float64)
    )
    return X, y, se


@pytest.fixture(scope="module")
def data():
    return _data()


def test_lbfgs_converges_with_same_or_better_mll_than_adam(data):
    X, y, se = data
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)  # the default fit must converge silently
        new = fit_gp(X, y, se, seed=0)
    info = new.fit_info
    assert info["optimizer"] == "lbfgs" and info["converged"] is True
    assert info["iterations"] >= 1 and info["failed_restarts"] == 0 and len(info["restarts"]) == 3
    assert info["projected_gradient_norm"] <= 1e-4
    with pytest.warns(FitWarning, match="did not converge"):  # 200 fixed Adam steps stop short here
        old = fit_gp(X, y, se, seed=0, optimizer="adam")
    assert old.fit_info["optimizer"] == "adam" and old.fit_info["converged"] is False
    # same or better marginal likelihood (per-point negative MLL: lower is better)
    assert info["best_neg_mll"] <= old.fit_info["best_neg_mll"] + 1e-9
    assert "converged=True" in repr(new)


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_analytic_mll_and_gradient_match_gpytorch(kernel, data):
    import gpytorch

    from ddscbf_gp.learners._exact_mll import ExactMLL, Layout

    X, y, se = data
    Z = (X - X.min(0).values) / (X.max(0).values - X.min(0).values)
    yn = (y - y.mean()) / y.std()
    noise = (se / y.std()) ** 2
    lay = Layout(n=2, constant=True, learn_noise=True, ls_bounds=(5e-3, 1e2), noise_floor=1e-8)
    fun = ExactMLL(kernel, Z, yn, noise, lay)
    ls, os_, c, add = torch.tensor([0.4, 0.9], dtype=torch.float64), 1.7, 0.1, 2e-3
    th = lay.pack(ls, os_, c, add)
    loss, grad = fun(th)
    lik = gpytorch_model.make_likelihood(noise, True)
    mod = gpytorch_model.exact_module_class()(Z, yn, lik, kernel, "constant").to(torch.float64)
    gpytorch_model.set_hypers(mod, lik, ls, os_, c, add)
    mod.train()
    lik.train()
    with gpytorch.settings.max_cholesky_size(10**9), torch.no_grad():
        ref = -float(gpytorch.mlls.ExactMarginalLogLikelihood(lik, mod)(mod(Z), yn))
    assert abs(loss - ref) <= 1e-7 * max(1.0, abs(ref))
    h = 1e-6  # central differences: truncation O(h²) ≈ 1e-12, rounding O(eps/h) ≈ 1e-10
    fd = np.array([(fun(th + h * e)[0] - fun(th - h * e)[0]) / (2 * h) for e in np.eye(th.size)])
    assert np.abs(grad - fd).max() <= 1e-6


def test_adam_short_of_iterations_warns_once(data):
    X, y, se = data
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = fit_gp(X, y, se, optimizer="adam", iters=5, restarts=2)
    fits = [w for w in caught if issubclass(w.category, FitWarning)]
    assert len(fits) == 1 and "did not converge in 5 iterations" in str(fits[0].message)
    assert m.fit_info["converged"] is False and m.fit_info["iterations"] == 5


def test_failed_restart_is_counted_and_warned(data, monkeypatch):
    from ddscbf_gp.learners import _exact_mll

    X, y, se = data
    real, calls = _exact_mll.lbfgs, []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("planted failure in restart 1")
        return real(*a, **k)

    monkeypatch.setattr(_exact_mll, "lbfgs", flaky)
    with pytest.warns(FitWarning, match=r"1 of 3 restarts failed \(first: RuntimeError: planted failure"):
        m = fit_gp(X, y, se, seed=0)
    assert m.fit_info["failed_restarts"] == 1 and m.fit_info["restarts"][1]["error"].startswith(
        "RuntimeError"
    )


def test_gpytorch_numerical_warnings_are_surfaced(data, monkeypatch):
    from gpytorch.utils.warnings import NumericalWarning

    X, y, se = data
    real = gp_fit._train_exact

    def noisy(*a, **k):
        warnings.warn("planted: CG terminated early", NumericalWarning, stacklevel=1)
        return real(*a, **k)

    monkeypatch.setattr(gp_fit, "_train_exact", noisy)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = fit_gp(X, y, se, optimizer="adam", iters=400, restarts=1)
    fits = [str(w.message) for w in caught if issubclass(w.category, FitWarning)]
    assert len(fits) == 1 and "1 NumericalWarning(s) (first: planted: CG terminated early)" in fits[0]
    assert m.fit_info["gpytorch_numerical_warnings"] == 1


def test_optimizer_is_validated(data):
    from ddscbf_gp.errors import ConfigError

    X, y, se = data
    with pytest.raises(ConfigError, match="optimizer: got 'sgd'"):
        fit_gp(X, y, se, optimizer="sgd")


def test_cli_fit_json_reports_convergence(tmp_path):
    import json

    from typer.testing import CliRunner

    from ddscbf_gp.cli import app

    runner = CliRunner()
    data = tmp_path / "d.npz"
    assert (
        runner.invoke(
            app, ["collect", "pendulum", "--points", "40", "--draws", "2000", "--out", str(data)]
        ).exit_code
        == 0
    )
    for opt in ("lbfgs", "adam"):
        js = tmp_path / f"{opt}.json"
        res = runner.invoke(
            app,
            [
                "fit",
                str(data),
                "--optimizer",
                opt,
                "--margin",
                "beta",
                "--out",
                str(tmp_path / "m.pt"),
                "--json",
                str(js),
            ],
        )
        assert res.exit_code == 0, res.output
        out = json.loads(js.read_text())
        assert out["optimizer"] == opt and isinstance(out["converged"], bool)
        assert (
            out["iterations"] >= 1 and out["failed_restarts"] == 0 and math.isfinite(out["neg_mll_per_point"])
        )
        # a fit that did not converge is said once, in one line
        assert res.output.count("warning:") == (0 if out["converged"] else 1)
        assert ("NOT converged" in res.output) == (not out["converged"])


def test_loss_noise_probe_sees_rounding_noise_and_not_a_smooth_objective():
    """``_exact_mll._loss_noise`` judges a failed line search: it must report the objective's own jitter (here
    1e-7, as an ill-conditioned K̃ gives) and next to nothing on a smooth objective. Fails if the probe steps are
    so large that the curvature reads as noise (the smooth case), or if it ignores the jitter."""
    import numpy as np

    from ddscbf_gp.learners._exact_mll import _loss_noise

    th = np.array([0.3, -1.2, 2.0])
    g = 2.0 * th

    def smooth(x, grad=False):
        return float(x @ x), None

    def jittery(x, grad=False):
        return float(x @ x) + 1e-7 * float(np.sin(1e12 * x).sum()), None

    assert _loss_noise(smooth, th, float(th @ th), g) < 1e-14
    assert _loss_noise(jittery, th, jittery(th)[0], g) > 1e-8
