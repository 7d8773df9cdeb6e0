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
of the line on the endpoint rays in front of every inlier camera by at least ``min_depth_m`` —
where an endpoint ray at least ``min_depth_ray_angle_deg`` off the line fails it, that view is
dropped as a wrong association (within the same ``max_rejected_fraction``) and the line solved
again; a failing endpoint nearer the line rejects the track.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from linebackend.factors import line_reprojection as _line_reprojection
from linebackend.geometry import (  # noqa: F401 - orthonormal_from_plucker, plucker_D_...
    DEGENERATE_RTOL,  # ... orthonormal were importable from here
    _deterministic_perpendicular,
    orthonormal_from_plucker,
    plucker_D_orthonormal,
    skew,
)

#: Number of pixel coordinates of a segment, [x1, y1, x2, y2].
SEGMENT_DIM = 4

# Speed (the primitives below are called thousands of times per log on 3..60 views, where
# numpy's per-call overhead dominates): the private helpers take already-validated float
# arrays, cache K⁻¹, reuse what depends only on the views across the evaluations of one
# solve, and do 3-vector arithmetic on Python floats. They keep the *same floating-point
# operations in the same order* as the straightforward numpy code (a BLAS product stays the
# same BLAS product: its FMAs cannot be reproduced elementwise), so the results are
# bit-identical — which matters: the accept/reject test of the Gauss–Newton steps in
# :func:`refine_line` flips on last-bit differences near convergence (measured: a 1-ulp
# change of the segments moves 10 of 357 refined lines of a log by up to 1.6e-8).
# tests/test_triangulation_fast.py checks this against the previous implementation.

#: columns (1, 2, 0) and (2, 0, 1) of an (n, 3) array: a × b = a[A] b[B] − a[B] b[A]
_PERM_A = np.array([1, 2, 0])
_PERM_B = np.array([2, 0, 1])
_DAMPING = 1e-9 * np.eye(4)
_EYE3 = np.eye(3)
_DAMPING.setflags(write=False)
_EYE3.setflags(write=False)
_K_INV_CACHE: dict[tuple, np.ndarray] = {}


def _k_inv(K: np.ndarray) -> np.ndarray:  # noqa: N803
    """``np.linalg.inv(K)``, cached per distinct K (read-only)."""
    K = np.asarray(K)  # noqa: N806
    key = (K.dtype.str, K.shape, K.tobytes())
    inverse = _K_INV_CACHE.get(key)
    if inverse is None:
        inverse = np.linalg.inv(K)
        inverse.setflags(write=False)
        if len(_K_INV_CACHE) >= 32:
            _K_INV_CACHE.clear()
        _K_INV_CACHE[key] = inverse
    return inverse


def _cross3(a, b) -> list[float]:
    """Cross product of two 3-vectors (on Python floats), as a list."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (broadcast) 3-vectors along the last axis, the same arithmetic.

    ``np.cross`` spends most of its time in axis handling (measured: a third of a
    triangulation attempt); these are called thousands of times per log.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == (3,) and b.shape == (3,):
        return np.array(_cross3(a.tolist(), b.tolist()))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def _norm3(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` of a float (3,) array (the same BLAS dot)."""
    return math.sqrt(v.dot(v))


