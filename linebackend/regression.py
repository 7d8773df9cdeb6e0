"""Regression runs on synthetic scenes: named suites of cases, baselines, a table and a report.

A :class:`RegressionCase` fixes everything that decides a result — scene, trajectory, frames,
observation model, seed and backend mode — so its metrics are reproducible. :func:`run_suite`
runs every seed of every case of a suite as a task of its own on an executor
(:mod:`linebackend.executors`: local worker processes, at most ``jobs`` at a time, or a Dask
cluster; each task in a process of its own, so a case that crashes, even in C++, is a failure
of that case alone, reported with its traceback or exit signal), takes the medians over the
seeds and compares every metric with the stored baseline.

Baselines (``linebackend/baselines/<suite>.json``) are produced by the code and changed only by
``update_baselines=True`` (``linebackend regress --update-baselines``); the change is a diff of
that file. Each metric has a one-sided tolerance: a regression is a result *worse* than
``baseline`` by more than the slack; a better result passes (and is shown, so one can decide to
move the baseline). The slack (:data:`TOLERANCE_RULE`, stored per case and metric in baseline
files of version 2) is the widest of the metric's default (:data:`METRIC_TOLERANCES`,
``relative·|baseline| + absolute``), ``k·(p90 − p10)`` of the case's per-seed values, and a
hand-set exception (:data:`CASE_TOLERANCES`, each with its measured reason in
:data:`CASE_TOLERANCE_REASONS`). Version 1 files (values only) still read, with the defaults
and exceptions.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any

from linebackend.atomic_io import atomic_write_text
from linebackend.errors import LineBackendError

#: Folder of the stored baselines (package data, ``linebackend/baselines/`` in the repository).
BASELINE_DIR = Path(__file__).resolve().parent / "baselines"


class Direction(Enum):
    """Which way a metric gets worse."""

    LOWER_IS_BETTER = "lower"
    HIGHER_IS_BETTER = "higher"


@dataclass(frozen=True)
class Tolerance:
    """One-sided tolerance of a metric: worse by more than ``relative·|b| + absolute`` fails."""

    direction: Direction
    relative: float
    absolute: float

    def regressed(self, value: float, baseline: float) -> bool:
        """Whether ``value`` is worse than ``baseline`` beyond the tolerance (NaN: regressed)."""
        if math.isnan(value):
            return not math.isnan(baseline)
        slack = self.relative * abs(baseline) + self.absolute
        if self.direction is Direction.LOWER_IS_BETTER:
            return value > baseline + slack
        return value < baseline - slack


#: The metrics compared with the baselines and their tolerances. Seeded cases are exactly
#: reproducible on one machine; the slack covers other BLAS builds and processors.
METRIC_TOLERANCES: dict[str, Tolerance] = {
    "ate_rmse_m": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-4),
    "line_angle_deg_median": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-3),
    "line_dist_m_median": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-4),
    "reprojection_rmse_px": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 0.05),
    "lines_estimated_fraction": Tolerance(Direction.HIGHER_IS_BETTER, 0.05, 0.01),
    # against the lines the log determines (linebackend.estimability; NaN-valued metrics, e.g.
    # wrong_associations_out of a case without wrong associations, compare equal to NaN)
    "estimable_coverage": Tolerance(Direction.HIGHER_IS_BETTER, 0.05, 0.01),
    "line_angle_deg_median_estimable": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-3),
    "line_dist_m_median_estimable": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-4),
    "endpoint_error_m_median_estimable": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 1e-3),
    "mapped_not_estimable": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 3.0),
    "max_extent_excess_m": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 0.05),
    "wrong_associations_out": Tolerance(Direction.HIGHER_IS_BETTER, 0.05, 0.02),
    "correct_observations_removed": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 0.005),
}

#: Wider tolerances of single cases, each with the measurement behind it.
#: corridor_noise_free: its line distance median is bimodal, 1.4-1.6 mm or 3.0-3.3 mm, flipped by
#: relative perturbations of 1e-15 of the residuals (other BLAS builds, reordered floating point)
#: while ATE and lines estimated stay equal to 6 digits: exact segments make the image factors
#: stiff against the noisy odometry, and where the optimiser stops along the weak scale direction
#: decides a knife-edge. The slack covers both modes.
CASE_TOLERANCES: dict[str, dict[str, Tolerance]] = {
    "corridor_noise_free": {
        "line_dist_m_median": Tolerance(Direction.LOWER_IS_BETTER, 0.25, 3e-3),
    },
}


def tolerance_of(case: str, metric: str) -> Tolerance:
    """Return the tolerance of ``metric`` in ``case`` (:data:`CASE_TOLERANCES`, else default)."""
    return CASE_TOLERANCES.get(case, {}).get(metric, METRIC_TOLERANCES[metric])


class ObservationKind(Enum):
    """How a case's segments are made."""

    ANALYTIC = "analytic"
    RENDER = "render"


