import json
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
from linebackend.types import Frame, GroundTruth, PinholeCamera, SegmentLogHeader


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


# -- estimable coverage, endpoints, extents and outliers (evaluate_map with the log) ---------------

CAMERA = PinholeCamera(width=752, height=480, fx=458.6, fy=457.3, cx=367.2, cy=248.4)
TRUE_LINES = {
    0: np.array([[-0.2, 0.1, -1.0], [0.3, -0.2, 1.2]]),  # seen everywhere: estimable, mapped
    1: np.array([[1.0, 0.5, -1.0], [1.2, 0.4, 1.2]]),  # seen everywhere: estimable, not mapped
    2: np.array([[-0.8, 0.3, -1.0], [-0.8, 0.3, 1.0]]),  # seen twice: not estimable, mapped weak
}


def _look_at(eye):
    camera = gtsam.PinholeCameraCal3_S2.Lookat(gtsam.Point3(*eye), gtsam.Point3(0.0, 0.0, 0.0),
                                               gtsam.Point3(0.0, 0.0, 1.0), CAMERA.calibration())
    return camera.pose()


def _segment(pose, line_id):
    def project(x):
        c = np.asarray(pose.transformTo(np.asarray(x, dtype=float)))
        return [CAMERA.fx * c[0] / c[2] + CAMERA.cx, CAMERA.fy * c[1] / c[2] + CAMERA.cy]

    p, q = TRUE_LINES[line_id]
    return project(p) + project(q)


def _with_quality(line, quality):
    try:
        return MapLine(line.id, line.direction, line.moment, line.endpoints_world,
                       line.observations, line.inliers, quality=quality)
    except TypeError:  # a map_io without quality flags
        object.__setattr__(line, "quality", quality)
        return line


def _outlier_scene(labels=True, removed=((1, 1),), inseparable=False):
    """8 views on an arc; rows (track id, label): see the test for what each frame holds."""
    angles = np.radians(np.linspace(-45.0, 45.0, 8)) - math.pi / 2
    poses = {i: _look_at((5 * math.cos(a), 5 * math.sin(a), 1.0)) for i, a in enumerate(angles)}
    frames, source = [], {}
    for i, pose in poses.items():
        rows = []  # (track id, label, segment)
        if i == 1:
            rows.append((-1, -1, [10.0, 10.0, 10.0, 10.0]))  # zero length: the reader skips it
        rows += [(0, 0, _segment(pose, 0)), (1, 1, _segment(pose, 1))]
        if i in (0, 1):
            rows.append((2, 2, _segment(pose, 2)))
        if i == 0:
            rows.append((0, 1, _segment(pose, 1)))  # wrong association on a mapped line: kept
        if i == 3:
            rows.append((1, 0, _segment(pose, 0)))  # wrong association on an unmapped line
        if inseparable and i == 5:  # labelled line 1, but the segment lies on line 0
            rows.append((0, 1, _segment(pose, 0)))
        rows.append((-1, -1, [5.0, 400.0, 80.0, 420.0]))  # clutter, not associated
        frames.append(Frame(i, 0.1 * i, pose, None, np.array([r[0] for r in rows]),
                            np.array([r[2] for r in rows], dtype=float)))
        source[i] = np.array([r[1] for r in rows], dtype=np.int64)
    header = SegmentLogHeader(camera=CAMERA, pixel_sigma=1.0)
    gt = GroundTruth(poses=poses, lines=TRUE_LINES, source_line_ids=source if labels else None)

    def extent(line_id, stretch):
        p, q = TRUE_LINES[line_id]
        u = (q - p) / np.linalg.norm(q - p)
        return np.array([p - stretch * u, q + stretch * u])

    map_lines = []
    for line_id, stretch in ((0, 0.1), (2, 2.0)):  # line 2 (length 2 m) mapped 3x too long
        d, m = _dm(TRUE_LINES[line_id])
        line = MapLine(line_id, d, m, extent(line_id, stretch), 8, 8)
        map_lines.append(_with_quality(line, "weak" if line_id == 2 else "good"))
    stats = {"observed_track_ids": [0, 1, 2]}
    if removed is not None:
        stats["removed_observations"] = [list(pair) for pair in removed]
    line_map = LineMap(poses=tuple(MapPose(f, 0.1 * f, p) for f, p in poses.items()),
                       lines=tuple(map_lines), stats=stats)
    return header, frames, gt, line_map


