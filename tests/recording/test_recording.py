"""Tests of ddscbf_gp.recording: write a recording, read it back with rerun's own reader, verify it."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from ddscbf_gp.errors import ConfigError, DomainError, ShapeError
from ddscbf_gp.recording import (
    METHOD_COLORS,
    Recorder,
    content_digest,
    method_color,
    read_entities,
    verify_file,
)

R, T, N_STATE, P_IN, DT = 3, 50, 3, 2, 0.02
METHODS = ("cbf", "ddscbf-gp")


def _inputs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    th = np.linspace(0.0, 2.0 * np.pi, 64)
    out: dict = {
        "boundary": [np.c_[np.cos(th), 0.5 * np.sin(th)]],
        "box": (np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 1.0])),
        "train_x": rng.normal(size=(40, N_STATE)),
        "train_v": rng.normal(size=40),
    }
    g = np.linspace(-1.0, 1.0, 12)
    out["grid"] = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    out["mean"] = np.sin(out["grid"][:, 0])
    out["band"] = 0.1 + np.abs(out["grid"][:, 1])
    out["true"] = 1.05 * out["mean"]
    for m in METHODS:
        paths = np.cumsum(rng.normal(scale=0.05, size=(R, T + 1, N_STATE)), axis=1)
        h = 1.0 - paths[..., 0] ** 2 - 4.0 * paths[..., 1] ** 2
        u = rng.normal(size=(R, T, P_IN))
        exits = np.array([-1, 17, T])
        fb = rng.random((R, T)) < 0.05
        out[m] = (paths, h, u, exits, fb)
    out["xs"] = np.linspace(0.0, 1.0, 11)
    out["ys"] = out["xs"] ** 2
    out["bound"] = out["xs"]
    return out


def _write(path: Path, d: dict, recording_id: str = "test-seed-0") -> Path:
    with Recorder(path, recording_id=recording_id) as rec:
        rec.safe_set(d["boundary"], domain_box=d["box"])
        rec.training_points(d["train_x"], d["train_v"])
        for m in METHODS:
            paths, h, u, exits, fb = d[m]
            rec.trajectories(m, paths, h, u, DT, exit_steps=exits, fallback=fb)
        rec.gp_field(d["grid"], d["mean"], d["band"], true_delta=d["true"])
        rec.curve("calibration", d["xs"], d["ys"], bound=d["bound"])
        rec.text("training finished", level="INFO")
    return path


@pytest.fixture(scope="module")
def data() -> dict:
    return _inputs(0)


@pytest.fixture(scope="module")
def rrd(tmp_path_factory, data) -> Path:
    return _write(tmp_path_factory.mktemp("rec") / "sub" / "run.rrd", data)


def _rows(path: Path, entity: str, *, static: bool = False):
    """All rows of one entity as a list of dicts (RowId dropped), in logging order."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (store,) = reader.recordings()
    rows = []
    for c in reader.stream(store=store).to_chunks():
        if c.entity_path != entity or bool(c.is_static) != static:
            continue
        for r in c.to_record_batch().to_pylist():
            rows.append(r)
    rows.sort(key=lambda r: r["rerun.controls.RowId"])
    for r in rows:
        del r["rerun.controls.RowId"]
    return rows


def test_entities_and_row_counts(rrd, data):
    ents = read_entities(rrd)
    for m in METHODS:
        _, _, _, exits, fb = data[m]
        for i in range(R):
            assert ents[f"/methods/{m}/h/{i}"] == T + 1
            assert ents[f"/methods/{m}/u/{i}"] == T
        assert ents[f"/methods/{m}/phase"] == 1
        assert ents[f"/methods/{m}/exits"] == 1
        assert ents[f"/methods/{m}/events"] == int((exits >= 0).sum() + fb.sum())
    assert ents["/world/safe_set"] == 1
    assert ents["/world/safe_set/domain"] == 1
    assert ents["/world/training_points"] == 1
    for part in ("mean", "band", "true_delta", "legend"):
        assert ents[f"/learning/gp/{part}"] == 1
    for part in ("x", "value", "bound"):
        assert ents[f"/verification/calibration/{part}"] == len(data["xs"])
    assert ents["/log"] == 1
    # ... and nothing else but the recording properties: 1 + methods * (h, u, phase, exits, events)
    # + world (safe set, domain, training points, legend) + gp (4) + curve (3) + log.
    assert len(ents) == 1 + len(METHODS) * (2 * R + 3) + 4 + 4 + 3 + 1