@dataclass(frozen=True)
class RegressionCase:
    """One reproducible run: scene, trajectory, observation model, seed and backend mode."""

    name: str
    scene: str = "room"
    trajectory: str | None = None
    frames: int = 40
    pixel_sigma: float = 1.0
    outlier_rate: float = 0.0
    observations: ObservationKind = ObservationKind.ANALYTIC
    noise_free: bool = False
    seed: int = 0
    #: metrics are medians over the seeds ``seed, seed + 1, …, seed + repeats − 1``
    repeats: int = 1
    mode: str = "isam2"
    scene_size: int | None = None
    #: further ``ObservationConfig`` fields as ``(name, value)`` pairs, e.g. ``(("miss_rate",
    #: 0.2),)``; applied last (``linebackend sweep`` grids over them)
    observation_overrides: tuple[tuple[str, Any], ...] = ()
    #: how the log gives its poses: ``odometry`` (with dead-reckoned guesses), or the guesses
    #: alone, ``dead_reckoning`` or ``independent`` (``simulate(pose_guesses=...)``)
    pose_guesses: str = "odometry"

    def to_json(self) -> dict[str, Any]:
        """Return the case as JSON (observation kind by value; overrides as an object, if any)."""
        out = asdict(self)
        out["observations"] = self.observations.value
        out.pop("observation_overrides")
        if self.observation_overrides:
            out["observation_overrides"] = dict(self.observation_overrides)
        if self.pose_guesses == "odometry":  # the default: cases keep their former JSON
            out.pop("pose_guesses")
        return out


def _sweep(prefix: str, base: RegressionCase, **axes: Sequence[Any]) -> list[RegressionCase]:
    ((axis, values),) = axes.items()
    return [replace(base, name=f"{prefix}_{axis}={value}", **{axis: value}) for value in values]


#: Seeds per case of the full suite (metrics are their medians; their scatter sets the
#: tolerances, :data:`TOLERANCE_RULE`).
FULL_SUITE_SEEDS = 5


def _full_suite() -> list[RegressionCase]:
    cases = [
        RegressionCase("corridor_noise_free", scene="corridor", noise_free=True),
        RegressionCase("room_noise_free", scene="room", noise_free=True),
        RegressionCase("street_sigma1", scene="street"),
        RegressionCase("clutter_sigma1", scene="clutter"),
        RegressionCase("room_lawnmower", scene="room", trajectory="lawnmower"),
        RegressionCase("room_sweep", scene="room", trajectory="sweep"),
        RegressionCase("corridor_forward_degenerate", scene="corridor", trajectory="forward"),
        RegressionCase("room_render_lsd", scene="room", frames=25,
                       observations=ObservationKind.RENDER),
        RegressionCase("room_batch", scene="room", mode="batch"),
        RegressionCase("corridor_batch_outliers5", scene="corridor", mode="batch",
                       outlier_rate=0.05),
        # pose guesses without odometry (dead reckoning): relative constraints between guesses
        RegressionCase("room_dead_reckoning", scene="room", frames=60, outlier_rate=0.05,
                       pose_guesses="dead_reckoning"),
    ]
    cases += _sweep("room", RegressionCase("room"), pixel_sigma=(0.5, 1.0, 2.0))
    cases += _sweep("room", RegressionCase("room"), outlier_rate=(0.0, 0.05, 0.15))
    cases += _sweep("corridor", RegressionCase("corridor", scene="corridor"),
                    outlier_rate=(0.0, 0.05, 0.15))
    return [replace(case, repeats=FULL_SUITE_SEEDS) for case in cases]


