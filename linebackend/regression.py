"""Regression runs on synthetic scenes: named suites of cases, baselines, a table and a report.

A :class:`RegressionCase` fixes everything that decides a result — scene, trajectory, frames,
observation model, seed and backend mode — so its metrics are reproducible. :func:`run_suite`
runs the cases of a suite in worker processes (one process per case, at most ``jobs`` at a
time, so a case that crashes, even in C++, is a failure of that case alone, reported with its
traceback or exit signal) and compares every metric with the stored baseline.

Baselines (``linebackend/baselines/<suite>.json``) are produced by the code and changed only by
``update_baselines=True`` (``linebackend regress --update-baselines``); the change is a diff of
that file. Each metric has a one-sided tolerance (:data:`METRIC_TOLERANCES`; wider for a few named
cases, :data:`CASE_TOLERANCES`, each with its measured reason): a regression is a
result *worse* than ``baseline`` by more than ``relative·|baseline| + absolute``; a better
result passes (and is shown, so one can decide to move the baseline).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import statistics
import time
import traceback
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

    def to_json(self) -> dict[str, Any]:
        """Return the case as JSON (the observation kind by its value)."""
        out = asdict(self)
        out["observations"] = self.observations.value
        return out


def _sweep(prefix: str, base: RegressionCase, **axes: Sequence[Any]) -> list[RegressionCase]:
    ((axis, values),) = axes.items()
    return [replace(base, name=f"{prefix}_{axis}={value}", **{axis: value}) for value in values]


#: Seeds per case of the full suite (metrics are their medians).
FULL_SUITE_SEEDS = 3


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
    ]
    cases += _sweep("room", RegressionCase("room"), pixel_sigma=(0.5, 1.0, 2.0))
    cases += _sweep("room", RegressionCase("room"), outlier_rate=(0.0, 0.05, 0.15))
    cases += _sweep("corridor", RegressionCase("corridor", scene="corridor"),
                    outlier_rate=(0.0, 0.05, 0.15))
    return [replace(case, repeats=FULL_SUITE_SEEDS) for case in cases]


#: Named suites. ``quick`` (one seed per case) is part of the test suite; ``full`` (medians over
#: three seeds per case) covers every scene type, noise-free and σ = 0.5, 1, 2 px, 0/5/15 % wrong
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
    per_seed: list[dict[str, float]] = []
    series: dict[str, Any] = {}
    for seed in range(case.seed, case.seed + case.repeats):
        log = simulate(case.scene, case.trajectory, frames=case.frames, seed=seed,
                       config=config, scene_size=case.scene_size)
        result = refine_frames(log.header, log.frames, RefineConfig(mode=Mode(case.mode)))
        report_json = evaluate_map(result.line_map, log.groundtruth).to_json()
        observed = max(report_json.get("lines_observed", 0), 1)
        per_seed.append({  # a metric without a value (no line estimated) is NaN
            "ate_rmse_m": _number(report_json["ate_rmse_m"]),
            "line_angle_deg_median": _number(report_json["line_angle_deg_median"]),
            "line_dist_m_median": _number(report_json["line_dist_m_median"]),
            "reprojection_rmse_px": _number(result.stats.reprojection_rmse_px),
            "lines_estimated_fraction": float(report_json["lines_estimated"]) / observed,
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
            "true_xy": [list(map(float, pose.translation()[:2]))
                        for _, pose in sorted(log.groundtruth.poses.items())],
            "estimated_xy": [list(map(float, p.world_T_camera.translation()[:2]))
                             for p in result.line_map.poses],
        }
    # the median over seeds: one unlucky seed does not decide a regression
    metrics = {name: _median([m[name] for m in per_seed]) for name in per_seed[0]}
    return CaseResult(case, metrics=metrics, series=series,
                      seconds=time.perf_counter() - start)


def _worker(case: RegressionCase, runner: Callable[[RegressionCase], CaseResult], conn) -> None:
    try:
        result = runner(case)
    except BaseException:  # noqa: BLE001 - every failure of a case is reported, not raised
        result = CaseResult(case, error=traceback.format_exc())
    conn.send(result)
    conn.close()


def run_cases(
    cases: Sequence[RegressionCase],
    jobs: int = 1,
    runner: Callable[[RegressionCase], CaseResult] = run_case,
    progress: Callable[[CaseResult], None] | None = None,
) -> list[CaseResult]:
    """Run ``cases`` in worker processes, at most ``jobs`` at once; results in case order.

    A worker that dies without an answer (a segfault, ``os._exit``) gives a failed result with
    its exit code; the other cases still run.
    """
    context = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
    pending = list(enumerate(cases))
    running: dict[int, tuple[Any, Any, float]] = {}
    results: dict[int, CaseResult] = {}
    while pending or running:
        while pending and len(running) < max(1, jobs):
            index, case = pending.pop(0)
            receiver, sender = context.Pipe(duplex=False)
            process = context.Process(target=_worker, args=(case, runner, sender), daemon=True)
            process.start()
            sender.close()
            running[index] = (process, receiver, time.perf_counter())
        ready = multiprocessing.connection.wait([r for _, r, _ in running.values()])
        for index in [i for i, (_, r, _) in running.items() if r in ready]:
            process, receiver, started = running.pop(index)
            try:
                result = receiver.recv()
            except EOFError:
                process.join()
                result = CaseResult(cases[index], error=f"worker process died with exit code "
                                    f"{process.exitcode} (a crash outside Python?)")
            process.join()
            result.seconds = result.seconds or time.perf_counter() - started
            results[index] = result
            if progress is not None:
                progress(result)
    return [results[i] for i in range(len(cases))]


# -- baselines -------------------------------------------------------------------------------------

def baseline_path(suite: str, directory: Path = BASELINE_DIR) -> Path:
    """Where the baselines of ``suite`` are stored."""
    return directory / f"{suite}.json"


def read_baselines(path: Path) -> dict[str, dict[str, float]]:
    """Case name → metric → baseline value (empty when the file does not exist)."""
    if not path.exists():
        return {}
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LineBackendError(f"{path}: not valid JSON ({exc})") from exc
    if document.get("format") != "linebackend.baselines" or document.get("version") != 1:
        raise LineBackendError(f"{path}: not a linebackend.baselines version 1 file")
    return {name: {metric: _number(value) for metric, value in entry["metrics"].items()}
            for name, entry in document["cases"].items()}


def write_baselines(path: Path, suite: str, results: Sequence[CaseResult]) -> None:
    """Store the metrics of the successful ``results`` as the baselines of ``suite``."""
    document = {
        "format": "linebackend.baselines",
        "version": 1,
        "suite": suite,
        "tolerances": {name: {"direction": t.direction.value, "relative": t.relative,
                              "absolute": t.absolute} for name, t in METRIC_TOLERANCES.items()},
        "case_tolerances": {case: {name: {"direction": t.direction.value, "relative": t.relative,
                                          "absolute": t.absolute} for name, t in wider.items()}
                            for case, wider in CASE_TOLERANCES.items()},
        "cases": {r.case.name: {"case": r.case.to_json(),
                                "metrics": {k: None if math.isnan(v) else v
                                            for k, v in r.metrics.items()}}
                  for r in results if not r.failed},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(document, indent=2, sort_keys=True) + "\n")


def compare(results: Sequence[CaseResult],
            baselines: dict[str, dict[str, float]]) -> list[MetricComparison]:
    """Compare every metric of every successful result with its baseline."""
    comparisons = []
    for result in results:
        if result.failed:
            continue
        stored = baselines.get(result.case.name, {})
        for metric in METRIC_TOLERANCES:
            tolerance = tolerance_of(result.case.name, metric)
            value = result.metrics.get(metric, math.nan)
            baseline = stored.get(metric)
            regressed = baseline is not None and tolerance.regressed(value, float(baseline))
            comparisons.append(MetricComparison(result.case.name, metric, value, baseline,
                                                regressed))
    return comparisons


# -- the suite -------------------------------------------------------------------------------------

def run_suite(
    suite: str,
    jobs: int = 1,
    update_baselines: bool = False,
    baseline_dir: Path = BASELINE_DIR,
    runner: Callable[[RegressionCase], CaseResult] = run_case,
    progress: Callable[[CaseResult], None] | None = None,
) -> SuiteOutcome:
    """Run a named suite, compare with (or update) its baselines."""
    if suite not in SUITES:
        raise LineBackendError(f"unknown suite {suite!r}; known: {', '.join(SUITES)}")
    cases = SUITES[suite]()
    results = run_cases(cases, jobs=jobs, runner=runner, progress=progress)
    path = baseline_path(suite, baseline_dir)
    if update_baselines:
        write_baselines(path, suite, results)
    comparisons = compare(results, read_baselines(path))
    return SuiteOutcome(suite, results, comparisons, path, baselines_updated=update_baselines)


def format_table(outcome: SuiteOutcome) -> str:
    """Format a plain-text table: a row per case, each metric with its baseline, a verdict."""
    metrics = list(METRIC_TOLERANCES)
    short = {"ate_rmse_m": "ATE m", "line_angle_deg_median": "angle°", "line_dist_m_median":
             "dist m", "reprojection_rmse_px": "reproj px", "lines_estimated_fraction": "lines %"}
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
