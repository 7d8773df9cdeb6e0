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

The linear solution is then refined by a few Gauss–Newton steps on the endpoint distances
(poses fixed, :func:`refine_line`): the algebraic SVD solution weighs every plane alike and is
poor for short segments (measured on the room scene at σ = 1 px: median direction error 24° at
the first passing view count without refinement).

Gates (:class:`TriangulationConfig`), in order: at least ``min_views`` distinct views; the
largest angle between two observation planes at least ``min_plane_angle_deg`` (limap uses 1°;
a line parallel to the motion has all its planes equal); every observation's worst endpoint
distance to the reprojected line at most ``max_reprojection_px`` — the worst observation is
dropped and the line re-triangulated while at most ``max_rejected_fraction`` of the views are
dropped (wrong associations); the first-order uncertainty of the line (:func:`line_uncertainty`,
σ = ``pixel_sigma`` per endpoint, poses fixed) small enough: direction σ at most
``max_direction_sigma_deg`` and perpendicular position σ at most ``max_position_sigma_ratio``
times the line's distance to the cameras — the 1° plane-angle gate alone let through lines 25°
off (median) on the room scene, because short segments at 1 px noise barely constrain the
plane; with 2° / 0.1 the median initial error is about 1°, 90 % below 3.4°; last, the points
of the line on the endpoint rays in front of every inlier camera by at least ``min_depth_m``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from linebackend.factors import line_reprojection as _line_reprojection
from linebackend.geometry import orthonormal_from_plucker, plucker_D_orthonormal

#: Number of pixel coordinates of a segment, [x1, y1, x2, y2].
SEGMENT_DIM = 4


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (broadcast) 3-vectors along the last axis, the same arithmetic.

    ``np.cross`` spends most of its time in axis handling (measured: a third of a
    triangulation attempt); these are called thousands of times per log.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def line_reprojection_errors(
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    U: np.ndarray,  # noqa: N803
    w_cos_sin: np.ndarray,
    intrinsics_fx_fy_cx_cy: np.ndarray,
    segments_px: np.ndarray,
    *,
    with_jacobians: bool = True,
):
    """Vectorised errors and Jacobians of the line reprojection factor (same numbers as the factor).

    Adapter around :func:`linebackend.factors.line_reprojection.line_reprojection_errors`
    taking ``(n, 3, 3)`` rotations, ``(n, 3)`` translations, ``(n, 3, 3)`` U, ``(n, 2)``
    (cos, sin) of W, ``(n, 4)`` intrinsics and ``(n, 4)`` segments. Returns
    ``(e (n, 2), e_D_pose, e_D_U, e_D_W, degenerate)``.
    """
    n = len(segments_px)
    pose_rows = np.empty((n, 12))
    pose_rows[:, :9] = np.broadcast_to(world_R_camera, (n, 3, 3)).reshape(n, 9)
    pose_rows[:, 9:] = world_t_camera
    line_rows = np.empty((n, 11))
    line_rows[:, :9] = np.broadcast_to(U, (n, 3, 3)).reshape(n, 9)
    line_rows[:, 9:] = w_cos_sin
    measurement_rows = np.empty((n, 8))
    measurement_rows[:, :4] = intrinsics_fx_fy_cx_cy
    measurement_rows[:, 4:] = segments_px
    # The factor module takes component-major arrays, (12, n), (11, n) and (8, n).
    return _line_reprojection.line_reprojection_errors(
        np.ascontiguousarray(pose_rows.T),
        np.ascontiguousarray(line_rows.T),
        np.ascontiguousarray(measurement_rows.T),
        with_jacobians=with_jacobians,
    )


class TriangulationStatus(enum.Enum):
    """Outcome of :func:`triangulate_line`."""

    OK = "ok"
    TOO_FEW_VIEWS = "too_few_views"
    SMALL_ANGLE = "small_angle"
    DEGENERATE = "degenerate"
    LARGE_ERROR = "large_error"
    UNCERTAIN = "uncertain"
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
    refine_iterations: int = 3
    pixel_sigma: float = 1.0
    max_direction_sigma_deg: float = 2.0
    max_position_sigma_ratio: float = 0.1
    #: A line whose direction σ or position σ ratio exceeds the gate by this factor (or whose
    #: information is singular, cond > :data:`MAX_INFORMATION_CONDITION`) is *degenerate*: its
    #: views do not determine it (motion along the line), as opposed to merely *uncertain*.
    degenerate_factor: float = 10.0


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
    #: first-order uncertainty of the line from the information of all views given (inliers)
    uncertainty: LineUncertainty | None = None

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
    image_lines = _cross(a, b)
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


