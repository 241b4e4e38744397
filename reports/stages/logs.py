"""The report's ``logs`` stage: DDSCBF-GP from trajectory logs and from Algorithm-1 data at equal
transition counts, Δ-mode and Σ-mode, against the oracle SCBF on common random numbers.

Every unit runs one of :data:`EXPERIMENTS` (``pendulum-x10-logs``, ``polynomial-s010-logs``; at its own noise
scale) with one data source, one transition count M and one target, fits once and runs the closed loop with
each margin (the uniform ``lederer`` bound, the ``beta`` heuristic, ``none``) on the experiment's initial
states and Brownian paths, so its per-trajectory safe flags pair with the ``baselines`` unit's CBF and SCBF
flags. Algorithm-1 data at M transitions: N = :data:`ALG1_POINTS` reset states uniform in C × n = M / N
one-step draws. The ``margin-price`` unit runs the oracle SCBF itself with a margin r·|Δ(x)|, at the
Cramér–Rao floor r(M) of :func:`ddscbf_gp.stats.relative_sd_floor` and at fixed r: what a calibrated
margin costs at M transitions whatever the learner.

``python -m reports.studies.logs`` runs the same units outside the report (any sizes, one JSON file).
"""

from __future__ import annotations

import time
from pathlib import Path
from statistics import NormalDist

import numpy as np
import torch

from ddscbf_gp.sde import named_seed

_EXPERIMENTS_DIR = Path(__file__).resolve().parents[2] / "ddscbf_gp" / "experiments"
#: system name → the logs experiment of that system
EXPERIMENTS = {
    "pendulum": str(_EXPERIMENTS_DIR / "pendulum-x10-logs.toml"),
    "polynomial": str(_EXPERIMENTS_DIR / "polynomial-s010-logs.toml"),
}
EXPERIMENT = EXPERIMENTS["pendulum"]
MARGINS = ("lederer", "beta", "none")
ALG1_POINTS = 100
FIGURE_CELLS = 60  # cells per axis of the margin/density figure
#: the margin-price unit: transition counts whose Cramér–Rao margin is run, fixed relative margins, and the
#: one-sided confidence of the margin (z = 1.645 at δ = 0.05)
PRICE_TRANSITIONS = (1_000, 10_000, 100_000, 1_000_000)
PRICE_RELATIVE = ()  # fixed fractions r (none in the report: the four floors span 0.2–7 %)
PRICE_DELTA = 0.05


