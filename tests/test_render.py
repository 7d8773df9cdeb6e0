"""Render mode: OpenCV's LSD on rendered frames recovers most visible lines."""

from __future__ import annotations

import numpy as np

from linebackend.datasets.observation import ObservationConfig, ObservationMode
from linebackend.datasets.render import (
    associate_detections,
    detect_segments,
    merge_stroke_edges,
)
from linebackend.datasets.synthetic import simulate
from linebackend.types import EUROC_LIKE_CAMERA


class FakeDetector:
    def __init__(self, result):
        self.result = result

    def detect(self, image):
        return self.result


def test_detect_segments_normalises_opencv_4_and_5_outputs():
    image = np.zeros((10, 10), np.uint8)
    four = np.arange(8, dtype=np.float32).reshape(2, 1, 4)
    for result in ((four, None, None, None), (four.reshape(2, 4), None, None, None)):
        out = detect_segments(image, FakeDetector(result))
        assert out.shape == (2, 4) and out.dtype == np.float64
    assert detect_segments(image, FakeDetector((None, None, None, None))).shape == (0, 4)


def test_lsd_finds_a_drawn_step_edge_at_the_right_place():
    image = np.full((120, 200), 150, np.uint8)
    image[:, 100:] = 50  # the edge between columns 99 and 100: x = 99.5 in pixel-centre terms
    found = detect_segments(image)
    assert len(found) >= 1
    best = found[np.argmax(np.abs(found[:, 3] - found[:, 1]))]
    assert abs(best[0] - 99.5) < 0.1 and abs(best[2] - 99.5) < 0.1


def test_stroke_edges_merge_into_the_centre_line():
    edges = np.array([[10.0, 48.4, 200.0, 48.4], [200.0, 51.6, 12.0, 51.6], [10.0, 90, 60, 90]])
    merged = merge_stroke_edges(edges, 4.0)
    assert len(merged) == 2
    centre = merged[np.argmin(np.abs(merged[:, 1] - 50.0))]
    np.testing.assert_allclose(centre[[1, 3]], [50.0, 50.0], atol=1e-9)
    assert min(centre[0], centre[2]) == 10.0 and max(centre[0], centre[2]) == 200.0


def test_association_gates():
    truth = np.array([[0.0, 0.0, 100.0, 0.0], [0.0, 50.0, 100.0, 50.0]])
    ids = np.array([7, 9])
    detections = np.array(
        [
            [10.0, 1.0, 90.0, 1.5],  # close to line 7
            [10.0, 48.0, 60.0, 49.0],  # close to line 9
            [10.0, 10.0, 90.0, 10.0],  # too far from both
            [10.0, 0.0, 90.0, 20.0],  # wrong angle
            [150.0, 0.0, 250.0, 0.0],  # collinear with 7 but no overlap
        ]
    )
    out = associate_detections(detections, ids, truth, angle_gate_deg=3.0, distance_gate_px=3.0)
    np.testing.assert_array_equal(out, [7, 9, -1, -1, -1])


def test_render_mode_recovers_most_visible_lines():
    config = ObservationConfig(mode=ObservationMode.RENDER, miss_rate=0.0)
    log = simulate("room", frames=6, seed=0, config=config)
    recalls = []
    for obs in log.observations:
        detected = set(obs.source_line_ids[obs.source_line_ids >= 0].tolist())
        visible = set(obs.visible_line_ids.tolist())
        recalls.append(len(detected & visible) / len(visible))
    recall = float(np.mean(recalls))
    print(f"render mode recall of visible lines: {recall:.3f}")
    assert recall > 0.8
    width, height = EUROC_LIKE_CAMERA.width, EUROC_LIKE_CAMERA.height
    for frame, obs in zip(log.frames, log.observations, strict=True):
        seg = frame.segments_px
        assert np.all(np.isfinite(seg))
        assert np.all(
            np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) >= config.min_length_px
        )
        assert np.all(seg[:, [0, 2]] >= 0) and np.all(seg[:, [0, 2]] <= width - 1)
        assert np.all(seg[:, [1, 3]] >= 0) and np.all(seg[:, [1, 3]] <= height - 1)
        # associated detections lie close to their true line (median well under a pixel)
        pose = log.groundtruth.poses[frame.frame]
        K_inv_T = np.linalg.inv(EUROC_LIKE_CAMERA.K).T
        dists = []
        for line_id, s in zip(obs.source_line_ids, seg, strict=True):
            if line_id < 0:
                continue
            p, q = log.groundtruth.lines[int(line_id)]
            line = K_inv_T @ np.cross(pose.transformTo(p), pose.transformTo(q))
            line /= np.hypot(line[0], line[1])
            dists += [abs(line @ [s[0], s[1], 1]), abs(line @ [s[2], s[3], 1])]
        assert np.median(dists) < 0.6
    assert log.header.extra["generator"]["observations"] == "render"


def test_render_mode_is_deterministic():
    config = ObservationConfig(mode=ObservationMode.RENDER, outlier_rate=0.1)
    a = simulate("corridor", frames=3, seed=4, config=config)
    b = simulate("corridor", frames=3, seed=4, config=config)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.segments_px, fb.segments_px)
        np.testing.assert_array_equal(fa.track_ids, fb.track_ids)
