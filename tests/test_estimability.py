"""The estimable-lines test (linebackend.estimability) and the ground-truth labels it relies on."""

import math
import time

import gtsam
import numpy as np
import pytest

from linebackend.estimability import (
    EstimabilityConfig,
    closest_point_and_jacobian,
    estimable_lines,
    observation_jacobians,
    observation_table,
    true_orthonormal,
)
from linebackend.segment_log import (
    read_groundtruth,
    read_segment_log,
    write_groundtruth,
    write_segment_log,
)
from linebackend.types import Frame, GroundTruth, PinholeCamera, SegmentLogHeader

CAMERA = PinholeCamera(width=752, height=480, fx=458.6, fy=437.3, cx=367.2, cy=248.4)


def _project(pose: gtsam.Pose3, x: np.ndarray) -> np.ndarray:
    c = np.asarray(pose.transformTo(np.asarray(x, dtype=float)))
    return np.array([CAMERA.fx * c[0] / c[2] + CAMERA.cx, CAMERA.fy * c[1] / c[2] + CAMERA.cy])


def _log(poses, lines, sigma=1.0, extra_rows=None):
    """Exact segments of every line in every pose (``extra_rows[frame]``: more (id, seg) rows)."""
    frames = []
    for index, pose in enumerate(poses):
        ids, segs = [], []
        for line_id, (p, q) in lines.items():
            ids.append(line_id)
            segs.append(np.concatenate([_project(pose, p), _project(pose, q)]))
        for line_id, seg in (extra_rows or {}).get(index, []):
            ids.append(line_id)
            segs.append(np.asarray(seg, dtype=float))
        frames.append(Frame(index, 0.1 * index, pose, None, np.array(ids, dtype=np.int64),
                            np.array(segs, dtype=float).reshape(-1, 4)))
    header = SegmentLogHeader(camera=CAMERA, pixel_sigma=sigma)
    gt = GroundTruth(poses=dict(enumerate(poses)),
                     lines={k: np.asarray(v, dtype=float) for k, v in lines.items()})
    return header, frames, gt


def _look_at(eye, target=(0.0, 0.0, 0.0)):
    up = gtsam.Point3(0.0, 0.0, 1.0)
    camera = gtsam.PinholeCameraCal3_S2.Lookat(gtsam.Point3(*eye), gtsam.Point3(*target), up,
                                               CAMERA.calibration())
    return camera.pose()


def _arc(n=8, radius=5.0, height=1.0, span_deg=90.0):
    angles = np.radians(np.linspace(-span_deg / 2, span_deg / 2, n)) - math.pi / 2
    return [_look_at((radius * math.cos(a), radius * math.sin(a), height)) for a in angles]


WIDE_LINE = {7: np.array([[-0.2, 0.1, -1.0], [0.3, -0.2, 1.2]])}  # near vertical


# -- the Jacobian ---------------------------------------------------------------------------------

def test_jacobian_matches_central_differences_of_the_endpoint_distances():
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(30):
        pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 2)
        rot_u = gtsam.Rot3.Expmap(rng.normal(size=3) + 0.5)  # away from identity
        angle = rng.uniform(0.2, 1.3)
        # a point in front of the camera and a direction: the measured segment is the projection
        # of two points near the line, so the residual is not zero
        p_c = np.array([rng.normal(), rng.normal(), rng.uniform(3.0, 6.0)])
        base = np.asarray(pose.transformFrom(p_c))
        seg = np.concatenate([_project(pose, base), _project(pose, base + rng.normal(size=3))])
        seg += rng.normal(size=4) * 3.0
        intrinsics = np.array([CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy])
        R, t = pose.rotation().matrix(), np.asarray(pose.translation())

        def err(u, a, R=R, t=t, seg=seg, intrinsics=intrinsics):
            e, _, _ = observation_jacobians(R, t, u.matrix(), [math.cos(a), math.sin(a)],
                                            intrinsics, seg)
            return e[0]

        e0, jac, degenerate = observation_jacobians(
            R, t, rot_u.matrix(), [math.cos(angle), math.sin(angle)], intrinsics, seg)
        assert not degenerate[0] and np.all(np.abs(e0) > 1e-3)
        numeric = np.zeros((2, 4))
        for i in range(3):
            step = np.zeros(3)
            step[i] = h
            numeric[:, i] = (err(rot_u.compose(gtsam.Rot3.Expmap(step)), angle)
                             - err(rot_u.compose(gtsam.Rot3.Expmap(-step)), angle)) / (2 * h)
        numeric[:, 3] = (err(rot_u, angle + h) - err(rot_u, angle - h)) / (2 * h)
        scale = max(1.0, np.abs(numeric).max())
        np.testing.assert_allclose(jac[0], numeric, atol=1e-5 * scale, rtol=1e-5)


