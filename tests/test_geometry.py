"""Tests of linebackend.geometry against independent computations.

Every formula is checked against something computed another way: points transformed and the line
rebuilt, brute-force least squares over line parameters, determinants of homogeneous points,
cross products of projected points, central differences with an independent Rodrigues formula.
Random sweeps use seeded numpy Generators; degenerate cases are named tests.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from linebackend.geometry import (
    LINE_DOF,
    PLUCKER_DIM,
    LineRelation,
    PluckerLine,
    join_lines,
    join_point_line,
    line_intrinsic_matrix,
    line_motion_matrix_dm,
    line_projection_matrix_dm,
    meet_lines,
    meet_plane_line,
    meet_plane_line_homogeneous,
    orthonormal_from_plucker,
    plucker_D_orthonormal,
    plucker_from_orthonormal,
    world_tangent_D_anchored_tangent,
)

N_CASES = 300


# ---------------------------------------------------------------------------------------------
# Independent helpers (deliberately not using the module under test)
# ---------------------------------------------------------------------------------------------


def rodrigues(theta: np.ndarray) -> np.ndarray:
    """SO(3) exponential by Rodrigues' formula, written independently of the code."""
    angle = float(np.linalg.norm(theta))
    k = np.array([[0, -theta[2], theta[1]], [theta[2], 0, -theta[0]], [-theta[1], theta[0], 0]])
    if angle < 1e-12:
        return np.eye(3) + k
    k = k / angle
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_points(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform(-5, 5, 3)
    q = p + rng.normal(size=3) * rng.uniform(0.3, 3.0)
    return p, q


def random_line(rng: np.random.Generator) -> PluckerLine:
    p, q = random_points(rng)
    line = PluckerLine.from_points(p, q)
    scale = rng.uniform(0.2, 5.0) * rng.choice([-1.0, 1.0])
    return PluckerLine(scale * line.d, scale * line.m)


def point_line_distance_lstsq(q: np.ndarray, p: np.ndarray, d: np.ndarray) -> float:
    t = float(np.linalg.lstsq(d[:, None], q - p, rcond=None)[0][0])
    return float(np.linalg.norm(p + t * d - q))


def line_line_closest_lstsq(p1, d1, p2, d2):
    """Brute-force closest points of two lines: least squares over (t1, t2)."""
    a = np.column_stack([d1, -d2])
    t = np.linalg.lstsq(a, p2 - p1, rcond=None)[0]
    return p1 + t[0] * d1, p2 + t[1] * d2


def two_points(line: PluckerLine) -> tuple[np.ndarray, np.ndarray]:
    """Two points of a line from a least-squares solve of p × d = m (independent of the code)."""
    # p × d = -[d]× p = m ; minimum-norm solution is the point nearest the origin.
    d = line.d
    skew_d = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
    p0 = np.linalg.lstsq(-skew_d, line.m, rcond=None)[0]
    return p0, p0 + d


def on_plane(plane: np.ndarray, x: np.ndarray, tol: float = 1e-9) -> bool:
    return abs(plane[:3] @ x + plane[3]) <= tol * max(1.0, np.linalg.norm(x))


def parallel_up_to_scale(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    return min(np.linalg.norm(a - b), np.linalg.norm(a + b)) <= tol


# ---------------------------------------------------------------------------------------------
# Construction
# ---------------------------------------------------------------------------------------------


def test_from_points_definition_and_point_membership():
    rng = np.random.default_rng(1)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        line = PluckerLine.from_points(p, q)
        np.testing.assert_allclose(line.d, q - p, atol=1e-12)
        np.testing.assert_allclose(line.m, np.cross(p, q - p), atol=1e-12)
        # Any point of the line has the same moment (note 001 §1).
        r = p + rng.uniform(-3, 3) * (q - p)
        np.testing.assert_allclose(np.cross(r, line.d), line.m, atol=1e-9)
        assert abs(line.klein_residual()) < 1e-12
        assert line.contains_point(r)
        assert not line.contains_point(r + np.cross(line.d, rng.normal(size=3)) + 0.1 * line.m)


def test_from_point_direction_matches_from_points():
    rng = np.random.default_rng(2)
    for _ in range(50):
        p, q = random_points(rng)
        a = PluckerLine.from_point_direction(p, q - p)
        b = PluckerLine.from_points(p, q)
        np.testing.assert_allclose(a.dm(), b.dm(), atol=1e-12)


def test_values_are_immutable_copies():
    d = np.array([1.0, 0.0, 0.0])
    line = PluckerLine(d, np.zeros(3))
    d[0] = 5.0
    assert line.d[0] == 1.0
    with pytest.raises(ValueError):
        line.d[0] = 2.0


def test_from_homogeneous_points_both_orders_match_from_points():
    rng = np.random.default_rng(3)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        wa, wb = rng.uniform(0.2, 3.0, 2) * rng.choice([-1.0, 1.0], 2)
        a_xyzw, b_xyzw = np.append(wa * p, wa), np.append(wb * q, wb)
        ref = PluckerLine.from_points(p, q)
        from_xyzw = PluckerLine.from_homogeneous_points_xyzw(a_xyzw, b_xyzw)
        from_wxyz = PluckerLine.from_homogeneous_points_wxyz(
            np.roll(a_xyzw, 1), np.roll(b_xyzw, 1)
        )
        assert from_xyzw.is_close(ref)
        np.testing.assert_allclose(from_wxyz.dm(), from_xyzw.dm(), atol=1e-12)
        # The scale is wa·wb (d = wa b − wb a), so the orientation follows sign(wa·wb).
        np.testing.assert_allclose(from_xyzw.dm(), wa * wb * ref.dm(), atol=1e-9)


def test_homogeneous_point_at_infinity_gives_direction():
    p = np.array([1.0, 2.0, 3.0])
    direction = np.array([0.0, 1.0, -1.0])
    line = PluckerLine.from_homogeneous_points_xyzw(np.append(p, 1.0), np.append(direction, 0.0))
    assert line.is_close(PluckerLine.from_point_direction(p, direction))


def test_from_planes_matches_from_points():
    rng = np.random.default_rng(4)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        ref = PluckerLine.from_points(p, q)
        # Two random planes containing p and q: normals ⟂ d, offsets through p.
        n1 = np.cross(ref.d, rng.normal(size=3))
        n2 = np.cross(ref.d, rng.normal(size=3))
        pi1 = np.append(n1, -n1 @ p) * rng.uniform(0.5, 2)
        pi2 = np.append(n2, -n2 @ q) * rng.uniform(-2, -0.5)
        assert on_plane(pi1, q, 1e-8) and on_plane(pi2, p, 1e-8)
        line = PluckerLine.from_planes(pi1, pi2)
        assert line.is_close(ref, tol=1e-7)
        # The dual Plücker matrix of that line is exactly P Qᵀ − Q Pᵀ (same scale).
        np.testing.assert_allclose(
            line.dual_plucker_matrix(), np.outer(pi1, pi2) - np.outer(pi2, pi1), atol=1e-9
        )


def test_axis_planes_give_axis_line():
    # x = 1 and y = 2 meet in the line through (1, 2, 0) along ±z.
    line = PluckerLine.from_planes([1, 0, 0, -1], [0, 1, 0, -2])
    assert line.is_close(PluckerLine.from_points([1, 2, 0], [1, 2, 1]))


# ---------------------------------------------------------------------------------------------
# Plücker matrices, Klein quadric, scale
# ---------------------------------------------------------------------------------------------


def test_plucker_matrix_equals_outer_products_of_points():
    rng = np.random.default_rng(5)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        a, b = np.append(p, 1.0), np.append(q, 1.0)
        line = PluckerLine.from_points(p, q)
        big_l = line.plucker_matrix()
        np.testing.assert_allclose(big_l, np.outer(a, b) - np.outer(b, a), atol=1e-9)
        assert np.linalg.matrix_rank(big_l) == 2
        assert PluckerLine.from_plucker_matrix(big_l).is_close(line, tol=1e-12)
        # L* L = 0 on the Klein quadric.
        product = line.dual_plucker_matrix() @ big_l
        assert np.abs(product).max() <= 1e-9 * (1 + np.abs(big_l).max() ** 2)


def test_dual_times_primal_is_klein_residual_off_the_quadric():
    rng = np.random.default_rng(6)
    for _ in range(50):
        d, m = rng.normal(size=3), rng.normal(size=3)
        line = PluckerLine(d, m)
        np.testing.assert_allclose(
            line.dual_plucker_matrix() @ line.plucker_matrix(), -(d @ m) * np.eye(4), atol=1e-12
        )


def test_klein_residual_and_projection_to_klein():
    rng = np.random.default_rng(7)
    for _ in range(N_CASES):
        valid = random_line(rng)
        d, m = valid.d + 0.1 * rng.normal(size=3), valid.m + 0.1 * rng.normal(size=3)
        noisy = PluckerLine(d, m)
        fixed = noisy.project_to_klein()
        assert abs(fixed.klein_residual()) < 1e-12
        cost = np.sum((fixed.d - d) ** 2) + np.sum((fixed.m - m) ** 2)
        # Brute force: orthogonal pairs in span(d, m) over a fine angle grid ...
        u = d / np.linalg.norm(d)
        v = m - (m @ u) * u
        v /= np.linalg.norm(v)
        phis = np.linspace(-np.pi, np.pi, 20001)
        e1 = np.cos(phis)[:, None] * u + np.sin(phis)[:, None] * v
        e2 = -np.sin(phis)[:, None] * u + np.cos(phis)[:, None] * v
        grid_cost = (e2 @ d) ** 2 + (e1 @ m) ** 2
        assert cost <= grid_cost.min() + 1e-9
        # ... and random orthogonal pairs anywhere in R³ near the input never do better.
        for _ in range(5):
            dd = d + 0.05 * rng.normal(size=3)
            mm = m + 0.05 * rng.normal(size=3)
            mm -= (mm @ dd) / (dd @ dd) * dd
            assert cost <= np.sum((dd - d) ** 2) + np.sum((mm - m) ** 2) + 1e-12
    # A valid line is its own projection.
    line = random_line(rng)
    np.testing.assert_allclose(line.project_to_klein().dm(), line.dm(), atol=1e-12)


def test_klein_residual_unnormalized_is_dot_product():
    line = PluckerLine([1.0, 2.0, 0.0], [3.0, 0.0, 1.0])
    assert line.klein_residual(normalized=False) == pytest.approx(3.0)
    assert line.klein_residual() == pytest.approx(3.0 / (np.sqrt(5) * np.sqrt(15)))


def test_project_to_klein_degenerate_moment_parallel_to_direction_raises():
    # m ∥ d and |m| > |d|: the nearest Klein point has d' = 0 (a line at infinity).
    with pytest.raises(ValueError, match="zero direction"):
        PluckerLine([1.0, 0.0, 0.0], [3.0, 0.0, 0.0]).project_to_klein()
    # m ∥ d and |m| < |d|: the moment is dropped, the line passes through the origin.
    fixed = PluckerLine([3.0, 0.0, 0.0], [1.0, 0.0, 0.0]).project_to_klein()
    np.testing.assert_allclose(fixed.m, 0.0, atol=1e-15)


def test_normalized_and_is_close_up_to_scale_and_sign():
    rng = np.random.default_rng(8)
    for _ in range(N_CASES):
        line = random_line(rng)
        unit = line.normalized()
        assert np.linalg.norm(unit.d) == pytest.approx(1.0)
        assert unit.d @ line.d > 0  # the sign is kept
        s = rng.uniform(0.1, 10) * rng.choice([-1.0, 1.0])
        assert line.is_close(PluckerLine(s * line.d, s * line.m))
        other = random_line(rng)
        assert not line.is_close(other)
        # Same direction, moved by 1e-3: not the same line.
        shift = np.cross(line.d, rng.normal(size=3))
        shift *= 1e-3 / np.linalg.norm(shift)
        p, q = two_points(line)
        assert not line.is_close(PluckerLine.from_points(p + shift, q + shift))


# ---------------------------------------------------------------------------------------------
# Motions
# ---------------------------------------------------------------------------------------------


def test_rigid_transform_matches_transformed_points_and_keeps_klein():
    rng = np.random.default_rng(9)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        rot, t = random_rotation(rng), rng.uniform(-10, 10, 3)
        line = PluckerLine.from_points(p, q)
        moved = line.transformed(rot, t)
        ref = PluckerLine.from_points(rot @ p + t, rot @ q + t)
        np.testing.assert_allclose(moved.dm(), ref.dm(), atol=1e-9)  # same scale, exactly
        assert abs(moved.klein_residual()) < 1e-12
        np.testing.assert_allclose(
            line_motion_matrix_dm(rot, t) @ line.dm(), ref.dm(), atol=1e-9
        )
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, t
        np.testing.assert_allclose(line.transformed_by_pose(pose).dm(), ref.dm(), atol=1e-9)
        # The rigid motion as a homography agrees.
        np.testing.assert_allclose(line.homography_transformed(pose).dm(), ref.dm(), atol=1e-9)


def test_line_motion_matrix_composes_like_the_rigid_motions():
    rng = np.random.default_rng(10)
    r1, r2 = random_rotation(rng), random_rotation(rng)
    t1, t2 = rng.normal(size=3), rng.normal(size=3)
    composed = line_motion_matrix_dm(r2 @ r1, r2 @ t1 + t2)
    np.testing.assert_allclose(
        composed, line_motion_matrix_dm(r2, t2) @ line_motion_matrix_dm(r1, t1), atol=1e-12
    )


def test_transformed_by_gtsam_pose():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(11)
    line = random_line(rng)
    pose = gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3))
    p, q = two_points(line)
    ref = PluckerLine.from_points(pose.transformFrom(p), pose.transformFrom(q))
    assert line.transformed_by_pose(pose).is_close(ref, tol=1e-9)


