"""Regression harness: baselines, one-sided tolerances, crash isolation, the report."""

from __future__ import annotations

import json
import math
import os

import pytest

from linebackend import regression
from linebackend.regression import (
    METRIC_TOLERANCES,
    CaseResult,
    Direction,
    RegressionCase,
    Tolerance,
    compare,
    read_baselines,
    run_cases,
    write_baselines,
)
from linebackend.regression_report import write_report

GOOD = {"ate_rmse_m": 0.01, "line_angle_deg_median": 0.1, "line_dist_m_median": 0.01,
        "reprojection_rmse_px": 1.0, "lines_estimated_fraction": 0.9}


def fake_runner(case: RegressionCase) -> CaseResult:
    """Metrics scaled by the case's seed; seed 13 raises, seed 66 kills its process."""
    if case.seed == 13:
        raise RuntimeError("deliberate failure")
    if case.seed == 66:
        os._exit(3)  # a crash no Python handler sees
    factor = 1.0 + case.seed / 10
    metrics = {k: v * factor if k != "lines_estimated_fraction" else v / factor
               for k, v in GOOD.items()}
    return CaseResult(case, metrics=metrics, series={"update_seconds": [0.01, 0.02]})


def test_tolerance_is_one_sided():
    lower = Tolerance(Direction.LOWER_IS_BETTER, relative=0.1, absolute=0.0)
    assert not lower.regressed(1.09, 1.0) and lower.regressed(1.11, 1.0)
    assert not lower.regressed(0.1, 1.0)  # better is never a regression
    higher = Tolerance(Direction.HIGHER_IS_BETTER, relative=0.1, absolute=0.0)
    assert higher.regressed(0.89, 1.0) and not higher.regressed(5.0, 1.0)
    assert lower.regressed(math.nan, 1.0)


def test_crashing_cases_fail_alone_and_the_others_still_run():
    cases = [RegressionCase("a", seed=0), RegressionCase("raises", seed=13),
             RegressionCase("dies", seed=66), RegressionCase("b", seed=1)]
    results = run_cases(cases, jobs=2, runner=fake_runner)
    assert [r.case.name for r in results] == ["a", "raises", "dies", "b"]
    assert not results[0].failed and not results[3].failed
    assert "deliberate failure" in results[1].error and "Traceback" in results[1].error
    assert "exit code 3" in results[2].error


def test_baselines_round_trip_and_detect_a_regression(tmp_path):
    path = tmp_path / "suite.json"
    base = [fake_runner(RegressionCase("a", seed=0)), fake_runner(RegressionCase("b", seed=0))]
    write_baselines(path, "suite", base)
    stored = read_baselines(path)
    assert stored["a"] == base[0].metrics
    # same numbers: no regression; 50 % worse ATE on "b": regression of exactly that metric
    assert not any(c.regressed for c in compare(base, stored))
    worse = CaseResult(RegressionCase("b"), metrics={**base[1].metrics, "ate_rmse_m": 0.015})
    flagged = [(c.case, c.metric) for c in compare([base[0], worse], stored) if c.regressed]
    assert flagged == [("b", "ate_rmse_m")]
    assert set(json.loads(path.read_text())["tolerances"]) == set(METRIC_TOLERANCES)


def test_a_case_tolerance_widens_that_case_and_metric_only():
    """corridor_noise_free's line distance flips between 1.5 and 3.3 mm on 1e-15 perturbations:
    3.3 mm against a 1.44 mm baseline passes there, fails in any other case and metric."""
    baseline = {**GOOD, "line_dist_m_median": 0.00144, "ate_rmse_m": 0.00144}
    worse = {**GOOD, "line_dist_m_median": 0.0033, "ate_rmse_m": 0.0033}
    results = [CaseResult(RegressionCase(name), metrics=worse)
               for name in ("corridor_noise_free", "room_noise_free")]
    stored = {"corridor_noise_free": baseline, "room_noise_free": baseline}
    flagged = [(c.case, c.metric) for c in compare(results, stored) if c.regressed]
    assert flagged == [("corridor_noise_free", "ate_rmse_m"), ("room_noise_free", "ate_rmse_m"),
                       ("room_noise_free", "line_dist_m_median")]


