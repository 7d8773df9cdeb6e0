"""Linear N-view line triangulation with the initialisation gates of a line landmark.

Conventions
-----------
- Camera poses are T_world_camera, passed as rotations ``world_R_camera`` ``(n, 3, 3)`` and
  camera centres ``world_t_camera`` ``(n, 3)``; camera x right, y down, z forward.
- Pixels ``[x1, y1, x2, y2]`` with the origin at the centre of the top-left pixel, so a camera
  point X projects to ``K X / Z``.
- Lines are Plücker lines, unit direction ``d`` and moment ``m = p × d``; homogeneous points
  and planes are ``[x, y, z, w]``.

Method
------
Each segment's endpoints ``a, b`` give the image line ``l = a × b`` (homogeneous pixels) and
its back-projection plane, normal ``n_c = Kᵀ l`` in the camera, ``π = [R n_c, −(R n_c)·t]`` in
the world. The line is the 2-D null space of the stacked (unit-normal) planes, taken from the
two smallest right singular vectors of the ``(n, 4)`` matrix after centring and scaling the
world on the camera centres (for conditioning). The two null vectors are homogeneous points
``A, B`` spanning the line: ``d = A_w B_xyz − B_w A_xyz``, ``m = A_xyz × B_xyz``.

Gates (:class:`TriangulationConfig`), in order: at least ``min_views`` distinct views; the
largest angle between two observation planes at least ``min_plane_angle_deg`` (limap uses 1°;
a line parallel to the motion has all its planes equal); every observation's worst endpoint
distance to the reprojected line at most ``max_reprojection_px`` — the worst observation is
dropped and the line re-triangulated while at most ``max_rejected_fraction`` of the views are
dropped (wrong associations); the points of the line on the endpoint rays in front of every
inlier camera by at least ``min_depth_m``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

#: Number of pixel coordinates of a segment, [x1, y1, x2, y2].
SEGMENT_DIM = 4


class TriangulationStatus(enum.Enum):
    """Outcome of :func:`triangulate_line`."""

    OK = "ok"
    TOO_FEW_VIEWS = "too_few_views"
    SMALL_ANGLE = "small_angle"
    DEGENERATE = "degenerate"
    LARGE_ERROR = "large_error"
    NEGATIVE_DEPTH = "negative_depth"


@dataclass(frozen=True)
class TriangulationConfig:
    """Gates of the line initialisation (see the module docstring).

    ``max_reprojection_px`` is the largest endpoint distance (px) accepted for an inlier view;
    the default 5 px is 5 σ at the standard σ = 1 px: a correct view almost never exceeds it,
    a wrong association almost always does.
    """

    min_views: int = 3
    min_plane_angle_deg: float = 1.0
    max_reprojection_px: float = 5.0
    min_depth_m: float = 0.05
    max_rejected_fraction: float = 0.34


@dataclass(frozen=True, eq=False)
class TriangulationResult:
    """A triangulated line and how it fared at the gates.

    ``direction``/``moment`` are NaN when no line could be computed. ``inliers`` is a boolean
    ``(n,)`` mask over the input views; ``extent_world`` is ``(2, 3)``: the extreme points of
    the inliers' back-projected endpoints on the line. ``errors_px`` holds each view's worst
    endpoint distance (px).
    """

    status: TriangulationStatus
    direction: np.ndarray
    moment: np.ndarray
    inliers: np.ndarray
    errors_px: np.ndarray
    max_plane_angle_deg: float
    extent_world: np.ndarray

    @property
    def ok(self) -> bool:
        """Whether the line passed every gate."""
        return self.status is TriangulationStatus.OK


def backprojection_planes(
    K: np.ndarray,  # noqa: N803 - the standard name of the intrinsic matrix
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
) -> np.ndarray:
    """World planes ``[nx, ny, nz, w]`` (unit normal) through each camera centre and segment."""
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    ones = np.ones(len(segments))
    a = np.column_stack([segments[:, 0], segments[:, 1], ones])
    b = np.column_stack([segments[:, 2], segments[:, 3], ones])
    image_lines = np.cross(a, b)
    normals_camera = image_lines @ K  # (Kᵀ l)ᵀ = lᵀ K
    normals_world = np.einsum("nij,nj->ni", world_R_camera, normals_camera)
    norms = np.linalg.norm(normals_world, axis=1, keepdims=True)
    normals_world = normals_world / np.maximum(norms, 1e-300)
    offsets = -np.einsum("ni,ni->n", normals_world, world_t_camera)
    return np.column_stack([normals_world, offsets])


def max_plane_angle_deg(normals: np.ndarray) -> float:
    """Largest angle (deg, in [0, 90]) between two unoriented plane normals."""
    normals = np.asarray(normals, dtype=float)
    if len(normals) < 2:
        return 0.0
    if len(normals) > 64:  # subsample evenly: the extreme pair is spread over the track
        normals = normals[np.linspace(0, len(normals) - 1, 64).round().astype(int)]
    cosines = np.abs(normals @ normals.T)
    return math.degrees(math.acos(min(1.0, float(cosines.min()))))


def line_from_planes_svd(planes: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares line (d, m = p × d, |d| = 1) of ≥ 2 planes ``[n, w]`` (world).

    Returns the line and the ratio of the second-smallest to the third-smallest singular value
    (small means a well-defined 2-D null space). NaNs when the line is at infinity.
    """
    planes = np.asarray(planes, dtype=float)
    _, _, vt = np.linalg.svd(planes, full_matrices=True)
    a, b = vt[-2], vt[-1]
    d = a[3] * b[:3] - b[3] * a[:3]
    m = np.cross(a[:3], b[:3])
    norm = float(np.linalg.norm(d))
    if norm < 1e-12:
        return np.full(3, np.nan), np.full(3, np.nan), math.inf
    singular = np.linalg.svd(planes, compute_uv=False)
    ratio = float(singular[-2] / singular[-3]) if len(singular) >= 3 and singular[-3] > 0 else 0.0
    return d / norm, m / norm, ratio