#: Named suites. ``quick`` (one seed per case) is part of the test suite; ``full`` (medians over
#: five seeds per case) covers every scene type, noise-free and σ = 0.5, 1, 2 px, 0/5/15 % wrong
#: associations, forward motion, LSD on rendered frames, iSAM2 and batch.
SUITES: dict[str, Callable[[], list[RegressionCase]]] = {
    "quick": lambda: [
        RegressionCase("room_noise_free_quick", frames=15, noise_free=True),
        RegressionCase("room_outliers5_quick", frames=20, outlier_rate=0.05),
        RegressionCase("corridor_batch_quick", scene="corridor", frames=20, mode="batch"),
    ],
    "full": _full_suite,
}


@dataclass
class CaseResult:
    """What one case produced: metrics, series for the report, or the failure."""

    case: RegressionCase
    metrics: dict[str, float] = field(default_factory=dict)
    series: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    seconds: float = 0.0
    #: the metrics of each seed (in seed order) that ``metrics`` are the medians of, when the
    #: suite ran its seeds one by one (:func:`run_suite`); their scatter sets the tolerances
    seed_metrics: list[dict[str, float]] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        """Whether the case crashed or raised."""
        return self.error is not None


@dataclass(frozen=True)
class MetricComparison:
    """One metric of one case against its baseline."""

    case: str
    metric: str
    value: float
    baseline: float | None
    regressed: bool


@dataclass
class SuiteOutcome:
    """Results, comparisons and the verdict of one suite run."""

    suite: str
    results: list[CaseResult]
    comparisons: list[MetricComparison]
    baseline_path: Path
    baselines_updated: bool = False

    @property
    def regressions(self) -> list[MetricComparison]:
        """The comparisons that regressed."""
        return [c for c in self.comparisons if c.regressed]

    @property
    def failures(self) -> list[CaseResult]:
        """The cases that crashed."""
        return [r for r in self.results if r.failed]

    @property
    def ok(self) -> bool:
        """No crash, no regression, and a baseline for every case."""
        missing = any(c.baseline is None for c in self.comparisons)
        return not self.failures and not self.regressions and not missing


# -- running one case ------------------------------------------------------------------------------

def _number(value: Any) -> float:
    """Return a metric as a float; ``None`` (JSON's "no value") becomes NaN."""
    return math.nan if value is None else float(value)


def _median(values: list[float]) -> float:
    """Median of the finite values; NaN when there is none."""
    finite = [v for v in values if math.isfinite(v)]
    return float(statistics.median(finite)) if finite else math.nan


#: Metrics of :func:`linebackend.evaluation.evaluate_map` with the log, taken as they are.
_LOG_METRICS = (
    "estimable_coverage",
    "line_angle_deg_median_estimable",
    "line_dist_m_median_estimable",
    "endpoint_error_m_median_estimable",
    "mapped_not_estimable",
    "max_extent_excess_m",
    "wrong_associations_out",
    "separable_wrong_associations_out",
    "correct_observations_removed",
    "mapped_not_estimable_flagged_weak",
)


