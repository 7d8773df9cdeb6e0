"""Typed records shared by the IO, the synthetic datasets and the backend.

Conventions: ``world_T_camera`` is a ``gtsam.Pose3`` T_world_camera (camera x right, y down,
z forward); ``previous_T_current`` is the odometry T_previous_current; segments are pixel
endpoints ``[x1, y1, x2, y2]`` with the origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

#: Track id of a segment that the front end did not associate with any track.
UNASSOCIATED_TRACK_ID = -1


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics (no skew, no distortion) and image size in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name of the intrinsic matrix
        """The 3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def calibration(self) -> gtsam.Cal3_S2:
        """Return the same intrinsics as a ``gtsam.Cal3_S2`` (zero skew)."""
        return gtsam.Cal3_S2(self.fx, self.fy, 0.0, self.cx, self.cy)


#: EuRoC-like default camera (752×480).
EUROC_LIKE_CAMERA = PinholeCamera(width=752, height=480, fx=458.6, fy=457.3, cx=367.2, cy=248.4)


#: How the pose guesses of frames without odometry relate to each other (header ``pose_guess``).
POSE_GUESS_KINDS = ("dead_reckoning", "independent")
#: ``pose_guess`` of a header that does not say (real front ends' guesses are dead reckoning).
DEFAULT_POSE_GUESS = "dead_reckoning"


@dataclass(frozen=True)
class SegmentLogHeader:
    """Header (first line) of a segment log, version 1.

    ``odometry_sigma``, ``pose_sigma`` and ``pose_step_sigma`` are per-axis standard deviations
    in GTSAM's Pose3 tangent order: rad ×3 (rotation), then m ×3 (translation):
    ``odometry_sigma`` of one odometry step, ``pose_sigma`` of an absolute pose guess,
    ``pose_step_sigma`` of the relative motion between the guesses of consecutive frames.
    ``pose_guess`` (one of :data:`POSE_GUESS_KINDS`, ``None`` when the header does not say; see
    :attr:`pose_guess_kind`) says how the ``pose`` of a frame without odometry relates to its
    neighbours: ``"dead_reckoning"`` (chained from the previous guess: errors of consecutive
    guesses are correlated, the absolute error grows like a random walk) or ``"independent"``
    (each guess carries its own error, σ ``pose_sigma``, GPS-like). ``extra`` keeps unknown keys.
    """

    camera: PinholeCamera
    pixel_sigma: float = 1.0
    odometry_sigma: tuple[float, float, float, float, float, float] | None = None
    pose_sigma: tuple[float, float, float, float, float, float] | None = None
    extra: dict = field(default_factory=dict)
    pose_guess: str | None = None
    pose_step_sigma: tuple[float, float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.pose_guess is not None and self.pose_guess not in POSE_GUESS_KINDS:
            raise ValueError(
                f"pose_guess must be one of {', '.join(POSE_GUESS_KINDS)}, got {self.pose_guess!r}"
            )

    @property
    def pose_guess_kind(self) -> str:
        """``pose_guess``, or :data:`DEFAULT_POSE_GUESS` when the header does not say."""
        return self.pose_guess if self.pose_guess is not None else DEFAULT_POSE_GUESS


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of a segment log.

    ``track_ids`` is an ``(n,)`` int64 array (−1: not associated) and ``segments_px`` an
    ``(n, 4)`` float64 array of endpoints ``[x1, y1, x2, y2]`` in pixels, row-aligned.
    ``rows`` is an ``(n,)`` int64 array, row-aligned too: the index of each segment in the
    frame's ``segments`` list of the file (the reader skips some segments, so kept rows can have
    gaps); ``None`` means ``0 … n−1``. ``(frame, row)`` names an observation
    (:meth:`row_indices`).
    """

    frame: int
    stamp: float
    world_T_camera: gtsam.Pose3 | None
    previous_T_current: gtsam.Pose3 | None
    track_ids: np.ndarray
    segments_px: np.ndarray
    rows: np.ndarray | None = None

    def row_indices(self) -> np.ndarray:
        """Return the file row of each segment, ``(n,)`` int64 (``0 … n−1`` if ``rows`` is None)."""
        if self.rows is None:
            return np.arange(len(self.track_ids), dtype=np.int64)
        return np.asarray(self.rows, dtype=np.int64).reshape(-1)


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground truth of a synthetic log: camera poses per frame and true 3D segments per line id.

    ``lines[id]`` is a ``(2, 3)`` array holding the segment's endpoints ``p`` and ``q`` (world).
    ``source_line_ids`` (optional) labels the log's segments: per frame, an ``(n,)`` int64 array
    row-aligned with the frame's ``segments`` rows *as written in the log file* (index it with
    :meth:`Frame.row_indices`), holding the id of the true line each segment was generated from
    (−1: a false positive). A row whose track id differs from its label is a wrong association.
    """

    poses: dict[int, gtsam.Pose3]
    lines: dict[int, np.ndarray]
    source_line_ids: dict[int, np.ndarray] | None = None
