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

import os
import pickle
import queue as queue_module
import subprocess
import sys
import threading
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

#: Frames the queue to the recording process holds before the replay's process waits: enough
#: for the frames made while the recording process starts (~1.5 s of imports; at 32 the
#: replay's process waited 1.0 s of a 500-frame replay, at 256 0.06 s); each holds 96 bytes
#: per pose: at most 50 MB at 4000 frames.
QUEUE_FRAMES = 128
#: Seconds between checks that the other process is still alive while waiting on it.
POLL_S = 1.0

_OBSERVATION_STATES = list(ObservationState)
# by the members' identities: an Enum's __hash__ is Python code (hash of its name), id() is not;
# the states of every changed track are coded after every frame (1.9 M lookups over a
# 1000-frame replay: 1.1 s with the Enum as key)
_STATE_CODE_BY_ID = {id(state): code for code, state in enumerate(_OBSERVATION_STATES)}
_ABORT = object()  # ends the sender thread (never sent)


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
        """Return the delta after frame ``index`` (into the replayed frames) at ``values``."""
        builder = self.builder
        new_frames = [(f, builder.stamps[f], builder.initial_poses[f].matrix())
                      for f in builder.frames[self._frames_sent:]]
        self._frames_sent = len(builder.frames)
        poses = gtsam.utilities.extractPose3(values)
        if len(poses) != len(self._pose_frames):
            self._pose_frames = np.array(builder.estimate_frames(values, len(poses)),
                                         dtype=np.int64)
        tracks = []
        codes = _STATE_CODE_BY_ID
        for line_id in builder.tracks.take_changed():
            track = builder.tracks[line_id]
            start = self._observations_sent.get(line_id, 0)
            n = len(track)
            tracks.append(TrackDelta(
                line_id, start, np.array(track.frames[start:n], dtype=np.int64),
                np.array(track.rows[start:n], dtype=np.int64),
                np.array(track.segments_px[start:n], dtype=float).reshape(-1, 4),
                np.array([codes[id(s)] for s in track.states], dtype=np.int8),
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


class EstimateArrays:
    """The estimate of a :class:`FrameDelta`, read as the replay's logging reads ``gtsam.Values``.

    ``exists``, ``atPose3``, ``atRot3`` and ``atRot2`` by key, and the arrays themselves
    (``pose_frames`` / ``pose_rows``, ``line_arrays(ids)``) for the vectorised readers
    (:meth:`IncrementalMap._pose_rows`, :meth:`GraphBuilder.lines_from_values`); made per frame
    without inserting every pose into a ``gtsam.Values`` (170 k inserts over a 500-frame log,
    a quarter of the recording process's time), the objects made only when read.
    """

    def __init__(self, delta: FrameDelta, keys: _Keys) -> None:
        self.pose_frames = delta.pose_frames
        self.pose_rows = delta.pose_rows
        self._line_u, self._line_w = delta.line_u, delta.line_w
        self._pose_row = dict(zip(keys.poses(delta.pose_frames), range(len(delta.pose_frames)),
                                  strict=True))
        self._frame_row = {int(f): k for k, f in enumerate(delta.pose_frames.tolist())}
        self._line_row = {int(j): k for k, j in enumerate(delta.line_ids.tolist())}
        self._u_row = dict(zip(keys.line_u(delta.line_ids), range(len(delta.line_ids)),
                               strict=True))
        self._w_row = dict(zip(keys.line_w(delta.line_ids), range(len(delta.line_ids)),
                               strict=True))

    def exists(self, key: int) -> bool:
        """Whether ``key`` (a pose or line key) is in the estimate."""
        return key in self._pose_row or key in self._u_row or key in self._w_row

    def atPose3(self, key: int) -> gtsam.Pose3:  # noqa: N802 - gtsam.Values' name
        """Return the pose T_world_camera of a pose key."""
        row = self.pose_rows[self._pose_row[key]]
        return gtsam.Pose3(gtsam.Rot3(row[:9].reshape(3, 3)), row[9:])

    def atRot3(self, key: int) -> gtsam.Rot3:  # noqa: N802 - gtsam.Values' name
        """Return the U of a line's U key."""
        return gtsam.Rot3(self._line_u[self._u_row[key]])

    def atRot2(self, key: int) -> gtsam.Rot2:  # noqa: N802 - gtsam.Values' name
        """Return the W of a line's W key."""
        c, s = self._line_w[self._w_row[key]]
        return gtsam.Rot2.fromCosSin(float(c), float(s))

    def pose_matrices(self, frames) -> np.ndarray:
        """``(n, 4, 4)`` matrices T_world_camera of ``frames`` (each must be in the estimate)."""
        rows = self.pose_rows[[self._frame_row[int(f)] for f in frames]]
        out = np.zeros((len(rows), 4, 4))
        out[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        out[:, :3, 3] = rows[:, 9:]
        out[:, 3, 3] = 1.0
        return out

    def line_arrays(self, line_ids) -> tuple[np.ndarray, np.ndarray]:
        """``U`` ``(n, 3, 3)`` and ``W = (cos, sin)`` ``(n, 2)`` of landmarks, as sent."""
        rows = np.array([self._line_row[int(j)] for j in line_ids], dtype=np.int64)
        return self._line_u[rows], self._line_w[rows]


class _Keys:
    """gtsam keys of frames and lines, each made once (``gtsam.symbol`` is a Python call)."""

    def __init__(self) -> None:
        self._pose: dict[int, int] = {}
        self._u: dict[int, int] = {}
        self._w: dict[int, int] = {}

    @staticmethod
    def _of(cache: dict[int, int], make, ids: np.ndarray) -> list[int]:
        out = []
        for i in ids.tolist():
            key = cache.get(i)
            if key is None:
                key = cache[i] = make(i)
            out.append(key)
        return out

    def poses(self, frames: np.ndarray) -> list[int]:
        return self._of(self._pose, pose_key, frames)

    def line_u(self, line_ids: np.ndarray) -> list[int]:
        return self._of(self._u, line_u_key, line_ids)

    def line_w(self, line_ids: np.ndarray) -> list[int]:
        return self._of(self._w, line_w_key, line_ids)


def apply_delta(builder: GraphBuilder, delta: FrameDelta,
                keys: _Keys | None = None) -> EstimateArrays:
    """Bring the mirror ``builder`` up to ``delta`` (the recording's side); return the estimate."""
    for f, stamp, world_T_camera_guess in delta.new_frames:
        builder.register_frame(f, stamp, gtsam.Pose3(world_T_camera_guess))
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
    return EstimateArrays(delta, _Keys() if keys is None else keys)


@dataclass(frozen=True, eq=False)
class _Setup:
    recorder: dict
    header: SegmentLogHeader
    frames: Sequence[Frame]
    graph_config: GraphConfig
    groundtruth: GroundTruth | None
    colouring: object
    thresholds: object


def _record(setup: _Setup, receive: Callable[[], object]) -> tuple[str, object]:
    """Run the recording process: log every :class:`FrameDelta`, then the final state.

    ``receive()`` returns the next item (``None``: the replay's process is gone). Returns
    ``("done", counters)``, ``("aborted", {})`` or ``("error", traceback)``.
    """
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
        keys = _Keys()
        while True:
            item = receive()
            if isinstance(item, FrameDelta):
                values = apply_delta(builder, item, keys)
                logger.log_frame(setup.frames[item.index], values, item.outliers_removed,
                                 item.update_seconds)
            elif isinstance(item, viz.FinalState):
                viz.log_final_state(recorder, item, setup.colouring, setup.groundtruth)
                recorder.close()
                return "done", dict(recomputed=tracker.recomputed,
                                    reestimated=tracker.reestimated, messages=recorder.messages)
            else:
                recorder.abort()
                return "aborted", {}
    except BaseException:  # noqa: BLE001 - reported to the replay's process, which raises
        if recorder is not None:
            recorder.abort()
        return "error", traceback.format_exc()


def _child() -> None:
    """Entry of the recording process (``python -c``): items on stdin, the outcome on stdout.

    The process's own prints go to stderr (stdout is the outcome's channel).
    """
    results = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inbox = sys.stdin.buffer

    def receive():
        try:
            return pickle.load(inbox)
        except EOFError:
            return None

    setup = receive()
    outcome = ("error", "no setup received") if not isinstance(setup, _Setup) else _record(
        setup, receive)
    pickle.dump(outcome, results)
    results.flush()


class RecordingProcess:
    """The replay's handle on the recording process (module docstring).

    A ``python`` subprocess (not ``multiprocessing``: its start methods would import the
    caller's main module again in the child, a script without a ``__main__`` guard included);
    items are pickled by :meth:`send` and written to its stdin by a sender thread (so the
    replay's process does not wait on the pipe), at most :data:`QUEUE_FRAMES` of them waiting.
    """

    def __init__(self, setup: _Setup) -> None:
        self._process = subprocess.Popen(
            [sys.executable, "-c", "from linebackend.replay_worker import _child; _child()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._queue: queue_module.Queue = queue_module.Queue(maxsize=QUEUE_FRAMES)
        self._send_error: BaseException | None = None
        self._closed = False
        self._sender = threading.Thread(target=self._send_loop, daemon=True,
                                        name="linebackend-recording-sender")
        self._sender.start()
        self.send(setup)

    def _send_loop(self) -> None:
        pipe = self._process.stdin
        try:
            while True:
                data = self._queue.get()
                if data is _ABORT:
                    break
                pipe.write(data)  # the GIL is released while the bytes go down the pipe
                pipe.flush()
        except BaseException as exc:  # noqa: BLE001 - the pipe broke: the process ended
            self._send_error = exc
        finally:
            try:
                pipe.close()
            except OSError:
                pass

    def _outcome(self) -> tuple[str, object]:
        data = self._process.stdout.read()
        self._process.wait()
        self._closed = True
        try:
            return pickle.loads(data)
        except Exception:  # noqa: BLE001 - no outcome: it died
            return "error", f"exit code {self._process.returncode}"

    def send(self, item) -> None:
        """Queue ``item``; waits while the queue is full, raises if the process ended.

        ``item`` is pickled here, in the caller's thread: the sender thread only writes the
        bytes. Pickled by the sender thread, it took the GIL from the iSAM2 steps in many
        short turns while the pipe was full (1000-frame replay: the steps' wall time 1.7-2.0 s
        above their CPU time, 0.5-0.6 s pickled here; none in ``refine``).
        """
        if item is not _ABORT:
            item = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        while True:
            if self._send_error is not None or self._process.poll() is not None:
                kind, detail = self._outcome()
                raise LineBackendError(
                    f"the replay's recording process failed ({kind}):\n{detail}")
            try:
                self._queue.put(item, timeout=POLL_S)
                return
            except queue_module.Full:
                continue

    def finish(self, final) -> dict:
        """Send the final state, wait until the recording is in place; returns its counters."""
        self.send(final)
        self.send(_ABORT)  # ends the sender: the pipe is closed after the final state
        kind, detail = self._outcome()
        if kind != "done":
            raise LineBackendError(f"the replay's recording process failed ({kind}):\n{detail}")
        return detail

    def abort(self) -> None:
        """Stop the recording process; its temporary file is removed, the target untouched.

        The queued items are dropped and stdin closed: the process sees the end of its input
        (``None``), aborts its recording and exits.
        """
        if self._closed:
            return
        while True:
            try:
                self._queue.get_nowait()
            except queue_module.Empty:
                break
        self._queue.put(_ABORT)
        self._sender.join(timeout=30.0)
        try:
            self._process.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
        self._outcome()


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
