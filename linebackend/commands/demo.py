"""``linebackend demo``: a small synthetic scene, perturbed, refined with the line factor.

(Interim demo of the core: the full simulate → refine → evaluate pipeline replaces it.)
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.factors.line_reprojection import LineReprojectionBatch
from linebackend.geometry import PluckerLine


def add_parser(subparsers) -> None:
    """Register the ``demo`` subcommand."""
    parser = subparsers.add_parser("demo", help="run a small synthetic demo and print errors")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=run)


def _errors(values: gtsam.Values, log, line_ids) -> tuple[float, float]:
    """(max pose error in m, max line angle error in degrees) of ``values`` against the truth."""
    pose_error = max(np.linalg.norm(values.atPose3(pose_key(f)).translation()
                                    - log.groundtruth.poses[f].translation())
                     for f in log.groundtruth.poses)
    angle_error = 0.0
    for j in line_ids:
        d = PluckerLine.from_orthonormal(values.atRot3(line_u_key(j)),
                                         values.atRot2(line_w_key(j))).normalized().d
        p, q = log.groundtruth.lines[j]
        d_true = (q - p) / np.linalg.norm(q - p)
        angle_error = max(angle_error, np.degrees(np.arctan2(np.linalg.norm(np.cross(d, d_true)),
                                                             abs(d @ d_true))))
    return pose_error, angle_error


def run(args: argparse.Namespace) -> int:
    """Simulate, perturb, optimise with Levenberg–Marquardt, print errors before and after."""
    rng = np.random.default_rng(args.seed)
    log = simulate("room", frames=args.frames, seed=args.seed,
                   config=ObservationConfig.noise_free())
    calibration = log.header.camera.calibration()
    batch = LineReprojectionBatch()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    counts: dict[int, int] = {}
    for frame in log.frames:
        for track_id, segment in zip(frame.track_ids, frame.segments_px):
            if track_id >= 0:
                counts[int(track_id)] = counts.get(int(track_id), 0) + 1
    line_ids = sorted(j for j, n in counts.items() if n >= 3)
    for frame in log.frames:
        world_T_camera = log.groundtruth.poses[frame.frame]
        initial.insert(pose_key(frame.frame), world_T_camera if frame.frame < 2
                       else world_T_camera.retract(rng.normal(0, 0.01, 6)))
        for track_id, segment in zip(frame.track_ids, frame.segments_px):
            if track_id in line_ids:
                graph.add(batch.factor(pose_key(frame.frame), line_u_key(track_id),
                                       line_w_key(track_id), calibration, segment[:2],
                                       segment[2:], noise))
    for f in (0, 1):  # gauge and scale
        graph.add(gtsam.PriorFactorPose3(pose_key(f), log.groundtruth.poses[f],
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for j in line_ids:
        p, q = log.groundtruth.lines[j]  # endpoints moved by 5 cm
        U, W = PluckerLine.from_points(p + rng.normal(0, 0.05, 3),
                                       q + rng.normal(0, 0.05, 3)).to_orthonormal()
        initial.insert(line_u_key(j), U)
        initial.insert(line_w_key(j), W)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    print(f"room scene, {len(log.frames)} frames, {len(line_ids)} lines, "
          f"{graph.size()} factors (noise-free observations; start: poses ±1 cm, line endpoints ±5 cm)")
    print(f"{'':8}{'max pose error [m]':>20}{'max line angle [deg]':>22}{'cost':>12}")
    for name, values in (("before", initial), ("after", result)):
        pose_error, angle_error = _errors(values, log, line_ids)
        print(f"{name:8}{pose_error:>20.3e}{angle_error:>22.3e}{graph.error(values):>12.3e}")
    return 0
