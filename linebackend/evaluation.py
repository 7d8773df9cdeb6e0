"""Accuracy metrics of a refined map against ground truth.

Conventions: poses are ``gtsam.Pose3`` T_world_camera; lines are Plücker lines with unit
direction ``d`` and moment ``m = p × d``.

Metrics
-------
- **ATE**: RMSE of the camera positions after an SE(3) Umeyama alignment (rotation and
  translation, no scale) of the estimated positions onto the true ones. When the true positions
  are (nearly) collinear — forward motion — the positions leave the rotation about the line
  of motion free; the rotation is then the chordal mean of ``R_gt R_estᵀ`` over the poses
  (:func:`rotation_average_alignment`).
- **ATE Sim(3)**: the same after a similarity alignment (with scale). A monocular line map is
  determined by exact segments only up to scale; the odometry sets the scale, so with noisy
  odometry even exact segments leave a small scale error that only this variant removes.
- **RPE**: relative pose error between consecutive matched frames (Δ = 1),
  ``E = (gt_i⁻¹ gt_j)⁻¹ (est_i⁻¹ est_j)``; RMSE of its translation (m) and rotation angle (deg).
  Independent of the alignment.
- **Line angle**: ``acos|d̂ · d̂_gt|`` in degrees (computed as ``atan2(|d̂×d̂_gt|, |d̂·d̂_gt|)``,
  which keeps full precision near 0°) after applying the ATE alignment to the estimated lines.
- **Line distance**: perpendicular distance (m) of the true segment's midpoint ``c`` to the
  aligned estimated line, ``|c × d̂ − m|``.
- **Coverage**: the fraction of observed true lines that have an estimate. "Observed" is the set
  of track ids the pipeline saw in at least ``min_views`` frames (map stats
  ``observed_track_ids``) or, when unknown, every true line id.
- **Reprojection RMSE** (px): taken from the map stats (inlier observations, computed by the
  pipeline) unless given.
- **Endpoint error** (m): for each true endpoint (p and q) of a mapped line, the distance to the
  nearer of the two aligned estimated extent endpoints (``MapLine.endpoints_world``); the median
  pools both endpoints of every line counted (all mapped lines, or the estimable ones).
- **Extent excess** (m): per mapped line, ``|extent| − (1.5·|q − p| + 0.3 m)``;
  ``max_extent_excess_m`` is its maximum over the mapped lines, so ``≤ 0`` means that no
  mapped extent is longer than 1.5× its true segment + 0.3 m.

With the log (``evaluate_map(…, log=(header, frames))``):

- **Estimable coverage**: the true lines the log determines (:mod:`linebackend.estimability`,
  the shared note's test) are ``estimable_lines``; ``estimable_coverage`` is the fraction of them
  that have a map line; ``mapped_not_estimable`` counts map lines whose true line is not
  estimable (of those, ``mapped_not_estimable_flagged_weak`` carry ``quality == "weak"``);
  angle, distance and endpoint medians ``*_estimable`` are over the estimable lines mapped, with
  the same alignment as the other line metrics.
- **Outliers** (needs the ground truth's ``source_line_ids`` labels): an observation
  ``(frame, row)`` (``row`` the file row, ``Frame.rows``) with track id ``t ≥ 0`` is a *wrong
  association* when ``t`` differs from its label, *correct* when equal. It is *in the final
  map* when ``t`` is a map line's id and ``(frame, row)`` is not in the map stats'
  ``removed_observations``. ``wrong_associations`` counts the wrong ones,
  ``wrong_associations_out`` is the fraction of them not in the final map, and
  ``correct_observations_removed`` the fraction of the correct observations of mapped lines
  that the map lists as removed. Without labels the wrong-association metrics are NaN/None and
  "correct" falls back to the geometric test of the estimable note (both endpoints within
  max(3 px, 4σ) of the true line's projection). A wrong association that *passes* that test
  (its segment lies on the projection of the line whose id it carries, at the true pose: the
  simulator swapped the ids of two segments along one image line) no backend can tell from
  the data: ``wrong_associations_separable`` counts the others and
  ``separable_wrong_associations_out`` is the fraction of those not in the final map.

Every log-based field is NaN (``None`` in JSON, and for counts) without the log.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace

import gtsam
import numpy as np

from linebackend.estimability import (
    EstimabilityConfig,
    LineEstimability,
    ObservationTable,
    estimable_lines,
    observation_table,
)
from linebackend.map_io import LineMap
from linebackend.types import UNASSOCIATED_TRACK_ID, Frame, GroundTruth, SegmentLogHeader

#: Extent acceptance: a mapped extent may be at most this factor times its true length …
EXTENT_LENGTH_FACTOR = 1.5
#: … plus this (m).
EXTENT_LENGTH_SLACK_M = 0.3


@dataclass(frozen=True)
class Alignment:
    """Rigid alignment ``gt_T_est``: ``x_gt ≈ rotation · x_est + translation``."""

    rotation: np.ndarray
    translation: np.ndarray

    def apply_point(self, x: np.ndarray) -> np.ndarray:
        """Map a point (or ``(n, 3)`` points) from the estimate's frame to the truth's."""
        return np.asarray(x) @ self.rotation.T + self.translation

    def apply_line(self, d: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map a Plücker line (d, m = p × d): ``d' = R d``, ``m' = R m + t × R d``."""
        rd = self.rotation @ d
        return rd, self.rotation @ m + np.cross(self.translation, rd)


