"""Batch refinement: Levenberg–Marquardt over the whole graph, outlier rounds, marginals.

Conventions: poses ``gtsam.Pose3`` T_world_camera (right perturbation, ξ = [ω, v]); lines as
(U: Rot3, W: Rot2) with tangent [θ (3), φ (1)] (see :mod:`linebackend.graph`).

:func:`run_batch` optimises every active factor of a :class:`~linebackend.graph.GraphBuilder`
from given initial values (the iSAM2 estimate, or the pose guesses plus triangulation), then
applies the same χ² gate as the iSAM2 runner (``|e|²/σ² > outlier_chi2`` removes an
observation, ``< readmit_chi2`` readmits a removed or triangulation-rejected one) and
re-optimises, for at most ``outlier_rounds`` rounds or until nothing changes (a round after the
second whose gate changed almost nothing refines only the landmarks it changed:
``local_round_fraction``, as the iSAM2 mode's final rounds); then at most
``pose_steps`` undamped Gauss–Newton steps, each followed by every landmark refined alone
(:func:`~linebackend.graph.gauss_newton_pose_steps`; σ > 0 logs, poses not fixed). With
``fix_poses`` every pose gets a prior of σ = ``fixed_pose_sigma`` (1e-9 rad / m) at its initial
value: a line-only refinement (the poses move by less than ~1e-9). With ``covariances`` the
marginal covariances come from ``gtsam.Marginals`` at the optimum: 6×6 per pose (tangent
[ω, v]) and the 4×4 joint of (U, W) per line (tangent [θ, φ]).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from linebackend.factors.keys import line_u_key, line_w_key, pose_key, values_subset
from linebackend.geometry import world_tangent_D_anchored_tangent
from linebackend.graph import (
    CHI2_2DOF,
    POSE_DOF,
    GraphBuilder,
    gauss_newton_pose_steps,
    refine_moving_landmarks,
)
from linebackend.levenberg_marquardt import LMParams, bound_block_steps, levenberg_marquardt
from linebackend.tracks import TrackReason

#: Dimension of the line tangent [θ (3), φ (1)].
LINE_DOF = 4


@dataclass(frozen=True)
class BatchConfig:
    """Levenberg–Marquardt and gate parameters of the batch refinement."""

    max_iterations: int = 30
    #: LM stops when an accepted step lowers the cost (½ χ²) by less than ``absolute_error_tol``
    #: or ``relative_error_tol`` of it: the tolerances of the iSAM2 mode's final convergence
    #: (:class:`linebackend.isam.IsamConfig`). Measured, warehouse 360 frames (5 % wrong
    #: associations): tighter (1e-8, 0.05) took 40 LM iterations instead of 15, 3× the time,
    #: for a cost 0.2 % lower and accuracy within the seeds' scatter (ATE 1.42 vs 1.46 cm,
    #: angle 0.236° vs 0.240°, coverage and outliers equal).
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1.0
    #: ... the absolute tolerance only once a step moves no pose by more than this (as the
    #: iSAM2 mode's ``final_pose_step_tol``: off, the pose steps at the end follow the poses)
    pose_step_tol: float = float("inf")
    #: see :class:`linebackend.levenberg_marquardt.LMParams`
    lambda_schedule: str = "nielsen"
    #: after a rejected LM step λ is at least this, as the iSAM2 mode's
    #: ``final_rejection_lambda_floor`` (and, as there, not on a log weighted with the tiny σ
    #: floor); ``None``: off
    rejection_lambda_floor: float | None = 1e-3
    diagonal_damping: bool = True
    #: trust region per landmark (rad, |(θ, φ)| of its step), as the iSAM2 mode's
    #: ``final_max_line_step`` (:class:`linebackend.isam.IsamConfig`); ``None``: off
    max_line_step: float | None = 0.2
    #: landmarks whose step exceeded this (rad) after a poorly modelled LM step are refined
    #: alone at the new poses, as the iSAM2 mode's ``final_line_refine_step`` (and, as there,
    #: not on logs weighted with the tiny σ floor); ``None``: off
    line_refine_step: float | None = 0.01
    #: Undamped Gauss–Newton steps after the last round, each followed by every landmark
    #: refined alone at the new poses (:func:`linebackend.graph.gauss_newton_pose_steps`, as
    #: the iSAM2 mode's ``final_pose_steps``; 0: none). Not with ``fix_poses``, nor on a log
    #: weighted with the tiny σ floor (σ = 0).
    pose_steps: int = 2
    #: see :attr:`linebackend.levenberg_marquardt.LMParams.stall_relative_tol` (``None``: off;
    #: not on a log weighted with the tiny σ floor), as the iSAM2 mode's
    #: ``final_stall_relative_tol``
    stall_relative_tol: float | None = 1e-3
    outlier_rounds: int = 2
    outlier_chi2: float = CHI2_2DOF[0.999]
    readmit_chi2: float = CHI2_2DOF[0.99]
    #: A round after the second whose preceding gate changed at most this fraction of the
    #: active line observations (removed or readmitted) and added or moved no landmark refines
    #: only the landmarks whose observations changed, alone at the round's poses
    #: (:meth:`GraphBuilder.refine_landmarks_at_poses`: the cost never rises), instead of a
    #: whole-graph LM — as the iSAM2 mode's ``final_local_round_fraction``; the pose steps at the
    #: end (``pose_steps``) let the poses follow. ``None``: every round is a whole-graph LM. Not
    #: on a log weighted with the tiny σ floor (σ = 0). Measured, growing warehouse 500 frames:
    #: the third round (one readmission of 11.7 k observations) took a whole LM of 0.29 s of the
    #: batch's 2.6 s.
    local_round_fraction: float | None = 1e-3
    #: Frames per ``ISAM2.update`` of the online pass that starts the batch from the iSAM2
    #: estimate (``batch_init=isam2``; :attr:`linebackend.isam.IsamConfig.update_every`): the
    #: batch needs that pass's end, not a map after every frame. 1: the iSAM2 mode's pass.
    online_update_every: int = 2
    fix_poses: bool = False
    fixed_pose_sigma: float = 1e-9
    covariances: bool = False


@dataclass(eq=False)
class BatchResult:
    """Estimate and diagnostics of :func:`run_batch`."""

    estimate: gtsam.Values
    iterations: int
    initial_error: float
    final_error: float
    iteration_costs: list[float] = field(default_factory=list)
    outliers_removed: int = 0
    readmitted: int = 0
    landmarks_demoted: int = 0
    #: landmarks seated on another line after the first round (GraphBuilder.reseat_landmarks)
    landmarks_reseated: int = 0
    #: Gauss–Newton pose steps kept after the last round (``BatchConfig.pose_steps``)
    pose_steps: int = 0
    #: rounds that refined only the landmarks the gate changed (``local_round_fraction``)
    local_rounds: int = 0
    pose_covariances: dict[int, np.ndarray] = field(default_factory=dict)
    line_covariances: dict[int, np.ndarray] = field(default_factory=dict)
    seconds: float = 0.0
    marginals_seconds: float = 0.0


def active_graph(builder: GraphBuilder) -> gtsam.NonlinearFactorGraph:
    """Return the graph of every active factor record of ``builder``."""
    graph = gtsam.NonlinearFactorGraph()
    for index in builder.active_records():
        graph.add(builder.records[index].factor)
    return graph


def _line_step_bound(config: BatchConfig, lines) -> Callable[[gtsam.VectorValues],
                                                               gtsam.VectorValues]:
    """``delta -> delta`` with each line's part shortened to ``config.max_line_step``."""
    blocks = [(line_u_key(j), line_w_key(j)) for j in lines]

    def bound_step(delta: gtsam.VectorValues) -> gtsam.VectorValues:
        if config.max_line_step is None:
            return delta
        return bound_block_steps(delta, blocks, config.max_line_step)

    return bound_step


