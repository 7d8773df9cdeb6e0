"""Where iSAM2's time and memory go: the line backend's Bayes tree against the point pipeline's.

Usage: python scripts/bench_tree.py LOG GT [--at 250 500 1000] [--json OUT]

Runs, each in a process of its own, the line backend's frame steps (``IsamRunner.step``, no
final convergence) and ``scripts/point_pipeline.py`` (C++ point factors, same frames and pose
factors) on the same log. At the frames given by ``--at`` (default: a quarter, half, three
quarters and all of the log) each writes its Bayes tree (``ISAM2.saveGraph``, a clique per
node: frontal keys, then the separator after ``:``) and the table reports, per pipeline:

- ``rss MB``: the process's resident memory then (``VmRSS``), and its peak so far (``ru_maxrss``);
- ``cliques``, the largest and the mean separator in *dimensions* (a pose 6, a line 3 + 1 for its
  ``U`` and ``W``, a point 3);
- ``cond MB``: the conditionals (frontal × (frontal + separator) doubles per clique);
- ``sep MB``: the separator marginals iSAM2 keeps per clique for its incremental updates
  (``cachedFactor_``, a dense Hessian: separator² doubles) — where its memory goes;
- ``Gflop``: the Cholesky flops of eliminating the whole tree, ((F + S)³ − S³) / 3 per clique.

and, over all updates up to the last checkpoint, the update time split: batch steps
(``ISAM2Result.getBatchReorderTriggered``), updates that also removed factors (the online
gate's removals ride on the next frame's update, and GTSAM forces the removed factors' keys
into the root with the new ones), and the rest. Measured on the growing warehouse log: see
docs/backend.md, "Where iSAM2's time and memory go".
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: Tangent dimension of a variable by its key's symbol character.
DIMENSIONS = {"x": 6, "u": 3, "w": 1, "l": 3}


def tree_stats(dot_text: str) -> dict:
    """Clique statistics of a Bayes tree in ``ISAM2.saveGraph``'s dot format (see the docstring)."""
    cliques = []
    for match in re.finditer(r'label="([^"]*)"', dot_text):
        frontal_text, _, separator_text = match.group(1).partition(":")
        frontal = [k.strip() for k in frontal_text.split(",") if k.strip()]
        separator = [k.strip() for k in separator_text.split(",") if k.strip()]
        cliques.append((sum(DIMENSIONS[k[0]] for k in frontal),
                        sum(DIMENSIONS[k[0]] for k in separator)))
    if not cliques:
        return {"cliques": 0, "max_sep_dim": 0, "mean_sep_dim": 0.0, "cond_mb": 0.0,
                "sep_mb": 0.0, "gflop": 0.0}
    return {
        "cliques": len(cliques),
        "max_sep_dim": max(s for _, s in cliques),
        "mean_sep_dim": sum(s for _, s in cliques) / len(cliques),
        "cond_mb": sum(f * (f + s) for f, s in cliques) * 8 / 2**20,
        "sep_mb": sum(s * s for _, s in cliques) * 8 / 2**20,
        "gflop": sum((f + s) ** 3 - s**3 for f, s in cliques) / 3e9,
    }


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _checkpoint(isam, frame: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tree.dot"
        isam.saveGraph(str(path))
        stats = tree_stats(path.read_text())
    return {"frame": frame, "rss_mb": _rss_mb(),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **stats}


def _split(updates) -> dict:
    """Update seconds: batch steps, updates with removals (not batch), the rest."""
    out = {"updates": len(updates), "total_s": 0.0, "batch_n": 0, "batch_s": 0.0,
           "removal_n": 0, "removal_s": 0.0, "other_s": 0.0}
    for seconds, batch, removals in updates:
        out["total_s"] += seconds
        if batch:
            out["batch_n"] += 1
            out["batch_s"] += seconds
        elif removals:
            out["removal_n"] += 1
            out["removal_s"] += seconds
        else:
            out["other_s"] += seconds
    return out


def run_line(log: str, at: list[int]) -> dict:
    from linebackend.graph import GraphBuilder
    from linebackend.isam import IsamRunner
    from linebackend.segment_log import read_segment_log

    header, frames, _ = read_segment_log(log)
    builder = GraphBuilder(header)
    runner = IsamRunner(builder)
    points, wanted = [], set(at)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for count, frame in enumerate(frames, start=1):
            runner.step(frame)
            if count in wanted:
                points.append(_checkpoint(runner.isam, count))
            if count >= max(at):
                break
    seconds = time.perf_counter() - start
    updates = [(u.update_seconds, u.batch_reorder, u.removed_factors) for u in runner.updates]
    return {"pipeline": "line", "steps_s": seconds, "checkpoints": points, **_split(updates)}


def run_point(log: str, gt: str, at: list[int]) -> dict:
    sys.path.insert(0, str(HERE))
    from point_pipeline import run_point_pipeline

    points, wanted, updates, count = [], set(at), [], [0]

    def on_update(frame, isam, result, seconds):
        count[0] += 1
        updates.append((seconds, bool(result.getBatchReorderTriggered()), 0))
        if count[0] in wanted:
            points.append(_checkpoint(isam, count[0]))

    report = run_point_pipeline(log, gt, on_update=on_update)
    return {"pipeline": "point", "steps_s": report["seconds"], "checkpoints": points,
            **_split(updates)}


def _child(args) -> None:
    at = [int(a) for a in args.at]
    result = run_line(args.log, at) if args.child == "line" else run_point(args.log, args.gt, at)
    print(json.dumps(result))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("gt")
    parser.add_argument("--at", nargs="+", type=int, help="frame counts of the checkpoints")
    parser.add_argument("--json", help="write both reports here")
    parser.add_argument("--child", choices=["line", "point"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _child(args)
        return
    if not args.at:
        sys.path.insert(0, str(HERE.parent))
        from linebackend.segment_log import read_segment_log

        n = len(read_segment_log(args.log)[1])
        args.at = sorted({max(1, n * k // 4) for k in (1, 2, 3, 4)})
    reports = []
    for pipeline in ("line", "point"):
        done = subprocess.run(
            [sys.executable, __file__, args.log, args.gt, "--child", pipeline, "--at",
             *map(str, args.at)], capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"bench_tree: the {pipeline} run failed:\n{done.stderr}")
        reports.append(json.loads(done.stdout.strip().splitlines()[-1]))
    print("| pipeline | frames | rss MB | peak MB | cliques | max sep dim | mean sep dim | "
          "cond MB | sep MB | Gflop |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for report in reports:
        for c in report["checkpoints"]:
            print(f"| {report['pipeline']} | {c['frame']} | {c['rss_mb']:.0f} | "
                  f"{c['peak_rss_mb']:.0f} | {c['cliques']} | {c['max_sep_dim']} | "
                  f"{c['mean_sep_dim']:.1f} | {c['cond_mb']:.1f} | {c['sep_mb']:.1f} | "
                  f"{c['gflop']:.2f} |")
    print()
    print("| pipeline | updates | update s | batch steps (s) | with removals (s) | other s | "
          "frame steps s |")
    print("|---|---|---|---|---|---|---|")
    for r in reports:
        print(f"| {r['pipeline']} | {r['updates']} | {r['total_s']:.2f} | {r['batch_n']} "
              f"({r['batch_s']:.2f}) | {r['removal_n']} ({r['removal_s']:.2f}) | "
              f"{r['other_s']:.2f} | {r['steps_s']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(reports, indent=1))


if __name__ == "__main__":
    main()
