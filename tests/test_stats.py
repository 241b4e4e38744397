"""``ddscbf_gp.stats``: the Cramér–Rao floor on the relative SD of Δ̂ (the price-of-a-margin study)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ddscbf_gp.stats import relative_sd_floor

R = 4000  # replications of the estimator
M = 200  # transitions per replication


def _ml_scale(rank: int, seed: int) -> np.ndarray:
    """R replications of the ML estimate ĉ of the scale of Σ = c·Σ₀ from M Gaussian innovations (c = 0.7)."""
    rng = np.random.default_rng(seed)
    c, dt = 0.7, 0.01
    L = np.array([[1.0, 0.0], [0.4, 0.5]])[:, :rank]  # Σ₀ = L Lᵀ of rank ``rank``
    e = math.sqrt(c * dt) * rng.standard_normal((R, M, rank)) @ L.T  # e ~ N(0, c Σ₀ dt)
    S0p = np.linalg.pinv(L @ L.T)
    q = np.einsum("rmi,ij,rmj->rm", e, S0p, e) / dt  # q/c ~ χ²_rank
    return q.mean(1) / rank / c  # ĉ/c


@pytest.mark.parametrize("rank", [1, 2])
def test_floor_is_attained_by_the_ml_scale_estimate(rank):
    """The ML estimate of the scale attains the floor: its relative SD over R = 4000 replications is
    √(2/(rank·M)) within 4.5 standard errors of a sample SD (relative SE ≈ √((κ − 1)/(4R)) ≈ 0.0114 with the
    estimate's kurtosis κ ≈ 3 + 12/(rank·M)), a false-failure probability of 7e-6 per case. Negative controls:
    the floor without the factor 2 (√(1/(rank·M))) and the rank-2 floor on rank-1 data are off by √2 and fail."""
    est = _ml_scale(rank, seed=11 + rank)
    sd = float(est.std(ddof=1))
    floor = relative_sd_floor(M, rank)
    tol = 4.5 * math.sqrt((2.0 + 12.0 / (rank * M)) / (4 * R))
    assert abs(sd / floor - 1) <= tol, (sd, floor)
    assert abs(float(est.mean()) - 1) <= 4.5 * floor / math.sqrt(R)  # unbiased
    wrong = [math.sqrt(1.0 / (rank * M))] + ([relative_sd_floor(M, 2)] if rank == 1 else [])
    for w in wrong:
        assert abs(sd / w - 1) > tol, w


def test_a_less_efficient_estimator_stays_above_the_floor():
    """The median of q, rescaled to be unbiased, has a larger SD than the floor (asymptotic efficiency of the
    χ²₁ median ≈ 0.39 ⇒ SD ratio ≈ 1.6); the test asks only ratio > 1 + 4.5 × its SE (≈ 0.018), false-failure
    probability < 1e-5."""
    rng = np.random.default_rng(5)
    q = rng.standard_normal((R, M)) ** 2  # c = 1, Σ₀ = 1, rank 1
    med = np.median(q, axis=1) / 0.454936  # median of χ²₁
    ratio = float(med.std(ddof=1)) / relative_sd_floor(M, 1)
    assert ratio > 1 + 4.5 * 0.018, ratio


@pytest.mark.parametrize("bad", [0, -3, 2.5, "10"])
def test_floor_rejects_bad_counts(bad):
    with pytest.raises(ValueError, match="transitions"):
        relative_sd_floor(bad)
    with pytest.raises(ValueError, match="rank"):
        relative_sd_floor(10, bad)
