"""Shared Monte Carlo for the probability certificates: level-set initial states under a DDSCBF-GP filter."""

from __future__ import annotations

import numpy as np
import torch

from ddscbf_gp.filters import FilterConfig, SafetyFilter, make_filter
from ddscbf_gp.montecarlo import rollout
from ddscbf_gp.stats import wilson

from ..base import Context, Curve
from ._common import control, fitted, grid_of_C, level_set_states, nominal

DISCRIMINATING_NOISE = (
    10.0  # the sweep's largest scale (DESIGN.md §4): on the pendulum the CBF falls below the certificates
)
GATE_INFEASIBLE = (
    0.0  # Proposition 1 needs its hypothesis at every x ∈ C: failing at any grid point (the maximiser of h
)
# included, where ∇h = 0 on the pendulum) makes the strict check inconclusive (a full run with a 1% tolerance judged the
# pendulum's level 0.95, whose states start next to that maximiser, as a failure of the certificate) …
GATE_FALLBACK = 0.01  # … and at most this share of the simulated steps may fall back, else the strict check is inconclusive
PLANTED = "Δ̂ = Δ + c (planted learning error)"
PLANTED_FACTOR = 2.0  # the planted c is twice the size at which the certificate's error-corrected form is ≤ 0
CONTROLS = ("cbf", PLANTED)
POSITIVE = "scbf"


def planted_filter(system, nominal, config: FilterConfig, c: float) -> SafetyFilter:
    """The filter of a learner whose Δ̂ over-estimates the true Δ by the constant ``c`` everywhere, margin 0:
    a plausible learning error (verification may read the oracle). The true generator then only gives
    ``Ah ≥ −αh − c`` (relaxed) or ``Ah ≥ ε − c`` (strict)."""
    oracle, barrier = system.oracle, system.barrier

    def fn(x):
        return oracle.delta(x, barrier) + c, torch.zeros(x.shape[0], dtype=x.dtype)

    return SafetyFilter(system, nominal, fn, config, name=PLANTED)


#: the filters whose visited failures of Proposition 1's hypothesis lower the band's top (they must meet it)
MEETS_HYPOTHESIS = ("ddscbf-gp", POSITIVE)


def level_set_rates(
    ctx: Context,
    config: FilterConfig,
    levels,
    K: int,
    horizon: float,
    check: str,
    planted_c: float,
    top: float | None = None,
) -> tuple[dict, object, float | None]:
    """Safe rates with Wilson intervals, fallbacks and box exits per level set ``h(x₀) = c·sup_C h`` for the
    DDSCBF-GP filter, the oracle SCBF (positive control) and the negative controls (the plain CBF, Δ̂ ≡ 0 and
    no margin: a filter that ignores its model; the planted learning error Δ̂ = Δ + ``planted_c``), on
    common random numbers: ``({filter: rows}, margin, top)``.

    ``top``: the band ``{0 < h < top}`` of Proposition 1 restricted to where its hypothesis holds: a path
    then counts as safe when h stays > 0 until T or until h first reaches ``top`` (the exit of the band at
    the top is a success of Kushner's argument; counted as ``reached_top``). The argument uses the
    hypothesis only at the states a path visits, and a QP fallback is exactly a visited state where it
    failed (no input of U meets the strict condition there), so ``top`` is lowered to the lowest h at a
    fallback of the filters that must meet it (DDSCBF-GP and the oracle): the grid finds the failing set's
    bulk, not its thin slivers (on the pendulum, along the line L_g h = 0 next to the maximiser of h). A
    level whose start states reach that top is dropped; the top used is returned (None without a band)."""
    s = ctx.system
    _, gp, margin = fitted(ctx)
    nom = nominal(ctx)
    filters = {
        "ddscbf-gp": make_filter("ddscbf-gp", s, nom, config, model=gp, margin=margin),
        POSITIVE: make_filter("scbf", s, nom, config),
        "cbf": make_filter("cbf", s, nom, config),
        PLANTED: planted_filter(s, nom, config, planted_c),
    }
    steps = int(round(horizon / ctx.experiment.dt))
    runs = []
    for i, c in enumerate(levels):
        x0 = level_set_states(ctx, c, K, check, i)
        h0 = float((s.barrier.value(x0) / s.barrier.sup()).mean())
        res = {
            name: rollout(
                s,
                filt,
                x0,
                dt=ctx.experiment.dt,
                horizon=horizon,
                seed=ctx.seed_for(check, i),
                record=K if top is not None else 0,
            )
            for name, filt in filters.items()
        }
        runs.append((c, h0, x0, res))
    if top is not None:
        visited = [r[n].h_paths[:, :-1][r[n].fallback_paths] for _, _, _, r in runs for n in MEETS_HYPOTHESIS]
        failed = np.concatenate(visited)
        if failed.size:
            top = min(top, float(failed.min()))
    out: dict = {name: [] for name in filters}
    for c, h0, x0, res in runs:
        if top is not None and float(s.barrier.value(x0).max()) >= top:
            continue  # starts above the band's top: nothing for Kushner's argument to bound
        for name in filters:
            r = res[name]
            safe, reached, fb = r.safe, None, int(r.fallbacks.sum())
            if top is not None:
                safe, reached, fb = band_safe(r, top, steps)
            prop = wilson(int(safe.sum()), K)
            alive = np.where(np.isfinite(r.exit_time), np.round(r.exit_time / ctx.experiment.dt), steps)
            out[name].append(
                {
                    "level": c,
                    "h0_over_sup": h0,
                    "safe": prop.k,
                    "safe_rate": prop.rate,
                    "ci95": [prop.lo, prop.hi],
                    "trajectories": K,
                    "fallbacks": fb,
                    "steps": int(alive.sum()),
                    "fallback_share": float(fb / max(alive.sum(), 1)),
                    "trajectories_with_fallback": int((r.fallbacks > 0).sum()),
                    "exits_via_box": int(r.left_domain.sum()),
                    **({} if reached is None else {"reached_top": int(reached.sum())}),
                }
            )
    return out, margin, top


