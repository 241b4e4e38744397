"""Simultaneous coverage of the ``band`` margin on synthetic truth: does ``μ − Δ ≤ m`` hold at every point of C
in ≥ 1 − δ of the replicates?

Settings (synthetic, independent of the experiment's system; :data:`SETTINGS`): C = X = [0, 1]², Δ drawn from a
known GP prior (RBF, s² = 1, zero mean) on a lattice, N noisy observations at lattice nodes with known
heteroscedastic SEs — a smooth truth with few noisy points (ℓ = 0.25, N = 60, SE 0.05–0.2) and a rougher one with
more, more precise points (ℓ = 0.15, N = 150, SE 0.02–0.1). Two pipelines, each from data to margin with the
library's own code:

* **known prior** (the theory's setting, a positive control): the exact GP with the true hyper-parameters
  (:func:`known_gp`) and its ``band`` margin (:func:`ddscbf_gp.margins.band.band_margin`, ML-II plug-in = the
  truth here). The margin does not depend on the observed values, so every replicate shares it and the R
  replicates are batched (truths by the Kronecker factor of the lattice prior, means by one matrix product).
* **ML-II** (the library's fit; first setting only): :func:`ddscbf_gp.learners.fit_gp` per replicate, then
  ``band`` with the Laplace hyperposterior (and the plug-in c beside it) — a loop over replicates, each batched
  inside.

Violation of a replicate: ``max_x (μ(x) − Δ(x) − m(x)) > 0`` over a lattice ≥ 4× finer than the band's grid.
Pass rule: violation rate ≤ δ + 2·SE, ``SE = √(δ(1 − δ)/R)``, in every setting. Controls, judged by the same rule, that must
fail: c ÷ 1.15 (the same table with c divided), the pointwise band 1.645·σ(x), a truth with ℓ × 0.9 (the
margin for ℓ), SEs ÷ 3 in the fit. Where a control holds the verdict is inconclusive.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy import stats as sps

from ddscbf_gp.box import Box
from ddscbf_gp.learners.kernels import kernel_matrix
from ddscbf_gp.learners.posterior import ExactPosterior, GPModel
from ddscbf_gp.margins.band import band_margin

from ..base import CheckResult, Context, Control

__all__ = ["band_coverage", "known_gp", "coverage_experiment", "CONTROLS", "LENGTHSCALE", "SETTINGS"]

LENGTHSCALE = 0.25
DELTA = 0.05
POINTS = 60
#: the planted defects, each judged by the pass rule on the same replicates (each must fail)
CONTROLS = ("c / 1.15", "pointwise 1.645 sd", "truth l x 0.9", "SEs / 3")
#: the known-prior settings (lengthscale, observations, SE range); the first is the ML-II replicates' setting
SETTINGS = (
    {"lengthscale": LENGTHSCALE, "points": POINTS, "se": (0.05, 0.2)},
    {"lengthscale": 0.15, "points": 150, "se": (0.02, 0.1)},
)
#: nodes of the band's grid (its spacing then is ≈ ℓ/15, near the notes' rule ℓ/12); the truth lattice has
#: 4× its cells per dimension
CAL_NODES = 3600
#: nodes of the band's grid in the ML-II replicates (each costs 1 + BAND_HYPER_SAMPLES Choleskys; the truth
#: lattice is then ≈ 8× finer than that grid)
FIT_NODES = 900
#: ML-II replicates from which their rate enters the verdict (the rule's false-failure probability at rate δ is
#: then ≤ 3 %; below, they are reported only)
ML2_VERDICT_MIN = 200
#: the sample of C given to the margin (spacing 0.01)
C_SAMPLE = 101


def _gen(ss: np.random.SeedSequence, name: str) -> torch.Generator:
    import zlib

    child = np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, zlib.crc32(name.encode())))
    return torch.Generator().manual_seed(int(child.generate_state(1)[0]))


def known_gp(X: torch.Tensor, y: torch.Tensor, se: torch.Tensor, lengthscale: float) -> GPModel:
    """The exact GP with known hyper-parameters (RBF ℓ, s² = 1, zero mean, noise se²) on ``X (N, 2)`` in the
    unit square (identity normalisation)."""
    n = X.shape[1]
    post = ExactPosterior(
        "rbf",
        X,
        y,
        se**2,
        torch.full((n,), float(lengthscale), dtype=torch.float64),
        1.0,
        0.0,
        jitter=None,
    )
    return GPModel(
        posterior=post,
        kernel_name="rbf",
        mean_kind="zero",
        x_low=torch.zeros(n, dtype=torch.float64),
        x_width=torch.ones(n, dtype=torch.float64),
        y_offset=0.0,
        y_scale=1.0,
        additional_noise=0.0,
        N=X.shape[0],
        data_hash="synthetic",
        fit_seconds=0.0,
        fit_info={},
        jitter_escalations=0,
    )


def _lattice_factor(lengthscale: float, nodes: int) -> torch.Tensor:
    """A square root of the 1-D prior kernel on the lattice coordinates (eigen-decomposition, negative round-off
    eigenvalues set to 0): ``F Fᵀ = K₁``, so ``F Z Fᵀ`` has covariance K₁ ⊗ K₁."""
    t = torch.linspace(0.0, 1.0, nodes, dtype=torch.float64).unsqueeze(-1)
    K = kernel_matrix("rbf", t, t, torch.tensor([lengthscale], dtype=torch.float64), 1.0)
    ev, U = torch.linalg.eigh(K)
    return U * ev.clamp_min(0.0).sqrt()


def _truths(R: int, F: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``(R, nodes²)`` prior draws on the lattice (row-major, x₀ slowest) from the 1-D factor ``F``."""
    Z = torch.randn(R, F.shape[0], F.shape[0], generator=gen, dtype=torch.float64)
    return (F @ Z @ F.T).reshape(R, -1)


