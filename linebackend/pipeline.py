"""The backend as a small Python API: read a log, refine it, get and write the map.

The log is refined by iSAM2, batch or odometry only; the map and the trajectory come back as
typed objects (:class:`RefineResult`) and are written atomically (:func:`write_outputs`).

Conventions: poses ``gtsam.Pose3`` T_world_camera; lines Plücker (unit d, m = p × d) in the
world; quaternions in files [qx, qy, qz, qw].

Example
-------
>>> from linebackend.pipeline import RefineConfig, Mode, refine_log, write_outputs
>>> result = refine_log("run.jsonl", config=RefineConfig(mode=Mode.ISAM2))  # doctest: +SKIP
>>> result.stats.landmarks, result.line_map.lines[0].direction           # doctest: +SKIP
>>> write_outputs(result, "map.json", "trajectory.txt")                   # doctest: +SKIP

Modes (:class:`Mode`): ``isam2`` (default) runs :class:`~linebackend.isam.IsamRunner` frame by
frame; ``batch`` builds the same graph from the pose guesses plus triangulation and runs
Levenberg–Marquardt (:func:`~linebackend.batch.run_batch`; ``batch_init=isam2`` starts it from
the iSAM2 estimate instead); ``odometry`` stops after the graph building: the dead-reckoned
poses and the lines triangulated at them (the "odometry alone" reference).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from linebackend.batch import BatchConfig, active_graph, marginal_covariances, run_batch
from linebackend.errors import InputError
from linebackend.extent import ExtentConfig, LineExtent, endpoint_lambdas, line_extents
from linebackend.factors.keys import line_u_key, pose_key
from linebackend.graph import (
    GraphBuilder,
    GraphConfig,
    LineEstimate,
    ObservationState,
)
from linebackend.isam import IsamConfig, IsamRunner
from linebackend.map_io import LineMap, MapLine, MapPose, write_map, write_tum
from linebackend.tracks import TrackReason
from linebackend.triangulation import MAX_LINEARISATION_ASYMMETRY, linearisation_asymmetry
from linebackend.types import Frame, SegmentLogHeader

ProgressCallback = Callable[[int, int], None]


class Mode(enum.Enum):
    """How the log is refined."""

    ISAM2 = "isam2"
    BATCH = "batch"
    ODOMETRY = "odometry"


class BatchInit(enum.Enum):
    """Where the batch refinement starts."""

    GUESS = "guess"  # pose guesses (dead reckoning) and the lines triangulated at them
    ISAM2 = "isam2"  # the iSAM2 estimate


@dataclass(frozen=True)
class RefineConfig:
    """Everything :func:`refine_frames` needs besides the log."""

    mode: Mode = Mode.ISAM2
    graph: GraphConfig = field(default_factory=GraphConfig)
    isam: IsamConfig = field(default_factory=IsamConfig)
    batch: BatchConfig = field(default_factory=BatchConfig)
    batch_init: BatchInit = BatchInit.ISAM2
    covariances: bool = False
    #: batch mode: keep the map after every LM iteration (``RefineResult.iteration_maps``)
    record_iterations: bool = False


@dataclass(frozen=True)
class RefineStats:
    """Statistics of one refinement (written as the map's ``stats``)."""

    mode: str
    frames: int
    landmarks: int
    observations: int
    inlier_observations: int
    outliers_removed: int
    readmitted: int
    landmarks_demoted: int
    #: online readmissions the iSAM2 mode refused and left to ``finish()``, counted per
    #: gate that refused one (gross at iSAM2's linearisation point, or removed again after an
    #: online readmission: :meth:`linebackend.isam.IsamRunner._readmit_fitting`)
    readmissions_deferred: int
    rejected_at_initialisation: int
    unassociated_segments: int
    tracks: int
    #: tracks seen in ≥ min_views frames that are not in the map at all, by reason
    #: (degenerate: motion along the line; too_few_views; inconsistent; ...)
    tracks_never_initialised: int
    never_initialised_reasons: dict[str, int]
    never_initialised_track_ids: list[int]
    observed_track_ids: list[int]
    final_cost: float
    reprojection_rmse_px: float
    isam_recoveries: int
    full_relinearisations: int
    update_median_s: float
    update_p95_s: float
    lm_iterations: int
    stage_seconds: dict[str, float]
    warnings: list[str]
    #: lines in the map (landmarks + line-only estimates), of them line-only, of them weak
    lines_in_map: int = 0
    line_only_lines: int = 0
    weak_lines: int = 0
    #: landmarks seated on another line at the converged poses (GraphBuilder.reseat_landmarks)
    landmarks_reseated: int = 0
    #: segments sharing a track id with another of the same frame (all candidates; the best
    #: fit is kept), and segments skipped for lying far outside the image
    duplicate_segments: int = 0
    segments_outside_image: int = 0

    def to_json(self) -> dict[str, Any]:
        """Return the stats as a JSON-ready dict (non-finite floats become ``None``)."""
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None
        return out


@dataclass(frozen=True, eq=False)
class RefineResult:
    """The refined map, its statistics and per-step diagnostics."""

    line_map: LineMap
    stats: RefineStats
    update_seconds: tuple[float, ...] = ()
    iteration_costs: tuple[float, ...] = ()
    iteration_maps: tuple[LineMap, ...] = ()

    @property
    def trajectory(self) -> tuple[MapPose, ...]:
        """The estimated poses (T_world_camera), in frame order."""
        return self.line_map.poses


def _mode(value: Mode | str) -> Mode:
    try:
        return value if isinstance(value, Mode) else Mode(str(value))
    except ValueError:
        raise InputError(f"unknown mode {value!r} (isam2, batch, odometry)") from None


def map_line_extents(builder: GraphBuilder, entries, estimate: gtsam.Values) -> list:
    """Extents of the map lines from the views that determine them (:mod:`linebackend.extent`).

    ``entries`` are ``(track, LineEstimate)``; one vectorised pass over all their views. An end
    no view places (every ray grazes the line) falls back to the other end, and a line with
    neither to its point closest to its cameras' centroid (a zero-length extent). ``None``
    for a weak line whose views disagree along it (:data:`WEAK_LINE_MAX_SPAN_RATIO`) or that has
    an end no view at ≥ :data:`WEAK_LINE_MIN_RAY_ANGLE_DEG` places: not mapped.
    """
    return map_line_extents_with_reasons(builder, entries, estimate)[0]


def map_line_extents_with_reasons(
    builder: GraphBuilder, entries, estimate: gtsam.Values
) -> tuple[list, list[TrackReason | None]]:
    """:func:`map_line_extents`, and per entry why it has no extent (``None``: it has one).

    ``INCONSISTENT``: a weak line whose views disagree along it; ``DEGENERATE``: a weak line
    with an end no steep view places (its views graze it).
    """
    if not entries:
        return [], []
    # An end is placed from rays at an angle to the line; an error δθ of the line moves it by
    # about ρ·δθ / sin α, so a weak line (direction σ up to several degrees) takes its ends from
    # steeper rays only (WEAK_LINE_MIN_RAY_ANGLE_DEG).
    good = [i for i, (_, line) in enumerate(entries) if line.quality == "good"]
    weak = [i for i, (_, line) in enumerate(entries) if line.quality != "good"]
    out: list[np.ndarray | None] = [np.empty(0)] * len(entries)
    reasons: list[TrackReason | None] = [None] * len(entries)
    for group, min_angle in ((good, ExtentConfig().min_ray_angle_deg),
                             (weak, WEAK_LINE_MIN_RAY_ANGLE_DEG)):
        ends_of, reasons_of = _extents_of(builder, [entries[i] for i in group], estimate,
                                          min_angle)
        for i, ends, reason in zip(group, ends_of, reasons_of, strict=True):
            out[i] = ends
            reasons[i] = reason
    return out, reasons


#: Smallest angle (deg) between a view's endpoint ray and a weak line for that view to place an
#: end of it (measured on the room log, 5 % wrong associations: at the default 5°, weak lines
#: had extents up to 11 m for a 2 m segment; see docs/backend.md).
WEAK_LINE_MIN_RAY_ANGLE_DEG = 20.0
#: A weak line is mapped only if, at each end, a view's ray makes at least this angle (deg) with
#: it (the end then comes from the views at ≥ WEAK_LINE_MIN_RAY_ANGLE_DEG if any, else from
#: those at ≥ this); else its views graze it and it is not mapped (reason ``degenerate``).
#: Measured over the full regression suite (100 runs, 6822 weak lines, 79 of them longer than
#: 1.5× their true segment + 0.3 m, up to 686 m): requiring 5° / 10° / 15° / 20° at both ends
#: leaves 79 / 70 / 47 / 24 of those and keeps 166 / 166 / 166 / 163 of the 166 estimable
#: weak lines (the 3 lost at 20°: clutter, ends seen at 15-19°).
WEAK_LINE_MIN_END_RAY_ANGLE_DEG = 15.0
#: A weak line whose extent is longer than this many times the median part one view saw has
#: views that disagree along it (a wrong line in their common plane): not mapped (reason
#: ``inconsistent``). Measured on the room log: such lines were 17–87° off while claiming a
#: direction σ of 1–5° (their linearised uncertainty is not to be trusted).
WEAK_LINE_MAX_SPAN_RATIO = 3.0


def _agreed_part(d: np.ndarray, m: np.ndarray, lambdas: np.ndarray, sin_angle: np.ndarray,
                 ends: np.ndarray) -> np.ndarray:
    """Return the part of a line every view at ≥ WEAK_LINE_MIN_END_RAY_ANGLE_DEG saw, (2, 3).

    For a weak line whose cost is far from quadratic (its covariance is not to be believed):
    not the union of what the views saw but their intersection, the most inward low end and
    high end (``lambdas``, ``sin_angle``: :func:`linebackend.extent.endpoint_lambdas`, column
    0 the low end). Measured over the full regression suite: of the 46 weak lines longer than
    1.5× their true segment + 0.3 m, 45 had an asymmetry above 0.3 (and 38 of the 186
    estimable weak lines). An empty intersection gives the midpoint (a zero-length extent);
    an end no such view places keeps ``ends``.
    """
    unit = d / np.linalg.norm(d)
    p0 = np.cross(unit, m / np.linalg.norm(d))
    steep = sin_angle >= math.sin(math.radians(WEAK_LINE_MIN_END_RAY_ANGLE_DEG))  # NaN: False
    current = (np.asarray(ends, dtype=float) - p0) @ unit
    low = float(np.max(lambdas[steep[:, 0], 0])) if steep[:, 0].any() else float(current[0])
    high = float(np.min(lambdas[steep[:, 1], 1])) if steep[:, 1].any() else float(current[1])
    if not low <= high:
        low = high = 0.5 * (low + high)
    return p0 + np.array([[low], [high]]) * unit


def _combined_extent(steep: LineExtent, fallback: LineExtent) -> LineExtent:
    """Each end from ``steep`` where its views determine it, else from ``fallback``."""
    take = ~np.asarray(steep.determined, dtype=bool)
    lambdas = np.where(take, fallback.lambdas, steep.lambdas)
    if not lambdas[0] <= lambdas[1]:  # crossed (or NaN): the fallback's whole extent
        return fallback
    pick = take[:, None]
    return LineExtent(
        endpoints_world=np.where(pick, fallback.endpoints_world, steep.endpoints_world),
        endpoint_sigma_m=np.where(take, fallback.endpoint_sigma_m, steep.endpoint_sigma_m),
        views_used=np.where(take, fallback.views_used, steep.views_used),
        determined=np.where(take, fallback.determined, steep.determined),
        lambdas=lambdas,
    )


def _extents_of(builder: GraphBuilder, entries, estimate: gtsam.Values,
                min_ray_angle_deg: float) -> tuple[list, list[TrackReason | None]]:
    if not entries:
        return [], []
    rotations, centres, segments, index, frames = [], [], [], [], []
    for i, (track, line) in enumerate(entries):
        R, t, segs = builder.views(track, list(line.observations), estimate)  # noqa: N806
        rotations.append(R)
        centres.append(t)
        segments.append(segs)
        index.append(np.full(len(segs), i))
        frames.append(np.asarray(track.frames, dtype=np.int64)[list(line.observations)])
    views = (builder.K, np.concatenate(rotations), np.concatenate(centres),
             np.concatenate(segments), np.concatenate(index),
             np.array([line.d for _, line in entries]), np.array([line.m for _, line in entries]))
    # the views that looked at a candidate end vote on it (module extent, rule step 4)
    seen_by = dict(image_size=(builder.header.camera.width, builder.header.camera.height),
                   view_frames=np.concatenate(frames))
    extents = line_extents(*views, ExtentConfig(pixel_sigma=builder.gate_sigma,
                                                min_ray_angle_deg=min_ray_angle_deg), **seen_by)
    undetermined = [i for i, extent in enumerate(extents) if not np.all(extent.determined)]
    if min_ray_angle_deg > WEAK_LINE_MIN_END_RAY_ANGLE_DEG and undetermined:
        # A weak line's end no view at ≥ 20° places comes from the views at ≥ 15°.
        fallback = line_extents(*views, ExtentConfig(
            pixel_sigma=builder.gate_sigma, min_ray_angle_deg=WEAK_LINE_MIN_END_RAY_ANGLE_DEG),
            **seen_by)
        for i in undetermined:
            extents[i] = _combined_extent(extents[i], fallback[i])
    out: list[np.ndarray | None] = []
    reasons: list[TrackReason | None] = []
    for (_track, line), extent, t, R, segs in zip(  # noqa: N806
            entries, extents, centres, rotations, segments, strict=True):
        ends = np.array(extent.endpoints_world, dtype=float)
        if line.quality != "good" and not bool(np.all(extent.determined)):
            # A weak line must have both ends placed by views at an angle to it (see
            # WEAK_LINE_MIN_END_RAY_ANGLE_DEG): an end only grazing rays place is where a
            # line a few degrees off meets nearly parallel rays, anywhere.
            out.append(None)
            reasons.append(TrackReason.DEGENERATE)
            continue
        if line.quality != "good":
            # The views of a weak line must agree on the part of it they saw: a wrong line in
            # the views' common plane (nearly degenerate views) meets their rays far apart.
            lambdas, _, sin_angle, _ = endpoint_lambdas(builder.K, R, t, segs, line.d, line.m)
            spans = np.abs(lambdas[:, 1] - lambdas[:, 0])
            spans = spans[np.isfinite(spans)]
            length = float(np.linalg.norm(ends[1] - ends[0])) if np.all(np.isfinite(ends)) else 0
            if not len(spans) or length > WEAK_LINE_MAX_SPAN_RATIO * float(np.median(spans)):
                out.append(None)
                reasons.append(TrackReason.INCONSISTENT)
                continue
            asymmetry = line.asymmetry  # computed by the quality test at these views, if it ran
            if asymmetry is None:
                asymmetry = linearisation_asymmetry(builder.K, R, t, segs, line.d, line.m)
            if not asymmetry <= MAX_LINEARISATION_ASYMMETRY:
                ends = _agreed_part(line.d, line.m, lambdas, sin_angle, ends)
        finite = np.all(np.isfinite(ends), axis=1)
        if finite.any() and not finite.all():
            ends[~finite] = ends[finite][0]
        elif not finite.any():
            d = line.d / np.linalg.norm(line.d)
            p0 = np.cross(d, line.m)
            c = t.mean(axis=0)
            ends[:] = p0 + ((c - p0) @ d) * d
        out.append(ends)
        reasons.append(None)
    return out, reasons


def _map_line(builder, track, line: LineEstimate, extent, estimate, covariance,
              in_graph) -> MapLine | None:
    d, m = line.d, line.m
    if covariance is None:
        covariance = builder.line_covariance_world(track, list(line.observations), estimate, d, m)
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(m)) and np.all(np.isfinite(extent))):
        return None
    return MapLine(
        id=track.line_id,
        direction=d,
        moment=m,
        endpoints_world=extent,
        observations=len(track),
        inliers=len(line.observations),
        covariance=covariance,
        quality=line.quality,
        in_graph=in_graph,
        direction_sigma_deg=line.uncertainty.direction_sigma_deg,
        position_sigma_m=line.uncertainty.position_sigma_m,
    )


