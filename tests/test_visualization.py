"""Tests of the Rerun recordings: read the .rrd back and check what it holds.

Recordings are read with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41) and compared with
independent computations: a second, separately run iSAM2 on the same frames, the map of
:mod:`linebackend.pipeline`, the ground truth of the synthetic log (projected by hand through
the logged transform and pinhole), and ``graph.error`` of the batch graph.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import gtsam
import numpy as np
import pytest

from linebackend import visualization as viz
from linebackend.batch import active_graph
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamRunner
from linebackend.pipeline import Mode, RefineConfig, refine_frames

rerun_chunk = pytest.importorskip("rerun.chunk")

FRAMES = 16
F32_TOL = 2e-5  # Rerun stores positions as float32


# --------------------------------------------------------------------------- reading back


class Recording:
    """All rows of an .rrd: ``rows[(entity, component)] = [(times, value), ...]``."""

    def __init__(self, path: Path) -> None:
        self.rows: dict[tuple[str, str], list[tuple[dict[str, int], object]]] = defaultdict(list)
        reader = rerun_chunk.RrdReader(path)
        assert reader.recordings(), "no recording store in the file"
        self.blueprints = reader.blueprints()
        for chunk in reader.stream():
            batch = chunk.to_record_batch()
            names = batch.schema.names
            timelines = [t for t in (viz.FRAME_TIMELINE, viz.ITERATION_TIMELINE) if t in names]
            times = {t: batch.column(t).to_pylist() for t in timelines}
            for name in names:
                meta = batch.schema.field(name).metadata or {}
                if meta.get(b"rerun:kind") != b"data":
                    continue
                for row, value in enumerate(batch.column(name).to_pylist()):
                    stamp = {t: times[t][row] for t in timelines if times[t][row] is not None}
                    self.rows[(chunk.entity_path, name)].append((stamp, value))

    def entities(self) -> set[str]:
        return {entity for entity, _ in self.rows}

    def series(self, entity: str, component: str, timeline: str) -> dict[int, object]:
        """``{time: value}`` of one component on one timeline (the last row at a time wins)."""
        out = {}
        for stamp, value in self.rows.get(("/" + entity, component), []):
            if timeline in stamp and value is not None:
                out[stamp[timeline]] = value
        return out

    def static(self, entity: str, component: str) -> object:
        values = [v for s, v in self.rows.get(("/" + entity, component), []) if not s]
        assert values, f"no static {component} on {entity}"
        return values[-1]


def labelled_strips(rec: Recording, entity: str, timeline: str, time: int) -> dict[int, np.ndarray]:
    strips = rec.series(entity, "LineStrips3D:strips", timeline)[time]
    labels = rec.series(entity, "LineStrips3D:labels", timeline)[time]
    return {int(label): np.array(strip) for label, strip in zip(labels, strips, strict=True)}


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def noisy_log():
    return simulate("room", frames=FRAMES, seed=4, config=ObservationConfig(outlier_rate=0.08))


@pytest.fixture(scope="module")
def noise_free_log():
    # Exactly zero σ is refused by the graph builder (σ must be positive): nearly noise-free.
    config = ObservationConfig.noise_free(pixel_sigma=0.05, odometry_sigma=(1e-4,) * 6)
    return simulate("room", frames=12, seed=2, config=config)


@pytest.fixture(scope="module")
def isam_replay(noisy_log, tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "replay.rrd"
    with viz.RerunRecorder(path, blueprint=viz.default_blueprint(True)) as recorder:
        result = viz.replay_isam(
            noisy_log.header,
            noisy_log.frames,
            recorder,
            noisy_log.groundtruth,
            viz.LineColouring.ERROR,
        )
    return result, Recording(path), None


# --------------------------------------------------------------------------- replay (iSAM2)


def test_replay_holds_every_entity_and_frame(isam_replay, noisy_log):
    result, rec, _ = isam_replay
    expected = {
        viz.TRAJECTORY_ESTIMATE,
        viz.TRAJECTORY_ODOMETRY,
        viz.TRAJECTORY_GROUNDTRUTH,
        viz.CAMERA,
        viz.IMAGE,
        viz.SEGMENTS_INLIERS,
        viz.SEGMENTS_OUTLIERS,
        viz.SEGMENTS_UNUSED,
        viz.REPROJECTIONS,
        viz.LINES_ESTIMATE,
        viz.LINES_GROUNDTRUTH,
        *(f"plots/{n}" for n in viz.PLOT_NAMES),
    }
    assert {"/" + e for e in expected} <= rec.entities()
    frames = sorted(rec.series(viz.TRAJECTORY_ESTIMATE, "LineStrips3D:strips", "frame"))
    assert frames == list(range(FRAMES + 1))  # every frame, and the state after finish()
    assert sorted(rec.series(viz.CAMERA, "Transform3D:translation", "frame")) == list(range(FRAMES))
    assert rec.blueprints, "the default blueprint was not saved"


def test_trajectory_grows_and_equals_an_independent_isam_run(isam_replay, noisy_log):
    result, rec, _ = isam_replay
    strips = rec.series(viz.TRAJECTORY_ESTIMATE, "LineStrips3D:strips", "frame")
    builder = GraphBuilder(noisy_log.header)
    runner = IsamRunner(builder)
    for frame in noisy_log.frames:
        runner.step(frame)
        expected = np.array(
            [np.asarray(runner.estimate.atPose3(pose_key(f)).translation()) for f in builder.frames]
        )
        logged = np.array(strips[frame.frame][0])
        if frame.frame == 0:  # one pose: drawn as a degenerate strip
            logged = logged[:1]
        assert logged.shape == expected.shape
        np.testing.assert_allclose(logged, expected, atol=F32_TOL * 10, rtol=F32_TOL)
    runner.finish()
    final = np.array(strips[FRAMES][0])
    expected = np.array(
        [np.asarray(runner.estimate.atPose3(pose_key(f)).translation()) for f in builder.frames]
    )
    np.testing.assert_allclose(final, expected, atol=F32_TOL * 10, rtol=F32_TOL)


def test_odometry_trajectory_is_dead_reckoning(isam_replay, noisy_log):
    _, rec, _ = isam_replay
    strip = np.array(
        rec.series(viz.TRAJECTORY_ODOMETRY, "LineStrips3D:strips", "frame")[FRAMES - 1][0]
    )
    chain = [noisy_log.frames[0].world_T_camera]
    for frame in noisy_log.frames[1:]:
        chain.append(chain[-1].compose(frame.previous_T_current))
    expected = np.array([np.asarray(p.translation()) for p in chain])
    np.testing.assert_allclose(strip, expected, atol=1e-4)
    gt = np.array(
        rec.series(viz.TRAJECTORY_GROUNDTRUTH, "LineStrips3D:strips", "frame")[FRAMES - 1][0]
    )
    true = np.array(
        [np.asarray(noisy_log.groundtruth.poses[f].translation()) for f in range(FRAMES)]
    )
    np.testing.assert_allclose(gt, true, atol=1e-4)


def test_final_line_endpoints_equal_the_pipeline_map(isam_replay, noisy_log):
    result, rec, _ = isam_replay
    refined = refine_frames(noisy_log.header, noisy_log.frames, RefineConfig(mode=Mode.ISAM2))
    logged = labelled_strips(rec, viz.LINES_ESTIMATE, "frame", FRAMES)
    map_lines = {line.id: line.endpoints_world for line in refined.line_map.lines}
    assert set(logged) == set(map_lines)
    assert len(logged) >= 10
    for line_id, strip in logged.items():
        np.testing.assert_allclose(strip, map_lines[line_id], atol=1e-4, err_msg=str(line_id))


def test_logged_lines_lie_on_the_true_lines(isam_replay, noisy_log):
    """Against the truth: endpoints close to the true (infinite) lines; colours by error."""
    _, rec, _ = isam_replay
    logged = labelled_strips(rec, viz.LINES_ESTIMATE, "frame", FRAMES)
    distances = []
    for line_id, strip in logged.items():
        p, q = noisy_log.groundtruth.lines[line_id]
        d = (q - p) / np.linalg.norm(q - p)
        for x in strip:
            distances.append(np.linalg.norm(np.cross(x - p, d)))
    assert np.median(distances) < 0.15  # 16 noisy frames, σ = 1 px: a few cm typical
    # Colours by error: the line farthest from its truth is the reddest (least green).
    colours = rec.series(viz.LINES_ESTIMATE, "LineStrips3D:colors", "frame")[FRAMES]
    assert len(colours) == len(logged)
    green = np.array([(c >> 16) & 0xFF for c in colours])  # packed RGBA: 0xRRGGBBAA
    ids = list(logged)
    worst = [
        max(
            np.linalg.norm(
                np.cross(
                    x - noisy_log.groundtruth.lines[j][0],
                    (noisy_log.groundtruth.lines[j][1] - noisy_log.groundtruth.lines[j][0])
                    / np.linalg.norm(
                        noisy_log.groundtruth.lines[j][1] - noisy_log.groundtruth.lines[j][0]
                    ),
                )
            )
            for x in logged[j]
        )
        for j in ids
    ]
    assert green[int(np.argmax(worst))] <= green[int(np.argmin(worst))]


def test_landmark_count_plot_equals_logged_lines(isam_replay):
    _, rec, _ = isam_replay
    counts = rec.series("plots/landmarks", "Scalars:scalars", "frame")
    labels = rec.series(viz.LINES_ESTIMATE, "LineStrips3D:labels", "frame")
    for frame, value in counts.items():
        assert value[0] == len(labels.get(frame, [])), frame
    assert counts[FRAMES][0] > 0
    outliers = [
        v[0] for _, v in sorted(rec.series("plots/outliers", "Scalars:scalars", "frame").items())
    ]
    assert outliers == sorted(outliers)  # cumulative
    for name in ("reprojection_rmse_px", "update_ms", "ate_m", "line_angle_deg", "line_distance_m"):
        series = rec.series(f"plots/{name}", "Scalars:scalars", "frame")
        assert len(series) >= FRAMES - 4, name  # missing only before the first landmark
        assert all(math.isfinite(v[0]) and v[0] >= 0 for v in series.values()), name
    styles = rec.static("plots/ate_m", "SeriesLines:names")
    assert styles == [viz.PLOT_NAMES["ate_m"][0]]


def test_final_rmse_and_ate_equal_the_pipeline(isam_replay, noisy_log):
    from linebackend.evaluation import evaluate_map

    _, rec, _ = isam_replay
    refined = refine_frames(noisy_log.header, noisy_log.frames, RefineConfig(mode=Mode.ISAM2))
    rmse = rec.series("plots/reprojection_rmse_px", "Scalars:scalars", "frame")[FRAMES][0]
    assert rmse == pytest.approx(refined.stats.reprojection_rmse_px, rel=1e-9)
    ate = rec.series("plots/ate_m", "Scalars:scalars", "frame")[FRAMES][0]
    assert ate == pytest.approx(
        evaluate_map(refined.line_map, noisy_log.groundtruth).ate_rmse_m, rel=1e-6
    )


def test_image_segments_partition_each_frame_by_observation_state(isam_replay, noisy_log):
    """Every segment of a frame is drawn exactly once; at the end the classes are the states."""
    result, rec, _ = isam_replay
    series = {
        entity: rec.series(entity, "LineStrips2D:strips", "frame")
        for entity in (viz.SEGMENTS_INLIERS, viz.SEGMENTS_OUTLIERS, viz.SEGMENTS_UNUSED)
    }
    outliers_seen = 0
    for frame in noisy_log.frames:
        shifted = frame.segments_px + viz.PIXEL_CENTRE_OFFSET_PX
        matched = set()
        for entity, rows in series.items():
            for strip in rows.get(frame.frame, []):
                gap = np.abs(shifted - np.array(strip).reshape(-1)).max(axis=1)
                row = int(np.argmin(gap))
                assert gap[row] < 1e-3 and row not in matched, (frame.frame, entity)
                matched.add(row)
                outliers_seen += entity == viz.SEGMENTS_OUTLIERS
        assert len(matched) == len(frame.segments_px), frame.frame
    assert outliers_seen > 0
    # After finish() (time FRAMES) the last frame's classes equal the builder's final states.
    last = noisy_log.frames[-1]
    expected = {viz.SEGMENTS_INLIERS: 0, viz.SEGMENTS_OUTLIERS: 0, viz.SEGMENTS_UNUSED: 0}
    for track_id in last.track_ids.tolist():
        track = result.builder.tracks.get(track_id)
        obs = [i for i, f in enumerate(track.frames) if f == last.frame] if track else []
        state = track.states[obs[-1]].value if obs else "none"
        if state == "active":
            expected[viz.SEGMENTS_INLIERS] += 1
        elif state in ("removed", "rejected"):
            expected[viz.SEGMENTS_OUTLIERS] += 1
        else:
            expected[viz.SEGMENTS_UNUSED] += 1
    for entity, count in expected.items():
        assert len(series[entity].get(FRAMES, [])) == count, entity


def test_reprojections_are_feet_on_the_projected_estimate(isam_replay, noisy_log):
    result, rec, _ = isam_replay
    last = noisy_log.frames[-1]
    repro = rec.series(viz.REPROJECTIONS, "LineStrips2D:strips", "frame")[FRAMES]
    ids = rec.series(viz.REPROJECTIONS, "LineStrips2D:labels", "frame")[FRAMES]
    assert len(repro) == len(ids) > 0
    K = noisy_log.header.camera.K
    estimate = result.runner.estimate
    pose = estimate.atPose3(pose_key(last.frame))
    lines = {j: k for k, j in enumerate(result.snapshot.landmarks.line_ids.tolist())}
    checked = 0
    for strip, label in zip(repro, ids, strict=True):
        j = int(label)
        if j not in lines:
            continue
        d = result.snapshot.landmarks.directions[lines[j]]
        m = result.snapshot.landmarks.moments[lines[j]]
        # Independent projection: two points of the line, pinhole by hand.
        p0 = np.cross(d, m)
        points = np.array([p0, p0 + d])
        rotation, t = pose.rotation().matrix(), np.asarray(pose.translation())
        cam = (points - t) @ rotation
        pix = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        direction = (pix[1] - pix[0]) / np.linalg.norm(pix[1] - pix[0])
        for x in np.array(strip) - viz.PIXEL_CENTRE_OFFSET_PX:
            offset = x - pix[0]
            assert abs(offset[0] * direction[1] - offset[1] * direction[0]) < 1e-2
        checked += 1
    assert checked > 0


# --------------------------------------------------------------------------- conventions


def test_conventions_make_image_and_3d_view_agree(noise_free_log, tmp_path):
    """Project the logged 3-D lines through the logged transform and pinhole, Rerun's way."""
    path = tmp_path / "nf.rrd"
    with viz.RerunRecorder(path) as recorder:
        viz.replay_isam(
            noise_free_log.header, noise_free_log.frames, recorder, noise_free_log.groundtruth
        )
    rec = Recording(path)
    import rerun as rr

    expected_up = rr.ViewCoordinates.RIGHT_HAND_Z_UP
    assert bytes(rec.static("world", "ViewCoordinates:xyz")[0]) == bytes(
        np.asarray(expected_up.as_arrow_array().to_pylist()[0], dtype=np.uint8)
    )
    camera_xyz = rec.static(viz.IMAGE, "Pinhole:camera_xyz")[0]
    assert (
        list(camera_xyz)
        == np.asarray(rr.ViewCoordinates.RDF.as_arrow_array().to_pylist()[0]).tolist()
    )
    projection = np.array(rec.static(viz.IMAGE, "Pinhole:image_from_camera")[0]).reshape(3, 3).T
    cam = noise_free_log.header.camera
    np.testing.assert_allclose(projection[0, 2], cam.cx + 0.5, atol=1e-3)
    np.testing.assert_allclose(projection[1, 2], cam.cy + 0.5, atol=1e-3)
    relations = rec.series(viz.CAMERA, "Transform3D:relation", "frame")
    assert all(v == [1] for v in relations.values())  # 1 = ParentFromChild
    translations = rec.series(viz.CAMERA, "Transform3D:translation", "frame")
    quaternions = rec.series(viz.CAMERA, "Transform3D:quaternion", "frame")
    inliers = rec.series(viz.SEGMENTS_INLIERS, "LineStrips2D:strips", "frame")
    residuals, residuals_unshifted = [], []
    for frame in noise_free_log.frames:
        f = frame.frame
        rotation = quat_xyzw_to_matrix(quaternions[f][0])
        t = np.array(translations[f][0])
        for strip in inliers.get(f, []):
            strip = np.array(strip)
            raw = strip.reshape(-1) - 0.5
            row = int(np.argmin(np.abs(frame.segments_px - raw).sum(axis=1)))
            # the logged estimated 3-D segment of this observation's landmark
            segment_world = labelled_strips(rec, viz.LINES_ESTIMATE, "frame", f)[
                int(frame.track_ids[row])
            ]
            cam_points = (segment_world - t) @ rotation  # camera <- world (parent from child)
            pix = cam_points[:, :2] / cam_points[:, 2:] @ np.diag(np.diag(projection)[:2])
            for principal, out in (
                (projection[:2, 2], residuals),
                ([cam.cx, cam.cy], residuals_unshifted),
            ):
                ends = pix + principal
                line = np.cross(np.append(ends[0], 1), np.append(ends[1], 1))
                line /= np.linalg.norm(line[:2])
                out.extend(abs(line @ np.append(x, 1)) for x in strip)
    assert len(residuals) > 40
    # σ = 0.05 px segments: the 3-D view's projection of the logged estimate meets the logged
    # 2-D segments to the reprojection residual, far below the 0.5 px shift of the conventions.
    assert np.median(residuals) < 0.1 and np.max(residuals) < 0.3
    assert np.median(residuals_unshifted) > 3 * np.median(residuals)


