"""ddscbf-gp: data-driven stochastic control barrier functions with Gaussian-process learning.

See README.md and the documentation site (``make docs``; sources in ``docs/``). The data flow is
System → sampler → estimator → Dataset → learner → margin → safety filter → Monte Carlo.
The loop API: ``learned = learn(system)``, ``shield = Shield(system, learned=learned)``, ``u = shield(x, u_nom)``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .barriers import Barrier, BarrierEval
from .box import Box
from .errors import (
    ConfigError,
    DataError,
    DDSCBFError,
    DomainError,
    InfeasibleQPError,
    ModelError,
    NumericalError,
    ShapeError,
    SystemLoadError,
)
from .learned import Learned, LearnedDelta, learn
from .shield import Shield, ShieldOutput
from .single_state import SingleState
from .systems import System, load_system, make_system

__all__ = [
    "Barrier",
    "BarrierEval",
    "Box",
    "ConfigError",
    "DDSCBFError",
    "DataError",
    "DomainError",
    "InfeasibleQPError",
    "Learned",
    "LearnedDelta",
    "ModelError",
    "NumericalError",
    "ShapeError",
    "Shield",
    "ShieldOutput",
    "SingleState",
    "System",
    "SystemLoadError",
    "__version__",
    "learn",
    "load_system",
    "make_system",
]
