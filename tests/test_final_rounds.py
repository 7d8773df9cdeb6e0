"""The end of :meth:`IsamRunner.finish`: Gauss–Newton pose steps and local gate rounds.

Each against an independent reference: the pose steps against the optimum Levenberg–Marquardt
reached from the unperturbed estimate (a scale perturbation is what LM's damping crawls along);
a local round's landmarks against the observations whose state the gate changed, read off the
tracks before and after, and its end against a tightly converged whole-graph LM.
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
import pytest

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamConfig, IsamRunner
from linebackend.levenberg_marquardt import LMParams, levenberg_marquardt
from linebackend.tracks import ObservationState


@pytest.fixture(scope="module")
def log():
    return simulate("warehouse", frames=120, seed=2, config=ObservationConfig(outlier_rate=0.1))


def _run(log, config: IsamConfig) -> tuple[GraphBuilder, IsamRunner]:
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder, config)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for frame in log.frames:
            runner.step(frame)
        runner.finish()
    return builder, runner


def _online(log) -> tuple[GraphBuilder, gtsam.Values]:
    """The online pass of the batch mode (``refine --mode batch``): frame steps, hand-over."""
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder, IsamConfig())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for frame in log.frames:
            runner.step(frame)
    return builder, runner.hand_over()


def _scaled(builder: GraphBuilder, values: gtsam.Values, scale: float) -> gtsam.Values:
    """``values`` with the whole map scaled by ``scale`` about the first camera's centre."""
    out = gtsam.Values(values)
    centre = np.asarray(values.atPose3(pose_key(builder.frames[0])).translation())
    for frame in builder.frames:
        pose = values.atPose3(pose_key(frame))
        t = centre + scale * (np.asarray(pose.translation()) - centre)
        out.update(pose_key(frame), gtsam.Pose3(pose.rotation(), t))
    for line_id in builder.landmarks():
        d, m = builder.line_from_values(line_id, values)
        # a point p of the line goes to c + s (p − c): m' = c × d + s (m − c × d)
        c_x_d = np.cross(centre, d)
        builder.update_line(out, line_id, d, c_x_d + scale * (m - c_x_d))
    return out


def _positions(builder: GraphBuilder, values: gtsam.Values) -> np.ndarray:
    return np.array([values.atPose3(pose_key(f)).translation() for f in builder.frames])


def test_pose_steps_undo_a_scale_error_lm_would_crawl_along(log):
    builder, runner = _run(log, IsamConfig(final_pose_steps=0, final_local_round_fraction=None))
    graph = runner._active_graph()
    error_of = builder.graph_error_function()
    optimum = runner.estimate
    cost = error_of(optimum)
    perturbed = _scaled(builder, optimum, 1.05)
    perturbed_cost = error_of(perturbed)
    assert perturbed_cost > cost + 10.0  # the perturbation is not within the tolerance

    stepper = IsamRunner(builder, IsamConfig(final_pose_steps=3))
    stepped = stepper._pose_steps(graph, perturbed, perturbed_cost)
    assert stepper.pose_steps_taken >= 1
    assert error_of(stepped) <= cost + stepper._absolute_tol()
    shift = np.abs(_positions(builder, perturbed) - _positions(builder, optimum)).max()
    left = np.abs(_positions(builder, stepped) - _positions(builder, optimum)).max()
    assert left < 0.05 * shift

    # the same budget of damped LM iterations leaves much more of the error
    lm = levenberg_marquardt(graph, perturbed, LMParams(max_iterations=stepper.pose_steps_taken,
                                                        diagonal_damping=True,
                                                        lambda_schedule="nielsen"),
                             frozen=builder.batch.frozen)
    assert np.abs(_positions(builder, lm.values) - _positions(builder, optimum)).max() > 2 * left


def test_pose_steps_are_not_taken_when_they_raise_the_cost(log):
    builder, runner = _run(log, IsamConfig(final_pose_steps=0, final_local_round_fraction=None))
    graph = runner._active_graph()
    optimum = runner.estimate
    stepper = IsamRunner(builder, IsamConfig(final_pose_steps=2))
    # told that the cost is already lower than any step can reach: nothing is taken
    assert stepper._pose_steps(graph, optimum, -1.0) is optimum
    assert stepper.pose_steps_taken == 0


