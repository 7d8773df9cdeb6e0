"""The line reprojection factor against independent computations.

Independent references used here: the image line through the pinhole projections of two 3D
points (cross product of homogeneous pixels), point-to-line distances computed from it, and
GTSAM's own central differences (``gtsam.utils.numerical_derivative``) in GTSAM's chart.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
)

from linebackend.factors.line_reprojection import (
    DEFAULT_DEGENERATE_RESIDUAL_PX,
    LineReprojectionBatch,
    line_reprojection_factor,
)

POSE_KEY, U_KEY, W_KEY = gtsam.symbol("x", 0), gtsam.symbol("u", 0), gtsam.symbol("w", 0)


# -- independent helpers (no linebackend code) -----------------------------------------------------

def orthonormal_from_points(p: np.ndarray, q: np.ndarray) -> tuple[gtsam.Rot3, gtsam.Rot2]:
    """(U, W) of the line through p and q with d = q − p, m = p × d (Bartoli–Sturm)."""
    d = q - p
    m = np.cross(p, d)
    u1, u2 = m / np.linalg.norm(m), d / np.linalg.norm(d)
    U = np.column_stack([u1, u2, np.cross(u1, u2)])
    norm = np.hypot(np.linalg.norm(m), np.linalg.norm(d))
    return gtsam.Rot3(U), gtsam.Rot2.fromCosSin(np.linalg.norm(m) / norm, np.linalg.norm(d) / norm)


def project(K: np.ndarray, world_T_camera: gtsam.Pose3, p_world: np.ndarray) -> np.ndarray:
    """Homogeneous pixel (depth-scaled) of a world point."""
    M = world_T_camera.matrix()
    p_camera = M[:3, :3].T @ (p_world - M[:3, 3])
    return K @ p_camera


def reference_errors(K, world_T_camera, p, q, start_px, end_px) -> np.ndarray:
    """Signed distances of the endpoints to the line through the projections of p and q."""
    line = np.cross(project(K, world_T_camera, p), project(K, world_T_camera, q))
    norm = np.hypot(line[0], line[1])
    return np.array([(np.append(x, 1.0) @ line) / norm for x in (start_px, end_px)])


def random_camera(rng: np.random.Generator) -> tuple[gtsam.Cal3_S2, np.ndarray]:
    fx, fy = rng.uniform(300, 700), rng.uniform(300, 700)  # fx ≠ fy
    cx, cy = rng.uniform(250, 450), rng.uniform(150, 330)  # off-centre principal point
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return gtsam.Cal3_S2(fx, fy, 0.0, cx, cy), K


def random_configuration(rng: np.random.Generator):
    """A camera with non-zero translation, a line in front of it, noisy endpoints (error ≠ 0)."""
    calibration, K = random_camera(rng)
    world_T_camera = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.8, 3)), rng.normal(0, 3, 3))
    M = world_T_camera.matrix()
    depth_points = [np.array([*rng.uniform(-1.5, 1.5, 2), 1.0]) * rng.uniform(2, 10)
                    for _ in range(2)]
    p, q = (M[:3, :3] @ x + M[:3, 3] for x in depth_points)
    start = project(K, world_T_camera, p)
    end = project(K, world_T_camera, q)
    start_px = start[:2] / start[2] + rng.normal(0, 3, 2)
    end_px = end[:2] / end[2] + rng.normal(0, 3, 2)
    return calibration, K, world_T_camera, p, q, start_px, end_px


def values_of(world_T_camera, U, W) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(POSE_KEY, world_T_camera)
    values.insert(U_KEY, U)
    values.insert(W_KEY, W)
    return values


# -- error -----------------------------------------------------------------------------------------

def test_error_equals_distance_to_line_through_projected_points():
    rng = np.random.default_rng(1)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    batch = LineReprojectionBatch()
    for _ in range(300):
        calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
        U, W = orthonormal_from_points(p, q)
        factor = batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px, noise)
        expected = reference_errors(K, world_T_camera, p, q, start_px, end_px)
        np.testing.assert_allclose(factor.unwhitenedError(values_of(world_T_camera, U, W)),
                                   expected, rtol=1e-9, atol=1e-8)


def test_noise_free_endpoints_give_zero_error_and_scale_invariance():
    rng = np.random.default_rng(2)
    calibration, K, world_T_camera, p, q, _, _ = random_configuration(rng)
    pixels = [project(K, world_T_camera, x) for x in (p, 0.3 * p + 0.7 * q)]
    start_px, end_px = (x[:2] / x[2] for x in pixels)
    U, W = orthonormal_from_points(p, q)
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px,
                                      gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    np.testing.assert_allclose(factor.unwhitenedError(values_of(world_T_camera, U, W)), 0,
                               atol=1e-9)
    # Another pair of points on the same line, farther apart: same (U, W), same zero error.
    U2, W2 = orthonormal_from_points(p - 2 * (q - p), q + 5 * (q - p))
    assert U2.equals(U, 1e-9) and W2.equals(W, 1e-9)


# -- Jacobians -------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed,anchored", [(3, False), (4, False), (5, True)])
def test_jacobians_match_numerical_derivatives_in_gtsams_chart(seed, anchored):
    """Hundreds of random configurations, all factors of one batch linearised in one graph (the
    vectorised fast path), each compared with central differences of its own error; with
    ``anchored`` each line's values hold it anchored at a random world point."""
    rng = np.random.default_rng(seed)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    batch = LineReprojectionBatch()
    graph, values, cases = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for i in range(150):
        calibration, _, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
        keys = gtsam.symbol("x", i), gtsam.symbol("u", i), gtsam.symbol("w", i)
        anchor = rng.normal(0, 3, 3) if anchored else np.zeros(3)
        U, W = orthonormal_from_points(p - anchor, q - anchor)
        # Move the line off the truth too: non-zero residual from both sides.
        U = U.retract(rng.normal(0, 0.05, 3))
        W = W.retract(rng.normal(0, 0.05, 1))
        for key, value in zip(keys, (world_T_camera, U, W)):
            values.insert(key, value)
        factor = batch.factor(*keys, calibration, start_px, end_px, noise,
                              anchor if anchored else None)
        graph.add(factor)
        cases.append((factor, keys, world_T_camera, U, W))
    linear = graph.linearize(values)
    assert batch.refreshes >= 1

    for index, (factor, keys, world_T_camera, U, W) in enumerate(cases):
        def error(pose, u, w, factor=factor, keys=keys):
            local = gtsam.Values()
            for key, value in zip(keys, (pose, u, w)):
                local.insert(key, value)
            return factor.unwhitenedError(local)

        assert np.linalg.norm(error(world_T_camera, U, W)) > 1e-3  # away from zero residual
        A, _ = linear.at(index).jacobian()
        analytic = (A[:, :6], A[:, 6:9], A[:, 9:10])
        numeric = (numericalDerivative31(error, world_T_camera, U, W, 1e-6),
                   numericalDerivative32(error, world_T_camera, U, W, 1e-6),
                   numericalDerivative33(error, world_T_camera, U, W, 1e-6))
        for name, a, n in zip(("e_D_pose", "e_D_U", "e_D_W"), analytic, numeric):
            scale = max(np.abs(n).max(), 1.0)
            assert np.abs(a - n).max() <= 1e-6 * scale, (index, name, a, n)


