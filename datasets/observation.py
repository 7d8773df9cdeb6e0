"""The LSD-style observation model: project, clip, and corrupt segments as a line detector does.

Conventions: ``world_T_camera`` is a ``gtsam.Pose3`` T_world_camera; camera frame x right,
y down, z forward; pixel ``(u, v) = (fx·X/Z + cx, fy·Y/Z + cy)`` with the origin at the centre
of the top-left pixel, so the image rectangle is ``[0, width-1] × [0, height-1]``. Segments in
pixels are rows ``[x1, y1, x2, y2]``.

Projection (plain numpy, no dependency on ``linebackend.geometry``): the 3D endpoints are taken
into the camera frame with the inverse of ``world_T_camera``, clipped in 3D against the near
plane ``z = near_m`` (and the far plane ``z = max_depth_m``), projected with K, and clipped
against the image rectangle (Liang–Barsky). A line is *visible* in a frame when its clipped
projection is at least ``min_length_px`` long.

Detector effects applied to each visible line (:func:`observe_lines`), in this order, each drawn
from one ``numpy.random.Generator``:

1. missed detection with probability ``miss_rate``;
2. endpoint truncation / extension: each endpoint moves along the line by a shift drawn uniformly
   from ``[-extension_px, truncation_px]`` (positive = inwards), then re-clipped to the image;
3. fragmentation with probability ``fragment_rate`` into 2..``max_fragments`` pieces separated by
   gaps of 1..``fragment_gap_px`` pixels (all pieces keep the track id);
4. perpendicular noise: each endpoint moves across the line by N(0, ``pixel_sigma``²), then the
   segment is clipped to the image again (so every endpoint is inside the image);
5. pieces shorter than ``min_length_px`` are dropped (LSD drops short segments);
6. association: with probability ``unassociated_rate`` the id is −1; otherwise with probability
   ``outlier_rate`` it is a wrong association: the id of another line visible in the frame (or of
   any other line of the scene when none is visible);
7. false positives: Poisson(``false_positives_per_frame``) random segments with id −1.

The rows of a frame are then shuffled. With :meth:`ObservationConfig.noise_free` every step but
the minimum length is switched off, and each segment lies exactly on its projected true line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import gtsam
import numpy as np

from linebackend.types import UNASSOCIATED_TRACK_ID, PinholeCamera

#: Tangent dimension of a pose (rotation rad ×3, translation m ×3).
POSE_DOF = 6
#: Default odometry noise per step: rad ×3, then m ×3.
DEFAULT_ODOMETRY_SIGMA: tuple[float, float, float, float, float, float] = (
    0.002,
    0.002,
    0.002,
    0.01,
    0.01,
    0.01,
)


class ObservationMode(Enum):
    """How segments are generated from the projected truth."""

    #: Projected segments corrupted by the statistical LSD model of this module.
    ANALYTIC = "analytic"
    #: Frames rendered and run through OpenCV's LSD (:mod:`linebackend.datasets.render`).
    RENDER = "render"


@dataclass(frozen=True)
class RenderConfig:
    """Knobs of the render mode (see :mod:`linebackend.datasets.render`)."""

    #: Stroke width of the drawn lines (pixels).
    line_width_px: int = 2
    #: Grey level of the background's mean and the amplitude of its smooth texture.
    background_mean: float = 150.0
    background_texture: float = 30.0
    #: Standard deviation of the per-pixel image noise (grey levels).
    image_noise: float = 3.0
    #: Association gates: angle between detection and projected truth, and the perpendicular
    #: distance of both detection endpoints to the projected true line.
    angle_gate_deg: float = 3.0
    distance_gate_px: float = 3.0
    #: The σ written in the header of a rendered log (the detector's noise is not known exactly).
    nominal_pixel_sigma: float = 1.0


@dataclass(frozen=True)
class ObservationConfig:
    """Every knob of the synthetic observations, with defaults close to LSD on EuRoC.

    Rates are probabilities in [0, 1]; lengths and σ in pixels; ``odometry_sigma`` per
    frame-to-frame step in GTSAM's tangent order (rad ×3, then m ×3).
    """

    mode: ObservationMode = ObservationMode.ANALYTIC
    pixel_sigma: float = 1.0
    miss_rate: float = 0.1
    truncation_px: float = 4.0
    extension_px: float = 1.0
    fragment_rate: float = 0.1
    max_fragments: int = 3
    fragment_gap_px: float = 6.0
    min_length_px: float = 20.0
    false_positives_per_frame: float = 2.0
    outlier_rate: float = 0.0
    unassociated_rate: float = 0.0
    odometry_sigma: tuple[float, float, float, float, float, float] = DEFAULT_ODOMETRY_SIGMA
    near_m: float = 0.1
    max_depth_m: float = 30.0
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        for name in ("miss_rate", "fragment_rate", "outlier_rate", "unassociated_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        for name in (
            "pixel_sigma",
            "truncation_px",
            "extension_px",
            "fragment_gap_px",
            "min_length_px",
            "false_positives_per_frame",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and non-negative, got {value}")
        if self.max_fragments < 2:
            raise ValueError(f"max_fragments must be at least 2, got {self.max_fragments}")
        if len(self.odometry_sigma) != POSE_DOF or any(
            not (math.isfinite(s) and s >= 0) for s in self.odometry_sigma
        ):
            raise ValueError(f"odometry_sigma must be {POSE_DOF} non-negative numbers")
        if not 0.0 < self.near_m < self.max_depth_m:
            raise ValueError("need 0 < near_m < max_depth_m")
        if not isinstance(self.mode, ObservationMode):
            raise ValueError(f"mode must be an ObservationMode, got {self.mode!r}")

    @classmethod
    def noise_free(cls, **overrides) -> ObservationConfig:
        """Return a config with no noise at all: exact segments, exact odometry, no outliers.

        The minimum length still applies (it decides visibility, not noise).
        """
        base = cls(
            pixel_sigma=0.0,
            miss_rate=0.0,
            truncation_px=0.0,
            extension_px=0.0,
            fragment_rate=0.0,
            false_positives_per_frame=0.0,
            outlier_rate=0.0,
            unassociated_rate=0.0,
            odometry_sigma=(0.0,) * POSE_DOF,
        )
        return replace(base, **overrides)


# ---------------------------------------------------------------------------------------------
# projection and clipping (vectorised over segments)


def world_to_camera(points_world: np.ndarray, world_T_camera: gtsam.Pose3) -> np.ndarray:
    """Camera-frame coordinates of world points ``(..., 3)``: R^T (p - t)."""
    world_R_camera = world_T_camera.rotation().matrix()
    world_t_camera = np.asarray(world_T_camera.translation(), dtype=float)
    return (np.asarray(points_world, dtype=float) - world_t_camera) @ world_R_camera


def clip_depth(
    segments_camera: np.ndarray, near_m: float, far_m: float = math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Clip camera-frame segments ``(n, 2, 3)`` to ``near_m <= z <= far_m``.

    Returns the clipped segments and a boolean mask of those with anything left (the clipped
    array is defined only where the mask is true).
    """
    p = segments_camera[:, 0, :]
    q = segments_camera[:, 1, :]
    dz = q[:, 2] - p[:, 2]
    t0 = np.zeros(len(p))
    t1 = np.ones(len(p))
    with np.errstate(divide="ignore", invalid="ignore"):
        for bound, sign in ((near_m, 1.0), (far_m, -1.0)):
            if not math.isfinite(bound):
                continue
            # constraint: sign * (z(t) - bound) >= 0, z(t) = pz + t dz
            a = sign * (p[:, 2] - bound)
            b = sign * dz
            t = -a / b
            entering = b > 0
            leaving = b < 0
            t0 = np.where(entering, np.maximum(t0, t), t0)
            t1 = np.where(leaving, np.minimum(t1, t), t1)
            parallel_out = (b == 0) & (a < 0)
            t1 = np.where(parallel_out, -1.0, t1)
    keep = t1 > t0
    direction = q - p
    clipped = np.stack([p + t0[:, None] * direction, p + t1[:, None] * direction], axis=1)
    return clipped, keep