def test_closest_point_jacobian_matches_central_differences():
    rng = np.random.default_rng(6)
    h = 1e-6
    for _ in range(20):
        rot_u = gtsam.Rot3.Expmap(rng.normal(size=3))
        angle = rng.uniform(0.1, 1.4)
        c = rng.normal(size=3) * 3

        def closest(u, a, c=c):
            return closest_point_and_jacobian(u.matrix()[None], [[math.cos(a), math.sin(a)]],
                                              c[None])[0][0]

        x, jac = closest_point_and_jacobian(rot_u.matrix()[None],
                                            [[math.cos(angle), math.sin(angle)]], c[None])
        d = rot_u.matrix()[:, 1]
        assert abs(float((x[0] - c) @ d)) < 1e-12  # x is the foot of the perpendicular from c
        numeric = np.zeros((3, 4))
        for i in range(3):
            step = np.zeros(3)
            step[i] = h
            numeric[:, i] = (closest(rot_u.compose(gtsam.Rot3.Expmap(step)), angle)
                             - closest(rot_u.compose(gtsam.Rot3.Expmap(-step)), angle)) / (2 * h)
        numeric[:, 3] = (closest(rot_u, angle + h) - closest(rot_u, angle - h)) / (2 * h)
        np.testing.assert_allclose(jac[0], numeric, atol=1e-6 * max(1.0, np.abs(numeric).max()))


