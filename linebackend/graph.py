"""One factor-graph builder for every mode: iSAM2 (incremental), batch and odometry-only.

Conventions
-----------
- Poses are ``gtsam.Pose3`` **T_world_camera** at :func:`~linebackend.factors.keys.pose_key`;
  GTSAM perturbs on the right, ``T·Exp(ξ)``, ξ = [ω, v] (rotation first, rad then m).
- A line landmark ``j`` is a ``gtsam.Rot3`` U at ``line_u_key(j)`` and a ``gtsam.Rot2`` W at
  ``line_w_key(j)``: the orthonormal representation (Bartoli & Sturm 2005) of the Plücker line
  (d, m = p × d), ``U = [m/|m|, d/|d|, m×d/|m×d|]``, ``(cos W, sin W) ∝ (|m|, |d|)``; back,
  ``m = cos W·u1``, ``d = sin W·u2``. Tangent [θ (3), φ (1)], update ``U·Exp(θ)``, ``W·R(φ)``.
  The values hold the line *anchored* at a world point ``a`` (:meth:`GraphBuilder.anchor_of`,
  :attr:`GraphConfig.anchor_lines`): the moment about it, ``m_a = m − a × d``; the anchor is
  the centre of the inlier view nearest to the line at its first promotion
  (:func:`nearest_anchor`), fixed for the run. Read and write line values through
  :meth:`GraphBuilder.line_from_values` and :meth:`GraphBuilder.line_values` (world (d, m)).
- Pixels: origin at the centre of the top-left pixel.

The graph
---------
:class:`GraphBuilder` consumes the frames of a segment log one at a time and returns, per frame,
a :class:`GraphIncrement`: the new factors and the initial values of the new variables. iSAM2
feeds each increment to ``ISAM2.update``; batch mode concatenates them into one graph. The
factors are:

- a prior on the first pose (the gauge), σ = :attr:`GraphConfig.gauge_sigma`;
- ``gtsam.BetweenFactorPose3`` from each frame's odometry (σ from the header's
  ``odometry_sigma``, else :attr:`GraphConfig.default_odometry_sigma`);
- a frame with a pose guess but no odometry: by the header's ``pose_guess``. Guesses from a
  front end are dead reckoning (``dead_reckoning``, the default): accurate relative to their
  neighbours, drifting in absolute terms, so consecutive guesses give a relative constraint
  (``BetweenFactorPose3`` of guess⁻¹·guess, σ from ``pose_step_sigma``, else
  :attr:`GraphConfig.default_pose_step_sigma`) and each guess is kept only as a weak anchor
  (σ = ``pose_sigma`` × :attr:`GraphConfig.pose_anchor_scale`). Independent absolute guesses
  (``independent``, GPS-like) get a prior each, σ = ``pose_sigma`` (else
  :attr:`GraphConfig.default_pose_sigma`);
- a line reprojection factor (two signed endpoint distances, px) per inlier observation of a
  landmark, with σ = the header's ``pixel_sigma`` and a robust kernel
  (:class:`RobustKernel`, default Huber with k = 2.45 whitened units: the 95 % quantile of
  the norm of a 2-D standard normal, so 95 % of correct observations are treated as Gaussian and
  a wrong association pulls with a bounded, constant force until the gate removes it);
- optionally a weak prior on each landmark's U and W at its initial value
  (:attr:`GraphConfig.line_regulariser_sigma`, C++ ``PriorFactorRot3``/``PriorFactorRot2``);
- optionally a line prior at the triangulated value (:attr:`GraphConfig.line_prior_sigma`).

Tracks
------
The track life cycle (pending → landmark → pending again) belongs to
:class:`linebackend.tracks.TrackBook`; the builder asks it to move tracks. A pending track is
tried (:func:`linebackend.triangulation.triangulate_line`) when its information has grown: at
``min_views`` frames, then — with the line of its last attempt as candidate — whenever the
uncertainty of *all* its views at that line passes the gates (checked each time it grew by
:attr:`GraphConfig.information_check_growth`; a revisit adds parallax), or without a candidate
when it grew by :attr:`GraphConfig.retry_growth`. The solve uses at most
:attr:`GraphConfig.max_triangulation_views` views (one per frame), the uncertainty and
degeneracy gates the information of all views. Of several segments with one id in a frame, the
one that fits the line is kept, the others are duplicates (readmitted when they fit better,
again when the line moves). Optionally (:attr:`GraphConfig.ended_track_attempt`) a track not
observed for :attr:`GraphConfig.track_end_frames` frames is tried at once; every track that
grew since its last attempt is tried once more at the end of the log
(:meth:`GraphBuilder.initialise_remaining`, gates tightened by
:attr:`GraphConfig.final_attempt_gate_scale`; the line must be settled: refined on all its
inlier views, within the gates and with a nearly quadratic cost there,
:meth:`GraphBuilder._settled_line`). After the final convergence every track that is
not a landmark gets a line-only estimate at the final poses when its views support one
(:meth:`GraphBuilder.line_only_estimates`, flagged weak above the gates), else keeps its reason.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from linebackend.errors import InputError, InputWarning
from linebackend.factors.keys import (
    POSE_SYMBOL,
    line_u_key,
    line_w_key,
    pose_key,
    value_indices,
)
from linebackend.factors.line_prior import line_prior_factor
from linebackend.factors.line_reprojection import LineReprojectionBatch, _GrowingArray
from linebackend.geometry import orthonormal_from_plucker, plucker_from_orthonormal
from linebackend.levenberg_marquardt import is_indeterminant
from linebackend.line_refinement import Loss, refine_lines_at_fixed_cameras, row_losses
from linebackend.tracks import (
    EXCLUDED_STATES,
    ObservationState,
    Track,
    TrackBook,
    TrackReason,
    TrackState,
)
from linebackend.triangulation import (
    MAX_LINEARISATION_ASYMMETRY,
    LineUncertainty,
    TriangulationConfig,
    TriangulationStatus,
    consensus_inliers,
    line_reprojection_errors,
    line_uncertainties,
    line_uncertainty,
    linearisation_asymmetry,
    precheck_many,
    refine_line,
    reprojection_errors_px,
    triangulate_line,
    uncertainty_status,
    worst_endpoint_distances,
)
from linebackend.types import UNASSOCIATED_TRACK_ID, Frame, SegmentLogHeader

__all__ = ["GraphBuilder", "GraphConfig", "GraphIncrement", "ObservationState", "Track",
           "TrackState", "TrackReason", "FactorKind", "FactorRecord", "RobustKernel"]

#: Tangent dimension of a Pose3 ([ω, v]).
POSE_DOF = 6
#: Tangent dimension of a line on the orthonormal manifold ([θ, φ]).
LINE_DOF = 4
#: Dimension of a line reprojection residual (two endpoint distances).
LINE_RESIDUAL_DIM = 2

#: Pixel σ of the gates when a log states σ = 0.
NOMINAL_PIXEL_SIGMA = 1.0
#: Smallest pixel σ of the line factors (a log with σ = 0 gets this). With exact segments and
#: noisy odometry the optimum departs from the truth by ∝ σ² (the odometry pulls against the
#: lines): measured on the room scene (30 frames), Sim(3)-ATE 1.3e-4 m at 0.05 px, 5e-8 m at
#: 1e-3 px. Too small a σ makes the online problem too stiff: at 1e-3 px the line factors
#: outweigh 1 cm odometry by ~10⁶, iSAM2's undamped Gauss–Newton steps then leap along the
#: directions the few views of a young map hardly fix (noise-free corridor, 40 frames, seed 3:
#: a 0.7 m pose error at frame 6, the final ATE 2.6 m; seeds 3 and 4 broke, estimable coverage
#: 90-93 %). Measured over the five regression seeds at 1e-2 px: corridor ATE 0.5-2.5 cm,
#: coverage 100 % in every seed; room ATE 0.13-11 mm (at 1e-3: 0.33-11 mm), angle medians
#: ≤ 7e-5°.
MIN_PIXEL_SIGMA = 1e-2

#: χ² quantiles with 2 degrees of freedom, for the outlier gate.
CHI2_2DOF = {0.95: 5.991, 0.99: 9.210, 0.995: 10.597, 0.999: 13.816}


#: Gauss–Newton iterations from each start of :meth:`GraphBuilder._best_basin` (a start 20° off
#: its valley's line needs more than the triangulation's few; the refinement stops early).
BASIN_REFINE_ITERATIONS = 20


class RobustKernel(enum.Enum):
    """Robust kernel of the line reprojection factors."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"


class FactorKind(enum.Enum):
    """What a factor record holds."""

    GAUGE = "gauge"
    ODOMETRY = "odometry"
    POSE_PRIOR = "pose_prior"
    LINE = "line"
    LINE_PRIOR = "line_prior"
    LINE_REGULARISER = "line_regulariser"
    POSE_STEP = "pose_step"


