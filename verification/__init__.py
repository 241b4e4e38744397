"""Empirical verification of the theory behind ddscbf-gp (paper §III–IV).

Each check measures a quantity and prints it beside its bound; see :data:`REGISTRY` and
:func:`run_checks`. This package, like the oracle baseline, may read the true diffusion b.
"""

from .base import REGISTRY, CheckResult, Context, Control, Curve, Verdict, run_checks
from .checks import *  # noqa: F401,F403  (registers the checks)

__all__ = ["REGISTRY", "CheckResult", "Context", "Control", "Curve", "Verdict", "run_checks"]
