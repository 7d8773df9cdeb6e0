"""Backend acceptance tests on seeded synthetic logs (issue 4, §8).

Baselines: tests/baselines/acceptance.json, regenerated only with LINEBACKEND_UPDATE_BASELINES=1.
"""

import dataclasses
import json
import math
import os
import warnings
from pathlib import Path

import gtsam
import numpy as np
import pytest

from linebackend.datasets.synthetic import DEFAULT_ODOMETRY_SIGMA, ObservationConfig, simulate
from linebackend.evaluation import evaluate, evaluate_map
from linebackend.graph import GraphBuilder, line_from_orthonormal, orthonormal_from_line
from linebackend.isam import BackendWarning, IsamRunner
from linebackend.pipeline import Mode, refine_log
from linebackend.triangulation import TriangulationConfig
from linebackend.types import Frame, SegmentLogHeader

BASELINES = Path(__file__).parent / "baselines" / "acceptance.json"
UPDATE = os.environ.get("LINEBACKEND_UPDATE_BASELINES") == "1"


def _run(scene, frames, outlier_rate, mode="isam2", seed=0, trajectory=None):
    log = simulate(scene, trajectory, frames=frames, seed=seed,
                   config=ObservationConfig(outlier_rate=outlier_rate))
    result = refine_log(log.header, log.frames, mode=mode)
    return log, result, evaluate_map(result.line_map, log.groundtruth)


def test_orthonormal_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, q = rng.normal(size=(2, 3))
        d = (q - p) / np.linalg.norm(q - p)
        U, W = orthonormal_from_line(d, np.cross(p, d))
        d2, m2 = line_from_orthonormal(U, W)
        assert np.allclose(d2, d) and np.allclose(m2, np.cross(p, d))


@pytest.mark.slow
def test_noise_free_segments_converge_to_the_truth():
    # Exact segments, noisy odometry: the map is the truth up to a similarity (the odometry
    # sets the scale), so the ATE is read after a Sim(3) alignment; line angles are scale-free.
    log = simulate("room", frames=30, seed=0,
                   config=ObservationConfig.noise_free(odometry_sigma=DEFAULT_ODOMETRY_SIGMA))
    odo = evaluate_map(refine_log(log.header, log.frames, mode="odometry").line_map,
                       log.groundtruth)
    result = refine_log(log.header, log.frames, mode="isam2")
    rep = evaluate_map(result.line_map, log.groundtruth)
    assert odo.ate_sim3_rmse_m > 1e-2  # the odometry alone is far off
    # The odometry pulls against the exact lines, weighted at graph.MIN_PIXEL_SIGMA = 0.01 px:
    # the optimum departs from the truth by ∝ σ² (measured: Sim(3)-ATE 6e-8 m at 1e-3 px,
    # 4.9e-6 m at 1e-2 px; angle median 7.5e-5°, p90 2.8e-4°).
    assert rep.ate_sim3_rmse_m < 2e-5
    assert rep.line_angle_deg_median < 3e-4
    assert rep.line_angle_deg_p90 < 1.5e-3
    # coverage: most tracks seen in >= 3 frames become landmarks
    assert result.stats.landmarks >= 0.7 * len(result.stats.observed_track_ids)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["corridor", "room"])
