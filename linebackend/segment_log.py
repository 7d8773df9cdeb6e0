"""Reader and writer of segment logs and ground truth, version 1 (see ``docs/segment_log.md``).

Segment log
-----------
JSON Lines, gzip-compressed when the file name ends in ``.gz``. Line 1 is the header::

    {"format": "linebackend.segments", "version": 1,
     "camera": {"model": "pinhole", "width": 752, "height": 480,
                "fx": 458.6, "fy": 457.3, "cx": 367.2, "cy": 248.4},
     "pixel_sigma": 1.0,
     "odometry_sigma": [0.002, 0.002, 0.002, 0.01, 0.01, 0.01]}

``odometry_sigma``, ``pose_sigma``, ``pose_guess`` and ``pose_step_sigma`` are optional; the
sigmas are per-axis standard deviations in GTSAM's Pose3 tangent order, rad ×3 (rotation) then
m ×3 (translation). ``odometry_sigma`` is the noise of one frame-to-frame odometry step;
``pose_sigma`` the noise of an absolute pose guess; ``pose_guess`` (``"dead_reckoning"``, the
default when absent, or ``"independent"``) how the ``pose`` of a frame without odometry relates
to its neighbours; ``pose_step_sigma`` the noise of the relative motion between consecutive
guesses. Every further line is one frame, in strictly increasing ``frame`` order::

    {"frame": 0, "stamp": 0.0, "pose": {"t": [x, y, z], "q": [qx, qy, qz, qw]},
     "odometry": {"t": [...], "q": [...]}, "segments": [[track_id, x1, y1, x2, y2], ...]}

``pose`` is the front end's guess of T_world_camera (optional when ``odometry`` is given, except
on the first frame); ``odometry`` is the measured T_previous_current (absent on the first frame;
if present there it is dropped with a warning). A segment is its track id (an integer ≥ 0, or
−1 = :data:`linebackend.types.UNASSOCIATED_TRACK_ID`) and its endpoints in pixels (origin at the
centre of the top-left pixel). Quaternions are ``[qx, qy, qz, qw]``; they must have unit norm
within :data:`QUATERNION_NORM_TOLERANCE` and are normalised on reading.

Readers accept keys they do not know (unknown header keys are kept in
``SegmentLogHeader.extra``; unknown frame keys are ignored).

Problems are reported as :class:`linebackend.errors.InputError` with ``file:line:`` in front:
unknown format or version, malformed JSON (except on the last line), missing or mistyped fields,
NaN or infinite numbers, non-integer track ids, frames out of order or repeated. A truncated last
line (a recorder that crashed) is a warning and the frames before it are kept. Per-segment
problems (zero length, an endpoint farther than ``max_outside_px`` outside the image) skip that
segment and are counted in :class:`SkipStats`.

Ground truth
------------
One JSON document (gzip when the name ends in ``.gz``)::

    {"format": "linebackend.groundtruth", "version": 1,
     "poses": [{"frame": 0, "t": [...], "q": [...]}, ...],
     "lines": [{"id": 3, "p": [x, y, z], "q": [x, y, z]}, ...]}

``poses`` are the true T_world_camera per frame; ``p`` and ``q`` are the world endpoints of the
true segment of line ``id``. Optional (synthetic logs write it)::

     "source_line_ids": [{"frame": 0, "rows": [3, 3, -1, 7, ...]}, ...]

the label of every segment row of the log *as written* (row ``i`` of ``rows`` is row ``i`` of
that frame's ``segments``, skipped or not): the id of the true line it was generated from, −1
for a false positive. A row whose track id differs from its label is a wrong association. The
reader gives each kept segment its file row (``Frame.rows``) to index these labels.

Writers are atomic (a temporary file in the same directory, then ``os.replace``) and write
floats with ``repr`` precision, so writing and reading gives back the same numbers exactly.
gzip output carries no time stamp or file name, so equal data gives equal bytes.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import os
import warnings
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import IO, Any

import gtsam
import numpy as np

from linebackend.atomic_io import atomic_output
from linebackend.errors import InputError
from linebackend.types import (
    POSE_GUESS_KINDS,
    UNASSOCIATED_TRACK_ID,
    Frame,
    GroundTruth,
    PinholeCamera,
    SegmentLogHeader,
)

SEGMENT_LOG_FORMAT = "linebackend.segments"
GROUNDTRUTH_FORMAT = "linebackend.groundtruth"
SEGMENT_LOG_VERSION = 1
GROUNDTRUTH_VERSION = 1

#: Number of entries of a pose sigma vector (rotation rad ×3, translation m ×3).
POSE_DOF = 6
#: Entries of a segment row: track id, x1, y1, x2, y2.
SEGMENT_ROW_LENGTH = 5
#: Largest accepted deviation of a quaternion's norm from 1.
QUATERNION_NORM_TOLERANCE = 1e-3
#: Segments shorter than this (pixels) count as zero length.
ZERO_LENGTH_PX = 1e-9
#: Default distance (pixels) an endpoint may lie outside the image before the segment is skipped.
DEFAULT_MAX_OUTSIDE_PX = 50.0

_HEADER_KEYS = (
    "format",
    "version",
    "camera",
    "pixel_sigma",
    "odometry_sigma",
    "pose_sigma",
    "pose_guess",
    "pose_step_sigma",
)


class SegmentLogWarning(UserWarning):
    """A recoverable problem in a segment log (e.g. a truncated last line)."""


@dataclass
class SkipStats:
    """Counts of segments the reader skipped, by reason."""

    zero_length: int = 0
    outside_image: int = 0

    @property
    def total(self) -> int:
        """Number of skipped segments over all reasons."""
        return sum(getattr(self, f.name) for f in fields(self))

    def as_dict(self) -> dict[str, int]:
        """Return the counts by reason name (for reports)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ---------------------------------------------------------------------------------------------
