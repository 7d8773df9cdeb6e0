"""Tests of the Rerun recordings: read the .rrd back and check what it holds.

Recordings are read with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41) and compared with
independent computations: a second, separately run iSAM2 on the same frames (its poses, lines,
observation states and residuals), the map of :mod:`linebackend.pipeline` (lines, extents,
quality flags), the ground truth of the synthetic log (projected by hand through the logged
transform and pinhole), and ``graph.error`` of the batch graph.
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
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import GraphBuilder, line_from_orthonormal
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


    def children(self, prefix: str) -> list[str]:
        """Entities below ``prefix`` (bucket or chunk entities), by their numeric suffix."""
        start = "/" + prefix + "/"
        found = {e for e in self.entities() if e.startswith(start) and "/" not in e[len(start):]}
        return sorted(found, key=lambda e: int(e[len(start):]))

    def latest_at(self, entity: str, timeline: str, time: int) -> dict[str, object]:
        """Rerun's latest-at of one entity (path with a leading ``/``): ``{component: value}``.

        The components of its last row at a time ≤ ``time`` on ``timeline``; empty when that
        row is an ``rr.Clear`` or there is none. Rows of one time: the last one in the file.
        """
        best: tuple[int, int] | None = None
        rows: dict[str, object] = {}
        order = 0
        for (ent, component), values in self.rows.items():
            if ent != entity:
                continue
            for stamp, value in values:
                order += 1
                t = stamp.get(timeline)
                if t is None or t > time or value is None:
                    continue
                if best is None or t > best[0]:
                    best, rows = (t, order), {}
                if t == best[0]:
                    rows[component] = value
        if "Clear:is_recursive" in rows:
            return {}
        return rows


def times_logged(rec: Recording, prefix: str, timeline: str) -> list[int]:
    """The times at which any entity below ``prefix`` was logged (sorted)."""
    times = set()
    for entity in rec.children(prefix):
        for (ent, _), values in rec.rows.items():
            if ent == entity:
                times.update(s[timeline] for s, _ in values if timeline in s)
    return sorted(times)


def class_rows(rec: Recording, entity: str, timeline: str, time: int) -> dict[str, list]:
    """The lines of one class entity at ``time`` (latest-at of each of its buckets), joined:
    ``{"strips": [...], "labels": [...], "colors": [...], "radii": [...]}``."""
    out: dict[str, list] = defaultdict(list)
    for bucket in rec.children(entity):
        rows = rec.latest_at(bucket, timeline, time)
        strips = rows.get("LineStrips3D:strips", [])
        if not strips:
            continue
        for key in ("strips", "labels", "colors"):
            values = rows.get(f"LineStrips3D:{key}", [])
            assert len(values) == len(strips), (bucket, key)
            out[key].extend(values)
        radii = rows["LineStrips3D:radii"]
        out["radii"].extend(radii if len(radii) > 1 else radii * len(strips))
    return out


def trajectory_at(rec: Recording, entity: str, timeline: str, time: int) -> np.ndarray:
    """``(k, 3)`` polyline of a chunked trajectory at ``time`` (chunks share their ends)."""
    parts = []
    for c, chunk in enumerate(rec.children(entity)):
        assert chunk.endswith(f"/{c}"), chunk
        strips = rec.latest_at(chunk, timeline, time).get("LineStrips3D:strips", [])
        if not strips:
            break
        assert len(strips) == 1
        part = np.array(strips[0], dtype=float)
        parts.append(part if c == 0 else part[1:])
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def labelled_strips(rec: Recording, entity: str, timeline: str, time: int) -> dict[int, np.ndarray]:
    """``{line id: (2, 3) strip}`` of one line entity at one time (empty when cleared)."""
    rows = class_rows(rec, entity, timeline, time)
    return {
        int(label.split()[0]): np.array(strip)
        for label, strip in zip(rows["labels"], rows["strips"], strict=True)
    }


def drawn_lines(rec: Recording, timeline: str, time: int) -> dict[int, dict]:
    """Every estimated line at one time, from all line entities: strip, label, entity, colour."""
    out: dict[int, dict] = {}
    for entity in (viz.LINES_ESTIMATE, viz.LINES_LINE_ONLY, viz.LINES_WEAK):
        rows = class_rows(rec, entity, timeline, time)
        for k, (label, strip) in enumerate(zip(rows["labels"], rows["strips"], strict=True)):
            line_id = int(label.split()[0])
            assert line_id not in out, f"line {line_id} drawn twice"
            out[line_id] = {
                "strip": np.array(strip),
                "label": label,
                "entity": entity,
                "colour": rows["colors"][k],
                "radius": rows["radii"][k],
            }
    return out


def packed_rgb(colour: tuple[int, int, int]) -> int:
    """Rerun's packed RGBA (0xRRGGBBAA, opaque) of an RGB triple."""
    r, g, b = colour
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def expected_entity_and_label(line) -> tuple[str, str]:
    """Where a :class:`MapLine` belongs, by its own flags (the rule of docs/rerun.md)."""
    kind = "landmark" if line.in_graph else "line-only"
    if line.quality == "weak":
        entity = viz.LINES_WEAK
    else:
        entity = viz.LINES_ESTIMATE if line.in_graph else viz.LINES_LINE_ONLY
    return entity, f"{line.id} {line.quality} {kind}"