def test_wrong_associations_better_than_odometry_and_close_to_clean(scene):
    frames = 60
    log = simulate(scene, frames=frames, seed=0, config=ObservationConfig(outlier_rate=0.05))
    # accuracy over the lines the data determines (estimable), mapped by each run
    with_log = (log.header, log.frames)
    odo = evaluate_map(refine_log(log.header, log.frames, mode="odometry").line_map,
                       log.groundtruth, with_log)
    noisy = evaluate_map(refine_log(log.header, log.frames).line_map, log.groundtruth, with_log)
    clean_log, clean_result, _ = _run(scene, frames, 0.0)
    clean = evaluate_map(clean_result.line_map, clean_log.groundtruth,
                         (clean_log.header, clean_log.frames))
    assert noisy.ate_rmse_m < odo.ate_rmse_m
    assert noisy.line_dist_m_median_estimable < odo.line_dist_m_median_estimable
    assert noisy.ate_rmse_m <= 1.3 * clean.ate_rmse_m
    assert (noisy.line_angle_deg_median_estimable
            < 1.3 * clean.line_angle_deg_median_estimable + 0.2)
    # (on the corridor 2 of the 198 wrong associations lie on the true line's image — collinear
    # edges, indistinguishable by any endpoint distance — and 2 on its infinite image line)
    assert noisy.wrong_associations_out >= 0.975
    assert noisy.correct_observations_removed <= 0.01
    metrics = {
        "ate_rmse_m": noisy.ate_rmse_m,
        "ate_rmse_m_clean": clean.ate_rmse_m,
        "ate_rmse_m_odometry": odo.ate_rmse_m,
        "line_angle_deg_median": noisy.line_angle_deg_median_estimable,
        "line_dist_m_median": noisy.line_dist_m_median_estimable,
        "lines_estimated": noisy.estimable_mapped,
    }
    baselines = json.loads(BASELINES.read_text()) if BASELINES.exists() else {}
    key = f"{scene}_outliers5_isam2_estimable"
    if UPDATE or key not in baselines:
        baselines[key] = metrics
        BASELINES.write_text(json.dumps(baselines, indent=1, sort_keys=True) + "\n")
        if not UPDATE:
            pytest.skip(f"baseline {key} created")
    base = baselines[key]
    # regressions: 10 % worse than the stored baseline fails
    for name in ("ate_rmse_m", "line_angle_deg_median", "line_dist_m_median"):
        assert metrics[name] <= 1.1 * base[name] + 1e-9, name
    assert metrics["lines_estimated"] >= 0.9 * base["lines_estimated"]


@pytest.mark.slow
def test_isam2_and_batch_agree():
    log = simulate("room", frames=40, seed=1, config=ObservationConfig())
    isam = refine_log(log.header, log.frames, mode="isam2")
    batch = refine_log(log.header, log.frames, mode="batch")
    a = isam.line_map.pose_by_frame()
    b = batch.line_map.pose_by_frame()
    diffs = [np.linalg.norm(a[f].translation() - b[f].translation()) for f in a]
    # Stated tolerance: poses within 3 cm, metrics within 30 %. (Measured 2.7 cm after the
    # converging finish of iSAM2 and its own gate rounds; was < 2 cm before: an open gap.)
    assert max(diffs) < 0.03
    ra = evaluate_map(isam.line_map, log.groundtruth)
    rb = evaluate_map(batch.line_map, log.groundtruth)
    assert abs(ra.ate_rmse_m - rb.ate_rmse_m) < 0.3 * max(ra.ate_rmse_m, rb.ate_rmse_m)


def test_forward_corridor_never_maps_parallel_lines_as_good():
    log = simulate("corridor", "forward", frames=30, seed=0,
                   config=ObservationConfig(outlier_rate=0.0))
    result = refine_log(log.header, log.frames)  # must not raise
    never = set(result.stats.never_initialised_track_ids)
    assert result.stats.tracks_never_initialised == len(never) > 0
    # true lines parallel to the motion (within 5°) that were observed are never landmarks:
    # they are not in the map, or a line-only estimate flagged weak
    motion = (log.groundtruth.poses[29].translation() - log.groundtruth.poses[0].translation())
    motion /= np.linalg.norm(motion)
    parallel = []
    for j, (p, q) in log.groundtruth.lines.items():
        d = (q - p) / np.linalg.norm(q - p)
        if abs(d @ motion) > math.cos(math.radians(5)) and j in result.stats.observed_track_ids:
            parallel.append(j)
    assert parallel
    by_id = result.line_map.line_by_id()
    for j in parallel:
        if j in by_id:
            assert by_id[j].quality == "weak" and not by_id[j].in_graph, j
        else:
            assert j in never
    assert sum(j in never for j in parallel) >= len(parallel) // 2
    reasons = result.stats.never_initialised_reasons
    assert reasons.get("degenerate", 0) + reasons.get("uncertain", 0) > 0