def _optimise(graph, initial, config, costs, on_iteration=None, frozen=None, frames=(),
              lines=(), error_of=None, builder=None):
    """LM (:mod:`linebackend.levenberg_marquardt`); appends the cost after every iteration."""
    pose_keys = [pose_key(f) for f in frames]
    bound_step = _line_step_bound(config, lines)
    stiff = builder is not None and builder.pixel_sigma < builder.gate_sigma

    def poses_settled(delta: gtsam.VectorValues) -> bool:
        tol = config.pose_step_tol
        return all(not delta.exists(k) or float(np.max(np.abs(delta.at(k)))) <= tol
                   for k in pose_keys)

    result = levenberg_marquardt(
        graph,
        initial,
        LMParams(
            max_iterations=config.max_iterations,
            relative_error_tol=config.relative_error_tol,
            absolute_error_tol=config.absolute_error_tol,
            lambda_schedule=config.lambda_schedule,
            diagonal_damping=config.diagonal_damping,
            stall_relative_tol=None if stiff else config.stall_relative_tol,
            rejection_lambda_floor=None if stiff else config.rejection_lambda_floor,
        ),
        on_iteration=on_iteration,
        frozen=frozen,
        step_converged=poses_settled,
        bound_step=bound_step,
        error_of=error_of,
        refine=None if builder is None or builder.pixel_sigma < builder.gate_sigma else (
            lambda values, delta: refine_moving_landmarks(builder, values, delta,
                                                          config.line_refine_step)),
    )
    costs.extend(result.costs)
    return result.values, result.iterations


