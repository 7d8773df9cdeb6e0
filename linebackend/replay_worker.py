"""The replay's recording process: snapshots and Rerun logging beside the iSAM2 steps.

``linebackend replay --rrd`` logs the map after every frame's iSAM2 update
(:func:`linebackend.visualization.replay_isam`). Making that map (extents, uncertainties,
residuals: :class:`~linebackend.visualization.IncrementalMap`) and logging it cost about as
much as the update itself, and gtsam holds the GIL, so a thread would not help; here a second
process does it while the replay's process runs the next update:

- after each frame the replay's process sends a :class:`FrameDelta` (:class:`BuilderMirror`):
  the poses and lines of the estimate as arrays (poses T_world_camera as ``(k, 12)`` rows
  ``[R row-major, t]``, as ``gtsam.utilities.extractPose3``; lines as their values U (3 × 3)
  and W = (cos, sin)), the frames added, and the tracks whose observations or states changed
  (:meth:`linebackend.tracks.TrackBook.take_changed`) with their new observations, every
  observation's state and their anchor;
- the recording process applies it to its own :class:`~linebackend.graph.GraphBuilder` (a
  mirror: the same tracks, frames, guesses and anchors, no factors), rebuilds the estimate as
  ``gtsam.Values`` and logs the frame with the same code
  (:class:`~linebackend.visualization.FrameLogger`): the recording is the one the replay's
  process would have logged (``tests/test_replay_worker.py`` compares them row by row);
- after the last frame the replay's process runs ``finish()`` and makes the exact final map
  (:func:`~linebackend.visualization.final_state`); the recording process logs it and moves
  the recording into place (atomically, as :class:`~linebackend.visualization.RerunRecorder`).

The queue between them holds at most :data:`QUEUE_FRAMES` frames (the replay's process waits
when the recording process is that far behind). An error in either process aborts both: the
recording's target is left untouched and the error is raised in the replay's process, the
recording process's with its traceback.
"""

from __future__ import annotations

import multiprocessing
import queue as queue_module
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from linebackend.errors import LineBackendError
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import GraphBuilder, GraphConfig
from linebackend.tracks import ObservationState, TrackState
from linebackend.types import Frame, GroundTruth, SegmentLogHeader

#: Frames the queue to the recording process holds before the replay's process waits.
QUEUE_FRAMES = 32
#: Seconds between checks that the other process is still alive while waiting on it.
POLL_S = 1.0

_OBSERVATION_STATES = list(ObservationState)
_STATE_CODE = {state: code for code, state in enumerate(_OBSERVATION_STATES)}
_ABORT = "abort"


@dataclass(frozen=True, eq=False)
class TrackDelta:
    """One changed track: observations from ``start`` on, every state, track state, anchor."""

    line_id: int
    start: int
    frames: np.ndarray
    rows: np.ndarray
    segments_px: np.ndarray
    state_codes: np.ndarray
    state: TrackState
    anchor: np.ndarray | None


@dataclass(frozen=True, eq=False)
class FrameDelta:
    """What the recording process needs after one frame's update (module docstring)."""

    index: int
    new_frames: list[tuple[int, float, np.ndarray]]
    pose_frames: np.ndarray
    pose_rows: np.ndarray
    line_ids: np.ndarray
    line_u: np.ndarray
    line_w: np.ndarray
    tracks: list[TrackDelta]
    outliers_removed: int
    update_seconds: float