def observation_of(track, frame: int, row: int):
    """Index of the observation of ``track`` made by file row ``row`` of ``frame``, or None."""
    hits = [k for k in range(len(track)) if track.frames[k] == frame and track.rows[k] == row]
    assert len(hits) <= 1
    return hits[0] if hits else None


def row_classes(builder, frame) -> list[str]:
    """The image class each segment of ``frame`` must be drawn in, from the builder's states."""
    classes = []
    for track_id, row in zip(frame.track_ids.tolist(), frame.row_indices().tolist(), strict=True):
        track = builder.tracks.get(int(track_id)) if track_id >= 0 else None
        obs = observation_of(track, frame.frame, row) if track is not None else None
        state = track.states[obs].value if obs is not None else "none"
        classes.append(
            {
                "active": viz.SEGMENTS_INLIERS,
                "removed": viz.SEGMENTS_OUTLIERS,
                "rejected": viz.SEGMENTS_OUTLIERS,
                "duplicate": viz.SEGMENTS_DUPLICATES,
            }.get(state, viz.SEGMENTS_UNUSED)
        )
    return classes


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
    # Seed and outlier rate chosen so that the run has every observation state on the frame
    # timeline (a removed and a duplicate observation; checked by the partition test) and a
    # final map with good landmarks, good and weak line-only lines (checked where used).
    return simulate("room", frames=FRAMES, seed=7, config=ObservationConfig(outlier_rate=0.12))


@pytest.fixture(scope="module")
def refined(noisy_log):
    """The pipeline's iSAM2 map of the noisy log (independent of the recording code)."""
    return refine_frames(noisy_log.header, noisy_log.frames, RefineConfig(mode=Mode.ISAM2))


@pytest.fixture(scope="module")
def independent_run(noisy_log):
    """A second iSAM2 run: per step the camera centres and the image class of every segment."""
    builder = GraphBuilder(noisy_log.header)
    runner = IsamRunner(builder)
    positions, classes = {}, {}
    for frame in noisy_log.frames:
        runner.step(frame)
        positions[frame.frame] = np.array(
            [np.asarray(runner.estimate.atPose3(pose_key(f)).translation()) for f in builder.frames]
        )
        classes[frame.frame] = row_classes(builder, frame)
    runner.finish()
    positions[FRAMES] = np.array(
        [np.asarray(runner.estimate.atPose3(pose_key(f)).translation()) for f in builder.frames]
    )
    classes[FRAMES] = row_classes(builder, noisy_log.frames[-1])
    return positions, classes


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
        viz.trajectory_chunk(viz.TRAJECTORY_ESTIMATE, 0),
        viz.trajectory_chunk(viz.TRAJECTORY_ODOMETRY, 0),
        viz.trajectory_chunk(viz.TRAJECTORY_GROUNDTRUTH, 0),
        viz.CAMERA,
        viz.IMAGE,
        viz.SEGMENTS_INLIERS,
        viz.SEGMENTS_OUTLIERS,
        viz.SEGMENTS_DUPLICATES,
        viz.SEGMENTS_UNUSED,
        viz.REPROJECTIONS,
        viz.LINES_GROUNDTRUTH,
        *(f"plots/{n}" for n in viz.PLOT_NAMES),
    }
    assert {"/" + e for e in expected} <= rec.entities()
    for entity in viz.LINE_ENTITIES:  # the lines of a class in buckets of ids
        assert rec.children(entity), entity
    frames = times_logged(rec, viz.TRAJECTORY_ESTIMATE, "frame")
    assert frames == list(range(FRAMES + 1))  # every frame, and the state after finish()
    assert sorted(rec.series(viz.CAMERA, "Transform3D:translation", "frame")) == list(range(FRAMES))
    assert rec.blueprints, "the default blueprint was not saved"