def test_true_orthonormal_is_the_factor_convention():
    U, w = true_orthonormal(np.array([[[1.0, 2.0, 3.0], [2.0, 2.0, 3.0]],
                                      [[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]]]))
    # line 0: d = x, m = p × d = (0, 3, −2)
    np.testing.assert_allclose(U[0][:, 1], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(U[0][:, 0], np.array([0.0, 3.0, -2.0]) / math.sqrt(13))
    np.testing.assert_allclose(w[0], np.array([math.sqrt(13), 1.0]) / math.sqrt(14))
    # line 1 passes through the origin: w = (0, 1), U still a rotation
    np.testing.assert_allclose(w[1], [0.0, 1.0])
    np.testing.assert_allclose(U[1] @ U[1].T, np.eye(3), atol=1e-15)


# -- the test on lines ----------------------------------------------------------------------------

def test_line_parallel_to_a_straight_camera_motion_is_not_estimable():
    """Named degenerate case: every back-projection plane contains the line and the path."""
    poses = [gtsam.Pose3(gtsam.Rot3(), np.array([0.2 * i, 0.0, 0.0])) for i in range(12)]
    lines = {3: np.array([[-1.0, 1.0, 6.0], [3.0, 1.0, 6.0]])}  # parallel to x, the motion
    header, frames, gt = _log(poses, lines)
    record = estimable_lines(header, frames, gt)[3]
    assert record.n_observations == 12 and record.n_correct == 12
    assert not record.estimable
    assert record.reason is not None
    assert "ill-conditioned" in record.reason or "sigma" in record.reason


def test_line_seen_from_a_wide_baseline_is_estimable():
    header, frames, gt = _log(_arc(), WIDE_LINE)
    record = estimable_lines(header, frames, gt)[7]
    assert record.estimable and record.reason is None
    assert record.n_observations == record.n_correct == 8
    assert 0 < record.direction_sigma_deg < 1.0
    assert 0 < record.position_sigma_ratio < 0.02
    assert record.distance_m == pytest.approx(5.0, abs=1.5)


def test_sigmas_scale_linearly_with_the_pixel_sigma_and_zero_sigma_is_nominal():
    poses, lines = _arc(), WIDE_LINE
    records = {s: estimable_lines(*_log(poses, lines, sigma=s))[7] for s in (0.0, 0.5, 1.0, 2.0)}
    base = records[1.0]
    for s in (0.5, 2.0):
        assert records[s].direction_sigma_deg == pytest.approx(s * base.direction_sigma_deg,
                                                               rel=1e-9)
        assert records[s].position_sigma_ratio == pytest.approx(s * base.position_sigma_ratio,
                                                                rel=1e-9)
    assert records[0.0].direction_sigma_deg == pytest.approx(base.direction_sigma_deg, rel=1e-12)
    # a tighter threshold fails the line, the record says why
    strict = estimable_lines(*_log(poses, lines, sigma=2.0),
                             EstimabilityConfig(max_direction_sigma_deg=1e-3))[7]
    assert not strict.estimable and strict.reason.startswith("direction sigma")


def test_a_wrong_association_is_not_counted_as_correct():
    poses = _arc()
    other = np.array([[-0.5, -1.0, 1.5], [0.8, -0.7, 0.1]])  # another line, not collinear
    extra = {i: [(7, np.concatenate([_project(poses[i], other[0]),
                                     _project(poses[i], other[1])]))] for i in (2, 5)}
    header, frames, gt = _log(poses, WIDE_LINE, extra_rows=extra)
    clean = estimable_lines(*_log(poses, WIDE_LINE))[7]
    record = estimable_lines(header, frames, gt)[7]
    assert record.n_observations == 10 and record.n_correct == 8
    # the information is the correct observations' alone
    assert record.direction_sigma_deg == pytest.approx(clean.direction_sigma_deg, rel=1e-12)
    table = observation_table(header, frames, gt)
    wrong = (table.frame == 2) & (table.row == 1) | (table.frame == 5) & (table.row == 1)
    assert wrong.sum() == 2 and not table.correct[wrong].any() and table.correct[~wrong].all()


def test_few_observations_and_unobserved_lines_are_not_estimable():
    poses = _arc(n=2)
    lines = {**WIDE_LINE, 9: np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])}
    header, frames, gt = _log(poses, WIDE_LINE)
    gt = GroundTruth(poses=gt.poses, lines={k: np.asarray(v) for k, v in lines.items()})
    records = estimable_lines(header, frames, gt)
    assert set(records) == {7, 9}
    assert not records[7].estimable and records[7].reason == "2 observations < 3"
    assert records[9].n_observations == 0 and not records[9].estimable


def test_a_line_through_the_world_origin_is_estimable_in_the_camera_centred_frame():
    """At m = 0 the world-frame information is singular (a gauge of U, not of the data)."""
    lines = {7: np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])}
    log = _log(_arc(), lines)
    centred = estimable_lines(*log)[7]
    world = estimable_lines(*log, EstimabilityConfig(centre_on_cameras=False))[7]
    assert centred.estimable
    assert not world.estimable and "ill-conditioned" in world.reason


def test_simulated_log_runs_fast_and_counts_every_true_line():
    from linebackend.datasets.synthetic import ObservationConfig, simulate

    log = simulate("room", frames=20, seed=1, config=ObservationConfig(outlier_rate=0.1))
    start = time.perf_counter()
    records = estimable_lines(log.header, log.frames, log.groundtruth)
    seconds = time.perf_counter() - start
    assert set(records) == set(log.groundtruth.lines)
    n_rows = sum(len(f.track_ids) for f in log.frames)
    assert seconds < 1.0 + n_rows / 10000
    assert 0 < sum(r.estimable for r in records.values()) < len(records)
    # wrong associations (by the simulator's labels) are rarely geometrically correct (6 of
    # 102 here: segments of another line that lie within 3 px of this line's image, e.g.
    # collinear edges of the room)
    table = observation_table(log.header, log.frames, log.groundtruth)
    labels = np.array([log.groundtruth.source_line_ids[f][r]
                       for f, r in zip(table.frame, table.row, strict=True)])
    wrong = labels != table.line_ids[table.line]
    assert wrong.sum() > 10
    assert (wrong & table.correct).sum() <= 0.1 * wrong.sum()
    assert table.correct[~wrong].mean() > 0.99


