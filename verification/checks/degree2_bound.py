"""Relative degree 2: P[ψ̂ ≥ 0 on [0, T]] against the Kushner-type bound (ψ̂(x₀)/λ_ψ)·e^{−α₂T}.

The stochastic HOCBF of :mod:`ddscbf_gp.filters` enforces ``Aψ̂ ≥ −α₂ψ̂``. Where that holds for the
true generator on a region D, ``e^{α₂t}ψ̂(X_t)`` is a submartingale until X leaves D. Take D the band
``{0 ≤ ψ̂ < λ}`` of C ∩ X (the states the rollout keeps; QP fallbacks leave the argument and are gated):
stopped at the exit τ, ``ψ̂₀ ≤ E[e^{α₂(τ∧T)}ψ̂(X_{τ∧T})] ≤ e^{α₂T}·λ·P[ψ̂ does not reach 0 first]``, so

    P[ψ̂(X_t) ≥ 0 for every t ≤ T, until X leaves C ∩ X or ψ̂ first reaches λ] ≥ E[max(ψ̂(x₀), 0)]/λ · e^{−α₂T}

for any λ > max ψ̂(x₀): reaching the top λ is a success of the argument (counted as ``reached_top``).
With λ = sup_C ψ̂ the top is never reached, but on the obstacles that bound is below what K paths resolve
(ψ̂ grows with the distance to a disc, and the starts where a disc's constraint binds lie next to it), so
λ = ``BAND_LAMBDA``·max ψ̂(x₀), capped at sup ψ̂ on a grid of C: the claim then covers the paths until
ψ̂ first reaches λ.

Where ``∇h·b ≡ 0`` and the margin covers Δ_h (``Δ̂_h − m̄_h ≤ Δ_h``) that event implies h > 0 on the same
time interval, so then also ``P[h > 0 until T or ψ̂ reaches λ]`` must meet the bound, and no path may
reach h ≤ 0 while ψ̂ ≥ 0 so far ("implication violations"). Nothing almost-sure is claimed (So, Clark &
Fan, arXiv 2312.02430).

Negative controls (planted defects of the oracle's terms, judged by the same rule, which must fail):
- "Δ̂_ψ + c": the Itô term of ψ̂ over-estimated by ``c = α₂·E ψ̂(x₀)``, the class-K budget at the start.
  With a constant error c the submartingale argument only gives ``(ψ̂₀ − c(e^{α₂T} − 1)/α₂)/λ·e^{−α₂T}``,
  which is ≤ 0 once ``c ≥ α₂ψ̂₀/(e^{α₂T} − 1)``; this c exceeds that whenever ``e^{α₂T} > 2``, so the
  theory no longer implies the bound.
- "Δ̂_h + c_h" (only where ∇h·b ≡ 0): Δ_h over-estimated inside ψ̂ by ``c_h = α₁·E h(x₀)``; ψ̂ ≥ 0 then
  only gives ``ḣ ≥ −α₁h − c_h``, which stops keeping h ≥ 0 on [0, T] once ``c_h ≥ α₁h₀/(e^{α₁T} − 1)``.
  Judged on the h consequence.
Positive control: the oracle SCBF meets the hypothesis, so it must pass (if not, the check is
inconclusive with that reason: the bound, λ or the simulation would be wrong). Reported beside them:
DDSCBF-GP (the Σ model of :mod:`ddscbf_gp.experiments.sigma`, reduced data under --quick) — the
verdict — and the plain CBF (its omitted Itô terms vanish on the wall and are tiny for the discs, so the
theory does not say it fails; not a control).

Settings: the double integrator with a wall (:func:`ddscbf_gp.systems.wall.wall` with ``WALL``, noise on
v only, so ∇h·b = 0), all K paths from ``WALL_START`` for ``WALL_HORIZON``; and, when the context's system
has degree-2 barriers (``obstacles``), each of them from uniform states of C where the nominal input
violates that barrier's constraint (from the system's own start region nothing reaches a disc within a
non-vacuous horizon), for ``T = ln 3/α₂`` (``e^{−α₂T} = ⅓``; a longer horizon makes the bound vacuous). Inconclusive when a control
holds, when the bound is below the upper confidence bound of 0 successes (vacuous), or when more than
1 % of the steps of DDSCBF-GP or the oracle fall back (the condition is then not enforced).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from ddscbf_gp.experiments.barriers import fit_barrier_models
from ddscbf_gp.filters import BarrierTerms, FilterConfig, SafetyFilter, cbf_terms, oracle_terms
from ddscbf_gp.montecarlo import rollout
from ddscbf_gp.stats import wilson
from ddscbf_gp.systems.wall import wall

from ..base import CheckResult, Context, Curve
from ._common import control

CONFIDENCE = 0.999
GATE_FALLBACK = 0.01
GRID_POINTS = 20_000  # grid of C for sup ψ̂
#: the band's top λ in multiples of the largest ψ̂(x₀) (capped at sup ψ̂ on the grid of C): with λ = sup_C ψ̂
#: the bound (E ψ̂₀/λ)e^{−α₂T} is below what K paths resolve on the obstacles (ψ̂ grows with the distance
#: to a disc, and the starts where a disc's constraint is active lie next to it)
BAND_LAMBDA = 2.0
FILTERS = ("ddscbf-gp", "scbf", "cbf", "Δ̂_ψ + c", "Δ̂_h + c_h")
CONTROLS = ("Δ̂_ψ + c", "Δ̂_h + c_h")
POSITIVE = "scbf"


def _planted_psi(base: BarrierTerms, c: float) -> BarrierTerms:
    """The oracle terms with the Itô term of ψ̂ over-estimated by the constant ``c``."""

    def second(x, psi):
        d, m = base.second(x, psi)
        return d + c, m

    return dataclasses.replace(base, second=second)


def _planted_h(base: BarrierTerms, c: float) -> BarrierTerms:
    """The oracle terms with Δ_h over-estimated by ``c`` inside ψ̂ (Aψ̂'s Itô term stays the true one)."""

    def psi_delta(x):
        return base.psi_delta(x) + c

    def first(x):
        d, m = base.first(x)
        return d + c, m

    return BarrierTerms(first=first, psi_delta=psi_delta, second=base.second)


def _psi_values(filt: SafetyFilter, j: int, x: torch.Tensor, chunk: int = 20_000) -> torch.Tensor:
    """``ψ̂_j (B,)`` of filter ``filt`` at ``x (B, n)``, batched in chunks, detached."""
    psi = filt.psi(filt.barriers[j], filt.terms[j])
    out = []
    for part in x.split(chunk):
        with torch.enable_grad():
            out.append(psi(part.detach().clone().requires_grad_(True)).detach())
    return torch.cat(out)


#: the wall setting: α₂ = 1 so that the horizon can be long enough for the nominal law (u = −1) to reach
#: the wall from x₀ = (0.5, 0) (at t = 1 s) while e^{−α₂T} stays far above the vacuous level; a smaller box
#: X = [−0.5, 2] × [−2, 2] keeps λ = sup ψ̂ small
WALL = {"alpha1": 2.0, "alpha2": 1.0, "p_max": 2.0, "v_max": 2.0}
WALL_START = (1.0, 0.0)
WALL_HORIZON = 1.5


#: the obstacles' starts lie on a level set of the oracle's ψ̂: within ±``PSI_BAND`` of the median ψ̂ of the states
#: of C where the nominal input violates the barrier's constraint, so that E ψ̂₀/max ψ̂₀ ≈ 1 (the bound is then
#: about 1/(BAND_LAMBDA·3); where the constraint binds throughout, the planted c = α₂·E ψ̂₀ would drive ψ̂ to 0
#: by t = ln 2/α₂ < T — where another barrier's constraint binds instead it does not, and the control can hold)
PSI_BAND = 0.05


def _starts(label: str, system, j: int, K: int, gen: torch.Generator) -> tuple[torch.Tensor, float | None]:
    """``(K, n)`` initial states and the horizon (None: ln 3/α₂) of barrier ``j`` in a setting: the wall's
    fixed start, else uniform states of C where the nominal input violates barrier j's oracle constraint
    (the filter acts there, so a wrong Itô term matters within the short horizon) and ψ̂(x₀) lies within
    ±``PSI_BAND`` of the median ψ̂ over those states."""
    if label == "wall":
        return torch.tensor([WALL_START], dtype=torch.float64).repeat(K, 1), WALL_HORIZON
    spec = system.barriers[j]
    probe = SafetyFilter(
        system,
        system.nominal,
        [oracle_terms(system, spec)],
        FilterConfig(qp="exact"),
        name="probe",
        barriers=[spec],
        check_degree=False,
    )
    kept, have, level = [], 0, None
    for _ in range(400):
        cand = system.barrier.sample(20_000, gen, h_min=1e-3 * system.barrier.sup())
        a, c = probe.constraints(cand)
        u = system.dynamics.inputs.clip(system.nominal(cand))
        active = (a + (c @ u.unsqueeze(-1)).squeeze(-1))[:, 0] < 0
        psi = _psi_values(probe, 0, cand)
        pos = active & (psi > 0)
        if level is None:
            if int(pos.sum()) < 20:
                continue
            level = float(psi[pos].median())
        sel = cand[pos & ((psi - level).abs() <= PSI_BAND * level)]
        kept.append(sel)
        have += sel.shape[0]
        if have >= K:
            return torch.cat(kept)[:K], None
    raise RuntimeError(
        f"degree2_bound: found fewer than {K} states of C where barrier {spec.name!r} is active"
    )


def _filters(system, j: int, learned, x0: torch.Tensor, T: float, qp: str) -> tuple[dict, dict]:
    """The five filters of barrier ``j`` (other barriers: oracle terms everywhere but in the CBF)."""
    specs = system.barriers
    spec = specs[j]
    oracle = [oracle_terms(system, s) for s in specs]
    h0 = spec.h(x0)
    a1, a2 = spec.alpha1, spec.alpha2
    probe = SafetyFilter(system, system.nominal, oracle, FilterConfig(qp=qp), name="p", barriers=specs)
    psi0 = _psi_values(probe, j, x0).clamp_min(0)
    c_psi, c_h = a2 * float(psi0.mean()), a1 * float(h0.mean())  # the class-K budgets at the start
    terms = {
        "scbf": oracle,
        "cbf": [cbf_terms(s) for s in specs],
        "Δ̂_ψ + c": [_planted_psi(t, c_psi) if i == j else t for i, t in enumerate(oracle)],
        "Δ̂_h + c_h": [_planted_h(t, c_h) if i == j else t for i, t in enumerate(oracle)],
    }
    if learned is not None:
        terms["ddscbf-gp"] = learned
    cfg = FilterConfig(qp=qp, alpha=1.0)
    out = {
        name: SafetyFilter(system, system.nominal, t, cfg, name=name, barriers=specs, check_degree=False)
        for name, t in terms.items()
    }
    return out, {"c_psi": c_psi, "c_h": c_h}


def _judge_paths(system, filt, j: int, res, dt: float, lam: float) -> dict:
    """Per path: ψ̂_j ≥ 0 at every step until the exit from C ∩ X or the first step with ψ̂_j ≥ ``lam`` (the
    top of the band {0 ≤ ψ̂ < λ}), and h_j > 0 at an exit before that ("success"); h_j > 0 at every step
    before that first visit of λ ("h_ok"); and the paths with h_j ≤ 0 while ψ̂_j ≥ 0 at every step so far
    ("implication violations": that implication needs no band)."""
    paths = torch.as_tensor(res.paths)  # (K, S+1, n), frozen after the exit
    K, S1, n = paths.shape
    exit_step = torch.as_tensor(res.exit_time / dt).round()
    exit_step = torch.where(torch.isfinite(exit_step), exit_step, torch.full_like(exit_step, S1)).long()
    psi = _psi_values(filt, j, paths.reshape(-1, n)).reshape(K, S1)
    steps = torch.arange(S1).unsqueeze(0)
    valid = steps < exit_step.unsqueeze(-1)
    at_top = (psi >= lam) & valid
    first_top = torch.where(at_top.any(-1), at_top.int().argmax(-1), torch.full_like(exit_step, S1 + 1))
    in_band = valid & (steps < first_top.unsqueeze(-1))
    psi_ok = ((psi >= 0) | ~in_band).all(-1)
    last = paths[torch.arange(K), exit_step.clamp(max=S1 - 1)]
    hit = (exit_step < S1) & (filt.barriers[j].h(last) <= 0)
    hit_in_band = hit & (exit_step < first_top)
    psi_ok_all = ((psi >= 0) | ~valid).all(-1)
    return {
        "success": psi_ok & ~hit_in_band,
        "h_ok": ~hit_in_band,
        "reached_top": int((first_top <= S1).sum()),
        "implication_violations": int((psi_ok_all & hit).sum()),
        "left_region_with_psi_ok": int((psi_ok & ~hit_in_band & (exit_step < S1)).sum()),
    }


def _setting(label: str, system, learned, ctx: Context, K: int, dt: float, qp: str) -> list[dict]:
    """One row per degree-2 barrier of ``system``: empirical rate and bound for every filter."""
    rows = []
    grid_per = max(3, math.ceil(GRID_POINTS ** (1 / system.n)))
    grid = system.barrier.grid(grid_per)
    for j, spec in enumerate(system.barriers):
        if spec.degree != 2:
            continue
        x0, T = _starts(label, system, j, K, ctx.generator("degree2_bound", _task(label, j)))
        T = T or math.log(3.0) / spec.alpha2
        filters, sizes = _filters(system, j, learned, x0, T, qp)
        b = system.oracle.b(grid)
        grad = spec.on(system.dynamics.domain).gradient(grid)  # analytic ∇h, or autograd
        no_diffusion = float(torch.einsum("bn,bnd->bd", grad, b).abs().max()) == 0.0
        per = {}
        seed = ctx.seed_for("degree2_bound", _task(label, j), 1)
        for name, filt in filters.items():
            res = rollout(system, filt, x0, dt=dt, horizon=T, seed=seed, record=K)
            psi0 = _psi_values(filt, j, x0)
            sup_grid = float(_psi_values(filt, j, grid).max())
            lam = min(sup_grid, BAND_LAMBDA * float(psi0.max()))
            paths = _judge_paths(system, filt, j, res, dt, lam)
            bound = float(psi0.clamp_min(0).mean()) / lam * math.exp(-spec.alpha2 * T)
            prop = wilson(int(paths["success"].sum()), K, CONFIDENCE)
            h_prop = wilson(int(paths["h_ok"].sum()), K, CONFIDENCE)
            steps = int(round(T / dt)) * K
            per[name] = {
                "success": prop.k,
                "rate": prop.rate,
                "upper": prop.hi,
                "bound": bound,
                "lambda": lam,
                "sup_psi_on_grid": sup_grid,
                "reached_top": paths["reached_top"],
                "holds": prop.hi >= bound,
                "h_rate": h_prop.rate,
                "h_upper": h_prop.hi,
                "h_holds": h_prop.hi >= bound,
                "implication_violations": paths["implication_violations"],
                "left_region_with_psi_ok": paths["left_region_with_psi_ok"],
                "fallback_share": float(res.fallbacks.sum()) / steps,
                "h_safe_rate": float(res.safe.mean()),
            }
        rows.append(
            {
                "setting": label,
                "barrier": spec.name,
                "alpha1": spec.alpha1,
                "alpha2": spec.alpha2,
                "horizon": T,
                "trajectories": K,
                "no_diffusion_in_h": no_diffusion,
                "vacuous_below": wilson(0, K, CONFIDENCE).hi,
                **sizes,
                "filters": per,
            }
        )
    return rows


def _task(label: str, j: int) -> int:
    """The spawn-key task index of (setting, barrier j): a fixed table, so streams never collide."""
    return {"wall": 0, "obstacles": 100}.get(label, 200) + j


def _learned(ctx: Context, system, name: str):
    """DDSCBF-GP's terms from the Σ model (reduced data under --quick)."""
    exp = ctx.experiment
    over = {
        "name": name,
        "system": name,
        "gp.target": "sigma",
        "gp.restarts": 1,
        "data.points": ctx.size(60, 200),
        "data.draws": ctx.size(2_000, 20_000),
        "seed": ctx.seed_for("degree2_bound", _task(name, 0), 2) % (2**31),
    }
    return fit_barrier_models(exp.with_overrides(**over), system, ["ddscbf-gp"])["ddscbf-gp"]


def _curve(r: dict) -> Curve:
    """Measured P[ψ̂ ≥ 0 on [0, T]] per filter (x = index in the order of the label) beside each one's bound."""
    names = [n for n in FILTERS if n in r["filters"]]
    return Curve(
        name=f"degree2_bound.{r['setting']}.{r['barrier']}",
        x=list(range(len(names))),
        y=[r["filters"][n]["rate"] for n in names],
        bound=[r["filters"][n]["bound"] for n in names],
        xlabel="filter: " + ", ".join(f"{i} {n}" for i, n in enumerate(names)),
        ylabel="P[ψ̂ ≥ 0 on [0, T]]",
        bound_label="(E ψ̂₀/λ)·e^{−α₂T}",
    )


def _meets(f: dict, row: dict) -> bool:
    """The bound holds for filter ``f``; where ∇h·b ≡ 0 also its consequence for h (rate and implication)."""
    if not f["holds"]:
        return False
    return not row["no_diffusion_in_h"] or (f["h_holds"] and f["implication_violations"] == 0)


def degree2_bound(ctx: Context) -> CheckResult:
    K = ctx.size(1000, 2000)
    dt = ctx.experiment.dt
    settings = [("wall", wall(**WALL))]
    if any(s.degree == 2 for s in ctx.system.barriers):
        settings.append(("obstacles" if ctx.system.name == "obstacles" else ctx.system.name, ctx.system))
    rows = []
    for label, system in settings:
        learned = _learned(ctx, system, label)
        rows += _setting(label, system, learned, ctx, K, dt, "exact" if len(system.barriers) == 1 else "piqp")
    gates, controls = [], []
    for r in rows:
        f = r["filters"]
        tag = f"{r['setting']}:{r['barrier']}"
        if f[POSITIVE]["bound"] < r["vacuous_below"]:
            gates.append(
                f"{tag}: the bound {f[POSITIVE]['bound']:.3g} is below the upper bound of 0 successes (vacuous)"
            )
        for name in ("ddscbf-gp", POSITIVE):
            if f[name]["fallback_share"] > GATE_FALLBACK:
                gates.append(
                    f"{tag}: {name} fell back on {100 * f[name]['fallback_share']:.1f}% of the steps"
                )
        ctrl = f["Δ̂_ψ + c"]
        controls.append(
            control(
                f"Δ̂_ψ + c ({tag})",
                ctrl["holds"],
                ctrl["upper"] - ctrl["bound"],
                0.0,
                "one-sided Wilson upper bound − Kushner bound; fails when < 0",
            )
        )
        if r["no_diffusion_in_h"]:
            ctrl = f["Δ̂_h + c_h"]
            controls.append(
                control(
                    f"Δ̂_h + c_h ({tag})",
                    ctrl["h_holds"] and ctrl["implication_violations"] == 0,
                    ctrl["h_upper"] - ctrl["bound"],
                    0.0,
                    "one-sided Wilson upper bound of P[h_j > 0 on [0, T]] − the ψ̂ bound (implied when ∇h·b ≡ 0 "
                    "and the margin covers Δ_h); fails when < 0 or when a path has h ≤ 0 while ψ̂ ≥ 0 so far",
                )
            )
        pos = f[POSITIVE]
        if not _meets(pos, r):
            gates.append(
                f"{tag}: positive control failed: the oracle SCBF, which meets the hypothesis, has upper bound "
                f"{pos['upper']:.3g} against the bound {pos['bound']:.3g} and {pos['implication_violations']} "
                "implication violations (the bound, its λ or the simulation is wrong)"
            )
    real = [r["filters"]["ddscbf-gp"] for r in rows]
    passed = all(_meets(x, r) for x, r in zip(real, rows, strict=True))
    stat = min(x["upper"] - x["bound"] for x in real)
    return CheckResult(
        name="degree2_bound",
        statistic=stat,
        bound=0.0,
        passed=bool(passed),
        details={
            "rows": rows,
            "statistic_is": "min over settings and degree-2 barriers of (one-sided Wilson upper bound of "
            "P[ψ̂ ≥ 0 on [0, T]] − (E max(ψ̂(x₀), 0)/λ)·e^{−α₂T}) of DDSCBF-GP",
            "pass_rule": f"no {100 * CONFIDENCE:g}% Wilson upper bound below the bound, and no implication "
            "violation where ∇h·b ≡ 0",
            "event": "ψ̂ ≥ 0 at every Euler step until T, the first exit from C ∩ X or the first step with ψ̂ ≥ λ, "
            "and h_j > 0 at an exit before that; "
            "exits through X or another barrier with ψ̂ ≥ 0 are successes of the theorem (counted)",
            "lambda_is": f"the band's top: min(sup of ψ̂ on a grid of C, {BAND_LAMBDA:g}·max ψ̂(x₀)), per filter "
            "(each filter's ψ̂ carries its own Δ̂_h)",
            "false_failure_probability": f"≤ {2 * len(rows) * (1 - CONFIDENCE) / 2:.1e} per filter if the bound holds "
            "(one-sided Wilson at the upper end of a two-sided 99.9% interval, union over rows and over the ψ̂ and "
            "h rates); the implication is deterministic given the hypothesis (exact on the Euler grid for convex h)",
            "not_claimed": "nothing almost-sure or pathwise (So, Clark & Fan, arXiv 2312.02430)",
        },
        curves=tuple(_curve(r) for r in rows),
        negative_controls=tuple(controls),
        gate_reason="; ".join(gates),
    )
