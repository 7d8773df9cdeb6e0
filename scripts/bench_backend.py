"""Benchmark of the backend: per-frame iSAM2 update latency of the line pipeline against the same
graph topology built from GTSAM's C++ GenericProjectionFactorCal3_S2 (points), and batch time.

Usage: python scripts/bench_backend.py [--scene room] [--frames 150] [--seed 0] [--json]

The point graph mirrors the line run update by update: the same odometry/prior factors, one
point factor per line factor (same frame, same landmark id, same update), a landmark inserted in
the same update as its line, the same removals (outlier gate) in the same updates, the same
ISAM2 parameters. Measured per step: the time of
``ISAM2.update`` and, for the line pipeline, of the whole step (graph building, triangulation,
outlier gate). Full relinearisations are read from ``ISAM2Result``.
"""

from __future__ import annotations

import argparse
import json
import time

import gtsam
import numpy as np

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import pose_key
from linebackend.graph import FactorKind, GraphBuilder
from linebackend.isam import FULL_RELINEARISATION_FRACTION, IsamConfig, IsamRunner, isam2_params
from linebackend.pipeline import Mode, refine_log


def _stats(seconds):
    a = np.asarray(seconds)
    return {"median_ms": float(np.median(a) * 1e3), "p95_ms": float(np.percentile(a, 95) * 1e3),
            "mean_ms": float(np.mean(a) * 1e3)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scene", default="room")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    log = simulate(args.scene, frames=args.frames, seed=args.seed,
                   config=ObservationConfig(outlier_rate=0.05))
    visible = float(np.mean([np.count_nonzero(f.track_ids >= 0) for f in log.frames]))

    # -- line pipeline, recording every ISAM2 update: its new records and the records it removes
    config = IsamConfig()
    builder = GraphBuilder(log.header)
    runner = IsamRunner(builder, config)
    updates = []  # (new record indices, removed record indices, new value keys)
    slot_to_record: dict[int, int] = {}
    original_update = runner._update

    line_reeliminated = []
    line_recalculated = []

    def recording(graph, values, records, removals, new_landmarks):
        removed = [slot_to_record[s] for s in removals if s in slot_to_record]
        result = original_update(graph, values, records, removals, new_landmarks)
        if result is not None:
            line_reeliminated.append(result.getVariablesReeliminated())
            line_recalculated.append(result.getFactorsRecalculated())
        for index in records:
            slot_to_record[builder.records[index].graph_index] = index
        updates.append((list(records), removed, list(values.keys())))
        return result

    runner._update = recording
    t0 = time.perf_counter()
    for frame in log.frames:
        runner.step(frame)
    line_total = time.perf_counter() - t0
    line_update = [u.update_seconds for u in runner.updates]
    line_step = [u.step_seconds for u in runner.updates]
    line_full = sum(u.full_relinearisation for u in runner.updates)
    line_reorder = sum(u.batch_reorder for u in runner.updates)

    # -- point pipeline with the same topology: one point factor per line factor (same frame,
    # same landmark), the same other factors, the same removals, in the same updates
    rng = np.random.default_rng(1)
    gt = log.groundtruth
    calibration = log.header.camera.calibration()
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(2.45),
                                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    isam = gtsam.ISAM2(isam2_params(config))
    inserted: set[int] = set()
    point_slot: dict[int, int] = {}
    point_update = []
    point_full = point_reorder = point_relinearized = 0
    point_reeliminated = []
    point_recalculated = []
    for records, removed, value_keys in updates:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for index in records:
            record = builder.records[index]
            if record.kind is FactorKind.LINE:
                j = record.line_id
                point_key = gtsam.symbol("l", j)
                p, q = gt.lines.get(j, (np.zeros(3), np.ones(3)))
                mid = 0.5 * (np.asarray(p) + np.asarray(q))
                cam = gtsam.PinholeCameraCal3_S2(gt.poses[record.frame], calibration)
                try:
                    uv = cam.project(mid) + rng.normal(size=2)
                except RuntimeError:
                    uv = np.array([0.0, 0.0])
                graph.add(gtsam.GenericProjectionFactorCal3_S2(
                    uv, noise, pose_key(record.frame), point_key, calibration))
                if j not in inserted:
                    values.insert(point_key, mid + rng.normal(scale=0.05, size=3))
                    inserted.add(j)
            elif record.kind is not FactorKind.LINE_PRIOR:
                graph.add(record.factor)
        for key in value_keys:
            if gtsam.Symbol(key).chr() == ord("x"):
                values.insert(key, runner.estimate.atPose3(key))
        removals = [point_slot[r] for r in removed if r in point_slot]
        t1 = time.perf_counter()
        result = isam.update(graph, values, removals)
        point_update.append(time.perf_counter() - t1)
        for index, slot in zip(records, result.getNewFactorsIndices()):
            point_slot[index] = int(slot)
        n = isam.getLinearizationPoint().size()
        point_relinearized += result.getVariablesRelinearized()
        point_reeliminated.append(result.getVariablesReeliminated())
        point_recalculated.append(result.getFactorsRecalculated())
        point_full += result.getVariablesRelinearized() >= FULL_RELINEARISATION_FRACTION * n
        point_reorder += bool(result.getBatchReorderTriggered())

    # -- batch
    t2 = time.perf_counter()
    batch = refine_log(log.header, log.frames, mode=Mode.BATCH)
    batch_total = time.perf_counter() - t2

    report = {
        "scene": args.scene, "frames": args.frames, "visible_lines_per_frame": visible,
        "line_isam2_update": _stats(line_update),
        "line_isam2_step": _stats(line_step),
        "point_isam2_update": _stats(point_update),
        "update_median_ratio_line_over_point": float(
            np.median(line_update) / np.median(point_update)
        ),
        "line_fps_steps": args.frames / line_total,
        "line_full_relinearisations": int(line_full),
        "line_batch_reorders": int(line_reorder),
        "point_full_relinearisations": int(point_full),
        "line_variables_relinearised_total": int(sum(u.relinearized for u in runner.updates)),
        "point_variables_relinearised_total": int(point_relinearized),
        "line_factors_removed_total": int(sum(u.removed_factors for u in runner.updates)),
        "line_variables_reeliminated_total": int(sum(line_reeliminated)),
        "point_variables_reeliminated_total": int(sum(point_reeliminated)),
        "line_factors_recalculated_total": int(sum(line_recalculated)),
        "point_factors_recalculated_total": int(sum(point_recalculated)),
        "point_batch_reorders": int(point_reorder),
        "batch_total_s (iSAM2 + LM)": batch_total,
        "batch_lm_s": batch.line_map.stats["stage_seconds"].get("batch_s"),
        "batch_lm_iterations": batch.stats.lm_iterations,
    }
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for key, value in report.items():
            print(f"{key:40s} {value}")


if __name__ == "__main__":
    main()
