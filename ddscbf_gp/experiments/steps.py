"""The steps of an experiment run: the nominal controller and initial states, fitting the GP (with its
margin) and the MLP, and the closed-loop Monte Carlo of every method (:func:`simulate_methods`)."""

from __future__ import annotations

import time

import torch

from ..controllers import Controller, make_nominal
from ..data import Dataset
from ..errors import ConfigError
from ..filters import make_filter
from ..montecarlo import rollout
from ..sde import make_generator, named_seed
from ..systems import System
from .schema import Experiment


def nominal_controller(exp: Experiment, system: System) -> Controller:
    """The experiment's ``[nominal]`` controller (:func:`ddscbf_gp.controllers.make_nominal`)."""
    nc = exp.nominal
    return make_nominal(system, nc.kind, K=nc.K, gamma=nc.gamma)


def initial_states(exp: Experiment, system: System, nominal: Controller) -> torch.Tensor:
    """``(K, n)`` initial states per ``exp.x0`` (seeded by ``exp.seed``)."""
    gen = make_generator(named_seed(exp.seed, "x0"))
    K = exp.trajectories
    h_min = max(exp.x0.h_min, 1e-9)
    if exp.x0.kind == "uniform":
        return system.barrier.sample(K, gen, h_min=h_min)
    if exp.x0.kind == "start":
        raise ConfigError(
            "x0.kind: 'start' needs a multi-barrier system with a start distribution; use 'uniform'"
        )
    horizon = exp.x0.horizon or exp.horizon
    pol = lambda x: system.dynamics.inputs.clip(nominal(x))  # noqa: E731
    kept, have = [], 0
    for _ in range(200):
        cand = system.barrier.sample(max(4 * K, 1000), gen, h_min=h_min)
        res = rollout(system, pol, cand, dt=exp.dt, horizon=horizon, seed=0, noise=False)
        sel = cand[torch.as_tensor(~res.safe & ~res.left_domain)]
        kept.append(sel)
        have += sel.shape[0]
        if have >= K:
            return torch.cat(kept)[:K]
    raise ConfigError(
        "x0: the noise-free nominal controller leaves C from almost no state; use x0.kind = 'uniform'"
    )


def drift_delta_share(exp: Experiment, system: System) -> float:
    """The confidence each bound gets: δ, or with ``gp.drift = "learn"`` δ/(1 + k) for Δ and each of the k
    drift coordinates that are tested (a union bound, :mod:`ddscbf_gp.learners.drift`)."""
    if exp.gp.drift != "learn":
        return exp.gp.delta
    from ..margins.drift import drift_share

    return drift_share(exp.gp.delta, exp.gp.drift_structure, system.n)


def fit_drift_model(exp: Experiment, system: System, source, *, share: float | None = None):
    """The drift error model of ``gp.drift = "learn"`` (``None`` if ``known``) from a :class:`Dataset`'s
    per-point innovations or the drift cells of a trajectory log (:func:`~ddscbf_gp.data.cells.drift_cells`).
    ``share``: each tested row's δ when the caller splits δ itself (several barriers: one union bound)."""
    if exp.gp.drift != "learn":
        return None
    from ..margins.drift import fit_drift_with_margins

    g = exp.gp
    return fit_drift_with_margins(
        source,
        system,
        structure=g.drift_structure,
        dropped_bound=g.drift_bound,
        delta=g.delta,
        margin=g.margin,
        beta=g.beta,
        kernel=g.kernel,
        mean=g.mean,
        restarts=g.restarts,
        optimizer=g.optimizer,
        seed=exp.seed,
        share=share,
    )


def fit_gp_model(exp: Experiment, system: System, ds: Dataset):
    """The GP on the dataset's estimator and its margin (``exp.gp``); returns ``(gp, margin)``.

    With ``gp.drift = "learn"`` the targets are the quadratic-variation estimates centred on each point's
    mean innovation (:meth:`Dataset.centred_estimate`: the drift error does not bias them) and the margin
    takes its share of δ (:func:`drift_delta_share`)."""
    from ..learners.gp import fit_gp_config
    from ..margins import compute_margin, resolve_margin_kind
    from ..margins.band import warn_if_few_draws

    if exp.gp.drift == "learn":
        if ds.estimator != "quadratic_variation":
            raise ConfigError(
                f"data.estimator: {ds.estimator!r} absorbs the drift error ∇h·d into Δ̂; gp.drift = 'learn' needs "
                "estimator = 'quadratic_variation'"
            )
        y, se = ds.centred_estimate(system.barrier)
    else:
        y, se = ds.estimate()
    gp = fit_gp_config(ds.points, y, se, exp.gp.fit_config(seed=exp.seed))
    grid = system.margin_grid(seed=exp.seed)
    bias_fn = ds.bias_function(system)
    warn_if_few_draws(resolve_margin_kind(exp.gp.margin, system.n), ds.counts)
    margin = compute_margin(
        exp.gp.margin,
        gp,
        X=ds.points,
        y=y,
        se=se,
        bias_bound=bias_fn(ds.points),
        bias_fn=bias_fn,
        grid=grid,
        domain=system.dynamics.domain,
        delta=drift_delta_share(exp, system),
        beta=exp.gp.beta,
        epsilon=exp.gp.epsilon,
        seed=exp.seed,
    )
    return gp, margin


def fit_mlp_model(exp: Experiment, ds: Dataset):
    """The paper's MLP on ``exp.mlp.estimator``'s estimates of the same samples (default ``paper``)."""
    from ..learners import fit_mlp

    y_nn, _ = ds.estimate(exp.mlp.estimator)
    return fit_mlp(ds.points, y_nn, epochs=exp.mlp.epochs, lr=exp.mlp.lr, seed=exp.seed)


def fit_models(exp: Experiment, system: System, ds: Dataset):
    """``(gp, margin, mlp)``: the GP with its margin on the experiment's estimator and the paper's MLP."""
    gp, margin = fit_gp_model(exp, system, ds)
    return gp, margin, fit_mlp_model(exp, ds)


def brownian_seed(exp) -> int:
    """The seed of the Brownian paths every method of ``exp`` runs on (common random numbers)."""
    return named_seed(exp.seed, "brownian")


def simulate_methods(
    exp, system, nominal, x0, methods, *, gp=None, mlp=None, margin=None, drift=None, record=0, timings=None
) -> dict:
    """Closed-loop Monte Carlo of ``methods`` from ``x0 (K, n)`` on common random numbers (the same Brownian
    paths for every method); ``gp``/``margin`` (and a learned ``drift``) serve ``ddscbf-gp``, ``mlp`` serves
    ``ddscbf-nn``. Per-method seconds go to ``timings["mc:METHOD"]``."""
    results = {}
    noise_seed = brownian_seed(exp)
    for method in methods:
        t = time.perf_counter()
        filt = make_filter(
            method,
            system,
            nominal,
            exp.filter,
            model=mlp if method == "ddscbf-nn" else gp,
            margin=margin if method == "ddscbf-gp" else None,
            drift=drift if method == "ddscbf-gp" else None,
        )
        results[method] = rollout(
            system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=noise_seed, record=record
        )
        if timings is not None:
            timings[f"mc:{method}"] = time.perf_counter() - t
    return results
