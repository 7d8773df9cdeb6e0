"""Landmarks refined alone at fixed poses (linebackend.line_refinement, the final LM's refine step).

Independent references: GTSAM's own robust losses and ``Rot3.Expmap``; the GTSAM error of the
line factors (the cost may never rise); the simulator's true lines (a landmark turned off its
line comes back to it at the true poses).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.evaluation import line_angle_deg, point_line_distance
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import GraphBuilder, refine_moving_landmarks
from linebackend.levenberg_marquardt import LMParams, levenberg_marquardt
from linebackend.line_refinement import Loss, exp_so3, row_losses


def test_exp_so3_is_gtsams_expmap():
    rng = np.random.default_rng(0)
    vectors = np.concatenate([rng.normal(size=(20, 3)), 1e-7 * rng.normal(size=(5, 3)),
                              np.zeros((1, 3)), [[np.pi - 1e-3, 0.0, 0.0]]])
    ours = exp_so3(vectors)
    for vector, matrix in zip(vectors, ours, strict=True):
        np.testing.assert_allclose(matrix, gtsam.Rot3.Expmap(vector).matrix(), atol=1e-14)


@pytest.mark.parametrize("loss, estimator", [
    (Loss.HUBER, gtsam.noiseModel.mEstimator.Huber.Create(2.45)),
    (Loss.CAUCHY, gtsam.noiseModel.mEstimator.Cauchy.Create(2.45)),
])
def test_row_losses_are_gtsams(loss, estimator):
    r = np.array([0.0, 0.3, 1.0, 2.44, 2.46, 5.0, 80.0])
    values, weights = row_losses(r, loss, 2.45)
    np.testing.assert_allclose(values, [estimator.loss(x) for x in r], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(weights, [estimator.weight(x) for x in r], rtol=1e-12)


@pytest.fixture(scope="module")
def room():
    """A room log (σ = 1 px, 5 % wrong associations) built at its true poses."""
    log = simulate("room", frames=40, seed=3,
                   config=ObservationConfig(pixel_sigma=1.0, outlier_rate=0.05))
    builder = GraphBuilder(log.header)
    values = gtsam.Values()
    for frame in log.frames:
        increment = builder.add_frame(frame, values)
        for key in increment.values.keys():
            symbol = chr(gtsam.Symbol(key).chr())
            if symbol == "x":
                values.insert(key, log.groundtruth.poses[frame.frame])
            elif not values.exists(key):
                copy = (increment.values.atRot3 if symbol == "u" else increment.values.atRot2)
                values.insert(key, copy(key))
    return log, builder, values


def _turned(builder, values, line_id, degrees):
    """``values`` with landmark ``line_id`` turned by ``degrees`` about its closest point."""
    out = gtsam.Values(values)
    d, m = builder.line_from_values(line_id, values)
    p0 = np.cross(d, m)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    d_turned = gtsam.Rot3.AxisAngle(axis, np.radians(degrees)).matrix() @ d
    U, W = builder.line_values(line_id, d_turned, np.cross(p0, d_turned))  # noqa: N806
    out.update(line_u_key(line_id), U)
    out.update(line_w_key(line_id), W)
    return out


def _line_factors_error(builder, values, line_id):
    """GTSAM's error of the landmark's active line factors (the robust noise model's loss)."""
    return sum(builder.records[record].factor.error(values)
               for _, _, record in builder.active_line_observations(lines=[line_id]))


def _gtsam_optimum(builder, values, line_id):
    """The landmark's optimum by GTSAM's own LM, its poses held by ``NonlinearEqualityPose3``."""
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    for _, _, record in builder.active_line_observations(lines=[line_id]):
        factor = builder.records[record].factor
        graph.add(factor)
        for key in factor.keys():
            if not initial.exists(key):
                if chr(gtsam.Symbol(key).chr()) == "x":
                    initial.insert(key, values.atPose3(key))
                    graph.add(gtsam.NonlinearEqualityPose3(key, values.atPose3(key)))
                elif chr(gtsam.Symbol(key).chr()) == "u":
                    initial.insert(key, values.atRot3(key))
                else:
                    initial.insert(key, values.atRot2(key))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def test_turned_landmarks_return_to_their_optimum_and_true_lines(room):
    log, builder, values = room
    chosen = [j for j in builder.landmarks()
              if len(builder.active_line_observations(lines=[j])) >= 8][:6]
    assert len(chosen) == 6
    turned = values
    for degrees, line_id in zip((3.0, -5.0, 8.0, 2.0, -10.0, 4.0), chosen, strict=True):
        turned = _turned(builder, turned, line_id, degrees)
    refined = builder.refine_landmarks_at_poses(turned, chosen)
    assert set(refined) == set(chosen)
    for line_id in chosen:
        U, W = refined[line_id]  # noqa: N806
        after = gtsam.Values(turned)
        after.update(line_u_key(line_id), U)
        after.update(line_w_key(line_id), W)
        d, m = builder.line_from_values(line_id, after)
        d_ref, m_ref = builder.line_from_values(line_id, _gtsam_optimum(builder, turned, line_id))
        p, q = log.groundtruth.lines[line_id]
        assert line_angle_deg(d, d_ref) < 0.01
        assert point_line_distance(0.5 * (p + q), d, m) == pytest.approx(
            point_line_distance(0.5 * (p + q), d_ref, m_ref), abs=1e-3)
        # and near the truth (8+ views at σ = 1 px: the optimum itself is up to ~2° off)
        assert line_angle_deg(d, q - p) < 3.0
        assert point_line_distance(0.5 * (p + q), d, m) < 0.1
        # GTSAM's own error of the landmark's factors went down
        assert _line_factors_error(builder, after, line_id) < _line_factors_error(
            builder, turned, line_id)


def test_refine_moving_landmarks_leaves_the_rest_bit_for_bit(room):
    _, builder, values = room
    line_id = builder.landmarks()[0]
    turned = _turned(builder, values, line_id, 6.0)
    delta = turned.zeroVectors()
    assert refine_moving_landmarks(builder, turned, delta, 0.01) is None  # nothing moved
    moved = gtsam.VectorValues()
    for key in turned.keys():
        step = delta.at(key)
        moved.insert(key, np.array([0.02, 0.0, 0.0]) if key == line_u_key(line_id) else step)
    delta = moved
    assert refine_moving_landmarks(builder, turned, delta, None) is None  # off
    out = refine_moving_landmarks(builder, turned, delta, 0.01)
    assert out is not None
    for key in turned.keys():
        symbol = chr(gtsam.Symbol(key).chr())
        if key in (line_u_key(line_id), line_w_key(line_id)):
            continue
        if symbol == "x":
            assert out.atPose3(key).equals(turned.atPose3(key), 0.0)
        elif symbol == "u":
            assert out.atRot3(key).equals(turned.atRot3(key), 0.0)
        else:
            assert out.atRot2(key).equals(turned.atRot2(key), 0.0)
    graph = gtsam.NonlinearFactorGraph()
    for record in builder.active_records():
        graph.add(builder.records[record].factor)
    assert graph.error(out) < graph.error(turned)
    assert not out.atRot3(line_u_key(line_id)).equals(turned.atRot3(line_u_key(line_id)), 0.0)
    assert out.atPose3(pose_key(0)).equals(turned.atPose3(pose_key(0)), 0.0)


def _pose_prior_problem():
    key = pose_key(0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    initial = gtsam.Values()
    initial.insert(key, gtsam.Pose3(gtsam.Rot3.Rodrigues(0.3, -0.2, 0.1), [1.0, 2.0, -1.0]))
    return key, graph, initial


def test_lm_keeps_a_refine_step_only_when_it_does_not_raise_the_cost():
    key, graph, initial = _pose_prior_problem()
    plain = levenberg_marquardt(graph, initial, LMParams())
    params = LMParams(refine_below_fidelity=10.0)  # a refine after every step

    def worse(values, delta):  # noqa: ARG001
        out = gtsam.Values(values)
        out.update(key, gtsam.Pose3(gtsam.Rot3(), [5.0, 5.0, 5.0]))
        return out

    result = levenberg_marquardt(graph, initial, params, refine=worse)
    assert result.refined == 0
    assert result.values.atPose3(key).equals(plain.values.atPose3(key), 1e-12)

    def to_optimum(values, delta):  # noqa: ARG001
        out = gtsam.Values(values)
        out.update(key, gtsam.Pose3())
        return out

    result = levenberg_marquardt(graph, initial, params, refine=to_optimum)
    assert result.refined >= 1
    assert result.error == pytest.approx(0.0, abs=1e-20)
    # the default calls it only after poorly modelled steps: none on this quadratic problem
    assert levenberg_marquardt(graph, initial, LMParams(), refine=to_optimum).refined == 0


def _forward_along_a_line(seed: int = 0):
    """44 frames driving 4.5 m nearly along a 0.86 m line 1.6 m aside (4° off the motion).

    The geometry of the growing warehouse's line 181 (500 frames): every view nearly coplanar
    with the line, σ = 0.8 px. Returns the builder (every frame added, true poses), the values
    and the true line (d, m).
    """
    from linebackend.types import Frame, PinholeCamera, SegmentLogHeader

    rng = np.random.default_rng(seed)
    camera = PinholeCamera(width=640, height=480, fx=500.0, fy=500.0, cx=319.5, cy=239.5)
    header = SegmentLogHeader(camera=camera, pixel_sigma=0.8,
                              odometry_sigma=(0.01, 0.01, 0.01, 0.05, 0.05, 0.05))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])  # noqa: N806
    p, q = np.array([11.0, 3.5, 1.37]), np.array([11.0, 2.64, 1.37])
    world_R_camera = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])  # looking along −y
    builder = GraphBuilder(header)
    values = gtsam.Values()
    previous = None
    for frame, y in enumerate(np.linspace(8.9, 5.4, 44)):
        centre = np.array([9.4 + 0.07 * (8.9 - y), y, 1.55 + 0.02 * rng.normal()])
        pose = gtsam.Pose3(gtsam.Rot3(world_R_camera), centre)
        pixels = []
        for point in (p, q):
            x = K @ (world_R_camera.T @ (point - centre))
            pixels.extend(x[:2] / x[2] + rng.normal(0.0, 0.8, 2))
        odometry = None if previous is None else previous.between(pose)
        builder.add_frame(Frame(frame, float(frame), pose, odometry, np.array([7]),
                                np.array([pixels])), values)
        values.insert(pose_key(frame), pose)
        previous = pose
    d = (q - p) / np.linalg.norm(q - p)
    return builder, values, (d, np.cross(p, d))


