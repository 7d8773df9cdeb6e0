"""The line reprojection factor: pixel distances of a segment's endpoints to the projected line.

Values and conventions
----------------------
* Pose key: a ``gtsam.Pose3`` **T_world_camera** (``world_T_camera = (R, t)``: a point ``p_c``
  in the camera maps to ``R p_c + t`` in the world). GTSAM perturbs on the right,
  ``T · Exp(ξ)`` with ``ξ = [ω, v]`` (rotation first). Camera frame: x right, y down, z forward.
* Line keys: the orthonormal representation of the world line (Bartoli & Sturm 2005), a
  ``gtsam.Rot3`` U and a ``gtsam.Rot2`` W, with ``m_w = w1·u1`` and ``d_w = w2·u2``
  (``u_i`` the columns of U, ``(w1, w2) = (cos, sin)`` of W; this scale has ``|m|² + |d|² = 1``),
  updated ``U·Exp(θ)`` and ``W·R(φ)``.
* Anchor (optional, per line, a constant of the factor): the line's values may be the line in a
  frame translated to a world point ``a`` (``anchor_world``): the values hold ``(d_w, m_a)``
  with ``m_a = m_w − a × d_w``, i.e. the moment about the anchor. The error is that of the camera
  ``(R, t − a)`` seen against the anchored line (``m_w − t × d_w = m_a − (t − a) × d_w``); the
  pose Jacobian is unchanged (``(R, t − a) = (I, −a)·T``, a constant factor on the left, and
  GTSAM perturbs on the right). Why: ``U``'s rotation about the line moves the line by
  ``|m|·θ``, free when the line passes through the origin of its frame (``m = 0``); anchored at
  a camera that sees it, ``|m_a|`` is that camera's distance to the line. Default: the origin.
* Calibration: ``gtsam.Cal3_S2`` with zero skew (a non-zero skew is rejected). Pixel origin at the
  centre of the top-left pixel.

The measurement model (note 000, eqs. 65–68, re-derived for these conventions)
-----------------------------------------------------------------------------
The line in camera coordinates is ``m_c = Rᵀ (m_w − t × d_w)``, ``d_c = Rᵀ d_w``. Its image is
``l = K_L · m_c`` with the line intrinsic matrix (the cofactor of K)
``K_L = [[fy, 0, 0], [0, fx, 0], [−fy·cx, −fx·cy, fx·fy]]``. The error is the pair of *signed*
distances in pixels, unwhitened, of the measured endpoints ``x_k = (u_k, v_k, 1)``::

    e_k = (x_k · l) / ρ,     ρ = sqrt(l1² + l2²),   k = start, end.

(The sign follows the orientation of ``(m, d)``; it is smooth on the manifold.) The noise model
whitens, so ``gtsam.noiseModel.Robust`` (Huber, Cauchy, Tukey, …) works as with any factor.

Jacobians (derived here; note 000's eq. 85 is for T_camera_world with a left perturbation):
with ``B = ∂e/∂m_c`` (2×3) = ``[∂e/∂l] · K_L`` and ``∂e_k/∂l = (x_k − e_k·l/ρ ⊙ [1, 1, 0]) / ρ``,

* ``∂m_c/∂ω = [m_c]×`` and ``∂m_c/∂v = [d_c]×`` (right perturbation of T_world_camera), so
  ``e_D_pose = [B·[m_c]×, B·[d_c]×]`` (2×6);
* with ``u_ic = Rᵀ u_i`` and ``τ = Rᵀ t``: ``∂m_c/∂θ = [−s·τ×u3c, −c·u3c, c·u2c + s·τ×u1c]`` and
  ``∂m_c/∂φ = −s·u1c − c·τ×u2c``, so ``e_D_U = B·∂m_c/∂θ`` (2×3) and ``e_D_W = B·∂m_c/∂φ`` (2×1).

Degenerate geometry
-------------------
When the image of the line collapses — the line passes through (or within ``tol`` of) the camera
centre, or lies in the camera's principal plane z = 0, so that ``ρ_n = sqrt(m_c1² + m_c2²)`` is at
most ``tol · max(|m_c|, |d_c|)`` — the factor returns the constant error
``[degenerate_residual_px, degenerate_residual_px]`` with zero Jacobians: finite, no information,
and large enough that an outlier gate rejects the observation. Such evaluations are counted in
:attr:`LineReprojectionBatch.degenerate_evaluations`. The factor measures distances to the
*infinite* projected line and so is defined for a line behind the camera too (it returns that
finite distance); keeping landmarks in front of the cameras is the job of the triangulation gates.

Speed: one cache for many factors
---------------------------------
A ``gtsam.CustomFactor`` calls back into Python once per factor, and that call alone costs a few
µs. To stay within a small multiple of it, factors made by one :class:`LineReprojectionBatch`
share a cache: the first factor that finds the cache stale reads every variable of the batch
from the ``gtsam.Values`` being evaluated, recomputes *all* factors touching a changed variable in
one vectorised numpy pass, and every factor then only checks (exactly, with ``equals(…, 0)``) that
its own three values are the ones the cache was computed at and copies its rows out. Results are
therefore exactly those of evaluating each factor on its own; only the cost is shared.

Reading every variable costs about 1 µs per variable, which on a grown map is most of an
incremental update that only adds factors. So a factor never linearised yet (*fresh*: just made)
that finds the cache stale refreshes only the fresh factors: it reads just their variables and
computes them in one pass (when such a read changes a variable other factors were computed at,
those are marked stale). Any other stale factor triggers the full refresh above.

Even the per-factor check (three reads and three ``equals``) is most of a factor's Python cost
when iSAM2 linearises hundreds of unchanged factors in a batch step. Inside
:meth:`LineReprojectionBatch.frozen` (a promise that one ``Values`` object is not modified,
which ``ISAM2.update`` keeps for its linearisation point) each *variable* is checked once and
factors on checked variables return their rows directly.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Sequence

import gtsam
import numpy as np

POSE_DOF = 6
ROT3_DOF = 3
ROT2_DOF = 1
RESIDUAL_DIM = 2

#: Default error (pixels, per endpoint) returned when the image of the line collapses.
DEFAULT_DEGENERATE_RESIDUAL_PX = 1.0e3
#: Default relative tolerance of the collapse test (see the module docstring).
DEFAULT_DEGENERACY_TOL = 1.0e-9

#: Above this many slots read at once, their cache columns are written in one numpy call.
_FEW_SLOTS = 8

# Cache levels of a factor's row.
_STALE, _ERROR, _JACOBIANS = 0, 1, 2


def _check_calibration(calibration: gtsam.Cal3_S2) -> tuple[float, float, float, float]:
    fx, fy, skew = calibration.fx(), calibration.fy(), calibration.skew()
    cx, cy = calibration.px(), calibration.py()
    if skew != 0.0:
        raise ValueError(f"line reprojection factor: skew must be 0, got {skew}")
    if not (math.isfinite(fx) and math.isfinite(fy) and fx > 0.0 and fy > 0.0):
        raise ValueError(f"line reprojection factor: focal lengths must be > 0, got {fx}, {fy}")
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"line reprojection factor: principal point not finite: {cx}, {cy}")
    return fx, fy, cx, cy


def _check_pixel(point_px: Sequence[float], what: str) -> tuple[float, float]:
    if (type(point_px) in (tuple, list) and len(point_px) == 2) or (
            type(point_px) is np.ndarray and point_px.shape == (2,)):
        # the common case without numpy calls (a factor is made per observation)
        try:
            x, y = float(point_px[0]), float(point_px[1])
        except (TypeError, ValueError):
            x = y = math.nan
        if math.isfinite(x) and math.isfinite(y):
            return x, y
    try:
        arr = np.asarray(point_px, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        arr = np.full(1, np.nan)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"line reprojection factor: {what} must be 2 finite pixels, "
                         f"got {point_px}")
    return float(arr[0]), float(arr[1])


#: The anchor of a line without one (the world origin).
_ORIGIN = (0.0, 0.0, 0.0)


def _check_anchor(anchor_world: Sequence[float]) -> tuple[float, float, float]:
    if (type(anchor_world) is np.ndarray and anchor_world.shape == (3,)
            and anchor_world.dtype == np.float64):
        x, y, z = anchor_world.tolist()
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            return x, y, z
    try:
        arr = np.asarray(anchor_world, dtype=float)
    except (TypeError, ValueError):
        arr = np.full(1, np.nan)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"line reprojection factor: anchor_world must be 3 finite numbers, "
                         f"got {anchor_world}")
    return float(arr[0]), float(arr[1]), float(arr[2])


class _GrowingArray:
    """A numpy array with amortised appends along axis 0 (``view`` is the filled part)."""

    def __init__(self, row_shape: tuple[int, ...], dtype: type = np.float64, fill: float = 0.0):
        self._fill = fill
        self._data = np.full((16, *row_shape), fill, dtype=dtype)
        self.size = 0

    def append(self, row) -> int:
        """Append ``row``; returns its index. Growth reallocates (old views go stale)."""
        if self.size == len(self._data):
            grown = np.full((2 * len(self._data), *self._data.shape[1:]), self._fill,
                            dtype=self._data.dtype)
            grown[: self.size] = self._data
            self._data = grown
        self._data[self.size] = row
        self.size += 1
        return self.size - 1

    @property
    def view(self) -> np.ndarray:
        return self._data[: self.size]


_NEXT, _PREV = [1, 2, 0], [2, 0, 1]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over axis 0 of broadcastable ``(3, ...)`` stacks (component-major).

    Faster than ``np.cross`` on ``(n, 3)``; one call covers several vectors per column.
    """
    return a[_NEXT] * b[_PREV] - a[_PREV] * b[_NEXT]