def test_anchored_values_give_the_distances_to_the_world_line():
    """Values holding the line translated by −a (its moment about the anchor a) reproduce the
    reference distances of the *world* line; one anchor per line in a batch."""
    rng = np.random.default_rng(11)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    batch = LineReprojectionBatch()
    for i in range(100):
        calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
        anchor = rng.normal(0, 5, 3)
        U, W = orthonormal_from_points(p - anchor, q - anchor)
        keys = gtsam.symbol("x", i), gtsam.symbol("u", i), gtsam.symbol("w", i)
        factor = batch.factor(*keys, calibration, start_px, end_px, noise, anchor)
        values = gtsam.Values()
        for key, value in zip(keys, (world_T_camera, U, W)):
            values.insert(key, value)
        np.testing.assert_allclose(factor.unwhitenedError(values),
                                   reference_errors(K, world_T_camera, p, q, start_px, end_px),
                                   rtol=1e-9, atol=1e-8)
    with pytest.raises(ValueError, match="anchor"):  # the same line, another anchor
        batch.factor(*keys, calibration, start_px, end_px, noise, anchor + 1.0)
    with pytest.raises(ValueError, match="anchor_world"):
        batch.factor(gtsam.symbol("x", 999), gtsam.symbol("u", 999), gtsam.symbol("w", 999),
                     calibration, start_px, end_px, noise, [0.0, np.nan, 0.0])