@pytest.mark.parametrize("degrees", [-21.0, 21.0, 30.0])
def test_a_line_only_estimate_that_leaves_views_out_moves_to_a_line_that_explains_them(degrees):
    from linebackend.triangulation import reprojection_errors_px

    builder, values, (d_true, m_true) = _forward_along_a_line()
    track = builder.tracks[7]
    R, t, segments = builder.views(track, range(len(track)), values)  # noqa: N806
    # a line in a wrong valley: the true line turned about the normal of the views' plane
    p0 = np.cross(d_true, m_true)
    centroid = t.mean(axis=0)
    closest = p0 + ((centroid - p0) @ d_true) * d_true
    normal = np.cross(d_true, centroid - closest)
    normal /= np.linalg.norm(normal)
    d_wrong = gtsam.Rot3.AxisAngle(normal, np.radians(degrees)).matrix() @ d_true
    m_wrong = np.cross(closest, d_wrong)
    gate = builder.config.triangulation.max_reprojection_px
    fits = np.abs(reprojection_errors_px(builder.K, R, t, segments, d_wrong, m_wrong)).max(axis=1)
    wrong_inliers = [int(k) for k in np.flatnonzero(fits <= gate)]
    assert 3 <= len(wrong_inliers) < len(track) - 2
    d, m, inliers = builder._best_basin(track, R, t, segments, d_wrong, m_wrong, wrong_inliers,
                                        values)
    # checked independently of the rule: every view now within the gate
    fits = np.abs(reprojection_errors_px(builder.K, R, t, segments, d, m)).max(axis=1)
    assert sorted(inliers) == [int(k) for k in np.flatnonzero(fits <= gate)]
    assert len(inliers) == len(track)