#: Packed column layouts of :func:`line_reprojection_errors` (one column per factor).
POSE_ROWS = 12  # world_R_camera row-major (9), world_t_camera (3)
LINE_ROWS = 11  # U row-major (9), cos and sin of W (2)
MEASUREMENT_ROWS = 8  # fx, fy, cx, cy, u_start, v_start, u_end, v_end
#: Per-factor constants of the kernel (:func:`measurement_constants`): x'_k = K_Lᵀ·x_k for the
#: start and end point, component-major (3 × 2), then fy² and fx².
CONSTANT_ROWS = 8


class _GrowingColumns:
    """A ``(rows, n)`` numpy array with amortised appends of columns (``view``: the filled part)."""

    def __init__(self, rows: int, fill: float = np.nan):
        self._fill = fill
        self._data = np.full((rows, 16), fill)
        self.size = 0

    def append(self, column) -> int:
        """Append ``column``; returns its index."""
        if self.size == self._data.shape[1]:
            grown = np.full((self._data.shape[0], 2 * self.size), self._fill)
            grown[:, : self.size] = self._data
            self._data = grown
        self._data[:, self.size] = column
        self.size += 1
        return self.size - 1

    @property
    def view(self) -> np.ndarray:
        return self._data[:, : self.size]


def measurement_constants(measurements: np.ndarray) -> np.ndarray:
    """Kernel constants ``(8, n)`` from measurements ``(8, n)``: fx, fy, cx, cy, u_s, v_s, u_e, v_e.

    With the line intrinsic matrix K_L, ``x_k · (K_L m_c) = (K_Lᵀ x_k) · m_c`` and
    ``K_Lᵀ x_k = (fy·(u_k − cx), fx·(v_k − cy), fx·fy)``; ``ρ² = fy²·m_c1² + fx²·m_c2²``.
    """
    fx, fy, cx, cy = measurements[:4]
    constants = np.empty((CONSTANT_ROWS, measurements.shape[1]))
    constants[0:2] = fy * (measurements[4::2] - cx)
    constants[2:4] = fx * (measurements[5::2] - cy)
    constants[4:6] = fx * fy
    constants[6] = fy * fy
    constants[7] = fx * fx
    return constants


