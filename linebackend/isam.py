"""The iSAM2 runner: frame-by-frame ``ISAM2.update`` with an outlier gate and recovery.

Conventions: poses ``gtsam.Pose3`` T_world_camera (right perturbation, ξ = [ω, v]); lines as
(U: Rot3, W: Rot2), see :mod:`linebackend.graph`.

Per frame (:meth:`IsamRunner.step`): the :class:`~linebackend.graph.GraphBuilder` makes the
frame's increment (pose, motion factors, reprojection factors, landmarks that passed the gates);
one ``ISAM2.update`` adds it together with the factor removals decided at the previous frame.
Then the **online gate** removes only *gross* errors, ``|e|²/σ² > online_outlier_chi2`` (16 ×
13.82: the estimate is not converged yet, and 10–22 % of correct observations exceed the strict
threshold there), on the frame's new observations and, every :attr:`IsamConfig.full_gate_every`
frames, on every observation whose variables moved since the last such gate (iSAM2 leaves the
others exactly as they were, so their χ² are unchanged), where excluded observations (removed,
rejected, duplicates) whose χ² is below ``readmit_chi2`` (9.21) come back — online only if they
also pass the online gate at iSAM2's linearisation point, where the factor is linearised, and
were not removed again after an earlier online readmission
(:meth:`IsamRunner._readmit_fitting`). The **strict gate** (``outlier_chi2`` = 13.82, the
99.9 % quantile with 2 degrees of freedom) runs in :meth:`IsamRunner.finish` on the converged
estimate. A landmark left with fewer than
``min_views`` active observations goes **back to pending** (its factors leave iSAM2 at once,
iSAM2 removes the unused variables) and is triangulated again when its track allows — never
dropped for good.

``IndeterminantLinearSystemException`` (a ``RuntimeError`` "Indeterminate linear system ...
near variable ... (Symbol: u12)") is prevented by the triangulation gates and, if it still
happens, caught: the named landmark goes back to pending
with a warning (for a pose: the landmarks new in this update; if that does not help, the pose
gets a weak prior at its current estimate, then its landmarks go back to pending), and a fresh
ISAM2 is rebuilt from all remaining active factors at the last estimate, so nothing else is
lost; repeated as often as needed.

At the end (:meth:`IsamRunner.finish`) the removals are applied and the estimate is converged
by Levenberg–Marquardt on the whole graph (Nielsen's λ schedule, stopping when a step gains
less than ``final_absolute_tol``), because iSAM2 only relinearises variables whose update
exceeds ``relinearize_threshold``; it runs outside the ISAM2, which is left as the frame steps
made it (:attr:`IsamRunner.estimate` is the result; no step after finish). After the first
convergence the tracks that grew since their last attempt are triangulated once more at the
converged poses (:meth:`~linebackend.graph.GraphBuilder.initialise_remaining`) and join the
next round of convergence and gating. A late round whose gate changed almost nothing refines
only the landmarks it changed (``final_local_round_fraction``), and the end is at most
``final_pose_steps`` undamped Gauss–Newton steps, each followed by every landmark refined alone
at the new poses (:func:`~linebackend.graph.gauss_newton_pose_steps`): LM's damping crawls
along the map's scale, which the odometry alone fixes.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import time
import warnings
from dataclasses import dataclass

import gtsam
import numpy as np

from linebackend.errors import LineBackendError
from linebackend.factors import keys as key_scheme
from linebackend.factors.keys import copy_value, line_u_key, line_w_key, pose_key, values_subset
from linebackend.graph import (
    CHI2_2DOF,
    GraphBuilder,
    GraphIncrement,
    gauss_newton_pose_steps,
    refine_moving_landmarks,
)
from linebackend.levenberg_marquardt import (
    LMParams,
    bound_block_steps,
    is_indeterminant,
    levenberg_marquardt,
)
from linebackend.tracks import TrackReason, TrackState
from linebackend.types import Frame

#: GTSAM's rule (``kBatchThreshold`` in ``ISAM2::recalculate``): when the top of the Bayes tree
#: an update removes holds at least this fraction of the variables, iSAM2 takes a batch step
#: (``recalculateBatch``): it re-orders everything and linearises *every* factor again, cached
#: linearisations ignored. ``ISAM2Result.batchReorderTriggered`` reports it.
BATCH_STEP_FRACTION = 0.65

#: The online gate (during the run, on a not yet converged estimate) removes only gross errors:
#: residuals this many times the final gate's χ² (16 × 13.8: |e| > 15 σ). On the not yet
#: converged estimate 10–22 % of *correct* observations exceed the final χ² at full-gate frames
#: (measured on a 360-frame warehouse loop); the strict gate runs on the converged estimate in
#: :meth:`IsamRunner.finish`.
ONLINE_GATE_FACTOR = 16.0


class BackendError(LineBackendError):
    """The backend could not go on (reported as a one-line error by the command line)."""

_SYMBOL = re.compile(r"Symbol:\s*([A-Za-z])(\d+)")


class BackendWarning(UserWarning):
    """A recovered problem of the backend (e.g. a landmark dropped after an exception)."""


class Factorization(enum.Enum):
    """Linear solver of iSAM2 (``gtsam.ISAM2Params.setFactorization``)."""

    CHOLESKY = "CHOLESKY"
    QR = "QR"


@dataclass(frozen=True)
class IsamConfig:
    """Parameters of the iSAM2 runner (values chosen by measurement, see docs/backend.md)."""

    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10
    outlier_chi2: float = CHI2_2DOF[0.999]
    #: ``None``: ``ONLINE_GATE_FACTOR × outlier_chi2``, except for a log weighted with the
    #: tiny σ floor (σ = 0: exact segments), where the gate σ (1 px) is already 1000× the
    #: factors' σ and the strict threshold applies online too (measured, noise-free corridor:
    #: 16× let wrong early landmarks stay and gave ATE 0.40 m, 1× 7.9 mm)
    online_outlier_chi2: float | None = None
    readmit_chi2: float = CHI2_2DOF[0.99]
    full_gate_every: int = 10
    #: Frames per ``ISAM2.update`` (1: one per frame, the online mode). With k > 1 the frames
    #: in between are staged: each is built at the estimate plus the staged frames' values
    #: (the pose guesses and the lines triangulated since), and one update adds them all,
    #: followed by the online gate on all their observations (the full gate when a multiple of
    #: ``full_gate_every`` frames was reached); ``relinearize_skip`` then counts frames, not
    #: updates (iSAM2 gets ``relinearize_skip // k``). For the batch mode's online pass
    #: (:attr:`linebackend.batch.BatchConfig.online_update_every`), whose result is the LM's
    #: starting point: the map between updates is not needed there.
    update_every: int = 1
    final_relinearizations: int = 30
    final_relative_tol: float = 1e-5
    #: LM stops when an accepted step lowers the cost (½ χ²) by less than this: the estimate
    #: is then within about √(2 × tol) of the optimum in the posterior's own (Mahalanobis)
    #: metric, far inside every line's and pose's uncertainty. (Measured, warehouse 360
    #: frames: the relative tolerance alone let LM crawl 30 iterations for a cost change of
    #: 0.3 %, the χ² of 18 in ~12 k residuals.)
    final_absolute_tol: float = 1.0
    #: ... but only once the step moves no pose by more than this (rad and m, the largest
    #: tangent component). Off (∞) since the pose steps at the end (``final_pose_steps``) take
    #: the trajectory where LM would still have moved it: measured, the full regression suite
    #: passed, every median within ±5 % but two that improved (room sweep distance 0.86 →
    #: 0.76 m, corridor at 15 % distance 23.1 → 21.4 mm; its endpoint error 51.5 → 53.0 mm),
    #: summed case time 377 → 340 s;
    #: growing warehouse 2000 frames final convergence 35.8 → 32.0 s, the same accuracy.
    #: (Before the pose steps, 1e-4: on room 60 frames, 5 % wrong associations, the absolute
    #: tolerance alone stopped LM while the trajectory still moved, ATE 1.90 cm instead of
    #: 1.72 cm at the optimum.)
    final_pose_step_tol: float = float("inf")
    #: The final LM stops after 3 accepted steps in a row that each lowered the cost by at
    #: most this fraction of it (:attr:`LMParams.stall_relative_tol`; ``None``: off; not on a
    #: log weighted with the tiny σ floor): a crawl of weakly determined lines (measured,
    #: docs/backend.md, "The batch's online pass in steps of k frames, and the final LM's
    #: crawl"); the gate rounds and the pose steps after it finish the convergence.
    final_stall_relative_tol: float | None = 1e-3
    #: λ schedule of the final LM (see :class:`LMParams`): Nielsen's does not alternate
    #: between rejected undamped and accepted damped steps (measured: half the solves).
    #: ``None``: GTSAM's ("fixed") for a log weighted with the tiny σ floor (σ = 0), where
    #: Nielsen's stopped in a worse optimum (measured, noise-free corridor 40 frames: ATE
    #: 0.44 m instead of 2.9 cm), else Nielsen's.
    final_lambda_schedule: str | None = None
    #: After a rejected step of the final LM, λ is at least this
    #: (:attr:`LMParams.rejection_lambda_floor`; ``None``: off; not on a log weighted with the
    #: tiny σ floor, whose final LM keeps GTSAM's schedule). Measured, growing warehouse
    #: (whole ``refine``, one session): 2000 frames the final LMs' solves 26 → 14, their time
    #: 18.6 → 12.3 s, ``finish`` 22.2 → 16.0 s, the final cost 46 318.5 → 46 315.0, ATE and
    #: coverage the same; 1000 frames solves 17 → 12 (docs/backend.md, "The final LM's
    #: rejected steps").
    final_rejection_lambda_floor: float | None = 1e-3
    #: Undamped Gauss–Newton polishing steps after each final LM (each a fresh ISAM2 over the
    #: whole graph). ``None``: 3 for a log weighted with the tiny σ floor (σ = 0: exact
    #: segments), where they converge quadratically to the exact optimum (the noise-free room
    #: test needs Sim(3) ATE < 1e-6 m: 1.2e-6 without them), else 0: on noisy logs they gain
    #: nothing after Nielsen's LM (measured, warehouse 360 frames: the first round's step left
    #: the cost unchanged, the later rounds' raised it 3× and were rejected; 0.3–0.8 s each),
    #: and without them :meth:`finish` rebuilds no ISAM2.
    final_gauss_newton_steps: int | None = None
    final_diagonal_damping: bool = True
    #: Undamped Gauss–Newton steps at the end of :meth:`IsamRunner.finish`, each followed by
    #: every landmark refined alone at the new poses (:meth:`IsamRunner._pose_steps`; 0: none).
    #: Not on a log weighted with the tiny σ floor (σ = 0), which has
    #: ``final_gauss_newton_steps``.
    final_pose_steps: int = 2
    #: Trust region per landmark in the final LM: a line's step is shortened to this norm of
    #: its tangent (θ, φ) in rad (``None``: off). One badly conditioned line's overlong step
    #: otherwise fails the model test of the whole step and raises the one λ of every
    #: variable (measured, growing warehouse 1000 frames: one line's 1.2 rad steps were
    #: rejected six times, λ 1e-5 → 7, and the well-modelled pose steps that followed crawled).
    final_max_line_step: float | None = 0.2
    #: After an accepted step of the final LM whose model fidelity is below
    #: ``LMParams.refine_below_fidelity``, the landmarks whose step exceeded this norm of their
    #: tangent (rad) are refined alone at the new poses (:func:`refine_moving_landmarks`;
    #: ``None``: off): a landmark in a valley of its own otherwise crawls along it one
    #: whole-graph iteration at a time (measured, growing warehouse 2000 frames: one landmark
    #: of 315 views, 0.15 → 0.02 rad per step, fidelity 0.05–0.45, 14 iterations of 1.4 s; with
    #: this the round took 6 iterations instead of 22). Not on a log weighted with the tiny σ
    #: floor (σ = 0), whose stiff final LM it slowed (measured, noise-free corridor: the
    #: median ATE over 5 seeds 1.1 → 2.4 cm).
    final_line_refine_step: float | None = 0.01
    #: Gate-and-readmit rounds of :meth:`finish` (each converges again; they stop as soon as a
    #: round changes nothing). Multi-pass tracks need several: what the online gate removed
    #: on the second pass before the loop closure comes back a part at a time as the lines
    #: and poses settle. Measured, warehouse 1500 frames (5 % wrong associations): 2 rounds
    #: left 1.67 % of the correct observations removed (of them 280 of 572 fitting with
    #: χ² < 9.21 at the final estimate), 5 rounds 0.78 %; estimable coverage 99.5 → 100 %,
    #: ATE 1.87 → 1.58 cm, line distance 1.80 → 1.36 cm; CPU 143 → 187 s.
    final_gate_rounds: int = 5
    #: A gate round after the second that changed at most this fraction of the active line
    #: observations (removed or readmitted) and added or moved no landmark is converged
    #: locally: the landmarks whose observations changed are refined alone at the converged
    #: poses (:meth:`GraphBuilder.refine_landmarks_at_poses`, the graph's cost never rises)
    #: instead of another whole-graph LM; the gate then runs again as after any round, and
    #: the poses follow in the pose steps at the end (``final_pose_steps``). ``None``: every
    #: round is a whole-graph LM. Not on a log weighted with the tiny σ floor (σ = 0), whose
    #: stiff final LM converges the poses too (see ``final_line_refine_step``). Measured,
    #: growing warehouse 2000 frames: the last three rounds changed 26, 3 and 2 of 56 k
    #: observations and took 12.6 of the final convergence's 30.8 s (docs/backend.md,
    #: "Local gate rounds").
    final_local_round_fraction: float | None = 1e-3
    outlier_gate: bool = True
    #: ``None``: QR for a log weighted with the tiny σ floor (σ = 0: Cholesky measured to
    #: report indeterminant systems on the stiff normal equations), else Cholesky (faster).
    factorization: Factorization | None = None


@dataclass(frozen=True)
class UpdateStats:
    """Timing and relinearisation of one frame's update.

    ``relinearized`` counts the variables whose linearisation point moved (relinearisation
    threshold); ``full_relinearisation`` says that every factor was linearised again: iSAM2's
    batch step (``batch_reorder``, see :data:`BATCH_STEP_FRACTION`) or a rebuild after a
    recovered exception. Only new factors and factors on moved variables are linearised otherwise.
    """

    frame: int
    update_seconds: float
    step_seconds: float
    new_factors: int
    removed_factors: int
    variables: int
    relinearized: int
    reeliminated: int
    batch_reorder: bool
    full_relinearisation: bool
    #: line reprojection factors GTSAM linearised during the update (Python callbacks)
    line_linearisations: int = 0


def isam2_params(config: IsamConfig, stiff: bool = False) -> gtsam.ISAM2Params:
    """``gtsam.ISAM2Params`` of a config (Gauss–Newton; Cholesky, or QR when ``stiff``)."""
    factorization = config.factorization
    if factorization is None:
        factorization = Factorization.QR if stiff else Factorization.CHOLESKY
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(config.relinearize_threshold)
    params.relinearizeSkip = max(1, config.relinearize_skip // max(1, config.update_every))
    params.setFactorization(factorization.value)
    params.findUnusedFactorSlots = False
    return params


def new_isam2(params: gtsam.ISAM2Params) -> tuple[gtsam.ISAM2, gtsam.Values]:
    """Make a ``gtsam.ISAM2`` and a Python reference to its linearisation point; keep both.

    Why the reference: a ``gtsam.CustomFactor`` evaluated inside iSAM2 receives iSAM2's
    internal linearisation point, and pybind11 *copies* a ``Values`` that has no Python object
    yet — every callback copied the whole estimate (measured: 0.12 ms per update grew to
    1.05 ms after 400 updates of 30 trivial CustomFactors; on the 150-frame room log most of
    the Python factor's cost inside ``ISAM2.update``). While a Python object refers to that
    ``Values`` (``getLinearizationPoint()`` returns a reference, and the ISAM2 keeps the same
    object for its lifetime), pybind11 hands the callbacks that object: no copy
    (``tests/test_backend.py`` checks that the callbacks see that very object).
    """
    isam = gtsam.ISAM2(params)
    return isam, isam.getLinearizationPoint()


class _EstimateReader:
    """Read access to an ISAM2's current estimate one variable at a time.

    ``ISAM2.calculateEstimate()`` makes every variable (measured: 26 ms per frame at 1440
    frames, growing with the log), and a copy of iSAM2's delta (``getDelta()``) costs about
    0.05 µs per variable (measured on a pose chain: 49, 236, 1905 µs at 1k, 4k, 16k poses;
    profiled, the copy was 4.4 % of a 1000-frame ``refine``). A frame step reads a few dozen
    variables: each by ``calculateEstimate<T>(key)`` (1.3, 1.6, 2.3 µs at 1k, 4k, 16k poses;
    the first read after an update back-substitutes the delta, as ``getDelta`` would), kept
    for the next read. The values are those of ``calculateEstimate()`` bit for bit (the same
    ``theta.retract(delta)`` per variable). The methods are those of ``gtsam.Values`` the
    builder and the gate use; a reader is valid until the next update.
    """

    __slots__ = ("_isam", "_cache", "_theta")

    def __init__(self, isam: gtsam.ISAM2) -> None:
        self._isam = isam
        self._cache: dict[int, object] = {}
        self._theta = isam.getLinearizationPoint()

    def exists(self, key: int) -> bool:
        return self._theta.exists(key)

    def atPose3(self, key: int) -> gtsam.Pose3:  # noqa: N802 - the gtsam.Values name
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = self._isam.calculateEstimatePose3(key)
        return value

    def atRot3(self, key: int) -> gtsam.Rot3:  # noqa: N802
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = self._isam.calculateEstimateRot3(key)
        return value

    def atRot2(self, key: int) -> gtsam.Rot2:  # noqa: N802
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = self._isam.calculateEstimateRot2(key)
        return value


class _StagedView:
    """The estimate (``gtsam.Values`` or :class:`_EstimateReader`) with staged values on top.

    The values of the frames staged for the next update (:attr:`IsamConfig.update_every`):
    their poses' guesses and the lines triangulated in them, not yet in iSAM2. The methods
    are those of :class:`_EstimateReader`.
    """

    __slots__ = ("_base", "_staged")

    def __init__(self, base, staged: gtsam.Values) -> None:
        self._base = base
        self._staged = staged

    def exists(self, key: int) -> bool:
        return self._staged.exists(key) or self._base.exists(key)

    def atPose3(self, key: int) -> gtsam.Pose3:  # noqa: N802 - the gtsam.Values name
        source = self._staged if self._staged.exists(key) else self._base
        return source.atPose3(key)

    def atRot3(self, key: int) -> gtsam.Rot3:  # noqa: N802
        source = self._staged if self._staged.exists(key) else self._base
        return source.atRot3(key)

    def atRot2(self, key: int) -> gtsam.Rot2:  # noqa: N802
        source = self._staged if self._staged.exists(key) else self._base
        return source.atRot2(key)


@dataclass(eq=False)
class _Stage:
    """Frames built but not yet added to iSAM2 (:attr:`IsamConfig.update_every` > 1)."""

    records: list[int]
    values: gtsam.Values
    new_landmarks: list[int]
    frames: int = 0


def removal_update_params(graph: gtsam.NonlinearFactorGraph,
                          removals: list[int]) -> gtsam.ISAM2UpdateParams:
    """``ISAM2UpdateParams`` that remove ``removals`` and order only ``graph``'s keys last.

    By default iSAM2 constrains the keys of the new *and of the removed* factors to the end of
    the ordering. The factors a gate removes can lie anywhere on the trajectory (a demoted
    landmark seen 200 times across passes); forced last together, their poses make one dense
    root clique of hundreds of poses (measured, warehouse 4000 frames: a removal-only batch
    step allocated more than 20 GB and was killed). Here only the new factors' keys go last
    (none for a removal-only update: plain COLAMD). Used for the removal-only updates that
    apply a gate's demotions (:meth:`IsamRunner._flush_removals`); the frame updates keep
    GTSAM's default or take :func:`frame_update_params` (with this on them too, the growing
    1000-frame log's online estimate took another path and its final convergence 6.5 → 31 s;
    360 and 500 frames: the same maps).
    """
    return _constrained_update_params(removals, graph.keyVector())


def _constrained_update_params(removals: list[int], last_keys) -> gtsam.ISAM2UpdateParams:
    """``ISAM2UpdateParams`` removing ``removals`` with exactly ``last_keys`` ordered last."""
    params = gtsam.ISAM2UpdateParams()
    params.removeFactorIndices = [int(i) for i in removals]
    groups = gtsam.KeyGroupMap()
    for key in last_keys:
        groups.insert2(key, 1)
    params.constrainedKeys = groups
    return params


def frame_update_params(graph: gtsam.NonlinearFactorGraph, removals: list[int],
                        recent_poses: set[int]) -> gtsam.ISAM2UpdateParams | None:
    """``ISAM2UpdateParams`` of a frame update whose new factors reach back to old poses.

    By default iSAM2 orders the keys of every new (and removed) factor last. A frame's update
    usually holds the new pose, the previous one (odometry) and the lines it sees: ordered
    last, they make the small root clique the next frame re-eliminates again. But a landmark
    admitted with its history (triangulated from 200 views, or readmitted) brings factors on
    hundreds of old poses, and forced last together they make one dense root clique of all of
    them, which every following update re-eliminates until a batch step reorders the tree
    (measured, growing warehouse 1000 frames: one landmark of 195 observations at frame 912
    grew the process by 117 MB and made the next four updates 0.1 s each instead of 4 ms).
    Here the old poses are ordered by COLAMD like the rest, the lines and ``recent_poses``
    (the new frame's pose and the one before it) last; the keys of the removed factors
    (``removals``, removed in the same update) are not forced last either. ``None`` when no
    new factor is on an old pose: GTSAM's default, the same update as before.
    """
    constrained = []
    old = False
    for key in graph.keyVector():
        if key_scheme.key_symbol(key) == key_scheme.POSE_SYMBOL and key not in recent_poses:
            old = True
        else:
            constrained.append(key)
    if not old:
        return None
    return _constrained_update_params(removals, constrained)


_INDEX_SHIFT, _INDEX_MASK = key_scheme.INDEX_BITS, key_scheme.INDEX_MASK
_POSE_CODE = ord(key_scheme.POSE_SYMBOL)


def _pose_frames_and_rows(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the frames of the poses of ``values`` (ascending) and the poses as rows [R, t].

    Rows ``[R row-major, t]`` of T_world_camera, as ``gtsam.utilities.extractPose3``; ``None``
    if some ``Pose3`` value is not under a pose key (the rows would not align).
    """
    frames = key_scheme.value_indices(values)[key_scheme.POSE_SYMBOL]  # key order = frame order
    rows = gtsam.utilities.extractPose3(values)  # every Pose3 value, in key order
    return (frames, rows) if rows.shape[0] == len(frames) else None


def _changed_pose_frames(previous: gtsam.Values, current: gtsam.Values) -> set[int]:
    """Frames whose pose in ``current`` is new or not bit-for-bit the one in ``previous``."""
    now, before = _pose_frames_and_rows(current), _pose_frames_and_rows(previous)
    if now is None or before is None:  # not the key scheme's values: one pose at a time
        return {int(key & _INDEX_MASK) for key in current.keys()
                if key >> _INDEX_SHIFT == _POSE_CODE
                and not (previous.exists(key)
                         and previous.atPose3(key).equals(current.atPose3(key), 0.0))}
    (frames, rows), (old_frames, old_rows) = now, before
    if not len(frames):
        return set()
    if not len(old_frames):
        return set(frames.tolist())
    at = np.minimum(np.searchsorted(old_frames, frames), len(old_frames) - 1)
    same = (old_frames[at] == frames) & np.all(old_rows[at] == rows, axis=1)
    return set(frames[~same].tolist())


class IsamRunner:
    """Runs iSAM2 frame by frame over the increments of a :class:`GraphBuilder`.

    :attr:`estimate` is the current estimate as a ``gtsam.Values`` (made from iSAM2 when first
    read after an update); the frame steps read single variables instead (:class:`_EstimateReader`).
    """

    def __init__(self, builder: GraphBuilder, config: IsamConfig = IsamConfig()) -> None:  # noqa: B008
        self.builder = builder
        self.config = config
        self._stiff = builder.pixel_sigma < builder.gate_sigma
        self.isam, self._linearization_point = new_isam2(isam2_params(config, self._stiff))
        if config.online_outlier_chi2 is not None:
            self.online_outlier_chi2 = config.online_outlier_chi2
        elif self._stiff:
            self.online_outlier_chi2 = config.outlier_chi2
        else:
            self.online_outlier_chi2 = ONLINE_GATE_FACTOR * config.outlier_chi2
        self._estimate: gtsam.Values | None = gtsam.Values()
        self._reader: _EstimateReader | None = None
        self.updates: list[UpdateStats] = []
        self.outliers_removed = 0
        self.readmitted = 0
        #: online readmissions refused (:meth:`_readmit_fitting`), counted per gate that
        #: refused one: the observation is gross at iSAM2's linearisation point, or the online
        #: gate removed it again after an online readmission
        self.readmissions_deferred = 0
        #: (line, obs) readmitted online, and those the online gate removed again after that
        #: (they stay out until :meth:`finish`)
        self._readmitted_online: set[tuple[int, int]] = set()
        self._no_online_readmission: set[tuple[int, int]] = set()
        #: landmarks seated on another line at the converged poses (GraphBuilder.reseat_landmarks)
        self.reseated = 0
        #: landmarks sent back to pending (lost support, indeterminant systems)
        self.landmarks_demoted = 0
        self.recoveries = 0
        self.warnings: list[str] = []
        self._pending_removals: list[int] = []
        self._frames_done = 0
        if config.update_every < 1:
            raise ValueError(f"update_every must be at least 1, got {config.update_every}")
        #: the frames staged for the next update (update_every > 1)
        self._stage: _Stage | None = None
        #: the estimate at the last online full gate, and the landmarks that lost an
        #: observation to a gate since (see :meth:`_gate_moved`)
        self._gated_estimate = gtsam.Values()
        self._lines_removed_from: set[int] = set()
        #: inside / after :meth:`finish` (which converges outside the ISAM2: without polishing
        #: steps ``isam`` is released, empty, :attr:`estimate` is the converged one)
        self._finishing = False
        self._finished = False
        #: in finish(): whether the ISAM2 was rebuilt at the current estimate (polish steps)
        self._isam_at_estimate = False
        #: Time (s) of the χ² gates of the frame steps, and of :meth:`finish`.
        self.gate_seconds = 0.0
        self.finish_seconds = 0.0
        #: Gauss–Newton steps (full relinearisations) run by :meth:`finish`.
        self.final_iterations = 0
        #: Steps of :meth:`_pose_steps` kept.
        self.pose_steps_taken = 0
        #: Rounds of :meth:`finish` converged locally (``final_local_round_fraction``).
        self.local_rounds = 0

    @property
    def estimate(self) -> gtsam.Values:
        """The current estimate (all variables)."""
        if self._estimate is None:
            self._estimate = self.isam.calculateEstimate()
        return self._estimate

    @estimate.setter
    def estimate(self, values: gtsam.Values) -> None:
        self._estimate = values
        self._reader = None

    def _estimate_changed(self) -> None:
        """After an update: the estimate is iSAM2's, read lazily."""
        self._estimate = None
        self._reader = _EstimateReader(self.isam)

    def _view(self):
        """Return the estimate for reading a few variables: the Values if made, else a reader."""
        return self._estimate if self._estimate is not None else self._reader

    # -- the per-frame step ------------------------------------------------------------------------

    def step(self, frame: Frame) -> UpdateStats:
        """Process one frame; returns its timing.

        With :attr:`IsamConfig.update_every` = k > 1 the frame is staged, and every k-th
        frame's step adds the staged ones in one update (and gates); a staged frame's stats
        have no update (``update_seconds`` 0, no variables relinearised).
        """
        if self._finished:
            raise RuntimeError("IsamRunner.step after finish() or hand_over(): the run is over")
        start = time.perf_counter()
        stage = self._stage
        view = self._view() if stage is None else _StagedView(self._view(), stage.values)
        increment = self.builder.add_frame(frame, view)
        if self.config.update_every == 1:
            return self._flush(int(frame.frame), increment, start)
        if stage is None:
            stage = self._stage = _Stage(records=[], values=gtsam.Values(), new_landmarks=[])
        stage.records.extend(increment.records)
        stage.values.insert(increment.values)
        stage.new_landmarks.extend(increment.new_landmarks)
        stage.frames += 1
        if stage.frames >= self.config.update_every:
            return self._flush_stage(int(frame.frame), start)
        stats = UpdateStats(
            frame=int(frame.frame), update_seconds=0.0, step_seconds=time.perf_counter() - start,
            new_factors=len(increment.records), removed_factors=0,
            variables=self.isam.getLinearizationPoint().size(), relinearized=0, reeliminated=0,
            batch_reorder=False, full_relinearisation=False,
        )
        self.updates.append(stats)
        return stats

    def _flush_stage(self, frame: int | None = None,
                     start: float | None = None) -> UpdateStats | None:
        """Add the staged frames to iSAM2 in one update and gate them (none staged: no-op).

        ``frame``: the frame whose step this is; ``None`` at the end of the pass
        (:meth:`finish`, :meth:`hand_over`): the stats of the last staged frame's step are
        replaced by the update's, its step time included.
        """
        stage, self._stage = self._stage, None
        if stage is None:
            return None
        increment = GraphIncrement(records=stage.records, values=stage.values,
                                   new_landmarks=stage.new_landmarks)
        if frame is not None:
            return self._flush(frame, increment, start, frames=stage.frames)
        last = self.updates.pop()
        stats = self._flush(last.frame, increment, time.perf_counter(), frames=stage.frames)
        stats = self.updates[-1] = dataclasses.replace(
            stats, step_seconds=stats.step_seconds + last.step_seconds)
        return stats

    def _flush(self, frame: int, increment: GraphIncrement, start: float,
               frames: int = 1) -> UpdateStats:
        """One update with ``increment`` (``frames`` frames' factors and values), then gates."""
        graph = increment.graph(self.builder)
        removals = self._pending_removals
        self._pending_removals = []
        linearisations = self.builder.batch.linearisations
        t0 = time.perf_counter()
        recent_poses = {pose_key(f) for f in self.builder.frames[-(frames + 1):]}
        result = self._update(
            graph, increment.values, increment.records, removals, increment.new_landmarks,
            recent_poses=recent_poses,
        )
        update_seconds = time.perf_counter() - t0
        linearisations = self.builder.batch.linearisations - linearisations
        self._estimate_changed()
        done_before = self._frames_done
        self._frames_done += frames
        if self.config.outlier_gate:
            gate_start = time.perf_counter()
            every = self.config.full_gate_every
            full = self._frames_done // every > done_before // every
            if full:
                self._gate_moved()
            else:
                self._gate(increment.records, readmit=False, threshold=self.online_outlier_chi2)
            self.gate_seconds += time.perf_counter() - gate_start
        variables = self.isam.getLinearizationPoint().size()  # a reference: no copy
        relinearized = result.getVariablesRelinearized() if result is not None else variables
        reeliminated = result.getVariablesReeliminated() if result is not None else variables
        batch_reorder = bool(result.getBatchReorderTriggered()) if result is not None else True
        stats = UpdateStats(
            frame=frame,
            update_seconds=update_seconds,
            step_seconds=time.perf_counter() - start,
            new_factors=len(increment.records),
            removed_factors=len(removals),
            variables=variables,
            relinearized=relinearized,
            reeliminated=reeliminated,
            batch_reorder=batch_reorder,
            full_relinearisation=batch_reorder,  # a rebuild (result None) counts as batch too
            line_linearisations=linearisations,
        )
        self.updates.append(stats)
        return stats

    def finish(self) -> None:
        """Converge, gate strictly, re-converge (see the module docstring).

        Each round: Levenberg–Marquardt on the whole graph, then at most
        ``final_gauss_newton_steps`` Gauss–Newton steps (:meth:`_converge`); then the strict
        gate (``outlier_chi2``) with readmission, on the converged estimate; stop when the gate
        changes nothing or after ``final_gate_rounds`` gates. After the first round's gate, the
        last triangulation attempts (:meth:`_initialise_remaining`); their new lines make a
        next round. A round after the second whose gate changed at most
        ``final_local_round_fraction`` of the observations refines only the landmarks it
        changed (:meth:`_converge_locally`). Then :meth:`_pose_steps` (σ > 0 logs).
        """
        self._flush_stage()  # the last staged frames (update_every > 1): the online pass's end
        start = time.perf_counter()
        self._finishing = True
        try:
            self._finish()
        finally:
            self._finishing = False
            self._finished = True
            self.finish_seconds += time.perf_counter() - start

    def _finish(self) -> None:
        self._readmit_queued()
        self._pending_removals = []  # the rebuilds hold exactly the active factors
        self.estimate = self.isam.calculateEstimate()
        if self.config.outlier_gate and self.online_outlier_chi2 > self.config.outlier_chi2:
            # Forgive what the online gate removed on a not yet converged estimate (e.g. the
            # observations of a revisit before its loop closure): back in, if not gross now;
            # the robust kernel bounds their pull, the strict gate decides after convergence.
            self._readmit_fitting(self.online_outlier_chi2)
            self._readmit_queued()
        if self._polish_steps() <= 0:
            self._release_isam()
        local: list[int] | None = None  # the landmarks of a local round (None: whole graph)
        for round_index in range(self.config.final_gate_rounds + 1):
            if local is None:
                self._converge()
            else:
                self._converge_locally(local)
            if round_index == self.config.final_gate_rounds:
                break
            removed, readmitted = self.outliers_removed, self.readmitted
            before = self.builder.active_line_records()
            if self.config.outlier_gate:
                self._gate(None, readmit=True, threshold=self.config.outlier_chi2)
                self._readmit_queued()
                self._pending_removals = []
            # Landmarks seated on wrong associations move to their best-supported line, and
            # the last triangulation attempts at the converged poses; the next round
            # converges and gates them with the rest.
            added = round_index == 0 and self._reseat_landmarks()
            added = (round_index == 0 and self._initialise_remaining()) or added
            if not added and self.outliers_removed == removed and self.readmitted == readmitted:
                break
            local = None if added or round_index == 0 else self._local_round_lines(before)
        if not self._stiff and self.config.final_pose_steps > 0:
            graph = self._active_graph()
            values = values_subset(self.estimate, graph.keyVector())
            stepped = self._pose_steps(graph, values)
            if stepped is not values:
                self.estimate = stepped
                self._isam_at_estimate = False

    def hand_over(self) -> gtsam.Values:
        """End the online pass for a batch refinement instead of :meth:`finish`; the estimate.

        The batch (:func:`linebackend.batch.run_batch`) converges and gates the whole graph
        itself, so the convergence rounds of :meth:`finish` would only be done twice; here
        only the queued readmissions and the forgiveness of the online gate's removals (as in
        :meth:`finish`). The last triangulation attempts are the batch's to make, at its
        converged poses (:meth:`GraphBuilder.initialise_remaining`). The batch uses no ISAM2:
        the online one is released (:meth:`_release_isam`; measured, 1000 frames: the batch
        mode's peak RSS 268 → 252 MB), and the run is over (no :meth:`step` after it).
        """
        self._flush_stage()  # the last staged frames (update_every > 1)
        self._readmit_queued()
        self._pending_removals = []
        self.estimate = self.isam.calculateEstimate()
        if self.config.outlier_gate and self.online_outlier_chi2 > self.config.outlier_chi2:
            self._finishing = True  # readmitted for the batch, outside iSAM2: at the estimate
            try:
                self._readmit_fitting(self.online_outlier_chi2)
            finally:
                self._finishing = False
            self._readmit_queued()
        self._release_isam()
        self._finished = True
        return self.estimate

    def _initialise_remaining(self) -> bool:
        """Last triangulation attempts, at the converged poses; whether a landmark was added."""
        increment = self.builder.initialise_remaining(self.estimate)
        if not increment.new_landmarks:
            return False
        self.estimate.insert(increment.values)
        return True

    def _reseat_landmarks(self) -> bool:
        """:meth:`GraphBuilder.reseat_landmarks` at the estimate; whether a landmark moved."""
        moved = self.builder.reseat_landmarks(self.estimate)
        for line_id, (direction, moment) in moved.items():
            self.builder.update_line(self.estimate, line_id, direction, moment)
        if moved:  # factors left the graph: the ISAM2 no longer holds the active graph
            self._isam_at_estimate = False
        self.reseated += len(moved)
        return bool(moved)

    def _readmit_queued(self) -> None:
        """Turn the queued readmissions into active factor records (picked up by a rebuild)."""
        self.builder.apply_readmissions()

    def _converge(self) -> None:
        """Levenberg–Marquardt on the whole active graph from the estimate.

        iSAM2's own relinearisation (threshold, skip) leaves the estimate short of the optimum,
        and undamped Gauss–Newton steps on the whole graph can overshoot on weakly constrained
        lines (measured: steps of 22 rad, cost up 10×); LM is damped (Nielsen's λ schedule).
        It stops when an accepted step lowers the cost by less than ``final_absolute_tol`` or
        ``final_relative_tol`` of it, or after ``final_relinearizations`` iterations. With
        ``final_gauss_newton_steps`` > 0, undamped steps (a fresh ISAM2 each) polish the
        optimum and the ISAM2 is rebuilt there; by default :meth:`finish` released the online
        ISAM2 before the first round (:meth:`_release_isam`; the run is over: :attr:`estimate`
        is the result).
        """
        graph = self._active_graph()
        values = values_subset(self.estimate, graph.keyVector())
        params = LMParams(
            max_iterations=self.config.final_relinearizations,
            relative_error_tol=self.config.final_relative_tol,
            absolute_error_tol=self._absolute_tol(),
            diagonal_damping=self.config.final_diagonal_damping,
            lambda_schedule=self.config.final_lambda_schedule or (
                "fixed" if self._stiff else "nielsen"),
            stall_relative_tol=None if self._stiff else self.config.final_stall_relative_tol,
            rejection_lambda_floor=(None if self._stiff
                                    else self.config.final_rejection_lambda_floor),
        )
        try:
            lm = levenberg_marquardt(graph, values, params, frozen=self.builder.batch.frozen,
                                     step_converged=self._poses_settled,
                                     bound_step=self._bound_line_steps,
                                     error_of=self._graph_error_function(),
                                     refine=None if self._stiff else self._refine_moving_landmarks)
        except RuntimeError as exc:
            if not is_indeterminant(exc):
                raise
            self._recover(exc, gtsam.Values(), [])
            self.estimate = self.isam.calculateEstimate()
            return
        optimum = lm.values
        self.final_iterations += lm.iterations
        # Polish by undamped Gauss–Newton steps (a fresh ISAM2 at the estimate): near the
        # optimum they converge quadratically, also along directions where LM's damping crawls
        # (measured: the scale of the map, fixed by the odometry alone). A step that raises the
        # cost is not taken.
        self.estimate = optimum
        self._isam_at_estimate = False
        steps = self._polish_steps()
        if steps <= 0:
            return
        cost = float(graph.error(optimum))
        for _ in range(steps):
            self._rebuild_recovering(self.estimate)
            candidate = self.isam.calculateEstimate()
            new_cost = float(self._active_graph().error(candidate))
            if not new_cost <= cost:
                break
            improvement = cost - new_cost
            self.estimate, cost = candidate, new_cost
            self.final_iterations += 1
            if improvement <= self.config.final_relative_tol * cost:
                break
        self._rebuild_recovering(self.estimate)
        self._isam_at_estimate = True

    def _polish_steps(self) -> int:
        """Gauss–Newton polishing steps after each final LM (``final_gauss_newton_steps``)."""
        steps = self.config.final_gauss_newton_steps
        if steps is None:
            steps = 3 if self._stiff else 0
        return steps

    def _release_isam(self) -> None:
        """Free the online pass's ISAM2 before the final convergence, which does not use it.

        Without polishing steps (:meth:`_polish_steps`, the default on noisy logs) nothing in
        :meth:`finish` reads the ISAM2 after the online estimate (the LM works on the active
        graph; a singular system rebuilds one, :meth:`_recover`), yet its Bayes tree (a dense
        separator marginal per clique: most of its memory) was held while the LM's linearised
        graph and eliminations came on top: the run's peak. Measured, the growing warehouse
        log: peak RSS 263 → 251 MB at 1000 frames (the steps' peak 236; the LM reuses the
        freed memory, the process does not give it back to the system). The ISAM2 left is
        empty; the records lose their slots in the old one; the builder's cache of pose rows
        let go of the estimate reader that held the old ISAM2.
        """
        self.isam, self._linearization_point = new_isam2(isam2_params(self.config, self._stiff))
        self._reader = None
        self._pending_removals = []
        self._isam_at_estimate = False
        for record in self.builder.records:
            record.graph_index = -1
        self.builder.forget_pose_cache()

    def _pose_steps(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                    cost: float | None = None) -> gtsam.Values:
        """:func:`~linebackend.graph.gauss_newton_pose_steps` (``final_pose_steps`` of them).

        ``cost``: the graph's error at ``values`` (computed when not given).
        """
        error_of = self._graph_error_function()
        values, taken = gauss_newton_pose_steps(
            self.builder, graph, values, error_of(values) if cost is None else cost,
            self.config.final_pose_steps, error_of, self._bound_line_steps,
            self._absolute_tol())
        self.pose_steps_taken += taken
        return values

    def _local_round_lines(self, before: np.ndarray) -> list[int] | None:
        """Return the landmarks of a local round after a gate (see ``final_local_round_fraction``).

        ``before``: the active line records before the gate. ``None`` (a whole-graph round)
        when the gate changed more than the fraction of them, on a log weighted with the tiny
        σ floor, or when local rounds are off.
        """
        fraction = self.config.final_local_round_fraction
        if fraction is None or self._stiff:
            return None
        return self.builder.landmarks_changed_since(before, fraction)

    def _converge_locally(self, line_ids: list[int]) -> None:
        """Refine ``line_ids`` alone at the estimate's poses (a local round of :meth:`finish`)."""
        self.local_rounds += 1
        refined = self.builder.landmarks_refined_at_poses(self.estimate, line_ids)
        if refined is None:
            return
        self.estimate = refined
        self._isam_at_estimate = False

    def _absolute_tol(self) -> float:
        """``final_absolute_tol`` in the cost's own units.

        The tolerance is a χ² at the gate σ; a log weighted with the tiny σ floor (σ = 0) has
        costs (gate σ / factor σ)² larger, so the tolerance shrinks by that factor (measured,
        noise-free room: unscaled, LM stopped at Sim(3) ATE 1.2e-6 m instead of 4.9e-8 m).
        """
        tol = self.config.final_absolute_tol
        if self._stiff:
            tol *= (self.builder.pixel_sigma / self.builder.gate_sigma) ** 2
        return tol

    def _graph_error_function(self):
        """``graph.error`` of the active graph: the line factors in numpy, the rest by GTSAM."""
        return self.builder.graph_error_function()

    def _bound_line_steps(self, delta: gtsam.VectorValues) -> gtsam.VectorValues:
        """Shorten each landmark's step to at most ``final_max_line_step`` (rad, |(θ, φ)|)."""
        limit = self.config.final_max_line_step
        if limit is None:
            return delta
        blocks = [(line_u_key(j), line_w_key(j)) for j in self.builder.landmarks()]
        return bound_block_steps(delta, blocks, limit)

    def _refine_moving_landmarks(self, values: gtsam.Values,
                                 delta: gtsam.VectorValues) -> gtsam.Values | None:
        """Refine alone the landmarks that stepped more than ``final_line_refine_step``."""
        return refine_moving_landmarks(self.builder, values, delta,
                                       self.config.final_line_refine_step)

    def _poses_settled(self, delta: gtsam.VectorValues) -> bool:
        """Whether an LM step moved no pose by more than ``final_pose_step_tol``."""
        tol = self.config.final_pose_step_tol
        for frame in self.builder.frames:
            key = pose_key(frame)
            if delta.exists(key) and float(np.max(np.abs(delta.at(key)))) > tol:
                return False
        return True

    def _rebuild_recovering(self, estimate: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        try:
            return self._rebuild(estimate)
        except RuntimeError as exc:
            if not is_indeterminant(exc):
                raise
            self.estimate = estimate
            self._recover(exc, gtsam.Values(), [])
            return self._active_graph()

    # -- update with recovery ----------------------------------------------------------------------

    def _assign(self, records: list[int], result: gtsam.ISAM2Result) -> None:
        indices = result.getNewFactorsIndices()
        for record_index, slot in zip(records, indices, strict=True):
            self.builder.records[record_index].graph_index = int(slot)

    def _update(self, graph, values, records, removals, new_landmarks, free_removed=False,
                recent_poses=None):
        # free_removed: the removed factors' keys are not forced to the end of the ordering
        # (removal_update_params; the removal-only updates after a demotion); recent_poses:
        # a frame update, whose old poses are not forced there either (frame_update_params)
        params = None
        if free_removed and removals:
            params = removal_update_params(graph, removals)
        elif recent_poses is not None:
            params = frame_update_params(graph, removals, recent_poses)
        update = (graph, values, removals) if params is None else (graph, values, params)
        try:
            with self.builder.batch.frozen(self._linearization_point):
                result = self.isam.update(*update)
        except RuntimeError as exc:
            if not is_indeterminant(exc):
                raise
            self._recover(exc, values, new_landmarks)
            return None
        self._assign(records, result)
        return result

    def _active_graph(self) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for index in self.builder.active_records():
            graph.add(self.builder.records[index].factor)
        return graph

    def _rebuild(self, estimate: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        """Fresh ISAM2 of every active factor, linearised at ``estimate``; returns the graph."""
        active = self.builder.active_records()
        graph = gtsam.NonlinearFactorGraph()
        for index in active:
            graph.add(self.builder.records[index].factor)
        values = values_subset(estimate, set(graph.keyVector()))
        self.isam, self._linearization_point = new_isam2(isam2_params(self.config, self._stiff))
        with self.builder.batch.frozen(self._linearization_point):
            result = self.isam.update(graph, values)
        self._assign(active, result)
        return graph

    def _recover(self, exc: RuntimeError, new_values: gtsam.Values, new_landmarks) -> None:
        """Demote the landmark the exception names (or the new ones) and rebuild the ISAM2.

        Repeated while the rebuild is still singular: each round sends at least one landmark
        back to pending or gives a named pose a weak prior, so it ends; the rest of the map is
        kept. Should nothing be left to try, a :class:`BackendError` (one line) is raised.
        """
        estimate = gtsam.Values(self.estimate)
        for key in new_values.keys():
            if not estimate.exists(key):
                copy_value(estimate, key, new_values)
        regularised: set[int] = set()
        limit = 8 + len(self.builder.landmarks()) + len(self.builder.frames)
        for _attempt in range(limit):
            match = _SYMBOL.search(str(exc))
            victims: list[int] = []
            what = match.group(0) if match else "?"
            if match and match.group(1) in ("u", "w"):
                victims = [int(match.group(2))]
            elif new_landmarks:
                victims = list(new_landmarks)
            elif match and match.group(1) == "x" and int(match.group(2)) not in regularised:
                # A pose: regularise it weakly at its current estimate (the pose-prior σ).
                frame = int(match.group(2))
                regularised.add(frame)
                key = gtsam.symbol("x", frame)
                if estimate.exists(key):
                    self.builder.add_pose_regulariser(frame, estimate.atPose3(key))
            elif match and match.group(1) == "x":
                # Regularised already: the landmarks seen from that pose go back to pending.
                frame = int(match.group(2))
                victims = sorted({r.line_id for r in self.builder.records
                                  if r.active and r.frame == frame and r.line_id >= 0})
            if not victims and not (match and match.group(1) == "x"):
                raise BackendError(f"iSAM2 could not recover from an indeterminant system "
                                   f"near {what}: nothing left to demote")
            demoted = []
            for line_id in victims:
                track = self.builder.tracks.get(line_id)
                if track is not None and track.state is TrackState.LANDMARK:
                    self.builder.demote_landmark(line_id, self._current_frame(),
                                                 TrackReason.INDETERMINANT)
                    self.landmarks_demoted += 1
                    demoted.append(line_id)
            message = (
                f"indeterminant linear system near {what}: landmark(s) {demoted} back to "
                "pending, iSAM2 rebuilt"
            )
            self.warnings.append(message)
            warnings.warn(message, BackendWarning, stacklevel=3)
            self.recoveries += 1
            new_landmarks = []
            try:
                self._rebuild(estimate)
                return
            except RuntimeError as again:
                if not is_indeterminant(again):
                    raise
                exc = again
        raise BackendError(f"iSAM2 could not recover from an indeterminant system: {exc}")

    # -- outlier gate ---------------------------------------------------------------

    def _moved_since_full_gate(self) -> tuple[set[int], set[int]]:
        """Frames and lines whose estimate changed since the last online full gate.

        iSAM2 back-substitutes only where the change exceeds its wildfire threshold, so the
        variables of the untouched parts of the Bayes tree keep their exact values; their
        factors' χ² are those of the last full gate. The poses are compared as arrays (one
        ``extractPose3`` of each estimate; one ``Pose3.equals`` per pose took 9.0 ms per full
        gate at 4000 poses, the arrays 2.6 ms), the lines' U and W one by one (the line ids
        from one ``keys()`` of each; a line's W only when its U is unchanged).
        """
        previous, current = self._gated_estimate, self.estimate
        frames = _changed_pose_frames(previous, current)
        now, before = key_scheme.value_indices(current), key_scheme.value_indices(previous)
        lines: set[int] = set()
        held = set(before["u"].tolist())
        for j in now["u"].tolist():
            key = line_u_key(j)
            if j not in held or not previous.atRot3(key).equals(current.atRot3(key), 0.0):
                lines.add(j)
        held = set(before["w"].tolist())
        for j in now["w"].tolist():  # W only where U did not already tell (most lines move)
            if j in lines:
                continue
            key = line_w_key(j)
            if j not in held or not previous.atRot2(key).equals(current.atRot2(key), 0.0):
                lines.add(j)
        return frames, lines

    def _gate_moved(self) -> None:
        """Run the online full gate (every ``full_gate_every`` frames) where things moved.

        The factors on variables that moved since the last one (all others have the χ² they
        passed with), and the readmission of excluded observations there and of the landmarks
        that lost one since.
        """
        frames, lines = self._moved_since_full_gate()
        lines |= self._lines_removed_from
        self._lines_removed_from = set()
        self._gate(None, readmit=True, threshold=self.online_outlier_chi2,
                   near=(lines, frames))
        self._gated_estimate = self.estimate

    def _gate(self, records: list[int] | None, readmit: bool, threshold: float,
              near: tuple[set[int], set[int]] | None = None) -> None:
        """χ² gate (remove above ``threshold``) over the line factors in ``records`` (all: None).

        A landmark left with fewer than ``min_views`` active observations goes back to pending
        (:meth:`GraphBuilder.demote_landmark`); its factors leave iSAM2 at once, so that it can
        be triangulated again. With ``readmit``, excluded observations of landmarks (removed,
        rejected, duplicates) below ``readmit_chi2`` come back.
        """
        builder = self.builder
        if records is not None:
            candidates = builder.active_line_records(among=records)
        elif near is None:
            candidates = builder.active_line_records()
        else:
            candidates = builder.active_line_records(*near)
        estimate = self._view()
        line_ids = builder.record_line_ids(candidates)
        lines = np.unique(line_ids)
        present = lines[np.array([estimate.exists(line_u_key(int(j))) for j in lines],
                                 dtype=bool)] if len(lines) else lines
        candidates = candidates[np.isin(line_ids, present)]
        demoted = False
        if len(candidates):
            chi2 = builder.line_records_chi2(candidates, estimate)
            touched = set()
            for index in candidates[chi2 > threshold]:
                index = int(index)
                line_id = builder.records[index].line_id
                if not self._finishing and not self._stiff:
                    pair = (line_id, builder.records[index].observation)
                    if pair in self._readmitted_online:
                        self._no_online_readmission.add(pair)
                builder.remove_observation(index)
                slot = builder.records[index].graph_index
                if slot >= 0:
                    self._pending_removals.append(slot)
                self.outliers_removed += 1
                touched.add(line_id)
            self._lines_removed_from |= touched
            need = builder.config.triangulation.min_views
            for line_id in touched:
                if builder.tracks[line_id].active_count() < need:
                    self._demote(line_id, TrackReason.LOST_SUPPORT)
                    demoted = True
        if demoted and (not self._finishing or self._isam_at_estimate):
            self._flush_removals()
        elif demoted:  # in finish() without polish the ISAM2 is stale: the next round's graph
            self._pending_removals = []  # holds the active factors only
        if readmit:
            self._readmit_fitting(near=near)

    def _readmit_fitting(self, threshold: float | None = None,
                         near: tuple[set[int], set[int]] | None = None) -> None:
        """Queue the excluded observations of landmarks whose χ² is below ``threshold``.

        Default ``readmit_chi2``; with ``near`` (lines, frames) only the observations there.

        Online (the frame steps; not for a log weighted with the tiny σ floor, whose online gate
        is the strict one) two more rules, because a readmitted factor enters iSAM2 linearised at
        iSAM2's linearisation point θ, not at the estimate. Where θ is stale (a variable's
        update just under ``relinearize_threshold``) an observation that fits the estimate can
        be gross at θ, and the update with it linearised there can throw the line off
        (measured, growing warehouse 4000 frames: a line with 102 observations, 18 of them
        readmitted at χ² 1–8 — χ² 283 at θ — went 1.5 rad off in that update, the next frame's
        gate removed them, the update after brought the line back; so at every full gate for
        300 frames, each time two updates that re-eliminate the path from those old poses to
        the root). (1) An observation must also pass the online gate at θ
        (``online_outlier_chi2``); (2) one that the online gate removed again after an online
        readmission is not readmitted online again (the cycles that remain with (1): readmitted
        at χ² 114 at θ, removed at the next full gate at 264, back at the one after). Both wait
        (:attr:`readmissions_deferred`) for :meth:`finish`, which readmits at the converged
        estimate, outside iSAM2. Measured on that log: online removals 30.9 k → 13.4 k,
        readmissions 26.7 k → 8.7 k, the whole ``refine`` 442 → 331 s (docs/backend.md).
        """
        threshold = self.config.readmit_chi2 if threshold is None else threshold
        builder = self.builder
        excluded = (builder.excluded_observations() if near is None
                    else builder.excluded_observations(*near))
        estimate = self._view()
        present = {j: estimate.exists(line_u_key(j)) for j in {j for j, _ in excluded}}
        pairs = [(j, o) for j, o in excluded if present[j]]
        if not pairs:
            return
        chi2 = builder.whitened_chi2(pairs, estimate)
        fitting = [pair for pair, value in zip(pairs, chi2, strict=True) if value < threshold]
        if fitting and not self._finishing and not self._stiff:
            again = [pair for pair in fitting if pair not in self._no_online_readmission]
            if len(again) < len(fitting):
                self.readmissions_deferred += len(fitting) - len(again)
                fitting = again
            if fitting:
                at_theta = builder.whitened_chi2(fitting, self._linearization_point)
                linearisable = at_theta <= self.online_outlier_chi2
                self.readmissions_deferred += int(np.count_nonzero(~linearisable))
                fitting = [pair for pair, ok in zip(fitting, linearisable, strict=True) if ok]
            self._readmitted_online.update(fitting)
        for line_id, obs in fitting:
            builder.queue_readmission(line_id, obs)
            self.readmitted += 1

    def _demote(self, line_id: int, reason: TrackReason) -> None:
        for index in self.builder.demote_landmark(line_id, self._current_frame(), reason):
            slot = self.builder.records[index].graph_index
            if slot >= 0:
                self._pending_removals.append(slot)
        self.landmarks_demoted += 1

    def _current_frame(self) -> int:
        return self.builder.frames[-1] if self.builder.frames else -1

    def _flush_removals(self) -> None:
        """Apply the pending removals now (variables left without factors leave iSAM2)."""
        removals, self._pending_removals = self._pending_removals, []
        if not removals:
            return
        self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], removals, [],
                     free_removed=True)
        self._estimate_changed()

    # -- summaries ------------------------------------------------------------------

    def stage_seconds(self) -> dict[str, float]:
        """Return where a run's time went (s).

        The frame steps, their updates, triangulation attempts, retry checks and gates, and
        the final convergence (:meth:`finish`).
        """
        return {
            "steps_s": float(sum(u.step_seconds for u in self.updates)),
            "updates_s": float(sum(u.update_seconds for u in self.updates)),
            "triangulation_s": self.builder.triangulation_seconds,
            "retry_checks_s": self.builder.retry_check_seconds,
            "gates_s": self.gate_seconds,
            "finish_s": self.finish_seconds,
        }

    def latency_summary(self) -> dict[str, float]:
        """Median and 95th percentile of the update and step times (s)."""
        if not self.updates:
            return {}
        update = np.array([u.update_seconds for u in self.updates])
        step = np.array([u.step_seconds for u in self.updates])
        return {
            "update_median_s": float(np.median(update)),
            "update_p95_s": float(np.percentile(update, 95)),
            "step_median_s": float(np.median(step)),
            "step_p95_s": float(np.percentile(step, 95)),
            "full_relinearisations": int(sum(u.full_relinearisation for u in self.updates)),
            "batch_reorders": int(sum(u.batch_reorder for u in self.updates)),
            "relinearized_fraction_median": float(
                np.median([u.relinearized / max(u.variables, 1) for u in self.updates])
            ),
        }


def value_keys_of_line(line_id: int) -> tuple[int, int]:
    """Return the two value keys (U, W) of a line landmark."""
    return line_u_key(line_id), line_w_key(line_id)
