"""Baselines from the seed scatter: seeds run as separate tasks and merge to run_case's medians,
baseline files of version 2 store per case and metric a tolerance from the scatter, version 1
files still read."""

from __future__ import annotations

import json
import math

import pytest

from linebackend import regression
from linebackend.cli import main
from linebackend.regression import (
    BASELINE_DIR,
    CASE_TOLERANCES,
    METRIC_TOLERANCES,
    CaseResult,
    Direction,
    RegressionCase,
    Tolerance,
    compare,
    effective_tolerance,
    merge_seeds,
    read_baseline_tolerances,
    read_baselines,
    run_case,
    run_cases,
    scatter_tolerance,
    seed_scatter,
    split_seeds,
)

#: per seed: ATE 0.010 .. 0.014 (p10 0.0104, p90 0.0136), angle constant
SEED_ATE = [0.012, 0.010, 0.014, 0.011, 0.013]


def seed_runner(case: RegressionCase, rrd_dir=None) -> CaseResult:
    """Metrics that vary by seed as SEED_ATE (seeds 0..4); writes a marker file with rrd_dir."""
    if rrd_dir is not None:
        rrd_dir.mkdir(parents=True, exist_ok=True)
        (rrd_dir / f"{case.name}.seed{case.seed}.rrd").write_text("x")
    metrics = {name: 1.0 for name in METRIC_TOLERANCES}
    metrics.update(ate_rmse_m=SEED_ATE[case.seed % 5], line_angle_deg_median=0.5,
                   lines_estimated_fraction=0.5)
    return CaseResult(case, metrics=metrics, series={"seed": case.seed})


def test_scatter_rule():
    assert seed_scatter([0.012, 0.010, 0.014, 0.011, 0.013]) == pytest.approx((0.0104, 0.0136))
    assert seed_scatter([1.0, math.nan]) is None  # fewer than two finite values
    # wide scatter: k (p90 - p10) = 0.0032 beats the default 0.25 * 0.012 + 1e-4 = 0.0031
    tolerance, source = scatter_tolerance("c", "ate_rmse_m", 0.012, SEED_ATE)
    assert source == "scatter"
    assert (tolerance.relative, tolerance.absolute) == (0.0, pytest.approx(0.0032))
    # narrow scatter: the default stays
    assert scatter_tolerance("c", "ate_rmse_m", 0.012, [0.012, 0.0121, 0.0119]) == (
        METRIC_TOLERANCES["ate_rmse_m"], "default")
    # a hand-set exception wins where it is the widest
    wide = CASE_TOLERANCES["corridor_noise_free"]["line_dist_m_median"]
    assert scatter_tolerance("corridor_noise_free", "line_dist_m_median", 0.0015,
                             [0.0014, 0.0015, 0.0016]) == (wide, "case")
    assert scatter_tolerance("c", "ate_rmse_m", math.nan, SEED_ATE)[1] == "default"


def test_merging_the_seeds_gives_run_cases_medians():
    """A suite case with three seeds: run as one run_case call (seeds in one process, as the
    suite did) and as three single-seed tasks merged: the same metrics."""
    case = RegressionCase("tiny", scene="room", frames=8, scene_size=40, repeats=3, seed=4)
    seeds = split_seeds(case)
    assert [(c.seed, c.repeats, c.name) for c in seeds] == [(4, 1, "tiny"), (5, 1, "tiny"),
                                                           (6, 1, "tiny")]
    merged = merge_seeds(case, run_cases(seeds, jobs=2))
    whole = run_case(case)
    assert merged.metrics.keys() == whole.metrics.keys()
    for name, value in whole.metrics.items():
        assert value == merged.metrics[name] or (math.isnan(value)
                                                  and math.isnan(merged.metrics[name])), name
    assert len(merged.seed_metrics) == 3 and merged.case is case


def test_a_failed_seed_fails_the_case():
    case = RegressionCase("c", repeats=2)
    merged = merge_seeds(case, [CaseResult(RegressionCase("c", seed=0), metrics={"a": 1.0}),
                                CaseResult(RegressionCase("c", seed=1), error="boom")])
    assert merged.failed and "seed 1: boom" in merged.error


def fake_suite():
    return [RegressionCase("scattered", repeats=5), RegressionCase("corridor_noise_free",
                                                                  repeats=5)]


@pytest.fixture
def suite(monkeypatch):
    monkeypatch.setitem(regression.SUITES, "scatter_test", fake_suite)
    return "scatter_test"