def _measurement_constants_of_one(fx: float, fy: float, cx: float, cy: float,
                                  start: tuple[float, float],
                                  end: tuple[float, float]) -> tuple[float, ...]:
    """:func:`measurement_constants` of one factor in Python floats (the same bits)."""
    return (fy * (start[0] - cx), fy * (end[0] - cx), fx * (start[1] - cy), fx * (end[1] - cy),
            fx * fy, fx * fy, fy * fy, fx * fx)


def line_reprojection_errors(
    poses: np.ndarray,
    lines: np.ndarray,
    measurements: np.ndarray,
    *,
    with_jacobians: bool = True,
    degenerate_residual_px: float = DEFAULT_DEGENERATE_RESIDUAL_PX,
    degeneracy_tol: float = DEFAULT_DEGENERACY_TOL,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None, np.ndarray]:
    """Evaluate ``n`` line reprojection errors (and Jacobians) at once; pure numpy.

    Parameters
    ----------
    poses
        ``(12, n)``, component-major: T_world_camera's rotation (row-major) then translation.
    lines
        ``(11, n)``: U (row-major) then ``(cos, sin)`` of W.
    measurements
        ``(8, n)``: ``fx, fy, cx, cy`` then the endpoints ``u_start, v_start, u_end, v_end`` (px).

    Returns
    -------
    e, e_D_pose, e_D_U, e_D_W, degenerate
        ``(n, 2)`` errors; ``(n, 2, 6)``, ``(n, 2, 3)``, ``(n, 2, 1)`` Jacobians (``None`` unless
        ``with_jacobians``) in GTSAM's tangent orders; ``(n,)`` bool mask of collapsed images.
    """
    return _errors(poses, lines, measurement_constants(measurements), with_jacobians,
                   degenerate_residual_px, degeneracy_tol)


