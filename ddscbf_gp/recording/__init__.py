"""Rerun recordings of experiments: safe set, training data, GP field, closed-loop trajectories.

This package is the only part of ddscbf-gp that imports :mod:`rerun` (the recording of verification
results is :func:`verification.record_checks`). Modules: :mod:`.recorder` (the :class:`Recorder`),
:mod:`.blueprint` (the viewer layout), :mod:`.run` (:func:`record_run`), :mod:`.read` (reading back),
:mod:`.validate` (input checks, scene colours). A :class:`Recorder` writes one
``.rrd`` file that a user opens with ``rerun PATH.rrd``::

    with Recorder("out/run.rrd", recording_id="exp-pendulum-seed-0") as rec:
        rec.safe_set([boundary_xy], domain_box=(low, high))
        rec.training_points(X, values=delta_hat)
        rec.trajectories("ddscbf-gp", paths, h, u, dt, exit_steps=exits, fallback=fb)
        rec.curve("calibration", alphas, empirical, bound=alphas)

Layout of the file (entity paths):

* ``world/safe_set`` (static line strips, boundary of C in the plane of the first two state
  coordinates), ``world/safe_set/domain`` (the domain box, if given);
* ``world/training_points`` (static points, coloured by value);
* ``methods/{method}/phase`` (static, one line strip per trajectory), ``methods/{method}/exits``
  (static points where trajectories left), ``methods/{method}/h/{id}`` and
  ``methods/{method}/u/{id}`` (scalar series on the timelines ``step`` (sequence) and ``t``
  (duration, seconds)), ``methods/{method}/events`` (text log of exits and QP fallbacks);
* ``learning/gp/mean``, ``learning/gp/band``, ``learning/gp/true_delta`` (static points),
  ``learning/gp/legend`` (colour ranges);
* ``verification/{name}/x|value|bound`` (scalar series on the sequence timeline ``index``);
* ``log`` (text messages).

Determinism: no wall-clock ``log_time`` and no ``log_tick`` timeline is written, the recording
properties hold only the recording name (no start time), and the recording id is the string the
caller gives. Rerun 0.41 still gives every row and chunk a fresh time-based id (TUID), writes the
store-info message with a fresh id, and the column order of the footer's manifest varies between
runs (no setting switches these off), so two runs on the same inputs give files with **the same
contents but not the same bytes**. Compare them with :func:`content_digest`; ``rerun rrd compare A B``
also accepts them, except when the data holds NaN (it reports NaN != NaN). The blueprint (viewer
layout) gets random ids as well.

The file is written to a temporary file next to ``path`` and renamed onto ``path`` by
:meth:`Recorder.close`, so an interrupted run never leaves a truncated file at ``path``.
"""

from __future__ import annotations

from ..colors import DEFAULT_METHOD_COLOR, METHOD_COLORS, method_color
from .read import content_digest, read_entities, verify_file
from .recorder import Recorder
from .run import record_run

__all__ = [
    "DEFAULT_METHOD_COLOR",
    "METHOD_COLORS",
    "Recorder",
    "content_digest",
    "method_color",
    "read_entities",
    "record_run",
    "verify_file",
]