def test_local_rounds_refine_exactly_the_landmarks_the_gate_changed(log, monkeypatch):
    seen: list[tuple[set[int], list[int]]] = []
    states: dict[int, tuple] = {}
    original_gate = IsamRunner._gate
    original_local = IsamRunner._converge_locally

    def snapshot(builder):
        return {j: tuple(t.states) for j, t in builder.tracks.items()
                if j in set(builder.landmarks())}

    def gate(self, records, readmit, threshold, near=None):
        if self._finishing and records is None:
            states.clear()
            states.update(snapshot(self.builder))
        return original_gate(self, records, readmit, threshold, near)

    def local(self, line_ids):
        after = snapshot(self.builder)
        changed = set()
        for j, before in states.items():
            now = after.get(j)
            was_active = [s is ObservationState.ACTIVE for s in before]
            is_active = [s is ObservationState.ACTIVE for s in now[: len(before)]] if now else []
            if now is not None and was_active != is_active:
                changed.add(j)
        seen.append((changed, list(line_ids)))
        return original_local(self, line_ids)

    monkeypatch.setattr(IsamRunner, "_gate", gate)
    monkeypatch.setattr(IsamRunner, "_converge_locally", local)
    builder, runner = _run(log, IsamConfig(final_local_round_fraction=1.0))
    assert runner.local_rounds >= 1 and len(seen) == runner.local_rounds
    for changed, line_ids in seen:
        assert set(line_ids) == changed and changed

    # and the end is the whole-graph optimum within the final tolerance
    graph = runner._active_graph()
    error_of = builder.graph_error_function()
    tight = levenberg_marquardt(graph, runner.estimate,
                                LMParams(max_iterations=50, absolute_error_tol=1e-4,
                                         relative_error_tol=1e-12, diagonal_damping=True,
                                         lambda_schedule="nielsen"),
                                frozen=builder.batch.frozen)
    assert error_of(runner.estimate) - tight.error <= runner._absolute_tol()


def test_no_local_round_when_off_or_when_the_gate_changed_much(log):
    _, off = _run(log, IsamConfig(final_local_round_fraction=None))
    assert off.local_rounds == 0
    _, strict = _run(log, IsamConfig(final_local_round_fraction=1e-9))
    assert strict.local_rounds == 0


def test_batch_pose_steps_after_a_short_lm_reach_the_optimum(log):
    from linebackend.batch import BatchConfig, run_batch

    builder, runner = _run(log, IsamConfig(final_pose_steps=0, final_local_round_fraction=None))
    optimum = runner.estimate
    perturbed = _scaled(builder, optimum, 1.05)
    short = BatchConfig(max_iterations=2, outlier_rounds=0, pose_steps=0)
    without = run_batch(builder, perturbed, short)
    with_steps = run_batch(builder, perturbed, BatchConfig(max_iterations=2, outlier_rounds=0,
                                                           pose_steps=3))
    assert without.pose_steps == 0 and with_steps.pose_steps >= 1
    assert with_steps.iterations == without.iterations + 1
    assert with_steps.iteration_costs[-1] == pytest.approx(
        builder.graph_error_function()(with_steps.estimate))
    off = np.abs(_positions(builder, without.estimate) - _positions(builder, optimum)).max()
    on = np.abs(_positions(builder, with_steps.estimate) - _positions(builder, optimum)).max()
    assert on < 0.5 * off
    assert with_steps.final_error < without.final_error


def test_batch_local_rounds_refine_exactly_the_landmarks_the_gate_changed(log, monkeypatch):
    import linebackend.batch as batch

    builder, start = _online(log)
    seen: list[tuple[set[int], list[int]]] = []
    states: dict[int, tuple] = {}
    original_gate, original_local = batch._gate, batch._refine_locally

    def snapshot():
        lines = set(builder.landmarks())
        return {j: tuple(t.states) for j, t in builder.tracks.items() if j in lines}

    def gate(b, estimate, config):
        states.clear()
        states.update(snapshot())
        return original_gate(b, estimate, config)

    def local(b, values, line_ids):
        after = snapshot()
        changed = {j for j, before in states.items() if j in after and
                   [s is ObservationState.ACTIVE for s in before]
                   != [s is ObservationState.ACTIVE for s in after[j][: len(before)]]}
        seen.append((changed, list(line_ids)))
        refined = original_local(b, values, line_ids)
        # the landmarks refined alone never raise the graph's cost
        error_of = b.graph_error_function()
        assert error_of(refined) <= error_of(values) + 1e-9
        return refined

    monkeypatch.setattr(batch, "_gate", gate)
    monkeypatch.setattr(batch, "_refine_locally", local)
    result = batch.run_batch(builder, start,
                             batch.BatchConfig(local_round_fraction=1.0, outlier_rounds=4),
                             after_first_round=lambda e: builder.initialise_remaining(e).values)
    assert result.local_rounds >= 1 and len(seen) == result.local_rounds
    for changed, line_ids in seen:
        assert set(line_ids) == changed and changed
    # the end is the whole-graph optimum within the tolerance
    graph = batch.active_graph(builder)
    tight = levenberg_marquardt(graph, result.estimate,
                                LMParams(max_iterations=50, absolute_error_tol=1e-4,
                                         relative_error_tol=1e-12, diagonal_damping=True,
                                         lambda_schedule="nielsen"),
                                frozen=builder.batch.frozen)
    assert result.final_error == pytest.approx(float(graph.error(result.estimate)))
    assert result.final_error - tight.error <= batch.BatchConfig().absolute_error_tol