def test_report_lists_crashes_and_draws_plots(tmp_path):
    pytest.importorskip("matplotlib")
    cases = [RegressionCase("room_pixel_sigma=0.5", seed=0),
             RegressionCase("room_pixel_sigma=1.0", seed=2), RegressionCase("boom", seed=13)]
    results = [fake_runner(c) if c.seed != 13 else CaseResult(c, error="Traceback: boom")
               for c in cases]
    for r in results[:2]:
        r.series.update(true_lines=[[[0, 0, 0], [1, 0, 0]]], estimated_lines=[[[0, 0.1, 0],
                        [1, 0.1, 0]]], true_xy=[[0, 0], [1, 1]], estimated_xy=[[0, 0], [1, 1.1]])
    outcome = regression.SuiteOutcome("t", results, compare(results, {}), tmp_path / "b.json")
    report = write_report(outcome, tmp_path / "report")
    text = report.read_text()
    assert "Crashed: boom" in text and "Traceback: boom" in text and "FAIL" in text
    for name in ("error_vs_pixel_sigma.png", "isam2_latency.png", "top_room_pixel_sigma=0.5.png"):
        png = tmp_path / "report" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in text


def test_suites_cover_what_the_full_suite_promises():
    full = regression.SUITES["full"]()
    assert {c.scene for c in full} >= {"corridor", "room", "street", "clutter"}
    assert {c.pixel_sigma for c in full if not c.noise_free} >= {0.5, 1.0, 2.0}
    assert any(c.noise_free for c in full)
    assert {c.outlier_rate for c in full} >= {0.0, 0.05, 0.15}
    assert any(c.trajectory == "forward" for c in full)
    assert {c.observations for c in full} == set(regression.ObservationKind)
    assert {c.mode for c in full} == {"isam2", "batch"}
    assert any(c.pose_guesses == "dead_reckoning" for c in full)  # logs without odometry
    assert len({c.name for c in full}) == len(full)


@pytest.mark.slow
def test_quick_suite_passes_against_the_stored_baselines(tmp_path):
    """The real quick suite (simulate → refine → evaluate in worker processes) against the
    baselines committed in linebackend/baselines/quick.json."""
    outcome = regression.run_suite("quick", jobs=2)
    assert not outcome.failures, [r.error for r in outcome.failures]
    assert all(c.baseline is not None for c in outcome.comparisons), "baselines missing"
    assert not outcome.regressions, regression.format_table(outcome)


def test_regress_command_writes_report_and_recordings(tmp_path, capsys):
    """The CLI on a one-case suite: table, report, per-case .rrd, exit 1 without baselines."""
    from linebackend.cli import main

    regression.SUITES["tiny"] = lambda: [RegressionCase("tiny_room", frames=8)]
    try:
        code = main(["regress", "--suite", "tiny", "--report", str(tmp_path / "r"), "--rrd",
                     "--baseline-dir", str(tmp_path / "b")])
        assert code == 1  # no baseline yet
        assert "no baseline" in capsys.readouterr().out
        assert (tmp_path / "r" / "tiny_room.rrd").stat().st_size > 0
        assert main(["regress", "--suite", "tiny", "--update-baselines",
                     "--baseline-dir", str(tmp_path / "b")]) == 0
        assert main(["regress", "--suite", "tiny", "--baseline-dir", str(tmp_path / "b")]) == 0
    finally:
        del regression.SUITES["tiny"]


def test_metric_without_value_round_trips_and_median_ignores_it(tmp_path):
    """A case whose lines all fail to initialise has no line errors: NaN, stored as null."""
    result = CaseResult(RegressionCase("empty"),
                        metrics={**GOOD, "line_angle_deg_median": math.nan})
    path = tmp_path / "b.json"
    write_baselines(path, "s", [result])
    stored_json = json.loads(path.read_text())["cases"]["empty"]["metrics"]
    assert stored_json["line_angle_deg_median"] is None
    stored = read_baselines(path)
    assert math.isnan(stored["empty"]["line_angle_deg_median"])
    assert not any(c.regressed for c in compare([result], stored))  # NaN vs NaN: unchanged
    later = CaseResult(RegressionCase("empty"), metrics=GOOD)
    assert not any(c.regressed for c in compare([later], stored))
    assert regression._median([math.nan, 2.0, 4.0]) == 3.0
    assert math.isnan(regression._median([math.nan]))


def test_a_case_without_odometry_simulates_pose_guesses_only():
    from linebackend.datasets.synthetic import simulate

    case = regression.RegressionCase("dr", frames=5, pose_guesses="dead_reckoning")
    assert case.to_json()["pose_guesses"] == "dead_reckoning"
    assert "pose_guesses" not in regression.RegressionCase("odo").to_json()  # former JSON kept
    log = simulate(case.scene, frames=case.frames, seed=0, pose_guesses=case.pose_guesses)
    assert all(f.previous_T_current is None for f in log.frames)