class BuilderMirror:
    """The replay's side: :class:`FrameDelta` of the builder and estimate after each frame."""

    def __init__(self, builder: GraphBuilder) -> None:
        self.builder = builder
        self._frames_sent = 0
        self._observations_sent: dict[int, int] = {}
        self._pose_frames = np.zeros(0, dtype=np.int64)
        builder.tracks.take_changed()

    def delta(self, index: int, values: gtsam.Values, outliers_removed: int,
              update_seconds: float) -> FrameDelta:
        """The delta after frame ``index`` (into the replayed frames) at estimate ``values``."""
        builder = self.builder
        new_frames = [(f, builder.stamps[f], builder.initial_poses[f].matrix())
                      for f in builder.frames[self._frames_sent:]]
        self._frames_sent = len(builder.frames)
        poses = gtsam.utilities.extractPose3(values)
        if len(poses) != len(self._pose_frames):
            self._pose_frames = np.array(
                sorted(f for f in builder.frames if values.exists(pose_key(f))), dtype=np.int64)
            if len(poses) != len(self._pose_frames):
                raise LineBackendError("the estimate holds poses of unknown frames")
        tracks = []
        for line_id in builder.tracks.take_changed():
            track = builder.tracks[line_id]
            start = self._observations_sent.get(line_id, 0)
            n = len(track)
            tracks.append(TrackDelta(
                line_id, start, np.array(track.frames[start:n], dtype=np.int64),
                np.array(track.rows[start:n], dtype=np.int64),
                np.array(track.segments_px[start:n], dtype=float).reshape(-1, 4),
                np.fromiter((_STATE_CODE[s] for s in track.states), dtype=np.int8, count=n),
                track.state, builder.anchors.get(line_id)))
            self._observations_sent[line_id] = n
        ids, us, ws = [], [], []
        for line_id in builder.landmarks():
            u_key, w_key = line_u_key(line_id), line_w_key(line_id)
            if values.exists(u_key) and values.exists(w_key):
                ids.append(line_id)
                us.append(values.atRot3(u_key).matrix())
                w = values.atRot2(w_key)
                ws.append((w.c(), w.s()))
        return FrameDelta(
            index, new_frames, self._pose_frames, poses, np.array(ids, dtype=np.int64),
            np.array(us, dtype=float).reshape(-1, 3, 3), np.array(ws, dtype=float).reshape(-1, 2),
            tracks, int(outliers_removed), float(update_seconds))


def apply_delta(builder: GraphBuilder, delta: FrameDelta) -> gtsam.Values:
    """The recording's side: bring the mirror ``builder`` up to ``delta``; returns the estimate."""
    for f, stamp, pose in delta.new_frames:
        builder._frame_row[f] = len(builder.frames)
        builder.frames.append(f)
        builder.stamps[f] = stamp
        builder.initial_poses[f] = gtsam.Pose3(pose)
    book = builder.tracks
    for change in delta.tracks:
        for frame, row, segment in zip(change.frames.tolist(), change.rows.tolist(),
                                       change.segments_px, strict=True):
            book.observe(change.line_id, frame, row, segment)
        track = book[change.line_id]
        if len(track) != change.start + len(change.frames):
            raise LineBackendError(f"track {change.line_id}: the mirror is out of step")
        book.mirror_states(track, [_OBSERVATION_STATES[c] for c in change.state_codes.tolist()],
                           change.state)
        if change.anchor is not None:
            builder.anchors[change.line_id] = np.asarray(change.anchor, dtype=float)
    book.take_changed()
    values = gtsam.Values()
    for f, row in zip(delta.pose_frames.tolist(), delta.pose_rows, strict=True):
        values.insert(pose_key(f), gtsam.Pose3(gtsam.Rot3(row[:9].reshape(3, 3)), row[9:]))
    for line_id, u, w in zip(delta.line_ids.tolist(), delta.line_u, delta.line_w, strict=True):
        values.insert(line_u_key(line_id), gtsam.Rot3(u))
        values.insert(line_w_key(line_id), gtsam.Rot2.fromCosSin(float(w[0]), float(w[1])))
    return values


@dataclass(frozen=True, eq=False)
class _Setup:
    recorder: dict
    header: SegmentLogHeader
    frames: Sequence[Frame]
    graph_config: GraphConfig
    groundtruth: GroundTruth | None
    colouring: object
    thresholds: object