def test_line_through_the_origin_is_determined_in_anchored_values():
    """Named degenerate case: a line through the world origin (m = 0). Origin-anchored values
    leave U's rotation about the line free (it moves the line by |m|·θ = 0): the 4 line
    columns of the stacked Jacobian are rank 3. Anchored at a camera centre, rank 4."""
    rng = np.random.default_rng(12)
    calibration, K = random_camera(rng)
    p, q = np.array([0.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0])  # through the origin
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    singular_values = {}
    for anchored in (False, True):
        batch = LineReprojectionBatch()
        values, rows = gtsam.Values(), []
        centres = [np.array([x, 1.0, -4.0]) for x in (-2.0, -0.5, 1.0, 2.5)]
        anchor = centres[0] if anchored else np.zeros(3)
        if anchored:
            U, W = orthonormal_from_points(p - anchor, q - anchor)
        else:  # m = 0: u1 is any unit vector ⟂ d, here x; (cos, sin) of W = (0, 1)
            U, W = gtsam.Rot3(np.eye(3)), gtsam.Rot2.fromCosSin(0.0, 1.0)
        values.insert(U_KEY, U)
        values.insert(W_KEY, W)
        for i, centre in enumerate(centres):
            pose = gtsam.Pose3(gtsam.Rot3(), centre)  # looking along +z at the line
            values.insert(gtsam.symbol("x", i), pose)
            ends = [project(K, pose, x) for x in (p - 1.5 * (q - p), q)]
            start_px, end_px = (x[:2] / x[2] for x in ends)
            factor = batch.factor(gtsam.symbol("x", i), U_KEY, W_KEY, calibration, start_px,
                                  end_px, noise, anchor if anchored else None)
            np.testing.assert_allclose(factor.unwhitenedError(values), 0.0, atol=1e-8)
            A, _ = factor.linearize(values).jacobian()
            rows.append(A[:, 6:10])  # the U (3) and W (1) columns
        sv = np.linalg.svd(np.vstack(rows), compute_uv=False)
        singular_values[anchored] = sv[-1] / sv[0]
    assert singular_values[False] < 1e-9
    assert singular_values[True] > 1e-3


def test_linearization_is_whitened_by_the_noise_model():
    rng = np.random.default_rng(5)
    calibration, _, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    values = values_of(world_T_camera, U, W)
    sigma = 2.5
    unit = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px,
                                    gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    scaled = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px,
                                      gtsam.noiseModel.Isotropic.Sigma(2, sigma))
    A1, b1 = unit.linearize(values).jacobian()
    A2, b2 = scaled.linearize(values).jacobian()
    np.testing.assert_allclose(A2, A1 / sigma, rtol=1e-12)
    np.testing.assert_allclose(b2, b1 / sigma, rtol=1e-12)
    np.testing.assert_allclose(b1, -unit.unwhitenedError(values), rtol=1e-12)
    e = unit.unwhitenedError(values)
    assert scaled.error(values) == pytest.approx(0.5 * e @ e / sigma**2, rel=1e-12)


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "tukey"])
def test_robust_noise_models(kernel):
    rng = np.random.default_rng(6)
    calibration, _, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    values = values_of(world_T_camera, U, W)
    k, sigma = 1.345, 1.5
    estimator = {"huber": gtsam.noiseModel.mEstimator.Huber.Create(k),
                 "cauchy": gtsam.noiseModel.mEstimator.Cauchy.Create(k),
                 "tukey": gtsam.noiseModel.mEstimator.Tukey.Create(k)}[kernel]
    robust = gtsam.noiseModel.Robust.Create(estimator, gtsam.noiseModel.Isotropic.Sigma(2, sigma))
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px, robust)
    r = np.linalg.norm(factor.unwhitenedError(values)) / sigma
    expected = {  # the m-estimators' loss on the whitened norm, written out independently
        "huber": 0.5 * r * r if r <= k else k * r - 0.5 * k * k,
        "cauchy": 0.5 * k * k * np.log1p((r / k) ** 2),
        "tukey": (k * k / 6) * (1 - (1 - (r / k) ** 2) ** 3) if r <= k else k * k / 6,
    }[kernel]
    assert r > k  # the configuration is in the robust regime
    assert factor.error(values) == pytest.approx(expected, rel=1e-9)
    A, b = factor.linearize(values).jacobian()
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(b))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(factor)
    graph.add(gtsam.PriorFactorPose3(POSE_KEY, world_T_camera,
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    assert graph.error(result) <= graph.error(values)


# -- the cache behind the fast path --------------------------------------------------------------

def test_error_alone_computes_no_jacobians():
    rng = np.random.default_rng(7)
    calibration, _, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    batch = LineReprojectionBatch()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px,
                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0)))
    graph.error(values_of(world_T_camera, U, W))
    assert batch.jacobian_rows == 0 and batch.error_rows == 1
    graph.linearize(values_of(world_T_camera, U, W))
    assert batch.jacobian_rows == 1


