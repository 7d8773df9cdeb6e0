"""Tests of linebackend.extent: robust map-line extents against the simulator's ground truth.

Everything is at the true poses; the lines are the true ones, or rotated about their midpoints
as a triangulated line is off. Endpoint errors are ``|λ_estimated − λ_true|`` of each end along
the line (the true endpoints' positions along the line used).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from linebackend.datasets.scenes import Scene
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.datasets.trajectories import look_direction_pose
from linebackend.extent import (
    ExtentConfig,
    endpoint_lambdas,
    line_extent,
    line_extents,
)
from linebackend.triangulation import endpoint_points_on_line
from linebackend.types import EUROC_LIKE_CAMERA

K = EUROC_LIKE_CAMERA.K
FRAMES = 40
SCENES = ("room", "corridor", "street")  # corridor: the forward trajectory


def plucker(segment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, q = segment
    d = (q - p) / np.linalg.norm(q - p)
    return d, np.cross(p, d)


def rotated(segment: np.ndarray, degrees: float, axis) -> np.ndarray:
    """The segment rotated by ``degrees`` about ``axis`` through its midpoint."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = math.radians(degrees)
    rotation = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    middle = segment.mean(axis=0)
    return (segment - middle) @ rotation.T + middle


def true_lambdas(segment: np.ndarray, d: np.ndarray, m: np.ndarray) -> np.ndarray:
    return np.sort((segment - np.cross(d, m)) @ d)


def views_of_lines(log) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per true line: the rotations, centres (true poses) and segments of its detections."""
    rows: dict[int, list] = {}
    for i, observed in enumerate(log.observations):
        pose = log.groundtruth.poses[i]
        rotation, centre = pose.rotation().matrix(), np.asarray(pose.translation())
        for row, source in enumerate(observed.source_line_ids):
            if source >= 0:
                rows.setdefault(int(source), []).append(
                    (rotation, centre, log.frames[i].segments_px[row])
                )
    return {
        j: (np.array([r[0] for r in v]), np.array([r[1] for r in v]), np.array([r[2] for r in v]))
        for j, v in rows.items()
    }


def old_extent_lambdas(rotations, centres, segments, d, m) -> np.ndarray:
    """The rule extent.py replaces: min/max of the endpoint rays' closest points."""
    lambdas, _ = endpoint_points_on_line(K, rotations, centres, segments, d, m)
    lambdas = lambdas[np.isfinite(lambdas)]
    return np.array([lambdas.min(), lambdas.max()])


def bound_m(true_length: float) -> float:
    return 1.5 * true_length + 0.3


@pytest.fixture(scope="module")
def scenes():
    """Per scene: (ground-truth lines, views of each line) at σ = 1 px."""
    out = {}
    for name in SCENES:
        log = simulate(name, frames=FRAMES, seed=0, config=ObservationConfig(pixel_sigma=1.0))
        out[name] = (log.groundtruth.lines, views_of_lines(log))
    return out


def stacked(items):
    """Stack per-line (rotations, centres, segments, d, m) for line_extents."""
    rotations = np.concatenate([it[0] for it in items])
    centres = np.concatenate([it[1] for it in items])
    segments = np.concatenate([it[2] for it in items])
    index = np.concatenate([np.full(len(it[0]), k) for k, it in enumerate(items)])
    directions = np.array([it[3] for it in items])
    moments = np.array([it[4] for it in items])
    return rotations, centres, segments, index, directions, moments


def scene_errors(lines, views, degrees=0.0, seed=0):
    """Extents of every line (rotated by ``degrees``): new and old endpoint errors, lengths."""
    rng = np.random.default_rng(seed)
    items, truths, true_lengths = [], [], []
    for j, (rotations, centres, segments) in sorted(views.items()):
        segment = lines[j]
        line = rotated(segment, degrees, rng.normal(size=3)) if degrees else segment
        d, m = plucker(line)
        items.append((rotations, centres, segments, d, m))
        truths.append(true_lambdas(segment, d, m))
        true_lengths.append(float(np.linalg.norm(segment[1] - segment[0])))
    extents = line_extents(K, *stacked(items))
    new = np.array([e.lambdas for e in extents])
    old = np.array([old_extent_lambdas(*it) for it in items])
    truths = np.array(truths)
    determined = np.array([e.determined for e in extents])
    return new - truths, old - truths, new, old, np.array(true_lengths), determined