def test_trajectory_grows_and_equals_an_independent_isam_run(isam_replay, independent_run):
    result, rec, _ = isam_replay
    positions, _ = independent_run
    for frame, expected in positions.items():
        logged = trajectory_at(rec, viz.TRAJECTORY_ESTIMATE, "frame", frame)
        if frame == 0:  # one pose: drawn as a degenerate strip
            logged = logged[:1]
        assert logged.shape == expected.shape
        # within the visible threshold at every frame, exact after finish()
        tolerance = viz.VISIBLE_THRESHOLD_M if frame < FRAMES else 0.0
        np.testing.assert_allclose(logged, expected, atol=tolerance + F32_TOL * 10, rtol=F32_TOL)
    assert sorted(positions) == list(range(FRAMES + 1))  # every step, and after finish()


def test_map_at_every_frame_is_the_backends_map_within_the_threshold(isam_replay, noisy_log):
    """Latest-at at every frame against the exact map of an independent iSAM2 run at that frame
    (:func:`viz.snapshot_from_values`): the same lines, with the same labels (quality flag and
    kind); every drawn end within the visible threshold of the current line; the lines observed
    in that frame (re-made from their views) drawn exactly as the exact map draws them."""
    _, rec, _ = isam_replay
    builder = GraphBuilder(noisy_log.header)
    runner = IsamRunner(builder)
    exact_checked = 0
    for frame in noisy_log.frames:
        runner.step(frame)
        exact = viz.snapshot_from_values(builder, runner.estimate).landmarks
        logged = drawn_lines(rec, "frame", frame.frame)
        assert set(logged) == set(exact.line_ids.tolist()), frame.frame
        seen = set(frame.track_ids.tolist())
        for k, (line_id, label) in enumerate(zip(exact.line_ids.tolist(), exact.labels(),
                                                 strict=True)):
            drawn = logged[line_id]
            assert drawn["label"] == label, (frame.frame, line_id)
            d, m = exact.directions[k], exact.moments[k]
            off = np.linalg.norm(np.cross(drawn["strip"], d) - m, axis=1)
            assert off.max() <= viz.VISIBLE_THRESHOLD_M + 1e-4, (frame.frame, line_id)
            if line_id in seen:
                np.testing.assert_allclose(drawn["strip"], exact.endpoints_world[k], atol=1e-4)
                exact_checked += 1
    assert exact_checked >= 15


def test_line_buckets_clear_removed_lines_and_move_lines_between_classes(tmp_path):
    """Only changed buckets are logged; a removed line disappears (its bucket cleared when
    empty), a line whose flag changes leaves its old class; latest-at gives the state."""
    path = tmp_path / "buckets.rrd"

    def line(entity, x, quality="good"):
        return viz.DrawnLine(entity, np.array([[x, 0.0, 0.0], [x, 1.0, 0.0]]), (0, 220, 40),
                             0.0, f"{int(x)} {quality} landmark", viz.RADIUS_LANDMARK)

    with viz.RerunRecorder(path) as recorder:
        recorder.set_frame(0)
        first = {1: line(viz.LINES_ESTIMATE, 1), 2: line(viz.LINES_ESTIMATE, 2),
                 40: line(viz.LINES_ESTIMATE, 40)}
        assert recorder.log_lines(first, viz.Thresholds.visible()) == 2  # buckets 0 and 1
        recorder.set_frame(1)
        moved = dict(first)
        moved[2] = line(viz.LINES_ESTIMATE, 2.001)  # below the threshold: nothing logged
        assert recorder.log_lines(moved, viz.Thresholds.visible()) == 0
        recorder.set_frame(2)
        second = {1: line(viz.LINES_WEAK, 1, "weak"), 2: first[2]}  # 40 removed, 1 weak
        assert recorder.log_lines(second, viz.Thresholds.visible()) == 3
    rec = Recording(path)
    assert set(drawn_lines(rec, "frame", 0)) == set(drawn_lines(rec, "frame", 1)) == {1, 2, 40}
    final = drawn_lines(rec, "frame", 2)
    assert set(final) == {1, 2}
    assert final[1]["entity"] == viz.LINES_WEAK and final[2]["entity"] == viz.LINES_ESTIMATE
    assert rec.latest_at("/" + viz.line_bucket(viz.LINES_ESTIMATE, 40), "frame", 2) == {}
    assert rec.latest_at("/" + viz.line_bucket(viz.LINES_ESTIMATE, 40), "frame", 1)


