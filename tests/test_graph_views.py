"""GraphBuilder.views (pose rows and segments by array) against a plain reading of the values.

The reference reads each observation's pose one at a time — ``estimate.atPose3`` when the
estimate holds the frame, else the builder's initial guess, the ``current`` pose for the frame
being added — and its segment from the track: no cache, no arrays.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.errors import InputError
from linebackend.factors.keys import pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamRunner


def _reference(builder, track, observations, estimate, current=None):
    rotations, centres, segments = [], [], []
    for k in observations:
        f = track.frames[k]
        if current is not None and f == current[0]:
            pose = current[1]
        elif estimate is not None and estimate.exists(pose_key(f)):
            pose = estimate.atPose3(pose_key(f))
        else:
            pose = builder.initial_poses[f]
        rotations.append(pose.rotation().matrix())
        centres.append(pose.translation())
        segments.append(track.segments_px[k])
    return (np.array(rotations).reshape(-1, 3, 3), np.array(centres).reshape(-1, 3),
            np.array(segments).reshape(-1, 4))


def _check(builder, estimate, rng, current=None):
    checked = 0
    for track in builder.tracks.values():
        n = len(track)
        choices = [range(n), list(rng.permutation(n)[: max(1, n // 2)]), [], (n - 1,)]
        for observations in choices:
            got = builder.views(track, observations, estimate, current)
            want = _reference(builder, track, list(observations), estimate, current)
            for g, w in zip(got, want, strict=True):
                assert g.shape == w.shape
                np.testing.assert_array_equal(g, w)
            checked += 1
    return checked


def test_views_equal_a_plain_reading_through_a_run():
    log = simulate("room", frames=12, seed=5, config=ObservationConfig(outlier_rate=0.1))
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    rng = np.random.default_rng(0)
    checked = 0
    for frame in log.frames:
        before = runner.estimate
        runner.step(frame)
        # the initial guesses (no estimate), the estimate after the step, and the estimate of
        # the previous step read again after frames were added (the cache must grow)
        checked += _check(builder, None, rng)
        checked += _check(builder, runner.estimate, rng)
        if before is not None and before.size():
            checked += _check(builder, before, rng)
    assert checked > 500


def test_views_override_the_current_frame_and_keep_other_reads():
    log = simulate("room", frames=6, seed=1, config=ObservationConfig())
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    for frame in log.frames:
        runner.step(frame)
    estimate = runner.estimate
    last = builder.frames[-1]
    moved = estimate.atPose3(pose_key(last)).compose(
        gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([0.3, -0.2, 0.1])))
    rng = np.random.default_rng(1)
    assert _check(builder, estimate, rng, current=(last, moved)) > 0
    # the override is not remembered: a read without it gives the estimate's pose again
    assert _check(builder, estimate, rng) > 0


def test_a_repeated_frame_is_a_clear_error():
    log = simulate("room", frames=3, seed=0, config=ObservationConfig())
    builder = GraphBuilder(log.header)
    builder.add_frame(log.frames[0])
    with pytest.raises(InputError, match="frame 0 repeated"):
        builder.add_frame(log.frames[0])


def test_estimate_frames_are_the_frames_with_poses_and_unknown_ones_an_error():
    log = simulate("room", frames=8, seed=2, config=ObservationConfig())
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    for frame in log.frames:
        runner.step(frame)
    estimate = runner.estimate
    poses = len(gtsam.utilities.extractPose3(estimate))
    reference = [f for f in builder.frames if estimate.exists(pose_key(f))]
    assert builder.estimate_frames(estimate, poses) == reference == sorted(builder.frames)
    # a subset of the poses (as an estimate before later frames were added)
    subset = gtsam.Values()
    for f in reference[::3]:
        subset.insert(pose_key(f), estimate.atPose3(pose_key(f)))
    assert builder.estimate_frames(subset, len(reference[::3])) == reference[::3]
    # a pose of a frame the builder never registered, and a Pose3 count that does not match
    foreign = gtsam.Values(subset)
    foreign.insert(pose_key(10**6), gtsam.Pose3())
    with pytest.raises(InputError, match="poses of unknown frames"):
        builder.estimate_frames(foreign, len(reference[::3]) + 1)
    with pytest.raises(InputError, match="poses of unknown frames"):
        builder.estimate_frames(subset, len(reference[::3]) + 1)


@pytest.mark.parametrize("wanted", ["all", "most", "few", "unsorted", "repeated"])
def test_pose_matrices_of_many_poses_equal_the_one_by_one_reading(wanted):
    """Above a few poses ``pose_matrices`` reads a ``gtsam.Values`` by ``extractPose3``: the
    same doubles as ``Pose3.matrix()`` of each pose; a frame without a pose stays an error."""
    from linebackend.factors.keys import line_u_key
    from linebackend.graph import pose_matrices

    rng = np.random.default_rng(11)
    values = gtsam.Values()
    frames = sorted(rng.choice(10_000, size=300, replace=False).tolist())
    for f in frames:
        values.insert(pose_key(f), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)),
                                               rng.normal(scale=30.0, size=3)))
    for j in range(40):  # other kinds of values among the poses
        values.insert(line_u_key(j), gtsam.Rot3.Expmap(rng.normal(size=3)))
    chosen = {"all": frames, "most": frames[::2], "few": frames[:5],
              "unsorted": rng.permutation(frames).tolist(),
              "repeated": (frames[:100] * 3)}[wanted]
    expected = np.array([values.atPose3(pose_key(f)).matrix() for f in chosen])
    got = pose_matrices(values, chosen)
    assert got.shape == (len(chosen), 4, 4)
    assert np.array_equal(got, expected)
    absent = next(f for f in range(10_000) if f not in set(frames))
    with pytest.raises(RuntimeError):
        pose_matrices(values, [*chosen, absent])
