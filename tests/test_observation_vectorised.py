"""The fast observation model (datasets/observation.py) against the per-line reference.

``observe_lines`` draws line by line but does its geometry in scalar floats and its last steps
vectorised; it must give bit for bit what the per-line numpy implementation gave (the
regression baselines depend on the simulator's output for a seed). The reference below is that
implementation, verbatim (its helpers renamed with a ``ref_`` prefix).
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest

from linebackend.datasets import synthetic
from linebackend.datasets.observation import (
    FrameObservations,
    ObservationConfig,
    ObservationStats,
    _clip_row,
    _fragments,
    _perpendicular_noise_rows,
    _random_segment,
    associate_ids,
    clip_to_image,
    observe_lines,
    segment_lengths,
)
from linebackend.types import EUROC_LIKE_CAMERA, UNASSOCIATED_TRACK_ID, PinholeCamera

CAMERA = EUROC_LIKE_CAMERA
W, H = CAMERA.width, CAMERA.height


# ------------------------------------------------------------------ the reference (verbatim)


def ref_shift_endpoints(segment, shift_start, shift_end):
    start, end = segment[:2], segment[2:]
    length = float(np.hypot(*(end - start)))
    direction = (end - start) / length
    return np.concatenate([start + shift_start * direction, end - shift_end * direction])


def ref_perpendicular_noise(segment, rng, sigma):
    offsets = rng.normal(0.0, 1.0, size=2) * sigma
    if sigma == 0.0:
        return segment
    start, end = segment[:2], segment[2:]
    direction = (end - start) / float(np.hypot(*(end - start)))
    normal = np.array([-direction[1], direction[0]])
    return np.concatenate([start + offsets[0] * normal, end + offsets[1] * normal])


def ref_observe_lines(
    visible_ids: np.ndarray,
    visible_px: np.ndarray,
    all_line_ids: np.ndarray,
    camera: PinholeCamera,
    config: ObservationConfig,
    rng: np.random.Generator,
) -> FrameObservations:
    """The per-line implementation the fast one replaced."""
    stats = ObservationStats(visible=len(visible_ids))
    pieces: list[np.ndarray] = []
    sources: list[int] = []
    for line_id, segment in zip(visible_ids.tolist(), visible_px, strict=True):
        if rng.random() < config.miss_rate:
            stats.missed += 1
            continue
        shifts = rng.uniform(-config.extension_px, config.truncation_px, size=2)
        if config.extension_px > 0.0 or config.truncation_px > 0.0:
            original = segment
            segment = ref_shift_endpoints(segment, shifts[0], shifts[1])
            if np.dot(segment[2:] - segment[:2], original[2:] - original[:2]) <= 0.0:
                stats.dropped_short += 1  # truncated to nothing (the endpoints crossed)
                continue
            clipped, keep = clip_to_image(segment, camera.width, camera.height)
            if not keep[0]:
                stats.dropped_short += 1
                continue
            segment = clipped[0]
        if rng.random() < config.fragment_rate:
            parts = _fragments(segment, rng, config)
            stats.fragmented += 1
        else:
            parts = [segment]
        for part in parts:
            noisy = ref_perpendicular_noise(part, rng, config.pixel_sigma)
            if config.pixel_sigma > 0.0:
                clipped, keep = clip_to_image(noisy, camera.width, camera.height)
                if not keep[0]:
                    stats.dropped_short += 1
                    continue
                noisy = clipped[0]
            if segment_lengths(noisy)[0] < max(config.min_length_px, 1e-9):
                stats.dropped_short += 1
                continue
            pieces.append(noisy)
            sources.append(line_id)
    source_ids = np.array(sources, dtype=np.int64)
    track_ids = associate_ids(
        source_ids, np.asarray(visible_ids, dtype=np.int64), all_line_ids, rng, config, stats
    )
    false_positives = int(rng.poisson(config.false_positives_per_frame))
    fp_rows = []
    for _ in range(false_positives):
        clipped, keep = clip_to_image(
            _random_segment(rng, camera, config), camera.width, camera.height
        )
        if keep[0] and segment_lengths(clipped)[0] >= max(config.min_length_px, 1e-9):
            fp_rows.append(clipped[0])
    stats.false_positives = len(fp_rows)
    segments_px = np.array(pieces + fp_rows, dtype=np.float64).reshape(-1, 4)
    track_ids = np.concatenate(
        [track_ids, np.full(len(fp_rows), UNASSOCIATED_TRACK_ID, dtype=np.int64)]
    )
    source_ids = np.concatenate(
        [source_ids, np.full(len(fp_rows), UNASSOCIATED_TRACK_ID, dtype=np.int64)]
    )
    order = rng.permutation(len(segments_px))
    stats.detections = len(pieces)
    return FrameObservations(
        track_ids=track_ids[order],
        segments_px=segments_px[order],
        source_line_ids=source_ids[order],
        visible_line_ids=np.asarray(visible_ids, dtype=np.int64),
        stats=stats,
    )


# ------------------------------------------------------------------ inputs


def random_segments(rng, n):
    """Segments in and around the image, with the cases the clip has to get exactly right."""
    rows = []
    for _ in range(n):
        kind = rng.integers(8)
        if kind == 0:  # on the left or top border exactly
            y = rng.uniform(0, H - 1)
            rows.append([0.0, y, rng.uniform(0, W - 1), rng.uniform(0, H - 1)])
        elif kind == 1:  # vertical on a border
            x = [0.0, float(W - 1)][rng.integers(2)]
            rows.append([x, rng.uniform(0, H - 1), x, rng.uniform(0, H - 1)])
        elif kind == 2:  # horizontal
            y = rng.uniform(-5, H + 5)
            rows.append([rng.uniform(-50, W + 50), y, rng.uniform(-50, W + 50), y])
        elif kind == 3:  # integer pixel coordinates on the right/bottom border
            rows.append([float(W - 1), float(rng.integers(H)), float(rng.integers(W)),
                         float(H - 1)])
        elif kind == 4:  # far outside
            rows.append(list(rng.uniform(-2000, 3000, size=4)))
        elif kind == 5:  # degenerate or tiny
            x, y = rng.uniform(0, W - 1), rng.uniform(0, H - 1)
            rows.append([x, y, x + rng.choice([0.0, 1e-12, 1e-3]), y])
        elif kind == 6:  # a signed zero
            rows.append([-0.0, rng.uniform(0, H - 1), rng.uniform(0, W - 1), -0.0])
        else:
            rows.append(list(rng.uniform(-100, [W + 100, H + 100, W + 100, H + 100])))
    return np.array(rows, dtype=float)


def visible_set(rng, n):
    """Clipped projections of ``n`` visible lines, long enough (as visible_projections gives)."""
    segments, keep = clip_to_image(random_segments(rng, 4 * n), W, H)
    segments = segments[keep & (segment_lengths(segments) >= 20.0)][:n]
    ids = rng.choice(1000, size=len(segments), replace=False).astype(np.int64)
    return ids, segments


CONFIGS = {
    "default": ObservationConfig(),
    "noise_free": ObservationConfig.noise_free(),
    "outliers": ObservationConfig(outlier_rate=0.15, unassociated_rate=0.1),
    "fragments": ObservationConfig(fragment_rate=1.0, max_fragments=4, fragment_gap_px=8.0),
    "heavy_truncation": ObservationConfig(truncation_px=30.0, extension_px=10.0,
                                          min_length_px=5.0, pixel_sigma=3.0),
    "no_shift_sigma0": ObservationConfig(truncation_px=0.0, extension_px=0.0, pixel_sigma=0.0),
    "misses": ObservationConfig(miss_rate=0.6, false_positives_per_frame=8.0),
}


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# ------------------------------------------------------------------ tests


def test_clip_row_is_clip_to_image_bit_for_bit():
    rng = np.random.default_rng(0)
    segments = random_segments(rng, 20000)
    clipped, keep = clip_to_image(segments, W, H)
    for row, expected, kept in zip(segments, clipped, keep, strict=True):
        single, single_keep = clip_to_image(row, W, H)  # what the per-line code called
        assert same_bits(single[0], expected) and single_keep[0] == kept
        got = _clip_row(*row.tolist(), float(W - 1), float(H - 1))
        assert (got is not None) == bool(kept), row
        if got is not None:
            assert same_bits(np.array(got), expected), (row, got, expected)


def test_perpendicular_noise_rows_is_the_per_segment_noise():
    rng = np.random.default_rng(1)
    _, parts = visible_set(rng, 300)
    for sigma in (0.0, 0.8, 3.0):
        draws = np.random.default_rng(2)
        expected = np.array([ref_perpendicular_noise(p, draws, sigma) for p in parts])
        unit = np.random.default_rng(2).normal(0.0, 1.0, size=(len(parts), 2))
        assert same_bits(_perpendicular_noise_rows(parts, unit, sigma), expected)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_observe_lines_is_the_reference_bit_for_bit(name):
    config = CONFIGS[name]
    inputs = np.random.default_rng(zlib.crc32(name.encode()))
    all_ids = np.arange(1000, dtype=np.int64)
    for trial in range(40):
        ids, px = visible_set(inputs, int(inputs.integers(0, 60)))
        seed = 1000 * trial + 7
        fast_rng, ref_rng = np.random.default_rng(seed), np.random.default_rng(seed)
        fast = observe_lines(ids, px, all_ids, CAMERA, config, fast_rng)
        ref = ref_observe_lines(ids, px, all_ids, CAMERA, config, ref_rng)
        for field in ("track_ids", "segments_px", "source_line_ids", "visible_line_ids"):
            assert same_bits(getattr(fast, field), getattr(ref, field)), (name, trial, field)
        assert fast.stats == ref.stats, (name, trial)
        # the same draws: both generators are in the same state afterwards
        assert fast_rng.bit_generator.state == ref_rng.bit_generator.state


def test_reference_catches_a_changed_draw_order():
    """The comparison is not vacuous: one draw moved changes the output."""
    ids, px = visible_set(np.random.default_rng(3), 40)
    config = ObservationConfig(fragment_rate=0.5)
    ref = ref_observe_lines(ids, px, np.arange(1000), CAMERA, config, np.random.default_rng(5))
    shifted = np.random.default_rng(5)
    shifted.random()
    fast = observe_lines(ids, px, np.arange(1000), CAMERA, config, shifted)
    assert not same_bits(fast.segments_px, ref.segments_px)


@pytest.mark.parametrize("scene, frames, config", [
    ("warehouse", 60, ObservationConfig(pixel_sigma=0.8, outlier_rate=0.05)),
    ("room", 15, ObservationConfig(fragment_rate=0.5, false_positives_per_frame=4.0)),
    ("corridor", 15, ObservationConfig.noise_free()),
])
def test_simulate_is_the_reference_bit_for_bit(monkeypatch, scene, frames, config):
    fast = synthetic.simulate(scene, frames=frames, seed=3, config=config)
    monkeypatch.setattr(synthetic, "observe_lines", ref_observe_lines)
    ref = synthetic.simulate(scene, frames=frames, seed=3, config=config)
    assert len(fast.frames) == len(ref.frames) == frames
    for a, b in zip(fast.frames, ref.frames, strict=True):
        assert same_bits(a.track_ids, b.track_ids) and same_bits(a.segments_px, b.segments_px)
    assert dataclasses.asdict(fast.stats) == dataclasses.asdict(ref.stats)
