"""``linebackend demo``: simulate → refine → evaluate on a default scene, before/after table.

"Odometry alone" is the dead-reckoned trajectory with the lines triangulated at it (the
pipeline's ``odometry`` mode); "refined" is the default iSAM2 mode (and, with ``--batch``, the
batch mode too) on the same log. Default: the room scene, loop trajectory, 60 frames, σ = 1 px,
5 % wrong associations — a few seconds.
"""

from __future__ import annotations

import argparse
import time

from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.evaluation import evaluate_map
from linebackend.pipeline import Mode, refine_log

_ROWS = (
    ("ATE RMSE [m]", "ate_rmse_m", "{:.4f}"),
    ("RPE translation [m]", "rpe_translation_rmse_m", "{:.4f}"),
    ("line angle median [deg]", "line_angle_deg_median", "{:.3f}"),
    ("line distance median [m]", "line_dist_m_median", "{:.4f}"),
    ("reprojection RMSE [px]", "reprojection_rmse_px", "{:.3f}"),
    ("lines estimated", "lines_estimated", "{:d}"),
)


def add_parser(subparsers) -> None:
    """Register the ``demo`` subcommand."""
    parser = subparsers.add_parser(
        "demo", help="simulate a scene, refine it, print odometry-alone vs refined errors"
    )
    parser.add_argument("--scene", default="room")
    parser.add_argument("--trajectory", default=None)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--outlier-rate", type=float, default=0.05)
    parser.add_argument("--batch", action="store_true", help="add a batch-mode column")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Simulate, refine in each mode, print the table."""
    start = time.perf_counter()
    log = simulate(
        args.scene,
        args.trajectory,
        frames=args.frames,
        seed=args.seed,
        config=ObservationConfig(outlier_rate=args.outlier_rate),
    )
    modes = [Mode.ODOMETRY, Mode.ISAM2] + ([Mode.BATCH] if args.batch else [])
    columns = {}
    seconds = {}
    for mode in modes:
        t0 = time.perf_counter()
        result = refine_log(log.header, log.frames, mode=mode)
        seconds[mode] = time.perf_counter() - t0
        columns[mode] = evaluate_map(result.line_map, log.groundtruth).to_json()
        if mode is Mode.ISAM2:
            stats = result.stats
    names = {Mode.ODOMETRY: "odometry alone", Mode.ISAM2: "refined (iSAM2)", Mode.BATCH: "batch"}
    print(
        f"scene {args.scene}, {len(log.frames)} frames, seed {args.seed}, "
        f"outlier rate {args.outlier_rate:g}"
    )
    header = f"{'':<26s}" + "".join(f"{names[m]:>18s}" for m in modes)
    print(header)
    for label, key, fmt in _ROWS:
        cells = []
        for mode in modes:
            value = columns[mode][key]
            cells.append(f"{'n/a' if value is None else fmt.format(value):>18s}")
        print(f"{label:<26s}" + "".join(cells))
    print(f"{'time [s]':<26s}" + "".join(f"{seconds[m]:>18.2f}" for m in modes))
    print(
        f"iSAM2: {stats.landmarks} landmarks, {stats.outliers_removed} outlier observations "
        f"removed, {stats.tracks_never_initialised} tracks never initialised "
        f"{stats.never_initialised_reasons}; total {time.perf_counter() - start:.1f} s"
    )
    return 0
