"""Scenes, trajectories, odometry and simulate(): sizes, motion, noise, determinism."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
import pytest

from linebackend.datasets.observation import ObservationConfig
from linebackend.datasets.scenes import SCENES, build_scene
from linebackend.datasets.synthetic import SyntheticLog, simulate
from linebackend.datasets.trajectories import TRAJECTORIES, build_trajectory
from linebackend.segment_log import write_groundtruth, write_segment_log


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
    start = time.perf_counter()
    simulate("room", frames=100, seed=1)
    assert time.perf_counter() - start < 4.0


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