@dataclass(frozen=True)
class EvaluationReport:
    """Accuracy metrics of one map (see the module docstring for their definitions)."""

    poses_matched: int
    ate_rmse_m: float
    ate_max_m: float
    ate_sim3_rmse_m: float
    rpe_translation_rmse_m: float
    rpe_rotation_rmse_deg: float
    line_angle_deg_median: float
    line_angle_deg_p90: float
    line_dist_m_median: float
    line_dist_m_p90: float
    lines_estimated: int
    lines_observed: int
    lines_estimated_fraction: float
    reprojection_rmse_px: float
    endpoint_error_m_median: float = math.nan
    max_extent_excess_m: float = math.nan
    # with the log (evaluate_map(..., log=...)); NaN / None without it
    estimable_lines: int | None = None
    estimable_mapped: int | None = None
    estimable_coverage: float = math.nan
    mapped_not_estimable: int | None = None
    mapped_not_estimable_flagged_weak: int | None = None
    line_angle_deg_median_estimable: float = math.nan
    line_dist_m_median_estimable: float = math.nan
    endpoint_error_m_median_estimable: float = math.nan
    wrong_associations: int | None = None
    wrong_associations_out: float = math.nan
    wrong_associations_separable: int | None = None
    separable_wrong_associations_out: float = math.nan
    correct_observations_removed: float = math.nan

    def to_json(self) -> dict:
        """Return a JSON-ready dict (NaN becomes ``None``)."""
        out = {}
        for key, value in asdict(self).items():
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            out[key] = value
        return out


