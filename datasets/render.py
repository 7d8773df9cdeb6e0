"""Render mode: draw each frame and run OpenCV's LSD on it, so a real detector is in the loop.

Conventions as in :mod:`linebackend.datasets.observation`: ``world_T_camera`` is T_world_camera,
pixel origin at the centre of the top-left pixel (OpenCV's drawing and LSD use the same
convention: pixel (i, j) covers [i-0.5, i+0.5]).

Per frame (:class:`FrameRenderer`):

1. background: a smooth random texture (bicubic up-sampling of coarse noise) around
   ``background_mean``;
2. every scene segment whose clipped projection is at least 2 px long is drawn as a dark
   anti-aliased stroke (``cv2.LINE_AA``, sub-pixel endpoints) of ``line_width_px``; in addition
   Poisson(``false_positives_per_frame``) random distractor strokes are drawn (clutter that is
   not in the map);
3. per-pixel Gaussian noise (``image_noise`` grey levels);
4. ``cv2.createLineSegmentDetector`` finds segments (OpenCV 4 returns (N, 1, 4) or None,
   OpenCV 5 (N, 4): :func:`detect_segments` normalises to (N, 4) float64);
5. each detection is associated with the projected truth by gates: the angle between the two
   (``angle_gate_deg``), the perpendicular distance of both detection endpoints to the true
   image line (``distance_gate_px``) and an overlap of at least half the detection's length
   along the true segment; the closest candidate wins; no candidate: id −1;
6. detections are clipped to the image rectangle (LSD may reach half a pixel beyond it) and
   those shorter than ``min_length_px`` are dropped; a matched detection is dropped with
   probability ``miss_rate``; wrong associations and unassociated ids are applied as in the
   analytic model.

A stroke has two edges, so LSD reports two antiparallel segments for one line, each about half
the stroke width off the centre line; :func:`merge_stroke_edges` pairs them into the centre
line before the association (an edge left unpaired stays, about half a stroke width off).
"""

from __future__ import annotations

import math

import cv2
import gtsam
import numpy as np

from linebackend.datasets.observation import (
    FrameObservations,
    ObservationConfig,
    ObservationStats,
    associate_ids,
    clip_to_image,
    project_segments,
    segment_lengths,
)
from linebackend.datasets.scenes import Scene
from linebackend.types import UNASSOCIATED_TRACK_ID, PinholeCamera

#: Fixed-point bits of sub-pixel coordinates passed to ``cv2.line``.
_DRAW_SHIFT_BITS = 4
#: Projections shorter than this (pixels) are not drawn.
_MIN_DRAWN_LENGTH_PX = 2.0
#: Added to LSD's coordinates to match the pixel-centre convention: with its default 0.8 scale
#: OpenCV's LSD reports a step edge at x = 149.5 as 149.375 (measured, both axes).
LSD_OFFSET_PX = 0.125
#: Size (pixels) of one cell of the coarse background noise.
_TEXTURE_CELL_PX = 40


def detect_segments(image: np.ndarray, detector=None) -> np.ndarray:
    """Run OpenCV's LSD on a grey image; return the segments as ``(n, 4)`` float64.

    OpenCV 4 returns ``(n, 1, 4)`` float32 or ``None`` when nothing is found; OpenCV 5 returns
    ``(n, 4)``. Both become ``(n, 4)`` float64 (``(0, 4)`` when nothing is found), shifted by
    :data:`LSD_OFFSET_PX` to the pixel-centre convention.
    """
    if detector is None:
        detector = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    result = detector.detect(image)
    lines = result[0] if isinstance(result, tuple) else result
    if lines is None:
        return np.zeros((0, 4), dtype=np.float64)
    return np.asarray(lines, dtype=np.float64).reshape(-1, 4) + LSD_OFFSET_PX