def _lattice(nodes: int) -> torch.Tensor:
    t = torch.linspace(0.0, 1.0, nodes, dtype=torch.float64)
    a, b = torch.meshgrid(t, t, indexing="ij")
    return torch.stack([a.reshape(-1), b.reshape(-1)], -1)


def _rate(viol: torch.Tensor) -> float:
    return float(viol.double().mean())


def coverage_experiment(
    *,
    R: int,
    R_fit: int,
    ss: np.random.SeedSequence,
    draws: int = 1999,
    delta: float = DELTA,
    lengthscale: float = LENGTHSCALE,
    points: int = POINTS,
    se_range: tuple[float, float] = (0.05, 0.2),
) -> dict:
    """Violation rates of the band and its controls (see the module docstring) in one setting (``lengthscale``,
    ``points`` observations, SEs uniform in ``se_range``); ``R`` batched known-prior replicates, ``R_fit`` ML-II
    replicates (0 to skip)."""
    from ddscbf_gp.margins.band import band_grid

    domain = Box(low=(0.0, 0.0), high=(1.0, 1.0))
    csample = _lattice(C_SAMPLE)
    # the band's grid depends on ℓ, N and the sample of C only (not on where the data lie): take it first so that
    # the truth lattice can be aligned with it, 4× finer
    bg = band_grid(csample, domain, torch.full((2,), lengthscale), (1.0 / points) ** 0.5, max_nodes=CAL_NODES)
    k = int(bg.shape[0])
    nodes = 4 * k + 1
    lat = _lattice(nodes)
    F, F9 = _lattice_factor(lengthscale, nodes), _lattice_factor(0.9 * lengthscale, nodes)
    gen = _gen(ss, "design")
    idx = torch.randperm(lat.shape[0], generator=gen)[:points]
    X = lat[idx]
    se = se_range[0] + (se_range[1] - se_range[0]) * torch.rand(points, generator=gen, dtype=torch.float64)
    zero = torch.zeros(points, dtype=torch.float64)

    def margin_of(model):
        return band_margin(
            model,
            grid=csample,
            domain=domain,
            delta=delta,
            seed=int(ss.generate_state(1)[0]),
            draws=draws,
            max_nodes=CAL_NODES,
            hyper="none",
        )

    def mean_operator(model) -> torch.Tensor:
        """``A (LATTICE², N)`` with μ = A y (the posterior mean is linear in the targets)."""
        post = model._post
        k = kernel_matrix("rbf", lat, post.Z, post.lengthscale, post.outputscale)
        return torch.cholesky_solve(k.T, post.L).T

    gp = known_gp(X, zero, se, lengthscale)
    m = margin_of(gp)
    A = mean_operator(gp)
    m_lat = m.pointwise(lat)
    c = m.breakdown["c"]
    sd_cell = m.table.sd[_cell_index(m.table, lat)]
    m_div = m_lat - c * (1.0 - 1.0 / 1.15) * sd_cell
    pointwise = sps.norm.ppf(1.0 - delta) * gp.predict(lat).sd
    gp_se3 = known_gp(X, zero, se / 3.0, lengthscale)
    m_se3 = margin_of(gp_se3).pointwise(lat)
    A_se3 = mean_operator(gp_se3)
    fine_ratio = float(m.table.step.min() / (1.0 / (nodes - 1)))

    viol: dict[str, list] = {
        k: [] for k in ("band", "c / 1.15", "pointwise 1.645 sd", "truth l x 0.9", "SEs / 3")
    }
    chunk = max(1, int(4e6 // lat.shape[0]))
    gt = _gen(ss, "truth")
    gn = _gen(ss, "noise")
    for s in range(0, R, chunk):
        r = min(chunk, R - s)
        for factor, key in ((F, None), (F9, "truth l x 0.9")):
            f = _truths(r, factor, gt)
            y = f[:, idx] + se * torch.randn(r, points, generator=gn, dtype=torch.float64)
            mu = y @ A.T
            err = mu - f  # μ − Δ on the lattice (R, L)
            if key is None:
                viol["band"].append((err - m_lat).amax(1) > 0)
                viol["c / 1.15"].append((err - m_div).amax(1) > 0)
                viol["pointwise 1.645 sd"].append((err - pointwise).amax(1) > 0)
                viol["SEs / 3"].append(((y @ A_se3.T) - f - m_se3).amax(1) > 0)
            else:
                viol[key].append((err - m_lat).amax(1) > 0)
    rates = {k: _rate(torch.cat(v)) if v else float("nan") for k, v in viol.items()}

    fit_rates: dict = {}
    if R_fit:
        from ddscbf_gp.learners import fit_gp

        gf = _gen(ss, "fit")
        hits_h, hits_p, hits_d, cs_h, cs_p = [], [], [], [], []
        for i in range(R_fit):
            f = _truths(1, F, gf)
            y = f[0, idx] + se * torch.randn(points, generator=gf, dtype=torch.float64)
            model = fit_gp(X, y, se, seed=i, restarts=2)
            mm = band_margin(
                model,
                grid=csample,
                domain=domain,
                delta=delta,
                seed=i,
                draws=draws,
                max_nodes=FIT_NODES,
                hyper="laplace",
            )
            err = model.predict(lat).mean - f[0]
            hits_h.append(bool((err - mm.pointwise(lat)).max() > 0))
            cp = mm.breakdown["c_plugin"]
            ch = mm.breakdown["c"]
            sdc = mm.table.sd[_cell_index(mm.table, lat)]
            hits_p.append(bool((err - (mm.pointwise(lat) - (ch - cp) * sdc)).max() > 0))
            hits_d.append(bool((err - (mm.pointwise(lat) - ch * (1.0 - 1.0 / 1.15) * sdc)).max() > 0))
            cs_h.append(ch)
            cs_p.append(cp)
        fit_rates = {
            "replicates": R_fit,
            "rate_laplace": float(np.mean(hits_h)),
            "rate_plugin": float(np.mean(hits_p)),
            "rate_laplace_c_div_1.15": float(np.mean(hits_d)),
            "c_laplace_median": float(np.median(cs_h)),
            "c_plugin_median": float(np.median(cs_p)),
        }
    return {
        "setting": {"lengthscale": lengthscale, "points": points, "se": list(se_range)},
        "rates": rates,
        "R": R,
        "c": c,
        "grid_nodes": m.breakdown["grid_nodes"],
        "claim": m.breakdown["claim"],
        "lattice_finer_by": fine_ratio,
        "lattice_nodes": int(lat.shape[0]),
        "eta_over_band_max": m.breakdown["eta_over_band_max"],
        "ml2": fit_rates,
    }


def _cell_index(table, x: torch.Tensor) -> torch.Tensor:
    """Flat cell index of each ``x (B, n)`` (clamped into the table)."""
    idx = torch.floor((x - table.low) / table.step).long()
    idx = torch.minimum(idx.clamp(min=0), torch.tensor(table.shape) - 1)
    flat = torch.zeros(x.shape[0], dtype=torch.long)
    for d, m in enumerate(table.shape):
        flat = flat * m + idx[:, d]
    return flat


def pass_bound(delta: float, R: int) -> float:
    """δ + 2·SE, SE = √(δ(1 − δ)/R)."""
    return delta + 2.0 * math.sqrt(delta * (1.0 - delta) / R)


def false_failure(delta: float, R: int) -> float:
    """P(rate > δ + 2 SE) for R Bernoulli(δ) replicates (exact binomial): the false-failure probability at a
    true rate of exactly δ (smaller below it)."""
    k = math.floor(pass_bound(delta, R) * R + 1e-9)
    return float(sps.binom.sf(k, R, delta))


def band_coverage(ctx: Context) -> CheckResult:
    R = ctx.size(1000, 2000)
    R_fit = ctx.size(10, 1000)
    outs = [
        coverage_experiment(
            R=R,
            R_fit=R_fit if k == 0 else 0,
            ss=ctx.stream("band_coverage", k),
            lengthscale=st["lengthscale"],
            points=st["points"],
            se_range=st["se"],
        )
        for k, st in enumerate(SETTINGS)
    ]
    bound = pass_bound(DELTA, R)
    passed = all(o["rates"]["band"] <= bound for o in outs)
    ctrls: tuple = ()
    for o in outs:
        tag = _setting_tag(o["setting"])
        ctrls += tuple(
            Control(
                f"{name} ({tag})",
                o["rates"][name] <= bound,
                o["rates"][name],
                bound,
                "violation rate against δ + 2 SE (same replicates)",
            )
            for name in CONTROLS
        )
    out = outs[0]  # the ML-II replicates' setting
    details = {
        "settings": [{k: v for k, v in o.items() if k != "ml2"} for o in outs],
        "ml2": out["ml2"],
        "R": R,
        "false_failure_probability": false_failure(DELTA, R),
        "false_failure_probability_all_settings": 1.0 - (1.0 - false_failure(DELTA, R)) ** len(outs),
        "delta": DELTA,
        "setting": "; ".join(
            f"[0,1]^2, RBF {_setting_tag(o['setting'])}, s^2 = 1, lattice nodes" for o in outs
        ),
    }
    if out["ml2"]:
        Rf = out["ml2"]["replicates"]
        details["ml2"]["bound"] = pass_bound(DELTA, Rf)
        details["ml2"]["passed_laplace"] = out["ml2"]["rate_laplace"] <= pass_bound(DELTA, Rf)
        details["ml2"]["false_failure_probability"] = false_failure(DELTA, Rf)
        # the library's fitted pipeline enters the verdict once R_fit makes the rule's false-failure small
        details["ml2"]["in_verdict"] = Rf >= ML2_VERDICT_MIN
        if Rf >= ML2_VERDICT_MIN:
            passed = passed and details["ml2"]["passed_laplace"]
            b2 = pass_bound(DELTA, Rf)
            r2 = out["ml2"]["rate_laplace_c_div_1.15"]
            ctrls = ctrls + (
                Control("ML-II: c / 1.15", r2 <= b2, r2, b2, "the fitted pipeline's band, c divided"),
            )
    details["pass_rule"] = (
        "in every setting, violation rate of the known-prior band <= delta + 2 SE over R batched replicates"
        + f"; and, with >= {ML2_VERDICT_MIN} ML-II replicates, the ML-II + Laplace band's rate by the same rule"
    )
    return CheckResult(
        name="band_coverage",
        statistic=max(o["rates"]["band"] for o in outs),
        bound=bound,
        passed=bool(passed),
        negative_controls=ctrls,
        details=details,
    )


def _setting_tag(st: dict) -> str:
    lo, hi = st["se"]
    return f"l = {st['lengthscale']:g}, N = {st['points']}, SE {lo:g}-{hi:g}"