def _orthonormal_from_plucker_unchecked(
    d: np.ndarray, m: np.ndarray, klein_tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`linebackend.geometry.orthonormal_from_plucker` of float (3,) arrays, same numbers.

    Without the input conversion and shape validation (the callers here pass float (3,)
    arrays); the same checks of a zero direction and of the Klein constraint.
    """
    d_norm = _norm3(d)
    if d_norm == 0.0:
        raise ValueError("orthonormal_from_plucker: the direction d is zero")
    u2 = d / d_norm
    scale = math.sqrt(d @ d + m @ m)
    klein = abs(float(d @ m)) / (d_norm * scale)
    if klein > klein_tol:
        raise ValueError(
            f"orthonormal_from_plucker: d·m violates the Klein constraint "
            f"(residual {klein:.3g} > {klein_tol:.3g}); call project_to_klein() first"
        )
    m_perp = m - float(m @ u2) * u2
    m_norm = _norm3(m_perp)
    if m_norm <= DEGENERATE_RTOL * d_norm:
        u1 = _deterministic_perpendicular(u2).tolist()
        w = np.array([0.0, 1.0])
    else:
        u1 = (m_perp / m_norm).tolist()
        w = np.array([m_norm, d_norm]) / float(np.hypot(m_norm, d_norm))
    u2 = u2.tolist()
    u3 = _cross3(u1, u2)
    rot_u = np.array([[u1[0], u2[0], u3[0]], [u1[1], u2[1], u3[1]], [u1[2], u2[2], u3[2]]])
    return rot_u, w


class _JacobianViews:
    """What :func:`line_errors_and_jacobian` needs of the views alone, for repeated lines."""

    __slots__ = ("K_inv", "K_inv_T", "Rt", "t_a", "t_b", "x", "_dmc_dd", "_t")

    def __init__(self, K, rotations, centres, segments):  # noqa: N803
        n = len(segments)
        self.K_inv = _k_inv(K)
        self.K_inv_T = self.K_inv.T
        self.Rt = np.transpose(rotations, (0, 2, 1))  # camera_R_world
        self._t = centres
        self.t_a = centres[:, _PERM_A]
        self.t_b = centres[:, _PERM_B]
        x = np.empty((n, 2, 3))
        x[:, 0, :2] = segments[:, :2]
        x[:, 1, :2] = segments[:, 2:]
        x[:, :, 2] = 1.0
        self.x = x
        self._dmc_dd = None

    def errors(self, rot_u: np.ndarray, w: np.ndarray):
        """Endpoint distances ``(n, 2)`` of the line ``(U, w)``, and what the Jacobian reuses."""
        u = rot_u.tolist()
        w1, w2 = w.tolist()
        d0, d1, d2 = w2 * u[0][1], w2 * u[1][1], w2 * u[2][1]
        m = np.array([w1 * u[0][0], w1 * u[1][0], w1 * u[2][0]])
        # m − t × d, with (t × d) = t[A] d[B] − t[B] d[A]
        v = m - (self.t_a * np.array([d2, d0, d1]) - self.t_b * np.array([d1, d2, d0]))
        m_c = np.einsum("nij,nj->ni", self.Rt, v)
        lines = m_c @ self.K_inv  # rows of (K⁻ᵀ m_c)ᵀ
        rho = np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-300)
        e = np.einsum("nki,ni->nk", self.x, lines) / rho[:, None]
        return e, (u, w1, w2, lines, rho)

    def jacobian(self, e: np.ndarray, state) -> np.ndarray:
        """Return the ``(n, 2, 4)`` Jacobian of :meth:`errors` w.r.t. the tangent [θ, φ]."""
        u, w1, w2, lines, rho = state
        de_dl = self.x.copy()
        de_dl[:, :, :2] -= e[:, :, None] * (lines[:, None, :2] / rho[:, None, None])
        de_dl /= rho[:, None, None]
        de_dmc = de_dl @ self.K_inv_T  # l = K⁻ᵀ m_c
        if self._dmc_dd is None:
            t = self._t
            skew_t = np.zeros((len(t), 3, 3))
            skew_t[:, 0, 1], skew_t[:, 0, 2], skew_t[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
            skew_t -= np.transpose(skew_t, (0, 2, 1))
            self._dmc_dd = -self.Rt @ skew_t
        # plucker_D_orthonormal(U, w), rows [d; m]:
        #   d rows: [ w2 u3,   0,     −w2 u1,  w1 u2 ]
        #   m rows: [ 0,      −w1 u3,  w1 u2, −w2 u1 ]
        jac_dm = np.array(
            [
                [w2 * u[0][2], 0.0, -w2 * u[0][0], w1 * u[0][1]],
                [w2 * u[1][2], 0.0, -w2 * u[1][0], w1 * u[1][1]],
                [w2 * u[2][2], 0.0, -w2 * u[2][0], w1 * u[2][1]],
                [0.0, -w1 * u[0][2], w1 * u[0][1], -w2 * u[0][0]],
                [0.0, -w1 * u[1][2], w1 * u[1][1], -w2 * u[1][0]],
                [0.0, -w1 * u[2][2], w1 * u[2][1], -w2 * u[2][0]],
            ]
        )
        dmc_dtangent = self._dmc_dd @ jac_dm[:3] + self.Rt @ jac_dm[3:]
        return de_dmc @ dmc_dtangent


class _ReprojectionViews:
    """What :func:`reprojection_errors_px` needs of the views alone, for repeated lines."""

    __slots__ = ("K_T", "rotations", "t_a", "t_b", "segments", "n")

    def __init__(self, K, rotations, centres, segments):  # noqa: N803
        self.K_T = K.T
        self.rotations = rotations
        self.t_a = centres[:, _PERM_A]
        self.t_b = centres[:, _PERM_B]
        self.segments = segments
        self.n = len(segments)

    def errors(self, d: np.ndarray, m: np.ndarray) -> np.ndarray:
        """Signed endpoint distances (px) ``(n, 2)`` of the line ``(d, m)`` (float arrays)."""
        d0, d1, d2 = d.tolist()
        v = m - (self.t_a * np.array([d2, d0, d1]) - self.t_b * np.array([d1, d2, d0]))
        m_camera = np.einsum("nji,nj->ni", self.rotations, v)
        image_lines = np.linalg.solve(self.K_T, m_camera.T).T
        norms = np.maximum(np.linalg.norm(image_lines[:, :2], axis=1), 1e-300)
        s = self.segments
        l0, l1, l2 = image_lines[:, 0], image_lines[:, 1], image_lines[:, 2]
        out = np.empty((self.n, 2))
        out[:, 0] = l0 * s[:, 0] + l1 * s[:, 1] + l2
        out[:, 1] = l0 * s[:, 2] + l1 * s[:, 3] + l2
        out /= norms[:, None]
        return out

    def worst(self, d: np.ndarray, m: np.ndarray) -> np.ndarray:
        """Each view's worst endpoint distance (px)."""
        return np.max(np.abs(self.errors(d, m)), axis=1)


def _view_arrays(world_R_camera, world_t_camera, segments_px):  # noqa: N803
    """Float arrays ``(n, 3, 3)`` rotations, ``(n, 3)`` centres and ``(n, 4)`` segments."""
    return (np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3),
            np.asarray(world_t_camera, dtype=float).reshape(-1, 3),
            np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM))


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
    #: A view whose endpoint ray at least this far off the line meets the line behind the
    #: camera is a wrong association and is dropped (within ``max_rejected_fraction``); a
    #: failing endpoint nearer the line (undetermined there) rejects the track as before.
    min_depth_ray_angle_deg: float = 5.0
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
    return _backprojection_planes(K, world_R_camera, world_t_camera, segments)


def _backprojection_planes(K, rotations, centres, segments) -> np.ndarray:  # noqa: N803
    """:func:`backprojection_planes` of a float ``(n, 4)`` segment array."""
    n = len(segments)
    x1, y1, x2, y2 = segments[:, 0], segments[:, 1], segments[:, 2], segments[:, 3]
    # l = a × b of a = (x1, y1, 1), b = (x2, y2, 1) (the products by 1 are exact)
    image_lines = np.empty((n, 3))
    np.subtract(y1, y2, out=image_lines[:, 0])
    np.subtract(x2, x1, out=image_lines[:, 1])
    np.subtract(x1 * y2, y1 * x2, out=image_lines[:, 2])
    normals_camera = image_lines @ K  # (Kᵀ l)ᵀ = lᵀ K
    normals_world = np.einsum("nij,nj->ni", rotations, normals_camera)
    norms = np.linalg.norm(normals_world, axis=1, keepdims=True)
    planes = np.empty((n, 4))
    np.divide(normals_world, np.maximum(norms, 1e-300), out=planes[:, :3])
    np.negative(np.einsum("ni,ni->n", planes[:, :3], centres), out=planes[:, 3])
    return planes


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
    d, m = _line_from_planes(planes)
    if d is None:
        return np.full(3, np.nan), np.full(3, np.nan)
    return np.array(d), np.array(m)


