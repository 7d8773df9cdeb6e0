"""``linebackend refine LOG --out MAP.json``: refine a segment log into a line map.

A thin layer over :func:`linebackend.pipeline.refine_log`: options become a
:class:`~linebackend.pipeline.RefineConfig`, the map (JSON, version 1) and the optional TUM
trajectory are written atomically, a progress bar runs on a terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from linebackend.batch import BatchConfig
from linebackend.errors import InputError
from linebackend.graph import GraphConfig, RobustKernel
from linebackend.pipeline import BatchInit, Mode, RefineConfig, refine_log, write_outputs
from linebackend.progress import ProgressBar
from linebackend.visualization import add_recording_arguments  # imports no rerun


def add_parser(subparsers) -> None:
    """Register the ``refine`` subcommand."""
    parser = subparsers.add_parser(
        "refine",
        help="refine a segment log into a line map (iSAM2 or batch)",
        description="Refine a segment log: triangulate line tracks, optimise poses and lines "
        "(iSAM2 frame by frame, or batch Levenberg-Marquardt), write the map and trajectory.",
    )
    parser.add_argument("log", help="segment log (.jsonl or .jsonl.gz)")
    parser.add_argument("--out", required=True, help="output map (JSON, linebackend.map v1)")
    parser.add_argument(
        "--mode", choices=[m.value for m in Mode], default=Mode.ISAM2.value, help="default isam2"
    )
    parser.add_argument("--trajectory", help="also write the trajectory (TUM format)")
    parser.add_argument(
        "--covariances", action="store_true", help="add marginal covariances to the map"
    )
    parser.add_argument(
        "--batch-init",
        choices=[b.value for b in BatchInit],
        default=BatchInit.ISAM2.value,
        help="start of the batch mode: the iSAM2 estimate (default) or the pose guesses",
    )
    parser.add_argument(
        "--fix-poses", action="store_true", help="batch mode: refine the lines only"
    )
    parser.add_argument(
        "--online-update-every", type=int, default=BatchConfig().online_update_every,
        metavar="K",
        help="batch mode from the iSAM2 estimate: frames per iSAM2 update of the online pass "
        f"(default {BatchConfig().online_update_every}; 1: one per frame, as the isam2 mode)",
    )
    parser.add_argument(
        "--robust",
        choices=[k.value for k in RobustKernel],
        default=RobustKernel.HUBER.value,
        help="robust kernel of the line factors (default huber)",
    )
    parser.add_argument("--pixel-sigma", type=float, help="override the header's pixel_sigma")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    parser.add_argument("--gt", help="ground truth (JSON): colour the recorded lines by error")
    add_recording_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Translate the arguments, refine, write, print a one-line summary."""
    if args.pixel_sigma is not None and not args.pixel_sigma > 0:
        raise InputError(f"--pixel-sigma must be > 0, got {args.pixel_sigma}")
    if args.online_update_every < 1:
        raise InputError(f"--online-update-every must be >= 1, got {args.online_update_every}")
    config = RefineConfig(
        mode=Mode(args.mode),
        graph=GraphConfig(robust_kernel=RobustKernel(args.robust), pixel_sigma=args.pixel_sigma),
        batch=dataclasses.replace(BatchConfig(), fix_poses=args.fix_poses,
                                  online_update_every=args.online_update_every),
        batch_init=BatchInit(args.batch_init),
        covariances=args.covariances,
        record_iterations=bool(args.rrd or args.spawn) and args.mode == Mode.BATCH.value,
    )
    bar = ProgressBar(0, "refine", enabled=None if not args.quiet else False)
    result = refine_log(args.log, config=config, progress=bar)
    bar.close()
    write_outputs(result, args.out, args.trajectory)
    if args.rrd or args.spawn:
        from linebackend.segment_log import SegmentLogReader, read_groundtruth
        from linebackend.visualization import record_refinement

        with SegmentLogReader(args.log) as reader:
            header = reader.header
        groundtruth = read_groundtruth(args.gt) if args.gt else None
        # batch: the maps after each LM iteration go on the `iteration` timeline first
        saved = record_refinement(result, args.rrd, args.spawn, groundtruth=groundtruth,
                                  header=header, iterations=result.iteration_maps[:-1] or None)
        if saved is not None and not args.quiet:
            print(f"recording saved to {saved}", file=sys.stderr)
    if not args.quiet:
        s = result.stats
        summary = {
            "frames": s.frames,
            "landmarks": s.landmarks,
            "observations": s.observations,
            "outliers_removed": s.outliers_removed,
            "tracks_never_initialised": s.tracks_never_initialised,
            "final_cost": s.final_cost,
            "total_s": round(result.line_map.stats["stage_seconds"].get("total_s", 0.0), 3),
        }
        print(json.dumps(summary), file=sys.stderr)
    return 0