@pytest.mark.parametrize(
    ("scene", "max_median_mm"), [("room", 10.0), ("corridor", 15.0), ("street", 30.0)]
)
def test_extents_at_the_true_lines_are_bounded_and_better_than_min_max(
    scenes, scene, max_median_mm
):
    new_error, old_error, new, _, true_length, determined = scene_errors(*scenes[scene])
    length = new[:, 1] - new[:, 0]
    assert np.all(np.isfinite(new))
    assert np.all(length <= 1.5 * true_length + 0.3), (length / true_length).max()
    assert determined.mean() > 0.99
    new_median = float(np.median(np.abs(new_error)))
    old_median = float(np.median(np.abs(old_error)))
    print(
        f"{scene}: {len(new)} lines, endpoint error median {1000 * new_median:.1f} mm "
        f"(min/max rule {1000 * old_median:.1f} mm), worst length ratio "
        f"{(length / true_length).max():.2f}"
    )
    assert new_median < max_median_mm / 1000
    assert new_median < old_median


@pytest.mark.parametrize("scene", SCENES)
def test_a_line_half_a_degree_off_keeps_its_extent_bounded(scenes, scene):
    new_error, _, new, _, true_length, _ = scene_errors(*scenes[scene], degrees=0.5, seed=1)
    length = new[:, 1] - new[:, 0]
    assert np.all(np.isfinite(new))
    assert np.all(length <= 1.5 * true_length + 0.3), (length / true_length).max()
    median = float(np.median(np.abs(new_error)))
    print(f"{scene}, lines 0.5° off: endpoint error median {1000 * median:.1f} mm")
    assert np.median(np.abs(new_error)) < 0.03


# ----------------------------------------------------------------------- driving along a line

GRAZING_LENGTH_M = 1.4


