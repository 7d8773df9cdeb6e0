"""``linebackend evaluate MAP --gt GT [--json]``: accuracy of a map against ground truth.

A thin layer over :func:`linebackend.evaluation.evaluate_map` (metrics defined there).
"""

from __future__ import annotations

import argparse
import json

from linebackend.evaluation import EvaluationReport, evaluate_map
from linebackend.map_io import read_map
from linebackend.segment_log import read_groundtruth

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
)


def add_parser(subparsers) -> None:
    """Register the ``evaluate`` subcommand."""
    parser = subparsers.add_parser(
        "evaluate", help="compare a map with ground truth (ATE, RPE, line errors)"
    )
    parser.add_argument("map", help="map file (linebackend.map v1)")
    parser.add_argument("--gt", required=True, help="ground truth (linebackend.groundtruth v1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def format_report(report: EvaluationReport) -> str:
    """Return the report as an aligned two-column table."""
    values = report.to_json()
    lines = []
    for label, key, fmt in _ROWS:
        value = values[key]
        lines.append(f"{label:<28s} {'n/a' if value is None else fmt.format(value)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Read both files, evaluate, print a table or JSON."""
    line_map = read_map(args.map)
    groundtruth = read_groundtruth(args.gt)
    report = evaluate_map(line_map, groundtruth)
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(format_report(report))
    return 0