def _record(setup: _Setup, inbox, outbox) -> None:
    """The recording process: log every :class:`FrameDelta`, then the final state."""
    from linebackend import visualization as viz

    recorder = None
    try:
        recorder = viz.RerunRecorder(setup.recorder["rrd_path"],
                                     blueprint=setup.recorder["blueprint"],
                                     recording_id=setup.recorder["recording_id"])
        builder = GraphBuilder(setup.header, setup.graph_config)
        tracker = viz.IncrementalMap(builder, setup.thresholds)
        logger = viz.FrameLogger(recorder, builder, tracker, setup.colouring, setup.groundtruth,
                                 setup.thresholds)
        recorder.log_setup(setup.header, setup.groundtruth)
        parent = multiprocessing.parent_process()
        while True:
            try:
                item = inbox.get(timeout=POLL_S)
            except queue_module.Empty:
                if parent is not None and not parent.is_alive():
                    recorder.abort()
                    return
                continue
            if isinstance(item, FrameDelta):
                values = apply_delta(builder, item)
                logger.log_frame(setup.frames[item.index], values, item.outliers_removed,
                                 item.update_seconds)
            elif isinstance(item, viz.FinalState):
                viz.log_final_state(recorder, item, setup.colouring, setup.groundtruth)
                recorder.close()
                outbox.put(("done", dict(recomputed=tracker.recomputed,
                                         reestimated=tracker.reestimated,
                                         messages=recorder.messages)))
                return
            else:
                recorder.abort()
                outbox.put(("aborted", {}))
                return
    except BaseException:  # noqa: BLE001 - reported to the replay's process, which raises
        if recorder is not None:
            recorder.abort()
        outbox.put(("error", traceback.format_exc()))


class RecordingProcess:
    """The replay's handle on the recording process (module docstring)."""

    def __init__(self, setup: _Setup) -> None:
        context = multiprocessing.get_context("spawn")
        self._inbox = context.Queue(maxsize=QUEUE_FRAMES)
        self._outbox = context.Queue()
        self._process = context.Process(target=_record, args=(setup, self._inbox, self._outbox),
                                        daemon=True, name="linebackend-recording")
        self._process.start()
        self._closed = False

    def _failure(self) -> LineBackendError:
        try:
            kind, detail = self._outbox.get(timeout=POLL_S)
        except queue_module.Empty:
            kind, detail = "error", f"exit code {self._process.exitcode}"
        self._closed = True
        return LineBackendError(f"the replay's recording process failed ({kind}):\n{detail}")

    def send(self, item) -> None:
        """Queue ``item``; waits while the queue is full, raises if the process died."""
        while True:
            try:
                self._inbox.put(item, timeout=POLL_S)
                return
            except queue_module.Full:
                if not self._process.is_alive():
                    raise self._failure() from None

    def finish(self, final) -> dict:
        """Send the final state, wait until the recording is in place; returns its counters."""
        self.send(final)
        while True:
            try:
                kind, detail = self._outbox.get(timeout=POLL_S)
                break
            except queue_module.Empty:
                if not self._process.is_alive():
                    raise self._failure() from None
        self._process.join()
        self._closed = True
        if kind != "done":
            raise LineBackendError(f"the replay's recording process failed ({kind}):\n{detail}")
        return detail

    def abort(self) -> None:
        """Stop the recording process; its temporary file is removed, the target untouched."""
        if self._closed:
            return
        self._closed = True
        try:
            self._inbox.put(_ABORT, timeout=POLL_S)
            self._outbox.get(timeout=30.0)
        except (queue_module.Full, queue_module.Empty):
            pass
        self._process.join(timeout=30.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join()


def replay_in_parallel(header: SegmentLogHeader, frames: Sequence[Frame], recorder,
                       groundtruth: GroundTruth | None, colouring, graph_config: GraphConfig,
                       builder: GraphBuilder, runner, on_step: Callable | None, thresholds):
    """:func:`~linebackend.visualization.replay_isam` with the logging in a recording process.

    ``recorder`` (a file recording, nothing logged yet) is handed over to that process.
    Returns the same :class:`~linebackend.visualization.ReplayResult` (its ``tracker`` is
    ``None``: the incremental map lives in the recording process).
    """
    from linebackend import visualization as viz

    setup = _Setup(recorder.hand_over(), header, list(frames), graph_config, groundtruth,
                   colouring, thresholds)
    process = RecordingProcess(setup)
    try:
        mirror = BuilderMirror(builder)
        logged = []
        for index, frame in enumerate(frames):
            stats = runner.step(frame)
            process.send(mirror.delta(index, runner.estimate, runner.outliers_removed,
                                      stats.update_seconds))
            logged.append(int(frame.frame))
            if on_step is not None:
                on_step(int(frame.frame), runner)
        final = viz.final_state(builder, runner, frames)
        detail = process.finish(final)
    except BaseException:
        process.abort()
        raise
    recorder.messages.extend(detail.get("messages", []))
    logged.append(final.frame)
    return viz.ReplayResult(builder, final.snapshot, runner=runner, values=runner.estimate,
                            frames_logged=logged)