# small helpers


def _open_text_read(path: Path) -> IO[str]:
    if path.name.endswith(".gz"):
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def _loads(text: str) -> Any:
    return json.loads(text, parse_constant=_reject_constant)


class _Where:
    """Formats the place of a problem: ``file:line:`` or ``file: key:``."""

    def __init__(self, path: Path, line: int | None = None):
        self.path = path
        self.line = line

    def error(self, message: str) -> InputError:
        if self.line is None:
            return InputError(f"{self.path.name}: {message}")
        return InputError(f"{self.path.name}:{self.line}: {message}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: Any, what: str, where: _Where) -> float:
    if not _is_number(value):
        raise where.error(f"{what} must be a number, got {json.dumps(value)[:40]}")
    number = float(value)
    if not math.isfinite(number):
        raise where.error(f"{what} is not finite ({value})")
    return number


def _integer(value: Any, what: str, where: _Where) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise where.error(f"{what} must be an integer, got {json.dumps(value)[:40]}")
    return value


def _vector(value: Any, length: int, what: str, where: _Where) -> list[float]:
    if not isinstance(value, list) or len(value) != length:
        raise where.error(f"{what} must be a list of {length} numbers")
    return [_finite(v, f"{what}[{i}]", where) for i, v in enumerate(value)]


def _require(obj: dict, key: str, what: str, where: _Where) -> Any:
    if key not in obj:
        raise where.error(f"missing field '{key}' in {what}")
    return obj[key]


def _pose_from_json(value: Any, what: str, where: _Where, t_key: str = "t") -> gtsam.Pose3:
    if not isinstance(value, dict):
        raise where.error(f"{what} must be an object with 't' and 'q'")
    translation = _vector(_require(value, t_key, what, where), 3, f"{what}.{t_key}", where)
    quat_xyzw = _vector(_require(value, "q", what, where), 4, f"{what}.q", where)
    return _pose_from_lists(translation, quat_xyzw, what, where)


def _pose_from_lists(
    translation: list[float], quat_xyzw: list[float], what: str, where: _Where
) -> gtsam.Pose3:
    norm = math.sqrt(sum(q * q for q in quat_xyzw))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise where.error(f"{what}.q is not a unit quaternion (norm {norm:.6g})")
    qx, qy, qz, qw = (q / norm for q in quat_xyzw)
    rotation = gtsam.Rot3.Quaternion(qw, qx, qy, qz)
    return gtsam.Pose3(rotation, np.array(translation, dtype=float))


def _pose_to_lists(pose: gtsam.Pose3) -> tuple[list[float], list[float]]:
    quat = pose.rotation().toQuaternion()
    translation = [float(v) for v in pose.translation()]
    quat_xyzw = [float(quat.x()), float(quat.y()), float(quat.z()), float(quat.w())]
    return translation, quat_xyzw


def _sigma(value: Any, what: str, where: _Where) -> tuple[float, ...] | None:
    if value is None:
        return None
    sigma = _vector(value, POSE_DOF, what, where)
    if any(s < 0 for s in sigma):
        raise where.error(f"{what} must not be negative")
    return tuple(sigma)


# ---------------------------------------------------------------------------------------------
# header


def parse_header(obj: Any, where: _Where) -> SegmentLogHeader:
    """Check and convert the decoded first line of a segment log."""
    if not isinstance(obj, dict):
        raise where.error("the header must be a JSON object")
    fmt = obj.get("format")
    if fmt != SEGMENT_LOG_FORMAT:
        raise where.error(f"unknown format {json.dumps(fmt)} (expected '{SEGMENT_LOG_FORMAT}')")
    version = obj.get("version")
    if version != SEGMENT_LOG_VERSION or isinstance(version, bool):
        raise where.error(
            f"unsupported version {json.dumps(version)} (this reader knows {SEGMENT_LOG_VERSION})"
        )
    camera_obj = _require(obj, "camera", "the header", where)
    if not isinstance(camera_obj, dict):
        raise where.error("camera must be an object")
    model = _require(camera_obj, "model", "camera", where)
    if model != "pinhole":
        raise where.error(f"unknown camera model {json.dumps(model)} (expected 'pinhole')")
    width = _integer(_require(camera_obj, "width", "camera", where), "camera.width", where)
    height = _integer(_require(camera_obj, "height", "camera", where), "camera.height", where)
    if width <= 0 or height <= 0:
        raise where.error(f"camera size must be positive, got {width}×{height}")
    intrinsics = {
        key: _finite(_require(camera_obj, key, "camera", where), f"camera.{key}", where)
        for key in ("fx", "fy", "cx", "cy")
    }
    if intrinsics["fx"] <= 0 or intrinsics["fy"] <= 0:
        raise where.error("camera.fx and camera.fy must be positive")
    camera = PinholeCamera(width=width, height=height, **intrinsics)
    pixel_sigma = _finite(_require(obj, "pixel_sigma", "the header", where), "pixel_sigma", where)
    if pixel_sigma < 0:
        raise where.error("pixel_sigma must not be negative")
    odometry_sigma = _sigma(obj.get("odometry_sigma"), "odometry_sigma", where)
    pose_sigma = _sigma(obj.get("pose_sigma"), "pose_sigma", where)
    pose_guess = obj.get("pose_guess")
    if pose_guess is not None and (
        not isinstance(pose_guess, str) or pose_guess not in POSE_GUESS_KINDS
    ):
        known = ", ".join(f"'{kind}'" for kind in POSE_GUESS_KINDS)
        raise where.error(f"pose_guess must be one of {known}, got {json.dumps(pose_guess)[:40]}")
    pose_step_sigma = _sigma(obj.get("pose_step_sigma"), "pose_step_sigma", where)
    extra = {key: value for key, value in obj.items() if key not in _HEADER_KEYS}
    return SegmentLogHeader(
        camera=camera,
        pixel_sigma=pixel_sigma,
        odometry_sigma=odometry_sigma,  # type: ignore[arg-type]
        pose_sigma=pose_sigma,  # type: ignore[arg-type]
        extra=extra,
        pose_guess=pose_guess,
        pose_step_sigma=pose_step_sigma,  # type: ignore[arg-type]
    )


def header_to_json(header: SegmentLogHeader) -> dict[str, Any]:
    """Convert a header to its JSON object (known keys first, then the extra keys)."""
    camera = header.camera
    obj: dict[str, Any] = {}
    obj.update(
        {
            "format": SEGMENT_LOG_FORMAT,
            "version": SEGMENT_LOG_VERSION,
            "camera": {
                "model": "pinhole",
                "width": int(camera.width),
                "height": int(camera.height),
                "fx": float(camera.fx),
                "fy": float(camera.fy),
                "cx": float(camera.cx),
                "cy": float(camera.cy),
            },
            "pixel_sigma": float(header.pixel_sigma),
        }
    )
    if header.odometry_sigma is not None:
        obj["odometry_sigma"] = [float(s) for s in header.odometry_sigma]
    if header.pose_sigma is not None:
        obj["pose_sigma"] = [float(s) for s in header.pose_sigma]
    if header.pose_guess is not None:
        obj["pose_guess"] = str(header.pose_guess)
    if header.pose_step_sigma is not None:
        obj["pose_step_sigma"] = [float(s) for s in header.pose_step_sigma]
    for key, value in header.extra.items():
        if key not in _HEADER_KEYS:
            obj[key] = value
    return obj


# ---------------------------------------------------------------------------------------------
# frames


def frame_to_json(frame: Frame) -> dict[str, Any]:
    """Convert one frame to its JSON object."""
    obj: dict[str, Any] = {"frame": int(frame.frame), "stamp": float(frame.stamp)}
    if frame.world_T_camera is not None:
        t, q = _pose_to_lists(frame.world_T_camera)
        obj["pose"] = {"t": t, "q": q}
    if frame.previous_T_current is not None:
        t, q = _pose_to_lists(frame.previous_T_current)
        obj["odometry"] = {"t": t, "q": q}
    track_ids = np.asarray(frame.track_ids, dtype=np.int64).reshape(-1)
    segments_px = np.asarray(frame.segments_px, dtype=np.float64).reshape(-1, 4)
    if len(track_ids) != len(segments_px):
        raise ValueError(
            f"frame {frame.frame}: {len(track_ids)} track ids but {len(segments_px)} segments"
        )
    obj["segments"] = [
        [int(track_id), *(float(v) for v in row)]
        for track_id, row in zip(track_ids.tolist(), segments_px, strict=True)
    ]
    return obj


class SegmentLogReader:
    """Stream the frames of a segment log, checking every line.

    Parameters
    ----------
    path
        The log (``.jsonl``, or ``.jsonl.gz`` for gzip).
    max_outside_px
        An endpoint farther than this outside the image rectangle
        ``[0, width-1] × [0, height-1]`` makes the segment skipped (counted in ``skipped``).

    Attributes
    ----------
    header : SegmentLogHeader
        The header, read on construction.
    skipped : SkipStats
        Segments skipped so far, by reason.
    warnings : list of str
        Recoverable problems met so far (each is also issued as a :class:`SegmentLogWarning`).

    Examples
    --------
    >>> with SegmentLogReader("log.jsonl") as reader:  # doctest: +SKIP
    ...     for frame in reader:
    ...         print(frame.frame, len(frame.track_ids))
    """

    def __init__(self, path: str | os.PathLike, max_outside_px: float = DEFAULT_MAX_OUTSIDE_PX):
        self.path = Path(path)
        self.max_outside_px = float(max_outside_px)
        self.skipped = SkipStats()
        self.warnings: list[str] = []
        self._stream: IO[str] | None = _open_text_read(self.path)
        self._line_number = 0
        self._last_frame: int | None = None
        self._iterated = False
        self._count = 0
        try:
            first = self._next_raw_line()
            if first is None:
                raise _Where(self.path, 1).error("empty file: no header line")
            text, _ = first
            where = _Where(self.path, 1)
            try:
                obj = _loads(text)
            except ValueError as exc:
                raise where.error(f"the header is not valid JSON ({exc})") from None
            self.header = parse_header(obj, where)
        except BaseException:
            self.close()
            raise

    # context manager ------------------------------------------------------------------------
    def __enter__(self) -> SegmentLogReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the underlying file."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    # reading --------------------------------------------------------------------------------
    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        warnings.warn(message, SegmentLogWarning, stacklevel=3)

    def _next_raw_line(self) -> tuple[str, bool] | None:
        """Read the next line: (text, ends with newline), or None at the end."""
        if self._stream is None:
            return None
        try:
            text = self._stream.readline()
        except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
            if self._line_number == 0:
                raise _Where(self.path, 1).error(f"cannot decompress ({exc})") from None
            self._warn(
                f"{self.path.name}:{self._line_number + 1}: compressed stream ends early "
                f"({exc}); keeping the frames before it"
            )
            return None
        except UnicodeDecodeError as exc:
            raise _Where(self.path, self._line_number + 1).error(
                f"not UTF-8 text ({exc})"
            ) from None
        if text == "":
            return None
        self._line_number += 1
        ends_with_newline = text.endswith("\n")
        return text.rstrip("\r\n"), ends_with_newline

    def __iter__(self) -> Iterator[Frame]:
        if self._iterated:
            raise RuntimeError("a SegmentLogReader can be iterated only once")
        self._iterated = True
        try:
            pending = self._next_raw_line()
            while pending is not None:
                text, ends_with_newline = pending
                line_number = self._line_number
                following = self._next_raw_line()
                if text.strip() == "":
                    if following is None:
                        break  # a trailing blank line
                    raise _Where(self.path, line_number).error("empty line")
                try:
                    obj = _loads(text)
                except ValueError as exc:
                    if following is None and not ends_with_newline and "non-finite" not in str(exc):
                        self._warn(
                            f"{self.path.name}:{line_number}: truncated last line ignored "
                            f"(the recorder may have stopped); {self._count} frames kept"
                        )
                        break
                    raise _Where(self.path, line_number).error(f"invalid JSON ({exc})") from None
                yield self._parse_frame(obj, _Where(self.path, line_number))
                pending = following
        finally:
            self.close()

    def _parse_frame(self, obj: Any, where: _Where) -> Frame:
        if not isinstance(obj, dict):
            raise where.error("a frame must be a JSON object")
        frame_number = _integer(_require(obj, "frame", "the frame", where), "frame", where)
        if frame_number < 0:
            raise where.error(f"frame number {frame_number} is negative")
        if self._last_frame is not None:
            if frame_number == self._last_frame:
                raise where.error(f"frame {frame_number} repeated")
            if frame_number < self._last_frame:
                raise where.error(f"frame {frame_number} out of order (after {self._last_frame})")
        first = self._last_frame is None
        stamp = _finite(_require(obj, "stamp", "the frame", where), "stamp", where)
        world_T_camera = None
        if obj.get("pose") is not None:
            world_T_camera = _pose_from_json(obj["pose"], "pose", where)
        previous_T_current = None
        if obj.get("odometry") is not None:
            previous_T_current = _pose_from_json(obj["odometry"], "odometry", where)
        if first:
            if world_T_camera is None:
                raise where.error(f"missing field 'pose' in the first frame ({frame_number})")
            if previous_T_current is not None:
                self._warn(f"{self.path.name}:{where.line}: odometry of the first frame ignored")
                previous_T_current = None
        elif world_T_camera is None and previous_T_current is None:
            raise where.error(f"frame {frame_number} has neither 'pose' nor 'odometry'")
        track_ids, segments_px, rows = self._parse_segments(
            _require(obj, "segments", "the frame", where), where
        )
        self._last_frame = frame_number
        self._count += 1
        return Frame(
            frame=frame_number,
            stamp=stamp,
            world_T_camera=world_T_camera,
            previous_T_current=previous_T_current,
            track_ids=track_ids,
            segments_px=segments_px,
            rows=rows,
        )

    def _parse_segments(
        self, value: Any, where: _Where
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not isinstance(value, list):
            raise where.error("segments must be a list of [track_id, x1, y1, x2, y2]")
        camera = self.header.camera
        low = -self.max_outside_px
        high_x = camera.width - 1 + self.max_outside_px
        high_y = camera.height - 1 + self.max_outside_px
        ids: list[int] = []
        rows: list[list[float]] = []
        kept: list[int] = []
        for index, row in enumerate(value):
            what = f"segments[{index}]"
            if not isinstance(row, list) or len(row) != SEGMENT_ROW_LENGTH:
                raise where.error(f"{what} must be [track_id, x1, y1, x2, y2]")
            track_id = row[0]
            if isinstance(track_id, bool) or not isinstance(track_id, int):
                raise where.error(
                    f"{what}: track id must be an integer, got {json.dumps(track_id)[:40]}"
                )
            if track_id < UNASSOCIATED_TRACK_ID:
                raise where.error(
                    f"{what}: track id {track_id} is negative (only {UNASSOCIATED_TRACK_ID} "
                    "= not associated is allowed)"
                )
            x1, y1, x2, y2 = (_finite(v, f"{what}[{i + 1}]", where) for i, v in enumerate(row[1:]))
            if math.hypot(x2 - x1, y2 - y1) <= ZERO_LENGTH_PX:
                self.skipped.zero_length += 1
                continue
            if not (
                low <= x1 <= high_x
                and low <= x2 <= high_x
                and low <= y1 <= high_y
                and low <= y2 <= high_y
            ):
                self.skipped.outside_image += 1
                continue
            ids.append(track_id)
            rows.append([x1, y1, x2, y2])
            kept.append(index)
        track_ids = np.array(ids, dtype=np.int64)
        segments_px = np.array(rows, dtype=np.float64).reshape(-1, 4)
        return track_ids, segments_px, np.array(kept, dtype=np.int64)


def read_segment_log(
    path: str | os.PathLike, max_outside_px: float = DEFAULT_MAX_OUTSIDE_PX
) -> tuple[SegmentLogHeader, list[Frame], SkipStats]:
    """Read a whole segment log: ``(header, frames, skipped)``; see :class:`SegmentLogReader`."""
    with SegmentLogReader(path, max_outside_px=max_outside_px) as reader:
        frames = list(reader)
        return reader.header, frames, reader.skipped


# ---------------------------------------------------------------------------------------------
# atomic writing


def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(", ", ": "), ensure_ascii=False)


def _atomic_write(path: Path, lines: Iterable[str]) -> None:
    """Write text lines to ``path`` atomically (gzip when the name ends in ``.gz``)."""
    with atomic_output(path, binary=True) as raw:
        if path.name.endswith(".gz"):
            with gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as zipped:
                for line in lines:
                    zipped.write(line.encode("utf-8"))
        else:
            for line in lines:
                raw.write(line.encode("utf-8"))


def write_segment_log(
    path: str | os.PathLike, header: SegmentLogHeader, frames: Iterable[Frame]
) -> None:
    """Write a segment log atomically (gzip when the name ends in ``.gz``).

    Raises
    ------
    ValueError
        If a number is NaN or infinite, or a frame's ids and segments differ in length.
    """
    path = Path(path)

    def lines() -> Iterator[str]:
        yield _dumps(header_to_json(header)) + "\n"
        for frame in frames:
            yield _dumps(frame_to_json(frame)) + "\n"

    _atomic_write(path, lines())


# ---------------------------------------------------------------------------------------------
# ground truth


def groundtruth_to_json(gt: GroundTruth) -> dict[str, Any]:
    """Convert a ground truth to its JSON document (poses sorted by frame, lines by id)."""
    poses = []
    for frame_number in sorted(gt.poses):
        t, q = _pose_to_lists(gt.poses[frame_number])
        poses.append({"frame": int(frame_number), "t": t, "q": q})
    lines = []
    for line_id in sorted(gt.lines):
        endpoints = np.asarray(gt.lines[line_id], dtype=np.float64).reshape(2, 3)
        lines.append(
            {
                "id": int(line_id),
                "p": [float(v) for v in endpoints[0]],
                "q": [float(v) for v in endpoints[1]],
            }
        )
    doc: dict[str, Any] = {
        "format": GROUNDTRUTH_FORMAT,
        "version": GROUNDTRUTH_VERSION,
        "poses": poses,
        "lines": lines,
    }
    if gt.source_line_ids is not None:
        doc["source_line_ids"] = [
            {
                "frame": int(frame_number),
                "rows": [
                    int(v) for v in np.asarray(gt.source_line_ids[frame_number]).reshape(-1)
                ],
            }
            for frame_number in sorted(gt.source_line_ids)
        ]
    return doc


def write_groundtruth(path: str | os.PathLike, gt: GroundTruth) -> None:
    """Write a ground truth document atomically (one pose or line per text line)."""
    doc = groundtruth_to_json(gt)

    def lines() -> Iterator[str]:
        yield ("{" + f'"format": "{GROUNDTRUTH_FORMAT}", "version": {GROUNDTRUTH_VERSION},\n')
        yield ' "poses": [\n'
        yield from _joined(doc["poses"])
        yield " ],\n"
        yield ' "lines": [\n'
        yield from _joined(doc["lines"])
        if "source_line_ids" not in doc:
            yield " ]}\n"
            return
        yield " ],\n"
        yield ' "source_line_ids": [\n'
        yield from _joined(doc["source_line_ids"])
        yield " ]}\n"

    _atomic_write(Path(path), lines())


def _joined(items: list[dict]) -> Iterator[str]:
    for index, item in enumerate(items):
        yield "  " + _dumps(item) + ("," if index + 1 < len(items) else "") + "\n"


def read_groundtruth(path: str | os.PathLike) -> GroundTruth:
    """Read and check a ground truth document (see the module docstring)."""
    path = Path(path)
    with _open_text_read(path) as stream:
        try:
            text = stream.read()
        except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
            raise _Where(path).error(f"cannot decompress ({exc})") from None
    try:
        doc = _loads(text)
    except json.JSONDecodeError as exc:
        raise _Where(path, exc.lineno).error(f"invalid JSON ({exc.msg})") from None
    except ValueError as exc:
        raise _Where(path).error(f"invalid JSON ({exc})") from None
    where = _Where(path)
    if not isinstance(doc, dict):
        raise where.error("the ground truth must be a JSON object")
    if doc.get("format") != GROUNDTRUTH_FORMAT:
        raise where.error(
            f"unknown format {json.dumps(doc.get('format'))} (expected '{GROUNDTRUTH_FORMAT}')"
        )
    version = doc.get("version")
    if version != GROUNDTRUTH_VERSION or isinstance(version, bool):
        raise where.error(
            f"unsupported version {json.dumps(version)} (this reader knows {GROUNDTRUTH_VERSION})"
        )
    poses_obj = _require(doc, "poses", "the ground truth", where)
    lines_obj = _require(doc, "lines", "the ground truth", where)
    if not isinstance(poses_obj, list) or not isinstance(lines_obj, list):
        raise where.error("'poses' and 'lines' must be lists")
    poses: dict[int, gtsam.Pose3] = {}
    for index, item in enumerate(poses_obj):
        what = f"poses[{index}]"
        if not isinstance(item, dict):
            raise where.error(f"{what} must be an object")
        frame_number = _integer(_require(item, "frame", what, where), f"{what}.frame", where)
        if frame_number in poses:
            raise where.error(f"{what}: frame {frame_number} repeated")
        poses[frame_number] = _pose_from_json(item, what, where)
    lines: dict[int, np.ndarray] = {}
    for index, item in enumerate(lines_obj):
        what = f"lines[{index}]"
        if not isinstance(item, dict):
            raise where.error(f"{what} must be an object")
        line_id = _integer(_require(item, "id", what, where), f"{what}.id", where)
        if line_id < 0:
            raise where.error(f"{what}: line id {line_id} is negative")
        if line_id in lines:
            raise where.error(f"{what}: line id {line_id} repeated")
        p = _vector(_require(item, "p", what, where), 3, f"{what}.p", where)
        q = _vector(_require(item, "q", what, where), 3, f"{what}.q", where)
        if p == q:
            raise where.error(f"{what}: line {line_id} has equal endpoints")
        lines[line_id] = np.array([p, q], dtype=np.float64)
    source_line_ids = _source_line_ids(doc.get("source_line_ids"), where)
    return GroundTruth(poses=poses, lines=lines, source_line_ids=source_line_ids)


def _source_line_ids(value: Any, where: _Where) -> dict[int, np.ndarray] | None:
    """Check and convert the optional ``source_line_ids`` of a ground truth document."""
    if value is None:
        return None
    if not isinstance(value, list):
        raise where.error("'source_line_ids' must be a list")
    labels: dict[int, np.ndarray] = {}
    for index, item in enumerate(value):
        what = f"source_line_ids[{index}]"
        if not isinstance(item, dict):
            raise where.error(f"{what} must be an object")
        frame_number = _integer(_require(item, "frame", what, where), f"{what}.frame", where)
        if frame_number in labels:
            raise where.error(f"{what}: frame {frame_number} repeated")
        rows = _require(item, "rows", what, where)
        if not isinstance(rows, list):
            raise where.error(f"{what}.rows must be a list of line ids")
        for row, label in enumerate(rows):
            _integer(label, f"{what}.rows[{row}]", where)
            if label < UNASSOCIATED_TRACK_ID:
                raise where.error(f"{what}.rows[{row}]: line id {label} is below −1")
        labels[frame_number] = np.array(rows, dtype=np.int64)
    return labels