def logs_experiment(
    *,
    noise_scale: float,
    source: str,
    transitions: int,
    target: str,
    trajectories: int,
    system: str = "pendulum",
):
    """The experiment of one unit: the logs experiment of ``system`` with the source, size and target set."""
    from ddscbf_gp.experiments import load_experiment
    from ddscbf_gp.experiments.logs import episodes_for

    base = load_experiment(EXPERIMENTS[system])
    over: dict = {
        "noise_scale": noise_scale,
        "trajectories": trajectories,
        "gp.target": target,
        "gp.margin": "lederer",
    }
    if source == "algorithm1":
        n = max(1, transitions // ALG1_POINTS)
        over.update({"data.source": "algorithm1", "data.points": ALG1_POINTS, "data.draws": n})
    else:
        over.update({"data.transitions": transitions, "data.episodes": episodes_for(transitions)})
    return base.with_overrides(**over)


def flags(safe: np.ndarray) -> str:
    """Per-trajectory safe flags as a compact string of 0/1 (JSON payloads)."""
    return "".join("1" if s else "0" for s in np.asarray(safe, dtype=bool))


def unflag(s: str) -> np.ndarray:
    return np.frombuffer(s.encode(), dtype=np.uint8) == ord("1")


def _rate(safe: np.ndarray) -> dict:
    """Safe rate, Wilson 95 % interval and the flags of one method's Monte Carlo."""
    from ddscbf_gp.stats import wilson

    w = wilson(int(safe.sum()), safe.size)
    return {"safe_rate": w.rate, "ci95": [w.lo, w.hi], "safe": flags(safe)}


def _setup(exp):
    from ddscbf_gp.experiments import initial_states, nominal_controller
    from ddscbf_gp.systems import load_system

    system = load_system(exp.system, noise_scale=exp.noise_scale)
    nominal = nominal_controller(exp, system)
    return system, nominal, initial_states(exp, system, nominal)


def baselines(exp) -> dict:
    """CBF and the oracle SCBF on the experiment's initial states and Brownian paths."""
    from ddscbf_gp.experiments import simulate_methods

    system, nominal, x0 = _setup(exp)
    res = simulate_methods(exp, system, nominal, x0, ("cbf", "scbf"))
    out = {m: _rate(r.safe) for m, r in res.items()}
    return {"methods": out, "trajectories": int(x0.shape[0]), "noise_scale": exp.noise_scale}


def margin_price(
    exp,
    *,
    transitions=None,
    relative=PRICE_RELATIVE,
    delta: float = PRICE_DELTA,
    learned: tuple[str, ...] = (),
) -> dict:
    """The oracle SCBF with a margin ``r·|Δ(x)|``, on the experiment's initial states and Brownian paths, paired
    with the unit's own SCBF run (``scbf``: its flags), so the unit may use more trajectories than the others.

    ``r`` runs over the Cramér–Rao floor ``z_{1−δ}·√(2/(rank·M))`` for each M in ``transitions`` (rank =
    min(n, d)) — the smallest one-sided (1 − δ) pointwise margin that an unbiased estimator of Σ from M
    transitions can justify, even one that knows Σ up to a scale (:func:`ddscbf_gp.stats.relative_sd_floor`)
    — and over the fixed fractions ``relative``. ``learned``: margins (e.g. ``("beta", "none")``) with which
    DDSCBF-GP, fitted as the experiment says, also runs on the same states and paths (rows of kind
    ``learned``), so the learner and the floor are compared on one sample.

    Returns ``{system, noise_scale, trajectories K, delta, z, rank, scbf, runs}``: ``scbf`` and every row of
    ``runs`` carry ``safe_rate``, ``ci95`` and ``safe`` (the K per-trajectory flags as a 0/1 string,
    :func:`flags`); a row also has ``kind`` (``floor``/``fixed``/``learned``), ``transitions`` and ``relative`` r.
    """
    from ddscbf_gp.experiments import simulate_methods
    from ddscbf_gp.experiments.steps import brownian_seed
    from ddscbf_gp.filters import SafetyFilter
    from ddscbf_gp.montecarlo import rollout
    from ddscbf_gp.stats import relative_sd_floor

    system, nominal, x0 = _setup(exp)
    oracle, barrier = system.oracle, system.barrier  # the oracle baseline's own Δ (README, "The oracle rule")
    z = NormalDist().inv_cdf(1.0 - delta)
    rank = min(system.n, system.d)
    scbf = simulate_methods(exp, system, nominal, x0, ("scbf",))["scbf"]
    transitions = PRICE_TRANSITIONS if transitions is None else transitions
    cases = [("floor", int(M), z * relative_sd_floor(int(M), rank)) for M in transitions]
    cases += [("fixed", None, float(r)) for r in relative]
    rows = []
    for kind, M, r in cases:

        def fn(x, r=r):
            d = oracle.delta(x, barrier)
            return d, r * d.abs()

        filt = SafetyFilter(system, nominal, fn, exp.filter, name=f"scbf+{r:.4f}|Δ|")
        res = rollout(system, filt, x0, dt=exp.dt, horizon=exp.horizon, seed=brownian_seed(exp))
        rows.append({"kind": kind, "transitions": M, "relative": r, **_rate(res.safe)})
    if learned:
        payload, _ = learned_run(exp, margins=learned)
        for r in payload["runs"]:
            rows.append(
                {
                    "kind": "learned",
                    "transitions": payload["transitions"],
                    "relative": None,
                    "margin": r["margin"],
                    "target": payload["target"],
                    "source": payload["source"],
                    **{k: r[k] for k in ("safe_rate", "ci95", "safe", "max_excess", "margin_mean")},
                }
            )
    return {
        "system": system.name,
        "noise_scale": exp.noise_scale,
        "trajectories": int(x0.shape[0]),
        "delta": delta,
        "z": z,
        "rank": rank,
        "scbf": _rate(scbf.safe),
        "runs": rows,
    }


def fit(exp, system):
    """``(learner, margin, info, log)``: Algorithm-1 Δ-mode through the pinned pipeline, everything else through
    :func:`ddscbf_gp.experiments.logs.fit_logged`; ``log`` is the :class:`TransitionLog` fitted on (``None``
    for Algorithm-1 data), so the figure reuses it instead of collecting it again."""
    if exp.data.source == "algorithm1" and exp.gp.target == "delta":
        from ddscbf_gp.data import collect
        from ddscbf_gp.experiments import fit_gp_model

        ds = collect(system, exp.collect_config(), estimator=exp.data.estimator)
        gp, margin = fit_gp_model(exp, system, ds)
        return gp, margin, {"transitions": exp.data.points * exp.data.draws, "points": exp.data.points}, None
    from ddscbf_gp.experiments.logs import fit_logged

    learner, margin, data, info = fit_logged(exp, system)
    if exp.data.source == "algorithm1":
        info["transitions"] = exp.data.points * exp.data.draws
    return learner, margin, info, data


def learned_run(exp, *, margins=MARGINS, figure: bool = False) -> tuple[dict, dict]:
    """One fit, then the closed loop with each margin: ``(payload, arrays)`` (arrays: the figure's grids)."""
    from ddscbf_gp.experiments import simulate_methods
    from ddscbf_gp.margins import compute_margin, evaluate

    system, nominal, x0 = _setup(exp)
    t0 = time.perf_counter()
    learner, margin0, info, log = fit(exp, system)
    fit_s = time.perf_counter() - t0
    grid = system.barrier.grid(100)
    true = system.oracle.delta(grid, system.barrier)  # evaluation only (README, "The oracle rule")
    rows = []
    for kind in margins:
        tm = time.perf_counter()
        margin = (
            margin0
            if kind == exp.gp.margin
            else compute_margin(
                kind,
                learner,
                grid=system.margin_grid(seed=exp.seed),
                domain=system.dynamics.domain,
                delta=exp.gp.delta,
                beta=exp.gp.beta,
                seed=exp.seed,  # as the pipeline seeds it (the band names its streams from it)
            )
        )
        margin_seconds = time.perf_counter() - tm
        ev = evaluate(learner, margin, grid, true)
        t1 = time.perf_counter()
        res = simulate_methods(exp, system, nominal, x0, ("ddscbf-gp",), gp=learner, margin=margin)[
            "ddscbf-gp"
        ]
        rows.append(
            {
                "margin": kind,
                **_rate(res.safe),
                "fallbacks": int(res.fallbacks.sum()),
                "max_excess": ev["max_excess"],
                "max_excess_one_sided": ev["max_excess_one_sided"],
                "sup_error": ev["sup_error"],
                "sup_abs_delta": ev["sup_abs_delta"],
                "coverage_2sd": ev["coverage"]["2sd"],
                "margin_mean": float(margin.pointwise(grid).mean()),
                "mc_seconds": time.perf_counter() - t1,
                "margin_seconds": margin_seconds,
            }
        )
    payload = {
        "source": exp.data.source,
        "target": exp.gp.target,
        "noise_scale": exp.noise_scale,
        "transitions": int(info.get("transitions", exp.data.transitions or 0)),
        "episodes": info.get("episodes"),
        "reach": info.get("reach"),
        "fit_seconds": fit_s,
        "runs": rows,
    }
    arrays = figure_arrays(log, system, learner, margin0) if figure and log is not None else {}
    return payload, arrays


def figure_arrays(log, system, learner, margin) -> dict[str, np.ndarray]:
    """Grids of the figure over X (``FIGURE_CELLS`` per axis, n = 2): ``fig_counts (G, G)`` transitions of ``log``
    per cell, ``fig_margin``/``fig_error (G, G)`` m(x) and |Δ − Δ̂| at the cell centres (NaN outside C),
    ``fig_x``/``fig_y (G,)`` the centres."""
    tr = log.transitions(system)
    low, high = system.dynamics.domain.tensors(dtype=torch.float64)
    G = FIGURE_CELLS
    edges = [np.linspace(float(low[i]), float(high[i]), G + 1) for i in range(2)]
    counts, _, _ = np.histogram2d(tr.x[:, 0].numpy(), tr.x[:, 1].numpy(), bins=edges)
    centres = [0.5 * (e[1:] + e[:-1]) for e in edges]
    xx, yy = np.meshgrid(centres[0], centres[1], indexing="ij")
    pts = torch.as_tensor(np.stack([xx.ravel(), yy.ravel()], -1))
    inside = system.barrier.value(pts) >= 0
    m = margin.pointwise(pts)
    err = (learner.predict(pts).mean - system.oracle.delta(pts, system.barrier)).abs()  # evaluation only
    nan = torch.full_like(m, float("nan"))
    return {
        "fig_counts": counts,
        "fig_margin": torch.where(inside, m, nan).reshape(G, G).numpy(),
        "fig_error": torch.where(inside, err, nan).reshape(G, G).numpy(),
        "fig_x": centres[0],
        "fig_y": centres[1],
    }


def second_barrier_system(noise_scale: float):
    """The pendulum with a barrier written after the data: a tilted ellipse with an off-diagonal Hessian."""
    from ddscbf_gp.systems import make_system
    from ddscbf_gp.systems.pendulum import pendulum

    base = pendulum(noise_scale)
    s = 0.1 * noise_scale

    def b(x):
        out = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        out[:, 0, 0] = s * x[:, 0]
        return out

    def h(x):
        return 0.12 - 1.5 * x[:, 0] ** 2 - 0.8 * x[:, 0] * x[:, 1] - x[:, 1] ** 2

    return make_system(
        name="pendulum-h2",
        f=base.dynamics.f,
        g=base.dynamics.g,
        b=b,
        h=h,
        domain=base.dynamics.domain,
        inputs=base.dynamics.inputs,
        nominal=base.nominal,
        description="pendulum, barrier h2 = 0.12 − 1.5θ² − 0.8θθ̇ − θ̇²",
    )


def second_barrier(exp, *, margins=MARGINS) -> dict:
    """One Σ model fitted on the pendulum's logs (its own barrier), then used unchanged for a second barrier
    written afterwards (a tilted ellipse with an off-diagonal Hessian), against that barrier's SCBF."""
    from ddscbf_gp.experiments import simulate_methods
    from ddscbf_gp.experiments.logs import fit_logged
    from ddscbf_gp.margins import compute_margin, evaluate
    from ddscbf_gp.systems import load_system

    system = load_system(exp.system, noise_scale=exp.noise_scale)
    learner, _, _, _ = fit_logged(exp, system)
    s2 = second_barrier_system(exp.noise_scale)
    nominal = s2.nominal
    x2 = s2.barrier.sample(
        exp.trajectories, torch.Generator().manual_seed(named_seed(exp.seed, "x0-second-barrier")), h_min=0.06
    )
    base = simulate_methods(exp, s2, nominal, x2, ("cbf", "scbf"))
    l2 = learner.sigma.for_barrier(s2.barrier)
    grid = s2.barrier.grid(100)
    true = s2.oracle.delta(grid, s2.barrier)  # evaluation only
    rows = []
    for kind in margins:
        margin = compute_margin(
            kind, l2, grid=s2.margin_grid(seed=exp.seed), domain=s2.dynamics.domain, beta=exp.gp.beta
        )
        ev = evaluate(l2, margin, grid, true)
        res = simulate_methods(exp, s2, nominal, x2, ("ddscbf-gp",), gp=l2, margin=margin)["ddscbf-gp"]
        rows.append(
            {
                "margin": kind,
                **_rate(res.safe),
                "max_excess": ev["max_excess"],
                "max_excess_one_sided": ev["max_excess_one_sided"],
                "sup_error": ev["sup_error"],
            }
        )
    return {
        "barrier": s2.description,
        "fitted_on": f"pendulum h, {exp.data.transitions:,} logged transitions",
        "baselines": {m: _rate(r.safe) for m, r in base.items()},
        "runs": rows,
    }
