"""The report of a sweep: metrics against each swept knob, median and 10–90 % band over seeds.

``write_sweep_report(rows, directory)`` writes ``sweep.md`` — a table of every grid point
(median [p10, p90] over its seeds) — and, when matplotlib is installed
(``pip install "linebackend[report]"``), one PNG per swept knob, ``sweep_<knob>.png``: each
metric against that knob, one line per combination of the other swept knobs (more than
:data:`MAX_FAMILIES` combinations: pooled over them), the band from the 10th to the 90th
percentile of the seeds. ``sweep_summary.json`` holds the same statistics for every metric.

The knobs and grid points come from the rows themselves (a knob is swept when its value differs
between rows), so any results file can be reported, also a partial one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from linebackend.atomic_io import atomic_write_text
from linebackend.sweep import latest_rows

#: The metrics of the table and the plots, when present (the issue's list first): ``seconds``
#: is each case's run time.
DEFAULT_METRICS = ("estimable_coverage", "line_angle_deg_median", "line_dist_m_median",
                   "ate_rmse_m", "lines_estimated_fraction", "reprojection_rmse_px", "seconds")

LABELS = {
    "estimable_coverage": "estimable coverage",
    "line_angle_deg_median": "line angle median [°]",
    "line_dist_m_median": "line distance median [m]",
    "ate_rmse_m": "ATE RMSE [m]",
    "lines_estimated_fraction": "lines estimated (fraction)",
    "reprojection_rmse_px": "reprojection RMSE [px]",
    "seconds": "time per case [s]",
}

#: More combinations of the other knobs than this: one pooled line per plot.
MAX_FAMILIES = 6

_NOT_KNOBS = {"name", "seed", "repeats", "observation_overrides"}


def _params(row: dict[str, Any]) -> dict[str, Any]:
    case = row["case"]
    params = {k: v for k, v in case.items() if k not in _NOT_KNOBS}
    params.update(case.get("observation_overrides") or {})
    return params


def _value(row: dict[str, Any], metric: str) -> float:
    raw = row.get("seconds") if metric == "seconds" else row.get("metrics", {}).get(metric)
    return math.nan if raw is None else float(raw)


def stats(values: Sequence[float]) -> dict[str, float]:
    """Median, p10, p90 (linear interpolation) over the finite values, and their count."""
    finite = np.array([v for v in values if math.isfinite(v)], dtype=float)
    if finite.size == 0:
        return {"median": math.nan, "p10": math.nan, "p90": math.nan, "n": 0}
    p10, median, p90 = np.percentile(finite, [10.0, 50.0, 90.0])
    return {"median": float(median), "p10": float(p10), "p90": float(p90), "n": int(finite.size)}


class SweepSummary:
    """Rows grouped by grid point: the swept knobs, the points, per metric the seed values."""

    def __init__(self, rows: Iterable[dict[str, Any]]) -> None:
        latest = list(latest_rows(rows).values())
        self.failed = [r for r in latest if r.get("error") is not None]
        self.ok = [r for r in latest if r.get("error") is None]
        params = [_params(r) for r in self.ok]
        names: list[str] = []
        for p in params:
            names += [k for k in p if k not in names]
        self.knobs = [k for k in names
                      if len({json.dumps(p.get(k), sort_keys=True) for p in params}) > 1]
        self.fixed = {k: params[0].get(k) for k in names if k not in self.knobs} if params else {}
        metric_names: list[str] = []
        for r in self.ok:
            metric_names += [m for m in r.get("metrics", {}) if m not in metric_names]
        self.metrics = [*metric_names, "seconds"]
        self.points: dict[tuple, list[dict[str, Any]]] = {}
        for p, r in zip(params, self.ok):
            self.points.setdefault(tuple(p.get(k) for k in self.knobs), []).append(r)

    def point_stats(self, metric: str) -> dict[tuple, dict[str, float]]:
        """Grid point → statistics of ``metric`` over its seeds."""
        return {point: stats([_value(r, metric) for r in rows])
                for point, rows in self.points.items()}

    def against(self, knob: str, metric: str) -> dict[tuple, list[tuple[Any, dict[str, float]]]]:
        """Family (values of the other knobs, or ``()`` pooled) → [(knob value, statistics)]."""
        index = self.knobs.index(knob)
        others = [i for i in range(len(self.knobs)) if i != index]
        families: dict[tuple, dict[Any, list[float]]] = {}
        for point, rows in self.points.items():
            family = tuple(point[i] for i in others)
            families.setdefault(family, {}).setdefault(point[index], []).extend(
                _value(r, metric) for r in rows)
        if len(families) > MAX_FAMILIES:
            pooled: dict[Any, list[float]] = {}
            for values in families.values():
                for x, vs in values.items():
                    pooled.setdefault(x, []).extend(vs)
            families = {(): pooled}
        return {family: [(x, stats(vs)) for x, vs in _sorted_items(values)]
                for family, values in sorted(families.items(), key=lambda f: repr(f[0]))}

    def family_label(self, knob: str, family: tuple) -> str:
        """``scene=room, outlier_rate=0.1`` for a family of a plot against ``knob``."""
        if not family:
            return "all (pooled over the other knobs)"
        others = [k for k in self.knobs if k != knob]
        return ", ".join(f"{k}={v}" for k, v in zip(others, family))


def _sorted_items(values: dict[Any, list[float]]) -> list[tuple[Any, list[float]]]:
    def order(item):
        x = item[0]
        numeric = isinstance(x, int | float) and not isinstance(x, bool)
        return (0, float(x), "") if numeric else (1, 0.0, str(x))

    return sorted(values.items(), key=order)


def _fmt(value: float) -> str:
    return "–" if not math.isfinite(value) else f"{value:.4g}"


def _cell(s: dict[str, float]) -> str:
    if s["n"] == 0:
        return "–"
    return f"{_fmt(s['median'])} [{_fmt(s['p10'])}, {_fmt(s['p90'])}]"


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _plot_knob(plt, summary: SweepSummary, knob: str, metrics: Sequence[str], path: Path) -> None:
    columns = min(len(metrics), 3)
    rows = math.ceil(len(metrics) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.4 * columns, 3.3 * rows), squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        families = summary.against(knob, metric)
        values = [x for x, _ in _sorted_items({x: [] for points in families.values()
                                                 for x, _ in points})]
        categorical = any(not isinstance(x, int | float) or isinstance(x, bool) for x in values)
        for number, (family, points) in enumerate(families.items()):
            xs = [x for x, _ in points]
            median = [s["median"] for _, s in points]
            low = [s["p10"] for _, s in points]
            high = [s["p90"] for _, s in points]
            label = summary.family_label(knob, family)
            if categorical:  # categories: a marker and a 10-90 % bar each, families side by side
                shift = 0.08 * (number - (len(families) - 1) / 2)
                positions = [values.index(x) + shift for x in xs]
                ax.errorbar(positions, median, yerr=[[m - lo for m, lo in zip(median, low)],
                                                     [hi - m for m, hi in zip(median, high)]],
                            fmt="o", ms=4, capsize=3, lw=1.2, label=label)
            else:
                line, = ax.plot(xs, median, "o-", lw=1.5, ms=4, label=label)
                ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.18, lw=0)
        if categorical:
            ax.set_xticks(range(len(values)), [str(x) for x in values])
            ax.set_xlim(-0.5, len(values) - 0.5)
        ax.set_title(LABELS.get(metric, metric), fontsize=9)
        ax.set_xlabel(knob)
        ax.grid(alpha=0.3)
    spare = list(axes.flat)[len(metrics):]
    for ax in spare:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    seeds = {s["n"] for points in summary.against(knob, metrics[0]).values() for _, s in points}
    count = (f"{min(seeds)}" if len(seeds) == 1 else f"{min(seeds)}–{max(seeds)}") if seeds else "0"
    fig.suptitle(f"against {knob}: median over seeds, band 10–90 % ({count} seeds per point)",
                 fontsize=10)
    fig.tight_layout()
    if spare:  # the legend in the first empty panel, else below the panels
        spare[0].legend(handles, labels, loc="center", fontsize=8, frameon=False)
    else:
        fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 4), fontsize=8,
                   frameon=False, bbox_to_anchor=(0.5, 0.0))
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=110, bbox_inches="tight")
    temporary.replace(path)
    plt.close(fig)


def write_sweep_report(rows: Iterable[dict[str, Any]], directory: str | Path,
                       metrics: Sequence[str] | None = None,
                       title: str = "Sweep report") -> Path:
    """Write ``sweep.md``, ``sweep_summary.json`` and (with matplotlib) ``sweep_<knob>.png``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    summary = SweepSummary(rows)
    chosen = [m for m in (metrics or DEFAULT_METRICS) if m in summary.metrics]
    if metrics is None and not chosen:
        chosen = summary.metrics
    md = [f"# {title}", "",
          f"{len(summary.ok)} cases, {len(summary.failed)} failed; {len(summary.points)} grid "
          f"points; swept: {', '.join(summary.knobs) or 'nothing'}.", ""]
    if summary.fixed:
        md += ["Fixed: " + ", ".join(f"{k}={v}" for k, v in summary.fixed.items()), ""]
    md += ["Each cell: median [10th, 90th percentile] over the seeds of that grid point.", ""]
    header = [*summary.knobs, "seeds", *chosen]
    md += ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    per_metric = {m: summary.point_stats(m) for m in summary.metrics}
    for point, point_rows in sorted(summary.points.items(), key=lambda p: repr(p[0])):
        cells = [str(v) for v in point] + [str(len(point_rows))]
        cells += [_cell(per_metric[m][point]) for m in chosen]
        md.append("| " + " | ".join(cells) + " |")
    md.append("")
    plt = _pyplot()
    if summary.knobs and chosen:
        if plt is None:
            md += ["*Plots skipped: matplotlib is not installed "
                   "(`pip install \"linebackend[report]\"`).*", ""]
        else:
            md += ["## Against each knob", ""]
            for knob in summary.knobs:
                name = f"sweep_{knob}.png"
                _plot_knob(plt, summary, knob, chosen, directory / name)
                md += [f"![metrics against {knob}]({name})", ""]
    if summary.failed:
        md += ["## Failed cases", ""]
        for row in summary.failed:
            first = (row.get("error") or "").strip().splitlines() or [""]
            md.append(f"- `{row.get('name')}`: {first[-1]}")
        md.append("")
    document = {
        "knobs": summary.knobs, "fixed": summary.fixed, "failed": len(summary.failed),
        "points": [{"knobs": dict(zip(summary.knobs, point)), "seeds": len(point_rows),
                    "metrics": {m: {k: (None if isinstance(v, float) and math.isnan(v) else v)
                                    for k, v in per_metric[m][point].items()}
                                for m in summary.metrics}}
                   for point, point_rows in summary.points.items()],
    }
    atomic_write_text(directory / "sweep_summary.json", json.dumps(document, indent=1) + "\n")
    path = directory / "sweep.md"
    atomic_write_text(path, "\n".join(md))
    return path