def _pose_priors(builder: GraphBuilder, initial: gtsam.Values, values: gtsam.Values,
                 config: BatchConfig) -> gtsam.NonlinearFactorGraph:
    """Return the priors of ``fix_poses`` on the poses of ``values``.

    σ = ``fixed_pose_sigma`` at ``initial``'s poses; an empty graph without ``fix_poses``.
    """
    priors = gtsam.NonlinearFactorGraph()
    if config.fix_poses:
        noise = gtsam.noiseModel.Isotropic.Sigma(POSE_DOF, config.fixed_pose_sigma)
        for f in builder.frames:
            key = pose_key(f)
            if values.exists(key):
                priors.add(gtsam.PriorFactorPose3(key, initial.atPose3(key), noise))
    return priors


def _refine_locally(builder: GraphBuilder, values: gtsam.Values,
                    line_ids: list[int]) -> gtsam.Values:
    """``values`` with ``line_ids`` refined alone at its poses (a local round)."""
    refined = builder.landmarks_refined_at_poses(values, line_ids)
    return values if refined is None else refined


def _gate(
    builder: GraphBuilder, estimate: gtsam.Values, config: BatchConfig
) -> tuple[int, int, int]:
    """Apply the strict χ² gate with readmission (the iSAM2 runner's rules, via the builder)."""
    removed = readmitted = demoted = 0
    candidates = builder.active_line_observations()
    if candidates:
        chi2 = builder.whitened_chi2([(j, o) for j, o, _ in candidates], estimate)
        touched = set()
        for (line_id, _obs, index), value in zip(candidates, chi2, strict=True):
            if value > config.outlier_chi2:
                builder.remove_observation(index)
                removed += 1
                touched.add(line_id)
        for line_id in touched:
            if builder.tracks[line_id].active_count() < builder.config.triangulation.min_views:
                builder.demote_landmark(line_id, -1, TrackReason.LOST_SUPPORT)
                demoted += 1
    pairs = [(j, o) for j, o in builder.excluded_observations() if estimate.exists(line_u_key(j))]
    if pairs:
        chi2 = builder.whitened_chi2(pairs, estimate)
        for (line_id, obs), value in zip(pairs, chi2, strict=True):
            if value < config.readmit_chi2:
                builder.queue_readmission(line_id, obs)
                readmitted += 1
        builder.apply_readmissions()
    return removed, readmitted, demoted


