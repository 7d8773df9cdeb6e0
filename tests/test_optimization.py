"""End-to-end: Levenberg–Marquardt with the line factor recovers a noise-free scene."""

from __future__ import annotations

import gtsam
import numpy as np

from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.factors.line_reprojection import LineReprojectionBatch
from linebackend.geometry import PluckerLine


def look_at(eye: np.ndarray, target: np.ndarray) -> gtsam.Pose3:
    """T_world_camera of a camera at ``eye`` looking at ``target`` (z forward, y down)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])  # world z up → image y down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return gtsam.Pose3(gtsam.Rot3(np.column_stack([x, y, z])), eye)


def test_lm_recovers_noise_free_scene_from_perturbed_start():
    rng = np.random.default_rng(30)
    calibration = gtsam.Cal3_S2(460.0, 440.0, 0.0, 370.0, 250.0)
    K = calibration.K()
    poses = [look_at(np.array([6 * np.cos(a), 6 * np.sin(a), 1.0 + 0.3 * np.sin(3 * a)]),
                     np.zeros(3)) for a in np.linspace(0, 1.2, 5)]
    segments = [(rng.uniform(-1.5, 1.5, 3), rng.uniform(-1.5, 1.5, 3)) for _ in range(12)]

    batch = LineReprojectionBatch()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph = gtsam.NonlinearFactorGraph()
    truth, initial = gtsam.Values(), gtsam.Values()
    for i, world_T_camera in enumerate(poses):
        truth.insert(pose_key(i), world_T_camera)
        initial.insert(pose_key(i), world_T_camera.retract(rng.normal(0, 0.02, 6)) if i > 1
                       else world_T_camera)
        M = world_T_camera.inverse().matrix()
        for j, (p, q) in enumerate(segments):
            pixels = [K @ (M[:3, :3] @ x + M[:3, 3]) for x in (p, q)]
            start_px, end_px = (x[:2] / x[2] for x in pixels)
            graph.add(batch.factor(pose_key(i), line_u_key(j), line_w_key(j), calibration,
                                   start_px, end_px, noise))
    # Gauge: lines fix no scale, so two poses are held by tight priors.
    for i in (0, 1):
        graph.add(gtsam.PriorFactorPose3(pose_key(i), poses[i],
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for j, (p, q) in enumerate(segments):
        U, W = PluckerLine.from_points(p, q).to_orthonormal()
        truth.insert(line_u_key(j), U)
        truth.insert(line_w_key(j), W)
        initial.insert(line_u_key(j), U.retract(rng.normal(0, 0.03, 3)))
        initial.insert(line_w_key(j), W.retract(rng.normal(0, 0.03, 1)))

    assert graph.error(truth) < 1e-12
    assert graph.error(initial) > 1.0
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(1e-20)
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()

    for i in range(len(poses)):
        delta = truth.atPose3(pose_key(i)).localCoordinates(result.atPose3(pose_key(i)))
        assert np.abs(delta).max() < 1e-6, (i, delta)
    for j, (p, q) in enumerate(segments):
        estimated = PluckerLine.from_orthonormal(result.atRot3(line_u_key(j)),
                                                 result.atRot2(line_w_key(j)))
        true_line = PluckerLine.from_points(p, q)
        d_est, d_true = estimated.normalized().d, true_line.normalized().d
        # atan2 of |×| and |·|: accurate for tiny angles where arccos is not
        angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(d_est, d_true)), abs(d_est @ d_true)))
        assert angle < 1e-6
        assert estimated.distance_to_point(0.5 * (p + q)) < 1e-6


def test_manifold_rules_of_the_line_values():
    """The (U, W) values retract and localCoordinates as the Bartoli–Sturm update needs."""
    rng = np.random.default_rng(31)
    for _ in range(200):
        U, W = gtsam.Rot3.Expmap(rng.normal(0, 2, 3)), gtsam.Rot2(rng.uniform(-3, 3))
        assert U.retract(np.zeros(3)).equals(U, 1e-15) and W.retract(np.zeros(1)).equals(W, 1e-15)
        theta, phi = rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 1)
        np.testing.assert_allclose(U.localCoordinates(U.retract(theta)), theta, atol=1e-12)
        np.testing.assert_allclose(W.localCoordinates(W.retract(phi)), phi, atol=1e-12)
        # retract is the right-multiplicative update U·Exp(θ), W·R(φ)
        np.testing.assert_allclose(U.retract(theta).matrix(),
                                   U.matrix() @ gtsam.Rot3.Expmap(theta).matrix(), atol=1e-12)
        np.testing.assert_allclose(W.retract(phi).matrix(),
                                   W.matrix() @ gtsam.Rot2(phi[0]).matrix(), atol=1e-12)
