"""Interval estimates used across the library (thin wrappers over scipy, DESIGN.md §6)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Proportion:
    """``k`` successes out of ``n`` with a two-sided interval at ``confidence``."""

    k: int
    n: int
    lo: float
    hi: float
    confidence: float = 0.95

    @property
    def rate(self) -> float:
        return self.k / self.n if self.n else float("nan")

    def to_dict(self) -> dict:
        return {
            "rate": self.rate,
            "k": self.k,
            "n": self.n,
            "ci": [self.lo, self.hi],
            "confidence": self.confidence,
        }


def wilson(k: int, n: int, confidence: float = 0.95) -> Proportion:
    """Wilson score interval for a binomial proportion (scipy ``binomtest(...).proportion_ci``)."""
    from scipy import stats as sps  # lazy: scipy.stats costs ~0.5 s at CLI start-up

    ci = sps.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return Proportion(int(k), int(n), float(ci.low), float(ci.high), confidence)


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> Proportion:
    """Exact (Clopper–Pearson) interval."""
    from scipy import stats as sps

    ci = sps.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="exact")
    return Proportion(int(k), int(n), float(ci.low), float(ci.high), confidence)


def paired_difference(a: np.ndarray, b: np.ndarray, confidence: float = 0.95) -> tuple[float, float, float]:
    """Difference of two paired proportions ``mean(a) − mean(b)`` with Newcombe's hybrid score interval.

    ``a`` and ``b`` are boolean outcomes of the same trials (common random numbers). Newcombe
    (1998, Stat. Med. 17:873, method 10) combines the Wilson intervals of both margins with the
    phi correlation of the pairs; it stays inside [−1, 1] and is non-degenerate when no pair differs.
    """
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    n = a.size
    if n == 0 or b.size != n:
        raise ValueError(
            f"paired_difference: got {a.size} and {b.size} outcomes; need the same non-zero count"
        )
    n11 = int((a & b).sum())
    n10 = int((a & ~b).sum())
    n01 = int((~a & b).sum())
    n00 = n - n11 - n10 - n01
    p1, p2 = (n11 + n10) / n, (n11 + n01) / n
    w1, w2 = wilson(n11 + n10, n, confidence), wilson(n11 + n01, n, confidence)
    den = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    phi = (n11 * n00 - n10 * n01) / math.sqrt(den) if den > 0 else 0.0
    d = p1 - p2
    lo = d - math.sqrt(
        max((p1 - w1.lo) ** 2 - 2 * phi * (p1 - w1.lo) * (w2.hi - p2) + (w2.hi - p2) ** 2, 0.0)
    )
    hi = d + math.sqrt(
        max((w1.hi - p1) ** 2 - 2 * phi * (w1.hi - p1) * (p2 - w2.lo) + (p2 - w2.lo) ** 2, 0.0)
    )
    return float(d), float(max(lo, -1.0)), float(min(hi, 1.0))


def relative_sd_floor(transitions: int, rank: int = 1) -> float:
    """The smallest relative standard deviation ``sd(Δ̂_h(x)) / |Δ_h(x)|`` any unbiased estimator can reach from
    ``transitions`` one-step Euler–Maruyama transitions, at every state x and for every barrier h (Cramér–Rao).

    Take the most favourable case: Σ(x) = c·Σ₀(x) with Σ₀ known and only the scale c unknown. A transition
    at x has e ~ N(0, c Σ₀(x) dt); its score in c is ``(q − r)/(2c)`` with ``q = eᵀΣ₀⁺e/(c dt) ~ χ²_r``,
    r = rank Σ₀(x) ≤ ``rank``, so its Fisher information is r/(2c²) and M transitions carry at most
    ``rank·M/(2c²)``. Hence Var(ĉ) ≥ 2c²/(rank·M), and Δ̂_h(x) = ĉ·½tr(Σ₀∇²h) has a relative SD of at
    least ``√(2/(rank·M))`` wherever Δ_h(x) ≠ 0. A richer model of Σ contains this one-parameter family
    as a submodel, so its bound can only be larger. ``rank``: an upper bound on rank Σ, min(n, d) of the
    system. A one-sided (1 − δ) lower confidence bound on Δ_h built from an (asymptotically) normal
    estimator therefore needs a margin of at least ``z_{1−δ}·√(2/(rank·M))·|Δ_h(x)|``.
    """
    if not isinstance(transitions, int | np.integer) or transitions < 1:
        raise ValueError(f"transitions: got {transitions!r}, need an integer M >= 1")
    if not isinstance(rank, int | np.integer) or rank < 1:
        raise ValueError(f"rank: got {rank!r}, need an integer >= 1 (an upper bound on rank Σ)")
    return math.sqrt(2.0 / (int(rank) * int(transitions)))


@dataclass(frozen=True)
class Slope:
    """A least-squares slope with its standard error."""

    slope: float
    intercept: float
    stderr: float
    rvalue: float

    def to_dict(self) -> dict:
        return {"slope": self.slope, "intercept": self.intercept, "stderr": self.stderr, "r": self.rvalue}


def loglog_slope(x, y) -> Slope:
    """Slope of ``log y`` against ``log x`` (``scipy.stats.linregress``)."""
    from scipy import stats as sps

    res = sps.linregress(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)))
    return Slope(float(res.slope), float(res.intercept), float(res.stderr), float(res.rvalue))