# --------------------------------------------------------------------------- batch


def test_batch_logs_every_iteration_with_decreasing_cost(noisy_log, tmp_path):
    path = tmp_path / "batch.rrd"
    with viz.RerunRecorder(path, blueprint=viz.default_blueprint(True, iterations=True)) as rec_:
        result = viz.replay_batch(
            noisy_log.header, noisy_log.frames, rec_, noisy_log.groundtruth, max_iterations=6
        )
    rec = Recording(path)
    costs = rec.series("plots/cost", "Scalars:scalars", "iteration")
    assert sorted(costs) == result.iterations_logged == list(range(len(costs)))
    assert len(costs) >= 3
    values = [costs[i][0] for i in sorted(costs)]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(values, values[1:], strict=False))
    # Iteration 0 is the initial guess: the graph error there, computed independently.
    builder = GraphBuilder(noisy_log.header)
    initial = gtsam.Values()
    for frame in noisy_log.frames:
        initial.insert(builder.add_frame(frame).values)
    assert values[0] == pytest.approx(active_graph(builder).error(initial), rel=1e-9)
    assert values[-1] == pytest.approx(active_graph(result.builder).error(result.values), rel=1e-9)
    lines = labelled_strips(rec, viz.LINES_ESTIMATE, "iteration", max(costs))
    final = {
        j: e
        for j, e in zip(
            result.snapshot.landmarks.line_ids,
            result.snapshot.landmarks.endpoints_world,
            strict=True,
        )
    }
    assert set(lines) == set(final)
    for j, strip in lines.items():
        np.testing.assert_allclose(strip, final[j], atol=1e-4)