def test_lines_refined_together_are_each_line_refined_alone_bit_for_bit(room):
    """The lines are independent problems: refined together (the rows of the lines still
    iterating evaluated, the others' results final), each gives the bits it gives alone."""
    from linebackend.line_refinement import refine_lines_at_fixed_cameras

    _, builder, values = room
    turned = values
    chosen = [j for j in builder.landmarks()
              if len(builder.active_line_observations(lines=[j])) >= 8][:8]
    for degrees, line_id in zip((3.0, -5.0, 8.0, 2.0, -10.0, 4.0, 0.5, 12.0), chosen,
                                strict=True):
        turned = _turned(builder, turned, line_id, degrees)
    rows = [(j, record) for j in chosen for _, _, record in
            builder.active_line_observations(lines=[j])]
    frames = np.array([builder.records[r].frame for _, r in rows])
    poses = np.array([turned.atPose3(pose_key(int(f))).matrix() for f in frames])
    line_index = np.array([chosen.index(j) for j, _ in rows])
    anchors = np.array([builder.anchor_of(j) for j in chosen]).reshape(-1, 3)
    U0 = np.array([turned.atRot3(line_u_key(j)).matrix() for j in chosen])  # noqa: N806
    w0 = np.array([(turned.atRot2(line_w_key(j)).c(), turned.atRot2(line_w_key(j)).s())
                   for j in chosen])
    segments = builder._rec_segment.view[np.array([r for _, r in rows])]
    R, t = poses[:, :3, :3], poses[:, :3, 3] - anchors[line_index]  # noqa: N806
    together = refine_lines_at_fixed_cameras(R, t, U0, w0, builder._intrinsics, segments,
                                             line_index, builder.pixel_sigma)
    assert len(set(together.steps.tolist())) > 1  # the lines stop after different steps
    for i in range(len(chosen)):
        mine = line_index == i
        alone = refine_lines_at_fixed_cameras(R[mine], t[mine], U0[i:i + 1], w0[i:i + 1],
                                              builder._intrinsics, segments[mine],
                                              np.zeros(int(mine.sum()), np.int64),
                                              builder.pixel_sigma)
        assert np.array_equal(alone.U[0], together.U[i])
        assert np.array_equal(alone.w[0], together.w[i])
        assert alone.cost_after[0] == together.cost_after[i]
        assert alone.steps[0] == together.steps[i]
        assert together.cost_after[i] <= together.cost_before[i]