def drive_along_a_line(seed: int, beside=0.1, below=0.1, length=GRAZING_LENGTH_M):
    """A camera at 1.5 m driving 10 m along +x past an edge (default 1.4 m, 0.1 m beside, 0.1 m
    below its path) that starts 5 m ahead.

    Returns the true segment and its views (true poses). The far end is seen at ray angles of
    a few degrees; the camera passes the near end (behind it the near plane cuts the line).
    """
    height = 1.5
    segment = np.array([[5.0, beside, height - below], [5.0 + length, beside, height - below]])
    scene = Scene(
        "grazing",
        np.array([0]),
        segment[None],
        np.array([-10.0, -2.0, 1.0]),
        np.array([20.0, 2.0, 2.0]),
        "forward",
    )
    poses = [
        look_direction_pose(np.array([x, 0.0, height]), 0.0, math.radians(4.0))
        for x in np.linspace(-4.0, 6.0, 60)
    ]
    config = ObservationConfig(pixel_sigma=1.0, false_positives_per_frame=0.0)
    log = simulate(scene, trajectory=poses, seed=seed, config=config)
    return segment, views_of_lines(log)[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grazing_drive_along_a_line_min_max_runs_off_and_the_new_rule_does_not(seed):
    segment, (rotations, centres, segments) = drive_along_a_line(seed)
    limit = bound_m(GRAZING_LENGTH_M)
    # At the true line both rules are fine; the new one is close to the true length.
    d, m = plucker(segment)
    assert abs(line_extent(K, rotations, centres, segments, d, m).length_m - 1.4) < 0.1
    # The line as triangulated from such a drive (all planes nearly alike): 3° off.
    d, m = plucker(rotated(segment, 3.0, [0.0, 1.0, 1.0]))
    _, sin_angle, _ = endpoint_lambdas(K, rotations, centres, segments, d, m)[1:]
    assert math.degrees(math.asin(np.nanmin(sin_angle))) < 1.0  # grazing views
    old = old_extent_lambdas(rotations, centres, segments, d, m)
    new = line_extent(K, rotations, centres, segments, d, m)
    ungated = line_extent(K, rotations, centres, segments, d, m, ExtentConfig(min_ray_angle_deg=0))
    print(
        f"seed {seed}: min/max {old[1] - old[0]:.2f} m, new {new.length_m:.2f} m, "
        f"new without the ray-angle gate {ungated.length_m:.2f} m (true 1.40 m)"
    )
    assert old[1] - old[0] > limit  # measured 4.1-13.3 m over seeds 0-5
    assert new.length_m <= limit  # measured 1.79-1.95 m
    assert np.all(new.determined)
    assert new.length_m < ungated.length_m  # the gate is what keeps the far end (2.6-3.2 m)


def sees_end(rotations, centres, segments, end_world, margin_px=3.0, near_px=8.0):
    """Views whose image holds the true endpoint and a detected endpoint within ``near_px``."""
    camera = np.einsum("nji,nj->ni", rotations, end_world - centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (camera @ K.T)[:, :2] / camera[:, 2:]
    inside = (camera[:, 2] > 0.1) & np.all(pixels >= margin_px, axis=1)
    inside &= (pixels[:, 0] <= EUROC_LIKE_CAMERA.width - 1 - margin_px)
    inside &= (pixels[:, 1] <= EUROC_LIKE_CAMERA.height - 1 - margin_px)
    ends = segments.reshape(-1, 2, 2)
    nearest = np.min(np.linalg.norm(ends - pixels[:, None, :], axis=2), axis=1)
    return inside & (nearest < near_px)


def test_ray_angle_gate_measurement_behind_the_default():
    """The measurement behind ``ExtentConfig.min_ray_angle_deg`` (its docstring quotes it).

    Drives along edges 0.05-0.4 m beside and 0.1 m above or 0.3 m below the path, 0.7-3 m
    long, the line rotated 0.5° (random axes): the error of a single view's endpoint (shifted
    by ``inward_bias_px``) against its ray angle, and the extents with gates 0-10°, lines 2° off.
    """
    rng = np.random.default_rng(11)
    bias = ExtentConfig().inward_bias_px
    angles, errors = [], []
    ratios = {gate: [] for gate in (0.0, 3.0, 5.0, 8.0)}
    for beside in (0.05, 0.1, 0.2, 0.4):
        for below in (-0.1, 0.3):
            for length in (0.7, 1.4, 3.0):
                segment, (rotations, centres, segments) = drive_along_a_line(
                    int(rng.integers(1000)), beside, below, length
                )
                for _ in range(3):
                    d, m = plucker(rotated(segment, 0.5, rng.normal(size=3)))
                    truth = true_lambdas(segment, d, m)
                    lambdas, sigmas, sin_angle, _ = endpoint_lambdas(
                        K, rotations, centres, segments, d, m
                    )
                    shifted = lambdas + bias * sigmas * np.array([-1.0, 1.0])
                    for k in range(2):
                        end = segment[np.argmin(np.abs((segment - np.cross(d, m)) @ d - truth[k]))]
                        seen = sees_end(rotations, centres, segments, end)
                        seen &= np.isfinite(shifted[:, k])
                        angles += list(np.degrees(np.arcsin(sin_angle[seen, k])))
                        errors += list(np.abs(shifted[seen, k] - truth[k]))
                    d, m = plucker(rotated(segment, 2.0, rng.normal(size=3)))
                    truth = true_lambdas(segment, d, m)
                    for gate, out in ratios.items():
                        extent = line_extent(
                            K, rotations, centres, segments, d, m,
                            ExtentConfig(min_ray_angle_deg=gate),
                        )
                        out.append(extent.length_m / (truth[1] - truth[0]))
    angles, errors = np.array(angles), np.array(errors)
    p95 = {}
    for low, high in ((0, 3), (3, 5), (5, 8), (8, 90)):
        chosen = (angles >= low) & (angles < high)
        p95[low] = float(np.percentile(errors[chosen], 95))
        print(
            f"ray angle [{low}, {high})°: {chosen.sum()} views, single-view endpoint error "
            f"median {np.median(errors[chosen]):.3f} m, p95 {p95[low]:.3f} m"
        )
    for gate, values in ratios.items():
        print(f"gate {gate}°, lines 2° off: length / true {min(values):.2f}-{max(values):.2f}")
    assert p95[0] > 1.5 * p95[5] and p95[5] > p95[8]
    assert max(ratios[5.0]) < max(ratios[0.0])  # the gate trims the grazing tail
    assert min(ratios[5.0]) > 0.5 > min(ratios[8.0])  # a larger gate starts losing whole ends


# -------------------------------------------------------------------------- exact geometry


def exact_views(segment, centres, look_at):
    """Noise-free segments of ``segment`` seen from cameras at ``centres`` looking at a point."""
    rotations, rows = [], []
    for c in centres:
        forward = (look_at - c) / np.linalg.norm(look_at - c)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        rotation = np.column_stack([right, np.cross(forward, right), forward])
        camera = (segment - c) @ rotation
        pixels = camera @ K.T
        rows.append((pixels[:, :2] / pixels[:, 2:]).reshape(4))
        rotations.append(rotation)
    return np.array(rotations), np.asarray(centres, dtype=float), np.array(rows)


def test_exact_segments_give_the_exact_endpoints_in_the_pixel_convention():
    rng = np.random.default_rng(3)
    exact = ExtentConfig(inward_bias_px=0.0)
    for _ in range(20):
        segment = rng.uniform(-1.0, 1.0, size=(2, 3)) + [0.0, 0.0, 5.0]
        centres = rng.uniform(-1.0, 1.0, size=(6, 3))
        rotations, centres, segments = exact_views(segment, centres, segment.mean(axis=0))
        d, m = plucker(segment)
        extent = line_extent(K, rotations, centres, segments, d, m, exact)
        np.testing.assert_allclose(extent.endpoints_world, segment, atol=1e-8)
        assert np.all(extent.determined)
        # Ordered along d: the opposite orientation swaps them.
        flipped = line_extent(K, rotations, centres, segments, -d, -m, exact)
        np.testing.assert_allclose(flipped.endpoints_world, segment[::-1], atol=1e-8)


def test_no_determining_view_falls_back_to_the_least_grazing_views():
    # A 6 m line seen from 6-12 m ahead, 0.3 m beside: every ray within 3° of the line.
    segment = np.array([[6.0, 0.3, 0.0], [12.0, 0.3, 0.0]])
    centres = np.column_stack([np.linspace(-0.4, 0.4, 9), np.zeros(9), np.zeros(9)])
    rotations, centres, segments = exact_views(segment, centres, np.array([9.0, 0.0, 0.0]))
    d, m = plucker(segment)
    sin_angle = endpoint_lambdas(K, rotations, centres, segments, d, m)[2]
    assert np.degrees(np.arcsin(sin_angle.max())) < 5.0
    extent = line_extent(K, rotations, centres, segments, d, m)
    assert not extent.determined.any()
    assert list(extent.views_used) == [5, 5]
    np.testing.assert_allclose(extent.endpoints_world, segment, atol=1e-6)
    # With a smaller gate the same views determine the ends.
    gated = line_extent(K, rotations, centres, segments, d, m, ExtentConfig(min_ray_angle_deg=1))
    assert gated.determined.all()


def test_sigma_is_the_first_order_effect_of_a_pixel_along_the_segment():
    segment = np.array([[-0.5, 0.2, 4.0], [0.8, -0.3, 6.0]])
    centres = np.array([[0.0, 0.0, 0.0], [0.6, 0.1, 0.2], [-0.7, 0.0, 0.4]])
    rotations, centres, segments = exact_views(segment, centres, segment.mean(axis=0))
    d, m = plucker(segment)
    lambdas, sigmas, _, _ = endpoint_lambdas(K, rotations, centres, segments, d, m, 2.0)
    h = 1e-4
    for view in range(3):
        a, b = segments[view, :2], segments[view, 2:]
        along = (b - a) / np.linalg.norm(b - a)
        for columns in (slice(0, 2), slice(2, 4)):
            moved = segments.copy()
            moved[view, columns] += h * along
            change = endpoint_lambdas(K, rotations, centres, moved, d, m)[0][view] - lambdas[view]
            column = int(np.argmax(np.abs(change)))  # the other endpoint does not move at all
            assert change[1 - column] == 0.0
            assert abs(change[column]) / h == pytest.approx(sigmas[view, column] / 2.0, rel=1e-3)
    # One view: the end's σ is that view's σ.
    single = line_extent(K, rotations[:1], centres[:1], segments[:1], d, m)
    np.testing.assert_allclose(single.endpoint_sigma_m, sigmas[0] / 2.0, rtol=1e-12)


def test_edge_cases_and_input_checks():
    d, m = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])
    empty = line_extent(K, np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 4)), d, m)
    assert np.all(np.isnan(empty.endpoints_world)) and list(empty.views_used) == [0, 0]
    assert math.isnan(empty.length_m)
    with pytest.raises(ValueError, match="direction"):
        line_extent(K, np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 4)), np.zeros(3), m)
    with pytest.raises(ValueError, match="line_index"):
        line_extents(K, np.eye(3)[None], np.zeros((1, 3)), np.ones((1, 4)), [1], d[None], m[None])
    with pytest.raises(ValueError, match="differ in length"):
        line_extents(K, np.eye(3)[None], np.zeros((2, 3)), np.ones((1, 4)), [0], d[None], m[None])
    for bad in (dict(pixel_sigma=0.0), dict(support_views=0), dict(min_ray_angle_deg=-1.0)):
        with pytest.raises(ValueError):
            ExtentConfig(**bad)
    # A line behind the camera places nothing.
    behind = line_extent(
        K, np.eye(3)[None], np.zeros((1, 3)), np.array([[300.0, 200.0, 400.0, 260.0]]),
        np.array([1.0, 0.0, 0.0]), np.cross([0.0, 0.0, -5.0], [1.0, 0.0, 0.0]),
    )
    assert np.all(np.isnan(behind.lambdas))


