"""The track life cycle (linebackend.tracks) and the graph builder's use of it."""

import dataclasses

import numpy as np
import pytest

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import line_u_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamRunner
from linebackend.tracks import ObservationState, TrackBook, TrackReason, TrackState


def test_transitions_are_checked_and_recorded():
    book = TrackBook()
    track, obs = book.observe(7, frame=0, row=3, segment_px=np.zeros(4))
    assert track.state is TrackState.PENDING and track.rows == [3] and obs == 0
    with pytest.raises(ValueError):
        book.demote(track, 0, TrackReason.LOST_SUPPORT)  # not a landmark
    book.attempt_failed(track, 0, TrackReason.UNCERTAIN, (np.ones(3), np.zeros(3)))
    assert track.candidate is not None
    book.attempt_failed(track, 1, TrackReason.INCONSISTENT, (np.ones(3), np.zeros(3)))
    assert track.candidate is None  # only a lack of information keeps a candidate
    book.promote(track, 2)
    with pytest.raises(ValueError):
        book.promote(track, 2)
    with pytest.raises(ValueError):
        book.set_observation(track, 0, ObservationState.ACTIVE)  # needs its record
    book.set_observation(track, 0, ObservationState.ACTIVE, record=12)
    assert book.landmarks() == [7]
    assert book.demote(track, 5, TrackReason.LOST_SUPPORT) == [12]
    assert track.states == [ObservationState.PENDING] and track.records == [-1]
    assert [(t.state, t.reason) for t in track.history] == [
        (TrackState.PENDING, TrackReason.UNCERTAIN),
        (TrackState.PENDING, TrackReason.INCONSISTENT),
        (TrackState.LANDMARK, TrackReason.INITIALISED),
        (TrackState.PENDING, TrackReason.LOST_SUPPORT),
    ]
    assert book.reasons(min_views=1) == {7: "lost_support"}


def test_a_landmark_that_loses_support_goes_back_to_pending_and_is_mapped_again():
    log = simulate("room", frames=40, seed=1, config=ObservationConfig())
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    victim = None
    for frame in log.frames:
        runner.step(frame)
        later = [f for f in log.frames if f.frame > frame.frame]
        ahead = {j: sum(int(np.any(f.track_ids == j)) for f in later)
                 for j in builder.landmarks() if np.any(frame.track_ids == j)}
        if victim is None and ahead and max(ahead.values()) >= 4:
            # a landmark seen now with the most observations still to come
            victim = max(ahead, key=ahead.get)
            runner._demote(victim, TrackReason.LOST_SUPPORT)
            runner._flush_removals()
            assert not runner.estimate.exists(line_u_key(victim))  # iSAM2 removed U, W
            assert builder.tracks[victim].state is TrackState.PENDING
    assert victim is not None
    runner.finish()
    track = builder.tracks[victim]
    states = [t.state for t in track.history]
    assert states.count(TrackState.LANDMARK) == 2, track.history
    assert track.state is TrackState.LANDMARK
    assert runner.estimate.exists(line_u_key(victim))


def test_duplicate_segments_of_one_id_keep_the_one_that_fits():
    # Every frame from 5 on gets, for a few tracks, a second segment with the same id taken from
    # another line (a front end's double association). The one that fits the line is kept.
    log = simulate("room", frames=30, seed=2, config=ObservationConfig())
    rng = np.random.default_rng(0)
    frames, wrong = [], set()
    for index, frame in enumerate(log.frames):
        ids, segs = frame.track_ids, frame.segments_px
        if index >= 5 and len(ids) > 4:
            pick = rng.choice(len(ids), size=3, replace=False)
            extra_ids = ids[pick]
            extra = segs[np.roll(pick, 1)]  # another line's segment under this id
            for k in range(len(extra_ids)):
                wrong.add((frame.frame, len(ids) + k))
            ids = np.concatenate([ids, extra_ids])
            segs = np.concatenate([segs, extra])
        frames.append(dataclasses.replace(frame, track_ids=ids, segments_px=segs))
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    for frame in frames:
        runner.step(frame)
    runner.finish()
    assert builder.duplicate_segments > 0
    kept_wrong = kept_right = 0
    for j in builder.landmarks():
        track = builder.tracks[j]
        for k, state in enumerate(track.states):
            if state is ObservationState.ACTIVE:
                if (track.frames[k], track.rows[k]) in wrong:
                    kept_wrong += 1
                else:
                    kept_right += 1
    assert kept_right > 100
    assert kept_wrong <= 0.01 * kept_right
    # both segments of a duplicated frame were candidates: the wrong one is a duplicate
    states = [builder.tracks[j].states[k] for j in builder.landmarks()
              for k in range(len(builder.tracks[j]))
              if (builder.tracks[j].frames[k], builder.tracks[j].rows[k]) in wrong]
    assert states and sum(s is ObservationState.DUPLICATE for s in states) >= 0.9 * len(states)


def test_segments_far_outside_the_image_are_a_counted_skip_with_one_warning():
    import warnings

    from linebackend.errors import InputWarning
    from linebackend.pipeline import refine_frames

    log = simulate("room", frames=8, seed=3, config=ObservationConfig())
    frames = list(log.frames)
    rows = {}
    for k in (2, 5):
        segments = frames[k].segments_px.copy()
        rows[k] = int(np.flatnonzero(frames[k].track_ids >= 0)[0])
        segments[rows[k]] = [1e300, 3.0, 1e300, 40.0]
        frames[k] = dataclasses.replace(frames[k], segments_px=segments)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = refine_frames(log.header, frames)
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
    ours = [w for w in caught if issubclass(w.category, InputWarning)]
    assert len(ours) == 1 and f"frame 2, row {rows[2]}" in str(ours[0].message)
    assert result.stats.segments_outside_image == 2
    for line in result.line_map.lines:
        assert np.all(np.isfinite(line.endpoints_world))


def test_the_image_check_of_a_frame_matches_a_segment_by_segment_check():
    """The frame's one-pass check against the rule written out per endpoint coordinate."""
    log = simulate("room", frames=2, seed=1, config=ObservationConfig())
    builder = GraphBuilder(log.header)
    width, height = log.header.camera.width, log.header.camera.height
    margin = builder.config.max_outside_px
    rng = np.random.default_rng(7)
    segments = rng.uniform(-2 * margin - 5, width + 2 * margin, size=(400, 4))
    segments[:, 1::2] = rng.uniform(-2 * margin - 5, height + 2 * margin, size=(400, 2))
    named = np.array([
        [-margin, 0.0, width - 1 + margin, height - 1 + margin],  # exactly on the margins
        [-margin - 1e-9, 0.0, 10.0, 10.0],  # just beyond the left margin
        [10.0, 10.0, 10.0, height - 1 + margin + 1e-9],  # just beyond the bottom one
        [np.nan, 10.0, 20.0, 20.0],
        [10.0, np.inf, 20.0, 20.0],
        [10.0, 10.0, -np.inf, 20.0],
    ])
    segments = np.vstack([segments, named])

    def inside(segment):
        if not all(np.isfinite(v) for v in segment):
            return False
        xs, ys = segment[0::2], segment[1::2]
        return (all(-margin <= x <= width - 1 + margin for x in xs)
                and all(-margin <= y <= height - 1 + margin for y in ys))

    expected = [inside(s) for s in segments.tolist()]
    assert builder._inside_image(segments).tolist() == expected
    assert expected[-6:] == [True, False, False, False, False, False]
    assert 50 < sum(expected) < 350  # both outcomes well represented
