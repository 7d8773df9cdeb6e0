"""``linebackend simulate``: write a synthetic segment log and its ground truth.

Three layers: :func:`add_parser` builds the arguments, :func:`run` translates them into an
:class:`~linebackend.datasets.synthetic.ObservationConfig` and calls
:func:`~linebackend.datasets.synthetic.simulate`, and the segment-log writers store the result
atomically. A progress line goes to stderr when stderr is a terminal or the run is long.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from linebackend.errors import InputError
from linebackend.progress import ProgressBar

#: Runs with at least this many frames (or any render run) report progress even without a TTY.
LONG_RUN_FRAMES = 1000


def _epilog() -> str:
    from linebackend.datasets.scenes import DEFAULT_TRAJECTORIES, SCENES
    from linebackend.datasets.synthetic import TRAJECTORIES, ObservationConfig

    defaults = ObservationConfig()
    scene_lines = []
    for name, builder in SCENES.items():
        summary = (builder.__doc__ or "").strip().splitlines()[0]
        scene_lines.append(f"  {name:<10} {summary} [{DEFAULT_TRAJECTORIES[name]}]")
    trajectory_lines = []
    for name, builder in TRAJECTORIES.items():
        summary = (builder.__doc__ or "").strip().splitlines()[0]
        trajectory_lines.append(f"  {name:<10} {summary}")
    knobs = [
        ("pixel_sigma", "perpendicular endpoint noise σ (px)"),
        ("miss_rate", "probability a visible line is not detected"),
        ("truncation_px", "max inward shift of an endpoint (px)"),
        ("extension_px", "max outward shift of an endpoint (px)"),
        ("fragment_rate", "probability a detection is split into 2..max_fragments pieces"),
        ("min_length_px", "segments shorter than this are dropped (px)"),
        ("false_positives_per_frame", "mean number of clutter segments (id -1) per frame"),
        ("outlier_rate", "probability a segment carries another line's id"),
        ("unassociated_rate", "probability a true segment gets id -1"),
        ("odometry_sigma", "odometry noise per step: rad x3, m x3"),
    ]
    knob_lines = [
        f"  {name:<26} {text} [default {getattr(defaults, name)}]" for name, text in knobs
    ]
    return "\n".join(
        [
            "scenes [default trajectory] (--scene-size sets the number of segments; without it",
            "warehouse grows with --frames: the number of blocks, ~51 segments each, whose",
            "aisles tour is walked at 5 cm per frame, about one block per 360 frames):",
            *scene_lines,
            "",
            "trajectories:",
            *trajectory_lines,
            "",
            "observation knobs (ObservationConfig):",
            *knob_lines,
            "",
            "pose guesses (--pose-guesses):",
            "  odometry        odometry per frame and the dead-reckoned guess [default]",
            "  dead-reckoning  the dead-reckoned guesses alone (header pose_guess dead_reckoning,",
            "                  pose_step_sigma = --odometry-sigma, the noise of each step)",
            "  independent     no odometry, each guess true * Exp(xi), xi ~ N(0, pose_sigma^2)",
            "                  drawn per frame (GPS-like; --pose-sigma, header pose_sigma)",
            "",
            "example: linebackend simulate --scene room --frames 100 --seed 0 \\",
            "           --out room.jsonl.gz --gt room_gt.json",
        ]
    )


def add_parser(subparsers) -> None:
    """Register the ``simulate`` subcommand."""
    from linebackend.datasets.scenes import SCENES
    from linebackend.datasets.synthetic import DEFAULT_FRAMES, TRAJECTORIES

    parser = subparsers.add_parser(
        "simulate",
        help="write a synthetic segment log and its ground truth",
        description="Generate a synthetic segment log (JSON Lines, .gz for gzip) and its "
        "ground truth from a scene, a trajectory and the LSD-style observation model.",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scene", required=True, choices=sorted(SCENES), help="scene name")
    parser.add_argument(
        "--trajectory",
        choices=sorted(TRAJECTORIES),
        default=None,
        help="trajectory name (default: the scene's own)",
    )
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="number of frames")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    parser.add_argument(
        "--scene-size", type=int, default=None, help="approximate number of scene segments"
    )
    parser.add_argument(
        "--observations",
        choices=["analytic", "render"],
        default="analytic",
        help="analytic LSD model, or rendered frames through OpenCV's LSD",
    )
    parser.add_argument("--pixel-sigma", type=float, default=None, metavar="PX")
    parser.add_argument("--miss-rate", type=float, default=None, metavar="P")
    parser.add_argument("--outlier-rate", type=float, default=None, metavar="P")
    parser.add_argument("--unassociated-rate", type=float, default=None, metavar="P")
    parser.add_argument("--fragment-rate", type=float, default=None, metavar="P")
    parser.add_argument("--truncation-px", type=float, default=None, metavar="PX")
    parser.add_argument("--extension-px", type=float, default=None, metavar="PX")
    parser.add_argument("--min-length", type=float, default=None, metavar="PX")
    parser.add_argument("--false-positives", type=float, default=None, metavar="N")
    parser.add_argument(
        "--odometry-sigma",
        type=float,
        nargs=6,
        default=None,
        metavar=("RX", "RY", "RZ", "TX", "TY", "TZ"),
        help="odometry noise per step (rad x3, m x3)",
    )
    parser.add_argument(
        "--pose-guesses",
        choices=["odometry", "dead-reckoning", "independent"],
        default="odometry",
        help="how pose information is given (see below)",
    )
    parser.add_argument(
        "--pose-sigma",
        type=float,
        nargs=6,
        default=None,
        metavar=("RX", "RY", "RZ", "TX", "TY", "TZ"),
        help="noise of an independent pose guess (rad x3, m x3; only with "
        "--pose-guesses independent)",
    )
    parser.add_argument(
        "--noise-free",
        action="store_true",
        help="start from the noise-free config (the other knobs still override it)",
    )
    parser.add_argument("--out", required=True, metavar="LOG.jsonl[.gz]", help="segment log")
    parser.add_argument("--gt", required=True, metavar="GT.json", help="ground truth")
    parser.add_argument("--quiet", action="store_true", help="no progress line or summary")
    parser.set_defaults(func=run)


_KNOB_ARGS = {
    "pixel_sigma": "pixel_sigma",
    "miss_rate": "miss_rate",
    "outlier_rate": "outlier_rate",
    "unassociated_rate": "unassociated_rate",
    "fragment_rate": "fragment_rate",
    "truncation_px": "truncation_px",
    "extension_px": "extension_px",
    "min_length": "min_length_px",
    "false_positives": "false_positives_per_frame",
}


def config_from_args(args: argparse.Namespace):
    """Build the :class:`ObservationConfig` the arguments ask for."""
    from linebackend.datasets.synthetic import ObservationConfig, ObservationMode

    config = ObservationConfig.noise_free() if args.noise_free else ObservationConfig()
    overrides = {
        field: getattr(args, arg)
        for arg, field in _KNOB_ARGS.items()
        if getattr(args, arg, None) is not None
    }
    if args.odometry_sigma is not None:
        overrides["odometry_sigma"] = tuple(args.odometry_sigma)
    overrides["mode"] = ObservationMode(args.observations)
    try:
        return replace(config, **overrides)
    except ValueError as exc:
        raise InputError(f"invalid observation setting: {exc}") from None


def run(args: argparse.Namespace) -> int:
    """Generate the log and write both files; print a one-line summary."""
    from linebackend.datasets.synthetic import simulate
    from linebackend.segment_log import write_groundtruth, write_segment_log

    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    if args.scene_size is not None and args.scene_size < 1:
        raise InputError(f"--scene-size must be positive, got {args.scene_size}")
    config = config_from_args(args)
    pose_guesses = args.pose_guesses.replace("-", "_")
    if args.pose_sigma is not None and pose_guesses != "independent":
        raise InputError("--pose-sigma needs --pose-guesses independent")
    if args.pose_sigma is not None and not all(0 <= s < float("inf") for s in args.pose_sigma):
        raise InputError("--pose-sigma must be finite and non-negative")
    stderr = sys.stderr
    tty = bool(getattr(stderr, "isatty", lambda: False)())
    long_run = args.frames >= LONG_RUN_FRAMES or args.observations == "render"
    progress = ProgressBar(args.frames, "simulate", stream=stderr,
                           enabled=not args.quiet and (tty or long_run))
    log = simulate(
        scene=args.scene,
        trajectory=args.trajectory,
        frames=args.frames,
        seed=args.seed,
        config=config,
        scene_size=args.scene_size,
        progress=progress,
        pose_guesses=pose_guesses,
        pose_sigma=args.pose_sigma,
    )
    progress.close()
    write_segment_log(args.out, log.header, log.frames)
    write_groundtruth(args.gt, log.groundtruth)
    if not args.quiet:
        segments = sum(len(f.track_ids) for f in log.frames)
        print(
            f"wrote {args.out}: {len(log.frames)} frames, {segments} segments "
            f"({log.mean_visible_lines:.1f} visible lines per frame, scene "
            f"{log.scene.name} with {len(log.scene)} lines, trajectory "
            f"{log.header.extra['generator']['trajectory']}); ground truth {args.gt}"
        )
    return 0
