"""Speed at scale (issue 12): ``linebackend refine --mode isam2`` against the C++ point pipeline.

Usage: python scripts/bench_scale.py [--frames 500 1000 2000 4000] [--repeats 1]
           [--cache /tmp/linebackend_bench_scale] [--out DIR] [--batch]

Logs of the growing warehouse scene (``linebackend simulate --scene warehouse --frames N``: about
one block of pallet racks per 360 frames, lines leave view and come back, the aisles tour closes
on its start), ``--pixel-sigma 0.8 --outlier-rate 0.05 --seed 0``, are cached in ``--cache`` (a
rerun skips the simulation). For each size, each measurement is a process of its own, measured
from outside: wall time from start to exit, and the child's own peak RSS (``ru_maxrss`` of the
``os.wait4`` of that child alone, so runs do not see each other's peaks):

- ``linebackend refine LOG --mode isam2 --out M.json --quiet`` (whatever backend is installed);
- ``scripts/point_pipeline.py LOG GT`` (C++ projection factors, same frames and pose factors);
- a *base* process that imports gtsam and linebackend and reads the log (its peak RSS is the
  base of the memory per observation);
- with ``--batch``: ``linebackend refine LOG --mode batch`` too (columns ``batch s`` and
  ``batch / refine``, and the check of issue 12: batch ≤ the iSAM2 mode at every size).

With ``--repeats R`` the runs go line, (batch,) point, line, (batch,) point, … per size and the
table holds medians. Observations are the log's associated segments (track id ≥ 0), what the
line backend is given. Written to ``--out``: ``bench_scale.json`` (every run, the table, the
checks, the backend's commit, the load average), ``bench_scale.md`` (the table) and
``bench_scale.png``
(frames against ms per frame, both pipelines; needs matplotlib, else skipped with a note).

The checks of issue 12, printed as PASS/FAIL lines: refine's time per frame at the largest size
≤ 1.5× that at the smallest (SKIP with a single size); refine ≤ 1.3× the point pipeline at
every size.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
POINT_SCRIPT = HERE / "point_pipeline.py"
DEFAULT_CACHE = Path("/tmp/linebackend_bench_scale")
#: Issue 12's targets.
MAX_PER_FRAME_GROWTH = 1.5
MAX_RATIO = 1.3

BASE_CODE = (
    "import sys, gtsam, linebackend\n"
    "from linebackend.segment_log import read_segment_log\n"
    "header, frames, _ = read_segment_log(sys.argv[1])\n"
    "print(sum(int((f.track_ids >= 0).sum()) for f in frames))\n"
)


def log_paths(cache: Path, frames: int, args) -> tuple[Path, Path]:
    """Paths of the cached log and ground truth of one size."""
    stem = (f"{args.scene}_f{frames}_s{args.seed}_px{args.pixel_sigma:g}"
            f"_out{args.outlier_rate:g}")
    return cache / f"{stem}.jsonl.gz", cache / f"{stem}.gt.json"


def simulate(cache: Path, frames: int, args) -> tuple[Path, Path, float | None]:
    """Simulate the log of one size unless cached; returns its paths and the seconds it took."""
    log, gt = log_paths(cache, frames, args)
    if log.exists() and gt.exists():
        return log, gt, None
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # simulate writes each file atomically, the ground truth last but one: both present = done
    subprocess.run(_linebackend() + [
        "simulate", "--scene", args.scene, "--frames", str(frames), "--seed", str(args.seed),
        "--pixel-sigma", str(args.pixel_sigma), "--outlier-rate", str(args.outlier_rate),
        "--out", str(log), "--gt", str(gt), "--quiet"], check=True)
    return log, gt, time.perf_counter() - t0


def _linebackend() -> list[str]:
    exe = shutil.which("linebackend")
    return [exe] if exe else [sys.executable, "-m", "linebackend"]


def measure(cmd: list[str], workdir: Path, name: str, timeout: float | None = None) -> dict:
    """Run ``cmd`` as a child; its wall time, its own peak RSS (MB), exit code, stdout.

    After ``timeout`` seconds the child is killed (a failed run, ``timed_out``).
    """
    out_path, err_path = workdir / f"{name}.stdout", workdir / f"{name}.stderr"
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        t0 = time.perf_counter()
        process = subprocess.Popen(cmd, stdout=out, stderr=err)
        killed = threading.Event()

        def kill() -> None:
            killed.set()
            process.kill()

        timer = threading.Timer(timeout, kill) if timeout else None
        if timer is not None:
            timer.start()
        # wait4 on this pid: the rusage of this child (and what it waited for) alone
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - t0
        if timer is not None:
            timer.cancel()
        timed_out = killed.is_set()
    process.returncode = os.waitstatus_to_exitcode(status)
    peak_kb = usage.ru_maxrss if sys.platform != "darwin" else usage.ru_maxrss / 1024
    run = {"seconds": wall, "peak_rss_mb": peak_kb / 1024, "exit_code": process.returncode,
           "user_s": usage.ru_utime, "system_s": usage.ru_stime,
           "stdout": out_path.read_text(errors="replace"), "timed_out": bool(timed_out)}
    if process.returncode != 0:
        run["stderr_tail"] = err_path.read_text(errors="replace")[-2000:]
    return run


def _median(runs: list[dict], key: str) -> float:
    values = [r[key] for r in runs if r["exit_code"] == 0]
    return statistics.median(values) if values else math.nan


def bench(args) -> dict:
    """Simulate (or reuse) every size, measure it, return the report.

    The report so far is written after each size (a long run can be read before it ends).
    """
    cache, out = Path(args.cache), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    workdir = out / "runs"
    workdir.mkdir(exist_ok=True)
    rows, runs = [], {}
    for frames in args.frames:
        log, gt, sim_seconds = simulate(cache, frames, args)
        if sim_seconds is not None:
            print(f"simulated {frames} frames in {sim_seconds:.1f} s -> {log}", flush=True)
        base = measure([sys.executable, "-c", BASE_CODE, str(log)], workdir, f"base_{frames}")
        if base["exit_code"] != 0:
            raise SystemExit(f"bench_scale: reading {log} failed:\n{base.get('stderr_tail')}")
        observations = int(base["stdout"].split()[-1])
        line_runs, point_runs, batch_runs = [], [], []
        for repeat in range(args.repeats):
            map_path = workdir / f"map_{frames}_{repeat}.json"
            line_runs.append(measure(_linebackend() + [
                "refine", str(log), "--mode", "isam2", "--out", str(map_path), "--quiet"],
                workdir, f"refine_{frames}_{repeat}", args.timeout))
            this = [("refine", line_runs[-1])]
            if args.batch:
                batch_runs.append(measure(_linebackend() + [
                    "refine", str(log), "--mode", "batch", "--out",
                    str(workdir / f"map_batch_{frames}_{repeat}.json"), "--quiet"],
                    workdir, f"batch_{frames}_{repeat}", args.timeout))
                this.append(("batch", batch_runs[-1]))
            point_runs.append(measure(
                [sys.executable, str(POINT_SCRIPT), str(log), str(gt), "--json"],
                workdir, f"point_{frames}_{repeat}", args.timeout))
            this.append(("point", point_runs[-1]))
            for kind, run in this:
                state = "" if run["exit_code"] == 0 else f"  FAILED (exit {run['exit_code']})"
                state += "  (timed out)" if run["timed_out"] else ""
                print(f"{frames:6d} frames  {kind:6s} run {repeat + 1}/{args.repeats}: "
                      f"{run['seconds']:8.2f} s  peak {run['peak_rss_mb']:7.1f} MB{state}",
                      flush=True)
        runs[frames] = {"base": base, "refine": line_runs, "point": point_runs}
        if args.batch:
            runs[frames]["batch"] = batch_runs
        refine_s, point_s = _median(line_runs, "seconds"), _median(point_runs, "seconds")
        refine_mb, point_mb = _median(line_runs, "peak_rss_mb"), _median(point_runs, "peak_rss_mb")
        base_mb = base["peak_rss_mb"]
        rows.append({
            "frames": frames,
            "observations": observations,
            "refine_s": refine_s,
            "point_s": point_s,
            "ratio": refine_s / point_s,
            "refine_ms_per_frame": 1e3 * refine_s / frames,
            "point_ms_per_frame": 1e3 * point_s / frames,
            "refine_peak_rss_mb": refine_mb,
            "point_peak_rss_mb": point_mb,
            "base_rss_mb": base_mb,
            "refine_kb_per_observation": (refine_mb - base_mb) * 1024 / observations,
            "point_kb_per_observation": (point_mb - base_mb) * 1024 / observations,
            "refine_failures": sum(r["exit_code"] != 0 for r in line_runs),
            "point_failures": sum(r["exit_code"] != 0 for r in point_runs),
        })
        if args.batch:
            batch_s = _median(batch_runs, "seconds")
            rows[-1].update({
                "batch_s": batch_s, "batch_over_refine": batch_s / refine_s,
                "batch_peak_rss_mb": _median(batch_runs, "peak_rss_mb"),
                "batch_failures": sum(r["exit_code"] != 0 for r in batch_runs),
                # per repeat, the batch run against the iSAM2 run just before it
                "batch_over_refine_runs": [b["seconds"] / r["seconds"]
                                           for b, r in zip(batch_runs, line_runs, strict=True)],
            })
        first = rows[0]
        for row in rows:
            row["refine_per_frame_rel"] = row["refine_ms_per_frame"] / first["refine_ms_per_frame"]
            row["point_per_frame_rel"] = row["point_ms_per_frame"] / first["point_ms_per_frame"]
        report = {"rows": rows, "runs": runs, "checks": checks(rows), "settings": settings(args)}
        write_report(report, out)
    return report


def checks(rows: list[dict]) -> list[dict]:
    """Issue 12's checks on the table (two; three with the batch columns)."""
    growth = rows[-1]["refine_per_frame_rel"]
    measured = [r for r in rows if math.isfinite(r["ratio"])] or rows
    worst = max(measured, key=lambda r: r["ratio"])
    missing = len(rows) - len(measured) if measured is not rows else len(rows)
    if len(rows) < 2:  # a size against itself is no growth check: SKIP, not PASS
        per_frame = {"name": f"refine time/frame growth (one size, {rows[0]['frames']} frames: "
                             "nothing to compare)", "value": math.nan, "passed": None}
    else:
        per_frame = {"name": f"refine time/frame at {rows[-1]['frames']} frames <= "
                             f"{MAX_PER_FRAME_GROWTH}x that at {rows[0]['frames']}",
                     "value": growth, "passed": bool(growth <= MAX_PER_FRAME_GROWTH)}
    return [
        per_frame,
        {"name": f"refine <= {MAX_RATIO}x the point pipeline at every size "
                 f"(worst: {worst['frames']} frames"
                 + (f"; {missing} size(s) without a ratio: runs failed" if missing else "")
                 + ")",
         "value": worst["ratio"], "passed": bool(worst["ratio"] <= MAX_RATIO and not missing)},
    ] + ([_batch_check(rows)] if "batch_s" in rows[0] else [])