def test_log_without_odometry_uses_pose_priors():
    log = simulate("room", frames=25, seed=2, config=ObservationConfig())
    frames = [Frame(f.frame, f.stamp, f.world_T_camera, None, f.track_ids, f.segments_px)
              for f in log.frames]
    assert all(f.world_T_camera is not None for f in frames)
    header = SegmentLogHeader(log.header.camera, log.header.pixel_sigma, None,
                              (0.01, 0.01, 0.01, 0.1, 0.1, 0.1))
    result = refine_log(header, frames)
    rep = evaluate_map(result.line_map, log.groundtruth)
    assert result.stats.frames == 25 and result.stats.landmarks > 10
    assert math.isfinite(rep.ate_rmse_m) and rep.ate_rmse_m < 0.2


def test_tracks_short_of_their_views_get_a_last_attempt_at_the_end():
    # Forward motion in the corridor: the 30 % growth rule leaves many tracks last tried with
    # fewer views than they end with; the attempt at the end (converged poses, all views)
    # turns some into landmarks, gated and optimised with the rest.
    from linebackend.factors.keys import line_u_key
    from linebackend.graph import GraphConfig

    log = simulate("corridor", frames=30, seed=0, config=ObservationConfig())
    runs = {}
    for final in (False, True):
        builder = GraphBuilder(log.header, GraphConfig(final_attempt=final))
        runner = IsamRunner(builder)
        for frame in log.frames:
            runner.step(frame)
        runner.finish()
        runs[final] = builder
        late = [j for j in builder.landmarks() if builder.tracks[j].initialised_at_frame == -1]
        assert bool(late) == final
        for j in late:  # in the final estimate, with all their views as factors or gated
            assert runner.estimate.exists(line_u_key(j))
            track = builder.tracks[j]
            assert track.last_attempt_views == len(track.frames)
            assert track.active_count() >= 3
    assert len(runs[True].landmarks()) > len(runs[False].landmarks())


def test_indeterminant_system_is_recovered_by_dropping_the_landmark():
    # Gates off: a single-view "landmark" is underdetermined and makes iSAM2 throw.
    log = simulate("room", frames=8, seed=3, config=ObservationConfig())
    from linebackend.graph import GraphConfig

    loose = TriangulationConfig(min_views=1, min_plane_angle_deg=0.0,
                                max_direction_sigma_deg=np.inf,
                                max_position_sigma_ratio=np.inf, min_depth_m=-np.inf,
                                refine_iterations=0)
    # Values anchored at the origin (not at the first camera): a single view then gives an
    # exactly rank-deficient block that iSAM2's Cholesky detects (anchored at the camera the
    # block is only nearly singular there, and the update goes through).
    builder = GraphBuilder(log.header, GraphConfig(triangulation=loose, anchor_lines=False))
    runner = IsamRunner(builder)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for frame in log.frames:
            runner.step(frame)
        runner.finish()
    assert runner.recoveries > 0
    assert any(issubclass(w.category, BackendWarning) for w in caught)
    assert runner.estimate.size() > 0
    for f in builder.frames:
        assert np.all(np.isfinite(runner.estimate.atPose3(gtsam.symbol("x", f)).translation()))


def test_outlier_gate_removes_wrong_associations_and_stats_count_them():
    log, result, rep = _run("room", 40, 0.1)
    assert result.stats.outliers_removed > 0
    s = result.line_map.stats
    for key in ("frames", "landmarks", "observations", "outliers_removed",
                "tracks_never_initialised", "final_cost", "stage_seconds",
                "readmissions_deferred"):
        assert key in s
    assert s["frames"] == 40
    assert isinstance(s["readmissions_deferred"], int) and s["readmissions_deferred"] >= 0
    assert rep.reprojection_rmse_px < 2.0


