"""The last triangulation attempts (``GraphBuilder.initialise_remaining``) admit settled lines only.

A line admitted at the end of the log gets no later views, only the final convergence: it must
be the optimum of *all* its inlier views (the solve sees at most ``max_triangulation_views``),
pass the gates there, and have a cost close to the quadratic its covariance assumes
(``linearisation_asymmetry`` ≤ ``MAX_LINEARISATION_ASYMMETRY``). Checked against independent
finite differences of the summed squared endpoint distances, and on a named lopsided case: a
camera driving towards a line nearly along its motion.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from linebackend.graph import GraphBuilder, GraphConfig, line_from_orthonormal
from linebackend.tracks import TrackReason
from linebackend.triangulation import (
    MAX_LINEARISATION_ASYMMETRY,
    TriangulationConfig,
    line_uncertainty,
    linearisation_asymmetry,
    refine_line,
    reprojection_errors_px,
    uncertainty_status,
)
from linebackend.types import Frame, SegmentLogHeader
from tests._backend_scenes import CAMERA, orbit_poses, project_point

K = CAMERA.calibration().K()
TRACK = 7
#: online retries off: the track gets its first attempt (3 views) only, then the last one
NO_RETRIES = GraphConfig(retry_growth=100.0, information_check_growth=100.0)


def _builder(poses, p, q, sigma, rng) -> GraphBuilder:
    builder = GraphBuilder(SegmentLogHeader(camera=CAMERA, pixel_sigma=sigma), NO_RETRIES)
    for k, pose in enumerate(poses):
        segment = np.r_[project_point(CAMERA, pose, p), project_point(CAMERA, pose, q)]
        segment = segment + rng.normal(scale=sigma, size=4)
        builder.add_frame(Frame(k, 0.1 * k, pose, None, np.array([TRACK]), segment[None, :]))
    return builder


def _views(poses, builder):
    track = builder.tracks[TRACK]
    R = np.array([poses[f].rotation().matrix() for f in track.frames])  # noqa: N806
    t = np.array([poses[f].translation() for f in track.frames])
    return R, t, np.array(track.segments_px)


def _cost(R, t, segments, U, W):  # noqa: N803
    e = reprojection_errors_px(K, R, t, segments, *line_from_orthonormal(U, W))
    return float(np.sum(e * e))


def _newton_decrement(R, t, segments, d, m) -> float:  # noqa: N803
    """sqrt(gᵀ H⁻¹ g) of the cost at (d, m), g and H by central differences on (U, W)."""
    from linebackend.graph import orthonormal_from_line

    U, W = orthonormal_from_line(d, m)  # noqa: N806

    def f(x):
        return _cost(R, t, segments, U.retract(x[:3]), W.retract(x[3:]))

    h = 1e-4
    eye = np.eye(4) * h
    g = np.array([(f(eye[i]) - f(-eye[i])) / (2 * h) for i in range(4)])
    H = np.empty((4, 4))  # noqa: N806
    for i in range(4):
        for j in range(4):
            H[i, j] = (f(eye[i] + eye[j]) - f(eye[i] - eye[j]) - f(-eye[i] + eye[j])
                       + f(-eye[i] - eye[j])) / (4 * h * h)
    return math.sqrt(max(float(g @ np.linalg.solve(H, g)), 0.0))


def test_a_line_admitted_at_the_end_is_the_optimum_of_all_its_views():
    rng = np.random.default_rng(3)
    poses = orbit_poses(60, radius=6.0, arc=0.6)
    p, q = np.array([0.3, -0.8, 0.2]), np.array([-0.2, 0.9, 0.6])
    builder = _builder(poses, p, q, 1.0, rng)
    assert not builder.tracks[TRACK].initialised  # precondition: only the 3-view attempt failed
    increment = builder.initialise_remaining()
    assert increment.new_landmarks == [TRACK]
    R, t, segments = _views(poses, builder)  # noqa: N806
    d, m = builder.initial_lines[TRACK]
    # At the optimum of all 60 views: the cost cannot fall by more than a tiny fraction of a
    # px² (the decrement of the 25-view solve is stated for contrast: the test can fail).
    decrement = _newton_decrement(R, t, segments, d, m)
    assert decrement < 1e-3
    sub = np.unique(np.linspace(0, 59, 25).round().astype(int))
    d25, m25 = refine_line(K, R[sub], t[sub], segments[sub], d, m, 20)
    assert _newton_decrement(R, t, segments, d25, m25) > 100 * decrement


@pytest.mark.parametrize("seed", [0])
def test_a_lopsided_line_is_not_admitted_at_the_end(seed):
    """Named case: forward motion towards a line 7° off the motion (its image barely turns)."""
    rng = np.random.default_rng(seed)
    p = np.array([0.54, 0.33, 4.08])
    q = p + 1.04 * np.array([math.sin(math.radians(7.3)), 0.0, math.cos(math.radians(7.3))])
    poses = [gtsam.Pose3(gtsam.Rot3(), [0.02 * math.sin(3.0 * k / 39), 0.0, 2.06 * k / 39])
             for k in range(40)]
    builder = _builder(poses, p, q, 1.0, rng)
    track = builder.tracks[TRACK]
    assert not track.initialised
    # Precondition, by the primitives: at the optimum of all views the gates pass, but the
    # cost is lopsided — the normal gates alone would admit it.
    R, t, segments = _views(poses, builder)  # noqa: N806
    direction = (q - p) / np.linalg.norm(q - p)
    d, m = refine_line(K, R, t, segments, direction, np.cross(p, direction), 10)
    u = line_uncertainty(K, R, t, segments, d, m, 1.0)
    assert uncertainty_status(u, TriangulationConfig(max_direction_sigma_deg=1.7,
                                                     max_position_sigma_ratio=0.085)).value == "ok"
    assert linearisation_asymmetry(K, R, t, segments, d, m) > MAX_LINEARISATION_ASYMMETRY
    increment = builder.initialise_remaining()
    assert TRACK not in increment.new_landmarks
    assert not track.initialised and track.reason is TrackReason.UNCERTAIN