def _errors(poses, lines, constants, with_jacobians, degenerate_residual_px, degeneracy_tol):
    """:func:`line_reprojection_errors` on :func:`measurement_constants` (see the module doc).

    Written for few columns (an incremental update brings a few dozen): numpy's cost per call
    dominates there, so the count of array operations is what is kept small. Notation: B_k =
    ∂e_k/∂m_c (k = start, end), u_jc = Rᵀ u_j, τ = Rᵀ t, q_k = B_k × τ; the θ and φ Jacobians
    use B_k · (τ × u) = q_k · u.
    """
    n = poses.shape[1]
    R = poses[:9].reshape(3, 3, n)  # R[i, j]: row i, column j
    U = lines[:9].reshape(3, 3, n)  # U[i, j]: component i of column u_j
    c, s = lines[9], lines[10]
    # V[j] = Rᵀ·(u_1, u_2[, u_3], t)[j], (3, n) each; the error needs u_1 and u_2 only
    V = np.einsum("jin,jkn->kin", R,
                  np.concatenate((U if with_jacobians else U[:, :2], poses[9:12, None]), axis=1))
    u2c, tau = V[1], V[-1]
    m_c = c * V[0] - s * _cross(tau, u2c)
    m0, m1, m2 = m_c
    a = constants[6] * m0  # ρ·∂ρ/∂m_c = (fy²·m0, fx²·m1, 0)
    b = constants[7] * m1
    # Collapse: sqrt(m0² + m1²) <= tol·max(|m_c|, |d_c|), with |d_c| = |s| (u_2 is a unit vector)
    n2 = m0 * m0 + m1 * m1
    degenerate = ~(n2 > (degeneracy_tol * degeneracy_tol) * np.maximum(n2 + m2 * m2, s * s))
    any_degenerate = bool(degenerate.any())
    rho2 = a * m0 + b * m1
    if any_degenerate:
        rho2[degenerate] = 1.0
    inv_rho = 1.0 / np.sqrt(rho2)
    xp = constants[:6].reshape(3, 2, n)  # xp[i, k]: component i of K_Lᵀ·x_k
    e = (xp[0] * m0 + xp[1] * m1 + xp[2] * m2) * inv_rho  # (2, n)
    if any_degenerate:
        e[:, degenerate] = degenerate_residual_px
    if not with_jacobians:
        return e.T, None, None, None, degenerate

    # B_k = (xp_k − e_k·(a, b, 0)/ρ) / ρ
    e_over_rho = e * inv_rho
    B = np.empty((3, RESIDUAL_DIM, n))
    B[0] = (xp[0] - e_over_rho * a) * inv_rho
    B[1] = (xp[1] - e_over_rho * b) * inv_rho
    B[2] = xp[2] * inv_rho
    # X[:, k, j] = B_k × (m_c, d_c, τ)[j]: rows B_k·[m_c]×, B_k·[d_c]× of e_D_pose, and q_k
    w0, w1, w2 = np.stack((m_c, s * u2c, tau), axis=1)
    b0, b1, b2 = B[0][:, None], B[1][:, None], B[2][:, None]
    X = np.empty((3, RESIDUAL_DIM, 3, n))
    X[0] = b1 * w2 - b2 * w1
    X[1] = b2 * w0 - b0 * w2
    X[2] = b0 * w1 - b1 * w0
    e_D_pose = X[:, :, :2].transpose(3, 1, 2, 0).reshape(n, RESIDUAL_DIM, POSE_DOF)
    # D[p, j] = P_p · u_jc for P = (B_start, B_end, q_start, q_end)
    P = np.concatenate((B, X[:, :, 2]), axis=1)
    Vt = V[:3].transpose(1, 0, 2)  # Vt[i, j]: component i of u_jc
    D = P[0][:, None] * Vt[0] + P[1][:, None] * Vt[1] + P[2][:, None] * Vt[2]
    # ∂m_c/∂θ = [−s·τ×u3c, −c·u3c, c·u2c + s·τ×u1c], ∂m_c/∂φ = −s·u1c − c·τ×u2c
    J = np.empty((ROT3_DOF + ROT2_DOF, RESIDUAL_DIM, n))
    J[0] = -s * D[2:, 2]
    J[1] = -c * D[:2, 2]
    J[2] = c * D[:2, 1] + s * D[2:, 0]
    J[3] = -(s * D[:2, 0] + c * D[2:, 1])
    J = J.transpose(2, 1, 0)  # (n, 2, 4)
    e_D_U, e_D_W = J[:, :, :ROT3_DOF], J[:, :, ROT3_DOF:]
    if any_degenerate:
        e_D_pose[degenerate] = 0.0
        e_D_U[degenerate] = 0.0
        e_D_W[degenerate] = 0.0
    return e.T, e_D_pose, e_D_U, e_D_W, degenerate


