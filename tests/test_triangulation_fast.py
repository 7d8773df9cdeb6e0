"""The sped-up linebackend.triangulation gives the numbers of the previous implementation.

``tests/_triangulation_reference.py`` is a verbatim copy of triangulation.py before the speed
work. Every public function (and the private helpers the benchmark times) is compared on
random inputs, on real tracks of a simulated log and on named degenerate cases: the results
must be bit-identical (NaN where the reference gives NaN, the same exceptions). Bit-identical
rather than close, because the Gauss–Newton accept/reject test of ``refine_line`` amplifies
last-bit differences (up to ~1e-8 measured) and the gates of ``triangulate_line`` compare them.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import numpy as np
import pytest

import linebackend.triangulation as new
import tests._triangulation_reference as ref
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.geometry import orthonormal_from_plucker
from tests._backend_scenes import CAMERA, look_at_pose, observe, orbit_poses, random_segments


def _flat(value):
    if isinstance(value, (tuple, list)):
        return [x for v in value for x in _flat(v)]
    if isinstance(value, enum.Enum):
        return [value.value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [x for f in dataclasses.fields(value) for x in _flat(getattr(value, f.name))]
    return [value]


def assert_same(a, b):
    """Bit-identical results (the same NaN pattern; enums by value)."""
    fa, fb = _flat(a), _flat(b)
    assert len(fa) == len(fb)
    for x, y in zip(fa, fb):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            assert x.shape == y.shape and x.dtype == y.dtype
            assert np.array_equal(x, y, equal_nan=True), (x, y)
        elif isinstance(x, float) and isinstance(y, float):
            assert x == y or (np.isnan(x) and np.isnan(y)), (x, y)
        else:
            assert x == y, (x, y)


def call_both(name, *args, **kwargs):
    """Call the reference and the new function; compare results or exceptions."""
    outcomes = []
    for module in (ref, new):
        try:
            outcomes.append(("ok", getattr(module, name)(*args, **kwargs)))
        except (ValueError, np.linalg.LinAlgError) as exc:
            outcomes.append((type(exc).__name__, str(exc)))
    assert outcomes[0][0] == outcomes[1][0], outcomes
    assert_same(outcomes[0][1], outcomes[1][1])
    return outcomes[1][1] if outcomes[1][0] == "ok" else None


#: (reference status NEGATIVE_DEPTH, new status) pairs seen: the depth test's change
DEPTH_CHANGES: list[tuple[str, str]] = []


def call_triangulate(K, R, t, s, config=None, **kwargs):  # noqa: N803
    """``triangulate_line`` bit for bit as the reference, except where the reference failed the
    depth test (then the whole track): since then a view whose endpoint ray, at least
    ``min_depth_ray_angle_deg`` off the line, meets it behind the camera is dropped within the
    rejection budget. There the new result is checked on its own: its inliers fit and see the
    line in front, and at most the budget is out."""
    args = (K, R, t, s) if config is None else (K, R, t, s, config)
    expected = ref.triangulate_line(*args, **kwargs)
    got = new.triangulate_line(*args, **kwargs)
    if expected.status is not ref.TriangulationStatus.NEGATIVE_DEPTH:
        assert_same(expected, got)
        return got
    DEPTH_CHANGES.append((expected.status.value, got.status.value))
    config = config or new.TriangulationConfig()
    if got.status is not new.TriangulationStatus.OK:
        # rejected all the same, or by another gate after dropping views: the line may differ
        return got
    n = len(s)
    inliers = got.inliers
    assert n - inliers.sum() <= int(np.floor(config.max_rejected_fraction * n))
    R_in, t_in, s_in = np.asarray(R)[inliers], np.asarray(t)[inliers], np.asarray(s)[inliers]  # noqa: N806
    errors = ref.reprojection_errors_px(K, R_in, t_in, s_in, got.direction, got.moment)
    assert np.max(errors) <= config.max_reprojection_px
    _, depths = ref.endpoint_points_on_line(K, R_in, t_in, s_in, got.direction, got.moment)
    assert np.all(depths >= config.min_depth_m)  # every inlier sees the line in front
    return got


def _arrays(poses):
    return (
        np.array([p.rotation().matrix() for p in poses]),
        np.array([np.asarray(p.translation()) for p in poses]),
    )


@functools.cache
def _log_tracks(frames=50):
    """Per track of a simulated warehouse log (5 % outliers): rotations, centres, segments."""
    log = simulate("warehouse", frames=frames, seed=3, config=ObservationConfig(outlier_rate=0.05))
    views: dict[int, list] = {}
    for frame in log.frames:
        pose = frame.world_T_camera
        R, t = pose.rotation().matrix(), np.asarray(pose.translation())  # noqa: N806
        for track_id, segment in zip(frame.track_ids, frame.segments_px):
            if track_id >= 0:
                views.setdefault(int(track_id), []).append((R, t, segment))
    K = log.header.camera.K  # noqa: N806
    tracks = []
    for track_id in sorted(views):
        rows = views[track_id]
        if len(rows) >= 2:
            tracks.append(tuple(np.array([r[k] for r in rows]) for k in range(3)))
    return K, tracks


def _random_scene(rng, n_views, K=CAMERA.K):  # noqa: N803
    poses = orbit_poses(n_views, radius=rng.uniform(3, 8), arc=rng.uniform(0.05, 1.5))
    segments = random_segments(rng, 4)
    obs = observe(CAMERA, poses, segments) + rng.normal(0, rng.choice([0.0, 0.5, 2.0]),
                                                         (n_views, 4, 4))
    R, t = _arrays(poses)  # noqa: N806
    return K, R, t, obs, segments


GATES = [
    ref.TriangulationConfig(),
    ref.TriangulationConfig(pixel_sigma=0.05, refine_iterations=5),
    ref.TriangulationConfig(refine_iterations=0),
    ref.TriangulationConfig(min_views=2, max_reprojection_px=2.0, max_rejected_fraction=0.5),
]


def _configs():
    return [new.TriangulationConfig(**dataclasses.asdict(g)) for g in GATES]


def test_triangulate_line_and_consensus_on_real_tracks():
    K, tracks = _log_tracks()  # noqa: N806
    statuses = set()
    for k, (R, t, s) in enumerate(tracks):  # noqa: N806
        solve = np.unique(np.linspace(0, len(s) - 1, min(len(s), 25)).round().astype(int))
        for config in _configs()[: 2 if k % 3 else 4]:
            for precheck in (True, False):
                res = call_triangulate(K, R[solve], t[solve], s[solve], config,
                                information_views=(R, t, s), precheck=precheck)
                statuses.add(res.status)
            call_triangulate(K, R, t, s, config)
        frames = np.arange(len(s)) // 2
        call_both("consensus_inliers", K, R, t, s, new.TriangulationConfig(), frames)
        call_both("consensus_inliers", K, R, t, s, new.TriangulationConfig(), None, 5)
    # the log exercises several gates
    assert {new.TriangulationStatus.OK, new.TriangulationStatus.LARGE_ERROR} <= statuses
    assert len(statuses) >= 4


def test_primitives_on_real_tracks_and_their_lines():
    K, tracks = _log_tracks()  # noqa: N806
    for R, t, s in tracks[::2]:  # noqa: N806
        call_both("backprojection_planes", K, R, t, s)
        planes = new.backprojection_planes(K, R, t, s)
        if not np.all(np.isfinite(planes)):
            continue
        call_both("line_from_planes_svd", planes)
        call_both("max_plane_angle_deg", planes[:, :3])
        centre = t.mean(axis=0)
        d, m = call_both("_conditioned_line", planes, centre, 2.5)
        if not np.all(np.isfinite(d)):
            continue
        call_both("reprojection_errors_px", K, R, t, s, d, m)
        call_both("endpoint_points_on_line", K, R, t, s, d, m)
        for iterations in (0, 1, 3, 8):
            call_both("refine_line", K, R, t, s, d, m, iterations)
        call_both("line_uncertainty", K, R, t, s, d, m, 1.0)
        rot_u, w = orthonormal_from_plucker(d, m - np.cross(t.mean(axis=0), d), klein_tol=1e-6)
        call_both("line_errors_and_jacobian", K, R, t - t.mean(axis=0), s, rot_u, w)


@pytest.mark.parametrize("seed", range(16))
def test_random_scenes(seed):
    rng = np.random.default_rng(seed)
    n_views = int(rng.integers(2, 40))
    K = CAMERA.K.copy()  # noqa: N806
    if seed % 3 == 0:  # another pinhole, principal point beyond the focal length (pivoting)
        K = np.array([[rng.uniform(100, 900), 0, rng.uniform(50, 1200)],  # noqa: N806
                      [0, rng.uniform(100, 900), rng.uniform(50, 900)], [0, 0, 1.0]])
    _, R, t, obs, segments = _random_scene(rng, n_views, K)  # noqa: N806
    obs = obs.copy()
    outliers = rng.random(n_views) < 0.15
    obs[outliers] += rng.normal(0, 40, (int(outliers.sum()), 4, 4))
    for j, (p, q) in enumerate(segments):
        s = obs[:, j]
        d = (q - p) / np.linalg.norm(q - p)
        m = np.cross(p, d)
        for config in _configs():
            call_triangulate(K, R, t, s, config)
            call_triangulate(K, R[: max(2, n_views // 2)], t[: max(2, n_views // 2)],
                      s[: max(2, n_views // 2)], config, information_views=(R, t, s))
        call_both("consensus_inliers", K, R, t, s)
        call_both("reprojection_errors_px", K, R, t, s, d, m)
        call_both("endpoint_points_on_line", K, R, t, s, d, m)
        call_both("refine_line", K, R, t, s, d + rng.normal(0, 0.05, 3), m, 5)
        call_both("line_uncertainty", K, R, t, s, d, m, 0.7)
        call_both("backprojection_planes", K, R, t, s)
        rot_u, w = orthonormal_from_plucker(d, m)
        call_both("line_errors_and_jacobian", K, R, t, s, rot_u, w)
        call_both("_cross", t, d)
        call_both("_cross", d, m)
        call_both("_cross", t, t[::-1])


def _scene(n_views=6, seed=0):
    rng = np.random.default_rng(seed)
    poses = orbit_poses(n_views)
    R, t = _arrays(poses)  # noqa: N806
    return rng, poses, R, t


def test_degenerate_line_through_a_camera_centre():
    _, poses, R, t = _scene()  # noqa: N806
    target = np.zeros(3)
    d = (target - t[0]) / np.linalg.norm(target - t[0])
    p, q = t[0] + 1.0 * d, t[0] + 4.0 * d  # the line through camera 0's centre
    obs = observe(CAMERA, poses, np.array([[p, q]]))[:, 0]
    m = np.cross(p, d)
    for config in _configs():
        call_triangulate(CAMERA.K, R, t, obs, config)
    call_both("consensus_inliers", CAMERA.K, R, t, obs)
    call_both("backprojection_planes", CAMERA.K, R, t, obs)
    call_both("reprojection_errors_px", CAMERA.K, R, t, obs, d, m)
    call_both("endpoint_points_on_line", CAMERA.K, R, t, obs, d, m)
    call_both("line_uncertainty", CAMERA.K, R, t, obs, d, m, 1.0)
    call_both("refine_line", CAMERA.K, R, t, obs, d, m, 3)
    # a line through the centroid of the camera centres: w = (0, 1) in the centroid frame
    c = t.mean(axis=0)
    call_both("line_uncertainty", CAMERA.K, R, t, obs, d, np.cross(c, d), 1.0)
    call_both("refine_line", CAMERA.K, R, t, obs, d, np.cross(c, d), 3)


def test_degenerate_line_parallel_to_the_motion():
    direction = np.array([1.0, 0.0, 0.0])
    poses = [look_at_pose(np.array([x, -4.0, 0.0]), np.array([x, 0.0, 0.0])) for x in
             np.linspace(-1, 1, 7)]
    R, t = _arrays(poses)  # noqa: N806
    p, q = np.array([-3.0, -4.0, 1.0]), np.array([3.0, -4.0, 1.0])  # parallel to the path
    p, q = p + np.array([0, 8.0, 0]), q + np.array([0, 8.0, 0])
    obs = observe(CAMERA, poses, np.array([[p, q]]))[:, 0]
    for config in _configs():
        res = call_triangulate(CAMERA.K, R, t, obs, config)
        assert res.status is not new.TriangulationStatus.OK
    m = np.cross(p, direction)
    call_both("line_uncertainty", CAMERA.K, R, t, obs, direction, m, 1.0)
    call_both("refine_line", CAMERA.K, R, t, obs, direction, m, 3)
    call_both("consensus_inliers", CAMERA.K, R, t, obs)


def test_min_views_and_too_few_views():
    rng, poses, R, t = _scene(n_views=3, seed=4)  # noqa: N806
    segments = random_segments(rng, 3)
    obs = observe(CAMERA, poses, segments)
    for j in range(3):
        for config in _configs():
            call_triangulate(CAMERA.K, R, t, obs[:, j], config)  # n = min_views
            call_triangulate(CAMERA.K, R[:2], t[:2], obs[:2, j], config)
            call_triangulate(CAMERA.K, R[:1], t[:1], obs[:1, j], config)
        call_both("consensus_inliers", CAMERA.K, R[:1], t[:1], obs[:1, j])
        call_both("consensus_inliers", CAMERA.K, R[:2], t[:2], obs[:2, j])


def test_zero_length_and_nan_segments():
    rng, poses, R, t = _scene(n_views=5, seed=5)  # noqa: N806
    (p, q), = random_segments(rng, 1)
    obs = observe(CAMERA, poses, np.array([[p, q]]))[:, 0].copy()
    d = (q - p) / np.linalg.norm(q - p)
    m = np.cross(p, d)
    zero = obs.copy()
    zero[1, 2:] = zero[1, :2]  # one zero-length segment
    all_zero = obs.copy()
    all_zero[:, 2:] = all_zero[:, :2]
    nan = obs.copy()
    nan[2, 1] = np.nan
    for s in (zero, all_zero, nan):
        for config in _configs():
            call_triangulate(CAMERA.K, R, t, s, config)
        call_both("consensus_inliers", CAMERA.K, R, t, s)
        call_both("backprojection_planes", CAMERA.K, R, t, s)
        call_both("reprojection_errors_px", CAMERA.K, R, t, s, d, m)
        call_both("endpoint_points_on_line", CAMERA.K, R, t, s, d, m)
        call_both("line_uncertainty", CAMERA.K, R, t, s, d, m, 1.0)
        call_both("refine_line", CAMERA.K, R, t, s, d, m, 3)
        rot_u, w = orthonormal_from_plucker(d, m)
        call_both("line_errors_and_jacobian", CAMERA.K, R, t, s, rot_u, w)
    # planes of coincident endpoints are NaN/zero: the same pattern
    planes_ref = ref.backprojection_planes(CAMERA.K, R, t, all_zero)
    assert not np.all(np.isfinite(planes_ref)) or np.allclose(planes_ref, 0)


def test_invalid_lines_raise_the_same_errors():
    _, poses, R, t = _scene(n_views=4, seed=6)  # noqa: N806
    s = np.tile([100.0, 100.0, 300.0, 200.0], (4, 1))
    d = np.array([1.0, 0.0, 0.0])
    call_both("line_uncertainty", CAMERA.K, R, t, s, np.zeros(3), np.ones(3), 1.0)  # zero d
    call_both("line_uncertainty", CAMERA.K, R, t, s, d, np.array([1.0, 1.0, 0.0]), 1.0)  # Klein
    call_both("refine_line", CAMERA.K, R, t, s, d, np.array([1.0, 1.0, 0.0]), 3)
    call_both("line_from_planes_svd", np.array([[1.0, 0, 0, 1.0], [1.0, 0, 0, 2.0]]))
    # lists rather than arrays
    call_both("reprojection_errors_px", CAMERA.K, R, t, s.tolist(), d.tolist(), [0.0, 1.0, 0.0])
    call_both("_cross", [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    call_both("_cross", np.ones((2, 5, 3)), np.arange(3.0))