def test_batch_no_local_round_when_off_or_when_the_gate_changed_much(log):
    from linebackend.batch import BatchConfig, run_batch

    for fraction in (None, 1e-9):
        builder, start = _online(log)
        result = run_batch(builder, start,
                           BatchConfig(local_round_fraction=fraction, outlier_rounds=4))
        assert result.local_rounds == 0


def _released_run(log, monkeypatch=None):
    """Run the frame steps, hold a weak reference to the online ISAM2, finish."""
    import weakref

    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for frame in log.frames:
            runner.step(frame)
        online = weakref.ref(runner.isam)
        size = runner.isam.size()
        runner.finish()
    return runner, online, size


def test_finish_frees_the_online_isam2_and_converges_to_the_same_bits(log, monkeypatch):
    """Without polishing steps the online ISAM2 is let go before the final LM (its tree under
    the LM's eliminations was the run's peak memory): it is garbage once finish() returns,
    and the converged estimate is bit for bit the one of a run that keeps it."""
    import gc

    released, online, size = _released_run(log)
    gc.collect()
    assert size > 0 and online() is None
    assert released.isam.size() == 0  # the ISAM2 left is an empty one
    monkeypatch.setattr(IsamRunner, "_release_isam", lambda self: None)
    kept, kept_online, _ = _released_run(log)
    assert kept_online() is kept.isam and kept.isam.size() == size
    a, b = released.estimate, kept.estimate
    assert sorted(a.keys()) == sorted(b.keys())
    for key in a.keys():
        kind = chr(gtsam.Symbol(key).chr())
        at = {"x": "atPose3", "u": "atRot3", "w": "atRot2"}[kind]
        assert getattr(a, at)(key).equals(getattr(b, at)(key), 0.0), gtsam.DefaultKeyFormatter(key)
    assert released.outliers_removed == kept.outliers_removed
    assert released.readmitted == kept.readmitted


def test_finish_keeps_an_isam2_where_it_polishes():
    """A log weighted with the tiny σ floor polishes by Gauss–Newton steps in fresh ISAM2s:
    finish() ends with the ISAM2 at the polished estimate, not an empty one."""
    exact = simulate("room", frames=12, seed=2,
                     config=ObservationConfig.noise_free(odometry_sigma=(1e-3,) * 6))
    runner, _, _ = _released_run(exact)
    assert runner._stiff and runner._polish_steps() > 0
    assert runner.isam.size() > 0


def test_hand_over_frees_the_online_isam2_and_ends_the_run(log, monkeypatch):
    """The batch uses no ISAM2: hand_over() lets go of the online one (garbage afterwards), the
    estimate it hands over is bit for bit that of a run that keeps it, and no step follows."""
    import gc
    import weakref

    def handed(release: bool):
        if not release:
            monkeypatch.setattr(IsamRunner, "_release_isam", lambda self: None)
        runner = IsamRunner(GraphBuilder(log.header), IsamConfig(update_every=2))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for frame in log.frames:
                runner.step(frame)
            online = weakref.ref(runner.isam)
            estimate = runner.hand_over()
        gc.collect()
        return runner, online, estimate

    runner, online, released = handed(True)
    assert online() is None and runner.isam.size() == 0
    with pytest.raises(RuntimeError, match="the run is over"):
        runner.step(log.frames[-1])
    _, kept_online, kept = handed(False)
    assert kept_online() is not None
    assert sorted(released.keys()) == sorted(kept.keys())
    for key in kept.keys():
        at = {"x": "atPose3", "u": "atRot3", "w": "atRot2"}[chr(gtsam.Symbol(key).chr())]
        assert getattr(released, at)(key).equals(getattr(kept, at)(key), 0.0)