def test_homography_matches_transformed_points_and_keeps_klein():
    rng = np.random.default_rng(12)
    for _ in range(N_CASES):
        p, q = random_points(rng)
        h = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
        a, b = h @ np.append(p, 1.0), h @ np.append(q, 1.0)
        line = PluckerLine.from_points(p, q)
        moved = line.homography_transformed(h)
        ref = PluckerLine.from_homogeneous_points_xyzw(a, b)
        np.testing.assert_allclose(moved.dm(), ref.dm(), atol=1e-8 * np.abs(ref.dm()).max())
        assert abs(moved.klein_residual()) < 1e-10


def test_homography_to_plane_at_infinity_raises():
    # H sends every point to W = 0 except along x; the line along y through the origin maps to
    # the plane at infinity (d' = 0).
    h = np.diag([1.0, 1.0, 1.0, 0.0])
    line = PluckerLine.from_points([0, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="infinity"):
        line.homography_transformed(h)


# ---------------------------------------------------------------------------------------------
# Two lines: reciprocal product, relation, distance, perpendicular, intersection
# ---------------------------------------------------------------------------------------------


def intersecting_pair(rng):
    x = rng.uniform(-5, 5, 3)
    d1, d2 = rng.normal(size=3), rng.normal(size=3)
    s1, s2 = rng.uniform(-3, 3, 2)
    return (
        PluckerLine.from_points(x + s1 * d1, x + (s1 + 1.5) * d1),
        PluckerLine.from_points(x + s2 * d2, x - (1.2 - s2) * d2),
        x,
    )


def skew_pair(rng):
    """Two lines with a known common perpendicular: along n at distance h, angle alpha."""
    rot = random_rotation(rng)
    h = rng.uniform(0.05, 4.0)
    alpha = rng.uniform(0.2, np.pi - 0.2)
    c = rng.uniform(-3, 3, 3)
    foot1 = c
    foot2 = c + h * rot[:, 2]
    d1 = rot[:, 0]
    d2 = np.cos(alpha) * rot[:, 0] + np.sin(alpha) * rot[:, 1]
    s1, s2 = rng.uniform(-2, 2, 2)
    line1 = PluckerLine.from_point_direction(foot1 + s1 * d1, rng.uniform(0.5, 3) * d1)
    line2 = PluckerLine.from_point_direction(foot2 + s2 * d2, -rng.uniform(0.5, 3) * d2)
    return line1, line2, foot1, foot2, h


def test_reciprocal_product_symmetric_and_zero_iff_coplanar():
    rng = np.random.default_rng(13)
    for _ in range(N_CASES):
        a, b, _ = intersecting_pair(rng)
        assert a.reciprocal_product(b) == pytest.approx(b.reciprocal_product(a), abs=1e-12)
        assert abs(a.normalized().reciprocal_product(b.normalized())) < 1e-9
        assert a.is_coplanar(b)
        a, b, _, _, h = skew_pair(rng)
        assert a.reciprocal_product(b) == pytest.approx(b.reciprocal_product(a), abs=1e-12)
        assert abs(a.normalized().reciprocal_product(b.normalized())) > 1e-3
        assert not a.is_coplanar(b)
        # Independent: det[A, B, A', B'] of homogeneous points equals ± the reciprocal product.
        pa, pb = two_points(a)
        qa, qb = two_points(b)
        points = [np.append(x, 1.0) for x in (pa, pb, qa, qb)]
        det = np.linalg.det(np.column_stack(points))
        assert abs(det) == pytest.approx(abs(a.reciprocal_product(b)), rel=1e-9)


def test_reciprocal_product_of_parallel_lines_is_zero():
    rng = np.random.default_rng(14)
    for _ in range(50):
        a = random_line(rng)
        b = PluckerLine.from_point_direction(rng.normal(size=3) * 3, -2.0 * a.d)
        assert abs(a.normalized().reciprocal_product(b.normalized())) < 1e-12
        assert a.is_coplanar(b)


def test_relation_named_cases():
    x_axis = PluckerLine.from_points([0, 0, 0], [1, 0, 0])
    assert x_axis.relation(PluckerLine.from_points([0, 1, 0], [5, 1, 0])) is LineRelation.PARALLEL
    assert (
        x_axis.relation(PluckerLine.from_points([7, 0, 0], [-2, 0, 0])) is LineRelation.COINCIDENT
    )
    assert (
        x_axis.relation(PluckerLine.from_points([2, -1, 0], [2, 1, 0]))
        is LineRelation.INTERSECTING
    )
    assert x_axis.relation(PluckerLine.from_points([2, -1, 1], [2, 1, 1])) is LineRelation.SKEW


def test_relation_random_sweep():
    rng = np.random.default_rng(15)
    for _ in range(N_CASES):
        a, b, _ = intersecting_pair(rng)
        assert a.relation(b, distance_tol=1e-7) is LineRelation.INTERSECTING
        a, b, *_ = skew_pair(rng)
        assert a.relation(b) is LineRelation.SKEW
        p, q = two_points(a)
        offset = np.cross(a.d, rng.normal(size=3))
        assert a.relation(PluckerLine.from_points(q + offset, p + offset)) is LineRelation.PARALLEL
        s = rng.uniform(-3, 3)
        coincident = PluckerLine.from_points(p + s * a.d, p - 2 * a.d)
        assert a.relation(coincident, distance_tol=1e-8) is LineRelation.COINCIDENT


def test_line_distance_matches_brute_force_least_squares():
    rng = np.random.default_rng(16)
    for _ in range(N_CASES):
        a, b = random_line(rng), random_line(rng)
        pa, pb = two_points(a)
        qa, qb = two_points(b)
        c1, c2 = line_line_closest_lstsq(pa, pb - pa, qa, qb - qa)
        ref = np.linalg.norm(c1 - c2)
        assert a.distance_to_line(b) == pytest.approx(ref, rel=1e-7, abs=1e-9)
        assert b.distance_to_line(a) == pytest.approx(ref, rel=1e-7, abs=1e-9)
        # The feet are the brute-force closest points.
        f1, f2 = a.closest_points(b)
        np.testing.assert_allclose(f1, c1, atol=1e-7)
        np.testing.assert_allclose(f2, c2, atol=1e-7)


def test_parallel_line_distance_matches_brute_force():
    rng = np.random.default_rng(17)
    for _ in range(N_CASES):
        a = random_line(rng)
        b = PluckerLine.from_point_direction(rng.uniform(-5, 5, 3), rng.uniform(-3, 3) * a.d)
        pa, pb = two_points(a)
        qa, _ = two_points(b)
        ref = point_line_distance_lstsq(qa, pa, pb - pa)
        assert a.distance_to_line(b) == pytest.approx(ref, rel=1e-9, abs=1e-12)
        f1, f2 = a.closest_points(b)
        assert a.contains_point(f1) and b.contains_point(f2)
        assert np.linalg.norm(f2 - f1) == pytest.approx(ref, rel=1e-9, abs=1e-12)
        if ref > 1e-6:
            perp = a.common_perpendicular(b)
            assert abs(perp.d @ a.d) < 1e-9 * np.linalg.norm(perp.d) * np.linalg.norm(a.d)
            assert perp.contains_point(f1) and perp.contains_point(f2)


def test_skew_distance_feet_and_common_perpendicular_against_construction():
    rng = np.random.default_rng(18)
    for _ in range(N_CASES):
        a, b, foot1, foot2, h = skew_pair(rng)
        assert a.distance_to_line(b) == pytest.approx(h, rel=1e-9)
        f1, f2 = a.closest_points(b)
        np.testing.assert_allclose(f1, foot1, atol=1e-9)
        np.testing.assert_allclose(f2, foot2, atol=1e-9)
        assert a.contains_point(f1) and b.contains_point(f2)
        perp = a.common_perpendicular(b)
        assert abs(perp.klein_residual()) < 1e-12
        unit = perp.normalized()
        assert abs(unit.d @ a.normalized().d) < 1e-12
        assert abs(unit.d @ b.normalized().d) < 1e-12
        assert perp.contains_point(foot1) and perp.contains_point(foot2)
        # Lemma 3 of note 001: sign of the reciprocal product vs direction of p1* − p2*.
        recip = a.normalized().reciprocal_product(b.normalized())
        assert np.sign(recip) == np.sign(np.cross(a.d, b.d) @ (f1 - f2))


def test_intersection_lies_on_both_lines():
    rng = np.random.default_rng(19)
    for _ in range(N_CASES):
        a, b, x = intersecting_pair(rng)
        point = a.intersection(b, distance_tol=1e-7)
        np.testing.assert_allclose(point, x, atol=1e-8)
        np.testing.assert_allclose(meet_lines(b, a, distance_tol=1e-7), x, atol=1e-8)
        assert a.contains_point(point, tol=1e-8) and b.contains_point(point, tol=1e-8)
        # For intersecting lines the feet coincide with the intersection.
        f1, f2 = a.closest_points(b)
        np.testing.assert_allclose(f1, x, atol=1e-8)
        np.testing.assert_allclose(f2, x, atol=1e-8)
        perp = a.common_perpendicular(b)
        assert perp.contains_point(x, tol=1e-8)


def test_intersection_of_lines_through_the_origin():
    a = PluckerLine.from_points([0, 0, 0], [1, 1, 0])
    b = PluckerLine.from_points([0, 0, 0], [0, 0, 2])
    np.testing.assert_allclose(a.intersection(b), 0.0, atol=1e-15)


def test_intersection_degenerate_cases_raise():
    x_axis = PluckerLine.from_points([0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="parallel"):
        x_axis.intersection(PluckerLine.from_points([0, 1, 0], [1, 1, 0]))
    with pytest.raises(ValueError, match="coincident"):
        meet_lines(x_axis, PluckerLine.from_points([3, 0, 0], [1, 0, 0]))
    with pytest.raises(ValueError, match="skew"):
        x_axis.intersection(PluckerLine.from_points([0, 1, 1], [0, 2, 1]))
    with pytest.raises(ValueError, match="coincide"):
        x_axis.common_perpendicular(PluckerLine.from_points([3, 0, 0], [1, 0, 0]))


# ---------------------------------------------------------------------------------------------
# Points, distances from a point
# ---------------------------------------------------------------------------------------------


def test_point_distances_and_closest_point_against_least_squares():
    rng = np.random.default_rng(20)
    for _ in range(N_CASES):
        line = random_line(rng)
        p, q = two_points(line)
        x = rng.uniform(-8, 8, 3)
        ref = point_line_distance_lstsq(x, p, q - p)
        assert line.distance_to_point(x) == pytest.approx(ref, rel=1e-9, abs=1e-12)
        foot = line.closest_point(x)
        assert line.contains_point(foot)
        assert abs((x - foot) @ line.d) < 1e-9 * np.linalg.norm(line.d) * max(1, ref)
        assert np.linalg.norm(x - foot) == pytest.approx(ref, rel=1e-9, abs=1e-12)
        origin_ref = point_line_distance_lstsq(np.zeros(3), p, q - p)
        assert line.distance_to_origin() == pytest.approx(origin_ref, rel=1e-9, abs=1e-12)
        p_perp = line.closest_point_to_origin()
        assert line.contains_point(p_perp)
        assert np.linalg.norm(p_perp) == pytest.approx(origin_ref, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(line.point_at(0.0), p_perp, atol=1e-12)
        assert line.contains_point(line.point_at(rng.uniform(-5, 5)))


def test_line_through_origin_distances():
    line = PluckerLine.from_points([0, 0, 0], [1, 2, 3])
    assert line.distance_to_origin() == 0.0
    np.testing.assert_allclose(line.closest_point_to_origin(), 0.0)
    assert line.distance_to_point([0, 0, 1]) == pytest.approx(
        np.linalg.norm(np.cross([0, 0, 1], [1, 2, 3])) / np.linalg.norm([1, 2, 3])
    )


# ---------------------------------------------------------------------------------------------
# Joins and meets
# ---------------------------------------------------------------------------------------------


def test_join_lines_contains_both_lines():
    rng = np.random.default_rng(21)
    for _ in range(N_CASES):
        a, b, x = intersecting_pair(rng)
        plane = join_lines(a, b, distance_tol=1e-7)
        assert np.linalg.norm(plane[:3]) == pytest.approx(1.0)
        for line in (a, b):
            for point in two_points(line):
                assert on_plane(plane, point, 1e-8)
        # Parallel pair.
        c = PluckerLine.from_point_direction(rng.uniform(-5, 5, 3), -a.d)
        plane = join_lines(a, c)
        for line in (a, c):
            for point in two_points(line):
                assert on_plane(plane, point, 1e-8)


def test_join_lines_degenerate_cases_raise():
    x_axis = PluckerLine.from_points([0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="skew"):
        join_lines(x_axis, PluckerLine.from_points([0, 1, 1], [0, 2, 1]))
    with pytest.raises(ValueError, match="coincide"):
        join_lines(x_axis, PluckerLine.from_points([5, 0, 0], [-1, 0, 0]))


def test_meet_plane_line_lies_on_both():
    rng = np.random.default_rng(22)
    for _ in range(N_CASES):
        line = random_line(rng)
        plane = np.append(rng.normal(size=3), rng.uniform(-5, 5))
        x = meet_plane_line(plane, line)
        assert on_plane(plane, x, 1e-8)
        assert line.contains_point(x, tol=1e-8)
        # The Plücker-matrix route L π agrees (independently: the line's L, the plane as given).
        homogeneous = line.plucker_matrix() @ plane
        np.testing.assert_allclose(x, homogeneous[:3] / homogeneous[3], atol=1e-7)


def test_meet_plane_line_degenerate_cases():
    line = PluckerLine.from_points([0, 0, 1], [1, 0, 1])  # z = 1, along x
    with pytest.raises(ValueError, match="lies in the plane"):
        meet_plane_line([0, 0, 1, -1], line)  # the plane z = 1 contains the line
    with pytest.raises(ValueError, match="parallel"):
        meet_plane_line([0, 0, 1, 0], line)  # z = 0 is parallel to it
    at_infinity = meet_plane_line_homogeneous([0, 0, 1, 0], line)
    assert at_infinity[3] == 0.0 and parallel_up_to_scale(at_infinity[:3], line.d)
    with pytest.raises(ValueError, match="zero normal"):
        meet_plane_line([0, 0, 0, 1], line)


def test_join_point_line_contains_point_and_line():
    rng = np.random.default_rng(23)
    for _ in range(N_CASES):
        line = random_line(rng)
        x = rng.uniform(-5, 5, 3)
        plane = join_point_line(x, line)
        assert np.linalg.norm(plane[:3]) == pytest.approx(1.0)
        assert on_plane(plane, x, 1e-8)
        for point in two_points(line):
            assert on_plane(plane, point, 1e-8)
        # Independent: the plane through three points.
        p, q = two_points(line)
        normal = np.cross(p - x, q - x)
        assert parallel_up_to_scale(plane[:3], normal, 1e-7)


def test_join_point_line_point_on_line_raises():
    line = PluckerLine.from_points([1, 2, 3], [2, 2, 3])
    with pytest.raises(ValueError, match="lies on the line"):
        join_point_line([5, 2, 3], line)


def test_meet_of_join_roundtrip():
    # Meet the join plane of a point and a line with another line through the point.
    rng = np.random.default_rng(24)
    for _ in range(50):
        line = random_line(rng)
        x = rng.uniform(-5, 5, 3)
        plane = join_point_line(x, line)
        crossing = PluckerLine.from_point_direction(x, plane[:3] + 0.3 * rng.normal(size=3))
        np.testing.assert_allclose(meet_plane_line(plane, crossing), x, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------------


def random_camera(rng):
    fx, fy = rng.uniform(300, 700, 2)
    k = np.array(
        [[fx, rng.uniform(-5, 5), rng.uniform(200, 400)], [0, fy, rng.uniform(150, 300)], [0, 0, 1]]
    )
    rot, t = random_rotation(rng), rng.uniform(-3, 3, 3)
    return k, rot, t


def test_line_projection_matrix_matches_cross_of_projected_points():
    rng = np.random.default_rng(25)
    for _ in range(N_CASES):
        k, rot, t = random_camera(rng)
        p_cam = k @ np.column_stack([rot, t])
        if rng.uniform() < 0.3:  # also a fully general 3×4 matrix
            p_cam = rng.normal(size=(3, 4))
        a, b = random_points(rng)
        line = PluckerLine.from_points(a, b)
        xa, xb = p_cam @ np.append(a, 1), p_cam @ np.append(b, 1)
        ref = np.cross(xa, xb)
        l_img = line.project(p_cam)
        np.testing.assert_allclose(l_img, ref, atol=1e-9 * np.abs(ref).max())
        np.testing.assert_allclose(
            line_projection_matrix_dm(p_cam) @ line.dm(), ref, atol=1e-9 * np.abs(ref).max()
        )
        # Projection of any other point of the line lies on the image line.
        xc = p_cam @ np.append(a + rng.uniform(-2, 2) * (b - a), 1)
        assert abs(l_img @ xc) <= 1e-9 * np.linalg.norm(l_img) * np.linalg.norm(xc)


def test_line_intrinsic_route_matches_projected_pixels():
    rng = np.random.default_rng(26)
    for _ in range(N_CASES):
        k, rot, t = random_camera(rng)
        camera_T_world = np.eye(4)
        camera_T_world[:3, :3], camera_T_world[:3, 3] = rot, t
        a, b = random_points(rng)
        line = PluckerLine.from_points(a, b)
        l_img = line.image_line(k, camera_T_world)
        # Independent: pixels of the two points (homogeneous, not divided by depth).
        xa, xb = k @ (rot @ a + t), k @ (rot @ b + t)
        np.testing.assert_allclose(l_img, np.cross(xa, xb), atol=1e-9 * np.abs(l_img).max())
        np.testing.assert_allclose(
            l_img, line.project(k @ np.column_stack([rot, t])), atol=1e-9 * np.abs(l_img).max()
        )
        # Pixel coordinates (u, v, 1) of both points satisfy l · x = 0.
        for x in (xa, xb):
            if abs(x[2]) > 1e-3:
                pix = x / x[2]
                assert abs(l_img @ pix) / np.linalg.norm(l_img[:2]) < 1e-6


def test_line_intrinsic_matrix_closed_forms():
    fx, fy, cx, cy, s = 458.6, 457.3, 367.2, 248.4, 2.5
    k0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    expected = np.array([[fy, 0, 0], [0, fx, 0], [-fy * cx, -fx * cy, fx * fy]])
    np.testing.assert_allclose(line_intrinsic_matrix(k0), expected, rtol=1e-14)
    k = np.array([[fx, s, cx], [0, fy, cy], [0, 0, 1]])
    np.testing.assert_allclose(
        line_intrinsic_matrix(k), np.linalg.det(k) * np.linalg.inv(k).T, rtol=1e-12
    )


def test_image_line_accepts_gtsam_pose():
    gtsam = pytest.importorskip("gtsam")
    from linebackend.types import EUROC_LIKE_CAMERA

    rng = np.random.default_rng(27)
    world_T_camera = gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3))
    line = random_line(rng)
    k = EUROC_LIKE_CAMERA.K
    np.testing.assert_allclose(
        line.image_line(k, world_T_camera.inverse()),
        line.image_line(k, world_T_camera.inverse().matrix()),
        atol=1e-9,
    )
    # Against gtsam's own point projection: both endpoints' pixels lie on the image line.
    camera = gtsam.PinholeCameraCal3_S2(world_T_camera, EUROC_LIKE_CAMERA.calibration())
    l_img = line.image_line(k, world_T_camera.inverse())
    for point in two_points(line):
        if world_T_camera.transformTo(point)[2] > 0.1:
            uv = camera.project(point)
            assert abs(l_img @ np.append(uv, 1)) / np.linalg.norm(l_img[:2]) < 1e-6


# ---------------------------------------------------------------------------------------------
# Orthonormal representation
# ---------------------------------------------------------------------------------------------


def assert_rotation(u: np.ndarray) -> None:
    np.testing.assert_allclose(u.T @ u, np.eye(3), atol=1e-12)
    assert np.linalg.det(u) == pytest.approx(1.0, abs=1e-12)


def test_orthonormal_round_trip():
    rng = np.random.default_rng(28)
    for _ in range(N_CASES):
        line = random_line(rng)
        u, w = orthonormal_from_plucker(line.d, line.m)
        assert_rotation(u)
        assert np.hypot(*w) == pytest.approx(1.0)
        assert w[0] >= 0 and w[1] > 0
        np.testing.assert_allclose(u[:, 0], line.m / np.linalg.norm(line.m), atol=1e-12)
        np.testing.assert_allclose(u[:, 1], line.d / np.linalg.norm(line.d), atol=1e-12)
        d, m = plucker_from_orthonormal(u, w)
        assert d @ d + m @ m == pytest.approx(1.0)
        assert PluckerLine(d, m).is_close(line, tol=1e-9)
        # w2/w1 is the inverse distance to the origin.
        assert w[0] / w[1] == pytest.approx(line.distance_to_origin(), rel=1e-9)


def test_orthonormal_line_through_origin():
    for direction in ([0, 0, 1.0], [1.0, 0, 0], [1.0, -2.0, 0.5]):
        line = PluckerLine.from_points([0, 0, 0], direction)
        u, w = orthonormal_from_plucker(line.d, line.m)
        assert_rotation(u)
        np.testing.assert_array_equal(w, [0.0, 1.0])
        assert abs(u[:, 0] @ line.d) < 1e-12
        # Deterministic.
        u_again, _ = orthonormal_from_plucker(line.d, line.m)
        np.testing.assert_array_equal(u, u_again)
        d, m = plucker_from_orthonormal(u, w)
        assert PluckerLine(d, m).is_close(line)
        assert np.all(np.isfinite(plucker_D_orthonormal(u, w)))
    # Moment of rounding-noise size is treated as zero.
    p = np.array([0.1, 0.2, 0.3])
    line = PluckerLine.from_points(p, 3 * p)
    u, w = orthonormal_from_plucker(line.d, line.m)
    assert_rotation(u)


def test_orthonormal_klein_violation_and_zero_direction_raise():
    with pytest.raises(ValueError, match="Klein"):
        orthonormal_from_plucker(np.array([1.0, 0, 0]), np.array([1.0, 1.0, 0]))
    with pytest.raises(ValueError, match="zero"):
        orthonormal_from_plucker(np.zeros(3), np.array([1.0, 1.0, 0]))


def test_plucker_D_orthonormal_against_central_differences():
    rng = np.random.default_rng(29)
    step = 1e-6
    cases = [random_line(rng) for _ in range(100)]
    cases.append(PluckerLine.from_points([0, 0, 0], [1, 2, 3]))  # through the origin: w1 = 0
    for line in cases:
        u, w = orthonormal_from_plucker(line.d, line.m)
        jac = plucker_D_orthonormal(u, w)
        assert jac.shape == (PLUCKER_DIM, LINE_DOF)
        w_mat = np.array([[w[0], -w[1]], [w[1], w[0]]])
        numeric = np.zeros((PLUCKER_DIM, LINE_DOF))
        for i in range(LINE_DOF):
            delta = np.zeros(LINE_DOF)
            delta[i] = step
            cols = []
            for sign in (1.0, -1.0):
                theta, phi = sign * delta[:3], sign * delta[3]
                u_new = u @ rodrigues(theta)
                r_phi = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
                w_new = (w_mat @ r_phi)[:, 0]
                cols.append(np.concatenate(plucker_from_orthonormal(u_new, w_new)))
            numeric[:, i] = (cols[0] - cols[1]) / (2 * step)
        err = np.abs(jac - numeric).max() / max(1.0, np.abs(numeric).max())
        assert err <= 1e-7


def _orthonormal_by_hand(d: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, float]:
    """U = [m/|m|, d/|d|, m×d/|m×d|] and the angle of (|m|, |d|), from a line with d·m = 0."""
    u1, u2 = m / np.linalg.norm(m), d / np.linalg.norm(d)
    return np.column_stack([u1, u2, np.cross(u1, u2)]), float(
        np.arctan2(np.linalg.norm(d), np.linalg.norm(m)))


def test_world_tangent_D_anchored_tangent_against_central_differences():
    """Perturb the anchored values (U_a·Exp(θ), W_a·R(φ)), rebuild the world line by hand
    (m = m_a + a × d) and its world orthonormal representation, and read the world tangent
    back with gtsam's Rot3 log map; the 4×4 Jacobian must match."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(31)
    step = 1e-6
    for case in range(60):  # (at a world line through the origin the world tangent is not
        # defined: its u1 is arbitrary; the map reports such a line's covariance in it anyway)
        p, q = rng.normal(0, 4, 3), rng.normal(0, 4, 3)
        anchor = rng.normal(0, 4, 3)
        d = q - p
        u_a, angle_a = _orthonormal_by_hand(d, np.cross(p - anchor, d))
        u_w, angle_w = _orthonormal_by_hand(d, np.cross(p, d))
        numeric = np.zeros((LINE_DOF, LINE_DOF))
        for i in range(LINE_DOF):
            cols = []
            for sign in (1.0, -1.0):
                delta = np.zeros(LINE_DOF)
                delta[i] = sign * step
                u_new = u_a @ rodrigues(delta[:3])
                phi = angle_a + delta[3]
                d_new, m_a_new = np.sin(phi) * u_new[:, 1], np.cos(phi) * u_new[:, 0]
                u_w_new, angle_w_new = _orthonormal_by_hand(
                    d_new, m_a_new + np.cross(anchor, d_new))
                cols.append(np.concatenate([
                    gtsam.Rot3.Logmap(gtsam.Rot3(u_w.T @ u_w_new)), [angle_w_new - angle_w]]))
            numeric[:, i] = (cols[0] - cols[1]) / (2 * step)
        analytic = world_tangent_D_anchored_tangent(u_a, (np.cos(angle_a), np.sin(angle_a)),
                                                    anchor)
        assert np.abs(analytic - numeric).max() <= 1e-6 * max(1.0, np.abs(numeric).max()), case


def test_gtsam_boundary_round_trip():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(30)
    for _ in range(50):
        line = random_line(rng)
        rot_u, rot_w = line.to_orthonormal()
        assert isinstance(rot_u, gtsam.Rot3) and isinstance(rot_w, gtsam.Rot2)
        assert PluckerLine.from_orthonormal(rot_u, rot_w).is_close(line)
        u, w = orthonormal_from_plucker(line.d, line.m)
        w_mat = np.array([[w[0], -w[1]], [w[1], w[0]]])
        assert PluckerLine.from_orthonormal(u, w_mat).is_close(line)
        assert PluckerLine.from_orthonormal(u, w).is_close(line)
        # gtsam's own retract moves the line as the Jacobian predicts.
        xi = 1e-6 * rng.normal(size=LINE_DOF)
        moved_u, moved_w = rot_u.retract(xi[:3]), rot_w.retract(xi[3:])
        d, m = plucker_from_orthonormal(moved_u.matrix(), [moved_w.c(), moved_w.s()])
        d0, m0 = plucker_from_orthonormal(u, w)
        predicted = np.concatenate([d0, m0]) + plucker_D_orthonormal(u, w) @ xi
        np.testing.assert_allclose(np.concatenate([d, m]), predicted, atol=1e-11)


def test_from_orthonormal_w2_zero_raises():
    with pytest.raises(ValueError, match="zero"):
        PluckerLine.from_orthonormal(np.eye(3), (1.0, 0.0))


# ---------------------------------------------------------------------------------------------
# Degenerate inputs, module boundary
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: PluckerLine(np.zeros(3), np.ones(3)), "zero"),
        (lambda: PluckerLine([np.nan, 0, 1], np.zeros(3)), "non-finite"),
        (lambda: PluckerLine([1, 0], np.zeros(3)), "shape"),
        (lambda: PluckerLine.from_points([1, 2, 3], [1, 2, 3]), "coincide"),
        (lambda: PluckerLine.from_point_direction([1, 2, 3], [0, 0, 0]), "zero"),
        (lambda: PluckerLine.from_planes([0, 0, 1, 0], [0, 0, 2, 5]), "parallel"),
        (lambda: PluckerLine.from_planes([0, 0, 0, 1], [0, 0, 2, 5]), "zero normal"),
        (
            lambda: PluckerLine.from_homogeneous_points_xyzw([1, 0, 0, 0], [0, 1, 0, 0]),
            "infinity",
        ),
        (
            lambda: PluckerLine.from_homogeneous_points_xyzw([1, 2, 3, 1], [2, 4, 6, 2]),
            "coincide",
        ),
        (lambda: PluckerLine.from_homogeneous_points_wxyz([0, 1, 0, 0], [0, 0, 1, 0]), "infinity"),
        (lambda: line_projection_matrix_dm(np.eye(3)), "3×4"),
    ],
    ids=[
        "zero-direction",
        "nan-input",
        "wrong-shape",
        "coincident-points",
        "zero-direction-vector",
        "parallel-planes",
        "zero-plane-normal",
        "both-points-at-infinity",
        "same-homogeneous-point",
        "wxyz-both-at-infinity",
        "wrong-camera-shape",
    ],
)
def test_degenerate_inputs_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_no_nan_in_near_degenerate_results():
    # Nearly parallel but not within tolerance: results are finite.
    a = PluckerLine.from_points([0, 0, 0], [1, 0, 0])
    b = PluckerLine.from_point_direction([0, 1, 0], [1, 1e-6, 0])
    for value in (a.distance_to_line(b), *a.closest_points(b), a.common_perpendicular(b).dm()):
        assert np.all(np.isfinite(value))
    # Exactly parallel: defined results, no NaN.
    c = PluckerLine.from_point_direction([0, 1, 0], [2, 0, 0])
    assert a.distance_to_line(c) == pytest.approx(1.0)
    for value in a.closest_points(c):
        assert np.all(np.isfinite(value))


def test_geometry_does_not_import_gtsam():
    code = "import sys, linebackend.geometry; sys.exit('gtsam' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
