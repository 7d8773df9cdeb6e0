"""Rerun recordings of the backend: the map being built (iSAM2), batch iterations, a final map.

This is the only module of ``linebackend`` that imports ``rerun``, and it does so lazily
(inside :class:`RerunRecorder` and the functions that log), so importing it — e.g. for
:func:`add_recording_arguments` — and running the backend never load ``rerun``.

Conventions
-----------
- Poses are ``gtsam.Pose3`` **T_world_camera** (``world_T_camera``); they are logged as
  ``rr.Transform3D(translation, quaternion xyzw, relation=ParentFromChild)`` on
  ``world/camera``: the transform maps camera coordinates into the world (parent) frame.
- The world frame is logged as ``rr.ViewCoordinates.RIGHT_HAND_Z_UP`` (synthetic logs: z up;
  pass another :class:`WorldUp` for other data); the camera is x right, y down, z forward,
  logged as ``Pinhole(camera_xyz=ViewCoordinates.RDF)``.
- Pixels in the log have their origin at the **centre** of the top-left pixel; Rerun's image
  space has its origin at the top-left **corner** of that pixel. Everything 2-D (segments,
  reprojections) and the principal point are therefore shifted by
  :data:`PIXEL_CENTRE_OFFSET_PX` = +0.5 px, so the 2-D view and the 3-D frustum agree.
- Lines are Plücker lines, unit direction ``d`` and moment ``m = p × d``. A line is drawn
  as its **extent**, computed as in the pipeline's map (:func:`map_extents`,
  :mod:`linebackend.extent`): each end from the views that see it, on the line.

What is logged where (see ``docs/rerun.md`` for the full table and the colours)
----------------------------------------------------------------------------------
Timelines: ``frame`` (replay, one step per iSAM2 update; the state after ``finish()`` at
``last frame + 1``) and ``iteration`` (batch LM: 0 is the initial guess, k after the k-th
iteration).

- ``world`` (static): ``ViewCoordinates``; ``world/lines/groundtruth``: true segments.
- ``world/trajectory/estimate``, ``.../odometry`` (dead reckoning), ``.../groundtruth``:
  ``LineStrips3D`` of the camera centres up to the current frame.
- ``world/camera``: ``Transform3D`` of the current pose; ``world/camera/image``: ``Pinhole``
  (static) and the 2-D content, one class per observation state: ``segments/inliers``
  (active), ``segments/outliers`` (removed by the χ² gate or rejected by the
  initialisation), ``segments/duplicates`` (another segment of the id in the frame fits
  better), ``segments/unused`` (pending: not (yet) a landmark; unassociated; skipped far
  outside the image), ``reprojections`` (each drawn line observed in the frame, between the
  feet of the observed endpoints on the projected line; weak lines violet).
- The estimated lines, by quality flag (``MapLine.quality``, ``MapLine.in_graph``):
  ``world/lines/estimate`` the graph's landmarks of quality good (coloured by
  :class:`LineColouring`), ``world/lines/line_only`` the line-only estimates of quality good
  (same colours, thinner; only in a finished map: ``refine --rrd`` and the replay's last
  step), ``world/lines/weak`` every weak line, landmark or line-only (violet, thin). Labels
  ``"<id> <good|weak> <landmark|line-only>"`` (:func:`line_label`).
- ``plots/<name>``: ``Scalars`` (styled once with ``SeriesLines``), names in
  :data:`PLOT_NAMES`.
"""

from __future__ import annotations

import argparse
import enum
import math
import os
import shutil
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from linebackend.batch import BatchConfig, active_graph, run_batch
from linebackend.errors import LineBackendError
from linebackend.evaluation import (
    COLLINEAR_RATIO,
    Alignment,
    rotation_average_alignment,
    umeyama_alignment,
)
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import (
    GOOD,
    WEAK,
    GraphBuilder,
    GraphConfig,
    LineEstimate,
    ObservationState,
    Track,
)
from linebackend.isam import IsamConfig, IsamRunner, UpdateStats
from linebackend.map_io import LineMap
from linebackend.pipeline import map_line_extents as pipeline_extents
from linebackend.types import UNASSOCIATED_TRACK_ID, Frame, GroundTruth, SegmentLogHeader

#: Shift from the log's pixel convention (origin at the centre of the top-left pixel) to
#: Rerun's (origin at the top-left corner of the image).
PIXEL_CENTRE_OFFSET_PX = 0.5
#: Application id of the recordings.
APPLICATION_ID = "linebackend"
#: Flush tick (s) of the chunk batcher of a recording saved to a file only.
FILE_FLUSH_TICK_S = 5.0

FRAME_TIMELINE = "frame"
ITERATION_TIMELINE = "iteration"

WORLD = "world"
TRAJECTORY_ESTIMATE = "world/trajectory/estimate"
TRAJECTORY_ODOMETRY = "world/trajectory/odometry"
TRAJECTORY_GROUNDTRUTH = "world/trajectory/groundtruth"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
SEGMENTS_INLIERS = "world/camera/image/segments/inliers"
SEGMENTS_OUTLIERS = "world/camera/image/segments/outliers"
SEGMENTS_DUPLICATES = "world/camera/image/segments/duplicates"
SEGMENTS_UNUSED = "world/camera/image/segments/unused"
REPROJECTIONS = "world/camera/image/reprojections"
#: The graph's landmarks of quality "good".
LINES_ESTIMATE = "world/lines/estimate"
#: Line-only estimates (tracks that are not landmarks, estimated at the final poses) of
#: quality "good"; only in a finished map (``refine --rrd``, the replay's last step).
LINES_LINE_ONLY = "world/lines/line_only"
#: Weak lines, landmarks and line-only estimates (uncertainty above the initialisation gates).
LINES_WEAK = "world/lines/weak"
#: The entities of the estimated lines.
LINE_ENTITIES = (LINES_ESTIMATE, LINES_LINE_ONLY, LINES_WEAK)
LINES_GROUNDTRUTH = "world/lines/groundtruth"
PLOTS = "plots"

#: Plot entity (under ``plots/``) -> (legend name, RGB colour).
PLOT_NAMES: dict[str, tuple[str, tuple[int, int, int]]] = {
    "reprojection_rmse_px": ("reprojection RMSE [px]", (230, 120, 30)),
    "landmarks": ("landmarks", (40, 160, 220)),
    "weak_lines": ("weak lines drawn", (190, 80, 255)),
    "outliers": ("outliers removed (cumulative)", (220, 50, 50)),
    "update_ms": ("iSAM2 update [ms]", (150, 90, 200)),
    "cost": ("graph error (½ Σ whitened²)", (120, 120, 120)),
    "ate_m": ("ATE RMSE [m]", (40, 180, 90)),
    "line_angle_deg": ("line angle error, median [deg]", (200, 170, 30)),
    "line_distance_m": ("line distance error, median [m]", (30, 150, 150)),
}

COLOUR_ESTIMATE = (255, 140, 0)
COLOUR_ODOMETRY = (160, 160, 160)
COLOUR_GROUNDTRUTH = (60, 200, 80)
COLOUR_TRUE_LINES = (150, 150, 150)
COLOUR_INLIER = (40, 220, 70)
COLOUR_OUTLIER = (255, 40, 40)
COLOUR_UNUSED = (140, 140, 140)
COLOUR_DUPLICATE = (235, 200, 0)
COLOUR_REPROJECTION = (0, 200, 255)
COLOUR_UNKNOWN = (200, 200, 200)
#: Weak lines (3-D and their reprojections) are violet whatever the colouring.
COLOUR_WEAK = (190, 80, 255)
#: Line radii (ui points): landmarks, line-only and weak lines.
RADIUS_LANDMARK = 2.0
RADIUS_THIN = 1.0

KIND_LANDMARK = "landmark"
KIND_LINE_ONLY = "line-only"

#: Colour scale of :attr:`LineColouring.UNCERTAINTY`: perpendicular position σ (m) at full red.
UNCERTAINTY_FULL_SCALE_M = 0.10
#: Colour scale of :attr:`LineColouring.ERROR`: distance of the true midpoint to the aligned
#: estimated line (m) at full red.
ERROR_FULL_SCALE_M = 0.10
#: Colour scale of a map line's 4×4 tangent covariance: largest σ (rad) at full red.
TANGENT_SIGMA_FULL_SCALE = 0.05


class LineColouring(enum.Enum):
    """How estimated lines are coloured (green = good, yellow, red = at/over full scale)."""

    UNCERTAINTY = "uncertainty"
    ERROR = "error"


class WorldUp(enum.Enum):
    """The world frame's up axis, logged as ``ViewCoordinates``."""

    Z = "z"
    Y_DOWN = "y_down"

    def view_coordinates(self) -> Any:
        """Return the ``rr.ViewCoordinates`` of this convention."""
        import rerun as rr

        if self is WorldUp.Z:
            return rr.ViewCoordinates.RIGHT_HAND_Z_UP
        return rr.ViewCoordinates.RIGHT_HAND_Y_DOWN


# --------------------------------------------------------------------------- colours


def ramp_colours(values: np.ndarray, full_scale: float) -> np.ndarray:
    """Green → yellow → red for ``values / full_scale`` in [0, 1] (clipped); NaN → grey.

    Returns an ``(n, 3)`` uint8 array.
    """
    values = np.asarray(values, dtype=float).reshape(-1)
    t = np.clip(values / full_scale, 0.0, 1.0)
    red = np.where(t < 0.5, 2.0 * t, 1.0)
    green = np.where(t < 0.5, 1.0, 2.0 * (1.0 - t))
    colours = np.column_stack([red * 255, green * 220, np.full_like(t, 40.0)])
    colours[~np.isfinite(values)] = COLOUR_UNKNOWN
    return np.round(colours).astype(np.uint8)


# --------------------------------------------------------------------------- snapshots


def line_kind(in_graph: bool) -> str:
    """``"landmark"`` (a line of the graph) or ``"line-only"`` (estimated at fixed poses)."""
    return KIND_LANDMARK if in_graph else KIND_LINE_ONLY


def line_label(line_id: int, quality: str, in_graph: bool) -> str:
    """Return the label of a drawn line, ``"<id> <good|weak> <landmark|line-only>"``."""
    return f"{int(line_id)} {quality} {line_kind(bool(in_graph))}"