def band_safe(res, top: float, steps: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Per path ``(K,)``: no step with h ≤ 0 before the first step with h ≥ ``top`` — the event Kushner's
    argument bounds on the band {0 < h < top}; exits through the box X are exits of the band, successes of
    the argument, counted in ``exits_via_box`` — whether h reached ``top``, and the QP fallbacks before
    the first visit of ``top`` (the steps where the band's condition was not enforced)."""
    hp = res.h_paths  # (K, S+1), frozen after the exit
    first_top = np.where((hp >= top).any(1), np.argmax(hp >= top, axis=1), steps + 1)
    exit_step = np.where(np.isfinite(res.exit_time), np.round(res.exit_time / res.dt), steps + 1).astype(int)
    bad_before = (exit_step < first_top) & ~res.left_domain  # left C through h ≤ 0 before reaching the top
    in_band = np.arange(res.fallback_paths.shape[1])[None, :] < first_top[:, None]
    return ~bad_before, first_top <= steps, int((res.fallback_paths & in_band).sum())


def run_settings(
    ctx: Context,
    config: FilterConfig,
    levels,
    K: int,
    horizon: float,
    check: str,
    certificate,
    confidence: float,
    planted_c: float,
    gate=None,
) -> dict:
    """The certificate judged for the filter and its controls at the pinned noise and at ``DISCRIMINATING_NOISE``.

    ``planted_c``: the constant over-estimate of the planted-learning-error control (sized by the caller from
    the certificate's own slack). The oracle SCBF meets the theorem's hypothesis; if it falls below the
    certificate the setting is inconclusive with that reason (``gate_reason``)."""
    out = {}
    for label, factor in (("pinned noise", 1.0), (f"noise ×{DISCRIMINATING_NOISE:g}", DISCRIMINATING_NOISE)):
        sub = ctx.with_noise(factor)
        rows, margin, _ = level_set_rates(sub, config, levels, K, horizon, check, planted_c)
        held = {name: judge(r, certificate, confidence) for name, r in rows.items()}
        res = {
            "noise_factor": factor,
            "noise_scale": sub.experiment.noise_scale,
            "rows": rows,
            "holds": held,
            "margin": margin.to_dict(),
            "worst": {n: min(r["upper"] - r["certificate"] for r in rs) for n, rs in rows.items()},
            "min_rate_minus_certificate": {
                n: min(r["safe_rate"] - r["certificate"] for r in rs) for n, rs in rows.items()
            },
            "exits_via_box": {n: sum(r["exits_via_box"] for r in rs) for n, rs in rows.items()},
        }
        res["controls_fail"] = all(not held[c] for c in CONTROLS)
        res["positive_control_passes"] = bool(held[POSITIVE])
        res["planted_c"] = planted_c
        why = [gate(sub, margin, rows["ddscbf-gp"])] if gate else []
        if not held[POSITIVE]:
            worst = res["worst"][POSITIVE]
            why.append(
                f"positive control failed: the oracle SCBF falls below the certificate (worst upper − certificate "
                f"{worst:.3g}), so the certificate or its hypothesis does not hold in this setting"
            )
        res["gate_reason"] = "; ".join(w for w in why if w)
        res["conclusive"] = res["controls_fail"] and not res["gate_reason"]
        out[label] = res
    return out


EXITS_NOTE = (
    "exits through the box face of X with h > 0 count as unsafe (C = {h ≥ 0} ∩ X) but lie outside "
    "Kushner's argument for h; counted separately"
)


def rate_curve(name: str, rows: list[dict], bound_label: str, ylabel: str) -> Curve:
    """Safe rate with its 95% interval against the certificate, per level set."""
    return Curve(
        name=name,
        x=[r["h0_over_sup"] for r in rows],
        y=[r["safe_rate"] for r in rows],
        y_lo=[r["ci95"][0] for r in rows],
        y_hi=[r["ci95"][1] for r in rows],
        bound=[r["certificate"] for r in rows],
        bound_label=bound_label,
        xlabel="h(x₀)/sup_C h",
        ylabel=ylabel,
    )


def control_list(primary: dict, label: str):
    return tuple(
        control(
            f"{n} ({label})",
            primary["holds"][n],
            primary["worst"][n],
            0.0,
            "min over levels of (one-sided Wilson upper bound − certificate); the control fails when < 0",
        )
        for n in CONTROLS
    )


#: the local search of :func:`strict_hypothesis`: this many uniform points in the grid cell around each of at most
#: ``REFINE_CENTRES`` failing grid points of lowest h (the maximiser of h included)
REFINE_POINTS = 64
REFINE_CENTRES = 256


def strict_hypothesis(ctx: Context, margin_value: float, epsilon: float) -> dict:
    """Where Proposition 1's hypothesis sup_{u∈U} Âh(x) ≥ σ + ε fails on a grid of C, and the largest band
    ``{0 < h < band_top}`` on which it holds.

    The failing set is open (the hypothesis is a strict inequality of continuous functions), so around every
    failing grid point — the maximiser of h first, where ∇h = 0 and no input can act — it is a neighbourhood
    the grid does not resolve: its lowest h sits up to a grid cell away. ``band_top`` is therefore the lowest h
    over the failing grid points *and* a local search of ``REFINE_POINTS`` uniform points in the grid cell
    around each of the ``REFINE_CENTRES`` failing points of lowest h (without it, the band reached up to
    h(x*) = sup h, and paths started next to the maximiser fell back there without the band's top stopping
    them)."""
    s = ctx.system
    _, gp, _ = fitted(ctx)
    dyn = s.dynamics
    grid = grid_of_C(ctx, 10_000)  # its last point is the maximiser of h, where ∇h = 0 (grids rarely hit it)

    def failing(x):
        grad = s.barrier.gradient(x)
        lf, lg = s.barrier.lie(dyn.f(x), dyn.g(x), grad)
        lo, hi = dyn.inputs.tensors(x)
        best_u = lf + torch.maximum(lg * lo, lg * hi).sum(-1)
        fails = best_u + gp.predict(x).mean < margin_value + epsilon
        return fails, best_u + s.oracle.delta(x, s.barrier) < epsilon, grad

    fails, oracle_fails, grad = failing(grid)
    hv = s.barrier.value(grid)
    either = fails | oracle_fails
    band_top = float(hv[either].min()) if either.any() else float(s.barrier.sup())
    refined = 0
    if either.any():
        centres = grid[either][torch.argsort(hv[either])[:REFINE_CENTRES]]
        cols = [torch.unique(grid[:-1, i]) for i in range(grid.shape[1])]
        cell = torch.stack([(c[1:] - c[:-1]).min() if c.numel() > 1 else c.new_tensor(0.0) for c in cols])
        gen = ctx.generator("strict_hypothesis", 0)
        z = torch.rand((centres.shape[0], REFINE_POINTS, grid.shape[1]), generator=gen, dtype=grid.dtype)
        local = s.dynamics.domain.clip(centres.unsqueeze(1) + (2 * z - 1) * cell).reshape(-1, grid.shape[1])
        local = local[s.barrier.value(local) > 0]
        if local.shape[0]:
            lf_, lo_, _ = failing(local)
            lhit = lf_ | lo_
            refined = int(lhit.sum())
            if lhit.any():
                band_top = min(band_top, float(s.barrier.value(local[lhit]).min()))
    gnorm = grad.norm(dim=-1)
    return {
        # the largest band {0 < h < top} on which both the learned (σ + ε) and the oracle (ε) forms of the
        # hypothesis hold at the grid and local-search points: Proposition 1's argument applies there
        "band_top": band_top,
        "local_search_failing_points": refined,
        "fraction_infeasible_oracle": float(oracle_fails.double().mean()),
        "grid_points": int(grid.shape[0]),
        "fraction_infeasible": float(fails.double().mean()),
        "infeasible_at_argmax_h": bool(fails[-1]),
        "argmax_h": grid[-1],
        "min_grad_norm_where_infeasible": float(gnorm[fails].min()) if fails.any() else None,
        "median_h_where_infeasible": float(hv[fails].median()) if fails.any() else None,
        "note": "where sup_u Âh < σ+ε the strict QP is infeasible and the filter applies the most-safe input "
        "(counted as fallbacks); near ∇h = 0 (e.g. the pendulum's origin, the maximiser of h) L_g h = 0 "
        "and no input can meet the strict condition, so Proposition 1's hypothesis fails there.",
    }


def judge(rows: list[dict], certificate, confidence: float) -> bool:
    """Add each level's ``certificate``, its one-sided Wilson ``upper`` bound at ``confidence`` and whether
    the certificate ``holds`` (upper ≥ certificate); True when it holds on every level."""
    for r in rows:
        r["certificate"] = float(certificate(r))
        r["upper"] = wilson(r["safe"], r["trajectories"], confidence).hi
        r["holds"] = r["upper"] >= r["certificate"]
    return all(r["holds"] for r in rows)


def kushner_finite(h0_over_sup: float, alpha: float, T: float) -> float:
    return float(h0_over_sup * np.exp(-alpha * T))
