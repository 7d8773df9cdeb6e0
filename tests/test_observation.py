"""The LSD-style observation model, checked against independent computations.

Independent references: projections with ``gtsam.PinholeCameraCal3_S2``; image lines as
``K^-T (P1 × P2)`` of two camera-frame points; visibility by brute-force sampling along each 3D
segment.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from linebackend.datasets.observation import (
    ObservationConfig,
    clip_to_image,
    project_segments,
)
from linebackend.datasets.synthetic import simulate
from linebackend.types import EUROC_LIKE_CAMERA, UNASSOCIATED_TRACK_ID

CAMERA = EUROC_LIKE_CAMERA
W, H = CAMERA.width, CAMERA.height


def image_line(world_T_camera: gtsam.Pose3, endpoints_world: np.ndarray) -> np.ndarray:
    """Homogeneous image line of a 3D line, normalised so that l·[u, v, 1] is a distance."""
    p_cam = world_T_camera.transformTo(endpoints_world[0])
    q_cam = world_T_camera.transformTo(endpoints_world[1])
    line = np.linalg.inv(CAMERA.K).T @ np.cross(p_cam, q_cam)
    return line / np.hypot(line[0], line[1])


def endpoint_distances(log, frame_index, ids=None):
    """Signed distances of both endpoints of each row to the projected line of its id."""
    frame = log.frames[frame_index]
    pose = log.groundtruth.poses[frame_index]
    ids = frame.track_ids if ids is None else ids
    out = []
    for line_id, seg in zip(ids, frame.segments_px, strict=True):
        if line_id < 0:
            continue
        line = image_line(pose, log.groundtruth.lines[int(line_id)])
        out.append([line @ [seg[0], seg[1], 1.0], line @ [seg[2], seg[3], 1.0]])
    return np.array(out).reshape(-1, 2)


def brute_force_visible_lengths(scene, pose, near_m=0.1, samples=4001):
    """Length of the in-image part of each segment's projection, by dense sampling."""
    camera = gtsam.PinholeCameraCal3_S2(pose, CAMERA.calibration())
    t = np.linspace(0.0, 1.0, samples)[:, None]
    lengths = {}
    for line_id, (p, q) in zip(scene.line_ids, scene.segments_world, strict=True):
        points = p + t * (q - p)
        depth = np.array([pose.transformTo(x)[2] for x in points[:: samples // 400]])
        if depth.max() < near_m:
            continue
        pts = points + 0.0
        cam_pts = (pts - pose.translation()) @ pose.rotation().matrix()
        front = cam_pts[:, 2] >= near_m
        if not front.any():
            continue
        uv = CAMERA.K @ cam_pts[front].T
        uv = (uv[:2] / uv[2]).T
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        if inside.sum() < 2:
            continue
        kept = uv[inside]
        # spot-check one point against gtsam's own projection
        idx = np.flatnonzero(front)[np.flatnonzero(inside)[0]]
        np.testing.assert_allclose(camera.project(pts[idx]), kept[0], atol=1e-6)
        lengths[int(line_id)] = float(np.linalg.norm(kept[-1] - kept[0]))
    return lengths


def test_clip_to_image_matches_sampling():
    rng = np.random.default_rng(0)
    segments = rng.uniform([-300, -300, -300, -300], [1000, 800, 1000, 800], size=(300, 4))
    clipped, keep = clip_to_image(segments, W, H)
    t = np.linspace(0, 1, 20001)[:, None]
    for seg, out, k in zip(segments, clipped, keep, strict=True):
        pts = seg[:2] + t * (seg[2:] - seg[:2])
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
        if inside.sum() < 2:
            assert not k or np.hypot(*(out[2:] - out[:2])) < 0.2
            continue
        assert k
        first, last = pts[inside][0], pts[inside][-1]
        step = np.hypot(*(seg[2:] - seg[:2])) / 20000
        assert np.linalg.norm(out[:2] - first) <= step + 1e-9
        assert np.linalg.norm(out[2:] - last) <= step + 1e-9


def test_project_segments_matches_gtsam_camera():
    rng = np.random.default_rng(1)
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.2), np.array([0.5, -0.2, 1.0]))
    camera = gtsam.PinholeCameraCal3_S2(pose, CAMERA.calibration())
    # points well in front of the camera and inside the image: no clipping
    depth = rng.uniform(2.0, 8.0, size=(50, 2))
    uv = rng.uniform([50, 50], [W - 50, H - 50], size=(50, 2, 2))
    xy = (uv - [CAMERA.cx, CAMERA.cy]) / [CAMERA.fx, CAMERA.fy] * depth[..., None]
    cam_pts = np.concatenate([xy, depth[..., None]], axis=-1)
    world = np.array([[pose.transformFrom(p) for p in seg] for seg in cam_pts])
    indices, projected = project_segments(world, pose, CAMERA)
    assert list(indices) == list(range(50))
    for seg, out in zip(world, projected, strict=True):
        np.testing.assert_allclose(out[:2], camera.project(seg[0]), atol=1e-9)
        np.testing.assert_allclose(out[2:], camera.project(seg[1]), atol=1e-9)


def test_near_plane_clipping_of_a_segment_through_the_camera():
    # degenerate case: a segment from behind the camera to in front of it
    pose = gtsam.Pose3(gtsam.Rot3(), np.zeros(3))
    world = np.array([[[0.3, 0.2, -2.0], [0.3, 0.2, 4.0]], [[0.0, 0.0, -3.0], [1.0, 1.0, -1.0]]])
    indices, projected = project_segments(world, pose, CAMERA, near_m=0.5)
    assert list(indices) == [0]  # the second one is entirely behind
    line = image_line(pose, world[0])
    for u, v in projected[0].reshape(2, 2):
        assert abs(line @ [u, v, 1.0]) < 1e-9
    # the near end is the projection of the point where the segment crosses z = 0.5
    near_uv = CAMERA.K @ np.array([0.3, 0.2, 0.5])
    far_uv = CAMERA.K @ np.array([0.3, 0.2, 4.0])
    np.testing.assert_allclose(projected[0][:2], near_uv[:2] / near_uv[2], atol=1e-9)
    np.testing.assert_allclose(projected[0][2:], far_uv[:2] / far_uv[2], atol=1e-9)
    # closer to the camera the same segment leaves the image: the end is on the border
    _, projected = project_segments(world, pose, CAMERA, near_m=0.2)
    assert projected[0][1] == H - 1
    assert abs(line @ [projected[0][0], projected[0][1], 1.0]) < 1e-9


@pytest.fixture(scope="module")
def noise_free_room():
    return simulate("room", frames=30, seed=3, config=ObservationConfig.noise_free())


def test_noise_free_segments_lie_on_the_projected_true_line(noise_free_room):
    log = noise_free_room
    worst = 0.0
    for k in range(len(log.frames)):
        d = endpoint_distances(log, k)
        assert len(d) > 10
        worst = max(worst, float(np.abs(d).max()))
    assert worst < 1e-9
    assert all(np.all(f.track_ids >= 0) for f in log.frames)


def test_noise_free_detects_exactly_the_visible_lines(noise_free_room):
    log = noise_free_room
    min_length = ObservationConfig().min_length_px
    for k in (0, 11, 23):
        lengths = brute_force_visible_lengths(log.scene, log.groundtruth.poses[k])
        expected = {i for i, length in lengths.items() if length >= min_length + 0.5}
        borderline = {i for i, length in lengths.items() if abs(length - min_length) < 0.5}
        detected = set(log.frames[k].track_ids.tolist())
        assert expected - borderline <= detected
        assert detected - borderline <= expected
        # one segment per line, with the brute-force length
        assert len(detected) == len(log.frames[k].track_ids)
        for line_id, seg in zip(log.frames[k].track_ids, log.frames[k].segments_px, strict=True):
            assert abs(np.hypot(*(seg[2:] - seg[:2])) - lengths[int(line_id)]) < 0.5


def test_pixel_sigma_is_recovered_from_the_data():
    sigma = 1.5
    config = ObservationConfig.noise_free(pixel_sigma=sigma)
    log = simulate("clutter", frames=40, seed=4, config=config)
    d = np.concatenate([endpoint_distances(log, k) for k in range(len(log.frames))]).ravel()
    assert len(d) > 2000
    estimate = float(np.sqrt(np.mean(d**2)))
    # relative standard error of an RMS estimate: 1/sqrt(2n)
    assert abs(estimate - sigma) < 4 * sigma / math.sqrt(2 * len(d)) + 0.02
    assert abs(float(np.mean(d))) < 0.1


def test_miss_rate_and_outlier_rate_and_false_positives():
    config = ObservationConfig.noise_free(
        miss_rate=0.3, outlier_rate=0.2, false_positives_per_frame=3.0
    )
    log = simulate("clutter", frames=40, seed=5, config=config)
    visible = sum(len(o.visible_line_ids) for o in log.observations)
    associated = wrong = unassociated = 0
    for k, frame in enumerate(log.frames):
        pose = log.groundtruth.poses[k]
        for line_id, seg in zip(frame.track_ids, frame.segments_px, strict=True):
            if line_id == UNASSOCIATED_TRACK_ID:
                unassociated += 1
                continue
            associated += 1
            line = image_line(pose, log.groundtruth.lines[int(line_id)])
            if max(abs(line @ [seg[0], seg[1], 1]), abs(line @ [seg[2], seg[3], 1])) > 1e-6:
                wrong += 1
    detected = associated  # no fragmentation: one segment per detected line
    miss = 1.0 - detected / visible
    assert abs(miss - 0.3) < 3 * math.sqrt(0.3 * 0.7 / visible) + 0.01
    outlier = wrong / associated
    assert abs(outlier - 0.2) < 3 * math.sqrt(0.2 * 0.8 / associated) + 0.01
    per_frame = unassociated / len(log.frames)
    assert 2.2 < per_frame < 3.6  # Poisson(3), a few lost to clipping and the minimum length
    assert log.stats.wrong_associations == wrong


def test_default_config_respects_minimum_length_and_image():
    log = simulate("room", frames=40, seed=6, config=ObservationConfig(extension_px=8.0))
    config = ObservationConfig()
    for frame in log.frames:
        seg = frame.segments_px
        assert np.all(
            np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) >= config.min_length_px
        )
        assert np.all(seg[:, [0, 2]] >= 0) and np.all(seg[:, [0, 2]] <= W - 1)
        assert np.all(seg[:, [1, 3]] >= 0) and np.all(seg[:, [1, 3]] <= H - 1)
        assert np.all(np.isfinite(seg))