@dataclass(frozen=True, eq=False)
class LandmarkSnapshot:
    """Estimated lines at one instant (the graph's landmarks and line-only estimates).

    ``directions`` / ``moments`` are ``(n, 3)`` (unit d, m = p × d), ``endpoints_world`` is
    ``(n, 2, 3)`` (the extent, :mod:`linebackend.extent`, as in the map), ``position_sigma_m``
    ``(n,)`` the perpendicular position σ (poses held fixed; NaN if unknown), ``tangent_sigma``
    the largest σ of a map's 4×4 covariance (NaN if none), ``quality`` ``(n,)`` ``"good"`` or
    ``"weak"`` (:class:`linebackend.map_io.MapLine`), ``in_graph`` ``(n,)`` whether the line is
    a landmark of the graph (else a line-only estimate at fixed poses).
    """

    line_ids: np.ndarray
    directions: np.ndarray
    moments: np.ndarray
    endpoints_world: np.ndarray
    position_sigma_m: np.ndarray
    tangent_sigma: np.ndarray
    quality: np.ndarray
    in_graph: np.ndarray

    @staticmethod
    def empty() -> LandmarkSnapshot:
        """Return a snapshot without lines."""
        return LandmarkSnapshot(
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros((0, 2, 3)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, dtype=object),
            np.zeros(0, dtype=bool),
        )

    @property
    def weak(self) -> np.ndarray:
        """``(n,)`` bool: the lines flagged weak."""
        return np.array([q == WEAK for q in self.quality], dtype=bool)

    def labels(self) -> list[str]:
        """:func:`line_label` of every line."""
        return [
            line_label(j, q, g)
            for j, q, g in zip(self.line_ids.tolist(), self.quality, self.in_graph, strict=True)
        ]


@dataclass(frozen=True, eq=False)
class MapSnapshot:
    """Poses and lines at one instant (a frame of the replay or an iteration of LM)."""

    frames: np.ndarray
    world_T_camera: tuple[gtsam.Pose3, ...]
    landmarks: LandmarkSnapshot
    reprojection_rmse_px: float = math.nan
    active_observations: int = 0
    lines_without_extent: int = 0
    #: ``(k, 3)`` camera centres and ``(k, 3, 3)`` rotations, when given as arrays instead of
    #: ``world_T_camera`` (the incremental replay: no ``Pose3`` objects per frame)
    positions: np.ndarray | None = None
    rotations: np.ndarray | None = None

    @property
    def positions_world(self) -> np.ndarray:
        """``(k, 3)`` camera centres."""
        if self.positions is not None:
            return self.positions
        if not self.world_T_camera:
            return np.zeros((0, 3))
        return np.array([np.asarray(p.translation(), dtype=float) for p in self.world_T_camera])

    @property
    def rotations_world(self) -> np.ndarray:
        """``(k, 3, 3)`` camera rotations ``world_R_camera``."""
        if self.rotations is not None:
            return self.rotations
        if not self.world_T_camera:
            return np.zeros((0, 3, 3))
        return np.array([p.rotation().matrix() for p in self.world_T_camera])


def map_extents(
    builder: GraphBuilder, entries: Sequence[tuple[Track, LineEstimate]], values: gtsam.Values
) -> list[np.ndarray | None]:
    """``(2, 3)`` extents of lines from the views their estimates use, exactly as in the map.

    The pipeline's own rule (:mod:`linebackend.extent` in one pass, steeper rays for weak
    lines, the map's fallbacks; ``None`` for a weak line whose views disagree along it, which
    the map leaves out). It is module-private in :mod:`linebackend.pipeline`; it is called,
    not copied, so that the recording cannot drift from the map.
    """
    return pipeline_extents(builder, list(entries), values)


def snapshot_from_values(
    builder: GraphBuilder,
    values: gtsam.Values,
    line_only: Mapping[int, LineEstimate] | None = None,
    *,
    final: bool = False,
) -> MapSnapshot:
    """Poses and lines of ``builder``'s graph at ``values`` (an iSAM2 or LM estimate).

    The landmarks are :meth:`GraphBuilder.line_estimate` at ``values`` (a landmark with fewer
    than 2 active observations is not drawn, as in the map), with its quality flag;
    ``line_only`` adds the line-only estimates of the other tracks
    (:meth:`GraphBuilder.line_only_estimates`, made once after the final convergence, as the
    pipeline does). Extents as the map's (:func:`map_extents`). ``final``: ``values`` is the
    converged estimate, and the flags are the map's (with the linearisation check); else
    the gates' alone (``GraphBuilder.line_estimate(check_linearisation=False)``).
    """
    frames = [f for f in builder.frames if values.exists(pose_key(f))]
    poses = {f: values.atPose3(pose_key(f)) for f in frames}
    entries: list[tuple[Track, LineEstimate, bool]] = []
    pairs: list[tuple[int, int]] = []
    not_drawn = 0
    for line_id in builder.landmarks():
        if not values.exists(line_u_key(line_id)) or not values.exists(line_w_key(line_id)):
            continue
        track = builder.tracks[line_id]
        pairs.extend(
            (line_id, obs)
            for obs in track.observations_in(ObservationState.ACTIVE)
            if track.frames[obs] in poses
        )
        line = builder.line_estimate(line_id, values, check_linearisation=final)
        if line is None or not all(track.frames[k] in poses for k in line.observations):
            not_drawn += 1
            continue
        entries.append((track, line, True))
    for line_id, line in sorted((line_only or {}).items()):
        entries.append((builder.tracks[line_id], line, False))
    extents = map_extents(builder, [(t, ln) for t, ln, _ in entries], values)
    kept = [
        (entry, extent)
        for entry, extent in zip(entries, extents, strict=True)
        if extent is not None
        and np.all(np.isfinite(entry[1].d))
        and np.all(np.isfinite(entry[1].m))
        and np.all(np.isfinite(extent))
    ]
    not_drawn += len(entries) - len(kept)
    rmse = math.nan
    if pairs:
        squared = builder.squared_errors_px(pairs, values)
        rmse = float(np.sqrt(np.sum(squared) / (2 * len(pairs))))
    if kept:
        sigmas = [line.uncertainty.position_sigma_m for (_, line, _), _ in kept]
        landmarks = LandmarkSnapshot(
            np.array([track.line_id for (track, _, _), _ in kept], dtype=np.int64),
            np.array([line.d for (_, line, _), _ in kept], dtype=float),
            np.array([line.m for (_, line, _), _ in kept], dtype=float),
            np.array([extent for _, extent in kept], dtype=float),
            np.array([s if math.isfinite(s) else math.nan for s in sigmas], dtype=float),
            np.full(len(kept), math.nan),
            np.array([line.quality for (_, line, _), _ in kept], dtype=object),
            np.array([in_graph for (_, _, in_graph), _ in kept], dtype=bool),
        )
    else:
        landmarks = LandmarkSnapshot.empty()
    return MapSnapshot(
        frames=np.array(frames, dtype=np.int64),
        world_T_camera=tuple(poses[f] for f in frames),
        landmarks=landmarks,
        reprojection_rmse_px=rmse,
        active_observations=len(pairs),
        lines_without_extent=not_drawn,
    )


def snapshot_from_map(line_map: LineMap) -> MapSnapshot:
    """Poses and lines of a :class:`LineMap` (lines without a finite extent are left out)."""
    poses = sorted(line_map.poses, key=lambda p: p.frame)
    lines = [ln for ln in line_map.lines if np.all(np.isfinite(ln.endpoints_world))]
    if lines:
        tangent = np.array(
            [
                math.sqrt(max(float(np.linalg.eigvalsh(ln.covariance)[-1]), 0.0))
                if ln.covariance is not None and np.all(np.isfinite(ln.covariance))
                else math.nan
                for ln in lines
            ]
        )
        landmarks = LandmarkSnapshot(
            np.array([ln.id for ln in lines], dtype=np.int64),
            np.array([ln.direction for ln in lines], dtype=float),
            np.array([ln.moment for ln in lines], dtype=float),
            np.array([ln.endpoints_world for ln in lines], dtype=float),
            np.full(len(lines), math.nan),
            tangent,
            np.array([WEAK if ln.quality == WEAK else GOOD for ln in lines], dtype=object),
            np.array([bool(ln.in_graph) for ln in lines], dtype=bool),
        )
    else:
        landmarks = LandmarkSnapshot.empty()
    rmse = line_map.stats.get("reprojection_rmse_px") if isinstance(line_map.stats, dict) else None
    return MapSnapshot(
        frames=np.array([p.frame for p in poses], dtype=np.int64),
        world_T_camera=tuple(p.world_T_camera for p in poses),
        landmarks=landmarks,
        reprojection_rmse_px=math.nan if rmse is None else float(rmse),
        lines_without_extent=len(line_map.lines) - len(lines),
    )


def groundtruth_alignment(snapshot: MapSnapshot, groundtruth: GroundTruth) -> tuple[np.ndarray,
                                                                                   Alignment]:
    """Return the ATE alignment of :func:`linebackend.evaluation.align_to_groundtruth`, on arrays.

    Returns the indices (into ``snapshot.frames``) of the frames with a true pose and the
    alignment ``gt_T_est`` (Umeyama on the centres, the chordal rotation mean when the true
    centres are nearly collinear; identity without common frames): the same rule, without a
    ``Pose3`` per frame.
    """
    last = _ALIGNMENT_CACHE.get("last")
    if last is not None and last[0] is snapshot and last[1] is groundtruth:
        return last[2]  # the colours and the accuracy plots of one snapshot: aligned once
    result = _groundtruth_alignment(snapshot, groundtruth)
    _ALIGNMENT_CACHE["last"] = (snapshot, groundtruth, result)
    return result


_ALIGNMENT_CACHE: dict[str, tuple] = {}


def _groundtruth_alignment(snapshot: MapSnapshot, groundtruth: GroundTruth) -> tuple[
        np.ndarray, Alignment]:
    _groundtruth_positions(groundtruth, np.zeros(0, dtype=np.int64))
    true_frames = _GT_CACHE[id(groundtruth)][3]
    where = np.searchsorted(true_frames, snapshot.frames)
    where = np.minimum(where, max(len(true_frames) - 1, 0))
    found = (true_frames[where] == snapshot.frames) if len(true_frames) else np.zeros(
        len(snapshot.frames), dtype=bool)
    matched = np.flatnonzero(found).astype(np.int64)
    if not len(matched):
        return matched, Alignment(np.eye(3), np.zeros(3))
    order = np.argsort(snapshot.frames[matched], kind="stable")
    matched = matched[order]
    est = snapshot.positions_world[matched]
    gt = _groundtruth_positions(groundtruth, snapshot.frames[matched])
    singular = np.linalg.svd(gt - gt.mean(axis=0), compute_uv=False)
    if len(matched) >= 3 and singular[1] > COLLINEAR_RATIO * singular[0]:
        return matched, umeyama_alignment(est, gt)
    gt_rotations = np.array(
        [groundtruth.poses[int(f)].rotation().matrix() for f in snapshot.frames[matched]]
    )
    return matched, rotation_average_alignment(
        snapshot.rotations_world[matched], gt_rotations, est, gt
    )