def line_from_planes_svd(planes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line (d, m = p × d, |d| = 1) of ≥ 2 planes ``[n, w]`` (world).

    The two right singular vectors of the smallest singular values are homogeneous points
    ``A, B`` spanning the line. NaNs when the line is at infinity.
    """
    planes = np.asarray(planes, dtype=float)
    # The 4×4 normal matrix has the same right singular vectors and is cheaper for many rows.
    _, vecs = np.linalg.eigh(planes.T @ planes)
    a, b = vecs[:, 1], vecs[:, 0]
    d = a[3] * b[:3] - b[3] * a[:3]
    m = _cross(a[:3], b[:3])
    norm = float(np.linalg.norm(d))
    if norm < 1e-12:
        return np.full(3, np.nan), np.full(3, np.nan)
    return d / norm, m / norm


def _conditioned_line(
    planes: np.ndarray, centre: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate in the frame X' = (X − centre)/scale, return the line in the world."""
    conditioned = planes.copy()
    conditioned[:, 3] = (planes[:, 3] + planes[:, :3] @ centre) / scale
    d, m_scaled = line_from_planes_svd(conditioned)
    return d, scale * m_scaled + _cross(centre, d)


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
    m_camera = np.einsum("nji,nj->ni", world_R_camera, m - _cross(world_t_camera, d))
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
    p0 = _cross(d, m)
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


def line_errors_and_jacobian(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    rot_u: np.ndarray,
    w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Endpoint distances ``(n, 2)`` and their Jacobian ``(n, 2, 4)`` w.r.t. the line's tangent.

    The line is ``(U, w)`` (``d = w2 u2``, ``m = w1 u1``), the tangent [θ (3), φ (1)] of the
    update ``U·Exp(θ)``, ``W·R(φ)``; poses fixed. Chain: ``m_c = Rᵀ (m − t × d)``,
    ``l = K⁻ᵀ m_c``, ``e_k = x_k·l / |l_12|``, ``∂e_k/∂l = (x_k − e_k (l1, l2, 0)/ρ)/ρ``.
    """
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    n = len(segments)
    u = np.asarray(rot_u, dtype=float)
    d = w[1] * u[:, 1]
    m = w[0] * u[:, 0]
    K_inv = np.linalg.inv(K)  # noqa: N806
    t = np.asarray(world_t_camera, dtype=float)
    Rt = np.transpose(world_R_camera, (0, 2, 1))  # noqa: N806 - camera_R_world
    m_c = np.einsum("nij,nj->ni", Rt, m - _cross(t, d))
    lines = m_c @ K_inv  # rows of (K⁻ᵀ m_c)ᵀ
    rho = np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-300)
    x = np.empty((n, 2, 3))
    x[:, 0, :2] = segments[:, :2]
    x[:, 1, :2] = segments[:, 2:]
    x[:, :, 2] = 1.0
    e = np.einsum("nki,ni->nk", x, lines) / rho[:, None]
    de_dl = x.copy()
    de_dl[:, :, :2] -= e[:, :, None] * (lines[:, None, :2] / rho[:, None, None])
    de_dl /= rho[:, None, None]
    de_dmc = de_dl @ K_inv.T  # l = K⁻ᵀ m_c
    skew_t = np.zeros((n, 3, 3))
    skew_t[:, 0, 1], skew_t[:, 0, 2], skew_t[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew_t -= np.transpose(skew_t, (0, 2, 1))
    dmc_dd = -Rt @ skew_t
    jac_dm = plucker_D_orthonormal(u, w)  # rows [d; m]
    dmc_dtangent = dmc_dd @ jac_dm[:3] + Rt @ jac_dm[3:]
    return e, de_dmc @ dmc_dtangent


def _rodrigues(theta: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(theta))
    k = np.array(
        [[0.0, -theta[2], theta[1]], [theta[2], 0.0, -theta[0]], [-theta[1], theta[0], 0.0]]
    )
    if angle < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(angle) / angle * k + (1.0 - math.cos(angle)) / angle**2 * (k @ k)


def refine_line(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
    iterations: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Newton on the endpoint distances (poses fixed), on the orthonormal manifold.

    Works in the frame centred on the camera centroid; returns (d, m = p × d), |d| = 1, in the
    world. Stops early when the step is below 1e-12; keeps the input if a step increases the
    cost.
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    origin = centres.mean(axis=0)
    local = centres - origin
    rot_u, w = orthonormal_from_plucker(d, np.asarray(m) - _cross(origin, d), klein_tol=1e-6)
    phi = math.atan2(w[1], w[0])

    def evaluate(rot_u, phi):
        return line_errors_and_jacobian(
            K, rotations, local, segments, rot_u, np.array([math.cos(phi), math.sin(phi)])
        )

    e, jac = evaluate(rot_u, phi)
    cost = float(np.sum(e * e))
    for _ in range(iterations):
        jac = jac.reshape(-1, 4)
        try:
            step = -np.linalg.solve(jac.T @ jac + 1e-9 * np.eye(4), jac.T @ e.reshape(-1))
        except np.linalg.LinAlgError:
            break
        new_u = rot_u @ _rodrigues(step[:3])
        new_phi = phi + step[3]
        e_new, jac_new = evaluate(new_u, new_phi)
        new_cost = float(np.sum(e_new * e_new))
        if not new_cost <= cost:
            break
        rot_u, phi, e, jac, cost = new_u, new_phi, e_new, jac_new, new_cost
        if np.linalg.norm(step) < 1e-12:
            break
    d_out = math.sin(phi) * rot_u[:, 1]
    m_local = math.cos(phi) * rot_u[:, 0]
    norm = float(np.linalg.norm(d_out))
    if norm < 1e-12:
        return np.asarray(d, float), np.asarray(m, float)
    d_out, m_local = d_out / norm, m_local / norm
    return d_out, m_local + _cross(origin, d_out)


def triangulate_line(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    config: TriangulationConfig = TriangulationConfig(),  # noqa: B008 - frozen dataclass
    information_views: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    precheck: bool = True,
) -> TriangulationResult:
    """Triangulate one track from its views and apply the gates (module docstring).

    ``world_R_camera`` ``(n, 3, 3)``, ``world_t_camera`` ``(n, 3)`` and ``segments_px``
    ``(n, 4)`` are row-aligned, one row per view (distinct frames): the views of the solve.
    ``information_views`` (rotations, centres, segments), when given, are *all* the track's
    views: the uncertainty and degeneracy gates then use the information of every one of them
    that fits the line (reprojection within ``max_reprojection_px``), so a subsampled solve
    does not discard information. ``precheck`` tests the uncertainty already at the linear
    solution (it hardly depends on the exact line), before the costlier refinement.
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    n = len(segments)
    nan3 = np.full(3, np.nan)
    inliers = np.ones(n, dtype=bool)
    errors = np.full(n, np.nan)

    def result(status, d=nan3, m=nan3, angle=0.0, extent=None, uncertainty=None):
        return TriangulationResult(
            status=status,
            direction=d,
            moment=m,
            inliers=inliers.copy(),
            errors_px=errors.copy(),
            max_plane_angle_deg=angle,
            extent_world=np.full((2, 3), np.nan) if extent is None else extent,
            uncertainty=uncertainty,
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

    def information_status(d, m) -> tuple[TriangulationStatus, LineUncertainty]:
        """Apply the uncertainty gate on the information of *all* views that fit (d, m)."""
        if information_views is None:
            R_all, t_all, s_all = rotations[inliers], centres[inliers], segments[inliers]  # noqa: N806
        else:
            R_all, t_all, s_all = information_views  # noqa: N806
            fits = np.max(np.abs(reprojection_errors_px(K, R_all, t_all, s_all, d, m)), axis=1)
            fits = fits <= config.max_reprojection_px
            if int(fits.sum()) >= config.min_views:
                R_all, t_all, s_all = R_all[fits], t_all[fits], s_all[fits]  # noqa: N806
            else:
                R_all, t_all, s_all = rotations[inliers], centres[inliers], segments[inliers]  # noqa: N806
        u = line_uncertainty(K, R_all, t_all, s_all, d, m, config.pixel_sigma)
        return uncertainty_status(u, config), u

    d, m = _conditioned_line(planes, centre, scale)
    if not np.all(np.isfinite(d)):
        return result(TriangulationStatus.DEGENERATE, angle=angle)
    # The uncertainty hardly depends on the exact line: test it before the costlier refinement.
    if precheck:
        status, _ = information_status(d, m)
        if status is not TriangulationStatus.OK:
            return result(status, d, m, angle)
    while True:
        if config.refine_iterations > 0:
            d, m = refine_line(
                K,
                rotations[inliers],
                centres[inliers],
                segments[inliers],
                d,
                m,
                config.refine_iterations,
            )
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
        d, m = _conditioned_line(planes[inliers], centre, scale)
        if not np.all(np.isfinite(d)):
            return result(TriangulationStatus.DEGENERATE, angle=angle)
    # Again at the refined line: a wrong linear solution can look certain (measured: forward
    # motion towards a distant vertical line gave a linear solution 86° off that passed).
    status, uncertainty = information_status(d, m)
    if status is not TriangulationStatus.OK:
        return result(status, d, m, angle, uncertainty=uncertainty)
    lambdas, depths = endpoint_points_on_line(
        K, rotations[inliers], centres[inliers], segments[inliers], d, m
    )
    if not np.all(np.isfinite(depths)) or depths.min() < config.min_depth_m:
        return result(TriangulationStatus.NEGATIVE_DEPTH, d, m, angle)
    p0 = _cross(d, m)
    extent = np.array([p0 + lambdas.min() * d, p0 + lambdas.max() * d])
    return result(TriangulationStatus.OK, d, m, angle, extent, uncertainty)


#: Condition number of a line's 4×4 information above which it is singular (degenerate).
MAX_INFORMATION_CONDITION = 1e12


def uncertainty_status(u: LineUncertainty, config: TriangulationConfig) -> TriangulationStatus:
    """OK, UNCERTAIN (above the gates) or DEGENERATE (far above them, or singular information)."""
    if not (math.isfinite(u.direction_sigma_deg) and math.isfinite(u.position_sigma_m)):
        return TriangulationStatus.DEGENERATE
    if u.information_condition > MAX_INFORMATION_CONDITION:
        return TriangulationStatus.DEGENERATE
    direction_ratio = u.direction_sigma_deg / config.max_direction_sigma_deg
    position_ratio = u.position_sigma_m / (
        config.max_position_sigma_ratio * max(u.distance_m, config.min_depth_m)
    )
    worst = max(direction_ratio, position_ratio)
    if worst <= 1.0:
        return TriangulationStatus.OK
    if worst > config.degenerate_factor:
        return TriangulationStatus.DEGENERATE
    return TriangulationStatus.UNCERTAIN


@dataclass(frozen=True)
class LineUncertainty:
    """First-order uncertainty of a triangulated line with the poses held fixed.

    ``covariance`` is the 4×4 covariance in the orthonormal tangent [θ (3), φ (1)] of the line
    expressed about ``origin`` (the centroid of the camera centres); ``direction_sigma_deg`` the
    largest standard deviation of the unit direction, ``position_sigma_m`` the largest standard
    deviation of the line's point closest to ``origin``, perpendicular to the line, and
    ``distance_m`` the distance of the line to ``origin``.
    """

    covariance: np.ndarray
    direction_sigma_deg: float
    position_sigma_m: float
    distance_m: float
    #: condition number of the 4×4 information (centroid frame)
    information_condition: float = math.inf


def line_uncertainty(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
    pixel_sigma: float,
) -> LineUncertainty:
    """Propagate ``pixel_sigma`` through the reprojection Jacobians (Gauss–Newton, poses fixed).

    In the frame centred on the camera centroid c, with ``U = [u1, u2, u3]`` and
    ``(w1, w2) = (cos, sin) W``, the unit direction moves by ``θ1 u3 − θ3 u1`` and the point of
    the line closest to c, ``p0 = −(w1/w2) u3``, moves perpendicular to the line by
    ``−(w1/w2) θ2 u1 + φ/w2² u3``.
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    origin = centres.mean(axis=0)
    moment = np.asarray(m, dtype=float) - _cross(origin, d)
    rot_u, w = orthonormal_from_plucker(d, moment, klein_tol=1e-6)
    _, jac = line_errors_and_jacobian(K, rotations, centres - origin, segments, rot_u, w)
    jac = jac.reshape(-1, 4)
    with np.errstate(over="ignore", invalid="ignore"):  # w2 = 0 overflows (the fast code too)
        information = jac.T @ jac / pixel_sigma**2
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        covariance = np.full((4, 4), np.inf)
    if not np.all(np.isfinite(covariance)) or np.any(np.diag(covariance) < 0):
        return LineUncertainty(np.full((4, 4), np.inf), math.inf, math.inf, math.nan)
    eigenvalues = np.linalg.eigvalsh(information)
    condition = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else math.inf
    w1, w2 = float(w[0]), float(w[1])
    dir_cov = covariance[np.ix_([0, 2], [0, 2])]
    pos_jac = np.array([[0.0, -w1 / w2, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0 / w2**2]])
    pos_cov = pos_jac @ covariance @ pos_jac.T
    return LineUncertainty(
        covariance=covariance,
        direction_sigma_deg=math.degrees(math.sqrt(max(np.linalg.eigvalsh(dir_cov)[-1], 0.0))),
        position_sigma_m=math.sqrt(max(np.linalg.eigvalsh(pos_cov)[-1], 0.0)),
        distance_m=abs(w1 / w2),
        information_condition=condition,
    )


def consensus_inliers(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    config: TriangulationConfig = TriangulationConfig(),  # noqa: B008 - frozen dataclass
    frames: np.ndarray | None = None,
    max_hypotheses: int = 66,
) -> np.ndarray | None:
    """Return the views consistent with the best two-view line hypothesis (RANSAC).

    For tracks with many wrong associations, where the greedy rejection of the worst view in
    :func:`triangulate_line` starts from a least-squares line pulled off by them. Each
    hypothesis is the line of two back-projection planes at least ``min_plane_angle_deg``
    apart (pairs of up to 12 evenly spread views); its support counts the distinct ``frames``
    (fragments of one detection count once) whose worst endpoint distance is within
    ``max_reprojection_px``. Returns the inlier mask of the best-supported hypothesis (at least
    ``min_views`` frames), or ``None``.
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    n = len(segments)
    if n < 2:
        return None
    frames = np.arange(n) if frames is None else np.asarray(frames)
    planes = backprojection_planes(K, rotations, centres, segments)
    if not np.all(np.isfinite(planes)):
        return None
    centre = centres.mean(axis=0)
    scale = max(float(np.max(np.linalg.norm(centres - centre, axis=1))), 1e-3)
    picks = np.unique(np.linspace(0, n - 1, min(n, 12)).round().astype(int))
    min_cos = math.cos(math.radians(max(config.min_plane_angle_deg, 0.1)))
    best, best_support = None, 0
    tried = 0
    for a_index, i in enumerate(picks):
        for j in picks[a_index + 1:]:
            if tried >= max_hypotheses:
                break
            if frames[i] == frames[j] or abs(float(planes[i, :3] @ planes[j, :3])) > min_cos:
                continue
            tried += 1
            d, m = _conditioned_line(planes[[i, j]], centre, scale)
            if not np.all(np.isfinite(d)):
                continue
            errors = np.max(np.abs(reprojection_errors_px(K, rotations, centres, segments, d, m)),
                            axis=1)
            inliers = errors <= config.max_reprojection_px
            support = len(set(frames[inliers].tolist()))
            if support > best_support:
                best, best_support = inliers, support
    if best is None or best_support < config.min_views:
        return None
    return best