def test_fragmentation_keeps_id_and_line():
    config = ObservationConfig.noise_free(fragment_rate=1.0, max_fragments=3, min_length_px=5.0)
    log = simulate("room", frames=10, seed=7, config=config)
    pieces_per_line = []
    for k, frame in enumerate(log.frames):
        ids, counts = np.unique(frame.track_ids, return_counts=True)
        pieces_per_line.extend(counts.tolist())
        assert np.abs(endpoint_distances(log, k)).max() < 1e-9
    assert np.mean(pieces_per_line) > 1.8
    assert max(pieces_per_line) <= 3


def test_truncation_only_shortens():
    base = simulate("room", frames=10, seed=8, config=ObservationConfig.noise_free())
    config = ObservationConfig.noise_free(truncation_px=6.0)
    log = simulate("room", frames=10, seed=8, config=config)
    shortened = 0
    for a, b in zip(base.frames, log.frames, strict=True):
        full = {int(i): s for i, s in zip(a.track_ids, a.segments_px, strict=True)}
        for line_id, seg in zip(b.track_ids, b.segments_px, strict=True):
            ref = full[int(line_id)]
            length_ref = np.hypot(*(ref[2:] - ref[:2]))
            length = np.hypot(*(seg[2:] - seg[:2]))
            assert length <= length_ref + 1e-9
            assert length >= length_ref - 12.0 - 1e-9
            shortened += length < length_ref - 1e-6
    assert shortened > 100


@pytest.mark.parametrize(
    "bad",
    [
        {"miss_rate": 1.5},
        {"outlier_rate": -0.1},
        {"pixel_sigma": float("nan")},
        {"min_length_px": -1.0},
        {"max_fragments": 1},
        {"odometry_sigma": (0.1,) * 5},
        {"near_m": 0.0},
    ],
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        ObservationConfig(**bad)
