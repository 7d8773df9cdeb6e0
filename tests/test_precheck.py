"""precheck_many (the early gates of many attempts in one pass) against triangulate_line.

The reference is :func:`triangulate_line` itself, one track at a time: wherever it fails
before its refinement (too few views, small plane angle, degenerate linear solution, the
uncertainty at the linear solution), ``precheck_many`` must return that failure (status, line,
plane angle); wherever it gets further, ``precheck_many`` must return ``None``. The attempts are
those of real runs (three scenes, wrong associations included), plus named degenerate cases.
"""

from __future__ import annotations

import numpy as np
import pytest

import linebackend.graph as graph_module
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamRunner
from linebackend.triangulation import (  # noqa: PLC2701 - the batched helpers
    TriangulationConfig,
    TriangulationStatus,
    _line_uncertainty,
    line_uncertainties,
    precheck_many,
    triangulate_line,
)

EARLY = {TriangulationStatus.TOO_FEW_VIEWS, TriangulationStatus.SMALL_ANGLE}


@pytest.fixture(scope="module")
def attempts():
    """(K, solve views, information views, config, triangulate_line's result) of real runs.

    The inputs are those the graph builder gives ``precheck_many`` in real runs; the
    reference result is ``triangulate_line`` on each of them alone.
    """
    batches = []

    def capture(K, solve_views, information_views, config):  # noqa: N803
        batches.append((K, list(solve_views), list(information_views), config))
        return precheck_many(K, solve_views, information_views, config)

    original = graph_module.precheck_many
    graph_module.precheck_many = capture
    try:
        for scene, seed, wrong in (("room", 0, 0.0), ("corridor", 1, 0.15), ("clutter", 0, 0.05)):
            config = ObservationConfig(outlier_rate=wrong)
            log = simulate(scene, frames=20, seed=seed, config=config)
            runner = IsamRunner(GraphBuilder(log.header))
            for frame in log.frames:
                runner.step(frame)
            runner.finish()
    finally:
        graph_module.precheck_many = original
    captured = []
    for K, solves, infos, config in batches:  # noqa: N806
        for solve, info in zip(solves, infos, strict=True):
            captured.append((K, solve, info, config,
                             triangulate_line(K, *solve, config, information_views=info)))
    assert len(captured) > 300
    return captured


def _early(result) -> bool:
    """Whether triangulate_line failed before refining (no uncertainty kept, or an early gate)."""
    return result.status in EARLY or (
        not result.ok and result.uncertainty is None
        and result.status in (TriangulationStatus.UNCERTAIN, TriangulationStatus.DEGENERATE))


def test_precheck_many_gives_triangulate_lines_early_failures(attempts):
    by_config: dict[int, list] = {}
    for item in attempts:
        by_config.setdefault(id(item[3]), []).append(item)
    early_seen = passed_seen = 0
    for items in by_config.values():
        K, config = items[0][0], items[0][3]  # noqa: N806
        out = precheck_many(K, [i[1] for i in items], [i[2] for i in items], config)
        for (_, _, _, _, reference), got in zip(items, out, strict=True):
            if _early(reference):
                early_seen += 1
                assert got is not None and got.status is reference.status
                assert got.max_plane_angle_deg == reference.max_plane_angle_deg
                # a line is (d, m) up to a common sign: the eigenvector's sign is free
                sign = 1.0 if float(np.dot(got.direction, reference.direction)) >= 0 else -1.0
                np.testing.assert_allclose(sign * got.direction, reference.direction, atol=1e-6)
                np.testing.assert_allclose(sign * got.moment, reference.moment, atol=1e-6)
            else:
                passed_seen += 1
                assert got is None
    assert early_seen > 200 and passed_seen > 10