def merge_stroke_edges(detections_px: np.ndarray, max_separation_px: float) -> np.ndarray:
    """Merge the two edges LSD finds on either side of a drawn stroke into its centre line.

    Two detections form a pair when they are antiparallel within 3° (LSD orients a segment by
    its gradient, so the two edges of a dark stroke come out in opposite directions), lie at most
    ``max_separation_px`` apart (perpendicular, both endpoints) and overlap along the line by at
    least half the shorter one. Pairs are taken greedily, closest first; a merged segment lies
    midway between the two and spans the union of their extents. Unpaired detections are kept.
    """
    detections_px = np.asarray(detections_px, dtype=float).reshape(-1, 4)
    n = len(detections_px)
    if n < 2:
        return detections_px
    start = detections_px[:, :2]
    vec = detections_px[:, 2:] - start
    length = np.linalg.norm(vec, axis=1)
    direction = vec / np.maximum(length, 1e-12)[:, None]
    normal = np.column_stack([-direction[:, 1], direction[:, 0]])
    antiparallel = np.sum(direction[:, None] * direction[None], axis=2) < -math.cos(
        math.radians(3.0)
    )
    rel_start = start[None, :, :] - start[:, None, :]  # [i, j] = start_j - start_i
    rel_end = detections_px[None, :, 2:] - start[:, None, :]
    sep = np.maximum(
        np.abs(np.sum(rel_start * normal[:, None], axis=2)),
        np.abs(np.sum(rel_end * normal[:, None], axis=2)),
    )
    a = np.sum(rel_start * direction[:, None], axis=2)
    b = np.sum(rel_end * direction[:, None], axis=2)
    overlap = np.minimum(np.maximum(a, b), length[:, None]) - np.maximum(np.minimum(a, b), 0.0)
    shorter = np.minimum(length[:, None], length[None, :])
    ok = antiparallel & (sep <= max_separation_px) & (overlap >= 0.5 * shorter)
    ok &= np.triu(np.ones((n, n), dtype=bool), 1)
    pairs = np.argwhere(ok)
    pairs = pairs[np.argsort(sep[ok], kind="stable")]
    used = np.zeros(n, dtype=bool)
    merged = []
    for i, j in pairs:
        if used[i] or used[j]:
            continue
        used[i] = used[j] = True
        mean_dir = direction[i] - direction[j]
        mean_dir /= np.linalg.norm(mean_dir)
        points = np.vstack([detections_px[i].reshape(2, 2), detections_px[j].reshape(2, 2)])
        centre = points.mean(axis=0)
        along = (points - centre) @ mean_dir
        merged.append(
            np.concatenate([centre + along.min() * mean_dir, centre + along.max() * mean_dir])
        )
    kept = detections_px[~used]
    return np.vstack([kept, np.array(merged).reshape(-1, 4)])


def associate_detections(
    detections_px: np.ndarray,
    truth_ids: np.ndarray,
    truth_px: np.ndarray,
    angle_gate_deg: float,
    distance_gate_px: float,
) -> np.ndarray:
    """Id of the projected true segment each detection matches, or −1 (see the module doc)."""
    detections_px = np.asarray(detections_px, dtype=float).reshape(-1, 4)
    truth_px = np.asarray(truth_px, dtype=float).reshape(-1, 4)
    result = np.full(len(detections_px), UNASSOCIATED_TRACK_ID, dtype=np.int64)
    if len(detections_px) == 0 or len(truth_px) == 0:
        return result
    t_start = truth_px[:, :2]
    t_vec = truth_px[:, 2:] - t_start
    t_len = np.linalg.norm(t_vec, axis=1)
    t_dir = t_vec / t_len[:, None]
    t_normal = np.column_stack([-t_dir[:, 1], t_dir[:, 0]])
    d_start = detections_px[:, :2]
    d_end = detections_px[:, 2:]
    d_vec = d_end - d_start
    d_len = np.linalg.norm(d_vec, axis=1)
    d_dir = d_vec / np.maximum(d_len, 1e-12)[:, None]
    sin_angle = np.abs(
        d_dir[:, None, 0] * t_dir[None, :, 1] - d_dir[:, None, 1] * t_dir[None, :, 0]
    )
    rel_a = d_start[:, None, :] - t_start[None, :, :]
    rel_b = d_end[:, None, :] - t_start[None, :, :]
    dist_a = np.abs(np.sum(rel_a * t_normal[None], axis=2))
    dist_b = np.abs(np.sum(rel_b * t_normal[None], axis=2))
    along_a = np.sum(rel_a * t_dir[None], axis=2)
    along_b = np.sum(rel_b * t_dir[None], axis=2)
    overlap = np.minimum(np.maximum(along_a, along_b), t_len[None]) - np.maximum(
        np.minimum(along_a, along_b), 0.0
    )
    ok = (
        (sin_angle < math.sin(math.radians(angle_gate_deg)))
        & (dist_a < distance_gate_px)
        & (dist_b < distance_gate_px)
        & (overlap >= 0.5 * d_len[:, None])
    )
    cost = np.where(ok, dist_a + dist_b, np.inf)
    best = np.argmin(cost, axis=1)
    matched = np.isfinite(cost[np.arange(len(best)), best])
    result[matched] = np.asarray(truth_ids, dtype=np.int64)[best[matched]]
    return result