def test_cache_follows_values_mutated_in_place_and_alternating_values():
    rng = np.random.default_rng(8)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    batch = LineReprojectionBatch()
    factor = batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px, noise)
    values = values_of(world_T_camera, U, W)
    first = factor.unwhitenedError(values)
    moved_pose = world_T_camera.retract(rng.normal(0, 0.01, 6))
    values.update(POSE_KEY, moved_pose)  # same gtsam.Values object, new content
    moved = factor.unwhitenedError(values)
    np.testing.assert_allclose(moved, reference_errors(K, moved_pose, p, q, start_px, end_px),
                               rtol=1e-9)
    assert not np.allclose(first, moved)
    other = values_of(world_T_camera, U, W)
    for _ in range(3):  # alternate between two Values objects
        np.testing.assert_allclose(factor.unwhitenedError(other), first, rtol=1e-12)
        np.testing.assert_allclose(factor.unwhitenedError(values), moved, rtol=1e-12)
    # Moving only W (the line's Rot2) is seen too.
    values.update(W_KEY, W.retract(np.array([0.01])))
    assert not np.allclose(factor.unwhitenedError(values), moved)


def test_fresh_factor_reading_a_changed_variable_marks_older_factors_stale():
    """A new factor refreshes only the new factors; a value it reads that changed since older
    factors were computed makes those older factors stale (else they would return old rows)."""
    rng = np.random.default_rng(12)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    batch = LineReprojectionBatch()
    older = batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px, noise)
    values = values_of(world_T_camera, U, W)
    older.linearize(values)
    other_pose = gtsam.symbol("x", 2)
    values.insert(other_pose, world_T_camera.retract(rng.normal(0, 0.05, 6)))
    values.update(U_KEY, U.retract(rng.normal(0, 0.02, 3)))  # in place: the line moved
    refreshes = batch.fresh_refreshes
    newer = batch.factor(other_pose, U_KEY, W_KEY, calibration, start_px, end_px, noise)
    newer.linearize(values)
    assert batch.fresh_refreshes == refreshes + 1
    for factor, pose in ((older, POSE_KEY), (newer, other_pose)):
        alone = LineReprojectionBatch().factor(pose, U_KEY, W_KEY, calibration, start_px,
                                               end_px, noise)
        np.testing.assert_allclose(factor.unwhitenedError(values), alone.unwhitenedError(values),
                                   rtol=1e-12)
        got, expected = factor.linearize(values), alone.linearize(values)
        np.testing.assert_allclose(got.getA(), expected.getA(), rtol=1e-12)


def test_batch_shared_by_graphs_with_absent_and_differently_typed_keys():
    rng = np.random.default_rng(9)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    batch = LineReprojectionBatch()
    factors, all_values = [], []
    for _ in range(3):
        calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
        U, W = orthonormal_from_points(p, q)
        factors.append((batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px, noise),
                        reference_errors(K, world_T_camera, p, q, start_px, end_px)))
        all_values.append(values_of(world_T_camera, U, W))
    # A factor of the same batch on keys that exist elsewhere with another type.
    stranger = gtsam.symbol("x", 99)
    batch.factor(stranger, gtsam.symbol("u", 99), gtsam.symbol("w", 99), gtsam.Cal3_S2(),
                 [0, 0], [1, 1], noise)
    for values in all_values:
        values.insert(stranger, gtsam.Point3(1, 2, 3))
    for (factor, expected), values in zip(factors, all_values):
        np.testing.assert_allclose(factor.unwhitenedError(values), expected, rtol=1e-9)