def test_recording_size_is_linear_in_frames(tmp_path):
    """Bytes per frame of a replay at 2N frames at most 1.3× those at N (the old recording,
    which logged the whole map and trajectories at every frame, grew per frame with N)."""
    sizes = {}
    for frames in (24, 48):
        log = simulate("room", frames=frames, seed=3, config=ObservationConfig())
        path = tmp_path / f"room{frames}.rrd"
        with viz.RerunRecorder(path) as recorder:
            viz.replay_isam(log.header, log.frames, recorder, log.groundtruth)
        sizes[frames] = path.stat().st_size / frames
    assert sizes[48] <= 1.3 * sizes[24], sizes


def test_odometry_trajectory_is_dead_reckoning(isam_replay, noisy_log):
    _, rec, _ = isam_replay
    strip = trajectory_at(rec, viz.TRAJECTORY_ODOMETRY, "frame", FRAMES - 1)
    chain = [noisy_log.frames[0].world_T_camera]
    for frame in noisy_log.frames[1:]:
        chain.append(chain[-1].compose(frame.previous_T_current))
    expected = np.array([np.asarray(p.translation()) for p in chain])
    np.testing.assert_allclose(strip, expected, atol=1e-4)
    gt = trajectory_at(rec, viz.TRAJECTORY_GROUNDTRUTH, "frame", FRAMES - 1)
    true = np.array(
        [np.asarray(noisy_log.groundtruth.poses[f].translation()) for f in range(FRAMES)]
    )
    np.testing.assert_allclose(gt, true, atol=1e-4)


def test_final_line_endpoints_equal_the_pipeline_map(isam_replay, refined):
    """The replay's last step (after finish()) holds the pipeline's map: every line, landmarks
    and line-only estimates, with its extent, in the entity and with the label of its flags."""
    result, rec, _ = isam_replay
    logged = drawn_lines(rec, "frame", FRAMES)
    map_lines = {line.id: line for line in refined.line_map.lines}
    assert set(logged) == set(map_lines)
    kinds = {(line.quality, line.in_graph) for line in map_lines.values()}
    # the fixture's map has every kind the viewer distinguishes but weak landmarks (see
    # test_record_refinement_shows_the_quality_flag for those)
    assert {("good", True), ("good", False), ("weak", False)} <= kinds
    assert sum(line.in_graph for line in map_lines.values()) >= 10
    for line_id, drawn in logged.items():
        line = map_lines[line_id]
        np.testing.assert_allclose(drawn["strip"], line.endpoints_world, atol=1e-4,
                                   err_msg=str(line_id))
        assert (drawn["entity"], drawn["label"]) == expected_entity_and_label(line)


