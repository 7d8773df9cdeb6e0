import numpy as np
import pytest

from linebackend.evaluation import line_angle_deg, point_line_distance
from linebackend.triangulation import (
    TriangulationConfig,
    TriangulationStatus,
    backprojection_planes,
    reprojection_errors_px,
    triangulate_line,
)
from tests._backend_scenes import CAMERA, look_at_pose, observe, orbit_poses, random_segments


def _arrays(poses):
    return (
        np.array([p.rotation().matrix() for p in poses]),
        np.array([np.asarray(p.translation()) for p in poses]),
    )


def test_planes_contain_the_true_segment_and_the_camera_centre():
    rng = np.random.default_rng(1)
    poses = orbit_poses(4)
    segments = random_segments(rng, 3)
    obs = observe(CAMERA, poses, segments)
    R, t = _arrays(poses)
    for j, (p, q) in enumerate(segments):
        planes = backprojection_planes(CAMERA.K, R, t, obs[:, j])
        # every camera's plane contains the segment and its own centre
        assert np.allclose(planes[:, :3] @ p + planes[:, 3], 0, atol=1e-9)
        assert np.allclose(planes[:, :3] @ q + planes[:, 3], 0, atol=1e-9)
        assert np.allclose(np.einsum("ni,ni->n", planes[:, :3], t) + planes[:, 3], 0, atol=1e-9)


def test_noise_free_triangulation_recovers_the_true_line():
    rng = np.random.default_rng(2)
    poses = orbit_poses(5)
    segments = random_segments(rng, 10)
    obs = observe(CAMERA, poses, segments)
    R, t = _arrays(poses)
    for j, (p, q) in enumerate(segments):
        res = triangulate_line(CAMERA.K, R, t, obs[:, j])
        assert res.status is TriangulationStatus.OK
        assert line_angle_deg(res.direction, q - p) < 1e-7
        assert point_line_distance(p, res.direction, res.moment) < 1e-8
        assert point_line_distance(q, res.direction, res.moment) < 1e-8
        # m = p × d with |d| = 1
        assert np.isclose(np.linalg.norm(res.direction), 1.0)
        assert np.allclose(res.moment, np.cross(p, res.direction), atol=1e-8)
        # the extent spans exactly the true segment (every view sees the whole of it)
        ext = res.extent_world
        assert min(np.linalg.norm(ext[0] - p), np.linalg.norm(ext[0] - q)) < 1e-7
        assert min(np.linalg.norm(ext[1] - p), np.linalg.norm(ext[1] - q)) < 1e-7
        assert np.all(res.errors_px < 1e-6)


def test_reprojection_errors_match_brute_force_point_to_line_distances():
    rng = np.random.default_rng(3)
    poses = orbit_poses(3)
    (p, q), (p2, q2) = random_segments(rng, 2)
    R, t = _arrays(poses)
    obs = observe(CAMERA, poses, np.array([[p2, q2]]))[:, 0]
    d = (q - p) / np.linalg.norm(q - p)
    errors = reprojection_errors_px(CAMERA.K, R, t, obs, d, np.cross(p, d))
    from tests._backend_scenes import project_point

    for i, pose in enumerate(poses):
        a, b = project_point(CAMERA, pose, p), project_point(CAMERA, pose, q)
        normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        for k, x in enumerate((obs[i, :2], obs[i, 2:])):
            assert abs(errors[i, k]) == pytest.approx(abs(normal @ (x - a)), rel=1e-9)


def test_noisy_triangulation_is_close():
    rng = np.random.default_rng(4)
    poses = orbit_poses(8)
    segments = random_segments(rng, 10)
    obs = observe(CAMERA, poses, segments, sigma=1.0, rng=rng)
    R, t = _arrays(poses)
    for j, (p, q) in enumerate(segments):
        res = triangulate_line(CAMERA.K, R, t, obs[:, j])
        assert res.ok, res.status
        assert line_angle_deg(res.direction, q - p) < 5.0
        assert point_line_distance(0.5 * (p + q), res.direction, res.moment) < 0.2


def test_too_few_views_waits():
    rng = np.random.default_rng(5)
    poses = orbit_poses(2)
    (seg,) = random_segments(rng, 1)
    obs = observe(CAMERA, poses, seg[None])[:, 0]
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, obs)
    assert res.status is TriangulationStatus.TOO_FEW_VIEWS
    assert res.ok is False


def test_line_parallel_to_forward_motion_fails_the_angle_gate():
    # Degenerate case: camera moving along x, line parallel to x: all planes coincide.
    poses = [look_at_pose([k * 0.5, 0, 0], [k * 0.5 + 10, 0, 0]) for k in range(10)]
    seg = np.array([[[8.0, 1.0, -1.0], [20.0, 1.0, -1.0]]])
    obs = observe(CAMERA, poses, seg)[:, 0]
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, obs)
    assert res.status is TriangulationStatus.SMALL_ANGLE
    assert res.max_plane_angle_deg < 1e-3


def test_wrong_association_is_rejected_and_the_rest_triangulated():
    rng = np.random.default_rng(6)
    poses = orbit_poses(8)
    segments = random_segments(rng, 2)
    obs = observe(CAMERA, poses, segments, sigma=0.5, rng=rng)
    track = obs[:, 0].copy()
    track[3] = obs[3, 1]  # view 3 saw the other line
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, track)
    assert res.ok
    assert not res.inliers[3] and res.inliers.sum() == 7
    p, q = segments[0]
    assert line_angle_deg(res.direction, q - p) < 2.0


def test_too_many_wrong_associations_fail():
    rng = np.random.default_rng(7)
    poses = orbit_poses(6)
    segments = random_segments(rng, 2)
    obs = observe(CAMERA, poses, segments)
    track = obs[:, 0].copy()
    track[[1, 3, 5]] = obs[[1, 3, 5], 1]
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, track)
    assert res.status in (TriangulationStatus.LARGE_ERROR, TriangulationStatus.SMALL_ANGLE)


def test_line_behind_the_cameras_fails_the_depth_gate():
    # Mirror the segment through the camera centres: same image lines, negative depth.
    rng = np.random.default_rng(8)
    poses = orbit_poses(5, radius=6.0, arc=0.3)
    (seg,) = random_segments(rng, 1, size=0.5)
    obs = observe(CAMERA, poses, seg[None])[:, 0]
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, obs, TriangulationConfig(min_depth_m=50.0))
    assert res.status is TriangulationStatus.NEGATIVE_DEPTH
    assert res.ok is False