def test_deactivated_factor_is_still_correct_when_evaluated():
    rng = np.random.default_rng(10)
    calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    batch = LineReprojectionBatch()
    factor = batch.factor(POSE_KEY, U_KEY, W_KEY, calibration, start_px, end_px,
                          gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    batch.deactivate(0)
    np.testing.assert_allclose(factor.unwhitenedError(values_of(world_T_camera, U, W)),
                               reference_errors(K, world_T_camera, p, q, start_px, end_px),
                               rtol=1e-9)


def test_many_factors_growing_between_evaluations():
    """Factors added after a first evaluation (array growth) keep their own rows."""
    rng = np.random.default_rng(11)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    batch = LineReprojectionBatch()
    graph, values, expected = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for i in range(70):
        calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
        U, W = orthonormal_from_points(p, q)
        keys = gtsam.symbol("x", i), gtsam.symbol("u", i), gtsam.symbol("w", i)
        for key, value in zip(keys, (world_T_camera, U, W)):
            values.insert(key, value)
        graph.add(batch.factor(*keys, calibration, start_px, end_px, noise))
        expected.append(reference_errors(K, world_T_camera, p, q, start_px, end_px))
        if i % 17 == 0:
            graph.linearize(values)
    for i in range(graph.size()):
        np.testing.assert_allclose(graph.at(i).unwhitenedError(values), expected[i], rtol=1e-9)


# -- degenerate geometry and bad input -------------------------------------------------------------

def line_values(p, q):
    U, W = orthonormal_from_points(p, q)
    return values_of(gtsam.Pose3(), U, W)


@pytest.mark.parametrize("name, p, q", [
    ("through the camera centre", np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.2, 1.0])),
    ("in the principal plane z = 0", np.array([1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0])),
])
def test_collapsed_image_gives_documented_finite_error_and_no_information(name, p, q):
    calibration = gtsam.Cal3_S2(400, 380, 0, 320, 240)
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, [10, 20], [300, 200],
                                      gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    if np.linalg.norm(np.cross(p, q - p)) == 0:  # m = 0: build (U, W) by hand, u1 ⟂ d
        d = (q - p) / np.linalg.norm(q - p)
        u1 = np.cross(d, [1.0, 0, 0])
        u1 /= np.linalg.norm(u1)
        values = values_of(gtsam.Pose3(), gtsam.Rot3(np.column_stack([u1, d, np.cross(u1, d)])),
                           gtsam.Rot2.fromCosSin(0.0, 1.0))
    else:
        values = line_values(p, q)
    e = factor.unwhitenedError(values)
    np.testing.assert_array_equal(e, [DEFAULT_DEGENERATE_RESIDUAL_PX] * 2)
    A, b = factor.linearize(values).jacobian()
    np.testing.assert_array_equal(A, 0.0)
    assert np.all(np.isfinite(b))


def test_near_degenerate_and_behind_camera_are_finite():
    calibration = gtsam.Cal3_S2(400, 380, 0, 320, 240)
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, [10, 20], [300, 200],
                                      gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    for p, q in [(np.array([1e-7, 0, 0]), np.array([1e-7, 0.1, 1.0])),  # passes 0.1 µm from centre
                 (np.array([0.5, 0.2, -3.0]), np.array([-0.5, 0.4, -4.0]))]:  # behind the camera
        values = line_values(p, q)
        A, b = factor.linearize(values).jacobian()
        assert np.all(np.isfinite(A)) and np.all(np.isfinite(b))
        assert np.all(np.isfinite(factor.unwhitenedError(values)))


def test_nan_values_give_no_nan():
    calibration = gtsam.Cal3_S2(400, 380, 0, 320, 240)
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, [10, 20], [300, 200],
                                      gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    values = line_values(np.array([0.0, 0, 2]), np.array([1.0, 0, 3]))
    values.update(POSE_KEY, gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0, 0])))
    A, b = factor.linearize(values).jacobian()
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(b))


