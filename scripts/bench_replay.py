"""Replay (``linebackend replay --rrd``, iSAM2) against ``linebackend refine --mode isam2``.

Both are run as whole processes on the same log, alternately (refine, replay, refine, replay,
...) so that a busy machine slows both alike; each log length reports the median wall time of
each, their ratio (the target of issue 12: replay ≤ 1.3× refine) and the recording's size per
frame (linear in frames: the same per frame at every length).

    python scripts/bench_replay.py /tmp/s/w360.jsonl.gz /tmp/s/w1440.jsonl.gz --runs 3
    python scripts/bench_replay.py LOG --gt LOG.gt.json     # with the accuracy plots

A ground truth next to a log (``X.gt.json`` for ``X.jsonl.gz``) is used when found.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr}")
    return time.perf_counter() - start


def _groundtruth(log: Path, given: str | None) -> Path | None:
    if given:
        return Path(given)
    guess = log.parent / (log.name.split(".")[0] + ".gt.json")
    return guess if guess.exists() else None


def bench(log: Path, runs: int, gt: Path | None, extra: list[str]) -> dict:
    """Median wall times of refine and replay on ``log`` and the recording's bytes."""
    exe = [sys.executable, "-m", "linebackend"]
    refine, replay = [], []
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "replay.rrd"
        for _ in range(runs):
            refine.append(_run(exe + ["refine", str(log), "--mode", "isam2", "--quiet",
                                      "--out", str(Path(tmp) / "map.json")]))
            command = exe + ["replay", str(log), "--rrd", str(rrd)] + extra
            if gt is not None:
                command += ["--gt", str(gt)]
            replay.append(_run(command))
        size = rrd.stat().st_size
    frames = _frames(log)
    return {
        "log": log.name,
        "frames": frames,
        "refine_s": statistics.median(refine),
        "replay_s": statistics.median(replay),
        "ratio": statistics.median(r / f for r, f in zip(replay, refine, strict=True)),
        "rrd_mb": size / 1e6,
        "bytes_per_frame": size / max(frames, 1),
        "refine_runs": refine,
        "replay_runs": replay,
    }


def _frames(log: Path) -> int:
    from linebackend.segment_log import read_segment_log

    _, frames, _ = read_segment_log(log)
    return len(frames)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+", help="segment logs, e.g. of several lengths")
    parser.add_argument("--runs", type=int, default=3, help="runs of each (median)")
    parser.add_argument("--gt", default=None, help="ground truth (with a single log)")
    parser.add_argument("--visible-threshold", default=None, help="passed to replay")
    args = parser.parse_args()
    extra = [] if args.visible_threshold is None else ["--visible-threshold",
                                                       args.visible_threshold]
    print("| log | frames | refine [s] | replay --rrd [s] | ratio | .rrd [MB] | bytes/frame |")
    print("|---|---|---|---|---|---|---|")
    for log in map(Path, args.logs):
        gt = _groundtruth(log, args.gt if len(args.logs) == 1 else None)
        row = bench(log, args.runs, gt, extra)
        print(f"| {row['log']} | {row['frames']} | {row['refine_s']:.1f} | {row['replay_s']:.1f}"
              f" | {row['ratio']:.2f} | {row['rrd_mb']:.2f} | {row['bytes_per_frame']:.0f} |",
              flush=True)
        print(f"<!-- runs: refine {[round(t, 1) for t in row['refine_runs']]}, replay "
              f"{[round(t, 1) for t in row['replay_runs']]} -->", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