# ------------------------------------------------------------------------------ vectorised


def test_many_lines_at_once_match_one_by_one_and_time_per_line(scenes):
    items = []
    for lines, views in scenes.values():
        for j, (rotations, centres, segments) in sorted(views.items()):
            line = rotated(lines[j], 1.0, [1.0, 2.0, 3.0])
            items.append((rotations, centres, segments, *plucker(line)))
    args = stacked(items)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        extents = line_extents(K, *args)
        best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    one_by_one = [line_extent(K, *it) for it in items]
    single = time.perf_counter() - t0
    for batched, alone in zip(extents, one_by_one, strict=True):
        np.testing.assert_array_equal(batched.endpoints_world, alone.endpoints_world)
        np.testing.assert_array_equal(batched.endpoint_sigma_m, alone.endpoint_sigma_m)
        np.testing.assert_array_equal(batched.views_used, alone.views_used)
    views = len(args[0]) / len(items)
    print(
        f"{len(items)} lines, {views:.1f} views per line: line_extents "
        f"{1e6 * best / len(items):.0f} µs per line, line_extent one by one "
        f"{1e6 * single / len(items):.0f} µs per line"
    )
    assert len(items) > 500
    assert best / len(items) < 1e-3  # generous: measured ~45 µs on a busy machine