def _conditioned_line(
    planes: np.ndarray, centre: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate in the frame X' = (X − centre)/scale, return the line in the world."""
    conditioned = planes.copy()
    conditioned[:, 3] = (planes[:, 3] + planes[:, :3] @ centre) / scale
    d, m_scaled, _ = line_from_planes_svd(conditioned)
    return d, scale * m_scaled + np.cross(centre, d)


def reprojection_errors_px(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
) -> np.ndarray:
    """Signed distances (px) ``(n, 2)`` of each segment's endpoints to the projected line.

    The camera-frame moment is ``m_c = Rᵀ (m − t × d)``; the image line is ``l ∝ K⁻ᵀ m_c``.
    """
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    m_camera = np.einsum("nji,nj->ni", world_R_camera, m - np.cross(world_t_camera, d))
    image_lines = np.linalg.solve(K.T, m_camera.T).T
    norms = np.maximum(np.linalg.norm(image_lines[:, :2], axis=1), 1e-300)
    e1 = image_lines[:, 0] * segments[:, 0] + image_lines[:, 1] * segments[:, 1] + image_lines[:, 2]
    e2 = image_lines[:, 0] * segments[:, 2] + image_lines[:, 1] * segments[:, 3] + image_lines[:, 2]
    return np.column_stack([e1, e2]) / norms[:, None]


def endpoint_points_on_line(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Locate each endpoint ray's closest point on the line and its depth.

    Returns ``lambdas (n, 2)`` (point = p0 + λ d, p0 = d × m the point of the line closest to
    the origin) and the depths ``(n, 2)`` of those points in their cameras.
    """
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    n = len(segments)
    p0 = np.cross(d, m)
    K_inv = np.linalg.inv(K)  # noqa: N806
    lambdas = np.empty((n, 2))
    depths = np.empty((n, 2))
    for k, (cols) in enumerate(((0, 1), (2, 3))):
        pixels = np.column_stack([segments[:, cols[0]], segments[:, cols[1]], np.ones(n)])
        rays = np.einsum("nij,nj->ni", world_R_camera, pixels @ K_inv.T)
        # Minimise |p0 + λ d − (c + s r)|²:
        # [[1, −d·r], [d·r, −r·r]] [λ, s] = [d·w, r·w], w = c − p0.
        w = world_t_camera - p0
        dr = rays @ d
        rr = np.einsum("ni,ni->n", rays, rays)
        dw = w @ d
        rw = np.einsum("ni,ni->n", rays, w)
        det = -rr + dr * dr
        det = np.where(np.abs(det) < 1e-12, np.nan, det)
        lam = (-rr * dw + dr * rw) / det
        points = p0 + lam[:, None] * d
        depth = np.einsum("nji,nj->ni", world_R_camera, points - world_t_camera)[:, 2]
        lambdas[:, k] = lam
        depths[:, k] = depth
    return lambdas, depths


def triangulate_line(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    config: TriangulationConfig = TriangulationConfig(),  # noqa: B008 - frozen dataclass
) -> TriangulationResult:
    """Triangulate one track from its views and apply the gates (module docstring).

    ``world_R_camera`` ``(n, 3, 3)``, ``world_t_camera`` ``(n, 3)`` and ``segments_px``
    ``(n, 4)`` are row-aligned, one row per view (distinct frames).
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    n = len(segments)
    nan3 = np.full(3, np.nan)
    inliers = np.ones(n, dtype=bool)
    errors = np.full(n, np.nan)

    def result(status, d=nan3, m=nan3, angle=0.0, extent=None):
        return TriangulationResult(
            status=status,
            direction=d,
            moment=m,
            inliers=inliers.copy(),
            errors_px=errors.copy(),
            max_plane_angle_deg=angle,
            extent_world=np.full((2, 3), np.nan) if extent is None else extent,
        )

    if n < config.min_views:
        return result(TriangulationStatus.TOO_FEW_VIEWS)
    planes = backprojection_planes(K, rotations, centres, segments)
    angle = max_plane_angle_deg(planes[:, :3])
    if not np.all(np.isfinite(planes)) or angle < config.min_plane_angle_deg:
        return result(TriangulationStatus.SMALL_ANGLE, angle=angle)
    centre = centres.mean(axis=0)
    scale = max(float(np.max(np.linalg.norm(centres - centre, axis=1))), 1e-3)
    max_rejected = int(math.floor(config.max_rejected_fraction * n))
    while True:
        d, m = _conditioned_line(planes[inliers], centre, scale)
        if not np.all(np.isfinite(d)):
            return result(TriangulationStatus.DEGENERATE, angle=angle)
        errors = np.max(
            np.abs(reprojection_errors_px(K, rotations, centres, segments, d, m)), axis=1
        )
        inlier_errors = np.where(inliers, errors, -np.inf)
        worst = int(np.argmax(inlier_errors))
        if inlier_errors[worst] <= config.max_reprojection_px:
            break
        if (n - inliers.sum()) + 1 > max_rejected or inliers.sum() - 1 < config.min_views:
            return result(TriangulationStatus.LARGE_ERROR, d, m, angle)
        inliers[worst] = False
        angle = max_plane_angle_deg(planes[inliers, :3])
        if angle < config.min_plane_angle_deg:
            return result(TriangulationStatus.SMALL_ANGLE, d, m, angle)
    lambdas, depths = endpoint_points_on_line(
        K, rotations[inliers], centres[inliers], segments[inliers], d, m
    )
    if not np.all(np.isfinite(depths)) or depths.min() < config.min_depth_m:
        return result(TriangulationStatus.NEGATIVE_DEPTH, d, m, angle)
    p0 = np.cross(d, m)
    extent = np.array([p0 + lambdas.min() * d, p0 + lambdas.max() * d])
    return result(TriangulationStatus.OK, d, m, angle, extent)