def test_logged_lines_lie_on_the_true_lines(isam_replay, noisy_log):
    """Against the truth: the good landmarks' endpoints close to the true (infinite) lines;
    colours by error; weak lines, whatever their error, violet."""
    _, rec, _ = isam_replay
    logged = labelled_strips(rec, viz.LINES_ESTIMATE, "frame", FRAMES)
    assert len(logged) >= 10

    def worst_distance(line_id: int, strip: np.ndarray) -> float:
        p, q = noisy_log.groundtruth.lines[line_id]
        d = (q - p) / np.linalg.norm(q - p)
        return max(float(np.linalg.norm(np.cross(x - p, d))) for x in strip)

    distances = [worst_distance(j, strip) for j, strip in logged.items()]
    assert np.median(distances) < 0.15  # 16 noisy frames, σ = 1 px: a few cm typical
    # Colours by error: the line farthest from its truth is the reddest (least green).
    colours = class_rows(rec, viz.LINES_ESTIMATE, "frame", FRAMES)["colors"]
    assert len(colours) == len(logged)
    green = np.array([(c >> 16) & 0xFF for c in colours])  # packed RGBA: 0xRRGGBBAA
    assert green[int(np.argmax(distances))] <= green[int(np.argmin(distances))]
    weak = class_rows(rec, viz.LINES_WEAK, "frame", FRAMES)["colors"]
    assert weak and set(weak) == {packed_rgb(viz.COLOUR_WEAK)}


def test_landmark_count_plot_equals_logged_lines(isam_replay, refined):
    _, rec, _ = isam_replay
    counts = rec.series("plots/landmarks", "Scalars:scalars", "frame")
    weak_counts = rec.series("plots/weak_lines", "Scalars:scalars", "frame")
    for frame, value in counts.items():
        lines = drawn_lines(rec, "frame", frame)
        assert value[0] == sum(d["label"].endswith(" landmark") for d in lines.values()), frame
        assert weak_counts[frame][0] == sum(d["entity"] == viz.LINES_WEAK for d in lines.values())
    assert counts[FRAMES][0] == sum(line.in_graph for line in refined.line_map.lines) > 0
    assert weak_counts[FRAMES][0] == refined.stats.weak_lines > 0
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


def test_final_rmse_and_ate_equal_the_pipeline(isam_replay, noisy_log, refined):
    from linebackend.evaluation import evaluate_map

    _, rec, _ = isam_replay
    rmse = rec.series("plots/reprojection_rmse_px", "Scalars:scalars", "frame")[FRAMES][0]
    assert rmse == pytest.approx(refined.stats.reprojection_rmse_px, rel=1e-9)
    ate = rec.series("plots/ate_m", "Scalars:scalars", "frame")[FRAMES][0]
    report = evaluate_map(refined.line_map, noisy_log.groundtruth)
    assert ate == pytest.approx(report.ate_rmse_m, rel=1e-6)
    # the line metrics are over every line of the map, line-only estimates included
    angle = rec.series("plots/line_angle_deg", "Scalars:scalars", "frame")[FRAMES][0]
    assert angle == pytest.approx(report.line_angle_deg_median, rel=1e-6)


def test_image_segments_partition_each_frame_by_observation_state(
    isam_replay, noisy_log, independent_run
):
    """Every segment of a frame is drawn exactly once, in the class of its observation's state
    in an independent run at that step (active: inliers; removed, rejected: outliers;
    duplicate: duplicates; pending, unassociated, skipped: unused); after finish() (time
    FRAMES) the last frame's segments by their final states."""
    _, rec, _ = isam_replay
    _, classes = independent_run
    entities = (viz.SEGMENTS_INLIERS, viz.SEGMENTS_OUTLIERS, viz.SEGMENTS_DUPLICATES,
                viz.SEGMENTS_UNUSED)
    series = {entity: rec.series(entity, "LineStrips2D:strips", "frame") for entity in entities}
    seen = defaultdict(int)
    steps = [(frame.frame, frame) for frame in noisy_log.frames] + [(FRAMES, noisy_log.frames[-1])]
    for time, frame in steps:
        shifted = frame.segments_px + viz.PIXEL_CENTRE_OFFSET_PX
        drawn_in: dict[int, str] = {}
        for entity, rows in series.items():
            for strip in rows.get(time, []):
                gap = np.abs(shifted - np.array(strip).reshape(-1)).max(axis=1)
                # segments are unique within a frame here, so the closest row is the one drawn
                row = int(np.argmin(gap))
                assert gap[row] < 1e-3 and row not in drawn_in, (time, entity)
                drawn_in[row] = entity
        assert len(drawn_in) == len(frame.segments_px), time
        expected = classes[time]
        assert [drawn_in[row] for row in range(len(expected))] == expected, time
        for entity in expected:
            seen[entity] += 1
    # every class occurred in this log (else the test would not check it)
    assert all(seen[entity] > 0 for entity in entities), dict(seen)