# --------------------------------------------------------------------------- map lines (pipeline)


def _end_ray_angles_deg(line_map, log, line) -> np.ndarray:
    """Per end of a map line, the largest angle (deg) between the line and the ray from a camera
    that kept an observation of its track to that end (computed here, from the map's poses
    and the log, not from the extent module)."""
    removed = {tuple(pair) for pair in line_map.stats.get("removed_observations", [])}
    poses = line_map.pose_by_frame()
    d = line.direction / np.linalg.norm(line.direction)
    best = np.zeros(2)
    for frame in log.frames:
        rows = frame.row_indices()
        for k in np.nonzero(np.asarray(frame.track_ids) == line.id)[0]:
            if (frame.frame, int(rows[k])) in removed:
                continue
            centre = np.asarray(poses[frame.frame].translation())
            for end in range(2):
                ray = line.endpoints_world[end] - centre
                sin = np.linalg.norm(np.cross(ray, d)) / np.linalg.norm(ray)
                best[end] = max(best[end], math.degrees(math.asin(min(sin, 1.0))))
    return best


@pytest.mark.parametrize(("scene", "outlier_rate", "seed"),
                         [("street", 0.0, 4), ("corridor", 0.15, 2)])
def test_weak_map_lines_have_both_ends_seen_at_an_angle(scene, outlier_rate, seed):
    # Named cases: before the rule, these maps held weak lines 30° and 12° off whose far ends
    # only rays at 0.2-0.3° to the line placed — extents of 105 m and 692 m for segments of
    # 3.1 m and 3.7 m. A weak line is mapped only when views at ≥ 15° to it place both its
    # ends (pipeline.WEAK_LINE_MIN_END_RAY_ANGLE_DEG).
    from linebackend.evaluation import extent_excess_m
    from linebackend.pipeline import refine_log

    log = simulate(scene, frames=FRAMES, seed=seed,
                   config=ObservationConfig(outlier_rate=outlier_rate))
    line_map = refine_log(log.header, log.frames).line_map
    weak = [line for line in line_map.lines if line.quality == "weak"]
    assert weak
    for line in weak:
        # the map's ends are σ-weighted means of views' placements: the ray to the mapped end
        # can be a little below the threshold the view's own endpoint passed
        assert _end_ray_angles_deg(line_map, log, line).min() >= 12.0, line.id
    excess = [extent_excess_m(line.endpoints_world, log.groundtruth.lines[line.id])
              for line in line_map.lines if line.id in log.groundtruth.lines]
    assert max(excess) < 5.0  # measured 3.2 m / 2.5 m: wrong "good" lines (~10° off)


