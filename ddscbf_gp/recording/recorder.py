"""The :class:`Recorder`: one ``.rrd`` file of an experiment — safe set, training data, GP field, closed-loop
trajectories, curves, text (layout of the file and what rerun still varies between runs: :mod:`ddscbf_gp.recording`)."""

from __future__ import annotations

import os
import weakref
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..colors import method_color
from ..errors import ConfigError, DomainError, ShapeError
from .blueprint import make_blueprint
from .validate import (
    _LEVELS,
    DOMAIN_COLOR,
    EXIT_COLOR,
    SAFE_SET_COLOR,
    TRAINING_COLOR,
    _array,
    _check_entity,
    _check_name,
    _colormap,
    _expect,
    _finite,
    _finite_rows,
    _shade,
)

__all__ = ["Recorder"]


def _discard(rec: rr.RecordingStream, tmp: str) -> None:
    """Finalizer of an unclosed recorder: stop the stream and delete its temporary file."""
    try:
        rec.disconnect()
    except Exception:  # noqa: BLE001 - best effort at garbage collection / interpreter exit
        pass
    try:
        os.unlink(tmp)
    except OSError:
        pass


class Recorder:
    """Writes a .rrd file a user opens with ``rerun PATH.rrd``.

    Deterministic for given inputs: no wall-clock timeline, no start time, and the recording id is
    the given string (see the module docstring for what rerun still varies between runs).

    Parameters
    ----------
    path:
        Final location of the ``.rrd`` file; parent folders are created. The data goes to a
        temporary file in the same folder and is renamed onto ``path`` by :meth:`close`.
    app_id:
        Rerun application id (the viewer groups recordings by it).
    recording_id:
        Rerun recording id, e.g. ``f"{experiment}-seed-{seed}"``; also the default recording name.
    name:
        Recording name shown in the viewer (default: ``recording_id``).
    blueprint:
        If True, :meth:`close` sends a default viewer layout (phase plane with the safe set and all
        trajectories, one plot per method for h and u, the GP field, the verification curves, the
        text logs).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        app_id: str = "ddscbf-gp",
        recording_id: str,
        name: str | None = None,
        blueprint: bool = True,
    ) -> None:
        if not isinstance(recording_id, str) or not recording_id:
            raise ConfigError("recording_id: pass a non-empty string, e.g. f'{experiment}-seed-{seed}'")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        from ..provenance import make_temp_file

        fd, tmp = make_temp_file(self.path)
        os.close(fd)
        self._tmp = tmp
        self._blueprint = bool(blueprint)
        self._closed = False
        self._methods: list[str] = []
        self._curves: list[str] = []
        self._parts: set[str] = set()  # which kinds of content were logged (for the blueprint)
        self._gp_entity = "learning/gp"
        self._world: list[str] = []
        self._text_entities: list[str] = []
        self._text_count = 0
        rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=False)
        self._rec = rec
        self._finalizer = weakref.finalize(self, _discard, rec, tmp)
        rec.save(tmp)  # before anything is logged
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.send_recording_name(recording_id if name is None else str(name))

    # ------------------------------------------------------------------ context manager / closing

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def closed(self) -> bool:
        """True after :meth:`close` or :meth:`abort`."""
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise ConfigError(f"Recorder for {self.path} is closed")

    def close(self) -> Path:
        """Finish the file (viewer layout, footer) and rename it onto ``path``; idempotent. Returns ``path``."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            if self._blueprint:
                self._rec.send_blueprint(self._make_blueprint(), make_active=True, make_default=True)
            self._rec.disconnect()
            self._finalizer.detach()
            os.replace(self._tmp, self.path)
        except BaseException:
            self._finalizer()
            raise
        return self.path

    def abort(self) -> None:
        """Stop writing and delete the temporary file; ``path`` is left as it was. Idempotent."""
        self._closed = True
        self._finalizer()

    # ------------------------------------------------------------------ static scene content

    def safe_set(
        self,
        boundary: Sequence[np.ndarray],
        *,
        domain_box: tuple[np.ndarray, np.ndarray] | None = None,
        entity: str = "world/safe_set",
    ) -> None:
        """Log the boundary of the safe set C as static line strips.

        Parameters
        ----------
        boundary:
            List of ``(M_j, 2)`` arrays (or ``(M_j, n)``: the first two coordinates are used), one
            closed or open curve each; non-finite rows are dropped.
        domain_box:
            ``(low, high)``, each of shape ``(>=2,)``: the state box X, drawn as a rectangle under
            ``f"{entity}/domain"``.
        """
        self._check_open()
        entity = _check_entity(entity)
        if isinstance(boundary, np.ndarray) and boundary.ndim == 2:
            boundary = [boundary]
        strips = []
        for j, b in enumerate(boundary):
            a = _array(b, f"boundary[{j}]", 2)
            if a.shape[1] < 2:
                raise ShapeError(f"boundary[{j}]: got shape {a.shape}, expected (M, 2)")
            strips.append(_finite_rows(a[:, :2]))
        if not strips:
            raise ShapeError("boundary: pass at least one (M, 2) curve")
        self._rec.log(
            entity,
            rr.LineStrips2D(
                strips,
                colors=[SAFE_SET_COLOR],
                radii=rr.components.Radius.ui_points(1.5),
                labels=["∂C"] if len(strips) == 1 else None,
            ),
            static=True,
        )
        self._world.append(entity)
        if domain_box is not None:
            low = _array(domain_box[0], "domain_box[0]", 1)
            high = _array(domain_box[1], "domain_box[1]", 1)
            if low.shape[0] < 2 or high.shape != low.shape:
                raise ShapeError(
                    f"domain_box: got shapes {low.shape}, {high.shape}, expected two equal (>=2,)"
                )
            _finite(low[:2], "domain_box[0]")
            _finite(high[:2], "domain_box[1]")
            (x0, y0), (x1, y1) = low[:2], high[:2]
            rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
            self._rec.log(
                f"{entity}/domain",
                rr.LineStrips2D([rect], colors=[DOMAIN_COLOR], radii=rr.components.Radius.ui_points(1.0)),
                static=True,
            )

    def training_points(
        self, points: np.ndarray, values: np.ndarray | None = None, entity: str = "world/training_points"
    ) -> None:
        """Log the training states as static 2-D points (first two coordinates).

        Parameters
        ----------
        points:
            ``(N, n)`` states, ``n >= 2``.
        values:
            ``(N,)`` optional values (e.g. the estimated diffusion targets); the points are then
            coloured by value (viridis, min to max) and the colour range is written as a static
            text document ``f"{entity}/legend"``.
        """
        self._check_open()
        entity = _check_entity(entity)
        p = _array(points, "points", 2)
        if p.shape[1] < 2:
            raise ShapeError(f"points: got shape {p.shape}, expected (N, n) with n >= 2")
        _finite(p[:, :2], "points")
        if values is None:
            colors = [TRAINING_COLOR]
            legend = None
        else:
            v = _array(values, "values", 1)
            _expect(v, (p.shape[0],), "values")
            colors, lo, hi = _colormap(v)
            legend = f"training values: viridis from {lo:.6g} (dark) to {hi:.6g} (yellow)"
        self._rec.log(
            entity,
            rr.Points2D(p[:, :2], colors=colors, radii=rr.components.Radius.ui_points(3.0)),
            static=True,
        )
        if legend is not None:
            self._rec.log(f"{entity}/legend", rr.TextDocument(legend), static=True)
        self._world.append(entity)

    def gp_field(
        self,
        grid: np.ndarray,
        mean: np.ndarray,
        band: np.ndarray,
        *,
        true_delta: np.ndarray | None = None,
        entity: str = "learning/gp",
    ) -> None:
        """Log a learned field on a 2-D grid as static coloured points.

        Writes ``f"{entity}/mean"`` (coloured by ``mean``), ``f"{entity}/band"`` (coloured by the
        band width), ``f"{entity}/true_delta"`` (coloured by ``true_delta`` on the same scale as
        the mean, if given) and ``f"{entity}/legend"`` (the colour ranges).

        Parameters
        ----------
        grid:
            ``(G, 2)`` grid points (e.g. a flattened meshgrid of the first two coordinates).
        mean:
            ``(G,)`` posterior mean.
        band:
            ``(G,)`` width of the confidence band (>= 0).
        true_delta:
            ``(G,)`` optional true value of the learned quantity.
        """
        self._check_open()
        entity = _check_entity(entity)
        g = _array(grid, "grid", 2)
        _expect(g, (None, 2), "grid")
        _finite(g, "grid")
        G = g.shape[0]
        m = _array(mean, "mean", 1)
        _expect(m, (G,), "mean")
        b = _array(band, "band", 1)
        _expect(b, (G,), "band")
        if (b[np.isfinite(b)] < 0).any():
            raise DomainError(
                "band: negative widths; pass the width of the band (upper - lower or a multiple of std)"
            )
        # Radius: half the typical grid spacing, in scene units.
        ext = np.ptp(g, axis=0)
        area = float(np.prod(ext[ext > 0])) if (ext > 0).any() else 1.0
        radius = (
            0.5 * np.sqrt(area / max(G, 1)) if (ext > 0).all() else 0.5 * float(ext.max() or 1.0) / max(G, 1)
        )
        vals = [m] if true_delta is None else [m, _array(true_delta, "true_delta", 1)]
        if true_delta is not None:
            _expect(vals[1], (G,), "true_delta")
        both = np.concatenate(vals)
        fin = both[np.isfinite(both)]
        lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 1.0)
        cm, _, _ = _colormap(m, lo, hi)
        self._rec.log(f"{entity}/mean", rr.Points2D(g, colors=cm, radii=radius), static=True)
        cb, blo, bhi = _colormap(b)
        self._rec.log(f"{entity}/band", rr.Points2D(g, colors=cb, radii=radius), static=True)
        lines = [
            f"- **mean**: viridis from {lo:.6g} (dark) to {hi:.6g} (yellow)",
            f"- **band width**: viridis from {blo:.6g} to {bhi:.6g}",
        ]
        if true_delta is not None:
            ct, _, _ = _colormap(vals[1], lo, hi)
            self._rec.log(f"{entity}/true_delta", rr.Points2D(g, colors=ct, radii=radius), static=True)
            lines.append("- **true_delta**: same scale as the mean")
        self._rec.log(
            f"{entity}/legend",
            rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        self._gp_entity = entity
        self._parts.add("gp")
        if true_delta is not None:
            self._parts.add("gp_true")

    # ------------------------------------------------------------------ closed-loop trajectories

    def trajectories(
        self,
        method: str,
        paths: np.ndarray,
        h: np.ndarray,
        u: np.ndarray,
        dt: float,
        *,
        exit_steps: np.ndarray,
        fallback: np.ndarray | None = None,
        ids: np.ndarray | None = None,
    ) -> None:
        """Log closed-loop trajectories of one method (each method at most once per recording).

        Parameters
        ----------
        method:
            Method name, e.g. ``"cbf"``, ``"scbf"``, ``"ddscbf-nn"``, ``"ddscbf-gp"``; picks the colour.
        paths:
            ``(R, T+1, n)`` states, ``n >= 2``; rows ``paths[i, k]`` at time ``k * dt``. The phase
            plane shows the first two coordinates as one static line strip per trajectory under
            ``methods/{method}/phase`` (non-finite rows dropped).
        h:
            ``(R, T+1)`` barrier values h(X_k); series ``methods/{method}/h/{id}`` on the timelines
            ``step`` (k) and ``t`` (k * dt seconds). NaN entries show as gaps.
        u:
            ``(R, T, p)`` (or ``(R, T)`` for p = 1) applied inputs at steps ``0..T-1``; series
            ``methods/{method}/u/{id}`` with one line per input component.
        dt:
            Time step in seconds (> 0).
        exit_steps:
            ``(R,)`` int, the step at which trajectory i left (``-1``: never); logged as WARN
            events on ``methods/{method}/events`` and as static points ``methods/{method}/exits``.
        fallback:
            ``(R, T)`` bool, True where the safety-filter QP fell back; logged as INFO events on
            ``methods/{method}/events``.
        ids:
            ``(R,)`` int labels of the trajectories (e.g. their index in the full Monte Carlo run);
            default ``0..R-1``. The recorder subsamples nothing: pass the subset to show.
        """
        self._check_open()
        method = _check_name(method, "method")
        if method in self._methods:
            raise ConfigError(f"method {method!r} was already recorded in this file; record each method once")
        X = _array(paths, "paths", 3)
        R, T1, n = X.shape
        if n < 2 or T1 < 1:
            raise ShapeError(f"paths: got shape {X.shape}, expected (R, T+1, n) with n >= 2 and T >= 0")
        T = T1 - 1
        H = _array(h, "h", 2)
        _expect(H, (R, T1), "h")
        U = _array(u, "u", (2, 3))
        if U.ndim == 2:
            U = U[:, :, None]
        _expect(U, (R, T, None), "u")
        p = U.shape[2]
        dt = float(dt)
        if not np.isfinite(dt) or dt <= 0:
            raise DomainError(f"dt: got {dt}, expected a finite time step > 0")
        ex = _array(exit_steps, "exit_steps", 1, dtype=np.int64)
        _expect(ex, (R,), "exit_steps")
        if ((ex < -1) | (ex > T)).any():
            raise DomainError(f"exit_steps: entries must be -1 (no exit) or in 0..{T}")
        fb = None
        if fallback is not None:
            fb = _array(fallback, "fallback", 2, dtype=bool)
            _expect(fb, (R, T), "fallback")
        lab = np.arange(R, dtype=np.int64) if ids is None else _array(ids, "ids", 1, dtype=np.int64)
        _expect(lab, (R,), "ids")
        if len(np.unique(lab)) != R:
            raise ConfigError("ids: labels must be distinct")

        color = method_color(method)
        base = f"methods/{method}"
        rec = self._rec
        # Phase plane: one static strip per trajectory.
        strips = [_finite_rows(X[i, :, :2]) for i in range(R)]
        rec.log(
            f"{base}/phase",
            rr.LineStrips2D(
                strips,
                colors=[color],
                radii=rr.components.Radius.ui_points(1.0),
                labels=[f"{method} #{k}" for k in lab],
                show_labels=False,
            ),
            static=True,
        )
        hit = np.flatnonzero(ex >= 0)
        if hit.size:
            rec.log(
                f"{base}/exits",
                rr.Points2D(
                    X[hit, ex[hit], :2],
                    colors=[EXIT_COLOR],
                    radii=rr.components.Radius.ui_points(4.0),
                    labels=[f"{method} #{lab[i]} exit at step {ex[i]}" for i in hit],
                    show_labels=False,
                ),
                static=True,
            )
        # Time series: one send_columns call per entity.
        steps = np.arange(T1, dtype=np.int64)
        idx_h = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("t", duration=steps * dt)]
        idx_u = [rr.TimeColumn("step", sequence=steps[:T]), rr.TimeColumn("t", duration=steps[:T] * dt)]
        unames = [f"u{j}" for j in range(p)]
        ucolors = [_shade(color, j, p) for j in range(p)]
        for i in range(R):
            e_h = f"{base}/h/{lab[i]}"
            rec.log(
                e_h, rr.SeriesLines(colors=[color], names=[f"{method} #{lab[i]}"], widths=[1.5]), static=True
            )
            rec.send_columns(e_h, indexes=idx_h, columns=rr.Scalars.columns(scalars=H[i]))
            if T > 0:
                e_u = f"{base}/u/{lab[i]}"
                rec.log(e_u, rr.SeriesLines(colors=ucolors, names=unames, widths=[1.0] * p), static=True)
                rec.send_columns(e_u, indexes=idx_u, columns=rr.Scalars.columns(scalars=U[i]))
        # Events: exits (WARN) and QP fallbacks (INFO), sorted by step, one send_columns call.
        ev_step: list[np.ndarray] = [ex[hit]]
        ev_text = [f"{method} #{lab[i]}: exit at step {ex[i]} (t = {ex[i] * dt:.6g} s)" for i in hit]
        ev_level = ["WARN"] * hit.size
        ev_kind = [np.zeros(hit.size, dtype=np.int64)]
        ev_traj = [hit]
        if fb is not None:
            fi, fk = np.nonzero(fb)
            ev_step.append(fk)
            ev_text += [
                f"{method} #{lab[i]}: QP fallback at step {k} (t = {k * dt:.6g} s)"
                for i, k in zip(fi, fk, strict=True)
            ]
            ev_level += ["INFO"] * fi.size
            ev_kind.append(np.ones(fi.size, dtype=np.int64))
            ev_traj.append(fi)
        st = np.concatenate(ev_step).astype(np.int64)
        if st.size:
            order = np.lexsort((np.concatenate(ev_traj), np.concatenate(ev_kind), st))
            st = st[order]
            rec.send_columns(
                f"{base}/events",
                indexes=[rr.TimeColumn("step", sequence=st), rr.TimeColumn("t", duration=st * dt)],
                columns=rr.TextLog.columns(
                    text=[ev_text[j] for j in order], level=[ev_level[j] for j in order]
                ),
            )
            self._text_entities.append(f"{base}/events")
        self._methods.append(method)

    # ------------------------------------------------------------------ curves and text

    def curve(
        self,
        name: str,
        xs: np.ndarray,
        ys: np.ndarray,
        *,
        bound: np.ndarray | None = None,
        entity_prefix: str = "verification",
    ) -> None:
        """Log a verification curve ``ys(xs)`` (optionally with a bound) on the sequence timeline ``index``.

        Writes ``f"{entity_prefix}/{name}/x"`` (the x values), ``.../value`` (``ys``) and
        ``.../bound`` (``bound``), each with one row per point ``j = 0..K-1`` at ``index = j``.

        Parameters
        ----------
        xs, ys:
            ``(K,)`` abscissae and values.
        bound:
            ``(K,)`` optional theoretical bound at the same abscissae.
        """
        self._check_open()
        name = _check_name(name, "curve name")
        prefix = _check_entity(entity_prefix)
        x = _array(xs, "xs", 1)
        K = x.shape[0]
        y = _array(ys, "ys", 1)
        _expect(y, (K,), "ys")
        series = [("x", x, (127, 127, 127)), ("value", y, (31, 119, 180))]
        if bound is not None:
            bd = _array(bound, "bound", 1)
            _expect(bd, (K,), "bound")
            series.append(("bound", bd, (214, 39, 40)))
        idx = [rr.TimeColumn("index", sequence=np.arange(K, dtype=np.int64))]
        for part, vals, col in series:
            e = f"{prefix}/{name}/{part}"
            self._rec.log(e, rr.SeriesLines(colors=[col], names=[f"{name} {part}"]), static=True)
            self._rec.send_columns(e, indexes=idx, columns=rr.Scalars.columns(scalars=vals))
        self._curves.append(f"{prefix}/{name}")

    def text(
        self,
        message: str,
        *,
        level: str = "INFO",
        entity: str = "log",
        step: int | None = None,
        t: float | None = None,
    ) -> None:
        """Log a text message.

        With ``step`` and/or ``t`` the message sits at that point of the ``step`` / ``t`` timelines;
        with neither it gets the next number on the sequence timeline ``message`` (so that every
        message stays visible in a text-log view).

        ``level`` is one of TRACE, DEBUG, INFO, WARN, ERROR, CRITICAL (any case).
        """
        self._check_open()
        entity = _check_entity(entity)
        lv = str(level).upper()
        if lv == "WARNING":
            lv = "WARN"
        if lv not in _LEVELS:
            raise ConfigError(f"level {level!r}: expected one of {', '.join(_LEVELS)}")
        indexes = []
        if step is not None:
            indexes.append(rr.TimeColumn("step", sequence=[int(step)]))
        if t is not None:
            indexes.append(rr.TimeColumn("t", duration=[float(t)]))
        if not indexes:
            indexes.append(rr.TimeColumn("message", sequence=[self._text_count]))
            self._text_count += 1
        self._rec.send_columns(
            entity, indexes=indexes, columns=rr.TextLog.columns(text=[str(message)], level=[lv])
        )
        if entity not in self._text_entities:
            self._text_entities.append(entity)

    # ------------------------------------------------------------------ viewer layout

    def _make_blueprint(self) -> rrb.Blueprint:
        return make_blueprint(self)
