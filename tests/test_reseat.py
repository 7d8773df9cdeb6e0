"""GraphBuilder.reseat_landmarks: a landmark seated on a wrong line moves to its supported line.

Built at the true poses of a simulated room (σ = 1 px, no wrong associations), so that the line
its views support is the true line (independent of the code under test: the simulator's ground
truth), and a landmark is corrupted by hand the way a gate on a wrong seat leaves it: its values
on another line, most of its observations removed.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.evaluation import line_angle_deg, point_line_distance
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import GraphBuilder, GraphConfig, ObservationState


@pytest.fixture(scope="module")
def seated():
    log = simulate("room", frames=40, seed=3, config=ObservationConfig(pixel_sigma=1.0))
    return log


def _built(log, config: GraphConfig | None = None):
    """A builder fed every frame, and the values: true poses, the builder's lines."""
    builder = GraphBuilder(log.header, config or GraphConfig())
    values = gtsam.Values()
    for frame in log.frames:
        truth = log.groundtruth.poses[frame.frame]
        increment = builder.add_frame(frame, values)
        for key in increment.values.keys():
            if key == pose_key(frame.frame):
                values.insert(key, truth)
            elif increment.values.exists(key) and not values.exists(key):
                symbol = chr(gtsam.Symbol(key).chr())
                if symbol == "u":
                    values.insert(key, increment.values.atRot3(key))
                elif symbol == "w":
                    values.insert(key, increment.values.atRot2(key))
    return builder, values


def _corrupt(builder: GraphBuilder, values: gtsam.Values, line_id: int, keep: int = 3):
    """Seat ``line_id`` 15° off about its midpoint; remove all but ``keep`` active views."""
    d, m = builder.line_from_values(line_id, values)
    p0 = np.cross(d, m)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    d_wrong = gtsam.Rot3.AxisAngle(axis, np.radians(15.0)).matrix() @ d
    U, W = builder.line_values(line_id, d_wrong, np.cross(p0, d_wrong))  # noqa: N806
    values.update(line_u_key(line_id), U)
    values.update(line_w_key(line_id), W)
    active = builder.active_line_observations(lines=[line_id])
    for _, _, record in active[keep:]:
        builder.remove_observation(record)
    return len(active)


def _true_line(log, line_id):
    p, q = log.groundtruth.lines[line_id]
    d = (q - p) / np.linalg.norm(q - p)
    return d, p, q


def test_a_landmark_on_a_wrong_seat_moves_to_the_line_its_views_support(seated):
    builder, values = _built(seated)
    landmarks = [j for j in builder.landmarks()
                 if len(builder.active_line_observations(lines=[j])) >= 10]
    assert landmarks, "the scene has no landmark seen 10 times"
    line_id = landmarks[0]
    before = _corrupt(builder, values, line_id)
    d_wrong, _ = builder.line_from_values(line_id, values)
    d_true, p, q = _true_line(seated, line_id)
    assert line_angle_deg(d_wrong, d_true) > 10.0

    moved = builder.reseat_landmarks(values)
    assert list(moved) == [line_id]
    d, m = moved[line_id]
    assert line_angle_deg(d, d_true) < 1.0
    assert point_line_distance(0.5 * (p + q), d, m) < 0.05
    # its views are back: every observation that fits is active again (σ = 1 px, no wrong
    # associations: all of them but possibly a clipped one)
    track = builder.tracks[line_id]
    active = track.observations_in(ObservationState.ACTIVE)
    assert len(active) >= before - 1
    assert track.active_count() == len(builder.active_line_observations(lines=[line_id]))


def test_a_landmark_on_its_supported_line_stays(seated):
    builder, values = _built(seated)
    line_id = builder.landmarks()[0]
    # one view removed (the margin is 2 frames): the landmark holds its consensus
    active = builder.active_line_observations(lines=[line_id])
    builder.remove_observation(active[-1][2])
    assert builder.reseat_landmarks(values) == {}


def test_reseating_off(seated):
    builder, values = _built(seated, dataclasses.replace(GraphConfig(),
                                                         reseat_margin_frames=None))
    line_id = builder.landmarks()[0]
    _corrupt(builder, values, line_id)
    assert builder.reseat_landmarks(values) == {}
