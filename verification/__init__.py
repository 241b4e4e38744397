"""Empirical verification of the theory behind ddscbf-gp (paper §III–IV).

Each check measures a quantity and prints it beside its bound; see :data:`REGISTRY` (the explicit table
of :mod:`.registry`) and :func:`run_checks`; :func:`record_checks` writes their curves to a rerun
recording. This package, like the oracle baseline, may read the true diffusion b.
"""

from .base import CheckResult, Context, Control, Curve, Verdict
from .recording import record_checks
from .registry import REGISTRY, run_checks

__all__ = ["REGISTRY", "CheckResult", "Context", "Control", "Curve", "Verdict", "run_checks", "record_checks"]