@dataclass(frozen=True)
class GraphConfig:
    """Noise models and gates of the graph (see the module docstring for the reasoning).

    Sigmas of poses are per axis in GTSAM's tangent order, rad ×3 then m ×3.
    """

    robust_kernel: RobustKernel = RobustKernel.HUBER
    robust_threshold: float = 2.45
    pixel_sigma: float | None = None
    gauge_sigma: float = 1e-6
    default_odometry_sigma: tuple[float, ...] = (0.01, 0.01, 0.01, 0.05, 0.05, 0.05)
    default_pose_sigma: tuple[float, ...] = (0.05, 0.05, 0.05, 0.2, 0.2, 0.2)
    line_prior_sigma: float | None = None
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    exact_triangulation: TriangulationConfig = field(
        default_factory=lambda: TriangulationConfig(
            max_direction_sigma_deg=10.0, max_position_sigma_ratio=0.3
        )
    )
    max_triangulation_views: int = 25
    retry_growth: float = 0.3
    #: At the end of the log (:meth:`GraphBuilder.initialise_remaining`) retry every track that
    #: grew since its last attempt, with all its views: the growth rule leaves a track that
    #: stopped being observed up to 30 % short (measured, σ = 1 px, 60 frames, 10 seeds:
    #: corridor coverage 10 % → 23 %, room 21 % → 25 %; see docs/backend.md).
    final_attempt: bool = True
    #: The uncertainty gates (direction σ, position σ ratio) of that last attempt, times the
    #: normal ones: a line admitted at the end gets no later views, so it keeps its initial
    #: uncertainty while an online line's shrinks. Measured: 1.0 made the median line angle of
    #: the room at σ = 2 px 33 % worse (the added lines sit at the 2° gate); 0.75 kept only a
    #: third of the room's gain.
    final_attempt_gate_scale: float = 0.85
    #: Opt-in: a track not observed for :attr:`track_end_frames` frames has (for now) ended: if
    #: it grew since its last attempt it is tried at once, with all its views and the gates of
    #: the last attempt, so that its line joins the online map when the camera passes it
    #: instead of at the end of the log (a failure is tried again there, at the converged
    #: poses). Measured (docs/backend.md, "An attempt when a track ends"): forward corridor,
    #: landmarks before ``finish()`` 30 → 73 of 77, final maps unchanged within the seeds'
    #: scatter; but the denser online map makes the iSAM2 updates 1.54–1.65× the point
    #: pipeline (off: 1.2–1.49×, target 1.5×) and takes ~10 % more time, hence off by default.
    ended_track_attempt: bool = False
    track_end_frames: int = 3
    #: Pose guesses without odometry are dead reckoning (header ``pose_guess``, default
    #: ``dead_reckoning``): consecutive guesses become a relative constraint with this σ per
    #: step when the header has no ``pose_step_sigma`` (rad ×3, m ×3; the default odometry σ).
    default_pose_step_sigma: tuple[float, ...] = (0.01, 0.01, 0.01, 0.05, 0.05, 0.05)
    #: ... and each guess is kept as a weak absolute anchor, σ = ``pose_sigma`` × this factor.
    pose_anchor_scale: float = 10.0
    #: σ (rad) of a weak prior on each landmark's U and W at its initial value (two C++
    #: factors), so that no landmark can make the linear system singular. Off by default:
    #: measured on the 80-frame room log (5 % wrong associations) σ = 1 made ``refine`` 1.9×
    #: slower and the ATE 2.0 cm instead of 1.65 cm; the recovery of the iSAM2 runner handles
    #: indeterminant systems instead.
    line_regulariser_sigma: float | None = None
    #: Retry a pending track when its predicted uncertainty (all views, at its last candidate
    #: line) passes the gates; the prediction is made again when the track grew by this fraction.
    information_check_growth: float = 0.2
    #: ... and the prediction must pass the gates scaled by this factor: admitting a line the
    #: moment it reaches the gate admits it at its least certain (measured, noise-free
    #: corridor: margin 1 gave ATE 0.78 m, growth retries alone 2.6 mm).
    information_retry_margin: float = 0.7
    #: A track whose last attempt failed as ``uncertain`` or ``degenerate`` (its candidate
    #: line is a fair solve) is retried on growth only when the predicted uncertainty of all
    #: its views at that candidate passes the gates scaled by this factor (slack for the new
    #: solve moving the line); blind retries, without the prediction, when it doubled since.
    #: Measured, warehouse 360 frames: 1294 → ≈ 830 attempts (84 % of them had been repeated
    #: failures of ``uncertain``/``degenerate`` tracks, 2.4–8 ms each). ``None`` (default):
    #: off, blind retries on growth — the rule cost accuracy: room 60 frames (5 % wrong
    #: associations) ATE 1.90 → 2.45 cm, room 15 frames noise-free 0.12 → 0.63 mm, larger
    #: extents of line-only lines in 9 of 20 regression cases (timing of initialisations).
    #: Tried again on the complete-map code (2026-12-21, full suite at 1.5): regressions in
    #: the noise-free corridor (ATE 1.1 → 3.1 cm, distance median 6.9 → 25 mm) and the room
    #: sweep (no reprojection RMSE: no landmark) — still off.
    growth_retry_slack: float | None = None
    #: Segments farther than this outside the image (px) are skipped and counted.
    max_outside_px: float = 50.0
    #: A pending track gets a line-only estimate in the map (flagged weak when over the gates)
    #: when its uncertainty is within this many times the initialisation gates; beyond, its
    #: views determine it too weakly to map (reason ``uncertain``), and an information over
    #: :attr:`TriangulationConfig.degenerate_factor` times the gates is ``degenerate``.
    line_only_gate_factor: float = 2.5
    #: ... and the median χ² of its observations' endpoint distances (at the gate σ) at most
    #: this (the median of χ² with 2 degrees of freedom is 1.39).
    line_only_max_median_chi2: float = 4.0
    #: Anchor each landmark's values at the centre of the camera nearest to it among its views
    #: (module docstring, :func:`nearest_anchor`): the rotation of U about the line moves the
    #: line by |m|·θ, free for a line through the origin of its frame (m = 0). Measured
    #: (warehouse, 1500 frames; a floor line through the world origin, |m| → 8 mm): without
    #: anchors the final LM crawled on that rotation, 0.03–0.4 rad per step; anchored, the
    #: ATE 3.9 → 1.7 cm, distance median 42 → 17 mm (docs/backend.md, "Anchored lines").
    #: Not for σ = 0 logs (factors at the σ floor): there the stiff final LM converged slower
    #: anchored (noise-free corridor, 4 of 5 seeds worse, one 4.3 m instead of 8 mm ATE).
    anchor_lines: bool = True
    #: After the first converged gate, a landmark is seated again on the best two-view
    #: hypothesis of all its observations at the converged poses when that hypothesis is
    #: supported by at least this many more frames than the landmark's active observations
    #: (:meth:`GraphBuilder.reseat_landmarks`; ``None``: off). Measured over the full
    #: regression suite (100 runs, 15 896 mapped lines; a first look with a 3 px consensus: a
    #: margin of 1 / 2 / 3 frames would move 148 / 27 / 10 lines, of them 63 / 24 / 10 more
    #: than 5° off the truth and 52 / 3 / 0 within 2°). With 2 and the gate's 5 px: 42 moved,
    #: "good" lines more than 5° off 34 → 30 (two of them 75° and 83° off, seated on wrong
    #: associations with their correct views removed by the gate), docs/backend.md.
    reseat_margin_frames: int | None = 2


@dataclass(eq=False)
class FactorRecord:
    """Book-keeping of one factor: what it is, where it is (graph index), whether active.

    ``graph_index`` is the slot of the factor in the iSAM2 instance (set by the runner) or in
    the batch graph; ``batch_index`` its index in the :class:`LineReprojectionBatch`.
    """

    kind: FactorKind
    factor: gtsam.NonlinearFactor
    frame: int = -1
    line_id: int = -1
    observation: int = -1
    batch_index: int = -1
    graph_index: int = -1
    active: bool = True


@dataclass(eq=False)
class GraphIncrement:
    """The factors and new values of one step (``records`` index :attr:`GraphBuilder.records`)."""

    records: list[int]
    values: gtsam.Values
    new_landmarks: list[int]

    def graph(self, builder: GraphBuilder) -> gtsam.NonlinearFactorGraph:
        """Return the new factors as a ``gtsam.NonlinearFactorGraph``, in ``records`` order."""
        graph = gtsam.NonlinearFactorGraph()
        for index in self.records:
            graph.add(builder.records[index].factor)
        return graph


# --------------------------------------------------------------------------- orthonormal


def orthonormal_from_line(d: np.ndarray, m: np.ndarray) -> tuple[gtsam.Rot3, gtsam.Rot2]:
    """(U, W) of the Plücker line (d, m = p × d); a line through the origin gets any u1 ⊥ d.

    :func:`linebackend.geometry.orthonormal_from_plucker` with the Klein residual of a
    triangulated line projected out (``u1`` from the part of ``m`` orthogonal to ``d``).
    """
    U, w = orthonormal_from_plucker(d, m, klein_tol=math.inf)
    return gtsam.Rot3(U), gtsam.Rot2.fromCosSin(float(w[0]), float(w[1]))


