import warnings

import gtsam
import numpy as np
import pytest

from linebackend.evaluation import line_angle_deg, point_line_distance
from linebackend.geometry import orthonormal_from_plucker, plucker_from_orthonormal
from linebackend.triangulation import (
    TriangulationConfig,
    TriangulationStatus,
    backprojection_planes,
    line_errors_and_jacobian,
    line_reprojection_errors,
    line_uncertainties,
    line_uncertainty,
    linearisation_asymmetry,
    refine_line,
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
    exact = TriangulationConfig(pixel_sigma=0.05)  # data without noise: a small expected σ
    for j, (p, q) in enumerate(segments):
        res = triangulate_line(CAMERA.K, R, t, obs[:, j], exact)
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
    poses = orbit_poses(20, arc=1.2)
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


def _turning_on_the_spot():
    """Five views from one camera centre (a camera turning on the spot), one line at ~5 m."""
    centre = np.array([1.0, 2.0, 0.5])
    poses = [gtsam.Pose3(gtsam.Rot3.Yaw(0.05 * k), centre) for k in range(5)]
    # the camera looks along its z: put the line ahead of the first view's z axis
    R0 = poses[0].rotation().matrix()  # noqa: N806
    seg = np.array([[centre + R0 @ [-0.5, 0.3, 5.0], centre + R0 @ [0.6, -0.2, 5.5]]])
    obs = observe(CAMERA, poses, seg)[:, 0]
    R, t = _arrays(poses)  # noqa: N806
    return R, t, obs, centre, seg[0]


def test_a_camera_turning_on_the_spot_gives_no_line_and_no_numpy_warning():
    # Degenerate case: no baseline. Every back-projection plane holds the one centre and the
    # line, so the depth is undetermined; the line's uncertainty is infinite, and computing it
    # on a line through the centre (w2 = 0: the Jacobians overflow) warns of nothing.
    R, t, obs, centre, (p, q) = _turning_on_the_spot()  # noqa: N806
    assert np.isfinite(obs).all()
    d = (q - p) / np.linalg.norm(q - p)
    through_centre = np.cross(centre, d)  # the line through the centre, parallel to the truth
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning fails the test
        res = triangulate_line(CAMERA.K, R, t, obs)
        u = line_uncertainty(CAMERA.K, R, t, obs, d, through_centre, 1.0)
        (us,) = line_uncertainties(CAMERA.K, [R], [t], [obs], d[None], through_centre[None], 1.0)
    assert res.ok is False
    for uncertainty in (u, us):
        assert uncertainty.position_sigma_m == np.inf
        assert uncertainty.direction_sigma_deg == np.inf
        assert not np.isfinite(uncertainty.covariance).any()


def test_wrong_association_is_rejected_and_the_rest_triangulated():
    rng = np.random.default_rng(6)
    poses = orbit_poses(8)
    segments = random_segments(rng, 2)
    obs = observe(CAMERA, poses, segments, sigma=0.5, rng=rng)
    track = obs[:, 0].copy()
    track[3] = obs[3, 1]  # view 3 saw the other line
    R, t = _arrays(poses)
    res = triangulate_line(CAMERA.K, R, t, track, TriangulationConfig(pixel_sigma=0.5))
    assert res.ok, res.status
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
    no_uncertainty_gate = TriangulationConfig(
        min_depth_m=50.0, max_direction_sigma_deg=np.inf, max_position_sigma_ratio=np.inf
    )
    res = triangulate_line(CAMERA.K, R, t, obs, no_uncertainty_gate)
    assert res.status is TriangulationStatus.NEGATIVE_DEPTH
    assert res.ok is False


def test_line_jacobian_matches_numerical_derivative():
    rng = np.random.default_rng(9)
    poses = orbit_poses(4)
    (seg,) = random_segments(rng, 1)
    obs = observe(CAMERA, poses, seg[None], sigma=2.0, rng=rng)[:, 0]  # away from zero residual
    R, t = _arrays(poses)
    p, q = seg + rng.normal(scale=0.1, size=(2, 3))
    d = (q - p) / np.linalg.norm(q - p)
    rot_u, w = orthonormal_from_plucker(d, np.cross(p, d))
    e0, jac = line_errors_and_jacobian(CAMERA.K, R, t, obs, rot_u, w)
    phi = np.arctan2(w[1], w[0])
    eps = 1e-6
    for k in range(4):
        delta = np.zeros(4)
        delta[k] = eps
        u_plus = rot_u @ gtsam.Rot3.Expmap(delta[:3]).matrix()
        phi_plus = phi + delta[3]
        e1, _ = line_errors_and_jacobian(
            CAMERA.K, R, t, obs, u_plus, np.array([np.cos(phi_plus), np.sin(phi_plus)])
        )
        assert np.allclose((e1 - e0) / eps, jac[:, :, k], rtol=1e-4, atol=1e-3)
    # the same numbers as the factor's own vectorised evaluation
    e_factor, _, e_D_U, e_D_W, _ = line_reprojection_errors(
        R,
        t,
        np.broadcast_to(rot_u, (4, 3, 3)),
        np.broadcast_to(w, (4, 2)),
        np.broadcast_to([CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy], (4, 4)),
        obs,
    )
    assert np.allclose(np.abs(e_factor), np.abs(e0), rtol=1e-9)


def test_uncertainty_matches_monte_carlo():
    rng = np.random.default_rng(10)
    poses = orbit_poses(6)
    (seg,) = random_segments(rng, 1)
    obs = observe(CAMERA, poses, seg[None])[:, 0]
    R, t = _arrays(poses)
    p, q = seg
    d = (q - p) / np.linalg.norm(q - p)
    m = np.cross(p, d)
    sigma = 1.0
    unc = line_uncertainty(CAMERA.K, R, t, obs, d, m, sigma)
    angles = []
    for _ in range(300):
        noisy = obs + rng.normal(scale=sigma, size=obs.shape)
        d_hat, _ = refine_line(CAMERA.K, R, t, noisy, d, m, iterations=10)
        angles.append(np.radians(line_angle_deg(d_hat, d)))
    # the 2-D direction error: E|δ|² = trace of its covariance, between σ_max² and 2 σ_max²
    mean_square = np.mean(np.square(angles))
    sigma_max = np.radians(unc.direction_sigma_deg)
    assert 0.7 * sigma_max**2 < mean_square < 2.0 * 1.3 * sigma_max**2


# -- the gates on all the information (issue: initialisation on all the information) ----------


def test_uncertainty_gate_uses_the_information_of_all_views_not_the_solve_subsample():
    # 60 noisy views of one line on a short arc: the 20 views of the solve alone are too
    # uncertain for the gate, all 60 are not (σ ∝ 1/√n); the gate sits between the two.
    rng = np.random.default_rng(11)
    poses = orbit_poses(60, arc=0.12)
    segment = np.array([[[-0.6, 0.3, -0.4], [0.7, -0.2, 0.5]]])
    obs = observe(CAMERA, poses, segment, sigma=1.0, rng=rng)[:, 0]
    R, t = _arrays(poses)
    sub = np.arange(0, 60, 3)
    sigma_sub = line_uncertainty(CAMERA.K, R[sub], t[sub], obs[sub], *_true_line(segment[0]),
                                 1.0).direction_sigma_deg
    sigma_all = line_uncertainty(CAMERA.K, R, t, obs, *_true_line(segment[0]),
                                 1.0).direction_sigma_deg
    assert sigma_all < 0.7 * sigma_sub  # independent check of the premise: √(20/60) ≈ 0.58
    gate = TriangulationConfig(max_direction_sigma_deg=0.5 * (sigma_sub + sigma_all),
                               max_position_sigma_ratio=10.0, min_plane_angle_deg=0.0)
    alone = triangulate_line(CAMERA.K, R[sub], t[sub], obs[sub], gate)
    assert alone.status is TriangulationStatus.UNCERTAIN
    both = triangulate_line(CAMERA.K, R[sub], t[sub], obs[sub], gate, information_views=(R, t, obs))
    assert both.status is TriangulationStatus.OK
    assert both.uncertainty.direction_sigma_deg < gate.max_direction_sigma_deg


def _true_line(segment):
    p, q = segment
    d = (q - p) / np.linalg.norm(q - p)
    return d, np.cross(p, d)


def test_line_parallel_to_the_motion_is_degenerate_despite_an_apparent_plane_angle():
    # Named degenerate case: the camera drives straight along a line (with 1 px noise the
    # planes differ by several degrees, so the old 1° plane-angle gate let it through); its
    # information decides: degenerate.
    rng = np.random.default_rng(5)
    line = np.array([[0.0, 5.0, 1.5], [0.0, 40.0, 1.5]])  # parallel to the y axis
    poses = [look_at_pose([1.0, y, 1.0], [1.0, y + 10.0, 1.0]) for y in np.linspace(0, 3, 12)]
    obs = observe(CAMERA, poses, line[None], sigma=1.0, rng=rng)[:, 0]
    R, t = _arrays(poses)
    planes = backprojection_planes(CAMERA.K, R, t, obs)
    cosines = np.abs(planes[:, :3] @ planes[:, :3].T)
    assert np.degrees(np.arccos(min(1.0, cosines.min()))) > 1.0  # the plane angle is no help
    res = triangulate_line(CAMERA.K, R, t, obs, TriangulationConfig())
    assert res.status is TriangulationStatus.DEGENERATE


# -- the linearisation test of a line's uncertainty (map quality) -------------------------------


def _asymmetry_by_finite_differences(K, R, t, segments, d, m, sigmas=3.0):  # noqa: N803
    """linearisation_asymmetry, computed independently: numerical Jacobian of the endpoint
    distances (reprojection_errors_px) in the centroid-frame orthonormal tangent."""
    origin = t.mean(axis=0)
    rot_u, w = orthonormal_from_plucker(d, m - np.cross(origin, d))

    def residuals(delta):
        rot = gtsam.Rot3(rot_u).retract(delta[:3]).matrix()  # U·Exp(θ)
        c, s = np.cos(delta[3]), np.sin(delta[3])
        d2, m2 = plucker_from_orthonormal(rot, np.array([c * w[0] - s * w[1], s * w[0] + c * w[1]]))
        return reprojection_errors_px(K, R, t, segments, d2, m2 + np.cross(origin, d2)).ravel()

    h = 1e-6
    jac = np.stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(4)], axis=1)
    values, vectors = np.linalg.eigh(np.linalg.inv(jac.T @ jac))
    step = sigmas * np.sqrt(values[-1]) * vectors[:, -1]
    base = residuals(np.zeros(4)) @ residuals(np.zeros(4))
    up = residuals(step) @ residuals(step) - base
    down = residuals(-step) @ residuals(-step) - base
    return abs(up - down) / (up + down)


