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
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import gtsam
import numpy as np

from linebackend.map_io import LineMap
from linebackend.types import GroundTruth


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
    frames = sorted(f for f in poses if f in groundtruth.poses)
    if frames:
        est_xyz = np.array([np.asarray(poses[f].translation()) for f in frames])
        gt_xyz = np.array([np.asarray(groundtruth.poses[f].translation()) for f in frames])
        singular = np.linalg.svd(gt_xyz - gt_xyz.mean(axis=0), compute_uv=False)
        if len(frames) >= 3 and singular[1] > COLLINEAR_RATIO * singular[0]:
            alignment = umeyama_alignment(est_xyz, gt_xyz)
        else:
            alignment = rotation_average_alignment(
                np.array([poses[f].rotation().matrix() for f in frames]),
                np.array([groundtruth.poses[f].rotation().matrix() for f in frames]),
                est_xyz,
                gt_xyz,
            )
        residual = np.linalg.norm(alignment.apply_point(est_xyz) - gt_xyz, axis=1)
        ate_rmse = float(np.sqrt(np.mean(residual**2)))
        ate_max = float(residual.max())
        ate_sim3 = umeyama_scale_rmse(est_xyz, gt_xyz) if len(frames) >= 3 else math.nan
    else:
        alignment = Alignment(np.eye(3), np.zeros(3))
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
    angles, distances = [], []
    estimated = 0
    for line_id, (d, m) in lines.items():
        if line_id not in groundtruth.lines:
            continue
        if line_id in observed:
            estimated += 1
        d_al, m_al = alignment.apply_line(np.asarray(d, float), np.asarray(m, float))
        p, q = np.asarray(groundtruth.lines[line_id], dtype=float)
        angles.append(line_angle_deg(d_al, q - p))
        distances.append(point_line_distance(0.5 * (p + q), d_al, m_al))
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


def evaluate_map(line_map: LineMap, groundtruth: GroundTruth) -> EvaluationReport:
    """Evaluate a :class:`LineMap`.

    The observed ids and the reprojection RMSE come from the map's stats when present.
    """
    observed = line_map.stats.get("observed_track_ids")
    rmse = line_map.stats.get("reprojection_rmse_px")
    return evaluate(
        line_map.pose_by_frame(),
        {line.id: (line.direction, line.moment) for line in line_map.lines},
        groundtruth,
        observed_ids=None if observed is None else [int(i) for i in observed],
        reprojection_rmse_px=math.nan if rmse is None else float(rmse),
    )