@pytest.mark.parametrize("kwargs, message", [
    ({"calibration": gtsam.Cal3_S2(400, 380, 0.5, 320, 240)}, "skew"),
    ({"calibration": gtsam.Cal3_S2(-400, 380, 0, 320, 240)}, "focal"),
    ({"start_px": [np.nan, 1.0]}, "start_px"),
    ({"end_px": [1.0, 2.0, 3.0]}, "end_px"),
    ({"end_px": (1.0, np.inf)}, "end_px"),
    ({"end_px": np.array([1.0, np.nan])}, "end_px"),
    ({"end_px": ["a", 2.0]}, "end_px"),
    ({"anchor_world": np.array([0.0, np.nan, 1.0])}, "anchor_world"),
    ({"anchor_world": [1.0, 2.0]}, "anchor_world"),
    ({"noise_model": gtsam.noiseModel.Isotropic.Sigma(3, 1.0)}, "2-D"),
    ({"w_key": POSE_KEY}, "differ"),
])
def test_bad_arguments_raise_clear_errors(kwargs, message):
    arguments = dict(pose_key=POSE_KEY, u_key=U_KEY, w_key=W_KEY,
                     calibration=gtsam.Cal3_S2(400, 380, 0, 320, 240), start_px=[1.0, 2.0],
                     end_px=[3.0, 4.0], noise_model=gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=message):
        line_reprojection_factor(**arguments)