def _line_map(
    builder: GraphBuilder,
    estimate: gtsam.Values,
    pose_covariances: dict[int, np.ndarray],
    line_covariances: dict[int, np.ndarray],
    stats: dict[str, Any],
    use_initial_lines: bool,
    line_only: dict[int, LineEstimate] | None = None,
) -> LineMap:
    """Make the map: poses, the graph's landmarks, the line-only estimates of other tracks.

    ``stats["removed_observations"]`` lists, as ``[frame, row]``, the observations of mapped
    lines that their estimate does not use (removed by the gate, rejected, duplicates).
    """
    poses = tuple(
        MapPose(
            frame=f,
            stamp=builder.stamps[f],
            world_T_camera=estimate.atPose3(pose_key(f)),
            covariance=pose_covariances.get(f),
        )
        for f in builder.frames
    )
    entries = []  # (track, LineEstimate, in_graph)
    for j in sorted(builder.landmarks()):
        if use_initial_lines:
            values = gtsam.Values()
            builder.insert_line(values, j, *builder.initial_lines[j])
            line = builder.line_estimate(j, values, pose_values=estimate)
        elif estimate.exists(line_u_key(j)):
            line = builder.line_estimate(j, estimate)
        else:
            line = None
        if line is not None:
            entries.append((builder.tracks[j], line, True))
    for j, line in sorted((line_only or {}).items()):
        entries.append((builder.tracks[j], line, False))
    extents, reasons = map_line_extents_with_reasons(
        builder, [(track, line) for track, line, _ in entries], estimate)
    lines = []
    removed: list[list[int]] = []
    for (track, line, in_graph), extent, reason in zip(entries, extents, reasons, strict=True):
        if extent is None:  # a weak line whose views disagree along it, or graze it
            if not in_graph:
                builder.tracks.attempt_failed(track, -1, reason, None)
            continue
        covariance = line_covariances.get(track.line_id) if in_graph else None
        entry = _map_line(builder, track, line, extent, estimate, covariance, in_graph)
        if entry is None:
            continue
        lines.append(entry)
        used = set(line.observations)
        removed.extend([track.frames[k], track.rows[k]] for k in range(len(track)) if k not in used)
    stats = dict(stats)
    stats.setdefault("removed_observations", removed)
    return LineMap(poses=poses, lines=tuple(lines), stats=stats)


