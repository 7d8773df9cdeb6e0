"""A C++ point pipeline on a segment log: the comparison for ``linebackend refine --mode isam2``.

Usage: python scripts/point_pipeline.py LOG GT [--seed 1] [--json]

The same frames and pose factors as the line backend, but the landmarks are points handled
entirely in C++ (issue 12's reference): one ``gtsam.GenericProjectionFactorCal3_S2`` landmark per
line track of the log, its measurement the projection of the *true* line's midpoint at the
*true* pose plus N(0, 1 px²) noise (seeded; an observation whose midpoint is behind the camera
is skipped, and so is one whose midpoint projects outside the image: the midpoint of a line
seen only in part can be far off the image and near the camera plane, 10⁴-10⁵ px away, and
such observations made iSAM2's Cholesky throw on the 1000-frame warehouse log at frame 638),
one factor per associated segment (a fragmented detection gives several). A track
becomes a landmark once it has been seen in 2 frames, with its earlier observations; its
initial value is the true midpoint plus N(0, (5 cm)²) per axis, and it gets a weak
``PriorFactorPoint3`` there (σ = 1 m per axis): without it two views with almost no parallax
(the warehouse's aisles walk straight towards much of what they see) make iSAM2's Cholesky
throw ``IndeterminateSystemException`` on the 400-frame warehouse log at frame 31 (smallest
Hessian eigenvalue 2.5e-6); the line backend gates its triangulations instead. The point
factors are Huber (k = 2.45 on the whitened residual, σ = 1 px), as in
``scripts/bench_backend.py``'s mirror.

Pose factors: exactly those of the line backend, made by ``linebackend.graph.GraphBuilder``
itself (``add_frame`` of each frame stripped of its segments): odometry ``BetweenFactorPose3``
from the log, or, for logs without odometry, what the builder does with pose guesses (dead
reckoning: a relative step plus a weak anchor; independent: a prior per frame), the gauge prior
on the first frame. The initial value of each new pose is the builder's guess from the previous
pose's current estimate (``calculateEstimate`` of that one key, not the whole estimate).

One ``ISAM2.update`` per frame with ``linebackend.isam.isam2_params(IsamConfig())`` (with
``stiff`` as the line runner decides it from the log's pixel σ), then one ``calculateEstimate``.
No outlier gate and no final convergence: the point measurements carry no wrong associations.

``run_point_pipeline(log, gt)`` returns a dict: ``seconds`` (read to estimate, wall), the counts,
``poses`` ``{frame: gtsam.Pose3}`` and ``odometry_poses`` (the builder's dead-reckoned guesses).
Run as a script it prints its wall time (since its imports; the process's whole wall time is
what ``scripts/bench_scale.py`` measures from outside) (``--json``: also the counts and
the process's peak RSS, ``ru_maxrss``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

from linebackend.factors.keys import pose_key
from linebackend.graph import GraphBuilder
from linebackend.isam import IsamConfig, isam2_params
from linebackend.segment_log import read_groundtruth, read_segment_log

#: Huber threshold of the point factors (whitened residual), as in bench_backend's mirror.
HUBER_K = 2.45
#: Pixel σ of the point factors and of their simulated measurement noise.
POINT_PIXEL_SIGMA = 1.0
#: σ per axis of the initial error of a landmark (m).
INITIAL_POINT_SIGMA_M = 0.05
#: σ per axis of each landmark's weak prior at its initial value (m), see the module docstring.
LANDMARK_PRIOR_SIGMA_M = 1.0
#: An observation whose true midpoint is nearer (camera z, m) is skipped (the simulator's near
#: plane; "behind the camera" with a margin).
MIN_DEPTH_M = 0.1
#: A track becomes a landmark once seen in this many frames.
FRAMES_TO_INSERT = 2

_START = time.perf_counter()  # after the imports (gtsam, linebackend: ~1-2 s)

_NO_SEGMENTS = {"track_ids": np.zeros(0, dtype=np.int64),
                "segments_px": np.zeros((0, 4)), "rows": None}


def landmark_key(track_id: int) -> int:
    """Key of the point landmark standing for line track ``track_id``."""
    return gtsam.symbol("l", int(track_id))


def run_point_pipeline(log_path, gt_path, seed: int = 1, on_update=None) -> dict:
    """Run the point pipeline on a log; see the module docstring. ``seed`` seeds every draw.

    ``on_update(frame, isam, result, seconds)``, if given, is called after each frame's
    ``ISAM2.update`` (e.g. ``scripts/bench_tree.py`` reads the Bayes tree there).
    """
    t0 = time.perf_counter()
    header, frames, _ = read_segment_log(log_path)
    groundtruth = read_groundtruth(gt_path)
    rng = np.random.default_rng(seed)
    calibration = header.camera.calibration()
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
        gtsam.noiseModel.Isotropic.Sigma(2, POINT_PIXEL_SIGMA))
    prior = gtsam.noiseModel.Isotropic.Sigma(3, LANDMARK_PRIOR_SIGMA_M)
    builder = GraphBuilder(header)  # its pose factors only: frames reach it without segments
    stiff = builder.pixel_sigma < builder.gate_sigma  # as IsamRunner decides it
    isam = gtsam.ISAM2(isam2_params(IsamConfig(), stiff))
    midpoints = {j: 0.5 * (np.asarray(s[0], float) + np.asarray(s[1], float))
                 for j, s in groundtruth.lines.items()}
    pending: dict[int, list[gtsam.NonlinearFactor]] = {}  # track -> factors before insertion
    frames_seen: dict[int, int] = {}
    inserted: set[int] = set()
    observations = skipped = outside = 0
    width, height = header.camera.width, header.camera.height
    updates = 0
    previous = None
    for frame in frames:
        f = int(frame.frame)
        estimate = gtsam.Values()
        if previous is not None:
            estimate.insert(pose_key(previous), isam.calculateEstimatePose3(pose_key(previous)))
        increment = builder.add_frame(dataclasses.replace(frame, **_NO_SEGMENTS), estimate)
        graph = increment.graph(builder)
        values = increment.values
        true_pose = groundtruth.poses.get(f)
        camera = None if true_pose is None else gtsam.PinholeCameraCal3_S2(true_pose, calibration)
        seen_here: set[int] = set()
        for track_id in frame.track_ids.tolist():
            if track_id < 0 or track_id not in midpoints or camera is None:
                continue
            midpoint = midpoints[track_id]
            if float(true_pose.transformTo(midpoint)[2]) < MIN_DEPTH_M:
                skipped += 1
                continue
            uv = camera.project(midpoint)
            if not (0.0 <= uv[0] <= width - 1 and 0.0 <= uv[1] <= height - 1):
                outside += 1
                continue
            uv = uv + rng.normal(0.0, POINT_PIXEL_SIGMA, size=2)
            factor = gtsam.GenericProjectionFactorCal3_S2(
                uv, noise, pose_key(f), landmark_key(track_id), calibration)
            observations += 1
            if track_id not in seen_here:
                seen_here.add(track_id)
                frames_seen[track_id] = frames_seen.get(track_id, 0) + 1
            if track_id in inserted:
                graph.add(factor)
                continue
            pending.setdefault(track_id, []).append(factor)
            if frames_seen[track_id] >= FRAMES_TO_INSERT:
                for earlier in pending.pop(track_id):
                    graph.add(earlier)
                initial = midpoints[track_id] + rng.normal(0.0, INITIAL_POINT_SIGMA_M, size=3)
                values.insert(landmark_key(track_id), initial)
                graph.add(gtsam.PriorFactorPoint3(landmark_key(track_id), initial, prior))
                inserted.add(track_id)
        t_update = time.perf_counter()
        result = isam.update(graph, values)
        if on_update is not None:
            on_update(f, isam, result, time.perf_counter() - t_update)
        updates += 1
        previous = f
    result = isam.calculateEstimate()
    seconds = time.perf_counter() - t0
    poses = {f: result.atPose3(pose_key(f)) for f in builder.frames}
    return {
        "seconds": seconds,
        "frames": len(frames),
        "updates": updates,
        "observations": observations,
        "skipped_behind_camera": skipped,
        "skipped_outside_image": outside,
        "landmarks": len(inserted),
        "factors": int(isam.getFactorsUnsafe().size()),
        "poses": poses,
        "odometry_poses": dict(builder.initial_poses),
    }


def _peak_rss_mb() -> float:
    """Peak RSS of this process in MB (``ru_maxrss`` is KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("gt")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true",
                        help="print a JSON line: counts, seconds, peak RSS")
    args = parser.parse_args(argv)
    if not Path(args.log).exists() or not Path(args.gt).exists():
        raise SystemExit(f"point_pipeline: no such file: {args.log} or {args.gt}")
    report = run_point_pipeline(args.log, args.gt, seed=args.seed)
    report.pop("poses")
    report.pop("odometry_poses")
    wall = time.perf_counter() - _START
    if args.json:
        report.update(wall_seconds=wall, peak_rss_mb=_peak_rss_mb())
        print(json.dumps(report))
    else:
        print(f"point pipeline: {report['frames']} frames, {report['observations']} observations, "
              f"{report['landmarks']} landmarks: {report['seconds']:.2f} s "
              f"(since the imports {wall:.2f} s)")


if __name__ == "__main__":
    main()