def project_line_by_hand(K, pose: gtsam.Pose3, d, m) -> np.ndarray:
    """Image line (a, b, c), a² + b² = 1, through the projections of two points of (d, m)."""
    p0 = np.cross(d, m)
    points = np.array([p0, p0 + d])
    rotation, t = pose.rotation().matrix(), np.asarray(pose.translation())
    cam = (points - t) @ rotation
    pix = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    line = np.cross(np.append(pix[0], 1.0), np.append(pix[1], 1.0))
    return line / np.linalg.norm(line[:2])


def test_reprojections_are_feet_on_the_projected_estimate(isam_replay, noisy_log, refined):
    """After finish(): one reprojection per segment of the last frame whose track is a map line
    (landmark or line-only), the feet of its endpoints on the map line projected by hand with
    the map's pose; labelled and coloured by the line's quality flag."""
    result, rec, _ = isam_replay
    last = noisy_log.frames[-1]
    repro = rec.series(viz.REPROJECTIONS, "LineStrips2D:strips", "frame")[FRAMES]
    labels = rec.series(viz.REPROJECTIONS, "LineStrips2D:labels", "frame")[FRAMES]
    colours = rec.series(viz.REPROJECTIONS, "LineStrips2D:colors", "frame")[FRAMES]
    assert len(repro) == len(labels) == len(colours) > 0
    K = noisy_log.header.camera.K
    pose = refined.line_map.pose_by_frame()[last.frame]
    map_lines = refined.line_map.line_by_id()
    # expected: the segments of the last frame observed by a map line's track
    expected = defaultdict(list)
    for track_id, row, segment in zip(
        last.track_ids.tolist(), last.row_indices().tolist(), last.segments_px, strict=True
    ):
        track = result.builder.tracks.get(track_id)
        if track_id in map_lines and observation_of(track, last.frame, row) is not None:
            expected[track_id].append(segment)
    assert sum(len(v) for v in expected.values()) == len(repro)
    weak_seen = 0
    for strip, label, colour in zip(repro, labels, colours, strict=True):
        j = int(label.split()[0])
        line = map_lines[j]
        assert label == expected_entity_and_label(line)[1]
        want = viz.COLOUR_WEAK if line.quality == "weak" else viz.COLOUR_REPROJECTION
        assert colour == packed_rgb(want), label
        weak_seen += line.quality == "weak"
        image_line = project_line_by_hand(K, pose, line.direction, line.moment)
        feet = np.array(strip, dtype=float) - viz.PIXEL_CENTRE_OFFSET_PX
        for x in feet:  # on the projected line
            assert abs(image_line @ np.append(x, 1.0)) < 1e-2, label
        # ... at the feet of the endpoints of one of the track's segments in this frame
        gaps = []
        for segment in expected[j]:
            ends = np.asarray(segment, dtype=float).reshape(2, 2)
            hand = ends - np.outer(ends @ image_line[:2] + image_line[2], image_line[:2])
            gaps.append(np.abs(hand - feet).max())
        assert min(gaps) < 1e-2, label
    assert weak_seen > 0


# --------------------------------------------------------------------------- conventions


