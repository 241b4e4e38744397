"""The one error hierarchy of ddscbf-gp.

Every error names the parameter at fault and says how to fix it. All derive from
:class:`DDSCBFError`, and the value-like ones also from :class:`ValueError`, so that
``except ValueError`` in user code keeps working.
"""

from __future__ import annotations


class DDSCBFError(Exception):
    """Base class of every error raised by ddscbf-gp."""


class ConfigError(DDSCBFError, ValueError):
    """A configuration value is invalid (unknown key, out-of-range number, missing piece)."""


class ShapeError(DDSCBFError, ValueError):
    """A tensor has the wrong shape; the message gives the shape got and the shape expected."""


class DomainError(DDSCBFError, ValueError):
    """A state is non-finite, outside the state box X or outside the safe set C."""


class DataError(DDSCBFError, ValueError):
    """A dataset or recorded-transition file is corrupt, truncated or mismatched."""


class ModelError(DDSCBFError, ValueError):
    """A learner cannot be fitted or loaded (too few points, constant targets, wrong dataset)."""


class NumericalError(DDSCBFError, RuntimeError):
    """A numerical routine failed (e.g. a Cholesky that fails even after jitter escalation)."""


class InfeasibleQPError(DDSCBFError, RuntimeError):
    """A safety-filter QP has no solution and the caller asked not to fall back."""


class FitWarning(UserWarning):
    """A fit finished but did not converge, lost restarts, or hit numerical trouble (the model is still usable)."""


class MarginWarning(UserWarning):
    """A margin that holds but is set by its construction rather than by the data (e.g. a band whose continuum
    term between grid nodes dominates): valid, and likely too conservative for the filter to act."""


class FormatError(DDSCBFError, ValueError):
    """A file was written by another version of ddscbf-gp in a format this version cannot read."""


class SystemLoadError(DDSCBFError, ValueError):
    """A user system spec (``file.py:factory`` or ``package.module:factory``) cannot be loaded."""