def _reprojection_rmse(builder: GraphBuilder, estimate: gtsam.Values, initial_lines: bool) -> float:
    pairs = [
        (j, obs)
        for j in builder.landmarks()
        for obs, s in enumerate(builder.tracks[j].states)
        if s is ObservationState.ACTIVE
    ]
    if not pairs:
        return math.nan
    if initial_lines:
        values = gtsam.Values()
        for f in builder.frames:
            values.insert(pose_key(f), estimate.atPose3(pose_key(f)))
        for j in builder.landmarks():
            builder.insert_line(values, j, *builder.initial_lines[j])
        estimate = values
    # |e|² over the 2 endpoints of each observation: per-endpoint RMSE in pixels
    return float(np.sqrt(np.mean(builder.squared_errors_px(pairs, estimate)) / 2.0))


def refine_frames(
    header: SegmentLogHeader,
    frames: Iterable[Frame],
    config: RefineConfig = RefineConfig(),  # noqa: B008 - frozen dataclass
    progress: ProgressCallback | None = None,
    total_frames: int | None = None,
) -> RefineResult:
    """Refine the frames of a log (see the module docstring for the modes)."""
    mode = _mode(config.mode)
    t_start = time.perf_counter()
    stage: dict[str, float] = {}
    builder = GraphBuilder(header, config.graph)
    frames = list(frames) if total_frames is None and not isinstance(frames, Sequence) else frames
    total = total_frames if total_frames is not None else len(frames)  # type: ignore[arg-type]
    runner = None
    estimate = gtsam.Values()
    update_seconds: list[float] = []
    costs: list[float] = []
    warnings_list: list[str] = []
    lm_iterations = 0
    iteration_maps: list[LineMap] = []
    outliers = readmitted = dropped = reseated = deferred = 0
    pose_cov: dict[int, np.ndarray] = {}
    line_cov: dict[int, np.ndarray] = {}

    use_isam = mode is Mode.ISAM2 or (mode is Mode.BATCH and config.batch_init is BatchInit.ISAM2)
    t0 = time.perf_counter()
    if use_isam:
        isam_config = config.isam
        if mode is Mode.BATCH:
            isam_config = dataclasses.replace(
                isam_config, update_every=config.batch.online_update_every)
        runner = IsamRunner(builder, isam_config)
        for count, frame in enumerate(frames, start=1):
            runner.step(frame)
            if progress is not None:
                progress(count, total)
        if mode is Mode.BATCH:
            runner.hand_over()  # the batch converges and gates (no double convergence)
        else:
            runner.finish()
        estimate = runner.estimate
        update_seconds = [u.update_seconds for u in runner.updates]
        outliers, readmitted, dropped = (
            runner.outliers_removed,
            runner.readmitted,
            runner.landmarks_demoted,
        )
        reseated = runner.reseated
        deferred = runner.readmissions_deferred
        warnings_list.extend(runner.warnings)
        stage["isam2_s"] = time.perf_counter() - t0
        stage.update({f"isam2_{k}": v for k, v in runner.stage_seconds().items()})
    else:
        for count, frame in enumerate(frames, start=1):
            increment = builder.add_frame(frame)
            estimate.insert(increment.values)
            if progress is not None:
                progress(count, total)
        estimate.insert(builder.initialise_remaining().values)
        stage["build_s"] = time.perf_counter() - t0
    if not builder.frames:
        raise InputError("the log has no frames")

    if mode is Mode.BATCH:
        batch_config = dataclasses.replace(config.batch, covariances=config.covariances)
        if config.record_iterations:
            # the map at the start, then after every LM iteration
            iteration_maps.append(_line_map(builder, estimate, {}, {}, {}, False))

            def on_iteration(values: gtsam.Values) -> None:
                iteration_maps.append(_line_map(builder, values, {}, {}, {}, False))
        else:
            on_iteration = None
        after_first_round = None
        if use_isam:
            def after_first_round(converged: gtsam.Values) -> gtsam.Values:
                return builder.initialise_remaining(converged).values
        result = run_batch(builder, estimate, batch_config, on_iteration, after_first_round)
        estimate = result.estimate
        costs = result.iteration_costs
        lm_iterations = result.iterations
        outliers += result.outliers_removed
        readmitted += result.readmitted
        dropped += result.landmarks_demoted
        reseated += result.landmarks_reseated
        pose_cov, line_cov = result.pose_covariances, result.line_covariances
        stage["batch_s"] = result.seconds - result.marginals_seconds
        if config.covariances:
            stage["marginals_s"] = result.marginals_seconds
    elif config.covariances and mode is Mode.ISAM2:
        t0 = time.perf_counter()
        pose_cov, line_cov = marginal_covariances(
            active_graph(builder), estimate, builder.frames, builder.landmarks(),
            builder.anchors,
        )
        stage["marginals_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    odometry_only = mode is Mode.ODOMETRY
    if odometry_only:
        final_cost = math.nan
    else:
        # graph.error of the active graph, the line factors in one numpy pass
        final_cost = builder.graph_error_function()(estimate)
    # Every track ends somewhere: the pending ones get a line-only estimate at the final poses
    # where their views support one (with its uncertainty and quality flag), else a reason.
    line_only = builder.line_only_estimates(estimate)
    stage["line_only_s"] = time.perf_counter() - t0
    never = {j: r for j, r in builder.uninitialised_tracks().items() if j not in line_only}
    reasons: dict[str, int] = {}
    for reason in never.values():
        reasons[reason] = reasons.get(reason, 0) + 1
    tracks = builder.tracks.values()
    latency = runner.latency_summary() if runner is not None else {}
    stats = RefineStats(
        mode=mode.value,
        frames=len(builder.frames),
        landmarks=len(builder.landmarks()),
        observations=sum(len(t.frames) for t in tracks),
        inlier_observations=sum(t.active_count() for t in tracks),
        outliers_removed=outliers,
        readmitted=readmitted,
        readmissions_deferred=deferred,
        landmarks_demoted=dropped,
        landmarks_reseated=reseated,
        rejected_at_initialisation=sum(
            1 for t in tracks for s in t.states if s is ObservationState.REJECTED
        ),
        unassociated_segments=builder.unassociated_segments,
        tracks=len(builder.tracks),
        tracks_never_initialised=len(never),
        never_initialised_reasons=reasons,
        never_initialised_track_ids=sorted(never),
        observed_track_ids=builder.observed_track_ids(),
        final_cost=final_cost,
        reprojection_rmse_px=_reprojection_rmse(builder, estimate, odometry_only),
        isam_recoveries=runner.recoveries if runner is not None else 0,
        full_relinearisations=int(latency.get("full_relinearisations", 0)),
        update_median_s=float(latency.get("update_median_s", math.nan)),
        update_p95_s=float(latency.get("update_p95_s", math.nan)),
        lm_iterations=lm_iterations,
        stage_seconds=stage,
        warnings=warnings_list,
    )
    line_map = _line_map(builder, estimate, pose_cov, line_cov, {}, odometry_only, line_only)
    stats = dataclasses.replace(
        stats,
        lines_in_map=len(line_map.lines),
        line_only_lines=sum(1 for line in line_map.lines if not line.in_graph),
        weak_lines=sum(1 for line in line_map.lines if line.quality == "weak"),
        duplicate_segments=builder.duplicate_segments,
        segments_outside_image=builder.segments_outside_image,
    )
    stage["map_s"] = time.perf_counter() - t0
    stage["total_s"] = time.perf_counter() - t_start
    line_map = LineMap(line_map.poses, line_map.lines,
                       {**stats.to_json(), **line_map.stats})
    return RefineResult(
        line_map=line_map,
        stats=stats,
        update_seconds=tuple(update_seconds),
        iteration_costs=tuple(costs),
        iteration_maps=tuple(iteration_maps),
    )


def refine_log(
    source: str | os.PathLike | SegmentLogHeader,
    frames: Iterable[Frame] | None = None,
    mode: Mode | str | None = None,
    config: RefineConfig | None = None,
    progress: ProgressCallback | None = None,
) -> RefineResult:
    """Refine a segment log given as a path, or as a header and its frames.

    ``mode`` overrides ``config.mode``.
    """
    config = RefineConfig() if config is None else config
    if mode is not None:
        config = dataclasses.replace(config, mode=_mode(mode))
    t0 = time.perf_counter()
    if isinstance(source, SegmentLogHeader):
        if frames is None:
            raise ValueError("refine_log: frames are needed with a header")
        header = source
    else:
        from linebackend.segment_log import read_segment_log

        header, frames, _skipped = read_segment_log(source)
    read_seconds = time.perf_counter() - t0
    result = refine_frames(header, frames, config, progress)
    stats = result.line_map.stats
    stats["stage_seconds"] = {"read_s": read_seconds, **stats["stage_seconds"]}
    return result


def write_outputs(
    result: RefineResult,
    map_path: str | os.PathLike,
    trajectory_path: str | os.PathLike | None = None,
) -> None:
    """Write the map (JSON, version 1) and optionally the TUM trajectory, atomically."""
    write_map(map_path, result.line_map)
    if trajectory_path is not None:
        write_tum(trajectory_path, result.line_map.poses)
