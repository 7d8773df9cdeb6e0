"""One factor-graph builder for every mode: iSAM2 (incremental), batch and odometry-only.

Conventions
-----------
- Poses are ``gtsam.Pose3`` **T_world_camera** at :func:`~linebackend.factors.keys.pose_key`;
  GTSAM perturbs on the right, ``T·Exp(ξ)``, ξ = [ω, v] (rotation first, rad then m).
- A line landmark ``j`` is a ``gtsam.Rot3`` U at ``line_u_key(j)`` and a ``gtsam.Rot2`` W at
  ``line_w_key(j)``: the orthonormal representation (Bartoli & Sturm 2005) of the Plücker line
  (d, m = p × d), ``U = [m/|m|, d/|d|, m×d/|m×d|]``, ``(cos W, sin W) ∝ (|m|, |d|)``; back,
  ``m = cos W·u1``, ``d = sin W·u2``. Tangent [θ (3), φ (1)], update ``U·Exp(θ)``, ``W·R(φ)``.
- Pixels: origin at the centre of the top-left pixel.

The graph
---------
:class:`GraphBuilder` consumes the frames of a segment log one at a time and returns, per frame,
a :class:`GraphIncrement`: the new factors and the initial values of the new variables. iSAM2
feeds each increment to ``ISAM2.update``; batch mode concatenates them into one graph. The
factors are:

- a prior on the first pose (the gauge), σ = :attr:`GraphConfig.gauge_sigma`;
- ``gtsam.BetweenFactorPose3`` from each frame's odometry (σ from the header's
  ``odometry_sigma``, else :attr:`GraphConfig.default_odometry_sigma`); a frame without
  odometry gets a weak prior on its pose guess instead, σ from the header's optional field
  ``pose_sigma`` (else :attr:`GraphConfig.default_pose_sigma`);
- a line reprojection factor (two signed endpoint distances, px) per inlier observation of an
  initialised landmark, with σ = the header's ``pixel_sigma`` and a robust kernel
  (:class:`RobustKernel`, default Huber with k = 2.45 whitened units: the 95 % quantile of
  the norm of a 2-D standard normal, so 95 % of correct observations are treated as Gaussian and
  a wrong association pulls with a bounded, constant force until the gate removes it);
- optionally a line prior at the triangulated value (:attr:`GraphConfig.line_prior_sigma`).

Landmarks are created by :func:`linebackend.triangulation.triangulate_line` when a track passes
its gates (the track's views at the current pose estimates); tracks that fail wait for more
views and are retried when they have grown by :attr:`GraphConfig.retry_growth`; optionally
(:attr:`GraphConfig.ended_track_attempt`) a track not observed for
:attr:`GraphConfig.track_end_frames` frames is tried at once with all its views; every track
that grew since its last attempt is tried once more at the end of the log
(:meth:`GraphBuilder.initialise_remaining`, at the converged poses in iSAM2 mode); these last
attempts use gates tightened by :attr:`GraphConfig.final_attempt_gate_scale`. Tracks that
never pass are reported by :meth:`GraphBuilder.uninitialised_tracks`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.factors.line_prior import line_prior_factor
from linebackend.factors.line_reprojection import LineReprojectionBatch
from linebackend.geometry import orthonormal_from_plucker, plucker_from_orthonormal
from linebackend.triangulation import (
    TriangulationConfig,
    TriangulationStatus,
    line_reprojection_errors,
    triangulate_line,
)
from linebackend.types import UNASSOCIATED_TRACK_ID, Frame, SegmentLogHeader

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
#: 1e-3 px.
MIN_PIXEL_SIGMA = 1e-3

#: χ² quantiles with 2 degrees of freedom, for the outlier gate.
CHI2_2DOF = {0.95: 5.991, 0.99: 9.210, 0.995: 10.597, 0.999: 13.816}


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


class ObservationState(enum.Enum):
    """State of one observation (segment) of a track."""

    PENDING = "pending"  # the track is not a landmark yet
    ACTIVE = "active"  # a reprojection factor is in the graph
    REJECTED = "rejected"  # rejected by the triangulation (may be readmitted)
    REMOVED = "removed"  # removed by the χ² gate (may be readmitted)
    DROPPED = "dropped"  # its landmark was dropped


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
class Track:
    """All observations of one track id, and its landmark state."""

    line_id: int
    frames: list[int] = field(default_factory=list)
    segments_px: list[np.ndarray] = field(default_factory=list)
    states: list[ObservationState] = field(default_factory=list)
    records: list[int] = field(default_factory=list)
    initialised: bool = False
    dropped: bool = False
    last_status: TriangulationStatus | None = None
    initialised_at_frame: int = -1
    last_attempt_views: int = 0
    ended_attempt_views: int = 0

    def active_count(self) -> int:
        """Count the observations with a factor in the graph."""
        return sum(1 for s in self.states if s is ObservationState.ACTIVE)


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


def line_from_orthonormal(U: gtsam.Rot3, W: gtsam.Rot2) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Plücker (d, m) with |d| = 1 of the orthonormal representation (U, W)."""
    d, m = plucker_from_orthonormal(U.matrix(), (W.c(), W.s()))
    s_abs = max(abs(W.s()), 1e-300)  # s = 0 is a line at infinity, excluded by the gates
    return d / s_abs, m / s_abs