def test_wrong_value_type_is_a_python_exception():
    calibration = gtsam.Cal3_S2(400, 380, 0, 320, 240)
    factor = line_reprojection_factor(POSE_KEY, U_KEY, W_KEY, calibration, [10, 20], [300, 200],
                                      gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    values = gtsam.Values()
    values.insert(POSE_KEY, gtsam.Point3(0, 0, 0))
    values.insert(U_KEY, gtsam.Rot3())
    values.insert(W_KEY, gtsam.Rot2())
    with pytest.raises(RuntimeError):
        factor.linearize(values)


def jacobian(factor: gtsam.CustomFactor, values: gtsam.Values) -> np.ndarray:
    """A copy of the whitened Jacobian (``getA()`` views memory of the linear factor)."""
    linear = factor.linearize(values)
    return np.array(linear.getA())


def _two_factor_setup(seed: int):
    rng = np.random.default_rng(seed)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    calibration, K, world_T_camera, p, q, start_px, end_px = random_configuration(rng)
    U, W = orthonormal_from_points(p, q)
    batch = LineReprojectionBatch()
    other_pose = gtsam.symbol("x", 1)
    factors = [batch.factor(pose, U_KEY, W_KEY, calibration, start_px, end_px, noise)
               for pose in (POSE_KEY, other_pose)]
    values = values_of(world_T_camera, U, W)
    values.insert(other_pose, world_T_camera.retract(rng.normal(0, 0.05, 6)))

    def alone(pose, at):
        factor = LineReprojectionBatch().factor(pose, U_KEY, W_KEY, calibration, start_px,
                                                end_px, noise)
        return jacobian(factor, at)

    return rng, batch, factors, values, alone


def test_frozen_session_is_exact_when_other_values_are_evaluated_inside_it():
    """Inside ``batch.frozen(values)`` variables are verified once; evaluating at any other
    Values puts other numbers into the cache, after which the frozen Values must be read again:
    the rows returned at the frozen Values are still its own (else they would be the other's)."""
    rng, batch, factors, values, alone = _two_factor_setup(21)
    moved = gtsam.Values(values)
    moved.update(U_KEY, values.atRot3(U_KEY).retract(rng.normal(0, 0.05, 3)))
    with batch.frozen(values):
        for factor in factors:
            factor.linearize(values)  # verified against `values`
        factors[0].linearize(moved)  # the cache now holds `moved`'s line
        for factor, pose in zip(factors, (POSE_KEY, gtsam.symbol("x", 1)), strict=True):
            np.testing.assert_array_equal(jacobian(factor, values), alone(pose, values))
        np.testing.assert_array_equal(jacobian(factors[1], moved),
                                      alone(gtsam.symbol("x", 1), moved))
    with pytest.raises(RuntimeError, match="nest"), batch.frozen(values), batch.frozen(values):
        pass


def test_frozen_session_skips_the_per_factor_reads():
    """What the session saves is real: inside it a factor on verified variables returns its
    rows without reading the Values — so a Values changed in place behind the session's back
    (breaking its promise) is not seen, while outside a session it is."""
    rng, batch, factors, values, alone = _two_factor_setup(22)
    with batch.frozen(values):
        before = jacobian(factors[1], values)
        values.update(U_KEY, values.atRot3(U_KEY).retract(rng.normal(0, 0.05, 3)))
        np.testing.assert_array_equal(jacobian(factors[1], values), before)
    np.testing.assert_array_equal(jacobian(factors[1], values),
                                  alone(gtsam.symbol("x", 1), values))
    assert not np.array_equal(alone(gtsam.symbol("x", 1), values), before)


def test_jacobians_handed_to_gtsam_follow_every_recomputation():
    """Each factor keeps its Jacobians as a gtsam.JacobianVector between linearisations at the
    same point; after any change (in place, or other Values) they are those of the new point."""
    rng, batch, factors, values, alone = _two_factor_setup(23)
    # a factor on another line: unchanged below, so the others are recomputed by index
    other_u, other_w = gtsam.symbol("u", 5), gtsam.symbol("w", 5)
    values.insert(other_u, gtsam.Rot3.Expmap(rng.normal(size=3)))
    values.insert(other_w, gtsam.Rot2(0.7))
    batch.factor(POSE_KEY, other_u, other_w, gtsam.Cal3_S2(500, 500, 0, 320, 240), [10, 20],
                 [300, 200], gtsam.noiseModel.Isotropic.Sigma(2, 1.0)).linearize(values)
    for _ in range(2):
        np.testing.assert_array_equal(jacobian(factors[1], values),
                                      alone(gtsam.symbol("x", 1), values))
    for step in range(3):
        values.update(U_KEY, values.atRot3(U_KEY).retract(rng.normal(0, 0.05, 3)))
        if step == 1:
            factors[1].unwhitenedError(values)  # an error-only pass in between
        for factor, pose in zip(factors, (POSE_KEY, gtsam.symbol("x", 1)), strict=True):
            np.testing.assert_array_equal(jacobian(factor, values), alone(pose, values))


def test_degeneracy_settings_are_read_only():
    """Cached rows were computed with them: changing them later would return stale rows."""
    batch = LineReprojectionBatch(degenerate_residual_px=500.0, degeneracy_tol=1e-8)
    assert (batch.degenerate_residual_px, batch.degeneracy_tol) == (500.0, 1e-8)
    with pytest.raises(AttributeError):
        batch.degenerate_residual_px = 1.0
    with pytest.raises(AttributeError):
        batch.degeneracy_tol = 1.0


def test_one_factors_kernel_constants_are_those_of_the_vectorised_formula():
    """The per-factor constants (Python floats, the path of ``factor()``) are bit for bit those
    of :func:`measurement_constants` (the formula of the kernel's docstring), and every accepted
    spelling of a pixel or an anchor gives the same factor."""
    from linebackend.factors.line_reprojection import (
        _check_anchor,
        _check_pixel,
        _measurement_constants_of_one,
        measurement_constants,
    )

    rng = np.random.default_rng(7)
    for _ in range(200):
        fx, fy = rng.uniform(100, 2000, 2)
        cx, cy, us, vs, ue, ve = rng.uniform(-1e4, 1e4, 6)
        vectorised = measurement_constants(np.array([[fx, fy, cx, cy, us, vs, ue, ve]]).T)[:, 0]
        one = np.array(_measurement_constants_of_one(fx, fy, cx, cy, (us, vs), (ue, ve)))
        np.testing.assert_array_equal(one, vectorised)
    for spelling in ([3.5, -2.0], (3.5, -2.0), np.array([3.5, -2.0]), np.array([[3.5], [-2.0]]),
                     [[3.5, -2.0]],
                     np.array([3.5, -2.0], dtype=np.float32), (np.float64(3.5), -2)):
        assert _check_pixel(spelling, "start_px") == (3.5, -2.0)
    for spelling in ([1.0, 2.5, -3.0], np.array([1.0, 2.5, -3.0]),
                     np.array([1.0, 2.5, -3.0], dtype=np.float32), np.array([[1.0, 2.5, -3.0]])[0]):
        assert _check_anchor(spelling) == (1.0, 2.5, -3.0)