def test_batch_fixed_poses_moves_only_lines():
    from linebackend.batch import BatchConfig
    from linebackend.pipeline import BatchInit, RefineConfig

    log = simulate("room", frames=20, seed=4, config=ObservationConfig())
    config = RefineConfig(mode=Mode.BATCH, batch=BatchConfig(fix_poses=True),
                          batch_init=BatchInit.GUESS, covariances=True)
    result = refine_log(log.header, log.frames, config=config)
    guesses = {f.frame: f.world_T_camera for f in log.frames}
    for pose in result.line_map.poses:
        assert np.linalg.norm(pose.world_T_camera.translation()
                              - guesses[pose.frame].translation()) < 1e-6
    covs = [line.covariance for line in result.line_map.lines]
    assert covs and all(c is not None and c.shape == (4, 4) for c in covs)
    for c in covs:
        assert np.allclose(c, c.T, atol=1e-12) and np.all(np.linalg.eigvalsh(c) > 0)


def test_line_covariances_are_in_the_world_tangent_whatever_the_anchor():
    """The map's line covariance is in the tangent of the *world* orthonormal representation:
    anchored values (the default) give the covariances of origin-anchored values, the
    parametrisation the map documents (poses fixed: the same lines, the same information)."""
    from linebackend.batch import BatchConfig
    from linebackend.graph import GraphConfig
    from linebackend.pipeline import BatchInit, RefineConfig

    log = simulate("room", frames=20, seed=4, config=ObservationConfig(pixel_sigma=1.0))
    maps = {}
    for anchored in (True, False):
        config = RefineConfig(mode=Mode.BATCH, batch=BatchConfig(fix_poses=True),
                              batch_init=BatchInit.GUESS, covariances=True,
                              graph=GraphConfig(anchor_lines=anchored))
        lines = refine_log(log.header, log.frames, config=config).line_map.lines
        maps[anchored] = {line.id: line for line in lines if line.in_graph}
    common = sorted(set(maps[True]) & set(maps[False]))
    # compared where both runs converged to the same line (measured: 26 of 27 within 0.0012°;
    # one line 0.1 m from the origin 0.06° apart, where origin-anchored values are nearly free)
    same = [j for j in common if np.degrees(np.arccos(min(1.0, abs(float(
        maps[True][j].direction @ maps[False][j].direction))))) < 2e-3]
    assert len(common) >= 20 and len(same) >= 0.8 * len(common)
    for j in same:
        a, b = maps[True][j].covariance, maps[False][j].covariance
        assert np.abs(a - b).max() <= 2e-3 * np.abs(b).max(), j


def test_nearest_anchor_is_the_camera_nearest_to_the_line_by_brute_force():
    from linebackend.graph import nearest_anchor

    rng = np.random.default_rng(7)
    for _ in range(50):
        p, q = rng.normal(0, 5, 3), rng.normal(0, 5, 3)
        centres = rng.normal(0, 5, (12, 3))
        # distance of a point to the line through p and q: |(c − p) × (q − p)| / |q − p|
        distances = [np.linalg.norm(np.cross(c - p, q - p)) / np.linalg.norm(q - p)
                     for c in centres]
        d = 3.0 * (q - p)  # any scale
        np.testing.assert_array_equal(nearest_anchor(centres, d, np.cross(p, d)),
                                      centres[int(np.argmin(distances))])


def test_landmarks_are_anchored_off_their_lines():
    """Every landmark's anchor is a camera centre well off its line (|m_a| is the lever of
    U's rotation about the line, zero for a line through its anchor)."""
    log = simulate("room", frames=30, seed=2, config=ObservationConfig(outlier_rate=0.05))
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    for frame in log.frames:
        runner.step(frame)
    runner.finish()
    assert len(builder.landmarks()) >= 20
    for j in builder.landmarks():
        d, m = builder.line_from_values(j, runner.estimate)
        m_anchored = m - np.cross(builder.anchor_of(j), d)
        assert np.linalg.norm(m_anchored) > 0.3, j  # metres from the anchor camera


