"""Which true lines does a log determine? The "estimable" test of a synthetic log.

Coverage means something only against the lines a perfect backend could map: a line seen from
one straight aisle, parallel to the motion, has all its back-projection planes equal and no
backend can place it. This module implements the test of the project's note
``estimable-lines.md`` (the shared guide) with the thresholds as parameters
(:class:`EstimabilityConfig`):

1. An observation (a segment row whose track id is the line's id) is *correct* when both of its
   endpoints lie within ``max(correct_min_px, correct_sigmas·σ)`` (3 px, 4σ) of the projection
   of the true line at the true pose (σ: the log's pixel σ). Wrong associations and clutter are
   left out. The distances are the line reprojection factor's own error.
2. With the true line's orthonormal representation (U, W) (world frame, the factor's
   convention: ``U = [m/|m|, d/|d|, m×d/|m×d|]``, ``W ∝ (|m|, |d|)``), ``J_k`` is the factor's
   2×4 Jacobian of the endpoint distances w.r.t. the tangent ``[θ (3), φ]`` of ``U·Exp(θ)``,
   ``W·R(φ)``, and the information is ``I = Σ_k J_kᵀ J_k / σ²`` over every correct observation.
   A log with σ = 0 (exact segments) uses ``nominal_pixel_sigma`` (1 px) here. By default
   (``centre_on_cameras``) the world origin is first moved to the camera centroid ``c`` of
   step 4: the σ of steps 3–4 are the same in any frame (measured: 3e-9 relative), but at a
   line through the world origin (``m = 0``) the rotation θ2 of ``U`` about the direction moves
   nothing and ``I`` is exactly singular in the world frame — a gauge of the parametrisation,
   not of the data (the room scene has 10 such lines, all well observed).
3. Direction: ``U·Exp(θ)`` moves the direction ``u2`` by ``U·(θ × e2) = −θ3 u1 + θ1 u3``, so
   with ``C = I⁻¹`` the direction's angular covariance is ``C[[0, 2], [0, 2]]``; its σ is the
   square root of the largest eigenvalue (degrees).
4. Position: ``c`` is the centroid of the camera centres of the frames with a correct
   observation, ``x(θ, φ)`` the point of the line closest to ``c``; with ``J_x = ∂x/∂(θ, φ)``
   (analytic, :func:`closest_point_and_jacobian`) the position σ is the square root of the
   largest eigenvalue of ``J_x C J_xᵀ``, and the ratio is that σ over ``|x − c|``.
5. Estimable: at least ``min_observations`` (3) observations, at least ``min_correct`` (2)
   correct ones, ``cond(I) < max_condition`` (1e12), direction σ ≤ ``max_direction_sigma_deg``
   (2°) and position ratio ≤ ``max_position_sigma_ratio`` (0.1).

Everything is vectorised over the observations (one evaluation of the factor's numpy kernel for
the whole log) and over the lines; only numpy is used (poses are read from ``gtsam.Pose3``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from linebackend.geometry import DEGENERATE_RTOL, orthonormal_from_plucker
from linebackend.triangulation import line_reprojection_errors
from linebackend.types import Frame, GroundTruth, SegmentLogHeader

#: Tangent dimension of a line on the orthonormal manifold, [θ (3), φ (1)].
LINE_TANGENT_DIM = 4


@dataclass(frozen=True)
class EstimabilityConfig:
    """Thresholds of the estimable test (defaults: those of the project's note)."""

    #: an observation is correct when both endpoint distances are at most
    #: ``max(correct_min_px, correct_sigmas · σ)`` pixels
    correct_min_px: float = 3.0
    correct_sigmas: float = 4.0
    #: σ (px) used for the information when the log's pixel σ is 0 (exact segments)
    nominal_pixel_sigma: float = 1.0
    min_observations: int = 3
    min_correct: int = 2
    max_condition: float = 1e12
    max_direction_sigma_deg: float = 2.0
    max_position_sigma_ratio: float = 0.1
    #: evaluate (U, W) and the Jacobians with the world origin moved to the line's camera
    #: centroid ``c``. Direction and position σ are the same in any frame (to first order), but
    #: ``cond(I)`` is not: at a line through the world origin ``m = 0`` and θ2 (the rotation of
    #: ``U`` about the direction) moves nothing, so ``I`` is exactly singular there (10 of the
    #: room scene's lines). ``False``: the world frame, literally.
    centre_on_cameras: bool = True


@dataclass(frozen=True)
class LineEstimability:
    """The estimable test of one true line.

    ``direction_sigma_deg`` and ``position_sigma_ratio`` are ``inf`` when the information is
    singular or ill-conditioned (or there is no correct observation); ``reason`` says why a line
    is not estimable (the first failed criterion, in the order of the note) and is ``None`` for
    an estimable line. ``position_sigma_m`` is the position σ (m), ``distance_m`` the distance
    ``|x − c|`` of the line to the centroid of the observing cameras, ``condition`` ``cond(I)``.
    """

    id: int
    estimable: bool
    direction_sigma_deg: float
    position_sigma_ratio: float
    n_observations: int
    n_correct: int
    reason: str | None = None
    position_sigma_m: float = math.inf
    distance_m: float = math.nan
    condition: float = math.inf


@dataclass(frozen=True, eq=False)
class ObservationTable:
    """Every segment row of a log that names a true line, flattened (row-aligned arrays).

    ``frame`` and ``row`` name the observation (``row`` is the file row, ``Frame.rows``),
    ``line`` is the index into ``line_ids`` (and into ``U``, ``w``: the true lines' orthonormal
    representations, :func:`true_orthonormal`), ``has_pose`` whether the frame has a true pose,
    ``errors_px`` the ``(n, 2)`` endpoint distances to the true line's projection (NaN without a
    true pose), ``correct`` the test of step 1, ``rotations`` and ``centres`` the true camera
    poses ``(n, 3, 3)``, ``(n, 3)`` (identity and NaN without a true pose), ``segments_px`` the
    ``(n, 4)`` endpoints.
    """

    line_ids: np.ndarray
    U: np.ndarray  # noqa: N815 - the name of the note
    w: np.ndarray
    frame: np.ndarray
    row: np.ndarray
    line: np.ndarray
    has_pose: np.ndarray
    errors_px: np.ndarray
    correct: np.ndarray
    rotations: np.ndarray
    centres: np.ndarray
    segments_px: np.ndarray
    intrinsics: np.ndarray


def pixel_sigma_of(header: SegmentLogHeader, config: EstimabilityConfig) -> tuple[float, float]:
    """Return ``(σ for the correctness threshold, σ for the information)`` of a log."""
    sigma = float(header.pixel_sigma)
    return sigma, sigma if sigma > 0.0 else float(config.nominal_pixel_sigma)


def true_orthonormal(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal representations of true segments ``(k, 2, 3)`` (endpoints p, q), vectorised.

    Returns ``U (k, 3, 3)`` and ``w (k, 2)`` = (cos, sin) of W, the same numbers as
    :func:`linebackend.geometry.orthonormal_from_plucker` of ``d = (q − p)/|q − p|``,
    ``m = p × d`` (which handles the lines through the origin).
    """
    seg = np.asarray(segments, dtype=float).reshape(-1, 2, 3)
    p, q = seg[:, 0], seg[:, 1]
    d = (q - p) / np.linalg.norm(q - p, axis=1, keepdims=True)
    m = np.cross(p, d)
    m = m - np.sum(m * d, axis=1, keepdims=True) * d
    m_norm = np.linalg.norm(m, axis=1)
    through_origin = m_norm <= DEGENERATE_RTOL
    u1 = m / np.where(through_origin, 1.0, m_norm)[:, None]
    w = np.stack([m_norm, np.ones_like(m_norm)], axis=1) / np.hypot(m_norm, 1.0)[:, None]
    U = np.stack([u1, d, np.cross(u1, d)], axis=2)  # noqa: N806
    for i in np.flatnonzero(through_origin):
        U[i], w[i] = orthonormal_from_plucker(d[i], m[i])
    return U, w


def observation_jacobians(
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    U: np.ndarray,  # noqa: N803 - the name of the note
    w_cos_sin: np.ndarray,
    intrinsics_fx_fy_cx_cy: np.ndarray,
    segments_px: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Endpoint distances and their 2×4 Jacobians w.r.t. the line tangent, vectorised.

    Inputs as :func:`linebackend.triangulation.line_reprojection_errors` (broadcast to ``n``
    rows). Returns ``(e (n, 2), J (n, 2, 4), degenerate (n,))`` with ``J = [e_D_U | e_D_W]``,
    the tangent ``[θ, φ]`` of ``U·Exp(θ)``, ``W·R(φ)``; degenerate rows (collapsed images)
    have zero Jacobians and a constant error.
    """
    segments = np.asarray(segments_px, dtype=float).reshape(-1, 4)
    n = len(segments)
    rotations = np.broadcast_to(np.asarray(world_R_camera, dtype=float), (n, 3, 3))
    centres = np.broadcast_to(np.asarray(world_t_camera, dtype=float), (n, 3))
    e, _, e_D_U, e_D_W, degenerate = line_reprojection_errors(  # noqa: N806
        rotations,
        centres,
        np.broadcast_to(np.asarray(U, dtype=float), (n, 3, 3)),
        np.broadcast_to(np.asarray(w_cos_sin, dtype=float), (n, 2)),
        np.broadcast_to(np.asarray(intrinsics_fx_fy_cx_cy, dtype=float), (n, 4)),
        segments,
    )
    jac = np.concatenate([np.asarray(e_D_U).reshape(n, 2, 3), np.asarray(e_D_W).reshape(n, 2, 1)],
                         axis=2)
    degenerate = np.asarray(degenerate, dtype=bool).reshape(n)
    jac[degenerate] = 0.0
    return np.asarray(e).reshape(n, 2), jac, degenerate


def closest_point_and_jacobian(
    U: np.ndarray,  # noqa: N803 - the name of the note
    w_cos_sin: np.ndarray,
    c: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Point ``x`` of the line (U, W) closest to ``c`` and ``∂x/∂[θ, φ]``, vectorised over lines.

    ``U`` is ``(k, 3, 3)``, ``w_cos_sin`` ``(k, 2)``, ``c`` ``(k, 3)``; returns ``x (k, 3)`` and
    ``J_x (k, 3, 4)``. With ``d = w2 u2``, ``m = w1 u1``: ``x = (d × m + (c·d) d) / |d|²``; the
    tangent moves ``d`` by ``[w2 u3, 0, −w2 u1, w1 u2]`` and ``m`` by ``[0, −w1 u3, w1 u2,
    −w2 u1]`` (columns θ1, θ2, θ3, φ; :func:`linebackend.geometry.plucker_D_orthonormal`).
    """
    U = np.asarray(U, dtype=float).reshape(-1, 3, 3)  # noqa: N806
    w = np.asarray(w_cos_sin, dtype=float).reshape(-1, 2)
    c = np.asarray(c, dtype=float).reshape(-1, 3)
    u1, u2, u3 = U[:, :, 0], U[:, :, 1], U[:, :, 2]
    w1, w2 = w[:, :1], w[:, 1:]
    d = w2 * u2
    m = w1 * u1
    zero = np.zeros_like(u1)
    dd = np.stack([w2 * u3, zero, -w2 * u1, w1 * u2], axis=2)  # (k, 3, 4)
    dm = np.stack([zero, -w1 * u3, w1 * u2, -w2 * u1], axis=2)
    dd2 = np.sum(d * d, axis=1)[:, None]  # |d|², (k, 1)
    cd = np.sum(c * d, axis=1)[:, None]
    x = (np.cross(d, m) + cd * d) / dd2
    d_col = d[:, :, None]
    m_col = m[:, :, None]
    dx = (
        np.cross(dd, m_col, axis=1)
        + np.cross(d_col, dm, axis=1)
        + np.einsum("ki,kij->kj", c, dd)[:, None, :] * d_col
        + cd[:, :, None] * dd
    ) / dd2[:, :, None] - 2.0 * x[:, :, None] * np.einsum("ki,kij->kj", d, dd)[:, None, :] / dd2[
        :, :, None
    ]
    return x, dx


def _pose_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pose.rotation().matrix(), dtype=float), np.asarray(
        pose.translation(), dtype=float
    )


def observation_table(
    header: SegmentLogHeader,
    frames: Sequence[Frame],
    groundtruth: GroundTruth,
    config: EstimabilityConfig | None = None,
) -> ObservationTable:
    """Flatten the log's observations of true lines and test each one (steps 1 and 2)."""
    config = EstimabilityConfig() if config is None else config
    line_ids = np.array(sorted(groundtruth.lines), dtype=np.int64)
    frame_parts, row_parts, line_parts, seg_parts, pose_parts = [], [], [], [], []
    rotations, centres = [], []
    for frame in frames:
        track_ids = np.asarray(frame.track_ids, dtype=np.int64).reshape(-1)
        if len(track_ids) == 0 or len(line_ids) == 0:
            continue
        position = np.minimum(np.searchsorted(line_ids, track_ids), len(line_ids) - 1)
        keep = (track_ids >= 0) & (line_ids[position] == track_ids)
        if not keep.any():
            continue
        count = int(keep.sum())
        frame_parts.append(np.full(count, frame.frame, dtype=np.int64))
        row_parts.append(frame.row_indices()[keep])
        line_parts.append(position[keep])
        seg_parts.append(np.asarray(frame.segments_px, dtype=float).reshape(-1, 4)[keep])
        pose = groundtruth.poses.get(frame.frame)
        pose_parts.append(np.full(count, pose is not None))
        if pose is None:
            rotation, centre = np.eye(3), np.full(3, np.nan)
        else:
            rotation, centre = _pose_arrays(pose)
        rotations.append(np.broadcast_to(rotation, (count, 3, 3)))
        centres.append(np.broadcast_to(centre, (count, 3)))

    def _cat(parts, empty_shape, dtype):
        return np.concatenate(parts) if parts else np.zeros(empty_shape, dtype=dtype)

    frame_idx = _cat(frame_parts, (0,), np.int64)
    row_idx = _cat(row_parts, (0,), np.int64)
    line_idx = _cat(line_parts, (0,), np.int64)
    segments = _cat(seg_parts, (0, 4), float)
    has_pose = _cat(pose_parts, (0,), bool)
    rotation_rows = _cat(rotations, (0, 3, 3), float)
    centre_rows = _cat(centres, (0, 3), float)
    n = len(frame_idx)
    errors = np.full((n, 2), np.nan)
    correct = np.zeros(n, dtype=bool)
    u_all, w_all = true_orthonormal(
        np.array([groundtruth.lines[int(i)] for i in line_ids]).reshape(-1, 2, 3)
    )
    camera = header.camera
    intrinsics = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=float)
    if n and has_pose.any():
        sel = np.flatnonzero(has_pose)
        e, _, _, _, degenerate = line_reprojection_errors(
            rotation_rows[sel], centre_rows[sel], u_all[line_idx[sel]], w_all[line_idx[sel]],
            np.broadcast_to(intrinsics, (len(sel), 4)), segments[sel], with_jacobians=False,
        )
        sigma, _ = pixel_sigma_of(header, config)
        threshold = max(config.correct_min_px, config.correct_sigmas * sigma)
        errors[sel] = e
        correct[sel] = ~np.asarray(degenerate, dtype=bool) & np.all(np.abs(e) <= threshold, axis=1)
    return ObservationTable(
        line_ids=line_ids,
        U=u_all,
        w=w_all,
        frame=frame_idx,
        row=row_idx,
        line=line_idx,
        has_pose=has_pose,
        errors_px=errors,
        correct=correct,
        rotations=rotation_rows,
        centres=centre_rows,
        segments_px=segments,
        intrinsics=intrinsics,
    )


def _sum_by(index: np.ndarray, values: np.ndarray, count: int) -> np.ndarray:
    """Sum the rows of ``values`` (n, ...) by ``index`` into ``(count, ...)``."""
    flat = values.reshape(len(values), -1)
    out = np.zeros((count, flat.shape[1]))
    for column in range(flat.shape[1]):
        out[:, column] = np.bincount(index, weights=flat[:, column], minlength=count)
    return out.reshape((count, *values.shape[1:]))


def estimable_lines(
    header: SegmentLogHeader,
    frames: Sequence[Frame],
    groundtruth: GroundTruth,
    config: EstimabilityConfig | None = None,
    *,
    table: ObservationTable | None = None,
) -> dict[int, LineEstimability]:
    """Run the estimable test on every true line of ``groundtruth`` (see the module docstring).

    Parameters
    ----------
    header, frames
        The segment log (as read by :func:`linebackend.segment_log.read_segment_log`, or a
        simulated log's ``header`` and ``frames``).
    groundtruth
        True poses and segments; the observations of line ``id`` are the rows with track id
        ``id``. Frames without a true pose give no correct observation.
    config
        Thresholds (:class:`EstimabilityConfig`).
    table
        A precomputed :func:`observation_table` of the same inputs (optional).

    Returns
    -------
    dict of int to LineEstimability
        One record per true line id (lines never observed included).
    """
    config = EstimabilityConfig() if config is None else config
    if table is None:
        table = observation_table(header, frames, groundtruth, config)
    _, info_sigma = pixel_sigma_of(header, config)
    k = len(table.line_ids)
    n_obs = np.bincount(table.line, minlength=k)
    ok = np.flatnonzero(table.correct)
    line_ok = table.line[ok]
    n_correct = np.bincount(line_ok, minlength=k)

    # centroid of the camera centres of the frames with a correct observation (each frame once)
    once = ok
    if len(ok):
        pair_key = line_ok * (int(table.frame[ok].max()) + 1) + table.frame[ok]
        once = ok[np.unique(pair_key, return_index=True)[1]]
    n_frames = np.bincount(table.line[once], minlength=k)
    centroid = _sum_by(table.line[once], table.centres[once], k) / np.maximum(n_frames, 1)[
        :, None
    ]

    # information in the frame centred on the centroid (or the world frame), correct rows only
    if config.centre_on_cameras:
        origin = centroid
        shifted = np.array([groundtruth.lines[int(i)] for i in table.line_ids]).reshape(-1, 2, 3)
        u_lines, w_lines = true_orthonormal(shifted - origin[:, None, :])
    else:
        origin = np.zeros((k, 3))
        u_lines, w_lines = table.U, table.w
    _, jac, _ = observation_jacobians(
        table.rotations[ok], table.centres[ok] - origin[line_ok], u_lines[line_ok],
        w_lines[line_ok], table.intrinsics, table.segments_px[ok],
    )
    information = _sum_by(line_ok, np.einsum("nki,nkj->nij", jac, jac), k) / info_sigma**2

    with np.errstate(divide="ignore", invalid="ignore"):
        singular = np.linalg.svd(information, compute_uv=False) if k else np.zeros((0, 4))
        condition = np.where(singular[:, -1] > 0, singular[:, 0] / singular[:, -1], np.inf)
    condition[~np.isfinite(condition)] = np.inf
    usable = (condition < config.max_condition) & (n_correct > 0)
    direction_sigma = np.full(k, np.inf)
    position_sigma = np.full(k, np.inf)
    distance = np.full(k, np.nan)
    if usable.any():
        idx = np.flatnonzero(usable)
        cov = np.linalg.inv(information[idx])
        cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        dir_cov = cov[:, [0, 2]][:, :, [0, 2]]
        direction_sigma[idx] = np.degrees(np.sqrt(np.maximum(np.linalg.eigvalsh(dir_cov)[:, -1],
                                                             0.0)))
        x, jx = closest_point_and_jacobian(u_lines[idx], w_lines[idx],
                                           centroid[idx] - origin[idx])
        pos_cov = jx @ cov @ np.transpose(jx, (0, 2, 1))
        position_sigma[idx] = np.sqrt(np.maximum(np.linalg.eigvalsh(pos_cov)[:, -1], 0.0))
        distance[idx] = np.linalg.norm(x - (centroid[idx] - origin[idx]), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(distance > 0, position_sigma / distance, np.inf)
    ratio[~np.isfinite(ratio)] = np.inf

    out: dict[int, LineEstimability] = {}
    for i, line_id in enumerate(table.line_ids.tolist()):
        reason = None
        if n_obs[i] < config.min_observations:
            reason = f"{n_obs[i]} observations < {config.min_observations}"
        elif n_correct[i] < config.min_correct:
            reason = f"{n_correct[i]} correct observations < {config.min_correct}"
        elif not condition[i] < config.max_condition:
            reason = f"ill-conditioned information (cond {condition[i]:.3g})"
        elif not direction_sigma[i] <= config.max_direction_sigma_deg:
            reason = (f"direction sigma {direction_sigma[i]:.3g} deg > "
                      f"{config.max_direction_sigma_deg:g} deg")
        elif not ratio[i] <= config.max_position_sigma_ratio:
            reason = (f"position sigma {ratio[i]:.3g} of the distance > "
                      f"{config.max_position_sigma_ratio:g}")
        out[int(line_id)] = LineEstimability(
            id=int(line_id),
            estimable=reason is None,
            direction_sigma_deg=float(direction_sigma[i]),
            position_sigma_ratio=float(ratio[i]),
            n_observations=int(n_obs[i]),
            n_correct=int(n_correct[i]),
            reason=reason,
            position_sigma_m=float(position_sigma[i]),
            distance_m=float(distance[i]),
            condition=float(condition[i]),
        )
    return out


def estimable_ids(records: Mapping[int, LineEstimability]) -> set[int]:
    """Return the ids of the estimable lines of :func:`estimable_lines`' result."""
    return {line_id for line_id, record in records.items() if record.estimable}