# --------------------------------------------------------------------------- builder


def _sigmas(value: Iterable[float] | None, default: tuple[float, ...]) -> np.ndarray:
    array = np.asarray(default if value is None else tuple(value), dtype=float)
    if array.shape != (POSE_DOF,) or not np.all(array > 0):
        raise ValueError(f"pose sigmas must be {POSE_DOF} positive numbers, got {array}")
    return array


class GraphBuilder:
    """Turns frames into graph increments; owns the tracks and the factor records.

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
        self.pose_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
            _sigmas(header.pose_sigma, config.default_pose_sigma)
        )
        self.gauge_noise = gtsam.noiseModel.Isotropic.Sigma(POSE_DOF, config.gauge_sigma)
        # A σ = 0 log (exact segments) uses the looser `exact_triangulation` gates at the
        # nominal 1 px: the initial line error then comes from the pose estimate only.
        self._triangulation = dataclasses.replace(
            config.exact_triangulation if sigma == 0.0 else config.triangulation,
            pixel_sigma=self.gate_sigma,
        )
        self.records: list[FactorRecord] = []
        self.tracks: dict[int, Track] = {}
        self._last_seen: dict[int, list[Track]] = {}  # frame -> tracks observed there
        self.frames: list[int] = []
        self.stamps: dict[int, float] = {}
        #: Initial guesses of the poses, ``{frame: world_T_camera}`` (dead reckoning).
        self.initial_poses: dict[int, gtsam.Pose3] = {}
        #: Triangulated initial lines, ``{id: (d, m)}``.
        self.initial_lines: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.frames_without_motion_prior = 0
        self.unassociated_segments = 0
        self._readmit: list[tuple[int, int]] = []

    # -- helpers ---------------------------------------------------------------------------------

    def _add_record(self, record: FactorRecord) -> int:
        self.records.append(record)
        return len(self.records) - 1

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
        track.states[obs] = ObservationState.ACTIVE
        track.records[obs] = index
        return index

    # -- the main step ---------------------------------------------------------------------------

    def add_frame(self, frame: Frame, estimate: gtsam.Values | None = None) -> GraphIncrement:
        """Add one frame: its pose (value + motion factor), its observations, new landmarks.

        ``estimate`` holds the current estimate of the earlier poses (iSAM2); without it the
        builder's own initial guesses are used (batch, odometry-only).
        """
        records: list[int] = []
        values = gtsam.Values()
        f = int(frame.frame)
        key = pose_key(f)
        previous = self.frames[-1] if self.frames else None
        if previous is not None and frame.previous_T_current is not None:
            guess = self._pose(previous, estimate).compose(frame.previous_T_current)
            dead_reckoned = self.initial_poses[previous].compose(frame.previous_T_current)
            records.append(
                self._add_record(
                    FactorRecord(
                        FactorKind.ODOMETRY,
                        gtsam.BetweenFactorPose3(
                            pose_key(previous), key, frame.previous_T_current, self.odometry_noise
                        ),
                        frame=f,
                    )
                )
            )
        elif frame.world_T_camera is not None:
            guess = dead_reckoned = frame.world_T_camera
            if previous is not None:
                records.append(
                    self._add_record(
                        FactorRecord(
                            FactorKind.POSE_PRIOR,
                            gtsam.PriorFactorPose3(key, guess, self.pose_prior_noise),
                            frame=f,
                        )
                    )
                )
        elif previous is not None:
            # Neither odometry nor a guess: start from the previous pose, weakly tied to it.
            guess = self._pose(previous, estimate)
            dead_reckoned = self.initial_poses[previous]
            self.frames_without_motion_prior += 1
            records.append(
                self._add_record(
                    FactorRecord(
                        FactorKind.POSE_PRIOR,
                        gtsam.BetweenFactorPose3(
                            pose_key(previous), key, gtsam.Pose3(), self.pose_prior_noise
                        ),
                        frame=f,
                    )
                )
            )
        else:
            guess = dead_reckoned = gtsam.Pose3()
        if previous is None:
            records.append(
                self._add_record(
                    FactorRecord(
                        FactorKind.GAUGE,
                        gtsam.PriorFactorPose3(key, guess, self.gauge_noise),
                        frame=f,
                    )
                )
            )
        values.insert(key, guess)
        self.frames.append(f)
        self.stamps[f] = float(frame.stamp)
        self.initial_poses[f] = dead_reckoned

        # Observations.
        touched: list[Track] = []
        seen_here: set[int] = set()
        for track_id, segment in zip(frame.track_ids, frame.segments_px, strict=True):
            track_id = int(track_id)
            if track_id == UNASSOCIATED_TRACK_ID or track_id < 0:
                self.unassociated_segments += 1
                continue
            if track_id in seen_here:  # a second segment of the same track in one frame
                self.unassociated_segments += 1
                continue
            seen_here.add(track_id)
            track = self.tracks.get(track_id)
            if track is None:
                track = self.tracks[track_id] = Track(track_id)
            track.frames.append(f)
            track.segments_px.append(np.asarray(segment, dtype=float))
            track.records.append(-1)
            if track.dropped:
                track.states.append(ObservationState.DROPPED)
            elif track.initialised:
                track.states.append(ObservationState.PENDING)
                records.append(self._line_record(track, len(track.frames) - 1))
            else:
                track.states.append(ObservationState.PENDING)
                touched.append(track)

        # Readmitted observations (queued by the runner's gate).
        for line_id, obs in self._readmit:
            track = self.tracks[line_id]
            if track.initialised and not track.dropped:
                records.append(self._line_record(track, obs))
        self._readmit.clear()

        if self.config.ended_track_attempt:
            self._last_seen[f] = touched  # popped by _ended_tracks k frames later

        # New landmarks.
        new_landmarks = []
        for track in touched + self._ended_tracks():
            n = len(track.frames)
            # Retry when the track grew by 30 % since the last attempt (at least one view):
            # a track that never passes costs O(log n) attempts.
            if track.frames[-1] != f:  # ended (see _ended_tracks): the last attempt's gates
                track.ended_attempt_views = n
                records.extend(self._try_initialise(track, f, guess, estimate, values,
                                                    self._last_attempt_gates()))
            else:
                if n < self.config.triangulation.min_views or n < track.last_attempt_views + max(
                    1, math.ceil(self.config.retry_growth * track.last_attempt_views)
                ):
                    continue
                track.last_attempt_views = n
                records.extend(self._try_initialise(track, f, guess, estimate, values))
            if track.initialised:
                new_landmarks.append(track.line_id)
        return GraphIncrement(records=records, values=values, new_landmarks=new_landmarks)

    def _ended_tracks(self) -> list[Track]:
        """Return the tracks that ended now, to be tried once more.

        Ended: last observed exactly :attr:`GraphConfig.track_end_frames` frames ago, grown
        since the last attempt (and since an earlier end).
        """
        k = self.config.track_end_frames
        if not self.config.ended_track_attempt or len(self.frames) <= k:
            return []
        then = self.frames[-1 - k]
        ended = []
        for track in self._last_seen.pop(then, []):
            n = len(track.frames)
            if (track.frames[-1] == then and not track.initialised and not track.dropped
                    and n >= self.config.triangulation.min_views
                    and n > max(track.last_attempt_views, track.ended_attempt_views)):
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
        """Retry, with all their views, the tracks that grew since their last attempt.

        Called once at the end of the log (poses, T_world_camera, from ``estimate``, else the
        initial guesses): the growth rule of :meth:`add_frame` leaves a track that stopped
        being observed up to ``retry_growth`` short of its views. The uncertainty gates are
        scaled by :attr:`GraphConfig.final_attempt_gate_scale`; nothing is tried when
        :attr:`GraphConfig.final_attempt` is off. Returns the new landmarks' factors and values.
        """
        records: list[int] = []
        values = gtsam.Values()
        new_landmarks = []
        gates = self._last_attempt_gates()
        if self.config.final_attempt:
            for track in self.tracks.values():
                n = len(track.frames)
                if (
                    track.initialised
                    or track.dropped
                    or n < self.config.triangulation.min_views
                    or n <= track.last_attempt_views
                ):
                    continue
                track.last_attempt_views = n
                records.extend(self._try_initialise(track, -1, None, estimate, values, gates))
                if track.initialised:
                    new_landmarks.append(track.line_id)
        return GraphIncrement(records=records, values=values, new_landmarks=new_landmarks)

    def _try_initialise(
        self,
        track: Track,
        current_frame: int,
        current_pose: gtsam.Pose3 | None,
        estimate: gtsam.Values | None,
        values: gtsam.Values,
        gates: TriangulationConfig | None = None,
    ) -> list[int]:
        n = len(track.frames)
        views = np.arange(n)
        if n > self.config.max_triangulation_views:
            views = np.unique(
                np.linspace(0, n - 1, self.config.max_triangulation_views).round().astype(int)
            )
        poses = [
            current_pose
            if track.frames[i] == current_frame
            else self._pose(track.frames[i], estimate)
            for i in views
        ]
        rotations = np.array([p.rotation().matrix() for p in poses])
        centres = np.array([np.asarray(p.translation()) for p in poses])
        segments = np.array([track.segments_px[i] for i in views])
        result = triangulate_line(
            self.K, rotations, centres, segments, self._triangulation if gates is None else gates
        )
        track.last_status = result.status
        if not result.ok:
            return []
        track.initialised = True
        track.initialised_at_frame = current_frame
        U, W = orthonormal_from_line(result.direction, result.moment)
        values.insert(line_u_key(track.line_id), U)
        values.insert(line_w_key(track.line_id), W)
        self.initial_lines[track.line_id] = (result.direction, result.moment)
        rejected = set(int(views[i]) for i in np.flatnonzero(~result.inliers))
        records = []
        for obs in range(n):
            if obs in rejected:
                track.states[obs] = ObservationState.REJECTED
            else:
                records.append(self._line_record(track, obs))
        if self.config.line_prior_sigma is not None:
            noise = gtsam.noiseModel.Isotropic.Sigma(LINE_DOF, self.config.line_prior_sigma)
            records.append(
                self._add_record(
                    FactorRecord(
                        FactorKind.LINE_PRIOR,
                        line_prior_factor(
                            line_u_key(track.line_id), line_w_key(track.line_id), U, W, noise
                        ),
                        line_id=track.line_id,
                    )
                )
            )
        return records

    # -- gating support --------------------------------------------------------------------------

    def whitened_chi2(self, pairs: list[tuple[int, int]], estimate: gtsam.Values) -> np.ndarray:
        """``|e|²/σ²`` (σ = the gate σ) of observations ``(line_id, obs)`` at ``estimate``."""
        return self.squared_errors_px(pairs, estimate) / self.gate_sigma**2

    def squared_errors_px(self, pairs: list[tuple[int, int]], estimate: gtsam.Values) -> np.ndarray:
        """``|e|²`` in px² (both endpoints) of observations ``(line_id, obs)`` at ``estimate``."""
        if not pairs:
            return np.zeros(0)
        n = len(pairs)
        R = np.empty((n, 3, 3))
        t = np.empty((n, 3))
        U = np.empty((n, 3, 3))
        w = np.empty((n, 2))
        segments = np.empty((n, 4))
        pose_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        line_cache: dict[int, tuple[np.ndarray, tuple[float, float]]] = {}
        for k, (line_id, obs) in enumerate(pairs):
            track = self.tracks[line_id]
            f = track.frames[obs]
            pose = pose_cache.get(f)
            if pose is None:
                matrix = estimate.atPose3(pose_key(f)).matrix()
                pose = pose_cache[f] = (matrix[:3, :3], matrix[:3, 3])
            line = line_cache.get(line_id)
            if line is None:
                W = estimate.atRot2(line_w_key(line_id))
                line = line_cache[line_id] = (
                    estimate.atRot3(line_u_key(line_id)).matrix(),
                    (W.c(), W.s()),
                )
            R[k], t[k] = pose
            U[k], w[k] = line
            segments[k] = track.segments_px[obs]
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

    def queue_readmission(self, line_id: int, obs: int) -> None:
        """Add observation ``obs`` of ``line_id`` back as a factor in the next increment."""
        self._readmit.append((line_id, obs))

    def deactivate(self, record_index: int) -> None:
        """Mark a factor record inactive (removed from the graph)."""
        record = self.records[record_index]
        record.active = False
        if record.batch_index >= 0:
            self.batch.deactivate(record.batch_index)

    def drop_landmark(self, line_id: int) -> list[int]:
        """Drop a landmark: deactivate its factors; returns the records that were active."""
        track = self.tracks[line_id]
        removed = []
        for index, record in enumerate(self.records):
            if record.line_id == line_id and record.active:
                self.deactivate(index)
                removed.append(index)
        track.states = [ObservationState.DROPPED] * len(track.states)
        track.dropped = True
        track.initialised = False
        return removed

    # -- reporting -------------------------------------------------------------------------------

    def active_records(self) -> list[int]:
        """Return the indices of all active factor records, in creation order."""
        return [i for i, r in enumerate(self.records) if r.active]

    def landmarks(self) -> list[int]:
        """Ids of the initialised, not dropped landmarks."""
        return [j for j, t in self.tracks.items() if t.initialised and not t.dropped]

    def uninitialised_tracks(self) -> dict[int, str]:
        """``{id: reason}`` of tracks seen in ≥ min_views frames that never became landmarks."""
        need = self.config.triangulation.min_views
        out = {}
        for j, track in self.tracks.items():
            if not track.initialised and not track.dropped and len(track.frames) >= need:
                status = track.last_status
                out[j] = "unknown" if status is None else status.value
        return out

    def observed_track_ids(self) -> list[int]:
        """Ids of the tracks seen in at least ``min_views`` frames."""
        need = self.config.triangulation.min_views
        return sorted(j for j, t in self.tracks.items() if len(t.frames) >= need)
