"""The replay's recording process (:mod:`linebackend.replay_worker`).

Checked against the replay's own process: the mirror builder holds, after every frame, the
same tracks (observations, states, track states), frames, guesses, anchors and estimate as the
builder it mirrors (read off that builder, not off the deltas); a recording made with the
recording process holds the same rows as one made in the replay's process alone (read back
with ``rerun.chunk.RrdReader``); a failing recording process raises in the replay's process
and leaves the target untouched (a failing replay: ``tests/test_visualization.py``).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from linebackend import visualization as viz
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.errors import LineBackendError
from linebackend.factors.keys import line_u_key, pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamRunner
from linebackend.replay_worker import BuilderMirror, RecordingProcess, _Setup, apply_delta

rerun_chunk = pytest.importorskip("rerun.chunk")

#: Rerun stores positions as float32; the rebuilt W (cos, sin) is renormalised (~1e-16)
F32_RTOL = 1e-6


@pytest.fixture(scope="module")
def gated_log():
    # Enough frames and wrong associations that the gates remove and readmit observations
    # and demote a landmark (checked below: the mirror must follow every kind of change).
    return simulate("room", frames=40, seed=7, config=ObservationConfig(outlier_rate=0.15))


def _rows(path: Path) -> dict[tuple[str, str], list]:
    """``{(entity, component): [(frame, iteration, value), ...]}`` of the data rows."""
    out: dict[tuple[str, str], list] = defaultdict(list)
    reader = rerun_chunk.RrdReader(path)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = {t: batch.column(t).to_pylist() for t in ("frame", "iteration") if t in names}
        for name in names:
            meta = batch.schema.field(name).metadata or {}
            if meta.get(b"rerun:kind") != b"data":
                continue
            for row, value in enumerate(batch.column(name).to_pylist()):
                stamp = tuple(times[t][row] if t in times else None for t in ("frame", "iteration"))
                out[(chunk.entity_path, name)].append((stamp, value))
    return out


def _time(row) -> tuple[int, int]:
    """Sort key of a row: its frame and iteration (−1: static), file order kept within."""
    return tuple(-1 if t is None else t for t in row[0])


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (np.isnan(a) and np.isnan(b)) or abs(a - b) <= F32_RTOL * max(
            1.0, abs(a), abs(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def test_mirror_follows_the_builder_at_every_frame(gated_log):
    builder = GraphBuilder(gated_log.header)
    runner = IsamRunner(builder)
    mirror = BuilderMirror(builder)
    copy = GraphBuilder(gated_log.header)
    kinds = set()
    for index, frame in enumerate(gated_log.frames):
        stats = runner.step(frame)
        values = apply_delta(copy, mirror.delta(index, runner.estimate, runner.outliers_removed,
                                                stats.update_seconds))
        assert copy.frames == builder.frames
        for f in builder.frames:
            assert np.array_equal(copy.initial_poses[f].matrix(),
                                  builder.initial_poses[f].matrix())
            assert values.exists(pose_key(f)) == runner.estimate.exists(pose_key(f))
            if values.exists(pose_key(f)):
                assert np.array_equal(values.atPose3(pose_key(f)).matrix(),
                                      runner.estimate.atPose3(pose_key(f)).matrix())
        assert list(copy.tracks) == list(builder.tracks)
        for line_id, track in builder.tracks.items():
            other = copy.tracks[line_id]
            assert other.frames == track.frames and other.rows == track.rows
            assert other.states == track.states, (frame.frame, line_id)
            assert other.state is track.state
            assert other.excluded == track.excluded
            assert all(np.array_equal(a, b) for a, b in
                       zip(other.segments_px, track.segments_px, strict=True))
            kinds.update(track.states)
        assert copy.landmarks() == builder.landmarks()
        for line_id in builder.landmarks():
            assert values.exists(line_u_key(line_id))
            assert np.array_equal(copy.anchor_of(line_id), builder.anchor_of(line_id))
            d, m = builder.line_from_values(line_id, runner.estimate)
            d2, m2 = copy.line_from_values(line_id, values)
            np.testing.assert_allclose(d2, d, rtol=0, atol=1e-14)
            np.testing.assert_allclose(m2, m, rtol=0, atol=1e-12)
    names = {state.name for state in kinds}
    assert {"ACTIVE", "PENDING", "REMOVED"} <= names, names
    assert builder.tracks.demotions > 0 or "REJECTED" in names


def test_parallel_recording_equals_the_serial_one(gated_log, tmp_path):
    paths = {}
    results = {}
    for parallel in (False, True):
        path = paths[parallel] = tmp_path / f"replay_{parallel}.rrd"
        with viz.RerunRecorder(path, blueprint=viz.default_blueprint(True)) as recorder:
            results[parallel] = viz.replay_isam(
                gated_log.header, gated_log.frames, recorder, gated_log.groundtruth,
                viz.LineColouring.ERROR, parallel=parallel)
        assert recorder.path == path
    assert results[True].tracker is None and results[False].tracker is not None
    assert results[True].frames_logged == results[False].frames_logged
    serial, parallel = _rows(paths[False]), _rows(paths[True])
    assert serial.keys() == parallel.keys()
    assert len(serial) > 20
    for key, rows in serial.items():
        if key[0].startswith("/__properties"):
            continue  # the recording's start time
        rows, other = sorted(rows, key=_time), sorted(parallel[key], key=_time)
        assert [s for s, _ in rows] == [s for s, _ in other], key
        for (stamp, a), (_, b) in zip(rows, other, strict=True):
            if key[0] != "/plots/update_ms":  # a timing: the same frames, not the same value
                assert _same(a, b), (key, stamp)
    leftovers = sorted(p.name for p in tmp_path.iterdir())
    assert leftovers == ["replay_False.rrd", "replay_True.rrd"]


def test_a_failing_recording_process_raises_and_leaves_no_file(gated_log, tmp_path):
    missing = tmp_path / "no_such_directory" / "out.rrd"
    setup = _Setup(dict(rrd_path=str(missing), blueprint=None, recording_id="test"),
                   gated_log.header, list(gated_log.frames[:2]), GraphBuilder(
                       gated_log.header).config, None, viz.LineColouring.UNCERTAINTY,
                   viz.Thresholds.visible())
    process = RecordingProcess(setup)
    with pytest.raises(LineBackendError, match="does not exist"):
        process.finish("anything")
    assert not missing.parent.exists()


def test_a_spawned_or_used_recorder_is_not_handed_over(tmp_path):
    recorder = viz.RerunRecorder(tmp_path / "a.rrd")
    assert recorder.can_hand_over()
    recorder.set_frame(0)
    assert not recorder.can_hand_over()
    with pytest.raises(LineBackendError):
        recorder.hand_over()
    recorder.abort()