def test_update_baselines_writes_version_2_with_seed_scatter(tmp_path, suite):
    outcome = regression.run_suite(suite, jobs=2, update_baselines=True, baseline_dir=tmp_path,
                                   runner=seed_runner)
    assert outcome.ok, regression.format_table(outcome)
    document = json.loads((tmp_path / f"{suite}.json").read_text())
    assert document["version"] == 2 and "k·(p90 − p10)" in document["tolerance_rule"]["text"]
    entry = document["cases"]["scattered"]
    assert entry["seeds"] == [0, 1, 2, 3, 4]
    assert entry["seed_metrics"]["ate_rmse_m"] == SEED_ATE
    assert entry["metrics"]["ate_rmse_m"] == 0.012  # the median
    ate = entry["tolerances"]["ate_rmse_m"]
    assert ate["source"] == "scatter" and ate["absolute"] == pytest.approx(0.0032)
    assert (ate["p10"], ate["p90"]) == (pytest.approx(0.0104), pytest.approx(0.0136))
    assert entry["tolerances"]["line_angle_deg_median"]["source"] == "default"
    exception = document["cases"]["corridor_noise_free"]["tolerances"]["line_dist_m_median"]
    assert exception["source"] == "case" and "bimodal" in exception["reason"]
    assert "bimodal" in document["case_tolerances"]["corridor_noise_free"][
        "line_dist_m_median"]["reason"]
    # read back: values, and the stored tolerance decides the comparison
    path = tmp_path / f"{suite}.json"
    assert read_baselines(path)["scattered"]["ate_rmse_m"] == 0.012
    stored = read_baseline_tolerances(path)
    assert stored["scattered"]["ate_rmse_m"].absolute == pytest.approx(0.0032)
    # ATE 0.0152: within the scatter slack (0.012 + 0.0032), over the default (0.012 + 0.0031)
    later = CaseResult(RegressionCase("scattered"),
                       metrics={**outcome.results[0].metrics, "ate_rmse_m": 0.01515})
    assert not any(c.regressed for c in compare([later], read_baselines(path), stored))
    assert [c.metric for c in compare([later], read_baselines(path)) if c.regressed] == [
        "ate_rmse_m"]
    worse = CaseResult(RegressionCase("scattered"),
                       metrics={**outcome.results[0].metrics, "ate_rmse_m": 0.0153})
    assert [c.metric for c in compare([worse], read_baselines(path), stored)
            if c.regressed] == ["ate_rmse_m"]


def test_regress_update_baselines_command_writes_the_new_format(tmp_path, suite, monkeypatch):
    """What the integrator runs (`linebackend regress --suite full --update-baselines`), on a
    small suite: version 2, every seed of every case, then the same command passes."""
    defaults = regression.run_suite.__defaults__  # the command runs the default runner
    monkeypatch.setattr(regression.run_suite, "__defaults__", tuple(
        seed_runner if d is regression.run_case else d for d in defaults))
    assert main(["regress", "--suite", suite, "--update-baselines", "--jobs", "2",
                 "--baseline-dir", str(tmp_path)]) == 0
    document = json.loads((tmp_path / f"{suite}.json").read_text())
    assert document["version"] == 2
    assert all(len(e["seeds"]) == 5 for e in document["cases"].values())
    assert main(["regress", "--suite", suite, "--baseline-dir", str(tmp_path)]) == 0


def test_rrd_recording_only_for_the_first_seed(tmp_path, suite):
    regression.run_suite(suite, jobs=2, baseline_dir=tmp_path, runner=seed_runner,
                         rrd_dir=tmp_path / "rrd")
    assert sorted(p.name for p in (tmp_path / "rrd").iterdir()) == [
        "corridor_noise_free.seed0.rrd", "scattered.seed0.rrd"]


def test_old_format_baselines_still_read(tmp_path):
    old = tmp_path / "v1.json"
    old.write_text(json.dumps({"format": "linebackend.baselines", "version": 1, "suite": "s",
                               "cases": {"a": {"case": {}, "metrics": {"ate_rmse_m": 0.01,
                                                                       "line_dist_m_median":
                                                                       None}}}}))
    values = read_baselines(old)
    assert values["a"]["ate_rmse_m"] == 0.01 and math.isnan(values["a"]["line_dist_m_median"])
    assert read_baseline_tolerances(old) == {}
    result = CaseResult(RegressionCase("a"), metrics={"ate_rmse_m": 0.0126})
    assert not compare([result], values, {})[0].regressed  # default: 0.01 * 1.25 + 1e-4
    # the committed baselines (whichever version they are now) read too
    for suite in ("quick", "full"):
        assert read_baselines(BASELINE_DIR / f"{suite}.json")
        read_baseline_tolerances(BASELINE_DIR / f"{suite}.json")
    future = tmp_path / "v3.json"
    future.write_text(json.dumps({"format": "linebackend.baselines", "version": 3, "cases": {}}))
    with pytest.raises(regression.LineBackendError, match="version 1 or 2"):
        read_baselines(future)


def test_effective_tolerance_is_the_widest():
    stored = Tolerance(Direction.LOWER_IS_BETTER, 0.0, 0.5)
    assert effective_tolerance("c", "ate_rmse_m", 0.01, stored) is stored
    assert effective_tolerance("c", "ate_rmse_m", 0.01, Tolerance(
        Direction.LOWER_IS_BETTER, 0.0, 1e-9)) is METRIC_TOLERANCES["ate_rmse_m"]
    assert effective_tolerance("c", "ate_rmse_m", None, stored) is METRIC_TOLERANCES[
        "ate_rmse_m"]


def test_the_full_suite_takes_at_least_five_seeds_per_case():
    assert regression.FULL_SUITE_SEEDS >= 5
    assert all(case.repeats >= 5 for case in regression.SUITES["full"]())