def test_agreed_part_is_the_intersection_of_the_steep_views():
    # The extent of a weak line with a lopsided cost: what every view at >= 15° saw.
    from linebackend.pipeline import _agreed_part

    d = np.array([0.0, 0.0, 2.0])  # not unit: the function normalises d and m together
    m = np.cross(np.array([1.0, 0.0, 0.0]), d)  # the line x = 1, y = 0, along z; p0 = (1, 0, 0)
    lambdas = np.array([[0.0, 5.0], [1.0, 4.0], [2.0, 10.0], [-50.0, 90.0]])
    steep, grazing = math.sin(math.radians(30)), math.sin(math.radians(3))
    sin_angle = np.array([[steep, steep], [steep, steep], [steep, steep], [grazing, grazing]])
    union = np.array([[1.0, 0.0, -50.0], [1.0, 0.0, 90.0]])
    ends = _agreed_part(d, m, lambdas, sin_angle, union)
    np.testing.assert_allclose(ends, [[1.0, 0.0, 2.0], [1.0, 0.0, 4.0]])
    # views that saw disjoint parts: a zero-length extent at the middle of the crossed ends
    crossed = _agreed_part(d, m, np.array([[0.0, 1.0], [3.0, 4.0]]), sin_angle[:2], union)
    np.testing.assert_allclose(crossed, [[1.0, 0.0, 2.0], [1.0, 0.0, 2.0]])
    # an end no steep view places keeps the given one
    sin_angle[:, 1] = grazing
    np.testing.assert_allclose(_agreed_part(d, m, lambdas, sin_angle, union)[1], union[1])


# -- step 4: the views that looked at a candidate end vote on it ---------------------------------

WIDTH, HEIGHT = EUROC_LIKE_CAMERA.width, EUROC_LIKE_CAMERA.height
IMAGE = (WIDTH, HEIGHT)


def in_image(rotations, centres, point, margin_px=10.0) -> np.ndarray:
    camera = np.einsum("nji,nj->ni", rotations, point - centres)
    pixels = camera @ K.T
    u, v = pixels[:, 0] / pixels[:, 2], pixels[:, 1] / pixels[:, 2]
    return ((camera[:, 2] > 0) & (u > margin_px) & (u < WIDTH - 1 - margin_px)
            & (v > margin_px) & (v < HEIGHT - 1 - margin_px))


def row_cameras():
    """Six cameras 5-6 m in front of a 2 m line along x (its neighbour beyond, 2.15-4 m)."""
    line = np.array([[0.0, 0.5, 5.0], [2.0, 0.5, 5.0]])
    neighbour = np.array([[2.15, 0.5, 5.0], [4.0, 0.5, 5.0]])
    centres = np.column_stack([np.linspace(-0.5, 1.5, 6), np.zeros(6), np.linspace(-0.5, 0.5, 6)])
    look_at = np.array([1.5, 0.5, 5.0])
    rotations, centres, _ = exact_views(line, centres, look_at)
    return line, neighbour, rotations, centres, look_at