def _line_from_planes(planes: np.ndarray) -> tuple[list | None, list | None]:
    """:func:`line_from_planes_svd` on Python floats; ``(None, None)`` for a line at infinity."""
    # The 4×4 normal matrix has the same right singular vectors and is cheaper for many rows.
    _, vecs = np.linalg.eigh(planes.T @ planes)
    (b0, a0, _, _), (b1, a1, _, _), (b2, a2, _, _), (b3, a3, _, _) = vecs.tolist()
    d = np.array([a3 * b0 - b3 * a0, a3 * b1 - b3 * a1, a3 * b2 - b3 * a2])
    norm = _norm3(d)
    if norm < 1e-12:
        return None, None
    m = _cross3((a0, a1, a2), (b0, b1, b2))
    return [x / norm for x in d.tolist()], [x / norm for x in m]


def _conditioned_line(
    planes: np.ndarray, centre: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate in the frame X' = (X − centre)/scale, return the line in the world."""
    conditioned = planes.copy()
    conditioned[:, 3] = (planes[:, 3] + planes[:, :3] @ centre) / scale
    d, m_scaled = _line_from_planes(conditioned)
    if d is None:
        return np.full(3, np.nan), np.full(3, np.nan)
    c = _cross3(centre.tolist(), d)
    return np.array(d), np.array([scale * m_scaled[k] + c[k] for k in range(3)])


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
    centres = np.asarray(world_t_camera, dtype=float)
    d = np.asarray(d, dtype=float)
    if d.shape != (3,) or centres.ndim != 2:  # broadcast inputs: the general arithmetic
        m_camera = np.einsum("nji,nj->ni", world_R_camera, m - _cross(centres, d))
        image_lines = np.linalg.solve(K.T, m_camera.T).T
        norms = np.maximum(np.linalg.norm(image_lines[:, :2], axis=1), 1e-300)
        e1 = image_lines[:, 0] * segments[:, 0] + image_lines[:, 1] * segments[:, 1]
        e2 = image_lines[:, 0] * segments[:, 2] + image_lines[:, 1] * segments[:, 3]
        return np.column_stack([e1 + image_lines[:, 2], e2 + image_lines[:, 2]]) / norms[:, None]
    views = _ReprojectionViews(K, world_R_camera, centres, segments)
    return views.errors(d, np.asarray(m, dtype=float))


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
    d = np.asarray(d, dtype=float)
    p0 = _cross(d, m)
    K_inv = _k_inv(K)  # noqa: N806
    lambdas = np.empty((n, 2))
    depths = np.empty((n, 2))
    pixels = np.ones((n, 3))
    for k, (cols) in enumerate(((0, 1), (2, 3))):
        pixels[:, :2] = segments[:, cols[0]:cols[1] + 1]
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
    t = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    views = _JacobianViews(K, world_R_camera, t, segments)
    e, state = views.errors(np.asarray(rot_u, dtype=float), np.asarray(w, dtype=float))
    return e, views.jacobian(e, state)


def _rodrigues(theta: np.ndarray) -> np.ndarray:
    angle = _norm3(theta)
    t0, t1, t2 = theta.tolist()
    k = np.array([[0.0, -t2, t1], [t2, 0.0, -t0], [-t1, t0, 0.0]])
    if angle < 1e-12:
        return _EYE3 + k
    return _EYE3 + math.sin(angle) / angle * k + (1.0 - math.cos(angle)) / angle**2 * (k @ k)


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
    rotations, centres, segments = _view_arrays(world_R_camera, world_t_camera, segments_px)
    return _refine_line(K, rotations, centres, segments, d, m, iterations)


def _refine_line(K, rotations, centres, segments, d, m, iterations):  # noqa: N803
    """:func:`refine_line` of validated arrays.

    The Jacobian is only evaluated where a step is taken from (not at a rejected step nor after
    the last one); otherwise the arithmetic of evaluating errors and Jacobian together.
    """
    origin = centres.mean(axis=0)
    local = centres - origin
    d_in = np.array(d, dtype=float).reshape(-1)
    moment = np.array(m, dtype=float).reshape(-1)
    moment = moment - np.array(_cross3(origin.tolist(), d_in.tolist()))
    rot_u, w = _orthonormal_from_plucker_unchecked(d_in, moment, 1e-6)
    phi = math.atan2(w[1], w[0])
    views = _JacobianViews(K, rotations, local, segments)

    e, state = views.errors(rot_u, np.array([math.cos(phi), math.sin(phi)]))
    jac = None
    cost = float(np.sum(e * e))
    for _ in range(iterations):
        if jac is None:
            jac = views.jacobian(e, state).reshape(-1, 4)
        try:
            step = -np.linalg.solve(jac.T @ jac + _DAMPING, jac.T @ e.reshape(-1))
        except np.linalg.LinAlgError:
            break
        new_u = rot_u @ _rodrigues(step[:3])
        new_phi = phi + step[3]
        e_new, state_new = views.errors(new_u, np.array([math.cos(new_phi), math.sin(new_phi)]))
        new_cost = float(np.sum(e_new * e_new))
        if not new_cost <= cost:
            break
        rot_u, phi, e, state, cost, jac = new_u, new_phi, e_new, state_new, new_cost, None
        if math.sqrt(step.dot(step)) < 1e-12:
            break
    d_out = math.sin(phi) * rot_u[:, 1]
    m_local = math.cos(phi) * rot_u[:, 0]
    norm = _norm3(d_out)
    if norm < 1e-12:
        return np.asarray(d, float), np.asarray(m, float)
    d_out, m_local = d_out / norm, m_local / norm
    return d_out, m_local + np.array(_cross3(origin.tolist(), d_out.tolist()))


def _views_behind(K, rotations, segments, d, depths, config) -> np.ndarray | None:  # noqa: N803
    """Return the views (indices among those given) that see the line behind them, or None.

    Behind: an endpoint whose ray is at least ``min_depth_ray_angle_deg`` off the line has its
    point of the line at a depth below ``min_depth_m``. Raises :class:`_GrazingDepth` when an
    endpoint nearer the line (or parallel to it: NaN) fails the depth test: there the point is
    undetermined and the track is rejected as before (measured: admitting such lines made the
    corridor's forward-motion lines worse, docs/backend.md).
    """
    n = len(segments)
    pixels = np.ones((n, 2, 3))
    pixels[:, 0, :2] = segments[:, 0:2]
    pixels[:, 1, :2] = segments[:, 2:4]
    rays = np.einsum("nij,nkj->nki", rotations, pixels @ _k_inv(K).T)
    along = np.abs(rays @ d) / np.linalg.norm(rays, axis=2)
    conditioned = along <= math.cos(math.radians(config.min_depth_ray_angle_deg))
    failing = ~(depths >= config.min_depth_m)  # True where NaN
    if np.any(failing & ~conditioned):
        raise _GrazingDepth
    behind = np.any(failing & conditioned, axis=1)
    return np.flatnonzero(behind) if behind.any() else None


class _GrazingDepth(Exception):
    """A grazing endpoint fails the depth test (:func:`_views_behind`)."""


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
    rotations, centres, segments = _view_arrays(world_R_camera, world_t_camera, segments_px)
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
    planes = _backprojection_planes(K, rotations, centres, segments)
    angle = max_plane_angle_deg(planes[:, :3])
    if not np.all(np.isfinite(planes)) or angle < config.min_plane_angle_deg:
        return result(TriangulationStatus.SMALL_ANGLE, angle=angle)
    centre = centres.mean(axis=0)
    scale = max(float(np.max(np.linalg.norm(centres - centre, axis=1))), 1e-3)
    max_rejected = int(math.floor(config.max_rejected_fraction * n))
    information_reprojection = None
    if information_views is not None:
        info_R, info_t, info_s = information_views  # noqa: N806
        info_R = np.asarray(info_R, dtype=float).reshape(-1, 3, 3)  # noqa: N806
        info_t = np.asarray(info_t, dtype=float).reshape(-1, 3)
        info_s = np.asarray(info_s, dtype=float).reshape(-1, SEGMENT_DIM)
        information_reprojection = _ReprojectionViews(K, info_R, info_t, info_s)

    def information_status(d, m) -> tuple[TriangulationStatus, LineUncertainty]:
        """Apply the uncertainty gate on the information of *all* views that fit (d, m)."""
        if information_reprojection is None:
            R_all, t_all, s_all = rotations[inliers], centres[inliers], segments[inliers]  # noqa: N806
        else:
            fits = information_reprojection.worst(d, m) <= config.max_reprojection_px
            if int(fits.sum()) >= config.min_views:
                R_all, t_all, s_all = info_R[fits], info_t[fits], info_s[fits]  # noqa: N806
            else:
                R_all, t_all, s_all = rotations[inliers], centres[inliers], segments[inliers]  # noqa: N806
        u = _line_uncertainty(K, R_all, t_all, s_all, d, m, config.pixel_sigma)
        return uncertainty_status(u, config), u

    reprojection = _ReprojectionViews(K, rotations, centres, segments)

    d, m = _conditioned_line(planes, centre, scale)
    if not np.all(np.isfinite(d)):
        return result(TriangulationStatus.DEGENERATE, angle=angle)
    # The uncertainty hardly depends on the exact line: test it before the costlier refinement.
    if precheck:
        status, _ = information_status(d, m)
        if status is not TriangulationStatus.OK:
            return result(status, d, m, angle)
    def drop(views, over_budget: TriangulationStatus, d, m, angle):
        """Drop ``views`` from the inliers and solve again: (d, m, angle), or the failure."""
        if (n - inliers.sum()) + len(views) > max_rejected or (
                inliers.sum() - len(views) < config.min_views):
            return result(over_budget, d, m, angle)
        inliers[views] = False
        angle = max_plane_angle_deg(planes[inliers, :3])
        if angle < config.min_plane_angle_deg:
            return result(TriangulationStatus.SMALL_ANGLE, d, m, angle)
        d, m = _conditioned_line(planes[inliers], centre, scale)
        if not np.all(np.isfinite(d)):
            return result(TriangulationStatus.DEGENERATE, angle=angle)
        return d, m, angle

    while True:  # views with large errors, then views that see the line behind them
        while True:
            if config.refine_iterations > 0:
                d, m = _refine_line(
                    K,
                    rotations[inliers],
                    centres[inliers],
                    segments[inliers],
                    d,
                    m,
                    config.refine_iterations,
                )
            errors = reprojection.worst(d, m)
            inlier_errors = np.where(inliers, errors, -np.inf)
            worst = int(np.argmax(inlier_errors))
            if inlier_errors[worst] <= config.max_reprojection_px:
                break
            solved = drop([worst], TriangulationStatus.LARGE_ERROR, d, m, angle)
            if isinstance(solved, TriangulationResult):
                return solved
            d, m, angle = solved
        # Again at the refined line: a wrong linear solution can look certain (measured:
        # forward motion towards a distant vertical line gave a linear solution 86° off that
        # passed).
        status, uncertainty = information_status(d, m)
        if status is not TriangulationStatus.OK:
            return result(status, d, m, angle, uncertainty=uncertainty)
        lambdas, depths = endpoint_points_on_line(
            K, rotations[inliers], centres[inliers], segments[inliers], d, m
        )
        try:
            behind = _views_behind(K, rotations[inliers], segments[inliers], d, depths, config)
        except _GrazingDepth:
            return result(TriangulationStatus.NEGATIVE_DEPTH, d, m, angle)
        if behind is None:
            break
        # A view that fits the line's image but sees it behind the camera is a wrong
        # association (measured: one such view, 20–26° rays, rejected a line of 183 correct
        # views): dropped like a view with a large error, within the same budget.
        solved = drop(np.flatnonzero(inliers)[behind], TriangulationStatus.NEGATIVE_DEPTH,
                      d, m, angle)
        if isinstance(solved, TriangulationResult):
            return solved
        d, m, angle = solved
    p0 = np.array(_cross3(d.tolist(), m.tolist()))
    extent = np.array([p0 + lambdas.min() * d, p0 + lambdas.max() * d])
    return result(TriangulationStatus.OK, d, m, angle, extent, uncertainty)


def precheck_many(
    K: np.ndarray,  # noqa: N803
    solve_views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    information_views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    config: TriangulationConfig = TriangulationConfig(),  # noqa: B008 - frozen dataclass
) -> list[TriangulationResult | None]:
    """Apply the early gates of :func:`triangulate_line` (``precheck=True``) to many tracks.

    Track ``i`` has the views ``solve_views[i]`` of its solve and ``information_views[i]``
    (all its views), as :func:`triangulate_line` takes them. Per track: the result
    :func:`triangulate_line` would return when it fails before the refinement (too few views,
    small plane angle, degenerate linear solution, or the uncertainty at the linear solution
    over the gates), else ``None`` (the track passes the precheck: triangulate it). The
    uncertainties of all tracks are one vectorised pass (:func:`line_uncertainties`): the
    same arithmetic as one track at a time up to the order of sums (last-bit differences).
    """
    out: list[TriangulationResult | None] = [None] * len(solve_views)
    pending: list[tuple[int, np.ndarray, np.ndarray, float, tuple]] = []
    nan3 = np.full(3, np.nan)

    def failed(n, status, d=nan3, m=nan3, angle=0.0):
        return TriangulationResult(
            status=status, direction=d, moment=m, inliers=np.ones(n, dtype=bool),
            errors_px=np.full(n, np.nan), max_plane_angle_deg=angle,
            extent_world=np.full((2, 3), np.nan), uncertainty=None)

    solves = [_view_arrays(*solve) for solve in solve_views]
    sizes = np.array([len(v[2]) for v in solves], dtype=np.int64)
    if len(solves) == 0:
        return out
    # planes of every solve view in one pass (row by row: the same numbers)
    all_planes = _backprojection_planes(
        K, np.concatenate([v[0] for v in solves]), np.concatenate([v[1] for v in solves]),
        np.concatenate([v[2] for v in solves]))
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    candidates = []  # (index, planes, centre, scale, angle)
    for i, (_, centres, segments) in enumerate(solves):
        n = len(segments)
        if n < config.min_views:
            out[i] = failed(n, TriangulationStatus.TOO_FEW_VIEWS)
            continue
        planes = all_planes[offsets[i]:offsets[i + 1]]
        angle = max_plane_angle_deg(planes[:, :3])
        if not np.all(np.isfinite(planes)) or angle < config.min_plane_angle_deg:
            out[i] = failed(n, TriangulationStatus.SMALL_ANGLE, angle=angle)
            continue
        centre = centres.mean(axis=0)
        scale = max(float(np.max(np.linalg.norm(centres - centre, axis=1))), 1e-3)
        candidates.append((i, planes, centre, scale, angle))
    for (i, _, _, _, angle), (d, m) in zip(candidates, _conditioned_lines(candidates),
                                           strict=True):
        if not np.all(np.isfinite(d)):
            out[i] = failed(len(solves[i][2]), TriangulationStatus.DEGENERATE, angle=angle)
            continue
        pending.append((i, d, m, angle, solves[i], _view_arrays(*information_views[i])))
    if not pending:
        return out
    # Which views the information uses: those of all views that fit the linear solution
    # (worst endpoint distance within max_reprojection_px), else the solve's views.
    info_rows = [p[5] for p in pending]
    counts = np.array([len(v[2]) for v in info_rows])
    group = np.repeat(np.arange(len(pending)), counts)
    R_info = np.concatenate([v[0] for v in info_rows])  # noqa: N806
    t_info = np.concatenate([v[1] for v in info_rows])
    s_info = np.concatenate([v[2] for v in info_rows])
    d_all = np.array([p[1] for p in pending])
    m_all = np.array([p[2] for p in pending])
    worst = worst_endpoint_distances(K, R_info, t_info, s_info, d_all[group], m_all[group])
    fits = worst <= config.max_reprojection_px
    fitting = np.bincount(group, fits, minlength=len(pending))
    chosen_R, chosen_t, chosen_s = [], [], []
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for k, p in enumerate(pending):
        if fitting[k] >= config.min_views:
            rows = slice(starts[k], starts[k] + counts[k])
            keep = fits[rows]
            chosen_R.append(R_info[rows][keep])
            chosen_t.append(t_info[rows][keep])
            chosen_s.append(s_info[rows][keep])
        else:
            chosen_R.append(p[4][0])
            chosen_t.append(p[4][1])
            chosen_s.append(p[4][2])
    uncertainties = line_uncertainties(K, chosen_R, chosen_t, chosen_s, d_all, m_all,
                                       config.pixel_sigma)
    for (i, d, m, angle, solve, _), u in zip(pending, uncertainties, strict=True):
        status = uncertainty_status(u, config)
        if status is not TriangulationStatus.OK:
            out[i] = failed(len(solve[2]), status, d, m, angle)
    return out


def _conditioned_lines(candidates) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`_conditioned_line` of many plane sets ``(index, planes, centre, scale, …)``.

    One batched ``eigh`` of the 4×4 normal matrices; NaN lines where a line is at infinity.
    """
    if not candidates:
        return []
    counts = np.array([len(c[1]) for c in candidates])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    planes = np.concatenate([c[1] for c in candidates])
    centres = np.array([c[2] for c in candidates])
    scales = np.array([c[3] for c in candidates])
    group = np.repeat(np.arange(len(candidates)), counts)
    conditioned = planes.copy()
    conditioned[:, 3] = (planes[:, 3] + np.einsum("ni,ni->n", planes[:, :3], centres[group])
                         ) / scales[group]
    normal = np.add.reduceat(np.einsum("ni,nj->nij", conditioned, conditioned), starts, axis=0)
    _, vecs = np.linalg.eigh(normal)
    b, a = vecs[:, :, 0], vecs[:, :, 1]
    d = a[:, 3:4] * b[:, :3] - b[:, 3:4] * a[:, :3]
    norm = np.sqrt(np.einsum("ni,ni->n", d, d))
    m_scaled = _cross(a[:, :3], b[:, :3])
    out = []
    for k in range(len(candidates)):
        if norm[k] < 1e-12:
            out.append((np.full(3, np.nan), np.full(3, np.nan)))
            continue
        dk = d[k] / norm[k]
        c = _cross3(centres[k].tolist(), dk.tolist())
        out.append((dk, scales[k] * (m_scaled[k] / norm[k]) + np.array(c)))
    return out


def worst_endpoint_distances(K, rotations, centres, segments, d, m) -> np.ndarray:  # noqa: N803
    """Each row's worst endpoint distance (px) to its own line (``d``, ``m`` per row).

    Row-aligned ``(n, 3, 3)`` rotations ``world_R_camera``, ``(n, 3)`` centres, ``(n, 4)``
    segments and ``(n, 3)`` lines: :meth:`_ReprojectionViews.worst` with a line per row.
    """
    v = m - _cross(centres, d)
    m_camera = np.einsum("nji,nj->ni", rotations, v)
    image_lines = np.linalg.solve(np.asarray(K, dtype=float).T, m_camera.T).T
    norms = np.maximum(np.linalg.norm(image_lines[:, :2], axis=1), 1e-300)
    s = segments
    l0, l1, l2 = image_lines[:, 0], image_lines[:, 1], image_lines[:, 2]
    e0 = np.abs((l0 * s[:, 0] + l1 * s[:, 1] + l2) / norms)
    e1 = np.abs((l0 * s[:, 2] + l1 * s[:, 3] + l2) / norms)
    return np.maximum(e0, e1)


def line_uncertainties(K, rotations, centres, segments, d, m,  # noqa: N803
                       pixel_sigma) -> list[LineUncertainty]:
    """:func:`line_uncertainty` of many lines in one pass.

    ``rotations``, ``centres``, ``segments``: per line its views' arrays (as
    :func:`line_uncertainty` takes them); ``d``, ``m`` ``(L, 3)`` the lines. The same
    arithmetic as one line at a time up to the order of sums.
    """
    counts = np.array([len(s) for s in segments])
    lines = len(counts)
    group = np.repeat(np.arange(lines), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    R = np.concatenate(rotations)  # noqa: N806
    t = np.concatenate(centres)
    x = np.concatenate(segments)
    origins = np.add.reduceat(t, starts, axis=0) / counts[:, None]
    rot_u = np.empty((lines, 3, 3))
    w = np.empty((lines, 2))
    for k in range(lines):
        moment = np.asarray(m[k], dtype=float) - np.array(
            _cross3(origins[k].tolist(), np.asarray(d[k], dtype=float).tolist()))
        rot_u[k], w[k] = _orthonormal_from_plucker_unchecked(
            np.array(d[k], dtype=float).reshape(-1), moment.reshape(-1), 1e-6)
    u = rot_u[group]
    w1, w2 = w[group, 0], w[group, 1]
    tc = t - origins[group]
    # the errors and Jacobians of _JacobianViews, with a line per row
    d_rows = w2[:, None] * u[:, :, 1]
    m_rows = w1[:, None] * u[:, :, 0]
    v = m_rows - _cross(tc, d_rows)
    Rt = np.transpose(R, (0, 2, 1))  # noqa: N806
    m_c = np.einsum("nij,nj->ni", Rt, v)
    K_inv = _k_inv(K)  # noqa: N806
    image_lines = m_c @ K_inv
    rho = np.maximum(np.hypot(image_lines[:, 0], image_lines[:, 1]), 1e-300)
    points = np.empty((len(x), 2, 3))
    points[:, 0, :2] = x[:, :2]
    points[:, 1, :2] = x[:, 2:]
    points[:, :, 2] = 1.0
    e = np.einsum("nki,ni->nk", points, image_lines) / rho[:, None]
    de_dl = points.copy()
    de_dl[:, :, :2] -= e[:, :, None] * (image_lines[:, None, :2] / rho[:, None, None])
    de_dl /= rho[:, None, None]
    de_dmc = de_dl @ K_inv.T
    skew_t = np.zeros((len(tc), 3, 3))
    skew_t[:, 0, 1], skew_t[:, 0, 2], skew_t[:, 1, 2] = -tc[:, 2], tc[:, 1], -tc[:, 0]
    skew_t -= np.transpose(skew_t, (0, 2, 1))
    dmc_dd = -Rt @ skew_t
    jac_dm = np.zeros((len(x), 6, 4))
    jac_dm[:, :3, 0] = w2[:, None] * u[:, :, 2]
    jac_dm[:, :3, 2] = -w2[:, None] * u[:, :, 0]
    jac_dm[:, :3, 3] = w1[:, None] * u[:, :, 1]
    jac_dm[:, 3:, 1] = -w1[:, None] * u[:, :, 2]
    jac_dm[:, 3:, 2] = w1[:, None] * u[:, :, 1]
    jac_dm[:, 3:, 3] = -w2[:, None] * u[:, :, 0]
    with np.errstate(over="ignore", invalid="ignore"):  # w2 = 0: as in _line_uncertainty
        dmc_dtangent = dmc_dd @ jac_dm[:, :3] + Rt @ jac_dm[:, 3:]
        jac = de_dmc @ dmc_dtangent  # (n, 2, 4)
        information = np.add.reduceat(np.einsum("nki,nkj->nij", jac, jac), starts,
                                      axis=0) / pixel_sigma**2
    return _uncertainties_of_information(information, w)


def _uncertainties_of_information(information: np.ndarray, w: np.ndarray) -> list[LineUncertainty]:
    """:func:`_uncertainty_of_information` of a stack ``(L, 4, 4)``, batched where it can be."""
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:  # a singular one: each on its own
        return [_uncertainty_of_information(i, wk) for i, wk in zip(information, w, strict=True)]
    usable = np.isfinite(covariance).all(axis=(1, 2)) & ~(
        np.diagonal(covariance, axis1=1, axis2=2) < 0).any(axis=1)
    # (the unusable ones, e.g. NaN, are never decomposed: LAPACK may fail on them)
    eigenvalues = np.linalg.eigvalsh(np.where(usable[:, None, None], information, np.eye(4)))
    w1, w2 = w[:, 0], w[:, 1]
    a, b = -w1 / w2, 1.0 / w2**2
    c = covariance
    p10 = (b * c[:, 3, 1]) * a
    blocks = np.empty((len(c), 2, 2, 2))
    blocks[:, 0, 0, 0], blocks[:, 0, 0, 1] = c[:, 0, 0], c[:, 2, 0]
    blocks[:, 0, 1, 0], blocks[:, 0, 1, 1] = c[:, 2, 0], c[:, 2, 2]
    blocks[:, 1, 0, 0], blocks[:, 1, 0, 1] = (a * c[:, 1, 1]) * a, p10
    blocks[:, 1, 1, 0], blocks[:, 1, 1, 1] = p10, (b * c[:, 3, 3]) * b
    with np.errstate(invalid="ignore"):
        largest = np.linalg.eigvalsh(np.where(usable[:, None, None, None], blocks, 0.0))[..., -1]
    out = []
    for k in range(len(c)):
        if not usable[k]:
            out.append(LineUncertainty(np.full((4, 4), np.inf), math.inf, math.inf, math.nan))
            continue
        ev = eigenvalues[k]
        out.append(LineUncertainty(
            covariance=covariance[k],
            direction_sigma_deg=math.degrees(math.sqrt(max(float(largest[k, 0]), 0.0))),
            position_sigma_m=math.sqrt(max(float(largest[k, 1]), 0.0)),
            distance_m=abs(float(w1[k]) / float(w2[k])),
            information_condition=float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf,
        ))
    return out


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
    rotations, centres, segments = _view_arrays(world_R_camera, world_t_camera, segments_px)
    return _line_uncertainty(K, rotations, centres, segments, d, m, pixel_sigma)


def _line_uncertainty(K, rotations, centres, segments, d, m, pixel_sigma):  # noqa: N803
    """:func:`line_uncertainty` of validated arrays."""
    origin = centres.mean(axis=0)
    d = np.array(d, dtype=float).reshape(-1)
    moment = np.asarray(m, dtype=float) - np.array(_cross3(origin.tolist(), d.tolist()))
    rot_u, w = _orthonormal_from_plucker_unchecked(d, moment.reshape(-1), 1e-6)
    views = _JacobianViews(K, rotations, centres - origin, segments)
    # A line through the views' centroid (w2 = 0: e.g. every view from one camera centre, a
    # camera turning on the spot) has Jacobians that overflow; its information is then not
    # finite and _uncertainty_of_information makes the uncertainty infinite (UNCERTAIN).
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        jac = views.jacobian(*views.errors(rot_u, w)).reshape(-1, 4)
        information = jac.T @ jac / pixel_sigma**2
    return _uncertainty_of_information(information, w)


def _uncertainty_of_information(information: np.ndarray, w: np.ndarray) -> LineUncertainty:
    """Return the :class:`LineUncertainty` of a 4×4 information at the line (w1, w2) = ``w``."""
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        covariance = np.full((4, 4), np.inf)
    if not np.isfinite(covariance).all() or (covariance.diagonal() < 0).any():
        return LineUncertainty(np.full((4, 4), np.inf), math.inf, math.inf, math.nan)
    eigenvalues = np.linalg.eigvalsh(information)
    condition = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else math.inf
    w1, w2 = float(w[0]), float(w[1])
    c = covariance.tolist()
    # The direction block [[C00, C02], [C20, C22]] and the position covariance J C Jᵀ of
    # J = [[0, −w1/w2, 0, 0], [0, 0, 0, 1/w2²]]: one product per entry (the zeros of J add
    # exact zeros), (a C11) a, (b C31) a, (b C33) b. eigvalsh reads the lower triangles; both
    # 2×2 in one call.
    a, b = -w1 / w2, 1.0 / w2**2
    p10 = (b * c[3][1]) * a
    blocks = np.array(
        [
            [[c[0][0], c[2][0]], [c[2][0], c[2][2]]],
            [[(a * c[1][1]) * a, p10], [p10, (b * c[3][3]) * b]],
        ]
    )
    largest = np.linalg.eigvalsh(blocks)[:, -1]
    return LineUncertainty(
        covariance=covariance,
        direction_sigma_deg=math.degrees(math.sqrt(max(largest[0], 0.0))),
        position_sigma_m=math.sqrt(max(largest[1], 0.0)),
        distance_m=abs(w1 / w2),
        information_condition=condition,
    )


#: :func:`linearisation_asymmetry` above which a line's linearised uncertainty is not trusted
#: (its map quality is ``weak``). Measured on 7 regression logs (corridor 0/15 % wrong, street,
#: room 0/5 %; 40 frames; 1055 map lines): above 0.3 are 46 of the 60 lines > 8° off their true
#: line, 25 of the 284 at 2-8°, 6 of the 711 within 2°, 4 of the 597 estimable lines (0.2: 47,
#: 29, 11, 8; 0.5: 41, 20, 2, 4).
MAX_LINEARISATION_ASYMMETRY = 0.3


def linearisation_asymmetry(
    K: np.ndarray,  # noqa: N803
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
    sigmas: float = 3.0,
) -> float:
    """How far the cost around a line is from the quadratic its linearised covariance assumes.

    Along each principal direction ``v`` of the 4×4 covariance (orthonormal tangent of
    the line about the cameras' centroid, :func:`line_uncertainty`), the increase of the sum of
    squared endpoint distances at ``±sigmas·σ_v`` is ``Δ₊`` and ``Δ₋``; a quadratic gives
    ``Δ₊ = Δ₋``. Returns the largest ``|Δ₊ − Δ₋| / (Δ₊ + Δ₋)`` over the covariance's four
    eigenvectors (0: quadratic; above 1: the cost falls on one side, the line is not at the
    optimum of these views; NaN: singular information).
    A line at the optimum of a nearly degenerate set of views (a forward camera along a wall
    edge) can sit on a curved valley whose linearisation claims a small σ while the cost
    rises steeply on one side and hardly on the other.
    """
    rotations, centres, segments = _view_arrays(world_R_camera, world_t_camera, segments_px)
    origin = centres.mean(axis=0)
    d = np.array(d, dtype=float).reshape(-1)
    moment = np.asarray(m, dtype=float).reshape(-1) - np.cross(origin, d)
    rot_u, w = _orthonormal_from_plucker_unchecked(d, moment, 1e-6)
    views = _JacobianViews(K, rotations, centres - origin, segments)
    e0, state = views.errors(rot_u, w)
    jac = views.jacobian(e0, state).reshape(-1, 4)
    try:
        covariance = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return math.nan
    eigenvalues, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    if not (np.all(np.isfinite(eigenvalues)) and eigenvalues[-1] > 0.0):
        return math.nan
    base = float(np.sum(e0 * e0))
    worst = 0.0
    for k in range(4):
        step = sigmas * math.sqrt(max(eigenvalues[k], 0.0)) * vectors[:, k]
        rises = []
        for sign in (1.0, -1.0):
            theta = sign * step[:3]
            angle = float(np.linalg.norm(theta))
            if angle > 0.0:  # U · Exp(θ) (Rodrigues), W · R(φ): the tangent of the Jacobian
                axis = skew(theta / angle)
                exp = np.eye(3) + math.sin(angle) * axis + (1.0 - math.cos(angle)) * axis @ axis
            else:
                exp = np.eye(3)
            phi = sign * float(step[3])
            c, s_ = math.cos(phi), math.sin(phi)
            w_new = np.array([c * w[0] - s_ * w[1], s_ * w[0] + c * w[1]])
            e, _ = views.errors(rot_u @ exp, w_new)
            rises.append(float(np.sum(e * e)) - base)
        total = rises[0] + rises[1]
        if not (math.isfinite(total) and total > 0.0):
            return math.nan
        worst = max(worst, abs(rises[0] - rises[1]) / total)
    return worst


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
    rotations, centres, segments = _view_arrays(world_R_camera, world_t_camera, segments_px)
    n = len(segments)
    if n < 2:
        return None
    frames = np.arange(n) if frames is None else np.asarray(frames)
    planes = _backprojection_planes(K, rotations, centres, segments)
    if not np.all(np.isfinite(planes)):
        return None
    centre = centres.mean(axis=0)
    scale = max(float(np.max(np.linalg.norm(centres - centre, axis=1))), 1e-3)
    picks = np.unique(np.linspace(0, n - 1, min(n, 12)).round().astype(int))
    min_cos = math.cos(math.radians(max(config.min_plane_angle_deg, 0.1)))
    # The hypotheses: pairs (i < j) of picks in row-major order, of different frames and planes
    # apart, the first max_hypotheses of them, all evaluated at once (the loop over them gave
    # the same inlier masks on every call of the 500-, 1000- and 2000-frame warehouse logs'
    # refines, 544 calls, at 3-4x the time; tests/test_triangulation_fast.py compares with the
    # verbatim reference).
    first, second = np.triu_indices(len(picks), 1)
    cosines = np.abs(np.einsum("hi,hi->h", planes[picks[first], :3], planes[picks[second], :3]))
    usable = (frames[picks[first]] != frames[picks[second]]) & ~(cosines > min_cos)
    first, second = picks[first[usable]][:max_hypotheses], picks[second[usable]][:max_hypotheses]
    if not len(first):
        return None
    # each pair's line (_conditioned_lines, NaN at infinity: no hypothesis), then every
    # hypothesis against every view (worst_endpoint_distances over the (H, n) pairs)
    lines = _conditioned_lines([(k, planes[[i, j]], centre, scale)
                                for k, (i, j) in enumerate(zip(first, second, strict=True))])
    d = np.array([line[0] for line in lines])
    m = np.array([line[1] for line in lines])
    finite = np.all(np.isfinite(d), axis=1)
    if not finite.any():
        return None
    d, m = d[finite], m[finite]
    hypothesis = np.repeat(np.arange(len(d)), n)
    view = np.tile(np.arange(n), len(d))
    worst = worst_endpoint_distances(K, rotations[view], centres[view], segments[view],
                                     d[hypothesis], m[hypothesis]).reshape(len(d), n)
    inliers = worst <= config.max_reprojection_px
    # support: the distinct frames among a hypothesis's inliers; the first best wins
    _, frame_index = np.unique(frames, return_inverse=True)
    hit = np.zeros((len(d), int(frame_index.max()) + 1), dtype=bool)
    rows, columns = np.nonzero(inliers)
    hit[rows, frame_index.reshape(-1)[columns]] = True
    support = hit.sum(axis=1)
    best = int(np.argmax(support))
    if support[best] == 0 or support[best] < config.min_views:
        return None
    return inliers[best]