def umeyama_scale_rmse(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> float:
    """Position RMSE after a Sim(3) Umeyama alignment (rotation, translation and scale)."""
    est = np.asarray(est_xyz, dtype=float).reshape(-1, 3)
    gt = np.asarray(gt_xyz, dtype=float).reshape(-1, 3)
    mu_est, mu_gt = est.mean(axis=0), gt.mean(axis=0)
    x, y = est - mu_est, gt - mu_gt
    cov = y.T @ x / len(est)
    u, sv, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1.0
    rotation = u @ s @ vt
    variance = float(np.mean(np.sum(x * x, axis=1)))
    scale = float(np.trace(np.diag(sv) @ s) / variance) if variance > 0 else 1.0
    residual = y - scale * x @ rotation.T
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def umeyama_alignment(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> Alignment:
    """Least-squares rigid transform (no scale) taking ``est_xyz`` onto ``gt_xyz`` (Umeyama 1991).

    With fewer than 3 points (or collinear points) the rotation is not determined; one point
    gives a pure translation.
    """
    est = np.asarray(est_xyz, dtype=float).reshape(-1, 3)
    gt = np.asarray(gt_xyz, dtype=float).reshape(-1, 3)
    if est.shape != gt.shape or len(est) == 0:
        raise ValueError("umeyama_alignment needs two equally long, non-empty point sets")
    mu_est, mu_gt = est.mean(axis=0), gt.mean(axis=0)
    if len(est) == 1:
        return Alignment(np.eye(3), mu_gt - mu_est)
    cov = (gt - mu_gt).T @ (est - mu_est) / len(est)
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1.0
    rotation = u @ s @ vt
    return Alignment(rotation, mu_gt - rotation @ mu_est)


def rotation_average_alignment(
    est_rotations: np.ndarray, gt_rotations: np.ndarray, est_xyz: np.ndarray, gt_xyz: np.ndarray
) -> Alignment:
    """Rigid alignment whose rotation is the chordal mean of ``R_gt_i R_est_iᵀ``.

    Used when the positions alone do not fix the rotation (collinear trajectories, e.g. forward
    motion down a corridor); the translation then maps the centroids onto each other.
    """
    total = np.einsum("nij,nkj->ik", gt_rotations, est_rotations)
    u, _, vt = np.linalg.svd(total)
    s = np.eye(3)
    if np.linalg.det(u @ vt) < 0:
        s[2, 2] = -1.0
    rotation = u @ s @ vt
    return Alignment(rotation, gt_xyz.mean(axis=0) - rotation @ est_xyz.mean(axis=0))


#: Ratio of the second to the first singular value of the centred positions below which the
#: positions are treated as collinear and the alignment's rotation comes from the orientations.
COLLINEAR_RATIO = 1e-2


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def rotation_angle_deg(rot: gtsam.Rot3) -> float:
    """Rotation angle of a ``gtsam.Rot3`` in degrees."""
    return math.degrees(float(np.linalg.norm(gtsam.Rot3.Logmap(rot))))


def line_angle_deg(d_est: np.ndarray, d_true: np.ndarray) -> float:
    """``acos|d̂·d̂_true|`` in degrees, computed stably with ``atan2``."""
    a = np.asarray(d_est, dtype=float) / np.linalg.norm(d_est)
    b = np.asarray(d_true, dtype=float) / np.linalg.norm(d_true)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), abs(float(a @ b))))


def point_line_distance(x: np.ndarray, d: np.ndarray, m: np.ndarray) -> float:
    """Distance of point ``x`` to the line (d, m = p × d): ``|x × d̂ − m̂|`` with |d̂| = 1."""
    norm = float(np.linalg.norm(d))
    return float(np.linalg.norm(np.cross(x, d / norm) - np.asarray(m) / norm))


def align_to_groundtruth(
    poses: Mapping[int, gtsam.Pose3], groundtruth: GroundTruth
) -> tuple[list[int], Alignment]:
    """Return the ATE alignment ``gt_T_est`` and the (sorted) frames it was computed on.

    Umeyama on the positions, or the chordal rotation mean when the true positions are
    (nearly) collinear (see the module docstring); identity without common frames.
    """
    frames = sorted(f for f in poses if f in groundtruth.poses)
    if not frames:
        return frames, Alignment(np.eye(3), np.zeros(3))
    est_xyz = np.array([np.asarray(poses[f].translation()) for f in frames])
    gt_xyz = np.array([np.asarray(groundtruth.poses[f].translation()) for f in frames])
    singular = np.linalg.svd(gt_xyz - gt_xyz.mean(axis=0), compute_uv=False)
    if len(frames) >= 3 and singular[1] > COLLINEAR_RATIO * singular[0]:
        return frames, umeyama_alignment(est_xyz, gt_xyz)
    return frames, rotation_average_alignment(
        np.array([poses[f].rotation().matrix() for f in frames]),
        np.array([groundtruth.poses[f].rotation().matrix() for f in frames]),
        est_xyz,
        gt_xyz,
    )


