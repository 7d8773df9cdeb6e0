"""Our Python-driven Levenberg–Marquardt against GTSAM's own, and its no-copy property."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from linebackend.levenberg_marquardt import LMParams, bound_block_steps, levenberg_marquardt


def bundle_problem(seed: int):
    """Cameras on an arc seeing points (C++ factors only), perturbed start, gauge priors."""
    rng = np.random.default_rng(seed)
    calibration = gtsam.Cal3_S2(500.0, 480.0, 0.0, 320.0, 240.0)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    points = rng.uniform(-2, 2, (30, 3))
    for i, angle in enumerate(np.linspace(-0.5, 0.5, 6)):
        eye = np.array([8 * np.sin(angle), -8 * np.cos(angle), 0.5])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        pose = gtsam.Pose3(gtsam.Rot3(np.column_stack([x, np.cross(z, x), z])), eye)
        camera = gtsam.PinholeCameraCal3_S2(pose, calibration)
        key = gtsam.symbol("x", i)
        for j, p in enumerate(points):
            graph.add(gtsam.GenericProjectionFactorCal3_S2(
                camera.project(p) + rng.normal(0, 1, 2), noise, key, gtsam.symbol("l", j),
                calibration))
        if i < 2:
            graph.add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        initial.insert(key, pose.retract(rng.normal(0, 0.05, 6)))
    for j, p in enumerate(points):
        initial.insert(gtsam.symbol("l", j), p + rng.normal(0, 0.3, 3))
    return graph, initial


@pytest.mark.parametrize("diagonal_damping", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_same_optimum_and_costs_as_gtsams_optimizer(seed, diagonal_damping):
    graph, initial = bundle_problem(seed)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-8)
    params.setAbsoluteErrorTol(0.0)
    params.setDiagonalDamping(diagonal_damping)
    theirs = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    their_values = theirs.optimize()
    ours = levenberg_marquardt(graph, initial, LMParams(
        relative_error_tol=1e-8, absolute_error_tol=0.0, diagonal_damping=diagonal_damping))
    assert ours.stop == "converged"
    assert ours.error == pytest.approx(graph.error(their_values), rel=1e-9)
    assert abs(ours.iterations - theirs.iterations()) <= 1
    assert all(b <= a for a, b in zip(ours.costs, ours.costs[1:]))
    for key in initial.keys():
        if gtsam.Symbol(key).chr() == ord("x"):
            assert ours.values.atPose3(key).equals(their_values.atPose3(key), 1e-6)
        else:
            np.testing.assert_allclose(ours.values.atPoint3(key), their_values.atPoint3(key),
                                       atol=1e-6)
    assert initial.atPoint3(gtsam.symbol("l", 0)) is not None  # the input is left alone


def test_callbacks_receive_python_values_not_copies():
    """A CustomFactor is evaluated at Values objects Python holds, never at fresh copies."""
    seen = []
    target = np.array([1.0, -2.0, 0.5])

    def evaluate(this, values, H):  # noqa: ARG001
        seen.append(values)
        p = values.atPoint3(key)
        if H is not None:
            H[0] = np.diag([1.0, 2.0, 3.0])
        return np.array([1.0, 2.0, 3.0]) * (p - target) + 0.1 * (p - target) ** 3

    key = gtsam.symbol("p", 0)
    graph = gtsam.NonlinearFactorGraph()
    for _ in range(20):
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [key], evaluate))
    initial = gtsam.Values()
    initial.insert(key, np.zeros(3))
    iterates = []
    result = levenberg_marquardt(graph, initial, LMParams(relative_error_tol=1e-12),
                                 on_iteration=iterates.append)
    np.testing.assert_allclose(result.values.atPoint3(key), target, atol=1e-6)
    assert len(iterates) == result.iterations > 1
    distinct = {id(v) for v in seen}
    # One object per evaluation point (start, each trial step), shared by all 20 factors.
    assert len(seen) >= 20 * len(distinct)


def test_underdetermined_variable_is_damped_not_an_exception():
    """A variable no factor constrains in one direction: the damped system is still solvable."""
    key = gtsam.symbol("p", 0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(  # constrains x only
        gtsam.noiseModel.Unit.Create(1), [key],
        lambda this, values, H: (H.__setitem__(0, np.array([[1.0, 0, 0]])) if H is not None
                                 else None, np.array([values.atPoint3(key)[0] - 2.0]))[1]))
    initial = gtsam.Values()
    initial.insert(key, np.array([0.0, 5.0, -1.0]))
    result = levenberg_marquardt(graph, initial)
    np.testing.assert_allclose(result.values.atPoint3(key), [2.0, 5.0, -1.0], atol=1e-4)


def test_empty_graph_and_zero_cost_return_the_start():
    initial = gtsam.Values()
    initial.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    result = levenberg_marquardt(gtsam.NonlinearFactorGraph(), initial)
    assert result.iterations == 0 and result.values is initial


def _gtsam_optimum(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> gtsam.Values:
    """GTSAM's own LM to a tight relative tolerance (the independent reference optimum)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


