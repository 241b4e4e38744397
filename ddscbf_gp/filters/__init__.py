"""Safety filters: the constraints of every method and the QP around a nominal input.

:mod:`.single` is the paper's filter — one barrier of relative degree 1, its exact closed-form QP; :mod:`.several`
the m-constraint filter for several barriers of degree 1 or 2 (the stochastic HOCBF), with the Itô terms of
each method (CBF, oracle SCBF, learned — a Δ model per barrier or one Σ model for all).
"""

from .several import (
    BarrierTerms,
    ConstraintValues,
    ElasticPiqpSolver,
    MultiBarrierFilter,
    cbf_terms,
    degree_problems,
    degree_warning,
    drift_terms,
    learned_terms,
    make_multi_filter,
    margin_family,
    oracle_terms,
    sigma_drift_terms,
    sigma_margin_fn,
    sigma_terms,
)
from .single import (
    DEFAULT_METHODS,
    METHODS,
    Action,
    ConstraintTerms,
    DeltaFn,
    FilterConfig,
    Method,
    Mode,
    SafetyFilter,
    full_oracle_delta,
    learned_delta,
    make_filter,
    oracle_delta,
    zero_delta,
)

__all__ = [
    "Action",
    "ConstraintTerms",
    "DeltaFn",
    "FilterConfig",
    "DEFAULT_METHODS",
    "METHODS",
    "Method",
    "Mode",
    "SafetyFilter",
    "learned_delta",
    "make_filter",
    "full_oracle_delta",
    "oracle_delta",
    "zero_delta",
    "BarrierTerms",
    "ConstraintValues",
    "MultiBarrierFilter",
    "ElasticPiqpSolver",
    "cbf_terms",
    "oracle_terms",
    "learned_terms",
    "degree_warning",
    "drift_terms",
    "degree_problems",
    "make_multi_filter",
    "sigma_drift_terms",
    "sigma_margin_fn",
    "margin_family",
    "sigma_terms",
]
