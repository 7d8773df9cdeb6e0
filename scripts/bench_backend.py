"""Benchmark of the backend: the whole run and per-frame iSAM2 update latency of the line pipeline
against the same graph topology built from GTSAM's C++ GenericProjectionFactorCal3_S2 (points).

Whole run: the line run's frame steps plus its final convergence (``IsamRunner.finish``) against
the point mirror's updates plus its final ``calculateEstimate``, with the line run's stages
(``IsamRunner.stage_seconds``: updates, triangulation attempts, retry checks, gates, finish);
then, separately, the whole ``refine`` (map included) in iSAM2 and batch mode on the same log.
(For whole processes on logs on disk, point pipeline included: ``scripts/bench_scale.py``.)

Usage: python scripts/bench_backend.py [--scene room] [--frames 150] [--seed 0] [--floor] [--json]

The point graph mirrors the line run update by update: the same odometry/prior factors, one
point factor per line factor (same frame, same landmark id, same update), a landmark inserted in
the same update as its line, the same removals (outlier gate) in the same updates, the same
ISAM2 parameters, fed right after each line step (outside its timing) so that every pipeline's
update follows the others' work. Measured per step: the time of ``ISAM2.update`` and, for the
line pipeline, of the whole step (graph building, triangulation, outlier gate). Full
relinearisations are iSAM2's batch steps, read from ``ISAM2Result.batchReorderTriggered``:
when the part of the Bayes tree an update re-eliminates holds ≥ 65 % of the variables, GTSAM
re-orders and linearises every factor (``ISAM2::recalculateBatch``); the line run also counts
its factors' linearisations per update.

``--floor`` adds three more mirrors made only of C++ ``gtsam.LinearContainerFactor`` s (fixed
Jacobians, no Python inside the update), each holding the Jacobian of the real factor at its
insertion: points (a Point3 landmark: 6 + 3 columns), lines as in the product (Rot3 + Rot2
variables: 6 + 3 + 1) and lines as one 4-DoF variable (6 + 4). They separate what the graph's
structure costs iSAM2 from what the Python factor costs.
"""

from __future__ import annotations

import argparse
import json
import time

import gtsam
import numpy as np

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import copy_value, line_u_key, line_w_key, pose_key
from linebackend.factors.line_reprojection import LineReprojectionBatch
from linebackend.graph import FactorKind, GraphBuilder
from linebackend.isam import IsamConfig, IsamRunner, isam2_params
from linebackend.pipeline import Mode, refine_log


def _stats(seconds):
    a = np.asarray(seconds)
    return {"median_ms": float(np.median(a) * 1e3), "p95_ms": float(np.percentile(a, 95) * 1e3),
            "mean_ms": float(np.mean(a) * 1e3)}