def test_linearisation_asymmetry_matches_finite_differences_and_is_small_when_determined():
    rng = np.random.default_rng(11)
    poses = orbit_poses(8, arc=1.0)
    segments = random_segments(rng, 6)
    obs = observe(CAMERA, poses, segments, sigma=1.0, rng=rng)
    R, t = _arrays(poses)
    for j, (p, q) in enumerate(segments):
        d, m = refine_line(CAMERA.K, R, t, obs[:, j], (q - p) / np.linalg.norm(q - p),
                           np.cross(p, (q - p) / np.linalg.norm(q - p)), iterations=10)
        ours = linearisation_asymmetry(CAMERA.K, R, t, obs[:, j], d, m)
        brute = _asymmetry_by_finite_differences(CAMERA.K, R, t, obs[:, j], d, m)
        assert ours == pytest.approx(brute, abs=1e-4)
        if line_uncertainty(CAMERA.K, R, t, obs[:, j], d, m, 1.0).direction_sigma_deg <= 2.0:
            assert ours < 0.1  # determined by the orbit: the cost is nearly quadratic
        # (one line here, σ 3.3°, has 0.61: a weak line's cost is far from quadratic)


def test_forward_corridor_lines_claiming_a_small_sigma_are_weak():
    # Named case (corridor, 15 % wrong associations, seed 0), lines seen by a forward camera
    # along the corridor that the map called good: track 52 (in the graph) 9.0° off its true
    # line claiming σ 0.29°, track 124 (line-only) 9.7° off claiming 0.72°; their asymmetry is
    # 0.95 and 0.90. (Track 60, 8.4° off claiming 0.19°, has 0.08 and stays good: not every
    # wrong line has a lopsided cost.)
    from linebackend.datasets.synthetic import ObservationConfig, simulate
    from linebackend.pipeline import refine_log

    log = simulate("corridor", frames=40, seed=0, config=ObservationConfig(outlier_rate=0.15))
    by_id = refine_log(log.header, log.frames).line_map.line_by_id()
    for track in (52, 124):
        assert track not in by_id or by_id[track].quality == "weak", track


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_view_that_sees_the_line_behind_it_is_dropped(seed):
    """Named case: a wrong association that fits the line's image — a segment on the line's
    image line beyond its vanishing point, whose rays meet the 3D line behind the camera. The
    old depth test rejected the whole track (the reference, checked; measured: one such view
    rejected a 2000-frame log's line of 183 correct views); now that view is dropped like a
    view with a large error and the line is triangulated from the others."""
    import tests._triangulation_reference as reference
    from tests._backend_scenes import project_point

    rng = np.random.default_rng(seed)
    direction = np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2])
    p0 = np.array([0.1, -0.2, 0.3])
    p, q = p0 - 0.8 * direction, p0 + 0.8 * direction
    poses = orbit_poses(12, radius=6.0, arc=0.8)
    R = np.array([pose.rotation().matrix() for pose in poses])  # noqa: N806
    t = np.array([pose.translation() for pose in poses])
    s = np.array([np.r_[project_point(CAMERA, pose, p), project_point(CAMERA, pose, q)]
                  for pose in poses]) + rng.normal(scale=0.5, size=(12, 4))
    K = CAMERA.calibration().K()  # noqa: N806
    wrong = 5
    lam = np.linspace(-40.0, 40.0, 8001)
    depth = (p0 + lam[:, None] * direction - t[wrong]) @ R[wrong][:, 2]
    behind = lam[depth < -1.0]
    near = behind[np.argmin(np.abs(behind))]
    ends = [p0 + near * direction, p0 + (near + np.sign(near)) * direction]
    camera_points = [R[wrong].T @ (x - t[wrong]) for x in ends]
    assert all(x[2] < 0 for x in camera_points)  # precondition: both behind camera `wrong`
    s[wrong] = np.concatenate([(K @ (x / x[2]))[:2] for x in camera_points])
    assert reference.triangulate_line(K, R, t, s).status.value == "negative_depth"
    result = triangulate_line(K, R, t, s)
    assert result.status is TriangulationStatus.OK
    assert not result.inliers[wrong] and result.inliers.sum() == 11
    assert line_angle_deg(result.direction, direction) < 0.5
