"""Scenes, trajectories, odometry and simulate(): sizes, motion, noise, determinism."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
import pytest

from linebackend.datasets.observation import ObservationConfig, visible_projections
from linebackend.datasets.scenes import (
    SCENES,
    WAREHOUSE_STEP_M,
    build_scene,
    scene_size_for_frames,
    unoccluded_parts,
    warehouse_blocks_for_frames,
    warehouse_tour_length,
)
from linebackend.datasets.synthetic import (
    DEFAULT_POSE_SIGMA,
    PoseGuesses,
    SyntheticLog,
    _visible_scene,
    simulate,
)
from linebackend.datasets.trajectories import TRAJECTORIES, build_trajectory
from linebackend.segment_log import write_groundtruth, write_segment_log
from linebackend.types import EUROC_LIKE_CAMERA


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scene_is_well_formed_and_scales(name):
    sizes = {}
    for size in (60, 2000):
        scene = build_scene(name, size, np.random.default_rng(0))
        assert scene.segments_world.shape == (len(scene), 2, 3)
        assert len(np.unique(scene.line_ids)) == len(scene) and scene.line_ids.min() >= 0
        assert np.all(np.isfinite(scene.segments_world))
        lengths = np.linalg.norm(scene.segments_world[:, 1] - scene.segments_world[:, 0], axis=1)
        assert lengths.min() > 0.05
        assert np.all(scene.free_space_min < scene.free_space_max)
        assert scene.default_trajectory in TRAJECTORIES
        sizes[size] = len(scene)
    assert sizes[60] < 250  # tens of lines for a small scene
    assert 0.7 * 2000 < sizes[2000] < 1.3 * 2000


def test_unknown_names_list_the_known_ones():
    with pytest.raises(KeyError, match="corridor"):
        build_scene("cathedral")
    scene = build_scene("room")
    with pytest.raises(KeyError, match="lawnmower"):
        build_trajectory("spiral", scene, 10)


def heading_and_axes(poses):
    positions = np.array([p.translation() for p in poses])
    forward = np.array([p.rotation().matrix()[:, 2] for p in poses])
    down = np.array([p.rotation().matrix()[:, 1] for p in poses])
    return positions, forward, down


@pytest.mark.parametrize("scene_name", sorted(SCENES))
@pytest.mark.parametrize("trajectory_name", sorted(TRAJECTORIES))
def test_trajectory_stays_in_free_space_and_looks_ahead(scene_name, trajectory_name):
    scene = build_scene(scene_name)
    poses = build_trajectory(trajectory_name, scene, 80)
    assert len(poses) == 80
    positions, forward, down = heading_and_axes(poses)
    assert np.all(positions >= scene.free_space_min - 1e-9)
    assert np.all(positions <= scene.free_space_max + 1e-9)
    # nearly level: the camera's y axis points (almost) down, the optical axis almost horizontal
    assert np.all(down[:, 2] < -math.cos(math.radians(15)))
    assert np.all(np.abs(forward[:, 2]) < math.sin(math.radians(15)))
    if trajectory_name != "sweep":
        motion = np.diff(positions, axis=0)
        motion[:, 2] = 0.0
        motion /= np.linalg.norm(motion, axis=1, keepdims=True)
        cosines = np.sum(motion * forward[:-1], axis=1) / np.linalg.norm(forward[:-1], axis=1)
        assert np.median(cosines) > math.cos(math.radians(15))


def test_sweep_is_rotation_dominant_and_loop_closes():
    scene = build_scene("room")
    poses = build_trajectory("sweep", scene, 60)
    positions, forward, _ = heading_and_axes(poses)
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert yaw[-1] - yaw[0] > math.radians(330)
    assert np.ptp(positions[:, :2], axis=0).max() < 0.35
    loop = build_trajectory("loop", scene, 60)
    start, end = loop[0].translation(), loop[-1].translation()
    step = np.linalg.norm(loop[1].translation() - start)
    assert np.linalg.norm(end - start) < 1.5 * step


def test_forward_in_corridor_moves_along_the_long_edges():
    scene = build_scene("corridor")
    poses = build_trajectory("forward", scene, 50)
    travel = poses[-1].translation() - poses[0].translation()
    assert abs(travel[0]) > 10 * abs(travel[1])
    directions = scene.segments_world[:, 1] - scene.segments_world[:, 0]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    parallel = np.abs(directions[:, 0]) > 0.999
    assert parallel.sum() > 0.2 * len(scene)  # many lines parallel to the motion


@pytest.fixture(scope="module")
def standard_log() -> SyntheticLog:
    return simulate("room", seed=0)


def test_standard_log_has_about_60_visible_lines(standard_log):
    log = standard_log
    assert len(log.frames) == 100
    print(f"room/loop: mean visible lines per frame {log.mean_visible_lines:.1f}")
    assert 45 <= log.mean_visible_lines <= 80
    # co-visibility is local: a line is seen in a minority of the frames on average
    seen = np.zeros(len(log.scene))
    index = {int(i): k for k, i in enumerate(log.scene.line_ids)}
    for obs in log.observations:
        seen[[index[int(i)] for i in obs.visible_line_ids]] += 1
    assert seen.mean() / len(log.frames) < 0.3
    assert np.mean([len(o.visible_line_ids) for o in log.observations]) < 0.4 * len(log.scene)


def test_standard_simulation_is_fast():
    # A guard against gross slowdowns only (speed is measured by scripts/, not by timed tests):
    # 100 frames took 2-5.5 s on this shared machine depending on its load; 4 s failed a
    # clean-clone CI run while nothing else ran.
    start = time.perf_counter()
    simulate("room", frames=100, seed=1)
    assert time.perf_counter() - start < 20.0


def test_frames_carry_dead_reckoned_guesses(standard_log):
    log = standard_log
    frames = log.frames
    assert frames[0].previous_T_current is None
    assert frames[0].world_T_camera.equals(log.groundtruth.poses[0], 1e-12)
    guess = log.groundtruth.poses[0]
    for frame in frames[1:]:
        assert frame.previous_T_current is not None
        guess = guess.compose(frame.previous_T_current)
        np.testing.assert_allclose(frame.world_T_camera.matrix(), guess.matrix(), atol=1e-9)
    # the guesses drift: the last one is off the truth by more than one step's noise
    drift = np.linalg.norm(
        frames[-1].world_T_camera.translation() - log.groundtruth.poses[99].translation()
    )
    assert drift > 0.02
    assert [f.frame for f in frames] == list(range(100))
    assert all(b.stamp > a.stamp for a, b in zip(frames, frames[1:]))


def test_odometry_noise_has_the_configured_sigma():
    sigma = np.array([0.004, 0.002, 0.003, 0.02, 0.01, 0.015])
    config = ObservationConfig(odometry_sigma=tuple(sigma))
    log = simulate("clutter", frames=400, seed=9, config=config, scene_size=20)
    poses = log.groundtruth.poses
    errors = []
    for k in range(1, len(log.frames)):
        true_rel = poses[k - 1].between(poses[k])
        errors.append(gtsam.Pose3.Logmap(true_rel.between(log.frames[k].previous_T_current)))
    errors = np.array(errors)
    estimate = errors.std(axis=0)
    np.testing.assert_allclose(estimate, sigma, rtol=0.15)
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * sigma / math.sqrt(len(errors)))


def test_noise_free_odometry_is_exact():
    log = simulate("corridor", frames=30, seed=2, config=ObservationConfig.noise_free())
    for k, frame in enumerate(log.frames):
        np.testing.assert_allclose(
            frame.world_T_camera.matrix(), log.groundtruth.poses[k].matrix(), atol=1e-9
        )
    assert log.header.pixel_sigma == 0.0 and log.header.odometry_sigma == (0.0,) * 6


def test_simulation_is_reproducible_byte_for_byte(tmp_path):
    config = ObservationConfig(outlier_rate=0.1)
    paths = []
    for run in range(2):
        log = simulate("street", "lawnmower", frames=20, seed=11, config=config, scene_size=300)
        out = tmp_path / f"run{run}.jsonl.gz"
        gt = tmp_path / f"gt{run}.json"
        write_segment_log(out, log.header, log.frames)
        write_groundtruth(gt, log.groundtruth)
        paths.append((out, gt))
    assert paths[0][0].read_bytes() == paths[1][0].read_bytes()
    assert paths[0][1].read_bytes() == paths[1][1].read_bytes()
    other = simulate("street", "lawnmower", frames=20, seed=12, config=config, scene_size=300)
    write_segment_log(tmp_path / "other.jsonl.gz", other.header, other.frames)
    assert (tmp_path / "other.jsonl.gz").read_bytes() != paths[0][0].read_bytes()


def test_observation_knobs_leave_scene_and_odometry_unchanged():
    a = simulate("room", frames=20, seed=5)
    b = simulate("room", frames=20, seed=5, config=ObservationConfig(miss_rate=0.5, pixel_sigma=3))
    np.testing.assert_array_equal(a.scene.segments_world, b.scene.segments_world)
    for fa, fb in zip(a.frames[1:], b.frames[1:], strict=True):
        assert fa.previous_T_current.equals(fb.previous_T_current, 0.0)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_scene_simulates_with_its_default_trajectory(name):
    log = simulate(name, frames=15, seed=0)
    assert log.header.extra["generator"]["trajectory"] == log.scene.default_trajectory
    counts = [len(f.track_ids) for f in log.frames]
    assert np.mean(counts) > 10
    assert set(log.groundtruth.lines) == set(log.scene.line_ids.tolist())
    for frame in log.frames:
        ids = frame.track_ids[frame.track_ids >= 0]
        assert set(ids.tolist()) <= set(log.groundtruth.lines)


# ---------------------------------------------------------------------------------------------
# pose guesses without odometry


def _pose_errors(guesses, truths):
    """Log(true⁻¹ · guess) per frame: the right-perturbation error of each guess, (n, 6)."""
    return np.array([gtsam.Pose3.Logmap(t.between(g)) for g, t in zip(guesses, truths)])


STEP_SIGMA = np.array([0.004, 0.002, 0.003, 0.02, 0.01, 0.015])


def _empty_log(frames, seed, **kwargs):
    """A log of a one-segment clutter scene: the pose guesses cost nothing to simulate."""
    config = ObservationConfig.noise_free(odometry_sigma=tuple(STEP_SIGMA))
    return simulate("clutter", frames=frames, seed=seed, config=config, scene_size=1, **kwargs)


def test_dead_reckoning_guesses_chain_the_noisy_relative_motion():
    log = _empty_log(400, 9, pose_guesses="dead_reckoning")
    reference = _empty_log(400, 9)  # same seed, with odometry
    assert all(f.previous_T_current is None for f in log.frames)
    header = log.header
    assert header.pose_guess == "dead_reckoning" and header.odometry_sigma is None
    assert header.pose_step_sigma == tuple(STEP_SIGMA) and header.pose_sigma is None
    assert header.extra["generator"]["pose_guesses"] == "dead_reckoning"
    truths = [log.groundtruth.poses[k] for k in range(400)]
    guesses = [f.world_T_camera for f in log.frames]
    assert guesses[0].equals(truths[0], 1e-12)
    step_errors = []
    for k in range(1, 400):
        relative = guesses[k - 1].between(guesses[k])
        # the same draws as the odometry of the log with odometry
        assert relative.equals(reference.frames[k].previous_T_current, 1e-9)
        step_errors.append(gtsam.Pose3.Logmap(truths[k - 1].between(truths[k]).between(relative)))
    step_errors = np.array(step_errors)
    np.testing.assert_allclose(step_errors.std(axis=0), STEP_SIGMA, rtol=0.15)
    assert np.all(np.abs(step_errors.mean(axis=0)) < 4 * STEP_SIGMA / math.sqrt(399))


def test_dead_reckoning_error_grows_like_a_random_walk():
    # rotation error of guess k: e_k = Ad(rel_k⁻¹) e_{k-1} + ξ_k, so E‖e_k‖² = k Σσ_rot²
    rotation_variance = float(np.sum(STEP_SIGMA[:3] ** 2))
    at_50, at_200, translation_50, translation_200 = [], [], [], []
    for seed in range(24):
        log = _empty_log(201, seed, pose_guesses="dead_reckoning")
        errors = _pose_errors(
            [log.frames[k].world_T_camera for k in (50, 200)],
            [log.groundtruth.poses[k] for k in (50, 200)],
        )
        at_50.append(np.sum(errors[0, :3] ** 2))
        at_200.append(np.sum(errors[1, :3] ** 2))
        translation_50.append(np.sum(errors[0, 3:] ** 2))
        translation_200.append(np.sum(errors[1, 3:] ** 2))
    # a mean of 24 χ²(3) draws: relative standard deviation 0.17
    assert 0.6 < np.mean(at_50) / (50 * rotation_variance) < 1.5
    assert 0.6 < np.mean(at_200) / (200 * rotation_variance) < 1.5
    assert np.mean(translation_200) > 3 * np.mean(translation_50)


def test_independent_guesses_have_pose_sigma_and_do_not_drift():
    sigma = np.array([0.01, 0.02, 0.015, 0.05, 0.1, 0.08])
    log = _empty_log(600, 4, pose_guesses="independent", pose_sigma=tuple(sigma))
    assert all(f.previous_T_current is None for f in log.frames)
    header = log.header
    assert header.pose_guess == "independent" and header.pose_sigma == tuple(sigma)
    assert header.odometry_sigma is None and header.pose_step_sigma is None
    errors = _pose_errors(
        [f.world_T_camera for f in log.frames], [log.groundtruth.poses[k] for k in range(600)]
    )
    np.testing.assert_allclose(errors.std(axis=0), sigma, rtol=0.15)
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * sigma / math.sqrt(600))
    # not growing: the last 150 frames are no worse than the first 150, and consecutive errors
    # are uncorrelated
    early, late = np.mean((errors[:150] / sigma) ** 2), np.mean((errors[-150:] / sigma) ** 2)
    assert 0.75 < late / early < 1.33
    for axis in range(6):
        rho = np.corrcoef(errors[:-1, axis], errors[1:, axis])[0, 1]
        assert abs(rho) < 0.15
    # the default σ when none is given
    default = _empty_log(5, 4, pose_guesses="independent")
    assert default.header.pose_sigma == DEFAULT_POSE_SIGMA


def test_pose_guesses_leave_the_segments_unchanged():
    logs = [simulate("room", frames=8, seed=3, pose_guesses=mode) for mode in PoseGuesses]
    for frames in zip(*(log.frames for log in logs), strict=True):
        for other in frames[1:]:
            np.testing.assert_array_equal(frames[0].track_ids, other.track_ids)
            np.testing.assert_array_equal(frames[0].segments_px, other.segments_px)


def test_bad_pose_guess_options_are_rejected():
    with pytest.raises(ValueError, match="unknown pose_guesses"):
        simulate("room", frames=3, pose_guesses="gps")
    with pytest.raises(ValueError, match="independent pose guesses only"):
        simulate("room", frames=3, pose_sigma=(0.1,) * 6)
    with pytest.raises(ValueError, match="pose_sigma must be 6"):
        simulate("room", frames=3, pose_guesses="independent", pose_sigma=(0.1,) * 5)


# ---------------------------------------------------------------------------------------------
# warehouse: a scene that grows with the trajectory


@pytest.fixture(scope="module")
def warehouse_log() -> SyntheticLog:
    # 1000 frames: two blocks; noise-free observations (visibility is what is tested)
    return simulate("warehouse", frames=1000, seed=0, config=ObservationConfig.noise_free())


def _uprights(scene):
    """Feet (x, y) of the vertical segments of the racks (inside an obstacle's footprint)."""
    segments = scene.segments_world
    vertical = np.all(np.abs(segments[:, 1, :2] - segments[:, 0, :2]) < 1e-9, axis=1)
    feet = segments[vertical, 0, :2]
    low, high = scene.obstacles[:, 0, :2], scene.obstacles[:, 1, :2]
    in_rack = np.any(
        np.all((feet[:, None] >= low - 1e-9) & (feet[:, None] <= high + 1e-9), axis=2), axis=1
    )
    return feet[in_rack]


def test_warehouse_grows_with_the_frames():
    sizes, extents = [], []
    for frames, blocks in ((100, 1), (829, 1), (830, 2), (1500, 3), (4000, 10)):
        assert warehouse_blocks_for_frames(frames) == blocks
        assert scene_size_for_frames("warehouse", frames) is not None
        start = time.perf_counter()
        scene = build_scene(
            "warehouse", scene_size_for_frames("warehouse", frames), np.random.default_rng(0)
        )
        assert time.perf_counter() - start < 2.0  # scene generation stays cheap
        assert len(scene.obstacles) == blocks + 1  # a rack row per block and a closing one
        sizes.append(len(scene))
        extents.append(scene.free_space_max[0] - scene.free_space_min[0])
    assert sizes == sorted(sizes) and sizes[-1] > 3 * sizes[0]
    assert extents == sorted(extents) and extents[-1] > 3.5 * extents[0]
    assert scene_size_for_frames("room", 4000) is None


def test_aisles_never_enter_a_rack():
    for blocks in (1, 2, 5):
        scene = SCENES["warehouse"](None, np.random.default_rng(blocks), blocks=blocks)
        frames = round(warehouse_tour_length(blocks) / WAREHOUSE_STEP_M)
        poses = build_trajectory("aisles", scene, frames)
        centres = np.array([p.translation() for p in poses])
        low, high = scene.obstacles[:, 0], scene.obstacles[:, 1]
        inside = np.all((centres[:, None, :] > low) & (centres[:, None, :] < high), axis=2)
        assert not inside.any()
        feet = _uprights(scene)
        assert len(feet) >= 8 * (blocks + 1)
        distances = np.linalg.norm(centres[:, None, :2] - feet[None], axis=2)
        assert distances.min() >= 0.3, distances.min()
        steps = np.linalg.norm(np.diff(centres[:, :2], axis=0), axis=1)
        np.testing.assert_allclose(steps.mean(), WAREHOUSE_STEP_M, rtol=0.01)


def test_warehouse_log_revisits_lines_and_closes_the_loop(warehouse_log):
    log = warehouse_log
    assert log.header.extra["generator"]["trajectory"] == "aisles"
    assert len(log.scene.obstacles) == 3  # picked for 1000 frames: 2 blocks, 4.5 cm per frame
    print(f"warehouse/aisles: mean visible lines per frame {log.mean_visible_lines:.1f}")
    assert 20 <= log.mean_visible_lines <= 40
    counts = np.array([len(o.visible_line_ids) for o in log.observations])
    assert np.percentile(counts, 5) >= 5
    # some line leaves the view for at least 100 frames and comes back
    frames_seen: dict[int, list[int]] = {}
    for k, obs in enumerate(log.observations):
        for line_id in obs.visible_line_ids.tolist():
            frames_seen.setdefault(line_id, []).append(k)
    gaps = {i: np.diff(f).max() for i, f in frames_seen.items() if len(f) > 1}
    revisited = [i for i, gap in gaps.items() if gap >= 100]
    assert len(revisited) >= 10
    # ends near its start, looking the same way: the last frame sees the first frame's lines
    first, last = log.groundtruth.poses[0], log.groundtruth.poses[len(log.frames) - 1]
    assert np.linalg.norm(first.translation() - last.translation()) < 0.2
    assert np.linalg.norm(gtsam.Rot3.Logmap(first.rotation().between(last.rotation()))) < 0.2
    shared = set(log.observations[0].visible_line_ids) & set(log.observations[-1].visible_line_ids)
    assert len(shared) > 0.5 * len(log.observations[0].visible_line_ids)


def test_racks_hide_what_is_behind_them():
    # a camera in the front aisle looking along it sees the racks' front ends, not their insides
    scene = SCENES["warehouse"](None, np.random.default_rng(0), blocks=3)
    pose = build_trajectory("aisles", scene, 1080)[0]
    config = ObservationConfig.noise_free()
    seen = _visible_scene(scene, pose, EUROC_LIKE_CAMERA, config)
    visible, _ = visible_projections(
        seen.line_ids, seen.segments_world, pose, EUROC_LIKE_CAMERA, config
    )
    everything, _ = visible_projections(
        scene.line_ids, scene.segments_world, pose, EUROC_LIKE_CAMERA, config
    )
    assert set(visible) < set(everything) and len(visible) < 0.8 * len(everything)


def _hidden_brute_force(point, centre, boxes, inset):
    for low, high in boxes:
        low, high = low + inset, high - inset
        # the sight line centre -> point, sampled finely
        for t in np.linspace(0.0, 1.0, 801)[1:-1]:
            x = centre + t * (point - centre)
            if np.all(x > low) and np.all(x < high):
                return True
    return False


def test_unoccluded_parts_match_a_brute_force_check():
    rng = np.random.default_rng(5)
    boxes = np.array([[[1.0, 1.0, 0.0], [2.0, 3.0, 2.0]], [[-3.0, 0.5, 0.0], [-2.0, 1.5, 4.0]]])
    centre = np.array([0.0, -1.0, 1.0])
    segments = rng.uniform([-5, 0, 0], [5, 6, 3], size=(40, 2, 3))
    segments[0] = [[1.0, 1.0, 0.5], [1.0, 3.0, 0.5]]  # on a box face: seen whole
    segments[1] = [[2.8, 5.0, 1.0], [3.2, 5.0, 1.2]]  # right behind a box: hidden
    samples = 16
    trimmed, keep = unoccluded_parts(segments, centre, boxes, samples=samples)
    assert keep[0] and np.array_equal(trimmed[0], segments[0])
    assert not keep[1]
    t = np.linspace(0.0, 1.0, samples)
    for i, (p, q) in enumerate(segments):
        seen = [not _hidden_brute_force(p + s * (q - p), centre, boxes, 0.05) for s in t]
        runs, best, start = [], (0, -1), None
        for k, flag in enumerate([*seen, False]):
            if flag and start is None:
                start = k
            elif not flag and start is not None:
                runs.append((start, k - 1))
                start = None
        if runs:
            best = max(runs, key=lambda r: (r[1] - r[0], -r[0]))
        assert keep[i] == (best[1] > best[0]), i
        if keep[i]:
            np.testing.assert_allclose(trimmed[i, 0], p + t[best[0]] * (q - p), atol=1e-12)
            np.testing.assert_allclose(trimmed[i, 1], p + t[best[1]] * (q - p), atol=1e-12)
