"""The check registry: an explicit table of every check's entry point, in report order, and
:func:`run_checks`. (The checks import :mod:`.base`; nothing imports this module but the package.)"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from ddscbf_gp.errors import ConfigError

from .base import CheckFn, CheckResult, Context
from .checks import (
    band_coverage,
    degree2_bound,
    drift_coverage,
    estimator_bias,
    estimator_l1,
    gp_coverage,
    lln_l1,
    prob_bound_finite,
    prob_bound_strict,
    sigma_coverage,
    sup_error_vs_sigma,
)

__all__ = ["REGISTRY", "run_checks"]

#: name → entry point, in report order.
REGISTRY: dict[str, CheckFn] = {
    "lln_l1": lln_l1.lln_l1,
    "estimator_bias": estimator_bias.estimator_bias,
    "estimator_l1": estimator_l1.estimator_l1,
    "gp_coverage": gp_coverage.gp_coverage,
    "sigma_coverage": sigma_coverage.sigma_coverage,
    "band_coverage": band_coverage.band_coverage,
    "sup_error_vs_sigma": sup_error_vs_sigma.sup_error_vs_sigma,
    "prob_bound_strict": prob_bound_strict.prob_bound_strict,
    "prob_bound_finite": prob_bound_finite.prob_bound_finite,
    "degree2_bound": degree2_bound.degree2_bound,
    "drift_coverage": drift_coverage.drift_coverage,
}


def run_checks(
    names=None, *, context: Context, progress: Callable[[str], None] | None = None
) -> list[CheckResult]:
    """Run the named checks (all if ``names`` is empty) in registry order."""
    names = list(names or REGISTRY)
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise ConfigError(f"check: unknown {unknown}; valid checks are {', '.join(REGISTRY)}")
    out = []
    for name in names:
        if progress:
            progress(name)
        t = time.perf_counter()
        res = REGISTRY[name](context)
        out.append(dataclasses.replace(res, seconds=time.perf_counter() - t))
    return out