def line_errors(
    lines: Mapping[int, tuple[np.ndarray, np.ndarray]],
    groundtruth: GroundTruth,
    alignment: Alignment,
) -> dict[int, tuple[float, float]]:
    """``{id: (angle deg, distance m)}`` of the estimated lines that have a true counterpart."""
    out: dict[int, tuple[float, float]] = {}
    for line_id, (d, m) in lines.items():
        if line_id not in groundtruth.lines:
            continue
        d_al, m_al = alignment.apply_line(np.asarray(d, float), np.asarray(m, float))
        p, q = np.asarray(groundtruth.lines[line_id], dtype=float)
        out[line_id] = (
            line_angle_deg(d_al, q - p),
            point_line_distance(0.5 * (p + q), d_al, m_al),
        )
    return out


def endpoint_errors(
    endpoints_world: np.ndarray, true_segment: np.ndarray, alignment: Alignment
) -> tuple[float, float]:
    """Distance of each true endpoint (p, q) to the nearer aligned estimated extent endpoint."""
    est = alignment.apply_point(np.asarray(endpoints_world, dtype=float).reshape(2, 3))
    true = np.asarray(true_segment, dtype=float).reshape(2, 3)
    dist = np.linalg.norm(true[:, None, :] - est[None, :, :], axis=2).min(axis=1)
    return float(dist[0]), float(dist[1])


def extent_excess_m(endpoints_world: np.ndarray, true_segment: np.ndarray) -> float:
    """``|extent| − (1.5·|q − p| + 0.3 m)`` of one line (≤ 0: within the acceptance bound)."""
    est = np.asarray(endpoints_world, dtype=float).reshape(2, 3)
    true = np.asarray(true_segment, dtype=float).reshape(2, 3)
    bound = EXTENT_LENGTH_FACTOR * float(np.linalg.norm(true[1] - true[0]))
    return float(np.linalg.norm(est[1] - est[0])) - (bound + EXTENT_LENGTH_SLACK_M)


def evaluate(
    poses: Mapping[int, gtsam.Pose3],
    lines: Mapping[int, tuple[np.ndarray, np.ndarray]],
    groundtruth: GroundTruth,
    observed_ids: Iterable[int] | None = None,
    reprojection_rmse_px: float = math.nan,
) -> EvaluationReport:
    """Compute the metrics of estimated poses and lines against ground truth.

    ``poses`` is ``{frame: world_T_camera}``, ``lines`` is ``{id: (d, m)}``.

    ``observed_ids`` is the set of line ids that could have been estimated (default: all true
    lines). Estimated lines without a true counterpart are ignored by the line metrics.
    """
    frames, alignment = align_to_groundtruth(poses, groundtruth)
    if frames:
        est_xyz = np.array([np.asarray(poses[f].translation()) for f in frames])
        gt_xyz = np.array([np.asarray(groundtruth.poses[f].translation()) for f in frames])
        residual = np.linalg.norm(alignment.apply_point(est_xyz) - gt_xyz, axis=1)
        ate_rmse = float(np.sqrt(np.mean(residual**2)))
        ate_max = float(residual.max())
        ate_sim3 = umeyama_scale_rmse(est_xyz, gt_xyz) if len(frames) >= 3 else math.nan
    else:
        ate_rmse = ate_max = ate_sim3 = math.nan

    rpe_t, rpe_r = [], []
    for f_i, f_j in zip(frames[:-1], frames[1:], strict=True):
        gt_rel = groundtruth.poses[f_i].between(groundtruth.poses[f_j])
        est_rel = poses[f_i].between(poses[f_j])
        error = gt_rel.between(est_rel)
        rpe_t.append(float(np.linalg.norm(error.translation())))
        rpe_r.append(rotation_angle_deg(error.rotation()))
    rpe_t_rmse = float(np.sqrt(np.mean(np.square(rpe_t)))) if rpe_t else math.nan
    rpe_r_rmse = float(np.sqrt(np.mean(np.square(rpe_r)))) if rpe_r else math.nan

    observed = set(groundtruth.lines) if observed_ids is None else set(observed_ids)
    observed &= set(groundtruth.lines)
    errors = line_errors(lines, groundtruth, alignment)
    angles = [angle for angle, _ in errors.values()]
    distances = [distance for _, distance in errors.values()]
    estimated = sum(1 for line_id in errors if line_id in observed)
    return EvaluationReport(
        poses_matched=len(frames),
        ate_rmse_m=ate_rmse,
        ate_max_m=ate_max,
        ate_sim3_rmse_m=ate_sim3,
        rpe_translation_rmse_m=rpe_t_rmse,
        rpe_rotation_rmse_deg=rpe_r_rmse,
        line_angle_deg_median=_percentile(angles, 50),
        line_angle_deg_p90=_percentile(angles, 90),
        line_dist_m_median=_percentile(distances, 50),
        line_dist_m_p90=_percentile(distances, 90),
        lines_estimated=estimated,
        lines_observed=len(observed),
        lines_estimated_fraction=estimated / len(observed) if observed else math.nan,
        reprojection_rmse_px=float(reprojection_rmse_px),
    )