class LineReprojectionBatch:
    """Makes line reprojection factors that share one evaluation cache (see the module docstring).

    Create one batch per graph or iSAM2 instance and make all its line factors with
    :meth:`factor`. A factor stays valid when the batch is shared with other graphs; sharing only
    costs time (a refresh reads the variables of all active factors of the batch that are present
    in the ``gtsam.Values`` being evaluated). Call :meth:`deactivate` for a factor removed from its
    graph so that refreshes skip it.

    Parameters
    ----------
    degenerate_residual_px
        Error per endpoint returned when the image of the line collapses.
    degeneracy_tol
        Relative tolerance of the collapse test.
    """

    def __init__(
        self,
        degenerate_residual_px: float = DEFAULT_DEGENERATE_RESIDUAL_PX,
        degeneracy_tol: float = DEFAULT_DEGENERACY_TOL,
    ) -> None:
        if not (math.isfinite(degenerate_residual_px) and degenerate_residual_px >= 0.0):
            raise ValueError("degenerate_residual_px must be finite and >= 0")
        # read-only (properties below): cached rows were computed with them
        self._degenerate_residual_px = float(degenerate_residual_px)
        self._degeneracy_tol = float(degeneracy_tol)
        #: Number of factor evaluations that met a collapsed line image.
        self.degenerate_evaluations = 0
        #: Number of cache refreshes (vectorised passes) so far, and how many were of the
        #: fresh (never linearised) factors only.
        self.refreshes = 0
        self.fresh_refreshes = 0
        #: Factor rows computed error-only, and with Jacobians, so far.
        self.error_rows = 0
        self.jacobian_rows = 0
        self._linearisations = [0]  # callbacks asked for Jacobians (a cell the closures share)
        # Frozen sessions (see :meth:`frozen`): [the frozen Values or None, the session number].
        # A slot is verified in a session when its cached value was compared with (or read
        # from) the frozen Values during that session.
        self._session = [None, 1]
        self._pose_verified: list[int] = []
        self._line_verified: list[int] = []
        # Variables: pose slots and line slots (a (u_key, w_key) pair), with the gtsam objects the
        # cache was computed at and their numbers.
        self._pose_slot: dict[int, int] = {}
        self._pose_keys: list[int] = []
        self._pose_obj: list[gtsam.Pose3 | None] = []
        self._pose_columns = _GrowingColumns(POSE_ROWS)
        self._line_slot: dict[tuple[int, int], int] = {}
        self._line_keys: list[tuple[int, int]] = []
        self._u_obj: list[gtsam.Rot3 | None] = []
        self._w_obj: list[gtsam.Rot2 | None] = []
        self._line_columns = _GrowingColumns(LINE_ROWS)
        self._line_anchor = _GrowingColumns(3, fill=0.0)  # anchor_world per line slot
        self._line_anchor_tuples: list[tuple[float, float, float]] = []  # the same, compared
        self._anchored = False  # any non-zero anchor (else the kernel skips the shift)
        # Factors.
        self._f_pose = _GrowingArray((), dtype=np.int64)
        self._f_line = _GrowingArray((), dtype=np.int64)
        # The same slots as Python lists: the fresh path works on a few dozen factors, where
        # list lookups cost less than numpy calls.
        self._f_pose_list: list[int] = []
        self._f_line_list: list[int] = []
        self._f_constants = _GrowingColumns(CONSTANT_ROWS)
        self._f_active = _GrowingArray((), dtype=np.bool_)
        self._level = bytearray()  # per factor: _STALE, _ERROR or _JACOBIANS
        self._fresh_flag = bytearray()  # per factor: 1 until first computed with Jacobians
        self._fresh: list[int] = []  # the factors flagged fresh (and maybe a few no longer)
        self._e = _GrowingArray((RESIDUAL_DIM,))
        self._J_pose = _GrowingArray((RESIDUAL_DIM, POSE_DOF))
        self._J_u = _GrowingArray((RESIDUAL_DIM, ROT3_DOF))
        self._J_w = _GrowingArray((RESIDUAL_DIM, ROT2_DOF))
        # Per factor, a view of its error row in the result array: a list lookup is cheaper
        # than numpy indexing in the per-factor callback. Rebuilt when the arrays grow. (The
        # Jacobians' views are made when handed over, once per computation: four views and a
        # tuple per factor kept ~0.5 KB per observation alive.)
        self._rows: list[np.ndarray] = []
        # Per factor, its Jacobians as a gtsam.JacobianVector (C++ matrices), made when a factor
        # is linearised a second time at the same rows: handing GTSAM ``H[:] = jacobians``
        # copies in C++, where ``H[0], H[1], H[2] = ...`` converts three numpy arrays (measured:
        # an empty CustomFactor's linearisation 3.5 -> 1.5 µs; making the vector costs about
        # one conversion more, so not at the first use). None: not linearised since computed;
        # False: once.
        self._jacobians: list[gtsam.JacobianVector | bool | None] = []
        self._evaluate = None  # the factors' shared callback (see _evaluate_function)

    def __len__(self) -> int:
        return self._f_pose.size

    @property
    def degenerate_residual_px(self) -> float:
        """Error per endpoint returned when the image of the line collapses (read-only)."""
        return self._degenerate_residual_px

    @property
    def degeneracy_tol(self) -> float:
        """Relative tolerance of the collapse test (read-only)."""
        return self._degeneracy_tol

    @property
    def linearisations(self) -> int:
        """How many times GTSAM linearised a factor of this batch (callbacks asking for H)."""
        return self._linearisations[0]

    # -- building -------------------------------------------------------------------------------

    def factor(
        self,
        pose_key: int,
        u_key: int,
        w_key: int,
        calibration: gtsam.Cal3_S2,
        start_px: Sequence[float],
        end_px: Sequence[float],
        noise_model: gtsam.noiseModel.Base,
        anchor_world: Sequence[float] | None = None,
    ) -> gtsam.CustomFactor:
        """Make a line reprojection factor on (pose, U, W); see :func:`line_reprojection_factor`."""
        fx, fy, cx, cy = _check_calibration(calibration)
        anchor = _ORIGIN if anchor_world is None else _check_anchor(anchor_world)
        start = _check_pixel(start_px, "start_px")
        end = _check_pixel(end_px, "end_px")
        if noise_model.dim() != RESIDUAL_DIM:
            raise ValueError(f"line reprojection factor: noise model must be {RESIDUAL_DIM}-D, "
                             f"got {noise_model.dim()}-D")
        if len({pose_key, u_key, w_key}) != 3:
            raise ValueError("line reprojection factor: pose, U and W keys must differ")

        pose_slot = self._pose_slot.get(pose_key)
        if pose_slot is None:
            pose_slot = self._pose_slot[pose_key] = len(self._pose_keys)
            self._pose_keys.append(pose_key)
            self._pose_obj.append(None)
            self._pose_verified.append(0)
            self._pose_columns.append(np.nan)  # never equal: read on first use
        line_slot = self._line_slot.get((u_key, w_key))
        if line_slot is None:
            line_slot = self._line_slot[(u_key, w_key)] = len(self._line_keys)
            self._line_keys.append((u_key, w_key))
            self._u_obj.append(None)
            self._w_obj.append(None)
            self._line_verified.append(0)
            self._line_columns.append(np.nan)
            self._line_anchor.append(anchor)
            self._line_anchor_tuples.append(anchor)
            self._anchored = self._anchored or anchor != _ORIGIN
        elif self._line_anchor_tuples[line_slot] != anchor:
            raise ValueError(
                f"line reprojection factor: the line ({u_key}, {w_key}) has the anchor "
                f"{self._line_anchor.view[:, line_slot].tolist()} in this batch, got "
                f"{list(anchor)}")
        index = self._f_pose.append(pose_slot)
        self._f_line.append(line_slot)
        self._f_pose_list.append(pose_slot)
        self._f_line_list.append(line_slot)
        self._f_constants.append(_measurement_constants_of_one(fx, fy, cx, cy, start, end))
        self._f_active.append(True)
        self._level.append(_STALE)
        self._fresh_flag.append(1)
        self._fresh.append(index)
        results = (self._e, self._J_pose, self._J_u, self._J_w)
        capacity = len(self._e._data)
        for arr in results:
            arr.append(0.0)
        if len(self._e._data) != capacity:  # reallocated: every view is stale
            self._rows[:] = self._e.view
        else:
            self._rows.append(self._e.view[index])
        self._jacobians.append(None)
        evaluate = self._evaluate
        if evaluate is None:
            evaluate = self._evaluate = self._evaluate_function()
        return gtsam.CustomFactor(noise_model, [pose_key, u_key, w_key],
                                  functools.partial(evaluate, index, pose_slot, line_slot,
                                                    pose_key, u_key, w_key))

    def deactivate(self, index: int) -> None:
        """Skip factor ``index`` (creation order) in refreshes, e.g. after removing it from iSAM2.

        A deactivated factor that is evaluated anyway is reactivated, so results stay correct.
        """
        self._f_active.view[index] = False
        self._level[index] = _STALE
        self._fresh_flag[index] = 0  # a later evaluation takes the full refresh

    @contextlib.contextmanager
    def frozen(self, values: gtsam.Values):
        """Promise that ``values`` is not modified while the ``with`` block runs.

        Inside the block, a factor evaluated at that very object (``is``) checks each variable
        against the cache once, not once per factor: the first factor that needs a variable
        reads and compares it, and later factors on verified variables return their cached rows
        at once. ``ISAM2.update`` keeps the promise for its linearisation point (see
        ``ISAM2::update``: new values are inserted and ``theta_.retractMasked`` runs before the
        first linearisation; the new factors, the relinearised ones and a batch step are all
        linearised at the same ``theta_``), so :class:`linebackend.isam.IsamRunner` wraps its
        updates in this (and :func:`linebackend.levenberg_marquardt.levenberg_marquardt` each
        evaluation). An evaluation at any other ``Values`` inside the block unverifies the
        variables it reads into the cache, so results stay exact.
        """
        state = self._session
        if state[0] is not None:
            raise RuntimeError("LineReprojectionBatch.frozen: sessions do not nest")
        state[0] = values
        state[1] += 1
        try:
            yield
        finally:
            state[0] = None
            state[1] += 1

    def clear_cache(self) -> None:
        """Forget all cached evaluations (the factors stay valid)."""
        self._level[:] = bytes(len(self._level))

    # -- evaluation -----------------------------------------------------------------------------

    def _evaluate_function(self):
        # The callback of every factor of the batch, called through a functools.partial that
        # holds the factor's index, slots and keys: one closure per batch, not one per factor
        # (a closure per factor kept 18 cells alive, ~0.9 KB per observation).
        # The hot path of every linearisation: keep it to list lookups and the exact checks.
        refresh = self._refresh
        level, rows, jacobians = self._level, self._rows, self._jacobians
        J_pose, J_u, J_w = self._J_pose, self._J_u, self._J_w  # noqa: N806 - e_D_* arrays
        pose_obj, u_obj, w_obj = self._pose_obj, self._u_obj, self._w_obj
        linearisations = self._linearisations
        make_jacobians = gtsam.JacobianVector
        session, pose_verified, line_verified = self._session, self._pose_verified, \
            self._line_verified

        def evaluate(index, pose_slot, line_slot, pose_key, u_key, w_key,
                     this, values, H):  # noqa: ARG001 - gtsam.CustomFactor's (this, values, H)
            frozen = values is session[0]
            if (frozen and level[index] and pose_verified[pose_slot] == session[1]
                    and line_verified[line_slot] == session[1]):
                cached = True  # both variables verified against these Values in this session
            else:
                world_T_camera = values.atPose3(pose_key)
                U = values.atRot3(u_key)
                W = values.atRot2(w_key)
                cached = (world_T_camera.equals(pose_obj[pose_slot], 0.0)
                          and U.equals(u_obj[line_slot], 0.0)
                          and W.equals(w_obj[line_slot], 0.0)) if level[index] else False
                if cached and frozen:
                    pose_verified[pose_slot] = line_verified[line_slot] = session[1]
            if H is None:  # error only
                if not cached:
                    refresh(values, _ERROR, index)
                return rows[index]
            linearisations[0] += 1
            if not (cached and level[index] == _JACOBIANS):
                refresh(values, _JACOBIANS, index)
            matrices = jacobians[index]
            if matrices is None:  # first linearisation since computed: three conversions
                jacobians[index] = False
                H[0] = J_pose._data[index]
                H[1] = J_u._data[index]
                H[2] = J_w._data[index]
            else:
                if matrices is False:  # linearised again at these rows: keep them in C++
                    matrices = jacobians[index] = make_jacobians(
                        [J_pose._data[index], J_u._data[index], J_w._data[index]])
                H[:] = matrices  # the three Jacobians, copied in C++
            return rows[index]

        return evaluate

    def _verifying(self, values: gtsam.Values) -> int:
        """Return the mark for slots read from ``values`` (see :meth:`frozen`).

        The current session's number for the frozen Values; 0 (unverified) for any other, whose
        numbers the cache then holds: a column only changes when its slot is read.
        """
        state = self._session
        return state[1] if values is state[0] else 0

    def _refresh(self, values: gtsam.Values, need: int, caller: int) -> None:
        """Bring factor ``caller`` (and others at the same time) up to date with ``values``.

        A fresh caller refreshes the fresh factors only; any other reads all variables and
        recomputes every factor touching a changed one.
        """
        self.refreshes += 1
        if self._fresh_flag[caller]:
            self.fresh_refreshes += 1
            self._refresh_fresh(values, need, caller)
            return
        # (a slot read for the first time needs no marking: no factor was computed on it)
        pose_present, pose_changed = self._masks(
            len(self._pose_keys), *self._read_pose_slots(values, range(len(self._pose_keys))))
        line_present, line_changed = self._masks(
            len(self._line_keys), *self._read_line_slots(values, range(len(self._line_keys))))
        f_pose, f_line = self._f_pose.view, self._f_line.view
        level = np.frombuffer(self._level, dtype=np.int8)  # a view: released on return
        active = self._f_active.view
        active[caller] = True
        level[pose_changed[f_pose] | line_changed[f_line]] = _STALE
        todo_mask = (level < need) & active & pose_present[f_pose] & line_present[f_line]
        todo = np.flatnonzero(todo_mask)
        if len(todo) == 0:
            return
        if len(todo) == len(level):  # everything (e.g. a new linearisation point): slice, no gather
            todo = slice(None)
        self._compute(todo, need)
        del level
        if need == _JACOBIANS and self._fresh:
            self._drop_computed_fresh()

    def _refresh_fresh(self, values: gtsam.Values, need: int, caller: int) -> None:
        """Read the variables of the fresh factors only and compute those factors.

        Plain Python bookkeeping: an incremental update brings a few dozen fresh factors, and at
        that size each numpy call costs more than the work it does.
        """
        self._f_active.view[caller] = True
        level, flag = self._level, self._fresh_flag
        f_pose, f_line = self._f_pose_list, self._f_line_list
        fresh = [index for index in self._fresh if flag[index]]
        poses_present, poses_changed = self._read_pose_slots(values, {f_pose[i] for i in fresh})
        lines_present, lines_changed = self._read_line_slots(values, {f_line[i] for i in fresh})
        if poses_changed or lines_changed:  # read before at other values: those factors go stale
            stale = np.isin(self._f_pose.view, poses_changed) | np.isin(self._f_line.view,
                                                                         lines_changed)
            np.frombuffer(level, dtype=np.int8)[stale] = _STALE
        todo = [i for i in fresh
                if level[i] < need and f_pose[i] in poses_present and f_line[i] in lines_present]
        if todo:
            self._compute(np.array(todo, dtype=np.int64), need)
        if need == _JACOBIANS:
            self._drop_computed_fresh()

    @staticmethod
    def _masks(n: int, present: set[int], changed: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Boolean masks over ``n`` slots of the slot sets a ``_read_*_slots`` returns."""
        present_mask = np.zeros(n, dtype=bool)
        present_mask[list(present)] = True
        changed_mask = np.zeros(n, dtype=bool)
        changed_mask[changed] = True
        return present_mask, changed_mask

    def _read_pose_slots(self, values: gtsam.Values, slots) -> tuple[set[int], list[int]]:
        """Read the pose ``slots`` from ``values`` into the cache (objects and columns).

        Returns the slots present in ``values`` and those read before whose value changed.
        """
        present, changed, read, matrices = set(), [], [], []
        pose_obj, pose_keys = self._pose_obj, self._pose_keys
        verified, session = self._pose_verified, self._verifying(values)
        for slot in slots:
            try:
                world_T_camera = values.atPose3(pose_keys[slot])
            except RuntimeError:  # absent from these values, or not a Pose3 there
                continue
            present.add(slot)
            verified[slot] = session
            cached = pose_obj[slot]
            if cached is not None:
                if world_T_camera.equals(cached, 0.0):
                    continue  # the slot's column holds exactly this pose
                changed.append(slot)
            pose_obj[slot] = world_T_camera
            read.append(slot)
            matrices.append(world_T_camera.matrix())
        columns = self._pose_columns.view
        if len(read) > _FEW_SLOTS:
            matrices = np.array(matrices)
            columns[:9, read] = matrices[:, :3, :3].reshape(-1, 9).T
            columns[9:, read] = matrices[:, :3, 3].T
        else:  # one numpy call per slot costs less than building the arrays
            for slot, matrix in zip(read, matrices):
                columns[:9, slot] = matrix[:3, :3].ravel()
                columns[9:, slot] = matrix[:3, 3]
        return present, changed

    def _read_line_slots(self, values: gtsam.Values, slots) -> tuple[set[int], list[int]]:
        """Read the line ``slots`` (U and W) into the cache, one by one; see _read_pose_slots."""
        present, changed, read, matrices, cos_sin = set(), [], [], [], []
        u_obj, w_obj, line_keys = self._u_obj, self._w_obj, self._line_keys
        verified, session = self._line_verified, self._verifying(values)
        for slot in slots:
            u_key, w_key = line_keys[slot]
            try:
                U = values.atRot3(u_key)
                W = values.atRot2(w_key)
            except RuntimeError:
                continue
            present.add(slot)
            verified[slot] = session
            cached_u = u_obj[slot]
            if cached_u is not None:
                if U.equals(cached_u, 0.0) and W.equals(w_obj[slot], 0.0):
                    continue
                changed.append(slot)
            u_obj[slot] = U
            w_obj[slot] = W
            read.append(slot)
            matrices.append(U.matrix())
            cos_sin.append((W.c(), W.s()))
        columns = self._line_columns.view
        if len(read) > _FEW_SLOTS:
            columns[:9, read] = np.array(matrices).reshape(-1, 9).T
            columns[9:, read] = np.array(cos_sin).T
        else:
            for slot, matrix, cs in zip(read, matrices, cos_sin):
                columns[:9, slot] = matrix.ravel()
                columns[9:, slot] = cs
        return present, changed

    def _drop_computed_fresh(self) -> None:
        """Unflag the fresh factors now computed with Jacobians."""
        level, flag = self._level, self._fresh_flag
        keep = []
        for index in self._fresh:
            if level[index] == _JACOBIANS:
                flag[index] = 0
            elif flag[index]:
                keep.append(index)
        self._fresh = keep

    def _compute(self, todo, need: int) -> None:
        """Recompute the factors ``todo`` (indices or a slice) from the cached variables."""
        f_pose, f_line = self._f_pose.view, self._f_line.view
        level = np.frombuffer(self._level, dtype=np.int8)
        with_jacobians = need == _JACOBIANS
        # np.take keeps the gathered columns C-contiguous (fancy indexing would not)
        poses = np.take(self._pose_columns.view, f_pose[todo], axis=1)
        if self._anchored:  # the camera relative to the line's anchor: (R, t − a)
            poses[9:12] -= np.take(self._line_anchor.view, f_line[todo], axis=1)
        e, e_D_pose, e_D_U, e_D_W, degenerate = _errors(
            poses,
            np.take(self._line_columns.view, f_line[todo], axis=1),
            np.ascontiguousarray(self._f_constants.view[:, todo]),
            with_jacobians, self.degenerate_residual_px, self.degeneracy_tol)
        self.degenerate_evaluations += int(np.count_nonzero(degenerate))
        if with_jacobians:
            self.jacobian_rows += len(e)
        else:
            self.error_rows += len(e)
        self._e.view[todo] = e
        if with_jacobians:
            self._J_pose.view[todo] = e_D_pose
            self._J_u.view[todo] = e_D_U
            self._J_w.view[todo] = e_D_W
            jacobians = self._jacobians  # outdated now
            if isinstance(todo, slice):
                jacobians[:] = [None] * len(jacobians)
            else:
                for index in todo.tolist():
                    jacobians[index] = None
        level[todo] = need


#: The batch used by :func:`line_reprojection_factor` when none is given.
_DEFAULT_BATCH: LineReprojectionBatch | None = None


def line_reprojection_factor(
    pose_key: int,
    u_key: int,
    w_key: int,
    calibration: gtsam.Cal3_S2,
    start_px: Sequence[float],
    end_px: Sequence[float],
    noise_model: gtsam.noiseModel.Base,
    batch: LineReprojectionBatch | None = None,
    anchor_world: Sequence[float] | None = None,
) -> gtsam.CustomFactor:
    """Make a factor on (T_world_camera, U, W) whose error is two signed pixel distances.

    Parameters
    ----------
    pose_key, u_key, w_key
        Keys of the ``gtsam.Pose3`` T_world_camera and of the line's ``gtsam.Rot3`` U and
        ``gtsam.Rot2`` W (see :mod:`linebackend.factors.keys`).
    calibration
        ``gtsam.Cal3_S2`` with zero skew (``ValueError`` otherwise).
    start_px, end_px
        The detected segment's endpoints in pixels.
    noise_model
        A 2-D noise model (e.g. ``Isotropic.Sigma(2, σ)``, or ``Robust`` around one).
    batch
        The :class:`LineReprojectionBatch` whose cache the factor shares; by default a
        module-wide batch. Make one batch per graph for long-running programs.
    anchor_world
        The world point the line's values are anchored at (module docstring: the values hold
        the moment about it, ``m_a = m_w − a × d_w``); one anchor per line within a batch
        (``ValueError`` otherwise). Default: the world origin.

    Returns
    -------
    gtsam.CustomFactor
        Error ``[e_start, e_end]`` in pixels (unwhitened), Jacobians 2×6, 2×3, 2×1, computed only
        when GTSAM asks for them.
    """
    global _DEFAULT_BATCH
    if batch is None:
        if _DEFAULT_BATCH is None:
            _DEFAULT_BATCH = LineReprojectionBatch()
        batch = _DEFAULT_BATCH
    return batch.factor(pose_key, u_key, w_key, calibration, start_px, end_px, noise_model,
                        anchor_world)