def test_estimable_coverage_endpoints_extents_and_outliers_of_a_hand_made_map():
    header, frames, gt, line_map = _outlier_scene()
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.estimable_lines == 2  # lines 0 and 1; line 2 has 2 observations
    assert rep.estimable_mapped == 1 and rep.estimable_coverage == 0.5
    assert rep.mapped_not_estimable == 1 and rep.mapped_not_estimable_flagged_weak == 1
    assert rep.line_angle_deg_median_estimable < 1e-6
    assert rep.line_dist_m_median_estimable < 1e-9
    # line 0's extent is 0.1 m longer at each end; line 2's 2 m at each end
    assert rep.endpoint_error_m_median_estimable == pytest.approx(0.1)
    assert rep.endpoint_error_m_median == pytest.approx(0.5 * (0.1 + 2.0))
    assert rep.max_extent_excess_m == pytest.approx(6.0 - (1.5 * 2.0 + 0.3))
    # two wrong associations: (0, 3) on mapped line 0 is kept, (3, 2) on unmapped line 1 is out
    assert rep.wrong_associations == 2
    assert rep.wrong_associations_out == 0.5
    # correct observations of mapped lines: 8 of line 0 and 2 of line 2; (1, 1) was removed
    assert rep.correct_observations_removed == pytest.approx(0.1)
    js = rep.to_json()
    assert js["estimable_coverage"] == 0.5 and js["wrong_associations"] == 2


def test_a_wrong_association_on_its_line_projection_is_not_separable():
    # Frame 5 gets a segment labelled line 1 that lies exactly on line 0's projection, with
    # track id 0: wrong by the label, but nothing in the data tells it from line 0's own.
    header, frames, gt, line_map = _outlier_scene(inseparable=True)
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.wrong_associations == 3 and rep.wrong_associations_out == pytest.approx(1 / 3)
    # separable: (0, 3) on mapped line 0, kept; (3, 2) on unmapped line 1, out
    assert rep.wrong_associations_separable == 2
    assert rep.separable_wrong_associations_out == 0.5
    # without it both wrong associations of the scene are separable
    header, frames, gt, line_map = _outlier_scene()
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.wrong_associations_separable == 2 and rep.separable_wrong_associations_out == 0.5
    header, frames, gt, line_map = _outlier_scene(labels=False)
    unlabelled = evaluate_map(line_map, gt, log=(header, frames))
    assert unlabelled.wrong_associations_separable is None
    assert math.isnan(unlabelled.separable_wrong_associations_out)


def test_removed_wrong_association_counts_as_out_and_no_log_means_no_values():
    header, frames, gt, line_map = _outlier_scene(removed=((0, 3),))
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.wrong_associations_out == 1.0 and rep.correct_observations_removed == 0.0
    bare = evaluate_map(line_map, gt)
    js = bare.to_json()
    for key in ("estimable_lines", "estimable_mapped", "estimable_coverage",
                "mapped_not_estimable", "mapped_not_estimable_flagged_weak",
                "line_angle_deg_median_estimable", "line_dist_m_median_estimable",
                "endpoint_error_m_median_estimable", "wrong_associations",
                "wrong_associations_out", "correct_observations_removed"):
        assert js[key] is None, key
    # the map-only metrics do not need the log
    assert js["max_extent_excess_m"] == pytest.approx(2.7)


def test_without_labels_or_removed_list_the_outlier_metrics_degrade_gracefully():
    header, frames, gt, line_map = _outlier_scene(labels=False)
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.wrong_associations is None and math.isnan(rep.wrong_associations_out)
    # "correct" is then the geometric test: the same 10 observations here
    assert rep.correct_observations_removed == pytest.approx(0.1)
    assert rep.estimable_coverage == 0.5
    header, frames, gt, line_map = _outlier_scene(removed=None)
    rep = evaluate_map(line_map, gt, log=(header, frames))
    assert rep.correct_observations_removed == 0.0 and rep.wrong_associations_out == 0.5


def test_labels_must_cover_the_log():
    header, frames, gt, line_map = _outlier_scene()
    short = GroundTruth(poses=gt.poses, lines=gt.lines,
                        source_line_ids={f: v[:1] for f, v in gt.source_line_ids.items()})
    with pytest.raises(ValueError, match="source_line_ids"):
        evaluate_map(line_map, short, log=(header, frames))


def test_evaluate_command_with_the_log_reads_file_rows(tmp_path, capsys):
    """Through files the zero-length row of frame 1 is skipped: rows keep their file index."""
    from linebackend.cli import main
    from linebackend.map_io import write_map
    from linebackend.segment_log import write_groundtruth, write_segment_log

    header, frames, gt, line_map = _outlier_scene()
    write_segment_log(tmp_path / "log.jsonl", header, frames)
    write_groundtruth(tmp_path / "gt.json", gt)
    write_map(tmp_path / "map.json", line_map)
    args = ["evaluate", str(tmp_path / "map.json"), "--gt", str(tmp_path / "gt.json")]
    assert main([*args, "--log", str(tmp_path / "log.jsonl"), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    expected = evaluate_map(line_map, gt, log=(header, frames)).to_json()
    for key in ("estimable_coverage", "wrong_associations", "wrong_associations_out",
                "correct_observations_removed", "mapped_not_estimable"):
        assert js[key] == expected[key], key
    assert js["correct_observations_removed"] == pytest.approx(0.1)
    assert main([*args, "--log", str(tmp_path / "log.jsonl")]) == 0
    table = capsys.readouterr().out
    assert "estimable coverage" in table and "0.500" in table
    assert main(args) == 0
    assert "estimable coverage" not in capsys.readouterr().out
