"""``linebackend regress``: run a regression suite, compare with baselines, optionally report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from linebackend.errors import LineBackendError
from linebackend.executors import add_executor_arguments, make_executor
from linebackend.regression import BASELINE_DIR, SUITES, run_suite


def add_parser(subparsers) -> None:
    """Register the ``regress`` subcommand."""
    parser = subparsers.add_parser(
        "regress", help="run a regression suite on synthetic scenes",
        description="Run a named suite of synthetic cases (every seed of every case in a "
                    "process of its own, locally or on a Dask cluster), compare every metric "
                    "with the stored baseline and exit non-zero on any regression or crash. "
                    f"Suites: {', '.join(SUITES)}.")
    parser.add_argument("--suite", default="quick", choices=sorted(SUITES))
    add_executor_arguments(parser)
    parser.add_argument("--report", metavar="DIR", help="write report.md and PNG plots here")
    parser.add_argument("--rrd", action="store_true",
                        help="with --report: also save each case's map as DIR/<case>.rrd")
    parser.add_argument("--update-baselines", action="store_true",
                        help="store this run's metrics as the suite's baselines (medians "
                             "over the seeds, tolerances from their scatter)")
    parser.add_argument("--baseline-dir", type=Path, default=BASELINE_DIR,
                        help=f"folder of the baseline files (default {BASELINE_DIR})")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Translate the arguments, run the suite, print the table; 0 only when all is well."""
    total = sum(max(1, case.repeats) for case in SUITES[args.suite]())
    done = 0

    def progress(result) -> None:
        nonlocal done
        done += 1
        status = "CRASHED" if result.failed else "done"
        print(f"  [{done}/{total}] {result.case.name} seed {result.case.seed}: {status} "
              f"({result.seconds:.1f} s)", file=sys.stderr, flush=True)

    if args.rrd and not args.report:
        raise LineBackendError("--rrd needs --report DIR (the recordings go there)")
    rrd_dir = Path(args.report) if args.rrd else None
    with make_executor(args.executor, args.scheduler, args.jobs) as executor:
        print(executor.describe(), file=sys.stderr, flush=True)
        outcome = run_suite(args.suite, jobs=args.jobs, update_baselines=args.update_baselines,
                            baseline_dir=args.baseline_dir, progress=progress,
                            executor=executor, rrd_dir=rrd_dir)
    from linebackend.regression import format_table

    print(format_table(outcome))
    if args.report:
        from linebackend.regression_report import write_report

        print(f"report: {write_report(outcome, args.report)}")
    for result in outcome.failures:
        print(f"\n{result.case.name} crashed:\n{result.error}", file=sys.stderr)
    if args.update_baselines:
        print(f"baselines written to {outcome.baseline_path}")
    missing = sorted({c.case for c in outcome.comparisons if c.baseline is None})
    if missing:
        print(f"no baseline for: {', '.join(missing)} (run with --update-baselines)",
              file=sys.stderr)
    print("PASS" if outcome.ok else "FAIL")
    return 0 if outcome.ok else 1