def test_merged_collinear_neighbour_is_voted_out_by_the_views_that_saw_the_gap():
    # A detector merges a line with its collinear neighbour across a small gap in two of the
    # views (LSD on the room's split edges did this): those views run on to 4 m; the other
    # four looked at that part and saw the line end at 2 m. The old rule (no image size)
    # takes the second most outward view; the vote takes the line's own end.
    line, neighbour, rotations, centres, look_at = row_cameras()
    assert in_image(rotations, centres, neighbour[1]).all()  # every view looked there
    merged = np.array([line[0], neighbour[1]])
    segments = np.array([exact_views(merged if i < 2 else line, centres[i:i + 1], look_at)[2][0]
                         for i in range(6)])
    d, m = plucker(line)
    exact = ExtentConfig(inward_bias_px=0.0)
    old = line_extent(K, rotations, centres, segments, d, m, exact)
    np.testing.assert_allclose(old.endpoints_world, merged, atol=1e-6)
    (voted,) = line_extents(K, rotations, centres, segments, np.zeros(6, dtype=int),
                            d[None], m[None], exact, image_size=IMAGE)
    np.testing.assert_allclose(voted.endpoints_world, line, atol=1e-6)
    assert voted.views_used[1] == 4  # the four that saw the end
    # Three merged views against two: the merge has the majority and stays.
    majority = np.array([exact_views(merged if i < 3 else line, centres[i:i + 1], look_at)[2][0]
                         for i in range(5)])
    (kept,) = line_extents(K, rotations[:5], centres[:5], majority, np.zeros(5, dtype=int),
                           d[None], m[None], exact, image_size=IMAGE)
    np.testing.assert_allclose(kept.endpoints_world, merged, atol=1e-6)


def test_views_that_did_not_look_at_an_end_do_not_vote_against_it():
    # The line leaves the image of four views (their detections stop at the border): only
    # the two views that saw the end place it, and no view that could not see it pulls it in.
    line = np.array([[0.0, 0.5, 2.0], [3.0, 0.5, 2.0]])
    centres = np.column_stack([np.linspace(0.0, 2.0, 6), np.zeros(6), np.zeros(6)])
    ahead = np.array([0.0, 0.5, 2.0])  # each camera looks straight on, 2 m from the line
    rotations = np.array([exact_views(line, c[None], c + ahead)[0][0] for c in centres])
    seen = in_image(rotations, centres, line[1], margin_px=0.0)
    rows = []
    for rotation, centre, sees in zip(rotations, centres, seen, strict=True):
        end = 1.0
        if not sees:  # the part of the line inside the image, to 1 px off the border
            lo, hi = 0.0, 1.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                point = line[0] + mid * (line[1] - line[0])
                ok = in_image(rotation[None], centre[None], point, margin_px=1.0)[0]
                lo, hi = (mid, hi) if ok else (lo, mid)
            end = lo
        part = np.array([line[0], line[0] + end * (line[1] - line[0])])
        rows.append(exact_views(part, centre[None], centre + ahead)[2][0])
    assert 2 <= seen.sum() <= 3
    d, m = plucker(line)
    exact = ExtentConfig(inward_bias_px=0.0)
    (extent,) = line_extents(K, rotations, centres, np.array(rows), np.zeros(6, dtype=int),
                             d[None], m[None], exact, image_size=IMAGE)
    np.testing.assert_allclose(extent.endpoints_world, line, atol=1e-6)


def test_fragments_of_one_frame_vote_once():
    # Three views of the line, each detected as two fragments with a gap in the middle.
    # Counted row by row, the inner fragment ends contradict each end as much as the views
    # that saw it support it, and the ends move in; one vote per frame keeps them.
    line, _, rotations, centres, look_at = row_cameras()
    rows, frames, cams = [], [], []
    for i in range(3):
        pieces = [
            np.array([line[0], line[0] + 0.45 * (line[1] - line[0])]),
            np.array([line[0] + 0.55 * (line[1] - line[0]), line[1]])]
        for piece in pieces:
            rows.append(exact_views(piece, centres[i:i + 1], look_at)[2][0])
            frames.append(i)
            cams.append(i)
    cams = np.array(cams)
    d, m = plucker(line)
    exact = ExtentConfig(inward_bias_px=0.0)
    args = (K, rotations[cams], centres[cams], np.array(rows), np.zeros(len(rows), dtype=int),
            d[None], m[None], exact)
    (by_frame,) = line_extents(*args, image_size=IMAGE, view_frames=np.array(frames))
    np.testing.assert_allclose(by_frame.endpoints_world, line, atol=1e-6)
    (by_row,) = line_extents(*args, image_size=IMAGE)
    assert by_row.length_m < 0.9 * 2.0
