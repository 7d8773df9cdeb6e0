"""Micro-benchmark of linebackend.triangulation against the verbatim reference copy.

Records the real inputs of the triangulation functions during ``refine_log`` on a simulated
warehouse log (the graph calls and the calls nested inside the triangulation module), then
times the reference (``tests/_triangulation_reference.py``) and the current module on the same
inputs: each function's total time over all its recorded calls, the median of ``--repeat``
runs, and the ratio reference / new. Also checks that both give the same numbers.

Run from the repository root (nice it on a shared machine)::

    nice -n 10 python scripts/bench_triangulation.py --frames 120
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import linebackend.graph as graph_module  # noqa: E402
import linebackend.triangulation as new  # noqa: E402
import tests._triangulation_reference as reference  # noqa: E402
from linebackend.datasets.synthetic import ObservationConfig, simulate  # noqa: E402
from linebackend.pipeline import refine_log  # noqa: E402

FUNCTIONS = [
    "triangulate_line",
    "consensus_inliers",
    "line_uncertainty",
    "refine_line",
    "line_errors_and_jacobian",
    "reprojection_errors_px",
    "endpoint_points_on_line",
    "backprojection_planes",
    "_conditioned_line",
    "line_from_planes_svd",
    "_cross",
]


def record(frames: int, seed: int, per_function: int) -> dict[str, list]:
    """Inputs of the (reference) triangulation functions during one refine run."""
    calls: dict[str, list] = {name: [] for name in FUNCTIONS}
    originals = {name: getattr(reference, name) for name in FUNCTIONS}

    def wrap(name):
        original = originals[name]

        def recorded(*args, **kwargs):
            if len(calls[name]) < per_function:
                calls[name].append(copy.deepcopy((args, kwargs)))
            return original(*args, **kwargs)

        return recorded

    graph_saved = {}
    # The graph maps statuses of its own module's enum: the reference returns those types.
    shared = ["TriangulationStatus", "TriangulationResult", "LineUncertainty"]
    saved_types = {name: getattr(reference, name) for name in shared}
    try:
        for name in shared:
            setattr(reference, name, getattr(new, name))
        for name in FUNCTIONS:
            setattr(reference, name, wrap(name))
            if hasattr(graph_module, name):
                graph_saved[name] = getattr(graph_module, name)
                setattr(graph_module, name, getattr(reference, name))
        log = simulate("warehouse", frames=frames, seed=seed,
                       config=ObservationConfig(outlier_rate=0.05))
        refine_log(log.header, log.frames)
    finally:
        for name, value in saved_types.items():
            setattr(reference, name, value)
        for name in FUNCTIONS:
            setattr(reference, name, originals[name])
        for name, value in graph_saved.items():
            setattr(graph_module, name, value)
    return calls


def run_all(module, name, calls) -> float:
    function = getattr(module, name)
    t0 = time.perf_counter()
    for args, kwargs in calls:
        try:
            function(*args, **kwargs)
        except ValueError:
            pass
    return time.perf_counter() - t0


def _flat(value):
    if isinstance(value, (tuple, list)):
        return [x for v in value for x in _flat(v)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return [value]
    if isinstance(value, np.ndarray):
        return [value]
    fields = getattr(value, "__dataclass_fields__", None)
    if fields is not None:
        return [x for f in fields for x in _flat(getattr(value, f))]
    if hasattr(value, "value"):  # enum
        return [value.value]
    return [value]


def same(a, b) -> bool:
    """Bit-identical (NaN where NaN) results."""
    fa, fb = _flat(a), _flat(b)
    if len(fa) != len(fb):
        return False
    for x, y in zip(fa, fb):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
                return False
        elif isinstance(x, float) and isinstance(y, float):
            if not (x == y or (np.isnan(x) and np.isnan(y))):
                return False
        elif x != y:
            return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--per-function", type=int, default=2000,
                        help="recorded calls per function (the first ones)")
    args = parser.parse_args()
    calls = record(args.frames, args.seed, args.per_function)
    print(f"warehouse, {args.frames} frames, seed {args.seed}; medians of {args.repeat} runs")
    print(f"{'function':26s} {'calls':>6s} {'ref us/call':>12s} {'new us/call':>12s} "
          f"{'ratio':>6s}  same")
    for name in FUNCTIONS:
        recorded = calls[name]
        if not recorded:
            continue
        identical = True
        for a, k in recorded:
            try:
                r_ref = getattr(reference, name)(*a, **k)
            except ValueError as exc:
                r_ref = ("ValueError", str(exc))
            try:
                r_new = getattr(new, name)(*a, **k)
            except ValueError as exc:
                r_new = ("ValueError", str(exc))
            identical &= same(r_ref, r_new)
        t_ref, t_new = [], []
        for _ in range(args.repeat):
            t_ref.append(run_all(reference, name, recorded))
            t_new.append(run_all(new, name, recorded))
        ref_s, new_s = statistics.median(t_ref), statistics.median(t_new)
        print(f"{name:26s} {len(recorded):6d} {1e6 * ref_s / len(recorded):12.1f} "
              f"{1e6 * new_s / len(recorded):12.1f} {ref_s / new_s:6.2f}  {identical}")


if __name__ == "__main__":
    main()
