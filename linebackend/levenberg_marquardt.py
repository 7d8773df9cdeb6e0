"""Levenberg–Marquardt on a ``gtsam.NonlinearFactorGraph``, evaluated at Python-held Values.

Why not ``gtsam.LevenbergMarquardtOptimizer``: it evaluates the factors at ``Values`` objects of
its own (the current state, each trial step), and pybind11 *copies* a ``Values`` that has no
Python object into every ``gtsam.CustomFactor`` callback — the whole estimate, once per factor
evaluation. On the 150-frame room log that copying was about 45 % of ``refine``'s time (``perf``:
``Values::insert``, ``malloc``/``free``), the final convergence of iSAM2 mode most of it. Here
linearisation and error evaluation are called from Python on Python objects, so the callbacks
receive those objects; GTSAM still does all the linear algebra (linearize, eliminate, retract).

The algorithm is GTSAM's LM with its default (fixed-factor) λ schedule: at each iteration
linearise at the estimate, solve the damped normal equations ``(JᵀJ + λD) δ = −Jᵀe`` (``D`` the
identity, or with ``diagonal_damping`` the diagonal of ``JᵀJ`` clamped to
[``min_diagonal``, ``max_diagonal``]); a step is accepted when the cost does not increase and the
model fidelity (actual / predicted decrease) is at least ``min_model_fidelity`` — then
``λ /= lambda_factor`` — else ``λ *= lambda_factor`` and the step is retried, giving up when λ
exceeds ``lambda_upper_bound`` (after a rejection λ is at least ``rejection_lambda_floor``,
if set). A singular damped system (``IndeterminantLinearSystem``) counts
as a rejected step. Convergence: relative or absolute cost decrease at most the tolerances.
An optional ``refine`` step after an accepted one whose fidelity was poor (e.g. landmarks
refined alone at the new poses) is kept only where it does not raise the cost; the decrease
tested for convergence is that of the whole iteration.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field

import gtsam
import numpy as np


@dataclass(frozen=True)
class LMParams:
    """Parameters (GTSAM's ``LevenbergMarquardtParams`` defaults)."""

    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_upper_bound: float = 1e5
    min_model_fidelity: float = 1e-3
    diagonal_damping: bool = False
    min_diagonal: float = 1e-6
    max_diagonal: float = 1e32
    #: "fixed": GTSAM's schedule (λ ÷ or × ``lambda_factor``); "nielsen": λ × max(1/3,
    #: 1 − (2ρ − 1)³) after an accepted step of gain ratio ρ, × ν (ν = 2, doubling while steps
    #: fail) after a rejected one (Madsen, Nielsen & Tingleff, *Methods for non-linear least
    #: squares problems*, 2004, §3.2) — no alternation between a rejected near-Gauss–Newton
    #: step and an accepted damped one when one direction is strongly non-linear.
    lambda_schedule: str = "fixed"
    lambda_lower_bound: float = 1e-12
    #: ``refine`` (see :func:`levenberg_marquardt`) runs after an accepted step whose model
    #: fidelity (actual / predicted decrease) is below this: where the quadratic model failed
    #: (measured, warehouse logs: refining after every step made the well-modelled 1000-frame
    #: log's first round 13 iterations instead of 8; after poorly modelled steps only, that
    #: log is unchanged and the 2000-frame log's first round 22 → 6).
    refine_below_fidelity: float = 0.5
    #: Stop ("stalled") after ``stall_iterations`` accepted steps in a row that each lowered
    #: the cost by at most this fraction of it (``None``: off): a crawl along a curved valley
    #: of weakly determined variables, which the caller finishes otherwise (e.g. the pose
    #: steps after the final LM).
    stall_relative_tol: float | None = None
    stall_iterations: int = 3
    #: After a rejected step λ is at least this (``None``: the schedule alone). With diagonal
    #: damping λ is the damping relative to each variable's own curvature, and below about
    #: 1e-3 it hardly changes the step of the few directions whose quadratic model failed:
    #: the schedule's doublings from a small λ then re-solve nearly the same step again and
    #: again (measured, growing warehouse 2000 frames, the final LM: rejected at λ = 2.4e-7,
    #: 4.9e-7, 1.9e-6, 1.6e-5 and 2.5e-4 with the same predicted decrease within 50 %, accepted
    #: at 8.0e-3; docs/backend.md, "The final LM's rejected steps").
    rejection_lambda_floor: float | None = None


@dataclass
class LMResult:
    """The optimum found, the iterations taken (accepted steps) and the cost after each."""

    values: gtsam.Values
    iterations: int
    error: float
    costs: list[float] = field(default_factory=list)
    #: Why it stopped: "converged", "stalled", "max_iterations" or "lambda_upper_bound".
    stop: str = "converged"
    #: Damped linear systems solved (accepted and rejected trial steps).
    solves: int = 0
    #: Accepted steps after which ``refine`` lowered the cost further (or kept it).
    refined: int = 0
    #: λ of every solve, in order (accepted and rejected trial steps).
    lambdas: list[float] = field(default_factory=list)


def is_indeterminant(exc: BaseException) -> bool:
    """Whether ``exc`` is GTSAM's ``IndeterminantLinearSystemException`` (a ``RuntimeError``)."""
    text = str(exc)
    return "Indeterminate linear system" in text or "Indeterminant" in text


def _damping_diagonals(
    linear: gtsam.GaussianFactorGraph, keys: list[int], zero: gtsam.VectorValues,
    params: LMParams,
) -> list[tuple[int, np.ndarray]]:
    """Per variable the diagonal ``D`` of the damping term (identity or clamped diag(JᵀJ)).

    diag(JᵀJ) is the column sums of the squared whitened Jacobian, read in one call from
    ``sparseJacobian_`` (triplets [row, column, value], 1-based, columns in sorted key order,
    each key's block as wide as its dimension, the right-hand side as the last column).
    """
    dims = {key: zero.at(key).shape[0] for key in keys}
    if not params.diagonal_damping:
        return [(key, np.ones(dims[key])) for key in keys]
    triplets = linear.sparseJacobian_()
    ordered = sorted(linear.keys())
    starts = np.cumsum([0] + [dims[key] for key in ordered])
    columns = triplets[1].astype(np.int64) - 1
    squares = np.bincount(columns, weights=triplets[2] ** 2, minlength=int(starts[-1]) + 1)
    diagonal = {key: squares[starts[i]:starts[i + 1]] for i, key in enumerate(ordered)}
    return [(key, np.clip(diagonal.get(key, np.zeros(dims[key])), params.min_diagonal,
                          params.max_diagonal)) for key in keys]


def _not_frozen(values: gtsam.Values) -> AbstractContextManager:  # noqa: ARG001
    return contextlib.nullcontext()


def bound_block_steps(delta: gtsam.VectorValues, blocks, limit: float) -> gtsam.VectorValues:
    """Shorten each block's part of ``delta`` to at most ``limit`` (Euclidean norm).

    ``blocks`` are tuples of keys (e.g. a line landmark's ``U`` and ``W``); a block whose
    keys are not all in ``delta`` is left alone. ``delta`` is modified and returned.
    """
    shortened = gtsam.VectorValues()
    for keys in blocks:
        if not all(delta.exists(key) for key in keys):
            continue
        parts = [delta.at(key) for key in keys]
        norm = float(np.sqrt(sum(float(part @ part) for part in parts)))
        if norm > limit:
            for key, part in zip(keys, parts, strict=True):
                shortened.insert(key, part * (limit / norm))
    if shortened.size():
        delta.update(shortened)
    return delta


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    params: LMParams = LMParams(),  # noqa: B008 - frozen dataclass
    on_iteration: Callable[[gtsam.Values], None] | None = None,
    frozen: Callable[[gtsam.Values], AbstractContextManager] | None = None,
    step_converged: Callable[[gtsam.VectorValues], bool] | None = None,
    bound_step: Callable[[gtsam.VectorValues], gtsam.VectorValues] | None = None,
    error_of: Callable[[gtsam.Values], float] | None = None,
    refine: Callable[[gtsam.Values, gtsam.VectorValues], gtsam.Values | None] | None = None,
) -> LMResult:
    """Minimise ``graph.error`` from ``initial`` (see the module docstring).

    ``on_iteration`` receives the estimate after every accepted step. ``initial`` is not
    modified; the result's values hold exactly the keys of ``initial``. ``frozen(values)``, if
    given, wraps every evaluation of the graph at ``values`` (which is not modified meanwhile),
    e.g. :meth:`linebackend.factors.line_reprojection.LineReprojectionBatch.frozen`.
    ``step_converged(delta)``, if given, must also hold for the absolute tolerance to stop LM
    (e.g. the poses no longer move: a cost that decreases slowly while the trajectory still
    moves along a weakly constrained direction is not converged); the relative tolerance
    stops it regardless. ``bound_step(delta)``, if given, may shorten parts of each solved
    step (a trust region per block of variables, e.g. :func:`bound_block_steps`); the step
    taken, its predicted decrease and its fidelity are then those of the shortened step.
    ``error_of(values)``, if given, computes ``graph.error(values)`` (e.g. without a Python
    callback per factor); it must be the same function. ``refine(values, delta)``, if given,
    is called after an accepted step ``delta`` whose fidelity is below
    ``params.refine_below_fidelity`` and may return other values (same keys),
    taken when their cost is not higher (counted in :attr:`LMResult.refined`).
    """
    if frozen is None:
        frozen = _not_frozen

    def graph_error(at: gtsam.Values) -> float:
        if error_of is not None:
            return float(error_of(at))
        with frozen(at):
            return float(graph.error(at))

    values = initial
    error = graph_error(values)
    result = LMResult(values=values, iterations=0, error=error)
    if graph.size() == 0 or error <= 0.0:
        return result
    if params.lambda_schedule not in ("fixed", "nielsen"):
        raise ValueError(f"unknown lambda_schedule {params.lambda_schedule!r}")
    nielsen = params.lambda_schedule == "nielsen"
    lam = params.lambda_initial
    nu = 2.0
    keys = list(values.keys())
    start_zero = values.zeroVectors()
    units = {dim: gtsam.noiseModel.Unit.Create(dim)
             for dim in {start_zero.at(key).shape[0] for key in keys}}
    ordering = None
    small_in_a_row = 0
    while result.iterations < params.max_iterations:
        with frozen(values):
            linear = graph.linearize(values)
        zero = values.zeroVectors()
        # Per variable: sqrt(D), and the constant parts of its damping factor.
        damping = [(key, np.sqrt(d), np.zeros(d.shape[0]), units[d.shape[0]])
                   for key, d in _damping_diagonals(linear, keys, zero, params)]
        linear_error_at_zero = float(linear.error(zero))
        while True:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            root_lambda = np.sqrt(lam)
            for key, root_d, zeros, unit in damping:
                damped.add(gtsam.JacobianFactor(key, np.diag(root_lambda * root_d), zeros, unit))
            result.solves += 1
            result.lambdas.append(lam)
            if ordering is None:  # the structure is fixed: one COLAMD ordering for every solve
                ordering = gtsam.Ordering.ColamdGaussianFactorGraph(damped)
            try:
                delta = damped.optimize(ordering)
            except RuntimeError as exc:
                if not is_indeterminant(exc):
                    raise
                delta = None
            if delta is not None and bound_step is not None:
                delta = bound_step(delta)
            if delta is not None:
                candidate = values.retract(delta)
                new_error = graph_error(candidate)
                predicted = linear_error_at_zero - float(linear.error(delta))
                actual = error - new_error
                fidelity = actual / predicted if predicted > 0.0 else (1.0 if actual >= 0 else -1)
                good = actual >= 0.0 and fidelity >= params.min_model_fidelity
                if np.isfinite(new_error) and good:
                    if nielsen:
                        lam = max(params.lambda_lower_bound,
                                  lam * max(1.0 / 3.0, 1.0 - (2.0 * fidelity - 1.0) ** 3))
                        nu = 2.0
                    else:
                        lam = lam / params.lambda_factor
                    break
            if nielsen:
                lam *= nu
                nu *= 2.0
            else:
                lam *= params.lambda_factor
            if params.rejection_lambda_floor is not None:
                lam = max(lam, params.rejection_lambda_floor)
            if lam >= params.lambda_upper_bound:
                result.stop = "lambda_upper_bound"
                result.values, result.error = values, error
                return result
        previous = error
        values, error = candidate, new_error
        if refine is not None and fidelity < params.refine_below_fidelity:
            refined = refine(values, delta)
            if refined is not None:
                refined_error = graph_error(refined)
                if refined_error <= error:
                    values, error = refined, refined_error
                    result.refined += 1
        result.iterations += 1
        result.costs.append(error)
        if on_iteration is not None:
            on_iteration(values)
        decrease = previous - error
        small = decrease <= params.absolute_error_tol and (
            step_converged is None or step_converged(delta))
        if error <= 0.0 or small or decrease <= params.relative_error_tol * previous:
            result.values, result.error, result.stop = values, error, "converged"
            return result
        if params.stall_relative_tol is not None:
            small_in_a_row = (small_in_a_row + 1
                              if decrease <= params.stall_relative_tol * previous else 0)
            if small_in_a_row >= params.stall_iterations:
                result.values, result.error, result.stop = values, error, "stalled"
                return result
    result.values, result.error, result.stop = values, error, "max_iterations"
    return result
