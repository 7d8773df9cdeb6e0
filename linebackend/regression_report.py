"""The report of a regression run: Markdown plus PNG plots (matplotlib, an optional extra).

``write_report(outcome, directory)`` writes ``report.md`` (the table, a section on the coverage
of the estimable lines and the outlier metrics) and, when matplotlib is installed
(``pip install "linebackend[report]"``), the plots: error vs pixel noise, error vs outlier rate,
convergence per iteration (batch cases), per-frame iSAM2 update latency, and a top-down view of
the true and estimated lines (and trajectories) of every case. Without matplotlib the Markdown
says so and lists the numbers only. Crashed cases appear with their tracebacks.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from linebackend.atomic_io import atomic_write_text
from linebackend.regression import CaseResult, SuiteOutcome, format_table

_SWEEP = re.compile(r"^(?P<family>.+)_(?P<axis>pixel_sigma|outlier_rate)=(?P<value>[0-9.]+)$")


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _save(fig, path: Path) -> None:
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=110, bbox_inches="tight")
    temporary.replace(path)


def _sweeps(results: list[CaseResult]) -> dict[str, dict[str, list[tuple[float, CaseResult]]]]:
    """Group the sweep cases of a suite: axis → family → [(value, result)]."""
    sweeps: dict[str, dict[str, list[tuple[float, CaseResult]]]] = {}
    for result in results:
        match = _SWEEP.match(result.case.name)
        if match and not result.failed:
            sweeps.setdefault(match["axis"], {}).setdefault(match["family"], []).append(
                (float(match["value"]), result))
    return sweeps


def _plot_sweep(plt, axis: str, families, path: Path) -> None:
    fig, (ax_ate, ax_angle) = plt.subplots(1, 2, figsize=(9, 3.4))
    for family, points in sorted(families.items()):
        points.sort(key=lambda p: p[0])
        xs = [x for x, _ in points]
        ax_ate.plot(xs, [r.metrics["ate_rmse_m"] for _, r in points], "o-", label=family)
        ax_angle.plot(xs, [r.metrics["line_angle_deg_median"] for _, r in points], "o-",
                      label=family)
    label = {"pixel_sigma": "pixel noise σ [px]", "outlier_rate": "wrong associations"}[axis]
    for ax, ylabel in ((ax_ate, "ATE RMSE [m]"), (ax_angle, "median line angle [°]")):
        ax.set_xlabel(label)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax_ate.legend()
    fig.suptitle(f"error vs {label}")
    _save(fig, path)
    plt.close(fig)


def _plot_series(plt, results: list[CaseResult], key: str, ylabel: str, xlabel: str,
                 path: Path, scale: float = 1.0, log: bool = False) -> bool:
    series = [(r.case.name, r.series.get(key) or []) for r in results if not r.failed]
    series = [(name, values) for name, values in series if values]
    if not series:
        return False
    fig, ax = plt.subplots(figsize=(7, 3.4))
    for name, values in series:
        ax.plot(range(len(values)), [v * scale for v in values], label=name, lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)
    plt.close(fig)
    return True


def _plot_top_down(plt, result: CaseResult, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(5, 5))
    for p, q in result.series.get("true_lines", []):
        ax.plot([p[0], q[0]], [p[1], q[1]], color="0.75", lw=1.5)
    lines = result.series.get("estimated_lines", [])
    quality = result.series.get("estimated_line_quality") or ["good"] * len(lines)
    for (p, q), flag in zip(lines, quality, strict=True):  # weak lines: thin and dotted
        weak = flag == "weak"
        ax.plot([p[0], q[0]], [p[1], q[1]], color="tab:orange" if weak else "tab:red",
                lw=0.5 if weak else 0.8, ls=":" if weak else "-")
    for key, style, width, label in (("estimated_xy", "b-", 2.5, "estimated trajectory"),
                                     ("true_xy", "k--", 1.0, "true trajectory")):
        xy = result.series.get(key) or []
        if xy:  # the truth dashed on top of the wider estimate, so both stay visible
            ax.plot([x for x, _ in xy], [y for _, y in xy], style, lw=width, alpha=0.8,
                    label=label)
    ax.plot([], [], color="0.75", label="true lines")
    ax.plot([], [], color="tab:red", label="estimated lines (good)")
    ax.plot([], [], color="tab:orange", ls=":", label="estimated lines (weak)")
    ax.set_aspect("equal")
    ax.set_title(result.case.name, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    _save(fig, path)
    plt.close(fig)


def _fmt(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.4g}"


#: Columns of the coverage section: (header, metric, as a percentage).
_COVERAGE_COLUMNS = (
    ("estimable lines mapped", "estimable_coverage", True),
    ("observed lines mapped", "lines_estimated_fraction", True),
    ("mapped, not estimable", "mapped_not_estimable", False),
    ("of them flagged weak", "mapped_not_estimable_flagged_weak", False),
    ("angle median, estimable [°]", "line_angle_deg_median_estimable", False),
    ("wrong associations out", "wrong_associations_out", True),
    ("separable ones out", "separable_wrong_associations_out", True),
    ("correct observations removed", "correct_observations_removed", True),
    ("max extent excess [m]", "max_extent_excess_m", False),
)


def _coverage_section(results: list[CaseResult]) -> list[str]:
    """Markdown table of the estimable coverage and outlier metrics of every case."""
    md = ["## Coverage of the estimable lines", "",
          "Estimable: the lines the log determines (`linebackend.estimability`); coverage is "
          "mapped / estimable. NaN: not measured (no log metrics in the result, or nothing to "
          "count, e.g. no wrong associations).", "",
          "| case | " + " | ".join(title for title, _, _ in _COVERAGE_COLUMNS) + " |",
          "| --- |" + " --- |" * len(_COVERAGE_COLUMNS)]
    for result in results:
        if result.failed:
            continue
        cells = []
        for _, metric, percent in _COVERAGE_COLUMNS:
            value = float(result.metrics.get(metric, math.nan))
            if percent and math.isfinite(value):
                cells.append(f"{100.0 * value:.1f} %")
            else:
                cells.append(_fmt(value))
        md.append(f"| {result.case.name} | " + " | ".join(cells) + " |")
    md.append("")
    return md


def write_report(outcome: SuiteOutcome, directory: str | Path) -> Path:
    """Write ``report.md`` (and PNG plots if matplotlib is available) into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    verdict = "PASS" if outcome.ok else "FAIL"
    md = [f"# Regression report: suite `{outcome.suite}` — {verdict}", "",
          f"{len(outcome.results)} cases, {len(outcome.failures)} crashed, "
          f"{len(outcome.regressions)} metric regressions; baselines `{outcome.baseline_path}`"
          + (" (updated by this run)" if outcome.baselines_updated else ""), "",
          "```", format_table(outcome), "```", ""]
    md += _coverage_section(outcome.results)
    if outcome.regressions:
        md += ["## Regressions", "", "| case | metric | value | baseline |",
               "| --- | --- | --- | --- |"]
        md += [f"| {c.case} | {c.metric} | {_fmt(c.value)} | {_fmt(c.baseline)} |"
               for c in outcome.regressions]
        md.append("")
    if plt is None:
        md += ["*Plots skipped: matplotlib is not installed "
               "(`pip install \"linebackend[report]\"`).*", ""]
    else:
        md += ["## Plots", ""]
        for axis, families in _sweeps(outcome.results).items():
            name = f"error_vs_{axis}.png"
            _plot_sweep(plt, axis, families, directory / name)
            md += [f"![error vs {axis}]({name})", ""]
        if _plot_series(plt, outcome.results, "iteration_costs", "graph error", "iteration",
                        directory / "convergence.png", log=True):
            md += ["Convergence per Levenberg–Marquardt iteration (batch cases):", "",
                   "![convergence](convergence.png)", ""]
        if _plot_series(plt, outcome.results, "update_seconds", "update [ms]", "frame",
                        directory / "isam2_latency.png", scale=1e3):
            md += ["Per-frame iSAM2 update latency:", "", "![latency](isam2_latency.png)", ""]
        md += ["## Top-down views (true lines grey, estimated red)", ""]
        for result in outcome.results:
            if result.failed:
                continue
            name = f"top_{result.case.name}.png"
            _plot_top_down(plt, result, directory / name)
            md += [f"![{result.case.name}]({name})", ""]
    for result in outcome.failures:
        md += [f"## Crashed: {result.case.name}", "", "```", result.error or "", "```", ""]
    path = directory / "report.md"
    atomic_write_text(path, "\n".join(md))
    return path