# --------------------------------------------------------------------------- refine hook


def test_record_refinement_logs_the_map_endpoints(noisy_log, tmp_path):
    refined = refine_frames(noisy_log.header, noisy_log.frames, RefineConfig(mode=Mode.ISAM2))
    path = tmp_path / "refine.rrd"
    saved = viz.record_refinement(
        refined, path, groundtruth=noisy_log.groundtruth, header=noisy_log.header
    )
    assert saved == path and path.exists()
    rec = Recording(path)
    logged = labelled_strips(rec, viz.LINES_ESTIMATE, "iteration", 0)
    expected = {line.id: line.endpoints_world for line in refined.line_map.lines}
    assert set(logged) == set(expected)
    for j, strip in logged.items():
        np.testing.assert_allclose(strip, expected[j], atol=1e-4)
    strip = np.array(rec.series(viz.TRAJECTORY_ESTIMATE, "LineStrips3D:strips", "iteration")[0][0])
    poses = np.array([np.asarray(p.world_T_camera.translation()) for p in refined.line_map.poses])
    np.testing.assert_allclose(strip, poses, atol=1e-4)
    assert viz.record_refinement(refined, None, spawn=False) is None


def test_spawn_without_display_saves_and_says_so(noisy_log, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    refined = refine_frames(noisy_log.header, noisy_log.frames[:8], RefineConfig(mode=Mode.ISAM2))
    saved = viz.record_refinement(refined, None, spawn=True)
    assert saved is not None and saved.exists() and saved.name == "refine.rrd"
    err = capsys.readouterr().err
    assert "cannot start a viewer" in err and "refine.rrd" in err
    assert Recording(saved).series(viz.LINES_ESTIMATE, "LineStrips3D:strips", "iteration")


def test_add_recording_arguments():
    import argparse

    parser = argparse.ArgumentParser()
    viz.add_recording_arguments(parser)
    args = parser.parse_args(["--rrd", "x.rrd", "--spawn"])
    assert args.rrd == "x.rrd" and args.spawn
    args = parser.parse_args([])
    assert args.rrd is None and not args.spawn


# --------------------------------------------------------------------------- robustness


def test_a_failed_replay_leaves_the_target_untouched(noisy_log, tmp_path):
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"old")

    def boom(frame, runner):
        if frame == 3:
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        with viz.RerunRecorder(path) as recorder:
            viz.replay_isam(noisy_log.header, noisy_log.frames, recorder, on_step=boom)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.rrd"]


