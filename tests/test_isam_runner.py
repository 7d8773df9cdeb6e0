"""The iSAM2 runner's shortcuts against the whole-graph computations they replace."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from linebackend.batch import BatchConfig
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.evaluation import evaluate_map
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamConfig, IsamRunner, _EstimateReader, isam2_params
from linebackend.levenberg_marquardt import bound_block_steps
from linebackend.pipeline import Mode, RefineConfig, refine_log


@pytest.fixture(scope="module")
def warehouse_log():
    # a scene the camera leaves and comes back to: parts of the Bayes tree stay untouched
    return simulate("warehouse", frames=120, seed=2,
                    config=ObservationConfig(outlier_rate=0.1))


def test_estimate_reader_equals_calculate_estimate(warehouse_log):
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames[:60]:
        runner.step(frame)
    full = runner.isam.calculateEstimate()
    reader = _EstimateReader(runner.isam)
    kinds = {"x": 0, "u": 0, "w": 0}
    for key in full.keys():
        kind = chr(gtsam.Symbol(key).chr())
        assert reader.exists(key)
        if kind == "x":
            np.testing.assert_array_equal(reader.atPose3(key).matrix(), full.atPose3(key).matrix())
        elif kind == "u":
            np.testing.assert_array_equal(reader.atRot3(key).matrix(), full.atRot3(key).matrix())
        elif kind == "w":
            assert reader.atRot2(key).theta() == full.atRot2(key).theta()
        kinds[kind] += 1
    assert kinds["x"] == 60 and kinds["u"] == kinds["w"] > 10
    assert not reader.exists(line_u_key(10**6))


def test_gate_of_moved_variables_finds_what_the_whole_gate_finds(warehouse_log):
    """Every online full gate: an active observation on variables that did not move has
    exactly the χ² it had at the previous full gate, and the observations over the threshold
    among those on moved variables are those over it among all active ones."""
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    checked = []
    previous: dict[int, float] = {}
    original = runner._gate_moved

    def compare():
        estimate = runner.estimate
        every = [c for c in builder.active_line_observations()
                 if estimate.exists(line_u_key(c[0]))]
        chi2 = dict(zip((c[2] for c in every),
                        builder.whitened_chi2([(j, o) for j, o, _ in every], estimate),
                        strict=True))
        frames, lines = runner._moved_since_full_gate()
        moved = {c[2] for c in builder.active_line_observations(
            lines | runner._lines_removed_from, frames)}
        unmoved = [i for i in chi2 if i not in moved and i in previous]
        for i in unmoved:
            assert chi2[i] == previous[i]
        threshold = runner.online_outlier_chi2
        assert ({i for i in moved if chi2.get(i, 0.0) > threshold}
                == {i for i, v in chi2.items() if v > threshold})
        checked.append((len(moved), len(chi2), len(unmoved)))
        original()
        previous.clear()
        estimate = runner.estimate
        kept = [c for c in builder.active_line_observations()
                if estimate.exists(line_u_key(c[0]))]
        previous.update(zip((c[2] for c in kept),
                            builder.whitened_chi2([(j, o) for j, o, _ in kept], estimate),
                            strict=True))

    runner._gate_moved = compare
    for frame in warehouse_log.frames:
        runner.step(frame)
    assert len(checked) == len(warehouse_log.frames) // runner.config.full_gate_every
    # (on this log nearly every variable moves within 10 frames, so the unmoved set is often
    # empty; the removals' equality above is the property the gate relies on)


def _moved_one_by_one(previous: gtsam.Values, current: gtsam.Values):
    """Reference: every variable of ``current`` compared with ``equals(·, 0)`` one at a time."""
    frames, lines = set(), set()
    for key in current.keys():
        symbol = gtsam.Symbol(key)
        kind, index = chr(symbol.chr()), int(symbol.index())
        at = {"x": "atPose3", "u": "atRot3", "w": "atRot2"}[kind]
        if not (previous.exists(key)
                and getattr(previous, at)(key).equals(getattr(current, at)(key), 0.0)):
            (frames if kind == "x" else lines).add(index)
    return frames, lines


def test_moved_variables_are_found_to_the_last_bit():
    """The array comparison of the poses finds what a comparison one at a time finds: a pose
    one ulp off in one coordinate, a new pose, a line's U or W changed; a pose gone from the
    estimate is not 'moved'; an empty previous estimate moves everything; a Pose3 under a key
    outside the key scheme is ignored (the comparison one pose at a time)."""
    rng = np.random.default_rng(3)
    previous, current = gtsam.Values(), gtsam.Values()
    for frame in range(40):
        pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
        previous.insert(pose_key(frame), pose)
        current.insert(pose_key(frame), pose)
    for line_id in range(5):
        U, W = gtsam.Rot3.Expmap(rng.normal(size=3)), gtsam.Rot2(rng.normal())  # noqa: N806
        for values in (previous, current):
            values.insert(line_u_key(line_id), U)
            values.insert(line_w_key(line_id), W)
    t = current.atPose3(pose_key(7)).translation().copy()
    t[1] = np.nextafter(t[1], np.inf)
    current.update(pose_key(7), gtsam.Pose3(current.atPose3(pose_key(7)).rotation(), t))
    R = current.atPose3(pose_key(30)).rotation().matrix().copy()  # noqa: N806
    R[2, 0] = np.nextafter(R[2, 0], -np.inf)
    current.update(pose_key(30), gtsam.Pose3(gtsam.Rot3(R), current.atPose3(pose_key(30))
                                            .translation()))
    current.insert(pose_key(55), gtsam.Pose3())
    current.erase(pose_key(12))
    current.update(line_u_key(2), current.atRot3(line_u_key(2)).compose(gtsam.Rot3.Rx(1e-12)))
    current.update(line_w_key(4), gtsam.Rot2(current.atRot2(line_w_key(4)).theta() + 1e-12))
    runner = IsamRunner(GraphBuilder(simulate("room", frames=3, seed=0).header))
    runner._gated_estimate, runner.estimate = previous, current
    assert runner._moved_since_full_gate() == ({7, 30, 55}, {2, 4})
    assert runner._moved_since_full_gate() == _moved_one_by_one(previous, current)
    runner._gated_estimate = gtsam.Values()
    assert runner._moved_since_full_gate() == _moved_one_by_one(gtsam.Values(), current)
    assert runner._moved_since_full_gate() == (set(range(40)) - {12} | {55}, set(range(5)))
    # a Pose3 under a key outside the scheme: the rows no longer align, one pose at a time
    other = gtsam.symbol("a", 0)
    previous.insert(other, gtsam.Pose3())
    current.insert(other, gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0])))
    runner._gated_estimate = previous
    assert runner._moved_since_full_gate() == ({7, 30, 55}, {2, 4})


def test_moved_variables_of_a_run_match_the_comparison_one_at_a_time(warehouse_log):
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    original, seen = runner._gate_moved, []

    def compare():
        found = runner._moved_since_full_gate()
        assert found == _moved_one_by_one(runner._gated_estimate, runner.estimate)
        seen.append(len(found[0]))
        original()

    runner._gate_moved = compare
    for frame in warehouse_log.frames[:60]:
        runner.step(frame)
    assert len(seen) == 6 and max(seen) > 0


def test_no_step_after_finish(warehouse_log):
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames[:20]:
        runner.step(frame)
    runner.finish()
    with pytest.raises(RuntimeError, match="after finish"):
        runner.step(warehouse_log.frames[20])


def test_squared_errors_match_an_independent_projection(warehouse_log):
    """The gate's endpoint distances (vectorised over distinct poses and lines) against the
    plain formula of the triangulation module, observation by observation."""
    from linebackend.factors.keys import line_w_key, pose_key
    from linebackend.geometry import plucker_from_orthonormal
    from linebackend.triangulation import reprojection_errors_px

    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames[:50]:
        runner.step(frame)
    estimate = runner.estimate
    pairs = [(j, o) for j, o, _ in builder.active_line_observations()]
    rng = np.random.default_rng(0)
    pairs = [pairs[i] for i in rng.permutation(len(pairs))[:300]]  # any order
    ours = builder.squared_errors_px(pairs, estimate)
    for (j, o), value in zip(pairs, ours, strict=True):
        track = builder.tracks[j]
        pose = estimate.atPose3(pose_key(track.frames[o])).matrix()
        W = estimate.atRot2(line_w_key(j))  # noqa: N806
        d, m = plucker_from_orthonormal(estimate.atRot3(line_u_key(j)).matrix(),
                                        np.array([W.c(), W.s()]))
        m = m + np.cross(builder.anchor_of(j), d)  # the values hold the moment about it
        e = reprojection_errors_px(builder.K, pose[None, :3, :3], pose[None, :3, 3],
                                   track.segments_px[o][None], d, m)
        assert value == pytest.approx(float(np.sum(e**2)), rel=1e-9, abs=1e-12)


def test_track_excluded_sets_follow_the_states(warehouse_log):
    """Each track's ``excluded`` set (what the gates' readmission reads) equals the
    observations in an excluded state, through removals, readmissions and demotions."""
    from linebackend.tracks import EXCLUDED_STATES

    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames:
        runner.step(frame)
    runner.finish()
    assert runner.outliers_removed > 0
    some = 0
    for track in builder.tracks.values():
        expected = {k for k, s in enumerate(track.states) if s in EXCLUDED_STATES}
        assert track.excluded == expected
        some += len(expected)
    assert some > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_trust_region_per_landmark_changes_the_path_not_the_optimum(seed, monkeypatch):
    # The final LM with each line's step bounded and without: on a room log both end at the
    # same optimum (same landmarks, cost and poses); the bound only shortens the steps on the
    # way (IsamConfig.final_max_line_step; 0.02 rad here, so that it surely acts). No stall
    # stop: the short steps lower the cost slowly, and the optima are compared.
    import linebackend.isam as isam_module
    from linebackend.isam import IsamConfig

    shortened = []

    def counting(delta, blocks, limit):
        shortened.append(sum(
            float(np.sqrt(sum(float(delta.at(k) @ delta.at(k)) for k in keys))) > limit
            for keys in blocks if all(delta.exists(k) for k in keys)))
        return bound_block_steps(delta, blocks, limit)

    monkeypatch.setattr(isam_module, "bound_block_steps", counting)
    log = simulate("room", frames=40, seed=seed, config=ObservationConfig(outlier_rate=0.05))
    runs = []
    for bound in (0.02, None):
        builder = GraphBuilder(log.header)
        runner = IsamRunner(builder, IsamConfig(
            final_max_line_step=bound, final_relative_tol=1e-9, final_absolute_tol=1e-6,
            final_relinearizations=200, final_stall_relative_tol=None))  # converged tightly
        for frame in log.frames:
            runner.step(frame)
        runner.finish()
        graph = runner._active_graph()
        runs.append((builder, runner.estimate, float(graph.error(runner.estimate))))
    assert sum(shortened) > 0  # the bound acted
    (b_bounded, bounded, cost_bounded), (b_free, free, cost_free) = runs
    assert sorted(b_bounded.landmarks()) == sorted(b_free.landmarks())
    assert cost_bounded == pytest.approx(cost_free, rel=1e-6)
    for frame in b_free.frames:
        key = pose_key(frame)
        assert np.linalg.norm(bounded.atPose3(key).translation()
                              - free.atPose3(key).translation()) < 1e-4


@pytest.mark.parametrize("kernel", ["none", "huber", "cauchy"])
@pytest.mark.parametrize("anchor_lines", [True, False])
@pytest.mark.parametrize("noise_free", [False, True])
def test_numpy_graph_error_equals_gtsams(kernel, anchor_lines, noise_free):
    # The final LM's error (line factors in one numpy pass, the rest by GTSAM) against
    # GTSAM's graph.error over every active factor, at an unconverged estimate with wrong
    # associations (residuals in both branches of the kernels); σ = 0 logs use the σ floor.
    from linebackend.graph import GraphConfig, RobustKernel
    from linebackend.isam import IsamConfig

    config = (ObservationConfig.noise_free(odometry_sigma=ObservationConfig().odometry_sigma)
              if noise_free else ObservationConfig(outlier_rate=0.1))
    log = simulate("room", frames=25, seed=3, config=config)
    builder = GraphBuilder(log.header, GraphConfig(robust_kernel=RobustKernel(kernel),
                                                   anchor_lines=anchor_lines))
    runner = IsamRunner(builder, IsamConfig())
    for frame in log.frames:
        runner.step(frame)
    values = gtsam.Values(runner.estimate)
    rng = np.random.default_rng(0)
    for line_id in builder.landmarks()[::2]:  # move some lines: larger residuals
        key = line_u_key(line_id)
        values.update(key, values.atRot3(key).retract(rng.normal(0, 0.05, 3)))
    graph = runner._active_graph()
    with builder.batch.frozen(values):
        reference = float(graph.error(values))
    assert reference > 0
    assert runner._graph_error_function()(values) == pytest.approx(reference, rel=1e-12)


def test_removal_params_order_only_new_factors_last_and_remove_the_same_factors():
    # removal_update_params constrains exactly the new factors' keys (not the removed
    # factors' poses, which iSAM2 would force last together: on the 4000-frame warehouse log
    # one such removal allocated > 20 GB). On a chain of 300 poses and a point ranged from
    # one pose in ten, removing the 30 range factors with it or with GTSAM's default gives
    # the same factors, tree size within 10 % and the same estimate.
    from linebackend.isam import removal_update_params

    def build():
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = 1
        isam = gtsam.ISAM2(params)
        odometry = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
        ranged = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
        point_key, point = gtsam.symbol("s", 0), gtsam.Point3(150.0, 5.0, 0.0)
        slots = []
        for i in range(300):
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            key = gtsam.symbol("x", i)
            pose = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(float(i), 0.0, 0.0))
            values.insert(key, pose)
            if i == 0:
                graph.add(gtsam.PriorFactorPose3(key, pose, odometry))
                graph.add(gtsam.PriorFactorPoint3(point_key, point,
                                                  gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
                values.insert(point_key, point)
            else:
                graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", i - 1), key, gtsam.Pose3(
                    gtsam.Rot3(), gtsam.Point3(1.0, 0.0, 0.0)), odometry))
            spread = i % 10 == 0
            if spread:
                graph.add(gtsam.RangeFactor3D(key, point_key,
                                              float(np.linalg.norm(point - pose.translation())),
                                              ranged))
            indices = list(isam.update(graph, values).getNewFactorsIndices())
            if spread:
                slots.append(indices[-1])
        return isam, slots

    isam, slots = build()
    before = isam.treeNnz()
    isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), slots)  # GTSAM's default
    default_nnz = isam.treeNnz()
    ours, slots = build()
    ours.update(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                removal_update_params(gtsam.NonlinearFactorGraph(), slots))
    assert ours.treeNnz() <= 1.1 * default_nnz and before > 0
    assert ours.getFactorsUnsafe().nrFactors() == isam.getFactorsUnsafe().nrFactors()
    a, b = isam.calculateEstimate(), ours.calculateEstimate()
    for i in range(300):
        key = gtsam.symbol("x", i)
        assert a.atPose3(key).equals(b.atPose3(key), 1e-6)

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", 7), gtsam.symbol("x", 8), gtsam.Pose3(),
                                       gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    params = removal_update_params(graph, [3, 5])
    assert list(params.removeFactorIndices) == [3, 5]
    groups = params.constrainedKeys
    assert groups.size() == 2
    assert groups.at(gtsam.symbol("x", 7)) == 1 and groups.at(gtsam.symbol("x", 8)) == 1
    assert removal_update_params(gtsam.NonlinearFactorGraph(), [1]).constrainedKeys.empty()


def test_frame_params_leave_old_poses_to_colamd_and_give_the_same_estimate():
    # A frame update that admits a landmark with its history (factors on every second pose of
    # frames 150-300 of a 300-pose chain, which another landmark has seen too): GTSAM's default
    # orders all those poses last, and eliminating the other landmark before them joins them
    # into one dense root clique, which the next frame re-eliminates again;
    # frame_update_params orders only the new landmark and the recent poses last. The same
    # linear system, so the same estimate; a far smaller tree, and the next frame
    # re-eliminates a fraction of the variables.
    from linebackend.isam import frame_update_params

    odometry = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    ranged = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    step = gtsam.Pose3(gtsam.Rot3.Rz(0.01), gtsam.Point3(1.0, 0.0, 0.0))  # an arc

    poses = [gtsam.Pose3()]
    for _ in range(301):
        poses.append(poses[-1].compose(step))

    def pose(i):
        return poses[i]

    def frame(isam, i, extra=None, params_of=None):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        key = gtsam.symbol("x", i)
        values.insert(key, pose(i))
        if i == 0:
            graph.add(gtsam.PriorFactorPose3(key, pose(0), odometry))
        else:
            graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", i - 1), key, step, odometry))
        if extra is not None:
            extra(graph, values)
        if params_of is None:
            return isam.update(graph, values)
        return isam.update(graph, values, params_of(graph))

    point_key, point = gtsam.symbol("s", 0), gtsam.Point3(150.0, 20.0, 3.0)
    seen_key, seen = gtsam.symbol("m", 0), gtsam.Point3(180.0, -10.0, -2.0)

    def ranges(graph, frames, key, position):
        for i in frames:
            graph.add(gtsam.RangeFactor3D(gtsam.symbol("x", i), key,
                                          float(np.linalg.norm(position - pose(i).translation())),
                                          ranged))

    def seen_from(i):
        def add(graph, values):
            if i == 150:
                values.insert(seen_key, seen)
                graph.add(gtsam.PriorFactorPoint3(seen_key, seen,
                                                  gtsam.noiseModel.Isotropic.Sigma(3, 10.0)))
            ranges(graph, [i], seen_key, seen)
        return add

    def landmark(graph, values):
        values.insert(point_key, point)
        ranges(graph, range(150, 301, 2), point_key, point)

    def run(params_of):
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = 1
        isam = gtsam.ISAM2(params)
        for i in range(300):
            frame(isam, i, seen_from(i) if 150 <= i < 295 else None)
        frame(isam, 300, landmark, params_of)
        nnz = isam.treeNnz()
        nxt = frame(isam, 301, None, params_of)
        return isam, nnz, nxt.getVariablesReeliminated()

    recent = {gtsam.symbol("x", 299), gtsam.symbol("x", 300)}
    default, default_nnz, default_next = run(None)
    ours, ours_nnz, ours_next = run(lambda graph: frame_update_params(graph, [], recent))
    assert ours_nnz < 0.5 * default_nnz
    assert ours_next < 0.5 * default_next
    a, b = default.calculateEstimate(), ours.calculateEstimate()
    for i in range(302):
        key = gtsam.symbol("x", i)
        assert a.atPose3(key).equals(b.atPose3(key), 1e-6)
    for key in (point_key, seen_key):
        np.testing.assert_allclose(a.atPoint3(key), b.atPoint3(key), atol=1e-6)

    # the constrained keys: everything but the old poses; none on a usual frame (default)
    graph = gtsam.NonlinearFactorGraph()
    landmark(graph, gtsam.Values())
    params = frame_update_params(graph, [4, 9], recent)
    assert list(params.removeFactorIndices) == [4, 9]
    groups = params.constrainedKeys
    assert groups.size() == 2
    assert groups.at(point_key) == 1 and groups.at(gtsam.symbol("x", 300)) == 1
    usual = gtsam.NonlinearFactorGraph()
    usual.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", 299), gtsam.symbol("x", 300), step,
                                       odometry))
    usual.add(gtsam.RangeFactor3D(gtsam.symbol("x", 300), point_key, 1.0, ranged))
    assert frame_update_params(usual, [1], recent) is None


def test_online_readmission_needs_the_observation_to_fit_at_the_linearisation_point(
        warehouse_log):
    """A readmitted factor enters iSAM2 linearised at θ (iSAM2's linearisation point): online
    an excluded observation comes back only if it fits the estimate (χ² below the threshold)
    *and* passes the online gate at θ. Checked against the χ² computed separately at both,
    once with the real θ and once with a θ in which one landmark is turned by 0.3 rad."""
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames[:70]:
        runner.step(frame)
    runner._readmit_queued()  # an empty queue: what follows is this test's readmissions
    builder._readmit.clear()
    estimate = runner.estimate
    theta = runner._linearization_point
    excluded = [(j, o) for j, o in builder.excluded_observations()
                if estimate.exists(line_u_key(j))]
    # a lenient readmission threshold (the online gate's): more candidates than the default
    threshold = runner.online_outlier_chi2
    fits = {p for p, c in zip(excluded, builder.whitened_chi2(excluded, estimate))
            if c < threshold}
    assert len(fits) >= 3, "the log should have excluded observations that fit the estimate"

    def expected(at_theta: gtsam.Values) -> set[tuple[int, int]]:
        pairs = sorted(fits)
        chi2 = builder.whitened_chi2(pairs, at_theta)
        return {p for p, c in zip(pairs, chi2) if c <= runner.online_outlier_chi2}

    def queued(at_theta: gtsam.Values) -> tuple[set[tuple[int, int]], int]:
        runner._linearization_point = at_theta
        deferred = runner.readmissions_deferred
        runner._readmit_fitting(threshold)
        got = set(builder._readmit)
        builder._readmit.clear()
        return got, runner.readmissions_deferred - deferred

    got, deferred = queued(theta)
    assert got == expected(theta) and deferred == len(fits) - len(got)
    # one landmark's θ turned far off: its fitting observations wait, the others come back
    victim = max({j for j, _ in fits}, key=lambda j: sum(1 for p in fits if p[0] == j))
    turned = gtsam.Values(theta)
    key = line_u_key(victim)
    turned.update(key, theta.atRot3(key).compose(gtsam.Rot3.Rx(0.3)))
    got, deferred = queued(turned)
    want = expected(turned)
    assert got == want
    assert not any(j == victim for j, _ in got)
    assert deferred == len(fits) - len(want) > 0
    # in finish() (outside iSAM2) only the estimate counts
    runner._finishing = True
    try:
        got, deferred = queued(turned)
    finally:
        runner._finishing = False
        runner._linearization_point = theta
    assert got == fits and deferred == 0


def test_an_observation_removed_again_after_an_online_readmission_waits_for_finish(
        warehouse_log):
    """Named case, the cycle measured on a 4000-frame log (an observation readmitted at every
    full gate and removed by the next frame's gate, 150 times): once the online gate removes
    an observation it had readmitted online, it is not readmitted online again; ``finish()``
    (at the converged estimate) still readmits it."""
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder)
    for frame in warehouse_log.frames[:70]:
        runner.step(frame)
    runner._readmit_queued()
    builder._readmit.clear()
    threshold = 1e12  # every excluded observation fits: those that pass at θ come back
    runner._readmit_fitting(threshold)
    readmitted = list(builder._readmit)
    assert readmitted, "precondition: an excluded observation that fits"
    pair = readmitted[0]
    runner._readmit_queued()
    records = [i for i, r in enumerate(builder.records)
               if r.active and (r.line_id, r.observation) == pair]
    assert len(records) == 1
    runner._gate(records, readmit=False, threshold=-1.0)  # the online gate removes it again
    assert not builder.records[records[0]].active
    deferred = runner.readmissions_deferred
    runner._readmit_fitting(threshold)
    assert pair not in builder._readmit
    assert runner.readmissions_deferred > deferred
    builder._readmit.clear()
    runner._finishing = True
    try:
        runner._readmit_fitting(threshold)
    finally:
        runner._finishing = False
    assert pair in builder._readmit
    builder._readmit.clear()


# -- staged updates (IsamConfig.update_every > 1, the batch mode's online pass) -------------------


def test_staged_frames_are_built_at_the_staged_values_and_all_reach_isam2(warehouse_log):
    """k = 3: every frame after the first is built at a view holding the previous frame's pose
    (staged or in iSAM2) with the value the builder guessed for it; one update per 3 frames
    (the last one at the end of the pass); afterwards every active factor sits in its iSAM2
    slot and every pose and landmark is in iSAM2 at the staged value iSAM2 started from."""
    frames = warehouse_log.frames[:40]
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder, IsamConfig(update_every=3))
    guesses: dict[int, np.ndarray] = {}
    created: list[int] = []
    original = builder.add_frame

    def add_frame(frame, estimate=None):
        f = int(frame.frame)
        if guesses:
            previous = max(guesses)
            assert estimate.exists(pose_key(previous))
            if len(guesses) % 3:  # the previous frame is staged: its guess, not yet in iSAM2
                assert not runner.isam.getLinearizationPoint().exists(pose_key(previous))
                np.testing.assert_array_equal(estimate.atPose3(pose_key(previous)).matrix(),
                                              guesses[previous])
        for line_id in created:  # the landmarks triangulated in earlier (staged) frames
            assert estimate.exists(line_u_key(line_id))
        increment = original(frame, estimate)
        guesses[f] = increment.values.atPose3(pose_key(f)).matrix()
        created.extend(increment.new_landmarks)
        return increment

    builder.add_frame = add_frame
    for frame in frames:
        runner.step(frame)
    assert created  # the test saw staged landmarks
    updated = [u.frame for u in runner.updates if u.update_seconds > 0]
    assert updated == [int(f.frame) for f in frames[2::3]]
    runner._flush_stage()  # as hand_over and finish do: the last frame (40 = 13 × 3 + 1)
    assert len(runner.updates) == len(frames)
    assert runner.updates[-1].update_seconds > 0 and runner.updates[-1].frame == frames[-1].frame
    theta = runner.isam.getLinearizationPoint()
    factors = runner.isam.getFactorsUnsafe()
    slots = [builder.records[i].graph_index for i in builder.active_records()]
    assert min(slots) >= 0 and len(set(slots)) == len(slots)
    for index in builder.active_records():
        record = builder.records[index]
        assert list(factors.at(record.graph_index).keys()) == list(record.factor.keys())
    for frame in frames:
        assert theta.exists(pose_key(int(frame.frame)))
    for line_id in builder.landmarks():
        assert theta.exists(line_u_key(line_id))


def test_staged_full_gates_run_when_a_multiple_of_full_gate_every_is_reached(warehouse_log):
    builder = GraphBuilder(warehouse_log.header)
    runner = IsamRunner(builder, IsamConfig(update_every=3, full_gate_every=10))
    full_at = []
    original = runner._gate_moved

    def gate_moved():
        full_at.append(runner._frames_done)
        original()

    runner._gate_moved = gate_moved
    for frame in warehouse_log.frames[:45]:
        runner.step(frame)
    assert full_at == [12, 21, 30, 42]  # the first update at or after 10, 20, 30, 40 frames


def test_update_every_counts_relinearize_skip_in_frames():
    assert isam2_params(IsamConfig(relinearize_skip=10, update_every=5)).relinearizeSkip == 2
    assert isam2_params(IsamConfig(relinearize_skip=10, update_every=20)).relinearizeSkip == 1
    assert isam2_params(IsamConfig(relinearize_skip=10)).relinearizeSkip == 10
    with pytest.raises(ValueError, match="update_every"):
        IsamRunner(GraphBuilder(simulate("room", frames=3, seed=0).header),
                   IsamConfig(update_every=0))


@pytest.mark.slow
def test_batch_mode_from_staged_updates_is_as_accurate_as_from_frame_updates():
    """The batch's online pass with 5 frames per update against one per frame, both against
    the ground truth: the same lines determined, the trajectory and the lines as accurate."""
    log = simulate("warehouse", frames=148, seed=3, config=ObservationConfig(outlier_rate=0.05))
    reports = {}
    for k in (1, 5):
        config = RefineConfig(mode=Mode.BATCH,
                              batch=dataclasses.replace(BatchConfig(), online_update_every=k))
        result = refine_log(log.header, log.frames, config=config)
        reports[k] = evaluate_map(result.line_map, log.groundtruth,
                                  log=(log.header, log.frames))
        assert sum(1 for u in result.update_seconds if u > 0) == -(-148 // k)  # 148 = 29 × 5 + 3
    one, five = reports[1], reports[5]
    assert five.estimable_coverage >= one.estimable_coverage - 0.02
    assert five.ate_rmse_m <= 1.2 * one.ate_rmse_m + 0.005
    assert five.line_angle_deg_median_estimable <= 1.2 * one.line_angle_deg_median_estimable + 0.05