def evaluate_map(
    line_map: LineMap,
    groundtruth: GroundTruth,
    log: tuple[SegmentLogHeader, Sequence[Frame]] | None = None,
    *,
    estimability: Mapping[int, LineEstimability] | None = None,
    estimability_config: EstimabilityConfig | None = None,
) -> EvaluationReport:
    """Evaluate a :class:`LineMap` (see the module docstring for every metric).

    The observed ids and the reprojection RMSE come from the map's stats when present. With
    ``log = (header, frames)`` (the segment log the map was made from) the estimable coverage
    and the outlier metrics are computed too; ``estimability`` (the result of
    :func:`linebackend.estimability.estimable_lines` on that log) saves computing it again.
    The map is read with defaults, so maps without ``quality``, ``in_graph`` or
    ``stats["removed_observations"]`` work (quality "good", nothing removed).
    """
    observed = line_map.stats.get("observed_track_ids")
    rmse = line_map.stats.get("reprojection_rmse_px")
    poses = line_map.pose_by_frame()
    report = evaluate(
        poses,
        {line.id: (line.direction, line.moment) for line in line_map.lines},
        groundtruth,
        observed_ids=None if observed is None else [int(i) for i in observed],
        reprojection_rmse_px=math.nan if rmse is None else float(rmse),
    )
    _, alignment = align_to_groundtruth(poses, groundtruth)
    mapped = {line.id: line for line in line_map.lines if line.id in groundtruth.lines}
    endpoint = {
        line_id: endpoint_errors(line.endpoints_world, groundtruth.lines[line_id], alignment)
        for line_id, line in mapped.items()
    }
    excess = [
        extent_excess_m(line.endpoints_world, groundtruth.lines[line_id])
        for line_id, line in mapped.items()
    ]
    report = replace(
        report,
        endpoint_error_m_median=_percentile([e for pair in endpoint.values() for e in pair], 50),
        max_extent_excess_m=max(excess) if excess else math.nan,
    )
    if log is None:
        return report

    header, frames = log
    config = EstimabilityConfig() if estimability_config is None else estimability_config
    table = observation_table(header, frames, groundtruth, config)
    if estimability is None:
        estimability = estimable_lines(header, frames, groundtruth, config, table=table)
    estimable = {i for i, record in estimability.items() if record.estimable}
    estimable_mapped = sorted(estimable & set(mapped))
    not_estimable = [line for line_id, line in mapped.items() if line_id not in estimable]
    errors = line_errors(
        {i: (mapped[i].direction, mapped[i].moment) for i in estimable_mapped},
        groundtruth,
        alignment,
    )
    report = replace(
        report,
        estimable_lines=len(estimable),
        estimable_mapped=len(estimable_mapped),
        estimable_coverage=len(estimable_mapped) / len(estimable) if estimable else math.nan,
        mapped_not_estimable=len(not_estimable),
        mapped_not_estimable_flagged_weak=sum(
            1 for line in not_estimable if getattr(line, "quality", "good") == "weak"
        ),
        line_angle_deg_median_estimable=_percentile([a for a, _ in errors.values()], 50),
        line_dist_m_median_estimable=_percentile([d for _, d in errors.values()], 50),
        endpoint_error_m_median_estimable=_percentile(
            [e for i in estimable_mapped for e in endpoint[i]], 50
        ),
    )
    return replace(report, **_outlier_metrics(line_map, groundtruth, frames, table))