def test_batched_uncertainty_equals_one_line_at_a_time(attempts):
    rng = np.random.default_rng(3)
    chosen = [attempts[k] for k in rng.choice(len(attempts), 60, replace=False)]
    R, t, s, d, m = [], [], [], [], []  # noqa: N806
    for _, _, (R_all, t_all, s_all), _, result in chosen:  # noqa: N806
        if not np.all(np.isfinite(result.direction)) or len(s_all) < 2:
            continue
        R.append(np.asarray(R_all))
        t.append(np.asarray(t_all))
        s.append(np.asarray(s_all))
        d.append(result.direction)
        m.append(result.moment)
    many = line_uncertainties(chosen[0][0], R, t, s, np.array(d), np.array(m), 1.0)
    for k, u in enumerate(many):
        one = _line_uncertainty(chosen[0][0], R[k], t[k], s[k], d[k], m[k], 1.0)
        for name in ("direction_sigma_deg", "position_sigma_m", "distance_m"):
            a, b = getattr(u, name), getattr(one, name)
            assert (a == b) or np.isclose(a, b, rtol=1e-7), (k, name, a, b)
        np.testing.assert_allclose(u.covariance, one.covariance, rtol=1e-6,
                                   atol=1e-12 * np.abs(one.covariance).max())


#: A camera and one true line (p, q) for the named cases: cameras looking along +z, identity
#: rotation (world_R_camera = I), exact segments.
_K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
_P, _Q = np.array([-1.0, 0.0, 5.0]), np.array([1.0, 0.5, 5.5])


def _exact_views(world_t_camera):
    """Rotations, centres and exact segments of the line (_P, _Q) seen from these centres."""
    world_R_camera = np.repeat(np.eye(3)[None], len(world_t_camera), axis=0)  # noqa: N806
    centres = np.asarray(world_t_camera, dtype=float)
    segments = []
    for c in centres:
        a, b = _K @ (_P - c), _K @ (_Q - c)
        segments.append([a[0] / a[2], a[1] / a[2], b[0] / b[2], b[1] / b[2]])
    return world_R_camera, centres, np.array(segments)


def test_named_degenerate_cases_in_one_batch():
    """Too few views, parallel planes (motion along the line) and a good track, together."""
    K, p, q = _K, _P, _Q  # noqa: N806

    good = _exact_views([[x, 0.3 * abs(x), 0.5 * x] for x in np.linspace(-3, 3, 12)])
    few = _exact_views([[0.0, 0, 0], [0.5, 0, 0]])
    along = (q - p) / np.linalg.norm(q - p)
    parallel = _exact_views([p - 4.0 * along + k * 0.2 * along for k in range(6)])
    cases = [good, few, parallel]
    out = precheck_many(K, cases, cases, TriangulationConfig())
    reference = [triangulate_line(K, *c, TriangulationConfig(), information_views=c) for c in cases]
    assert out[0] is None and reference[0].ok
    assert out[1].status is reference[1].status is TriangulationStatus.TOO_FEW_VIEWS
    assert out[2].status is reference[2].status
    assert out[2].status in (TriangulationStatus.SMALL_ANGLE, TriangulationStatus.DEGENERATE)
    assert precheck_many(K, [], [], TriangulationConfig()) == []


def test_batched_uncertainty_of_singular_and_nan_lines_equals_one_at_a_time():
    """A line seen from one camera only (singular information), one with a NaN segment and a
    well-seen one, in one batch: each as ``line_uncertainty`` alone says (inf, NaN-free)."""
    from linebackend.triangulation import line_uncertainty

    K, p, q = _K, _P, _Q  # noqa: N806
    d = (q - p) / np.linalg.norm(q - p)
    m = np.cross(p, d)

    good = _exact_views([[x, 0.3 * abs(x), 0.5 * x] for x in np.linspace(-3, 3, 12)])
    one_camera = _exact_views([[0.2, 0.1, 0.0]] * 5)
    with_nan = _exact_views([[x, 0.0, 0.0] for x in np.linspace(-1, 1, 6)])
    with_nan[2][3, 1] = np.nan
    cases = [good, one_camera, with_nan]
    many = line_uncertainties(K, [c[0] for c in cases], [c[1] for c in cases],
                              [c[2] for c in cases], np.array([d] * 3), np.array([m] * 3), 1.0)
    for u, c in zip(many, cases, strict=True):
        one = line_uncertainty(K, *c, d, m, 1.0)
        for name in ("direction_sigma_deg", "position_sigma_m"):
            a, b = getattr(u, name), getattr(one, name)
            assert (a == b) or np.isclose(a, b, rtol=1e-7), (name, a, b)
    assert np.isfinite(many[0].direction_sigma_deg)
    assert many[2].direction_sigma_deg == np.inf
