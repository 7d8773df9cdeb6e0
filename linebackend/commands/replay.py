"""``linebackend replay LOG [--gt GT] --rrd OUT.rrd``: watch the map being built in Rerun.

Replays a segment log through iSAM2 frame by frame (``--mode isam2``, the default) or batch
Levenberg–Marquardt (``--mode batch``, one step per iteration) and records every step with
:mod:`linebackend.visualization` (what is logged where: ``docs/rerun.md``). Conventions are
those of the backend: poses T_world_camera, pixels with the origin at the centre of the
top-left pixel, Plücker lines (d, m = p × d).
"""

from __future__ import annotations

import argparse
import enum
import sys
from pathlib import Path

from linebackend.errors import LineBackendError

#: Deprecated spelling of ``--mode isam2`` (the replay's own before it took the pipeline's
#: vocabulary, :class:`linebackend.pipeline.Mode`); still accepted, with a note on stderr.
DEPRECATED_ISAM = "isam"


class ReplayMode(enum.Enum):
    """Which optimiser is replayed; values are those of :class:`linebackend.pipeline.Mode`."""

    ISAM2 = "isam2"
    BATCH = "batch"
    ISAM = "isam2"  # deprecated alias of ISAM2 (the same member)

    @classmethod
    def _missing_(cls, value):
        if value == DEPRECATED_ISAM:
            return cls.ISAM2
        return None


def add_parser(subparsers) -> None:
    """Register the ``replay`` subcommand."""
    from linebackend.visualization import add_recording_arguments

    parser = subparsers.add_parser(
        "replay",
        help="replay a segment log through the backend into a Rerun recording",
        description="Replay LOG through iSAM2 (frame timeline) or batch LM (iteration "
        "timeline) and record the map, the current frame and the plots for Rerun.",
    )
    parser.add_argument("log", metavar="LOG", help="segment log (.jsonl or .jsonl.gz)")
    parser.add_argument("--gt", metavar="GT", default=None, help="ground truth of the log")
    parser.add_argument(
        "--mode",
        choices=[m.value for m in ReplayMode] + [DEPRECATED_ISAM],
        default=ReplayMode.ISAM2.value,
        help="isam2: iSAM2, one step per frame (default); batch: batch Levenberg–Marquardt, one "
        "step per iteration (the modes of `linebackend refine --mode`); "
        f"'{DEPRECATED_ISAM}' is a deprecated alias of isam2",
    )
    parser.add_argument(
        "--color-by",
        choices=["uncertainty", "error"],
        default=None,
        help="colour of the estimated lines (default: error with --gt, else uncertainty)",
    )
    parser.add_argument("--max-frames", type=int, default=None, help="replay only the first N")
    parser.add_argument("--iterations", type=int, default=20, help="batch: at most N iterations")
    parser.add_argument(
        "--visible-threshold",
        type=float,
        default=None,
        metavar="M",
        help="iSAM2: log a line or trajectory chunk again once it moved by more than M metres "
        "(default 0.005; 0: every change, a larger recording)",
    )
    add_recording_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Read the log (and truth), replay it, save/stream the recording, print a summary."""
    from linebackend import visualization as viz
    from linebackend.segment_log import read_groundtruth, read_segment_log

    if args.rrd is None and not args.spawn:
        raise LineBackendError("give --rrd OUT.rrd and/or --spawn")
    if args.max_frames is not None and args.max_frames < 1:
        raise LineBackendError(f"--max-frames must be at least 1, got {args.max_frames}")
    header, frames, skipped = read_segment_log(args.log)
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    groundtruth = read_groundtruth(args.gt) if args.gt else None
    if args.color_by is None:
        colouring = (
            viz.LineColouring.ERROR if groundtruth is not None else viz.LineColouring.UNCERTAINTY
        )
    else:
        colouring = viz.LineColouring(args.color_by)
    if args.mode == DEPRECATED_ISAM:
        print(
            f"linebackend replay: --mode {DEPRECATED_ISAM} is deprecated, use --mode isam2",
            file=sys.stderr,
        )
    mode = ReplayMode(args.mode)
    fallback = Path(args.log).name.split(".")[0] + ".rrd"
    with viz.RerunRecorder(
        args.rrd,
        spawn=args.spawn,
        blueprint=viz.default_blueprint(
            groundtruth is not None, iterations=mode is ReplayMode.BATCH
        ),
        fallback_path=fallback,
    ) as recorder:
        if mode is ReplayMode.ISAM2:
            result = viz.replay_isam(
                header, frames, recorder, groundtruth, colouring,
                thresholds=viz.Thresholds.visible(args.visible_threshold),
            )
            steps = f"{len(result.frames_logged)} frame steps"
        else:
            result = viz.replay_batch(
                header, frames, recorder, groundtruth, colouring, max_iterations=args.iterations
            )
            steps = f"{len(result.iterations_logged)} iteration steps"
    snapshot = result.snapshot
    lines = snapshot.landmarks
    where = f"saved {recorder.path}" if recorder.path is not None else "streamed to the viewer"
    print(
        f"replay ({mode.value}): {len(frames)} frames, {int(lines.in_graph.sum())} landmarks, "
        f"{int((~lines.in_graph).sum())} line-only lines, {int(lines.weak.sum())} weak, "
        f"reprojection RMSE {snapshot.reprojection_rmse_px:.3f} px, {steps}; {where}"
    )
    if skipped.total if hasattr(skipped, "total") else False:
        print(f"skipped segments: {skipped}")
    return 0
