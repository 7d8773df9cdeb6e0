import math

import gtsam
import numpy as np
import pytest

from linebackend.evaluation import (
    evaluate,
    evaluate_map,
    line_angle_deg,
    point_line_distance,
    umeyama_alignment,
)
from linebackend.map_io import LineMap, MapLine, MapPose
from linebackend.types import GroundTruth


def _random_pose(rng):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 3)


def _gt(rng, n_poses=10, n_lines=6):
    poses = {f: _random_pose(rng) for f in range(n_poses)}
    lines = {j: rng.normal(size=(2, 3)) * 2 for j in range(n_lines)}
    return GroundTruth(poses=poses, lines=lines)


def _dm(seg):
    p, q = seg
    d = (q - p) / np.linalg.norm(q - p)
    return d, np.cross(p, d)


def test_umeyama_recovers_a_known_rigid_transform():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    R = gtsam.Rot3.Expmap(np.array([0.3, -1.0, 0.5])).matrix()
    t = np.array([1.0, -2.0, 3.0])
    al = umeyama_alignment(x, x @ R.T + t)
    assert np.allclose(al.rotation, R, atol=1e-12)
    assert np.allclose(al.translation, t, atol=1e-12)


def test_rigidly_moved_estimate_has_zero_error():
    rng = np.random.default_rng(1)
    gt = _gt(rng)
    est_T_gt = _random_pose(rng)
    poses = {f: est_T_gt.compose(p) for f, p in gt.poses.items()}
    lines = {}
    for j, seg in gt.lines.items():
        moved = np.array([est_T_gt.transformFrom(x) for x in seg])
        lines[j] = _dm(moved)
    rep = evaluate(poses, lines, gt)
    assert rep.ate_rmse_m < 1e-9
    assert rep.rpe_translation_rmse_m < 1e-9 and rep.rpe_rotation_rmse_deg < 1e-6
    assert rep.line_angle_deg_median < 1e-6 and rep.line_dist_m_p90 < 1e-9
    assert rep.lines_estimated == rep.lines_observed == 6
    assert rep.lines_estimated_fraction == 1.0


def test_ate_of_a_single_perturbed_position_matches_hand_computation():
    # Collinear-free planar grid of positions, identity rotations; one point moved by 1 m
    # along z: the best rigid fit is not identity in general, so compare with brute force.
    rng = np.random.default_rng(2)
    gt = _gt(rng, n_poses=12)
    poses = dict(gt.poses)
    poses[5] = gtsam.Pose3(
        gt.poses[5].rotation(), np.asarray(gt.poses[5].translation()) + [0, 0, 1.0]
    )
    rep = evaluate(poses, {}, gt)
    est = np.array([np.asarray(poses[f].translation()) for f in range(12)])
    tru = np.array([np.asarray(gt.poses[f].translation()) for f in range(12)])
    # brute force: the optimum is not worse than identity and not better than any
    # random rigid transform around it
    identity_rmse = math.sqrt(1.0 / 12)
    assert rep.ate_rmse_m <= identity_rmse + 1e-12
    for _ in range(200):
        R = gtsam.Rot3.Expmap(rng.normal(scale=0.05, size=3)).matrix()
        t = rng.normal(scale=0.05, size=3)
        al = umeyama_alignment(est, tru)
        other = np.sqrt(
            np.mean(np.sum(((est @ al.rotation.T + al.translation) @ R.T + t - tru) ** 2, 1))
        )
        assert rep.ate_rmse_m <= other + 1e-12
    # RPE: frames 4→5 and 5→6 each carry the 1 m error (rotated into the camera frame)
    assert rep.rpe_translation_rmse_m == pytest.approx(math.sqrt(2.0 / 11))


def test_line_metrics_against_hand_computed_values():
    gt = GroundTruth(
        poses={
            0: gtsam.Pose3(),
            1: gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])),
            2: gtsam.Pose3(gtsam.Rot3(), np.array([0, 1.0, 0])),
        },
        lines={0: np.array([[0, 0, 5.0], [2, 0, 5.0]]), 1: np.array([[0, 0, 0.0], [0, 0, 1.0]])},
    )
    # line 0 estimated 0.5 m off in y and tilted by 10° in the x-y plane
    a = math.radians(10)
    d = np.array([math.cos(a), math.sin(a), 0.0])
    p = np.array([1.0, 0.5, 5.0])  # passes above the true midpoint (1, 0, 5)
    rep = evaluate(gt.poses, {0: (d, np.cross(p, d))}, gt, observed_ids=[0, 1, 99])
    assert rep.line_angle_deg_median == pytest.approx(10.0)
    assert rep.line_dist_m_median == pytest.approx(0.5 * math.cos(a))
    assert rep.lines_estimated == 1 and rep.lines_observed == 2
    assert rep.lines_estimated_fraction == 0.5


def test_angle_is_unsigned_and_precise_near_zero():
    d = np.array([1.0, 0, 0])
    assert line_angle_deg(d, -d) == 0.0
    tiny = 1e-9
    assert line_angle_deg(d, [1.0, tiny, 0]) == pytest.approx(math.degrees(tiny), rel=1e-6)
    assert point_line_distance(np.array([0, 3.0, 0]), 2 * d, np.zeros(3)) == pytest.approx(3.0)


def test_evaluate_map_uses_the_stats_and_json_has_the_required_keys():
    rng = np.random.default_rng(3)
    gt = _gt(rng)
    lines = []
    for j in (0, 1, 2):
        d, m = _dm(gt.lines[j])
        lines.append(MapLine(j, d, m, gt.lines[j], 3, 3))
    lm = LineMap(
        poses=tuple(MapPose(f, float(f), p) for f, p in gt.poses.items()),
        lines=tuple(lines),
        stats={"observed_track_ids": [0, 1, 2, 3], "reprojection_rmse_px": 0.7},
    )
    rep = evaluate_map(lm, gt)
    js = rep.to_json()
    for key in (
        "ate_rmse_m",
        "line_angle_deg_median",
        "line_dist_m_median",
        "lines_estimated",
        "lines_observed",
    ):
        assert key in js
    assert js["lines_estimated"] == 3 and js["lines_observed"] == 4
    assert js["reprojection_rmse_px"] == 0.7
    assert js["ate_rmse_m"] < 1e-9


def test_empty_estimate_gives_nan_not_a_crash():
    rng = np.random.default_rng(4)
    gt = _gt(rng)
    rep = evaluate({}, {}, gt)
    assert math.isnan(rep.ate_rmse_m) and rep.lines_estimated == 0
    assert rep.to_json()["ate_rmse_m"] is None
