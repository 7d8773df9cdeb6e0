"""scripts/point_pipeline.py and scripts/bench_scale.py (issue 12: speed at scale)."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from linebackend.datasets.observation import ObservationConfig
from linebackend.datasets.synthetic import simulate
from linebackend.evaluation import evaluate
from linebackend.segment_log import write_groundtruth, write_segment_log

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def room_log(tmp_path_factory):
    directory = tmp_path_factory.mktemp("room")
    log = simulate("room", frames=20, seed=0, config=ObservationConfig(outlier_rate=0.05))
    log_path, gt_path = directory / "room.jsonl.gz", directory / "room_gt.json"
    write_segment_log(log_path, log.header, log.frames)
    write_groundtruth(gt_path, log.groundtruth)
    return log, log_path, gt_path


def test_point_pipeline_beats_odometry(room_log):
    log, log_path, gt_path = room_log
    point_pipeline = _load("point_pipeline")
    result = point_pipeline.run_point_pipeline(log_path, gt_path)
    assert result["frames"] == 20 and result["updates"] == 20
    associated = sum(int(np.count_nonzero(f.track_ids >= 0)) for f in log.frames)
    assert 0 < result["observations"] <= associated
    assert result["landmarks"] > 50
    assert math.isfinite(result["seconds"]) and result["seconds"] > 0
    poses = result["poses"]
    assert sorted(poses) == list(range(20))
    assert all(np.all(np.isfinite(p.matrix())) for p in poses.values())
    refined = evaluate(poses, {}, log.groundtruth).ate_rmse_m
    odometry = evaluate(result["odometry_poses"], {}, log.groundtruth).ate_rmse_m
    assert refined < odometry, (refined, odometry)
    # seeded: the same run twice gives the same estimate
    again = point_pipeline.run_point_pipeline(log_path, gt_path)
    assert all(np.array_equal(again["poses"][f].matrix(), poses[f].matrix()) for f in poses)


def test_point_pipeline_script_prints_json(room_log):
    _, log_path, gt_path = room_log
    done = subprocess.run([sys.executable, str(SCRIPTS / "point_pipeline.py"), str(log_path),
                           str(gt_path), "--json"], capture_output=True, text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["frames"] == 20 and report["peak_rss_mb"] > 10 and report["seconds"] > 0


@pytest.mark.slow  # ~25 s: two bench runs of two sizes, each a few processes
def test_bench_scale_end_to_end(tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out"
    command = [sys.executable, str(SCRIPTS / "bench_scale.py"), "--frames", "30", "15",
               "--cache", str(cache), "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "| frames | observations |" in done.stdout
    checks = [line for line in done.stdout.splitlines() if line.startswith(("PASS", "FAIL"))]
    assert len(checks) == 2 and "time/frame at 30 frames" in checks[0]
    png = out / "bench_scale.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "bench_scale.json").read_text())
    rows = report["rows"]
    assert [r["frames"] for r in rows] == [15, 30]
    for row in rows:
        assert row["observations"] > 0 and row["refine_failures"] == row["point_failures"] == 0
        assert row["refine_s"] > 0 and row["point_s"] > 0
        assert row["ratio"] == pytest.approx(row["refine_s"] / row["point_s"])
        assert row["refine_peak_rss_mb"] > row["base_rss_mb"] > 10
    assert rows[0]["refine_per_frame_rel"] == 1.0
    assert "| 15 |" in (out / "bench_scale.md").read_text()
    assert len(list(cache.glob("*.jsonl.gz"))) == 2
    # a rerun reuses the cached logs (no "simulated" line)
    again = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "simulated" not in again.stdout and "simulated" in done.stdout
    # --batch: the batch mode measured in the same repeats, its column and its check
    with_batch = subprocess.run(command + ["--frames", "15", "--batch"], capture_output=True,
                                text=True, check=True)
    checks = [line for line in with_batch.stdout.splitlines()
              if line.startswith(("PASS", "FAIL", "SKIP"))]
    assert len(checks) == 3 and "refine --mode batch <= the iSAM2 mode" in checks[2]
    # one size: its per-frame growth against itself is no check (SKIP, not a PASS of 1.00x)
    assert checks[0].startswith("SKIP: refine time/frame growth (one size, 15 frames")
    assert "| batch s | batch / refine |" in with_batch.stdout
    row = json.loads((out / "bench_scale.json").read_text())["rows"][0]
    assert row["batch_failures"] == 0 and row["batch_s"] > 0
    assert row["batch_over_refine"] == pytest.approx(row["batch_s"] / row["refine_s"])
    batch_map = json.loads((out / "runs" / "map_batch_15_0.json").read_text())
    assert batch_map["stats"]["mode"] == "batch"


def test_bench_scale_checks_skip_growth_with_one_size():
    bench = _load("bench_scale")
    row = {"frames": 4000, "refine_per_frame_rel": 1.0, "ratio": 1.59}
    one = bench.checks([row])
    assert one[0]["passed"] is None and math.isnan(one[0]["value"])
    lines = bench.check_lines({"checks": one})
    assert lines[0] == ("SKIP: refine time/frame growth (one size, 4000 frames: nothing to "
                        "compare)")
    assert lines[1] == ("FAIL: refine <= 1.3x the point pipeline at every size (worst: 4000 "
                        "frames) (1.59x)")
    two = bench.checks([{"frames": 500, "refine_per_frame_rel": 1.0, "ratio": 3.2},
                        {**row, "refine_per_frame_rel": 3.35}])
    assert two[0]["passed"] is False and two[0]["value"] == 3.35
    assert bench.check_lines({"checks": two})[0].startswith(
        "FAIL: refine time/frame at 4000 frames <= 1.5x that at 500 (3.35x)")


def test_tree_stats_of_a_known_bayes_tree(tmp_path):
    """scripts/bench_tree.py's clique statistics against a tree whose shape is known."""
    bench_tree = _load("bench_tree")
    import gtsam

    # a chain of 3 poses, batch-eliminated into one clique: frontal 18 dims, no separator
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    values = gtsam.Values()
    for k in range(3):
        values.insert(gtsam.symbol("x", k), gtsam.Pose3())
        if k:
            graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", k - 1), gtsam.symbol("x", k),
                                               gtsam.Pose3(), noise))
    graph.add(gtsam.PriorFactorPose3(gtsam.symbol("x", 0), gtsam.Pose3(), noise))
    # and a point seen from the last pose only (a leaf clique: frontal 3, separator 6)
    graph.add(gtsam.PriorFactorPoint3(gtsam.symbol("l", 0), np.array([0.0, 0.0, 5.0]),
                                      gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    graph.add(gtsam.GenericProjectionFactorCal3_S2(
        np.array([320.0, 240.0]), gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
        gtsam.symbol("x", 2), gtsam.symbol("l", 0), gtsam.Cal3_S2(500, 500, 0, 320, 240)))
    values.insert(gtsam.symbol("l", 0), np.array([0.0, 0.0, 5.0]))
    isam = gtsam.ISAM2()
    isam.update(graph, values)
    path = tmp_path / "tree.dot"
    isam.saveGraph(str(path))
    text = path.read_text()
    cliques = []
    for label in text.split('label="')[1:]:
        frontal, _, separator = label.split('"')[0].partition(":")
        cliques.append((frontal.count(",") + 1, separator.strip()))
    stats = bench_tree.tree_stats(text)
    assert stats["cliques"] == len(cliques) >= 1
    # every variable is frontal in exactly one clique: 3 poses and a point, 21 dimensions
    dims = [(f, s) for f, s in _frontal_separator_dims(text)]
    assert sum(f for f, _ in dims) == 21
    assert stats["max_sep_dim"] == max(s for _, s in dims)
    assert stats["sep_mb"] == pytest.approx(sum(s * s for _, s in dims) * 8 / 2**20)
    assert stats["cond_mb"] == pytest.approx(sum(f * (f + s) for f, s in dims) * 8 / 2**20)
    assert bench_tree.tree_stats("digraph G{\n}")["cliques"] == 0


def _frontal_separator_dims(dot_text: str) -> list[tuple[int, int]]:
    """Independent reading of saveGraph labels: keys like 'x2', 'l0'; ':' before the separator."""
    out = []
    size = {"x": 6, "l": 3}
    for label in dot_text.split('label="')[1:]:
        body = label.split('"')[0]
        frontal, _, separator = body.partition(":")
        f = sum(size[k.strip()[0]] for k in frontal.split(",") if k.strip())
        s = sum(size[k.strip()[0]] for k in separator.split(",") if k.strip())
        out.append((f, s))
    return out