def test_isam2_callbacks_get_the_linearisation_point_without_a_copy():
    """Custom factors inside the runner's ISAM2 see the Values object the runner holds.

    pybind11 copies a ``Values`` without a Python object into every ``CustomFactor`` callback
    (the whole estimate per factor); :func:`linebackend.isam.new_isam2` keeps a Python reference
    to the linearisation point so the callbacks receive that object instead.
    """
    from linebackend.isam import IsamConfig, isam2_params, new_isam2

    seen = []
    unit = gtsam.noiseModel.Unit.Create(6)

    def evaluate(this, values, H):  # noqa: ARG001
        seen.append(values)
        if H is not None:
            H[0] = np.eye(6)
        return np.zeros(6)

    isam, linearization_point = new_isam2(isam2_params(IsamConfig()))
    for k in range(5):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(gtsam.symbol("x", k), gtsam.Pose3())
        graph.add(gtsam.CustomFactor(unit, [gtsam.symbol("x", k)], evaluate))
        if k:
            graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", k - 1), gtsam.symbol("x", k),
                                               gtsam.Pose3(), unit))
        isam.update(graph, values)
    assert len(seen) >= 5
    assert all(values is linearization_point for values in seen)
    assert linearization_point.size() == 5  # the live linearisation point, not a snapshot

    # The runner itself holds the reference of its current ISAM2 (also after a rebuild).
    log = simulate("room", frames=12, seed=3)
    runner = IsamRunner(GraphBuilder(log.header))
    for frame in log.frames:
        runner.step(frame)
    assert runner._linearization_point is runner.isam.getLinearizationPoint()
    assert runner._linearization_point.size() > 0
    runner.finish()  # releases the online ISAM2 (no polishing on a noisy log): a fresh one
    assert runner._linearization_point is runner.isam.getLinearizationPoint()


def test_full_relinearisation_means_every_line_factor_was_linearised():
    """``UpdateStats.full_relinearisation`` is iSAM2's batch step: every factor linearised again.

    Counted independently of the flag, from the line factors' callbacks in each update: in a
    batch step each line factor in the ISAM2 once, plus the new ones once more (linearised on
    arrival, then again with all the others); otherwise far fewer (iSAM2 reuses its cached
    linearisations).
    """
    from linebackend.graph import FactorKind

    log = simulate("room", frames=80, seed=0, config=ObservationConfig(outlier_rate=0.05))
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    batch_steps = 0
    for frame in log.frames:
        before = len(builder.records)
        demoted = runner.landmarks_demoted
        stats = runner.step(frame)  # the gate's removals reach the ISAM2 at the next update
        if runner.landmarks_demoted != demoted:
            continue  # a demotion's factors left the ISAM2 at once, after the update
        in_isam = runner.isam.getFactorsUnsafe()
        lines = sum(1 for i in range(in_isam.size())
                    if in_isam.exists(i) and isinstance(in_isam.at(i), gtsam.CustomFactor))
        # line factors this update added (readmissions made after it wait for the next one)
        new = sum(1 for r in builder.records[before:]
                  if r.kind is FactorKind.LINE and r.graph_index >= 0)
        if stats.full_relinearisation:
            batch_steps += lines > 100
            assert stats.line_linearisations == lines + new, stats
        elif stats.variables > 60:
            assert new <= stats.line_linearisations < 0.5 * lines, stats
    assert batch_steps >= 1  # a batch step on a grown map occurs on this log
    assert all(u.full_relinearisation == u.batch_reorder for u in runner.updates)


def test_frozen_sessions_change_no_number(monkeypatch):
    """The runner's updates and the final LM run in ``batch.frozen`` sessions (each variable
    checked once per update instead of once per factor); the estimate is bit for bit the one
    without them."""
    import contextlib

    from linebackend.factors.line_reprojection import LineReprojectionBatch

    log = simulate("room", frames=25, seed=4, config=ObservationConfig(outlier_rate=0.05))

    def run():
        runner = IsamRunner(GraphBuilder(log.header))
        for frame in log.frames:
            runner.step(frame)
        runner.finish()
        return runner.estimate

    with_sessions = run()
    monkeypatch.setattr(LineReprojectionBatch, "frozen",
                        lambda self, values: contextlib.nullcontext())
    without = run()
    assert with_sessions.size() == without.size() > 0
    read = {"x": "atPose3", "u": "atRot3", "w": "atRot2"}
    for key in without.keys():
        at = read[chr(gtsam.Symbol(key).chr())]
        assert getattr(with_sessions, at)(key).equals(getattr(without, at)(key), 0.0), key


