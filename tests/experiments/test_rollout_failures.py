"""Non-finite rollout states are numerical failures (counted, warned, not "left C"), and
the nominal controller's own fallbacks (CLF-QP infeasible in U, L_gV = 0) are counted per run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ddscbf_gp import Box, make_system
from ddscbf_gp._checks import last_fallback
from ddscbf_gp.controllers import clf_qp
from ddscbf_gp.montecarlo import Action, nominal_policy, rollout
from ddscbf_gp.systems import load_system
from ddscbf_gp.systems.polynomial import CLFNominal

PROBE_FREE_BAND = (
    0.31,
    0.39,
)  # make_system's 16 probe points have no x₀ in this band (seeded), so f passes validation


def nan_band_system():
    lo, hi = PROBE_FREE_BAND

    def f(x):
        out = -0.2 * x
        bad = (x[:, 0] > lo) & (x[:, 0] < hi)
        return torch.where(bad.unsqueeze(-1), torch.full_like(out, float("nan")), out)

    return make_system(
        name="nan-band",
        f=f,
        g=lambda x: torch.zeros(x.shape[0], 2, 1, dtype=x.dtype),
        b=lambda x: 0.3 * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2),
        h=lambda x: 1.0 - (x * x).sum(-1),
        domain=Box(low=(-1.5, -1.5), high=(1.5, 1.5)),
        inputs=Box(low=(-1.0,), high=(1.0,)),
        nominal=lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype),
    )


def test_non_finite_states_are_numerical_failures_not_exits():
    system = nan_band_system()
    x0 = torch.tensor(
        [[0.2, 0.0], [0.35, 0.0], [-0.5, 0.0]], dtype=torch.float64
    )  # the second starts in the band
    with pytest.warns(RuntimeWarning, match=r"1 of 3 trajectories reached a non-finite state"):
        res = rollout(system, nominal_policy(system), x0, dt=0.01, horizon=0.05, seed=0, noise=False)
    assert res.numerical_failure.tolist() == [False, True, False]
    assert not res.safe[1] and not res.left_domain[1] and res.exit_time[1] == pytest.approx(0.01)
    assert res.safe[0] and res.safe[2]
    assert torch.isfinite(
        torch.as_tensor(res.final_state)
    ).all()  # the failed trajectory keeps its last finite state
    s = res.summary()
    assert s["numerical_failures"] == 1 and s["left_domain"] == 0


def test_clf_law_reports_where_it_cannot_decrease_v():
    clf = CLFNominal(gamma=1.0, u_max=5.0)
    # V = x₁² + x₂², L_fV = 2x₁(−0.6x₁ − x₂) + 2x₂x₁³, L_gV = 2x₂²:
    # (−2, −0.3): L_fV + γV = −1.2 + 4.09 = 2.89, L_gV = 0.18 → needs u ≈ −16, clipped to −5 (a fallback)
    # (0.5, −1): L_fV + γV = 0.45 + 1.25 = 1.7, L_gV = 2 → u = −0.85 meets it
    # (−1, 0): L_gV = 0 but L_fV + γV = −0.2 < 0: u = 0 meets it
    x = torch.tensor([[-2.0, -0.3], [0.5, -1.0], [-1.0, 0.0]], dtype=torch.float64)
    u = clf(x)
    assert last_fallback(clf).tolist() == [True, False, False]
    assert u[0, 0] == -5.0 and u[1, 0] == pytest.approx(-0.85)


def test_clf_qp_counts_infeasible_and_lgv_zero_states():
    inputs = Box(low=(-1.0,), high=(1.0,))
    # V = |x|², f = ±x (+ where x₁ > 0: V grows), g = [0, x₂]: L_fV = ±2|x|², L_gV = 2x₂²
    f = lambda x: torch.where(x[:, :1] > 0, x, -x)  # noqa: E731
    g = lambda x: torch.stack([torch.zeros_like(x[:, 0]), x[:, 1]], -1).unsqueeze(-1)  # noqa: E731
    ctrl = clf_qp(lambda x: (x * x).sum(-1), f, g, inputs=inputs, gamma=1.0)
    x = torch.tensor([[1.0, 0.0], [-1.0, 0.5], [1.0, 1.0], [-0.5, 0.0]], dtype=torch.float64)
    u = ctrl(x)
    # (1, 0): L_gV = 0 and L_fV + γV = 3 > 0 — no input helps (counted); (−1, 0.5): u = 0 meets it;
    # (1, 1): needs u ≤ −3 ∉ U (counted); (−0.5, 0): L_gV = 0 but V already decreases fast enough
    assert last_fallback(ctrl).tolist() == [True, False, True, False]
    assert u[1, 0] == 0.0 and u[3, 0] == 0.0


def test_rollout_counts_nominal_fallbacks_of_alive_trajectories_only():
    system = load_system("pendulum")
    K = 4
    mask = torch.tensor([True, False, True, True])

    def policy(x):
        return Action(u=torch.zeros(x.shape[0], 1, dtype=x.dtype), nominal_fallback=mask)

    x0 = system.barrier.sample(K, torch.Generator().manual_seed(0), h_min=0.05)
    # the policy's mask is per row of all K: it needs every row every step
    res = rollout(system, policy, x0, dt=0.01, horizon=0.1, seed=0, active_only=False)
    steps_alive = [10 if s else int(round(t / 0.01)) for s, t in zip(res.safe, res.exit_time, strict=True)]
    want = [n if m else 0 for n, m in zip(steps_alive, mask.tolist(), strict=True)]
    assert res.nominal_fallbacks.tolist() == want
    assert res.summary()["nominal_fallbacks"] == sum(want)


def test_run_json_counts_nominal_fallbacks_per_method():
    from ddscbf_gp.experiments import load_experiment, run_experiment

    exp = load_experiment("polynomial-s010").with_overrides(
        trajectories=40, methods=["cbf"], **{"data.points": 20, "data.draws": 200}
    )
    s = run_experiment(exp).summary()["methods"]["cbf"]
    assert s["nominal_fallbacks"] > 0 and 0 < s["trajectories_with_nominal_fallback"] <= 40
    assert s["numerical_failures"] == 0


def test_policy_on_live_rows_only_changes_nothing_but_the_calls():
    """The rollout calls the policy on the live and recorded rows only (``active_only``, the default); every
    output is the same as with all K rows each step, and the policy never sees a frozen row. Fails if the
    compaction drops a live row, misplaces the scattered inputs, or stops recording a dead recorded row."""
    from ddscbf_gp.filters import make_filter

    system = load_system("pendulum", noise_scale=10.0)
    filt = make_filter("cbf", system, system.nominal)
    x0 = system.barrier.sample(60, torch.Generator().manual_seed(3), h_min=0.01)
    seen = []

    def policy(x):
        seen.append(int(x.shape[0]))
        return filt(x)

    kw = dict(dt=0.01, horizon=2.0, seed=5, record=10)
    full = rollout(system, filt, x0, active_only=False, **kw)
    live = rollout(system, policy, x0, **kw)
    assert 0 < full.safe.sum() < 60  # some trajectories die: the compaction acts
    for name in ("safe", "exit_time", "min_h", "mean_abs_u", "fallbacks", "final_state", "paths", "u_paths"):
        np.testing.assert_array_equal(getattr(live, name), getattr(full, name), err_msg=name)
    assert min(seen) < 60 and max(seen) <= 60
