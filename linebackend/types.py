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


@dataclass(frozen=True)
class SegmentLogHeader:
    """Header (first line) of a segment log, version 1.

    ``odometry_sigma`` and ``pose_sigma`` are per-axis standard deviations in GTSAM's Pose3
    tangent order: rad ×3 (rotation), then m ×3 (translation). ``extra`` keeps unknown keys.
    """

    camera: PinholeCamera
    pixel_sigma: float = 1.0
    odometry_sigma: tuple[float, float, float, float, float, float] | None = None
    pose_sigma: tuple[float, float, float, float, float, float] | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of a segment log.

    ``track_ids`` is an ``(n,)`` int64 array (−1: not associated) and ``segments_px`` an
    ``(n, 4)`` float64 array of endpoints ``[x1, y1, x2, y2]`` in pixels, row-aligned.
    """

    frame: int
    stamp: float
    world_T_camera: gtsam.Pose3 | None
    previous_T_current: gtsam.Pose3 | None
    track_ids: np.ndarray
    segments_px: np.ndarray


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground truth of a synthetic log: camera poses per frame and true 3D segments per line id.

    ``lines[id]`` is a ``(2, 3)`` array holding the segment's endpoints ``p`` and ``q`` (world).
    """

    poses: dict[int, gtsam.Pose3]
    lines: dict[int, np.ndarray]