class FrameRenderer:
    """Renders frames and detects segments in them with LSD (one detector, reused)."""

    def __init__(self, camera: PinholeCamera, config: ObservationConfig):
        self.camera = camera
        self.config = config
        self.detector = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)

    def background(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a smooth random texture (float32 grey levels)."""
        cfg = self.config.render
        cells = (
            self.camera.height // _TEXTURE_CELL_PX + 2,
            self.camera.width // _TEXTURE_CELL_PX + 2,
        )
        coarse = rng.normal(size=cells).astype(np.float32)
        smooth = cv2.resize(
            coarse, (self.camera.width, self.camera.height), interpolation=cv2.INTER_CUBIC
        )
        return (cfg.background_mean + cfg.background_texture * 0.5 * smooth).astype(np.float32)

    def draw(self, image: np.ndarray, segments_px: np.ndarray, grey: float) -> None:
        """Draw anti-aliased strokes with sub-pixel endpoints into ``image`` (in place)."""
        scale = 1 << _DRAW_SHIFT_BITS
        width = max(1, int(self.config.render.line_width_px))
        for x1, y1, x2, y2 in np.asarray(segments_px, dtype=float).reshape(-1, 4):
            cv2.line(
                image,
                (round(x1 * scale), round(y1 * scale)),
                (round(x2 * scale), round(y2 * scale)),
                float(grey),
                width,
                cv2.LINE_AA,
                _DRAW_SHIFT_BITS,
            )

    def render(
        self, truth_px: np.ndarray, distractors_px: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Render one frame (uint8 grey image)."""
        cfg = self.config.render
        image = self.background(rng)
        dark = max(cfg.background_mean - 100.0, 0.0)
        self.draw(image, truth_px, dark)
        self.draw(image, distractors_px, dark)
        image += rng.normal(0.0, cfg.image_noise, size=image.shape).astype(np.float32)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)

    def observe(
        self,
        scene: Scene,
        world_T_camera: gtsam.Pose3,
        visible_ids: np.ndarray,
        all_line_ids: np.ndarray,
        rng: np.random.Generator,
    ) -> FrameObservations:
        """Render a frame, run LSD and associate: the frame's segments and their truth."""
        config = self.config
        camera = self.camera
        indices, truth_px = project_segments(
            scene.segments_world, world_T_camera, camera, config.near_m, config.max_depth_m
        )
        drawn = segment_lengths(truth_px) >= _MIN_DRAWN_LENGTH_PX
        truth_ids = scene.line_ids[indices[drawn]]
        truth_px = truth_px[drawn]
        count = int(rng.poisson(config.false_positives_per_frame))
        centres = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], size=(count, 2))
        angles = rng.uniform(0.0, math.pi, size=count)
        half = 0.5 * rng.uniform(config.min_length_px, 3 * config.min_length_px + 40, size=count)
        offsets = half[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
        distractors = np.hstack([centres - offsets, centres + offsets])
        image = self.render(truth_px, distractors, rng)

        detections = detect_segments(image, self.detector)
        detections = merge_stroke_edges(detections, config.render.line_width_px + 2.0)
        detections, inside = clip_to_image(detections, camera.width, camera.height)
        detections = detections[inside]
        long_enough = segment_lengths(detections) >= max(config.min_length_px, 1e-9)
        detections = detections[long_enough]
        sources = associate_detections(
            detections,
            truth_ids,
            truth_px,
            config.render.angle_gate_deg,
            config.render.distance_gate_px,
        )
        keep = np.ones(len(detections), dtype=bool)
        miss_draws = rng.random(len(detections))
        keep &= ~((sources >= 0) & (miss_draws < config.miss_rate))
        detections = detections[keep]
        sources = sources[keep]

        stats = ObservationStats(visible=len(visible_ids))
        detected_lines = set(sources[sources >= 0].tolist())
        stats.missed = sum(1 for i in visible_ids.tolist() if i not in detected_lines)
        stats.detections = int(np.count_nonzero(sources >= 0))
        stats.false_positives = int(np.count_nonzero(sources < 0))
        track_ids = associate_ids(
            sources, np.asarray(visible_ids, dtype=np.int64), all_line_ids, rng, config, stats
        )
        order = rng.permutation(len(detections))
        return FrameObservations(
            track_ids=track_ids[order],
            segments_px=detections[order],
            source_line_ids=sources[order],
            visible_line_ids=np.asarray(visible_ids, dtype=np.int64),
            stats=stats,
        )