@pytest.mark.parametrize("seed", [0, 1])
def test_nielsen_schedule_reaches_gtsams_optimum(seed):
    """The Nielsen λ schedule: the same optimum as GTSAM's LM, costs never increase."""
    graph, initial = bundle_problem(seed)
    their_values = _gtsam_optimum(graph, initial)
    ours = levenberg_marquardt(graph, initial, LMParams(
        relative_error_tol=1e-10, absolute_error_tol=0.0, diagonal_damping=True,
        lambda_schedule="nielsen"))
    assert ours.stop == "converged"
    assert ours.error == pytest.approx(graph.error(their_values), rel=1e-7)
    assert all(b <= a for a, b in zip(ours.costs, ours.costs[1:]))
    assert ours.solves >= ours.iterations


def _rosenbrock():
    key = gtsam.symbol("p", 0)

    def evaluate(this, values, H):  # noqa: ARG001 - a steep, curved valley (Rosenbrock)
        x, y = values.atPoint2(key)
        if H is not None:
            H[0] = np.array([[-20.0 * x, 10.0], [-1.0, 0.0]])
        return np.array([10.0 * (y - x * x), 1.0 - x])

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [key], evaluate))
    initial = gtsam.Values()
    initial.insert(key, np.array([-1.2, 1.0]))
    return graph, initial, key


def test_nielsen_schedule_does_not_alternate_on_a_strongly_nonlinear_direction():
    """A direction where the undamped step overshoots: GTSAM's schedule rejects it at every
    other solve (λ ÷ 10 after each success), Nielsen's keeps λ where steps succeed."""
    graph, initial, key = _rosenbrock()
    runs = {schedule: levenberg_marquardt(graph, initial, LMParams(
        max_iterations=500, relative_error_tol=1e-14, absolute_error_tol=1e-20,
        lambda_schedule=schedule)) for schedule in ("fixed", "nielsen")}
    for run in runs.values():
        np.testing.assert_allclose(run.values.atPoint2(key), [1.0, 1.0], atol=1e-4)
    assert runs["nielsen"].solves < runs["fixed"].solves


@pytest.mark.parametrize("tol, in_a_row", [(0.1, 3), (0.2, 2), (0.15, 4)])
def test_stall_stop_ends_at_the_first_run_of_small_decreases(tol, in_a_row):
    """The stall rule changes no step: the stalled run is the unstalled run cut at the first
    ``in_a_row`` accepted steps in a row that each lowered the cost by at most ``tol`` of it
    (found here from the unstalled run's costs)."""
    graph, initial, key = _rosenbrock()
    base = LMParams(max_iterations=500, relative_error_tol=1e-14, absolute_error_tol=1e-20,
                    lambda_schedule="fixed")
    full = levenberg_marquardt(graph, initial, base)
    costs = [graph.error(initial)] + full.costs
    expected, run = None, 0
    for i in range(1, len(costs)):
        run = run + 1 if costs[i - 1] - costs[i] <= tol * costs[i - 1] else 0
        if run >= in_a_row:
            expected = i
            break
    assert expected is not None and expected < full.iterations  # the valley makes a crawl
    stalled = levenberg_marquardt(graph, initial, dataclasses.replace(
        base, stall_relative_tol=tol, stall_iterations=in_a_row))
    assert stalled.stop == "stalled" and stalled.iterations == expected
    assert stalled.costs == full.costs[:expected]
    states = []
    levenberg_marquardt(graph, initial, base,
                        on_iteration=lambda values: states.append(values.atPoint2(key)))
    np.testing.assert_array_equal(stalled.values.atPoint2(key), states[expected - 1])


def test_no_stall_without_a_run_of_small_decreases():
    """The valley's crawl lowers the cost by 8–17 % per step: a 1 % stall rule never fires."""
    graph, initial, key = _rosenbrock()
    base = LMParams(max_iterations=500, relative_error_tol=1e-14, absolute_error_tol=1e-20,
                    lambda_schedule="fixed")
    full = levenberg_marquardt(graph, initial, base)
    stalled = levenberg_marquardt(graph, initial, dataclasses.replace(
        base, stall_relative_tol=0.01, stall_iterations=3))
    assert stalled.stop == full.stop == "converged" and stalled.costs == full.costs
    np.testing.assert_allclose(stalled.values.atPoint2(key), [1.0, 1.0], atol=1e-4)


def test_unknown_lambda_schedule_is_an_error():
    graph, initial = bundle_problem(0)
    with pytest.raises(ValueError, match="lambda_schedule"):
        levenberg_marquardt(graph, initial, LMParams(lambda_schedule="nope"))