def test_a_track_that_ends_is_tried_at_once_and_its_line_joins_the_online_map():
    """Forward corridor: lines the camera has passed join the map k frames after their last
    view (``GraphConfig.track_end_frames``) instead of at the end of the log; off, far fewer
    lines exist before ``finish()``, and the final map is about the same."""
    from linebackend.graph import GraphConfig

    log = simulate("corridor", frames=60, seed=0, config=ObservationConfig(outlier_rate=0.05))

    def run(ended: bool):
        builder = GraphBuilder(log.header, GraphConfig(ended_track_attempt=ended))
        runner = IsamRunner(builder)
        for frame in log.frames:
            runner.step(frame)
        online = set(builder.landmarks())
        runner.finish()
        return builder, online, set(builder.landmarks())

    builder, online, final = run(True)
    _, online_off, final_off = run(False)
    assert len(online) >= 1.5 * len(online_off)
    # the final graph differs somewhat (lines admitted online keep their factors; without the
    # option some of them are line-only estimates of the final map instead)
    assert abs(len(final) - len(final_off)) <= 0.15 * len(final_off)
    frames = [int(f.frame) for f in log.frames]
    k = GraphConfig().track_end_frames
    ended = [t for t in builder.tracks.values()
             if t.initialised and t.line_id in online and t.initialised_at_frame not in t.frames]
    assert ended  # landmarks made from tracks that had ended
    for track in ended:
        assert frames.index(track.initialised_at_frame) == frames.index(track.frames[-1]) + k


@pytest.mark.slow
def test_pose_guesses_without_odometry_are_relative_constraints():
    # Dead-reckoned guesses (no odometry in the log): fed as relative constraints between
    # consecutive guesses (and weak anchors), the trajectory is far better than the guesses and
    # close to the same log with odometry; fed as independent absolute priors (the old model,
    # now for pose_guess = "independent") it is not.
    from linebackend.datasets.synthetic import PoseGuesses

    cfg = ObservationConfig(outlier_rate=0.05)
    with_odometry = simulate("room", frames=150, seed=4, config=cfg)
    guesses_only = simulate("room", frames=150, seed=4, config=cfg,
                            pose_guesses=PoseGuesses.DEAD_RECKONING)
    assert all(f.previous_T_current is None for f in guesses_only.frames)
    assert guesses_only.header.pose_guess == "dead_reckoning"
    guess_ate = evaluate(
        {f.frame: f.world_T_camera for f in guesses_only.frames}, {}, guesses_only.groundtruth
    ).ate_rmse_m
    ate_odometry = evaluate_map(refine_log(with_odometry.header, with_odometry.frames).line_map,
                                with_odometry.groundtruth).ate_rmse_m
    ate_relative = evaluate_map(refine_log(guesses_only.header, guesses_only.frames).line_map,
                                guesses_only.groundtruth).ate_rmse_m
    assert guess_ate > 0.05  # the guesses drift
    assert ate_relative <= 0.3 * guess_ate
    assert ate_relative <= 1.3 * ate_odometry
    independent = dataclasses.replace(guesses_only.header, pose_guess="independent")
    ate_absolute = evaluate_map(refine_log(independent, guesses_only.frames).line_map,
                                guesses_only.groundtruth).ate_rmse_m
    # measured: 2.38x with origin-anchored lines, 1.46x anchored (relative 1.78 -> 1.92 cm,
    # independent 4.24 -> 2.80 cm): the independent model got better, not the relative worse
    assert ate_absolute > 1.3 * ate_relative
