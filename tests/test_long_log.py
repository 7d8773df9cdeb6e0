"""A long log of a scene whose lines leave view and come back: runs to the end (issue: never crash).

1500 frames of the warehouse (3 blocks of pallet racks, the aisles tour with a revisit of every
aisle and a loop closure), 5 % wrong associations, through the command line as a user runs it.
"""

import json
import math
import subprocess
import sys

import pytest

from linebackend.evaluation import evaluate_map
from linebackend.map_io import read_map
from linebackend.segment_log import read_groundtruth, read_segment_log


@pytest.mark.slow
def test_a_1500_frame_warehouse_log_runs_to_the_end(tmp_path):
    log, gt, out = tmp_path / "wh.jsonl.gz", tmp_path / "wh_gt.json", tmp_path / "map.json"
    cli = [sys.executable, "-m", "linebackend.cli"]
    subprocess.run(cli + ["simulate", "--scene", "warehouse", "--frames", "1500", "--seed", "0",
                          "--outlier-rate", "0.05", "--out", str(log), "--gt", str(gt)],
                   check=True, capture_output=True)
    run = subprocess.run(cli + ["refine", str(log), "--out", str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    line_map = read_map(out)
    assert len(line_map.poses) == 1500
    header, frames, _ = read_segment_log(log)
    report = evaluate_map(line_map, read_groundtruth(gt), log=(header, list(frames)))
    assert report.estimable_lines > 100
    assert report.estimable_coverage >= 0.95
    assert report.line_angle_deg_median_estimable < 1.0
    assert report.ate_rmse_m < 0.1
    assert report.wrong_associations_out >= 0.97
    assert math.isfinite(report.line_dist_m_median_estimable)
    stats = json.loads(out.read_text())["stats"]
    assert stats["frames"] == 1500