# -- labels in the ground truth, file rows in the reader ------------------------------------------

def test_simulator_labels_round_trip_through_the_ground_truth_file(tmp_path):
    from linebackend.datasets.synthetic import ObservationConfig, simulate

    log = simulate("room", frames=4, seed=2,
                   config=ObservationConfig(outlier_rate=0.2, false_positives_per_frame=2.0))
    labels = log.groundtruth.source_line_ids
    assert set(labels) == {f.frame for f in log.frames}
    for frame, observed in zip(log.frames, log.observations, strict=True):
        np.testing.assert_array_equal(labels[frame.frame], observed.source_line_ids)
        assert len(labels[frame.frame]) == len(frame.track_ids)
    assert any((lab == -1).any() for lab in labels.values())
    for name in ("gt.json", "gt.json.gz"):
        write_groundtruth(tmp_path / name, log.groundtruth)
        back = read_groundtruth(tmp_path / name)
        assert set(back.source_line_ids) == set(labels)
        for frame_number, lab in labels.items():
            np.testing.assert_array_equal(back.source_line_ids[frame_number], lab)
            assert back.source_line_ids[frame_number].dtype == np.int64


def test_ground_truth_without_labels_still_reads_and_writes(tmp_path):
    gt = GroundTruth(poses={0: gtsam.Pose3()}, lines={1: np.array([[0.0, 0, 1], [1, 0, 1]])})
    write_groundtruth(tmp_path / "gt.json", gt)
    assert "source_line_ids" not in (tmp_path / "gt.json").read_text()
    assert read_groundtruth(tmp_path / "gt.json").source_line_ids is None


@pytest.mark.parametrize("fragment", [
    '"source_line_ids": {}',
    '"source_line_ids": [{"frame": 0}]',
    '"source_line_ids": [{"frame": 0, "rows": [1, -2]}]',
    '"source_line_ids": [{"frame": 0, "rows": [1.5]}]',
    '"source_line_ids": [{"frame": 0, "rows": []}, {"frame": 0, "rows": []}]',
])
def test_malformed_labels_are_input_errors(tmp_path, fragment):
    from linebackend.errors import InputError

    path = tmp_path / "gt.json"
    path.write_text('{"format": "linebackend.groundtruth", "version": 1, "poses": [], '
                    '"lines": [], ' + fragment + '}')
    with pytest.raises(InputError):
        read_groundtruth(path)


def test_reader_gives_each_kept_segment_its_file_row(tmp_path):
    pose = gtsam.Pose3()
    segments = np.array([[10, 10, 10, 10],        # zero length: skipped
                         [10, 10, 50, 60],
                         [-500, 10, 50, 60],      # outside the image: skipped
                         [100, 100, 200, 110]], dtype=float)
    frames = [Frame(0, 0.0, pose, None, np.array([1, 2, 3, 4]), segments),
              Frame(1, 0.1, pose, None, np.array([5]), segments[1:2])]
    write_segment_log(tmp_path / "log.jsonl", SegmentLogHeader(camera=CAMERA), frames)
    _, back, skipped = read_segment_log(tmp_path / "log.jsonl")
    assert skipped.total == 2
    np.testing.assert_array_equal(back[0].rows, [1, 3])
    np.testing.assert_array_equal(back[0].track_ids, [2, 4])
    np.testing.assert_array_equal(back[1].row_indices(), [0])
    assert frames[0].rows is None
    np.testing.assert_array_equal(frames[0].row_indices(), [0, 1, 2, 3])
