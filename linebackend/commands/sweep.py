"""``linebackend sweep``: a grid of knobs × seeds, one row appended per finished case."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from linebackend.errors import InputError
from linebackend.executors import add_executor_arguments, make_executor

#: Convenience options for the commonest knobs (any knob: --knob NAME=V1,V2,...).
_KNOB_OPTIONS = (("--scene", "scene"), ("--trajectory", "trajectory"), ("--frames", "frames"),
                 ("--pixel-sigma", "pixel_sigma"), ("--outlier-rate", "outlier_rate"),
                 ("--miss-rate", "miss_rate"), ("--mode", "mode"),
                 ("--observations", "observations"))


def add_parser(subparsers) -> None:
    """Register the ``sweep`` subcommand."""
    parser = subparsers.add_parser(
        "sweep", help="run a grid of synthetic cases x seeds into a results file",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run every combination of the knob values for every seed (simulate, "
                    "refine, evaluate:\nthe metrics of `linebackend regress`), each case in a "
                    "process of its own, locally or on\na Dask cluster. One JSON row per case is "
                    "appended to the results file as the case\nfinishes (fsynced); running the "
                    "same sweep again skips the cases already there, so an\ninterrupted sweep "
                    "resumes.",
        epilog="knobs: scene, trajectory, frames, pixel_sigma, outlier_rate, mode (isam2, batch), "
               "observations (analytic, render),\n  noise_free, scene_size, and ObservationConfig "
               "fields: miss_rate, fragment_rate, false_positives_per_frame,\n  "
               "unassociated_rate, truncation_px, extension_px, min_length_px, ...\n\n"
               "sweep file (TOML, or JSON with the same keys):\n"
               "  seeds = 25\n  [grid]\n  scene = [\"room\", \"corridor\"]\n"
               "  pixel_sigma = [0.5, 2.0]\n  frames = 12\n\n"
               "examples:\n"
               "  linebackend sweep --scene room corridor --pixel-sigma 0.5 2 --seeds 10 "
               "--frames 12 --jobs 2 --out s.jsonl --report s/\n"
               "  linebackend sweep study.toml --out s.jsonl --executor dask --scheduler "
               "tcp://host:8786 --report s/")
    parser.add_argument("config", nargs="?", type=Path,
                        help="sweep file (.toml or .json): grid, seeds, seed_start")
    parser.add_argument("--out", required=True, type=Path, metavar="RESULTS.jsonl",
                        help="results file: one JSON row per case, appended")
    for option, knob in _KNOB_OPTIONS:
        parser.add_argument(option, nargs="+", dest=f"knob_{knob}", metavar="V",
                            help=f"values of {knob}")
    parser.add_argument("--knob", action="append", default=[], metavar="NAME=V1,V2",
                        help="values of any knob (repeatable)")
    parser.add_argument("--seeds", help="seeds per grid point: a count N (seeds seed-start .. "
                                        "seed-start+N-1) or a list 0,3,7 (default: the file's, "
                                        "else 1)")
    parser.add_argument("--seed-start", type=int, default=None, help="first seed (default 0)")
    add_executor_arguments(parser)
    parser.add_argument("--retry-failed", action="store_true",
                        help="run the cases whose row records a failure again")
    parser.add_argument("--report", metavar="DIR", type=Path,
                        help="write sweep.md and the plots against each knob here")
    parser.add_argument("--report-only", action="store_true",
                        help="only write the report of the results file (needs --report)")
    parser.add_argument("--metrics", help="comma-separated metrics of the report (default: "
                                          "coverage, angle, distance, ATE, lines, reprojection, "
                                          "time)")
    parser.add_argument("--dry-run", action="store_true",
                        help="print how many cases there are and how many are done; run none")
    parser.add_argument("--quiet", action="store_true", help="no line per finished case")
    parser.set_defaults(func=run)


def _spec(args: argparse.Namespace):
    from linebackend.sweep import SweepSpec, load_spec_file

    document = {"grid": {}, "seeds": 1, "seed_start": 0}
    where = "command line"
    if args.config is not None:
        document = load_spec_file(args.config)
        where = str(args.config)
    grid = dict(document["grid"])
    for _, knob in _KNOB_OPTIONS:
        values = getattr(args, f"knob_{knob}")
        if values:
            grid[knob] = [v for value in values for v in value.split(",") if v.strip()]
    for item in args.knob:
        name, sep, values = item.partition("=")
        if not sep or not name.strip():
            raise InputError(f"--knob {item!r}: expected NAME=V1,V2,...")
        grid[name.strip()] = [v for v in values.split(",") if v.strip()]
    seeds = document["seeds"]
    if args.seeds is not None:
        text = args.seeds.strip()
        if "," in text:
            seeds = [s for s in text.split(",") if s.strip()]
        else:
            try:
                seeds = int(text)
            except ValueError:
                raise InputError(f"--seeds {args.seeds!r}: a count or a list 0,3,7") from None
    seed_start = args.seed_start if args.seed_start is not None else document["seed_start"]
    if isinstance(seed_start, bool) or not isinstance(seed_start, int):
        raise InputError(f"{where}: seed_start must be an integer")
    return SweepSpec.build(grid, seeds=seeds, seed_start=seed_start,
                           where="command line" if args.config is None else where)


def _report(args: argparse.Namespace) -> None:
    from linebackend.sweep import read_rows
    from linebackend.sweep_report import write_sweep_report

    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics else None
    path = write_sweep_report(read_rows(args.out), args.report, metrics=metrics,
                              title=f"Sweep report: {args.out.name}")
    print(f"report: {path}")


def run(args: argparse.Namespace) -> int:
    """Run the sweep (or only its report); 0 when every case has a row without failure."""
    if args.report_only:
        if args.report is None:
            raise InputError("--report-only needs --report DIR")
        if not args.out.exists():
            raise InputError(f"{args.out}: no such results file")
        _report(args)
        return 0
    from linebackend.sweep import latest_rows, plan, read_rows, run_sweep

    spec = _spec(args)
    if args.dry_run:
        todo, finished = plan(spec, read_rows(args.out), args.retry_failed)
        print(f"{len(todo) + finished} cases ({len(spec.points())} grid points x "
              f"{len(spec.seeds)} seeds; swept: {', '.join(spec.swept) or 'nothing'}): "
              f"{finished} in {args.out}, {len(todo)} to run")
        for case in todo[:5]:
            print(f"  {case.name}")
        return 0
    started = time.perf_counter()

    def progress(done: int, todo: int, result) -> None:
        if args.quiet:
            return
        status = "FAILED: " + (result.error or "").strip().splitlines()[-1] if result.failed \
            else "done"
        elapsed = time.perf_counter() - started
        eta = elapsed / done * (todo - done)
        print(f"  [{done}/{todo}] {result.case.name}: {status} ({result.seconds:.1f} s; "
              f"{elapsed:.0f} s elapsed, ~{eta:.0f} s left)", file=sys.stderr, flush=True)

    with make_executor(args.executor, args.scheduler, args.jobs) as executor:
        print(executor.describe(), file=sys.stderr, flush=True)
        outcome = run_sweep(spec, args.out, executor=executor, progress=progress,
                            retry_failed=args.retry_failed)
    if outcome.dropped:
        print(f"{args.out}: dropped a {outcome.dropped} (an interrupted write; that case ran "
              "again)", file=sys.stderr)
    print(f"{outcome.total} cases: {outcome.skipped} already in {args.out}, {outcome.ran} run "
          f"now ({outcome.failed} failed) in {outcome.seconds:.1f} s")
    if args.report is not None:
        _report(args)
    from linebackend.sweep import case_key

    rows = latest_rows(read_rows(args.out))
    failed = [c.name for c in spec.cases() if rows.get(case_key(c), {}).get("error")]
    if failed:
        print(f"{len(failed)} cases failed (their rows hold the reason; --retry-failed runs "
              f"them again): {', '.join(failed[:5])}{' ...' if len(failed) > 5 else ''}",
              file=sys.stderr)
        return 1
    return 0