def nearest_anchor(centres_world: np.ndarray, d: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Return the anchor of a line's values: the camera centre (of ``(n, 3)``) nearest to it.

    Its distance to the line is |m_a|, the lever of U's rotation about the line: a camera that
    sees the line is off it (at least the triangulation's minimum depth), and the nearest one
    couples the line's direction least with its position. Measured against the centre of the
    first view (warehouse, 1500 frames: lines on an end wall first seen from 13–17 m crawled
    in the final LM, ``refine`` 113 s against 80 s with the nearest camera; docs/backend.md).
    """
    d = np.asarray(d, dtype=float)
    unit = d / np.linalg.norm(d)
    point = np.cross(d, np.asarray(m, dtype=float)) / float(d @ d)  # the line's point nearest 0
    distances = np.linalg.norm(np.cross(np.asarray(centres_world) - point, unit), axis=1)
    return np.array(centres_world[int(np.argmin(distances))], dtype=float)


def line_from_orthonormal(U: gtsam.Rot3, W: gtsam.Rot2) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Plücker (d, m) with |d| = 1 of the orthonormal representation (U, W)."""
    d, m = plucker_from_orthonormal(U.matrix(), (W.c(), W.s()))
    s_abs = max(abs(W.s()), 1e-300)  # s = 0 is a line at infinity, excluded by the gates
    return d / s_abs, m / s_abs


def pose_matrices(estimate, frames: Sequence[int]) -> np.ndarray:
    """``(n, 4, 4)`` matrices of the poses T_world_camera of ``frames`` in ``estimate``.

    ``estimate`` is a ``gtsam.Values`` or has ``pose_matrices(frames)`` (the replay's
    recording process, :class:`linebackend.replay_worker.EstimateArrays`).
    """
    arrays = getattr(estimate, "pose_matrices", None)
    if arrays is not None:
        return arrays(frames)
    if isinstance(estimate, gtsam.Values) and len(frames) > estimate.size() // 8 + 16:
        # Many of its poses (a full gate, the final LM's error): all rows in one C++ call
        # (``extractPose3``, ~0.3 µs per value of the Values) instead of ~2.4 µs per pose read
        # one by one (4000 poses 10.4 → 2.4 ms; the same doubles).
        matrices = _pose_matrices_from_rows(estimate, frames)
        if matrices is not None:
            return matrices
    return np.array([estimate.atPose3(pose_key(int(f))).matrix() for f in frames]).reshape(
        -1, 4, 4)


def _pose_matrices_from_rows(values: gtsam.Values, frames: Sequence[int]) -> np.ndarray | None:
    """:func:`pose_matrices` from ``extractPose3``; ``None`` if a frame has no pose there."""
    rows = gtsam.utilities.extractPose3(values)  # [r11 … r33, x, y, z] per pose, key order
    held = value_indices(values)[POSE_SYMBOL]  # the frames of those rows, ascending
    wanted = np.asarray(frames, dtype=np.int64).reshape(-1)
    at = np.searchsorted(held, wanted)
    if len(held) != len(rows) or np.any(at >= len(held)) or np.any(held[np.minimum(
            at, len(held) - 1)] != wanted):
        return None  # a missing pose: the one-by-one reading names it
    chosen = rows[at]
    matrices = np.zeros((len(wanted), 4, 4))
    matrices[:, :3, :3] = chosen[:, :9].reshape(-1, 3, 3)
    matrices[:, :3, 3] = chosen[:, 9:]
    matrices[:, 3, 3] = 1.0
    return matrices


def line_arrays(estimate, line_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``U`` ``(n, 3, 3)`` and ``W = (cos, sin)`` ``(n, 2)`` of landmarks in ``estimate``.

    ``estimate`` is a ``gtsam.Values`` or has ``line_arrays(line_ids)`` (as
    :func:`pose_matrices`).
    """
    arrays = getattr(estimate, "line_arrays", None)
    if arrays is not None:
        return arrays(line_ids)
    rotations = np.array([estimate.atRot3(line_u_key(int(j))).matrix() for j in line_ids])
    angles = [estimate.atRot2(line_w_key(int(j))) for j in line_ids]
    return rotations.reshape(-1, 3, 3), np.array([(W.c(), W.s()) for W in angles]).reshape(-1, 2)


# --------------------------------------------------------------------------- builder


def _sigmas(value: Iterable[float] | None, default: tuple[float, ...]) -> np.ndarray:
    array = np.asarray(default if value is None else tuple(value), dtype=float)
    if array.shape != (POSE_DOF,) or not np.all(array > 0):
        raise ValueError(f"pose sigmas must be {POSE_DOF} positive numbers, got {array}")
    return array


class PoseGuessModel(enum.Enum):
    """How a pose guess without odometry relates to its neighbours (header ``pose_guess``)."""

    DEAD_RECKONING = "dead_reckoning"  # accurate relative to the previous guess, drifts
    INDEPENDENT = "independent"  # each guess on its own (GPS-like), error not correlated


@dataclass(frozen=True)
class LineEstimate:
    """A line estimated with the poses held fixed (the map's view of a track).

    ``d`` unit direction, ``m = p × d``; ``observations`` the indices of the track's
    observations it uses; ``uncertainty`` its first-order uncertainty from their information.
    ``quality`` is ``"good"`` (passes the initialisation's uncertainty gates, and its linearised
    uncertainty holds: :meth:`GraphBuilder._quality`) or ``"weak"``.
    """

    line_id: int
    d: np.ndarray
    m: np.ndarray
    observations: tuple[int, ...]
    uncertainty: LineUncertainty
    quality: str
    #: :func:`~linebackend.triangulation.linearisation_asymmetry` of this line at these views
    #: and poses, when the quality test computed it (``None``: not computed)
    asymmetry: float | None = None


#: Quality flags of a map line.
GOOD, WEAK = "good", "weak"

_STATUS_REASON = {
    TriangulationStatus.TOO_FEW_VIEWS: TrackReason.TOO_FEW_VIEWS,
    TriangulationStatus.SMALL_ANGLE: TrackReason.DEGENERATE,
    TriangulationStatus.DEGENERATE: TrackReason.DEGENERATE,
    TriangulationStatus.UNCERTAIN: TrackReason.UNCERTAIN,
    TriangulationStatus.LARGE_ERROR: TrackReason.INCONSISTENT,
    TriangulationStatus.NEGATIVE_DEPTH: TrackReason.INCONSISTENT,
}


class GraphBuilder:
    """Turns frames into graph increments; owns the factor records, asks the track book to move.

    Parameters
    ----------
    header
        The segment log's header (camera, pixel σ, optional odometry and pose σ).
    config
        Noise models and gates.
    batch
        The shared evaluation cache of the line factors (one per graph / iSAM2 instance).
    """

    def __init__(
        self,
        header: SegmentLogHeader,
        config: GraphConfig = GraphConfig(),  # noqa: B008 - frozen dataclass
        batch: LineReprojectionBatch | None = None,
    ) -> None:
        self.header = header
        self.config = config
        self.batch = LineReprojectionBatch() if batch is None else batch
        self.calibration = header.camera.calibration()
        self.K = header.camera.K
        self._intrinsics = np.array(
            [header.camera.fx, header.camera.fy, header.camera.cx, header.camera.cy]
        )
        sigma = header.pixel_sigma if config.pixel_sigma is None else config.pixel_sigma
        # σ weighs the line factors; a log claiming σ = 0 (exact synthetic segments) gets
        # MIN_PIXEL_SIGMA, so that exact lines dominate the odometry. The gates (triangulation
        # uncertainty, χ²) use at least the nominal 1 px, so that numerical noise and the not yet
        # converged estimate of an exact log are not taken for outliers.
        sigma = float(sigma) if sigma is not None and sigma > 0 else 0.0
        self.pixel_sigma = max(sigma, MIN_PIXEL_SIGMA)
        self.gate_sigma = max(sigma, NOMINAL_PIXEL_SIGMA) if sigma == 0.0 else sigma
        base = gtsam.noiseModel.Isotropic.Sigma(LINE_RESIDUAL_DIM, self.pixel_sigma)
        # The kernel threshold is in units of the gate σ (pixels: k·gate σ), so that a σ = 0 log
        # weighted with the tiny MIN_PIXEL_SIGMA is still quadratic for residuals of a few
        # pixels (a kernel at k·1e-3 px would put every residual of the unconverged estimate in
        # the linear regime: slow, IRLS-like convergence).
        threshold = config.robust_threshold * self.gate_sigma / self.pixel_sigma
        if config.robust_kernel is RobustKernel.HUBER:
            self.line_noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(threshold), base
            )
        elif config.robust_kernel is RobustKernel.CAUCHY:
            self.line_noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(threshold), base
            )
        else:
            self.line_noise = base
        self.odometry_noise = gtsam.noiseModel.Diagonal.Sigmas(
            _sigmas(header.odometry_sigma, config.default_odometry_sigma)
        )
        pose_sigmas = _sigmas(header.pose_sigma, config.default_pose_sigma)
        self.pose_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas)
        self.pose_guess_model = PoseGuessModel(header.pose_guess_kind)
        step_sigma = header.pose_step_sigma
        self.pose_step_noise = gtsam.noiseModel.Diagonal.Sigmas(
            _sigmas(step_sigma, config.default_pose_step_sigma)
        )
        self.pose_anchor_noise = gtsam.noiseModel.Diagonal.Sigmas(
            pose_sigmas * config.pose_anchor_scale
        )
        self.gauge_noise = gtsam.noiseModel.Isotropic.Sigma(POSE_DOF, config.gauge_sigma)
        if config.line_regulariser_sigma is not None:
            self._regulariser_u = gtsam.noiseModel.Isotropic.Sigma(3, config.line_regulariser_sigma)
            self._regulariser_w = gtsam.noiseModel.Isotropic.Sigma(1, config.line_regulariser_sigma)
        # A σ = 0 log (exact segments) uses the looser `exact_triangulation` gates at the
        # nominal 1 px: the initial line error then comes from the pose estimate only.
        self._triangulation = dataclasses.replace(
            config.exact_triangulation if sigma == 0.0 else config.triangulation,
            pixel_sigma=self.gate_sigma,
        )
        margin = config.information_retry_margin
        self._retry_gates = dataclasses.replace(
            self._triangulation,
            max_direction_sigma_deg=margin * self._triangulation.max_direction_sigma_deg,
            max_position_sigma_ratio=margin * self._triangulation.max_position_sigma_ratio,
        )
        slack = config.growth_retry_slack if config.growth_retry_slack is not None else 1.0
        self._growth_gates = dataclasses.replace(
            self._triangulation,
            max_direction_sigma_deg=slack * self._triangulation.max_direction_sigma_deg,
            max_position_sigma_ratio=slack * self._triangulation.max_position_sigma_ratio,
        )
        self.records: list[FactorRecord] = []
        self.tracks = TrackBook()
        self._line_records: dict[int, list[int]] = {}  # line id -> its records (any state)
        self._frame_line_records: dict[int, list[int]] = {}  # frame -> its line records
        self._frame_tracks: dict[int, list[int]] = {}  # frame -> the track ids it observes
        # Per record (index of self.records): active, a line factor, its frame, line id and
        # segment — numpy columns, so that a gate over every factor needs no Python per factor.
        self._rec_active = _GrowingArray((), dtype=np.bool_)
        self._rec_is_line = _GrowingArray((), dtype=np.bool_)
        self._rec_frame = _GrowingArray((), dtype=np.int64)
        self._rec_line = _GrowingArray((), dtype=np.int64)
        self._rec_segment = _GrowingArray((4,))
        self._last_seen: dict[int, list[Track]] = {}  # frame -> pending tracks observed there
        self._ended_views: dict[int, int] = {}
        self.frames: list[int] = []
        self.stamps: dict[int, float] = {}
        #: Initial guesses of the poses, ``{frame: world_T_camera}`` (dead reckoning).
        self.initial_poses: dict[int, gtsam.Pose3] = {}
        self._guesses: dict[int, gtsam.Pose3] = {}  # the log's pose guesses
        #: Triangulated initial lines, ``{id: (d, m)}`` (the latest promotion).
        self.initial_lines: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        #: The anchor of each landmark's values, ``{id: a_world (3,)}`` (module docstring).
        self.anchors: dict[int, np.ndarray] = {}
        self.frames_without_motion_prior = 0
        self.unassociated_segments = 0
        self.segments_outside_image = 0
        self.duplicate_segments = 0
        #: Time (s) and count of the triangulation attempts, and of the information checks
        #: deciding on retries (:meth:`_ready`), for the per-stage timing of a run.
        self.triangulation_seconds = 0.0
        self.triangulation_attempts = 0
        self.retry_check_seconds = 0.0
        self._readmit: list[tuple[int, int]] = []
        # pose matrices by frame row (self._frame_row), valid for one estimate object (iSAM2
        # makes a new one per step); a row is read from the estimate the first time it is asked
        self._frame_row: dict[int, int] = {}
        self._pose_cache_owner: object = object()
        self._pose_rows = np.zeros((0, 4, 4))
        self._pose_filled = np.zeros(0, dtype=bool)
        # per track: (pose rows, segments (n, 4), observations covered), see _track_arrays
        self._track_cache: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}

    # -- helpers ---------------------------------------------------------------------------------

    def _add_record(self, record: FactorRecord) -> int:
        self.records.append(record)
        index = len(self.records) - 1
        # the columns of the vectorised gate (see line_records_chi2)
        line = record.kind is FactorKind.LINE
        self._rec_active.append(record.active)
        self._rec_is_line.append(line)
        self._rec_frame.append(record.frame)
        self._rec_line.append(record.line_id)
        self._rec_segment.append(
            self.tracks[record.line_id].segments_px[record.observation] if line else np.nan)
        if record.line_id >= 0:
            self._line_records.setdefault(record.line_id, []).append(index)
            if record.kind is FactorKind.LINE:
                self._frame_line_records.setdefault(record.frame, []).append(index)
        return index

    def _pose(self, frame: int, estimate: gtsam.Values | None) -> gtsam.Pose3:
        key = pose_key(frame)
        if estimate is not None and estimate.exists(key):
            return estimate.atPose3(key)
        return self.initial_poses[frame]

    def _line_record(self, track: Track, obs: int) -> int:
        segment = track.segments_px[obs]
        batch_index = len(self.batch)
        factor = self.batch.factor(
            pose_key(track.frames[obs]),
            line_u_key(track.line_id),
            line_w_key(track.line_id),
            self.calibration,
            segment[:2],
            segment[2:],
            self.line_noise,
            self.anchors.get(track.line_id),
        )
        index = self._add_record(
            FactorRecord(
                FactorKind.LINE,
                factor,
                frame=track.frames[obs],
                line_id=track.line_id,
                observation=obs,
                batch_index=batch_index,
            )
        )
        self.tracks.set_observation(track, obs, ObservationState.ACTIVE, index)
        return index

    def forget_pose_cache(self) -> None:
        """Drop the pose rows :meth:`views` keeps and the estimate they were read from."""
        self._pose_cache_owner = object()
        self._pose_filled = np.zeros(0, dtype=bool)

    def views(
        self, track: Track, observations, estimate: gtsam.Values | None,
        current: tuple[int, gtsam.Pose3] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rotations ``world_R_camera``, centres ``world_t_camera`` and segments of observations.

        Poses from ``estimate`` (else the initial guesses); ``current`` = (frame, pose) overrides
        one frame (the frame being added).
        """
        frame_row = self._frame_row
        if estimate is not self._pose_cache_owner or len(self._pose_filled) != len(frame_row):
            if estimate is not self._pose_cache_owner:
                self._pose_filled = np.zeros(len(frame_row), dtype=bool)
            else:  # frames were added since: keep the rows read so far
                self._pose_filled = np.concatenate(
                    [self._pose_filled, np.zeros(len(frame_row) - len(self._pose_filled), bool)])
            self._pose_cache_owner = estimate
            if len(self._pose_rows) < len(frame_row):
                grown = np.zeros((max(len(frame_row), 2 * len(self._pose_rows)), 4, 4))
                grown[: len(self._pose_rows)] = self._pose_rows
                self._pose_rows = grown
        track_rows, track_segments = self._track_arrays(track)
        index = np.asarray(observations if not isinstance(observations, range)
                           else np.arange(observations.start, observations.stop,
                                          observations.step), dtype=np.int64).reshape(-1)
        rows = track_rows[index]
        missing = rows[~self._pose_filled[rows]]
        if missing.size:
            missing_rows = np.unique(missing).tolist()
            frames = [self.frames[row] for row in missing_rows]
            if estimate is not None and all(estimate.exists(pose_key(f)) for f in frames):
                self._pose_rows[missing_rows] = pose_matrices(estimate, frames)
            else:
                for row, f in zip(missing_rows, frames, strict=True):
                    self._pose_rows[row] = self._pose(f, estimate).matrix()
            self._pose_filled[missing] = True
        matrices = self._pose_rows[rows]
        if current is not None and current[0] in frame_row:
            here = rows == frame_row[current[0]]
            if here.any():
                matrices[here] = current[1].matrix()
        segments = track_segments[index]
        return matrices[:, :3, :3], matrices[:, :3, 3], segments

    def _track_arrays(self, track: Track) -> tuple[np.ndarray, np.ndarray]:
        """Return a track's pose rows (into :attr:`frames`) and segments ``(n, 4)`` as arrays.

        Kept per track and extended as observations arrive (a track's observations are only
        ever appended), so :meth:`views` indexes arrays instead of looping per observation.
        """
        n = len(track)
        cached = self._track_cache.get(track.line_id)
        if cached is None or cached[2] < n:
            start = 0 if cached is None else cached[2]
            rows = np.fromiter((self._frame_row[f] for f in track.frames[start:n]),
                               dtype=np.int64, count=n - start)
            segments = np.array(track.segments_px[start:n], dtype=float).reshape(-1, 4)
            if cached is not None:
                rows = np.concatenate([cached[0], rows])
                segments = np.concatenate([cached[1], segments])
            cached = self._track_cache[track.line_id] = (rows, segments, n)
        return cached[0], cached[1]

    def _inside_image(self, segments: np.ndarray) -> np.ndarray:
        """Per row of ``(n, 4)`` segments: finite and within ``max_outside_px`` of the image.

        One pass over a frame's segments (one call per segment was 2 % of a 500-frame
        ``refine``).
        """
        margin = self.config.max_outside_px
        camera = self.header.camera
        x, y = segments[:, 0::2], segments[:, 1::2]
        with np.errstate(invalid="ignore"):  # NaN compares False: outside
            inside = ((x >= -margin) & (x <= camera.width - 1 + margin)
                      & (y >= -margin) & (y <= camera.height - 1 + margin))
        return np.all(inside, axis=1)

    # -- the main step ---------------------------------------------------------------------------

    def _motion_factors(
        self, frame: Frame, estimate: gtsam.Values | None
    ) -> tuple[list[int], gtsam.Pose3, gtsam.Pose3]:
        """Make the frame's motion factors; return them, its initial value and its guess."""
        records: list[int] = []
        f = int(frame.frame)
        key = pose_key(f)
        previous = self.frames[-1] if self.frames else None

        def add(kind: FactorKind, factor: gtsam.NonlinearFactor) -> None:
            records.append(self._add_record(FactorRecord(kind, factor, frame=f)))

        if previous is not None and frame.previous_T_current is not None:
            guess = self._pose(previous, estimate).compose(frame.previous_T_current)
            dead_reckoned = self.initial_poses[previous].compose(frame.previous_T_current)
            add(FactorKind.ODOMETRY, gtsam.BetweenFactorPose3(
                pose_key(previous), key, frame.previous_T_current, self.odometry_noise))
        elif frame.world_T_camera is not None:
            guess = dead_reckoned = frame.world_T_camera
            if previous is not None and self.pose_guess_model is PoseGuessModel.INDEPENDENT:
                add(FactorKind.POSE_PRIOR,
                    gtsam.PriorFactorPose3(key, guess, self.pose_prior_noise))
            elif previous is not None:
                previous_guess = self._guesses.get(previous)
                if previous_guess is None:  # the previous frame had odometry only
                    previous_guess = self.initial_poses[previous]
                previous_T_current = previous_guess.between(frame.world_T_camera)
                guess = self._pose(previous, estimate).compose(previous_T_current)
                add(FactorKind.POSE_STEP, gtsam.BetweenFactorPose3(
                    pose_key(previous), key, previous_T_current, self.pose_step_noise))
                add(FactorKind.POSE_PRIOR,
                    gtsam.PriorFactorPose3(key, frame.world_T_camera, self.pose_anchor_noise))
            self._guesses[f] = frame.world_T_camera
        elif previous is not None:
            # Neither odometry nor a guess: start from the previous pose, weakly tied to it.
            guess = self._pose(previous, estimate)
            dead_reckoned = self.initial_poses[previous]
            self.frames_without_motion_prior += 1
            add(FactorKind.POSE_PRIOR, gtsam.BetweenFactorPose3(
                pose_key(previous), key, gtsam.Pose3(), self.pose_prior_noise))
        else:
            guess = dead_reckoned = gtsam.Pose3()
        if previous is None and (frame.world_T_camera is not None
                                 and self.pose_guess_model is PoseGuessModel.INDEPENDENT):
            # independent guesses: no frame is exact, the priors fix the gauge
            add(FactorKind.POSE_PRIOR, gtsam.PriorFactorPose3(key, guess, self.pose_prior_noise))
        elif previous is None:
            add(FactorKind.GAUGE, gtsam.PriorFactorPose3(key, guess, self.gauge_noise))
        return records, guess, dead_reckoned

    def register_frame(self, frame: int, stamp: float, world_T_camera_guess: gtsam.Pose3) -> None:
        """Append ``frame`` to :attr:`frames` with its stamp and initial guess (T_world_camera).

        Part of :meth:`add_frame`; alone, for a mirror of another builder
        (:mod:`linebackend.replay_worker`), which adds no factors.
        """
        self._frame_row[frame] = len(self.frames)
        self.frames.append(frame)
        self.stamps[frame] = stamp
        self.initial_poses[frame] = world_T_camera_guess

    def estimate_frames(self, values: gtsam.Values, poses: int) -> list[int]:
        """Return the frames whose poses are in ``values``, in frame (= key) order.

        ``poses``: how many poses ``values`` holds (``extractPose3``); raises when not all of
        them are ours.
        """
        frames = value_indices(values)[POSE_SYMBOL].tolist()  # one keys() call, in key order
        frame_row = self._frame_row
        if len(frames) != poses or not all(f in frame_row for f in frames):
            raise InputError("the estimate holds poses of unknown frames")
        return frames

    def add_frame(self, frame: Frame, estimate: gtsam.Values | None = None) -> GraphIncrement:
        """Add one frame: its pose (value + motion factors), its observations, new landmarks.

        ``estimate`` holds the current estimate of the earlier poses (iSAM2); without it the
        builder's own initial guesses are used (batch, odometry-only).
        """
        values = gtsam.Values()
        f = int(frame.frame)
        if f in self._frame_row:
            raise InputError(f"frame {f} repeated (frames must come in strictly increasing order)")
        records, guess, dead_reckoned = self._motion_factors(frame, estimate)
        values.insert(pose_key(f), guess)
        self.register_frame(f, float(frame.stamp), dead_reckoned)

        # Observations, grouped by track id (a frame may hold several segments of one id).
        rows = getattr(frame, "rows", None)
        by_track: dict[int, list[int]] = {}
        segments = np.asarray(frame.segments_px, dtype=float).reshape(-1, 4)
        inside = self._inside_image(segments).tolist()
        for index, (track_id, segment) in enumerate(
            zip(np.asarray(frame.track_ids).tolist(), segments, strict=True)
        ):
            track_id = int(track_id)
            if track_id == UNASSOCIATED_TRACK_ID or track_id < 0:
                self.unassociated_segments += 1
                continue
            if not inside[index]:
                if not self.segments_outside_image:
                    warnings.warn(
                        f"frame {f}, row {index}: a segment lies more than "
                        f"{self.config.max_outside_px:g} px outside the image (or is not finite); "
                        "such segments are skipped and counted (stats segments_outside_image)",
                        InputWarning, stacklevel=2)
                self.segments_outside_image += 1
                continue
            row = index if rows is None else int(rows[index])
            _, obs = self.tracks.observe(track_id, f, row, segment)
            by_track.setdefault(track_id, []).append(obs)
        touched: list[Track] = []
        self._frame_tracks[f] = list(by_track)
        for track_id, observations in by_track.items():
            track = self.tracks[track_id]
            if len(observations) > 1:
                self.duplicate_segments += len(observations) - 1
            if track.state is TrackState.LANDMARK:
                records.extend(self._admit_new(track, observations, estimate, (f, guess)))
            else:
                touched.append(track)

        # Readmitted observations (queued by the runner's gate).
        records.extend(self.apply_readmissions())

        if self.config.ended_track_attempt:
            self._last_seen[f] = touched  # popped by _ended_tracks k frames later

        # New landmarks: the early gates of every ready track in one pass, then an attempt
        # for each that passes them.
        new_landmarks = []
        ready = self._ready_many([track for track in touched
                                  if track.state is TrackState.PENDING], estimate, (f, guess))
        for track in self._precheck(ready, f, (f, guess), estimate, self._triangulation):
            records.extend(self._try_initialise(track, f, (f, guess), estimate, values))
            if track.initialised:
                new_landmarks.append(track.line_id)
        for track in self._ended_tracks():
            self._ended_views[track.line_id] = len(track)
            records.extend(self._try_initialise(track, f, (f, guess), estimate, values,
                                                self._last_attempt_gates()))
            if track.initialised:
                new_landmarks.append(track.line_id)
        return GraphIncrement(records=records, values=values, new_landmarks=new_landmarks)

    def _admit_new(self, track: Track, observations: list[int], estimate, current) -> list[int]:
        """Factors for a landmark's new observations in one frame.

        Several segments of one id in a frame are all candidates: those that fit the line
        (worst endpoint distance within ``max_reprojection_px``; fragments of one detection all
        do) get a factor, the others are duplicates (readmitted when they fit later); when none
        fits, the best one gets a factor and the gate decides.
        """
        if len(observations) == 1:
            return [self._line_record(track, observations[0])]
        line = self._line_of(track.line_id, estimate)
        keep = observations[:1]
        if line is not None:
            R, t, segments = self.views(track, observations, estimate, current)  # noqa: N806
            errors = np.abs(reprojection_errors_px(self.K, R, t, segments, *line)).max(axis=1)
            fit = [k for k, e in zip(observations, errors, strict=True)
                   if e <= self._triangulation.max_reprojection_px]
            keep = fit or [observations[int(np.argmin(errors))]]
        for obs in observations:
            if obs not in keep:
                self.tracks.set_observation(track, obs, ObservationState.DUPLICATE)
        return [self._line_record(track, obs) for obs in keep]

    def _line_of(self, line_id: int, estimate: gtsam.Values | None):
        if estimate is not None and estimate.exists(line_u_key(line_id)):
            return self.line_from_values(line_id, estimate)
        return self.initial_lines.get(line_id)

    def anchor_of(self, line_id: int) -> np.ndarray:
        """Return the world point the line's values are anchored at (the origin if none)."""
        anchor = self.anchors.get(line_id)
        return np.zeros(3) if anchor is None else anchor

    def line_values(self, line_id: int, d: np.ndarray, m: np.ndarray) -> tuple[gtsam.Rot3,
                                                                              gtsam.Rot2]:
        """(U, W) to store for the world line (d, m = p × d): its moment about the anchor."""
        anchor = self.anchors.get(line_id)
        if anchor is None:  # (bit for bit the origin-anchored values)
            return orthonormal_from_line(d, m)
        d = np.asarray(d, dtype=float)
        return orthonormal_from_line(d, np.asarray(m, dtype=float) - np.cross(anchor, d))

    def line_from_values(self, line_id: int, values: gtsam.Values) -> tuple[np.ndarray,
                                                                           np.ndarray]:
        """Return the world line (|d| = 1, m = p × d) of a landmark's values in ``values``."""
        d, m = line_from_orthonormal(values.atRot3(line_u_key(line_id)),
                                     values.atRot2(line_w_key(line_id)))
        anchor = self.anchors.get(line_id)
        return (d, m) if anchor is None else (d, m + np.cross(anchor, d))

    def lines_from_values(self, line_ids: Sequence[int], values) -> tuple[np.ndarray,
                                                                          np.ndarray]:
        """:meth:`line_from_values` of many landmarks at once: ``d``, ``m`` as ``(n, 3)``.

        The same arithmetic row by row (the same numbers); ``values`` as :func:`line_arrays`.
        """
        ids = [int(j) for j in line_ids]
        if not ids:
            return np.zeros((0, 3)), np.zeros((0, 3))
        rotations, w = line_arrays(values, ids)
        s_abs = np.maximum(np.abs(w[:, 1]), 1e-300)[:, None]
        d = (w[:, 1:2] * rotations[:, :, 1]) / s_abs
        m = (w[:, 0:1] * rotations[:, :, 0]) / s_abs
        anchored = np.array([j in self.anchors for j in ids])
        if anchored.any():
            anchors = np.array([self.anchors[j] for j in np.asarray(ids)[anchored].tolist()])
            m[anchored] = m[anchored] + np.cross(anchors, d[anchored])
        return d, m

    def insert_line(self, values: gtsam.Values, line_id: int, d: np.ndarray,
                    m: np.ndarray) -> tuple[gtsam.Rot3, gtsam.Rot2]:
        """Insert the landmark's values for the world line (d, m); returns them."""
        U, W = self.line_values(line_id, d, m)  # noqa: N806
        values.insert(line_u_key(line_id), U)
        values.insert(line_w_key(line_id), W)
        return U, W

    def update_line(self, values: gtsam.Values, line_id: int, d: np.ndarray,
                    m: np.ndarray) -> None:
        """Set the landmark's values in ``values`` to the world line (d, m)."""
        U, W = self.line_values(line_id, d, m)  # noqa: N806
        values.update(line_u_key(line_id), U)
        values.update(line_w_key(line_id), W)

    def _ready(self, track: Track, estimate, current) -> bool:
        """Whether a pending track should be tried now: its information has grown enough.

        At ``min_views`` distinct frames; then when it grew by :attr:`GraphConfig.retry_growth`
        since the last attempt — with :attr:`GraphConfig.growth_retry_slack` set, for a track
        whose last attempt was *uncertain* or *degenerate* only if the prediction below passes
        the gates × that slack, or when it doubled; and, between those, when the uncertainty
        of *all* its views at its candidate line (the last attempt's) passes the gates scaled by
        :attr:`GraphConfig.information_retry_margin` — a revisit that adds parallax — checked
        (no solve) each time it grew by :attr:`GraphConfig.information_check_growth`.
        """
        return bool(self._ready_many([track], estimate, current))

    def _ready_many(self, tracks: list[Track], estimate, current) -> list[Track]:
        """Return the ``tracks`` that should be tried now (:meth:`_ready`), in order.

        The information checks of all of them at their candidate lines are one vectorised
        pass (the same arithmetic as one at a time up to the order of sums).
        """
        verdicts: list[bool | None] = []
        checks: list[tuple[int, Track, bool]] = []
        for track in tracks:
            verdict, grown = self._ready_without_check(track)
            if verdict is None:
                checks.append((len(verdicts), track, grown))
            verdicts.append(verdict)
        if checks:
            start = time.perf_counter()
            try:
                for (index, _, _), passes in zip(
                        checks, self._information_passes_many(checks, estimate, current),
                        strict=True):
                    verdicts[index] = passes
            finally:
                self.retry_check_seconds += time.perf_counter() - start
        return [track for track, verdict in zip(tracks, verdicts, strict=True) if verdict]

    def _ready_without_check(self, track: Track) -> tuple[bool | None, bool]:
        """:meth:`_ready` without its information check: (verdict or None = check, grown)."""
        n = len(track)
        if track.distinct_frames() < self._triangulation.min_views:
            return False, False
        last = track.last_attempt_views
        if last == 0:
            return True, False
        grown = n >= last + max(1, math.ceil(self.config.retry_growth * last))
        determined = self.config.growth_retry_slack is not None and (
            track.candidate is not None
            and track.reason in (TrackReason.UNCERTAIN, TrackReason.DEGENERATE))
        if grown and (not determined or n >= 2 * last):
            return True, grown
        if track.candidate is None:
            return False, grown
        step = max(2, math.ceil(self.config.information_check_growth * track.last_check_views))
        if n < track.last_check_views + step:
            return False, grown
        return None, grown

    def _information_passes_many(self, checks, estimate, current) -> list[bool]:
        """Whether each track's predicted uncertainty of all views at its candidate passes.

        ``checks`` are ``(index, track, grown)``; per track as :meth:`_ready` describes: the
        views that fit the candidate (within ``max_reprojection_px``), their uncertainty at it
        against the retry gates, or — when the track grew — the growth gates.
        """
        gates = self._triangulation
        rows = []
        for _, track, _ in checks:
            n = len(track)
            self.tracks.checked(track, n)
            R, t, segments = self.views(track, range(n), estimate, current)  # noqa: N806
            rows.append((R, t, segments, *track.candidate))
        counts = np.array([len(r[2]) for r in rows])
        group = np.repeat(np.arange(len(rows)), counts)
        d = np.array([r[3] for r in rows], dtype=float)
        m = np.array([r[4] for r in rows], dtype=float)
        fits = worst_endpoint_distances(
            self.K, np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]),
            np.concatenate([r[2] for r in rows]), d[group], m[group],
        ) <= gates.max_reprojection_px
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        out = [False] * len(rows)
        chosen, which = [], []
        for k, (R, t, segments, _, _) in enumerate(rows):  # noqa: N806
            keep = fits[starts[k]:starts[k] + counts[k]]
            if int(keep.sum()) >= gates.min_views:
                chosen.append((R[keep], t[keep], segments[keep]))
                which.append(k)
        if not chosen:
            return out
        uncertainties = line_uncertainties(
            self.K, [c[0] for c in chosen], [c[1] for c in chosen], [c[2] for c in chosen],
            d[which], m[which], gates.pixel_sigma)
        for k, u in zip(which, uncertainties, strict=True):
            grown = checks[k][2]
            out[k] = (uncertainty_status(u, self._retry_gates) is TriangulationStatus.OK
                      or (grown and uncertainty_status(u, self._growth_gates)
                          is TriangulationStatus.OK))
        return out

    def _ended_tracks(self) -> list[Track]:
        """Return the pending tracks that ended now (opt-in), to be tried once more.

        Ended: last observed exactly :attr:`GraphConfig.track_end_frames` frames ago, grown
        since the last attempt (and since an earlier end).
        """
        k = self.config.track_end_frames
        if not self.config.ended_track_attempt or len(self.frames) <= k:
            return []
        then = self.frames[-1 - k]
        ended = []
        for track in self._last_seen.pop(then, []):
            n = len(track)
            if (track.frames[-1] == then and track.state is TrackState.PENDING
                    and track.distinct_frames() >= self._triangulation.min_views
                    and n > max(track.last_attempt_views, self._ended_views.get(track.line_id, 0))):
                ended.append(track)
        return ended

    def _last_attempt_gates(self) -> TriangulationConfig:
        scale = self.config.final_attempt_gate_scale
        return dataclasses.replace(
            self._triangulation,
            max_direction_sigma_deg=scale * self._triangulation.max_direction_sigma_deg,
            max_position_sigma_ratio=scale * self._triangulation.max_position_sigma_ratio,
        )

    def initialise_remaining(self, estimate: gtsam.Values | None = None) -> GraphIncrement:
        """Retry, with all their views, the pending tracks that grew since their last attempt.

        Called once at the end of the log (poses, T_world_camera, from ``estimate``, else the
        initial guesses): the growth rules of :meth:`add_frame` leave a track that stopped
        being observed short of its views. The uncertainty gates are scaled by
        :attr:`GraphConfig.final_attempt_gate_scale`; nothing is tried when
        :attr:`GraphConfig.final_attempt` is off. Returns the new landmarks' factors and values.
        """
        records: list[int] = []
        values = gtsam.Values()
        new_landmarks = []
        gates = self._last_attempt_gates()
        if self.config.final_attempt:
            due = [track for track in self.tracks.values()
                   if track.state is TrackState.PENDING
                   and track.distinct_frames() >= self._triangulation.min_views
                   and len(track) > track.last_attempt_views]
            for track in self._precheck(due, -1, None, estimate, gates):
                records.extend(self._try_initialise(track, -1, None, estimate, values, gates,
                                                    settle=True))
                if track.initialised:
                    new_landmarks.append(track.line_id)
        return GraphIncrement(records=records, values=values, new_landmarks=new_landmarks)

    def _settled_line(self, track: Track, inliers: list[int], d, m, estimate, current,
                      gates: TriangulationConfig):
        """Return the line refined on *all* its inlier views if its gates and linearisation hold.

        For the last attempts (:meth:`initialise_remaining`): such a line gets no later views,
        only the final convergence, and the solve saw at most ``max_triangulation_views`` of its
        views. Refined on all of them (poses fixed), it must pass the uncertainty gates and have
        a cost close to the quadratic its covariance assumes
        (:func:`~linebackend.triangulation.linearisation_asymmetry` ≤
        :data:`~linebackend.triangulation.MAX_LINEARISATION_ASYMMETRY`), else ``None``.
        Measured, warehouse 360 frames: of the 4 lines the last attempts added, the two with
        asymmetry 0.47 and 3.4 at their refined line were 5.5° and 63° off their true line, and
        the second slid 1 rad in the final LM over 30 iterations (7.5 s of a 24 s refine); the
        other two (0.03, 0.015) were 0.4° and 0.3° off. Not for a log of exact segments (σ = 0,
        factors at :data:`MIN_PIXEL_SIGMA`, gates at the nominal 1 px): ±3 nominal σ is far
        outside what such a line's views allow, and the test rejected lines that held the
        trajectory (noise-free corridor, seed 1: ATE 0.96 → 31 cm).
        """
        R, t, segments = self.views(track, inliers, estimate, current)  # noqa: N806
        d, m = refine_line(self.K, R, t, segments, d, m, 10)
        u = line_uncertainty(self.K, R, t, segments, d, m, self._triangulation.pixel_sigma)
        quality, _ = self._quality(uncertainty_status(u, gates), R, t, segments, d, m)
        return (d, m) if quality == GOOD else None

    def _solve_views(self, track: Track, line=None) -> np.ndarray:
        """Observations for the solve: one per frame (the best fit of ``line``), subsampled."""
        by_frame: dict[int, list[int]] = {}
        for k, f in enumerate(track.frames):
            by_frame.setdefault(f, []).append(k)
        chosen = []
        for observations in by_frame.values():
            chosen.append(observations[0])
        chosen = np.array(chosen)
        if line is not None and len(chosen) < len(track):
            # several segments in some frames: take the one closest to the line there
            R, t, segments = self.views(track, range(len(track)), None)  # noqa: N806
            errors = np.abs(reprojection_errors_px(self.K, R, t, segments, *line)).max(axis=1)
            chosen = np.array([min(obs, key=lambda k: errors[k]) for obs in by_frame.values()])
        n = len(chosen)
        if n > self.config.max_triangulation_views:
            chosen = chosen[np.unique(
                np.linspace(0, n - 1, self.config.max_triangulation_views).round().astype(int))]
        return chosen

    def _assign_observations(
        self, track: Track, d: np.ndarray, m: np.ndarray, estimate, current
    ) -> tuple[list[int], list[int]]:
        """Split a track's observations at the line (d, m): (inliers, the rest).

        Inliers: worst endpoint distance within the gate's ``max_reprojection_px`` (several in
        one frame when they all fit: fragments of one detection).
        """
        n = len(track)
        R, t, segments = self.views(track, range(n), estimate, current)  # noqa: N806
        errors = np.abs(reprojection_errors_px(self.K, R, t, segments, d, m)).max(axis=1)
        fits = errors <= self._triangulation.max_reprojection_px
        return [k for k in range(n) if fits[k]], [k for k in range(n) if not fits[k]]

    def _triangulate(
        self, track: Track, estimate, current, gates: TriangulationConfig, precheck: bool = True,
    ):
        """Triangulate a track on all its views (solve subsampled, gates on all information).

        When the views are inconsistent (many wrong associations), once more on the views of
        the best two-view hypothesis (:func:`~linebackend.triangulation.consensus_inliers`).
        """
        n = len(track)
        solve = self._solve_views(track, track.candidate)
        R_all, t_all, s_all = self.views(track, range(n), estimate, current)  # noqa: N806
        result = triangulate_line(
            self.K, R_all[solve], t_all[solve], s_all[solve], gates,
            information_views=(R_all, t_all, s_all), precheck=precheck,
        )
        if result.status is TriangulationStatus.LARGE_ERROR:
            frames = np.asarray(track.frames)
            inliers = consensus_inliers(self.K, R_all, t_all, s_all, gates, frames)
            if inliers is not None:
                keep = np.flatnonzero(inliers)
                # one observation per frame for the solve, evenly subsampled
                _, first = np.unique(frames[keep], return_index=True)
                keep = keep[np.sort(first)]
                if len(keep) > self.config.max_triangulation_views:
                    keep = keep[np.unique(np.linspace(
                        0, len(keep) - 1, self.config.max_triangulation_views).round().astype(int))]
                again = triangulate_line(
                    self.K, R_all[keep], t_all[keep], s_all[keep], gates,
                    information_views=(R_all, t_all, s_all), precheck=precheck,
                )
                if again.ok or again.status is not TriangulationStatus.LARGE_ERROR:
                    result = again
        return result

    def _precheck(self, tracks: list[Track], current_frame: int, current, estimate,
                  gates: TriangulationConfig) -> list[Track]:
        """Return the ``tracks`` that pass the early gates of an attempt, in order.

        The early gates of :func:`~linebackend.triangulation.triangulate_line` (too few views,
        small plane angle, the uncertainty at the linear solution) for all of them in one
        vectorised pass (:func:`~linebackend.triangulation.precheck_many`, the views of
        :meth:`_triangulate`); a track that fails there has made its attempt (recorded as
        :meth:`_attempt` records a failure, counted in the attempts and their time). Most
        attempts end there (measured, full regression suite: 17.8 k of 19.9 k per-frame
        attempts), at about a fifth of the time of one at a time.
        """
        if not tracks:
            return []
        start = time.perf_counter()
        solve_views, information_views = [], []
        for track in tracks:
            solve = self._solve_views(track, track.candidate)
            R_all, t_all, s_all = self.views(track, range(len(track)), estimate, current)  # noqa: N806
            solve_views.append((R_all[solve], t_all[solve], s_all[solve]))
            information_views.append((R_all, t_all, s_all))
        early = precheck_many(self.K, solve_views, information_views, gates)
        passed = []
        for track, result in zip(tracks, early, strict=True):
            if result is None:
                passed.append(track)
                continue
            self.tracks.attempted(track, len(track))
            self.tracks.attempt_failed(track, current_frame, _STATUS_REASON[result.status],
                                       (result.direction, result.moment))
            self.triangulation_attempts += 1
        self.triangulation_seconds += time.perf_counter() - start
        return passed

    def _try_initialise(
        self,
        track: Track,
        current_frame: int,
        current: tuple[int, gtsam.Pose3] | None,
        estimate: gtsam.Values | None,
        values: gtsam.Values,
        gates: TriangulationConfig | None = None,
        settle: bool = False,
    ) -> list[int]:
        start = time.perf_counter()
        try:
            return self._attempt(track, current_frame, current, estimate, values, gates, settle)
        finally:
            self.triangulation_seconds += time.perf_counter() - start
            self.triangulation_attempts += 1

    def _attempt(self, track, current_frame, current, estimate, values, gates,
                 settle: bool = False) -> list[int]:
        """One initialisation attempt; ``settle``: the line must be :meth:`_settled_line`."""
        n = len(track)
        self.tracks.attempted(track, n)
        gates = self._triangulation if gates is None else gates
        result = self._triangulate(track, estimate, current, gates)
        if not result.ok:
            self.tracks.attempt_failed(track, current_frame, _STATUS_REASON[result.status],
                                       (result.direction, result.moment))
            return []
        inliers, rest = self._assign_observations(
            track, result.direction, result.moment, estimate, current)
        if len(inliers) < gates.min_views:
            self.tracks.attempt_failed(track, current_frame, TrackReason.INCONSISTENT,
                                       (result.direction, result.moment))
            return []
        line = (result.direction, result.moment)
        if settle and self.pixel_sigma == self.gate_sigma:
            line = self._settled_line(track, inliers, *line, estimate, current, gates)
            if line is None:
                self.tracks.attempt_failed(track, current_frame, TrackReason.UNCERTAIN,
                                           (result.direction, result.moment))
                return []
        self.tracks.promote(track, current_frame)
        if (self.config.anchor_lines and self.pixel_sigma == self.gate_sigma
                and track.line_id not in self.anchors):
            _, centres, _ = self.views(track, inliers, estimate, current)
            self.anchors[track.line_id] = nearest_anchor(centres, *line)
        U, W = self.insert_line(values, track.line_id, *line)  # noqa: N806
        self.initial_lines[track.line_id] = line
        records = [self._line_record(track, obs) for obs in inliers]
        frames_in = {track.frames[k] for k in inliers}
        for obs in rest:
            state = (ObservationState.DUPLICATE if track.frames[obs] in frames_in
                     else ObservationState.REJECTED)
            self.tracks.set_observation(track, obs, state)
        records.extend(self._line_priors(track.line_id, U, W))
        return records

    def _line_priors(self, line_id: int, U: gtsam.Rot3, W: gtsam.Rot2) -> list[int]:  # noqa: N803
        records = []
        u_key, w_key = line_u_key(line_id), line_w_key(line_id)
        if self.config.line_regulariser_sigma is not None:
            for factor in (gtsam.PriorFactorRot3(u_key, U, self._regulariser_u),
                           gtsam.PriorFactorRot2(w_key, W, self._regulariser_w)):
                records.append(self._add_record(
                    FactorRecord(FactorKind.LINE_REGULARISER, factor, line_id=line_id)))
        if self.config.line_prior_sigma is not None:
            noise = gtsam.noiseModel.Isotropic.Sigma(LINE_DOF, self.config.line_prior_sigma)
            records.append(self._add_record(FactorRecord(
                FactorKind.LINE_PRIOR, line_prior_factor(u_key, w_key, U, W, noise),
                line_id=line_id)))
        return records

    # -- the gate's requests ---------------------------------------------------------------------

    def whitened_chi2(self, pairs: list[tuple[int, int]], estimate: gtsam.Values) -> np.ndarray:
        """``|e|²/σ²`` (σ = the gate σ) of observations ``(line_id, obs)`` at ``estimate``."""
        return self.squared_errors_px(pairs, estimate) / self.gate_sigma**2

    def active_line_records(
        self, lines: Iterable[int] | None = None, frames: Iterable[int] | None = None,
        among: Iterable[int] | None = None,
    ) -> np.ndarray:
        """Return the record indices of the active line factors, in record order.

        Optionally only those on ``lines``/``frames``, or only those of the records ``among``.

        The same observations as :meth:`active_line_observations`, as an array (no Python per
        factor).
        """
        if among is not None:
            chosen = np.unique(np.fromiter(among, dtype=np.int64))
            return chosen[self._rec_active.view[chosen] & self._rec_is_line.view[chosen]]
        mask = self._rec_active.view & self._rec_is_line.view
        if lines is not None or frames is not None:
            near = np.zeros(len(mask), dtype=bool)
            if lines:
                near |= np.isin(self._rec_line.view, np.fromiter(lines, dtype=np.int64))
            if frames:
                near |= np.isin(self._rec_frame.view, np.fromiter(frames, dtype=np.int64))
            mask &= near
        return np.flatnonzero(mask)

    def record_line_ids(self, record_indices: np.ndarray) -> np.ndarray:
        """Line ids of records (vectorised)."""
        return self._rec_line.view[record_indices]

    def line_records_chi2(self, record_indices: np.ndarray, estimate: gtsam.Values) -> np.ndarray:
        """:meth:`whitened_chi2` of line factor records given by index (vectorised)."""
        if len(record_indices) == 0:
            return np.zeros(0)
        return self._squared_errors(self._rec_frame.view[record_indices],
                                    self._rec_line.view[record_indices],
                                    self._rec_segment.view[record_indices],
                                    estimate) / self.gate_sigma**2

    def line_factors_cost(self, values: gtsam.Values) -> float:
        """Return the summed error of the active line factors at ``values`` (one numpy pass).

        The same number as GTSAM's ``graph.error(values)`` over those factors (each factor's
        error is its noise model's loss of the whitened endpoint distances: ``½ r²``, Huber
        ``k (r − k/2)`` beyond k, Cauchy ``k²/2 log(1 + r²/k²)``; tested against GTSAM), without a
        Python callback per factor: on a 1500-frame log the final LM's error evaluations were
        30 % of its time (3.6 M callbacks).
        """
        records = self.active_line_records()
        if not len(records):
            return 0.0
        squared = self._squared_errors(self._rec_frame.view[records], self._rec_line.view[records],
                                       self._rec_segment.view[records], values)
        r = np.sqrt(squared) / self.pixel_sigma
        loss, _ = row_losses(r, Loss(self.config.robust_kernel.value), self._robust_k())
        return float(np.sum(loss))

    def _robust_k(self) -> float:
        """Return the robust threshold on a line factor's whitened norm (|e| / pixel σ)."""
        return self.config.robust_threshold * self.gate_sigma / self.pixel_sigma

    def landmarks_changed_since(self, before: np.ndarray, fraction: float) -> list[int] | None:
        """Return the landmarks whose active line records changed since ``before``, or ``None``.

        ``before``: :meth:`active_line_records` at some earlier moment (e.g. before a gate).
        ``None`` when more than ``fraction`` of those records changed (removed or added): the
        test of a local round (``IsamConfig.final_local_round_fraction``,
        ``BatchConfig.local_round_fraction``).
        """
        changed = np.setxor1d(before, self.active_line_records(), assume_unique=True)
        if len(changed) > fraction * max(len(before), 1):
            return None
        lines = set(self.landmarks())
        return sorted(j for j in set(self.record_line_ids(changed).tolist()) if j in lines)

    def landmarks_refined_at_poses(self, values: gtsam.Values,
                                   line_ids: Iterable[int]) -> gtsam.Values | None:
        """Return a copy of ``values`` with ``line_ids`` refined alone at its poses, or ``None``.

        :meth:`refine_landmarks_at_poses` written into a copy (every other value bit for bit);
        ``None`` when no landmark's cost went down.
        """
        refined = self.refine_landmarks_at_poses(values, line_ids)
        if not refined:
            return None
        out = gtsam.Values(values)
        for line_id, (U, W) in refined.items():  # noqa: N806
            out.update(line_u_key(line_id), U)
            out.update(line_w_key(line_id), W)
        return out

    def refine_landmarks_at_poses(self, values: gtsam.Values, line_ids: Iterable[int],
                                  iterations: int = 20) -> dict[int, tuple[gtsam.Rot3, gtsam.Rot2]]:
        """Refine landmarks on their active observations with the poses of ``values`` held.

        Each landmark alone (:func:`linebackend.line_refinement.refine_lines_at_fixed_cameras`,
        the loss of :meth:`line_factors_cost`, so the graph's cost never rises); landmarks with
        other factors on their values (priors, regularisers) are left out. Returns the new
        ``(U, W)`` of the landmarks whose cost went down (``values`` is not modified).
        """
        wanted = [int(j) for j in line_ids if values.exists(line_u_key(int(j)))]
        if not wanted:
            return {}
        with_others = set(self._rec_line.view[self._rec_active.view & ~self._rec_is_line.view
                                              & (self._rec_line.view >= 0)].tolist())
        wanted = [j for j in wanted if j not in with_others]
        records = self.active_line_records(lines=wanted) if wanted else np.zeros(0, np.int64)
        records = records[np.isin(self._rec_line.view[records], wanted)]
        if not len(records):
            return {}
        frames = self._rec_frame.view[records]
        line_ids_of_rows = self._rec_line.view[records]
        lines, line_index = np.unique(line_ids_of_rows, return_inverse=True)
        unique_frames, frame_index = np.unique(frames, return_inverse=True)
        poses = np.array([values.atPose3(pose_key(int(f))).matrix() for f in unique_frames])
        U0 = np.array([values.atRot3(line_u_key(int(j))).matrix() for j in lines])  # noqa: N806
        w0 = np.array([(W.c(), W.s()) for W in (values.atRot2(line_w_key(int(j)))
                                                 for j in lines)])
        anchors = np.array([self.anchor_of(int(j)) for j in lines]).reshape(-1, 3)
        result = refine_lines_at_fixed_cameras(
            poses[frame_index, :3, :3], poses[frame_index, :3, 3] - anchors[line_index],
            U0, w0, self._intrinsics, self._rec_segment.view[records], line_index,
            sigma_px=self.pixel_sigma, loss=Loss(self.config.robust_kernel.value),
            k=self._robust_k(), iterations=iterations)
        out = {}
        for i in np.flatnonzero(result.cost_after < result.cost_before):
            u_matrix = result.U[i]
            # re-orthonormalise (the products of exponentials drift by ~1e-16 per step)
            left, _, right = np.linalg.svd(u_matrix)
            out[int(lines[i])] = (gtsam.Rot3(left @ right),
                                  gtsam.Rot2.fromCosSin(*(result.w[i] / np.hypot(*result.w[i]))))
        return out

    def graph_error_function(self, extra: gtsam.NonlinearFactorGraph | None = None):
        """Return ``values -> graph.error(values)`` of the active factors (and ``extra``).

        The line factors by :meth:`line_factors_cost` (one numpy pass), the others by GTSAM.
        """
        others = self.other_factors_graph()
        if extra is not None:
            others.push_back(extra)
        return lambda values: float(others.error(values)) + self.line_factors_cost(values)

    def other_factors_graph(self) -> gtsam.NonlinearFactorGraph:
        """Return the active factors that are not line factors (odometry, priors, ...)."""
        graph = gtsam.NonlinearFactorGraph()
        for index in np.flatnonzero(self._rec_active.view & ~self._rec_is_line.view):
            graph.add(self.records[int(index)].factor)
        return graph

    def squared_errors_px(self, pairs: list[tuple[int, int]], estimate: gtsam.Values) -> np.ndarray:
        """``|e|²`` in px² (both endpoints) of observations ``(line_id, obs)`` at ``estimate``."""
        if not pairs:
            return np.zeros(0)
        n = len(pairs)
        tracks = self.tracks
        frames = np.fromiter((tracks[j].frames[o] for j, o in pairs), dtype=np.int64, count=n)
        segments = np.array([tracks[j].segments_px[o] for j, o in pairs], dtype=float)
        line_ids = np.fromiter((j for j, _ in pairs), dtype=np.int64, count=n)
        return self._squared_errors(frames, line_ids, segments, estimate)

    def _squared_errors(self, frames: np.ndarray, line_ids: np.ndarray, segments: np.ndarray,
                        estimate: gtsam.Values) -> np.ndarray:
        """Endpoint distances² (px²) of segments in frames on lines.

        gtsam is read once per distinct pose and line.
        """
        n = len(frames)
        unique_frames, frame_index = np.unique(frames, return_inverse=True)
        unique_lines, line_index = np.unique(line_ids, return_inverse=True)
        poses = pose_matrices(estimate, unique_frames.tolist())
        rotations, cos_sin = line_arrays(estimate, unique_lines.tolist())
        R = poses[frame_index, :3, :3]  # noqa: N806
        # the cameras relative to the lines' anchors (see line_reprojection's docstring)
        t = poses[frame_index, :3, 3]
        if self.anchors:
            anchors = np.array([self.anchor_of(int(j)) for j in unique_lines]).reshape(-1, 3)
            t = t - anchors[line_index]
        U = rotations[line_index]  # noqa: N806
        w = cos_sin[line_index]
        e, *_ = line_reprojection_errors(
            R,
            t,
            U,
            w,
            np.broadcast_to(self._intrinsics, (n, 4)),
            segments,
            with_jacobians=False,
        )
        return np.einsum("ni,ni->n", e, e)

    def add_pose_regulariser(self, frame: int, world_T_camera: gtsam.Pose3) -> int:
        """Add a weak prior (the pose-prior σ) on a pose; used to recover from a singular update."""
        return self._add_record(
            FactorRecord(
                FactorKind.POSE_PRIOR,
                gtsam.PriorFactorPose3(pose_key(frame), world_T_camera, self.pose_prior_noise),
                frame=frame,
            )
        )

    def active_line_observations(
        self, lines: Iterable[int] | None = None, frames: Iterable[int] | None = None,
    ) -> list[tuple[int, int, int]]:
        """``(line_id, obs, record)`` of every active line factor.

        With ``lines`` and/or ``frames``: only the factors on one of those lines or poses
        (each once, in record order) — a gate of what moved costs what moved, not the log.
        """
        if lines is None and frames is None:
            indices: Iterable[int] = range(len(self.records))
        else:
            chosen: set[int] = set()
            for j in lines or ():
                chosen.update(self._line_records.get(j, ()))
            for f in frames or ():
                chosen.update(self._frame_line_records.get(f, ()))
            indices = sorted(chosen)
        records = self.records
        return [
            (r.line_id, r.observation, i)
            for i in indices
            if (r := records[i]).active and r.kind is FactorKind.LINE
        ]

    def excluded_observations(
        self, lines: Iterable[int] | None = None, frames: Iterable[int] | None = None,
    ) -> list[tuple[int, int]]:
        """``(line_id, obs)`` of the landmarks' rejected, removed and duplicate observations.

        With ``lines`` and/or ``frames``: only those of these landmarks or seen in these frames.
        """
        landmarks = self.tracks.landmarks()
        if lines is None and frames is None:
            return [(j, obs) for j in landmarks for obs in sorted(self.tracks[j].excluded)]
        line_set = set(lines or ())
        frame_set = set(frames or ())
        near = line_set.union(*(self._frame_tracks.get(f, ()) for f in frame_set))
        pairs = []
        for j in landmarks:
            if j not in near:
                continue
            track = self.tracks[j]
            whole = j in line_set
            pairs.extend((j, obs) for obs in sorted(track.excluded)
                         if whole or track.frames[obs] in frame_set)
        return pairs

    def remove_observation(self, record_index: int) -> None:
        """Remove an active observation (the gate): its factor is deactivated (state REMOVED)."""
        record = self.records[record_index]
        self.deactivate(record_index)
        self.tracks.set_observation(self.tracks[record.line_id], record.observation,
                                    ObservationState.REMOVED)

    def queue_readmission(self, line_id: int, obs: int) -> None:
        """Add observation ``obs`` of ``line_id`` back as a factor in the next increment."""
        self._readmit.append((line_id, obs))

    def apply_readmissions(self) -> list[int]:
        """Turn the queued readmissions into active factor records; returns the new records."""
        records = []
        for line_id, obs in self._readmit:
            track = self.tracks[line_id]
            if track.state is TrackState.LANDMARK and track.states[obs] in EXCLUDED_STATES:
                records.append(self._line_record(track, obs))
        self._readmit.clear()
        return records

    def deactivate(self, record_index: int) -> None:
        """Mark a factor record inactive (removed from the graph)."""
        record = self.records[record_index]
        record.active = False
        self._rec_active.view[record_index] = False
        if record.batch_index >= 0:
            self.batch.deactivate(record.batch_index)

    def demote_landmark(self, line_id: int, frame: int, reason: TrackReason) -> list[int]:
        """Send a landmark back to pending; return its records that were active (to remove)."""
        removed = []
        for index in self._line_records.get(line_id, []):
            if self.records[index].active:
                self.deactivate(index)
                removed.append(index)
        self.tracks.demote(self.tracks[line_id], frame, reason)
        return removed

    def reseat_landmarks(self, estimate: gtsam.Values) -> dict[int, tuple[np.ndarray,
                                                                         np.ndarray]]:
        """Seat landmarks on their best-supported line at converged poses; the new lines.

        A landmark seated on wrong associations (its correct views then removed by the gate as
        outliers of the wrong line) keeps them: the gate judges views by the line they are
        supposed to check. Here, for each landmark with excluded observations in at least
        :attr:`GraphConfig.reseat_margin_frames` frames it has no active one in, the best
        two-view hypothesis over *all* its observations at ``estimate``
        (:func:`~linebackend.triangulation.consensus_inliers`) is refined on its inliers; when
        that line fits at least that many more frames than the active observations do (and
        is not degenerate: an uncertain line is kept, and the map flags it weak), the landmark
        takes it: the observations that fit it become active (queued readmissions, applied here),
        the others are removed like outliers. Returns ``{line_id: (d, m)}`` of the landmarks
        that moved (world lines); the caller sets their values in its estimate
        (:meth:`update_line`). The landmark keeps its anchor (its factors and values stay
        consistent) and its line priors, when configured (``line_prior_sigma``,
        ``line_regulariser_sigma``; off by default), their old mean.
        """
        margin = self.config.reseat_margin_frames
        if margin is None:
            return {}
        gates = self._triangulation
        moved: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for line_id in self.tracks.landmarks():
            track = self.tracks[line_id]
            if not track.excluded or not estimate.exists(line_u_key(line_id)):
                continue
            frames = np.asarray(track.frames, dtype=np.int64)
            states = track.states
            active_frames = {int(frames[k]) for k, s in enumerate(states)
                             if s is ObservationState.ACTIVE}
            if len({int(frames[k]) for k in track.excluded} - active_frames) < margin:
                continue
            n = len(track)
            R, t, segments = self.views(track, range(n), estimate)  # noqa: N806
            inliers = consensus_inliers(self.K, R, t, segments, gates, frames)
            if inliers is None or len(set(frames[inliers].tolist())) < len(active_frames) + margin:
                continue
            keep = np.flatnonzero(inliers)
            _, first = np.unique(frames[keep], return_index=True)  # one view per frame
            keep = keep[np.sort(first)]
            if len(keep) > self.config.max_triangulation_views:
                keep = keep[np.unique(np.linspace(
                    0, len(keep) - 1, self.config.max_triangulation_views).round().astype(int))]
            result = triangulate_line(self.K, R[keep], t[keep], segments[keep], gates,
                                      information_views=(R, t, segments), precheck=False)
            # an uncertain line is still the one its views support (the map flags it weak)
            if not (result.ok or result.status is TriangulationStatus.UNCERTAIN):
                continue
            d, m = result.direction, result.moment
            errors = np.abs(reprojection_errors_px(self.K, R, t, segments, d, m)).max(axis=1)
            fits = errors <= gates.max_reprojection_px
            if len(set(frames[fits].tolist())) < len(active_frames) + margin:
                continue
            for index in self._line_records.get(line_id, []):
                record = self.records[index]
                if (record.active and record.kind is FactorKind.LINE
                        and not fits[record.observation]):
                    self.remove_observation(index)
            for obs in np.flatnonzero(fits):
                if states[int(obs)] in EXCLUDED_STATES:
                    self.queue_readmission(line_id, int(obs))
            self.initial_lines[line_id] = (d, m)
            moved[line_id] = (d, m)
        if moved:
            self.apply_readmissions()
        return moved

    # -- the end: every track somewhere ----------------------------------------------------------

    def line_estimate(
        self, line_id: int, estimate: gtsam.Values, pose_values: gtsam.Values | None = None,
        check_linearisation: bool = True,
    ) -> LineEstimate | None:
        """Return a landmark's line at ``estimate``, its uncertainty (poses fixed) and quality.

        Poses from ``pose_values`` when given, else from ``estimate``. ``check_linearisation``
        (the map's quality, at a converged estimate): a line within the gates is good only if
        its linearised uncertainty holds (:meth:`_quality`); without it (the replay's frames,
        unconverged estimates) the gates alone decide, so that adding views never turns a
        good line weak.
        """
        track = self.tracks[line_id]
        line = self._line_of(line_id, estimate)
        if line is None:
            return None
        obs = track.observations_in(ObservationState.ACTIVE)
        if len(obs) < 2:
            return None
        R, t, segments = self.views(  # noqa: N806
            track, obs, estimate if pose_values is None else pose_values)
        u = line_uncertainty(self.K, R, t, segments, *line, self._triangulation.pixel_sigma)
        status = uncertainty_status(u, self._triangulation)
        return LineEstimate(line_id, line[0], line[1], tuple(obs), u,
                            *self._quality(status, R, t, segments, *line, check_linearisation))

    def _quality(self, status: TriangulationStatus, R, t, segments, d, m,  # noqa: N803
                 check_linearisation: bool = True) -> tuple[str, float | None]:
        """GOOD when within the gates and the linearised uncertainty holds, else WEAK.

        The uncertainty holds when the cost around the line is close to the quadratic it
        assumes (:func:`~linebackend.triangulation.linearisation_asymmetry` at most
        :data:`~linebackend.triangulation.MAX_LINEARISATION_ASYMMETRY`). Returns the flag and
        the asymmetry when it was computed (else ``None``).
        """
        if status is not TriangulationStatus.OK:
            return WEAK, None
        if not check_linearisation:
            return GOOD, None
        asymmetry = linearisation_asymmetry(self.K, R, t, segments, d, m)
        return (GOOD if asymmetry <= MAX_LINEARISATION_ASYMMETRY else WEAK), asymmetry

    def line_only_estimates(self, estimate: gtsam.Values) -> dict[int, LineEstimate]:
        """Every pending track a line at the poses of ``estimate``, if its views support one.

        No uncertainty gate (the result carries its uncertainty and a weak flag); tracks whose
        views are degenerate (motion along the line), too few, or inconsistent get no line and
        keep that reason (:meth:`TrackBook.reasons`).
        """
        factor = self.config.line_only_gate_factor
        gates = dataclasses.replace(
            self._triangulation,
            max_direction_sigma_deg=self._triangulation.max_direction_sigma_deg * factor,
            max_position_sigma_ratio=self._triangulation.max_position_sigma_ratio * factor,
            degenerate_factor=self._triangulation.degenerate_factor / factor,
        )
        out = {}
        for track in self.tracks.values():
            if track.state is not TrackState.PENDING:
                continue
            if track.distinct_frames() < self._triangulation.min_views:
                self.tracks.attempt_failed(track, -1, TrackReason.TOO_FEW_VIEWS, None)
                continue
            n = len(track)
            R_all, t_all, s_all = self.views(track, range(n), estimate)  # noqa: N806
            result = self._triangulate(track, estimate, None, gates, precheck=False)
            if not result.ok:
                self.tracks.attempt_failed(track, -1, _STATUS_REASON[result.status],
                                           (result.direction, result.moment))
                continue
            inliers, _ = self._assign_observations(track, result.direction, result.moment,
                                                   estimate, None)
            if len({track.frames[k] for k in inliers}) < self._triangulation.min_views:
                self.tracks.attempt_failed(track, -1, TrackReason.INCONSISTENT, None)
                continue
            R, t, segments = R_all[inliers], t_all[inliers], s_all[inliers]  # noqa: N806
            d, m = refine_line(self.K, R, t, segments, result.direction, result.moment,
                               max(self._triangulation.refine_iterations, 1))
            if len(inliers) < n:  # views left out: is there a line that explains more of them?
                d, m, inliers = self._best_basin(track, R_all, t_all, s_all, d, m, inliers,
                                                 estimate)
                R, t, segments = R_all[inliers], t_all[inliers], s_all[inliers]  # noqa: N806
            # The fit must be as good as the pixel σ says: a wrong line in a nearly degenerate
            # plane of views "fits" within max_reprojection_px while its linearised σ looks
            # small (measured, warehouse: 0.7° claimed, 82° off, 187 views).
            e = reprojection_errors_px(self.K, R, t, segments, d, m)
            if np.median(np.einsum("ni,ni->n", e, e)) > (
                    self.config.line_only_max_median_chi2 * self.gate_sigma**2):
                self.tracks.attempt_failed(track, -1, TrackReason.INCONSISTENT, None)
                continue
            result = dataclasses.replace(result, direction=d, moment=m)
            u = line_uncertainty(self.K, R, t, segments, d, m, self._triangulation.pixel_sigma)
            status = uncertainty_status(u, gates)
            if status is not TriangulationStatus.OK:
                self.tracks.attempt_failed(track, -1, _STATUS_REASON[status], None)
                continue
            status = uncertainty_status(u, self._triangulation)
            out[track.line_id] = LineEstimate(
                track.line_id, result.direction, result.moment, tuple(inliers), u,
                *self._quality(status, R, t, segments, d, m))
        return out

    def _best_basin(self, track: Track, R_all, t_all, s_all, d, m, inliers: list[int],  # noqa: N803
                    estimate) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Return the line of a track's views in the best of a few basins of their cost.

        A track seen from views nearly coplanar with its line (motion nearly along it) has a
        cost with several valleys within that plane; a line-only estimate that leaves views out
        may sit in the wrong one (measured, growing warehouse 500 frames, line 181: 40 of 44
        views, 21° off the truth with a claimed σ of 0.23°, where the line 3° off fits all 44
        with a third of the cost). Starts: the line turned by ±10° and ±20° about the normal
        of the plane through it and its cameras' centroid; each is refined on every view, then
        on the views it explains (:meth:`_assign_observations`). The winner explains the most
        distinct frames, ties broken by the lower cost on its inliers.
        """
        def score(line_inliers, dd, mm):
            frames = len({track.frames[k] for k in line_inliers})
            if not line_inliers:
                return (frames, 0.0)
            e = reprojection_errors_px(self.K, R_all[line_inliers], t_all[line_inliers],
                                       s_all[line_inliers], dd, mm)
            return (frames, -float(np.sum(e * e)))

        iterations = max(self._triangulation.refine_iterations, BASIN_REFINE_ITERATIONS)
        best = (score(inliers, d, m), d, m, inliers)
        unit = d / np.linalg.norm(d)
        p0 = np.cross(unit, m)
        centroid = t_all[inliers].mean(axis=0)
        closest = p0 + ((centroid - p0) @ unit) * unit
        normal = np.cross(unit, centroid - closest)
        if not np.linalg.norm(normal) > 1e-9:
            return d, m, inliers
        normal /= np.linalg.norm(normal)
        for degrees in (-20.0, -10.0, 10.0, 20.0):
            turned = gtsam.Rot3.AxisAngle(normal, math.radians(degrees)).matrix() @ unit
            dd, mm = refine_line(self.K, R_all, t_all, s_all, turned, np.cross(closest, turned),
                                 iterations)
            found, _ = self._assign_observations(track, dd, mm, estimate, None)
            if len({track.frames[k] for k in found}) < self._triangulation.min_views:
                continue
            dd, mm = refine_line(self.K, R_all[found], t_all[found], s_all[found], dd, mm,
                                 iterations)
            found, _ = self._assign_observations(track, dd, mm, estimate, None)
            candidate = (score(found, dd, mm), dd, mm, found)
            if candidate[0] > best[0]:
                best = candidate
        return best[1], best[2], best[3]

    def line_covariance_world(
        self, track: Track, observations: list[int], estimate: gtsam.Values,
        d: np.ndarray, m: np.ndarray,
    ) -> np.ndarray:
        """4×4 covariance of the line in the world tangent [θ, φ] of (U, W), poses fixed.

        The inverse of Σ JᵀJ/σ² over ``observations``, J the factor's 2×4 Jacobian w.r.t.
        (U·Exp(θ), W·R(φ)); ``inf`` entries when singular.
        """
        R, t, segments = self.views(track, observations, estimate)  # noqa: N806
        U, W = orthonormal_from_line(d, m)  # noqa: N806
        n = len(segments)
        _, _, e_D_U, e_D_W, _ = line_reprojection_errors(  # noqa: N806
            R, t, np.broadcast_to(U.matrix(), (n, 3, 3)),
            np.broadcast_to([W.c(), W.s()], (n, 2)),
            np.broadcast_to(self._intrinsics, (n, 4)), segments,
        )
        jac = np.concatenate([np.asarray(e_D_U).reshape(n, 2, 3),
                              np.asarray(e_D_W).reshape(n, 2, 1)], axis=2).reshape(-1, LINE_DOF)
        information = jac.T @ jac / self._triangulation.pixel_sigma**2
        try:
            covariance = np.linalg.inv(information)
        except np.linalg.LinAlgError:
            return np.full((LINE_DOF, LINE_DOF), np.inf)
        return 0.5 * (covariance + covariance.T)

    # -- reporting -------------------------------------------------------------------------------

    def active_records(self) -> list[int]:
        """Return the indices of all active factor records, in creation order."""
        return [i for i, r in enumerate(self.records) if r.active]

    def landmarks(self) -> list[int]:
        """Ids of the tracks that are landmarks now."""
        return self.tracks.landmarks()

    def uninitialised_tracks(self) -> dict[int, str]:
        """``{id: reason}`` of tracks seen in ≥ min_views frames that are not landmarks."""
        return self.tracks.reasons(self.config.triangulation.min_views)

    def observed_track_ids(self) -> list[int]:
        """Ids of the tracks seen in at least ``min_views`` frames."""
        need = self.config.triangulation.min_views
        return sorted(j for j, t in self.tracks.items() if t.distinct_frames() >= need)


def refine_moving_landmarks(builder: GraphBuilder, values: gtsam.Values,
                            delta: gtsam.VectorValues,
                            threshold: float | None) -> gtsam.Values | None:
    """Return ``values`` with the landmarks that stepped far refined alone at their poses.

    The landmarks whose step in ``delta`` exceeded ``threshold`` (rad, norm of (θ, φ)), by
    :meth:`GraphBuilder.refine_landmarks_at_poses`; ``None`` when none stepped that far or none
    improved (``threshold`` None: off). Every other value is copied bit for bit.
    """
    if threshold is None:
        return None
    moving = []
    for line_id in builder.landmarks():
        u_key, w_key = line_u_key(line_id), line_w_key(line_id)
        if delta.exists(u_key) and delta.exists(w_key):
            theta, phi = delta.at(u_key), delta.at(w_key)
            if float(theta.dot(theta) + phi.dot(phi)) > threshold * threshold:
                moving.append(line_id)
    return builder.landmarks_refined_at_poses(values, moving) if moving else None


def gauss_newton_pose_steps(
    builder: GraphBuilder, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
    cost: float, steps: int, error_of, bound_step, absolute_tol: float,
) -> tuple[gtsam.Values, int]:
    """Undamped Gauss–Newton steps, each followed by every landmark refined alone.

    For the end of a final Levenberg–Marquardt (the iSAM2 mode's and the batch's): LM's
    damping crawls along directions the data determine weakly — the scale of the map, fixed
    by the odometry alone — and its tolerances stop it there; an undamped step goes to the
    quadratic model's optimum along them at once, but overshoots on weakly constrained lines
    (measured, growing warehouse 2000 frames: alone, it raised the cost from 46 069 to
    51 350). So the step of ``graph`` linearised at ``values`` is taken for the poses and the
    lines (``bound_step(delta)`` shortens parts of it, e.g. each line's to LM's trust region),
    then every landmark is refined alone at the new poses
    (:meth:`GraphBuilder.refine_landmarks_at_poses`), and the step is kept when the cost
    (``error_of``, whose value at ``values`` is ``cost``) went down: there, 46 066.6, and ATE
    7.1 → 1.2 cm. At most ``steps`` steps, stopping after one that gains at most
    ``absolute_tol`` or that is not kept, or when the undamped system is singular. Returns the
    values (``values`` itself when no step was kept) and the number of steps kept.
    """
    taken = 0
    for _ in range(steps):
        with builder.batch.frozen(values):
            linear = graph.linearize(values)
        try:
            delta = linear.optimize()
        except RuntimeError as exc:
            if not is_indeterminant(exc):
                raise
            break
        candidate = values.retract(bound_step(delta))
        for line_id, (U, W) in builder.refine_landmarks_at_poses(  # noqa: N806
                candidate, builder.landmarks()).items():
            candidate.update(line_u_key(line_id), U)
            candidate.update(line_w_key(line_id), W)
        new_cost = float(error_of(candidate))
        if not new_cost < cost:
            break
        gain = cost - new_cost
        values, cost = candidate, new_cost
        taken += 1
        if gain <= absolute_tol:
            break
    return values, taken