def _outlier_metrics(line_map: LineMap, groundtruth: GroundTruth, frames: Sequence[Frame],
                     table: ObservationTable) -> dict:
    """``wrong_associations``, ``wrong_associations_out`` and ``correct_observations_removed``."""
    frame_parts, row_parts, track_parts, label_parts = [], [], [], []
    labels = groundtruth.source_line_ids
    for frame in frames:
        track_ids = np.asarray(frame.track_ids, dtype=np.int64).reshape(-1)
        rows = frame.row_indices()
        keep = track_ids != UNASSOCIATED_TRACK_ID
        frame_parts.append(np.full(int(keep.sum()), frame.frame, dtype=np.int64))
        row_parts.append(rows[keep])
        track_parts.append(track_ids[keep])
        if labels is not None:
            frame_labels = labels.get(frame.frame)
            if frame_labels is None or (len(rows) and rows.max() >= len(frame_labels)):
                raise ValueError(
                    f"the ground truth's source_line_ids do not cover frame {frame.frame} "
                    "of the log (another log?)"
                )
            label_parts.append(np.asarray(frame_labels, dtype=np.int64)[rows[keep]])
    frame_idx = np.concatenate(frame_parts) if frame_parts else np.zeros(0, dtype=np.int64)
    row_idx = np.concatenate(row_parts) if row_parts else np.zeros(0, dtype=np.int64)
    track = np.concatenate(track_parts) if track_parts else np.zeros(0, dtype=np.int64)

    removed_pairs = np.asarray(line_map.stats.get("removed_observations") or [],
                               dtype=np.int64).reshape(-1, 2)
    span = int(max(row_idx.max(initial=-1), removed_pairs[:, 1].max(initial=-1))) + 1
    removed = np.isin(frame_idx * span + row_idx, removed_pairs[:, 0] * span + removed_pairs[:, 1])
    on_mapped = np.isin(track, np.array([line.id for line in line_map.lines], dtype=np.int64))
    in_map = on_mapped & ~removed

    # the geometric test (estimable note, step 1), by (frame, row)
    correct_keys = table.frame[table.correct] * span + table.row[table.correct]
    fits = np.isin(frame_idx * span + row_idx, correct_keys)
    if labels is not None:
        label = np.concatenate(label_parts) if label_parts else np.zeros(0, dtype=np.int64)
        wrong = track != label
        correct = ~wrong
        separable = wrong & ~fits
    else:
        wrong = separable = None
        correct = fits

    def fraction(numerator: np.ndarray, denominator: np.ndarray) -> float:
        count = int(denominator.sum())
        return float((numerator & denominator).sum()) / count if count else math.nan

    return {
        "wrong_associations": None if wrong is None else int(wrong.sum()),
        "wrong_associations_out": math.nan if wrong is None else fraction(~in_map, wrong),
        "wrong_associations_separable": None if separable is None else int(separable.sum()),
        "separable_wrong_associations_out":
            math.nan if separable is None else fraction(~in_map, separable),
        "correct_observations_removed": fraction(removed, correct & on_mapped),
    }