class _Mirror:
    """An ISAM2 fed update by update with factors standing for the line run's records."""

    def __init__(self, config: IsamConfig) -> None:
        self.isam = gtsam.ISAM2(isam2_params(config))
        self.slot: dict[int, int] = {}  # line-run record index -> slot in this ISAM2
        self.seconds: list[float] = []
        self.reorders = self.relinearized = 0
        self.reeliminated: list[int] = []
        self.recalculated: list[int] = []

    def update(self, records, factors, values, removed) -> None:
        """``factors[i]`` stands for line-run record ``records[i]``."""
        graph = gtsam.NonlinearFactorGraph()
        for factor in factors:
            graph.add(factor)
        removals = [self.slot[r] for r in removed if r in self.slot]
        t0 = time.perf_counter()
        result = self.isam.update(graph, values, removals)
        self.seconds.append(time.perf_counter() - t0)
        for index, slot in zip(records, result.getNewFactorsIndices(), strict=True):
            self.slot[index] = int(slot)
        self.relinearized += result.getVariablesRelinearized()
        self.reeliminated.append(result.getVariablesReeliminated())
        self.recalculated.append(result.getFactorsRecalculated())
        self.reorders += bool(result.getBatchReorderTriggered())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scene", default="room")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--floor", action="store_true",
                        help="also run the C++-only LinearContainerFactor mirrors (see above)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    log = simulate(args.scene, frames=args.frames, seed=args.seed,
                   config=ObservationConfig(outlier_rate=0.05))
    visible = float(np.mean([np.count_nonzero(f.track_ids >= 0) for f in log.frames]))

    # -- line pipeline, recording every ISAM2 update: its new records and the records it removes
    config = IsamConfig()
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder, config)
    updates = []  # (new record indices, removed record indices, new values, estimate before)
    slot_to_record: dict[int, int] = {}
    original_update = runner._update

    line_reeliminated = []
    line_recalculated = []

    def recording(graph, values, records, removals, new_landmarks, **options):
        removed = [slot_to_record[s] for s in removals if s in slot_to_record]
        before = gtsam.Values(runner.estimate) if args.floor else None
        result = original_update(graph, values, records, removals, new_landmarks, **options)
        if result is not None:
            line_reeliminated.append(result.getVariablesReeliminated())
            line_recalculated.append(result.getFactorsRecalculated())
        for index in records:
            slot_to_record[builder.records[index].graph_index] = index
        updates.append((list(records), removed, gtsam.Values(values), before))
        return result

    # -- the mirrors, fed update by update right after the line run's step (outside its timing),
    # so that every update of every pipeline follows the other pipelines' work (the CPU caches
    # are as cold for the points as for the lines; measured: back to back, the point updates
    # run 10-15 % faster than interleaved)
    rng = np.random.default_rng(1)
    gt = log.groundtruth
    calibration = log.header.camera.calibration()
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(2.45),
                                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    unit = gtsam.noiseModel.Unit.Create(2)
    kinds = ["point"] + (["floor_point", "floor_line_rot3_rot2", "floor_line_4dof"]
                         if args.floor else [])
    mirrors = {kind: _Mirror(config) for kind in kinds}
    inserted: dict[int, np.ndarray] = {}
    # The floor's Jacobians come from copies of the line factors in a batch of their own, so
    # that evaluating them does not touch the line run's cache.
    floor_batch = LineReprojectionBatch()

    def mirror(records, removed, new_values, before):
        factors = {kind: [] for kind in kinds}
        values = {kind: gtsam.Values() for kind in kinds}
        at_insertion = None
        if args.floor:
            at_insertion = gtsam.Values(before)
            at_insertion.insert(new_values)
        for key in new_values.keys():
            if gtsam.Symbol(key).chr() == ord("x"):
                for kind in kinds:
                    values[kind].insert(key, new_values.atPose3(key))
        for index in records:
            record = builder.records[index]
            if record.kind is FactorKind.LINE:
                j = record.line_id
                x = pose_key(record.frame)
                point_key = gtsam.symbol("l", j)
                p, q = gt.lines.get(j, (np.zeros(3), np.ones(3)))
                mid = 0.5 * (np.asarray(p) + np.asarray(q))
                cam = gtsam.PinholeCameraCal3_S2(gt.poses[record.frame], calibration)
                try:
                    uv = cam.project(mid) + rng.normal(size=2)
                except RuntimeError:
                    uv = np.array([0.0, 0.0])
                point_factor = gtsam.GenericProjectionFactorCal3_S2(
                    uv, noise, x, point_key, calibration)
                factors["point"].append(point_factor)
                new_point = j not in inserted
                if new_point:
                    inserted[j] = mid + rng.normal(scale=0.05, size=3)
                    for kind in kinds:
                        if kind != "floor_line_rot3_rot2":
                            values[kind].insert(point_key, inserted[j] if kind != "floor_line_4dof"
                                                else np.zeros(4))
                if args.floor:
                    at = gtsam.Values()
                    at.insert(x, at_insertion.atPose3(x))
                    at.insert(point_key, inserted[j])
                    factors["floor_point"].append(gtsam.LinearContainerFactor(
                        point_factor.linearize(at), at))
                    segment = builder.tracks[j].segments_px[record.observation]
                    u_key, w_key = line_u_key(j), line_w_key(j)
                    copy = floor_batch.factor(x, u_key, w_key, calibration, segment[:2],
                                              segment[2:], builder.line_noise,
                                              builder.anchors.get(j))
                    jacobian = copy.linearize(at_insertion)
                    lin = gtsam.Values()
                    for key in (x, u_key, w_key):
                        copy_value(lin, key, at_insertion)
                    factors["floor_line_rot3_rot2"].append(
                        gtsam.LinearContainerFactor(jacobian, lin))
                    if new_point:
                        for key in (u_key, w_key):
                            copy_value(values["floor_line_rot3_rot2"], key, at_insertion)
                    a, b = jacobian.getA(), jacobian.getb()
                    merged = gtsam.JacobianFactor(x, a[:, :6], point_key, a[:, 6:10], b, unit)
                    lin4 = gtsam.Values()
                    lin4.insert(x, at_insertion.atPose3(x))
                    lin4.insert(point_key, np.zeros(4))
                    factors["floor_line_4dof"].append(gtsam.LinearContainerFactor(merged, lin4))
            elif record.kind is not FactorKind.LINE_PRIOR:
                for kind in kinds:
                    factors[kind].append(record.factor)
            else:
                raise SystemExit("bench_backend: line priors are not mirrored; run without them")
        for kind in kinds:
            mirrors[kind].update(records, factors[kind], values[kind], removed)

    runner._update = recording
    line_total = 0.0
    mirrored = 0
    for frame in log.frames:
        t0 = time.perf_counter()
        runner.step(frame)
        line_total += time.perf_counter() - t0
        for update in updates[mirrored:]:
            mirror(*update)
        mirrored = len(updates)
    # -- the end of the run: the line run's final convergence, the mirror's final estimate
    steps_stages = runner.stage_seconds()  # before finish(): its triangulation attempts apart
    t_finish = time.perf_counter()
    runner.finish()
    line_finish = time.perf_counter() - t_finish
    t_estimate = time.perf_counter()
    mirrors["point"].isam.calculateEstimate()
    point_estimate = time.perf_counter() - t_estimate
    stages = steps_stages
    line_update = [u.update_seconds for u in runner.updates]
    line_step = [u.step_seconds for u in runner.updates]
    line_full = sum(u.full_relinearisation for u in runner.updates)
    batch_steps = [u.line_linearisations for u in runner.updates if u.full_relinearisation]
    incremental = [u.line_linearisations for u in runner.updates if not u.full_relinearisation]
    point = mirrors["point"]
    point_update = point.seconds

    # -- the whole refine (what a user waits for: steps, final convergence, the map), iSAM2
    # and batch mode, from the same in-memory log
    t1 = time.perf_counter()
    whole = refine_log(log.header, log.frames, mode=Mode.ISAM2)
    whole_isam2 = time.perf_counter() - t1
    t2 = time.perf_counter()
    batch = refine_log(log.header, log.frames, mode=Mode.BATCH)
    batch_total = time.perf_counter() - t2
    point_whole = float(np.sum(point_update)) + point_estimate
    line_whole = stages["steps_s"] + line_finish

    report = {
        "scene": args.scene, "frames": args.frames, "visible_lines_per_frame": visible,
        # whole run of the mirrored pipelines: line steps + finish() vs point updates + estimate
        "line_run_s (steps + finish)": line_whole,
        "point_run_s (updates + calculateEstimate)": point_whole,
        "run_ratio_line_over_point": line_whole / point_whole,
        "line_stages_s": {**{k: round(v, 3) for k, v in stages.items()},
                          "finish_s": round(line_finish, 3),
                          "other_step_s": round(stages["steps_s"] - stages["updates_s"]
                                                - stages["triangulation_s"]
                                                - stages["retry_checks_s"]
                                                - stages["gates_s"], 3)},
        "refine_isam2_whole_s (incl. map)": whole_isam2,
        "refine_isam2_map_s": whole.line_map.stats["stage_seconds"].get("map_s"),
        "line_isam2_update": _stats(line_update),
        "line_isam2_step": _stats(line_step),
        "point_isam2_update": _stats(point_update),
        "update_median_ratio_line_over_point": float(
            np.median(line_update) / np.median(point_update)
        ),
        "line_fps_steps": args.frames / line_total,
        # iSAM2's batch steps (ISAM2Result.batchReorderTriggered): every factor linearised again
        "line_full_relinearisations": int(line_full),
        "point_full_relinearisations": int(point.reorders),
        "line_factor_linearisations_per_update_median (incremental, batch steps)": [
            float(np.median(incremental)) if incremental else None,
            float(np.median(batch_steps)) if batch_steps else None],
        "line_update_median_ms (incremental, batch steps)": [
            float(np.median([u.update_seconds for u in runner.updates
                             if not u.full_relinearisation]) * 1e3),
            float(np.median([u.update_seconds for u in runner.updates
                             if u.full_relinearisation]) * 1e3) if batch_steps else None],
        "line_variables_relinearised_total": int(sum(u.relinearized for u in runner.updates)),
        "point_variables_relinearised_total": int(point.relinearized),
        "line_factors_removed_total": int(sum(u.removed_factors for u in runner.updates)),
        "line_variables_reeliminated_total": int(sum(line_reeliminated)),
        "point_variables_reeliminated_total": int(sum(point.reeliminated)),
        "line_factors_recalculated_total": int(sum(line_recalculated)),
        "point_factors_recalculated_total": int(sum(point.recalculated)),
        "batch_total_s (iSAM2 steps + LM)": batch_total,
        "batch_over_isam2_whole": batch_total / whole_isam2,
        "batch_lm_s": batch.line_map.stats["stage_seconds"].get("batch_s"),
        "batch_lm_iterations": batch.stats.lm_iterations,
    }
    for kind in kinds[1:]:
        mirror = mirrors[kind]
        report[f"{kind}_isam2_update"] = _stats(mirror.seconds)
        report[f"{kind}_median_over_point_median"] = float(
            np.median(mirror.seconds) / np.median(point_update))
        report[f"{kind}_variables_reeliminated_total"] = int(sum(mirror.reeliminated))
    if args.floor:
        floor = np.median(mirrors["floor_point"].seconds)
        for kind in kinds[2:]:
            report[f"{kind}_median_over_floor_point_median"] = float(
                np.median(mirrors[kind].seconds) / floor)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for key, value in report.items():
            print(f"{key:40s} {value}")


if __name__ == "__main__":
    main()