def run_case(case: RegressionCase, rrd_dir: Path | None = None) -> CaseResult:
    """Simulate, refine and evaluate one case in this process.

    With ``rrd_dir``, the refined map is also saved as the Rerun recording
    ``<rrd_dir>/<case name>.rrd`` (lines coloured by their error to the truth).
    """
    from linebackend.datasets.synthetic import ObservationConfig, ObservationMode, simulate
    from linebackend.evaluation import evaluate_map
    from linebackend.pipeline import Mode, RefineConfig, refine_frames

    start = time.perf_counter()
    if case.noise_free:  # exact segments, noisy odometry (so there is something to refine)
        config = ObservationConfig.noise_free(odometry_sigma=ObservationConfig().odometry_sigma)
    else:
        config = ObservationConfig(pixel_sigma=case.pixel_sigma, outlier_rate=case.outlier_rate)
    if case.observations is ObservationKind.RENDER:
        config = replace(config, mode=ObservationMode.RENDER)
    if case.observation_overrides:
        config = replace(config, **dict(case.observation_overrides))
    per_seed: list[dict[str, float]] = []
    series: dict[str, Any] = {}
    for seed in range(case.seed, case.seed + case.repeats):
        log = simulate(case.scene, case.trajectory, frames=case.frames, seed=seed,
                       config=config, scene_size=case.scene_size,
                       pose_guesses=case.pose_guesses)
        result = refine_frames(log.header, log.frames, RefineConfig(mode=Mode(case.mode)))
        report_json = evaluate_map(result.line_map, log.groundtruth,
                                   log=(log.header, log.frames)).to_json()
        observed = max(report_json.get("lines_observed", 0), 1)
        per_seed.append({  # a metric without a value (no line estimated) is NaN
            "ate_rmse_m": _number(report_json["ate_rmse_m"]),
            "line_angle_deg_median": _number(report_json["line_angle_deg_median"]),
            "line_dist_m_median": _number(report_json["line_dist_m_median"]),
            "reprojection_rmse_px": _number(result.stats.reprojection_rmse_px),
            "lines_estimated_fraction": float(report_json["lines_estimated"]) / observed,
            **{name: _number(report_json[name]) for name in _LOG_METRICS},
        })
        if seed != case.seed:
            continue
        # the plots and the recording show the first seed
        if rrd_dir is not None:
            from linebackend.visualization import record_refinement

            Path(rrd_dir).mkdir(parents=True, exist_ok=True)
            record_refinement(result, Path(rrd_dir) / f"{case.name}.rrd",
                              groundtruth=log.groundtruth, header=log.header)
        series = {
            "update_seconds": list(result.update_seconds),
            "iteration_costs": list(result.iteration_costs),
            "true_lines": [[list(map(float, p)), list(map(float, q))]
                           for p, q in log.groundtruth.lines.values()],
            "estimated_lines": [[list(map(float, x)) for x in line.endpoints_world]
                                for line in result.line_map.lines],
            "estimated_line_quality": [line.quality for line in result.line_map.lines],
            "true_xy": [list(map(float, pose.translation()[:2]))
                        for _, pose in sorted(log.groundtruth.poses.items())],
            "estimated_xy": [list(map(float, p.world_T_camera.translation()[:2]))
                             for p in result.line_map.poses],
        }
    # the median over seeds: one unlucky seed does not decide a regression
    metrics = {name: _median([m[name] for m in per_seed]) for name in per_seed[0]}
    return CaseResult(case, metrics=metrics, series=series,
                      seconds=time.perf_counter() - start)


def run_cases(
    cases: Sequence[RegressionCase],
    jobs: int = 1,
    runner: Callable[[RegressionCase], CaseResult] = run_case,
    progress: Callable[[CaseResult], None] | None = None,
    executor: Any = None,
) -> list[CaseResult]:
    """Run ``cases``, each in a process of its own; results in case order.

    ``executor`` (:mod:`linebackend.executors`: local worker processes or a Dask cluster)
    defaults to :class:`~linebackend.executors.LocalExecutor` with at most ``jobs`` processes at
    once. A case whose process dies without an answer (a segfault, ``os._exit``) gives a failed
    result with its exit code; the other cases still run. ``progress`` sees each result as its
    case finishes.
    """
    from linebackend.executors import LocalExecutor

    executor = executor if executor is not None else LocalExecutor(jobs)
    results: dict[int, CaseResult] = {}
    for index, result in executor.as_completed(list(cases), runner):
        results[index] = result
        if progress is not None:
            progress(result)
    return [results[i] for i in range(len(cases))]


def split_seeds(case: RegressionCase) -> list[RegressionCase]:
    """One single-seed case per seed of ``case`` (same name; ``repeats`` = 1)."""
    return [replace(case, seed=seed, repeats=1)
            for seed in range(case.seed, case.seed + max(1, case.repeats))]


def merge_seeds(case: RegressionCase, seed_results: Sequence[CaseResult]) -> CaseResult:
    """Merge the results of the seeds of ``case``: metric medians, the first seed's series.

    The same medians as :func:`run_case` over the seeds, plus ``seed_metrics`` (the scatter the
    baseline tolerances come from). A case fails when any of its seeds failed.
    """
    seconds = sum(r.seconds for r in seed_results)
    failed = [r for r in seed_results if r.failed]
    if failed:
        error = "\n".join(f"seed {r.case.seed}: {r.error}" for r in failed)
        return CaseResult(case, error=error, seconds=seconds)
    names: list[str] = []
    for result in seed_results:
        names += [name for name in result.metrics if name not in names]
    seed_metrics = [{name: r.metrics.get(name, math.nan) for name in names}
                    for r in seed_results]
    metrics = {name: _median([m[name] for m in seed_metrics]) for name in names}
    return CaseResult(case, metrics=metrics, series=dict(seed_results[0].series),
                      seconds=seconds, seed_metrics=seed_metrics)


# -- baselines -------------------------------------------------------------------------------------

#: k of the tolerance rule below.
SCATTER_K = 1.0

