"""Every form of data the learners take, lowest layer above the systems.

- :mod:`~ddscbf_gp.data.algorithm1`: Algorithm 1 (one-step transitions from sample points), the
  :class:`Dataset` of per-point sufficient statistics, its ``.npz`` IO, and recorded ``(x, u, x', dt)``
  transitions (:func:`from_transitions`);
- :mod:`~ddscbf_gp.data.logs`: trajectory logs (:class:`TransitionLog`: CSV/Parquet/npz, one row per step,
  validated) and :func:`collect_rollouts` under a behaviour policy;
- :mod:`~ddscbf_gp.data.cells`: transitions aggregated into the cells of a grid over X (:class:`CellData`),
  the observations of the Σ-, Δ- and drift GPs fitted on logs.
"""

from .algorithm1 import (
    FORMAT_VERSION,
    RECORDED_KEYS,
    CollectConfig,
    Dataset,
    collect,
    from_transitions,
    load_transitions,
)
from .cells import (
    MAX_CELLS,
    CellData,
    aggregate,
    delta_cells,
    drift_cells,
    entries_for,
    sigma_cells,
    sigma_cells_replicates,
)
from .logs import RolloutConfig, TransitionLog, Transitions, collect_rollouts, load_log, load_policy

__all__ = [
    "CollectConfig",
    "Dataset",
    "collect",
    "load_transitions",
    "from_transitions",
    "FORMAT_VERSION",
    "RECORDED_KEYS",
    "TransitionLog",
    "Transitions",
    "RolloutConfig",
    "collect_rollouts",
    "load_log",
    "load_policy",
    "CellData",
    "MAX_CELLS",
    "entries_for",
    "aggregate",
    "sigma_cells",
    "sigma_cells_replicates",
    "delta_cells",
    "drift_cells",
]
