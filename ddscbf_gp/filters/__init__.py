"""Safety filters: the constraints of every method and the QP around a nominal input.

One :class:`SafetyFilter` (:mod:`.safety_filter`) for m ≥ 1 barriers of relative degree 1 or 2 — with one
barrier of degree 1 the paper's filter and its exact closed-form QP; :mod:`.terms` holds the Itô terms of
each method as values of one type (:class:`BarrierTerms`: CBF, oracle SCBF, full oracle, learned — a Δ
model per barrier or one Σ model for all, with a learned drift error where one is fitted); :mod:`.config`
the settings (:class:`FilterConfig`) and a policy's output (:class:`Action`).
"""

from .config import DEFAULT_METHODS, METHODS, Action, FilterConfig, Method, Mode
from .safety_filter import (
    ConstraintValues,
    FilterSolution,
    SafetyFilter,
    degree_problems,
    degree_warning,
    make_filter,
)
from .terms import (
    BarrierTerms,
    DeltaFn,
    cbf_terms,
    drift_terms,
    full_oracle_delta,
    learned_delta,
    learned_terms,
    margin_family,
    oracle_delta,
    oracle_terms,
    sigma_drift_terms,
    sigma_margin_fn,
    sigma_terms,
    zero_delta,
)

__all__ = [
    "Action",
    "BarrierTerms",
    "ConstraintValues",
    "DEFAULT_METHODS",
    "DeltaFn",
    "FilterConfig",
    "FilterSolution",
    "METHODS",
    "Method",
    "Mode",
    "SafetyFilter",
    "cbf_terms",
    "degree_problems",
    "degree_warning",
    "drift_terms",
    "full_oracle_delta",
    "learned_delta",
    "learned_terms",
    "make_filter",
    "margin_family",
    "oracle_delta",
    "oracle_terms",
    "sigma_drift_terms",
    "sigma_margin_fn",
    "sigma_terms",
    "zero_delta",
]