def run_batch(
    builder: GraphBuilder,
    initial: gtsam.Values,
    config: BatchConfig = BatchConfig(),  # noqa: B008 - frozen dataclass
    on_iteration: Callable[[gtsam.Values], None] | None = None,
    after_first_round: Callable[[gtsam.Values], gtsam.Values] | None = None,
) -> BatchResult:
    """Optimise the builder's active graph from ``initial`` (see the module docstring).

    ``on_iteration(values)``, when given, is called with the estimate after every
    Levenberg–Marquardt iteration of every outlier round (for recordings).
    ``after_first_round(estimate)``, when given, runs after the first round's gate and
    returns the values of new landmarks (e.g. the last triangulation attempts at the
    converged poses, :meth:`GraphBuilder.initialise_remaining`); they join the next round.
    """
    start = time.perf_counter()
    costs: list[float] = []
    estimate = initial
    iterations = 0
    removed = readmitted = demoted = reseated = local_rounds = 0
    initial_error = None
    stiff = builder.pixel_sigma < builder.gate_sigma
    local: list[int] | None = None  # the landmarks of a local round (None: whole graph)
    for round_index in range(config.outlier_rounds + 1):
        graph = active_graph(builder)
        values = values_subset(estimate, graph.keyVector())
        priors = _pose_priors(builder, initial, values, config)
        graph.push_back(priors)
        error_of = builder.graph_error_function(priors)
        if initial_error is None:
            initial_error = error_of(values)
            costs.append(initial_error)
        if local is None:
            estimate, its = _optimise(
                graph, values, config, costs, on_iteration, builder.batch.frozen, builder.frames,
                builder.landmarks(), error_of=error_of, builder=builder)
            iterations += its
        else:
            estimate = _refine_locally(builder, values, local)
            local_rounds += 1
            costs.append(error_of(estimate))
            if on_iteration is not None:
                on_iteration(estimate)
        if round_index == config.outlier_rounds:
            break
        before = builder.active_line_records()
        r, a, d = _gate(builder, estimate, config)
        removed, readmitted, demoted = removed + r, readmitted + a, demoted + d
        added = 0
        if round_index == 0:
            # landmarks seated on wrong associations (GraphBuilder.reseat_landmarks), then the
            # new landmarks of after_first_round
            moved = builder.reseat_landmarks(estimate)
            new_values = (after_first_round(estimate) if after_first_round is not None
                          else gtsam.Values())
            reseated += len(moved)
            added = len(moved) + new_values.size()
            if added:
                estimate = gtsam.Values(estimate)
                for line_id, (direction, moment) in moved.items():
                    builder.update_line(estimate, line_id, direction, moment)
                estimate.insert(new_values)
        if r == 0 and a == 0 and added == 0:
            break
        local = (None if added or round_index == 0 or stiff
                 or config.local_round_fraction is None
                 else builder.landmarks_changed_since(before, config.local_round_fraction))
    if config.pose_steps > 0 and not config.fix_poses and not stiff:
        graph = active_graph(builder)
        error_of = builder.graph_error_function()
        estimate = values_subset(estimate, graph.keyVector())
        estimate, pose_steps = gauss_newton_pose_steps(
            builder, graph, estimate, error_of(estimate), config.pose_steps, error_of,
            _line_step_bound(config, builder.landmarks()), config.absolute_error_tol)
        if pose_steps:  # one more iteration (of the costs, and for a recording)
            iterations += 1
            costs.append(error_of(estimate))
            if on_iteration is not None:
                on_iteration(estimate)
    else:
        pose_steps = 0
    result = BatchResult(
        estimate=estimate,
        iterations=iterations,
        initial_error=float(initial_error),
        final_error=builder.graph_error_function()(estimate),  # the active graph's (no priors)
        iteration_costs=costs,
        outliers_removed=removed,
        readmitted=readmitted,
        landmarks_demoted=demoted,
        landmarks_reseated=reseated,
        pose_steps=pose_steps,
        local_rounds=local_rounds,
    )
    if config.covariances:
        t0 = time.perf_counter()
        graph = active_graph(builder)
        if config.fix_poses:
            noise = gtsam.noiseModel.Isotropic.Sigma(POSE_DOF, config.fixed_pose_sigma)
            for f in builder.frames:
                graph.add(gtsam.PriorFactorPose3(pose_key(f), initial.atPose3(pose_key(f)), noise))
        result.pose_covariances, result.line_covariances = marginal_covariances(
            graph, estimate, builder.frames, builder.landmarks(), builder.anchors
        )
        result.marginals_seconds = time.perf_counter() - t0
    result.seconds = time.perf_counter() - start
    return result


def marginal_covariances(
    graph: gtsam.NonlinearFactorGraph,
    estimate: gtsam.Values,
    frames: list[int],
    line_ids: list[int],
    anchors: dict[int, np.ndarray] | None = None,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Marginal covariances: ``{frame: 6×6}`` ([ω, v]) and ``{line: 4×4}`` ([θ, φ]).

    A line's is in the tangent of its *world* orthonormal representation: the marginal of its
    values, which hold the line anchored at ``anchors[j]`` when given
    (:attr:`linebackend.graph.GraphConfig.anchor_lines`), is mapped by
    :func:`~linebackend.geometry.world_tangent_D_anchored_tangent`.
    """
    marginals = gtsam.Marginals(graph, estimate)
    poses = {f: np.asarray(marginals.marginalCovariance(pose_key(f))) for f in frames}
    lines = {}
    for j in line_ids:
        u, w = line_u_key(j), line_w_key(j)
        keys = gtsam.KeyVector([u, w])
        joint = marginals.jointMarginalCovariance(keys)
        cov = np.empty((LINE_DOF, LINE_DOF))
        cov[:3, :3] = joint.at(u, u)
        cov[:3, 3:] = joint.at(u, w)
        cov[3:, :3] = joint.at(w, u)
        cov[3:, 3:] = joint.at(w, w)
        anchor = None if anchors is None else anchors.get(j)
        if anchor is not None:
            W = estimate.atRot2(w)  # noqa: N806
            world_D_anchored = world_tangent_D_anchored_tangent(
                estimate.atRot3(u).matrix(), (W.c(), W.s()), anchor)
            cov = world_D_anchored @ cov @ world_D_anchored.T
            cov = 0.5 * (cov + cov.T)
        lines[j] = cov
    return poses, lines
