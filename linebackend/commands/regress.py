"""``linebackend regress``: run a regression suite, compare with baselines, optionally report."""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from linebackend.errors import LineBackendError
from linebackend.regression import BASELINE_DIR, SUITES, run_case, run_suite


def add_parser(subparsers) -> None:
    """Register the ``regress`` subcommand."""
    parser = subparsers.add_parser(
        "regress", help="run a regression suite on synthetic scenes",
        description="Run a named suite of synthetic cases in worker processes, compare every "
                    "metric with the stored baseline and exit non-zero on any regression or "
                    f"crash. Suites: {', '.join(SUITES)}.")
    parser.add_argument("--suite", default="quick", choices=sorted(SUITES))
    parser.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--report", metavar="DIR", help="write report.md and PNG plots here")
    parser.add_argument("--rrd", action="store_true",
                        help="with --report: also save each case's map as DIR/<case>.rrd")
    parser.add_argument("--update-baselines", action="store_true",
                        help="store this run's metrics as the suite's baselines")
    parser.add_argument("--baseline-dir", type=Path, default=BASELINE_DIR,
                        help=f"folder of the baseline files (default {BASELINE_DIR})")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Translate the arguments, run the suite, print the table; 0 only when all is well."""
    def progress(result) -> None:
        status = "CRASHED" if result.failed else "done"
        print(f"  {result.case.name}: {status} ({result.seconds:.1f} s)", file=sys.stderr)

    runner = run_case
    if args.rrd:
        if not args.report:
            raise LineBackendError("--rrd needs --report DIR (the recordings go there)")
        runner = functools.partial(run_case, rrd_dir=Path(args.report))
    outcome = run_suite(args.suite, jobs=args.jobs, update_baselines=args.update_baselines,
                        baseline_dir=args.baseline_dir, runner=runner, progress=progress)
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
