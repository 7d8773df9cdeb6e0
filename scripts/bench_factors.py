#!/usr/bin/env python
"""Benchmark: our line factor against an empty CustomFactor and GTSAM's C++ point factor.

All three graphs have the same number of factors on the same kind of variables (one Pose3 per
camera, one landmark per factor's line or point), measured side by side in one run; the script
prints the median µs per factor over repeats and the ratios. Per repeat, in this order:
``linearize`` at the base ``gtsam.Values`` (our cache was left at other values by the previous
repeat, so it is refreshed: every factor computed again), then untimed a second time (our
factor keeps its Jacobians in C++ from this one on) and ``linearize(3rd)`` a third (cache
valid: only the per-factor checks, and the kept Jacobians handed over — what iSAM2's batch
steps do to factors whose variables did not move), ``error`` there, then the
``(new)`` columns at freshly perturbed copies, as every Levenberg–Marquardt iteration and trial
step does; the ``frozen`` columns the same inside ``LineReprojectionBatch.frozen(values)``, as
our iSAM2 runner and Levenberg–Marquardt evaluate (each variable checked once, not per factor).

Usage: ``python scripts/bench_factors.py [--factors N] [--repeats R]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import gtsam
import numpy as np

from linebackend.factors.keys import line_u_key, line_w_key, pose_key
from linebackend.factors.line_reprojection import LineReprojectionBatch

POSE_DOF = 6


def build(n_factors: int, n_cameras: int, rng: np.random.Generator):
    calibration = gtsam.Cal3_S2(458.6, 457.3, 0.0, 367.2, 248.4)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    values = gtsam.Values()
    for i in range(n_cameras):
        world_T_camera = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.1, 3)),
                                     np.array([0.2 * i, 0.0, 0.0]))
        values.insert(pose_key(i), world_T_camera)
    n_lines = n_factors // 10
    for j in range(n_lines):
        values.insert(line_u_key(j), gtsam.Rot3.Expmap(rng.normal(0, 1.0, 3)))
        values.insert(line_w_key(j), gtsam.Rot2(rng.uniform(0.2, 1.3)))
        values.insert(gtsam.symbol("l", j), gtsam.Point3(*rng.normal(0, 1, 2), 5.0))

    batch = LineReprojectionBatch()
    line_graph = gtsam.NonlinearFactorGraph()
    empty_graph = gtsam.NonlinearFactorGraph()
    point_graph = gtsam.NonlinearFactorGraph()
    J_pose, J_u, J_w, zero_error = np.zeros((2, 6)), np.zeros((2, 3)), np.zeros((2, 1)), np.zeros(2)

    def empty(this, v, H):
        if H is not None:
            H[0] = J_pose
            H[1] = J_u
            H[2] = J_w
        return zero_error

    for k in range(n_factors):
        i, j = k % n_cameras, k % n_lines
        start, end = rng.uniform(0, 480, 2), rng.uniform(0, 480, 2)
        keys = (pose_key(i), line_u_key(j), line_w_key(j))
        line_graph.add(batch.factor(*keys, calibration, start, end, noise))
        empty_graph.add(gtsam.CustomFactor(noise, list(keys), empty))
        point_graph.add(gtsam.GenericProjectionFactorCal3_S2(
            gtsam.Point2(*start), noise, pose_key(i), gtsam.symbol("l", j), calibration))
    return values, line_graph, empty_graph, point_graph, batch


def perturb(values: gtsam.Values, rng: np.random.Generator) -> gtsam.Values:
    """A copy of ``values`` with every variable moved by a small random tangent step."""
    delta = gtsam.VectorValues()
    for key in values.keys():
        dim = {"x": POSE_DOF, "u": 3, "w": 1, "l": 3}[chr(gtsam.Symbol(key).chr())]
        delta.insert(key, rng.normal(0.0, 1e-3, dim))
    return values.retract(delta)


def _frozen(graph, values, batch, evaluate):
    """``evaluate()`` inside ``batch.frozen(values)`` (a no-op for the graphs without our factor,
    whose cost it does not change), as our Levenberg–Marquardt evaluates."""
    with batch.frozen(values):
        return evaluate()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--factors", type=int, default=6000)
    parser.add_argument("--cameras", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=21)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    values, line_graph, empty_graph, point_graph, batch = build(args.factors, args.cameras, rng)
    n = args.factors
    perturbed = [perturb(values, rng) for _ in range(args.repeats + 1)]

    graphs = {"empty CustomFactor": empty_graph, "line factor (ours)": line_graph,
              "C++ point factor": point_graph}
    columns = ("linearize", "linearize(3rd)", "error", "linearize(new)", "error(new)",
               "linearize(new,frozen)", "error(new,frozen)")
    perturbed_frozen = [perturb(values, rng) for _ in range(2 * args.repeats)]
    # Interleaved: in every repeat each graph runs each case back to back, so load on this
    # shared machine hits all of them alike; ratios are medians of per-repeat ratios.
    samples = {name: {c: [] for c in columns} for name in graphs}
    for graph in graphs.values():
        graph.linearize(values)  # warm up
    for r in range(args.repeats):
        new_values = perturbed[r]
        for name, graph in graphs.items():
            cases = {"linearize": lambda g=graph: g.linearize(values),
                     "linearize(3rd)": lambda g=graph: g.linearize(values),
                     "error": lambda g=graph: g.error(values),
                     "linearize(new)": lambda g=graph, v=new_values: g.linearize(v),
                     "error(new)": lambda g=graph, v=perturbed[r + 1]: g.error(v),
                     "linearize(new,frozen)": lambda g=graph, v=perturbed_frozen[2 * r]:
                         _frozen(g, v, batch, lambda: g.linearize(v)),
                     "error(new,frozen)": lambda g=graph, v=perturbed_frozen[2 * r + 1]:
                         _frozen(g, v, batch, lambda: g.error(v))}
            for column in columns:
                if column == "linearize(3rd)":
                    graph.linearize(values)  # the second, untimed
                start = time.perf_counter()
                cases[column]()
                samples[name][column].append((time.perf_counter() - start) / n * 1e6)

    print(f"{n} factors, {args.cameras} cameras, {args.repeats} interleaved repeats; "
          "median µs per factor\n")
    width = max(len(c) for c in columns) + 2
    print(f"{'':<22}" + "".join(f"{c:>{width}}" for c in columns))
    for name in graphs:
        print(f"{name:<22}" + "".join(f"{statistics.median(samples[name][c]):>{width}.2f}"
                                      for c in columns))
    print()
    ours = samples["line factor (ours)"]
    for reference in ("empty CustomFactor", "C++ point factor"):
        ratios = [statistics.median(o / b for o, b in zip(ours[c], samples[reference][c]))
                  for c in columns]
        print(f"{'ours / ' + reference:<22}" + "".join(f"{x:>{width - 1}.2f}x" for x in ratios))
    print("\ntargets: linearize <= 3x and error <= 4x the empty CustomFactor")

if __name__ == "__main__":
    main()