def _batch_check(rows: list[dict]) -> dict:
    worst = max(rows, key=lambda r: r["batch_over_refine"]
                if math.isfinite(r["batch_over_refine"]) else math.inf)
    failed = any(r["batch_failures"] or not math.isfinite(r["batch_over_refine"]) for r in rows)
    return {"name": f"refine --mode batch <= the iSAM2 mode at every size (worst: "
                    f"{worst['frames']} frames)",
            "value": worst["batch_over_refine"],
            "passed": bool(worst["batch_over_refine"] <= 1.0 and not failed)}


def settings(args) -> dict:
    """What was measured, on what code, under what load."""
    repo = HERE.parent

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", "-C", str(repo), *cmd], capture_output=True,
                                  text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    return {"scene": args.scene, "seed": args.seed, "pixel_sigma": args.pixel_sigma,
            "outlier_rate": args.outlier_rate, "repeats": args.repeats,
            "commit": git("rev-parse", "HEAD"),
            "dirty_files": git("status", "--porcelain", "--untracked-files=no").splitlines(),
            "load_average_at_end": list(os.getloadavg()), "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


COLUMNS = [
    ("frames", "frames", "{:d}"), ("observations", "observations", "{:d}"),
    ("refine_s", "refine s", "{:.2f}"), ("point_s", "point s", "{:.2f}"),
    ("ratio", "ratio", "{:.2f}×"),
    ("refine_ms_per_frame", "refine ms/frame", "{:.1f}"),
    ("point_ms_per_frame", "point ms/frame", "{:.1f}"),
    ("refine_per_frame_rel", "refine per-frame rel.", "{:.2f}×"),
    ("point_per_frame_rel", "point per-frame rel.", "{:.2f}×"),
    ("refine_peak_rss_mb", "refine peak RSS MB", "{:.0f}"),
    ("point_peak_rss_mb", "point peak RSS MB", "{:.0f}"),
    ("base_rss_mb", "base RSS MB", "{:.0f}"),
    ("refine_kb_per_observation", "refine KB/obs", "{:.2f}"),
    ("point_kb_per_observation", "point KB/obs", "{:.2f}"),
]


def _cell(value, fmt: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "–"
    return fmt.format(value)


BATCH_COLUMNS = [("batch_s", "batch s", "{:.2f}"),
                 ("batch_over_refine", "batch / refine", "{:.2f}×")]


def table_markdown(rows: list[dict]) -> str:
    """The table as Markdown (with the batch columns after ``ratio`` when measured)."""
    columns = list(COLUMNS)
    if rows and "batch_s" in rows[0]:
        columns[5:5] = BATCH_COLUMNS
    lines = ["| " + " | ".join(title for _, title, _ in columns) + " |",
             "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[k], f) for k, _, f in columns) + " |")
    return "\n".join(lines)


def check_lines(report: dict) -> list[str]:
    """The PASS/FAIL lines."""
    def state(c: dict) -> str:
        return "SKIP" if c["passed"] is None else "PASS" if c["passed"] else "FAIL"

    return [f"{state(c)}: {c['name']}"
            + ("" if c["passed"] is None else f" ({c['value']:.2f}x)" if math.isfinite(c["value"])
               else " (no value: runs failed)")
            for c in report["checks"]]


def plot(rows: list[dict], path: Path) -> bool:
    """Frames against ms per frame for both pipelines (False when matplotlib is missing)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    frames = [r["frames"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    ax.plot(frames, [r["refine_ms_per_frame"] for r in rows], "o-",
            label="linebackend refine --mode isam2")
    ax.plot(frames, [r["point_ms_per_frame"] for r in rows], "s-",
            label="C++ point pipeline (GenericProjectionFactorCal3_S2)")
    first = rows[0]["refine_ms_per_frame"]
    ax.axhline(MAX_PER_FRAME_GROWTH * first, color="grey", ls=":", lw=1,
               label=f"{MAX_PER_FRAME_GROWTH}× refine at {frames[0]} frames")
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(frames, [str(f) for f in frames])
    ax.set_ylim(bottom=0)
    ax.set_xlabel("frames (growing warehouse scene)")
    ax.set_ylabel("whole process, ms per frame")
    ax.set_title("Time per frame as the log grows", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return True


def write_report(report: dict, out: Path) -> None:
    """bench_scale.json, bench_scale.md and bench_scale.png in ``out``."""
    png = out / "bench_scale.png"
    plotted = plot(report["rows"], png)
    s = report["settings"]
    md = [f"# bench_scale: {s['scene']} (seed {s['seed']}, σ {s['pixel_sigma']:g} px, "
          f"{100 * s['outlier_rate']:g} % wrong associations)", "",
          f"{s['date']}, commit `{s['commit'][:12]}`"
          + (f" (+{len(s['dirty_files'])} modified files)" if s["dirty_files"] else "")
          + f", {s['repeats']} run(s) per cell (medians), load average at the end "
          + ", ".join(f"{x:.2f}" for x in s["load_average_at_end"]) + f" on {s['cpus']} CPUs.",
          "", "Whole processes, wall time; peak RSS of each process; KB/obs = (peak RSS − "
          "base process RSS) / observations, base = importing gtsam + linebackend and reading "
          "the log.", "", table_markdown(report["rows"]), ""]
    md += [f"- {line}" for line in check_lines(report)]
    md += ["", "![ms per frame](bench_scale.png)" if plotted
           else "*Plot skipped: matplotlib is not installed.*", ""]
    (out / "bench_scale.md").write_text("\n".join(md))
    (out / "bench_scale.json").write_text(json.dumps(report, indent=1))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--cache", default=str(DEFAULT_CACHE),
                        help=f"directory of the simulated logs (default {DEFAULT_CACHE})")
    parser.add_argument("--out", help="report directory (default: CACHE/report)")
    parser.add_argument("--scene", default="warehouse")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pixel-sigma", type=float, default=0.8)
    parser.add_argument("--outlier-rate", type=float, default=0.05)
    parser.add_argument("--batch", action="store_true",
                        help="also measure refine --mode batch (and check batch <= isam2)")
    parser.add_argument("--timeout", type=float,
                        help="kill a run after this many seconds (counted as failed)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or any(f < 2 for f in args.frames):
        parser.error("--repeats must be >= 1 and every --frames >= 2")
    args.frames = sorted(set(args.frames))
    if args.out is None:
        args.out = str(Path(args.cache) / "report")
    report = bench(args)
    out = Path(args.out)
    print()
    print(table_markdown(report["rows"]))
    print()
    for line in check_lines(report):
        print(line)
    print(f"\nwritten: {out / 'bench_scale.md'}, {out / 'bench_scale.json'}, "
          f"{out / 'bench_scale.png'}")


if __name__ == "__main__":
    main()