def project_points(points_camera: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Pixel coordinates ``(..., 2)`` of camera-frame points with positive depth."""
    x = points_camera[..., 0] / points_camera[..., 2]
    y = points_camera[..., 1] / points_camera[..., 2]
    return np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=-1)


def clip_to_image(
    segments_px: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Clip pixel segments ``(n, 4)`` to the rectangle ``[0, width-1] × [0, height-1]``.

    Liang–Barsky. Returns the clipped segments and a mask of those with anything left.
    """
    segments_px = np.asarray(segments_px, dtype=float).reshape(-1, 4)
    x1, y1, x2, y2 = segments_px.T
    dx = x2 - x1
    dy = y2 - y1
    t0 = np.zeros(len(segments_px))
    t1 = np.ones(len(segments_px))
    x_max = float(width - 1)
    y_max = float(height - 1)
    constraints = ((-dx, x1 - 0.0), (dx, x_max - x1), (-dy, y1 - 0.0), (dy, y_max - y1))
    with np.errstate(divide="ignore", invalid="ignore"):
        for p_k, q_k in constraints:
            t = q_k / p_k
            t0 = np.where(p_k < 0, np.maximum(t0, t), t0)
            t1 = np.where(p_k > 0, np.minimum(t1, t), t1)
            t1 = np.where((p_k == 0) & (q_k < 0), -1.0, t1)
    keep = t1 >= t0
    clipped = np.column_stack([x1 + t0 * dx, y1 + t0 * dy, x1 + t1 * dx, y1 + t1 * dy])
    # exact borders despite rounding
    clipped[:, [0, 2]] = np.clip(clipped[:, [0, 2]], 0.0, x_max)
    clipped[:, [1, 3]] = np.clip(clipped[:, [1, 3]], 0.0, y_max)
    return clipped, keep


def segment_lengths(segments_px: np.ndarray) -> np.ndarray:
    """Lengths of pixel segments ``(n, 4)``."""
    segments_px = np.asarray(segments_px, dtype=float).reshape(-1, 4)
    return np.hypot(segments_px[:, 2] - segments_px[:, 0], segments_px[:, 3] - segments_px[:, 1])


def project_segments(
    segments_world: np.ndarray,
    world_T_camera: gtsam.Pose3,
    camera: PinholeCamera,
    near_m: float = 0.1,
    far_m: float = math.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Project world segments ``(n, 2, 3)`` into the image, clipped to depth and image.

    Returns
    -------
    indices : (k,) int64
        Rows of ``segments_world`` with a non-empty clipped projection.
    segments_px : (k, 4) float64
        Their clipped projections ``[x1, y1, x2, y2]``.
    """
    segments_world = np.asarray(segments_world, dtype=float).reshape(-1, 2, 3)
    camera_points = world_to_camera(segments_world, world_T_camera)
    clipped, in_depth = clip_depth(camera_points, near_m, far_m)
    indices = np.flatnonzero(in_depth)
    pixels = project_points(clipped[indices], camera).reshape(-1, 4)
    pixels, in_image = clip_to_image(pixels, camera.width, camera.height)
    return indices[in_image], pixels[in_image]


# ---------------------------------------------------------------------------------------------
# the detector model


@dataclass
class ObservationStats:
    """Counts over a log (or a frame) of what the observation model did."""

    visible: int = 0
    missed: int = 0
    fragmented: int = 0
    dropped_short: int = 0
    detections: int = 0
    wrong_associations: int = 0
    unassociated: int = 0
    false_positives: int = 0

    def add(self, other: ObservationStats) -> None:
        """Accumulate another set of counts into this one."""
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass(frozen=True, eq=False)
class FrameObservations:
    """Segments of one frame with the truth behind them (for tests and evaluation).

    ``track_ids`` and ``segments_px`` are what goes into the log; ``source_line_ids`` is the
    id of the true line each row was generated from (−1 for false positives), row-aligned;
    ``visible_line_ids`` are the lines visible in the frame (clipped projection at least
    ``min_length_px`` long), whether detected or not.
    """

    track_ids: np.ndarray
    segments_px: np.ndarray
    source_line_ids: np.ndarray
    visible_line_ids: np.ndarray
    stats: ObservationStats


def visible_projections(
    line_ids: np.ndarray,
    segments_world: np.ndarray,
    world_T_camera: gtsam.Pose3,
    camera: PinholeCamera,
    config: ObservationConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Ids and clipped projections of the lines visible in a frame (long enough)."""
    indices, projected = project_segments(
        segments_world, world_T_camera, camera, config.near_m, config.max_depth_m
    )
    long_enough = segment_lengths(projected) >= max(config.min_length_px, 1e-9)
    return np.asarray(line_ids)[indices[long_enough]], projected[long_enough]


def _fragments(
    segment: np.ndarray, rng: np.random.Generator, config: ObservationConfig
) -> list[np.ndarray]:
    pieces = int(rng.integers(2, config.max_fragments + 1))
    start, end = segment[:2], segment[2:]
    length = float(np.hypot(*(end - start)))
    direction = (end - start) / length
    cuts = np.sort(rng.uniform(0.0, length, size=pieces - 1))
    gaps = rng.uniform(1.0, max(config.fragment_gap_px, 1.0), size=pieces - 1)
    bounds_lo = np.concatenate([[0.0], cuts + gaps / 2])
    bounds_hi = np.concatenate([cuts - gaps / 2, [length]])
    return [
        np.concatenate([start + a * direction, start + b * direction])
        for a, b in zip(bounds_lo, bounds_hi, strict=True)
        if b > a
    ]


def _random_segment(
    rng: np.random.Generator, camera: PinholeCamera, config: ObservationConfig
) -> np.ndarray:
    centre = rng.uniform([0.0, 0.0], [camera.width - 1, camera.height - 1])
    angle = rng.uniform(0.0, math.pi)
    length = rng.uniform(config.min_length_px, max(3.0 * config.min_length_px, 60.0))
    half = 0.5 * length * np.array([math.cos(angle), math.sin(angle)])
    return np.concatenate([centre - half, centre + half])


def associate_ids(
    source_line_ids: np.ndarray,
    visible_line_ids: np.ndarray,
    all_line_ids: np.ndarray,
    rng: np.random.Generator,
    config: ObservationConfig,
    stats: ObservationStats,
) -> np.ndarray:
    """Track ids of detections of known source lines: right, −1, or another line's id."""
    track_ids = np.array(source_line_ids, dtype=np.int64, copy=True)
    for row, source in enumerate(source_line_ids):
        if source < 0:
            continue
        draw = rng.random(2)
        if draw[0] < config.unassociated_rate:
            track_ids[row] = UNASSOCIATED_TRACK_ID
            stats.unassociated += 1
        elif draw[1] < config.outlier_rate:
            candidates = visible_line_ids[visible_line_ids != source]
            if len(candidates) == 0:
                candidates = all_line_ids[all_line_ids != source]
            if len(candidates) == 0:
                continue
            track_ids[row] = candidates[rng.integers(len(candidates))]
            stats.wrong_associations += 1
    return track_ids


def _clip_row(
    x1: float, y1: float, x2: float, y2: float, x_max: float, y_max: float
) -> tuple[float, float, float, float] | None:
    """:func:`clip_to_image` of one segment in Python floats; ``None`` when nothing is left.

    The same IEEE operations in the same order, and numpy's semantics of ``maximum``,
    ``minimum`` (the second operand on ties, NaN propagates) and ``clip``, so the result is bit
    for bit that of ``clip_to_image`` on a one-row array (tested), at a fraction of its cost
    (the per-row numpy calls were 70 % of the simulator's time).
    """
    dx = x2 - x1
    dy = y2 - y1
    t0 = 0.0
    t1 = 1.0
    for p_k, q_k in ((-dx, x1 - 0.0), (dx, x_max - x1), (-dy, y1 - 0.0), (dy, y_max - y1)):
        if p_k < 0:
            t = q_k / p_k
            if not (t0 > t or t0 != t0):
                t0 = t
        elif p_k > 0:
            t = q_k / p_k
            if not (t1 < t or t1 != t1):
                t1 = t
        elif p_k == 0 and q_k < 0:
            t1 = -1.0
    if not t1 >= t0:
        return None
    u1, v1, u2, v2 = x1 + t0 * dx, y1 + t0 * dy, x1 + t1 * dx, y1 + t1 * dy
    # np.clip(value, 0, max): below -> 0, above -> max, else the value itself (-0.0, NaN kept)
    u1 = 0.0 if u1 < 0.0 else (x_max if u1 > x_max else u1)
    u2 = 0.0 if u2 < 0.0 else (x_max if u2 > x_max else u2)
    v1 = 0.0 if v1 < 0.0 else (y_max if v1 > y_max else v1)
    v2 = 0.0 if v2 < 0.0 else (y_max if v2 > y_max else v2)
    return u1, v1, u2, v2


def _perpendicular_noise_rows(
    parts: np.ndarray, unit_offsets: np.ndarray, sigma: float
) -> np.ndarray:
    """Move each endpoint of ``parts`` ``(n, 4)`` across its segment by ``unit_offsets·sigma``.

    ``unit_offsets`` ``(n, 2)`` are the N(0, 1) draws of each part, start then end.
    """
    offsets = unit_offsets * sigma
    if sigma == 0.0:
        return parts
    delta = parts[:, 2:] - parts[:, :2]
    direction = delta / np.hypot(delta[:, 0], delta[:, 1])[:, None]
    normal = np.column_stack([-direction[:, 1], direction[:, 0]])
    return np.concatenate(
        [parts[:, :2] + offsets[:, :1] * normal, parts[:, 2:] + offsets[:, 1:] * normal], axis=1
    )


def observe_lines(
    visible_ids: np.ndarray,
    visible_px: np.ndarray,
    all_line_ids: np.ndarray,
    camera: PinholeCamera,
    config: ObservationConfig,
    rng: np.random.Generator,
) -> FrameObservations:
    """Apply the LSD-style model to the clipped projections of the visible lines of one frame.

    The random draws are made line by line in the order of the module docstring (what a line
    draws depends on what happened to it before: a missed line draws no shifts, a line
    truncated to nothing no fragmentation), so that loop stays; the geometry between the
    draws is scalar (:func:`_clip_row`) and the steps after the last draw of a piece (its
    perpendicular noise, the clip and the minimum length) run vectorised over all pieces at the
    end. Same draws in the same order, same arithmetic: the output is bit for bit that of the
    per-line implementation (``tests/test_observation_vectorised.py`` keeps it as reference).
    """
    stats = ObservationStats(visible=len(visible_ids))
    x_max = float(camera.width - 1)
    y_max = float(camera.height - 1)
    shifting = config.extension_px > 0.0 or config.truncation_px > 0.0
    visible_px = np.asarray(visible_px, dtype=float).reshape(-1, 4)
    delta = visible_px[:, 2:] - visible_px[:, :2]
    direction = (delta / np.hypot(delta[:, 0], delta[:, 1])[:, None]).tolist()
    part_rows: list = []
    part_sources: list[int] = []
    unit_offsets: list[np.ndarray] = []
    for line_id, segment, (ux, uy), (dx, dy) in zip(
        visible_ids.tolist(), visible_px.tolist(), direction, delta.tolist(), strict=True
    ):
        if rng.random() < config.miss_rate:
            stats.missed += 1
            continue
        shifts = rng.uniform(-config.extension_px, config.truncation_px, size=2)
        if shifting:
            shift_start, shift_end = shifts.tolist()
            x1, y1, x2, y2 = segment
            x1, y1 = x1 + shift_start * ux, y1 + shift_start * uy
            x2, y2 = x2 - shift_end * ux, y2 - shift_end * uy
            along = np.dot(np.array([x2 - x1, y2 - y1]), np.array([dx, dy]))
            if along <= 0.0:
                stats.dropped_short += 1  # truncated to nothing (the endpoints crossed)
                continue
            clipped = _clip_row(x1, y1, x2, y2, x_max, y_max)
            if clipped is None:
                stats.dropped_short += 1
                continue
            segment = clipped
        if rng.random() < config.fragment_rate:
            parts = _fragments(np.array(segment, dtype=float), rng, config)
            stats.fragmented += 1
        else:
            parts = [segment]
        for part in parts:
            unit_offsets.append(rng.normal(0.0, 1.0, size=2))
            part_rows.append(part)
            part_sources.append(line_id)
    pieces = np.array(part_rows, dtype=np.float64).reshape(-1, 4)
    noisy = _perpendicular_noise_rows(pieces, np.array(unit_offsets).reshape(-1, 2),
                                      config.pixel_sigma)
    keep = np.ones(len(noisy), dtype=bool)
    if config.pixel_sigma > 0.0:
        noisy, keep = clip_to_image(noisy, camera.width, camera.height)
    keep &= segment_lengths(noisy) >= max(config.min_length_px, 1e-9)
    stats.dropped_short += int(np.count_nonzero(~keep))
    noisy = noisy[keep]
    source_ids = np.array(part_sources, dtype=np.int64)[keep]
    track_ids = associate_ids(
        source_ids, np.asarray(visible_ids, dtype=np.int64), all_line_ids, rng, config, stats
    )
    false_positives = int(rng.poisson(config.false_positives_per_frame))
    fp_rows = []
    for _ in range(false_positives):
        clipped = _clip_row(*_random_segment(rng, camera, config).tolist(), x_max, y_max)
        if clipped is not None and (
            np.hypot(clipped[2] - clipped[0], clipped[3] - clipped[1])
            >= max(config.min_length_px, 1e-9)
        ):
            fp_rows.append(clipped)
    stats.false_positives = len(fp_rows)
    segments_px = np.concatenate(
        [noisy, np.array(fp_rows, dtype=np.float64).reshape(-1, 4)], axis=0
    )
    track_ids = np.concatenate(
        [track_ids, np.full(len(fp_rows), UNASSOCIATED_TRACK_ID, dtype=np.int64)]
    )
    source_ids = np.concatenate(
        [source_ids, np.full(len(fp_rows), UNASSOCIATED_TRACK_ID, dtype=np.int64)]
    )
    order = rng.permutation(len(segments_px))
    stats.detections = len(noisy)
    return FrameObservations(
        track_ids=track_ids[order],
        segments_px=segments_px[order],
        source_line_ids=source_ids[order],
        visible_line_ids=np.asarray(visible_ids, dtype=np.int64),
        stats=stats,
    )