def test_h_series_values_and_timelines(rrd, data):
    paths, h, u, _, _ = data["cbf"]
    rows = _rows(rrd, "/methods/cbf/h/1")
    assert len(rows) == T + 1
    steps = np.array([r["step"] for r in rows])
    np.testing.assert_array_equal(steps, np.arange(T + 1))
    t = np.array([r["t"].total_seconds() for r in rows])
    np.testing.assert_allclose(t, np.arange(T + 1) * DT, atol=1e-9)
    vals = np.array([r["Scalars:scalars"][0] for r in rows])
    np.testing.assert_array_equal(vals, h[1])
    # The series styling is a static row on the same entity.
    (style,) = _rows(rrd, "/methods/cbf/h/1", static=True)
    assert style["SeriesLines:names"] == ["cbf #1"]

    urows = _rows(rrd, "/methods/cbf/u/2")
    assert [r["step"] for r in urows] == list(range(T))
    np.testing.assert_array_equal(np.array([r["Scalars:scalars"] for r in urows]), u[2])


def test_phase_strips_and_events(rrd, data):
    paths, _, _, exits, fb = data["ddscbf-gp"]
    (phase,) = _rows(rrd, "/methods/ddscbf-gp/phase", static=True)
    strips = phase["LineStrips2D:strips"]
    assert len(strips) == R and all(len(s) == T + 1 for s in strips)
    np.testing.assert_allclose(np.array(strips[0]), paths[0, :, :2], rtol=1e-6, atol=1e-7)  # float32

    ev = _rows(rrd, "/methods/ddscbf-gp/events")
    warn = [r for r in ev if r["TextLog:level"] == ["WARN"]]
    info = [r for r in ev if r["TextLog:level"] == ["INFO"]]
    assert len(warn) == int((exits >= 0).sum()) and len(info) == int(fb.sum())
    assert sorted(r["step"] for r in warn) == sorted(int(k) for k in exits if k >= 0)
    assert all("exit" in r["TextLog:text"][0] for r in warn)
    assert all("fallback" in r["TextLog:text"][0] for r in info)
    assert [r["step"] for r in ev] == sorted(r["step"] for r in ev)

    (log,) = _rows(rrd, "/log")
    assert log["TextLog:text"] == ["training finished"] and log["TextLog:level"] == ["INFO"]
    assert log["message"] == 0  # messages without a step/t get a running number


def test_no_wall_clock_timeline_and_ids(rrd):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    (store,) = reader.recordings()
    assert store.application_id == "ddscbf-gp" and store.recording_id == "test-seed-0"
    timelines = set()
    for c in reader.stream(store=store).to_chunks():
        timelines |= set(c.timeline_names)
    assert timelines == {"step", "t", "index", "message"}  # no log_time / log_tick
    assert len(reader.blueprints()) == 1  # the default viewer layout
    (props,) = _rows(rrd, "/__properties", static=True)
    assert "RecordingInfo:start_time" not in props  # no wall-clock start time


def test_verify_file(rrd, tmp_path):
    assert verify_file(rrd)
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    assert not verify_file(broken)
    assert not verify_file(tmp_path / "missing.rrd")


def test_determinism(tmp_path, data):
    a = _write(tmp_path / "a.rrd", data)
    b = _write(tmp_path / "b.rrd", _inputs(0))
    # rerun 0.41 gives every row/chunk (and the store-info message) a fresh time-based id and writes
    # the footer manifest in hash-map order, so the bytes differ; the contents must not.
    assert content_digest(a) == content_digest(b)
    c = _write(tmp_path / "c.rrd", _inputs(1))
    assert content_digest(c) != content_digest(a)
    d = _write(tmp_path / "d.rrd", data, recording_id="test-seed-1")
    assert content_digest(d) != content_digest(a)