def test_recorder_needs_a_target():
    from linebackend.errors import LineBackendError

    with pytest.raises(LineBackendError, match="--rrd"):
        viz.RerunRecorder(None, spawn=False)
    with pytest.raises(LineBackendError, match="does not exist"):
        viz.RerunRecorder("/nonexistent/dir/x.rrd")


def test_ramp_colours():
    colours = viz.ramp_colours(np.array([0.0, 0.05, 0.1, 5.0, np.nan]), 0.1)
    assert tuple(colours[0]) == (0, 220, 40)  # green
    assert tuple(colours[1]) == (255, 220, 40)  # yellow at half scale
    assert tuple(colours[2]) == tuple(colours[3]) == (255, 0, 40)  # red at and over full scale
    assert tuple(colours[4]) == viz.COLOUR_UNKNOWN


def test_foot_points_are_orthogonal_projections():
    line = np.array([1.0, -1.0, 0.0])  # x = y
    feet = viz.foot_points(line, np.array([2.0, 0.0, 0.0, 4.0]))
    np.testing.assert_allclose(feet, [1.0, 1.0, 2.0, 2.0])
    assert viz.foot_points(np.array([0.0, 0.0, 1.0]), np.zeros(4)) is None  # line at infinity


def test_backend_runs_without_importing_rerun():
    code = (
        "import sys\n"
        "from linebackend.datasets.synthetic import simulate\n"
        "from linebackend.pipeline import refine_frames\n"
        "import linebackend.visualization as viz, linebackend.cli as cli\n"
        "cli.build_parser()\n"
        "log = simulate('room', frames=6, seed=0)\n"
        "refine_frames(log.header, log.frames)\n"
        "assert 'rerun' not in sys.modules, 'rerun was imported'\n"
    )
    env = dict(os.environ)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr


def test_exact_log_rmse_is_in_pixels_and_equals_the_pipeline(tmp_path):
    """A log stating σ = 0 is weighted with a tiny σ and gated with a nominal one: the plotted
    RMSE must still be pixels (it once mixed the two σ and was off by a factor of 10⁶)."""
    log = simulate("room", frames=12, seed=2,
                   config=ObservationConfig.noise_free(odometry_sigma=(1e-3,) * 6))
    assert log.header.pixel_sigma == 0.0
    path = tmp_path / "exact.rrd"
    with viz.RerunRecorder(path) as recorder:
        viz.replay_isam(log.header, log.frames, recorder, log.groundtruth)
    rmse = Recording(path).series("plots/reprojection_rmse_px", "Scalars:scalars", "frame")
    final = rmse[max(rmse)][0]
    refined = refine_frames(log.header, log.frames, RefineConfig(mode=Mode.ISAM2))
    assert final == pytest.approx(refined.stats.reprojection_rmse_px, rel=1e-6, abs=1e-9)
    assert final < 1e-3  # exact segments: the converged residual is tiny in pixels


def test_refine_batch_records_every_lm_iteration(noisy_log, tmp_path):
    """``refine --mode batch --rrd``: the map after each LM iteration on ``iteration``; the
    lines logged at each iteration equal the pipeline's map of that iterate, the last the map."""
    from linebackend.cli import main
    from linebackend.segment_log import write_segment_log

    log_path = tmp_path / "log.jsonl"
    write_segment_log(log_path, noisy_log.header, noisy_log.frames)
    path = tmp_path / "batch.rrd"
    assert main(["refine", str(log_path), "--out", str(tmp_path / "map.json"), "--mode", "batch",
                 "--rrd", str(path), "--quiet"]) == 0
    refined = refine_frames(noisy_log.header, noisy_log.frames,
                            RefineConfig(mode=Mode.BATCH, record_iterations=True))
    assert len(refined.iteration_maps) == refined.stats.lm_iterations + 1 >= 2
    rec = Recording(path)
    logged = rec.series(viz.LINES_ESTIMATE, "LineStrips3D:labels", "iteration")
    assert sorted(logged) == list(range(len(refined.iteration_maps)))
    for iteration in (0, len(refined.iteration_maps) // 2):
        strips = labelled_strips(rec, viz.LINES_ESTIMATE, "iteration", iteration)
        expected = {line.id: line.endpoints_world
                    for line in refined.iteration_maps[iteration].lines}
        assert set(strips) == set(expected)
        for j, strip in strips.items():
            np.testing.assert_allclose(strip, expected[j], atol=1e-4)
    final = labelled_strips(rec, viz.LINES_ESTIMATE, "iteration", max(logged))
    for line in refined.line_map.lines:
        np.testing.assert_allclose(final[line.id], line.endpoints_world, atol=1e-4)