def _groundtruth_positions(groundtruth: GroundTruth, frames: np.ndarray) -> np.ndarray:
    """``(k, 3)`` true camera centres of ``frames`` (cached on the ground truth object)."""
    cache = _GT_CACHE.get(id(groundtruth))
    if cache is None or cache[0] is not groundtruth:
        positions = {int(f): np.asarray(p.translation(), dtype=float)
                     for f, p in groundtruth.poses.items()}
        lines = {int(j): (0.5 * (np.asarray(s[0], float) + np.asarray(s[1], float)),
                          np.asarray(s[1], float) - np.asarray(s[0], float))
                 for j, s in groundtruth.lines.items()}
        true_frames = np.array(sorted(positions), dtype=np.int64)
        table = np.array([positions[int(f)] for f in true_frames], dtype=float).reshape(-1, 3)
        cache = _GT_CACHE[id(groundtruth)] = (groundtruth, positions, lines, true_frames, table)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if not len(frames):
        return np.zeros((0, 3))
    where = np.searchsorted(cache[3], frames)
    if np.any(where >= len(cache[3])) or np.any(cache[3][np.minimum(where, len(cache[3]) - 1)]
                                                 != frames):
        raise KeyError("a frame without a true pose")
    return cache[4][where]


def _groundtruth_lines(groundtruth: GroundTruth) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{id: (midpoint, q − p)}`` of the true segments (cached with the positions)."""
    _groundtruth_positions(groundtruth, np.zeros(0, dtype=np.int64))
    return _GT_CACHE[id(groundtruth)][2]


_GT_CACHE: dict[int, tuple[GroundTruth, dict, dict, np.ndarray, np.ndarray]] = {}


def _aligned_line_errors(
    lm: LandmarkSnapshot, groundtruth: GroundTruth, alignment: Alignment
) -> tuple[np.ndarray, np.ndarray]:
    """Per line of ``lm``: angle (deg) and distance (m) of the true midpoint, NaN without truth.

    :func:`linebackend.evaluation.line_errors` vectorised (same formulas: the estimate mapped
    by ``alignment``, ``atan2(|a × b|, |a · b|)``, ``|x × d̂ − m̂|``).
    """
    last = _ALIGNMENT_CACHE.get("errors")
    if (last is not None and last[0] is lm and last[1] is groundtruth
            and last[2] is alignment):
        # the colours and the accuracy plots of one snapshot: made once (copies returned)
        return last[3][0].copy(), last[3][1].copy()
    result = _line_errors_of(lm, groundtruth, alignment)
    _ALIGNMENT_CACHE["errors"] = (lm, groundtruth, alignment, result)
    return result[0].copy(), result[1].copy()


def _line_errors_of(
    lm: LandmarkSnapshot, groundtruth: GroundTruth, alignment: Alignment
) -> tuple[np.ndarray, np.ndarray]:
    n = len(lm.line_ids)
    angles, distances = np.full(n, math.nan), np.full(n, math.nan)
    truth = _groundtruth_lines(groundtruth)
    rows = [k for k, j in enumerate(lm.line_ids.tolist()) if int(j) in truth]
    if not rows:
        return angles, distances
    mids = np.array([truth[int(lm.line_ids[k])][0] for k in rows])
    true_d = np.array([truth[int(lm.line_ids[k])][1] for k in rows])
    rotation, translation = alignment.rotation, alignment.translation
    d = lm.directions[rows] @ rotation.T
    m = lm.moments[rows] @ rotation.T + np.cross(translation, d)
    a = d / np.linalg.norm(d, axis=1, keepdims=True)
    b = true_d / np.linalg.norm(true_d, axis=1, keepdims=True)
    angles[rows] = np.degrees(
        np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.abs(np.einsum("ij,ij->i", a, b)))
    )
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    distances[rows] = np.linalg.norm(np.cross(mids, d / norm) - m / norm, axis=1)
    return angles, distances


def accuracy_metrics(snapshot: MapSnapshot, groundtruth: GroundTruth) -> tuple[float, float,
                                                                              float]:
    """ATE RMSE (m), median line angle (deg), median line distance (m) of ``snapshot``.

    The values of :func:`linebackend.evaluation.evaluate` (``ate_rmse_m``,
    ``line_angle_deg_median``, ``line_dist_m_median``) on the snapshot's poses and lines,
    computed on arrays in O(frames + lines) numpy (``evaluate`` also makes the RPE, a Python
    loop over the frames: too slow for every frame of a long replay).
    """
    matched, alignment = groundtruth_alignment(snapshot, groundtruth)
    if len(matched):
        est = snapshot.positions_world[matched]
        gt = _groundtruth_positions(groundtruth, snapshot.frames[matched])
        residual = np.linalg.norm(alignment.apply_point(est) - gt, axis=1)
        ate = float(np.sqrt(np.mean(residual**2)))
    else:
        ate = math.nan
    angles, distances = _aligned_line_errors(snapshot.landmarks, groundtruth, alignment)
    angles, distances = angles[np.isfinite(angles)], distances[np.isfinite(distances)]
    angle = float(np.percentile(angles, 50)) if len(angles) else math.nan
    distance = float(np.percentile(distances, 50)) if len(distances) else math.nan
    return ate, angle, distance


def line_errors_m(snapshot: MapSnapshot, groundtruth: GroundTruth) -> np.ndarray:
    """Per landmark of ``snapshot``: distance (m) of the true segment's midpoint to the line.

    The estimate is first aligned onto the truth (:func:`groundtruth_alignment`: the
    evaluation's ATE alignment, SE(3) Umeyama on the matched camera centres), as in
    :mod:`linebackend.evaluation`; lines without a true counterpart get NaN.
    """
    lm = snapshot.landmarks
    matched, alignment = groundtruth_alignment(snapshot, groundtruth)
    if not len(matched) or len(lm.line_ids) == 0:
        return np.full(len(lm.line_ids), math.nan)
    return _aligned_line_errors(lm, groundtruth, alignment)[1]


def line_colour_values(
    snapshot: MapSnapshot, colouring: LineColouring, groundtruth: GroundTruth | None
) -> tuple[np.ndarray, float]:
    """Return the quantity each landmark's colour shows and its full scale (``ramp_colours``)."""
    lm = snapshot.landmarks
    if colouring is LineColouring.ERROR and groundtruth is not None:
        return line_errors_m(snapshot, groundtruth), ERROR_FULL_SCALE_M
    if np.any(np.isfinite(lm.position_sigma_m)):
        return lm.position_sigma_m, UNCERTAINTY_FULL_SCALE_M
    return lm.tangent_sigma, TANGENT_SIGMA_FULL_SCALE


def line_colours(
    snapshot: MapSnapshot, colouring: LineColouring, groundtruth: GroundTruth | None
) -> np.ndarray:
    """``(n, 3)`` uint8 colours of the landmarks of ``snapshot``."""
    return ramp_colours(*line_colour_values(snapshot, colouring, groundtruth))


# --------------------------------------------------------------------------- image content


@dataclass(frozen=True, eq=False)
class FrameImage:
    """2-D content of one frame (pixels in the log's convention, before the +0.5 shift).

    Each array is ``(n, 4)`` ``[x1, y1, x2, y2]``; ``reprojection_ids`` are the line ids of
    the rows of ``reprojections_px``, ``reprojection_labels`` their :func:`line_label`,
    ``reprojection_weak`` whether the line is weak.
    """

    inliers_px: np.ndarray
    outliers_px: np.ndarray
    unused_px: np.ndarray
    reprojections_px: np.ndarray
    reprojection_ids: np.ndarray
    duplicates_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    reprojection_labels: tuple[str, ...] = ()
    reprojection_weak: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


def image_line(
    K: np.ndarray,
    world_T_camera: gtsam.Pose3,
    d: np.ndarray,
    m: np.ndarray,  # noqa: N803
) -> np.ndarray:
    """Homogeneous image line ``l ∝ K⁻ᵀ m_c`` (pixels, log convention), ``m_c = Rᵀ(m − t × d)``."""
    matrix = world_T_camera.matrix()
    rotation, t = matrix[:3, :3], matrix[:3, 3]
    m_camera = rotation.T @ (np.asarray(m, float) - np.cross(t, np.asarray(d, float)))
    return np.linalg.solve(K.T, m_camera)


def foot_points(line: np.ndarray, segment_px: np.ndarray) -> np.ndarray | None:
    """Feet ``[x1, y1, x2, y2]`` of a segment's endpoints on the image line, or ``None``."""
    norm2 = float(line[0] ** 2 + line[1] ** 2)
    if not math.isfinite(norm2) or norm2 < 1e-300:
        return None
    out = []
    for x, y in (segment_px[:2], segment_px[2:]):
        s = (line[0] * x + line[1] * y + line[2]) / norm2
        out.extend([x - s * line[0], y - s * line[1]])
    result = np.array(out)
    return result if np.all(np.isfinite(result)) else None


def observation_index(track: Track, frame: int, row: int) -> int | None:
    """Index of the observation of ``track`` at (``frame``, file ``row``), or ``None``.

    The observations of one frame are consecutive (added together), and those of the current
    or last frame at the end: the search runs back from the end and stops past the frame's.
    """
    inside = False
    for k in range(len(track) - 1, -1, -1):
        if track.frames[k] == frame:
            inside = True
            if track.rows[k] == row:
                return k
        elif inside:
            break
    return None


def frame_image(
    builder: GraphBuilder,
    frame: Frame,
    values: gtsam.Values,
    snapshot: MapSnapshot | None = None,
) -> FrameImage:
    """Classify the segments of ``frame`` by the state of their observation, reproject lines.

    Each segment is the observation (frame, row) of its track (``Track.rows``; several
    segments of one id in a frame are several observations): ``ACTIVE`` → inliers, ``REMOVED``
    / ``REJECTED`` → outliers, ``DUPLICATE`` → duplicates; ``PENDING``, unassociated and
    skipped segments (far outside the image) → unused. Every segment of a track drawn in
    ``snapshot`` (default: :func:`snapshot_from_values` at ``values``) gets a reprojection:
    the line projected with the frame's pose in ``values``, between the feet of the segment's
    endpoints.
    """
    if snapshot is None:
        snapshot = snapshot_from_values(builder, values)
    f = int(frame.frame)
    classes: dict[str, list] = {"inliers": [], "outliers": [], "duplicates": [], "unused": []}
    reprojections, ids, labels, weak = [], [], [], []
    candidates: list[tuple[int, np.ndarray, int]] = []
    pose = values.atPose3(pose_key(f)) if values.exists(pose_key(f)) else None
    lm = snapshot.landmarks
    drawn = {int(j): k for k, j in enumerate(lm.line_ids.tolist())}
    line_labels = lm.labels()
    is_weak = lm.weak
    rows = getattr(frame, "rows", None)
    for index, (track_id, segment) in enumerate(
        zip(frame.track_ids.tolist(), frame.segments_px, strict=True)
    ):
        track_id = int(track_id)
        track = builder.tracks.get(track_id) if track_id != UNASSOCIATED_TRACK_ID else None
        row = index if rows is None else int(rows[index])
        obs = observation_index(track, f, row) if track is not None else None
        state = track.states[obs] if obs is not None else None
        if state is ObservationState.ACTIVE:
            classes["inliers"].append(segment)
        elif state in (ObservationState.REMOVED, ObservationState.REJECTED):
            classes["outliers"].append(segment)
        elif state is ObservationState.DUPLICATE:
            classes["duplicates"].append(segment)
        else:
            classes["unused"].append(segment)
        k = drawn.get(track_id)
        if pose is None or obs is None or k is None:
            continue
        candidates.append((k, segment, track_id))
    if candidates:
        # image_line and foot_points of every candidate in one array pass
        rows_k = np.array([k for k, _, _ in candidates], dtype=np.int64)
        segs = np.array([seg for _, seg, _ in candidates], dtype=float).reshape(-1, 4)
        matrix = pose.matrix()
        rotation, t = matrix[:3, :3], matrix[:3, 3]
        d, m = lm.directions[rows_k], lm.moments[rows_k]
        m_camera = (np.asarray(m, float) - np.cross(t, np.asarray(d, float))) @ rotation
        image_lines = np.linalg.solve(builder.K.T, m_camera.T).T
        norm2 = image_lines[:, 0] ** 2 + image_lines[:, 1] ** 2
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            ok = np.isfinite(norm2) & (norm2 >= 1e-300)
            safe = np.where(ok, norm2, 1.0)
            feet = np.empty_like(segs)
            for c in (0, 2):
                x, y = segs[:, c], segs[:, c + 1]
                s = (image_lines[:, 0] * x + image_lines[:, 1] * y + image_lines[:, 2]) / safe
                feet[:, c] = x - s * image_lines[:, 0]
                feet[:, c + 1] = y - s * image_lines[:, 1]
        ok &= np.all(np.isfinite(feet), axis=1)
        for i in np.flatnonzero(ok).tolist():
            k = int(rows_k[i])
            reprojections.append(feet[i])
            ids.append(candidates[i][2])
            labels.append(line_labels[k])
            weak.append(bool(is_weak[k]))

    def as_rows(items: list) -> np.ndarray:
        return np.array(items, dtype=float).reshape(-1, 4)

    return FrameImage(
        as_rows(classes["inliers"]),
        as_rows(classes["outliers"]),
        as_rows(classes["unused"]),
        as_rows(reprojections),
        np.array(ids, dtype=np.int64),
        duplicates_px=as_rows(classes["duplicates"]),
        reprojection_labels=tuple(labels),
        reprojection_weak=np.array(weak, dtype=bool),
    )


# --------------------------------------------------------------------------- change logging


@dataclass(frozen=True)
class Thresholds:
    """What counts as a change worth logging again (the recording's visible threshold).

    ``position_m``: a line is logged again when an end of its strip, a trajectory chunk when
    one of its points, moved by more than this since it was last logged; ``colour_step``: a
    line is logged again when its colour's quantity (error or σ) moved by more than this
    fraction of the colour scale. Both 0 (the default, :data:`EXACT`): any change at all.
    Labels (quality flag, kind), entity changes, new and removed lines are always logged.
    """

    position_m: float = 0.0
    colour_step: float = 0.0

    @staticmethod
    def visible(position_m: float | None = None) -> Thresholds:
        """Return the replay's visible threshold (:data:`VISIBLE_THRESHOLD_M`, colours by 5 %)."""
        position_m = VISIBLE_THRESHOLD_M if position_m is None else float(position_m)
        if position_m < 0 or not math.isfinite(position_m):
            raise LineBackendError(f"the visible threshold must be ≥ 0 m, got {position_m}")
        return Thresholds(position_m, VISIBLE_COLOUR_STEP if position_m > 0 else 0.0)


#: Any change is logged (batch iterations, ``refine --rrd``, the replay's last step).
EXACT = Thresholds()
#: The iSAM2 replay's visible threshold (m): a line's strip or a trajectory chunk is logged
#: again once some end / point moved by more than this since it was last logged.
VISIBLE_THRESHOLD_M = 0.005
#: ... and a line's colour once its quantity moved by more than this fraction of the scale.
VISIBLE_COLOUR_STEP = 0.05
#: Plot points of the frame timeline buffered per plot before they are sent as one column
#: (when only saving a file; a viewer gets every point as it is made).
SCALAR_COLUMN_ROWS = 512
#: Camera centres per trajectory chunk entity (``world/trajectory/<name>/<c>``).
TRAJECTORY_CHUNK_POSES = 64
#: Line ids per line bucket entity (``world/lines/<class>/<id // LINE_BUCKET_IDS>``).
LINE_BUCKET_IDS = 32


def line_bucket(entity: str, line_id: int) -> str:
    """Return the entity of line ``line_id`` in class ``entity``: ``<entity>/<id // 32>``."""
    return f"{entity}/{int(line_id) // LINE_BUCKET_IDS}"


def trajectory_chunk(entity: str, chunk: int) -> str:
    """Chunk ``chunk`` of a trajectory: centres ``64 c`` to ``64 (c + 1)`` (shared end)."""
    return f"{entity}/{int(chunk)}"


@dataclass(frozen=True, eq=False)
class DrawnLine:
    """A line as drawn: class entity, ``(2, 3)`` strip, colour, ramp fraction, label, radius.

    ``ramp`` is the colour's quantity as a fraction of its full scale (clipped to [0, 1]; NaN
    when the colour is not a ramp: unknown, or weak lines' violet).
    """

    entity: str
    strip: np.ndarray
    colour: tuple[int, int, int]
    ramp: float
    label: str
    radius: float

    def differs(self, other: DrawnLine, thresholds: Thresholds) -> bool:
        """Whether ``other`` (the same line, same entity and label) must be logged again."""
        if thresholds.position_m <= 0:
            if not np.array_equal(self.strip, other.strip):
                return True
        elif float(np.max(np.abs(self.strip - other.strip))) > thresholds.position_m:
            return True
        if math.isnan(self.ramp) or math.isnan(other.ramp):
            return not (math.isnan(self.ramp) and math.isnan(other.ramp)) or (
                self.colour != other.colour)
        if thresholds.colour_step <= 0:
            return self.colour != other.colour
        return abs(self.ramp - other.ramp) > thresholds.colour_step


def drawn_lines_of(
    snapshot: MapSnapshot, colouring: LineColouring, groundtruth: GroundTruth | None
) -> dict[int, DrawnLine]:
    """``{id: DrawnLine}`` of a snapshot's lines: entity by quality flag, colours, labels."""
    lm = snapshot.landmarks
    if not len(lm.line_ids):
        return {}
    values, full_scale = line_colour_values(snapshot, colouring, groundtruth)
    colours = ramp_colours(values, full_scale)
    ramps = np.clip(np.asarray(values, dtype=float) / full_scale, 0.0, 1.0)
    out = {}
    colour_rows = [tuple(c) for c in colours.tolist()]
    ramp_list = ramps.tolist()
    ends = lm.endpoints_world
    for k, (line_id, quality, in_graph) in enumerate(
        zip(lm.line_ids.tolist(), lm.quality, lm.in_graph.tolist(), strict=True)
    ):
        if quality == WEAK:
            entity, radius, colour, ramp = LINES_WEAK, RADIUS_THIN, COLOUR_WEAK, math.nan
        else:
            entity = LINES_ESTIMATE if in_graph else LINES_LINE_ONLY
            radius = RADIUS_LANDMARK if in_graph else RADIUS_THIN
            colour, ramp = colour_rows[k], ramp_list[k]
        out[line_id] = DrawnLine(entity, ends[k], colour, ramp,
                                 f"{line_id} {quality} {line_kind(in_graph)}", radius)
    return out


class _LineLogger:
    """Lines in buckets of 32 ids per class entity, a bucket logged again only when changed.

    What the viewer shows at a time is, per bucket, its latest row (Rerun's latest-at): the
    lines of that bucket as last logged, or nothing after an ``rr.Clear``. A bucket is logged
    again (with the current state of all its lines) when one of its lines is new, removed,
    changes class or label, or differs from what was logged beyond the thresholds; a bucket
    left empty is cleared. Buckets, not one entity per line: an update is a few hundred bytes
    for the lines that changed together (neighbouring ids are seen together), and the viewer
    keeps a few dozen entities, not thousands.
    """

    def __init__(self, recorder: RerunRecorder) -> None:
        self._recorder = recorder
        self.logged: dict[int, DrawnLine] = {}

    def update(self, lines: Mapping[int, DrawnLine], thresholds: Thresholds) -> int:
        dirty: set[str] = set()
        same: list[tuple[int, DrawnLine, DrawnLine]] = []
        for line_id, new in lines.items():
            old = self.logged.get(line_id)
            if old is None:
                dirty.add(line_bucket(new.entity, line_id))
            elif old.entity != new.entity or old.label != new.label:
                dirty.add(line_bucket(old.entity, line_id))
                dirty.add(line_bucket(new.entity, line_id))
            elif old is not new:
                same.append((line_id, old, new))
        for line_id, new in self._moved(same, thresholds):
            dirty.add(line_bucket(new.entity, line_id))
        for line_id in [j for j in self.logged if j not in lines]:
            dirty.add(line_bucket(self.logged.pop(line_id).entity, line_id))
        return self._log(lines, dirty)

    @staticmethod
    def _moved(same, thresholds: Thresholds):
        """Return the ``(id, new)`` of ``same`` whose new line differs from the logged one.

        One array pass over the strips and ramps (a per-line ``differs`` was 5 µs × lines per
        frame); lines whose colour is not a ramp take ``differs`` itself.
        """
        if not same:
            return []
        old_strips = np.array([old.strip for _, old, _ in same], dtype=float)
        new_strips = np.array([new.strip for _, _, new in same], dtype=float)
        gap = np.abs(new_strips - old_strips).reshape(len(same), -1).max(axis=1)
        # as DrawnLine.differs: exact, any change (NaN included); else beyond the threshold
        moved = gap > thresholds.position_m if thresholds.position_m > 0 else ~(gap == 0)
        old_ramp = np.array([old.ramp for _, old, _ in same], dtype=float)
        new_ramp = np.array([new.ramp for _, _, new in same], dtype=float)
        plain = np.isnan(old_ramp) | np.isnan(new_ramp)
        if thresholds.colour_step > 0:
            with np.errstate(invalid="ignore"):
                moved |= ~plain & (np.abs(new_ramp - old_ramp) > thresholds.colour_step)
            exact_colour = plain
        else:
            exact_colour = np.ones(len(same), dtype=bool)
        out = []
        for k in np.flatnonzero(~moved & exact_colour).tolist():
            _, old, new = same[k]
            if old.differs(new, thresholds):
                moved[k] = True
        for k in np.flatnonzero(moved).tolist():
            out.append((same[k][0], same[k][2]))
        return out

    def _log(self, lines: Mapping[int, DrawnLine], dirty: set[str]) -> int:
        rr, rec = self._recorder._rr, self._recorder.rec
        if not dirty:
            return 0
        content: dict[str, list[tuple[int, DrawnLine]]] = defaultdict(list)
        for line_id, new in lines.items():
            bucket = line_bucket(new.entity, line_id)
            if bucket in dirty:
                content[bucket].append((line_id, new))
        for bucket in sorted(dirty):
            members = sorted(content.get(bucket, []), key=lambda item: item[0])
            if not members:
                rec.log(bucket, rr.Clear(recursive=False))
                continue
            # numpy arrays, not lists of rows: Rerun converts them in one go (0.27 ms against
            # 0.87 ms per bucket of 20 lines)
            rec.log(
                bucket,
                rr.LineStrips3D(
                    np.array([line.strip for _, line in members], dtype=np.float32),
                    colors=np.array([line.colour for _, line in members], dtype=np.uint8),
                    labels=[line.label for _, line in members],
                    show_labels=False,
                    radii=rr.Radius.ui_points(members[0][1].radius),
                ),
            )
            for line_id, line in members:
                self.logged[line_id] = line
        return len(dirty)


class _StripLogger:
    """A polyline that grows (a trajectory) as chunks of 64 centres, each logged when changed.

    Chunk ``c`` holds the points ``64 c`` … ``64 (c + 1)`` (the last point is the next
    chunk's first, so the chunks join). A chunk is logged again when it grew or one of its
    points moved by more than the threshold since it was last logged; at a growth of one
    point per frame that is the last chunk only, so the recording grows by O(64) points per
    frame, not by the whole trajectory. A single point is drawn as a degenerate strip.
    """

    def __init__(self, recorder: RerunRecorder, entity: str, colour: tuple[int, int, int]):
        self._recorder = recorder
        self.entity = entity
        self.colour = colour
        self.logged = np.zeros((0, 3))
        self.chunks = 0

    def update(self, positions: np.ndarray, thresholds: Thresholds) -> int:
        size = TRAJECTORY_CHUNK_POSES
        n, old = len(positions), len(self.logged)
        common = min(n, old)
        gap = np.abs(positions[:common] - self.logged[:common]).max(axis=1, initial=0.0)
        moved = np.flatnonzero(gap > thresholds.position_m if thresholds.position_m > 0
                               else gap != 0)
        if n != old:  # grown (or shrunk): the points from the old end on
            moved = np.concatenate([moved, np.arange(max(common - 1, 0), n)])
        chunks = max(-(-(n - 1) // size), 1) if n else 0
        dirty = set((moved // size).tolist())
        dirty |= set((moved[(moved % size == 0) & (moved > 0)] // size - 1).tolist())
        dirty = {c for c in dirty if c < chunks}
        rr, rec = self._recorder._rr, self._recorder.rec
        for c in sorted(dirty):
            part = positions[c * size: min(c * size + size + 1, n)]
            if len(part) == 1:
                part = np.vstack([part, part])
            rec.log(trajectory_chunk(self.entity, c),
                    rr.LineStrips3D(part[None].astype(np.float32),
                                    colors=np.array([self.colour], dtype=np.uint8)))
        for c in range(chunks, self.chunks):
            rec.log(trajectory_chunk(self.entity, c), rr.Clear(recursive=False))
        self.logged = positions.copy()
        self.chunks = chunks
        return len(dirty)


# --------------------------------------------------------------------------- the recorder


def viewer_available() -> bool:
    """Whether a native viewer could start here: a ``rerun`` executable and a display."""
    if shutil.which("rerun") is None:
        return False
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def default_blueprint(with_groundtruth: bool, iterations: bool = False) -> Any:
    """3-D view, image view and plots (one time-series view per quantity)."""
    import rerun.blueprint as rrb

    names = ["reprojection_rmse_px", "landmarks", "weak_lines"]
    names += ["cost"] if iterations else ["outliers", "update_ms"]
    if with_groundtruth:
        names += ["ate_m", "line_angle_deg", "line_distance_m"]
    plots = [rrb.TimeSeriesView(origin=f"{PLOTS}/{n}", name=PLOT_NAMES[n][0]) for n in names]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin=WORLD, name="3D map"),
                rrb.Spatial2DView(origin=IMAGE, name="current frame"),
                row_shares=[3, 2],
            ),
            rrb.Grid(*plots, name="plots"),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


class RerunRecorder:
    """A Rerun recording saved atomically (and optionally streamed to a spawned viewer).

    Data goes to a temporary ``.rrd`` in the target's directory, which replaces the target
    (:func:`os.replace`) on :meth:`close`; on an error the temporary file is removed and an
    existing target is left untouched. Use as a context manager.

    Parameters
    ----------
    rrd_path
        Where the recording is saved; ``None`` only with a spawned viewer.
    spawn
        Try to open a viewer (``rr.spawn``); when none can start, only save and say so in
        :attr:`messages` (and on stderr).
    blueprint
        The default blueprint.
    fallback_path
        Where to save when ``spawn`` fails and ``rrd_path`` is ``None``.
    """

    def __init__(
        self,
        rrd_path: str | os.PathLike | None,
        spawn: bool = False,
        blueprint: Any = None,
        fallback_path: str | os.PathLike = "linebackend.rrd",
        recording_id: str | None = None,
    ) -> None:
        import rerun as rr

        self._rr = rr
        self.messages: list[str] = []
        self._strip_loggers: dict[str, _StripLogger] = {}
        self._line_logger = _LineLogger(self)
        #: image entities whose last row is a Clear on the current timeline (not cleared again)
        self._image_cleared: set[str] = set()
        self._last_frame: int | None = None
        self._stamp: float | None = None
        #: plot points of the frame timeline not sent yet: {name: [(frame, stamp, value)]}
        #: (a file only: sent as columns, one call per plot, instead of one log per point)
        self._scalar_rows: dict[str, list[tuple[int, float | None, float]]] = defaultdict(list)
        self._buffer_scalars = not spawn
        self.spawned = False
        # A file alone needs no low latency: rows are batched into chunks for 5 s (each chunk
        # costs its own schema in the file: at the default 0.2 s tick, most of a replay's bytes)
        batcher = None if spawn else rr.ChunkBatcherConfig(flush_tick=FILE_FLUSH_TICK_S)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id,
                                      batcher_config=batcher)
        sinks = []
        if spawn:
            if viewer_available():
                try:
                    self.rec.spawn(connect=False, default_blueprint=blueprint)
                    sinks.append(rr.GrpcSink())
                    self.spawned = True
                except Exception as exc:  # noqa: BLE001 - any failure means: no viewer
                    self._say(f"could not start a Rerun viewer ({exc})")
            else:
                self._say("no display or no 'rerun' executable: cannot start a viewer")
            if not self.spawned and rrd_path is None:
                rrd_path = fallback_path
        if rrd_path is None and not self.spawned:
            raise LineBackendError("a recording needs an .rrd path or a viewer (--rrd/--spawn)")
        self.path = None if rrd_path is None else Path(rrd_path)
        self._tmp: Path | None = None
        if self.path is not None:
            directory = self.path.parent if str(self.path.parent) else Path(".")
            if not directory.is_dir():
                raise LineBackendError(f"{self.path}: directory {directory} does not exist")
            self._tmp = directory / f".{self.path.name}.{os.getpid()}.{time.time_ns()}.tmp"
            sinks.append(rr.FileSink(str(self._tmp)))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        if self.path is not None and not self.spawned and spawn:
            self._say(f"saving the recording to {self.path} instead")
        self._blueprint = blueprint
        self._logged = False
        #: set once another process writes this recording (:meth:`hand_over`)
        self.handed_over = False

    def can_hand_over(self) -> bool:
        """Whether another process can take this recording over: a file only, nothing logged."""
        return (self.path is not None and not self.spawned and not self._logged
                and not self.handed_over)

    def hand_over(self) -> dict:
        """Give the recording to another process; returns its :class:`RerunRecorder` arguments.

        This stream is closed and its temporary file removed; the other process makes its own
        and moves it to :attr:`path` when it closes. :meth:`close` and :meth:`abort` here then
        only disconnect.
        """
        if not self.can_hand_over():
            raise LineBackendError("only a file recording with nothing logged can be handed over")
        recording_id = self.rec.get_recording_id()
        self.abort()
        self.handed_over = True
        return dict(rrd_path=str(self.path), blueprint=self._blueprint,
                    recording_id=recording_id)

    def _say(self, text: str) -> None:
        self.messages.append(text)
        print(f"linebackend: {text}", file=sys.stderr)

    # -- context ---------------------------------------------------------------------------------

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> Path | None:
        """Flush, close the sinks and move the recording into place; returns its path."""
        self.flush_scalars()
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None and self.path is not None:
            os.replace(self._tmp, self.path)
            self._tmp = None
        return self.path

    def abort(self) -> None:
        """Close without writing the target; the temporary file is removed."""
        try:
            self.rec.disconnect()
        finally:
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)
                self._tmp = None

    # -- time ------------------------------------------------------------------------------------

    def set_frame(self, frame: int, stamp: float | None = None) -> None:
        """Set the ``frame`` timeline (and ``stamp``, seconds, when given)."""
        self._logged = True
        if self._last_frame is None or int(frame) <= self._last_frame:
            self._image_cleared.clear()  # not a step forward: clear again when empty
        self._last_frame = int(frame)
        self.rec.set_time(FRAME_TIMELINE, sequence=int(frame))
        if stamp is not None and math.isfinite(stamp):
            self._stamp = float(stamp)
            self.rec.set_time("stamp", duration=float(stamp))

    def set_iteration(self, iteration: int) -> None:
        """Set the ``iteration`` timeline."""
        self.flush_scalars()
        self._image_cleared.clear()
        self._last_frame = None
        self.rec.set_time(ITERATION_TIMELINE, sequence=int(iteration))

    # -- static content --------------------------------------------------------------------------

    def log_setup(
        self,
        header: SegmentLogHeader | None,
        groundtruth: GroundTruth | None = None,
        world_up: WorldUp = WorldUp.Z,
    ) -> None:
        """Log the static content: conventions, the pinhole, true lines, plot styles."""
        self._logged = True
        rr = self._rr
        self.rec.log(WORLD, world_up.view_coordinates(), static=True)
        if header is not None:
            cam = header.camera
            self.rec.log(
                IMAGE,
                rr.Pinhole(
                    focal_length=[cam.fx, cam.fy],
                    principal_point=[
                        cam.cx + PIXEL_CENTRE_OFFSET_PX,
                        cam.cy + PIXEL_CENTRE_OFFSET_PX,
                    ],
                    width=cam.width,
                    height=cam.height,
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.3,
                ),
                static=True,
            )
        if groundtruth is not None and groundtruth.lines:
            ids = sorted(groundtruth.lines)
            self.rec.log(
                LINES_GROUNDTRUTH,
                rr.LineStrips3D(
                    [np.asarray(groundtruth.lines[j], dtype=float) for j in ids],
                    colors=[COLOUR_TRUE_LINES] * len(ids),
                    labels=[str(j) for j in ids],
                    show_labels=False,
                    radii=rr.Radius.ui_points(1.0),
                ),
                static=True,
            )
        for name, (label, colour) in PLOT_NAMES.items():
            self.rec.log(
                f"{PLOTS}/{name}", rr.SeriesLines(colors=[colour], names=[label]), static=True
            )

    # -- dynamic content -------------------------------------------------------------------------

    def log_trajectory(
        self,
        entity: str,
        positions: np.ndarray,
        colour: tuple[int, int, int],
        thresholds: Thresholds = Thresholds(),  # noqa: B008 - frozen dataclass
    ) -> int:
        """Log a polyline as chunks ``<entity>/<c>`` that changed (:class:`_StripLogger`)."""
        logger = self._strip_loggers.get(entity)
        if logger is None:
            logger = self._strip_loggers[entity] = _StripLogger(self, entity, colour)
        return logger.update(np.asarray(positions, dtype=float).reshape(-1, 3), thresholds)

    def log_lines(
        self,
        lines: Mapping[int, DrawnLine],
        thresholds: Thresholds = Thresholds(),  # noqa: B008 - frozen dataclass
    ) -> int:
        """Log the buckets of lines that changed (:class:`_LineLogger`); returns how many."""
        return self._line_logger.update(lines, thresholds)

    def log_map(
        self,
        snapshot: MapSnapshot,
        colouring: LineColouring = LineColouring.UNCERTAINTY,
        groundtruth: GroundTruth | None = None,
        thresholds: Thresholds = Thresholds(),  # noqa: B008 - frozen dataclass
    ) -> None:
        """Log the estimated trajectory and lines at the current time.

        What changed beyond ``thresholds`` (by default: everything that changed at all).
        """
        self.log_trajectory(
            TRAJECTORY_ESTIMATE, snapshot.positions_world, COLOUR_ESTIMATE, thresholds
        )
        self.log_lines(drawn_lines_of(snapshot, colouring, groundtruth), thresholds)
        if groundtruth is not None:
            frames = [int(f) for f in snapshot.frames if int(f) in groundtruth.poses]
            self.log_trajectory(
                TRAJECTORY_GROUNDTRUTH,
                _groundtruth_positions(groundtruth, np.array(frames, dtype=np.int64)),
                COLOUR_GROUNDTRUTH,
            )

    def log_odometry(self, positions_world: np.ndarray) -> None:
        """Log the dead-reckoned trajectory (odometry alone)."""
        self.log_trajectory(TRAJECTORY_ODOMETRY, positions_world, COLOUR_ODOMETRY)

    def log_camera(self, world_T_camera: gtsam.Pose3) -> None:
        """Log the current camera: ``Transform3D`` (parent from child: camera → world)."""
        rr = self._rr
        q = world_T_camera.rotation().toQuaternion()
        self.rec.log(
            CAMERA,
            rr.Transform3D(
                translation=np.asarray(world_T_camera.translation(), dtype=float),
                quaternion=rr.Quaternion(xyzw=[q.x(), q.y(), q.z(), q.w()]),
                relation=rr.TransformRelation.ParentFromChild,
            ),
        )

    def log_image(self, image: FrameImage) -> None:
        """Segments of the current frame and the reprojections (shifted to Rerun's pixels)."""
        rr = self._rr
        reprojection_colours = [
            COLOUR_WEAK if weak else COLOUR_REPROJECTION for weak in image.reprojection_weak
        ]
        if len(reprojection_colours) != len(image.reprojections_px):
            reprojection_colours = [COLOUR_REPROJECTION] * len(image.reprojections_px)
        reprojection_labels = list(image.reprojection_labels) or [
            str(j) for j in image.reprojection_ids.tolist()
        ]
        for entity, rows, colours, labels in (
            (SEGMENTS_INLIERS, image.inliers_px, COLOUR_INLIER, None),
            (SEGMENTS_OUTLIERS, image.outliers_px, COLOUR_OUTLIER, None),
            (SEGMENTS_DUPLICATES, image.duplicates_px, COLOUR_DUPLICATE, None),
            (SEGMENTS_UNUSED, image.unused_px, COLOUR_UNUSED, None),
            (REPROJECTIONS, image.reprojections_px, reprojection_colours, reprojection_labels),
        ):
            if len(rows):
                # one (n, 2, 2) array and (n, 3) colours: Rerun converts arrays in one go
                # (0.17 ms against 1.2 ms for a list of 40 strips)
                strips = (rows.reshape(-1, 2, 2) + PIXEL_CENTRE_OFFSET_PX).astype(np.float32)
                colour_rows = np.array(colours, dtype=np.uint8).reshape(-1, 3)
                if len(colour_rows) != len(rows):
                    colour_rows = np.repeat(colour_rows[:1], len(rows), axis=0)
                self.rec.log(
                    entity,
                    rr.LineStrips2D(
                        strips,
                        colors=colour_rows,
                        labels=labels,
                        show_labels=False,
                        radii=rr.Radius.ui_points(1.5),
                    ),
                )
                self._image_cleared.discard(entity)
            elif entity not in self._image_cleared:
                # already cleared: latest-at keeps showing nothing, no row needed
                self.rec.log(entity, rr.Clear(recursive=False))
                self._image_cleared.add(entity)

    def log_scalar(self, name: str, value: float) -> None:
        """One point of plot ``plots/<name>`` (skipped when not finite)."""
        if name not in PLOT_NAMES:
            raise ValueError(f"unknown plot {name!r}")
        if value is None or not math.isfinite(float(value)):
            return
        if self._buffer_scalars and self._last_frame is not None:
            self._scalar_rows[name].append((self._last_frame, self._stamp, float(value)))
            if len(self._scalar_rows[name]) >= SCALAR_COLUMN_ROWS:
                self.flush_scalars()
        else:
            self.rec.log(f"{PLOTS}/{name}", self._rr.Scalars(float(value)))

    def flush_scalars(self) -> None:
        """Send the buffered plot points as columns (frame and stamp timelines)."""
        rr = self._rr
        for name, rows in self._scalar_rows.items():
            if not rows:
                continue
            for with_stamp in (True, False):
                part = [r for r in rows if (r[1] is not None) == with_stamp]
                if not part:
                    continue
                indexes = [rr.TimeColumn(FRAME_TIMELINE, sequence=[r[0] for r in part])]
                if with_stamp:
                    indexes.append(rr.TimeColumn("stamp", duration=[r[1] for r in part]))
                rr.send_columns(f"{PLOTS}/{name}", indexes=indexes,
                                columns=rr.Scalars.columns(scalars=[r[2] for r in part]),
                                recording=self.rec)
        self._scalar_rows.clear()

    def log_accuracy(self, snapshot: MapSnapshot, groundtruth: GroundTruth) -> None:
        """ATE and line errors of ``snapshot`` against the truth (:func:`accuracy_metrics`)."""
        ate, angle, distance = accuracy_metrics(snapshot, groundtruth)
        self.log_scalar("ate_m", ate)
        self.log_scalar("line_angle_deg", angle)
        self.log_scalar("line_distance_m", distance)


# --------------------------------------------------------------------------- replay


@dataclass(eq=False)
class ReplayResult:
    """What a replay did: the runner (iSAM2) or final values (batch), and the last snapshot."""

    builder: GraphBuilder
    snapshot: MapSnapshot
    runner: IsamRunner | None = None
    values: gtsam.Values | None = None
    frames_logged: list[int] = field(default_factory=list)
    iterations_logged: list[int] = field(default_factory=list)
    rrd_path: Path | None = None
    messages: list[str] = field(default_factory=list)
    #: the iSAM2 replay's incremental map (its counters say how much was re-made)
    tracker: IncrementalMap | None = None


def _odometry_positions(builder: GraphBuilder) -> np.ndarray:
    return np.array(
        [np.asarray(builder.initial_poses[f].translation(), dtype=float) for f in builder.frames]
    ).reshape(-1, 3)


#: The replay re-makes a landmark's uncertainty and flag (:meth:`GraphBuilder.line_estimate`)
#: when its active observations changed other than by new ones, when it is weak and gained
#: some, when they grew by this factor since, or when its direction turned by more than
#: :data:`REESTIMATE_ANGLE_DEG`: its information grows with every view, so a good line stays
#: good while views are only added.
REESTIMATE_GROWTH = 1.25
REESTIMATE_ANGLE_DEG = 1.0
#: Between re-makes a landmark's ends follow its line and its cameras; they are made again
#: from the views when that moved them by more than this (m) since they were made.
REMAKE_DRIFT_M = 0.02


@dataclass(eq=False)
class _LandmarkCache:
    """What the incremental replay keeps of one landmark (see :class:`IncrementalMap`)."""

    signature: tuple[int, int] = (-1, -1)
    observations: tuple[int, ...] = ()
    estimate: LineEstimate | None = None
    estimate_active: int = 0
    extent: np.ndarray | None = None
    #: rows (into the poses) of the views of the extent, and their centroid then
    view_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: the extent, the views' centroid and the direction when the extent was last made
    made_extent: np.ndarray | None = None
    made_centroid: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    made_d: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    squared_px2: float = 0.0
    pairs: int = 0


class IncrementalMap:
    """The replay's map at every frame, re-computing only the landmarks that changed.

    :func:`snapshot_from_values` makes every landmark's uncertainty, extent and residuals at
    every frame: O(landmarks × views) per frame, quadratic over a log. This keeps them per
    landmark and re-makes the extent and residuals when the landmark's active observations
    changed (it was seen in the frame, gated, readmitted), and the uncertainty and quality
    flag by :data:`REESTIMATE_GROWTH` and :data:`REESTIMATE_ANGLE_DEG`. Between re-makes the
    ends follow the current line and the centroid of the views' cameras (the whole trajectory
    drifts a little at every update) and are re-made when that moved them by more than
    :data:`REMAKE_DRIFT_M`. The lines (d, m) and the poses are read at every frame (cheap:
    ``extractPose3`` is one C++ call), so every drawn end is on the current line and the
    accuracy plots are of the current estimate; the reprojection RMSE sums each landmark's
    residuals as of its last re-make. With exact thresholds (``Thresholds()``) every landmark
    is re-made at every frame.
    """

    def __init__(self, builder: GraphBuilder, thresholds: Thresholds) -> None:
        self.builder = builder
        self.thresholds = thresholds
        self.lines: dict[int, _LandmarkCache] = {}
        self._frames: list[int] = []
        self._row_of: dict[int, int] = {}
        self.recomputed = 0
        self.reestimated = 0

    def _pose_rows(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
        """Poses of ``values`` as ``(frames, (k, 12) rows)`` in frame order (key order).

        ``values`` may also be the recording process's
        :class:`~linebackend.replay_worker.EstimateArrays`, which holds those rows.
        """
        rows = getattr(values, "pose_rows", None)
        if rows is not None:
            if len(rows) != len(self._frames):
                self._frames = values.pose_frames.tolist()
                self._row_of = {f: k for k, f in enumerate(self._frames)}
            return np.array(self._frames, dtype=np.int64), rows
        poses = gtsam.utilities.extractPose3(values)
        if len(poses) != len(self._frames):
            self._frames = self.builder.estimate_frames(values, len(poses))
            self._row_of = {f: k for k, f in enumerate(self._frames)}
        return np.array(self._frames, dtype=np.int64), poses

    def snapshot(self, values: gtsam.Values) -> MapSnapshot:
        """Return the map at ``values`` (the iSAM2 estimate after a frame's update)."""
        builder = self.builder
        frames, poses = self._pose_rows(values)
        positions = poses[:, 9:]
        rotations = poses[:, :9].reshape(-1, 3, 3)
        active = ObservationState.ACTIVE
        current: dict[int, _LandmarkCache] = {}
        lines: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        changed: list[int] = []
        reestimate: list[int] = []
        keep: dict[int, int] = {}
        exact_residuals = self.thresholds.position_m <= 0
        present = [j for j in builder.landmarks()
                   if values.exists(line_u_key(j)) and values.exists(line_w_key(j))]
        directions, moments = builder.lines_from_values(present, values)
        for k, line_id in enumerate(present):
            track = builder.tracks[line_id]
            cache = self.lines.get(line_id) or _LandmarkCache()
            current[line_id] = cache
            lines[line_id] = directions[k], moments[k]
            signature = (len(track), track.states.count(active))
            if signature == cache.signature:
                continue
            observations = tuple(track.observations_in(active))
            appended = observations[: len(cache.observations)] == cache.observations
            if appended and cache.pairs == len(cache.observations) and exact_residuals is False:
                # only new views: the old ones' residuals are kept as of their last re-make,
                # the new ones' added (a line seen again moves by far less than its residuals)
                keep[line_id] = cache.pairs
            cache.signature, cache.observations = signature, observations
            cache.view_rows = np.array(
                [self._row_of[track.frames[k]] for k in observations], dtype=np.int64
            )
            changed.append(line_id)
            if (
                cache.estimate is None
                or not appended
                or cache.estimate.quality == WEAK
                or len(observations) >= REESTIMATE_GROWTH * cache.estimate_active
            ):
                reestimate.append(line_id)
        self.lines = current
        changed_set = set(changed)
        # The others follow their line and their cameras (the whole trajectory drifts a little
        # at every update): ends moved with the centroid of the views' cameras and put back on
        # the current line; re-made from their views when that moved them by more than
        # REMAKE_DRIFT_M since they were made, or their direction turned by more than
        # REESTIMATE_ANGLE_DEG (with exact thresholds: whenever anything changed).
        candidates = [
            j for j, c in current.items() if j not in changed_set and c.extent is not None
        ]
        if candidates:
            self._follow(candidates, current, lines, positions, changed, reestimate)
        for line_id in reestimate:
            cache = current[line_id]
            cache.estimate = (
                builder.line_estimate(line_id, values, check_linearisation=False)
                if len(cache.observations) >= 2 else None
            )
            cache.estimate_active = len(cache.observations)
        self.reestimated += len(reestimate)
        self._refresh(changed, lines, values, positions, keep)
        return self._snapshot(frames, positions, rotations, lines)

    def _follow(self, candidates, current, lines, positions, changed, reestimate) -> None:
        d = np.array([lines[j][0] for j in candidates])
        m = np.array([lines[j][1] for j in candidates])
        rows = [current[j].view_rows for j in candidates]
        sizes = np.array([len(r) for r in rows])
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        centroids = np.add.reduceat(positions[np.concatenate(rows)], starts, axis=0)
        centroids /= sizes[:, None]
        made = np.array([current[j].made_centroid for j in candidates])
        made_d = np.array([current[j].made_d for j in candidates])
        shift = centroids - made
        # the made ends, shifted with the cameras, onto the current line (feet of the points)
        ends = np.array([current[j].made_extent for j in candidates]) + shift[:, None, :]
        foot = np.cross(d, m)[:, None, :] + np.einsum("nkj,nj->nk", ends, d)[..., None] * d[
            :, None, :]
        drift = np.abs(foot - np.array([current[j].made_extent for j in candidates])).max(
            axis=(1, 2))
        turned = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", d, made_d)), 0, 1)))
        if self.thresholds.position_m > 0:
            remake = (drift > REMAKE_DRIFT_M) | (turned > REESTIMATE_ANGLE_DEG) | ~np.isfinite(
                drift)
        else:
            remake = np.ones(len(candidates), dtype=bool)
        for k, line_id in enumerate(candidates):
            if remake[k]:
                changed.append(line_id)
                if turned[k] > REESTIMATE_ANGLE_DEG:
                    reestimate.append(line_id)
            else:
                current[line_id].extent = foot[k]

    def _refresh(self, changed, lines, values, positions, keep=None) -> None:
        """Re-make the extents and residuals of the ``changed`` landmarks.

        ``keep[line_id] = k``: the residuals of its first ``k`` observations are kept (only new
        views were added), those of the others are made.
        """
        keep = {} if keep is None else keep
        builder = self.builder
        self.recomputed += len(changed)
        entries, owners = [], []
        pairs: list[tuple[int, int]] = []
        for line_id in changed:
            cache = self.lines[line_id]
            pairs.extend((line_id, k) for k in cache.observations[keep.get(line_id, 0):])
            cache.extent = None
            if cache.estimate is None or len(cache.observations) < 2:
                continue
            d, m = lines[line_id]
            estimate = cache.estimate
            entries.append((builder.tracks[line_id], LineEstimate(
                line_id, d, m, cache.observations, estimate.uncertainty, estimate.quality)))
            owners.append(line_id)
        for line_id, extent in zip(owners, map_extents(builder, entries, values), strict=True):
            cache = self.lines[line_id]
            d, m = lines[line_id]
            if (extent is not None and np.all(np.isfinite(extent)) and np.all(np.isfinite(d))
                    and np.all(np.isfinite(m))):
                cache.extent = cache.made_extent = np.asarray(extent, dtype=float)
            cache.made_centroid = positions[cache.view_rows].mean(axis=0)
            cache.made_d = np.asarray(d, dtype=float)
        if pairs:
            squared = builder.squared_errors_px(pairs, values)
            index = 0
            for line_id in changed:
                cache = self.lines[line_id]
                start = keep.get(line_id, 0)
                count = len(cache.observations) - start
                kept = cache.squared_px2 if start else 0.0
                cache.squared_px2 = kept + float(np.sum(squared[index: index + count]))
                cache.pairs = start + count
                index += count

    def _snapshot(self, frames, positions, rotations, lines) -> MapSnapshot:
        drawn = [(j, c) for j, c in self.lines.items()
                 if c.extent is not None and c.estimate is not None]
        pairs = sum(c.pairs for c in self.lines.values())
        rmse = math.nan
        if pairs:
            rmse = float(np.sqrt(sum(c.squared_px2 for c in self.lines.values()) / (2 * pairs)))
        if drawn:
            sigma = [c.estimate.uncertainty.position_sigma_m for _, c in drawn]
            landmarks = LandmarkSnapshot(
                np.array([j for j, _ in drawn], dtype=np.int64),
                np.array([lines[j][0] for j, _ in drawn], dtype=float),
                np.array([lines[j][1] for j, _ in drawn], dtype=float),
                np.array([c.extent for _, c in drawn], dtype=float),
                np.array([x if math.isfinite(x) else math.nan for x in sigma], dtype=float),
                np.full(len(drawn), math.nan),
                np.array([c.estimate.quality for _, c in drawn], dtype=object),
                np.ones(len(drawn), dtype=bool),
            )
        else:
            landmarks = LandmarkSnapshot.empty()
        return MapSnapshot(
            frames=frames,
            world_T_camera=(),
            landmarks=landmarks,
            reprojection_rmse_px=rmse,
            active_observations=pairs,
            lines_without_extent=len(self.lines) - len(drawn),
            positions=positions,
            rotations=rotations,
        )


def replay_isam(
    header: SegmentLogHeader,
    frames: Sequence[Frame],
    recorder: RerunRecorder,
    groundtruth: GroundTruth | None = None,
    colouring: LineColouring = LineColouring.UNCERTAINTY,
    graph_config: GraphConfig = GraphConfig(),  # noqa: B008 - frozen dataclass
    isam_config: IsamConfig = IsamConfig(),  # noqa: B008 - frozen dataclass
    on_step: Callable[[int, IsamRunner], None] | None = None,
    thresholds: Thresholds | None = None,
    parallel: bool | None = None,
) -> ReplayResult:
    """Run iSAM2 frame by frame and log the state after every update on the ``frame`` timeline.

    Each frame logs what changed beyond ``thresholds`` (default :meth:`Thresholds.visible`,
    :data:`VISIBLE_THRESHOLD_M`): the landmarks through :class:`IncrementalMap`, the lines in
    buckets and the trajectories in chunks (:class:`_LineLogger`, :class:`_StripLogger`), so
    the recording and the time beyond the backend grow with frames and changes, not with
    frames × map. After the last frame, :meth:`IsamRunner.finish` (final gate and
    relinearisations) is logged at ``frame = last + 1`` exactly (:func:`snapshot_from_values`,
    every change logged), with the line-only estimates of the tracks that are not landmarks
    (:meth:`GraphBuilder.line_only_estimates`, as the pipeline's map): the lines there are
    those of ``refine``'s map, with their quality flags.

    ``parallel`` (default: when the recording goes to a file only and the machine has two
    cores or more): the logging runs in a recording process beside the iSAM2 steps
    (:mod:`linebackend.replay_worker`), fed a mirror of the builder after every frame; the
    recording is the same as this process would log. ``on_step`` runs in this process.
    """
    if not frames:
        raise LineBackendError("the log holds no frames")
    thresholds = Thresholds.visible() if thresholds is None else thresholds
    builder = GraphBuilder(header, graph_config)
    runner = IsamRunner(builder, isam_config)
    if parallel is None:
        parallel = recorder.can_hand_over() and (os.cpu_count() or 1) >= 2
    if parallel:
        from linebackend.replay_worker import replay_in_parallel

        return replay_in_parallel(header, frames, recorder, groundtruth, colouring,
                                  graph_config, builder, runner, on_step, thresholds)
    tracker = IncrementalMap(builder, thresholds)
    logger = FrameLogger(recorder, builder, tracker, colouring, groundtruth, thresholds)
    recorder.log_setup(header, groundtruth)
    logged = []
    for frame in frames:
        stats: UpdateStats = runner.step(frame)
        logger.log_frame(frame, runner.estimate, runner.outliers_removed, stats.update_seconds)
        logged.append(int(frame.frame))
        if on_step is not None:
            on_step(int(frame.frame), runner)
    final = final_state(builder, runner, frames)
    log_final_state(recorder, final, colouring, groundtruth)
    logged.append(final.frame)
    return ReplayResult(
        builder, final.snapshot, runner=runner, values=runner.estimate, frames_logged=logged,
        tracker=tracker,
    )


class FrameLogger:
    """Logs the replay's state after one frame's iSAM2 update (``frame`` timeline).

    What :func:`replay_isam` logs per frame, in the replay's process or in its recording
    process (:mod:`linebackend.replay_worker`, which feeds it a mirror of the builder): the
    estimated trajectory and the map through ``tracker`` (:class:`IncrementalMap`), the
    odometry and ground-truth trajectories, the plots, the camera and the frame's image.
    """

    def __init__(self, recorder: RerunRecorder, builder: GraphBuilder, tracker: IncrementalMap,
                 colouring: LineColouring, groundtruth: GroundTruth | None,
                 thresholds: Thresholds) -> None:
        self.recorder, self.builder, self.tracker = recorder, builder, tracker
        self.colouring, self.groundtruth, self.thresholds = colouring, groundtruth, thresholds
        self._odometry: list[np.ndarray] = []
        self._truth: list[np.ndarray] = []

    def log_frame(self, frame: Frame, values: gtsam.Values, outliers_removed: int,
                  update_seconds: float) -> None:
        """Log the state at ``values`` (the estimate after ``frame``'s update)."""
        recorder, builder, groundtruth = self.recorder, self.builder, self.groundtruth
        recorder.set_frame(frame.frame, stamp=frame.stamp)
        snapshot = self.tracker.snapshot(values)
        recorder.log_trajectory(TRAJECTORY_ESTIMATE, snapshot.positions_world, COLOUR_ESTIMATE,
                                self.thresholds)
        recorder.log_lines(drawn_lines_of(snapshot, self.colouring, groundtruth), self.thresholds)
        self._odometry.extend(np.asarray(builder.initial_poses[f].translation(), dtype=float)
                              for f in builder.frames[len(self._odometry):])
        recorder.log_odometry(np.array(self._odometry))
        if groundtruth is not None:
            self._truth.extend(
                np.asarray(groundtruth.poses[int(f)].translation(), dtype=float)
                for f in snapshot.frames[len(self._truth):] if int(f) in groundtruth.poses)
            recorder.log_trajectory(TRAJECTORY_GROUNDTRUTH, np.array(self._truth),
                                    COLOUR_GROUNDTRUTH)
            recorder.log_accuracy(snapshot, groundtruth)
        _log_counts(recorder, snapshot)
        recorder.log_scalar("outliers", outliers_removed)
        recorder.log_scalar("update_ms", 1e3 * update_seconds)
        if values.exists(pose_key(frame.frame)):
            recorder.log_camera(values.atPose3(pose_key(frame.frame)))
        recorder.log_image(frame_image(builder, frame, values, snapshot))


@dataclass(frozen=True, eq=False)
class FinalState:
    """What the replay logs after :meth:`IsamRunner.finish`, at ``frame`` = last + 1."""

    frame: int
    snapshot: MapSnapshot
    odometry_world: np.ndarray
    outliers_removed: int
    image: FrameImage


def final_state(builder: GraphBuilder, runner: IsamRunner, frames: Sequence[Frame]) -> FinalState:
    """Run :meth:`IsamRunner.finish` and make the exact final map (as ``refine``'s)."""
    runner.finish()
    line_only = builder.line_only_estimates(runner.estimate)
    snapshot = snapshot_from_values(builder, runner.estimate, line_only, final=True)
    return FinalState(int(frames[-1].frame) + 1, snapshot, _odometry_positions(builder),
                      runner.outliers_removed,
                      frame_image(builder, frames[-1], runner.estimate, snapshot))


def log_final_state(recorder: RerunRecorder, final: FinalState, colouring: LineColouring,
                    groundtruth: GroundTruth | None) -> None:
    """Log :class:`FinalState` (every change: the map is logged whole)."""
    recorder.set_frame(final.frame)
    _log_state(recorder, final.snapshot, final.odometry_world, colouring, groundtruth)
    recorder.log_scalar("outliers", final.outliers_removed)
    recorder.log_image(final.image)


def _log_state(recorder, snapshot, odometry_world, colouring, groundtruth) -> None:
    recorder.log_map(snapshot, colouring, groundtruth)
    recorder.log_odometry(odometry_world)
    _log_counts(recorder, snapshot)
    if groundtruth is not None:
        recorder.log_accuracy(snapshot, groundtruth)


def _log_counts(recorder, snapshot: MapSnapshot) -> None:
    """Reprojection RMSE, landmarks drawn (lines of the graph), weak lines drawn."""
    recorder.log_scalar("reprojection_rmse_px", snapshot.reprojection_rmse_px)
    recorder.log_scalar("landmarks", int(np.count_nonzero(snapshot.landmarks.in_graph)))
    recorder.log_scalar("weak_lines", int(np.count_nonzero(snapshot.landmarks.weak)))


def build_batch_graph(
    header: SegmentLogHeader,
    frames: Sequence[Frame],
    graph_config: GraphConfig = GraphConfig(),  # noqa: B008 - frozen dataclass
) -> tuple[GraphBuilder, gtsam.NonlinearFactorGraph, gtsam.Values]:
    """All increments of the log in one graph, at the builder's initial guesses."""
    builder = GraphBuilder(header, graph_config)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for frame in frames:
        increment = builder.add_frame(frame)
        graph.push_back(increment.graph(builder))
        values.insert(increment.values)
    return builder, graph, values


def replay_batch(
    header: SegmentLogHeader,
    frames: Sequence[Frame],
    recorder: RerunRecorder,
    groundtruth: GroundTruth | None = None,
    colouring: LineColouring = LineColouring.UNCERTAINTY,
    graph_config: GraphConfig = GraphConfig(),  # noqa: B008 - frozen dataclass
    max_iterations: int = 20,
    relative_tolerance: float = 1e-5,
) -> ReplayResult:
    """Batch Levenberg–Marquardt, logging the map after each iteration (``iteration`` timeline).

    Iteration 0 is the initial guess (dead reckoning and the triangulated lines); then every
    iteration of :func:`linebackend.batch.run_batch`, its χ² outlier rounds included (at most
    ``max_iterations`` per round, stopping when the error decreases by less than
    ``relative_tolerance``). The logged cost is that of the graph active at the time.
    """
    if not frames:
        raise LineBackendError("the log holds no frames")
    builder, _, values = build_batch_graph(header, frames, graph_config)
    recorder.log_setup(header, groundtruth)
    logged: list[int] = []
    snapshots: list[MapSnapshot] = []

    def log(current: gtsam.Values) -> None:
        iteration = len(logged)
        recorder.set_iteration(iteration)
        snapshot = snapshot_from_values(builder, current)
        _log_state(recorder, snapshot, _odometry_positions(builder), colouring, groundtruth)
        recorder.log_scalar("cost", active_graph(builder).error(current))
        if snapshot.world_T_camera:
            recorder.log_camera(snapshot.world_T_camera[-1])
        logged.append(iteration)
        snapshots.append(snapshot)

    log(values)
    config = BatchConfig(max_iterations=max_iterations, relative_error_tol=relative_tolerance)
    result = run_batch(builder, values, config, on_iteration=log)
    return ReplayResult(builder, snapshots[-1], values=result.estimate, iterations_logged=logged)


# --------------------------------------------------------------------------- refine hook


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--rrd PATH`` and ``--spawn`` to a subcommand's parser (imports no ``rerun``)."""
    group = parser.add_argument_group("Rerun recording")
    group.add_argument(
        "--rrd", metavar="PATH", default=None, help="save a Rerun recording (.rrd) to PATH"
    )
    group.add_argument(
        "--spawn",
        action="store_true",
        help="open a Rerun viewer; when none can start, save the recording instead and say so",
    )


def record_refinement(
    result: Any,
    rrd_path: str | os.PathLike | None,
    spawn: bool = False,
    groundtruth: GroundTruth | None = None,
    header: SegmentLogHeader | None = None,
    colouring: LineColouring | None = None,
    iterations: Sequence[LineMap] | None = None,
) -> Path | None:
    """Record a refinement result (its final map) to ``rrd_path`` and/or a spawned viewer.

    ``result`` is a :class:`LineMap` or an object with a ``line_map`` (or ``map``) attribute
    holding one (and optionally ``header``). The map is logged at ``iteration`` = the number of
    ``iterations`` (default 0); when ``iterations`` (maps after each LM iteration) are given,
    each is logged at its own ``iteration`` first. Returns the saved path (``None`` when only
    streamed). With ``rrd_path=None`` and ``spawn=False`` nothing happens.
    """
    if rrd_path is None and not spawn:
        return None
    line_map = result if isinstance(result, LineMap) else getattr(result, "line_map", None)
    if line_map is None:
        line_map = getattr(result, "map", None)
    if not isinstance(line_map, LineMap):
        raise LineBackendError("record_refinement needs a LineMap (or a result holding one)")
    header = header if header is not None else getattr(result, "header", None)
    if colouring is None:
        colouring = LineColouring.ERROR if groundtruth is not None else LineColouring.UNCERTAINTY
    maps = list(iterations or []) + [line_map]
    with RerunRecorder(
        rrd_path,
        spawn=spawn,
        blueprint=default_blueprint(groundtruth is not None, iterations=True),
        fallback_path="refine.rrd",
    ) as recorder:
        recorder.log_setup(header, groundtruth)
        for iteration, current in enumerate(maps):
            recorder.set_iteration(iteration)
            snapshot = snapshot_from_map(current)
            recorder.log_map(snapshot, colouring, groundtruth)
            _log_counts(recorder, snapshot)
            if groundtruth is not None:
                recorder.log_accuracy(snapshot, groundtruth)
            if snapshot.world_T_camera:
                recorder.log_camera(snapshot.world_T_camera[-1])
        return recorder.path