#: How a baseline's tolerance follows from the seed scatter (stored in every baseline file).
TOLERANCE_RULE = (
    "A metric regresses when it is worse than its baseline (the median over the case's seeds) "
    "by more than the slack. slack = the widest of: the default tolerance of the metric "
    "(METRIC_TOLERANCES: relative·|baseline| + absolute); k·(p90 − p10) of the per-seed values "
    "(k = SCATTER_K = 1; percentiles by linear interpolation over the finite values; needs "
    "≥ 2 seeds); a hand-set exception of the case (CASE_TOLERANCES, with its reason).")

#: The reason of each exception in :data:`CASE_TOLERANCES` (stored with it in the baselines).
CASE_TOLERANCE_REASONS: dict[str, str] = {
    "corridor_noise_free": "the line distance median is bimodal (1.4-1.6 mm or 3.0-3.3 mm), "
                           "flipped by relative perturbations of 1e-15 of the residuals (other "
                           "BLAS builds, reordered floating point); the slack covers both modes",
}


def baseline_path(suite: str, directory: Path = BASELINE_DIR) -> Path:
    """Where the baselines of ``suite`` are stored."""
    return directory / f"{suite}.json"


def _percentile(values: Sequence[float], q: float) -> float:
    """Percentile ``q`` (0-100) by linear interpolation (numpy's default method)."""
    ordered = sorted(values)
    position = (len(ordered) - 1) * q / 100.0
    low = math.floor(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def seed_scatter(values: Sequence[float]) -> tuple[float, float] | None:
    """``(p10, p90)`` of the finite per-seed ``values``; ``None`` with fewer than two."""
    finite = [float(v) for v in values if math.isfinite(v)]
    if len(finite) < 2:
        return None
    return _percentile(finite, 10.0), _percentile(finite, 90.0)


def _slack(tolerance: Tolerance, baseline: float) -> float:
    return tolerance.relative * abs(baseline) + tolerance.absolute


def scatter_tolerance(case: str, metric: str, baseline: float,
                      seed_values: Sequence[float] = (),
                      k: float = SCATTER_K) -> tuple[Tolerance, str]:
    """Return the tolerance of ``metric`` in ``case`` by :data:`TOLERANCE_RULE` and its source.

    The source is ``"default"``, ``"scatter"`` (``k·(p90 − p10)`` of ``seed_values`` is the
    widest) or ``"case"`` (the hand-set exception is).
    """
    default = METRIC_TOLERANCES[metric]
    candidates = [(default, "default")]
    scatter = seed_scatter(seed_values)
    if scatter is not None:
        candidates.append((Tolerance(default.direction, 0.0, k * (scatter[1] - scatter[0])),
                           "scatter"))
    exception = CASE_TOLERANCES.get(case, {}).get(metric)
    if exception is not None:
        candidates.append((exception, "case"))
    if not math.isfinite(baseline):
        return (exception, "case") if exception is not None else (default, "default")
    return max(candidates, key=lambda item: _slack(item[0], baseline))


def effective_tolerance(case: str, metric: str, baseline: float | None,
                        stored: Tolerance | None = None) -> Tolerance:
    """Return the tolerance a comparison uses (the widest at ``baseline`` of three).

    The three: the metric's default, the case's exception (:data:`CASE_TOLERANCES`) and the
    tolerance ``stored`` with the baseline (version 2 files).
    """
    candidates = [METRIC_TOLERANCES[metric]]
    exception = CASE_TOLERANCES.get(case, {}).get(metric)
    if exception is not None:
        candidates.append(exception)
    if stored is not None and stored.direction is candidates[0].direction:
        candidates.append(stored)
    if baseline is None or not math.isfinite(baseline):
        return tolerance_of(case, metric)
    return max(candidates, key=lambda t: _slack(t, baseline))


def _tolerance_json(tolerance: Tolerance) -> dict[str, Any]:
    return {"direction": tolerance.direction.value, "relative": tolerance.relative,
            "absolute": tolerance.absolute}


def _json_number(value: float) -> float | None:
    return None if math.isnan(value) else value


def _read_document(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LineBackendError(f"{path}: not valid JSON ({exc})") from exc
    if document.get("format") != "linebackend.baselines" or document.get("version") not in (1, 2):
        raise LineBackendError(f"{path}: not a linebackend.baselines file of version 1 or 2")
    return document


def read_baselines(path: Path) -> dict[str, dict[str, float]]:
    """Case name → metric → baseline value (empty when the file does not exist).

    Reads both formats: version 1 (one value per metric) and version 2 (also the per-seed
    values and a tolerance per case and metric, :func:`read_baseline_tolerances`).
    """
    document = _read_document(path)
    if document is None:
        return {}
    return {name: {metric: _number(value) for metric, value in entry["metrics"].items()}
            for name, entry in document["cases"].items()}


def read_baseline_tolerances(path: Path) -> dict[str, dict[str, Tolerance]]:
    """Case name → metric → the tolerance stored with the baseline (empty for version 1)."""
    document = _read_document(path)
    if document is None:
        return {}
    out: dict[str, dict[str, Tolerance]] = {}
    for name, entry in document["cases"].items():
        for metric, item in entry.get("tolerances", {}).items():
            try:
                tolerance = Tolerance(Direction(item["direction"]), float(item["relative"]),
                                      float(item["absolute"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise LineBackendError(f"{path}: case {name}, metric {metric}: bad tolerance "
                                       f"({exc})") from exc
            out.setdefault(name, {})[metric] = tolerance
    return out


def write_baselines(path: Path, suite: str, results: Sequence[CaseResult]) -> None:
    """Store the metrics of the successful ``results`` as the baselines of ``suite``.

    Version 2: per case the medians, the per-seed values (``seed_metrics``, when the results
    carry them) and per metric the tolerance of :data:`TOLERANCE_RULE` with its source (default,
    scatter with p10/p90, or a case exception with its reason).
    """
    cases: dict[str, Any] = {}
    for result in results:
        if result.failed:
            continue
        name = result.case.name
        entry: dict[str, Any] = {
            "case": result.case.to_json(),
            "metrics": {k: _json_number(v) for k, v in result.metrics.items()},
        }
        if result.seed_metrics:
            entry["seeds"] = [result.case.seed + i for i in range(len(result.seed_metrics))]
            entry["seed_metrics"] = {
                metric: [_json_number(m.get(metric, math.nan)) for m in result.seed_metrics]
                for metric in result.metrics}
        tolerances = {}
        for metric in METRIC_TOLERANCES:
            if metric not in result.metrics:
                continue
            values = [m.get(metric, math.nan) for m in result.seed_metrics]
            tolerance, source = scatter_tolerance(name, metric, result.metrics[metric], values)
            item: dict[str, Any] = {**_tolerance_json(tolerance), "source": source}
            scatter = seed_scatter(values)
            if scatter is not None:
                item["p10"], item["p90"] = scatter
            if source == "case":
                item["reason"] = CASE_TOLERANCE_REASONS.get(name, "")
            tolerances[metric] = item
        entry["tolerances"] = tolerances
        cases[name] = entry
    document = {
        "format": "linebackend.baselines",
        "version": 2,
        "suite": suite,
        "tolerance_rule": {"k": SCATTER_K, "text": TOLERANCE_RULE},
        "tolerances": {name: _tolerance_json(t) for name, t in METRIC_TOLERANCES.items()},
        "case_tolerances": {case: {name: {**_tolerance_json(t),
                                          "reason": CASE_TOLERANCE_REASONS.get(case, "")}
                                   for name, t in wider.items()}
                            for case, wider in CASE_TOLERANCES.items()},
        "cases": cases,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(document, indent=2, sort_keys=True) + "\n")


def compare(results: Sequence[CaseResult],
            baselines: dict[str, dict[str, float]],
            tolerances: dict[str, dict[str, Tolerance]] | None = None,
            ) -> list[MetricComparison]:
    """Compare every metric of every successful result with its baseline.

    ``tolerances`` are those stored with the baselines (:func:`read_baseline_tolerances`); each
    comparison uses :func:`effective_tolerance`.
    """
    comparisons = []
    for result in results:
        if result.failed:
            continue
        stored = baselines.get(result.case.name, {})
        stored_tolerances = (tolerances or {}).get(result.case.name, {})
        for metric in METRIC_TOLERANCES:
            value = result.metrics.get(metric, math.nan)
            baseline = stored.get(metric)
            tolerance = effective_tolerance(result.case.name, metric, baseline,
                                            stored_tolerances.get(metric))
            regressed = baseline is not None and tolerance.regressed(value, float(baseline))
            comparisons.append(MetricComparison(result.case.name, metric, value, baseline,
                                                regressed))
    return comparisons


# -- the suite -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _FirstSeedRecorder:
    """A runner that saves the Rerun recording of the first seed of each case only."""

    runner: Callable[..., CaseResult]
    rrd_dir: Path
    first_seeds: frozenset[tuple[str, int]]

    def __call__(self, case: RegressionCase) -> CaseResult:
        if (case.name, case.seed) in self.first_seeds:
            return self.runner(case, rrd_dir=self.rrd_dir)
        return self.runner(case)


def run_suite(
    suite: str,
    jobs: int = 1,
    update_baselines: bool = False,
    baseline_dir: Path = BASELINE_DIR,
    runner: Callable[[RegressionCase], CaseResult] = run_case,
    progress: Callable[[CaseResult], None] | None = None,
    executor: Any = None,
    rrd_dir: Path | None = None,
) -> SuiteOutcome:
    """Run a named suite, compare with (or update) its baselines.

    Every seed of every case is a task of its own (on ``executor``, default local processes);
    a case's metrics are the medians over its seeds and their scatter goes into the baselines
    written with ``update_baselines``. ``progress`` sees each seed's result. With ``rrd_dir``,
    ``runner(case, rrd_dir=…)`` saves the first seed's map of each case as a Rerun recording.
    """
    if suite not in SUITES:
        raise LineBackendError(f"unknown suite {suite!r}; known: {', '.join(SUITES)}")
    cases = SUITES[suite]()
    seed_cases = [split_seeds(case) for case in cases]
    flat = [seed_case for group in seed_cases for seed_case in group]
    if rrd_dir is not None:
        runner = _FirstSeedRecorder(runner, Path(rrd_dir),
                                    frozenset((c.name, c.seed) for c in cases))
    flat_results = run_cases(flat, jobs=jobs, runner=runner, progress=progress,
                             executor=executor)
    results, start = [], 0
    for case, group in zip(cases, seed_cases):
        results.append(merge_seeds(case, flat_results[start:start + len(group)]))
        start += len(group)
    path = baseline_path(suite, baseline_dir)
    if update_baselines:
        write_baselines(path, suite, results)
    comparisons = compare(results, read_baselines(path), read_baseline_tolerances(path))
    return SuiteOutcome(suite, results, comparisons, path, baselines_updated=update_baselines)


def format_table(outcome: SuiteOutcome) -> str:
    """Format a plain-text table: a row per case, each metric with its baseline, a verdict."""
    metrics = list(METRIC_TOLERANCES)
    short = {"ate_rmse_m": "ATE m", "line_angle_deg_median": "angle°", "line_dist_m_median":
             "dist m", "reprojection_rmse_px": "reproj px", "lines_estimated_fraction": "lines %",
             "estimable_coverage": "estimable %", "line_angle_deg_median_estimable": "angle° est",
             "line_dist_m_median_estimable": "dist m est",
             "endpoint_error_m_median_estimable": "endpoint m est",
             "mapped_not_estimable": "mapped !est", "max_extent_excess_m": "extent+ m",
             "wrong_associations_out": "wrong out %",
             "correct_observations_removed": "correct rm %"}
    header = f"{'case':<34}" + "".join(f"{short[m]:>20}" for m in metrics) + f"{'s':>7}  verdict"
    lines = [header, "-" * len(header)]
    by_case: dict[str, dict[str, MetricComparison]] = {}
    for comparison in outcome.comparisons:
        by_case.setdefault(comparison.case, {})[comparison.metric] = comparison
    for result in outcome.results:
        if result.failed:
            lines.append(f"{result.case.name:<34}{'CRASHED':>20}{'':>{20 * (len(metrics) - 1)}}"
                         f"{result.seconds:>7.1f}  FAIL")
            continue
        cells, verdict = [], "ok"
        for metric in metrics:
            c = by_case[result.case.name][metric]
            base = "new" if c.baseline is None else f"{c.baseline:.3g}"
            cells.append(f"{c.value:.3g} ({base}){'!' if c.regressed else ' '}")
            if c.regressed:
                verdict = "REGRESSED"
            elif c.baseline is None and verdict == "ok":
                verdict = "no baseline"
        lines.append(f"{result.case.name:<34}" + "".join(f"{x:>20}" for x in cells)
                     + f"{result.seconds:>7.1f}  {verdict}")
    return "\n".join(lines)