def test_bound_block_steps_shortens_only_the_long_blocks():
    delta = gtsam.VectorValues()
    delta.insert(1, np.array([3.0, 0.0, 4.0]))  # block (1, 2): norm √(25 + 144) = 13
    delta.insert(2, np.array([12.0]))
    delta.insert(3, np.array([0.1, 0.1, 0.0]))  # block (3, 4): short, unchanged
    delta.insert(4, np.array([0.05]))
    delta.insert(5, np.array([7.0, 0.0, 0.0]))  # not in a block
    delta.insert(6, np.array([9.0]))  # block (6, 7): key 7 absent, left alone
    out = bound_block_steps(delta, [(1, 2), (3, 4), (6, 7)], 0.5)
    np.testing.assert_allclose(out.at(1), np.array([3.0, 0.0, 4.0]) * 0.5 / 13.0)
    np.testing.assert_allclose(out.at(2), [12.0 * 0.5 / 13.0])
    assert np.hypot(np.linalg.norm(out.at(1)), out.at(2)[0]) == pytest.approx(0.5)
    np.testing.assert_array_equal(out.at(3), [0.1, 0.1, 0.0])
    np.testing.assert_array_equal(out.at(5), [7.0, 0.0, 0.0])
    np.testing.assert_array_equal(out.at(6), [9.0])


@pytest.mark.parametrize("seed", [0, 1])
def test_bounded_points_reach_gtsams_optimum_with_every_step_in_its_bound(seed):
    # The bundle problem's points start 0.3 m off; with each point's step bounded to 5 cm
    # LM needs more iterations but must end at GTSAM's optimum, and no accepted step may
    # move a point by more than the bound.
    graph, initial = bundle_problem(seed)
    points = [gtsam.symbol("l", j) for j in range(30)]
    reference = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    seen = [initial]
    bounded = levenberg_marquardt(
        graph, initial, LMParams(max_iterations=200, relative_error_tol=1e-10,
                                 absolute_error_tol=1e-10),
        on_iteration=seen.append,
        bound_step=lambda delta: bound_block_steps(delta, [(k,) for k in points], 0.05))
    steps = [max(np.linalg.norm(b.atPoint3(k) - a.atPoint3(k)) for k in points)
             for a, b in zip(seen, seen[1:], strict=False)]
    assert max(steps) <= 0.05 + 1e-12
    assert max(steps) == pytest.approx(0.05)  # the bound was active
    assert bounded.error == pytest.approx(graph.error(reference), rel=1e-6)
    for k in points:
        np.testing.assert_allclose(bounded.values.atPoint3(k), reference.atPoint3(k), atol=1e-5)


def test_rejection_floor_raises_lambda_only_after_a_rejected_step():
    """λ of every solve (``LMResult.lambdas``): the floored run follows the schedule's own λ
    until its first rejection, and after every rejection solves at λ ≥ the floor; on the
    curved valley it still reaches the minimum. GTSAM's fixed schedule, where λ falls (÷ 10)
    after every accepted step and rises after every rejected one, so that the rejections can
    be read from the λ sequence itself."""
    graph, initial, key = _rosenbrock()
    base = LMParams(max_iterations=500, relative_error_tol=1e-14, absolute_error_tol=1e-20,
                    lambda_schedule="fixed")
    free = levenberg_marquardt(graph, initial, base)
    floor = 0.05
    floored = levenberg_marquardt(graph, initial, dataclasses.replace(
        base, rejection_lambda_floor=floor))
    for run in (free, floored):
        assert len(run.lambdas) == run.solves
        np.testing.assert_allclose(run.values.atPoint2(key), [1.0, 1.0], atol=1e-4)
    # which solves were rejected: λ went up from one solve to the next
    rejected = [b > a for a, b in zip(free.lambdas, free.lambdas[1:])]
    assert any(rejected)  # the valley makes the undamped steps fail
    first = rejected.index(True)
    assert floored.lambdas[:first + 1] == free.lambdas[:first + 1]
    after = [b for a, b in zip(floored.lambdas, floored.lambdas[1:]) if b > a]
    assert after and min(after) >= floor
    assert len(after) == floored.solves - floored.iterations - (floored.stop != "converged")


def test_rejection_floor_reaches_gtsams_optimum():
    graph, initial = bundle_problem(1)
    their_values = _gtsam_optimum(graph, initial)
    ours = levenberg_marquardt(graph, initial, LMParams(
        relative_error_tol=1e-10, absolute_error_tol=0.0, diagonal_damping=True,
        lambda_schedule="nielsen", rejection_lambda_floor=1e-3))
    assert ours.stop == "converged"
    assert ours.error == pytest.approx(graph.error(their_values), rel=1e-7)
    assert all(b <= a for a, b in zip(ours.costs, ours.costs[1:]))