def test_conventions_make_image_and_3d_view_agree(noise_free_log, tmp_path):
    """Project the logged 3-D lines through the logged transform and pinhole, Rerun's way.

    For every logged inlier segment (an active observation, so its line is a landmark of the
    graph) the distance of its endpoints to the projection of the landmark's logged 3-D strip
    must be the backend's own reprojection residual of that observation at that step (an
    independent iSAM2 run, projected by hand), to float32 precision; without the +0.5 px shift
    it is not. The residual itself is a property of the estimate, not of the conventions: the
    online estimate of a just initialised line can be off by several σ (0.44 px at σ = 0.05 px,
    frame 4 here; the strict gate runs on the converged estimate), so it is not bounded here
    beyond its median. Line-only estimates have no inlier segments and are not involved.
    """
    path = tmp_path / "nf.rrd"
    with viz.RerunRecorder(path) as recorder:
        viz.replay_isam(  # exact: the strips are the landmarks at each step
            noise_free_log.header, noise_free_log.frames, recorder, noise_free_log.groundtruth,
            thresholds=viz.EXACT,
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
    # the independent run: the estimate after each step
    builder = GraphBuilder(noise_free_log.header)
    runner = IsamRunner(builder)
    residuals, residuals_unshifted, backend = [], [], []
    for frame in noise_free_log.frames:
        runner.step(frame)
        f = frame.frame
        rotation = quat_xyzw_to_matrix(quaternions[f][0])
        t = np.array(translations[f][0])
        lines = {j: d for j, d in drawn_lines(rec, "frame", f).items()
                 if d["label"].endswith(" landmark")}
        pose = runner.estimate.atPose3(pose_key(f))
        for strip in inliers.get(f, []):
            strip = np.array(strip)
            raw = strip.reshape(-1) - 0.5
            row = int(np.argmin(np.abs(frame.segments_px - raw).sum(axis=1)))
            track_id = int(frame.track_ids[row])
            # the logged estimated 3-D segment of this observation's landmark
            segment_world = lines[track_id]["strip"]
            assert np.linalg.norm(segment_world[1] - segment_world[0]) > 1e-3, track_id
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
            # the backend's residual of the same observation (log pixels, no shift)
            d, m = line_from_orthonormal(runner.estimate.atRot3(line_u_key(track_id)),
                                         runner.estimate.atRot2(line_w_key(track_id)))
            m = m + np.cross(runner.builder.anchor_of(track_id), d)  # moment about the anchor
            image_line = project_line_by_hand(noise_free_log.header.camera.K, pose, d, m)
            backend.extend(abs(image_line @ np.append(x, 1)) for x in frame.segments_px[row]
                           .reshape(2, 2))
    assert len(residuals) > 40
    residuals, backend = np.array(residuals), np.array(backend)
    # float32 positions in the file: agreement to a few thousandths of a pixel
    np.testing.assert_allclose(residuals, backend, atol=5e-3)
    # σ = 0.05 px segments: the median residual is far below the 0.5 px shift of the
    # conventions, and without the shift the two views disagree by it.
    assert np.median(residuals) < 0.1
    assert np.median(residuals_unshifted) > 3 * np.median(residuals)
    assert np.median(np.abs(np.array(residuals_unshifted) - backend)) > 0.1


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
    lines = {j: d["strip"] for j, d in drawn_lines(rec, "iteration", max(costs)).items()}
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


def test_record_refinement_logs_the_map_endpoints(noisy_log, refined, tmp_path):
    path = tmp_path / "refine.rrd"
    saved = viz.record_refinement(
        refined, path, groundtruth=noisy_log.groundtruth, header=noisy_log.header
    )
    assert saved == path and path.exists()
    rec = Recording(path)
    logged = drawn_lines(rec, "iteration", 0)
    expected = {line.id: line.endpoints_world for line in refined.line_map.lines}
    assert set(logged) == set(expected)
    for j, drawn in logged.items():
        np.testing.assert_allclose(drawn["strip"], expected[j], atol=1e-4)
    strip = trajectory_at(rec, viz.TRAJECTORY_ESTIMATE, "iteration", 0)
    poses = np.array([np.asarray(p.world_T_camera.translation()) for p in refined.line_map.poses])
    np.testing.assert_allclose(strip, poses, atol=1e-4)
    assert viz.record_refinement(refined, None, spawn=False) is None


def test_record_refinement_shows_the_quality_flag(refined, tmp_path):
    """Read back: each map line in the entity of its flags (good landmarks, good line-only,
    weak), labelled ``"<id> <good|weak> <landmark|line-only>"``, weak ones violet and thin,
    line-only ones thinner than landmarks; the flags as the map file has them (read back from
    JSON), including a weak landmark, which this log's map lacks (made by hand)."""
    import dataclasses

    from linebackend.map_io import LineMap, read_map, write_map

    lines = list(refined.line_map.lines)
    landmark = next(k for k, line in enumerate(lines) if line.in_graph)
    lines[landmark] = dataclasses.replace(lines[landmark], quality="weak")
    map_path = tmp_path / "map.json"
    write_map(map_path, LineMap(refined.line_map.poses, tuple(lines), refined.line_map.stats))
    line_map = read_map(map_path)
    path = viz.record_refinement(line_map, tmp_path / "flags.rrd")
    logged = drawn_lines(Recording(path), "iteration", 0)
    by_id = line_map.line_by_id()
    assert set(logged) == set(by_id)
    seen = defaultdict(int)
    for j, drawn in logged.items():
        line = by_id[j]
        entity, label = expected_entity_and_label(line)
        assert (drawn["entity"], drawn["label"]) == (entity, label)
        seen[(line.quality, line.in_graph)] += 1
        if line.quality == "weak":
            assert drawn["colour"] == packed_rgb(viz.COLOUR_WEAK), label
        else:
            assert drawn["colour"] != packed_rgb(viz.COLOUR_WEAK), label
    assert set(seen) == {("good", True), ("good", False), ("weak", True), ("weak", False)}
    # widths (Rerun stores ui points as negative radii): landmarks widest
    width = {d["entity"]: abs(d["radius"]) for d in logged.values()}
    assert width[viz.LINES_ESTIMATE] > width[viz.LINES_LINE_ONLY] > 0
    assert width[viz.LINES_ESTIMATE] > width[viz.LINES_WEAK] > 0
    rec = Recording(path)
    assert rec.series("plots/weak_lines", "Scalars:scalars", "iteration")[0][0] == sum(
        line.quality == "weak" for line in line_map.lines
    )
    assert rec.series("plots/landmarks", "Scalars:scalars", "iteration")[0][0] == sum(
        line.in_graph for line in line_map.lines
    )


def test_spawn_without_display_saves_and_says_so(noisy_log, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    refined = refine_frames(noisy_log.header, noisy_log.frames[:8], RefineConfig(mode=Mode.ISAM2))
    saved = viz.record_refinement(refined, None, spawn=True)
    assert saved is not None and saved.exists() and saved.name == "refine.rrd"
    err = capsys.readouterr().err
    assert "cannot start a viewer" in err and "refine.rrd" in err
    assert drawn_lines(Recording(saved), "iteration", 0)


def test_add_recording_arguments():
    import argparse

    parser = argparse.ArgumentParser()
    viz.add_recording_arguments(parser)
    args = parser.parse_args(["--rrd", "x.rrd", "--spawn"])
    assert args.rrd == "x.rrd" and args.spawn
    args = parser.parse_args([])
    assert args.rrd is None and not args.spawn


# --------------------------------------------------------------------------- robustness


@pytest.mark.parametrize("parallel", [False, True], ids=["one_process", "recording_process"])
def test_a_failed_replay_leaves_the_target_untouched(noisy_log, tmp_path, parallel):
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"old")

    def boom(frame, runner):
        if frame == 3:
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        with viz.RerunRecorder(path) as recorder:
            viz.replay_isam(noisy_log.header, noisy_log.frames, recorder, on_step=boom,
                            parallel=parallel)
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
    logged = times_logged(rec, viz.TRAJECTORY_ESTIMATE, "iteration")
    assert logged == list(range(len(refined.iteration_maps)))
    # the last iterate's map is replaced by the final map (with the line-only estimates)
    for iteration in sorted({0, (len(refined.iteration_maps) - 1) // 2}):
        strips = drawn_lines(rec, "iteration", iteration)
        expected = {line.id: line for line in refined.iteration_maps[iteration].lines}
        assert set(strips) == set(expected)
        for j, drawn in strips.items():
            np.testing.assert_allclose(drawn["strip"], expected[j].endpoints_world, atol=1e-4)
            assert (drawn["entity"], drawn["label"]) == expected_entity_and_label(expected[j])
    final = drawn_lines(rec, "iteration", max(logged))
    assert set(final) == {line.id for line in refined.line_map.lines}
    for line in refined.line_map.lines:
        np.testing.assert_allclose(final[line.id]["strip"], line.endpoints_world, atol=1e-4)
        assert (final[line.id]["entity"], final[line.id]["label"]) == expected_entity_and_label(
            line
        )
