r"""Plücker line geometry in pure numpy (no GTSAM at import time).

Conventions
-----------
* A 3D line is a :class:`PluckerLine` with direction ``d`` and moment ``m = p × d``, ``p`` any
  point on the line. Stacked 6-vectors are always named by their order: ``dm`` is ``[d; m]``.
  (Note 000 §6 and most SLAM papers use ``[m; d]``; this module never does.)
* Points are Euclidean ``(3,)`` arrays; homogeneous points are ``[X, Y, Z, W]`` unless a
  function name says ``wxyz``.
* Planes are homogeneous 4-vectors ``[a, b, c, e]`` meaning ``a x + b y + c z + e = 0``; the
  planes this module returns are scaled to a unit normal ``|[a, b, c]| = 1``.
* A rigid motion ``(R, t)`` maps points ``x' = R x + t``. To move a world line into a camera, pass
  ``camera_T_world`` (the inverse of the project's ``world_T_camera``).
* Camera frame x right, y down, z forward; pixels ``(u, v) = (fx X/Z + cx, fy Y/Z + cy)``; an image
  line is a homogeneous 3-vector ``l`` with ``l · [u, v, 1] = 0`` for its pixels.
* Tolerances are keyword parameters; their defaults are the module constants below. Degenerate
  inputs raise ``ValueError`` with a message naming the problem; no function returns NaN or inf.

References
----------
* G. E. Im, *Notes on Plücker Coordinates* (``/work/shared/reference/000_fd3868c8cead3e0a.txt``):
  Plücker and dual Plücker matrices, Klein quadric, joins and meets, line projection matrix, line
  intrinsic matrix, orthonormal representation and its Jacobian (eq. 84).
* Y.-B. Jia, *Plücker Coordinates for Lines in the Space* (``/work/shared/reference/001_*.txt``):
  moment about a point, reciprocal product, line distance, common perpendicular and its feet,
  intersection point, and the classification procedure of §6.
* A. Bartoli and P. Sturm, "Structure-from-motion using lines: representation, triangulation and
  bundle adjustment", CVIU 100(3), 2005: the orthonormal representation (U, W) ∈ SO(3) × SO(2).

The formulas here were re-derived for ``m = p × d`` (the notes mix ``p1 × p2`` and ``p2 × p1``
and the ``[W, X, Y, Z]`` / ``[X, Y, Z, W]`` orders); ``tests/test_geometry.py`` checks each one
against an independent computation.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only; gtsam is imported lazily at the boundary
    import gtsam

#: Degrees of freedom of a 3D line (the dimension of the orthonormal tangent [θ (3), φ (1)]).
LINE_DOF = 4
#: Length of the stacked Plücker vector [d; m].
PLUCKER_DIM = 6
#: Dimension of the SO(3) part θ of the orthonormal tangent.
ROT3_DOF = 3
#: Dimension of the SO(2) part φ of the orthonormal tangent.
ROT2_DOF = 1

#: Default tolerance on the sine of the angle between two directions below which they are
#: treated as parallel.
PARALLEL_TOL = 1e-9
#: Default absolute distance tolerance (in the length unit of the coordinates, e.g. metres).
DISTANCE_TOL = 1e-9
#: Default tolerance of the scale-free Klein residual d·m / (|d| sqrt(|d|² + |m|²)).
KLEIN_TOL = 1e-6
#: Relative tolerance for "two points are the same point" / "a vector is zero".
DEGENERATE_RTOL = 1e-12


class LineRelation(enum.Enum):
    """How two lines lie relative to each other (note 001, §6)."""

    PARALLEL = "parallel"
    COINCIDENT = "coincident"
    INTERSECTING = "intersecting"
    SKEW = "skew"


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """Return the 3×3 cross-product matrix ``[v]×`` with ``[v]× x = v × x``."""
    v = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def cofactor_matrix(a: np.ndarray) -> np.ndarray:
    """Return the cofactor matrix ``cof(A) = det(A) A^{-T}`` of a 3×3 matrix (also if singular).

    It satisfies ``(A x) × (A y) = cof(A) (x × y)``. Computed from the columns ``c_i`` of ``A`` as
    ``cof(A) = [c2 × c3, c3 × c1, c1 × c2]`` (columns), so no inverse is needed.
    """
    a = _as_matrix(a, (3, 3), "A")
    c1, c2, c3 = a[:, 0], a[:, 1], a[:, 2]
    return np.column_stack([np.cross(c2, c3), np.cross(c3, c1), np.cross(c1, c2)])


def _as_vector(x: Any, n: int, name: str) -> np.ndarray:
    arr = np.array(x, dtype=np.float64).reshape(-1) if np.ndim(x) else None
    if arr is None or arr.shape != (n,):
        raise ValueError(f"{name} must be a ({n},) vector, got shape {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries: {arr}")
    return arr


def _as_matrix(x: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.array(x, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must be a {shape[0]}×{shape[1]} matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr


def _pose_matrix(pose: Any, name: str) -> np.ndarray:
    """Return a 4×4 rigid transform from an array or anything with ``.matrix()`` (Pose3)."""
    if hasattr(pose, "matrix") and not isinstance(pose, np.ndarray):
        pose = pose.matrix()
    return _as_matrix(pose, (4, 4), name)


def _unit_plane(plane: np.ndarray, what: str) -> np.ndarray:
    normal_norm = float(np.linalg.norm(plane[:3]))
    if normal_norm == 0.0:
        raise ValueError(f"{what}: the resulting plane is degenerate (zero normal)")
    return plane / normal_norm


# --------------------------------------------------------------------------------------------
# The line type
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PluckerLine:
    r"""A 3D line in Plücker coordinates: direction ``d`` and moment ``m = p × d``.

    Attributes
    ----------
    d : np.ndarray
        Direction, float64 ``(3,)``, never zero. For a line built from points ``p`` then ``q``,
        ``d = q − p``.
    m : np.ndarray
        Moment about the origin, float64 ``(3,)``: ``m = p × d`` for any point ``p`` on the line
        (independent of the choice of ``p``). ``m = 0`` iff the line passes through the origin;
        the distance from the origin is ``|m| / |d|``.

    Notes
    -----
    * **Klein constraint**: a 6-vector ``(d, m)`` is a line iff ``d · m = 0`` (the Klein quadric,
      note 000 §3.1). The constructor does not enforce it (so that noisy estimates can be held
      and repaired); :meth:`klein_residual` measures it and :meth:`project_to_klein` repairs it.
      All other methods assume it holds.
    * **Scale**: lines are homogeneous, ``(d, m) ~ (s d, s m)`` for any ``s ≠ 0``; a negative ``s``
      reverses the orientation only. :meth:`normalized` rescales to ``|d| = 1`` keeping the sign
      of ``d``; :meth:`is_close` compares up to scale and sign.
    * Stacked vectors are in the named order ``[d; m]`` (:meth:`dm`). Note 000 §6 uses
      ``[m; d]``; never pass an anonymous 6-vector.
    * References: G. E. Im, *Notes on Plücker Coordinates* (``/work/shared/reference/000_*.txt``);
      Y.-B. Jia, *Plücker Coordinates for Lines in the Space* (``001_*.txt``).

    The arrays are read-only copies; instances are immutable values.
    """

    d: np.ndarray
    m: np.ndarray

    def __post_init__(self) -> None:
        d = _as_vector(self.d, 3, "PluckerLine direction d")
        m = _as_vector(self.m, 3, "PluckerLine moment m")
        if not np.any(d):
            raise ValueError(
                "PluckerLine direction d is zero (a line at infinity is not representable)"
            )
        d.setflags(write=False)
        m.setflags(write=False)
        object.__setattr__(self, "d", d)
        object.__setattr__(self, "m", m)

    def __repr__(self) -> str:
        return f"PluckerLine(d={self.d.tolist()}, m={self.m.tolist()})"

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def from_points(
        cls, p: np.ndarray, q: np.ndarray, *, tol: float = DEGENERATE_RTOL
    ) -> PluckerLine:
        """Line through ``p`` then ``q``: ``d = q − p``, ``m = p × d = p × q``.

        Raises
        ------
        ValueError
            If ``|q − p| <= tol · max(1, |p|, |q|)`` (the points coincide).
        """
        p = _as_vector(p, 3, "point p")
        q = _as_vector(q, 3, "point q")
        d = q - p
        scale = max(1.0, float(np.linalg.norm(p)), float(np.linalg.norm(q)))
        if np.linalg.norm(d) <= tol * scale:
            raise ValueError(f"from_points: the two points coincide ({p} and {q})")
        return cls(d, np.cross(p, d))

    @classmethod
    def from_point_direction(cls, p: np.ndarray, d: np.ndarray) -> PluckerLine:
        """Line through ``p`` with direction ``d``: ``m = p × d``. Raises if ``d`` is zero."""
        p = _as_vector(p, 3, "point p")
        d = _as_vector(d, 3, "direction d")
        if not np.any(d):
            raise ValueError("from_point_direction: the direction d is zero")
        return cls(d, np.cross(p, d))

    @classmethod
    def from_planes(
        cls, pi1: np.ndarray, pi2: np.ndarray, *, tol: float = PARALLEL_TOL
    ) -> PluckerLine:
        """Intersection line of two planes ``[a, b, c, e]`` (``a x + b y + c z + e = 0``).

        With ``pi1 = [n1, e1]`` and ``pi2 = [n2, e2]``: ``d = n1 × n2`` and
        ``m = e1 n2 − e2 n1`` (for ``x`` on both planes ``x × (n1 × n2) = n1 (x·n2) − n2 (x·n1)``
        with ``x·n_i = −e_i``).
        These are the dual Plücker coordinates of note 000 §4 rewritten for ``m = p × d``.

        Raises
        ------
        ValueError
            If a normal is zero or the planes are parallel (``|n̂1 × n̂2| <= tol``).
        """
        pi1 = _as_vector(pi1, 4, "plane pi1")
        pi2 = _as_vector(pi2, 4, "plane pi2")
        n1, e1, n2, e2 = pi1[:3], pi1[3], pi2[:3], pi2[3]
        l1, l2 = np.linalg.norm(n1), np.linalg.norm(n2)
        if l1 == 0.0 or l2 == 0.0:
            raise ValueError("from_planes: a plane has a zero normal [a, b, c]")
        d = np.cross(n1, n2)
        if np.linalg.norm(d) <= tol * l1 * l2:
            raise ValueError("from_planes: the planes are parallel, they do not meet in a line")
        return cls(d, e1 * n2 - e2 * n1)

    @classmethod
    def from_homogeneous_points_xyzw(
        cls, a_xyzw: np.ndarray, b_xyzw: np.ndarray, *, tol: float = DEGENERATE_RTOL
    ) -> PluckerLine:
        """Line through two homogeneous points ``[X, Y, Z, W]`` (``W = 0``: point at infinity).

        With ``A = [a, wa]`` and ``B = [b, wb]``: ``d = wa b − wb a`` and ``m = a × b``; for
        ``wa = wb = 1`` this is :meth:`from_points` ``(a, b)``. These are the entries of the
        Plücker matrix ``L = A Bᵀ − B Aᵀ`` (see :meth:`plucker_matrix`).

        Raises
        ------
        ValueError
            If the points coincide projectively or both are at infinity (``d`` vanishes).
        """
        a_xyzw = _as_vector(a_xyzw, 4, "homogeneous point A [X, Y, Z, W]")
        b_xyzw = _as_vector(b_xyzw, 4, "homogeneous point B [X, Y, Z, W]")
        a, wa, b, wb = a_xyzw[:3], a_xyzw[3], b_xyzw[:3], b_xyzw[3]
        d = wa * b - wb * a
        m = np.cross(a, b)
        scale = float(np.linalg.norm(a_xyzw) * np.linalg.norm(b_xyzw))
        if scale == 0.0:
            raise ValueError("from_homogeneous_points: a point is the zero vector")
        if np.linalg.norm(d) <= tol * scale:
            if np.linalg.norm(m) <= tol * scale:
                raise ValueError("from_homogeneous_points: the two points coincide")
            raise ValueError(
                "from_homogeneous_points: both points are at infinity (a line at infinity)"
            )
        return cls(d, m)

    @classmethod
    def from_homogeneous_points_wxyz(
        cls, a_wxyz: np.ndarray, b_wxyz: np.ndarray, *, tol: float = DEGENERATE_RTOL
    ) -> PluckerLine:
        """Line through two homogeneous points in ``[W, X, Y, Z]`` order (note 000 §3).

        Same as :meth:`from_homogeneous_points_xyzw` after reordering to ``[X, Y, Z, W]``.
        """
        a_wxyz = _as_vector(a_wxyz, 4, "homogeneous point A [W, X, Y, Z]")
        b_wxyz = _as_vector(b_wxyz, 4, "homogeneous point B [W, X, Y, Z]")
        return cls.from_homogeneous_points_xyzw(
            np.roll(a_wxyz, -1), np.roll(b_wxyz, -1), tol=tol
        )

    @classmethod
    def from_dm(cls, dm: np.ndarray) -> PluckerLine:
        """Line from the stacked 6-vector in the order ``[d; m]``."""
        dm = _as_vector(dm, PLUCKER_DIM, "stacked Plücker vector [d; m]")
        return cls(dm[:3], dm[3:])

    @classmethod
    def from_plucker_matrix(cls, plucker_matrix: np.ndarray) -> PluckerLine:
        """Line from its 4×4 Plücker matrix ``L = [[−[m]×, −d], [dᵀ, 0]]`` (:meth:`plucker_matrix`).

        The antisymmetric part is used, so ``H L Hᵀ`` from any real ``H`` is accepted.
        """
        big_l = _as_matrix(plucker_matrix, (4, 4), "Plücker matrix L")
        big_l = 0.5 * (big_l - big_l.T)
        d = big_l[3, :3]
        m = np.array([big_l[1, 2], big_l[2, 0], big_l[0, 1]])
        if not np.any(d):
            raise ValueError("from_plucker_matrix: the direction is zero (a line at infinity)")
        return cls(d, m)

    @classmethod
    def from_orthonormal(cls, rot_u: Any, rot_w: Any) -> PluckerLine:
        """Line from the orthonormal representation ``(U, W)`` (Bartoli & Sturm 2005).

        Parameters
        ----------
        rot_u
            ``U`` as a ``gtsam.Rot3`` or a 3×3 rotation matrix.
        rot_w
            ``W`` as a ``gtsam.Rot2``, a 2×2 rotation matrix ``[[w1, −w2], [w2, w1]]`` or the pair
            ``(w1, w2) = (cos, sin)``.

        Returns the line with ``m = w1 u1`` and ``d = w2 u2`` (so ``|d|² + |m|² = 1``); see
        :func:`plucker_from_orthonormal`. Raises ``ValueError`` if ``w2 = 0`` (line at infinity).
        """
        u = np.asarray(rot_u.matrix() if hasattr(rot_u, "matrix") else rot_u, dtype=np.float64)
        if hasattr(rot_w, "c") and hasattr(rot_w, "s"):
            w = np.array([rot_w.c(), rot_w.s()])
        else:
            w_arr = np.asarray(rot_w, dtype=np.float64)
            if w_arr.shape == (2, 2):
                w = np.array([w_arr[0, 0], w_arr[1, 0]])
            else:
                w = _as_vector(w_arr, 2, "W as (cos, sin)")
        d, m = plucker_from_orthonormal(u, w)
        return cls(d, m)

    # ---- representations --------------------------------------------------------------------

    def dm(self) -> np.ndarray:
        """Return the stacked 6-vector in the order ``[d; m]``."""
        return np.concatenate([self.d, self.m])

    def plucker_matrix(self) -> np.ndarray:
        """Return the 4×4 Plücker matrix ``L = A Bᵀ − B Aᵀ`` (homogeneous points ``[X, Y, Z, W]``).

        For this line ``L = [[−[m]×, −d], [dᵀ, 0]]`` (``A = [p, 1]``, ``B = [p + d, 1]``). It is
        antisymmetric of rank 2; ``L π`` is the meet with a plane ``π``; ``H L Hᵀ`` is the line
        mapped by a point homography ``H``.
        """
        out = np.zeros((4, 4))
        out[:3, :3] = -skew(self.m)
        out[:3, 3] = -self.d
        out[3, :3] = self.d
        return out

    def dual_plucker_matrix(self) -> np.ndarray:
        """Return the 4×4 dual Plücker matrix ``L* = P Qᵀ − Q Pᵀ`` (planes ``P, Q`` on the line).

        For this line ``L* = [[−[d]×, −m], [mᵀ, 0]]`` (``d`` and ``m`` swap roles; the scale is the
        one of :meth:`from_planes`). ``L* X`` is the plane through the line and a homogeneous
        point ``X``, and ``L* L = −(d·m) I₄``, which is zero on the Klein quadric.
        """
        out = np.zeros((4, 4))
        out[:3, :3] = -skew(self.d)
        out[:3, 3] = -self.m
        out[3, :3] = self.m
        return out

    def to_orthonormal(self, *, klein_tol: float = KLEIN_TOL) -> tuple[gtsam.Rot3, gtsam.Rot2]:
        """Return the orthonormal representation as ``(gtsam.Rot3 U, gtsam.Rot2 W)``.

        See :func:`orthonormal_from_plucker`. This is the one place this module imports gtsam.
        """
        import gtsam  # the GTSAM boundary, kept out of the module import

        rot_u, w = orthonormal_from_plucker(self.d, self.m, klein_tol=klein_tol)
        return gtsam.Rot3(rot_u), gtsam.Rot2.fromCosSin(float(w[0]), float(w[1]))

    # ---- the Klein quadric, scale, equality -------------------------------------------------

    def klein_residual(self, *, normalized: bool = True) -> float:
        """Return the Klein residual ``d · m`` (zero for a valid line).

        With ``normalized=True`` (default) the scale-free ``d·m / (|d| sqrt(|d|² + |m|²))`` is
        returned: the component of ``m`` along ``d`` at the scale ``|d|² + |m|² = 1``. It stays
        small for lines near the origin whose moment is rounding noise.
        """
        raw = float(self.d @ self.m)
        if not normalized:
            return raw
        return raw / float(np.linalg.norm(self.d) * np.sqrt(self.d @ self.d + self.m @ self.m))

    def project_to_klein(self) -> PluckerLine:
        """Return the nearest valid line: min ``|d' − d|² + |m' − m|²`` s.t. ``d'·m' = 0``.

        The optimum lies in ``span(d, m)``: an orthonormal pair ``(e1, e2)`` of that plane, rotated
        by an angle φ from ``d̂``, with ``d' = (d·e1) e1`` and ``m' = (m·e2) e2``. The cost
        ``(d·e2)² + (m·e1)²`` is ``c0 + A cos 2φ + B sin 2φ`` and is minimised in closed form
        (an orthogonal correction as in Bartoli & Sturm 2005). The metric is that of the stored
        coordinates, so the result depends on their scale, not only on the line.

        Raises
        ------
        ValueError
            If the nearest point of the Klein quadric has a zero direction (``m`` dominates and is
            nearly parallel to ``d``), i.e. no valid finite line is nearest.
        """
        d, m = self.d, self.m
        d_norm = float(np.linalg.norm(d))
        u = d / d_norm
        m_along = float(m @ u)
        m_perp = m - m_along * u
        m_perp_norm = float(np.linalg.norm(m_perp))
        if m_perp_norm > 0.0:
            v = m_perp / m_perp_norm
        else:
            v = _deterministic_perpendicular(u)
        # In the (u, v) basis: d = (a, 0), m = (b, c), with a = |d|, b = m·u, c = |m_perp|.
        a, b, c = d_norm, m_along, m_perp_norm
        coeff_cos = 0.5 * (b * b - a * a - c * c)
        coeff_sin = b * c
        phi = 0.5 * np.arctan2(-coeff_sin, -coeff_cos) if (coeff_cos or coeff_sin) else 0.0
        e1 = np.cos(phi) * u + np.sin(phi) * v
        e2 = -np.sin(phi) * u + np.cos(phi) * v
        d_new = float(d @ e1) * e1
        m_new = float(m @ e2) * e2
        if np.linalg.norm(d_new) <= DEGENERATE_RTOL * max(1.0, float(np.linalg.norm(m))):
            raise ValueError(
                "project_to_klein: the nearest Klein point has a zero direction "
                "(moment nearly parallel to and larger than the direction)"
            )
        return PluckerLine(d_new, m_new)

    def normalized(self) -> PluckerLine:
        """Return the same line scaled so that ``|d| = 1`` (the sign of ``d`` is kept)."""
        s = 1.0 / float(np.linalg.norm(self.d))
        return PluckerLine(self.d * s, self.m * s)

    def is_close(self, other: PluckerLine, *, tol: float = 1e-9) -> bool:
        """Whether two lines are equal up to scale and sign.

        Both are normalised to ``|d| = 1`` and the sign ``s = sign(d̂1 · d̂2)`` applied; the test is
        ``|d̂1 − s d̂2| <= tol`` and ``|m̂1 − s m̂2| <= tol · max(1, |m̂1|)`` (the moment, a length,
        is compared relatively for lines far from the origin).
        """
        a, b = self.normalized(), other.normalized()
        s = 1.0 if float(a.d @ b.d) >= 0.0 else -1.0
        d_err = float(np.linalg.norm(a.d - s * b.d))
        m_err = float(np.linalg.norm(a.m - s * b.m))
        return d_err <= tol and m_err <= tol * max(1.0, float(np.linalg.norm(a.m)))

    # ---- motions and projection -------------------------------------------------------------

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> PluckerLine:
        """Return the line moved by ``x' = R x + t``: ``d' = R d``, ``m' = R m + t × R d``.

        To express a world line in a camera frame pass ``R, t`` of ``camera_T_world``.
        """
        motion = line_motion_matrix_dm(rotation, translation)
        return PluckerLine.from_dm(motion @ self.dm())

    def transformed_by_pose(self, b_T_a: Any) -> PluckerLine:
        """Return this line (given in frame a) in frame b.

        ``b_T_a`` is a 4×4 matrix or a ``gtsam.Pose3`` mapping points ``x_b = b_T_a x_a``.
        """
        t = _pose_matrix(b_T_a, "b_T_a")
        return self.transformed(t[:3, :3], t[:3, 3])

    def homography_transformed(self, homography: np.ndarray) -> PluckerLine:
        """Return the line mapped by a 4×4 point homography ``X' = H X``: ``L' = H L Hᵀ``.

        Points are ``[X, Y, Z, W]``.

        Raises ``ValueError`` if ``H`` is singular on this line or maps it to the plane at infinity.
        """
        h = _as_matrix(homography, (4, 4), "homography H")
        big_l = h @ self.plucker_matrix() @ h.T
        try:
            return PluckerLine.from_plucker_matrix(big_l)
        except ValueError as exc:
            raise ValueError(
                "homography_transformed: H maps the line to the plane at infinity or to a point"
            ) from exc

    def project(self, projection: np.ndarray) -> np.ndarray:
        """Return the homogeneous image line ``l (3,)`` under a general 3×4 camera ``P = [N | n]``.

        ``l = line_projection_matrix_dm(P) @ [d; m]``; it equals ``x_a × x_b`` for the
        unnormalised projections ``x = P X`` of ``A = [p, 1]`` and ``B = [p + d, 1]``.
        """
        return line_projection_matrix_dm(projection) @ self.dm()

    def image_line(self, intrinsics: np.ndarray, camera_T_world: Any) -> np.ndarray:
        """Return the homogeneous image line ``l = K_L m_c`` of this world line.

        Parameters
        ----------
        intrinsics
            3×3 ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        camera_T_world
            4×4 matrix or ``gtsam.Pose3`` mapping world points into the camera frame (the inverse of
            the project's ``world_T_camera``).

        Returns the same vector as :meth:`project` with ``P = K [R | t]``.
        """
        camera_line = self.transformed_by_pose(camera_T_world)
        return line_intrinsic_matrix(intrinsics) @ camera_line.m

    # ---- points, distances ----------------------------------------------------------------

    def closest_point_to_origin(self) -> np.ndarray:
        """Return the point of the line nearest the origin, ``p⊥ = d × m / |d|²`` (note 001 §1)."""
        return np.cross(self.d, self.m) / float(self.d @ self.d)

    def point_at(self, t: float) -> np.ndarray:
        """Return the point ``p⊥ + t d̂`` (arc length ``t`` from the point nearest the origin)."""
        d_hat = self.d / float(np.linalg.norm(self.d))
        return self.closest_point_to_origin() + float(t) * d_hat

    def distance_to_origin(self) -> float:
        """Distance from the origin, ``|m| / |d|``."""
        return float(np.linalg.norm(self.m) / np.linalg.norm(self.d))

    def moment_about(self, point: np.ndarray) -> np.ndarray:
        """Moment about ``q`` of the unit-direction line, ``m̂ − q × d̂`` (note 001 eq. 5)."""
        q = _as_vector(point, 3, "point q")
        unit = self.normalized()
        return unit.m - np.cross(q, unit.d)

    def distance_to_point(self, point: np.ndarray) -> float:
        """Distance from the point ``q``: ``|m̂ − q × d̂|`` (note 001 §2)."""
        return float(np.linalg.norm(self.moment_about(point)))

    def closest_point(self, point: np.ndarray) -> np.ndarray:
        """Return the foot of the perpendicular from ``q``, ``q + d̂ × (m̂ − q × d̂)`` (001 eq. 6)."""
        q = _as_vector(point, 3, "point q")
        d_hat = self.d / float(np.linalg.norm(self.d))
        return q + np.cross(d_hat, self.moment_about(q))

    def contains_point(self, point: np.ndarray, *, tol: float = DISTANCE_TOL) -> bool:
        """Whether ``q`` lies on the line: distance ``<= tol · max(1, |q|)``."""
        q = _as_vector(point, 3, "point q")
        return self.distance_to_point(q) <= tol * max(1.0, float(np.linalg.norm(q)))

    # ---- two lines --------------------------------------------------------------------------

    def reciprocal_product(self, other: PluckerLine) -> float:
        """Return the reciprocal product (side operator) ``d1·m2 + d2·m1`` (as stored).

        Symmetric; zero iff the lines are coplanar; scales with both lines. For unit directions it
        is         ``± distance · sin(angle)`` (note 001 §3–4).
        """
        return float(self.d @ other.m + other.d @ self.m)

    def is_parallel(self, other: PluckerLine, *, parallel_tol: float = PARALLEL_TOL) -> bool:
        """Whether the directions are parallel: ``|d̂1 × d̂2| <= parallel_tol``."""
        return _sin_angle(self, other) <= parallel_tol

    def is_coplanar(self, other: PluckerLine, *, tol: float = DISTANCE_TOL) -> bool:
        """Whether the lines are coplanar: ``|(d̂1, m̂1) * (d̂2, m̂2)| <= tol``.

        The reciprocal product of the unit-direction lines is a length (distance × sine of the
        angle), so ``tol`` is in length units.
        """
        a, b = self.normalized(), other.normalized()
        return abs(a.reciprocal_product(b)) <= tol

    def relation(
        self,
        other: PluckerLine,
        *,
        parallel_tol: float = PARALLEL_TOL,
        distance_tol: float = DISTANCE_TOL,
    ) -> LineRelation:
        """Classify two lines by the procedure of note 001 §6.

        1. ``|d̂1 × d̂2| <= parallel_tol``: ``COINCIDENT`` if their distance (eq. 10, parallel case)
           is ``<= distance_tol``, otherwise ``PARALLEL``.
        2. Otherwise the reciprocal product decides: ``INTERSECTING`` if the distance
           ``|(d̂1, m̂1) * (d̂2, m̂2)| / |d̂1 × d̂2|`` is ``<= distance_tol``, otherwise ``SKEW``.
        """
        if self.is_parallel(other, parallel_tol=parallel_tol):
            if _parallel_distance(self, other) <= distance_tol:
                return LineRelation.COINCIDENT
            return LineRelation.PARALLEL
        if _skew_distance(self, other) <= distance_tol:
            return LineRelation.INTERSECTING
        return LineRelation.SKEW

    def distance_to_line(self, other: PluckerLine, *, parallel_tol: float = PARALLEL_TOL) -> float:
        """Distance between two lines (note 001 eq. 10).

        Non-parallel: ``|(d̂1, m̂1) * (d̂2, m̂2)| / |d̂1 × d̂2|``; parallel (``|d̂1 × d̂2| <=
        parallel_tol``): ``|d̂1 × (m̂1 − s m̂2)|`` with ``d̂2 = s d̂1``, ``s = ±1``.
        """
        if self.is_parallel(other, parallel_tol=parallel_tol):
            return _parallel_distance(self, other)
        return _skew_distance(self, other)

    def closest_points(
        self, other: PluckerLine, *, parallel_tol: float = PARALLEL_TOL
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return the feet ``(p1*, p2*)`` of the common perpendicular (``p1*`` on this line).

        Non-parallel lines: note 001 eqs. 20–21,
        ``p1* = (−m1 × (d2 × n) + (m2 · n) d1) / |n|²`` and
        ``p2* = (m2 × (d1 × n) − (m1 · n) d2) / |n|²`` with ``n = d1 × d2``
        (for intersecting lines both are the intersection point). Parallel lines have no unique
        pair; the documented choice is ``p1*`` = the point of this line nearest the origin and
        ``p2*`` its foot on ``other``.
        """
        if self.is_parallel(other, parallel_tol=parallel_tol):
            p1 = self.closest_point_to_origin()
            return p1, other.closest_point(p1)
        a, b = self.normalized(), other.normalized()
        n = np.cross(a.d, b.d)
        nn = float(n @ n)
        p1 = (-np.cross(a.m, np.cross(b.d, n)) + float(b.m @ n) * a.d) / nn
        p2 = (np.cross(b.m, np.cross(a.d, n)) - float(a.m @ n) * b.d) / nn
        return p1, p2

    def common_perpendicular(
        self,
        other: PluckerLine,
        *,
        parallel_tol: float = PARALLEL_TOL,
        distance_tol: float = DISTANCE_TOL,
    ) -> PluckerLine:
        """Return the common perpendicular of two lines.

        Non-parallel lines: note 001 eqs. 17–18 with unit directions,
        ``d⊥ = d1 × d2`` and ``m⊥ = m1 × d2 − m2 × d1 + ((d1, m1) * (d2, m2)) (d1·d2) / |d⊥|² d⊥``
        (for intersecting lines it passes through the intersection point along ``d1 × d2``).
        Distinct parallel lines: the perpendicular through the feet of :meth:`closest_points`.

        Raises
        ------
        ValueError
            If the lines coincide (every perpendicular is common).
        """
        if self.is_parallel(other, parallel_tol=parallel_tol):
            p1, p2 = self.closest_points(other, parallel_tol=parallel_tol)
            if np.linalg.norm(p2 - p1) <= distance_tol:
                raise ValueError(
                    "common_perpendicular: the lines coincide, the perpendicular is not unique"
                )
            return PluckerLine.from_points(p1, p2)
        a, b = self.normalized(), other.normalized()
        d_perp = np.cross(a.d, b.d)
        recip = a.reciprocal_product(b)
        m_perp = (
            np.cross(a.m, b.d)
            - np.cross(b.m, a.d)
            + recip * float(a.d @ b.d) / float(d_perp @ d_perp) * d_perp
        )
        return PluckerLine(d_perp, m_perp)

    def intersection(
        self,
        other: PluckerLine,
        *,
        parallel_tol: float = PARALLEL_TOL,
        distance_tol: float = DISTANCE_TOL,
    ) -> np.ndarray:
        """Return the intersection point of two intersecting lines (note 001 eq. 29).

        ``p = ((m1·d2) I + d1 m2ᵀ − d2 m1ᵀ) (d1 × d2) / |d1 × d2|²`` with unit directions.

        Raises
        ------
        ValueError
            If the lines are parallel or coincident (no single point) or skew (their distance
            exceeds ``distance_tol``).
        """
        relation = self.relation(other, parallel_tol=parallel_tol, distance_tol=distance_tol)
        if relation is not LineRelation.INTERSECTING:
            raise ValueError(f"intersection: the lines are {relation.value}, they do not meet")
        a, b = self.normalized(), other.normalized()
        n = np.cross(a.d, b.d)
        mat = float(a.m @ b.d) * np.eye(3) + np.outer(a.d, b.m) - np.outer(b.d, a.m)
        return mat @ n / float(n @ n)


# --------------------------------------------------------------------------------------------
# Private two-line helpers (unit directions)
# --------------------------------------------------------------------------------------------


def _sin_angle(line1: PluckerLine, line2: PluckerLine) -> float:
    d1 = line1.d / np.linalg.norm(line1.d)
    d2 = line2.d / np.linalg.norm(line2.d)
    return float(np.linalg.norm(np.cross(d1, d2)))


def _parallel_distance(line1: PluckerLine, line2: PluckerLine) -> float:
    a, b = line1.normalized(), line2.normalized()
    s = 1.0 if float(a.d @ b.d) >= 0.0 else -1.0
    return float(np.linalg.norm(np.cross(a.d, a.m - s * b.m)))


def _skew_distance(line1: PluckerLine, line2: PluckerLine) -> float:
    a, b = line1.normalized(), line2.normalized()
    return abs(a.reciprocal_product(b)) / float(np.linalg.norm(np.cross(a.d, b.d)))


def _deterministic_perpendicular(unit: np.ndarray) -> np.ndarray:
    """Return a unit vector ⟂ ``unit``: Gram–Schmidt of the axis with the smallest ``|unit_k|``."""
    axis = np.zeros(3)
    axis[int(np.argmin(np.abs(unit)))] = 1.0
    v = axis - float(axis @ unit) * unit
    return v / float(np.linalg.norm(v))


# --------------------------------------------------------------------------------------------
# Joins and meets (module functions)
# --------------------------------------------------------------------------------------------


def relation(
    line1: PluckerLine,
    line2: PluckerLine,
    *,
    parallel_tol: float = PARALLEL_TOL,
    distance_tol: float = DISTANCE_TOL,
) -> LineRelation:
    """Classify two lines (see :meth:`PluckerLine.relation`)."""
    return line1.relation(line2, parallel_tol=parallel_tol, distance_tol=distance_tol)


def meet_lines(
    line1: PluckerLine,
    line2: PluckerLine,
    *,
    parallel_tol: float = PARALLEL_TOL,
    distance_tol: float = DISTANCE_TOL,
) -> np.ndarray:
    """Line–line meet: the intersection point ``(3,)`` (see :meth:`PluckerLine.intersection`)."""
    return line1.intersection(line2, parallel_tol=parallel_tol, distance_tol=distance_tol)


def join_lines(
    line1: PluckerLine,
    line2: PluckerLine,
    *,
    parallel_tol: float = PARALLEL_TOL,
    distance_tol: float = DISTANCE_TOL,
) -> np.ndarray:
    """Line–line join: the plane ``[a, b, c, e]`` (unit normal) containing two coplanar lines.

    Intersecting lines: normal ``d1 × d2`` and offset ``e = −m1 · d2`` (``−n · p1`` for ``p1`` on
    line 1). Distinct parallel lines: the join of line 1 with a point of line 2.

    Raises
    ------
    ValueError
        If the lines are skew (no plane contains both) or coincide (no unique plane).
    """
    rel = line1.relation(line2, parallel_tol=parallel_tol, distance_tol=distance_tol)
    if rel is LineRelation.SKEW:
        raise ValueError("join_lines: the lines are skew, no plane contains both")
    if rel is LineRelation.COINCIDENT:
        raise ValueError("join_lines: the lines coincide, the plane is not unique")
    a, b = line1.normalized(), line2.normalized()
    if rel is LineRelation.PARALLEL:
        return join_point_line(b.closest_point_to_origin(), a, distance_tol=distance_tol)
    normal = np.cross(a.d, b.d)
    return _unit_plane(np.append(normal, -float(a.m @ b.d)), "join_lines")


def meet_plane_line_homogeneous(
    plane: np.ndarray, line: PluckerLine, *, tol: float = PARALLEL_TOL
) -> np.ndarray:
    """Plane–line meet as a homogeneous point ``[X, Y, Z, W] = L π = [a × m − e d, a · d]``.

    ``W = 0`` (a point at infinity, the direction of the line) when the line is parallel to the
    plane. Raises ``ValueError`` if the plane has a zero normal or contains the line
    (``|L π|`` relative to ``|π| |d|`` ``<= tol``, with the moment measured at unit direction).
    """
    plane = _as_vector(plane, 4, "plane [a, b, c, e]")
    n_norm = float(np.linalg.norm(plane[:3]))
    if n_norm == 0.0:
        raise ValueError("meet_plane_line: the plane has a zero normal [a, b, c]")
    unit = line.normalized()
    pi = plane / n_norm
    point = unit.plucker_matrix() @ pi
    if np.linalg.norm(point) <= tol * max(1.0, float(np.linalg.norm(unit.m)), abs(pi[3])):
        raise ValueError("meet_plane_line: the line lies in the plane, they meet in a line")
    return point


def meet_plane_line(
    plane: np.ndarray,
    line: PluckerLine,
    *,
    parallel_tol: float = PARALLEL_TOL,
) -> np.ndarray:
    """Plane–line meet: the Euclidean intersection point ``(3,)`` (note 000 §5.4, eq. 48/50).

    Raises
    ------
    ValueError
        If the plane has a zero normal, contains the line, or is parallel to it
        (``|n̂ · d̂| <= parallel_tol``, the meet is at infinity; see
        :func:`meet_plane_line_homogeneous`).
    """
    point = meet_plane_line_homogeneous(plane, line, tol=parallel_tol)
    if abs(point[3]) <= parallel_tol:
        raise ValueError("meet_plane_line: the line is parallel to the plane (meet at infinity)")
    return point[:3] / point[3]


def join_point_line(
    point: np.ndarray, line: PluckerLine, *, distance_tol: float = DISTANCE_TOL
) -> np.ndarray:
    """Point–line join: the plane ``[a, b, c, e]`` (unit normal) through a point and a line.

    ``π = L* X = [x × d − m, x · m]`` for ``X = [x, 1]`` (note 000 §5.5, eq. 51/53, re-derived for
    ``m = p × d``).

    Raises
    ------
    ValueError
        If the point lies on the line (distance ``<= distance_tol · max(1, |x|)``).
    """
    x = _as_vector(point, 3, "point x")
    if line.contains_point(x, tol=distance_tol):
        raise ValueError("join_point_line: the point lies on the line, the plane is not unique")
    unit = line.normalized()
    plane = unit.dual_plucker_matrix() @ np.append(x, 1.0)
    return _unit_plane(plane, "join_point_line")


# --------------------------------------------------------------------------------------------
# Motion and projection matrices
# --------------------------------------------------------------------------------------------


def line_motion_matrix_dm(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Return the 6×6 line motion matrix acting on the stacked ``[d; m]`` for ``x' = R x + t``.

    ``[d'; m'] = [[R, 0], [[t]× R, R]] [d; m]``, i.e. ``d' = R d`` and ``m' = R m + t × R d``
    (note 000 eq. 65 is the same map in the order ``[m; d]``).
    """
    r = _as_matrix(rotation, (3, 3), "rotation R")
    t = _as_vector(translation, 3, "translation t")
    out = np.zeros((PLUCKER_DIM, PLUCKER_DIM))
    out[:3, :3] = r
    out[3:, 3:] = r
    out[3:, :3] = skew(t) @ r
    return out


def line_projection_matrix_dm(projection: np.ndarray) -> np.ndarray:
    """Return the 3×6 line projection matrix of a 3×4 camera ``P = [N | n]``, acting on ``[d; m]``.

    ``l = [[n]× N | cof(N)] [d; m]`` with ``cof(N) = det(N) N^{-T}``. Derivation: for
    ``A = [a, 1]`` and ``B = [b, 1]``, ``P A × P B = (N a + n) × (N b + n)
    = cof(N) (a × b) + n × N (b − a) = cof(N) m + [n]× N d`` (note 000 eq. 55–57, there in the
    order ``[m; d]``).
    """
    p = _as_matrix(projection, (3, 4), "camera matrix P")
    n_mat, n_vec = p[:, :3], p[:, 3]
    return np.hstack([skew(n_vec) @ n_mat, cofactor_matrix(n_mat)])


def line_intrinsic_matrix(intrinsics: np.ndarray) -> np.ndarray:
    """Return the 3×3 line intrinsic matrix ``K_L = cof(K) = det(K) K^{-T}``; ``l = K_L m_c``.

    For ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``:
    ``K_L = [[fy, 0, 0], [−s, fx, 0], [s cy − fy cx, −fx cy, fx fy]]``, which for zero skew is
    note 000 eq. 67.
    """
    return cofactor_matrix(_as_matrix(intrinsics, (3, 3), "intrinsic matrix K"))


# --------------------------------------------------------------------------------------------
# Orthonormal representation (Bartoli & Sturm 2005), pure numpy
# --------------------------------------------------------------------------------------------


def orthonormal_from_plucker(
    d: np.ndarray, m: np.ndarray, *, klein_tol: float = KLEIN_TOL
) -> tuple[np.ndarray, np.ndarray]:
    """Return the orthonormal representation ``(U, w)`` of the line ``(d, m)``.

    ``U = [m/|m|, d/|d|, m × d/|m × d|]`` ∈ SO(3) (columns ``u1, u2, u3``, right-handed) and
    ``w = (w1, w2) = (|m|, |d|) / sqrt(|m|² + |d|²) = (cos, sin)`` of ``W = [[w1, −w2], [w2, w1]]``.

    ``u1`` is built from the component of ``m`` orthogonal to ``d`` (the Klein residual, checked
    against ``klein_tol``, is dropped). Line through the origin (``|m_⟂| <= 1e-12 |d|``):
    ``w = (0, 1)`` and ``u1`` is the deterministic unit vector ⟂ ``d`` obtained by Gram–Schmidt
    from the coordinate axis with the smallest ``|d̂_k|``.

    Raises
    ------
    ValueError
        If ``d`` is zero or ``|d·m| / (|d| sqrt(|d|² + |m|²)) > klein_tol``.
    """
    d = _as_vector(d, 3, "direction d")
    m = _as_vector(m, 3, "moment m")
    d_norm = float(np.linalg.norm(d))
    if d_norm == 0.0:
        raise ValueError("orthonormal_from_plucker: the direction d is zero")
    u2 = d / d_norm
    scale = float(np.sqrt(d @ d + m @ m))
    klein = abs(float(d @ m)) / (d_norm * scale)
    if klein > klein_tol:
        raise ValueError(
            f"orthonormal_from_plucker: d·m violates the Klein constraint "
            f"(residual {klein:.3g} > {klein_tol:.3g}); call project_to_klein() first"
        )
    m_perp = m - float(m @ u2) * u2
    m_norm = float(np.linalg.norm(m_perp))
    if m_norm <= DEGENERATE_RTOL * d_norm:
        u1 = _deterministic_perpendicular(u2)
        w = np.array([0.0, 1.0])
    else:
        u1 = m_perp / m_norm
        w = np.array([m_norm, d_norm]) / float(np.hypot(m_norm, d_norm))
    u3 = np.cross(u1, u2)
    return np.column_stack([u1, u2, u3]), w


def plucker_from_orthonormal(rot_u: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d, m)`` from the orthonormal representation: ``m = w1 u1``, ``d = w2 u2``.

    ``rot_u`` is the 3×3 ``U`` and ``w = (w1, w2) = (cos, sin)`` the first column of ``W``; the
    result has the scale ``|d|² + |m|² = 1``. (``w2 = 0`` gives ``d = 0``, a line at infinity,
    which :class:`PluckerLine` rejects.)
    """
    u = np.asarray(rot_u, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    return w[1] * u[:, 1], w[0] * u[:, 0]


def plucker_D_orthonormal(rot_u: np.ndarray, w: np.ndarray) -> np.ndarray:  # noqa: N802
    """Jacobian ``dm_D_orthonormal`` (6×4) of the stacked ``[d; m]`` w.r.t. the tangent ``[θ, φ]``.

    The tangent is that of the right-multiplicative update ``U ← U Exp([θ]×)``,
    ``W ← W R(φ)`` (what ``gtsam.Rot3.retract`` / ``gtsam.Rot2.retract`` do), evaluated at
    ``θ = 0, φ = 0`` of :func:`plucker_from_orthonormal`. With ``du1 = θ3 u2 − θ2 u3``,
    ``du2 = θ1 u3 − θ3 u1``, ``dw1 = −w2 φ``, ``dw2 = w1 φ``::

        d rows: [ w2 u3,   0,     −w2 u1,  w1 u2 ]
        m rows: [ 0,      −w1 u3,  w1 u2, −w2 u1 ]

    (note 000 eq. 84 in the order ``[m; d]``).
    """
    u = np.asarray(rot_u, dtype=np.float64)
    w1, w2 = float(w[0]), float(w[1])
    u1, u2, u3 = u[:, 0], u[:, 1], u[:, 2]
    jac = np.zeros((PLUCKER_DIM, LINE_DOF))
    jac[:3, 0] = w2 * u3
    jac[:3, 2] = -w2 * u1
    jac[:3, 3] = w1 * u2
    jac[3:, 1] = -w1 * u3
    jac[3:, 2] = w1 * u2
    jac[3:, 3] = -w2 * u1
    return jac


def world_tangent_D_anchored_tangent(  # noqa: N802
    rot_u_anchored: np.ndarray, w_anchored: np.ndarray, anchor_world: np.ndarray,
) -> np.ndarray:
    """Jacobian (4×4) of the world line's tangent ``[θ, φ]`` w.r.t. the anchored line's.

    The anchored orthonormal representation ``(U_a, w_a)`` stands for ``(d, m_a)`` with
    ``m_a = m − a × d`` (the moment about the anchor ``a``); the world line is
    ``x = [d; m] = M·[d; m_a]``, ``M = [[I, 0], [[a]×, I]]``, brought to unit norm. Both tangents
    are those of the right-multiplicative updates of :func:`plucker_D_orthonormal`. With
    ``x' = M·x_a`` and the world representation ``(U, w)`` of ``x = x'/|x'|``::

        ∂x/∂δ_a = (I − x xᵀ)·M·J_a / |x'|,   δ_w = J_w⁺ · ∂x/∂δ_a

    (``J_a``, ``J_w`` the 6×4 :func:`plucker_D_orthonormal` at the two representations; the
    columns of ``J_w`` span the tangent of the unit Plücker quadric at ``x``, where ∂x lies).
    A covariance in the anchored tangent maps to the world tangent as ``T Σ Tᵀ``.
    """
    rot_u_anchored = _as_matrix(rot_u_anchored, (3, 3), "U")
    anchor = _as_vector(anchor_world, 3, "anchor")
    d_a, m_a = plucker_from_orthonormal(rot_u_anchored, w_anchored)
    x_prime = np.concatenate([d_a, m_a + np.cross(anchor, d_a)])
    scale = float(np.linalg.norm(x_prime))
    x = x_prime / scale
    rot_u, w = orthonormal_from_plucker(x[:3], x[3:], klein_tol=math.inf)
    motion = np.eye(PLUCKER_DIM)
    motion[3:, :3] = skew(anchor)
    dx = (np.eye(PLUCKER_DIM) - np.outer(x, x)) @ motion @ plucker_D_orthonormal(
        rot_u_anchored, w_anchored) / scale
    return np.linalg.lstsq(plucker_D_orthonormal(rot_u, w), dx, rcond=None)[0]
