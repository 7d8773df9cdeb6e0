"""``linebackend evaluate MAP --gt GT [--log LOG] [--json]``: a map against ground truth.

A thin layer over :func:`linebackend.evaluation.evaluate_map` (metrics defined there). With
``--log`` (the segment log the map was made from) it adds the estimable coverage, the accuracy
over the estimable lines and the outlier metrics.
"""

from __future__ import annotations

import argparse
import json

from linebackend.evaluation import EvaluationReport, evaluate_map
from linebackend.map_io import read_map
from linebackend.segment_log import read_groundtruth, read_segment_log

_ROWS = (
    ("poses matched", "poses_matched", "{:d}"),
    ("ATE RMSE [m]", "ate_rmse_m", "{:.4f}"),
    ("RPE translation RMSE [m]", "rpe_translation_rmse_m", "{:.4f}"),
    ("RPE rotation RMSE [deg]", "rpe_rotation_rmse_deg", "{:.3f}"),
    ("line angle median [deg]", "line_angle_deg_median", "{:.3f}"),
    ("line angle p90 [deg]", "line_angle_deg_p90", "{:.3f}"),
    ("line distance median [m]", "line_dist_m_median", "{:.4f}"),
    ("line distance p90 [m]", "line_dist_m_p90", "{:.4f}"),
    ("lines estimated", "lines_estimated", "{:d}"),
    ("lines observed", "lines_observed", "{:d}"),
    ("reprojection RMSE [px]", "reprojection_rmse_px", "{:.3f}"),
    ("endpoint error median [m]", "endpoint_error_m_median", "{:.4f}"),
    ("max extent excess [m]", "max_extent_excess_m", "{:+.3f}"),
)

#: Rows that need the log (``--log``).
_LOG_ROWS = (
    ("estimable lines", "estimable_lines", "{:d}"),
    ("estimable lines mapped", "estimable_mapped", "{:d}"),
    ("estimable coverage", "estimable_coverage", "{:.3f}"),
    ("mapped, not estimable", "mapped_not_estimable", "{:d}"),
    ("  of them flagged weak", "mapped_not_estimable_flagged_weak", "{:d}"),
    ("angle median, estimable [deg]", "line_angle_deg_median_estimable", "{:.3f}"),
    ("dist. median, estimable [m]", "line_dist_m_median_estimable", "{:.4f}"),
    ("endpoint median, estim. [m]", "endpoint_error_m_median_estimable", "{:.4f}"),
    ("wrong associations", "wrong_associations", "{:d}"),
    ("  of them out of the map", "wrong_associations_out", "{:.3f}"),
    ("  separable (off their line)", "wrong_associations_separable", "{:d}"),
    ("  of those out of the map", "separable_wrong_associations_out", "{:.3f}"),
    ("correct observations removed", "correct_observations_removed", "{:.4f}"),
)


def add_parser(subparsers) -> None:
    """Register the ``evaluate`` subcommand."""
    parser = subparsers.add_parser(
        "evaluate", help="compare a map with ground truth (ATE, RPE, line errors)"
    )
    parser.add_argument("map", help="map file (linebackend.map v1)")
    parser.add_argument("--gt", required=True, help="ground truth (linebackend.groundtruth v1)")
    parser.add_argument(
        "--log",
        help="the segment log the map was made from: adds estimable coverage and outlier metrics",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def format_report(report: EvaluationReport, with_log: bool | None = None) -> str:
    """Return the report as an aligned two-column table.

    The log rows are shown when ``with_log`` (default: when the report has them).
    """
    values = report.to_json()
    if with_log is None:
        with_log = values.get("estimable_lines") is not None
    lines = []
    for label, key, fmt in _ROWS + (_LOG_ROWS if with_log else ()):
        value = values[key]
        lines.append(f"{label:<30s} {'n/a' if value is None else fmt.format(value)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Read both files, evaluate, print a table or JSON."""
    line_map = read_map(args.map)
    groundtruth = read_groundtruth(args.gt)
    log = None
    if args.log is not None:
        header, frames, _ = read_segment_log(args.log)
        log = (header, frames)
    report = evaluate_map(line_map, groundtruth, log=log)
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(format_report(report))
    return 0