def test_atomic_write_and_abort(tmp_path, data):
    path = tmp_path / "out" / "run.rrd"
    rec = Recorder(path, recording_id="atomic")
    rec.safe_set(data["boundary"])
    assert not path.exists()  # data goes to a temporary file until close()
    assert len(list(path.parent.iterdir())) == 1
    assert rec.close() == path
    assert rec.close() == path  # idempotent
    assert path.exists() and list(path.parent.iterdir()) == [path]
    with pytest.raises(ConfigError):
        rec.text("after close")

    old = path.read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with Recorder(path, recording_id="interrupted") as rec2:
            rec2.safe_set(data["boundary"])
            raise RuntimeError("boom")
    assert rec2.closed
    assert path.read_bytes() == old  # the previous complete file is untouched
    assert list(path.parent.iterdir()) == [path]  # and the temporary file is gone


def test_unclosed_recorder_cleans_up(tmp_path, data):
    import gc

    path = tmp_path / "gc.rrd"
    rec = Recorder(path, recording_id="gc")
    rec.safe_set(data["boundary"])
    del rec
    gc.collect()
    assert list(tmp_path.iterdir()) == []


def test_validation(tmp_path, data):
    paths, h, u, exits, fb = data["cbf"]
    with Recorder(tmp_path / "v.rrd", recording_id="v", blueprint=False) as rec:
        with pytest.raises(ShapeError):
            rec.trajectories("cbf", paths, h[:, :-1], u, DT, exit_steps=exits)
        with pytest.raises(ShapeError):
            rec.trajectories("cbf", paths, h, u[:, :-1], DT, exit_steps=exits)
        with pytest.raises(ShapeError):
            rec.trajectories("cbf", paths, h, u, DT, exit_steps=exits, fallback=fb[:, :-1])
        with pytest.raises(DomainError):
            rec.trajectories("cbf", paths, h, u, DT, exit_steps=np.array([-1, 0, T + 1]))
        with pytest.raises(DomainError):
            rec.trajectories("cbf", paths, h, u, 0.0, exit_steps=exits)
        with pytest.raises(ConfigError):
            rec.trajectories("my method", paths, h, u, DT, exit_steps=exits)
        rec.trajectories("cbf", paths, h, u[..., 0], DT, exit_steps=exits, ids=np.array([10, 20, 30]))
        with pytest.raises(ConfigError):
            rec.trajectories("cbf", paths, h, u, DT, exit_steps=exits)
        with pytest.raises(ShapeError):
            rec.gp_field(data["grid"], data["mean"][:-1], data["band"])
        with pytest.raises(DomainError):
            rec.gp_field(data["grid"], data["mean"], -data["band"])
        with pytest.raises(ShapeError):
            rec.curve("c", data["xs"], data["ys"][:-1])
        with pytest.raises(ConfigError):
            rec.text("x", level="LOUD")
        rec.text("at a step", level="warning", step=3, t=3 * DT)
    ents = read_entities(tmp_path / "v.rrd")
    assert ents["/methods/cbf/h/20"] == T + 1 and ents["/methods/cbf/u/30"] == T
    assert "/methods/cbf/h/0" not in ents


def test_palette():
    assert set(METHOD_COLORS) == {"cbf", "scbf", "ddscbf-nn", "ddscbf-gp"}
    assert len(set(METHOD_COLORS.values())) == 4
    assert method_color("something-else") not in METHOD_COLORS.values()


def test_only_recording_imports_rerun():
    pkg = Path(__file__).resolve().parents[2] / "ddscbf_gp"
    pat = re.compile(r"^\s*(import rerun|from rerun)\b", re.MULTILINE)
    users = sorted(
        os.path.relpath(p, pkg) for p in pkg.rglob("*.py") if pat.search(p.read_text(encoding="utf-8"))
    )
    assert users and all(u.startswith("recording" + os.sep) for u in users), users
